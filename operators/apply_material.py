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


# a measured BTF has no factor images of its own: the real-time group (and OSL, when the raw table is too
# large) gets them from an FMF compression made beside it, as `compress --method fmf --components 8` would
REALTIME_FROM_MEASURED = {"method": "fmf", "components": 8}


def describe_source(source):
    """What a chosen folder is, read from its manifest only (cheap: the panel asks on every redraw).

    Returns ``{"kind": "factors" | "closure" | "compressed" | "measured", "method": str | None,
    "raw": bool}``; ``raw`` is a factor-image folder holding the raw table (set mode "pair").
    """
    from ..btf_addon.btf import read_manifest
    from ..btf_addon.compress import closurefit
    from ..btf_addon.compress.base import COMPRESSED_MANIFEST
    from ..btf_addon.render import factor_images as fi
    source = os.fspath(source)
    if os.path.isfile(os.path.join(source, fi.MANIFEST)):
        m, _ = read_manifest(source, fi.MANIFEST, "factor-image folder")
        model = m.get("model") if isinstance(m.get("model"), dict) else {}
        return {"kind": "factors", "method": m.get("method"), "raw": model.get("set_mode") == "pair"}
    if os.path.isfile(os.path.join(source, closurefit.CLOSURE_MANIFEST)):
        return {"kind": "closure", "method": "closure", "raw": False}
    if os.path.isfile(os.path.join(source, COMPRESSED_MANIFEST)):
        m, _ = read_manifest(source, COMPRESSED_MANIFEST, "compressed BTF container")
        return {"kind": "compressed", "method": m.get("method"), "raw": False}
    return {"kind": "measured", "method": None, "raw": False}


def unavailable_reason(path, info):
    """Why reconstruction ``path`` cannot be made from a source described by ``info`` (describe_source),
    or None when it can (directly, or from what is made beside the source)."""
    from ..btf_addon.render import factor_images as fi
    kind = info["kind"]
    if path == "closures":
        if kind == "factors":
            return "a factor-image folder holds no BTF to fit closures to: apply from the BTF or compressed BTF"
        return None
    # osl and realtime read factor images
    if kind == "closure":
        return "a closure-image folder holds only the closure fit: apply from the BTF it was fitted to"
    if kind == "compressed" and info["method"] not in fi.ADAPTERS and info["method"] != "raw":
        if path == "realtime":
            return f"method {info['method']!r} has no factor images for the real-time group (FMF, DFMF, PCMF, " \
                   "PVMF, tensor have)"
        return None                                   # OSL evaluates its decode as the raw table
    if path == "realtime" and kind == "factors" and info["raw"]:
        return "these factor images are the raw table, which the real-time group does not evaluate: apply " \
               "from the BTF or a compressed BTF"
    return None


def factor_dir_for(source, path="osl"):
    """A factor-image folder for ``source`` and reconstruction ``path`` ("osl" | "realtime"), checked
    against the sizes and checksums its factors.json records.

    A factor-image folder is used as it is. From a compressed BTF with a factor-image layout (FMF, DFMF,
    PVMF, PCMF, tensor, Bonn) its factors are written beside it (``<source>.factors``). From a measured
    BTF (or a model without a layout) OSL gets the raw table when it fits, and the real-time group (or
    OSL, for a large BTF) an FMF compression (``<source>.fmf8.factors``).
    """
    from ..btf_addon.render import factor_images as fi
    source = os.path.abspath(os.fspath(source))
    info = describe_source(source)
    reason = unavailable_reason(path, info)
    if reason:
        raise BTFError(reason, source)
    if info["kind"] == "factors":
        fi.check_factor_files(source)
        return source
    direct = info["kind"] == "compressed" and (info["method"] in fi.ADAPTERS or info["method"] == "raw")
    base = derived_base(source)
    # (folder, how to make it), first choice first
    if direct:
        plans = [(base + ".factors", "factors")]
    else:
        plans = ([(base + ".factors", "raw")] if path == "osl" else []) + [(base + ".fmf8.factors", "fmf")]
    obj = None
    for out, how in plans:
        if os.path.isfile(os.path.join(out, fi.MANIFEST)):
            try:
                fi.check_factor_files(out)
                return out
            except BTFError:
                pass        # made by us from the source and damaged since: made again
        if obj is None:
            from ..btf_addon.formats import open_btf
            obj = open_btf(source)
        if how == "factors":
            fi.write_factor_images(obj, out)
        elif how == "raw":
            try:
                fi.write_factor_images(obj, out, raw=True)
            except BTFError as e:
                if "tiny" not in str(e):
                    raise
                continue    # too large for the raw table: the FMF below
        else:
            from ..btf_addon.compress import encode, load_methods
            load_methods()
            params = dict(REALTIME_FROM_MEASURED)
            fi.write_factor_images(encode(obj, params.pop("method"), **params), out)
        return out
    raise BTFError("no factor images could be made", source)   # unreachable: the FMF plan always returns


def derived_base(source):
    """Where files made from ``source`` go, less their suffix (``.factors``, ``.closure``): beside it when its
    folder is writable, else in the add-on cache (``derived/<name>-<hash of the path>``) — never a failed
    write beside a read-only source (a mounted library, a shared drive)."""
    source = os.path.abspath(os.fspath(source)).rstrip(os.sep)
    if os.access(os.path.dirname(source), os.W_OK):
        return source
    import hashlib
    from .prefs import cache_dir
    key = hashlib.sha1(source.encode()).hexdigest()[:12]
    folder = os.path.join(cache_dir(), "derived")
    os.makedirs(folder, exist_ok=True)
    return os.path.join(folder, f"{os.path.basename(source)}-{key}")


def build_material(path, source, scene, name="BTF", max_lights=4, closure_views="stochastic"):
    """One material of reconstruction ``path`` ("osl" | "closures" | "realtime") for ``source``;
    ``closure_views``: how the closures path combines views ("stochastic" | "blend")."""
    from ..shaders import nodegroups
    if path == "closures":
        reason = unavailable_reason(path, describe_source(source))
        if reason:
            raise BTFError(reason, source)
        closure_dir = nodegroups.ensure_closure_dir(source, out_dir=derived_base(source) + ".closure")
        return nodegroups.build_closure_material(name, closure_dir, views=closure_views)
    if path == "realtime":
        return nodegroups.build_realtime_material(name, factor_dir_for(source, "realtime"), max_lights, scene)
    if path == "osl":
        from ..shaders import osl_material
        mat = osl_material.build_osl_material(name, factor_dir_for(source, "osl"), scene)
        mat[nodegroups.PATH_PROP] = "osl"
        return mat
    raise BTFError(f"unknown reconstruction path {path!r} (osl, closures, realtime)")


# the datablocks a material build creates: removed again when the build fails
_BUILT_COLLECTIONS = ("materials", "node_groups", "images", "texts")


def _snapshot():
    return {c: set(getattr(bpy.data, c)[:]) for c in _BUILT_COLLECTIONS}


def _remove_new(before):
    """Remove what was created since ``before`` (a failed build leaves no orphan material or group)."""
    for c in _BUILT_COLLECTIONS:
        coll = getattr(bpy.data, c)
        for block in [b for b in coll[:] if b not in before[c]]:
            coll.remove(block)


def apply_btf_material(objects, path, source, scene, max_lights=4, name=None, closure_views="stochastic"):
    """Give every mesh in ``objects`` one new BTF material (replacing its first slot); returns the material.

    The material records its path in ``material["btf_path"]`` and the folder the user chose in
    ``material["btf_source"]`` (the BTF or compressed BTF every path is made from); OSL needs Cycles'
    OSL shading system, which this switches on (:func:`assign`). On failure nothing is created or assigned.
    """
    if source is None or not os.fspath(source).strip():
        raise BTFError("choose a BTF: the BTF folder field is empty")
    meshes = [o for o in objects if o.type == "MESH"]
    if not meshes:
        raise BTFError("no mesh object selected")
    for o in meshes:
        if not o.data.uv_layers:
            raise BTFError(f"object {o.name!r} has no UV map; the BTF is addressed by UV")
    source = os.path.abspath(bpy.path.abspath(os.fspath(source)))
    if not os.path.isdir(source):
        raise BTFError("BTF source folder not found", source)
    before = _snapshot()
    try:
        mat = build_material(path, source, scene, name or f"BTF {os.path.basename(source.rstrip(os.sep))}",
                             max_lights, closure_views)
    except BaseException:
        _remove_new(before)
        raise
    mat["btf_source"] = source
    assign(meshes, mat, scene)
    return mat


# Blender has one shading system per scene: OSL on => every material of the scene runs under OSL, on
# Cycles CPU only. Under OSL, Cycles reads image *files* through OIIO, which MIP-filters even Closest
# lookups: the node groups' view-index and tile lookups blend (a realtime sphere: relative RMSE 0.0028
# -> 0.229 against the reference). Packed images go through Cycles' own image manager instead, exactly
# as under SVM (0.0028 again): so in an OSL scene the node-group BTF materials get their images packed.
NODE_GROUP_PATHS = ("realtime", "closures")


def _file_images(mat):
    from .collect import _trees
    return [n.image for t in _trees(mat) for n in t.nodes
            if n.bl_idname == "ShaderNodeTexImage" and n.image is not None and n.image.source == "FILE"]


def keep_node_groups_exact(scene):
    """Pack the images of the scene's node-group BTF materials when it renders with OSL (see above); returns
    the number of images packed now."""
    from .collect import scene_materials
    if not getattr(scene.cycles, "shading_system", False):
        return 0
    n = 0
    for mat in scene_materials(scene):
        if mat.get("btf_path") in NODE_GROUP_PATHS:
            for img in _file_images(mat):
                if not img.packed_file:
                    img.pack()
                    n += 1
    return n


def assign(objects, mat, scene):
    """Put ``mat`` in the first slot of every mesh in ``objects``; an OSL material switches the scene to OSL
    (Cycles needs it) and keeps the scene's node-group BTF materials exact under it (packed images).
    Returns the number of images packed."""
    for o in objects:
        if o.type != "MESH":
            continue
        if o.material_slots:
            o.material_slots[0].material = mat
        else:
            o.data.materials.append(mat)
    if mat.get("btf_path") == "osl":
        scene.cycles.shading_system = True
    return keep_node_groups_exact(scene)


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


def start_apply_job(context, path, source, max_lights=4, closure_views="stochastic"):
    """Run :func:`pending_work` in a worker (status bar progress, Cancel / Esc), then apply on the main thread;
    returns the job, or None when there is nothing to compute first."""
    from ..btf_addon import jobs
    from ..btf_addon import prepare as P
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
        worker._set_message("INFO", f"{mat.name}: {PATH_LABEL[path]}")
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
            mat = apply_btf_material(context.selected_objects, PATH_VALUE[self.path], self.directory,
                                     context.scene, self.max_lights, closure_views=self.closure_views.lower())
        except BTFError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        if mat["btf_path"] != "osl" and getattr(context.scene.cycles, "shading_system", False):
            self.report({"INFO"}, f"{mat.name}: the scene renders with OSL (Cycles CPU); its images are "
                                  "packed so the node group stays exact under it")
        self.report({"INFO"}, f"{mat.name}: {PATH_LABEL[mat['btf_path']]}")
        return {"FINISHED"}


classes = (BTF_OT_apply_material,)
register, unregister = bpy.utils.register_classes_factory(classes)
