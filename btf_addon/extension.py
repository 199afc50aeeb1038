"""Load the repository root (the Blender extension) as a package outside Blender.

Inside Blender the extension is ``bl_ext.<repo>.btf_material`` and its
sub-packages import each other relatively. Outside (tests, ``python -m
btf_addon render``) this loader imports the root as ``btf_material`` and makes
``btf_material.btf_addon`` the very same module object as ``btf_addon``, so
there is one copy of the core and one method registry. Importing the root does
not import bpy; ``register()`` does.
"""
from __future__ import annotations

import importlib.util
import os
import sys

EXTENSION_PACKAGE = "btf_material"
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load_extension(name=EXTENSION_PACKAGE):
    """Return the extension root package (imported once)."""
    if name in sys.modules:
        return sys.modules[name]
    core = sys.modules[__package__]
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, "__init__.py"),
                                                  submodule_search_locations=[ROOT])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    sys.modules[f"{name}.btf_addon"] = core
    for sub in list(sys.modules):
        if sub.startswith(__package__ + "."):
            sys.modules[f"{name}.{sub}"] = sys.modules[sub]
    mod.btf_addon = core
    spec.loader.exec_module(mod)
    return mod


def child_command(module, argv):
    """The command running ``<extension>.<module>.main(argv)`` with bpy in a child Python (this checkout
    loaded as the extension package): for the Blender-side jobs outside Blender (render, batch, scene
    analysis, coverage)."""
    code = ("import importlib, sys; from btf_addon.extension import load_extension; "
            f"sys.exit(importlib.import_module(load_extension().__name__ + '.{module}').main(sys.argv[1:]))")
    return [sys.executable, "-c", code, *[str(a) for a in argv]]


def child_env():
    """``os.environ`` with this checkout first on ``PYTHONPATH`` (the child imports ``btf_addon`` from it)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env
