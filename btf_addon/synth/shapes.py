"""Test and demo surfaces for synthesis over meshes, in numpy (no Blender): a bevelled box with a
smart-UV-like atlas (issue 22 item 5's rounded cube)."""
from __future__ import annotations

import numpy as np

from .atlas import Mesh

# the six sides: (normal axis, sign, u axis, v axis) with u × v = the outward normal
_SIDES = ((2, 1, 0, 1), (2, -1, 1, 0), (1, -1, 0, 2), (1, 1, 2, 0), (0, 1, 1, 2), (0, -1, 2, 1))


def rounded_box(size=1.0, radius=0.1, flat=3, bevel=2, turns=(1, 2, 3, 3, 0, 0), margin=0.02):
    """A cube of side ``size`` with edges and corners rounded by ``radius`` (a bevel: cylinders and sphere
    octants), ``flat`` quads across each flat side and ``bevel`` across each half bevel, triangulated,
    outward winding, welded.

    Its UVs are laid out as Blender's Smart UV Project lays out such a cube: one island per side (the
    side and the half bevels around it, projected on the side's plane, so the rounded parts are
    foreshortened), each island turned by ``turns[i]`` × 90° (Smart UV turns islands to pack them), the
    six islands at one scale in a 3 × 2 grid inside [0, 1]², ``margin`` apart. Returns an ``atlas.Mesh``;
    its ``path`` says what it is.
    """
    h = 0.5 * float(size)
    r = float(radius)
    if not 0 < r < h:
        raise ValueError("the radius must be in (0, size/2)")
    # grid coordinates across a side: the bevel's points at uniform angles, the flat part uniform
    ang = np.linspace(0.0, np.pi / 4, bevel + 1)[1:]
    inner = h - r
    g = np.concatenate([-(inner + r * np.tan(ang[::-1])), np.linspace(-inner, inner, flat + 1),
                        inner + r * np.tan(ang)])
    P, F, UV = [], [], []
    cell = 2 * h + 2 * r + margin
    scale = 1.0 / (3 * cell)
    for i, (ax, sg, ua, va) in enumerate(_SIDES):
        A, B = np.meshgrid(g, g)
        p = np.zeros(A.shape + (3,))
        p[..., ax] = sg * h
        p[..., ua], p[..., va] = A, B
        c = np.clip(p, -inner, inner)
        d = p - c
        q = c + r * d / np.linalg.norm(d, axis=-1, keepdims=True)
        n = len(g)
        base = sum(len(x) for x in P)
        P.append(q.reshape(-1, 3))
        # planar projection on the side's plane, turned, placed in the side's grid cell
        proj = np.stack([q[..., ua], q[..., va]], -1).reshape(-1, 2)
        k = int(turns[i]) % 4
        co, si = [(1, 0), (0, 1), (-1, 0), (0, -1)][k]
        proj = proj @ np.array([[co, si], [-si, co]])
        col, row = i % 3, i // 3
        proj = (proj + cell / 2 + np.array([col, row]) * cell) * scale
        for j in range(n - 1):
            for m in range(n - 1):
                a = j * n + m
                for tri in ((a, a + 1, a + n + 1), (a, a + n + 1, a + n)):
                    F.append([base + t for t in tri])
                    UV.append(proj[list(tri)])
    P = np.concatenate(P)
    F = np.array(F, dtype=np.int64)
    UV = np.array(UV, dtype=np.float64)
    # outward winding (u × v = the normal by construction; checked against the centre)
    e = np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]])
    flip = (e * P[F].mean(axis=1)).sum(1) < 0
    F[flip] = F[flip][:, ::-1]
    UV[flip] = UV[flip][:, ::-1]
    key, inv = np.unique(np.round(P, 9), axis=0, return_inverse=True)
    return Mesh(key, inv.ravel()[F], UV, f"rounded box {size:g} r {radius:g} (smart-UV-like islands)")
