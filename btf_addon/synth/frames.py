"""The surface frame of each face and chart of a UV-mapped mesh: the UV Jacobian per face, the angle a world
direction takes in each chart's texel space, the mesh's own UV tangents and which charts are mirrored.

The geometry both the chart layout (``charts``) and the direction field across charts (``field``) stand on.
"""
from __future__ import annotations

import numpy as np

from ..errors import BTFError
from . import atlas as A


def face_frames(mesh):
    """Per-face UV Jacobian: ``dPdu``, ``dPdv`` float64 ``(F, 3)`` (mesh units per UV unit), normals ``(F, 3)``."""
    p = mesh.positions[mesh.faces]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    t = mesh.uvs
    d1, d2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    det = np.where(np.abs(det) > 1e-300, det, np.nan)
    dPdu = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) / det[:, None]
    dPdv = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) / det[:, None]
    n = np.cross(e1, e2)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return dPdu, dPdv, n


def chart_angles(mesh, chart_of_face, n_charts, W, H, direction=None):
    """Per-chart angle ``α`` (radians, texel space, from +u towards +v) the sample's x axis must take.

    ``direction``: world vector (3,), one per face ``(F, 3)`` (a field: e.g. ``face_tangents`` of the mesh's
    own UVs), or None (every α = 0). Returns ``(angles (n_charts,), aligned (n_charts,) bool)``;
    ``aligned`` is False for a chart the direction is normal to everywhere (α = 0 there).
    """
    angles = np.zeros(n_charts)
    aligned = np.zeros(n_charts, dtype=bool)
    if direction is None:
        return angles, aligned
    dPdu, dPdv, n = face_frames(mesh)
    d = _unit_directions(direction, mesh.n_faces)
    if np.asarray(direction).shape == (3,):
        # one vector: the same products as before per-face fields existed (bit for bit: exact turns stay)
        dt = d[0][None, :] - (n @ d[0])[:, None] * n             # projection on each face's tangent plane
    else:
        dt = d - (n * d).sum(1)[:, None] * n
    J = np.stack([dPdu, dPdv], axis=2)                           # (F, 3, 2)
    ab = np.einsum("fij,fj->fi", np.linalg.pinv(J), dt)          # the UV step along dt: (F, 2) = (du, dv)
    ab = np.nan_to_num(ab)
    vec = np.stack([ab[:, 0] * W, ab[:, 1] * H], axis=1)          # texel space, +y up (towards +v)
    norm = np.linalg.norm(vec, axis=1)
    unit = vec / np.where(norm > 0, norm, 1.0)[:, None]
    wgt = A.face_areas(mesh.positions, mesh.faces) * np.linalg.norm(dt, axis=1)
    acc = np.zeros((n_charts, 2))
    np.add.at(acc, chart_of_face, unit * wgt[:, None])
    tot = np.zeros(n_charts)
    np.add.at(tot, chart_of_face, A.face_areas(mesh.positions, mesh.faces))
    strength = np.linalg.norm(acc, axis=1)
    aligned = strength > 1e-9 * np.maximum(tot, 1e-300)
    angles = np.where(aligned, np.arctan2(acc[:, 1], acc[:, 0]), 0.0)
    return angles, aligned


def _unit_directions(direction, n_faces):
    """A world direction (3,) or one per face (F, 3) -> unit vectors ``(F, 3)`` (a zero face vector stays 0:
    no direction there); BTFError for anything else."""
    d = np.asarray(direction, dtype=np.float64)
    if d.shape == (3,):
        nd = np.linalg.norm(d)
        if not np.isfinite(nd) or nd == 0:
            raise BTFError(f"the direction {tuple(direction)} is not a nonzero finite vector")
        return np.broadcast_to(d / nd, (int(n_faces), 3))
    if d.shape != (int(n_faces), 3) or not np.all(np.isfinite(d)) or not np.any(d):
        raise BTFError(f"a direction field must be finite (faces, 3) = ({n_faces}, 3), not all zero; got "
                       f"shape {d.shape}")
    nd = np.linalg.norm(d, axis=1, keepdims=True)
    return d / np.where(nd > 0, nd, 1.0)


def face_tangents(mesh):
    """The UV tangent ``∂P/∂u`` of every face of ``mesh``'s own UVs, unit ``(F, 3)`` (0 on a face whose UVs
    are degenerate): the direction field "the mesh's own tangents", to carry onto new UVs."""
    dPdu = np.nan_to_num(face_frames(mesh)[0])
    nd = np.linalg.norm(dPdu, axis=1, keepdims=True)
    return dPdu / np.where(nd > 0, nd, 1.0)


def chart_mirrored(mesh, chart_of_face, n_charts):
    """bool ``(n_charts,)``: the charts whose UV map is mirrored against the surface (det of the UV→surface
    Jacobian < 0 against the face normal of the winding, ``(∂P/∂u × ∂P/∂v) · N < 0``: the same sign as the
    signed UV area). A chart that mixes both (a folded island) is mirrored where most of its UV area is."""
    signed = np.zeros(n_charts)
    np.add.at(signed, chart_of_face, A.uv_areas(mesh.uvs))
    return signed < 0
