"""``synth --mesh``: coverage of a mesh's UV atlas from any BTF the project opens (issue 9 §2, §4).

``run_surface_synth`` writes, atomically, into one folder:

- ``idmap.exr``: the atlas-sized ID map (R = source x, G = source y, row 0 = top), every texel in range;
  over own UVs with a direction that turns some chart also A = the frame angle α (float32 radians, the
  chart's frame angle on its texels and gutters, 0 beyond): the content is rotated by α there (a mirrored
  chart's also flipped, and its frame angle −α), so the renderers turn the angular frame by it too
  (``charts`` docstring, steps 6 and 7). Without A (every other case) α = 0;
  ``synth.json`` ``idmap.frame_rotation`` says which;
- ``charts.npy``: int32 ``(H, W)`` chart of every texel (gutters included, -1 beyond them);
- ``atlas.obj`` (the mesh with the UVs the map is laid on, one ``vt`` per face corner) and ``uv.npy``
  (float32 ``(F, 3, 2)``, the same UVs per face corner, in the mesh's face order);
- ``preview.png`` (the frontal view and light through the map; black beyond the gutters), ``compare.png``
  (tiling over the same charts, left, beside the method, right);
- ``synth.json``: method, parameters, the atlas (generator, size, texels per mm, coverage), direction,
  per-chart figures (faces, texels, areas, angle, seam energy, canvas group) and the seam report of the
  method, of tiling through the same layout (``tile_seams``) and of the sample tiled over the atlas's UVs
  with no synthesis (``plain_tile_seams``: the material before synthesis), the direction field
  (``field``, ``layout``, ``joins`` [chart, chart, border length, spread], ``direction_jumps`` and, for the
  sample's x along every chart's u, ``plain_direction_jumps``: ``field.border_jumps`` without per-edge
  data), and the canvas figures (coherence, seam energy, repetition) beside tiling's.
"""
from __future__ import annotations

import json
import os
import time

import numpy as np

from ..errors import BTFError
from . import atlas as A
from . import charts as C


def sample_texel_mm(src):
    """The sample's texel size in mm from its metadata (``texel_mm``; a Bonn header's ``ppmm``), or None."""
    meta = getattr(src, "meta", {}) or {}
    for v in (meta.get("texel_mm"),):
        try:
            if v is not None and float(v) > 0 and np.isfinite(float(v)):
                return float(v)
        except (TypeError, ValueError):
            pass
    bonn = meta.get("bonn") if isinstance(meta.get("bonn"), dict) else {}
    try:
        ppmm = float(bonn.get("ppmm", 0.0) or 0.0)
    except (TypeError, ValueError):
        ppmm = 0.0
    return 1.0 / ppmm if ppmm > 0 and np.isfinite(ppmm) else None


def run_surface_synth(path, mesh, method, out, texel_mm=None, size=None, unit_mm=1000.0, direction=None,
                      gutter=C.DEFAULT_GUTTER, seed=0, components=8, params=None, whiten=False, log=None,
                      progress=None, uv_mode="auto", keep_handedness=True, field="smooth", layout="auto"):
    """Synthesize coverage of ``mesh`` (an ``atlas.Mesh`` or an OBJ path) from the BTF at ``path`` into ``out``.

    ``texel_mm`` (mm per sample texel on the surface; default: the sample's metadata) or ``size`` (W, H)
    sets the atlas resolution; ``direction`` (world (3,)) orients the sample's x axis, else the UV u axis;
    ``uv_mode`` (``charts.prepare_atlas``): auto | own | repack | xatlas. ``keep_handedness=False``: mirrored
    charts as before they were handled (``charts.synthesize_atlas``; only to measure that error).
    ``field``: the charts' directions chosen together, continuous across chart borders (``"smooth"``, the
    default: also without a direction; ``field.chart_field``), ``"tangents"`` (the direction is the mesh's
    own UV tangent ∂P/∂u face by face, ``charts.face_tangents``, carried onto new UVs), ``"uv"`` (without a
    direction each chart's u
    axis), or None (each chart alone, as before issue 22). ``layout``: ``"unfold"`` (neighbouring charts
    side by side in the synthesized canvas where their border allows, ``charts.unfold_layout``),
    ``"separate"``, or ``"auto"`` (default: unfold for the synthesis methods, separate for ``tile``, the
    sample repeated chart by chart as the baseline has always been). The tiling baseline of the report is
    always tiling over the charts apart (``tile_seams``), beside plain tiling over the UVs.
    ``progress(fraction, text)`` is called between stages. Returns the ``synth.json`` dict. Everything
    refusable (mesh, sizes, method parameters) is refused before the appearance space is computed;
    nothing is written on error.
    """
    from .. import synth
    from ..data.btf import atomic_dir
    from ..formats import open_btf
    from ..fileio.imageio import write_exr, write_png
    from .preview import display as _display, frontal_image
    log = log or (lambda m: None)
    progress = progress or (lambda f, t: None)
    params = dict(params or {})
    if method not in synth.METHODS:
        raise BTFError(f"unknown synthesis method {method!r}; choose from {', '.join(synth.METHODS)}", path)
    if isinstance(mesh, (str, os.PathLike)):
        mesh = A.read_obj(mesh)
    A.check_mesh(mesh)
    src = open_btf(path)
    h, w = int(src.height), int(src.width)
    if texel_mm is None and size is None:
        texel_mm = sample_texel_mm(src)
        if texel_mm is None:
            raise BTFError("the sample records no physical size: give --texel-mm (mm per sample texel on the "
                           "surface) or --size", path)
    if direction is not None:
        d = np.asarray(direction, dtype=np.float64).reshape(-1)
        if d.size != 3 or not np.all(np.isfinite(d)) or not np.any(d):
            raise BTFError(f"the direction must be a nonzero finite X Y Z vector, got {list(direction)}", path)
    if layout == "auto":
        layout = "separate" if method == "tile" else "unfold"
    named = None if direction is None else [float(x) for x in direction]
    if field == "tangents":
        # the mesh's own UV tangents as the direction, carried onto whatever UVs the atlas gets (xatlas,
        # repacked islands) and smoothed across the charts where they give none
        if direction is not None:
            raise BTFError("give --direction or --field tangents, not both", path)
        if mesh.uvs is None:
            raise BTFError("--field tangents needs the mesh's own UVs", mesh.path)
        direction, field, named = C.face_tangents(mesh), "smooth", "mesh UV tangents"
    progress(0.02, "atlas")
    m, (W, H), ainfo = C.prepare_atlas(mesh, texel_mm=texel_mm, size=size, unit_mm=unit_mm, padding=max(1, gutter),
                                       uv_mode=uv_mode, direction=direction, field=field)
    p = dict(synth.default_params(method, h, w))
    p.update({k: v for k, v in params.items() if v is not None})
    # the canvas is about the atlas's size; its own size is checked again once the charts are packed
    synth.check_request(h, w, W, H, method, p, path, False)
    log(f"atlas {W}×{H} ({ainfo['generator']}), {ainfo['texels_per_mm']:.4g} texels/mm")
    progress(0.1, "appearance space")
    t0 = time.perf_counter()
    E, space = synth.appearance_space(src, components=components, whiten=whiten)
    t_space = time.perf_counter() - t0
    progress(0.4, f"{method} over the charts")
    # own UVs are never turned, so their content is rotated by α and the frame must follow (turned UVs: α ≈ 0)
    res = C.synthesize_atlas(E, m, W, H, method=method, direction=direction, gutter=gutter, seed=seed,
                             path=path, rotate_frame=ainfo["uv_mode"] == "own", keep_handedness=keep_handedness,
                             field=field, layout=layout, **p)
    frame_rotation = bool(np.any(res["frame_angle"] != 0))
    progress(0.75, "tiling baseline")
    base = C.synthesize_atlas(E, m, W, H, method="tile", direction=direction, gutter=gutter, seed=seed, path=path,
                              raster=res["raster"], keep_handedness=keep_handedness, field=field)
    progress(0.85, "figures")
    cof = res["chart_of_face"]
    seams = C.seam_report(E, m, cof, res["idmap"])
    seams_tile = C.seam_report(E, m, cof, base["idmap"])
    # the sample tiled over the atlas's UVs as they are, no synthesis, no turn: what the material shows
    # before any synthesis (the UVs repeating the sample at its physical size)
    plain = np.stack(np.meshgrid(np.arange(W) % w, np.arange(H) % h), axis=-1).astype(np.int32)
    seams_plain = C.seam_report(E, m, cof, plain)
    seams_plain.pop("per_chart")
    from .field import border_jumps
    jumps = border_jumps(m, cof, W, H, res["uv_angles"])
    jumps_plain = border_jumps(m, cof, W, H, np.zeros(len(res["charts"])))
    for j in (jumps, jumps_plain):
        j.pop("per_edge", None)
    canvas = res["canvas"]["idmap"]
    figs = synth.figures(E, canvas)
    figs_tile = synth.figures(E, synth.synthesize(E, "tile", canvas.shape[1], canvas.shape[0])["idmap"])
    charts = res["charts"]
    for c in charts:
        c["seam_energy"] = seams["per_chart"].get(c["chart"])
        c["tile_seam_energy"] = seams_tile["per_chart"].get(c["chart"])
    seams.pop("per_chart")
    seams_tile.pop("per_chart")
    img, (iv, il) = frontal_image(src)
    white = max(float(np.percentile(img, 99.5)), 1e-6)
    covered = (res["chart"] >= 0)[..., None]
    prev = _display(synth.lookup(img, res["idmap"]), white) * covered
    tile_prev = _display(synth.lookup(img, base["idmap"]), white) * covered
    gap = np.ones((H, max(2, W // 64), 3), dtype=np.float32)
    ainfo.update(coverage=float(res["inside"].mean()), gutter_coverage=float(covered.mean()))
    report = {"input": os.fspath(path), "method": method, "size": [W, H], "tileable": False, "seed": int(seed),
              "params": res["params"], "appearance_space": space, "appearance_seconds": t_space,
              "seconds": res["seconds"], "tile_seconds": base["seconds"],
              "mesh": {"path": mesh.path, "faces": m.n_faces, "vertices": int(m.positions.shape[0])},
              "atlas": ainfo, "texel_mm": None if texel_mm is None else float(texel_mm),
              "direction": named,
              "gutter": res["gutter"], "canvas_size": res["canvas_size"], "charts": charts,
              "seams": seams, "tile_seams": seams_tile, "plain_tile_seams": seams_plain,
              "field": field, "layout": layout, "joins": [list(j) for j in res["joins"]],
              "direction_jumps": jumps, "plain_direction_jumps": jumps_plain,
              "figures": figs, "tile_figures": figs_tile,
              "preview": {"view": iv, "light": il, "white": white},
              "idmap": {"file": "idmap.exr", "channels": {"R": "source x", "G": "source y", **(
                        {"A": "frame angle α, radians, from the UV tangent T towards B = N × T (+u towards +v "
                              "on unmirrored charts)"} if frame_rotation else {})},
                        "origin": "top-left", "source_size": [w, h], "frame_rotation": frame_rotation},
              "files": {"charts": "charts.npy", "atlas_obj": "atlas.obj", "uv": "uv.npy"}}
    progress(0.95, "writing")
    with atomic_dir(out) as tmp:
        if frame_rotation:
            write_exr(os.path.join(tmp, "idmap.exr"),
                      np.concatenate([res["idmap"].astype(np.float32), res["frame_angle"][..., None]], -1),
                      channel_names=["R", "G", "A"])
        else:
            write_exr(os.path.join(tmp, "idmap.exr"), res["idmap"].astype(np.float32))
        np.save(os.path.join(tmp, "charts.npy"), res["chart"])
        np.save(os.path.join(tmp, "uv.npy"), m.uvs.astype(np.float32))
        A.write_obj(os.path.join(tmp, "atlas.obj"), m)
        write_png(os.path.join(tmp, "preview.png"), prev)
        write_png(os.path.join(tmp, "compare.png"), np.concatenate([tile_prev, gap, prev], axis=1))
        with open(os.path.join(tmp, "synth.json"), "w") as f:
            json.dump(report, f, indent=1)
    progress(1.0, "done")
    return report
