"""Object properties › BTF Bake (operators/bake_panel.py) through bpy: the operator bakes the active object
in a worker process (``btf bake --progress-json``, a child Python with bpy renders with Cycles), the result
is a native BTF a flat white tile of which reads cos θ_l, and *Apply Baked BTF* puts it on the mesh.
TINY: 8² texels, 3 views × 3 lights, 8 samples per image."""
import json
import os
import time
import types

import numpy as np
import pytest

pytestmark = pytest.mark.bpy

PLAN = {"views": [[0, 0], [45, 30], [70, 200]], "lights": [[0, 0], [60, 0], [40, 135]]}


class _Rec:
    """A recording layout for Panel.draw."""

    def __init__(self, log):
        self.log = log

    def label(self, text="", icon="NONE"):
        self.log.append(("label", text))

    def operator(self, idname, text="", icon="NONE"):
        self.log.append(("op", idname))

    def prop(self, data, name, **kw):
        self.log.append(("prop", name))

    def row(self, align=False):
        return _Rec(self.log)

    column = box = row


def _draw(bpy, ext):
    import sys
    log = []
    panel_cls = sys.modules[ext.__name__ + ".operators.bake_panel"].BTF_PT_bake
    ctx = types.SimpleNamespace(scene=bpy.context.scene, active_object=bpy.context.view_layer.objects.active)
    panel_cls.draw(types.SimpleNamespace(layout=_Rec(log)), ctx)
    return log


@pytest.fixture
def flat_session(bpy, ext, tmp_path):
    """An unsaved session holding the flat white tile (and a decoy), the add-on registered."""
    import importlib
    scenes = importlib.import_module(ext.__name__ + ".shaders.bake_scenes")
    tile = scenes.build("flat", decoy=True)
    ext.register()
    bpy.context.view_layer.objects.active = tile
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps(PLAN))
    s = bpy.context.scene.btf_bake
    s.sampling, s.plan_file, s.texels, s.samples = "PLAN", str(plan), 8, 8
    s.out = str(tmp_path / "baked")
    yield bpy, s
    ext.unregister()


def test_operator_bakes_active_object_in_worker_and_applies(flat_session, tmp_path, ext):
    bpy, s = flat_session
    from btf_addon.data.btf import read_native
    assert hasattr(bpy.types, "BTF_PT_bake") and bpy.ops.btf.bake.poll()
    t0 = time.perf_counter()
    assert bpy.ops.btf.bake() == {"FINISHED"}          # background mode: waits for the worker
    print(f"bake through the operator: {time.perf_counter() - t0:.1f} s")
    out = tmp_path / "baked"
    assert os.path.realpath(bpy.path.abspath(s.result)) == os.path.realpath(out) and not s.error
    b = read_native(str(out))
    assert b.data.shape == (3, 3, 8, 8, 3) and b.cosine_included
    # the unsaved session was baked from a copy saved beside the output; the manifest names it
    assert b.meta["object"] == "Tile" and b.meta["scene"] == str(out) + ".source.blend"
    assert os.path.isfile(b.meta["scene"])
    # a flat white Lambertian reads cos θ_l (the bake's calibration, eq. of gonio.py); 8 spp × 64 texels:
    # per-texel noise ≈ 5 % (docs/bake.md), the image mean of 64 texels ≈ 0.7 %; bound 2 % (the issue's)
    means = np.asarray(b.data, dtype=np.float64).mean(axis=(2, 3, 4))
    cos_l = np.cos(np.radians([l[0] for l in PLAN["lights"]]))
    rel = means / cos_l[None, :] - 1
    assert np.abs(rel).max() < 0.02, rel
    assert not os.path.exists(str(out) + ".partial")
    drawn = _draw(bpy, ext)                       # done: the result and its one-click Apply
    assert ("op", "btf.bake_apply") in drawn and ("op", "btf.job_cancel") not in drawn
    # one click: the baked BTF as a material on the tile (compressed in a worker like File › Import › BTF)
    tile = bpy.data.objects["Tile"]
    for o in bpy.context.view_layer.objects:
        o.select_set(o == tile)
    assert bpy.ops.btf.bake_apply(path="REALTIME") == {"FINISHED"}
    mat = tile.active_material
    assert mat is not None and mat.get("btf_source") == str(out)
    # and `btf report` on it checks the compressed form against Cycles at unbaked pairs (the scene the
    # bake recorded): tests/test_bake_report.py
    from test_bake_report import check_report_validates
    check_report_validates(str(out), b.meta["scene"], tmp_path / "rep")


def test_operator_refuses_bad_input_before_the_worker(flat_session, tmp_path):
    bpy, s = flat_session
    s.plan_file = str(tmp_path / "missing.json")
    with pytest.raises(RuntimeError, match="plan file not found"):
        bpy.ops.btf.bake()
    assert not os.path.exists(tmp_path / "baked") and not os.path.exists(str(tmp_path / "baked") + ".source.blend")
    empty = bpy.data.objects.new("Empty", None)
    bpy.context.scene.collection.objects.link(empty)
    bpy.context.view_layer.objects.active = empty
    assert not bpy.ops.btf.bake.poll()


def test_worker_argv_python_and_blender(ext):
    from btf_addon.capture import bake as B
    a = B.worker_argv(["s.blend", "--object", "T", "--out", "o"])
    assert a[1:4] == ["-m", "btf_addon", "bake"] and a[-1] == "--progress-json"
    b = B.worker_argv(["s.blend", "--object", "T", "--out", "o"], blender="/opt/blender/blender")
    assert b[0] == "/opt/blender/blender" and b[1] == "-b" and "--factory-startup" in b
    assert b[b.index("--") + 1:] == ["s.blend", "--object", "T", "--out", "o", "--progress-json"]
    compile(b[b.index("--python-expr") + 1], "<expr>", "exec")


def test_async_bake_never_blocks_and_cancels(flat_session, tmp_path, ext):
    """ASYNC (the UI's way): the operator returns while the worker runs and the panel shows its status and
    Cancel; a cancelled bake leaves no output folder. (The bake run to its end is the test above.)"""
    bpy, s = flat_session
    import sys
    worker = sys.modules[ext.__name__ + ".operators.worker"]
    t0 = time.perf_counter()
    assert bpy.ops.btf.bake(mode="ASYNC") == {"FINISHED"}
    assert time.perf_counter() - t0 < 3.0        # the scene copy only: Blender starts in the worker
    (job,) = worker.running_jobs()
    assert job.label == "Bake Tile" and job.running()
    drawn = _draw(bpy, ext)                       # while it runs: Cancel and the job's status line
    assert ("op", "btf.job_cancel") in drawn and any(k == "label" and t.startswith("Bake Tile: ") for k, t in drawn)
    assert ("prop", "plan_file") in drawn and ("op", "btf.bake_apply") not in drawn
    bpy.ops.btf.job_cancel()
    assert job.snapshot()["state"] == "cancelled" and not worker.running_jobs() and job.proc.poll() is not None
    assert not os.path.exists(tmp_path / "baked") and s.result == ""
    drawn = _draw(bpy, ext)
    assert ("op", "btf.job_cancel") not in drawn and ("label", "Bake Tile: cancelled (Bake again resumes the "
                                                      "finished views)") in drawn
