"""The BTF container.

A BTF is stored as the image stack of the seed's Fig. 10 (left)::

    data[v, l, y, x, c]      shape (n_views, n_lights, height, width, channels)

with row ``y = 0`` at the **top** of the texture (image order) and ``x``
along the texture u axis. The per-texel ABRDF ``B_x`` of Fig. 10 (right) is
``data[:, :, y, x, :]``, a strided view. ``data`` may be a ``numpy.memmap``:
every accessor converts only the requested part to float.

Value semantics
---------------
``linear = decode(stored) * scale`` where ``decode`` is the sRGB transfer
function for ``transfer == "srgb"`` (8-bit measured photos) and identity
for ``"linear"``. Values are linear sRGB (Rec. 709 primaries), in reflectance
units: a white Lambertian sample lit at θ_l with ``cosine_included`` reads
``cos θ_l``; without, it reads 1.
"""
from __future__ import annotations

import contextlib
import errno
import json
import mmap
import os
import shutil
import tempfile
from dataclasses import dataclass, field

import numpy as np

from ..errors import BTFError, check_alloc, check_dims
from ..fileio.imageio import SRGB8_LUT
from .sampling import Sampling, sph_to_vec

DTYPES = {"uint8": np.uint8, "uint16": np.uint16, "float16": np.float16, "float32": np.float32}
NATIVE_MANIFEST = "btf.json"
NATIVE_FORMAT = "btf_addon-native"


class BTFSource:
    """The one read interface of every BTF: a measured table (:class:`BTF`) or a model that decodes one
    (:class:`~btf_addon.compress.base.Compressed`, the Bonn DFMF/FMF/PVF files).

    A source has ``views`` / ``lights`` (:class:`Sampling`), ``width``, ``height``, ``channels``,
    ``cosine_included`` and ``meta`` (provenance: ``format``, ``path``), and implements
    ``decode_measured``. Everything else is built on those here, streamed in blocks so that a
    consumer never needs the whole table in memory:

    ======================================  ============================================================
    ``n_views n_lights height width``       shape (``n_texels = H·W``, ``n_channels = C``)
    ``decode_measured(iv, il, texels)``     float32 ``(N, T, C)`` at measured pairs (texels flat ``y·W+x``)
    ``decode(view_dirs, light_dirs, tx)``   float32 ``(N, T, C)`` at any directions (barycentric 3×3)
    ``image(iv, il)``                       float32 ``(H, W, C)``
    ``matrix_rows(r0, r1)``                 float32 ``(r1-r0, H·W·C)``: rows ``v·n_lights + l`` of X
    ``iter_row_blocks(max_bytes)``          ``(r0, r1)`` ranges whose float32 rows fit ``max_bytes``
    ``stored_rows(r0, r1)``                 the same rows as stored (``dtype``, ``transfer``, ``scale``)
    ``column_block(y0, y1)``                float32 ``(n_pairs, (y1-y0)·W·C)``: texel rows y0:y1 of X
    ``rows(y0, y1)`` / ``texels(idx)``      ``(nV, nL, rows, W, C)`` / ``(T, nV, nL, C)``
    ``values_at(iv, il, texel)``            float32 ``(N, C)``: one value per (pair, texel) point
    ``value_range()`` / ``check_finite()``  streamed (min, max); BTFError naming the source on NaN/Inf
    ``slice(view_dir, light_dir)``          ``(H, W, C)`` at any direction pair
    ``as_table()``                          a :class:`BTF` (itself, or the decode in memory if it fits)
    ``scaled(factor)``                      the same source reading values × factor
    ``info()``                              the CLI's ``info`` dictionary
    ======================================  ============================================================

    All values are linear float32 in the units of :class:`BTF`. ``method`` is None for a
    measured table, else the name of the model; ``nbytes`` counts the bytes as stored.
    """

    method = None
    dtype = "float32"          # storage of the values (a model decodes to float32)
    READ_BLOCK_BYTES = 64 << 20    # float32 bytes per block of the streamed reads here (value_range)
    transfer = "linear"
    scale = 1.0

    # -- shape ------------------------------------------------------------------
    @property
    def n_views(self):
        return len(self.views)

    @property
    def n_lights(self):
        return len(self.lights)

    @property
    def n_texels(self):
        return self.width * self.height

    @property
    def n_channels(self):
        return len(self.channels)

    @property
    def n_pairs(self):
        return self.n_views * self.n_lights

    @property
    def decoded_nbytes(self):
        """Bytes of the whole table as linear float32."""
        return self.n_pairs * self.n_texels * self.n_channels * 4

    @property
    def path(self):
        """The file or folder the source was read from (None for one made in memory)."""
        return self.meta.get("path")

    @path.setter
    def path(self, value):
        self.meta["path"] = value

    # -- the primitive ----------------------------------------------------------
    def decode_measured(self, iv, il, texels=None):
        """Values at measured (view, light) index pairs.

        Parameters
        ----------
        iv, il : int arrays, shape (N,)
        texels : int array (T,) of flat texel indices ``y * width + x``, or None for all

        Returns
        -------
        float32 array (N, T, C), linear values.
        """
        raise TypeError(f"{type(self).__name__} must implement decode_measured")

    # -- derived access (generic: decode in blocks) ------------------------------
    def _pairs_step(self, n_texels, max_bytes):
        return max(1, int(max_bytes // max(1, n_texels * self.n_channels * 4)))

    def image(self, iv, il):
        """Linear float32 image ``(H, W, C)`` of measured view ``iv`` and light ``il``."""
        return self.decode_measured(np.array([iv]), np.array([il]))[0].reshape(self.height, self.width, -1)

    def decode_image(self, iv, il):
        """Alias of :meth:`image`."""
        return self.image(iv, il)

    def matrix_rows(self, r0, r1):
        """Rows ``r0:r1`` of the BTF matrix X, float32 ``(r1-r0, H*W*C)``.

        Row ``r = v * n_lights + l`` is the image T(v, l) flattened in (y, x, c) order.
        """
        p = np.arange(r0, r1)
        nl = self.n_lights
        return self.decode_measured(p // nl, p % nl).reshape(len(p), -1)

    def stored_rows(self, r0, r1):
        """Rows ``r0:r1`` of X as stored: here (a model) the float32 decode, ``dtype`` "float32"."""
        return self.matrix_rows(r0, r1)

    def to_linear(self, stored):
        """Stored values -> linear float32 (identity for a model: it stores linear float32)."""
        return np.asarray(stored, dtype=np.float32)

    def iter_row_blocks(self, max_bytes=256 << 20):
        """Yield ``(r0, r1)`` row ranges of X whose float32 block fits ``max_bytes``."""
        m = self.n_pairs
        step = max(1, min(m, self._pairs_step(self.n_texels, max_bytes)))
        for r0 in range(0, m, step):
            yield r0, min(m, r0 + step)

    def rows(self, y0, y1):
        """Linear float32 texel rows ``(n_views, n_lights, y1-y0, W, C)``."""
        tex = np.arange(y0 * self.width, y1 * self.width)
        p = np.arange(self.n_pairs)
        nl = self.n_lights
        out = self.decode_measured(p // nl, p % nl, tex)
        return out.reshape(self.n_views, nl, y1 - y0, self.width, self.n_channels)

    def column_block(self, y0, y1):
        """Texel rows y0:y1 of X: float32 ``(n_pairs, (y1-y0)·W·C)``, C-contiguous (may be read-only)."""
        return np.ascontiguousarray(self.rows(y0, y1), dtype=np.float32).reshape(self.n_pairs, -1)

    def texels(self, flat_idx):
        """ABRDFs of flattened texels (``y * W + x``): float32 ``(T, n_views, n_lights, C)``."""
        idx = np.asarray(flat_idx, dtype=np.int64).ravel()
        p = np.arange(self.n_pairs)
        nl = self.n_lights
        out = self.decode_measured(p // nl, p % nl, idx)
        return np.moveaxis(out, 1, 0).reshape(len(idx), self.n_views, nl, self.n_channels)

    def abrdf(self, y, x):
        """Linear float32 apparent BRDF ``(n_views, n_lights, C)`` of texel (y, x)."""
        return self.texels([int(y) * self.width + int(x)])[0]

    def values_at(self, iv, il, texel):
        """One value per point: measured pair ``(iv, il)`` at flat texel ``texel`` (all (N,)); float32 (N, C).

        Decodes each distinct pair once, over the texels that pair needs.
        """
        iv = np.asarray(iv, dtype=np.int64).ravel()
        il = np.asarray(il, dtype=np.int64).ravel()
        tex = np.asarray(texel, dtype=np.int64).ravel()
        out = np.zeros((len(iv), self.n_channels), np.float32)
        if not len(iv):
            return out
        nl = self.n_lights
        key = iv * nl + il
        order = np.argsort(key, kind="stable")
        ks = key[order]
        bounds = np.flatnonzero(np.diff(ks)) + 1
        for s, e in zip(np.r_[0, bounds], np.r_[bounds, len(ks)]):
            sel = order[s:e]
            ut, inv = np.unique(tex[sel], return_inverse=True)
            k = int(ks[s])
            out[sel] = self.decode_measured(np.array([k // nl]), np.array([k % nl]), ut)[0][inv]
        return out

    def decode_all(self, texels=None, max_bytes=256 << 20):
        """Every measured pair: float32 ``(n_views, n_lights, T, C)`` (refused above the in-memory limit)."""
        nv, nl = self.n_views, self.n_lights
        T = self.n_texels if texels is None else len(np.asarray(texels).ravel())
        check_alloc(nv * nl * T * self.n_channels * 4, self.path, "the decoded BTF")
        out = np.empty((nv * nl, T, self.n_channels), dtype=np.float32)
        step = self._pairs_step(T, max_bytes)
        pairs = np.arange(nv * nl)
        for s in range(0, nv * nl, step):
            p = pairs[s:s + step]
            out[s:s + step] = self.decode_measured(p // nl, p % nl, texels)
        return out.reshape(nv, nl, T, self.n_channels)

    def decode(self, view_dirs, light_dirs, texels=None):
        """Values at arbitrary directions ``(N, 3)`` each; float32 ``(N, T, C)``.

        Barycentric interpolation over the 3 nearest measured views × 3 nearest
        lights; sources that are continuous in angle override this.
        """
        v = np.asarray(view_dirs, dtype=np.float64).reshape(-1, 3)
        l = np.asarray(light_dirs, dtype=np.float64).reshape(-1, 3)
        if len(v) != len(l):
            raise BTFError("decode needs as many view as light directions")
        iv, wv = self.views.interp_weights(v)
        # cosine-included values: the cosine-free part is interpolated between the lights (Sampling docstring)
        il, wl = self.lights.interp_weights(l, cosine=bool(getattr(self, "cosine_included", False)))
        n = len(v)
        T = self.n_texels if texels is None else len(np.asarray(texels))
        # 9 (view, light) pairs per query; decode the unique pairs once
        piv = np.repeat(iv, 3, axis=1).reshape(n, 9)
        pil = np.tile(il, (1, 3)).reshape(n, 9)
        pw = (wv[:, :, None] * wl[:, None, :]).reshape(n, 9)
        keys = piv * len(self.lights) + pil
        uk, inv = np.unique(keys[pw > 0], return_inverse=True)
        vals = self.decode_measured(uk // len(self.lights), uk % len(self.lights), texels)
        out = np.zeros((n, T, self.n_channels), dtype=np.float32)
        qi = np.nonzero(pw > 0)[0]
        np.add.at(out, qi, vals[inv] * pw[pw > 0][:, None, None].astype(np.float32))
        return out

    def slice(self, view_dir, light_dir):
        """Linear image ``(H, W, C)`` for any view and light direction.

        Directions are unit vectors (3,) or (θ, φ) pairs in radians.
        """
        v = _as_vec(view_dir)[None]
        l = _as_vec(light_dir)[None]
        return self.decode(v, l)[0].reshape(self.height, self.width, self.n_channels)

    def value_range(self):
        """(min, max) of the values at every measured pair, streamed.

        Raises BTFError naming the source if any value is NaN/Inf. A model does not change, so
        its range is computed once (``encode`` checks it, then a method's scaling asks again).
        """
        hit = self.__dict__.get("_value_range")
        if hit is not None:
            return hit
        lo, hi = np.inf, -np.inf
        nl = self.n_lights
        for r0, r1 in self.iter_row_blocks(self.READ_BLOCK_BYTES):
            d = self.matrix_rows(r0, r1)
            if not np.all(np.isfinite(d)):
                bad = r0 + int(np.nonzero(~np.all(np.isfinite(d), axis=1))[0][0])
                raise BTFError(f"decoded values contain NaN/Inf (first at view {bad // nl}, light {bad % nl}): "
                               "the factors are corrupt", self.path)
            lo, hi = min(lo, float(d.min())), max(hi, float(d.max()))
        self.__dict__["_value_range"] = (lo, hi)
        return lo, hi

    def check_finite(self, what=None):
        """Raise BTFError naming the source if any value is NaN/Inf."""
        self.value_range()

    # -- conversions --------------------------------------------------------------
    def as_table(self):
        """A :class:`BTF` of these values: the decode as float32 in memory (refused above the limit)."""
        nv, nl, h, w, c = self.n_views, self.n_lights, self.height, self.width, self.n_channels
        data = self.decode_all().reshape(nv, nl, h, w, c)
        meta = dict(self.meta, decoded_from=self.meta.get("format", self.method))
        return BTF(data, self.views, self.lights, cosine_included=self.cosine_included,
                   channels=self.channels, meta=meta)

    def to_float32(self):
        """An in-memory float32 linear :class:`BTF` copy (refused above the in-memory limit)."""
        return self.as_table()

    def scaled(self, factor):
        """The same source reading every value × ``factor`` (a view: nothing is decoded here)."""
        return ScaledSource(self, factor)

    def info(self):
        """The ``info`` dictionary of the CLI (streams the values once for their range)."""
        lo, hi = self.value_range()
        return {"format": self.meta.get("format", self.method or "memory"), "method": self.method,
                "width": self.width, "height": self.height, "n_views": self.n_views, "n_lights": self.n_lights,
                "channels": list(self.channels), "dtype": self.dtype,
                "cosine_included": bool(self.cosine_included), "value_min": lo, "value_max": hi,
                "view_sampling": self.views.name, "light_sampling": self.lights.name, "bytes": self.nbytes}


class ScaledSource(BTFSource):
    """Another source's values × ``factor`` (see :meth:`BTFSource.scaled`)."""

    def __init__(self, src, factor):
        self.src = src
        self.factor = np.float32(factor)
        self.views, self.lights = src.views, src.lights
        self.width, self.height, self.channels = src.width, src.height, src.channels
        self.cosine_included = src.cosine_included
        self.meta = src.meta
        self.method = src.method

    @property
    def nbytes(self):
        return self.src.nbytes

    def decode_measured(self, iv, il, texels=None):
        return self.src.decode_measured(iv, il, texels) * self.factor

    def matrix_rows(self, r0, r1):
        return self.src.matrix_rows(r0, r1) * self.factor

    def column_block(self, y0, y1):
        return self.src.column_block(y0, y1) * self.factor

    def rows(self, y0, y1):
        return self.src.rows(y0, y1) * self.factor

    def values_at(self, iv, il, texel):
        return self.src.values_at(iv, il, texel) * self.factor

    def scaled(self, factor):
        return self.src.scaled(float(self.factor) * float(factor))


@dataclass
class BTF(BTFSource):
    """A measured or synthetic BTF: the table of values as stored.

    Attributes
    ----------
    data : ndarray or memmap, shape (n_views, n_lights, H, W, C)
        uint8 / uint16 / float16 / float32.
    views, lights : Sampling
        Measured view and light directions (every view has the same lights).
    scale : float
        Multiplier from decoded storage to linear values.
    transfer : {"linear", "srgb"}
        Encoding of integer storage.
    cosine_included : bool
        Whether the cosine of the light angle is part of the values.
    channels : tuple of str
    meta : dict
        Free-form provenance (source format, file, sample kind, …).
    """

    data: np.ndarray
    views: Sampling
    lights: Sampling
    scale: float = 1.0
    transfer: str = "linear"
    cosine_included: bool = True
    channels: tuple = ("R", "G", "B")
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.data.ndim != 5:
            raise BTFError(f"BTF data must be 5-D (views, lights, H, W, C), got {self.data.shape}")
        nv, nl, h, w, c = self.data.shape
        if nv != len(self.views) or nl != len(self.lights):
            raise BTFError(f"data has {nv}×{nl} view×light images but the sampling has "
                           f"{len(self.views)}×{len(self.lights)}")
        if c != len(self.channels):
            raise BTFError(f"data has {c} channels but {len(self.channels)} names")
        if self.data.dtype.name not in DTYPES:
            raise BTFError(f"unsupported storage dtype {self.data.dtype}")
        if self.transfer not in ("linear", "srgb"):
            raise BTFError(f"unknown transfer {self.transfer!r}")
        if self.transfer == "srgb" and self.data.dtype != np.uint8:
            raise BTFError("sRGB transfer needs uint8 storage")
        self.channels = tuple(self.channels)

    # -- shape ----------------------------------------------------------------
    @property
    def n_views(self):
        return self.data.shape[0]

    @property
    def n_lights(self):
        return self.data.shape[1]

    @property
    def height(self):
        return self.data.shape[2]

    @property
    def width(self):
        return self.data.shape[3]

    @property
    def n_channels(self):
        return self.data.shape[4]

    @property
    def n_texels(self):
        return self.height * self.width

    @property
    def dtype(self):
        return self.data.dtype.name

    @property
    def nbytes(self):
        return int(self.data.nbytes)

    def __repr__(self):
        return (f"BTF({self.width}×{self.height} texels, {self.n_views} views × {self.n_lights} lights, "
                f"{self.n_channels} ch, {self.dtype}, cosine_included={self.cosine_included})")

    # -- value access ------------------------------------------------------------
    def to_linear(self, stored):
        """Stored values (any shape) -> float32 linear values."""
        if self.data.dtype == np.uint8 and np.ndim(stored) >= 1 and np.size(stored) >= 4096:
            # OpenCV's table lookup: an order of magnitude faster than fancy indexing on large blocks
            import cv2
            a = np.ascontiguousarray(stored)
            return cv2.LUT(a.reshape(-1, a.shape[-1]), self._lut8()).reshape(a.shape)
        if self.transfer == "srgb":
            out = SRGB8_LUT[stored]
        elif self.data.dtype == np.uint8:
            out = np.asarray(stored, dtype=np.float32) / 255.0
        elif self.data.dtype == np.uint16:
            out = np.asarray(stored, dtype=np.float32) / 65535.0
        else:
            out = np.asarray(stored, dtype=np.float32)
        if self.scale != 1.0:
            out = out * np.float32(self.scale)
        return out

    def _lut8(self):
        """float32 (1, 256): 8-bit stored value -> linear value (transfer and scale folded in)."""
        base = SRGB8_LUT if self.transfer == "srgb" else np.arange(256, dtype=np.float32) / np.float32(255.0)
        return (base.astype(np.float64) * float(self.scale)).astype(np.float32).reshape(1, 256)

    def decode_measured(self, iv, il, texels=None):
        """Linear float32 ``(N, T, C)`` at measured pairs ``(iv[i], il[i])``; texels flat ``y·W + x`` or None."""
        iv = np.asarray(iv, dtype=np.int64).ravel()
        il = np.asarray(il, dtype=np.int64).ravel()
        if iv.shape != il.shape:
            raise BTFError("decode_measured needs as many view as light indices", self.path)
        if iv.size and (iv.min() < 0 or iv.max() >= self.n_views or il.min() < 0 or il.max() >= self.n_lights):
            raise BTFError(f"view/light index out of range (views 0..{self.n_views - 1}, "
                           f"lights 0..{self.n_lights - 1})", self.path)
        if texels is None:
            check_alloc(iv.size * self.n_texels * self.n_channels * 4, self.path, "the decoded values")
            return self.to_linear(self.data[iv, il]).reshape(iv.size, self.n_texels, self.n_channels)
        t = np.asarray(texels, dtype=np.int64).ravel()
        if t.size and (t.min() < 0 or t.max() >= self.n_texels):
            raise BTFError(f"texel index out of range (0..{self.n_texels - 1})", self.path)
        check_alloc(iv.size * t.size * self.n_channels * 4, self.path, "the decoded values")
        y, x = np.divmod(t, self.width)
        return self.to_linear(self.data[iv[:, None], il[:, None], y[None, :], x[None, :]])

    def values_at(self, iv, il, texel):
        """One linear value per point (pair ``(iv, il)``, flat texel), float32 ``(N, C)``."""
        y, x = np.divmod(np.asarray(texel, dtype=np.int64), self.width)
        return self.to_linear(self.data[np.asarray(iv), np.asarray(il), y, x, :])

    def image(self, iv, il):
        """Linear float32 image ``(H, W, C)`` of measured view ``iv`` and light ``il``."""
        return self.to_linear(self.data[iv, il])

    def abrdf(self, y, x):
        """Linear float32 apparent BRDF ``(n_views, n_lights, C)`` of texel (y, x)."""
        return self.to_linear(self.data[:, :, y, x, :])

    def rows(self, y0, y1):
        """Linear float32 texel rows ``(n_views, n_lights, y1-y0, W, C)``."""
        return self.to_linear(self.data[:, :, y0:y1])

    def column_block(self, y0, y1):
        """Texel rows y0:y1 of X, float32 ``(n_pairs, (y1-y0)·W·C)``: one strided read of the stored block."""
        raw = self._pread_rows(y0, y1)
        if raw is None:
            raw = np.ascontiguousarray(self.data[:, :, y0:y1]).reshape(self.n_pairs, -1)
            release_pages(self.data)
        return np.ascontiguousarray(self.to_linear(raw), dtype=np.float32)

    def _pread_rows(self, y0, y1):
        """Rows y0:y1 of every image read with pread from the file behind a memmap, or None (not a file).

        Touching a few rows of each image through the mapping maps whole page-cache folios: on this
        machine's kernel a pass over a 400² × 151 × 151 file kept 10 GB of it resident between the
        blocks' releases. pread copies just the rows and maps nothing (the page cache stays reclaimable).
        """
        d = self.data
        fn = getattr(d, "filename", None)
        if fn is None or not d.flags.c_contiguous or getattr(d, "_mmap", None) is None:
            return None
        nv, nl, h, w, c = d.shape
        item = d.dtype.itemsize
        row = w * c * item
        seg = (y1 - y0) * row
        out = np.empty((nv * nl, (y1 - y0) * w * c), dtype=d.dtype)
        buf = memoryview(out.reshape(-1).view(np.uint8))
        base = int(getattr(d, "offset", 0)) + y0 * row
        with open(fn, "rb", buffering=0) as f:
            fd = f.fileno()
            for i in range(nv * nl):
                if os.preadv(fd, [buf[i * seg:(i + 1) * seg]], base + i * h * row) != seg:
                    raise BTFError(f"short read at image {i} (file changed while reading)", fn)
        return out

    def texels(self, flat_idx):
        """ABRDFs of flattened texels (``y * W + x``): float32 ``(T, n_views, n_lights, C)``."""
        flat_idx = np.asarray(flat_idx, dtype=np.int64)
        y, x = np.divmod(flat_idx, self.width)
        return np.moveaxis(self.to_linear(self.data[:, :, y, x, :]), 2, 0)

    def matrix_rows(self, r0, r1):
        """Rows ``r0:r1`` of the BTF matrix X, float32 ``(r1-r0, H*W*C)``.

        Row ``r = v * n_lights + l`` is the image T(v, l) flattened in
        (y, x, c) order. Rows are contiguous in storage, so streaming over
        row blocks reads the file once, sequentially.
        """
        out = self.to_linear(self.stored_rows(r0, r1))
        release_pages(self.data)        # a streamed pass must not keep the whole file resident
        return out

    def stored_rows(self, r0, r1):
        """Rows ``r0:r1`` of X as stored (``dtype``; linear = ``to_linear`` of them)."""
        if self.data.flags.c_contiguous:
            return self.data.reshape(self.n_pairs, -1)[r0:r1]
        p = np.arange(r0, r1)          # a cropped view: copy only these images
        return np.ascontiguousarray(self.data[p // self.n_lights, p % self.n_lights]).reshape(len(p), -1)

    def value_range(self):
        """(min, max) of the linear values, streamed over the stored values."""
        lo, hi = np.inf, -np.inf
        with _HoleProbe(self.data) as holes:
            for r0, r1 in self.iter_row_blocks():
                if holes.rows(r0, r1):         # never stored (a sparse file's hole): zeros, not read
                    lo, hi = min(lo, 0), max(hi, 0)
                    continue
                raw = self.data.reshape(self.n_views * self.n_lights, -1)[r0:r1]
                if raw.dtype.kind == "f":
                    raw = raw.astype(np.float32)
                    if not np.all(np.isfinite(raw)):
                        raise BTFError("BTF values contain NaN/Inf", self.meta.get("path"))
                lo = min(lo, float(raw.min()))
                hi = max(hi, float(raw.max()))
                release_pages(self.data)
        with np.errstate(over="ignore"):
            f = self.to_linear(np.array([lo, hi]).astype(self.data.dtype))
        if not np.all(np.isfinite(f)):
            raise BTFError(f"BTF values times the scale {self.scale:g} overflow to Inf", self.meta.get("path"))
        return float(f[0]), float(f[1])

    def check_finite(self, what=None):
        """Raise BTFError if any value is NaN/Inf (float storage only)."""
        if self.data.dtype.kind == "f":
            self.value_range()

    # -- sub-BTFs (views where basic slicing allows) ------------------------------
    def crop(self, views=None, lights=None, y=None, x=None):
        """A sub-BTF. ``y`` / ``x`` are slices (no copy); ``views`` / ``lights`` index lists (copy)."""
        d = self.data
        vs, ls = self.views, self.lights
        if y is not None or x is not None:
            d = d[:, :, y or slice(None), x or slice(None)]
        if views is not None:
            views = np.atleast_1d(np.asarray(views, dtype=np.int64))
            d = d[views]
            vs = Sampling(self.views.theta[views], self.views.phi[views], name=self.views.name + "-subset")
        if lights is not None:
            lights = np.atleast_1d(np.asarray(lights, dtype=np.int64))
            d = d[:, lights]
            ls = Sampling(self.lights.theta[lights], self.lights.phi[lights], name=self.lights.name + "-subset")
        return BTF(d, vs, ls, self.scale, self.transfer, self.cosine_included, self.channels, dict(self.meta))

    def to_float32(self):
        """An in-memory float32 linear copy (refused above the in-memory limit)."""
        check_alloc(self.data.size * 4, self.meta.get("path"), "a float32 copy of the BTF")
        return BTF(self.to_linear(self.data).astype(np.float32), self.views, self.lights, 1.0, "linear",
                   self.cosine_included, self.channels, dict(self.meta))

    def as_table(self):
        """The table itself (as stored)."""
        return self

    def scaled(self, factor):
        """The same stored table reading values × ``factor`` (no copy)."""
        return BTF(self.data, self.views, self.lights, self.scale * float(factor), self.transfer,
                   self.cosine_included, self.channels, self.meta)

    def info(self):
        """The ``info`` dictionary of the CLI."""
        lo, hi = self.value_range()
        return {
            "format": self.meta.get("format", "memory"), "method": None,
            "width": self.width, "height": self.height,
            "n_views": self.n_views, "n_lights": self.n_lights,
            "channels": list(self.channels), "dtype": self.dtype,
            "transfer": self.transfer, "scale": self.scale,
            "cosine_included": bool(self.cosine_included),
            "value_min": lo, "value_max": hi,
            "view_sampling": self.views.name, "light_sampling": self.lights.name,
            "bytes": self.nbytes,
        }


def _file_mapping(a):
    """The ``mmap`` object behind a (view of a) numpy memmap, or None."""
    while a is not None:
        mm = getattr(a, "_mmap", None)
        if mm is not None:
            return mm
        a = getattr(a, "base", None)
    return None


def release_pages(data):
    """Drop the file pages of a memmapped array from this process's resident set.

    Streaming reads touch the whole file once per pass; without this the
    clean, file-backed pages stay mapped and count as resident memory. The
    page cache keeps them, so the next pass does not go back to the disk.
    """
    import mmap
    mm = _file_mapping(data)
    if mm is not None and hasattr(mmap, "MADV_DONTNEED"):
        try:
            mm.madvise(mmap.MADV_DONTNEED)
        except (OSError, ValueError):
            pass


# ---------------------------------------------------------------------------
# Reading a table through windows (an address-space cap: ``ulimit -v``)
# ---------------------------------------------------------------------------

WINDOW_BYTES = 64 << 20          # address space one read maps at a time


class WindowedFile:
    """A read-only C-ordered array in a file, read by mapping only the windows each access needs.

    It stands in for ``np.memmap`` where the whole file cannot be mapped (a batch scheduler's
    ``ulimit -v`` below the file's size): ``shape``, ``dtype``, ``ndim``, ``size``, ``nbytes``,
    ``flags.c_contiguous``, ``filename``, ``offset``, ``reshape`` (the same bytes, another C-order
    shape) and indexing with ints, slices and integer arrays, as numpy does, returning an ndarray of
    just the selected values. A read maps windows of at most ``WINDOW_BYTES`` over the items it
    needs (images of a 5-D table: the first two axes; rows of a 2-D one), restricted to the rows
    of the next axis that the index selects; regions the file does not store (holes of a sparse
    file) read as zeros without being mapped. ``np.asarray`` of the whole is refused above the
    in-memory limit, and a read that does not fit the address space raises BTFError naming the file.
    """

    def __init__(self, filename, dtype, shape, offset=0):
        self.filename = os.fspath(filename)
        self.dtype = np.dtype(dtype).newbyteorder("<")        # the container's byte order
        self.shape = tuple(int(s) for s in shape)
        self.offset = int(offset)
        self.flags = _ReadOnlyFlags()

    ndim = property(lambda self: len(self.shape))
    size = property(lambda self: int(np.prod(self.shape, dtype=np.int64)))
    nbytes = property(lambda self: self.size * self.dtype.itemsize)
    itemsize = property(lambda self: self.dtype.itemsize)

    def __len__(self):
        return self.shape[0]

    def __repr__(self):
        return f"WindowedFile({self.filename!r}, {self.dtype}, {self.shape})"

    def reshape(self, *shape):
        shape = shape[0] if len(shape) == 1 and isinstance(shape[0], (tuple, list)) else shape
        shape = [int(s) for s in shape]
        if shape.count(-1) == 1:
            rest = int(np.prod([s for s in shape if s != -1], dtype=np.int64))
            shape[shape.index(-1)] = self.size // rest if rest else 0
        if int(np.prod(shape, dtype=np.int64)) != self.size:
            raise ValueError(f"cannot reshape an array of size {self.size} into shape {tuple(shape)}")
        return WindowedFile(self.filename, self.dtype, shape, self.offset)

    def __array__(self, dtype=None, copy=None):
        check_alloc(self.nbytes, self.filename, "the whole BTF table in memory")
        a = self[...]
        return a if dtype is None else a.astype(dtype)

    def __getitem__(self, key):
        key = _full_key(key, self.shape)
        nd = self.ndim
        g = min(2, nd - 1)                       # item axes; axis g is read as a row range of each item
        lead, rk, rest = key[:g], key[g], key[g + 1:]
        # the items to read and the index into them that selects as ``key`` selects from the whole
        if g and all(not isinstance(k, slice) for k in lead) and any(isinstance(k, np.ndarray) for k in lead):
            # advanced indices only (ints act as 0-d arrays): the exact items, one axis in their place
            try:
                ids = np.ravel_multi_index(np.broadcast_arrays(*lead), self.shape[:g])
            except ValueError as e:
                raise IndexError(f"shape mismatch: {e}") from None
            items, pos = np.unique(ids, return_inverse=True)
            items_shape, new_lead = (len(items),), (pos.reshape(ids.shape),)
        else:
            # basic indices (and arrays beside slices): the box of the selected values of each item axis
            sel, new_lead = [], []
            for k, n in zip(lead, self.shape[:g]):
                vals = np.arange(n)[k]
                if isinstance(k, np.ndarray):
                    u = np.unique(vals)
                    sel.append(u)
                    new_lead.append(np.searchsorted(u, vals))
                elif isinstance(k, slice):
                    sel.append(np.sort(vals))
                    new_lead.append(slice(None) if (k.step or 1) > 0 else slice(None, None, -1))
                else:
                    sel.append(np.atleast_1d(vals))
                    new_lead.append(0)
            items_shape = tuple(len(s) for s in sel)
            items = (np.ravel_multi_index(np.meshgrid(*sel, indexing="ij"), self.shape[:g]).ravel()
                     if g else np.zeros(1, np.int64))
        rows = np.arange(self.shape[g])[rk]
        lo, hi = (int(rows.min()), int(rows.max()) + 1) if np.size(rows) else (0, 0)
        if isinstance(rk, slice):
            r = range(*rk.indices(self.shape[g]))
            new_rk = slice(r.start - lo, (r.stop - lo) if r.stop - lo >= 0 else None, r.step) if len(r) \
                else slice(0, 0)
        elif isinstance(rk, np.ndarray):
            new_rk = rows - lo
        else:
            new_rk = int(rows) - lo
        inner = self.shape[g + 1:]
        buf = self._read(items, lo, hi, inner).reshape(items_shape + (hi - lo,) + inner)
        return buf[tuple(new_lead) + (new_rk,) + tuple(rest)]

    def _read(self, items, lo, hi, inner):
        """Rows lo:hi of each item (flat item indices, ascending): ``(len(items), hi-lo, *inner)``."""
        g = self.ndim - 1 - len(inner)
        row = int(np.prod(inner, dtype=np.int64)) * self.dtype.itemsize
        item_bytes = self.shape[g] * row
        seg = (hi - lo) * row
        total = len(items) * seg
        check_alloc(total, self.filename, "the values read")
        try:
            out = np.zeros(total, np.uint8)
        except MemoryError:
            raise BTFError(f"not enough memory (or address space: ulimit -v) for the {total / 2**20:.0f} MiB "
                           "this read needs", self.filename) from None
        if total == 0:
            return out.view(self.dtype)
        starts = self.offset + items.astype(np.int64) * item_bytes + lo * row
        gran = mmap.ALLOCATIONGRANULARITY
        with open(self.filename, "rb") as f:
            fd = f.fileno()
            i = 0
            while i < len(starts):
                # one window: as many whole segments as fit WINDOW_BYTES (at least one, or a piece of it)
                w0 = int(starts[i]) - int(starts[i]) % gran
                j = i + 1
                while j < len(starts) and starts[j] + seg - w0 <= WINDOW_BYTES:
                    j += 1
                if starts[i] + seg - w0 <= WINDOW_BYTES:
                    self._copy(fd, w0, int(starts[j - 1]) + seg, [(int(s), k * seg, seg)
                                                                   for k, s in zip(range(i, j), starts[i:j])], out)
                else:                                      # a segment larger than a window: in pieces
                    s = int(starts[i])
                    for p in range(0, seg, WINDOW_BYTES - gran):
                        n = min(WINDOW_BYTES - gran, seg - p)
                        a = s + p - (s + p) % gran
                        self._copy(fd, a, s + p + n, [(s + p, i * seg + p, n)], out)
                i = j
        return out.view(self.dtype)

    def _copy(self, fd, w0, w1, pieces, out):
        """Copy ``(file offset, out offset, length)`` pieces from the file window ``w0:w1`` into ``out``."""
        pieces = [p for p in pieces if not _is_hole(fd, p[0], p[2])]   # never written: zeros, as ``out`` is
        if not pieces:
            return
        gran = mmap.ALLOCATIONGRANULARITY
        w0 = max(w0, pieces[0][0] - pieces[0][0] % gran)
        w1 = pieces[-1][0] + pieces[-1][2]
        try:
            mm = mmap.mmap(fd, w1 - w0, access=mmap.ACCESS_READ, offset=w0)
        except (OSError, ValueError, MemoryError) as e:
            raise BTFError(f"cannot map {(w1 - w0) / 2**20:.0f} MiB of the data file at offset {w0} ({e})",
                           self.filename) from None
        try:
            src = np.frombuffer(mm, np.uint8)
            for s, o, n in pieces:
                out[o:o + n] = src[s - w0:s - w0 + n]
            del src
        finally:
            mm.close()


class _HoleProbe:
    """Whether rows of X (images, in storage order) lie in a hole of the file behind a 5-D table: the whole
    file's ``np.memmap`` or a :class:`WindowedFile` (anything else, or no ``SEEK_DATA``: never). A context
    manager (it holds the file open)."""

    def __init__(self, data):
        self.fd = None
        if isinstance(data, np.memmap) and isinstance(data.base, mmap.mmap) or isinstance(data, WindowedFile):
            if hasattr(os, "SEEK_DATA") and data.ndim == 5 and data.flags.c_contiguous:
                try:
                    self.fd = os.open(data.filename, os.O_RDONLY)
                except OSError:
                    self.fd = None
                self.offset = int(data.offset)
                self.row = int(np.prod(data.shape[2:], dtype=np.int64)) * data.dtype.itemsize

    def rows(self, r0, r1):
        return self.fd is not None and _is_hole(self.fd, self.offset + r0 * self.row, (r1 - r0) * self.row)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


class _ReadOnlyFlags:
    c_contiguous = True
    writeable = False


def _full_key(key, shape):
    """A tuple of one int, slice or int ndarray per axis (Ellipsis expanded; bool masks to indices)."""
    key = key if isinstance(key, tuple) else (key,)
    if any(k is None for k in key):
        raise TypeError("WindowedFile indexing does not add axes (None)")
    if sum(k is Ellipsis for k in key) > 1:
        raise IndexError("an index can only have a single ellipsis ('...')")
    if Ellipsis in [k for k in key if k is Ellipsis]:
        i = next(n for n, k in enumerate(key) if k is Ellipsis)
        key = key[:i] + (slice(None),) * (len(shape) - len(key) + 1) + key[i + 1:]
    if len(key) > len(shape):
        raise IndexError(f"too many indices: the array is {len(shape)}-dimensional, {len(key)} given")
    key = key + (slice(None),) * (len(shape) - len(key))
    out = []
    for k, n in zip(key, shape):
        if isinstance(k, slice):
            out.append(k)
            continue
        a = np.asarray(k)
        if a.dtype == bool:
            if a.ndim != 1:
                raise IndexError("WindowedFile takes 1-D boolean masks only")
            a = np.flatnonzero(a)
        elif a.size == 0:
            a = a.astype(np.int64)               # ``[]``: numpy's empty list is a float array, an index all the same
        elif a.dtype.kind not in "iu":
            raise IndexError(f"only integers, slices, ellipsis and integer or boolean arrays are valid "
                             f"indices, got {a.dtype}")
        a = np.arange(n)[a]                  # bounds checked (IndexError) and negatives resolved, as numpy does
        out.append(int(a) if a.ndim == 0 and not isinstance(k, np.ndarray) else a)
    return tuple(out)


def _is_hole(fd, start, length):
    """Whether the file stores nothing in ``start:start+length`` (a hole of a sparse file: reads as zeros)."""
    if not hasattr(os, "SEEK_DATA") or length <= 0:
        return False
    try:
        return os.lseek(fd, start, os.SEEK_DATA) >= start + length
    except OSError as e:                     # ENXIO: no data after ``start``; EINVAL etc.: not supported
        return e.errno == errno.ENXIO


def _as_vec(d):
    d = np.asarray(d, dtype=np.float64).ravel()
    if d.size == 2:
        return sph_to_vec(d[0], d[1])
    if d.size == 3:
        return d / max(np.linalg.norm(d), 1e-300)
    raise BTFError(f"a direction is (θ, φ) or (x, y, z), got {d.size} numbers")


# ---------------------------------------------------------------------------
# Native container: a directory with btf.json + data.raw (C-order, memmap-able)
# ---------------------------------------------------------------------------

def write_native(btf: BTFSource, path, chunk_bytes=256 << 20):
    """Write any BTF source as a native container directory, atomically.

    The values are copied in row blocks of ``chunk_bytes`` as stored
    (``stored_rows``): a memmapped table of any size keeps its dtype, transfer
    and scale bit for bit; a model (compressed container, Bonn DFMF/FMF/PVF) is
    decoded block by block to float32. Nothing is held whole in memory.
    """
    path = os.fspath(path)
    shape = (btf.n_views, btf.n_lights, btf.height, btf.width, btf.n_channels)
    dtype = np.dtype(DTYPES[btf.dtype])
    with atomic_dir(path, prefix=".tmp-btf-") as tmp:
        manifest = {
            "format": NATIVE_FORMAT, "version": 1, "kind": "btf",
            "shape": list(shape), "dtype": btf.dtype, "layout": "view,light,y,x,c",
            "row0": "top", "data": "data.raw", "byteorder": "little",
            "scale": float(btf.scale), "transfer": btf.transfer,
            "cosine_included": bool(btf.cosine_included), "channels": list(btf.channels),
            "color_space": "linear-srgb", "views": btf.views.to_json(), "lights": btf.lights.to_json(),
            "meta": _jsonable({k: v for k, v in btf.meta.items() if not k.startswith("_")}),
        }
        per_row = max(1, btf.n_texels * btf.n_channels * max(dtype.itemsize, 4))
        step = max(1, chunk_bytes // per_row)
        # sequential writes, no mapping of the whole output: a file larger than the address space
        # (``ulimit -v``) is written as well as a small one
        with open(os.path.join(tmp, "data.raw"), "wb") as f:
            for r0 in range(0, btf.n_pairs, step):
                r1 = min(btf.n_pairs, r0 + step)
                block = np.empty((r1 - r0, btf.n_texels * btf.n_channels), dtype.newbyteorder("<"))
                block[...] = btf.stored_rows(r0, r1)
                f.write(memoryview(block).cast("B"))
        with open(os.path.join(tmp, NATIVE_MANIFEST), "w") as f:
            json.dump(manifest, f, indent=1)


@contextlib.contextmanager
def atomic_dir(path, prefix=".tmp-"):
    """Yield a temp directory beside ``path``; it replaces ``path`` on success and is removed on any error."""
    path = os.fspath(path)
    parent = os.path.dirname(os.path.abspath(path))
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=prefix, dir=parent)
    try:
        yield tmp
        _replace_dir(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _replace_dir(tmp, path):
    if os.path.isdir(path):
        old = path + ".old-" + os.path.basename(tmp)
        os.replace(path, old)
        os.replace(tmp, path)
        shutil.rmtree(old, ignore_errors=True)
    elif os.path.exists(path):
        raise BTFError("output exists and is not a directory", path)
    else:
        os.replace(tmp, path)


def read_manifest(folder, filename, what, validate=None):
    """The JSON object ``folder/filename`` and its path; one BTFError if it is missing, corrupt or not an object.

    The file must be a regular file of at most ``schema.MAX_MANIFEST_BYTES``
    whose nesting is checked before parsing; ``validate(m, mpath)`` (one of
    the :mod:`.schema` validators) then checks types, ranges and counts and
    returns the manifest with defaults filled in.
    """
    from ..fileio import schema
    mpath = os.path.join(os.fspath(folder), filename)
    if not os.path.lexists(mpath):
        raise BTFError(f"not a {what} (no {filename})", os.fspath(folder))
    m = schema.load_json(mpath, "manifest")
    if not isinstance(m, dict):
        raise BTFError(f"corrupt manifest (a JSON {type(m).__name__}, not an object)", mpath)
    if validate is not None:
        m = validate(m, mpath)
    return m, mpath


def read_native(path, mode="r"):
    """Open a native container directory; the data is memmapped (``mode`` 'r' or 'r+')."""
    from ..fileio import schema
    path = os.fspath(path)
    m, mpath = read_manifest(path, NATIVE_MANIFEST, "native BTF container", validate=schema.native)
    shape = tuple(m["shape"])
    dtype = DTYPES[m["dtype"]]
    views = Sampling.from_json(m["views"], source=mpath)
    lights = Sampling.from_json(m["lights"], source=mpath)
    dpath = schema.confined(path, m["data"], mpath, "data")
    need = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    check_alloc(need, dpath, "the BTF data", on_disk=True)
    from ..fileio.safeio import regular_file
    have = regular_file(dpath, "data file").st_size
    if have != need:
        raise BTFError(f"data file has {have} bytes but the manifest shape {shape} "
                       f"{m['dtype']} needs {need}", dpath)
    data = _map_data(dpath, dtype, shape, mode, need)
    meta = dict(m["meta"])
    meta.update(format="native", path=path)
    return BTF(data, views, lights, m["scale"], m["transfer"], m["cosine_included"], tuple(m["channels"]), meta)


def _address_space_cap():
    """The soft address-space limit of this process in bytes (``ulimit -v``), or None (unlimited, or no such limit)."""
    try:
        import resource
        cap = resource.getrlimit(resource.RLIMIT_AS)[0]
    except (ImportError, AttributeError, OSError, ValueError):
        return None
    return None if cap == resource.RLIM_INFINITY or cap < 0 else int(cap)


def _map_data(dpath, dtype, shape, mode, nbytes):
    """The data file as one ``np.memmap``, or, read-only, a :class:`WindowedFile` where the address space
    cannot hold the whole mapping and the reads beside it (a file above half of ``ulimit -v``, or a mapping
    the kernel refuses for want of address space). Writing needs the whole mapping: BTFError naming the file."""
    dt = np.dtype(dtype).newbyteorder("<")
    cap = _address_space_cap()
    if mode == "r" and cap is not None and nbytes > cap // 2:
        return WindowedFile(dpath, dt, shape)
    try:
        return np.memmap(dpath, dtype=dt, mode=mode, shape=shape)
    except (OSError, MemoryError) as e:
        no_room = isinstance(e, MemoryError) or e.errno == errno.ENOMEM
        if no_room and mode == "r":
            return WindowedFile(dpath, dt, shape)
        limit = f" (the address space is limited to {cap / 2**30:.1f} GiB: ulimit -v)" if no_room and cap else ""
        raise BTFError(f"cannot map the {nbytes / 2**30:.2f} GiB data file{' for writing' if mode != 'r' else ''}"
                       f"{limit}: {e.strerror if isinstance(e, OSError) else 'out of memory'}", dpath) from None


def _jsonable(d):
    out = {}
    for k, v in d.items():
        if isinstance(v, (str, int, float, bool)) or v is None:
            out[k] = v
        elif isinstance(v, (list, tuple)):
            out[k] = [x if isinstance(x, (str, int, float, bool)) else str(x) for x in v]
        elif isinstance(v, dict):
            out[k] = _jsonable(v)
        elif isinstance(v, np.generic):
            out[k] = v.item()
        else:
            out[k] = str(v)
    return out


def empty_native(path, shape, dtype, views, lights, **kw):
    """Create a native container on disk with zeroed data and return it opened 'r+'.

    Used by readers and samplers that produce BTFs larger than RAM: they fill
    ``btf.data`` view by view. The directory appears under its final name
    only via ``finalize_native`` (atomic).
    """
    path = os.fspath(path)
    nv, nl, h, w, c = shape
    check_dims(path, n_views=nv, n_lights=nl, height=h, width=w, channels=c)
    check_alloc(int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize, path, "the BTF", on_disk=True)
    parent = os.path.dirname(os.path.abspath(path))
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=".tmp-btf-", dir=parent)
    stub = BTF(np.zeros((nv, nl, 1, 1, c), dtype=dtype), views, lights, **kw)
    manifest = {
        "format": NATIVE_FORMAT, "version": 1, "kind": "btf", "shape": list(shape),
        "dtype": np.dtype(dtype).name, "layout": "view,light,y,x,c", "row0": "top", "data": "data.raw",
        "byteorder": "little", "scale": float(stub.scale), "transfer": stub.transfer,
        "cosine_included": bool(stub.cosine_included), "channels": list(stub.channels),
        "color_space": "linear-srgb", "views": views.to_json(), "lights": lights.to_json(),
        "meta": _jsonable(stub.meta),
    }
    with open(os.path.join(tmp, NATIVE_MANIFEST), "w") as f:
        json.dump(manifest, f, indent=1)
    with open(os.path.join(tmp, "data.raw"), "wb") as f:      # all zeros, stored as a hole until written
        f.truncate(int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize)
    try:
        btf = read_native(tmp, mode="r+")
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(e, BTFError):
            raise BTFError(e.problem, path) from None      # the output's name, not the temp folder's
        raise
    btf.meta["_final_path"] = path
    btf.meta["_tmp_path"] = tmp
    return btf


def finalize_native(btf: BTF):
    """Flush a BTF from ``empty_native`` and move it to its final path; returns it reopened read-only."""
    tmp, path = btf.meta["_tmp_path"], btf.meta["_final_path"]
    btf.data.flush()
    del btf
    _replace_dir(tmp, path)
    return read_native(path)


def abort_native(btf: BTF):
    """Remove a BTF from ``empty_native`` that will not be finished."""
    shutil.rmtree(btf.meta.get("_tmp_path", ""), ignore_errors=True)
