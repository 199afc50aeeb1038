"""``synth`` subcommand: synthesize an ID map covering W × H texels from any BTF the project opens.

    python -m btf_addon synth IN --method tile|pixel|quilt|wang --size W H [--tileable] [--seed N] --out DIR

Writes, atomically (a temp folder renamed into place), ``DIR/idmap.exr`` (float R = source texel x,
G = source texel y; row 0 = top; read it with ``read_exr(path, channels=['R', 'G'])``: without a
B channel the reader's default order is by name, G before R), ``DIR/preview.png`` (the view and light nearest the normal through the
map), ``DIR/compare.png`` (the tiling baseline, left, beside the method, right) and ``DIR/synth.json``
(method, parameters, time, figures of the method and of the tiling baseline; ``radiance_lines``: the
wrap lines against the inside lines in per-(view, light) radiance, ``synth.metrics.radiance_line_ratios``).

These flat outputs never rotate content, so their ``idmap.exr`` has no channel A (frame angle α = 0;
only ``--mesh`` over own UVs with ``--direction`` writes one: ``surface.py``, ``charts`` step 6).
"""
from __future__ import annotations

import json
import os
import time

import numpy as np

from ..errors import BTFError
from .preview import display as _display, frontal_image  # noqa: F401 (frontal_image: public here too)


def _wang_atlas(tiles):
    """The 16 tiles ``(16, T, T, 2)`` source (y, x) as a float32 ``(4T, 4T, 3)`` image: R = x, G = y, B = 0."""
    T = tiles.size
    img = np.zeros((4 * T, 4 * T, 3), np.float32)
    for t in range(16):
        r, c = divmod(t, 4)
        img[r * T:(r + 1) * T, c * T:(c + 1) * T, 0] = tiles.tiles[t][..., 1]
        img[r * T:(r + 1) * T, c * T:(c + 1) * T, 1] = tiles.tiles[t][..., 0]
    return img


def radiance_lines(src, idmap_xy, tile_idmap_xy, frontal, n=4):
    """Seams in radiance (``metrics.radiance_line_ratios``) of the output and of the tiling baseline.

    On the frontal (view, light) pair and ``n × n`` pairs spread over the views and lights: median and
    max over the pairs of the wrap lines' score over the inside lines' (x and y together; ≤ 1.5 is the
    issue-22 target for a tileable output), the same for the raw steps, and the inside lines' mean score.
    """
    from .metrics import radiance_line_ratios
    if min(idmap_xy.shape[:2]) < 2:
        return None                     # no inside line to hold a wrap against
    nv, nl = int(src.n_views), int(src.n_lights)
    pairs = {tuple(frontal)} | {(int(a), int(b)) for a in np.linspace(0, nv - 1, min(n, nv)).round()
                                for b in np.linspace(0, nl - 1, min(n, nl)).round()}
    pairs = sorted(pairs)
    iv = np.array([p[0] for p in pairs])
    il = np.array([p[1] for p in pairs])
    imgs = np.asarray(src.decode_measured(iv, il), dtype=np.float64).reshape(len(pairs), int(src.height),
                                                                          int(src.width), -1)
    out = {"pairs": [list(p) for p in pairs]}
    for name, m in (("method", idmap_xy), ("tile", tile_idmap_xy)):
        f = radiance_line_ratios(imgs, np.ascontiguousarray(m[..., ::-1]))
        fair = np.concatenate([f["wrap_vs_inside_x"], f["wrap_vs_inside_y"]])
        raw = np.concatenate([f["raw_wrap_vs_inside_x"], f["raw_wrap_vs_inside_y"]])
        out[name] = {"wrap_vs_inside_median": float(np.median(fair)), "wrap_vs_inside_max": float(fair.max()),
                     "raw_wrap_vs_inside_median": float(np.median(raw)), "raw_wrap_vs_inside_max": float(raw.max()),
                     "inside_mean": float(np.mean(np.concatenate([f["inside_x"], f["inside_y"]])))}
    return out


def run_synth(path, method, width, height, tileable=False, seed=0, out=None, components=8, params=None,
              whiten=False, log=None):
    """Synthesize and write ``out``; returns the ``synth.json`` dict. One BTFError naming the file on bad input."""
    from .. import synth
    from ..data.btf import atomic_dir
    from ..formats import open_btf
    from ..fileio.imageio import write_exr, write_png
    log = log or (lambda m: None)
    params = dict(params or {})
    if method not in synth.METHODS:
        raise BTFError(f"unknown synthesis method {method!r}; choose from {', '.join(synth.METHODS)}", path)
    src = open_btf(path)
    h, w = int(src.height), int(src.width)
    p = dict(synth.default_params(method, h, w))
    p.update({k: v for k, v in params.items() if v is not None})
    # everything refusable is refused here, before the appearance space costs anything
    synth.check_request(h, w, width, height, method, p, path, tileable)
    t0 = time.perf_counter()
    E, space = synth.appearance_space(src, components=components, whiten=whiten)
    t_space = time.perf_counter() - t0
    log(f"appearance space: {space['dims']} dims ({t_space:.1f} s)")
    res = synth.synthesize(E, method, width, height, tileable=tileable, seed=seed, path=path, **p)
    base = synth.synthesize(E, "tile", width, height)
    figs = synth.figures(E, res["idmap"], tileable)
    figs_tile = synth.figures(E, base["idmap"], tileable)
    img, (iv, il) = frontal_image(src)
    white = max(float(np.percentile(img, 99.5)), 1e-6)
    prev = _display(synth.lookup(img, res["idmap"]), white)
    tile_prev = _display(synth.lookup(img, base["idmap"]), white)
    gap = np.ones((height, max(2, width // 64), 3), dtype=np.float32)
    radiance = radiance_lines(src, res["idmap"], base["idmap"], (iv, il))
    report = {"input": os.fspath(path), "method": method, "size": [int(width), int(height)],
              "tileable": bool(tileable), "seed": int(seed), "params": res["params"],
              "appearance_space": space, "appearance_seconds": t_space, "seconds": res["seconds"],
              "figures": figs, "tile_figures": figs_tile, "tile_seconds": base["seconds"],
              "preview": {"view": iv, "light": il, "white": white}, "radiance_lines": radiance,
              "idmap": {"file": "idmap.exr", "channels": {"R": "source x", "G": "source y"}, "origin": "top-left",
                        "source_size": [w, h]}}
    if method == "wang":
        tiles = res["tiles"]
        from .wang import HASH_PERIOD
        report["wang"] = {"tiles": 16, "tile": tiles.size, "hash_period": HASH_PERIOD,
                          "index": "N + 2E + 4S + 8W", "file": "wang_tiles.exr",
                          "layout": "4×4 atlas of T×T tiles, tile t at column t % 4, row t // 4 (row 0 = top); "
                                    "R = source x, G = source y",
                          "period": [int(width) // tiles.size, int(height) // tiles.size] if tileable else None}
    with atomic_dir(out) as tmp:
        write_exr(os.path.join(tmp, "idmap.exr"), res["idmap"].astype(np.float32))
        if method == "wang":    # the tile set itself: the renderers pick tiles per cell (render/coverage_images)
            write_exr(os.path.join(tmp, "wang_tiles.exr"), _wang_atlas(res["tiles"]))
        write_png(os.path.join(tmp, "preview.png"), prev)
        write_png(os.path.join(tmp, "compare.png"), np.concatenate([tile_prev, gap, prev], axis=1))
        with open(os.path.join(tmp, "synth.json"), "w") as f:
            json.dump(report, f, indent=1)
    return report


def cmd_synth(args):
    from ..cli import emit
    params = {"patch": args.patch, "overlap": args.overlap, "tile": args.tile}
    if args.mesh is not None:
        return _cmd_surface(args, params)
    if args.size is None:
        raise BTFError("--size W H is required (or --mesh OBJ, whose size comes from the texel density)",
                       args.input)
    if args.texel_mm is not None or args.direction is not None:
        raise BTFError("--texel-mm and --direction apply to --mesh only", args.input)
    r = run_synth(args.input, args.method, args.size[0], args.size[1], tileable=args.tileable, seed=args.seed,
                  out=args.out, components=args.components, params=params, whiten=args.whiten)
    f, t = r["figures"], r["tile_figures"]
    lines = [f"{r['method']} {r['size'][0]}×{r['size'][1]} in {r['seconds']:.2f} s -> {args.out}",
             f"{'figure':<18}{'tile':>10}{r['method']:>10}"]
    for k in ("coherence", "seam_energy", "wrap_energy", "wrap_seam_energy", "repetition"):
        lines.append(f"{k:<18}{t[k]:>10.4f}{f[k]:>10.4f}")
    rl = r["radiance_lines"]
    if rl:
        lines.append(f"{'radiance wrap max':<18}{rl['tile']['wrap_vs_inside_max']:>10.4f}"
                     f"{rl['method']['wrap_vs_inside_max']:>10.4f}   (wrap / inside lines, per (view, light) radiance)")
    emit(args, r, "\n".join(lines))
    return 0


def _cmd_surface(args, params):
    from ..cli import emit
    from .surface import run_surface_synth
    if args.tileable:
        raise BTFError("--tileable has no meaning over a mesh's charts (they do not wrap)", args.mesh)
    if args.texel_mm is not None and args.size is not None:
        raise BTFError("give --texel-mm or --size with --mesh, not both", args.mesh)
    r = run_surface_synth(args.input, args.mesh, args.method, args.out, texel_mm=args.texel_mm, size=args.size,
                          unit_mm=args.unit_mm, direction=args.direction, gutter=args.gutter, seed=args.seed,
                          components=args.components, params=params, whiten=args.whiten, uv_mode=args.uv,
                          field=None if args.field == "chart" else args.field, layout=args.layout)
    a, s, t = r["atlas"], r["seams"], r["tile_seams"]
    lines = [f"{r['method']} over {len(r['charts'])} charts of {args.mesh}: atlas {r['size'][0]}×{r['size'][1]} "
             f"({a['generator']}, {a['texels_per_mm']:.4g} texels/mm, {100 * a['coverage']:.0f} % covered) "
             f"in {r['seconds']:.2f} s -> {args.out}",
             f"seams across charts: {s['edges']} edges, energy {s['energy'] if s['energy'] is None else round(s['energy'], 3)}"
             f" (tiling through the same layout {t['energy'] if t['energy'] is None else round(t['energy'], 3)}, "
             f"plain tiling over the UVs {_r3(r['plain_tile_seams']['energy'])})",
             f"direction across chart borders: mean jump {_r3(r['direction_jumps']['mean_deg'])}° "
             f"(each chart's u axis: {_r3(r['plain_direction_jumps']['mean_deg'])}°), "
             f"{len(r['joins'])} borders joined in the canvas"]
    emit(args, r, "\n".join(lines))
    return 0


def _r3(v):
    return v if v is None else round(float(v), 3)


def save_mesh_npz(mesh, path):
    """Write an ``atlas.Mesh`` to ``path`` (.npz: positions ``(V, 3)``, faces ``(F, 3)``, optional per-corner
    uvs ``(F, 3, 2)``, its name) for the ``synth-coverage`` worker."""
    arrays = {"positions": np.asarray(mesh.positions, np.float64), "faces": np.asarray(mesh.faces, np.int64),
              "name": np.array(str(mesh.path or ""))}
    if mesh.uvs is not None:
        arrays["uvs"] = np.asarray(mesh.uvs, np.float64)
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def load_mesh_npz(path):
    """The ``atlas.Mesh`` :func:`save_mesh_npz` wrote; one BTFError naming the file when it is not one."""
    from .atlas import Mesh
    try:
        with np.load(path, allow_pickle=False) as z:
            return Mesh(z["positions"], z["faces"], z["uvs"] if "uvs" in z.files else None, str(z["name"]) or None)
    except (OSError, KeyError, ValueError) as e:
        raise BTFError(f"not a mesh file of the coverage worker ({e})", path) from None


def cmd_synth_coverage(args):
    """Worker entry of the coverage operator: the mesh (atlas mode) comes as an .npz from the main thread;
    progress as JSON events, the report's summary as the ``result`` event."""
    from ..tasks.jobs import emit_event
    t0 = time.perf_counter()

    def progress(f, text):
        el = time.perf_counter() - t0
        emit_event("progress", stage="synth", label=text, done=float(f), total=1.0, text=text,
                   eta_s=el * (1.0 - f) / f if f > 0.01 else None, **{"pass": None})
    emit_event("stage", stage="synth", text=f"{args.method} coverage")
    if args.mode == "square":
        if args.size is None:
            raise BTFError("--size W H is required for the square layout", args.input)
        progress(0.1, f"{args.method} {args.size[0]}×{args.size[1]}")
        r = run_synth(args.input, args.method, args.size[0], args.size[1], tileable=args.tileable, seed=args.seed,
                      out=args.out)
    else:
        from ..formats import open_btf
        from .surface import run_surface_synth, sample_texel_mm
        if args.mesh_npz is None:
            raise BTFError("--mesh-npz is required for the atlas layout", args.input)
        mesh = load_mesh_npz(args.mesh_npz)
        tmm = args.texel_mm
        if tmm is None:      # the sample's recorded physical size first; the atlas size only without one
            tmm = sample_texel_mm(open_btf(args.input))
        r = run_surface_synth(args.input, mesh, args.method, args.out, texel_mm=tmm,
                              size=None if tmm is not None else args.size, unit_mm=args.unit_mm,
                              direction=args.direction, gutter=args.gutter, seed=args.seed, progress=progress,
                              uv_mode=args.uv, field=None if args.field == "chart" else args.field,
                              layout=args.layout)
    progress(1.0, "written")
    emit_event("result", method=r["method"], size=r["size"])
    return 0


def register(sub):
    _register_coverage(sub)
    p = sub.add_parser("synth", help="synthesize an ID map (tile, pixel, quilt, wang) covering W×H texels")
    p.add_argument("input", help="any BTF the project opens (measured or compressed)")
    p.add_argument("--method", required=True, choices=("tile", "pixel", "quilt", "wang"))
    p.add_argument("--size", type=int, nargs=2, metavar=("W", "H"),
                   help="output texels (with --mesh: the atlas image, instead of --texel-mm)")
    p.add_argument("--mesh", default=None, metavar="OBJ",
                   help="cover this mesh chart by chart: its UVs, or a new xatlas atlas when it has none")
    p.add_argument("--texel-mm", type=float, default=None, dest="texel_mm",
                   help="with --mesh: mm of surface per sample texel (default: the sample's recorded size)")
    p.add_argument("--unit-mm", type=float, default=1000.0, dest="unit_mm",
                   help="with --mesh: mm per mesh unit (default 1000: metres)")
    p.add_argument("--direction", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="with --mesh: world direction the sample's x axis follows (default: the UV u axis)")
    p.add_argument("--gutter", type=int, default=2, help="with --mesh: texels of dilation around each chart")
    p.add_argument("--uv", default="auto", choices=("auto", "own", "repack", "xatlas"),
                   help="with --mesh: its own UVs, its UV islands repacked, or a new xatlas atlas (auto: own when "
                        "they are an atlas, repacked when they tile or overlap, xatlas without UVs)")
    _field_args(p)
    p.add_argument("--tileable", action="store_true", help="toroidal output: seamless when repeated")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--components", type=int, default=8, help="FMF components of the appearance space")
    p.add_argument("--whiten", action="store_true",
                   help="appearance channels at unit variance (default: the ABRDF metric)")
    p.add_argument("--patch", type=int, default=None, help="quilt: patch side (default exemplar/2, ≤ 32)")
    p.add_argument("--overlap", type=int, default=None, help="quilt: overlap (default patch/4)")
    p.add_argument("--tile", type=int, default=None, help="wang: tile side, even (default exemplar/2, ≤ 32)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_synth)


def _field_args(p):
    p.add_argument("--field", default="smooth", choices=("smooth", "tangents", "uv", "chart"),
                   help="with --mesh: the charts' directions chosen together, continuous across chart borders "
                        "(smooth, default; without --direction too), tangents (the mesh's own UV tangents as "
                        "the direction, carried onto new UVs), uv (without --direction: each chart's u axis) "
                        "or chart (each chart alone, as before)")
    p.add_argument("--layout", default="auto", choices=("auto", "unfold", "separate"),
                   help="with --mesh: neighbouring charts side by side in the synthesized canvas where their "
                        "border allows (unfold), or every chart apart (auto, default: unfold except for tile, "
                        "the baseline)")


def _register_coverage(sub):
    p = sub.add_parser("synth-coverage", help="(the coverage operator's worker) synthesize one object's coverage")
    p.add_argument("input", help="the BTF the object's material was made from")
    p.add_argument("--method", required=True, choices=("tile", "pixel", "quilt", "wang"))
    p.add_argument("--mode", default="atlas", choices=("atlas", "square"))
    p.add_argument("--mesh-npz", default=None, dest="mesh_npz", help="atlas: the object's mesh (save_mesh_npz)")
    p.add_argument("--size", type=int, nargs=2, default=None, metavar=("W", "H"))
    p.add_argument("--tileable", action="store_true")
    p.add_argument("--texel-mm", type=float, default=None, dest="texel_mm")
    p.add_argument("--unit-mm", type=float, default=1000.0, dest="unit_mm")
    p.add_argument("--direction", type=float, nargs=3, default=None)
    p.add_argument("--gutter", type=int, default=2)
    p.add_argument("--uv", default="auto", choices=("auto", "own", "repack", "xatlas"))
    _field_args(p)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    p.add_argument("--progress-json", action="store_true", dest="progress_json",
                   help="accepted for the job runner; events are always JSON lines")
    p.set_defaults(func=cmd_synth_coverage)
