"""Physical scale of a BTF on a mesh (issue 22 item 5): how many times the sample repeats per UV unit so
one sample texel covers its real size on the surface. Pure numpy.

The sample's texel size comes from the file (``surface.sample_texel_mm``: a ``texel_mm`` in its metadata —
the bake records it — or a Bonn header's ``ppmm``), else ``DEFAULT_TEXEL_MM`` (image folders and the
simulated samples record none; the material keeps it editable). The mesh's UV-to-world scale is measured
from the mesh itself: √(world area / UV area), mesh units per UV unit, so UVs in metres (a box
projection: 1) and normalized ones (a Smart UV atlas of a 1 m cube: ≈ 2.4) both read right.
"""
from __future__ import annotations

import numpy as np

from ..errors import BTFError
from . import atlas as A

DEFAULT_TEXEL_MM = 0.25      # mm per sample texel when the file records none (a 256² sample: 64 mm square)


def texel_mm_of(src, default=DEFAULT_TEXEL_MM):
    """``(mm per texel, where from)`` of a BTF source: ``"file"`` (its metadata or Bonn header) or
    ``"default"``."""
    from .surface import sample_texel_mm
    v = sample_texel_mm(src)
    return (v, "file") if v is not None else (float(default), "default")


def uv_world_scale(mesh):
    """Mesh units per UV unit of ``mesh``'s UVs: √(world area / |UV area|) over all its faces."""
    if mesh.uvs is None:
        raise BTFError("the mesh has no UVs", mesh.path)
    world = float(A.face_areas(mesh.positions, mesh.faces).sum())
    uv = float(np.abs(A.uv_areas(mesh.uvs)).sum())
    if not (uv > 0 and world > 0 and np.isfinite(uv) and np.isfinite(world)):
        raise BTFError(f"the UV map or the surface has no area (UV {uv:.3g}, world {world:.3g})", mesh.path)
    return float(np.sqrt(world / uv))


def uv_repeat(texel_mm, texels, units_per_uv, unit_mm=1000.0):
    """Times the sample (``texels`` wide, ``texel_mm`` per texel) repeats per UV unit on a surface with
    ``units_per_uv`` mesh units per UV unit (``uv_world_scale``) and ``unit_mm`` mm per mesh unit: the
    factor the material's UVs are multiplied by (``u' = u · repeat``)."""
    t, n, s, u = float(texel_mm), int(texels), float(units_per_uv), float(unit_mm)
    for name, v in (("texel size", t), ("UV scale", s), ("mesh unit", u)):
        if not (np.isfinite(v) and v > 0):
            raise BTFError(f"absurd {name} {v!r}")
    if n < 1:
        raise BTFError(f"absurd sample width {n}")
    return s * u / (t * n)
