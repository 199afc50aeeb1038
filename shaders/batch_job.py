"""The Blender half of ``btf batch``: scene, materials, shots, PNGs; the job schema is in ``btf_addon/workflow/batch.py``.

Runs inside Blender (``blender -b [scene.blend] -c btf batch JOB.json``) or in
the child Python that ``btf_addon.workflow.batch.run_batch`` starts with bpy from PyPI.
Every material and every shot runs under its own ``try``: a failure is recorded
in the summary (``batch.json``, rewritten after each step) and the batch goes on.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
import traceback

import bpy

from ..btf_addon.workflow import batch as B
from ..btf_addon.errors import BTFError

PRODUCT_OBJECT = "BTF Cushion"
PRODUCT_FLOOR = "Batch Floor"
CUSHION_SIZE = (0.55, 0.55, 0.2)          # half extents (m): a 1.1 m square seat cushion, 0.4 m thick
CUSHION_SEGMENTS = (96, 48)
CUSHION_UV_TILE = 0.5                     # box-projected UVs: one BTF tile per 0.5 m


def _spow(x, e):
    return math.copysign(abs(x) ** e, x)


def _box_uv(co, n, tile):
    """Box projection of point ``co`` on a face of normal ``n``: the plane of the dominant axis, oriented
    so that no face sees the texture mirrored, ``tile`` metres per UV unit."""
    x, y, z = co
    a = max(range(3), key=lambda i: abs(n[i]))
    if a == 2:
        u, v = (x, y) if n[2] > 0 else (x, -y)
    elif a == 0:
        u, v = (y, z) if n[0] > 0 else (-y, z)
    else:
        u, v = (-x, z) if n[1] > 0 else (x, z)
    return u / tile, v / tile


def build_cushion(scene, half=CUSHION_SIZE, segments=CUSHION_SEGMENTS, roundness=0.3, pillow=0.45,
                  uv_tile=CUSHION_UV_TILE):
    """A cushion: a superellipsoid (exponent ``roundness``: 1 = ellipsoid, → 0 = box) whose top and bottom
    bulge (thickness × (1 - ``pillow`` · r²) towards the edge). Centred at the origin, bottom at
    ``-half[2]``. UVs box-projected per face (``_box_uv``), as an artist maps a fabric on a cushion: the
    texture keeps its scale and direction over each side; the seams lie on the rounded edges."""
    ns, nr = segments
    a, b, c = half
    verts = []
    for k in range(nr + 1):
        th = math.pi * k / nr
        st, ct = _spow(math.sin(th), roundness), _spow(math.cos(th), roundness)
        for j in range(ns + 1):
            ps = 2 * math.pi * j / ns
            cx, sy = _spow(math.cos(ps), roundness), _spow(math.sin(ps), roundness)
            r = max(abs(cx), abs(sy)) * st
            verts.append((a * st * cx, b * st * sy, c * ct * (1 - pillow * r * r)))
    faces = []
    for k in range(nr):
        for j in range(ns):
            p, q = k * (ns + 1) + j, k * (ns + 1) + j + 1
            r_, s = (k + 1) * (ns + 1) + j + 1, (k + 1) * (ns + 1) + j
            faces.append((p, s, r_) if k == 0 else (p, s, q) if k == nr - 1 else (p, s, r_, q))
    me = bpy.data.meshes.new(PRODUCT_OBJECT)
    me.from_pydata(verts, [], faces)
    uv = me.uv_layers.new(name="UVMap")
    for poly in me.polygons:
        poly.use_smooth = True
        for li in poly.loop_indices:
            uv.data[li].uv = _box_uv(verts[me.loops[li].vertex_index], poly.normal, uv_tile)
    me.update()
    obj = bpy.data.objects.new(PRODUCT_OBJECT, me)
    scene.collection.objects.link(obj)
    return obj


def build_product_scene(sun, world_color, world_strength):
    """The default product scene: the cushion on an 8 m grey floor, a sun, a plain-colour world.
    Returns (scene, [product object])."""
    from . import scene as S
    from .compat import new_material, new_world
    scene = S.reset()
    product = build_cushion(scene)
    z = -CUSHION_SIZE[2]
    h = 4.0
    me = bpy.data.meshes.new(PRODUCT_FLOOR)
    me.from_pydata([(-h, -h, z), (h, -h, z), (h, h, z), (-h, h, z)], [], [(0, 1, 2, 3)])
    me.uv_layers.new(name="UVMap")
    floor = bpy.data.objects.new(PRODUCT_FLOOR, me)
    scene.collection.objects.link(floor)
    fm = new_material("Batch Floor")
    bsdf = next(n for n in fm.node_tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    bsdf.inputs["Base Color"].default_value = (0.42, 0.4, 0.38, 1.0)
    bsdf.inputs["Roughness"].default_value = 0.85
    me.materials.append(fm)
    S.add_light(scene, sun)
    world = new_world("Batch World")
    bg = next(n for n in world.node_tree.nodes if n.bl_idname == "ShaderNodeBackground")
    bg.inputs["Color"].default_value = (*world_color, 1.0)
    bg.inputs["Strength"].default_value = world_strength
    scene.world = world
    return scene, [product]


def setup_png(scene, engine_samples, size, denoise=False):
    """Cycles at ``engine_samples`` spp, ``size`` (w, h), 8-bit sRGB PNG through the AgX view transform;
    ``denoise``: OpenImageDenoise where this Blender build has it."""
    from . import scene as S
    S.setup_render(scene, "cycles", engine_samples, size, filter_width=1.5)
    if denoise:
        scene.cycles.use_denoising = True
        try:
            scene.cycles.denoiser = "OPENIMAGEDENOISE"
        except TypeError:
            pass
    s = scene.render.image_settings
    s.file_format = "PNG"
    s.color_mode = "RGB"
    s.color_depth = "8"
    vs = scene.view_settings
    for vt in ("AgX", "Filmic", "Standard"):
        try:
            vs.view_transform = vt
            break
        except TypeError:
            continue


def prepare_factors(m, out_dir):
    """The folder the material's path reads: factor images (osl, realtime) or closure images (closures),
    made under ``<out>/materials/<name>/`` unless the job gave a factor folder. Raises BTFError."""
    from ..btf_addon.render import factor_images as fi
    from . import materials as AM
    if m["factors"]:
        if not os.path.isdir(m["factors"]):
            raise BTFError("factor-image folder not found", m["factors"])
        fi.check_factor_files(m["factors"])
        return m["factors"]
    src = m["source"]
    if not os.path.exists(src):
        raise BTFError("no such file or directory", src)
    dest = os.path.join(out_dir, "materials", m["name"])
    from ..btf_addon.formats import open_btf
    if m["path"] == "closures":
        from . import nodegroups
        from ..btf_addon.compress import closurefit, encode, load_methods
        load_methods()
        obj = open_btf(src)
        if m["method"] and m["method"] != "closure":
            raise BTFError(f"the closures path fits closures itself: method {m['method']!r} does not apply", src)
        comp = obj if obj.method == "closure" else encode(obj, "closure", **(m["params"] or {"iterations": 8}))
        d = dest + ".closure"
        closurefit.write_closure_images(comp, d)
        return nodegroups.ensure_closure_dir(d)
    obj = open_btf(src)
    d = dest + ".factors"
    if m["method"]:
        from ..btf_addon.compress import encode, load_methods
        load_methods()
        try:
            obj = encode(obj, m["method"], **m["params"])
        except TypeError as e:          # an unknown parameter name
            raise BTFError(f"method {m['method']!r}: {e}", src) from None
        fi.write_factor_images(obj, d)
        return d
    info = AM.describe_source(src) if os.path.isdir(src) else {"kind": "measured", "method": None}
    if info["kind"] == "factors":
        fi.check_factor_files(src)
        return src
    if info["kind"] == "compressed" and (info["method"] in fi.ADAPTERS or info["method"] == "raw"):
        fi.write_factor_images(obj, d)
        return d
    if m["path"] == "osl":
        try:
            fi.write_factor_images(obj, d, raw=True)
            return d
        except BTFError as e:
            if "tiny" not in str(e):
                raise
    # too large for the raw table, or the real-time path: an FMF as apply_material makes
    from ..btf_addon.compress import encode, load_methods
    load_methods()
    params = dict(AM.REALTIME_FROM_MEASURED)
    fi.write_factor_images(encode(obj, params.pop("method"), **params), d)
    return d


def _error(e):
    return str(e) if isinstance(e, BTFError) else f"{type(e).__name__}: {e}"


def _objects(names, default, what):
    if names is None:
        if not default:
            raise BTFError(f"{what}: no 'objects' given and no mesh object has a material named 'BTF'")
        return default
    missing = [n for n in names if n not in bpy.data.objects]
    if missing:
        raise BTFError(f"{what}: no object named {', '.join(map(repr, missing))} in the scene")
    objs = [bpy.data.objects[n] for n in names]
    bad = [o.name for o in objs if o.type != "MESH"]
    if bad:
        raise BTFError(f"{what}: {', '.join(map(repr, bad))} is not a mesh")
    return objs


def _cameras(scene, job):
    """[(shot dict, camera object)] for the job's shots (or the .blend's cameras, or the default three)."""
    from ..btf_addon.render.specs import parse_camera
    from . import scene as S
    shots = list(job["shots"])
    if not shots:
        cams = sorted((o for o in scene.objects if o.type == "CAMERA"), key=lambda o: o.name)
        if job["scene"] or bpy.data.filepath:
            shots = [{"name": "".join(c if c.isalnum() or c in "._-" else "_" for c in o.name)[:64] or "camera",
                      "object": o.name} for o in cams]
        if not shots:
            shots = [{"name": n, "camera": parse_camera(spec)} for n, spec in B.DEFAULT_SHOTS]
    out = []
    for s in shots:
        if "camera" in s:
            out.append((s, S.add_camera(scene, s["camera"])))
        else:
            o = bpy.data.objects.get(s["object"])
            out.append((s, o if o is not None and o.type == "CAMERA" else None))
    return out


def _render_png(scene, path):
    from ..btf_addon.fileio.imageio import atomic_path
    with atomic_path(path) as tmp:
        scene.render.filepath = tmp
        bpy.ops.render.render(write_still=True, scene=scene.name)
        if not os.path.isfile(tmp) or os.path.getsize(tmp) == 0:
            raise BTFError("Blender wrote no image", path)


def _turn(objs, deg, pivot):
    """Rotate ``objs`` by ``deg`` about the world Z axis through ``pivot``; returns a restore function."""
    from mathutils import Matrix
    saved = [(o, o.matrix_world.copy()) for o in objs]
    m = Matrix.Translation(pivot) @ Matrix.Rotation(math.radians(deg), 4, "Z") @ Matrix.Translation(
        [-x for x in pivot])
    for o, mw in saved:
        o.matrix_world = m @ mw

    def restore():
        for o, mw in saved:
            o.matrix_world = mw
    return restore


PACKABLE_PATHS = ("osl", "realtime")      # the paths that read a factor folder (closures read closure images)


def _pack_views(cameras, targets):
    """The job's shots as scene-analysis views (a turntable shot turns the targets for its analysis)."""
    views = []
    for s, cam in cameras:
        setup = None
        if "turn_deg" in s:
            setup = (lambda s=s: _turn(targets, s["turn_deg"], s["pivot"]))
        views.append({"name": s["name"], "camera": cam, "frame": None, "setup": setup})
    return views


def pack_materials(scene, job, cameras, built, targets):
    """Pack the built materials (``[(job material, summary entry, Blender material)]``) for the job's shots
    and re-build each on its packed folder; a failure leaves that material on its full folder, with
    ``pack_error`` in its entry. Returns the materials in use ({job material name: Blender material})."""
    from . import materials as AM
    from . import scene_analysis as SA
    out = {}
    todo = [(m, e, mat) for m, e, mat in built if m["path"] in PACKABLE_PATHS]
    for m, e, mat in built:
        out[m["name"]] = mat
        if m["path"] not in PACKABLE_PATHS:
            e["pack_error"] = f"the {m['path']} path reads closure images: not packed"
    if not todo:
        return out
    pdir = os.path.join(job["out"], "packed")
    try:
        budget = {} if job.get("pack_budget") is None else {"error_budget": job["pack_budget"]}
        reports, _ = SA.pack_blend_scene(scene, pdir, views=_pack_views(cameras, targets),
                                         materials=[mat.name for _, _, mat in todo], **budget)
    except Exception as e:              # noqa: BLE001 (packing is an optimisation: the full folders still render)
        for _, entry, _ in todo:
            entry["pack_error"] = _error(e)
        B.progress(f"packing FAILED ({_error(e)}): rendering from the full factor folders")
        return out
    for m, entry, mat in todo:
        rep = reports.get(mat.name)
        if rep is None or rep.get("status") != "ok":
            entry["pack_error"] = (rep or {}).get("status", "not analysed")
            continue
        try:
            # the packed material takes the name (the full one steps aside) and, real-time, the shots' light kinds
            new = AM.apply_packed(mat, rep["out"], scene)
            out[m["name"]] = new
            kinds = sorted({k for t in AM.material_trees(new) for k in t.get("btf_light_kinds", [])})
            err = rep["render_error"] or {}
            entry["pack"] = {"folder": rep["out"], "bytes_before": rep["bytes"]["before"],
                             "bytes_after": rep["bytes"]["after"], "saved_fraction": rep["bytes"]["saved_fraction"],
                             "render_rel_rmse": err.get("rel_rmse"), "views_kept": rep["views"]["kept"],
                             "views": rep["views"]["of"], "mip_levels_dropped": rep["mip"]["dropped_levels"],
                             "components_kept": rep["components"]["kept"],
                             "components": rep["components"]["before"], "pack_s": rep["pack_s"],
                             "nothing_dropped": bool(rep.get("nothing_dropped")),
                             "light_kinds": kinds if m["path"] == "realtime" else None}
            B.progress(f"{m['name']}: packed {rep['bytes']['before']:,} → {rep['bytes']['after']:,} bytes "
                       f"({100 * rep['bytes']['saved_fraction']:.0f} % saved, render error "
                       f"{err.get('rel_rmse', float('nan')):.1e}) → {rep['out']}")
        except Exception as e:          # noqa: BLE001
            entry["pack_error"] = _error(e)
            B.progress(f"{m['name']}: packing FAILED ({entry['pack_error']}): the full factor folder renders")
    return out


def run(job):
    """Run a validated job (``btf_addon.workflow.batch.load_job``); returns the summary (failures recorded in it)."""
    from . import materials as AM
    from . import scene as S
    out_dir = job["out"]
    os.makedirs(out_dir, exist_ok=True)
    if job["scene"]:
        try:
            bpy.ops.wm.open_mainfile(filepath=job["scene"], load_ui=False)
        except RuntimeError as e:
            raise BTFError(f"cannot open the .blend ({e})", job["scene"]) from None
        scene = bpy.context.scene
        default_targets = [o for o in scene.objects if o.type == "MESH" and any(
            s.material is not None and s.material.name == S.BTF_MATERIAL_NAME for s in o.material_slots)]
    elif bpy.data.filepath:             # blender -b scene.blend -c btf batch: the open file
        scene = bpy.context.scene
        default_targets = [o for o in scene.objects if o.type == "MESH" and any(
            s.material is not None and s.material.name == S.BTF_MATERIAL_NAME for s in o.material_slots)]
    else:
        scene, default_targets = build_product_scene(job["sun"], job["world_color"], job["world_strength"])
    setup_png(scene, job["samples"], job["resolution"], job["denoise"])
    cameras = _cameras(scene, job)
    summary = B.new_summary(job, [s for s, _ in cameras])
    B.write_summary(summary, out_dir, job.get("summary_name"))
    n_mats, n_shots = len(job["materials"]), len(summary["shots"])
    B.progress(f"batch: {n_mats} material(s) × {len(cameras)} shot(s) at {job['resolution'][0]}×"
               f"{job['resolution'][1]}, {job['samples']} samples → {out_dir}")

    # 1. every material's images (pure numpy work; a failure here fails that material only)
    prepared = {}
    for i, (m, entry) in enumerate(zip(job["materials"], summary["materials"])):
        t0 = time.perf_counter()
        B.progress(f"[material {i + 1}/{n_mats}] {m['name']}: preparing ({m['path']})")
        try:
            targets = _objects(m["objects"], default_targets, f"material {m['name']!r}")
            folder = prepare_factors(m, out_dir)
            prepared[m["name"]] = (folder, targets)
            entry["factors"] = folder
        except Exception as e:          # noqa: BLE001 (one material's failure must not stop the batch)
            entry["status"], entry["error"] = "failed", _error(e)
            B.progress(f"[material {i + 1}/{n_mats}] {m['name']}: FAILED: {entry['error']}")
        entry["prepare_s"] = time.perf_counter() - t0
        B.write_summary(summary, out_dir, job.get("summary_name"))

    built = {}

    def apply(m):
        folder, targets = prepared[m["name"]]
        entry = next(e for e in summary["materials"] if e["name"] == m["name"])
        try:
            # the batch renders Cycles only (setup_png) and saves no .blend: an OSL material needs no EEVEE output
            built[m["name"]] = AM.apply_btf_material(targets, m["path"], folder, scene, name=f"BTF {m['name']}",
                                                     eevee=False)
            entry["status"] = "ok"
            return targets
        except Exception as e:          # noqa: BLE001
            entry["status"], entry["error"] = "failed", _error(e)
            prepared.pop(m["name"])
            B.progress(f"{m['name']}: FAILED to build the material: {entry['error']}")
            return None

    def shoot(row, targets):
        row_dir = os.path.join(out_dir, row)
        for s, cam in cameras:
            entry = next(e for e in summary["shots"] if e["material"] == row and e["shot"] == s["name"])
            k = summary["shots"].index(entry) + 1
            t0 = time.perf_counter()
            restore = None
            try:
                if cam is None:
                    raise BTFError(f"shot {s['name']!r}: no camera object named {s.get('object')!r}")
                scene.camera = cam
                if "turn_deg" in s:
                    restore = _turn(targets, s["turn_deg"], s["pivot"])
                png = os.path.join(row_dir, s["name"] + ".png")
                _render_png(scene, png)
                entry.update(status="ok", png=png)
            except Exception as e:      # noqa: BLE001
                entry.update(status="failed", error=_error(e))
            finally:
                if restore:
                    restore()
            entry["render_s"] = time.perf_counter() - t0
            B.progress(f"[shot {k}/{n_shots}] {row}/{s['name']}: {entry['status']}"
                       + (f": {entry['error']}" if entry["error"] else f" ({entry['render_s']:.1f} s)"))
            B.write_summary(summary, out_dir, job.get("summary_name"))

    def fail_row(row, why):
        for e in summary["shots"]:
            if e["material"] == row and e["status"] == "pending":
                e.update(status="failed", error=why)
                B.progress(f"[shot {summary['shots'].index(e) + 1}/{n_shots}] {row}/{e['shot']}: failed: {why}")
        B.write_summary(summary, out_dir, job.get("summary_name"))

    if job["mode"] == "variants":
        for m in job["materials"]:
            if m["name"] not in prepared:
                fail_row(m["name"], f"material {m['name']!r} failed")
                continue
            targets = apply(m)
            if targets is None:
                fail_row(m["name"], f"material {m['name']!r} failed")
                continue
            if job["pack"]:
                entry = next(e for e in summary["materials"] if e["name"] == m["name"])
                pack_materials(scene, job, cameras, [(m, entry, built[m["name"]])], targets)
                B.write_summary(summary, out_dir, job.get("summary_name"))
            # Cycles has one shading system per scene: OSL for the exact shader, SVM for the node groups
            # (under OSL, OIIO MIP-filters their Closest lookups)
            scene.cycles.shading_system = m["path"] == "osl"
            shoot(m["name"], targets)
    else:
        targets = []
        for m in job["materials"]:
            if m["name"] in prepared:
                targets += apply(m) or []
        if job["pack"] and built:
            pack_materials(scene, job, cameras, [(m, next(e for e in summary["materials"] if e["name"] == m["name"]),
                                                  built[m["name"]]) for m in job["materials"] if m["name"] in built],
                           targets)
            B.write_summary(summary, out_dir, job.get("summary_name"))
        # mixed paths: OSL wins when any material needs it (the node groups then render MIP-blurred)
        scene.cycles.shading_system = any(m["path"] == "osl" for m in job["materials"] if m["name"] in prepared)
        shoot("all", targets)
    B.write_summary(summary, out_dir, job.get("summary_name"))
    return summary


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(prog="btf batch (Blender side)")
    p.add_argument("job")
    p.add_argument("--scene", default=None)
    p.add_argument("--no-pack", action="store_true")
    # one material of a variants job (a cluster task of ``btf batch --scheduler``), its summary written to
    # --summary (a name inside the job's out folder) instead of batch.json
    p.add_argument("--only", default=None)
    p.add_argument("--summary", default=None)
    a = p.parse_args(argv)
    try:
        job = B.load_job(a.job, a.scene, False if a.no_pack else None)
        if a.only is not None:
            job = B.part_job(job, a.only)
        if a.summary is not None:
            job["summary_name"] = a.summary
        run(job)
    except BTFError as e:
        print(f"error: {e}", file=sys.stderr, flush=True)
        return 2
    except Exception:       # noqa: BLE001 (the parent marks what did not run as failed)
        traceback.print_exc()
        return 1
    return 0
