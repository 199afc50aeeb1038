"""The 2-D pictures of synthesis: the sample's frontal image and its display scaling (``synth`` CLI, mesh runs,
benchmarks)."""
from __future__ import annotations

import numpy as np


def frontal_image(src):
    """Linear float32 ``(H, W, C)`` image of the measured view and light nearest the surface normal, and
    their indices ``(iv, il)``."""
    n = np.array([[0.0, 0.0, 1.0]])
    iv = int(src.views.nearest(n)[0])
    il = int(src.lights.nearest(n)[0])
    img = src.decode_measured(np.array([iv]), np.array([il]))[0]
    return np.asarray(img, dtype=np.float32).reshape(src.height, src.width, -1), (iv, il)


def display(img, white):
    """``img`` ``(H, W, C)`` divided by ``white`` and clipped to [0, 1], NaN/Inf made finite, as RGB."""
    img = np.clip(np.nan_to_num(img / white, nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)
    if img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    return img[..., :3]
