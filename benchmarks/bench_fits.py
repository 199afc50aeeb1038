"""The closure fit and the Lafortune fits, today's code against the baseline, side by side (not a test).

    python benchmarks/bench_fits.py [--runs closure,laf] [--texels 64] [--laf-texels 256]
                                    [--laf-rows 256] [--workers 0] [--baseline 206fae4]

The baseline is the code of a git commit (default: the last one before the batched fits), loaded from
``git show <commit>:<file>`` into a temporary directory as top-level modules (``_closurefit_old``,
``_lafortune_old``, ``_lm_old``; their relative imports rewritten to this package), so both run on the same
data in the same process, one after the other. Worker processes (``--workers``; 0 = every core, as the
Apply path runs it) import the baseline from the same directory (spawned children inherit ``sys.path``).

For each run it prints wall time, CPU time (user + system of this process and of its finished worker
processes), the error measured on the decode against the input (``measure.measure``: ``fit_rel`` = the
unquantized model, ``error_rel`` = what is stored) and the ratios new / old, plus the load average
before and after each run (the machine is shared: CPU time is the steadier figure).

* ``closure``: ``ClosureFit.encode`` with each side's default parameters (today: 2 iterations from the
  brightest-light start, f16; the baselines: 8) on the cached procedural sample (``gonio.cached_sample``,
  corduroy, ``--texels``² × 81 × 81; 64 is the default sample of ``make demo`` / samples/default.json).
  ``--baseline 2da16ec`` compares with the batched 8-iteration fit before the brightest-light start.
* ``laf``: 2 Lafortune lobes (default parameters: 60 iterations), on ``--laf-texels``² × 81 × 81 (the
  256² sample is 1.29 GB and is generated once, ~5 min); ``--laf-rows`` fits only the first rows of it (the
  same rows for both: the baseline takes ~19 min at 256², today's bench_compress figure is 1133 s).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from bench_compress import _cpu  # noqa: E402 (CPU seconds of this process and its children)

BASELINE = "206fae4"      # the last commit before the batched closure / Lafortune fits


def _cpu_model():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "?"


def _rewrite_imports(src, renames):
    """Relative imports of a baseline module -> absolute ones into this package (or its baseline peers)."""
    for old, new in renames.items():
        src = src.replace(old, new)
    src = re.sub(r"from \.\. import (parallel|progress)\b", r"from btf_addon.tasks import \1", src)
    src = re.sub(r"from \.\. import ", "from btf_addon import ", src)
    src = re.sub(r"from \.\.(btf|safeio|imageio)\b", lambda m: "from btf_addon." + BASELINE_MOVES[m.group(1)], src)
    src = re.sub(r"from \.\.(\w)", r"from btf_addon.\1", src)
    src = re.sub(r"from \.(\w)", r"from btf_addon.compress.\1", src)
    return src


# where the baseline's (206fae4) root modules live since the core was grouped by role
BASELINE_MOVES = {"btf": "data.btf", "safeio": "fileio.safeio", "imageio": "fileio.imageio"}


def load_baseline(commit, tmp):
    """Import the baseline's closurefit, lafortune and lm as ``_closurefit_old``, ``_lafortune_old``,
    ``_lm_old`` from ``tmp`` without touching this package's method registry."""
    from btf_addon.data.model import METHODS
    saved = dict(METHODS)
    files = {"_closurefit_old": ("btf_addon/compress/closurefit.py", {}),
             "_lm_old": ("btf_addon/compress/lm.py", {}),
             "_lafortune_old": ("btf_addon/compress/lafortune.py",
                                {"from . import lm, quant": "import _lm_old as lm\nfrom btf_addon.compress import quant"})}
    for name, (path, ren) in files.items():
        src = subprocess.run(["git", "-C", ROOT, "show", f"{commit}:{path}"], check=True,
                             capture_output=True, text=True).stdout
        with open(os.path.join(tmp, name + ".py"), "w") as f:
            f.write(_rewrite_imports(src, ren))
    sys.path.insert(0, tmp)
    import importlib
    mods = {n: importlib.import_module(n) for n in ("_closurefit_old", "_lm_old", "_lafortune_old")}
    METHODS.clear()
    METHODS.update(saved)          # the baseline registered its classes under the same names
    return mods


def run_one(label, fn, btf):
    from btf_addon.compress.measure import measure
    la0 = os.getloadavg()
    t0, c0 = time.perf_counter(), _cpu()
    comp = fn()
    wall, cpu = time.perf_counter() - t0, _cpu() - c0
    exact = comp.__dict__.pop("_exact", None)
    m = measure(comp, btf, exact=exact)
    out = {"run": label, "wall_s": round(wall, 2), "cpu_s": round(cpu, 2),
           "fit_rel": m["fit_rel"], "error_rel": m["error_rel"], "fit_rmse": m["fit_rmse"],
           "load_before": [round(x, 2) for x in la0], "load_after": [round(x, 2) for x in os.getloadavg()]}
    fit = comp.info_.get("fit") if isinstance(comp.info_.get("fit"), dict) else None
    if fit:      # the Lafortune fits' convergence summary (lm.summarize)
        out["iterations_mean"] = round(fit.get("iterations_mean", 0.0), 3)
        out["converged_fraction"] = fit.get("converged_fraction")
        out["cpu_ms_per_texel"] = round(1e3 * cpu / max(1, btf.n_texels), 3)
    print(json.dumps(out), flush=True)
    return out


def _rows_btf(btf, rows):
    """The first ``rows`` texel rows of ``btf`` as an in-memory BTF (the same data for both runs)."""
    if rows >= btf.height:
        return btf
    from btf_addon import BTF
    d = np.asarray(btf.rows(0, rows))                       # (nV, nL, rows, W, C)
    return BTF(d, btf.views, btf.lights, cosine_included=btf.cosine_included)


def compare(name, old, new):
    r = {"method": name, "wall_ratio_new_over_old": round(new["wall_s"] / old["wall_s"], 4),
         "cpu_ratio_new_over_old": round(new["cpu_s"] / old["cpu_s"], 4),
         "fit_rel_old": old["fit_rel"], "fit_rel_new": new["fit_rel"],
         "fit_rel_ratio_new_over_old": new["fit_rel"] / old["fit_rel"] if old["fit_rel"] else None}
    print("RATIO " + json.dumps(r), flush=True)
    return r


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default="closure,laf")
    ap.add_argument("--texels", type=int, default=64, help="closure fit sample size (texels per side)")
    ap.add_argument("--laf-texels", type=int, default=256)
    ap.add_argument("--laf-rows", type=int, default=None, help="fit only the first rows of the LAF sample")
    ap.add_argument("--workers", type=int, default=0, help="worker processes (0 = every core)")
    ap.add_argument("--baseline", default=BASELINE, help="git commit of the baseline code")
    ap.add_argument("--only", choices=("both", "new", "old"), default="both")
    ap.add_argument("--json", default=None, help="write all results to this file")
    args = ap.parse_args(argv)
    from btf_addon.capture import gonio
    from btf_addon.tasks import parallel
    from btf_addon.compress import load_methods, METHODS
    load_methods()
    print(f"CPU {_cpu_model()}, {parallel.cpu_count()} cores, workers={args.workers} "
          f"(-> {parallel.n_workers(args.workers, 81)}), numpy {np.__version__}, baseline {args.baseline}, "
          f"OPENBLAS_CORETYPE={os.environ.get('OPENBLAS_CORETYPE')}", flush=True)
    results = {"cpu": _cpu_model(), "cores": parallel.cpu_count(), "baseline": args.baseline, "runs": []}
    with tempfile.TemporaryDirectory(prefix="bench-fits-") as tmp:
        old = load_baseline(args.baseline, tmp)
        runs = [r for r in args.runs.split(",") if r]
        for name in runs:
            if name == "closure":
                btf = gonio.cached_sample("corduroy", args.texels)
                print(f"closure fit: {btf}", flush=True)
                impls = {"old": old["_closurefit_old"].ClosureFit, "new": METHODS["closure"]}
                fn = {k: (lambda c=c: c.encode(btf, workers=args.workers)) for k, c in impls.items()}
            elif name == "laf":
                full = gonio.cached_sample("corduroy", args.laf_texels)
                btf = _rows_btf(full, args.laf_rows or full.height)
                print(f"laf (2 lobes): {btf}", flush=True)
                impls = {"old": old["_lafortune_old"].LafortuneCompressed, "new": METHODS["laf"]}
                fn = {k: (lambda c=c: c.encode(btf, lobes=2, workers=args.workers)) for k, c in impls.items()}
            else:
                raise SystemExit(f"unknown run {name!r} (closure, laf)")
            got = {}
            for which in ("new", "old"):
                if args.only in (which, "both"):
                    got[which] = run_one(f"{name} {which}", fn[which], btf)
                    results["runs"].append(got[which])
            if len(got) == 2:
                results.setdefault("ratios", []).append(compare(name, got["old"], got["new"]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
