"""The OSL shader's cost through an ID map (issue 9 §3/§8): what it is made of, and that the cheaper code
computes what the exact lookup says.

* The generated source holds ONE copy of the tap and spatial code whatever the MIP level count (the level
  picks each texture call's file): OSL optimizes and JITs the shader at every render, and one copy per
  level made the sync 3–4× the plain shader's (``benchmarks/bench_coverage_osl.py``); the earlier layout
  (``level_dispatch="block"``) is kept for that benchmark. No rotation code without ``frame_rotation``.
* Truth: minified top-ortho planes whose footprint is 2 or 4 output texels per pixel read MIP level 1 or 2
  through the map; rendered with the plane shifted by a fraction of a pixel (so the bilinear weights are not
  trivial and the 1-, 2- and 4-fetch cases of the fetch site all occur), they equal
  ``decode_points(level=L)`` at the pixel centres — FMF (one fetch site per group, the seam cases), PCMF
  (per-corner clusters at the level) and PVMF (per-view sets), quilt and Wang maps — and both layouts
  render the same picture; so does the shader that reads only bit 0 of the map's B at level 0
  (``level_hint=False``), the per-level bitmask's one-fetch path at levels 1 and 2 being the only difference.
"""
import json
import os

import numpy as np
import pytest

from btf_addon.imageio import read_exr
from btf_addon.render import factor_images as fi
from render_helpers import blender_module as _mod, rel_rmse
from test_coverage_render import N, OUT, cov  # noqa: F401  (the module's coverage fixture: maps, models)

SUN_DEG = (30.0, 60.0)


def _manifest(folder):
    with open(os.path.join(folder, fi.MANIFEST)) as f:
        return json.load(f)


@pytest.mark.bpy
def test_one_copy_of_the_tap_and_spatial_code_whatever_the_level_count(bpy, ext, cov):  # noqa: F811
    om = _mod("osl_material")
    m = _manifest(cov["dirs"]["fmf_quilt"])
    levels = min(len(m["spatial"]["levels"]), m["coverage"]["levels"])
    assert levels >= 3
    fetch = om.generate_source(m, [("SUN", "")])
    block = om.generate_source(m, [("SUN", "")], level_dispatch="block")
    body = fetch.split("shader btf_material(")[1]
    # the map lookup once (runtime level); each group's file of each level in one texture call
    assert body.count("btf_cover_taps(") == 1
    assert block.split("shader btf_material(")[1].count("btf_cover_taps(") == levels
    for g in range(m["spatial"]["n_groups"]):
        for lv in range(levels):
            sfx = "" if lv == 0 else f"_l{lv}"
            assert body.count(f"texture(f_sg{g:02d}{sfx},") == 1, (g, lv)
    assert fetch.count("\n") * 2 < block.count("\n")
    print(f"FIG generated OSL, {levels} levels: {fetch.count(chr(10))} lines (fetch) vs {block.count(chr(10))} (block)")
    # no rotation code unless the map says so
    assert "btf_alpha" not in fetch
    m["coverage"]["frame_rotation"] = True
    turned = om.generate_source(m, [("SUN", "")])
    assert "cos(btf_alpha) * tx_ + sin(btf_alpha) * ty_" in turned
    with pytest.raises(Exception, match="level_dispatch"):
        om.generate_source(m, [], level_dispatch="per-level")
    # the map's per-level bit at the footprint's level; without level_hint bit 0 at level 0 only
    assert "((int)(m[2] + 0.5) >> lvl) & 1" in fetch and "lvl == 0 &&" not in fetch
    old = om.generate_source(m, [("SUN", "")], level_hint=False)
    assert "lvl == 0 && ((int)(m[2] + 0.5) & 1)" in old and ">> lvl" not in old


def _minified(ext, folder, px, shift, dispatch, tmp, level_hint=True):
    """Top-ortho render of the plane (OUT² output texels) on px² pixels, moved by ``shift`` pixels, one sun."""
    S = _mod("scene")
    om = _mod("osl_material")
    from btf_addon.render.cli import parse_camera
    scene = S.reset()
    plane = S.build_plane(scene, OUT, OUT)
    plane.location = (shift[0] / px, shift[1] / px, 0)
    S.add_camera(scene, parse_camera("top-ortho"))
    S.add_light(scene, {"kind": "sun", "theta": SUN_DEG[0], "phi": SUN_DEG[1], "strength": 1.0})
    S.setup_render(scene, "cycles", 1, (px, px))
    plane.data.materials.append(om.build_osl_material("BTF", folder, scene, level_dispatch=dispatch,
                                                         level_hint=level_hint))
    out = os.path.join(tmp, f"m{len(os.listdir(tmp))}.exr")
    S.render_to(scene, out)
    return read_exr(out)[..., :3]


@pytest.mark.bpy
@pytest.mark.parametrize("key,px", [("fmf_quilt", 16), ("fmf_wang", 8), ("pcmf_wang", 16), ("pvmf_quilt", 8)])
def test_minified_planes_read_their_level_through_the_map_in_both_layouts(bpy, ext, cov, tmp_path, key, px):  # noqa: F811
    level = int(np.log2(OUT // px))
    shift = (0.37, -0.21)
    lf = fi.load_factor_images(cov["dirs"][key])
    jj, ii = np.meshgrid(np.arange(px) + 0.5, np.arange(px) + 0.5)
    uv = np.stack([jj.ravel() / px - shift[0] / px, 1 - ii.ravel() / px - shift[1] / px], 1)
    t, p = np.radians(SUN_DEG)
    sun = np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])
    view = np.tile([0, 0, 1.0], (px * px, 1))
    want = {lv: (lf.decode_points(view, np.tile(sun, (px * px, 1)), uv, level=lv) / np.pi).reshape(px, px, 3)
            for lv in (0, level)}
    # pixels whose centre lies on the plane, away from its rim (the shift moves one row and column off it)
    inner = np.zeros((px, px), bool)
    inner[1:-1, 1:-1] = True
    imgs = {d: _minified(ext, cov["dirs"][key], px, shift, d, str(tmp_path)) for d in ("fetch", "block")}
    imgs["bit 0"] = _minified(ext, cov["dirs"][key], px, shift, "fetch", str(tmp_path), level_hint=False)
    e = rel_rmse(imgs["fetch"], want[level], inner)
    e0 = rel_rmse(imgs["fetch"], want[0], inner)
    eb = rel_rmse(imgs["fetch"], imgs["block"], inner)
    eh = rel_rmse(imgs["bit 0"], want[level], inner)
    print(f"FIG osl {key} minified to level {level}: vs decode_points(level={level}) {e:.2e}, vs level 0 {e0:.2e}, "
          f"fetch vs block {eb:.2e}, level_hint=False vs decode_points {eh:.2e}")
    # float32 shader vs the float64 emulation: measured 1.6e-7 .. 4.5e-7; a seam blend with swapped weights
    # (the 2-fetch case) measured 2.9e-3 .. 1.1e-2
    assert e < 2e-5 and e0 > 100 * e
    assert rel_rmse(imgs["block"], want[level], inner) < 2e-5
    assert eb < 2e-5
    assert eh < 2e-5


@pytest.mark.bpy
@pytest.mark.parametrize("key,px", [("fmf_quilt", 16), ("fmf_wang", 8)])
def test_the_shader_reads_the_footprints_bit_of_the_map(bpy, ext, cov, tmp_path, key, px):  # noqa: F811
    """A copy of the map whose B claims every block of every level translated (bits 1.. set everywhere, bit 0
    as written; the OSL path reads the file as it is): the minified plane at level L ≥ 1 then leaves
    ``decode_points(level=L)`` — the shader takes bit L at the footprint's level — while the shader that reads
    bit 0 at level 0 only (``level_hint=False``) still equals it."""
    import shutil
    from btf_addon.imageio import write_exr
    level = int(np.log2(OUT // px))
    folder = tmp_path / "claims"
    shutil.copytree(cov["dirs"][key], folder)
    entry = _manifest(str(folder))["coverage"]
    p = str(folder / entry["file"])
    img = read_exr(p)
    full = (1 << entry["levels"]) - 1
    img[..., 2] = full - 1 + np.mod(img[..., 2], 2)
    write_exr(p, img, half=False)
    shift = (0.37, -0.21)
    lf = fi.load_factor_images(cov["dirs"][key])
    jj, ii = np.meshgrid(np.arange(px) + 0.5, np.arange(px) + 0.5)
    uv = np.stack([jj.ravel() / px - shift[0] / px, 1 - ii.ravel() / px - shift[1] / px], 1)
    t, ph = np.radians(SUN_DEG)
    sun = np.array([np.sin(t) * np.cos(ph), np.sin(t) * np.sin(ph), np.cos(t)])
    want = (lf.decode_points(np.tile([0, 0, 1.0], (px * px, 1)), np.tile(sun, (px * px, 1)), uv, level=level)
            / np.pi).reshape(px, px, 3)
    inner = np.zeros((px, px), bool)
    inner[1:-1, 1:-1] = True
    claimed = _minified(ext, str(folder), px, shift, "fetch", str(tmp_path))
    bit0 = _minified(ext, str(folder), px, shift, "fetch", str(tmp_path), level_hint=False)
    e, e0 = rel_rmse(claimed, want, inner), rel_rmse(bit0, want, inner)
    print(f"FIG osl {key} level {level} through a map claiming every block translated: level_hint {e:.2e}, "
          f"bit 0 only {e0:.2e} from decode_points")
    assert e0 < 2e-5 and e > 100 * e0
