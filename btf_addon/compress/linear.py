"""Linear-basis BTF compression (seed §3.2): FMF, DFMF, PVMF, PCMF, tensor, raw.

Matrix layout
-------------
The BTF matrix X has one **row per measured (view, light) pair**
(``r = view * n_lights + light``) and one **column per texel and colour
channel** (``col = (y * W + x) * C + c``, row 0 = top). Its columns are the
per-texel, per-channel ABRDFs ``B_x`` of eq. 11, so:

* angular factors ``h_j(v, l)`` are grey (shared by the channels);
* spatial factors ``g_j(x)`` are per-texel RGB.

That is the colour-in-column choice: one basis serves all three channels
and colour costs three spatial coefficients per factor (the spatial maps are
RGB textures), which keeps the angular tables — the part a renderer
interpolates — small.

PCA (``center=True``, the seed's definition) subtracts the mean ABRDF
``μ(v, l)`` over all columns; it is stored as factor 0 with spatial factor 1,
so the decode formula is one dot product for every method.

Streaming
---------
The randomized SVD (Halko, Martinsson & Tropp 2011) never holds a float copy
of the BTF: it reads X in **column blocks** (texel rows y0:y1 of every image,
each block ``(n_pairs, rows·W·C)``), because with column blocks one pass can
do a whole power step ``Y = X (Xᵀ Q)``: the block's ``Z_b = X_bᵀ Q`` is final
as soon as it is computed, so ``X_b Z_b`` can be added at once. Row blocks
(``iter_row_blocks``) would need one pass for ``Xᵀ Q`` and another for
``X Z``. The blocks ``Z_i`` of all passes are kept (cols × l each, small) and
the result is the best rank-c approximation of X with rows in
``span(Z_1 … Z_q)`` (block Krylov): no extra pass for ``B = Qᵀ X``. A run
with ``power_iters = q`` reads the data q times.

FMF starts the iteration from ``sample_start``: the leading left singular
vectors of 1/16 of the texel rows (held in memory as stored), which makes 3
passes reach what a Gaussian start needs 4 for and sklearn's randomized SVD
16 (docs/performance.md, "FMF against randomized SVD"). An 8-bit table is
streamed as stored bytes (``column_blocks(stored=True)``, ``StoredBlock``)
and converted to float32 one tile at a time inside the products: no float
copy of the BTF is made. Results depend on the BLAS thread count only by
rounding (each product's relative error ≤ γ_N = N·2⁻²⁴, N its inner length;
tests/test_compress_linear.py bounds the decode difference with Davis–Kahan).
"""
from __future__ import annotations


import numpy as np

from ..tasks import progress
from ..errors import BTFError, check_alloc
from ..fileio.imageio import SRGB8_LUT
from . import checkpoint
from . import quant as qz
from .base import Compressed, register_method

BLOCK_BYTES = 512 << 20
STORED_BLOCK_BYTES = 256 << 20   # stored (8-bit) bytes of a block read for the fused conversion
# float32 columns of a stored block converted at a time: both products of a tile are big GEMMs (≈ 2500
# columns at 81 × 81 directions); measured at 128², CPU s of FMF rank 32: 2 MB 13.9, 8 MB 11.2, 32 MB 8.7,
# 64 MB 8.5, 128 MB 8.7 (min of 2, shared 2-core EPYC)
TILE_BYTES = 64 << 20
TILE_THREADS_MAX = 8              # threads that convert and multiply the tiles of a stored block
SAMPLE_FRACTION = 16             # sample_start fits its basis on 1/16 of the texel rows …
SAMPLE_BANDS = 4                 # … in 4 evenly spaced bands (each band costs one read per image)
SAMPLE_PASSES = 3                # block-Krylov passes over the (in-memory) sample
SAMPLE_MAX_BYTES = 256 << 20     # at most this much of the sample is held (stored bytes)
KRYLOV_TOL = 1e-3   # row-space Rayleigh–Ritz keeps directions above this (float32 X Z; see rsvd_streamed)
# … and above this fraction of ‖X‖_F (uncentred): X Z is summed in float32 next to the mean, so its rounding
# scales with ‖X‖, not with the centred spectrum; a direction this weak is noise once divided by its σ
KRYLOV_ABS_TOL = 1e-4


# ---------------------------------------------------------------------------
# parameter checks shared by the method modules
# ---------------------------------------------------------------------------

def int_param(name, value, lo=1, hi=None, path=None):
    """An integer parameter in [lo, hi], or a BTFError naming it."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise BTFError(f"{name} must be an integer, got {value!r}", path)
    value = int(value)
    if value < lo or (hi is not None and value > hi):
        rng = f"{lo}..{hi}" if hi is not None else f"≥ {lo}"
        raise BTFError(f"{name} = {value} is out of range ({rng})", path)
    return value


def float_param(name, value, lo=None, hi=None, path=None):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise BTFError(f"{name} must be a number, got {value!r}", path) from None
    if not np.isfinite(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
        raise BTFError(f"{name} = {value!r} is out of range", path)
    return v


def base_kwargs(btf, params, info):
    return dict(views=btf.views, lights=btf.lights, width=btf.width, height=btf.height,
                channels=btf.channels, cosine_included=btf.cosine_included, params=params, info=info)


def texel_index(comp, texels):
    """Flat texel indices (T,) int64 (all for None), range-checked."""
    if texels is None:
        return None
    t = np.asarray(texels, dtype=np.int64).ravel()
    if t.size and (t.min() < 0 or t.max() >= comp.n_texels):
        raise BTFError(f"texel index out of range 0..{comp.n_texels - 1}")
    return t


def column_index(texels, n_channels):
    """Matrix columns ``(T·C,)`` of flat texels."""
    return (texels[:, None] * n_channels + np.arange(n_channels)).ravel()


def pair_rows(comp, iv, il):
    iv = np.asarray(iv, dtype=np.int64).ravel()
    il = np.asarray(il, dtype=np.int64).ravel()
    nv, nl = len(comp.views), len(comp.lights)
    if iv.shape != il.shape:
        raise BTFError("decode_measured needs as many view as light indices")
    if iv.size and (iv.min() < 0 or iv.max() >= nv or il.min() < 0 or il.max() >= nl):
        raise BTFError("measured view/light index out of range")
    return iv, il, iv * nl + il


def _read_block(btf, y0, y1):
    # any BTF source: a measured table copies its stored block (8-bit through a table lookup), a
    # model (compressed container, Bonn DFMF/FMF/PVF file) decodes just these texel rows
    return btf.column_block(y0, y1)


class StoredBlock:
    """Columns of X as stored (8-bit) with the table that makes them linear: ``X_b = lut[raw]``.

    The float32 block is never formed: ``tiles`` converts ``TILE_BYTES`` of
    columns at a time into one reused buffer, which both products of the
    pass read before the next tile overwrites it (the uint8 → float
    conversion fused with the first product: one float tile alive, never a
    float copy of the BTF). ``np.asarray(block)`` converts it all (for callers that need a
    float array). The values equal those of ``BTF.column_block`` bit for bit
    (the same ``cv2.LUT`` table).
    """

    __slots__ = ("raw", "lut")

    def __init__(self, raw, lut):
        self.raw, self.lut = raw, lut       # (m, nb) uint8 C-contiguous, (1, 256) float32

    @property
    def shape(self):
        return self.raw.shape

    def __array__(self, dtype=None, copy=None):
        import cv2
        out = cv2.LUT(self.raw, self.lut)
        return out if dtype is None else out.astype(dtype, copy=False)

    def tile_ranges(self, max_bytes=None):
        """The column ranges ``[(c0, c1)]`` of ``tiles``."""
        m, nb = self.raw.shape
        tc = max(1, min(nb, (TILE_BYTES if max_bytes is None else max_bytes) // max(4 * m, 1)))
        return [(c0, min(nb, c0 + tc)) for c0 in range(0, nb, tc)]

    def tiles(self, max_bytes=None):
        """Yield ``(c0, c1, T)``: float32 ``(m, c1-c0)`` columns c0:c1; ``T`` is reused, valid until the next."""
        import cv2
        m, nb = self.raw.shape
        tc = max(1, min(nb, (TILE_BYTES if max_bytes is None else max_bytes) // max(4 * m, 1)))
        buf = np.empty((m, tc), dtype=np.float32)
        for c0 in range(0, nb, tc):
            c1 = min(nb, c0 + tc)
            t = buf if c1 - c0 == tc else np.empty((m, c1 - c0), dtype=np.float32)
            # cv2 reads the strided columns of the block directly (rows are contiguous)
            cv2.LUT(self.raw[:, c0:c1], self.lut, dst=t)
            yield c0, c1, t


def _stored_lut(btf):
    """The 8-bit table of a measured uint8 table (``BTF``), or None for any other source."""
    from ..data.btf import BTF
    if isinstance(btf, BTF) and btf.data.dtype == np.uint8 and hasattr(btf, "_lut8"):
        return btf._lut8()
    return None


def _read_stored(btf, lut, y0, y1):
    raw = btf._pread_rows(y0, y1)
    if raw is None:
        from ..data.btf import release_pages
        raw = np.ascontiguousarray(btf.data[:, :, y0:y1]).reshape(btf.n_pairs, -1)
        release_pages(btf.data)
    return StoredBlock(raw, lut)


def block_ranges(btf, max_bytes=None, stored=False):
    """The texel-row ranges ``[(y0, y1)]`` of ``column_blocks`` (``max_bytes`` of float32 per block, or of
    stored bytes with ``stored`` on an 8-bit table)."""
    m = btf.n_views * btf.n_lights
    item = 1 if stored and _stored_lut(btf) is not None else 4
    per_row = m * btf.width * btf.n_channels * item
    if max_bytes is None:
        max_bytes = STORED_BLOCK_BYTES if item == 1 else BLOCK_BYTES
    step = max(1, min(btf.height, max_bytes // max(per_row, 1)))
    return [(y0, min(btf.height, y0 + step)) for y0 in range(0, btf.height, step)]


def column_blocks(btf, max_bytes=None, prefetch=True, *, stored=False, ranges=None):
    """Yield ``(y0, y1, X_b)`` with ``X_b`` the float32 columns of texel rows y0:y1, ``(n_pairs, rows·W·C)``.

    With ``prefetch`` the next block is read and converted in a helper
    thread while the caller works on the current one: the strided copy and
    the table lookup release the GIL and are mostly single-threaded, so they
    overlap with the caller's (multi-threaded) matrix products. Two blocks
    are alive at a time. ``X_b`` may be a read-only view of the data: never
    modify it in place.

    ``stored=True``: an 8-bit measured table yields ``StoredBlock``s instead
    (the stored bytes, ``max_bytes`` of them, default ``STORED_BLOCK_BYTES``;
    no float copy), any other source float32 blocks as before; consumers
    that take both are ``rsvd_streamed`` and ``block_products``.
    ``ranges``: explicit texel-row ranges (default: ``block_ranges``).
    """
    lut = _stored_lut(btf) if stored else None
    if ranges is None:
        ranges = block_ranges(btf, max_bytes, stored=lut is not None)
    if lut is not None:
        def read(a, b):
            return _read_stored(btf, lut, a, b)
    else:
        def read(a, b):
            return _read_block(btf, a, b)
    bar = progress.pass_progress(len(ranges))        # None unless a caller asked for progress lines
    if not prefetch or len(ranges) < 2:
        for y0, y1 in ranges:
            yield y0, y1, read(y0, y1)
            if bar:
                bar.advance()
        return
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(max_workers=1) as ex:
        nxt = ex.submit(read, *ranges[0])
        for i, (y0, y1) in enumerate(ranges):
            cur = nxt.result()
            if i + 1 < len(ranges):
                nxt = ex.submit(read, *ranges[i + 1])
            yield y0, y1, cur
            if bar:
                bar.advance()


# ---------------------------------------------------------------------------
# streamed randomized SVD
# ---------------------------------------------------------------------------

def _orth(a):
    q, _ = np.linalg.qr(a)
    return q


def block_products(xb, q32, muq=None, sums=False):
    """One column block's share of a power step: ``Z_b = X_bᵀ Q − 1 muqᵀ`` and ``X_b Z_b``.

    ``xb`` float32 ``(m, nb)`` or a ``StoredBlock`` (converted tile by tile,
    each tile used by both products before the next is converted); ``q32`` float32
    ``(m, l)``; ``muq`` float32 ``(l,)`` or None. Returns ``(Z_b float32
    (nb, l), X_b Z_b float64 (m, l), row sums float64 (m,) or None, sum of
    squares float or None)`` (the sums with ``sums``).
    """
    m, nb = xb.shape
    l = q32.shape[1]
    if not isinstance(xb, StoredBlock):
        zb = xb.T @ q32
        if muq is not None:
            zb -= muq
        y = (xb @ zb).astype(np.float64)
        if not sums:
            return zb, y, None, None
        return (zb, y, xb.sum(axis=1, dtype=np.float64),
                float(np.einsum("ij,ij->i", xb, xb).sum(dtype=np.float64)))
    zb = np.empty((nb, l), dtype=np.float32)
    y = np.zeros((m, l))
    rs = np.zeros(m) if sums else None
    ss = 0.0
    nt = _tile_threads()
    ranges = xb.tile_ranges()
    import threading
    local = threading.local()

    def tile(c0, c1):
        # one tile, start to end in this thread with a one-thread BLAS: convert, both products, sums;
        # each thread reuses its tile buffer (a fresh 64 MB array would be page-faulted in every time)
        import cv2
        buf = getattr(local, "buf", None)
        if buf is None or buf.shape[1] < c1 - c0:
            buf = local.buf = np.empty((m, ranges[0][1] - ranges[0][0]), dtype=np.float32)
        t = buf if buf.shape[1] == c1 - c0 else np.empty((m, c1 - c0), dtype=np.float32)
        cv2.LUT(xb.raw[:, c0:c1], xb.lut, dst=t)
        zt = zb[c0:c1]
        np.matmul(t.T, q32, out=zt)
        if muq is not None:
            zt -= muq
        prod = t @ zt
        if not sums:
            return prod, None, None
        # float32 sums of ≤ one tile's columns (pairwise), accumulated in float64 across tiles
        return prod, t.sum(axis=1), float(np.einsum("ij,ij->i", t, t).sum(dtype=np.float64))
    if nt <= 1 or len(ranges) < 2:
        results = (tile(c0, c1) for c0, c1 in ranges)
        for prod, r1, s1 in results:
            y += prod
            if sums:
                rs += r1
                ss += s1
        return zb, y, rs, (ss if sums else None)
    # Tiles in ``nt`` threads, each with a one-thread BLAS (the conversion of one tile overlaps the
    # products of another; no BLAS thread spins while a table lookup runs), the tile results summed in
    # tile order: the same values for any thread count and schedule.
    from concurrent.futures import ThreadPoolExecutor

    from ..tasks.parallel import single_threaded_blas
    import cv2
    cv_threads = cv2.getNumThreads()
    try:
        cv2.setNumThreads(1)
        with single_threaded_blas(), ThreadPoolExecutor(max_workers=nt) as ex:
            for prod, r1, s1 in ex.map(lambda r: tile(*r), ranges):
                y += prod
                if sums:
                    rs += r1
                    ss += s1
    finally:
        cv2.setNumThreads(cv_threads)
    return zb, y, rs, (ss if sums else None)


def _tile_threads():
    """Threads for the tiles of a stored block: as many as the BLAS would use (its thread count stands
    for what the user or the environment allows: ``OPENBLAS_NUM_THREADS=1`` gives one); 1 without
    threadpoolctl, which is pinned."""
    try:
        from threadpoolctl import threadpool_info
    except ImportError:           # pragma: no cover
        return 1
    n = [d.get("num_threads") or 1 for d in threadpool_info() if d.get("user_api") == "blas"]
    return max(1, min(max(n, default=1), TILE_THREADS_MAX))


def rsvd_streamed(blocks, m, n_cols, ranks, center=True, oversample=10, power_iters=4, seed=0, omega=None,
                  start=None):
    """Randomized block-Krylov truncated SVD of matrices sharing their rows, streamed by column blocks.

    Every pass over the data is one power step ``Y = X_c (X_cᵀ Q)``
    (Halko, Martinsson & Tropp 2011, with QR re-orthonormalization); the
    start block Q_0 is random on the (short) row side, so even the first
    pass is a power step. Each new Q_i is orthogonalized against all earlier
    ones, and the result is the best rank-k approximation whose rows lie in
    the row-space Krylov space ``span(Z_1 … Z_q)``, ``Z_i = X_cᵀ Q_{i-1}``
    (block Krylov, Musco & Musco 2015): its ``X_c Z_i`` are the ``Y`` that the
    passes computed anyway, so no extra pass is needed for the final
    projection.

    Parameters
    ----------
    blocks : callable
        ``blocks()`` returns a fresh iterable of ``(p, cols, X_b)``: problem
        index, column indices (int array or slice into that problem's
        columns), float32 block ``(m, nb)``. It is called once per pass.
    m : int
        Rows (shared by all problems).
    n_cols, ranks : lists of int, one per problem
    center : bool
        Subtract the mean column (PCA) implicitly (never forms X - μ1ᵀ).
    oversample : int
        Extra columns of each block (l = rank + oversample).
    power_iters : int
        Passes over the data (≥ 1); with ``omega`` one more (the sketch X Ω).
    omega : list of float32 ``(n_p, l)`` or None
        Column-side start matrices (e.g. a previous basis); default: a random
        row-side start.
    start : list of ``(m, l_p)`` or None
        Row-side start blocks (e.g. ``sample_start``'s basis of a column
        sample), orthonormalized here; default: Gaussian (``seed``).
        ``X_b`` may also be a ``StoredBlock`` (8-bit, converted per tile).

    Returns
    -------
    list of dicts, one per problem: ``h`` float64 ``(m, k)`` orthonormal,
    ``g`` float32 ``(n_p, k)`` (singular values folded in), ``mean``
    float64 ``(m,)`` (zeros without centring), ``sv`` ``(k,)``,
    ``resid_ss`` and ``total_ss`` (sums of squares: of the error and of X).
    """
    P = len(n_cols)
    q_start, start = start, None
    passes = max(1, int(power_iters))
    rng = np.random.default_rng(seed)
    s = [np.zeros(m) for _ in range(P)]
    ss = np.zeros(P)
    mean = [np.zeros(m) for _ in range(P)]
    have_mean = False
    sketched = omega is not None
    if sketched:
        # sketch pass: Y = X_c Ω, with the column sums it also yields the mean
        Y = [np.zeros((m, o.shape[1])) for o in omega]
        osum = [np.zeros(o.shape[1]) for o in omega]
        for p, cols, xb in blocks():
            xb = np.asarray(xb)
            o = omega[p][cols]
            Y[p] += xb @ o
            s[p] += xb.sum(axis=1, dtype=np.float64)
            ss[p] += float(np.einsum("ij,ij->i", xb, xb).sum(dtype=np.float64))
            osum[p] += o.sum(axis=0, dtype=np.float64)
        for p in range(P):
            if center:
                mean[p] = s[p] / max(n_cols[p], 1)
                Y[p] -= np.outer(mean[p], osum[p])
        have_mean = True
        Q = [_orth(y) for y in Y]
        del omega, Y
    elif q_start is not None:
        Q = [_orth(np.asarray(q, dtype=np.float64)) for q in q_start]
    else:
        ls = [max(1, min(int(ranks[p]) + int(oversample), m, int(n_cols[p]))) for p in range(P)]
        Q = [_orth(rng.standard_normal((m, ls[p]))) for p in range(P)]
    Qall = [q.copy() for q in Q]
    Zs = [[] for _ in range(P)]
    XZs = [[] for _ in range(P)]
    done = [False] * P
    start = 0
    # inside checkpoint.resumable the state after each pass is saved, and a rerun continues from it
    tag = [m, list(map(int, n_cols)), list(map(int, ranks)), bool(center), int(oversample), passes, int(seed)]
    if q_start is not None:
        tag.append([list(map(int, np.shape(q))) for q in q_start])
    slot = checkpoint.next_slot(tag) if not sketched else None
    saved = slot.load() if slot else None
    if saved is not None:
        last, Q, Qall, Zs, XZs, s, ss, mean, have_mean, done = checkpoint.unpack_state(saved)
        start = last + 1
    for it in range(start, passes):
        first = not have_mean
        Z = [np.empty((n_cols[p], Q[p].shape[1]), dtype=np.float32) for p in range(P)]
        q32 = [q.astype(np.float32) for q in Q]
        muq = [(mean[p] @ Q[p]).astype(np.float32) for p in range(P)]
        Y2 = [np.zeros((m, Q[p].shape[1])) for p in range(P)]
        zsum = [np.zeros(Q[p].shape[1]) for p in range(P)]
        for p, cols, xb in blocks():
            if done[p] and not first:
                continue
            zb, yb, rs, sq = block_products(xb, q32[p], muq[p] if center and not first else None, sums=first)
            Z[p][cols] = zb
            Y2[p] += yb
            zsum[p] += zb.sum(axis=0, dtype=np.float64)
            if first:
                s[p] += rs
                ss[p] += sq
        for p in range(P):
            if first and center:
                # the mean is known only now: X_cᵀQ = XᵀQ − 1 (Qᵀμ)ᵀ, and X_c Z_c = X Z − μ (1ᵀZ)
                mean[p] = s[p] / max(n_cols[p], 1)
                Z[p] -= (Q[p].T @ mean[p]).astype(np.float32)
            if done[p] and not first:
                continue
            Y2[p] -= np.outer(mean[p], zsum[p])
            Zs[p].append(Z[p])
            XZs[p].append(Y2[p])
            room = m - Qall[p].shape[1]
            if room <= 0:
                done[p] = True      # the Krylov space already is the whole column space
            elif it < passes - 1:
                # orthogonalize against every earlier block; project again after the QR because
                # a rank-deficient y (exhausted Krylov space) gets noise columns from the QR
                y = Y2[p]
                for _ in range(2):
                    y = _orth(y - Qall[p] @ (Qall[p].T @ y))
                Q[p] = y[:, :room]
                Qall[p] = np.concatenate([Qall[p], Q[p]], axis=1)
        have_mean = True
        del Z
        if slot and it < passes - 1:
            slot.save(checkpoint.pack_state(it, Q, Qall, Zs, XZs, s, ss, mean, have_mean, done))
    out = []
    for p in range(P):
        total = ss[p]
        centered_ss = max(0.0, total - n_cols[p] * float(mean[p] @ mean[p])) if center else total
        k = min(int(ranks[p]), m, int(n_cols[p]))
        zall = np.concatenate(Zs[p], axis=1)
        xz = np.concatenate(XZs[p], axis=1)
        Zs[p] = XZs[p] = None
        # Z = U_z Σ V_zᵀ from the float64 Gram ZᵀZ (summed in chunks): a QR of the tall n × L
        # matrix would cost as much and need two float64 copies of it. The Gram squares the
        # condition, but only directions above KRYLOV_TOL (1e-6 in the Gram) are used.
        gram = np.zeros((zall.shape[1],) * 2)
        for c0 in range(0, len(zall), 65536):
            zc = zall[c0:c0 + 65536].astype(np.float64)
            gram += zc.T @ zc
        w, vz = np.linalg.eigh(gram)
        order = np.argsort(w)[::-1]
        sr = np.sqrt(np.maximum(w[order], 0.0))
        vrt = vz[:, order].T
        # a relative tolerance alone keeps rounding noise when X_c is (numerically) rank-deficient: the
        # largest "direction" of a constant BTF's centred matrix is itself noise, and dividing X Z by its σ
        # turns the noise into a spare factor of the data's own size (constant 0.3 decoded as 0.2526)
        floor = max(sr[0] * KRYLOV_TOL if sr.size else 0.0, KRYLOV_ABS_TOL * float(np.sqrt(max(total, 0.0))))
        keep = sr > floor if floor > 0 else np.zeros(sr.shape, bool)
        r = int(keep.sum())

        def zbasis(mat):
            """U_z[:, keep] @ mat, chunked: U_z = Z V_z Σ⁻¹ (float64)."""
            proj = (vrt[keep].T / sr[keep]) @ mat
            out = np.empty((len(zall), mat.shape[1]))
            for c0 in range(0, len(zall), 65536):
                out[c0:c0 + 65536] = zall[c0:c0 + 65536].astype(np.float64) @ proj
            return out
        if not np.any(sr > 0):
            # X (centred) is zero: nothing beyond the mean to represent
            h = np.zeros((m, 0))
            g = np.zeros((n_cols[p], 0), dtype=np.float32)
            sv = np.zeros(0)
        elif r >= k:
            # row-space Rayleigh–Ritz: X_c Zb with Zb an orthonormal basis of span(Z_1 … Z_q); X Z came
            # from float32 products, so directions of Z below KRYLOV_TOL would amplify rounding
            A = (xz @ vrt[keep].T) / sr[keep]
            U, S, Wt = np.linalg.svd(A, full_matrices=False)
            h = U[:, :k]
            g = zbasis(Wt[:k].T * S[:k]).astype(np.float32)
            sv = S[:k]
        else:
            # fast-decaying spectrum: project on the column Krylov space instead, B = Q_allᵀ X_c = Z_allᵀ
            # = V_z Σ U_zᵀ (kept directions), whose SVD is immediate
            # (no division by Σ here, so every direction can be used: h = Q_all V_z, g = Z V_z)
            qa = Qall[p][:, :zall.shape[1]]
            k = min(k, int((sr > 0).sum()))
            vk = vrt[:k].T
            h = qa @ vk
            g = np.empty((len(zall), k), dtype=np.float32)
            for c0 in range(0, len(zall), 65536):
                g[c0:c0 + 65536] = zall[c0:c0 + 65536].astype(np.float64) @ vk
            sv = sr[:k]
        resid = max(0.0, centered_ss - float((sv ** 2).sum()))
        out.append({"h": h, "g": g, "mean": mean[p], "sv": sv, "resid_ss": resid, "total_ss": total,
                    "centered_ss": centered_ss})
    return out


def sample_ranges(height, fraction=None, bands=None):
    """Texel-row ranges ``[(y0, y1)]`` of the start sample: ``bands`` evenly spaced bands of about
    ``height / fraction`` rows in all (spread over the texture, so its texels are a fair sample)."""
    fraction = SAMPLE_FRACTION if fraction is None else fraction
    bands = SAMPLE_BANDS if bands is None else bands
    total = max(1, int(height) // int(fraction))
    nb = max(1, min(int(bands), total))
    out = []
    for i in range(nb):
        rows = total // nb + (1 if i < total % nb else 0)
        y0 = int((i + 0.5) * height / nb - rows / 2)
        y0 = min(max(0, y0), height - rows)
        out.append((y0, y0 + rows))
    return out


def sample_start(btf, width, center=True, seed=0, passes=None, fraction=None):
    """A row-side start block for ``rsvd_streamed``: the top ``width`` left singular vectors of a texel-row sample.

    The angular factors are shared by all texels, so the leading left singular
    subspace of a spread-out sample of texel rows (``sample_ranges``: 1/16 of
    the rows in 8 bands, the stored bytes held in memory) is close to that of
    the whole X. Fitting it costs ``passes`` products over 1/16 of the data,
    and a power iteration started from it converges in fewer full passes than
    one started from a Gaussian block (measured: docs/performance.md, "FMF
    against randomized SVD"). Returns float64 ``(m, width)`` orthonormal, or
    None when the sample would have fewer than 4·width columns or more than
    half of them (small BTFs: the Gaussian start then costs little).
    """
    m = btf.n_views * btf.n_lights
    wc = btf.width * btf.n_channels
    n = btf.height * wc
    width = int(min(width, m))
    fraction = SAMPLE_FRACTION if fraction is None else fraction
    lut = _stored_lut(btf)
    per_row = m * wc * (1 if lut is not None else 4)
    # a sample larger than SAMPLE_MAX_BYTES takes fewer rows (a UBO2014-size BTF: 1/16 is 0.7 GB)
    fraction = max(fraction, -(-btf.height * per_row // SAMPLE_MAX_BYTES))
    ranges = sample_ranges(btf.height, fraction)
    n_s = sum(b - a for a, b in ranges) * wc
    if width < 1 or n_s < 4 * width or 2 * n_s > n:
        return None
    blocks, off = [], 0
    for y0, y1 in ranges:
        xb = _read_stored(btf, lut, y0, y1) if lut is not None else _read_block(btf, y0, y1)
        blocks.append((slice(off, off + xb.shape[1]), xb))
        off += xb.shape[1]
    res = rsvd_streamed(lambda: ((0, c, xb) for c, xb in blocks), m, [n_s], [width], center=center,
                        oversample=0, power_iters=SAMPLE_PASSES if passes is None else passes, seed=seed)[0]
    h = res["h"]
    if h.shape[1] < width:
        # a sample of lower rank than the block: Gaussian columns fill the rest
        extra = np.random.default_rng(seed).standard_normal((m, width - h.shape[1]))
        h = np.concatenate([h, _orth(extra - h @ (h.T @ extra))], axis=1)
    return h


def scaled_view(btf):
    """``(btf', gain)``: the same BTF reading values ÷ gain, gain a power of two that brings max |value| near 1.

    Float BTFs far from unit range (1e-30 or 1e6) would underflow or lose
    precision in the float32 products of the streamed factorizations; the
    methods fit ``btf'`` and multiply their spatial factors by ``gain``
    (exact: a power of two). Integer BTFs are already bounded (gain 1).
    """
    if np.dtype(btf.dtype).kind != "f":
        return btf, 1.0
    lo, hi = btf.value_range()
    a = max(abs(lo), abs(hi))
    if a == 0 or 2.0 ** -8 <= a <= 2.0 ** 8:
        return btf, 1.0
    gain = float(2.0 ** np.round(np.log2(a)))
    return btf.scaled(1.0 / gain), gain


def _fit_info(res, n_values, gain=1.0):
    tot = res["total_ss"]
    return {"fit_rmse": gain * float(np.sqrt(res["resid_ss"] / max(n_values, 1))),
            "fit_rel": float(np.sqrt(res["resid_ss"] / tot)) if tot > 0 else 0.0,
            "components_effective": int(res["h"].shape[1])}


def _with_mean(res, n_cols, center):
    """Angular (m, K) and spatial (n_cols, K) with the mean as factor 0 (when centring)."""
    h, g = res["h"], res["g"].astype(np.float64)
    if center:
        h = np.concatenate([res["mean"][:, None], h], axis=1)
        g = np.concatenate([np.ones((n_cols, 1)), g], axis=1)
    if h.shape[1] == 0:   # an all-zero matrix: one zero factor keeps shapes valid
        h = np.zeros((h.shape[0], 1))
        g = np.zeros((n_cols, 1))
    return h, g


def _rsvd_args(oversample, power_iters, seed):
    return dict(oversample=int_param("oversample", oversample, 0, 1024),
                power_iters=int_param("power_iters", power_iters, 1, 32), seed=int(seed))


def fmf_schedule(btf, components, oversample=10, power_iters=None, seed=0, start="sample", path=None):
    """FMF's pass schedule for ``btf`` (``FMF.encode`` and ``cluster_fmf`` both follow it): the rank
    ``cap`` (``components`` capped by the matrix), the sketch width ``l`` = cap + oversample and the
    ``rsvd_streamed`` arguments ``kw``: 3 block-Krylov passes after a sample start, or ``power_iters``
    (``fmf_start`` adds the pass a Gaussian start needs). Refuses a sketch too large to allocate.
    Returns ``(c, cap, l, kw)``, ``c`` the requested components."""
    c = int_param("components", components, 1, 1 << 16, path)
    if start not in ("sample", "random"):
        raise BTFError(f"start must be 'sample' or 'random', got {start!r}", path)
    m, n = btf.n_views * btf.n_lights, btf.n_texels * btf.n_channels
    cap = min(c, m, n)
    kw = _rsvd_args(oversample, 3 if power_iters is None else power_iters, seed)
    l = max(1, min(cap + kw["oversample"], m, n))
    check_alloc(n * l * 4 * (kw["power_iters"] + 2), path, "the FMF spatial sketch")
    return c, cap, l, kw


def fmf_start(scaled, l, center, kw, start, power_iters=None):
    """The start block of the schedule: ``sample_start`` on the (gain-scaled) BTF for ``start="sample"``,
    else (or where the sample is too small) None, a Gaussian start, which needs one pass more for the
    same error unless ``power_iters`` was given. Returns ``(q0, kw)`` (kw updated, not modified)."""
    q0 = sample_start(scaled, l, center=bool(center), seed=kw["seed"]) if start == "sample" else None
    if q0 is None and power_iters is None:
        kw = dict(kw, power_iters=4)
    return q0, kw


def _quant_report(cls, btf, params, info, make_arrays, mode):
    """Build the model in ``mode``; when quantized, also in f32 to measure the quantization error."""
    comp = cls(arrays=make_arrays(mode), **base_kwargs(btf, params, info))
    if mode != "f32":
        comp._exact = cls(arrays=make_arrays("f32"), **base_kwargs(btf, params, {}))   # measured by encode()
    return comp


class _LinearModel(Compressed):
    """Shared decode of ``Σ_j h_j(r) g_j(col) + offset(col)`` stored with ``qz.pack`` (prefix "")."""

    def _spatial_cols(self, t, prefix=""):
        if t is None:
            cache = self.__dict__.setdefault("_gcache", {})
            if prefix not in cache:
                cache[prefix] = qz.spatial(self.arrays, prefix)
            return cache[prefix]
        return qz.spatial(self.arrays, prefix, column_index(t, self.n_channels))

    def decode_measured(self, iv, il, texels=None):
        _, _, r = pair_rows(self, iv, il)
        t = texel_index(self, texels)
        h = qz.angular(self.arrays, "", r)
        g, o = self._spatial_cols(t)
        out = h @ g.T
        if o is not None:
            out += o
        T = self.n_texels if t is None else len(t)
        return out.reshape(len(r), T, self.n_channels)


# ---------------------------------------------------------------------------
# FMF (eq. 11)
# ---------------------------------------------------------------------------

@register_method("fmf")
class FMF(_LinearModel):
    """Full-matrix factorization, eq. 11: ``BTF(x, v, l) ≈ μ(v, l) + Σ_j g_j(x) h_j(v, l)``.

    Arrays: ``h`` (n_pairs, K) angular (quantized), ``g`` (H·W·C, K) spatial,
    ``gs`` (K,), ``o`` (H·W·C,) offset when the quantizer has a bias. With
    ``center`` K = components + 1 (factor 0 is the mean ABRDF).
    """

    # The schedule (measured, docs/performance.md "FMF against randomized SVD"): a start block fitted on a
    # 1/16 texel-row sample, then 3 block-Krylov passes with l = rank + 10 reach a lower error than
    # scikit-learn's randomized_svd (l = rank + 10, 7 power iterations = 16 passes) at under half its
    # products; with a Gaussian start 4 passes are needed. power_iters=1 is the one-pass (out-of-core) mode.
    @classmethod
    def encode(cls, btf, components=8, center=True, quant="f32", oversample=10, power_iters=None, seed=0,
               start="sample"):
        path = btf.meta.get("path")
        mode = qz.check_mode(quant)
        m, n = btf.n_views * btf.n_lights, btf.n_texels * btf.n_channels
        c, cap, l, kw = fmf_schedule(btf, components, oversample, power_iters, seed, start, path)
        btf, gain = scaled_view(btf)
        q0, kw = fmf_start(btf, l, center, kw, start, power_iters)
        wc = btf.width * btf.n_channels
        res = rsvd_streamed(lambda: ((0, slice(a * wc, b * wc), x) for a, b, x in column_blocks(btf, stored=True)),
                            m, [n], [cap], center=bool(center), start=None if q0 is None else [q0], **kw)[0]
        h, g = _with_mean(res, n, bool(center))
        g = g * gain
        info = _fit_info(res, m * n, gain)
        info["start"] = "sample" if q0 is not None else "random"
        if cap < c:
            info["components_capped"] = c
        params = {"components": c, "center": bool(center), "quant": mode, **kw, "start": start}
        return _quant_report(cls, btf, params, info, lambda md: _pack({}, "", h, g, md), mode)


def _pack(arrays, prefix, h, g, mode, lo_index=None):
    return qz.pack(arrays, prefix, h, g, mode, lo_index)


# ---------------------------------------------------------------------------
# DFMF: colour-decorrelated FMF of the Bonn .btf files
# ---------------------------------------------------------------------------

# btflib undecorrelate: RGB = YUV2RGB · (Y, U, V)
YUV_TO_RGB = np.array([[1.0, 0.0, 1.13983], [1.0, -0.39465, -0.58060], [1.0, 2.03211, 0.0]])
RGB_TO_YUV = np.linalg.inv(YUV_TO_RGB)
DFMF_EPS = 1e-5
COLOR_MODELS = {1: "YUV", 11: "Ylog-U/Y-V/Y"}


def decorrelate(rgb, color_model, eps=DFMF_EPS):
    """Linear RGB ``(..., 3)`` -> decorrelated channels ``(..., 3)`` (model 1 or 11; ``eps`` in value units)."""
    yuv = np.asarray(rgb, dtype=np.float32) @ RGB_TO_YUV.T.astype(np.float32)
    if color_model == 1:
        return yuv
    y = np.maximum(yuv[..., 0], 0.0) + np.float32(eps)
    return np.stack([np.log(y), yuv[..., 1] / y, yuv[..., 2] / y], axis=-1)


def undecorrelate(ch, color_model, eps=DFMF_EPS):
    """Decorrelated channels ``(..., 3)`` -> linear RGB ``(..., 3)`` float32 (finite for any finite input)."""
    ch = np.asarray(ch, dtype=np.float32)
    if color_model == 1:
        yuv = ch
    else:
        ye = np.exp(np.clip(ch[..., 0], -80.0, 80.0))
        yuv = np.stack([ye - np.float32(eps), ch[..., 1] * ye, ch[..., 2] * ye], axis=-1)
    rgb = yuv @ YUV_TO_RGB.T.astype(np.float32)
    return np.nan_to_num(rgb, nan=0.0, posinf=3e38, neginf=-3e38).astype(np.float32)


@register_method("dfmf")
class DFMF(Compressed):
    """Colour-decorrelated FMF: one SVD per decorrelated channel (no mean, as in the Bonn files).

    ``value_ch(r, x) = Σ_k U_ch[r, k] SxV_ch[x, k]`` with r = view·nL + light and
    x = y·W + x; RGB from ``undecorrelate``. Arrays per channel ``ch``:
    ``c{ch}_h`` (n_pairs, k_ch), ``c{ch}_g`` (H·W, k_ch), ``c{ch}_gs``, ``c{ch}_o``.
    """

    @classmethod
    def encode(cls, btf, components=8, chroma_components=None, color_model=1, quant="f32", oversample=10,
               power_iters=4, seed=0):
        path = btf.meta.get("path")
        if btf.n_channels != 3:
            raise BTFError(f"dfmf needs 3 colour channels, the BTF has {btf.n_channels}", path)
        c = int_param("components", components, 1, 1 << 16, path)
        cc = c if chroma_components is None else int_param("chroma_components", chroma_components, 1, 1 << 16, path)
        cm = int_param("color_model", color_model, 0, 99, path)
        if cm not in COLOR_MODELS:
            raise BTFError(f"dfmf colour model {cm} not supported (1 YUV, 11 Ylog-U/Y-V/Y)", path)
        mode = qz.check_mode(quant)
        m, n = btf.n_views * btf.n_lights, btf.n_texels
        kw = _rsvd_args(oversample, power_iters, seed)
        ranks = [min(c, m, n), min(cc, m, n), min(cc, m, n)]
        if cm == 1:
            btf, gain = scaled_view(btf)
            norm = None
        else:
            # the log model's ε is in value units, so it must follow the data's scale or a BTF scaled by
            # 1e-30 decodes as ε-dominated noise. The channels are fitted on btf / peak with ε' = DFMF_EPS;
            # since log(y/p + ε') = log(y + ε'p) − log p and the ratio channels are unchanged, the model of
            # the data itself is channel 0 + log p with ε = DFMF_EPS · p: s · BTF fits exactly as BTF does
            lo, hi = btf.value_range()
            peak = max(abs(lo), abs(hi))
            gain, norm = 1.0, (np.float32(1.0 / peak) if peak > 0 else None)
        log_offset = float(np.log(1.0 / norm)) if norm is not None else 0.0
        eps = DFMF_EPS * (float(1.0 / norm) if norm is not None else 1.0)

        def blocks():
            for y0, y1, xb in column_blocks(btf):
                if norm is not None:
                    xb = xb * norm
                d = decorrelate(xb.reshape(m, -1, 3), cm)
                sl = slice(y0 * btf.width, y1 * btf.width)
                for ch in range(3):
                    yield ch, sl, np.ascontiguousarray(d[..., ch])

        res = rsvd_streamed(blocks, m, [n] * 3, ranks, center=False, **kw)
        hg = [(h, g * gain if cm == 1 else g) for h, g in (_with_mean(r, n, False) for r in res)]
        # the SVD's own residual per decorrelated channel (a diagnostic; encode() measures fit_* on the decode)
        info = {f"svd_rel_c{ch}": _fit_info(r, m * n)["fit_rel"] for ch, r in enumerate(res)}
        info["components_effective"] = [int(r["h"].shape[1]) for r in res]

        def arrays(md):
            a = {}
            for ch, (h, g) in enumerate(hg):
                _pack(a, f"c{ch}_", h, g, md)
            return a

        params = {"components": c, "chroma_components": cc, "color_model": cm, "quant": mode, **kw}
        if cm == 11:
            params.update(eps=eps, log_offset=log_offset)
        return _quant_report(cls, btf, params, info, arrays, mode)

    def _log_model(self):
        """(ε, offset of channel 0) of the log model; containers before the scale-relative ε have neither."""
        return float(self.params.get("eps", DFMF_EPS)), float(self.params.get("log_offset", 0.0))

    def decode_measured(self, iv, il, texels=None):
        _, _, r = pair_rows(self, iv, il)
        t = texel_index(self, texels)
        chans = []
        for ch in range(3):
            h = qz.angular(self.arrays, f"c{ch}_", r)
            g, o = qz.spatial(self.arrays, f"c{ch}_", t)
            v = h @ g.T
            if o is not None:
                v += o
            chans.append(v)
        cm = self.params["color_model"]
        if cm != 11:
            return undecorrelate(np.stack(chans, axis=-1), cm)
        eps, off = self._log_model()
        chans[0] = chans[0] + np.float32(off)
        return undecorrelate(np.stack(chans, axis=-1), cm, eps)

    def dfmf_factors(self):
        """The factors as the Bonn DFMF writer wants them.

        Returns
        -------
        dict: ``color_model`` (int), ``color_mean`` (3,) zeros, ``color_transform``
        (3, 3) RGB -> YUV, ``U`` list of 3 float32 (rows, k_ch), ``SxV`` list of 3
        float32 (cols, k_ch), ``cosine_included``, ``epsilon``. Quantization
        scale and bias are folded back (the bias as one extra component), so
        ``U @ SxV.T`` reproduces this model's channels exactly.
        """
        U, SxV = [], []
        eps, off = self._log_model() if self.params["color_model"] == 11 else (DFMF_EPS, 0.0)
        for ch in range(3):
            p = f"c{ch}_"
            h = qz.angular(self.arrays, p)
            g, o = qz.spatial(self.arrays, p)
            if ch == 0 and off != 0.0:
                o = (np.zeros(len(g), np.float32) if o is None else o) + np.float32(off)
            if o is not None:
                h = np.concatenate([h, np.ones((h.shape[0], 1), np.float32)], axis=1)
                g = np.concatenate([g, o[:, None]], axis=1)
            U.append(np.ascontiguousarray(h, dtype=np.float32))
            SxV.append(np.ascontiguousarray(g, dtype=np.float32))
        return {"color_model": int(self.params["color_model"]), "color_mean": np.zeros(3, np.float32),
                "color_transform": RGB_TO_YUV.astype(np.float32), "U": U, "SxV": SxV,
                "cosine_included": self.cosine_included, "epsilon": eps}


# ---------------------------------------------------------------------------
# PVMF (eq. 12)
# ---------------------------------------------------------------------------

@register_method("pvmf")
class PVMF(Compressed):
    """Per-view factorization, eq. 12: one PCA of ``X_v`` (n_lights × H·W·C) per view.

    Arrays: ``h`` (n_views, n_lights, K), ``g`` (H·W·C, n_views, K), ``gs``,
    ``o`` (H·W·C, n_views). K = components + 1 (the per-view mean).
    """

    @classmethod
    def encode(cls, btf, components=4, center=True, quant="f32"):
        path = btf.meta.get("path")
        c = int_param("components", components, 1, 1 << 16, path)
        mode = qz.check_mode(quant)
        nv, nl, n = btf.n_views, btf.n_lights, btf.n_texels * btf.n_channels
        k = min(c, nl, n)
        K = k + (1 if center else 0)
        check_alloc(n * nv * K * 8, path, "the PVMF spatial factors")
        btf, gain = scaled_view(btf)
        H = np.zeros((nv, nl, K))
        G = np.zeros((n, nv, K))
        resid, total = 0.0, 0.0
        for v in range(nv):
            x = btf.matrix_rows(v * nl, (v + 1) * nl)
            total += float(np.einsum("ij,ij->", x, x, dtype=np.float64))
            mu = x.mean(axis=1, dtype=np.float64) if center else np.zeros(nl)
            xc = x - mu[:, None].astype(np.float32)
            gram = (xc @ xc.T).astype(np.float64)
            w, U = np.linalg.eigh(gram)
            order = np.argsort(w)[::-1][:k]
            U = U[:, order]
            gv = xc.T @ U.astype(np.float32)
            resid += max(0.0, float(np.einsum("ij,ij->", xc, xc, dtype=np.float64)) - float(np.maximum(w[order], 0).sum()))
            if center:
                H[v] = np.concatenate([mu[:, None], U], axis=1)
                G[:, v] = np.concatenate([np.ones((n, 1)), gv], axis=1)
            else:
                H[v], G[:, v] = U, gv
        G *= gain
        info = {"fit_rmse": gain * float(np.sqrt(resid / (nv * nl * n))),
                "fit_rel": float(np.sqrt(resid / total)) if total > 0 else 0.0, "components_effective": k}
        if k < c:
            info["components_capped"] = c
        params = {"components": c, "center": bool(center), "quant": mode}
        return _quant_report(cls, btf, params, info, lambda md: _pack({}, "", H, G, md), mode)

    def decode_measured(self, iv, il, texels=None):
        iv, il, r = pair_rows(self, iv, il)
        t = texel_index(self, texels)
        T = self.n_texels if t is None else len(t)
        cols = slice(None) if t is None else column_index(t, self.n_channels)
        out = np.empty((len(r), T * self.n_channels), dtype=np.float32)
        for v in np.unique(iv):
            sel = np.nonzero(iv == v)[0]
            h = qz.angular(self.arrays, "", (v, il[sel]))
            g, o = qz.spatial(self.arrays, "", (cols, v))
            val = h @ g.T
            if o is not None:
                val += o
            out[sel] = val
        return out.reshape(len(r), T, self.n_channels)


# ---------------------------------------------------------------------------
# PCMF (eq. 13): local PCA, Kambhatla & Leen
# ---------------------------------------------------------------------------

def _kmeanspp(X, k, rng):
    """k-means++ seeds: rows of X (n, d) -> (k, d)."""
    n = len(X)
    centers = [X[rng.integers(n)]]
    d2 = ((X - centers[0]) ** 2).sum(1)
    for _ in range(1, k):
        tot = d2.sum()
        i = int(rng.choice(n, p=d2 / tot)) if tot > 0 else int(rng.integers(n))
        centers.append(X[i])
        d2 = np.minimum(d2, ((X - X[i]) ** 2).sum(1))
    return np.array(centers)


def _subspace(points, c, rng):
    """Mean (d,) and orthonormal basis (d, c) of points (n, d); padded with random directions."""
    d = points.shape[1]
    mu = points.mean(axis=0) if len(points) else np.zeros(d)
    basis = np.zeros((d, 0))
    if len(points) > 1:
        _, s, vt = np.linalg.svd(points - mu, full_matrices=False)
        basis = vt[: min(c, int((s > s[0] * 1e-9).sum()) if s[0] > 0 else 0)].T
    if basis.shape[1] < c:
        extra = rng.standard_normal((d, c - basis.shape[1]))
        extra -= basis @ (basis.T @ extra)
        q = _orth(np.concatenate([basis, extra], axis=1))
        basis = np.concatenate([basis, q[:, basis.shape[1]:c]], axis=1)
    return mu, basis


def _kl_errors(z, means, bases, n_channels, chunk=8192):
    """Reconstruction error ``(n_texels, K)`` of every texel (its C column points) under every cluster."""
    K, d, c = bases.shape
    vflat = bases.transpose(1, 0, 2).reshape(d, K * c)            # (d, K c)
    vm = np.einsum("kdc,kd->kc", bases, means)                     # (K, c)
    mm = (means ** 2).sum(1)
    n = len(z) // n_channels
    out = np.empty((n, K))
    for s in range(0, n, chunk):
        zz = z[s * n_channels:(s + chunk) * n_channels]
        e = (zz ** 2).sum(1)[:, None] - 2 * zz @ means.T + mm[None]
        pr = (zz @ vflat).reshape(-1, K, c) - vm[None]
        e -= (pr ** 2).sum(2)
        out[s:s + chunk] = np.maximum(e, 0).reshape(-1, n_channels, K).sum(1)
    return out


@register_method("pcmf")
class PCMF(Compressed):
    """Per-cluster matrix factorization, eq. 13: local PCA of the ABRDFs.

    1. The columns are projected on an FMF basis of dimension ``reduced_dim``
       (one streamed randomized SVD): coordinates z (H·W·C, D).
    2. Kambhatla–Leen iterations in that space: every texel (its C channel
       columns together) goes to the cluster whose affine c-dimensional
       subspace reconstructs it best; clusters are refitted by PCA. Seeds by
       k-means++ on a subsample; empty clusters are re-seeded with the worst
       reconstructed texels. The errors are exact for the subspace part (the
       residual outside the FMF basis is the same for every cluster).
    3. ``refit``: one more streamed randomized SVD per cluster on the full
       data with the assignment fixed, started from the cluster's reduced basis.

    Arrays: ``h`` (clusters, n_pairs, c + 1) angular (factor 0 = cluster
    mean), ``g`` (H·W, C, c + 1), ``gs``, ``o`` (H·W, C), ``labels`` (H·W,).
    """

    @classmethod
    def encode(cls, btf, clusters=32, components=8, reduced_dim=None, iterations=12, refit=True, quant="f32",
               oversample=8, power_iters=2, seed=0, sample=20000):
        path = btf.meta.get("path")
        K0 = int_param("clusters", clusters, 1, 1 << 16, path)
        c0 = int_param("components", components, 1, 1 << 16, path)
        iters = int_param("iterations", iterations, 0, 1000, path)
        mode = qz.check_mode(quant)
        kw = _rsvd_args(oversample, power_iters, seed)
        m, nt, C = btf.n_views * btf.n_lights, btf.n_texels, btf.n_channels
        n = nt * C
        btf, gain = scaled_view(btf)
        info = {}
        K = min(K0, nt)
        if K < K0:
            info["clusters_capped"] = K0
        D = min(m, n, int_param("reduced_dim", reduced_dim, 1, 1 << 16, path) if reduced_dim is not None
                else max(64, 4 * c0))
        c = min(c0, D, m)
        if c < c0:
            info["components_capped"] = c0
        rng = np.random.default_rng(seed)
        wc = btf.width * C

        def all_blocks():
            return ((0, slice(a * wc, b * wc), x) for a, b, x in column_blocks(btf))

        # the clustering space needs less accuracy than the final bases: one power pass
        red = rsvd_streamed(all_blocks, m, [n], [D], center=True, **kw)[0]
        P, z = red["h"], red["g"].astype(np.float64)     # x_col ≈ μ + P z_col
        D = P.shape[1]
        c = min(c, max(D, 1))
        if D == 0:   # all columns equal the mean: one cluster represents it exactly
            z = np.zeros((n, 1))
            P = np.zeros((m, 1))
            D = 1
        feats = z.reshape(nt, C * D)
        sub = rng.choice(nt, size=min(nt, int(sample)), replace=False)
        seeds = _kmeanspp(feats[sub], K, rng)
        d2 = ((feats ** 2).sum(1)[:, None] - 2 * feats @ seeds.T + (seeds ** 2).sum(1)[None])
        labels = np.argmin(d2, axis=1)
        means = np.zeros((K, D))
        bases = np.zeros((K, D, c))
        hist = []
        reseeded = 0
        for it in range(iters + 1):
            counts = np.bincount(labels, minlength=K)
            for k in range(K):
                pts = z.reshape(nt, C, D)[labels == k].reshape(-1, D)
                means[k], bases[k] = _subspace(pts, c, rng)
            err = _kl_errors(z, means, bases, C)
            new = np.argmin(err, axis=1)
            best = err[np.arange(nt), new]
            empty = np.nonzero(np.bincount(new, minlength=K) == 0)[0]
            if len(empty):
                # re-seed empty clusters with the worst-reconstructed texels, one each
                worst = np.argsort(best)[::-1]
                for k, tx in zip(empty, worst[: len(empty)]):
                    new[tx] = k
                reseeded += len(empty)
            changed = int((new != labels).sum())
            hist.append(float(best.sum()))
            labels = new
            if it > 0 and changed <= max(0, nt // 1000):
                break
        counts = np.bincount(labels, minlength=K)
        for k in range(K):
            pts = z.reshape(nt, C, D)[labels == k].reshape(-1, D)
            means[k], bases[k] = _subspace(pts, c, rng)
        info.update(kl_iterations=len(hist), kl_error_history=hist, clusters_reseeded=reseeded,
                    cluster_sizes_min=int(counts.min()), cluster_sizes_max=int(counts.max()),
                    reduced_dim=int(D), reduced_fit_rel=_fit_info(red, m * n)["fit_rel"])
        mu_full = red["mean"]
        H = np.zeros((K, m, c + 1))
        G = np.zeros((nt, C, c + 1))
        G[:, :, 0] = 1.0
        resid = 0.0
        if refit:
            col_lab = np.repeat(labels, C)
            local = np.empty(n, dtype=np.int64)
            ncols = []
            om = []
            for k in range(K):
                idx = np.nonzero(col_lab == k)[0]
                local[idx] = np.arange(len(idx))
                ncols.append(len(idx))
                start = (z[idx] - means[k]) @ bases[k]          # reduced coordinates: a power step for free
                om.append(np.concatenate([start, rng.standard_normal((len(idx), kw["oversample"]))],
                                         axis=1).astype(np.float32))

            def cl_blocks():
                for a, b, x in column_blocks(btf):
                    lab = col_lab[a * wc:b * wc]
                    # one column gather per block, then contiguous runs per cluster
                    perm = np.argsort(lab, kind="stable")
                    xs = np.take(x, perm, axis=1)
                    ks, starts = np.unique(lab[perm], return_index=True)
                    ends = np.append(starts[1:], len(perm))
                    for k, s0, s1 in zip(ks, starts, ends):
                        yield int(k), local[a * wc + perm[s0:s1]], xs[:, s0:s1]

            res = rsvd_streamed(cl_blocks, m, ncols, [c] * K, center=True, oversample=kw["oversample"],
                                power_iters=1, omega=om)
            for k in range(K):
                r = res[k]
                idx = np.nonzero(col_lab == k)[0]
                kk = r["h"].shape[1]
                H[k, :, 0] = r["mean"]
                H[k, :, 1:1 + kk] = r["h"]
                G.reshape(n, c + 1)[idx, 1:1 + kk] = r["g"]
                resid += r["resid_ss"]
            total = sum(r["total_ss"] for r in res)
        else:
            for k in range(K):
                H[k, :, 0] = mu_full + P @ means[k]
                H[k, :, 1:] = P @ bases[k]
                idx = np.nonzero(np.repeat(labels, C) == k)[0]
                G.reshape(n, c + 1)[idx, 1:] = (z[idx] - means[k]) @ bases[k]
            total = red["total_ss"]
            resid = red["resid_ss"] + float(err[np.arange(nt), labels].sum())
        G *= gain
        info.update(fit_rmse=gain * float(np.sqrt(resid / (m * n))),
                    fit_rel=float(np.sqrt(resid / total)) if total > 0 else 0.0)
        labels_store = labels.astype(np.int16 if K < 32768 else np.int32)
        params = {"clusters": K0, "components": c0, "reduced_dim": int(D), "iterations": iters,
                  "refit": bool(refit), "quant": mode, **kw}

        def arrays(md):
            a = _pack({}, "", H, G, md, lo_index=lambda v: v[labels][:, None, :])
            a["labels"] = labels_store
            return a

        return _quant_report(cls, btf, params, info, arrays, mode)

    def decode_measured(self, iv, il, texels=None):
        _, _, r = pair_rows(self, iv, il)
        t = texel_index(self, texels)
        t_all = np.arange(self.n_texels) if t is None else t
        lab = self.arrays["labels"][t_all]
        hq = self.arrays["h"]
        C = self.n_channels
        out = np.empty((len(r), len(t_all), C), dtype=np.float32)
        for k in np.unique(lab):
            sel = np.nonzero(lab == k)[0]
            h = qz.dequantize(hq[k, r])                         # (N, K')
            g, o = qz.spatial(self.arrays, "", t_all[sel])      # (T_k, C, K'), (T_k, C)
            val = (h @ g.reshape(-1, g.shape[-1]).T).reshape(len(r), len(sel), C)
            if o is not None:
                val += o[None]
            out[:, sel] = val
        return out


# ---------------------------------------------------------------------------
# Tensor: 3-mode SVD / multilinear analysis (VT03)
# ---------------------------------------------------------------------------

@register_method("tensor")
class TensorHOSVD(Compressed):
    """Truncated (sequentially truncated) HOSVD of the 3-mode tensor texel·colour × view × light.

    ``BTF[v, l, col] ≈ Σ_abc Z[a, b, c] U_t[col, a] U_v[v, b] U_l[l, c]``.
    Arrays: ``uv`` (n_views, r_v), ``ul`` (n_lights, r_l) quantized with
    ``uv_lo``/``uv_span``, ``ul_lo``/``ul_span`` (k,) (dequantized at decode:
    the bias cannot be folded through the core), ``ut`` (H·W·C, r_t) with
    ``ut_s``, ``core`` (r_t, r_v, r_l) float32.
    """

    @classmethod
    def encode(cls, btf, components=8, view_rank=None, light_rank=None, texel_rank=None, quant="f32"):
        path = btf.meta.get("path")
        c = int_param("components", components, 1, 1 << 16, path)
        nv, nl, n = btf.n_views, btf.n_lights, btf.n_texels * btf.n_channels
        rv = min(nv, int_param("view_rank", view_rank, 1, 1 << 16, path) if view_rank is not None else c)
        rl = min(nl, int_param("light_rank", light_rank, 1, 1 << 16, path) if light_rank is not None else c)
        rt0 = int_param("texel_rank", texel_rank, 1, 1 << 16, path) if texel_rank is not None else 2 * c
        rt = min(rt0, n, rv * rl)
        mode = qz.check_mode(quant)
        check_alloc(n * rv * rl * 8, path, "the tensor projection")
        btf, gain = scaled_view(btf)
        gv = np.zeros((nv, nv))
        gl = np.zeros((nl, nl))
        total = 0.0
        for _, _, xb in column_blocks(btf):
            x3 = xb.reshape(nv, nl, -1)
            a = x3.reshape(nv, -1)
            gv += a @ a.T
            b = np.ascontiguousarray(x3.transpose(1, 0, 2)).reshape(nl, -1)
            gl += b @ b.T
            total += float(np.einsum("ij,ij->", a, a, dtype=np.float64))
        uv = np.linalg.eigh(gv)[1][:, ::-1][:, :rv]
        ul = np.linalg.eigh(gl)[1][:, ::-1][:, :rl]
        W = np.empty((n, rv * rl))
        uv32, ul32 = uv.astype(np.float32), ul.astype(np.float32)
        col = 0
        for _, _, xb in column_blocks(btf):
            x3 = xb.reshape(nv, nl, -1)
            w = np.einsum("vb,vlj->blj", uv32, x3, optimize=True)
            w = np.einsum("lc,blj->jbc", ul32, w, optimize=True)
            W[col:col + w.shape[0]] = w.reshape(w.shape[0], -1)
            col += w.shape[0]
        gw = W.T @ W
        ev, evec = np.linalg.eigh(gw)
        order = np.argsort(ev)[::-1][:rt]
        basis = evec[:, order]                                   # (rv rl, rt)
        ut = W @ basis                                           # (n, rt), columns orthogonal
        norms = np.linalg.norm(ut, axis=0)
        ok = norms > (norms.max() * 1e-9 if norms.size and norms.max() > 0 else np.inf)
        ut = ut[:, ok] / norms[ok]
        core = (ut.T @ W).reshape(-1, rv, rl)
        if core.shape[0] == 0:
            ut = np.zeros((n, 1))
            core = np.zeros((1, rv, rl))
        resid = max(0.0, total - float((core ** 2).sum()))
        core = core * gain
        info = {"fit_rmse": gain * float(np.sqrt(resid / (nv * nl * n))),
                "fit_rel": float(np.sqrt(resid / total)) if total > 0 else 0.0,
                "ranks": [int(core.shape[0]), rv, rl]}
        params = {"components": c, "view_rank": rv, "light_rank": rl, "texel_rank": rt0, "quant": mode}

        def arrays(md):
            a = {}
            for name, u in (("uv", uv), ("ul", ul)):
                q, lo, span = qz.quantize_columns(u, md)
                a[name], a[name + "_lo"], a[name + "_span"] = q, lo.astype(np.float32), span.astype(np.float32)
            a["ut"], a["ut_s"] = qz.store_spatial(ut, md)
            a["core"] = core.astype(np.float32)
            return a

        return _quant_report(cls, btf, params, info, arrays, mode)

    def _ang(self, name, idx):
        a = self.arrays
        return a[name + "_lo"] + a[name + "_span"] * qz.dequantize(a[name][idx])

    def decode_measured(self, iv, il, texels=None):
        iv, il, r = pair_rows(self, iv, il)
        t = texel_index(self, texels)
        mv, ml = self._ang("uv", iv), self._ang("ul", il)
        core = self.arrays["core"]
        tmp = np.einsum("abc,nc->nab", core, ml)
        A = np.einsum("nab,nb->na", tmp, mv)
        ut = self.arrays["ut"] if t is None else self.arrays["ut"][column_index(t, self.n_channels)]
        out = A @ (ut.astype(np.float32) * self.arrays["ut_s"]).T
        T = self.n_texels if t is None else len(t)
        return out.reshape(len(r), T, self.n_channels).astype(np.float32)


# ---------------------------------------------------------------------------
# Raw table: the reference
# ---------------------------------------------------------------------------

@register_method("raw")
class Raw(Compressed):
    """The measured table itself.

    ``quant=None`` keeps the stored values bit for bit (dtype, transfer and
    scale), so it decodes the stored data exactly. ``f32``/``f16`` store
    linear float (half scaled by a power of two to stay in range),
    ``u16``/``u8`` store linear values per image with a scale (N_pairs,).
    Arrays: ``data`` (n_views, n_lights, H, W, C), ``img_scale`` (n_pairs,)
    float32 for the integer modes.
    """

    @classmethod
    def encode(cls, btf, quant=None):
        path = btf.meta.get("path")
        btf = btf.as_table()       # the raw table of a model is its decode (in memory: refused if too large)
        info = {}
        if quant is None:
            arrays = {"data": btf.data}
            params = {"quant": None, "transfer": btf.transfer, "scale": float(btf.scale)}
            return cls(arrays=arrays, **base_kwargs(btf, params, info))
        mode = qz.check_mode(quant)
        check_alloc(btf.data.size * 4, path, "a float copy of the BTF")
        nv, nl = btf.n_views, btf.n_lights
        lin = btf.to_linear(btf.data).astype(np.float32)
        params = {"quant": mode, "transfer": "linear", "scale": 1.0}
        flat = lin.reshape(nv * nl, -1)
        if mode in ("u8", "u16"):
            levels = 255.0 if mode == "u8" else 65535.0
            tiny = np.finfo(np.float32).tiny     # a scale-free floor: 1e-30 data must keep its own levels
            mx = np.maximum(np.abs(flat).max(axis=1), tiny)
            lo = np.minimum(flat.min(axis=1), 0.0)
            span = np.maximum(mx - lo, tiny)
            q = np.rint((flat - lo[:, None]) / span[:, None] * levels).astype(np.uint8 if mode == "u8" else np.uint16)
            arrays = {"data": q.reshape(lin.shape), "img_scale": (span / levels).astype(np.float32),
                      "img_lo": lo.astype(np.float32)}
        elif mode == "f16":
            # one power-of-two scale per image (§5.4.5's per-factor scale), up as well as down: half floats
            # underflow below 6e-8, so a BTF scaled by 1e-30 would otherwise store zeros
            amax = np.abs(flat).max(axis=1) if flat.size else np.zeros(nv * nl)
            e = np.where(amax > 0, np.ceil(np.log2(np.maximum(amax, np.finfo(np.float32).tiny))), 0.0)
            img_scale = np.exp2(e - np.log2(qz.HALF_SAFE)).astype(np.float32)
            arrays = {"data": (flat / img_scale[:, None]).astype(np.float16).reshape(lin.shape),
                      "img_scale": img_scale, "img_lo": np.zeros(nv * nl, np.float32)}
        else:
            arrays = {"data": lin}
        comp = cls(arrays=arrays, **base_kwargs(btf, params, info))
        comp._exact = "input"      # encode() measures the quantization against the input itself
        return comp

    def decode_measured(self, iv, il, texels=None):
        iv, il, _ = pair_rows(self, iv, il)
        t = texel_index(self, texels)
        d = self.arrays["data"]
        C = self.n_channels
        vals = np.asarray(d[iv, il]).reshape(len(iv), self.n_texels, C)
        if t is not None:
            vals = vals[:, t]
        transfer, scale = self.params.get("transfer", "linear"), float(self.params.get("scale", 1.0))
        if "img_scale" in self.arrays:
            r = iv * len(self.lights) + il
            out = vals.astype(np.float32) * self.arrays["img_scale"][r, None, None] + self.arrays["img_lo"][r, None, None]
        elif transfer == "srgb":
            out = SRGB8_LUT[vals]
        elif vals.dtype == np.uint8:
            out = vals.astype(np.float32) / 255.0
        elif vals.dtype == np.uint16:
            out = vals.astype(np.float32) / 65535.0
        else:
            out = vals.astype(np.float32)
        if scale != 1.0:
            out = out * np.float32(scale)
        return np.ascontiguousarray(out, dtype=np.float32)
