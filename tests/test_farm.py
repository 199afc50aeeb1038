"""Farm-ready .blend files (issue 20): Blender Asset Tracer (``bat pack``, what Flamenco moves jobs with) finds
and rewrites every file a BTF material reads at render time, in every path (OSL, real-time, closures, ID maps,
world data); the bundle, moved with the originals gone, renders what the original did on a node with the
installed add-on and on one without it; no saved .blend names an absolute path of the sources; a missing factor
file renders magenta with one clear log line, and ``report_missing_files`` names it.

One scene per path (sphere + floor, a sun, a tiny BTF, 32 × 24 px, 2 samples): OSL (a quilt ID map, a world
HDRI and so an env table), real-time (SVM, the ID map again) and closures (SVM, the world HDRI). Each is
collected, saved and packed with BAT's own CLI. The renders run in fresh Pythons whose Blender user folders are
temporary: "before" (originals in place) and "with" on the installed extension zip, "without" on no add-on at
all. A second test moves a collected OSL scene with a real-time floor (packed images), collects it again and
runs ``btf pack`` on it.
"""
import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from btf_addon.capture import gonio
from btf_addon.data.btf import write_native
from btf_addon.compress import encode, load_methods
from btf_addon.fileio.imageio import read_exr, write_exr
from btf_addon.render import factor_images as fi
from btf_addon.synth.cli import run_synth
from installed import isolated_blender_env
from render_helpers import sun_lit_sphere_floor

pytestmark = pytest.mark.bpy
PATHS = ("osl", "realtime", "closures")
BAT = [sys.executable, "-m", "blender_asset_tracer"]     # BAT's CLI, `bat`
MAGENTA = np.array([1.0, 0.0, 1.0])

# argv: zip ("" = no add-on), jobs (JSON: [[blend, out exr, report_missing]]). A farm node: open, render.
NODE = r"""
import json, os, sys, time
t0 = time.perf_counter()
import bpy
zip_path, jobs = sys.argv[1], json.loads(sys.argv[2])
if zip_path:
    mod = "bl_ext.user_default.btf_material"
    if os.path.isdir(os.path.join(os.environ["BLENDER_USER_EXTENSIONS"], "user_default", "btf_material")):
        bpy.ops.preferences.addon_enable(module=mod)
    else:
        r = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default",
                                                      enable_on_install=True)
        assert r == {"FINISHED"}, r
    assert mod in bpy.context.preferences.addons.keys()
print("TIMING start", round(time.perf_counter() - t0, 1), flush=True)
for blend, out, report in jobs:
    t0 = time.perf_counter()
    bpy.ops.wm.open_mainfile(filepath=blend)
    if report:
        bpy.ops.file.report_missing_files()
    scene = bpy.context.scene
    scene.render.filepath = out
    bpy.ops.render.render(write_still=True, scene=scene.name)
    print("TIMING", os.path.basename(blend), round(time.perf_counter() - t0, 1), flush=True)
"""


def _node(zip_path, jobs, home, tmp_path):
    """Run NODE in a clean Python (Blender user folders under ``home``); its stdout + stderr per job."""
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", NODE, str(zip_path or ""), json.dumps(jobs)], capture_output=True,
                       text=True, timeout=600, env=isolated_blender_env(home), cwd=str(tmp_path))
    log = r.stdout + r.stderr
    assert r.returncode == 0, log[-4000:]
    for _, out, _ in jobs:
        assert os.path.isfile(out), log[-4000:]
    print(f"FIG node ({'add-on' if zip_path else 'no add-on'}, {len(jobs)} renders): "
          f"{time.perf_counter() - t0:.1f} s;", " ".join(ln[7:] for ln in log.splitlines() if ln.startswith("TIMING")))
    return log


def _decompressed(blend):
    """A .blend's bytes as Blender's reader sees them: bpy 5 writes zstd (every frame: Blender may write
    several), BAT writes its packed copy gzip; a raw grep of either finds no path at all."""
    raw = open(blend, "rb").read()
    if raw[:4] == b"\x28\xb5\x2f\xfd":
        import zstandard
        raw = zstandard.ZstdDecompressor().stream_reader(raw, read_across_frames=True).read()
    elif raw[:2] == b"\x1f\x8b":
        import gzip
        raw = gzip.decompress(raw)
    assert raw.startswith(b"BLENDER") and b"ENDB" in raw[-64:], blend    # the whole file, not a part
    return raw


def _sources(root):
    """Tiny BTFs: factor images with a quilt ID map (OSL, real-time) and a native BTF (closures); an HDRI."""
    load_methods()
    leather = gonio.make_sample("leather", texels=8, seed=5)
    write_native(leather, root / "leather")
    write_native(gonio.make_sample("leather", texels=4, seed=7), root / "leather4")     # closures: a quick fit
    run_synth(str(root / "leather"), "quilt", 16, 16, out=str(root / "quilt"), params={"patch": 4, "overlap": 1})
    fi.write_factor_images(encode(leather, "fmf", components=2), root / "leather.factors",
                           coverage=str(root / "quilt"))
    fi.write_factor_images(encode(gonio.make_sample("plaster", texels=8, seed=6), "fmf", components=2),
                           root / "plaster.factors")
    rows = np.linspace(0.2, 1.0, 8, dtype=np.float32)[:, None, None]
    os.makedirs(root.parent / "hdri", exist_ok=True)      # a world HDRI the studio keeps elsewhere
    sky = np.broadcast_to(rows * np.array([0.6, 0.7, 0.9], np.float32), (8, 16, 3)).copy()
    write_exr(root.parent / "hdri" / "sky.exr", sky)


def _build(bpy, path, src, blend, btf_floor=False):
    """Sphere (BTF of ``path``) + floor, a sun, a camera; collected next to ``blend`` and saved there.
    ``btf_floor``: an OSL scene's floor real-time (its images packed, as OSL scenes keep node groups; costly
    to render: Cycles compiles the whole group as OSL)."""
    import importlib
    S = importlib.import_module("btf_material.shaders.scene")
    AM = importlib.import_module("btf_material.operators.apply_material")
    C = importlib.import_module("btf_material.operators.collect")
    scene, sphere, floor = sun_lit_sphere_floor(2, (32, 24))
    scene.render.filepath = "//render"
    scene.cycles.shading_system = path == "osl"
    if path != "realtime":
        S.set_world_env(scene, str(src.parent / "hdri" / "sky.exr"), 0.5)
    if path == "osl":
        AM.apply_btf_material([sphere], "osl", str(src / "leather.factors"), scene)
        if btf_floor:
            AM.apply_btf_material([floor], "realtime", str(src / "plaster.factors"), scene)
    elif path == "realtime":
        AM.apply_btf_material([sphere], "realtime", str(src / "leather.factors"), scene)
    else:
        AM.apply_btf_material([sphere], "closures", str(src / "leather4"), scene)
    os.makedirs(blend.parent, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    if path == "osl":      # the same scene, not collected: its files lie outside BAT's project
        bpy.ops.wm.save_as_mainfile(filepath=str(blend.parent / "osl_outside.blend"), copy=True)
    C.collect_btf_files(bpy.context.scene)
    bpy.ops.wm.save_mainfile()


def _bat_pack(blend, target, project):
    r = subprocess.run(BAT + ["pack", "-p", str(project), str(blend), str(target)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    listing = subprocess.run(BAT + ["list", str(target / blend.name)], capture_output=True, text=True, timeout=120)
    assert listing.returncode == 0, listing.stderr
    return r.stdout + r.stderr, listing.stdout


def _manifest_files(folder):
    """A BTF folder's manifest and the files it names (read here from the JSON itself)."""
    from btf_addon.render.coverage_images import coverage_files
    if (folder / fi.MANIFEST).is_file():
        m = json.loads((folder / fi.MANIFEST).read_text())
        return [fi.MANIFEST] + fi.factor_files(m)
    m = json.loads((folder / "closure.json").read_text())
    return ["closure.json"] + list(m["images"].values()) + (coverage_files(m["coverage"]) if m.get("coverage") else [])


def _paths_named(data, root):
    """The strings around each occurrence of ``root`` in ``data`` (to say which path a .blend kept)."""
    out, i = [], data.find(root.encode())
    while i >= 0 and len(out) < 5:
        out.append(data[max(0, i - 40):i + 120])
        i = data.find(root.encode(), i + 1)
    return out


def _rel_rmse(a, b):
    return float(np.sqrt(((a - b) ** 2).mean() / (b ** 2).mean()))


def _magenta(img):
    """Fraction of pixels that are missing-texture magenta (R ≈ B, G ≈ 0, bright)."""
    rgb = img[..., :3]
    return float(((rgb[..., 0] > 0.2) & (np.abs(rgb[..., 0] - rgb[..., 2]) < 0.05 * rgb[..., 0])
                  & (rgb[..., 1] < 0.02 * rgb[..., 0])).mean())


def test_bat_pack_moved_bundle_renders_identically(bpy, ext, extension_zip, tmp_path):
    zip_path, _ = extension_zip
    src, proj, moved = tmp_path / "sources", tmp_path / "project", tmp_path / "farm"
    t0 = time.perf_counter()
    _sources(src)
    print(f"FIG sources {time.perf_counter() - t0:.1f} s")
    ext.register()
    try:
        for p in PATHS:
            t0 = time.perf_counter()
            _build(bpy, p, src, proj / f"{p}.blend")
            print(f"FIG build {p} {time.perf_counter() - t0:.1f} s")
    finally:
        ext.unregister()
    for p in PATHS:        # the saved file, decompressed, names no path of this machine's folders
        data = _decompressed(proj / f"{p}.blend")
        assert str(tmp_path).encode() not in data, (p, _paths_named(data, str(tmp_path)))
    node_home = tmp_path / "node"
    before = {p: str(tmp_path / f"before_{p}.exr") for p in PATHS}
    _node(zip_path, [[str(proj / f"{p}.blend"), before[p], False] for p in PATHS], node_home, tmp_path)

    listings = {}
    for p in PATHS + ("osl_outside",):
        _, listings[p] = _bat_pack(proj / f"{p}.blend", moved / p, proj)
    for d in (proj, src, tmp_path / "hdri"):
        shutil.rmtree(d)
    for p in PATHS + ("osl_outside",):     # BAT names a file outside the project _outside_project/<its path>
        data = _decompressed(moved / p / f"{p}.blend").replace(b"//_outside_project" + str(tmp_path).encode(), b"")
        assert str(tmp_path).encode() not in data, (p, _paths_named(data, str(tmp_path)))
    # what BAT found in each bundle: every file its BTF folders' manifests name (factor images of every MIP
    # level, lookups, ID map; closure images) and the manifest itself, the OSL env table, the world HDRI
    for p in PATHS:
        listed = {os.path.normpath(ln.strip()) for ln in listings[p].splitlines() if ln.startswith(" ")}
        folders = sorted((moved / p / "btf").iterdir())
        assert folders, p
        for folder in folders:
            names = _manifest_files(folder)
            assert {str(folder / n) for n in names} <= listed, (p, folder.name, listings[p])
        print(f"FIG bat list {p}: {len(listed)} files")
    assert any(os.path.basename(f).startswith("env_") for f in listings["osl"].split()), listings["osl"]
    assert all("sky.exr" in listings[p] for p in ("osl", "closures"))
    # a copy with one factor image gone (the bundle's own is kept for the identical renders)
    shutil.copytree(moved / "osl", moved / "osl_missing")
    gone = next(f for f in sorted((moved / "osl_missing" / "btf" / "leather.factors").iterdir())
                if f.name.startswith("sg") or f.name.startswith("spatial"))
    os.remove(gone)
    shutil.copy(moved / "osl" / "osl.blend", moved / "osl_missing" / "osl_missing.blend")

    def jobs(tag):
        out = [[str(moved / p / f"{p}.blend"), str(tmp_path / f"{tag}_{p}.exr"), False] for p in PATHS]
        out.append([str(moved / "osl_outside" / "osl_outside.blend"), str(tmp_path / f"{tag}_outside.exr"), False])
        out.append([str(moved / "osl_missing" / "osl_missing.blend"), str(tmp_path / f"{tag}_missing.exr"), True])
        return out
    logs = {"with": _node(zip_path, jobs("with"), node_home, tmp_path),
            "without": _node(None, jobs("without"), tmp_path / "bare", tmp_path)}

    b = {p: read_exr(before[p])[..., :3] for p in PATHS}
    for p in PATHS:
        h, w = b[p].shape[:2]
        sphere = b[p][h // 2 - 2:h // 2 + 2, w // 2 - 2:w // 2 + 2]
        assert sphere.mean() > 0.01 and _magenta(b[p]) == 0.0, p        # the BTF renders, nothing missing
    # identical: the same seed and files, so only the order of float sums over Cycles' threads may differ
    # (~1e-6 relative); a wrong, missing or stale file moves the sphere's pixels by tens of per cent
    for tag in ("with", "without"):
        for p in PATHS:
            a = read_exr(str(tmp_path / f"{tag}_{p}.exr"))[..., :3]
            print(f"FIG {p}, node {tag} the add-on: relative RMSE {_rel_rmse(a, b[p]):.1e}")
            assert _rel_rmse(a, b[p]) <= 1e-3, (tag, p, _rel_rmse(a, b[p]))
    # without the add-on the OSL inputs of a file whose factors BAT moved out of the project name the deleted
    # originals: magenta and the shader's one line, never a plausible wrong picture
    assert _magenta(read_exr(str(tmp_path / "without_outside.exr"))) > 0.05
    lines = [ln for ln in logs["without"].splitlines() if "BTF factor image missing: " in ln]
    assert len(lines) == 2 and sum(str(gone) in ln for ln in lines) == 1, lines      # the outside file, the missing
    out_with = read_exr(str(tmp_path / "with_outside.exr"))[..., :3]
    print(f"FIG osl, files outside the project, node with the add-on: relative RMSE "
          f"{_rel_rmse(out_with, b['osl']):.1e}")
    assert _rel_rmse(out_with, b["osl"]) <= 1e-3, _rel_rmse(out_with, b["osl"])
    for tag in ("with", "without"):
        miss = read_exr(str(tmp_path / f"{tag}_missing.exr"))[..., :3]
        assert _magenta(miss) > 0.05, tag
        log = logs[tag]
        assert f"Path '{gone}' not found" in log, (tag, log[-3000:])        # report_missing_files names it
    # one line each at render time: the add-on's check of the factor folder (guard.py), else the OSL
    # shader's own (a constant-folded gettextureinfo; OSL prints a repeated error once)
    err = [ln for ln in logs["with"].splitlines() if ln.startswith("error:") and str(gone) in ln]
    assert len(err) == 1, logs["with"][-3000:]
    err = [ln for ln in logs["without"].splitlines() if "BTF factor image missing: " + str(gone) in ln]
    assert len(err) == 1, logs["without"][-3000:]
    print("FIG missing, log without the add-on:", err[0])


def test_moved_bundle_btf_pack_and_recollect(bpy, ext, tmp_path):
    """`btf pack` and Collect on a collected bundle that was moved (originals gone); an OSL scene with a
    real-time floor, whose images are packed: no absolute path in the saved file either."""
    import importlib
    src, proj = tmp_path / "sources", tmp_path / "project"
    _sources(src)
    ext.register()
    try:
        C = importlib.import_module("btf_material.operators.collect")
        _build(bpy, "osl", src, proj / "osl.blend", btf_floor=True)
        # packed images too (the floor's, under OSL): Blender writes the path a packed file records as it is
        assert str(tmp_path).encode() not in _decompressed(proj / "osl.blend")
        shutil.move(str(proj), str(tmp_path / "moved"))
        shutil.rmtree(src)
        blend = tmp_path / "moved" / "osl.blend"
        bpy.ops.wm.open_mainfile(filepath=str(blend))
        mat = next(m for m in bpy.data.materials if m.get("btf_path") == "osl")
        assert mat["btf_factor_dir"] == str(tmp_path / "moved" / "btf" / "leather.factors")
        mapping = C.collect_btf_files(bpy.context.scene)
        assert all(s == d for s, d in mapping.items()) and mapping      # collected already: nothing copied
        bpy.ops.wm.save_mainfile()
        assert str(tmp_path).encode() not in _decompressed(blend), _paths_named(_decompressed(blend), str(tmp_path))
    finally:
        ext.unregister()
    r = subprocess.run([sys.executable, "-m", "btf_addon", "pack", str(blend), "--out", str(tmp_path / "packed")],
                       capture_output=True, text=True, timeout=300,
                       cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert os.path.isfile(tmp_path / "packed" / "BTF leather.factors" / fi.MANIFEST) or \
        any(os.path.isfile(os.path.join(d, fi.MANIFEST)) for d, _, _ in os.walk(tmp_path / "packed")), r.stdout
