"""Node-group build benchmark (not a test): seconds to build a real-time BTF material, this tree beside a
baseline commit, in one run.

    python benchmarks/bench_group_build.py [--baseline REV] [--components 4,8,16] [--lights 4] [--repeat 3]

Each side runs in its own bpy process (this working tree, and ``git archive REV`` unpacked in a temp folder), on
the same FMF-k factor images of a simulated leather 16² (made once, by this tree), in a scene with one sun and a
plain grey world (so the group carries the world's SH inputs and the shadowed outputs, as Apply builds it):
``materials.build_material("realtime", …)`` timed ``--repeat`` times after one warm-up build, rows interleaved
per component count. Printed: min and median wall seconds, the group's nodes as Cycles and EEVEE compile them
(nested groups inlined) and in its largest tree (what bpy 5.0.1 re-sorts on every node and link it adds).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

CHILD = r"""
import json, sys, time
root, fdir, lights, repeat = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
sys.path.insert(0, root)
import bpy
from btf_addon.extension import load_extension
ext = load_extension()
ext.register()
import importlib
M = importlib.import_module(ext.__name__ + ".shaders.materials")
S = importlib.import_module(ext.__name__ + ".shaders.scene")
scene = S.reset()
S.add_light(scene, {"kind": "sun", "theta": 30.0, "phi": 200.0, "strength": 2.0})
w = bpy.data.worlds.new("grey")
next(n for n in w.node_tree.nodes if n.bl_idname == "ShaderNodeBackground").inputs["Color"].default_value = (0.3, 0.35, 0.4, 1)
scene.world = w

def inline(tree):
    return sum(inline(n.node_tree) if n.bl_idname == "ShaderNodeGroup" and n.node_tree else 1 for n in tree.nodes)

M.build_material("realtime", fdir, scene, "warm", max_lights=lights)
times = []
for i in range(repeat):
    t0 = time.perf_counter()
    mat = M.build_material("realtime", fdir, scene, f"m{i}", max_lights=lights)
    times.append(time.perf_counter() - t0)
grp = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeGroup").node_tree
trees = [g for g in bpy.data.node_groups if g.name.startswith(f"BTF Real-time m{repeat - 1}")]
print("RESULT " + json.dumps({"times": times, "inline": inline(grp), "largest": max(len(g.nodes) for g in trees)}))
"""


def _side(root, fdir, lights, repeat):
    r = subprocess.run([sys.executable, "-c", CHILD, root, fdir, str(lights), str(repeat)], capture_output=True,
                       text=True, timeout=1800)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    if r.returncode != 0 or not lines:
        raise SystemExit(f"{root}: child failed\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--baseline", default="24290d5", help="commit to compare with (default: before the lamp-slot group)")
    p.add_argument("--components", default="4,8,16")
    p.add_argument("--lights", type=int, default=4)
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()
    sys.path.insert(0, ROOT)
    from btf_addon.capture import gonio
    from btf_addon.compress import encode, load_methods
    from btf_addon.render import factor_images as fi
    tmp = tempfile.mkdtemp(prefix="bench-group-")
    try:
        base = os.path.join(tmp, "baseline")
        os.makedirs(base)
        arch = subprocess.run(["git", "-C", ROOT, "archive", args.baseline], capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", base], input=arch, check=True)
        load_methods()
        btf = gonio.make_sample("leather", texels=16, seed=1)
        print(f"real-time material build, {args.lights} lamp slots + grey world, leather 16², min / median of "
              f"{args.repeat} (s); nodes inlined / in the largest tree")
        print(f"{'model':8} {'this tree':>22} {'baseline ' + args.baseline:>26} {'speed-up':>9}")
        for k in (int(c) for c in args.components.split(",")):
            fdir = os.path.join(tmp, f"fmf{k}")
            fi.write_factor_images(encode(btf, "fmf", components=k), fdir)
            now, was = _side(ROOT, fdir, args.lights, args.repeat), _side(base, fdir, args.lights, args.repeat)

            def cell(r):
                return f"{min(r['times']):.2f} / {statistics.median(r['times']):.2f}  {r['inline']}/{r['largest']}"
            print(f"FMF-{k:<4} {cell(now):>22} {cell(was):>26} {min(was['times']) / min(now['times']):8.2f}x",
                  flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
