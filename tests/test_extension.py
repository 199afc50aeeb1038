"""The repo root is a Blender extension: it validates, builds with Blender's own CLI, installs and enables."""
import os
import subprocess
import sys
import zipfile

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _blender_ext():
    import importlib.util
    spec = importlib.util.find_spec("bpy")
    p = os.path.join(os.path.dirname(spec.origin), "5.0", "scripts", "addons_core", "bl_pkg", "cli", "blender_ext.py")
    assert os.path.isfile(p), p
    return p


def _wheels():
    """The wheels the manifest names, downloaded as `make extension` does (pip caches them)."""
    import tomllib
    with open(os.path.join(ROOT, "blender_manifest.toml"), "rb") as f:
        m = tomllib.load(f)
    missing = [w for w in m["wheels"] if not os.path.isfile(os.path.join(ROOT, w))]
    if missing:
        subprocess.run([sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--only-binary=:all:",
                        "--python-version", "3.11", "--platform", "manylinux2014_x86_64",
                        "--platform", "manylinux_2_17_x86_64", "-d", os.path.join(ROOT, "wheels"),
                        "-r", os.path.join(ROOT, "requirements-extension.txt")], check=True, timeout=600)
    return m["wheels"]


def test_manifest_validates_and_never_bundles_numpy():
    r = subprocess.run([sys.executable, _blender_ext(), "validate", ROOT], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "Success" in r.stdout, r.stdout + r.stderr
    import tomllib
    with open(os.path.join(ROOT, "blender_manifest.toml"), "rb") as f:
        m = tomllib.load(f)
    assert not any("numpy" in w.lower() for w in m["wheels"])
    for pkg in ("opencv_contrib_python_headless-4.11.0.86", "openexr", "xatlas", "pyserial"):
        assert any(w.split("/")[-1].lower().startswith(pkg.lower()) for w in m["wheels"]), pkg


@pytest.mark.bpy
def test_build_install_enable(tmp_path):
    wheels = _wheels()
    out = tmp_path / "build"
    out.mkdir()
    r = subprocess.run([sys.executable, _blender_ext(), "build", "--source-dir", ROOT, "--output-dir", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    zips = list(out.glob("*.zip"))
    assert len(zips) == 1
    names = zipfile.ZipFile(zips[0]).namelist()
    assert "blender_manifest.toml" in names and "btf_addon/btf.py" in names
    assert all(w.lstrip("./") in names for w in wheels)
    assert not any(n.startswith(("tests/", ".venv/", "benchmarks/")) for n in names)
    code = f"""
import bpy, sys
r = bpy.ops.extensions.package_install_files(filepath={str(zips[0])!r}, repo='user_default', enable_on_install=True)
assert r == {{'FINISHED'}}, r
mod = 'bl_ext.user_default.btf_material'
assert mod in bpy.context.preferences.addons.keys(), list(bpy.context.preferences.addons.keys())
import importlib
ext = importlib.import_module(mod)
core = importlib.import_module(mod + '.btf_addon')
s = core.Sampling.ubo2003()
assert len(s) == 81
print('OK', ext.__file__)
"""
    env = dict(os.environ, BLENDER_USER_EXTENSIONS=str(tmp_path / "ext"))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env,
                       cwd=str(tmp_path))
    assert r.returncode == 0 and "OK" in r.stdout, r.stdout[-2000:] + r.stderr[-4000:]
    assert str(tmp_path / "ext") in r.stdout
