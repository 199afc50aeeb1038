"""Analytic-model BTF compression of the seed's §3.1 (eq. 1–7).

Methods (all registered with ``encode(btf, method, **params)``):

``laf``     Lafortune lobes per texel (McAllister et al., eq. 1–3)::

                BTF(x, v, l) ≈ R(l) · (ρ_d + Σ_j ρ_s,j (vᵀ D_j l)⁺^n_j)

            ``D_j = diag(Cx, Cy, Cz)``, RGB ρ_d and ρ_s,j, 1 ≤ k ≤ 4 lobes.
``slaf``    scaled Lafortune lobes (Daubert et al., eq. 4): the LAF model
            times a per-texel, per-measured-view scale ``T_x(v)``
            (colour-neutral: one scalar per texel and view; interpolated
            barycentrically over the 3 nearest measured views elsewhere).
``rf-ptm``  reflectance fields (Meseth et al., eq. 5) with a biquadratic
            polynomial texture map per texel, measured view and channel in
            the light's (l_u, l_v) = (l_x, l_y).
``rf-laf``  reflectance fields with Lafortune lobes (eq. 6): per texel and
            measured view, ``R(l) (ρ_d + ρ_s Σ_j w_j (a_j · l)⁺^n_j)`` with
            luminance lobes scaling RGB albedos ρ_d, ρ_s.
``rfp``     reflectance-field polynomials (Filip–Haindl, eq. 7): a one-lobe
            per-view luminance lobe ``s_x,v(l)`` per texel and a polynomial
            ``Σ_i a_i (ρ_d + ρ_s s)^(i-1)`` whose coefficients belong to each
            measured (view, light, channel) and are shared by the texels,
            interpolated over the 3 nearest lights and views.

The cosine factor ``R(l)``: the measured values include ``cos θ_l`` when
``btf.cosine_included``; the lobe models (laf, slaf, rf-laf, rfp) are ABRDF
models *without* the cosine and are multiplied by ``R(l) = max(l_z, 0)`` in
that case (``R = 1`` otherwise). Fitting the data residual in data units is
then the cosine-weighted ABRDF loss. The PTM (rf-ptm) models the recorded
values directly, as Malzbender's PTMs do (their cosine is part of the
biquadratic).

Eq. 7 in the seed writes the polynomial coefficients with a texel index; one
coefficient set per texel, view *and* light has k unknowns for a single
measured value (k times the raw data, underdetermined), so here the
coefficients are shared by all texels as in Filip and Haindl's polynomial
extension of the one-lobe Lafortune model, and the texel dependence lives in
the argument ``ρ_s,x,v s_x,v(l)`` (plus ``ρ_d,x,v``, see ``rfp``).

Directions below the horizon (``z < 0``) decode to 0. Decoded RF-PTM and
RFP values are clamped at 0 (both polynomials can dip below it between
samples; a BTF value cannot).

Fit diagnostics: ``comp.info_['fit']`` summarizes the LM convergence
(fractions converged / stalled / out of iterations, iterations, final cost,
fit RMSE) and is saved with the container; ``comp.fit_maps`` holds the
per-item maps (``status``, ``iterations``, ``rmse``; (H, W) for laf/slaf,
(n_views, H, W) for rf-laf/rfp) of the encode and is not saved.

Stored arrays: see each class; ``quant`` selects the storage of every array
(``f32``, ``f16``, ``u16``, ``u8``, through ``quant.quantize_array``: one
scale/bias per entry of the last axis); exponents are stored as ``log n``.
"""
from __future__ import annotations

import copy

import numpy as np

from ..errors import BTFError
from .base import Compressed, paired_dirs, register_method
from ..tasks import parallel
from . import lm, quant

LUMA = np.array([0.2126, 0.7152, 0.0722])   # Rec. 709 luminance of linear sRGB
DEFAULT_BLOCK_BYTES = 96 << 20
PARALLEL_MIN_MEASUREMENTS = 1 << 24   # texels × pairs below which ``workers=0`` fits in this process
F32_SAFE = 1e30
N_GRID = (1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0)
# LAF start shapes (max-norm canonical): mirror, off-specular, two anisotropic, retro, normal
LAF_SHAPES = ((-1.0, -1.0, 1.0), (-1.0, -1.0, 0.5), (-1.0, -0.5, 1.0), (-0.5, -1.0, 1.0),
              (1.0, 1.0, 1.0), (0.0, 0.0, 1.0))
# the variable-projection fit's start shapes: those plus a flatter and a steeper off-specular, a
# mirror lobe pulled toward the normal and a half-retro one. Measured on corduroy (3 × 64 texels from
# the 64² and 256² samples, 2 lobes): 7.3–8.3 iterations instead of 8.6–10.3 and a 0.1–0.25 % lower
# cost (the base set ended 0.1 % above the joint LM on the 64² texels)
LAF_SHAPES_VP = LAF_SHAPES + ((-1.0, -1.0, 0.25), (-0.5, -0.5, 1.0), (-1.0, -1.0, 0.75), (0.5, 0.5, 1.0))

# small, fast parameters for the shared stiff/extreme suite
STIFF_PARAMS = {
    "laf": {"lobes": 1, "iterations": 30},
    "slaf": {"lobes": 1, "iterations": 20, "rounds": 2},
    "rf-ptm": {},
    "rf-laf": {"lobes": 1, "iterations": 20},
    "rfp": {"degree": 2, "iterations": 20},
}


# ---------------------------------------------------------------------------
# parameter checks and storage
# ---------------------------------------------------------------------------

def _int_param(name, value, lo, hi):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise BTFError(f"{name} must be an integer, got {value!r}")
    value = int(value)
    if not lo <= value <= hi:
        raise BTFError(f"absurd {name} = {value} (allowed {lo}..{hi})")
    return value


def _check_params(method, params, allowed):
    extra = sorted(set(params) - set(allowed))
    if extra:
        raise BTFError(f"{method}: unknown parameter(s) {', '.join(extra)}; "
                       f"known: {', '.join(sorted(allowed))}")


def _check_quant(q):
    return quant.check_mode(q)


def _store(comp, arrays, mode):
    """Put float arrays into ``comp.arrays`` in the storage ``mode`` (``quant.quantize_array``).

    Every array gets one scale (and bias for u8/u16) per entry of its last
    axis. ``info_['quant_error']`` records the error of each array,
    ``info_['quant_rmse']`` / ``['quant_rel']`` the error the quantization
    adds to decoded values (against the float32 model).
    """
    # float32 storage must not turn a huge (unobservable) lobe albedo into Inf
    arrays = {k: np.clip(np.nan_to_num(np.asarray(a, dtype=np.float64)), -F32_SAFE, F32_SAFE)
              for k, a in arrays.items()}
    comp.arrays = {}
    comp.info_["quant"] = mode
    errs = {}
    for k, a in arrays.items():
        stored, err = quant.quantize_array(a.astype(np.float32), mode)
        for sk, sa in stored.items():
            comp.arrays[f"{k}{sk}"] = sa
        errs[k] = err
    comp.__dict__.pop("_deq", None)
    if mode == "f32":
        return
    comp.info_["quant_error"] = errs
    exact = copy.copy(comp)
    exact.__dict__.pop("_deq", None)
    exact.arrays = {k: a.astype(np.float32) for k, a in arrays.items()}
    comp._exact = exact          # encode() measures fit_* and quant_* on both decodes


def _array(comp, name):
    """Float64 copy of a stored array, dequantized, cached on the object."""
    cache = comp.__dict__.setdefault("_deq", {})
    if name not in cache:
        cache[name] = np.asarray(quant.dequantize_array(comp.arrays, name), dtype=np.float64)
    return cache[name]


_dirs = paired_dirs


def _texel_index(comp, texels):
    if texels is None:
        return np.arange(comp.n_texels)
    t = np.asarray(texels, dtype=np.int64).ravel()
    if len(t) and (t.min() < 0 or t.max() >= comp.n_texels):
        raise BTFError(f"texel index outside 0..{comp.n_texels - 1}")
    return t


def _cos_factor(l, cosine_included):
    """``R(l)`` of the module docstring, (N,)."""
    return np.maximum(l[:, 2], 0.0) if cosine_included else np.ones(len(l))


def _row_blocks(btf, per_texel_bytes, block_bytes):
    """Row ranges whose texels fit the block budget (at least one row)."""
    rows = max(1, int(block_bytes // max(1, per_texel_bytes * btf.width)))
    for y0 in range(0, btf.height, rows):
        yield y0, min(btf.height, y0 + rows)


def _read_items(btf, y0, y1, keep_float32=False):
    """Texels of rows y0:y1 as float64 (T, n_views, n_lights, C).

    ``keep_float32``: float32 rows stay float32 (exact; half the bytes a worker process is sent,
    converted to float64 there)."""
    d = btf.rows(y0, y1)                              # (nV, nL, rows, W, C)
    nv, nl, r, w, c = d.shape
    dt = np.float32 if keep_float32 and d.dtype == np.float32 else np.float64
    return np.ascontiguousarray(np.moveaxis(d.reshape(nv, nl, r * w, c), 2, 0), dtype=dt)


def _sub_blocks(n, per_item_bytes, block_bytes):
    step = max(1, int(block_bytes // max(1, per_item_bytes)))
    for s in range(0, n, step):
        yield s, min(n, s + step)


def _lm_item_bytes(M, k, nc):
    # F (Q rows) + the (k, 3, M) gradient temporary + lobe arrays + data/model/residual
    return 8 * M * ((1 + 5 * k) + 3 * k + 6 * k + 4 * nc)


# ---------------------------------------------------------------------------
# LAF
# ---------------------------------------------------------------------------

def _laf_geometry(btf):
    """``P (M, 3) = v ∘ l`` and ``R (M,)`` over measured pairs ``m = v * n_lights + l``."""
    V = btf.views.vectors
    L = btf.lights.vectors
    P = (V[:, None, :] * L[None, :, :]).reshape(-1, 3)
    R = np.tile(_cos_factor(L, btf.cosine_included), len(V))
    return P, R


def _laf_candidates(shapes=LAF_SHAPES):
    return [(np.array(s), n) for s in shapes for n in N_GRID]


def _laf_params(method, params, extra=()):
    allowed = ("lobes", "iterations", "quant", "block_bytes", "workers") + tuple(extra)
    _check_params(method, params, allowed)
    k = _int_param("lobes", params.get("lobes", 2), 1, 4)
    it = _int_param("iterations", params.get("iterations", 60), 1, 10000)
    qmode = _check_quant(params.get("quant", "f32"))
    bb = _int_param("block_bytes", params.get("block_bytes", DEFAULT_BLOCK_BYTES), 1 << 20, 16 << 30)
    return k, it, qmode, bb


def _workers_param(params):
    """``workers``: worker processes for the per-texel fits (0 = every core; see ``parallel.n_workers``)."""
    return _int_param("workers", params.get("workers", 0), 0, 256)


# the LAF fitter: "vp" = variable projection with equal geometry merged (``lm.fit_lobes_vp``, issue 24),
# "lm" = the joint Levenberg–Marquardt over albedos and shapes (``lm.fit_lobes``, the fit before it; kept
# callable for benchmarks/bench_fits.py and the comparison tests)
LAF_FITTER = "vp"


def _u8_table(btf):
    """``float32 (256,)``: the linear value of every stored 8-bit value of a BTF stored as uint8
    (so a worker can be sent the 8-bit rows, a quarter of the bytes), or None for any other source.

    Taken from ``btf.to_linear`` itself on all 256 values (repeated to a block's size, so the same
    conversion path is taken) and checked against it on a real row, so the values the fit sees do
    not depend on which way they were sent."""
    from ..data.btf import BTF
    if not isinstance(btf, BTF) or btf.data.dtype != np.uint8 or btf.height < 1:
        return None
    probe = np.tile(np.arange(256, dtype=np.uint8), 64).reshape(-1, 1, 1)
    lut = np.asarray(btf.to_linear(probe), dtype=np.float32).reshape(64, 256)[0]
    row = np.ascontiguousarray(btf.data[:, :, :1])
    if not np.array_equal(lut[row], np.asarray(btf.rows(0, 1), dtype=np.float32)):
        return None
    return lut


def _read_items_u8(btf, y0, y1):
    """Texels of rows y0:y1 as stored, uint8 ``(T, n_views, n_lights, C)`` (see :func:`_u8_table`)."""
    d = np.asarray(btf.data[:, :, y0:y1])
    nv, nl, r, w, c = d.shape
    return np.ascontiguousarray(np.moveaxis(d.reshape(nv, nl, r * w, c), 2, 0))


def _laf_block(Y, P, R, k, cands, iterations, fitter=None, lut=None):
    """One row block of :func:`fit_laf_streamed` (module level: runs in worker processes).

    ``lut``: ``Y`` holds stored 8-bit values, their linear values are ``lut[Y]``."""
    if lut is not None:
        Y = lut[Y]
    if (fitter or LAF_FITTER) == "lm":
        return lm.fit_lobes(np.asarray(Y, dtype=np.float64), P, R, k, cands, norm="max", iterations=iterations)
    # float32 rows go as they are: the VP fit converts them one batch at a time
    return lm.fit_lobes_vp(Y, P, R, k, cands, norm="max", iterations=iterations)


def fit_laf_streamed(btf, lobes=2, iterations=60, block_bytes=DEFAULT_BLOCK_BYTES, progress=None,
                     workers=0, fitter=None):
    """Fit LAF lobes to a whole BTF in texel blocks, memory bounded.

    The BTF (memmapped or not) is read one block of texel rows at a time
    (``block_bytes`` of float64 data); each block is one problem set
    (``lm.fit_lobes_vp``, which batches it to cache size; ``fitter="lm"`` or
    ``LAF_FITTER`` selects the joint LM of ``lm.fit_lobes``). Blocks go to
    ``workers`` processes (0 = every core, see ``parallel.n_workers``); the
    result does not depend on the number of workers. This is also the
    benchmark hook of ``benchmarks/``.

    Parameters
    ----------
    btf : BTF
    lobes, iterations : int
    block_bytes : int, working-memory budget per block (bytes)
    progress : optional callable(done_texels, total_texels)
    workers : int, worker processes (0 = automatic, 1 = this process only)

    Returns
    -------
    params : dict of float64 arrays ``rho_d (T, C)``, ``rho_s (T, k, C)``,
        ``C (T, k, 3)``, ``log_n (T, k)`` (T = H·W, flat texel order)
    results : list of per-block LM result dicts (see ``lm.fit_lobes``)
    """
    P, R = _laf_geometry(btf)
    M, nc, k = len(P), btf.n_channels, lobes
    T = btf.n_texels
    out = {"rho_d": np.zeros((T, nc)), "rho_s": np.zeros((T, k, nc)),
           "C": np.zeros((T, k, 3)), "log_n": np.zeros((T, k))}
    fitter = fitter or LAF_FITTER      # resolved here: worker processes do not see a changed global
    cands = _laf_candidates(LAF_SHAPES if fitter == "lm" else LAF_SHAPES_VP)
    blocks = list(_row_blocks(btf, M * nc * 8 * 2, block_bytes))
    # automatic: a small fit is done before worker processes would have started
    nw = 1 if not workers and T * M < PARALLEL_MIN_MEASUREMENTS else parallel.n_workers(workers, len(blocks))
    # an 8-bit BTF goes to the workers as stored: sending a block's float32 rows cost the parent
    # ~0.07 s of system time per 256-texel row (20 MB through the pipe), a quarter of that as uint8
    lut = _u8_table(btf) if nw > 1 else None
    if lut is not None:
        tasks = ((_read_items_u8(btf, y0, y1).reshape(-1, M, nc), P, R, k, cands, iterations, fitter, lut)
                 for y0, y1 in blocks)
    else:
        tasks = ((_read_items(btf, y0, y1, keep_float32=True).reshape(-1, M, nc), P, R, k, cands, iterations,
                  fitter) for y0, y1 in blocks)
    results = []
    from ..tasks import progress as _progress
    bar = _progress.pass_progress(len(blocks)) if progress is None else None   # the worker job's line
    if bar:
        bar.advance(0)
    for (y0, y1), res in zip(blocks, parallel.ordered_map(_laf_block, tasks, nw)):
        sl = slice(y0 * btf.width, y1 * btf.width)
        out["rho_d"][sl] = res["rho_d"]
        out["rho_s"][sl] = res["rho_s"]
        out["C"][sl] = res["C"]
        out["log_n"][sl] = res["eta"]
        results.append(res)
        if progress is not None:
            progress(y1 * btf.width, T)
        if bar:
            bar.advance()
    return out, results


def _fit_maps(results, shape, n_meas):
    """Per-item convergence maps (not stored in the container): status, iterations, fit RMSE."""
    st = np.concatenate([r["status"] for r in results]).astype(np.int8)
    it = np.concatenate([r["iterations"] for r in results]).astype(np.int32)
    rm = np.sqrt(2 * np.concatenate([r["cost"] for r in results]) / max(1, n_meas)).astype(np.float32)
    return {"status": st.reshape(shape), "iterations": it.reshape(shape), "rmse": rm.reshape(shape),
            "status_names": dict(lm.STATUS)}


def _lobe_eval(comp, v, l, t, C, log_n, rho_s, rho_d, chunk_bytes=64 << 20):
    """LAF model values (N, T, nc) at directions v, l (N, 3) for texels t."""
    N = len(v)
    k = C.shape[1]
    nc = rho_d.shape[1]
    P = v * l
    R = _cos_factor(l, comp.cosine_included)
    R = np.where((v[:, 2] < 0) | (l[:, 2] < 0), 0.0, R)
    out = np.empty((N, len(t), nc), dtype=np.float32)
    step = max(1, int(chunk_bytes // max(1, 8 * N * (2 * k + nc))))
    for s in range(0, len(t), step):
        tt = t[s:s + step]
        sv = lm.lobe_values(P, C[tt], log_n[tt])                   # (b, k, N)
        f = np.swapaxes(sv, 1, 2) @ rho_s[tt] + rho_d[tt][:, None, :]   # (b, N, nc)
        out[:, s:s + step] = np.swapaxes(f * R[None, :, None], 0, 1)
    return out


@register_method("laf")
class LafortuneCompressed(Compressed):
    """Per-texel Lafortune lobes (eq. 3).

    Arrays: ``rho_d (T, C)``, ``rho_s (T, k, C)``, ``C (T, k, 3)`` (canonical:
    ``max(|Cx|, |Cy|, |Cz|) = 1``, so ``ρ_s`` is the lobe's peak albedo),
    ``log_n (T, k)``. ``info_['fit']`` reports the LM convergence.
    """

    @classmethod
    def encode(cls, btf, **params):
        k, it, qmode, bb = _laf_params("laf", params)
        out, results = fit_laf_streamed(btf, k, it, bb, workers=_workers_param(params))
        comp = cls(btf.views, btf.lights, btf.width, btf.height, btf.channels, btf.cosine_included,
                   params={"lobes": k, "iterations": it, "quant": qmode})
        comp.info_["fit"] = lm.summarize(results, btf.n_views * btf.n_lights * btf.n_channels)
        comp.fit_maps = _fit_maps(results, (btf.height, btf.width), btf.n_views * btf.n_lights * btf.n_channels)
        comp.info_["model"] = "R(l)·(rho_d + Σ rho_s,j (vᵀ diag(C_j) l)⁺^n_j), R = cos θ_l if cosine_included"
        _store(comp, out, qmode)
        return comp

    def lobe_params(self):
        """Dequantized ``(rho_d, rho_s, C, log_n)`` float64 arrays."""
        return (_array(self, "rho_d"), _array(self, "rho_s"), _array(self, "C"), _array(self, "log_n"))

    def decode(self, view_dirs, light_dirs, texels=None):
        v, l = _dirs(view_dirs, light_dirs)
        rd, rs, C, ln = self.lobe_params()
        return _lobe_eval(self, v, l, _texel_index(self, texels), C, ln, rs, rd)

    def decode_measured(self, iv, il, texels=None):
        iv = np.asarray(iv, dtype=np.int64).ravel()
        il = np.asarray(il, dtype=np.int64).ravel()
        return self.decode(self.views.vectors[iv], self.lights.vectors[il], texels)


# ---------------------------------------------------------------------------
# SLAF
# ---------------------------------------------------------------------------

def _slaf_scale(Y, fhat, nv, nl):
    """Closed-form ``T(v) = Σ_{l,c} y f̂ / Σ f̂²`` (B, nV), clamped ≥ 0; 1 where f̂ ≡ 0."""
    B, M, nc = Y.shape
    y = Y.reshape(B, nv, nl * nc)
    f = fhat.reshape(B, nv, nl * nc)
    num = np.einsum("bvm,bvm->bv", y, f)
    den = np.einsum("bvm,bvm->bv", f, f)
    ok = den > 1e-300 * max(1.0, float(np.max(den, initial=0.0)))
    return np.where(ok, np.maximum(num / np.where(ok, den, 1.0), 0.0), 1.0)


def _slaf_block(Yb, P, R, k, cands, it, rounds, nv, nl, fitter=None):
    """SLAF fit of one row block (module level: runs in worker processes) -> (LM result, T (B, nV))."""
    fit = lm.fit_lobes if (fitter or LAF_FITTER) == "lm" else lm.fit_lobes_vp
    res = fit(Yb, P, R, k, cands, norm="max", iterations=it)
    Tv = np.ones((len(Yb), nv))
    iters = res["iterations"].copy()
    prev = res["cost"]
    for _ in range(rounds):
        par = (res["rho_d"], res["rho_s"], res["C"], res["eta"])
        fhat = lm.model(P, R, *par)
        Tn = _slaf_scale(Yb, fhat, nv, nl)
        mean = Tn.mean(axis=1)
        good = mean > 1e-300
        Tn = np.where(good[:, None], Tn / np.where(good, mean, 1.0)[:, None], 1.0)
        m = np.where(good, mean, 1.0)
        Tv = Tn
        Rb = R[None, :] * np.repeat(Tv, nl, axis=1)
        init = (par[0] * m[:, None], par[1] * m[:, None, None], par[2], par[3])
        res = fit(Yb, P, Rb, k, cands, norm="max", iterations=it, init=init)
        iters += res["iterations"]
        # the alternation has settled once a round changes no cost noticeably
        if np.all(np.abs(prev - res["cost"]) <= 1e-7 * np.maximum(prev, 1e-300)):
            break
        prev = res["cost"]
    res["iterations"] = iters
    return res, Tv


@register_method("slaf")
class ScaledLafortuneCompressed(LafortuneCompressed):
    """LAF lobes times a per-texel, per-view scale ``T_x(v)`` (eq. 4).

    Arrays: those of ``laf`` plus ``T (T, n_views)``, normalized to mean 1
    over the views of each texel (the scale of the product lives in ρ).

    Fit: alternating. Lobes by LM with the current T folded into the row
    scale, then T in closed form per (texel, view), ``rounds`` times.
    """

    @classmethod
    def encode(cls, btf, **params):
        k, it, qmode, bb = _laf_params("slaf", params, extra=("rounds",))
        rounds = _int_param("rounds", params.get("rounds", 4), 1, 100)
        P, R = _laf_geometry(btf)
        M, nc, nv, nl = len(P), btf.n_channels, btf.n_views, btf.n_lights
        T = btf.n_texels
        out = {"rho_d": np.zeros((T, nc)), "rho_s": np.zeros((T, k, nc)),
               "C": np.zeros((T, k, 3)), "log_n": np.zeros((T, k)), "T": np.ones((T, nv))}
        fitter = LAF_FITTER
        cands = _laf_candidates(LAF_SHAPES if fitter == "lm" else LAF_SHAPES_VP)
        results = []
        blocks = list(_row_blocks(btf, M * nc * 8 * 2, bb))
        workers = _workers_param(params)
        nw = 1 if not workers and T * M < PARALLEL_MIN_MEASUREMENTS else parallel.n_workers(workers, len(blocks))
        tasks = ((_read_items(btf, y0, y1).reshape(-1, M, nc), P, R, k, cands, it, rounds, nv, nl, fitter)
                 for y0, y1 in blocks)
        from ..tasks import progress as _progress
        bar = _progress.pass_progress(len(blocks))
        if bar:
            bar.advance(0)
        for (y0, y1), (res, Tv) in zip(blocks, parallel.ordered_map(_slaf_block, tasks, nw)):
            sl = slice(y0 * btf.width, y1 * btf.width)
            out["rho_d"][sl] = res["rho_d"]
            out["rho_s"][sl] = res["rho_s"]
            out["C"][sl] = res["C"]
            out["log_n"][sl] = res["eta"]
            out["T"][sl] = Tv
            results.append(res)
            if bar:
                bar.advance()
        comp = cls(btf.views, btf.lights, btf.width, btf.height, btf.channels, btf.cosine_included,
                   params={"lobes": k, "iterations": it, "rounds": rounds, "quant": qmode})
        comp.info_["fit"] = lm.summarize(results, M * nc)
        comp.fit_maps = _fit_maps(results, (btf.height, btf.width), M * nc)
        comp.info_["model"] = "T_x(v)·R(l)·(rho_d + Σ rho_s,j (vᵀ diag(C_j) l)⁺^n_j)"
        _store(comp, out, qmode)
        return comp

    def decode(self, view_dirs, light_dirs, texels=None):
        v, l = _dirs(view_dirs, light_dirs)
        t = _texel_index(self, texels)
        rd, rs, C, ln = self.lobe_params()
        f = _lobe_eval(self, v, l, t, C, ln, rs, rd)
        iv, wv = self.views.interp_weights(v)
        Tt = _array(self, "T")[t].T                                     # (nV, T)
        scale = sum(wv[:, a, None] * Tt[iv[:, a]] for a in range(3))   # (N, T)
        return (f * scale[:, :, None]).astype(np.float32)

    def decode_measured(self, iv, il, texels=None):
        iv = np.asarray(iv, dtype=np.int64).ravel()
        il = np.asarray(il, dtype=np.int64).ravel()
        t = _texel_index(self, texels)
        v, l = self.views.vectors[iv], self.lights.vectors[il]
        rd, rs, C, ln = self.lobe_params()
        f = _lobe_eval(self, v, l, t, C, ln, rs, rd)
        Tt = _array(self, "T")[t]
        return (f * Tt[:, iv].T[:, :, None]).astype(np.float32)


# ---------------------------------------------------------------------------
# reflectance fields: shared view interpolation
# ---------------------------------------------------------------------------

class _PerView(Compressed):
    """A model per measured view, interpolated over the 3 nearest views (eq. 5)."""

    def _eval_view(self, u, l, t, extra):
        """Values (n, T, C) of the model of measured view ``u`` at lights ``l (n, 3)``.

        ``extra`` holds per-query arrays (n, ...) a subclass asked for.
        """
        raise TypeError(f"{type(self).__name__} must implement _eval_view")

    def _eval_views(self, iv, l, t, *extra, chunk_bytes=64 << 20):
        """Values (N, T, C) of the per-view models of views ``iv (N,)`` at lights ``l (N, 3)``.

        Queries are grouped by view (at most n_views groups), and each group is
        evaluated in chunks whose (n, T, …) temporaries stay within ``chunk_bytes``.
        """
        out = np.empty((len(iv), len(t), self.n_channels))
        step = max(1, int(chunk_bytes // max(1, 8 * len(t) * self._per_query_floats())))
        order = np.argsort(iv, kind="stable")
        bounds = np.flatnonzero(np.diff(iv[order])) + 1
        for grp in np.split(order, bounds):
            if len(grp) == 0:
                continue
            u = int(iv[grp[0]])
            for s in range(0, len(grp), step):
                g = grp[s:s + step]
                out[g] = self._eval_view(u, l[g], t, tuple(x[g] for x in extra))
        return out

    def _per_query_floats(self):
        return 16 * self.n_channels

    def decode(self, view_dirs, light_dirs, texels=None):
        v, l = _dirs(view_dirs, light_dirs)
        t = _texel_index(self, texels)
        idx, w = self.views.interp_weights(v)
        out = np.zeros((len(v), len(t), self.n_channels), dtype=np.float64)
        for a in range(3):
            nz = np.nonzero(w[:, a] > 0)[0]
            if len(nz):
                out[nz] += w[nz, a, None, None] * self._eval_views(idx[nz, a], l[nz], t)
        out[(v[:, 2] < 0) | (l[:, 2] < 0)] = 0.0
        return out.astype(np.float32)

    def decode_measured(self, iv, il, texels=None):
        iv = np.asarray(iv, dtype=np.int64).ravel()
        il = np.asarray(il, dtype=np.int64).ravel()
        return self._eval_views(iv, self.lights.vectors[il], _texel_index(self, texels)).astype(np.float32)


def _ptm_basis(l):
    """Biquadratic PTM basis (N, 6) in (l_u, l_v) = (l_x, l_y)."""
    u, v = l[:, 0], l[:, 1]
    return np.stack([u * u, v * v, u * v, u, v, np.ones_like(u)], axis=1)


@register_method("rf-ptm")
class ReflectanceFieldPTM(_PerView):
    """Per-view biquadratic PTM reflectance fields (eq. 5, Malzbender's PTM).

    Arrays: ``coef (n_views, T, 6, C)`` for the basis
    ``(l_u², l_v², l_u l_v, l_u, l_v, 1)``. Fitted by one linear least squares
    per texel, view and channel (the same pseudo-inverse for all of them:
    every view has the same lights).
    """

    @classmethod
    def encode(cls, btf, **params):
        _check_params("rf-ptm", params, ("quant", "block_bytes"))
        qmode = _check_quant(params.get("quant", "f32"))
        bb = _int_param("block_bytes", params.get("block_bytes", DEFAULT_BLOCK_BYTES), 1 << 20, 16 << 30)
        A = _ptm_basis(btf.lights.vectors)                             # (nL, 6)
        pinv = np.linalg.pinv(A, rcond=1e-10)                          # (6, nL)
        nv, nc, T = btf.n_views, btf.n_channels, btf.n_texels
        coef = np.zeros((nv, T, 6, nc))
        for y0, y1 in _row_blocks(btf, nv * btf.n_lights * nc * 8 * 2, bb):
            Y = _read_items(btf, y0, y1)                               # (b, nV, nL, C)
            t0 = y0 * btf.width
            coef[:, t0:t0 + len(Y)] = np.einsum("ql,bvlc->vbqc", pinv, Y)
        comp = cls(btf.views, btf.lights, btf.width, btf.height, btf.channels, btf.cosine_included,
                   params={"quant": qmode})
        comp.info_["model"] = "Σ_v w_v · PTM_x,v(l_u, l_v), biquadratic per channel"
        _store(comp, {"coef": coef}, qmode)
        return comp

    def _eval_view(self, u, l, t, extra):
        c = _array(self, "coef")[u][t]                                 # (T, 6, C)
        return np.maximum(np.einsum("nq,tqc->ntc", _ptm_basis(l), c), 0.0)


def _rf_candidates(views):
    """Start lobes for fixed-view lobes ``(a · l)⁺^n`` (2-norm canonical), per item.

    ``views (B, 3)``: the view of each item. Shapes: the mirror direction of
    the view, the view itself (retro-reflection) and the normal, each with
    every exponent of ``N_GRID``. Returns ``(C (B, K, 3), n (K,))``.
    """
    V = np.asarray(views, dtype=np.float64)
    mirror = np.stack([-V[:, 0], -V[:, 1], V[:, 2]], axis=1)
    normal = np.broadcast_to([0.0, 0.0, 1.0], V.shape)
    shapes = np.stack([mirror, V, normal], axis=1)                     # (B, 3, 3)
    shapes = shapes / np.linalg.norm(shapes, axis=-1, keepdims=True)
    C = np.repeat(shapes, len(N_GRID), axis=1)                          # (B, 3·len(N), 3)
    n = np.tile(np.array(N_GRID), 3)
    return C, n


def _rf_items(btf, y0, y1):
    """Items (view, texel) of rows y0:y1: data (nV·b, nL, C), view index and texel offset of each."""
    Y = _read_items(btf, y0, y1)                                       # (b, nV, nL, C)
    b, nv, nl, nc = Y.shape
    Yi = np.ascontiguousarray(np.swapaxes(Y, 0, 1)).reshape(nv * b, nl, nc)
    iv = np.repeat(np.arange(nv), b)
    it = np.tile(np.arange(b), nv)
    return Yi, iv, it


def _rf_lum_fits(btf, k, it, bb, diffuse, store):
    """Luminance lobe fits of every (texel, view) item; ``store(iv, texel, Yb, res)`` per sub-block."""
    nl, nc = btf.n_lights, btf.n_channels
    L = btf.lights.vectors
    R = _cos_factor(L, btf.cosine_included)
    luma = _luma(nc)
    V = btf.views.vectors
    results = []
    maps = {"status": np.zeros((btf.n_views, btf.n_texels), np.int8),
            "iterations": np.zeros((btf.n_views, btf.n_texels), np.int32),
            "rmse": np.zeros((btf.n_views, btf.n_texels), np.float32)}
    per_item = _lm_item_bytes(nl, k, 1) + 8 * nl * (3 * len(N_GRID)) * 2
    for y0, y1 in _row_blocks(btf, btf.n_views * nl * nc * 8 * 3, bb):
        Yi, iv, tt = _rf_items(btf, y0, y1)
        t0 = y0 * btf.width
        for s, e in _sub_blocks(len(Yi), per_item, bb):
            Yb = Yi[s:e]
            res = lm.fit_lobes((Yb @ luma)[:, :, None], L, R, k, _rf_candidates(V[iv[s:e]]),
                               norm="2", diffuse=diffuse, iterations=it)
            results.append(res)
            store(iv[s:e], t0 + tt[s:e], Yb, res)
            maps["status"][iv[s:e], t0 + tt[s:e]] = res["status"]
            maps["iterations"][iv[s:e], t0 + tt[s:e]] = res["iterations"]
            maps["rmse"][iv[s:e], t0 + tt[s:e]] = np.sqrt(2 * res["cost"] / nl)
    shape = (btf.n_views, btf.height, btf.width)
    maps = {k: a.reshape(shape) for k, a in maps.items()}
    maps["status_names"] = dict(lm.STATUS)
    return results, maps


def _nnls2(G, b):
    """Exact non-negative least squares for 2 unknowns, batched.

    G (B, 2, 2) Gram, b (B, 2, C) right-hand sides -> x (B, 2, C) ≥ 0.
    """
    B, _, C = b.shape
    reg = (1e-12 * np.trace(G, axis1=1, axis2=2) + 1e-300)[:, None, None] * np.eye(2)
    x = np.linalg.solve(G + reg, b)
    g00 = np.maximum(G[:, 0, 0], 1e-300)[:, None]
    g11 = np.maximum(G[:, 1, 1], 1e-300)[:, None]
    x0 = np.maximum(b[:, 0] / g00, 0.0)                            # only the first unknown
    x1 = np.maximum(b[:, 1] / g11, 0.0)                            # only the second
    feas = np.all(x >= 0, axis=1)                                  # (B, C)

    def q(x_):  # objective up to a constant: xᵀGx - 2 bᵀx
        return np.einsum("bic,bij,bjc->bc", x_, G, x_) - 2 * np.einsum("bic,bic->bc", x_, b)
    c0 = np.stack([x0, np.zeros_like(x0)], axis=1)
    c1 = np.stack([np.zeros_like(x1), x1], axis=1)
    use0 = q(c0) <= q(c1)
    alt = np.where(use0[:, None, :], c0, c1)
    return np.where(feas[:, None, :], x, alt)


@register_method("rf-laf")
class ReflectanceFieldLafortune(_PerView):
    """Per-view Lafortune reflectance fields (eq. 6).

    Per texel and measured view ``v``::

        RF(l) = R(l) (ρ_d + ρ_s Σ_j w_j (a_j · l)⁺^n_j)

    with luminance lobes (``|a_j| = 1``, ``Σ_j w_j = 1``) fitted by the LM
    on the luminance, then the RGB albedos ``ρ_d, ρ_s ≥ 0`` by exact
    non-negative least squares given the lobe sum.

    Arrays: ``rho_d, rho_s (n_views, T, C)``, ``a (n_views, T, k, 3)``,
    ``log_n, w (n_views, T, k)``.
    """

    @classmethod
    def encode(cls, btf, **params):
        k, it, qmode, bb = _laf_params("rf-laf", params)
        nv, nl, nc, T = btf.n_views, btf.n_lights, btf.n_channels, btf.n_texels
        L = btf.lights.vectors
        R = _cos_factor(L, btf.cosine_included)
        out = {"rho_d": np.zeros((nv, T, nc)), "rho_s": np.zeros((nv, T, nc)),
               "a": np.zeros((nv, T, k, 3)), "log_n": np.zeros((nv, T, k)), "w": np.zeros((nv, T, k))}

        def store(iv, tx, Yb, res):
            ws = res["rho_s"][:, :, 0]                                 # (b, k)
            tot = ws.sum(axis=1, keepdims=True)
            w = np.where(tot > 0, ws / np.where(tot > 0, tot, 1.0), 1.0 / k)
            S = np.einsum("bk,bkm->bm", w, lm.lobe_values(L, res["C"], res["eta"]))
            F = np.stack([np.broadcast_to(R, S.shape), R * S], axis=1)   # (b, 2, nL)
            x = _nnls2(F @ np.swapaxes(F, 1, 2), F @ Yb)
            out["rho_d"][iv, tx] = x[:, 0]
            out["rho_s"][iv, tx] = x[:, 1]
            out["a"][iv, tx] = res["C"]
            out["log_n"][iv, tx] = res["eta"]
            out["w"][iv, tx] = w

        results, maps = _rf_lum_fits(btf, k, it, bb, True, store)
        comp = cls(btf.views, btf.lights, btf.width, btf.height, btf.channels, btf.cosine_included,
                   params={"lobes": k, "iterations": it, "quant": qmode})
        comp.info_["fit"] = lm.summarize(results, nl)
        comp.fit_maps = maps
        comp.info_["model"] = "Σ_v w_v R(l)(rho_d + rho_s Σ_j w_j (a_j·l)⁺^n_j), luminance lobes"
        _store(comp, out, qmode)
        return comp

    def _eval_view(self, u, l, t, extra):
        rd, rs = _array(self, "rho_d")[u][t], _array(self, "rho_s")[u][t]          # (T, C)
        a, ln, w = _array(self, "a")[u][t], _array(self, "log_n")[u][t], _array(self, "w")[u][t]
        R = _cos_factor(l, self.cosine_included)
        sv = lm.lobe_values(l, a, ln)                                  # (T, k, n)
        S = np.einsum("tk,tkn->nt", w, sv)
        return R[:, None, None] * (rd[None] + rs[None] * S[:, :, None])

    def _per_query_floats(self):
        return 4 * int(self.params.get("lobes", 1)) + 4 * self.n_channels


def _luma(nc):
    return LUMA.copy() if nc == 3 else np.full(nc, 1.0 / nc)


# ---------------------------------------------------------------------------
# RFP
# ---------------------------------------------------------------------------

@register_method("rfp")
class ReflectanceFieldPolynomial(_PerView):
    """Reflectance-field polynomials (eq. 7, Filip–Haindl).

    Per texel and measured view, a one-lobe luminance Lafortune fit with RGB
    albedos (as ``rf-laf`` with one lobe) gives the polynomial argument::

        z_c(l) = R(l) (ρ_d,c + ρ_s,c (a · l)⁺^n)

    normalized by its largest value over the texels at that (view, light,
    channel); then::

        value ≈ Σ_{l' ∈ N(l)} w_l' Σ_{i=0}^{degree} A[v, l', c, i] (z_c(l) / zmax[v, l', c])^i

    Eq. 7's argument is ``ρ_s s`` alone; here it includes the diffuse term
    (``ρ_d = 0`` gives eq. 7). Without it, a texel whose lobe is clamped at a
    light has argument 0 and receives the shared constant term, i.e. the
    average of all such texels: a black texel would not decode black.

    The coefficients ``A`` are a least-squares fit over all texels of each
    measured (view, light, channel) (normal equations accumulated in texel
    blocks, solved by an eigenvalue pseudo-inverse, so constant or black
    texels cannot make it singular). The normalized argument is clipped to
    [0, 1] at unmeasured lights, where the polynomial is not fitted.

    Arrays: ``a (n_views, T, 3)``, ``log_n (n_views, T)``,
    ``rho_d, rho_s (n_views, T, C)``, ``poly (n_views, n_lights, C, degree+1)``,
    ``zmax (n_views, n_lights, C)``.
    """

    @classmethod
    def encode(cls, btf, **params):
        _check_params("rfp", params, ("degree", "iterations", "quant", "block_bytes"))
        deg = _int_param("degree", params.get("degree", 3), 0, 8)
        it = _int_param("iterations", params.get("iterations", 60), 1, 10000)
        qmode = _check_quant(params.get("quant", "f32"))
        bb = _int_param("block_bytes", params.get("block_bytes", DEFAULT_BLOCK_BYTES), 1 << 20, 16 << 30)
        nv, nl, nc, T = btf.n_views, btf.n_lights, btf.n_channels, btf.n_texels
        L = btf.lights.vectors
        R = _cos_factor(L, btf.cosine_included)
        a = np.zeros((nv, T, 3))
        ln = np.zeros((nv, T))
        rd = np.zeros((nv, T, nc))
        rs = np.zeros((nv, T, nc))

        def store(iv, tx, Yb, res):
            S = lm.lobe_values(L, res["C"], res["eta"])[:, 0]                 # (b, nL)
            F = np.stack([np.broadcast_to(R, S.shape), R * S], axis=1)
            x = _nnls2(F @ np.swapaxes(F, 1, 2), F @ Yb)
            rd[iv, tx] = x[:, 0]
            rs[iv, tx] = x[:, 1]
            a[iv, tx] = res["C"][:, 0]
            ln[iv, tx] = res["eta"][:, 0]

        # pass 1: the per-texel, per-view lobes
        results, maps = _rf_lum_fits(btf, 1, it, bb, True, store)
        blocks = list(_row_blocks(btf, nv * nl * nc * 8 * 2, bb))
        # float32 storage: the polynomial is fitted to the arguments the decoder will see
        a, ln, rd, rs = (np.clip(x, -F32_SAFE, F32_SAFE).astype(np.float32).astype(np.float64)
                         for x in (a, ln, rd, rs))
        # pass 2 (no data read): the argument scale per (view, light, channel)
        zmax = np.zeros((nv, nl, nc))
        for iv in range(nv):
            for s, e in _sub_blocks(T, 8 * nl * (nc + 2), bb):
                z = _rfp_z(L, R, a[iv, s:e], ln[iv, s:e], rd[iv, s:e], rs[iv, s:e])   # (b, nL, C)
                zmax[iv] = np.maximum(zmax[iv], z.max(axis=0))
        # a (view, light) where every argument is 0 (or negligible against the whole
        # BTF) gets the BTF's largest scale: t = z / zmax stays finite and ≈ 0 there
        top = float(zmax.max()) if zmax.size else 0.0
        top = top if top > 0 else 1.0
        zmax = np.where(zmax > 1e-12 * top, zmax, top).astype(np.float32).astype(np.float64)
        # pass 3: normal equations of the polynomial per (view, light, channel)
        K = deg + 1
        G = np.zeros((nv, nl, nc, K, K))
        by = np.zeros((nv, nl, nc, K))
        for y0, y1 in blocks:
            Y = _read_items(btf, y0, y1)
            t0 = y0 * btf.width
            for iv in range(nv):
                for s, e in _sub_blocks(len(Y), 8 * nl * nc * K * 2, bb):
                    sl = slice(t0 + s, t0 + e)
                    tz = _rfp_z(L, R, a[iv, sl], ln[iv, sl], rd[iv, sl], rs[iv, sl]) / zmax[iv]
                    V = tz[..., None] ** np.arange(K)                                  # (b, nL, C, K)
                    G[iv] += np.einsum("blci,blcj->lcij", V, V)
                    by[iv] += np.einsum("blci,blc->lci", V, Y[s:e, iv])
        poly = _psd_solve(G, by)
        comp = cls(btf.views, btf.lights, btf.width, btf.height, btf.channels, btf.cosine_included,
                   params={"degree": deg, "iterations": it, "quant": qmode})
        comp.info_["fit"] = lm.summarize(results, nl)
        comp.fit_maps = maps
        comp.info_["model"] = ("Σ_v w_v Σ_l' w_l' Σ_i A[v,l',c,i] (R(l)(rho_d,c + rho_s,c (a·l)⁺^n) "
                               "/ zmax[v,l',c])^i")
        _store(comp, {"a": a, "log_n": ln, "rho_d": rd, "rho_s": rs, "poly": poly, "zmax": zmax}, qmode)
        return comp

    def _eval_views(self, iv, l, t, il=None, wl=None):
        if il is None:
            il, wl = self.lights.interp_weights(l)
        return super()._eval_views(iv, l, t, il, wl)

    def _eval_view(self, u, l, t, extra):
        il, wl = extra
        a, ln = _array(self, "a")[u][t], _array(self, "log_n")[u][t]
        rd, rs = _array(self, "rho_d")[u][t], _array(self, "rho_s")[u][t]
        poly, zmax = _array(self, "poly")[u], _array(self, "zmax")[u]             # (nL, C, K), (nL, C)
        R = _cos_factor(l, self.cosine_included)
        K = poly.shape[-1]
        sv = lm.lobe_values(l, a[:, None, :], ln[:, None])[:, 0]                # (T, n)
        z = R[:, None, None] * (rd[None] + rs[None] * sv.T[:, :, None])         # (n, T, C)
        out = np.zeros(z.shape)
        for b in range(3):
            wb = wl[:, b]
            if not np.any(wb > 0):
                continue
            zm = zmax[il[:, b]][:, None, :]                                      # (n, 1, C)
            tz = np.clip(z / np.where(zm > 0, zm, 1.0), 0.0, 1.0)
            pw = tz[..., None] ** np.arange(K)                                    # (n, T, C, K)
            out += wb[:, None, None] * np.einsum("ntci,nci->ntc", pw, poly[il[:, b]])
        return np.maximum(out, 0.0)

    def _per_query_floats(self):
        return (3 + int(self.params.get("degree", 3))) * self.n_channels * 2 + 8

    def decode_measured(self, iv, il, texels=None):
        iv = np.asarray(iv, dtype=np.int64).ravel()
        il = np.asarray(il, dtype=np.int64).ravel()
        # at a measured light the interpolation is that light alone
        ilw = np.zeros((len(il), 3), dtype=np.int64)
        ilw[:, 0] = il
        w = np.zeros((len(il), 3))
        w[:, 0] = 1.0
        return self._eval_views(iv, self.lights.vectors[il], _texel_index(self, texels), ilw, w).astype(np.float32)


def _rfp_z(L, R, a, ln, rd, rs):
    """Polynomial argument ``R(l)(ρ_d,c + ρ_s,c s(l))`` (b, nL, C) for lobes ``a (b, 3)``, ``ln (b,)``."""
    s = lm.lobe_values(L, a[:, None, :], ln[:, None])[:, 0]                    # (b, nL)
    return R[None, :, None] * (rd[:, None, :] + s[:, :, None] * rs[:, None, :])


def _psd_solve(G, b, rcond=1e-12):
    """Minimum-norm solutions of batched PSD normal equations ``G x = b`` (eigenvalue pseudo-inverse)."""
    K = G.shape[-1]
    # equilibrate: the powers of z have very different sizes
    d = np.sqrt(np.maximum(np.diagonal(G, axis1=-2, axis2=-1), 0.0))
    d = np.where(d > 0, d, 1.0)
    Gs = G / (d[..., :, None] * d[..., None, :])
    bs = b / d
    w, U = np.linalg.eigh(Gs.reshape(-1, K, K))
    cut = rcond * np.max(np.abs(w), axis=1, keepdims=True)
    inv = np.where(w > np.maximum(cut, 1e-300), 1.0 / np.where(w > 0, w, 1.0), 0.0)
    x = np.einsum("bij,bj,bkj,bk->bi", U, inv, U, bs.reshape(-1, K))
    return x.reshape(b.shape) / d
