"""Physical scale of a BTF material on its objects (issue 22 item 5). bpy, no UI.

Every reconstruction path reads its UV through ``nodegroups.tree.scaled_uv``: the active UV map times the
object's ``btf_uv_scale`` property (an Attribute node of type Object), unset = 1. This module writes that
property so a sample reads at its real size: ``repeat = (mesh units per UV unit) × (mm per mesh unit) /
(texel_mm × sample texels)`` (``btf_addon.synth.scale.uv_repeat``), the UV scale measured from the
object's world-space triangles (``uv_world_scale``: √(world area / UV area), so UVs in metres and
normalized ones both read right).

The material keeps the texel size as ``btf_texel_mm`` (``get_texel_mm``: the add-on's registered property
and an ID property of the same name, which Blender 5 keeps apart), set from the file on first use (a baked
BTF's ``texel_mm``, a Bonn header's ``ppmm``; ``DEFAULT_TEXEL_MM`` otherwise, said by ``btf_texel_mm_from``)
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
_quiet = [False]        # set while this module writes the texel size: the panel's update callback stays out


def _registered(mat):
    """Whether the add-on registered ``Material.btf_texel_mm`` (the panel's property). In Blender 5 a
    registered property is not an ID property: ``mat["btf_texel_mm"]`` is a different value."""
    return TEXEL_PROP in mat.bl_rna.properties


def get_texel_mm(mat):
    """The material's texel size in mm (0: not set): the registered property when set, else the ID property
    (scripts and a Blender without the add-on registered)."""
    v = float(getattr(mat, TEXEL_PROP, 0.0) or 0.0) if _registered(mat) else 0.0
    return v if v > 0 else float(mat.get(TEXEL_PROP, 0.0) or 0.0)


def set_texel_mm(mat, value, origin):
    """Store the texel size (both places, so either reader sees it) and where it came from."""
    _quiet[0] = True
    try:
        if _registered(mat):
            setattr(mat, TEXEL_PROP, float(value))
        mat[TEXEL_PROP] = float(value)
        mat[FROM_PROP] = str(origin)
    finally:
        _quiet[0] = False


def material_texel_mm(mat):
    """``(mm per texel, sample width in texels, where from)`` of a BTF material; fills the material's
    properties from its source file on first use. BTFError when the material has no BTF source."""
    from ..btf_addon.formats import open_btf
    from ..btf_addon.synth.scale import texel_mm_of
    if mat is None or not mat.get("btf_source"):
        raise BTFError(f"material {getattr(mat, 'name', None)!r} is not a BTF material")
    t, n = get_texel_mm(mat), int(mat.get(TEXELS_PROP, 0) or 0)
    if t <= 0 or n <= 0:
        src = open_btf(mat["btf_source"])
        v, origin = texel_mm_of(src)
        if t <= 0:
            set_texel_mm(mat, v, origin)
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
    if _quiet[0]:
        return
    set_texel_mm(mat, getattr(mat, TEXEL_PROP), "edited")
    users = [o for o in bpy.data.objects if o.type == "MESH" and o.active_material == mat]
    try:
        apply_physical_scale(users, context.scene)
    except BTFError:
        pass            # an object without UVs keeps its scale; the operator reports it
