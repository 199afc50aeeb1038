"""The scene's world as the real-time group's world light (``btf_addon/render/worldlight.py``).

``read_world(scene)`` turns any world into an equirect map in Blender's world convention (``envmap``):

* a Background whose colour is unlinked: a uniform map of colour × strength;
* an Environment Texture (any size; an image file read directly — the EXR/HDR as stored, reduced
  strip by strip — or a packed/generated image's pixels), optionally through a Mapping node
  (rotation; Point/Vector: ``lookup = R·d``, Texture: ``Rᵀ·d``) from Generated/Object/no coordinates;
* anything else (Sky Texture, procedural nodes, a linked strength, mixes): **baked** — the world
  rendered by Cycles through an equirectangular panoramic camera (``BAKE_ROWS`` × 2·``BAKE_ROWS``,
  ``BAKE_SAMPLES`` spp), so whatever Cycles can show is what the BTF is lit by (a note says so).

Bad input never breaks the material: NaN/Inf/negative pixels are ignored or clamped
(``worldlight.sanitize_env``), a black world lights nothing, a world that cannot be read or baked
falls back to its Background colour (or black) — each with a note naming the world, kept on the
material (``btf_world_notes``) and printed once.

The split (suns + SH order) is chosen per material and world from the measured error
(``worldlight.choose_split`` with the material's ``reference.PointEvaluator``). Its values go into
the group node's inputs (``W{k}_dir``, ``W{k}_color``, ``SH0``, ``SH1_r/g/b``), so a saved .blend
renders the same without the add-on; the material records the world's key (``btf_world_key``):
``depsgraph_update_post`` and ``render_pre`` recompute when the world changed, so stale data is never
used silently.
"""
from __future__ import annotations

import hashlib
import math
import os
import tempfile

import bpy
import numpy as np

from ..btf_addon.errors import BTFError

KEY_PROP = "btf_world_key"
NOTES_PROP = "btf_world_notes"
WORLD_SPEC_PROP = "btf_world"      # on a real-time group: the suns / SH order / views it was built for
FACTOR_DIR_PROP = "btf_factor_dir"  # the material's factor folder (nodegroups.DIR_PROP; that module imports this one)
DATA_PROP = "btf_world_data"
FOLLOW_PROP = "btf_world_follow"
BAKE_ROWS = 64
BAKE_SAMPLES = 16
UNIFORM_SIZE = (32, 64)
_cache = {}
_busy = []
# None, or ``f(scene)`` → an object with ``key`` and ``read(scene)`` standing for the scene's world while a 3D view
# shows another (``lookdev.current``: Material Preview's HDRI); None from it means the scene world
VIEW_WORLD = None


def _view_world(scene):
    return VIEW_WORLD(scene) if VIEW_WORLD is not None else None

# how the transfer combines the 3 nearest views: "blend" (noise-free, 3 pairs a column) or "stochastic" (one view
# per sample with probability its weight: the same expectation, 1 pair a column; shared and clustered sets)
TRANSFER_VIEWS = "blend"


def _world_spec(world):
    """None, or {"suns": K ≥ 0, "order": None | 0 | 1 | 2 | 3, "views": "blend" | "stochastic"} from a ``world``
    argument: a dict with those keys ("views" optional: ``TRANSFER_VIEWS``), or a ``worldlight.WorldLight``."""
    if world is None:
        return None
    if hasattr(world, "n_suns"):
        order = world.sh_order if np.any(np.asarray(world.sh) != 0) else None
        world = {"suns": world.n_suns, "order": None if order is None else min(int(order), 3)}
    k = int(world.get("suns", 0))
    order = world.get("order")
    order = None if order is None or int(order) < 0 else int(order)
    if k < 0 or k > 16 or order not in (None, 0, 1, 2, 3):
        raise BTFError(f"world light: 0..16 suns and SH order 0..3 (or none), got {k} suns, order {order}")
    if k == 0 and order is None:
        return None
    views = str(world.get("views", TRANSFER_VIEWS))
    if views not in ("blend", "stochastic"):
        raise BTFError(f"world light: transfer views 'blend' or 'stochastic', not {views!r}")
    return {"suns": k, "order": order, "views": views}


# ---------------------------------------------------------------------------
# reading the world
# ---------------------------------------------------------------------------


def _output_background(world):
    nt = world.node_tree
    if nt is None:
        return None, None
    outs = [n for n in nt.nodes if n.bl_idname == "ShaderNodeOutputWorld" and n.inputs["Surface"].is_linked]
    out = next((n for n in outs if n.is_active_output), outs[0] if outs else None)
    if out is None:
        return out, None
    return out, out.inputs["Surface"].links[0].from_node


def _mapping_matrix(node):
    """The 3×3 matrix a Mapping node applies to a direction (rotation only; scale is ignored with a note)."""
    from ..btf_addon.render.worldlight import rotation_matrix_euler_xyz
    rot = node.inputs["Rotation"].default_value
    R = rotation_matrix_euler_xyz(*rot)
    return R.T if node.vector_type == "TEXTURE" else R


def _socket_state(sock):
    if sock.is_linked:
        return "L"
    v = getattr(sock, "default_value", None)
    try:
        return repr(tuple(round(float(x), 7) for x in v))
    except TypeError:
        return repr(v)


def world_key(scene):
    """A string that changes whenever what the world shows changes (nodes, values, links, images and their
    files' size and time); cheap enough for every depsgraph update."""
    vw = _view_world(scene)
    if vw is not None:
        return vw.key
    w = scene.world
    if w is None:
        return "none"
    parts = [w.name_full]
    if w.node_tree is None:
        parts.append(repr(tuple(w.color)))
    else:
        for n in sorted(w.node_tree.nodes, key=lambda n: n.name):
            parts.append(f"{n.name}:{n.bl_idname}:{getattr(n, 'mute', False)}")
            for k in ("vector_type", "sky_type", "sun_elevation", "sun_rotation", "sun_size", "sun_intensity",
                      "altitude", "air_density", "dust_density", "ozone_density", "sun_disc", "interpolation",
                      "projection", "is_active_output", "target"):
                if hasattr(n, k):
                    v = getattr(n, k)
                    parts.append(f"{k}={v!r}" if not hasattr(v, "__len__") or isinstance(v, str) else f"{k}={tuple(v)!r}")
            for s in n.inputs:
                parts.append(f"{s.identifier}={_socket_state(s)}")
            img = getattr(n, "image", None)
            if img is not None:
                p = bpy.path.abspath(img.filepath) if img.filepath else ""
                st = os.stat(p) if p and os.path.isfile(p) else None
                parts.append(f"img={img.name}|{p}|{st.st_size if st else ''}|{st.st_mtime_ns if st else ''}|"
                             f"{img.packed_file is not None}|{tuple(img.size)}|{img.is_dirty}")
        for lk in w.node_tree.links:
            parts.append(f"{lk.from_node.name}.{lk.from_socket.identifier}>{lk.to_node.name}.{lk.to_socket.identifier}")
    return hashlib.sha1("\n".join(parts).encode()).hexdigest()[:16]


def _image_pixels(img):
    """(H, W, 3) float32 top-down of a Blender image: its file read directly when it has one (any size,
    EXR/HDR values as stored), else its pixel buffer (packed or generated)."""
    from ..btf_addon.fileio.imageio import read_image
    p = bpy.path.abspath(img.filepath) if img.filepath else ""
    if p and os.path.isfile(p) and img.packed_file is None:
        arr = read_image(p)
        if arr.ndim == 2:
            arr = arr[..., None]
        if arr.shape[2] == 1:
            arr = np.repeat(arr, 3, axis=2)
        return arr[..., :3]
    w, h = img.size
    if w * h == 0:
        raise BTFError(f"image {img.name!r} has no pixels")
    buf = np.empty(w * h * img.channels, np.float32)
    img.pixels.foreach_get(buf)
    arr = buf.reshape(h, w, img.channels)[::-1, :, :3]
    if img.channels < 3:
        arr = np.repeat(buf.reshape(h, w, img.channels)[::-1, :, :1], 3, axis=2)
    return arr


def read_world(scene):
    """``(env (H, W, 3) float32 or None, rotation 3×3 or None, notes [str])`` of the scene's world (or of the
    world a 3D view shows instead: ``VIEW_WORLD``)."""
    vw = _view_world(scene)
    if vw is not None:
        return vw.read(scene)
    w = scene.world
    if w is None:
        return None, None, ["no world: the lamps alone light the BTF"]
    name = w.name
    if w.node_tree is None:
        return _uniform(tuple(w.color)), None, []
    out, bg = _output_background(w)
    if bg is None:
        return None, None, [f"world {name!r} has no World Output surface: it lights nothing"]
    if bg.bl_idname == "ShaderNodeBackground" and not bg.inputs["Strength"].is_linked:
        k = float(bg.inputs["Strength"].default_value)
        col = bg.inputs["Color"]
        if not col.is_linked:
            return _uniform(tuple(float(c) * k for c in col.default_value[:3])), None, []
        src = col.links[0].from_node
        if src.bl_idname == "ShaderNodeTexEnvironment" and src.image is not None and not src.mute \
                and src.projection == "EQUIRECTANGULAR":
            rot, ok = None, True
            vec = src.inputs["Vector"]
            if vec.is_linked:
                mp = vec.links[0].from_node
                feed = mp.inputs["Vector"].links[0].from_socket if mp.inputs["Vector"].is_linked else None
                ok = (mp.bl_idname == "ShaderNodeMapping" and not mp.inputs["Rotation"].is_linked
                      and (feed is None or (feed.node.bl_idname == "ShaderNodeTexCoord"
                                            and feed.name in ("Generated", "Object"))))
                if ok:
                    rot = _mapping_matrix(mp)
            if ok:
                try:
                    env = _image_pixels(src.image) * np.float32(k)
                    return env, rot, []
                except (BTFError, OSError, RuntimeError, ValueError) as e:
                    notes = [f"world {name!r}: image {src.image.name!r} cannot be read ({e}); baked instead"]
                    env = _bake_or_mean(scene, w, notes)
                    return env, None, notes
    notes = [f"world {name!r} is not a plain colour or an Environment Texture: its nodes are baked by Cycles "
             f"into a {BAKE_ROWS}×{2 * BAKE_ROWS} map ({BAKE_SAMPLES} spp)"]
    return _bake_or_mean(scene, w, notes), None, notes


def _uniform(rgb):
    return np.broadcast_to(np.asarray(rgb, np.float32)[:3], UNIFORM_SIZE + (3,)).copy()


def _bake_or_mean(scene, world, notes):
    try:
        return bake_world(world)
    except Exception as e:          # noqa: BLE001 — any failure of the bake falls back, with the reason
        from .scene import world_color
        rgb = world_color(scene) or (0.0, 0.0, 0.0)
        notes.append(f"world {world.name!r}: the bake failed ({e}); approximated by its Background colour {rgb}")
        return _uniform(rgb)


def bake_world(world, rows=BAKE_ROWS, samples=BAKE_SAMPLES):
    """Render ``world`` alone through an equirectangular panoramic camera in Cycles: ``(rows, 2·rows, 3)``
    float32 radiance in ``envmap``'s convention (the camera looks along +X with +Z up: the image centre is +X,
    the top row the zenith)."""
    from ..btf_addon.fileio.imageio import read_exr
    if _busy:
        raise BTFError("a world bake is already running")
    _busy.append(1)
    sc = bpy.data.scenes.new("BTF world bake")
    cam_data = bpy.data.cameras.new("BTF world bake")
    cam = bpy.data.objects.new("BTF world bake", cam_data)
    try:
        sc.collection.objects.link(cam)
        sc.camera = cam
        sc.world = world
        cam_data.type = "PANO"
        if hasattr(cam_data, "panorama_type"):
            cam_data.panorama_type = "EQUIRECTANGULAR"
        else:
            cam_data.cycles.panorama_type = "EQUIRECTANGULAR"
        cam.rotation_euler = (math.pi / 2, 0.0, -math.pi / 2)
        r = sc.render
        r.engine = "CYCLES"
        r.resolution_x, r.resolution_y, r.resolution_percentage = 2 * rows, rows, 100
        r.film_transparent = False
        sc.view_settings.view_transform = "Standard"
        sc.view_settings.look = "None"
        r.image_settings.file_format = "OPEN_EXR"
        r.image_settings.color_depth = "32"
        r.image_settings.color_mode = "RGB"
        c = sc.cycles
        c.device = "CPU"
        c.samples = int(samples)
        c.use_denoising = False
        c.use_adaptive_sampling = False
        c.pixel_filter_type = "BOX"
        fd, path = tempfile.mkstemp(suffix=".exr", prefix="btf_world_")
        os.close(fd)
        try:
            r.filepath = path
            bpy.ops.render.render(write_still=True, scene=sc.name)
            env = read_exr(path)[..., :3]
        finally:
            if os.path.exists(path):
                os.remove(path)
        return env.astype(np.float32)
    finally:
        bpy.data.scenes.remove(sc)
        bpy.data.objects.remove(cam)
        bpy.data.cameras.remove(cam_data)
        _busy.clear()


# ---------------------------------------------------------------------------
# the material's world data
# ---------------------------------------------------------------------------

def world_light_for(scene, factor_dir):
    """The ``WorldLight`` of the scene's world for the factor folder (cached per world key and folder), or
    None when the world lights nothing."""
    from ..btf_addon.render import worldlight
    from ..btf_addon.render.factor_images import load_factor_images
    from ..btf_addon.render.reference import PointEvaluator
    key = (world_key(scene), os.path.abspath(os.fspath(factor_dir)))
    if key in _cache:
        return _cache[key]
    env, rot, notes = read_world(scene)
    if env is None:
        wl = None
    else:
        lf = load_factor_images(factor_dir)
        linear = lf.manifest["model"]["color"]["model"] in ("rgb", "linear")
        name = scene.world.name if scene.world is not None else "world"
        if linear:
            wl, _ = worldlight.world_from_env(env, rot, PointEvaluator(lf), name=name)
        else:
            # no radiance transfer for a non-linear colour model: the remainder too goes into suns
            wl = _suns_only(env, rot, lf, name)
        wl.notes = notes + wl.notes
        if not np.any(wl.sun_rgb > 0) and not np.any(wl.sh != 0):
            wl = None if not notes else _empty(notes)
    _cache[key] = wl
    return wl


def _empty(notes):
    from ..btf_addon.render.worldlight import WorldLight
    return WorldLight(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((1, 3)), math.inf, list(notes))


def _suns_only(env, rot, lf, name):
    from ..btf_addon.render import envmap, worldlight
    env, notes = worldlight.sanitize_env(env, name)
    work = worldlight.reduce_equirect(env, worldlight.WORK_ROWS)
    if rot is not None:
        work = worldlight.rotate_env(work, rot)
    dirs, power = envmap.median_cut(work, 8)
    wl = worldlight.WorldLight(dirs, power, np.zeros((1, 3)), 0.0, notes, sun_ao=True)
    wl.notes.append(f"world {name!r}: colour model {lf.manifest['model']['color']['model']!r} has no radiance "
                    f"transfer; the whole world is 8 median-cut suns, occluded by ambient occlusion")
    return wl


def _world_nodes(mat):
    if mat.node_tree is None:
        return []
    return [n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeGroup" and n.node_tree is not None
            and (WORLD_SPEC_PROP in n.node_tree or mat.get(FOLLOW_PROP))]


def _spec_of(tree):
    d = tree.get(WORLD_SPEC_PROP)
    if d is None:
        return None
    return {"suns": int(d["suns"]), "order": None if int(d["order"]) < 0 else int(d["order"]),
            "views": str(d.get("views", "blend"))}


def set_inputs(node, wl):
    """Write the split's values into the group node's world inputs (zeros where the group has more)."""
    k_have = 0
    while node.inputs.get(f"W{k_have}_dir") is not None:
        k_have += 1
    for k in range(k_have):
        if k < wl.n_suns:
            node.inputs[f"W{k}_dir"].default_value = tuple(float(v) for v in wl.sun_dirs[k])
            node.inputs[f"W{k}_color"].default_value = tuple(float(v) for v in wl.sun_rgb[k]) + (1.0,)
        else:
            node.inputs[f"W{k}_color"].default_value = (0.0, 0.0, 0.0, 1.0)
        if node.inputs.get(f"W{k}_cone") is not None:
            # the sun's shadow cone in Cycles (nodegroups.realtime._Realtime.world_sun_bsdf); none: emission
            cone = k < wl.n_suns and wl.sun_cone is not None and not wl.sun_ao
            q = np.maximum(np.asarray(wl.sun_q[k], dtype=np.float64), 1e-30) if cone else None
            node.inputs[f"W{k}_cone"].default_value = float(wl.sun_cone[k]) if cone else 0.0
            node.inputs[f"W{k}_gain"].default_value = tuple(float(v) for v in wl.sun_rgb[k] / q) if cone else (0.0,) * 3
            node.inputs[f"W{k}_ring"].default_value = tuple(float(v) for v in wl.sun_ring[k] / q) if cone else (0.0,) * 3
    if node.inputs.get("Sun AO") is not None:
        node.inputs["Sun AO"].default_value = 1.0 if wl.sun_ao else 0.0
    if node.inputs.get("EEVEE Sun Shadow") is not None:
        from ..btf_addon.render.worldlight import EEVEE_SUN_SHARE_MIN
        node.inputs["EEVEE Sun Shadow"].default_value = \
            1.0 if not wl.sun_ao and wl.sun_share() >= EEVEE_SUN_SHARE_MIN else 0.0
    if node.inputs.get("Sky E0") is not None:
        # the remainder's order-2 SH for the traced sky's unoccluded irradiance (nodegroups.realtime.sky_split)
        from ..btf_addon.render.worldlight import band2_matrices
        irr = wl.irradiance_sh()
        node.inputs["Sky E0"].default_value = tuple(float(v) for v in irr[0]) + (1.0,)
        vec = irr[[3, 1, 2]]
        S = band2_matrices(irr)
        for c, ch in enumerate("rgb"):
            node.inputs[f"Sky E1_{ch}"].default_value = tuple(float(v) for v in vec[:, c])
            for r in range(3):
                node.inputs[f"Sky E2_{ch}{r}"].default_value = tuple(float(v) for v in S[c, r])
    sh = np.asarray(wl.sh, dtype=np.float64)
    if node.inputs.get("SH0") is not None:
        node.inputs["SH0"].default_value = tuple(float(v) for v in sh[0]) + (1.0,)
    if node.inputs.get("SH1_r") is not None:
        vec = sh[[3, 1, 2]] if len(sh) >= 4 else np.zeros((3, 3))      # (x, y, z) × colour
        for c, ch in enumerate("rgb"):
            node.inputs[f"SH1_{ch}"].default_value = tuple(float(v) for v in vec[:, c])
    if node.inputs.get("SH2_r0") is not None:
        from ..btf_addon.render.worldlight import band2_matrices
        S = band2_matrices(sh) if len(sh) >= 9 else np.zeros((3, 3, 3))
        for c, ch in enumerate("rgb"):
            for r in range(3):
                node.inputs[f"SH2_{ch}{r}"].default_value = tuple(float(v) for v in S[c, r])
    if node.inputs.get("SH3_r00") is not None:
        from ..btf_addon.render.worldlight import band3_tensors
        T3 = band3_tensors(sh) if len(sh) >= 16 else np.zeros((3, 3, 3, 3))
        for c, ch in enumerate("rgb"):
            for r in range(3):
                for s_ in range(3):
                    node.inputs[f"SH3_{ch}{r}{s_}"].default_value = tuple(float(v) for v in T3[c, r, s_])


def apply_to_material(mat, scene, wl=None, follow=True):
    """Put the scene's world (or ``wl``) into every real-time group node of ``mat``: the group is rebuilt when it
    lacks the suns / SH order the world needs, the inputs are set, the key and notes recorded. Returns the
    ``WorldLight`` (or None)."""
    key = world_key(scene)
    if wl is None and follow:
        wl = world_light_for(scene, mat[FACTOR_DIR_PROP])
    want = _world_spec(wl)
    for node in _world_nodes(mat):
        have = _spec_of(node.node_tree)
        if have and want:
            want = dict(want, views=have["views"])      # the material keeps its transfer-view mode
        if have != want:
            _rebuild(node, want)
        if want:
            set_inputs(node, wl)
    notes = list(wl.notes) if wl is not None else []
    mat[KEY_PROP] = key
    mat[FOLLOW_PROP] = bool(follow)
    mat[NOTES_PROP] = "\n".join(notes)
    if wl is not None:
        import json
        mat[DATA_PROP] = json.dumps(wl.to_dict())
    for n in notes:
        if "error" not in n:
            print(f"BTF: {n}")
    return wl


def _rebuild(node, spec):
    """Rebuild the real-time group of ``node`` with world ``spec`` (same folder, slots, kinds, fast path) and
    swap it in for every node that used the old one (``lights.rebuild_for_kinds`` does the same for kinds)."""
    from .lights import LIGHT_KINDS_PROP, _realtime_builder, slot_count
    build_realtime_group = _realtime_builder()      # shaders.nodegroups, which imports this module
    old = node.node_tree
    name = old.name
    kinds = list(old[LIGHT_KINDS_PROP]) if LIGHT_KINDS_PROP in old else None
    new = build_realtime_group(f"{name} (world)", old["btf_factor_dir"], slot_count(node), kinds,
                               fast_path=bool(old.get("btf_fast_path", True)),
                               corners=str(old.get("btf_corners", "blend")), world=spec)
    for k in old.keys():
        if k not in new and k != "btf_world":
            new[k] = old[k]
    values = {s.name: _value(s) for s in node.inputs}
    users = []
    for tree in [m.node_tree for m in bpy.data.materials if m.node_tree is not None] + list(bpy.data.node_groups):
        for n in tree.nodes:
            if n.bl_idname == "ShaderNodeGroup" and n.node_tree == old:
                users.append(n)
    for n in users:
        n.node_tree = new
    for s in node.inputs:           # light slots keep their drivers (same socket names); plain values carry over
        if s.name in values and values[s.name] is not None and not s.is_linked:
            try:
                s.default_value = values[s.name]
            except (TypeError, ValueError):
                pass
    if old.users == 0:
        from .lights import remove_unused_group
        remove_unused_group(old)
        new.name = name
    return new


def _value(sock):
    v = getattr(sock, "default_value", None)
    if v is None:
        return None
    try:
        return tuple(v)
    except TypeError:
        return v


def stale(mat, scene):
    """Whether ``mat`` follows the world and its world data is not the scene's world's."""
    return bool(mat.get(FOLLOW_PROP)) and mat.get(KEY_PROP) != world_key(scene)


def refresh(scene):
    """Recompute the world data of every following material whose world changed; returns their names."""
    done = []
    key = None
    for mat in bpy.data.materials:
        if not mat.get(FOLLOW_PROP):
            continue
        key = world_key(scene) if key is None else key      # once per update, and only if a material follows
        if mat.get(KEY_PROP) != key:
            try:
                apply_to_material(mat, scene)
            except BTFError as e:
                mat[NOTES_PROP] = f"world light not updated: {e}"
                mat[KEY_PROP] = world_key(scene)
                print(f"BTF: material {mat.name!r}: world light not updated: {e}")
            done.append(mat.name)
    return done


@bpy.app.handlers.persistent
def _on_update(scene, depsgraph=None):
    if _busy:
        return
    refresh(scene)


def register():
    for h in (bpy.app.handlers.depsgraph_update_post, bpy.app.handlers.render_pre):
        if _on_update not in h:
            h.append(_on_update)


def unregister():
    for h in (bpy.app.handlers.depsgraph_update_post, bpy.app.handlers.render_pre):
        if _on_update in h:
            h.remove(_on_update)


def write_world_exr(scene, path, rows=None):
    """The scene's world as the equirect EXR the numpy reference reads (``env:PATH``): cleaned
    (``worldlight.sanitize_env``), in world orientation (a Mapping rotation applied), reduced to ``rows`` rows
    when given. Returns ``(path, notes)``; a world that lights nothing writes a black 16 × 32 map."""
    from ..btf_addon.fileio.imageio import write_exr
    from ..btf_addon.render import worldlight
    env, rot, notes = read_world(scene)
    name = scene.world.name if scene.world is not None else "world"
    if env is None:
        env = np.zeros((16, 32, 3), np.float32)
    env, more = worldlight.sanitize_env(env, name)
    if rows is not None:
        env = worldlight.reduce_equirect(env, rows)
    if rot is not None and not np.allclose(rot, np.eye(3)):
        env = worldlight.rotate_env(env, rot)
    write_exr(path, env)
    return path, notes + more
