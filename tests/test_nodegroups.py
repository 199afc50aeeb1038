"""The node-group BTF paths (shaders/nodegroups/) in real Cycles and EEVEE renders.

Truth is the numpy reference renderer (``btf_addon.render.reference``) on the
uncompressed BTF, plus, for the exactness of the node math, the numpy emulations
of what each group computes: ``LoadedFactors.decode_points`` (real-time group)
and ``ClosureFit.eval_points`` (closure group). Tiny scenes: 8² texels, ≤ 16² px,
Cycles CPU with the SVM shading system (with OSL on, Cycles' image nodes go
through OIIO, which MIP-filters even Closest lookups and so blends view indices),
4 EEVEE renders in the whole file. The real-time group is checked for every shape it
evaluates: FMF (shared sets, linear colour), PCMF (clusters, bilinear-per-corner),
PVMF (per-view atlas tiles), view sets with clusters (synthetic), DFMF (ylog-ratio)
and a log-RGB model (exp), and it refuses the raw table.

Error budget (measured):
* closure fit error at the test's view/light: ≈ 4–9 % (its own report);
* half floats and the 255² direction lookups: ≤ 1 % (0.6 % at unmeasured directions);
* real-time group in Cycles: 0.04–0.08 % from its emulation for every model (Cycles'
  pixel filter footprint), so 0.5 % is the bound;
* EEVEE: the real-time group ≈ 2 % off its emulation where Blender filters the spatial
  factors (GPU bilinear weights), 0.04 % where the group fetches Closest and weights the
  taps itself (PCMF); the closures ≈ 6 % (EEVEE's GGX and sun lighting are LTC
  approximations of what Cycles evaluates exactly).
"""
import math

import numpy as np
import pytest

from btf_addon import BTFError
from btf_addon.capture import gonio
from btf_addon.compress import encode, load_methods
from btf_addon.compress.closurefit import write_closure_images
from btf_addon.fileio.imageio import read_exr
from btf_addon.render import factor_images as fi
from btf_addon.render import reference as ref
from btf_addon.render.cli import parse_camera, parse_light
from render_helpers import blender_module as _mod, rel_rmse

pytestmark = pytest.mark.bpy
N = 8
ORBIT = "orbit:40,30,2.2"


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    d = tmp_path_factory.mktemp("ng")
    load_methods()
    btf = gonio.make_sample("plaster", texels=N, seed=1)
    clo = encode(btf, "closure", iterations=6)
    write_closure_images(clo, d / "closure")
    fmf = encode(btf, "fmf", components=4)
    fi.write_factor_images(fmf, d / "fmf")
    return {"btf": btf, "closure": clo, "cdir": str(d / "closure"), "fdir": str(d / "fmf"), "tmp": d}


def _interior(camera, size):
    """Pixels whose centre ray hits the plane away from its rim: a silhouette pixel is a coverage
    question (Cycles' 0.01 px filter still straddles the edge), not a shading one."""
    o, d = ref.camera_rays(parse_camera(camera), size)
    hit, _, uv, _ = ref.intersect("plane", o, d, N, N)
    inside = hit & np.all((uv > 0.01) & (uv < 0.99), axis=1)
    return inside.reshape(size[1], size[0])


def _render(ext, sample, build, camera, lights, engine="cycles", size=(N, N), samples=4):
    S = _mod("scene")
    scene = S.reset()
    plane = S.build_plane(scene, N, N)
    S.add_camera(scene, parse_camera(camera))
    for spec in lights:
        S.add_light(scene, parse_light(spec))
    plane.data.materials.append(build(scene))
    S.setup_render(scene, engine, samples, size)
    scene.cycles.shading_system = False
    out = sample["tmp"] / f"render_{engine}.exr"
    S.render_to(scene, str(out))
    return read_exr(out)[..., :3]


def _closure_truth(comp, camera, light, size, views="stochastic"):
    """What the closure group computes at each pixel, from the numpy model (``eval_points``):
    for ``views="stochastic"`` the expectation of its per-sample view choice."""
    L = parse_light(light)
    o, d = ref.camera_rays(parse_camera(camera), size)
    hit, P, uv, F = ref.intersect("plane", o, d, N, N)
    th, ph = math.radians(L["theta"]), math.radians(L["phi"])
    wl = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
    vloc = np.einsum("nij,nj->ni", F, -d)
    lloc = np.einsum("nij,j->ni", F, wl)
    out = comp.eval_points(vloc, lloc, uv, views=views) * L["strength"] * ref.SUN_RADIANCE_FACTOR
    out[~hit] = 0.0
    return out.reshape(size[1], size[0], 3)


@pytest.mark.parametrize("views", ["stochastic", "blend"])
def test_closure_material_in_cycles_matches_the_reference(bpy, ext, sample, views):
    NG = _mod("nodegroups")

    def build(sc):
        return NG.build_closure_material("BTF", sample["cdir"], views=views)
    # top-ortho, sun from a measured light direction: the measured image (×S/π) is the truth
    light = "sun:45,0,3.14159265"
    img = _render(ext, sample, build, "top-ortho", [light])
    truth = ref.render(sample["btf"], "plane", "top-ortho", [light])
    model = ref.render(sample["closure"], "plane", "top-ortho", [light])
    fit_err = rel_rmse(model, truth)
    print(f"closure ({views}), Cycles top-ortho: vs BTF {rel_rmse(img, truth):.4f} (fit alone {fit_err:.4f}), "
          f"vs model {rel_rmse(img, model):.4f}")
    assert rel_rmse(img, model) < 0.015            # Blender's closures = the numpy model
    assert rel_rmse(img, truth) < fit_err + 0.015  # = the BTF up to the fit error
    assert fit_err < 0.1
    # a perspective view between measured views: Blender's GGX, and the 3 views chosen per sample
    # (64 samples: the choice's noise ≈ 0.5 %) or their parameters blended
    light = "sun:30,200,2"
    img = _render(ext, sample, build, ORBIT, [light], size=(16, 16), samples=64 if views == "stochastic" else 4)
    emu = _closure_truth(sample["closure"], ORBIT, light, (16, 16), views)
    other = _closure_truth(sample["closure"], ORBIT, light, (16, 16), ({"blend", "stochastic"} - {views}).pop())
    truth = ref.render(sample["btf"], "plane", ORBIT, [light], size=(16, 16))
    m = _interior(ORBIT, (16, 16))
    print(f"closure ({views}), Cycles orbit: vs emulation {rel_rmse(img, emu, m):.4f}, vs BTF "
          f"{rel_rmse(img, truth, m):.4f}; the two view combinations differ by {rel_rmse(other, emu, m):.4f}")
    assert rel_rmse(img, emu, m) < 0.01
    assert rel_rmse(img, truth, m) < 0.15
    # the emulation tells the two apart: the render follows its own view combination
    assert rel_rmse(img, emu, m) < rel_rmse(img, other, m)


def _check_realtime_in_cycles(ext, sample, fdir, label):
    """Cycles render of the real-time group (a sun and a point light, orbit camera) against its
    emulation (tight: the node math) and against the uncompressed BTF (its compression error)."""
    NG = _mod("nodegroups")
    lights = ["sun:30,200,2", "point:0.3,0.2,1,60"]
    img = _render(ext, sample, lambda sc: NG.build_realtime_material("BTF", fdir, 2, sc), ORBIT, lights,
                  size=(16, 16))
    emu = ref.render(fi.load_factor_images(fdir), "plane", ORBIT, lights, size=(16, 16))
    truth = ref.render(sample["btf"], "plane", ORBIT, lights, size=(16, 16))
    m = _interior(ORBIT, (16, 16))
    comp_err = rel_rmse(emu, truth, m)
    print(f"real-time {label}, Cycles orbit: vs emulation {rel_rmse(img, emu, m):.4f}, "
          f"vs BTF {rel_rmse(img, truth, m):.4f} (compression alone {comp_err:.4f})")
    assert rel_rmse(img, emu, m) < 0.005
    assert rel_rmse(img, truth, m) < comp_err + 0.005


def test_realtime_group_in_cycles_matches_the_reference(bpy, ext, sample):
    _check_realtime_in_cycles(ext, sample, sample["fdir"], "FMF-4")


def _log_fmf(btf, terms=4, eps=1e-3):
    """A log-RGB factor model (colour "exp", as Bonn DFMF colour model 12): rank-``terms`` SVD of
    log(BTF + ε) with per-channel spatial factors (sg = 3, sa = 1; DFMF has sg = 1, sa = 3)."""
    nv, nl, h, w, c = len(btf.views), len(btf.lights), btf.height, btf.width, btf.n_channels
    X = np.log(np.maximum(btf.to_linear(np.asarray(btf.data)).reshape(nv * nl, h * w * c), 0.0) + eps)
    U, S, Vt = np.linalg.svd(X.astype(np.float64), full_matrices=False)
    G = Vt[:terms].T.reshape(h * w, c, terms).transpose(0, 2, 1).reshape(1, h, w, terms * c)
    A = (U[:, :terms] * S[:terms]).reshape(1, nv, nl, terms)
    return fi.FactorModel(G.astype(np.float32), A.astype(np.float32), terms, c, 1, c, btf.views, btf.lights,
                          color={"model": "exp", "eps": eps}, channels=tuple(btf.channels),
                          cosine_included=btf.cosine_included, method="log-fmf")


def _view_sets_with_clusters(btf):
    """PVMF's per-view sets with 3 clusters whose angular tables are scaled copies: no method writes
    this, but the group handles set mode "view" and clusters together (the per-corner tile fetches)."""
    m = fi.to_factor_model(encode(btf, "pvmf", components=2))
    k = ((np.arange(m.height)[:, None] + 2 * np.arange(m.width)[None, :]) % 3).astype(np.int32)
    A = np.concatenate([m.angular * s for s in (1.0, 0.8, 1.25)], axis=0)
    return fi.FactorModel(m.spatial, A, m.n_terms, m.sg, m.sa, m.n_model_channels, m.views, m.lights, "view", k,
                          m.color, m.channels, m.cosine_included, "pvmf+clusters", m.params)


# clustered (bilinear-per-corner), per-view sets (atlas), both, and the two non-linear colour models
RT_MODELS = {
    "pcmf": lambda btf: encode(btf, "pcmf", clusters=3, components=2),
    "pvmf": lambda btf: encode(btf, "pvmf", components=3),
    "view-sets+clusters": _view_sets_with_clusters,
    "dfmf-ylog": lambda btf: encode(btf, "dfmf", components=3, chroma_components=2, color_model=11),
    "exp": _log_fmf,
}


def _rt_dir(sample, method):
    """The factor images of ``RT_MODELS[method]`` for the sample (written once per module)."""
    fdir = sample["tmp"] / f"rt-{method}"
    if not (fdir / fi.MANIFEST).is_file():
        fi.write_factor_images(RT_MODELS[method](sample["btf"]), fdir)
    return fdir


@pytest.mark.parametrize("method", list(RT_MODELS))
def test_realtime_group_other_methods_in_cycles(bpy, ext, sample, method):
    _check_realtime_in_cycles(ext, sample, _rt_dir(sample, method), method)


def test_realtime_group_refuses_the_raw_table(bpy, ext, sample):
    NG = _mod("nodegroups")
    fdir = sample["tmp"] / "rt-raw"
    fi.write_factor_images(sample["btf"], fdir, mips=False)
    with pytest.raises(BTFError, match="raw table.*OSL path"):
        NG.build_realtime_group("BTF raw", fdir, 1)


def test_both_groups_in_eevee(bpy, ext, sample):
    NG = _mod("nodegroups")
    lights = ["sun:30,200,2"]
    img = _render(ext, sample, lambda sc: NG.build_realtime_material("BTF", sample["fdir"], 1, sc), ORBIT, lights,
                  engine="eevee", size=(16, 16))
    emu = ref.render(fi.load_factor_images(sample["fdir"]), "plane", ORBIT, lights, size=(16, 16))
    m = _interior(ORBIT, (16, 16))
    e_rt = rel_rmse(img, emu, m)
    e_cl = {}
    for views, spp in (("stochastic", 16), ("blend", 4)):
        img = _render(ext, sample, lambda sc: NG.build_closure_material("BTF", sample["cdir"], views=views), ORBIT,
                      lights, engine="eevee", size=(16, 16), samples=spp)
        e_cl[views] = rel_rmse(img, _closure_truth(sample["closure"], ORBIT, lights[0], (16, 16), views), m)
    print(f"EEVEE orbit: real-time vs emulation {e_rt:.4f}, closures vs emulation {e_cl}")
    assert e_rt < 0.04
    assert max(e_cl.values()) < 0.10


def test_realtime_group_clusters_in_eevee(bpy, ext, sample):
    # PCMF: the 4 per-corner reconstructions (Closest fetches, bilinear weights computed in the group)
    NG = _mod("nodegroups")
    fdir = _rt_dir(sample, "pcmf")
    lights = ["sun:30,200,2"]
    img = _render(ext, sample, lambda sc: NG.build_realtime_material("BTF", fdir, 1, sc), ORBIT, lights,
                  engine="eevee", size=(16, 16))
    emu = ref.render(fi.load_factor_images(fdir), "plane", ORBIT, lights, size=(16, 16))
    err = rel_rmse(img, emu, _interior(ORBIT, (16, 16)))
    print(f"EEVEE orbit: real-time PCMF vs emulation {err:.4f}")
    assert err < 0.01


def test_realtime_group_refuses_what_overflows_cycles_svm_stack(bpy, ext, sample):
    """FMF-48 needs more than Cycles' 255-float SVM stack (4 light slots measured: it renders black; the
    estimate is over the limit from one slot on, which keeps the EEVEE build small); in a Cycles scene it is
    refused with one clear error, in EEVEE it builds. FMF-32 with one slot is under the limit and renders
    what the emulation says (not black)."""
    NG = _mod("nodegroups")
    S = _mod("scene")
    big = sample["tmp"] / "rt-fmf48"
    fi.write_factor_images(encode(sample["btf"], "fmf", components=48), big, mips=False)
    assert NG.svm_stack_estimate(big, 1) > NG.SVM_STACK_SAFE
    scene = S.reset()
    S.setup_render(scene, "cycles", 1, (4, 4))
    with pytest.raises(BTFError, match="255 floats of Cycles' shader stack") as e:
        NG.build_realtime_material("BTF", big, 1, scene)
    assert str(big) in str(e.value)
    S.setup_render(scene, "eevee", 1, (4, 4))
    mat = NG.build_realtime_material("BTF", big, 1, scene)
    assert mat["btf_svm_stack_estimate"] > NG.SVM_STACK_SAFE
    # the BTF panel warns once the scene switches to Cycles
    import importlib
    panel = importlib.import_module("btf_material.operators.panel")
    assert panel.cycles_warning(mat, scene) is None
    S.setup_render(scene, "cycles", 1, (4, 4))
    assert "renders black in Cycles" in panel.cycles_warning(mat, scene)
    ok = sample["tmp"] / "rt-fmf32"
    fi.write_factor_images(encode(sample["btf"], "fmf", components=32), ok, mips=False)
    assert NG.svm_stack_estimate(ok, 1) <= NG.SVM_STACK_SAFE
    lights = ["sun:30,200,2"]
    img = _render(ext, sample, lambda sc: NG.build_realtime_material("BTF", ok, 1, sc), ORBIT, lights,
                  size=(16, 16))
    emu = ref.render(fi.load_factor_images(ok), "plane", ORBIT, lights, size=(16, 16))
    assert rel_rmse(img, emu, _interior(ORBIT, (16, 16))) < 0.005


@pytest.mark.bpy
def test_sections_carry_sockets_both_ways_and_refuse_a_link_back(bpy, ext, monkeypatch, tmp_path):
    """``_Tree.section``: a root socket read in a section becomes one input of it (once, however often it is read), a
    closed section's socket read later one output (once); the value flows through (a Cycles render of an emission
    of 0.25 · 2 + 0.5 set up across 3 trees reads 1.0); a link into a node of a closed section is refused with a
    BTFError naming both trees, as it would make the sections' order circular."""
    tree_mod = _mod("nodegroups.tree")
    S = _mod("scene")
    monkeypatch.setattr(tree_mod, "SECTION_NODES", 1)        # every section() call closes the open section
    scene = S.reset()
    ng = bpy.data.node_groups.new("sections", "ShaderNodeTree")
    ng.interface.new_socket("Emission", in_out="OUTPUT", socket_type="NodeSocketShader")
    t = tree_mod._Tree(ng)
    gout = t.node("NodeGroupOutput")
    quarter = t.math("MULTIPLY", 0.5, 0.5)                  # root
    t.section("a")
    doubled = t.math("ADD", quarter, quarter)              # in section a: one input for both reads
    held = t.node("ShaderNodeMath", operation="ADD")        # a node of section a, linked into later (refused)
    t.section("b")
    one = t.math("ADD", doubled, 0.5)                      # in section b: a's output, imported through the root
    em = t.node("ShaderNodeEmission")
    t._in(em.inputs["Strength"], one)
    em.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    with pytest.raises(BTFError, match="section closed already"):
        t._in(held.inputs[1], one)
    t.link(em.outputs[0], gout.inputs["Emission"])          # closes section b, exports its emission
    groups = [n for n in ng.nodes if n.bl_idname == "ShaderNodeGroup"]
    assert [g.label for g in groups] == ["a", "b"]
    a, b = (g.node_tree for g in groups)
    ins = lambda tr: [s for s in tr.interface.items_tree if s.in_out == "INPUT"]      # noqa: E731
    outs = lambda tr: [s for s in tr.interface.items_tree if s.in_out == "OUTPUT"]    # noqa: E731
    assert (len(ins(a)), len(outs(a)), len(ins(b)), len(outs(b))) == (1, 1, 1, 1)
    assert a.get("btf_section") and b.get("btf_section")
    # rendered: a plane whose material is that group, seen from above, emits 1.0
    S.build_scene_objects(scene, "plane", 4, 4)
    S.add_camera(scene, parse_camera("top-ortho"))
    mat = _mod("compat").new_material("sections")
    for n in list(mat.node_tree.nodes):
        mat.node_tree.nodes.remove(n)
    g = mat.node_tree.nodes.new("ShaderNodeGroup")
    g.node_tree = ng
    out = mat.node_tree.nodes.new("ShaderNodeOutputMaterial")
    mat.node_tree.links.new(g.outputs["Emission"], out.inputs["Surface"])
    for o in scene.objects:
        if o.type == "MESH":
            o.data.materials.append(mat)
    S.setup_render(scene, "cycles", 1, (8, 8))
    scene.cycles.shading_system = False
    S.render_to(scene, str(tmp_path / "sections.exr"))
    img = read_exr(tmp_path / "sections.exr")[..., :3]
    centre = img[3:5, 3:5]
    assert np.allclose(centre, 1.0, atol=1e-4), centre
