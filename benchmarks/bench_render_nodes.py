"""Render cost of the node-group BTF paths against a Principled BSDF (same scene, size and run).

    .venv/bin/python benchmarks/bench_render_nodes.py [--size 128] [--samples 16] [--texels 32] [--json OUT]

Rows (scene, timing and Principled builder shared with ``bench_render.py``: sphere +
floor, orbit camera, best of ``repeats`` after a warm-up render; CPU seconds of the
rendering process, so other load on shared CPUs does not skew the ratios):

* ``native closures`` (Cycles CPU, one sun, and an HDRI world) vs ``principled`` reading
  the same number of image textures (8: the closure group's 2 view lookups + 3 views ×
  2 parameter atlases). Target: ≤ 1.3×.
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
    args = p.parse_args(argv)

    mods, tmp, btf, fdir = br.setup(args, "btf-bench-nodes-", "nodegroups")
    S, ng = mods["scene"], mods["nodegroups"]
    from btf_addon.compress import encode
    from btf_addon.compress.closurefit import write_closure_images
    clo = encode(btf, "closure", iterations=args.iterations)
    cdir = os.path.join(tmp, "closure")
    man = write_closure_images(clo, cdir)
    # the images the closure group fetches: 2 view lookups, then albedo and normal of 3 views
    cfiles = [os.path.join(cdir, man["images"][k]) for k in ("view_lookup_a", "view_lookup_b")]
    cfiles += [os.path.join(cdir, man["images"][k]) for _ in range(3) for k in ("albedo", "normal")]
    ffiles = br.texture_files(fdir)
    ctx = {"S": S, "tmp": tmp, "size": args.size, "samples": args.samples, "repeats": args.repeats,
           "hdri": br.write_sky(os.path.join(tmp, "sky.exr"))}

    closures = br.svm(lambda c, s: ng.build_closure_material("BTF", cdir))
    principled_c = br.svm(lambda c, s: br.principled_material("Principled", cfiles))
    realtime = br.svm(lambda c, s: ng.build_realtime_material("BTF", fdir, 1, s))
    principled_f = br.svm(lambda c, s: br.principled_material("Principled", ffiles))
    cases = [("native closures", "sun", closures, "cycles"), ("principled", "sun", principled_c, "cycles"),
             ("native closures", "hdri", closures, "cycles"), ("principled", "hdri", principled_c, "cycles")]
    if args.eevee:
        cases += [("realtime", "sun", realtime, "eevee"), ("principled", "sun", principled_f, "eevee")]

    print(f"BTF {args.texels}² leather: closure fit {clo.encode_s:.1f} s (rel RMSE "
          f"{clo.info_['fit_rel_rmse']:.4f}), FMF {args.components}; sphere + floor, {args.size}² px, "
          f"{args.samples} spp, {os.cpu_count()} CPUs; Principled reads {len(cfiles)} textures (Cycles rows) / "
          f"{len(ffiles)} (EEVEE row)")
    rows = []
    for label, light, build, engine in cases:
        t = br.time_case(ctx, build, light, engine)
        # CPU seconds of this process (Blender renders in-process): robust to other load on shared CPUs
        rows.append({"case": label, "lighting": light, "engine": engine, **t})
    base = {(r["lighting"], r["engine"]): r for r in rows if r["case"] == "principled"}
    print(f"\n{'case':<18}{'lighting':<9}{'engine':<8}{'CPU s':>8}{'CPU ms/spp':>12}{'wall s':>8}"
          f"{'sync s':>8}{'trace s':>9}{'× principled (CPU)':>20}{'× (per spp)':>13}{'× (trace)':>11}")
    for r in rows:
        b = base[(r["lighting"], r["engine"])]
        r["ratio_cpu"] = r["cpu_s"] / b["cpu_s"]
        r["ratio_per_sample"] = r["cpu_per_sample_s"] / b["cpu_per_sample_s"] if b["cpu_per_sample_s"] > 0 else None
        # Cycles' path-tracing clock alone (no scene sync): the steadiest per-material figure
        r["ratio_trace"] = r["render_s"] / b["render_s"] if b.get("render_s") else None
        per = f"{r['ratio_per_sample']:.2f}" if r["ratio_per_sample"] is not None else "n/a"
        tr = f"{r['ratio_trace']:.2f}" if r["ratio_trace"] is not None else "n/a"
        sy = f"{r['sync_s']:.2f}" if "sync_s" in r else "–"
        rs = f"{r['render_s']:.2f}" if "render_s" in r else "–"
        print(f"{r['case']:<18}{r['lighting']:<9}{r['engine']:<8}{r['cpu_s']:>8.3f}"
              f"{1000 * r['cpu_per_sample_s']:>12.2f}{r['wall_s']:>8.3f}{sy:>8}{rs:>9}{r['ratio_cpu']:>20.2f}"
              f"{per:>13}{tr:>11}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "args": vars(args)}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
