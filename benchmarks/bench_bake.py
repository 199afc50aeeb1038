"""``btf bake`` cost: one render per view (light groups) against one render per image, and its accuracy.

    .venv/bin/python benchmarks/bench_bake.py [--texels 32] [--samples 16] [--views 3] [--json OUT]
    .venv/bin/python benchmarks/bench_bake.py --accuracy [--texels 16] [--samples 8] [--unmeasured 6] [--work DIR]
        [--validate-out DIR] [--sampling ubo2003|ubo2014|…]

Timing (the issue-22 target: 32² texels × 81 × 81 at 16 samples per image ≤ 5 min on 2 cores):

* the tile is ``shaders/bake_scenes.py``'s ``bumps`` (displaced, glossy Principled, checker texture,
  GI with 4 bounces), a real workload, not a flat plane;
* ``light groups`` — ``btf bake`` of ``--views`` of the 81 UBO2003 views (evenly through the list:
  θ 0° … 75°) under all 81 lights, and of 1 view: the per-view cost is the slope between the two,
  the fixed cost (Blender start, scene load, first sync) the intercept; the full bake is
  extrapolated linearly to 81 views (said in the output — the machine is shared, a full run would
  measure the other jobs);
* ``per image`` (the baseline) — one Cycles render per (view, light) image: bakes of 1 and of
  ``--views`` views under 1 light at the same samples per image; the slope is the cost of one image
  rendered on its own (camera change, sync, one light's samples), × 6561.

Wall seconds and CPU seconds (the child's, all render threads) are printed; ``2-core est.`` is CPU
seconds / 2 — what two dedicated cores would take, since the cores here are shared with other jobs.

Accuracy (``--accuracy``): a full UBO2003 bake of the bumps tile, compressed with FMF (8
components), then ``btf validate`` (``--unmeasured`` 6 + 2 measured directions per side): spatial-mean
error at measured and unmeasured pairs against Cycles renders of the tiled geometry; then the same bake and
truth evaluated with the plain barycentric light weights (the baseline) beside the cosine-weighted ones.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def make_tile(path, kind="bumps", height=0.05):
    code = ("import sys, importlib; from btf_addon.extension import load_extension; "
            "sys.exit(importlib.import_module(load_extension().__name__ + '.shaders.bake_scenes').main(sys.argv[1:]))")
    subprocess.run([sys.executable, "-c", code, path, kind, "--height", str(height)], cwd=ROOT, env=_env(),
                   check=True, capture_output=True)
    return path


def _cpu_children():
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def bake(scene, out, plan, texels, samples, extra=()):
    """Run ``btf bake``; returns (result dict, wall s, CPU s of the child)."""
    c0, t0 = _cpu_children(), time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "btf_addon", "bake", scene, "--object", "Tile", "--sampling", plan,
                        "--texels", str(texels), "--samples", str(samples), "--out", out, "--no-resume", "--json",
                        *extra], cwd=ROOT, env=_env(), capture_output=True, text=True)
    wall, cpu = time.perf_counter() - t0, _cpu_children() - c0
    if r.returncode != 0:
        raise SystemExit(f"bake failed:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout[r.stdout.index("{"):]), wall, cpu


def write_plan(path, views, lights):
    with open(path, "w") as f:
        json.dump({"views": views, "lights": lights}, f)
    return path


def _line(label, wall, cpu, note=""):
    print(f"{label:38} {wall:9.2f} {cpu:9.2f} {cpu / 2:14.2f}{note}")


def timing(args, tmp):
    import numpy as np
    from btf_addon.data.sampling import Sampling
    s = Sampling.ubo2003()
    deg = s.degrees.tolist()
    scene = make_tile(os.path.join(tmp, "bumps.blend"))
    k = args.views
    idx = np.round(np.linspace(0, len(deg) - 1, k)).astype(int).tolist()
    mid = [deg[idx[k // 2]]]
    sub = [deg[i] for i in idx]
    runs = {}
    for name, views, lights in (("lg1", mid, deg), ("lgk", sub, deg), ("img1", mid, [deg[40]]),
                                ("imgk", sub, [deg[40]])):
        plan = write_plan(os.path.join(tmp, name + ".json"), views, lights)
        runs[name] = bake(scene, os.path.join(tmp, name), plan, args.texels, args.samples)
    (r1, w1, c1), (rk, wk, ck) = runs["lg1"], runs["lgk"]
    (_, wi1, ci1), (_, wik, cik) = runs["img1"], runs["imgk"]
    slope_w, slope_c = (wk - w1) / (k - 1), (ck - c1) / (k - 1)
    fixed_w, fixed_c = w1 - slope_w, c1 - slope_c
    img_w, img_c = (wik - wi1) / (k - 1), (cik - ci1) / (k - 1)
    full_c = fixed_c + 81 * slope_c
    base_c = (ci1 - img_c) + 6561 * img_c
    out = {
        "texels": args.texels, "samples_per_image": args.samples, "views_measured": k, "view_indices": idx,
        "rings": rk["rings"], "cycles_samples_per_view": rk["samples_per_view"],
        "light_groups": {"one_view": {"wall_s": w1, "cpu_s": c1}, "k_views": {"wall_s": wk, "cpu_s": ck},
                         "per_view_cpu_s": slope_c, "fixed_cpu_s": fixed_c, "full_81x81_cpu_s": full_c,
                         "full_81x81_2core_s": full_c / 2},
        "per_image_baseline": {"one_image": {"wall_s": wi1, "cpu_s": ci1}, "k_images": {"wall_s": wik, "cpu_s": cik},
                               "per_image_cpu_s": img_c, "full_81x81_cpu_s": base_c,
                               "full_81x81_2core_s": base_c / 2},
        "load_average": os.getloadavg(),
    }
    print(f"btf bake timing — bumps tile, {args.texels}² texels, {args.samples} samples per image, "
          f"{rk['rings']} rings ({(2 * rk['rings'] + 1) ** 2} instances), load average {os.getloadavg()[0]:.1f}")
    print(f"shared machine: {k} of the 81 views measured, the full bake extrapolated linearly from the CPU "
          "seconds (wall seconds are printed, but other jobs' load makes them meaningless)")
    print(f"{'':38} {'wall s':>9} {'CPU s':>9} {'2-core est. s':>14}")
    _line("light groups: 1 view × 81 lights", w1, c1)
    _line(f"light groups: {k} views × 81 lights", wk, ck)
    _line("  per view (slope)", slope_w, slope_c)
    _line("  fixed (intercept: start, load, sync)", fixed_w, fixed_c)
    _line("  81 × 81 (extrapolated)", fixed_w + 81 * slope_w, full_c, "   target ≤ 300 s on 2 cores")
    _line("per image: 1 view × 1 light", wi1, ci1)
    _line(f"per image: {k} views × 1 light", wik, cik)
    _line("  per image (slope)", img_w, img_c)
    _line("  6561 images (extrapolated)", (wi1 - img_w) + 6561 * img_w, base_c,
          f"   {base_c / max(full_c, 1e-9):.1f}× the light-group CPU time")
    return out


def interpolation_baseline(full_dir, truth_dir, n_unmeasured=6):
    """The same bake and truth with the plain barycentric light weights (the interpolation before issue 22
    item 4) beside the cosine-weighted ones ``BTF.decode`` uses now: summary rows of both."""
    import dataclasses
    import numpy as np
    from btf_addon.capture import bake as B
    from btf_addon.data.btf import read_native
    full, truth = read_native(full_dir), read_native(truth_dir)
    _, _, mv, ml = B.validation_plan(full.views, full.lights, n_unmeasured, 2)   # the plan validate used above
    plain = dataclasses.replace(full, cosine_included=False)      # same values; decode's plain light weights
    rows = B.validate_sources([("btf, plain barycentric", plain)], truth, mv, ml)
    rows += B.validate_sources([("btf, cosine-weighted", full)], truth, mv, ml)
    # the unmeasured pairs by what is interpolated: the light only (view measured), the view only, both
    for r in rows:
        if not r["measured"]:
            r["pairs"] = ("light only" if mv[r["iv"]] else "view only" if ml[r["il"]] else "view and light")
    out = []
    for src in ("btf, plain barycentric", "btf, cosine-weighted"):
        for cls in ("light only", "view only", "view and light"):
            e = np.array([r["mean_rel"] for r in rows if r["source"] == src and r.get("pairs") == cls])
            out.append({"source": src, "interpolated": cls, "n": len(e), "mean_rel_median": float(np.median(e)),
                        "mean_rel_max": float(e.max())})
    return B.summarize(rows), out


def accuracy(args, tmp):
    work = args.work or tmp
    os.makedirs(work, exist_ok=True)
    scene = os.path.join(work, "bumps.blend")
    full, fmf, val = os.path.join(work, "full"), os.path.join(work, "fmf8"), args.validate_out or os.path.join(work, "val")
    t0 = time.perf_counter()
    wall = cpu = float("nan")
    if not (args.work and os.path.isdir(full)):          # --work keeps the bake: a rerun only re-evaluates
        make_tile(scene)
        res, wall, cpu = bake(scene, full, args.sampling, args.texels, args.samples)
    if not os.path.isdir(fmf):
        subprocess.run([sys.executable, "-m", "btf_addon", "compress", full, "--method", "fmf",
                        "--components", "8", "--out", fmf], cwd=ROOT, env=_env(), check=True, capture_output=True)
    r = subprocess.run([sys.executable, "-m", "btf_addon", "validate", full, "--compressed", fmf,
                        "--unmeasured", str(args.unmeasured), "--measured", "2", "--out", val, "--json"],
                       cwd=ROOT, env=_env(), capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(r.stderr[-3000:])
    rep = json.loads(r.stdout[r.stdout.index("{"):])
    base, split = interpolation_baseline(full, rep["truth"], args.unmeasured)
    print(f"btf bake accuracy — bumps tile, {args.texels}² texels, {args.sampling}, {args.samples} samples per image "
          f"(bake {wall:.0f} s wall, {cpu:.0f} s CPU); truth: {rep['truth_samples']} samples per image")
    print(f"{'source':<10} {'pairs':<11} {'n':>3} {'mean err median':>16} {'max':>8} {'texel rRMSE med':>16} "
          f"{'ΔE2000 med':>11}")
    for d in rep["summary"]:
        print(f"{d['source']:<10} {d['pairs']:<11} {d['n']:>3} {100 * d['mean_rel_median']:15.2f}% "
              f"{100 * d['mean_rel_max']:7.2f}% {100 * d['texel_rel_rmse_median']:15.2f}% "
              f"{d['delta_e2000_mean_median']:11.2f}")
    print("light interpolation, side by side on the same bake and truth (baseline: plain barycentric weights):")
    for d in base:
        print(f"{d['source']:<24} {d['pairs']:<11} {d['n']:>3} {100 * d['mean_rel_median']:8.2f}% "
              f"{100 * d['mean_rel_max']:7.2f}% {100 * d['texel_rel_rmse_median']:10.2f}% "
              f"{d['delta_e2000_mean_median']:8.2f}")
    print("unmeasured pairs by what is interpolated (spatial-mean error median / max):")
    for d in split:
        print(f"{d['source']:<24} {d['interpolated']:<15} {d['n']:>3} {100 * d['mean_rel_median']:8.2f}% "
              f"{100 * d['mean_rel_max']:7.2f}%")
    print("targets: measured pairs ≤ 3 %, unmeasured median ≤ 5 %, max ≤ 10 % (spatial mean)")
    print(f"plot: {rep['plot']}  ({time.perf_counter() - t0:.0f} s in all)")
    return {"bake_wall_s": wall, "bake_cpu_s": cpu, "summary": rep["summary"], "interpolation": base, "interpolation_by_kind": split,
            "plot": rep["plot"]}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--texels", type=int, default=None)
    p.add_argument("--samples", type=int, default=None)
    p.add_argument("--views", type=int, default=3)
    p.add_argument("--accuracy", action="store_true")
    p.add_argument("--validate-out", default=None, help="--accuracy: keep the validation folder here")
    p.add_argument("--sampling", default="ubo2003", help="--accuracy: the bake's plan (ubo2003, ubo2014, …)")
    p.add_argument("--unmeasured", type=int, default=6, help="--accuracy: unmeasured directions per side")
    p.add_argument("--work", default=None,
                   help="--accuracy: keep the bake here; a rerun with the same folder reuses it (re-validates only)")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    if args.views < 2:
        raise SystemExit("--views must be ≥ 2 (the per-view cost is a slope)")
    with tempfile.TemporaryDirectory(prefix="bench-bake-") as tmp:
        if args.accuracy:
            args.texels = args.texels or 16
            args.samples = args.samples or 8
            out = accuracy(args, tmp)
        else:
            args.texels = args.texels or 32
            args.samples = args.samples or 16
            out = timing(args, tmp)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
