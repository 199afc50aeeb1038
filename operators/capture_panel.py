"""Capture panel (3D view sidebar, tab "BTF Capture"): drive a rig from Blender.

Thin: the capture is :class:`btf_addon.capture.runner.CaptureJob` (a worker thread running the
same core as ``python -m btf_addon capture``). A ``bpy.app.timers`` callback copies its progress,
ETA, log and last frame into the UI. pyserial and OpenCV are imported only when a capture starts,
so registering stays fast. In background mode (``blender -b``, bpy as a module) the operator
runs the capture in the calling thread.
"""
from __future__ import annotations

import bpy

PREVIEW_IMAGE = "BTF Capture Preview"
_job = None          # the CaptureJob of this Blender session (one at a time)


def _settings(context):
    return context.scene.btf_capture


def eta_text(seconds):
    """'1:02:03' / '4:05' / '—' for the panel."""
    if seconds is None:
        return "—"
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


def _update_preview(frame):
    """The last frame (uint8 (H, W, 3), row 0 = top) into the preview image."""
    import numpy as np
    h, w = frame.shape[:2]
    img = bpy.data.images.get(PREVIEW_IMAGE)
    if img is None or tuple(img.size) != (w, h):
        if img is not None:
            bpy.data.images.remove(img)
        img = bpy.data.images.new(PREVIEW_IMAGE, w, h, alpha=False)
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = frame[::-1].astype(np.float32) / 255.0       # Blender's row 0 is the bottom
    img.pixels.foreach_set(rgba.ravel())
    img.update()
    return img


def _sync_ui(scene=None):
    """Copy the job's snapshot into the scene's capture properties (main thread)."""
    if _job is None:
        return None
    st = _job.snapshot()
    scenes = [scene] if scene is not None else list(bpy.data.scenes)
    for sc in scenes:
        s = sc.btf_capture
        s.status = st["status"]
        s.progress = (st["done"] / st["total"]) if st["total"] else 0.0
        s.done = st["done"]
        s.total = st["total"]
        s.eta = eta_text(st["eta_s"])
        s.log = "\n".join(st["log"])
        s.error = st["error"] or ""
    if st["preview"] is not None and st["preview_serial"] != getattr(_sync_ui, "_serial", -1):
        _update_preview(st["preview"])
        _sync_ui._serial = st["preview_serial"]
    return st


def _tick():
    st = _sync_ui()
    for win in getattr(bpy.context.window_manager, "windows", []):
        for area in win.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()
    return 0.25 if st is not None and st["status"] in ("running", "paused") else None


class BTF_PG_capture(bpy.types.PropertyGroup):
    port: bpy.props.StringProperty(name="Port", default="sim://grbl",
                                   description="Serial port, socket://HOST:PORT or sim://grbl?faults=…")
    plan: bpy.props.StringProperty(name="Plan", default="grid:5,5",
                                   description="bonn81 | dome[:FILE.lp] | array | custom:FILE | grid:NV,NL")
    rig: bpy.props.EnumProperty(
        name="Rig", default="gonio",
        items=[("gonio", "Gonioreflectometer (4 axes)", "GRBL X camera arm θ, Y turntable, Z light arm θ, A light azimuth"),
               ("grbl3", "3-axis GRBL, fixed camera", "GRBL X light arm θ, Y light azimuth, Z turntable; "
                "the camera fixed at the θ below (port sim://grbl3 for the simulator)")],
        description="Rig profile of the pose plans (bonn81, grid, custom); the dome and array plans bring their own")
    camera_theta: bpy.props.FloatProperty(name="Camera θ", default=0.0, min=0.0, max=85.0,
                                          description="3-axis rig: the fixed camera's angle from the normal (degrees)")
    camera: bpy.props.EnumProperty(name="Camera", items=[("sim", "Simulated", "The simulated rig's camera")])
    calibrate: bpy.props.BoolProperty(
        name="Calibration frames", default=True,
        description="Simulated gonioreflectometer: film the ChArUco board first (the lens calibration of the "
                    "session); off when the session will be postprocessed with a calibration folder")
    exposures: bpy.props.StringProperty(name="Exposures", default="0.25,1,4", description="Bracket, seconds")
    texels: bpy.props.IntProperty(name="Texels", default=64, min=8, max=4096)
    session: bpy.props.StringProperty(name="Session", subtype="DIR_PATH", default="//capture_session")
    resume: bpy.props.BoolProperty(name="Resume", default=False)
    status: bpy.props.StringProperty(default="idle")
    progress: bpy.props.FloatProperty(min=0.0, max=1.0, subtype="FACTOR")
    done: bpy.props.IntProperty()
    total: bpy.props.IntProperty()
    eta: bpy.props.StringProperty(default="—")
    log: bpy.props.StringProperty()
    error: bpy.props.StringProperty()


class BTF_OT_capture_start(bpy.types.Operator):
    bl_idname = "btf.capture_start"
    bl_label = "Start Capture"
    bl_description = "Capture (or resume) a BTF session on the rig"

    mode: bpy.props.EnumProperty(
        name="Mode", options={"SKIP_SAVE"},
        items=[("AUTO", "Auto", "A worker thread with a UI timer; in background mode, in this thread"),
               ("THREAD", "Thread", "A worker thread (the UI is updated by a timer)"),
               ("WAIT", "Wait", "Run in this thread until done")])

    def execute(self, context):
        global _job
        from ..btf_addon.capture.runner import CaptureJob
        from ..btf_addon.errors import BTFError
        if _job is not None and _job.running():
            self.report({"ERROR"}, "A capture is running already")
            return {"CANCELLED"}
        s = _settings(context)
        try:
            exposures = tuple(float(t) for t in s.exposures.split(","))
        except ValueError:
            self.report({"ERROR"}, f"Exposures must be seconds separated by commas, not {s.exposures!r}")
            return {"CANCELLED"}
        plan_kind = s.plan.partition(":")[0].lower()
        rig = None if plan_kind in ("dome", "array") else (
            f"grbl3:{s.camera_theta:g}" if s.rig == "grbl3" else s.rig)
        _job = CaptureJob(port=s.port, plan_spec=s.plan, out=bpy.path.abspath(s.session), camera=s.camera,
                          resume=s.resume, exposures=exposures, texels=s.texels, rig=rig, calibrate=s.calibrate)
        wait = self.mode == "WAIT" or (self.mode == "AUTO" and bpy.app.background)
        try:
            _job.start(wait=wait)
        except BTFError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        if wait:
            st = _sync_ui(context.scene)
            if st["status"] != "done":
                self.report({"ERROR"}, st["error"] or st["status"])
                return {"CANCELLED"}
            self.report({"INFO"}, f"Captured {st['done']} poses")
        else:
            bpy.app.timers.register(_tick, first_interval=0.25)
        return {"FINISHED"}


class _JobOperator:
    @classmethod
    def poll(cls, context):
        return _job is not None and _job.running()


class BTF_OT_capture_pause(_JobOperator, bpy.types.Operator):
    bl_idname = "btf.capture_pause"
    bl_label = "Pause"

    def execute(self, context):
        _job.pause()
        return {"FINISHED"}


class BTF_OT_capture_resume(_JobOperator, bpy.types.Operator):
    bl_idname = "btf.capture_resume"
    bl_label = "Resume"

    def execute(self, context):
        _job.resume()
        return {"FINISHED"}


class BTF_OT_capture_abort(_JobOperator, bpy.types.Operator):
    bl_idname = "btf.capture_abort"
    bl_label = "Abort"
    bl_description = "Stop now: Ctrl-X to the rig; the session can be resumed"

    def execute(self, context):
        _job.abort()
        return {"FINISHED"}


class BTF_PT_capture(bpy.types.Panel):
    bl_label = "BTF Capture"
    bl_idname = "BTF_PT_capture"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "BTF Capture"

    def draw(self, context):
        s = _settings(context)
        layout = self.layout
        col = layout.column()
        col.prop(s, "port")
        col.prop(s, "plan")
        col.prop(s, "rig")
        if s.rig == "grbl3":
            col.prop(s, "camera_theta")
        col.prop(s, "camera")
        if s.camera == "sim":
            col.prop(s, "calibrate")
        col.prop(s, "exposures")
        col.prop(s, "texels")
        col.prop(s, "session")
        col.prop(s, "resume")
        row = layout.row(align=True)
        row.operator("btf.capture_start", icon="PLAY")
        row.operator("btf.capture_pause", icon="PAUSE", text="")
        row.operator("btf.capture_resume", icon="FORWARD", text="")
        row.operator("btf.capture_abort", icon="CANCEL", text="")
        layout.prop(s, "progress", text=f"{s.done}/{s.total}  ETA {s.eta}  ({s.status})", slider=True)
        if s.error:
            layout.label(text=s.error[:120], icon="ERROR")
        img = bpy.data.images.get(PREVIEW_IMAGE)
        if img is not None:
            img.preview_ensure()
            layout.template_icon(icon_value=img.preview.icon_id, scale=8)
        box = layout.box()
        for line in s.log.splitlines()[-8:]:
            box.label(text=line[:90])


classes = (BTF_PG_capture, BTF_OT_capture_start, BTF_OT_capture_pause, BTF_OT_capture_resume,
           BTF_OT_capture_abort, BTF_PT_capture)


def register():
    for c in classes:
        bpy.utils.register_class(c)
    bpy.types.Scene.btf_capture = bpy.props.PointerProperty(type=BTF_PG_capture)


def unregister():
    global _job
    if _job is not None:
        _job.abort()
        _job.join(5.0)
        _job = None
    if bpy.app.timers.is_registered(_tick):
        bpy.app.timers.unregister(_tick)
    del bpy.types.Scene.btf_capture
    for c in reversed(classes):
        bpy.utils.unregister_class(c)
