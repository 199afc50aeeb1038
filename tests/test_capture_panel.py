"""The capture panel (operators/capture_panel.py) in bpy: registers without pyserial/OpenCV, runs a
small simulated capture in background mode, and pause/abort/resume a threaded one."""
import json
import sys
import time

import pytest

pytestmark = pytest.mark.bpy


@pytest.fixture
def registered(bpy, ext):
    before = set(sys.modules)
    ext.register()
    loaded = set(sys.modules) - before
    yield bpy, loaded
    ext.unregister()
    from btf_addon.capture import sim
    sim.forget_devices()


def _capture_module(name):
    return next(m for k, m in sys.modules.items() if k.endswith(".operators.capture_panel"))


def test_register_is_lazy_and_panel_exists(registered):
    bpy, loaded = registered
    assert not any(m.endswith(("capture.sim", "capture.grbl", "capture.runner", "capture.postprocess"))
                   for m in loaded), sorted(m for m in loaded if "capture" in m)
    assert hasattr(bpy.types, "BTF_PT_capture")
    assert bpy.context.scene.btf_capture.port == "sim://grbl"


def test_background_capture_then_threaded_abort_and_resume(registered, tmp_path):
    bpy, _ = registered
    s = bpy.context.scene.btf_capture
    s.port = "sim://grbl?speed=300&rig=panel"
    s.plan = "grid:2,2"
    s.texels = 16
    s.session = str(tmp_path / "a")
    assert bpy.ops.btf.capture_start() == {"FINISHED"}
    assert s.status == "done" and s.done == s.total == 4 and s.progress == pytest.approx(1.0)
    img = bpy.data.images["BTF Capture Preview"]
    assert tuple(img.size) == (224, 224) and max(img.pixels[:4000]) > 0
    m = json.load(open(tmp_path / "a" / "manifest.json"))
    assert m["status"] == "complete" and len(m["images"]) == 4
    assert m["plan"]["profile"] == "gonio" and "calibration" in m

    # the three-axis rig profile from the panel: the plan's poses are X/Y/Z, the camera fixed
    s.port = "sim://grbl3?speed=300&rig=panel3"
    s.rig = "grbl3"
    s.camera_theta = 0.0
    s.plan = "grid:1,3"
    s.session = str(tmp_path / "c")
    assert bpy.ops.btf.capture_start() == {"FINISHED"}
    m = json.load(open(tmp_path / "c" / "manifest.json"))
    assert m["status"] == "complete" and len(m["images"]) == 3
    assert m["plan"]["profile"] == "grbl3" and m["plan"]["profile_params"] == {"camera_theta_deg": 0.0}
    assert all(len(p) == 3 for p in m["plan"]["poses"])
    s.rig = "gonio"
    s.calibrate = False                          # the rest films no ChArUco board (checked above)

    # threaded: abort (Ctrl-X to the rig) after the first pose, then resume to completion
    mod = _capture_module("capture_panel")
    s.port = "sim://grbl?speed=300&rig=panel2"
    s.plan = "grid:3,3"
    s.session = str(tmp_path / "b")
    assert bpy.ops.btf.capture_start(mode="THREAD") == {"FINISHED"}
    job = mod._job
    deadline = time.monotonic() + 60
    while job.snapshot()["done"] < 1 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert bpy.ops.btf.capture_pause() == {"FINISHED"}
    time.sleep(1.0)                               # the pose in progress finishes, then it waits
    paused_at = job.snapshot()["done"]
    time.sleep(0.5)
    assert job.snapshot()["done"] == paused_at and job.snapshot()["status"] == "paused"
    assert bpy.ops.btf.capture_abort() == {"FINISHED"}
    job.join(30)
    st = mod._sync_ui(bpy.context.scene)
    assert st["status"] == "aborted" and "resume" in st["error"]
    assert 1 <= s.done < 9
    s.resume = True
    assert bpy.ops.btf.capture_start() == {"FINISHED"}
    m = json.load(open(tmp_path / "b" / "manifest.json"))
    assert sorted(r["pose"] for r in m["images"]) == list(range(9)) and "calibration" not in m
