"""``blender -c btf …``: the same CLI as ``python -m btf_addon``."""
from __future__ import annotations

import bpy

_handle = None


def btf_command(argv):
    from ..btf_addon.cli import main
    return main(list(argv))


def register():
    global _handle
    if _handle is None and hasattr(bpy.utils, "register_cli_command"):
        _handle = bpy.utils.register_cli_command("btf", btf_command)


def unregister():
    global _handle
    if _handle is not None:
        bpy.utils.unregister_cli_command(_handle)
        _handle = None
