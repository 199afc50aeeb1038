"""Material properties panel: which BTF reconstruction path the active material uses, and a switch."""
from __future__ import annotations

import bpy

from ..shaders.nodegroups import SVM_STACK_SAFE
from .apply_material import PATH_LABEL, PATH_VALUE, active_path, path_availability


def cycles_warning(mat, scene):
    """What is wrong with rendering BTF material ``mat`` in ``scene``'s Cycles, or None."""
    if active_path(mat) == "realtime" and scene.render.engine == "CYCLES" and \
            mat.get("btf_svm_stack_estimate", 0) > SVM_STACK_SAFE:
        # built for EEVEE, then the scene switched to Cycles: say so before it renders black
        return "Too large for Cycles' shader stack: renders black in Cycles (use OSL)"
    return None


def active_label(mat):
    """The panel's name for the reconstruction a BTF material uses ("Native closures (stochastic views)", …)."""
    path = active_path(mat)
    label = PATH_LABEL.get(path, path)
    if path == "closures" and mat.get("btf_closure_views"):
        label += f" ({mat['btf_closure_views']} views)"
    return label


class BTF_PT_material(bpy.types.Panel):
    bl_label = "BTF"
    bl_idname = "BTF_PT_material"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "material"

    @classmethod
    def poll(cls, context):
        return context.object is not None and context.object.type == "MESH"

    def draw(self, context):
        layout = self.layout
        mat = context.object.active_material
        path = active_path(mat)
        if path is None:
            layout.label(text="Not a BTF material")
        else:
            layout.label(text=f"Active: {active_label(mat)}", icon="MATERIAL")
            layout.label(text=mat.get("btf_source", ""))
            warning = cycles_warning(mat, context.scene)
            if warning:
                layout.label(text=warning, icon="ERROR")
        row = layout.row(align=True)
        has_source = mat is not None and "btf_source" in mat
        if has_source:
            row.operator_context = "EXEC_DEFAULT"    # switching keeps the source: no file browser
        reasons = path_availability(mat)
        for key, value in PATH_VALUE.items():
            cell = row.row(align=True)
            cell.enabled = reasons[value] is None    # greyed out, with the reason below
            op = cell.operator("btf.apply_material", text=PATH_LABEL[value], depress=(value == path))
            op.path = key
            if has_source:
                op.directory = mat["btf_source"]
        for value, reason in reasons.items():
            if reason:
                layout.label(text=f"{PATH_LABEL[value]}: {reason}", icon="INFO")


classes = (BTF_PT_material,)
register, unregister = bpy.utils.register_classes_factory(classes)
