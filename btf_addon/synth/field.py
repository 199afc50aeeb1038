"""A direction field over a mesh's charts that stays continuous across chart borders (issue 22 item 5). Pure numpy.

Synthesis over an atlas places the sample rigidly in each chart (``charts.synthesize_atlas``): one angle
``α`` per chart (texel space, from +u towards +v), the direction of the sample's x axis. Choosing each
chart's α alone (``frames.chart_angles``: a world direction projected on the chart; α = 0 without one)
leaves the sample turning at chart borders wherever the charts' UVs are turned against each other (a
smart-UV atlas turns its islands freely) or the direction is normal to a chart (a box's sides for a
direction along its axis). This module chooses the charts' angles *together*:

- **Continuity across a border.** Each chart's content is its sample turned rigidly in texel space, so the
  field runs on across a shared 3-D edge when the edge's two texel-space copies (x right, y towards +v)
  make the same angle with the sample's x axis on both sides: ``arg z_a − α_a = arg z_b − α_b`` (on a
  mirrored chart, ``frames.chart_mirrored``, UV angles turn the other way on the surface: ``s = −1``
  negates both terms). With ``u_c = e^{i s_c α_c}`` that reads ``u_b = u_a · ẑ_b / ẑ_a`` (``ẑ`` the unit
  edge direction, conjugated where ``s = −1``): linear in ``u``. The same condition lays the two copies of
  the border parallel once each chart is turned by its α, which is what ``charts.unfold_layout`` needs.
  A whole border's rotation is the length-weighted sum over its edges (its modulus ÷ its length says how
  rigid the border is).
- **A spanning tree.** The angles are carried chart to chart from a root over a maximum spanning tree of
  the chart graph (Prim's, longest and most rigid borders first), so every tree border is continuous
  exactly and the jumps a closed surface must have (a vector field on a sphere-like surface has
  singularities) are left on the other borders, whole, instead of being spread thin over all of them.
- **Data.** A chart where the given world direction projects well (``frames.chart_angles``' strength:
  the length of the area-weighted mean projected unit vector ≥ ``RELIABLE`` × the chart's area) is a
  root candidate (the strongest first) and keeps exactly the projected angle as a root; the others (a box
  side the direction is normal to; a bevel's two halves cancel) take the angle carried over the tree; a
  reliable chart takes the carried angle too when it is within ``SNAP_DEG`` of its projected one (the
  direction defines it only to the projection's averaging), else keeps the projection. Without a
  direction (``field="smooth"``) the largest chart of every connected piece is the root and keeps its UV
  axis (α = 0).

The field is one vector (not a line) field: the BTF's angular frame turns with it, and an anisotropic
ABRDF is not symmetric under 180° in general. ``border_jumps`` measures the result in world space, through
each face's full UV Jacobian (not the rigid model above): per cross-chart edge, the angle between the
sample's x axis on the two sides after unfolding one face onto the other about the edge.
"""
from __future__ import annotations

import numpy as np

from ..errors import BTFError
from . import atlas as A
from .frames import _unit_directions, chart_angles, chart_mirrored, face_frames

RELIABLE = 0.15          # a chart keeps its projected direction when the projection is at least this strong
FIELDS = ("uv", "smooth")
SNAP_DEG = 5.0           # a chart the direction defines takes the continuous angle when within this of it


def face_bases(mesh):
    """Per face: an orthonormal tangent frame ``e1, e2`` ``(F, 3)`` (``e1`` along the first edge,
    ``e2 = N × e1``) and the unit normal ``N`` ``(F, 3)`` of the winding."""
    p = mesh.positions[mesh.faces]
    e1 = p[:, 1] - p[:, 0]
    n = np.cross(e1, p[:, 2] - p[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    e1 /= np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-300)
    return e1, np.cross(n, e1), n


def _edge_terms(mesh, cof, W, H, sign):
    """Cross-chart shared edges: ``(chart a, chart b, rotation, length)``: ``rotation`` (complex, unit) carries
    chart a's unknown ``u_a`` to the ``u_b`` that lays the edge's two texel-space copies parallel once each
    chart is turned by its α (module docstring); ``length`` in mesh units."""
    faces, corners = A.shared_edges(mesh)
    ca, cb = cof[faces[:, 0]], cof[faces[:, 1]]
    cross = ca != cb
    faces, corners, ca, cb = faces[cross], corners[cross], ca[cross], cb[cross]
    P = mesh.positions[mesh.faces]
    length = np.linalg.norm(P[faces[:, 0], corners[:, 0, 1]] - P[faces[:, 0], corners[:, 0, 0]], axis=1)
    uv = mesh.uvs[faces[:, :, None], corners]                       # (E, side, end, 2)
    d = uv[:, :, 1] - uv[:, :, 0]
    z = d[..., 0] * float(W) + 1j * d[..., 1] * float(H)            # texel space, y up (towards +v)
    z = z / np.where(np.abs(z) > 0, np.abs(z), 1.0)
    # on a mirrored chart a UV angle γ lies on the surface at −γ: its edge angle counts with the sign s
    za = np.where(sign[ca] > 0, z[:, 0], np.conj(z[:, 0]))
    zb = np.where(sign[cb] > 0, z[:, 1], np.conj(z[:, 1]))
    return ca, cb, zb / np.where(np.abs(za) > 0, za, 1.0), length


def _pair_transport(ca, cb, rot, w):
    """Per ordered chart pair (a, b) sharing a border: ``[T, L]``: ``T`` complex, the length-weighted sum
    over the border's edges of the rotation carrying ``u_a`` to ``u_b``, and the border's length ``L``.
    ``|T| / L`` ≤ 1 is how rigid the border is (1: every edge agrees)."""
    pairs = {}
    for a, b, r, l in zip(ca.tolist(), cb.tolist(), rot, w):
        for x, y, z in ((a, b, r), (b, a, np.conj(r))):
            acc = pairs.setdefault((x, y), [0j, 0.0])
            acc[0] += l * z
            acc[1] += l
    return pairs


def chart_field(mesh, chart_of_face, n_charts, W, H, direction=None, field="uv", reliable=RELIABLE,
                snap_deg=SNAP_DEG):
    """Per-chart angle ``α`` (radians, texel space, +u towards +v) of the sample's x axis, chosen together
    over the charts (module docstring).

    ``direction``: a world vector (3,), one per face (F, 3), or None. ``field``: ``"uv"`` (no direction:
    every α = 0, the UV u axis, as ``frames.chart_angles``) or ``"smooth"`` (no direction: continuous across
    the borders of a spanning tree of the charts, grown from the largest chart of each connected piece,
    which keeps α = 0).
    With a direction (either field), the tree grows from the chart the direction defines best; a chart
    it reaches takes the angle continuous with its parent where the direction is weak there (strength <
    ``reliable``) or where that angle is within ``snap_deg`` of the projected one, else the projected one.
    Returns ``(angles (n,), info)``: ``info`` holds ``aligned`` bool (n,) (the direction projects on the
    chart at all), ``from_data`` bool (n,) (α is the projected angle or a root's, not carried over a
    border), ``parent`` int (n,) (the chart it was carried from, −1), ``strength`` (n,).
    """
    import heapq

    if field not in FIELDS:
        raise BTFError(f"unknown direction field {field!r} ({', '.join(FIELDS)})", mesh.path)
    cof = np.asarray(chart_of_face, dtype=np.int64)
    angles, aligned = chart_angles(mesh, cof, n_charts, W, H, direction)
    parent = np.full(n_charts, -1, dtype=np.int64)
    strength = np.zeros(n_charts)
    if direction is None and field == "uv":
        return angles, {"aligned": aligned, "from_data": np.ones(n_charts, bool), "parent": parent,
                        "strength": strength}
    area = np.zeros(n_charts)
    np.add.at(area, cof, A.face_areas(mesh.positions, mesh.faces))
    if direction is not None:
        strength = _strength(mesh, cof, n_charts, W, H, direction, area)
    good = aligned & (strength >= reliable) if direction is not None else np.zeros(n_charts, bool)
    s = np.where(chart_mirrored(mesh, cof, n_charts), -1, 1)
    ca, cb, rot, length = _edge_terms(mesh, cof, W, H, s)
    pairs = _pair_transport(ca, cb, rot, length)
    nbrs = {}
    for (a, b), (T, L) in pairs.items():
        nbrs.setdefault(a, []).append((b, T))
    u = np.exp(1j * s * angles)                      # the charts' unknowns (module docstring)
    done = np.zeros(n_charts, bool)
    from_data = np.zeros(n_charts, bool)
    snap = np.cos(np.radians(snap_deg))
    # roots, best first: the direction's strongest charts (area × strength), then the largest ones
    for root in np.lexsort((-area, -(area * strength * good))):
        if done[root]:
            continue
        done[root], from_data[root] = True, True
        heap = []

        def grow(a):
            for b, T in nbrs.get(int(a), ()):
                if not done[b] and abs(T) > 0:
                    # a long, rigid border first: |T| is its length × its edges' agreement
                    heapq.heappush(heap, (-abs(T), int(a), int(b)))
        grow(root)
        while heap:
            _, a, b = heapq.heappop(heap)
            if done[b]:
                continue
            T = pairs[(a, b)][0]
            carried = u[a] * T / abs(T)
            if good[b] and np.real(carried * np.conj(u[b])) < snap:
                from_data[b] = True                  # the direction is clear here and disagrees: it wins
            else:
                u[b] = carried
                parent[b] = a
            done[b] = True
            grow(b)
    out = np.where(from_data, angles, s * np.angle(u))
    return out, {"aligned": aligned, "from_data": from_data, "parent": parent, "strength": strength}


def _strength(mesh, cof, n, W, H, direction, area):
    """Length of the area-weighted mean of the direction's projected unit vectors in texel space ÷ the
    chart's area (0..1): how well ``direction`` defines one angle on each chart."""
    dPdu, dPdv, n_f = face_frames(mesh)
    d = _unit_directions(direction, mesh.n_faces)
    dt = d - (n_f * d).sum(1)[:, None] * n_f
    J = np.stack([dPdu, dPdv], axis=2)
    ab = np.nan_to_num(np.einsum("fij,fj->fi", np.linalg.pinv(J), dt))
    vec = np.stack([ab[:, 0] * W, ab[:, 1] * H], axis=1)
    norm = np.linalg.norm(vec, axis=1)
    unit = vec / np.where(norm > 0, norm, 1.0)[:, None]
    wgt = A.face_areas(mesh.positions, mesh.faces) * np.linalg.norm(dt, axis=1)
    acc = np.zeros((n, 2))
    np.add.at(acc, cof, unit * wgt[:, None])
    return np.linalg.norm(acc, axis=1) / np.maximum(area, 1e-300)


def border_jumps(mesh, chart_of_face, W, H, angles):
    """The sample's x axis across chart borders, in world space: per cross-chart shared edge the angle
    (degrees, −180..180] between the x axis on its two sides after unfolding one face onto the other
    about the edge (0 = continuous). ``angles``: the charts' UV angles α (texel space; a mirrored chart's
    sample x axis is still at UV angle α, ``charts`` step 7).

    Returns a dict: ``edges``, ``length`` (total border length, mesh units), ``mean_deg`` (length-weighted
    mean |jump|), ``median_deg``, ``max_deg``, ``line_mean_deg`` (the same for the rib *line*, jumps taken
    modulo 180°), ``over_10deg`` (fraction of the border length jumping by more than 10°), and ``per_edge``
    (jumps, degrees, and their edges' chart pairs and lengths).
    """
    cof = np.asarray(chart_of_face, dtype=np.int64)
    angles = np.asarray(angles, dtype=np.float64)
    dPdu, dPdv, _ = face_frames(mesh)
    e1, e2, _ = face_bases(mesh)
    faces, corners = A.shared_edges(mesh)
    cross = cof[faces[:, 0]] != cof[faces[:, 1]]
    faces, corners = faces[cross], corners[cross]
    out = {"edges": int(len(faces)), "length": 0.0, "mean_deg": None, "median_deg": None, "max_deg": None,
           "line_mean_deg": None, "over_10deg": None}
    if not len(faces):
        return out
    P = mesh.positions[mesh.faces]
    f0 = faces[:, 0]
    vec = P[f0, corners[:, 0, 1]] - P[f0, corners[:, 0, 0]]
    length = np.linalg.norm(vec, axis=1)
    rel = []
    for side in (0, 1):
        f = faces[:, side]
        a = angles[cof[f]]
        w = dPdu[f] * (np.cos(a) / W)[:, None] + dPdv[f] * (np.sin(a) / H)[:, None]
        ang = np.arctan2((w * e2[f]).sum(1), (w * e1[f]).sum(1))
        phi = np.arctan2((vec * e2[f]).sum(1), (vec * e1[f]).sum(1))
        rel.append(ang - phi)
    jump = np.degrees(np.angle(np.exp(1j * (rel[0] - rel[1]))))
    absj = np.abs(jump)
    line = np.minimum(absj, 180.0 - absj)
    wsum = float(length.sum())
    order = np.argsort(absj)
    cum = np.cumsum(length[order])
    out.update(length=wsum, mean_deg=float((absj * length).sum() / wsum),
               median_deg=float(absj[order][np.searchsorted(cum, 0.5 * wsum)]), max_deg=float(absj.max()),
               line_mean_deg=float((line * length).sum() / wsum),
               over_10deg=float(length[absj > 10.0].sum() / wsum),
               per_edge={"jump_deg": jump, "charts": np.stack([cof[faces[:, 0]], cof[faces[:, 1]]], 1),
                         "length": length})
    return out
