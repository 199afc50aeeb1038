"""The "Synthesize BTF coverage" operator: a BTF material covers its objects without showing its tile grid.

Thin: the work is in :func:`shaders.synth_job.synthesize_coverage` (plain function, callable from scripts
and tests; the module's docstring says the steps): for every selected mesh object with a BTF material it
synthesizes coverage from the BTF the material was made from and rebuilds the object's material to read
through the ID map (undoable).
"""
from __future__ import annotations

import bpy

from ..btf_addon.errors import BTFError
from ..shaders.synth_job import synthesize_coverage

METHODS = (
    ("QUILT", "Quilting", "Efros–Freeman patches with the minimum-error cut (fast, coherent)"),
    ("PIXEL", "Pixel", "Wei–Levoy multi-resolution neighbourhoods with k-coherence (slower)"),
    ("WANG", "Wang tiles", "16 quilted Wang tiles"),
    ("TILE", "Tiling", "The sample repeated (the baseline)"),
)
MODES = (
    ("ATLAS", "Per chart", "Cover the object's UV charts one by one (its UV map, or a new xatlas atlas), at "
                           "the texel density, oriented along the direction"),
    ("SQUARE", "Square", "One W × H map (optionally tileable) that the object's own UVs repeat"),
)


class BTF_OT_synthesize_coverage(bpy.types.Operator):
    """Synthesize BTF coverage (an ID map) over the selected objects' UV charts and update their BTF materials"""

    bl_idname = "btf.synthesize_coverage"
    bl_label = "Synthesize BTF Coverage"
    bl_options = {"REGISTER", "UNDO"}

    method: bpy.props.EnumProperty(name="Method", items=METHODS, default="QUILT")
    mode: bpy.props.EnumProperty(name="Layout", items=MODES, default="ATLAS")
    size: bpy.props.IntVectorProperty(name="Size", size=2, default=(256, 256), min=8, max=8192,
                                      description="Square: the map's texels; per chart without a texel size: "
                                                  "the atlas image")
    tileable: bpy.props.BoolProperty(name="Tileable", default=False, description="Square: seamless when repeated")
    texel_mm: bpy.props.FloatProperty(name="Texel size (mm)", default=0.0, min=0.0, soft_max=10.0,
                                      description="Surface covered by one sample texel; 0: the sample's "
                                                  "recorded size, else the atlas Size")
    use_direction: bpy.props.BoolProperty(name="Orient", default=False,
                                          description="The sample's x axis follows a world direction (else the "
                                                      "UV u axis)")
    direction: bpy.props.FloatVectorProperty(name="Direction", size=3, default=(1.0, 0.0, 0.0))
    new_atlas: bpy.props.BoolProperty(name="New atlas", default=False,
                                      description="Make a new xatlas atlas even when the object has a UV map")
    seed: bpy.props.IntProperty(name="Seed", default=0, min=0)

    @classmethod
    def poll(cls, context):
        return any(o.type == "MESH" for o in context.selected_objects)

    def execute(self, context):
        wm = context.window_manager
        wm.progress_begin(0.0, 100.0)
        try:
            done = synthesize_coverage(
                context.selected_objects, context.scene, method=self.method.lower(), mode=self.mode.lower(),
                size=tuple(self.size), tileable=self.tileable, texel_mm=self.texel_mm or None,
                direction=tuple(self.direction) if self.use_direction else None, new_atlas=self.new_atlas,
                seed=self.seed, progress=lambda f, text: wm.progress_update(100.0 * f))
        except BTFError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        finally:
            wm.progress_end()
        for o, mat, cov, rep in done:
            s = rep.get("seams") or {}
            extra = f", seam energy {s['energy']:.3g}" if s.get("energy") is not None else ""
            self.report({"INFO"}, f"{o.name}: {rep['method']} {rep['size'][0]}×{rep['size'][1]}{extra} -> {mat.name}")
        return {"FINISHED"}


classes = (BTF_OT_synthesize_coverage,)
register, unregister = bpy.utils.register_classes_factory(classes)
