"""Error against run time: compress one BTF with many methods and tabulate/plot the results.

``run_report`` writes into its output folder

* ``report.json`` — one row per method and parameter set (refused and
  skipped runs included, with the reason), the flags, the up-front estimate
  and the measured wall time of each run, and the equal-budget tables;
* ``report.md`` — the same as Markdown tables;
* ``report.png`` (RMSE), ``report_de2000_mean.png``, ``report_de2000_p95.png``
  — the error measure against encode time, decode time and bytes
  (``report_plot``);
* ``report.html`` — a self-contained page with the figures, a sortable table
  and links to each run's error maps (``report_html``);
* ``maps/`` — per-texel and per-(view, light) error maps of every run.

Flags (``row["flags"]``): ``larger_than_input`` (compressed bytes > stored
input bytes), ``not_converged`` (more than NOT_CONVERGED_FRACTION of the LM
fits ran out of iterations), ``quantization_dominated`` (the error the
quantization adds carries more than QUANT_DOMINATED_SHARE of the squared
error), ``nonfinite`` (decoded NaN/Inf, counted as 0 in the metrics).

Equal-budget tables: for a byte budget (or an encode-time budget) the best
run of each family within the budget, and the family's error *at* the budget
interpolated log-log between the two runs of its own sweep (its Pareto front
in (budget quantity, error)) that bracket the budget.
"""
from __future__ import annotations

import inspect
import json
import math
import os
import sys
import time

import numpy as np

from ..errors import BTFError
from ..fileio.imageio import atomic_path
from .base import METHODS, encode
from .report_rows import (ERROR_MEASURES, FLAG_TEXT, budget_label, flag_notes,  # noqa: F401 (public names)
                          fmt_bytes, fmt_seconds, pareto_front)

# method specs "name:key=value:…"; short keys c (components), k (clusters, or lobes for methods
# without clusters), q (quant)
DEFAULT_SPECS = [
    "raw", "fmf:c=8", "fmf:c=32", "fmf:c=8:q=u8", "dfmf:c=8", "dfmf:c=8:color_model=11", "pvmf:c=4",
    "pcmf:k=32:c=8", "tensor:c=8", "svd:c=2", "svd:c=2:k=64", "hf", "hf:k=64", "cmf", "cmf:k=64",
    "laf:k=2", "slaf", "rf-ptm", "rf-laf", "rfp",
]
# --quick: fast methods of six families (encode ≲ 5 s each on the idle 2-core machine and the 64² default
# sample, see report_eta.COST; an fmf sweep and a quantized run), evaluated on a deterministic subset of
# QUICK_MAX_PAIRS pairs
QUICK_SPECS = ["raw", "fmf:c=8", "fmf:c=32", "fmf:c=8:q=u8", "pvmf:c=4", "pcmf:k=8:c=4", "tensor:c=8", "rf-ptm"]
QUICK_MAX_PAIRS = 512
QUICK_DE_PAIRS = 128      # ΔE2000 (the costly metric) on 128 of those: 0.5 M texel colours per run
DE_PAIRS = 512            # otherwise (metrics.evaluate's default)
ROW_KEYS = ["method", "params", "bytes", "ratio", "encode_s", "decode_s", "rmse", "rel_rmse", "psnr_db",
            "psnr_srgb_db", "delta_e2000_mean", "delta_e2000_p95"]

# a run whose relative RMSE is at or below this is lossless (float32 rounding of the linear
# conversion gives ~1e-8; any real compression is far above 1e-4)
LOSSLESS_REL = 1e-6
# LM fits: flag the run when more than this fraction of the fitted items ran out of iterations
NOT_CONVERGED_FRACTION = 0.10
# quantization error and model error add in quadrature (independent): flag when quantization
# carries more than this share of the squared relative error
QUANT_DOMINATED_SHARE = 0.5


def compressors():
    """Names of the registered compression methods (readers of other formats excluded)."""
    from . import load_methods
    load_methods()
    return sorted(m for m, cls in METHODS.items()
                  if cls.__module__.startswith(__package__ + ".") and not cls.__module__.endswith(".bonn_models"))


def _value(s):
    low = s.lower()
    if low in ("none", "null"):
        return None
    if low in ("true", "false"):
        return low == "true"
    for conv in (int, float):
        try:
            return conv(s)
        except ValueError:
            pass
    return s


def _accepts(method, name):
    """Whether ``method``'s encode names parameter ``name`` explicitly."""
    sig = inspect.signature(METHODS[method].encode)
    return name in sig.parameters


def parse_spec(spec):
    """``"pcmf:k=32:c=8"`` -> ("pcmf", {"clusters": 32, "components": 8})."""
    parts = [p.strip() for p in spec.strip().split(":") if p.strip()]
    if not parts:
        raise BTFError(f"empty method spec {spec!r}")
    method = parts[0]
    if method not in METHODS:
        raise BTFError(f"unknown compression method {method!r} in {spec!r}; known: {', '.join(compressors())}")
    params = {}
    for kv in parts[1:]:
        if "=" not in kv:
            raise BTFError(f"method parameter {kv!r} in {spec!r} is not key=value")
        k, v = (x.strip() for x in kv.split("=", 1))
        if k == "c":
            k = "components"
        elif k == "k":
            k = "clusters" if _accepts(method, "clusters") else "lobes"
        elif k == "q":
            k = "quant"
        params[k] = _value(v)
    return method, params


def parse_methods(text):
    """Comma-separated specs -> list of (method, params, spec)."""
    from . import load_methods
    load_methods()
    specs = [s for s in (text or "").split(",") if s.strip()]
    if not specs:
        raise BTFError("no methods given")
    return [parse_spec(s) + (s.strip(),) for s in specs]


def default_methods():
    """DEFAULT_SPECS that are registered, plus every other registered compressor with its defaults."""
    names = compressors()
    specs = [s for s in DEFAULT_SPECS if s.split(":")[0] in names]
    covered = {s.split(":")[0] for s in specs}
    specs += [m for m in names if m not in covered]
    return [parse_spec(s) + (s,) for s in specs]


def quick_methods():
    """QUICK_SPECS that are registered, as (method, params, spec)."""
    names = compressors()
    return [parse_spec(s) + (s,) for s in QUICK_SPECS if s.split(":")[0] in names]


def _finite(x):
    return float(x) if x is not None and np.isfinite(x) else None


def map_prefix(spec):
    """File-name-safe prefix of a run's error maps."""
    return "".join(ch if ch.isalnum() or ch in "-_=" else "_" for ch in spec)


# ---------------------------------------------------------------------------
# flags
# ---------------------------------------------------------------------------

def is_lossless(row):
    """Whether a measured row reproduces its reference (relative RMSE ≤ LOSSLESS_REL)."""
    rel = row.get("rel_rmse")
    return row.get("rmse") == 0 or (rel is not None and np.isfinite(rel) and rel <= LOSSLESS_REL)


def run_flags(row, input_bytes):
    """Flags of a measured row (see module docstring), in a fixed order.

    ``row`` needs ``bytes``, ``rel_rmse``; optionally ``fit`` (the LM summary
    of ``lm.summarize``: ``max_iterations_fraction``), ``quant_rel`` and
    ``nonfinite``. ``input_bytes``: stored bytes of the reference.
    """
    flags = []
    if input_bytes and row.get("bytes") is not None and row["bytes"] > input_bytes:
        flags.append("larger_than_input")
    fit = row.get("fit") or {}
    frac = fit.get("max_iterations_fraction")
    if frac is not None and frac > NOT_CONVERGED_FRACTION:
        flags.append("not_converged")
    q, rel = row.get("quant_rel"), row.get("rel_rmse")
    if q is not None and rel is not None and rel > 0 and np.isfinite(rel) and not is_lossless(row):
        if q * q > QUANT_DOMINATED_SHARE * rel * rel:
            flags.append("quantization_dominated")
    if row.get("nonfinite"):
        flags.append("nonfinite")
    return flags


# ---------------------------------------------------------------------------
# equal-budget comparison
# ---------------------------------------------------------------------------

def family_front(rows, x_key, y_key):
    """Per family, its Pareto front in (x_key, y_key): family -> list of rows sorted by x (y strictly falling).

    Only measured rows with finite x and y count; lossless rows (y = 0) can be
    on the front.
    """
    fams = {}
    for r in rows:
        if not r.get("measured"):
            continue
        x, y = r.get(x_key), r.get(y_key)
        if x is None or y is None or not np.isfinite(x) or not np.isfinite(y):
            continue
        fams.setdefault(r["family"], []).append(r)
    out = {}
    for fam, rs in fams.items():
        idx = pareto_front([r[x_key] for r in rs], [r[y_key] for r in rs])
        out[fam] = [rs[i] for i in idx]
    return out


def error_at_budget(front, budget, x_key, y_key):
    """The family's best run within ``budget`` and its error at the budget.

    ``front``: the family's Pareto front (``family_front``). Returns None
    when no run fits the budget, else a dict: ``best`` (spec of the best run
    with x ≤ budget), ``best_error``, ``value`` (error at the budget),
    ``interpolated`` (bool) and ``between`` (the two specs interpolated
    between, or None). The interpolation is linear in (log x, log y) between
    the front points on either side of the budget; it is not extrapolated
    beyond the family's largest run, nor towards a lossless (error 0) run.
    """
    below = [r for r in front if r[x_key] <= budget]
    if not below:
        return None
    lo = below[-1]
    res = {"best": lo["spec"], "best_index": lo.get("index"), "best_error": float(lo[y_key]),
           "value": float(lo[y_key]), "interpolated": False, "between": None}
    above = [r for r in front if r[x_key] > budget]
    if lo[x_key] == budget or not above:
        return res
    hi = above[0]
    x0, x1, y0, y1 = lo[x_key], hi[x_key], lo[y_key], hi[y_key]
    if x0 <= 0 or y0 <= 0 or y1 <= 0:
        return res
    t = (math.log(budget) - math.log(x0)) / (math.log(x1) - math.log(x0))
    res.update(value=float(math.exp(math.log(y0) + t * (math.log(y1) - math.log(y0)))), interpolated=True,
               between=[lo["spec"], hi["spec"]])
    return res


def budget_table(rows, budgets, x_key="bytes", y_key="rmse"):
    """For each budget, ``error_at_budget`` of every family. Returns a list of
    ``{"budget": B, "x_key", "y_key", "families": {family: entry or None}, "best_family"}``
    (``best_family``: the lowest error at the budget)."""
    fronts = family_front(rows, x_key, y_key)
    out = []
    for b in budgets:
        fams = {f: error_at_budget(fr, b, x_key, y_key) for f, fr in fronts.items()}
        ok = {f: e["value"] for f, e in fams.items() if e is not None}
        out.append({"budget": float(b), "x_key": x_key, "y_key": y_key, "families": fams,
                    "best_family": min(ok, key=ok.get) if ok else None})
    return out


def nice_budgets(values, n=3):
    """Up to ``n`` round budgets (1, 2, 5 × 10^k) spread log-evenly inside the range of ``values`` (> 0)."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x) and x > 0], float)
    if not len(v):
        return []
    lo, hi = float(v.min()), float(v.max())
    nice = sorted({m * 10.0 ** e for e in range(int(math.floor(math.log10(lo))) - 1,
                                                 int(math.ceil(math.log10(hi))) + 2) for m in (1, 2, 5)})
    inside = [x for x in nice if lo <= x <= hi]
    if len(inside) <= n:
        return inside or [float(hi)]
    targets = np.exp(np.linspace(math.log(lo), math.log(hi), n + 2)[1:-1])
    picks = []
    for t in targets:
        c = min(inside, key=lambda x: abs(math.log(x / t)))
        if c not in picks:
            picks.append(c)
    return sorted(picks)


_SUFFIX = {"": 1.0, "b": 1.0, "k": 1e3, "kb": 1e3, "m": 1e6, "mb": 1e6, "g": 1e9, "gb": 1e9}


def parse_budgets(text, unit):
    """``"500k,2M"`` (unit "bytes", decimal suffixes k/M/G) or ``"5,60"`` (unit "seconds") -> floats; None -> None."""
    if text is None:
        return None
    out = []
    for part in (p.strip() for p in str(text).split(",")):
        if not part:
            continue
        num, suf = part, ""
        if unit == "bytes":
            i = len(part)
            while i and part[i - 1].isalpha():
                i -= 1
            num, suf = part[:i], part[i:].lower()
        try:
            v = float(num) * _SUFFIX[suf]
        except (ValueError, KeyError):
            raise BTFError(f"budget {part!r} is not a number of {unit}"
                           + (" (suffixes k, M, G)" if unit == "bytes" else "")) from None
        if not (v > 0 and np.isfinite(v)):
            raise BTFError(f"budget {part!r} must be positive")
        out.append(v)
    if not out:
        raise BTFError(f"no {unit} budgets in {text!r}")
    return sorted(out)


def budget_tables(rows, byte_budgets=None, time_budgets=None):
    """Equal-budget tables for every error measure: measure -> list (``budget_table`` rows, bytes then time).

    Budgets default to ``nice_budgets`` over the lossy runs' bytes and encode times. Lossless runs take no
    part: with an error of 0 they would top every time budget (and every byte budget ≥ the input) and
    say nothing about the trade-off; the tables' readers see them as the baseline in the figures.
    """
    lossy = [r for r in rows if r.get("measured") and not r.get("lossless")]
    rows = lossy
    if byte_budgets is None:
        byte_budgets = nice_budgets([r["bytes"] for r in lossy])
    if time_budgets is None:
        time_budgets = nice_budgets([r["encode_s"] for r in lossy], n=2)
    return {m: budget_table(rows, byte_budgets, "bytes", m) + budget_table(rows, time_budgets, "encode_s", m)
            for m in ERROR_MEASURES}


def budget_summary(table):
    """One line per budget, e.g. ``at ≤ 2 MB: pcmf 0.018, fmf ≈0.024, …`` (best first; ≈ = interpolated)."""
    lines = []
    for t in table:
        ok = sorted(((e["value"], f, e) for f, e in t["families"].items() if e is not None), key=lambda x: x[0])
        cells = [f"{f} {'≈' if e['interpolated'] else ''}{v:.3g}" for v, f, e in ok]
        lines.append(f"at {budget_label(t['budget'], t['x_key'])}: " + (", ".join(cells) or "no run fits"))
    return lines


def budget_plot_lines(table, families):
    """The table as figure lines for ``report_plot``: [(title, header), (label, cells, best column), …]."""
    measure = ERROR_MEASURES.get(table[0]["y_key"], table[0]["y_key"]) if table else ""
    header = ["budget"] + list(families)
    lines = [(f"Equal budget: {measure} of each family's best run at the budget "
              "(≈ interpolated log-log along the family's own sweep; – nothing fits; bold = best)", header)]
    for t in table:
        cells = [budget_label(t["budget"], t["x_key"])]
        for f in families:
            e = t["families"].get(f)
            cells.append("–" if e is None else f"{'≈' if e['interpolated'] else ''}{e['value']:.3g}")
        best = families.index(t["best_family"]) + 1 if t["best_family"] in families else None
        lines.append((cells[0], cells, best))
    return lines


# ---------------------------------------------------------------------------
# the run
# ---------------------------------------------------------------------------

def run_report(btf, methods, out_dir, max_pairs=None, log=None, budget_s=None, progress="stderr",
               byte_budgets=None, time_budgets=None, reference_note=None, quick=False, machine_speed=None,
               validate=None):
    """Compress ``btf`` with every (method, params, spec) and write the report files.

    Parameters
    ----------
    btf : BTF, the reference
    methods : list of (method, params, spec)
    max_pairs : evaluate on this many (view, light) pairs (deterministic subset) or all
    log : callable for one line per finished run (stdout of the CLI), or None
    budget_s : seconds; a run whose estimated time would end past the budget is skipped (a row says so)
    progress : text stream for the up-front estimate and the progress/ETA line, "stderr" (the current
               ``sys.stderr``), or None (silent)
    byte_budgets, time_budgets : budgets of the equal-budget tables (bytes; encode seconds), or None = automatic
    reference_note : text stating what the reference is (shown in the reports)
    quick : mark the report as a --quick one and compute ΔE2000 on QUICK_DE_PAIRS pairs (else DE_PAIRS)
    machine_speed : the estimates' machine factor (``report_eta.machine_factor``; None: probe it now)
    validate : ``(scene .blend, object)`` of a baked BTF (``report_validate.plan``): each run is also checked
               against Cycles renders of the tile at unbaked pairs (``row["validate"]``, a report.md section,
               ``validate/``); None: no check, nothing rendered

    Returns the list of rows: dicts with ``index`` (1-based), ``spec``,
    ``method``, ``family``, ``est_s`` and, when measured (``measured``
    True), ROW_KEYS plus ``wall_s``, ``flags``, ``lossless``, ``fit``,
    ``quant_rel``, ``maps``; a refused run has ``error``, a skipped one
    ``skipped`` (the reason).
    """
    from ..data.metrics import evaluate, save_error_maps
    from .report_eta import Progress, estimate_run, machine_factor
    os.makedirs(out_dir, exist_ok=True)
    de_pairs = QUICK_DE_PAIRS if quick else DE_PAIRS
    ests = [estimate_run(btf, m, p, max_pairs, de_pairs) for m, p, _ in methods]
    factor = machine_factor() if machine_speed is None else float(machine_speed)
    # looked up per call: a default bound at import time outlives a replaced (closed) sys.stderr
    if progress == "stderr":
        progress = sys.stderr
    prog = Progress([s for _, _, s in methods], ests, stream=progress, budget_s=budget_s, factor=factor)
    prog.announce(btf)
    validation = None
    if validate is not None:
        from .report_validate import Validation
        validation = Validation(btf, validate[0], validate[1], out_dir, log=log)
    rows = []
    for i, ((method, params, spec), est) in enumerate(zip(methods, ests)):
        row = {"index": i + 1, "spec": spec, "method": method, "family": method, "params": params,
               "est_s": prog.estimate(i), "est_ref_s": est, "measured": False}
        skip = prog.should_skip(i)
        if skip:
            row["skipped"] = skip
            rows.append(row)
            if log:
                log(f"{spec}: skipped: {skip}")
            continue
        prog.start(i)
        t0 = time.perf_counter()
        try:
            comp = encode(btf, method, **params)
            ev = evaluate(btf, comp, max_pairs=max_pairs, delta_e_pairs=de_pairs)
        except BTFError as e:
            row["error"] = str(e)
            row["wall_s"] = time.perf_counter() - t0
            prog.finish(i, row["wall_s"])
            rows.append(row)
            if log:
                log(f"{spec}: refused: {e}")
            continue
        except Exception as e:      # a bug in one method must not lose the other runs of a long report
            import traceback
            row["error"] = f"crashed: {type(e).__name__}: {e}"
            row["crashed"] = traceback.format_exc()
            row["wall_s"] = time.perf_counter() - t0
            prog.finish(i, row["wall_s"])
            rows.append(row)
            if progress is not None:
                progress.write(f"{spec}: crashed:\n{row['crashed']}")
            if log:
                log(f"{spec}: crashed: {type(e).__name__}: {e}")
            continue
        prefix = f"{i + 1:02d}_{map_prefix(spec)}"     # the number keeps repeated specs apart
        save_error_maps(ev, os.path.join(out_dir, "maps"), prefix=prefix)
        fit = comp.info_.get("fit")
        row.update(params=comp.params, bytes=int(comp.nbytes), ratio=float(btf.nbytes / max(comp.nbytes, 1)),
                   encode_s=float(comp.encode_s), decode_s=ev["decode_s"], rmse=ev["rmse"],
                   rel_rmse=ev["rel_rmse"], psnr_db=_finite(ev["psnr_db"]), psnr_srgb_db=_finite(ev["psnr_srgb_db"]),
                   delta_e2000_mean=_finite(ev["delta_e2000_mean"]), delta_e2000_p95=_finite(ev["delta_e2000_p95"]),
                   psnr_peak=ev["psnr_peak"], tone_white=ev["tone_white"], n_pairs=ev["n_pairs"],
                   delta_e_pairs=ev["delta_e_pairs"],
                   nonfinite=ev["nonfinite"], quant_rel=comp.info_.get("quant_rel"),
                   fit=fit if isinstance(fit, dict) else None, measured=True,
                   maps={k: f"maps/{prefix}_{k}.png" for k in ("texel", "view_light")},
                   maps_exr={k: f"maps/{prefix}_{k}.exr" for k in ("texel", "view_light")})
        if validation is not None:
            row["validate"] = validation.check(spec, comp)
        row["lossless"] = is_lossless(row)
        row["flags"] = run_flags(row, btf.nbytes)
        row["wall_s"] = time.perf_counter() - t0
        prog.finish(i, row["wall_s"])
        rows.append(row)
        if log:
            flags = f"  [{'; '.join(flag_notes(row))}]" if row["flags"] else ""
            log(f"{spec}: {row['bytes']} B, encode {row['encode_s']:.2f} s, decode {row['decode_s']:.2f} s, "
                f"rmse {row['rmse']:.5f}, ΔE00 {_fmt(row['delta_e2000_mean'])}  ({row['wall_s']:.1f} s, "
                f"estimated {prog.estimate(i):.1f} s){flags}")
    prog.close()
    meta = _meta(btf, max_pairs, de_pairs, budget_s, reference_note, quick, prog)
    if validation is not None:
        meta["validate"] = validation.write()
    write_reports(rows, out_dir, meta, byte_budgets, time_budgets)
    return rows


def _meta(btf, max_pairs, de_pairs, budget_s, reference_note, quick, prog):
    return {"input": btf.meta.get("path"), "reference": reference_note, "size": [btf.width, btf.height],
            "n_views": btf.n_views, "n_lights": btf.n_lights, "input_bytes": btf.nbytes,
            "ratio_base": "stored input bytes / compressed bytes",
            "psnr": "linear, peak = max reference value; psnr_srgb: tone-mapped (÷ tone_white, clip, sRGB), peak 1",
            "max_pairs": max_pairs, "delta_e_pairs": de_pairs, "budget_s": budget_s, "quick": bool(quick),
            "estimated_total_s": prog.total_estimate, "machine_factor": prog.factor, "wall_total_s": prog.elapsed()}


def write_reports(rows, out_dir, meta, byte_budgets=None, time_budgets=None):
    """report.json, report.md, the figures and report.html from finished rows. Returns the plot results."""
    from .report_html import write_html
    from .report_plot import plot_report
    tables = budget_tables(rows, byte_budgets, time_budgets)
    meta = dict(meta, rows=rows, budgets={m: _jsonable_table(t) for m, t in tables.items()})
    with atomic_path(os.path.join(out_dir, "report.json")) as tmp:
        with open(tmp, "w") as f:
            json.dump(meta, f, indent=1, default=str)
    with atomic_path(os.path.join(out_dir, "report.md")) as tmp:
        with open(tmp, "w") as f:
            f.write(markdown_table(rows, meta, tables))
    fams = [f for f in _families(rows) if any(r.get("measured") and not r.get("lossless")
                                              for r in rows if r["family"] == f)]
    lines = {m: budget_plot_lines(t, fams) for m, t in tables.items()}
    ref = f" — reference: {meta['reference']}" if meta.get("reference") else ""
    plots = plot_report(rows, out_dir, input_bytes=meta.get("input_bytes"), budget_lines=lines, title_suffix=ref)
    write_html(os.path.join(out_dir, "report.html"), rows, meta, tables, plots)
    return plots


def _families(rows):
    out = []
    for r in rows:
        if r["family"] not in out:
            out.append(r["family"])
    return out


def _jsonable_table(table):
    return [{k: v for k, v in t.items()} for t in table]


def _fmt(v, nd=4):
    if v is None:
        return "–"
    if isinstance(v, float):
        if not np.isfinite(v):
            return str(v)
        return f"{v:.{nd}g}"
    return str(v)


def markdown_table(rows, meta=None, tables=None):
    """The report rows (and the equal-budget summaries) as Markdown."""
    lines = []
    if meta:
        lines.append(f"# Compression report: {meta.get('input')}\n")
        if meta.get("reference"):
            lines.append(f"Reference: {meta['reference']}.\n")
        lines.append(f"{meta['size'][0]}×{meta['size'][1]} texels, {meta['n_views']} views × {meta['n_lights']} "
                     f"lights, input {meta['input_bytes']} bytes. Ratio = {meta['ratio_base']}. "
                     f"PSNR: {meta['psnr']}.\n")
        if meta.get("estimated_total_s") is not None:
            lines.append(f"Estimated total {fmt_seconds(meta['estimated_total_s'])}, measured "
                         f"{fmt_seconds(meta.get('wall_total_s'))}"
                         + (f"; budget {fmt_seconds(meta['budget_s'])}" if meta.get("budget_s") else "")
                         + (f"; quick (evaluated on {meta['max_pairs']} pairs, ΔE2000 on {meta.get('delta_e_pairs')})"
                            if meta.get("quick") else "")
                         + ".\n")
    hdr = ["#", "spec", "bytes", "ratio", "encode_s", "decode_s", "rmse", "rel_rmse", "psnr_db", "psnr_srgb_db",
           "ΔE00 mean", "ΔE00 p95", "flags"]
    lines.append("| " + " | ".join(hdr) + " |")
    lines.append("|" + "---|" * len(hdr))
    for r in rows:
        idx = r.get("index", "")
        if not r.get("measured", "error" not in r and "skipped" not in r):
            why = f"refused: {r['error']}" if "error" in r else f"skipped: {r.get('skipped')}"
            lines.append(f"| {idx} | {r['spec']} | {why} |" + " |" * (len(hdr) - 3))
            continue
        vals = [idx, r["spec"], r["bytes"], r["ratio"], r["encode_s"], r["decode_s"], r["rmse"], r["rel_rmse"],
                r["psnr_db"], r["psnr_srgb_db"], r["delta_e2000_mean"], r["delta_e2000_p95"]]
        flags = "; ".join((["lossless"] if r.get("lossless") else []) + flag_notes(r))
        lines.append("| " + " | ".join(_fmt(v) for v in vals) + f" | {flags} |")
    if tables:
        lines.append("\n## Equal budget\n")
        lines.append("Best run of each family within the budget; ≈: the family's error at the budget, interpolated "
                     "log-log between the two runs of its own sweep that bracket it. Time budgets are encode time.\n")
        for m, t in tables.items():
            lines.append(f"**{ERROR_MEASURES[m]}**\n")
            lines += [f"- {s}" for s in budget_summary(t)]
            lines.append("")
    if meta and meta.get("validate"):
        from .report_validate import markdown
        lines.append(markdown(meta["validate"]))
    return "\n".join(lines) + "\n"
