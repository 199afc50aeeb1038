"""Blender glue: operators, panels and properties. Thin: logic lives in btf_addon and shaders."""
from __future__ import annotations

import importlib

_modules = ("apply_material", "panel", "cli_command", "capture_panel", "collect", "prefs", "worker", "import_btf", "assets", "synth_coverage", "pack", "bake_panel")


def _subs():
    return [importlib.import_module(f".{m}", __package__) for m in _modules]


def register():
    for m in _subs():
        m.register()


def unregister():
    for m in reversed(_subs()):
        m.unregister()
