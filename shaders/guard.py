"""Damaged factor (or closure) images are refused at render time too: F12, ``blender -b file.blend -f 1``, a farm node.

Apply and the render CLI check each factor image against the size and sha256 that ``factors.json``
records. A render started from Blender itself goes through no such step, and the OSL shader would read a
truncated or corrupted ``angular.exr`` as garbage without a word. A ``render_pre`` handler checks the
factor folders of the scene's BTF materials (checksums cached by file size and mtime, so a still
image is not hashed again every frame). A Blender handler cannot cancel the render, so a damaged
material is made impossible to mistake instead: its surface becomes magenta (Blender's own "missing
texture" colour), and one line ``error: <file>: <problem>`` goes to stderr; once the images are whole
again the next render restores the material.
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


def _output(mat):
    nt = mat.node_tree
    if nt is None:
        return None
    outs = [n for n in nt.nodes if n.bl_idname == "ShaderNodeOutputMaterial"]
    return next((n for n in outs if n.is_active_output), outs[0] if outs else None)


def mark_broken(mat):
    """Route the material's surface through a magenta emission (kept aside: ``unmark`` restores it)."""
    out, nt = _output(mat), mat.node_tree
    if out is None or BROKEN_NODE in nt.nodes:
        return
    em = nt.nodes.new("ShaderNodeEmission")
    em.name = em.label = BROKEN_NODE
    em.inputs["Color"].default_value = (1.0, 0.0, 1.0, 1.0)
    em.location = (out.location[0], out.location[1] - 200)
    src = out.inputs["Surface"].links[0].from_socket if out.inputs["Surface"].is_linked else None
    if src is not None:
        mat["btf_guard_from"] = [src.node.name, src.identifier]
    nt.links.new(em.outputs[0], out.inputs["Surface"])


def unmark(mat):
    nt = mat.node_tree
    if nt is None or BROKEN_NODE not in nt.nodes:
        return
    out = _output(mat)
    nt.nodes.remove(nt.nodes[BROKEN_NODE])
    node_name, ident = mat.get("btf_guard_from", [None, None])
    node = nt.nodes.get(node_name) if node_name else None
    if out is not None and node is not None:
        sock = next((s for s in node.outputs if s.identifier == ident), None)
        if sock is not None:
            nt.links.new(sock, out.inputs["Surface"])
    if "btf_guard_from" in mat:
        del mat["btf_guard_from"]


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


@bpy.app.handlers.persistent
def _on_render_pre(scene, *_):
    check_scene(scene)


def register():
    if _on_render_pre not in bpy.app.handlers.render_pre:
        bpy.app.handlers.render_pre.append(_on_render_pre)


def unregister():
    if _on_render_pre in bpy.app.handlers.render_pre:
        bpy.app.handlers.render_pre.remove(_on_render_pre)
