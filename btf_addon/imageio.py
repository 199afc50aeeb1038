"""Image files: linear float in, linear float out.

Arrays are ``(H, W, C)`` with row 0 at the **top** of the image (the OpenEXR,
PNG and JPEG convention). All writers are atomic: a temp file in the target
folder, then ``os.replace``.
"""
from __future__ import annotations

import contextlib
import os
import tempfile

import numpy as np

from .errors import BTFError, check_alloc

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "0")

# XYZ (D65) -> linear sRGB (IEC 61966-2-1)
XYZ_TO_SRGB = np.array([[3.2404542, -1.5371385, -0.4985314],
                        [-0.9692660, 1.8760108, 0.0415560],
                        [0.0556434, -0.2040259, 1.0572252]])
SRGB_TO_XYZ = np.linalg.inv(XYZ_TO_SRGB)


def srgb_to_linear(v):
    """sRGB-encoded values in [0, 1] -> linear, elementwise (float array)."""
    v = np.asarray(v, dtype=np.float32)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(v):
    """Linear values -> sRGB-encoded, clipped to [0, 1]."""
    v = np.clip(np.asarray(v, dtype=np.float32), 0.0, 1.0)
    return np.where(v <= 0.0031308, v * 12.92, 1.055 * v ** (1 / 2.4) - 0.055).astype(np.float32)


SRGB8_LUT = srgb_to_linear(np.arange(256) / 255.0)


@contextlib.contextmanager
def atomic_path(path, suffix=None):
    """Yield a temp path beside ``path``; on success rename it onto ``path``."""
    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    ext = suffix if suffix is not None else os.path.splitext(path)[1]
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=ext, dir=d)
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _cv2():
    import cv2  # local import: cv2 is heavy and only needed for PNG/JPEG/HDR
    return cv2


def read_image(path, linearize=True, xyz=False):
    """Read an image file as float32 ``(H, W, C)``, row 0 = top.

    PNG/JPEG/TIFF/BMP (8 or 16 bit) are sRGB-encoded and are linearized when
    ``linearize``. EXR is read as stored (linear); with ``xyz=True`` its
    X, Y, Z channels (UTIA) are converted to linear sRGB. Radiance ``.hdr`` is
    linear. Raises BTFError naming the file if it cannot be read.
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if not os.path.isfile(path):
        raise BTFError("file not found", path)
    if ext == ".exr":
        return read_exr(path, xyz=xyz)
    if ext == ".hdr":
        from .formats.radiance import read_hdr
        return read_hdr(path)
    cv2 = _cv2()
    try:
        img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    except Exception as e:  # cv2 raises on some corrupt files
        raise BTFError(f"unreadable image ({e})", path) from None
    if img is None:
        raise BTFError("unreadable or corrupt image", path)
    if img.ndim == 2:
        img = img[:, :, None]
    if img.shape[2] >= 3:
        img = img[:, :, [2, 1, 0] + list(range(3, img.shape[2]))]  # BGR(A) -> RGB(A)
    if img.dtype == np.uint8:
        return SRGB8_LUT[img] if linearize else img.astype(np.float32) / 255.0
    if img.dtype == np.uint16:
        f = img.astype(np.float32) / 65535.0
        return srgb_to_linear(f) if linearize else f
    return img.astype(np.float32)


def read_exr(path, xyz=False, channels=None):
    """Read an OpenEXR file as float32 ``(H, W, C)``.

    Channel order: R, G, B, A if present, else X, Y, Z, else the named
    ``channels``, else all channels sorted by name.
    """
    import OpenEXR
    path = os.fspath(path)
    try:
        with OpenEXR.File(path, separate_channels=True) as f:
            chans = {k: v.pixels for k, v in f.channels().items()}
    except Exception as e:
        raise BTFError(f"unreadable OpenEXR file ({e})", path) from None
    if not chans:
        raise BTFError("OpenEXR file has no channels", path)
    names = list(chans)
    if channels is not None:
        missing = [c for c in channels if c not in chans]
        if missing:
            raise BTFError(f"OpenEXR file lacks channels {missing}", path)
        order = list(channels)
    elif all(c in chans for c in "RGB"):
        order = ["R", "G", "B"] + (["A"] if "A" in chans else [])
    elif all(c in chans for c in "XYZ"):
        order = ["X", "Y", "Z"]
    else:
        order = sorted(names)
    img = np.stack([np.asarray(chans[c], dtype=np.float32) for c in order], axis=-1)
    if xyz or order[:3] == ["X", "Y", "Z"]:
        # UTIA stores CIE XYZ (D65), in X/Y/Z or in R/G/B-named channels
        img = img[..., :3] @ XYZ_TO_SRGB.T.astype(np.float32)
    return img


def write_exr(path, img, half=False, channel_names=None, header=None):
    """Write float ``(H, W, C)`` (or ``(H, W)``) as ZIP-compressed OpenEXR, atomically.

    Channel names default to R, G, B, A (C ≤ 4) or c0, c1, … .
    """
    import OpenEXR
    img = np.asarray(img)
    if img.ndim == 2:
        img = img[:, :, None]
    h, w, c = img.shape
    if channel_names is None:
        channel_names = ["R", "G", "B", "A"][:c] if c <= 4 else [f"c{i:03d}" for i in range(c)]
        if c == 1:
            channel_names = ["Y"]
    if not np.all(np.isfinite(img)):
        raise BTFError("refusing to write NaN/Inf into an image", path)
    dt = np.float16 if half else np.float32
    if half and np.abs(img).max(initial=0) > 65504:
        raise BTFError("values exceed the half-float range; scale them first", path)
    chans = {n: np.ascontiguousarray(img[:, :, i].astype(dt)) for i, n in enumerate(channel_names)}
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    if header:
        hdr.update(header)
    with atomic_path(path) as tmp:
        with OpenEXR.File(hdr, chans) as f:
            f.write(tmp)


def write_png(path, img, bits=8, srgb=True):
    """Write a float image in [0, 1] (linear when ``srgb``) as 8/16-bit PNG, atomically."""
    cv2 = _cv2()
    img = np.asarray(img, dtype=np.float32)
    if img.ndim == 2:
        img = img[:, :, None]
    if not np.all(np.isfinite(img)):
        raise BTFError("refusing to write NaN/Inf into an image", path)
    v = linear_to_srgb(img) if srgb else np.clip(img, 0, 1)
    maxv = 255 if bits == 8 else 65535
    q = np.round(v * maxv).astype(np.uint8 if bits == 8 else np.uint16)
    if q.shape[2] >= 3:
        q = q[:, :, [2, 1, 0] + list(range(3, q.shape[2]))]
    with atomic_path(path) as tmp:
        if not cv2.imwrite(tmp, q):
            raise BTFError("could not encode PNG", path)


def write_image(path, img):
    """Write by extension: .exr (float32) or .png (8-bit sRGB)."""
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext == ".exr":
        return write_exr(path, img)
    if ext == ".png":
        return write_png(path, img)
    raise BTFError(f"unsupported image extension {ext!r} (use .exr or .png)", path)
