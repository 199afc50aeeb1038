"""Render cost through a synthesized ID map against the same render without one, for every Blender path.

    .venv/bin/python benchmarks/bench_coverage_render.py [--size 64] [--samples 8] [--texels 32] [--json OUT]

Rows (scene and timing shared with ``bench_render.py``: sphere + floor, orbit camera, one sun, Cycles CPU,
best of ``repeats`` after a warm-up render, best of ``rounds`` rounds in which the cases take turns; CPU
seconds of the rendering process and Cycles' own path-tracing clock):

* ``osl`` (FMF factor images), ``realtime`` (the same images, SVM) and ``closures`` (a closure fit;
  of a sample measured at 15 directions, so the fit takes seconds — the render cost does not depend on
  the direction count beyond the atlas size), each ``plain`` (no map) and through a ``quilt`` map and
  a ``wang`` map (``python -m btf_addon synth``, output 4× the sample per side).

Target (issue 9 §3): a render through the map ≤ 1.3× the same render without it.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)


def main(argv=None):
    import bench_render as br
    p = br.add_common_args(argparse.ArgumentParser(description=__doc__.split("\n")[0]))
    p.set_defaults(size=64, samples=16)
    p.add_argument("--rounds", type=int, default=3, help="rounds over all cases (each keeps its best)")
    p.add_argument("--paths", default="osl,realtime,closures")
    args = p.parse_args(argv)

    mods, tmp, btf, fdir = br.setup(args, "btf-bench-coverage-", "osl_material", "nodegroups")
    S, om, ng = mods["scene"], mods["osl_material"], mods["nodegroups"]
    from btf_addon import gonio
    from btf_addon.btf import write_native
    from btf_addon.compress import encode
    from btf_addon.compress.closurefit import write_closure_images
    from btf_addon.render.coverage_attach import attach_coverage
    from btf_addon.sampling import Sampling
    from btf_addon.synth.cli import run_synth

    n, out = args.texels, 4 * args.texels
    write_native(btf, os.path.join(tmp, "btf"))
    synth = {}
    for method, params in (("quilt", {"patch": max(4, n // 2), "overlap": max(1, n // 8)}),
                           ("wang", {"tile": max(4, n // 2 // 2 * 2)})):
        synth[method] = os.path.join(tmp, f"synth_{method}")
        run_synth(os.path.join(tmp, "btf"), method, out, out, out=synth[method], params=params)
    coarse = Sampling.from_rings([(0, 1, 0), (30, 6, 0), (60, 8, 0)], "coarse")
    clo = encode(gonio.make_sample("leather", texels=n, views=coarse, lights=coarse, seed=0), "closure",
                 iterations=4)
    cdir = os.path.join(tmp, "closure")
    write_closure_images(clo, cdir)
    folders = {("factors", "plain"): fdir, ("closure", "plain"): cdir}
    for method, sdir in synth.items():
        for kind, src in (("factors", fdir), ("closure", cdir)):
            d = os.path.join(tmp, f"{kind}_{method}")
            shutil.copytree(src, d)
            attach_coverage(d, sdir)
            folders[(kind, method)] = d
    ctx = {"S": S, "tmp": tmp, "size": args.size, "samples": args.samples, "repeats": args.repeats}

    def builder(path, cover):
        if path == "osl":
            return lambda c, s: om.build_osl_material("BTF", folders[("factors", cover)], s)
        if path == "realtime":
            return br.svm(lambda c, s: ng.build_realtime_material("BTF", folders[("factors", cover)], 1, s))
        return br.svm(lambda c, s: ng.build_closure_material("BTF", folders[("closure", cover)]))

    paths = [x for x in args.paths.split(",") if x]
    cases = [(path, cover, builder(path, cover)) for path in paths for cover in ("plain", "quilt", "wang")]
    print(f"BTF {n}² leather, FMF {args.components}; ID maps {out}² (quilt, wang); sphere + floor, one sun, "
          f"{args.size}² px, {args.samples} spp, Cycles CPU, {os.cpu_count()} CPUs")
    rows = [{"path": path, "coverage": cover} for path, cover, _ in cases]
    for _ in range(args.rounds):
        for row, (path, cover, build) in zip(rows, cases):
            for k, v in br.time_case(ctx, build, "sun").items():
                row[k] = min(row.get(k, float("inf")), v)
    for r in rows:
        # per-sample slope from the best totals at both sample counts: shading cost without the scene sync
        # (shader compile, image loads), the figure the 1.3× target is about
        r["cpu_per_sample_s"] = (r["cpu_2x_s"] - r["cpu_s"]) / args.samples
    by = {(r["path"], r["coverage"]): r for r in rows}
    print(f"\n{'path':<10}{'coverage':<10}{'CPU s':>8}{'CPU ms/spp':>12}{'trace s':>9}{'× plain (CPU)':>15}"
          f"{'× (per spp)':>13}{'× (trace)':>11}")
    worst = {}
    for r in rows:
        b = by[(r["path"], "plain")]
        r["ratio_cpu"] = r["cpu_s"] / b["cpu_s"]
        r["ratio_per_sample"] = r["cpu_per_sample_s"] / b["cpu_per_sample_s"] if b["cpu_per_sample_s"] > 0 \
            else float("nan")
        r["ratio_trace"] = r["render_s"] / b["render_s"] if b.get("render_s") else float("nan")
        if r["coverage"] != "plain":
            worst[r["path"]] = max(worst.get(r["path"], 0.0), r["ratio_per_sample"])
        print(f"{r['path']:<10}{r['coverage']:<10}{r['cpu_s']:>8.3f}{1000 * r['cpu_per_sample_s']:>12.2f}"
              f"{r['render_s']:>9.3f}{r['ratio_cpu']:>15.2f}{r['ratio_per_sample']:>13.2f}{r['ratio_trace']:>11.2f}")
    print("\nworst ratio through a map (CPU per sample): "
          + ", ".join(f"{k} {v:.2f}" for k, v in worst.items()) + " (target ≤ 1.3)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "args": vars(args)}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
