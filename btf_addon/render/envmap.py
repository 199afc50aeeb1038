"""Equirectangular environment maps in Blender's world convention (seed §5.5).

Mapping (measured with Cycles 5.0, an Environment Texture node, default
vector): a world direction ``d`` (Z up) is seen at::

    u = 0.5 − atan2(d_y, d_x) / 2π   (mod 1)        t = acos(d_z) / π   (row from the TOP, = 1 − v)

so the image centre looks along +X, u = 0.25 along +Y, the top row is the
zenith. Pixel (row i, column j) of an ``H × W`` map covers the exact solid angle
``(2π/W)(cos(π i/H) − cos(π (i+1)/H))`` (the "sin θ weighting"; they sum to 4π);
its direction is the pixel centre ``θ = π (i + 0.5)/H``.

Environment radiance is linear RGB (the file's values × strength). Tools:

* ``median_cut`` — Debevec's median cut into K directional lights (region
  energy weighted by sin θ), each with the RGB irradiance-like power
  ``E = Σ L dω`` of its region (total preserved exactly) and a direction at the
  region's energy centroid.
* ``sh_project`` / ``sh_eval`` / ``sh_irradiance`` — real spherical harmonics.
* ``binned_env`` — E_l per measured light direction (seed §5.5.3, eq. 28–30):
  ``E_l = Σ_pixels w_l(ω) L(ω) dω`` with the barycentric weights the renderer
  interpolates with, so ``Σ_l BTF(v, l) E_l`` is *exactly* the integral of the
  interpolated BTF against the environment (up to the map's pixelization).
"""
from __future__ import annotations

import math
import os
import sys

import numpy as np

from ..errors import BTFError
from ..fileio.imageio import read_image


def clean_env(env, what="environment map"):
    """``(env float32 (H, W, 3), notes [str])``: NaN pixels set to 0 (ignored), +Inf to the largest finite
    value (clamped), −Inf and negative radiance to 0 — what HDRIs carry (Blender's own ``forest.exr`` has
    negative pixels); each note names ``what`` and counts the pixels."""
    env = np.asarray(env, dtype=np.float32)
    notes = []
    nan = np.isnan(env)
    if nan.any():
        env = np.where(nan, np.float32(0), env)
        notes.append(f"{what}: {int(nan.any(axis=2).sum())} NaN pixel(s) ignored (set to 0)")
    inf = np.isinf(env)
    if inf.any():
        fin = env[np.isfinite(env)]
        cap = np.float32(fin.max()) if fin.size else np.float32(0)
        env = np.where(inf & (env > 0), cap, env)
        env = np.where(inf & (env < 0), np.float32(0), env)
        notes.append(f"{what}: {int(inf.any(axis=2).sum())} infinite pixel(s) clamped to {float(cap):.4g}")
    neg = env < 0
    if neg.any():
        env = np.maximum(env, np.float32(0))
        notes.append(f"{what}: negative radiance in {int(neg.any(axis=2).sum())} pixel(s) set to 0")
    return np.ascontiguousarray(env), notes


def read_env(path, strength=1.0, notes=None):
    """Read an equirectangular map (.exr / .hdr / 8-bit) as float32 RGB ``(H, W, 3)`` × ``strength``, cleaned
    by :func:`clean_env`; what was cleaned is appended to the list ``notes`` (None: printed on stderr)."""
    img = read_image(path)
    if img.ndim != 3 or img.shape[2] < 3:
        raise BTFError(f"an environment map needs 3 colour channels, found shape {img.shape}", path)
    h, w = img.shape[:2]
    if w < 2 or h < 1:
        raise BTFError(f"environment map too small ({w}×{h})", path)
    if not np.isfinite(strength) or strength < 0:
        raise BTFError(f"environment strength {strength!r} is not a finite number ≥ 0", path)
    img, done = clean_env(img[..., :3].astype(np.float32) * np.float32(strength), path)
    if notes is None:
        for n in done:
            print("BTF:", n, file=sys.stderr)
    else:
        notes.extend(done)
    return img


def direction_to_uv(d):
    """World directions ``(..., 3)`` -> (u, t) with t = row coordinate from the top, both in [0, 1]."""
    d = np.asarray(d, dtype=np.float64)
    n = np.linalg.norm(d, axis=-1)
    n = np.where(n == 0, 1.0, n)
    u = np.mod(0.5 - np.arctan2(d[..., 1], d[..., 0]) / (2 * np.pi), 1.0)
    t = np.arccos(np.clip(d[..., 2] / n, -1, 1)) / np.pi
    return u, t


def pixel_directions(h, w):
    """Unit directions ``(h, w, 3)`` of pixel centres."""
    th = np.pi * (np.arange(h) + 0.5) / h
    ph = 2 * np.pi * (0.5 - (np.arange(w) + 0.5) / w)
    st = np.sin(th)[:, None]
    return np.stack(np.broadcast_arrays(st * np.cos(ph)[None], st * np.sin(ph)[None], np.cos(th)[:, None]),
                    axis=-1)


def synthetic_sky(h, w, sun_width, sun_rgb, sun_theta=0.7, sun_phi=2.1):
    """A procedural equirect HDRI ``(h, w, 3)`` float32 for tests and benchmarks: a bluish sky
    gradient over a dim ground (0.05) plus a sun patch ``sun_rgb · exp((d·c − 1) / sun_width)``
    around the direction ``c`` at ``sun_theta``, ``sun_phi`` (radians)."""
    d = pixel_directions(h, w)
    cz = d[..., 2:3]
    sky = np.concatenate([0.3 + 0.2 * cz, 0.4 + 0.3 * cz, 0.6 + 0.3 * cz], axis=-1)
    sky = np.where(cz > 0, sky, 0.05)
    c = np.array([math.sin(sun_theta) * math.cos(sun_phi), math.sin(sun_theta) * math.sin(sun_phi),
                  math.cos(sun_theta)])
    return (sky + np.exp((d @ c - 1) / sun_width)[..., None] * np.asarray(sun_rgb, dtype=np.float64)
            ).astype(np.float32)


def pixel_solid_angles(h, w):
    """Exact solid angle ``(h, w)`` of each pixel (sums to 4π)."""
    edges = np.cos(np.pi * np.arange(h + 1) / h)
    return np.broadcast_to(((2 * np.pi / w) * (edges[:-1] - edges[1:]))[:, None], (h, w)).copy()


def lookup(env, d, interp="linear"):
    """Radiance ``(..., 3)`` in world directions ``d`` (linear: periodic in u, clamped in t)."""
    h, w = env.shape[:2]
    u, t = direction_to_uv(d)
    if interp == "closest":
        j = np.clip(np.floor(u * w).astype(np.int64), 0, w - 1)
        i = np.clip(np.floor(t * h).astype(np.int64), 0, h - 1)
        return env[i, j]
    fx, fy = u * w - 0.5, t * h - 0.5
    x0, y0 = np.floor(fx), np.floor(fy)
    ax, ay = (fx - x0)[..., None], (fy - y0)[..., None]
    x0 = x0.astype(np.int64)
    y0 = y0.astype(np.int64)
    x1 = np.mod(x0 + 1, w)
    x0 = np.mod(x0, w)
    y1 = np.clip(y0 + 1, 0, h - 1)
    y0 = np.clip(y0, 0, h - 1)
    return ((1 - ax) * (1 - ay) * env[y0, x0] + ax * (1 - ay) * env[y0, x1]
            + (1 - ax) * ay * env[y1, x0] + ax * ay * env[y1, x1]).astype(np.float32)


def luminance(rgb):
    return rgb[..., 0] * 0.2126 + rgb[..., 1] * 0.7152 + rgb[..., 2] * 0.0722


def median_cut(env, k=64):
    """Debevec's median cut: K directional lights.

    Parameters
    ----------
    env : (H, W, 3) radiance
    k : number of lights (any k ≥ 1; power-of-two k gives Debevec's balanced tree)

    Returns
    -------
    dirs : (k, 3) world unit directions (energy centroids)
    power : (k, 3) RGB ``Σ L dω`` of each region (W/m²-like: a surface facing the light
        receives ``power · cos``); sums to the whole map's ``Σ L dω``.
    """
    env = np.asarray(env, dtype=np.float64)
    h, w = env.shape[:2]
    if k < 1:
        raise BTFError(f"median cut needs k ≥ 1, got {k}")
    dom = pixel_solid_angles(h, w)
    rad = env * dom[..., None]                        # L dω per pixel, RGB
    en = luminance(rad)
    # summed-area table for O(1) region energies
    sat = np.zeros((h + 1, w + 1))
    sat[1:, 1:] = en.cumsum(0).cumsum(1)

    def energy(r0, r1, c0, c1):
        return sat[r1, c1] - sat[r0, c1] - sat[r1, c0] + sat[r0, c0]

    regions = [(0, h, 0, w)]
    while len(regions) < k:
        # split the most energetic splittable region (balanced for power-of-two k)
        order = sorted(range(len(regions)), key=lambda i: -energy(*regions[i]))
        done = False
        for i in order:
            r0, r1, c0, c1 = regions[i]
            if r1 - r0 < 2 and c1 - c0 < 2:
                continue
            # longer side measured on the sphere: width shrinks with sin θ at the region's centre
            th_c = np.pi * (r0 + r1) / (2 * h)
            wid = (c1 - c0) * (2 * np.pi / w) * max(math.sin(th_c), 1e-3)
            hei = (r1 - r0) * (np.pi / h)
            cut_cols = (wid >= hei and c1 - c0 >= 2) or r1 - r0 < 2
            tot = energy(r0, r1, c0, c1)
            if cut_cols:
                cum = np.array([energy(r0, r1, c0, c) for c in range(c0 + 1, c1)])
                s = c0 + 1 + int(np.argmin(np.abs(cum - tot / 2)))
                new = [(r0, r1, c0, s), (r0, r1, s, c1)]
            else:
                cum = np.array([energy(r0, r, c0, c1) for r in range(r0 + 1, r1)])
                s = r0 + 1 + int(np.argmin(np.abs(cum - tot / 2)))
                new = [(r0, s, c0, c1), (s, r1, c0, c1)]
            regions[i:i + 1] = new
            done = True
            break
        if not done:
            break     # every region is one pixel: fewer lights than asked
    dirs_px = pixel_directions(h, w)
    dirs, power = [], []
    for r0, r1, c0, c1 in regions:
        e = en[r0:r1, c0:c1]
        d = dirs_px[r0:r1, c0:c1]
        wsum = e.sum()
        if wsum > 0:
            c = (d * e[..., None]).sum((0, 1))
        else:
            c = (d * dom[r0:r1, c0:c1, None]).sum((0, 1))
        nc = np.linalg.norm(c)
        c = c / nc if nc > 1e-12 else d[(r1 - r0) // 2, (c1 - c0) // 2]
        dirs.append(c)
        power.append(rad[r0:r1, c0:c1].sum((0, 1)))
    return np.array(dirs), np.array(power)


# ---------------------------------------------------------------------------
# real spherical harmonics
# ---------------------------------------------------------------------------

def sh_basis(dirs, lmax=2):
    """Real orthonormal SH ``(..., (lmax+1)²)`` at unit directions ``(..., 3)``; index l² + l + m."""
    d = np.asarray(dirs, dtype=np.float64)
    d = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-300)
    x = np.clip(d[..., 2], -1, 1)
    phi = np.arctan2(d[..., 1], d[..., 0])
    s = np.sqrt(np.maximum(0.0, 1 - x * x))
    out = np.zeros(d.shape[:-1] + ((lmax + 1) ** 2,))
    # associated Legendre P_l^m(x) (no Condon–Shortley phase) by the standard recurrences
    P = {}
    for m in range(lmax + 1):
        pmm = np.ones_like(x)
        for i in range(1, m + 1):
            pmm = pmm * (2 * i - 1) * s
        P[(m, m)] = pmm
        if m + 1 <= lmax:
            P[(m + 1, m)] = x * (2 * m + 1) * pmm
        for l in range(m + 2, lmax + 1):
            P[(l, m)] = ((2 * l - 1) * x * P[(l - 1, m)] - (l + m - 1) * P[(l - 2, m)]) / (l - m)
    for l in range(lmax + 1):
        for m in range(-l, l + 1):
            am = abs(m)
            K = math.sqrt((2 * l + 1) / (4 * math.pi) * math.factorial(l - am) / math.factorial(l + am))
            if m == 0:
                y = K * P[(l, 0)]
            elif m > 0:
                y = math.sqrt(2) * K * np.cos(m * phi) * P[(l, m)]
            else:
                y = math.sqrt(2) * K * np.sin(am * phi) * P[(l, am)]
            out[..., l * l + l + m] = y
    return out


def sh_project(env, lmax=2, sub=3):
    """SH coefficients ``((lmax+1)², 3)`` of an equirectangular map: ``c = ∫ L Y dω``.

    The map is taken as constant over each pixel and Y is integrated over the
    pixel by a ``sub``-point Gauss–Legendre rule in z = cos θ (exact for the
    zonal polynomials up to degree 2·sub − 1) times ``sub`` uniform azimuths:
    a constant map projects exactly onto Y₀₀ alone.
    """
    env = np.asarray(env, dtype=np.float64)
    h, w = env.shape[:2]
    x, wt = np.polynomial.legendre.leggauss(sub)
    edges = np.cos(np.pi * np.arange(h + 1) / h)             # z at row edges, decreasing
    z0, z1 = edges[1:], edges[:-1]
    z = (0.5 * (z0 + z1))[:, None] + (0.5 * (z1 - z0))[:, None] * x[None]      # (h, sub)
    wz = (0.5 * (z1 - z0))[:, None] * wt[None]                                 # ∫ dz weights
    u = (np.arange(w)[:, None] + (np.arange(sub)[None] + 0.5) / sub) / w       # (w, sub)
    phi = 2 * np.pi * (0.5 - u)
    st = np.sqrt(np.maximum(0, 1 - z * z))
    d = np.stack(np.broadcast_arrays(st[:, :, None, None] * np.cos(phi)[None, None],
                                     st[:, :, None, None] * np.sin(phi)[None, None],
                                     z[:, :, None, None]), axis=-1)            # (h, sub, w, sub, 3)
    Y = sh_basis(d, lmax)                                                      # (h, sz, w, sp, n)
    dw = wz[:, :, None, None] * (2 * np.pi / (w * sub))
    Ypix = (Y * dw[..., None]).sum(axis=(1, 3))                                # (h, w, n) = ∫_pixel Y dω
    return np.einsum("hwn,hwc->nc", Ypix, env[..., :3])


def sh_eval(coeffs, dirs):
    """Radiance ``(..., 3)`` of SH coefficients at directions ``(..., 3)``."""
    coeffs = np.asarray(coeffs, dtype=np.float64)
    lmax = int(round(math.sqrt(coeffs.shape[0]))) - 1
    return sh_basis(dirs, lmax) @ coeffs


# Ramamoorthi–Hanrahan: the clamped-cosine kernel's zonal factors Â_l (l = 0..4)
SH_COSINE_BAND = (math.pi, 2 * math.pi / 3, math.pi / 4, 0.0, -math.pi / 24)


def sh_irradiance(coeffs, normals):
    """Irradiance ``E(n) = ∫ L(ω) max(n·ω, 0) dω`` ``(..., 3)`` from SH radiance coefficients."""
    coeffs = np.asarray(coeffs, dtype=np.float64)
    lmax = int(round(math.sqrt(coeffs.shape[0]))) - 1
    if lmax > 4:
        raise BTFError("sh_irradiance supports lmax ≤ 4")
    band = np.concatenate([[SH_COSINE_BAND[l]] * (2 * l + 1) for l in range(lmax + 1)])
    return sh_basis(normals, lmax) @ (coeffs * band[:, None])


# ---------------------------------------------------------------------------
# per-measured-light binning (seed §5.5.3)
# ---------------------------------------------------------------------------

def binned_env(env, lights, world_to_local=None, mode="interp", cosine=False, visibility=None, table=None,
               light_cosine=False):
    """E_l: the environment integrated over each measured light direction.

    Parameters
    ----------
    env : (H, W, 3) radiance
    lights : Sampling (local frame)
    world_to_local : (3, 3) rows = local x, y, z axes in world coordinates (identity: the plane)
    mode : "interp" — each pixel's ``L dω`` spread over its 3 interpolation neighbours with the
        barycentric weights (exact for the interpolated BTF); "nearest" — Voronoi cells
    cosine : multiply by cos θ (for BTFs stored without the cosine)
    visibility : optional (H, W) or (P, H, W) weights in [0, 1] (shadowing), P shading points
    table : optional ``factor_images.lookup_tables(lights, n)`` (idx, w) images: "interp" weights
        from the nearest table texel instead of ``interp_weights`` (for many frames: the
        table is built once; a 256² texel is ~0.7°, below a 64 × 128 map's pixel); for the lights of a
        cosine-included BTF built with ``cosine=True``, as ``light_cosine`` asks
    light_cosine : the lights of a cosine-included BTF: "interp" spreads each pixel with
        ``interp_weights(…, cosine=True)``, the weights ``BTF.decode`` interpolates such a BTF with (the
        cosine-free part between the lights, the pixel's own cosine put back)

    Returns
    -------
    (n_lights, 3), or (P, n_lights, 3) with a per-point visibility. Pixels below the local
    horizon contribute nothing.
    """
    env = np.asarray(env, dtype=np.float64)
    h, w = env.shape[:2]
    R = np.eye(3) if world_to_local is None else np.asarray(world_to_local, dtype=np.float64)
    d = pixel_directions(h, w).reshape(-1, 3) @ R.T
    rad = (env[..., :3] * pixel_solid_angles(h, w)[..., None]).reshape(-1, 3)
    up = d[:, 2] > 0
    d, rad = d[up], rad[up]
    if cosine:
        rad = rad * d[:, 2:3]
    nl = len(lights)
    Wm = np.zeros((len(d), nl))
    if mode == "interp" and table is not None:
        from ..data.sampling import octa_texel
        r, c = octa_texel(d, table[0].shape[0])
        idx, wt = table[0][r, c].astype(np.int64), table[1][r, c].astype(np.float64)
        np.add.at(Wm, (np.repeat(np.arange(len(d)), 3), idx.ravel()), wt.ravel())
    elif mode == "interp":
        idx, wt = lights.interp_weights(d, cosine=bool(light_cosine))
        np.add.at(Wm, (np.repeat(np.arange(len(d)), 3), idx.ravel()), wt.ravel())
    elif mode == "nearest":
        Wm[np.arange(len(d)), lights.nearest(d)] = 1.0
    else:
        raise BTFError(f"unknown binning mode {mode!r} (interp, nearest)")
    if visibility is None:
        return Wm.T @ rad
    vis = np.asarray(visibility, dtype=np.float64)
    if vis.ndim == 2:
        return Wm.T @ (rad * vis.reshape(-1)[up, None])
    vis = vis.reshape(len(vis), -1)[:, up]                # (P, n_up)
    # Σ_n vis[p, n] Wm[n, l] rad[n, c] as 3 matrix products (a 3-operand einsum runs it as one naive loop, 100×
    # slower: the reference's shadowed world renders spent most of their time there)
    return np.stack([(vis * rad[:, c]) @ Wm for c in range(rad.shape[1])], axis=-1)


def is_env_file(path):
    return os.path.splitext(os.fspath(path))[1].lower() in (".exr", ".hdr", ".png", ".jpg", ".jpeg", ".tif", ".tiff")
