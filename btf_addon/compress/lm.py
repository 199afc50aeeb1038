"""Batched Levenberg–Marquardt for sums of Lafortune lobes (seed §3.1, eq. 1–3).

One fit problem per *item* (a texel for LAF/SLAF, a texel × view for the
reflectance fields); all items of a batch are solved at once with arrays of
shape ``(B, ...)``, a damping factor per item and a batched solve over
the stack of normal equations (Cholesky). There is no Python loop over items.

Speed (why the loop looks the way it does): the iteration is bound by memory
traffic, not arithmetic. Batches are cache-sized (``BATCH_MEASUREMENTS``),
the Jacobian basis is written in place into one buffer, the data are kept
channel-major ``(b, nc, M)`` and compacted only when items finish, and the
lobe values of an accepted trial step are reused as the next iteration's
(one lobe evaluation per iteration). Together 4× faster than fresh arrays
per step on a 64² × 81 × 81 BTF; texel blocks can further run in worker
processes (``btf_addon.tasks.parallel``, used by ``laf``).

The model of one item, for measurements ``m`` and channels ``c``::

    f[m, c] = R[m] * (rho_d[c] + sum_j rho_s[j, c] * s_j[m])
    s_j[m]  = max(P[m] . C_j, 0) ** n_j

``P (M, 3)`` is the geometry: ``v ∘ l`` (component-wise product) for the
full Lafortune lobe ``vᵀ diag(C) l``; just ``l`` for a lobe at a fixed view
(reflectance fields, eq. 6). ``R`` is a row scale: ``cos θ_l`` when the data
include the cosine, times ``T_x(v)`` for SLAF.

Parameterization (why each choice):

* ``rho_d``, ``rho_s`` enter linearly and are kept ≥ 0 by projection;
  ``rho_s`` (the lobe's peak value) is also bounded by ``RHO_CAP`` times the
  item's largest ``y / R``;
* ``n = exp(eta)`` with ``eta`` clipped to ``[log n_min, log n_max]``: the
  exponent spans decades (1 … 1e5), a log step is scale-free;
* ``C`` is free during a step, then *canonicalized*: ``rho_s (c C)^n =
  (rho_s c^n) C^n`` is an exact symmetry, so after every accepted step ``C``
  is divided by its norm ``c`` and ``rho_s`` multiplied by ``c^n``. The norm
  is chosen so that ``P . C <= 1`` over the whole hemisphere (max-norm for
  ``v ∘ l``, 2-norm for ``l``), hence ``s <= 1`` and no overflow for any
  ``n``; the symmetry leaves a null direction in JᵀJ that the damping and
  the canonicalization absorb;
* clamped lobes (``P . C <= 0``) are 0 with gradient 0; with ``n >= 1`` the
  clamp is C¹ (``n d^(n-1) -> 0``), and ``log d`` is only taken where d > 0.

The loss is 0.5 Σ (f − y)² in data units. For a BTF that includes the cosine
this is the cosine-weighted ABRDF loss: residuals at grazing light count
``cos θ_l`` less, exactly as they do in the measured images.

Start and stop. The start is a greedy multi-start (:func:`initial_lobes`):
lobe shapes from a grid (mirror, off-specular, retro, normal × n = 1 … 1000)
are tried one lobe at a time with the albedos in closed form. Damping
follows Nielsen's rule. An item stops as *converged* when an accepted step
lowers the cost by less than ``ftol`` (relative), when the residual is
orthogonal to every Jacobian column within ``gtol`` (MINPACK's test), or when
the undamped Gauss–Newton step predicts no gain above the rounding level of
the cost; *stalled* when the damping exceeds ``LAM_MAX`` without either; or
out of iterations.
"""
from __future__ import annotations

import numpy as np

LOG_S_MAX = 60.0          # exp cap for lobe values during a trial step (canonical lobes are <= 1)
N_MIN, N_MAX = 1.0, 1e5   # exponent bounds
LAM0, LAM_MAX = 1e-3, 1e12
BATCH_MEASUREMENTS = 1 << 16   # items × measurements per LM batch (cache-sized, see fit_lobes)
RHO_CAP = 1e3             # lobe albedo bound, relative to the item's largest value / R
STATUS = {0: "converged", 1: "stalled", 2: "max_iterations"}


def spd_solve(A, b):
    """Solve ``A x = b`` for a stack of symmetric positive definite ``A (B, P, P)``, ``b (B, P)``.

    Cholesky (LAPACK potrf through numpy) and triangular substitution looped
    over the (≤ 31) unknowns, vectorized over the batch. LAPACK's batched
    ``gesv`` is avoided on purpose: for many tiny systems its threading costs
    ~100× the arithmetic on a busy machine. A stack that is not numerically
    positive definite falls back to a modified Cholesky that clamps pivots, so
    a solution always exists (a semidefinite direction gets a 0 step).
    """
    A = np.asarray(A)
    P = A.shape[-1]
    lead = A.shape[:-2]
    vec = b.ndim == A.ndim - 1
    A2 = A.reshape(-1, P, P)
    b2 = b.reshape(len(A2), P, -1)
    # Jacobi scaling: unknowns in different units (albedos vs exponents) differ by the data
    # scale squared on the diagonal; unit diagonal makes the factorization scale-free
    dg = np.diagonal(A2, axis1=1, axis2=2)
    d = np.sqrt(np.where(np.isfinite(dg) & (dg > 0), dg, 1.0))
    A2 = A2 / (d[:, :, None] * d[:, None, :])
    b2 = b2 / d[:, :, None]
    try:
        L = np.linalg.cholesky(A2)
    except np.linalg.LinAlgError:
        L = _modified_cholesky(A2)
    y = np.empty_like(b2)
    for j in range(P):
        y[:, j] = (b2[:, j] - np.einsum("bk,bkc->bc", L[:, j, :j], y[:, :j])) / L[:, j, j, None]
    x = np.empty_like(b2)
    for j in range(P - 1, -1, -1):
        x[:, j] = (y[:, j] - np.einsum("bk,bkc->bc", L[:, j + 1:, j], x[:, j + 1:])) / L[:, j, j, None]
    x = x / d[:, :, None]
    return x.reshape(lead + (P,)) if vec else x.reshape(b.shape)


def _modified_cholesky(A):
    B, P, _ = A.shape
    L = np.zeros_like(A)
    dg = np.abs(np.diagonal(A, axis1=1, axis2=2))
    tiny = 1e-13 * np.max(dg, axis=1) + 1e-300
    for j in range(P):
        s = A[:, j, j] - np.einsum("bk,bk->b", L[:, j, :j], L[:, j, :j])
        s = np.where(np.isfinite(s) & (s > tiny), s, np.maximum(dg[:, j], tiny))
        L[:, j, j] = np.sqrt(s)
        if j + 1 < P:
            L[:, j + 1:, j] = (A[:, j + 1:, j] - np.einsum("bik,bk->bi", L[:, j + 1:, :j], L[:, j, :j])) / L[:, j, j][:, None]
    return L


def canonical_norm(C, norm):
    """Norm of lobe vectors ``(..., 3)`` that makes the lobe peak <= 1."""
    if norm == "max":
        return np.max(np.abs(C), axis=-1)
    return np.sqrt(np.sum(C * C, axis=-1))


def lobe_values(P, C, eta):
    """Lobe values ``s (B, k, M) = max(P.C, 0)^n`` for geometry ``P (M, 3)``, lobe vectors
    ``C (B, k, 3)`` and log exponents ``eta (B, k)`` (the fit's own loop uses
    :func:`_lobe_parts`, which also keeps ``P.C`` and its log for the derivatives)."""
    return _lobe_parts(P, C, eta)[2]


def _lobe_parts(P, C, eta, per_item=False):
    """``(d, ld, s)`` (B, k, M): ``d = P.C``, ``ld = log d`` (0 where d <= 0), ``s = d⁺^n``.

    ``per_item``: one small product per item (the same shape for every item, so an item's values do
    not depend on how many items share the call; BLAS may round the edge rows of one large product
    differently) instead of one GEMM over all items."""
    if per_item and C.ndim == 3:
        d = C @ P.T
    else:
        d = (C.reshape(-1, 3) @ P.T).reshape(C.shape[:-1] + (len(P),))   # one GEMM, not one per item
    pos = d > 0
    # masks by multiplication, not ``where=``: numpy's masked ufunc loops are several times slower
    ld = np.log(np.maximum(d, 1e-300))
    ld *= pos
    t = np.exp(eta)[..., None] * ld
    np.minimum(t, LOG_S_MAX, out=t)
    s = np.exp(t, out=t)
    s *= pos
    return d, ld, s


def _lobe_grads32(d, ld, s, eta):
    """:func:`_lobe_grads` for float32 lobe parts (the VP fit's Jacobian basis)."""
    ns = np.exp(eta).astype(np.float32)[..., None] * s
    dsdd = ns / np.maximum(d, np.float32(1e-30))     # s <= d where d <= 1e-30 (n >= 1): no overflow
    dsde = ns * ld
    return dsdd, dsde


def _lobe_grads(d, ld, s, eta):
    """``ds/d(P.C)`` and ``ds/d eta`` from :func:`_lobe_parts` (0 where d <= 0)."""
    ns = np.exp(eta)[..., None] * s
    # n s / d = n d^(n-1): exact where s is not capped, which canonical lobes (s <= 1) never are;
    # s = 0 where d <= 0, so the clamped divisor only avoids 0/0
    dsdd = ns / np.maximum(d, 1e-300)
    dsde = ns * ld
    return dsdd, dsde


class Layout:
    """Index bookkeeping: flat parameter vector <-> (rho_d, rho_s, C, eta)."""

    def __init__(self, k, nc, diffuse):
        self.k, self.nc, self.diffuse = k, nc, diffuse
        p = 0
        self.rd = np.arange(nc) if diffuse else np.zeros(0, dtype=np.int64)
        p = nc if diffuse else 0
        per = nc + 4
        base = p + per * np.arange(k)
        self.rs = base[:, None] + np.arange(nc)[None]          # (k, nc)
        self.u = base[:, None] + nc + np.arange(3)[None]       # (k, 3)
        self.eta = base + nc + 3                               # (k,)
        self.P = p + per * k
        # columns of the shared basis F: [R] + [R s_j] + [R ds_j/dC_i] + [R ds_j/deta]
        qd = 1 if diffuse else 0
        self.Q = qd + 5 * k
        cols = np.zeros(self.P, dtype=np.int64)
        cols[self.rd] = 0
        for j in range(k):
            cols[self.rs[j]] = qd + j
            cols[self.u[j]] = qd + k + 3 * j + np.arange(3)
            cols[self.eta[j]] = qd + 4 * k + j
        self.cols = cols
        lo = np.full(self.P, -np.inf)
        hi = np.full(self.P, np.inf)
        lo[self.rd] = 0.0
        lo[self.rs.ravel()] = 0.0
        lo[self.eta] = np.log(N_MIN)
        hi[self.eta] = np.log(N_MAX)
        self.lo, self.hi = lo, hi

    def pack(self, rho_d, rho_s, C, eta):
        B = len(rho_s)
        th = np.zeros((B, self.P))
        if self.diffuse:
            th[:, self.rd] = rho_d
        th[:, self.rs] = rho_s
        th[:, self.u] = C
        th[:, self.eta] = eta
        return th

    def unpack(self, th):
        rho_d = th[:, self.rd] if self.diffuse else np.zeros((len(th), self.nc))
        return rho_d, th[:, self.rs], th[:, self.u], th[:, self.eta]


def model(P, R, rho_d, rho_s, C, eta):
    """``f`` (B, M, nc) for parameters of B items; ``R`` (M,) or (B, M)."""
    s = lobe_values(P, C, eta)
    f = np.swapaxes(s, 1, 2) @ rho_s + rho_d[:, None, :]
    return f * _rows(R, len(s))[:, :, None]


def _rows(R, B):
    R = np.asarray(R, dtype=np.float64)
    return np.broadcast_to(R, (B, R.shape[-1])) if R.ndim == 1 else R


def _cost(f, Y):
    r = f - Y
    return 0.5 * np.einsum("bmc,bmc->b", r, r)


def _model_t(s, rho_d, rho_s, R):
    """Model channel-major ``(b, nc, M)`` from lobe values ``s (b, k, M)`` and row scale ``R (b, M)``."""
    # k ≤ 4 rank-1 updates: a batched (nc × k)·(k × M) matmul is dominated by per-item overhead
    f = np.empty((len(s), rho_s.shape[2], s.shape[2]))
    np.copyto(f, rho_d[:, :, None])
    for j in range(s.shape[1]):
        f += rho_s[:, j, :, None] * s[:, j, None, :]
    f *= R[:, None, :]
    return f


def _cost_t(f, Yt):
    """``0.5 Σ (f − Y)²`` per item for channel-major ``f, Yt (b, nc, M)``; ``f`` is overwritten."""
    f -= Yt
    b = len(f)
    r = f.reshape(b, -1)
    return 0.5 * np.einsum("bm,bm->b", r, r)


def canonicalize(rho_s, C, eta, norm, init_dir):
    """Apply the ``rho_s (cC)^n = rho_s c^n C^n`` symmetry so that ``|C| = 1``."""
    c = canonical_norm(C, norm)                               # (B, k)
    dead = ~(c > 1e-300)
    c = np.where(dead, 1.0, c)
    C = C / c[..., None]
    fac = np.exp(np.minimum(np.exp(eta) * np.log(c), 300.0))   # rho_s is capped afterwards anyway
    rho_s = rho_s * fac[..., None]
    if np.any(dead):
        C = np.where(dead[..., None], np.broadcast_to(init_dir, C.shape), C)
        rho_s = np.where(dead[..., None], 0.0, rho_s)
    return rho_s, C


def initial_lobes(Y, P, R, k, candidates, diffuse, cand_values=None, solver=None, per_item=False):
    """Greedy choice of starting lobes among shared candidates, linear parts in closed form.

    Parameters
    ----------
    Y : (B, M, nc) data. P : (M, 3). R : (M,) or (B, M).
    candidates : list of (C (3,), n) lobe shapes, canonical, or per item
        ``(C (B, K, 3), n (K,))`` (see :func:`candidate_arrays`).
    cand_values : optional (K, M) lobe values of shared candidates (``candidate_values``), computed
        once for all batches of a fit.
    solver : the batched solver of the small systems (default :func:`spd_solve`;
        :func:`fit_lobes_vp` passes :func:`solve_small`).
    per_item : every product shaped per item (see :func:`_lobe_parts`): no item's start depends on
        the other items of the call.

    Returns ``rho_d (B, nc), rho_s (B, k, nc), C (B, k, 3), eta (B, k)``.

    Each greedy step tries every candidate as the next lobe with the lobes
    chosen so far, solves the small linear least squares for the albedos of
    every item at once, clips them to >= 0 and keeps the cheapest: a cheap
    multi-start that puts the LM near the right basin of sharp lobes.
    """
    B, M, nc = Y.shape
    Rb = _rows(R, B)
    Cc, ec = candidate_arrays(candidates, B)
    shared = Cc.ndim == 2
    if shared:
        Sc = candidate_values(P, candidates) if cand_values is None else cand_values   # (K, M)
    else:
        Sc = _lobe_parts(P, Cc, np.broadcast_to(ec, Cc.shape[:2]), per_item)[2]   # (B, K, M)
    base = [Rb] if diffuse else []                                      # columns (B, M) each
    sel = np.zeros((B, k), dtype=np.int64)
    yy = np.einsum("bmc,bmc->b", Y, Y)
    RY = Rb[:, :, None] * Y                                              # (B, M, nc)
    if shared:
        cand_y = np.swapaxes(RY, 1, 2) @ Sc.T                            # (B, nc, K)
        if per_item and np.ndim(R) == 1:
            cand_d = np.broadcast_to((R * R) @ (Sc * Sc).T, (B, len(Sc)))   # the same for every item
        elif per_item:
            cand_d = ((Rb * Rb)[:, None, :] @ (Sc * Sc).T)[:, 0]
        else:
            cand_d = (Rb * Rb) @ (Sc * Sc).T                             # (B, K)
    else:
        cand_y = np.swapaxes(RY, 1, 2) @ np.swapaxes(Sc, 1, 2)
        cand_d = np.einsum("bm,bkm->bk", Rb * Rb, Sc * Sc)
    eps = 1e-12
    coef = None
    # shared candidates and one row scale for all items (LAF): every basis column an item can choose is
    # a row of E = [R; R·Sc], so all Gram entries are one shared (K+1)² matrix and only E·y is per item
    # (the per-item products with the chosen columns were half of the start's time)
    gram_path = shared and per_item and np.ndim(R) == 1
    if gram_path:
        GE = _candidate_gram(Sc, R)                                      # (K + 1, K + 1)
        Ey = np.concatenate([(np.swapaxes(Y, 1, 2) @ R)[:, :, None], cand_y], axis=2)   # (B, nc, K + 1)
        cand_d = np.broadcast_to(np.diagonal(GE)[1:], (B, len(Sc)))
        chosen = np.zeros((B, 0), dtype=np.int64)
        if diffuse:
            chosen = np.zeros((B, 1), dtype=np.int64)                   # row 0 of E: the diffuse column
    for j in range(k):
        q0 = len(base)
        if gram_path:
            Gb = GE[chosen[:, :, None], chosen[:, None, :]]              # (B, q0, q0)
            by = np.swapaxes(np.take_along_axis(Ey, chosen[:, None, :], axis=2), 1, 2)   # (B, q0, nc)
            cross = GE[chosen, 1:]                                       # (B, q0, K)
        else:
            Fb = np.stack(base, axis=1) if q0 else np.zeros((B, 0, M))   # (B, q0, M)
            Gb = Fb @ np.swapaxes(Fb, 1, 2)                              # (B, q0, q0)
            by = Fb @ Y                                                  # (B, q0, nc)
            cross = (Fb * Rb[:, None, :]) @ (Sc.T if shared else np.swapaxes(Sc, 1, 2))   # (B, q0, K)
        K = len(ec)
        q = q0 + 1
        G = np.zeros((B, K, q, q))
        G[:, :, :q0, :q0] = Gb[:, None]
        G[:, :, :q0, q0] = np.swapaxes(cross, 1, 2)
        G[:, :, q0, :q0] = np.swapaxes(cross, 1, 2)
        G[:, :, q0, q0] = cand_d
        by_all = np.zeros((B, K, q, nc))
        by_all[:, :, :q0] = by[:, None]
        by_all[:, :, q0] = np.swapaxes(cand_y, 1, 2)
        tr = np.trace(G, axis1=2, axis2=3)
        Greg = G + (eps * tr + 1e-300)[..., None, None] * np.eye(q)
        x = (spd_solve if solver is None else solver)(Greg, by_all)   # (B, K, q, nc)
        x = np.maximum(x, 0.0)
        cost = (yy[:, None] - 2 * np.einsum("bkqc,bkqc->bk", x, by_all)
                + np.einsum("bkqc,bkqr,bkrc->bk", x, G, x))
        best = np.argmin(cost, axis=1)
        sel[:, j] = best
        coef = x[np.arange(B), best]                                     # (B, q, nc)
        if gram_path:
            chosen = np.concatenate([chosen, 1 + best[:, None]], axis=1)
            base.append(None)
        else:
            base.append(Rb * (Sc[best] if shared else Sc[np.arange(B), best]))
    qd = 1 if diffuse else 0
    rho_d = coef[:, 0] if diffuse else np.zeros((B, nc))
    rho_s = coef[:, qd:qd + k]
    Csel = Cc[sel] if shared else np.take_along_axis(Cc, sel[:, :, None], axis=1)
    return rho_d, rho_s, Csel, ec[sel]


_CAND_GRAM_CACHE = {}


def _candidate_gram(Sc, R):
    """``E Eᵀ`` for ``E = [R; R·Sc]`` (shared candidate values ``Sc (K, M)``, row scale ``R (M,)``),
    cached: every batch of a fit has the same candidates and (merged) row scale."""
    key = (id(Sc), Sc.shape, R.tobytes())
    hit = _CAND_GRAM_CACHE.get(key)
    if hit is not None and hit[0] is Sc:
        return hit[1]
    E = np.concatenate([R[None, :], Sc * R[None, :]], axis=0)
    GE = E @ E.T
    if len(_CAND_GRAM_CACHE) >= 4:
        _CAND_GRAM_CACHE.clear()
    _CAND_GRAM_CACHE[key] = (Sc, GE)           # Sc is kept alive: its id stays unique
    return GE


def candidate_values(P, candidates):
    """Lobe values (K, M) of shared start shapes at geometry ``P`` (one evaluation for every batch)."""
    Cc, ec = candidate_arrays(candidates, 1)
    return lobe_values(P, Cc[None], ec[None])[0]


def candidate_arrays(candidates, B):
    """Start shapes as arrays: ``C (K, 3)`` shared or ``(B, K, 3)`` per item, and ``log n (K,)``.

    ``candidates`` is a list of ``(C (3,), n)`` (shared by all items) or a
    pair ``(C (B, K, 3), n (K,))`` (a shape per item, e.g. the mirror direction
    of each item's view).
    """
    if isinstance(candidates, tuple) and len(candidates) == 2 and np.ndim(candidates[0]) == 3:
        Cc = np.asarray(candidates[0], dtype=np.float64)
        ec = np.log(np.asarray(candidates[1], dtype=np.float64))
        if Cc.shape[0] != B or Cc.shape[1] != len(ec):
            raise ValueError("per-item candidates must be (B, K, 3) with K exponents")
        return Cc, ec
    Cc = np.array([c for c, _ in candidates], dtype=np.float64)
    ec = np.log(np.array([n for _, n in candidates], dtype=np.float64))
    return Cc, ec


def fit_lobes(Y, P, R, k, candidates, norm="max", diffuse=True, iterations=60,
              ftol=1e-6, gtol=1e-7, init=None):
    """Fit every item of ``Y``; see :func:`_fit_lobes_batch` for the parameters and result.

    Items are solved in batches of about ``BATCH_MEASUREMENTS`` measurements (8 texels of
    a 81 × 81 BTF): the LM is bound by memory traffic, and a batch whose arrays stay in
    the CPU cache runs about 1.5 × faster than one large batch.
    """
    Y = np.asarray(Y, dtype=np.float64)
    B, M = Y.shape[:2]
    step = max(1, BATCH_MEASUREMENTS // max(1, M))
    if B <= step:
        return _fit_lobes_batch(Y, P, R, k, candidates, norm, diffuse, iterations, ftol, gtol, init)
    R = np.asarray(R, dtype=np.float64)
    per_item_cands = isinstance(candidates, tuple) and len(candidates) == 2 and np.ndim(candidates[0]) == 3
    parts = []
    # shared start shapes: their lobe values once for every batch (not once per batch)
    cv = None if per_item_cands or init is not None else candidate_values(P, candidates)
    for s in range(0, B, step):
        sl = slice(s, s + step)
        cands = (candidates[0][sl], candidates[1]) if per_item_cands else candidates
        ini = None if init is None else tuple(np.asarray(a)[sl] for a in init)
        parts.append(_fit_lobes_batch(Y[sl], P, R[sl] if R.ndim == 2 else R, k, cands, norm, diffuse,
                                      iterations, ftol, gtol, ini, cand_values=cv))
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}


def _fit_lobes_batch(Y, P, R, k, candidates, norm="max", diffuse=True, iterations=60,
                     ftol=1e-6, gtol=1e-7, init=None, cand_values=None):
    """Fit ``rho_d + Σ_j rho_s,j max(P.C_j, 0)^n_j`` to every item of a block.

    Parameters
    ----------
    Y : float (B, M, nc) data, linear units.
    P : float (M, 3) geometry (see module docstring).
    R : float (M,) or (B, M) row scale.
    k : int, number of lobes (1..4).
    candidates : start shapes for :func:`initial_lobes` (see :func:`candidate_arrays`).
    norm : "max" or "2", the canonical lobe norm (``v∘l`` or ``l`` geometry).
    diffuse : whether the model has the ``rho_d`` term.
    iterations : int, LM iteration budget.
    init : optional (rho_d, rho_s, C, eta) warm start (skips the greedy start).

    Returns
    -------
    dict with ``rho_d (B, nc)``, ``rho_s (B, k, nc)``, ``C (B, k, 3)``
    (canonical), ``eta (B, k)``, ``cost (B,)`` (0.5 Σ r²), ``iterations (B,)``,
    ``status (B,)`` (0 converged, 1 stalled: no decreasing step although the
    gradient is not small, 2 out of iterations). Never NaN: a texel whose
    normal equations are not finite keeps its last finite parameters and is
    reported stalled.
    """
    Y = np.asarray(Y, dtype=np.float64)
    B, M, nc = Y.shape
    R = np.asarray(R, dtype=np.float64)
    lay = Layout(k, nc, diffuse)
    Cc, _ = candidate_arrays(candidates, B)
    init_dir = np.broadcast_to(Cc[..., 0, :], (B, 3))[:, None, :]       # dead lobes restart here
    if init is None:
        rho_d, rho_s, C, eta = initial_lobes(Y, P, R, k, candidates, diffuse, cand_values)
    else:
        rho_d, rho_s, C, eta = (np.array(a, dtype=np.float64) for a in init)
    Rb = _rows(R, B)
    # bound on the lobe albedo (its peak value): a lobe whose peak lies outside the
    # measured directions is otherwise free to grow without limit (unobservable, and it
    # would explode between or beyond the samples)
    cap = RHO_CAP * np.max(np.abs(Y) / np.maximum(Rb, 1e-2)[:, :, None], axis=(1, 2)) + 1e-300
    hi = np.broadcast_to(lay.hi, (B, lay.P)).copy()
    hi[:, lay.rs.ravel()] = cap[:, None]
    # typical size of each parameter, for a scale-free step-size test: albedos scale with the data
    typ = np.ones((B, lay.P))
    typ[:, np.concatenate([lay.rd, lay.rs.ravel()])] = (cap / RHO_CAP)[:, None]
    rho_s, C = canonicalize(rho_s, C, eta, norm, init_dir)
    rho_s = np.minimum(rho_s, cap[:, None, None])
    th = lay.pack(rho_d, rho_s, C, eta)
    cost = _cost(model(P, Rb, *lay.unpack(th)), Y)
    scale = 0.5 * np.einsum("bmc,bmc->b", Y, Y)
    lam = np.full(B, LAM0)
    nu = np.full(B, 2.0)
    iters = np.zeros(B, dtype=np.int64)
    status = np.full(B, 2, dtype=np.int64)
    exact = cost <= 1e-24 * scale + 1e-300
    status[exact] = 0
    act = np.nonzero(~exact)[0]
    cols = lay.cols
    qd = 1 if diffuse else 0
    PT = np.ascontiguousarray(P.T)
    Fbuf = np.empty((len(act), lay.Q, M)) if len(act) else None
    # working copies of the active items, channel-major (b, nc, M): contiguous along the
    # measurements for every product below
    ya_idx = act.copy()
    Ya = np.ascontiguousarray(np.swapaxes(Y[act], 1, 2))
    Ra = np.ascontiguousarray(Rb[act])
    Ld, Lld, Ls = _lobe_parts(P, *lay.unpack(th[act])[2:])
    for _ in range(int(iterations)):
        if len(act) == 0:
            break
        a = act
        if len(a) != len(Ya):
            # the active set only shrinks: compact the per-item data once per change
            kr = np.isin(ya_idx, a)
            Ya, Ra, ya_idx = Ya[kr], Ra[kr], ya_idx[kr]
            Ld, Lld, Ls = Ld[kr], Lld[kr], Ls[kr]
        ta = th[a]
        rd, rs, Ca, ea = lay.unpack(ta)
        s = Ls                                                           # (b, k, M)
        dsdd, dsde = _lobe_grads(Ld, Lld, Ls, ea)
        # the Jacobian basis is filled in place into one buffer for the whole fit: a fresh
        # (b, Q, M) array per iteration costs ten times the arithmetic in page faults
        Fq = Fbuf[:len(a)]
        if diffuse:
            np.copyto(Fq[:, 0], Ra)
        np.multiply(s, Ra[:, None], out=Fq[:, qd:qd + k])
        for j in range(k):
            sr = dsdd[:, j] * Ra
            for i in range(3):
                np.multiply(sr, PT[i], out=Fq[:, qd + k + 3 * j + i])
        np.multiply(dsde, Ra[:, None], out=Fq[:, qd + 4 * k:])
        r = _model_t(s, rd, rs, Ra)
        r -= Ya                                                          # (b, nc, M)
        G = Fq @ np.swapaxes(Fq, 1, 2)                                   # (b, Q, Q)
        FTr = np.swapaxes(r @ np.swapaxes(Fq, 1, 2), 1, 2)               # (b, Q, nc)
        # channel scales of every parameter's Jacobian column: (b, nc, P)
        S = np.zeros((len(a), nc, lay.P))
        if diffuse:
            S[:, np.arange(nc), lay.rd] = 1.0
        for j in range(k):
            S[:, np.arange(nc), lay.rs[j]] = 1.0
            S[:, :, lay.u[j]] = rs[:, j, :, None]
            S[:, :, lay.eta[j]] = rs[:, j, :]
        JTJ = G[:, cols][:, :, cols] * np.einsum("bcp,bcq->bpq", S, S)
        g = np.einsum("bcp,bpc->bp", S, FTr[:, cols, :])
        # bound-active parameters whose descent leaves the box are frozen (projected LM)
        at_lo = (ta <= lay.lo + 1e-12 * typ[a]) & (g > 0)
        ha = hi[a]
        at_hi = np.isfinite(ha) & (ta >= ha - 1e-12 * (np.abs(np.where(np.isfinite(ha), ha, 0.0)) + typ[a])) & (g < 0)
        frz = at_lo | at_hi
        g = np.where(frz, 0.0, g)
        diag = np.diagonal(JTJ, axis1=1, axis2=2).copy()
        # first-order optimality (MINPACK gtol): cosine between residual and each column
        rn = np.sqrt(np.maximum(2 * cost[a], 1e-300))
        gcos = np.max(np.abs(g) / (np.sqrt(np.maximum(diag, 1e-300)) * rn[:, None]), axis=1)
        done_g = gcos <= gtol
        keep = np.ones_like(JTJ, dtype=bool)
        keep &= ~frz[:, :, None]
        keep &= ~frz[:, None, :]
        eye = np.eye(lay.P, dtype=bool)[None]
        JTJ = np.where(keep | eye, JTJ, 0.0)
        # damping floor for parameters without any Jacobian (dead lobes); in units of each
        # parameter (typ²), because albedos and shape parameters differ by the data scale squared
        t2 = typ[a] ** 2
        floor = 1e-12 * np.max(diag * t2, axis=1, keepdims=True) / t2 + 1e-300
        D = np.maximum(diag, floor)
        A = JTJ + (lam[a, None] * D)[:, :, None] * eye
        A[:, eye[0]] += np.where(frz, D, 0.0)
        bad = ~(np.all(np.isfinite(A), axis=(1, 2)) & np.all(np.isfinite(g), axis=1))
        if np.any(bad):
            A[bad] = np.eye(lay.P)
            g[bad] = 0.0
        delta = -spd_solve(A, g)
        tn = np.clip(ta + delta, lay.lo, hi[a])
        nrd, nrs, nC, ne = lay.unpack(tn)
        # canonical form (the function is unchanged), then the albedo bound again
        nrs, nC = canonicalize(nrs, nC, ne, norm, init_dir[a])
        nrs = np.minimum(nrs, cap[a, None, None])
        nd, nld, ns = _lobe_parts(P, nC, ne)
        newc = _cost_t(_model_t(ns, nrd, nrs, Ra), Ya)
        ok = np.isfinite(newc) & (newc < cost[a]) & ~bad
        iters[a] += 1
        # the accepted trial's lobe values are the next iteration's (no second evaluation)
        Ld[ok], Lld[ok], Ls[ok] = nd[ok], nld[ok], ns[ok]
        # accepted: canonicalize (function unchanged), lower damping
        if np.any(ok):
            o = a[ok]
            th[o] = lay.pack(nrd[ok], nrs[ok], nC[ok], ne[ok])
            dec = cost[o] - newc[ok]
            rel = dec / np.maximum(cost[o], 1e-300)
            cost[o] = newc[ok]
            lam[o] = _nielsen_damping(lam[o], g[ok], delta[ok], JTJ[ok], dec)
            nu[o] = 2.0
            small = np.max(np.abs(delta[ok]) / (np.abs(ta[ok]) + 1e-6 * typ[o]), axis=1) < 1e-9
            conv = (rel <= ftol) | small | (cost[o] <= 1e-24 * scale[o] + 1e-300)
            status[o[conv]] = 0
        rej = a[~ok]
        if len(rej):
            # a rejected step at a minimum: the nearly undamped Gauss–Newton step
            # predicts no gain above the rounding level of the cost
            A0 = JTJ[~ok] + (1e-9 * D[~ok])[:, :, None] * eye
            A0[:, eye[0]] += np.where(frz[~ok], D[~ok], 0.0)
            A0[bad[~ok]] = np.eye(lay.P)
            g0 = g[~ok]
            d0 = -spd_solve(A0, g0)
            pred = _model_decrease(g0, d0, JTJ[~ok])
            floor_c = 1e-6 * cost[rej] + 1e-14 * np.sqrt(4 * cost[rej] * scale[rej])
            flat = np.isfinite(pred) & (pred <= floor_c) & ~bad[~ok]
            status[rej[flat]] = 0
        lam[rej] *= nu[rej]
        nu[rej] *= 2.0
        status[a[done_g & ~ok]] = 0
        stall = rej[lam[rej] > LAM_MAX]
        status[stall] = np.where(status[stall] == 0, 0, 1)
        active = (status[a] == 2) & (lam[a] <= LAM_MAX)
        act = a[active]
    rho_d, rho_s, C, eta = lay.unpack(th)
    return {"rho_d": rho_d, "rho_s": rho_s, "C": C, "eta": eta, "cost": cost,
            "iterations": iters, "status": status}


def _model_decrease(g, d, JTJ):
    """``(b,)``: the decrease of the cost the quadratic model (gradient ``g (b, p)``, Gauss–Newton matrix
    ``JTJ (b, p, p)``) predicts for the steps ``d (b, p)``."""
    return -(np.einsum("bp,bp->b", g, d) + 0.5 * np.einsum("bp,bpq,bq->b", d, JTJ, d))


def _nielsen_damping(lam, g, dk, JTJ, dec):
    """Nielsen's update of the damping ``lam (b,)`` after accepted steps ``dk (b, p)``: shrunk by how well the
    quadratic model (gradient ``g (b, p)``, Gauss–Newton matrix ``JTJ (b, p, p)``) predicted the gain ``dec (b,)``."""
    gain = dec / np.maximum(_model_decrease(g, dk, JTJ), 1e-300)
    return np.maximum(lam * np.maximum(1.0 / 3.0, 1.0 - (2.0 * np.minimum(gain, 1.0) - 1.0) ** 3), 1e-12)


def summarize(results, n_meas):
    """Convergence report of concatenated fit results (JSON-able)."""
    st = np.concatenate([r["status"] for r in results]) if results else np.zeros(0, dtype=np.int64)
    it = np.concatenate([r["iterations"] for r in results]) if results else np.zeros(0, dtype=np.int64)
    cost = np.concatenate([r["cost"] for r in results]) if results else np.zeros(0)
    n = max(len(st), 1)
    rms = np.sqrt(2 * cost / max(n_meas, 1))
    return {"items": int(len(st)),
            "converged_fraction": float(np.sum(st == 0) / n),
            "stalled_fraction": float(np.sum(st == 1) / n),
            "max_iterations_fraction": float(np.sum(st == 2) / n),
            "iterations_mean": float(it.mean()) if len(it) else 0.0,
            "iterations_max": int(it.max()) if len(it) else 0,
            "final_cost_mean": float(cost.mean()) if len(cost) else 0.0,
            "final_cost_max": float(cost.max()) if len(cost) else 0.0,
            "lm_rmse_mean": float(rms.mean()) if len(rms) else 0.0,
            "lm_rmse_max": float(rms.max()) if len(rms) else 0.0}


# ---------------------------------------------------------------------------
# Variable projection (issue 24): the albedos exact at every step, equal geometry merged
# ---------------------------------------------------------------------------
#
# The model is linear in the albedos x = (rho_d, rho_s) (q = [diffuse] + k unknowns per channel) and
# nonlinear only in the lobe shapes theta = (C_j, eta_j) (4 per lobe). Variable projection fits theta
# alone: for every trial theta the albedos are the exact non-negative least-squares solution
# (:func:`nnls_small`), so each accepted step carries the best albedos for its shapes and the search
# runs in 4k dimensions instead of 4k + q·nc. The theta step is Kaufman's: the Gauss-Newton step of the
# full problem with the free albedos eliminated (solving the full normal equations with the damping on
# theta only and the albedos at their bound held), built from the same Gram matrix of the Jacobian
# basis as the joint LM. Measured on corduroy (64 texels of the 256² sample, 2 lobes): 10.3 iterations
# at ``ftol`` 1e-4 to a lower cost than the joint LM reaches in 20.9 at 1e-6.
#
# Pairs with the same geometry P (a view/light swap when both use one sampling: v∘l = l∘v; the pole
# view, where only l_z counts) are merged exactly (:func:`merge_equal_geometry`): the lobes see P only,
# so their squared residuals add up to one weighted residual plus a constant.

# The stop and the first damping, measured on the first 8 rows of the 256² corduroy sample (2048 texels,
# 2 lobes; fit rel. RMSE sqrt(2 Σ cost / Σ y²), mean iterations): ftol 1e-4 / damping 1e-3 (the first
# VP fit) 0.506788 in 8.32; 1e-4 / 1e-2 0.506616 in 7.71; 3e-4 / 0.1 0.506633 in 6.62; 5e-4 / 0.03
# 0.506666 in 5.91; 1e-3 / 0.1 0.506801 in 5.32 (above the first fit). A larger first damping starts
# with shorter, safer steps toward the start's basin and ends in lower minima more often than the
# small one, which outweighs the looser stop.
VP_FTOL = 5e-4     # relative cost decrease that ends a variable-projection fit (see fit_lobes_vp)
VP_LAM0 = 0.03     # the variable-projection fit's first damping (see fit_lobes_vp)
# items × merged measurements per VP batch: larger than the joint LM's cache-sized batches, because
# the VP iteration's many small (b, 17, 17) steps cost per call, not per item (measured on 512
# corduroy texels: 1 << 18 and 1 << 19 take ~0.75 × the CPU of 1 << 16, 1 << 20 ~0.85 ×)
VP_BATCH_MEASUREMENTS = 1 << 18


def merge_equal_geometry(P, R, Y):
    """Merge measurements with bitwise-equal geometry rows into one weighted measurement each.

    For the pairs ``m`` of a group with one ``P``, the model is ``R_m g`` with the same ``g``, and
    ``Σ_m (R_m g - y_m)² = (R' g - y')² + Σ_m (y_m - R_m ŷ)²`` with ``R' = sqrt(Σ R_m²)``,
    ``ŷ = Σ R_m y_m / R'²`` and ``y' = R' ŷ``: the fit sees ``(P', R', Y')`` and the constant is added
    to its cost (computed from the residuals against ``ŷ``, so without cancellation).

    Parameters: ``P (M, 3)``, ``R (M,)`` or ``(B, M)``, ``Y (B, M, nc)``.
    Returns ``P' (M', 3)``, ``R' (M',)`` or ``(B, M')``, ``Y' (B, M', nc)``, ``offset (B,)``
    (0.5 Σ of the within-group residuals), or None when no two rows are equal.
    """
    P = np.asarray(P, dtype=np.float64)
    groups = _geometry_groups(P)
    if groups is None:
        return None
    Pm, grp = groups
    R = np.asarray(R, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    B, M, nc = Y.shape
    Mg = len(Pm)
    Rb = np.broadcast_to(R, (B, M))
    # group sums with one bincount over the flattened (item, group, channel) index of the contiguous
    # data (one strided bincount per channel took ~4 × as long)
    if R.ndim == 1:
        W = np.bincount(grp, weights=R * R, minlength=Mg)                               # (M',)
    else:
        flat = (np.arange(B)[:, None] * Mg + grp[None, :]).ravel()
        W = np.bincount(flat, weights=(Rb * Rb).ravel(), minlength=B * Mg).reshape(B, Mg)
    flat3 = _merge_index(grp, Mg, B, nc)
    RY = np.bincount(flat3, weights=(Rb[:, :, None] * Y).ravel(), minlength=B * Mg * nc).reshape(B, Mg, nc)
    Rm = np.sqrt(W)
    pos = W > 0
    # y' = R' ŷ = Σ R_m y_m / R' (a group of R = 0 rows merges to y' = 0)
    inv_rm = np.where(pos, 1.0 / np.where(pos, Rm, 1.0), 0.0)
    Ym = RY * inv_rm[..., None]
    # 0.5 Σ y² - 0.5 Σ y'² (exact algebra); where that cancels to below 1e-6 of the energy (data the
    # lobes fit exactly), from the residuals against ŷ instead, so no digit is lost
    yf = Y.reshape(B, -1)
    ym = Ym.reshape(B, -1)
    e_all = np.einsum("bm,bm->b", yf, yf)
    offset = 0.5 * (e_all - np.einsum("bm,bm->b", ym, ym))
    near = np.nonzero(~(offset > 1e-6 * 0.5 * e_all))[0]
    if len(near):
        yhat = Ym[near] * np.broadcast_to(inv_rm, (B, Mg))[near][:, :, None]        # ŷ = y' / R'
        res = Y[near] - Rb[near][:, :, None] * np.take(yhat, grp, axis=1)
        offset[near] = 0.5 * np.einsum("bmc,bmc->b", res, res)
    return Pm, Rm, Ym, offset


_MERGE_INDEX_CACHE = {}


def _merge_index(grp, Mg, B, nc):
    """Flat (item, group, channel) index of every (item, pair, channel) for the bincount of
    :func:`merge_equal_geometry`, cached: every full batch of a fit has the same shape, and building
    the index costs as much as the bincount itself."""
    key = (id(grp), len(grp), Mg, B, nc)
    hit = _MERGE_INDEX_CACHE.get(key)
    if hit is not None and hit[0] is grp:
        return hit[1]
    flat3 = ((np.arange(B)[:, None, None] * Mg + grp[None, :, None]) * nc + np.arange(nc)).ravel()
    if len(_MERGE_INDEX_CACHE) >= 4:
        _MERGE_INDEX_CACHE.clear()
    _MERGE_INDEX_CACHE[key] = (grp, flat3)      # grp is kept alive: its id stays unique
    return flat3


def solve_small(A, b):
    """Solve a stack of small well-posed systems ``A (..., P, P) x = b (..., P[, nrhs])``.

    Jacobi-scaled (unit diagonal: unknowns in different units stay scale-free), then LAPACK's LU
    through ``np.linalg.solve``, one tiny system after another in C: ~20 × faster than the Python
    loop of :func:`spd_solve` for P = 17 under single-threaded BLAS. A stack LAPACK finds singular or
    a result that is not finite falls back to :func:`spd_solve` (modified Cholesky, always solvable).
    """
    vec = b.ndim == A.ndim - 1
    dg = np.diagonal(A, axis1=-2, axis2=-1)
    d = np.sqrt(np.where(np.isfinite(dg) & (dg > 0), dg, 1.0))
    As = A / (d[..., :, None] * d[..., None, :])
    bs = (b / d) if vec else (b / d[..., None])
    try:
        x = np.linalg.solve(As, bs[..., None] if vec else bs)
        x = x[..., 0] if vec else x
        if np.all(np.isfinite(x)):
            return (x / d) if vec else (x / d[..., None])
    except np.linalg.LinAlgError:
        pass
    return spd_solve(A, b)


_GROUPS_CACHE = {}


def _geometry_groups(P):
    """``(P' (M', 3), group (M,))`` of the bitwise-equal rows of ``P`` in first-seen order, or None
    if all rows differ; the last few geometries are cached (every block of a fit has the same P)."""
    key = (P.shape, P.tobytes())
    hit = _GROUPS_CACHE.get(key)
    if hit is not None:
        return hit[0]
    Pu, first, inv = np.unique(P, axis=0, return_index=True, return_inverse=True)
    inv = inv.ravel()
    if len(Pu) == len(P):
        out = None
    else:
        order = np.argsort(first, kind="stable")
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        out = (Pu[order], rank[inv])
    if len(_GROUPS_CACHE) >= 4:
        _GROUPS_CACHE.clear()
    _GROUPS_CACHE[key] = (out,)
    return out


def _subset_masks(q):
    """Every non-empty subset of ``q`` unknowns as a boolean array (2^q - 1, q)."""
    n = np.arange(1, 1 << q)
    return ((n[:, None] >> np.arange(q)[None]) & 1).astype(bool)


def nnls_small(G, b, cap=None):
    """Exact non-negative least squares for a few unknowns, batched over items and right-hand sides.

    ``min_x 0.5 xᵀGx - bᵀx`` subject to ``x >= 0`` for Gram matrices ``G (B, q, q)`` and
    ``b (B, q, nc)``. Where the unconstrained solution is ≥ 0 it is the answer; elsewhere every active
    set (2^q - 1, q <= 5) is solved on its support and the feasible one of lowest objective is the
    optimum (the NNLS optimum is the unconstrained solution on its own support), or 0 if none is
    below 0. ``cap (B, q)``: upper bounds, applied by clipping the chosen solution (meant never to
    bind; see ``RHO_CAP``). Returns ``x (B, q, nc)``.
    """
    B, q, nc = b.shape
    # a ridge of 1e-14 of each unknown's own diagonal (scale-free) keeps a dead lobe's zero column
    # solvable (its unknown comes out 0); it moves the solution by ~1e-14·cond(G) relative and the cost
    # by ~1e-28·cond(G) of the data energy. (A ridge of 1e-12 of the trace held exact fits ~1e-15 of
    # the energy above their minimum, where the LM could no longer find a decrease.)
    dg = np.abs(np.diagonal(G, axis1=1, axis2=2))
    ridge = (1e-14 * dg + 1e-300)[:, :, None] * np.eye(q)
    x = solve_small(G + ridge, b)
    fine = np.all(np.isfinite(x) & (x >= 0), axis=1)                   # (B, nc)
    hard = np.nonzero(~np.all(fine, axis=1))[0]
    if len(hard):
        Gh, bh = G[hard], b[hard]
        masks = _subset_masks(q)                                        # (S, q)
        mm = (masks[:, :, None] & masks[:, None, :]).astype(G.dtype)
        Gs = (Gh[:, None] * mm[None] + np.eye(q)[None, None] * (~masks)[None, :, :, None]
              + ridge[hard][:, None] * masks[None, :, :, None])
        xs = solve_small(Gs, bh[:, None] * masks[None, :, :, None])       # (h, S, q, nc)
        xs = np.where(np.isfinite(xs), xs, -1.0)
        feas = np.all(xs >= 0, axis=2)
        obj = 0.5 * np.einsum("bsic,bij,bsjc->bsc", xs, Gh, xs) - np.einsum("bsic,bic->bsc", xs, bh)
        obj = np.where(feas & np.isfinite(obj), obj, np.inf)
        best = np.argmin(obj, axis=1)                                   # (h, nc)
        xb = np.take_along_axis(xs, best[:, None, None, :], axis=1)[:, 0]
        none = ~(np.take_along_axis(obj, best[:, None, :], axis=1)[:, 0] < 0)
        xb = np.where(none[:, None, :], 0.0, xb)
        x[hard] = np.where(fine[hard][:, None, :], x[hard], xb)
    if cap is not None:
        x = np.minimum(x, cap[:, :, None])
    return x


def fit_lobes_vp(Y, P, R, k, candidates, norm="max", diffuse=True, iterations=60,
                 ftol=VP_FTOL, gtol=1e-7, init=None, merge=True):
    """:func:`fit_lobes` by variable projection: same arguments, same result dict.

    ``merge``: merge equal geometry rows first (:func:`merge_equal_geometry`; exact, the reported
    ``cost`` is that of the original data). Items are solved in equal batches of at most about
    ``VP_BATCH_MEASUREMENTS`` measurements; no item's result depends on the batch it is in.
    """
    Y = np.asarray(Y)
    if Y.dtype != np.float32:
        Y = np.asarray(Y, dtype=np.float64)
    # float32 data (exact in float64) are converted one batch at a time: a whole block's float64
    # copy is a fresh mapping of tens of MB, paid in page faults
    R = np.asarray(R, dtype=np.float64)
    B, M0 = Y.shape[:2]
    groups = _geometry_groups(np.asarray(P, dtype=np.float64)) if merge else None
    Mm = M0 if groups is None else len(groups[0])
    step = max(1, VP_BATCH_MEASUREMENTS // max(1, Mm))
    if B:
        step = -(-B // -(-B // step))      # equal batches: no small remainder batch
    per_item_cands = isinstance(candidates, tuple) and len(candidates) == 2 and np.ndim(candidates[0]) == 3
    Pfit = P if groups is None else groups[0]
    cv = None if per_item_cands or init is not None else candidate_values(Pfit, candidates)
    parts = []
    for s in range(0, B, step):
        sl = slice(s, s + step)
        Yb = np.asarray(Y[sl], dtype=np.float64)
        Rs = R[sl] if R.ndim == 2 else R
        # the albedo bound comes from the original measurements (see _fit_lobes_batch)
        # one reduction over the contiguous (pair, channel) axes: a max over the 3 channels first
        # runs numpy's reduction loop 3 values at a time (as long as the merge itself)
        Rc = np.maximum(np.asarray(Rs), 1e-2)
        ymax = np.max(np.abs(Yb) / Rc[..., None], axis=(1, 2))
        offset = None
        if groups is not None:
            _, Rs, Yb, offset = merge_equal_geometry(P, Rs, Yb)
        cands = (candidates[0][sl], candidates[1]) if per_item_cands else candidates
        ini = None if init is None else tuple(np.asarray(a)[sl] for a in init)
        parts.append(_fit_lobes_vp_batch(Yb, Pfit, Rs, k, cands, norm, diffuse,
                                         iterations, ftol, gtol, ini, cv, offset, ymax))
    if len(parts) == 1:
        return parts[0]
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}


def _vp_linear(s, Ra, buf, diffuse, cap_q):
    """Exact NNLS albedos for lobe values ``s (b, k, M)``: ``x (b, q, nc)``, the cost ``(b,)`` and
    the residual ``r = f - y (b, nc, M)``.

    ``buf (b, nc + q, M)`` holds the channel-major data in its first ``nc`` rows; the basis
    ``Phi = [R] + [R s_j]`` is written below them, so one Gram product gives ``PhiᵀPhi`` and
    ``Phiᵀy``. The cost is ``0.5 Σ r²`` from the residual itself (no cancellation; the float32
    Jacobian Gram of the next iteration needs the residual anyway).
    """
    b, k, M = s.shape
    nc = buf.shape[1] - k - (1 if diffuse else 0)
    qd = 1 if diffuse else 0
    if diffuse:
        buf[:, nc] = Ra
    np.multiply(s, Ra[:, None], out=buf[:, nc + qd:])
    Ge = buf @ np.swapaxes(buf, 1, 2)
    G = Ge[:, nc:, nc:]
    by = Ge[:, nc:, :nc]                                                # (b, q, nc)
    x = nnls_small(G, by, cap_q)
    r = np.swapaxes(x, 1, 2) @ buf[:, nc:]                              # (b, nc, M)
    r -= buf[:, :nc]
    rr = r.reshape(b, -1)
    return x, 0.5 * np.einsum("bm,bm->b", rr, rr), r


def _residual_rows(r, cost, out):
    """The residual as float32 rows of the Jacobian basis, divided by its rms (float32's range holds
    any data scale); returns that divisor ``(b,)``."""
    b, nc, M = r.shape
    sig = np.sqrt(np.maximum(2.0 * cost / (nc * M), 1e-300))
    np.multiply(r, (1.0 / sig)[:, None, None], out=out)
    return sig


def _fit_lobes_vp_batch(Y, P, R, k, candidates, norm="max", diffuse=True, iterations=60,
                        ftol=VP_FTOL, gtol=1e-7, init=None, cand_values=None, offset=None, ymax=None):
    """One batch of :func:`fit_lobes_vp` (see :func:`_fit_lobes_batch` for parameters and result).

    ``offset (B,)``: a constant part of each item's cost (merged measurements); the stopping tests
    use the full cost. ``ymax (B,)``: the items' largest ``|y| / R`` for the albedo bound.
    """
    Y = np.asarray(Y, dtype=np.float64)
    B, M, nc = Y.shape
    qd = 1 if diffuse else 0
    q = qd + k
    nth = 4 * k                       # nonlinear unknowns: C_j (3) and eta_j per lobe
    NL = q * nc                       # linear unknowns, index i * nc + c
    NP = NL + nth
    Q = q + nth                       # rows of the Jacobian basis F = [Phi; D]
    offset = np.zeros(B) if offset is None else np.asarray(offset, dtype=np.float64)
    Cc, _ = candidate_arrays(candidates, B)
    init_dir = np.broadcast_to(Cc[..., 0, :], (B, 3))[:, None, :]
    if init is None:
        _, _, C, eta = initial_lobes(Y, P, R, k, candidates, diffuse, cand_values, solver=solve_small,
                                     per_item=True)
    else:
        C, eta = (np.array(a, dtype=np.float64) for a in init[2:])
    lo_e, hi_e = np.log(N_MIN), np.log(N_MAX)
    eta = np.clip(eta, lo_e, hi_e)
    Rb = _rows(R, B)
    if ymax is None:
        ymax = np.max(np.abs(Y) / np.maximum(Rb, 1e-2)[:, :, None], axis=(1, 2))
    cap = RHO_CAP * ymax + 1e-300
    cap_q = np.concatenate([np.full((B, qd), np.inf), np.repeat(cap[:, None], k, axis=1)], axis=1)
    _, C = canonicalize(np.zeros(C.shape[:2] + (1,)), C, eta, norm, init_dir)
    Yt = np.ascontiguousarray(np.swapaxes(Y, 1, 2))                     # (B, nc, M)
    yy = np.einsum("bcm,bcm->b", Yt, Yt)
    scale = 0.5 * yy + offset                                           # 0.5 Σ y² of the original data
    d, ld, s = _lobe_parts(P, C, eta, per_item=True)
    # rows [residual (nc); Phi (q); D (4k)] of the Jacobian basis and [data; Phi] of the trial basis:
    # one Gram product each gives every sum an iteration needs. The Jacobian basis is float32 (half
    # the memory traffic of the largest arrays; sgemm): it only shapes the step, whose trial cost is
    # evaluated in float64, and its residual rows are the float64 residual rounded once, so the
    # gradient is accurate relative to the residual however small it gets (an exact fit).
    Fbuf = np.empty((B, nc + Q, M), dtype=np.float32)
    Tbuf = np.empty((B, nc + q, M))
    Tbuf[:, :nc] = Yt
    x, cost, r = _vp_linear(s, Rb, Tbuf, diffuse, cap_q)                # cost without the offset
    lam = np.full(B, VP_LAM0)
    nu = np.full(B, 2.0)
    iters = np.zeros(B, dtype=np.int64)
    status = np.full(B, 2, dtype=np.int64)
    bad_start = ~(np.isfinite(cost) & np.all(np.isfinite(x), axis=(1, 2)))
    if np.any(bad_start):
        x[bad_start] = 0.0
        cost[bad_start] = 0.5 * yy[bad_start]
        status[bad_start] = 1
    status[(cost + offset <= 1e-24 * scale + 1e-300) & ~bad_start] = 0
    sig = _residual_rows(r, cost, Fbuf[:, :nc])
    del r
    PT = np.ascontiguousarray(P.T).astype(np.float32)
    eye_p = np.eye(NP, dtype=bool)
    th_idx = NL + np.arange(nth)
    ii = np.arange(nth)
    lobe_of = ii // 4                                                   # lobe of each theta unknown
    is_eta = (ii % 4) == 3
    eta_idx = th_idx[is_eta]
    eye_nc = np.eye(nc)[None, None, :, None, :]
    act = np.nonzero(status == 2)[0]
    # working copies of the active items, compacted when the active set shrinks (the buffers'
    # data rows with them)
    w_idx = np.arange(B)
    Ra = Rb
    Ra32 = Rb.astype(np.float32)
    # the accepted point's lobe parts, float32: they only build the Jacobian basis
    Ld, Lld, Ls = (v.astype(np.float32) for v in (d, ld, s))
    for _ in range(int(iterations)):
        if len(act) == 0:
            break
        a = act
        b_ = len(a)
        if b_ != len(w_idx):
            kr = np.isin(w_idx, a)
            w_idx, Ra, Ra32 = w_idx[kr], Ra[kr], Ra32[kr]
            Ld, Lld, Ls = Ld[kr], Lld[kr], Ls[kr]
            Fbuf[:b_, :nc] = Fbuf[:len(kr), :nc][kr]
            Tbuf[:b_, :nc] = Yt[a]
        ea, xa, Ca = eta[a], x[a], C[a]
        cfull = cost[a] + offset[a]
        dsdd, dsde = _lobe_grads32(Ld, Lld, Ls, ea)
        Fe = Fbuf[:b_]
        F = Fe[:, nc:]
        if diffuse:
            F[:, 0] = Ra32
        np.multiply(Ls, Ra32[:, None], out=F[:, qd:q])
        for j in range(k):
            sr = dsdd[:, j] * Ra32
            for i in range(3):
                np.multiply(sr, PT[i], out=F[:, q + 4 * j + i])
            np.multiply(dsde[:, j], Ra32, out=F[:, q + 4 * j + 3])
        Ge = (Fe @ np.swapaxes(Fe, 1, 2)).astype(np.float64)             # (b, nc + Q, nc + Q)
        G = Ge[:, nc:, nc:]                                              # (b, Q, Q)
        Fr = Ge[:, nc:, :nc] * sig[a, None, None]                        # <F_row, r_c>  (b, Q, nc)
        Xth = xa[:, qd + lobe_of, :]                                    # (b, nth, nc): each column's albedo
        # the full Gauss-Newton normal matrix JᵀJ over (albedos, theta)
        JTJ = np.empty((b_, NP, NP))
        JTJ[:, :NL, :NL] = (G[:, :q, None, :q, None] * eye_nc).reshape(b_, NL, NL)
        JTJ[:, :NL, NL:] = (G[:, :q, None, q:] * np.swapaxes(Xth, 1, 2)[:, None, :, :]).reshape(b_, NL, nth)
        JTJ[:, NL:, :NL] = np.swapaxes(JTJ[:, :NL, NL:], 1, 2)
        JTJ[:, NL:, NL:] = G[:, q:, q:] * np.einsum("bpc,brc->bpr", Xth, Xth)
        g = np.empty((b_, NP))
        g[:, :NL] = Fr[:, :q].reshape(b_, NL)
        g[:, NL:] = np.einsum("bpc,bpc->bp", Xth, Fr[:, q:])
        diag = np.diagonal(JTJ, axis1=1, axis2=2).copy()
        # albedos at their bound are held (the trial re-solves them); exponents at a bound whose
        # descent leaves the box are frozen (projected LM)
        frz = np.zeros((b_, NP), dtype=bool)
        frz[:, :NL] = ~(xa.reshape(b_, NL) > 0)
        eth = ea[:, lobe_of[is_eta]]
        ge = g[:, eta_idx]
        frz[:, eta_idx] = ((eth <= lo_e + 1e-12) & (ge > 0)) | ((eth >= hi_e - 1e-12) & (ge < 0))
        g[frz] = 0.0
        # first-order optimality of the projected problem (MINPACK's gtol) on the shape unknowns
        rn = np.sqrt(np.maximum(2 * cfull, 1e-300))
        gcos = np.max(np.abs(g[:, NL:]) / (np.sqrt(np.maximum(diag[:, NL:], 1e-300)) * rn[:, None]), axis=1)
        done_g = gcos <= gtol
        JTJ[frz[:, :, None] | frz[:, None, :]] = 0.0
        dth = diag[:, NL:]
        Dth = np.maximum(dth, 1e-12 * np.max(dth, axis=1, keepdims=True) + 1e-300)
        # undamped albedo block with a 1e-12 ridge (a free but unobservable albedo stays solvable)
        base = JTJ.copy()
        base[:, eye_p] += np.where(frz, 1.0, 0.0)
        base[:, np.arange(NL), np.arange(NL)] += 1e-12 * np.maximum(diag[:, :NL], 1e-300)
        A = base.copy()
        A[:, th_idx, th_idx] += lam[a, None] * Dth
        bad = ~(np.all(np.isfinite(A), axis=(1, 2)) & np.all(np.isfinite(g), axis=1))
        if np.any(bad):
            A[bad] = np.eye(NP)
            g[bad] = 0.0
        delta = -solve_small(A, g)
        dt = delta[:, NL:]
        nC = Ca + dt[:, ~is_eta].reshape(b_, k, 3)
        ne = np.clip(ea + dt[:, is_eta], lo_e, hi_e)
        _, nC = canonicalize(np.zeros((b_, k, 1)), nC, ne, norm, init_dir[a])
        nd, nld, ns = _lobe_parts(P, nC, ne, per_item=True)
        nx, newc, nr = _vp_linear(ns, Ra, Tbuf[:b_], diffuse, cap_q[a])
        ok = np.isfinite(newc) & (newc < cost[a]) & ~bad & np.all(np.isfinite(nx), axis=(1, 2))
        iters[a] += 1
        if np.any(ok):
            o = a[ok]
            if np.all(ok):
                Ld, Lld, Ls = (v.astype(np.float32) for v in (nd, nld, ns))
                sig[o] = _residual_rows(nr, newc, Fbuf[:b_, :nc])
            else:
                Ld[ok], Lld[ok], Ls[ok] = nd[ok], nld[ok], ns[ok]
                rows = np.empty((len(o), nc, M), dtype=np.float32)
                sig[o] = _residual_rows(nr[ok], newc[ok], rows)
                Fbuf[:b_, :nc][ok] = rows
            C[o], eta[o], x[o] = nC[ok], ne[ok], nx[ok]
            dec = cost[o] - newc[ok]
            rel = dec / np.maximum(cfull[ok], 1e-300)
            cost[o] = newc[ok]
            lam[o] = _nielsen_damping(lam[o], g[ok], delta[ok], JTJ[ok], dec)
            nu[o] = 2.0
            th_old = np.concatenate([Ca[ok], ea[ok][:, :, None]], axis=2).reshape(len(o), nth)
            small = np.max(np.abs(dt[ok]) / (np.abs(th_old) + 1e-6), axis=1) < 1e-9
            conv = (rel <= ftol) | small | (cost[o] + offset[o] <= 1e-24 * scale[o] + 1e-300)
            status[o[conv]] = 0
        rej = a[~ok]
        if len(rej):
            # a rejected step at a minimum: the nearly undamped Gauss-Newton step predicts no gain
            # above the rounding level of the cost
            A0 = base[~ok]
            A0[:, th_idx, th_idx] += 1e-9 * Dth[~ok]
            A0[bad[~ok]] = np.eye(NP)
            g0 = g[~ok]
            d0 = -solve_small(A0, g0)
            pred = _model_decrease(g0, d0, JTJ[~ok])
            cr = cfull[~ok]
            floor_c = 1e-6 * cr + 1e-14 * np.sqrt(4 * cr * scale[rej])
            flat = np.isfinite(pred) & (pred <= floor_c) & ~bad[~ok]
            status[rej[flat]] = 0
        lam[rej] *= nu[rej]
        nu[rej] *= 2.0
        status[a[done_g & ~ok]] = 0
        stall = rej[lam[rej] > LAM_MAX]
        status[stall] = np.where(status[stall] == 0, 0, 1)
        act = a[(status[a] == 2) & (lam[a] <= LAM_MAX)]
    rho_d = x[:, 0, :].copy() if diffuse else np.zeros((B, nc))
    rho_s = np.ascontiguousarray(x[:, qd:, :])
    return {"rho_d": rho_d, "rho_s": rho_s, "C": C, "eta": eta, "cost": cost + offset,
            "iterations": iters, "status": status}
