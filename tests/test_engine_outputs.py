"""Every BTF material carries an output for each engine (issue 21 item 6): an OSL material renders the exact
real-time group in EEVEE (which has no OSL) and still OSL in Cycles; the panel's line and the guard's
warnings say what each engine shows; the real-time group's faces away from the sun are lit by the world.

Truth is the numpy reference (``btf_addon.render.reference``) of the factor images themselves
(``LoadedFactors``, what both the OSL shader and the real-time group evaluate). Tiny: an 8² FMF-4,
16² px plane / 24² px sphere on a floor, 2 EEVEE renders in the file.
"""
import math

import numpy as np
import pytest

from btf_addon.fileio.imageio import read_exr
from btf_addon.render import factor_images as fi
from btf_addon.render import reference as ref
from btf_addon.render.cli import parse_camera, parse_light
from render_helpers import blender_module as _mod, fmf_sample, rel_rmse

pytestmark = pytest.mark.bpy
N = 8
ORBIT = "orbit:40,30,2.2"
SUN = "sun:30,200,2"


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    return fmf_sample(tmp_path_factory.mktemp("engines"), "plaster", N)


def _interior(camera, size):
    """Plane pixels whose centre ray hits away from the rim (a silhouette pixel is a coverage question)."""
    o, d = ref.camera_rays(parse_camera(camera), size)
    hit, _, uv, _ = ref.intersect("plane", o, d, N, N)
    return (hit & np.all((uv > 0.01) & (uv < 0.99), axis=1)).reshape(size[1], size[0])


def _render(scene, engine, path, samples=4, size=(16, 16), osl=True, bounces=None):
    """Render to ``path`` (EXR) and read it back; Cycles with the OSL shading system or SVM (``osl``)."""
    S = _mod("scene")
    S.setup_render(scene, engine, samples, size)
    scene.cycles.shading_system = osl
    if bounces is not None:
        scene.cycles.max_bounces = bounces
    S.render_to(scene, str(path))
    return read_exr(path)[..., :3]


def test_osl_material_renders_the_exact_group_in_eevee_and_osl_in_cycles(bpy, ext, sample):
    S, OM, G = _mod("scene"), _mod("osl_material"), _mod("guard")
    scene = S.reset()
    plane = S.build_plane(scene, N, N)
    S.add_camera(scene, parse_camera(ORBIT))
    S.add_light(scene, parse_light(SUN))
    mat = OM.build_osl_material("BTF", sample["fdir"], scene)
    plane.data.materials.append(mat)
    assert G.engine_source(mat, "CYCLES") == "osl" and G.engine_source(mat, "EEVEE") == "realtime"
    assert G.engine_summary(mat) == "Cycles: OSL (CPU only) · EEVEE: exact node group"
    assert bool(mat[OM.EEVEE_PROP]) and OM.eevee_factor_dir(mat) == sample["fdir"]
    emu = ref.render(sample["lf"], "plane", ORBIT, [SUN], size=(16, 16))
    m = _interior(ORBIT, (16, 16))
    eevee = _render(scene, "eevee", sample["tmp"] / "osl_eevee.exr")
    cycles = _render(scene, "cycles", sample["tmp"] / "osl_cycles.exr")
    e_eevee, e_cycles = rel_rmse(eevee, emu, m), rel_rmse(cycles, emu, m)
    print(f"FIG OSL material vs its factors' reference: EEVEE (exact group) {e_eevee:.4f}, Cycles (OSL) "
          f"{e_cycles:.4f}; surface mean {eevee[m].mean():.4f} / {cycles[m].mean():.4f} / truth {emu[m].mean():.4f}")
    # EEVEE: the real-time group's tolerance of test_nodegroups.test_both_groups_in_eevee (GPU bilinear
    # filtering of the spatial factors ≈ 2 %, bound 4 %)
    assert e_eevee < 0.04
    # Cycles: the OSL shader evaluates the same factors (4 spp of a sun: pixel-filter footprint only)
    assert e_cycles < 0.02
    # and it is the OSL shader Cycles runs: with OSL off its script node is nothing (black), where the
    # EEVEE output's group would have rendered the picture under SVM
    svm = _render(scene, "cycles", sample["tmp"] / "svm.exr", 1, osl=False)
    assert svm[m].max() < 1e-3 * emu[m].mean(), svm[m].max()
    assert "Open Shading Language is off" in G.engine_warning(mat, scene)


def test_engine_warnings_name_what_renders_black(bpy, ext, sample):
    S, OM, G = _mod("scene"), _mod("osl_material"), _mod("guard")
    scene = S.reset()
    S.build_plane(scene, N, N)
    old = OM.build_osl_material("BTF old", sample["fdir"], scene, eevee=None)   # as materials before item 6
    new = OM.build_osl_material("BTF new", sample["fdir"], scene)
    assert not old[OM.EEVEE_PROP] and OM.eevee_factor_dir(old) is None
    assert G.engine_summary(old) == "Cycles: OSL (CPU only) · EEVEE: nothing (black)"
    S.setup_render(scene, "eevee", 1, (4, 4))
    assert "EEVEE has no OSL" in G.engine_warning(old, scene)
    assert G.engine_warning(new, scene) is None
    S.setup_render(scene, "cycles", 1, (4, 4))
    assert G.engine_warning(new, scene) is None and G.engine_warning(old, scene) is None
    scene.cycles.device = "GPU"
    assert "OSL needs Cycles' CPU device" in G.engine_warning(new, scene)
    scene.cycles.device = "CPU"
    # the render_pre guard says it once per material and engine, on stderr
    for o in scene.objects:
        o.data.materials.append(old)
    S.setup_render(scene, "eevee", 1, (4, 4))
    assert set(G.warn_engines(scene)) == {"BTF old"}
    # a damaged folder: every engine's output goes magenta, and comes back
    G.mark_broken(new)
    assert G.engine_source(new, "CYCLES") == G.engine_source(new, "EEVEE") == "damaged"
    G.unmark(new)
    assert G.engine_source(new, "CYCLES") == "osl" and G.engine_source(new, "EEVEE") == "realtime"


def test_osl_from_a_measured_btf_gets_an_fmf_group_for_eevee(bpy, ext, sample, tmp_path):
    """A small measured BTF gives OSL its raw table, which the real-time group does not evaluate: the EEVEE
    output gets the FMF-8 the real-time path would make from the same source."""
    from btf_addon.data.btf import write_native
    S, M, OM, G = _mod("scene"), _mod("materials"), _mod("osl_material"), _mod("guard")
    src = tmp_path / "measured"
    write_native(sample["btf"], src)
    scene = S.reset()
    mat = M.build_material("osl", str(src), scene, "BTF measured")
    lf = fi.load_factor_images(mat["btf_factor_dir"])
    assert lf.manifest["model"]["set_mode"] == "pair"                     # OSL: the raw table
    assert OM.eevee_factor_dir(mat).endswith(".fmf8.factors")
    assert fi.load_factor_images(OM.eevee_factor_dir(mat)).manifest["method"] == "fmf"
    assert G.engine_summary(mat) == "Cycles: OSL (CPU only) · EEVEE: exact node group"
    # the EEVEE group follows the world (world_light.refresh, as the depsgraph / render_pre handlers call it)
    WL = _mod("world_light")
    # what shaders.register() installs: a group without world inputs is rebuilt with them
    _mod("lights").set_realtime_loader(lambda: _mod("nodegroups"))
    w = _mod("compat").new_world("Flat grey")
    if bpy.app.version < (5, 0, 0):
        w.use_nodes = True
    next(n for n in w.node_tree.nodes if n.bl_idname == "ShaderNodeBackground").inputs["Color"].default_value = \
        (0.4, 0.4, 0.4, 1.0)
    scene.world = w
    assert WL.stale(mat, scene)
    assert mat.name in WL.refresh(scene)
    assert not WL.stale(mat, scene) and "not updated" not in mat.get(WL.NOTES_PROP, "")
    group = mat.node_tree.nodes[OM.EEVEE_NODE]
    assert tuple(group.inputs["SH0"].default_value)[:3] != (0.0, 0.0, 0.0)      # the grey world's SH band 0


def test_osl_from_a_full_rank_dfmf_gets_an_fmf8_group_for_eevee_and_a_small_fmf_its_own(bpy, ext, sample, tmp_path):
    """A compressed full-rank DFMF (96 model scalars at 8² texels) is OSL's as it is, but too large for an EEVEE
    group built in seconds (``materials.EEVEE_MAX_SCALARS``): the EEVEE output gets the FMF-8 of the same source,
    and renders it as the numpy reference of that FMF-8 does. A small FMF (the module's FMF-4) keeps its own
    folder for both engines."""
    import time
    from btf_addon.compress import encode
    S, M, OM = _mod("scene"), _mod("materials"), _mod("osl_material")
    src = tmp_path / "dfmf.compressed"
    encode(sample["btf"], "dfmf").save(src)
    scene = S.reset()
    plane = S.build_plane(scene, N, N)
    S.add_camera(scene, parse_camera(ORBIT))
    S.add_light(scene, parse_light(SUN))
    t0 = time.perf_counter()
    mat = M.build_material("osl", str(src), scene, "BTF dfmf")
    print(f"FIG OSL material from a full-rank DFMF (EEVEE output from its FMF-8): {time.perf_counter() - t0:.1f} s")
    osl_dir, eevee_dir = mat["btf_factor_dir"], OM.eevee_factor_dir(mat)
    assert M._model_scalars(osl_dir) > M.EEVEE_MAX_SCALARS                # the OSL shader reads the DFMF itself
    assert fi.load_factor_images(osl_dir).manifest["method"] == "dfmf"
    assert eevee_dir.endswith(".fmf8.factors") and M._model_scalars(eevee_dir) <= M.EEVEE_MAX_SCALARS
    assert fi.load_factor_images(eevee_dir).manifest["method"] == "fmf"
    plane.data.materials.append(mat)
    img = _render(scene, "eevee", tmp_path / "e.exr")
    want = ref.render(fi.load_factor_images(eevee_dir), "plane", ORBIT, [SUN], size=(16, 16))
    err = rel_rmse(img, want, _interior(ORBIT, (16, 16)))
    print(f"FIG EEVEE output of the DFMF material vs the reference of its FMF-8: {err:.4f}")
    assert err < 0.04          # the group's EEVEE tolerance (GPU bilinear filtering), as above
    small = M.build_material("osl", sample["fdir"], scene, "BTF fmf4")
    assert OM.eevee_factor_dir(small) == small["btf_factor_dir"]


def test_realtime_faces_away_from_the_sun_are_lit_by_the_world(bpy, ext, sample):
    """Sphere on a floor, a sun and a uniform grey world: the sphere's pixels facing away from the sun get the
    world's light (not 0), in Cycles and EEVEE, near the reference's level there."""
    S, NG = _mod("scene"), _mod("nodegroups")
    cam, size, sun, grey = "orbit:60,-90,2.4", (24, 24), "sun:50,90,3", 0.5
    scene = S.reset()
    objs = S.build_scene_objects(scene, "sphere+floor", N, N)
    S.add_camera(scene, parse_camera(cam))
    S.add_light(scene, parse_light(sun))
    w = _mod("compat").new_world("Flat grey")
    if bpy.app.version < (5, 0, 0):
        w.use_nodes = True
    bg = next(n for n in w.node_tree.nodes if n.bl_idname == "ShaderNodeBackground")
    bg.inputs["Color"].default_value = (grey, grey, grey, 1.0)
    scene.world = w
    mat = NG.build_realtime_material("BTF", sample["fdir"], 1, scene)
    for o in objs:
        o.data.materials.clear()
        o.data.materials.append(mat)
    env = sample["tmp"] / "grey.exr"
    from btf_addon.fileio.imageio import write_exr
    write_exr(env, np.full((8, 16, 3), grey, np.float32))
    truth = ref.render(sample["lf"], "sphere+floor", cam, [f"env:{env}", sun], size=size)
    o, d = ref.camera_rays(parse_camera(cam), size)
    hit, P, _, F = ref.intersect("sphere+floor", o, d, N, N)
    L = parse_light(sun)
    th, ph = math.radians(L["theta"]), math.radians(L["phi"])
    wl = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
    sphere = hit & (np.abs(np.linalg.norm(P, axis=1) - ref.SPHERE_RADIUS) < 1e-6)
    # away from the sun, and off the silhouette and the floor contact (where occlusion, not light, decides)
    away = (sphere & (F[:, 2] @ wl < -0.2) & (P[:, 2] > -0.3) & (np.einsum("ni,ni->n", F[:, 2], -d) > 0.3))
    away = away.reshape(size[1], size[0])
    assert away.sum() >= 8 and truth[away].min() > 0
    # the level: test_world_light's whole-surface bounds for a uniform world (Cycles 0.30: AO instead of the
    # reference's per-direction visibility, SH truncation) and a soft world in EEVEE (0.45: its AO too)
    for engine, spp, bound in (("cycles", 8, 0.30), ("eevee", 2, 0.45)):
        # SVM (the group's own path) and direct light only, as the reference renders
        img = _render(scene, engine, sample["tmp"] / f"away_{engine}.exr", spp, size, osl=False, bounces=0)
        ratio = img[away].mean() / truth[away].mean()
        print(f"FIG real-time, faces away from the sun, {engine}: min {img[away].min():.4f}, mean/reference "
              f"{ratio:.3f}, rel. RMSE {rel_rmse(img, truth, away):.3f} ({away.sum()} px)")
        assert img[away].min() > 0.05 * truth[away].mean()      # not black (8-bit 0/255 was the issue)
        assert rel_rmse(img, truth, away) < bound
