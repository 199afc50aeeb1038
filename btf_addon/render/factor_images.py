"""Compressed BTFs as images a shader can reconstruct (seed §5.3–5.4).

``write_factor_images(comp_or_btf, out_dir)`` rewrites any supported method
into ONE canonical linear form and writes it as OpenEXR images plus
``factors.json``; ``load_factor_images(out_dir).decode(...)`` is a numpy
emulation of exactly what the shader does with them (same texel fetches, same
lookups, same arithmetic order), so it is both the test of the layout and the
thing shader authors compare against.

Canonical form
--------------
For measured view ``iv``, measured light ``il`` and texel ``x``, with model
channel ``d`` (``D`` = ``n_model_channels``, usually 3) and ``J`` terms::

    z_d(x; iv, il) = Σ_j  G[s, x, j*sg + (d if sg > 1 else 0)] · A[k(x), iv, il, j*sa + (d if sa > 1 else 0)]
    value(x; iv, il) = colour(z)            (see "colour" below; identity for RGB methods)

* ``G`` = spatial factors g_j(x), ``sg`` ∈ {1, D} scalars per term;
  ``A`` = angular factors h_j(v, l), ``sa`` ∈ {1, D} scalars per term.
* ``s`` = spatial set: ``set_mode`` "shared" → s = 0 (FMF, DFMF, PCMF),
  "view" → s = iv (PVMF: eigen-textures per view), "pair" → s = iv·NL + il
  (the raw table: every measured image is its own set, A ≡ scale).
* ``k(x)`` = cluster id (PCMF; 0 for everything else).
* Per-term scale (``spatial.term_scale``) is folded into A: G is divided by it so
  that max |G| = 4096 (half-float normal range 6e-5…65504 stays usable for both
  tiny and huge values), A is multiplied by it. The shader applies no scale.

Files (all OpenEXR, ZIP, linear data: load as Non-Color, alpha Channel Packed)
------------------------------------------------------------------------------
Pixel addressing everywhere: image row 0 is the TOP row (as ``BTF.slice``).
A texel (col, row) of a W×H image has its centre at Blender UV
``u = (col + 0.5)/W, v = 1 − (row + 0.5)/H`` and at OSL/OIIO ``texture(f, s, t)``
coordinates ``s = u, t = 1 − v = (row + 0.5)/H`` (OIIO's t = 0 is the top row;
Cycles' own OSL image node passes ``1 − v``). Integer fetches use
``"interp", "closest"`` in OSL / Closest in a node.

``spatial_gGG.exr`` (GG = 00, 01, …), ``spatial_gGG_mipM.exr`` (M = 1, 2, …)
    Spatial scalars p = 4·GG + c in channels c = R, G, B, A (unused = 0), half
    (or float with ``half=False``). Each file is an atlas of ``n_sets`` tiles of
    ``tile_w × tile_h`` (= the BTF's W × H at level 0, halved per MIP level), tile
    s at tile column ``s % tiles_x``, tile row ``s // tiles_x``: texel (x, y) of
    set s is pixel ``(col, row) = ((s % tiles_x)·tile_w + x, (s // tiles_x)·tile_h + y)``.
    With one set (FMF, DFMF, PCMF) the file is simply the texture.
    Texel (x, y) ↔ texture UV of the surface: ``u = (x + 0.5)/W, v = 1 − (y + 0.5)/H``.
    Filtering (``spatial.filter``): "bilinear" = filter G itself, periodic wrap
    (Blender Linear + Repeat, OSL "wrap","periodic"): ``fx = u·W − 0.5``,
    ``fy = (1 − v)·H − 0.5`` (row from top), taps ⌊f⌋ and ⌊f⌋+1 mod W/H. For atlas
    sets the shader must wrap inside the tile itself (4 closest fetches).
    "bilinear-per-corner" (clustered methods): evaluate the whole
    reconstruction at each of the 4 taps with that tap's cluster and blend the
    4 results with the bilinear weights (blending G across clusters is
    meaningless). MIP level M is the 2×2 box average of level M−1 (exact for
    linear methods); for clusters the 2×2 majority cluster and the mean G of
    the children in it. Levels stop when a side would be odd. (Separate files,
    not one tiled mipmapped EXR: the OpenEXR 3.3 Python binding takes one pixel
    array per channel, so it can declare MIPMAP_LEVELS but not supply them.)
``cluster.exr``, ``cluster_mipM.exr`` (PCMF only)
    float32 RGB, R = G = B = integer cluster id k(x); nearest filtering only.
``angular.exr``
    float32 RGBA. Angular scalars q = 4·QG + c (c = R, G, B, A; unused = 0),
    ``n_groups = ceil(J·sa/4)``. Block ``blk = k·n_groups + QG`` is an
    NV-row × NL-column table (row = view index, column = light index); blocks
    sit in a grid ``blocks_per_row`` wide:
    ``col = (blk % blocks_per_row)·NL + il``, ``row = (blk // blocks_per_row)·NV + iv``.
``lookup_view_index.exr``, ``lookup_view_weight.exr``, ``lookup_light_index.exr``, ``lookup_light_weight.exr``
    float32 RGB, N×N (``lookup.size``, default 255), NEAREST filtering: the 3
    nearest measured directions (indices, as exact float integers) and their
    barycentric weights (sum 1) of ``Sampling.interp_weights`` evaluated at the
    texel-centre direction (the light table of a cosine-included BTF: ``interp_weights(…, cosine=True)``,
    the cosine-free part interpolated, so its weights sum to about 1), except that the texel holding a measured direction
    stores that direction itself (indices (i, i, i), weights (1, 0, 0)), so
    measured pairs decode exactly. Hemi-octahedral map of a local direction
    ``d = (x, y, z)`` (z = normal, x = texture u, y = texture v; z clamped to ≥ 0)::

        p = (x, y) / (|x| + |y| + z);   a = p.x + p.y;   b = p.x − p.y     (a, b ∈ [−1, 1])
        u = (a + 1)/2, v = (b + 1)/2      → col = min(⌊u·N⌋, N−1), row = min(⌊(1 − v)·N⌋, N−1)

    (OSL: ``texture(f, u, 1 − v, "interp", "closest")``.) Texel centre →
    direction: ``a = 2(col + 0.5)/N − 1, b = 1 − 2(row + 0.5)/N,
    p = ((a + b)/2, (a − b)/2), z = 1 − |p.x| − |p.y|``, normalized.

``coverage_idmap.exr`` / ``coverage_wang.exr`` + ``coverage_wang_cells.exr`` (optional, ``coverage``)
    A synthesized ID map (``write_factor_images(..., coverage=DIR)`` or
    ``coverage_images.attach_coverage``): the UV square then addresses the map's output grid, and every
    spatial fetch below goes through it per corner (layout, Wang cells and the MIP rule in
    ``coverage_images``' docstring).

How the shader evaluates (exactly what ``LoadedFactors.decode_points`` does)
--------------------------------------------------------------------------
1. local view ``v`` and light ``l`` → lookup texels → (iv_a, wv_a), (il_b, wl_b), a, b = 0..2.
   (A light with l_z ≤ 0 contributes nothing; the shader skips it before the lookup.)
2. spatial taps at UV (bilinear, or 4 corners for clusters), cluster id k; with a coverage map the 4
   taps of its output grid, each mapped to its source texel.
3. for the 9 pairs with weight w = wv_a·wl_b > 0: fetch A(k, iv_a, il_b) (and for
   "view"/"pair" sets G of set s), z = Σ_j G·A, rgb = colour(z), sum w·rgb.
   For "shared" sets and a linear colour model this equals the cheaper
   ``Σ_j G_j · (Σ_pairs w·A_j)``: one spatial fetch per group, 9 angular ones.

Colour (``model.color``; applied per measured pair, before the 9-pair blend)
    "rgb": value = z. "linear": value = M·z + offset (YUV, YCoCg, PCA colour).
    "ylog-ratio" (Bonn DFMF colour model 11): Y = exp(z0) − ε, U = z1·(Y + ε),
    V = z2·(Y + ε), value = M·(Y, U, V). "exp" (log-RGB, model 12): value = exp(z) − ε.
    exp arguments are clamped to ±80.

Distant illumination (seed §5.5.3)
    ``env_factor_model(comp, env, world_to_local)`` folds an environment's
    per-measured-light irradiance ``E_l`` into the angular factors
    (``Γ_j(v) = (1/π) Σ_l h_j(v, l) E_l``) and returns a model with ONE measured
    light: written with ``write_factor_images`` it has exactly this layout, and the
    shader evaluates it like one more light (any light direction; the result is
    already radiance). Valid for surfaces whose local frame is ``world_to_local``
    (the plane); linear colour models only.

Values are the BTF's own (linear Rec. 709, reflectance units; ``cosine_included``
in the manifest says whether cos θ_l is already in them, else the shader
multiplies by it).
"""
from __future__ import annotations

import json
import math
import os
import stat
from dataclasses import dataclass, field

import numpy as np

from ..fileio import schema
from ..data.btf import atomic_dir, read_manifest
from ..errors import BTFError, check_alloc
from ..fileio.safeio import sha256_file as _sha256
from ..fileio.imageio import read_exr, write_exr
from ..data.sampling import Sampling, octa_encode, octa_texel, octa_texel_dirs  # noqa: F401 (this module's public names too)
from . import coverage_images

FORMAT = "btf_addon-factor-images"
MANIFEST = "factors.json"
# odd: the normal (θ = 0, a measured view of every sampling) falls on a texel centre, not a corner
# of 4; 255² halves the lookup error of 128² at unmeasured directions (measured: 1.19 % -> 0.59 % rel.
# RMSE against exact barycentric interpolation, UBO2003, a smooth lobe) for 0.8 MB per image
LOOKUP_SIZE = 255
# G is scaled so max |G| = this: far below half's 65504 (bilinear/box filters never
# exceed the max), and values down to 1.5e-8 × max stay normal half numbers.
HALF_TARGET_MAX = 4096.0
MAX_TEXTURE_SIDE = 16384      # GPU texture limit (EEVEE); OIIO takes more, but a node group must load it
COLOR_MODELS = ("rgb", "linear", "ylog-ratio", "exp")
SET_MODES = ("shared", "view", "pair")


# ---------------------------------------------------------------------------
# the canonical form
# ---------------------------------------------------------------------------

@dataclass
class FactorModel:
    """Canonical linear form (see the module docstring).

    Attributes
    ----------
    spatial : float32 (S, H, W, J*sg)      G, row 0 = top
    angular : float32 (K, NV, NL, J*sa)    A
    n_terms, sg, sa, n_model_channels : int
    set_mode : "shared" | "view" | "pair"
    clusters : int32 (H, W) or None
    color : dict (``model`` in COLOR_MODELS, plus its parameters)
    """

    spatial: np.ndarray
    angular: np.ndarray
    n_terms: int
    sg: int
    sa: int
    n_model_channels: int
    views: Sampling
    lights: Sampling
    set_mode: str = "shared"
    clusters: np.ndarray | None = None
    color: dict = field(default_factory=lambda: {"model": "rgb"})
    channels: tuple = ("R", "G", "B")
    cosine_included: bool = True
    method: str = "raw"
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        S, H, W, P = self.spatial.shape
        K, NV, NL, Q = self.angular.shape
        D = self.n_model_channels
        if self.sg not in (1, D) or self.sa not in (1, D):
            raise BTFError(f"factor model: sg={self.sg}, sa={self.sa} must be 1 or {D}")
        if P != self.n_terms * self.sg or Q != self.n_terms * self.sa:
            raise BTFError(f"factor model: {P} spatial / {Q} angular scalars for {self.n_terms} terms")
        if NV != len(self.views) or NL != len(self.lights):
            raise BTFError("factor model: angular table does not match the samplings")
        if self.set_mode not in SET_MODES:
            raise BTFError(f"unknown set mode {self.set_mode!r}")
        want_s = {"shared": 1, "view": NV, "pair": NV * NL}[self.set_mode]
        if S != want_s:
            raise BTFError(f"set mode {self.set_mode} needs {want_s} spatial sets, got {S}")
        if self.clusters is not None:
            if self.clusters.shape != (H, W):
                raise BTFError("cluster map shape differs from the texture")
            if self.clusters.min() < 0 or self.clusters.max() >= K:
                raise BTFError(f"cluster ids outside 0..{K - 1}")
        elif K != 1:
            raise BTFError(f"{K} angular tables but no cluster map")
        if self.color.get("model") not in COLOR_MODELS:
            raise BTFError(f"unknown colour model {self.color.get('model')!r}")

    @property
    def height(self):
        return self.spatial.shape[1]

    @property
    def width(self):
        return self.spatial.shape[2]

    def set_index(self, iv, il):
        if self.set_mode == "shared":
            return np.zeros_like(iv)
        if self.set_mode == "view":
            return iv
        return iv * len(self.lights) + il

    def decode_measured(self, iv, il, texels=None):
        """Direct evaluation at measured pairs: float32 (N, T, C), like ``Compressed.decode_measured``."""
        iv = np.asarray(iv, dtype=np.int64).ravel()
        il = np.asarray(il, dtype=np.int64).ravel()
        flat = self.spatial.reshape(self.spatial.shape[0], -1, self.spatial.shape[3])
        t = np.arange(flat.shape[1]) if texels is None else np.asarray(texels, dtype=np.int64)
        k = np.zeros(len(t), np.int64) if self.clusters is None else self.clusters.reshape(-1)[t]
        s = self.set_index(iv, il)
        g = flat[s][:, t]                                   # (N, T, P)
        a = self.angular[k[None, :], iv[:, None], il[:, None]]  # (N, T, Q)
        return apply_color(contract(g, a, self.n_terms, self.sg, self.sa, self.n_model_channels),
                           self.color)


def contract(g, a, J, sg, sa, D):
    """z_d = Σ_j g[j*sg + d·(sg>1)] · a[j*sa + d·(sa>1)]: (..., J*sg), (..., J*sa) -> (..., D)."""
    g = np.asarray(g, dtype=np.float32).reshape(g.shape[:-1] + (J, sg))
    a = np.asarray(a, dtype=np.float32).reshape(a.shape[:-1] + (J, sa))
    return np.einsum("...jd,...jd->...d", np.broadcast_to(g, g.shape[:-1] + (D,)),
                     np.broadcast_to(a, a.shape[:-1] + (D,)))


def apply_color(z, color):
    """Model channels ``(..., D)`` -> output channels, per ``color`` (see the module docstring)."""
    m = color["model"]
    if m == "rgb":
        return z.astype(np.float32, copy=False)
    if m == "linear":
        M = np.asarray(color["matrix"], dtype=np.float32)
        off = np.asarray(color.get("offset", [0.0] * M.shape[0]), dtype=np.float32)
        return (z @ M.T + off).astype(np.float32)
    eps = np.float32(color.get("eps", 1e-5))
    if m == "exp":
        return (np.exp(np.clip(z, -80.0, 80.0)) - eps).astype(np.float32)
    M = np.asarray(color["matrix"], dtype=np.float32)
    y = np.exp(np.clip(z[..., 0], -80.0, 80.0)) - eps        # ±80: exp stays finite in float32
    yuv = np.stack([y, z[..., 1] * (y + eps), z[..., 2] * (y + eps)], axis=-1)
    return (yuv @ M.T).astype(np.float32)


# ---------------------------------------------------------------------------
# method adapters: Compressed / BTF -> FactorModel
# ---------------------------------------------------------------------------

ADAPTERS: dict = {}


def register_adapter(method):
    def deco(fn):
        ADAPTERS[method] = fn
        return fn
    return deco


RAW_MAX_BYTES = 256 << 20


def raw_model(src):
    """The raw table of any BTF source: every measured image is its own spatial set ("pair" mode)."""
    nv, nl = src.n_views, src.n_lights
    h, w, c = src.height, src.width, src.n_channels
    need = nv * nl * h * w * c * 4
    if need > RAW_MAX_BYTES:
        raise BTFError(f"the raw table is for tiny BTFs ({need >> 20} MiB as float32); compress it first",
                       src.meta.get("path"))
    sp = src.decode_all().reshape(nv * nl, h, w, c)
    method = src.method or "raw"
    params = dict(src.params) if src.method else {}
    return FactorModel(np.asarray(sp, dtype=np.float32), np.ones((1, nv, nl, 1), np.float32),
                       n_terms=1, sg=c, sa=1, n_model_channels=c, views=src.views,
                       lights=src.lights, set_mode="pair", channels=tuple(src.channels),
                       cosine_included=src.cosine_included, method=method, params=params)


def _common(comp):
    return dict(views=comp.views, lights=comp.lights, channels=tuple(comp.channels),
                cosine_included=bool(comp.cosine_included), method=comp.method, params=dict(comp.params))


def _grey_angular(h, nv, nl):
    """(n_pairs, J) -> (1, nv, nl, J)."""
    return np.asarray(h, dtype=np.float32).reshape(1, nv, nl, -1)


@register_adapter("fmf")
def _fmf(comp):
    from ..compress import quant as qz
    nv, nl, C = len(comp.views), len(comp.lights), comp.n_channels
    H, W = comp.height, comp.width
    h = qz.angular(comp.arrays, "")                      # (n_pairs, K)
    g, o = qz.spatial(comp.arrays, "")                   # (H·W·C, K), (H·W·C,) | None
    K = h.shape[1]
    G = g.reshape(H * W, C, K).transpose(0, 2, 1).reshape(1, H, W, K * C)
    A = _grey_angular(h, nv, nl)
    if o is not None:                                    # the quantizer's bias: one more term, A ≡ 1
        G = np.concatenate([G, o.reshape(1, H, W, C)], axis=-1)
        A = np.concatenate([A, np.ones((1, nv, nl, 1), np.float32)], axis=-1)
        K += 1
    return FactorModel(G.astype(np.float32), A, n_terms=K, sg=C, sa=1, n_model_channels=C, **_common(comp))


@register_adapter("pvmf")
def _pvmf(comp):
    from ..compress import quant as qz
    nv, nl, C = len(comp.views), len(comp.lights), comp.n_channels
    H, W = comp.height, comp.width
    h = qz.angular(comp.arrays, "")                      # (nv, nl, K)
    g, o = qz.spatial(comp.arrays, "")                   # (H·W·C, nv, K), (H·W·C, nv) | None
    K = h.shape[-1]
    G = g.reshape(H * W, C, nv, K).transpose(2, 0, 3, 1).reshape(nv, H, W, K * C)
    A = np.asarray(h, dtype=np.float32).reshape(1, nv, nl, K)
    if o is not None:
        G = np.concatenate([G, o.reshape(H * W, C, nv).transpose(2, 0, 1).reshape(nv, H, W, C)], axis=-1)
        A = np.concatenate([A, np.ones((1, nv, nl, 1), np.float32)], axis=-1)
        K += 1
    return FactorModel(G.astype(np.float32), A, n_terms=K, sg=C, sa=1, n_model_channels=C,
                       set_mode="view", **_common(comp))


@register_adapter("pcmf")
def _pcmf(comp):
    from ..compress import quant as qz
    nv, nl, C = len(comp.views), len(comp.lights), comp.n_channels
    H, W = comp.height, comp.width
    h = qz.dequantize(comp.arrays["h"])                  # (K_clusters, n_pairs, K')
    g, o = qz.spatial(comp.arrays, "")                   # (T, C, K'), (T, C) | None
    Kc, _, K = h.shape
    G = np.asarray(g, dtype=np.float32).transpose(0, 2, 1).reshape(1, H, W, K * C)
    A = np.asarray(h, dtype=np.float32).reshape(Kc, nv, nl, K)
    if o is not None:
        G = np.concatenate([G, np.asarray(o, np.float32).reshape(1, H, W, C)], axis=-1)
        A = np.concatenate([A, np.ones((Kc, nv, nl, 1), np.float32)], axis=-1)
        K += 1
    labels = np.asarray(comp.arrays["labels"]).astype(np.int32).reshape(H, W)
    return FactorModel(G, A, n_terms=K, sg=C, sa=1, n_model_channels=C, clusters=labels, **_common(comp))


@register_adapter("tensor")
def _tensor(comp):
    nv, nl, C = len(comp.views), len(comp.lights), comp.n_channels
    H, W = comp.height, comp.width
    a = comp.arrays
    mv = comp._ang("uv", slice(None))                    # (nv, r_v) dequantized
    ml = comp._ang("ul", slice(None))                    # (nl, r_l)
    # h_j(v, l) = Σ_bc Z[j, b, c] U_v[v, b] U_l[l, c]: the whole angular table, then one dot product
    A = np.einsum("jbc,vb,lc->vlj", a["core"].astype(np.float64), mv, ml).astype(np.float32)[None]
    ut = a["ut"].astype(np.float32) * a["ut_s"]          # (H·W·C, r_t)
    K = ut.shape[1]
    G = ut.reshape(H * W, C, K).transpose(0, 2, 1).reshape(1, H, W, K * C)
    return FactorModel(G, A, n_terms=K, sg=C, sa=1, n_model_channels=C, **_common(comp))


def _dfmf_color(model, d, path=None):
    from ..compress.bonn_models import EPS, YCOCG2RGB, YUV2RGB
    eps = float(d.get("epsilon", EPS))
    if model == 0:
        return {"model": "rgb"}
    if model == 1:
        return {"model": "linear", "matrix": YUV2RGB.tolist(), "offset": [0.0, 0.0, 0.0]}
    if model == 3:
        T = np.asarray(d["color_transform"], dtype=np.float64).reshape(3, 3)
        return {"model": "linear", "matrix": T.T.tolist(),
                "offset": np.asarray(d["color_mean"], dtype=np.float64).reshape(3).tolist()}
    if model == 4:
        return {"model": "linear", "matrix": YCOCG2RGB.tolist(), "offset": [0.0, 0.0, 0.0]}
    if model == 11:
        return {"model": "ylog-ratio", "matrix": YUV2RGB.tolist(), "eps": eps}
    if model == 12:
        return {"model": "exp", "eps": eps}
    raise BTFError(f"DFMF colour model {model} has no factor-image layout (supported 0, 1, 3, 4, 11, 12)", path)


def _from_dfmf_factors(comp):
    """Per-channel factorizations (our DFMF, Bonn DFMF/FMF): ``dfmf_factors()`` -> sg = 1, sa = 3."""
    d = comp.dfmf_factors()
    nv, nl, C = len(comp.views), len(comp.lights), comp.n_channels
    H, W = comp.height, comp.width
    if C != 3:
        raise BTFError(f"{comp.method}: per-channel factors need 3 channels, got {C}")
    Us = [np.asarray(u, dtype=np.float32) for u in d["U"]]
    Ss = [np.asarray(s, dtype=np.float32) for s in d["SxV"]]
    J = sum(u.shape[1] for u in Us)
    G = np.zeros((1, H, W, J), np.float32)
    A = np.zeros((1, nv, nl, J * 3), np.float32)
    j = 0
    for ch, (U, S) in enumerate(zip(Us, Ss)):
        k = U.shape[1]
        G[0, ..., j:j + k] = S.reshape(H, W, k)
        A[0][..., np.arange(j, j + k) * 3 + ch] = U.reshape(nv, nl, k)   # zero in the other channels
        j += k
    color = _dfmf_color(int(d["color_model"]), d, getattr(comp, "path", None))
    return FactorModel(G, A, n_terms=J, sg=1, sa=3, n_model_channels=3, color=color, **_common(comp))


for _m in ("dfmf", "bonn-dfmf", "bonn-fmf"):
    register_adapter(_m)(_from_dfmf_factors)


@register_adapter("bonn-pvf")
def _bonn_pvf(comp):
    """A Bonn PVF file (per view v: value = W_v · C_vᵀ + M_v) as per-view spatial sets.

    Layout "lights" (C_v rows light·nC + channel, W_v per texel): grey spatial W_v, per-channel angular
    C_v (sg 1, sa C). Layout "texels" (C_v rows texel·nC + channel, W_v per light): per-channel spatial,
    grey angular (sg C, sa 1). The mean M_v is one more term (its other factor ≡ 1). Views with fewer
    components are padded with zero terms; a file mixing both layouts keeps per-channel factors on both sides.
    """
    nv, nl, C = len(comp.views), len(comp.lights), comp.n_channels
    H, W = comp.height, comp.width
    T = H * W
    layouts = comp.params["layout"]
    sg = C if "texels" in layouts else 1
    sa = C if "lights" in layouts else 1
    J = max(int(comp.arrays[f"C{v}"].shape[1]) for v in range(nv)) + 1
    check_alloc((nv * T * J * sg + nv * nl * J * sa) * 4, getattr(comp, "path", None), "the PVF factor images")
    G = np.zeros((nv, T, J, sg), np.float32)
    A = np.zeros((1, nv, nl, J, sa), np.float32)
    for v in range(nv):
        Cv = np.asarray(comp.arrays[f"C{v}"], np.float32)
        Wv = np.asarray(comp.arrays[f"W{v}"], np.float32)
        Mv = np.asarray(comp.arrays[f"M{v}"], np.float32)
        k = Cv.shape[1]
        if layouts[v] == "lights":
            G[v, :, :k, :] = Wv[:, :, None]
            A[0, v, :, :k, :] = Cv.reshape(nl, C, k).transpose(0, 2, 1)
            G[v, :, J - 1, :] = 1.0
            A[0, v, :, J - 1, :] = Mv.reshape(nl, C)
        else:
            G[v, :, :k, :] = Cv.reshape(T, C, k).transpose(0, 2, 1)
            A[0, v, :, :k, :] = Wv[:, :, None]
            G[v, :, J - 1, :] = Mv.reshape(T, C)
            A[0, v, :, J - 1, :] = 1.0
    return FactorModel(G.reshape(nv, H, W, J * sg), A.reshape(1, nv, nl, J * sa), n_terms=J, sg=sg, sa=sa,
                       n_model_channels=C, set_mode="view", **_common(comp))


def to_factor_model(obj, raw=False):
    """A FactorModel for a BTF (raw table), a Compressed with an adapter, or a FactorModel."""
    if isinstance(obj, FactorModel):
        return obj
    method = getattr(obj, "method", None)
    if raw or method in (None, "raw"):      # a measured table (method None) or the raw method
        return raw_model(obj)
    fn = ADAPTERS.get(method)
    if fn is None:
        raise BTFError(f"no factor-image layout for method {method!r} "
                       f"(supported: raw, {', '.join(sorted(ADAPTERS))})")
    return fn(obj)


# ---------------------------------------------------------------------------
# distant illumination (seed §5.5.3, eq. 28–30): the light sum done once
# ---------------------------------------------------------------------------

def _fold_linear_color(m):
    """A model with a linear colour model -> the same values with colour "rgb"."""
    c = m.color
    if c["model"] == "rgb":
        return m
    if c["model"] != "linear":
        raise BTFError(f"{m.method}: the precomputed environment needs a linear colour model, not "
                       f"{c['model']!r} (light the surface with directional lights instead)")
    M = np.asarray(c["matrix"], dtype=np.float64)
    off = np.asarray(c.get("offset", [0.0] * M.shape[0]), dtype=np.float64)
    S, H, W, _ = m.spatial.shape
    K, NV, NL, _ = m.angular.shape
    J, D = m.n_terms, m.n_model_channels
    if m.sg == D:       # fold M into the spatial factors: G'_{j,c} = Σ_d M_cd G_{j,d}
        G = np.einsum("cd,shwjd->shwjc", M, m.spatial.reshape(S, H, W, J, D)).reshape(S, H, W, J * D)
        A, sg, sa = m.angular, D, m.sa
    else:               # sa == D: fold M into the angular factors
        G, sg, sa = m.spatial, m.sg, D
        A = np.einsum("cd,kvljd->kvljc", M, m.angular.reshape(K, NV, NL, J, D)).reshape(K, NV, NL, J * D)
    if np.any(off != 0):   # the offset: one more term, G ≡ 1, A ≡ offset
        G = np.concatenate([G, np.ones((S, H, W, sg), G.dtype)], axis=-1)
        A = np.concatenate([A, np.broadcast_to(off if sa == D else off[:1], (K, NV, NL, sa))], axis=-1)
        J += 1
    return FactorModel(np.asarray(G, np.float32), np.asarray(A, np.float32), J, sg, sa, D, m.views, m.lights,
                       m.set_mode, m.clusters, {"model": "rgb"}, m.channels, m.cosine_included, m.method, m.params)


def env_factor_model(src, env, world_to_local=None, visibility=None):
    """The environment's contribution as a factor model with a single "light".

    For a surface whose local frame is ``world_to_local`` (rows = local x, y, z
    in world coordinates; identity for the ``plane`` scene) the distant
    illumination sum ``L(x, v) = (1/π) Σ_l BTF(x, v, l) E_l`` with
    ``E_l = envmap.binned_env(env, lights, world_to_local)`` is folded into the
    angular factors: ``Γ_j(v) = (1/π) Σ_l A_j(v, l) E_l`` (per colour channel).
    The result has one measured light (the normal), so its factor images decode,
    for ANY light direction, the radiance the environment reflects — one
    "light" evaluation per shading point however detailed the environment.
    Radiance units: ``reference.SUN_RADIANCE_FACTOR`` (1/π) is included.

    env : (H, W, 3) equirectangular radiance (Blender's mapping, see ``envmap``).
    visibility : optional (H, W) in [0, 1] (a constant shadowing of the sky).
    Needs a linear colour model (rgb / linear); raises BTFError otherwise.
    """
    from . import envmap
    m = _fold_linear_color(to_factor_model(src))
    S, H, W, P = m.spatial.shape
    K, NV, NL, _ = m.angular.shape
    J, D = m.n_terms, m.n_model_channels
    if D != 3:
        raise BTFError(f"{m.method}: the environment table needs 3 colour channels, got {D}")
    E = envmap.binned_env(env, m.lights, world_to_local, mode="interp", cosine=not m.cosine_included,
                          visibility=visibility, light_cosine=bool(m.cosine_included)) / math.pi                        # (NL, 3)
    one = Sampling.from_degrees([0.0], [0.0], name="env")
    A = m.angular.reshape(K, NV, NL, J, m.sa)
    if m.set_mode == "pair":
        # the raw table: G'_v(x) = Σ_l G_{v,l}(x) E_l per channel, one term, Γ ≡ 1
        G = np.einsum("vlhwc,lc->vhwc", m.spatial.reshape(NV, NL, H, W, m.sg)
                      * A[0, :, :, 0, :][:, :, None, None, :], E).astype(np.float32)
        return FactorModel(G, np.ones((1, NV, 1, 1), np.float32), 1, 3, 1, 3, m.views, one, "view", None,
                           {"model": "rgb"}, m.channels, True, m.method + "+env", dict(m.params, env=True))
    gamma = np.einsum("kvljs,lc->kvjc", A, E).reshape(K, NV, 1, J * 3) if m.sa == 1 else \
        np.einsum("kvljc,lc->kvjc", A, E).reshape(K, NV, 1, J * 3)
    return FactorModel(m.spatial, gamma.astype(np.float32), J, m.sg, 3, 3, m.views, one, m.set_mode, m.clusters,
                       {"model": "rgb"}, m.channels, True, m.method + "+env", dict(m.params, env=True))


# ---------------------------------------------------------------------------
# MIP levels
# ---------------------------------------------------------------------------


def _down_box(g):
    """(S, H, W, P) -> (S, H/2, W/2, P), 2×2 mean."""
    S, H, W, P = g.shape
    return g.reshape(S, H // 2, 2, W // 2, 2, P).mean(axis=(2, 4), dtype=np.float64).astype(np.float32)


def _down_cluster(g, k):
    """2×2 majority cluster (ties: smaller id) and the mean G of the children in it."""
    S, H, W, P = g.shape
    kk = k.reshape(H // 2, 2, W // 2, 2).transpose(0, 2, 1, 3).reshape(H // 2, W // 2, 4)
    gg = g.reshape(S, H // 2, 2, W // 2, 2, P).transpose(0, 1, 3, 2, 4, 5).reshape(S, H // 2, W // 2, 4, P)
    counts = (kk[..., :, None] == kk[..., None, :]).sum(-1)          # (h, w, 4): how many share child i's id
    # most common, then smallest id
    score = counts * (1 << 20) - kk
    pick = np.take_along_axis(kk, np.argmax(score, axis=-1)[..., None], -1)[..., 0]
    m = (kk == pick[..., None]).astype(np.float32)
    gm = (gg * m[None, ..., None]).sum(3) / m.sum(-1)[None, ..., None]
    return gm.astype(np.float32), pick.astype(np.int32)


def _mip_chain(model, levels):
    gs, ks = [model.spatial], [model.clusters]
    for _ in range(1, levels):
        if model.clusters is None:
            gs.append(_down_box(gs[-1]))
            ks.append(None)
        else:
            g, k = _down_cluster(gs[-1], ks[-1])
            gs.append(g)
            ks.append(k)
    return gs, ks


# ---------------------------------------------------------------------------
# direction lookup (hemi-octahedral map)
# ---------------------------------------------------------------------------

def lookup_tables(sampling: Sampling, n=LOOKUP_SIZE, cosine=False):
    """Index and weight images ``(n, n, 3)`` float32 for ``sampling`` (``cosine``: the lights of a
    cosine-included BTF, ``Sampling.interp_weights(…, cosine=True)``)."""
    idx, w = sampling.interp_weights(octa_texel_dirs(n), cosine=cosine)
    # the texel holding a measured direction gets exactly that direction (weight 1), so
    # measured pairs decode exactly instead of with the weights of a texel centre ~0.7° away
    r, c = octa_texel(sampling.vectors, n)
    idx[r, c] = np.arange(len(sampling))[:, None]
    w[r, c] = [1.0, 0.0, 0.0]
    return idx.astype(np.float32), w.astype(np.float32)


# ---------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------

def _pack4(a):
    """(..., P) -> list of (..., 4) groups, zero padded."""
    P = a.shape[-1]
    ng = max(1, -(-P // 4))
    pad = np.zeros(a.shape[:-1] + (ng * 4,), dtype=np.float32)
    pad[..., :P] = a
    return [pad[..., 4 * i:4 * i + 4] for i in range(ng)]


def _atlas(tiles, tiles_x):
    """(S, h, w, C) -> (ty*h, tx*w, C) with tile s at (s % tx, s // tx)."""
    S, h, w, C = tiles.shape
    ty = -(-S // tiles_x)
    out = np.zeros((ty * h, tiles_x * w, C), dtype=tiles.dtype)
    for s in range(S):
        r, c = divmod(s, tiles_x)
        out[r * h:(r + 1) * h, c * w:(c + 1) * w] = tiles[s]
    return out


def _angular_image(A, n_groups, bpr):
    K, NV, NL, _ = A.shape
    groups = _pack4(A)
    nb = K * n_groups
    rows = -(-nb // bpr)
    img = np.zeros((rows * NV, bpr * NL, 4), dtype=np.float32)
    for k in range(K):
        for qg in range(n_groups):
            blk = k * n_groups + qg
            r, c = divmod(blk, bpr)
            img[r * NV:(r + 1) * NV, c * NL:(c + 1) * NL] = groups[qg][k]
    return img


def _json(o):
    """Nested dicts/lists/numpy -> plain JSON values (``btf._jsonable`` flattens nested lists to strings)."""
    if isinstance(o, dict):
        return {str(k): _json(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_json(v) for v in o]
    if isinstance(o, np.ndarray):
        return _json(o.tolist())
    if isinstance(o, np.generic):
        return o.item()
    if o is None or isinstance(o, (str, int, float, bool)):
        return o
    return str(o)


def _sg_name(g, level):
    return f"spatial_g{g:02d}.exr" if level == 0 else f"spatial_g{g:02d}_mip{level}.exr"


def _cl_name(level):
    return "cluster.exr" if level == 0 else f"cluster_mip{level}.exr"


def write_factor_images(comp_or_btf, out_dir, half=True, mips=True, lookup_size=LOOKUP_SIZE, raw=False,
                        coverage=None, lookups=None):
    """Write ``comp_or_btf`` as factor images + ``factors.json`` into ``out_dir``, atomically.

    Parameters
    ----------
    comp_or_btf : Compressed (fmf, dfmf, pvmf, pcmf, or any with an adapter), BTF (raw table) or FactorModel
    out_dir : path, replaced as a whole (temp folder, then rename)
    half : spatial factors as half floats (else float32); angular tables are always float32
    mips : also write the MIP levels of the spatial factors (and cluster map)
    raw : write a tiny Compressed as its decoded raw table instead of its factors
    coverage : a ``synth`` output folder: its ID map becomes part of the images (``coverage_images``)
    lookups : optional ``{"view" | "light": (index, weight)}`` float32 ``(lookup_size, lookup_size, 3)``
        tables written instead of ``lookup_tables`` of the sampling (their indices must name its directions)

    Returns
    -------
    The manifest dict (also written as ``factors.json``).
    """
    model = to_factor_model(comp_or_btf, raw=raw)
    S, H, W, P = model.spatial.shape
    cov = None
    if coverage is not None:         # read and checked before anything is computed or written
        cov = coverage_images.read_synth_dir(coverage)
        coverage_images._check_source(cov, W, H, coverage, getattr(comp_or_btf, "meta", {}).get("path"))
    K, NV, NL, Q = model.angular.shape
    J, sg, sa = model.n_terms, model.sg, model.sa
    if not (np.all(np.isfinite(model.spatial)) and np.all(np.isfinite(model.angular))):
        raise BTFError(f"{model.method}: factors contain NaN/Inf")
    check_alloc(model.spatial.nbytes * 2, None, "the factor images")

    # fold a per-term scale into A so that G fits half floats with room to spare
    gmax = np.abs(model.spatial.reshape(-1, J, sg)).max(axis=(0, 2)) if model.spatial.size else np.ones(J)
    term_scale = np.where(gmax > 0, gmax / HALF_TARGET_MAX, 1.0).astype(np.float64)
    G = (model.spatial.reshape(S, H, W, J, sg) / term_scale[:, None]).reshape(S, H, W, P).astype(np.float32)
    A = (model.angular.reshape(K, NV, NL, J, sa) * term_scale[:, None]).reshape(K, NV, NL, Q).astype(np.float32)
    scaled = FactorModel(G, A, J, sg, sa, model.n_model_channels, model.views, model.lights, model.set_mode,
                         model.clusters, model.color, model.channels, model.cosine_included, model.method,
                         model.params)

    levels = coverage_images.mip_level_count(W, H) if mips else 1
    gs, ks = _mip_chain(scaled, levels)
    tiles_x = NL if model.set_mode == "pair" else max(1, math.ceil(math.sqrt(S)))
    tiles_y = -(-S // tiles_x)
    if tiles_x * W > MAX_TEXTURE_SIDE or tiles_y * H > MAX_TEXTURE_SIDE:
        raise BTFError(f"{model.method}: the spatial atlas would be {tiles_x * W}×{tiles_y * H} pixels "
                       f"(limit {MAX_TEXTURE_SIDE}); use a compressed method or fewer texels")
    n_sgroups = max(1, -(-P // 4))
    n_agroups = max(1, -(-Q // 4))
    nb = K * n_agroups
    bpr = int(min(nb, max(1, round(math.sqrt(nb * NV / NL)))))
    ang = _angular_image(A, n_agroups, bpr)
    if max(ang.shape[:2]) > MAX_TEXTURE_SIDE:
        raise BTFError(f"{model.method}: the angular table would be {ang.shape[1]}×{ang.shape[0]} pixels "
                       f"(limit {MAX_TEXTURE_SIDE})")

    out_dir = os.fspath(out_dir)
    with atomic_dir(out_dir, prefix=".tmp-factors-") as tmp:
        level_info = []
        for m, g in enumerate(gs):
            files = []
            for gi, grp in enumerate(_pack4(g)):
                fn = _sg_name(gi, m)
                write_exr(os.path.join(tmp, fn), _atlas(grp, tiles_x), half=half)
                files.append(fn)
            info = {"level": m, "tile_w": int(g.shape[2]), "tile_h": int(g.shape[1]),
                    "width": int(tiles_x * g.shape[2]), "height": int(tiles_y * g.shape[1]), "files": files}
            if ks[m] is not None:
                info["cluster_file"] = _cl_name(m)
                kf = np.repeat(ks[m][..., None].astype(np.float32), 3, axis=-1)
                write_exr(os.path.join(tmp, _cl_name(m)), kf, half=False)
            level_info.append(info)
        write_exr(os.path.join(tmp, "angular.exr"), ang, half=False)
        lookup = {"map": "hemi-octahedral", "size": int(lookup_size), "filter": "closest"}
        for name, smp in (("view", model.views), ("light", model.lights)):
            # a given table (btf_addon/workflow/pack.py: the kept texels of a full folder's) is written as it is
            idx, w = (lookups or {}).get(name) or lookup_tables(
                smp, lookup_size, cosine=name == "light" and bool(model.cosine_included))
            write_exr(os.path.join(tmp, f"lookup_{name}_index.exr"), idx, half=False)
            write_exr(os.path.join(tmp, f"lookup_{name}_weight.exr"), w, half=False)
            lookup[name] = {"index": f"lookup_{name}_index.exr", "weight": f"lookup_{name}_weight.exr"}
        manifest = {
            "format": FORMAT, "version": 1, "method": model.method, "params": _json(model.params),
            "width": int(W), "height": int(H), "channels": list(model.channels),
            "color_space": "linear Rec.709 (sRGB primaries); images are data (Non-Color, Channel Packed)",
            "units": "BTF reflectance units (a white Lambertian reads cos θ_l when cosine_included)",
            "cosine_included": bool(model.cosine_included), "row0": "top",
            "views": model.views.to_json(), "lights": model.lights.to_json(),
            "model": {"n_terms": int(J), "spatial_channels": int(sg), "angular_channels": int(sa),
                      "n_model_channels": int(model.n_model_channels), "set_mode": model.set_mode,
                      "n_sets": int(S), "n_clusters": int(K), "color": _json(model.color)},
            "spatial": {"n_scalars": int(P), "n_groups": int(n_sgroups), "dtype": "half" if half else "float32",
                        "tiles_x": int(tiles_x), "tiles_y": int(tiles_y), "wrap": "periodic",
                        "filter": "bilinear-per-corner" if model.clusters is not None else "bilinear",
                        "term_scale": [float(s) for s in term_scale], "bias": 0.0,
                        "scale_folded_into": "angular", "levels": level_info},
            "cluster": None if model.clusters is None else {"file": _cl_name(0), "filter": "closest",
                                                             "dtype": "float32"},
            "angular": {"file": "angular.exr", "n_scalars": int(Q), "n_groups": int(n_agroups),
                        "n_blocks": int(nb), "blocks_per_row": int(bpr), "block_rows": int(NV),
                        "block_cols": int(NL), "width": int(ang.shape[1]), "height": int(ang.shape[0]),
                        "dtype": "float32", "filter": "closest"},
            "lookup": lookup,
            "coverage": None if cov is None else coverage_images.write_coverage_files(tmp, cov, (W, H), levels),
        }
        # size + sha256 of every image: a truncated or corrupt file is refused at load, never rendered
        manifest["files"] = {fn: file_record(os.path.join(tmp, fn)) for fn in factor_files(manifest)}
        with open(os.path.join(tmp, MANIFEST), "w") as f:
            json.dump(manifest, f, indent=1)
    return manifest


def file_record(path):
    """``{"bytes": size, "sha256": hex digest}`` of one written image (factors.json ``files``)."""
    return {"bytes": os.path.getsize(path), "sha256": _sha256(path)}


def factor_files(manifest):
    """Every image a factors.json names: spatial levels, cluster maps, angular table, direction lookups,
    the coverage ID map."""
    try:
        names = []
        for lv in manifest["spatial"]["levels"]:
            names += list(lv["files"])
            if lv.get("cluster_file"):
                names.append(lv["cluster_file"])
        names.append(manifest["angular"]["file"])
        for which in ("view", "light"):
            names += [manifest["lookup"][which]["index"], manifest["lookup"][which]["weight"]]
        if manifest.get("coverage") is not None:
            names += coverage_images.coverage_files(manifest["coverage"])
    except (KeyError, TypeError) as e:
        raise BTFError(f"manifest field missing or malformed ({e})") from None
    return names


def check_factor_files(folder, manifest=None, checksum=True):
    """Refuse a factor-image folder whose images are not the ones written: each named image must be a
    regular file of the size recorded in factors.json (always; one stat) and, with ``checksum``, of the
    recorded sha256 (reads every byte: at apply and render). Raises BTFError naming the file."""
    folder = os.fspath(folder)
    mpath = os.path.join(folder, MANIFEST)
    if manifest is None:
        manifest, mpath = read_manifest(folder, MANIFEST, "factor-image folder")
    rec = manifest.get("files")
    if not isinstance(rec, dict):
        raise BTFError("records no size and checksum per image (written by an older version): "
                       "write the factor images again", mpath)
    for fn in factor_files(manifest):
        r = rec.get(fn)
        if not (isinstance(r, dict) and isinstance(r.get("bytes"), int) and isinstance(r.get("sha256"), str)):
            raise BTFError(f"no size and checksum recorded for {fn!r}", mpath)
        p = os.path.join(folder, fn)
        try:
            st = os.stat(p)
        except OSError:
            raise BTFError("factor image missing", p) from None
        if not stat.S_ISREG(st.st_mode):
            raise BTFError("factor image is not a regular file", p)
        if st.st_size != r["bytes"]:
            raise BTFError(f"factor image is {st.st_size:,} bytes, {MANIFEST} records {r['bytes']:,} "
                           "(truncated or replaced): write the factor images again", p)
        if checksum and _sha256(p) != r["sha256"]:
            raise BTFError(f"factor image does not match the sha256 in {MANIFEST} (corrupt): "
                           "write the factor images again", p)
    return manifest


# ---------------------------------------------------------------------------
# reading + the shader emulation
# ---------------------------------------------------------------------------

def bilinear_taps(uv, w, h):
    """Bilinear taps with periodic wrap for UVs ``(N, 2)``.

    Returns rows (N, 4), cols (N, 4), weights (N, 4): rows from the top.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    fx = uv[:, 0] * w - 0.5
    fy = (1.0 - uv[:, 1]) * h - 0.5
    x0, y0 = np.floor(fx), np.floor(fy)
    tx, ty = fx - x0, fy - y0
    x0 = np.mod(x0.astype(np.int64), w)
    y0 = np.mod(y0.astype(np.int64), h)
    x1, y1 = (x0 + 1) % w, (y0 + 1) % h
    rows = np.stack([y0, y0, y1, y1], axis=1)
    cols = np.stack([x0, x1, x0, x1], axis=1)
    wts = np.stack([(1 - tx) * (1 - ty), tx * (1 - ty), (1 - tx) * ty, tx * ty], axis=1)
    return rows, cols, wts


def nearest_texel(uv, w, h):
    """Nearest texel (row from top, col) for UVs ``(N, 2)``, periodic."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    col = np.mod(np.floor(uv[:, 0] * w).astype(np.int64), w)
    row = np.mod(np.floor((1.0 - uv[:, 1]) * h).astype(np.int64), h)
    return row, col


class LoadedFactors:
    """Factor images read back; ``decode`` emulates the shader."""

    def __init__(self, path):
        self.path = os.fspath(path)
        # one schema (types, ranges, counts that must agree, file names inside the folder), then every
        # image is checked against the size the manifest declares, for NaN/Inf and for valid indices
        m, mpath = read_manifest(self.path, MANIFEST, "factor-image folder", validate=schema.factors)
        if m["format"] != FORMAT:
            raise BTFError(f"format: {m['format']!r} is not {FORMAT}", mpath)
        check_factor_files(self.path, m, checksum=False)     # recorded sizes only: cheap on every load
        self.mpath = mpath
        self.manifest = m
        self.views = Sampling.from_json(m["views"], mpath)
        self.lights = Sampling.from_json(m["lights"], mpath)
        md = m["model"]
        self.J, self.sg, self.sa = md["n_terms"], md["spatial_channels"], md["angular_channels"]
        self.D = md["n_model_channels"]
        self.set_mode = md["set_mode"]
        self.color = md["color"]
        self.width, self.height = m["width"], m["height"]
        sp, an = m["spatial"], m["angular"]
        self.P, self.Q = sp["n_scalars"], an["n_scalars"]
        self.tiles_x = sp["tiles_x"]
        self.filter = sp["filter"]
        self.n_agroups, self.bpr = an["n_groups"], an["blocks_per_row"]
        self.NV, self.NL = an["block_rows"], an["block_cols"]
        K = md["n_clusters"]
        self.levels = []
        for i, lv in enumerate(sp["levels"]):
            where = f"spatial.levels[{i}]"
            imgs = [self._read(fn, 4, (lv["height"], lv["width"]), f"{where}.files[{j}]")
                    for j, fn in enumerate(lv["files"])]
            g = np.concatenate(imgs, axis=-1)
            k = None
            if lv["cluster_file"] is not None:
                k = self._read(lv["cluster_file"], 3, (lv["tile_h"], lv["tile_w"]), f"{where}.cluster_file",
                               ids=K)[..., 0].astype(np.int64)
            self.levels.append((lv["tile_w"], lv["tile_h"], g, k))
        self.ang = self._read(an["file"], 4, (an["height"], an["width"]), "angular.file")
        lk = m["lookup"]
        self.lookup_size = n = lk["size"]
        self.lk = {name: (self._read(lk[name]["index"], 3, (n, n), f"lookup.{name}.index", ids=count),
                          self._read(lk[name]["weight"], 3, (n, n), f"lookup.{name}.weight", lo=0.0))
                   for name, count in (("view", self.NV), ("light", self.NL))}
        # synthesized coverage: the dependent lookup through the ID map (coverage_images.CoverageMap)
        self.coverage = coverage_images.load_map(self.path, m.get("coverage"), mpath, (self.width, self.height))

    def _read(self, fn, nch, shape, where, ids=None, lo=None):
        """Image ``fn`` of the manifest field ``where``: its declared (H, W), ≥ ``nch`` channels, finite;
        with ``ids`` whole numbers in 0..ids-1, with ``lo`` values ≥ lo."""
        p = schema.confined(self.path, fn, self.mpath, where)
        img = read_exr(p, finite=True)
        if img.shape[:2] != tuple(shape):
            raise BTFError(f"image is {img.shape[1]}×{img.shape[0]}, {MANIFEST} ({where}) declares "
                           f"{shape[1]}×{shape[0]}", p)
        if img.shape[-1] < nch:
            raise BTFError(f"expected {nch} channels, found {img.shape[-1]}", p)
        img = img[..., :nch].astype(np.float32)
        if ids is not None and (np.any(img != np.round(img)) or img.min() < 0 or img.max() > ids - 1):
            raise BTFError(f"holds values that are not indices 0..{ids - 1} (range {img.min():g}..{img.max():g})", p)
        if lo is not None and img.min() < lo:
            raise BTFError(f"holds values below {lo:g} (minimum {img.min():g})", p)
        return img

    @property
    def cosine_included(self):
        return bool(self.manifest["cosine_included"])

    @property
    def n_levels(self):
        """MIP levels ``decode_points`` (and the shaders) can read: the factors', limited by the coverage's."""
        return len(self.levels) if self.coverage is None else min(len(self.levels), self.coverage.levels)

    @property
    def surface_size(self):
        """(W, H) texels the UV square covers: the coverage's output grid, else the texture."""
        return (self.width, self.height) if self.coverage is None else (self.coverage.width, self.coverage.height)

    # -- the fetches the shader makes ------------------------------------------
    def lookup(self, which, dirs):
        """(idx (N, 3) int, w (N, 3)) from the nearest lookup texel."""
        idx_img, w_img = self.lk[which]
        r, c = octa_texel(np.asarray(dirs, dtype=np.float64).reshape(-1, 3), self.lookup_size)
        return idx_img[r, c].astype(np.int64), w_img[r, c]

    def angular(self, k, iv, il):
        """A at cluster k, view iv, light il (int arrays (N,)) -> (N, Q) via the documented address."""
        groups = []
        for qg in range(self.n_agroups):
            blk = k * self.n_agroups + qg
            col = (blk % self.bpr) * self.NL + il
            row = (blk // self.bpr) * self.NV + iv
            groups.append(self.ang[row, col])
        return np.concatenate(groups, axis=-1)[:, :self.Q]

    def spatial(self, level, s, row, col):
        """G of set s at tile texel (row, col) of a level -> (N, P)."""
        tw, th, g, _ = self.levels[level]
        tr, tc = np.divmod(s, self.tiles_x)
        return g[tr * th + row, tc * tw + col][:, :self.P]

    def set_index(self, iv, il):
        if self.set_mode == "shared":
            return np.zeros_like(iv)
        if self.set_mode == "view":
            return iv
        return iv * self.NL + il

    # -- the reconstruction ----------------------------------------------------------
    def decode_points(self, view_dirs, light_dirs, uv, level=0):
        """BTF values at N points: one view, light and UV each; float32 ``(N, C)``.

        view_dirs, light_dirs : (N, 3) local unit directions in the (T, B, N) frame (T = ∂P/∂u); a coverage
        map's frame angle turns them per point first; uv : (N, 2) surface UV (v up).
        """
        v = np.asarray(view_dirs, dtype=np.float64).reshape(-1, 3)
        l = np.asarray(light_dirs, dtype=np.float64).reshape(-1, 3)
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        n = len(v)
        if len(l) != n or len(uv) != n:
            raise BTFError("decode_points needs as many view, light and UV entries")
        if not 0 <= level < self.n_levels:
            raise BTFError(f"MIP level {level} not in 0..{self.n_levels - 1}", self.path)
        tw, th, _, kmap = self.levels[level]
        if self.coverage is None:
            rows, cols, wts = bilinear_taps(uv, tw, th)
        else:
            # taps on the output grid, each corner through the ID map to its source texel (blend per corner)
            rows, cols, wts = self.coverage.output_taps(uv, level)
            if self.coverage.frame_rotation:
                # the chart's content is rotated by α: so is the frame its ABRDF is read in (tap 0's α)
                v = self.coverage.rotate_to_frame(v, rows[:, 0], cols[:, 0], level)
                l = self.coverage.rotate_to_frame(l, rows[:, 0], cols[:, 0], level)
            rows, cols = self.coverage.source_texels(rows, cols, level)
        iv, wv = self.lookup("view", v)
        il, wl = self.lookup("light", l)
        out = None
        if self.filter == "bilinear" and self.set_mode == "shared":
            g = sum(wts[:, c, None] * self.spatial(level, np.zeros(n, np.int64), rows[:, c], cols[:, c])
                    for c in range(4))
            out = self._pairs(g, None, iv, wv, il, wl, np.zeros(n, np.int64))
        elif self.filter == "bilinear":
            out = self._pairs(None, (level, rows, cols, wts), iv, wv, il, wl, np.zeros(n, np.int64))
        else:   # bilinear-per-corner: each tap reconstructed with its own cluster
            out = 0
            for c in range(4):
                k = kmap[rows[:, c], cols[:, c]]
                if self.set_mode == "shared":
                    g = self.spatial(level, np.zeros(n, np.int64), rows[:, c], cols[:, c])
                    val = self._pairs(g, None, iv, wv, il, wl, k)
                else:       # G of each pair's set at this tap
                    tap = (level, rows[:, c:c + 1], cols[:, c:c + 1], np.ones((n, 1)))
                    val = self._pairs(None, tap, iv, wv, il, wl, k)
                out = out + wts[:, c, None].astype(np.float32) * val
        return np.asarray(out, dtype=np.float32)

    def _pairs(self, g, taps, iv, wv, il, wl, k):
        out = 0
        for a in range(3):
            for b in range(3):
                w = (wv[:, a] * wl[:, b]).astype(np.float32)
                if not np.any(w > 0):
                    continue
                A = self.angular(k, iv[:, a], il[:, b])
                if taps is not None:   # per-pair spatial set (view / pair modes), filtered G of that set
                    level, rows, cols, wts = taps
                    s = self.set_index(iv[:, a], il[:, b])
                    g = sum(wts[:, c, None] * self.spatial(level, s, rows[:, c], cols[:, c])
                            for c in range(rows.shape[1]))
                z = contract(g, A, self.J, self.sg, self.sa, self.D)
                out = out + w[:, None] * apply_color(z, self.color)
        return out

    def decode(self, view_dirs, light_dirs, uv, level=0):
        """Like ``Compressed.decode``: N direction pairs × T UVs -> float32 ``(N, T, C)``."""
        v = np.asarray(view_dirs, dtype=np.float64).reshape(-1, 3)
        l = np.asarray(light_dirs, dtype=np.float64).reshape(-1, 3)
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if len(v) != len(l):
            raise BTFError("decode needs as many view as light directions")
        n, t = len(v), len(uv)
        res = self.decode_points(np.repeat(v, t, axis=0), np.repeat(l, t, axis=0), np.tile(uv, (n, 1)), level)
        return res.reshape(n, t, -1)


def load_factor_images(path):
    """Open a folder written by ``write_factor_images``."""
    return LoadedFactors(path)


def texel_uv(width, height, texels=None):
    """UVs ``(T, 2)`` of texel centres (flat index y·W + x, row 0 = top)."""
    t = np.arange(width * height) if texels is None else np.asarray(texels, dtype=np.int64)
    y, x = np.divmod(t, width)
    return np.stack([(x + 0.5) / width, 1.0 - (y + 0.5) / height], axis=1)
