"""Per-texel factorizations (seed §3.2.1): SVD (eq. 8), homomorphic (eq. 9), chained (eq. 10).

Every texel's ABRDF is factorized on its own, so these methods ignore
inter-texel coherence. Each takes ``clusters=K`` to share factors among
texels as Suykens et al. do for CMF: the light-side factors of all texels
are clustered by k-means into an atlas of K factor sets, every texel keeps
an index into the atlas and its own (refitted) view-side factors. Without
``clusters`` every texel is its own cluster (labels = identity), so the two
cases share one decoder.

Projections: π1 = view direction, π2 = light direction (eq. 8; HF and CMF
add a half-vector term): with measured data, a "2-D function of the view"
is a table over the measured views.
"""
from __future__ import annotations

import numpy as np

from ..errors import BTFError
from . import quant as qz
from .base import Compressed, register_method
from .linear import (_kmeanspp, _quant_report, base_kwargs, column_blocks, float_param, int_param,
                     pair_rows, scaled_view, texel_index)


# ---------------------------------------------------------------------------
# shared pieces
# ---------------------------------------------------------------------------

def half_angles(views, lights):
    """θ_h (angle of the half vector to the normal) and θ_d (light to half vector) of every measured pair.

    Returns two float64 arrays ``(n_views · n_lights,)`` in radians, row order r = v·nL + l.
    """
    v = views.vectors[:, None, :]
    l = lights.vectors[None, :, :]
    h = v + l
    n = np.linalg.norm(h, axis=-1, keepdims=True)
    # v = -l (impossible above the horizon) would leave h undefined: use the normal
    h = np.where(n > 1e-9, h / np.maximum(n, 1e-300), np.array([0.0, 0.0, 1.0]))
    th = np.arccos(np.clip(h[..., 2], -1, 1)).ravel()
    td = np.arccos(np.clip((h * l).sum(-1), -1, 1)).ravel()
    return th, td


def angle_bins(theta, n_bins, sqrt_map=False):
    """Bin angles in [0, π/2] into ``n_bins`` (square-root spacing puts more bins near 0)."""
    u = np.clip(theta / (np.pi / 2), 0.0, 1.0)
    if sqrt_map:
        u = np.sqrt(u)
    return np.minimum((u * n_bins).astype(np.int64), n_bins - 1)


def _sign_fix(h, g):
    """Make every factor column's sum ≥ 0 (flip its partner): a canonical sign for clustering."""
    s = np.where(h.sum(axis=-2, keepdims=True) < 0, -1.0, 1.0)
    return h * s, g * s


def kmeans(X, k, rng, iters=20):
    """Lloyd's k-means with k-means++ seeds; empty clusters re-seeded with the farthest points.

    X (n, d) -> labels (n,) int64, centers (k, d).
    """
    k = min(k, len(X))
    centers = _kmeanspp(X, k, rng)
    labels = np.zeros(len(X), dtype=np.int64)
    for _ in range(iters):
        d2 = (X ** 2).sum(1)[:, None] - 2 * X @ centers.T + (centers ** 2).sum(1)[None]
        new = np.argmin(d2, axis=1)
        best = d2[np.arange(len(X)), new]
        counts = np.bincount(new, minlength=k)
        empty = np.nonzero(counts == 0)[0]
        if len(empty):
            far = np.argsort(best)[::-1][: len(empty)]
            new[far] = empty
        done = np.array_equal(new, labels)
        labels = new
        sums = np.zeros_like(centers)
        np.add.at(sums, labels, X)
        counts = np.bincount(labels, minlength=k)
        centers = sums / np.maximum(counts, 1)[:, None]
        if done:
            break
    return labels, centers


def _texel_blocks(btf):
    """Yield ``(t0, t1, A)`` with A the ABRDFs of texels t0:t1 as ``(T_b, n_views, C, n_lights)`` float32."""
    nv, nl, C = btf.n_views, btf.n_lights, btf.n_channels
    for y0, y1, xb in column_blocks(btf, max_bytes=64 << 20):
        x = xb.reshape(nv, nl, -1, C)
        yield y0 * btf.width, y1 * btf.width, np.ascontiguousarray(x.transpose(2, 0, 3, 1))


def _svd_stage(A, c):
    """Rank-c SVD of each texel's (nv·C × nl) matrix: light factors (T, nl, c), view factors (T, nv·C, c)."""
    T, nv, C, nl = A.shape
    M = A.reshape(T, nv * C, nl)
    gram = np.matmul(M.transpose(0, 2, 1), M).astype(np.float64)
    w, U = np.linalg.eigh(gram)
    h = U[:, :, ::-1][:, :, :c]
    g = np.matmul(M.astype(np.float64), h)
    return _sign_fix(h, g)


def _clusters_param(clusters, n, path):
    if clusters is None:
        return None, {}
    K0 = int_param("clusters", clusters, 1, 1 << 16, path)
    K = min(K0, n)
    return K, ({"clusters_capped": K0} if K < K0 else {})


# ---------------------------------------------------------------------------
# SVD (eq. 8)
# ---------------------------------------------------------------------------

class _AtlasSVD(Compressed):
    """Decoder of ``Σ_j g_{x,j}(v, c) h_{k(x),j}(l)`` (+ offset) with an atlas of light factors.

    Arrays: ``h`` (K, n_lights, c) light factors (quantized), ``labels`` (H·W,),
    ``g`` (H·W, n_views, C, c) view factors with the scale folded in, ``gs``,
    ``o`` (H·W, n_views, C) offset from the quantizer's bias.
    """

    def _svd_part(self, iv, il, t):
        lab = self.arrays["labels"][t]
        h = qz.dequantize(self.arrays["h"][lab[:, None], il[None, :]])          # (T, N, c)
        g = self.arrays["g"][t[:, None], iv[None, :]].astype(np.float32) * self.arrays["gs"]   # (T, N, C, c)
        out = np.einsum("tncj,tnj->ntc", g, h)
        o = self.arrays.get("o")
        if o is not None:
            out += np.asarray(o[t[:, None], iv[None, :]], dtype=np.float32).transpose(1, 0, 2)
        return out

    def decode_measured(self, iv, il, texels=None):
        iv, il, _ = pair_rows(self, iv, il)
        t = texel_index(self, texels)
        t = np.arange(self.n_texels) if t is None else t
        return np.ascontiguousarray(self._svd_part(iv, il, t), dtype=np.float32)


def _fit_svd_atlas(btf, c, K, rng, kmeans_iters=20):
    """Per-texel SVD, optionally with clustered light factors. Returns h_atlas, labels, g (T, nv, C, c), info."""
    nt, nv, nl, C = btf.n_texels, btf.n_views, btf.n_lights, btf.n_channels
    H = np.zeros((nt, nl, c))
    G = np.zeros((nt, nv * C, c))
    for t0, t1, A in _texel_blocks(btf):
        H[t0:t1], G[t0:t1] = _svd_stage(A, c)
    info = {}
    if K is None:
        labels = np.arange(nt)
        atlas = H
    else:
        labels, centers = kmeans(H.reshape(nt, nl * c), K, rng, kmeans_iters)
        atlas = np.stack([np.linalg.qr(cn.reshape(nl, c))[0] for cn in centers])
        # refit the view factors for the shared light factors: least squares, the atlas is orthonormal
        for t0, t1, A in _texel_blocks(btf):
            M = A.reshape(t1 - t0, nv * C, nl).astype(np.float64)
            G[t0:t1] = np.matmul(M, atlas[labels[t0:t1]])
        info["atlas_size"] = int(len(atlas))
    return atlas, labels, G.reshape(nt, nv, C, c), info


def _svd_arrays(atlas, labels, G, md):
    a = qz.pack({}, "", atlas, G, md, lo_index=lambda v: v[labels][:, None, None, :])
    a["labels"] = labels.astype(np.int32)
    return a


@register_method("svd")
class PerTexelSVD(_AtlasSVD):
    """Per-texel SVD, eq. 8: ``B_x(v, l) ≈ Σ_j g_{x,j}(v) h_{x,j}(l)`` (g RGB, h grey)."""

    @classmethod
    def encode(cls, btf, components=2, clusters=None, quant="f32", seed=0):
        path = btf.meta.get("path")
        c = min(int_param("components", components, 1, 1 << 16, path), btf.n_lights, btf.n_views * btf.n_channels)
        mode = qz.check_mode(quant)
        K, info = _clusters_param(clusters, btf.n_texels, path)
        btf, gain = scaled_view(btf)
        atlas, labels, G, inf2 = _fit_svd_atlas(btf, c, K, np.random.default_rng(seed))
        G *= gain
        info.update(inf2)
        params = {"components": int(components), "clusters": K, "quant": mode, "seed": int(seed)}
        comp = _quant_report(cls, btf, params, info, lambda md: _svd_arrays(atlas, labels, G, md), mode)
        return comp


# ---------------------------------------------------------------------------
# Homomorphic factorization (eq. 9)
# ---------------------------------------------------------------------------

def _hf_design(views, lights, n_half):
    """One-hot design (m, nv + nl + nh) of log B(v, l) = a(v) + b(l) + d(θ_h) and the half bins (m,)."""
    nv, nl = len(views), len(lights)
    m = nv * nl
    th, _ = half_angles(views, lights)
    hb = angle_bins(th, n_half, sqrt_map=True)
    r = np.arange(m)
    D = np.zeros((m, nv + nl + n_half))
    D[r, r // nl] = 1
    D[r, nv + r % nl] = 1
    D[r, nv + nl + hb] = 1
    return D, hb


def _pos_quant(p, md):
    """Positive factor tables (cols, n) -> (stored, span (cols,)); p ≈ span · dequantize(stored)."""
    span = np.maximum(p.max(axis=1), 1e-30)
    q = p / span[:, None]
    if md == "f32":
        return p.astype(np.float32), np.ones(len(p), dtype=np.float64)
    if md == "f16":
        return q.astype(np.float16), span
    lv = 255.0 if md == "u8" else 65535.0
    return np.rint(q * lv).astype(np.uint8 if md == "u8" else np.uint16), span


HF_NOISE_FLOOR = 1e-3    # negative values down to this fraction of the peak are clamped to 0 (measurement noise)


@register_method("hf")
class Homomorphic(Compressed):
    """Homomorphic factorization, eq. 9: ``B_x(v, l) ≈ p_{x,1}(v) · p_{x,2}(l) · p_{x,3}(θ_h) − ε``.

    Fitted per texel and channel by least squares on ``log(B + ε)`` (relative
    error in linear space); all factors are positive. ε = ``rel_eps`` × the
    BTF's peak keeps black texels finite. Arrays: ``pv`` (H·W·C, n_views),
    ``pl`` (K, n_lights) (K = H·W·C without clustering), ``ph`` (H·W·C,
    n_half), ``labels`` (H·W·C,), ``scale`` (H·W·C,) (product of the factor
    scales), ``hbin`` (n_pairs,).
    """

    @classmethod
    def encode(cls, btf, n_half=16, clusters=None, rel_eps=1e-6, quant="f32", seed=0):
        path = btf.meta.get("path")
        nh = int_param("n_half", n_half, 1, 1024, path)
        eps_rel = float_param("rel_eps", rel_eps, 1e-12, 1.0, path)
        mode = qz.check_mode(quant)
        nv, nl, C = btf.n_views, btf.n_lights, btf.n_channels
        n = btf.n_texels * C
        K, info = _clusters_param(clusters, n, path)
        lo, hi = btf.value_range()
        # a dark-frame-subtracted capture dips slightly below zero; that noise floor is clamped to 0 (and
        # reported), anything deeper is data the log model cannot represent
        if lo < -HF_NOISE_FLOOR * max(hi, 0.0) or (lo < 0 and hi <= 0):
            raise BTFError(f"hf needs non-negative values (minimum {lo:g}, below the noise floor "
                           f"{-HF_NOISE_FLOOR * max(hi, 0.0):g} = -{HF_NOISE_FLOOR:g} × peak); log space is "
                           "undefined", path)
        if lo < 0:
            info["clamped_negative_min"] = float(lo)
        eps = max(eps_rel * hi, 1e-300)
        D, hb = _hf_design(btf.views, btf.lights, nh)
        Dp = np.linalg.pinv(D)
        theta = np.zeros((n, D.shape[1]))
        wc = btf.width * C
        for y0, y1, xb in column_blocks(btf):
            theta[y0 * wc:y1 * wc] = (Dp @ np.log(np.maximum(xb.astype(np.float64), 0.0) + eps)).T
        tv, tl, th = theta[:, :nv], theta[:, nv:nv + nl], theta[:, nv + nl:]
        if K is None:
            labels = np.arange(n)
            atlas = tl
        else:
            shape = tl - tl.mean(axis=1, keepdims=True)       # the additive constant is free (gauge)
            labels, atlas = kmeans(shape, K, np.random.default_rng(seed))
            Dr = np.delete(D, np.s_[nv:nv + nl], axis=1)
            Drp = np.linalg.pinv(Dr)
            il = np.arange(nv * nl) % nl
            for y0, y1, xb in column_blocks(btf):
                lab = labels[y0 * wc:y1 * wc]
                y = np.log(np.maximum(xb.astype(np.float64), 0.0) + eps) - atlas[lab][:, il].T
                t2 = (Drp @ y).T
                tv[y0 * wc:y1 * wc], th[y0 * wc:y1 * wc] = t2[:, :nv], t2[:, nv:]
            info["atlas_size"] = int(len(atlas))
        # exp of the log factors, kept in range (a factor beyond e^±80 means the value is beyond float32)
        pv, pl, ph = (np.exp(np.clip(a, -80, 80)) for a in (tv, atlas, th))
        params = {"n_half": nh, "clusters": K, "rel_eps": eps_rel, "eps": eps, "quant": mode, "seed": int(seed)}

        def arrays(md):
            a = {"labels": labels.astype(np.int32), "hbin": hb.astype(np.int16)}
            a["pv"], sv = _pos_quant(pv, md)
            a["pl"], sl = _pos_quant(pl, md)
            a["ph"], sh = _pos_quant(ph, md)
            a["scale"] = (sv * sl[labels] * sh).astype(np.float32)
            return a

        comp = _quant_report(cls, btf, params, info, arrays, mode)
        return comp

    def decode_measured(self, iv, il, texels=None):
        iv, il, r = pair_rows(self, iv, il)
        t = texel_index(self, texels)
        C = self.n_channels
        cols = np.arange(self.n_texels * C) if t is None else (t[:, None] * C + np.arange(C)).ravel()
        a = self.arrays
        lab = a["labels"][cols]
        hb = a["hbin"][r].astype(np.int64)
        val = (qz.dequantize(a["pv"][cols][:, iv]) * qz.dequantize(a["pl"][lab][:, il])
               * qz.dequantize(a["ph"][cols][:, hb]) * a["scale"][cols, None])
        val = np.maximum(np.nan_to_num(val - np.float32(self.params["eps"]), nan=0.0, posinf=3e38), 0.0)
        return np.ascontiguousarray(val.T.reshape(len(r), len(cols) // C, C), dtype=np.float32)


# ---------------------------------------------------------------------------
# Chained matrix factorization (eq. 10)
# ---------------------------------------------------------------------------

def _cmf_link2(f1, ref, onehot, nh, nd, c2):
    """Link 2 of the chain for link-1 values ``f1`` (T, C, P): rank-c2 factors p (T, C, nh, c2), q (T, C, nd, c2)."""
    T, C = f1.shape[:2]
    # per (θ_h, θ_d) cell the least-squares factor min Σ (F1·F2 − B)², so pairs where link 1 is dark carry
    # little weight (a plain ratio would explode there)
    num = (f1 * ref) @ onehot
    den = (f1 * f1) @ onehot
    R = np.where(den > 1e-30, num / np.where(den > 1e-30, den, 1.0), 1.0).reshape(T, C, nh, nd)
    Wt = den.reshape(T, C, nh, nd)
    gram = np.matmul(R.transpose(0, 1, 3, 2), R)
    _, U = np.linalg.eigh(gram)
    q = U[..., ::-1][..., :c2]                                                       # (T, C, nd, c2)
    p = np.matmul(R, q)
    # Σ (F1·F2 − B)² = Σ_cells den · (F2 − R)² + const: fit the rank-c2 factors in that weighted norm
    p, q = _weighted_lowrank(R, Wt, p, q)
    # and keep link 2 only where it beats no correction (F2 = 1) in that norm
    e2 = (Wt * (np.matmul(p, q.transpose(0, 1, 3, 2)) - R) ** 2).sum(axis=(2, 3))
    e1 = (Wt * (1.0 - R) ** 2).sum(axis=(2, 3))
    worse = e2 > e1
    if np.any(worse):
        p[worse], q[worse] = 0.0, 0.0
        p[worse, :, 0], q[worse, :, 0] = np.sqrt(nd), 1.0 / np.sqrt(nd)
    q, p = _sign_fix(q, p)
    return p, q


def _weighted_lowrank(R, W, p, q, iters=6):
    """Weighted rank-k fit ``min Σ W (p qᵀ − R)²`` by alternating least squares, batched.

    R, W : (..., n_h, n_d) target and non-negative weights; p (..., n_h, k), q (..., n_d, k) the start.
    Cells of zero weight are pulled (by a ridge of 1e-9 × the mean weight) towards R, so that an empty
    row or column stays determined. Returns (p, q).
    """
    lam = 1e-9 * np.maximum(W.mean(axis=(-2, -1), keepdims=True), 1e-300)
    Wr = W + lam
    k = p.shape[-1]
    eye = np.eye(k)
    for _ in range(iters):
        # rows: (Qᵀ diag(w_h) Q) p_h = Qᵀ diag(w_h) r_h
        A = np.einsum("...hd,...dk,...dj->...hkj", Wr, q, q) + 1e-12 * eye
        b = np.einsum("...hd,...dk->...hk", Wr * R, q)
        p = np.linalg.solve(A, b[..., None])[..., 0]
        A = np.einsum("...hd,...hk,...hj->...dkj", Wr, p, p) + 1e-12 * eye
        b = np.einsum("...hd,...hk->...dk", Wr * R, p)
        q = np.linalg.solve(A, b[..., None])[..., 0]
    return p, q


@register_method("cmf")
class ChainedMF(_AtlasSVD):
    """Chained matrix factorization, eq. 10, with d = 2 links.

    Link 1: per-texel SVD in the (view, light) parameterization, rank
    ``components`` (optionally with a clustered light-factor atlas).
    Link 2: a multiplicative correction in the (θ_h, θ_d) half/difference
    angle parameterization: per cell the least-squares factor
    ``Σ F1⁺ B / Σ F1⁺²`` over the measured pairs in the cell (1 where link 1
    is zero), factorized by a rank ``components2`` SVD per texel and
    channel. Decode: ``F1⁺ · max(F2, 0)``.

    Arrays: those of ``svd`` plus ``p2`` (H·W, C, n_half, c2), ``q2``
    (H·W, C, n_diff, c2) (quantized with ``p2_lo``/``p2_span``,
    ``q2_lo``/``q2_span``), ``hbin``/``dbin`` (n_pairs,).
    """

    @classmethod
    def encode(cls, btf, components=2, components2=2, n_half=12, n_diff=8, clusters=None, quant="f32", seed=0):
        path = btf.meta.get("path")
        c = min(int_param("components", components, 1, 1 << 16, path), btf.n_lights, btf.n_views * btf.n_channels)
        nh = int_param("n_half", n_half, 1, 256, path)
        nd = int_param("n_diff", n_diff, 1, 256, path)
        c2 = min(int_param("components2", components2, 1, 1 << 16, path), nh, nd)
        mode = qz.check_mode(quant)
        K, info = _clusters_param(clusters, btf.n_texels, path)
        nt, nv, nl, C = btf.n_texels, btf.n_views, btf.n_lights, btf.n_channels
        btf, gain = scaled_view(btf)
        atlas, labels, G, inf2 = _fit_svd_atlas(btf, c, K, np.random.default_rng(seed))
        info.update(inf2)
        th, td = half_angles(btf.views, btf.lights)
        hb, db = angle_bins(th, nh, sqrt_map=True), angle_bins(td, nd)
        cell = hb * nd + db
        onehot = np.zeros((nv * nl, nh * nd))
        onehot[np.arange(nv * nl), cell] = 1.0
        P2 = np.zeros((nt, C, nh, c2))
        Q2 = np.zeros((nt, C, nd, c2))
        for t0, t1, A in _texel_blocks(btf):
            T = t1 - t0
            h = atlas[labels[t0:t1]]                                                  # (T, nl, c)
            ref = A.transpose(0, 2, 1, 3).reshape(T, C, nv * nl)
            # the per-texel SVD is nested (its first c' components are the rank-c' fit), so each texel and
            # channel keeps the link-1 rank c' ≤ c whose chain fits best: more components never hurt
            best = None
            for cc in range(1, c + 1):
                f1 = np.maximum(np.matmul(G[t0:t1, ..., :cc].reshape(T, nv * C, cc),
                                          h[..., :cc].transpose(0, 2, 1)), 0.0)
                f1 = f1.reshape(T, nv, C, nl).transpose(0, 2, 1, 3).reshape(T, C, nv * nl)
                p, q = _cmf_link2(f1, ref, onehot, nh, nd, c2)
                f2 = np.maximum(np.matmul(p, q.transpose(0, 1, 3, 2)).reshape(T, C, nh * nd)[..., cell], 0.0)
                err = ((f1 * f2 - ref) ** 2).sum(axis=-1)                                # (T, C)
                if best is None:
                    best = [err, p, q, np.ones((T, C), np.int64)]
                else:
                    better = err < best[0]
                    best[0] = np.where(better, err, best[0])
                    best[1][better], best[2][better] = p[better], q[better]
                    best[3][better] = cc
            for cc in range(1, c):
                ti, ci = np.nonzero(best[3] == cc)
                G[t0 + ti, :, ci, cc:] = 0.0
            P2[t0:t1], Q2[t0:t1] = best[1], best[2]
        G *= gain
        params = {"components": int(components), "components2": c2, "n_half": nh, "n_diff": nd, "clusters": K,
                  "quant": mode, "seed": int(seed)}

        def arrays(md):
            a = _svd_arrays(atlas, labels, G, md)
            a["hbin"], a["dbin"] = hb.astype(np.int16), db.astype(np.int16)
            for name, f in (("p2", P2), ("q2", Q2)):
                q, flo, fspan = qz.quantize_columns(f, md)
                a[name], a[name + "_lo"], a[name + "_span"] = q, flo.astype(np.float32), fspan.astype(np.float32)
            return a

        comp = _quant_report(cls, btf, params, info, arrays, mode)
        return comp

    def _link2(self, name, t, idx):
        a = self.arrays
        q = qz.dequantize(a[name][t][:, :, idx])                     # (T, C, N, c2)
        return a[name + "_lo"][t][:, :, None, :] + a[name + "_span"][t][:, :, None, :] * q

    def decode_measured(self, iv, il, texels=None):
        iv, il, r = pair_rows(self, iv, il)
        t = texel_index(self, texels)
        t = np.arange(self.n_texels) if t is None else t
        f1 = np.maximum(self._svd_part(iv, il, t), 0.0)
        p = self._link2("p2", t, self.arrays["hbin"][r].astype(np.int64))
        q = self._link2("q2", t, self.arrays["dbin"][r].astype(np.int64))
        f2 = np.einsum("tcnj,tcnj->ntc", p, q)
        out = f1 * np.maximum(f2, 0.0)
        return np.ascontiguousarray(np.nan_to_num(out, nan=0.0, posinf=3e38), dtype=np.float32)
