"""``btf report`` on a baked BTF: the predictive check (seed §6.2) against Cycles renders of the tile, per
compressed form (``check_report_validates``, run by tests/test_bake_panel.py on the BTF its operator test
bakes: a flat white tile, 8² texels, 3 × 3 plan, 8 samples per image; truth 4 + 2 directions per side);
nothing rendered when there is nothing to validate.
"""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from test_bake import PLAN, ROOT, _env     # the plan the operator test bakes with, and its child environment


def _run(*argv):
    r = subprocess.run([sys.executable, *argv], cwd=ROOT, env=_env(), capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


def check_report_validates(baked, scene, rep):
    """``btf report`` on ``baked`` (a flat white tile baked with PLAN by tests/test_bake_panel.py's operator
    test, which calls this: one bake serves both) validates per compressed form against Cycles."""
    from btf_addon.data.btf import read_native
    from btf_addon.data.sampling import Sampling
    rep = str(rep)
    _run("-m", "btf_addon", "report", baked, "--methods", "fmf:c=2", "--out", rep)     # the bake's scene: default
    r = json.load(open(os.path.join(rep, "report.json")))
    v = r["validate"]
    assert v["object"] == "Tile" and os.path.samefile(v["scene"], scene)
    assert os.path.isfile(os.path.join(rep, v["plot"]))
    row = next(x for x in r["rows"] if x["spec"] == "fmf:c=2")
    assert {d["pairs"] for d in row["validate"]} == {"measured", "unmeasured"}
    assert "Predictive check against Cycles" in open(os.path.join(rep, "report.md")).read()
    # independent truth: the flat white tile reads cos θ_l at every pair, so the interpolated table's spatial
    # mean at an unbaked pair is Σ w_i cos θ_i (its weights over the 3 baked lights), the truth's
    # cos θ_q. Each side carries the bake's noise (image mean of 64 texels at 8 spp ≈ 1 %, both ≤ 2 % as the
    # calibration test bounds them): |P − T|/T moves by at most (P/T)(2 % + 2 %)/(1 − 2 %) ≈ 4.1 % · P/T.
    full = json.load(open(os.path.join(rep, "validate", "validate.json")))
    truth = read_native(full["truth"])
    lights = Sampling.from_degrees([l[0] for l in PLAN["lights"]], [l[1] for l in PLAN["lights"]])
    idx, w = lights.interp_weights(truth.lights.vectors, cosine=True)       # as BTF.decode interpolates
    pred = (w * np.cos(lights.theta)[idx]).sum(1)
    cos_q = np.cos(truth.lights.theta)
    interp_rows = [x for x in full["rows"] if x["source"] == "interpolated"]
    assert len(interp_rows) == truth.n_views * truth.n_lights
    for x in interp_rows:
        expect = abs(pred[x["il"]] - cos_q[x["il"]]) / cos_q[x["il"]]
        assert abs(x["mean_rel"] - expect) < 0.042 * max(1.0, pred[x["il"]] / cos_q[x["il"]]), (x, expect)
    assert max(abs(pred - cos_q) / cos_q) > 0.05          # the plan leaves real interpolation error to find


def test_report_renders_nothing_without_a_scene(tmp_path):
    from btf_addon.compress.report_validate import plan
    from btf_addon.errors import BTFError
    from btf_addon.data.btf import BTF
    from btf_addon.data.sampling import Sampling
    s = Sampling.from_degrees([0, 30, 60], [0, 0, 90])
    b = BTF(np.zeros((3, 3, 2, 2, 3), np.float32), s, s, meta={})
    assert plan(b) is None                                 # a measured BTF: the report is as it was
    b.meta.update(source="cycles bake", scene=str(tmp_path / "gone.blend"), object="Tile")
    assert plan(b) is None                                 # the bake's scene is gone: nothing to render
    (tmp_path / "gone.blend").write_bytes(b"BLENDER")
    assert plan(b) == (str(tmp_path / "gone.blend"), "Tile")
    assert plan(b, enabled=False) is None                  # --no-validate
    with pytest.raises(BTFError, match="scene file not found"):
        plan(b, scene=str(tmp_path / "missing.blend"))
