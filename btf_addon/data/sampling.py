"""Angular sampling of the hemisphere: measured view or light directions.

Directions live in the local tangent frame: z = surface normal, x = texture
u direction, y = texture v direction. Texture v grows towards the *top* of the
image (row 0), as Blender's UVs do, so +y points from row y+1 to row y. θ is the polar angle from z, φ the
azimuth from x towards y, both in **radians** internally.

Interpolation between measured directions is barycentric over a Delaunay
triangulation of the directions in the azimuthal-equidistant projection
``q = θ (cos φ, sin φ)``: any direction gets the 3 measured directions of the
triangle around it and weights ≥ 0 that sum to 1 (exactly one weight is 1 at a
measured direction). Beyond the outermost ring the direction is projected onto
the hull boundary (2 non-zero weights).

Light directions of a cosine-included BTF (``interp_weights(dirs, cosine=True)``): the values are
``f · cos θ_l``, so what is interpolated is ``f`` — the value over its own cosine — and the query's
cosine is put back: weights ``w_i cos θ_q / cos θ_i``. That is exact for the cosine itself (a flat
Lambertian reads cos θ_q between the rings, not the chord of cos between them, which is 2.4 % low at
67.8° between UBO2003's 60° and 75° rings); measured directions keep their values exactly, and beyond
the outermost ring the value stays that of the nearest hull point, as before.
"""
from __future__ import annotations

import math
from functools import cached_property

import numpy as np

from ..errors import BTFError, check_dims

DEG = math.pi / 180.0

# (θ°, count, azimuth offset °) per ring
UBO2003_RINGS = [(0, 1, 0), (15, 6, 0), (30, 12, 0), (45, 18, 0), (60, 20, 0), (75, 24, 0)]
# btflib create_ubo_dome1_sampling.m (UBO2014 dome, 151 directions)
UBO2014_RINGS = [(0, 1, 0), (11, 6, 15), (23.5, 12, 0), (30, 12, 15), (37.5, 12, 0), (45, 18, 0),
                 (52.5, 18, 7.5), (60, 24, 0), (67.5, 24, 7.5), (75, 24, 0)]

DUPLICATE_TOL = 1e-4  # radians: closer directions are the same direction


def sph_to_vec(theta, phi):
    """(θ, φ) in radians, any shape -> unit vectors ``(..., 3)``."""
    theta = np.asarray(theta, dtype=np.float64)
    phi = np.asarray(phi, dtype=np.float64)
    st = np.sin(theta)
    return np.stack([st * np.cos(phi), st * np.sin(phi), np.cos(theta)], axis=-1)


def vec_to_sph(v):
    """Vectors ``(..., 3)`` (need not be unit) -> (θ, φ) radians, φ in [0, 2π)."""
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v, axis=-1)
    n = np.where(n == 0, 1.0, n)
    theta = np.arccos(np.clip(v[..., 2] / n, -1.0, 1.0))
    phi = np.mod(np.arctan2(v[..., 1], v[..., 0]), 2 * np.pi)
    return theta, phi


def _project(theta, phi):
    theta = np.minimum(theta, np.pi / 2)
    return np.stack([theta * np.cos(phi), theta * np.sin(phi)], axis=-1)


def _delaunay(points):
    """Bowyer–Watson Delaunay triangulation of 2-D points ``(N, 2)`` -> ``(T, 3)`` indices."""
    pts = np.asarray(points, dtype=np.float64)
    n = len(pts)
    span = max(np.ptp(pts, axis=0).max(), 1e-3)
    c = pts.mean(axis=0)
    big = 50.0 * span
    sup = np.array([[c[0] - 2 * big, c[1] - big], [c[0] + 2 * big, c[1] - big], [c[0], c[1] + 2 * big]])
    P = np.vstack([pts, sup])
    tris = [(n, n + 1, n + 2)]

    def circ(t):
        (ax, ay), (bx, by), (cx, cy) = P[t[0]], P[t[1]], P[t[2]]
        d = 2 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
        if abs(d) < 1e-18:
            return (0.0, 0.0, np.inf)
        ux = ((ax * ax + ay * ay) * (by - cy) + (bx * bx + by * by) * (cy - ay) + (cx * cx + cy * cy) * (ay - by)) / d
        uy = ((ax * ax + ay * ay) * (cx - bx) + (bx * bx + by * by) * (ax - cx) + (cx * cx + cy * cy) * (bx - ax)) / d
        return (ux, uy, (ax - ux) ** 2 + (ay - uy) ** 2)

    cache = {tris[0]: circ(tris[0])}
    for i in range(n):
        px, py = P[i]
        bad = []
        for t in tris:
            ux, uy, r2 = cache[t]
            if (px - ux) ** 2 + (py - uy) ** 2 < r2 * (1 - 1e-12):
                bad.append(t)
        edges = {}
        for t in bad:
            for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0])):
                k = (min(e), max(e))
                edges[k] = edges.get(k, 0) + 1
        bad_set = set(bad)
        tris = [t for t in tris if t not in bad_set]
        for (a, b), cnt in edges.items():
            if cnt == 1:
                t = (a, b, i)
                cache[t] = circ(t)
                tris.append(t)
    out = np.array([t for t in tris if max(t) < n], dtype=np.int64).reshape(-1, 3)
    # drop zero-area slivers that tolerance can leave behind
    if len(out):
        a, b, cc = pts[out[:, 0]], pts[out[:, 1]], pts[out[:, 2]]
        area = 0.5 * np.abs((b[:, 0] - a[:, 0]) * (cc[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (cc[:, 0] - a[:, 0]))
        out = out[area > 1e-14 * span * span]
    return out


class Sampling:
    """A list of measured directions on the upper hemisphere.

    Parameters
    ----------
    theta, phi : array_like, shape (N,)
        Polar angle and azimuth in radians.
    name : str
        ``ubo2003``, ``ubo2014`` or anything descriptive.
    """

    def __init__(self, theta, phi, name="custom", source=None):
        theta = np.asarray(theta, dtype=np.float64).ravel()
        phi = np.asarray(phi, dtype=np.float64).ravel()
        if theta.shape != phi.shape:
            raise BTFError("θ and φ lists differ in length", source)
        check_dims(source, n_directions=len(theta))
        if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(phi))):
            raise BTFError("direction angles contain NaN/Inf", source)
        if np.any(theta < -1e-9) or np.any(theta > np.pi / 2 + 1e-6):
            raise BTFError("direction θ outside [0°, 90°]", source)
        self.theta = np.clip(theta, 0.0, np.pi / 2)
        self.phi = np.where(self.theta < 1e-9, 0.0, np.mod(phi, 2 * np.pi))
        self.name = name
        v = self.vectors
        if len(v) > 1:
            g = v @ v.T
            np.fill_diagonal(g, -2)
            i, j = np.unravel_index(np.argmax(g), g.shape)
            if g[i, j] > math.cos(DUPLICATE_TOL):
                raise BTFError(f"duplicate direction: #{i} and #{j} are both "
                               f"(θ {np.degrees(self.theta[i]):.3f}°, φ {np.degrees(self.phi[i]):.3f}°)", source)

    # -- constructors -------------------------------------------------------
    @classmethod
    def from_rings(cls, rings, name):
        th, ph = [], []
        for t, count, off in rings:
            for k in range(count):
                th.append(t * DEG)
                ph.append((off + 360.0 * k / count) * DEG if count > 1 else 0.0)
        return cls(th, ph, name=name)

    @classmethod
    def ubo2003(cls):
        """The 81-direction UBO2003 / UTIA / ATRIUM sampling."""
        return cls.from_rings(UBO2003_RINGS, "ubo2003")

    @classmethod
    def ubo2014(cls):
        """The 151-direction UBO2014 dome sampling."""
        return cls.from_rings(UBO2014_RINGS, "ubo2014")

    @classmethod
    def from_degrees(cls, theta_deg, phi_deg, name="custom", source=None):
        return cls(np.radians(theta_deg), np.radians(phi_deg), name=name, source=source)

    @classmethod
    def from_vectors(cls, vecs, name="custom", source=None):
        vecs = np.asarray(vecs, dtype=np.float64).reshape(-1, 3)
        if np.any(np.linalg.norm(vecs, axis=1) < 1e-9):
            raise BTFError("zero-length direction vector", source)
        t, p = vec_to_sph(vecs)
        return cls(t, p, name=name, source=source)

    @classmethod
    def named(cls, name):
        try:
            return {"ubo2003": cls.ubo2003, "utia": cls.ubo2003, "ubo2014": cls.ubo2014}[name.lower()]()
        except KeyError:
            raise BTFError(f"unknown sampling {name!r} (ubo2003, utia, ubo2014)") from None

    # -- properties ---------------------------------------------------------
    def __len__(self):
        return len(self.theta)

    def __eq__(self, other):
        return (isinstance(other, Sampling) and len(self) == len(other)
                and np.allclose(self.vectors, other.vectors, atol=1e-6))

    def __repr__(self):
        return f"Sampling({self.name!r}, n={len(self)})"

    @cached_property
    def vectors(self):
        """Unit vectors ``(N, 3)`` in the local frame."""
        return sph_to_vec(self.theta, self.phi)

    @property
    def degrees(self):
        """``(N, 2)`` array of (θ°, φ°)."""
        return np.degrees(np.stack([self.theta, self.phi], axis=1))

    def to_json(self):
        return {"name": self.name, "theta_phi_deg": np.round(self.degrees, 6).tolist()}

    @classmethod
    def from_json(cls, d, source=None):
        a = np.asarray(d["theta_phi_deg"], dtype=np.float64).reshape(-1, 2)
        return cls.from_degrees(a[:, 0], a[:, 1], name=d.get("name", "custom"), source=source)

    @cached_property
    def _proj(self):
        return _project(self.theta, self.phi)

    @cached_property
    def triangles(self):
        """Delaunay triangles ``(T, 3)`` of the directions (empty if N < 3 or collinear)."""
        if len(self) < 3:
            return np.zeros((0, 3), dtype=np.int64)
        return _delaunay(self._proj)

    @cached_property
    def _hull_edges(self):
        t = self.triangles
        if len(t) == 0:
            n = len(self)
            if n == 1:
                return np.zeros((0, 2), dtype=np.int64)
            # collinear: the chain of consecutive points along the line
            order = np.argsort(self._proj @ (self._proj[-1] - self._proj[0] + 1e-12))
            return np.stack([order[:-1], order[1:]], axis=1)
        e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
        e = np.sort(e, axis=1)
        u, cnt = np.unique(e, axis=0, return_counts=True)
        return u[cnt == 1]

    # -- lookups ------------------------------------------------------------
    def nearest(self, dirs):
        """Index of the nearest measured direction for each of ``dirs (..., 3)``."""
        d = np.asarray(dirs, dtype=np.float64)
        shp = d.shape[:-1]
        d = d.reshape(-1, 3)
        d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
        return np.argmax(d @ self.vectors.T, axis=1).reshape(shp)

    def interp_weights(self, dirs, cosine=False):
        """Barycentric interpolation for any directions.

        Parameters
        ----------
        dirs : array_like, shape (..., 3)
            Directions in the local frame; those below the horizon are folded
            to θ = 90°.
        cosine : bool
            The directions are lights of a cosine-included BTF: inside the hull of
            the measured directions the weights become ``w_i cos θ_q / cos θ_i``
            (the cosine-free part interpolated, the query's cosine put back; see the
            module docstring). Measured directions keep weight exactly 1 on themselves;
            beyond the hull the weights are those of the nearest hull point; a vertex
            at θ > ``COSINE_MIN_DEG`` keeps factor 1.

        Returns
        -------
        idx : int64 array, shape (..., 3)
            Measured direction indices.
        w : float64 array, shape (..., 3)
            Weights ≥ 0 summing to 1 (``cosine``: summing to cos θ_q / Σ w_i cos θ_i
            of the plain weights, which is within a few % of 1 between rings 15° apart).
        """
        d = np.asarray(dirs, dtype=np.float64)
        shp = d.shape[:-1]
        d = d.reshape(-1, 3)
        th, ph = vec_to_sph(d)
        q = _project(th, ph)
        n = len(q)
        idx = np.zeros((n, 3), dtype=np.int64)
        w = np.zeros((n, 3), dtype=np.float64)
        if len(self) == 1:
            w[:, 0] = 1.0
            return idx.reshape(shp + (3,)), w.reshape(shp + (3,))
        P = self._proj
        tris = self.triangles
        done = np.zeros(n, dtype=bool)
        if len(tris):
            A, B, C = P[tris[:, 0]], P[tris[:, 1]], P[tris[:, 2]]
            v0, v1 = B - A, C - A
            den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
            for s in range(0, n, 4096):
                qq = q[s:s + 4096, None, :] - A[None]
                b1 = (qq[..., 0] * v1[None, :, 1] - v1[None, :, 0] * qq[..., 1]) / den
                b2 = (v0[None, :, 0] * qq[..., 1] - qq[..., 0] * v0[None, :, 1]) / den
                b0 = 1 - b1 - b2
                m = np.minimum(np.minimum(b0, b1), b2)
                best = np.argmax(m, axis=1)
                r = np.arange(len(best))
                inside = m[r, best] >= -1e-9
                sel = np.nonzero(inside)[0] + s
                t = best[inside]
                idx[sel] = tris[t]
                ww = np.stack([b0[inside, t], b1[inside, t], b2[inside, t]], axis=1)
                ww = np.clip(ww, 0, None)
                ww = ww / ww.sum(axis=1, keepdims=True)
                if cosine:
                    ww = _cosine_weights(ww, np.cos(self.theta)[tris[t]], np.cos(th[sel]))
                w[sel] = ww
                done[sel] = True
        rest = np.nonzero(~done)[0]
        if len(rest):
            E = self._hull_edges
            a, b = P[E[:, 0]], P[E[:, 1]]
            ab = b - a
            L2 = np.maximum((ab ** 2).sum(1), 1e-300)
            qq = q[rest, None, :]
            t = np.clip(((qq - a[None]) * ab[None]).sum(-1) / L2[None], 0, 1)
            proj = a[None] + t[..., None] * ab[None]
            dist = ((qq - proj) ** 2).sum(-1)
            e = np.argmin(dist, axis=1)
            tt = t[np.arange(len(rest)), e]
            idx[rest, 0] = E[e, 0]
            idx[rest, 1] = E[e, 1]
            idx[rest, 2] = E[e, 1]
            w[rest, 0] = 1 - tt
            w[rest, 1] = tt
            if cosine:
                # the value at the nearest hull point (its θ is its radius in this projection): continuous
                # with the inside, where the same point gets the same weights
                pp = proj[np.arange(len(rest)), e]
                w[rest] = _cosine_weights(w[rest], np.cos(self.theta)[idx[rest]], np.cos(np.hypot(pp[:, 0], pp[:, 1])))
        # a measured direction gets exactly weight 1 on itself
        return idx.reshape(shp + (3,)), w.reshape(shp + (3,))


COSINE_MIN_DEG = 85.0      # measured lights beyond this θ keep factor 1 in the cosine-weighted interpolation


def _cosine_weights(w, cos_vertices, cos_query):
    """Plain barycentric weights ``w (N, 3)`` of the measured directions with ``cos θ_i (N, 3)`` -> weights of
    the cosine-free part with the query's ``cos θ_q (N,)`` put back: ``w_i cos θ_q / cos θ_i``.

    The factor is per vertex, so the weights stay continuous across the triangles' shared edges. A vertex
    at θ_i > ``COSINE_MIN_DEG`` keeps factor 1 (its value, ~0 with the cosine included, says little about
    the cosine-free part, and dividing by its cosine would amplify its noise). Rows with a weight of 1 (a measured direction) are returned as they
    are: measured pairs decode exactly as before."""
    floor = math.cos(math.radians(COSINE_MIN_DEG))
    f = np.where(cos_vertices >= floor, np.maximum(cos_query, 0.0)[:, None] / np.maximum(cos_vertices, floor), 1.0)
    keep = w.max(axis=1) >= 1.0 - 1e-9
    return np.where(keep[:, None], w, w * f)


# ---------------------------------------------------------------------------
# direction lookup images (hemi-octahedral map), read by the renderers and the closure fit
# ---------------------------------------------------------------------------

def octa_encode(dirs):
    """Local directions ``(..., 3)`` -> map coordinates (u, v) in [0, 1]² (Blender UV, v up)."""
    d = np.asarray(dirs, dtype=np.float64)
    z = np.maximum(d[..., 2], 0.0)
    s = np.abs(d[..., 0]) + np.abs(d[..., 1]) + z
    s = np.where(s == 0, 1.0, s)
    px, py = d[..., 0] / s, d[..., 1] / s
    return (px + py + 1) * 0.5, (px - py + 1) * 0.5


def octa_texel(dirs, n):
    """Local directions -> (row, col) of the n×n lookup image (row 0 = top)."""
    u, v = octa_encode(dirs)
    col = np.clip(np.floor(u * n), 0, n - 1).astype(np.int64)
    row = np.clip(np.floor((1 - v) * n), 0, n - 1).astype(np.int64)
    return row, col


def octa_texel_dirs(n):
    """Unit directions ``(n, n, 3)`` at the lookup texel centres."""
    c = np.arange(n) + 0.5
    a = (2 * c / n - 1)[None, :]
    b = (1 - 2 * c / n)[:, None]
    px, py = (a + b) / 2, (a - b) / 2
    z = np.maximum(1 - np.abs(px) - np.abs(py), 0.0)
    d = np.stack(np.broadcast_arrays(px, py, z), axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)
