"""Specialised real-time / closure node groups (shaders/nodegroups/): light kinds and the ID-map fast path.

* Light kinds (issue 11 §4): a group built for the kinds a scene has (``light_kinds``) holds fewer nodes and
  renders the same picture as the general group (every slot a sun or a point light) in Cycles; the empty set
  renders black. Truth: the general group's own render of the same scene (itself checked against the
  reference in tests/test_nodegroups.py), and the reference renderer.

* The ID-map fast path (issue 9 §3): through a map the groups fetch corner 0's map texel once and its B hint
  (the 2×2 output block from it is a translated source block) is the factor of a Mix Shader between the
  per-corner evaluation (B = 0) and the fast one (B = 1). Checked per pixel against the reference through
  ``synth.coverage.Coverage`` of the same map (the independent truth): the full group equals it; with the
  per-corner input replaced by black, exactly the pixels whose corner 0 has B = 1 keep the reference and the
  others are black, and the other way round — so each branch is what renders where B selects it, and is
  right there. Maps: synth's quilt and Wang (both kinds of block), a pure translation (bit 0 of B set everywhere)
  and a scrambled map (B = 0 everywhere); models FMF (the Linear fast fetch), PCMF and PVMF (their per-tap
  fetches), the native closures.

Tiny scenes: 8² samples, 16² output grids, ≤ 32² px top-ortho, 2–4 samples, Cycles CPU, SVM.
"""
import json
import os
import shutil

import numpy as np
import pytest

from btf_addon import BTFError
from btf_addon.capture import gonio
from btf_addon.data.btf import write_native
from btf_addon.compress import encode, load_methods
from btf_addon.fileio.imageio import read_exr, write_exr
from btf_addon.render import coverage_attach as ca, coverage_images as ci
from btf_addon.render import factor_images as fi
from btf_addon.render import reference as ref
from btf_addon.render.cli import parse_camera, parse_light
from btf_addon.data.sampling import Sampling
from btf_addon.synth.cli import run_synth
from btf_addon.synth.wang import cell_tiles
from render_helpers import all_nodes, blender_module as _mod, inline_node_count, rel_rmse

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
    return grp.node_tree, inline_node_count(grp.node_tree)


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


def _hand_wired(ng, fdir, light_kinds):
    """A material around the real-time group with slot 0 set by hand to a sun (kind 2) from θ 30°, φ 200°
    (no ``wire_lights``: it would rebuild a group that lacks a wired light's kind)."""
    import bpy
    import math
    mat = bpy.data.materials.new("hand")
    nt = mat.node_tree
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    grp = nt.nodes.new("ShaderNodeGroup")
    grp.node_tree = ng.build_realtime_group(f"hand {light_kinds}", fdir, 1, light_kinds)
    th, ph = math.radians(30), math.radians(200)
    grp.inputs["L0_kind"].default_value = 2.0
    grp.inputs["L0_zaxis"].default_value = (math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th))
    grp.inputs["L0_color"].default_value = (2.0, 2.0, 2.0, 1.0)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(grp.outputs["Emission"], out.inputs["Surface"])
    mat.cycles.emission_sampling = "NONE"
    return mat, grp.node_tree


def test_no_light_kinds_is_black_and_unknown_kinds_are_refused(bpy, ext, sample):
    ng = _mod("nodegroups")
    imgs, trees = {}, {}
    for key, lk in (("general", None), ("none", ())):
        def build(scene, lk=lk, key=key):
            mat, trees[key] = _hand_wired(ng, sample["fdir"], lk)
            return mat
        imgs[key], _ = _render(sample, build, "top-ortho", [])
    assert float(imgs["general"].mean()) > 1e-3          # the hand-set sun slot lights the general group
    assert np.abs(imgs["none"]).max() == 0.0
    assert list(trees["none"]["btf_light_kinds"]) == []
    # no per-light block (the group's sections, ``_Tree.section``, are nested groups too)
    assert not any(nd.bl_idname == "ShaderNodeGroup" and not nd.node_tree.get("btf_section")
                   for nd in all_nodes(trees["none"]))
    # spot and area lights are lit as point lights by the group
    assert ng.realtime_light_kinds(["spot", "AREA", "sun"]) == frozenset({"point", "sun"})
    with pytest.raises(BTFError, match="unknown light kind 'laser'"):
        ng.build_realtime_group("BTF bad", sample["fdir"], 1, light_kinds={"laser"})


# ---------------------------------------------------------------------------
# the fast path through an ID map
# ---------------------------------------------------------------------------

OUT = 16                    # output grid of the maps (2× the 8² sample per side)
PX = 32                     # 2 px per output texel: no pixel centre on a texel edge
SUN = "sun:30,60"           # a measured light direction of UBO2003


def _own_map(quilt_dir, dest, xy):
    """A synth folder like ``quilt_dir`` whose ID map is ``xy`` int (OUT, OUT, 2) source (x, y)."""
    shutil.copytree(quilt_dir, dest)
    img = np.zeros((OUT, OUT, 3), np.float32)
    img[..., :2] = xy
    write_exr(os.path.join(dest, "idmap.exr"), img)
    return str(dest)


@pytest.fixture(scope="module")
def maps(tmp_path_factory):
    d = tmp_path_factory.mktemp("ngmaps")
    load_methods()
    btf = gonio.make_sample("leather", texels=N, seed=3)
    write_native(btf, d / "leather")
    synth = {"quilt": str(d / "quilt"), "wang": str(d / "wang")}
    run_synth(str(d / "leather"), "quilt", OUT, OUT, out=synth["quilt"], params={"patch": 4, "overlap": 1})
    run_synth(str(d / "leather"), "wang", OUT, OUT, out=synth["wang"], params={"tile": 4})
    rr, cc = np.mgrid[0:OUT, 0:OUT]
    synth["translation"] = _own_map(synth["quilt"], d / "translation",
                                    np.stack([(cc + 3) % N, (rr + 5) % N], -1))
    rng = np.random.default_rng(11)
    while True:             # every 2×2 block a seam (B = 0 everywhere)
        xy = rng.integers(0, N, size=(OUT, OUT, 2))
        if not np.any(ci.contiguity(xy, N, N)):
            break
    synth["scrambled"] = _own_map(synth["quilt"], d / "scrambled", xy)
    s = Sampling.from_rings([(0, 1, 0), (30, 6, 0), (60, 8, 0)], "coarse")
    models = {"fmf": encode(btf, "fmf", components=4), "pcmf": encode(btf, "pcmf", clusters=3, components=2),
              "pvmf": encode(btf, "pvmf", components=2),
              "closure": encode(gonio.make_sample("leather", texels=N, views=s, lights=s, seed=3), "closure",
                                iterations=4)}
    return {"dir": d, "tmp": d, "synth": synth, "models": models}


def _folder(maps, model, method):
    """The model's factor-image (or closure-image) folder with the map attached (made once per module)."""
    d = maps["dir"] / f"{model}_{method}"
    if not d.exists():
        if model == "closure":
            from btf_addon.compress.closurefit import write_closure_images
            write_closure_images(maps["models"][model], d)
        else:
            fi.write_factor_images(maps["models"][model], d)
        ca.attach_coverage(d, maps["synth"][method])
    return str(d)


def _fast_share(folder):
    """bool (PX, PX): the pixels whose corner-0 tap has bit 0 of B set (read from the folder's map file), and the
    interior mask (pixel centres ≥ 1.6 output texels inside the plane's rim)."""
    name = fi.MANIFEST if os.path.isfile(os.path.join(folder, fi.MANIFEST)) else "closure.json"
    with open(os.path.join(folder, name)) as f:
        cov = json.load(f)["coverage"]
    bimg = read_exr(os.path.join(folder, cov["file"]))[..., 2]
    o, dd = ref.camera_rays(parse_camera("top-ortho"), (PX, PX))
    hit, _, uv, _ = ref.intersect("plane", o, dd, OUT, OUT)
    fx, fy = uv[:, 0] * OUT - 0.5, (1 - uv[:, 1]) * OUT - 0.5
    c, r = np.floor(fx).astype(int), np.floor(fy).astype(int)
    if cov.get("wang") is None:
        b = bimg[r % OUT, c % OUT]
    else:
        T = int(cov["wang"]["tile"])
        t = cell_tiles(np.floor_divide(c, T), np.floor_divide(r, T))
        b = bimg[(t // 4) * T + np.mod(r, T), (t % 4) * T + np.mod(c, T)]
    m = 1.6 / OUT
    inner = hit & np.all((uv > m) & (uv < 1 - m), axis=1)
    # bit 0 of the per-level bitmask B (coverage_images.level_hint): the level-0 block is a translation
    return (np.mod(b, 2) == 1).reshape(PX, PX), inner.reshape(PX, PX)


def _cycles_group(mat):
    """The group node feeding the material's Cycles output (the only output without a map)."""
    outs = [n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial"]
    out = next((n for n in outs if n.target == "CYCLES"), outs[0])
    return out.inputs["Surface"].links[0].from_node.node_tree


def _blacken(branch):
    """A post-build edit: the group's Mix Shader input ``branch`` (1: per-corner, B = 0; 2: fast, B = 1)
    replaced by a black emission."""
    def edit(mat):
        tree = _cycles_group(mat)
        mix = [n for n in all_nodes(tree) if n.bl_idname == "ShaderNodeMixShader"]
        assert len(mix) == 1
        home = mix[0].id_data             # the Mix's own tree: the group, or a section of it
        em = home.nodes.new("ShaderNodeEmission")
        em.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
        home.links.new(em.outputs[0], mix[0].inputs[branch])
        return mat
    return edit


def _render_map(maps, model, method, fast_path=True, edit=None, samples=2, views="blend", corners="blend"):
    ng = _mod("nodegroups")
    d = _folder(maps, model, method)

    def build(scene):
        if model == "closure":
            mat = ng.build_closure_material("BTF", d, views=views, fast_path=fast_path)
        else:
            mat = ng.build_realtime_material("BTF", d, max_lights=1, scene=scene, fast_path=fast_path,
                                             corners=corners)
            assert _cycles_group(mat)["btf_corners"] == (corners if fast_path else "blend")
        tree = _cycles_group(mat)
        assert bool(tree["btf_fast_path"]) == fast_path
        assert any(n.bl_idname == "ShaderNodeMixShader" for n in all_nodes(tree)) == fast_path
        return edit(mat) if edit else mat
    img, _ = _render(maps, build, "top-ortho", [SUN], size=(PX, PX), samples=samples, texels=(OUT, OUT))
    return img


def _truth(maps, model, method, views="blend"):
    kw = {"closure_views": views} if model == "closure" else {}
    return ref.render(ci.coverage_source(maps["models"][model], maps["synth"][method]), "plane", "top-ortho", [SUN],
                      size=(PX, PX), **kw)


@pytest.mark.parametrize("model,method", [("fmf", "quilt"), ("fmf", "wang"), ("pcmf", "wang"), ("pvmf", "quilt"),
                                          ("closure", "quilt")])
def test_each_branch_renders_where_the_hint_selects_it_and_is_right_there(bpy, ext, maps, model, method):
    truth = _truth(maps, model, method)
    fast, inner = _fast_share(_folder(maps, model, method))
    share = fast[inner].mean()
    assert 0.1 < share < 0.9, share             # both branches have pixels to show
    bound = 1e-2 if model == "closure" else 5e-3
    full = _render_map(maps, model, method)
    e_full = rel_rmse(full, truth, inner)
    only_fast = _render_map(maps, model, method, edit=_blacken(1))     # per-corner input black
    e_fast = rel_rmse(only_fast, truth * fast[..., None], inner)
    figs = f"full {e_full:.2e}, fast branch alone {e_fast:.2e}"
    assert e_full < bound and e_fast < bound
    # the fast branch alone is black where B = 0 (the test could tell a group that ignored B)
    assert np.abs(only_fast[inner & ~fast]).max() < 1e-6 * np.abs(truth[inner]).max() + 1e-9
    if model in ("fmf", "closure"):
        only_slow = _render_map(maps, model, method, edit=_blacken(2))
        e_slow = rel_rmse(only_slow, truth * (~fast)[..., None], inner)
        figs += f", per-corner branch alone {e_slow:.2e}"
        assert e_slow < bound
    if model == "fmf":
        corner = _render_map(maps, model, method, fast_path=False)
        e_c = rel_rmse(full, corner, inner)
        figs += f", fast-path group vs per-corner group {e_c:.2e}"
        assert e_c < 2e-3
    print(f"FIG fast path {model} {method} (B = 1 at {100 * share:.0f} % of pixels): vs reference through "
          f"Coverage: {figs}")


@pytest.mark.parametrize("method,fast_everywhere", [("translation", True), ("scrambled", False)])
def test_a_translated_map_takes_the_fast_branch_everywhere_a_scrambled_one_never(bpy, ext, maps, method,
                                                                                fast_everywhere):
    truth = _truth(maps, "fmf", method)
    fast, inner = _fast_share(_folder(maps, "fmf", method))
    assert bool(fast[inner].all()) if fast_everywhere else not fast[inner].any()
    if fast_everywhere:     # B is a per-level bitmask: the groups must read its bit 0, not B itself
        folder = _folder(maps, "fmf", method)
        with open(os.path.join(folder, fi.MANIFEST)) as f:
            raw = read_exr(os.path.join(folder, json.load(f)["coverage"]["file"]))[..., 2]
        assert raw.max() > 1
    # the branch the hint never selects blackened: the picture is still the reference
    img = _render_map(maps, "fmf", method, edit=_blacken(1 if fast_everywhere else 2))
    e = rel_rmse(img, truth, inner)
    # and the selected one blackened: black (so the edit reaches the branch that renders)
    dark = _render_map(maps, "fmf", method, edit=_blacken(2 if fast_everywhere else 1))
    print(f"FIG fast path fmf {method}: vs reference through Coverage {e:.2e}")
    assert e < 5e-3
    assert np.abs(dark[inner]).max() == 0.0
    # and the map matters: without it the picture differs
    plain = ref.render(maps["models"]["fmf"], "plane", "top-ortho", [SUN], size=(PX, PX))
    assert rel_rmse(img, plain, inner) > 0.05


def test_rotation_nodes_only_with_frame_rotation(bpy, ext, maps, tmp_path):
    """Without ``frame_rotation`` the groups hold no sine/cosine (no rotation code); with an α channel they do."""
    ng = _mod("nodegroups")
    d = _folder(maps, "fmf", "quilt")

    def trig(tree):
        return sum(n.bl_idname == "ShaderNodeMath" and n.operation in ("SINE", "COSINE") for n in all_nodes(tree))
    plain = ng.build_realtime_group("plain", d, 1)
    assert not plain["btf_frame_rotation"] and trig(plain) == 0
    # the same map with a turned frame on its left half (α in channel A, as synth --mesh writes it)
    rot = tmp_path / "rot"
    shutil.copytree(maps["synth"]["quilt"], rot)
    img = read_exr(rot / "idmap.exr")
    alpha = np.zeros((OUT, OUT), np.float32)
    alpha[:, :OUT // 2] = np.pi / 2
    write_exr(rot / "idmap.exr", np.stack([img[..., 0], img[..., 1], np.zeros_like(alpha), alpha], -1))
    fr = tmp_path / "f"
    shutil.copytree(maps["dir"] / "fmf_quilt", fr)
    entry = ca.attach_coverage(fr, str(rot))["coverage"]
    assert entry["frame_rotation"]
    turned = ng.build_realtime_group("turned", str(fr), 1)
    assert turned["btf_frame_rotation"] and trig(turned) == 2
    from btf_addon.compress.closurefit import write_closure_images
    write_closure_images(maps["models"]["closure"], tmp_path / "c")
    ca.attach_coverage(tmp_path / "c", maps["synth"]["quilt"])
    cg = ng.build_closure_group("c", str(tmp_path / "c"))
    assert not cg["btf_frame_rotation"] and trig(cg) == 0


def _blacken_labelled(*edits):
    """A post-build edit: for each (Mix Shader label, input index) the input replaced by a black emission (the
    closure group through a Wang map has two: "B hint" (1: B = 0, 2: fast) and inside it "inside cell"
    (1: a cell's last row / column, 2: inside the cell))."""
    def edit(mat):
        tree = _cycles_group(mat)
        mix = {n.label: n for n in all_nodes(tree) if n.bl_idname == "ShaderNodeMixShader"}
        assert len(mix) == sum(n.bl_idname == "ShaderNodeMixShader" for n in all_nodes(tree))
        assert {label for label, _ in edits} <= set(mix)
        for label, branch in edits:
            home = mix[label].id_data         # the Mix's own tree: the group, or a section of it
            em = home.nodes.new("ShaderNodeEmission")
            em.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
            home.links.new(em.outputs[0], mix[label].inputs[branch])
        return mat
    return edit


def _inside_cell(folder):
    """bool (PX, PX): pixels whose corner-0 tap lies inside its Wang cell (its right and lower taps too)."""
    with open(os.path.join(folder, "closure.json")) as f:
        T = int(json.load(f)["coverage"]["wang"]["tile"])
    o, dd = ref.camera_rays(parse_camera("top-ortho"), (PX, PX))
    _, _, uv, _ = ref.intersect("plane", o, dd, OUT, OUT)
    c = np.floor(uv[:, 0] * OUT - 0.5).astype(int)
    r = np.floor((1 - uv[:, 1]) * OUT - 0.5).astype(int)
    return ((np.mod(c, T) <= T - 2) & (np.mod(r, T) <= T - 2)).reshape(PX, PX)


def _check_border_fast(folder, fast, inside, inner):
    """The tile atlas's B carries bit 0 on a tile's east / south border block where that block is a translation
    for every tile the neighbouring cell can hold: fast points on a cell border occur here (tile side 4), only
    on such blocks (``coverage_images.wang_border_hints``, itself checked by brute force over the neighbour
    tiles in test_coverage_level_hint), never on a corner block, and each is a translated block of the source
    where it occurs (its 4 taps through the map's own cell lookup)."""
    mpath = os.path.join(folder, fi.MANIFEST if os.path.isfile(os.path.join(folder, fi.MANIFEST)) else "closure.json")
    with open(mpath) as f:
        entry = json.load(f)["coverage"]
    cm = ci.load_map(folder, entry, mpath, entry["source_size"])
    T = cm.wang["tile"]
    o, dd = ref.camera_rays(parse_camera("top-ortho"), (PX, PX))
    _, _, uv, _ = ref.intersect("plane", o, dd, OUT, OUT)
    c = np.floor(uv[:, 0] * OUT - 0.5).astype(int).reshape(PX, PX)
    r = np.floor((1 - uv[:, 1]) * OUT - 0.5).astype(int).reshape(PX, PX)
    on_border = fast & ~inside & inner
    assert on_border.any()
    lx, ly = np.mod(c, T)[on_border], np.mod(r, T)[on_border]
    assert not np.any((lx == T - 1) & (ly == T - 1))             # corner blocks: never
    t = cell_tiles(np.floor_divide(c, T), np.floor_divide(r, T))[on_border]
    hints = ci.wang_border_hints(cm.wang["tiles"], [(cm.src_w, cm.src_h)], 1)[0]
    east = lx == T - 1
    assert np.all(np.where(east, hints[t, 0, ly], hints[t, 1, lx]))
    rr, cc = r[on_border], c[on_border]
    (r0, c0), (r1, c1), (r2, c2), (r3, c3) = (cm.source_texels(rr + dr, cc + dc)
                                              for dr, dc in ((0, 0), (0, 1), (1, 0), (1, 1)))
    sw, sh = cm.src_w, cm.src_h
    assert np.all((c1 == (c0 + 1) % sw) & (r1 == r0) & (c2 == c0) & (r2 == (r0 + 1) % sh)
                  & (c3 == c1) & (r3 == r2))
    print(f"FIG wang fast points on a cell border: {100 * on_border.sum() / inner.sum():.0f} % of the pixels, "
          f"{100 * on_border.sum() / (~inside & inner).sum():.0f} % of the border ones")


@pytest.mark.parametrize("direct_cells", [True, False])
def test_closures_through_a_wang_map_each_of_three_branches_is_right_where_it_renders(bpy, ext, maps, monkeypatch,
                                                                                     direct_cells):
    """Tile side 4: 44 % of the output texels sit on a cell's last row or column. The B = 0 points inside a cell
    read corners 1–3 as corner 0's atlas neighbours, those on a cell border through full cell lookups, B = 1
    the fast one: each branch alone (the others black) is the reference through the same map exactly where it
    is selected and black elsewhere. ``direct_cells`` False: the cell table addressed at the cell's texel
    centre (the tiles above ``WANG_DIRECT_CELL_MAX_TILE``)."""
    ng = _mod("nodegroups")
    if not direct_cells:
        monkeypatch.setattr(ng, "WANG_DIRECT_CELL_MAX_TILE", 0)
    folder = _folder(maps, "closure", "wang")
    truth = _truth(maps, "closure", "wang")
    fast, inner = _fast_share(folder)
    inside = _inside_cell(folder)
    _check_border_fast(folder, fast, inside, inner)
    masks = {"fast": fast, "inside": inside & ~fast, "border": ~inside & ~fast}
    for key, m in masks.items():
        assert 0.1 < m[inner].mean() < 0.9, (key, m[inner].mean())
    full = _render_map(maps, "closure", "wang")
    errs = {"full": rel_rmse(full, truth, inner)}
    if not direct_cells:        # the other cell addressing: the whole picture is enough to tell a wrong tile
        print(f"FIG closures wang (T = 4, cells at texel centres): full {errs['full']:.2e}")
        assert errs["full"] < 1e-2
        return
    for key, edits in (("fast", [("B hint", 1)]), ("inside", [("B hint", 2), ("inside cell", 1)]),
                       ("border", [("B hint", 2), ("inside cell", 2)])):
        img = _render_map(maps, "closure", "wang", edit=_blacken_labelled(*edits))
        errs[key] = rel_rmse(img, truth * masks[key][..., None], inner)
        assert np.abs(img[inner & ~masks[key]]).max() < 1e-6 * np.abs(truth[inner]).max() + 1e-9, key
        if key == "fast":       # the fast points on a cell border alone
            errs["fast on a border"] = rel_rmse(img, truth, inner & fast & ~inside)
    # the per-corner group (no branch: every point through 4 full lookups) renders the same picture
    corner = _render_map(maps, "closure", "wang", fast_path=False)
    errs["vs per-corner group"] = rel_rmse(full, corner, inner)
    print(f"FIG closures wang (T = 4; fast {100 * fast[inner].mean():.0f} %, inside "
          f"{100 * masks['inside'][inner].mean():.0f} %, border {100 * masks['border'][inner].mean():.0f} % of "
          f"pixels): " + ", ".join(f"{k} {v:.2e}" for k, v in errs.items()))
    assert max(errs[k] for k in ("full", "fast", "inside", "border", "fast on a border")) < 1e-2
    assert errs["vs per-corner group"] < 2e-3


@pytest.mark.parametrize("method", ["wang", "quilt"])
def test_stochastic_views_choose_one_corner_per_sample_at_seams_and_converge_to_the_reference(bpy, ext, maps,
                                                                                             monkeypatch, method):
    """With stochastic views the B = 0 points read one corner per sample (corner (i, j) with probability its
    bilinear weight): at 256 spp each branch alone is the reference's expectation (``closure_views="stochastic"``)
    through the same map where it is selected and black elsewhere; the branches of a Wang map as above."""
    folder = _folder(maps, "closure", method)
    fast, inner = _fast_share(folder)
    # the truth: B = 1 the parameters filtered bilinearly (the reference); B = 0 the expectation of the corner
    # choice, Σ_k w_k · closures(corner k's parameters) (the reference at each corner alone, weighted)
    model = maps["models"]["closure"]
    orig = model.eval_points

    def per_corner_values(v, l, uv, views="stochastic", taps=None, **kw):
        if taps is None:
            return orig(v, l, uv, views=views, **kw)
        rows, cols, wts = taps
        out = 0.0
        for k in range(4):
            one = np.zeros_like(wts)
            one[:, k] = 1.0
            out = out + wts[:, k:k + 1] * orig(v, l, uv, views=views, taps=(rows, cols, one), **kw)
        return out
    params_truth = _truth(maps, "closure", method, "stochastic")
    monkeypatch.setattr(model, "eval_points", per_corner_values)
    values_truth = _truth(maps, "closure", method, "stochastic")
    monkeypatch.undo()
    truth = np.where(fast[..., None], params_truth, values_truth)
    if method == "wang":
        inside = _inside_cell(folder)
        masks = {"full": np.ones_like(fast), "fast": fast, "inside": inside & ~fast, "border": ~inside & ~fast}
        edits = {"full": [], "fast": [("B hint", 1)], "inside": [("B hint", 2), ("inside cell", 1)],
                 "border": [("B hint", 2), ("inside cell", 2)]}
    else:
        masks = {"full": np.ones_like(fast), "fast": fast, "seams": ~fast}
        edits = {"full": [], "fast": [("B hint", 1)], "seams": [("B hint", 2)]}
    errs = {}
    for key, ed in edits.items():
        img = _render_map(maps, "closure", method, samples=256, views="stochastic",
                          edit=_blacken_labelled(*ed) if ed else None)
        errs[key] = rel_rmse(img, truth * masks[key][..., None], inner)
        if key != "full":
            assert np.abs(img[inner & ~masks[key]]).max() < 1e-6 * np.abs(truth[inner]).max() + 1e-9, key
    # the parameter blend at the seams is the other combination: the render follows its own
    full = _render_map(maps, "closure", method, samples=256, views="stochastic")
    e_params = rel_rmse(full, params_truth, inner)
    print(f"FIG closures {method}, stochastic views and corners, 256 spp: vs reference "
          + ", ".join(f"{k} {v:.2e}" for k, v in errs.items())
          + f"; vs parameters blended per corner at the seams too {e_params:.2e}")
    assert max(errs.values()) < 1e-2
    assert errs["full"] < e_params


@pytest.mark.parametrize("model,method", [("fmf", "wang"), ("fmf", "quilt"), ("pcmf", "wang"), ("pvmf", "quilt")])
def test_realtime_stochastic_corners_converge_to_the_reference_with_noise_falling_with_samples(bpy, ext, maps,
                                                                                              model, method):
    """``corners="stochastic"``: the real-time group's B = 0 points (Cycles) read one mapped corner per sample,
    corner k with probability its bilinear weight. The evaluation is linear in what the per-corner group blends
    (G of FMF's and PVMF's linear colour; PCMF's whole per-corner reconstruction), so the expectation is the reference
    through the same map: the seam branch alone (the fast one black) converges to it where B = 0 and is black
    elsewhere, and its error is noise, not bias (it falls by about 1/√spp from 64 to 256 spp); the full picture
    at 256 spp is the reference."""
    truth = _truth(maps, model, method)
    fast, inner = _fast_share(_folder(maps, model, method))
    seams = {}
    for spp in (64, 256):
        img = _render_map(maps, model, method, samples=spp, edit=_blacken(2), corners="stochastic")
        seams[spp] = rel_rmse(img, truth * (~fast)[..., None], inner)
        assert np.abs(img[inner & fast]).max() < 1e-6 * np.abs(truth[inner]).max() + 1e-9
    full = _render_map(maps, model, method, samples=256, corners="stochastic")
    e_full = rel_rmse(full, truth, inner)
    # the deterministic per-corner branch at the same seams: the noise floor the stochastic one converges to
    blend = _render_map(maps, model, method, samples=4, edit=_blacken(2))
    e_blend = rel_rmse(blend, truth * (~fast)[..., None], inner)
    print(f"FIG realtime {model} {method} stochastic corners (B = 0 at {100 * (~fast)[inner].mean():.0f} % of "
          f"pixels): seams vs reference 64 spp {seams[64]:.2e}, 256 spp {seams[256]:.2e} (blended corners, 4 spp "
          f"{e_blend:.2e}); full 256 spp {e_full:.2e}")
    assert seams[64] > 3 * e_blend                  # one corner per sample: there is noise to fall
    assert seams[256] < 0.7 * seams[64]             # and it falls with the samples (1/√4 = 0.5 for pure noise)
    assert seams[256] < 2e-2 and e_full < 2e-2
