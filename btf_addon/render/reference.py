"""A numpy reference renderer: direct lighting straight from a BTF (the truth Blender renders are tested against).

Conventions are those of ``shaders/scene.py`` (the Blender side builds the same
scene):

* ``plane`` — ``sx × sy`` in z = 0 centred at the origin (``sx = W/max(W,H)``,
  ``sy = H/max(W,H)``, so 1 × 1 m for a square BTF), UV (0, 0) at
  (−sx/2, −sy/2), u along +X, v along +Y; local frame = world frame.
* ``sphere`` — radius 0.5 at the origin (analytic here; a 96 × 48 smooth mesh in
  Blender): ``u = ψ/2π`` (ψ = atan2(y, x) mod 2π), ``v = 1 − ϑ/π``; tangent
  x = (−sin ψ, cos ψ, 0), z = radial, y = z × x (north).
* ``sphere+floor`` — that sphere on a 3 × 3 m floor square in z = −0.5 centred
  under it, normal +Z, local frame = world frame, UV ``(x + 1.5) / sx``,
  ``(y + 1.5) / sy`` (the BTF repeated, one tile per ``sx × sy`` as on the plane).
  The two shadow each other: shadow rays test the sphere and the floor.
* ``top-ortho`` — orthographic from (0, 0, 2) looking down, ortho scale 1 on the
  larger image side: frames the plane's UV square exactly for an image in the
  BTF's aspect, row 0 = v = 1 = BTF row 0, every pixel at its centre.
* ``orbit:θ,φ,D`` — perspective from ``D·(sin θ cos φ, sin θ sin φ, cos θ)``
  looking at the origin, right ``r = (−sin φ, cos φ, 0)``, up ``u = c × r``,
  horizontal ``tan(fov/2) = 0.36`` (Blender's 50 mm lens, 36 mm sensor).
* Coverage: a BTF seen through a synthesized ID map (``synth.coverage.Coverage``, ``render --reference
  --coverage DIR``) is rendered like any source: the UV square is the map's output grid, and the
  bilinear filter blends the 4 output texels around a point, each read at its own source texel. A map
  with frame angles (own UVs, ``coverage_images``) turns the local view and light by the α of the
  point's tap-0 texel first (``synth.coverage.rotate_to_frame``).
* Texture lookups: the BTF's 3 nearest views × 3 nearest lights, barycentric
  (``Sampling.interp_weights``), bilinear in space with periodic wrap
  (``factor_images.bilinear_taps``) — the same interpolation as ``BTF.slice``
  plus Blender's Linear/Repeat texture filtering. A closure model
  (``compress --method closure``) is evaluated at the true view and light
  (``ClosureFit.eval_points``): that is its definition, and what Blender's
  closures compute.

Units
-----
BTF values are reflectance units (``π f_r cos θ_l``; a white Lambertian reads
``cos θ_l``). A light delivering irradiance ``E`` (W/m², measured facing the
light) gives outgoing radiance ``L = BTF · E · SUN_RADIANCE_FACTOR``
(× cos θ_l when the BTF is stored without the cosine). Irradiance per light:
sun ``E = S``; point ``E = P/(4π d²)``; spot ``E = P/(4π d²) · smoothstep``
(Blender's spot blend); area (square, one-sided Lambertian emitter of radiance
``P/(π A)``) ``E = Σ_strata L_e cos θ_e dA / d²``; environment
``E_l = Σ_pixels w_l(ω) L(ω) dω`` per measured light direction (exact for the
interpolated BTF, ``envmap.binned_env``; on curved objects with many
frames the weights come from a 256² lookup table). ``ambient`` A adds
``A · BTF(x, v, l = normal)`` (a uniform radiance A seen through the
normal-incidence reflectance, unshadowed). Output: linear float32 ``(H, W, 3)``.
"""
from __future__ import annotations

import math

import numpy as np

from ..data.btf import BTFSource
from ..errors import BTFError
from . import envmap
from .factor_images import LoadedFactors, bilinear_taps

# Measured with Cycles (bpy 5.0.1, CPU, 16 spp, Standard view, EXR): a 1 × 1 m plane with a
# white Diffuse BSDF (albedo 1) under a sun of strength 1 at θ = 0 seen from top-ortho reads
# 0.318310 in every interior pixel (= 1/π to 6 digits), 0.159155 at θ = 60° (the cosine); a
# 100 W point light 1 m above reads 2.521 at the centre pixels (P/(4π d²)/π = 2.526 at their
# r² = 1 + 2/32²). Blender's light "strength" is irradiance, so radiance = E · albedo / π.
SUN_RADIANCE_FACTOR = 1.0 / math.pi
ORBIT_TAN_HALF_FOV = 0.36
PLANE_Z = 0.0
SPHERE_RADIUS = 0.5
FLOOR_Z = -0.5
FLOOR_SIZE = 3.0
SCENES = ("plane", "sphere", "sphere+floor")
TOP_ORTHO_HEIGHT = 2.0
REFERENCE_AREA_STRATA = 8       # per side; the truth needs more than the shader's default 2
# exact env binning calls interp_weights for every (frame, env pixel); beyond this many a 256²
# lookup table (built once, 0.7° texels, finer than the env pixels) supplies the weights
ENV_EXACT_BUDGET = 200_000
ENV_TABLE_SIZE = 256


# ---------------------------------------------------------------------------
# BTF evaluation at points (view, light, uv each per point)
# ---------------------------------------------------------------------------

class PointEvaluator:
    """``eval(view_loc (N,3), light_loc (N,3), uv (N,2)) -> (N, C)`` for a BTF, Compressed or LoadedFactors."""

    def __init__(self, obj, closure_views="stochastic"):
        self.obj = obj
        self.closure_views = closure_views
        if isinstance(obj, LoadedFactors):
            # with a coverage ID map the UV square is its output grid (decode_points reads through it)
            self.width, self.height = obj.surface_size
            self.views, self.lights = obj.views, obj.lights
            self.cosine_included = obj.cosine_included
            self.n_channels = len(obj.manifest["channels"])
        elif hasattr(obj, "views") and hasattr(obj, "width"):
            self.width, self.height = obj.width, obj.height
            self.views, self.lights = obj.views, obj.lights
            self.cosine_included = bool(obj.cosine_included)
            self.n_channels = obj.n_channels
        else:
            raise BTFError(f"cannot render a {type(obj).__name__} (need a BTF, Compressed or factor images)")

    def eval(self, v, l, uv):
        v = np.asarray(v, dtype=np.float64).reshape(-1, 3)
        l = np.asarray(l, dtype=np.float64).reshape(-1, 3)
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        n = len(v)
        if n == 0:
            return np.zeros((0, self.n_channels), np.float32)
        if isinstance(self.obj, LoadedFactors):
            return self.obj.decode_points(v, l, uv)
        angle = getattr(self.obj, "frame_angle", None) if hasattr(self.obj, "source_texel") else None
        if angle is not None:
            # a coverage map over own UVs: the chart's content is rotated by α, so the ABRDF is read in
            # the frame turned by α (the α of tap 0 of the output grid, as every renderer reads it)
            from ..synth.coverage import rotate_to_frame
            rows, cols, _ = bilinear_taps(uv, self.width, self.height)
            a = angle[rows[:, 0], cols[:, 0]]
            v, l = rotate_to_frame(v, a), rotate_to_frame(l, a)
        if getattr(self.obj, "method", None) == "closure" and isinstance(getattr(self.obj, "src", None), BTFSource) \
                and hasattr(self.obj, "source_texel"):
            # a closure model through a coverage ID map (synth.coverage.Coverage): the bilinear taps of
            # the output grid, each corner's source texel (blend per corner), the closures there
            rows, cols, wts = bilinear_taps(uv, self.width, self.height)
            src = self.obj.src
            srows, scols = np.divmod(self.obj.source_texel[rows * self.width + cols], src.width)
            return src.eval_points(v, l, uv, views=self.closure_views, taps=(srows, scols, wts))
        if getattr(self.obj, "method", None) == "closure":
            # a closure model is defined at every direction: its closures at the true view and
            # light (what Blender evaluates), not its values at the measured pairs interpolated
            # over the 3 nearest lights, which departs from it wherever a light lies between (or,
            # towards a curved surface's terminator, beyond) the measured directions
            return self.obj.eval_points(v, l, uv, views=self.closure_views)
        iv, wv = self.views.interp_weights(v)
        il, wl = self.lights.interp_weights(l, cosine=bool(self.cosine_included))
        rows, cols, wts = bilinear_taps(uv, self.width, self.height)
        # every (point, pair, tap) entry: key = measured pair, texel, weight
        pi = np.repeat(np.arange(n), 36)
        a = np.tile(np.repeat(np.arange(3), 12), n)
        b = np.tile(np.repeat(np.tile(np.arange(3), 3), 4), n)
        c = np.tile(np.arange(4), 9 * n)
        w = (wv[pi, a] * wl[pi, b] * wts[pi, c]).astype(np.float32)
        keep = w > 0
        pi, a, b, c, w = pi[keep], a[keep], b[keep], c[keep], w[keep]
        ivs, ils = iv[pi, a], il[pi, b]
        ys, xs = rows[pi, c], cols[pi, c]
        out = np.zeros((n, self.n_channels), np.float32)
        # any BTF source: a table gathers the points, a model decodes each pair once over its texels
        vals = self.obj.values_at(ivs, ils, ys * self.width + xs)
        np.add.at(out, pi, vals * w[:, None])
        return out


# ---------------------------------------------------------------------------
# cameras and geometry
# ---------------------------------------------------------------------------

def camera_rays(camera, size, aspect=(1.0, 1.0)):
    """Ray origins and directions ``(H*W, 3)`` for a parsed camera spec, row-major from the top row."""
    w, h = int(size[0]), int(size[1])
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    jj, ii = jj.ravel(), ii.ravel()
    kind = camera["kind"]
    if kind == "top-ortho":
        m = max(w, h)
        x = (jj / w - 0.5) * (w / m)
        y = (0.5 - ii / h) * (h / m)
        o = np.stack([x, y, np.full_like(x, TOP_ORTHO_HEIGHT)], axis=1)
        d = np.broadcast_to([0.0, 0.0, -1.0], o.shape).copy()
        return o, d
    if kind == "orbit":
        th, ph, dist = math.radians(camera["theta"]), math.radians(camera["phi"]), float(camera["dist"])
        c = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
        r = np.array([-math.sin(ph), math.cos(ph), 0.0])
        u = np.cross(c, r)
        a = ORBIT_TAN_HALF_FOV * (2 * jj / w - 1)
        b = ORBIT_TAN_HALF_FOV * (h / w) * (1 - 2 * ii / h)
        d = a[:, None] * r + b[:, None] * u - c
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.broadcast_to(dist * c, d.shape).copy(), d
    raise BTFError(f"unknown camera kind {kind!r} (top-ortho, orbit)")


def intersect(scene, o, d, btf_w, btf_h):
    """Hits of rays with the scene object.

    Returns hit mask (N,), points (N,3), uv (N,2), frame (N,3,3) with rows = local x, y, z in world.
    """
    n = len(o)
    P = np.zeros((n, 3))
    uv = np.zeros((n, 2))
    F = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    if scene == "plane":
        m = max(btf_w, btf_h)
        sx, sy = btf_w / m, btf_h / m
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (PLANE_Z - o[:, 2]) / d[:, 2]
        P = o + t[:, None] * d
        hit = (t > 0) & (np.abs(P[:, 0]) <= sx / 2) & (np.abs(P[:, 1]) <= sy / 2) & np.isfinite(t)
        uv = np.stack([(P[:, 0] + sx / 2) / sx, (P[:, 1] + sy / 2) / sy], axis=1)
        return hit, P, uv, F
    if scene == "sphere+floor":
        hs, Ps, uvs, Fs = intersect("sphere", o, d, btf_w, btf_h)
        m = max(btf_w, btf_h)
        sx, sy = btf_w / m, btf_h / m
        with np.errstate(divide="ignore", invalid="ignore"):
            tf = (FLOOR_Z - o[:, 2]) / d[:, 2]
        Pf = o + tf[:, None] * d
        hf = (tf > 0) & np.isfinite(tf) & (np.abs(Pf[:, 0]) <= FLOOR_SIZE / 2) & (np.abs(Pf[:, 1]) <= FLOOR_SIZE / 2)
        ts = np.where(hs, np.einsum("ni,ni->n", Ps - o, d), np.inf)
        floor = hf & ~(hs & (ts <= np.where(hf, tf, np.inf)))
        uvf = np.stack([(Pf[:, 0] + FLOOR_SIZE / 2) / sx, (Pf[:, 1] + FLOOR_SIZE / 2) / sy], axis=1)
        P = np.where(floor[:, None], Pf, Ps)
        uv = np.where(floor[:, None], uvf, uvs)
        F = np.where(floor[:, None, None], np.eye(3)[None], Fs)
        return hs | hf, P, uv, F
    if scene == "sphere":
        R = SPHERE_RADIUS
        bq = (o * d).sum(1)
        cq = (o * o).sum(1) - R * R
        disc = bq * bq - cq
        hit = disc >= 0
        sq = np.sqrt(np.maximum(disc, 0))
        t = -bq - sq
        t = np.where(t > 1e-9, t, -bq + sq)
        hit &= t > 1e-9
        P = o + t[:, None] * d
        nrm = P / R
        psi = np.mod(np.arctan2(nrm[:, 1], nrm[:, 0]), 2 * np.pi)
        vth = np.arccos(np.clip(nrm[:, 2], -1, 1))
        uv = np.stack([psi / (2 * np.pi), 1 - vth / np.pi], axis=1)
        tx = np.stack([-np.sin(psi), np.cos(psi), np.zeros(n)], axis=1)
        ty = np.cross(nrm, tx)
        F = np.stack([tx, ty, nrm], axis=1)
        return hit, P, uv, F
    raise BTFError(f"the reference renders the {', '.join(SCENES)} scenes only, not {scene!r}")


def scene_occluded(scene, P, to_light, dist):
    """Shadow rays against the scene's own geometry: ``(N,)`` bool, True where the segment from
    ``P`` along the unit ``to_light`` (N, 3) up to ``dist`` (N,) meets the sphere or the floor of
    ``sphere+floor`` (the plane and the lone sphere shadow nothing but themselves, which the
    light cosine already does)."""
    n = len(P)
    if scene != "sphere+floor":
        return np.zeros(n, bool)
    w = np.broadcast_to(to_light, (n, 3))
    dist = np.broadcast_to(dist, (n,))
    eps = 1e-7
    bq = np.einsum("ni,ni->n", P, w)
    cq = np.einsum("ni,ni->n", P, P) - SPHERE_RADIUS ** 2
    disc = bq * bq - cq
    sq = np.sqrt(np.maximum(disc, 0))
    # the entry point: a point on the lit side of the sphere has its roots at 0 and behind it
    t1, t2 = -bq - sq, -bq + sq
    sphere = (disc > 0) & (t1 > eps) & (t1 < dist) & (t2 - t1 > eps)
    with np.errstate(divide="ignore", invalid="ignore"):
        tf = (FLOOR_Z - P[:, 2]) / w[:, 2]
    q = P + tf[:, None] * w
    floor = ((tf > eps) & (tf < dist) & np.isfinite(tf)
             & (np.abs(q[:, 0]) <= FLOOR_SIZE / 2) & (np.abs(q[:, 1]) <= FLOOR_SIZE / 2))
    return sphere | floor


def occluded_fraction(scene, P, normals, n_dirs=256):
    """Cosine-weighted fraction ``(N,)`` of the hemisphere about each unit normal ``(N, 3)`` at points ``P``
    ``(N, 3)`` that the scene's own geometry hides (``scene_occluded`` along ``n_dirs`` Fibonacci directions):
    what a uniform sky loses there, the truth the tests and benchmarks hold an AO or traced sky against."""
    from .worldlight import fibonacci_sphere
    dirs = fibonacci_sphere(int(n_dirs))
    out = np.zeros(len(P))
    for k in range(len(P)):
        c = dirs @ normals[k]
        up = c > 0
        n_up = int(up.sum())
        b = scene_occluded(scene, np.broadcast_to(P[k], (n_up, 3)), dirs[up], np.full(n_up, np.inf))
        out[k] = (c[up] * b).sum() / c[up].sum()
    return out


def occluded(P, to_light, dist, occluder):
    """Shadow ray test against the optional occluder (a square parallel to z = 0).

    occluder : None or {"center": (x, y, z), "size": s} — casts shadows only: it is invisible
        to camera rays (in Blender: an object with ``visible_camera = False``), so the plane
        stays in view. CLI form ``X,Y,Z,SIZE`` (``parse_occluder``).
    """
    if occluder is None:
        return np.zeros(len(P), bool)
    cx, cy, cz = (float(v) for v in occluder["center"])
    half = float(occluder["size"]) / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (cz - P[:, 2]) / to_light[:, 2]
    q = P + t[:, None] * to_light
    return ((t > 1e-9) & (t < dist) & np.isfinite(t)
            & (np.abs(q[:, 0] - cx) <= half) & (np.abs(q[:, 1] - cy) <= half))


def _smoothstep(e0, e1, x):
    if e1 <= e0:
        return (x >= e0).astype(np.float64)
    t = np.clip((x - e0) / (e1 - e0), 0, 1)
    return t * t * (3 - 2 * t)


def _light_samples(light, P, area_strata):
    """(to-light unit dirs, distances, RGB irradiance) per sample: yields one tuple per sample."""
    kind = light["kind"]
    n = len(P)
    if kind == "sun":
        th, ph = math.radians(light["theta"]), math.radians(light["phi"])
        w = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
        yield np.broadcast_to(w, (n, 3)), np.full(n, np.inf), np.full(n, float(light["strength"]))
        return
    pos = np.asarray(light["pos"], dtype=np.float64)
    power = float(light["power"])
    if kind in ("point", "spot"):
        dv = pos[None] - P
        dist = np.linalg.norm(dv, axis=1)
        w = dv / np.maximum(dist, 1e-12)[:, None]
        E = power / (4 * math.pi * np.maximum(dist, 1e-12) ** 2)
        if kind == "spot":
            axis = -pos / max(np.linalg.norm(pos), 1e-12)
            cos_a = (-w * axis).sum(1)
            half = math.radians(light["size"]) / 2
            sc = math.cos(half)
            E = E * _smoothstep(0.0, (1 - sc) * float(light["blend"]), cos_a - sc)
        yield w, dist, E
        return
    if kind == "area":
        side = float(light["size"])
        ne = -pos / max(np.linalg.norm(pos), 1e-12)              # faces the origin
        ref = np.array([0.0, 0.0, 1.0]) if abs(ne[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
        ex = np.cross(ref, ne)
        ex /= np.linalg.norm(ex)
        ey = np.cross(ne, ex)
        A = side * side
        Le = power / (math.pi * A)
        k = int(area_strata)
        for i in range(k):
            for j in range(k):
                q = pos + ((i + 0.5) / k - 0.5) * side * ex + ((j + 0.5) / k - 0.5) * side * ey
                dv = q[None] - P
                dist = np.linalg.norm(dv, axis=1)
                w = dv / np.maximum(dist, 1e-12)[:, None]
                cos_e = np.maximum((-w * ne).sum(1), 0.0)
                yield w, dist, Le * cos_e * (A / (k * k)) / np.maximum(dist, 1e-12) ** 2
        return
    raise BTFError(f"unknown light kind {kind!r}")


# ---------------------------------------------------------------------------
# the renderer
# ---------------------------------------------------------------------------

def render(obj, scene="plane", camera="top-ortho", lights=("sun:0,0",), size=None, ambient=0.0,
           occluder=None, env_mode="exact", env_lights=64, area_strata=REFERENCE_AREA_STRATA,
           closure_views="stochastic"):
    """Render direct lighting of ``obj`` (BTF, Compressed or LoadedFactors).

    Parameters
    ----------
    scene : "plane" | "sphere"
    camera : "top-ortho" | "orbit:θ,φ,D" | a parsed camera dict
    lights : light specs (strings as on the CLI, or parsed dicts)
    size : (W, H) pixels; default the BTF's texel size
    ambient : uniform ambient radiance (see the module docstring)
    occluder : None or {"center": (x, y, z), "size": s} (casts shadows only)
    env_mode : "exact" (binned over the measured light directions, every env pixel) or
        "median-cut" (``env_lights`` directional lights, as the shader does)
    closure_views : for a closure model, how its 3 nearest views combine ("stochastic":
        the expectation of the node group's per-sample choice, or "blend"; ``ClosureFit.eval_points``)

    Returns
    -------
    float32 (H, W, 3) linear radiance.
    """
    from .specs import parse_camera, parse_light
    ev = PointEvaluator(obj, closure_views)
    cam = parse_camera(camera) if isinstance(camera, str) else dict(camera)
    specs = [parse_light(s) if isinstance(s, str) else dict(s) for s in lights]
    W, H = (ev.width, ev.height) if size is None else (int(size[0]), int(size[1]))
    if W < 1 or H < 1:
        raise BTFError(f"image size must be positive, got {W}×{H}")
    o, d = camera_rays(cam, (W, H))
    hit, P, uv, F = intersect(scene, o, d, ev.width, ev.height)
    img = np.zeros((H * W, 3), np.float32)
    idx = np.flatnonzero(hit)
    Ph, uvh, Fh = P[idx], uv[idx], F[idx]
    vloc = np.einsum("nij,nj->ni", Fh, -d[idx])
    C = ev.n_channels

    def add(vals, scale):
        v3 = vals if C == 3 else np.repeat(vals[:, :1], 3, axis=1)
        img[idx] += (v3 * scale[:, None]).astype(np.float32)

    envs = []
    for spec in specs:
        if spec["kind"] == "env":
            envs.append(envmap.read_env(spec["path"], spec.get("strength", 1.0)))
            continue
        for wdir, dist, E in _light_samples(spec, Ph, area_strata):
            lloc = np.einsum("nij,nj->ni", Fh, wdir)
            up = lloc[:, 2] > 0
            vis = up & ~occluded(Ph, np.asarray(wdir), dist, occluder) \
                & ~scene_occluded(scene, Ph, np.asarray(wdir), dist)
            if not np.any(vis):
                continue
            sel = np.flatnonzero(vis)
            vals = np.zeros((len(idx), C), np.float32)
            vals[sel] = ev.eval(vloc[sel], lloc[sel], uvh[sel])
            scale = E * SUN_RADIANCE_FACTOR * vis
            if not ev.cosine_included:
                scale = scale * np.maximum(lloc[:, 2], 0)
            add(vals, scale)
    for env in envs:
        _add_env(ev, env, env_mode, env_lights, Ph, Fh, vloc, uvh, occluder, add, scene)
    if ambient:
        vals = ev.eval(vloc, np.broadcast_to([0.0, 0.0, 1.0], vloc.shape), uvh)
        add(vals, np.full(len(idx), float(ambient)))
    if envs:
        miss = np.flatnonzero(~hit)
        for env in envs:
            img[miss] += envmap.lookup(env, d[miss])
    return img.reshape(H, W, 3)


def _add_env(ev, env, mode, k, Ph, Fh, vloc, uvh, occluder, add, scene="plane"):
    n, C = len(Ph), ev.n_channels
    if mode == "median-cut":
        dirs, power = envmap.median_cut(env, k)
        for wd, pw in zip(dirs, power):
            wdir = np.broadcast_to(wd, (n, 3))
            lloc = np.einsum("nij,nj->ni", Fh, wdir)
            vis = (lloc[:, 2] > 0) & ~occluded(Ph, wdir, np.full(n, np.inf), occluder) \
                & ~scene_occluded(scene, Ph, wdir, np.full(n, np.inf))
            if not np.any(vis):
                continue
            vals = ev.eval(vloc, lloc, uvh)
            cosf = 1.0 if ev.cosine_included else np.maximum(lloc[:, 2], 0)[:, None]
            v3 = vals if C == 3 else np.repeat(vals[:, :1], 3, axis=1)
            contrib = v3 * pw[None, :] * cosf * vis[:, None] * SUN_RADIANCE_FACTOR
            add(contrib.astype(np.float32), np.ones(n))
        return
    if mode != "exact":
        raise BTFError(f"unknown env mode {mode!r} (exact, median-cut)")
    lights = ev.lights
    nl = len(lights)
    h, w = env.shape[:2]
    wdirs = envmap.pixel_directions(h, w).reshape(-1, 3)
    # frames are shared by many points on the plane; group identical frames
    keyf = np.round(Fh.reshape(n, 9), 9)
    uf, inv = np.unique(keyf, axis=0, return_inverse=True)
    inv = inv.ravel()
    out = np.zeros((n, 3), np.float64)
    table = None
    if len(uf) * len(wdirs) > ENV_EXACT_BUDGET:
        from .factor_images import lookup_tables
        table = lookup_tables(lights, ENV_TABLE_SIZE, cosine=bool(ev.cosine_included))
    for g in range(len(uf)):
        pts = np.flatnonzero(inv == g)
        R = uf[g].reshape(3, 3)
        vis = None
        if occluder is not None or scene == "sphere+floor":
            far = np.full(len(wdirs), np.inf)
            vis = np.stack([~occluded(np.broadcast_to(Ph[p], (len(wdirs), 3)), wdirs, far, occluder)
                            & ~scene_occluded(scene, np.broadcast_to(Ph[p], (len(wdirs), 3)), wdirs, far)
                            for p in pts]).reshape(-1, h, w)
        E = envmap.binned_env(env, lights, R, mode="interp", cosine=not ev.cosine_included,
                              visibility=vis, table=table, light_cosine=bool(ev.cosine_included))           # (nl, 3) or (P, nl, 3)
        if E.ndim == 2:
            E = np.broadcast_to(E, (len(pts), nl, 3))
        # BTF at every measured light direction for these points
        lv = np.repeat(lights.vectors[None], len(pts), axis=0).reshape(-1, 3)
        vals = ev.eval(np.repeat(vloc[pts], nl, axis=0), lv, np.repeat(uvh[pts], nl, axis=0))
        vals = vals.reshape(len(pts), nl, C)
        if C != 3:
            vals = np.repeat(vals[..., :1], 3, axis=-1)
        out[pts] += (vals * E).sum(1) * SUN_RADIANCE_FACTOR
    add(out.astype(np.float32), np.ones(n))


def parse_occluder(spec):
    """``X,Y,Z,SIZE`` (metres) -> the occluder dict (a SIZE × SIZE square parallel to z = 0 centred there)."""
    if spec is None or isinstance(spec, dict):
        return spec
    try:
        vals = [float(t) for t in str(spec).split(",")]
    except ValueError:
        raise BTFError(f"occluder {spec!r}: expected X,Y,Z,SIZE numbers") from None
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals) or vals[3] <= 0:
        raise BTFError(f"occluder {spec!r}: expected X,Y,Z,SIZE with SIZE > 0")
    return {"center": tuple(vals[:3]), "size": vals[3]}


def render_cli(obj, args):
    """``btf render --reference``: the CLI's parsed args -> image."""
    from .specs import parse_camera
    scene = args.scene
    if scene not in SCENES:
        raise BTFError(f"--reference renders --scene {', '.join(SCENES)}, not {scene!r}")
    cam = parse_camera(args.camera or "top-ortho")
    lights = args.light or ["sun:0,0"]
    size = tuple(args.size) if args.size else None
    return render(obj, scene, cam, lights, size=size, ambient=float(getattr(args, "ambient", 0.0) or 0.0),
                  occluder=parse_occluder(getattr(args, "occluder", None)), env_mode="exact", env_lights=int(getattr(args, "env_lights", 64)),
                  area_strata=max(REFERENCE_AREA_STRATA, int(getattr(args, "area_samples", 1))),
                  closure_views=getattr(args, "closure_views", "stochastic"))
