"""The Blender half of ``btf bake``: tile the object, one orthographic camera per view, one sun per light.

Runs inside Blender or in the child Python that ``btf_addon/capture/bake.py`` starts with bpy from PyPI.
The geometry, calibration and bookkeeping are ``btf_addon.capture.bake``'s (its docstring has the
conventions); this module only builds the Cycles scene and renders. Per view it renders once:
every sun is in its own view-layer light group, so the multi-part EXR Blender writes holds one
``<view layer>.Combined_<group>`` part per light (with its global illumination), read back,
rectified and stored. ``use_persistent_data`` keeps Cycles' synced scene (BVH, shaders) between
the views: only the camera changes.

``main(argv)`` prints one ``BTF_BAKE_RESULT {json}`` line and returns the exit code (2 for a
BTFError with ``error: <file>: <problem>`` on stderr, 130 when cancelled: the partial bake stays
and resumes on the next run).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time

import numpy as np

from ..btf_addon.capture import bake as B
from ..btf_addon.errors import BTFError

TILE_COLLECTION = "btf_bake_tile"
CANCEL = []            # signals received: the bake stops after the view in flight


def _warn(msg, warnings):
    warnings.append(msg)
    print(f"warning: {msg}", file=sys.stderr, flush=True)


def tile_geometry(obj, depsgraph):
    """World-space evaluated vertices (V, 3), face count and XY-projected face area of ``obj``."""
    ev = obj.evaluated_get(depsgraph)
    try:
        me = ev.to_mesh()
    except RuntimeError:
        me = None
    if me is None:
        return np.zeros((0, 3)), 0, 0.0
    try:
        nv = len(me.vertices)
        co = np.empty(nv * 3, dtype=np.float64)
        me.vertices.foreach_get("co", co)
        m = np.array(ev.matrix_world, dtype=np.float64)
        co = co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]
        me.calc_loop_triangles()
        nt = len(me.loop_triangles)
        tri = np.empty(nt * 3, dtype=np.int64)
        me.loop_triangles.foreach_get("vertices", tri)
        t = co[tri.reshape(-1, 3)] if nt else np.zeros((0, 3, 3))
        a, b = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
        area = float(0.5 * np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum())
        return co, len(me.polygons), area
    finally:
        ev.to_mesh_clear()


def _matrix(frame, location):
    from mathutils import Matrix
    x, y, z = frame
    m = Matrix.Identity(4)
    for r in range(3):
        m[r][0], m[r][1], m[r][2], m[r][3] = x[r], y[r], z[r], location[r]
    return m


def build_scene(scene, obj, bounds, rings, lights, warnings):
    """Hide everything but the tile, instance it (2R+1)² times, black world, one sun per light group.

    Returns (camera object, view layer, group names)."""
    import bpy
    from .compat import new_world
    x0, x1, y0, y1, z0, z1 = bounds
    px, py = x1 - x0, y1 - y0
    other_lights = [o.name for o in scene.objects if o.type == "LIGHT" and not o.hide_render]
    if other_lights:
        _warn(f"the scene's lights are ignored ({', '.join(sorted(other_lights)[:5])}"
              f"{' …' if len(other_lights) > 5 else ''}): the bake lights the tile with its own suns", warnings)
    hidden = [o.name for o in scene.objects if o.type not in ("LIGHT", "CAMERA") and o != obj and not o.hide_render]
    if hidden:
        _warn(f"{len(hidden)} other object(s) are left out of the bake ({', '.join(sorted(hidden)[:5])}"
              f"{' …' if len(hidden) > 5 else ''})", warnings)
    if scene.world is not None:
        _warn(f"the scene's world {scene.world.name!r} is ignored (the bake's surroundings are black)", warnings)
    for o in scene.objects:
        if o != obj:
            o.hide_render = True
    obj.hide_render = False
    # the tile in a collection of its own, instanced on the period grid (one evaluated mesh, one BVH)
    col = bpy.data.collections.new(TILE_COLLECTION)
    col.instance_offset = (0.0, 0.0, 0.0)
    for c in list(obj.users_collection):
        c.objects.unlink(obj)
    col.objects.link(obj)
    for i in range(-rings, rings + 1):
        for j in range(-rings, rings + 1):
            e = bpy.data.objects.new(f"btf_tile_{i}_{j}", None)
            e.instance_type = "COLLECTION"
            e.instance_collection = col
            e.location = (i * px, j * py, 0.0)
            scene.collection.objects.link(e)
    world = new_world("btf_bake_black")
    world.color = (0.0, 0.0, 0.0)
    for n in world.node_tree.nodes if world.node_tree else ():
        if n.bl_idname == "ShaderNodeBackground":
            n.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
            n.inputs["Strength"].default_value = 0.0
    scene.world = world
    vl = bpy.context.view_layer
    for other in scene.view_layers:
        other.use = other == vl
    for g in list(vl.lightgroups):
        vl.lightgroups.remove(g)
    groups = []
    for k, (th, ph) in enumerate(zip(lights.theta, lights.phi)):
        name = f"{B.GROUP_PREFIX}{k:04d}"
        ld = bpy.data.lights.new(name, "SUN")
        ld.energy = B.SUN_STRENGTH
        ld.angle = 0.0
        ob = bpy.data.objects.new(name, ld)
        scene.collection.objects.link(ob)
        ob.matrix_world = _matrix(B.view_frame(th, ph), (0.0, 0.0, 0.0))   # its −z: the light's travel
        g = vl.lightgroups.add(name=name)
        ob.lightgroup = g.name
        groups.append(g.name)
    cam_data = bpy.data.cameras.new("btf_bake_camera")
    cam_data.type = "ORTHO"
    cam_data.sensor_fit = "AUTO"
    cam = bpy.data.objects.new("btf_bake_camera", cam_data)
    scene.collection.objects.link(cam)
    scene.camera = cam
    return cam, vl, groups


def setup_cycles(scene, samples, bounces, seed, path):
    r = scene.render
    if r.engine != "CYCLES":
        print(f"[bake] the scene's engine {r.engine} is replaced by Cycles", file=sys.stderr)
    r.engine = "CYCLES"
    r.resolution_percentage = 100
    r.pixel_aspect_x = r.pixel_aspect_y = 1.0
    r.film_transparent = False
    r.use_motion_blur = False
    r.use_compositing = False
    r.use_sequencer = False
    r.use_persistent_data = True       # one Cycles sync: later views only move the camera
    r.use_border = False
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    im = r.image_settings
    if hasattr(im, "media_type"):      # Blender 5: multilayer is a media type
        im.media_type = "MULTI_LAYER_IMAGE"
    im.file_format = "OPEN_EXR_MULTILAYER"
    im.color_depth = "32"
    im.exr_codec = "ZIP"
    r.filepath = path
    c = scene.cycles
    c.device = "CPU"
    c.samples = int(samples)
    c.use_adaptive_sampling = False
    c.use_denoising = False
    c.use_light_tree = False           # uniform light choice: every light's pass gets its share of samples
    c.light_sampling_threshold = 0.0
    c.pixel_filter_type = "BOX"        # a pixel is the mean over its area
    c.filter_width = 1.0
    c.max_bounces = c.diffuse_bounces = c.glossy_bounces = int(bounces)
    c.transmission_bounces = c.volume_bounces = int(bounces)
    c.transparent_max_bounces = max(8, int(bounces))
    c.sample_clamp_direct = 0.0
    c.sample_clamp_indirect = 0.0
    c.blur_glossy = 0.0
    c.caustics_reflective = c.caustics_refractive = True
    c.seed = int(seed)
    c.use_animated_seed = False
    c.time_limit = 0.0


def run(argv, cancelled=lambda: False):
    """Bake per ``argv`` (the ``bake`` options); ``cancelled()`` is asked after every view (a Blender
    operator's cancel button), as are the signals ``main`` catches. Returns the result dict."""
    import bpy
    t_start = time.perf_counter()
    p = argparse.ArgumentParser(prog="btf bake")
    B.add_bake_args(p)
    args = p.parse_args(argv)
    views, lights = B.check_args(args)
    scene_path = os.path.abspath(args.scene)
    digest = B.file_digest(scene_path)
    try:
        bpy.ops.wm.open_mainfile(filepath=scene_path, load_ui=False)
    except RuntimeError as e:
        raise BTFError(f"cannot open the .blend ({e})", scene_path) from None
    scene = bpy.context.scene
    obj = scene.objects.get(args.object)
    if obj is None:
        near = sorted(o.name for o in scene.objects if o.type == "MESH")[:8]
        raise BTFError(f"no object {args.object!r} in scene {scene.name!r} (mesh objects: "
                       f"{', '.join(near) or 'none'})", scene_path)
    if obj.type not in ("MESH", "CURVE", "SURFACE", "META", "FONT", "CURVES"):
        raise BTFError(f"object {args.object!r} is a {obj.type}, not a surface", scene_path)
    warnings = []
    dg = bpy.context.evaluated_depsgraph_get()
    verts, n_faces, area = tile_geometry(obj, dg)
    bounds = B.tile_bounds(verts, n_faces, area, args.object)
    x0, x1, y0, y1, z0, z1 = bounds
    px, py = x1 - x0, y1 - y0
    if abs(px - py) > 0.01 * max(px, py):
        _warn(f"the tile is {px:g} × {py:g}: its {args.texels}² texels are not square", warnings)
    mismatch, where = B.seam_mismatch(verts, bounds)
    if not mismatch <= 1e-3 * min(px, py):
        _warn(f"object {args.object!r} may not be periodic: its opposite edges differ in height by up to "
              f"{mismatch:g} ({where}); the copies around it will show a seam", warnings)
    depth = z1 - z0
    if args.rings is not None:
        rings = args.rings
    else:
        rings, capped = B.rings_needed(depth, min(px, py), float(views.theta.max()), float(lights.theta.max()))
        if capped:
            _warn(f"the tile is deep for its period ({depth:g} for {min(px, py):g}): {B.MAX_RINGS} rings of "
                  "copies do not cover the most grazing rays", warnings)
    nv, nl, n = len(views), len(lights), int(args.texels)
    unit = float(scene.unit_settings.scale_length or 1.0)
    settings = {"samples": args.samples, "bounces": args.bounces, "supersample": args.supersample,
                "rings": rings, "seed": args.seed}
    key = B.bake_key(digest, args.object, views, lights, n, settings)
    meta = {"source": "cycles bake", "scene": scene_path, "object": args.object, "sampling": str(args.sampling),
            "period": [px, py],
            "texel_size": [px / n, py / n], "texel_mm": px / n * unit * 1000.0, "reference_z": z1,
            "depth": depth, "samples_per_image": args.samples, "bounces": args.bounces, "rings": rings,
            "supersample": args.supersample, "seed": args.seed, "seam_mismatch": mismatch,
            "bake_version": B.BAKE_VERSION}
    state = B.BakeState(args.out, key, (nv, nl, n, n, 3), views, lights, meta, resume=not args.no_resume)
    resumed = len(state.done)
    exr_path = os.path.join(state.partial, "view.exr")
    if args.progress_json:
        from ..btf_addon.tasks.jobs import emit_event
        emit_event("stage", stage="bake", text=f"{args.object}: {nv - resumed} of {nv} views × {nl} lights to render"
                                               + (f" ({resumed} resumed)" if resumed else ""))
    cam, vl, groups = build_scene(scene, obj, bounds, rings, lights, warnings)
    setup_cycles(scene, args.samples * nl, args.bounces, args.seed, exr_path)
    points = B.texel_points(bounds, n, sub=2)
    span = (2 * rings + 1) * (px + py) + depth + 1e-3 * max(px, py)
    from ..btf_addon.tasks.progress import Progress
    from ..btf_addon.tasks.jobs import JSONProgressStream
    todo = [iv for iv in range(nv) if iv not in state.done]
    # --progress-json (a worker in Blender): each finished view is a progress event on stdout
    stream = JSONProgressStream("bake", sys.stdout) if args.progress_json else None
    bar = Progress(nv, f"[bake] {args.object} {n}² × {nv}×{nl}", stream=stream, start=resumed, unit=" views",
                   interval=0.0)
    render_s = 0.0
    for iv in todo:
        info = B.view_camera(float(views.theta[iv]), float(views.phi[iv]), bounds, n, args.supersample)
        cam.matrix_world = _matrix((info["x"], info["y"], info["z"]), info["centre"] + info["z"] * span)
        cam.data.ortho_scale = info["ortho_scale"]
        cam.data.clip_start = 1e-4 * span
        cam.data.clip_end = 3.0 * span
        scene.render.resolution_x, scene.render.resolution_y = info["width"], info["height"]
        scene.cycles.seed = int(args.seed) * 100003 + iv
        if os.path.exists(exr_path):
            os.remove(exr_path)
        t0 = time.perf_counter()
        try:
            bpy.ops.render.render(write_still=True, scene=scene.name)
        except RuntimeError as e:
            msg = " ".join(str(e).split())
            raise BTFError(f"the Cycles render of view {iv} failed ({msg}); the {len(state.done)} finished views "
                           f"are kept in {state.partial}: run the same command again to resume", args.out) from None
        render_s += time.perf_counter() - t0
        if not os.path.isfile(exr_path):
            raise BTFError("Blender wrote no image", exr_path)
        parts = B.read_exr_parts(exr_path)
        imgs = np.empty((nl, n, n, 3), dtype=np.float32)
        for k, g in enumerate(groups):
            part = parts.get(f"{vl.name}.Combined_{g}")
            if part is None:
                raise BTFError(f"the render has no light-group pass Combined_{g} (passes: "
                               f"{', '.join(sorted(parts))[:300]})", exr_path)
            imgs[k] = B.to_reflectance(B.rectify(part[..., :3], info, points))
        state.write_view(iv, imgs)
        bar.advance()
        if CANCEL or cancelled():
            raise KeyboardInterrupt
    if os.path.exists(exr_path):
        os.remove(exr_path)
    out = state.finish()
    bar.done()
    return {"out": os.path.abspath(args.out), "texels": n, "n_views": nv, "n_lights": nl,
            "views_rendered": len(todo), "views_resumed": resumed, "bake_s": time.perf_counter() - t_start,
            "render_s": render_s, "rings": rings, "period": [px, py], "texel_mm": meta["texel_mm"],
            "samples_per_view": args.samples * nl, "warnings": warnings, "bytes": int(out.nbytes)}


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)

    # Ctrl-C / SIGTERM only set a flag: raised inside a render, a KeyboardInterrupt would end up in the
    # Cycles engine's Python callback, which Blender reports and swallows. The loop checks the flag
    # after each view: the view in flight is finished and stored, then the bake stops.
    def cancel(signum, frame):
        CANCEL.append(signum)
    try:
        old = {s: signal.signal(s, cancel) for s in (signal.SIGINT, signal.SIGTERM)}
    except ValueError:
        old = {}                        # not the main thread
    try:
        res = run(argv)
    except BTFError as e:
        print(f"error: {e}", file=sys.stderr, flush=True)
        return 2
    except KeyboardInterrupt:
        print("[bake] cancelled: the finished views are kept; run the same command again to resume",
              file=sys.stderr, flush=True)
        return 130
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
        CANCEL.clear()
    print(B.RESULT_MARKER + json.dumps(res), flush=True)
    return 0
