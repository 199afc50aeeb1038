"""Render cost of the node-group BTF paths against a Principled BSDF (same scene, size and run).

    .venv/bin/python benchmarks/bench_render_nodes.py [--size 128] [--samples 16] [--texels 32] [--json OUT]

Rows (scene, timing and Principled builder shared with ``bench_render.py``: sphere +
floor, orbit camera, best of ``repeats`` after a warm-up render, and best of ``rounds``
rounds in which the cases take turns; CPU seconds of the rendering process, so other
load on shared CPUs does not skew the ratios):

* ``native closures`` (Cycles CPU, one sun, and an HDRI world) in both view combinations
  of the group, each vs a ``principled`` reading the same number of image textures:
  ``stochastic`` (one view drawn per sample: 2 view lookups + 1 view × 2 parameter
  atlases = 4 textures) and ``blend`` (3 views blended: 8 textures). Target: ≤ 1.3×.
* ``realtime`` (EEVEE, one sun, the FMF factor images) vs ``principled`` reading the
  factor images (EEVEE): the frame-time ratio.

Every case renders with Cycles' SVM shading system: with OSL on, Cycles' image nodes go
through OIIO (MIP-filtered even when Closest, which breaks the index lookups of the
node groups) and cost differs. Times are wall-clock seconds on this machine's CPUs.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)


def main(argv=None):
    import bench_render as br
    p = br.add_common_args(argparse.ArgumentParser(description=__doc__.split("\n")[0]))
    p.add_argument("--iterations", type=int, default=6, help="closure-fit LM iterations")
    p.add_argument("--rounds", type=int, default=3, help="rounds over all cases (each keeps its best)")
    args = p.parse_args(argv)

    mods, tmp, btf, fdir = br.setup(args, "btf-bench-nodes-", "nodegroups")
    S, ng = mods["scene"], mods["nodegroups"]
    from btf_addon.compress import encode
    from btf_addon.compress.closurefit import write_closure_images
    clo = encode(btf, "closure", iterations=args.iterations)
    cdir = os.path.join(tmp, "closure")
    man = write_closure_images(clo, cdir)
    # the images the closure group fetches: 2 view lookups, then albedo and normal of 1 or 3 views
    lookups = [os.path.join(cdir, man["images"][k]) for k in ("view_lookup_a", "view_lookup_b")]
    atlases = [os.path.join(cdir, man["images"][k]) for k in ("albedo", "normal")]
    cfiles = {"stochastic": lookups + atlases, "blend": lookups + atlases * 3}
    ffiles = br.texture_files(fdir)
    ctx = {"S": S, "tmp": tmp, "size": args.size, "samples": args.samples, "repeats": args.repeats,
           "hdri": br.write_sky(os.path.join(tmp, "sky.exr"))}

    def closures(views):
        return br.svm(lambda c, s: ng.build_closure_material("BTF", cdir, views=views))

    def principled(files):
        return br.svm(lambda c, s: br.principled_material("Principled", files))
    realtime = br.svm(lambda c, s: ng.build_realtime_material("BTF", fdir, 1, s))
    # (case, lighting, builder, engine, baseline case)
    cases = []
    for light in ("sun", "hdri"):
        for views in ("stochastic", "blend"):
            n = len(cfiles[views])
            cases += [(f"closures {views}", light, closures(views), "cycles", f"principled {n} tex"),
                      (f"principled {n} tex", light, principled(cfiles[views]), "cycles", None)]
    if args.eevee:
        cases += [("realtime", "sun", realtime, "eevee", f"principled {len(ffiles)} tex"),
                  (f"principled {len(ffiles)} tex", "sun", principled(ffiles), "eevee", None)]

    print(f"BTF {args.texels}² leather: closure fit {clo.encode_s:.1f} s (rel RMSE "
          f"{clo.info_['fit_rel']:.4f}), FMF {args.components}; sphere + floor, {args.size}² px, "
          f"{args.samples} spp, {os.cpu_count()} CPUs; each Principled reads as many textures as the row it "
          f"is the baseline of")
    rows = [{"case": label, "lighting": light, "engine": engine, "baseline": base or label}
            for label, light, _, engine, base in cases]
    # the cases take turns, round after round, and each keeps its best figures: the machine's
    # load drifts over minutes, and timing one case after the other would charge it to some rows
    for _ in range(args.rounds):
        for row, (label, light, build, engine, base) in zip(rows, cases):
            # CPU seconds of this process (Blender renders in-process): robust to other load on shared CPUs
            for k, v in br.time_case(ctx, build, light, engine).items():
                row[k] = min(row.get(k, float("inf")), v)
    for row in rows:
        # per-sample slopes from the best totals at both sample counts (not the best of the slopes)
        row["cpu_per_sample_s"] = (row["cpu_2x_s"] - row["cpu_s"]) / args.samples
        if "render_2x_s" in row:
            row["render_per_sample_s"] = (row["render_2x_s"] - row["render_s"]) / args.samples
    by = {(r["case"], r["lighting"], r["engine"]): r for r in rows}
    print(f"\n{'case':<21}{'lighting':<9}{'engine':<8}{'CPU s':>8}{'CPU ms/spp':>12}{'wall s':>8}"
          f"{'sync s':>8}{'trace s':>9}{'× principled (CPU)':>20}{'× (per spp)':>13}{'× (trace)':>11}")
    for r in rows:
        b = by[(r["baseline"], r["lighting"], r["engine"])]
        r["ratio_cpu"] = r["cpu_s"] / b["cpu_s"]
        r["ratio_per_sample"] = r["cpu_per_sample_s"] / b["cpu_per_sample_s"] if b["cpu_per_sample_s"] > 0 else None
        # Cycles' path-tracing clock alone (no scene sync): the steadiest per-material figure
        r["ratio_trace"] = r["render_s"] / b["render_s"] if b.get("render_s") else None
        per = f"{r['ratio_per_sample']:.2f}" if r["ratio_per_sample"] is not None else "n/a"
        tr = f"{r['ratio_trace']:.2f}" if r["ratio_trace"] is not None else "n/a"
        sy = f"{r['sync_s']:.2f}" if "sync_s" in r else "–"
        rs = f"{r['render_s']:.2f}" if "render_s" in r else "–"
        print(f"{r['case']:<21}{r['lighting']:<9}{r['engine']:<8}{r['cpu_s']:>8.3f}"
              f"{1000 * r['cpu_per_sample_s']:>12.2f}{r['wall_s']:>8.3f}{sy:>8}{rs:>9}{r['ratio_cpu']:>20.2f}"
              f"{per:>13}{tr:>11}")
    n_blend = len(cfiles["blend"])
    for light in ("sun", "hdri"):
        a, b = by[("closures stochastic", light, "cycles")], by[(f"principled {n_blend} tex", light, "cycles")]
        print(f"closures stochastic vs principled {n_blend} tex, {light}: {a['cpu_s'] / b['cpu_s']:.2f} (CPU), "
              f"{a['render_s'] / b['render_s']:.2f} (trace)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "args": vars(args)}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
