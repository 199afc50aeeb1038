"""``btf bake``: a virtual gonioreflectometer in Cycles — bake a BTF from any Blender material.

The pure half (no bpy): the plan, the orthographic camera of each view, the rectification of a
camera image to the reference plane, the calibration to reflectance units, the tile checks and the
resume bookkeeping. The Blender half is ``shaders/bake_job.py``; like ``btf render`` it runs in a
child Python with bpy from PyPI outside Blender and in-process inside Blender.

Geometry (world units, the tile's own frame is the world's: x = texture u, y = texture v, z up):

* The **tile** is one period of a periodic surface: its evaluated XY bounding box
  ``[x0, x1] × [y0, y1]`` is the period ``(Px, Py)``; the **reference plane** is its top,
  ``z = z1``. It is rendered as if tiled without end: ``(2R + 1)²`` instances of it, R rings
  chosen so that every view ray entering the central tile's top and every shadow ray leaving it
  stays inside the array (:func:`rings_needed`).
* **View** v (unit vector towards the camera, θ/φ as :mod:`.sampling`): an orthographic camera
  looking along −v at the tile's top centre; its image x axis ``x_c = y_c × v``, its up axis
  ``y_c`` is world +z made perpendicular to v (world +y at θ = 0). A reference-plane point p maps
  to image column ``(p − c)·x_c / s + W/2`` and row ``H/2 − (p − c)·y_c / s`` (row 0 = top, pixel
  centres at +0.5) — the projection of the tile's top plane.
* **Pixel size** ``s = min(Px, Py)/N · sqrt(cos θ_v) / supersample``: a texel's footprint in the
  image, ``(P/N)² cos θ``, then holds about ``supersample²`` pixels at every θ, so a view costs
  about ``N² · supersample²`` pixels (times the parallelogram's bounding-box overhead ≤ 2).
* **Rectification**: texel (row r, col i) is the reference-plane square centred at
  ``(x0 + (i + ½) Px/N, y1 − (r + ½) Py/N, z1)``; its value is the mean of the (box-filtered)
  image at ``k × k`` points spread over that square (:func:`rectify`): the mean radiance that
  leaves the reference-plane cell towards the camera, as a rectified measured BTF holds it.
* **Lights**: one sun per light direction l, strength E (W/m²), angle 0, each in its own Cycles
  light group, so one render gives every light its own pass (``Combined_<group>``). Cycles' sun of
  strength E lights a white Lambertian plane facing it with radiance E/π, so the reflectance unit of
  :mod:`.gonio` is ``value = π · L / E`` — a flat white Lambertian reads cos θ_l (the cosine is
  included, as in measured data). Cycles' light tree is off: every light is then chosen with the
  same probability per path vertex, so each light's pass gets ``samples_per_image`` samples of
  the ``samples_per_image · n_lights`` a view renders with.

Output: a native BTF (float32 linear, ``cosine_included``, row 0 = top = +y) written into
``OUT.partial`` view by view; ``progress.json`` there lists the finished views (written after the
view's data is flushed, atomically), so an interrupted bake resumes where it stopped when run again
with the same inputs; the container appears under ``OUT`` only when every view is in it.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import shutil

import numpy as np

from ..errors import BTFError, check_alloc

BAKE_VERSION = 1                # bump when the geometry or calibration changes: old partial bakes restart
PARTIAL_SUFFIX = ".partial"
PARTIAL_STATE = "progress.json"
RESULT_MARKER = "BTF_BAKE_RESULT "
SUN_STRENGTH = 1.0              # W/m²; value = π L / SUN_STRENGTH
MAX_RINGS = 6                   # 13 × 13 instances at most
MAX_TEXELS = 1024
MAX_SAMPLES = 1 << 16
GROUP_PREFIX = "btf_L"
MAX_VIEW_THETA_DEG = 85.0


# ---------------------------------------------------------------------------
# plans
# ---------------------------------------------------------------------------

def parse_plan(spec):
    """``ubo2003 | utia | bonn81 | ubo2014 | grid:NV,NL | FILE.json`` -> (views, lights) Samplings.

    ``bonn81`` is the Bonn gonioreflectometer's plan: UBO2003's 81 views × 81 lights. A JSON plan
    file is ``{"views": [[θ°, φ°], …], "lights": [[θ°, φ°], …]}`` (or each a Sampling's
    ``{"theta_phi_deg": …}``); every view is baked under every light.
    """
    from ..data.sampling import Sampling
    s = str(spec)
    low = s.lower()
    if low in ("ubo2003", "utia", "bonn81"):
        v = Sampling.ubo2003()
        return v, v
    if low == "ubo2014":
        v = Sampling.ubo2014()
        return v, v
    if low.startswith("grid:"):
        from .rig import hemisphere_spread
        try:
            nv, nl = (int(t) for t in s[5:].split(","))
        except ValueError:
            raise BTFError(f"grid:NV,NL needs two integers, got {s[5:]!r}") from None
        return hemisphere_spread(nv), hemisphere_spread(nl)
    if not low.endswith(".json"):
        raise BTFError(f"unknown sampling {spec!r} (ubo2003, bonn81, ubo2014, grid:NV,NL or a plan FILE.json)")
    from ..fileio import schema
    if not os.path.lexists(s):
        raise BTFError("plan file not found", s)
    d = schema.load_json(s, "plan")
    if not isinstance(d, dict) or "views" not in d or "lights" not in d:
        raise BTFError('a plan file is a JSON object {"views": [[θ°, φ°], …], "lights": [[θ°, φ°], …]}', s)
    out = []
    for key in ("views", "lights"):
        x = d[key]
        if isinstance(x, dict):
            x = x.get("theta_phi_deg")
        try:
            a = np.asarray(x, dtype=np.float64).reshape(-1, 2)
        except (TypeError, ValueError):
            raise BTFError(f'"{key}" must be a list of [θ°, φ°] pairs', s) from None
        if len(a) == 0:
            raise BTFError(f'"{key}" is empty', s)
        out.append(Sampling.from_degrees(a[:, 0], a[:, 1], name=f"plan-{key}", source=s))
    return out[0], out[1]


# ---------------------------------------------------------------------------
# tile geometry
# ---------------------------------------------------------------------------

def tile_bounds(verts, n_faces, area_xy, name="object"):
    """The tile's bounds ``(x0, x1, y0, y1, z0, z1)`` from its evaluated world-space vertices ``(V, 3)``.

    ``n_faces``: its face count; ``area_xy``: the area of its faces projected on the XY plane. One
    clear BTFError for an object that cannot be a tile (no faces, zero extent, zero area).
    """
    verts = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    if n_faces == 0 or len(verts) == 0:
        raise BTFError(f"object {name!r} is not a tile: it has no faces (a periodic tile is a surface whose "
                       "XY bounding box is one period)")
    if not np.all(np.isfinite(verts)):
        raise BTFError(f"object {name!r} has non-finite vertex coordinates")
    lo, hi = verts.min(0), verts.max(0)
    ext = hi - lo
    scale = max(float(np.abs(verts).max()), 1e-30)
    if ext[0] <= 1e-9 * scale or ext[1] <= 1e-9 * scale:
        raise BTFError(f"object {name!r} is not a tile: its XY bounding box has zero width or depth "
                       f"({ext[0]:g} × {ext[1]:g})")
    if not area_xy > 1e-9 * ext[0] * ext[1]:
        raise BTFError(f"object {name!r} is not a tile: its faces cover zero area seen from above "
                       f"(area {area_xy:g} in a {ext[0]:g} × {ext[1]:g} box)")
    return (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]), float(lo[2]), float(hi[2]))


def seam_mismatch(verts, bounds, bins=64):
    """How far the tile is from periodic: the largest height difference between opposite edges.

    The upper height envelope of the vertices on the x0 edge is compared with that on the x1 edge,
    bin by bin along y (likewise y0 with y1 along x). Returns ``(mismatch, detail)``: the largest
    difference in world units (0 for a periodic tile; NaN when an edge has no vertices at all)
    and a short description of where it is.
    """
    v = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    x0, x1, y0, y1, z0, z1 = bounds
    out, where = 0.0, "none"
    for axis, (a0, a1), (b0, b1), name in ((0, (x0, x1), (y0, y1), "x"), (1, (y0, y1), (x0, x1), "y")):
        tol = 1e-5 * max(a1 - a0, b1 - b0)
        other = 1 - axis
        env = []
        for edge in (a0, a1):
            on = np.abs(v[:, axis] - edge) <= tol
            idx = np.clip(((v[on, other] - b0) / (b1 - b0) * bins).astype(np.int64), 0, bins - 1)
            e = np.full(bins, -np.inf)
            np.maximum.at(e, idx, v[on, 2])
            env.append(e)
        both = np.isfinite(env[0]) & np.isfinite(env[1])
        if not both.any():
            if np.isfinite(env[0]).any() != np.isfinite(env[1]).any():
                return float("nan"), f"only one of the {name} edges has vertices"
            continue
        d = np.abs(env[0][both] - env[1][both])
        if d.max() > out:
            out = float(d.max())
            where = f"{name} edges"
    return out, where


def rings_needed(depth, period, max_theta_view, max_theta_light):
    """Rings R of copies around the tile ((2R + 1)² instances) so that the rays that matter stay inside.

    A view ray entering the tile's top at θ_v travels ``depth · tan θ_v`` sideways before it is
    below the lowest point; a shadow ray towards a light at θ_l clears the tallest point after
    ``depth · tan θ_l``. One more ring for interreflection. Angles in radians; capped at
    ``MAX_RINGS`` (returns ``(R, capped)``).
    """
    t = math.tan(min(max(max_theta_view, max_theta_light), math.radians(88.0)))
    reach = max(depth, 0.0) * t
    r = int(math.ceil(reach / max(period, 1e-30) - 1e-9)) + 1
    return min(max(r, 1), MAX_RINGS), r > MAX_RINGS


# ---------------------------------------------------------------------------
# cameras and rectification
# ---------------------------------------------------------------------------

def view_frame(theta, phi):
    """The orthographic camera's axes for view (θ, φ) (radians): ``(x_c, y_c, z_c)``, each (3,).

    ``z_c = v`` (the camera looks along −z_c), ``y_c`` (image up) is world +z made perpendicular to
    v, or world +y at θ = 0; ``x_c = y_c × z_c`` (image right).
    """
    from ..data.sampling import sph_to_vec
    z = sph_to_vec(theta, phi)
    if theta < 1e-6:
        y = np.array([0.0, 1.0, 0.0])
        z = np.array([0.0, 0.0, 1.0])
    else:
        up = np.array([0.0, 0.0, 1.0])
        y = up - (up @ z) * z
        y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return x, y, z


def view_camera(theta, phi, bounds, texels, supersample=1.0, margin_px=1):
    """The orthographic camera of one view: a dict of numpy arrays and numbers.

    Keys: ``x, y, z`` (axes, (3,)), ``centre`` (3,) (the tile's top centre; the camera sits on the
    line ``centre + t z``), ``pixel`` (world units per pixel), ``width, height`` (pixels),
    ``ortho_scale`` (Blender's: the larger image side in world units), ``matrix`` (4, 4)
    camera-to-world rotation (translation 0; the caller places it).
    """
    x0, x1, y0, y1, z0, z1 = bounds
    px, py = x1 - x0, y1 - y0
    xc, yc, zc = view_frame(theta, phi)
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, z1])
    s = min(px, py) / texels * math.sqrt(max(math.cos(theta), 1e-3)) / max(supersample, 1e-3)
    corners = np.array([[x0, y0, z1], [x1, y0, z1], [x0, y1, z1], [x1, y1, z1]]) - centre
    a = np.abs(corners @ xc).max() / s
    b = np.abs(corners @ yc).max() / s
    w = 2 * int(math.ceil(a + margin_px))
    h = 2 * int(math.ceil(b + margin_px))
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2] = xc, yc, zc
    return {"x": xc, "y": yc, "z": zc, "centre": centre, "pixel": s, "width": w, "height": h,
            "ortho_scale": max(w, h) * s, "matrix": m}


def texel_points(bounds, texels, sub=2):
    """Reference-plane points of every texel: ``(texels, texels, sub*sub, 3)``, row 0 = top (+y)."""
    x0, x1, y0, y1, z0, z1 = bounds
    n = int(texels)
    f = (np.arange(sub) + 0.5) / sub
    gx = x0 + (np.arange(n)[:, None] + f[None, :]).ravel() * (x1 - x0) / n       # (n*sub,)
    gy = y1 - (np.arange(n)[:, None] + f[None, :]).ravel() * (y1 - y0) / n
    X = np.broadcast_to(gx[None, :], (n * sub, n * sub))
    Y = np.broadcast_to(gy[:, None], (n * sub, n * sub))
    P = np.stack([X, Y, np.full_like(X, z1)], axis=-1)                              # (n*sub, n*sub, 3)
    P = P.reshape(n, sub, n, sub, 3).transpose(0, 2, 1, 3, 4).reshape(n, n, sub * sub, 3)
    return P


def project(points, cam):
    """Image (row, col) in continuous pixel units (row 0 = top edge) of world points ``(..., 3)``."""
    d = np.asarray(points, dtype=np.float64) - cam["centre"]
    col = d @ cam["x"] / cam["pixel"] + cam["width"] / 2
    row = cam["height"] / 2 - d @ cam["y"] / cam["pixel"]
    return row, col


def _bilinear_image(img, row, col):
    """Bilinear lookup of ``img (H, W, C)`` at continuous (row, col) (pixel centres at +0.5), clamped."""
    h, w = img.shape[:2]
    r = np.clip(row - 0.5, 0, h - 1)
    c = np.clip(col - 0.5, 0, w - 1)
    r0 = np.minimum(np.floor(r).astype(np.int64), h - 2) if h > 1 else np.zeros(r.shape, np.int64)
    c0 = np.minimum(np.floor(c).astype(np.int64), w - 2) if w > 1 else np.zeros(c.shape, np.int64)
    fr = (r - r0)[..., None]
    fc = (c - c0)[..., None]
    r1 = np.minimum(r0 + 1, h - 1)
    c1 = np.minimum(c0 + 1, w - 1)
    return ((1 - fr) * (1 - fc) * img[r0, c0] + (1 - fr) * fc * img[r0, c1]
            + fr * (1 - fc) * img[r1, c0] + fr * fc * img[r1, c1])


def rectify(img, cam, points):
    """Rectified texels of one camera image.

    img : float (H, W, C) linear radiance, row 0 = top (as the EXR stores it)
    cam : :func:`view_camera`'s dict
    points : ``texel_points`` (N, N, K, 3)

    Returns float32 (N, N, C): the mean of the image over each texel's K points.
    """
    row, col = project(points, cam)
    return _bilinear_image(np.asarray(img, dtype=np.float64), row, col).mean(axis=2).astype(np.float32)


def to_reflectance(radiance, strength=SUN_STRENGTH):
    """Cycles radiance under a sun of ``strength`` W/m² -> the reflectance units of :mod:`.gonio` (π L / E)."""
    return np.asarray(radiance) * (math.pi / strength)


# ---------------------------------------------------------------------------
# multi-part EXR (Blender 5 writes one part per pass)
# ---------------------------------------------------------------------------

def read_exr_parts(path, name=None):
    """{part name: float32 (H, W, C) R,G,B[,A] or the part's channels sorted} of a multi-part OpenEXR.

    Blender 5's OpenEXR MultiLayer output puts every pass in its own part named
    ``<view layer>.<pass>`` (channels ``<view layer>.<pass>.R`` …).
    """
    import OpenEXR
    from ..fileio.imageio import check_exr_header
    from ..fileio.safeio import read_head
    path = os.fspath(path)
    name = name or path
    head, size = read_head(path, 1 << 20, "OpenEXR file")
    if not head:
        raise BTFError("empty image file (0 bytes)", name)
    check_exr_header(head, size, name)
    try:
        with OpenEXR.File(path, separate_channels=True) as f:
            out = {}
            for p in f.parts:
                chans = {k.rsplit(".", 1)[-1]: np.asarray(v.pixels, dtype=np.float32) for k, v in p.channels.items()}
                order = [c for c in "RGB" if c in chans] if all(c in chans for c in "RGB") else sorted(chans)
                out[p.name()] = np.stack([chans[c] for c in order], axis=-1)
    except BTFError:
        raise
    except Exception as e:
        raise BTFError(f"unreadable or corrupt OpenEXR file ({e})", name) from None
    return out


# ---------------------------------------------------------------------------
# resume bookkeeping
# ---------------------------------------------------------------------------

def file_digest(path):
    """sha1 of a file's bytes (the scene's identity for resume)."""
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def bake_key(scene_digest, obj, views, lights, texels, settings):
    """Identity of a bake: a partial bake is resumed only when every input is the same."""
    return hashlib.sha1(json.dumps([BAKE_VERSION, scene_digest, obj, views.to_json(), lights.to_json(),
                                    int(texels), settings], sort_keys=True).encode()).hexdigest()


class BakeState:
    """The partial container ``OUT.partial`` and its list of finished views.

    ``open(...)`` resumes a partial bake with the same key (``resume=True``) or starts a new one;
    ``mark(iv)`` records a view after its data is flushed (atomic rewrite of ``progress.json``);
    ``finish()`` moves the container to ``OUT``.
    """

    def __init__(self, out, key, shape, views, lights, meta, resume=True):
        from ..data.btf import empty_native, read_native
        self.out = os.fspath(out)
        self.partial = self.out + PARTIAL_SUFFIX
        self.state_path = os.path.join(self.partial, PARTIAL_STATE)
        self.key = key
        self.done = set()
        self.resumed = False
        btf = None
        if os.path.isdir(self.partial):
            try:
                with open(self.state_path) as f:
                    st = json.load(f)
                if resume and st.get("key") == key:
                    btf = read_native(self.partial, mode="r+")
                    if tuple(btf.data.shape) != tuple(shape):
                        btf = None
                    else:
                        self.done = {int(v) for v in st["done"] if 0 <= int(v) < shape[0]}
                        self.resumed = True
            except (OSError, ValueError, KeyError, TypeError, BTFError):
                btf = None
            if btf is None:
                shutil.rmtree(self.partial, ignore_errors=True)
                self.done = set()
        if btf is None:
            tmp = empty_native(self.out, shape, np.float32, views, lights, cosine_included=True, meta=meta)
            tmp_path = tmp.meta["_tmp_path"]
            del tmp
            os.replace(tmp_path, self.partial)
            btf = read_native(self.partial, mode="r+")
            self._save()
        btf.meta["_final_path"], btf.meta["_tmp_path"] = self.out, self.partial
        self.btf = btf

    def _save(self):
        tmp = self.state_path + ".tmp"
        with open(tmp, "w") as f:
            json.dump({"key": self.key, "done": sorted(self.done)}, f)
        os.replace(tmp, self.state_path)

    def write_view(self, iv, images):
        """Store view ``iv``'s images (n_lights, N, N, 3) float and mark it done (data first, then the marker)."""
        self.btf.data[iv] = images
        self.btf.data.flush()
        self.done.add(int(iv))
        self._save()

    def finish(self):
        from ..data.btf import finalize_native
        os.remove(self.state_path)
        btf, self.btf = self.btf, None
        return finalize_native(btf)


# ---------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------

def add_bake_args(p):
    p.add_argument("scene", help="the .blend holding the tile object")
    p.add_argument("--object", required=True, help="the tile: a mesh object whose XY bounding box is one period")
    p.add_argument("--sampling", default="ubo2003",
                   help="ubo2003 | bonn81 (= UBO2003 81 × 81) | ubo2014 | grid:NV,NL | plan FILE.json")
    p.add_argument("--texels", type=int, default=32, help="N: the BTF is N × N texels")
    p.add_argument("--samples", type=int, default=16,
                   help="Cycles samples per image (view, light); a view renders samples × lights")
    p.add_argument("--bounces", type=int, default=4, help="Cycles max bounces (global illumination)")
    p.add_argument("--supersample", type=float, default=1.0,
                   help="camera pixels per texel footprint side (1: about one pixel per texel at any θ)")
    p.add_argument("--rings", type=int, default=None,
                   help="rings of copies around the tile (default: from its depth and the steepest direction)")
    p.add_argument("--seed", type=int, default=0, help="Cycles seed (view k renders with seed · 100003 + k)")
    p.add_argument("--out", required=True, help="output native BTF folder")
    p.add_argument("--no-resume", action="store_true", help="start over even if OUT.partial holds a bake")
    p.add_argument("--progress-json", action="store_true",
                   help="progress and the result as JSON lines on stdout (a worker process in Blender)")
    p.add_argument("--json", action="store_true")


def check_args(args):
    """Bad input fails here, before Blender starts."""
    if not os.path.isfile(args.scene):
        raise BTFError("scene file not found", args.scene)
    if not args.scene.lower().endswith(".blend"):
        raise BTFError("the scene must be a .blend file", args.scene)
    if not 1 <= args.texels <= MAX_TEXELS:
        raise BTFError(f"--texels must be 1..{MAX_TEXELS}, got {args.texels}")
    if not 1 <= args.samples <= MAX_SAMPLES:
        raise BTFError(f"--samples must be 1..{MAX_SAMPLES}, got {args.samples}")
    if not 0 <= args.bounces <= 128:
        raise BTFError(f"--bounces must be 0..128, got {args.bounces}")
    if not 0.25 <= args.supersample <= 8:
        raise BTFError(f"--supersample must be 0.25..8, got {args.supersample}")
    if args.rings is not None and not 1 <= args.rings <= MAX_RINGS:
        raise BTFError(f"--rings must be 1..{MAX_RINGS}, got {args.rings}")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise BTFError("output exists and is not a folder", args.out)
    views, lights = parse_plan(args.sampling)
    if views.theta.max() > math.radians(MAX_VIEW_THETA_DEG):
        raise BTFError(f"a view at θ {math.degrees(views.theta.max()):.1f}° sees the reference plane almost edge-on "
                       f"(at most {MAX_VIEW_THETA_DEG:g}°)", args.sampling)
    # one view's render in memory: every light's pass, float32 RGB(A), at the widest view's resolution
    s = math.sqrt(max(math.cos(float(views.theta.max())), 1e-3)) / args.supersample
    px = (args.texels / s + 2) ** 2 * 2            # the parallelogram's bounding box ≤ 2 × its area
    check_alloc(int(px * (len(lights) + 1) * 4 * 4 * 2), args.out,
                f"one view's render ({len(lights)} light passes at about {int(px):,} pixels)")
    return views, lights


def to_argv(args):
    out = [args.scene, "--object", args.object, "--sampling", args.sampling, "--texels", str(args.texels),
           "--samples", str(args.samples), "--bounces", str(args.bounces), "--supersample", repr(args.supersample),
           "--seed", str(args.seed), "--out", args.out]
    if args.rings is not None:
        out += ["--rings", str(args.rings)]
    if args.no_resume:
        out.append("--no-resume")
    if getattr(args, "progress_json", False):
        out.append("--progress-json")
    return out


def worker_argv(bake_args, blender=None):
    """The command line of a bake in a worker process (the Blender operator's): ``bake_args`` are the
    ``bake`` options (:func:`to_argv`'s list, ``--progress-json`` added here).

    ``blender``: the running Blender's executable (``bpy.app.binary_path``): the worker is then a
    background Blender (``-b --factory-startup``) that imports this core from its folder and runs the
    ``bake`` command in-process, since Blender's bundled Python cannot import bpy as a module. Empty or
    None (bpy from PyPI, where ``binary_path`` is ''): ``python -m btf_addon bake …``, which renders in a
    child Python with bpy. Returns the argv list.
    """
    import sys
    from ..tasks import jobs
    args = [str(a) for a in bake_args]
    if "--progress-json" not in args:
        args.append("--progress-json")
    if not blender:
        return jobs.btf_argv("bake", *args)
    # Blender ignores PYTHONPATH unless told: the paths go into the expression (the core's parent first,
    # then this process's sys.path: the extension's wheels)
    paths = [jobs.core_parent()] + [p for p in sys.path if p and os.path.isdir(p)]
    code = ("import sys; sys.path[:0] = " + repr(list(dict.fromkeys(paths))) + "; "
            "from btf_addon.cli import main; "
            "sys.exit(main(['bake'] + sys.argv[sys.argv.index('--') + 1:]))")
    return [str(blender), "-b", "--factory-startup", "--python-exit-code", "2", "--python-expr", code, "--", *args]


def worker_env():
    """The worker's environment (:func:`btf_addon.tasks.jobs.worker_env`) without the folders that hold
    Blender's own ``bpy`` *package* (``…/bpy/5.0/scripts/modules``, on ``sys.path`` once bpy from PyPI is
    imported): on the worker's PYTHONPATH it would shadow the ``bpy`` extension module the render child
    imports (``No module named '_bpy'``); that module puts its script folders on the path itself."""
    from ..tasks import jobs
    env = jobs.worker_env()
    keep = [p for p in env.get("PYTHONPATH", "").split(os.pathsep)
            if p and not os.path.isfile(os.path.join(p, "bpy", "__init__.py"))]
    env["PYTHONPATH"] = os.pathsep.join(keep)
    return env


def run_job(module, argv, marker):
    """Run ``shaders.<module>.run(argv)`` in-process inside Blender, else in a child Python with bpy.

    The child's stderr (progress lines, warnings) is passed through as it comes; its result is the
    ``marker`` line on stdout. Ctrl-C reaches the child too (same process group): it stops after
    the view in flight, leaving the partial bake to resume.
    """
    import subprocess
    import sys
    import threading
    if "bpy" in sys.modules:
        import importlib
        root = (__package__ or "").rpartition(".btf_addon")[0] or None     # inside Blender: bl_ext.<repo>.btf_material
        if root is None:
            from ..extension import load_extension
            root = load_extension().__name__
        return importlib.import_module(root + ".shaders." + module).run(argv)
    from ..extension import child_command, child_env, ROOT
    proc = subprocess.Popen(child_command("shaders." + module, argv), cwd=ROOT, env=child_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    tail = []

    def relay():
        for line in proc.stderr:
            tail.append(line.rstrip("\n"))
            del tail[:-200]
            if line.startswith(("[bake]", "warning:")):
                print(line, end="", file=sys.stderr, flush=True)

    t = threading.Thread(target=relay, daemon=True)
    t.start()
    result = None
    from ..tasks.jobs import parse_line
    try:
        for line in proc.stdout:
            if line.startswith(marker):
                result = json.loads(line[len(marker):])
            elif parse_line(line) is not None:     # --progress-json events: on to whoever watches this process
                sys.stdout.write(line)
                sys.stdout.flush()
        rc = proc.wait()
    except KeyboardInterrupt:
        proc.wait()
        raise
    t.join(timeout=5)
    if rc == 2:
        msg = [ln for ln in tail if ln.startswith("error: ")]
        raise BTFError(msg[-1][len("error: "):] if msg else "\n".join(tail)[-2000:])
    if rc == 130:
        raise KeyboardInterrupt
    if rc != 0 or result is None:
        raise BTFError(f"the Blender job failed (exit {rc}):\n" + "\n".join(tail)[-3000:])
    return result


def cmd_bake(args):
    from ..cli import emit
    check_args(args)
    res = run_job("bake_job", to_argv(args), RESULT_MARKER)
    if getattr(args, "progress_json", False):
        from ..tasks.jobs import emit_event
        emit_event("result", **res)
        return 0
    emit(args, res, f"wrote {res['out']}: {res['texels']}² × {res['n_views']}×{res['n_lights']} "
                    f"({res['views_rendered']} views rendered, {res['views_resumed']} resumed) in "
                    f"{res['bake_s']:.1f} s")
    return 0


# ---------------------------------------------------------------------------
# predictive check (seed §6.2): the BTF at pairs it was not baked at, against Cycles itself
# ---------------------------------------------------------------------------

def angle_to_nearest(dirs, sampling):
    """Degrees from each of ``dirs (K, 3)`` to the nearest direction of ``sampling``: (K,)."""
    d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    c = np.clip(d @ sampling.vectors.T, -1.0, 1.0).max(axis=1)
    return np.degrees(np.arccos(c))


def unmeasured_directions(sampling, k, rotate=0.0, max_theta_deg=75.0):
    """``k`` directions between the measured ones, spread from near to far from them.

    Candidates: 256 directions of an equal-area spiral over θ ≤ ``max_theta_deg`` (rotated by
    ``rotate`` radians in φ); sorted by the angle to the nearest measured direction, ``k`` of them
    evenly through that order from the 25 % nearest-but-not-measured on (a validation needs the
    range of distances, not only the farthest). Returns a Sampling.
    """
    from .rig import hemisphere_spread
    from ..data.sampling import Sampling
    c = hemisphere_spread(256, max_theta_deg)
    c = Sampling(c.theta, c.phi + rotate)
    dist = angle_to_nearest(c.vectors, sampling)
    order = np.argsort(dist, kind="stable")
    order = order[dist[order] > 0.5]                   # not a measured direction
    pick = order[np.round(np.linspace(0.25, 1.0, k) * (len(order) - 1)).astype(np.int64)]
    return Sampling(c.theta[pick], c.phi[pick], name="unmeasured")


def validation_plan(views, lights, n_unmeasured=4, n_measured=2):
    """The truth plan: (views, lights) Samplings and, per view and per light, whether it was measured.

    ``n_unmeasured`` directions between the measured ones and ``n_measured`` measured ones
    (spread over θ) on each side; every view is rendered under every light.
    """
    from ..data.sampling import Sampling

    def pick(s, rot):
        u = unmeasured_directions(s, n_unmeasured, rot)
        order = np.argsort(s.theta, kind="stable")
        m = order[np.round(np.linspace(0.3, 0.8, n_measured) * (len(s) - 1)).astype(np.int64)] if n_measured else []
        th = np.concatenate([u.theta, s.theta[m]])
        ph = np.concatenate([u.phi, s.phi[m]])
        return Sampling(th, ph, name="validate"), np.r_[np.zeros(len(u), bool), np.ones(len(m), bool)]

    v, mv = pick(views, 0.0)
    l, ml = pick(lights, 1.0)
    return v, l, mv, ml


def pair_errors(pred, truth, white):
    """Errors of one predicted image against the truth, both float (N, N, 3) reflectance.

    Returns ``mean_rel`` (|mean P − mean T| / mean T, the spatial mean), ``texel_rel_rmse``
    (RMS(P − T) / RMS(T)) and ``delta_e2000_mean`` (CIEDE2000 per texel of the values / ``white``
    clipped to [0, 1], as :mod:`.metrics` tone-maps them).
    """
    from ..data.metrics import delta_e2000, srgb_to_lab
    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(truth, dtype=np.float64)
    mt = t.mean()
    rms_t = math.sqrt(float((t * t).mean()))
    de = delta_e2000(srgb_to_lab(np.clip(p / white, 0, 1)), srgb_to_lab(np.clip(t / white, 0, 1)))
    return {"mean_rel": float(abs(p.mean() - mt) / max(mt, 1e-12)),
            "texel_rel_rmse": float(math.sqrt(float(((p - t) ** 2).mean())) / max(rms_t, 1e-12)),
            "delta_e2000_mean": float(de.mean())}


def validate_sources(sources, truth, measured_views, measured_lights):
    """Rows of errors: every (view, light) pair of ``truth`` (a BTF) for every (name, BTF source).

    The measured directions are those of the first source. Each row: source, iv, il, view/light
    (θ°, φ°), ``measured`` (both directions measured), ``angle_deg`` (the larger of the two angles
    to the nearest measured direction), and :func:`pair_errors`.
    """
    base = sources[0][1]
    T = np.asarray(truth.data, dtype=np.float64) if hasattr(truth, "data") else None
    white = float(np.percentile(T, 99.5)) if T is not None else 1.0
    av = angle_to_nearest(truth.views.vectors, base.views)
    al = angle_to_nearest(truth.lights.vectors, base.lights)
    rows = []
    nv, nl = truth.n_views, truth.n_lights
    vi, li = np.meshgrid(np.arange(nv), np.arange(nl), indexing="ij")
    vi, li = vi.ravel(), li.ravel()
    for name, src in sources:
        if (src.height, src.width) != (truth.height, truth.width):
            raise BTFError(f"{name}: {src.width}×{src.height} texels, the truth has {truth.width}×{truth.height}")
        P = src.decode(truth.views.vectors[vi], truth.lights.vectors[li])       # (K, T, C)
        for k, (iv, il) in enumerate(zip(vi, li)):
            img = P[k].reshape(truth.height, truth.width, -1)[..., :3]
            e = pair_errors(img, T[iv, il, ..., :3], white)
            rows.append({"source": name, "iv": int(iv), "il": int(il),
                         "view": [round(float(x), 3) for x in truth.views.degrees[iv]],
                         "light": [round(float(x), 3) for x in truth.lights.degrees[il]],
                         "measured": bool(measured_views[iv] and measured_lights[il]),
                         "angle_deg": float(max(av[iv], al[il])), **e})
    return rows


def summarize(rows):
    """Per source and class (measured / unmeasured): median and max of each error."""
    out = {}
    for r in rows:
        key = (r["source"], "measured" if r["measured"] else "unmeasured")
        out.setdefault(key, []).append(r)
    summ = []
    for (src, cls), rs in out.items():
        d = {"source": src, "pairs": cls, "n": len(rs)}
        for m in ("mean_rel", "texel_rel_rmse", "delta_e2000_mean"):
            a = np.array([r[m] for r in rs])
            d[m + "_median"] = float(np.median(a))
            d[m + "_max"] = float(a.max())
        summ.append(d)
    return summ


def summary_lines(summ):
    """The text table of :func:`summarize`'s rows (one line per source and class)."""
    lines = [f"{'source':<16} {'pairs':<10} {'n':>3}  {'mean err med/max':>17}  {'texel rRMSE med/max':>20}  "
             f"{'ΔE2000 med/max':>15}"]
    for d in summ:
        lines.append(f"{d['source']:<16} {d['pairs']:<10} {d['n']:>3}  {100 * d['mean_rel_median']:7.2f}/"
                     f"{100 * d['mean_rel_max']:6.2f} %  {100 * d['texel_rel_rmse_median']:8.2f}/"
                     f"{100 * d['texel_rel_rmse_max']:7.2f} %  {d['delta_e2000_mean_median']:6.2f}/"
                     f"{d['delta_e2000_mean_max']:6.2f}")
    return lines


def plot_validation(rows, path):
    """Errors against the angle to the nearest measured direction: three panels, one series per source."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from ..fileio.imageio import atomic_path
    names = list(dict.fromkeys(r["source"] for r in rows))
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    for ax, (m, label, scale) in zip(axes, (("mean_rel", "spatial mean error [%]", 100),
                                            ("texel_rel_rmse", "per-texel relative RMSE [%]", 100),
                                            ("delta_e2000_mean", "ΔE2000 mean (tone-mapped)", 1))):
        for k, name in enumerate(names):
            rs = [r for r in rows if r["source"] == name]
            x = np.array([r["angle_deg"] for r in rs])
            y = np.array([r[m] * scale for r in rs])
            ax.plot(x, y, "o^sDv*"[k % 6], ms=4, alpha=0.8, label=name)
        ax.set_xlabel("angle to the nearest measured direction [°]")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("btf validate: the BTF against Cycles renders of the tiled geometry")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
    return path


def add_validate_args(p):
    p.add_argument("btf", help="a baked BTF (btf bake's output; its scene and object are in its manifest)")
    p.add_argument("--compressed", action="append", default=[], metavar="DIR",
                   help="a compressed form of it to check too (repeatable)")
    p.add_argument("--scene", default=None, help="the .blend (default: the one the BTF was baked from)")
    p.add_argument("--object", default=None, help="the tile object (default: the baked one)")
    p.add_argument("--unmeasured", type=int, default=4, help="unmeasured directions per side (views, lights)")
    p.add_argument("--measured", type=int, default=2, help="measured directions per side, for comparison")
    p.add_argument("--samples", type=int, default=None,
                   help="Cycles samples per truth image (default: twice the bake's)")
    p.add_argument("--out", required=True, help="output folder: truth BTF, validate.json, validate.png")
    p.add_argument("--json", action="store_true")


def baked_scene(btf, scene=None, obj=None):
    """``(scene .blend, object name)`` a BTF was baked from (its manifest), the arguments overriding it;
    None when either is unknown."""
    meta = getattr(btf, "meta", {}) or {}
    scene = scene or meta.get("scene")
    obj = obj or meta.get("object")
    return (scene, obj) if scene and obj else None


def render_truth(base, scene, obj, out_dir, n_unmeasured=4, n_measured=2, samples=None):
    """Cycles renders of the tiled geometry at the validation plan of ``base`` (a baked BTF or any BTF of
    the same tile): ``n_unmeasured`` directions between its measured ones and ``n_measured`` measured ones
    per side (:func:`validation_plan`), every view under every light, baked like ``base`` (texels, bounces,
    supersample, rings from its manifest; ``samples`` per image, default twice the bake's) with another
    seed into ``out_dir/truth``.

    Returns ``(truth BTF, measured_views (V,) bool, measured_lights (L,) bool, bake result dict)``.
    """
    import types
    from ..data.btf import read_native
    meta = getattr(base, "meta", {}) or {}
    if not 1 <= n_unmeasured <= 64 or not 0 <= n_measured <= 16:
        raise BTFError("--unmeasured must be 1..64 and --measured 0..16")
    v, l, mv, ml = validation_plan(base.views, base.lights, n_unmeasured, n_measured)
    os.makedirs(out_dir, exist_ok=True)
    plan_path = os.path.join(out_dir, "plan.json")
    with open(plan_path + ".tmp", "w") as f:
        json.dump({"views": v.degrees.tolist(), "lights": l.degrees.tolist()}, f)
    os.replace(plan_path + ".tmp", plan_path)
    samples = samples or 2 * int(meta.get("samples_per_image", 16))
    bake_args = types.SimpleNamespace(
        scene=scene, object=obj, sampling=plan_path, texels=base.width, samples=samples,
        bounces=int(meta.get("bounces", 4)), supersample=float(meta.get("supersample", 1.0)),
        rings=meta.get("rings"), seed=int(meta.get("seed", 0)) + 7919, out=os.path.join(out_dir, "truth"),
        no_resume=False)
    check_args(bake_args)
    res = run_job("bake_job", to_argv(bake_args), RESULT_MARKER)
    res["samples_per_image"] = samples
    return read_native(bake_args.out), mv, ml, res


def cmd_validate(args):
    from ..cli import emit
    from ..formats import open_btf
    base = open_btf(args.btf)
    known = baked_scene(base, args.scene, args.object)
    if known is None:
        raise BTFError("not a baked BTF (no scene/object in its manifest): give --scene and --object", args.btf)
    scene, obj = known
    if not 1 <= args.unmeasured <= 64 or not 0 <= args.measured <= 16:
        raise BTFError("--unmeasured must be 1..64 and --measured 0..16")
    sources = [("btf", base)] + [(os.path.basename(os.path.normpath(c)), open_btf(c)) for c in args.compressed]
    truth, mv, ml, res = render_truth(base, scene, obj, args.out, args.unmeasured, args.measured, args.samples)
    samples = res["samples_per_image"]
    rows = validate_sources(sources, truth, mv, ml)
    summ = summarize(rows)
    png = plot_validation(rows, os.path.join(args.out, "validate.png"))
    report = {"btf": os.path.abspath(args.btf), "truth": os.path.abspath(res["out"]), "truth_samples": samples,
              "truth_bake_s": res["bake_s"], "summary": summ, "rows": rows, "plot": os.path.abspath(png)}
    out_json = os.path.join(args.out, "validate.json")
    with open(out_json + ".tmp", "w") as f:
        json.dump(report, f, indent=1)
    os.replace(out_json + ".tmp", out_json)
    lines = summary_lines(summ) + [f"wrote {out_json} and {png}"]
    emit(args, report, "\n".join(lines))
    return 0


def register(sub):
    p = sub.add_parser("bake", help="bake a BTF from a Blender material: a periodic tile rendered by Cycles "
                                    "(a virtual gonioreflectometer)")
    add_bake_args(p)
    p.set_defaults(func=cmd_bake)
    p = sub.add_parser("validate", help="predictive check of a baked BTF: its interpolation (and compressed forms) "
                                        "at pairs it was not baked at, against Cycles renders of the tile")
    add_validate_args(p)
    p.set_defaults(func=cmd_validate)
