"""The one interface every compression method implements.

    comp = encode(btf, "fmf", components=8)     # -> Compressed
    comp.decode_measured(iv, il, texels)         # (N, T, C) at measured pairs
    comp.decode(view_dirs, light_dirs, texels)   # (N, T, C) at any directions
    comp.nbytes, comp.encode_s, comp.save(dir), load_compressed(dir)

Texels are flat indices ``y * width + x`` (row 0 = top); ``None`` means all.
Methods that are discrete in angle get barycentric interpolation over the 3
nearest measured views × 3 nearest lights from this base class; methods that
are continuous in angle (Lafortune lobes) override ``decode``.
"""
from __future__ import annotations

import json
import os
import time

import numpy as np

from ..btf import NATIVE_FORMAT, _jsonable, atomic_dir, read_manifest
from ..errors import BTFError
from ..sampling import Sampling, sph_to_vec

COMPRESSED_MANIFEST = "compressed.json"
METHODS: dict = {}


def register_method(name):
    """Class decorator: make ``cls.encode(btf, **params)`` available as method ``name``."""
    def deco(cls):
        cls.method = name
        METHODS[name] = cls
        return cls
    return deco


def encode(btf, method, **params):
    """Compress ``btf`` with ``method`` (a key of METHODS); records ``encode_s``."""
    try:
        cls = METHODS[method]
    except KeyError:
        raise BTFError(f"unknown compression method {method!r}; known: {', '.join(sorted(METHODS))}") from None
    _check_params(cls, method, params)
    btf.check_finite()
    t0 = time.perf_counter()
    comp = cls.encode(btf, **params)
    comp.encode_s = time.perf_counter() - t0
    return comp


def _check_params(cls, method, params):
    """BTFError for a parameter the method's ``encode`` does not name (``**params`` methods check their own)."""
    import inspect
    sig = inspect.signature(cls.encode)
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in sig.parameters.values()):
        return
    known = [n for n in sig.parameters if n != "btf"]
    extra = sorted(set(params) - set(known))
    if extra:
        raise BTFError(f"method {method!r} takes no parameter {', '.join(extra)}; it takes: {', '.join(known)}")


class Compressed:
    """Base class of compressed BTFs.

    Subclasses set ``self.arrays`` (name -> ndarray, everything that is
    stored) and ``self.params`` (JSON-able), and implement
    ``decode_measured``. ``nbytes`` counts the stored arrays.
    """

    method = "base"

    def __init__(self, views: Sampling, lights: Sampling, width: int, height: int,
                 channels=("R", "G", "B"), cosine_included=True, params=None, arrays=None, info=None):
        self.views = views
        self.lights = lights
        self.width = int(width)
        self.height = int(height)
        self.channels = tuple(channels)
        self.cosine_included = bool(cosine_included)
        self.params = dict(params or {})
        self.arrays = dict(arrays or {})
        self.info_ = dict(info or {})   # fit diagnostics: converged, iterations, quant error, …
        self.encode_s = float("nan")

    # -- sizes -----------------------------------------------------------------
    @property
    def n_texels(self):
        return self.width * self.height

    @property
    def n_channels(self):
        return len(self.channels)

    @property
    def nbytes(self):
        return int(sum(a.nbytes for a in self.arrays.values()))

    def __repr__(self):
        return f"{type(self).__name__}({self.method}, {self.params}, {self.nbytes} bytes)"

    # -- decoding ----------------------------------------------------------------
    def decode_measured(self, iv, il, texels=None):
        """Values at measured (view, light) index pairs.

        Parameters
        ----------
        iv, il : int arrays, shape (N,)
        texels : int array (T,) of flat texel indices, or None for all

        Returns
        -------
        float32 array (N, T, C), linear values.
        """
        raise TypeError(f"{type(self).__name__} must implement decode_measured")

    def decode(self, view_dirs, light_dirs, texels=None):
        """Values at arbitrary directions ``(N, 3)`` each; float32 ``(N, T, C)``."""
        v = np.asarray(view_dirs, dtype=np.float64).reshape(-1, 3)
        l = np.asarray(light_dirs, dtype=np.float64).reshape(-1, 3)
        if len(v) != len(l):
            raise BTFError("decode needs as many view as light directions")
        iv, wv = self.views.interp_weights(v)
        il, wl = self.lights.interp_weights(l)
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

    def decode_image(self, iv, il):
        """Image ``(H, W, C)`` of a measured pair."""
        return self.decode_measured(np.array([iv]), np.array([il]))[0].reshape(self.height, self.width, -1)

    def decode_all(self, texels=None, max_bytes=256 << 20):
        """Every measured pair: float32 ``(n_views, n_lights, T, C)``."""
        nv, nl = len(self.views), len(self.lights)
        T = self.n_texels if texels is None else len(np.asarray(texels))
        out = np.empty((nv * nl, T, self.n_channels), dtype=np.float32)
        step = max(1, max_bytes // max(1, T * self.n_channels * 4))
        pairs = np.arange(nv * nl)
        for s in range(0, nv * nl, step):
            p = pairs[s:s + step]
            out[s:s + step] = self.decode_measured(p // nl, p % nl, texels)
        return out.reshape(nv, nl, T, self.n_channels)

    def slice(self, view_dir, light_dir):
        """Image ``(H, W, C)`` for one direction pair (vector or (θ, φ) radians)."""
        from ..btf import _as_vec
        v = _as_vec(view_dir)[None]
        l = _as_vec(light_dir)[None]
        return self.decode(v, l)[0].reshape(self.height, self.width, self.n_channels)

    def value_range(self):
        """(min, max) of the decoded values at every measured pair, streamed.

        Raises BTFError naming the source if any decoded value is NaN/Inf (corrupt factors).
        """
        lo, hi = np.inf, -np.inf
        nv, nl = len(self.views), len(self.lights)
        step = max(1, (64 << 20) // max(1, self.n_texels * self.n_channels * 4))
        for s in range(0, nv * nl, step):
            p = np.arange(s, min(nv * nl, s + step))
            d = self.decode_measured(p // nl, p % nl)
            if not np.all(np.isfinite(d)):
                bad = int(p[np.nonzero(~np.all(np.isfinite(d.reshape(len(p), -1)), axis=1))[0][0]])
                raise BTFError(f"decoded values contain NaN/Inf (first at view {bad // nl}, light {bad % nl}): "
                               "the factors are corrupt", getattr(self, "path", None))
            lo, hi = min(lo, float(d.min())), max(hi, float(d.max()))
        return lo, hi

    def info(self):
        lo, hi = self.value_range()
        nv, nl = len(self.views), len(self.lights)
        return {"format": f"compressed:{self.method}", "method": self.method, "params": self.params,
                "width": self.width, "height": self.height, "n_views": nv, "n_lights": nl,
                "channels": list(self.channels), "dtype": "float32",
                "cosine_included": self.cosine_included, "value_min": lo, "value_max": hi,
                "bytes": self.nbytes, "encode_s": self.encode_s, "fit": _jsonable(self.info_)}

    # -- persistence --------------------------------------------------------------
    def save(self, path):
        """Write a container directory (compressed.json + one .npy per array), atomically."""
        path = os.fspath(path)
        with atomic_dir(path, prefix=".tmp-comp-") as tmp:
            arrays = {}
            for name, a in self.arrays.items():
                fn = f"{name}.npy"
                np.save(os.path.join(tmp, fn), np.ascontiguousarray(a), allow_pickle=False)
                arrays[name] = {"file": fn, "dtype": a.dtype.name, "shape": list(a.shape)}
            m = {"format": NATIVE_FORMAT, "version": 1, "kind": "compressed", "method": self.method,
                 "params": _jsonable(self.params), "width": self.width, "height": self.height,
                 "channels": list(self.channels), "cosine_included": self.cosine_included,
                 "views": self.views.to_json(), "lights": self.lights.to_json(), "arrays": arrays,
                 "encode_s": self.encode_s, "info": _jsonable(self.info_)}
            with open(os.path.join(tmp, COMPRESSED_MANIFEST), "w") as f:
                json.dump(m, f, indent=1)

    @classmethod
    def from_state(cls, views, lights, width, height, channels, cosine_included, params, arrays, info):
        """Rebuild from saved state; subclasses override when they keep derived fields."""
        return cls(views, lights, width, height, channels, cosine_included, params, arrays, info)


def paired_dirs(view_dirs, light_dirs):
    """Unit view and light directions, float64 ``(N, 3)`` each; BTFError if their counts differ."""
    v = np.asarray(view_dirs, dtype=np.float64).reshape(-1, 3)
    l = np.asarray(light_dirs, dtype=np.float64).reshape(-1, 3)
    if len(v) != len(l):
        raise BTFError("decode needs as many view as light directions")
    v = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-300)
    l = l / np.maximum(np.linalg.norm(l, axis=1, keepdims=True), 1e-300)
    return v, l


def is_compressed_dir(path):
    return os.path.isfile(os.path.join(os.fspath(path), COMPRESSED_MANIFEST))


def load_compressed(path):
    """Open a directory written by ``Compressed.save``.

    The manifest is validated against :data:`btf_addon.schema.COMPRESSED`,
    array files must be regular files inside the folder whose ``.npy`` header
    matches the manifest, and one probe decode at the first and last
    (view, light, texel) proves that the arrays fit the declared counts.
    """
    from .. import schema
    from ..safeio import regular_file
    path = os.fspath(path)
    m, mpath = read_manifest(path, COMPRESSED_MANIFEST, "compressed BTF container", validate=schema.compressed)
    from . import load_methods
    load_methods()
    cls = METHODS.get(m["method"])
    if cls is None:
        raise BTFError(f"method: unknown compression method {m['method']!r}", mpath)
    arrays = {}
    for name, spec in m["arrays"].items():
        fp = schema.confined(path, spec["file"], mpath, f"arrays.{name}.file")
        regular_file(fp, "array file")
        try:
            a = np.load(fp, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:
            raise BTFError(f"unreadable array ({e})", fp) from None
        if not isinstance(a, np.ndarray) or list(a.shape) != list(spec["shape"]) or a.dtype.name != spec["dtype"]:
            raise BTFError(f"array is {getattr(a, 'dtype', '?')}{getattr(a, 'shape', '')}, manifest says "
                           f"{spec['dtype']}{spec['shape']}", fp)
        arrays[name] = np.asarray(a)
    views, lights = Sampling.from_json(m["views"], mpath), Sampling.from_json(m["lights"], mpath)
    try:
        comp = cls.from_state(views, lights, m["width"], m["height"], m["channels"], m["cosine_included"],
                              m["params"], arrays, m["info"])
        last = (len(views) - 1, len(lights) - 1, m["width"] * m["height"] - 1)
        for iv, il, t in ((0, 0, 0), last):
            comp.decode_measured(np.array([iv]), np.array([il]), np.array([t]))
    except BTFError as e:
        raise BTFError(f"{e.problem} (arrays do not fit the manifest)", e.path or mpath) from None
    except (KeyError, IndexError, TypeError, ValueError, AttributeError, ZeroDivisionError) as e:
        raise BTFError(f"arrays or params do not fit method {m['method']!r} with {len(views)} views, "
                       f"{len(lights)} lights, {m['width']}×{m['height']} texels and {len(m['channels'])} "
                       f"channels ({type(e).__name__}: {e})", mpath) from None
    e = m["encode_s"]
    comp.encode_s = float(e) if isinstance(e, (int, float)) and not isinstance(e, bool) else float("nan")
    return comp
