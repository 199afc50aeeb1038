"""Native-closure BTF ("closure fit"): per-view reflectance fields as Blender closures.

Following the reflectance-field model of the seed's §3.1.3 (eq. 5/6), every
measured view direction v gets, per texel x, a small analytic model of the
reflectance field RF_{x,v}(l) -- but the lobes are chosen to be exactly the
closures Blender evaluates, so that the renderer (Cycles or EEVEE) does the
lighting itself: every light type, shadows, the world and global illumination.

Per (view, texel) the parameters are::

    albedo ρ (RGB)       Diffuse BSDF colour
    k_s                  Glossy BSDF (GGX) colour, grey
    n = (n_x, n_y, n_z)  shading normal of both lobes, in the local frame
    r                    Glossy roughness (Blender's; α = r²)

and the model value, in the BTF's reflectance units with the light cosine
included (π × radiance / irradiance of a sun), is::

    ρ (n·l)⁺  +  k_s π D(h) G / (4 (n·v))          (zero unless n·l > 0 and n·v > 0)

with the GGX normal distribution D and the height-correlated Smith term G, as
in Cycles' ``bsdf_microfacet`` (distribution "GGX", no Fresnel: the Glossy
BSDF's colour is the weight). A Blender sun of strength E (W/m²) lit onto a
Diffuse BSDF of albedo ρ gives radiance ρ E (n·l)/π, so a closure material
under a sun of strength π reproduces the BTF values themselves.

At an unmeasured view the node group combines the 3 nearest measured views
(barycentric weights w_k) in one of two ways, both evaluating the closures with
the true view and light directions. By default it draws one view per shading
sample with probability w_k, so the render converges to Σ_k w_k f_k(v, l): the
BTF-value interpolation of the reference renderer, at one view's cost. With
``views="blend"`` it blends the parameters (normal: the normalised weighted sum)
and evaluates one closure pair: noise-free at any sample count, an approximation
between views. ``decode`` and ``eval_points`` compute either, so numpy and Blender
agree everywhere.
"""
from __future__ import annotations

import json
import math
import os

import numpy as np

from ..errors import BTFError, check_dims
from .base import Compressed, paired_dirs, register_method

ROUGH_MIN = 0.08          # below this GGX is a near-delta lobe no measured sampling can fit
ROUGH_MAX = 1.0
MAX_TILT_DEG = 45.0       # Cycles bends shading normals whose view reflection falls below the surface
ROUGH_GRID = (0.15, 0.25, 0.35, 0.5, 0.7, 0.9)
LUM = np.array([0.2126, 0.7152, 0.0722])
HALF_MAX = 60000.0        # albedo / k_s beyond this need float32 (and a float32 texture)
HALF_MIN = 1e-2           # a view peaking below this would put its darker texels among half subnormals
QUANT_MODES = ("f16", "f32", "u16", "u8")   # f16 = what the half-float textures hold
_LEVELS = {"u8": (255.0, np.uint8), "u16": (65535.0, np.uint16)}
PARALLEL_MIN_MEASUREMENTS = 1 << 24   # views × lights × texels below which workers=0 fits in this process


def _store(albedo, normal, quant, path=None):
    """The stored arrays for a quantization mode (see ``ClosureFit``)."""
    if quant == "f32":
        return {"albedo": albedo.astype(np.float32), "normal": normal.astype(np.float32)}
    if quant == "f16":
        amax = np.abs(albedo).max(axis=(1, 2))
        if np.all((amax < HALF_MAX) & ((amax >= HALF_MIN) | (amax == 0))):
            return {"albedo": albedo.astype(np.float16), "normal": normal.astype(np.float16)}
        # beyond (or below) half floats: a per-view scale keeps the stored values in range
        # (the texture is then float32)
        scale = np.maximum(np.abs(albedo).max(axis=1), 1e-30).astype(np.float32)
        return {"albedo": (albedo / scale[:, None, :]).astype(np.float16), "albedo_scale": scale,
                "normal": normal.astype(np.float16)}
    levels, dtype = _LEVELS[quant]
    # per view and channel; a scale-free floor so that a BTF scaled by 1e-30 keeps its levels
    scale = np.maximum(albedo.max(axis=1), np.finfo(np.float32).tiny).astype(np.float32)   # (V, 4)
    qa = np.round(np.clip(albedo / scale[:, None, :], 0, 1) * levels).astype(dtype)
    n = normal.astype(np.float64)
    qn = np.concatenate([(n[..., :3] + 1.0) * 0.5, n[..., 3:]], axis=-1)
    qn = np.round(np.clip(qn, 0, 1) * levels).astype(dtype)
    return {"albedo": qa, "albedo_scale": scale, "normal": qn}

STIFF_PARAMS = {"closure": {"iterations": 4}}

CLOSURE_MANIFEST = "closure.json"
CLOSURE_FORMAT = "btf_addon-closure-images"


# ---------------------------------------------------------------------------
# The closure model (broadcasting numpy; every argument (..., k))
# ---------------------------------------------------------------------------

def _ggx_core(ci, co, ch, a2):
    ok = (ci > 1e-6) & (co > 1e-6)
    ci_ = np.where(ok, ci, 1.0)
    co_ = np.where(ok, co, 1.0)
    t = ch * ch * (a2 - 1.0) + 1.0
    D = a2 / (math.pi * t * t)
    ci2, co2 = ci_ * ci_, co_ * co_
    lam_i = 0.5 * (np.sqrt(1.0 + a2 * (1.0 - ci2) / ci2) - 1.0)
    lam_o = 0.5 * (np.sqrt(1.0 + a2 * (1.0 - co2) / co2) - 1.0)
    G = 1.0 / (1.0 + lam_i + lam_o)
    return np.where(ok, (math.pi / 4.0) * D * G / co_, 0.0)


def ggx_lobe(n, v, l, rough):
    """π D G / (4 n·v) of Blender's GGX Glossy BSDF: the light response per unit colour.

    n, v, l : (..., 3) unit vectors (shading normal, towards viewer, towards light)
    rough : (...) Blender roughness (α = rough²)
    Returns (...) float: the reflectance-unit value, cosine of the light included.
    """
    ci = np.sum(n * l, axis=-1)
    co = np.sum(n * v, axis=-1)
    h = v + l
    h = h / np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-12)
    ch = np.sum(n * h, axis=-1)
    return _ggx_core(ci, co, ch, np.asarray(rough, dtype=np.float64) ** 4)


def closure_value(albedo, ks, n, rough, v, l):
    """Model value (..., 3): ρ (n·l)⁺ + k_s · ggx_lobe."""
    ci = np.maximum(np.sum(n * l, axis=-1), 0.0)
    return albedo * ci[..., None] + (ks * ggx_lobe(n, v, l, rough))[..., None]


def params_value(a, nr, v, l):
    """Model value (..., 3) of parameter arrays as stored: ``a`` (..., 4) = ρ, k_s and ``nr``
    (..., 4) = normal, roughness; the normal renormalised first, as the closures do with the
    (half-float, filtered or blended) normal the group gives them."""
    n = nr[..., :3] / np.maximum(np.linalg.norm(nr[..., :3], axis=-1, keepdims=True), 1e-12)
    return closure_value(a[..., :3], a[..., 3], n, nr[..., 3], v, l)


def _normal_from_xy(nx, ny, v=None):
    """Unit normals from (n_x, n_y), tilt ≤ MAX_TILT_DEG; with a view ``v`` also keep the
    mirror direction of v above the surface (R·z ≥ 0.05), where Cycles would bend the normal."""
    s = np.sqrt(nx * nx + ny * ny)
    lim = math.sin(math.radians(MAX_TILT_DEG))
    f = np.where(s > lim, lim / np.maximum(s, 1e-12), 1.0)
    nx, ny = nx * f, ny * f
    if v is not None:
        for _ in range(12):
            nz = np.sqrt(np.maximum(1.0 - nx * nx - ny * ny, 0.0))
            nv = nx * v[0] + ny * v[1] + nz * v[2]
            bad = 2.0 * nv * nz - v[2] < 0.05
            if not np.any(bad):
                break
            nx = np.where(bad, nx * 0.85, nx)
            ny = np.where(bad, ny * 0.85, ny)
    return np.stack([nx, ny, np.sqrt(np.maximum(1.0 - nx * nx - ny * ny, 0.0))], axis=-1), nx, ny


# ---------------------------------------------------------------------------
# The fit: batched Levenberg–Marquardt over all texels of one view
# ---------------------------------------------------------------------------
#
# Why it looks the way it does. The model is linear in ρ and k_s: for fixed nonlinear parameters
# (n_x, n_y, r) every quantity the fit needs -- the SSE, the Jacobian's normal equations JᵀJ and
# the gradient Jᵀr -- is a polynomial in (ρ, k_s) whose coefficients are dot products over the
# lights of the bases (dif = (n·l)⁺, spec = the GGX lobe), their analytic derivatives with
# respect to (n_x, n_y, r) and the data. One evaluation of a point therefore reduces (lights ×
# items) arrays to ~40 numbers per item, and nothing of shape (lights, items, channels) is formed
# in the loop. The same numbers give the SSE of the linear least-squares optimum of (ρ, k_s) for
# free, which polishes the end point. (Re-solving it at every trial point, variable projection,
# was measured worse: it drives k_s to 0 and leaves it there.) Items are solved in cache-sized
# blocks and stop when an accepted step lowers their SSE by less than ``FTOL`` (relative). No
# threaded reduction and no LAPACK call is involved (sums are einsums over the lights, the 7 × 7
# solves a Cholesky written out); the few products with the fixed light vectors are small BLAS
# calls, single-threaded in workers and in the serial path (``parallel``): the fit of a view is
# the same bit for bit in any process.

ITERATIONS = 2             # LM iterations per item by default (from the grid's start; docs/performance.md)
CHUNK_ITEMS = 512          # items per LM block: (lights × 512) float64 arrays stay in the L2 cache
FTOL = 1e-5                # relative SSE decrease below which an item has converged (see docs/performance.md)
LAM0, LAM_MIN, LAM_MAX = 1e-2, 1e-7, 1e7
BROAD_MIN = 0.35           # the second start: the best broad lobe (r ≥ BROAD_MIN)
RIDGE = 1e-6               # relative ridge of the linear solve (ρ, k_s): a black texel stays finite


class _Geom:
    """Per-view constants: light and half-vector components as (M, 1) columns, the view."""

    def __init__(self, v, L):
        H = L + v[None]
        H = H / np.maximum(np.linalg.norm(H, axis=1, keepdims=True), 1e-12)
        self.v = [float(x) for x in v]
        self.L = [np.ascontiguousarray(L[:, i:i + 1]) for i in range(3)]
        self.H = [np.ascontiguousarray(H[:, i:i + 1]) for i in range(3)]
        self.Lm = np.ascontiguousarray(L.T)                                   # (3, M)
        self.LH = np.ascontiguousarray(np.concatenate([L, H]))                # (2M, 3)
        self.LL = np.stack([L[:, 0] * L[:, 0], L[:, 0] * L[:, 1], L[:, 0] * L[:, 2],
                            L[:, 1] * L[:, 1], L[:, 1] * L[:, 2], L[:, 2] * L[:, 2]])   # (6, M)


def _light_dots(g, nx, ny, nz):
    """n·l and n·h (M, b) each: one small product of the stacked light and half vectors with the normals."""
    d = g.LH @ np.stack([nx, ny, nz])
    M = len(d) // 2
    return d[:M], d[M:]


def _ggx_parts(ci, co, ch, a2):
    """GGX lobe value (as ``_ggx_core``) and the pieces its derivatives reuse."""
    pos = ci > 1e-6
    okv = co > 1e-6
    cis = np.where(pos, ci, 1.0)
    cos_ = np.where(okv, co, 1.0)
    ui = 1.0 / (cis * cis) - 1.0
    uo = 1.0 / (cos_ * cos_) - 1.0
    qi = np.sqrt(1.0 + a2 * ui)
    qo = np.sqrt(1.0 + a2 * uo)
    den = 0.5 * (qi + qo)                         # 1 + Λ_i + Λ_o
    t = ch * ch * (a2 - 1.0) + 1.0
    spec = (0.25 * a2 / co) / (t * t * den)       # π D G / (4 n·v); co only where okv (masked below)
    spec *= pos & okv
    return spec, (cis, cos_, ui, uo, qi, qo, den, t)


def _project(P, v):
    """The feasible set, in place on P (b, 7): ρ, k_s ≥ 0; the normal within MAX_TILT_DEG and with
    the view's mirror direction above the surface; ROUGH_MIN ≤ r ≤ ROUGH_MAX."""
    P[:, :4] = np.maximum(P[:, :4], 0.0)
    _, P[:, 4], P[:, 5] = _normal_from_xy(P[:, 4], P[:, 5], v)
    P[:, 6] = np.clip(P[:, 6], ROUGH_MIN, ROUGH_MAX)
    return P


def _dots(x, y):
    return np.einsum("mt,mt->t", x, y)


def _point(g, nx, ny, r, Yc, Ys):
    """The light sums of one point (nonlinear parameters of b items), from which SSE, JᵀJ and
    Jᵀr follow for any (ρ, k_s) (``_normal_eq``).

    nx, ny, r : (b,); Yc : list of C data arrays (M, b); Ys : (M, b) their sum over channels.
    Returns a dict of (b,) arrays: ``G[i][j]`` = Σ_m Z_i Z_j over the basis
    Z = (dif, spec, a_x, a_y, b_x, b_y, b_r) -- dif, spec and the derivatives of dif (a) and
    spec (b) with respect to n_x, n_y and r (∂dif/∂r = 0) -- ``ZY[i][c]`` = Σ_m Z_i Y_c for
    Z_i in (dif, a_x, a_y) and ``ZS[i]`` = Σ_m Z_i ΣY for Z_i in (spec, b_x, b_y, b_r).
    """
    nz = np.sqrt(np.maximum(1.0 - nx * nx - ny * ny, 1e-12))
    ci, ch = _light_dots(g, nx, ny, nz)
    co = g.v[0] * nx + g.v[1] * ny + g.v[2] * nz
    a2 = r ** 4
    spec, (cis, cos_, ui, uo, qi, qo, den, t) = _ggx_parts(ci, co, ch, a2)
    dif = np.maximum(ci, 0.0)
    # ∂ log spec / ∂(ci, co, ch, a2) where spec > 0 (the lobe is 0 with gradient 0 elsewhere)
    iden = 1.0 / den
    g_ci = (0.5 * a2) * iden / (qi * cis * cis * cis)
    g_co = (0.5 * a2 / (qo * cos_ * cos_ * cos_)) * iden - 1.0 / cos_
    g_ch = (-4.0 * (a2 - 1.0)) * ch / t
    g_a2 = 1.0 / a2 - 2.0 * ch * ch / t - 0.25 * (ui / qi + uo / qo) * iden
    # n = (n_x, n_y, sqrt(1 - n_x² - n_y²)): ∂n/∂n_x = (1, 0, -n_x/n_z), ∂n/∂n_y = (0, 1, -n_y/n_z)
    rx, ry = nx / nz, ny / nz
    b = []
    for k, rk in ((0, rx), (1, ry)):
        dci = g.L[k] - g.L[2] * rk
        dch = g.H[k] - g.H[2] * rk
        dco = g.v[k] - g.v[2] * rk
        b.append(spec * (g_ci * dci + g_co * dco + g_ch * dch))
    b.append(spec * g_a2 * (4.0 * r ** 3))
    # ∂dif/∂n_k = a_k = [n·l > 0] (l_k − l_z r_k), r_k = n_k / n_z: its light sums against any X are
    # Σ [n·l>0] X l_k − r_k Σ [n·l>0] X l_z, i.e. one small product with the fixed light components
    # (Lm, LL) instead of one sum per pair; dif, spec and the b are 0 where n·l ≤ 0 already
    dposf = (ci > 0).astype(np.float64)
    mom = g.LL @ dposf                                   # Σ [n·l>0] l_i l_j: xx, xy, xz, yy, yz, zz
    rk = (rx, ry)

    def along(S3):                                        # (3, b) sums with l -> the 2 a_k sums
        return [S3[k] - rk[k] * S3[2] for k in (0, 1)]
    Z = [dif, spec] + b                                   # basis without the a's: 0, 1, 4, 5, 6
    idx = (0, 1, 4, 5, 6)
    G = [[None] * 7 for _ in range(7)]
    for ii in range(5):
        for jj in range(ii, 5):
            i, j = idx[ii], idx[jj]
            G[i][j] = G[j][i] = _dots(Z[ii], Z[jj])
    m = {"xx": mom[0], "xy": mom[1], "xz": mom[2], "yy": mom[3], "yz": mom[4], "zz": mom[5]}
    ax = ("x", "y")
    for p in (0, 1):
        for q in (p, 1):
            v = (m[ax[p] + ax[q]] - rk[q] * m[ax[p] + "z"] - rk[p] * m[ax[q] + "z"] + rk[p] * rk[q] * m["zz"])
            G[2 + p][2 + q] = G[2 + q][2 + p] = v
    for zi, z in ((0, dif), (1, spec), (4, b[0]), (5, b[1]), (6, b[2])):
        for k, v in enumerate(along(g.Lm @ z)):
            G[zi][2 + k] = G[2 + k][zi] = v
    ZY = [[_dots(dif, y) for y in Yc]]
    ay = [along(g.Lm @ (dposf * y)) for y in Yc]          # per channel: [Σ a_x Y_c, Σ a_y Y_c]
    ZY += [[ay[c][k] for c in range(len(Yc))] for k in (0, 1)]
    ZS = [_dots(z, Ys) for z in (spec, b[0], b[1], b[2])]
    return {"G": G, "ZY": ZY, "ZS": ZS}


def _point_linear(g, nx, ny, r, Yc, Ys):
    """The part of ``_point``'s sums that the SSE and the linear solve need (``G[0][0]``, ``G[0][1]``,
    ``G[1][1]``, ``ZY[0]``, ``ZS[0]``; the same arithmetic, so the same values), without the
    derivatives: for a trial point after which no step follows."""
    nz = np.sqrt(np.maximum(1.0 - nx * nx - ny * ny, 1e-12))
    ci, ch = _light_dots(g, nx, ny, nz)
    co = g.v[0] * nx + g.v[1] * ny + g.v[2] * nz
    spec, _ = _ggx_parts(ci, co, ch, r ** 4)
    dif = np.maximum(ci, 0.0)
    G = [[None] * 7 for _ in range(7)]
    G[0][0] = _dots(dif, dif)
    G[0][1] = G[1][0] = _dots(dif, spec)
    G[1][1] = _dots(spec, spec)
    return {"G": G, "ZY": [[_dots(dif, y) for y in Yc]], "ZS": [_dots(spec, Ys)]}


def _put_linear(S, idx, T, sel):
    """Write the ``_point_linear`` sums of items ``sel`` of ``T`` into ``S`` at ``idx``."""
    for i, j in ((0, 0), (0, 1), (1, 1)):
        S["G"][i][j][idx] = T["G"][i][j][sel]
        S["G"][j][i][idx] = T["G"][i][j][sel]
    for c, x in enumerate(T["ZY"][0]):
        S["ZY"][0][c][idx] = x[sel]
    S["ZS"][0][idx] = T["ZS"][0][sel]


def _take(S, idx):
    """The sums of items ``idx`` (index or mask) of a ``_point`` dict."""
    return {"G": [[x[idx] for x in row] for row in S["G"]], "ZY": [[x[idx] for x in row] for row in S["ZY"]],
            "ZS": [x[idx] for x in S["ZS"]]}


def _put(S, idx, T):
    """Write the items of ``T`` into ``S`` at ``idx``."""
    for i in range(7):
        for j in range(7):
            S["G"][i][j][idx] = T["G"][i][j]
    for i in range(3):
        for c in range(len(S["ZY"][0])):
            S["ZY"][i][c][idx] = T["ZY"][i][c]
    for i in range(4):
        S["ZS"][i][idx] = T["ZS"][i]


def _sse(S, rho, ks, yy):
    """Σ_{m,c} (ρ_c dif + k_s spec − Y_c)² from the sums of ``_point``; (b,)."""
    G, ZY, ZS = S["G"], S["ZY"], S["ZS"]
    C = rho.shape[1]
    rr = np.sum(rho * rho, axis=1)
    rs = np.sum(rho, axis=1)
    rdy = sum(rho[:, c] * ZY[0][c] for c in range(C))
    return np.maximum(rr * G[0][0] + 2.0 * ks * rs * G[0][1] + C * ks * ks * G[1][1]
                      - 2.0 * rdy - 2.0 * ks * ZS[0] + yy, 0.0)


def _linear_opt(S, C):
    """The least-squares (ρ ≥ 0, k_s ≥ 0) for the bases of ``S`` (as the first fit's ``_linear_solve``:
    a small ridge, k_s < 0 refitted with the albedo alone, ρ clipped at 0). Returns rho (b, C), ks (b,)."""
    G, ZY, ZS = S["G"], S["ZY"], S["ZS"]
    dd, ds, ss = G[0][0], G[0][1], G[1][1]
    eps = RIDGE * np.maximum((C * dd + C * ss) / (C + 1), 1e-12)
    d1 = dd + eps
    sdy = sum(ZY[0])
    schur = (C * ss + eps) - C * ds * ds / d1
    ks = (ZS[0] - ds * sdy / d1) / np.maximum(schur, 1e-300)
    rho = np.stack([(y - ds * ks) / d1 for y in ZY[0]], axis=1)
    neg = ks < 0
    if np.any(neg):
        ks = np.where(neg, 0.0, ks)
        alone = np.stack([y / np.maximum(dd, 1e-12) for y in ZY[0]], axis=1)
        rho = np.where(neg[:, None], alone, rho)
    return np.maximum(rho, 0.0), ks


def _normal_eq(S, rho, ks):
    """JᵀJ (b, 7, 7) and Jᵀr (b, 7) at (ρ, k_s) from the sums of ``_point`` (C = 3 channels:
    the unknowns are ρ_R, ρ_G, ρ_B, k_s, n_x, n_y, r)."""
    G, ZY, ZS = S["G"], S["ZY"], S["ZS"]
    b, C = rho.shape
    rr = np.sum(rho * rho, axis=1)
    rs = np.sum(rho, axis=1)
    P = C + 4
    A = np.zeros((b, P, P))
    g = np.zeros((b, P))
    for c in range(C):
        A[:, c, c] = G[0][0]
        A[:, c, C] = A[:, C, c] = G[0][1]
        g[:, c] = rho[:, c] * G[0][0] + ks * G[0][1] - ZY[0][c]
    A[:, C, C] = C * G[1][1]
    g[:, C] = rs * G[0][1] + C * ks * G[1][1] - ZS[0]
    # the nonlinear columns: J_k = ρ_c a_k + k_s b_k (a_r = 0); basis index of a_k, b_k in Z
    ai = (2, 3, None)
    bi = (4, 5, 6)
    for k in range(3):
        pk = C + 1 + k
        for c in range(C):
            v = ks * G[0][bi[k]]
            if ai[k] is not None:
                v = v + rho[:, c] * G[0][ai[k]]
            A[:, c, pk] = A[:, pk, c] = v
        v = C * ks * G[1][bi[k]]
        if ai[k] is not None:
            v = v + rs * G[1][ai[k]]
        A[:, C, pk] = A[:, pk, C] = v
        for k2 in range(k, 3):
            v = C * ks * ks * G[bi[k]][bi[k2]]
            if ai[k] is not None:
                v = v + ks * rs * G[ai[k]][bi[k2]]
            if ai[k2] is not None:
                v = v + ks * rs * G[bi[k]][ai[k2]]
            if ai[k] is not None and ai[k2] is not None:
                v = v + rr * G[ai[k]][ai[k2]]
            A[:, pk, C + 1 + k2] = A[:, C + 1 + k2, pk] = v
        # Jᵀr: Σ_m a_k Σ_c ρ_c r_c + k_s Σ_m b_k Σ_c r_c
        v = ks * (rs * G[0][bi[k]] + C * ks * G[1][bi[k]] - ZS[1 + k])
        if ai[k] is not None:
            v = v + (rr * G[0][ai[k]] + ks * rs * G[1][ai[k]]
                     - sum(rho[:, c] * ZY[1 + k][c] for c in range(C)))
        g[:, pk] = v
    return A, g


def _spd_solve_small(A, b):
    """x with A x = b for a stack of small SPD systems A (n, P, P): Cholesky written out element by
    element over (n,) columns (no LAPACK, so no threading, the same result anywhere; an item's result
    does not depend on the others in the stack). A pivot that is not positive (a direction without any
    Jacobian) gets a zero step."""
    n, P, _ = A.shape
    a = [[np.ascontiguousarray(A[:, i, j]) for j in range(P)] for i in range(P)]
    tiny = 1e-13 * np.max(np.abs(np.diagonal(A, axis1=1, axis2=2)), axis=1) + 1e-300
    L = [[None] * P for _ in range(P)]
    inv = [None] * P
    for j in range(P):
        s = a[j][j].copy()
        for k in range(j):
            s -= L[j][k] * L[j][k]
        s = np.where(np.isfinite(s) & (s > tiny), s, np.inf)
        d = np.sqrt(s)
        inv[j] = 1.0 / d                                   # 0 where the pivot failed: a zero step
        for i in range(j + 1, P):
            t = a[i][j].copy()
            for k in range(j):
                t -= L[i][k] * L[j][k]
            L[i][j] = t * inv[j]
    y = [None] * P
    for j in range(P):
        t = b[:, j].copy()
        for k in range(j):
            t -= L[j][k] * y[k]
        y[j] = t * inv[j]
    x = [None] * P
    for j in range(P - 1, -1, -1):
        t = y[j]
        for k in range(j + 1, P):
            t = t - L[k][j] * x[k]
        x[j] = t * inv[j]
    return np.stack(x, axis=1)


def _grid_starts(g, v, Yc, Ys, yy, normals, grid=ROUGH_GRID):
    """The two starts per texel: the best (normal, roughness) of ``grid`` and the best with
    r ≥ BROAD_MIN, ρ and k_s solved linearly. ``normals``: candidate (n_x, n_y) pairs of (T,) arrays.
    ``Yc`` / ``Ys`` float32 (the lobes are evaluated in float32 here: the grid only picks a start,
    which the LM then refines in float64; the light sums are taken to float64 before the solve).
    Returns P (2, T, C + 4) and SSE (2, T), float64."""
    T = Ys.shape[1]
    C = len(Yc)
    f32 = np.float32
    LH = g.LH.astype(f32)
    sums, nrm = [], []

    def dots(x, y):
        return _dots(x, y).astype(np.float64)
    for k, (nx0, ny0) in enumerate(normals):
        _, nx, ny = _normal_from_xy(nx0, ny0, v)
        nrm.append((nx, ny))
        nz = np.sqrt(np.maximum(1.0 - nx * nx - ny * ny, 0.0))
        d = LH @ np.stack([nx, ny, nz]).astype(f32)
        ci, ch = d[:len(d) // 2], d[len(d) // 2:]
        co = (g.v[0] * nx + g.v[1] * ny + g.v[2] * nz).astype(f32)
        dif = np.maximum(ci, f32(0.0))
        dd = dots(dif, dif)
        dy = [dots(dif, y) for y in Yc]
        # what does not depend on the roughness, once per normal (``_ggx_parts`` per roughness below)
        pos = ci > 1e-6
        okv = co > 1e-6
        cis = np.where(pos, ci, f32(1.0))
        ui = f32(1.0) / (cis * cis) - f32(1.0)
        cos_ = np.where(okv, co, f32(1.0))
        uo = f32(1.0) / (cos_ * cos_) - f32(1.0)
        ch2 = ch * ch
        mask = (pos & okv).astype(f32)
        for r in grid:
            a2 = f32(r ** 4)
            den = np.sqrt(f32(1.0) + a2 * ui)
            den += np.sqrt(f32(1.0) + a2 * uo)
            t = ch2 * (a2 - f32(1.0))
            t += f32(1.0)
            t *= t
            t *= den
            spec = (f32(0.5) * a2 / cos_) / t           # 0.25 a2 / (co t² · (den / 2))
            spec *= mask
            sums.append((k, r, dd, dy, dots(dif, spec), dots(spec, spec), dots(spec, Ys)))
    # ρ, k_s and the SSE of every candidate in one vectorized solve over (candidates × texels)
    K = len(sums)
    cat = lambda x: np.concatenate(x)                                    # noqa: E731
    S = {"G": [[cat([q[2] for q in sums]), cat([q[4] for q in sums])], [None, cat([q[5] for q in sums])]],
         "ZY": [[cat([q[3][c] for q in sums]) for c in range(C)]], "ZS": [cat([q[6] for q in sums])]}
    S["G"][1][0] = S["G"][0][1]
    rho, ks = _linear_opt(S, C)
    sse = _sse(S, rho, ks, np.tile(yy, K)).reshape(K, T)
    rough = np.array([q[1] for q in sums])
    out = np.empty((2, T, C + 4))
    best_sse = np.empty((2, T))
    cols = np.arange(T)
    kidx = np.array([q[0] for q in sums])
    for w, allowed in enumerate((np.ones(K, dtype=bool), rough >= BROAD_MIN)):
        sw = np.where(allowed[:, None], sse, np.inf)
        j = np.argmin(sw, axis=0)                          # the first of equal SSEs, as a strict < would
        flat = j * T + cols
        out[w, :, :C] = rho[flat]
        out[w, :, C] = ks[flat]
        out[w, :, C + 1] = np.choose(kidx[j], [n[0] for n in nrm])
        out[w, :, C + 2] = np.choose(kidx[j], [n[1] for n in nrm])
        out[w, :, C + 3] = rough[j]
        best_sse[w] = sw[j, cols]
    return out, best_sse


def _lm_block(g, v, Yc, Ys, yy, P, iterations, ftol):
    """Levenberg–Marquardt from starts P (b, C + 4) for one block of items; returns P, SSE, iterations."""
    b = len(P)
    C = len(Yc)
    P = P.copy()
    iterations = int(iterations)
    S = (_point if iterations else _point_linear)(g, P[:, C + 1], P[:, C + 2], P[:, C + 3], Yc, Ys)
    # the start's (ρ, k_s) again, in float64: the grid solved them from float32 sums, whose rounding
    # depends on the block's shape; from here on an item's fit depends on its own data only
    rho0, ks0 = _linear_opt(S, C)
    P[:, :C], P[:, C] = rho0, ks0
    sse = _sse(S, P[:, :C], P[:, C], yy)
    lam = np.full(b, LAM0)
    its = np.zeros(b, dtype=np.int64)
    act = np.arange(b)
    if iterations:
        A, grd = _normal_eq(S, P[:, :C], P[:, C])
    eye = np.eye(C + 4)[None]
    for k in range(iterations):
        last = k == iterations - 1          # no step follows: the trial needs only the SSE and linear sums
        if len(act) == 0:
            break
        Aa, ga = A[act], grd[act]
        dg = np.einsum("tii->ti", Aa)
        step = _spd_solve_small(Aa + (lam[act, None] * np.maximum(dg, 1e-9))[:, :, None] * eye, -ga)
        step = np.nan_to_num(step, nan=0.0, posinf=0.0, neginf=0.0)
        Pn = _project(P[act] + step, v)
        if len(act) == b:                                # nothing stopped yet: no copy of the data
            Yca, Ysa = Yc, Ys
        else:
            Yca = [y[:, act] for y in Yc]
            Ysa = Ys[:, act]
        Sn = (_point_linear if last else _point)(g, Pn[:, C + 1], Pn[:, C + 2], Pn[:, C + 3], Yca, Ysa)
        ssen = _sse(Sn, Pn[:, :C], Pn[:, C], yy[act])
        its[act] += 1
        acc = np.isfinite(ssen) & (ssen < sse[act])
        done = np.zeros(len(act), dtype=bool)
        if np.any(acc):
            ia = act[acc]
            rel = (sse[ia] - ssen[acc]) / np.maximum(sse[ia], 1e-300)
            P[ia] = Pn[acc]
            sse[ia] = ssen[acc]
            if last:
                _put_linear(S, ia, Sn, acc)
            else:
                Sa = _take(Sn, acc)
                _put(S, ia, Sa)
                An, gn = _normal_eq(Sa, P[ia, :C], P[ia, C])
                A[ia], grd[ia] = An, gn
            lam[ia] = np.maximum(lam[ia] * 0.3, LAM_MIN)
            done[acc] = (rel <= ftol) | (sse[ia] <= 1e-28 * yy[ia])
        rej = ~acc
        lam[act[rej]] = lam[act[rej]] * 10.0
        done[rej] = lam[act[rej]] > LAM_MAX
        act = act[~done]
    # the linear part's least squares at the end point, where it is better (it is not always: its
    # ρ ≥ 0 is a clip, not a constrained solve)
    rho_o, ks_o = _linear_opt(S, C)
    sse_o = _sse(S, rho_o, ks_o, yy)
    lin = sse_o < sse
    P[lin, :C], P[lin, C] = rho_o[lin], ks_o[lin]
    return P, np.minimum(sse, sse_o), its


def fit_view(v, L, Y, iterations=ITERATIONS, ftol=FTOL, chunk=CHUNK_ITEMS, stats=None):
    """Fit the closure model for one view to all texels at once.

    v : (3,) view direction; L : (M, 3) light directions; Y : (M, T, C) target values
    (cosine included). Returns P (T, C + 4) = ρ (C), k_s, n_x, n_y, r and the SSE (T,).
    ``iterations`` bounds the LM iterations of each item; ``ftol`` is the relative SSE
    decrease below which an item stops; ``stats`` (a dict) receives the iteration counts.

    Initialisation: two normal candidates per texel -- a photometric-stereo normal from
    Y_lum ≈ b·l over the lights away from the mirror direction (one shared pseudo-inverse;
    the specular peak would drag it; the geometric normal where that gives none) and the normal
    that centres the mirror lobe on the texel's brightest light (largest value over the light
    cosine) -- each with the best roughness of a small grid, ρ and k_s solved linearly; two such
    starts (whole grid / broad lobes only: a sharp lobe between sparse light samples is a common
    local minimum). Where both starts are the same (the best of the grid is a broad lobe) one is
    refined. Then Levenberg–Marquardt on all C + 4 parameters with the analytic Jacobian, one
    damping per item, and the least-squares (ρ, k_s) of the end point's lobes where that is better;
    the better end point of the two starts wins.
    """
    Y = np.asarray(Y, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    L = np.asarray(L, dtype=np.float64)
    M, T, C = Y.shape
    g = _Geom(v, L)
    Yc = [np.ascontiguousarray(Y[..., c]) for c in range(C)]
    Ys = sum(Yc)
    yy = sum(_dots(y, y) for y in Yc)
    lum = sum(w * y for w, y in zip(LUM, Yc)) if C >= 3 else Ys / C
    H = np.concatenate(g.H, axis=1)
    away = H[:, 2] < math.cos(math.radians(25.0))
    if away.sum() < 6:
        away = np.ones(M, dtype=bool)
    pinv = np.linalg.pinv(L[away])                        # (3, M_away): a tiny SVD
    la = lum[away]
    b = [sum(pinv[i, m] * la[m] for m in range(len(la))) for i in range(3)]   # (T,) each, no BLAS
    bn = np.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2])
    good = (b[2] > 1e-9) & (bn > 1e-12)
    ps = (np.where(good, b[0] / np.maximum(bn, 1e-12), 0.0), np.where(good, b[1] / np.maximum(bn, 1e-12), 0.0))
    # the normal whose mirror lobe is centred on the brightest light (BRDF value: the data over the cosine)
    hp = L[np.argmax(lum / np.maximum(L[:, 2:3], 0.2), axis=0)] + v[None]
    hp /= np.linalg.norm(hp, axis=1, keepdims=True)
    P0 = np.empty((2, T, C + 4))
    Yc32 = [y.astype(np.float32) for y in Yc]
    Ys32 = Ys.astype(np.float32)
    for s in range(0, T, chunk):
        sl = slice(s, s + chunk)
        # (the geometric normal as a third candidate changed the SSE by < 0.02 %: the photometric-stereo
        # normal is the geometric one where the lights give no estimate)
        cands = [(ps[0][sl], ps[1][sl]), (hp[sl, 0], hp[sl, 1])]
        P0[:, sl] = _grid_starts(g, v, [np.ascontiguousarray(y[:, sl]) for y in Yc32],
                                 np.ascontiguousarray(Ys32[:, sl]), yy[sl], cands)[0]
    P0 = np.stack([_project(P0[0], v), _project(P0[1], v)])
    # the second start only where it differs from the first
    second = np.nonzero(np.any(P0[1] != P0[0], axis=1))[0]
    items = np.concatenate([np.arange(T), second])
    starts = np.concatenate([P0[0], P0[1][second]])
    Pout = np.empty_like(starts)
    sout = np.empty(len(items))
    iters = np.empty(len(items), dtype=np.int64)
    # blocks of items that are texels in memory order (the data columns are contiguous slices)
    for s in range(0, len(items), chunk):
        sl = slice(s, s + chunk)
        it = items[sl]
        if it[-1] - it[0] == len(it) - 1:
            cols = slice(int(it[0]), int(it[-1]) + 1)
            Yb = [np.ascontiguousarray(y[:, cols]) for y in Yc]
            Ysb = np.ascontiguousarray(Ys[:, cols])
        else:
            Yb = [y[:, it] for y in Yc]
            Ysb = Ys[:, it]
        Pout[sl], sout[sl], iters[sl] = _lm_block(g, v, Yb, Ysb, yy[it], starts[sl], iterations, ftol)
    P = Pout[:T]
    sse = sout[:T].copy()
    if len(second):
        better = sout[T:] < sse[second]
        P[second[better]] = Pout[T:][better]
        sse[second[better]] = sout[T:][better]
    if stats is not None:
        stats["items"] = int(len(items))
        stats["iterations"] = int(iters.sum())
        stats["iterations_max"] = int(iters.max(initial=0))
    return P, sse


# ---------------------------------------------------------------------------
# The compression method
# ---------------------------------------------------------------------------

VIEW_COMBINATIONS = ("stochastic", "blend")   # how the node group combines the 3 nearest views


def check_views(views):
    """``views`` if it is one of ``VIEW_COMBINATIONS``, else one BTFError."""
    if views not in VIEW_COMBINATIONS:
        raise BTFError(f"unknown closure view combination {views!r} ({', '.join(VIEW_COMBINATIONS)})")
    return views


@register_method("closure")
class ClosureFit(Compressed):
    """Per-view Diffuse + GGX Glossy closures with a fitted shading normal (see module docstring).

    Arrays: ``albedo`` (V, T, 4) = ρ_R, ρ_G, ρ_B, k_s; ``normal`` (V, T, 4) = n_x,
    n_y, n_z (local frame), roughness r. ``quant``: "f16" (default: what the
    half-float textures hold, so decode sees what the shader sees), "f32", or
    "u8"/"u16" (8/16 bits with a per-view ``albedo_scale`` (V, 4); normals mapped from [−1, 1]).
    """

    @classmethod
    def encode(cls, btf, iterations=ITERATIONS, quant="f16", workers=0):
        """Fit every measured view; ``workers`` processes share the views (0 = every core for a
        large BTF, see ``btf_addon.tasks.parallel``; the result does not depend on it: each view is fitted
        by the same arithmetic in whichever process, see ``fit_view``). ``iterations``: at most that
        many Levenberg–Marquardt iterations per texel (fewer where the SSE stops falling, ``FTOL``)."""
        check_dims(btf.meta.get("path"), iterations=max(1, int(iterations)))
        if quant not in QUANT_MODES:
            raise BTFError(f"unknown quantization {quant!r} for the closure fit; choose from {', '.join(QUANT_MODES)}",
                           btf.meta.get("path"))
        if btf.n_channels != 3:
            raise BTFError(f"the closure fit needs RGB BTFs, this one has {btf.n_channels} channels",
                           btf.meta.get("path"))
        V, T = btf.n_views, btf.n_texels
        L = btf.lights.vectors
        cosl = np.maximum(L[:, 2], 1e-3)
        albedo = np.zeros((V, T, 4), dtype=np.float32)
        normal = np.zeros((V, T, 4), dtype=np.float32)
        from ..tasks import parallel
        if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or not 0 <= workers <= 256:
            raise BTFError(f"workers must be an integer 0..256, got {workers!r}", btf.meta.get("path"))
        nw = 1 if not workers and V * T * btf.n_lights < PARALLEL_MIN_MEASUREMENTS else \
            parallel.n_workers(workers, V)
        tasks = ((btf.views.vectors[iv], L, btf.matrix_rows(iv * btf.n_lights, (iv + 1) * btf.n_lights).reshape(btf.n_lights, T, 3),
                  None if btf.cosine_included else cosl, iterations) for iv in range(V))
        from ..tasks import progress
        bar = progress.pass_progress(V)          # None unless a caller asked for progress (the worker job)
        if bar:
            bar.advance(0)                       # a first line now: workers start, the first view takes a while
        for iv, (alb, nrm, _, _) in enumerate(parallel.ordered_map(_fit_one_view, tasks, nw)):
            albedo[iv], normal[iv] = alb, nrm
            if bar:
                bar.advance()
        arrays = _store(albedo, normal, quant, btf.meta.get("path"))
        info = {"iterations": int(iterations)}      # fit_* / quant_*: measured on the decode by encode()
        make = lambda arr: cls(btf.views, btf.lights, btf.width, btf.height, btf.channels,  # noqa: E731
                               btf.cosine_included, {"iterations": int(iterations), "quant": quant}, arr, info)
        comp = make(arrays)
        if quant != "f32":
            comp._exact = make(_store(albedo, normal, "f32"))
        return comp

    # -- parameters ------------------------------------------------------------
    def params_all(self):
        """Dequantized parameters: albedo (V, T, 4) and normal+roughness (V, T, 4), float64."""
        a = np.asarray(self.arrays["albedo"])
        nr = np.asarray(self.arrays["normal"])
        levels = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}
        if "albedo_scale" in self.arrays:
            a = a.astype(np.float64) / levels.get(a.dtype, 1.0)
            a = a * np.asarray(self.arrays["albedo_scale"], np.float64)[:, None, :]
        if nr.dtype in levels:
            nr = nr.astype(np.float64) / levels[nr.dtype]
            nr = np.concatenate([nr[..., :3] * 2.0 - 1.0, nr[..., 3:]], axis=-1)
        return np.asarray(a, dtype=np.float64), np.asarray(nr, dtype=np.float64)

    def _params(self, iv, texels):
        if not hasattr(self, "_pa"):
            self._pa = self.params_all()
        a, nr = self._pa[0][iv], self._pa[1][iv]
        if texels is not None:
            a = a[..., texels, :]
            nr = nr[..., texels, :]
        return a, nr

    def decode_measured(self, iv, il, texels=None):
        iv = np.asarray(iv, dtype=np.int64).ravel()
        il = np.asarray(il, dtype=np.int64).ravel()
        if len(iv) != len(il):
            raise BTFError("decode_measured needs as many view as light indices")
        T = self.n_texels if texels is None else len(np.asarray(texels))
        out = np.empty((len(iv), T, 3), dtype=np.float32)
        V = self.views.vectors
        Lv = self.lights.vectors
        tx = None if texels is None else np.asarray(texels, dtype=np.int64)
        for u in np.unique(iv):
            sel = np.nonzero(iv == u)[0]
            a, nr = self._params(u, tx)
            vals = params_value(a[None], nr[None], V[u][None, None], Lv[il[sel]][:, None, :])
            if not self.cosine_included:
                vals = vals / np.maximum(Lv[il[sel], 2], 1e-3)[:, None, None]
            out[sel] = vals
        return out

    def interp_params(self, view_dirs, texels=None):
        """Parameters at any view directions, blended as the "blend" node group does.

        Returns albedo (N, T, 4) and normal-with-roughness (N, T, 4), the normal renormalised.
        """
        v = np.asarray(view_dirs, dtype=np.float64).reshape(-1, 3)
        idx, w = self.views.interp_weights(v)
        tx = None if texels is None else np.asarray(texels, dtype=np.int64)
        T = self.n_texels if tx is None else len(tx)
        A = np.zeros((len(v), T, 4))
        Nr = np.zeros((len(v), T, 4))
        for k in range(3):
            a, nr = self._params(idx[:, k], tx)
            A += w[:, k, None, None] * a
            Nr += w[:, k, None, None] * nr
        Nr[..., :3] /= np.maximum(np.linalg.norm(Nr[..., :3], axis=-1, keepdims=True), 1e-12)
        return A, Nr

    def eval_points(self, view_dirs, light_dirs, uv, lookup_size=None, views="stochastic", taps=None):
        """What the node group computes at N shading points: float32 (N, 3).

        The 3 views and weights come from the view lookup image (nearest texel of the
        hemi-octahedral map); each view's parameters are filtered bilinearly with periodic
        wrap (Blender Linear on the padded atlas). ``views`` (``build_closure_group``):
        "stochastic" gives the group's expectation, Σ_k w_k · closures(view k's parameters);
        "blend" the closures of the w-blended parameters (normal renormalised). The closures
        are evaluated with the true local directions.
        view_dirs, light_dirs : (N, 3) local; uv : (N, 2) surface UV (v up).
        taps : optional (rows, cols, weights) ``(N, 4)`` source texels and weights instead of the bilinear
            taps at ``uv`` (the corners of a coverage ID map, ``render.coverage_images``).
        """
        from ..render.factor_images import LOOKUP_SIZE, bilinear_taps, lookup_tables, octa_texel
        check_views(views)
        lookup_size = LOOKUP_SIZE if lookup_size is None else int(lookup_size)
        v = np.asarray(view_dirs, dtype=np.float64).reshape(-1, 3)
        l = np.asarray(light_dirs, dtype=np.float64).reshape(-1, 3)
        v = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-300)
        l = l / np.maximum(np.linalg.norm(l, axis=1, keepdims=True), 1e-300)
        key = ("lookup", lookup_size)
        if getattr(self, "_lk", (None,))[0] != key:
            self._lk = (key, lookup_tables(self.views, lookup_size))
        idx_img, w_img = self._lk[1]
        r, c = octa_texel(v, lookup_size)
        idx = idx_img[r, c].astype(np.int64)
        w = w_img[r, c].astype(np.float64)
        rows, cols, wts = bilinear_taps(uv, self.width, self.height) if taps is None else taps
        tex = rows * self.width + cols                         # (N, 4)
        alb, nrm = self.params_all()

        per_view = []
        for k in range(3):
            A = np.zeros((len(v), 4))
            Nr = np.zeros((len(v), 4))
            for t in range(4):
                A += wts[:, t, None] * alb[idx[:, k], tex[:, t]]
                Nr += wts[:, t, None] * nrm[idx[:, k], tex[:, t]]
            per_view.append((A, Nr))
        if views == "stochastic":
            vals = sum(w[:, k, None] * params_value(*per_view[k], v, l) for k in range(3))
        else:
            vals = params_value(sum(w[:, k, None] * per_view[k][0] for k in range(3)),
                                sum(w[:, k, None] * per_view[k][1] for k in range(3)), v, l)
        if not self.cosine_included:
            vals = vals / np.maximum(l[:, 2:3], 1e-3)
        return vals.astype(np.float32)

    def decode(self, view_dirs, light_dirs, texels=None, views="stochastic"):
        """Values at arbitrary directions: the closures evaluated at the true light direction.

        ``views="stochastic"`` (default, what the default node group converges to): the
        3 nearest views' closures weighted by their interpolation weights, Σ_k w_k f_k(v, l),
        the view interpolation every other method's ``decode`` does. ``"blend"``: the closures
        of the blended parameters (``interp_params``, the "blend" node group).
        """
        v, l = paired_dirs(view_dirs, light_dirs)
        if check_views(views) == "blend":
            vals = params_value(*self.interp_params(v, texels), v[:, None, :], l[:, None, :])
        else:
            idx, w = self.views.interp_weights(v)
            tx = None if texels is None else np.asarray(texels, dtype=np.int64)
            vals = sum(w[:, k, None, None] * params_value(*self._params(idx[:, k], tx), v[:, None, :], l[:, None, :])
                       for k in range(3))
        if not self.cosine_included:
            vals = vals / np.maximum(l[:, 2], 1e-3)[:, None, None]
        return np.asarray(vals, dtype=np.float32)


# ---------------------------------------------------------------------------
# Parameter textures for the node group
# ---------------------------------------------------------------------------

def _fit_one_view(v, L, Y, cosl, iterations):
    """Closure fit of one view (module level: runs in worker processes).

    ``Y`` (n_lights, T, 3) linear values, multiplied by ``cosl`` (n_lights,) when the
    BTF excludes the cosine. Returns albedo+k_s (T, 4), normal+roughness (T, 4),
    the squared error and the sum of squares of the data.
    """
    Y = np.asarray(Y, dtype=np.float64)
    if cosl is not None:
        Y = Y * cosl[:, None, None]
    # the fit works in units of this view's RMS value: any overall scale of the BTF fits alike
    s = float(np.sqrt(np.mean(Y * Y)))
    s = s if s > 0 and np.isfinite(s) else 1.0
    P, sse = fit_view(v, L, Y / s, iterations)
    P[:, :4] *= s
    nrm, _, _ = _normal_from_xy(P[:, 4], P[:, 5], v)
    return (np.concatenate([P[:, :3], P[:, 3:4]], 1).astype(np.float32),
            np.concatenate([nrm, P[:, 6:7]], 1).astype(np.float32),
            float(sse.sum()) * s * s, float(np.sum(Y * Y)))


def atlas_layout(n_views, width, height, pad=1):
    """Tile grid of the per-view parameter atlas: one (W+2p)×(H+2p) tile per measured view.

    Tile ``i`` sits at column ``i % cols`` and row ``i // cols`` counted from the
    *bottom* of the image (Blender's v axis), so the shader addresses it as
    ``u_A = (col·(W+2p) + p + u·W) / W_A``, ``v_A = (row·(H+2p) + p + v·H) / H_A``.
    """
    cols = int(math.ceil(math.sqrt(n_views)))
    rows = int(math.ceil(n_views / cols))
    tw, th = width + 2 * pad, height + 2 * pad
    return {"cols": cols, "rows": rows, "tile_w": tw, "tile_h": th, "pad": pad,
            "width": cols * tw, "height": rows * th, "tex_w": width, "tex_h": height}


def pack_atlas(per_view, lay):
    """(V, H, W, 4) images (row 0 = top) -> one atlas (H_A, W_A, 4), row 0 = top, periodic padding."""
    V, H, W, C = per_view.shape
    p = lay["pad"]
    out = np.zeros((lay["height"], lay["width"], C), dtype=np.float32)
    for i in range(V):
        col, row = i % lay["cols"], i // lay["cols"]
        tile = np.pad(per_view[i].astype(np.float32), ((p, p), (p, p), (0, 0)), mode="wrap")
        y1 = lay["height"] - row * lay["tile_h"]
        x0 = col * lay["tile_w"]
        out[y1 - lay["tile_h"]:y1, x0:x0 + lay["tile_w"]] = tile
    return out


def tile_origins(idx, lay):
    """Atlas UV of each looked-up view's texture origin: ``(u0, v0)``, each shaped like ``idx``.

    ``u0 = (col·(W+2p) + p) / W_A``, ``v0 = (row·(H+2p) + p) / H_A`` for view index
    ``i = row·cols + col`` (``atlas_layout``), so that the node group addresses tile
    texel UV ``(u, v)`` with one multiply-add per axis, ``u_A = u0 + u·W/W_A``: the
    index → tile arithmetic (floor, divide, …) is done once here, not per shading point.
    """
    i = np.rint(np.asarray(idx, dtype=np.float64)).astype(np.int64)
    col, row = i % lay["cols"], i // lay["cols"]
    u0 = (col * lay["tile_w"] + lay["pad"]) / lay["width"]
    v0 = (row * lay["tile_h"] + lay["pad"]) / lay["height"]
    return u0.astype(np.float32), v0.astype(np.float32)


def write_closure_images(comp, out_dir, lookup_size=None):
    """Write the closure parameters as textures plus ``closure.json``, atomically (a fresh directory).

    Files: ``closure_albedo.exr`` (RGBA = ρ, k_s), ``closure_normal.exr`` (RGBA = n_x, n_y, n_z, r),
    both per-view atlases (``atlas_layout``), and ``view_index.exr`` / ``view_weight.exr``
    (float32 RGB: the 3 nearest measured views and weights, ``factor_images.lookup_tables``,
    hemi-octahedral map, Closest) and what the node group reads instead, ``view_lookup_a.exr`` /
    ``view_lookup_b.exr`` (float32 RGBA: ``w0, w1, u0_0, u0_1`` / ``u0_2, v0_0, v0_1, v0_2``, the
    weights but the third (``1 − w0 − w1``) and the atlas origins of the 3 views, ``tile_origins``:
    two fetches per shading point). All are data: Non-Color, Channel Packed; the atlases half float.
    Returns the manifest dict.
    """
    from ..data.btf import atomic_dir
    from ..fileio.imageio import write_exr
    from ..render.factor_images import LOOKUP_SIZE, lookup_tables
    lookup_size = LOOKUP_SIZE if lookup_size is None else int(lookup_size)
    if getattr(comp, "method", None) != "closure":
        raise BTFError(f"write_closure_images needs a closure fit, got method {getattr(comp, 'method', None)!r}")
    out_dir = os.fspath(out_dir)
    V, H, W = len(comp.views), comp.height, comp.width
    lay = atlas_layout(V, W, H)
    with atomic_dir(out_dir, prefix=".tmp-closure-") as tmp:
        alb, nrm = comp.params_all()
        alb = alb.astype(np.float32).reshape(V, H, W, 4)
        nrm = nrm.astype(np.float32).reshape(V, H, W, 4)
        amax = float(np.abs(alb).max(initial=0.0))
        write_exr(os.path.join(tmp, "closure_albedo.exr"), pack_atlas(alb, lay),
                  half=bool(amax < HALF_MAX and (amax >= HALF_MIN or amax == 0)))
        write_exr(os.path.join(tmp, "closure_normal.exr"), pack_atlas(nrm, lay), half=True)
        idx, w = lookup_tables(comp.views, lookup_size)
        write_exr(os.path.join(tmp, "view_index.exr"), idx, half=False)
        write_exr(os.path.join(tmp, "view_weight.exr"), w, half=False)
        u0, v0 = tile_origins(idx, lay)
        write_exr(os.path.join(tmp, "view_lookup_a.exr"),
                  np.stack([w[..., 0], w[..., 1], u0[..., 0], u0[..., 1]], axis=-1), half=False)
        write_exr(os.path.join(tmp, "view_lookup_b.exr"),
                  np.stack([u0[..., 2], v0[..., 0], v0[..., 1], v0[..., 2]], axis=-1), half=False)
        man = {"format": CLOSURE_FORMAT, "version": 3, "method": "closure", "model": "diffuse+ggx",
               "roughness": "blender (alpha = r^2)", "units": "reflectance, light cosine included; "
               "a sun of strength pi reproduces the BTF values",
               "cosine_included": bool(comp.cosine_included), "n_views": V, "width": W, "height": H,
               "atlas": lay, "images": {"albedo": "closure_albedo.exr", "normal": "closure_normal.exr",
                                        "view_index": "view_index.exr", "view_weight": "view_weight.exr",
                                        "view_lookup_a": "view_lookup_a.exr", "view_lookup_b": "view_lookup_b.exr"},
               "lookup": {"size": int(lookup_size), "map": "hemi-octahedral (btf_addon.render.factor_images)",
                          "filter": "closest"},
               "colorspace": "Non-Color", "alpha": "CHANNEL_PACKED",
               "views": comp.views.to_json()}
        from ..fileio.safeio import sha256_file
        man["files"] = {fn: {"bytes": os.path.getsize(os.path.join(tmp, fn)),
                             "sha256": sha256_file(os.path.join(tmp, fn))} for fn in man["images"].values()}
        with open(os.path.join(tmp, CLOSURE_MANIFEST), "w") as f:
            json.dump(man, f, indent=1)
    return man


def read_closure_manifest(path, checksum=False):
    """The manifest of a directory written by ``write_closure_images``; BTFError if it is not one.

    Each image must have the size ``closure.json`` records and, with ``checksum`` (at apply and render),
    its sha256: a truncated or corrupt texture is refused naming the file, never rendered. A coverage ID
    map is read and checked as a factor folder's is (``render.coverage_images.CoverageMap``: sources in
    range, the B hint, frame angles finite and within ±π).
    """
    from ..data.btf import read_manifest
    path = os.fspath(path)
    m, mp = read_manifest(path, CLOSURE_MANIFEST, "closure-image directory")
    if m.get("format") != CLOSURE_FORMAT:
        raise BTFError(f"manifest format is {m.get('format')!r}, expected {CLOSURE_FORMAT!r}", mp)
    for k in ("atlas", "images", "n_views"):
        if k not in m:
            raise BTFError(f"manifest lacks {k!r}", mp)
    missing = sorted({"albedo", "normal", "view_index", "view_weight", "view_lookup_a", "view_lookup_b"}
                     - set(m["images"]))
    if missing:
        raise BTFError(f"manifest names no image for {', '.join(missing)} (version {m.get('version')}; "
                       f"rewrite the folder with write_closure_images)", mp)
    rec = m.get("files")
    if not isinstance(rec, dict):
        raise BTFError("records no size and checksum per image (written by an older version): write the "
                       "closure images again", mp)
    from ..fileio.safeio import sha256_file
    for fn in m["images"].values():
        p = os.path.join(path, fn)
        if not os.path.isfile(p):
            raise BTFError(f"image {fn!r} named by the manifest is missing", path)
        r = rec.get(fn)
        if not (isinstance(r, dict) and isinstance(r.get("bytes"), int) and isinstance(r.get("sha256"), str)):
            raise BTFError(f"no size and checksum recorded for {fn!r}", mp)
        if os.path.getsize(p) != r["bytes"]:
            raise BTFError(f"closure image is {os.path.getsize(p):,} bytes, {CLOSURE_MANIFEST} records "
                           f"{r['bytes']:,} (truncated or replaced): write the closure images again", p)
        if checksum and sha256_file(p) != r["sha256"]:
            raise BTFError(f"closure image does not match the sha256 in {CLOSURE_MANIFEST} (corrupt): write "
                           "the closure images again", p)
    if m.get("coverage") is not None:
        from ..render.coverage_images import load_map
        try:
            size = (int(m["width"]), int(m["height"]))
        except (KeyError, TypeError, ValueError) as e:
            raise BTFError(f"width/height missing or malformed ({e!r})", mp) from None
        load_map(path, m["coverage"], mp, size)
    return m
