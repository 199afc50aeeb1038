"""The native-closure group's view combinations side by side: error against the closure fit and render cost.

    .venv/bin/python benchmarks/bench_closure_views.py [--model leather|tilted] [--texels 16] [--size 48] \
        [--engines cycles,eevee] [--json OUT]

One closure fit (a simulated leather BTF, ``--texels``²; ``--model tilted``: its closures replaced by
diffuse ones whose normal turns with the view, where the two noise-free modes differ), a smooth sphere filling the frame (orbit camera:
every pixel sees an unmeasured view between 3 measured ones) under one sun. The truth is the closure fit
itself evaluated in numpy with the view interpolation every other decode does, Σ_k w_k·f_k(view k)
(``reference.render(..., closure_views="stochastic")``: ``ClosureFit.eval_points``), on the sphere's pixels
away from its silhouette. Rows, per engine:

* ``blend`` — the 3 views' parameters blended, one closure pair (noise-free);
* ``values`` — the 3 views' closure pairs mixed by their weights through Mix Shader nodes (noise-free;
  Mix Shader is linear in radiance, so this is Σ_k w_k·closures_k exactly); in EEVEE each pair lit on its
  own through Shader to RGB and the colours weighted (``build_closure_group(values_rgb=True)``);
* ``values-mix`` (EEVEE only) — the Mix Shader variant in EEVEE (``values_rgb=False``);
* ``stochastic`` — one view per sample with probability w_k (its expectation is the truth; noise falls
  with the samples), at the low and the high sample count.

Cost: wall seconds of the render call (best of ``--repeats`` after a warm-up render that compiles the
shaders), Cycles CPU with the SVM shading system, EEVEE on this machine's GL (software here).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tests"))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default="leather", choices=("leather", "tilted"),
                   help="leather: the closure fit of a simulated leather BTF; tilted: that fit's closures replaced "
                        "by diffuse ones whose normal tilts a different way in every measured view (where "
                        "blending the parameters departs from blending the values)")
    p.add_argument("--texels", type=int, default=16)
    p.add_argument("--size", type=int, default=48)
    p.add_argument("--iterations", type=int, default=6, help="closure-fit LM iterations")
    p.add_argument("--engines", default="cycles,eevee")
    p.add_argument("--low", type=int, default=4, help="samples of the noise-free modes (and stochastic's low)")
    p.add_argument("--high", type=int, default=64, help="stochastic's high sample count")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--views", default="blend,values,values-mix,stochastic", help="the view combinations to render")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)

    import numpy as np
    import bpy
    from btf_addon.extension import load_extension
    import importlib
    ext = load_extension()
    S = importlib.import_module(f"{ext.__name__}.shaders.scene")
    NG = importlib.import_module(f"{ext.__name__}.shaders.nodegroups")
    from btf_addon.capture import gonio
    from btf_addon.compress import encode, load_methods
    from btf_addon.compress.closurefit import write_closure_images
    from btf_addon.fileio.imageio import read_exr
    from btf_addon.render import reference as ref
    from btf_addon.render.cli import parse_camera, parse_light
    from render_helpers import rel_rmse

    load_methods()
    tmp = tempfile.mkdtemp(prefix="btf-bench-views-")
    btf = gonio.make_sample("leather", texels=args.texels, seed=3)
    t0 = time.perf_counter()
    clo = encode(btf, "closure", iterations=args.iterations, **({"quant": "f32"} if args.model == "tilted" else {}))
    fit_s = time.perf_counter() - t0
    if args.model == "tilted":
        # as tests/test_closure_views.py: ρ = 0.6, k_s = 0, normals 27° off the surface normal, azimuth 3·2π·k/V
        V, T = len(clo.views), clo.n_texels
        az = np.linspace(0, 2 * np.pi, V, endpoint=False) * 3.0
        n = np.stack([0.5 * np.cos(az), 0.5 * np.sin(az), np.ones(V)], 1)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        clo.arrays["albedo"] = np.concatenate([np.full((V, T, 3), 0.6), np.zeros((V, T, 1))], -1).astype(np.float32)
        clo.arrays["normal"] = np.concatenate([np.repeat(n[:, None], T, 1), np.full((V, T, 1), 0.5)],
                                              -1).astype(np.float32)
        clo.__dict__.pop("_pa", None)
    cdir = os.path.join(tmp, "closure")
    write_closure_images(clo, cdir)
    cam, sun, size = "orbit:55,-60,1.9", "sun:35,20,3.14159265", (args.size, args.size)
    truth = ref.render(clo, "sphere", cam, [sun], size=size, closure_views="stochastic")
    params_model = ref.render(clo, "sphere", cam, [sun], size=size, closure_views="blend")
    o, d = ref.camera_rays(parse_camera(cam), size)
    hit, P, _, F = ref.intersect("sphere", o, d, args.texels, args.texels)
    # off the silhouette (mesh vs analytic sphere) and the last 5° before the terminator (facets)
    L = parse_light(sun)
    th, ph = math.radians(L["theta"]), math.radians(L["phi"])
    wl = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
    m = (hit & (np.einsum("ni,ni->n", F[:, 2], -d) > 0.25) & (F[:, 2] @ wl > math.sin(math.radians(5))))
    m = m.reshape(size[1], size[0])
    print(f"closure fit {args.texels}² in {fit_s:.1f} s; {int(m.sum())} sphere pixels; the parameter blend's own "
          f"model departs {rel_rmse(params_model, truth, m):.4f} from the value interpolation (numpy)")

    rows = []
    for engine in args.engines.split(","):
        cases = [(v, spp) for v in args.views.split(",") for spp in
                 ((args.low, args.high) if v == "stochastic" else (args.low,))]
        for views, spp in cases:
            bpy.ops.wm.read_factory_settings(use_empty=True)
            scn = S.reset()
            sph = S.build_sphere(scn)
            S.add_camera(scn, parse_camera(cam))
            S.add_light(scn, parse_light(sun))
            if views == "values-mix" and engine != "eevee":
                continue
            mat = NG.build_closure_material("BTF", cdir, views=views.split("-")[0], values_rgb=views != "values-mix")
            sph.data.materials.append(mat)
            S.setup_render(scn, engine, spp, size)
            if engine == "cycles":
                scn.cycles.shading_system = False
                scn.cycles.max_bounces = 0          # direct light, as the reference
            out = os.path.join(tmp, f"{engine}_{views}_{spp}.exr")
            S.render_to(scn, out)                   # warm-up: compiles the shaders
            best = math.inf
            for _ in range(args.repeats):
                t = time.perf_counter()
                S.render_to(scn, out)
                best = min(best, time.perf_counter() - t)
            img = read_exr(out)[..., :3]
            row = {"engine": engine, "views": views, "samples": spp, "render_s": round(best, 3),
                   "rel_rmse_vs_fit": round(float(rel_rmse(img, truth, m)), 4),
                   "rel_rmse_vs_param_model": round(float(rel_rmse(img, params_model, m)), 4)}
            rows.append(row)
            print(f"{engine:7s} {views:10s} {spp:4d} spp: vs closure fit {row['rel_rmse_vs_fit']:.4f} "
                  f"(vs the parameter-blend model {row['rel_rmse_vs_param_model']:.4f}), render {best:.2f} s",
                  flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "rows": rows}, f, indent=1)
    return rows


if __name__ == "__main__":
    main()
