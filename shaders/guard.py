"""Damaged factor (or closure) images are refused at render time too: F12, ``blender -b file.blend -f 1``, a farm node.

Apply and the render CLI check each factor image against the size and sha256 that ``factors.json``
records. A render started from Blender itself goes through no such step, and the OSL shader would read a
truncated or corrupted ``angular.exr`` as garbage without a word. A ``render_pre`` handler checks the
factor folders of the scene's BTF materials (checksums cached by file size and mtime, so a still
image is not hashed again every frame). A Blender handler cannot cancel the render, so a damaged
material is made impossible to mistake instead: its surface becomes magenta (Blender's own "missing
texture" colour), and one line ``error: <file>: <problem>`` goes to stderr; once the images are whole
again the next render restores the material.

The same handler says, once per material and engine, when the active engine would show a BTF material as
nothing useful (:func:`engine_warning`: an OSL material in EEVEE without its EEVEE output, OSL off or on a
GPU device in Cycles); :func:`engine_summary` is the Material panel's line of what each engine shows.
"""
from __future__ import annotations

import os
import sys

import bpy

from .compat import tree_nodes

FACTOR_PROP = "btf_factor_dir"
BROKEN_NODE = "BTF damaged factor images"
_checked = {}          # folder -> (stamp, error or None)


def _stamp(folder):
    try:
        return tuple(sorted((e.name, e.stat().st_size, e.stat().st_mtime_ns) for e in os.scandir(folder)))
    except OSError:
        return None


def folder_error(folder):
    """None when ``folder``'s factor images match factors.json, else the error text (cached by stamp)."""
    from ..btf_addon.errors import BTFError
    from ..btf_addon.render import factor_images as fi
    folder = os.path.abspath(bpy.path.abspath(folder))
    st = _stamp(folder)
    hit = _checked.get(folder)
    if hit is not None and hit[0] == st and st is not None:
        return hit[1]
    from ..btf_addon.compress import closurefit
    try:
        if os.path.isfile(os.path.join(folder, closurefit.CLOSURE_MANIFEST)):
            closurefit.read_closure_manifest(folder, checksum=True)
        else:
            fi.check_factor_files(folder)
        err = None
    except BTFError as e:
        err = str(e)
    _checked[folder] = (st, err)
    return err


def _outputs(mat):
    nt = mat.node_tree
    return [] if nt is None else [n for n in nt.nodes if n.bl_idname == "ShaderNodeOutputMaterial"]


def _output(mat):
    outs = _outputs(mat)
    return next((n for n in outs if n.is_active_output), outs[0] if outs else None)


def mark_broken(mat):
    """Route every Material Output's surface (one per engine: Cycles, EEVEE) through one magenta emission (kept
    aside: ``unmark`` restores each)."""
    outs, nt = _outputs(mat), mat.node_tree
    if not outs or BROKEN_NODE in nt.nodes:
        return
    em = nt.nodes.new("ShaderNodeEmission")
    em.name = em.label = BROKEN_NODE
    em.inputs["Color"].default_value = (1.0, 0.0, 1.0, 1.0)
    em.location = (outs[0].location[0], outs[0].location[1] - 200)
    kept = []
    for out in outs:
        src = out.inputs["Surface"].links[0].from_socket if out.inputs["Surface"].is_linked else None
        if src is not None:
            kept.append([out.name, src.node.name, src.identifier])
        nt.links.new(em.outputs[0], out.inputs["Surface"])
    mat["btf_guard_from"] = kept


def unmark(mat):
    nt = mat.node_tree
    if nt is None or BROKEN_NODE not in nt.nodes:
        return
    nt.nodes.remove(nt.nodes[BROKEN_NODE])
    kept = list(mat.get("btf_guard_from", []))
    if kept and isinstance(kept[0], str):       # marked by the one-output guard: [node, socket] of the active output
        out = _output(mat)
        kept = [[out.name if out is not None else "", kept[0], kept[1]]]
    for out_name, node_name, ident in kept:
        out, node = nt.nodes.get(out_name), nt.nodes.get(node_name)
        if out is not None and node is not None:
            sock = next((s for s in node.outputs if s.identifier == ident), None)
            if sock is not None:
                nt.links.new(sock, out.inputs["Surface"])
    if "btf_guard_from" in mat:
        del mat["btf_guard_from"]


# ---------------------------------------------------------------------------
# what each engine shows (the Material panel's line, the apply operator's and the render's warning)
# ---------------------------------------------------------------------------

ENGINES = (("CYCLES", "Cycles"), ("EEVEE", "EEVEE"))
SHOWS = {"osl": "OSL (CPU only)", "realtime": "exact node group", "closures": "native closures",
         "damaged": "magenta (damaged images)", "other": "a non-BTF shader", None: "nothing (black)"}


def engine_output(mat, target):
    """The Material Output Blender renders ``mat`` with in engine ``target`` ("CYCLES" | "EEVEE"): an output of
    exactly that target before one for "ALL", the active one among equals (as Blender's
    ``ntreeShaderOutputNode`` picks it), or None."""
    best = None
    for n in _outputs(mat):
        if n.target not in (target, "ALL"):
            continue
        if best is None or (best.target == "ALL" and n.target == target) or \
                (best.target == n.target and n.is_active_output and not best.is_active_output):
            best = n
    return best


def engine_source(mat, target):
    """What ``mat`` renders in engine ``target``: "osl" (the BTF script node), "realtime" (the exact factor
    group), "closures", "damaged" (the guard's magenta), "other", or None (no output, or nothing linked)."""
    out = engine_output(mat, target)
    if out is None or not out.inputs["Surface"].is_linked:
        return None
    node = out.inputs["Surface"].links[0].from_node
    if node.name == BROKEN_NODE:
        return "damaged"
    if node.bl_idname == "ShaderNodeScript" and node.get("btf_osl"):
        return "osl"
    tree = getattr(node, "node_tree", None)
    if node.bl_idname == "ShaderNodeGroup" and tree is not None:
        if tree.get("btf_closure_dir"):
            return "closures"
        if tree.get(FACTOR_PROP):
            return "realtime"
    return "other"


def engine_summary(mat):
    """One line: what each engine shows of ``mat`` ("Cycles: OSL (CPU only) · EEVEE: exact node group")."""
    def shows(target):
        src = engine_source(mat, target)
        if target == "EEVEE" and src == "osl":
            src = None                                  # EEVEE has no OSL: the script node renders black
        return SHOWS.get(src, SHOWS["other"])
    return " · ".join(f"{label}: {shows(t)}" for t, label in ENGINES)


def _engine_target(scene):
    eng = scene.render.engine
    return "CYCLES" if eng == "CYCLES" else "EEVEE" if eng.startswith("BLENDER_EEVEE") else None


def engine_warning(mat, scene):
    """Why ``mat`` shows nothing useful in ``scene``'s active engine and what to change, or None."""
    target = _engine_target(scene)
    if target is None:
        return None
    src = engine_source(mat, target)
    if target == "EEVEE":
        if src == "osl":
            return "EEVEE has no OSL: this material renders black there; re-apply the OSL path (it adds the exact " \
                   "node group for EEVEE) or use Real-time / Native closures"
        if src is None:
            return "no Material Output for EEVEE: this material renders black there"
        return None
    if src is None:
        return "no Material Output for Cycles: this material renders black there"
    if src == "osl":
        if not getattr(scene.cycles, "shading_system", False):
            return "Open Shading Language is off (Render › Shading System): the OSL shader renders black; " \
                   "turn it on, or render in EEVEE (exact node group)"
        if getattr(scene.cycles, "device", "CPU") == "GPU":
            return "OSL needs Cycles' CPU device (a GPU runs no OSL, OptiX has no trace() or file lookups for " \
                   "it): set Device to CPU, or use Real-time / Native closures on the GPU"
    return None


_warned = set()


def factor_folders(mat):
    """The factor-image folders a material reads at render time: its OSL BTF nodes' folder, and the folders
    (holding a factors.json) of the image files its node groups load. Paths as the render resolves them
    (after ``Collect BTF files`` and a move, the load handler has pointed them at the new place)."""
    from ..btf_addon.compress.closurefit import CLOSURE_MANIFEST
    from ..btf_addon.render.factor_images import MANIFEST
    out = set()
    for n in tree_nodes(mat.node_tree):
        if n.bl_idname == "ShaderNodeScript" and n.get(FACTOR_PROP):
            out.add(os.path.abspath(bpy.path.abspath(n[FACTOR_PROP])))
        elif n.bl_idname == "ShaderNodeTexImage" and n.image is not None and n.image.source == "FILE" \
                and n.image.packed_file is None:
            folder = os.path.dirname(os.path.abspath(bpy.path.abspath(n.image.filepath)))
            if os.path.isfile(os.path.join(folder, MANIFEST)) or \
                    os.path.isfile(os.path.join(folder, CLOSURE_MANIFEST)):
                out.add(folder)
    return sorted(out)


def check_scene(scene):
    """Check every BTF material the scene's objects use; returns {material name: error} of the damaged."""
    mats = {s.material for o in scene.objects for s in getattr(o, "material_slots", []) if s.material}
    bad = {}
    for mat in mats:
        errs = [e for e in (folder_error(f) for f in factor_folders(mat)) if e]
        err = errs[0] if errs else None
        if err is None and BROKEN_NODE not in (mat.node_tree.nodes if mat.node_tree else ()):
            continue
        if err:
            bad[mat.name] = err
            mark_broken(mat)
            print(f"error: {err} (material {mat.name!r} renders magenta)", file=sys.stderr, flush=True)
        else:
            unmark(mat)
    return bad


def warn_engines(scene):
    """One stderr line per material of the scene (once per material, engine and warning) that renders nothing
    useful in the active engine (:func:`engine_warning`); returns {material name: warning}."""
    mats = {s.material for o in scene.objects for s in getattr(o, "material_slots", []) if s.material}
    out = {}
    for mat in mats:
        if not mat.get("btf_path"):
            continue
        w = engine_warning(mat, scene)
        if w:
            out[mat.name] = w
            key = (mat.name, scene.render.engine, w)
            if key not in _warned:
                _warned.add(key)
                print(f"warning: material {mat.name!r}: {w}", file=sys.stderr, flush=True)
    return out


@bpy.app.handlers.persistent
def _on_render_pre(scene, *_):
    check_scene(scene)
    warn_engines(scene)


def register():
    if _on_render_pre not in bpy.app.handlers.render_pre:
        bpy.app.handlers.render_pre.append(_on_render_pre)


def unregister():
    if _on_render_pre in bpy.app.handlers.render_pre:
        bpy.app.handlers.render_pre.remove(_on_render_pre)
