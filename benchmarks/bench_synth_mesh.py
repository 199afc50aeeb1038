"""Synthesis over meshes (issue 9 §2): per method, time and seam error across chart borders beside tiling.

Two surfaces at the demo's scale (one 64-texel sample per 0.5 m, 7.8125 mm per texel), the 64² simulated
sample (corduroy by default) and its appearance space computed once:

- ``cushion``: the demo's product (``shaders/batch_job.build_cushion``, rebuilt here in numpy: a pillowed
  superellipsoid, 96 × 48 segments, box-projected UVs that tile beyond [0, 1]), its UV islands repacked;
- ``box``: a 0.6 × 0.4 × 0.3 m box (8 × 8 quads a side) with a new xatlas atlas.

    python benchmarks/bench_synth_mesh.py [--kind corduroy] [--methods tile,quilt,pixel,wang]
    python benchmarks/bench_synth_mesh.py --rounded-cube      # issue 22 item 5: before / after, below
    python benchmarks/bench_synth_mesh.py --render docs/img/rounded_cube_corduroy.png   # its picture (bpy)

Both atlases are new UVs, so each chart is turned in UV for ∂P/∂u to follow the direction (world x).
Printed per surface and method: atlas size, charts, coverage, the synthesis time (all charts, one canvas),
the seam energy across chart borders (mean squared appearance step across each 3-D seam edge ÷ the
sample's mean squared neighbour step; 1 = a seam steps like one texel inside the sample) and tiling's over
the same charts, and the time of the atlas itself (xatlas or the repack).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from btf_addon.synth import atlas as A  # noqa: E402
from btf_addon.synth import charts as C  # noqa: E402

TEXEL_MM = 500.0 / 64


def _spow(x, e):
    return np.sign(x) * np.abs(x) ** e


def cushion(half=(0.55, 0.55, 0.2), segments=(96, 48), roundness=0.3, pillow=0.45, uv_tile=0.5):
    """The demo's cushion in numpy (same surface and box projection as ``build_cushion``), triangulated."""
    ns, nr = segments
    a, b, c = half
    th = np.pi * np.arange(nr + 1) / nr
    ps = 2 * np.pi * np.arange(ns + 1) / ns
    st, ct = _spow(np.sin(th), roundness)[:, None], _spow(np.cos(th), roundness)[:, None]
    cx, sy = _spow(np.cos(ps), roundness)[None], _spow(np.sin(ps), roundness)[None]
    r = np.maximum(np.abs(cx), np.abs(sy)) * st
    P = np.stack([a * st * cx, b * st * sy, c * ct * (1 - pillow * r * r)], -1).reshape(-1, 3)
    polys = []
    for k in range(nr):
        for j in range(ns):
            p, q = k * (ns + 1) + j, k * (ns + 1) + j + 1
            r_, s = (k + 1) * (ns + 1) + j + 1, (k + 1) * (ns + 1) + j
            polys.append((p, s, r_) if k == 0 else (p, s, q) if k == nr - 1 else (p, s, r_, q))
    tris, uvs = [], []
    for poly in polys:
        pts = P[list(poly)]
        n = np.zeros(3)
        for i in range(len(poly)):                       # Newell normal of the polygon
            n += np.cross(pts[i], pts[(i + 1) % len(poly)])
        ax = int(np.argmax(np.abs(n)))

        def uv(co):
            x, y, z = co
            if ax == 2:
                u, v = (x, y) if n[2] > 0 else (x, -y)
            elif ax == 0:
                u, v = (y, z) if n[0] > 0 else (-y, z)
            else:
                u, v = (-x, z) if n[1] > 0 else (x, z)
            return u / uv_tile, v / uv_tile
        for k in range(1, len(poly) - 1):
            tri = (poly[0], poly[k], poly[k + 1])
            if np.linalg.norm(np.cross(P[tri[1]] - P[tri[0]], P[tri[2]] - P[tri[0]])) < 1e-12:
                continue                                     # the poles' collapsed fan corners
            tris.append(tri)
            uvs.append([uv(P[i]) for i in tri])
    return A.Mesh(P, np.array(tris), np.array(uvs, dtype=np.float64), "cushion")


def box(sx=0.6, sy=0.4, sz=0.3, n=8):
    P, F = [], []
    s = np.array([sx, sy, sz])
    X, Y, Z = np.eye(3) * s
    o = -s / 2
    for org, u, v in ((o, Y, X), (o + Z, X, Y), (o, X, Z), (o + Y, Z, X), (o, Z, Y), (o + X, Y, Z)):
        base = len(P)
        P += [org + u * i / n + v * j / n for j in range(n + 1) for i in range(n + 1)]
        for j in range(n):
            for i in range(n):
                q = base + j * (n + 1) + i
                F += [(q, q + 1, q + n + 2), (q, q + n + 2, q + n + 1)]
    key, inv = np.unique(np.round(np.array(P), 9), axis=0, return_inverse=True)
    return A.Mesh(key, inv.ravel()[np.array(F)], None, "box")


def add_rounded_cube():
    """The issue's rounded cube as a Blender object in the current scene: a 1 m cube, Bevel 0.1 m × 4 segments
    applied, Smart UV Project (66°, margin 0.02)."""
    import bpy
    bpy.ops.mesh.primitive_cube_add(size=1.0)
    o = bpy.context.active_object
    mod = o.modifiers.new("bevel", "BEVEL")
    mod.width, mod.segments = 0.1, 4
    bpy.ops.object.modifier_apply(modifier="bevel")
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="SELECT")
    bpy.ops.uv.smart_project(angle_limit=np.radians(66.0), island_margin=0.02)
    bpy.ops.object.mode_set(mode="OBJECT")
    return o


def blender_rounded_cube(path):
    """The issue's rounded cube made by Blender itself (bpy from PyPI): a 1 m cube, Bevel 0.1 m × 4 segments
    applied, Smart UV Project (66°, margin 0.02), triangulated; cached as an .npz at ``path``."""
    if not os.path.isfile(path):
        import bpy
        bpy.ops.wm.read_factory_settings(use_empty=True)
        me = add_rounded_cube().data
        me.calc_loop_triangles()
        nt = len(me.loop_triangles)
        v, lp = np.empty(nt * 3, dtype=np.int64), np.empty(nt * 3, dtype=np.int64)
        me.loop_triangles.foreach_get("vertices", v)
        me.loop_triangles.foreach_get("loops", lp)
        co = np.empty(len(me.vertices) * 3)
        me.vertices.foreach_get("co", co)
        uv = np.empty(len(me.loops) * 2)
        me.uv_layers.active.data.foreach_get("uv", uv)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        np.savez(path, P=co.reshape(-1, 3), F=v.reshape(-1, 3), UV=uv.reshape(-1, 2)[lp].reshape(-1, 3, 2))
    d = np.load(path)
    return A.Mesh(d["P"], d["F"], d["UV"], "Blender rounded cube (bevel 0.1 × 4, Smart UV)")


def _border_table(name, mesh, FD):
    """Per chart border of the rounded cube: the sample x axis's jump (degrees, length-weighted mean over the
    border's edges) before (each chart's u axis) and with the smooth field, the sides named by normal."""
    W = H = 256
    cof = A.charts_of(mesh)
    n = int(cof.max()) + 1
    _, _, nrm = C.face_frames(mesh)
    side = {}
    for c in range(n):
        v = nrm[cof == c].mean(axis=0)
        k = int(np.argmax(np.abs(v)))
        side[c] = ("+" if v[k] > 0 else "-") + "xyz"[k]
    names = {"+z": "top", "-z": "bottom", "-y": "front", "+y": "back", "+x": "right", "-x": "left"}
    rows = {}
    cases = (("none, before", None, None), ("none, after", None, "smooth"),
             ("world x, before", (1.0, 0.0, 0.0), None), ("world x, after", (1.0, 0.0, 0.0), "smooth"))
    for case, direction, field in cases:
        if field is None:
            a, _ = C.chart_angles(mesh, cof, n, W, H, direction)
        else:
            a, _ = FD.chart_field(mesh, cof, n, W, H, direction, field)
        pe = FD.border_jumps(mesh, cof, W, H, a)["per_edge"]
        for pair in np.unique(np.sort(pe["charts"], 1), axis=0):
            sel = (np.sort(pe["charts"], 1) == pair).all(1)
            j = float(np.average(np.abs(pe["jump_deg"][sel]), weights=pe["length"][sel]))
            rows.setdefault(tuple(sorted((names[side[pair[0]]], names[side[pair[1]]]))), {})[case] = j
    print(f"{name}: the sample x axis's jump across each border (before: each chart alone; after: the field)")
    print("  " + " " * 14 + "".join(f"{c[0]:>17}" for c in cases))
    for (x, y), d in sorted(rows.items()):
        print(f"  {x + '–' + y:<14}" + "".join(f"{d[c[0]]:>16.1f}°" for c in cases))


def rounded_cube_main(args):
    """Issue 22 item 5 on the rounded cube, corduroy 32² over a 256² atlas of its own (Smart UV) UVs:
    before (each chart alone, charts apart: the code before issue 22) and after (the smooth direction
    field, and the unfolded canvas for the synthesis methods) — seam energy, tiling through the same
    layout, plain tiling over the UVs, and the sample's x axis's angle jump across chart borders."""
    from btf_addon.capture import gonio
    from btf_addon.synth import appearance_space
    from btf_addon.synth import field as FD
    from btf_addon.synth import shapes
    src = gonio.cached_sample(args.kind, 32)
    E, _ = appearance_space(src)
    meshes = [("numpy", shapes.rounded_box())]
    try:
        cache = os.path.join(gonio.cache_dir(), "bench", "rounded_cube_smart_uv.npz")
        meshes.insert(0, ("blender", blender_rounded_cube(cache)))
    except ImportError:
        print("(no bpy: the Blender-made cube is left out)")
    print(f"rounded cube, {args.kind} 32², atlas 256² over its own UVs; load average {os.getloadavg()[0]:.1f}")
    print(f"{'mesh':<8}{'direction':<11}{'case':<8}{'method':<7}{'seam (seeds)':>12}{'tile':>7}{'plain':>7}"
          f"{'jump°':>8}{'line°':>7}{'>10°':>6}{'joins':>6}{'s':>6}")
    for name, mesh in meshes:
        _border_table(name, mesh, FD)
    for name, mesh in meshes:
        for direction in (None, (1.0, 0.0, 0.0)):
            m, (W, H), info = C.prepare_atlas(mesh, size=(256, 256), direction=direction)
            plain = np.stack(np.meshgrid(np.arange(W) % src.width, np.arange(H) % src.height), -1).astype(np.int32)
            for case, field in (("before", None), ("after", "smooth")):
                base = C.synthesize_atlas(E, m, W, H, method="tile", direction=direction, field=field)
                cof = base["chart_of_face"]
                t_seam = C.seam_report(E, m, cof, base["idmap"])["energy"]
                p_seam = C.seam_report(E, m, cof, plain)["energy"]
                for method in [x for x in args.methods.split(",") if x != "tile"]:
                    seams, dt = [], 0.0
                    for seed in range(args.seeds):          # the method's seam energy moves with its seed
                        t0 = time.perf_counter()
                        r = C.synthesize_atlas(E, m, W, H, method=method, direction=direction, field=field,
                                               layout="separate" if case == "before" else "unfold",
                                               raster=base["raster"], seed=seed)
                        dt += (time.perf_counter() - t0) / args.seeds
                        seams.append(C.seam_report(E, m, cof, r["idmap"])["energy"])
                    j = FD.border_jumps(m, cof, W, H, r["uv_angles"])
                    d = "none" if direction is None else "world x"
                    seam = f"{np.mean(seams):.3f}±{np.std(seams):.2f}"
                    print(f"{name:<8}{d:<11}{case:<8}{method:<7}{seam:>12}{t_seam:>7.3f}{p_seam:>7.3f}"
                          f"{j['mean_deg']:>8.1f}{j['line_mean_deg']:>7.1f}{j['over_10deg']:>6.0%}"
                          f"{len(r['joins']):>6}{dt:>6.2f}", flush=True)


def render_main(args):
    """docs/img/rounded_cube_corduroy.png: the Blender rounded cube (1 m, bevel 0.1 m × 4, Smart UV), corduroy
    32² at 13.33 mm per texel, Cycles (real-time group, SVM), 16 spp, 256 × 192 per panel: the sample tiled
    over the UVs at its physical scale (``btf.physical_scale``'s work), the coverage synthesis as it was
    before issue 22 (each chart alone, charts apart: ``--field chart --layout separate``), and
    ``synthesize_coverage`` with its defaults now."""
    import importlib
    import json
    from btf_addon.extension import load_extension
    load_extension()
    import bpy
    from btf_addon.capture import gonio
    from btf_addon.fileio.imageio import read_exr, write_png
    from btf_addon.render.specs import parse_camera, parse_light
    S = importlib.import_module("btf_material.shaders.scene")
    M = importlib.import_module("btf_material.shaders.materials")
    SJ = importlib.import_module("btf_material.shaders.synth_job")
    US = importlib.import_module("btf_material.shaders.uv_scale")
    gonio.cached_sample(args.kind, 32)
    source = os.path.join(gonio.cache_dir(), "samples", f"{args.kind}-32-ubo2003-s0-uint8-g{gonio.GEN_VERSION}")
    texel_mm, imgs, figs = 13.33, [], {}
    for case in ("plain", "before", "after"):
        scene = S.reset()
        o = add_rounded_cube()
        S.add_light(scene, parse_light("sun:45,300,3"))
        S.add_light(scene, parse_light("sun:60,200,1.5"))
        S.add_camera(scene, parse_camera("orbit:58,-62,3.17"))
        mat = M.apply_btf_material([o], "realtime", source, scene, name="BTF", max_lights=2)
        mat["btf_texel_mm"] = texel_mm
        if case == "plain":
            ((_, rep),) = US.apply_physical_scale([o], scene)
            figs[case] = {"uv_repeat": rep}
        else:
            (plan,) = SJ.prepare_all([o], scene, method="quilt", texel_mm=texel_mm)
            if case == "before":
                plan.job.argv += ["--field", "chart", "--layout", "separate"]
            job = plan.job.start()
            while job.running():
                time.sleep(0.1)
            job.wait()
            job.result()
            r = plan.finish()[3]
            figs[case] = {"seam": r["seams"]["energy"], "tile_seam": r["tile_seams"]["energy"],
                          "plain_tile_seam": r["plain_tile_seams"]["energy"],
                          "jump_deg": r["direction_jumps"]["mean_deg"], "joins": len(r["joins"])}
        S.setup_render(scene, "cycles", 16, (256, 192))
        scene.cycles.shading_system = False
        exr = os.path.join(os.path.dirname(os.path.abspath(args.render)), f"_{case}.exr")
        S.render_to(scene, exr)
        imgs.append(read_exr(exr)[..., :3])
        os.remove(exr)
    gap = np.ones((imgs[0].shape[0], 4, 3), np.float32)
    img = np.concatenate([imgs[0], gap, imgs[1], gap, imgs[2]], axis=1)
    write_png(args.render, np.clip(img / float(np.percentile(img, 99.5)), 0, 1) ** (1 / 2.2))
    print(json.dumps(figs, indent=1))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--kind", default="corduroy")
    ap.add_argument("--methods", default="tile,quilt,pixel,wang")
    ap.add_argument("--direction", type=float, nargs=3, default=(1.0, 0.0, 0.0))
    ap.add_argument("--seeds", type=int, default=3, help="--rounded-cube: seeds per method (mean ± std)")
    ap.add_argument("--rounded-cube", action="store_true", dest="rounded_cube",
                    help="issue 22 item 5: the rounded cube before/after the direction field and unfolded canvas")
    ap.add_argument("--render", default=None, metavar="PNG",
                    help="issue 22 item 5: render the rounded cube plain / before / after (bpy, Cycles)")
    args = ap.parse_args()
    if args.render:
        return render_main(args)
    if args.rounded_cube:
        return rounded_cube_main(args)
    from btf_addon.capture import gonio
    from btf_addon.synth import appearance_space
    src = gonio.cached_sample(args.kind, 64)
    t0 = time.perf_counter()
    E, _ = appearance_space(src)
    print(f"appearance space of {args.kind} 64²: {time.perf_counter() - t0:.1f} s; {TEXEL_MM:.4f} mm per texel, "
          f"direction {tuple(args.direction)}; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"{'surface':<9}{'atlas':>10}{'atlas s':>9}{'charts':>8}{'cover':>7}  {'method':<7}{'synth s':>9}"
          f"{'seam':>8}{'tiling':>8}")
    for name, mesh in (("cushion", cushion()), ("box", box())):
        t0 = time.perf_counter()
        m, (W, H), info = C.prepare_atlas(mesh, texel_mm=TEXEL_MM, direction=args.direction)
        t_atlas = time.perf_counter() - t0
        raster = None
        tile_seam = None
        for method in ["tile"] + [x for x in args.methods.split(",") if x != "tile"]:
            t0 = time.perf_counter()
            r = C.synthesize_atlas(E, m, W, H, method=method, direction=args.direction, raster=raster)
            dt = time.perf_counter() - t0
            raster = r["raster"]
            seam = C.seam_report(E, m, r["chart_of_face"], r["idmap"])["energy"]
            if method == "tile":
                tile_seam = seam
            if method in args.methods.split(","):
                print(f"{name:<9}{f'{W}×{H}':>10}{t_atlas:>9.2f}{len(r['charts']):>8}{r['inside'].mean():>7.0%}  "
                      f"{method:<7}{dt:>9.2f}{seam:>8.2f}{tile_seam:>8.2f}", flush=True)
        print(f"  ({info['generator']}, {info['texels_per_mm']:.4f} texels/mm)")


if __name__ == "__main__":
    main()
