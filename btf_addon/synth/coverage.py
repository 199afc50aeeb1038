"""A BTF seen through an ID map: the dependent lookup every consumer of the core can read.

``Coverage(src, idmap)`` is a BTF source (``btf.BTFSource``) of the ID map's size whose texel ``(x, y)``
is the source texel ``idmap[y, x]``: a closest fetch of the map, then the source's values (a measured
table's texel, or a model's factors decoded at that texel). Every view, light and factor follows the one
map. Anything that reads BTF sources reads it unchanged — in particular the numpy reference renderer
(``render.reference``), whose bilinear filter then blends the four *output* texels around a point, each
fetched through the map (a blend per corner: source texels are never interpolated across a patch seam,
since ID values themselves are never blended).
"""
from __future__ import annotations

import numpy as np

from ..btf import BTFSource
from ..errors import BTFError, check_dims


class Coverage(BTFSource):
    """``src`` (any BTF source) through ``idmap`` ``(H_out, W_out, 2)`` source ``(x, y)`` (int or float,
    floats are rounded to the nearest texel)."""

    def __init__(self, src, idmap):
        m = np.asarray(idmap)
        if m.ndim != 3 or m.shape[2] < 2:
            raise BTFError(f"an ID map is (H, W, 2) source (x, y), got shape {m.shape}", src.meta.get("path"))
        check_dims(src.meta.get("path"), height=m.shape[0], width=m.shape[1])
        if m.dtype.kind == "f":
            if not np.all(np.isfinite(m[..., :2])):
                raise BTFError("the ID map holds NaN/Inf", src.meta.get("path"))
            m = np.floor(m[..., :2] + 0.5)
        x = m[..., 0].astype(np.int64)
        y = m[..., 1].astype(np.int64)
        if x.min() < 0 or y.min() < 0 or x.max() >= src.width or y.max() >= src.height:
            raise BTFError(f"the ID map points outside the {src.width}×{src.height} sample",
                           src.meta.get("path"))
        self.src = src
        self.source_texel = (y * src.width + x).ravel()       # flat source texel of every output texel
        self.height, self.width = m.shape[:2]
        self.views, self.lights = src.views, src.lights
        self.channels = src.channels
        self.cosine_included = src.cosine_included
        self.meta = dict(src.meta, coverage=True)
        self.method = getattr(src, "method", None)

    def _map(self, texels):
        if texels is None:
            return self.source_texel
        t = np.asarray(texels, dtype=np.int64).ravel()
        if t.size and (t.min() < 0 or t.max() >= self.n_texels):
            raise BTFError(f"texel index out of range 0..{self.n_texels - 1}")
        return self.source_texel[t]

    def decode_measured(self, iv, il, texels=None):
        """float32 ``(N, T, C)``: the source's values at the mapped texels."""
        src_t = self._map(texels)
        ut, inv = np.unique(src_t, return_inverse=True)     # each source texel decoded once
        return self.src.decode_measured(iv, il, ut)[:, inv]

    def values_at(self, iv, il, texel):
        return self.src.values_at(iv, il, self._map(texel))
