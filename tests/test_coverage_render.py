"""Synthesized coverage (issue 9 §3): every render path reads the factors through the ID map.

Truth, independent of the code under test:

* ``decode_points`` through a map is checked exactly against the plain factor images (no map) decoded at
  the source texels that the synth output itself names — ``idmap.exr`` for quilting, and for Wang tiles
  ``synth.wang.WangTiles.idmap`` of the written tile set (UVs beyond 0..1 included: the cells go on) —
  blended per corner with the bilinear weights of the output grid;
* the numpy reference renderer through ``synth.coverage.Coverage`` of the same map (its own dependent
  lookup: a BTF source whose texels are the mapped ones) for every Blender path.

Scenes are tiny: a 16² leather sample (UBO2003 81 × 81; a 15-direction one for the closure fit), a
32 × 32 output grid (quilt patch 8, Wang tile 8), 32² px, 4 samples. Bounds (measured figures printed as
FIG lines with -s): Cycles against the emulation ≤ 0.5 % (float32 shader vs float64, Cycles' 0.01 px
pixel filter; measured 0.03–0.12 %); the emulation against the reference through ``Coverage`` ≤ 0.5 % at
measured directions (half floats, measured 0.01 %) and ≤ 2 % at unmeasured ones (the 255² direction
lookup, measured 0.04 %); EEVEE ≤ 3 %. Pixels within 1.6 output texels of the plane's rim are left out
(a non-tileable Wang map continues its cells past UV 1 while ``Coverage`` wraps; and silhouette pixels).
"""
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from btf_addon import BTFError
from btf_addon.capture import gonio
from btf_addon.data.btf import write_native
from btf_addon.compress import encode, load_methods
from btf_addon.fileio.imageio import read_exr, write_exr
from btf_addon.render import coverage_attach as ca, coverage_images as ci
from btf_addon.render import factor_images as fi
from btf_addon.render import reference as ref
from btf_addon.render.cli import parse_camera, parse_light
from btf_addon.data.sampling import Sampling
from btf_addon.synth.cli import run_synth
from btf_addon.synth.coverage import Coverage
from btf_addon.synth.wang import WangTiles
from render_helpers import blender_module as _mod, rel_rmse

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
N = 16
OUT = 32
SUN = "sun:30,60"           # a measured light direction of UBO2003
ORBIT = "orbit:40,30,1.8"


@pytest.fixture(scope="module")
def cov(tmp_path_factory):
    d = tmp_path_factory.mktemp("cov")
    load_methods()
    btf = gonio.make_sample("leather", texels=N, seed=3)
    write_native(btf, d / "leather")
    run_synth(str(d / "leather"), "quilt", OUT, OUT, out=str(d / "quilt"), params={"patch": 8, "overlap": 2})
    run_synth(str(d / "leather"), "wang", OUT, OUT, out=str(d / "wang"), params={"tile": 8})
    models = {"fmf": encode(btf, "fmf", components=4), "pcmf": encode(btf, "pcmf", clusters=4, components=4),
              "pvmf": encode(btf, "pvmf", components=3)}
    dirs = {}
    for name, comp in models.items():
        fi.write_factor_images(comp, d / f"{name}_plain")
        dirs[name] = str(d / f"{name}_plain")
    for name, kind in (("fmf", "quilt"), ("fmf", "wang"), ("pcmf", "wang"), ("pvmf", "quilt")):
        key = f"{name}_{kind}"
        if kind == "quilt":         # both entry points: write_factor_images(coverage=) and attach_coverage
            fi.write_factor_images(models[name], d / key, coverage=str(d / kind))
        else:
            shutil.copytree(dirs[name], d / key)
            ca.attach_coverage(d / key, d / kind)
        dirs[key] = str(d / key)
    return {"btf": btf, "dir": d, "models": models, "dirs": dirs, "quilt": str(d / "quilt"), "wang": str(d / "wang")}


def _truth_map(synth_dir, origin, size):
    """int (H, W, 2) source (x, y) of output texels origin + (row, col), from the synth output alone."""
    s = json.load(open(os.path.join(synth_dir, "synth.json")))
    if s["method"] != "wang":
        m = read_exr(os.path.join(synth_dir, "idmap.exr"), channels=["R", "G"]).astype(np.int64)
        rr, cc = np.meshgrid(np.arange(size[1]) + origin[0], np.arange(size[0]) + origin[1], indexing="ij")
        return m[rr % m.shape[0], cc % m.shape[1]]
    T = s["wang"]["tile"]
    atlas = read_exr(os.path.join(synth_dir, "wang_tiles.exr"), channels=["R", "G"]).astype(np.int64)
    tiles = np.zeros((16, T, T, 2), np.int32)
    for t in range(16):
        blk = atlas[(t // 4) * T:(t // 4 + 1) * T, (t % 4) * T:(t % 4 + 1) * T]
        tiles[t] = np.stack([blk[..., 1], blk[..., 0]], -1)          # WangTiles holds (y, x)
    yx = WangTiles(tiles, T).idmap(size[1], size[0], origin=origin)
    return yx[..., ::-1]


def _dirs(n, rng):
    v = rng.normal(size=(n, 3))
    v[:, 2] = np.abs(v[:, 2]) + 0.3
    return v / np.linalg.norm(v, axis=1, keepdims=True)


@pytest.mark.parametrize("key", ["fmf_quilt", "fmf_wang", "pcmf_wang", "pvmf_quilt"])
@pytest.mark.parametrize("level", [0, 1])
def test_decode_points_through_the_map_blends_the_mapped_corners(cov, key, level):
    """decode_points through a map = the plain factors at each corner's source texel (from the synth files),
    blended with the output grid's bilinear weights; per corner, so clusters and per-view sets follow."""
    rng = np.random.default_rng(7)
    lf = fi.load_factor_images(cov["dirs"][key])
    plain = fi.load_factor_images(cov["dirs"][key.split("_")[0]])
    wang = key.endswith("wang")
    n = 300
    uv = rng.uniform(-0.7, 1.6, size=(n, 2)) if wang else rng.uniform(0, 1, size=(n, 2))
    v, l = _dirs(n, rng), _dirs(n, rng)
    got = lf.decode_points(v, l, uv, level=level)
    s = 1 << level
    gw, gh, sw, sh = OUT // s, OUT // s, N // s, N // s
    fx, fy = uv[:, 0] * gw - 0.5, (1 - uv[:, 1]) * gh - 0.5
    x0, y0 = np.floor(fx).astype(int), np.floor(fy).astype(int)
    tx, ty = fx - x0, fy - y0
    # the truth map over a window holding every tap (level-0 texels of the block corners)
    lo_r, lo_c = (y0.min() - 1) * s, (x0.min() - 1) * s
    size = ((x0.max() + 3) * s - lo_c, (y0.max() + 3) * s - lo_r)
    tm = _truth_map(cov["wang" if wang else "quilt"], (lo_r, lo_c), size)
    want = 0
    for dx, dy, w in ((0, 0, (1 - tx) * (1 - ty)), (1, 0, tx * (1 - ty)), (0, 1, (1 - tx) * ty), (1, 1, tx * ty)):
        r, c = (y0 + dy) * s - lo_r, (x0 + dx) * s - lo_c
        sx, sy = tm[r, c, 0] // s, tm[r, c, 1] // s
        suv = np.stack([(sx + 0.5) / sw, 1 - (sy + 0.5) / sh], 1)
        want = want + w[:, None] * plain.decode_points(v, l, suv, level=level)
    err = np.abs(got - want).max() / np.abs(want).max()
    print(f"FIG {key} level {level}: max |decode through the map - mapped plain decode| / max = {err:.2e}")
    assert err < 2e-5
    assert lf.coverage.levels >= 2 and lf.n_levels >= 2


def test_reference_through_factor_images_matches_the_reference_through_coverage(cov):
    """The reference renderer on factor images with a map = on ``Coverage`` of the same model and map."""
    for key, cam in (("fmf_quilt", "top-ortho"), ("pcmf_wang", ORBIT)):
        lf = fi.load_factor_images(cov["dirs"][key])
        model = cov["models"][key.split("_")[0]]
        src = ci.coverage_source(model, cov[key.split("_")[1]])
        assert isinstance(src, Coverage) and (src.width, src.height) == (OUT, OUT)
        a = ref.render(lf, "plane", cam, [SUN], size=(OUT, OUT))
        b = ref.render(src, "plane", cam, [SUN], size=(OUT, OUT))
        m = _interior(cam, (OUT, OUT))
        e = rel_rmse(a, b, m)
        print(f"FIG reference {key} {cam}: factor images vs Coverage {e:.2e}")
        assert e < (5e-3 if cam == "top-ortho" else 2e-2)
        # and the map matters: without it the same render is another picture
        plain = ref.render(fi.load_factor_images(cov["dirs"][key.split("_")[0]]), "plane", cam, [SUN],
                           size=(OUT, OUT))
        assert rel_rmse(plain, b, m) > 0.1


def _interior(camera, size, margin=1.6 / OUT):
    o, d = ref.camera_rays(parse_camera(camera), size)
    hit, _, uv, _ = ref.intersect("plane", o, d, OUT, OUT)
    return (hit & np.all((uv > margin) & (uv < 1 - margin), axis=1)).reshape(size[1], size[0])


# ---------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------

def _bad_synth(cov, tmp_path, mutate):
    d = tmp_path / "bad_synth"
    shutil.copytree(cov["quilt"], d)
    m = read_exr(d / "idmap.exr")
    mutate(m)
    write_exr(d / "idmap.exr", m)
    return d


@pytest.mark.parametrize("what,mutate,msg", [
    ("x past the sample", lambda m: m.__setitem__((3, 5, 0), N), "points outside the 16×16 sample"),
    ("negative y", lambda m: m.__setitem__((0, 0, 1), -1), "points outside the 16×16 sample"),
    ("not whole", lambda m: m.__setitem__((2, 2, 0), 3.5), "not whole texels"),
])
def test_out_of_range_maps_are_refused_and_nothing_is_written(cov, tmp_path, what, mutate, msg):
    bad = _bad_synth(cov, tmp_path, mutate)
    target = tmp_path / "f"
    shutil.copytree(cov["dirs"]["fmf"], target)
    before = {p: (target / p).read_bytes() for p in os.listdir(target)}
    with pytest.raises(BTFError, match=msg) as e:
        ca.attach_coverage(target, bad)
    assert "idmap.exr" in str(e.value)
    assert {p: (target / p).read_bytes() for p in os.listdir(target)} == before
    with pytest.raises(BTFError, match=msg):
        fi.write_factor_images(cov["models"]["fmf"], tmp_path / "new", coverage=str(bad))
    assert not (tmp_path / "new").exists()


def test_a_map_of_another_sample_size_is_refused(cov, tmp_path):
    small = encode(gonio.make_sample("leather", texels=8, seed=3), "fmf", components=2)
    with pytest.raises(BTFError, match="synthesized from a 16×16 sample"):
        fi.write_factor_images(small, tmp_path / "s", coverage=cov["quilt"])
    assert not (tmp_path / "s").exists()


def test_a_damaged_map_is_refused_at_load_and_by_the_checksum(cov, tmp_path):
    d = tmp_path / "f"
    shutil.copytree(cov["dirs"]["fmf_quilt"], d)
    man = json.load(open(d / fi.MANIFEST))
    assert man["coverage"]["file"] in man["files"] and man["coverage"]["method"] == "quilt"
    p = d / man["coverage"]["file"]
    raw = bytearray(p.read_bytes())
    raw[len(raw) // 2] ^= 0xFF                  # same size, other bytes
    p.write_bytes(bytes(raw))
    with pytest.raises(BTFError, match="sha256") as e:
        fi.check_factor_files(d)
    assert "coverage_idmap.exr" in str(e.value)
    p.write_bytes(bytes(raw[:100]))             # truncated: refused on every load (one stat)
    with pytest.raises(BTFError, match="coverage_idmap.exr"):
        fi.load_factor_images(d)
    # a contiguity hint (B) that disagrees with the coordinates, even with matching checksums
    shutil.copy(os.path.join(cov["dirs"]["fmf_quilt"], ci.COVERAGE_FILE), p)
    img = read_exr(p)
    bit0 = np.mod(img[..., 2], 2)           # B is a per-level bitmask; bit 0 the level-0 hint
    assert bit0.min() == 0 and bit0.max() == 1                      # patches and seams both present
    img[..., 2] += 1 - 2 * bit0
    write_exr(p, img)
    man["files"][ci.COVERAGE_FILE] = fi.file_record(str(p))
    json.dump(man, open(d / fi.MANIFEST, "w"))
    with pytest.raises(BTFError, match="contiguity channel"):
        fi.load_factor_images(d)


def test_closure_folders_take_the_map_too(cov, tmp_path):
    from btf_addon.compress.closurefit import read_closure_manifest, write_closure_images
    clo = _closure_model()
    write_closure_images(clo, tmp_path / "c")
    m = ca.attach_coverage(tmp_path / "c", cov["wang"])
    assert m["images"]["coverage"] == ci.COVERAGE_WANG_FILE and m["coverage"]["wang"]["tile"] == 8
    again = read_closure_manifest(tmp_path / "c", checksum=True)
    assert again["coverage"]["file"] in again["files"]
    # attaching another map replaces it
    m2 = ca.attach_coverage(tmp_path / "c", cov["quilt"])
    assert m2["coverage"]["method"] == "quilt" and not (tmp_path / "c" / ci.COVERAGE_WANG_FILE).exists()
    p = tmp_path / "c" / ci.COVERAGE_FILE
    p.write_bytes(p.read_bytes()[:-10])
    with pytest.raises(BTFError, match="coverage_idmap.exr"):
        read_closure_manifest(tmp_path / "c")


_CLOSURE = {}


def _closure_model():
    """A closure fit of a 16² leather sample measured at 15 directions (the fit of 81 × 81 takes a minute)."""
    if "m" not in _CLOSURE:
        s = Sampling.from_rings([(0, 1, 0), (30, 6, 0), (60, 8, 0)], "coarse")
        btf = gonio.make_sample("leather", texels=N, views=s, lights=s, seed=3)
        _CLOSURE["m"] = encode(btf, "closure", iterations=4)
    return _CLOSURE["m"]


# ---------------------------------------------------------------------------
# Blender
# ---------------------------------------------------------------------------

def _render(ext, build, camera, light=SUN, engine="cycles", size=(OUT, OUT), samples=4, svm=True, tmp=None):
    S = _mod("scene")
    scene = S.reset()
    plane = S.build_plane(scene, OUT, OUT)
    S.add_camera(scene, parse_camera(camera))
    S.add_light(scene, parse_light(light))
    S.setup_render(scene, engine, samples, size)
    plane.data.materials.append(build(scene))
    if engine == "cycles" and svm:
        scene.cycles.shading_system = False
    out = os.path.join(tmp, f"r{len(os.listdir(tmp))}.exr")
    S.render_to(scene, out)
    return read_exr(out)[..., :3]


def _emulation_and_truth(cov, key, cam):
    """The reference renderer on the factor folder's own lookup (the shaders' emulation) and on the model
    through ``Coverage`` (the independent truth), plane, one sun, OUT² px."""
    emu = ref.render(fi.load_factor_images(cov["dirs"][key]), "plane", cam, [SUN], size=(OUT, OUT))
    truth = ref.render(ci.coverage_source(cov["models"][key.split("_")[0]], cov[key.split("_")[1]]), "plane", cam,
                       [SUN], size=(OUT, OUT))
    return emu, truth


def _check(label, img, emu, truth, mask, emu_bound, truth_bound):
    e1, e2 = rel_rmse(img, emu, mask), rel_rmse(img, truth, mask)
    print(f"FIG {label}: vs emulation {e1:.2e}, vs reference through Coverage {e2:.2e}")
    assert e1 < emu_bound
    assert e2 < truth_bound


@pytest.mark.bpy
@pytest.mark.parametrize("key,cam", [("fmf_quilt", "top-ortho"), ("fmf_wang", ORBIT), ("pcmf_wang", ORBIT),
                                     ("pvmf_quilt", ORBIT)])
def test_osl_path_through_the_map(bpy, ext, cov, tmp_path, key, cam):
    om = _mod("osl_material")
    # mip off: the emulation and the reference read level 0 (the minified case is the next test)
    img = _render(ext, lambda s: om.build_osl_material("BTF", cov["dirs"][key], s, mip=False, eevee=None), cam, svm=False,
                  tmp=str(tmp_path))
    emu, truth = _emulation_and_truth(cov, key, cam)
    _check(f"osl {key} {cam}", img, emu, truth, _interior(cam, (OUT, OUT)), 5e-3,
           5e-3 if cam == "top-ortho" else 2e-2)


@pytest.mark.bpy
def test_osl_minified_plane_reads_the_mip_level_through_the_map(bpy, ext, cov, tmp_path):
    """32 × 32 output texels on 8 × 8 pixels: footprint 4 texels -> level 2 (output grid 8², the map read at
    every 4th texel, factors' level 2 at source // 4); against decode_points(level=2) at the pixel centres."""
    om = _mod("osl_material")
    key = "fmf_quilt"
    px = 8
    img = _render(ext, lambda s: om.build_osl_material("BTF", cov["dirs"][key], s, eevee=None), "top-ortho", svm=False,
                  size=(px, px), tmp=str(tmp_path))
    lf = fi.load_factor_images(cov["dirs"][key])
    jj, ii = np.meshgrid(np.arange(px) + 0.5, np.arange(px) + 0.5)
    uv = np.stack([jj.ravel() / px, 1 - ii.ravel() / px], 1)
    sun = np.array([np.sin(np.radians(30)) * np.cos(np.radians(60)), np.sin(np.radians(30)) * np.sin(np.radians(60)),
                    np.cos(np.radians(30))])
    vals = {lv: (lf.decode_points(np.tile([0, 0, 1.0], (px * px, 1)), np.tile(sun, (px * px, 1)), uv, level=lv)
                 / np.pi).reshape(px, px, 3) for lv in (0, 2)}
    e2, e0 = rel_rmse(img, vals[2]), rel_rmse(img, vals[0])
    print(f"FIG osl minified through the map: vs level 2 {e2:.2e}, vs level 0 {e0:.2e}")
    assert e2 < 5e-3 and e0 > 10 * e2


@pytest.mark.bpy
@pytest.mark.parametrize("key,cam", [("fmf_quilt", "top-ortho"), ("fmf_wang", ORBIT), ("pcmf_wang", "top-ortho")])
def test_realtime_path_in_cycles_through_the_map(bpy, ext, cov, tmp_path, key, cam):
    ng = _mod("nodegroups")
    img = _render(ext, lambda s: ng.build_realtime_material("BTF", cov["dirs"][key], max_lights=1, scene=s), cam,
                  tmp=str(tmp_path))
    emu, truth = _emulation_and_truth(cov, key, cam)
    _check(f"realtime {key} {cam}", img, emu, truth, _interior(cam, (OUT, OUT)), 5e-3,
           5e-3 if cam == "top-ortho" else 2e-2)


@pytest.mark.bpy
def test_realtime_path_in_eevee_through_a_wang_map(bpy, ext, cov, tmp_path):
    ng = _mod("nodegroups")
    key = "fmf_wang"
    img = _render(ext, lambda s: ng.build_realtime_material("BTF", cov["dirs"][key], max_lights=1, scene=s),
                  "top-ortho", engine="eevee", tmp=str(tmp_path))
    emu, truth = _emulation_and_truth(cov, key, "top-ortho")
    _check("realtime eevee fmf_wang", img, emu, truth, _interior("top-ortho", (OUT, OUT)), 3e-2, 3e-2)


@pytest.mark.bpy
def test_closure_path_in_cycles_through_the_map(bpy, ext, cov, tmp_path):
    from btf_addon.compress.closurefit import write_closure_images
    ng = _mod("nodegroups")
    clo = _closure_model()
    write_closure_images(clo, tmp_path / "c")
    ca.attach_coverage(tmp_path / "c", cov["quilt"])
    out = tmp_path / "renders"
    out.mkdir()
    img = _render(ext, lambda s: ng.build_closure_material("BTF", str(tmp_path / "c"), views="blend"), ORBIT,
                  tmp=str(out))
    truth = ref.render(ci.coverage_source(clo, cov["quilt"]), "plane", ORBIT, [SUN], size=(OUT, OUT),
                       closure_views="blend")
    plain = ref.render(clo, "plane", ORBIT, [SUN], size=(OUT, OUT), closure_views="blend")
    m = _interior(ORBIT, (OUT, OUT))
    e = rel_rmse(img, truth, m)
    print(f"FIG closures quilt orbit: vs reference through Coverage {e:.2e} (without the map {rel_rmse(img, plain, m):.2f})")
    assert e < 1e-2 and rel_rmse(img, plain, m) > 0.1


@pytest.mark.bpy
def test_guard_refuses_a_damaged_map(bpy, ext, cov, tmp_path):
    guard, ng = _mod("guard"), _mod("nodegroups")
    S = _mod("scene")
    d = tmp_path / "f"
    shutil.copytree(cov["dirs"]["fmf_quilt"], d)
    scene = S.reset()
    plane = S.build_plane(scene, OUT, OUT)
    S.add_light(scene, parse_light(SUN))
    plane.data.materials.append(ng.build_realtime_material("BTF", str(d), max_lights=1, scene=scene))
    assert guard.check_scene(scene) == {}
    p = d / ci.COVERAGE_FILE
    raw = bytearray(p.read_bytes())
    raw[-20] ^= 0x55
    p.write_bytes(bytes(raw))
    bad = guard.check_scene(scene)
    assert list(bad) == ["BTF"] and "coverage_idmap.exr" in bad["BTF"] and "sha256" in bad["BTF"]


@pytest.mark.bpy
def test_render_cli_coverage_in_every_path_and_the_reference(cov, tmp_path):
    """``render --coverage DIR`` for osl (the raw table), realtime (FMF) and closures (a closure container),
    each against ``--reference --coverage DIR`` of the same input; a map that points outside is exit 2."""
    fmf_dir, clo_dir = tmp_path / "fmf", tmp_path / "clo"
    cov["models"]["fmf"].save(fmf_dir)
    _closure_model().save(clo_dir)
    env = dict(os.environ, PYTHONPATH=ROOT)

    def run(src, *extra, code=0):
        out = tmp_path / f"{len(os.listdir(tmp_path))}.exr"
        r = subprocess.run([sys.executable, "-m", "btf_addon", "render", "--btf", str(src), "--scene", "plane",
                            "--camera", "top-ortho", "--light", SUN, "--samples", "2", "--out", str(out),
                            "--coverage", cov["quilt"], "--closure-views", "blend", *extra],
                           cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
        assert r.returncode == code, r.stderr[-2000:]
        return r if code else read_exr(out)[..., :3]

    m = _interior("top-ortho", (OUT, OUT))
    for src, path, bound in ((cov["dir"] / "leather", "osl", 5e-3), (fmf_dir, "realtime", 5e-3),
                             (clo_dir, "closures", 1e-2)):
        img, truth = run(src, "--path", path), run(src, "--reference")
        assert img.shape == truth.shape == (OUT, OUT, 3)        # the map's grid sets the default size
        e = rel_rmse(img, truth, m)
        print(f"FIG cli --coverage {path}: vs --reference {e:.2e}")
        assert e < bound
        if path == "realtime":
            # one corner per sample at the seams: the option reaches the group (the picture is not the blend's)
            # and still converges to the reference (noise, not bias; the group's own test measures the rate)
            sto = run(src, "--path", path, "--realtime-corners", "stochastic", "--samples", "64")
            e_sto = rel_rmse(sto, truth, m)
            print(f"FIG cli --coverage realtime --realtime-corners stochastic (64 spp): vs --reference {e_sto:.2e}")
            assert np.abs(sto - img).max() > 1e-4
            assert e_sto < 3e-2
    bad = _bad_synth(cov, tmp_path / "b", lambda a: a.__setitem__((1, 1, 0), 99))
    r = subprocess.run([sys.executable, "-m", "btf_addon", "render", "--btf", str(fmf_dir), "--path", "realtime",
                        "--out", str(tmp_path / "x.exr"), "--coverage", str(bad)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "points outside" in r.stderr and not (tmp_path / "x.exr").exists()
