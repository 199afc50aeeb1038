"""``btf batch JOB.json``: product-shot batches — N BTF materials, a shot set, one PNG per shot, a contact sheet.

This module is the pure half (no bpy): the job schema and its validation, the
summary ``batch.json``, the contact sheet (numpy + OpenCV) and the command. The
Blender half is ``shaders/batch_job.py``; like ``btf render`` it runs in a child
Python with bpy from PyPI outside Blender (``python -m btf_addon batch``) and
in-process inside Blender (``blender -b [scene.blend] -c btf batch JOB.json``).

Job file (JSON object; relative paths are relative to the job file)::

    {
      "scene": "product.blend",          # optional; default: the product scene (below), or inside
                                         # Blender the open .blend when it has one
      "out": "shots",                    # optional; default "<job name>_out" beside the job
      "mode": "variants",                # "variants": each material alone on its objects, one row of
                                         # shots per material; "together": all applied, one row
      "materials": [                     # at least one
        {"name": "wool",                 # required, unique; letters, digits, . _ - (file names)
         "source": "wool_btf",           # a BTF / compressed BTF / Bonn .btf / zip …, or instead
         "factors": "wool.factors",      #   an existing factor-image folder (not with "source")
         "method": "fmf",                # optional: compress the source first with these params
         "params": {"components": 8},
         "path": "osl",                  # osl (default) | realtime | closures
         "objects": ["Cushion"]}         # optional; default: the product (built-in scene) or the
      ],                                 #   objects whose material is named "BTF" (a .blend)
      "shots": [                         # optional cameras; default: the .blend's cameras, or
        {"name": "front", "camera": "orbit:70,-90,3"},     # three orbit cameras on the product
        {"name": "cam2", "object": "Camera.001"}],         # (a camera object of the .blend)
      "turntable": {"frames": 8,         # optional: N frames rotating the material's objects about
                    "camera": "orbit:65,-90,3.2",          # the world Z axis through "pivot"
                    "pivot": [0, 0, 0]},
      "resolution": [160, 120],          # default 160 × 120
      "samples": 16,                     # Cycles samples per pixel (default 16)
      "denoise": false,                  # OpenImageDenoise on the shots (default off)
      "sun": "sun:50,-35,3",             # built-in scene only: its sun (a --light sun spec)
      "world_color": [0.45, 0.55, 0.7],  # built-in scene only: world background colour
      "world_strength": 0.5,
      "pack": true,                      # default: pack each material for these shots first
      "pack_budget": 0.01                # its component error budget (relative RMSE; 0 = keep all;
                                         #   default btf_addon.workflow.pack.DEFAULT_ERROR_BUDGET)
    }

Packing (``btf_addon/workflow/pack.py``, issue 11 §4; off with ``"pack": false`` or ``btf batch --no-pack``):
before its shots, each osl / realtime material is analysed from exactly the job's shots (turntable
turns included) and re-built on a packed factor folder ``<out>/packed/<material>/`` that leaves out the
view directions, MIP levels and components those shots do not need (``pack.json`` there: bytes before
and after, the render error measured with the reference renderer on the shots' own cameras). The
summary's material entry carries ``pack`` (those figures) or ``pack_error`` (the shots then use the
full folder).

The built-in product scene is a cushion (a rounded, pillowed box, UVs in a
few tiles) on a grey floor, lit by a sun and a plain-colour world.

Outputs in ``out``: ``<material>/<shot>.png`` (8-bit sRGB, AgX view
transform), ``contact_sheet.png`` (one row per material in variants mode,
failed shots as dark tiles marked FAILED) and ``batch.json``::

    {"job": …, "ok": bool, "n_failed": int, "contact_sheet": path,
     "materials": [{"name", "status": "ok" | "failed", "error", "path", "factors", "prepare_s",
                    "pack": {…} | None, "pack_error": str | None}],
     "shots": [{"material", "shot", "png", "status": "ok" | "failed" | "skipped", "error", "render_s"}]}

One failing material or shot does not stop the others. Exit code: 0 when
every material and shot succeeded, 1 when some failed, 2 for a bad job file.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys

from ..errors import BTFError

SUMMARY_NAME = "batch.json"
CONTACT_SHEET_NAME = "contact_sheet.png"
PROGRESS_MARKER = "[batch] "
PATHS = ("osl", "realtime", "closures")
MODES = ("variants", "together")
DEFAULT_RESOLUTION = (160, 120)
DEFAULT_SAMPLES = 16
# three views of a product at the origin: front, three-quarter, high
DEFAULT_SHOTS = (("front", "orbit:72,-90,2.7"), ("three_quarter", "orbit:62,-50,2.7"), ("top", "orbit:35,-120,2.9"))
DEFAULT_SUN = "sun:50,-35,3"
DEFAULT_WORLD = ((0.45, 0.55, 0.7), 0.5)
MAX_TURNTABLE_FRAMES = 720
MAX_SHOTS = 1000
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
_JOB_KEYS = {"scene", "out", "mode", "materials", "shots", "turntable", "resolution", "samples", "denoise", "sun",
             "world_color", "world_strength", "pack", "pack_budget"}
_MATERIAL_KEYS = {"name", "source", "factors", "method", "params", "path", "objects"}
_SHOT_KEYS = {"name", "camera", "object"}
_TURNTABLE_KEYS = {"frames", "camera", "pivot"}
MAX_JOB_BYTES = 4 << 20


def _check_keys(d, allowed, what, path):
    if not isinstance(d, dict):
        raise BTFError(f"{what} must be a JSON object, got {type(d).__name__}", path)
    extra = sorted(set(d) - allowed)
    if extra:
        raise BTFError(f"{what}: unknown key(s) {', '.join(map(repr, extra))} (allowed: {', '.join(sorted(allowed))})",
                       path)


def _number_list(v, n, what, path, lo=0.0, hi=float("inf")):
    if (not isinstance(v, list) or len(v) != n
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
            or not all(lo <= x <= hi for x in v)):
        raise BTFError(f"{what} must be a list of {n} numbers in [{lo}, {hi}], got {v!r}", path)
    return [float(x) for x in v]


def _int(v, what, path, lo, hi):
    if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
        raise BTFError(f"{what} must be an integer in {lo}..{hi}, got {v!r}", path)
    return v


def load_job(job_path, scene_override=None, pack=None):
    """Read and validate a job file; returns the normalised job dict (absolute paths, defaults filled).

    Raises one BTFError naming the job file for any problem; nothing is written.
    """
    from ..render.specs import parse_camera, parse_light
    from ..fileio.safeio import read_regular
    job_path = os.path.abspath(os.fspath(job_path))
    raw = read_regular(job_path, MAX_JOB_BYTES, "batch job file")
    try:
        job = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        raise BTFError(f"not a JSON job file ({e})", job_path) from None
    _check_keys(job, _JOB_KEYS, "the job", job_path)
    base = os.path.dirname(job_path)

    def rel(p, what):
        if not isinstance(p, str) or not p.strip():
            raise BTFError(f"{what} must be a non-empty path string, got {p!r}", job_path)
        return os.path.normpath(os.path.join(base, os.path.expanduser(p)))

    out = {"job": job_path}
    scene = scene_override if scene_override is not None else job.get("scene")
    if scene is not None:
        scene = rel(scene, "scene") if scene_override is None else os.path.abspath(scene)
        if not scene.endswith(".blend"):
            raise BTFError(f"scene {scene!r} is not a .blend file", job_path)
        if not os.path.isfile(scene):
            raise BTFError(f"scene file {scene!r} not found", job_path)
    out["scene"] = scene
    out["out"] = rel(job["out"], "out") if "out" in job else \
        os.path.join(base, os.path.splitext(os.path.basename(job_path))[0] + "_out")
    out["mode"] = job.get("mode", "variants")
    if out["mode"] not in MODES:
        raise BTFError(f"mode must be one of {', '.join(MODES)}, got {out['mode']!r}", job_path)

    mats = job.get("materials")
    if not isinstance(mats, list) or not mats:
        raise BTFError("materials must be a non-empty list", job_path)
    seen = set()
    out["materials"] = []
    for i, m in enumerate(mats):
        what = f"materials[{i}]"
        _check_keys(m, _MATERIAL_KEYS, what, job_path)
        name = m.get("name")
        if not isinstance(name, str) or not _NAME.match(name):
            raise BTFError(f"{what}.name must be 1–64 letters, digits, '.', '_' or '-', got {name!r}", job_path)
        if name in seen:
            raise BTFError(f"{what}: duplicate material name {name!r}", job_path)
        seen.add(name)
        if ("source" in m) == ("factors" in m):
            raise BTFError(f"material {name!r}: give exactly one of 'source' or 'factors'", job_path)
        entry = {"name": name, "path": m.get("path", "osl"), "method": m.get("method"),
                 "params": m.get("params", {}), "objects": m.get("objects")}
        if entry["path"] not in PATHS:
            raise BTFError(f"material {name!r}: path must be one of {', '.join(PATHS)}, got {entry['path']!r}",
                           job_path)
        if "factors" in m:
            entry["factors"], entry["source"] = rel(m["factors"], f"material {name!r} factors"), None
            if entry["method"] is not None or "params" in m:
                raise BTFError(f"material {name!r}: 'method'/'params' compress a 'source', not 'factors'", job_path)
            if entry["path"] == "closures":
                raise BTFError(f"material {name!r}: the closures path fits a BTF: give 'source', not 'factors'",
                               job_path)
        else:
            entry["source"], entry["factors"] = rel(m["source"], f"material {name!r} source"), None
        if entry["method"] is not None and not isinstance(entry["method"], str):
            raise BTFError(f"material {name!r}: method must be a string", job_path)
        if not isinstance(entry["params"], dict):
            raise BTFError(f"material {name!r}: params must be a JSON object", job_path)
        if "params" in m and entry["method"] is None:
            raise BTFError(f"material {name!r}: 'params' without 'method'", job_path)
        objs = entry["objects"]
        if objs is not None and (not isinstance(objs, list) or not objs
                                 or not all(isinstance(o, str) and o for o in objs)):
            raise BTFError(f"material {name!r}: objects must be a non-empty list of object names", job_path)
        out["materials"].append(entry)

    shots = []
    for i, s in enumerate(job.get("shots", []) if isinstance(job.get("shots", []), list) else [None]):
        what = f"shots[{i}]"
        _check_keys(s, _SHOT_KEYS, what, job_path)
        name = s.get("name")
        if not isinstance(name, str) or not _NAME.match(name):
            raise BTFError(f"{what}.name must be 1–64 letters, digits, '.', '_' or '-', got {name!r}", job_path)
        if ("camera" in s) == ("object" in s):
            raise BTFError(f"shot {name!r}: give exactly one of 'camera' (an orbit spec) or 'object'", job_path)
        if "camera" in s:
            try:
                cam = parse_camera(s["camera"]) if isinstance(s["camera"], str) else None
            except BTFError as e:
                raise BTFError(f"shot {name!r}: {e}", job_path) from None
            if cam is None:
                raise BTFError(f"shot {name!r}: camera must be a spec string", job_path)
            shots.append({"name": name, "camera": cam})
        else:
            if not isinstance(s["object"], str) or not s["object"]:
                raise BTFError(f"shot {name!r}: object must be a camera object's name", job_path)
            shots.append({"name": name, "object": s["object"]})
    if "shots" in job and not isinstance(job["shots"], list):
        raise BTFError("shots must be a list", job_path)
    if "turntable" in job:
        t = job["turntable"]
        _check_keys(t, _TURNTABLE_KEYS, "turntable", job_path)
        frames = _int(t.get("frames"), "turntable.frames", job_path, 1, MAX_TURNTABLE_FRAMES)
        try:
            cam = parse_camera(t.get("camera", DEFAULT_SHOTS[1][1]))
        except (BTFError, AttributeError) as e:
            raise BTFError(f"turntable: {e}", job_path) from None
        pivot = _number_list(t.get("pivot", [0, 0, 0]), 3, "turntable.pivot", job_path, -1e6, 1e6)
        for k in range(frames):
            shots.append({"name": f"turn{k:03d}", "camera": cam, "turn_deg": 360.0 * k / frames, "pivot": pivot})
    names = [s["name"] for s in shots]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise BTFError(f"duplicate shot name(s) {', '.join(dup)}", job_path)
    if len(shots) > MAX_SHOTS:
        raise BTFError(f"{len(shots)} shots: at most {MAX_SHOTS}", job_path)
    out["shots"] = shots        # empty: the .blend's cameras, or DEFAULT_SHOTS (decided on the Blender side)

    res = job.get("resolution", list(DEFAULT_RESOLUTION))
    if (not isinstance(res, list) or len(res) != 2
            or not all(isinstance(x, int) and not isinstance(x, bool) and 1 <= x <= 8192 for x in res)):
        raise BTFError(f"resolution must be [width, height] in 1..8192 pixels, got {res!r}", job_path)
    out["resolution"] = res
    out["samples"] = _int(job.get("samples", DEFAULT_SAMPLES), "samples", job_path, 1, 1 << 16)
    out["denoise"] = job.get("denoise", False)
    if not isinstance(out["denoise"], bool):
        raise BTFError(f"denoise must be true or false, got {out['denoise']!r}", job_path)
    try:
        sun = parse_light(job.get("sun", DEFAULT_SUN)) if isinstance(job.get("sun", DEFAULT_SUN), str) else None
    except BTFError as e:
        raise BTFError(f"sun: {e}", job_path) from None
    if sun is None or sun["kind"] != "sun":
        raise BTFError(f"sun must be a sun spec 'sun:THETA,PHI[,S]', got {job.get('sun')!r}", job_path)
    out["sun"] = sun
    out["world_color"] = _number_list(job.get("world_color", list(DEFAULT_WORLD[0])), 3, "world_color", job_path,
                                      0.0, 1e6)
    ws = job.get("world_strength", DEFAULT_WORLD[1])
    if not isinstance(ws, (int, float)) or isinstance(ws, bool) or not 0 <= ws <= 1e6:
        raise BTFError(f"world_strength must be a number ≥ 0, got {ws!r}", job_path)
    out["world_strength"] = float(ws)
    out["pack"] = job.get("pack", True) if pack is None else bool(pack)
    if not isinstance(out["pack"], bool):
        raise BTFError(f"pack must be true or false, got {out['pack']!r}", job_path)
    pb = job.get("pack_budget")          # None: pack.DEFAULT_ERROR_BUDGET (pack imports this module, not back)
    if pb is not None and (not isinstance(pb, (int, float)) or isinstance(pb, bool) or not 0 <= pb <= 1):
        raise BTFError(f"pack_budget must be a number in [0, 1], got {pb!r}", job_path)
    out["pack_budget"] = None if pb is None else float(pb)
    return out


# --- summary -----------------------------------------------------------------------------------------------

def new_summary(job, shots):
    """The summary before anything ran: every material and (material, shot) pending."""
    rows = [m["name"] for m in job["materials"]] if job["mode"] == "variants" else ["all"]
    return {"job": job["job"], "scene": job["scene"], "out": job["out"], "mode": job["mode"], "ok": False,
            "n_failed": None, "contact_sheet": None,
            "materials": [{"name": m["name"], "path": m["path"], "status": "pending", "error": None,
                           "factors": None, "prepare_s": None, "pack": None, "pack_error": None}
                          for m in job["materials"]],
            "shots": [{"material": r, "shot": s["name"], "png": None, "status": "pending", "error": None,
                       "render_s": None} for r in rows for s in shots]}


def write_summary(summary, out_dir, name=None):
    """Write ``batch.json`` (or ``name``, relative to ``out_dir``) atomically (a crash mid-batch leaves the
    last complete state)."""
    from ..fileio.imageio import atomic_path
    path = os.path.join(out_dir, name or SUMMARY_NAME)
    with atomic_path(path) as tmp:
        with open(tmp, "w") as f:
            json.dump(summary, f, indent=1)
    return path


def finish_summary(summary, crash=None):
    """Mark what never ran as failed (``crash``: why), count failures, set ``ok``."""
    for entry in summary["materials"] + summary["shots"]:
        if entry["status"] in ("pending", "running"):
            entry["status"], entry["error"] = "failed", crash or "not run"
    failed = [e for e in summary["materials"] + summary["shots"] if e["status"] != "ok"]
    summary["n_failed"] = len(failed)
    summary["ok"] = not failed
    return summary


def progress(msg):
    print(PROGRESS_MARKER + msg, flush=True)


# --- contact sheet -------------------------------------------------------------------------------------------

def contact_sheet(summary, path, tile=None, label_px=18):
    """Compose every shot PNG of ``summary`` into one grid (rows: materials, columns: shots), atomically.

    ``tile`` (w, h): tile size in pixels (default: the first image's size). Failed or missing shots are
    dark tiles marked FAILED. Each row starts with a label strip; each tile carries the shot's name.
    Returns the sheet as a (H, W, 3) uint8 BGR array.
    """
    import numpy as np
    from ..fileio.imageio import _cv2, atomic_path
    cv2 = _cv2()
    rows = list(dict.fromkeys(s["material"] for s in summary["shots"]))
    cols = list(dict.fromkeys(s["shot"] for s in summary["shots"]))
    imgs = {}
    for s in summary["shots"]:
        im = cv2.imread(s["png"], cv2.IMREAD_COLOR) if s["status"] == "ok" and s["png"] else None
        imgs[s["material"], s["shot"]] = im
    if tile is None:
        first = next((im for im in imgs.values() if im is not None), None)
        tile = (first.shape[1], first.shape[0]) if first is not None else DEFAULT_RESOLUTION
    tw, th = int(tile[0]), int(tile[1])
    label_w = max(60, 9 * max(len(r) for r in rows) + 12)
    gap = 2
    sheet = np.full((label_px + len(rows) * (th + gap), label_w + len(cols) * (tw + gap), 3), 24, np.uint8)
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.4
    for j, c in enumerate(cols):
        cv2.putText(sheet, c[:max(3, tw // 7)], (label_w + j * (tw + gap) + 3, label_px - 5), font, scale,
                    (220, 220, 220), 1, cv2.LINE_AA)
    for i, r in enumerate(rows):
        y0 = label_px + i * (th + gap)
        cv2.putText(sheet, r, (4, y0 + th // 2), font, scale, (220, 220, 220), 1, cv2.LINE_AA)
        for j, c in enumerate(cols):
            x0 = label_w + j * (tw + gap)
            im = imgs.get((r, c))
            if im is None:
                sheet[y0:y0 + th, x0:x0 + tw] = (40, 30, 90)
                cv2.putText(sheet, "FAILED", (x0 + 4, y0 + th // 2), font, scale, (80, 80, 255), 1, cv2.LINE_AA)
            else:
                if im.shape[:2] != (th, tw):
                    im = cv2.resize(im, (tw, th), interpolation=cv2.INTER_AREA)
                sheet[y0:y0 + th, x0:x0 + tw] = im
    with atomic_path(path) as tmp:
        if not cv2.imwrite(tmp, sheet):
            raise BTFError("OpenCV could not write the contact sheet", path)
    return sheet


# --- the command ---------------------------------------------------------------------------------------------

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _extension_root():
    import importlib
    root = __package__.rpartition(".btf_addon")[0]
    if root:                                  # inside Blender: bl_ext.<repo>.btf_material.btf_addon.workflow
        return importlib.import_module(root)
    from ..extension import load_extension
    return load_extension()


def part_job(job, name):
    """The job of one material ``name`` of a variants job (same out folder, same shots)."""
    mats = [m for m in job["materials"] if m["name"] == name]
    if not mats:
        raise BTFError(f"no material named {name!r} in the job", job["job"])
    return dict(job, materials=mats)


def _child_run(argv, spath):
    """Run the Blender-side child; returns (exit code, summary read from ``spath`` or None, log tail)."""
    from ..extension import child_env
    tail = []
    if os.path.isfile(spath):
        os.unlink(spath)        # a summary left by an earlier run must not pass for this one's
    with subprocess.Popen(argv, cwd=ROOT, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True, bufsize=1) as p:
        for line in p.stdout:
            if line.startswith(PROGRESS_MARKER):
                print(line[len(PROGRESS_MARKER):], end="", flush=True)
            else:
                tail = (tail + [line.rstrip("\n")])[-40:]
        rc = p.wait()
    if rc == 2:
        msg = [ln for ln in tail if ln.startswith("error: ")]
        raise BTFError(msg[-1][len("error: "):] if msg else "\n".join(tail)[-2000:])
    try:
        with open(spath) as f:
            summary = json.load(f)
    except (OSError, ValueError):
        summary = None
    return rc, summary, tail


def run_batch(job_path, scene=None, log=None, pack=None):
    """Run a job; returns the final summary (also in ``<out>/batch.json``) with the contact sheet made.

    Inside Blender (bpy imported) it runs in-process, else in a child Python with bpy; a child that dies
    leaves its pending materials/shots failed with the exit status. Bad jobs raise BTFError before any
    output is written.
    """
    import importlib
    job = load_job(job_path, scene, pack)
    crash = None
    if "bpy" in sys.modules:
        summary = importlib.import_module(_extension_root().__name__ + ".shaders.batch_job").run(job)
    else:
        from ..extension import child_command
        argv = child_command("shaders.batch_job", [job["job"]] + (["--scene", job["scene"]] if job["scene"] else [])
                             + ([] if job["pack"] else ["--no-pack"]))
        rc, summary, tail = _child_run(argv, os.path.join(job["out"], SUMMARY_NAME))
        if rc != 0 or summary is None:
            crash = f"the Blender process exited with code {rc}: " + " | ".join(tail[-5:])[-600:]
            if summary is None:
                summary = new_summary(job, [{"name": s["name"]} for s in job["shots"]] or
                                      [{"name": n} for n, _ in DEFAULT_SHOTS])
    finish_summary(summary, crash)
    return _write_with_sheet(summary, job["out"])


def _write_with_sheet(summary, out):
    """Write ``summary`` with its contact sheet (a sheet that cannot be made is recorded, not raised)."""
    sheet = os.path.join(out, CONTACT_SHEET_NAME)
    try:
        contact_sheet(summary, sheet)
        summary["contact_sheet"] = sheet
    except (BTFError, OSError) as e:
        summary["contact_sheet_error"] = str(e)
    write_summary(summary, out)
    return summary


# --- on a Dask cluster -----------------------------------------------------------------------------------

PART_PREFIX = "part-"       # <out>/.jobs/part-<material>.json: one cluster task's summary


def _shot_names(job):
    return [s["name"] for s in job["shots"]] or [n for n, _ in DEFAULT_SHOTS]


def render_part(job_path, scene, pack, only, summary_name):
    """One cluster task of ``btf batch --scheduler``: the Blender child for material ``only`` (None: the
    whole job, "together" mode). Returns ``{"part": its summary}``; raises BTFError when something in it
    failed (its summary file says what), RuntimeError when the child died (the task is retried once)."""
    from ..extension import child_command
    from ..formats import open_btf
    job = load_job(job_path, scene, pack)
    spath = os.path.join(job["out"], summary_name)
    if os.path.isfile(spath):
        os.unlink(spath)        # an earlier attempt's summary must not pass for this one's
    for m in job["materials"]:
        if (only is None or m["name"] == only) and m["source"]:
            # an unreadable source fails its material before a Blender process starts (the same error the
            # Blender side would record: open_btf's, naming the file)
            try:
                open_btf(m["source"])
            except BTFError as e:
                raise BTFError(f"material {m['name']!r}: {e}") from None
    argv = child_command("shaders.batch_job", [job["job"]] + (["--scene", job["scene"]] if job["scene"] else [])
                         + ([] if job["pack"] else ["--no-pack"]) + (["--only", only] if only else [])
                         + ["--summary", summary_name])
    rc, part, tail = _child_run(argv, spath)
    if part is None or rc not in (0, 1):
        raise RuntimeError(f"the Blender process exited with code {rc}: " + " | ".join(tail[-5:])[-600:])
    finish_summary(part)
    if not part["ok"]:
        bad = [e for e in part["materials"] + part["shots"] if e["status"] != "ok"]
        what = [f"{e.get('material', e.get('name'))}/{e['shot']}" if "shot" in e else f"material {e['name']}"
                for e in bad]
        raise BTFError(f"{len(bad)} failed ({', '.join(what[:6])}{' …' if len(what) > 6 else ''}): "
                       f"{bad[0]['error']}", job_path)
    # the PNGs must still be there for a rerun to skip this material
    return {"part": part, "outputs": [x["png"] for x in part["shots"] if x.get("png")]}


def run_batch_cluster(job_path, scheduler, scene=None, pack=None, connect_timeout=None, resume=True,
                      local_memory=None):
    """``btf batch --scheduler``: each material of a variants job is one task (its Blender child prepares,
    packs and renders that material's row); a "together" job is one task. The same PNGs and summary as
    :func:`run_batch` (each material renders in a fresh Blender as it would alone), the contact sheet and
    ``batch.json`` made here. A finished material is skipped on a rerun (``cluster`` done markers)."""
    from ..tasks import cluster
    job = load_job(job_path, scene, pack)
    if cluster.inside_blender():
        raise BTFError("--scheduler runs outside Blender: python -m btf_addon batch JOB.json --scheduler …",
                       job["job"])
    parts = [m["name"] for m in job["materials"]] if job["mode"] == "variants" else [None]
    jobs = []
    for name in parts:
        mats = [m for m in job["materials"] if name is None or m["name"] == name]
        inputs = [job["job"]] + ([job["scene"]] if job["scene"] else []) + \
            [m["source"] or m["factors"] for m in mats]
        summary_name = os.path.join(cluster.JOBS_DIR, f"{PART_PREFIX}{name or 'all'}.json")
        jobs.append(cluster.Job(f"render__{name or 'all'}", f"material {name}" if name else "all materials",
                                job["job"], render_part, (job["job"], job["scene"], job["pack"], name, summary_name),
                                cluster.fingerprint(inputs, [name, job["pack"]]),
                                {"material": name, "summary": summary_name}))
    ct = cluster.DEFAULT_CONNECT_TIMEOUT if connect_timeout is None else connect_timeout
    with cluster.connect(scheduler, ct, local_memory) as client:
        rows = cluster.run_jobs(jobs, job["out"], client, label="batch", resume=resume)
    summary = new_summary(job, [{"name": n} for n in _shot_names(job)])
    summary.update(materials=[], shots=[], scheduler=scheduler)
    for name, row in zip(parts, rows):
        part = row.get("part")
        if part is None:            # a failed task: its part summary says what failed, if the child wrote it
            try:
                with open(os.path.join(job["out"], row["summary"])) as f:
                    part = json.load(f)
            except (OSError, ValueError, KeyError):
                part = None
        if part is None:
            sub = part_job(job, name) if name else job
            part = new_summary(sub, [{"name": n} for n in _shot_names(job)])
            finish_summary(part, row.get("error"))
        summary["materials"] += part["materials"]
        summary["shots"] += part["shots"]
    summary["jobs"] = [{k: r.get(k) for k in ("key", "status", "error", "resumed", "job_s", "host")} for r in rows]
    finish_summary(summary)
    return _write_with_sheet(summary, job["out"])


def format_summary(summary):
    lines = []
    for m in summary["materials"]:
        lines.append(f"material {m['name']:16s} {m['status']:7s} {m['error'] or ''}".rstrip())
        pk = m.get("pack")
        if pk:
            lines.append(f"  packed: {pk['bytes_before']:,} → {pk['bytes_after']:,} bytes "
                         f"({100 * pk['saved_fraction']:.1f} % saved), render error {pk['render_rel_rmse']:.2e}")
        elif m.get("pack_error"):
            lines.append(f"  not packed: {m['pack_error']}")
    ok = sum(s["status"] == "ok" for s in summary["shots"])
    lines.append(f"shots: {ok}/{len(summary['shots'])} rendered")
    for s in summary["shots"]:
        if s["status"] != "ok":
            lines.append(f"  {s['material']}/{s['shot']}: {s['status']}: {s['error']}")
    lines.append(f"contact sheet: {summary.get('contact_sheet')}")
    lines.append(f"summary: {os.path.join(summary['out'], SUMMARY_NAME)}")
    lines.append("all succeeded" if summary["ok"] else f"{summary['n_failed']} failed")
    return "\n".join(lines)


def cmd_batch(args):
    from ..cli import emit
    pack = False if args.no_pack else None
    if args.scheduler is not None:
        summary = run_batch_cluster(args.job, args.scheduler, args.scene, pack, args.connect_timeout,
                                    resume=not args.no_resume, local_memory=args.local_memory)
    else:
        summary = run_batch(args.job, args.scene, pack=pack)
    emit(args, summary, format_summary(summary))
    return 0 if summary["ok"] else 1


def register(sub):
    p = sub.add_parser("batch", help="render product shots of N BTF materials from a JSON job (PNG + contact sheet)")
    p.add_argument("job", help="the job file (JSON; see btf_addon/workflow/batch.py)")
    p.add_argument("--scene", default=None, help="a .blend to use instead of the job's scene")
    p.add_argument("--no-pack", action="store_true",
                   help="render from the full factor folders (default: pack each for the job's shots first)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    # the cluster options only where the headless core runs (this module never imports Dask itself)
    from ..tasks.cluster import add_arguments
    add_arguments(p)
    p.set_defaults(func=cmd_batch)
