"""Portable .blend files (operators/collect.py): collect, move the folder, remove the sources, render afresh."""
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from btf_addon.capture import gonio
from btf_addon.data.btf import write_native
from btf_addon.compress import encode, load_methods
from btf_addon.render import factor_images as fi
from render_helpers import sun_lit_sphere_floor

pytestmark = pytest.mark.bpy
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

RENDER = """
import sys
import bpy
from btf_addon.extension import load_extension
load_extension().register()
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
scene = bpy.context.scene
scene.render.filepath = sys.argv[2]
bpy.ops.render.render(write_still=True, scene=scene.name)
"""


def _decompressed(blend):
    raw = open(blend, "rb").read()
    if raw[:4] == b"\x28\xb5\x2f\xfd":
        import zstandard
        raw = zstandard.ZstdDecompressor().stream_reader(raw, read_across_frames=True).read()
    assert raw.startswith(b"BLENDER") and b"ENDB" in raw[-64:], blend    # the whole file, not a part
    return raw


def _render_fresh(blend, out):
    """Render ``blend`` in a new Python process with the add-on registered (what a farm node runs)."""
    env = dict(os.environ, PYTHONPATH=ROOT)
    r = subprocess.run([sys.executable, "-c", RENDER, str(blend), str(out)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and os.path.isfile(out), r.stdout[-2000:] + r.stderr[-2000:]
    from btf_addon.fileio.imageio import read_exr
    return read_exr(out)[..., :3]


def test_collect_move_render_identical(bpy, ext, tmp_path):
    import importlib
    ext.register()
    try:
        load_methods()
        src, proj = tmp_path / "sources", tmp_path / "project"
        proj.mkdir()
        fi.write_factor_images(encode(gonio.make_sample("corduroy", texels=8, seed=5), "fmf", components=2),
                               src / "cord.factors")
        fi.write_factor_images(encode(gonio.make_sample("plaster", texels=8, seed=6), "fmf", components=2),
                               src / "plaster.factors")
        write_native(gonio.make_sample("leather", texels=4, seed=7), src / "leather")   # fitted beside it
        S = importlib.import_module("btf_material.shaders.scene")
        AM = importlib.import_module("btf_material.operators.apply_material")
        C = importlib.import_module("btf_material.operators.collect")
        scene, sphere, floor = sun_lit_sphere_floor(4, (40, 32))
        # node-group path, without its shadows: the sphere's would cover the closures plane the checks below find
        AM.apply_btf_material([floor], "realtime", str(src / "plaster.factors"), scene, shadows=False)
        AM.apply_btf_material([sphere], "osl", str(src / "cord.factors"), scene)        # OSL path
        plane = S.build_plane(scene)
        plane.location = (0.0, -0.9, -0.45)
        plane.scale = (0.5, 0.5, 0.5)
        AM.apply_btf_material([plane], "closures", str(src / "leather"), scene)         # closure images
        blend = proj / "scene.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(blend))
        before = _render_fresh(blend, tmp_path / "before.exr")

        mapping = C.collect_btf_files(bpy.context.scene)
        assert sorted(os.path.relpath(d, proj) for d in mapping.values()) == \
            [os.path.join("btf", n) for n in ("cord.factors", "leather.closure", "plaster.factors")]
        bpy.ops.wm.save_mainfile()
        shutil.move(str(proj), str(tmp_path / "elsewhere"))
        shutil.rmtree(src)
        moved = tmp_path / "elsewhere" / "scene.blend"
        # nothing in the file points at the sources (read decompressed: bpy 5 writes zstd, where a raw grep
        # finds no path at all)
        assert str(src).encode() not in _decompressed(moved)
        after = _render_fresh(moved, tmp_path / "after.exr")
    finally:
        ext.unregister()
    # both materials render (not black) and the moved file renders what the original did (same seed: the
    # same samples; "within noise" allows only float noise here)
    h, w = before.shape[:2]
    assert before[h // 2 - 3:h // 2 + 3, w // 2 - 3:w // 2 + 3].mean() > 0.01       # the sphere (OSL)
    assert before[-4:].mean() > 0.01                                               # the floor (node group)
    assert before[-3:, w // 2 - 2:w // 2 + 2].mean() != pytest.approx(before[-4:, :3].mean(), rel=0.05)
    # same seed, so the same samples: all but a few pixels agree to float precision (Cycles' threads and the
    # OSL shader's float sums may reorder a few samples' accumulation); a wrong or missing image moves whole
    # regions by tens of per cent
    d = np.abs(after - before)
    rel_rmse = float(np.sqrt((d ** 2).mean() / (before ** 2).mean()))
    moved = float((d > 1e-4 * before.max()).mean())
    assert rel_rmse < 2e-3 and moved < 0.02, (rel_rmse, moved, float(d.max()))


def test_collect_operator_registration_and_unsaved_file(bpy, ext):
    import importlib
    from btf_addon.errors import BTFError
    C = importlib.import_module("btf_material.operators.collect")
    with pytest.raises(BTFError, match="save the .blend first"):
        C.collect_btf_files(bpy.context.scene)
    ext.register()
    try:
        assert C._on_load_post in bpy.app.handlers.load_post
        assert C._menu in bpy.types.TOPBAR_MT_file_external_data._dyn_ui_initialize()
        with pytest.raises(RuntimeError, match="save the .blend first"):   # the operator's ERROR report
            bpy.ops.btf.collect_files()
    finally:
        ext.unregister()
    assert C._on_load_post not in bpy.app.handlers.load_post
    assert C._menu not in bpy.types.TOPBAR_MT_file_external_data._dyn_ui_initialize()
    assert not hasattr(bpy.types, "BTF_OT_collect_files")
