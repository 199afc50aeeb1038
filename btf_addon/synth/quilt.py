"""Efros–Freeman image quilting on ID maps, with the minimum-error boundary cut (seam §4.1).

Everything works on an appearance image ``E`` ``(h, w, D)`` (see ``appearance.py``) and produces an ID map
``S`` ``(H_out, W_out, 2)`` int32 of source texel ``(y, x)`` (internal order; the public API in
``__init__`` turns it into ``(x, y)``). Overlap errors are sums of squared appearance differences over the
already-filled texels of a patch footprint, for all patch positions at once by FFT cross-correlation.
"""
from __future__ import annotations

import numpy as np

from ..errors import BTFError


def min_error_cut(err):
    """Minimum-error vertical boundary cut through an overlap error surface (dynamic programming).

    Parameters
    ----------
    err : float ``(rows, cols)``, the error of choosing the new patch's texel instead of the old one
        (squared appearance difference between old and new at each overlap texel)

    Returns
    -------
    path : int64 ``(rows,)``: one column per row, consecutive columns differ by at most 1, minimising
        ``Σ_r err[r, path[r]]``. Texels left of the path keep the old patch, the path and right of it
        take the new one.
    """
    err = np.asarray(err, dtype=np.float64)
    rows, cols = err.shape
    cost = err.copy()
    back = np.zeros((rows, cols), dtype=np.int64)
    for r in range(1, rows):
        prev = cost[r - 1]
        left = np.concatenate([[np.inf], prev[:-1]])
        right = np.concatenate([prev[1:], [np.inf]])
        stack = np.stack([left, prev, right])           # predecessor at column c-1, c, c+1
        arg = np.argmin(stack, axis=0)
        back[r] = np.arange(cols) + arg - 1
        cost[r] += stack[arg, np.arange(cols)]
    path = np.empty(rows, dtype=np.int64)
    path[-1] = int(np.argmin(cost[-1]))
    for r in range(rows - 1, 0, -1):
        path[r - 1] = back[r, path[r]]
    return path


def path_cost(err, path):
    """``Σ_r err[r, path[r]]``."""
    return float(np.asarray(err, dtype=np.float64)[np.arange(len(path)), path].sum())


def _xcorr_valid(img_f, tmpl, shape):
    """``Σ_{i,j,d} tmpl[i,j,d]·img[u+i, v+j, d]`` for every valid (u, v): ``img_f`` is rfft2 of the image."""
    H, W = shape
    th, tw = tmpl.shape[:2]
    t = np.zeros((H, W) + tmpl.shape[2:], dtype=np.float64)
    t[:th, :tw] = tmpl
    tf = np.fft.rfft2(t, axes=(0, 1))
    prod = np.conj(tf) * img_f
    if prod.ndim == 3:
        prod = prod.sum(axis=2)
    c = np.fft.irfft2(prod, s=(H, W), axes=(0, 1))
    return c[:H - th + 1, :W - tw + 1]


class OverlapSearch:
    """All-positions overlap error of one exemplar, precomputed spectra (one FFT per query)."""

    def __init__(self, E):
        self.E = np.asarray(E, dtype=np.float64)
        self.shape = self.E.shape[:2]
        self.Ef = np.fft.rfft2(self.E, axes=(0, 1))
        self.E2f = np.fft.rfft2((self.E ** 2).sum(axis=2), axes=(0, 1))

    def errors(self, old, mask):
        """SSD over ``mask`` between ``old`` ``(ph, pw, D)`` and every exemplar patch, ``(h-ph+1, w-pw+1)``."""
        m = mask.astype(np.float64)
        o = np.where(mask[..., None], old, 0.0)
        e2 = _xcorr_valid(self.E2f, m, self.shape)
        eo = _xcorr_valid(self.Ef, o, self.shape)
        return np.maximum(e2 - 2 * eo + float((o ** 2).sum()), 0.0)


def _side_masks(err_full, filled, ov):
    """New-patch mask ``(ph, pw)`` from min-error cuts on each side whose strip is already filled."""
    ph, pw = filled.shape
    new = np.ones((ph, pw), dtype=bool)
    sides = []
    if filled[:, :ov].all():
        sides.append(("left", err_full[:, :ov]))
    if pw > ov and filled[:, pw - ov:].all():
        sides.append(("right", err_full[:, pw - ov:]))
    if filled[:ov, :].all():
        sides.append(("top", err_full[:ov, :].T))
    if ph > ov and filled[ph - ov:, :].all():
        sides.append(("bottom", err_full[ph - ov:, :].T))
    for name, e in sides:
        if name in ("right", "bottom"):
            e = e[:, ::-1]
        path = min_error_cut(e)
        keep_new = np.arange(e.shape[1])[None, :] >= path[:, None]   # (len, ov)
        if name in ("right", "bottom"):
            keep_new = keep_new[:, ::-1]
        if name == "left":
            new[:, :ov] &= keep_new
        elif name == "right":
            new[:, pw - ov:] &= keep_new
        elif name == "top":
            new[:ov, :] &= keep_new.T
        else:
            new[ph - ov:, :] &= keep_new.T
    return new | ~filled   # a texel nothing covers yet always takes the new patch


def _grid(size, patch, ov, wrap):
    """Patch origins along one axis and each patch's extent (extents differ by ≤ 1 when wrapping)."""
    step = patch - ov
    if wrap:
        # steps of at most patch - overlap, so every patch (step + overlap) fits the exemplar's patch size
        n = max(1, int(np.ceil(size / step)))
        starts = [int(round(i * size / n)) for i in range(n + 1)]
        return [(starts[i], starts[i + 1] - starts[i] + ov) for i in range(n)], size
    n = max(1, int(np.ceil((size - ov) / step)))
    return [(i * step, patch) for i in range(n)], (n - 1) * step + patch


def quilt(E, out_h, out_w, patch=24, overlap=None, tileable=False, tolerance=0.1, rng=None):
    """Quilt an ID map of ``(out_h, out_w)`` from appearance image ``E`` ``(h, w, D)``.

    Parameters
    ----------
    patch : patch side in texels (≤ the exemplar's smaller side)
    overlap : overlap width (default patch // 4)
    tileable : toroidal output: overlaps wrap around, so the result joins itself seamlessly
    tolerance : candidates within ``(1 + tolerance)·min error`` are picked from at random

    Returns ``S`` int32 ``(out_h, out_w, 2)`` source (y, x).
    """
    rng = np.random.default_rng(rng)
    h, w = E.shape[:2]
    ov = max(1, patch // 4) if overlap is None else int(overlap)
    if patch > min(h, w) or patch < 2 or not 0 < ov < patch:
        raise BTFError(f"quilting needs 2 ≤ patch ≤ the exemplar side {min(h, w)} and 0 < overlap < patch "
                       f"(patch {patch}, overlap {ov})")
    if tileable and min(out_h, out_w) < patch:
        raise BTFError(f"a tileable quilt needs an output of at least one patch ({patch}) per side, "
                       f"got {out_w}×{out_h}")
    ys, canvas_h = _grid(out_h, patch, ov, tileable)
    xs, canvas_w = _grid(out_w, patch, ov, tileable)
    maxp = max(max(e for _, e in ys), max(e for _, e in xs))
    if maxp > min(h, w):
        raise BTFError(f"the exemplar ({w}×{h}) is smaller than a patch ({maxp}) at this output size")
    search = OverlapSearch(E)
    S = np.full((canvas_h, canvas_w, 2), -1, dtype=np.int32)
    D = E.shape[2]
    for y0, ph in ys:
        for x0, pw in xs:
            ry = (np.arange(y0, y0 + ph) % canvas_h)
            rx = (np.arange(x0, x0 + pw) % canvas_w)
            cur = S[np.ix_(ry, rx)]                      # (ph, pw, 2)
            filled = cur[..., 0] >= 0
            if not filled.any():
                sy, sx = rng.integers(0, h - ph + 1), rng.integers(0, w - pw + 1)
                new = np.ones((ph, pw), dtype=bool)
            else:
                old = np.zeros((ph, pw, D))
                old[filled] = E[cur[filled][:, 0], cur[filled][:, 1]]
                err = search.errors(old, filled)
                thr = err.min() * (1 + tolerance) + 1e-12
                cand = np.argwhere(err <= thr)
                sy, sx = cand[rng.integers(len(cand))]
                newp = E[sy:sy + ph, sx:sx + pw].astype(np.float64)
                e_full = np.where(filled, ((newp - old) ** 2).sum(axis=2), 0.0)
                new = _side_masks(e_full, filled, ov)
            gy, gx = np.meshgrid(np.arange(sy, sy + ph), np.arange(sx, sx + pw), indexing="ij")
            src = np.stack([gy, gx], axis=-1).astype(np.int32)
            cur[new] = src[new]
            S[np.ix_(ry, rx)] = cur
    return np.ascontiguousarray(S[:out_h, :out_w])
