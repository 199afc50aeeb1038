"""Quantization of factor tables (seed §5.4.5).

Every linear-basis method stores values as ``Σ_j h_j(angle) g_j(space)``.
The angular factors ``h_j`` are the ones a renderer interpolates, so they
are quantized, each factor column with its own scale and bias::

    h_j(r) ≈ lo_j + span_j · q_j(r)        q_j ∈ [0, 1]  (u8 / u16)
    h_j(r) ≈ span_j · q_j(r)               q_j ∈ [-1, 1] (f16, span a power of two)

and the scale is folded into the spatial factors, the bias into a per-column
offset, so decoding stays one dot product plus an add::

    Σ_j h_j g_j  =  Σ_j q_j (span_j g_j)  +  Σ_j lo_j g_j
                 =  Σ_j q_j g'_j          +  offset

Spatial factors need no interpolation and stay floating point: float32 for
``f32`` and ``u16``, half for ``f16`` and ``u8``. Half overflow is avoided by
a per-column power-of-two scale on the half-stored spatial factors (exact:
it only shifts the exponent), kept in a float32 ``(k,)`` array.

Modes
-----
``f32``  angular float32, spatial float32 (no quantization)
``f16``  angular half in [-1, 1], spatial half (scaled)
``u16``  angular uint16 with scale/bias, spatial float32
``u8``   angular uint8 with scale/bias, spatial half (scaled)
"""
from __future__ import annotations

import numpy as np

from ..errors import BTFError

MODES = ("f32", "f16", "u16", "u8")
_LEVELS = {"u8": 255.0, "u16": 65535.0}
_STORE = {"u8": np.uint8, "u16": np.uint16}
HALF_SAFE = 2.0 ** 14          # spatial magnitudes are scaled below this (half max 65504)


def check_mode(mode):
    """Validate a quantization mode; ``None`` means ``f32``."""
    if mode is None:
        return "f32"
    if mode not in MODES:
        raise BTFError(f"unknown quantization {mode!r}; choose from {', '.join(MODES)}")
    return mode


def quantize_columns(h, mode):
    """Quantize factor columns along axis -2.

    Parameters
    ----------
    h : float array (..., rows, k)
    mode : one of MODES

    Returns
    -------
    stored : array (..., rows, k) of the mode's storage dtype
    lo, span : float64 (..., k) with ``h ≈ lo + span * dequantize(stored)``
    """
    h = np.asarray(h, dtype=np.float64)
    bshape = h.shape[:-2] + h.shape[-1:]
    if mode == "f32":
        return h.astype(np.float32), np.zeros(bshape), np.ones(bshape)
    if mode == "f16":
        amax = np.abs(h).max(axis=-2) if h.shape[-2] else np.zeros(bshape)
        # power of two ≥ max|h|: the division is exact, the mantissa keeps 11 bits
        span = np.exp2(np.ceil(np.log2(np.maximum(amax, 1e-30))))
        q = np.clip(h / span[..., None, :], -1.0, 1.0).astype(np.float16)
        return q, np.zeros(bshape), span
    levels = _LEVELS[mode]
    lo = h.min(axis=-2)
    span = h.max(axis=-2) - lo
    span = np.where(span > 0, span, 1.0)
    q = np.rint(np.clip((h - lo[..., None, :]) / span[..., None, :], 0.0, 1.0) * levels)
    return q.astype(_STORE[mode]), lo, span


def dequantize(stored):
    """Stored angular factors -> float32 normalized values (the q of the module docstring)."""
    if stored.dtype == np.uint8:
        return stored.astype(np.float32) * np.float32(1 / 255.0)
    if stored.dtype == np.uint16:
        return stored.astype(np.float32) * np.float32(1 / 65535.0)
    return np.asarray(stored, dtype=np.float32)


def store_spatial(g, mode):
    """Spatial factors ``(..., k)`` -> (stored, scale (k,) float32); ``g ≈ stored * scale``."""
    g = np.asarray(g, dtype=np.float64)
    k = g.shape[-1]
    if mode in ("f32", "u16"):
        return g.astype(np.float32), np.ones(k, dtype=np.float32)
    amax = np.abs(g.reshape(-1, k)).max(axis=0) if g.size else np.zeros(k)
    # a power of two per column puts the largest magnitude just below HALF_SAFE: no overflow, and tiny
    # factors keep their 11 mantissa bits instead of flushing to half's subnormals
    scale = np.where(amax > 0, np.exp2(np.clip(np.ceil(np.log2(np.maximum(amax, 1e-300) / HALF_SAFE)), -126, 127)),
                     1.0)
    return (g / scale).astype(np.float16), scale.astype(np.float32)


def pack(arrays, prefix, h, g, mode, lo_index=None):
    """Quantize angular ``h``, fold scale/bias into spatial ``g``, store under ``prefix``.

    Parameters
    ----------
    arrays : dict to fill (name -> ndarray)
    h : float (..., rows, k) angular factors (leading batch axes allowed)
    g : float (cols, ..., k) spatial factors
    lo_index : callable or None
        Maps the per-factor ``(…, k)`` arrays of ``h``'s batch axes to arrays
        broadcastable against ``g``; None means ``h`` has no batch axes.

    Stores ``{prefix}h`` (quantized angular), ``{prefix}g`` (spatial with
    the span folded in), ``{prefix}gs`` (spatial scale (k,)) and
    ``{prefix}o`` (offset, g's shape without the last axis, float32) when
    any bias is non-zero.
    """
    hq, lo, span = quantize_columns(h, mode)
    if lo_index is not None:
        lo_b, span_b = lo_index(lo), lo_index(span)
    else:
        lo_b, span_b = lo, span
    g = np.asarray(g, dtype=np.float64)
    gs, gscale = store_spatial(g * span_b, mode)
    arrays[prefix + "h"] = hq
    arrays[prefix + "g"] = gs
    arrays[prefix + "gs"] = gscale
    if np.any(lo != 0):
        arrays[prefix + "o"] = (g * lo_b).sum(axis=-1).astype(np.float32)
    return arrays


def angular(arrays, prefix, index=None):
    """Dequantized angular factors ``{prefix}h[index]`` as float32."""
    h = arrays[prefix + "h"]
    return dequantize(h if index is None else h[index])


def spatial(arrays, prefix, index=None):
    """Spatial factors (float32, scale applied) and the offset (or None) at ``index``."""
    g = arrays[prefix + "g"]
    g = g if index is None else g[index]
    g = g.astype(np.float32) * arrays[prefix + "gs"]
    o = arrays.get(prefix + "o")
    if o is not None:
        o = np.asarray(o if index is None else o[index], dtype=np.float32)
    return g, o


# ---------------------------------------------------------------------------
# whole-array quantization for parameter maps (Lafortune family, per-texel tables)
# ---------------------------------------------------------------------------

def quantize_array(a, mode):
    """Quantize an array with one scale/bias per entry of its last axis (one for ≤ 1-D arrays).

    Returns
    -------
    stored : dict suffix -> ndarray. ``{"": a}`` (float32) for f32; else
        ``"_q"`` (storage dtype), ``"_span"`` (k,) float32 and, for u8/u16,
        ``"_lo"`` (k,) float32. Store each as ``name + suffix``.
    err : dict ``rmse``, ``max_abs``, ``rel`` of the dequantized array.
    """
    mode = check_mode(mode)
    a = np.asarray(a, dtype=np.float32)
    if mode == "f32":
        return {"": a}, {"rmse": 0.0, "max_abs": 0.0, "rel": 0.0}
    if not np.all(np.isfinite(a)):
        raise BTFError("refusing to quantize NaN/Inf values")
    cols = a.reshape(-1, a.shape[-1]) if a.ndim >= 2 else a.reshape(-1, 1)
    q, lo, span = quantize_columns(cols, mode)
    stored = {"_q": q.reshape(a.shape), "_span": span.astype(np.float32)}
    if mode != "f16":
        stored["_lo"] = lo.astype(np.float32)
    back = _deq_cols(stored, cols.shape).reshape(a.shape)
    d = back.astype(np.float64) - a
    nrm = float(np.sqrt((a.astype(np.float64) ** 2).mean())) if a.size else 0.0
    rmse = float(np.sqrt((d ** 2).mean())) if a.size else 0.0
    return stored, {"rmse": rmse, "max_abs": float(np.abs(d).max(initial=0.0)),
                    "rel": rmse / nrm if nrm > 0 else 0.0}


def _deq_cols(stored, shape2):
    q = dequantize(np.asarray(stored["_q"]).reshape(shape2))
    lo = stored.get("_lo")
    out = q * stored["_span"].astype(np.float32)
    return out if lo is None else out + lo.astype(np.float32)


def dequantize_array(arrays, name):
    """Inverse of ``quantize_array`` for the entries ``name + suffix`` of ``arrays``: float32."""
    if name in arrays:
        return np.asarray(arrays[name], dtype=np.float32)
    try:
        q = np.asarray(arrays[name + "_q"])
        stored = {"_q": q, "_span": np.asarray(arrays[name + "_span"])}
    except KeyError:
        raise BTFError(f"array {name!r} missing from the container") from None
    if name + "_lo" in arrays:
        stored["_lo"] = np.asarray(arrays[name + "_lo"])
    shape2 = (-1, q.shape[-1]) if q.ndim >= 2 else (-1, 1)
    return _deq_cols(stored, shape2).reshape(q.shape)
