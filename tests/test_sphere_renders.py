"""A smooth-shaded sphere on a floor under a sun, for every path and engine, against the numpy reference.

A plane hides what curved, low-poly meshes show: the terminator of a smooth-shaded
mesh, frames that turn from pixel to pixel, views changing between neighbouring
pixels. The scene is ``sphere+floor`` (``shaders/scene.py``, the same geometry
analytic in ``btf_addon.render.reference``); the sun grazes the sphere's side seen
by the camera, so its terminator and the shadow it casts on the floor are in view.
Tiny: an 8² corduroy BTF, 40² px, a few samples; 3 EEVEE renders.

Truth is the reference renderer of the model each path renders (factor images through
``LoadedFactors``, the closure fit through ``ClosureFit.eval_points``), on the pixels
whose 3×3 neighbourhood sees one surface in one shadow state: a silhouette or a
shadow edge is a coverage question (mesh vs analytic sphere), not a shading one.
Error budget (measured on this scene, printed as FIG lines with -s; "before" = the code
before these tests):

* OSL, Cycles, 16 × 8 segment sphere: 2.0 % (its smooth normals vs the analytic
  sphere's) and no black pixel in the lit band along the terminator; before the
  shadow-terminator offset 11 of its 66 pixels were black (stair steps along the facets);
* a plain world colour: mean within 0.3 % of the reference (Monte Carlo ±1/√draws per
  pixel); before, every pixel the sun does not reach was black (mean 0.69);
* native closures, Cycles: 0.1 % (blend) / 0.2 % (stochastic, 16 spp) from their model;
  before 7.6 % (the reference interpolated the closures' values over the measured lights
  instead of evaluating them); with 30° tilted fitted normals 0.07 %, before 7.4 %
  (Cycles' bump-map correction darkened them towards the terminator);
* native closures, EEVEE: 1.7 % (its LTC lighting and shadow maps); before 11–12 %
  (GPU MIP selection across the atlas tiles);
* real-time group (no shadows by design: compared where the reference is unshadowed):
  Cycles 0.14 %, EEVEE 0.5 %.
"""
import math

import numpy as np
import pytest

from btf_addon.capture import gonio
from btf_addon.compress import encode, load_methods
from btf_addon.compress.closurefit import write_closure_images
from btf_addon.fileio.imageio import read_exr, write_exr
from btf_addon.render import factor_images as fi
from btf_addon.render import reference as ref
from btf_addon.render.cli import parse_camera, parse_light
from render_helpers import blender_module as _mod, rel_rmse

pytestmark = pytest.mark.bpy

N = 8
SIZE = (40, 40)
CAM = "orbit:60,-90,2.4"
SUN = "sun:40,0,3.14159265"        # strength π: radiance = the BTF value × cos where unshadowed
SEGMENTS = (16, 8)


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    d = tmp_path_factory.mktemp("sph")
    load_methods()
    btf = gonio.make_sample("corduroy", texels=N, seed=1)
    fi.write_factor_images(encode(btf, "fmf", components=4), d / "fmf")
    clo = encode(btf, "closure", iterations=4)
    write_closure_images(clo, d / "closure")
    return {"btf": btf, "closure": clo, "fdir": str(d / "fmf"), "cdir": str(d / "closure"), "tmp": d,
            "factors": fi.load_factor_images(d / "fmf")}


def _regions(light=SUN):
    """Per pixel (H, W): what the centre ray hits (0 nothing, 1 sphere, 2 floor), whether the sun
    is blocked by the scene there, the sun's cosine on the smooth normal, and the mask of pixels
    whose 3×3 neighbourhood shares hit and shadow state."""
    o, d = ref.camera_rays(parse_camera(CAM), SIZE)
    hit, P, uv, F = ref.intersect("sphere+floor", o, d, N, N)
    L = parse_light(light)
    th, ph = math.radians(L["theta"]), math.radians(L["phi"])
    wl = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
    sphere = hit & (np.abs(np.linalg.norm(P, axis=1) - ref.SPHERE_RADIUS) < 1e-6)
    kind = np.where(sphere, 1, np.where(hit, 2, 0))
    cos_l = F[:, 2] @ wl
    blocked = ref.scene_occluded("sphere+floor", P, np.broadcast_to(wl, P.shape), np.full(len(P), np.inf))
    shade = hit & ~blocked & (cos_l > 0)
    H, W = SIZE[1], SIZE[0]
    kind, shade, cos_l = kind.reshape(H, W), shade.reshape(H, W), cos_l.reshape(H, W)
    key = kind * 2 + shade
    same = np.ones((H, W), bool)
    pad = np.pad(key, 1, mode="edge")
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            same &= pad[1 + dy:1 + dy + H, 1 + dx:1 + dx + W] == key
    inner = kind == 1
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            inner = inner & (np.pad(kind, 1)[1 + dy:1 + dy + H, 1 + dx:1 + dx + W] == 1)
    return {"kind": kind, "lit": shade, "cos": cos_l, "same": same & (kind > 0), "inner_sphere": inner}


def _scene(objs_for, lights=(SUN,), world_rgb=None):
    S = _mod("scene")
    scn = S.reset()
    objs = objs_for(S, scn)
    S.add_camera(scn, parse_camera(CAM))
    for spec in lights:
        S.add_light(scn, parse_light(spec))
    if world_rgb is not None:
        import bpy
        w = _mod("compat").new_world("BTF test world")
        if bpy.app.version < (5, 0, 0):
            w.use_nodes = True
        bg = next(n for n in w.node_tree.nodes if n.bl_idname == "ShaderNodeBackground")
        bg.inputs["Color"].default_value = (*world_rgb, 1.0)
        bg.inputs["Strength"].default_value = 1.0
        scn.world = w
    return scn, objs


def _default_objects(S, scn):
    return S.build_scene_objects(scn, "sphere+floor", N, N)


def _low_poly_objects(S, scn):
    # 24 × 12 segments: 15° facets, where a shadow ray from the flat triangle shadows a band of
    # the smoothly shaded sphere along the terminator
    return [S.build_sphere(scn, segments=SEGMENTS), S.build_floor(scn, N, N)]


def _render(sample, scn, objs, mat, engine="cycles", samples=4, svm=True, tag="r"):
    S = _mod("scene")
    S.setup_render(scn, engine, samples, SIZE)
    if engine == "cycles":
        scn.cycles.shading_system = not svm
        # direct light only, as the reference: no floor-to-sphere bounce for the closures
        scn.cycles.max_bounces = 0
    for o in objs:
        o.data.materials.clear()
        o.data.materials.append(mat)
    out = sample["tmp"] / f"{tag}_{engine}.exr"
    S.render_to(scn, str(out))
    return read_exr(out)[..., :3]


def test_osl_on_a_low_poly_sphere_and_floor(bpy, ext, sample):
    """OSL (Cycles): a smooth terminator on a 24 × 12 sphere (shadow rays offset to the smooth
    surface there), the sphere's shadow on the floor, and a plain world colour lighting what the
    sun does not reach."""
    OM = _mod("osl_material")
    reg = _regions()
    truth = ref.render(sample["factors"], "sphere+floor", CAM, [SUN], size=SIZE)
    scn, objs = _scene(_low_poly_objects)
    img = _render(sample, scn, objs, OM.build_osl_material("BTF", sample["fdir"], scn, eevee=None), svm=False, tag="osl")
    m = reg["same"]
    # the terminator band: lit on the smooth sphere up to 15° from grazing, the band a shadow ray
    # from the flat 22.5° facets leaves black along their edges (not the last degree: the pixel
    # footprint straddles the terminator there)
    band = reg["inner_sphere"] & reg["lit"] & (reg["cos"] > 0.02) & (reg["cos"] < 0.25)
    black = band & (img.sum(-1) <= 1e-3 * truth[band].sum(-1).max())
    err = rel_rmse(img, truth, m)
    print(f"FIG osl sphere+floor (16×8 sphere): vs reference {err:.4f}; black in the lit band "
          f"{black.sum()}/{band.sum()} px; floor shadow {(reg['kind'] == 2)[m & ~reg['lit']].sum()} px")
    assert band.sum() > 40 and (m & (reg["kind"] == 2) & ~reg["lit"]).sum() > 20
    assert black.sum() == 0
    assert rel_rmse(img, truth, m) < 0.04
    # the floor's shadow: black exactly where the reference is (no other light)
    shadow = m & (reg["kind"] == 2) & ~reg["lit"]
    assert img[shadow].max() == 0.0

    # a plain world colour (no HDRI) is a uniform environment: it lights the whole sphere
    rgb = (0.20, 0.25, 0.30)
    env = sample["tmp"] / "uniform.exr"
    write_exr(env, np.broadcast_to(np.float32(rgb), (16, 32, 3)).copy())
    truth_w = ref.render(sample["factors"], "sphere+floor", CAM, [SUN, f"env:{env}"], size=SIZE)
    scn, objs = _scene(_default_objects, world_rgb=rgb)
    samples, draws = 16, 4
    img_w = _render(sample, scn, objs, OM.build_osl_material("BTF", sample["fdir"], scn, env_samples=draws, eevee=None),
                    samples=samples, svm=False, tag="osl_world")
    dark = m & ~reg["lit"]
    ratio = img_w[m].mean() / truth_w[m].mean()
    print(f"FIG osl world colour: mean ratio {ratio:.4f}, rel RMSE {rel_rmse(img_w, truth_w, m):.4f}, "
          f"sun-dark px {dark.sum()} min {img_w[dark].sum(-1).min():.4f} (reference {truth_w[dark].sum(-1).min():.4f})")
    assert dark.sum() > 50
    assert img_w[dark].sum(-1).min() > 0.2 * truth_w[dark].sum(-1).min() > 0
    assert abs(ratio - 1) < 0.03
    assert rel_rmse(img_w, truth_w, m) < 2.5 / math.sqrt(samples * draws) + 0.04


def test_native_closures_on_sphere_and_floor_in_cycles(bpy, ext, sample):
    """Both view combinations against the closure model itself on curved surfaces."""
    NG = _mod("nodegroups")
    reg = _regions()
    m = reg["same"]
    errs = {}
    for views, spp in (("blend", 4), ("stochastic", 16)):
        model = ref.render(sample["closure"], "sphere+floor", CAM, [SUN], size=SIZE, closure_views=views)
        scn, objs = _scene(_default_objects)
        img = _render(sample, scn, objs, NG.build_closure_material("BTF", sample["cdir"], views=views), samples=spp,
                      tag=f"cl_{views}")
        errs[views] = rel_rmse(img, model, m)
        assert (m & (reg["kind"] == 2) & ~reg["lit"]).sum() > 20
        assert img[m & ~reg["lit"] & (reg["kind"] == 2)].max() == 0.0
    truth = ref.render(sample["btf"], "sphere+floor", CAM, [SUN], size=SIZE)
    print(f"FIG closures sphere+floor, Cycles: vs model {errs}; model vs BTF {rel_rmse(model, truth, m):.4f}")
    assert errs["blend"] < 0.01
    assert errs["stochastic"] < 0.02


def test_tilted_closure_normals_are_not_bump_corrected(bpy, ext, sample):
    """A closure model whose fitted normals tilt 30° (a Lambertian facet field) renders as its model
    on a sphere: Cycles' bump-map correction (a shadowing factor for closures whose normal departs
    from the smooth one) would darken it towards the terminator, which the BTF does not do."""
    from btf_addon.data.btf import BTF
    from btf_addon.data.sampling import Sampling
    NG = _mod("nodegroups")
    views = Sampling.from_rings([(0, 1, 0), (30, 6, 0), (60, 8, 0)], "t-views")
    lights = Sampling.ubo2003()
    n = np.array([math.sin(math.radians(30)), 0.0, math.cos(math.radians(30))])
    vals = np.maximum(lights.vectors @ n, 0)[None, :, None, None, None] * np.float32([0.6, 0.5, 0.4])
    btf = BTF(np.broadcast_to(vals.astype(np.float32), (len(views), len(lights), 4, 4, 3)).copy(), views, lights,
              cosine_included=True)
    clo = encode(btf, "closure", iterations=4)
    tilt = math.degrees(math.acos(float(clo.params_all()[1][0, 0, 2])))
    cdir = sample["tmp"] / "tilted"
    write_closure_images(clo, cdir)
    model = ref.render(clo, "sphere", CAM, [SUN], size=SIZE, closure_views="blend")
    scn, objs = _scene(lambda S, sc: S.build_scene_objects(sc, "sphere"))
    img = _render(sample, scn, objs, NG.build_closure_material("BTF", str(cdir), views="blend"), tag="tilted")
    reg = _regions()
    # not the last 4° before the terminator: one 96 × 48 facet's tilt, where the mesh (Cycles'
    # own terminator handling) and not the closures decides
    m = reg["inner_sphere"] & (reg["cos"] > math.sin(math.radians(4)))
    err = rel_rmse(img, model, m)
    print(f"FIG tilted closure normals ({tilt:.1f}°) on a sphere, Cycles: vs model {err:.4f}")
    assert tilt > 25
    assert err < 0.01


def test_realtime_group_on_sphere_and_floor_in_cycles(bpy, ext, sample):
    """The real-time group casts no shadows (by design): compared where the scene shadows nothing."""
    NG = _mod("nodegroups")
    reg = _regions()
    m = reg["same"] & (reg["lit"] | (reg["cos"] <= 0))
    emu = ref.render(sample["factors"], "sphere+floor", CAM, [SUN], size=SIZE)
    scn, objs = _scene(_default_objects)
    img = _render(sample, scn, objs, NG.build_realtime_material("BTF", sample["fdir"], 1, scn), tag="rt")
    err = rel_rmse(img, emu, m)
    print(f"FIG real-time sphere+floor, Cycles: vs emulation {err:.4f} over {m.sum()} px")
    assert err < 0.01


def test_node_groups_on_sphere_and_floor_in_eevee(bpy, ext, sample):
    """EEVEE: the closure group in both view combinations (no stripes, blotches or bright texels
    from MIP selection across atlas tiles) and the real-time group."""
    NG = _mod("nodegroups")
    reg = _regions()
    m = reg["same"]
    errs = {}
    for views, spp in (("blend", 2), ("stochastic", 8)):
        model = ref.render(sample["closure"], "sphere+floor", CAM, [SUN], size=SIZE, closure_views=views)
        scn, objs = _scene(_default_objects)
        img = _render(sample, scn, objs, NG.build_closure_material("BTF", sample["cdir"], views=views), "eevee",
                      spp, tag=f"ee_{views}")
        errs[views] = rel_rmse(img, model, m)
    unshadowed = m & (reg["lit"] | (reg["cos"] <= 0))
    emu = ref.render(sample["factors"], "sphere+floor", CAM, [SUN], size=SIZE)
    scn, objs = _scene(_default_objects)
    img = _render(sample, scn, objs, NG.build_realtime_material("BTF", sample["fdir"], 1, scn), "eevee", 1,
                  tag="ee_rt")
    e_rt = rel_rmse(img, emu, unshadowed)
    print(f"FIG EEVEE sphere+floor: closures vs model {errs}, real-time vs emulation {e_rt:.4f}")
    assert max(errs.values()) < 0.04
    assert e_rt < 0.02
