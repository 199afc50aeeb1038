"""World light in the real-time group (issue 21): accuracy per world and engine, cost, world-data size.

    .venv/bin/python benchmarks/bench_world.py [--size 48] [--texels 8] [--kind leather] [--sheet PNG]
                                              [--cost-size 64] [--no-eevee] [--json OUT] [--shadows]
                                              [--sky-visibility ao|traced|diffuse-all|split]

Accuracy: the sphere+floor scene (``btf_addon.render.reference`` conventions), an FMF-4 of a simulated
BTF, the real-time group with the scene's world (``shaders.world_light``: suns + SH remainder chosen from
the measured error), rendered by Cycles (SVM, 16 spp, direct light only) and EEVEE (4 TAA samples) against
the numpy reference of the same factor images, for: an HDRI with a small bright sun, a soft HDRI, a uniform
world, and a sun lamp + the soft HDRI. Relative RMSE over the surface pixels (background excluded), over those
where Blender's meshes meet the same object as the reference's analytic scene ("same coverage", ``mesh_kinds``),
and over the interior pixels (whose 3×3 neighbourhood is one surface: no silhouette, where mesh and analytic
sphere differ in coverage) and the "free" ones among them (< 3 % of the hemisphere occluded: where the
group's scalar AO is exact). ``--sky-visibility``: how Cycles' shadowed column occludes the SH part
(``nodegroups.realtime.SKY_VISIBILITY``; docs/world-light.md, "Occlusion of the SH part"). ``--sheet``: a PNG contact sheet (reference | Cycles | EEVEE per world).

Cost (Cycles CPU seconds of the process per sample, the slope between 8 and 32 spp or ``--cost-spp A,B``, the median of
``--cost-repeats`` runs, ``--cost-size`` px): the group lit by
the HDRI (its suns + transfer + AO) vs the same group lit by one sun lamp vs a Principled BSDF reading 4
image textures under the same HDRI, and the group with *Apply*'s 4 lamp slots, all off (their fetches are left out).
``--eevee-cost A,B``: the same cases' EEVEE frame time (``eevee_cost``). Size: the world data of one material (the group node's values) and the
transfer texture, and the time to reduce a 4096 × 2048 HDRI (a 16k map is reduced the same way, strip by
strip).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
COST_SPP = (8, 32)       # the cost is the slope between these (scene sync and shader compile cancel out)
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)


def worlds(tmp):
    import numpy as np
    from btf_addon.fileio.imageio import write_exr
    from btf_addon.render import envmap
    out = {}
    maps = {"HDRI small sun": envmap.synthetic_sky(32, 64, 0.002, (60.0, 55.0, 45.0)),
            "soft HDRI": envmap.synthetic_sky(32, 64, 0.3, (1.0, 0.9, 0.7)),
            "uniform": np.full((32, 64, 3), 0.5, np.float32)}
    for name, env in maps.items():
        p = os.path.join(tmp, name.replace(" ", "_") + ".exr")
        write_exr(p, env)
        out[name] = (p, ())
    out["sun lamp + soft HDRI"] = (out["soft HDRI"][0], ("sun:40,0,3.0",))
    return out


def engine_list(args):
    """(engine, lamp shadows) per column: Cycles, with ``--shadows`` Cycles with lamp shadows, EEVEE (and with
    ``--shadows`` EEVEE with its lamp visibility)."""
    plain = not (args.shadows and getattr(args, "only_shadows", False))
    return ([("cycles", False)] if plain else []) + ([("cycles", True)] if args.shadows else []) + \
        ([] if args.no_eevee else ([("eevee", False)] if plain else []) + ([("eevee", True)] if args.shadows else []))


def accuracy_worlds(args, tmp):
    """``worlds`` plus, with ``--shadows``, a sun lamp alone (no world: path None) and an HDRI with a bright sun."""
    out = worlds(tmp)
    if args.shadows:
        out["sun lamp alone"] = (None, ("sun:40,0,3.0",))
        # a sun that outshines the sky (≈ 55 % of the floor's irradiance; tests/test_realtime_shadows.py's world),
        # whose shadow the world-sun toons must cast
        from btf_addon.fileio.imageio import write_exr
        from btf_addon.render import envmap
        p = os.path.join(tmp, "HDRI_bright_sun.exr")
        write_exr(p, envmap.synthetic_sky(64, 128, 0.0005, (600.0, 550.0, 450.0)))
        out["HDRI bright sun"] = (p, ())
    return out


def build(mods, fdir, texels, cam, world_path, lights, uniform=None, views="blend", lamp_shadows=False, max_lights=None):
    import bpy
    from btf_addon.render.cli import parse_camera, parse_light
    S, NG = mods["scene"], mods["nodegroups"]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scn = S.reset()
    objs = S.build_scene_objects(scn, "sphere+floor", texels, texels)
    S.add_camera(scn, parse_camera(cam))
    for spec in lights:
        S.add_light(scn, parse_light(spec))
    if uniform is not None:
        w = bpy.data.worlds.new("Uniform")
        bg = next(n for n in w.node_tree.nodes if n.bl_idname == "ShaderNodeBackground")
        bg.inputs["Color"].default_value = (*uniform, 1.0)
        scn.world = w
    elif world_path is not None:
        S.set_world_env(scn, world_path)
    t0 = time.perf_counter()
    mat = NG.build_realtime_material("BTF", fdir, max(1, len(lights)) if max_lights is None else max_lights, scn,
                                     transfer_views=views,
                                     lamp_shadows=lamp_shadows)
    t_build = time.perf_counter() - t0
    for o in objs:
        o.data.materials.clear()
        o.data.materials.append(mat)
    return scn, mat, t_build


def render(mods, scn, engine, samples, size, path, aa=False):
    """``aa``: antialiased — Cycles' box filter of one pixel (its samples spread evenly over the pixel) and EEVEE's
    filter of 1 pixel, for a comparison against the box-filtered reference (``--aa``); else point samples (a
    0.01-pixel filter, ``setup_render``)."""
    from btf_addon.fileio.imageio import read_exr
    S = mods["scene"]
    S.setup_render(scn, engine, samples, (size, size))
    if aa and engine == "cycles":
        scn.cycles.pixel_filter_type = "BOX"
        scn.cycles.filter_width = 1.0
    elif aa:
        scn.render.filter_size = 1.0
    if engine == "cycles":
        scn.cycles.shading_system = False
        scn.cycles.max_bounces = 0
    t0 = time.process_time()
    S.render_to(scn, path)
    return read_exr(path)[..., :3], time.process_time() - t0


def cost_split(args, mods, tmp, fdir, cam):
    """Where the HDRI group's time goes: the split forced (``worldlight.split_world``: suns above the brightest 1 %
    of the sphere, SH remainder of the order), no lamp slot, each of the group's two Cycles outputs (the material's
    Cycles output relinked), per transfer-view mode; the slope of process CPU time per sample."""
    import math
    from btf_addon.fileio.imageio import read_exr
    from btf_addon.render import worldlight as W
    path = worlds(tmp)[args.cost_world][0]
    env = read_exr(path)[..., :3].astype(np.float64)
    work = W.reduce_equirect(env, W.WORK_ROWS)
    spps = tuple(int(x) for x in args.cost_spp.split(","))
    S, NG = mods["scene"], mods["nodegroups"]
    out = {}
    for output in ("Emission", "Shadowed"):
        for order, suns in ((0, 0), (3, 0), (3, 4)):
            for views in (("blend",) if order == 0 else ("blend", "stochastic")):
                wl = W.split_world(work, suns, order, W.threshold_for_fraction(work, 0.01) if suns else math.inf)
                slopes = []
                for _ in range(max(1, args.cost_repeats)):
                    scn, mat, _ = build(mods, fdir, args.texels, cam, path, ())
                    mat = NG.build_realtime_material("BTF split", fdir, 1, scn, world=wl, lamp_shadows=True,
                                                     light_kinds=[], transfer_views=views)
                    mo = next(n for n in mat.node_tree.nodes
                              if n.bl_idname == "ShaderNodeOutputMaterial" and n.target == "CYCLES")
                    grp = mo.inputs["Surface"].links[0].from_node
                    mat.node_tree.links.new(grp.outputs[output], mo.inputs["Surface"])
                    for o in scn.objects:
                        if o.type == "MESH":
                            o.data.materials.clear()
                            o.data.materials.append(mat)
                    per = [render(mods, scn, "cycles", spp, args.cost_size, os.path.join(tmp, "split.exr"))[1]
                           for spp in spps]
                    slopes.append((per[1] - per[0]) / (spps[1] - spps[0]))
                key = f"{output}, {suns} suns + SH {order}, {views}"
                out[key] = float(np.median(slopes))
                print(f"cost split {key:40s}: {out[key]:.4f} CPU s/sample (median of {len(slopes)}: "
                      f"{', '.join(f'{x:.4f}' for x in slopes)}; {args.cost_size}², {spps[0]} → {spps[1]} spp)",
                      flush=True)
    print(f"load {os.getloadavg()[0]:.1f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"cost_split": out}, f, indent=1)
    return out


def eevee_cost(mods, scene_for, args, tmp):
    """EEVEE's frame time per case of the Cycles cost rows: each TAA sample renders the frame once, so the slope of
    the render time between A and B samples is the time of one frame; a 1-sample render first compiles the scene's
    shaders (EEVEE keeps them), so the slope holds no compilation. Wall and process CPU seconds (headless, EEVEE
    runs on Mesa's software GL here: its CPU threads are this process's)."""
    a, b = (int(x) for x in args.eevee_cost.split(","))
    out = {}
    cases = ("group + HDRI", "group + one sun", "principled 4 tex + HDRI") + \
        (("group + one sun, lamp shadows", "group + HDRI, sun shadows") if args.shadows else ())
    for case in cases:
        walls, cpus = [], []
        for _ in range(max(1, args.cost_repeats)):
            scn = scene_for(case)
            path = os.path.join(tmp, "eevee_cost.exr")
            render(mods, scn, "eevee", 1, args.cost_size, path)
            got = []
            for spp in (a, b):
                w0 = time.perf_counter()
                cpu = render(mods, scn, "eevee", spp, args.cost_size, path)[1]
                got.append((time.perf_counter() - w0, cpu))
            walls.append((got[1][0] - got[0][0]) / (b - a))
            cpus.append((got[1][1] - got[0][1]) / (b - a))
            print(f"eevee cost {case:26s}: {1000 * walls[-1]:.1f} ms wall / {1000 * cpus[-1]:.1f} ms CPU per frame "
                  f"({args.cost_size}², {a} → {b} samples: {got[0][0]:.2f} → {got[1][0]:.2f} s wall)", flush=True)
        out[case] = {"wall_s": float(np.median(walls)), "cpu_s": float(np.median(cpus))}
    w = {k: v["wall_s"] for k, v in out.items()}
    print(f"eevee cost ratios (wall): HDRI/one sun {w['group + HDRI'] / w['group + one sun']:.2f}× (target ≤ 1.5), "
          f"HDRI group/Principled {w['group + HDRI'] / w['principled 4 tex + HDRI']:.2f}× (target ≤ 1.0); "
          f"load {os.getloadavg()[0]:.1f}")
    if args.shadows:
        print(f"eevee cost ratios (wall), shadowed outputs: HDRI/one sun "
              f"{w['group + HDRI, sun shadows'] / w['group + one sun, lamp shadows']:.2f}×, HDRI group/Principled "
              f"{w['group + HDRI, sun shadows'] / w['principled 4 tex + HDRI']:.2f}×")
    return out


def masks(cam, size, texels):
    import numpy as np
    from btf_addon.render import reference as ref
    from btf_addon.render.cli import parse_camera
    o, d = ref.camera_rays(parse_camera(cam), (size, size))
    hit, P, uv, F = ref.intersect("sphere+floor", o, d, texels, texels)
    sphere = hit & (np.abs(np.linalg.norm(P, axis=1) - ref.SPHERE_RADIUS) < 1e-6)
    occl = np.ones(len(hit))
    occl[hit] = ref.occluded_fraction("sphere+floor", P[hit], F[hit, 2])
    kind = np.where(sphere, 1, np.where(hit, 2, 0)).reshape(size, size)
    same = kind > 0
    pad = np.pad(kind, 1, mode="edge")
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            same &= pad[1 + dy:1 + dy + size, 1 + dx:1 + dx + size] == kind
    return hit.reshape(size, size), same, same & (occl.reshape(size, size) < 0.03), kind


def probe_orders(args, tmp, lf):
    """The error probe (``worldlight.ErrorProbe``, the chooser's measure) of splits forced to SH orders 1–4, with 0
    suns and with 4 suns of the brightest 1 % of the sphere, for the accuracy part's HDRIs."""
    from btf_addon.render import worldlight as W
    from btf_addon.render.reference import PointEvaluator
    from btf_addon.fileio.imageio import read_exr
    ev = PointEvaluator(lf)
    maps = {name: path for name, (path, lights) in accuracy_worlds(argparse.Namespace(shadows=True), tmp).items()
            if path is not None and not lights and name != "uniform"}
    print(f"probe error per SH order of the remainder ({args.kind} FMF-{args.components} {args.texels}²):")
    for name, path in maps.items():
        env, _ = W.sanitize_env(read_exr(path)[..., :3], name)
        work = W.reduce_equirect(env, W.WORK_ROWS)
        probe = W.ErrorProbe(ev, work)
        for k, frac in ((0, None), (4, 0.01)):
            T = math.inf if frac is None else W.threshold_for_fraction(work, frac)
            errs = [probe.error(W.split_world(work, k, order, T, cones=False)) for order in (1, 2, 3, 4)]
            print(f"  {name:16s} {k} suns: " + "  ".join(f"SH{o} {e:.4f}" for o, e in zip((1, 2, 3, 4), errs)),
                  flush=True)


def occlusion_lobes(args, tmp, lf, cam, n_dirs=1024):
    """The occluded world response of the sphere on a floor (``args.size``² pixels, ``n_dirs`` Fibonacci directions
    traced against the analytic scene, the BTF decoded per direction and pixel, colour-averaged) against the
    unoccluded response × the visible share of one lobe's world light — what a traced closure of that lobe gives
    (Cycles' Diffuse about N or about the BTF's bent normal B, a cone or a cosine power about B whose mean cosine
    matches the pixel's response lobe). Relative RMSE over the surface, per world: the best any one lobe does."""
    from btf_addon.data.metrics import relative_rmse
    from btf_addon.fileio.imageio import read_exr
    from btf_addon.render import envmap, reference as ref, worldlight as W
    from btf_addon.render.cli import parse_camera
    o, d = ref.camera_rays(parse_camera(cam), (args.size, args.size))
    hit, P, uv, F = ref.intersect("sphere+floor", o, d, args.texels, args.texels)
    P, uv, F = P[hit], uv[hit], F[hit]
    vloc = np.einsum("nij,nj->ni", F, -d[hit])
    dirs = W.fibonacci_sphere(n_dirs)
    iv, wv = lf.views.interp_weights(vloc)
    Bl = np.einsum("na,nab->nb", wv, W.bent_normals(lf)[iv])
    Bl /= np.linalg.norm(Bl, axis=1, keepdims=True)
    soft = worlds(tmp)["soft HDRI"][0]
    sky = envmap.lookup(read_exr(soft)[..., :3], dirs, "closest").mean(-1)
    radiance = {"uniform": np.ones(len(dirs)), "soft HDRI": sky}
    print(f"occlusion by one lobe, sphere+floor {args.size}², {n_dirs} directions, {args.kind} FMF-{args.components} "
          f"{args.texels}² (relative RMSE of the occluded response):")
    for wname, Lw in radiance.items():
        res = {}
        for s in range(0, len(P), 64):
            sl = slice(s, min(len(P), s + 64))
            m = sl.stop - sl.start
            wl = np.einsum("nij,kj->nki", F[sl], dirs)
            up = wl[..., 2] > 0
            # from just above the surface, every direction, to infinity
            vis = np.stack([~ref.scene_occluded("sphere+floor", np.broadcast_to(P[sl][j] + 1e-6 * F[sl][j, 2], dirs.shape),
                                                dirs, np.full(len(dirs), np.inf)) for j in range(m)])
            rho = np.zeros(m * len(dirs))
            upf = up.ravel()
            rho[upf] = lf.decode_points(np.repeat(vloc[sl], len(dirs), axis=0)[upf], wl.reshape(-1, 3)[upf],
                                        np.repeat(uv[sl], len(dirs), axis=0)[upf])[:, :3].mean(1)
            rho = rho.reshape(m, len(dirs)) * up * Lw
            U = rho.sum(1)
            cB = np.einsum("mki,mi->mk", wl, Bl[sl])
            mlen = np.linalg.norm(np.einsum("mk,mki->mi", rho, wl), axis=1) / np.maximum(U, 1e-12)
            p = np.clip((2 * mlen - 1) / np.maximum(1 - mlen, 1e-3), 0, 200)
            lobes = {"truth (the BTF's own lobe)": rho, "Diffuse about N": np.maximum(wl[..., 2], 0),
                     "Diffuse about B (the group)": np.maximum(cB, 0) * up,
                     "cone about B, mean cosine matched": (cB >= np.clip(2 * mlen - 1, -0.99, 0.999)[:, None]) * up,
                     "cosine power about B, mean matched": np.maximum(cB, 0) ** p[:, None] * up,
                     "no occlusion": None}
            for k, lobe in lobes.items():
                v = np.ones(m) if lobe is None else \
                    (lobe * Lw * vis).sum(1) / np.maximum((lobe * Lw).sum(1), 1e-12)
                res.setdefault(k, []).append(U * v)
        truth = np.concatenate(res.pop("truth (the BTF's own lobe)"))
        for k, v in res.items():
            print(f"  {wname:10s} {k:38s} {relative_rmse(truth, np.concatenate(v)):.4f}", flush=True)


def mesh_kinds(mods, cam, size, texels):
    """``(size, size)`` what each pixel centre of Blender's scene meets: 0 nothing, 1 the sphere, 2 the floor. Cycles
    renders the scene's own meshes once (1 spp, a flat emission per object; ``setup_render``'s 0.01-pixel filter,
    as the accuracy renders). The mesh sphere (96 × 48 faces) lies inside the analytic one by up to 0.27 mm, so at
    this camera a few pixel centres on the reference's silhouette miss it and show the world behind: pixels that
    measure tessellation, not the group (``same``, in ``main``)."""
    import bpy
    from btf_addon.fileio.imageio import read_exr
    from btf_addon.render.cli import parse_camera
    S = mods["scene"]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scn = S.reset()
    objs = S.build_scene_objects(scn, "sphere+floor", texels, texels)
    S.add_camera(scn, parse_camera(cam))
    for o, rgb in zip(objs, ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0))):
        m = bpy.data.materials.new(f"kind {o.name}")
        nt = m.node_tree
        nt.nodes.clear()
        em = nt.nodes.new("ShaderNodeEmission")
        em.inputs["Color"].default_value = (*rgb, 1.0)
        out = nt.nodes.new("ShaderNodeOutputMaterial")
        nt.links.new(em.outputs[0], out.inputs["Surface"])
        o.data.materials.clear()
        o.data.materials.append(m)
    S.setup_render(scn, "cycles", 1, (size, size))
    scn.world = None
    scn.cycles.shading_system = False
    path = os.path.join(tempfile.mkdtemp(prefix="btf-bench-kinds-"), "kinds.exr")
    S.render_to(scn, path)
    img = read_exr(path)
    return np.where(img[..., 0] > 0.5, 1, np.where(img[..., 1] > 0.5, 2, 0))


def sheet(rows, path, labels):
    """rows: [(name, [images])] -> a PNG (sRGB, exposure-normalised per row by the reference's 99th percentile)."""
    import cv2
    import numpy as np
    from btf_addon.fileio.imageio import linear_to_srgb
    tiles = []
    for name, imgs in rows:
        scale = 1.0 / max(1e-6, float(np.percentile(imgs[0], 99)))
        row = [np.clip(linear_to_srgb(np.clip(im * scale, 0, 1)), 0, 1) for im in imgs]
        tiles.append((name, row))
    th, tw = tiles[0][1][0].shape[:2]
    z = 2
    lab_w, lab_h = 150, 16
    H = lab_h + len(tiles) * (th * z + 4)
    Wd = lab_w + len(labels) * (tw * z + 4)
    out = np.full((H, Wd, 3), 30, np.uint8)
    for j, lab in enumerate(labels):
        cv2.putText(out, lab, (lab_w + j * (tw * z + 4) + 2, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (230, 230, 230), 1)
    for i, (name, row) in enumerate(tiles):
        y = lab_h + i * (th * z + 4)
        cv2.putText(out, name, (4, y + th * z // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (230, 230, 230), 1)
        for j, im in enumerate(row):
            big = cv2.resize((im * 255).round().astype(np.uint8)[..., ::-1], (tw * z, th * z),
                             interpolation=cv2.INTER_NEAREST)
            out[y:y + th * z, lab_w + j * (tw * z + 4):lab_w + j * (tw * z + 4) + tw * z] = big
    cv2.imwrite(path, out, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return os.path.getsize(path)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", type=int, default=48)
    p.add_argument("--cost-size", type=int, default=96)
    p.add_argument("--texels", type=int, default=8)
    p.add_argument("--kind", default="leather")
    p.add_argument("--components", type=int, default=4, help="FMF components of the accuracy part")
    p.add_argument("--spp", type=int, default=16, help="Cycles samples per pixel of the accuracy renders")
    p.add_argument("--eevee-samples", type=int, default=4, help="EEVEE TAA samples of the accuracy renders")
    p.add_argument("--sheet", default=None)
    p.add_argument("--no-eevee", action="store_true")
    p.add_argument("--no-cost", action="store_true")
    p.add_argument("--cost-world", default="HDRI small sun", help="the HDRI of the cost rows")
    p.add_argument("--cost-spp", default=",".join(map(str, COST_SPP)),
                   help="the two sample counts whose CPU-time slope is the cost (default %(default)s)")
    p.add_argument("--cost-repeats", type=int, default=1,
                   help="measure each cost slope this many times and report the median (the spread is printed)")
    p.add_argument("--views", default="blend", choices=("blend", "stochastic"),
                   help="the transfer's view combination (nodegroups.TRANSFER_VIEWS)")
    p.add_argument("--methods", action="store_true",
                   help="only: every method the group takes (and an ID-mapped FMF) under the soft HDRI, vs reference")
    p.add_argument("--only-cost", action="store_true", help="skip the accuracy part")
    p.add_argument("--occlusion-lobes", action="store_true",
                   help="only (numpy): how well one lobe's traced visibility stands for the BTF's own, sphere on a floor")
    p.add_argument("--probe-orders", action="store_true",
                   help="only (numpy): the split probe's error for SH orders 1–4 of the remainder, 0 and 4 suns, per HDRI")
    p.add_argument("--toon-check", action="store_true",
                   help="only: Cycles' diffuse Toon BSDF against 1/(2π(1−cos a)) on a plane (bump map correction "
                        "on/off, sun and point lights), and the group's lamp toons with 2 and 4 lamps against the "
                        "emission path (light-selection noise)")
    p.add_argument("--shadows", action="store_true",
                   help="add Cycles and EEVEE columns with shadows (build_realtime_material(lamp_shadows=True): lamp "
                        "shadows, and in Cycles the world suns' shadows), a sun-lamp-only world, and the cost rows")
    p.add_argument("--sky-visibility", default=None, choices=("ao", "traced", "diffuse-all", "split"),
                   help="Cycles' Shadowed output: how the SH part is occluded (nodegroups.realtime.SKY_VISIBILITY; "
                        "default: the module's)")
    p.add_argument("--aa", type=int, default=0,
                   help="antialiased comparison: the reference at this many times the size, box-filtered down, against "
                        "Cycles' box filter and EEVEE's 1-pixel filter (what a picture shows: EEVEE mip-filters the "
                        "factor images, a point-sampled reference does not); 0: point samples (default)")
    p.add_argument("--only-shadows", action="store_true",
                   help="with --shadows: only the shadowed columns (what Apply gives an artist)")
    p.add_argument("--eevee-cost", default=None, metavar="A,B",
                   help="also EEVEE's frame time: wall and CPU seconds per TAA sample, the slope between A and B "
                        "samples on one scene after a 1-sample warm-up (its shaders compiled), same cases")
    p.add_argument("--no-cycles-cost", action="store_true", help="with --eevee-cost: EEVEE's cost rows only")
    p.add_argument("--cost-split", action="store_true",
                   help="only: Cycles CPU s/sample of the HDRI group (--cost-world) with its split forced to SH 0 / SH 3 "
                        "/ 4 suns + SH 3, transfer views blend and stochastic, in its Emission and Shadowed outputs "
                        "(--cost-size px, --cost-spp slope, median of --cost-repeats)")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    os.environ.setdefault("BLENDER_USER_EXTENSIONS", tempfile.mkdtemp(prefix="btf-bench-ext-"))
    import importlib

    from btf_addon.capture import gonio
    from btf_addon.compress import encode, load_methods
    from btf_addon.extension import load_extension
    from btf_addon.data.metrics import relative_rmse
    from btf_addon.render import factor_images as fi, reference as ref, worldlight as W, envmap
    load_extension()
    mods = {m: importlib.import_module(f"btf_material.shaders.{m}") for m in ("scene", "nodegroups", "world_light")}
    realtime = importlib.import_module("btf_material.shaders.nodegroups.realtime")
    if args.sky_visibility:
        realtime.SKY_VISIBILITY = args.sky_visibility
    print(f"Cycles' Shadowed output: sky visibility {realtime.SKY_VISIBILITY!r}")
    tmp = tempfile.mkdtemp(prefix="btf-bench-world-")
    load_methods()
    fdir = os.path.join(tmp, "fmf")
    fi.write_factor_images(encode(gonio.make_sample(args.kind, texels=args.texels, seed=1), "fmf",
                                   components=args.components), fdir)
    lf = fi.load_factor_images(fdir)
    cam = "orbit:60,-90,2.4"
    if args.methods:
        return methods(args, mods, tmp, cam)
    if args.toon_check:
        return toon_check(mods, tmp, fdir, lf)
    if args.probe_orders:
        return probe_orders(args, tmp, lf)
    if args.occlusion_lobes:
        return occlusion_lobes(args, tmp, lf, cam)
    if args.cost_split:
        return cost_split(args, mods, tmp, fdir, cam)
    hit, inner, free, kind_ref = masks(cam, args.size, args.texels)
    # surface pixels where the reference's analytic scene and Blender's meshes meet the same object
    same = hit & (mesh_kinds(mods, cam, args.size, args.texels) == kind_ref)
    print(f"coverage: {int(hit.sum())} surface pixels, {int((hit & ~same).sum())} of them where the mesh scene meets "
          f"another object or none (left out of 'same')")
    results = {"kind": args.kind, "size": args.size, "aa": args.aa, "worlds": {}}
    rows = []
    engines = engine_list(args)
    print(f"accuracy: {args.kind} FMF-{args.components} {args.texels}², sphere+floor {args.size}², Cycles {args.spp} spp / "
          f"EEVEE {args.eevee_samples}, " + (f"antialiased (reference {args.aa}× box-filtered), " if args.aa > 1 else
                                             "point samples, ") +
          f"load {os.getloadavg()[0]:.1f}")
    for name, (path, lights) in ([] if args.only_cost else accuracy_worlds(args, tmp).items()):
        spec = ([] if path is None else [f"env:{path}"]) + list(lights)
        t0 = time.perf_counter()
        if args.aa > 1:
            k = int(args.aa)
            truth = ref.render(lf, "sphere+floor", cam, spec, size=(args.size * k, args.size * k))
            truth = truth.reshape(args.size, k, args.size, k, -1).mean((1, 3))
        else:
            truth = ref.render(lf, "sphere+floor", cam, spec, size=(args.size, args.size))
        t_ref = time.perf_counter() - t0
        imgs = [truth]
        res = {"reference_s": round(t_ref, 1)}
        for eng, shadows in engines:
            uniform = (0.5, 0.5, 0.5) if name == "uniform" else None
            scn, mat, t_build = build(mods, fdir, args.texels, cam, path, lights, uniform, args.views, shadows)
            if path is None and uniform is None:
                scn.world = None        # a sun lamp alone: black surroundings (setup_render)
            img, t = render(mods, scn, eng, args.spp if eng == "cycles" else args.eevee_samples, args.size,
                            os.path.join(tmp, f"{name.replace(' ', '_')}_{eng}{'_shadows' if shadows else ''}.exr"),
                            aa=args.aa > 1)
            wd = json.loads(mat["btf_world_data"]) if "btf_world_data" in mat else \
                {"sun_dirs": [], "sh": [[0.0, 0.0, 0.0]], "error": 0.0}
            eng = eng + (" shadows" if shadows else "")
            e_all, e_free = relative_rmse(truth, img, hit), relative_rmse(truth, img, free)
            e_in, e_same = relative_rmse(truth, img, inner), relative_rmse(truth, img, same)
            res[eng] = {"surface": round(e_all, 4), "same coverage": round(e_same, 4), "interior": round(e_in, 4),
                        "free": round(e_free, 4), "black_px": int((img[hit].max(1) <= 0).sum()),
                        "suns": len(wd["sun_dirs"]), "sh_order": int(round(math.sqrt(len(wd["sh"])))) - 1,
                        "probe_error": wd["error"], "build_s": round(t_build, 1), "render_cpu_s": round(t, 1)}
            print(f"  {name:22s} {eng:6s}: surface {e_all:.3f}  same coverage {e_same:.3f}  interior {e_in:.3f}  "
                  f"free {e_free:.3f}  ({len(wd['sun_dirs'])} sun(s) + "
                  f"SH order {res[eng]['sh_order']}, probe {wd['error']:.3f}; build {t_build:.1f} s)", flush=True)
            imgs.append(img)
        results["worlds"][name] = res
        rows.append((name, imgs))
    if args.sheet:
        kb = sheet(rows, args.sheet, ["reference"] + [("Cycles" if e == "cycles" else "EEVEE") +
                                                        (" shadows" if sh else "") for e, sh in engines]) / 1024
        print(f"contact sheet {args.sheet}: {kb:.0f} KB")
    # the world data of one material, and the reduction of a big HDRI
    big = envmap.synthetic_sky(2048, 4096, 0.0005, (400.0, 380.0, 330.0))
    t0 = time.perf_counter()
    work = W.reduce_equirect(big, W.WORK_ROWS)
    t_red = time.perf_counter() - t0
    # the largest the group builds: 4 suns and SH order 3
    wl = W.split_world(work, 4, 3, W.threshold_for_fraction(work, 0.002))
    tex = W.transfer_atlas(lf, 3)
    print(f"size: world values {wl.nbytes()} B (4 suns + SH order 3), transfer texture {tex.nbytes} B, "
          f"working map {work.nbytes} B; reducing a 4096×2048 HDRI ({big.nbytes / 2**20:.0f} MiB) took {t_red:.2f} s")
    results["size"] = {"world_values_B": wl.nbytes(), "transfer_B": int(tex.nbytes), "reduce_4k_s": round(t_red, 2)}
    del big
    if not args.no_cost:
        bench_render = importlib.import_module("bench_render")
        cost = {}
        soft = worlds(tmp)[args.cost_world][0]
        print(f"cost under {args.cost_world!r}:")
        spps = tuple(int(x) for x in args.cost_spp.split(","))

        def scene_for(case):
            if case == "group + HDRI":
                return build(mods, fdir, args.texels, cam, soft, (), views=args.views)[0]
            if case.endswith("4 lamp slots"):
                # Apply's material: 4 slots of any kind, all off under a world alone
                return build(mods, fdir, args.texels, cam, soft, (), views=args.views, max_lights=4,
                             lamp_shadows="sun shadows" in case)[0]
            if case == "group + HDRI, sun shadows":
                return build(mods, fdir, args.texels, cam, soft, (), views=args.views, lamp_shadows=True)[0]
            if case == "group + one sun":
                return build(mods, fdir, args.texels, cam, None, ("sun:40,0,3.0",))[0]
            if case == "group + one sun, lamp shadows":
                return build(mods, fdir, args.texels, cam, None, ("sun:40,0,3.0",), lamp_shadows=True)[0]
            scn = build(mods, fdir, args.texels, cam, soft, ())[0]
            m = bench_render.principled_material("P4", bench_render.texture_files(fdir)[:4])
            for o in scn.objects:
                if o.type == "MESH":
                    o.data.materials.clear()
                    o.data.materials.append(m)
            return scn

        for case in () if args.no_cycles_cost else \
                ("group + HDRI", "group + one sun", "principled 4 tex + HDRI", "group + HDRI, 4 lamp slots") + \
                (("group + one sun, lamp shadows", "group + HDRI, sun shadows",
                  "group + HDRI, sun shadows, 4 lamp slots") if args.shadows else ()):
            slopes = []
            for _ in range(max(1, args.cost_repeats)):
                per = [render(mods, scene_for(case), "cycles", spp, args.cost_size, os.path.join(tmp, "cost.exr"))[1]
                       for spp in spps]
                slopes.append((per[1] - per[0]) / (spps[1] - spps[0]))
                print(f"cost {case:26s}: {slopes[-1]:.4f} CPU s/sample ({args.cost_size}², {spps[0]} → {spps[1]} spp: "
                      f"{per[0]:.2f} → {per[1]:.2f} s)", flush=True)
            cost[case] = float(np.median(slopes))
            if len(slopes) > 1:
                print(f"cost {case:26s}: median {cost[case]:.4f} of {len(slopes)} (range {min(slopes):.4f} … "
                      f"{max(slopes):.4f})", flush=True)
        if cost:
            print(f"cost ratios: HDRI/one sun {cost['group + HDRI'] / cost['group + one sun']:.2f}× (target ≤ 1.5), "
                  f"HDRI group/Principled {cost['group + HDRI'] / cost['principled 4 tex + HDRI']:.2f}× (target ≤ 1.0); "
                  f"load {os.getloadavg()[0]:.1f}")
            if args.shadows:
                print(f"cost ratio: one sun with lamp shadows / without "
                      f"{cost['group + one sun, lamp shadows'] / cost['group + one sun']:.2f}×; HDRI with its suns' "
                      f"shadows / without {cost['group + HDRI, sun shadows'] / cost['group + HDRI']:.2f}×")
            print(f"cost of Apply's 4 lamp slots, all off: {cost['group + HDRI, 4 lamp slots'] / cost['group + HDRI']:.2f}× the "
                  f"group's 1" + (f"; with shadows {cost['group + HDRI, sun shadows, 4 lamp slots'] / cost['group + HDRI, sun shadows']:.2f}×"
                                 if args.shadows else ""))
        results["cost"] = cost
        if args.eevee_cost:
            results["eevee_cost"] = eevee_cost(mods, scene_for, args, tmp)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


def methods(args, mods, tmp, cam):
    """Each factor method of the real-time group, and FMF through a quilt ID map (16² output), under the soft
    HDRI (SH 2 chosen), Cycles 8 spp and EEVEE 2 samples, ``args.size`` px: relative RMSE vs the reference."""
    import shutil
    from btf_addon.capture import gonio
    from btf_addon.data.btf import write_native
    from btf_addon.compress import encode
    from btf_addon.data.metrics import relative_rmse
    from btf_addon.render import factor_images as fi, reference as ref
    from btf_addon.synth.cli import run_synth
    btf = gonio.make_sample(args.kind, texels=args.texels, seed=3)
    soft = worlds(tmp)["soft HDRI"][0]
    folders = {}
    for meth, kw in (("fmf", dict(components=4)), ("pcmf", dict(components=4, clusters=2)),
                     ("pvmf", dict(components=3)), ("dfmf", {}), ("tensor", {})):
        folders[meth] = os.path.join(tmp, f"m_{meth}")
        fi.write_factor_images(encode(btf, meth, **kw), folders[meth])
    write_native(btf, os.path.join(tmp, "native"))
    run_synth(os.path.join(tmp, "native"), "quilt", 2 * args.texels, 2 * args.texels, out=os.path.join(tmp, "quilt"),
              params={"patch": args.texels, "overlap": 2})
    folders["fmf + quilt map"] = os.path.join(tmp, "m_fmf_quilt")
    shutil.copytree(folders["fmf"], folders["fmf + quilt map"])
    from btf_addon.render import coverage_attach as ca
    ca.attach_coverage(folders["fmf + quilt map"], os.path.join(tmp, "quilt"))
    print(f"methods under the soft HDRI: {args.kind} {args.texels}², sphere+floor {args.size}²; load {os.getloadavg()[0]:.1f}")
    for name, fd in folders.items():
        lf = fi.load_factor_images(fd)
        tex = lf.surface_size[0]
        hit, inner, free, _ = masks(cam, args.size, tex)
        truth = ref.render(lf, "sphere+floor", cam, [f"env:{soft}"], size=(args.size, args.size))
        row = []
        for eng in ("cycles",) + (() if args.no_eevee else ("eevee",)):
            scn, mat, _ = build(mods, fd, tex, cam, soft, ())
            img, _ = render(mods, scn, eng, 8 if eng == "cycles" else 2, args.size, os.path.join(tmp, "m.exr"))
            row.append(f"{eng} interior {relative_rmse(truth, img, inner):.3f} free {relative_rmse(truth, img, free):.3f}"
                       f" finite {bool(np.isfinite(img).all())}")
        print(f"  {name:16s} ({lf.manifest['model']['color']['model']}): " + "; ".join(row), flush=True)


def toon_check(mods, tmp, fdir, lf):
    """What the lamp toons rest on (``nodegroups.realtime._Realtime.lamp_bsdf``), measured in Cycles (SVM, 16 spp,
    no bounces, 8² px of a 2 cm patch of a plane, no world): a Diffuse Toon BSDF of colour C whose Normal (through a
    node: an unlinked Normal is the shading normal) points at the lamp, cone half-angle a = 1°, gives
    C · E / (2π (1 − cos a)) — printed as the ratio to that, with the material's bump map correction on (Blender's
    default) and off; then the group's toons against its emission path for 1, 2 and 4 suns (4 spp)."""
    import bpy
    from btf_addon.fileio.imageio import read_exr
    from btf_addon.render.cli import parse_camera, parse_light
    from btf_addon.data.metrics import relative_rmse
    S = mods["scene"]
    print("Toon BSDF, Cycles: ratio to C·E/(2π(1−cos a)), a = 1°")
    for bump in (True, False):
        row = []
        for kind, th in (("SUN", 0), ("SUN", 40), ("SUN", 60), ("SUN", 80), ("POINT", 60)):
            scn = S.reset()
            S.build_plane(scn, 1, 1)
            cam = S.add_camera(scn, parse_camera("top-ortho"))
            cam.data.ortho_scale = 0.02
            t = math.radians(th)
            l = (math.sin(t), 0.0, math.cos(t))
            spec = {"kind": "sun", "theta": float(th), "phi": 0.0, "strength": 3.0} if kind == "SUN" else \
                {"kind": "point", "pos": tuple(2.0 * x for x in l), "power": 100.0}
            S.add_light(scn, spec)
            E = 3.0 if kind == "SUN" else 100.0 / (4 * math.pi * 4.0)
            mat = bpy.data.materials.new("toon")
            nt = mat.node_tree
            for n in list(nt.nodes):
                nt.nodes.remove(n)
            toon = nt.nodes.new("ShaderNodeBsdfToon")
            toon.component = "DIFFUSE"
            toon.inputs["Smooth"].default_value = 0.0
            a = math.radians(1.0)
            toon.inputs["Size"].default_value = a / (math.pi / 2)
            toon.inputs["Color"].default_value = (0.5, 0.5, 0.5, 1.0)
            nrm = nt.nodes.new("ShaderNodeCombineXYZ")
            for k in range(3):
                nrm.inputs[k].default_value = l[k]
            nt.links.new(nrm.outputs[0], toon.inputs["Normal"])
            out = nt.nodes.new("ShaderNodeOutputMaterial")
            nt.links.new(toon.outputs[0], out.inputs["Surface"])
            mat.cycles.use_bump_map_correction = bump
            next(o for o in scn.objects if o.type == "MESH").data.materials.append(mat)
            S.setup_render(scn, "cycles", 16, (8, 8))
            scn.cycles.shading_system = False
            scn.cycles.max_bounces = 0
            path = os.path.join(tmp, "toon.exr")
            S.render_to(scn, path)
            v = float(read_exr(path)[..., 0].mean())
            row.append(f"{kind.lower()} {th}° {v / (0.5 * E / (2 * math.pi * (1 - math.cos(a)))):.5f}")
        print(f"  bump map correction {'on ' if bump else 'off'}: " + ", ".join(row), flush=True)
    suns = ["sun:30,200,2", "sun:50,40,1", "sun:20,90,1", "sun:60,300,1"]
    for n in (1, 2, 4):
        imgs = []
        for ls in (False, True):
            scn = S.reset()
            plane = S.build_plane(scn, 8, 8)
            S.add_camera(scn, parse_camera("orbit:40,30,2.2"))
            for spec in suns[:n]:
                S.add_light(scn, parse_light(spec))
            plane.data.materials.append(mods["nodegroups"].build_realtime_material("BTF", fdir, n, scn, world=None,
                                                                                   lamp_shadows=ls))
            S.setup_render(scn, "cycles", 4, (16, 16))
            scn.cycles.shading_system = False
            path = os.path.join(tmp, "lamps.exr")
            S.render_to(scn, path)
            imgs.append(read_exr(path)[..., :3])
        m = imgs[0].max(axis=2) > 0
        print(f"  {n} sun(s), 16² 4 spp: lamp toons vs emission path rel. RMSE {relative_rmse(imgs[0], imgs[1], m):.4f}, "
              f"mean {imgs[1][m].mean() / imgs[0][m].mean():.4f}", flush=True)


if __name__ == "__main__":
    main()
