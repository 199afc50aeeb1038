"""Material properties › BTF: what the active material's factors are, which paths it can switch to (greyed out
with the reason), the scene's shading-system note, worker jobs (import, quick report) with Cancel, and the
error-vs-time plot of the last report in an Image Editor."""
from __future__ import annotations

import os

import bpy

from .apply_material import PATH_LABEL, PATH_VALUE, active_path, path_availability, shading_note

REPORT_IMAGE = "BTF report"


def cycles_warning(mat, scene):
    """What is wrong with rendering BTF material ``mat`` in ``scene``'s Cycles, or None."""
    from ..shaders.nodegroups import SVM_STACK_SAFE     # here, not at import: registering stays fast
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


def images_folder(mat):
    """The folder of images the material renders from (factor or closure images), or None."""
    for key in ("btf_import", "btf_factor_dir"):
        v = mat.get(key) if mat is not None else None
        if isinstance(v, str) and v:
            return os.path.abspath(bpy.path.abspath(v))
    return None


def factor_facts(mat):
    """``{"folder", "method", "params", "error_rel", "bytes", "encode_s"}`` of the material's current images:
    from ``import.json`` (written by Import BTF / ``btf prepare``), else the folder's factors.json or
    closure.json (no measured error there: None). Missing keys are None."""
    from ..btf_addon.workflow import prepare as P
    from ..btf_addon.data.btf import read_manifest
    from ..btf_addon.errors import BTFError
    folder = images_folder(mat)
    facts = {"folder": folder, "method": None, "params": {}, "error_rel": None, "bytes": None, "encode_s": None,
             "source": mat.get("btf_source") if mat is not None else None}
    if not folder or not os.path.isdir(folder):
        return facts
    summary = P.read_summary(folder)
    if summary:
        for k in ("method", "params", "error_rel", "bytes", "encode_s", "source"):
            if summary.get(k) is not None:
                facts[k] = summary[k]
        return facts
    for name in ("factors.json", "closure.json"):
        if os.path.isfile(os.path.join(folder, name)):
            try:
                m, _ = read_manifest(folder, name, "image folder")
            except BTFError:
                return facts
            facts["method"] = m.get("method") or ("closure" if name == "closure.json" else None)
            facts["params"] = m.get("params") if isinstance(m.get("params"), dict) else {}
            files = m.get("files") if isinstance(m.get("files"), dict) else {}
            facts["bytes"] = sum(int(r.get("bytes", 0)) for r in files.values() if isinstance(r, dict)) or None
            break
    return facts


def report_png(mat):
    """The error-vs-time plot of the material's last report (``btf report``'s report.png), or None."""
    cands = []
    if mat is not None and isinstance(mat.get("btf_report"), str):
        cands.append(os.path.join(bpy.path.abspath(mat["btf_report"]), "report.png"))
    folder = images_folder(mat)
    if folder:
        cands.append(os.path.join(folder, "report", "report.png"))
    return next((p for p in cands if os.path.isfile(p)), None)


def _params_text(params):
    keys = ("components", "clusters", "quant", "iterations")
    return ", ".join(f"{k} {params[k]}" for k in keys if k in params)


def show_image(context, path, name=REPORT_IMAGE):
    """Load ``path`` into the image datablock ``name`` (reloaded when it exists) and show it in an Image
    Editor: one of the window's, else a new window turned into one. Returns ``(image, shown, message)``:
    where it is shown, or — without a window (background mode, a script's context) — that it is loaded only."""
    img = bpy.data.images.get(name)
    if img is not None and os.path.abspath(bpy.path.abspath(img.filepath)) != os.path.abspath(path):
        bpy.data.images.remove(img)
        img = None
    if img is None:
        img = bpy.data.images.load(path, check_existing=False)
        img.name = name
    else:
        img.reload()
    area, where = image_editor_area(context)
    if area is not None:
        area.spaces.active.image = img
        area.tag_redraw()
    return img, area is not None, f"{img.name} ({img.size[0]}×{img.size[1]}): {where}"


def image_editor_area(context):
    """``(area, message)``: an Image Editor of the context's screen, else one in a new window; ``(None,
    why)`` where there is no window to open one from (Blender has no windows in background mode)."""
    screen = getattr(context, "screen", None)
    if screen is not None:
        area = next((a for a in screen.areas if a.type == "IMAGE_EDITOR"), None)
        if area is not None:
            return area, "shown in the Image Editor"
    if bpy.app.background or getattr(context, "window", None) is None:
        return None, ("loaded, not shown: no window here (background mode or a context without a window); "
                      "open it in an Image Editor")
    try:
        bpy.ops.wm.window_new()
        area = bpy.context.window_manager.windows[-1].screen.areas[0]
        area.type = "IMAGE_EDITOR"
    except (RuntimeError, IndexError, AttributeError) as e:
        return None, f"loaded, not shown: a new window could not be opened ({e}); open it in an Image Editor"
    return area, "shown in a new window"


class BTF_OT_show_report_plot(bpy.types.Operator):
    """Show the error-vs-time plot of the last compression report in an Image Editor"""

    bl_idname = "btf.show_report_plot"
    bl_label = "Show Report Plot"
    bl_options = {"REGISTER", "UNDO"}

    filepath: bpy.props.StringProperty(subtype="FILE_PATH", options={"SKIP_SAVE"})

    def execute(self, context):
        path = self.filepath or report_png(getattr(context.object, "active_material", None)
                                           if getattr(context, "object", None) else None)
        if not path or not os.path.isfile(bpy.path.abspath(path)):
            self.report({"ERROR"}, f"no report plot found{': ' + path if path else ''} (run a quick report first)")
            return {"CANCELLED"}
        try:
            _img, shown, where = show_image(context, bpy.path.abspath(path))
        except RuntimeError as e:               # not an image Blender can read
            self.report({"ERROR"}, f"{path}: {e}")
            return {"CANCELLED"}
        self.report({"INFO"} if shown else {"WARNING"}, where)
        return {"FINISHED"}


def start_quick_report(context, mat, wait=None, methods=None, max_pairs=None):
    """``btf report SOURCE --quick`` in a worker, into ``<images folder>/report``; on success the material
    records it (``btf_report``). ``methods``/``max_pairs``: instead of the quick set (``report --methods``,
    ``--max-pairs``). Returns the job."""
    from ..btf_addon.tasks import jobs
    from ..btf_addon.errors import BTFError
    from . import worker
    src = mat.get("btf_source")
    folder = images_folder(mat)
    if not src or not os.path.exists(src):
        raise BTFError("the material's BTF source is gone: nothing to report on", src)
    if not folder:
        raise BTFError("the material has no images folder to put the report in")
    out = os.path.join(folder, "report")
    argv = ["report", src, "--out", jobs.OUT_TOKEN] + (["--methods", methods] if methods else ["--quick"])
    if max_pairs:
        argv += ["--max-pairs", str(int(max_pairs))]
    job = jobs.Job(jobs.btf_argv(*argv), out, label=f"Report {mat.name}")
    mat_name = mat.name

    def on_done(snap):
        m = bpy.data.materials.get(mat_name)
        if m is not None:
            m["btf_report"] = out
        worker._set_message("INFO", f"report of {mat_name} -> {out}")

    worker.run(job, on_done, wait=bpy.app.background if wait is None else wait)
    return job


class BTF_OT_quick_report(bpy.types.Operator):
    """Compare compression methods on the material's BTF (quick report, in a worker process)"""

    bl_idname = "btf.quick_report"
    bl_label = "Quick Report"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        mat = getattr(getattr(context, "object", None), "active_material", None)
        return mat is not None and bool(mat.get("btf_source"))

    def execute(self, context):
        from ..btf_addon.errors import BTFError
        try:
            job = start_quick_report(context, context.object.active_material)
        except BTFError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"{job.label}: {job.snapshot()['state']}")
        return {"FINISHED"}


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
        from ..btf_addon.workflow.prepare import fmt_bytes
        from . import worker
        layout = self.layout
        mat = context.object.active_material
        path = active_path(mat)
        layout.operator("btf.import_btf", icon="IMPORT")
        if path is None:
            layout.label(text="Not a BTF material")
        else:
            layout.label(text=f"Active: {active_label(mat)}", icon="MATERIAL")
            facts = factor_facts(mat)
            col = layout.column(align=True)
            col.label(text=f"Source: {facts['source'] or '—'}")
            method = facts["method"] or "—"
            params = _params_text(facts["params"] or {})
            col.label(text=f"Method: {method}" + (f" ({params})" if params else ""))
            err = facts["error_rel"]
            # a fit error is a measurement, not a fault: INFO, and "not measured" is a normal state
            col.label(text=("Fit: not measured" if err is None else f"Fit: relative RMSE {err:.4f}"), icon="INFO")
            if facts["bytes"] is not None:
                col.label(text=f"Images: {fmt_bytes(facts['bytes'])}")
            # what the world light did with the scene's world (clamped, baked, approximated…): said, not hidden
            for note in str(mat.get("btf_world_notes", "") or "").splitlines()[:4]:
                col.label(text=note[:120], icon="WORLD")
            from ..shaders.guard import engine_summary, engine_warning
            col.label(text=engine_summary(mat), icon="SCENE")
            for warning in (cycles_warning(mat, context.scene), engine_warning(mat, context.scene)):
                if warning:
                    layout.label(text=warning[:160], icon="ERROR")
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
        note = shading_note(context.scene)
        if note and path is not None:
            layout.label(text=note, icon="INFO")
        if path is not None and mat.get("btf_source"):
            # physical scale (issue 22): mm per texel, editable, and the repeat on this object's UVs
            row = layout.row(align=True)
            row.prop(mat, "btf_texel_mm", text="Scale: mm/texel")
            rep = context.object.get("btf_uv_scale")
            row.label(text="×1 (not applied)" if rep is None else f"×{float(rep):.3g} per UV")
            row.operator("btf.physical_scale", text="", icon="FILE_REFRESH")
        if path is not None:
            row = layout.row(align=True)
            row.operator("btf.quick_report", icon="GRAPH")
            png = report_png(mat)
            sub = row.row(align=True)
            sub.enabled = png is not None
            op = sub.operator("btf.show_report_plot", icon="IMAGE_DATA")
            op.filepath = png or ""
        for job in worker.running_jobs():
            row = layout.row(align=True)
            snap = job.snapshot()
            row.label(text=worker.status_line(snap, job.label), icon="TIME")
            row.operator("btf.job_cancel", text="", icon="CANCEL")
        if worker.last_message["text"]:
            layout.label(text=worker.last_message["text"][:160],
                         icon="ERROR" if worker.last_message["level"] == "ERROR" else "INFO")


classes = (BTF_OT_show_report_plot, BTF_OT_quick_report, BTF_PT_material)
register, unregister = bpy.utils.register_classes_factory(classes)
