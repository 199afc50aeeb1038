"""Bad-input corpus for the image-folder, zip, RTI and Radiance readers and the folder writers.

Each case: exactly one BTFError whose message names the offending file and the
problem, and no partial output (the import cache and the output folder hold
no temp or half-built directories). The broken files are made here from
valid ones, so each case differs from a readable input by one defect.
"""
import os
import subprocess
import sys
import tracemalloc
import zipfile

import cv2
import numpy as np
import OpenEXR
import pytest

from btf_addon.btf import BTF
from btf_addon.errors import BTFError
from btf_addon.formats import open_btf, write_btf
from btf_addon.formats import radiance
from btf_addon.sampling import Sampling

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VIEWS = [(0, 0), (30, 90)]
LIGHTS = [(0, 0), (45, 0), (45, 120)]


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    d = tmp_path / "cache"
    monkeypatch.setenv("BTF_ADDON_CACHE", str(d))
    return d / "imports"


def leftovers(root):
    """Temp / partial entries anywhere under ``root`` and anything in the import cache."""
    bad = []
    for r, dirs, files in os.walk(root):
        bad += [os.path.join(r, n) for n in dirs + files if n.startswith(".tmp")]
    imports = os.path.join(root, "cache", "imports")
    if os.path.isdir(imports):
        bad += [os.path.join(imports, n) for n in os.listdir(imports)]
    return bad


def expect_error(tmp_path, target, offending, *words, fn=open_btf):
    with pytest.raises(BTFError) as ei:
        fn(target)
    msg = str(ei.value)
    assert os.fspath(offending) in msg, msg
    for w in words:
        assert w.lower() in msg.lower(), msg
    assert leftovers(tmp_path) == []
    return msg


def png(path, img):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    assert cv2.imwrite(str(path), img[:, :, ::-1] if img.ndim == 3 else img)


def utia_tree(d, size=(4, 4), seed=0):
    """A valid UTIA PNG folder; returns {(tv, pv, tl, pl): path}."""
    rng = np.random.default_rng(seed)
    paths = {}
    for tv, pv in VIEWS:
        for tl, pl in LIGHTS:
            p = d / f"tv{tv:03}_pv{pv:03}" / f"tl{tl:03}_pl{pl:03}_tv{tv:03}_pv{pv:03}.png"
            png(p, rng.integers(0, 256, size + (3,), dtype=np.uint8))
            paths[(tv, pv, tl, pl)] = p
    return paths


def ubo_folder(d, seed=0):
    rng = np.random.default_rng(seed)
    os.makedirs(d, exist_ok=True)
    paths = {}
    for k, ((tv, pv), (tl, pl)) in enumerate((v, l) for v in VIEWS for l in LIGHTS):
        ok, buf = cv2.imencode(".jpg", rng.integers(0, 256, (16, 16, 3), dtype=np.uint8))
        p = d / f"{k:05d} tl{tl:03} pl{pl:03} tv{tv:03} pv{pv:03}.jpg"
        p.write_bytes(buf.tobytes())
        paths[(tv, pv, tl, pl)] = p
    return paths


def bonn_folder(d, seed=0):
    rng = np.random.default_rng(seed)
    os.makedirs(d, exist_ok=True)
    paths = {}
    for tv, pv in VIEWS:
        for tl, pl in LIGHTS:
            p = d / f"tv{tv}_pv{pv}_tl{tl}_pl{pl}.exr"
            write_exr(p, rng.random((4, 4, 3)).astype(np.float16))
            paths[(tv, pv, tl, pl)] = p
    return paths


def write_exr(p, img):
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(hdr, {c: np.ascontiguousarray(img[..., i]) for i, c in enumerate("RGB")}) as f:
        f.write(str(p))


LAST = (30, 90, 45, 120)      # the last image read: the container is half built when it fails


def test_valid_fixtures_read(tmp_path):
    """The corpus' starting points are themselves readable (so each case tests one defect)."""
    for make, name in ((utia_tree, "u"), (ubo_folder, "j"), (bonn_folder, "b")):
        make(tmp_path / name)
        b = open_btf(tmp_path / name)
        assert (b.n_views, b.n_lights) == (2, 3)


# --- images -------------------------------------------------------------------

def test_truncated_jpeg(tmp_path):
    p = ubo_folder(tmp_path / "j")[LAST]
    p.write_bytes(p.read_bytes()[: len(p.read_bytes()) * 2 // 3])
    expect_error(tmp_path, tmp_path / "j", p, "truncated", "JPEG")


def test_corrupt_png_is_unreadable(tmp_path):
    p = utia_tree(tmp_path / "u")[LAST]
    good = p.read_bytes()
    rng = np.random.default_rng(1)
    p.write_bytes(good[:16] + rng.integers(0, 256, 200, dtype=np.uint8).tobytes() + good[-12:])
    expect_error(tmp_path, tmp_path / "u", p, "unreadable", "PNG")


def test_truncated_png(tmp_path):
    p = utia_tree(tmp_path / "u")[LAST]
    p.write_bytes(p.read_bytes()[:-20])
    expect_error(tmp_path, tmp_path / "u", p, "truncated", "PNG")


def test_wrong_extension_png_content_named_jpg(tmp_path):
    paths = ubo_folder(tmp_path / "j")
    ok, buf = cv2.imencode(".png", np.zeros((16, 16, 3), np.uint8))
    paths[LAST].write_bytes(buf.tobytes())
    expect_error(tmp_path, tmp_path / "j", paths[LAST], "extension", "PNG")


def test_text_file_named_png(tmp_path):
    p = utia_tree(tmp_path / "u")[LAST]
    p.write_text("this is not an image\n")
    expect_error(tmp_path, tmp_path / "u", p, "unrecognised signature")


def test_empty_image_file(tmp_path):
    p = utia_tree(tmp_path / "u")[LAST]
    p.write_bytes(b"")
    expect_error(tmp_path, tmp_path / "u", p, "empty")


def test_images_of_mismatched_size(tmp_path):
    p = utia_tree(tmp_path / "u")[LAST]
    png(p, np.zeros((4, 5, 3), np.uint8))
    expect_error(tmp_path, tmp_path / "u", p, "size", "5×4")


def test_images_of_mismatched_bit_depth(tmp_path):
    p = utia_tree(tmp_path / "u")[LAST]
    png(p, np.zeros((4, 4, 3), np.uint16))
    expect_error(tmp_path, tmp_path / "u", p, "depth", "16-bit", "8-bit")


def test_missing_angles(tmp_path):
    paths = utia_tree(tmp_path / "u")
    os.unlink(paths[(30, 90, 45, 0)])
    msg = expect_error(tmp_path, tmp_path / "u", tmp_path / "u", "missing", "1 of 6")
    assert "θv 30° φv 90°; θl 45° φl 0°" in msg


def test_duplicate_angles(tmp_path):
    paths = ubo_folder(tmp_path / "j")
    src = paths[(0, 0, 45, 0)]
    dup = src.parent / ("99999" + src.name[5:])
    dup.write_bytes(src.read_bytes())
    msg = expect_error(tmp_path, tmp_path / "j", tmp_path / "j", "duplicate")
    assert src.name in msg and dup.name in msg


def test_nearly_equal_directions_are_duplicates(tmp_path):
    paths = bonn_folder(tmp_path / "b")
    write_exr(tmp_path / "b" / "tv30.00001_pv90_tl0_pl0.exr", np.zeros((4, 4, 3), np.float16))
    for tl, pl in LIGHTS[1:]:
        write_exr(tmp_path / "b" / f"tv30.00001_pv90_tl{tl}_pl{pl}.exr", np.zeros((4, 4, 3), np.float16))
    assert len(paths) == 6
    msg = expect_error(tmp_path, tmp_path / "b", tmp_path / "b", "duplicate view direction")
    assert "tv30_pv90_tl0_pl0.exr" in msg and "tv30.00001_pv90_tl0_pl0.exr" in msg


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_or_inf_in_exr(tmp_path, bad):
    p = bonn_folder(tmp_path / "b")[LAST]
    img = np.zeros((4, 4, 3), np.float16)
    img[2, 1, 0] = bad
    write_exr(p, img)
    expect_error(tmp_path, tmp_path / "b", p, "NaN/Inf")


def test_truncated_exr(tmp_path):
    p = bonn_folder(tmp_path / "b")[LAST]
    p.write_bytes(p.read_bytes()[:-30])
    expect_error(tmp_path, tmp_path / "b", p, "corrupt OpenEXR")


def test_exr_with_absurd_data_window_refused_before_allocating(tmp_path):
    p = bonn_folder(tmp_path / "b")[LAST]
    raw = bytearray(p.read_bytes())
    at = raw.find(b"dataWindow\x00box2i\x00")
    assert at > 0
    vals = at + len(b"dataWindow\x00box2i\x00") + 4          # after the int32 size field
    raw[vals:vals + 16] = np.array([0, 0, 99_999_999, 99_999_999], "<i4").tobytes()
    p.write_bytes(bytes(raw))
    expect_error(tmp_path, tmp_path / "b", p, "absurd height")


def test_images_with_mismatched_channels(tmp_path):
    p = utia_tree(tmp_path / "u")[LAST]
    png(p, np.zeros((4, 4), np.uint8))
    expect_error(tmp_path, tmp_path / "u", p, "(1 channel)", "(3 channels)")


def test_utia_file_in_the_wrong_view_folder(tmp_path):
    paths = utia_tree(tmp_path / "u")
    p = paths[LAST]
    moved = tmp_path / "u" / "tv000_pv000" / p.name
    os.replace(p, moved)
    expect_error(tmp_path, tmp_path / "u", moved, "view folder")


def test_mixed_naming_schemes(tmp_path):
    utia_tree(tmp_path / "m")
    ubo_folder(tmp_path / "m")
    expect_error(tmp_path, tmp_path / "m", tmp_path / "m", "mixes", "UTIA", "UBO2003")


# --- Radiance HDR -------------------------------------------------------------

def hdr_bytes(res, payload):
    return b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n" + res + b"\n" + payload


def test_hdr_absurd_dimensions_refused_before_allocating(tmp_path):
    p = tmp_path / "huge.hdr"
    p.write_bytes(hdr_bytes(b"-Y 3000000 +X 3000000", b"\x00" * 64))
    tracemalloc.start()
    with pytest.raises(BTFError) as ei:
        radiance.read_hdr(p)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert str(p) in str(ei.value) and "absurd height" in str(ei.value)
    assert peak < 1 << 20


def test_hdr_header_promises_more_than_the_file_holds(tmp_path):
    p = tmp_path / "short.hdr"
    # 12000² is below the pixel limit: refused because the data cannot hold it
    p.write_bytes(hdr_bytes(b"-Y 12000 +X 12000", b"\x02\x02\x2e\xe0" + b"\x00" * 100))
    tracemalloc.start()
    with pytest.raises(BTFError) as ei:
        radiance.read_hdr(p)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert str(p) in str(ei.value) and "truncated" in str(ei.value)
    assert peak < 1 << 20


def test_hdr_corrupt_rle_run(tmp_path):
    # 8-pixel scanline whose first component run claims 100 pixels
    p = tmp_path / "rle.hdr"
    p.write_bytes(hdr_bytes(b"-Y 1 +X 8", bytes([2, 2, 0, 8, 128 + 100, 7]) + b"\x00" * 64))
    with pytest.raises(BTFError, match="overruns") as ei:
        radiance.read_hdr(p)
    assert str(p) in str(ei.value)


def test_hdr_without_signature_in_a_zip(tmp_path):
    z = tmp_path / "atrium.zip"
    good = hdr_bytes(b"-Y 2 +X 2", b"\x80\x80\x80\x81" * 4)
    with zipfile.ZipFile(z, "w") as zf:
        for k, ((tv, pv), (tl, pl)) in enumerate((v, l) for v in VIEWS for l in LIGHTS):
            data = good if (tv, pv, tl, pl) != LAST else b"P6\n2 2\n255\n" + b"\x00" * 12
            zf.writestr(f"tl{tl:03} pl{pl:03} tv{tv:03} pv{pv:03}.hdr", data)
    member = os.path.join(str(z), "tl045 pl120 tv030 pv090.hdr")
    expect_error(tmp_path, z, member, "unrecognised signature")


# --- RTI .lp ------------------------------------------------------------------

def lp_set(d, lines, n_images=3, count=None):
    os.makedirs(d, exist_ok=True)
    for i in range(n_images):
        png(d / f"i{i}.png", np.full((2, 2, 3), 40 * i, np.uint8))
    body = [str(len(lines) if count is None else count)] + lines
    (d / "set.lp").write_text("\n".join(body) + "\n")
    return d / "set.lp"


GOOD_LINES = ["i0.png 0 0 1", "i1.png 0.6 0 0.8", "i2.png 0 0.6 0.8"]


def test_lp_valid_fixture_reads(tmp_path):
    b = open_btf(lp_set(tmp_path / "l", GOOD_LINES))
    assert (b.n_views, b.n_lights) == (1, 3)


@pytest.mark.parametrize("count,words", [(0, ["N = 0", "1..1000"]), (1001, ["N = 1001", "1..1000"]),
                                         (2, ["N = 2", "3 image line"])])
def test_lp_bad_count(tmp_path, count, words):
    lp = lp_set(tmp_path / "l", GOOD_LINES, count=count)
    expect_error(tmp_path, lp, lp, *words)


@pytest.mark.parametrize("line,words", [("i2.png 1 1 1", ["length 1.732", "not a unit vector"]),
                                        ("i2.png nan 0 1", ["NaN"]),
                                        ("i2.png 0.6 0 -0.8", ["below the horizon"]),
                                        ("i2.png 0 1", ["expected 'filename x y z'"])])
def test_lp_bad_direction(tmp_path, line, words):
    lp = lp_set(tmp_path / "l", GOOD_LINES[:2] + [line])
    expect_error(tmp_path, lp, lp, "line 4", *words)


def test_lp_missing_image(tmp_path):
    lp = lp_set(tmp_path / "l", GOOD_LINES[:2] + ["gone.png 0 0.6 0.8"])
    expect_error(tmp_path, lp, tmp_path / "l" / "gone.png", "line 4", "not found")


def test_lp_duplicate_light_direction(tmp_path):
    lp = lp_set(tmp_path / "l", GOOD_LINES[:2] + ["i2.png 0.6 0 0.8"])
    expect_error(tmp_path, lp, lp, "lines 3 and 4", "same light direction")


# --- containers ---------------------------------------------------------------

def test_empty_folder(tmp_path):
    d = tmp_path / "empty"
    os.makedirs(d)
    expect_error(tmp_path, d, d, "no files")


def test_folder_of_unnamed_images(tmp_path):
    d = tmp_path / "photos"
    png(d / "IMG_0001.png", np.zeros((2, 2, 3), np.uint8))
    expect_error(tmp_path, d, d, "none named by a known scheme", "IMG_0001.png")


def test_zip_that_is_not_a_zip(tmp_path):
    z = tmp_path / "fake.zip"
    z.write_bytes(b"PK\x03\x04 but then nothing of a zip archive" * 3)
    expect_error(tmp_path, z, z, "not a readable zip")


def test_zip_with_a_corrupt_member(tmp_path):
    utia_tree(tmp_path / "u")
    z = tmp_path / "u.zip"
    with zipfile.ZipFile(z, "w", compression=zipfile.ZIP_STORED) as zf:
        for r, _, files in os.walk(tmp_path / "u"):
            for f in sorted(files):
                full = os.path.join(r, f)
                zf.write(full, os.path.relpath(full, tmp_path / "u"))
    raw = bytearray(z.read_bytes())
    name = b"tl045_pl120_tv030_pv090.png"
    at = raw.find(name) + len(name) + 40            # inside that member's stored data
    raw[at] ^= 0xFF
    z.write_bytes(bytes(raw))
    member = os.path.join(str(z), "tv030_pv090/tl045_pl120_tv030_pv090.png")
    expect_error(tmp_path, z, member, "corrupt zip member")


def test_angle_table_missing_column(tmp_path):
    d = tmp_path / "t"
    png(d / "a.png", np.zeros((2, 2, 3), np.uint8))
    (d / "angles.csv").write_text("file,theta_v,phi_v,theta_l\na.png,0,0,0\n")
    expect_error(tmp_path, d, d / "angles.csv", "lacks column", "phi_l")


def test_angle_table_lists_a_missing_file(tmp_path):
    d = tmp_path / "t"
    png(d / "a.png", np.zeros((2, 2, 3), np.uint8))
    (d / "angles.csv").write_text("file,theta_v,phi_v,theta_l,phi_l\na.png,0,0,0,0\nb.png,0,0,30,0\n")
    expect_error(tmp_path, d, d / "b.png", "not found", "line 3")


def test_not_a_btf_file(tmp_path):
    p = tmp_path / "notes.txt"
    p.write_text("hello")
    expect_error(tmp_path, p, p, "not a recognised BTF")


# --- writers: no partial output -----------------------------------------------

def small_btf(values):
    v = Sampling.from_degrees([0, 30], [0, 0])
    l = Sampling.from_degrees([0, 45], [0, 90])
    return BTF(np.asarray(values, np.float32), v, l)


def test_utia_exr_writer_refuses_half_overflow_without_output(tmp_path):
    d = np.full((2, 2, 2, 2, 3), 0.5, np.float32)
    d[1, 1, 0, 0] = 1e6
    out = tmp_path / "o"
    b = small_btf(d)
    b.meta["path"] = "source.btf"
    msg = expect_error(tmp_path, out, "source.btf", "half-float range", "view #1 (θ 30° φ 0°), light #1",
                       fn=lambda p: write_btf(b, p, "utia-exr"))
    assert not out.exists(), msg


@pytest.mark.parametrize("to", ["utia-png", "utia-exr", "lp"])
def test_writers_refuse_nan_without_output(tmp_path, to):
    d = np.full((2, 2, 2, 2, 3), 0.5, np.float32)
    d[:, 1, 1, 1, 2] = np.nan
    out = tmp_path / "o"
    b = small_btf(d)
    b.meta["path"] = "source.btf"
    expect_error(tmp_path, out, "source.btf", "NaN/Inf", "light #1 (θ 45° φ 90°)", fn=lambda p: write_btf(b, p, to))
    assert not out.exists()


def test_writer_will_not_replace_a_foreign_folder(tmp_path):
    out = tmp_path / "docs"
    os.makedirs(out)
    (out / "thesis.tex").write_text("precious")
    expect_error(tmp_path, out, out, "did not make",
                 fn=lambda p: write_btf(small_btf(np.zeros((2, 2, 1, 1, 3))), p, "utia-png"))
    assert (out / "thesis.tex").read_text() == "precious"


# --- the CLI ------------------------------------------------------------------

@pytest.mark.parametrize("case", ["fake.zip", "set.lp"])
def test_cli_info_bad_input_exits_2(tmp_path, case):
    if case == "fake.zip":
        bad = tmp_path / "fake.zip"
        bad.write_bytes(b"not a zip at all")
    else:
        bad = lp_set(tmp_path / "l", GOOD_LINES, count=0)
    env = dict(os.environ, PYTHONPATH=ROOT)
    r = subprocess.run([sys.executable, "-m", "btf_addon", "info", str(bad)], capture_output=True, text=True,
                       env=env, cwd=str(tmp_path), timeout=120)
    assert r.returncode == 2, r.stderr
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {bad}: "), r.stderr
    assert r.stdout == ""
    assert leftovers(tmp_path) == []
