"""FMF (seed eq. 11) of a BTF larger than one worker's memory: its texel-row blocks streamed over Dask workers.

The local FMF (``compress.linear.FMF.encode``) runs ``rsvd_streamed``: a block-Krylov randomized SVD whose
every pass reads X by column blocks (texel rows y0:y1 of every image) and adds, per block b,
``Z_b = X_bᵀ Q − 1(μᵀQ)`` and ``X_b Z_b`` to the pass's products. Those per-block products are all a pass
needs from the data, so here each block is one task on a worker: the worker reads its rows from the
(shared) file and returns ``Z_b`` (cols_b × l, float32), ``X_b Z_b`` (m × l) and the block's row sums and
sum of squares. This process keeps what the local run keeps (Q, the Z blocks, the X Z products — a small
multiple of ``n × l``, never X) and does the same orthogonalisation and the same final Rayleigh–Ritz
step, so the factors are those of the local FMF with the same seed:

* the same schedule as ``FMF.encode`` (its parameters and defaults are read from its signature): the same
  start block (``linear.sample_start``'s fit on a texel-row sample, made here — its sample is bounded in
  size — or the Gaussian block of ``seed``), the same number of passes, the same block ranges
  (``linear.block_ranges``) read the same way (``column_blocks``: an 8-bit table as stored bytes), each
  block's products from the same function (``linear.block_products``), and their float64 sums taken in
  block order whatever order the workers finish in;
* what can differ is only BLAS rounding of the float32 products (another CPU, or smaller blocks where a
  worker's memory asks for them): tests/test_cluster.py bounds the difference of the decodes from that.

Memory per worker: one block (the local FMF's block size, or ``worker memory / 8`` if that is smaller) plus
its products. Float BTFs far from unit range are scaled by the same power of two as the local run (a
first, distributed pass finds the value range and refuses NaN/Inf naming the file).
"""
from __future__ import annotations

import inspect
import os

import numpy as np

from ..errors import BTFError

_OPEN = {}          # per worker process: the opened source of a path (memory-mapped tables: cheap to keep)


def _source(path):
    from ..formats import open_btf
    st = os.stat(path)
    key = (path, st.st_size, st.st_mtime_ns)
    src = _OPEN.get(key)
    if src is None:
        _OPEN.clear()
        src = _OPEN[key] = open_btf(path)
    return src


def _block(path, y0, y1, factor):
    """Texel rows y0:y1 of ``path`` exactly as the local FMF reads them (``column_blocks``: an 8-bit table as
    its stored bytes where that API exists, else float32 columns), scaled by ``factor`` as ``scaled_view``."""
    from . import linear as L
    src = _source(path)
    if factor != 1.0:
        src = src.scaled(factor)
    if "ranges" in inspect.signature(L.column_blocks).parameters:
        return next(iter(L.column_blocks(src, prefetch=False, stored=True, ranges=[(y0, y1)])))[2]
    return src.column_block(y0, y1)


def range_task(path, y0, y1):
    """(min, max) of the linear values of texel rows y0:y1; BTFError naming the file on NaN/Inf."""
    xb = _source(path).column_block(y0, y1)
    if not np.all(np.isfinite(xb)):
        raise BTFError(f"BTF values contain NaN/Inf (texel rows {y0}:{y1})", path)
    return float(xb.min()), float(xb.max())


def _products(xb, q32, muq, sums):
    """``compress.linear.block_products`` (the local loop body), or the same products written out where
    that function does not exist."""
    from . import linear as L
    fn = getattr(L, "block_products", None)
    if fn is not None:
        return fn(xb, q32, muq, sums=sums)
    zb = xb.T @ q32
    if muq is not None:
        zb -= muq
    y = xb @ zb
    if not sums:
        return zb, y, None, None
    return zb, y, xb.sum(axis=1, dtype=np.float64), float(np.einsum("ij,ij->i", xb, xb).sum(dtype=np.float64))


def pass_task(path, y0, y1, factor, q32, muq, first, center):
    """One block's share of a power step (the loop body of ``rsvd_streamed``, one problem).

    Returns ``(Z_b float32 (cols_b, l), X_b Z_b (m, l), Σ_cols Z_b float64 (l,), and on the first pass the
    block's row sums float64 (m,) and its sum of squares, else None, None)``.
    """
    from ..tasks.parallel import single_threaded_blas
    xb = _block(path, y0, y1, factor)
    with single_threaded_blas():
        zb, y2, s, ss = _products(xb, q32, muq if center and not first else None, first)
    return zb, y2, zb.sum(axis=0, dtype=np.float64), s, ss


def block_ranges(btf, max_bytes=None):
    """The texel-row ranges ``column_blocks`` makes for ``max_bytes`` (None: the local FMF's own): [(y0, y1)]."""
    from . import linear as L
    if hasattr(L, "block_ranges"):
        return L.block_ranges(btf, max_bytes, stored=True)
    max_bytes = L.BLOCK_BYTES if max_bytes is None else max_bytes
    m = btf.n_views * btf.n_lights
    per_row = m * btf.width * btf.n_channels * 4
    step = max(1, min(btf.height, max_bytes // max(per_row, 1)))
    return [(y0, min(btf.height, y0 + step)) for y0 in range(0, btf.height, step)]


def _gather_in_order(client, futures):
    """Results of ``futures`` in their order, each released once fetched (workers keep the rest)."""
    for f in futures:
        try:
            r = f.result()
        finally:
            f.release()
        yield r


def _orth(a):
    q, _ = np.linalg.qr(a)
    return q


def rsvd_distributed(client, path, factor, ranges, m, n_cols, rank, center=True, oversample=10, power_iters=4,
                     seed=0, start=None):
    """``rsvd_streamed`` for one problem whose column blocks are the texel-row ``ranges`` of ``path``,
    each block's products computed on a worker. ``start``: a row-side start block ``(m, l)`` (default
    Gaussian from ``seed``). Same return dict as ``rsvd_streamed``."""
    from .linear import KRYLOV_ABS_TOL, KRYLOV_TOL
    width_c = None
    passes = max(1, int(power_iters))
    rng = np.random.default_rng(seed)
    if start is not None:
        Q = _orth(np.asarray(start, dtype=np.float64))
    else:
        l0 = max(1, min(int(rank) + int(oversample), m, int(n_cols)))
        Q = _orth(rng.standard_normal((m, l0)))
    Qall = Q.copy()
    Zs, XZs = [], []
    s = np.zeros(m)
    ss = 0.0
    mean = np.zeros(m)
    have_mean = False
    cols_of = []
    for y0, y1 in ranges:
        if width_c is None:
            width_c = n_cols // max(ranges[-1][1], 1)
        cols_of.append(slice(y0 * width_c, y1 * width_c))
    for it in range(passes):
        first = not have_mean
        q32 = Q.astype(np.float32)
        muq = (mean @ Q).astype(np.float32)
        [q_f, mu_f] = client.scatter([q32, muq], broadcast=True)
        futures = [client.submit(pass_task, path, y0, y1, factor, q_f, mu_f, first, center, pure=False)
                   for y0, y1 in ranges]
        Z = np.empty((n_cols, Q.shape[1]), dtype=np.float32)
        Y2 = np.zeros((m, Q.shape[1]))
        zsum = np.zeros(Q.shape[1])
        for cols, (zb, y2, zs, sb, ssb) in zip(cols_of, _gather_in_order(client, futures)):
            Z[cols] = zb
            Y2 += y2
            zsum += zs
            if first:
                s += sb
                ss += ssb
        del q_f, mu_f
        if first and center:
            mean = s / max(n_cols, 1)
            Z -= (Q.T @ mean).astype(np.float32)
        Y2 -= np.outer(mean, zsum)
        Zs.append(Z)
        XZs.append(Y2)
        have_mean = True
        room = m - Qall.shape[1]
        if room <= 0:
            break                       # the Krylov space already is the whole column space
        if it < passes - 1:
            y = Y2
            for _ in range(2):
                y = _orth(y - Qall @ (Qall.T @ y))
            Q = y[:, :room]
            Qall = np.concatenate([Qall, Q], axis=1)
    return _rayleigh_ritz(Zs, XZs, Qall, mean, ss, n_cols, rank, m, center, KRYLOV_TOL, KRYLOV_ABS_TOL)


def _rayleigh_ritz(Zs, XZs, Qall, mean, total, n_cols, rank, m, center, rel_tol, abs_tol):
    """The best rank-k approximation with rows in span(Z_1 … Z_q) (the last step of ``rsvd_streamed``,
    same tolerances: directions below ``rel_tol`` of the largest, or ``abs_tol`` ‖X‖, are rounding)."""
    centered_ss = max(0.0, total - n_cols * float(mean @ mean)) if center else total
    k = min(int(rank), m, int(n_cols))
    zall = np.concatenate(Zs, axis=1)
    xz = np.concatenate(XZs, axis=1)
    gram = np.zeros((zall.shape[1],) * 2)
    for c0 in range(0, len(zall), 65536):
        zc = zall[c0:c0 + 65536].astype(np.float64)
        gram += zc.T @ zc
    w, vz = np.linalg.eigh(gram)
    order = np.argsort(w)[::-1]
    sr = np.sqrt(np.maximum(w[order], 0.0))
    vrt = vz[:, order].T
    floor = max(sr[0] * rel_tol if sr.size else 0.0, abs_tol * float(np.sqrt(max(total, 0.0))))
    keep = sr > floor if floor > 0 else np.zeros(sr.shape, bool)
    r = int(keep.sum())
    if not np.any(sr > 0):
        h, g, sv = np.zeros((m, 0)), np.zeros((n_cols, 0), dtype=np.float32), np.zeros(0)
    elif r >= k:
        A = (xz @ vrt[keep].T) / sr[keep]
        U, S, Wt = np.linalg.svd(A, full_matrices=False)
        h = U[:, :k]
        proj = (vrt[keep].T / sr[keep]) @ (Wt[:k].T * S[:k])
        g = np.empty((len(zall), k), dtype=np.float32)
        for c0 in range(0, len(zall), 65536):
            g[c0:c0 + 65536] = zall[c0:c0 + 65536].astype(np.float64) @ proj
        sv = S[:k]
    else:
        qa = Qall[:, :zall.shape[1]]
        k = min(k, int((sr > 0).sum()))
        vk = vrt[:k].T
        h = qa @ vk
        g = np.empty((len(zall), k), dtype=np.float32)
        for c0 in range(0, len(zall), 65536):
            g[c0:c0 + 65536] = zall[c0:c0 + 65536].astype(np.float64) @ vk
        sv = sr[:k]
    resid = max(0.0, centered_ss - float((sv ** 2).sum()))
    return {"h": h, "g": g, "mean": mean, "sv": sv, "resid_ss": resid, "total_ss": total,
            "centered_ss": centered_ss}


def _gain(client, path, btf, ranges):
    """``linear.scaled_view``'s power-of-two gain from a distributed range pass (1 for integer storage)."""
    if np.dtype(btf.dtype).kind != "f":
        return 1.0
    futures = [client.submit(range_task, path, y0, y1, pure=False) for y0, y1 in ranges]
    lo, hi = np.inf, -np.inf
    for a, b in _gather_in_order(client, futures):
        lo, hi = min(lo, a), max(hi, b)
    a = max(abs(lo), abs(hi))
    if a == 0 or 2.0 ** -8 <= a <= 2.0 ** 8:
        return 1.0
    return float(2.0 ** np.round(np.log2(a)))


def _fmf_defaults():
    """FMF.encode's parameters and defaults (this module follows whatever schedule the local FMF has)."""
    from . import linear as L
    sig = inspect.signature(L.FMF.encode).parameters
    return {k: v.default for k, v in sig.items() if k not in ("cls", "btf")}


def encode_fmf_distributed(client, path, block_bytes=None, **params):
    """``encode(open_btf(path), "fmf", **params)`` with the data passes on the workers of ``client``.

    ``params``: those of ``FMF.encode`` (same defaults and the same schedule: start block, passes);
    ``block_bytes``: texel-row block size (default ``min(the local block size, smallest worker memory / 8)``).
    The file must be readable by the workers under the same path. Returns the Compressed FMF with
    ``encode_s`` and the measured ``info_`` figures (the decode measured against the file here, streamed,
    as ``encode`` does).
    """
    import time

    from ..tasks.cluster import worker_memory
    from . import linear as L
    from . import quant as qz
    from .measure import measure
    from ..formats import open_btf
    path = os.path.abspath(path)
    p = _fmf_defaults()
    extra = sorted(set(params) - set(p))
    if extra:
        raise BTFError(f"method 'fmf' takes no parameter {', '.join(extra)}; it takes: {', '.join(p)}", path)
    p.update(params)
    btf = open_btf(path)
    center = bool(p["center"])
    mode = qz.check_mode(p["quant"])
    start = p["start"]
    m, n = btf.n_views * btf.n_lights, btf.n_texels * btf.n_channels
    # the local FMF's schedule (rank, sketch width, passes, start block): one definition in linear.py
    c, cap, l, kw = L.fmf_schedule(btf, p["components"], p["oversample"], p["power_iters"], p["seed"], start, path)
    if block_bytes is not None:
        ranges = block_ranges(btf, int(block_bytes))
    else:
        # the local FMF's blocks, or smaller ones where a worker has less than 8 of them in memory
        ranges = block_ranges(btf)
        mem = worker_memory(client)
        if mem is not None:
            small = block_ranges(btf, max(1, mem // 8))
            ranges = small if len(small) > len(ranges) else ranges
    t0 = time.perf_counter()
    gain = _gain(client, path, btf, ranges)
    scaled = btf if gain == 1.0 else btf.scaled(1.0 / gain)
    # the start block as the local FMF makes it: fitted here on a texel-row sample of bounded size
    q0, kw = L.fmf_start(scaled, l, center, kw, start, p["power_iters"])
    res = rsvd_distributed(client, path, 1.0 / gain, ranges, m, n, cap, center=center, start=q0, **kw)
    h, g = L._with_mean(res, n, center)
    g = g * gain
    info = L._fit_info(res, m * n, gain)
    info["streamed_blocks"] = len(ranges)
    info["start"] = "sample" if q0 is not None else "random"
    if cap < c:
        info["components_capped"] = c
    out_params = {"components": c, "center": center, "quant": mode, **kw, "start": start}
    comp = L._quant_report(L.FMF, btf, out_params, info, lambda md: L._pack({}, "", h, g, md), mode)
    comp.encode_s = time.perf_counter() - t0
    exact = comp.__dict__.pop("_exact", None)
    figures = measure(comp, btf, exact=exact)
    if figures.pop("quant_dominates"):
        raise BTFError(f"fmf with quant={mode}: the quantization would dominate the error (it adds a relative "
                       f"RMSE of {figures['quant_rel']:.3g}, the fit itself {figures['fit_rel']:.3g}); choose a "
                       "wider storage", path)
    comp.info_.update(figures)
    return comp
