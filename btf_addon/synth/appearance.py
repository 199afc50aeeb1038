"""Appearance space for synthesis (seed §4.1): the spatial factors of a mean-free FMF.

The BTF matrix ``X`` (rows: view·light pairs, columns: texel·channel) is factorised by the project's FMF
(``compress.encode(src, "fmf", components=k)``, eq. 11) as ``X ≈ μ(v,l) 1ᵀ + Σ_j h_j(v,l) g_j(x, c)``.
Factor 0 (the mean ABRDF over all texels, spatially constant) is dropped: it is the same for every texel,
so it never tells two texels apart. What remains is, per texel, ``k × C`` numbers ``g_j(x, c)``.

They are mapped through a square-root factor (eigen-split) of the angular Gram matrix ``HᵀH / n_pairs`` so that the
Euclidean distance between two texels' feature vectors equals the RMS (over all measured view·light pairs
and channels summed) difference of their reconstructed ABRDFs — distances are in the BTF's own linear
reflectance units, whatever the quantisation or the scaling of the stored factors. ``whiten=True`` instead
divides every feature channel by its standard deviation (equal weight per channel, the metric is lost).
"""
from __future__ import annotations

import numpy as np

from ..errors import BTFError, check_alloc, check_dims

DEFAULT_COMPONENTS = 8


def _float_or_none(v):
    try:
        return float(v)
    except (TypeError, ValueError):
        return None


def appearance_space(src, components=DEFAULT_COMPONENTS, whiten=False):
    """Per-texel appearance vectors of any BTF source.

    Parameters
    ----------
    src : BTF source (``formats.open_btf``): ``n_views, n_lights, height, width, n_channels``
    components : int, FMF components k (the mean factor comes on top and is dropped)
    whiten : bool, per-channel unit variance instead of the ABRDF metric

    Returns
    -------
    features : float32 ``(H, W, D)``, ``D = k_eff × C`` (row 0 = top row of the sample)
    info : dict (method, components, channels, fit_rel, feature dims)
    """
    from ..compress import encode, load_methods
    load_methods()
    from ..compress import quant as qz
    path = src.meta.get("path") if hasattr(src, "meta") else None
    check_dims(path, height=src.height, width=src.width, components=int(components))
    H, W, C = int(src.height), int(src.width), int(src.n_channels)
    check_alloc(H * W * C * (int(components) + 1) * 8 * 4, path, "the appearance space")
    comp = encode(src, "fmf", components=int(components), center=True)
    g, _ = qz.spatial(comp.arrays, "")                  # (H·W·C, K), scale applied; offset cancels in differences
    h = qz.angular(comp.arrays, "").astype(np.float64)  # (n_pairs, K)
    if g.shape[1] < 2:
        raise BTFError("the sample has no spatial variation: nothing to synthesize from", path)
    g, h = g[:, 1:].astype(np.float64), h[:, 1:]        # drop factor 0: the spatially constant mean ABRDF
    k = g.shape[1]
    g = g.reshape(H, W, C, k)
    if whiten:
        f = g.reshape(H, W, C * k)
        sd = f.reshape(-1, C * k).std(axis=0)
        f = f / np.where(sd > 0, sd, 1.0)
    else:
        gram = h.T @ h / max(h.shape[0], 1)
        # a rank-deficient Gram (duplicate/zero factors) still gives a valid factor through the eigen-split
        w, v = np.linalg.eigh(gram)
        lt = v * np.sqrt(np.maximum(w, 0.0))            # gram = lt ltᵀ
        f = (g @ lt).reshape(H, W, C * k)
    f = f - f.reshape(-1, C * k).mean(axis=0)
    info = {"space": "fmf", "components": int(k), "channels": C, "dims": int(C * k), "whiten": bool(whiten),
            "metric": "per-channel unit variance" if whiten else "RMS ABRDF difference (linear reflectance)",
            "fit_rel": _float_or_none(getattr(comp, "info_", {}).get("fit_rel"))}
    return np.ascontiguousarray(f, dtype=np.float32), info
