"""The built extension zip and a clean bpy to install it in: what the installed-extension tests share.

``extension_zip`` (a session fixture in conftest.py) builds the zip once per test process, as
`make extension` does; :func:`run_installed` runs a script in a fresh Python whose Blender user folders
(extensions, config, scripts) are all temporary, so only the installed copy can run.
"""
import glob
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def blender_ext_cli():
    """Blender's extension CLI of the bpy this interpreter imports (bpy/<major.minor>/scripts/…)."""
    import importlib.util
    spec = importlib.util.find_spec("bpy")
    found = glob.glob(os.path.join(os.path.dirname(spec.origin), "[0-9]*.[0-9]*", "scripts", "addons_core",
                                   "bl_pkg", "cli", "blender_ext.py"))
    assert len(found) == 1, found
    return found[0]


def manifest_wheels():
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


def build_extension_zip(out_dir):
    """``(zip path, wheel paths)`` of the extension built into ``out_dir`` with Blender's own CLI."""
    wheels = manifest_wheels()
    r = subprocess.run([sys.executable, blender_ext_cli(), "build", "--source-dir", ROOT, "--output-dir",
                        str(out_dir)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    zips = glob.glob(os.path.join(str(out_dir), "*.zip"))
    assert len(zips) == 1, zips
    return zips[0], wheels


def isolated_blender_env(tmp_path):
    """Environment for a child bpy whose user folders (extensions, config, scripts) are all temporary."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    for var, sub in (("BLENDER_USER_EXTENSIONS", "ext"), ("BLENDER_USER_RESOURCES", "user"),
                     ("BLENDER_USER_CONFIG", "user/config"), ("BLENDER_USER_SCRIPTS", "user/scripts"),
                     ("BLENDER_USER_DATAFILES", "user/datafiles")):
        env[var] = str(tmp_path / sub)
    return env


def run_installed(script, zip_path, work, tmp_path, timeout=600, cwd=None):
    """Run ``script`` (argv: zip, work) in a clean bpy with temporary user folders; its last
    ``RESULT {json}`` line, parsed. Fails with the child's output tail when it exits non-zero."""
    cwd = cwd or tmp_path
    r = subprocess.run([sys.executable, "-c", script, str(zip_path), str(work)], capture_output=True, text=True,
                       timeout=timeout, env=isolated_blender_env(tmp_path), cwd=str(cwd))
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    assert r.returncode == 0 and lines, r.stdout[-4000:] + r.stderr[-4000:]
    return json.loads(lines[-1][len("RESULT "):])
