"""Capture benchmark (not a test): simulated throughput of the Bonn 81×81 plan, and the
postprocessing time per image.

    python benchmarks/bench_capture.py [--poses 300] [--texels 64] [--speed 1000]
    python benchmarks/bench_capture.py --full [--full-px 112] [--speed 1000]

Figures, side by side:

* ``rig only``      poses/s of the GRBL protocol loop alone (move + ``G4 P0.01`` + ``?``) over the
                    ``sim://`` port in travel order, motion time scaled by ``--speed`` (so what is
                    measured is the host + protocol);
* ``rig + camera``  the same poses through :func:`run_capture`: virtual camera (3 exposures),
                    PNG encoding, journal with fsync — the simulated capture throughput;
* ``postprocess``   seconds per image (HDR merge, markers, registration, rectification);

and the ETA model's prediction of the whole 6561-pose plan on the real-time rig (axis rates of the
gonio profile, 0.2 s settle, 0.3 s per image), in travel order and in plan order (the baseline).

Default: the first ``--poses`` poses of the travel order with the full 224² virtual camera, and
postprocessing of a 9 × 9 grid session. ``--full``: **all 6561 poses** for every figure — the
protocol loop, the capture (a reduced virtual camera: ``--full-px`` pixels square, the same field of
view, 1 ray per pixel, 32² texels — stated in the output) and the postprocessing of that whole
session into an 81 × 81 BTF (lens from the camera model: no ChArUco frames in this run); the
224² camera's capture rate on a prefix is printed beside it.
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

EXPOSURES = (0.25, 1.0, 4.0)


def _protocol_rate(plan, order, speed, tag):
    from btf_addon.capture.rigctl import open_rig
    r = open_rig(f"sim://grbl?speed={speed}&rig=bench-{tag}", plan.profile, fast=True)
    try:
        t, c = time.perf_counter(), time.process_time()
        for k in order:
            r.goto(plan.poses[k])
        return len(order) / (time.perf_counter() - t), time.process_time() - c
    finally:
        r.close()


def _capture(path, plan, order, speed, tag, camera_px=None, texels=64, supersample=3):
    """Capture ``plan`` in ``order`` into a new session; returns (session, poses/s, CPU s)."""
    from btf_addon.capture.camera import CameraModel, VirtualCamera
    from btf_addon.capture.rigctl import open_rig
    from btf_addon.capture.session import Session, SimRigCamera, run_capture
    url = f"sim://grbl?speed={speed}&rig=bench-{tag}"
    model = None
    if camera_px is not None:
        full = CameraModel()
        scale = camera_px / full.width            # same field of view, fewer pixels
        model = CameraModel(width=camera_px, height=camera_px, f_px=full.f_px * scale,
                            principal_offset=tuple(o * scale for o in full.principal_offset))
    virtual = VirtualCamera(texels=texels, supersample=supersample, model=model)
    cam = SimRigCamera(sim.device_for_url(url), virtual, EXPOSURES, plan.profile)
    s = Session.create(path, plan, list(order), url, cam.info(), EXPOSURES, texels)
    r = open_rig(url, plan.profile, fast=True)
    try:
        t, c = time.perf_counter(), time.process_time()
        run_capture(s, r, cam)
        return s, len(order) / (time.perf_counter() - t), time.process_time() - c
    finally:
        r.close()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", type=int, default=300)
    ap.add_argument("--texels", type=int, default=64)
    ap.add_argument("--speed", type=float, default=1000.0)
    ap.add_argument("--full", action="store_true", help="all 6561 poses, reduced camera, full postprocess")
    ap.add_argument("--full-px", type=int, default=112, help="--full: the virtual camera's pixels per side")
    args = ap.parse_args()

    from btf_addon.capture.session import postprocess
    wall0 = time.perf_counter()
    plan = rigmod.bonn81_plan()
    t = time.process_time()
    order = rigmod.travel_order(plan)
    t_order = time.process_time() - t
    pred_ordered = rigmod.plan_seconds(plan, order, images_per_pose=3).sum()
    pred_plain = rigmod.plan_seconds(plan, None, images_per_pose=3).sum()
    rows = [("travel ordering of 6561 poses (CPU)", f"{t_order:.2f} s"),
            ("ETA 81×81, travel order", f"{pred_ordered / 3600:.2f} h"),
            ("ETA 81×81, plan order (baseline)", f"{pred_plain / 3600:.2f} h")]

    tmp = tempfile.mkdtemp(prefix="bench-capture-")
    try:
        sub = order if args.full else order[:args.poses]
        rate, cpu = _protocol_rate(plan, sub, args.speed, 'rig')
        rows.append((f"rig only (protocol), {len(sub)} poses", f"{rate:.1f} poses/s (CPU {cpu / len(sub) * 1e3:.1f} ms/pose)"))
        prefix = order[:args.poses]
        _, rate224, cpu = _capture(os.path.join(tmp, "p"), plan, prefix, args.speed, "cam", texels=args.texels)
        rows.append((f"rig + camera 224² ×3 rays², {len(prefix)} poses",
                     f"{rate224:.1f} poses/s (CPU {cpu / len(prefix) * 1e3:.0f} ms/pose)"))
        if args.full:
            px = args.full_px
            t = time.perf_counter()
            s, rate, cpu = _capture(os.path.join(tmp, "full"), plan, order, args.speed, "full", camera_px=px,
                                    texels=32, supersample=1)
            t_cap = time.perf_counter() - t
            rows.append((f"rig + camera {px}² ×1 ray, all 6561 poses",
                         f"{rate:.1f} poses/s ({t_cap / 60:.1f} min; CPU {cpu / 6561 * 1e3:.0f} ms/pose)"))
            t, c = time.perf_counter(), time.process_time()
            res = postprocess(s.path, os.path.join(tmp, "btf"))
            t_pp, c_pp = time.perf_counter() - t, time.process_time() - c
            rows.append((f"postprocess {px}², 6561 poses, s/pose", f"{res['seconds_per_image']:.3f} "
                         f"({t_pp / 60:.1f} min; CPU {c_pp / 6561:.3f} s/pose)"))
            rows.append(("  registered by markers / photometric / model",
                         f"{res['images'] - res['photometric_registered'] - res['model_registered']} / "
                         f"{res['photometric_registered']} / {res['model_registered']}"))
        else:
            # postprocess needs every (view, light) of its plan: a 9×9 grid session
            g = rigmod.grid_plan(9, 9)
            s, _, _ = _capture(os.path.join(tmp, "g"), g, rigmod.travel_order(g), args.speed, "pp", texels=args.texels)
            c = time.process_time()
            res = postprocess(s.path, os.path.join(tmp, "btf"))
            rows.append(("postprocess 224², 81 poses, s/pose",
                         f"{res['seconds_per_image']:.3f} (CPU {(time.process_time() - c) / 81:.3f})"))
        if res["registration_px_max"] is not None:
            rows.append(("  marker fit residual max (px)", f"{res['registration_px_max']:.3f}"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        sim.forget_devices()

    rows.append(("benchmark wall time", f"{(time.perf_counter() - wall0) / 60:.1f} min "
                 f"(CPU {time.process_time() / 60:.1f} min)"))
    w = max(len(a) for a, _ in rows) + 2
    print(f"{'figure':<{w}}value")
    for a, b in rows:
        print(f"{a:<{w}}{b}")


if __name__ == "__main__":
    main()
