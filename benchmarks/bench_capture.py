"""Capture benchmark (not a test): simulated throughput of the Bonn 81×81 plan, and the
postprocessing time per image.

    python benchmarks/bench_capture.py [--poses 300] [--texels 64] [--speed 1000]

Three figures, side by side:

* ``rig only``      poses/s of the GRBL protocol loop alone (move + ``G4 P0.01`` + ``?``) over the
                    ``sim://`` port, the first ``--poses`` poses of the 81×81 plan in travel order,
                    motion time scaled by ``--speed`` (so what is measured is the host + protocol);
* ``rig + camera``  the same poses through :func:`run_capture`: virtual camera (3 exposures),
                    PNG encoding, journal with fsync — the simulated capture throughput;
* ``postprocess``   seconds per image (HDR merge, markers, registration, rectification) on the
                    captured session;

and the ETA model's prediction of the whole 6561-pose plan on the real-time rig (axis rates of the
gonio profile, 0.2 s settle, 0.3 s per image), in travel order and in plan order (the baseline).
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from btf_addon.capture import rig as rigmod  # noqa: E402
from btf_addon.capture import sim  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", type=int, default=300)
    ap.add_argument("--texels", type=int, default=64)
    ap.add_argument("--speed", type=float, default=1000.0)
    args = ap.parse_args()

    plan = rigmod.bonn81_plan()
    t = time.perf_counter()
    order = rigmod.travel_order(plan)
    t_order = time.perf_counter() - t
    pred_ordered = rigmod.plan_seconds(plan, order, images_per_pose=3).sum()
    pred_plain = rigmod.plan_seconds(plan, None, images_per_pose=3).sum()

    from btf_addon.capture.rigctl import open_rig
    url = f"sim://grbl?speed={args.speed}&rig=bench-rig"
    r = open_rig(url, plan.profile, fast=True)
    sub = order[:args.poses]
    t = time.perf_counter()
    for k in sub:
        r.goto(plan.poses[k])
    rig_rate = len(sub) / (time.perf_counter() - t)
    r.close()

    from btf_addon.capture.cli import make_camera
    from btf_addon.capture.session import Session, postprocess, run_capture
    tmp = tempfile.mkdtemp(prefix="bench-capture-")
    try:
        sub_plan = rigmod.Plan("bonn81-prefix", plan.views, plan.lights, plan.pairs[sub], plan.poses[sub],
                               plan.profile)
        # keep every view/light so the BTF shape is valid only for captured pairs: postprocess the
        # full-grid prefix as its own plan (unique views × lights of the prefix)
        url = f"sim://grbl?speed={args.speed}&rig=bench-cam"
        cam = make_camera("sim", url, sub_plan, (0.25, 1.0, 4.0), args.texels, "corduroy", 0)
        s = Session.create(os.path.join(tmp, "s"), sub_plan, list(range(len(sub))), url, cam.info(),
                           (0.25, 1.0, 4.0), args.texels)
        r = open_rig(url, plan.profile, fast=True)
        t = time.perf_counter()
        run_capture(s, r, cam)
        cap_rate = len(sub) / (time.perf_counter() - t)
        r.close()
        # postprocess needs every (view, light) of its plan: a 9×9 grid session
        g = rigmod.grid_plan(9, 9)
        url = f"sim://grbl?speed={args.speed}&rig=bench-pp"
        cam = make_camera("sim", url, g, (0.25, 1.0, 4.0), args.texels, "corduroy", 0)
        s = Session.create(os.path.join(tmp, "g"), g, rigmod.travel_order(g), url, cam.info(),
                           (0.25, 1.0, 4.0), args.texels)
        r = open_rig(url, g.profile, fast=True)
        run_capture(s, r, cam)
        r.close()
        res = postprocess(s.path, os.path.join(tmp, "btf"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        sim.forget_devices()

    print(f"{'figure':<34}{'value':>14}")
    print(f"{'travel ordering of 6561 poses':<34}{t_order:>12.2f} s")
    print(f"{'ETA 81×81, travel order':<34}{pred_ordered / 3600:>12.2f} h")
    print(f"{'ETA 81×81, plan order (baseline)':<34}{pred_plain / 3600:>12.2f} h")
    print(f"{'rig only (protocol), poses/s':<34}{rig_rate:>14.1f}")
    print(f"{'rig + camera + journal, poses/s':<34}{cap_rate:>14.1f}")
    print(f"{'postprocess, s/image':<34}{res['seconds_per_image']:>14.3f}")
    print(f"{'  registration max (px)':<34}{res['registration_px_max']:>14.3f}")


if __name__ == "__main__":
    main()
