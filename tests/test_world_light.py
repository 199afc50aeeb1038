"""World light in the real-time group (issue 21, seed §5.5): suns by median cut + SH remainder by radiance
transfer (``btf_addon/render/worldlight.py``, ``shaders/nodegroups/``, ``shaders/world_light.py``).

numpy: the reduction keeps energy, the split keeps energy and finds the sun, bad pixels are cleaned with a
note, and the radiance-transfer texture lights a plane as the reference renders the same world.
Blender (tiny: an 8² FMF-4, sphere on a floor, 32² px): real Cycles and EEVEE renders of a world against
the numpy reference, a NaN/Inf HDRI (a note, no NaN, not black), and the handler following a changed world.
"""
import json
import math

import numpy as np
import pytest

from btf_addon.errors import BTFError
from btf_addon.fileio.imageio import read_exr, write_exr
from btf_addon.render import envmap
from btf_addon.render import factor_images as fi
from btf_addon.render import reference as ref
from btf_addon.render import worldlight as W
from btf_addon.render.cli import parse_camera
from render_helpers import all_nodes, blender_module as _mod, fmf_sample, rel_rmse

N = 8
SIZE = (32, 32)
CAM = "orbit:60,-90,2.4"


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    return fmf_sample(tmp_path_factory.mktemp("world"), "leather", N)


def _energy(env):
    return (env.astype(np.float64) * envmap.pixel_solid_angles(*env.shape[:2])[..., None]).sum((0, 1))


def test_reduce_keeps_energy_and_a_small_sun():
    env = envmap.synthetic_sky(96, 192, 0.0003, (500.0, 450.0, 400.0))
    small = W.reduce_equirect(env, 16)
    assert small.shape == (16, 32, 3)
    # exact overlaps: the same Σ L dω up to float32 rounding of the output (≈ 1e-7 relative per pixel)
    np.testing.assert_allclose(_energy(small), _energy(env), rtol=1e-5)
    # the sun's energy stays in the output pixel around its direction (θ = 0.7, φ = 2.1)
    c = np.array([math.sin(0.7) * math.cos(2.1), math.sin(0.7) * math.sin(2.1), math.cos(0.7)])
    u, t = envmap.direction_to_uv(c)
    i, j = int(t * 16), int(u * 32)
    y = envmap.luminance(small)
    assert y[i, j] == y.max()


def test_split_keeps_energy_and_finds_the_sun():
    env = envmap.synthetic_sky(128, 256, 0.0003, (500.0, 450.0, 400.0))
    wl = W.split_world(env, 1, 1, W.threshold_for_fraction(env, 0.002))
    c = np.array([math.sin(0.7) * math.cos(2.1), math.sin(0.7) * math.sin(2.1), math.cos(0.7)])
    assert wl.n_suns == 1
    # within one working pixel (1.4°) of the sun's centre
    assert math.degrees(math.acos(min(1.0, float(wl.sun_dirs[0] @ c)))) < 1.5
    # suns + the SH remainder's mean (c00 = ∫ R Y00 dω, Y00 = 1/√4π) hold the map's whole energy
    total = wl.sun_rgb.sum(0) + wl.sh[0] * math.sqrt(4 * math.pi)
    np.testing.assert_allclose(total, _energy(env), rtol=1e-6)


def test_order_2_irradiance_of_an_order_1_split():
    """``WorldLight.irr_sh`` (what Cycles' traced sky divides by): the remainder's order-2 SH whatever the transfer's
    order. On a sky with a sharp horizon its irradiance is nearer the remainder's exact irradiance (numerical, from
    the working map) than the order-1 SH's; it survives to_dict / from_dict."""
    env = envmap.synthetic_sky(32, 64, 0.002, (60.0, 55.0, 45.0))
    work = W.reduce_equirect(env.astype(np.float64), W.WORK_ROWS)
    T = W.threshold_for_fraction(work, 0.002)
    wl = W.split_world(work, 2, 1, T, cones=False)
    y = envmap.luminance(work)
    rest = work * np.where(y > T, T / np.maximum(y, 1e-300), 1.0)[..., None]
    n = W.fibonacci_sphere(64)
    exact = W.exact_irradiance(rest, n)
    e1 = np.abs(envmap.sh_irradiance(wl.sh, n) - exact).max() / exact.max()
    e2 = np.abs(envmap.sh_irradiance(wl.irradiance_sh(), n) - exact).max() / exact.max()
    print(f"FIG remainder irradiance, worst over 64 normals / max: order 1 {e1:.4f}, order 2 (irr_sh) {e2:.4f}")
    assert e2 < 0.03 and e2 < 0.5 * e1
    back = W.WorldLight.from_dict(json.loads(json.dumps(wl.to_dict())))
    assert np.allclose(back.irradiance_sh(), wl.irradiance_sh())


def test_transfer_integrates_the_btf_as_decode_interpolates_it():
    """The transfer weights integrate the BTF over the hemisphere with the light weights ``BTF.decode`` uses
    (a cosine-included BTF: the cosine-free part interpolated between the rings): Σ_l BTF(v, l) Ŵ_lt against
    an independent fine-grid integral of ``decode`` × Y_t. With plain barycentric weights (the chord of the
    cosine between the rings) the two differ by ~1 % for this BTF."""
    from btf_addon.data.btf import BTF
    from btf_addon.data.sampling import Sampling
    views = Sampling.from_degrees([0.0], [0.0], name="normal")
    lights = Sampling.ubo2003()
    rng = np.random.default_rng(4)
    # a cosine-included BTF with a smooth cosine-free part: value = cos θ_l · (0.4 + 0.3 sin θ_l cos φ_l + noise)
    th, ph = lights.theta, lights.phi
    ang = np.cos(th) * (0.4 + 0.3 * np.sin(th) * np.cos(ph) + 0.02 * rng.standard_normal(len(th)))
    b = BTF(np.ascontiguousarray(np.broadcast_to(ang[None, :, None, None, None], (1, len(th), 1, 1, 3)),
                                 dtype=np.float32), views, lights, cosine_included=True)
    for order in (0, 1):
        Wt = W.transfer_weights(lights, order, cosine=False)                     # (NL, T)
        got = ang @ Wt
        n_t, n_p = 360, 720
        tq = (np.arange(n_t) + 0.5) / n_t * (np.pi / 2)
        pq = (np.arange(n_p) + 0.5) / n_p * 2 * np.pi
        T_, P_ = np.meshgrid(tq, pq, indexing="ij")
        d = np.stack([np.sin(T_) * np.cos(P_), np.sin(T_) * np.sin(P_), np.cos(T_)], -1).reshape(-1, 3)
        dom = (np.sin(T_) * (np.pi / 2 / n_t) * (2 * np.pi / n_p)).ravel()
        vals = b.decode(np.broadcast_to([0.0, 0.0, 1.0], d.shape), d)[:, 0, 0].astype(np.float64)
        want = (vals * dom) @ W.local_sh_basis(d, order)
        plain_idx, plain_w = lights.interp_weights(d)
        plain = ((ang[plain_idx] * plain_w).sum(1) * dom) @ W.local_sh_basis(d, order)
        print(f"FIG transfer order {order}: Σ BTF·Ŵ {got.round(5)}, decode's integral {want.round(5)}, "
              f"plain weights' {plain.round(5)}")
        assert np.allclose(got, want, rtol=2e-3, atol=2e-4 * abs(want[0]))
        assert abs(plain[0] / want[0] - 1) > 5e-3      # the check can tell the two interpolations apart


def test_bad_pixels_are_cleaned_with_a_note():
    env = np.full((8, 16, 3), 0.5, np.float32)
    env[1, 2, 0] = np.nan
    env[3, 4] = np.inf
    env[5, 6, 1] = -2.0
    clean, notes = W.sanitize_env(env, "Studio")
    assert np.all(np.isfinite(clean)) and clean.min() >= 0
    assert clean[3, 4, 0] == 0.5            # +Inf clamped to the largest finite value
    text = " ".join(notes)
    assert "'Studio'" in text and "NaN" in text and "infinite" in text and "negative" in text
    _, notes = W.sanitize_env(np.zeros((4, 8, 3)), "Void")
    assert "black" in notes[0] and "'Void'" in notes[0]
    wl = W.choose_split(np.zeros((4, 8, 3)), name="Void")
    assert wl.n_suns == 0 and not np.any(wl.sh)


def test_an_hdri_file_with_bad_pixels_is_read_clean_with_notes(tmp_path):
    """The OSL path's median cut and the reference read HDRI files through ``envmap.read_env``: a file with NaN,
    +Inf and negative pixels (Blender's own forest.exr has negative ones) is read finite and ≥ 0, the rest of
    its pixels × strength unchanged, each fix named with the file; a negative strength is refused."""
    env = np.full((8, 16, 3), 0.25, np.float32)
    env[0, 0, 2] = np.nan
    env[2, 3] = np.inf
    env[4, 5, 1] = -0.5
    import OpenEXR                      # write_exr refuses NaN/Inf: the file is written as another tool would
    p = tmp_path / "bad.exr"
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, {"RGB": env}).write(str(p))
    notes = []
    got = envmap.read_env(str(p), 2.0, notes)
    want = np.full_like(env, 0.5)
    want[0, 0, 2] = want[4, 5, 1] = 0.0
    np.testing.assert_array_equal(got, want)
    text = " ".join(notes)
    assert str(p) in text and "NaN" in text and "infinite" in text and "negative radiance in 1 pixel" in text
    with pytest.raises(BTFError, match="strength"):
        envmap.read_env(str(p), -1.0)


def test_band3_rotates_into_the_local_frame_as_the_sh_says():
    """The transfer's local basis (``local_sh_basis``) with the world's coefficients rotated into a frame
    (``transfer_radiance``: band 1 as a vector, band 2 as F S Fᵀ, band 3 as T(F·, F·, F·)) is the world's SH
    function itself: Σ_t c_t^local b_t(ω) = Σ_lm c_lm Y_lm(Fᵀ ω) for random frames, directions and
    coefficients up to order 3 (``envmap.sh_basis``, an independent recurrence, as truth)."""
    rng = np.random.default_rng(7)
    sh = rng.normal(size=(16, 3))
    n = 200
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    frames = q * np.sign(np.linalg.det(q))[:, None, None]            # rotations (rows: local x, y, z in world)
    w = rng.normal(size=(n, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)                     # local directions
    for order in (1, 2, 3):
        k = (order + 1) ** 2
        b = W.local_sh_basis(w, order)                                # (n, T)
        vals = np.repeat(b[:, :, None], 3, axis=2)
        got = W.transfer_radiance(vals, sh[:k], frames, order) * math.pi
        world_dirs = np.einsum("nji,nj->ni", frames, w)               # Fᵀ ω
        want = envmap.sh_basis(world_dirs, order) @ sh[:k]
        assert np.allclose(got, want, atol=1e-9), (order, np.abs(got - want).max())
    # the band-3 tensors are traceless (harmonic) and symmetric
    T3 = W.band3_tensors(sh)
    assert np.allclose(np.einsum("caak->ck", T3), 0, atol=1e-12)
    assert np.allclose(T3, np.transpose(T3, (0, 2, 1, 3))) and np.allclose(T3, np.transpose(T3, (0, 1, 3, 2)))


def test_transfer_texture_lights_a_plane_as_the_reference(sample, tmp_path):
    """The radiance transfer of orders 0–3 of an FMF (what the group evaluates, emulated here from the written
    factors and ``transfer_atlas``) against the reference's exact binning of a world made of SH bands 0–3 only,
    on a plane seen from top-ortho (view = normal, texel centres)."""
    lf = sample["lf"]
    d = envmap.pixel_directions(32, 64)
    x, z = d[..., 0:1], d[..., 2:3]
    y = d[..., 1:2]
    band3 = 0.12 * (2.5 * z ** 3 - 1.5 * z) + 0.1 * (x ** 3 - 3 * x * y * y)      # P3(z) and a sectoral cubic
    env = (0.5 + (0.3 * z + 0.1 * x + 0.15 * (z * z - x * x) + band3) * np.array([1.0, 0.8, 0.5])).astype(np.float32)
    p = tmp_path / "bands.exr"
    write_exr(p, env)
    truth = ref.render(lf, "plane", "top-ortho", [f"env:{p}"], size=(N, N))
    iv, wv = lf.lookup("view", np.array([[0.0, 0.0, 1.0]]))
    g = lf.levels[0][2][..., :lf.P]                                        # (H, W, P) at the texel centres
    errs = {}
    for order in (0, 1, 2, 3):
        atlas = W.transfer_atlas(lf, order)
        T = W.TRANSFER_COLUMNS[order]
        vals = np.zeros((N * N, T, 3))
        for t in range(T):
            acc = 0
            for a in range(3):
                # the angular atlas's block layout (blk = qg for one cluster), T columns per block
                A = np.concatenate([atlas[(qg // lf.bpr) * lf.NV + iv[0, a], (qg % lf.bpr) * T + t]
                                    for qg in range(lf.n_agroups)])[:lf.Q]
                acc = acc + wv[0, a] * A
            z_ = fi.contract(g[..., None, :], acc[None, None, None, :], lf.J, lf.sg, lf.sa, lf.D)[..., 0, :]
            vals[:, t] = fi.apply_color(z_, lf.color).reshape(-1, 3)
        sh = envmap.sh_project(env, 3)
        img = W.transfer_radiance(vals, sh[:(order + 1) ** 2],
                                  np.broadcast_to(np.eye(3), (N * N, 3, 3)), order).reshape(N, N, 3)
        errs[order] = rel_rmse(img.astype(np.float32), truth)
        print(f"FIG transfer order {order} on a plane vs reference: {errs[order]:.4f}")
    # order 3 holds the whole world: the two quadratures of the same integral differ by the env map's 5.6°
    # pixels against the 1.9° hemisphere grid; each lower order leaves a band out
    assert errs[3] < 0.01
    assert errs[0] > errs[1] > errs[2] > 3 * errs[3]


# ---------------------------------------------------------------------------
# Blender: real renders against the reference
# ---------------------------------------------------------------------------

def _world_masks():
    """(surface, nearly free) masks (H, W) of pixels whose 3×3 neighbourhood sees one surface (a silhouette
    pixel is a coverage question: mesh against analytic sphere). Nearly free: under 3 % of the cosine-weighted
    hemisphere meets the scene (the reference's per-direction visibility, 256 Fibonacci directions), so the
    group's scalar ambient occlusion can err by at most that there."""
    o, d = ref.camera_rays(parse_camera(CAM), SIZE)
    hit, P, uv, F = ref.intersect("sphere+floor", o, d, N, N)
    sphere = hit & (np.abs(np.linalg.norm(P, axis=1) - ref.SPHERE_RADIUS) < 1e-6)
    occl = np.ones(len(hit))
    occl[hit] = ref.occluded_fraction("sphere+floor", P[hit], F[hit, 2])
    H, Wd = SIZE[1], SIZE[0]
    kind = np.where(sphere, 1, np.where(hit, 2, 0)).reshape(H, Wd)
    same = kind > 0
    pad = np.pad(kind, 1, mode="edge")
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            same &= pad[1 + dy:1 + dy + H, 1 + dx:1 + dx + Wd] == kind
    return same, same & (occl.reshape(H, Wd) < 0.03)


def _render_scene(sample, world_path=None, world_rgb=None, engine="cycles", samples=8, lights=(), tag="w",
                  lamp_shadows=False, max_lights=None, light_kinds=None, world="scene"):
    S = _mod("scene")
    NG = _mod("nodegroups")
    scn = S.reset()
    objs = S.build_scene_objects(scn, "sphere+floor", N, N)
    S.add_camera(scn, parse_camera(CAM))
    for spec in lights:
        S.add_light(scn, ref_parse(spec))
    if world_path is not None:
        S.set_world_env(scn, world_path)
    elif world_rgb is not None:
        import bpy
        w = _mod("compat").new_world("Flat grey")
        bg = next(n for n in w.node_tree.nodes if n.bl_idname == "ShaderNodeBackground")
        bg.inputs["Color"].default_value = (*world_rgb, 1.0)
        bg.inputs["Strength"].default_value = 1.0
        scn.world = w
    mat = NG.build_realtime_material("BTF", sample["fdir"], max(1, len(lights)) if max_lights is None else max_lights,
                                     scn, light_kinds=light_kinds, lamp_shadows=lamp_shadows, world=world)
    S.setup_render(scn, engine, samples, SIZE)
    if engine == "cycles":
        scn.cycles.shading_system = False
        scn.cycles.max_bounces = 0
    for o in objs:
        o.data.materials.clear()
        o.data.materials.append(mat)
    out = sample["tmp"] / f"{tag}_{engine}.exr"
    S.render_to(scn, str(out))
    return read_exr(out)[..., :3], mat, scn


def ref_parse(spec):
    from btf_addon.render.cli import parse_light
    return parse_light(spec)


@pytest.mark.bpy
def test_world_lights_the_group_in_cycles_and_eevee(bpy, ext, sample, tmp_path):
    """A soft HDRI with a sun lamp and a uniform world, Cycles; the soft HDRI in EEVEE. Where the hemisphere is
    free (AO exact) the group must match the reference closely; over the whole surface the error (shadows
    and occlusion approximated, see docs/world-light.md) is printed and bounded far below a black render's."""
    hit, free = _world_masks()
    soft = envmap.synthetic_sky(16, 32, 0.3, (1.0, 0.9, 0.7))
    p = tmp_path / "soft.exr"
    write_exr(p, soft)
    grey = tmp_path / "grey.exr"
    write_exr(grey, np.full((16, 32, 3), 0.5, np.float32))
    cases = [("uniform", dict(world_rgb=(0.5, 0.5, 0.5)), [f"env:{grey}"], "cycles", 0.30),
             ("sun lamp + soft HDRI", dict(world_path=p, lights=("sun:40,0,3.0",)),
              [f"env:{p}", "sun:40,0,3.0"], "cycles", 0.45),
             ("soft HDRI", dict(world_path=p), [f"env:{p}"], "eevee", 0.45)]
    for name, kw, spec, engine, tol_all in cases:
        truth = ref.render(sample["lf"], "sphere+floor", CAM, spec, size=SIZE)
        img, mat, _ = _render_scene(sample, engine=engine, samples=8 if engine == "cycles" else 2,
                                    tag=name.replace(" ", "_"), **kw)
        assert np.all(np.isfinite(img))
        e_free, e_all = rel_rmse(img, truth, free), rel_rmse(img, truth, hit)
        predicted = json.loads(mat["btf_world_data"])["error"]
        print(f"FIG world {name!r} {engine}: free hemisphere {e_free:.4f} ({free.sum()} px), whole surface "
              f"{e_all:.4f}, predicted by the numpy probe {predicted:.4f}; {mat.get('btf_world_notes')}")
        # free pixels: suns exact through the lamp code, the remainder through the transfer, whose truncation
        # error the numpy probe measured when the split was chosen (over normals on the whole sphere, so an
        # upper bound's scale, not the pixels' exact figure); on top: 8 spp × 4 rays = 32 AO rays a pixel,
        # binomial noise √(0.03·0.97/32) = 3 % where 3 % is occluded, ~1 % render noise; EEVEE filters the
        # spatial factors bilinearly on the GPU (2 % in test_nodegroups) and its free pixels carry a base error of
        # their own (docs/world-light.md: 5 % under a uniform world, where the transfer is exact). Measured, soft
        # HDRI: with SH order 2 (probe 8.0 %) Cycles 4.1 %, EEVEE 11.5 %; with order 3 (2.9 %) 2.3 % and 9.3 %
        assert e_free < predicted + (0.05 if engine == "cycles" else 0.075)
        assert e_all < tol_all


@pytest.mark.bpy
def test_sh_band_3_lights_a_sphere_as_the_reference(bpy, ext, sample, tmp_path):
    """The group's band-3 rotation in nodes (Cycles SVM, the Emission output): a lone sphere (every frame, so every
    rotation, and nothing to occlude) under a world of SH bands 0 and 3 only, its split forced to SH order 3 and
    to order 2 (band 3 dropped), against the reference's exact binning of the same map."""
    S, NG = _mod("scene"), _mod("nodegroups")
    d = envmap.pixel_directions(64, 128)
    x, y, z = d[..., 0:1], d[..., 1:2], d[..., 2:3]
    band3 = 0.2 * (2.5 * z ** 3 - 1.5 * z) + 0.15 * (3 * x * x * y - y ** 3) + 0.15 * x * y * z * 6
    env = (0.6 + band3 * np.array([1.0, 0.9, 0.7])).astype(np.float32)
    assert env.min() > 0.05
    p = tmp_path / "band3.exr"
    write_exr(p, env)
    size = (24, 24)
    truth = ref.render(sample["lf"], "sphere", CAM, [f"env:{p}"], size=size)
    o, dd = ref.camera_rays(parse_camera(CAM), size)
    hit = ref.intersect("sphere", o, dd, N, N)[0].reshape(size[1], size[0])
    work = W.reduce_equirect(env, W.WORK_ROWS)
    errs = {}
    for order in (2, 3):
        wl = W.split_world(work, 0, order, math.inf, cones=False)
        scn = S.reset()
        objs = S.build_scene_objects(scn, "sphere", N, N)
        S.add_camera(scn, parse_camera(CAM))
        S.set_world_env(scn, str(p))
        mat = NG.build_realtime_material("BTF", sample["fdir"], 1, scn, light_kinds=[], world=wl)
        S.setup_render(scn, "cycles", 4, size)
        scn.cycles.shading_system = False
        scn.cycles.max_bounces = 0
        for ob in objs:
            ob.data.materials.clear()
            ob.data.materials.append(mat)
        # nothing occludes a lone sphere: no AO (about the bent normal its quotient reads a few % low here,
        # docs/world-light.md), so the figure is the transfer's alone
        next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeGroup").inputs["World AO"].default_value = 0.0
        out = tmp_path / f"band3_{order}.exr"
        S.render_to(scn, str(out))
        img = read_exr(out)[..., :3]
        errs[order] = rel_rmse(img, truth, hit)
    print(f"FIG band-3 world on a lone sphere, Cycles: SH order 2 {errs[2]:.4f}, order 3 {errs[3]:.4f}")
    assert errs[3] < 0.02 and errs[2] > 5 * errs[3]


@pytest.mark.bpy
def test_empty_lamp_slots_change_no_pixel_under_a_world(bpy, ext, sample, tmp_path):
    """The material *Apply* builds has 4 lamp slots of any kind; in a scene lit by its world alone they are all
    off. Their fetches are left out of the shader (the fetch chain skips an off slot: a cost, measured in
    benchmarks/bench_world.py), which must change nothing: the same picture as a group built without slots,
    Emission and Shadowed outputs, pixel for pixel (same seed, same samples)."""
    soft = tmp_path / "soft.exr"
    write_exr(soft, envmap.synthetic_sky(16, 32, 0.002, (60.0, 55.0, 45.0)))
    def group_of(mat):
        g = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeGroup")
        slots = sum(1 for n in all_nodes(g.node_tree) if n.bl_idname == "ShaderNodeGroup" and "lamp slot" in n.node_tree.name)
        return slots, json.loads(mat["btf_world_data"])

    S = _mod("scene")
    got = {}
    for n_slots, kinds in ((4, None), (0, [])):
        # one build each, Shadowed output first, then its Emission output (the Cycles output relinked)
        img, mat, scn = _render_scene(sample, world_path=soft, samples=4, tag=f"slots{n_slots}", lamp_shadows=True,
                                      max_lights=4, light_kinds=kinds)
        slots, data = group_of(mat)
        assert slots == n_slots
        assert data["sun_dirs"], "the world should give the group suns to fetch"
        out = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial" and n.target == "CYCLES")
        grp = out.inputs["Surface"].links[0].from_node
        assert out.inputs["Surface"].links[0].from_socket.name == "Shadowed"
        got[n_slots, True] = img
        mat.node_tree.links.new(grp.outputs["Emission"], out.inputs["Surface"])
        path = sample["tmp"] / f"slots{n_slots}_emission.exr"
        S.render_to(scn, str(path))
        got[n_slots, False] = read_exr(path)[..., :3]
    for shadows in (False, True):
        four, none = got[4, shadows], got[0, shadows]
        assert four.mean() > 0.01
        diff = np.abs(four - none).max()
        print(f"FIG empty lamp slots, shadows {shadows}: max |4 empty slots − none| {diff:.2e} (mean {four.mean():.4f})")
        assert diff <= 1e-5 * max(1.0, float(four.max()))
    assert np.abs(got[4, True] - got[4, False]).max() > 1e-3       # the two outputs differ: both were rendered


@pytest.mark.bpy
def test_sections_render_what_one_flat_tree_renders(bpy, ext, sample, tmp_path, monkeypatch):
    """The real-time group is built in sections (nested groups, ``nodegroups.tree._Tree.section``) so that bpy's
    per-call tree update stays small; Cycles and EEVEE inline them, so the pictures must be those of the same group
    built as one flat tree: Cycles' Shadowed output (lamp toons, world-sun toons, traced sky) and EEVEE's, a sun lamp
    and a small-sun HDRI, pixel for pixel (same seed, same samples)."""
    tree = _mod("nodegroups.tree")
    S = _mod("scene")
    hdri = tmp_path / "sun.exr"
    env = envmap.synthetic_sky(16, 32, 0.01, (60.0, 55.0, 45.0))
    write_exr(hdri, env)
    # one world sun (its toon, deferred after the traced sky) + SH 1: every kind of crossing, and a flat build
    # that stays affordable (its cost grows as the square of its size)
    work = W.reduce_equirect(env.astype(np.float64), W.WORK_ROWS)
    wl = W.split_world(work, 1, 1, W.threshold_for_fraction(work, 0.01))
    got = {}
    for flat in (False, True):
        monkeypatch.setattr(tree, "SECTION_NODES", 0 if flat else tree.SECTION_NODES)
        # one build per tree, rendered by both engines (the material has an output for each)
        img, mat, scn = _render_scene(sample, world_path=hdri, samples=4, lights=("sun:40,0,3.0",),
                                      tag=f"flat{flat}", lamp_shadows=True, world=wl)
        assert json.loads(mat["btf_world_data"])["sun_dirs"]
        g = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeGroup").node_tree
        sections = [n for n in all_nodes(g) if n.bl_idname == "ShaderNodeGroup" and n.node_tree.get("btf_section")]
        assert bool(sections) != flat
        got[flat, "cycles"] = img
        S.setup_render(scn, "eevee", 2, SIZE)
        out = tmp_path / f"flat{flat}_eevee.exr"
        S.render_to(scn, str(out))
        got[flat, "eevee"] = read_exr(out)[..., :3]
    for engine in ("cycles", "eevee"):
        a, b = got[False, engine], got[True, engine]
        assert a.mean() > 0.01
        diff = float(np.abs(a - b).max())
        print(f"FIG sections against one flat tree, {engine}: max |difference| {diff:.2e} (mean {a.mean():.4f})")
        assert diff <= 1e-5 * max(1.0, float(a.max()))


@pytest.mark.bpy
def test_bad_hdri_gets_a_note_and_renders(bpy, ext, sample, tmp_path):
    env = envmap.synthetic_sky(16, 32, 0.3, (1.0, 0.9, 0.7))
    env[2, 3] = np.nan
    env[4, 5] = np.inf
    p = tmp_path / "bad.exr"
    import OpenEXR         # write_exr refuses NaN/Inf (rightly): a broken HDRI as another tool would write it
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                      {c: np.ascontiguousarray(env[..., i]) for i, c in enumerate("RGB")}) as f:
        f.write(str(p))
    img, mat, scn = _render_scene(sample, world_path=p, tag="bad")
    notes = mat["btf_world_notes"]
    assert "NaN" in notes and "infinite" in notes and "'BTF World'" in notes
    hit, _ = _world_masks()
    assert np.all(np.isfinite(img)) and img[hit].mean() > 0.02


@pytest.mark.bpy
def test_world_change_updates_the_group(bpy, ext, sample):
    """The handler (registered by ``lights.register``) recomputes the world data when the world changes."""
    L = _mod("lights")
    WL = _mod("world_light")
    S = _mod("scene")
    NG = _mod("nodegroups")
    L.register()
    try:
        scn = S.reset()
        S.build_scene_objects(scn, "sphere+floor", N, N)
        w = _mod("compat").new_world("Flat")
        bg = next(n for n in w.node_tree.nodes if n.bl_idname == "ShaderNodeBackground")
        bg.inputs["Color"].default_value = (0.2, 0.2, 0.2, 1.0)
        scn.world = w
        mat = NG.build_realtime_material("BTF", sample["fdir"], 1, scn)
        node = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeGroup")
        c0 = node.inputs["SH0"].default_value[0]
        # a uniform radiance L has c00 = L·√(4π)
        assert abs(c0 - 0.2 * math.sqrt(4 * math.pi)) < 1e-5
        bg.inputs["Color"].default_value = (0.6, 0.6, 0.6, 1.0)
        assert WL.stale(mat, scn)
        bpy.context.view_layer.update()
        WL.refresh(scn)         # what the handler runs (in -b mode the depsgraph handler fires on update too)
        assert not WL.stale(mat, scn)
        assert abs(node.inputs["SH0"].default_value[0] - 0.6 * math.sqrt(4 * math.pi)) < 1e-5
    finally:
        L.unregister()


@pytest.mark.bpy
def test_world_data_is_saved_in_the_blend(bpy, ext, sample, tmp_path):
    """The world's values live on the group node, the transfer texture and the bent normals are packed images: a
    saved .blend, opened again (no add-on code runs on load), holds them as applied."""
    S = _mod("scene")
    NG = _mod("nodegroups")
    scn = S.reset()
    S.build_scene_objects(scn, "sphere+floor", N, N)
    soft = envmap.synthetic_sky(16, 32, 0.3, (1.0, 0.9, 0.7))
    write_exr(tmp_path / "soft.exr", soft)
    S.set_world_env(scn, str(tmp_path / "soft.exr"))
    mat = NG.build_realtime_material("BTF", sample["fdir"], 1, scn)
    for o in scn.objects:
        if o.type == "MESH":
            o.data.materials.append(mat)
    node = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeGroup")
    before = {s.name: tuple(s.default_value) for s in node.inputs if s.name.startswith("SH") or (s.name[0] == "W" and "_" in s.name)}
    tex = next(i for i in bpy.data.images if i.name.startswith("BTF transfer"))
    px = np.empty(len(tex.pixels), np.float32)
    tex.pixels.foreach_get(px)
    assert before and tex.packed_file is not None
    bent = next(i for i in bpy.data.images if i.name.startswith("BTF bent normals"))
    bpx = np.empty(len(bent.pixels), np.float32)
    bent.pixels.foreach_get(bpx)
    assert bent.packed_file is not None and tuple(bent.size) == (len(sample["lf"].views), 1)
    path = str(tmp_path / "world.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    mat = bpy.data.materials["BTF"]
    node = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeGroup")
    after = {s.name: tuple(s.default_value) for s in node.inputs if s.name.startswith("SH") or (s.name[0] == "W" and "_" in s.name)}
    assert after.keys() == before.keys()
    for k in before:
        np.testing.assert_allclose(after[k], before[k], rtol=0, atol=0)
    tex = next(i for i in bpy.data.images if i.name.startswith("BTF transfer"))
    px2 = np.empty(len(tex.pixels), np.float32)
    tex.pixels.foreach_get(px2)
    assert tex.packed_file is not None and np.array_equal(px, px2)
    bent = next(i for i in bpy.data.images if i.name.startswith("BTF bent normals"))
    bpx2 = np.empty(len(bent.pixels), np.float32)
    bent.pixels.foreach_get(bpx2)
    # the BTF's bent normals as worldlight computes them, kept bit for bit
    B = W.bent_normals(sample["lf"])
    assert bent.packed_file is not None and np.array_equal(bpx, bpx2)
    np.testing.assert_allclose(bpx2.reshape(-1, 4)[:, :3], B, atol=1e-7)


@pytest.mark.bpy
def test_mapping_rotation_reads_as_cycles_shows_it(bpy, ext, tmp_path):
    """A world rotated by a Mapping node (Z 90°, Point): the map ``world_light`` derives (``write_world_exr``)
    against Cycles' own picture of that world (``bake_world``: a panoramic equirect render, 16 spp)."""
    S = _mod("scene")
    WL = _mod("world_light")
    env = envmap.synthetic_sky(64, 128, 0.01, (20.0, 10.0, 5.0), sun_theta=1.1, sun_phi=0.8)
    write_exr(tmp_path / "spot.exr", env)
    scn = S.reset()
    world = S.set_world_env(scn, str(tmp_path / "spot.exr"))
    del world["btf_env_path"]           # read the nodes, as for any user's world
    nt = world.node_tree
    tex = next(n for n in nt.nodes if n.bl_idname == "ShaderNodeTexEnvironment")
    mp = nt.nodes.new("ShaderNodeMapping")
    tc = nt.nodes.new("ShaderNodeTexCoord")
    mp.inputs["Rotation"].default_value = (0.0, 0.0, math.pi / 2)
    nt.links.new(tc.outputs["Generated"], mp.inputs["Vector"])
    nt.links.new(mp.outputs["Vector"], tex.inputs["Vector"])
    path, notes = WL.write_world_exr(scn, str(tmp_path / "world.exr"), rows=32)
    ours = read_exr(path)[..., :3]
    seen = WL.bake_world(world, rows=32, samples=16)
    y0, y1 = envmap.luminance(ours), envmap.luminance(seen)
    assert np.unravel_index(y0.argmax(), y0.shape) == np.unravel_index(y1.argmax(), y1.shape)
    # both average each 32-row pixel over the 64-row map (the bake: 16 jittered samples of Cycles' bilinear
    # lookup, box filter; ours: exact area overlaps, a Z turn by 90° moves pixels by whole columns): they agree
    # to the bake's sampling noise on the sun patch (3.2 % measured without a rotation)
    assert rel_rmse(ours, seen) < 0.06
    # and unrotated they would disagree: the test sees the rotation
    assert rel_rmse(W.reduce_equirect(env, 32), seen) > 0.3


def _lobe_btf(glossy, sigma_deg=15.0):
    """UBO2003 views and lights, 4² texels, grey: ``cos θ_l · ((1 − glossy) + glossy · 3 exp(−α²/2σ²))``, α the
    angle between the light and the view's mirror direction (cosine included)."""
    from btf_addon import BTF, Sampling
    views, lights = Sampling.ubo2003(), Sampling.ubo2003()
    V, L = views.vectors, lights.vectors
    R = V * np.array([-1.0, -1.0, 1.0])
    alpha = np.arccos(np.clip(R @ L.T, -1, 1))                                  # (NV, NL)
    val = L[None, :, 2] * ((1 - glossy) + glossy * 3 * np.exp(-alpha ** 2 / (2 * math.radians(sigma_deg) ** 2)))
    data = np.broadcast_to(val[:, :, None, None, None], (len(V), len(L), 4, 4, 3)).astype(np.float32)
    return BTF(np.ascontiguousarray(data), views, lights)


def _moment_direction(f, n_th=90, n_ph=360):
    """``∫ f(ω) ω dω`` over the upper hemisphere by a midpoint rule, normalized (independent of the BTF's
    interpolation)."""
    th = (np.arange(n_th) + 0.5) * (math.pi / 2) / n_th
    ph = (np.arange(n_ph) + 0.5) * 2 * math.pi / n_ph
    T, P = np.meshgrid(th, ph, indexing="ij")
    d = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], axis=-1).reshape(-1, 3)
    m = (f(d)[:, None] * d * np.sin(T).reshape(-1, 1)).sum(0)
    return m / np.linalg.norm(m)


def test_bent_normals_are_n_for_a_lambertian_btf_and_follow_a_glossy_lobe(tmp_path):
    """``worldlight.bent_normals``: the direction of the BTF's response-weighted mean light per view, from the
    factor images. A Lambertian BTF gives N; a glossy lobe about the mirror direction R leans towards R, in R's
    plane of incidence, as an independent quadrature of the analytic lobe says (within the UBO2003 lights'
    interpolation)."""
    from btf_addon.compress import encode, load_methods
    load_methods()
    got = {}
    for g in (0.0, 0.5):
        fi.write_factor_images(encode(_lobe_btf(g), "fmf", components=4), tmp_path / f"g{g}")
        lf = fi.load_factor_images(tmp_path / f"g{g}")
        got[g] = (W.bent_normals(lf), lf.views.vectors)
    B0, V = got[0.0]
    ang0 = np.degrees(np.arccos(np.clip(B0[:, 2], -1, 1)))
    print(f"FIG bent normals, Lambertian: max angle to N {ang0.max():.2f}°")
    assert ang0.max() < 2.0
    B, V = got[0.5]
    sig = math.radians(15.0)
    for iv in (0, 20, 50, 70):
        v = V[iv]
        r = v * np.array([-1.0, -1.0, 1.0])
        truth = _moment_direction(lambda d: d[:, 2] * (0.5 + 1.5 * np.exp(-np.arccos(np.clip(d @ r, -1, 1)) ** 2
                                                                        / (2 * sig ** 2))))
        err = math.degrees(math.acos(min(1.0, float(B[iv] @ truth))))
        tilt, tilt_t = (math.degrees(math.acos(float(x[2]))) for x in (B[iv], truth))
        print(f"FIG bent normal, view {np.degrees(math.acos(v[2])):.0f}°: tilt {tilt:.1f}° (quadrature {tilt_t:.1f}°), "
              f"off by {err:.2f}°")
        assert err < 3.0
        if v[2] < 0.999:
            # in R's plane of incidence, on R's side
            assert float(B[iv, :2] @ r[:2]) > 0.9 * np.linalg.norm(B[iv, :2]) * np.linalg.norm(r[:2])
        if v[2] < 0.8:
            assert tilt > 5.0                     # a real lean, not N


def _about(mode, render):
    """``render()`` with the world's visibility of the BTF (the AO node and the traced sky's Diffuse) about
    ``mode``: "normal" (N) or "bent" (the BTF's bent normal, the default)."""
    RT = _mod("nodegroups.realtime")
    old = RT.WORLD_AO_NORMAL, RT.SKY_DIFFUSE_NORMAL
    RT.WORLD_AO_NORMAL = RT.SKY_DIFFUSE_NORMAL = mode
    try:
        return render()
    finally:
        RT.WORLD_AO_NORMAL, RT.SKY_DIFFUSE_NORMAL = old


@pytest.mark.bpy
def test_ao_about_the_bent_normal_occludes_a_glossy_btf_as_the_reference(bpy, ext, sample, tmp_path):
    """A uniform grey world on the glossy leather, sphere on a floor, Cycles: the AO about the BTF's bent normal
    (``WORLD_AO_NORMAL`` "bent", the Emission output) and the traced sky's Diffuse on it (``SKY_DIFFUSE_NORMAL``
    "bent", the Shadowed output) against both on N. The sphere's underside, seen at grazing views, reflects the
    floor (black in the reference: no bounce), and the floor in front of the sphere reflects the sphere; a
    visibility about N keeps half the sky there (a light rim under the sphere). Over the interior pixels the bent
    normal must be nearer the reference, by a clear margin, in both outputs."""
    hit, _ = _world_masks()
    grey = tmp_path / "grey.exr"
    write_exr(grey, np.full((16, 32, 3), 0.5, np.float32))
    truth = ref.render(sample["lf"], "sphere+floor", CAM, [f"env:{grey}"], size=SIZE)
    errs = {}
    for mode in ("normal", "bent"):
        for shadows in (False, True):
            img = _about(mode, lambda: _render_scene(sample, world_rgb=(0.5, 0.5, 0.5), samples=16,
                                                     tag=f"ao_{mode}_{shadows}", lamp_shadows=shadows)[0])
            errs[mode, shadows] = rel_rmse(img, truth, hit)
    for shadows, what in ((False, "Emission (AO)"), (True, "Shadowed (traced Diffuse)")):
        print(f"FIG uniform world, Cycles 16 spp, interior, {what}: about N {errs['normal', shadows]:.4f}, about the "
              f"bent normal {errs['bent', shadows]:.4f}")
        assert errs["bent", shadows] < 0.8 * errs["normal", shadows]


@pytest.mark.bpy
def test_traced_sky_on_the_bent_normal_keeps_the_silhouette(bpy, ext, sample, tmp_path):
    """A soft HDRI (bright sky, dark ground), Cycles' Shadowed output: the traced sky's Diffuse on the bent normal
    against the Diffuse on N, over every surface pixel, silhouette included. Cycles lights the Diffuse only from
    above the surface; at the sphere's upper silhouette the part of B's lobe it cuts looks at the dark ground, so
    dividing by a uniform sky's share there made it 35 % too bright (48²: surface 0.119 on N, 0.133 bent): the
    lune's own SH radiance must be what is taken off (``cut_sky_irradiance``)."""
    o, d = ref.camera_rays(parse_camera(CAM), SIZE)
    surface = ref.intersect("sphere+floor", o, d, N, N)[0].reshape(SIZE[1], SIZE[0])
    interior, _ = _world_masks()
    soft = tmp_path / "soft.exr"
    write_exr(soft, envmap.synthetic_sky(16, 32, 0.3, (1.0, 0.9, 0.7)))
    truth = ref.render(sample["lf"], "sphere+floor", CAM, [f"env:{soft}"], size=SIZE)
    errs = {}
    for mode in ("normal", "bent"):
        img = _about(mode, lambda: _render_scene(sample, world_path=soft, samples=16, tag=f"soft_{mode}",
                                                 lamp_shadows=True)[0])
        errs[mode] = (rel_rmse(img, truth, surface), rel_rmse(img, truth, interior),
                      float(img[surface].mean() / truth[surface].mean()))
    for mode in ("normal", "bent"):
        print(f"FIG soft HDRI, Shadowed, Cycles 16 spp, Diffuse on {mode}: surface {errs[mode][0]:.4f}, interior "
              f"{errs[mode][1]:.4f}, mean / reference {errs[mode][2]:.4f}")
    # measured (32², 16 spp): surface 0.120 → 0.098, interior 0.124 → 0.094; with a uniform sky's share instead of
    # the lune's radiance the surface was 0.119 (the silhouette ate the interior's gain)
    assert errs["bent"][0] < 0.9 * errs["normal"][0] and errs["bent"][1] < errs["normal"][1]
    assert abs(errs["bent"][2] - 1.0) < 0.03
