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
import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field

import numpy as np

from .errors import BTFError, check_alloc, check_dims
from .imageio import SRGB8_LUT
from .sampling import Sampling, sph_to_vec

DTYPES = {"uint8": np.uint8, "uint16": np.uint16, "float16": np.float16, "float32": np.float32}
NATIVE_MANIFEST = "btf.json"
NATIVE_FORMAT = "btf_addon-native"


@dataclass
class BTF:
    """A measured or synthetic BTF.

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

    def image(self, iv, il):
        """Linear float32 image ``(H, W, C)`` of measured view ``iv`` and light ``il``."""
        return self.to_linear(self.data[iv, il])

    def abrdf(self, y, x):
        """Linear float32 apparent BRDF ``(n_views, n_lights, C)`` of texel (y, x)."""
        return self.to_linear(self.data[:, :, y, x, :])

    def rows(self, y0, y1):
        """Linear float32 texel rows ``(n_views, n_lights, y1-y0, W, C)``."""
        return self.to_linear(self.data[:, :, y0:y1])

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
        nv, nl, h, w, c = self.data.shape
        flat = self.data.reshape(nv * nl, h * w * c)
        return self.to_linear(flat[r0:r1])

    def iter_row_blocks(self, max_bytes=256 << 20):
        """Yield ``(r0, r1)`` row ranges of X whose float32 block fits ``max_bytes``."""
        m = self.n_views * self.n_lights
        per_row = self.n_texels * self.n_channels * 4
        step = max(1, min(m, max_bytes // max(per_row, 1)))
        for r0 in range(0, m, step):
            yield r0, min(m, r0 + step)

    def value_range(self):
        """(min, max) of the linear values, streamed."""
        lo, hi = np.inf, -np.inf
        for r0, r1 in self.iter_row_blocks():
            raw = self.data.reshape(self.n_views * self.n_lights, -1)[r0:r1]
            if raw.dtype.kind == "f":
                raw = raw.astype(np.float32)
                if not np.all(np.isfinite(raw)):
                    raise BTFError("BTF values contain NaN/Inf", self.meta.get("path"))
            lo = min(lo, float(raw.min()))
            hi = max(hi, float(raw.max()))
        f = self.to_linear(np.array([lo, hi]).astype(self.data.dtype))
        return float(f[0]), float(f[1])

    def check_finite(self, what=None):
        """Raise BTFError if any value is NaN/Inf (float storage only)."""
        if self.data.dtype.kind == "f":
            self.value_range()

    # -- directions --------------------------------------------------------------
    def slice(self, view_dir, light_dir):
        """Linear image ``(H, W, C)`` for any view and light direction.

        Directions are unit vectors (3,) or (θ, φ) pairs in radians; unmeasured
        ones are interpolated barycentrically in both view and light (9 images).
        """
        v = _as_vec(view_dir)
        l = _as_vec(light_dir)
        iv, wv = self.views.interp_weights(v)
        il, wl = self.lights.interp_weights(l)
        out = np.zeros((self.height, self.width, self.n_channels), dtype=np.float32)
        for a in range(3):
            if wv[a] == 0:
                continue
            for b in range(3):
                if wl[b] == 0:
                    continue
                out += np.float32(wv[a] * wl[b]) * self.image(iv[a], il[b])
        return out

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

    def info(self):
        """The ``info`` dictionary of the CLI."""
        lo, hi = self.value_range()
        return {
            "format": self.meta.get("format", "memory"),
            "width": self.width, "height": self.height,
            "n_views": self.n_views, "n_lights": self.n_lights,
            "channels": list(self.channels), "dtype": self.dtype,
            "transfer": self.transfer, "scale": self.scale,
            "cosine_included": bool(self.cosine_included),
            "value_min": lo, "value_max": hi,
            "view_sampling": self.views.name, "light_sampling": self.lights.name,
            "bytes": self.nbytes,
        }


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

def write_native(btf: BTF, path, chunk_bytes=256 << 20):
    """Write ``btf`` as a native container directory, atomically.

    The raw array is copied in chunks, so a memmapped BTF of any size is
    written without loading it whole.
    """
    path = os.fspath(path)
    with atomic_dir(path, prefix=".tmp-btf-") as tmp:
        manifest = {
            "format": NATIVE_FORMAT, "version": 1, "kind": "btf",
            "shape": list(btf.data.shape), "dtype": btf.dtype, "layout": "view,light,y,x,c",
            "row0": "top", "data": "data.raw", "byteorder": "little",
            "scale": float(btf.scale), "transfer": btf.transfer,
            "cosine_included": bool(btf.cosine_included), "channels": list(btf.channels),
            "color_space": "linear-srgb", "views": btf.views.to_json(), "lights": btf.lights.to_json(),
            "meta": _jsonable(btf.meta),
        }
        mm = np.memmap(os.path.join(tmp, "data.raw"), dtype=btf.data.dtype.newbyteorder("<"),
                       mode="w+", shape=btf.data.shape)
        nv = btf.n_views
        per_view = max(1, btf.data[0].nbytes)
        step = max(1, chunk_bytes // per_view)
        for v0 in range(0, nv, step):
            mm[v0:v0 + step] = btf.data[v0:v0 + step]
        mm.flush()
        del mm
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
    from . import schema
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
    from . import schema
    path = os.fspath(path)
    m, mpath = read_manifest(path, NATIVE_MANIFEST, "native BTF container", validate=schema.native)
    shape = tuple(m["shape"])
    dtype = DTYPES[m["dtype"]]
    views = Sampling.from_json(m["views"], source=mpath)
    lights = Sampling.from_json(m["lights"], source=mpath)
    dpath = schema.confined(path, m["data"], mpath, "data")
    need = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    check_alloc(need, dpath, "the BTF data", on_disk=True)
    from .safeio import regular_file
    have = regular_file(dpath, "data file").st_size
    if have != need:
        raise BTFError(f"data file has {have} bytes but the manifest shape {shape} "
                       f"{m['dtype']} needs {need}", dpath)
    data = np.memmap(dpath, dtype=np.dtype(dtype).newbyteorder("<"), mode=mode, shape=shape)
    meta = dict(m["meta"])
    meta.update(format="native", path=path)
    return BTF(data, views, lights, m["scale"], m["transfer"], m["cosine_included"], tuple(m["channels"]), meta)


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
    np.memmap(os.path.join(tmp, "data.raw"), dtype=np.dtype(dtype).newbyteorder("<"), mode="w+", shape=shape).flush()
    btf = read_native(tmp, mode="r+")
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
