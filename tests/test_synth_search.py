"""The accelerated searches of synthesis against brute force (issue 9 §8: the speed work must not change
what is found).

- quilting's all-positions overlap SSD (1-D spectra, strips split into rows and columns) against the SSD
  summed texel by texel at every position, for strip masks and arbitrary ones;
- the k-coherence sets (float32 products, row argmins) against an exhaustive float64 nearest search;
- one pixel-synthesis sub-pass (strided slices, shifted candidate tables) against a per-texel loop that
  builds each texel's neighbourhood and Tong et al.'s 9k candidates directly, plain and toroidal;
- the minimum-error cut on overlaps wider than those of ``test_synth``.
"""
import itertools

import numpy as np
import pytest

from btf_addon.synth import pixel
from btf_addon.synth.quilt import OverlapSearch, min_error_cut, path_cost


def brute_ssd(E, old, mask):
    h, w = E.shape[:2]
    ph, pw = mask.shape
    out = np.empty((h - ph + 1, w - pw + 1))
    for u in range(out.shape[0]):
        for v in range(out.shape[1]):
            d = E[u:u + ph, v:v + pw] - old
            out[u, v] = (d[mask] ** 2).sum()
    return out


def masks(ph, pw, ov, rng):
    L = np.zeros((ph, pw), bool)
    L[:ov] = True
    L[:, :ov] = True
    ring = L.copy()
    ring[-ov:] = True
    ring[:, -ov:] = True
    left = np.zeros((ph, pw), bool)
    left[:, :ov] = True
    top = np.zeros((ph, pw), bool)
    top[:ov] = True
    return {"L": L, "ring": ring, "left": left, "top": top, "random": rng.random((ph, pw)) < 0.35,
            "full": np.ones((ph, pw), bool)}


@pytest.mark.parametrize("shape,patch", [((23, 19), (8, 8)), ((20, 26), (9, 6))])
def test_overlap_ssd_equals_brute_force(shape, patch):
    rng = np.random.default_rng(7)
    E = rng.standard_normal(shape + (4,))
    search = OverlapSearch(E)
    for name, m in masks(*patch, 2, rng).items():
        old = rng.standard_normal(patch + (4,))
        got = search.errors(old, m)
        want = brute_ssd(E, old, m)
        assert got.shape == want.shape, name
        assert np.allclose(got, want, rtol=1e-9, atol=1e-9 * want.max()), name


def test_overlap_ssd_is_zero_where_the_patch_came_from():
    rng = np.random.default_rng(8)
    E = rng.standard_normal((30, 30, 3))
    m = masks(10, 10, 3, rng)["L"]
    err = OverlapSearch(E).errors(E[12:22, 5:15], m)
    assert np.unravel_index(err.argmin(), err.shape) == (12, 5)
    assert err[12, 5] < 1e-9 * np.median(err)


def brute_kcoherence(N, k, r):
    h, w, m = N.shape
    X = N.reshape(-1, m).astype(np.float64)
    ys, xs = np.divmod(np.arange(h * w), w)
    interior = (ys >= r) & (ys < h - r) & (xs >= r) & (xs < w - r)
    out = []
    for i in range(h * w):
        d = ((X - X[i]) ** 2).sum(1)
        allowed = interior & ((np.abs(ys - ys[i]) > r) | (np.abs(xs - xs[i]) > r))
        order = np.flatnonzero(allowed)[np.argsort(d[allowed], kind="stable")]
        out.append([i] + list(order[:k - 1]))
    return np.array(out)


def test_kcoherence_sets_equal_exhaustive_search():
    rng = np.random.default_rng(9)
    N = rng.standard_normal((14, 17, 5)).astype(np.float32)
    got = pixel._kcoherence(N, 4, 2, block_entries=7 * 14 * 17)     # several blocks
    assert np.array_equal(got, brute_kcoherence(N, 4, 2))


def reference_subpass(El, Nx, K, S, py, px, r, nmu, nbasis, tileable, kappa):
    """Per-texel loop: neighbourhood, 9k candidates (Tong et al.), biased distance, best candidate."""
    eh, ew, d = El.shape
    sh, sw = S.shape[:2]
    k = K.shape[1]
    best = {}
    for y in range(py, sh, 2):
        for x in range(px, sw, 2):
            def at(qy, qx):
                return (qy % sh, qx % sw) if tileable else (min(max(qy, 0), sh - 1), min(max(qx, 0), sw - 1))
            neigh = np.concatenate([El[tuple(S[at(y + i, x + j)])] for i in range(-r, r + 1)
                                    for j in range(-r, r + 1)])
            no = (neigh.astype(np.float64) @ nbasis) - nmu
            cands = []
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    qy, qx = at(y + dy, x + dx)
                    sy, sx = S[qy, qx]
                    shy, shx = (dy, dx) if tileable else (qy - y, qx - x)
                    for j in range(k):
                        cy, cx = np.divmod(K[sy * ew + sx, j], ew)
                        cy, cx = cy - shy, cx - shx
                        if not (0 <= cy < eh and 0 <= cx < ew):
                            cy, cx = S[y, x]
                        cands.append((cy, cx))
            dist = [((Nx[cy, cx].astype(np.float64) - no) ** 2).sum() * (1.0 if j % k == 0 else 1.0 + kappa)
                    for j, (cy, cx) in enumerate(cands)]
            best[y, x] = cands[int(np.argmin(dist))]
    return best


@pytest.mark.parametrize("tileable", [False, True])
def test_pixel_subpass_equals_a_per_texel_loop(tileable):
    rng = np.random.default_rng(10)
    eh, ew, d, r, k = 13, 15, 3, 2, 3
    El = rng.standard_normal((eh, ew, d)).astype(np.float32)
    Nx_full = pixel._stack(El, r, wrap=False).reshape(eh * ew, -1).astype(np.float64)
    nmu, nbasis = pixel._pca(Nx_full, 8)
    Nx = ((Nx_full - nmu) @ nbasis).astype(np.float32).reshape(eh, ew, -1)
    K = pixel._kcoherence(Nx, k, r)
    sh, sw = 9, 11
    S = np.stack([rng.integers(0, eh, (sh, sw)), rng.integers(0, ew, (sh, sw))], -1)
    Sf = S[..., 0] * ew + S[..., 1]
    nb32 = nbasis.astype(np.float32)
    mu32 = (nmu @ nbasis).astype(np.float32)
    for py, px in itertools.product((0, 1), (0, 1)):
        got = pixel._subpass(El.reshape(eh * ew, d), Nx.reshape(eh * ew, -1), pixel._shift_tables(K, eh, ew), Sf,
                             py, px, r, mu32, nb32, tileable, 1.0, k, chunk=7)
        want = reference_subpass(El, Nx, K, S, py, px, r, nmu @ nbasis, nbasis, tileable, 1.0)
        for (y, x), (cy, cx) in want.items():
            assert got[(y - py) // 2, (x - px) // 2] == cy * ew + cx, (py, px, y, x)


def test_min_error_cut_on_wider_overlaps_equals_brute_force():
    rng = np.random.default_rng(11)
    for rows, cols in ((6, 6), (3, 9), (7, 2)):
        err = rng.random((rows, cols))
        path = min_error_cut(err)
        assert all(abs(int(a) - int(b)) <= 1 for a, b in zip(path, path[1:]))
        best = min(path_cost(err, q) for q in itertools.product(range(cols), repeat=rows)
                   if all(abs(a - b) <= 1 for a, b in zip(q, q[1:])))
        assert path_cost(err, path) == pytest.approx(best, abs=1e-12)
