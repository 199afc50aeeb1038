"""Specialised real-time / closure node groups (shaders/nodegroups.py): light kinds and the ID-map fast path.

* Light kinds (issue 11 §4): a group built for the kinds a scene has (``light_kinds``) holds fewer nodes and
  renders the same picture as the general group (every slot a sun or a point light) in Cycles; the empty set
  renders black. Truth: the general group's own render of the same scene (itself checked against the
  reference in tests/test_nodegroups.py), and the reference renderer.

Tiny scenes: an 8² plaster sample (FMF-4), 8² px top-ortho, 2 samples, Cycles CPU, SVM.
"""
import numpy as np
import pytest

from btf_addon import BTFError, gonio
from btf_addon.compress import encode, load_methods
from btf_addon.imageio import read_exr
from btf_addon.render import factor_images as fi
from btf_addon.render import reference as ref
from btf_addon.render.cli import parse_camera, parse_light
from render_helpers import blender_module as _mod, rel_rmse

pytestmark = pytest.mark.bpy
N = 8


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    d = tmp_path_factory.mktemp("ngfast")
    load_methods()
    btf = gonio.make_sample("plaster", texels=N, seed=1)
    fi.write_factor_images(encode(btf, "fmf", components=4), d / "fmf")
    return {"btf": btf, "fdir": str(d / "fmf"), "tmp": d}


def _render(sample, build, camera, lights, size=(N, N), samples=2, texels=(N, N)):
    S = _mod("scene")
    scene = S.reset()
    plane = S.build_plane(scene, *texels)
    S.add_camera(scene, parse_camera(camera))
    for spec in lights:
        S.add_light(scene, parse_light(spec))
    mat = build(scene)
    plane.data.materials.append(mat)
    S.setup_render(scene, "cycles", samples, size)
    scene.cycles.shading_system = False
    out = sample["tmp"] / f"render_{len(list(sample['tmp'].iterdir()))}.exr"
    S.render_to(scene, str(out))
    return read_exr(out)[..., :3], mat


def _group_nodes(mat):
    grp = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeGroup")
    return grp.node_tree, len(grp.node_tree.nodes)


@pytest.mark.parametrize("kinds,lights", [({"sun"}, ["sun:30,200,2", "sun:50,40,1"]),
                                          ({"point"}, ["point:0.3,0.2,1,60", "point:-0.4,0.1,0.8,30"])])
def test_light_kind_group_renders_as_the_general_one_with_fewer_nodes(bpy, ext, sample, kinds, lights):
    ng = _mod("nodegroups")
    imgs, counts = {}, {}
    for key, lk in (("general", None), ("special", kinds)):
        img, mat = _render(sample, lambda s: ng.build_realtime_material("BTF", sample["fdir"], 2, s, light_kinds=lk),
                           "top-ortho", lights)
        tree, counts[key] = _group_nodes(mat)
        imgs[key] = img
        if lk is None:
            assert "btf_light_kinds" not in tree
        else:
            assert list(tree["btf_light_kinds"]) == sorted(kinds)
    e = rel_rmse(imgs["special"], imgs["general"])
    truth = ref.render(fi.load_factor_images(sample["fdir"]), "plane", "top-ortho", lights, size=(N, N))
    et = rel_rmse(imgs["special"], truth)
    print(f"FIG light kinds {sorted(kinds)}: special vs general {e:.2e}, vs reference {et:.2e}; "
          f"nodes {counts['general']} -> {counts['special']}")
    assert float(imgs["general"].mean()) > 1e-3          # a lit picture, not two black ones
    assert e < 1e-5
    assert et < 5e-3
    # each light slot loses its kind compare and the other kind's nodes
    assert counts["special"] <= counts["general"] - 2 * (4 if kinds == {"point"} else 7)


def test_no_light_kinds_is_black_and_unknown_kinds_are_refused(bpy, ext, sample):
    ng = _mod("nodegroups")
    img, mat = _render(sample, lambda s: ng.build_realtime_material("BTF", sample["fdir"], 2, s, light_kinds=()),
                       "top-ortho", ["sun:30,200,2"])
    assert np.abs(img).max() == 0.0
    tree, n = _group_nodes(mat)
    assert list(tree["btf_light_kinds"]) == [] and not any(nd.bl_idname == "ShaderNodeGroup" for nd in tree.nodes)
    # spot and area lights are lit as point lights by the group
    assert ng.realtime_light_kinds(["spot", "AREA", "sun"]) == frozenset({"point", "sun"})
    with pytest.raises(BTFError, match="unknown light kind 'laser'"):
        ng.build_realtime_group("BTF bad", sample["fdir"], 1, light_kinds={"laser"})
