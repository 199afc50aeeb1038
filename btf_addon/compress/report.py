"""Error against run time: compress one BTF with many methods and tabulate/plot the results.

``run_report`` writes ``report.json`` (one row per method and parameter set),
``report.md`` (the same as a table) and ``report.png`` (RMSE against encode
time, decode time and bytes, with the Pareto front of each panel marked).
"""
from __future__ import annotations

import inspect
import json
import os
import time

import numpy as np

from ..errors import BTFError
from ..imageio import atomic_path
from .base import METHODS, encode

# method specs "name:key=value:…"; short keys c (components), k (clusters, or lobes for methods
# without clusters), q (quant)
DEFAULT_SPECS = [
    "raw", "fmf:c=8", "fmf:c=32", "fmf:c=8:q=u8", "dfmf:c=8", "dfmf:c=8:color_model=11", "pvmf:c=4",
    "pcmf:k=32:c=8", "tensor:c=8", "svd:c=2", "svd:c=2:k=64", "hf", "hf:k=64", "cmf", "cmf:k=64",
    "laf:k=2", "slaf", "rf-ptm", "rf-laf", "rfp",
]
ROW_KEYS = ["method", "params", "bytes", "ratio", "encode_s", "decode_s", "rmse", "rel_rmse", "psnr_db",
            "psnr_srgb_db", "delta_e2000_mean", "delta_e2000_p95"]


def compressors():
    """Names of the registered compression methods (readers of other formats excluded)."""
    from . import load_methods
    load_methods()
    return sorted(m for m, cls in METHODS.items() if cls.__module__.startswith(__package__ + "."))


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


def _finite(x):
    return float(x) if x is not None and np.isfinite(x) else None


def run_report(btf, methods, out_dir, max_pairs=None, log=None):
    """Compress ``btf`` with every (method, params, spec) and write the report files.

    Returns the list of rows (dicts with ROW_KEYS plus ``spec``, ``quant_rel``
    and ``error`` for a refused method).
    """
    from ..metrics import evaluate, save_error_maps
    os.makedirs(out_dir, exist_ok=True)
    rows = []
    for method, params, spec in methods:
        t0 = time.perf_counter()
        row = {"spec": spec, "method": method, "params": params}
        try:
            comp = encode(btf, method, **params)
            ev = evaluate(btf, comp, max_pairs=max_pairs)
        except BTFError as e:
            row["error"] = str(e)
            rows.append(row)
            if log:
                log(f"{spec}: refused: {e}")
            continue
        safe = "".join(ch if ch.isalnum() or ch in "-_=" else "_" for ch in spec)
        save_error_maps(ev, os.path.join(out_dir, "maps"), prefix=safe)
        row.update(params=comp.params, bytes=int(comp.nbytes), ratio=float(btf.nbytes / max(comp.nbytes, 1)),
                   encode_s=float(comp.encode_s), decode_s=ev["decode_s"], rmse=ev["rmse"],
                   rel_rmse=ev["rel_rmse"], psnr_db=_finite(ev["psnr_db"]), psnr_srgb_db=_finite(ev["psnr_srgb_db"]),
                   delta_e2000_mean=_finite(ev["delta_e2000_mean"]), delta_e2000_p95=_finite(ev["delta_e2000_p95"]),
                   psnr_peak=ev["psnr_peak"], tone_white=ev["tone_white"], n_pairs=ev["n_pairs"],
                   nonfinite=ev["nonfinite"], quant_rel=comp.info_.get("quant_rel"))
        rows.append(row)
        if log:
            log(f"{spec}: {row['bytes']} B, encode {row['encode_s']:.2f} s, decode {row['decode_s']:.2f} s, "
                f"rmse {row['rmse']:.5f}, ΔE00 {row['delta_e2000_mean']}  ({time.perf_counter() - t0:.1f} s)")
    meta = {"input": btf.meta.get("path"), "size": [btf.width, btf.height], "n_views": btf.n_views,
            "n_lights": btf.n_lights, "input_bytes": btf.nbytes, "ratio_base": "stored input bytes / compressed bytes",
            "psnr": "linear, peak = max reference value; psnr_srgb: tone-mapped (÷ tone_white, clip, sRGB), peak 1",
            "max_pairs": max_pairs, "rows": rows}
    with atomic_path(os.path.join(out_dir, "report.json")) as tmp:
        with open(tmp, "w") as f:
            json.dump(meta, f, indent=1, default=str)
    with atomic_path(os.path.join(out_dir, "report.md")) as tmp:
        with open(tmp, "w") as f:
            f.write(markdown_table(rows, meta))
    plot_report(rows, os.path.join(out_dir, "report.png"))
    return rows


def _fmt(v, nd=4):
    if v is None:
        return "–"
    if isinstance(v, float):
        if not np.isfinite(v):
            return str(v)
        return f"{v:.{nd}g}"
    return str(v)


def markdown_table(rows, meta=None):
    """The report rows as a Markdown table."""
    lines = []
    if meta:
        lines.append(f"# Compression report: {meta.get('input')}\n")
        lines.append(f"{meta['size'][0]}×{meta['size'][1]} texels, {meta['n_views']} views × {meta['n_lights']} "
                     f"lights, input {meta['input_bytes']} bytes. Ratio = {meta['ratio_base']}. "
                     f"PSNR: {meta['psnr']}.\n")
    hdr = ["spec", "bytes", "ratio", "encode_s", "decode_s", "rmse", "rel_rmse", "psnr_db", "psnr_srgb_db",
           "ΔE00 mean", "ΔE00 p95"]
    lines.append("| " + " | ".join(hdr) + " |")
    lines.append("|" + "---|" * len(hdr))
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['spec']} | refused: {r['error']} |" + " |" * (len(hdr) - 2))
            continue
        vals = [r["spec"], r["bytes"], r["ratio"], r["encode_s"], r["decode_s"], r["rmse"], r["rel_rmse"],
                r["psnr_db"], r["psnr_srgb_db"], r["delta_e2000_mean"], r["delta_e2000_p95"]]
        lines.append("| " + " | ".join(_fmt(v) for v in vals) + " |")
    return "\n".join(lines) + "\n"


def pareto_front(x, y):
    """Indices of the points not dominated in (x, y) (both minimized), sorted by x."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    order = np.lexsort((y, x))
    front, best = [], np.inf
    for i in order:
        if y[i] < best:
            front.append(int(i))
            best = y[i]
    return front


def plot_report(rows, path):
    """RMSE against encode time, decode time and bytes; Pareto fronts marked. Written atomically."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    ok = [r for r in rows if "error" not in r and r.get("rmse") is not None]
    fig, axes = plt.subplots(1, 3, figsize=(17, 5.5))
    for ax, key, label in zip(axes, ("encode_s", "decode_s", "bytes"),
                              ("encode time [s]", "decode time [s]", "compressed size [bytes]")):
        xs = np.array([max(r[key], 1e-6) for r in ok])
        ys = np.array([max(r["rmse"], 1e-9) for r in ok])
        ax.scatter(xs, ys, s=22, c="tab:blue", zorder=2)
        if len(ok):
            fr = pareto_front(xs, ys)
            ax.step(xs[fr], ys[fr], where="post", c="tab:red", lw=1.2, zorder=1, label="Pareto front")
            ax.scatter(xs[fr], ys[fr], s=60, facecolors="none", edgecolors="tab:red", zorder=3)
            for r, x, y in zip(ok, xs, ys):
                ax.annotate(r["spec"], (x, y), fontsize=6, xytext=(3, 2), textcoords="offset points")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.legend(fontsize=8)
        ax.set_xlabel(label)
        ax.set_ylabel("RMSE (linear)")
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle("BTF compression: error against run time and size")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
