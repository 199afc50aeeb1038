"""The closure group's noise-free view mode "values" (issue 21 item 7): the 3 nearest views' closure pairs
mixed by their weights (Mix Shader, linear in radiance), so a render is Σ_k w_k·closures_k — the stochastic
mode's expectation and the reference's value interpolation (``ClosureFit.eval_points(views="stochastic")``) —
without its noise; "blend" (the views' parameters blended) stays, and departs from it where the fitted
normals turn between views.

Analytic case: pure diffuse closures (k_s = 0) whose shading normal tilts a different way in every measured
view (as in tests/test_closurefit.py), so ρ·(n_k·l)⁺ is not linear in n_k and the two modes differ. Real Cycles
renders (SVM), 8² texels, 16² px, orbit camera; EEVEE figures: benchmarks/bench_closure_views.py.
"""
import math

import numpy as np
import pytest

from btf_addon.capture import gonio
from btf_addon.compress import encode, load_methods
from btf_addon.compress.closurefit import write_closure_images
from btf_addon.fileio.imageio import read_exr
from btf_addon.render import reference as ref
from btf_addon.render.cli import parse_camera, parse_light
from render_helpers import blender_module as _mod, rel_rmse

pytestmark = pytest.mark.bpy
N = 8
ORBIT = "orbit:40,30,2.2"
LIGHT = "sun:50,160,2"
SIZE = (16, 16)


@pytest.fixture(scope="module")
def tilted(tmp_path_factory):
    """A closure model of diffuse closures whose normals tilt 0.4 rad-ish towards each view's own azimuth."""
    d = tmp_path_factory.mktemp("views")
    load_methods()
    comp = encode(gonio.make_sample("plaster", texels=N, seed=4), "closure", iterations=1, quant="f32")
    V, T = len(comp.views), comp.n_texels
    az = np.linspace(0, 2 * np.pi, V, endpoint=False) * 3.0        # neighbouring views: far apart normals
    n = np.stack([0.5 * np.cos(az), 0.5 * np.sin(az), np.ones(V)], 1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    comp.arrays["albedo"] = np.concatenate([np.full((V, T, 3), 0.6), np.zeros((V, T, 1))], -1).astype(np.float32)
    comp.arrays["normal"] = np.concatenate([np.repeat(n[:, None], T, 1), np.full((V, T, 1), 0.5)],
                                           -1).astype(np.float32)
    comp.__dict__.pop("_pa", None)
    write_closure_images(comp, d / "closure")
    return {"comp": comp, "cdir": str(d / "closure"), "tmp": d}


def _truth(comp, views):
    """What the group computes at each pixel, from the numpy model (``eval_points``), × the sun's E/π."""
    L = parse_light(LIGHT)
    o, d = ref.camera_rays(parse_camera(ORBIT), SIZE)
    hit, P, uv, F = ref.intersect("plane", o, d, N, N)
    th, ph = math.radians(L["theta"]), math.radians(L["phi"])
    wl = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
    out = comp.eval_points(np.einsum("nij,nj->ni", F, -d), np.einsum("nij,j->ni", F, wl), uv, views=views)
    out = out * L["strength"] * ref.SUN_RADIANCE_FACTOR
    out[~hit] = 0.0
    inside = (hit & np.all((uv > 0.01) & (uv < 0.99), axis=1)).reshape(SIZE[1], SIZE[0])
    return out.reshape(SIZE[1], SIZE[0], 3), inside


def _render(tilted, views, samples, seed, engine="cycles"):
    S, NG = _mod("scene"), _mod("nodegroups")
    scene = S.reset()
    plane = S.build_plane(scene, N, N)
    S.add_camera(scene, parse_camera(ORBIT))
    S.add_light(scene, parse_light(LIGHT))
    plane.data.materials.append(NG.build_closure_material("BTF", tilted["cdir"], views=views))
    S.setup_render(scene, engine, samples, SIZE, seed=seed)
    scene.cycles.shading_system = False
    out = tilted["tmp"] / f"{views}_{seed}_{engine}.exr"
    S.render_to(scene, str(out))
    return read_exr(out)[..., :3]


def test_values_mode_is_the_value_interpolation_without_noise(bpy, ext, tilted):
    NG = _mod("nodegroups")
    assert NG.NUMPY_VIEWS["values"] == "stochastic"
    values_truth, m = _truth(tilted["comp"], "stochastic")
    params_truth, _ = _truth(tilted["comp"], "blend")
    gap = rel_rmse(params_truth, values_truth, m)
    a, b = _render(tilted, "values", 2, 0), _render(tilted, "values", 2, 1)
    blend = _render(tilted, "blend", 2, 0)
    s0, s1 = _render(tilted, "stochastic", 2, 0), _render(tilted, "stochastic", 2, 1)
    print(f"FIG closure views, tilted diffuse normals, Cycles 2 spp: values vs value interpolation "
          f"{rel_rmse(a, values_truth, m):.4f}, blend vs it {rel_rmse(blend, values_truth, m):.4f} (its own model "
          f"{rel_rmse(blend, params_truth, m):.4f}; the models differ by {gap:.4f}), stochastic "
          f"{rel_rmse(s0, values_truth, m):.4f}; seed-to-seed: values {rel_rmse(a, b, m):.1e}, stochastic "
          f"{rel_rmse(s0, s1, m):.4f}")
    assert gap > 0.03                                   # the case tells the modes apart
    # the group's closures = the numpy model (test_nodegroups' 1 % bound for the closure group at an orbit view)
    assert rel_rmse(a, values_truth, m) < 0.01
    assert rel_rmse(blend, params_truth, m) < 0.01
    assert rel_rmse(a, values_truth, m) < 0.25 * rel_rmse(blend, values_truth, m)
    # noise-free: another seed changes nothing but Cycles' pixel-filter jitter (0.01 px here: ≤ 1e-3), where
    # the stochastic mode's view choice at 2 spp does
    assert rel_rmse(a, b, m) < 1e-3
    assert rel_rmse(s0, s1, m) > 10 * rel_rmse(a, b, m)


def test_values_mode_in_eevee_follows_the_value_interpolation(bpy, ext, tilted):
    """EEVEE: each view's pair lit through Shader to RGB, the colours weighted (EEVEE does not keep a mixed
    material's 6 closures apart: with Mix Shader nodes this case measured 12 % off on a sphere)."""
    values_truth, m = _truth(tilted["comp"], "stochastic")
    params_truth, _ = _truth(tilted["comp"], "blend")
    gap = rel_rmse(params_truth, values_truth, m)
    img = _render(tilted, "values", 2, 0, engine="eevee")
    err = rel_rmse(img, values_truth, m)
    print(f"FIG closure views, tilted diffuse normals, EEVEE 2 spp: values vs value interpolation {err:.4f}, vs the "
          f"parameter model {rel_rmse(img, params_truth, m):.4f} (the models differ by {gap:.4f})")
    # it follows its own model, not blend's: closer to the value interpolation than half the models' gap
    assert err < 0.5 * gap
    assert err < rel_rmse(img, params_truth, m)


def test_unknown_view_mode_is_refused(bpy, ext, tilted):
    from btf_addon import BTFError
    NG = _mod("nodegroups")
    with pytest.raises(BTFError, match="unknown closure view combination 'nearest'"):
        NG.build_closure_group("BTF", tilted["cdir"], views="nearest")
