"""The viewport's look-dev HDRI as the real-time group's world (issue 21: "a BTF looks right the moment it
is applied").

Material Preview, and a Rendered view with "Scene World" off, light the scene with one of Blender's
studio-light HDRIs (Preferences › Lights › HDRIs; the files are ``datafiles/studiolights/world/*.exr`` or
the user's own), not with the scene's world. The real-time group is an Emission of the BTF under the world
data on its node, so without help it shows the scene world's light (or black) there.

What Blender does (EEVEE's look-dev module, ``eevee_lookdev.cc``): the look-dev world is the equirect map
through Generated coordinates and a Background of strength ``studiolight_intensity``; the captured probe is
then rotated about −Z by ``studiolight_rotate_z``, and camera rays see the map through a Vector Rotate about
+Z by the same angle. So the radiance arriving from world direction d is ``intensity · map(R_z(θ)·d)``,
exactly a world of Environment Texture ← Mapping (Point, rotation (0, 0, θ)) ← Generated, which
``world_light.read_world`` reads as ``lookup = R·d``. This module hands ``world_light`` that world while a
3D view shows it: ``world_light.world_key`` and ``read_world`` ask :func:`current` first.

When the look-dev world is used, and when not:

* only in a window session (``bpy.app.background`` has no viewport: :data:`ENABLED` is off there, so
  ``blender -b`` and farm nodes never compute it);
* never for a render: ``render_init`` suspends it (``render_pre``, which follows, then recomputes the
  scene world's data), ``render_complete`` / ``render_cancel`` resume;
* never in a saved file: ``save_pre`` suspends it and writes the scene world's data onto the nodes, so a
  .blend opened on a node without the add-on renders the scene world; ``save_post`` resumes;
* a timer (:func:`poll`, every :data:`POLL_S` s) notices a view switching shading mode, HDRI, rotation or
  strength — none of which is a depsgraph update — and refreshes the following materials.

Limits, said in the material's notes (the panel shows them): Material Preview leaves scene lamps out
unless "Scene Lights" is on, but the group's lamp slots are driven by the lamps themselves, so they still
light the BTF there; "World Space Lighting" off (the HDRI turning with the view) is shown as world-fixed.
"""
from __future__ import annotations

import math
import os

import bpy
import numpy as np

from . import world_light

POLL_S = 0.5
ENABLED = not bpy.app.background
_suspended = []
_last = [None]


class LookdevWorld:
    """One view's look-dev world: ``name`` (the HDRI), ``path``, ``rotation`` (rad about Z), ``intensity``."""

    def __init__(self, name, path, rotation, intensity, view_space):
        self.name, self.path = str(name), str(path)
        self.rotation, self.intensity = float(rotation), float(intensity)
        self.view_space = bool(view_space)
        try:
            st = os.stat(self.path)
            stamp = f"{st.st_size}:{int(st.st_mtime)}"
        except OSError:
            stamp = "missing"
        self.key = f"lookdev:{self.name}:{self.rotation:.6f}:{self.intensity:.6f}:{stamp}"

    def lookup_rotation(self):
        """3×3 ``R`` with lookup direction = R·d (d a world direction): R_z(θ)."""
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def read(self, scene):
        """``(env (H, W, 3) float32, rotation 3×3, notes)`` as ``world_light.read_world`` returns them."""
        from ..btf_addon.errors import BTFError
        from ..btf_addon.fileio.imageio import read_image
        scene_world = scene.world.name if scene.world is not None else "none"
        note = (f"viewport: Material Preview's look-dev HDRI {self.name!r} (rotation "
                f"{math.degrees(self.rotation):.0f}°, strength {self.intensity:g}) lights the BTF; F12 renders "
                f"and saved files use the scene world ({scene_world!r}); scene lamps still light it through "
                f"the group's lamp slots")
        if self.view_space:
            note += "; 'World Space Lighting' is off, but the BTF is lit world-fixed (as with it on)"
        try:
            arr = read_image(self.path)
        except (BTFError, OSError, ValueError) as e:
            return None, None, [f"viewport: look-dev HDRI {self.name!r} cannot be read ({e}); the BTF shows "
                                f"no world light in Material Preview — switch the view's Scene World on"]
        if arr.ndim == 2:
            arr = arr[..., None]
        if arr.shape[2] < 3:
            arr = np.repeat(arr[..., :1], 3, axis=2)
        return arr[..., :3].astype(np.float32) * np.float32(self.intensity), self.lookup_rotation(), [note]


def _engine_is_eevee(scene):
    return scene.render.engine.startswith("BLENDER_EEVEE")


def view_lookdev(shading, scene):
    """The :class:`LookdevWorld` a 3D view's ``shading`` lights objects with, or None when it shows the scene
    world (or no world light: Solid, Wireframe)."""
    if shading.type == "MATERIAL":
        if shading.use_scene_world:
            return None
    elif shading.type == "RENDERED":
        # both render engines show the look-dev HDRI in a Rendered view with Scene World off
        if shading.use_scene_world_render:
            return None
    else:
        return None
    sl = shading.selected_studio_light
    if sl is None or not sl.path:
        return None
    return LookdevWorld(sl.name, sl.path, shading.studiolight_rotate_z, shading.studiolight_intensity,
                        not shading.use_studiolight_view_rotation)


def _views(wm):
    for win in wm.windows:
        scr = win.screen
        if scr is None:
            continue
        for area in scr.areas:
            if area.type == "VIEW_3D":
                for sp in area.spaces:
                    if sp.type == "VIEW_3D":
                        yield sp


def current(scene):
    """The look-dev world the scene's BTF groups should follow now, or None (the scene world): the first 3D view
    of the window manager that shows a look-dev HDRI, unless disabled or suspended (a render, a save)."""
    if not ENABLED or _suspended:
        return None
    wm = getattr(bpy.context, "window_manager", None)
    if wm is None:
        return None
    for sp in _views(wm):
        lw = view_lookdev(sp.shading, scene)
        if lw is not None:
            return lw
    return None


def _refresh():
    scene = getattr(bpy.context, "scene", None)
    if scene is not None:
        world_light.refresh(scene)


def poll():
    """Refresh the following materials when what the viewport shows changed; returns the next interval."""
    try:
        scene = getattr(bpy.context, "scene", None)
        if scene is None:
            return POLL_S
        lw = current(scene)
        key = None if lw is None else lw.key
        if key != _last[0]:
            _last[0] = key
            world_light.refresh(scene)
    except Exception as e:      # noqa: BLE001 — a timer that raises is dropped by Blender; say it, keep polling
        print(f"BTF: look-dev world not updated: {e}")
    return POLL_S


@bpy.app.handlers.persistent
def _suspend(*_args):
    if not _suspended:
        _suspended.append(1)


@bpy.app.handlers.persistent
def _suspend_and_refresh(*_args):
    _suspend()
    _refresh()


@bpy.app.handlers.persistent
def _resume(*_args):
    _suspended.clear()
    _last[0] = "resumed"      # the next poll refreshes whatever the view shows


_HANDLERS = (("render_init", _suspend), ("render_complete", _resume), ("render_cancel", _resume),
             ("save_pre", _suspend_and_refresh), ("save_post", _resume))


def register():
    for name, fn in _HANDLERS:
        h = getattr(bpy.app.handlers, name)
        if fn not in h:
            # before world_light's own handlers: a render's data is the scene world's
            h.insert(0, fn)
    world_light.VIEW_WORLD = current
    if ENABLED and not bpy.app.timers.is_registered(poll):
        bpy.app.timers.register(poll, first_interval=POLL_S, persistent=True)


def unregister():
    for name, fn in _HANDLERS:
        h = getattr(bpy.app.handlers, name)
        if fn in h:
            h.remove(fn)
    if world_light.VIEW_WORLD is current:
        world_light.VIEW_WORLD = None
    if bpy.app.timers.is_registered(poll):
        bpy.app.timers.unregister(poll)
    _suspended.clear()
    _last[0] = None
