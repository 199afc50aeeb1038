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


def _data_image_key(lf, tag):
    """A key of ``lf``'s folder, its angular atlas (name, record, time) and ``tag``: a data image built from them is
    reused while they are the same."""
    import hashlib
    an = lf.manifest["angular"]
    rec = lf.manifest.get("files", {}).get(an["file"], {}) if isinstance(lf.manifest.get("files"), dict) else {}
    return hashlib.sha1(f"{lf.path}|{an['file']}|{rec}|{os.path.getmtime(os.path.join(lf.path, an['file']))}|"
                        f"{tag}".encode()).hexdigest()[:12]


def _packed_data_image(name, prop, key, make):
    """The packed float image (Non-Color) whose ``prop`` is ``key``: the one already in the file, or a new one of
    ``make()`` (H, W, 4, top row first), computed only then."""
    for img in bpy.data.images:
        if img.get(prop) == key:
            return img
    rgba = make()
    h, w = rgba.shape[:2]
    img = bpy.data.images.new(f"{name} {key}", w, h, alpha=True, float_buffer=True)
    img.colorspace_settings.is_data = True
    img.alpha_mode = "CHANNEL_PACKED"
    # Blender's pixel buffer runs bottom-up
    img.pixels.foreach_set(np.ascontiguousarray(rgba[::-1]).reshape(-1).astype(np.float32))
    img.update()
    img.pack()
    img[prop] = key
    return img


def transfer_image(lf, order):
    """The radiance-transfer texture of ``lf`` (``worldlight.transfer_atlas``) as a packed float image (Non-Color,
    Closest through ``_Tree.fetch``), reused while the folder's angular atlas and the order are the same."""
    from ...btf_addon.render import worldlight
    return _packed_data_image(f"BTF transfer o{order}", TRANSFER_IMAGE_PROP, _data_image_key(lf, order),
                              lambda: worldlight.transfer_atlas(lf, order))


def bent_image(lf):
    """The BTF's bent normal per measured view (``worldlight.bent_normals``) as a packed NV × 1 float image
    (Non-Color, xyz = the local direction), reused while the folder's angular atlas is the same."""
    from ...btf_addon.render import worldlight

    def make():
        b = worldlight.bent_normals(lf)
        return np.concatenate([b, np.ones((len(b), 1), np.float32)], axis=1)[None]
    return _packed_data_image("BTF bent normals", BENT_IMAGE_PROP, _data_image_key(lf, "bent"), make)
