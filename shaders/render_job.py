"""The Blender half of ``btf render``: build the scene, the BTF material and the lights, render, write EXR.

Runs inside Blender (``blender -c btf render …``) or in the child Python that
``btf_addon/render/cli.py`` starts with bpy from PyPI. ``main(argv)`` prints
one ``BTF_RENDER_RESULT {json}`` line and returns the exit code (2 for a
BTFError, with ``error: <file>: <problem>`` on stderr).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time

from ..btf_addon.errors import BTFError
from ..btf_addon.render import cli as render_cli


def _stamp(path):
    """Changes whenever the BTF on disk changes (top-level files of a folder, or the file)."""
    path = os.path.abspath(path)
    parts = [path]
    entries = [os.path.join(path, n) for n in sorted(os.listdir(path))] if os.path.isdir(path) else [path]
    for p in entries:
        if os.path.isfile(p):
            st = os.stat(p)
            parts.append(f"{os.path.basename(p)}:{st.st_size}:{st.st_mtime_ns}")
    return parts


def factor_cache_dir(btf_path, out_path, coverage=None):
    """``<out dir>/.btf-cache/<key>``: factor images reused while the BTF (and the coverage folder) is unchanged."""
    from ..btf_addon.render import factor_images as fi
    # "2": factors.json records each image's size and sha256 (older caches are not reused)
    parts = _stamp(btf_path) + [fi.FORMAT, "2"] + (["coverage"] + _stamp(coverage) if coverage else [])
    key = hashlib.sha1("\n".join(parts).encode()).hexdigest()[:16]
    return os.path.join(os.path.dirname(os.path.abspath(out_path)), ".btf-cache", key)


def ensure_factor_images(obj, factor_dir, rewrite_damaged=False, coverage=None):
    """Write the factor images unless ``factor_dir`` already holds them; images that differ from the sizes
    and checksums factors.json records are refused (BTFError), or written again with ``rewrite_damaged``
    (the render cache, which is ours to remake). ``coverage`` (a synth folder): its ID map is made part of
    the folder unless it already holds that map (``coverage_images.ensure_coverage``)."""
    from ..btf_addon.render import coverage_attach as ca
    from ..btf_addon.render import factor_images as fi
    if os.path.isfile(os.path.join(factor_dir, fi.MANIFEST)):
        try:
            fi.check_factor_files(factor_dir)
            if coverage:
                ca.ensure_coverage(factor_dir, coverage)
            return factor_dir
        except BTFError:
            if not rewrite_damaged:
                raise
    fi.write_factor_images(obj, factor_dir, coverage=coverage)
    return factor_dir


def _assign(objs, mat):
    for o in objs:
        slots = [s for s in o.material_slots if s.material is not None and s.material.name.startswith("BTF")]
        if slots:
            for s in slots:
                s.material = mat
        elif o.data.materials:
            o.data.materials[0] = mat
        else:
            o.data.materials.append(mat)


def build_material(path, name, args, factor_dir, scene):
    """The BTF material of reconstruction ``path`` (osl | closures | realtime)."""
    if path == "osl":
        from .osl_material import build_osl_material
        # a Cycles render never shows the EEVEE output: not built (its world data and group cost seconds to
        # minutes on a full-rank model)
        return build_osl_material(name, factor_dir, scene, env_lights=args.env_lights,
                                  env_samples=args.env_samples, ambient=args.ambient,
                                  area_samples=args.area_samples,
                                  **({"eevee": None} if args.engine == "cycles" else {}))
    try:
        from . import nodegroups
    except ImportError as e:
        raise BTFError(f"--path {path} needs shaders/nodegroups/, which is not available ({e})") from None
    fn = getattr(nodegroups, "build_closure_material" if path == "closures" else "build_realtime_material", None)
    if fn is None:
        raise BTFError(f"--path {path}: shaders/nodegroups/ has no builder for it")
    if path == "closures":
        # lit by Blender's own closures: nothing to wire. A closure container (``compress --method
        # closure``) gives its images directly, no fit; any other source is fitted once. Either way
        # the images live in the cache beside the output, never beside the input.
        coverage = getattr(args, "coverage", None)
        # the fit does not depend on the map: fitted once into the BTF's own cache slot (minutes on a 48²
        # sample), the map attached to a copy of it
        fit_dir = factor_cache_dir(args.btf, args.out) + ".closure" if coverage and not args.factors \
            else factor_dir + ".closure"
        cdir = nodegroups.ensure_closure_dir(args.btf, out_dir=fit_dir)
        if coverage:
            cdir = _closure_with_coverage(cdir, factor_dir + ".closure", coverage)
        return fn(name, cdir, views=args.closure_views)
    return fn(name, factor_dir, scene=scene, corners=getattr(args, "realtime_corners", "blend"))


def _closure_with_coverage(cdir, ours, coverage):
    """The closure folder ``cdir`` with ``coverage``'s ID map in it: attached in place when the folder is our
    cache (``ours``), else (the user's own closure folder) in a copy there, so the input is never changed."""
    import shutil
    from ..btf_addon.data.btf import atomic_dir
    from ..btf_addon.render import coverage_attach as ca
    if os.path.abspath(cdir) != os.path.abspath(ours):
        with atomic_dir(ours, prefix=".tmp-closure-") as tmp:
            shutil.rmtree(tmp)
            shutil.copytree(cdir, tmp)
        cdir = ours
    ca.ensure_coverage(cdir, coverage)
    return cdir


def run(argv):
    """Render per ``argv`` (the ``render`` options); returns the result dict."""
    import bpy
    from ..btf_addon.formats import open_btf
    from ..btf_addon.fileio.imageio import atomic_path, read_exr, write_exr
    from . import scene as S

    p = argparse.ArgumentParser(prog="btf render")
    render_cli.add_render_args(p)
    args = p.parse_args(argv)
    cam, lights = render_cli.validate(args)
    obj = open_btf(args.btf)
    bw, bh = int(obj.width), int(obj.height)
    if args.coverage:       # the UV square is the ID map's output grid: the plane and camera take its aspect
        from ..btf_addon.render.coverage_images import read_synth_dir
        bw, bh = read_synth_dir(args.coverage)["size"]
    size = tuple(args.size) if args.size else (bw, bh)
    factor_dir = os.path.abspath(args.factors) if args.factors else \
        factor_cache_dir(args.btf, args.out, args.coverage)
    if args.path != "closures":     # the closure group reads closure images (build_material), not factors
        ensure_factor_images(obj, factor_dir, rewrite_damaged=not args.factors, coverage=args.coverage)

    if args.scene in ("plane", "sphere", "sphere+floor"):
        scene = S.reset()
        targets = S.build_scene_objects(scene, args.scene, bw, bh)
        cam = cam or {"kind": "top-ortho"}
        lights = lights or [render_cli.parse_light("sun:0,0")]
    else:
        scene, targets = S.load_blend(args.scene)
        if lights:
            for o in [o for o in scene.objects if o.type == "LIGHT"]:
                bpy.data.objects.remove(o)
    if cam:
        S.add_camera(scene, cam, bw, bh)
    for spec in lights:
        if spec["kind"] == "env":
            S.set_world_env(scene, spec["path"], spec["strength"])
        else:
            S.add_light(scene, spec)
    S.setup_render(scene, args.engine, args.samples, size, args.filter_width, args.seed)
    mat = build_material(args.path, S.BTF_MATERIAL_NAME, args, factor_dir, scene)
    _assign(targets, mat)
    if args.engine == "cycles" and args.path != "osl":
        # the node groups need SVM: under OSL, Cycles sends image nodes through OIIO, which
        # MIP-filters even Closest lookups and so blends their view indices and tile origins
        scene.cycles.shading_system = False

    out = os.path.abspath(args.out)
    with atomic_path(out) as tmp:
        t0 = time.perf_counter()
        S.render_to(scene, tmp)
        render_s = time.perf_counter() - t0
        if not os.path.isfile(tmp) or os.path.getsize(tmp) == 0:
            raise BTFError("Blender wrote no image", out)
        img = read_exr(tmp)[..., :3]
        write_exr(tmp, img)
    return {"out": out, "engine": args.engine, "path": args.path, "render_s": render_s,
            "size": list(size), "samples": args.samples, "factors": factor_dir,
            "env_lights": _env_count(mat),
            "shading_system": ("osl" if scene.cycles.shading_system else "svm") if args.engine == "cycles" else None}


def _env_count(mat):
    from .osl_material import options
    nodes = [n for n in mat.node_tree.nodes if n.get("btf_osl")] if mat.node_tree else []
    return int(options(nodes[0])["env_count"]) if nodes else 0


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        res = run(argv)
    except BTFError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(render_cli.RESULT_MARKER + json.dumps(res), flush=True)
    return 0
