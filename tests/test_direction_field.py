"""A direction field continuous across chart borders (issue 22 item 5, ``btf_addon/synth/field.py``) and
the unfolded canvas layout (``charts.unfold_layout``).

Truths used: a strip folded by 90° whose second UV island is turned (and mirrored) by a known angle — the
continuous angle and the jump of any other follow from the construction; the stripe direction measured on
the synthesized result (structure tensor of a striped appearance image, pushed through each chart's UV
Jacobian) carried across the shared border by the rotation about it; canvas texels read back from the
maps.
"""
import json
import os

import numpy as np
import pytest

from btf_addon.synth import atlas as A
from btf_addon.synth import charts as C
from btf_addon.synth import field as FD
from btf_addon.synth import shapes


def folded(turn_deg=90.0, mirror=False, n=4):
    """A strip of two unit squares folded by 90° about their shared edge (x = 1, z = 0, along y), one UV
    island per square; the second island is turned by ``turn_deg`` (and mirrored in u). Param (s, t):
    s ∈ [0, 2] along the strip, t ∈ [0, 1] across; 3-D: (s, t, 0) then (1, t, s − 1)."""
    g = np.linspace(0, 1, n + 1)
    P, F, UV = [], [], []
    th = np.radians(turn_deg)
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    for side in (0, 1):
        S, T = np.meshgrid(g, g)
        if side == 0:
            pos = np.stack([S, T, 0 * S], -1)
            uv = np.stack([S, T], -1) * 0.4 + [0.05, 0.3]
        else:
            pos = np.stack([1 + 0 * S, T, S], -1)
            loc = np.stack([-(S - 0.5) if mirror else S - 0.5, T - 0.5], -1) @ R.T
            uv = loc * 0.4 + [0.75, 0.5]
        base = sum(len(p) for p in P)
        P.append(pos.reshape(-1, 3))
        uvf = uv.reshape(-1, 2)
        m = n + 1
        for j in range(n):
            for i in range(n):
                a = j * m + i
                for tri in ((a, a + 1, a + m + 1), (a, a + m + 1, a + m)):
                    F.append([base + k for k in tri])
                    UV.append(uvf[list(tri)])
    P = np.concatenate(P)
    key, inv = np.unique(np.round(P, 9), axis=0, return_inverse=True)
    return A.Mesh(key, inv.ravel()[np.array(F)], np.array(UV), "folded strip")


def _expected_second_angle(mesh, cof, W, H):
    """The UV angle (texel space) of the strip's s direction on the second island: the continuation of
    α = 0 on the first (whose u is s)."""
    f = np.flatnonzero(cof == 1)[0]
    dPdu, dPdv, _ = C.face_frames(mesh)
    J = np.stack([dPdu[f], dPdv[f]], axis=1)               # (3, 2)
    du, dv = np.linalg.lstsq(J, np.array([0.0, 0.0, 1.0]), rcond=None)[0]   # s on the second square is +z
    return np.arctan2(dv * H, du * W)


@pytest.mark.parametrize("turn,mirror", [(90.0, False), (30.0, False), (-120.0, True)])
def test_smooth_field_is_continuous_across_a_fold_whatever_the_island_turn(turn, mirror):
    m = folded(turn, mirror)
    cof = A.charts_of(m)
    assert cof.max() == 1 and C.chart_mirrored(m, cof, 2).tolist() == [False, mirror]
    W = H = 64
    want = _expected_second_angle(m, cof, W, H)
    # each chart's u axis: the jump is exactly the island's turn (its unsigned angle, mirrored: the angle
    # between s and the mirrored u)
    plain = FD.border_jumps(m, cof, W, H, np.zeros(2))
    assert plain["mean_deg"] == pytest.approx(abs(np.degrees(np.angle(np.exp(1j * want)))), abs=1e-6)
    angles, info = FD.chart_field(m, cof, 2, W, H, None, "smooth")
    assert angles[0] == 0.0 and info["parent"].tolist() == [-1, 0]
    assert np.cos(angles[1] - want) == pytest.approx(1.0, abs=1e-12)
    assert FD.border_jumps(m, cof, W, H, angles)["max_deg"] < 1e-6
    # "uv" without a direction keeps the old behaviour: every chart's u axis
    assert np.array_equal(FD.chart_field(m, cof, 2, W, H, None, "uv")[0], np.zeros(2))


def test_world_axis_normal_to_a_chart_is_carried_over_from_its_neighbour():
    """Direction world +y projects on both squares; world +x is normal to the second one (old: α = 0
    there, a jump of the island's turn); the field carries it over the fold."""
    m = folded(90.0)
    cof = A.charts_of(m)
    W = H = 64
    old, aligned = C.chart_angles(m, cof, 2, W, H, (1.0, 0.0, 0.0))
    assert aligned.tolist() == [True, False]
    assert FD.border_jumps(m, cof, W, H, old)["max_deg"] == pytest.approx(90.0, abs=1e-6)
    new, info = FD.chart_field(m, cof, 2, W, H, (1.0, 0.0, 0.0), "smooth")
    assert info["from_data"].tolist() == [True, False] and new[0] == old[0]
    assert FD.border_jumps(m, cof, W, H, new)["max_deg"] < 1e-6
    # a direction that projects well on both keeps its projected angles exactly (the data wins)
    both, _ = C.chart_angles(m, cof, 2, W, H, (0.3, 1.0, 0.2))
    got, info = FD.chart_field(m, cof, 2, W, H, (0.3, 1.0, 0.2), "smooth")
    assert info["from_data"].all() and np.array_equal(got, both)


def _stripe_dirs(E, r, m, W, H):
    """Per chart: the world direction of the result's stripes on its flat core (structure tensor)."""
    F = E[r["idmap"][..., 1], r["idmap"][..., 0], 0].astype(np.float64)
    gy, gx = np.gradient(F)
    core = r["inside"].copy()
    P = np.pad(r["inside"], 3)
    for dy in range(7):
        for dx in range(7):
            core &= P[dy:dy + H, dx:dx + W]
    dPdu, dPdv, nrm = C.face_frames(m)
    out = {}
    for c in r["charts"]:
        k = c["chart"]
        faces = np.flatnonzero(r["chart_of_face"] == k)
        # the chart's flat side: faces whose normal is the chart's main axis
        mean_n = nrm[faces].mean(0)
        axis = np.eye(3)[np.argmax(np.abs(mean_n))] * np.sign(mean_n[np.argmax(np.abs(mean_n))])
        flat = faces[nrm[faces] @ axis > 0.999]
        sel = core & (r["chart"] == k)
        T = np.array([[np.sum(gx[sel] ** 2), np.sum(gx[sel] * gy[sel])],
                      [np.sum(gx[sel] * gy[sel]), np.sum(gy[sel] ** 2)]])
        tx, ty = np.linalg.eigh(T)[1][:, 0]
        d = (tx / W) * dPdu[flat[0]] + (-ty / H) * dPdv[flat[0]]
        out[k] = (d / np.linalg.norm(d), axis)
    return out


def _carried(d, na, nb):
    """``d`` on the side with normal ``na`` rotated about the shared edge onto the side with normal ``nb``
    (a cube's adjacent sides: the edge is na × nb)."""
    axis = np.cross(na, nb)
    axis /= np.linalg.norm(axis)
    # 90° about the edge takes na to nb
    return np.cross(axis, d) + axis * (axis @ d)


def test_ribs_run_on_across_the_rounded_box_charts_the_field_joins():
    """The rounded box with Smart-UV-like turned islands, striped sample tiled: without a direction the old
    placement (each chart's u) turns the stripes by 90° at some chart border; with the smooth field every
    border of the field's tree carries the stripes on within 3°, measured on the result."""
    E = np.zeros((32, 32, 2), np.float32)
    y = np.arange(32)[:, None] * np.ones((1, 32))
    E[..., 0], E[..., 1] = np.sin(2 * np.pi * y / 8), np.cos(2 * np.pi * y / 8)   # stripes along x
    mesh = shapes.rounded_box()
    m, (W, H), _ = C.prepare_atlas(mesh, size=(256, 256))
    cof = A.charts_of(m)
    n = int(cof.max()) + 1

    def jump(r, a, b):
        d = _stripe_dirs(E, r, m, W, H)
        (da, na), (db, nb) = d[a], d[b]
        c = abs(float(_carried(da, na, nb) @ db))
        return np.degrees(np.arccos(min(1.0, c)))
    old = C.synthesize_atlas(E, m, W, H, method="tile")
    new = C.synthesize_atlas(E, m, W, H, method="tile", field="smooth")
    _, info = FD.chart_field(m, cof, n, W, H, None, "smooth")
    tree = [(int(p), c) for c, p in enumerate(info["parent"]) if p >= 0]
    assert len(tree) == n - 1
    olds = [jump(old, a, b) for a, b in tree]
    news = [jump(new, a, b) for a, b in tree]
    print("FIG stripe jumps across the tree borders, old:", np.round(olds, 1), "new:", np.round(news, 1))
    assert max(olds) > 80.0
    assert max(news) < 3.0
    # border_jumps (from the angles) agrees with the measured picture on those borders
    bj = FD.border_jumps(m, cof, W, H, new["uv_angles"])
    pe = bj["per_edge"]
    for a, b in tree:
        sel = (np.sort(pe["charts"], 1) == sorted((a, b))).all(1)
        long_edge = np.argmax(np.where(sel, pe["length"], 0))
        assert abs(pe["jump_deg"][long_edge]) < 1e-6


def test_unfold_lays_joined_charts_side_by_side_in_the_canvas():
    """The folded strip: unfolded, the fold's two sides read neighbouring canvas texels (the canvas runs
    on across the seam); apart, they do not; tiling through the unfolded canvas has a lower seam energy."""
    rng = np.random.default_rng(0)
    import cv2
    E = np.stack([cv2.GaussianBlur(rng.standard_normal((32, 32)).astype(np.float32), (0, 0), 2.0)
                  for _ in range(3)], -1)
    m = folded(90.0, n=8)
    W = H = 128
    r_un = C.synthesize_atlas(E, m, W, H, method="tile", field="smooth", layout="unfold")
    r_ap = C.synthesize_atlas(E, m, W, H, method="tile", field="smooth", layout="separate")
    assert [j[:2] for j in r_un["joins"]] == [(0, 1)] and r_ap["joins"] == []
    assert {c["group"] for c in r_un["charts"]} == {0}
    faces, corners = A.shared_edges(m)
    cof = r_un["chart_of_face"]
    cross = cof[faces[:, 0]] != cof[faces[:, 1]]
    uv = m.uvs[faces[cross][:, :, None], corners[cross]]
    tex = A.uv_to_texel(uv, W, H)
    t = (np.arange(16) + 0.5) / 16
    pts = tex[:, :, None, 0] + (tex[:, :, None, 1] - tex[:, :, None, 0]) * t[None, None, :, None]
    X = np.floor(pts[..., 0]).astype(int)
    Y = np.floor(pts[..., 1]).astype(int)
    for r, near in ((r_un, True), (r_ap, False)):
        cy = r["canvas_yx"][Y, X]                           # (E, side, 16, 2)
        gap = np.abs(cy[:, 0] - cy[:, 1]).max(-1)
        assert (np.median(gap) <= 1) == near, gap
    s_un = C.seam_report(E, m, cof, r_un["idmap"])["energy"]
    s_ap = C.seam_report(E, m, cof, r_ap["idmap"])["energy"]
    print(f"FIG folded strip seam energy: unfolded {s_un:.3f}, apart {s_ap:.3f}")
    assert s_un < 0.5 * s_ap


def test_surface_synth_reports_field_layout_and_both_baselines(tmp_path):
    """``synth --mesh`` defaults (smooth field; unfolded canvas for a synthesis method) on the rounded box: the
    report carries the joins, the direction jumps (below each chart's u axis's) and the plain-tiling seam
    baseline."""
    from btf_addon import BTF, Sampling
    from btf_addon.cli import main
    from btf_addon.data.btf import write_native
    S = Sampling.from_degrees([0, 30, 60], [0, 120, 240])
    x = np.arange(16)
    tex = (0.3 + 0.1 * np.sin(2 * np.pi * x / 4))[None, :, None] * np.ones((16, 1, 3))   # ribs along y
    lz = np.cos(S.theta)[None, :, None, None, None]
    vz = np.cos(S.theta)[:, None, None, None, None]
    write_native(BTF((tex[None, None] * lz * (0.9 + 0.1 * vz)).astype(np.float32), S, S), tmp_path / "in")
    obj = tmp_path / "box.obj"
    A.write_obj(str(obj), shapes.rounded_box())
    out = tmp_path / "cov"
    assert main(["synth", str(tmp_path / "in"), "--method", "quilt", "--mesh", str(obj), "--size", "128", "128",
                 "--out", str(out)]) == 0
    rep = json.load(open(os.path.join(out, "synth.json")))
    assert rep["field"] == "smooth" and rep["layout"] == "unfold" and len(rep["joins"]) >= 3
    assert rep["direction_jumps"]["mean_deg"] < rep["plain_direction_jumps"]["mean_deg"] - 20
    for k in ("seams", "tile_seams", "plain_tile_seams"):
        assert np.isfinite(rep[k]["energy"])
    assert {c["group"] for c in rep["charts"]} < set(range(len(rep["charts"])))
    # tile, the baseline, keeps its charts apart unless asked
    assert main(["synth", str(tmp_path / "in"), "--method", "tile", "--mesh", str(obj), "--size", "128", "128",
                 "--out", str(tmp_path / "t")]) == 0
    rep = json.load(open(os.path.join(tmp_path / "t", "synth.json")))
    assert rep["layout"] == "separate" and rep["joins"] == [] and rep["field"] == "smooth"


def test_the_meshs_own_tangents_carry_onto_a_new_atlas(tmp_path):
    """``--field tangents``: a new xatlas atlas of the folded strip (charts turned however xatlas likes) is
    turned chart by chart so its ∂P/∂u follows the strip's own UV tangent on every face."""
    m0 = folded(0.0, n=4)
    want = C.face_tangents(m0)
    m, (W, H), info = C.prepare_atlas(m0, size=(64, 64), uv_mode="xatlas", direction=want, field="smooth")
    got = C.face_tangents(m)
    assert info["generator"] == "xatlas" and info["oriented"]
    assert np.min((got * want).sum(1)) > 1 - 1e-9
    from btf_addon.cli import main
    from btf_addon.data.btf import write_native
    from test_physical_scale import _tiny
    write_native(_tiny(), tmp_path / "in")
    obj = tmp_path / "strip.obj"
    A.write_obj(str(obj), m0)
    assert main(["synth", str(tmp_path / "in"), "--method", "tile", "--mesh", str(obj), "--size", "64", "64",
                 "--uv", "xatlas", "--field", "tangents", "--out", str(tmp_path / "o")]) == 0
    rep = json.load(open(os.path.join(tmp_path / "o", "synth.json")))
    assert rep["direction"] == "mesh UV tangents" and rep["field"] == "smooth"
    assert main(["synth", str(tmp_path / "in"), "--method", "tile", "--mesh", str(obj), "--size", "64", "64",
                 "--field", "tangents", "--direction", "1", "0", "0", "--out", str(tmp_path / "p")]) == 2
