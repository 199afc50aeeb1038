"""What the report's figures, tables and page share about its rows: measures, flags' text, the Pareto
front, number formats. Below report.py and its plot/HTML/ETA modules, importing none of them."""
from __future__ import annotations

import numpy as np

ERROR_MEASURES = {"rmse": "RMSE", "delta_e2000_mean": "ΔE00 mean", "delta_e2000_p95": "ΔE00 p95"}


FLAG_TEXT = {
    "larger_than_input": "compressed output larger than the input",
    "not_converged": "LM fits ran out of iterations",
    "quantization_dominated": "error dominated by quantization",
    "nonfinite": "decoded NaN/Inf values (counted as 0)",
}


def flag_notes(row):
    """Human-readable text of a row's flags, with the numbers behind them."""
    notes = []
    for f in row.get("flags") or []:
        t = FLAG_TEXT.get(f, f)
        if f == "larger_than_input" and row.get("ratio"):
            t += f" (ratio {row['ratio']:.2g})"
        elif f == "not_converged":
            t += f" ({100 * row['fit']['max_iterations_fraction']:.0f} % of the fits)"
        elif f == "quantization_dominated":
            t += f" (quantization {row['quant_rel']:.3g} of a relative RMSE {row['rel_rmse']:.3g})"
        elif f == "nonfinite":
            t += f" ({row['nonfinite']} values)"
        notes.append(t)
    return notes


def fmt_bytes(b):
    """Decimal megabytes/kilobytes, as in "2 MB"."""
    if b >= 1e6:
        return f"{b / 1e6:.3g} MB"
    if b >= 1e3:
        return f"{b / 1e3:.3g} kB"
    return f"{b:.0f} B"


def fmt_seconds(s):
    if s is None or not np.isfinite(s):
        return "?"
    if s < 60:
        return f"{s:.0f} s" if s >= 10 else f"{s:.1f} s"
    m, sec = divmod(int(round(s)), 60)
    if m < 60:
        return f"{m}:{sec:02d} min"
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{sec:02d} h"


def budget_label(b, x_key):
    return f"≤ {fmt_bytes(b)}" if x_key == "bytes" else f"≤ {fmt_seconds(b)} encode"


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
