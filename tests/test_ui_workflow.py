"""The artist's workflow from the INSTALLED extension zip, in a clean bpy with temporary user folders:
File › Import › BTF for every format, the worker job (synchronous, timer-polled, cancelled), where files go,
the preferences, the panel's facts, the report plot in an image, the asset library, and that
register/unregister leave nothing behind. Plus (in-process) a scene mixing an OSL and a node-group BTF
material rendered against the numpy reference."""
import json
import os
import zipfile

import numpy as np
import pytest

from installed import run_installed

pytestmark = pytest.mark.bpy

WORKFLOW_SCRIPT = r"""
import importlib, json, os, sys, time, types
import bpy
zip_path, work = sys.argv[1], sys.argv[2]
res = {}
MOD = "bl_ext.user_default.btf_material"


def snapshot():
    hs = {n: len(getattr(bpy.app.handlers, n)) for n in dir(bpy.app.handlers)
          if not n.startswith("_") and isinstance(getattr(bpy.app.handlers, n), list)}
    menus = {m: len(getattr(getattr(bpy.types, m), "_dyn_ui_initialize")()) for m in
             ("TOPBAR_MT_file_import", "TOPBAR_MT_file_external_data", "STATUSBAR_HT_header")}
    return {"types": sorted(dir(bpy.types)), "handlers": hs, "menus": menus,
            "scene_props": sorted(bpy.types.Scene.bl_rna.properties.keys())}


before = snapshot()
r = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
assert r == {"FINISHED"}, r
after_on = snapshot()
res["new_types"] = sorted(set(after_on["types"]) - set(before["types"]))
res["menus_on"] = after_on["menus"]
ext = importlib.import_module(MOD)
res["ext_file"] = ext.__file__
W = importlib.import_module(MOD + ".operators.worker")
IM = importlib.import_module(MOD + ".operators.import_btf")
PN = importlib.import_module(MOD + ".operators.panel")
PR = importlib.import_module(MOD + ".operators.prefs")
AS = importlib.import_module(MOD + ".operators.assets")
S = importlib.import_module(MOD + ".shaders.scene")
C = importlib.import_module(MOD + ".shaders.compat")
res["jobs_file"] = importlib.import_module(MOD + ".btf_addon.tasks.jobs").__file__
res["cache"] = PR.cache_dir()
res["prefs"] = {k: getattr(PR.get_prefs(), k) for k in ("cache_folder", "workers", "default_method", "default_path")}

scene = bpy.context.scene
for o in list(scene.objects):
    o.select_set(False)
plane = S.build_plane(scene, 8, 8)
bpy.context.view_layer.objects.active = plane
plane.select_set(True)


def listing(folder):
    return sorted(os.listdir(folder))


# every format, through the operator (background: the worker runs synchronously)
src_listing = listing(work)
res["imports"] = {}
for key, filepath, path in (("native", "plaster/btf.json", "REALTIME"), ("compressed", "fmf3/compressed.json", "OSL"),
                            ("bonn", "plaster.btf", "REALTIME"), ("lp", "rti/rti.lp", "REALTIME"),
                            ("utia_zip", "utia.zip", "REALTIME"), ("factors", "factors/factors.json", "OSL"),
                            ("closures", "plaster", "CLOSURES")):
    full = os.path.join(work, filepath)
    kw = {"filepath": full} if not os.path.isdir(full) else {"directory": full, "filepath": ""}
    r = bpy.ops.btf.import_btf(path=path, method="FMF" if key != "compressed" else "AUTO", components=2, **kw)
    mat = plane.material_slots[0].material
    res["imports"][key] = {"result": sorted(r), "mat": mat.name, "path": mat.get("btf_path"),
                           "import": mat.get("btf_import"), "source": mat.get("btf_source"),
                           "summary": json.load(open(os.path.join(mat["btf_import"], "import.json")))
                           if os.path.isfile(os.path.join(mat["btf_import"], "import.json")) else None}
res["src_listing_before"], res["src_listing_after"] = src_listing, listing(work)
res["shading_system"] = bool(scene.cycles.shading_system)

# a bad file: one error, nothing written
n_mats = len(bpy.data.materials)
mats_dir = os.path.join(res["cache"], "materials")
before_bad = listing(mats_dir)
try:
    bpy.ops.btf.import_btf(filepath=os.path.join(work, "bad.btf"), path="OSL")
    res["bad"] = "no error"
except RuntimeError as e:
    res["bad"] = str(e)
res["bad_left"] = [len(bpy.data.materials) - n_mats, sorted(set(listing(mats_dir)) - set(before_bad))]

# the panel: draw with a recording layout
class Rec:
    def __init__(self, log):
        self.log, self.enabled, self.operator_context = log, True, ""
    def label(self, text="", icon="NONE"):
        self.log.append(("label", text, self.enabled, icon))
    def operator(self, idname, text="", icon="NONE", depress=False):
        self.log.append(("op", idname, text, self.enabled))
        return types.SimpleNamespace()
    def prop(self, *a, **k):
        self.log.append(("prop", a[1] if len(a) > 1 else "", self.enabled))
    def row(self, align=False):
        r = Rec(self.log); r.enabled = self.enabled; return r
    column = box = row


def draw_panel():
    log = []
    panel = types.SimpleNamespace(layout=Rec(log))
    ctx = types.SimpleNamespace(object=plane, scene=scene)
    PN.BTF_PT_material.draw(panel, ctx)
    return log


mat = plane.material_slots[0].material           # the closures import
res["panel_closures"] = draw_panel()
res["panel_closures_summary"] = json.load(open(os.path.join(mat["btf_import"], "import.json")))
plane.material_slots[0].material = bpy.data.materials[res["imports"]["factors"]["mat"]]
res["panel_factors"] = draw_panel()

# report plot into an image
r = bpy.ops.btf.show_report_plot(filepath=os.path.join(work, "plot.png"))
img = bpy.data.images.get("BTF report")
res["plot"] = {"result": sorted(r), "size": list(img.size) if img else None}

# timer-polled worker (the UI path), then a cancelled one
plane.material_slots[0].material = None
r = bpy.ops.btf.import_btf(filepath=os.path.join(work, "plaster/btf.json"), path="REALTIME", method="PCMF",
                           components=2, clusters=2, mode="ASYNC")
res["async_started"] = [sorted(r), len(W.running_jobs())]
t0 = time.time()
while W.running_jobs() and time.time() - t0 < 300:
    W.tick()
    time.sleep(0.05)
m = plane.material_slots[0].material
res["async"] = {"mat": m.name if m else None, "path": m.get("btf_path") if m else None,
                "method": json.load(open(os.path.join(m["btf_import"], "import.json")))["method"] if m else None,
                "message": W.last_message["text"], "longest_poll_s": max(W.callback_times)}

cache_before = listing(mats_dir)
r = bpy.ops.btf.import_btf(filepath=os.path.join(work, "big/btf.json"), path="CLOSURES", mode="ASYNC")
job = W.running_jobs()[0]
t0 = time.time()
while job.poll()["stage"] != "fit" and time.time() - t0 < 120:
    time.sleep(0.05)
time.sleep(0.3)
res["cancel_was_running"] = job.running()
staging = job.staging
bpy.ops.btf.job_cancel()
res["cancel"] = {"state": job.snapshot()["state"], "staging_left": os.path.exists(staging),
                 "new_in_cache": sorted(set(listing(mats_dir)) - set(cache_before)),
                 "message": W.last_message["text"], "jobs": len(W.running_jobs())}

# a saved .blend: images beside it in //btf/<material>/, relative paths
os.makedirs(os.path.join(work, "scene"), exist_ok=True)
bpy.ops.wm.save_as_mainfile(filepath=os.path.join(work, "scene", "scene.blend"))
bpy.ops.btf.import_btf(filepath=os.path.join(work, "fmf3/compressed.json"), path="REALTIME")
m = plane.material_slots[0].material
# the factor images; not the group's generated data images (the world's transfer texture, the bent normals), which
# have no file of their own (Blender names their path after the working directory when the .blend is saved)
imgs = [n.image.filepath for n in C.tree_nodes(m.node_tree) if n.bl_idname == "ShaderNodeTexImage" and n.image
        and not (n.image.get("btf_bent_key") or n.image.get("btf_transfer_key"))]
res["saved"] = {"import": m["btf_import"], "images": sorted(set(os.path.dirname(p) for p in imgs))}
# the same BTF once more: the material and its folder get the same number
bpy.ops.btf.import_btf(filepath=os.path.join(work, "fmf3/compressed.json"), path="REALTIME")
m2 = plane.material_slots[0].material
res["again"] = {"first": [m.name, m["btf_import"]], "second": [m2.name, m2["btf_import"]]}

# preferences: another cache folder is used by the next import into an unsaved file
bpy.ops.wm.read_homefile(use_empty=True)
PR.get_prefs().cache_folder = os.path.join(work, "cache2")
bpy.ops.btf.import_btf(filepath=os.path.join(work, "fmf3/compressed.json"), path="REALTIME", apply_to_selected=False)
res["prefs_cache"] = {"listing": listing(os.path.join(work, "cache2", "materials")),
                      "mats": [m.name for m in bpy.data.materials]}

# the asset library
lib = AS.write_asset_library(os.path.join(work, "assets"), ready=(("plaster", "realtime"), ("leather", "closures")),
                             texels=8)
res["assets"] = lib
res["assets_left_in_file"] = [m.name for m in bpy.data.materials]
with bpy.data.libraries.load(lib["blend"], assets_only=True) as (src, dst):
    res["assets_in_blend"] = {"materials": list(src.materials), "node_groups": list(src.node_groups)}
    dst.materials = list(src.materials)
loaded = [m for m in dst.materials if m is not None]
res["asset_catalogs"] = sorted({m.asset_data.catalog_id for m in loaded if m.asset_data})
asset_imgs = [n.image for m in loaded for n in C.tree_nodes(m.node_tree) if n.bl_idname == "ShaderNodeTexImage"
              and n.image]
res["asset_packed"] = bool(asset_imgs) and all(i.packed_file is not None for i in asset_imgs)
res["asset_libraries"] = [(l.name, l.path) for l in bpy.context.preferences.filepaths.asset_libraries]

# disable: what registering added is gone
bpy.ops.preferences.addon_disable(module=MOD)
after_off = snapshot()
res["types_left"] = sorted(set(after_off["types"]) - set(before["types"]))
res["handlers_diff"] = {k: (before["handlers"].get(k), v) for k, v in after_off["handlers"].items()
                        if before["handlers"].get(k) != v}
res["menus"] = [before["menus"], after_off["menus"]]
res["scene_props_left"] = sorted(set(after_off["scene_props"]) - set(before["scene_props"]))
res["timer_left"] = bpy.app.timers.is_registered(W.tick)
print("RESULT " + json.dumps(res, default=str))
"""


def _make_sources(work):
    from btf_addon.capture import gonio
    from btf_addon.data.btf import write_native
    from btf_addon.compress import encode, load_methods
    from btf_addon.formats import write_btf
    from btf_addon.fileio.imageio import write_image
    from btf_addon.render import factor_images as fi
    load_methods()
    btf = gonio.make_sample("plaster", texels=8, seed=1)
    write_native(btf, work / "plaster")
    encode(btf, "fmf", components=3).save(work / "fmf3")
    write_btf(btf, work / "plaster.btf", "dfmf")
    write_btf(btf, work / "rti", "lp")
    write_btf(btf, work / "utia-folder", "utia-png")
    with zipfile.ZipFile(work / "utia.zip", "w") as z:
        for r, _, fs in os.walk(work / "utia-folder"):
            for f in fs:
                p = os.path.join(r, f)
                z.write(p, os.path.relpath(p, work / "utia-folder"))
    import shutil
    shutil.rmtree(work / "utia-folder")
    fi.write_factor_images(encode(btf, "fmf", components=2), work / "factors")
    write_native(gonio.make_sample("leather", texels=24, seed=2), work / "big")
    (work / "bad.btf").write_bytes(b"!DFMF08FCR" + b"\0" * 40)
    write_image(work / "plot.png", np.linspace(0, 1, 40 * 30 * 3, dtype=np.float32).reshape(30, 40, 3))
    return btf


def test_import_worker_prefs_panel_assets_from_installed_zip(extension_zip, tmp_path):
    zip_path, _ = extension_zip
    work = tmp_path / "work"
    work.mkdir()
    btf = _make_sources(work)
    run_dir = tmp_path / "cwd"
    run_dir.mkdir()
    res = run_installed(WORKFLOW_SCRIPT, zip_path, work, tmp_path, timeout=1200, cwd=run_dir)
    (tmp_path / "result.json").write_text(json.dumps(res, indent=1))      # for a failing assertion's context
    ext_root = str(tmp_path / "ext")
    assert res["ext_file"].startswith(ext_root) and res["jobs_file"].startswith(ext_root)
    assert res["cache"].startswith(str(tmp_path))                  # extension_path_user in the temp user folder
    assert res["prefs"] == {"cache_folder": "", "workers": 0, "default_method": "AUTO", "default_path": "REALTIME"}
    assert {"BTF_OT_import_btf", "BTF_OT_job_cancel", "BTF_PT_material",
            "BTF_OT_show_report_plot", "BTF_OT_write_asset_library"} <= set(res["new_types"]), res["new_types"]

    imp = res["imports"]
    for key, want_path in (("native", "realtime"), ("compressed", "osl"), ("bonn", "realtime"), ("lp", "realtime"),
                           ("utia_zip", "realtime"), ("factors", "osl"), ("closures", "closures")):
        i = imp[key]
        assert i["result"] == ["FINISHED"] and i["path"] == want_path, (key, i)
        if key == "factors":                     # ready images: used where they are, no job
            assert i["import"] == str(work / "factors") and i["summary"] is None
            continue
        assert i["import"].startswith(os.path.join(res["cache"], "materials")), (key, i["import"])
        s = i["summary"]
        want_method = {"compressed": "fmf", "closures": "closure"}.get(key, "fmf")
        assert s["method"] == want_method, (key, s)
        assert s["error_rel"] is not None and 0 <= s["error_rel"] < 0.5, (key, s)
    assert imp["native"]["summary"]["views"] == btf.n_views and imp["lp"]["summary"]["views"] == 1
    assert imp["compressed"]["summary"]["params"]["components"] == 3      # "as it is": the container's own FMF
    assert len({imp[k]["import"] for k in imp}) == len(imp)                # each import its own folder
    assert res["src_listing_after"] == res["src_listing_before"]          # never anything beside the sources
    assert res["shading_system"]                                          # the OSL imports switched it on
    assert "bad.btf" in res["bad"] and res["bad_left"] == [0, []]

    labels = [e[1] for e in res["panel_closures"] if e[0] == "label"]
    summ = res["panel_closures_summary"]
    assert any(lb.startswith("Method: closure (") and "iterations 8" in lb for lb in labels), labels
    fit = [e for e in res["panel_closures"] if e[0] == "label" and e[1].startswith("Fit: ")]
    assert [e[1] for e in fit] == [f"Fit: relative RMSE {summ['error_rel']:.4f}"] and fit[0][3] == "INFO", fit
    assert any(lb.startswith("Images: ") for lb in labels), labels
    assert not any(lb.startswith("Error") for e in res["panel_factors"] + res["panel_closures"]
                   if e[0] == "label" for lb in [e[1]]), "a normal state labelled as an error"
    assert f"Source: {work / 'plaster'}" in labels
    assert any(lb.startswith("OSL is on for this scene") for lb in labels)
    ops = {e[2]: e[3] for e in res["panel_factors"] if e[0] == "op" and e[1] == "btf.apply_material"}
    assert ops["Native closures"] is False and ops["OSL exact"] is True    # no BTF to fit closures to: greyed
    assert any("holds no BTF to fit closures to" in e[1] for e in res["panel_factors"] if e[0] == "label")
    assert res["plot"] == {"result": ["FINISHED"], "size": [40, 30]}

    a = res["async"]
    assert res["async_started"] == [["FINISHED"], 1]
    assert a["path"] == "realtime" and a["method"] == "pcmf" and "pcmf" in a["message"]
    # the stall target (≤ 50 ms) is benchmarks/bench_ui.py's figure; a timed assertion here would flake under load
    print(f"FIG longest timer poll while the worker compressed: {1e3 * a['longest_poll_s']:.1f} ms")
    assert res["cancel_was_running"]
    c = res["cancel"]
    assert c["state"] == "cancelled" and not c["staging_left"] and c["new_in_cache"] == [] and c["jobs"] == 0
    assert "cancelled" in c["message"]

    scene_dir = str(work / "scene")
    assert res["saved"]["import"].startswith(os.path.join(scene_dir, "btf") + os.sep)
    assert res["saved"]["images"] and all(p.startswith("//btf/") for p in res["saved"]["images"])
    (n1, f1), (n2, f2) = res["again"]["first"], res["again"]["second"]
    assert n2 != n1 and f2 != f1, res["again"]                            # never the first one's images
    # Blender's numbering on both: "BTF fmf3.001" renders from //btf/BTF_fmf3.001
    assert os.path.basename(f2) == n2.replace(" ", "_") and os.path.basename(f1) == n1.replace(" ", "_"), res["again"]

    assert res["prefs_cache"]["listing"] and res["prefs_cache"]["mats"] == ["BTF fmf3"]

    lib = res["assets"]
    assert os.path.isfile(lib["blend"]) and os.path.isfile(lib["catalogs"])
    assert sorted(res["assets_in_blend"]["materials"]) == sorted(lib["materials"]) and len(lib["materials"]) == 2
    assert set(res["assets_in_blend"]["node_groups"]) >= set(lib["node_groups"]) and lib["node_groups"]
    assert res["assets_left_in_file"] == ["BTF fmf3"]                     # writing the library built nothing here
    cats = open(lib["catalogs"]).read()
    assert "VERSION 1" in cats and all(cid in cats for cid in res["asset_catalogs"]) and res["asset_catalogs"]
    assert res["asset_packed"]
    assert (lib["library"], str(work / "assets")) in [tuple(x) for x in res["asset_libraries"]]

    assert res["types_left"] == [] and res["handlers_diff"] == {} and res["scene_props_left"] == []
    assert res["menus"][0] == res["menus"][1] and not res["timer_left"]
    assert res["menus_on"]["TOPBAR_MT_file_import"] == res["menus"][0]["TOPBAR_MT_file_import"] + 1


def test_osl_and_node_group_btf_materials_in_one_scene(bpy, ext, tmp_path):
    """OSL on (one OSL BTF material) and a real-time BTF material in the same scene: each renders like the
    numpy reference. The sphere makes the node group's view lookups vary per pixel, which is where OIIO's
    MIP filtering (image files under OSL) broke them before their images were packed."""
    import importlib
    from btf_addon.capture import gonio
    from btf_addon.compress import encode, load_methods
    from btf_addon.fileio.imageio import read_exr
    from btf_addon.data.metrics import relative_rmse
    from btf_addon.render import factor_images as fi, reference
    from btf_addon.render.specs import parse_camera, parse_light
    ext.register()
    try:
        S = importlib.import_module("btf_material.shaders.scene")
        AM = importlib.import_module("btf_material.operators.apply_material")
        load_methods()
        W, N, cam, sun = 16, 32, "orbit:40,30,3", "sun:30,60"
        btf = gonio.make_sample("leather", texels=W, seed=3)
        fi.write_factor_images(encode(btf, "fmf", components=4), tmp_path / "fmf")
        ref = reference.render(fi.load_factor_images(tmp_path / "fmf"), scene="sphere", camera=cam, lights=[sun],
                               size=(N, N))
        scene = S.reset()
        (rt_obj,) = S.build_scene_objects(scene, "sphere", W, W)
        (osl_obj,) = S.build_scene_objects(scene, "sphere", W, W)
        if osl_obj.data == rt_obj.data:
            osl_obj.data = rt_obj.data.copy()         # its own material slot
        S.add_camera(scene, parse_camera(cam), W, W)
        S.add_light(scene, parse_light(sun))
        S.setup_render(scene, "cycles", 16, (N, N), 0.01, 0)
        rt = AM.build_material("realtime", str(tmp_path / "fmf"), scene, "BTF rt")
        packed = AM.assign([rt_obj], rt, scene)       # packs at once where the scene is OSL already
        osl = AM.build_material("osl", str(tmp_path / "fmf"), scene, "BTF osl")
        packed += AM.assign([osl_obj], osl, scene)
        assert scene.cycles.shading_system and packed > 0
        assert all(i.packed_file for i in AM._file_images(rt))
        errs = {}
        for shown, hidden in ((rt_obj, osl_obj), (osl_obj, rt_obj)):
            # one sphere at the origin, the other far below it (out of view, never between it and the sun)
            shown.location, hidden.location = (0, 0, 0), (0, 0, -100)
            out = tmp_path / f"{shown.active_material.name}.exr"
            S.render_to(scene, str(out))
            errs[shown.active_material.get("btf_path")] = relative_rmse(ref, read_exr(out)[..., :3])
        print(f"FIG mixed scene (OSL on) vs reference: realtime {errs['realtime']:.4f}, osl {errs['osl']:.4f}")
        assert errs["realtime"] < 0.02 and errs["osl"] < 0.05
    finally:
        ext.unregister()


def test_nothing_is_written_beside_a_read_only_source(bpy, ext, tmp_path, monkeypatch):
    """Apply from a measured BTF whose folder cannot be written: the FMF it needs goes to the add-on cache."""
    import importlib
    from btf_addon.capture import gonio
    from btf_addon.data.btf import write_native
    monkeypatch.setenv("BTF_ADDON_CACHE", str(tmp_path / "cache"))
    lib = tmp_path / "library"
    write_native(gonio.make_sample("plaster", texels=4, seed=2), lib / "plaster")
    ext.register()
    try:
        AM = importlib.import_module("btf_material.operators.apply_material")
        S = importlib.import_module("btf_material.shaders.scene")
        real_access = os.access
        # the library folder reads as read-only (the tests run as a user who could write anywhere)
        monkeypatch.setattr(AM.os, "access",
                            lambda p, mode: False if os.path.abspath(p) == str(lib) else real_access(p, mode))
        plane = S.build_plane(bpy.context.scene, 4, 4)
        mat = AM.apply_btf_material([plane], "realtime", str(lib / "plaster"), bpy.context.scene)
    finally:
        ext.unregister()
    assert sorted(os.listdir(lib)) == ["plaster"]
    folder = mat["btf_factor_dir"]
    assert folder.startswith(str(tmp_path / "cache")) and folder.endswith(".fmf8.factors")
    assert os.path.isfile(os.path.join(folder, "factors.json"))


def test_report_job_and_its_plot_in_an_image(bpy, ext, tmp_path, monkeypatch):
    """The panel's report (a worker ``btf report``) into the material's images folder, then its error-vs-time
    plot loaded as the "BTF report" image at the PNG's own size."""
    import importlib
    from btf_addon.capture import gonio
    from btf_addon.data.btf import write_native
    from btf_addon.fileio.imageio import read_image
    monkeypatch.setenv("BTF_ADDON_CACHE", str(tmp_path / "cache"))
    write_native(gonio.make_sample("plaster", texels=4, seed=2), tmp_path / "plaster")
    ext.register()
    try:
        S = importlib.import_module("btf_material.shaders.scene")
        IM = importlib.import_module("btf_material.operators.import_btf")
        PN = importlib.import_module("btf_material.operators.panel")
        plane = S.build_plane(bpy.context.scene, 4, 4)
        plane.select_set(True)
        bpy.context.view_layer.objects.active = plane
        mat, _ = IM.start_import(bpy.context, str(tmp_path / "plaster"), "realtime", "fmf", {"components": 2})
        assert PN.report_png(mat) is None
        job = PN.start_quick_report(bpy.context, mat, wait=True, methods="fmf:c=1,fmf:c=2", max_pairs=64)
        assert job.snapshot()["state"] == "done", job.snapshot()
        png = PN.report_png(mat)
        assert png == os.path.join(mat["btf_import"], "report", "report.png")
        rows = json.load(open(os.path.join(mat["btf_report"], "report.json")))
        assert len(rows["rows"] if isinstance(rows, dict) else rows) == 2
        assert bpy.ops.btf.show_report_plot() == {"FINISHED"}           # finds the material's plot itself
        h, w = read_image(png).shape[:2]
        assert tuple(bpy.data.images["BTF report"].size) == (w, h)
    finally:
        ext.unregister()


def test_apply_fits_in_a_worker_then_builds(bpy, ext, tmp_path):
    """Apply BTF material (native closures from a measured BTF) in the UI: the closure fit runs in a worker
    process, the material is built when it ends; a second apply finds the fit and builds at once."""
    import importlib
    import time
    from btf_addon.capture import gonio
    from btf_addon.data.btf import write_native
    write_native(gonio.make_sample("plaster", texels=4, seed=2), tmp_path / "plaster")
    ext.register()
    try:
        S = importlib.import_module("btf_material.shaders.scene")
        W = importlib.import_module("btf_material.operators.worker")
        plane = S.build_plane(bpy.context.scene, 4, 4)
        plane.select_set(True)
        bpy.context.view_layer.objects.active = plane
        src = str(tmp_path / "plaster")
        assert bpy.ops.btf.apply_material(path="CLOSURES", directory=src, mode="ASYNC") == {"FINISHED"}
        assert len(W.running_jobs()) == 1 and not plane.material_slots     # nothing built yet
        t0 = time.time()
        while W.running_jobs() and time.time() - t0 < 300:
            W.tick()
            time.sleep(0.05)
        mat = plane.material_slots[0].material
        assert mat.get("btf_path") == "closures" and mat["btf_source"] == src
        assert (tmp_path / "plaster.closure" / "closure.json").is_file()
        assert json.load(open(tmp_path / "plaster.closure" / "import.json"))["method"] == "closure"   # the worker's
        assert bpy.ops.btf.apply_material(path="CLOSURES", directory=src, mode="ASYNC") == {"FINISHED"}
        assert not W.running_jobs() and plane.material_slots[0].material != mat       # built at once
    finally:
        ext.unregister()
