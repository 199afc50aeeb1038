"""What the EEVEE output costs an OSL material (issue 21 item 6), side by side with the material without it.

    .venv/bin/python benchmarks/bench_engine_outputs.py [--texels 16] [--size 48] [--samples 8] [--json OUT]

Scene: sphere on a floor, the OSL BTF on the sphere (FMF-4 of a simulated leather BTF), a sun and a soft HDRI
world. Rows:

* build seconds of ``build_osl_material`` with the EEVEE output (the exact real-time group and its world
  data) and without it (``eevee=None``, the material before item 6);
* Cycles (OSL, CPU) render seconds of both: the EEVEE output is not on Cycles' output, so it must cost nothing
  there, and the two images must be identical;
* EEVEE: the OSL material's render against the real-time material of the same folder (the same group), which
  must give the same image, and the relative RMSE of both against the numpy reference of the factors (lamp
  and world: ``--light env:… sun:…``).

Best of ``--repeats`` after a warm-up render; wall seconds on this machine (software GL for EEVEE).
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
    p.add_argument("--texels", type=int, default=16)
    p.add_argument("--size", type=int, default=48)
    p.add_argument("--samples", type=int, default=8)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)

    import importlib
    import numpy as np
    import bpy
    from btf_addon.extension import load_extension
    ext = load_extension()
    S = importlib.import_module(f"{ext.__name__}.shaders.scene")
    OM = importlib.import_module(f"{ext.__name__}.shaders.osl_material")
    NG = importlib.import_module(f"{ext.__name__}.shaders.nodegroups")
    from btf_addon.capture import gonio
    from btf_addon.compress import encode, load_methods
    from btf_addon.fileio.imageio import read_exr, write_exr
    from btf_addon.render import envmap
    from btf_addon.render import factor_images as fi
    from btf_addon.render import reference as ref
    from btf_addon.render.cli import parse_camera, parse_light
    from render_helpers import rel_rmse

    load_methods()
    tmp = tempfile.mkdtemp(prefix="btf-bench-engines-")
    fdir = os.path.join(tmp, "fmf")
    fi.write_factor_images(encode(gonio.make_sample("leather", texels=args.texels, seed=3), "fmf", components=4),
                           fdir)
    sky = os.path.join(tmp, "sky.exr")
    write_exr(sky, envmap.synthetic_sky(16, 32, 0.3, (1.0, 0.9, 0.7)))
    cam, sun, size = "orbit:60,-90,2.4", "sun:40,0,3", (args.size, args.size)

    def scene_with(build):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scn = S.reset()
        sph, floor = S.build_scene_objects(scn, "sphere+floor", args.texels, args.texels)
        S.add_camera(scn, parse_camera(cam))
        S.add_light(scn, parse_light(sun))
        S.set_world_env(scn, sky, 1.0)
        t = time.perf_counter()
        mat = build(scn)
        build_s = time.perf_counter() - t
        sph.data.materials.append(mat)
        floor.data.materials.clear()
        return scn, build_s

    def render(scn, engine, tag):
        S.setup_render(scn, engine, args.samples, size)
        scn.cycles.shading_system = True
        scn.cycles.max_bounces = 0
        out = os.path.join(tmp, f"{tag}_{engine}.exr")
        S.render_to(scn, out)
        best = math.inf
        for _ in range(args.repeats):
            t = time.perf_counter()
            S.render_to(scn, out)
            best = min(best, time.perf_counter() - t)
        return read_exr(out)[..., :3], best

    truth = ref.render(fi.load_factor_images(fdir), "sphere+floor", cam, [f"env:{sky}", sun], size=size)
    o, d = ref.camera_rays(parse_camera(cam), size)
    hit, P, _, _ = ref.intersect("sphere+floor", o, d, args.texels, args.texels)
    m = (hit & (np.abs(np.linalg.norm(P, axis=1) - ref.SPHERE_RADIUS) < 1e-6)).reshape(size[1], size[0])
    res = {}
    for tag, build in (("with", lambda s: OM.build_osl_material("BTF", fdir, s)),
                       ("without", lambda s: OM.build_osl_material("BTF", fdir, s, eevee=None)),
                       ("realtime", lambda s: NG.build_realtime_material("BTF", fdir, 4, s))):
        scn, build_s = scene_with(build)
        res[tag] = {"build_s": round(build_s, 2)}
        engines = ("cycles", "eevee") if tag == "with" else ("cycles",) if tag == "without" else ("eevee",)
        for engine in engines:
            img, sec = render(scn, engine, tag)
            res[tag][engine] = {"render_s": round(sec, 3), "img": img,
                                "rel_rmse_sphere": round(float(rel_rmse(img, truth, m)), 4)}
            print(f"{tag:9s} build {build_s:5.2f} s  {engine:6s} render {sec:6.2f} s  sphere vs reference "
                  f"{res[tag][engine]['rel_rmse_sphere']:.4f}", flush=True)
    same_cycles = float(np.abs(res["with"]["cycles"]["img"] - res["without"]["cycles"]["img"]).max())
    same_eevee = float(np.abs(res["with"]["eevee"]["img"] - res["realtime"]["eevee"]["img"]).max())
    print(f"Cycles: OSL material with vs without the EEVEE output, max |difference| {same_cycles:.2e}")
    print(f"EEVEE: OSL material vs the real-time material of the same folder, max |difference| {same_eevee:.2e}")
    if args.json:
        for r in res.values():
            for v in r.values():
                if isinstance(v, dict):
                    v.pop("img", None)
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "rows": res, "cycles_max_diff": same_cycles,
                       "eevee_max_diff": same_eevee}, f, indent=1)
    return res


if __name__ == "__main__":
    main()
