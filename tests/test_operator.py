"""The "Apply BTF material" operator (operators/apply_material.py) on a selected object, in bpy."""
import importlib
import os
import types

import numpy as np
import pytest

from btf_addon.capture import gonio
from btf_addon.data.btf import write_native
from btf_addon.errors import BTFError
from btf_addon.compress import encode, load_methods
from btf_addon.render import factor_images as fi

pytestmark = pytest.mark.bpy


@pytest.fixture
def registered(bpy, ext):
    ext.register()
    yield bpy
    ext.unregister()


def _images(mat_or_group_node):
    """The image nodes of a material (or of a group node), nested node groups included."""
    compat = importlib.import_module("btf_material.shaders.compat")
    return [n for n in compat.tree_nodes(mat_or_group_node.node_tree) if n.bl_idname == "ShaderNodeTexImage"]


def _output_sockets(mat):
    """target -> the name of the socket feeding each Material Output's Surface ("ALL" for both engines)."""
    return {n.target: n.inputs["Surface"].links[0].from_socket.name for n in mat.node_tree.nodes
            if n.bl_idname == "ShaderNodeOutputMaterial" and n.inputs["Surface"].links}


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
        # one group per engine output; each fetches the 2 view lookups (Closest), then per view used the
        # albedo and normal atlases: Cycles with Linear lookups, EEVEE with 4 Closest taps it weights itself
        groups = {n.label.rsplit(", ", 1)[-1].rstrip(")"): n for n in mat.node_tree.nodes
                  if n.bl_idname == "ShaderNodeGroup"}
        assert sorted(groups) == ["Cycles", "Eevee"]
        for engine, taps, interp in (("Cycles", 1, "Linear"), ("Eevee", 4, "Closest")):
            texs = _images(groups[engine])
            names = sorted(os.path.basename(n.image.filepath) for n in texs)
            assert names == sorted(["view_lookup_a.exr", "view_lookup_b.exr"]
                                   + ["closure_albedo.exr", "closure_normal.exr"] * n_views * taps), engine
            for n in texs:
                assert n.image.colorspace_settings.is_data and n.image.alpha_mode == "CHANNEL_PACKED"
                assert n.interpolation == ("Closest" if "lookup" in n.image.name else interp)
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
    # lamps and world suns cast shadows by default: each engine's output takes the group's shadowed output
    assert _output_sockets(mat2) == {"CYCLES": "Shadowed", "EEVEE": "EEVEE Shadowed"}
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
    assert _output_sockets(mat3)["EEVEE"] == "EEVEE Shadowed"        # Cycles' output is the OSL script's

    # `blender -c btf …` runs the same CLI; the command is registered with the add-on
    CC = importlib.import_module("btf_material.operators.cli_command")
    assert CC._handle is not None
    assert CC.btf_command(["info", str(tmp_path / "plaster")]) == 0
    assert CC.btf_command(["info", str(tmp_path / "missing-folder")]) == 2

    # bad input: one clear error naming the folder, nothing applied
    with pytest.raises(RuntimeError, match="missing-folder"):
        bpy.ops.btf.apply_material(path="CLOSURES", directory=str(tmp_path / "missing-folder"))
    assert plane.material_slots[0].material == mat3


def _selected_plane(bpy, ext, w=4, h=4):
    S = importlib.import_module(f"{ext.__name__}.shaders.scene")
    plane = S.build_plane(bpy.context.scene, w, h)
    bpy.context.view_layer.objects.active = plane
    plane.select_set(True)
    return plane


def test_empty_folder_field_asks_for_a_btf(registered, ext, tmp_path, monkeypatch):
    """An empty directory field is "choose a BTF", never the working directory read as a BTF."""
    bpy = registered
    plane = _selected_plane(bpy, ext)
    monkeypatch.chdir(tmp_path)
    for directory in ("", "  "):
        with pytest.raises(RuntimeError, match="choose a BTF") as e:
            bpy.ops.btf.apply_material(path="CLOSURES", directory=directory)
        assert "not a" not in str(e.value) and str(tmp_path) not in str(e.value)
    assert not plane.material_slots or plane.material_slots[0].material is None
    assert len(bpy.data.materials) == 0


def test_path_buttons_make_what_each_path_needs_or_say_why_not(registered, ext, tmp_path):
    """From a measured BTF every path works (closures fitted, OSL from the raw table, real-time from an FMF
    made beside it); from derived folders the paths they cannot give are refused with the reason the panel
    shows, and a failed apply leaves no material, group or image behind."""
    bpy = registered
    AM = importlib.import_module(f"{ext.__name__}.operators.apply_material")
    load_methods()
    btf = gonio.make_sample("plaster", texels=4, seed=2)
    write_native(btf, tmp_path / "plaster")
    plane = _selected_plane(bpy, ext)
    src = str(tmp_path / "plaster")

    for key in ("REALTIME", "OSL", "CLOSURES"):
        assert bpy.ops.btf.apply_material(path=key, directory=src, max_lights=1) == {"FINISHED"}, key
        mat = plane.material_slots[0].material
        assert AM.active_path(mat) == AM.PATH_VALUE[key] and mat["btf_source"] == src
        assert AM.path_availability(mat) == {"osl": None, "closures": None, "realtime": None}
    assert (tmp_path / "plaster.fmf8.factors" / fi.MANIFEST).is_file()       # the real-time group's FMF
    lf = fi.load_factor_images(tmp_path / "plaster.fmf8.factors")
    assert lf.manifest["method"] == "fmf" and lf.set_mode == "shared"
    assert fi.load_factor_images(tmp_path / "plaster.factors").set_mode == "pair"   # OSL: the exact raw table

    # derived folders: what each cannot give is greyed out with the reason, and refused the same way
    cases = {str(tmp_path / "plaster.fmf8.factors"): {"closures": "no BTF to fit"},
             str(tmp_path / "plaster.factors"): {"closures": "no BTF to fit", "realtime": "raw table"},
             str(tmp_path / "plaster.closure"): {"osl": "only the closure fit", "realtime": "only the closure fit"}}
    for folder, refused in cases.items():
        ok = next(p for p in ("osl", "realtime", "closures") if p not in refused)
        key = {v: k for k, v in AM.PATH_VALUE.items()}
        assert bpy.ops.btf.apply_material(path=key[ok], directory=folder, max_lights=1) == {"FINISHED"}
        mat = plane.material_slots[0].material
        reasons = AM.path_availability(mat)
        for p, why in reasons.items():
            assert (why is None) == (p not in refused), (folder, p, why)
            if why:
                assert refused[p] in why
        for p, why in reasons.items():                       # the greyed-out button's tooltip says why
            tip = AM.BTF_OT_apply_material.description(bpy.context, types.SimpleNamespace(path=key[p]))
            assert (why in tip) if why else "Not available" not in tip
        counts = {c: len(getattr(bpy.data, c)) for c in ("materials", "node_groups", "images")}
        for p in refused:
            with pytest.raises(RuntimeError, match=refused[p]):
                bpy.ops.btf.apply_material(path=key[p], directory=folder, max_lights=1)
            assert plane.material_slots[0].material == mat
            assert {c: len(getattr(bpy.data, c)) for c in counts} == counts

    # a build that fails half way (an atlas of the closure folder gone) removes what it had made
    os.remove(tmp_path / "plaster.closure" / "closure_normal.exr")
    before = {c: set(getattr(bpy.data, c).keys()) for c in ("materials", "node_groups", "images")}
    mat = plane.material_slots[0].material
    with pytest.raises(RuntimeError, match="closure_normal"):
        bpy.ops.btf.apply_material(path="CLOSURES", directory=str(tmp_path / "plaster.closure"))
    assert plane.material_slots[0].material == mat
    assert {c: set(getattr(bpy.data, c).keys()) for c in before} == before


def test_damaged_factor_image_is_refused_at_apply_and_render(registered, ext, tmp_path):
    """factors.json records each image's size and sha256: a truncated angular.exr is refused on every load
    (size), a same-size corruption at apply and at render (checksum), each naming the file."""
    bpy = registered
    load_methods()
    btf = gonio.make_sample("plaster", texels=4, seed=2)
    write_native(btf, tmp_path / "plaster")
    d = tmp_path / "fmf"
    m = fi.write_factor_images(encode(btf, "fmf", components=2), d)
    assert set(m["files"]) == set(fi.factor_files(m)) and "angular.exr" in m["files"]
    assert all(r["bytes"] == os.path.getsize(d / fn) for fn, r in m["files"].items())
    fi.load_factor_images(d)
    plane = _selected_plane(bpy, ext)
    ang = d / "angular.exr"
    good = ang.read_bytes()

    ang.write_bytes(good[: len(good) // 2])                # truncated
    with pytest.raises(BTFError, match=r"angular\.exr.*truncated"):
        fi.load_factor_images(d)
    for key in ("OSL", "REALTIME"):
        with pytest.raises(RuntimeError, match=r"angular\.exr.*truncated"):
            bpy.ops.btf.apply_material(path=key, directory=str(d), max_lights=1)
    assert len(bpy.data.materials) == 0

    bad = bytearray(good)                                    # same size, one byte flipped in the pixel data
    bad[-10] ^= 0xFF
    ang.write_bytes(bytes(bad))
    with pytest.raises(RuntimeError, match=r"angular\.exr.*sha256"):    # apply reads every byte
        bpy.ops.btf.apply_material(path="OSL", directory=str(d))
    assert len(bpy.data.materials) == 0

    RJ = importlib.import_module(f"{ext.__name__}.shaders.render_job")
    argv = ["--btf", str(tmp_path / "plaster"), "--factors", str(d), "--path", "osl", "--size", "8", "8",
            "--samples", "1", "--out", str(tmp_path / "r.exr")]
    with pytest.raises(BTFError, match=r"angular\.exr.*sha256"):
        RJ.run(argv)
    assert not (tmp_path / "r.exr").exists()
    ang.write_bytes(good)
    assert bpy.ops.btf.apply_material(path="OSL", directory=str(d)) == {"FINISHED"}


def test_render_from_blender_shows_damaged_factor_images(registered, ext, tmp_path, capfd):
    """F12 / ``blender -b -f`` go through no apply: the render_pre guard checks the scene's factor folders,
    renders a damaged material magenta with one error line naming the file, and restores it once whole."""
    bpy = registered
    load_methods()
    btf = gonio.make_sample("plaster", texels=4, seed=2)
    d = tmp_path / "fmf"
    fi.write_factor_images(encode(btf, "fmf", components=2), d)
    plane = _selected_plane(bpy, ext)
    S = importlib.import_module(f"{ext.__name__}.shaders.scene")
    from btf_addon.render.specs import parse_camera, parse_light
    scn = bpy.context.scene
    S.add_camera(scn, parse_camera("top-ortho"))
    S.add_light(scn, parse_light("sun:0,0"))
    assert bpy.ops.btf.apply_material(path="OSL", directory=str(d), max_lights=1) == {"FINISHED"}
    mat = plane.active_material
    # F12 of an OSL material: Cycles (bpy's default engine is EEVEE, which has no OSL and on a
    # software GL took 4 min a render here)
    scn.render.engine = "CYCLES"
    scn.cycles.device = "CPU"
    scn.render.resolution_x = scn.render.resolution_y = 8
    scn.cycles.samples = 1
    scn.view_settings.view_transform = "Standard"        # emission (1, 0, 1) is written as (1, 0, 1)

    def render():
        out = tmp_path / "f12.png"
        scn.render.filepath = str(out)
        scn.render.image_settings.file_format = "PNG"
        bpy.ops.render.render(write_still=True)
        img = bpy.data.images.load(str(out), check_existing=False)
        px = np.array(img.pixels[:]).reshape(8, 8, 4)[..., :3]
        bpy.data.images.remove(img)
        return px

    def surface_node():
        out = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial")
        return out.inputs["Surface"].links[0].from_node

    good_px = render()
    assert surface_node().bl_idname == "ShaderNodeScript"
    assert good_px.mean() > 0.02 and not np.allclose(good_px.mean(axis=(0, 1)), [1.0, 0.0, 1.0], atol=0.1), \
        good_px.mean(axis=(0, 1))                               # the BTF itself renders, lit by the sun
    ang = d / "angular.exr"
    good = ang.read_bytes()
    bad = bytearray(good)
    bad[-10] ^= 0xFF                                        # same size: only the checksum sees it
    ang.write_bytes(bytes(bad))
    capfd.readouterr()
    px = render()
    err = capfd.readouterr().err
    assert "error:" in err and "angular.exr" in err and "sha256" in err, err
    assert surface_node().name == "BTF damaged factor images"
    assert np.allclose(px.mean(axis=(0, 1)), [1.0, 0.0, 1.0], atol=0.02), px.mean(axis=(0, 1))
    ang.write_bytes(good)
    px = render()
    assert surface_node().bl_idname == "ShaderNodeScript"    # whole again: the BTF renders
    assert np.allclose(px, good_px, atol=1e-3)
