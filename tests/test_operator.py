"""The "Apply BTF material" operator (operators/apply_material.py) on a selected object, in bpy."""
import importlib
import os

import pytest

from btf_addon import gonio
from btf_addon.btf import write_native
from btf_addon.compress import encode, load_methods
from btf_addon.render import factor_images as fi

pytestmark = pytest.mark.bpy


@pytest.fixture
def registered(bpy, ext):
    ext.register()
    yield bpy
    ext.unregister()


def _images(mat):
    """The image nodes of a material, nested node groups included."""
    out, trees, seen = [], [mat.node_tree], set()
    while trees:
        tree = trees.pop()
        if tree.name in seen:
            continue
        seen.add(tree.name)
        for n in tree.nodes:
            if n.bl_idname == "ShaderNodeTexImage":
                out.append(n)
            elif n.bl_idname == "ShaderNodeGroup" and n.node_tree is not None:
                trees.append(n.node_tree)
    return out


def test_apply_material_paths_and_switch(registered, tmp_path):
    bpy = registered
    load_methods()
    btf = gonio.make_sample("plaster", texels=4, seed=2)
    write_native(btf, tmp_path / "plaster")
    fi.write_factor_images(encode(btf, "fmf", components=2), tmp_path / "fmf")
    S = importlib.import_module("btf_material.shaders.scene")
    AM = importlib.import_module("btf_material.operators.apply_material")
    scene = bpy.context.scene
    plane = S.build_plane(scene, 4, 4)
    bpy.context.view_layer.objects.active = plane
    plane.select_set(True)

    # native closures straight from a BTF folder: the operator fits it and writes the textures beside it
    assert bpy.ops.btf.apply_material(path="CLOSURES", directory=str(tmp_path / "plaster")) == {"FINISHED"}
    mat = plane.material_slots[0].material
    assert AM.active_path(mat) == "closures"
    assert (tmp_path / "plaster.closure" / "closure.json").is_file()
    PN = importlib.import_module("btf_material.operators.panel")
    assert PN.active_label(mat) == "Native closures (stochastic views)"

    def check_closure_images(mat, n_views):
        texs = _images(mat)
        # the 2 view lookups (Closest), then albedo and normal atlases (Linear) of each view fetched
        names = sorted(os.path.basename(n.image.filepath) for n in texs)
        assert names == sorted(["view_lookup_a.exr", "view_lookup_b.exr"]
                               + ["closure_albedo.exr", "closure_normal.exr"] * n_views)
        for n in texs:
            assert n.image.colorspace_settings.is_data and n.image.alpha_mode == "CHANNEL_PACKED"
            assert n.interpolation == ("Closest" if "lookup" in n.image.name else "Linear")
    check_closure_images(mat, 1)             # one view drawn per sample
    # the blended views: 3 views' parameters per shading point
    assert bpy.ops.btf.apply_material(path="CLOSURES", directory=str(tmp_path / "plaster"),
                                      closure_views="BLEND") == {"FINISHED"}
    mat = plane.material_slots[0].material
    assert PN.active_label(mat) == "Native closures (blend views)"
    check_closure_images(mat, 3)

    # switch to the real-time group: a new material, the path property follows
    assert bpy.ops.btf.apply_material(path="REALTIME", directory=str(tmp_path / "fmf"), max_lights=1) == {"FINISHED"}
    mat2 = plane.material_slots[0].material
    assert mat2 != mat and AM.active_path(mat2) == "realtime"
    texs = _images(mat2)
    assert any(n.image.name.startswith("angular") and n.interpolation == "Closest" for n in texs)
    assert all(n.image.colorspace_settings.is_data and n.image.alpha_mode == "CHANNEL_PACKED" for n in texs)

    # a clustered compressed BTF: its factor images are written beside it, the group reads the cluster map
    encode(btf, "pcmf", clusters=2, components=1).save(tmp_path / "pcmf")
    assert bpy.ops.btf.apply_material(path="REALTIME", directory=str(tmp_path / "pcmf"), max_lights=1) == {"FINISHED"}
    assert (tmp_path / "pcmf.factors" / fi.MANIFEST).is_file()
    assert any(n.image.name.startswith("cluster") and n.interpolation == "Closest"
               for n in _images(plane.material_slots[0].material))

    # and to OSL (the OSL helper's builder); it needs Cycles' OSL shading system
    assert bpy.ops.btf.apply_material(path="OSL", directory=str(tmp_path / "fmf")) == {"FINISHED"}
    mat3 = plane.material_slots[0].material
    assert AM.active_path(mat3) == "osl" and scene.cycles.shading_system

    # `blender -c btf …` runs the same CLI; the command is registered with the add-on
    CC = importlib.import_module("btf_material.operators.cli_command")
    assert CC._handle is not None
    assert CC.btf_command(["info", str(tmp_path / "plaster")]) == 0
    assert CC.btf_command(["info", str(tmp_path / "missing-folder")]) == 2

    # bad input: one clear error naming the folder, nothing applied
    with pytest.raises(RuntimeError, match="missing-folder"):
        bpy.ops.btf.apply_material(path="CLOSURES", directory=str(tmp_path / "missing-folder"))
    assert plane.material_slots[0].material == mat3
