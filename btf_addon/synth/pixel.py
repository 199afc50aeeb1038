"""Pixel-based synthesis: multi-resolution neighbourhood matching (Wei–Levoy) with k-coherence search.

Per level (coarse to fine, exemplar box-filtered by 2 per level):
1. the ID map of the coarser level is upsampled (each source texel s becomes 2s + child offset);
2. ``passes`` correction passes, each of 4 interleaved sub-passes (texels with one (y mod 2, x mod 2)
   parity at a time, so a texel sees its neighbours' updated sources — the order-independent scheme of
   Lefebvre & Hoppe 2005): every texel p gets the candidate whose exemplar neighbourhood is nearest to
   p's current output neighbourhood.

A coherence bias ``kappa`` (Ashikhmin 2001): a candidate that jumps elsewhere in the sample must beat the
plain continuation of a neighbour by a factor ``1 + kappa`` (default 1: on the 64² leather sample it
cuts the share of seam pairs from 26 % to 12 % and the exemplar-coherence distance by 20 %).

Neighbourhoods are ``(2r+1)²`` texels of the appearance image, reduced per texel to ``d`` PCA channels and
then per neighbourhood to ``m`` PCA dimensions (the exemplar's own PCA at that level).

k-coherence (Tong et al. 2002): for every exemplar texel, its ``k`` nearest exemplar texels by neighbourhood
distance (itself first, others at least r apart) are precomputed. The candidates of p are, for each of its
3×3 output neighbours q = p + δ with source s = S[q], the k-coherence set of s shifted by −δ: 9k candidates.

Complexity (n_ex exemplar texels, n_out output texels, per level): precomputation O(n_ex²·m) time and
O(n_ex·k) memory for the k-coherence sets (blocked, so O(block·n_ex) extra); each pass O(n_out·9k·m)
for matching plus O(n_out·(2r+1)²·d·m) for the output neighbourhood projections. State: the ID map
``(n_out, 2)`` int32 and the sets ``(n_ex, k, 2)``; no search tree.

Toroidal option: output neighbourhoods wrap around the output, so its last column is matched against its
first — the output tiles seamlessly. The exemplar's border is replicated (a candidate sliding past it is
clamped back).
"""
from __future__ import annotations

import numpy as np

from ..errors import BTFError


def _pca(X, dims):
    """Mean ``(n,)`` and basis ``(n, dims)`` of rows ``X`` ``(N, n)``."""
    mu = X.mean(axis=0)
    Xc = X - mu
    cov = Xc.T @ Xc / max(len(X), 1)
    w, v = np.linalg.eigh(cov)
    return mu, v[:, ::-1][:, :min(dims, X.shape[1])]


def _stack(F, r, wrap):
    """``(H, W, (2r+1)², D)`` neighbourhoods of every texel (wrap around, or the border replicated)."""
    H, W, D = F.shape
    P = np.pad(F, ((r, r), (r, r), (0, 0)), mode="wrap" if wrap else "edge")
    k = 2 * r + 1
    out = np.empty((H, W, k * k, D), dtype=F.dtype)
    for i in range(k):
        for j in range(k):
            out[:, :, i * k + j] = P[i:i + H, j:j + W]
    return out.reshape(H, W, k * k * D)


def _downsample(E):
    h, w = (E.shape[0] // 2) * 2, (E.shape[1] // 2) * 2
    E = E[:h, :w]
    return 0.25 * (E[0::2, 0::2] + E[1::2, 0::2] + E[0::2, 1::2] + E[1::2, 1::2])


def _kcoherence(N, k, r, block=1024):
    """k nearest exemplar texels ``(h, w, k, 2)`` (y, x) by neighbourhood ``N`` ``(h, w, m)``; self first."""
    h, w, m = N.shape
    X = N.reshape(-1, m).astype(np.float32)
    xx = (X.astype(np.float64) ** 2).sum(1)
    ys, xs = np.divmod(np.arange(h * w), w)
    interior = (ys >= r) & (ys < h - r) & (xs >= r) & (xs < w - r)
    out = np.empty((h * w, k), dtype=np.int64)
    for a in range(0, h * w, block):
        b = min(a + block, h * w)
        d2 = xx[a:b, None] + xx[None, :] - 2.0 * (X[a:b] @ X.T)
        # texels within r of the query are its own neighbourhood shifted: keep them out, so the set offers
        # genuinely different places of the sample (self is put back first)
        near = (np.abs(ys[a:b, None] - ys[None, :]) <= r) & (np.abs(xs[a:b, None] - xs[None, :]) <= r)
        d2[near] = np.inf
        # border texels' neighbourhoods are partly made up (replicated border): never offer them as similar
        d2[:, ~interior] = np.inf
        kk = min(k - 1, h * w - 1)
        if kk > 0:
            part = np.argpartition(d2, kk - 1, axis=1)[:, :kk]
            order = np.take_along_axis(d2, part, 1).argsort(axis=1)
            part = np.take_along_axis(part, order, 1)
        else:
            part = np.zeros((b - a, 0), dtype=np.int64)
        sel = np.concatenate([np.arange(a, b)[:, None], part], axis=1)
        if sel.shape[1] < k:
            sel = np.concatenate([sel, np.repeat(sel[:, :1], k - sel.shape[1], 1)], axis=1)
        out[a:b] = sel
    return np.stack(np.divmod(out, w), axis=-1).reshape(h, w, k, 2)


def _causal_scan(El, K, sh, sw, r, tileable, rng):
    """Wei–Levoy scan-line synthesis of the coarsest level: each texel, in raster order, takes the
    k-coherence candidate of its already-synthesized neighbours whose causal (L-shaped) neighbourhood
    matches best. Sequential, so the phase of a structure propagates over the whole output (what the
    parallel passes alone cannot do); the coarsest level is small, so the Python loop stays cheap.
    """
    eh, ew = El.shape[:2]
    S = np.full((sh, sw, 2), -1, dtype=np.int64)
    # every already-synthesized texel of the neighbourhood counts: in raster order that is the causal
    # L-shape, and for a toroidal output also what wraps around onto the first rows and columns
    causal = [(dy, dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1) if (dy, dx) != (0, 0)]
    cand_offs = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]
    off = np.array(causal)
    for y in range(sh):
        for x in range(sw):
            qy, qx = y + off[:, 0], x + off[:, 1]
            if tileable:
                qy, qx = qy % sh, qx % sw
            ok = (qy >= 0) & (qy < sh) & (qx >= 0) & (qx < sw)
            qy, qx = np.clip(qy, 0, sh - 1), np.clip(qx, 0, sw - 1)
            ok &= S[qy, qx, 0] >= 0
            cands = [np.array([[rng.integers(eh), rng.integers(ew)]])]
            for dy, dx in cand_offs:
                ny, nx = y + dy, x + dx
                if tileable:
                    ny, nx = ny % sh, nx % sw
                if 0 <= ny < sh and 0 <= nx < sw and S[ny, nx, 0] >= 0:
                    c = K[S[ny, nx, 0], S[ny, nx, 1]] - np.array([dy, dx])
                    cands.append(c[(c[:, 0] >= 0) & (c[:, 0] < eh) & (c[:, 1] >= 0) & (c[:, 1] < ew)])
            C = np.concatenate(cands, axis=0)
            if not ok.any():
                S[y, x] = C[0]
                continue
            o = El[S[qy[ok], qx[ok], 0], S[qy[ok], qx[ok], 1]]                      # (n, d)
            cy = np.clip(C[:, None, 0] + off[ok][None, :, 0], 0, eh - 1)
            cx = np.clip(C[:, None, 1] + off[ok][None, :, 1], 0, ew - 1)
            d = ((El[cy, cx] - o[None]) ** 2).sum(axis=(1, 2))
            S[y, x] = C[int(d.argmin())]
    return S


def _best_candidates(El, Nx, K, S, YY, XX, r, nmu, nbasis, tileable, offs, kappa=0.0):
    """The best k-coherence candidate ``(n, 2)`` for output texels ``(YY, XX)`` given the ID map ``S``."""
    sh, sw = S.shape[:2]
    eh, ew = El.shape[:2]

    def neighbour(dy, dx):
        qy, qx = YY + dy, XX + dx
        if tileable:
            return qy % sh, qx % sw
        return np.clip(qy, 0, sh - 1), np.clip(qx, 0, sw - 1)

    # the output neighbourhood, in the layout of ``_stack`` (row-major offsets, then channels), projected
    cols = []
    for i in range(-r, r + 1):
        for j in range(-r, r + 1):
            qy, qx = neighbour(i, j)
            cols.append(El[S[qy, qx, 0], S[qy, qx, 1]])
    No = ((np.concatenate(cols, axis=1) - nmu) @ nbasis).astype(np.float32)
    cands = []
    for dy, dx in offs:
        qy, qx = neighbour(dy, dx)
        c = K[S[qy, qx, 0], S[qy, qx, 1]]                        # (n, k, 2)
        # Tong et al.: q's source's similar texels, shifted back by q - p; one that falls off the exemplar
        # is replaced by p's own current source
        cy = c[..., 0] - (dy if tileable else (qy - YY)[:, None])
        cx = c[..., 1] - (dx if tileable else (qx - XX)[:, None])
        bad = (cy < 0) | (cy >= eh) | (cx < 0) | (cx >= ew)
        cy = np.where(bad, S[YY, XX, 0][:, None], cy)
        cx = np.where(bad, S[YY, XX, 1][:, None], cx)
        cands.append(np.stack([cy, cx], -1))
    C = np.concatenate(cands, axis=1)                           # (n, 9k, 2)
    d = ((Nx[C[..., 0], C[..., 1]] - No[:, None, :]) ** 2).sum(-1)
    if kappa:
        # Ashikhmin's coherence bias: a jump to another place of the sample (entries 1.. of a k-set) must
        # beat the plain continuation (entry 0) by a factor 1 + kappa
        k = K.shape[2]
        d[:, np.arange(C.shape[1]) % k != 0] *= 1.0 + kappa
    return C[np.arange(len(C)), d.argmin(axis=1)]


def pixel_synthesis(E, out_h, out_w, radius=2, k=4, levels=None, passes=2, tileable=False, texel_dims=6,
                    neigh_dims=24, rng=None, chunk=16384, kappa=0.0):
    """Synthesize an ID map ``(out_h, out_w, 2)`` int32 (source (y, x)) from appearance image ``E`` ``(h, w, D)``.

    ``levels`` (default: as many as keep the coarsest exemplar ≥ 16 texels and, when ``tileable``, the
    output divisible by 2^(levels-1)).
    """
    rng = np.random.default_rng(rng)
    h, w = E.shape[:2]
    nb = 2 * radius + 1
    if min(h, w) < nb + 2:
        raise BTFError(f"pixel synthesis needs an exemplar of at least {nb + 2}×{nb + 2} texels for "
                       f"{nb}×{nb} neighbourhoods (got {w}×{h})")
    E = np.asarray(E, dtype=np.float32)
    mu, basis = _pca(E.reshape(-1, E.shape[2]).astype(np.float64), texel_dims)
    Er = ((E.reshape(-1, E.shape[2]) - mu) @ basis).astype(np.float32).reshape(h, w, -1)
    if levels is None:
        levels = 1
        while min(h, w) >> levels >= max(16, nb + 2) and (not tileable or (out_h % (1 << levels) == 0
                                                                             and out_w % (1 << levels) == 0)):
            levels += 1
    pyr = [Er]
    for _ in range(levels - 1):
        pyr.append(_downsample(pyr[-1]))
    pyr = pyr[::-1]                                   # coarse -> fine
    S = None
    offs = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]
    for lvl, El in enumerate(pyr):
        eh, ew = El.shape[:2]
        sh = -(-out_h // (1 << (levels - 1 - lvl)))
        sw = -(-out_w // (1 << (levels - 1 - lvl)))
        Nx_full = _stack(El, radius, wrap=False).reshape(eh * ew, -1).astype(np.float64)
        nmu, nbasis = _pca(Nx_full, neigh_dims)
        Nx = ((Nx_full - nmu) @ nbasis).astype(np.float32).reshape(eh, ew, -1)
        K = _kcoherence(Nx, k, radius)
        if S is None:
            S = _causal_scan(El, K, sh, sw, radius, tileable, rng)
        else:
            up = 2 * S[np.arange(sh)[:, None] // 2, np.arange(sw)[None, :] // 2]
            up[..., 0] += (np.arange(sh) % 2)[:, None]
            up[..., 1] += (np.arange(sw) % 2)[None, :]
            S = np.stack([np.clip(up[..., 0], 0, eh - 1), np.clip(up[..., 1], 0, ew - 1)], -1)
        for _ in range(passes):
            for py in (0, 1):
                for px in (0, 1):
                    ys = np.arange(py, sh, 2)
                    xs = np.arange(px, sw, 2)
                    if not len(ys) or not len(xs):
                        continue
                    YY, XX = np.meshgrid(ys, xs, indexing="ij")
                    YY, XX = YY.ravel(), XX.ravel()
                    best = np.empty((len(YY), 2), dtype=np.int64)
                    for a in range(0, len(YY), chunk):
                        best[a:a + chunk] = _best_candidates(El, Nx, K, S, YY[a:a + chunk], XX[a:a + chunk],
                                                             radius, nmu, nbasis, tileable, offs, kappa)
                    S[YY, XX] = best          # a sub-pass reads the sources as they were when it began
    return np.ascontiguousarray(S[:out_h, :out_w].astype(np.int32))
