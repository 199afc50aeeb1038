"""Foundation: sampling, the BTF container, the native format, the virtual gonioreflectometer, CLI."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from btf_addon import BTF, BTFError, Sampling, read_native, write_native
from btf_addon.capture import gonio
from btf_addon.data.sampling import sph_to_vec, _project

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# -- the core never imports bpy ---------------------------------------------------
def test_core_imports_with_bpy_blocked():
    code = r"""
import sys, importlib, pkgutil
class Block:
    def find_spec(self, name, path=None, target=None):
        if name == 'bpy' or name.startswith('bpy.'):
            raise ImportError('bpy is blocked in this test')
sys.meta_path.insert(0, Block())
import btf_addon
mods = [m.name for m in pkgutil.walk_packages(btf_addon.__path__, 'btf_addon.') if not m.name.endswith('__main__')]
for m in mods:
    importlib.import_module(m)
assert 'bpy' not in sys.modules
print(len(mods))
"""
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert int(r.stdout.strip()) >= 8


# -- samplings ----------------------------------------------------------------------
def _rings(s):
    th = np.round(np.degrees(s.theta), 3)
    vals, counts = np.unique(th, return_counts=True)
    return vals.tolist(), counts.tolist()


def test_ubo2003_rings():
    s = Sampling.ubo2003()
    assert len(s) == 81
    assert _rings(s) == ([0, 15, 30, 45, 60, 75], [1, 6, 12, 18, 20, 24])
    ring60 = np.sort(np.degrees(s.phi[np.isclose(np.degrees(s.theta), 60)]))
    assert np.allclose(np.diff(ring60), 18) and ring60[0] == 0


def test_ubo2014_rings_and_offsets():
    s = Sampling.ubo2014()
    assert len(s) == 151
    assert _rings(s) == ([0, 11, 23.5, 30, 37.5, 45, 52.5, 60, 67.5, 75], [1, 6, 12, 12, 12, 18, 18, 24, 24, 24])
    for th, off in [(11, 15), (30, 15), (52.5, 7.5), (67.5, 7.5), (23.5, 0), (75, 0)]:
        ph = np.degrees(s.phi[np.isclose(np.degrees(s.theta), th)])
        assert np.isclose(ph.min(), off)


def test_interp_weights_exact_at_measured_and_partition_of_unity():
    rng = np.random.default_rng(1)
    for s in (Sampling.ubo2003(), Sampling.ubo2014()):
        idx, w = s.interp_weights(s.vectors)
        k = np.argmax(w, axis=1)
        assert np.allclose(w.max(axis=1), 1.0)
        assert np.array_equal(idx[np.arange(len(s)), k], np.arange(len(s)))
        d = rng.normal(size=(2000, 3)); d[:, 2] = np.abs(d[:, 2])
        idx, w = s.interp_weights(d)
        assert np.all(w >= 0) and np.allclose(w.sum(axis=1), 1)


def test_interp_reproduces_linear_functions_inside_hull():
    # barycentric interpolation in the projected plane is exact for affine functions of q
    s = Sampling.ubo2003()
    f = lambda q: 3 * q[..., 0] - 2 * q[..., 1] + 0.5
    rng = np.random.default_rng(2)
    th = rng.uniform(0, np.radians(74), 500)
    ph = rng.uniform(0, 2 * np.pi, 500)
    q = _project(th, ph)
    idx, w = s.interp_weights(sph_to_vec(th, ph))
    approx = (f(s._proj)[idx] * w).sum(axis=1)
    assert np.allclose(approx, f(q), atol=1e-9)


def test_interp_is_continuous():
    s = Sampling.ubo2014()
    vals = np.sin(3 * s.theta) * np.cos(s.phi)          # any function on the measured directions
    ph = np.linspace(0, 2 * np.pi, 4001)
    for th in (np.radians(5), np.radians(40), np.radians(80)):
        idx, w = s.interp_weights(sph_to_vec(np.full_like(ph, th), ph))
        g = (vals[idx] * w).sum(axis=1)
        assert np.abs(np.diff(g)).max() < 0.02


def test_nearest_and_duplicates():
    s = Sampling.ubo2003()
    assert s.nearest(s.vectors[17] + 1e-3) == 17
    with pytest.raises(BTFError, match="duplicate direction"):
        Sampling.from_degrees([0, 30, 30], [0, 10, 10])
    with pytest.raises(BTFError, match="outside"):
        Sampling.from_degrees([0, 95], [0, 0])
    with pytest.raises(BTFError, match="NaN"):
        Sampling.from_degrees([0, np.nan], [0, 0])


def test_degenerate_samplings():
    one = Sampling.from_degrees([0], [0])
    idx, w = one.interp_weights(np.array([[0.3, 0.1, 0.9]]))
    assert idx[0, 0] == 0 and w[0, 0] == 1
    line = Sampling.from_degrees([0, 30, 60], [0, 0, 0])        # collinear: 1-D interpolation
    idx, w = line.interp_weights(sph_to_vec(np.radians([45.0]), [0.0]))
    v = (np.array([0, 30, 60])[idx] * w).sum()
    assert np.isclose(v, 45)


# -- the container ---------------------------------------------------------------------
def _tiny(dtype=np.float32, nv=3, nl=4, h=5, w=6, seed=0):
    rng = np.random.default_rng(seed)
    views = Sampling.from_degrees([0, 30, 60][:nv], [0, 90, 200][:nv])
    lights = Sampling.from_degrees([0, 20, 40, 70][:nl], [0, 45, 180, 300][:nl])
    a = rng.random((nv, nl, h, w, 3))
    if np.dtype(dtype).kind == "u":
        a = (a * np.iinfo(dtype).max).astype(dtype)
    else:
        a = a.astype(dtype)
    return BTF(a, views, lights)


def test_views_of_the_data():
    b = _tiny()
    assert b.image(1, 2).shape == (5, 6, 3)
    assert np.array_equal(b.abrdf(3, 4), b.data[:, :, 3, 4, :])
    X = b.matrix_rows(0, b.n_views * b.n_lights)
    assert np.array_equal(X[1 * 4 + 2].reshape(5, 6, 3), b.image(1, 2))
    T = b.texels([0, 3 * 6 + 4])
    assert np.array_equal(T[1], b.abrdf(3, 4))
    c = b.crop(y=slice(1, 3), x=slice(2, 5))
    assert np.shares_memory(c.data, b.data) and c.data.shape == (3, 4, 2, 3, 3)
    blocks = list(b.iter_row_blocks(max_bytes=5 * 6 * 3 * 4 * 5))
    assert blocks[0] == (0, 5) and blocks[-1][1] == 12


def test_slice_measured_and_interpolated():
    b = _tiny()
    assert np.allclose(b.slice(b.views.vectors[1], b.lights.vectors[2]), b.image(1, 2))
    # midway between two measured lights on the same side of the hull: a blend of the two images
    l = b.lights.vectors[[0, 1]].mean(axis=0)
    img = b.slice(b.views.vectors[0], l)
    il, wl = b.lights.interp_weights(l, cosine=True)      # cosine-included: the cosine-free part is blended
    ref = sum(wl[k] * b.image(0, il[k]) for k in range(3))
    assert np.allclose(img, ref, atol=1e-6)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float16, np.float32])
def test_native_round_trip_exact(tmp_path, dtype):
    b = _tiny(dtype)
    b.meta["note"] = "round trip"
    write_native(b, tmp_path / "x")
    r = read_native(tmp_path / "x")
    assert isinstance(r.data, np.memmap)
    assert r.data.dtype == b.data.dtype and np.array_equal(np.asarray(r.data), b.data)
    assert r.views == b.views and r.lights == b.lights and r.meta["note"] == "round trip"
    write_native(r, tmp_path / "x")          # overwrite in place from its own memmap
    assert np.array_equal(np.asarray(read_native(tmp_path / "x").data), b.data)


def test_native_bad_input(tmp_path):
    b = _tiny()
    write_native(b, tmp_path / "ok")
    m = json.load(open(tmp_path / "ok" / "btf.json"))
    with pytest.raises(BTFError, match="no btf.json"):
        read_native(tmp_path)
    os.truncate(tmp_path / "ok" / "data.raw", 100)
    with pytest.raises(BTFError, match="data.raw.*has 100 bytes"):
        read_native(tmp_path / "ok")
    m["shape"] = [1, 1, 10**9, 10**9, 3]
    (tmp_path / "ok" / "btf.json").write_text(json.dumps(m))
    with pytest.raises(BTFError, match="absurd height"):
        read_native(tmp_path / "ok")
    (tmp_path / "ok" / "btf.json").write_text("{not json")
    with pytest.raises(BTFError, match="corrupt manifest"):
        read_native(tmp_path / "ok")


def test_native_write_is_atomic(tmp_path, monkeypatch):
    b = _tiny()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(type(b), "stored_rows", boom)      # the values fail while the data file is written
    with pytest.raises(OSError):
        write_native(b, tmp_path / "out")
    assert os.listdir(tmp_path) == []


# -- the virtual gonioreflectometer -----------------------------------------------------------
def test_flat_field_has_no_parallax_or_shadow():
    h = np.zeros((16, 16))
    x, y = gonio.visible_points(h, np.radians(60), np.radians(30))
    g = np.arange(16) + 0.5
    X, Y = np.meshgrid(g, g)
    assert np.allclose(x, X) and np.allclose(y, Y)
    assert np.all(gonio.shadow_maps(h, Sampling.ubo2003()) == 1)


def test_step_shadow_length_is_analytic():
    # a wall of height 4 texels at columns 20..23; light from +x at θ: shadow of length 4·tanθ to its left
    n = 64
    h = np.zeros((n, n)); h[:, 20:24] = 4.0
    th = np.radians(60)
    vis = gonio.shadow_maps(h, Sampling(np.array([th]), np.array([0.0])))[0]
    row = vis[10]
    shadowed = np.nonzero(row[:20] < 0.5)[0]
    expected = 4 * np.tan(th)                      # 6.93 texels
    assert abs(len(shadowed) - expected) <= 1.0
    assert shadowed.max() == 19


def test_parallax_hits_wall_analytically():
    n = 64
    h = np.zeros((n, n)); h[:, 30:] = 3.0            # a step up at x = 30, top plane at 3
    th = np.radians(45)
    x, y = gonio.visible_points(h, th, 0.0)          # camera towards +x: rays move towards −x
    # a texel centred on the low part at x = 25.5 is reached by a ray from height 3 that lands 3·tan45 further −x
    assert np.isclose(x[5, 25], 25.5 - 3.0, atol=0.3)
    # texels on the top plateau are seen where they are
    assert np.isclose(x[5, 40], 40.5)


def test_sample_physics_sanity():
    s = Sampling.ubo2003()
    for kind in ("plaster", "corduroy"):
        h, albedo, rough, f0 = gonio.material_maps(kind, 48)
        vis = gonio.shadow_maps(h, s)
        frac = [(vis[np.isclose(s.theta, np.radians(t))] < 0.5).mean() for t in (0, 15, 30, 45, 60, 75)]
        assert frac[0] == 0 and all(b >= a for a, b in zip(frac, frac[1:])) and frac[-1] > frac[1] + 0.02
    b = gonio.make_sample("plaster", 16)
    assert b.cosine_included and np.all(np.isfinite(b.data)) and b.data.min() >= 0
    # diffuse albedo ≤ 1 and a bounded specular lobe for the rough plaster
    assert b.data.max() < 3.0
    # the cosine is in the data: mean over texels falls with the light's θ at the frontal view
    means = [b.data[0, np.isclose(s.theta, np.radians(t))].mean() for t in (0, 30, 60, 75)]
    assert all(b_ < a for a, b_ in zip(means, means[1:]))


def test_sample_is_deterministic_and_8bit_storage_matches(tmp_path):
    a = gonio.make_sample("stone", 16, seed=3)
    b = gonio.make_sample("stone", 16, seed=3)
    assert np.array_equal(a.data, b.data)
    assert not np.array_equal(a.data, gonio.make_sample("stone", 16, seed=4).data)
    q = gonio.write_sample("stone", 16, tmp_path / "s", seed=3)
    assert q.dtype == "uint8" and q.transfer == "srgb"
    lin = q.to_linear(np.asarray(q.data))
    # 8-bit sRGB quantization: relative error ≤ ~1/255 of the scale near the top, smaller in the darks
    assert np.abs(lin - a.data).max() <= q.scale * 0.02
    assert np.sqrt(((lin - a.data) ** 2).mean()) < q.scale * 0.003


# -- CLI -----------------------------------------------------------------------------------
def _cli(*args):
    return subprocess.run([sys.executable, "-m", "btf_addon", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)


def test_cli_sample_info_slice(tmp_path):
    r = _cli("sample", "leather", "--texels", "16", "--out", str(tmp_path / "s"))
    assert r.returncode == 0, r.stderr
    r = _cli("info", str(tmp_path / "s"), "--json")
    info = json.loads(r.stdout)
    for k in ("format", "width", "height", "n_views", "n_lights", "channels", "dtype", "cosine_included",
              "value_min", "value_max"):
        assert k in info
    assert (info["width"], info["n_views"], info["dtype"], info["cosine_included"]) == (16, 81, "uint8", True)
    btf = read_native(tmp_path / "s")
    assert np.isclose(info["value_max"], btf.to_linear(np.asarray(btf.data)).max())
    r = _cli("slice", str(tmp_path / "s"), "--view", "0,0", "--light", "45,20", "--out", str(tmp_path / "a.exr"))
    assert r.returncode == 0, r.stderr
    from btf_addon.fileio.imageio import read_exr
    img = read_exr(tmp_path / "a.exr")
    s = btf.lights
    il = int(np.argmin(np.abs(s.theta - np.radians(45)) + np.abs(s.phi - np.radians(20))))
    assert np.allclose(img, btf.image(0, il), atol=1e-6)     # measured pair: the stored image, row 0 = top


def test_cli_bad_input_exit_code(tmp_path):
    p = tmp_path / "junk.btf"
    p.write_bytes(b"hello")
    r = _cli("info", str(p))
    assert r.returncode == 2
    assert str(p) in r.stderr and r.stderr.startswith("error:")
    r = _cli("slice", str(p), "--view", "100,0", "--light", "0,0", "--out", str(tmp_path / "x.exr"))
    assert r.returncode == 2 and not (tmp_path / "x.exr").exists()
