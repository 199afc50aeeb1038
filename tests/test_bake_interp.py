"""Cosine-weighted light interpolation of cosine-included BTFs (issue 22 item 4): exact for the cosine itself,
measured directions untouched, continuous everywhere (also across the outermost ring)."""
import numpy as np

from btf_addon.data.btf import BTF
from btf_addon.data.sampling import Sampling, sph_to_vec


def _lambert_values(s):
    return np.cos(s.theta)                   # a white Lambertian with the cosine included reads cos θ_l


def test_cosine_weights_reproduce_cos_theta_inside_the_hull():
    rng = np.random.default_rng(5)
    for s in (Sampling.ubo2003(), Sampling.ubo2014()):
        th = rng.uniform(0, np.radians(73.0), 3000)      # inside the hull: the 75° ring's chords reach 74.4° in
        ph = rng.uniform(0, 2 * np.pi, 3000)
        d = sph_to_vec(th, ph)
        idx, w = s.interp_weights(d, cosine=True)
        got = (_lambert_values(s)[idx] * w).sum(1)
        # float64 throughout: exact up to rounding (w_i cos θ_q / cos θ_i summed with Σ w_i = 1)
        assert np.allclose(got, np.cos(th), rtol=1e-12, atol=1e-12)
        idx0, w0 = s.interp_weights(d)
        plain = (_lambert_values(s)[idx0] * w0).sum(1)
        assert np.abs(plain / np.cos(th) - 1).max() > 0.01      # the chord the plain weights give is off


def test_measured_directions_and_views_unchanged():
    s = Sampling.ubo2003()
    i0, w0 = s.interp_weights(s.vectors)
    i1, w1 = s.interp_weights(s.vectors, cosine=True)
    assert np.array_equal(i0, i1) and np.array_equal(w0, w1)
    rng = np.random.default_rng(0)
    b = BTF(rng.random((3, 81, 2, 2, 3)).astype(np.float32), Sampling.from_degrees([0, 30, 60], [0, 90, 200]), s)
    for il in (0, 17, 80):
        assert np.array_equal(b.slice(b.views.vectors[1], s.vectors[il]), b.image(1, il))
    # a BTF without the cosine keeps the plain weights
    b.cosine_included = False
    l = s.vectors[[20, 45]].mean(0)
    l /= np.linalg.norm(l)
    il, wl = s.interp_weights(l)
    assert np.allclose(b.slice(b.views.vectors[0], l), sum(wl[k] * b.image(0, il[k]) for k in range(3)), atol=1e-6)


def test_cosine_weights_are_continuous_across_rings_and_hull():
    s = Sampling.ubo2003()
    vals = np.random.default_rng(3).uniform(0.2, 1.0, len(s)) * np.cos(s.theta)
    # across the outermost ring (75°) and towards the horizon, at azimuths between and on ring directions
    for phi in np.radians([0.0, 7.5, 11.0]):
        th = np.radians(np.linspace(55, 89, 6801))
        idx, w = s.interp_weights(sph_to_vec(th, np.full_like(th, phi)), cosine=True)
        g = (vals[idx] * w).sum(1)
        assert np.abs(np.diff(g)).max() < 2e-3, np.abs(np.diff(g)).max()   # step 0.005°: no jump
    ph = np.linspace(0, 2 * np.pi, 8001)
    for t in np.radians([67.8, 74.9, 75.1]):
        idx, w = s.interp_weights(sph_to_vec(np.full_like(ph, t), ph), cosine=True)
        g = (vals[idx] * w).sum(1)
        assert np.abs(np.diff(g)).max() < 2e-3
