"""Physical scale of a BTF on a mesh (issue 22 item 5): the texel size from the file, the mesh's measured
UV-to-world scale, and the UV scale every path reads (``nodegroups.tree.scaled_uv``).

Truths: a Bonn header written with a known ppmm; UV and world areas of meshes built with known sizes; and
in Cycles, the object's ``btf_uv_scale`` = 2 against the same plane whose UV map itself is doubled (a
power of two: the products are exact, so the two renders agree to float rounding of nothing, and a
tolerance of 1e-6 relative RMSE only absorbs a different sampling order; scale 1 is far from both).
"""
import numpy as np
import pytest

from btf_addon.errors import BTFError
from btf_addon.synth import atlas as A
from btf_addon.synth import scale as SC
from btf_addon.synth import shapes


def _tiny(h=8, w=8):
    from btf_addon import BTF, Sampling
    S = Sampling.from_degrees([0, 30, 60], [0, 120, 240])
    x = np.arange(w)
    tex = (0.3 + 0.1 * np.sin(2 * np.pi * x / 4))[None, :, None] * np.ones((h, 1, 3))
    lz = np.cos(S.theta)[None, :, None, None, None]
    vz = np.cos(S.theta)[:, None, None, None, None]
    return BTF((tex[None, None] * lz * (0.9 + 0.1 * vz)).astype(np.float32), S, S)


def test_texel_size_from_a_bonn_header_and_the_default(tmp_path):
    from btf_addon.data.btf import write_native
    from btf_addon.formats import bonn, open_btf
    btf = _tiny()
    btf.meta["bonn"] = {"ppmm": 4.0}
    bonn.write_dfmf(btf, tmp_path / "s.btf", components=2)
    src = open_btf(str(tmp_path / "s.btf"))
    assert src.meta["bonn"]["ppmm"] == 4.0
    assert SC.texel_mm_of(src) == (0.25, "file")
    write_native(_tiny(), tmp_path / "plain")
    assert SC.texel_mm_of(open_btf(str(tmp_path / "plain"))) == (SC.DEFAULT_TEXEL_MM, "default")


def test_uv_world_scale_for_metre_and_normalized_uvs():
    # a 2 × 3 m plane: UVs in metres (1 m per UV unit) and normalized to [0, 1]² (√6 on the area ratio)
    P = np.array([[0, 0, 0], [2, 0, 0], [2, 3, 0], [0, 3, 0]], float)
    F = np.array([[0, 1, 2], [0, 2, 3]])
    metres = A.Mesh(P, F, P[F][..., :2])
    unit = A.Mesh(P, F, (P[F][..., :2] / [2.0, 3.0]))
    assert SC.uv_world_scale(metres) == pytest.approx(1.0, rel=1e-12)
    assert SC.uv_world_scale(unit) == pytest.approx(np.sqrt(6.0), rel=1e-12)
    # a 32-texel sample at 0.25 mm per texel (8 mm) on UVs in metres: 125 repeats per UV unit
    assert SC.uv_repeat(0.25, 32, 1.0) == pytest.approx(125.0, rel=1e-12)
    # the rounded box (side 1 m, Smart-UV-like islands in a 3 × 2 grid): its islands' UV scale is
    # 3 × (its grid cell) per UV unit, measured here from the areas
    box = shapes.rounded_box(size=1.0, radius=0.1, margin=0.02)
    cell = 1.0 + 2 * 0.1 + 0.02
    s = SC.uv_world_scale(box)
    # the bevels are foreshortened in the islands (projected on the side's plane): world area > UV area
    # × (3·cell)², by the bevel's ratio of arc to chord, less than 10 %
    assert 3 * cell < s < 3 * cell * 1.1
    with pytest.raises(BTFError, match="absurd texel size"):
        SC.uv_repeat(0.0, 32, 1.0)


@pytest.mark.bpy
@pytest.mark.parametrize("path", ["realtime", "osl"])
def test_object_scale_reads_as_doubled_uvs_in_cycles(bpy, ext, tmp_path, path):
    """The real-time group (SVM) and the OSL material; the closure group's UV goes through the same
    ``scaled_uv`` (``nodegroups/closures.py``), not rendered here (a closure fit costs more than this file's
    budget)."""
    from btf_addon.compress import encode, load_methods
    from btf_addon.data.btf import write_native
    from btf_addon.fileio.imageio import read_exr
    from btf_addon.render import factor_images as fi
    from btf_addon.render.cli import parse_camera, parse_light
    from render_helpers import blender_module as _mod, rel_rmse
    load_methods()
    btf = _tiny()                                        # stripes 4 texels apart across its 8
    write_native(btf, tmp_path / "src")
    fi.write_factor_images(encode(btf, "fmf", components=2), tmp_path / "fmf")
    S, ng, om, US = _mod("scene"), _mod("nodegroups"), _mod("osl_material"), _mod("uv_scale")
    tree = _mod("nodegroups.tree")

    # one scene, one material (OSL compiles once): the cases change only the UV map and the property
    scene = S.reset()
    plane = S.build_plane(scene, 8, 8)
    uv0 = [tuple(d.uv) for d in plane.data.uv_layers.active.data]
    S.add_camera(scene, parse_camera("top-ortho"))
    S.add_light(scene, parse_light("sun:30,200,2"))
    if path == "osl":
        mat = om.build_osl_material("BTF", str(tmp_path / "fmf"), scene, mip=False, eevee=None)
    else:
        mat = ng.build_realtime_material("BTF", str(tmp_path / "fmf"), max_lights=1, scene=scene)
    mat["btf_source"] = str(tmp_path / "src")
    plane.data.materials.append(mat)
    S.setup_render(scene, "cycles", 1, (16, 16))
    scene.cycles.shading_system = path == "osl"

    def render(uv_factor, prop):
        for d, (u, v) in zip(plane.data.uv_layers.active.data, uv0):
            d.uv = (u * uv_factor, v * uv_factor)
        plane.data.update()
        if prop is None:
            plane.pop(tree.UV_SCALE_PROP, None)
        else:
            plane[tree.UV_SCALE_PROP] = prop
        plane.update_tag()
        out = tmp_path / f"r_{uv_factor}_{prop}.exr"
        S.render_to(scene, str(out))
        return read_exr(out)[..., :3]

    plain = render(1.0, None)
    doubled = render(2.0, None)
    scaled = render(1.0, 2.0)
    render(1.0, None)                                      # the UV map back as it was for the repeat below
    assert plain.max() > 0
    e, far = rel_rmse(scaled, doubled), rel_rmse(plain, doubled)
    print(f"FIG {path}: btf_uv_scale 2 vs UVs doubled: rel RMSE {e:.2e}; scale 1 vs doubled {far:.3f}")
    assert e < 1e-6 and far > 0.05
    # the physical repeat written on the object: the 1 m plane (UVs [0, 1]²), 8 texels at the default
    # texel size, 1 m per Blender unit
    done = US.apply_physical_scale([plane], scene)
    t, n, origin = US.material_texel_mm(mat)
    assert (t, n, origin) == (SC.DEFAULT_TEXEL_MM, 8, "default")
    assert done == [(plane, pytest.approx(1000.0 / (SC.DEFAULT_TEXEL_MM * 8)))]
    assert plane[tree.UV_SCALE_PROP] == pytest.approx(500.0)
