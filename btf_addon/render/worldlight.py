"""World light for the real-time node group (seed §5.5): an equirect world -> a few suns + low-order SH.

The real-time group (``shaders/nodegroups/``) lights a BTF by evaluating it at a handful of light
directions. A world is split into

* **suns** — the world's brightest part, the *excess* ``X(ω) = L(ω)·max(Y(ω) − T, 0)/Y(ω)`` above a
  luminance threshold ``T``, reduced by Debevec's median cut (``envmap.median_cut``) to ``K`` directional
  lights of RGB irradiance ``P_k = Σ_region X dω`` (W/m²-like: a surface facing the sun receives
  ``P_k``); they go through the group's lamp-slot code (the BTF at the sun's direction);
* the **remainder** ``R = L − X`` (bounded by ``T``, so low-frequency), projected onto real spherical
  harmonics of order ``n`` (``(n+1)²`` RGB coefficients, ``envmap.sh_project``). The group lights the BTF
  with it as one more light at the shading normal: ``BTF(v, l = n) · E_R(n) / π`` with
  ``E_R(n) = ∫ R(ω) max(n·ω, 0) dω`` from the coefficients (Ramamoorthi–Hanrahan). Exact for a
  Lambertian BTF; for a view/light-dependent BTF it is the "irradiance-like" approximation of §5.5.1
  (eq. 22 applied to the BTF at normal incidence). Its error for one material under one world is
  *measured* (:func:`material_error`) and the split is chosen from it (:func:`choose_split`).

Total energy is preserved exactly: ``X + R = L`` pixel by pixel, the median cut keeps ``Σ X dω`` and
the order-0 SH term keeps ``∫ R dω``.

Units: radiance as in the map (linear RGB × strength); directions are world unit vectors in
Blender's world convention (``envmap``: Z up, the map's centre along +X). The data handed to the
group is ``K·6 + 3(n+1)²`` floats (≤ 4 suns, n ≤ 2: 51 floats), whatever the map's size; only the
reduced working map (``WORK_ROWS`` × 2·``WORK_ROWS`` RGB float32, 384 KiB) is kept in memory after
the reduction.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import BTFError
from . import envmap

WORK_ROWS = 128             # the working map: 128 × 256 pixels, 1.4° — resolves a small sun's position
ERROR_ROWS = 32             # the map the errors are measured on (32 × 64: 2048 directions per frame)
MAX_SUNS = 4
SH_ORDERS = (0, 1, 2)       # irradiance needs no more: the clamped cosine's band 3 is 0, band 4 is π/24
# the luminance thresholds tried: the excess above T covers this fraction of the sphere's solid angle
SUN_AREA_FRACTIONS = (0.0005, 0.002, 0.01, 0.04)
MAX_WORLD_BYTES = 16 * 1024 * 1024
# the error probe's truth takes the working map's brightest pixels (this fraction of 4π, at most
# MAX_BRIGHT_PIXELS of them) as directional lights of their own
BRIGHT_FRACTION = 0.01
MAX_BRIGHT_PIXELS = 600
# absurd sizes refused before allocating: a 64k × 32k float RGB map would be 24 GiB
MAX_ENV_PIXELS = 16384 * 8192


# ---------------------------------------------------------------------------
# clean-up and reduction
# ---------------------------------------------------------------------------

def sanitize_env(env, name="world"):
    """A map safe to light with: ``(env float32 (H, W, 3), notes [str])``.

    ``envmap.clean_env`` (NaN pixels to 0, +Inf to the largest finite value, negative radiance to 0, each
    with a note naming ``name``); a map that is black everywhere gets a note too (it lights nothing).
    """
    env = np.asarray(env, dtype=np.float32)
    if env.ndim != 3 or env.shape[2] < 3 or env.shape[0] < 1 or env.shape[1] < 2:
        raise BTFError(f"world {name!r}: an environment map needs (H, W, 3) pixels, got shape {env.shape}")
    env, notes = envmap.clean_env(env[..., :3], f"world {name!r}")
    if not np.any(env > 0):
        notes.append(f"world {name!r} is black: it lights nothing (the lamps alone light the BTF)")
    return env, notes


def _row_overlap(h_in, h_out):
    """(h_out, h_in) solid-angle overlaps (in z = cos θ) of the output rows with the input rows."""
    zi = np.cos(np.pi * np.arange(h_in + 1) / h_in)
    zo = np.cos(np.pi * np.arange(h_out + 1) / h_out)
    hi = np.minimum(zo[:-1, None], zi[None, :-1])
    lo = np.maximum(zo[1:, None], zi[None, 1:])
    return np.maximum(hi - lo, 0.0)


def _col_overlap(w_in, w_out):
    """(w_out, w_in) overlaps (in u) of the output columns with the input columns."""
    ui = np.arange(w_in + 1) / w_in
    uo = np.arange(w_out + 1) / w_out
    hi = np.minimum(uo[1:, None], ui[None, 1:])
    lo = np.maximum(uo[:-1, None], ui[None, :-1])
    return np.maximum(hi - lo, 0.0)


def reduce_equirect(env, rows):
    """An equirect map ``(H, W, 3)`` resampled to ``(rows, 2·rows, 3)`` preserving energy.

    Each output pixel is the solid-angle weighted mean of the input radiance it covers (exact
    overlaps in z = cos θ and in azimuth), so ``Σ L dω`` over any union of output pixels equals the
    input's over the same region: a small sun keeps its power and moves at most one output pixel.
    A map smaller than ``rows`` is resampled the same way (pixels split). Processed in row strips
    (≤ 64 MiB of float64 at a time) so a 16k map costs one pass, not a float64 copy of it.
    """
    env = np.asarray(env)
    h, w = env.shape[:2]
    rows = int(rows)
    if rows < 1:
        raise BTFError(f"reduced map needs ≥ 1 row, got {rows}")
    R = _row_overlap(h, rows)                      # (rows, h)
    C = _col_overlap(w, 2 * rows)                  # (2 rows, w)
    acc = np.zeros((rows, 2 * rows, 3))
    strip = max(1, (64 << 20) // (8 * w * 3))
    for r0 in range(0, h, strip):
        r1 = min(h, r0 + strip)
        block = np.asarray(env[r0:r1, :, :3], dtype=np.float64)
        acc += np.einsum("oh,hwc,pw->opc", R[:, r0:r1], block, C, optimize=True)
    norm = R.sum(1)[:, None, None] * C.sum(1)[None, :, None]
    return (acc / norm).astype(np.float32)


def fibonacci_sphere(n):
    """``n`` unit directions ``(n, 3)`` spread evenly over the sphere (a Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = i * math.pi * (3 - math.sqrt(5))
    s = np.sqrt(np.maximum(0, 1 - z * z))
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=1)


def exact_irradiance(env, normals):
    """``E(n) = Σ_pixels L max(n·ω, 0) dω`` ``(N, 3)`` of a map ``(H, W, 3)`` at unit normals ``(N, 3)``."""
    env = np.asarray(env, dtype=np.float64)
    h, w = env.shape[:2]
    d = envmap.pixel_directions(h, w).reshape(-1, 3)
    rad = (env[..., :3] * envmap.pixel_solid_angles(h, w)[..., None]).reshape(-1, 3)
    return np.maximum(np.asarray(normals, dtype=np.float64) @ d.T, 0) @ rad


def rotation_matrix_euler_xyz(rx, ry, rz):
    """Blender's XYZ Euler rotation (radians) as a 3×3 matrix ``Rz · Ry · Rx``."""
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def rotate_env(env, lookup_rotation, rows=None):
    """The map seen through a rotation: ``out(d) = env(M d)`` for world directions ``d``, resampled
    bilinearly on a ``rows × 2·rows`` grid (default the input's size). ``lookup_rotation`` is M, the
    3×3 matrix a world's Mapping node applies to the direction before the image lookup."""
    env = np.asarray(env, dtype=np.float32)
    h = env.shape[0] if rows is None else int(rows)
    d = envmap.pixel_directions(h, 2 * h).reshape(-1, 3)
    return envmap.lookup(env, d @ np.asarray(lookup_rotation, dtype=np.float64).T).reshape(h, 2 * h, 3)


# ---------------------------------------------------------------------------
# the split
# ---------------------------------------------------------------------------

@dataclass
class WorldLight:
    """A world as the real-time group takes it (world frame, radiance units of the map).

    sun_dirs : (K, 3) unit directions towards the suns
    sun_rgb : (K, 3) RGB irradiance of each sun facing it (``Σ X dω`` of its region)
    sh : ((n+1)², 3) real SH coefficients of the remainder's radiance (index l² + l + m), n = ``sh_order``
    threshold : the luminance ``T`` above which the map went into the suns (inf: no suns)
    notes : what was done to the input (``sanitize_env``) and how the split was chosen
    errors : {(K, n, fraction): measured relative error} of the candidates :func:`choose_split` tried
    """
    sun_dirs: np.ndarray
    sun_rgb: np.ndarray
    sh: np.ndarray
    threshold: float = math.inf
    notes: list = field(default_factory=list)
    errors: dict = field(default_factory=dict)
    error: float = float("nan")
    sun_ao: bool = False        # the suns stand for the whole world: occlude them like the SH part
    # per sun, for its shadow in Cycles (``sun_cones``): the half-angle (radians) of the cone about its direction
    # that holds its region, the whole map's ``∫ L dω`` inside that cone (RGB) and the map's mean radiance in a
    # ring just outside it (RGB); None: not computed (the suns then stay unshadowed emission)
    sun_cone: np.ndarray | None = None
    sun_q: np.ndarray | None = None
    sun_ring: np.ndarray | None = None
    # the remainder's SH of order 2 whatever ``sh``'s order (9, 3): its irradiance, which the traced sky divides by
    # (``nodegroups.realtime._Realtime.sky_split``), is within ~1 % at order 2 where order 1 errs by a few %
    irr_sh: np.ndarray | None = None

    @property
    def n_suns(self):
        return int(len(self.sun_dirs))

    @property
    def sh_order(self):
        return int(round(math.sqrt(len(self.sh)))) - 1

    def sh_irradiance(self, normals):
        """``E_R(n)`` ``(N, 3)``: the remainder's irradiance at unit normals ``(N, 3)``."""
        return envmap.sh_irradiance(self.sh, normals)

    def irradiance(self, normals):
        """The whole split's irradiance ``(N, 3)``: suns ``Σ P_k max(n·d_k, 0)`` + ``E_R(n)``."""
        n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        e = self.sh_irradiance(n)
        if self.n_suns:
            e = e + np.maximum(n @ self.sun_dirs.T, 0) @ self.sun_rgb
        return e

    def irradiance_band(self):
        """The SH coefficients pre-multiplied by the clamped cosine's zonal factors Â_l: ``E_R(n) = Y(n)·this``
        ``((n+1)², 3)`` — what the node group sums."""
        band = np.concatenate([[envmap.SH_COSINE_BAND[l]] * (2 * l + 1) for l in range(self.sh_order + 1)])
        return self.sh * band[:, None]

    def to_dict(self):
        return {"sun_dirs": np.asarray(self.sun_dirs).tolist(), "sun_rgb": np.asarray(self.sun_rgb).tolist(),
                "sh": np.asarray(self.sh).tolist(), "threshold": None if not math.isfinite(self.threshold)
                else float(self.threshold), "error": None if not math.isfinite(self.error) else float(self.error),
                "notes": list(self.notes), "sun_ao": bool(self.sun_ao),
                **({} if self.sun_cone is None else {"sun_cone": np.asarray(self.sun_cone).tolist(),
                                                      "sun_q": np.asarray(self.sun_q).tolist(),
                                                      "sun_ring": np.asarray(self.sun_ring).tolist()}),
                **({} if self.irr_sh is None else {"irr_sh": np.asarray(self.irr_sh).tolist()})}

    @classmethod
    def from_dict(cls, d):
        cones = {} if d.get("sun_cone") is None else {
            "sun_cone": np.asarray(d["sun_cone"], dtype=np.float64).reshape(-1),
            "sun_q": np.asarray(d["sun_q"], dtype=np.float64).reshape(-1, 3),
            "sun_ring": np.asarray(d["sun_ring"], dtype=np.float64).reshape(-1, 3)}
        return cls(np.asarray(d["sun_dirs"], dtype=np.float64).reshape(-1, 3),
                   np.asarray(d["sun_rgb"], dtype=np.float64).reshape(-1, 3),
                   np.asarray(d["sh"], dtype=np.float64).reshape(-1, 3),
                   math.inf if d.get("threshold") is None else float(d["threshold"]),
                   list(d.get("notes", [])), {}, float("nan") if d.get("error") is None else float(d["error"]),
                   bool(d.get("sun_ao", False)), **cones,
                   irr_sh=None if d.get("irr_sh") is None else np.asarray(d["irr_sh"], dtype=np.float64).reshape(9, 3))

    def irradiance_sh(self):
        """(9, 3): the remainder's order-2 SH for its irradiance (``irr_sh``, else ``sh`` padded with zeros)."""
        if self.irr_sh is not None:
            return np.asarray(self.irr_sh, dtype=np.float64)
        out = np.zeros((9, 3))
        sh = np.asarray(self.sh, dtype=np.float64)[:9]
        out[:len(sh)] = sh
        return out

    def nbytes(self):
        return int(self.sun_dirs.size + self.sun_rgb.size + self.sh.size + (0 if self.irr_sh is None else 27)) * 4

    def sun_share(self):
        """The suns' share of the split's irradiance on a surface facing their power-weighted mean direction
        (0 without suns): how much of what EEVEE's Shader to RGB reads there is the suns' (``EEVEE_SUN_SHARE_MIN``)."""
        if not self.n_suns:
            return 0.0
        e = np.asarray(self.sun_rgb, dtype=np.float64).mean(axis=1)
        d = (np.asarray(self.sun_dirs, dtype=np.float64) * e[:, None]).sum(axis=0)
        if not np.any(e > 0) or np.linalg.norm(d) == 0:
            return 0.0
        d = d / np.linalg.norm(d)
        es = float((np.maximum(self.sun_dirs @ d, 0.0) * e).sum())
        sky = float(self.sh_irradiance(d[None])[0].mean())
        return es / max(es + sky, 1e-300)


def threshold_for_fraction(env, fraction):
    """The luminance T whose excess region (Y > T) covers ``fraction`` of the sphere's 4π."""
    env = np.asarray(env, dtype=np.float64)
    h, w = env.shape[:2]
    y = envmap.luminance(env).ravel()
    dom = envmap.pixel_solid_angles(h, w).ravel()
    order = np.argsort(-y)
    cum = np.cumsum(dom[order]) / (4 * math.pi)
    k = int(np.searchsorted(cum, fraction))
    return float(y[order[min(k, len(order) - 1)]])


def split_world(env, n_suns, sh_order, threshold, cones=True):
    """Split a (working-size) map into ``n_suns`` suns above luminance ``threshold`` and SH of order
    ``sh_order`` of the rest: a :class:`WorldLight`. ``n_suns = 0`` or an infinite threshold: SH only.
    ``cones``: also each sun's shadow cone (:func:`sun_cones`)."""
    env = np.asarray(env, dtype=np.float64)
    if sh_order not in range(0, 5):
        raise BTFError(f"SH order must be 0..4 for irradiance, got {sh_order}")
    if n_suns > 0 and math.isfinite(threshold):
        y = envmap.luminance(env)
        scale = np.where(y > threshold, (y - threshold) / np.maximum(y, 1e-300), 0.0)
        excess = env * scale[..., None]
    else:
        excess = None
    if excess is not None and np.any(excess > 0):
        dirs, power = envmap.median_cut(excess, int(n_suns))
        keep = power.max(axis=1) > 0
        dirs, power = dirs[keep], power[keep]
        rest = env - excess
    else:
        dirs, power, rest = np.zeros((0, 3)), np.zeros((0, 3)), env
        threshold = math.inf
    sh = np.einsum("hwn,hwc->nc", _pixel_sh(rest.shape[0], rest.shape[1], sh_order), rest)
    irr = sh[:9] if sh_order >= 2 else np.einsum("hwn,hwc->nc", _pixel_sh(rest.shape[0], rest.shape[1], 2), rest)
    wl = WorldLight(dirs, power, sh, float(threshold), irr_sh=irr)
    if cones:
        with_sun_cones(wl, env)
    return wl


# added to the angle of a sun's farthest excess pixel (its far corner) for its shadow cone: float32 acos near 1
# (Cycles' toon compares angles) errs by ~0.02°; as for a lamp's cone (``nodegroups.realtime.LAMP_CONE_MARGIN``)
SUN_CONE_MARGIN = math.radians(0.5)
# the least ``WorldLight.sun_share`` for which EEVEE's output reads the world suns' visibility (``nodegroups.realtime``,
# "EEVEE Sun Shadow"): the visibility is what Shader to RGB reads less the group's estimate of the rest of EEVEE's
# world light, over the suns' irradiance, so an error in that estimate grows as the suns' share falls. Measured
# (docs/world-light.md, sphere on a floor, 32², EEVEE): share 0.50 surface error 0.30 -> 0.14, 0.25 0.25 -> 0.22,
# 0.12 0.27 -> 0.31 (worse: off)
EEVEE_SUN_SHARE_MIN = 0.2
# the ring outside a sun's cone whose mean radiance stands for what a widened cone adds (``sun_cones``)
SUN_RING_WIDTH = math.radians(10.0)


def sun_cones(env, dirs, threshold, sub=16):
    """Each sun's shadow cone on the map ``env`` (the working map the suns were cut from): ``(half_angle (K,),
    Q (K, 3), ring (K, 3))``.

    The group's Cycles output lights with sun k through a Diffuse Toon BSDF pointed at ``dirs[k]`` with this
    half-angle, so Cycles collects the world's radiance inside the cone, occluded, with its own shadow rays.
    The cone holds every excess pixel (``Y > threshold``) nearer this sun than any other, corners included,
    plus ``SUN_CONE_MARGIN``. ``Q`` is ``∫_cone L dω`` of the whole map (pixels cut by the cone's edge by
    ``sub × sub`` sub-pixels): scaling the toon by ``P_k / Q_k`` makes its unoccluded light exactly the
    sun's. ``ring``: the mean radiance between the cone and ``SUN_RING_WIDTH`` beyond it, what a cone widened
    past Cycles' closure weight cutoff lets in per steradian."""
    env = np.asarray(env, dtype=np.float64)[..., :3]
    dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    K = len(dirs)
    if K == 0:
        return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
    h, w = env.shape[:2]
    pd = envmap.pixel_directions(h, w).reshape(-1, 3)
    dom = envmap.pixel_solid_angles(h, w).ravel()
    rad = env.reshape(-1, 3)
    th_edge = np.pi * np.arange(h + 1) / h
    sin_max = np.maximum(np.sin(th_edge[:-1]), np.sin(th_edge[1:]))
    sin_max = np.where((th_edge[:-1] < np.pi / 2) & (th_edge[1:] > np.pi / 2), 1.0, sin_max)
    # the angle from a pixel's centre to its farthest point is at most half its diagonal (≤ 1° at 128 rows)
    half_diag = np.repeat(0.5 * np.hypot(np.pi / h, (2 * np.pi / w) * sin_max), w)
    ang = np.arccos(np.clip(pd @ dirs.T, -1.0, 1.0))          # (pixels, K)
    y = envmap.luminance(env).ravel()
    excess = (y > threshold) if math.isfinite(threshold) else np.zeros(len(y), bool)
    owner = np.argmin(ang, axis=1)
    cone = np.empty(K)
    Q = np.zeros((K, 3))
    ring = np.zeros((K, 3))
    # sub-pixel offsets (row, column fractions) for the pixels the cone's edge cuts
    f = (np.arange(sub) + 0.5) / sub
    for k in range(K):
        mine = excess & (owner == k)
        # a sun none of whose excess pixels is nearest to it (its median-cut box holds pixels nearer another sun)
        # still gets a cone of a few pixels: a cone below a pixel would weigh the map's pixel mean against what
        # Cycles sees of the full-size image there
        far = float((ang[mine, k] + half_diag[mine]).max()) if mine.any() else 4.0 * float(half_diag.max())
        a = min(far + SUN_CONE_MARGIN, math.pi / 2)
        cone[k] = a
        full = ang[:, k] + half_diag <= a
        cut = ~full & (ang[:, k] - half_diag < a)
        q = (rad[full] * dom[full, None]).sum(axis=0)
        if cut.any():
            idx = np.flatnonzero(cut)
            i, j = idx // w, idx % w
            t0 = np.pi * (i[:, None] + f[None, :]) / h                     # sub-row centres (n, sub)
            # each sub-row's share of its pixel's solid angle: its band of cos θ over the pixel's
            z = np.cos(np.pi * (i[:, None] + np.arange(sub + 1)[None, :] / sub) / h)
            band = (z[:, :-1] - z[:, 1:]) / (z[:, :1] - z[:, -1:])          # (n, sub)
            ph = 2 * np.pi * (0.5 - (j[:, None] + f[None, :]) / w)            # sub-column centres (n, sub)
            st, ct = np.sin(t0), np.cos(t0)
            d = np.stack([st[:, :, None] * np.cos(ph)[:, None, :], st[:, :, None] * np.sin(ph)[:, None, :],
                          np.broadcast_to(ct[:, :, None], (len(idx), sub, sub))], axis=-1)
            inside = (d @ dirs[k]) >= math.cos(a)                          # (n, sub, sub)
            share = (inside * band[:, :, None]).sum(axis=(1, 2)) / sub
            q = q + (rad[idx] * (dom[idx] * share)[:, None]).sum(axis=0)
        Q[k] = q
        rg = (ang[:, k] > a) & (ang[:, k] <= a + SUN_RING_WIDTH)
        if rg.any():
            ring[k] = (rad[rg] * dom[rg, None]).sum(axis=0) / dom[rg].sum()
    return cone, Q, ring


def with_sun_cones(wl, env):
    """``wl`` with its suns' shadow cones (:func:`sun_cones`) from the map they were cut from; returns ``wl``."""
    if wl.n_suns and not wl.sun_ao:
        wl.sun_cone, wl.sun_q, wl.sun_ring = sun_cones(env, wl.sun_dirs, wl.threshold)
    return wl


_PIXEL_SH = {}


def _pixel_sh(h, w, order):
    """``∫_pixel Y dω`` ``(h, w, (order+1)²)`` (``envmap.sh_project``'s quadrature), cached per grid."""
    key = (h, w, order)
    if key not in _PIXEL_SH:
        Y = np.zeros((h, w, (order + 1) ** 2))
        # sh_project's own rule: 2-point Gauss–Legendre in z × 2 azimuths per pixel
        x, wt = np.polynomial.legendre.leggauss(2)
        edges = np.cos(np.pi * np.arange(h + 1) / h)
        z0, z1 = edges[1:], edges[:-1]
        z = (0.5 * (z0 + z1))[:, None] + (0.5 * (z1 - z0))[:, None] * x[None]
        wz = (0.5 * (z1 - z0))[:, None] * wt[None]
        u = (np.arange(w)[:, None] + (np.arange(2)[None] + 0.5) / 2) / w
        phi = 2 * np.pi * (0.5 - u)
        st = np.sqrt(np.maximum(0, 1 - z * z))
        for a in range(2):
            for b in range(2):
                d = np.stack(np.broadcast_arrays(st[:, a, None] * np.cos(phi[None, :, b]),
                                                 st[:, a, None] * np.sin(phi[None, :, b]),
                                                 np.broadcast_to(z[:, a, None], (h, w))), axis=-1)
                Y += envmap.sh_basis(d, order) * (wz[:, a, None, None] * (2 * np.pi / (w * 2)))
        _PIXEL_SH[key] = Y
    return _PIXEL_SH[key]


# ---------------------------------------------------------------------------
# radiance transfer (Sloan et al.; Müller et al. for factored BTFs): the angular factors projected on SH
# ---------------------------------------------------------------------------

# what the node group evaluates: band 1 rotates as a vector, band 2 as a matrix, band 3 as a rank-3 tensor. Irradiance
# needs no band 3 (the clamped cosine's is 0), a glossy BTF's transfer does: for the leather FMF-8 the probe's error
# under a soft HDRI is 6.3 % at order 2 and 2.1 % at order 3 (4: 2.1 %; docs/world-light.md, "SH order 3")
TRANSFER_ORDERS = (0, 1, 2, 3)
TRANSFER_COLUMNS = {0: 1, 1: 4, 2: 9, 3: 16}
# band 3's independent entries of a symmetric traceless T (the others follow from T_aab summed over a = 0), in the
# order of the transfer's columns 9..15, and the harmonic cubic each multiplies in Σ T_abc ω_a ω_b ω_c
BAND3_ENTRIES = ((0, 0, 0), (1, 1, 1), (0, 0, 1), (0, 1, 1), (0, 0, 2), (1, 1, 2), (0, 1, 2))
HEMI_ROWS = 48              # the local hemisphere grid the projection integrates over (48 × 192, ≤ 1.9°)


def local_sh_basis(dirs, order):
    """The transfer functions of local directions ``(..., 3)``, the group's column order: 0 = Y00, then for
    order ≥ 1 the band-1 functions of x, y, z (Y11, Y1−1, Y10: each ``√(3/4π)·component``), then for order 2
    the quadratic monomials ``x² − z², y² − z², 2xy, 2xz, 2yz``: band 2 of the lighting is ``ωᵀ S ω`` with S
    symmetric and traceless (:func:`band2_matrices`), i.e. ``S_xx(x² − z²) + S_yy(y² − z²) + S_xy·2xy +
    S_xz·2xz + S_yz·2yz`` with S in the local frame (``F S Fᵀ``); for order 3 the harmonic cubics
    ``x³ − 3xz², y³ − 3yz², 3x²y − 3yz², 3xy² − 3xz², 3x²z − z³, 3y²z − z³, 6xyz``: band 3 is
    ``Σ T_abc ω_a ω_b ω_c`` with T symmetric and traceless (:func:`band3_tensors`), these its entries
    ``T_xxx, T_yyy, T_xxy, T_xyy, T_xxz, T_yyz, T_xyz`` (``BAND3_ENTRIES``) in the local frame."""
    d = np.asarray(dirs, dtype=np.float64)
    Y = envmap.sh_basis(d, min(order, 1))
    if order == 0:
        return Y[..., :1]
    # envmap index l² + l + m: 1 = Y1−1 (y), 2 = Y10 (z), 3 = Y11 (x)
    cols = [Y[..., :1], Y[..., 3:4], Y[..., 1:2], Y[..., 2:3]]
    if order >= 2:
        d = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-300)
        x, y, z = d[..., 0:1], d[..., 1:2], d[..., 2:3]
        cols += [x * x - z * z, y * y - z * z, 2 * x * y, 2 * x * z, 2 * y * z]
    if order >= 3:
        cols += _band3_cubics(x, y, z)
    return np.concatenate(cols, axis=-1)


def _band3_cubics(x, y, z):
    """The harmonic cubics of ``BAND3_ENTRIES`` (a traceless T's ``Σ T_abc ω_a ω_b ω_c`` per free entry)."""
    return [x ** 3 - 3 * x * z * z, y ** 3 - 3 * y * z * z, 3 * x * x * y - 3 * y * z * z, 3 * x * y * y - 3 * x * z * z,
            3 * x * x * z - z ** 3, 3 * y * y * z - z ** 3, 6 * x * y * z]


@functools.lru_cache(maxsize=None)
def _band3_forms():
    """R_m (7, 3, 3, 3): symmetric traceless tensors with ``Y_3m(ω) = Σ R_m,abc ω_a ω_b ω_c`` on the unit sphere
    (fitted exactly: band 3 of ``envmap.sh_basis`` is a harmonic cubic; 80 directions determine the 7 tensors)."""
    d = fibonacci_sphere(80)
    Y = envmap.sh_basis(d, 3)[:, 9:16]
    x, y, z = d.T
    A = np.stack(_band3_cubics(x, y, z), axis=1)
    coef, *_ = np.linalg.lstsq(A, Y, rcond=None)                   # (7 entries, 7 m)
    R = np.zeros((7, 3, 3, 3))
    for m in range(7):
        R[m] = _tensor_from_entries(coef[:, m])
    R.flags.writeable = False           # cached: shared by every caller
    return R


def _tensor_from_entries(e):
    """The symmetric traceless (3, 3, 3) tensor of the 7 free entries ``e`` (``BAND3_ENTRIES`` order)."""
    import itertools
    t = {k: v for k, v in zip(BAND3_ENTRIES, e)}
    t[(2, 2, 2)] = -t[(0, 0, 2)] - t[(1, 1, 2)]
    t[(0, 2, 2)] = -t[(0, 0, 0)] - t[(0, 1, 1)]
    t[(1, 2, 2)] = -t[(0, 0, 1)] - t[(1, 1, 1)]
    T = np.zeros((3, 3, 3))
    for key, v in t.items():
        for p in set(itertools.permutations(key)):
            T[p] = v
    return T


def band3_tensors(sh):
    """``T_c`` (3 colours, 3, 3, 3): the band-3 part of SH radiance coefficients ``(≥ 16, 3)`` as cubic forms,
    ``Σ_m c_3m Y_3m(ω) = Σ T_c,abc ω_a ω_b ω_c`` (world frame)."""
    sh = np.asarray(sh, dtype=np.float64)
    return np.einsum("mc,mabk->cabk", sh[9:16], _band3_forms())


@functools.lru_cache(maxsize=None)
def _band2_forms():
    """Q_m (5, 3, 3): symmetric traceless matrices with ``Y_2m(ω) = ωᵀ Q_m ω`` on the unit sphere (fitted
    exactly: band 2 of ``envmap.sh_basis`` is a quadratic form; 50 directions determine the 5 matrices)."""
    d = fibonacci_sphere(50)
    Y = envmap.sh_basis(d, 2)[:, 4:9]
    # unknowns: S_xx, S_yy, S_xy, S_xz, S_yz of a traceless S (S_zz = −S_xx − S_yy)
    x, y, z = d.T
    A = np.stack([x * x - z * z, y * y - z * z, 2 * x * y, 2 * x * z, 2 * y * z], axis=1)
    coef, *_ = np.linalg.lstsq(A, Y, rcond=None)                   # (5 unknowns, 5 m)
    Q = np.zeros((5, 3, 3))
    for m in range(5):
        sxx, syy, sxy, sxz, syz = coef[:, m]
        Q[m] = [[sxx, sxy, sxz], [sxy, syy, syz], [sxz, syz, -sxx - syy]]
    Q.flags.writeable = False           # cached: shared by every caller
    return Q


def band2_matrices(sh):
    """``S_c`` (3 colours, 3, 3): the band-2 part of SH radiance coefficients ``(≥ 9, 3)`` as quadratic forms,
    ``Σ_m c_2m Y_2m(ω) = ωᵀ S_c ω`` (world frame)."""
    sh = np.asarray(sh, dtype=np.float64)
    return np.einsum("mc,mij->cij", sh[4:9], _band2_forms())


def transfer_weights(lights, order, cosine):
    """``Ŵ (n_lights, T)``: ``∫_{z > 0} w_l(ω) Y_t(ω) [cos θ] dω`` over the local upper hemisphere, with
    ``w_l`` the barycentric weights the BTF is interpolated with (``Sampling.interp_weights``) and Y_t
    :func:`local_sh_basis` (T = 1 or 4): ``Σ_l BTF(v, l) Ŵ_lt`` is the interpolated BTF projected on Y_t.
    ``cosine``: multiply by cos θ (a BTF stored without it); without it the BTF includes the cosine, and w_l are
    ``interp_weights(…, cosine=True)``, as ``BTF.decode`` and the factor images' light tables interpolate it."""
    h, w = HEMI_ROWS, 4 * HEMI_ROWS
    z = np.cos(0.5 * np.pi * np.arange(h + 1) / h)
    dom = np.broadcast_to(((2 * np.pi / w) * (z[:-1] - z[1:]))[:, None], (h, w)).reshape(-1)
    th = 0.5 * np.pi * (np.arange(h) + 0.5) / h
    ph = 2 * np.pi * (np.arange(w) + 0.5) / w
    st = np.sin(th)[:, None]
    d = np.stack(np.broadcast_arrays(st * np.cos(ph)[None], st * np.sin(ph)[None], np.cos(th)[:, None]),
                 axis=-1).reshape(-1, 3)
    Y = local_sh_basis(d, order) * (dom * (d[:, 2] if cosine else 1.0))[:, None]
    idx, wt = lights.interp_weights(d, cosine=not cosine)
    out = np.zeros((len(lights), Y.shape[1]))
    for c in range(3):
        np.add.at(out, idx[:, c], wt[:, c, None] * Y)
    return out


def transfer_atlas(lf, order):
    """The radiance-transfer texture of a factor-image folder (``LoadedFactors``): ``(AH, bpr·T, 4)``
    float32, the angular atlas's block layout with T columns per block instead of NL (T = 1 for order
    0, 4 for order 1, 9 for order 2, 16 for order 3): texel ``((blk % bpr)·T + t, (blk // bpr)·NV + iv)`` holds
    ``Σ_l A_q(k, iv, l) Ŵ_lt`` of the 4 angular scalars of group qg (``blk = k·n_groups + qg``).

    Evaluated like one more light whose "light index" is t (3 views, weights ``w_v``): a linear
    colour model gives ``rgb_t = colour(Σ_j G_j Σ_a w_a B_j(iv_a, t))`` and the world's SH remainder
    contributes ``(1/π) Σ_t rgb_t ⊙ c_t^local`` (the offset of a "linear" colour model is corrected by
    :func:`transfer_offset_scale`). Memory: ``AH × bpr·T × 16`` bytes (a PCMF-8 of 81 views: 81·8 rows).
    """
    if order not in TRANSFER_ORDERS:
        raise BTFError(f"the real-time group's radiance transfer takes orders {TRANSFER_ORDERS}, not {order}")
    Wt = transfer_weights(lf.lights, order, not lf.cosine_included)          # (NL, T)
    T = Wt.shape[1]
    NV, NL, bpr = lf.NV, lf.NL, lf.bpr
    ang = lf.ang
    nblk_rows = ang.shape[0] // NV
    out = np.zeros((ang.shape[0], bpr * T, 4), np.float32)
    for br in range(nblk_rows):
        for bc in range(bpr):
            blk = ang[br * NV:(br + 1) * NV, bc * NL:(bc + 1) * NL].astype(np.float64)     # (NV, NL, 4)
            out[br * NV:(br + 1) * NV, bc * T:(bc + 1) * T] = np.einsum("vlc,lt->vtc", blk, Wt)
    return out


def bent_normals(lf, n_uv=8):
    """Per measured view, the BTF's own bent normal: the direction of ``∫ ρ(v, ω) ω dω`` over the local upper
    hemisphere, ρ the BTF (cosine-included) averaged over texels and colours, interpolated over the lights as the
    BTF is. ``(NV, 3)`` float32 unit vectors in the local (x, y, z = N) frame.

    A Lambertian surface gives N = (0, 0, 1); a glossy one leans towards the view's mirror direction, as its
    response does. A cosine lobe about it stands for the BTF's lobe where the world is occluded: the Ambient
    Occlusion node's visibility about the bent normal instead of N (the floor in front of a glossy sphere sees
    the sphere in its mirror direction, a grazing view of the sphere's underside sees the floor; docs/world-light.md).
    Where the response's moment is ~0 or points below the horizon, N. ``n_uv``²: texel centres averaged."""
    W = transfer_weights(lf.lights, 1, not lf.cosine_included)[:, 1:4]       # (NL, 3): ∝ ∫ w_l ω [cos] dω
    g = (np.arange(n_uv) + 0.5) / n_uv
    uv = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    NV, NL, T = len(lf.views), len(lf.lights), len(uv)
    lv = lf.lights.vectors
    out = np.zeros((NV, 3))
    for iv, v in enumerate(lf.views.vectors):
        val = lf.decode_points(np.repeat(v[None], NL * T, axis=0), np.repeat(lv, T, axis=0), np.tile(uv, (NL, 1)))
        rho = val[:, :3].reshape(NL, T, -1).mean(axis=(1, 2))
        out[iv] = np.maximum(rho, 0.0) @ W
    norm = np.linalg.norm(out, axis=1)
    ok = (norm > 1e-12) & (out[:, 2] > 1e-3 * np.maximum(norm, 1e-300))
    res = np.tile([0.0, 0.0, 1.0], (NV, 1))
    res[ok] = out[ok] / norm[ok, None]
    return res.astype(np.float32)


def transfer_offset_scale(lights, order, cosine):
    """``S_t = Σ_l Ŵ_lt`` (T,): a colour model's constant offset projects to ``offset · S_t``."""
    return transfer_weights(lights, order, cosine).sum(0)


def sh_to_transfer(sh, order):
    """World SH coefficients (envmap order, index l² + l + m) -> the group's transfer order (T, 3):
    row 0 = c00, rows 1..3 = the band-1 vector (c11, c1−1, c10) = its x, y, z components."""
    sh = np.asarray(sh, dtype=np.float64)
    if order == 0:
        return sh[:1]
    return np.stack([sh[0], sh[3], sh[1], sh[2]])


def transfer_radiance(vals_t, sh, frames, order):
    """``(1/π) Σ_t rgb_t ⊙ c_t^local`` for points with transfer responses ``vals_t (N, T, 3)`` in frames
    ``(N, 3, 3)`` (rows = local x, y, z in world): band 1 rotates as a vector, ``c_local = F c_world``."""
    c = sh_to_transfer(sh, order)                                          # (T, 3)
    out = vals_t[:, 0] * c[0]
    if order >= 1:
        cl = np.einsum("nij,jc->nic", frames, c[1:4])                       # (N, 3 local axes, 3 colours)
        out = out + (vals_t[:, 1:4] * cl).sum(1)
    if order >= 2:
        Sl = np.einsum("nia,cab,njb->ncij", frames, band2_matrices(sh), frames)   # F S Fᵀ per colour
        coef = np.stack([Sl[..., 0, 0], Sl[..., 1, 1], Sl[..., 0, 1], Sl[..., 0, 2], Sl[..., 1, 2]], axis=1)
        out = out + (vals_t[:, 4:9] * coef).sum(1)
    if order >= 3:
        Tl = np.einsum("nia,njb,nkd,cabd->ncijk", frames, frames, frames, band3_tensors(sh))   # T(F·, F·, F·)
        coef = np.stack([Tl[:, :, a, b, d] for a, b, d in BAND3_ENTRIES], axis=1)              # (N, 7, 3)
        out = out + (vals_t[:, 9:16] * coef).sum(1)
    return out / math.pi


# ---------------------------------------------------------------------------
# measured error, per material
# ---------------------------------------------------------------------------

def _frames(normals):
    """Tangent frames ``(N, 3, 3)`` (rows = local x, y, z in world) around unit normals."""
    n = np.asarray(normals, dtype=np.float64)
    ref = np.where(np.abs(n[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    x = np.cross(ref, n)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(n, x)
    return np.stack([x, y, n], axis=1)


class ErrorProbe:
    """Sample points where a world split's error is measured for one BTF (``reference.PointEvaluator``).

    ``n_frames`` shading frames with normals spread over the sphere, 3 local view directions per frame
    (θ 0°, 35°, 65°, spread azimuths) and ``n_uv`` texture positions. Truth: every pixel of the
    ``ERROR_ROWS`` map through the measured lights' interpolation weights (``envmap.binned_env``, as the
    reference renders a world). A split's approximation is what the group computes: the BTF at each sun
    plus the remainder by radiance transfer of order ``sh_order`` (:func:`transfer_radiance`; order 2 is
    measured too, through the same projection, though the group does not build it).
    """

    def __init__(self, ev, env, n_frames=24, n_uv=2, seed=0):
        self.ev = ev
        env = np.asarray(env, dtype=np.float64)
        self.small = reduce_equirect(env, ERROR_ROWS) if env.shape[0] != ERROR_ROWS else env
        rng = np.random.default_rng(seed)
        self.normals = fibonacci_sphere(n_frames)
        self.F = _frames(self.normals)
        ths = np.radians([0.0, 35.0, 65.0])
        vloc = []
        for k, th in enumerate(ths):
            ph = 2.4 * k + rng.uniform(0, 2 * math.pi, n_frames)
            vloc.append(np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.full(n_frames, np.cos(th))], 1))
        nF, nV, nU = n_frames, len(ths), n_uv
        self.per = nV * nU
        v = np.repeat(np.stack(vloc, 1).reshape(nF * nV, 3), nU, axis=0)         # (n, 3), frame-major
        uv = np.tile(rng.uniform(0, 1, (nU, 2)), (nF * nV, 1))
        self.v, self.uv = v, uv
        lights = ev.lights
        nl = len(lights)
        lv = lights.vectors
        n = len(v)
        self.vals = self._eval(np.repeat(v, nl, axis=0), np.tile(lv, (n, 1)), np.repeat(uv, nl, axis=0)
                               ).reshape(n, nl, 3)                              # BTF at every measured light
        h, w = self.small.shape[:2]
        d = envmap.pixel_directions(h, w).reshape(-1, 3)
        self.dom = envmap.pixel_solid_angles(h, w).reshape(-1)
        from .factor_images import lookup_tables
        from ..data.sampling import octa_texel
        tab = lookup_tables(lights, 128, cosine=bool(ev.cosine_included))
        # per frame: the (pixels × lights) weights binned_env would use (cosine for a BTF without it)
        self.Wf = np.zeros((nF, len(d), nl), np.float32)
        for f in range(nF):
            dl = d @ self.F[f].T
            up = dl[:, 2] > 0
            r, c = octa_texel(dl[up], tab[0].shape[0])
            idx, wt = tab[0][r, c].astype(np.int64), tab[1][r, c].astype(np.float64)
            if not ev.cosine_included:
                wt = wt * dl[up, 2:3]
            Wm = np.zeros((int(up.sum()), nl))
            np.add.at(Wm, (np.repeat(np.arange(len(idx)), 3), idx.ravel()), wt.ravel())
            self.Wf[f, up] = Wm
        self._sun_cache = {}
        # the truth: the map's bright part (luminance above the threshold of BRIGHT_FRACTION) as one
        # directional light per working-map pixel — a small sun keeps its true direction, not the
        # 5.6° error-map pixel's — plus the rest through the error map's pixels
        Tb = threshold_for_fraction(env, BRIGHT_FRACTION)
        y = envmap.luminance(env)
        bright = y > Tb
        if bright.sum() > MAX_BRIGHT_PIXELS:
            Tb = float(np.sort(y.ravel())[-MAX_BRIGHT_PIXELS - 1])
            bright = y > Tb
        hw, ww = env.shape[:2]
        dirs = envmap.pixel_directions(hw, ww)[bright]
        power = (env * envmap.pixel_solid_angles(hw, ww)[..., None])[bright]
        rest = np.where(bright[..., None], 0.0, env)
        self.exact = self.suns(dirs, power, cache=False) + self.response(reduce_equirect(rest, ERROR_ROWS))

    def _eval(self, v, l, uv):
        vals = self.ev.eval(v, l, uv).astype(np.float64)
        return vals if vals.shape[1] == 3 else np.repeat(vals[:, :1], 3, axis=1)

    def response(self, env_small):
        """``(1/π) Σ_l BTF(v, l) E_l`` ``(n, 3)`` at the probe's points for an ``ERROR_ROWS`` map."""
        rad = env_small.reshape(-1, 3) * self.dom[:, None]
        E = np.matmul(self.Wf.transpose(0, 2, 1), rad.astype(np.float32)).astype(np.float64)   # (nF, nl, 3)
        E = np.repeat(E, self.per, axis=0)
        return (self.vals * E).sum(1) / math.pi

    def suns(self, dirs, power, cache=True):
        """The suns' part ``(n, 3)``: the BTF at each sun's local direction × its irradiance / π."""
        dirs, power = np.asarray(dirs, dtype=np.float64).reshape(-1, 3), np.asarray(power, np.float64).reshape(-1, 3)
        key = (dirs.tobytes(), power.tobytes())
        if cache and key in self._sun_cache:
            return self._sun_cache[key]
        n, K = len(self.v), len(dirs)
        out = np.zeros((n, 3))
        if K:
            # every (point, sun) at once: one evaluator call
            lloc = np.einsum("fij,kj->fki", self.F, dirs)                      # (nF, K, 3)
            lloc = np.repeat(lloc, self.per, axis=0).reshape(n * K, 3)
            pi = np.repeat(np.arange(n), K)
            ki = np.tile(np.arange(K), n)
            up = lloc[:, 2] > 0
            val = self._eval(self.v[pi[up]], lloc[up], self.uv[pi[up]])
            cosf = 1.0 if self.ev.cosine_included else lloc[up, 2:3]
            np.add.at(out, pi[up], val * power[ki[up]] * cosf / math.pi)
        if cache:
            self._sun_cache[key] = out
        return out

    def approx(self, wl):
        """What the group computes for the split ``wl`` at the probe's points ``(n, 3)``."""
        h, w = self.small.shape[:2]
        rest = envmap.sh_eval(wl.sh, envmap.pixel_directions(h, w)).reshape(h, w, 3)
        return self.suns(wl.sun_dirs, wl.sun_rgb) + self.response(rest)

    def error(self, wl):
        """Relative RMSE of the split against the exact response (``metrics.relative_rmse``)."""
        from ..data.metrics import relative_rmse
        return float(relative_rmse(self.exact, self.approx(wl)))


def irradiance_error(env, wl, n_normals=256):
    """Relative RMSE of the split's irradiance over ``n_normals`` normals against the map's exact one
    (the material-free measure: what a Lambertian BTF would show)."""
    from ..data.metrics import relative_rmse
    nrm = fibonacci_sphere(n_normals)
    return float(relative_rmse(exact_irradiance(env, nrm), wl.irradiance(nrm)))


def choose_split(env, evaluator=None, max_suns=MAX_SUNS, orders=TRANSFER_ORDERS, fractions=SUN_AREA_FRACTIONS,
                 target=0.02, name="world", probe=None):
    """Choose the suns and the SH order for one map (and one BTF) from measured errors.

    Parameters
    ----------
    env : (H, W, 3) radiance (any size; reduced to ``WORK_ROWS`` rows first)
    evaluator : ``reference.PointEvaluator`` of the BTF, or None (then the irradiance error decides)
    max_suns : the most suns tried (each is one more light evaluation in the group: 1, 2, 4 ≤ this)
    orders : SH orders tried (the group builds ``TRANSFER_ORDERS``); fractions : sun-region sizes tried
        (``threshold_for_fraction``)
    target : relative error that is good enough: the cheapest candidate within it wins (cost: one light
        evaluation per sun, 1/3, 4/3, 3, 16/3 for transfer orders 0, 1, 2, 3); if none is, the most accurate
        one (within 10 % + 0.5 points of the best error, then the cheapest)

    Returns
    -------
    :class:`WorldLight` with ``errors`` ({(suns, order, fraction): error}), ``error`` (the chosen one's)
    and ``notes`` (the clean-up and the choice, in words).
    """
    env, notes = sanitize_env(env, name)
    work = reduce_equirect(env, WORK_ROWS) if env.shape[:2] != (WORK_ROWS, 2 * WORK_ROWS) else env
    if not np.any(work > 0):
        return WorldLight(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((1, 3)), math.inf, notes, {}, 0.0)
    if probe is None and evaluator is not None:
        probe = ErrorProbe(evaluator, work)
    small = reduce_equirect(work, ERROR_ROWS)

    def measure(wl):
        return probe.error(wl) if probe is not None else irradiance_error(small, wl)

    cands = {}
    ks = [k for k in (1, 2, 4, 8) if k <= max_suns]
    for order in orders:
        cands[(0, order, 0.0)] = split_world(work, 0, order, math.inf, cones=False)
        for frac in fractions:
            T = threshold_for_fraction(work, frac)
            for k in ks:
                cands[(k, order, frac)] = split_world(work, k, order, T, cones=False)
    errors = {key: measure(wl) for key, wl in cands.items()}

    def cost(key):       # light evaluations: one per sun, 3 pairs (1/3) per transfer column
        return key[0] + TRANSFER_COLUMNS.get(key[1], 9) / 3.0

    ok = [key for key, e in errors.items() if e <= target]
    if ok:
        best = min(ok, key=lambda k: (cost(k), errors[k]))
        why = f"the cheapest within {target:.1%}"
    else:
        emin = min(errors.values())
        best = min((k for k, e in errors.items() if e <= emin * 1.1 + 0.005), key=lambda k: (cost(k), errors[k]))
        why = f"none within {target:.1%}: the cheapest within 10 % + 0.5 points of the best"
    wl = with_sun_cones(cands[best], work)
    wl.errors, wl.error = errors, errors[best]
    measure_name = "BTF response" if probe is not None else "irradiance"
    notes.append(f"world {name!r}: {wl.n_suns} sun(s) + SH order {wl.sh_order}, {measure_name} error "
                 f"{wl.error:.2%} ({why}; {len(errors)} candidates measured)")
    wl.notes = notes
    return wl


def world_from_env(env, rotation=None, evaluator=None, name="world", **kw):
    """:func:`choose_split` of a world whose direction ``d`` shows the map at ``rotation · d`` (a
    Mapping node's 3×3 matrix; None: none). The map is reduced first, then rotated on the working grid.
    Returns ``(WorldLight, the working map in world orientation (WORK_ROWS, 2·WORK_ROWS, 3))``."""
    env, notes = sanitize_env(env, name)
    work = reduce_equirect(env, WORK_ROWS)
    if rotation is not None and not np.allclose(rotation, np.eye(3)):
        work = rotate_env(work, rotation)
    wl = choose_split(work, evaluator, name=name, **kw)
    wl.notes = notes + [n for n in wl.notes if n not in notes]
    return wl, work
