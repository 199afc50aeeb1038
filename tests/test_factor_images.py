"""Factor images: reloading them reproduces each method's own decode (the shader emulation is the test)."""
import json
import os

import numpy as np
import pytest

from btf_addon import BTF, BTFError, Sampling
from btf_addon.compress import encode, load_methods
from btf_addon.fileio.imageio import read_exr
from btf_addon.render import factor_images as fi

load_methods()
H = W = 16
# half floats keep 11 significant bits: 2^-11 relative, plus the rounding of G and A
HALF_REL = 1.5e-3


def small_sampling():
    th = [0] + [30] * 6 + [60] * 8
    ph = [0] + list(range(0, 360, 60)) + list(range(0, 360, 45))
    return Sampling.from_degrees(th, ph, name="test15")


def smooth_btf(h=H, w=W, scale=1.0):
    """A small smooth BTF: albedo texture × cos θ_l, a view-dependent shift and a specular lobe."""
    views = lights = small_sampling()
    y, x = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    alb = np.stack([0.3 + 0.2 * np.sin(2 * np.pi * x), 0.4 + 0.2 * np.cos(2 * np.pi * y),
                    0.5 + 0.1 * np.sin(2 * np.pi * (x + y))], -1)
    V, L = views.vectors, lights.vectors
    data = np.zeros((len(V), len(L), h, w, 3), np.float32)
    for i in range(len(V)):
        for j in range(len(L)):
            mirror = np.array([-L[j, 0], -L[j, 1], L[j, 2]])
            spec = max(0.0, float(V[i] @ mirror)) ** 8
            data[i, j] = (alb * L[j, 2] * (1 + 0.3 * np.sin(2 * np.pi * (x + 0.1 * i))[..., None])
                          + spec * 0.5 * L[j, 2] * (0.5 + 0.5 * np.cos(2 * np.pi * y))[..., None]) * scale
    return BTF(data, views, lights)


@pytest.fixture(scope="module")
def btf():
    return smooth_btf()


METHODS = [("fmf", {"components": 4}), ("dfmf", {"components": 4, "color_model": 11}),
           ("dfmf", {"components": 4, "color_model": 1}),
           ("pvmf", {"components": 3}), ("pcmf", {"clusters": 4, "components": 3}), ("tensor", {"components": 4}),
           ("raw", {}), ("fmf", {"components": 4, "quant": "u8"})]
IDS = ["fmf", "dfmf-ylog", "dfmf-yuv", "pvmf", "pcmf", "tensor", "raw", "fmf-u8"]


@pytest.fixture(scope="module", params=list(range(len(METHODS))), ids=IDS)
def written(request, btf, tmp_path_factory):
    meth, kw = METHODS[request.param]
    comp = encode(btf, meth, **kw)
    d = tmp_path_factory.mktemp(IDS[request.param]) / "factors"
    manifest = fi.write_factor_images(comp, d)
    return comp, fi.load_factor_images(d), manifest, d


def _rel(a, b):
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-30))


def test_measured_pairs_at_texel_centres(written):
    comp, lf, _, _ = written
    iv = np.array([0, 3, 9, 14, 7])
    il = np.array([5, 0, 14, 2, 7])
    ref = comp.decode_measured(iv, il)
    out = lf.decode(comp.views.vectors[iv], comp.lights.vectors[il], fi.texel_uv(W, H))
    assert out.shape == ref.shape
    assert _rel(out, ref) < HALF_REL


def test_unmeasured_directions(written):
    """Any direction inside a lookup texel decodes as comp.decode at that texel's centre direction."""
    comp, lf, m, _ = written
    n = m["lookup"]["size"]
    rng = np.random.default_rng(1)
    centres = fi.octa_texel_dirs(n)
    rv, cv = rng.integers(0, n, 6), rng.integers(0, n, 6)
    rl, cl = rng.integers(0, n, 6), rng.integers(0, n, 6)
    # a direction strictly inside each texel (not its centre): decode it back to (u, v) and jitter
    def inside(r, c):
        a = 2 * (c + 0.5 + rng.uniform(-0.4, 0.4, len(c))) / n - 1
        b = 1 - 2 * (r + 0.5 + rng.uniform(-0.4, 0.4, len(r))) / n
        px, py = (a + b) / 2, (a - b) / 2
        d = np.stack([px, py, np.maximum(1 - np.abs(px) - np.abs(py), 0)], 1)
        return d / np.linalg.norm(d, axis=1, keepdims=True)
    vd, ld = inside(rv, cv), inside(rl, cl)
    assert np.array_equal(fi.octa_texel(vd, n)[0], rv) and np.array_equal(fi.octa_texel(vd, n)[1], cv)
    uv = fi.texel_uv(W, H)
    out = lf.decode(vd, ld, uv)
    vc, lc = centres[rv, cv], centres[rl, cl]
    ref = comp.decode(vc, lc)
    # the snapped texels of measured directions hold the measured direction itself
    meas_v = np.isin(rv * n + cv, np.ravel_multi_index(fi.octa_texel(comp.views.vectors, n), (n, n)))
    meas_l = np.isin(rl * n + cl, np.ravel_multi_index(fi.octa_texel(comp.lights.vectors, n), (n, n)))
    ok = ~(meas_v | meas_l)
    assert ok.sum() >= 4
    assert _rel(out[ok], ref[ok]) < HALF_REL


def test_lookup_error_is_small_for_smooth_data(written):
    """At arbitrary directions the nearest-texel weights stay close to exact barycentrics."""
    comp, lf, _, _ = written
    rng = np.random.default_rng(2)
    vd = rng.normal(size=(8, 3)); vd[:, 2] = np.abs(vd[:, 2]) + 0.3
    ld = rng.normal(size=(8, 3)); ld[:, 2] = np.abs(ld[:, 2]) + 0.3
    vd /= np.linalg.norm(vd, axis=1, keepdims=True)
    ld /= np.linalg.norm(ld, axis=1, keepdims=True)
    out = lf.decode(vd, ld, fi.texel_uv(W, H))
    ref = comp.decode(vd, ld)
    # 128² map: a texel spans ≤ 1.4°, ≤ 5% of the 30° ring spacing of this sampling
    assert np.sqrt(np.mean((out - ref) ** 2)) / np.sqrt(np.mean(ref ** 2)) < 0.03


def _texture_space_mean(comp, iv, il, groups):
    """Mean over texel groups ``(G, k)`` of what the filtered factors give, per method.

    Linear colour: the mean of the decodes. DFMF's log colour model filters the
    decorrelated channels, so: undecorrelate(mean of the channel values), from
    the method's own factors.
    """
    if comp.method == "dfmf" and comp.params["color_model"] == 11:
        from btf_addon.compress import quant as qz
        from btf_addon.compress.linear import undecorrelate
        r = iv * len(comp.lights) + il
        ch = []
        for c in range(3):
            h = qz.angular(comp.arrays, f"c{c}_", r)
            g, o = qz.spatial(comp.arrays, f"c{c}_")
            ch.append(h @ g.T + (0 if o is None else o))
        z = np.stack(ch, -1)                               # (N, T, 3)
        eps, off = comp._log_model()                       # the scale-relative ε and log-channel offset
        z[..., 0] += off
        return undecorrelate(z[:, groups].mean(axis=2), 11, eps)
    full = comp.decode_measured(iv, il)
    return full[:, groups].mean(axis=2)


def test_bilinear_midpoints_and_wrap(written):
    """Half-way between two texel centres (and across the wrap) = the mean of the two texels."""
    comp, lf, m, _ = written
    iv, il = np.array([2, 11]), np.array([4, 0])
    y = np.arange(H)
    # u = (x + 1)/W lies between columns x and x + 1; u = 0 between W − 1 and 0
    for x in (3, W - 1):
        uv = np.stack([np.full(H, ((x + 1) % W) / W if x < W - 1 else 0.0), 1 - (y + 0.5) / H], 1)
        out = lf.decode(comp.views.vectors[iv], comp.lights.vectors[il], uv)
        groups = np.stack([y * W + x, y * W + (x + 1) % W], axis=1)
        assert _rel(out, _texture_space_mean(comp, iv, il, groups)) < HALF_REL


def test_mip_level_is_box_average(written):
    comp, lf, m, _ = written
    iv, il = np.array([1, 8]), np.array([3, 12])
    yy, xx = np.mgrid[0:H // 2, 0:W // 2]
    groups = np.stack([(2 * yy + a) * W + 2 * xx + b for a in (0, 1) for b in (0, 1)], -1).reshape(-1, 4)
    box = _texture_space_mean(comp, iv, il, groups)
    out = lf.decode(comp.views.vectors[iv], comp.lights.vectors[il], fi.texel_uv(W // 2, H // 2), level=1)
    if m["cluster"] is None:
        assert _rel(out, box) < HALF_REL
    else:
        # blocks whose 4 children share one cluster are exact box averages
        lab = np.asarray(comp.arrays["labels"]).reshape(H // 2, 2, W // 2, 2).transpose(0, 2, 1, 3).reshape(-1, 4)
        same = np.all(lab == lab[:, :1], axis=1)
        assert same.sum() > 0
        assert _rel(out[:, same], box[:, same]) < HALF_REL
    levels = m["spatial"]["levels"]
    assert [lv["tile_w"] for lv in levels] == [16, 8, 4, 2, 1]


def test_files_and_manifest(written):
    comp, lf, m, d = written
    with open(os.path.join(d, "factors.json")) as f:
        assert json.load(f) == m
    import OpenEXR
    for lv in m["spatial"]["levels"]:
        for fn in lv["files"]:
            with OpenEXR.File(os.fspath(d / fn)) as f:
                hdr = f.header()
                assert hdr["compression"] == OpenEXR.ZIP_COMPRESSION
            img = read_exr(d / fn)
            assert img.shape == (lv["height"], lv["width"], 4)
            assert np.abs(img).max() <= fi.HALF_TARGET_MAX * (1 + 1e-3)
    with OpenEXR.File(os.fspath(d / m["spatial"]["levels"][0]["files"][0]), separate_channels=True) as f:
        assert f.channels()["R"].pixels.dtype == np.float16
    ang = read_exr(d / "angular.exr")
    assert ang.shape == (m["angular"]["height"], m["angular"]["width"], 4)
    for name in ("view", "light"):
        idx = read_exr(d / m["lookup"][name]["index"])
        w = read_exr(d / m["lookup"][name]["weight"])
        n_dirs = len(comp.views if name == "view" else comp.lights)
        assert idx.min() >= 0 and idx.max() <= n_dirs - 1 and np.array_equal(idx, np.round(idx))
        # the light table of a cosine-included BTF holds the cosine-weighted weights (Sampling docstring)
        ref = fi.lookup_tables(comp.views if name == "view" else comp.lights, m["lookup"]["size"],
                               cosine=name == "light" and comp.cosine_included)[1]
        assert np.allclose(w, ref, atol=1e-7) and w.min() >= 0
        if name == "view":
            assert np.allclose(w.sum(-1), 1, atol=1e-6)
    assert m["cosine_included"] is True and m["method"] == comp.method
    if m["cluster"] is not None:
        k = read_exr(d / m["cluster"]["file"])[..., 0]
        assert np.array_equal(k.astype(int).ravel(), np.asarray(comp.arrays["labels"]).ravel())


def test_angular_address_formula(btf, tmp_path):
    """A pixel of angular.exr read by the documented formula is A = h_j(v, l) × the term scale."""
    comp = encode(btf, "pcmf", clusters=3, components=2)
    m = fi.write_factor_images(comp, tmp_path / "f")
    ang = read_exr(tmp_path / "f" / "angular.exr")
    a = m["angular"]
    nl = a["block_cols"]
    h = np.asarray(comp.arrays["h"], np.float32)      # (K, n_pairs, K'), f32 quant: as stored
    for k, j, iv, il in [(0, 0, 0, 0), (2, 1, 9, 13), (1, 2, 14, 3)]:
        qg, ch = divmod(j, 4)
        blk = k * a["n_groups"] + qg
        col = (blk % a["blocks_per_row"]) * nl + il
        row = (blk // a["blocks_per_row"]) * a["block_rows"] + iv
        want = h[k, iv * nl + il, j] * m["spatial"]["term_scale"][j]
        assert ang[row, col, ch] == pytest.approx(want, rel=1e-6, abs=1e-12)


def test_view_sets_with_clusters(btf, tmp_path):
    """Set mode "view" with a cluster map (no method writes it; the real-time group handles it): each tap of
    the per-corner filter reads G of the pair's own view set."""
    m = fi.to_factor_model(encode(btf, "pvmf", components=2))
    k = ((np.arange(H)[:, None] + 2 * np.arange(W)[None, :]) % 3).astype(np.int32)
    A = np.concatenate([m.angular * s for s in (1.0, 0.8, 1.25)], axis=0)
    model = fi.FactorModel(m.spatial, A, m.n_terms, m.sg, m.sa, m.n_model_channels, m.views, m.lights, "view",
                           k, m.color, m.channels, m.cosine_included, "pvmf+clusters", m.params)
    fi.write_factor_images(model, tmp_path / "f")
    lf = fi.load_factor_images(tmp_path / "f")
    iv, il = np.array([0, 3, 9, 14]), np.array([5, 0, 14, 2])
    out = lf.decode(m.views.vectors[iv], m.lights.vectors[il], fi.texel_uv(W, H))
    assert _rel(out, model.decode_measured(iv, il)) < HALF_REL


def test_raw_btf_and_half_range(tmp_path):
    """A raw table far beyond half range (1e5) and far below it (1e-6) survives at half precision."""
    for scale in (1e5, 1e-6):
        b = smooth_btf(8, 8, scale=scale)
        fi.write_factor_images(b, tmp_path / "raw")
        lf = fi.load_factor_images(tmp_path / "raw")
        iv, il = np.array([0, 6, 12]), np.array([1, 0, 9])
        out = lf.decode(b.views.vectors[iv], b.lights.vectors[il], fi.texel_uv(8, 8))
        ref = np.stack([b.image(i, j).reshape(-1, 3) for i, j in zip(iv, il)])
        assert np.all(np.abs(out - ref) <= HALF_REL * np.abs(ref) + 1e-30)


def test_slice_equivalence_top_row(btf, tmp_path):
    """Row 0 of the texture is the top row of the images (as BTF.slice)."""
    b = btf.crop(y=slice(0, 16))
    data = np.array(b.data)
    data[:, :, 0] = 5.0           # mark the top row
    b2 = BTF(data, b.views, b.lights)
    fi.write_factor_images(b2, tmp_path / "f", mips=False)
    lf = fi.load_factor_images(tmp_path / "f")
    top = lf.decode(b.views.vectors[:1], b.lights.vectors[:1], np.array([[0.5 / W + 0.25, 1 - 0.5 / H]]))
    assert np.allclose(top, 5.0, rtol=HALF_REL)


def test_octahedral_map_roundtrip():
    n = 32
    d = fi.octa_texel_dirs(n)
    assert np.allclose(np.linalg.norm(d, axis=-1), 1)
    assert np.all(d[..., 2] >= 0)
    r, c = fi.octa_texel(d, n)
    rr, cc = np.mgrid[0:n, 0:n]
    assert np.array_equal(r, rr) and np.array_equal(c, cc)
    # the normal is at the map centre, grazing directions on its border
    u, v = fi.octa_encode(np.array([[0, 0, 1.0], [1, 0, 0], [0, -1, 0]]))
    assert np.allclose(u, [0.5, 1.0, 0.0]) and np.allclose(v, [0.5, 1.0, 1.0])


def test_lookup_tables_measured_exact():
    s = small_sampling()
    idx, w = fi.lookup_tables(s, 64)
    r, c = fi.octa_texel(s.vectors, 64)
    assert np.array_equal(idx[r, c, 0], np.arange(len(s)))
    assert np.all(w[r, c, 0] == 1.0)
    # elsewhere the table holds interp_weights at the texel centre
    d = fi.octa_texel_dirs(64)
    ei, ew = s.interp_weights(d[5, 40])
    assert np.array_equal(idx[5, 40], ei) and np.allclose(w[5, 40], ew, atol=1e-7)


def test_atomic_and_bad_input(btf, tmp_path):
    out = tmp_path / "f"
    fi.write_factor_images(btf.crop(y=slice(0, 8), x=slice(0, 8)), out)
    before = sorted(os.listdir(out))
    bad = np.array(btf.data[:, :, :8, :8])
    bad[0, 0, 0, 0, 0] = np.nan
    with pytest.raises(BTFError, match="NaN"):
        fi.write_factor_images(BTF(bad, btf.views, btf.lights), out)
    assert sorted(os.listdir(out)) == before
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".tmp")]
    with pytest.raises(BTFError, match="factors.json"):
        fi.load_factor_images(tmp_path)
    os.remove(out / "angular.exr")
    with pytest.raises(BTFError, match="angular.exr"):
        fi.load_factor_images(out)
    (tmp_path / "g").mkdir()
    (tmp_path / "g" / "factors.json").write_text("{not json")
    with pytest.raises(BTFError, match="corrupt manifest"):
        fi.load_factor_images(tmp_path / "g")
    huge = np.broadcast_to(np.zeros((), np.float32), (81, 81, 256, 256, 3))
    with pytest.raises(BTFError, match="tiny"):
        fi.write_factor_images(BTF(huge, Sampling.ubo2003(), Sampling.ubo2003()), tmp_path / "h")
    from btf_addon.compress import Compressed
    with pytest.raises(BTFError, match="no factor-image layout"):
        fi.to_factor_model(Compressed(btf.views, btf.lights, 4, 4))


@pytest.mark.parametrize("meth,kw", [("fmf", {"components": 4}), ("pvmf", {"components": 3}),
                                     ("pcmf", {"clusters": 4, "components": 3}), ("raw", {}),
                                     ("dfmf", {"components": 4, "color_model": 1})])
def test_env_table_equals_the_light_sum(btf, tmp_path, meth, kw):
    """The precomputed environment decodes (1/π) Σ_l E_l · decode(v, l) for any view."""
    from btf_addon.render import envmap
    comp = encode(btf, meth, **kw)
    d = envmap.pixel_directions(16, 32)
    env = (0.3 + 0.5 * np.clip(d[..., :1], 0, 1) + 2.0 * (d[..., 2:] > 0.9)) * np.array([1.0, 0.7, 0.4])
    model = fi.env_factor_model(comp, env)
    fi.write_factor_images(model, tmp_path / "env")
    lf = fi.load_factor_images(tmp_path / "env")
    n = lf.lookup_size
    centres = fi.octa_texel_dirs(n)
    vd = np.concatenate([comp.views.vectors[[0, 4]], centres[[30, 70, 100], [64, 20, 90]]])
    any_light = np.random.default_rng(5).normal(size=(len(vd), 3))
    out = lf.decode(vd, any_light, fi.texel_uv(W, H))
    # the lights spread as the BTF interpolates them (a cosine-included BTF: interp_weights(…, cosine=True))
    E = envmap.binned_env(env, comp.lights, light_cosine=bool(comp.cosine_included)) / np.pi
    L = comp.lights.vectors
    per = comp.decode(np.repeat(vd, len(L), axis=0), np.tile(L, (len(vd), 1))).reshape(len(vd), len(L), H * W, 3)
    want = np.einsum("nltc,lc->ntc", per, E)
    assert _rel(out, want) < HALF_REL


def test_env_table_refuses_log_colour(btf):
    comp = encode(btf, "dfmf", components=3, color_model=11)
    with pytest.raises(BTFError, match="linear colour model"):
        fi.env_factor_model(comp, np.ones((8, 16, 3)))
