"""Physical scale of a BTF material on its objects (issue 22 item 5). bpy, no UI.

Every reconstruction path reads its UV through ``nodegroups.tree.scaled_uv``: the active UV map times the
object's ``btf_uv_scale`` property (an Attribute node of type Object), unset = 1. This module writes that
property so a sample reads at its real size: ``repeat = (mesh units per UV unit) × (mm per mesh unit) /
(texel_mm × sample texels)`` (``btf_addon.synth.scale.uv_repeat``), the UV scale measured from the
object's world-space triangles (``uv_world_scale``: √(world area / UV area), so UVs in metres and
normalized ones both read right).

The material keeps the texel size as ``btf_texel_mm`` (set from the file on first use: a baked BTF's
``texel_mm``, a Bonn header's ``ppmm``; ``DEFAULT_TEXEL_MM`` otherwise, said by ``btf_texel_mm_from``)
and the sample's width as ``btf_texels``; both are editable, and the panel's Scale row edits the first.
An object whose material reads through an ID map (synthesized coverage) keeps scale 1: the atlas is
already laid out at the physical density.
"""
from __future__ import annotations

from ..btf_addon.errors import BTFError
from .nodegroups.tree import UV_SCALE_PROP

TEXEL_PROP = "btf_texel_mm"
TEXELS_PROP = "btf_texels"
FROM_PROP = "btf_texel_mm_from"


def material_texel_mm(mat):
    """``(mm per texel, sample width in texels, where from)`` of a BTF material; fills the material's
    properties from its source file on first use. BTFError when the material has no BTF source."""
    from ..btf_addon.formats import open_btf
    from ..btf_addon.synth.scale import texel_mm_of
    if mat is None or not mat.get("btf_source"):
        raise BTFError(f"material {getattr(mat, 'name', None)!r} is not a BTF material")
    t, n = float(mat.get(TEXEL_PROP, 0.0) or 0.0), int(mat.get(TEXELS_PROP, 0) or 0)
    if t <= 0 or n <= 0:
        src = open_btf(mat["btf_source"])
        v, origin = texel_mm_of(src)
        if t <= 0:
            mat[TEXEL_PROP], mat[FROM_PROP] = v, origin
            t = v
        n = int(src.width)
        mat[TEXELS_PROP] = n
    return t, n, str(mat.get(FROM_PROP, "edited"))


def object_uv_repeat(obj, mat, scene):
    """Times ``mat``'s sample repeats per UV unit on ``obj`` at its physical size (module docstring)."""
    from ..btf_addon.synth.scale import uv_repeat, uv_world_scale
    from .synth_job import mesh_from_object
    mesh, _ = mesh_from_object(obj)
    if mesh.uvs is None:
        raise BTFError(f"object {obj.name!r} has no UV map")
    t, n, _ = material_texel_mm(mat)
    unit_mm = 1000.0 * float(scene.unit_settings.scale_length or 1.0)
    return uv_repeat(t, n, uv_world_scale(mesh), unit_mm)


def apply_physical_scale(objects, scene):
    """Write ``btf_uv_scale`` on every mesh object of ``objects`` whose active material is a BTF material:
    the physical repeat, or 1 when the material reads through an ID map. Returns ``[(object, repeat)]``."""
    done = []
    for o in objects:
        mat = o.active_material if o.type == "MESH" else None
        if mat is None or not mat.get("btf_source"):
            continue
        rep = 1.0 if mat.get("btf_coverage") else object_uv_repeat(o, mat, scene)
        o[UV_SCALE_PROP] = float(rep)
        o.update_tag()
        done.append((o, rep))
    return done


def on_texel_mm_edit(mat, context):
    """The panel's edit of ``btf_texel_mm``: re-apply the scale on every object using ``mat``."""
    import bpy
    mat[FROM_PROP] = "edited"
    users = [o for o in bpy.data.objects if o.type == "MESH" and o.active_material == mat]
    try:
        apply_physical_scale(users, context.scene)
    except BTFError:
        pass            # an object without UVs keeps its scale; the operator reports it
