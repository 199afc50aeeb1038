"""Synthesis over a UV atlas, chart by chart (issue 9 §2): orientation, gutters, seam report. Pure numpy.

Pipeline (``synthesize_atlas``):

1. **Charts**: the atlas's connected UV islands (``atlas.charts_of``) rasterized at texel centres.
2. **Orientation**: per chart, the angle ``α`` (texel space, counter-clockwise from the chart's ``+u`` axis
   towards ``+v``) of the direction the sample's x axis must follow: a world direction projected on each
   face's tangent plane and expressed through the face's UV Jacobian ``[∂P/∂u ∂P/∂v]`` (the renderers'
   tangent is ``∂P/∂u``: the UV Tangent node), averaged over the chart weighted by the projected length ×
   face area; no direction given, ``α = 0`` (the sample's x axis along ``u``).
3. **Per-chart synthesis**: each chart's texels, rotated by ``-α`` about the chart's centre (nearest texel;
   exact for multiples of 90°; a mirrored chart's also flipped, step 7), span a rectangle, its *region*;
   regions are packed side by side into one canvas which the chosen method synthesizes once. A chart texel takes the source of its rotated position
   in its own region, so no texel takes its source from another chart's region, and every region is as
   coherent as the method makes its canvas.
4. **Gutters**: ``gutter`` rings of texels around the charts take the source (and the chart) of the
   nearest chart texel (8-neighbour dilation), so a bilinear or MIP filter at a chart's border reads the
   chart's own sources; texels beyond the gutters hold source (0, 0) and chart -1.
5. **Seams**: every 3-D edge shared by faces of two charts is sampled along its length (about one sample
   per texel) in both charts; the appearance distance between the two sides' sources is the seam error.
   ``energy`` is its mean square divided by the sample's own mean squared neighbour difference (as
   ``metrics.seam_figures``: ≈ 1 means a step across the seam is like one texel step inside the sample).

6. **Frame angle**: over own UVs the content is rotated, so the renderers must turn the BTF's angular
   frame with it: ``frame_angle`` holds every texel's chart frame angle (``α``; ``−α`` on a mirrored chart,
   step 7; gutters their chart's, 0 beyond), which ``synth --mesh`` writes into ``idmap.exr`` channel A and every renderer reads at the map fetch: the
   ABRDF is evaluated in the frame ``x' = cos α · T + sin α · B`` (``T`` the UV tangent ``∂P/∂u``, ``B =
   N × T``), i.e. at azimuths ``φ − α`` (``render.coverage_images``).

7. **Mirrored charts** (own UVs flipped in ``u`` or ``v``: the UV→surface Jacobian ``[∂P/∂u ∂P/∂v]`` has
   det < 0 against the face normal ``N`` of the winding, i.e. the chart's signed UV area is negative). Every
   renderer builds its frame from the UV tangent alone: ``T`` = normalized ``∂P/∂u`` (OSL's and the node
   groups' Tangent node, the reference's ``u`` axis), ``B = N × T`` — the tangent's sign bit is never read.
   On a mirrored chart ``+v`` therefore maps to ``−B``: a vector at UV angle ``γ`` (from ``+u`` towards
   ``+v``) lies on the surface at angle ``−γ`` from ``T`` towards ``B``, and UV space's counter-clockwise
   turns are clockwise ones on the surface. Placed as on an unmirrored chart (sample x at UV angle ``α``,
   sample y at ``α + 90°``), the sample would sit on the surface mirrored (its y axis along ``−(N × x)``)
   and its x axis at ``−α``, while the renderers turn the frame by ``+α`` — the anisotropic ABRDF read
   ``2α`` off, and with the wrong handedness. Renderers that only ROTATE the frame (T, B, N) by the map's
   angle need both fixed on the synthesis side, which is exact:

   * the sample is placed **mirrored in UV space**: its x axis still at UV angle ``α`` (so on the surface
     it follows the direction), its y axis at UV angle ``α − 90°`` (the region's rows flipped before the
     UV-space rotation): on the surface its y axis is then ``N × x``, the measured handedness;
   * the frame angle written (``frame_angle``, ``charts[i]["angle_deg"]``) is the angle in the renderers'
     (T, B) frame, ``−α``: ``x' = cos α · T − sin α · B`` is the sample's x axis on the surface and
     ``y' = N × x'`` its y axis, so the rotated frame is exactly the sample's measured frame.

   Unmirrored charts are unchanged (their UV angle is their frame angle). Without a direction (α = 0) a
   mirrored chart is still flipped (frame angle 0): the sample keeps its handedness there too, as on new
   UVs (repack, xatlas) whose islands kept a mirror. ``charts[i]`` records ``mirrored`` and the UV-space
   ``uv_angle_deg`` beside ``angle_deg``.

New UVs (``prepare_atlas`` with a direction: repacked islands, xatlas) are turned in UV chart by chart
instead, so ``∂P/∂u`` — the BTF's angular x axis in every renderer — follows the direction too and step 2
finds α ≈ 0 (float noise: ``synthesize_atlas(rotate_frame=False)`` leaves it out of ``frame_angle``).
"""
from __future__ import annotations

import numpy as np

from ..errors import BTFError, check_alloc, check_dims
from . import atlas as A
from .frames import _unit_directions, chart_angles, chart_mirrored, face_frames, face_tangents  # noqa: F401

DEFAULT_GUTTER = 2
MIP_ALIGN = 8                       # atlas sides are multiples of this: 3 MIP levels before an odd size
SNAP_RAD = 1e-9                     # angles this close to a multiple of 90° rotate exactly


def _rot(angle):
    """cos, sin of ``angle``, exact for multiples of 90°."""
    q = angle / (np.pi / 2)
    k = np.round(q)
    if abs(q - k) * (np.pi / 2) < SNAP_RAD:
        k = int(k) % 4
        return (1.0, 0.0, -1.0, 0.0)[k], (0.0, 1.0, 0.0, -1.0)[k]
    return float(np.cos(angle)), float(np.sin(angle))


def _dilate(owner, src, canvas_yx, rings):
    """Grow ``owner`` (chart, -1 = none) by ``rings`` 8-neighbour rings, copying the neighbour's source."""
    H, W = owner.shape
    offs = [(0, -1), (0, 1), (-1, 0), (1, 0), (-1, -1), (-1, 1), (1, -1), (1, 1)]
    for _ in range(rings):
        free = owner < 0
        if not free.any():
            break
        new_owner = owner.copy()
        for dy, dx in offs:
            # the neighbour at (y+dy, x+dx) of every texel, -1 past the border
            nb = np.full_like(owner, -1)
            ys = slice(max(0, -dy), H - max(0, dy))
            yd = slice(max(0, dy), H - max(0, -dy))
            xs = slice(max(0, -dx), W - max(0, dx))
            xd = slice(max(0, dx), W - max(0, -dx))
            nb[ys, xs] = owner[yd, xd]
            take = free & (new_owner < 0) & (nb >= 0)
            if take.any():
                yy, xx = np.nonzero(take)
                new_owner[yy, xx] = nb[yy, xx]
                src[yy, xx] = src[yy + dy, xx + dx]
                canvas_yx[yy, xx] = canvas_yx[yy + dy, xx + dx]
        owner = new_owner
    return owner


def seam_report(E, mesh, chart_of_face, idmap_xy, max_samples_per_edge=64):
    """Seam error across chart borders of atlas ID map ``idmap_xy`` ``(H, W, 2)`` (source x, y).

    Returns a dict: ``edges`` (3-D edges shared by two charts), ``samples``, ``energy`` (mean squared
    appearance difference ÷ the sample's mean squared neighbour difference), ``rms`` (RMS appearance
    difference, the appearance space's units), ``per_chart`` {chart: energy of its border samples}.
    """
    H, W = idmap_xy.shape[:2]
    E = np.asarray(E, dtype=np.float64)
    faces, corners = A.shared_edges(mesh)
    cross = chart_of_face[faces[:, 0]] != chart_of_face[faces[:, 1]]
    faces, corners = faces[cross], corners[cross]
    ex = ((E[:, 1:] - E[:, :-1]) ** 2).sum(-1).mean()
    ey = ((E[1:] - E[:-1]) ** 2).sum(-1).mean()
    ref = max(0.5 * (ex + ey), 1e-30)
    out = {"edges": int(len(faces)), "samples": 0, "energy": None, "rms": None, "per_chart": {}}
    if not len(faces):
        return out
    uv = mesh.uvs[faces[:, :, None], corners]                        # (E, side, end, 2)
    tex = A.uv_to_texel(uv, W, H)
    length = np.linalg.norm(tex[:, :, 1] - tex[:, :, 0], axis=-1).max(axis=1)
    n = np.clip(np.ceil(length).astype(np.int64), 2, max_samples_per_edge)
    edge = np.repeat(np.arange(len(faces)), n)
    start = np.cumsum(n) - n
    t = (np.arange(n.sum()) - start[edge] + 0.5) / n[edge]
    pts = tex[edge, :, 0] + (tex[edge, :, 1] - tex[edge, :, 0]) * t[:, None, None]   # (S, side, 2)
    X = np.clip(np.floor(pts[..., 0]).astype(np.int64), 0, W - 1)
    Y = np.clip(np.floor(pts[..., 1]).astype(np.int64), 0, H - 1)
    s = idmap_xy[Y, X]                                                # (S, side, 2) source x, y
    a = E[s[:, 0, 1], s[:, 0, 0]]
    b = E[s[:, 1, 1], s[:, 1, 0]]
    d2 = ((a - b) ** 2).sum(-1)
    out.update(samples=int(d2.size), energy=float(d2.mean() / ref), rms=float(np.sqrt(d2.mean())))
    ch = chart_of_face[faces[edge]]                                   # (S, 2)
    for c in np.unique(ch):
        sel = (ch == c).any(axis=1)
        out["per_chart"][int(c)] = float(d2[sel].mean() / ref)
    return out


LAYOUTS = ("separate", "unfold")
JOIN_SPREAD = 1.0          # texels: the most (length-weighted RMS) a shared border's two sides may disagree
JOIN_SPREAD_REL = 0.005    # in the canvas to be joined, plus this fraction of the border's length in texels
JOIN_OVERLAP = 0.03        # the most of a chart's texels that may fall on texels of its group already placed
JOIN_FILL = 2.5            # a group's rectangle may hold at most this many times its charts' texels


def _rotated(X, Y, centre, angle, flip):
    """Region coordinates (row, column), continuous, of texel-index positions ``X, Y`` of a chart turned by
    ``-angle`` about ``centre`` (its rows flipped for a mirrored chart: step 7)."""
    co, si = _rot(angle)
    X, Y = np.asarray(X, np.float64) - centre[0], np.asarray(Y, np.float64) - centre[1]
    r = X * si + Y * co
    q = X * co - Y * si
    # the region's rows flipped: the sample's y axis at UV angle α − 90°, which a mirrored chart shows on
    # the surface as N × x (its measured handedness; module docstring, step 7)
    return (-r if flip else r), q


def unfold_layout(mesh, chart_of_face, W, H, angles, flipped, centres, rc):
    """Neighbouring charts side by side in the canvas (``synthesize_atlas(layout="unfold")``).

    Each chart's texels, turned by ``-α`` (``rc[c]``: integer region (rows, cols) about its centre), are
    rigid copies of the surface at one scale; where two charts share a 3-D border, the border's points
    have region coordinates on both sides, and shifting one chart by their mean difference lays its copy
    of the border onto the other's (the mean weighted by edge length). Charts are joined greedily, longest
    shared border first, from the largest chart: a join is taken when the border's points then agree
    within ``JOIN_SPREAD`` texels + ``JOIN_SPREAD_REL`` × its length in texels (length-weighted RMS: the
    direction field is continuous there and both sides have the same density; projections that disagree a
    little, as a Smart UV atlas's at a bevel's corners, disagree more at finer atlases), at most
    ``JOIN_OVERLAP`` of the chart falls on texels its group already holds, and the group's rectangle
    stays within ``JOIN_FILL`` × its texels; a chart no join takes starts a group of its own. Each group
    is one rectangle of the canvas, so the method's canvas runs on across every joined border.

    Returns ``(group {chart: group id}, shift {chart: (d_row, d_col)}, joins [(a, b, border length,
    spread)])``.
    """
    import heapq
    cof = np.asarray(chart_of_face, dtype=np.int64)
    faces, corners = A.shared_edges(mesh)
    ca, cb = cof[faces[:, 0]], cof[faces[:, 1]]
    cross = (ca != cb) & np.isin(ca, list(rc)) & np.isin(cb, list(rc))
    faces, corners, ca, cb = faces[cross], corners[cross], ca[cross], cb[cross]
    # border points: the two ends and the middle of every cross-chart edge, in each side's texel indices
    t = np.array([0.0, 0.5, 1.0])
    uv = mesh.uvs[faces[:, :, None], corners]                        # (E, side, end, 2)
    tex = A.uv_to_texel(uv, W, H) - 0.5                              # texel-index coordinates
    pts = tex[:, :, :1] + (tex[:, :, 1:] - tex[:, :, :1]) * t[None, None, :, None]   # (E, side, 3, 2)
    P = mesh.positions[mesh.faces]
    length = np.linalg.norm(P[faces[:, 0], corners[:, 0, 1]] - P[faces[:, 0], corners[:, 0, 0]], axis=1)
    tex_len = np.linalg.norm(tex[:, 0, 1] - tex[:, 0, 0], axis=1)
    diff = {}
    for e in range(len(faces)):
        a, b = int(ca[e]), int(cb[e])
        ra = np.stack(_rotated(pts[e, 0, :, 0], pts[e, 0, :, 1], centres[a], angles[a], flipped[a]), -1)
        rb = np.stack(_rotated(pts[e, 1, :, 0], pts[e, 1, :, 1], centres[b], angles[b], flipped[b]), -1)
        for (x, y, d) in ((a, b, ra - rb), (b, a, rb - ra)):
            acc = diff.setdefault((x, y), [[], [], 0.0, 0.0])
            acc[0].append(d)
            acc[1].append(np.full(len(t), tex_len[e]))
            acc[2] += float(length[e])
            acc[3] += float(tex_len[e])
    pair = {}
    for k, (ds, ws, L, Lt) in diff.items():
        # weighted by the edges' lengths: a bevelled corner's many short edges (where the charts' projections
        # disagree most) must not pull the shift off the long straight edge
        d, w = np.concatenate(ds), np.concatenate(ws) + 1e-12
        m = (d * w[:, None]).sum(0) / w.sum()
        spread = float(np.sqrt((((d - m) ** 2).sum(1) * w).sum() / w.sum()))
        pair[k] = (m, spread, L, JOIN_SPREAD + JOIN_SPREAD_REL * Lt)
    size = {c: len(r) for c, (r, _) in rc.items()}
    order = sorted(rc, key=lambda c: -size[c])
    group, shift, joins = {}, {}, []
    keys, box, count = {}, {}, {}

    def key(c, s):
        r, q = rc[c]
        return (r + s[0] + (1 << 24)) * (1 << 26) + (q + s[1] + (1 << 24))

    for seed in order:
        if seed in group:
            continue
        group[seed], shift[seed] = seed, (0, 0)
        keys[seed] = np.unique(key(seed, (0, 0)))
        r, q = rc[seed]
        box[seed] = [int(r.min()), int(q.min()), int(r.max()), int(q.max())]
        count[seed] = size[seed]
        heap = []

        def push(a):
            for (x, y), (m, spread, L, _) in pair.items():
                if x == a and y not in group:
                    heapq.heappush(heap, (-L, x, y))
        push(seed)
        while heap:
            negL, a, b = heapq.heappop(heap)
            if b in group:
                continue
            m, spread, L, limit = pair[(a, b)]
            if spread > limit:
                continue
            s = (int(np.floor(shift[a][0] + m[0] + 0.5)), int(np.floor(shift[a][1] + m[1] + 0.5)))
            kb = np.unique(key(b, s))
            if np.isin(kb, keys[seed], assume_unique=True).sum() > JOIN_OVERLAP * kb.size:
                continue
            r, q = rc[b]
            nb = [min(box[seed][0], int(r.min()) + s[0]), min(box[seed][1], int(q.min()) + s[1]),
                  max(box[seed][2], int(r.max()) + s[0]), max(box[seed][3], int(q.max()) + s[1])]
            if (nb[2] - nb[0] + 1) * (nb[3] - nb[1] + 1) > JOIN_FILL * (count[seed] + size[b]):
                continue
            group[b], shift[b] = seed, s
            keys[seed] = np.union1d(keys[seed], kb)
            box[seed], count[seed] = nb, count[seed] + size[b]
            joins.append((int(a), int(b), float(L), float(spread)))
            push(b)
    return group, shift, joins


def _aligned(n, nearest=False):
    """``n`` rounded up (or to the nearest, at least one step) to a multiple of ``MIP_ALIGN``."""
    q = n / MIP_ALIGN
    return int(max(1, round(q) if nearest else np.ceil(q - 1e-9))) * MIP_ALIGN


UV_MODES = ("auto", "own", "repack", "xatlas")


def _turns(mesh, cof, W, H, direction, field):
    """The charts' angles new UVs are turned by (``prepare_atlas``)."""
    n = int(cof.max()) + 1
    if field is None:
        return chart_angles(mesh, cof, n, W, H, direction)[0]
    from .field import chart_field
    return chart_field(mesh, cof, n, W, H, direction, field)[0]


def prepare_atlas(mesh, texel_mm=None, size=None, unit_mm=1000.0, padding=DEFAULT_GUTTER, uv_mode="auto",
                  direction=None, field=None):
    """UVs and atlas image size for ``mesh``.

    ``uv_mode``: ``own`` (the mesh's UVs as they are: inside [0, 1]², islands apart), ``repack`` (the
    mesh's own UV islands, scaled to the density and packed anew: keeps seams and orientation, fixes UVs
    that tile beyond [0, 1] or overlap), ``xatlas`` (a new atlas), ``auto`` (xatlas without UVs, own
    when they are a valid atlas, else repack). Exactly one of ``texel_mm`` (the sample's texel on the
    surface, mm: the same density on every object) or ``size`` ``(W, H)`` (the atlas image; xatlas packs a
    square of ``max(W, H)``, a repack about fills it). ``unit_mm``: mm per mesh unit (Blender metres:
    1000). Atlas sides are multiples of ``MIP_ALIGN``. With a world ``direction``, new UVs (repack,
    xatlas) turn each chart in UV so its ``+u`` axis — the renderers' tangent ``∂P/∂u`` — follows the
    direction (``chart_angles``; the charts are then packed by ``atlas.pack_charts``): the BTF's angular frame
    follows it too, and the synthesis has nothing left to rotate. ``field`` (``field.chart_field``: ``"uv"``,
    ``"smooth"``; None: each chart alone) chooses those turns together, continuous across chart borders
    (``"smooth"``: also without a direction). Own UVs stay as they are. Returns
    ``(mesh_with_uvs, (W, H), info)``. Refuses absurd sizes before allocating.
    """
    A.check_mesh(mesh)
    if uv_mode not in UV_MODES:
        raise BTFError(f"unknown UV mode {uv_mode!r} ({', '.join(UV_MODES)})", mesh.path)
    if (texel_mm is None) == (size is None):
        raise BTFError("give the texel size in mm (--texel-mm, or a sample with a physical size) or the atlas "
                       "size (--size), not both", mesh.path)
    if texel_mm is not None:
        texel_mm = float(texel_mm)
        if not np.isfinite(texel_mm) or texel_mm <= 0:
            raise BTFError(f"absurd texel size {texel_mm} mm", mesh.path)
    unit_mm = float(unit_mm)
    if not np.isfinite(unit_mm) or unit_mm <= 0:
        raise BTFError(f"absurd mesh unit {unit_mm} mm", mesh.path)
    reason = None
    if mesh.uvs is None:
        if uv_mode in ("own", "repack"):
            raise BTFError(f"the mesh has no UVs (UV mode {uv_mode!r})", mesh.path)
        uv_mode = "xatlas"
    elif uv_mode in ("auto", "own"):
        reason = A.uv_layout_problem(mesh, A.charts_of(mesh))
        if reason and uv_mode == "own":
            raise BTFError(f"the mesh's UVs are not an atlas: {reason} (repack them)", mesh.path)
        uv_mode = "repack" if reason else "own"
    if uv_mode == "xatlas":
        if texel_mm is not None:
            m, (W, H), info, _ = A.make_atlas(mesh, texels_per_unit=unit_mm / texel_mm, padding=padding)
        else:
            m, (W, H), info, _ = A.make_atlas(mesh, resolution=max(int(size[0]), int(size[1])), padding=padding)
        T = A.uv_to_texel(m.uvs, W, H)
        if direction is not None or field == "smooth":
            cof = A.charts_of(m)
            angles = _turns(m, cof, W, H, direction, field)
            T, (W, H) = A.pack_charts(T, cof, padding, angles, mesh.path)
            info["oriented"] = True
        else:
            # xatlas packs charts against the image border: a margin of `padding` texels all round gives the
            # border charts their gutters too (a wrapping filter would read the opposite side otherwise)
            T = T + padding
            W, H = W + 2 * padding, H + 2 * padding
    elif uv_mode == "repack":
        cof = A.charts_of(mesh)
        uv_area = float(np.abs(A.uv_areas(mesh.uvs)).sum())
        if uv_area <= 0:
            raise BTFError("the UV map has zero area", mesh.path)
        if texel_mm is not None:
            s = A.uv_side_for_density(mesh, texel_mm, unit_mm)
        else:
            s = np.sqrt(0.6 * int(size[0]) * int(size[1]) / uv_area)    # islands about fill the image
        if not np.isfinite(s) or s * s * uv_area > A.MAX_ATLAS_TEXELS:
            raise BTFError(f"the UV islands at this density need over {A.MAX_ATLAS_TEXELS:,} texels: use a coarser "
                           "texel size", mesh.path)
        angles = None
        if direction is not None or field == "smooth":
            angles = _turns(mesh, cof, 1, 1, direction, field)
        T, (W, H) = A.repack_islands(mesh, cof, s, padding, angles)
        info = {"generator": "mesh UV islands, repacked", "islands": int(cof.max()) + 1, "why": reason,
                "texels_per_uv": float(s), "oriented": angles is not None}
    else:
        if texel_mm is not None:
            side = A.uv_side_for_density(mesh, texel_mm, unit_mm)
            if not np.isfinite(side) or side * side > A.MAX_ATLAS_TEXELS:
                raise BTFError(f"the UV map at {texel_mm:g} mm per texel needs a {side:,.0f}² image (at most "
                               f"{A.MAX_ATLAS_TEXELS:,} texels): use a coarser texel size", mesh.path)
            W = H = _aligned(side, nearest=True)
        else:
            W, H = int(size[0]), int(size[1])
        T = None
        info = {"generator": "mesh UVs"}
    if T is not None:
        # the image grows to a multiple of MIP_ALIGN (right and bottom) so the renderers can MIP-map the map
        # (levels stop at an odd size)
        W, H = _aligned(W), _aligned(H)
        check_dims(mesh.path, atlas_width=W, atlas_height=H)
        uv = np.stack([T[..., 0] / W, 1.0 - T[..., 1] / H], axis=-1)
        m = A.Mesh(mesh.positions, mesh.faces, uv, mesh.path)
    else:
        m = mesh
    check_dims(mesh.path, atlas_width=W, atlas_height=H)
    if W * H > A.MAX_ATLAS_TEXELS:
        raise BTFError(f"an atlas of {W}×{H} texels exceeds {A.MAX_ATLAS_TEXELS:,}", mesh.path)
    info.update(width=int(W), height=int(H), uv_mode=uv_mode, margin=int(padding) if T is not None else 0)
    info["texels_per_mm"] = A.texels_per_mm(m, W, H, unit_mm)
    info["unit_mm"] = unit_mm
    return m, (int(W), int(H)), info


def synthesize_atlas(E, mesh, W, H, method="quilt", direction=None, gutter=DEFAULT_GUTTER, seed=0, path=None,
                     raster=None, rotate_frame=True, keep_handedness=True, field=None, layout="separate", **params):
    """Synthesize an atlas ID map over ``mesh``'s UVs, chart by chart (module docstring).

    Parameters
    ----------
    E : float ``(h, w, D)`` appearance image of the sample (``appearance.appearance_space``)
    mesh : ``atlas.Mesh`` with UVs; ``W, H`` : atlas image size in texels
    method : ``synth.METHODS`` (each synthesizes the canvas of packed chart regions; not tileable)
    direction : world vector (3,) the sample's x axis follows, or None (the UV u axis)
    keep_handedness : False places the sample on mirrored charts as on unmirrored ones, with the UV angle as
        their frame angle (the behaviour before step 7: mirrored on the surface, the frame turned the wrong
        way; kept only to measure that error)
    field : None (each chart's angle alone, ``chart_angles``), or ``"uv"`` / ``"smooth"``: the charts' angles
        chosen together, continuous across chart borders where the surface allows (``field.chart_field``;
        ``"smooth"`` also without a direction)
    layout : ``"separate"`` (every chart its own canvas region) or ``"unfold"`` (neighbouring charts laid
        side by side in the canvas along their shared border where that join is rigid and nothing
        overlaps, so the canvas synthesis runs on across those seams: ``unfold_layout``)

    Returns a dict: ``idmap`` int32 ``(H, W, 2)`` source (x, y) (in range everywhere); ``chart`` int32
    ``(H, W)`` chart of every texel (gutters included; -1 beyond); ``inside`` bool ``(H, W)`` texels a
    chart's triangle covers (``raster``: the same as int32 charts, -1 outside, to pass to a later call);
    ``frame_angle`` float32 ``(H, W)`` radians: the frame angle of every texel's chart, in the renderers'
    (T, B) frame (α; −α on a mirrored chart; gutters included, 0 beyond;
    all 0 with ``rotate_frame=False``, for UVs turned along the direction, whose α is float noise);
    ``canvas_yx`` int32 ``(H, W, 2)`` the canvas texel each took its source
    from (-1 beyond the gutters); ``canvas`` the canvas result of ``synth.synthesize``; ``charts`` list of
    per-chart dicts (faces, texels, areas, angle_deg (the frame angle), uv_angle_deg (α, UV space), mirrored,
    region [y, x, h, w]); ``chart_of_face`` ``(F,)``;
    ``seconds``.
    """
    import time

    from . import synthesize
    if mesh.uvs is None:
        raise BTFError("the mesh has no UVs: make an atlas first (prepare_atlas)", mesh.path)
    check_dims(path, atlas_width=int(W), atlas_height=int(H))
    if int(W) * int(H) > A.MAX_ATLAS_TEXELS:
        raise BTFError(f"an atlas of {W}×{H} texels exceeds {A.MAX_ATLAS_TEXELS:,}", path)
    check_alloc(int(W) * int(H) * 40, path, "the atlas ID map, chart and canvas maps")
    g = int(gutter)
    if g < 0 or g > 64:
        raise BTFError(f"absurd gutter {gutter} texels (0..64)", path)
    t0 = time.perf_counter()
    cof = A.charts_of(mesh)
    n_charts = int(cof.max()) + 1
    uv_area = np.zeros(n_charts)
    np.add.at(uv_area, cof, np.abs(A.uv_areas(mesh.uvs)))
    world_area = np.zeros(n_charts)
    np.add.at(world_area, cof, A.face_areas(mesh.positions, mesh.faces))
    flat = np.flatnonzero(uv_area * W * H <= 1e-9)
    if flat.size:
        raise BTFError(f"{flat.size} chart(s) have zero UV area (e.g. chart {int(flat[0])}, faces "
                       f"{', '.join(str(int(f) + 1) for f in np.flatnonzero(cof == flat[0])[:4])}): their "
                       "texture would be one point", mesh.path)
    # ``raster``: the ``chart`` raster of an earlier call on the same mesh and size (the tiling baseline)
    chart = A.rasterize(mesh, cof, W, H)[0] if raster is None else np.array(raster, dtype=np.int32)
    # a chart too small to cover any texel centre keeps the texel under its largest face's centroid
    covered = np.zeros(n_charts, dtype=bool)
    covered[np.unique(chart[chart >= 0])] = True
    if not covered.all():
        fa = np.abs(A.uv_areas(mesh.uvs))
        for c in np.flatnonzero(~covered):
            f = np.flatnonzero(cof == c)
            f = f[np.argmax(fa[f])]
            x, y = np.clip(np.floor(A.uv_to_texel(mesh.uvs[f].mean(axis=0), W, H)).astype(int), 0, [W - 1, H - 1])
            if chart[y, x] < 0:
                chart[y, x] = c
    raster_out = chart.copy()
    inside = chart >= 0
    if layout not in LAYOUTS:
        raise BTFError(f"unknown chart layout {layout!r} ({', '.join(LAYOUTS)})", path)
    if field is None:
        angles, aligned = chart_angles(mesh, cof, n_charts, W, H, direction)
    else:
        from .field import chart_field
        angles, finfo = chart_field(mesh, cof, n_charts, W, H, direction, field)
        aligned = finfo["aligned"]
    mirrored = chart_mirrored(mesh, cof, n_charts)
    flipped = mirrored & bool(keep_handedness)
    # rotated texel positions of each chart -> its region size
    yy, xx = np.nonzero(inside)
    cc = chart[yy, xx]
    rows = np.empty(len(yy), dtype=np.int64)
    cols = np.empty(len(yy), dtype=np.int64)
    sizes, lows, present = [], [], []
    centres = np.zeros((n_charts, 2))
    for c in range(n_charts):
        sel = np.flatnonzero(cc == c)
        if not sel.size:
            continue
        X, Y = xx[sel].astype(np.float64), yy[sel].astype(np.float64)
        centres[c] = 0.5 * (X.min() + X.max()), 0.5 * (Y.min() + Y.max())
        r, q = _rotated(X, Y, centres[c], angles[c], False)
        r = np.floor(r + 0.5).astype(np.int64)
        q = np.floor(q + 0.5).astype(np.int64)
        if flipped[c]:
            r = -r                                   # rounded first: the same texels as before issue 22
        rows[sel], cols[sel] = r, q
        lows.append(c)
        present.append(sel)
    # every chart (or, unfolded, every group of joined charts) one rectangle of the canvas
    group = {c: c for c in lows}
    shift = {c: (0, 0) for c in lows}
    joins = []
    if layout == "unfold" and len(lows) > 1:
        group, shift, joins = unfold_layout(mesh, cof, W, H, angles, flipped, centres,
                                            {c: (rows[sel], cols[sel]) for c, sel in zip(lows, present)})
    for c, sel in zip(lows, present):
        rows[sel] += shift[c][0]
        cols[sel] += shift[c][1]
    groups = sorted(set(group.values()))
    g_lo = {k: [np.inf, np.inf] for k in groups}
    g_hi = {k: [-np.inf, -np.inf] for k in groups}
    for c, sel in zip(lows, present):
        k = group[c]
        g_lo[k] = [min(g_lo[k][0], rows[sel].min()), min(g_lo[k][1], cols[sel].min())]
        g_hi[k] = [max(g_hi[k][0], rows[sel].max()), max(g_hi[k][1], cols[sel].max())]
    for c, sel in zip(lows, present):
        k = group[c]
        rows[sel] -= int(g_lo[k][0])
        cols[sel] -= int(g_lo[k][1])
    g_size = [(int(g_hi[k][0] - g_lo[k][0] + 1), int(g_hi[k][1] - g_lo[k][1] + 1)) for k in groups]
    g_pos, (Hc, Wc) = A.pack_rectangles(g_size)
    where = {k: (p, sz) for k, p, sz in zip(groups, g_pos, g_size)}
    pos = [where[group[c]][0] for c in lows]
    sizes = [where[group[c]][1] for c in lows]
    res = synthesize(E, method, Wc, Hc, tileable=False, seed=seed, path=path, **params)
    canvas = res["idmap"]                                              # (Hc, Wc, 2) x, y
    src = np.zeros((H, W, 2), dtype=np.int32)
    canvas_yx = np.full((H, W, 2), -1, dtype=np.int32)
    regions = {}
    for c, sel, (oy, ox), (rh, rw) in zip(lows, present, pos, sizes):
        cy, cx = rows[sel] + oy, cols[sel] + ox
        src[yy[sel], xx[sel]] = canvas[cy, cx]
        canvas_yx[yy[sel], xx[sel], 0] = cy
        canvas_yx[yy[sel], xx[sel], 1] = cx
        regions[c] = [int(oy), int(ox), int(rh), int(rw)]
    owner = _dilate(chart.copy(), src, canvas_yx, g)
    frame_angle = np.zeros((H, W), np.float32)
    if rotate_frame:
        # the angle the content was actually rotated by (snapped multiples of 90° exact, as _rot does)
        used = np.array([np.arctan2(*_rot(a)[::-1]) for a in angles], dtype=np.float64)
        # in the renderers' (T, B) frame a mirrored chart's UV angle turns the other way (+ 0.0: no −0)
        used = np.where(flipped, -used, used) + 0.0
        frame_angle[owner >= 0] = used[owner[owner >= 0]]
    texels = np.bincount(chart[inside], minlength=n_charts)
    charts = [{"chart": c, "faces": int((cof == c).sum()), "texels": int(texels[c]),
               "uv_area": float(uv_area[c]), "world_area": float(world_area[c]),
               "angle_deg": float(np.degrees(-angles[c] if flipped[c] else angles[c])) + 0.0,
               "uv_angle_deg": float(np.degrees(angles[c])), "mirrored": bool(mirrored[c]),
               "direction_on_chart": bool(aligned[c]),
               "region": regions.get(c), "group": int(group.get(c, c))} for c in range(n_charts)]
    return {"idmap": src, "chart": owner.astype(np.int32), "inside": inside, "canvas_yx": canvas_yx,
            "frame_angle": frame_angle,
            "raster": raster_out,
            "canvas": res, "charts": charts, "chart_of_face": cof, "seconds": time.perf_counter() - t0,
            "params": res["params"], "canvas_size": [int(Wc), int(Hc)], "gutter": g,
            "uv_angles": np.asarray(angles, dtype=np.float64), "flipped": np.asarray(flipped, dtype=bool),
            "layout": layout, "joins": joins,
            "field": field}
