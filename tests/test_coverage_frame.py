"""Frame rotation α over a mesh's own UVs (issue 9 §2, "Orientation"): every renderer reads the ABRDF in the
frame the chart's content was rotated into.

Independent truth: an anisotropic sample (16² corduroy, 15 × 15 directions) on a plane whose own UVs are
turned 90° and 30° about the normal, synthesized ``--uv own --direction 1 0 0`` (tile), must look like the
same sample on a plane with unturned UVs (α = 0; its frame is the world frame, no rotation code at all):

* at texel centres, a turned texel and an unturned texel that read the same sample texel give the same
  value for the same world view and light (no resampling on either side: exact);
* over the chart's interior (3 texels in from its border: no gutter, no chart edge) the mean picture per
  direction pair is the same (both sample the same world square of the same periodic sample; only the
  phase at which the square cuts the rib period differs, measured ≤ 7e-4 of the peak; bound 3e-3);
* with α forced to 0 on the same map (the bug this fixes) both differ clearly (≥ 10× the bound).

Blender paths (marker ``bpy``; 48² px, 4 samples): OSL, the real-time group in Cycles (and once in EEVEE)
and the closure group render the 90°/30° planes like the reference evaluated through the same map on that
plane (UVs turned in Blender exactly as the synthesized mesh's; bounds 5e-3 against the factor folder's
emulation, EEVEE 1e-2, 3e-3 for the closures against the model through ``Coverage``; measured ≤ 1.3e-4,
EEVEE 4e-4), and the reference with α forced to 0 lies more than twice the bound away (0.012–0.79), so a
path that ignores α fails. Packing for a camera keeps the views the turned frame reads.

Mirrored charts (own UVs flipped in u: det of the UV→surface Jacobian < 0; every renderer's frame is T =
∂P/∂u, B = N × T, so +v is −B there): planes mirrored and turned 0°, 30°, 90°, and a mesh with one mirrored
and one unmirrored island, against the same unturned, unmirrored plane: the frame angle in channel A puts
x' on world +x on each chart (the test's frames checked against the meshes' ∂P/∂u); the sample keeps its
handedness (a step of 3 texels along world x / y moves the source by (3, 0) / (0, −3) as on the unturned
plane: exactly at 0°/90°, mean within 0.01 at 30°; the old placement gives (0, +3)); texel centres are
exact (0 error; the old α: 0.035–1.15 at 30°); region means within 3e-3 (measured 7.3e-4 at 30°, 0 at
0°/90°; the old synthesis 0.69). Blender (real-time group in SVM, OSL, closures) on the mirrored 30° plane:
9.7e-5 (closures 8.7e-5) against the reference, 0.53 (0.036) from the old synthesis's picture.
"""
import json
import os
import shutil

import numpy as np
import pytest

from btf_addon import BTFError
from btf_addon.capture import gonio
from btf_addon.data.btf import write_native
from btf_addon.compress import encode, load_methods
from btf_addon.fileio.imageio import read_exr
from btf_addon.render import coverage_attach as ca, coverage_images as ci
from btf_addon.render import factor_images as fi
from btf_addon.render import reference as ref
from btf_addon.render.specs import parse_camera, parse_light
from btf_addon.data.sampling import Sampling
from btf_addon.synth import atlas as A
from btf_addon.synth.coverage import Coverage
from btf_addon.synth.surface import run_surface_synth
from render_helpers import blender_module as _mod, rel_rmse
from test_synth_mesh import plane

N = 16                  # sample texels per side
ATLAS = 64              # atlas texels per side
UV_SCALE = 0.6          # test_synth_mesh.plane: the square spans 0.6 of UV (turned 30° it still fits)
MARGIN = 3              # texels kept clear of the chart border (gutters, edge texels)
PAIRS = [((20, 200), (60, 0)), ((20, 200), (60, 90)), ((45, 45), (70, 180)), ((0, 0), (75, 270))]
# measured light directions; the two views where a wrong frame shows most (numpy, rel. RMSE of the picture with
# α forced 0 against the right one: top-ortho + sun:30,0 0.07 (90°) / 0.06 (30°); the orbit + sun:60,0 0.09 / 0.79)
TOP = ("top-ortho", "sun:30,0")
ORBIT = ("orbit:50,120,1.8", "sun:60,0")
PX = 48


def sph(theta, phi):
    t, p = np.radians(theta), np.radians(phi)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])


def frame(deg):
    """Rows T, B, N of test_synth_mesh.plane(uv_angle=deg): u = c·x − s·y, so ∂P/∂u ∝ (c, −s, 0)."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def world_to_uv(g, deg):
    """Plane coordinates g (N, 2) in [−½, ½]² -> the plane's own UV (test_synth_mesh.plane's formula)."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return 0.5 + UV_SCALE * np.stack([c * g[:, 0] - s * g[:, 1], s * g[:, 0] + c * g[:, 1]], 1)


def uv_to_world(uv, deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    q = (np.asarray(uv) - 0.5) / UV_SCALE
    return np.stack([c * q[:, 0] + s * q[:, 1], -s * q[:, 0] + c * q[:, 1]], 1)


def two_islands():
    """Two unit squares side by side in z = 0 (x in [−1, 0] and [0, 1]) whose own UV islands are turned by
    90° (left) and 30° (right), side 0.3 each, apart in UV."""
    P, F, UV = [], [], []
    for k, (deg, centre) in enumerate(((90, (0.27, 0.5)), (30, (0.73, 0.5)))):
        m = plane(size=1.0, n=2, uv_angle=np.radians(deg))
        P.append(m.positions + [k - 0.5, 0, 0])
        F.append(m.faces + sum(len(p) for p in P[:-1]))
        UV.append((m.uvs - 0.5) * 0.5 + centre)
    return A.Mesh(np.concatenate(P), np.concatenate(F), np.concatenate(UV))


def without_rotation(lf):
    """The same loaded folder with α forced to 0 (the frame left at the UV tangent: the bug)."""
    lf.coverage.angle = None
    return lf


@pytest.fixture(scope="module")
def turned(tmp_path_factory):
    d = tmp_path_factory.mktemp("frame")
    load_methods()
    s = Sampling.from_rings([(0, 1, 0), (30, 6, 0), (60, 8, 0)], "coarse")
    btf = gonio.make_sample("corduroy", texels=N, views=s, lights=s, seed=1)
    write_native(btf, d / "cord")
    comp = encode(btf, "fmf", components=8)
    out = {"dir": d, "btf": btf, "comp": comp, "synth": {}, "factors": {}, "reports": {}}
    for deg in (0, 90, 30):
        sd = str(d / f"synth{deg}")
        out["reports"][deg] = run_surface_synth(str(d / "cord"), plane(size=1.0, n=4, uv_angle=np.radians(deg)),
                                                "tile", sd, size=(ATLAS, ATLAS), direction=(1, 0, 0), uv_mode="own")
        out["synth"][deg] = sd
        fi.write_factor_images(comp, d / f"f{deg}", coverage=sd)
        out["factors"][deg] = str(d / f"f{deg}")
    sd = str(d / "synth_two")
    out["reports"]["two"] = run_surface_synth(str(d / "cord"), two_islands(), "tile", sd, size=(ATLAS, ATLAS),
                                              direction=(1, 0, 0), uv_mode="own")
    out["synth"]["two"] = sd
    fi.write_factor_images(comp, d / "f_two", coverage=sd)
    out["factors"]["two"] = str(d / "f_two")
    return out


# ---------------------------------------------------------------------------
# what synth and the map files hold
# ---------------------------------------------------------------------------

def test_synth_writes_each_charts_angle_into_channel_a_gutters_included(turned):
    sd = turned["synth"]["two"]
    rep = turned["reports"]["two"]
    angles = {c["chart"]: c["angle_deg"] for c in rep["charts"]}
    assert sorted(round(a, 6) for a in angles.values()) == [30.0, 90.0]
    assert rep["idmap"]["frame_rotation"] and rep["idmap"]["channels"]["A"].startswith("frame angle")
    alpha = read_exr(os.path.join(sd, "idmap.exr"), channels=["A"])[..., 0]
    chart = np.load(os.path.join(sd, "charts.npy"))          # gutters included, -1 beyond
    assert (chart >= 0).sum() > 0 and (chart < 0).sum() > 0
    want = np.where(chart >= 0, np.radians([angles.get(int(k), 0.0) for k in chart.ravel()]).reshape(chart.shape), 0)
    assert np.array_equal(alpha, want.astype(np.float32))
    # gutters (chart texels the triangles do not cover) hold their chart's α too
    mesh = A.read_obj(os.path.join(sd, "atlas.obj"))
    inside = A.rasterize(mesh, A.charts_of(mesh), ATLAS, ATLAS)[0] >= 0
    gutter = (chart >= 0) & ~inside
    assert gutter.sum() > 0 and np.all(alpha[gutter] != 0)


def test_no_rotation_no_channel_and_no_flag(turned, tmp_path):
    """α = 0 everywhere (unturned UVs) or UVs turned instead (repack): no A, frame_rotation false."""
    sd = turned["synth"][0]
    assert not turned["reports"][0]["idmap"]["frame_rotation"]
    assert "A" not in turned["reports"][0]["idmap"]["channels"]
    with pytest.raises(BTFError, match="lacks channels"):
        read_exr(os.path.join(sd, "idmap.exr"), channels=["A"])
    man = json.load(open(os.path.join(turned["factors"][0], fi.MANIFEST)))
    assert man["coverage"]["frame_rotation"] is False
    assert read_exr(os.path.join(turned["factors"][0], ci.COVERAGE_FILE)).shape[-1] == 3
    assert not fi.load_factor_images(turned["factors"][0]).coverage.frame_rotation
    r = run_surface_synth(str(turned["dir"] / "cord"), plane(size=1.0, n=4, uv_angle=np.radians(30)), "tile",
                          str(tmp_path / "repack"), size=(ATLAS, ATLAS), direction=(1, 0, 0), uv_mode="repack")
    assert r["atlas"]["uv_mode"] == "repack" and not r["idmap"]["frame_rotation"]
    for deg in (90, 30):
        man = json.load(open(os.path.join(turned["factors"][deg], fi.MANIFEST)))
        assert man["coverage"]["frame_rotation"] is True and man["coverage"]["file"] in man["files"]


def test_turned_blocks_are_never_translations(turned):
    """B (the translated-block bitmask) has no bit on a texel with α ≠ 0; its bit 0 is 0 on every 2×2 block
    holding a texel with α ≠ 0, and the contiguity of the source coordinates elsewhere (and bit L likewise
    over the level-L corners); some turned blocks are translations of the source (30°, nearest texel), so
    the rule is what clears them."""
    man = json.load(open(os.path.join(turned["factors"][30], fi.MANIFEST)))
    img = read_exr(os.path.join(turned["factors"][30], ci.COVERAGE_FILE))
    assert img.shape[-1] == 4
    xy, B, alpha = img[..., :2].astype(np.int64), img[..., 2].astype(np.int64), img[..., 3]
    assert np.all(B[alpha != 0] == 0)
    assert man["coverage"]["levels"] > 1
    for L in range(man["coverage"]["levels"]):
        s = 1 << L
        hint = (B[::s, ::s] >> L) & 1
        a = alpha[::s, ::s]
        cont = ci.contiguity(xy[::s, ::s] >> L, N >> L, N >> L)
        turned_block = np.zeros(a.shape, bool)
        for dy, dx in ((0, 0), (0, 1), (1, 0), (1, 1)):
            turned_block |= np.roll(np.roll(a, -dy, 0), -dx, 1) != 0
        assert np.all(hint[turned_block] == 0), L
        assert np.array_equal(hint[~turned_block], cont[~turned_block]), L
        if L == 0:
            assert cont[turned_block].sum() > 10


# ---------------------------------------------------------------------------
# numpy: decode_points, the reference
# ---------------------------------------------------------------------------

def _hand_rotated(d, alpha):
    """Directions (N, 3) at azimuth φ − α, θ unchanged (spherical form, independent of the code's matrix)."""
    th = np.arccos(np.clip(d[:, 2], -1, 1))
    ph = np.arctan2(d[:, 1], d[:, 0]) - alpha
    return np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], 1)


@pytest.mark.parametrize("level", [0, 1])
def test_decode_points_with_alpha_is_decode_points_at_hand_rotated_directions(turned, level):
    """Through the two-chart map (α 90° and 30°, 0 outside): decode with α = decode with α forced 0 at the
    view and light turned by hand by the α of tap 0 (top-left corner of the bilinear 2×2; at level L the
    level-0 texel of that block's corner), read from the synth output's channel A."""
    rng = np.random.default_rng(3)
    n = 4000
    uv = rng.uniform(0, 1, size=(n, 2))
    v = rng.normal(size=(n, 3))
    v[:, 2] = np.abs(v[:, 2]) + 0.2
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    l = rng.normal(size=(n, 3))
    l[:, 2] = np.abs(l[:, 2]) + 0.2
    l /= np.linalg.norm(l, axis=1, keepdims=True)
    alpha_map = read_exr(os.path.join(turned["synth"]["two"], "idmap.exr"), channels=["A"])[..., 0]
    s, g = 1 << level, ATLAS >> level
    c0 = np.mod(np.floor(uv[:, 0] * g - 0.5).astype(int), g)
    r0 = np.mod(np.floor((1 - uv[:, 1]) * g - 0.5).astype(int), g)
    a = alpha_map[r0 * s, c0 * s].astype(np.float64)
    assert (a == 0).sum() > 100 and (a > 1.5).sum() > 100 and ((a > 0.5) & (a < 0.6)).sum() > 100
    lf = fi.load_factor_images(turned["factors"]["two"])
    got = lf.decode_points(v, l, uv, level=level)
    want = without_rotation(fi.load_factor_images(turned["factors"]["two"])).decode_points(
        _hand_rotated(v, a), _hand_rotated(l, a), uv, level=level)
    err = np.abs(got - want).max()
    print(f"FIG decode_points level {level}: with α vs hand-rotated without α, max abs {err:.2e}")
    assert err <= 1e-6
    unrotated = without_rotation(fi.load_factor_images(turned["factors"]["two"])).decode_points(v, l, uv, level=level)
    assert np.abs(unrotated - got)[a != 0].max() > 0.05 * np.abs(got).max()


def _interior_centres(deg):
    """Texel centres of the chart 3 texels in from its border: rows, cols, uv."""
    rr, cc = np.mgrid[0:ATLAS, 0:ATLAS]
    uv = np.stack([(cc.ravel() + 0.5) / ATLAS, 1 - (rr.ravel() + 0.5) / ATLAS], 1)
    ok = np.all(np.abs(uv_to_world(uv, deg)) < 0.5 - MARGIN / (UV_SCALE * ATLAS), axis=1)
    return rr.ravel()[ok], cc.ravel()[ok], uv[ok]


@pytest.mark.parametrize("deg", [90, 30])
def test_turned_texels_equal_unturned_texels_of_the_same_source(turned, deg):
    """A texel centre of the turned plane and one of the unturned plane that read the same sample texel (from
    each synth output's R, G) give the same reference value for the same world view and light: exact, no
    resampling on either side (the turned frame's x' is world x, the unturned frame is the world frame)."""
    plain = ref.PointEvaluator(fi.load_factor_images(turned["factors"][0]))
    pm = read_exr(os.path.join(turned["synth"][0], "idmap.exr"), channels=["R", "G"]).astype(np.int64)
    pr, pc, puv = _interior_centres(0)
    at = {tuple(pm[r, c]): i for i, (r, c) in enumerate(zip(pr, pc))}
    tm = read_exr(os.path.join(turned["synth"][deg], "idmap.exr"), channels=["R", "G"]).astype(np.int64)
    r, c, uv = _interior_centres(deg)
    idx = np.array([at[tuple(tm[y, x])] for y, x in zip(r, c)])      # every sample texel shows on both
    F = frame(deg)
    errs, wrong = [], []
    for rot in (True, False):
        lf = fi.load_factor_images(turned["factors"][deg])
        ev = ref.PointEvaluator(lf if rot else without_rotation(lf))
        for (vt, vp), (lt, lp) in PAIRS:
            v, l = sph(vt, vp), sph(lt, lp)
            n = len(uv)
            got = ev.eval(np.tile(F @ v, (n, 1)), np.tile(F @ l, (n, 1)), uv)
            want = plain.eval(np.tile(v, (n, 1)), np.tile(l, (n, 1)), puv[idx])
            (errs if rot else wrong).append(rel_rmse(got, want))
    print(f"FIG {deg}° texel centres: rel. RMSE with α {max(errs):.2e}, α forced 0 {min(wrong):.3f}..{max(wrong):.3f}")
    assert max(errs) < 1e-5
    assert max(wrong) > 0.04


def _region_means(ev, deg, F):
    """Mean value per direction pair over a 160² grid of world points of the chart interior."""
    t = np.linspace(-0.5, 0.5, 160) * (1 - 2 * MARGIN / (UV_SCALE * ATLAS))
    g = np.stack(np.meshgrid(t, t), -1).reshape(-1, 2)
    uv = world_to_uv(g, deg)
    n = len(uv)
    return np.stack([ev.eval(np.tile(F @ sph(*v), (n, 1)), np.tile(F @ sph(*l), (n, 1)), uv).mean(0)
                     for v, l in PAIRS])


@pytest.mark.parametrize("deg", [90, 30])
def test_turned_plane_renders_like_the_unturned_plane(turned, deg):
    """The reference's evaluation at every point of the chart interior (bilinear through the map, blend per
    corner): the mean picture per direction pair equals the unturned plane's (same world square, same
    periodic sample: only the phase of the rib period at the square's edge differs); α forced 0 does not."""
    plain = _region_means(ref.PointEvaluator(fi.load_factor_images(turned["factors"][0])), 0, np.eye(3))
    peak = np.abs(plain).max()
    good = _region_means(ref.PointEvaluator(fi.load_factor_images(turned["factors"][deg])), deg, frame(deg))
    bad = _region_means(ref.PointEvaluator(without_rotation(fi.load_factor_images(turned["factors"][deg]))), deg,
                        frame(deg))
    e_good, e_bad = np.abs(good - plain).max() / peak, np.abs(bad - plain).max() / peak
    print(f"FIG {deg}° region means vs unturned: with α {e_good:.2e}, α forced 0 {e_bad:.2e}")
    assert e_good < 3e-3
    assert e_bad > 3e-2


def test_reference_through_coverage_turns_the_frame_too(turned):
    """``coverage_source`` (the synth folder read as a ``Coverage``) carries α: its reference values equal the
    factor images' emulation through the map (the same model), and differ without α."""
    src = ci.coverage_source(turned["comp"], turned["synth"]["two"])
    assert isinstance(src, Coverage) and src.frame_angle is not None
    lf = fi.load_factor_images(turned["factors"]["two"])
    rng = np.random.default_rng(5)
    n = 2000
    uv = rng.uniform(0, 1, size=(n, 2))
    e, e0 = [], []
    for vd, ld in PAIRS:
        v, l = np.tile(sph(*vd), (n, 1)), np.tile(sph(*ld), (n, 1))
        a = ref.PointEvaluator(src).eval(v, l, uv)
        b = ref.PointEvaluator(lf).eval(v, l, uv)
        c = ref.PointEvaluator(Coverage(turned["comp"], src_map(turned["synth"]["two"]))).eval(v, l, uv)
        e.append(rel_rmse(b, a))
        e0.append(rel_rmse(c, a))
    print(f"FIG Coverage with α vs factor images with α {max(e):.2e}; Coverage without α up to {max(e0):.3f}")
    # factor images: half floats and the direction lookup table, as in test_coverage_render
    assert max(e) < 5e-3 and max(e0) > 0.03


def src_map(sd):
    return read_exr(os.path.join(sd, "idmap.exr"), channels=["R", "G"]).astype(np.int64)


def test_closure_model_through_a_turned_map_reads_rotated_directions():
    """A closure model through ``Coverage`` with α: its values = the closures at the directions turned by
    hand by the α of tap 0 (the closures' normal and lobes live in the sample's frame)."""
    clo = _closure_model()
    rng = np.random.default_rng(9)
    h = w = 32
    alpha = np.where(rng.uniform(size=(h, w)) < 0.5, np.radians(90.0), np.radians(-30.0))
    idmap = np.stack(np.meshgrid(np.arange(w) % N, np.arange(h) % N), -1)
    n = 1500
    uv = rng.uniform(0, 1, size=(n, 2))
    v, l = np.tile(sph(35, 20), (n, 1)), np.tile(sph(50, 200), (n, 1))
    rows, cols, _ = fi.bilinear_taps(uv, w, h)
    a0 = alpha[rows[:, 0], cols[:, 0]]
    got = ref.PointEvaluator(Coverage(clo, idmap, frame_angle=alpha)).eval(v, l, uv)
    want = ref.PointEvaluator(Coverage(clo, idmap)).eval(_hand_rotated(v, a0), _hand_rotated(l, a0), uv)
    plain = ref.PointEvaluator(Coverage(clo, idmap)).eval(v, l, uv)
    print(f"FIG closures through a turned map: vs hand-rotated {np.abs(got - want).max():.2e}, "
          f"without α {rel_rmse(plain, got):.3f}")
    assert np.abs(got - want).max() <= 1e-5 * np.abs(want).max()
    assert rel_rmse(plain, got) > 0.02


_CLOSURE = {}


def _closure_model():
    """A closure fit of the 16² corduroy at 15 directions (seconds)."""
    if "m" not in _CLOSURE:
        load_methods()
        s = Sampling.from_rings([(0, 1, 0), (30, 6, 0), (60, 8, 0)], "coarse")
        btf = gonio.make_sample("corduroy", texels=N, views=s, lights=s, seed=1)
        _CLOSURE["m"] = encode(btf, "closure", iterations=4)
    return _CLOSURE["m"]


# ---------------------------------------------------------------------------
# bad α
# ---------------------------------------------------------------------------

def _write_raw_exr(path, chans):
    """An EXR with exactly these float32 channels (NaN allowed: write_exr refuses to write it)."""
    import OpenEXR
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                      {k: np.ascontiguousarray(v.astype(np.float32)) for k, v in chans.items()}) as f:
        f.write(str(path))


@pytest.mark.parametrize("bad,msg", [(np.nan, "NaN/Inf values in channel"), (100.0, "100 rad, outside")])
def test_bad_angles_are_refused_at_load_and_nothing_is_written(turned, tmp_path, bad, msg):
    sd = tmp_path / "synth"
    shutil.copytree(turned["synth"][30], sd)
    img = read_exr(sd / "idmap.exr", channels=["R", "G", "A"])
    img[20, 20, 2] = bad
    _write_raw_exr(sd / "idmap.exr", {"R": img[..., 0], "G": img[..., 1], "A": img[..., 2]})
    target = tmp_path / "f"
    shutil.copytree(turned["factors"][0], target)
    before = {p: (target / p).read_bytes() for p in os.listdir(target)}
    with pytest.raises(BTFError, match=msg) as e:
        ca.attach_coverage(target, sd)
    assert "idmap.exr" in str(e.value)
    assert {p: (target / p).read_bytes() for p in os.listdir(target)} == before
    with pytest.raises(BTFError, match=msg):
        fi.write_factor_images(turned["comp"], tmp_path / "new", coverage=str(sd))
    assert not (tmp_path / "new").exists()
    with pytest.raises(BTFError, match=msg):
        ci.coverage_source(turned["comp"], sd)
    # inside a factor folder (checksums updated, so only the angle check can refuse it)
    d = tmp_path / "f30"
    shutil.copytree(turned["factors"][30], d)
    p = d / ci.COVERAGE_FILE
    img = read_exr(p)
    img[20, 20, 3] = bad
    _write_raw_exr(p, {k: img[..., i] for i, k in enumerate("RGBA")})
    man = json.load(open(d / fi.MANIFEST))
    man["files"][ci.COVERAGE_FILE] = fi.file_record(str(p))
    json.dump(man, open(d / fi.MANIFEST, "w"))
    with pytest.raises(BTFError, match=msg) as e:
        fi.load_factor_images(d)
    assert ci.COVERAGE_FILE in str(e.value)


def test_a_flag_that_disagrees_with_the_channel_is_refused(turned, tmp_path):
    d = tmp_path / "f"
    shutil.copytree(turned["factors"][30], d)
    man = json.load(open(d / fi.MANIFEST))
    man["coverage"]["frame_rotation"] = False
    json.dump(man, open(d / fi.MANIFEST, "w"))
    with pytest.raises(BTFError, match="frame_rotation is false"):
        fi.load_factor_images(d)
    d0 = tmp_path / "f0"
    shutil.copytree(turned["factors"][0], d0)
    man = json.load(open(d0 / fi.MANIFEST))
    man["coverage"]["frame_rotation"] = True
    json.dump(man, open(d0 / fi.MANIFEST, "w"))
    with pytest.raises(BTFError, match="no frame angle channel"):
        fi.load_factor_images(d0)


# ---------------------------------------------------------------------------
# Blender
# ---------------------------------------------------------------------------

def _turned_reference(obj, deg, camera, light, size=(PX, PX), closure_views="stochastic", rotate=True,
                      layout=None):
    """The reference (``PointEvaluator``) on the 1 × 1 m plane whose UVs are turned by ``deg`` as
    ``test_synth_mesh.plane`` turns them (or laid by ``layout``: its UVs and frame), one sun: radiance
    (H, W, 3) and the chart-interior mask."""
    if not rotate:          # α forced 0: factor images (their map) or a Coverage
        if isinstance(obj, fi.LoadedFactors):
            obj.coverage.angle = None
        else:
            obj.frame_angle = None
    ev = ref.PointEvaluator(obj, closure_views)
    o, d = ref.camera_rays(parse_camera(camera), size)
    hit, P, _, _ = ref.intersect("plane", o, d, 1, 1)
    spec = parse_light(light)
    w = sph(spec["theta"], spec["phi"])
    F = frame(deg) if layout is None else layout.frame()
    uv = world_to_uv(P[:, :2], deg) if layout is None else layout.to_uv(P[:, :2])
    img = np.zeros((len(o), 3), np.float32)
    idx = np.flatnonzero(hit)
    vals = ev.eval((-d[idx]) @ F.T, np.tile(F @ w, (len(idx), 1)), uv[idx])
    img[idx] = vals * spec["strength"] * ref.SUN_RADIANCE_FACTOR
    inner = hit & np.all(np.abs(P[:, :2]) < 0.5 - (MARGIN + 0.5) / (UV_SCALE * ATLAS), axis=1)
    return img.reshape(size[1], size[0], 3), inner.reshape(size[1], size[0])


def _render_turned(build, deg, camera, light, tmp, svm=True, size=(PX, PX), samples=4, engine="cycles",
                   layout=None):
    S = _mod("scene")
    to_uv = (lambda g: world_to_uv(g, deg)) if layout is None else layout.to_uv
    scene = S.reset()
    obj = S.build_plane(scene, 1, 1)
    uvl = obj.data.uv_layers.active
    for loop in obj.data.loops:
        x, y, _ = obj.data.vertices[loop.vertex_index].co
        uvl.data[loop.index].uv = tuple(to_uv(np.array([[x, y]]))[0])
    obj.data.update()
    S.add_camera(scene, parse_camera(camera))
    S.add_light(scene, parse_light(light))
    S.setup_render(scene, engine, samples, size)
    obj.data.materials.append(build(scene))
    if engine == "cycles" and svm:
        scene.cycles.shading_system = False
    out = os.path.join(tmp, f"r{len(os.listdir(tmp))}.exr")
    S.render_to(scene, out)
    return read_exr(out)[..., :3]


def _check(label, img, truth, wrong, mask, bound, wrong_label="reference with α forced 0"):
    e, e0 = rel_rmse(img, truth, mask), rel_rmse(img, wrong, mask)
    print(f"FIG {label}: vs reference with α {e:.2e}, vs {wrong_label} {e0:.3f}")
    assert e < bound
    assert e0 > 2 * bound           # a path that ignores α fails: it renders the α-forced-0 picture


# the reference on the factor folder itself (the shaders' emulation: same half floats, same direction lookup),
# so the bound is test_coverage_render's Cycles-against-emulation bound at both cameras
@pytest.mark.bpy
@pytest.mark.parametrize("deg,view", [(90, TOP), (30, ORBIT)])
def test_osl_path_turns_the_frame(bpy, ext, turned, tmp_path, deg, view):
    om = _mod("osl_material")
    d = turned["factors"][deg]
    img = _render_turned(lambda s: om.build_osl_material("BTF", d, s, mip=False, eevee=None), deg, *view, str(tmp_path),
                         svm=False)
    truth, mask = _turned_reference(fi.load_factor_images(d), deg, *view)
    wrong, _ = _turned_reference(fi.load_factor_images(d), deg, *view, rotate=False)
    _check(f"osl {deg}° {view}", img, truth, wrong, mask, 5e-3)


@pytest.mark.bpy
@pytest.mark.parametrize("deg,view", [(90, TOP), (30, ORBIT)])
def test_realtime_path_in_cycles_turns_the_frame(bpy, ext, turned, tmp_path, deg, view):
    ng = _mod("nodegroups")
    d = turned["factors"][deg]
    img = _render_turned(lambda s: ng.build_realtime_material("BTF", d, max_lights=1, scene=s), deg, *view,
                         str(tmp_path))
    truth, mask = _turned_reference(fi.load_factor_images(d), deg, *view)
    wrong, _ = _turned_reference(fi.load_factor_images(d), deg, *view, rotate=False)
    _check(f"realtime {deg}° {view}", img, truth, wrong, mask, 5e-3)


@pytest.mark.bpy
def test_realtime_path_in_eevee_turns_the_frame(bpy, ext, turned, tmp_path):
    """EEVEE gets its own group (no fast path): the 90° plane; measured 4e-4 against the emulation, bound 1e-2
    (test_coverage_render allows EEVEE 3e-2; the α-forced-0 picture is 0.077 away)."""
    ng = _mod("nodegroups")
    d = turned["factors"][90]
    img = _render_turned(lambda s: ng.build_realtime_material("BTF", d, max_lights=1, scene=s), 90, *TOP,
                         str(tmp_path), engine="eevee")
    truth, mask = _turned_reference(fi.load_factor_images(d), 90, *TOP)
    wrong, _ = _turned_reference(fi.load_factor_images(d), 90, *TOP, rotate=False)
    _check("realtime eevee 90°", img, truth, wrong, mask, 1e-2)


@pytest.mark.bpy
@pytest.mark.parametrize("deg", [90, 30])
def test_closure_path_turns_the_frame(bpy, ext, turned, tmp_path, deg):
    from btf_addon.compress.closurefit import write_closure_images
    ng = _mod("nodegroups")
    clo = _closure_model()
    write_closure_images(clo, tmp_path / "c")
    ca.attach_coverage(tmp_path / "c", turned["synth"][deg])
    out = tmp_path / "renders"
    out.mkdir()
    img = _render_turned(lambda s: ng.build_closure_material("BTF", str(tmp_path / "c"), views="blend"), deg,
                         *ORBIT, str(out))
    # the truth: the closure model through Coverage of the same map; measured 1e-4, bound 3e-3 (the α-forced-0
    # picture is ≥ 0.012 away: the fitted Diffuse + GGX is less anisotropic than the table)
    truth, mask = _turned_reference(ci.coverage_source(clo, turned["synth"][deg]), deg, *ORBIT, closure_views="blend")
    wrong, _ = _turned_reference(ci.coverage_source(clo, turned["synth"][deg]), deg, *ORBIT, closure_views="blend",
                                 rotate=False)
    _check(f"closures {deg}° orbit", img, truth, wrong, mask, 3e-3)


def test_pack_keeps_the_views_the_turned_frame_reads(turned, tmp_path):
    """Packing for a camera keeps the views seen in the frame the shader looks up — turned by α over the
    chart (90°, a far oblique camera: its views lie in a narrow azimuth range): the reference render of the
    packed folder equals the full folder's (the views the unturned frame would keep lie 90° off)."""
    from btf_addon.workflow import pack
    cam, sun, size = "orbit:60,120,4", "sun:60,0", (32, 32)
    a = pack.reference_analysis(turned["factors"][90], cameras=[cam], lights=[sun], size=size)
    r = pack.pack_factors(turned["factors"][90], a, "BTF", str(tmp_path / "packed"), error_budget=0.0)
    assert 0 < r["views"]["kept"] < 15
    full = ref.render(fi.load_factor_images(turned["factors"][90]), "plane", cam, [sun], size=size)
    packed = ref.render(fi.load_factor_images(str(tmp_path / "packed")), "plane", cam, [sun], size=size)
    print(f"FIG pack 90° map: views kept {r['views']['kept']}/15, packed vs full {rel_rmse(packed, full):.2e}")
    assert full.max() > 0 and np.array_equal(full, packed)


def test_a_closure_folders_bad_angle_is_refused_at_load(turned, tmp_path):
    """A closure folder's map is checked like a factor folder's: an α of 100 rad (checksum updated) refused."""
    from btf_addon.compress.closurefit import read_closure_manifest, write_closure_images
    d = tmp_path / "c"
    write_closure_images(_closure_model(), d)
    m = ca.attach_coverage(d, turned["synth"][30])
    assert m["coverage"]["frame_rotation"] and read_closure_manifest(d, checksum=True)["coverage"]["file"]
    p = d / ci.COVERAGE_FILE
    img = read_exr(p)
    img[5, 5, 3] = 100.0
    _write_raw_exr(p, {k: img[..., i] for i, k in enumerate("RGBA")})
    man = json.load(open(d / "closure.json"))
    man["files"][ci.COVERAGE_FILE] = fi.file_record(str(p))
    json.dump(man, open(d / "closure.json", "w"))
    with pytest.raises(BTFError, match="100 rad, outside") as e:
        read_closure_manifest(d, checksum=True)
    assert ci.COVERAGE_FILE in str(e.value)


# ---------------------------------------------------------------------------
# mirrored charts (own UVs flipped in u: det of the UV -> surface Jacobian < 0)
# ---------------------------------------------------------------------------
# Every renderer's frame is T = normalized ∂P/∂u, B = N × T (no tangent sign), so +v maps to −B there. The
# synthesis flips the sample in UV space on such a chart and writes the frame angle in the (T, B) frame
# (charts docstring, step 7). Truth: the same world square as the unturned, unmirrored plane (α = 0, world frame).

class Layout:
    """One square chart of the test meshes: plane coordinates ``g`` (N, 2) in [−½, ½]² (world x, y about the
    square's centre) -> its own UV: turned by ``deg`` about the normal (``world_to_uv``'s formula), then
    mirrored in u (``u -> 1 − u``) or not, scaled by ``scale / UV_SCALE`` about ``centre``."""

    def __init__(self, deg, mirrored, centre=(0.5, 0.5), scale=UV_SCALE):
        c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
        M = np.array([[c, -s], [s, c]])
        if mirrored:
            M = np.diag([-1.0, 1.0]) @ M
        self.M = scale * M                          # d(u, v) / d(x, y)
        self.centre = np.asarray(centre, float)
        self.deg, self.mirrored = deg, mirrored

    def to_uv(self, g):
        return self.centre + np.asarray(g) @ self.M.T

    def to_world(self, uv):
        return (np.asarray(uv) - self.centre) @ np.linalg.inv(self.M).T

    def frame(self):
        """Rows T, B, N of the renderers' frame: T = normalized ∂P/∂u (column 0 of the inverse Jacobian),
        B = N × T, N = +z (the winding's normal)."""
        t = np.linalg.inv(self.M)[:, 0]
        T = np.array([t[0], t[1], 0.0]) / np.linalg.norm(t)
        Nz = np.array([0.0, 0.0, 1.0])
        return np.stack([T, np.cross(Nz, T), Nz])

    def frame_angle(self):
        """The angle world +x (the --direction) makes with T towards B: what channel A must hold."""
        F = self.frame()
        return np.arctan2(F[1, 0], F[0, 0])


def layout_mesh(layouts, size=1.0, n=4):
    """Unit squares side by side in z = 0 (square k centred at x = k − (K − 1)/2), each with its own UVs
    from its layout (one island each), normals +z."""
    P, F, UV = [], [], []
    for k, lay in enumerate(layouts):
        m = plane(size=size, n=n)
        off = np.array([k - 0.5 * (len(layouts) - 1), 0.0, 0.0])
        P.append(m.positions + off)
        F.append(m.faces + sum(len(p) for p in P[:-1]))
        UV.append(lay.to_uv(m.positions[m.faces][..., :2]))
    return A.Mesh(np.concatenate(P), np.concatenate(F), np.concatenate(UV))


MIRRORED = {deg: Layout(deg, True) for deg in (0, 30, 90)}
# one island mirrored (turned 30°), one not (turned 30°): frame angles −150° and +30°
MIXED = [Layout(30, True, centre=(0.27, 0.5), scale=0.3), Layout(30, False, centre=(0.73, 0.5), scale=0.3)]


@pytest.fixture(scope="module")
def mirrored(turned):
    d = turned["dir"]
    out = {"synth": {}, "factors": {}, "reports": {}}
    cases = [(("m", deg), layout_mesh([lay]), True) for deg, lay in MIRRORED.items()]
    cases += [(("m_old", 30), layout_mesh([MIRRORED[30]]), False), ("mixed", layout_mesh(MIXED), True),
              ("mixed_old", layout_mesh(MIXED), False)]
    for key, mesh, keep in cases:
        name = "_".join(map(str, key)) if isinstance(key, tuple) else key
        sd = str(d / f"synth_{name}")
        out["reports"][key] = run_surface_synth(str(d / "cord"), mesh, "tile", sd, size=(ATLAS, ATLAS),
                                                direction=(1, 0, 0), uv_mode="own", keep_handedness=keep)
        out["synth"][key] = sd
        fi.write_factor_images(turned["comp"], d / f"f_{name}", coverage=sd)
        out["factors"][key] = str(d / f"f_{name}")
    return out


def test_layout_frames_are_the_meshes_uv_tangent_frames():
    """The test's analytic frames (rows T, B, N) are the synthesized meshes' ∂P/∂u, N × ∂P/∂u and face
    normal (so the truth below is built in the frame every renderer uses); mirrored layouts have det < 0."""
    from btf_addon.synth import charts as C
    for lays in ([MIRRORED[0]], [MIRRORED[30]], [MIRRORED[90]], MIXED):
        m = layout_mesh(lays)
        dPdu, _, n = C.face_frames(m)
        per_square = len(m.faces) // len(lays)
        for k, lay in enumerate(lays):
            F = lay.frame()
            sl = slice(k * per_square, (k + 1) * per_square)
            t = dPdu[sl] / np.linalg.norm(dPdu[sl], axis=1, keepdims=True)
            assert np.abs(t - F[0]).max() < 1e-9 and np.abs(n[sl] - F[2]).max() < 1e-12
            assert (np.linalg.det(lay.M) < 0) == lay.mirrored
            assert np.all((A.uv_areas(m.uvs[sl]) < 0) == lay.mirrored)


def test_mirrored_charts_hold_the_frame_angle_in_the_tangent_frame(mirrored):
    """Each chart's α (report and channel A) is the angle of the direction (world +x) from T towards B of
    its own frame: x' = cos α·T + sin α·B is world +x on every chart, mirrored or not; the old placement's
    α (the UV angle) is not, on a turned mirrored chart."""
    cases = [(("m", deg), [lay]) for deg, lay in MIRRORED.items()] + [("mixed", MIXED)]
    for key, lays in cases:
        rep = mirrored["reports"][key]
        alpha = read_exr(os.path.join(mirrored["synth"][key], "idmap.exr"), channels=["A"])[..., 0]
        chart = np.load(os.path.join(mirrored["synth"][key], "charts.npy"))
        for c, lay in zip(rep["charts"], lays):        # charts in face order: square k is chart k
            assert c["mirrored"] == lay.mirrored
            a = np.unique(alpha[chart == c["chart"]])
            assert len(a) == 1
            F = lay.frame()
            x_rot = np.cos(a[0]) * F[0] + np.sin(a[0]) * F[1]
            print(f"FIG {key} chart {c['chart']}: α {np.degrees(a[0]):.2f}° (UV angle {c['uv_angle_deg']:.2f}°), "
                  f"x' vs world x {np.abs(x_rot - [1, 0, 0]).max():.1e}")
            assert np.abs(x_rot - [1, 0, 0]).max() < 1e-6
            assert np.radians(c["angle_deg"]) == pytest.approx(float(a[0]), abs=1e-6)
    old = mirrored["reports"][("m_old", 30)]["charts"][0]
    F = MIRRORED[30].frame()
    a = np.radians(old["angle_deg"])
    assert np.abs(np.cos(a) * F[0] + np.sin(a) * F[1] - [1, 0, 0]).max() > 0.5    # 60° off


def _source_at_world(xy, lay, g):
    """Source texel (x, y) int ``(N, 2)`` the ID map ``xy`` (H, W, 2) gives the chart point ``g`` (N, 2)."""
    uv = lay.to_uv(g)
    col = np.floor(uv[:, 0] * ATLAS).astype(int)
    row = np.floor((1 - uv[:, 1]) * ATLAS).astype(int)
    return xy[row, col]


def _source_steps(sd, lay, k=3):
    """``sd``: a synth folder or its ID map (H, W, 2). Mean change of the source texel (x, y), wrapped to (−N/2, N/2], over a step of ``k`` atlas texels
    along world +x and along world +y, at a 30² grid of chart-interior points: ``(2, 2)`` rows x-step,
    y-step, and the fraction of points whose two steps are exactly the truth (k, 0) and (0, −k)."""
    h = k / (np.linalg.norm(lay.M[:, 0]) * ATLAS)                  # k texels in world units
    t = np.linspace(-0.5, 0.5, 30) * (1 - 2 * (MARGIN + k) / (np.linalg.norm(lay.M[:, 0]) * ATLAS))
    g = np.stack(np.meshgrid(t, t), -1).reshape(-1, 2)
    xy = src_map(sd) if isinstance(sd, str) else sd
    s0 = _source_at_world(xy, lay, g)
    steps = []
    for e in ((h, 0.0), (0.0, h)):
        d = _source_at_world(xy, lay, g + e) - s0
        steps.append((d + N // 2 - 1) % N - (N // 2 - 1))
    exact = np.all(steps[0] == [k, 0], 1) & np.all(steps[1] == [0, -k], 1)
    return np.stack([s.mean(0) for s in steps]), exact.mean()


@pytest.mark.parametrize("deg", [0, 30, 90])
def test_mirrored_chart_keeps_the_samples_handedness(mirrored, turned, deg):
    """On the surface the sample's x axis runs along world +x and its y axis (up: source rows decreasing)
    along world +y, as on the unturned, unmirrored plane: a step of k texels along world x moves the source
    by (k, 0), along world y by (0, −k) — exactly at 0° and 90°, on average at 30° (nearest-texel rotation).
    The old placement (UV space as on an unmirrored chart; its map from synthesize_atlas) mirrors it at
    every angle: the y step is (0, +k)."""
    from btf_addon.synth import charts as C
    k = 3
    truth = np.array([[k, 0], [0, -k]])
    plain, exact_plain = _source_steps(turned["synth"][0], Layout(0, False))
    assert np.array_equal(plain, truth) and exact_plain == 1.0          # the unturned plane itself
    got, exact = _source_steps(mirrored["synth"][("m", deg)], MIRRORED[deg])
    print(f"FIG mirrored {deg}°: source steps along world x, y {got.round(2).tolist()} (truth {truth.tolist()}), "
          f"exact at {exact:.0%} of the points")
    if deg % 90 == 0:
        assert exact == 1.0
    else:
        assert np.abs(got - truth).max() < 0.1                       # measured 0.01
    old_map = C.synthesize_atlas(np.zeros((N, N, 2), np.float32), layout_mesh([MIRRORED[deg]]), ATLAS, ATLAS,
                                 method="tile", direction=(1, 0, 0), keep_handedness=False)["idmap"]
    old, _ = _source_steps(old_map, MIRRORED[deg])
    print(f"FIG mirrored {deg}° old placement: source steps {old.round(2).tolist()}")
    assert np.abs(old - truth).max() > k


def _centres(lay, offset=0.0):
    """Texel centres of the chart ``lay`` 3 texels in from its border: rows, cols, uv."""
    rr, cc = np.mgrid[0:ATLAS, 0:ATLAS]
    uv = np.stack([(cc.ravel() + 0.5) / ATLAS, 1 - (rr.ravel() + 0.5) / ATLAS], 1)
    side = np.linalg.norm(lay.M[:, 0]) * ATLAS                      # the square's side in texels
    ok = np.all(np.abs(lay.to_world(uv)) < 0.5 - MARGIN / side, axis=1)
    return rr.ravel()[ok], cc.ravel()[ok], uv[ok]


def _texel_errors(turned, sd, fd, lay, alpha_of=None):
    """rel. RMSE per direction pair of the reference at the chart-interior texel centres of ``lay`` (in
    ``lay``'s frame) against the unturned plane's texel centre that reads the same sample texel (world frame).
    ``alpha_of(lf)`` replaces the loaded map's α first (the old α)."""
    plain = ref.PointEvaluator(fi.load_factor_images(turned["factors"][0]))
    pm = src_map(turned["synth"][0])
    pr, pc, puv = _interior_centres(0)
    at = {tuple(pm[r, c]): i for i, (r, c) in enumerate(zip(pr, pc))}
    tm = src_map(sd)
    r, c, uv = _centres(lay)
    idx = np.array([at[tuple(tm[y, x])] for y, x in zip(r, c)])
    lf = fi.load_factor_images(fd)
    if alpha_of is not None:
        lf.coverage.angle = alpha_of(lf)
    ev = ref.PointEvaluator(lf)
    F = lay.frame()
    errs = []
    for (vt, vp), (lt, lp) in PAIRS:
        v, l = sph(vt, vp), sph(lt, lp)
        n = len(uv)
        got = ev.eval(np.tile(F @ v, (n, 1)), np.tile(F @ l, (n, 1)), uv)
        want = plain.eval(np.tile(v, (n, 1)), np.tile(l, (n, 1)), puv[idx])
        errs.append(rel_rmse(got, want))
    return np.array(errs)


@pytest.mark.parametrize("deg", [0, 30, 90])
def test_mirrored_texels_equal_unturned_texels_of_the_same_source(mirrored, turned, deg):
    """A texel centre of the mirrored plane and one of the unturned plane that read the same sample texel
    give the same reference value for the same world view and light (exact: the mirrored chart's turned
    frame is the world frame). With the old α (the UV angle: −α here) the 30° chart is read 60° off; at 0°
    the old α is the same (±180°) and at 90° 180° off, which corduroy's near point symmetry hides: the old
    placement's error there is its handedness (previous test)."""
    key = ("m", deg)
    errs = _texel_errors(turned, mirrored["synth"][key], mirrored["factors"][key], MIRRORED[deg])
    wrong = _texel_errors(turned, mirrored["synth"][key], mirrored["factors"][key], MIRRORED[deg],
                          alpha_of=lambda lf: -lf.coverage.angle)
    print(f"FIG mirrored {deg}° texel centres: rel. RMSE with α {errs.max():.2e}, old α "
          f"{wrong.min():.3f}..{wrong.max():.3f}")
    assert errs.max() < 1e-5
    if deg == 30:
        assert wrong.max() > 0.04


def _mirrored_region_means(ev, lay):
    """Mean value per direction pair over a 160² grid of world points of the chart interior of ``lay``."""
    side = np.linalg.norm(lay.M[:, 0]) * ATLAS
    t = np.linspace(-0.5, 0.5, 160) * (1 - 2 * MARGIN / side)
    g = np.stack(np.meshgrid(t, t), -1).reshape(-1, 2)
    uv = lay.to_uv(g)
    F = lay.frame()
    n = len(uv)
    return np.stack([ev.eval(np.tile(F @ sph(*v), (n, 1)), np.tile(F @ sph(*l), (n, 1)), uv).mean(0)
                     for v, l in PAIRS])


@pytest.mark.parametrize("deg", [0, 30, 90])
def test_mirrored_plane_renders_like_the_unturned_plane(mirrored, turned, deg):
    """The reference (bilinear through the map) over the mirrored chart's interior: the mean picture per
    direction pair equals the unturned, unmirrored plane's (bound 3e-3, as for turned UVs); the old
    synthesis of the mirrored 30° plane (a real run with keep_handedness=False) does not."""
    plain = _region_means(ref.PointEvaluator(fi.load_factor_images(turned["factors"][0])), 0, np.eye(3))
    peak = np.abs(plain).max()
    good = _mirrored_region_means(ref.PointEvaluator(fi.load_factor_images(mirrored["factors"][("m", deg)])),
                                  MIRRORED[deg])
    e_good = np.abs(good - plain).max() / peak
    msg = f"FIG mirrored {deg}° region means vs unturned: {e_good:.2e}"
    if deg == 30:
        bad = _mirrored_region_means(ref.PointEvaluator(fi.load_factor_images(mirrored["factors"][("m_old", 30)])),
                                     MIRRORED[30])
        e_bad = np.abs(bad - plain).max() / peak
        msg += f", old synthesis {e_bad:.2e}"
        assert e_bad > 3e-2
    print(msg)
    assert e_good < 3e-3


def test_one_mirrored_and_one_unmirrored_chart_each_get_it_right(mirrored, turned):
    """Own UVs with a mirrored island (turned 30°) beside an unmirrored one (turned 30°): each chart's texel
    centres equal the unturned plane's of the same sample texel, and each keeps the handedness; the old
    synthesis is wrong on the mirrored chart only (the unmirrored one is unchanged)."""
    k = 3
    truth = np.array([[k, 0], [0, -k]])
    for i, lay in enumerate(MIXED):
        # the square's plane coordinates: lay.to_uv maps the square about its own centre
        errs = _texel_errors(turned, mirrored["synth"]["mixed"], mirrored["factors"]["mixed"], lay)
        old = _texel_errors(turned, mirrored["synth"]["mixed_old"], mirrored["factors"]["mixed_old"], lay)
        steps, _ = _source_steps(mirrored["synth"]["mixed"], lay)
        old_steps, _ = _source_steps(mirrored["synth"]["mixed_old"], lay)
        print(f"FIG mixed mesh chart {i} ({'mirrored' if lay.mirrored else 'unmirrored'}): texel centres with α "
              f"{errs.max():.2e}, old synthesis {old.max():.3f}; source steps {steps.round(2).tolist()}, "
              f"old {old_steps.round(2).tolist()}")
        assert errs.max() < 1e-5
        assert np.abs(steps - truth).max() < 0.1
        if lay.mirrored:
            assert old.max() > 0.04 and np.abs(old_steps - truth).max() > k
        else:
            assert old.max() < 1e-5 and np.array_equal(src_map(mirrored["synth"]["mixed"])[_centres(lay)[:2]],
                                                       src_map(mirrored["synth"]["mixed_old"])[_centres(lay)[:2]])


@pytest.mark.bpy
@pytest.mark.parametrize("path", ["realtime", "osl", "closure"])
def test_blender_paths_on_a_mirrored_chart(bpy, ext, mirrored, tmp_path, path):
    """The mirrored 30° plane in Cycles (the real-time group, SVM; OSL; the closure group): Blender's UV
    tangent on a mirrored chart is the frame the synthesis assumed (T = ∂P/∂u, B = N × T), so the render
    equals the reference through the same map on that plane (bounds as for turned UVs: 5e-3, closures 3e-3
    against the model through ``Coverage``), and the old synthesis's reference picture lies far from it
    (measured 9.7e-5 / 8.7e-5 against 0.53 / 0.036). EEVEE (not run here: one EEVEE test per file) measured
    6.5e-3, all of it one border pixel (median 3.5e-5)."""
    lay = MIRRORED[30]
    d = mirrored["factors"][("m", 30)]
    truth_src = old_src = None
    bound, views = 5e-3, "stochastic"
    if path == "osl":
        om = _mod("osl_material")
        img = _render_turned(lambda s: om.build_osl_material("BTF", d, s, mip=False, eevee=None), 30, *ORBIT, str(tmp_path),
                             svm=False, layout=lay)
    elif path == "realtime":
        ng = _mod("nodegroups")
        img = _render_turned(lambda s: ng.build_realtime_material("BTF", d, max_lights=1, scene=s), 30, *ORBIT,
                             str(tmp_path), layout=lay)
    else:
        from btf_addon.compress.closurefit import write_closure_images
        ng = _mod("nodegroups")
        clo = _closure_model()
        write_closure_images(clo, tmp_path / "c")
        ca.attach_coverage(tmp_path / "c", mirrored["synth"][("m", 30)])
        out = tmp_path / "renders"
        out.mkdir()
        img = _render_turned(lambda s: ng.build_closure_material("BTF", str(tmp_path / "c"), views="blend"), 30,
                             *ORBIT, str(out), layout=lay)
        truth_src = ci.coverage_source(clo, mirrored["synth"][("m", 30)])
        old_src = ci.coverage_source(clo, mirrored["synth"][("m_old", 30)])
        bound, views = 3e-3, "blend"
    if truth_src is None:
        truth_src = fi.load_factor_images(d)
        old_src = fi.load_factor_images(mirrored["factors"][("m_old", 30)])
    truth, mask = _turned_reference(truth_src, 30, *ORBIT, layout=lay, closure_views=views)
    old, _ = _turned_reference(old_src, 30, *ORBIT, layout=lay, closure_views=views)
    _check(f"{path} mirrored 30°", img, truth, old, mask, bound, "the old synthesis's reference")


@pytest.mark.parametrize("uv_mode", ["repack", "own"])
def test_a_mirrored_island_keeps_the_handedness_without_a_frame_angle(uv_mode):
    """Repacked UVs (turned in UV along the direction: α ≈ 0, no A) and own UVs without a direction (α = 0)
    keep a mirrored island mirrored: the sample is still flipped there, so it keeps its handedness. Repacked
    along world x: a 3-texel step along world x / y moves the source by (3, 0) / (0, −3), as on the unturned
    plane; own UVs without a direction put the sample's x along +u, which is world −x on this island: the
    sample turned 180° ((−3, 0) / (0, +3)). The old placement mirrors both (its y step has the other sign)."""
    from btf_addon.synth import charts as C
    mesh = layout_mesh([MIRRORED[30] if uv_mode == "repack" else MIRRORED[0]])
    direction = (1, 0, 0) if uv_mode == "repack" else None
    m, (W, H), info = C.prepare_atlas(mesh, size=(ATLAS, ATLAS), uv_mode=uv_mode, direction=direction)
    assert info["uv_mode"] == uv_mode
    # the new UVs of the square: an affine map of its plane coordinates (one chart, flat)
    dPdu, dPdv, _ = C.face_frames(m)
    duv_dxy = np.linalg.inv(np.stack([dPdu[0, :2], dPdv[0, :2]], 1))
    origin = m.uvs[0, 0] - m.positions[m.faces[0, 0], :2] @ duv_dxy.T
    step = 3 / np.linalg.norm(duv_dxy[:, 0] * [W, H])                 # 3 texels along world x, in world units
    t = np.linspace(-0.3, 0.3, 20)
    g = np.stack(np.meshgrid(t, t), -1).reshape(-1, 2)

    def steps(idmap):
        def at(p):
            uv = origin + p @ duv_dxy.T
            return idmap[np.floor((1 - uv[:, 1]) * H).astype(int), np.floor(uv[:, 0] * W).astype(int)]
        return np.stack([((at(g + e) - at(g) + N // 2 - 1) % N - (N // 2 - 1)).mean(0)
                         for e in ((step, 0.0), (0.0, step))])

    E = np.zeros((N, N, 2), np.float32)
    truth = np.array([[3, 0], [0, -3]]) * (1 if uv_mode == "repack" else -1)
    for keep in (True, False):
        r = C.synthesize_atlas(E, m, W, H, method="tile", direction=direction, rotate_frame=uv_mode == "own",
                               keep_handedness=keep)
        assert r["charts"][0]["mirrored"] and abs(r["charts"][0]["angle_deg"]) < 1e-9
        assert not np.any(r["frame_angle"] != 0)
        got = steps(r["idmap"])
        print(f"FIG mirrored island, {uv_mode} UVs, {'flipped' if keep else 'old placement'}: source steps "
              f"{got.round(2).tolist()}")
        if keep:
            assert np.abs(got - truth).max() < 0.1
        else:
            assert np.abs(got - truth).max() > 3
