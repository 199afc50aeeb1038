"""Linear-basis and per-texel methods against independent truth (numpy's exact SVD, closed forms)."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from btf_addon import BTF, Sampling, write_native
from btf_addon.compress import METHODS, encode, load_compressed, load_methods
from btf_addon.compress import quant as qz
from btf_addon.compress.linear import decorrelate, undecorrelate
from btf_addon.errors import BTFError
from btf_addon.gonio import make_sample

load_methods()
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMALL = Sampling.from_rings([(0, 1, 0), (30, 6, 0), (60, 8, 0)], "small15")


@pytest.fixture(scope="module")
def sample():
    """A procedural BTF with real structure: 8×8 texels, 15 × 15 directions."""
    return make_sample("plaster", texels=8, views=SMALL, lights=SMALL, seed=3)


def matrix(btf):
    return btf.to_linear(np.asarray(btf.data)).reshape(btf.n_views * btf.n_lights, -1).astype(np.float64)


def decoded_matrix(comp):
    return comp.decode_all().reshape(len(comp.views) * len(comp.lights), -1).astype(np.float64)


def eckart_young(X, c):
    s = np.linalg.svd(X, compute_uv=False)
    return float(np.sqrt((s[c:] ** 2).sum()))


@pytest.mark.parametrize("c", [2, 6, 12])
def test_fmf_within_1pct_of_truncated_svd(sample, c):
    X = matrix(sample)
    comp = encode(sample, "fmf", components=c, center=False)
    err = np.linalg.norm(decoded_matrix(comp) - X)
    best = eckart_young(X, c)
    assert best * (1 - 1e-6) <= err <= 1.01 * best
    # the error the encoder reports is the same quantity
    assert abs(comp.info_["fit_rel"] - err / np.linalg.norm(X)) < 1e-4


def test_fmf_centred_is_pca(sample):
    X = matrix(sample)
    mu = X.mean(axis=1, keepdims=True)
    comp = encode(sample, "fmf", components=5, center=True)
    err = np.linalg.norm(decoded_matrix(comp) - X)
    best = eckart_young(X - mu, 5)
    assert best <= err * (1 + 1e-6) and err <= 1.01 * best


def test_pcmf_one_cluster_equals_fmf(sample):
    X = matrix(sample)
    f = decoded_matrix(encode(sample, "fmf", components=4))
    p_comp = encode(sample, "pcmf", clusters=1, components=4)
    p = decoded_matrix(p_comp)
    ef, ep = np.linalg.norm(f - X), np.linalg.norm(p - X)
    assert abs(ep - ef) <= 0.01 * ef
    assert np.linalg.norm(p - f) <= 0.05 * np.linalg.norm(X)
    assert np.all(p_comp.arrays["labels"] == 0)


def test_pcmf_more_clusters_reduce_error_and_cap(sample):
    X = matrix(sample)
    e1 = np.linalg.norm(decoded_matrix(encode(sample, "pcmf", clusters=1, components=2)) - X)
    e8 = np.linalg.norm(decoded_matrix(encode(sample, "pcmf", clusters=8, components=2)) - X)
    assert e8 < e1
    capped = encode(sample, "pcmf", clusters=500, components=2)
    assert capped.info_["clusters_capped"] == 500
    assert capped.arrays["h"].shape[0] == sample.n_texels
    assert np.all(np.isfinite(capped.decode_all()))


def _separable(nv=5, nl=6, h=3, w=4, seed=0):
    rng = np.random.default_rng(seed)
    views = Sampling.from_degrees([0, 20, 40, 60, 75][:nv], [0, 50, 100, 200, 300][:nv])
    lights = Sampling.from_degrees([0, 15, 30, 45, 60, 70][:nl], [10, 80, 150, 220, 290, 330][:nl])
    f = rng.uniform(0.2, 2.0, nv)
    g = rng.uniform(0.1, 1.5, nl)
    s = rng.uniform(0.05, 1.0, (h, w, 3))
    d = f[:, None, None, None, None] * g[None, :, None, None, None] * s[None, None]
    return BTF(d.astype(np.float32), views, lights)


def test_hf_exact_on_separable_positive():
    btf = _separable()
    X = matrix(btf)
    for kw in ({}, {"clusters": 1}):
        comp = encode(btf, "hf", **kw)
        D = decoded_matrix(comp)
        assert np.all(D >= 0)
        assert np.linalg.norm(D - X) <= 1e-4 * np.linalg.norm(X)


@pytest.mark.parametrize("method,kw", [("svd", {"components": 1}), ("cmf", {"components": 1}),
                                       ("pvmf", {"components": 1}), ("tensor", {"components": 1}),
                                       ("fmf", {"components": 1}), ("dfmf", {"components": 1}),
                                       ("pcmf", {"clusters": 2, "components": 1})])
def test_rank1_methods_exact_on_separable(method, kw):
    btf = _separable()
    X = matrix(btf)
    D = decoded_matrix(encode(btf, method, **kw))
    assert np.linalg.norm(D - X) <= 1e-4 * np.linalg.norm(X), method


@pytest.mark.parametrize("method,kw", [("svd", {"components": 15}), ("pvmf", {"components": 15}),
                                       ("tensor", {"components": 15, "texel_rank": 192}),
                                       ("dfmf", {"components": 64}), ("dfmf", {"components": 64, "color_model": 11}),
                                       ("fmf", {"components": 192})])
def test_full_rank_is_lossless(sample, method, kw):
    X = matrix(sample)
    D = decoded_matrix(encode(sample, method, **kw))
    assert np.linalg.norm(D - X) <= 2e-4 * np.linalg.norm(X), method


def test_raw_lossless_uint8_and_float(sample, tmp_path):
    rng = np.random.default_rng(0)
    data = rng.integers(0, 256, size=(3, 4, 2, 3, 3), dtype=np.uint8)
    views = Sampling.from_degrees([0, 30, 60], [0, 0, 90])
    lights = Sampling.from_degrees([0, 20, 40, 60], [0, 90, 180, 270])
    b8 = BTF(data, views, lights, scale=2.5, transfer="srgb")
    comp = encode(b8, "raw")
    truth = b8.to_linear(data).reshape(12, 6, 3)
    iv, il = np.repeat(np.arange(3), 4), np.tile(np.arange(4), 3)
    assert np.array_equal(comp.decode_measured(iv, il), truth)
    comp.save(tmp_path / "raw")
    back = load_compressed(tmp_path / "raw")
    assert np.array_equal(back.decode_measured(iv, il), truth)
    assert np.array_equal(encode(sample, "raw").decode_all(), sample.data.reshape(15, 15, 64, 3))


def test_decode_at_measured_direction_equals_decode_measured(sample):
    iv = np.array([0, 3, 7, 14, 9])
    il = np.array([0, 5, 14, 2, 9])
    for method, kw in [("fmf", {"components": 4}), ("pcmf", {"clusters": 3, "components": 2}),
                       ("pvmf", {"components": 2}), ("tensor", {"components": 3}), ("svd", {"components": 1}),
                       ("hf", {}), ("cmf", {}), ("dfmf", {"components": 3}), ("raw", {})]:
        comp = encode(sample, method, **kw)
        a = comp.decode(sample.views.vectors[iv], sample.lights.vectors[il])
        b = comp.decode_measured(iv, il)
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=method)


def test_quantize_columns_error_bounds():
    rng = np.random.default_rng(2)
    h = rng.normal(size=(200, 6)) * np.array([1e-3, 1, 10, 1e3, 1e5, 0.5])
    for mode, levels in (("u8", 255), ("u16", 65535)):
        q, lo, span = qz.quantize_columns(h, mode)
        back = lo + span * qz.dequantize(q)
        # dequantize returns float32: its rounding (2^-23 of the span) adds to the half step
        assert np.all(np.abs(back - h) <= span * (1 / (2 * levels) + 2.0 ** -23))
    q, lo, span = qz.quantize_columns(h, "f16")
    back = span * qz.dequantize(q)
    assert np.all(lo == 0) and np.all(np.abs(qz.dequantize(q)) <= 1)
    assert np.all(np.abs(back - h) <= span * 2.0 ** -11)
    stored, err = qz.quantize_array(h.astype(np.float32), "u8")
    arrays = {f"x{k}": v for k, v in stored.items()}
    assert np.abs(qz.dequantize_array(arrays, "x") - h).max() <= err["max_abs"] + 1e-6
    assert err["max_abs"] <= (h.max(0) - h.min(0)).max() / 510 * (1 + 1e-5)


@pytest.mark.parametrize("mode", ["u8", "u16", "f16"])
def test_fmf_quantization_error_bound(sample, mode):
    """|quantized − float| ≤ Σ_j |g_j| span_j (angular step / 2 + half rounding of g')."""
    exact = encode(sample, "fmf", components=6, quant="f32")
    qc = encode(sample, "fmf", components=6, quant=mode)
    h = qz.angular(exact.arrays, "")
    g, _ = qz.spatial(exact.arrays, "")
    _, _, span = qz.quantize_columns(h, mode)
    step = {"u8": 1 / 510, "u16": 1 / 131070, "f16": 2.0 ** -11}[mode]
    g_rel = 2.0 ** -11 if mode in ("u8", "f16") else 1e-7
    bound = (np.abs(g) * span).sum(axis=1) * (step + g_rel) * 1.01 + 1e-6
    d = np.abs(decoded_matrix(qc) - decoded_matrix(exact))
    assert np.all(d <= bound[None, :])
    assert qc.info_["quant_rmse"] > 0 and qc.nbytes < exact.nbytes


def test_f16_beyond_half_range(sample):
    big = BTF((sample.data * np.float32(1e6)).astype(np.float32), sample.views, sample.lights)
    X = matrix(big)
    for method in ("fmf", "pvmf", "pcmf", "raw", "tensor", "svd"):
        kw = {"components": 3} if method not in ("raw",) else {}
        D = decoded_matrix(encode(big, method, quant="f16", **kw))
        assert np.all(np.isfinite(D)), method
        ref = decoded_matrix(encode(big, method, quant="f32", **kw))
        assert np.linalg.norm(D - ref) <= 2e-3 * np.linalg.norm(X), method


def test_dfmf_colour_models_and_factors(sample, tmp_path):
    rgb = np.random.default_rng(0).uniform(0, 2, (50, 3)).astype(np.float32)
    for cm in (1, 11):
        np.testing.assert_allclose(undecorrelate(decorrelate(rgb, cm), cm), rgb, rtol=1e-4, atol=1e-5)
    comp = encode(sample, "dfmf", components=4, chroma_components=2, color_model=11, quant="u8")
    f = comp.dfmf_factors()
    assert [u.shape[0] for u in f["U"]] == [225] * 3 and [s.shape[0] for s in f["SxV"]] == [64] * 3
    chans = np.stack([u @ s.T for u, s in zip(f["U"], f["SxV"])], axis=-1)
    np.testing.assert_allclose(undecorrelate(chans, 11), decoded_matrix(comp).reshape(225, 64, 3), rtol=1e-4,
                               atol=1e-5)
    from btf_addon.formats import open_btf, write_btf
    write_btf(comp, str(tmp_path / "x.btf"), "dfmf")
    back = open_btf(str(tmp_path / "x.btf"))
    d0, d1 = decoded_matrix(comp), decoded_matrix(back)
    assert np.linalg.norm(d1 - d0) <= 2e-3 * np.linalg.norm(d0)


def test_factor_clustering_shares_light_factors(sample):
    for method in ("svd", "hf", "cmf"):
        comp = encode(sample, method, clusters=4)
        assert comp.info_["atlas_size"] == 4, method
        assert len(np.unique(comp.arrays["labels"])) <= 4
        full = encode(sample, method)
        assert comp.nbytes < full.nbytes
        assert np.all(np.isfinite(comp.decode_all()))


@pytest.mark.parametrize("method", ["fmf", "dfmf", "pvmf", "pcmf", "tensor", "svd", "hf", "cmf", "raw"])
def test_save_load_roundtrip(sample, tmp_path, method):
    kw = {"quant": "u8"} if method != "raw" else {"quant": "u16"}
    comp = encode(sample, method, **kw)
    comp.save(tmp_path / method)
    back = load_compressed(tmp_path / method)
    assert type(back) is type(comp) and back.nbytes == comp.nbytes
    np.testing.assert_array_equal(back.decode_all(), comp.decode_all())
    assert comp.info_["quant_rel"] < 0.2


def test_bad_parameters_refused(sample):
    for method, kw in [("fmf", {"components": 0}), ("pcmf", {"clusters": -1}), ("fmf", {"quant": "u4"}),
                       ("svd", {"components": 2.5}), ("raw", {"components": 3}), ("nope", {}),
                       ("hf", {"n_half": 0}), ("tensor", {"texel_rank": 0})]:
        with pytest.raises(BTFError):
            encode(sample, method, **kw)


def _cli(*args):
    env = dict(os.environ, PYTHONPATH=ROOT)
    return subprocess.run([sys.executable, "-m", "btf_addon", *args], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=300)


def test_cli_compress_and_report(sample, tmp_path):
    src = tmp_path / "in"
    write_native(sample, src)
    r = _cli("compress", str(src), "--method", "pcmf", "--clusters", "3", "--components", "2", "--quant", "u8",
             "--out", str(tmp_path / "c"), "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["method"] == "pcmf"
    r = _cli("info", str(tmp_path / "c"), "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["method"] == "pcmf"
    r = _cli("compress", str(src), "--method", "fmf", "--components", "0", "--out", str(tmp_path / "bad"))
    assert r.returncode == 2 and "components" in r.stderr
    r = _cli("compress", str(src), "--method", "zzz", "--out", str(tmp_path / "bad"))
    assert r.returncode == 2 and "unknown compression method" in r.stderr
    r = _cli("report", str(src), "--methods", "fmf:c=2,pcmf:k=2:c=2,svd:c=1,raw", "--out", str(tmp_path / "rep"))
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert [row["method"] for row in rep["rows"]] == ["fmf", "pcmf", "svd", "raw"]
    for row in rep["rows"]:
        for k in ("method", "params", "bytes", "ratio", "encode_s", "decode_s", "rmse", "psnr_db",
                  "delta_e2000_mean", "delta_e2000_p95"):
            assert k in row, k
    raw = rep["rows"][3]
    assert raw["rmse"] == 0 and raw["ratio"] == 1.0
    assert (tmp_path / "rep" / "report.md").read_text().count("\n|") >= 5
    assert (tmp_path / "rep" / "report.png").stat().st_size > 10000
    r = _cli("report", str(src), "--methods", "fmf:c=0", "--out", str(tmp_path / "rep2"))
    assert r.returncode == 0     # a refused method is a row with its error, the report still completes
    rep2 = json.loads((tmp_path / "rep2" / "report.json").read_text())
    assert "components" in rep2["rows"][0]["error"]
