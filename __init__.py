"""BTF Materials: measured Bidirectional Texture Functions in Blender.

Importing this package does not import bpy; Blender calls ``register()``.
"""
from __future__ import annotations

_modules = ("shaders", "operators")


def _submodules():
    import importlib
    return [importlib.import_module(f".{m}", __package__) for m in _modules]


def register():
    for m in _submodules():
        m.register()


def unregister():
    for m in reversed(_submodules()):
        m.unregister()
