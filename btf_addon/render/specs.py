"""Camera and light specs of ``btf render`` (``top-ortho``, ``orbit:…``, ``sun:…`` …) -> plain dicts.

Shared by the render CLI, the numpy reference renderer and the Blender scene builders
(``shaders/scene.py`` states the conventions), so it sits below all three.
"""
from __future__ import annotations

import os

from ..errors import BTFError

CAMERA_HELP = "top-ortho | orbit:THETA,PHI,DIST (degrees, metres)"
LIGHT_HELP = ("sun:THETA,PHI[,S] | point:X,Y,Z[,P] | spot:X,Y,Z[,P[,SIZE[,BLEND]]] | area:X,Y,Z[,P[,SIZE]] | "
              "env:FILE.exr[,S]   (repeatable; degrees, metres, W/m² for suns, W otherwise)")


def _floats(text, spec, n_min, n_max):
    try:
        vals = [float(t) for t in text.split(",")] if text else []
    except ValueError:
        raise BTFError(f"{spec!r}: expected comma-separated numbers") from None
    if not n_min <= len(vals) <= n_max:
        want = str(n_min) if n_min == n_max else f"{n_min} to {n_max}"
        raise BTFError(f"{spec!r}: expected {want} numbers, got {len(vals)}")
    if not all(v == v and abs(v) != float("inf") for v in vals):
        raise BTFError(f"{spec!r}: numbers must be finite")
    return vals


def parse_camera(spec):
    """``top-ortho`` or ``orbit:THETA,PHI,DIST`` -> dict (degrees, metres)."""
    if spec == "top-ortho":
        return {"kind": "top-ortho"}
    kind, _, rest = spec.partition(":")
    if kind == "orbit":
        th, ph, dist = _floats(rest, spec, 3, 3)
        if dist <= 0:
            raise BTFError(f"{spec!r}: the orbit distance must be positive")
        return {"kind": "orbit", "theta": th, "phi": ph, "dist": dist}
    raise BTFError(f"unknown camera {spec!r} ({CAMERA_HELP})")


def parse_light(spec):
    """One ``--light`` spec -> dict (see LIGHT_HELP; defaults as in shaders/scene.py)."""
    kind, _, rest = spec.partition(":")
    if kind == "sun":
        v = _floats(rest, spec, 2, 3)
        th, ph, s = v[0], v[1], v[2] if len(v) > 2 else 1.0
        if not 0 <= th <= 90:
            raise BTFError(f"{spec!r}: sun θ must be within 0..90 degrees")
        return {"kind": "sun", "theta": th, "phi": ph, "strength": s}
    if kind == "point":
        v = _floats(rest, spec, 3, 4)
        return {"kind": "point", "pos": tuple(v[:3]), "power": v[3] if len(v) > 3 else 100.0}
    if kind == "spot":
        v = _floats(rest, spec, 3, 6)
        d = {"kind": "spot", "pos": tuple(v[:3]), "power": v[3] if len(v) > 3 else 100.0,
             "size": v[4] if len(v) > 4 else 60.0, "blend": v[5] if len(v) > 5 else 0.15}
        if not 0 < d["size"] <= 180 or not 0 <= d["blend"] <= 1:
            raise BTFError(f"{spec!r}: spot size must be in (0, 180] degrees and blend in [0, 1]")
        return d
    if kind == "area":
        v = _floats(rest, spec, 3, 5)
        d = {"kind": "area", "pos": tuple(v[:3]), "power": v[3] if len(v) > 3 else 100.0,
             "size": v[4] if len(v) > 4 else 0.25}
        if d["size"] <= 0:
            raise BTFError(f"{spec!r}: the area size must be positive")
        return d
    if kind == "env":
        path, strength = rest, 1.0
        head, sep, tail = rest.rpartition(",")
        if sep:
            try:
                path, strength = head, float(tail)
            except ValueError:
                pass    # a comma inside the file name
        if not path:
            raise BTFError(f"{spec!r}: env needs an image file")
        if not os.path.isfile(path):
            raise BTFError("environment map not found", path)
        return {"kind": "env", "path": os.path.abspath(path), "strength": strength}
    raise BTFError(f"unknown light {spec!r} ({LIGHT_HELP})")
