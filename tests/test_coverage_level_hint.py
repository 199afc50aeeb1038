"""The per-MIP-level translated-block bitmask in a coverage map's channel B (issue 9 §3, the OSL cost).

Truth, independent of ``coverage_images.level_hint`` (which rolls whole sub-sampled arrays): for every
level L the map's own dependent lookup ``CoverageMap.source_texels(level=L)`` is asked, texel by texel of
the level-L output grid, which source texels the 4 corners of each level-L 2×2 block read; bit L at the
block's first corner (level-0 texel (2^L·c, 2^L·r)) must be set exactly where they form a translated 2×2
block of the factors' level L (modulo its size), and no bit may be set anywhere else. Wang maps: the same
over the output grid of many cells (every tile occurs), for blocks inside one cell; blocks across a cell
border set no bit in the tile set. A map whose B has one wrong bit is refused at load.

Maps are tiny: a 16² leather, FMF, a 32² quilt (patch 8) and Wang (tile 8) output.
"""
import json
import os

import numpy as np
import pytest

from btf_addon import BTFError, gonio
from btf_addon.btf import write_native
from btf_addon.compress import encode, load_methods
from btf_addon.imageio import read_exr, write_exr
from btf_addon.render import coverage_images as ci
from btf_addon.render import factor_images as fi
from btf_addon.synth.cli import run_synth
from btf_addon.synth.wang import cell_tiles

N, OUT, T = 16, 32, 8


@pytest.fixture(scope="module")
def maps(tmp_path_factory):
    d = tmp_path_factory.mktemp("hint")
    load_methods()
    btf = gonio.make_sample("leather", texels=N, seed=3)
    write_native(btf, d / "leather")
    run_synth(str(d / "leather"), "quilt", OUT, OUT, out=str(d / "quilt"), params={"patch": 8, "overlap": 2})
    run_synth(str(d / "leather"), "wang", OUT, OUT, out=str(d / "wang"), params={"tile": T})
    comp = encode(btf, "fmf", components=2)
    out = {}
    for kind in ("quilt", "wang"):
        fi.write_factor_images(comp, d / kind / "factors", coverage=str(d / kind))
        out[kind] = str(d / kind / "factors")
    return out


def _entry(folder):
    with open(os.path.join(folder, fi.MANIFEST)) as f:
        return json.load(f)["coverage"]


def _translated(cm, rows, cols, level):
    """bool (n,): the level-L blocks whose first corner is level-L output texel (rows, cols) read a translated
    2×2 block of the level-L source, from the map's own lookup at the 4 corners (no wrap for Wang: the caller
    passes blocks inside a cell)."""
    gw, gh = cm.grid(level)
    sw, sh = cm.src_w >> level, cm.src_h >> level
    wrap = (lambda a, n: a % n) if cm.wraps else (lambda a, n: a)
    (r0, c0), (r1, c1), (r2, c2), (r3, c3) = (cm.source_texels(wrap(rows + dr, gh), wrap(cols + dc, gw), level)
                                              for dr, dc in ((0, 0), (0, 1), (1, 0), (1, 1)))
    return ((c1 == (c0 + 1) % sw) & (r1 == r0) & (c2 == c0) & (r2 == (r0 + 1) % sh)
            & (c3 == (c0 + 1) % sw) & (r3 == (r0 + 1) % sh))


def test_quilt_bitmask_is_the_per_level_translated_blocks(maps):
    folder = maps["quilt"]
    entry = _entry(folder)
    cm = fi.load_factor_images(folder).coverage
    B = read_exr(os.path.join(folder, entry["file"]))[..., 2].astype(np.int64)
    assert np.all(B == read_exr(os.path.join(folder, entry["file"]))[..., 2])      # whole numbers
    levels = entry["levels"]
    assert levels == min(ci.mip_level_count(OUT, OUT), ci.mip_level_count(N, N)) == 5
    want = np.zeros_like(B)
    shares = []
    for L in range(levels):
        gw, gh = cm.grid(L)
        rr, cc = np.meshgrid(np.arange(gh), np.arange(gw), indexing="ij")
        ok = _translated(cm, rr.ravel(), cc.ravel(), L).reshape(gh, gw)
        want[rr << L, cc << L] |= ok.astype(np.int64) << L
        shares.append(ok.mean())
    print("FIG quilt translated-block share per level: " + ", ".join(f"L{L} {s:.0%}" for L, s in enumerate(shares)))
    assert np.array_equal(B, want)
    # the bits are not all one way: patches and seams at level 0, some translated blocks at levels 1 and 2
    assert 0 < shares[0] < 1 and shares[1] > 0 and shares[2] > 0
    assert B.max() < 1 << levels


def test_wang_bitmask_is_the_per_level_translated_blocks_inside_each_tile(maps):
    folder = maps["wang"]
    entry = _entry(folder)
    cm = fi.load_factor_images(folder).coverage
    B = read_exr(os.path.join(folder, entry["file"]))[..., 2].astype(np.int64)
    levels = entry["levels"]
    assert levels == ci.mip_level_count(T, T) == 4
    # output texels over 24 × 24 cells (non-tileable: the cells go on), so every tile occurs
    span = 24 * T
    seen = np.zeros(B.shape, bool)
    shares = []
    for L in range(levels):
        s = 1 << L
        rr, cc = np.meshgrid(np.arange(span // s), np.arange(span // s), indexing="ij")
        rr, cc = rr.ravel(), cc.ravel()
        inside = ((rr * s) % T + s < T) & ((cc * s) % T + s < T)       # the block's 4 corners in one cell
        t = cell_tiles(cc * s // T, rr * s // T, cm.wang["period"])
        ar, ac = (t // 4) * T + (rr * s) % T, (t % 4) * T + (cc * s) % T
        bit = (B[ar, ac] >> L) & 1
        ok = _translated(cm, rr, cc, L)
        assert np.array_equal(bit[inside], ok[inside].astype(np.int64)), L
        assert not np.any(bit[~inside]), L           # across a cell border: cut
        seen[ar, ac] = True
        # no bit L off the level-L corners
        off = np.ones(B.shape, bool)
        off[::s, ::s] = False
        assert not np.any((B[off] >> L) & 1), L
        shares.append(ok[inside].mean() if inside.any() else 0.0)
        print(f"FIG wang level {L}: {inside.sum()} blocks inside a cell, {shares[-1]:.0%} translated")
    assert 0 < shares[0] < 1 and shares[1] > 0
    assert seen.all()        # every tile occurred: each atlas texel was checked


def test_a_map_with_one_wrong_bit_is_refused_at_load(maps, tmp_path):
    import shutil
    for kind in ("quilt", "wang"):
        folder = tmp_path / kind
        shutil.copytree(maps[kind], folder)
        m = json.load(open(folder / fi.MANIFEST))
        p = folder / m["coverage"]["file"]
        img = read_exr(str(p))
        B = img[..., 2].astype(np.int64)
        # a level-1 corner whose bit 1 is clear (set it) and one where it is set (clear it); and bit 1 on an
        # odd texel, where no level-1 block starts
        rr, cc = np.nonzero(((B >> 1) & 1) == 0)
        keep = (rr % 2 == 0) & (cc % 2 == 0)
        set_one = (rr[keep][0], cc[keep][0])
        rs, cs = np.nonzero((B >> 1) & 1)
        clear_one = (rs[0], cs[0])
        for where, delta in ((set_one, 2), (clear_one, -2), ((1, 1), 2 * (1 - 2 * ((B[1, 1] >> 1) & 1)))):
            bad = img.copy()
            bad[where[0], where[1], 2] += delta
            write_exr(str(p), bad)
            m["files"][m["coverage"]["file"]] = fi.file_record(str(p))
            json.dump(m, open(folder / fi.MANIFEST, "w"))
            before = sorted(os.listdir(folder))
            with pytest.raises(BTFError, match="bitmask") as e:
                fi.load_factor_images(str(folder))
            assert m["coverage"]["file"] in str(e.value) and "bit 0 agrees" in str(e.value)
            assert sorted(os.listdir(folder)) == before
        # the untouched map loads
        write_exr(str(p), img)
        m["files"][m["coverage"]["file"]] = fi.file_record(str(p))
        json.dump(m, open(folder / fi.MANIFEST, "w"))
        assert fi.load_factor_images(str(folder)).coverage is not None


def test_level_hint_bits_stop_at_the_levels_and_at_odd_sides():
    """A pure translation sets every bit the levels allow, and none past a side that is not a multiple of 2^L."""
    rr, cc = np.meshgrid(np.arange(8), np.arange(8), indexing="ij")
    xy = np.stack([(cc + 4) % 8, (rr + 2) % 8], -1)
    B = ci.level_hint(xy, 8, 8, 3).astype(np.int64)
    assert B[0, 0] == 7 and B[2, 2] == 3 and B[1, 1] == 1 and B[4, 0] == 7
    assert np.all(ci.level_hint(xy, 8, 8, 1) == 1)
    # shifted by one texel: level-0 blocks translate, level-1 blocks still do (x // 2 steps by one)...
    xy1 = np.stack([(cc + 1) % 8, rr], -1)
    assert np.all(ci.level_hint(xy1, 8, 8, 2)[::2, ::2] == 3)
    # ...but a 6-wide sample has no level 2 (6 // 4 is not a whole level)
    xy6 = np.stack([cc % 6, rr % 6], -1)
    assert np.all((ci.level_hint(xy6, 6, 6, 3).astype(np.int64) >> 2) == 0)
