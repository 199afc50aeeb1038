"""Packing a factor folder for a scene (btf_addon/workflow/pack.py, shaders/scene_analysis.py; issue 11 §4).

The truth: the unpacked folder rendered from the same cameras — by the numpy reference renderer
(``render/reference.py``, which evaluates ``LoadedFactors.decode_points``, the shader's emulation)
and by one real Cycles OSL render — and the independent decode of both folders at measured pairs.
"""
import importlib
import json
import os

import numpy as np
import pytest

from btf_addon.capture import gonio
from btf_addon.workflow import pack
from btf_addon.cli import main as cli_main
from btf_addon.compress import encode, load_methods
from btf_addon.errors import BTFError
from btf_addon.render import factor_images as fi
from btf_addon.render import reference as ref
from btf_addon.render.specs import parse_camera, parse_light
from render_helpers import rel_rmse

N = 16
SUN = "sun:30,40"


@pytest.fixture(scope="module")
def fmf(tmp_path_factory):
    """A 16² leather BTF (UBO2003 81 × 81) as FMF factor images (8 components + the quantizer's bias term)."""
    d = tmp_path_factory.mktemp("pack")
    btf = gonio.make_sample("leather", texels=N, seed=3)
    load_methods()
    fi.write_factor_images(encode(btf, "fmf", components=8), d / "fmf")
    return {"btf": btf, "dir": d, "fmf": str(d / "fmf")}


def _pack(src, out, camera, size, budget=0.0, lights=(SUN,), **kw):
    a = pack.reference_analysis(src, cameras=[camera], lights=list(lights), size=size)
    return a, pack.pack_factors(src, a, "BTF", out, error_budget=budget, **kw)


def test_near_normal_camera_drops_grazing_views_and_renders_the_same(fmf, tmp_path):
    """top-ortho sees every point at θ_v = 0: only the views around the normal stay; the reference
    render from that camera is bit-identical (the kept lookup texels are the full folder's)."""
    out = str(tmp_path / "packed")
    _, r = _pack(fmf["fmf"], out, "top-ortho", (N, N))
    lp = fi.load_factor_images(out)
    theta = np.degrees(lp.views.theta)
    print(f"FIG top-ortho: views kept {r['views']['kept']}/81, θ ≤ {theta.max():.0f}°, "
          f"bytes {r['bytes']['before']} → {r['bytes']['after']}")
    assert r["views"]["kept"] < 81 and theta.max() <= 15.0 + 1e-6
    assert r["seen_theta_deg"][1] < 1e-3
    assert r["bytes"]["after"] < r["bytes"]["before"]
    full = ref.render(fi.load_factor_images(fmf["fmf"]), "plane", "top-ortho", [SUN], size=(N, N))
    packed = ref.render(lp, "plane", "top-ortho", [SUN], size=(N, N))
    assert np.array_equal(full, packed) and full.max() > 0
    assert r["render_error"]["rel_rmse"] == 0.0
    # a grazing camera needs the grazing views the frontal one dropped
    _, rg = _pack(fmf["fmf"], str(tmp_path / "grazing"), "orbit:70,-90,3", (32, 24))
    kept = np.degrees(fi.load_factor_images(str(tmp_path / "grazing")).views.theta)
    assert rg["seen_theta_deg"][1] > 60 and kept.max() >= 60


def test_oblique_camera_renders_the_same_at_other_lights(fmf, tmp_path):
    """An orbit camera: the dropped views are not used by any pixel, under any light (the light
    lookup is untouched), so the reference render of the packed folder equals the full one."""
    out = str(tmp_path / "packed")
    cam = "orbit:35,20,2.5"
    _, r = _pack(fmf["fmf"], out, cam, (32, 24))
    assert 0 < r["views"]["kept"] < 81
    lights = [SUN, "point:0.5,-0.4,1.2,40", "sun:75,200,2"]
    full = ref.render(fi.load_factor_images(fmf["fmf"]), "plane", cam, lights, size=(32, 24))
    packed = ref.render(fi.load_factor_images(out), "plane", cam, lights, size=(32, 24))
    assert full.max() > 0 and np.array_equal(full, packed)


def test_far_camera_drops_fine_mips(fmf, tmp_path):
    """A far camera (≈ 4 texels per pixel) reads MIP level ≥ 1 only: level 0 is left out, the packed
    level 0 is 8² (or coarser), and its render at the footprint's levels matches the full folder's
    (the levels were re-derived from half floats: within half precision)."""
    near, far = str(tmp_path / "near"), str(tmp_path / "far")
    _, rn = _pack(fmf["fmf"], near, "top-ortho", (N, N))
    _, rf = _pack(fmf["fmf"], far, "orbit:20,-90,3", (8, 8))
    print(f"FIG far camera: min footprint {rf['footprint_texels']['min_minor']:.2f} texels/px, levels dropped "
          f"{rf['mip']['dropped_levels']}, spatial {rf['mip']['spatial_after']}, bytes {rf['bytes']['after']}, "
          f"render error {rf['render_error']['rel_rmse']:.1e}")
    assert rn["mip"]["dropped_levels"] == 0 and rn["mip"]["spatial_after"] == [N, N]
    assert rf["mip"]["dropped_levels"] >= 1
    assert rf["mip"]["spatial_after"][0] == N >> rf["mip"]["dropped_levels"]
    lp = fi.load_factor_images(far)
    assert (lp.width, lp.height) == tuple(rf["mip"]["spatial_after"])
    assert rf["render_error"]["pixels"] > 4 and rf["render_error"]["rel_rmse"] < 2e-3
    # no mip drop wanted: level 0 stays
    _, rk = _pack(fmf["fmf"], str(tmp_path / "keep"), "orbit:20,-90,3", (8, 8), drop_mips=False)
    assert rk["mip"]["dropped_levels"] == 0


def test_dropped_components_stay_within_the_budget(fmf, tmp_path):
    """Components are dropped up to the budget: the relative RMSE of the packed folder against the
    full one, decoded independently (the shader's emulation) at every kept measured pair and texel, is
    within it and is what pack.json reports."""
    full = fi.load_factor_images(fmf["fmf"])
    uv = fi.texel_uv(N, N)
    budget = 0.08
    out = str(tmp_path / "packed")
    _, r = _pack(fmf["fmf"], out, "orbit:35,20,2.5", (32, 24), budget=budget)
    lp = fi.load_factor_images(out)
    kept = np.asarray(r["views_kept"])
    V = np.repeat(full.views.vectors[kept], len(full.lights), axis=0)
    L = np.tile(full.lights.vectors, (len(kept), 1))
    a, b = full.decode(V, L, uv), lp.decode(V, L, uv)
    err = float(np.sqrt(((a - b) ** 2).sum() / (a ** 2).sum()))
    print(f"FIG budget {budget}: components {r['components']['kept']}/{r['components']['before']}, "
          f"measured {err:.4f} (pack.json {r['components']['measured_rel_rmse']:.4f}), "
          f"render error {r['render_error']['rel_rmse']:.4f}")
    assert r["components"]["kept"] < r["components"]["before"] == 9
    assert lp.J == r["components"]["kept"]
    assert 0 < err <= budget
    assert abs(err - r["components"]["measured_rel_rmse"]) <= 0.02 * err
    # the next weaker budget would have been broken by one more term: the count is the most the budget allows
    _, r2 = _pack(fmf["fmf"], str(tmp_path / "tight"), "orbit:35,20,2.5", (32, 24), budget=err * 0.999)
    assert r2["components"]["kept"] > r["components"]["kept"]


def test_raw_pair_sets_drop_their_images(tmp_path):
    """The raw table (a spatial set per measured pair): the dropped views' images are left out of the
    atlas and the render is unchanged up to half-float rounding (the term scale is re-derived from the
    kept images, whose maximum is smaller: the half values are rounded once more, ≤ 2⁻¹¹ relative)."""
    n = 4
    raw = str(tmp_path / "raw")
    fi.write_factor_images(gonio.make_sample("leather", texels=n, seed=3), raw, mips=False)
    out = str(tmp_path / "packed")
    _, r = _pack(raw, out, "top-ortho", (n, n))
    lp = fi.load_factor_images(out)
    assert lp.manifest["model"]["n_sets"] == r["views"]["kept"] * 81 < 81 * 81
    full = ref.render(fi.load_factor_images(raw), "plane", "top-ortho", [SUN, "sun:60,10"], size=(n, n))
    packed = ref.render(lp, "plane", "top-ortho", [SUN, "sun:60,10"], size=(n, n))
    assert full.min() > 0 and np.abs(packed / full - 1).max() < 2 ** -10
    assert r["bytes"]["after"] < 0.8 * r["bytes"]["before"]


def test_a_pack_that_drops_nothing_keeps_the_original_files(fmf, tmp_path):
    """Every view kept, level 0 needed (a texel per pixel), no term within a zero budget: the packed folder
    holds the original files byte for byte (no re-written manifest, no re-derived MIP levels), the same
    bytes, and the report says there was nothing to drop; one dropped view writes a new folder again."""
    import filecmp
    import shutil
    # a private copy of the factor files: the module's folder also collects what other tests leave in it
    # (an OSL material's env tables), which folder_bytes counts, and which tests run before this one varies
    names = [fi.MANIFEST] + fi.factor_files(fi.load_factor_images(fmf["fmf"]).manifest)
    src = tmp_path / "src"
    src.mkdir()
    for n in names:
        shutil.copyfile(os.path.join(fmf["fmf"], n), src / n)
    src = str(src)
    out = str(tmp_path / "same")
    _, r = _pack(src, out, "top-ortho", (N, N), drop_views=False)
    assert r["nothing_dropped"] is True
    assert r["views"]["kept"] == 81 and r["mip"]["dropped_levels"] == 0 and r["components"]["dropped"] == 0
    assert sorted(os.listdir(out)) == sorted(names + [pack.PACK_MANIFEST])
    match, mismatch, errors = filecmp.cmpfiles(src, out, names, shallow=False)
    assert mismatch == [] and errors == [] and len(match) == len(names)
    assert r["bytes"]["after"] == r["bytes"]["before"] == sum(os.path.getsize(os.path.join(out, n)) for n in names)
    assert r["render_error"]["rel_rmse"] == 0.0
    assert "nothing to drop" in pack.format_report(r)
    fi.check_factor_files(out)
    _, r2 = _pack(src, str(tmp_path / "dropped"), "top-ortho", (N, N))
    assert r2["nothing_dropped"] is False and r2["views"]["kept"] < 81
    assert "nothing to drop" not in pack.format_report(r2)


def test_bad_analysis_and_invisible_material(fmf, tmp_path):
    p = tmp_path / "a.json"
    p.write_text(json.dumps({"format": "something else"}))
    with pytest.raises(BTFError, match="not a scene analysis"):
        pack.read_analysis(str(p))
    a = pack.reference_analysis(fmf["fmf"], cameras=["orbit:35,20,2.5"], size=(8, 8))
    a["views"][0]["hits"]["BTF"] = {"pixel": []}
    with pytest.raises(BTFError, match="no camera view shows it"):
        pack.pack_factors(fmf["fmf"], a, "BTF", str(tmp_path / "x"))
    assert not os.path.exists(tmp_path / "x")
    assert pack.pack_scene(a, str(tmp_path / "y"))["BTF"]["status"] == "not visible"


def test_cli_pack_from_an_analysis_json(fmf, tmp_path, capsys):
    a = pack.reference_analysis(fmf["fmf"], cameras=["top-ortho"], lights=[SUN], size=(N, N))
    p = tmp_path / "scene.json"
    p.write_text(json.dumps(a))
    out = tmp_path / "out"
    assert cli_main(["pack", str(p), fmf["fmf"], "--out", str(out), "--budget", "0"]) == 0
    text = capsys.readouterr().out
    assert "views kept" in text and "saved" in text
    rep = json.loads((out / pack.PACK_MANIFEST).read_text())
    assert rep["format"] == pack.PACK_FORMAT and rep["bytes"]["after"] < rep["bytes"]["before"]
    fi.check_factor_files(str(out))
    assert cli_main(["pack", str(tmp_path / "missing.json"), "--out", str(tmp_path / "o2")]) == 2


# ---------------------------------------------------------------------------------------------------
# Blender side
# ---------------------------------------------------------------------------------------------------

@pytest.fixture
def shaders(bpy, ext):
    for m in ("scene", "osl_material", "lights", "scene_analysis"):
        importlib.import_module(f"{ext.__name__}.shaders.{m}")
    importlib.import_module(f"{ext.__name__}.shaders").register()
    return ext.shaders


def _plane_scene(sh, factor_dir, camera, size, lights=(SUN,)):
    S = sh.scene
    scn = S.reset()
    obj = S.build_plane(scn, N, N)
    S.add_camera(scn, parse_camera(camera))
    for spec in lights:
        S.add_light(scn, parse_light(spec))
    S.setup_render(scn, "cycles", 4, size)
    # Cycles renders and packing only: no EEVEE output (most of an OSL material's build; test_engine_outputs has it)
    mat = sh.osl_material.build_osl_material("BTF", factor_dir, scn, eevee=None)
    obj.data.materials.append(mat)
    return scn, obj


def test_blender_analysis_matches_the_analytic_scene(shaders, fmf):
    """The ray-cast analysis of the Blender plane scene equals the analytic one (positions, normals,
    tangents, UVs, UV derivatives per render pixel) for an orthographic and a perspective camera."""
    for cam, size in (("top-ortho", (N, N)), ("orbit:35,20,2.5", (40, 30))):
        scn, _ = _plane_scene(shaders, fmf["fmf"], cam, size)
        a = shaders.scene_analysis.analyse(scn)
        assert len(a["views"]) == 1 and a["world"]["gives_light"] is False
        assert [lt["kind"] for lt in a["views"][0]["lights"]] == ["SUN"]
        assert a["materials"]["BTF"]["visible_objects"] == ["BTF Plane"]
        b = pack.reference_analysis(fmf["fmf"], cameras=[cam], lights=[SUN], size=size, grid=a["views"][0]["grid"])
        ha, hb = a["views"][0]["hits"]["BTF"], b["views"][0]["hits"]["BTF"]
        # pixels whose centre lies within 1e-6 of the plane's edge may go either way
        pa, pb = set(ha["pixel"]), set(hb["pixel"])
        assert len(pa ^ pb) <= 0.02 * len(pb) and len(pb) > 100
        ia = {p: i for i, p in enumerate(ha["pixel"])}
        ib = {p: i for i, p in enumerate(hb["pixel"])}
        both = sorted(pa & pb)
        for f in ("P", "N", "T", "uv", "duv_dx", "duv_dy"):
            x = np.array(ha[f])[[ia[p] for p in both]]
            y = np.array(hb[f])[[ib[p] for p in both]]
            assert np.abs(x - y).max() < 1e-5, (cam, f)


@pytest.mark.parametrize("path", ["osl", "realtime"])
def test_cycles_render_of_the_packed_folder_is_the_same(shaders, ext, fmf, tmp_path, path):
    """One real Cycles render from the scene's own camera, full vs packed (views dropped, components
    kept), through the OSL shader and the real-time node group (SVM): identical within noise."""
    from btf_addon.fileio.imageio import read_exr
    AM = importlib.import_module(f"{ext.__name__}.operators.apply_material")
    cam, size = "orbit:35,20,2.5", (32, 24)
    scn, obj = _plane_scene(shaders, fmf["fmf"], cam, size)
    if path != "osl":
        AM.apply_btf_material([obj], path, fmf["fmf"], scn, name="BTF", eevee=False)
    reports, _ = shaders.scene_analysis.pack_blend_scene(scn, str(tmp_path / "packed"), error_budget=0.0)
    assert len(reports) == 1            # the material on the plane (the replaced one is on no object)
    rep = next(iter(reports.values()))
    assert rep["status"] == "ok" and 0 < rep["views"]["kept"] < 81
    imgs = []
    for folder in (fmf["fmf"], rep["out"]):
        AM.apply_btf_material([obj], path, folder, scn, name=f"BTF {len(imgs)}", eevee=False)
        scn.cycles.shading_system = path == "osl"
        p = str(tmp_path / f"r{len(imgs)}.exr")
        shaders.scene.render_to(scn, p)
        imgs.append(read_exr(p)[..., :3])
    mask = imgs[0].sum(-1) > 0
    err = rel_rmse(imgs[1], imgs[0], mask)
    print(f"FIG Cycles {path} full vs packed ({rep['views']['kept']}/81 views, {rep['bytes']['after']} of "
          f"{rep['bytes']['before']} bytes): rel RMSE {err:.2e} over {mask.sum()} px")
    assert mask.sum() > 100 and err < 5e-3


def test_no_world_light_no_env_data_and_sun_only_shader(shaders, fmf, tmp_path):
    """A black world: no environment table in the packed folder, no env block in its shader; sun
    lights only: the generated source has no point/spot/area code and compiles. A plain-colour
    world: the env table is written (named as osl_material caches it) and the shader samples it."""
    om = shaders.osl_material
    scn, obj = _plane_scene(shaders, fmf["fmf"], "top-ortho", (N, N), lights=(SUN, "sun:60,120,0.5"))
    reports, a = shaders.scene_analysis.pack_blend_scene(scn, str(tmp_path / "dark"), error_budget=0.0)
    rep = reports["BTF"]
    files = os.listdir(rep["out"])
    assert not any(f.startswith("env_") for f in files) and rep["env"]["table"] is None
    src = open(os.path.join(rep["out"], shaders.scene_analysis.OSL_NAME)).read()
    assert "// light 0: SUN" in src and "// light 1: SUN" in src
    for absent in ("POINT", "SPOT", "AREA", "4 * M_PI * d2", "f_env", "environment"):
        assert absent not in src, absent
    import bpy
    text = bpy.data.texts.new("packed.osl")
    text.write(src)
    from btf_material.shaders.compat import new_material
    node = new_material("compile").node_tree.nodes.new("ShaderNodeScript")
    node.mode = "INTERNAL"
    node.script = text
    om.compile_node(node)
    assert {"L0_zaxis", "L1_zaxis"} <= {s.name for s in node.inputs} and "L0_pos" not in node.inputs
    # a lit world: the table is there, and the material built on the packed folder finds it (no recompute)
    from btf_material.shaders.compat import new_world
    w = new_world("lit")
    bg = next(n for n in w.node_tree.nodes if n.bl_idname == "ShaderNodeBackground")
    bg.inputs["Color"].default_value = (0.3, 0.4, 0.5, 1.0)
    scn.world = w
    reports, a = shaders.scene_analysis.pack_blend_scene(scn, str(tmp_path / "lit"), error_budget=0.0)
    rep = reports["BTF"]
    assert a["world"]["gives_light"] and rep["env"]["table"] in os.listdir(rep["out"])
    assert "f_env" in open(os.path.join(rep["out"], shaders.scene_analysis.OSL_NAME)).read()
    before = set(os.listdir(rep["out"]))
    om.build_osl_material("BTF lit", rep["out"], scn)
    assert set(os.listdir(rep["out"])) == before


@pytest.mark.bpy
def test_batch_packs_by_default_for_its_shots(fmf, tmp_path):
    """A batch packs each material for its own shots (turntable turns included) before rendering:
    the summary reports bytes saved and the measured render error; --no-pack keeps the full folder."""
    from btf_addon.workflow import batch as B
    job = {"materials": [{"name": "lea", "factors": fmf["fmf"]}],
           "shots": [{"name": "front", "camera": "orbit:60,-90,2.6"}],
           "turntable": {"frames": 2, "camera": "orbit:55,-60,2.6"}, "resolution": [32, 24], "samples": 2,
           "pack_budget": 0.08, "out": str(tmp_path / "out")}
    (tmp_path / "job.json").write_text(json.dumps(job))
    summary = B.run_batch(str(tmp_path / "job.json"))
    assert summary["ok"], summary
    pk = summary["materials"][0]["pack"]
    print(f"FIG batch pack: {pk}")
    # a cushion seen from around shows every view (its silhouettes the grazing ones); the budget drops terms
    assert pk and pk["bytes_after"] < pk["bytes_before"] and pk["views_kept"] <= pk["views"]
    assert pk["components_kept"] < pk["components"]
    assert pk["render_rel_rmse"] is not None and 0 < pk["render_rel_rmse"] <= 0.08
    rep = json.loads(open(os.path.join(pk["folder"], pack.PACK_MANIFEST)).read())
    assert [v["name"] for v in rep["analysis"]["views"]] == ["front", "turn000", "turn001"]
    assert all(os.path.isfile(s["png"]) for s in summary["shots"])
    assert B.load_job(str(tmp_path / "job.json"), pack=False)["pack"] is False
    assert B.load_job(str(tmp_path / "job.json"))["pack"] is True


@pytest.mark.bpy
def test_pack_operator_rebuilds_the_material_on_the_packed_folder(bpy, ext, fmf, tmp_path, monkeypatch):
    """Material › BTF › Pack for This Scene: the material is re-built on a packed folder (views dropped),
    the full material is kept, the sub-panel sits under the BTF panel; Undo-able, errors reported."""
    monkeypatch.setenv("BTF_ADDON_CACHE", str(tmp_path / "cache"))
    ext.register()
    try:
        sh = ext.shaders
        for m in ("scene", "osl_material", "scene_analysis"):
            importlib.import_module(f"{ext.__name__}.shaders.{m}")
        scn, obj = _plane_scene(sh, fmf["fmf"], "top-ortho", (N, N))
        mat = obj.material_slots[0].material
        assert bpy.types.BTF_PT_pack.bl_parent_id == "BTF_PT_material"
        with bpy.context.temp_override(material=mat, scene=scn):
            assert bpy.ops.btf.pack_scene(error_budget=0.0) == {"FINISHED"}
        new = obj.material_slots[0].material
        info = json.loads(new["btf_pack"])
        assert new.name == "BTF" and "BTF (full)" in bpy.data.materials
        assert new["btf_factor_dir"] == info["folder"] != fmf["fmf"]
        assert info["views_kept"] < 81 and info["bytes_after"] < info["bytes_before"]
        assert fi.load_factor_images(info["folder"]).NV == info["views_kept"]
        # a scene without a camera: one clear error, nothing changed
        bpy.data.objects.remove(scn.camera)
        with bpy.context.temp_override(material=new, scene=scn):
            with pytest.raises(RuntimeError, match="no camera"):
                bpy.ops.btf.pack_scene()
        assert obj.material_slots[0].material == new
    finally:
        ext.unregister()
    assert not hasattr(bpy.types, "BTF_PT_pack")


def test_cli_pack_a_blend_file(shaders, fmf, tmp_path):
    """``btf pack scene.blend --out DIR``: the .blend's BTF materials, analysed from its cameras."""
    import bpy
    _plane_scene(shaders, fmf["fmf"], "top-ortho", (N, N))
    blend = str(tmp_path / "scene.blend")
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    out = tmp_path / "packed"
    assert cli_main(["pack", blend, "--out", str(out), "--json"]) == 0
    rep = json.loads((out / "BTF" / pack.PACK_MANIFEST).read_text())
    assert rep["views"]["kept"] < 81 and rep["analysis"]["views"][0]["camera"] == "BTF Camera"
    fi.check_factor_files(str(out / "BTF"))


def test_animated_camera_is_analysed_at_every_frame(shaders, fmf):
    """A camera keyframed from overhead (frame 1) to 50° off (frame 5): the analysis evaluates every frame
    of the range (the view directions of the later frames reach θ ≈ 50°; frame 1's stay near the normal)."""
    S = shaders.scene
    scn, _ = _plane_scene(shaders, fmf["fmf"], "orbit:0,-90,2.5", (24, 24))
    cam = scn.camera
    later = S.add_camera(scn, parse_camera("orbit:50,-90,2.5"))
    scn.camera = cam
    for f, src in ((1, cam.matrix_world.copy()), (5, later.matrix_world.copy())):
        cam.matrix_world = src
        cam.keyframe_insert("location", frame=f)
        cam.keyframe_insert("rotation_euler", frame=f)
    scn.collection.objects.unlink(later)
    scn.frame_start, scn.frame_end = 1, 5
    a = shaders.scene_analysis.analyse(scn)
    assert a["frames"] == [1, 2, 3, 4, 5] and len(a["views"]) == 5
    theta = {}
    for v in a["views"]:
        sub = {"format": a["format"], "views": [v], "materials": a["materials"]}
        d = pack.seen_view_dirs(sub, "BTF", between=False)
        theta[v["frame"]] = float(np.degrees(np.arccos(np.clip(d[:, 2], -1, 1))).max())
    print(f"FIG animated camera: max seen θ per frame {theta}")
    assert theta[1] < 25 and 40 < theta[5] < 75 and theta[1] < theta[3] < theta[5]


@pytest.mark.parametrize("method,params", [("quilt", {"patch": 8, "overlap": 2}), ("wang", {"tile": 8})])
def test_coverage_id_map_is_carried_over(fmf, tmp_path, method, params):
    """A folder with a synthesized coverage (a quilt ID map over a 32² output grid, or Wang tiles with the
    node groups' cell table): every map image goes along, the spatial levels stay (the map addresses
    them), views are still dropped, the render is the same."""
    from btf_addon.data.btf import write_native
    from btf_addon.render import coverage_attach as ca
    from btf_addon.render.coverage_images import coverage_files
    from btf_addon.synth.cli import run_synth
    write_native(fmf["btf"], tmp_path / "leather")
    run_synth(str(tmp_path / "leather"), method, 32, 32, out=str(tmp_path / "syn"), params=params)
    src = str(tmp_path / "cov")
    import shutil
    shutil.copytree(fmf["fmf"], src)
    ca.attach_coverage(src, str(tmp_path / "syn"))
    out = str(tmp_path / "packed")
    _, r = _pack(src, out, "top-ortho", (8, 8))          # 4 output texels per pixel: level 0 would go
    lp, lf = fi.load_factor_images(out), fi.load_factor_images(src)
    assert r["mip"]["coverage_kept"] and r["mip"]["dropped_levels"] == 0
    assert lp.manifest["coverage"]["file"] == lf.manifest["coverage"]["file"] and lp.coverage is not None
    assert len(lp.levels) == len(lf.levels) and r["views"]["kept"] < 81
    names = coverage_files(lf.manifest["coverage"])
    assert len(names) == (2 if method == "wang" else 1)
    for fn in names:                                     # byte for byte, and named with its checksum
        assert open(os.path.join(out, fn), "rb").read() == open(os.path.join(src, fn), "rb").read()
        assert fn in lp.manifest["files"]
    fi.check_factor_files(out)
    full = ref.render(lf, "plane", "top-ortho", [SUN], size=(32, 32))
    packed = ref.render(lp, "plane", "top-ortho", [SUN], size=(32, 32))
    assert full.max() > 0 and np.array_equal(full, packed)
