"""The OSL BTF shader in real Cycles CPU renders, against independent truth.

Truth is ``BTF.slice`` (the measured images) and the numpy reference renderer
(``btf_addon.render.reference``), never the shader's own output. Scenes are
tiny (16² texels, 16–32 px, few samples, denoising off).

Error budget used in the bounds (measured on these samples, printed as FIG lines with -s):

* Cycles against the factor-image emulation (``LoadedFactors`` through the
  reference renderer): ≈ 3e-6 (float32 vs float64), up to 3e-3 where a light
  direction falls on a lookup-texel boundary;
* half-float spatial factors vs the measured images: ≈ 0.1 %;
* the 255² direction-lookup images vs exact barycentric interpolation: ≈ 0.6 % at
  unmeasured directions (1.2 % with 128²; 0 at measured ones);
* compression: measured in each test as the reference rendered from the
  factor images against the reference from the uncompressed BTF;
* Monte Carlo: env and area lights only (∝ 1/√(samples · draws)).
"""
import importlib
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from btf_addon.capture import gonio
from btf_addon.data.btf import write_native
from btf_addon.compress import encode, load_methods
from btf_addon.fileio.imageio import read_exr, write_exr
from btf_addon.render import factor_images as fi
from btf_addon.render import reference as ref
from btf_addon.render.cli import parse_camera
from render_helpers import rel_rmse

pytestmark = pytest.mark.bpy

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
N = 16


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    """A 16² leather BTF (UBO2003 81 × 81), its raw factor images and an FMF compression of it."""
    d = tmp_path_factory.mktemp("btf")
    btf = gonio.make_sample("leather", texels=N, seed=3)
    write_native(btf, d / "leather")
    fi.write_factor_images(btf, d / "raw_factors")
    load_methods()
    comp = encode(btf, "fmf", components=8)
    fi.write_factor_images(comp, d / "fmf_factors")
    return {"btf": btf, "dir": d, "raw": str(d / "raw_factors"), "fmf": str(d / "fmf_factors")}


def _scene(ext, kind, camera, size):
    S = ext.shaders.scene
    scn = S.reset()
    obj = S.build_plane(scn, N, N) if kind == "plane" else S.build_sphere(scn)
    S.add_camera(scn, parse_camera(camera))
    return scn, obj


def _render(ext, scn, obj, factor_dir, size, samples, tmp, fresh=False, **mat_kw):
    S = ext.shaders.scene
    S.setup_render(scn, "cycles", samples, size)
    if obj.data.materials and not fresh:
        mat = obj.data.materials[0]
    else:
        obj.data.materials.clear()
        # Cycles renders only: no EEVEE output (its build is most of an OSL material's; test_engine_outputs has it)
        mat = ext.shaders.osl_material.build_osl_material("BTF", factor_dir, scn, **{"eevee": None, **mat_kw})
        obj.data.materials.append(mat)
    out = str(tmp / f"r{len(os.listdir(tmp))}.exr")
    S.render_to(scn, out)
    return read_exr(out)[..., :3], mat


@pytest.fixture
def shaders(bpy, ext):
    import importlib
    for m in ("scene", "osl_material", "lights", "render_job"):
        importlib.import_module(f"{ext.__name__}.shaders.{m}")
    importlib.import_module("btf_addon.render.cli")
    return ext


def test_generated_source_compiles_for_every_layout_and_light_kind(shaders, sample, tmp_path):
    """Every set mode (shared, per-view, per-pair, clustered), colour model and light kind compiles."""
    om = shaders.shaders.osl_material
    btf = sample["btf"]
    dirs = {"raw (pair)": sample["raw"], "fmf (shared)": sample["fmf"]}
    for name, kw in (("pvmf", dict(components=2)), ("pcmf", dict(clusters=2, components=2)),
                     ("dfmf", dict(components=3, color_model=11))):
        fi.write_factor_images(encode(btf, name, **kw), tmp_path / name)
        dirs[name] = str(tmp_path / name)
    kinds = [("SUN", ""), ("POINT", ""), ("SPOT", ""), ("AREA", "SQUARE"), ("AREA", "DISK")]
    import bpy
    for name, d in dirs.items():
        src = om.generate_source(om._manifest(d), kinds, env=True, ambient=True)
        text = bpy.data.texts.new(f"{name}.osl")
        text.write(src)
        compat = importlib.import_module(f"{shaders.__name__}.shaders.compat")   # node tree before 5.0
        node = compat.new_material(name).node_tree.nodes.new("ShaderNodeScript")
        node.mode = "INTERNAL"
        node.script = text
        om.compile_node(node)
        names = {s.name for s in node.inputs}
        assert {"L0_zaxis", "L1_pos", "L2_spot", "L3_xaxis", "L4_size", "f_env", "ambient"} <= names, name
    # and each renders what the factor-image emulation says, at unmeasured views and lights
    cam, lights = "orbit:40,-120,2.2", [{"kind": "sun", "theta": 37.0, "phi": 71.0, "strength": 2.0},
                                       {"kind": "point", "pos": (-0.6, 0.9, 1.1), "power": 60.0}]
    for name, d in dirs.items():
        scn, obj = _scene(shaders, "plane", cam, (N, N))
        for spec in lights:
            shaders.shaders.scene.add_light(scn, spec)
        # point-sampled level 0 (no MIP): what the emulation computes
        img, _ = _render(shaders, scn, obj, d, (N, N), 1, tmp_path, mip=False)
        emul = ref.render(fi.load_factor_images(d), "plane", cam, lights, size=(N, N))
        print(f"FIG layout {name}: Cycles vs factor emulation rel RMSE {rel_rmse(img, emul, emul.sum(-1) > 0):.2e} "
              f"over {(emul.sum(-1) > 0).sum()} px")
        assert rel_rmse(img, emul, emul.sum(-1) > 0) < 0.01, name
    # a scene with no lights compiles to no light block at all
    src = om.generate_source(om._manifest(sample["fmf"]), [])
    assert "trace(" not in src and "L0_" not in src


@pytest.mark.parametrize("mip", [True, False])
def test_minified_texture_is_mip_filtered(shaders, tmp_path, mip):
    """A 60² one-texel checker (0.1 / 0.9) seen on 8² px at 1 spp: MIP filtering gives its mean
    0.5 in every pixel; point sampling aliases (pixels land on arbitrary checker phases)."""
    from btf_addon.data.btf import BTF
    from btf_addon.data.sampling import Sampling
    n = 60
    ubo = Sampling.ubo2003()
    yy, xx = np.mgrid[0:n, 0:n]
    chk = (((yy + xx) % 2) * 0.8 + 0.1).astype(np.float32)
    btf = BTF(np.broadcast_to(chk[None, None, :, :, None], (81, 81, n, n, 3)).copy(), ubo, ubo,
              cosine_included=False)
    load_methods()
    d = tmp_path / "checker"
    fi.write_factor_images(encode(btf, "fmf", components=1), d)
    S = shaders.shaders.scene
    scn = S.reset()
    obj = S.build_plane(scn, n, n)
    S.add_camera(scn, parse_camera("top-ortho"))
    # a sun of strength π straight above: radiance = the BTF value (cosine not included: × cos 0 = 1)
    S.add_light(scn, {"kind": "sun", "theta": 0.0, "phi": 0.0, "strength": math.pi})
    img, _ = _render(shaders, scn, obj, str(d), (8, 8), 1, tmp_path, mip=mip)
    g = img[..., 1]
    print(f"FIG minified checker, mip={mip}: mean {g.mean():.4f}, std {g.std():.4f}")
    if mip:
        assert np.max(np.abs(g - 0.5)) < 2e-3
    else:
        assert g.std() > 0.05 and abs(g.mean() - 0.5) < 0.1


def _minified_plane(shaders, n, px):
    """A plane of n² texels seen from top-ortho on px² pixels under a sun of strength π straight above."""
    S = shaders.shaders.scene
    scn = S.reset()
    obj = S.build_plane(scn, n, n)
    S.add_camera(scn, parse_camera("top-ortho"))
    S.add_light(scn, {"kind": "sun", "theta": 0.0, "phi": 0.0, "strength": math.pi})
    return scn, obj


@pytest.mark.parametrize("method", ["pvmf", "pcmf", "raw"])
def test_minified_atlas_and_clustered_factors_read_their_mip_level(shaders, tmp_path, method):
    """Per-view and per-pair (atlas tiles) and clustered (per-corner) factors, which OIIO cannot MIP-filter, read
    the factor images' level nearest the ray footprint: 64² texels on 8² px is 8 texels per pixel,
    level 3 (8² texels), whose texel centres are the pixel centres. Truth: the emulation of that
    level (``decode_points(level=3)``), and for the unclustered ones (a 2×2 box chain, linear) the
    8×8 block means of the texture itself."""
    from btf_addon.data.btf import BTF
    from btf_addon.data.sampling import Sampling
    n, px = 64, 8
    rng = np.random.default_rng(4)
    yy, xx = np.mgrid[0:n, 0:n]
    chk = (((yy + xx) % 2) * 0.8 + 0.1).astype(np.float32)
    views = Sampling.from_rings([(0, 1, 0), (30, 6, 0), (60, 6, 30)], "t-views")
    lights = Sampling.from_rings([(0, 1, 0), (30, 6, 0), (60, 8, 10)], "t-lights")
    base = (chk * rng.uniform(0.6, 1.4, (n, n))).astype(np.float32)
    data = np.broadcast_to(base[None, None, :, :, None], (len(views), len(lights), n, n, 3)).copy()
    if method == "pcmf":
        data[..., 1] *= np.linspace(0.5, 1.0, len(lights))[None, :, None, None]  # per-cluster angular shapes
    btf = BTF(data, views, lights, cosine_included=False)
    load_methods()
    d = tmp_path / method
    kw = {"pvmf": dict(components=1), "pcmf": dict(clusters=2, components=1)}
    fi.write_factor_images(btf if method == "raw" else encode(btf, method, **kw[method]), d)
    lf = fi.load_factor_images(d)
    assert len(lf.levels) == 7
    scn, obj = _minified_plane(shaders, n, px)
    imgs = {}
    for mip in (True, False):
        imgs[mip], _ = _render(shaders, scn, obj, str(d), (px, px), 1, tmp_path, fresh=True, mip=mip)
    def emulated(size, level):
        """The emulation at each pixel centre (UV of the top-ortho plane; v up, row 0 = top), seen and
        lit from straight above."""
        c = (np.arange(size) + 0.5) / size
        uv = np.stack(np.meshgrid(c, 1 - c), -1).reshape(-1, 2)
        up = np.tile([[0.0, 0.0, 1.0]], (len(uv), 1))
        return lf.decode_points(up, up, uv, level=level).reshape(size, size, 3)
    want3, want0 = emulated(px, 3), emulated(px, 0)
    e3, e0 = rel_rmse(imgs[True], want3), rel_rmse(imgs[False], want0)
    print(f"FIG minified {method}: mip on vs level-3 emulation {e3:.2e}, off vs level 0 {e0:.2e}; "
          f"levels 3 and 0 differ by {rel_rmse(want3, want0):.3f}")
    assert e3 < 5e-3 and e0 < 5e-3
    assert rel_rmse(want3, want0) > 0.05          # the two levels really differ here
    # magnified (2 px per texel): level 0, with MIP on as well
    big, _ = _render(shaders, scn, obj, str(d), (2 * n, 2 * n), 1, tmp_path, fresh=True, mip=True)
    assert rel_rmse(big, emulated(2 * n, 0)) < 5e-3
    if method != "pcmf":
        blocks = base.reshape(px, n // px, px, n // px).mean(axis=(1, 3))
        assert rel_rmse(imgs[True][..., 0], blocks) < 5e-3
        assert rel_rmse(imgs[False][..., 0], blocks) > 0.05      # level 0 aliases


def test_top_ortho_sun_reproduces_the_measured_slice(shaders, sample, tmp_path):
    """plane + top-ortho + sun at a measured (θ, φ) = slice(view 0, that light) · S/π."""
    btf = sample["btf"]
    il = 27                                   # θ 45°, φ 160° of UBO2003
    th, ph = float(np.degrees(btf.lights.theta[il])), float(np.degrees(btf.lights.phi[il]))
    S_ = 2.5
    scn, obj = _scene(shaders, "plane", "top-ortho", (N, N))
    shaders.shaders.scene.add_light(scn, {"kind": "sun", "theta": th, "phi": ph, "strength": S_})
    img, _ = _render(shaders, scn, obj, sample["raw"], (N, N), 2, tmp_path)
    truth = btf.image(0, il)
    factor = float(np.median(img / np.maximum(truth, 1e-6)))
    print(f"FIG sun factor {factor:.5f} = {factor * math.pi / S_:.5f} · S/π; rel RMSE vs slice·S/π "
          f"{rel_rmse(img, truth * S_ / math.pi):.4f}")
    assert abs(factor - S_ / math.pi) < 0.005 * S_ / math.pi, factor
    assert rel_rmse(img, truth * S_ / math.pi) < 0.01


def test_sphere_under_a_point_light_matches_the_reference(shaders, sample, tmp_path):
    """Orbit camera, smooth sphere mesh, FMF factor images vs the reference on the uncompressed BTF."""
    cam, light, size = "orbit:55,-70,1.9", {"kind": "point", "pos": (1.2, -1.5, 1.6), "power": 400.0}, (32, 32)
    scn, obj = _scene(shaders, "sphere", cam, size)
    shaders.shaders.scene.add_light(scn, light)
    img, _ = _render(shaders, scn, obj, sample["fmf"], size, 4, tmp_path)
    truth = ref.render(sample["btf"], "sphere", cam, [light], size=size)
    as_shaded = ref.render(fi.load_factor_images(sample["fmf"]), "sphere", cam, [light], size=size)
    # silhouette pixels differ between the 96×48 mesh and the analytic sphere: compare the interior
    o, d = ref.camera_rays(parse_camera(cam), size)
    hit = ref.intersect("sphere", o, d, N, N)[0].reshape(size[1], size[0])
    inner = hit.copy()
    for ax in (0, 1):
        for s in (1, -1):
            inner &= np.roll(hit, s, axis=ax)
    lit = inner & (truth.sum(-1) > 1e-3 * truth.max())
    assert lit.sum() > 150
    compression = rel_rmse(as_shaded, truth, lit)
    print(f"FIG sphere: Cycles vs reference(factor images) {rel_rmse(img, as_shaded, lit):.4f}, vs reference(BTF) "
          f"{rel_rmse(img, truth, lit):.4f}, compression+lookup {compression:.4f}, {lit.sum()} px")
    assert rel_rmse(img, as_shaded, lit) < 0.03
    assert rel_rmse(img, truth, lit) < compression + 0.03
    assert img[~hit].max() == 0.0


def test_occluder_casts_a_shadow_through_trace(shaders, sample, tmp_path):
    """A camera-invisible square above the plane darkens exactly the texels the reference shadows."""
    btf = sample["btf"]
    il = 7                                    # θ 30°, φ 0°
    th, ph = float(np.degrees(btf.lights.theta[il])), float(np.degrees(btf.lights.phi[il]))
    occ = {"center": (0.1, 0.05, 0.3), "size": 0.4}
    scn, obj = _scene(shaders, "plane", "top-ortho", (N, N))
    shaders.shaders.scene.add_light(scn, {"kind": "sun", "theta": th, "phi": ph, "strength": 1.0})
    import bpy
    me = bpy.data.meshes.new("occ")
    h = occ["size"] / 2
    cx, cy, cz = occ["center"]
    me.from_pydata([(cx - h, cy - h, cz), (cx + h, cy - h, cz), (cx + h, cy + h, cz), (cx - h, cy + h, cz)], [],
                   [(0, 1, 2, 3)])
    ob = bpy.data.objects.new("occ", me)
    ob.visible_camera = False
    scn.collection.objects.link(ob)
    img, _ = _render(shaders, scn, obj, sample["raw"], (N, N), 2, tmp_path)
    truth = ref.render(btf, "plane", "top-ortho", [f"sun:{th},{ph}"], occluder=occ)
    open_sky = ref.render(btf, "plane", "top-ortho", [f"sun:{th},{ph}"])
    shadow = truth.sum(-1) == 0
    assert 20 < shadow.sum() < N * N - 20
    print(f"FIG shadow: {shadow.sum()} shadowed texels, rel RMSE vs reference {rel_rmse(img, truth):.4f}")
    assert img[shadow].max() == 0.0
    assert rel_rmse(img, truth) < 0.02
    assert rel_rmse(img[~shadow], open_sky[~shadow]) < 0.02
    # the ambient term keeps the shadow from being black: A · BTF(x, v, n), as the reference has it
    amb, _ = _render(shaders, scn, obj, sample["raw"], (N, N), 2, tmp_path, fresh=True, ambient=0.3)
    truth_amb = ref.render(btf, "plane", "top-ortho", [f"sun:{th},{ph}"], occluder=occ, ambient=0.3)
    assert amb[shadow].min() > 0.02
    assert rel_rmse(amb[shadow], truth_amb[shadow]) < 0.02
    assert rel_rmse(amb, truth_amb) < 0.02


def _sky(path):
    """A 64×32 equirect: a bluish sky gradient plus a warm bright patch at θ ≈ 40°, φ ≈ 120°."""
    from btf_addon.render.envmap import synthetic_sky
    write_exr(path, synthetic_sky(32, 64, 0.02, (8.0, 6.0, 3.0)))
    return str(path)


def test_environment_light_by_stochastic_median_cut(shaders, sample, tmp_path):
    """World HDRI → 64 median-cut lights, 4 drawn per sample: matches the reference (same lights, and exact)."""
    env = _sky(tmp_path / "sky.exr")
    k, samples, draws = 64, 64, 4
    S = shaders.shaders.scene
    scn, obj = _scene(shaders, "plane", "top-ortho", (N, N))
    S.set_world_env(scn, env)
    img, mat = _render(shaders, scn, obj, sample["raw"], (N, N), samples, tmp_path, env_lights=k,
                       env_samples=draws)
    node = mat.node_tree.nodes["BTF (OSL)"]
    assert shaders.shaders.osl_material.options(node)["env_count"] == k
    same_lights = ref.render(sample["btf"], "plane", "top-ortho", [f"env:{env}"], env_mode="median-cut",
                             env_lights=k)
    exact = ref.render(sample["btf"], "plane", "top-ortho", [f"env:{env}"], env_mode="exact")
    # per pixel: half of the lights are below the plane (estimate 0), so σ/μ ≈ 1/√(samples·draws)
    print(f"FIG env: mean ratio {img.mean() / same_lights.mean():.4f}, rel RMSE vs same 64 lights "
          f"{rel_rmse(img, same_lights):.4f}, vs exact {rel_rmse(img, exact):.4f}, "
          f"median cut vs exact {rel_rmse(same_lights, exact):.4f}")
    assert abs(img.mean() / same_lights.mean() - 1) < 0.03
    # the table follows the world: at twice the strength the same draws give twice the light
    S.set_world_env(scn, env, 2.0)
    shaders.shaders.lights.wire_lights(mat, scn)
    img2, _ = _render(shaders, scn, obj, sample["raw"], (N, N), samples, tmp_path)
    assert abs(img2.mean() / img.mean() - 2) < 0.01
    assert rel_rmse(img, same_lights) < 2.5 / math.sqrt(samples * draws)
    assert rel_rmse(img, exact) < 2.5 / math.sqrt(samples * draws) + 0.05


def test_spot_and_area_lights_match_the_reference(shaders, sample, tmp_path):
    S = shaders.shaders.scene
    specs = [{"kind": "spot", "pos": (0.3, -0.4, 1.2), "power": 200.0, "size": 50.0, "blend": 0.3},
             {"kind": "area", "pos": (-0.8, 0.6, 1.0), "power": 150.0, "size": 0.3}]
    scn, obj = _scene(shaders, "plane", "top-ortho", (N, N))
    for s in specs:
        S.add_light(scn, s)
    img, mat = _render(shaders, scn, obj, sample["raw"], (N, N), 32, tmp_path, area_samples=2)
    src = mat.node_tree.nodes["BTF (OSL)"].script.as_string()
    assert src.count("// light ") == 2 and "SPOT" in src and "AREA" in src
    truth = ref.render(sample["btf"], "plane", "top-ortho", specs)
    spot_only = ref.render(sample["btf"], "plane", "top-ortho", specs[:1])
    assert (spot_only.sum(-1) == 0).sum() > 10      # the cone edge crosses the plane: the blend is exercised
    print(f"FIG spot+area: rel RMSE vs reference {rel_rmse(img, truth):.4f}")
    assert rel_rmse(img, truth) < 0.04


def test_moving_a_light_rerenders_through_the_drivers(shaders, sample, tmp_path):
    """Light wiring: the same material, the light object moved, the image follows the reference."""
    S = shaders.shaders.scene
    a, b = (0.9, 0.6, 1.0), (-0.7, -0.9, 0.8)
    scn, obj = _scene(shaders, "plane", "top-ortho", (N, N))
    lo = S.add_light(scn, {"kind": "point", "pos": a, "power": 100.0})
    img_a, mat = _render(shaders, scn, obj, sample["raw"], (N, N), 2, tmp_path)
    lo.location = b
    img_b, mat_b = _render(shaders, scn, obj, sample["raw"], (N, N), 2, tmp_path)
    assert mat_b == mat
    lf = fi.load_factor_images(sample["raw"])
    ref_a, ref_b = ([ref.render(o, "plane", "top-ortho", [{"kind": "point", "pos": p, "power": 100.0}])
                     for p in (a, b)] for o in (sample["btf"], lf))
    print(f"FIG moving light: A {rel_rmse(img_a, ref_a[0]):.4f} (factor images {rel_rmse(img_a, ref_b[0]):.2e}), "
          f"B {rel_rmse(img_b, ref_a[1]):.4f} (factor images {rel_rmse(img_b, ref_b[1]):.2e}), "
          f"A vs B {rel_rmse(ref_a[0], ref_a[1]):.3f}")
    assert rel_rmse(ref_a[0], ref_a[1]) > 0.3
    # tight against the reference on the factor images, within the lookup-table error of the BTF itself
    for img, r_btf, r_fac in ((img_a, ref_a[0], ref_b[0]), (img_b, ref_a[1], ref_b[1])):
        assert rel_rmse(img, r_fac) < 0.01
        assert rel_rmse(img, r_btf) < 0.04
    # a light added later changes the light signature: the depsgraph handler regenerates the shader
    L = shaders.shaders.lights
    L.register()
    try:
        S.add_light(scn, {"kind": "sun", "theta": 30.0, "phi": 0.0, "strength": 1.0})
        import bpy
        bpy.context.view_layer.update()
    finally:
        L.unregister()
    assert mat.node_tree.nodes["BTF (OSL)"].script.as_string().count("// light ") == 2
    img_c, _ = _render(shaders, scn, obj, sample["raw"], (N, N), 2, tmp_path)
    ref_c = ref.render(sample["btf"], "plane", "top-ortho",
                       [{"kind": "point", "pos": b, "power": 100.0}, "sun:30,0"])
    assert rel_rmse(img_c, ref_c) < 0.04


def test_render_cli_blender_and_reference(sample, tmp_path):
    """``python -m btf_addon render`` (child Python with bpy) against ``--reference``; bad input exits 2."""
    btf_dir = str(sample["dir"] / "leather")
    common = [sys.executable, "-m", "btf_addon", "render", "--btf", btf_dir, "--scene", "plane",
              "--camera", "top-ortho", "--light", "sun:30,60", "--light", "point:0.3,0.2,1.5,80",
              "--samples", "2", "--size", "16", "16"]
    env = dict(os.environ, PYTHONPATH=ROOT)
    r = subprocess.run(common + ["--out", str(tmp_path / "c.exr")], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    r2 = subprocess.run(common + ["--out", str(tmp_path / "r.exr"), "--reference"], cwd=ROOT, env=env,
                        capture_output=True, text=True, timeout=300)
    assert r2.returncode == 0, r2.stderr[-2000:]
    c, rr = read_exr(tmp_path / "c.exr"), read_exr(tmp_path / "r.exr")
    assert c.shape == rr.shape == (16, 16, 3)
    print(f"FIG cli: Cycles vs --reference {rel_rmse(c, rr):.4f}")
    assert rel_rmse(c, rr) < 0.05           # 30°/60° and the point light are unmeasured: lookup-table error
    assert os.listdir(tmp_path / ".btf-cache")
    bad = subprocess.run(common[:6] + ["--light", "laser:1,2", "--out", str(tmp_path / "x.exr")], cwd=ROOT,
                         env=env, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "unknown light 'laser:1,2'" in bad.stderr
    assert not os.path.exists(tmp_path / "x.exr")


def test_render_cli_node_group_paths_render_with_svm(sample, tmp_path):
    """``render --path realtime`` (an FMF container) and ``--path closures`` (the BTF) against
    ``--reference`` of the same input; the CLI switches Cycles to SVM for them (under OSL, OIIO
    MIP-filters the groups' Closest lookups)."""
    fmf_dir = tmp_path / "fmf"
    encode(sample["btf"], "fmf", components=8).save(fmf_dir)
    env = dict(os.environ, PYTHONPATH=ROOT)

    def run(src, *extra):
        out = tmp_path / f"{len(os.listdir(tmp_path))}.exr"
        r = subprocess.run([sys.executable, "-m", "btf_addon", "render", "--btf", str(src), "--scene", "plane",
                            "--camera", "orbit:35,-40,2.2", "--light", "sun:30,60", "--samples", "2",
                            "--size", "16", "16", "--out", str(out), "--json", *extra],
                           cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
        if "--reference" not in extra:
            assert json.loads(r.stdout)["shading_system"] == "svm", r.stdout[-1000:]
        return read_exr(out)[..., :3]

    rt, rt_ref = run(fmf_dir, "--path", "realtime"), run(fmf_dir, "--reference")
    cl, cl_ref = run(sample["dir"] / "leather", "--path", "closures"), run(sample["dir"] / "leather", "--reference")
    m = rt_ref.sum(-1) > 0
    print(f"FIG cli node groups: realtime vs reference(FMF) {rel_rmse(rt, rt_ref, m):.4f}, "
          f"closures vs reference(BTF) {rel_rmse(cl, cl_ref, m):.4f}")
    assert rel_rmse(rt, rt_ref, m) < 0.01
    assert rel_rmse(cl, cl_ref, m) < 0.10        # the closure fit's own error (a few %)


def test_render_cli_on_a_blend_file_uses_its_camera_and_lights(shaders, sample, tmp_path):
    """``--scene FILE.blend``: objects with a material named BTF get it; the file's own sun and camera light it."""
    import bpy
    S = shaders.shaders.scene
    scn, obj = _scene(shaders, "plane", "top-ortho", (N, N))
    S.add_light(scn, {"kind": "sun", "theta": 45.0, "phi": 160.0, "strength": 2.0})
    obj.data.materials.append(bpy.data.materials.new("BTF"))
    blend = str(tmp_path / "scene.blend")
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    env = dict(os.environ, PYTHONPATH=ROOT)
    r = subprocess.run([sys.executable, "-m", "btf_addon", "render", "--btf", str(sample["dir"] / "leather"),
                        "--scene", blend, "--samples", "2", "--out", str(tmp_path / "b.exr"), "--json"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    img = read_exr(tmp_path / "b.exr")
    il = 27                                   # θ 45°, φ 160° is measured
    print(f"FIG blend: vs slice·2/π {rel_rmse(img, sample['btf'].image(0, il) * 2.0 / math.pi):.4f}")
    assert rel_rmse(img, sample["btf"].image(0, il) * 2.0 / math.pi) < 0.01
    S.reset()
    bpy.data.meshes.new("nothing")
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "empty.blend"))
    bad = subprocess.run([sys.executable, "-m", "btf_addon", "render", "--btf", str(sample["dir"] / "leather"),
                          "--scene", str(tmp_path / "empty.blend"), "--out", str(tmp_path / "e.exr")],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "empty.blend: no mesh object has a material named 'BTF'" in bad.stderr
