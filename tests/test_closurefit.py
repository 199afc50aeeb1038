"""The native-closure BTF fit (btf_addon/compress/closurefit.py), numpy only.

The closure model itself is checked against Cycles in tests/test_nodegroups.py; here:
the fit recovers parameters it is given, its error on a simulated gonio sample is
reported, and the parameter textures reproduce the model.
"""
import json
import math
import os

import numpy as np
import pytest

from btf_addon import BTF, BTFError, Sampling
from btf_addon.compress import encode, load_compressed, load_methods
from btf_addon.compress import closurefit as cf
from btf_addon.fileio.imageio import read_exr

load_methods()


def _synthetic(seed=0, h=4, w=4):
    """A BTF made by the closure model itself, the same parameters for every view (a true BRDF)."""
    rng = np.random.default_rng(seed)
    views = Sampling.from_rings([(0, 1, 0), (30, 6, 0), (60, 6, 30)], "t-views")
    lights = Sampling.from_rings([(0, 1, 0), (20, 6, 0), (40, 8, 10), (60, 12, 0), (75, 12, 15)], "t-lights")
    T = h * w
    rho = rng.uniform(0.1, 0.6, (T, 3))
    ks = rng.uniform(0.05, 0.3, T)
    tilt = np.radians(rng.uniform(0, 10, T))    # every view keeps its mirror direction above the surface
    az = rng.uniform(0, 2 * np.pi, T)
    n = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], 1)
    r = rng.uniform(0.25, 0.6, T)
    V, L = views.vectors, lights.vectors
    data = cf.closure_value(rho[None, None], ks[None, None], n[None, None], r[None, None],
                            V[:, None, None], L[None, :, None])              # (V, L, T, 3)
    btf = BTF(data.reshape(len(V), len(L), h, w, 3).astype(np.float32), views, lights)
    return btf, dict(rho=rho, ks=ks, n=n, r=r)


def test_fit_recovers_known_closure_parameters():
    btf, truth = _synthetic()
    comp = encode(btf, "closure", iterations=12, quant="f32")
    alb, nr = comp.params_all()
    ok_rho = np.abs(alb[..., :3] - truth["rho"][None]).max(-1) < 0.01
    ok_ks = np.abs(alb[..., 3] - truth["ks"][None]) < 0.02
    ang = np.degrees(np.arccos(np.clip((nr[..., :3] * truth["n"][None]).sum(-1), -1, 1)))
    ok_n = ang < 2.0
    # roughness is weakly determined where the lobe is faint (k_s ≈ 0.05) and seen at 60°
    ok_r = np.abs(nr[..., 3] - truth["r"][None]) < 0.04
    ok = ok_rho & ok_ks & ok_n & ok_r
    # Levenberg–Marquardt from two starts still ends in a local minimum for the odd texel at
    # grazing views (a sharp lobe between sparse light samples); measured: 1 of 208 (view, texel) off
    assert ok.mean() >= 0.95, ok.mean()
    assert np.all(ok[0]), "the normal-incidence view is always recovered"
    assert comp.info_["fit_rel"] < 0.01
    # decode at measured views is the model; decode at an unmeasured view interpolates parameters
    d = comp.decode_all()
    ref = btf.data.reshape(d.shape)
    assert np.sqrt(np.mean((d - ref) ** 2) / np.mean(ref ** 2)) < 0.01
    v = np.array([math.sin(0.3), 0.0, math.cos(0.3)])
    l = np.array([-math.sin(0.5), 0.1, math.cos(0.5)])
    l /= np.linalg.norm(l)
    got = comp.decode(v[None], l[None])[0]
    want = cf.closure_value(truth["rho"], truth["ks"], truth["n"], truth["r"], v, l)
    assert np.sqrt(np.mean((got - want) ** 2) / np.mean(want ** 2)) < 0.01


def test_decode_between_views_stochastic_and_blend():
    """Between measured views, ``decode`` gives the view interpolation of the closures' values
    (``views="stochastic"``, what the default node group converges to) or the closures of the
    blended parameters (``"blend"``). Analytic truth: pure diffuse closures (k_s = 0) whose shading
    normal tilts a different way in every view, so the value ρ (n_k·l)⁺ is not linear in n_k."""
    btf, _ = _synthetic(seed=5, h=2, w=2)
    comp = encode(btf, "closure", iterations=2, quant="f32")
    V, T = len(comp.views), comp.n_texels
    az = np.linspace(0, 2 * np.pi, V, endpoint=False)
    n = np.stack([0.4 * np.cos(az), 0.4 * np.sin(az), np.ones(V)], 1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    rho = 0.5
    comp.arrays["albedo"] = np.concatenate([np.full((V, T, 3), rho), np.zeros((V, T, 1))], -1).astype(np.float32)
    comp.arrays["normal"] = np.concatenate([np.repeat(n[:, None], T, 1), np.full((V, T, 1), 0.5)],
                                           -1).astype(np.float32)
    comp.__dict__.pop("_pa", None)
    rng = np.random.default_rng(1)
    th, ph = rng.uniform(0.2, 1.0, 20), rng.uniform(0, 2 * np.pi, 20)
    v = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], 1)
    l = np.stack([np.sin(th[::-1]) * np.cos(-ph), np.sin(th[::-1]) * np.sin(-ph), np.cos(th[::-1])], 1)
    idx, w = comp.views.interp_weights(v)
    stoch = (w[:, :, None] * rho * np.maximum(np.einsum("nkc,nc->nk", n[idx], l), 0)[:, :, None]).sum(1)
    nb = np.einsum("nk,nkc->nc", w, n[idx])
    nb /= np.linalg.norm(nb, axis=1, keepdims=True)
    blend = rho * np.maximum(np.einsum("nc,nc->n", nb, l), 0)
    got_s = comp.decode(v, l, views="stochastic")
    got_b = comp.decode(v, l, views="blend")
    assert got_s.shape == (20, T, 3)
    assert np.allclose(got_s, stoch[:, None, :], atol=1e-5)
    assert np.allclose(got_b, blend[:, None, None], atol=1e-5)
    assert np.abs(got_s - got_b).max() > 1e-3          # the two really differ here
    assert np.allclose(comp.decode(v, l), got_s)       # the default is the value interpolation
    with pytest.raises(BTFError, match="unknown closure view combination"):
        comp.decode(v, l, views="nearest")


def test_btf_without_the_light_cosine_round_trips():
    btf, _ = _synthetic(seed=5, h=2, w=3)
    cosl = np.maximum(btf.lights.vectors[:, 2], 1e-3)
    raw = BTF((btf.data / cosl[None, :, None, None, None]).astype(np.float32), btf.views, btf.lights,
              cosine_included=False)
    comp = encode(raw, "closure", iterations=12, quant="f32")
    d = comp.decode_all()
    ref = raw.data.reshape(d.shape)
    assert not comp.cosine_included
    # without the cosine, grazing lights (cos 75° = 0.26) weigh the fit's residual up ~4×: measured 1.1 %
    assert np.sqrt(np.mean((d - ref) ** 2) / np.mean(ref ** 2)) < 0.02
    # the stored closures are those of the cosine-included BTF: Blender's lighting adds the cosine
    alb, _ = comp.params_all()
    ref_c, _ = encode(btf, "closure", iterations=12, quant="f32").params_all()
    assert np.abs(np.median(alb[0, :, :3] - ref_c[0, :, :3])) < 0.01


def test_fit_error_on_gonio_sample_is_reported(tmp_path):
    from btf_addon.capture import gonio
    btf = gonio.make_sample("plaster", 8, seed=1)
    comp = encode(btf, "closure", iterations=6)
    d = comp.decode_all()
    ref = btf.to_linear(btf.data).reshape(d.shape)
    rel = float(np.sqrt(np.mean((d - ref) ** 2) / np.mean(ref ** 2)))
    print(f"closure fit on gonio plaster 8x8, 81x81: rel RMSE {rel:.4f}, {comp.nbytes} bytes "
          f"(raw {btf.nbytes}), {comp.encode_s:.1f} s")
    # measured 0.065 on this sample (16x16); grazing views carry most of it (Fresnel, masking)
    assert rel < 0.12
    assert comp.nbytes * 20 < btf.nbytes
    comp.save(tmp_path / "c")
    back = load_compressed(tmp_path / "c")
    assert np.allclose(back.decode_all(), d)


def test_worker_processes_match_serial():
    btf, _ = _synthetic(seed=5, h=2, w=3)
    one = encode(btf, "closure", iterations=6, quant="f32", workers=1)
    two = encode(btf, "closure", iterations=6, quant="f32", workers=2)
    # bit for bit, by construction: each view is fitted by the same arithmetic in whichever process (no
    # threaded reductions; the few BLAS products run single-threaded in workers and, under
    # parallel.single_threaded_blas, in the serial path too)
    for k in one.arrays:
        np.testing.assert_array_equal(two.arrays[k], one.arrays[k])
    assert two.info_["fit_rel"] == one.info_["fit_rel"]
    with pytest.raises(BTFError, match="workers"):
        encode(btf, "closure", iterations=1, workers=-1)


def test_parameter_textures_reproduce_the_model(tmp_path):
    btf, _ = _synthetic(seed=3, h=3, w=5)
    comp = encode(btf, "closure", iterations=4)
    man = cf.write_closure_images(comp, tmp_path / "cl")
    assert json.load(open(tmp_path / "cl" / cf.CLOSURE_MANIFEST))["atlas"] == man["atlas"]
    lay = man["atlas"]
    atl = read_exr(os.path.join(tmp_path / "cl", man["images"]["normal"]))
    assert atl.shape[:2] == (lay["height"], lay["width"])
    alb, nr = comp.params_all()
    # texel (y, x) of view i sits at (col·tw + pad + x, from the bottom row·th + pad + (H−1−y))
    for i in (0, len(comp.views) - 1):
        col, row = i % lay["cols"], i // lay["cols"]
        for y, x in ((0, 0), (2, 4), (1, 2)):
            top = lay["height"] - 1 - (row * lay["tile_h"] + lay["pad"] + (comp.height - 1 - y))
            px = atl[top, col * lay["tile_w"] + lay["pad"] + x]
            assert np.allclose(px, nr[i, y * comp.width + x], atol=2e-3)
    # the padding wraps periodically (the reference renderer's Repeat filtering)
    top0 = lay["height"] - lay["pad"] - comp.height   # top row of tile 0's texels
    assert np.allclose(atl[top0 - 1, lay["pad"]], nr[0, (comp.height - 1) * comp.width], atol=2e-3)
    idx = read_exr(os.path.join(tmp_path / "cl", man["images"]["view_index"]))
    assert idx.max() <= len(comp.views) - 1 and np.all(idx == np.round(idx))


def test_bad_input_is_one_clear_error(tmp_path):
    btf, _ = _synthetic()
    with pytest.raises(BTFError, match="quantization"):
        encode(btf, "closure", quant="u4")
    with pytest.raises(BTFError, match="closure.json"):
        cf.read_closure_manifest(tmp_path)
    grey = BTF(btf.data[..., :1], btf.views, btf.lights, channels=("Y",))
    with pytest.raises(BTFError, match="RGB"):
        encode(grey, "closure")
    comp = encode(btf, "closure", iterations=1)
    cf.write_closure_images(comp, tmp_path / "cl")
    os.remove(tmp_path / "cl" / "view_weight.exr")
    with pytest.raises(BTFError, match="view_weight.exr"):
        cf.read_closure_manifest(tmp_path / "cl")


def test_damaged_closure_image_is_refused(tmp_path):
    """closure.json records each texture's size and sha256: a truncated one is refused on every read, a
    same-size corruption when checked (apply, render, the F12 guard), each naming the file."""
    btf, _ = _synthetic()
    comp = encode(btf, "closure", iterations=1)
    m = cf.write_closure_images(comp, tmp_path / "cl")
    assert set(m["files"]) == set(m["images"].values())
    cf.read_closure_manifest(tmp_path / "cl", checksum=True)
    alb = tmp_path / "cl" / m["images"]["albedo"]
    good = alb.read_bytes()
    bad = bytearray(good)
    bad[-10] ^= 0xFF
    alb.write_bytes(bytes(bad))
    cf.read_closure_manifest(tmp_path / "cl")                 # size only: same size passes
    with pytest.raises(BTFError, match=r"closure_albedo\.exr.*sha256"):
        cf.read_closure_manifest(tmp_path / "cl", checksum=True)
    alb.write_bytes(good[: len(good) // 2])
    with pytest.raises(BTFError, match=r"closure_albedo\.exr.*truncated"):
        cf.read_closure_manifest(tmp_path / "cl")


# ---------------------------------------------------------------------------
# the batched solver (fit_view) against independent truth
# ---------------------------------------------------------------------------

def _one_view(seed=3, T=24, view_deg=30.0):
    """Noise-free data of one view made by ``closure_value`` from known parameters (an independent model
    evaluation: the fit never calls it)."""
    rng = np.random.default_rng(seed)
    lights = Sampling.from_rings([(0, 1, 0), (15, 6, 0), (30, 8, 10), (45, 12, 0), (60, 12, 15), (75, 16, 5)], "l")
    L = lights.vectors
    v = np.array([math.sin(math.radians(view_deg)), 0.0, math.cos(math.radians(view_deg))])
    tilt = np.radians(rng.uniform(0, 12, T))
    az = rng.uniform(0, 2 * np.pi, T)
    n = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], 1)
    truth = dict(rho=rng.uniform(0.1, 0.6, (T, 3)), ks=rng.uniform(0.1, 0.4, T), n=n, r=rng.uniform(0.25, 0.6, T))
    Y = cf.closure_value(truth["rho"][None], truth["ks"][None], n[None], truth["r"][None], v, L[:, None, :])
    return v, L, Y, truth


def test_analytic_jacobian_matches_central_differences():
    """JᵀJ and Jᵀr built from the light sums (``_point`` / ``_normal_eq``) against the Jacobian of
    ``closure_value`` by central differences (step h = 1e-6: truncation O(h²) ≈ 1e-12, rounding
    O(ε/h) ≈ 1e-10 relative), at parameters away from any clamp."""
    v, L, Y, t = _one_view(T=6)
    rng = np.random.default_rng(7)
    Y = Y + rng.normal(0, 0.05, Y.shape)                 # a nonzero residual: Jᵀr is tested too
    p = np.concatenate([t["rho"], t["ks"][:, None], t["n"][:, :2], t["r"][:, None]], 1)
    p[:, :4] *= 1.3
    p[:, 6] += 0.05

    def res(q):
        n = np.stack([q[:, 4], q[:, 5], np.sqrt(1 - q[:, 4] ** 2 - q[:, 5] ** 2)], -1)
        return cf.closure_value(q[None, :, :3], q[None, :, 3], n[None], q[None, :, 6], v, L[:, None, :]) - Y

    J = []
    for k in range(7):
        hi, lo = p.copy(), p.copy()
        hi[:, k] += 1e-6
        lo[:, k] -= 1e-6
        J.append((res(hi) - res(lo)) / 2e-6)
    J = np.stack(J, -1)                                  # (M, T, C, 7)
    g = cf._Geom(v, L)
    Yc = [np.ascontiguousarray(Y[..., c]) for c in range(3)]
    S = cf._point(g, p[:, 4], p[:, 5], p[:, 6], Yc, sum(Yc))
    A, grad = cf._normal_eq(S, p[:, :3], p[:, 3])
    JtJ = np.einsum("mtcp,mtcq->tpq", J, J)
    Jtr = np.einsum("mtcp,mtc->tp", J, res(p))
    assert np.abs(A - JtJ).max() <= 1e-7 * np.abs(JtJ).max()
    assert np.abs(grad - Jtr).max() <= 1e-7 * np.abs(Jtr).max()
    yy = sum(cf._dots(y, y) for y in Yc)
    np.testing.assert_allclose(cf._sse(S, p[:, :3], p[:, 3], yy), np.sum(res(p) ** 2, axis=(0, 2)), rtol=1e-10)


def test_fit_view_recovers_known_parameters_to_rounding():
    """Noise-free data: the LM converges (quadratically) to the parameters that made it, far below the
    encode-level test's tolerances; early stopping (FTOL, relative) cannot stop it early on an exact fit
    because the SSE keeps falling by orders of magnitude until it reaches the rounding floor."""
    v, L, Y, t = _one_view()
    P, sse = cf.fit_view(v, L, Y, iterations=40)
    n = np.stack([P[:, 4], P[:, 5], np.sqrt(1 - P[:, 4] ** 2 - P[:, 5] ** 2)], -1)
    err = np.max(np.abs(np.concatenate([P[:, :3] - t["rho"], (P[:, 3] - t["ks"])[:, None],
                                        n - t["n"], (P[:, 6] - t["r"])[:, None]], 1)), axis=1)
    ok = err < 1e-6
    # a start in the wrong basin is possible (the encode-level test measures 1 of 208); here: none
    assert ok.mean() >= 0.9, err
    assert np.all(sse[ok] < 1e-16 * np.sum(Y ** 2, axis=(0, 2))[ok])


def test_batched_fit_equals_per_texel_fits():
    """All texels of a view at once (blocks of CHUNK_ITEMS) give what one fit per texel gives. Every
    per-item operation is elementwise or a sum over the lights of that item's column; the only difference
    is the summation order of those sums (relative ≤ M·ε ≈ 2e-14 for M = 55 lights), and a noise-free,
    well-conditioned problem keeps that at rounding level: 1e-9 absolute leaves five orders of margin.
    The start grid sums in float32 (order-dependent at ~M·2⁻²⁴ ≈ 3e-6): only its choice of grid point
    comes from those sums (a flip needs two candidates' SSEs that close); the LM re-solves the start's
    (ρ, k_s) in float64."""
    v, L, Y, _ = _one_view(seed=4, T=8)
    Y = Y * (1.0 + 0.03 * np.random.default_rng(1).standard_normal(Y.shape))   # an inexact fit too
    P, sse = cf.fit_view(v, L, Y)
    P1, s1 = zip(*(cf.fit_view(v, L, Y[:, t:t + 1]) for t in range(Y.shape[1])))
    np.testing.assert_allclose(P, np.concatenate(P1), rtol=0, atol=1e-9)
    np.testing.assert_allclose(sse, np.concatenate(s1), rtol=1e-9)
    # and the blocking does not matter: blocks of 5 items
    P5, _ = cf.fit_view(v, L, Y, chunk=5)
    np.testing.assert_allclose(P5, P, rtol=0, atol=1e-9)


def test_new_fit_is_no_worse_than_its_start_and_stops_early():
    """The LM only accepts decreasing steps, and its end point is never worse than the better start;
    on an exact fit it uses fewer iterations than its budget (the early stop)."""
    v, L, Y, _ = _one_view(seed=5, T=20)
    Yn = Y * (1.0 + 0.05 * np.random.default_rng(2).standard_normal(Y.shape))
    _, sse0 = cf.fit_view(v, L, Yn, iterations=0)
    _, sse8 = cf.fit_view(v, L, Yn, iterations=8)
    assert np.all(sse8 <= sse0)
    st = {}
    cf.fit_view(v, L, Y, iterations=200, stats=st)
    assert st["iterations_max"] < 200


def test_start_places_sharp_tilted_lobes():
    """Sharp lobes (r 0.15–0.25) on normals tilted 15–25°: their mirror peak lies far from the geometric
    normal's, between a few lights. The grid on the geometric and photometric-stereo normals alone starts
    in the wrong basin there (measured with the previous code: 25 % of the normals within 5° at the start,
    rel. RMSE 0.84, still 0.24 after 20 iterations); the start that centres the lobe on the texel's
    brightest light finds the basin (measured: 98 % within 5°, rel. RMSE 0.085 before any iteration,
    0.065 after the default 2, 0.009 after 8)."""
    rng = np.random.default_rng(11)
    lights = Sampling.from_rings([(0, 1, 0), (15, 6, 0), (30, 12, 10), (45, 18, 0), (60, 20, 15), (75, 24, 5)], "l")
    L = lights.vectors
    v = np.array([math.sin(math.radians(30.0)), 0.0, math.cos(math.radians(30.0))])
    T = 40
    tilt = np.radians(rng.uniform(15, 25, T))
    az = rng.uniform(0, 2 * np.pi, T)
    n = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], 1)
    rho, ks, r = rng.uniform(0.05, 0.2, (T, 3)), rng.uniform(0.3, 0.6, T), rng.uniform(0.15, 0.25, T)
    Y = cf.closure_value(rho[None], ks[None], n[None], r[None], v, L[:, None, :])
    _, fx, fy = cf._normal_from_xy(n[:, 0], n[:, 1], v)
    assert np.allclose(fx, n[:, 0]) and np.allclose(fy, n[:, 1])     # every truth is in the feasible set
    rel = {}
    for it in (0, cf.ITERATIONS, 8):
        P, sse = cf.fit_view(v, L, Y, iterations=it)
        rel[it] = float(np.sqrt(sse.sum() / np.sum(Y ** 2)))
        if it == 0:
            nf = np.stack([P[:, 4], P[:, 5], np.sqrt(1 - P[:, 4] ** 2 - P[:, 5] ** 2)], -1)
            ang = np.degrees(np.arccos(np.clip(np.sum(nf * n, 1), -1, 1)))
            assert (ang < 5.0).mean() >= 0.9, ang
    assert rel[0] < 0.15 and rel[cf.ITERATIONS] < 0.1 and rel[8] < 0.02, rel
    assert rel[8] < rel[cf.ITERATIONS] < rel[0]
