"""The variable-projection Lafortune fit (issue 24): its parts against independent truth.

* ``merge_equal_geometry``: the merged problem's cost plus its offset is the original cost, for any
  lobe parameters (checked against the residual of the original data computed here).
* ``nnls_small``: the Karush–Kuhn–Tucker conditions of the non-negative least squares hold (they are
  necessary and sufficient for this convex problem, so they identify the optimum without a second
  solver).
* ``fit_lobes_vp``: exact lobes are recovered (see also test_lafortune.py, which runs the VP fit through
  ``laf``), its result does not depend on the batch size, and on data the model does not fit it ends
  no higher than the joint LM it replaced.
"""
import numpy as np
import pytest

from btf_addon.compress import lafortune as LF
from btf_addon.compress import lm
from btf_addon.data.btf import BTF
from btf_addon.data.sampling import Sampling
from btf_addon.tasks import progress

UBO = Sampling.ubo2003()


def _geometry():
    V = L = UBO.vectors
    P = (V[:, None, :] * L[None, :, :]).reshape(-1, 3)
    R = np.tile(np.maximum(L[:, 2], 0.0), len(V))
    return P, R


def _direct_cost(P, R, Y, rho_d, rho_s, C, eta):
    """0.5 Σ (f - y)² with the model written out here (not lm.model)."""
    d = np.einsum("mi,bki->bkm", P, C)
    s = np.where(d > 0, np.maximum(d, 1e-300) ** np.exp(eta)[:, :, None], 0.0)
    f = rho_d[:, None, :] + np.einsum("bkm,bkc->bmc", s, rho_s)
    Rb = np.broadcast_to(R, (len(Y), len(P)))
    r = Rb[:, :, None] * f - Y
    return 0.5 * np.sum(r * r, axis=(1, 2))


@pytest.mark.parametrize("per_item_rows", [False, True])
def test_merged_geometry_cost_is_the_original_cost(per_item_rows):
    P, R = _geometry()
    rng = np.random.default_rng(1)
    B = 3
    if per_item_rows:                      # SLAF's row scale: one per item (a view scale T(v) folded in)
        R = R[None] * rng.uniform(0.5, 2.0, (B, len(P)))
    Y = rng.uniform(0.0, 1.0, (B, len(P), 3))
    Pm, Rm, Ym, off = lm.merge_equal_geometry(P, R, Y)
    assert len(Pm) < 0.5 * len(P)          # v∘l = l∘v (and the pole view) merge
    for _ in range(3):
        rho_d = rng.uniform(0, 0.5, (B, 3))
        rho_s = rng.uniform(0, 2, (B, 2, 3))
        C = rng.uniform(-1, 1, (B, 2, 3))
        C[:, :, 2] = np.abs(C[:, :, 2])
        eta = np.log(rng.uniform(1, 50, (B, 2)))
        want = _direct_cost(P, R, Y, rho_d, rho_s, C, eta)
        got = _direct_cost(Pm, Rm, Ym, rho_d, rho_s, C, eta) + off
        # both are sums of ~6561 positive terms of similar size in float64: relative rounding
        # ≤ M·eps ≈ 1.5e-12 in the worst case
        np.testing.assert_allclose(got, want, rtol=1e-11)


def test_merge_refuses_nothing_and_skips_distinct_geometry():
    rng = np.random.default_rng(2)
    P = rng.normal(size=(50, 3))
    assert lm.merge_equal_geometry(P, np.ones(50), rng.uniform(size=(2, 50, 3))) is None


@pytest.mark.parametrize("q", [1, 3, 5])
def test_nnls_small_meets_the_kkt_conditions(q):
    rng = np.random.default_rng(q)
    B, M, nc = 100, 40, 3
    A = rng.normal(size=(B, M, q))
    A[: B // 2, :, -1] = A[: B // 2, :, 0] * (1 + 1e-9)       # nearly collinear columns
    A[B // 4: B // 2, :, 0] = 0.0                              # a dead column (a lobe with s ≡ 0)
    y = rng.normal(size=(B, M, nc)) + 0.3 * A.sum(axis=2, keepdims=True)
    G = np.swapaxes(A, 1, 2) @ A
    b = np.swapaxes(A, 1, 2) @ y
    x = lm.nnls_small(G, b)
    assert np.all(x >= 0) and np.all(np.isfinite(x))
    grad = G @ x - b                                          # gradient of 0.5 xᵀGx - bᵀx
    # tolerance: the rounding of G x and b, ~eps·(|G||x| + |b|) per entry, times the conditioning of
    # the nearly collinear pairs (1e9 · eps ≈ 1e-7 relative on their solutions)
    tol = 1e-6 * (np.abs(G) @ np.abs(x) + np.abs(b))
    free = x > 0
    assert np.all(np.abs(grad[free]) <= tol[free])            # stationary where free
    assert np.all(grad[~free] >= -tol[~free])                 # no descent into the feasible set


def _noisy_two_lobe_items(T=12, seed=6):
    """Two known lobes per texel times a deterministic non-model pattern (±15 %, per pair)."""
    rng = np.random.default_rng(seed)
    P, R = _geometry()
    rho_d = rng.uniform(0.1, 0.4, (T, 3))
    rho_s = rng.uniform(0.5, 1.0, (T, 2, 3))
    C = np.array([-1.0, -1.0, 1.0]) * rng.uniform(0.6, 1.0, (T, 2, 3))
    C = C / np.abs(C).max(axis=-1, keepdims=True)
    eta = np.log(np.stack([rng.uniform(20, 60, T), rng.uniform(1, 4, T)], axis=1))
    d = np.einsum("mi,bki->bkm", P, C)
    s = np.where(d > 0, np.maximum(d, 1e-300) ** np.exp(eta)[:, :, None], 0.0)
    f = R[None, :, None] * (rho_d[:, None, :] + np.einsum("bkm,bkc->bmc", s, rho_s))
    return f * (1 + 0.15 * np.sin(np.arange(len(P)) * 0.37))[None, :, None], P, R


def test_vp_ends_no_higher_than_the_joint_lm_on_data_the_model_misses():
    Y, P, R = _noisy_two_lobe_items()
    old = lm.fit_lobes(Y, P, R, 2, LF._laf_candidates(), iterations=60)
    new = lm.fit_lobes_vp(Y, P, R, 2, LF._laf_candidates(LF.LAF_SHAPES_VP), iterations=60)
    assert np.all(new["status"] == 0)
    # the two stop by different rules (joint LM at 1e-6 relative decrease, VP at 1e-4 with exact
    # albedos) and a texel may end in a different local minimum with either (here one texel is 2.4 %
    # higher with VP, another 1.3 % lower; 0.08 % higher in total; on corduroy VP ends 0.1-0.25 %
    # lower, docs/performance.md): the bound is 1 %, well below the 5-10 % a fit that stopped near its
    # start would leave
    assert new["cost"].sum() <= old["cost"].sum() * 1.01
    assert new["iterations"].mean() < old["iterations"].mean()
    # the reported cost is the cost of the returned parameters on the original data
    direct = _direct_cost(P, R, Y, new["rho_d"], new["rho_s"], new["C"], new["eta"])
    np.testing.assert_allclose(new["cost"], direct, rtol=1e-9)


def test_vp_batches_match_one_batch(monkeypatch):
    Y, P, R = _noisy_two_lobe_items(T=7)
    whole = lm.fit_lobes_vp(Y, P, R, 2, LF._laf_candidates(), iterations=40)
    monkeypatch.setattr(lm, "VP_BATCH_MEASUREMENTS", 3 * 3105)  # batches of 3, 3 and 1 merged texels
    split = lm.fit_lobes_vp(Y, P, R, 2, LF._laf_candidates(), iterations=40)
    for k in whole:
        np.testing.assert_allclose(split[k], whole[k], rtol=1e-9, atol=1e-12)


def _exact_btf():
    rng = np.random.default_rng(3)
    T = 4
    P, R = _geometry()
    rho_d = rng.uniform(0.05, 0.5, (T, 3))
    rho_s = rng.uniform(0.3, 2.0, (T, 1, 3))
    C = np.array([-1.0, -1.0, 1.0]) * rng.uniform(0.75, 1.0, (T, 1, 3))
    C = C / np.abs(C).max(axis=-1, keepdims=True)
    n = rng.uniform(4, 60, (T, 1))
    d = np.einsum("mi,bki->bkm", P, C)
    s = np.where(d > 0, np.maximum(d, 1e-300) ** n[:, :, None], 0.0)
    f = R[None, :, None] * (rho_d[:, None, :] + np.einsum("bkm,bkc->bmc", s, rho_s))
    data = np.moveaxis(f.reshape(T, 81, 81, 3), 0, 2).reshape(81, 81, 2, 2, 3).astype(np.float32)
    return BTF(data, UBO, UBO, cosine_included=True), n


@pytest.mark.parametrize("fitter", ["vp", "lm"])
def test_both_fitters_recover_an_exact_lobe(fitter):
    btf, n = _exact_btf()
    out, res = LF.fit_laf_streamed(btf, lobes=1, iterations=60, fitter=fitter)
    assert np.all(np.concatenate([r["status"] for r in res]) == 0)
    assert np.max(np.abs(np.exp(out["log_n"]) - n) / n) < 1e-3


def test_laf_prints_progress_per_block():
    import io
    btf, _ = _exact_btf()
    buf = io.StringIO()
    with progress.reporting("laf", stream=buf, interval=0.0):
        LF.fit_laf_streamed(btf, lobes=1, iterations=5, block_bytes=1 << 20)
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith("laf: pass 1: 0/2 blocks") and lines[-1].startswith("laf: pass 1: 2/2 blocks")


@pytest.mark.parametrize("transfer", ["linear", "srgb"])
def test_laf_8bit_rows_sent_as_stored_fit_as_in_one_process(transfer):
    """Worker processes get an 8-bit BTF's rows as stored (uint8) and convert them with the BTF's own
    table: the fit is bit for bit the one that reads linear float32 rows in this process."""
    btf32, _ = _exact_btf()
    f = np.asarray(btf32.data, dtype=np.float64)
    data8 = np.clip(np.round(f / f.max() * 255.0), 0, 255).astype(np.uint8)
    btf = BTF(data8, UBO, UBO, scale=float(f.max()), transfer=transfer, cosine_included=True)
    lut = LF._u8_table(btf)
    assert lut is not None and lut.dtype == np.float32
    np.testing.assert_array_equal(lut[LF._read_items_u8(btf, 0, 2)], LF._read_items(btf, 0, 2, keep_float32=True))
    one, res1 = LF.fit_laf_streamed(btf, lobes=1, iterations=20, block_bytes=1 << 20, workers=1)
    two, res2 = LF.fit_laf_streamed(btf, lobes=1, iterations=20, block_bytes=1 << 20, workers=2)
    assert len(res2) == 2                               # two row blocks, so two worker processes
    for k in one:
        np.testing.assert_array_equal(two[k], one[k])
    # a float32 BTF is not sent as 8-bit values
    assert LF._u8_table(btf32) is None
