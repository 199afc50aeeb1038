"""The "Apply BTF material" operator: material + node group or OSL shader + images on the selected objects.

Thin: the work is in :func:`apply_btf_material` (plain function, callable from scripts and tests).
"""
from __future__ import annotations

import os

import bpy

from ..btf_addon.errors import BTFError

PATHS = (
    ("OSL", "OSL exact", "Cycles OSL shader: exact factor reconstruction, shadows by trace(), every light type"),
    ("CLOSURES", "Native closures", "Closure fit: Diffuse + GGX closures per view, lit natively in Cycles and EEVEE"),
    ("REALTIME", "Real-time", "Node group evaluating the compressed factors (FMF, DFMF, PCMF, PVMF, tensor) for a "
                              "few scene lights, no shadows (EEVEE preview)"),
)
PATH_VALUE = {"OSL": "osl", "CLOSURES": "closures", "REALTIME": "realtime"}
CLOSURE_VIEWS = (
    ("STOCHASTIC", "Stochastic", "One of the 3 nearest views per sample, by its weight: the BTF's own view "
                                 "interpolation once converged, one view's cost (final renders)"),
    ("BLEND", "Blend", "The 3 views' parameters blended: noise-free at any sample count, 3 views' cost "
                       "(EEVEE viewport)"),
)
PATH_LABEL = {PATH_VALUE[k]: label for k, label, _ in PATHS}


def factor_dir_for(source):
    """A factor-image folder for ``source``: itself, or written beside it (``<source>.factors``) from a compressed
    BTF (any method with a factor-image adapter: FMF, DFMF, PVMF, PCMF, tensor, Bonn) or a tiny BTF (its raw
    table, which the OSL path evaluates and the real-time group refuses)."""
    from ..btf_addon.render import factor_images as fi
    source = os.path.abspath(os.fspath(source))
    if os.path.isfile(os.path.join(source, fi.MANIFEST)):
        return source
    out = source.rstrip(os.sep) + ".factors"
    if os.path.isfile(os.path.join(out, fi.MANIFEST)):
        return out
    from ..btf_addon.compress import is_compressed_dir, load_compressed
    if is_compressed_dir(source):
        obj = load_compressed(source)
    else:
        from ..btf_addon.formats import open_btf
        obj = open_btf(source)
    fi.write_factor_images(obj, out)
    return out


def build_material(path, source, scene, name="BTF", max_lights=4, closure_views="stochastic"):
    """One material of reconstruction ``path`` ("osl" | "closures" | "realtime") for ``source``;
    ``closure_views``: how the closures path combines views ("stochastic" | "blend")."""
    from ..shaders import nodegroups
    if path == "closures":
        return nodegroups.build_closure_material(name, source, views=closure_views)
    if path == "realtime":
        return nodegroups.build_realtime_material(name, factor_dir_for(source), max_lights, scene)
    if path == "osl":
        from ..shaders import osl_material
        mat = osl_material.build_osl_material(name, factor_dir_for(source), scene)
        mat[nodegroups.PATH_PROP] = "osl"
        return mat
    raise BTFError(f"unknown reconstruction path {path!r} (osl, closures, realtime)")


def apply_btf_material(objects, path, source, scene, max_lights=4, name=None, closure_views="stochastic"):
    """Give every mesh in ``objects`` one new BTF material (replacing its first slot); returns the material.

    The material records its path in ``material["btf_path"]`` and its source in
    ``material["btf_source"]``; OSL needs Cycles' OSL shading system, which this switches on.
    """
    meshes = [o for o in objects if o.type == "MESH"]
    if not meshes:
        raise BTFError("no mesh object selected")
    for o in meshes:
        if not o.data.uv_layers:
            raise BTFError(f"object {o.name!r} has no UV map; the BTF is addressed by UV")
    source = os.path.abspath(bpy.path.abspath(os.fspath(source)))
    if not os.path.isdir(source):
        raise BTFError("BTF source folder not found", source)
    mat = build_material(path, source, scene, name or f"BTF {os.path.basename(source.rstrip(os.sep))}", max_lights,
                         closure_views)
    mat["btf_source"] = source
    if path == "osl":
        scene.cycles.shading_system = True
    for o in meshes:
        if o.material_slots:
            o.material_slots[0].material = mat
        else:
            o.data.materials.append(mat)
    return mat


def active_path(mat):
    """The reconstruction path of a material ("osl" | "closures" | "realtime"), or None."""
    return None if mat is None else mat.get("btf_path")


class BTF_OT_apply_material(bpy.types.Operator):
    """Create a BTF material (node group or OSL shader and its images) on the selected objects"""

    bl_idname = "btf.apply_material"
    bl_label = "Apply BTF Material"
    bl_options = {"REGISTER", "UNDO"}

    path: bpy.props.EnumProperty(name="Reconstruction", items=PATHS, default="CLOSURES")
    directory: bpy.props.StringProperty(
        name="BTF folder", subtype="DIR_PATH",
        description="A BTF, a compressed BTF, a factor-image folder or a closure-image folder")
    max_lights: bpy.props.IntProperty(name="Lights (real-time)", default=4, min=1, max=16)
    closure_views: bpy.props.EnumProperty(name="Views (native closures)", items=CLOSURE_VIEWS, default="STOCHASTIC")

    @classmethod
    def poll(cls, context):
        return any(o.type == "MESH" for o in context.selected_objects)

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        try:
            mat = apply_btf_material(context.selected_objects, PATH_VALUE[self.path], self.directory,
                                     context.scene, self.max_lights, closure_views=self.closure_views.lower())
        except BTFError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        if mat["btf_path"] != "osl" and getattr(context.scene.cycles, "shading_system", False):
            # OIIO MIP-filters every image node under OSL, so the groups' view-index lookups blend
            self.report({"WARNING"}, f"{mat.name}: Cycles' OSL shading system is on; node-group BTFs "
                                     "render exactly with SVM (Render Properties → Open Shading Language off)")
        self.report({"INFO"}, f"{mat.name}: {PATH_LABEL[mat['btf_path']]}")
        return {"FINISHED"}


classes = (BTF_OT_apply_material,)
register, unregister = bpy.utils.register_classes_factory(classes)
