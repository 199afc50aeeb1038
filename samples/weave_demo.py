"""A Geometry-Nodes plain weave baked into a BTF, compressed, put on meshes and rendered beside the geometry.

    .venv/bin/python samples/weave_demo.py --out DIR [--texels 24] [--samples 4] [--png docs/img/bake_weave_gn.png]

Steps (each a real command of the project; nothing is stored in git, everything is rebuilt deterministically):

1. ``weave.blend``: object ``Weave`` is an empty mesh with a Geometry Nodes modifier that builds one period
   (1 m × 1 m) of a plain weave: a Grid bent into an elliptical tube (vertical cross-sections, so its ends
   lie in the tile's border planes and its XY bounding box is exactly one period) that undulates
   ``amp · sin 2πu``; four copies of it (two weft threads along x at y = ±¼, two warp threads along y at
   x = ±¼, turned so that each passes over and under the others), a blue and a rust Principled BSDF.
2. ``btf bake weave.blend --object Weave --sampling ubo2003 --texels N --samples S`` (Cycles, tiled).
3. ``btf compress … --method fmf --components 8``.
4. Renders, same camera and sun: the geometry itself (Cycles, the one tile, no neighbours), the baked
   BTF on a 1 m plane (numpy reference renderer), the FMF-8 container on the plane and on a sphere
   (Cycles, OSL), side by side in one PNG (the same exposure for all; linear → sRGB).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

CAMERA = "orbit:50,-90,2.2"
LIGHT = "sun:45,30,3"
SIZE = 128


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _run(*argv):
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, *map(str, argv)], cwd=ROOT, env=_env(), capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, argv[:4]))} … failed:\n{r.stderr[-3000:]}")
    return r, time.perf_counter() - t0


def _math(nt, op, a, b=None, value=None):
    n = nt.nodes.new("ShaderNodeMath")
    n.operation = op
    for k, x in enumerate((a, b)):
        if x is None:
            continue
        if isinstance(x, (int, float)):
            n.inputs[k].default_value = float(x)
        else:
            nt.links.new(x, n.inputs[k])
    return n.outputs[0]


def weave_node_group(amp=0.07, half_w=0.1, half_h=0.045, seg=48, ring=10):
    """The Geometry Nodes tree: one thread from a Grid, four placed copies, materials, smooth shading."""
    import bpy
    ng = bpy.data.node_groups.new("BTF weave", "GeometryNodeTree")
    ng.interface.new_socket(name="Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nt = ng
    out = nt.nodes.new("NodeGroupOutput")
    grid = nt.nodes.new("GeometryNodeMeshGrid")
    grid.inputs["Size X"].default_value = 1.0
    grid.inputs["Size Y"].default_value = 1.0
    grid.inputs["Vertices X"].default_value = seg + 1
    grid.inputs["Vertices Y"].default_value = ring + 1          # the seam row twice: merged below
    pos = nt.nodes.new("GeometryNodeInputPosition")
    sep = nt.nodes.new("ShaderNodeSeparateXYZ")
    nt.links.new(pos.outputs[0], sep.inputs[0])
    u, gy = sep.outputs["X"], sep.outputs["Y"]
    a = _math(nt, "MULTIPLY", _math(nt, "ADD", gy, 0.5), 2 * math.pi)               # angle round the tube
    centre = _math(nt, "MULTIPLY", _math(nt, "SINE", _math(nt, "MULTIPLY", u, 2 * math.pi)), amp)
    y = _math(nt, "MULTIPLY", _math(nt, "COSINE", a), -half_w)                        # −: normals outward
    z = _math(nt, "ADD", centre, _math(nt, "MULTIPLY", _math(nt, "SINE", a), half_h))
    comb = nt.nodes.new("ShaderNodeCombineXYZ")
    nt.links.new(u, comb.inputs["X"])
    nt.links.new(y, comb.inputs["Y"])
    nt.links.new(z, comb.inputs["Z"])
    setp = nt.nodes.new("GeometryNodeSetPosition")
    nt.links.new(grid.outputs["Mesh"], setp.inputs["Geometry"])
    nt.links.new(comb.outputs[0], setp.inputs["Position"])
    merge = nt.nodes.new("GeometryNodeMergeByDistance")
    merge.inputs["Distance"].default_value = 1e-5
    nt.links.new(setp.outputs[0], merge.inputs[0])
    smooth = nt.nodes.new("GeometryNodeSetShadeSmooth")
    nt.links.new(merge.outputs[0], smooth.inputs[0])
    thread = smooth.outputs[0]
    mats = {"weft": _principled("weave weft", (0.08, 0.18, 0.45), 0.5),
            "warp": _principled("weave warp", (0.50, 0.16, 0.06), 0.5)}
    join = nt.nodes.new("GeometryNodeJoinGeometry")
    # (kind, translation, Euler XYZ): the base thread runs along x with centre line amp·sin 2πx; turning it
    # π about x gives −amp·sin (the other phase), then π/2 about z lays it along y
    for kind, t, rot in (("weft", (0, -0.25, 0), (0, 0, 0)), ("weft", (0, 0.25, 0), (math.pi, 0, 0)),
                         ("warp", (-0.25, 0, 0), (math.pi, 0, math.pi / 2)), ("warp", (0.25, 0, 0), (0, 0, math.pi / 2))):
        tr = nt.nodes.new("GeometryNodeTransform")
        nt.links.new(thread, tr.inputs["Geometry"])
        tr.inputs["Translation"].default_value = t
        tr.inputs["Rotation"].default_value = rot
        sm = nt.nodes.new("GeometryNodeSetMaterial")
        sm.inputs["Material"].default_value = mats[kind]
        nt.links.new(tr.outputs[0], sm.inputs["Geometry"])
        nt.links.new(sm.outputs[0], join.inputs[0])
    nt.links.new(join.outputs[0], out.inputs[0])
    return ng, mats


def _principled(name, colour, roughness):
    import importlib
    from btf_addon.extension import load_extension
    m = importlib.import_module(load_extension().__name__ + ".shaders.compat").new_material(name)
    p = next(n for n in m.node_tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    p.inputs["Base Color"].default_value = (*colour, 1.0)
    p.inputs["Roughness"].default_value = roughness
    return m


def build_weave_blend(path, amp=0.07):
    """Write ``path``: the object ``Weave`` (an empty mesh + the Geometry Nodes modifier). Returns its
    evaluated vertex count and XY bounds (the bake's period)."""
    import bpy
    import numpy as np
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    me = bpy.data.meshes.new("Weave")
    ob = bpy.data.objects.new("Weave", me)
    scene.collection.objects.link(ob)
    ng, mats = weave_node_group(amp=amp)
    mod = ob.modifiers.new("Weave", "NODES")
    mod.node_group = ng
    dg = bpy.context.evaluated_depsgraph_get()
    ev = ob.evaluated_get(dg)
    em = ev.to_mesh()
    co = np.empty(len(em.vertices) * 3)
    em.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    info = {"vertices": len(em.vertices), "faces": len(em.polygons),
            "xy_bounds": [float(co[:, 0].min()), float(co[:, 0].max()), float(co[:, 1].min()), float(co[:, 1].max())],
            "z": [float(co[:, 2].min()), float(co[:, 2].max())]}
    ev.to_mesh_clear()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=os.path.abspath(path), check_existing=False)
    return info


def render_geometry(blend, out_exr, samples=16):
    """The tile itself (one period, like the 1 m plane the BTF goes on) with the demo's camera and sun (Cycles)."""
    import importlib
    import bpy
    from btf_addon.extension import load_extension
    root = load_extension().__name__
    S = importlib.import_module(root + ".shaders.scene")
    specs = importlib.import_module(root + ".btf_addon.render.specs")
    bpy.ops.wm.open_mainfile(filepath=os.path.abspath(blend), load_ui=False)
    sc = bpy.context.scene
    S.add_camera(sc, specs.parse_camera(CAMERA), 1, 1)
    S.add_light(sc, specs.parse_light(LIGHT))
    S.setup_render(sc, "cycles", samples, (SIZE, SIZE), 1.0, 0)
    sc.cycles.shading_system = False
    S.render_to(sc, out_exr)
    return out_exr


def side_by_side(exrs, png):
    """Linear EXRs -> one sRGB PNG, the same exposure for all (white = the 99.5th percentile of them all)."""
    import numpy as np
    from btf_addon.fileio.imageio import read_exr, write_png
    imgs = [np.asarray(read_exr(p), dtype=np.float64)[..., :3] for p in exrs]
    white = float(np.percentile(np.concatenate([i.ravel() for i in imgs]), 99.5)) or 1.0
    gap = np.ones((SIZE, 4, 3))
    row = []
    for k, im in enumerate(imgs):
        row.append(np.clip(im / white, 0, 1))
        if k < len(imgs) - 1:
            row.append(gap)
    write_png(png, np.concatenate(row, axis=1), bits=8, srgb=True)
    return [float(i.mean()) for i in imgs]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="work folder (the .blend, the BTFs, the renders)")
    p.add_argument("--texels", type=int, default=24)
    p.add_argument("--samples", type=int, default=4, help="Cycles samples per baked image")
    p.add_argument("--png", default=None, help="where the side-by-side PNG goes (default OUT/weave.png)")
    p.add_argument("--amp", type=float, default=0.07, help="the threads' undulation (m)")
    a = p.parse_args(argv)
    out = os.path.abspath(a.out)
    os.makedirs(out, exist_ok=True)
    blend = os.path.join(out, "weave.blend")
    t0 = time.perf_counter()
    info = build_weave_blend(blend, a.amp)
    print(f"1. Geometry Nodes weave: {info['vertices']} vertices, {info['faces']} faces, XY {info['xy_bounds']}, "
          f"z {info['z']} -> {blend}")
    btf, fmf = os.path.join(out, "weave_btf"), os.path.join(out, "weave_fmf")
    r, t_bake = _run("-m", "btf_addon", "bake", blend, "--object", "Weave", "--sampling", "ubo2003",
                     "--texels", a.texels, "--samples", a.samples, "--out", btf, "--json")
    res = json.loads(r.stdout[r.stdout.index("{"):])
    print(f"2. baked {res['texels']}² × {res['n_views']}×{res['n_lights']} in {t_bake:.0f} s wall "
          f"({res['rings']} rings, warnings: {res['warnings'] or 'none'})")
    r, t_c = _run("-m", "btf_addon", "compress", btf, "--method", "fmf", "--components", 8, "--out", fmf, "--json")
    comp = json.loads(r.stdout[r.stdout.index("{"):])
    print(f"3. FMF-8: ratio {comp['ratio']:.0f} in {t_c:.1f} s")
    exrs = [os.path.join(out, n) for n in ("geometry.exr", "plane_btf_ref.exr", "plane_fmf.exr", "sphere_fmf.exr")]
    t = time.perf_counter()
    render_geometry(blend, exrs[0])
    t_geo = time.perf_counter() - t
    common = ["--camera", CAMERA, "--light", LIGHT, "--size", SIZE, SIZE]
    _, t_ref = _run("-m", "btf_addon", "render", "--btf", btf, "--scene", "plane", *common, "--reference", "--out", exrs[1])
    _, t_pl = _run("-m", "btf_addon", "render", "--btf", fmf, "--scene", "plane", *common, "--samples", 16, "--out", exrs[2])
    _, t_sp = _run("-m", "btf_addon", "render", "--btf", fmf, "--scene", "sphere", "--camera", "orbit:60,-90,3",
                   "--light", LIGHT, "--size", SIZE, SIZE, "--samples", 16, "--out", exrs[3])
    print(f"4. renders: geometry {t_geo:.0f} s, BTF on the plane (reference) {t_ref:.0f} s, FMF-8 on the plane "
          f"{t_pl:.0f} s, on the sphere {t_sp:.0f} s (Cycles OSL, 16 spp)")
    png = os.path.abspath(a.png or os.path.join(out, "weave.png"))
    means = side_by_side(exrs, png)
    print(f"mean image values: geometry {means[0]:.5f}, baked BTF {means[1]:.5f} ({100 * (means[1] / means[0] - 1):+.1f} %), "
          f"FMF-8 {means[2]:.5f} ({100 * (means[2] / means[0] - 1):+.1f} %), sphere {means[3]:.5f}")
    print(f"wrote {png} ({os.path.getsize(png) / 1024:.0f} KB) in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
