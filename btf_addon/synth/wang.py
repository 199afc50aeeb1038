"""Aperiodic coverage by quilted Wang tiles, chosen per integer cell by a shader-evaluable hash.

Edge colours: every horizontal edge and every vertical edge of the integer cell grid carries one of two
colours, given by :func:`edge_colour` of the edge's integer coordinates. Cell ``(cx, cy)`` (``cy`` grows
downward, like ID-map rows) has north colour ``hedge(cx, cy)``, south ``hedge(cx, cy+1)``, west
``vedge(cx, cy)`` and east ``vedge(cx+1, cy)``; its tile is ``N + 2E + 4S + 8W`` of the complete set of
16 tiles. Two neighbouring cells read the same edge, so their tiles always match — nothing sequential,
any cell is evaluated on its own (in a shader: floor of the scaled UV, four hashes, one tile fetch).

Tiles (Cohen et al. 2003 style): each colour of each edge orientation owns one ``T×T`` source patch of the
exemplar, centred on the edge, so the half-tile on either side of an edge of that colour comes from the
same patch and the edge joins coherently (every pair across it is an exemplar neighbour pair, corners
excepted). Inside a tile the four half-tiles meet in its quadrants; each quadrant's boundary between its
two patches is a minimum-error cut (``quilt.min_error_cut``) constrained to keep the tile's border rows and
columns on their own colour's patch. The patches' positions are chosen where they agree best along the
quadrant diagonals (coordinate descent over every exemplar position).

Hash (float-exact, so a Blender math-node tree or OSL evaluates it identically with 32-bit floats): the
permutation polynomial ``perm(x) = ((34x + 1)·x) mod 289`` (floored mod; all intermediates < 2²⁴),
``edge_colour(i, j, kind) = floor(2·perm(perm(perm(i mod 289) + j mod 289) + kind) / 289)``.
The colouring repeats after 289 cells on each axis; a tileable output takes cells modulo its own cell
count instead.
"""
from __future__ import annotations

import numpy as np

from ..errors import BTFError
from .quilt import min_error_cut

HASH_PERIOD = 289


def perm(x):
    """``((34x + 1)·x) mod 289`` on integers (int64 arrays), floored mod."""
    x = np.mod(np.asarray(x, dtype=np.int64), HASH_PERIOD)
    return np.mod((34 * x + 1) * x, HASH_PERIOD)


def edge_colour(i, j, kind):
    """Colour 0/1 of the edge at integer ``(i, j)``; ``kind`` 0: horizontal (top of cell), 1: vertical (left)."""
    h = perm(perm(perm(np.asarray(i)) + np.mod(np.asarray(j, dtype=np.int64), HASH_PERIOD)) + int(kind))
    return (2 * h) // HASH_PERIOD


def cell_tiles(cx, cy, period=None):
    """Tile index ``N + 2E + 4S + 8W`` of cells ``(cx, cy)`` (int arrays); ``period`` (px, py) wraps cells."""
    cx = np.asarray(cx, dtype=np.int64)
    cy = np.asarray(cy, dtype=np.int64)
    px, py = period if period is not None else (None, None)
    wx = (lambda v: np.mod(v, px)) if px else (lambda v: v)
    wy = (lambda v: np.mod(v, py)) if py else (lambda v: v)
    n = edge_colour(wx(cx), wy(cy), 0)
    s = edge_colour(wx(cx), wy(cy + 1), 0)
    w = edge_colour(wx(cx), wy(cy), 1)
    e = edge_colour(wx(cx + 1), wy(cy), 1)
    return n + 2 * e + 4 * s + 8 * w


def _quadrant_cut(err, first_row_split):
    """Split of a quadrant ``(q, q)`` by rows: columns ``< split[r]`` take patch A, the rest patch B.

    ``split[0]`` is forced to ``first_row_split``, every ``split[r]`` to ``1..q-1`` (both patches keep their
    border texels). A min-error cut through the columns between, DP as in quilting.
    """
    q = err.shape[0]
    e = err[:, 1:q].copy()                      # candidate split positions 1..q-1 (column index - 1)
    e[0, :] = np.inf
    e[0, first_row_split - 1] = 0.0
    return min_error_cut(e) + 1


def _bands(T):
    """Tile texels within one texel of each quadrant's diagonal: {quadrant: (ys, xs)}."""
    q = T // 2
    y, x = np.mgrid[0:T, 0:T]
    sel = {"TR": (y < q) & (x >= q) & (np.abs((x - q) - (q - 1 - y)) <= 1),
           "TL": (y < q) & (x < q) & (np.abs(x - y) <= 1),
           "BR": (y >= q) & (x >= q) & (np.abs(x - y) <= 1),
           "BL": (y >= q) & (x < q) & (np.abs(x - (T - 1 - y)) <= 1)}
    return {k: (y[m], x[m]) for k, m in sel.items()}


# quadrant -> (role of the horizontal-edge patch, role of the vertical-edge patch)
_QUAD_ROLES = {"TR": ("N", "E"), "TL": ("N", "W"), "BR": ("S", "E"), "BL": ("S", "W")}


def _role_shift(role, q):
    """Tile texel (y, x) -> patch texel (y, x) + shift, for the half-tile of edge ``role``."""
    return {"N": (q, 0), "S": (-q, 0), "W": (0, q), "E": (0, -q)}[role]


def _choose_origins(E, T, org, rounds=3):
    """Coordinate descent on the 4 colour patches' origins ``org`` ``(4, 2)`` (horizontal colours 0, 1,
    vertical colours 0, 1): each in turn moves to the exemplar position minimising the squared appearance
    difference, summed over all 16 tiles, along the diagonals where its half-tiles meet the other patches
    (where the quadrant cuts will run). Origins stay at least T/2 apart (less only where the exemplar is
    too small for that), so the two colours of an edge really differ."""
    h, w = E.shape[:2]
    q = T // 2
    bands = _bands(T)
    py, px = np.mgrid[0:h - T + 1, 0:w - T + 1]
    P = np.stack([py.ravel(), px.ravel()], -1)                       # every patch origin
    org = org.copy()
    for _ in range(rounds):
        for a in range(4):
            horizontal = a < 2
            cost = np.zeros(len(P))
            for quad, (rh, rv) in _QUAD_ROLES.items():
                ys, xs = bands[quad]
                mine, other = (rh, rv) if horizontal else (rv, rh)
                dm, do = _role_shift(mine, q), _role_shift(other, q)
                for b in ((2, 3) if horizontal else (0, 1)):
                    fixed = E[org[b, 0] + ys + do[0], org[b, 1] + xs + do[1]]           # (n, D)
                    moving = E[P[:, None, 0] + ys + dm[0], P[:, None, 1] + xs + dm[1]]  # (nP, n, D)
                    cost += ((moving - fixed[None]) ** 2).sum(axis=(1, 2))
            # distinct colours must come from distinct places, or the tiles collapse into one (a period);
            # keep each origin away from the others (as far as the exemplar allows)
            others = np.delete(org, a, axis=0)
            gap = np.abs(P[:, None, :] - others[None]).max(axis=2).min(axis=1)
            for min_gap in (q, q // 2, 1):
                if (gap >= min_gap).any():
                    break
            cost[gap < min_gap] = np.inf
            org[a] = P[int(np.argmin(cost))]
    return org


class WangTiles:
    """16 Wang tiles as source maps ``tiles`` int32 ``(16, T, T, 2)`` (source (y, x)), index N+2E+4S+8W."""

    def __init__(self, tiles, size):
        self.tiles = tiles
        self.size = int(size)

    def idmap(self, out_h, out_w, origin=(0, 0), period=None):
        """The ID map ``(out_h, out_w, 2)`` (source (y, x)) of pixels ``origin + (row, col)``, any size."""
        T = self.size
        yy = np.arange(out_h)[:, None] + int(origin[0])
        xx = np.arange(out_w)[None, :] + int(origin[1])
        t = cell_tiles(xx // T, yy // T, period)
        return self.tiles[t, yy % T, xx % T]


def build_wang_tiles(E, size, rng=None, trials=3):
    """Quilt the 16 tiles of side ``size`` (even, ≤ exemplar side) from appearance image ``E`` ``(h, w, D)``.

    The four colour patches (2 horizontal, 2 vertical) start at random positions and move by coordinate
    descent to where they agree along the quadrant diagonals (``_choose_origins``); of ``trials`` such
    starts, the one with the smallest total cut error over all 16 tiles is kept.
    """
    rng = np.random.default_rng(rng)
    h, w = E.shape[:2]
    T = int(size)
    if T < 4 or T % 2 or T > min(h, w):
        raise BTFError(f"Wang tiles need an even tile side 4 ≤ T ≤ the exemplar side {min(h, w)} (T = {T})")
    q = T // 2
    E = np.asarray(E, dtype=np.float64)
    gy, gx = np.meshgrid(np.arange(T), np.arange(T), indexing="ij")
    best = None
    for _ in range(max(1, trials)):
        org = rng.integers(0, [h - T + 1, w - T + 1], size=(4, 2))   # hedge colour 0, 1, vedge colour 0, 1
        org = _choose_origins(E, T, org)
        # source map of each half-tile over the whole tile: north/south use the horizontal patches shifted by
        # ±T/2 rows, west/east the vertical ones shifted by ±T/2 columns (valid where that half lies)
        def src(o, dy, dx):
            return np.stack([o[0] + gy + dy, o[1] + gx + dx], axis=-1)
        tiles = np.zeros((16, T, T, 2), dtype=np.int32)
        total = 0.0
        for t in range(16):
            n, e, s, wc = t & 1, (t >> 1) & 1, (t >> 2) & 1, (t >> 3) & 1
            N = src(org[n], q, 0)          # tile row y -> patch row y + T/2 (edge at patch row T/2)
            S_ = src(org[s], -q, 0)        # tile row y -> patch row y - T/2
            W = src(org[2 + wc], 0, q)
            Ea = src(org[2 + e], 0, -q)
            out = np.zeros((T, T, 2), dtype=np.int64)
            # each quadrant: (rows, cols, vertical patch, horizontal patch); normalise it to the top-right
            # layout (row 0 = tile border row, last column = tile border column) by flips
            for rs, cs, V, Hh, fr, fc in ((slice(0, q), slice(q, T), Ea, N, False, False),
                                          (slice(0, q), slice(0, q), W, N, False, True),
                                          (slice(q, T), slice(q, T), Ea, S_, True, False),
                                          (slice(q, T), slice(0, q), W, S_, True, True)):
                a, b = Hh[rs, cs], V[rs, cs]
                if fr:
                    a, b = a[::-1], b[::-1]
                if fc:
                    a, b = a[:, ::-1], b[:, ::-1]
                err = ((E[a[..., 0], a[..., 1]] - E[b[..., 0], b[..., 1]]) ** 2).sum(-1)
                split = _quadrant_cut(err, q - 1)       # border row: all horizontal-patch but the corner
                take_a = np.arange(q)[None, :] < split[:, None]
                total += float(err[np.arange(q), np.minimum(split, q - 1)].sum())
                m = np.where(take_a[..., None], a, b)
                if fr:
                    m = m[::-1]
                if fc:
                    m = m[:, ::-1]
                out[rs, cs] = m
            tiles[t] = out
        if best is None or total < best[0]:
            best = (total, tiles)
    assert best[1].min() >= 0 and best[1][..., 0].max() < h and best[1][..., 1].max() < w
    return WangTiles(best[1], T)
