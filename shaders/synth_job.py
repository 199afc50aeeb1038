"""Synthesized BTF coverage over Blender objects (the work of the "Synthesize BTF coverage" operator,
callable from scripts, tests and ``make demo``'s child process). bpy, no UI.

:func:`synthesize_coverage`, for every given mesh object with a BTF material,

1. reads the object's triangles in world space (``loop_triangles``; object transform applied, so the
   texel density is the same on every object) and its active UV map, or — when asked — makes a new atlas
   with xatlas, written as a new UV layer ``BTF atlas`` (active, for render);
2. synthesizes coverage chart by chart (``btf_addon.synth.surface.run_surface_synth``) from the BTF the
   material was made from, into ``<factor folder>.coverage-<object>`` (UVs that tile beyond [0, 1] or
   overlap are repacked island by island into a new UV layer ``BTF atlas`` too) — or, in ``square`` mode, a square
   ``W × H`` (optionally tileable) map the object's own UVs repeat;
3. copies the material's factor (or closure) folder to ``<factor folder>.cov-<object>`` (hard links),
   attaches the map there (``render.coverage_images.attach_coverage``) and rebuilds the object's material
   from that folder: same name and path, now reading through the ID map. The object's private folder
   keeps other objects using the same BTF unchanged.
"""
from __future__ import annotations

import os
import re
import shutil

import bpy
import numpy as np

from ..btf_addon.errors import BTFError

ATLAS_UV_NAME = "BTF atlas"


def mesh_from_object(obj, use_uvs=True):
    """``btf_addon.synth.atlas.Mesh`` of a mesh object: world-space triangles and, when ``use_uvs`` and it
    has one, the active UV map per triangle corner. Also returns the loop index of every corner ``(F, 3)``."""
    from ..btf_addon.synth.atlas import Mesh
    me = obj.data
    me.calc_loop_triangles()
    nt = len(me.loop_triangles)
    if nt == 0:
        raise BTFError(f"object {obj.name!r} has no faces")
    verts = np.empty(nt * 3, dtype=np.int64)
    loops = np.empty(nt * 3, dtype=np.int64)
    me.loop_triangles.foreach_get("vertices", verts)
    me.loop_triangles.foreach_get("loops", loops)
    co = np.empty(len(me.vertices) * 3, dtype=np.float64)
    me.vertices.foreach_get("co", co)
    M = np.array(obj.matrix_world, dtype=np.float64)
    P = co.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]
    uvs = None
    if use_uvs and me.uv_layers.active is not None:
        uv = np.empty(len(me.loops) * 2, dtype=np.float64)
        me.uv_layers.active.data.foreach_get("uv", uv)
        uvs = uv.reshape(-1, 2)[loops].reshape(nt, 3, 2)
    return Mesh(P, verts.reshape(nt, 3), uvs, f"object {obj.name}"), loops.reshape(nt, 3)


def write_uv_layer(obj, loops, uvs, name=ATLAS_UV_NAME):
    """Write per-corner ``uvs`` ``(F, 3, 2)`` (corners at ``loops`` ``(F, 3)``) as UV layer ``name`` (made
    active and active for render). A polygon whose triangles the atlas split between charts cannot be
    written per loop: refused before the layer is made."""
    me = obj.data
    per_loop = np.full((len(me.loops), 2), np.nan)
    flat_l, flat_uv = loops.ravel(), uvs.reshape(-1, 2)
    per_loop[flat_l] = flat_uv
    if np.abs(per_loop[flat_l] - flat_uv).max(initial=0.0) > 1e-6:
        raise BTFError(f"object {obj.name!r}: the atlas splits polygons between charts; triangulate the mesh "
                       "(Face → Triangulate Faces) or give it a UV map")
    per_loop = np.nan_to_num(per_loop)
    layer = me.uv_layers.get(name) or me.uv_layers.new(name=name)
    if layer is None:
        raise BTFError(f"object {obj.name!r}: no room for another UV map")
    layer.data.foreach_set("uv", per_loop.astype(np.float32).ravel())
    me.uv_layers.active = layer
    layer.active_render = True
    me.update()
    return layer


def _safe(name):
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "object"


def _private_copy(folder, target):
    """``target`` := a copy of ``folder`` (files hard-linked where possible), replacing an older one."""
    tmp = target + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)

    def link(s, t):
        try:
            os.link(s, t)
        except OSError:
            shutil.copy2(s, t)
    shutil.copytree(folder, tmp, copy_function=link)
    old = target + ".old"
    shutil.rmtree(old, ignore_errors=True)
    if os.path.isdir(target):
        os.replace(target, old)
    os.replace(tmp, target)
    shutil.rmtree(old, ignore_errors=True)
    return target


def synthesize_coverage(objects, scene, method="quilt", mode="atlas", size=(256, 256), tileable=False,
                        texel_mm=None, direction=None, new_atlas=False, gutter=2, seed=0, progress=None):
    """Synthesize coverage for every mesh in ``objects`` that has a BTF material (module docstring).

    ``mode``: "atlas" (per chart, density ``texel_mm`` — None: the sample's recorded size, else ``size`` —
    and ``direction``, a world vector or None for the UV u axis) or "square" (``size``, ``tileable``).
    ``progress(fraction, text)``. Returns ``[(object, material, coverage_dir, report), …]``. A BTFError
    for the first object that cannot be done; objects done before it keep their new material.
    """
    from ..btf_addon.render.coverage_attach import attach_coverage
    from ..btf_addon.synth.surface import run_surface_synth
    from .materials import build_material
    progress = progress or (lambda f, t: None)
    meshes = [o for o in objects if o.type == "MESH"]
    if not meshes:
        raise BTFError("no mesh object selected")
    for o in meshes:
        mat = o.active_material
        if mat is None or not mat.get("btf_source") or not mat.get("btf_factor_dir"):
            raise BTFError(f"object {o.name!r} has no BTF material: apply one first (Apply BTF Material)")
    unit_mm = 1000.0 * float(scene.unit_settings.scale_length or 1.0)
    users = {o.active_material.name: o.active_material.users for o in meshes}    # before any is replaced
    done = []
    for k, o in enumerate(meshes):
        mat = o.active_material
        source, path, fdir = mat["btf_source"], mat["btf_path"], os.path.abspath(mat["btf_factor_dir"])
        base = fdir.rstrip(os.sep)
        cov_dir = f"{base}.coverage-{_safe(o.name)}"

        def prog(f, text, k=k):
            progress((k + 0.9 * f) / len(meshes), f"{o.name}: {text}")
        if mode == "atlas":
            tmm = texel_mm
            if tmm is None:
                # the sample's recorded physical size first; the atlas size only without one
                from ..btf_addon.formats import open_btf
                from ..btf_addon.synth.surface import sample_texel_mm
                tmm = sample_texel_mm(open_btf(source))
            mesh, loops = mesh_from_object(o, use_uvs=not new_atlas)
            # new UVs (an xatlas atlas, or the object's islands repacked) are written as a UV layer only once
            # the synthesis succeeded (nothing half done)
            rep = run_surface_synth(source, mesh, method, cov_dir, texel_mm=tmm,
                                    size=None if tmm is not None else size, unit_mm=unit_mm,
                                    direction=direction, gutter=gutter, seed=seed, progress=prog,
                                    uv_mode="xatlas" if new_atlas else "auto")
            if rep["atlas"]["uv_mode"] != "own":
                write_uv_layer(o, loops, np.load(os.path.join(cov_dir, rep["files"]["uv"])).astype(np.float64))
        elif mode == "square":
            from ..btf_addon.synth.cli import run_synth
            if not o.data.uv_layers:
                raise BTFError(f"object {o.name!r} has no UV map to repeat the square coverage over")
            prog(0.1, f"{method} {size[0]}×{size[1]}")
            rep = run_synth(source, method, int(size[0]), int(size[1]), tileable=tileable, seed=seed, out=cov_dir)
        else:
            raise BTFError(f"unknown coverage mode {mode!r} (atlas, square)")
        prog(0.95, "material")
        folder = _private_copy(fdir, f"{base}.cov-{_safe(o.name)}")
        attach_coverage(folder, cov_dir)
        # alone on its material: the rebuilt one takes its name; a shared one: one per object
        name = mat.name if users[mat.name] <= 1 else f"{mat.name} {o.name}"
        new = build_material(path, folder, scene, name=name + " coverage",
                             max_lights=int(mat.get("btf_max_lights", 4)) if mat.get("btf_max_lights", 4) > 0 else 4,
                             closure_views=mat.get("btf_closure_views", "stochastic"))
        for key in ("btf_source",):
            new[key] = mat[key]
        new["btf_coverage"] = cov_dir
        if o.material_slots:
            o.material_slots[o.active_material_index].material = new
        else:
            o.data.materials.append(new)
        if mat.users == 0:
            bpy.data.materials.remove(mat)
        new.name = name
        done.append((o, new, cov_dir, rep))
    progress(1.0, "done")
    return done


def cover_product_scene(source, blend_path, texel_mm, method="quilt", direction=(1.0, 0.0, 0.0), seed=0):
    """``make demo``'s product scene (``shaders.batch_job.build_product_scene``: the cushion on a floor, sun,
    world) with the cushion covered by synthesis over its UV islands (box-projected UVs that tile, so
    repacked), saved as ``blend_path`` for ``btf batch``. Returns ``{"factors": the cushion's private
    factor folder (ID map attached), "coverage": the synth folder, "report": its synth.json}``."""
    from ..btf_addon import batch as B
    from ..btf_addon.render.specs import parse_light
    from . import batch_job as BJ
    from .materials import apply_btf_material
    scene, (cushion,) = BJ.build_product_scene(parse_light(B.DEFAULT_SUN), *B.DEFAULT_WORLD)
    apply_btf_material([cushion], "osl", source, scene, name="BTF")
    ((_, mat, cov, rep),) = synthesize_coverage([cushion], scene, method=method, texel_mm=texel_mm,
                                                direction=direction, seed=seed)
    mat.name = "BTF"                   # the batch's default target: the objects whose material is "BTF"
    os.makedirs(os.path.dirname(os.path.abspath(blend_path)), exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=os.path.abspath(blend_path), check_existing=False)
    return {"factors": mat["btf_factor_dir"], "coverage": cov, "report": rep}


def main(argv=None):
    """Child-process entry of ``cover_product_scene`` (``make demo`` outside Blender): prints one
    ``RESULT {json}`` line; exit 2 with ``error: …`` on a BTFError."""
    import argparse
    import json
    import sys
    ap = argparse.ArgumentParser()
    ap.add_argument("source")
    ap.add_argument("blend")
    ap.add_argument("--texel-mm", type=float, required=True)
    ap.add_argument("--method", default="quilt")
    ap.add_argument("--direction", type=float, nargs=3, default=(1.0, 0.0, 0.0))
    a = ap.parse_args(argv)
    try:
        r = cover_product_scene(a.source, a.blend, a.texel_mm, a.method, tuple(a.direction))
    except BTFError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print("RESULT " + json.dumps({"factors": r["factors"], "coverage": r["coverage"]}), flush=True)
    return 0
