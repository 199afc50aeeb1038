"""Texture synthesis of BTF coverage as ID maps (seed §4; issue 9 core).

Pure numpy (OpenCV-free); sits below ``render`` and ``shaders`` and imports neither.

An **ID map** is an int32 array ``(H_out, W_out, 2)`` holding, for every output texel, the source texel
``(x, y)`` of the sample (row 0 = top, like every image of the project). Every view, light and compressed
factor of the sample then follows that one map.

Methods (all compare texels in the appearance space of ``appearance.py``: the spatial factors of a
mean-free 8-component FMF, 8 × C = 24 numbers per RGB texel, in the ABRDF metric):

- ``tile``: the sample repeated (the baseline every figure is compared with);
- ``quilt``: Efros–Freeman quilting with the minimum-error boundary cut (``quilt.py``);
- ``pixel``: multi-resolution neighbourhood matching with k-coherence (``pixel.py``);
- ``wang``: 16 quilted Wang tiles picked per cell by an integer hash (``wang.py``).

Each has a toroidal option (``tileable``): the output joins itself seamlessly when repeated.
"""
from __future__ import annotations

import time

import numpy as np

from ..errors import BTFError, check_alloc, check_dims
from . import metrics
from .appearance import appearance_space

__all__ = ["METHODS", "appearance_space", "check_request", "default_params", "figures", "lookup", "synthesize",
           "tile_map"]

METHODS = ("tile", "quilt", "pixel", "wang")
MAX_OUTPUT_TEXELS = 1 << 26        # 8192²: an ID map of 512 MiB; beyond it refuse before allocating
MAX_PIXEL_OUTPUT_TEXELS = 1 << 22  # 2048²: pixel synthesis's sequential coarse scan grows with the output


def tile_map(h, w, out_h, out_w):
    """The tiling baseline: source ``(y mod h, x mod w)``; int32 ``(out_h, out_w, 2)`` (y, x)."""
    yy, xx = np.meshgrid(np.arange(out_h) % h, np.arange(out_w) % w, indexing="ij")
    return np.stack([yy, xx], -1).astype(np.int32)


def default_params(method, h, w):
    """Default parameters of ``method`` for an ``h × w`` exemplar."""
    side = min(h, w)
    if method == "quilt":
        p = max(4, min(32, side // 2))
        return {"patch": p, "overlap": max(1, p // 4)}
    if method == "pixel":
        return {"radius": 2, "k": 4, "passes": 2, "kappa": 1.0}
    if method == "wang":
        return {"tile": max(4, min(32, side // 2) // 2 * 2)}
    return {}


def check_request(h, w, out_w, out_h, method, params, path=None, tileable=False):
    """Refuse an impossible request (bad sizes, exemplar too small for the method) before any work."""
    if method not in METHODS:
        raise BTFError(f"unknown synthesis method {method!r}; choose from {', '.join(METHODS)}", path)
    check_dims(path, output_width=out_w, output_height=out_h)
    if int(out_w) * int(out_h) > MAX_OUTPUT_TEXELS:
        raise BTFError(f"output {out_w}×{out_h} exceeds {MAX_OUTPUT_TEXELS:,} texels", path)
    # the ID map, its float copy for the EXR, the preview and the side-by-side comparison (float32 RGB)
    check_alloc(int(out_w) * int(out_h) * 64, path, "the ID map, its preview and comparison")
    side = min(h, w)
    if method == "quilt":
        p, ov = int(params["patch"]), int(params["overlap"])
        if p > side or p < 2 or not 0 < ov < p:
            raise BTFError(f"the exemplar ({w}×{h}) is smaller than the {p}-texel quilting patch (or the "
                           f"overlap {ov} is not within 1..patch-1)", path)
        if tileable and min(int(out_w), int(out_h)) < p:
            raise BTFError(f"a tileable quilt needs an output of at least one patch ({p}) per side, "
                           f"got {out_w}×{out_h}", path)
    elif method == "pixel":
        nb = 2 * int(params["radius"]) + 1
        if side < nb + 2:
            raise BTFError(f"the exemplar ({w}×{h}) is smaller than pixel synthesis needs for {nb}×{nb} "
                           f"neighbourhoods ({nb + 2}×{nb + 2})", path)
        if int(out_w) * int(out_h) > MAX_PIXEL_OUTPUT_TEXELS:
            raise BTFError(f"pixel synthesis scans its coarsest level texel by texel: an output of {out_w}×{out_h} "
                           f"is beyond its {MAX_PIXEL_OUTPUT_TEXELS:,} texels (2048²); use quilt or wang", path)
        if int(h) * int(w) > 256 * 256:
            raise BTFError(f"pixel synthesis precomputes k-coherence over all exemplar pairs (O(n²)); an "
                           f"exemplar of {w}×{h} is too large (at most 256² texels: crop it)", path)
    elif method == "wang":
        t = int(params["tile"])
        if t > side or t < 4 or t % 2:
            raise BTFError(f"the exemplar ({w}×{h}) is smaller than the {t}-texel Wang tile (tiles need an "
                           f"even side ≥ 4)", path)
        if tileable and (int(out_w) % t or int(out_h) % t):
            raise BTFError(f"a tileable Wang output needs a size that is a multiple of the tile ({t}), got "
                           f"{out_w}×{out_h}", path)


def synthesize(E, method, out_w, out_h, tileable=False, seed=0, path=None, **params):
    """Synthesize an ID map from appearance image ``E`` ``(h, w, D)`` float.

    Returns a dict: ``idmap`` int32 ``(out_h, out_w, 2)`` source ``(x, y)``, ``seconds`` (synthesis time),
    ``params`` (those used), and for ``wang`` the ``tiles`` object (``wang.WangTiles``) too.
    """
    h, w = E.shape[:2]
    p = dict(default_params(method, h, w))
    p.update({k: v for k, v in params.items() if v is not None})
    check_request(h, w, out_w, out_h, method, p, path, tileable)
    out = {"params": p}
    t0 = time.perf_counter()
    if method == "tile":
        S = tile_map(h, w, out_h, out_w)
    elif method == "quilt":
        from .quilt import quilt
        S = quilt(E, out_h, out_w, patch=p["patch"], overlap=p["overlap"], tileable=tileable, rng=seed)
    elif method == "pixel":
        from .pixel import pixel_synthesis
        S = pixel_synthesis(E, out_h, out_w, radius=p["radius"], k=p["k"], passes=p["passes"],
                            kappa=p["kappa"], tileable=tileable, rng=seed)
    else:
        from .wang import build_wang_tiles
        T = int(p["tile"])
        tiles = build_wang_tiles(E, T, rng=seed)
        period = None
        if tileable:
            if out_w % T or out_h % T:
                raise BTFError(f"a tileable Wang output needs a size that is a multiple of the tile ({T})", path)
            period = (out_w // T, out_h // T)
        S = tiles.idmap(out_h, out_w, period=period)
        out["tiles"] = tiles
    out["seconds"] = time.perf_counter() - t0
    if S.min() < 0 or S[..., 0].max() >= h or S[..., 1].max() >= w:
        raise AssertionError("synthesis produced an out-of-range source texel")   # a bug, never bad input
    out["idmap"] = np.ascontiguousarray(S[..., ::-1]).astype(np.int32)
    return out


def figures(E, idmap_xy, tileable=False):
    """Quality figures (``metrics.all_figures``) of an ID map given as source ``(x, y)``."""
    return metrics.all_figures(E, np.ascontiguousarray(idmap_xy[..., ::-1]), wrap=tileable)


def lookup(image, idmap_xy):
    """Dependent lookup: ``image`` ``(h, w, C)`` read through ``idmap_xy`` ``(H, W, 2)`` -> ``(H, W, C)``.

    Float maps are rounded to the nearest texel (a closest fetch) and clamped into range.
    """
    m = np.asarray(idmap_xy)
    if m.dtype.kind == "f":
        m = np.floor(m + 0.5)
    x = np.clip(m[..., 0].astype(np.int64), 0, image.shape[1] - 1)
    y = np.clip(m[..., 1].astype(np.int64), 0, image.shape[0] - 1)
    return image[y, x]
