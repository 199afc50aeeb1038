"""Packing builds the real-time group with the scene's light kinds only; a new kind rebuilds it (issue 11 §4).

``shaders.materials.apply_packed`` (what *Pack for This Scene*, run here, and a packing ``btf batch`` use) builds the
real-time group of the packed folder with ``light_kinds`` of the scene's lights; ``lights.wire_lights`` (run
by the depsgraph handler) rebuilds a group whose kinds no longer cover its lights. Truth: the general group
(every slot a sun or a point light) on the same folder, rendered by Cycles from the same camera, and the numpy
emulation of the group (``render/reference.py`` on the factor images).
"""
import importlib
import json

import numpy as np
import pytest

from btf_addon.capture import gonio
from btf_addon.compress import encode, load_methods
from btf_addon.fileio.imageio import read_exr
from btf_addon.render import factor_images as fi
from btf_addon.render import reference as ref
from btf_addon.render.specs import parse_camera, parse_light
from render_helpers import inline_node_count, rel_rmse

pytestmark = pytest.mark.bpy

N = 16
ORBIT = "orbit:40,30,2.2"
SIZE = (16, 16)
SUN, POINT = "sun:30,200,2", "point:0.3,0.2,1,60"


@pytest.fixture(scope="module")
def fmf(tmp_path_factory):
    d = tmp_path_factory.mktemp("kinds")
    load_methods()
    fi.write_factor_images(encode(gonio.make_sample("plaster", texels=N, seed=1), "fmf", components=4), d / "fmf")
    return str(d / "fmf")


@pytest.fixture
def sh(bpy, ext, tmp_path, monkeypatch):
    monkeypatch.setenv("BTF_ADDON_CACHE", str(tmp_path / "cache"))
    ext.register()
    for m in ("scene", "lights", "materials", "scene_analysis", "nodegroups"):
        importlib.import_module(f"{ext.__name__}.shaders.{m}")
    yield ext.shaders
    ext.unregister()


def _group_node(mat):
    return next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeGroup")


def _render(sh, scn, obj, mat, path):
    obj.material_slots[0].material = mat
    scn.cycles.shading_system = False       # the node groups under SVM
    sh.scene.render_to(scn, path)
    return read_exr(path)[..., :3]


def _interior():
    o, d = ref.camera_rays(parse_camera(ORBIT), SIZE)
    hit, _, uv, _ = ref.intersect("plane", o, d, N, N)
    return (hit & np.all((uv > 0.01) & (uv < 0.99), axis=1)).reshape(SIZE[1], SIZE[0])


def test_packed_group_has_only_the_scenes_kinds_and_a_new_kind_rebuilds_it(sh, fmf, tmp_path):
    import bpy
    S, M, L = sh.scene, sh.materials, sh.lights
    scn = S.reset()
    obj = S.build_plane(scn, N, N)
    S.add_camera(scn, parse_camera(ORBIT))
    S.add_light(scn, parse_light(SUN))
    S.setup_render(scn, "cycles", 4, SIZE)
    scn.cycles.shading_system = False
    # the emission outputs (packing keeps them): noise-free at 4 spp, so the images below compare to float noise
    full = M.apply_btf_material([obj], "realtime", fmf, scn, max_lights=2, name="BTF", shadows=False)
    assert L.LIGHT_KINDS_PROP not in _group_node(full).node_tree          # applied: the general group
    with bpy.context.temp_override(material=full, scene=scn):
        assert bpy.ops.btf.pack_scene(error_budget=0.0) == {"FINISHED"}
    packed = obj.material_slots[0].material
    info = json.loads(packed["btf_pack"])
    folder = info["folder"]
    assert info["views_kept"] < info["views"]               # packed for real: views dropped
    assert packed.name == "BTF" and full.name == "BTF (full)" and obj.material_slots[0].material == packed
    assert not packed[M.SHADOWS_PROP] and full[M.SHADOWS_PROP] is not None    # packing kept the emission outputs
    ng = _group_node(packed).node_tree
    assert list(ng[L.LIGHT_KINDS_PROP]) == ["sun"] and L.slot_count(_group_node(packed)) == 2
    general = M.build_material("realtime", folder, scn, "BTF general", max_lights=2, shadows=False)
    ng_general = _group_node(general).node_tree
    n_sun, n_general = inline_node_count(ng), inline_node_count(ng_general)
    print(f"FIG group nodes (nested groups inlined), 2 slots: sun only {n_sun}, general {n_general}")
    assert n_sun < n_general
    # sun only: the same image as the general group
    a = _render(sh, scn, obj, packed, str(tmp_path / "sun_packed.exr"))
    b = _render(sh, scn, obj, general, str(tmp_path / "sun_general.exr"))
    m = _interior()
    assert m.sum() > 50 and a[m].min() > 0
    err_sun = rel_rmse(a, b, m)
    assert err_sun < 1e-6, err_sun

    # a point light joins: the handler (as the depsgraph calls it) rebuilds the group with both kinds
    name = ng.name
    twin = packed.copy()                    # another material using the same group
    full_tree = _group_node(full).node_tree
    assert _group_node(twin).node_tree == ng
    S.add_light(scn, parse_light(POINT))
    L._on_depsgraph_update(scn)
    node = _group_node(packed)
    assert list(node.node_tree[L.LIGHT_KINDS_PROP]) == ["point", "sun"]
    assert node.node_tree.name == name and inline_node_count(node.node_tree) == n_general
    assert bpy.data.node_groups.get(name) == node.node_tree                # the old one is gone, not renamed
    # and so are its helper groups (lamp slot, block, pair): no node group is left without a user
    assert not [g.name for g in bpy.data.node_groups if g.users == 0]
    assert _group_node(twin).node_tree == node.node_tree                    # swapped for every user
    assert _group_node(full).node_tree == full_tree                         # the general groups untouched
    assert not any(g.users == 0 for g in bpy.data.node_groups), [g.name for g in bpy.data.node_groups if not g.users]
    assert [o.name for o in L.scene_lights(scn, 2)] == [
        o.name for o in sorted((o for o in scn.objects if o.type == "LIGHT"), key=lambda o: o.name)]
    c = _render(sh, scn, obj, packed, str(tmp_path / "two_packed.exr"))
    d = _render(sh, scn, obj, general, str(tmp_path / "two_general.exr"))
    emu = ref.render(fi.load_factor_images(folder), "plane", ORBIT, [SUN, POINT], size=SIZE)
    err_two, err_emu = rel_rmse(c, d, m), rel_rmse(c, emu, m)
    lit = rel_rmse(c, a, m)
    print(f"FIG sun only packed vs general {err_sun:.1e}; sun + point: rebuilt vs general {err_two:.1e}, "
          f"vs the emulation {err_emu:.4f}; the point light changes the image by {lit:.3f}")
    assert err_two < 1e-6 and err_emu < 0.005 and lit > 0.05
    # removing the point light keeps the larger group (it renders the same): no rebuild
    tree = node.node_tree
    bpy.data.objects.remove(next(o for o in scn.objects if o.type == "LIGHT" and o.data.type == "POINT"))
    L._on_depsgraph_update(scn)
    assert _group_node(packed).node_tree == tree


def test_a_packing_batch_builds_the_real_time_group_for_its_lights(fmf, tmp_path):
    """``btf batch`` packs by default: its real-time material is re-built with the product scene's light
    kinds (a sun) and the shots render."""
    from btf_addon.workflow import batch as B
    job = {"materials": [{"name": "pl", "factors": fmf, "path": "realtime"}],
           "shots": [{"name": "front", "camera": "orbit:60,-90,2.6"}], "resolution": [32, 24], "samples": 2,
           "out": str(tmp_path / "out")}
    (tmp_path / "job.json").write_text(json.dumps(job))
    summary = B.run_batch(str(tmp_path / "job.json"))
    assert summary["ok"], summary
    pk = summary["materials"][0]["pack"]
    assert pk["light_kinds"] == ["sun"], pk
    assert summary["shots"][0]["status"] == "ok"


def test_undo_and_redo_across_a_rebuild_stay_consistent(sh, fmf, tmp_path):
    """Undo steps: packed (sun only) → point light added → group rebuilt by the handler. Undoing back to the
    packed step gives the sun-only group, the old name, no orphan group, and the sun-only image; redoing
    gives the two-kind group and the image of both lights (the general group's, rendered beside)."""
    import bpy
    S, M, L = sh.scene, sh.materials, sh.lights
    scn = S.reset()
    obj = S.build_plane(scn, N, N)
    S.add_camera(scn, parse_camera(ORBIT))
    S.add_light(scn, parse_light(SUN))
    S.setup_render(scn, "cycles", 4, SIZE)
    # the emission outputs (packing keeps them): noise-free at 4 spp, so the images below compare to float noise
    full = M.apply_btf_material([obj], "realtime", fmf, scn, max_lights=2, name="BTF", shadows=False)
    with bpy.context.temp_override(material=full, scene=scn):
        assert bpy.ops.btf.pack_scene(error_budget=0.0) == {"FINISHED"}
    folder = json.loads(obj.material_slots[0].material["btf_pack"])["folder"]
    M.build_material("realtime", folder, scn, "BTF general", max_lights=2, shadows=False)
    group_name = _group_node(bpy.data.materials["BTF"]).node_tree.name
    bpy.ops.ed.undo_push(message="packed")
    S.add_light(scn, parse_light(POINT))
    bpy.ops.ed.undo_push(message="point light")
    L._on_depsgraph_update(scn)
    assert list(_group_node(bpy.data.materials["BTF"]).node_tree[L.LIGHT_KINDS_PROP]) == ["point", "sun"]
    bpy.ops.ed.undo_push(message="rebuilt")
    m = _interior()
    scene_name = scn.name

    def state(tag):
        scene = bpy.data.scenes[scene_name]               # an undo step re-reads the data: names, not references
        L._on_depsgraph_update(scene)                     # as the depsgraph calls it after the undo step
        plane = bpy.data.objects["BTF Plane"]
        tree = _group_node(bpy.data.materials["BTF"]).node_tree
        n_lights = sum(1 for o in scene.objects if o.type == "LIGHT")
        img = _render(sh, scene, plane, bpy.data.materials["BTF"], str(tmp_path / f"{tag}.exr"))
        gen = _render(sh, scene, plane, bpy.data.materials["BTF general"], str(tmp_path / f"{tag}_g.exr"))
        assert not any(g.users == 0 for g in bpy.data.node_groups)
        return list(tree[L.LIGHT_KINDS_PROP]), tree.name, n_lights, rel_rmse(img, gen, m), img

    kinds, name, n, err, two = state("rebuilt")
    assert (kinds, name, n) == (["point", "sun"], group_name, 2) and err < 1e-6
    bpy.ops.ed.undo()
    bpy.ops.ed.undo()                                     # back to the packed step
    kinds, name, n, err, one = state("undone")
    assert (kinds, name, n) == (["sun"], group_name, 1) and err < 1e-6
    assert rel_rmse(two, one, m) > 0.05                   # the point light is gone from the image
    bpy.ops.ed.redo()
    bpy.ops.ed.redo()
    kinds, name, n, err, again = state("redone")
    assert (kinds, name, n) == (["point", "sun"], group_name, 2) and err < 1e-6
    assert rel_rmse(again, two, m) < 1e-6
