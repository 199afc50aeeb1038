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

from btf_addon.fileio.imageio import read_exr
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


def _minified(ext, folder, px, shift, dispatch, tmp, level_hint=True, after_build=None):
    """Top-ortho render of the plane (OUT² output texels) on px² pixels, moved by ``shift`` pixels, one sun;
    ``after_build()`` runs between the material's build and the render."""
    S = _mod("scene")
    om = _mod("osl_material")
    from btf_addon.render.cli import parse_camera
    scene = S.reset()
    plane = S.build_plane(scene, OUT, OUT)
    plane.location = (shift[0] / px, shift[1] / px, 0)
    S.add_camera(scene, parse_camera("top-ortho"))
    S.add_light(scene, {"kind": "sun", "theta": SUN_DEG[0], "phi": SUN_DEG[1], "strength": 1.0})
    S.setup_render(scene, "cycles", 1, (px, px))
    plane.data.materials.append(om.build_osl_material("BTF", folder, scene, level_dispatch=dispatch, eevee=None,
                                                         level_hint=level_hint))
    if after_build is not None:
        after_build()
    out = os.path.join(tmp, f"m{len(os.listdir(tmp))}.exr")
    S.render_to(scene, out)
    return read_exr(out)[..., :3]


def _minified_truth(lf, px, shift, levels):
    """What ``_minified`` must show, from ``decode_points`` at each level of ``levels``: (uv (px², 2) of the pixel
    centres on the moved plane, {level: (px, px, 3) BTF / π}, the inner-pixel mask (px, px) away from the rim)."""
    jj, ii = np.meshgrid(np.arange(px) + 0.5, np.arange(px) + 0.5)
    uv = np.stack([jj.ravel() / px - shift[0] / px, 1 - ii.ravel() / px - shift[1] / px], 1)
    t, ph = np.radians(SUN_DEG)
    sun = np.array([np.sin(t) * np.cos(ph), np.sin(t) * np.sin(ph), np.cos(t)])
    view = np.tile([0, 0, 1.0], (px * px, 1))
    want = {lv: (lf.decode_points(view, np.tile(sun, (px * px, 1)), uv, level=lv) / np.pi).reshape(px, px, 3)
            for lv in levels}
    # pixels whose centre lies on the plane, away from its rim (the shift moves one row and column off it)
    inner = np.zeros((px, px), bool)
    inner[1:-1, 1:-1] = True
    return uv, want, inner


@pytest.mark.bpy
@pytest.mark.parametrize("key,px", [("fmf_quilt", 16), ("fmf_wang", 8), ("pcmf_wang", 16), ("pvmf_quilt", 8)])
def test_minified_planes_read_their_level_through_the_map_in_both_layouts(bpy, ext, cov, tmp_path, key, px):  # noqa: F811
    level = int(np.log2(OUT // px))
    shift = (0.37, -0.21)
    lf = fi.load_factor_images(cov["dirs"][key])
    uv, want, inner = _minified_truth(lf, px, shift, (0, level))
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
    as written), put in place after the material is built (the build refuses a B that disagrees with R, G; the
    shader reads the file as it is at render): the minified plane at level L ≥ 1 then leaves
    ``decode_points(level=L)`` — the shader takes bit L at the footprint's level — while the shader that reads
    bit 0 at level 0 only (``level_hint=False``) still equals it."""
    import shutil
    level = int(np.log2(OUT // px))
    folder = tmp_path / "claims"
    shutil.copytree(cov["dirs"][key], folder)
    entry = _manifest(str(folder))["coverage"]
    p = str(folder / entry["file"])
    valid = read_exr(p)
    full = (1 << entry["levels"]) - 1
    lying = valid.copy()
    lying[..., 2] = full - 1 + np.mod(valid[..., 2], 2)
    shift = (0.37, -0.21)
    lf = fi.load_factor_images(cov["dirs"][key])
    uv, want, inner = _minified_truth(lf, px, shift, (level,))
    want = want[level]
    claimed = _minified(ext, str(folder), px, shift, "fetch", str(tmp_path),
                        after_build=lambda: _rewrite_map(folder, lying))
    _rewrite_map(folder, valid)
    bit0 = _minified(ext, str(folder), px, shift, "fetch", str(tmp_path), level_hint=False,
                     after_build=lambda: _rewrite_map(folder, lying))
    e, e0 = rel_rmse(claimed, want, inner), rel_rmse(bit0, want, inner)
    print(f"FIG osl {key} level {level} through a map claiming every block translated: level_hint {e:.2e}, "
          f"bit 0 only {e0:.2e} from decode_points")
    assert e0 < 2e-5 and e > 100 * e0


# --- Wang: the tile-border table; every map: the 3-fetch seam case ------------------------------------------

def _fetch_cases(cm, uv, level, dims):
    """Per UV (N, 2): how many fetches per group the shader's fetch site takes at ``level`` (1, 2, 3, 4), from
    the map's own lookup (``CoverageMap.source_texels`` of the 4 taps) — the numpy side of the case split."""
    rows, cols, _w = cm.output_taps(uv, level)
    r, c = cm.source_texels(rows, cols, level)
    tw, th = dims[level]
    h01 = (c[:, 1] == (c[:, 0] + 1) % tw) & (r[:, 1] == r[:, 0])
    h23 = (c[:, 3] == (c[:, 2] + 1) % tw) & (r[:, 3] == r[:, 2])
    v02 = (r[:, 2] == (r[:, 0] + 1) % th) & (c[:, 2] == c[:, 0])
    v13 = (r[:, 3] == (r[:, 1] + 1) % th) & (c[:, 3] == c[:, 1])
    n = np.full(len(uv), 4)
    n[h01 | h23 | v02 | v13] = 3
    n[(h01 & h23) | (v02 & v13)] = 2
    n[h01 & h23 & v02] = 1
    return n


@pytest.mark.bpy
def test_the_wang_border_table_is_the_border_blocks_translated_for_every_neighbour(bpy, ext, cov):  # noqa: F811
    """``wang_border_hints`` against a brute-force count over the tiles (every tile, border position and every
    tile the neighbouring cell may hold, i.e. whose facing edge has the same colour), and against the map's own
    lookup over 24 × 24 cells (negative ones included): a set bit is a translated block at EVERY occurrence
    (the shader's one-fetch path is exact there); B carries the same bits on the border blocks (the atlas
    writer's ``_wang_level_hint``), and B's bits mark nearly all the translated blocks at levels 0 and 1 (what it leaves: corner blocks, and blocks next to a corner whose
    neighbour's corner texel depends on that neighbour's other edges)."""
    om = _mod("osl_material")
    folder = cov["dirs"]["fmf_wang"]
    m = _manifest(folder)
    cm = fi.load_factor_images(folder).coverage
    from btf_addon.synth.wang import cell_tiles
    T = cm.wang["tile"]
    dims = [(lv["tile_w"], lv["tile_h"]) for lv in m["spatial"]["levels"]]
    nl = min(len(dims), cm.levels)
    tiles = om.read_wang_tiles(folder, m["coverage"])
    assert np.array_equal(tiles, cm.wang["tiles"])
    table = om.source.wang_border_hints(tiles, dims, nl)
    assert table.shape == (nl, 16, 2, T)
    # the moduli the shader passes are the sample's level sizes the atlas writer uses for B's border bits
    assert [tuple(d) for d in dims[:nl]] == [(cm.src_w >> L, cm.src_h >> L) for L in range(nl)]

    def translated(p, tw, th):          # p: 4 corners (x, y) in tap order
        (x0, y0), (x1, y1), (x2, y2), (x3, y3) = p
        return x1 == (x0 + 1) % tw and y1 == y0 and x2 == x0 and y2 == (y0 + 1) % th and x3 == x1 and y3 == y2
    for L in range(nl):
        s, TL = 1 << L, T >> L
        tw, th = dims[L]
        for t in range(16):
            for pos in range(T):
                for side in (0, 1):
                    want = pos < TL - 1
                    for u in range(16):
                        if side == 0 and (u >> 3) & 1 != (t >> 1) & 1 or side == 1 and u & 1 != (t >> 2) & 1:
                            continue            # not a tile the east (south) cell can hold
                        if not want:
                            break
                        if side == 0:
                            cells = [(t, pos, TL - 1), (u, pos, 0), (t, pos + 1, TL - 1), (u, pos + 1, 0)]
                        else:
                            cells = [(t, TL - 1, pos), (t, TL - 1, pos + 1), (u, 0, pos), (u, 0, pos + 1)]
                        want = translated([tuple(int(v) >> L for v in tiles[k, r * s, c * s]) for k, r, c in cells],
                                          tw, th)
                    assert bool(table[L, t, side, pos]) == bool(want), (L, t, side, pos)
    B = read_exr(os.path.join(folder, m["coverage"]["file"]))[..., 2].astype(np.int64)
    for L in range(min(nl, 2)):
        s, TL = 1 << L, T >> L
        n = 24 * TL
        rr, cc = np.meshgrid(np.arange(n) - 5 * TL, np.arange(n) - 7 * TL, indexing="ij")
        (r0, c0), (r1, c1), (r2, c2), (r3, c3) = [cm.source_texels(rr + dr, cc + dc, L)
                                                  for dr, dc in ((0, 0), (0, 1), (1, 0), (1, 1))]
        tw, th = dims[L]
        truth = ((c1 == (c0 + 1) % tw) & (r1 == r0) & (c2 == c0) & (r2 == (r0 + 1) % th)
                 & (c3 == c1) & (r3 == r2))
        t = cell_tiles(np.floor_divide(cc * s, T), np.floor_divide(rr * s, T))
        lx, ly = np.mod(cc, TL), np.mod(rr, TL)
        in_tile = ((B[(t // 4) * T + ly * s, (t % 4) * T + lx * s] >> L) & 1) == 1
        east, south = (lx == TL - 1) & (ly < TL - 1), (ly == TL - 1) & (lx < TL - 1)
        border = np.zeros_like(truth)
        border[east] = table[L, t[east], 0, ly[east]]
        border[south] = table[L, t[south], 1, lx[south]]
        assert not np.any(border & ~truth), L                  # sound: never claims a cut block
        # B carries the table's bits on the east / south border blocks, none on the corner block
        assert np.array_equal(in_tile[east | south], border[east | south]), L
        assert not np.any(in_tile & (lx == TL - 1) & (ly == TL - 1)), L
        assert not np.any(in_tile & ~truth), L
        caught = (in_tile | border).sum() / truth.sum()
        print(f"FIG wang border table level {L}: B {in_tile.mean():.3f} (of it border table {border.mean():.3f}) of the "
              f"blocks; {caught:.3f} of the translated ones marked")
        assert border.any() and caught > 0.9, L


def _rewrite_map(folder, img):
    """Write ``img`` as the coverage map of the factor folder ``folder`` and record its new size and checksum
    (a changed map with its old record is refused at load, ``check_factor_files``)."""
    from btf_addon.fileio.imageio import write_exr
    m = _manifest(str(folder))
    p = os.path.join(str(folder), m["coverage"]["file"])
    write_exr(p, img, half=False)
    m["files"][m["coverage"]["file"]] = fi.file_record(p)
    with open(os.path.join(str(folder), fi.MANIFEST), "w") as f:
        json.dump(m, f)


def _legacy_copy(folder, tmp_path):
    """A copy of a Wang factor folder whose atlas B has the per-tile bits only (as attached before B carried
    the tile-border bits), its file record updated: it still loads."""
    import shutil
    from btf_addon.render import coverage_images as ci
    out = tmp_path / "legacy"
    shutil.copytree(folder, out)
    m = _manifest(str(out))
    cm = fi.load_factor_images(str(out)).coverage
    p = str(out / m["coverage"]["file"])
    img = read_exr(p)
    old = ci._wang_level_hint(cm.wang["tiles"], cm.src_w, cm.src_h, cm.levels, border=False)
    assert np.any(old != img[..., 2])
    img[..., 2] = old
    _rewrite_map(out, img)
    assert fi.load_factor_images(str(out)).coverage is not None
    return str(out)


@pytest.mark.bpy
@pytest.mark.parametrize("key,px", [("fmf_wang", 32), ("fmf_wang", 16), ("fmf_quilt", 32)])
def test_border_table_and_three_fetch_seams_equal_decode_points(bpy, ext, cov, tmp_path, key, px,  # noqa: F811
                                                                 monkeypatch):
    """Planes at level 0 and 1 (Wang tile 8: every other level-1 block touches a tile border), shifted off the
    texel grid: the shader equals ``decode_points(level=L)``, and the 3-fetch case occurs at these pixels. With a border table
    that claims every border block translated the Wang render leaves ``decode_points`` — the table is read."""
    level = int(np.log2(OUT // px))
    shift = (0.37, -0.21)
    folder = cov["dirs"][key]
    lf = fi.load_factor_images(folder)
    uv, want, inner = _minified_truth(lf, px, shift, (level,))
    want = want[level]
    dims = [(lv["tile_w"], lv["tile_h"]) for lv in _manifest(folder)["spatial"]["levels"]]
    cases = _fetch_cases(lf.coverage, uv, level, dims).reshape(px, px)[inner]
    counts = {k: int((cases == k).sum()) for k in (1, 2, 3, 4)}
    assert counts[3] > 0 and counts[1] > 0, counts
    now = _minified(ext, folder, px, shift, "fetch", str(tmp_path))
    om = _mod("osl_material")
    e = rel_rmse(now, want, inner)
    assert e < 2e-5
    ec = el = float("nan")
    if key.endswith("wang"):
        # a map attached before B carried the border bits: the table supplies them, the same values
        legacy = _minified(ext, _legacy_copy(folder, tmp_path), px, shift, "fetch", str(tmp_path))
        el = rel_rmse(legacy, want, inner)
        assert el < 2e-5
        real = om.source.wang_border_hints
        monkeypatch.setattr(om.source, "wang_border_hints", lambda tiles, d, n: np.ones_like(real(tiles, d, n)))
        claimed = _minified(ext, folder, px, shift, "fetch", str(tmp_path))
        ec = rel_rmse(claimed, want, inner)
    print(f"FIG osl {key} level {level}: fetch cases 1/2/3/4 at {counts}; vs decode_points {e:.2e}, map with the per-tile B only "
          f"{el:.2e}, with a table claiming every border block {ec:.2e}")
    if key.endswith("wang"):
        assert ec > 100 * e


@pytest.mark.bpy
def test_wang_source_has_the_border_table_only_with_its_folder(bpy, ext, cov, tmp_path):  # noqa: F811
    """The generated Wang lookup: with the factor folder the border table and tap 0's cell reused (one tile
    hash unless a tap lies in the next cell, the table a shader parameter); without it, or with ``wang_border=False``, the hash at every
    tap as before; ``three_fetch=False`` drops the 3-fetch seam case (the benchmark's earlier shader)."""
    om = _mod("osl_material")
    folder = cov["dirs"]["fmf_wang"]
    m = _manifest(folder)
    now = om.generate_source(m, [("SUN", "")], folder=folder)
    three = "    nk = 3;"
    # B carries the border bits: no table, tap 0's cell still reused
    assert "btf_wb" not in now and now.count("btf_wang_tile(") == 2 and now.count(three) == 2
    assert "btf_cover_taps(f_cov, UV, lvl, tapc, tapr, tapw);" in now
    # a map attached before B had them: the table of the bits its B lacks
    legacy = _legacy_copy(folder, tmp_path)
    was = om.generate_source(_manifest(legacy), [("SUN", "")], folder=legacy)
    assert "int btf_wb[" in was and was.count("btf_wang_tile(") == 2 and was.count(three) == 2
    assert "btf_cover_taps(f_cov, UV, lvl, tapc, tapr, tapw, btf_wb);" in was
    for kw in ({}, {"folder": folder, "wang_border": False}):
        src = om.generate_source(m, [("SUN", "")], **kw)
        assert "btf_wb" not in src and "int t = btf_wang_tile(btf_fdiv(c, " in src and src.count(three) == 2
    old = om.generate_source(m, [("SUN", "")], folder=folder, wang_border=False, three_fetch=False)
    assert three not in old and "btf_wb" not in old
