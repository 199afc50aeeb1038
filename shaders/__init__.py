"""Blender-side rendering: the OSL BTF shader, light wiring, scene builders and the ``render`` job.

Every module here imports bpy; importing this package alone does not.
``register()`` installs the light-wiring handler (``lights.register``; it imports the OSL module and the
node-group builder when a material first needs them) and the render-time check of the factor images
(``guard.register``), the save / load handlers that keep .blend files farm-ready (``farm.register``) and
the world light of real-time groups, which follows the scene's world (``world_light.register``), or the
look-dev HDRI a 3D view shows in Material Preview (``lookdev.register``).
"""
from __future__ import annotations


def register():
    import importlib

    from . import farm, guard, lights, lookdev, world_light
    lights.set_osl_loader(lambda: importlib.import_module(".osl_material", __name__))
    lights.set_realtime_loader(lambda: importlib.import_module(".nodegroups", __name__))
    lights.register()
    world_light.register()
    lookdev.register()
    guard.register()
    farm.register()


def unregister():
    from . import farm, guard, lights, lookdev, world_light
    farm.unregister()
    guard.unregister()
    lookdev.unregister()
    world_light.unregister()
    lights.unregister()
