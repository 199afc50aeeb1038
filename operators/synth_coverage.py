"""The "Synthesize BTF coverage" operator: a BTF material covers its objects without showing its tile grid.

Thin: the work is in :mod:`shaders.synth_job` (the module's docstring says the steps): for every selected
mesh object with a BTF material it synthesizes coverage from the BTF the material was made from, in a worker
process (``operators.worker``: progress bar, status text with ETA, Esc / Cancel leaves nothing written), and
then rebuilds the object's material on the main thread to read through the ID map (one undo step). In
background mode (``bpy.app.background``) the same jobs run synchronously
(:func:`shaders.synth_job.synthesize_coverage`).
"""
from __future__ import annotations

import bpy

from ..btf_addon.errors import BTFError
from ..shaders.synth_job import prepare_all, synthesize_coverage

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

    def _options(self):
        return dict(method=self.method.lower(), mode=self.mode.lower(), size=tuple(self.size),
                    tileable=self.tileable, texel_mm=self.texel_mm or None,
                    direction=tuple(self.direction) if self.use_direction else None, new_atlas=self.new_atlas,
                    seed=self.seed)

    def execute(self, context):
        if not bpy.app.background:
            try:
                plans = start_coverage_jobs(context.selected_objects, context.scene, **self._options())
            except BTFError as e:
                self.report({"ERROR"}, str(e))
                return {"CANCELLED"}
            self.report({"INFO"}, f"coverage of {', '.join(p.obj_name for p in plans)}: running in a worker "
                                  "process (status bar: progress, Cancel)")
            return {"FINISHED"}
        wm = context.window_manager
        wm.progress_begin(0.0, 100.0)
        try:
            done = synthesize_coverage(context.selected_objects, context.scene,
                                       progress=lambda f, text: wm.progress_update(100.0 * f), **self._options())
        except BTFError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        finally:
            wm.progress_end()
        for o, mat, cov, rep in done:
            self.report({"INFO"}, summary(o, mat, rep))
        return {"FINISHED"}


def summary(o, mat, rep):
    s = rep.get("seams") or {}
    extra = f", seam energy {s['energy']:.3g}" if s.get("energy") is not None else ""
    return f"{o.name}: {rep['method']} {rep['size'][0]}×{rep['size'][1]}{extra} -> {mat.name}"


def start_coverage_jobs(objects, scene, wait=False, **options):
    """The operator's UI path: every object's coverage job (``shaders.synth_job.prepare_all``) run one after
    the other through ``operators.worker.run`` (non-blocking unless ``wait``); each finished one rebuilds
    its object's material on the main thread and pushes an undo step. A cancelled or failed job ends the
    chain: its object and the ones after it keep their material, no coverage folder is written for them.
    Returns the prepared :class:`shaders.synth_job.CoverageJob` list."""
    from . import worker
    plans = prepare_all(objects, scene, **options)

    def run_from(k):
        if k >= len(plans):
            return
        plan = plans[k]

        def on_done(snap):
            o, mat, cov, rep = plan.finish(snap)
            worker._set_message("INFO", summary(o, mat, rep))
            try:
                bpy.ops.ed.undo_push(message=f"Synthesize BTF Coverage ({o.name})")
            except RuntimeError:
                pass
            run_from(k + 1)

        worker.run(plan.job, on_done, wait=wait)
    run_from(0)
    return plans


class BTF_OT_physical_scale(bpy.types.Operator):
    """Scale the selected objects' BTF UVs so the sample reads at its real size (its mm per texel over the
    mesh's measured UV-to-world scale)"""

    bl_idname = "btf.physical_scale"
    bl_label = "Physical Scale"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return any(o.type == "MESH" for o in context.selected_objects or [context.object] if o)

    def execute(self, context):
        from ..shaders.uv_scale import apply_physical_scale, material_texel_mm
        objs = list(context.selected_objects) or [context.object]
        try:
            done = apply_physical_scale(objs, context.scene)
        except BTFError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        for o, rep in done:
            t, n, origin = material_texel_mm(o.active_material)
            self.report({"INFO"}, f"{o.name}: {t:.4g} mm per texel ({origin}), {n} texels: "
                                  f"{rep:.4g} repeats per UV unit")
        return {"FINISHED"}


def _texel_mm_update(mat, context):
    from ..shaders.uv_scale import on_texel_mm_edit
    on_texel_mm_edit(mat, context)


classes = (BTF_OT_synthesize_coverage, BTF_OT_physical_scale)
_register, _unregister = bpy.utils.register_classes_factory(classes)


def register():
    _register()
    # the material's physical texel size (``shaders.uv_scale``): editable in the panel's Scale row
    bpy.types.Material.btf_texel_mm = bpy.props.FloatProperty(
        name="Texel (mm)", default=0.0, min=0.0, soft_max=10.0, precision=4, update=_texel_mm_update,
        description="Surface covered by one sample texel (from the file: a bake's texel_mm, a Bonn header's "
                    "ppmm; else a default); the objects' UVs are scaled to it")


def unregister():
    del bpy.types.Material.btf_texel_mm
    _unregister()
