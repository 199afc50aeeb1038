"""World light for the real-time group: the world's data stored on the material (seed §5.5)."""
from __future__ import annotations

import os

import bpy
import numpy as np


# The world in the real-time group (``btf_addon/render/worldlight.py``): K suns through the lamp-slot body and the
# SH remainder by radiance transfer, occluded by an Ambient Occlusion node (Cycles SVM: traced rays; EEVEE: its
# horizon scan). Every value is an input of the group node (saved with the material), the transfer texture a
# packed image: a .blend renders the same without the add-on.
WORLD_AO_SAMPLES = 4          # rays per shading point (Cycles); the noise averages out over the render samples
WORLD_AO_DISTANCE = 100.0     # metres: the world is at infinity, so nearly everything in a scene occludes it
TRANSFER_IMAGE_PROP = "btf_transfer_key"
BENT_IMAGE_PROP = "btf_bent_key"


def transfer_image(lf, order):
    """The radiance-transfer texture of ``lf`` (``worldlight.transfer_atlas``) as a packed float image (Non-Color,
    Closest through ``_Tree.fetch``), reused while the folder's angular atlas and the order are the same."""
    import hashlib
    from ...btf_addon.render import worldlight
    an = lf.manifest["angular"]
    rec = lf.manifest.get("files", {}).get(an["file"], {}) if isinstance(lf.manifest.get("files"), dict) else {}
    key = hashlib.sha1(f"{lf.path}|{an['file']}|{rec}|{os.path.getmtime(os.path.join(lf.path, an['file']))}|"
                       f"{order}".encode()).hexdigest()[:12]
    for img in bpy.data.images:
        if img.get(TRANSFER_IMAGE_PROP) == key:
            return img
    atlas = worldlight.transfer_atlas(lf, order)
    h, w = atlas.shape[:2]
    img = bpy.data.images.new(f"BTF transfer o{order} {key}", w, h, alpha=True, float_buffer=True)
    img.colorspace_settings.is_data = True
    img.alpha_mode = "CHANNEL_PACKED"
    # Blender's pixel buffer runs bottom-up, the atlas top-down
    img.pixels.foreach_set(np.ascontiguousarray(atlas[::-1]).reshape(-1).astype(np.float32))
    img.update()
    img.pack()
    img[TRANSFER_IMAGE_PROP] = key
    return img


def bent_image(folder):
    """The BTF's bent normal per measured view (``worldlight.bent_normals``) as a packed NV × 1 float image
    (Non-Color, xyz = the local direction), reused while the folder's angular atlas is the same."""
    import hashlib
    from ...btf_addon.render import worldlight
    from ...btf_addon.render.factor_images import load_factor_images
    lf = load_factor_images(folder)
    an = lf.manifest["angular"]
    key = hashlib.sha1(f"{lf.path}|{an['file']}|{os.path.getmtime(os.path.join(lf.path, an['file']))}|"
                       f"bent".encode()).hexdigest()[:12]
    for img in bpy.data.images:
        if img.get(BENT_IMAGE_PROP) == key:
            return img
    b = worldlight.bent_normals(lf)
    px = np.concatenate([b, np.ones((len(b), 1), np.float32)], axis=1)
    img = bpy.data.images.new(f"BTF bent normals {key}", len(b), 1, alpha=True, float_buffer=True)
    img.colorspace_settings.is_data = True
    img.alpha_mode = "CHANNEL_PACKED"
    img.pixels.foreach_set(px.reshape(-1).astype(np.float32))
    img.update()
    img.pack()
    img[BENT_IMAGE_PROP] = key
    return img
