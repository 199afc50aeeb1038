"""Blender-side rendering: the OSL BTF shader, light wiring, scene builders and the ``render`` job.

Every module here imports bpy; importing this package alone does not.
``register()`` installs the light-wiring handler (``lights.register``) and the render-time check of the
factor images (``guard.register``).
"""
from __future__ import annotations


def register():
    from . import guard, lights, osl_material  # noqa: F401 (osl_material installs its light hooks)
    lights.register()
    guard.register()


def unregister():
    from . import guard, lights
    guard.unregister()
    lights.unregister()
