"""The "Apply BTF material" operator: material + node group or OSL shader + images on the selected objects.

Thin: the work is in ``shaders/materials.py`` (:func:`apply_btf_material` here passes the add-on's cache
preference to it; plain functions, callable from scripts and tests).
"""
from __future__ import annotations

import os

import bpy

from ..btf_addon.errors import BTFError
from ..shaders import materials as M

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
    ("VALUES", "Blend values", "The 3 views' closures mixed by their weights: noise-free at any sample count and "
                               "the BTF's own view interpolation, 3 views' closures' cost (EEVEE viewport)"),
    ("BLEND", "Blend parameters", "The 3 views' parameters blended into one closure pair: noise-free, 3 views' "
                                  "fetches, an approximation between views"),
)
PATH_LABEL = {PATH_VALUE[k]: label for k, label, _ in PATHS}


# the material-building logic lives in shaders/materials.py (below the operators); these names stay here for
# the operators, panel and scripts that use them, with the add-on's cache preference filled in
REALTIME_FROM_MEASURED = M.REALTIME_FROM_MEASURED
NODE_GROUP_PATHS = M.NODE_GROUP_PATHS
describe_source = M.describe_source
unavailable_reason = M.unavailable_reason
keep_node_groups_exact = M.keep_node_groups_exact
assign = M.assign
_snapshot = M.snapshot_datablocks
_remove_new = M.remove_new_datablocks
_file_images = M.file_images


def _cache_dir():
    from .prefs import cache_dir
    return cache_dir()


def derived_base(source):
    """``shaders.materials.derived_base`` with the add-on's cache folder (preference) for read-only sources."""
    return M.derived_base(source, _cache_dir)


def factor_dir_for(source, path="osl"):
    """``shaders.materials.factor_dir_for`` with the add-on's cache folder."""
    return M.factor_dir_for(source, path, _cache_dir)


def build_material(path, source, scene, name="BTF", max_lights=4, closure_views="stochastic", light_kinds=None):
    """``shaders.materials.build_material`` with the add-on's cache folder."""
    return M.build_material(path, source, scene, name, max_lights, closure_views, cache_dir=_cache_dir,
                            light_kinds=light_kinds)


def apply_btf_material(objects, path, source, scene, max_lights=4, name=None, closure_views="stochastic",
                       light_kinds=None, shadows=True, eevee=True):
    """``shaders.materials.apply_btf_material`` with the add-on's cache folder."""
    return M.apply_btf_material(objects, path, source, scene, max_lights, name, closure_views,
                                cache_dir=_cache_dir, light_kinds=light_kinds, shadows=shadows, eevee=eevee)


def shading_note(scene):
    """What the scene's shading system costs its BTF materials (the panel's note), or None."""
    if not getattr(scene.cycles, "shading_system", False):
        return None
    return "OSL is on for this scene: every material renders under OSL, Cycles CPU only (slower); " \
           "node-group BTF images are packed so they stay exact"


def pending_work(path, source):
    """``(folder, btf prepare arguments)`` for what applying ``path`` from ``source`` computes before it can
    build (a closure fit, an FMF compression, factor images), or None when that exists already, the source
    is used as it is, the apply refuses it anyway, or it cannot be planned from the header alone (the raw
    table of an image folder: made in place as before). The operator runs it in a worker process, into the
    very folder :func:`factor_dir_for` / ``ensure_closure_dir`` then find."""
    from ..btf_addon.compress import closurefit
    from ..btf_addon.render import factor_images as fi
    source = os.path.abspath(os.fspath(source))
    if not os.path.isdir(source):
        return None
    try:
        info = describe_source(source)
    except BTFError:
        return None
    if unavailable_reason(path, info) or info["kind"] in ("factors", "closure"):
        return None
    base = derived_base(source)
    if path == "closures":
        out = base + ".closure"
        return None if os.path.isfile(os.path.join(out, closurefit.CLOSURE_MANIFEST)) else (out, ["--path", "closures"])
    direct = info["kind"] == "compressed" and (info["method"] in fi.ADAPTERS or info["method"] == "raw")
    if direct:
        plan = (base + ".factors", ["--path", path] + (["--method", "raw"] if info["method"] == "raw" else []))
    elif path == "osl":
        d = describe(source)
        if d is None or "views" not in d:
            return None
        need = d["views"] * d["lights"] * d["width"] * d["height"] * d["channels"] * 4
        if need <= fi.RAW_MAX_BYTES:
            plan = (base + ".factors", ["--path", "osl", "--method", "raw"])
        else:
            plan = (base + ".fmf8.factors", ["--path", "osl", "--method", "fmf", "--components",
                                             str(REALTIME_FROM_MEASURED["components"])])
    else:
        plan = (base + ".fmf8.factors", ["--path", path, "--method", "fmf", "--components",
                                         str(REALTIME_FROM_MEASURED["components"])])
    return None if os.path.isfile(os.path.join(plan[0], fi.MANIFEST)) else plan


def apply_in_this_process(objects, path, source, scene, max_lights=4, closure_views="stochastic", stream=None):
    """:func:`apply_btf_material` here, not in a worker (background mode, ``mode="SYNC"``), with what the
    UI's status bar shows printed instead: every pass of a fit or compression (closure fit, FMF, the
    error measurement) a line with its progress and ETA at the start and every 2 s, on ``stream``
    (stderr), and a line per stage."""
    import sys
    import time
    from ..btf_addon.tasks import progress
    stream = sys.stderr if stream is None else stream
    t0 = time.perf_counter()
    try:
        work = pending_work(path, source)
    except (BTFError, OSError):
        work = None                      # the apply itself names the problem
    if work is not None:
        print(f"BTF apply ({PATH_LABEL[path]}): {source} needs a fit or compression first; progress follows",
              file=stream, flush=True)
    with progress.reporting(f"BTF apply ({PATH_LABEL[path]})", stream=stream):
        mat = apply_btf_material(objects, path, source, scene, max_lights, closure_views=closure_views)
    print(f"BTF apply ({PATH_LABEL[path]}): {mat.name} done in {progress.fmt_seconds(time.perf_counter() - t0)}",
          file=stream, flush=True)
    return mat


def start_apply_job(context, path, source, max_lights=4, closure_views="stochastic"):
    """Run :func:`pending_work` in a worker (status bar progress, Cancel / Esc), then apply on the main thread;
    returns the job, or None when there is nothing to compute first."""
    from ..btf_addon.tasks import jobs
    from ..btf_addon.workflow import prepare as P
    from . import worker
    from .prefs import workers
    source = os.path.abspath(bpy.path.abspath(os.fspath(source)))
    work = pending_work(path, source)
    if work is None:
        return None
    out, args = work
    if path == "closures" and workers(context):
        args = args + ["--workers", str(workers(context))]
    job = jobs.Job(jobs.btf_argv("prepare", source, *args, "--out", jobs.OUT_TOKEN, "--progress-json"), out,
                   label=f"{PATH_LABEL[path]} from {os.path.basename(source)}", stages=P.STAGES)
    names = [o.name for o in context.selected_objects if o.type == "MESH"]
    scene_name = context.scene.name

    def on_done(snap):
        objs = [bpy.data.objects[n] for n in names if n in bpy.data.objects]
        scene = bpy.data.scenes.get(scene_name) or bpy.context.scene
        mat = apply_btf_material(objs, path, source, scene, max_lights, closure_views=closure_views)
        from ..shaders.guard import engine_warning
        warning = engine_warning(mat, scene)
        worker._set_message("WARNING" if warning else "INFO", f"{mat.name}: {PATH_LABEL[path]}"
                            + (f": {warning}" if warning else ""))
        try:
            bpy.ops.ed.undo_push(message=f"Apply {mat.name}")
        except RuntimeError:
            pass

    worker.run(job, on_done)
    return job


def path_availability(mat):
    """``{path: None | reason}`` for the panel's path buttons: which paths the material's recorded source
    can give (None) and why not the others. A material without a source: every path needs one chosen."""
    src = None if mat is None else mat.get("btf_source")
    if not src:
        return {p: None for p in PATH_VALUE.values()}
    if not os.path.isdir(src):
        return {p: "the source folder is gone" for p in PATH_VALUE.values()}
    try:
        info = describe_source(src)
    except BTFError as e:
        return {p: str(e) for p in PATH_VALUE.values()}
    return {p: unavailable_reason(p, info) for p in PATH_VALUE.values()}


def active_path(mat):
    """The reconstruction path of a material ("osl" | "closures" | "realtime"), or None."""
    return None if mat is None else mat.get("btf_path")


_describe_cache = {}


def describe(source):
    """``{"views", "lights", "width", "height", "channels", "method", "kind"}`` of a source whose header is
    cheap to read (native and compressed containers, Bonn files, factor/closure folders), else None (an
    image folder is read in full: the estimate waits for the import). Cached by path and mtime: the
    dialog asks on every redraw."""
    try:
        st = os.stat(source)
    except OSError:
        return None
    key = (source, st.st_mtime_ns, st.st_size)
    if key in _describe_cache:
        return _describe_cache[key]
    info = None
    try:
        kind = describe_source(source)["kind"] if os.path.isdir(source) else "measured"
        cheap = (os.path.isdir(source) and (kind in ("compressed", "factors", "closure")
                                            or os.path.isfile(os.path.join(source, "btf.json")))) or \
            source.lower().endswith(".btf")
        if kind in ("factors", "closure"):
            info = {"kind": kind, "method": describe_source(source)["method"]}
        elif cheap:
            from ..btf_addon.formats import open_btf
            obj = open_btf(source)
            info = {"kind": "compressed" if obj.method else "measured", "method": obj.method,
                    "views": obj.n_views, "lights": obj.n_lights, "width": obj.width, "height": obj.height,
                    "channels": obj.n_channels}
    except (BTFError, OSError, ValueError):
        info = None
    _describe_cache.clear() if len(_describe_cache) > 64 else None
    _describe_cache[key] = info
    return info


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
    mode: bpy.props.EnumProperty(
        name="Run", options={"HIDDEN", "SKIP_SAVE"},
        items=(("AUTO", "Auto", "Fits and compressions in a worker process; in background mode, in this one"),
               ("ASYNC", "Worker", "Fits and compressions in a worker process followed by a UI timer"),
               ("WAIT", "Here", "Everything in this process, now")))

    @classmethod
    def poll(cls, context):
        return any(o.type == "MESH" for o in context.selected_objects)

    @classmethod
    def description(cls, context, properties):
        """The path's tooltip; on a greyed-out panel button it says why the material's source cannot give it."""
        text = next(d for k, _, d in PATHS if k == properties.path)
        obj = getattr(context, "object", None)
        reason = path_availability(getattr(obj, "active_material", None)).get(PATH_VALUE[properties.path])
        return f"{text}.\nNot available: {reason}" if reason else text

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        if self.mode == "ASYNC" or (self.mode == "AUTO" and not bpy.app.background):
            # a closure fit or a compression would freeze the UI for minutes: the worker does it first
            if not any(o.type == "MESH" for o in context.selected_objects):
                self.report({"ERROR"}, "no mesh object selected")
                return {"CANCELLED"}
            try:
                job = start_apply_job(context, PATH_VALUE[self.path], self.directory, self.max_lights,
                                      self.closure_views.lower()) if self.directory.strip() else None
            except BTFError as e:
                self.report({"ERROR"}, str(e))
                return {"CANCELLED"}
            if job is not None:
                self.report({"INFO"}, f"{job.label}: running in a worker process (status bar: progress, Cancel)")
                return {"FINISHED"}
        try:
            mat = apply_in_this_process(context.selected_objects, PATH_VALUE[self.path], self.directory,
                                        context.scene, self.max_lights, self.closure_views.lower())
        except BTFError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        if mat["btf_path"] != "osl" and getattr(context.scene.cycles, "shading_system", False):
            self.report({"INFO"}, f"{mat.name}: the scene renders with OSL (Cycles CPU); its images are "
                                  "packed so the node group stays exact under it")
        from ..shaders.guard import engine_summary, engine_warning
        self.report({"INFO"}, f"{mat.name}: {PATH_LABEL[mat['btf_path']]} ({engine_summary(mat)})")
        warning = engine_warning(mat, context.scene)
        if warning:
            self.report({"WARNING"}, f"{mat.name}: {warning}")
        return {"FINISHED"}


classes = (BTF_OT_apply_material,)
register, unregister = bpy.utils.register_classes_factory(classes)
