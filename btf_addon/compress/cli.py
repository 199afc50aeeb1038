"""``compress`` and ``report`` subcommands."""
from __future__ import annotations

import os
import sys

from ..errors import BTFError
from .quant import MODES

PROGRESS_MIN_BYTES = 256 << 20     # inputs this large stream for long enough to want a progress line


def register(subparsers):
    p = subparsers.add_parser("compress", help="compress a BTF with one method (§3 of the seed)")
    p.add_argument("input", help="BTF (any readable format)")
    p.add_argument("--method", required=True, help="compression method (fmf, pcmf, laf, …)")
    p.add_argument("--components", type=int, help="components / terms c")
    p.add_argument("--clusters", type=int, help="clusters k (pcmf; factor clustering of svd/hf/cmf)")
    p.add_argument("--lobes", type=int, help="Lafortune lobes")
    p.add_argument("--quant", choices=MODES, help="storage of the factors")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="any other method parameter (repeatable)")
    p.add_argument("--out", required=True, help="output container directory")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_compress)

    r = subparsers.add_parser("report", help="compress with many methods; error against run time")
    r.add_argument("input")
    r.add_argument("--methods", help="comma-separated specs, e.g. fmf:c=8,pcmf:k=32:c=8,laf:k=2 "
                                     "(c components, k clusters or lobes, q quant); default: every family")
    r.add_argument("--max-pairs", type=int, help="evaluate on this many (view, light) pairs (deterministic subset)")
    r.add_argument("--quick", action="store_true",
                   help="the fast methods only, evaluated on 512 pairs (under a minute on the 64² default sample)")
    r.add_argument("--budget", type=float, metavar="SECONDS",
                   help="skip the runs whose estimated time would end past this many seconds (each skip is reported)")
    r.add_argument("--byte-budgets", metavar="LIST",
                   help="byte budgets of the equal-budget table, e.g. 500k,2M,8M (decimal; default: automatic)")
    r.add_argument("--time-budgets", metavar="LIST",
                   help="encode-time budgets in seconds of the equal-budget table, e.g. 5,60 (default: automatic)")
    r.add_argument("--validate", metavar="SCENE.blend", default=None,
                   help="check each compressed form against Cycles renders of this tile at unbaked pairs "
                        "(default for a baked BTF: the scene its bake recorded)")
    r.add_argument("--validate-object", metavar="NAME", default=None, help="the tile object (default: the baked one)")
    r.add_argument("--no-validate", action="store_true", help="no predictive check, even for a baked BTF")
    r.add_argument("--out", required=True)
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=cmd_report)


def _open_reference(path):
    """Any BTF source: a measured table, or a model (Bonn DFMF/FMF/PVF file, compressed container) whose
    decode is the reference, read in row and texel blocks like a table."""
    from ..formats import open_btf
    return open_btf(path)


def _reference_note(src):
    """How the reference was obtained, for the outputs (None for a measured table)."""
    if src.method is None:
        return None
    return f"the decoded {src.meta.get('format', src.method)} file (method {src.method}) is the reference"


def cmd_compress(args):
    from .. import cli
    from . import load_methods
    from .base import encode
    from .report import _value
    load_methods()
    btf = _open_reference(args.input)
    params = {k: getattr(args, k) for k in ("components", "clusters", "lobes", "quant") if getattr(args, k) is not None}
    for kv in args.param:
        if "=" not in kv:
            raise BTFError(f"--param {kv!r} is not KEY=VALUE")
        k, v = kv.split("=", 1)
        params[k.strip()] = _value(v.strip())
    # inputs too large to be quick: the streamed passes print a progress line with an ETA on stderr, and
    # save their state after each pass (an interrupted run of the same job continues from there)
    src = btf.meta.get("path")
    if btf.nbytes < PROGRESS_MIN_BYTES or not src or not os.path.exists(src):
        comp = encode(btf, args.method, **params)
    else:
        from ..capture.gonio import cache_dir
        from ..tasks.progress import reporting
        from .checkpoint import job_key, resumable
        with reporting(args.method), resumable(os.path.join(cache_dir(), "checkpoints"),
                                               job_key(src, args.method, params)):
            comp = encode(btf, args.method, **params)
    comp.save(args.out)
    out = {"method": comp.method, "params": comp.params, "out": os.path.abspath(args.out), "bytes": comp.nbytes,
           "input_bytes": btf.nbytes, "ratio": btf.nbytes / max(comp.nbytes, 1), "encode_s": comp.encode_s,
           "reference": _reference_note(btf) or "the measured table",
           "fit": {k: v for k, v in comp.info_.items() if isinstance(v, (int, float, str, bool))}}
    note = _reference_note(btf)
    cli.emit(args, out, text=(f"{comp.method} {comp.params}: {comp.nbytes} bytes "
                              f"(ratio {out['ratio']:.1f}), encoded in {comp.encode_s:.2f} s -> {args.out}"
                              + (f"\n{note}" if note else "")))
    return 0


def cmd_report(args):
    from .. import cli
    from .report import QUICK_MAX_PAIRS, default_methods, parse_budgets, parse_methods, quick_methods, run_report
    btf = _open_reference(args.input)
    quick = getattr(args, "quick", False)
    methods = parse_methods(args.methods) if args.methods else (quick_methods() if quick else default_methods())
    max_pairs = args.max_pairs if args.max_pairs is not None or not quick else QUICK_MAX_PAIRS
    if args.budget is not None and not args.budget > 0:
        raise BTFError(f"--budget must be a positive number of seconds, got {args.budget}")
    quiet = getattr(args, "json", False)
    from .report_validate import plan as validate_plan
    validate = validate_plan(btf, getattr(args, "validate", None), getattr(args, "validate_object", None),
                             not getattr(args, "no_validate", False))
    rows = run_report(btf, methods, args.out, max_pairs=max_pairs, log=None if quiet else print,
                      budget_s=args.budget, quick=quick, byte_budgets=parse_budgets(args.byte_budgets, "bytes"),
                      time_budgets=parse_budgets(args.time_budgets, "seconds"),
                      reference_note=_reference_note(btf), validate=validate)
    cli.emit(args, {"out": os.path.abspath(args.out), "rows": rows},
             text=f"report of {len(rows)} runs -> {os.path.join(args.out, 'report.md')}")
    crashed = [r["spec"] for r in rows if r.get("crashed")]
    if crashed:     # the report is complete, but a method has a bug: say so in the exit status
        print(f"error: {len(crashed)} run(s) crashed: {', '.join(crashed)} (tracebacks in report.json)",
              file=sys.stderr)
        return 1
    return 0
