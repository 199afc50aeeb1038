"""Efros–Freeman image quilting on ID maps, with the minimum-error boundary cut (seam §4.1).

Everything works on an appearance image ``E`` ``(h, w, D)`` (see ``appearance.py``) and produces an ID map
``S`` ``(H_out, W_out, 2)`` int32 of source texel ``(y, x)`` (internal order; the public API in
``__init__`` turns it into ``(x, y)``). Overlap errors are sums of squared appearance differences over the
already-filled texels of a patch footprint, for all patch positions at once by FFT cross-correlation
(1-D spectra of the exemplar precomputed, the strips of the overlap correlated along their length; see
``OverlapSearch``).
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
    # plain Python over lists: overlaps are a few columns wide, where per-row numpy calls cost more than
    # the rows·cols scalar steps themselves
    e = err.tolist()
    prev = e[0]
    back = [[0] * cols]
    inf = float("inf")
    for r in range(1, rows):
        row, cur, arg = e[r], [0.0] * cols, [0] * cols
        for c in range(cols):
            # predecessors c-1, c, c+1; on ties the leftmost
            best, a = (prev[c - 1], c - 1) if c > 0 else (inf, c)
            if prev[c] < best:
                best, a = prev[c], c
            if c + 1 < cols and prev[c + 1] < best:
                best, a = prev[c + 1], c + 1
            cur[c] = row[c] + best
            arg[c] = a
        back.append(arg)
        prev = cur
    path = np.empty(rows, dtype=np.int64)
    path[-1] = int(np.argmin(prev))
    for r in range(rows - 1, 0, -1):
        path[r - 1] = back[r][path[r]]
    return path


def path_cost(err, path):
    """``Σ_r err[r, path[r]]``."""
    return float(np.asarray(err, dtype=np.float64)[np.arange(len(path)), path].sum())


class OverlapSearch:
    """All-positions overlap error of one exemplar ``E`` ``(h, w, D)`` against a masked patch.

    ``SSD(u, v) = Σ_t m_t |E[(u, v) + t]|² − 2 Σ_t o_t·E[(u, v) + t] + Σ_t |o_t|²``: both sums are one
    correlation of the augmented template ``(o, −½ m)`` with the augmented exemplar ``(E, |E|²)``
    ``(h, w, D + 1)``. The overlaps of quilting are strips, so the template is split into *rows* (those
    more than half covered: the top and bottom strips) correlated by FFT along x, and *columns* (what is
    left: the left and right strips) by FFT along y, each with the exemplar's 1-D spectra precomputed:
    per query ``O((n_rows + n_cols)·h·w/2·(D + 1))`` products (n_rows + n_cols = 2·overlap for an L-shaped
    overlap) and 1-D FFTs of those rows and columns only, instead of 2-D FFTs of a ``(h, w, D)`` template.
    Exact (float64) for any mask; memory two complex ``(h, w/2+1, D+1)`` spectra.
    """

    def __init__(self, E):
        E = np.asarray(E, dtype=np.float64)
        self.shape = E.shape[:2]
        aug = np.concatenate([E, (E ** 2).sum(axis=2, keepdims=True)], axis=2)        # (h, w, D+1)
        # (frequency, position, channel): a query reads contiguous runs of positions per frequency
        self.row_spec = np.ascontiguousarray(np.fft.rfft(aug, axis=1).transpose(1, 0, 2))   # (w/2+1, h, D+1)
        self.col_spec = np.ascontiguousarray(np.fft.rfft(aug, axis=0))                       # (h/2+1, w, D+1)

    def errors(self, old, mask):
        """SSD over ``mask`` ``(ph, pw)`` between ``old`` ``(ph, pw, D)`` and every exemplar patch,
        ``(h-ph+1, w-pw+1)`` (index = the candidate patch's top-left texel)."""
        H, W = self.shape
        ph, pw = mask.shape
        U, V = H - ph + 1, W - pw + 1
        o = np.where(mask[..., None], old, 0.0)
        t = np.concatenate([o, -0.5 * mask[..., None].astype(np.float64)], axis=2)       # (ph, pw, D+1)
        by_row = mask.sum(axis=1) * 2 > pw
        cross = np.zeros((U, V))
        rows = np.flatnonzero(by_row & mask.any(axis=1))
        if len(rows):
            tr = np.conj(np.fft.rfft(t[rows], n=W, axis=1))                   # (n_rows, w/2+1, D+1)
            acc = np.zeros((self.row_spec.shape[0], U), dtype=np.complex128)
            for n, i in enumerate(rows):
                acc += np.matmul(self.row_spec[:, i:i + U], tr[n][:, :, None])[..., 0]
            cross += np.fft.irfft(acc, n=W, axis=0)[:V].T
        rest = np.where(by_row[:, None, None], 0.0, t)
        cols = np.flatnonzero(mask[~by_row].any(axis=0))
        if len(cols):
            tc = np.conj(np.fft.rfft(rest[:, cols], n=H, axis=0))             # (h/2+1, n_cols, D+1)
            acc = np.zeros((self.col_spec.shape[0], V), dtype=np.complex128)
            for n, j in enumerate(cols):
                acc += np.matmul(self.col_spec[:, j:j + V], tc[:, n, :, None])[..., 0]
            cross += np.fft.irfft(acc, n=H, axis=0)[:U]
        return np.maximum(float((o ** 2).sum()) - 2.0 * cross, 0.0)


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
