"""The viewport's look-dev HDRI as the real-time group's world (``shaders/lookdev.py``, issue 21 item 1).

Truth: Blender's own studio-light file read with numpy. Material Preview's world is the HDRI × intensity,
turned about Z by the view's rotation (EEVEE's look-dev module); the split that lights the group must hold
that map's whole energy, and its brightest sun must sit where the map's brightest pixel lands after the
rotation. Renders and saves must never see the look-dev world: a real save and a real Cycles render, through
the registered handlers, leave the scene world's data on the node.
"""
import json
import math

import numpy as np
import pytest

from btf_addon.capture import gonio
from btf_addon.compress import encode, load_methods
from btf_addon.fileio.imageio import read_image
from btf_addon.render import envmap
from btf_addon.render import factor_images as fi
from render_helpers import blender_module as _mod

N = 8
GREY = 0.2
HDRI = "city.exr"           # Blender's own look-dev HDRI with the sharpest sun (peak/mean luminance 3·10⁴)
ROT, INTENSITY = 0.7, 1.5


@pytest.fixture(scope="module")
def fdir(tmp_path_factory):
    d = tmp_path_factory.mktemp("lookdev")
    load_methods()
    fi.write_factor_images(encode(gonio.make_sample("leather", texels=N, seed=1), "fmf", components=4), d / "fmf")
    return str(d / "fmf")


def _view_shading(bpy):
    area = next(a for a in bpy.context.window_manager.windows[0].screen.areas if a.type == "VIEW_3D")
    return area.spaces[0].shading


def _world_data(mat):
    from btf_addon.render.worldlight import WorldLight
    return WorldLight.from_dict(json.loads(mat["btf_world_data"]))


def _sh0(mat):
    node = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeGroup")
    return np.array(node.inputs["SH0"].default_value[:3])


@pytest.mark.bpy
def test_material_preview_hdri_lights_the_group_and_never_a_render_or_a_save(bpy, ext, fdir, tmp_path, monkeypatch):
    S, NG, LD = _mod("scene"), _mod("nodegroups"), _mod("lookdev")
    shaders = __import__("btf_material.shaders", fromlist=["register"])
    shaders.register()
    monkeypatch.setattr(LD, "ENABLED", True)        # a window session (-b disables it: no viewport there)
    try:
        scn = S.reset()
        objs = S.build_scene_objects(scn, "sphere+floor", N, N)
        w = _mod("compat").new_world("Flat")
        bg = next(n for n in w.node_tree.nodes if n.bl_idname == "ShaderNodeBackground")
        bg.inputs["Color"].default_value = (GREY, GREY, GREY, 1.0)
        scn.world = w
        sh = _view_shading(bpy)
        sh.type = "SOLID"
        mat = NG.build_realtime_material("BTF", fdir, 1, scn)
        for o in objs:
            o.data.materials.append(mat)
        # a uniform radiance L has c00 = L·√(4π)
        scene_sh0 = GREY * math.sqrt(4 * math.pi)
        np.testing.assert_allclose(_sh0(mat), scene_sh0, rtol=1e-5)

        sh.type = "MATERIAL"
        sh.studio_light = HDRI
        sh.studiolight_rotate_z = ROT
        sh.studiolight_intensity = INTENSITY
        assert not sh.use_scene_world
        LD.poll()
        wl = _world_data(mat)
        assert "look-dev HDRI 'city.exr'" in mat["btf_world_notes"]

        env = read_image(sh.selected_studio_light.path)[..., :3].astype(np.float64)
        energy = (env * envmap.pixel_solid_angles(*env.shape[:2])[..., None]).sum((0, 1))
        # suns + the remainder's mean (c00 = ∫ R Y00 dω) hold the whole map × intensity, whatever the rotation
        # (the reduction is exact to float32 rounding; the rotation resamples the 32-row working map bilinearly,
        # which keeps energy to the interpolation's ~1 % on a sharp sun)
        total = wl.sun_rgb.sum(0) + wl.sh[0] * math.sqrt(4 * math.pi)
        np.testing.assert_allclose(total, INTENSITY * energy, rtol=0.03)
        # the brightest sun where the brightest pixel lands: lookup = R_z(θ)·d, so d = R_z(−θ)·lookup
        y = envmap.luminance(env)
        i, j = np.unravel_index(int(np.argmax(y)), y.shape)
        s0 = envmap.pixel_directions(*env.shape[:2])[i, j]
        c, s = math.cos(-ROT), math.sin(-ROT)
        expect = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ s0
        k = int(np.argmax(envmap.luminance(wl.sun_rgb)))
        # within the median-cut region's spread around the sun: a few working pixels (32 rows: 5.6° each)
        assert math.degrees(math.acos(min(1.0, float(wl.sun_dirs[k] @ expect)))) < 8.0

        # a save writes the scene world's data (save_pre), and the view's comes back after it
        path = str(tmp_path / "lookdev.blend")
        bpy.ops.wm.save_as_mainfile(filepath=path, copy=True)
        with bpy.data.libraries.load(path, link=False) as (src, dst):
            dst.materials = ["BTF"]
        saved = dst.materials[0]
        assert saved.name != "BTF"
        np.testing.assert_allclose(_sh0(saved), scene_sh0, rtol=1e-5)
        LD.poll()
        np.testing.assert_allclose(_sh0(mat), wl.sh[0], rtol=1e-5)
        assert abs(_sh0(mat)[0] - scene_sh0) > 0.05 * scene_sh0

        # a render is lit by the scene world (render_init suspends, render_pre recomputes) and resumes after
        from btf_addon.render.cli import parse_camera
        S.add_camera(scn, parse_camera("orbit:60,-90,2.4"))
        S.setup_render(scn, "cycles", 1, (8, 8))
        scn.cycles.shading_system = False
        S.render_to(scn, str(tmp_path / "r.exr"))
        np.testing.assert_allclose(_sh0(mat), scene_sh0, rtol=1e-5)
        assert not LD._suspended
        LD.poll()
        np.testing.assert_allclose(_sh0(mat), wl.sh[0], rtol=1e-5)

        # Scene World on: the view shows the scene world, and so does the group
        sh.use_scene_world = True
        LD.poll()
        np.testing.assert_allclose(_sh0(mat), scene_sh0, rtol=1e-5)
    finally:
        shaders.unregister()
