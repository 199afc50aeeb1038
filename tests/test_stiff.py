"""Stiff and extreme cases × every registered compression method.

Every case builds a tiny BTF (≤ 4×4 texels, ≤ 17 × 17 directions) and states
its error bound as a relative RMSE (or an absolute one for all-zero data).
Each method must either return a model whose decode is finite everywhere and
within the bound, or refuse with a BTFError. Some cases are exact for some
methods (a constant or rank-1 BTF for the linear bases); EXACT lists those
with a tight bound.

Parameters per method come from one table: DEFAULT_PARAMS here for the
linear-basis family, merged with the ``STIFF_PARAMS`` each method module
exports for its own methods.
"""
import importlib

import numpy as np
import pytest

from btf_addon import BTF, Sampling
from btf_addon.compress import METHODS, encode, load_methods
from btf_addon.compress import _METHOD_MODULES
from btf_addon.compress.report import compressors
from btf_addon.errors import BTFError

load_methods()

DEFAULT_PARAMS = {
    "fmf": {"components": 2}, "dfmf": {"components": 2}, "pvmf": {"components": 2},
    "pcmf": {"clusters": 2, "components": 2, "iterations": 4}, "tensor": {"components": 2},
    "svd": {"components": 1}, "hf": {"n_half": 4}, "cmf": {"components": 1, "n_half": 4, "n_diff": 3},
    "raw": {},
}
PARAMS = dict(DEFAULT_PARAMS)
for _m in _METHOD_MODULES:
    PARAMS.update(getattr(importlib.import_module(f"btf_addon.compress.{_m}"), "STIFF_PARAMS", {}))

ALL = compressors()
LINEAR_EXACT = ["fmf", "dfmf", "pvmf", "pcmf", "tensor", "svd", "hf", "cmf", "raw"]


def _ring_sampling(grazing=None, extra=None):
    rings = [(0, 1, 0), (30, 4, 0), (60, 6, 0)]
    if grazing is not None:
        rings.append((grazing, 6, 15))
    s = Sampling.from_rings(rings, "stiff")
    if extra is not None:
        th, ph = np.append(s.theta, extra[0]), np.append(s.phi, extra[1])
        s = Sampling(th, ph, "stiff+")
    return s


def _smooth(views, lights, h=4, w=4, seed=0):
    """A plausible positive BTF: albedo × (diffuse + Blinn–Phong) × cos θ_l."""
    rng = np.random.default_rng(seed)
    v, l = views.vectors, lights.vectors
    hv = v[:, None] + l[None]
    hv /= np.maximum(np.linalg.norm(hv, axis=-1, keepdims=True), 1e-12)
    spec = np.clip(hv[..., 2], 0, 1) ** 20
    cos = np.clip(l[:, 2], 0, 1)[None, :]
    alb = rng.uniform(0.2, 0.9, (h, w, 3))
    ks = rng.uniform(0.1, 0.5, (h, w))
    d = (alb[None, None] * (cos[..., None, None, None] * 0.8)
         + (ks[None, None, :, :, None] * (spec * cos)[..., None, None, None]))
    return d.astype(np.float32)


def _lobe(views, lights, n, h=2, w=2):
    v, l = views.vectors, lights.vectors
    refl = l * np.array([-1, -1, 1])
    c = np.clip((v[:, None] * refl[None]).sum(-1), 0, 1) ** n
    return np.broadcast_to((0.05 + 10.0 * c)[:, :, None, None, None], c.shape + (h, w, 3)).astype(np.float32)


def case(name, bound=1.0, absolute=False, params=None, refuse=False):
    def deco(fn):
        CASES[name] = dict(make=fn, bound=bound, absolute=absolute, params=params or {}, refuse=refuse)
        return fn
    return deco


CASES = {}
S = _ring_sampling()


@case("grazing_75")
def _():
    s = _ring_sampling(75)
    return BTF(_smooth(s, s), s, s)


@case("grazing_85")
def _():
    s = _ring_sampling(85)
    return BTF(_smooth(s, s), s, s)


@case("grazing_89")
def _():
    s = _ring_sampling(89)
    return BTF(_smooth(s, s), s, s)


@case("black_texels")
def _():
    d = _smooth(S, S)
    d[:, :, 1:3, 0:2] = 0
    return BTF(d, S, S)


@case("all_black", bound=1e-6, absolute=True)
def _():
    return BTF(np.zeros((len(S), len(S), 3, 3, 3), np.float32), S, S)


@case("constant")
def _():
    return BTF(np.full((len(S), len(S), 4, 4, 3), 0.5, np.float32), S, S)


@case("rank1")
def _():
    rng = np.random.default_rng(4)
    f, g = rng.uniform(0.2, 1, len(S)), rng.uniform(0.2, 1, len(S))
    sp = rng.uniform(0.1, 1, (4, 4, 3))
    return BTF((f[:, None, None, None, None] * g[None, :, None, None, None] * sp).astype(np.float32), S, S)


@case("dynamic_range_1e-4_1e4", bound=1.5)
def _():
    rng = np.random.default_rng(5)
    d = 10.0 ** rng.uniform(-4, 4, (len(S), len(S), 3, 3, 3))
    return BTF(d.astype(np.float32), S, S)


@case("specular_peaks_1e4")
def _():
    d = _smooth(S, S)
    d[3, 5] *= 1e4            # one view/light pair 4 orders of magnitude above the rest
    return BTF(d, S, S)


@case("sharp_lobe_n1000")
def _():
    s = _ring_sampling(75)
    return BTF(_lobe(s, s, 1000), s, s)


@case("sharp_lobe_n10000")
def _():
    s = _ring_sampling(75)
    return BTF(_lobe(s, s, 10000), s, s)


@case("near_duplicate_directions")
def _():
    s = _ring_sampling(extra=(np.radians(30) + 3e-4, 0.0))     # 3e-4 rad from a measured one
    return BTF(_smooth(s, s), s, s)


@case("single_texel")
def _():
    return BTF(_smooth(S, S, 1, 1), S, S)


@case("single_view")
def _():
    v = Sampling.from_degrees([30], [45])
    return BTF(_smooth(v, S), v, S)


@case("single_light")
def _():
    l = Sampling.from_degrees([45], [90])
    return BTF(_smooth(S, l), S, l)


@case("single_pair_single_texel")
def _():
    v, l = Sampling.from_degrees([0], [0]), Sampling.from_degrees([30], [0])
    return BTF(np.full((1, 1, 1, 1, 3), 0.3, np.float32), v, l)


@case("clusters_empty_out", params={"clusters": 8})
def _():
    d = _smooth(S, S)
    d[:, :, :, :] = d[:, :, :1, :1]          # 16 identical texels: most clusters have nothing to hold
    d[:, :, 2:, :] *= 0.5
    return BTF(d, S, S)


@case("more_clusters_than_texels", params={"clusters": 64})
def _():
    return BTF(_smooth(S, S, 2, 2), S, S)


@case("nan_input", refuse=True)
def _():
    d = _smooth(S, S)
    d[2, 3, 1, 1, 0] = np.nan
    return BTF(d, S, S)


@case("inf_input", refuse=True)
def _():
    d = _smooth(S, S)
    d[0, 0, 0, 0, 2] = np.inf
    return BTF(d, S, S)


@case("beyond_half_range_f16", params={"quant": "f16"})
def _():
    return BTF(_smooth(S, S) * np.float32(1e6), S, S)


@case("u8_quant_dynamic_range", bound=1.5, params={"quant": "u8"})
def _():
    rng = np.random.default_rng(6)
    return BTF((10.0 ** rng.uniform(-2, 2, (len(S), len(S), 2, 2, 3))).astype(np.float32), S, S)


@case("tiny_values_1e-30")
def _():
    return BTF(_smooth(S, S) * np.float32(1e-30), S, S)


@case("uint8_srgb_storage")
def _():
    d = np.round(np.clip(_smooth(S, S), 0, 1) ** (1 / 2.2) * 255).astype(np.uint8)
    return BTF(d, S, S, scale=2.0, transfer="srgb")


@case("random_noise", bound=1.5)
def _():
    return BTF(np.random.default_rng(7).random((len(S), len(S), 4, 4, 3)).astype(np.float32), S, S)


# tight bounds where the model family represents the case exactly
EXACT = {
    "constant": {m: 1e-3 for m in LINEAR_EXACT},
    "rank1": {m: 1e-3 for m in LINEAR_EXACT},
    "single_texel": {"raw": 0.0},
    "single_pair_single_texel": {m: 1e-3 for m in LINEAR_EXACT},
}


# (case, method) pairs where a BTFError refusal is the right answer besides NaN/Inf input; every
# other refusal fails the test, so a method cannot pass the suite by refusing
ALLOWED_REFUSALS = set()


def _params(method, case_params):
    p = dict(PARAMS.get(method, {}))
    for k, v in case_params.items():
        if k == "clusters" and "clusters" not in p:
            continue          # only methods that cluster get the cluster count
        if k == "quant" and method == "raw":
            p[k] = v
            continue
        p[k] = v
    return p


@pytest.mark.parametrize("method", ALL)
def test_scale_invariance(method):
    """Multiplying a BTF by 1e-30 or 1e6 must not change any method's relative error (float32 would
    underflow or lose the small terms if a method worked on raw magnitudes)."""
    base = _smooth(S, S)
    rels = []
    for factor in (1.0, 1e-30, 1e6):
        btf = BTF(base * np.float32(factor), S, S)
        dec = encode(btf, method, **PARAMS.get(method, {})).decode_all().astype(np.float64)
        ref = btf.to_linear(np.asarray(btf.data)).reshape(dec.shape).astype(np.float64)
        assert np.all(np.isfinite(dec)), (method, factor)
        rels.append(np.sqrt(np.mean((dec - ref) ** 2) / np.mean(ref ** 2)))
    assert rels[1] <= rels[0] * 1.05 + 1e-3, (method, rels)
    assert rels[2] <= rels[0] * 1.05 + 1e-3, (method, rels)


def test_enough_cases_and_methods():
    assert len(CASES) >= 20
    assert {"fmf", "pcmf", "raw"} <= set(ALL)
    assert all(m in PARAMS for m in ALL), [m for m in ALL if m not in PARAMS]


@pytest.mark.parametrize("method", ALL)
@pytest.mark.parametrize("name", list(CASES))
def test_stiff(name, method):
    c = CASES[name]
    btf = c["make"]()
    params = _params(method, c["params"])
    try:
        comp = encode(btf, method, **params)
    except BTFError as e:
        assert str(e)                      # a clear refusal names the problem …
        assert c["refuse"] or (name, method) in ALLOWED_REFUSALS, f"{method} refused {name}: {e}"
        return
    assert not c["refuse"], f"{method} accepted {name}"   # … and the only one for NaN/Inf input
    dec = comp.decode_all()
    assert dec.shape == (btf.n_views, btf.n_lights, btf.n_texels, btf.n_channels)
    assert np.all(np.isfinite(dec)), f"{method} decodes NaN/Inf on {name}"
    ref = btf.to_linear(np.asarray(btf.data)).reshape(dec.shape).astype(np.float64)
    err = float(np.sqrt(np.mean((dec - ref) ** 2)))
    if c["absolute"]:
        assert err <= c["bound"], f"{method} on {name}: rmse {err:g}"
        return
    rel = err / float(np.sqrt(np.mean(ref ** 2)))
    bound = EXACT.get(name, {}).get(method, c["bound"])
    assert rel <= bound, f"{method} on {name}: relative rmse {rel:.3g} > {bound}"
