"""Bake BTF (Object properties › BTF Bake): the active object as a periodic tile, baked by Cycles in a worker.

Thin: the bake is ``btf bake`` (:mod:`btf_addon.capture.bake`, Blender half ``shaders/bake_job.py``) in a
worker process watched by :mod:`.worker` — progress with ETA in the status bar and the panel, Esc or Cancel
stops it, the UI never waits. The worker renders a .blend, not this session: a saved, unmodified file is
baked as it is; otherwise a copy of the session is saved beside the output (``<out>.source.blend``), so
unsaved edits are baked too and the BTF's manifest names a scene that exists (``btf validate`` and
``btf report --validate`` render it again). A cancelled bake keeps its finished views in
``<out>.partial``: Bake again resumes there while the scene is unchanged. The result is a native BTF;
*Apply Baked BTF* imports it onto the selected meshes like File › Import › BTF.
"""
from __future__ import annotations

import os

import bpy

from ..btf_addon.errors import BTFError
from . import prefs

SAMPLINGS = (("UBO2003", "UBO2003 / Bonn 81 × 81", "The 81 directions of UBO2003 for views and lights"),
             ("UBO2014", "UBO2014 151 × 151", "The 151-direction dome of UBO2014"),
             ("GRID", "Spread", "NV views × NL lights spread evenly over the hemisphere"),
             ("PLAN", "Plan file", 'A JSON plan {"views": [[θ°, φ°], …], "lights": [[θ°, φ°], …]}'))
MODES = (("AUTO", "Auto", "A worker process with a UI timer; in background mode, wait for it"),
         ("ASYNC", "Worker + timer", "A worker process followed by a UI timer"),
         ("WAIT", "Wait", "Run the worker and wait for it"))
_jobs = {}            # scene name -> the running bake Job


def sampling_spec(s):
    """The ``--sampling`` value of the panel's settings ``s`` (a BTF_PG_bake)."""
    if s.sampling == "GRID":
        return f"grid:{s.grid_views},{s.grid_lights}"
    if s.sampling == "PLAN":
        if not s.plan_file:
            raise BTFError("choose a plan file (JSON) or another sampling")
        return bpy.path.abspath(s.plan_file)
    return s.sampling.lower()


def out_folder(s, obj_name, context=None):
    """Where the bake goes: the panel's folder, else ``//btf_bake/<object>`` beside a saved .blend, else the
    add-on cache's ``bakes/<object>``."""
    if s.out:
        return os.path.abspath(bpy.path.abspath(s.out))
    safe = bpy.path.clean_name(obj_name) or "tile"
    if bpy.data.filepath:
        return os.path.join(os.path.dirname(os.path.abspath(bpy.data.filepath)), "btf_bake", safe)
    return os.path.join(prefs.cache_dir(context), "bakes", safe)


def scene_file(out):
    """The .blend the worker bakes: this file when it is saved and unmodified, else a copy of the session
    saved as ``<out>.source.blend`` (kept as it is when its bytes are the same, so a rerun resumes)."""
    from ..btf_addon.capture.bake import file_digest
    if bpy.data.filepath and not bpy.data.is_dirty and os.path.isfile(bpy.data.filepath):
        return os.path.abspath(bpy.data.filepath)
    path = out.rstrip(os.sep) + ".source.blend"
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp.blend"
    bpy.ops.wm.save_as_mainfile(filepath=tmp, copy=True, check_existing=False, compress=False)
    if os.path.isfile(path) and file_digest(path) == file_digest(tmp):
        os.remove(tmp)
    else:
        os.replace(tmp, path)
    return path


def start_bake(context, obj, wait=None):
    """Bake ``obj`` with the scene's BTF bake settings in a worker; returns the Job (finished when ``wait``,
    None meaning: in background mode)."""
    from ..btf_addon.capture import bake as B
    from ..btf_addon.tasks import jobs
    from . import worker
    if obj is None or obj.type != "MESH":
        raise BTFError("the active object must be a mesh: the periodic tile to bake")
    scene = context.scene
    s = scene.btf_bake
    job = _jobs.get(scene.name)
    if job is not None and job.running():
        raise BTFError("a bake is running already (Cancel it first)")
    out = out_folder(s, obj.name, context)
    if os.path.exists(out) and not os.path.isdir(out):
        raise BTFError("output exists and is not a folder", out)
    spec = sampling_spec(s)
    B.parse_plan(spec)                      # a bad plan fails here, not in the worker
    blend = scene_file(out)
    args = [blend, "--object", obj.name, "--sampling", spec, "--texels", str(s.texels), "--samples", str(s.samples),
            "--bounces", str(s.bounces), "--out", out]
    argv = B.worker_argv(args, getattr(bpy.app, "binary_path", "") or None)
    job = jobs.Job(argv, None, label=f"Bake {obj.name}", env=B.worker_env(), stages={"bake": (0.0, 1.0)})
    _jobs[scene.name] = job
    scene_name = scene.name
    s.error = ""

    def on_done(snap):
        res = snap.get("result") or {}
        sc = bpy.data.scenes.get(scene_name)
        if sc is not None:
            sc.btf_bake.result = res.get("out", out)
        warn = res.get("warnings") or []
        worker._set_message("INFO", f"baked {obj.name}: {res.get('texels')}² × {res.get('n_views')}×"
                                    f"{res.get('n_lights')} in {snap.get('elapsed_s', 0.0):.0f} s → {res.get('out', out)}"
                                    + (f" ({len(warn)} warning(s): {warn[0]})" if warn else ""))

    wait = bpy.app.background if wait is None else wait
    snap = worker.run(job, on_done, wait=wait)
    if wait and snap["state"] != "done":
        s.error = str(snap.get("error") or snap["state"])[:500]
        raise BTFError(f"bake {snap['state']}: {snap.get('error') or 'the worker stopped'}")
    return job


class BTF_PG_bake(bpy.types.PropertyGroup):
    sampling: bpy.props.EnumProperty(name="Sampling", items=SAMPLINGS, default="UBO2003",
                                     description="The views and lights the tile is baked at")
    grid_views: bpy.props.IntProperty(name="Views", default=9, min=1, max=400)
    grid_lights: bpy.props.IntProperty(name="Lights", default=9, min=1, max=400)
    plan_file: bpy.props.StringProperty(name="Plan", subtype="FILE_PATH", default="")
    texels: bpy.props.IntProperty(name="Texels", default=32, min=1, max=1024,
                                  description="The BTF is N × N texels over the tile's period")
    samples: bpy.props.IntProperty(name="Samples", default=16, min=1, max=65536,
                                   description="Cycles samples per image (view, light)")
    bounces: bpy.props.IntProperty(name="Bounces", default=4, min=0, max=128,
                                   description="Cycles bounces: interreflection inside the structure")
    out: bpy.props.StringProperty(name="Output", subtype="DIR_PATH", default="",
                                  description="The BTF folder (empty: //btf_bake/<object> beside the saved "
                                              ".blend, else the add-on cache)")
    result: bpy.props.StringProperty(name="Baked BTF", subtype="DIR_PATH", default="")
    error: bpy.props.StringProperty(default="")


class BTF_OT_bake(bpy.types.Operator):
    """Bake the active object (one periodic tile) into a BTF with Cycles, in a worker process"""

    bl_idname = "btf.bake"
    bl_label = "Bake BTF"

    mode: bpy.props.EnumProperty(name="Run", items=MODES, default="AUTO", options={"HIDDEN", "SKIP_SAVE"})

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        return obj is not None and obj.type == "MESH"

    def execute(self, context):
        wait = {"AUTO": None, "ASYNC": False, "WAIT": True}[self.mode]
        try:
            job = start_bake(context, context.active_object, wait=wait)
        except BTFError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        if job.running():
            self.report({"INFO"}, f"{job.label}: running in a worker process (status bar: progress, Cancel)")
        else:
            self.report({"INFO"}, f"{job.label}: {context.scene.btf_bake.result}")
        return {"FINISHED"}


class BTF_OT_bake_apply(bpy.types.Operator):
    """Import the baked BTF as a material on the selected meshes (like File › Import › BTF)"""

    bl_idname = "btf.bake_apply"
    bl_label = "Apply Baked BTF"
    bl_options = {"REGISTER", "UNDO"}

    path: bpy.props.EnumProperty(name="Render path", default="DEFAULT",
                                 items=(("DEFAULT", "Default", "The preferences' default render path"),)
                                 + prefs.PATH_ITEMS)
    mode: bpy.props.EnumProperty(name="Run", items=MODES, default="AUTO", options={"HIDDEN", "SKIP_SAVE"})

    @classmethod
    def poll(cls, context):
        r = context.scene.btf_bake.result
        return bool(r) and os.path.isdir(bpy.path.abspath(r))

    def execute(self, context):
        from . import apply_material as AM
        from .import_btf import start_import
        source = os.path.abspath(bpy.path.abspath(context.scene.btf_bake.result))
        key = prefs.default("default_path", context) if self.path == "DEFAULT" else self.path
        wait = {"AUTO": None, "ASYNC": False, "WAIT": True}[self.mode]
        try:
            name = f"BTF {os.path.basename(source.rstrip(os.sep))}"
            mat, job = start_import(context, source, AM.PATH_VALUE[key], None, None, True, name=name, wait=wait)
        except BTFError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, mat.name if mat is not None else f"{job.label}: running in a worker process")
        return {"FINISHED"}


class BTF_PT_bake(bpy.types.Panel):
    """Object properties › BTF Bake"""

    bl_label = "BTF Bake"
    bl_idname = "BTF_PT_bake"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "object"
    bl_options = {"DEFAULT_CLOSED"}

    @classmethod
    def poll(cls, context):
        return context.active_object is not None and context.active_object.type == "MESH"

    def draw(self, context):
        from . import worker
        s = context.scene.btf_bake
        layout = self.layout
        col = layout.column()
        col.label(text="The object is one period: its XY bounding box", icon="INFO")
        col.prop(s, "sampling")
        if s.sampling == "GRID":
            row = col.row(align=True)
            row.prop(s, "grid_views")
            row.prop(s, "grid_lights")
        elif s.sampling == "PLAN":
            col.prop(s, "plan_file")
        col.prop(s, "texels")
        col.prop(s, "samples")
        col.prop(s, "bounces")
        col.prop(s, "out")
        if not s.out and context.active_object is not None:
            col.label(text=f"→ {out_folder(s, context.active_object.name, context)}")
        job = _jobs.get(context.scene.name)
        row = layout.row(align=True)
        row.operator(BTF_OT_bake.bl_idname, icon="RENDER_STILL")
        if job is not None and job.running():
            row.operator("btf.job_cancel", text="", icon="CANCEL")
            layout.label(text=worker.status_line(job.snapshot(), job.label), icon="TIME")
        elif job is not None and job.snapshot()["state"] in ("failed", "cancelled"):
            snap = job.snapshot()
            layout.label(text=f"{job.label}: {snap['state']}" + (f": {snap['error']}"[:120] if snap["error"] else "")
                         + (" (Bake again resumes the finished views)" if snap["state"] == "cancelled" else ""),
                         icon="ERROR" if snap["state"] == "failed" else "CANCEL")
        if s.error:
            layout.label(text=s.error[:120], icon="ERROR")
        if s.result:
            box = layout.box()
            box.label(text=s.result, icon="FILE_FOLDER")
            box.operator(BTF_OT_bake_apply.bl_idname, icon="MATERIAL")


classes = (BTF_PG_bake, BTF_OT_bake, BTF_OT_bake_apply, BTF_PT_bake)


def register():
    for c in classes:
        bpy.utils.register_class(c)
    bpy.types.Scene.btf_bake = bpy.props.PointerProperty(type=BTF_PG_bake)


def unregister():
    for job in _jobs.values():
        if job.running():
            job.cancel()
    _jobs.clear()
    del bpy.types.Scene.btf_bake
    for c in reversed(classes):
        bpy.utils.unregister_class(c)
