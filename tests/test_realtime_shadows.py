"""Lamp shadows for the real-time group (issue 21 item 3): each lamp slot as a Diffuse Toon BSDF pointed at the lamp
(``shaders/nodegroups/realtime.py``, ``_Realtime.lamp_bsdf``), so that Cycles traces the lamp's shadow itself.

Real Cycles renders (SVM, direct light only) against the numpy reference (``btf_addon.render.reference``, which
traces shadow rays against the sphere and the floor): the toon path lights an unshadowed plane exactly as the
emission path does, for a sun with a wide disc, point lights with and without a radius, and nothing from a sun
below the horizon; on a sphere on a floor the sun's shadow is where and as dark as the reference says, alone and
with a soft HDRI.
"""
import math

import numpy as np
import pytest

from btf_addon.fileio.imageio import read_exr, write_exr
from btf_addon.render import envmap
from btf_addon.render import reference as ref
from btf_addon.render import worldlight as W
from btf_addon.render.cli import parse_camera, parse_light
from render_helpers import all_nodes, blender_module as _mod, fmf_sample, rel_rmse

N = 8
CAM = "orbit:60,-90,2.4"
SUN = "sun:40,0,3.0"


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    return fmf_sample(tmp_path_factory.mktemp("shadows"), "leather", N)


def _render(sample, scene_kind, camera, lights, size, samples, lamp_shadows=True, world=None, env=None,
            setup=None, tag="r", engine="cycles", texels=N, flat_samples=None):
    """A real Cycles render (SVM, no bounces; or EEVEE) of the real-time material on ``scene_kind``;
    ``setup(light objects)`` edits the lamps before the material is built. With ``flat_samples`` (and
    ``lamp_shadows``) also the emission path of the same group (its Emission output, what ``lamp_shadows=False``
    wires), rendered at that many samples: ``(image, material, emission image)``."""
    S = _mod("scene")
    NG = _mod("nodegroups")
    scn = S.reset()
    objs = S.build_scene_objects(scn, scene_kind, texels, texels)
    S.add_camera(scn, parse_camera(camera))
    lamps = [S.add_light(scn, parse_light(spec)) for spec in lights]
    if setup is not None:
        setup(lamps)
    if env is not None:
        S.set_world_env(scn, env)
    mat = NG.build_realtime_material("BTF", sample["fdir"], max(1, len(lights)), scn, world=world,
                                     lamp_shadows=lamp_shadows)
    def settings(n):
        S.setup_render(scn, engine, n, size)        # (it turns OSL on)
        scn.cycles.shading_system = False
        scn.cycles.max_bounces = 0

    settings(samples)
    for o in objs:
        o.data.materials.clear()
        o.data.materials.append(mat)
    out = sample["tmp"] / f"{tag}.exr"
    S.render_to(scn, str(out))
    if flat_samples is None:
        return read_exr(out)[..., :3], mat
    target = "CYCLES" if engine == "cycles" else "EEVEE"
    mo = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial" and n.target == target)
    link = mo.inputs["Surface"].links[0]
    assert link.from_socket.name == ("Shadowed" if engine == "cycles" else "EEVEE Shadowed")
    mat.node_tree.links.new(link.from_node.outputs["Emission"], mo.inputs["Surface"])
    settings(flat_samples)
    flat = sample["tmp"] / f"{tag}_flat.exr"
    S.render_to(scn, str(flat))
    return read_exr(out)[..., :3], mat, read_exr(flat)[..., :3]


def _plane_interior(size):
    o, d = ref.camera_rays(parse_camera("top-ortho"), size)
    hit, _, uv, _ = ref.intersect("plane", o, d, N, N)
    return (hit & np.all((uv > 0.01) & (uv < 0.99), axis=1)).reshape(size[1], size[0])


@pytest.mark.bpy
def test_lamp_toons_light_a_plane_as_the_emission_path(bpy, ext, sample):
    """The toon formula (colour = BTF · 2 (1 − cos a), Cycles' toon = 1 / (2π (1 − cos a)) inside the cone) on an
    unshadowed plane, one lamp at a time, against the emission path of the same group: a sun, a sun with an 8° disc
    (the ``radius`` driver must widen the cone to 4° + margin, or only (0.5/4)² of the disc would count), a point
    light, a point light of radius 0.1 m, and a sun below the horizon (nothing may leak)."""
    size = (N, N)
    inside = _plane_interior(size)

    def widen(lamps):
        lamps[0].data.angle = math.radians(8.0)

    def soft(lamps):
        lamps[0].data.shadow_soft_size = 0.1

    # (name, light, setup, samples): a lamp with an extent is sampled over its disc, and Cycles weights those
    # samples against its toon's own (multiple importance sampling): noise, where a delta lamp has none
    cases = [("sun", "sun:50,30,2", None, 2), ("point", "point:0.3,0.2,1,60", None, 2),
             ("sun 8° disc", "sun:50,30,2", widen, 64), ("point r 0.1 m", "point:0.3,0.2,1,60", soft, 64)]
    for name, spec, setup, spp in cases:
        img, mat = _render(sample, "plane", "top-ortho", [spec], size, spp, setup=setup, tag=name.replace(" ", "_"))
        assert not mat.cycles.use_bump_map_correction
        # the emission path of the same group (noise-free, held to the reference in tests/test_nodegroups.py), at
        # 2 spp: for the delta lamps the same pixel-filter positions as the toon render
        flat, _ = _render(sample, "plane", "top-ortho", [spec], size, 2, setup=setup, lamp_shadows=False, tag="flat")
        e = rel_rmse(img, flat, inside)
        bias = float(img[inside].mean() / flat[inside].mean()) - 1.0
        print(f"FIG toon plane {name} ({spp} spp): vs the emission path {e:.2e}, mean {bias:+.2e}")
        if spp == 2:
            # delta lamps, no noise: the same BTF value through Cycles' float32 1/(2π one_minus_cos a) against our
            # polynomial 2 (1 − cos a) (≤ 5e-7) and the float32 node math: measured 3e-5 of the value
            assert e < 1e-3
        else:
            # measured per-pixel noise at 64 spp: ≤ 2.4 % (sun, 8° disc in a 4.5° cone), so 4 % on the RMSE; the mean
            # of 36 px × 64 samples within 1.5 %, which also bounds the sphere light's ∫L dω = E (1 + (r/d)²/4 + …)
            # (< 0.3 % at d ≥ 1 m). Without the radius driver the cone would hold (0.5°/4°)² of the disc.
            assert e < 0.04 and abs(bias) < 0.015

    def below_horizon(lamps):
        # the spec parser refuses θ > 90°: turn the sun to shine from 10° below the plane
        from mathutils import Vector
        th = math.radians(100.0)
        lamps[0].rotation_mode = "QUATERNION"
        lamps[0].rotation_quaternion = Vector((math.sin(th), 0.0, math.cos(th))).to_track_quat("Z", "Y")

    below, _ = _render(sample, "plane", "top-ortho", ["sun:80,0,2"], size, 2, setup=below_horizon, tag="below")
    assert float(below.max()) == 0.0


def _floor_masks(size):
    """(surface, floor in the sun's shadow with its 3×3 neighbourhood, floor lit by the sun with its 3×3
    neighbourhood) pixel masks of the sphere+floor scene under ``SUN``: the reference's own geometry."""
    o, d = ref.camera_rays(parse_camera(CAM), size)
    hit, P, uv, F = ref.intersect("sphere+floor", o, d, N, N)
    floor = hit & (np.abs(P[:, 2] - ref.FLOOR_Z) < 1e-9)
    L = parse_light(SUN)
    th, ph = math.radians(L["theta"]), math.radians(L["phi"])
    w = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
    shade = ref.scene_occluded("sphere+floor", P, np.broadcast_to(w, P.shape), np.full(len(P), np.inf))
    H, Wd = size[1], size[0]

    def core(m):
        m = m.reshape(H, Wd)
        out = m.copy()
        pad = np.pad(m, 1, constant_values=False)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                out &= pad[1 + dy:1 + dy + H, 1 + dx:1 + dx + Wd]
        return out

    return hit.reshape(H, Wd), core(floor & shade), core(floor & ~shade)


@pytest.mark.bpy
def test_a_sun_lamp_casts_the_reference_shadow(bpy, ext, sample):
    """Sphere on a floor under a sun lamp alone: the toon path against the reference over the whole surface, and
    the floor in the sphere's shadow black (the reference: exactly 0) where the emission path lights it."""
    size = (24, 24)
    hit, shadow, lit = _floor_masks(size)
    assert shadow.sum() >= 4 and lit.sum() >= 20
    truth = ref.render(sample["lf"], "sphere+floor", CAM, [SUN], size=size)
    img, _, flat = _render(sample, "sphere+floor", CAM, [SUN], size, 4, tag="sun_shadow", flat_samples=1)
    e, e_flat = rel_rmse(img, truth, hit), rel_rmse(flat, truth, hit)
    ratio = img[shadow].mean() / img[lit].mean()
    print(f"FIG sun lamp shadow, Cycles {size[0]}²: surface {e:.4f} (emission path {e_flat:.4f}); shadowed floor / "
          f"lit floor {ratio:.4f} (emission path {flat[shadow].mean() / flat[lit].mean():.3f}, reference 0)")
    assert float(truth[shadow].max()) == 0.0
    # the shadowed floor: Cycles' shadow ray is blocked, the toon adds nothing (no world, no bounce)
    assert ratio < 1e-3
    assert flat[shadow].mean() / flat[lit].mean() > 0.3        # the emission path shows no shadow there
    # whole surface: the node math (0.5 %) plus pixels where the 96 × 48 mesh sphere's silhouette and shadow
    # edge differ from the analytic sphere's (a pixel-centre ray hits one surface in the reference and the
    # other in Cycles: measured 1.95 % at 32², 16 spp; here at 24² a larger share of pixels are edge pixels)
    assert e < 0.05
    assert e_flat > 0.3


@pytest.mark.bpy
def test_eevee_sees_the_sun_lamp_shadow(bpy, ext, sample):
    """EEVEE's output with lamp shadows (``eevee_visibility``: Shader to RGB of a Diffuse facing the lamp, EEVEE's
    shadow maps): the same scene as above, against the same reference."""
    size = (24, 24)
    hit, shadow, lit = _floor_masks(size)
    truth = ref.render(sample["lf"], "sphere+floor", CAM, [SUN], size=size)
    img, mat = _render(sample, "sphere+floor", CAM, [SUN], size, 2, engine="eevee", tag="sun_eevee")
    out = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial" and n.target == "EEVEE")
    assert out.inputs["Surface"].links[0].from_socket.name == "EEVEE Shadowed"
    e = rel_rmse(img, truth, hit)
    ratio = img[shadow].mean() / img[lit].mean()
    print(f"FIG sun lamp shadow, EEVEE {size[0]}²: surface {e:.4f}; shadowed floor / lit floor {ratio:.4f} (reference 0)")
    assert np.all(np.isfinite(img))
    # EEVEE's shadow map is filtered (its soft edge spans a pixel or two at 24²) and its own base error on this
    # scene is 2 % where nothing is shadowed (docs/world-light.md): measured 3.9 % over the surface at 32²
    assert ratio < 0.05
    assert e < 0.10


@pytest.mark.bpy
def test_sun_lamp_and_soft_hdri_shadow(bpy, ext, sample, tmp_path):
    """A sun lamp plus a soft HDRI (the issue's cast-shadow case; SH order 2 remainder, AO occluded): the shadowed
    floor is as much darker than the lit floor as the reference says (the emission path: 0.96 against the
    reference's 0.63, measured), and the whole surface is near the reference (emission path: 0.20)."""
    size = (24, 24)
    p, env = _soft_sky(tmp_path)
    # the split the error probe picks for this sky (docs/world-light.md: 0 suns + SH 2), without the probe's cost
    wl = W.split_world(W.reduce_equirect(env.astype(np.float64), W.WORK_ROWS), 0, 2, math.inf)
    hit, shadow, lit = _floor_masks(size)
    truth = ref.render(sample["lf"], "sphere+floor", CAM, [f"env:{p}", SUN], size=size)
    img, _ = _render(sample, "sphere+floor", CAM, [SUN], size, 8, world=wl, env=p, tag="sun_sky")
    e = rel_rmse(img, truth, hit)
    r_ref = truth[shadow].mean() / truth[lit].mean()
    r_img = img[shadow].mean() / img[lit].mean()
    print(f"FIG sun lamp + soft HDRI, Cycles {size[0]}²: surface {e:.4f}; shadowed / lit floor {r_img:.3f}, "
          f"reference {r_ref:.3f} ({shadow.sum()} / {lit.sum()} px)")
    # the shadowed floor is lit by the sky alone, which the group occludes by scalar AO (4 rays × 8 spp per
    # pixel: binomial noise √(p(1−p)/32) ≤ 9 % of the sky term per pixel, averaged over the core's pixels) and
    # whose SH-2 truncation the probe measured at 7.6 %: the ratio within 0.1 of the reference's
    assert r_ref < 0.8 and abs(r_img - r_ref) < 0.1
    # the sky's scalar occlusion stays (docs/world-light.md: soft HDRI alone 14 % over the surface at 48²)
    assert e < 0.15


# an HDRI with a small bright sun (≈ 1.8° e-folding radius, 55 % of the floor's irradiance): world-sun shadows
SUN_SKY = dict(h=64, w=128, sun_width=0.0005, sun_rgb=(600.0, 550.0, 450.0))


def _sun_sky(tmp_path):
    env = envmap.synthetic_sky(SUN_SKY["h"], SUN_SKY["w"], SUN_SKY["sun_width"], SUN_SKY["sun_rgb"])
    p = tmp_path / "sun_sky.exr"
    write_exr(p, env)
    # one sun of the excess above the brightest 0.2 % of the sphere, SH order 1 for the rest (no probe: its cost)
    work = W.reduce_equirect(env.astype(np.float64), W.WORK_ROWS)
    return p, W.split_world(work, 1, 1, W.threshold_for_fraction(work, 0.002))


def test_sun_cone_holds_the_sun_and_integrates_the_map():
    """``worldlight.sun_cones`` on a uniform map (radiance 0.5) with a bright 3 × 3-pixel patch: the cone holds
    every excess pixel to its far corner, and Q is the analytic ``0.5 · 2π (1 − cos a)`` plus the patch's energy
    (pixels cut by the cone's edge integrated by sub-pixels); the cone data survive to_dict / from_dict."""
    h, w = W.WORK_ROWS, 2 * W.WORK_ROWS
    env = np.full((h, w, 3), 0.5)
    env[40:43, 70:73] = (80.0, 60.0, 40.0)
    wl = W.split_world(env, 1, 0, 10.0)
    a = float(wl.sun_cone[0])
    dom = envmap.pixel_solid_angles(h, w)
    patch = ((env[40:43, 70:73] - 0.5) * dom[40:43, 70:73, None]).sum(axis=(0, 1))
    want = 0.5 * 2 * math.pi * (1 - math.cos(a)) + patch
    assert np.allclose(wl.sun_q[0], want, rtol=5e-3)
    # the excess (Y > 10) is the patch above 10, all of it in the sun's P and inside the cone
    d = envmap.pixel_directions(h, w)[40:43, 70:73].reshape(-1, 3)
    assert float(np.degrees(np.arccos(np.clip(d @ wl.sun_dirs[0], -1, 1)).max())) < math.degrees(a) - 0.5
    assert np.all(wl.sun_rgb[0] <= wl.sun_q[0])
    assert np.allclose(wl.sun_ring[0], 0.5)
    back = W.WorldLight.from_dict(wl.to_dict())
    assert np.allclose(back.sun_cone, wl.sun_cone) and np.allclose(back.sun_q, wl.sun_q)


@pytest.mark.bpy
def test_world_sun_toon_lights_a_plane_as_the_emission_path(bpy, ext, sample, tmp_path):
    """A plane under the HDRI with a small bright sun, nothing occluding: the Shadowed output (the world sun as a
    toon whose colour is scaled by P/Q, Cycles sampling the world inside its cone) against the emission path of the
    same group at the same samples, within the noise of Cycles' world sampling."""
    p, wl = _sun_sky(tmp_path)
    assert wl.n_suns == 1 and 0.5 < float(wl.sun_rgb[0] @ (1, 1, 1)) / float(wl.sun_q[0] @ (1, 1, 1)) <= 1.0
    size = (N, N)
    inside = _plane_interior(size)
    img, mat, flat = _render(sample, "plane", "top-ortho", [], size, 64, world=wl, env=p, tag="wsun_plane",
                             flat_samples=64)
    e = rel_rmse(img, flat, inside)
    bias = float(img[inside].mean() / flat[inside].mean()) - 1.0
    print(f"FIG world-sun toon plane (64 spp): vs the emission path {e:.4f}, mean {bias:+.4f}")
    # measured 1.3 % per pixel and +0.04 % on the mean at 64 spp (4.8 % at 16 spp: noise, falling as 1/√spp)
    assert e < 0.04 and abs(bias) < 0.015


def _sun_floor_masks(wl, size):
    """(surface, floor in the shadow of the world's sun 0, floor it lights), each floor mask with its 3×3
    neighbourhood, of the sphere+floor scene: the reference's own geometry."""
    o, d = ref.camera_rays(parse_camera(CAM), size)
    hit, P, uv, F = ref.intersect("sphere+floor", o, d, N, N)
    floor = hit & (np.abs(P[:, 2] - ref.FLOOR_Z) < 1e-9)
    shade = ref.scene_occluded("sphere+floor", P, np.broadcast_to(wl.sun_dirs[0], P.shape), np.full(len(P), np.inf))

    def core(m):
        m = m.reshape(size[1], size[0])
        out = m.copy()
        pad = np.pad(m, 1, constant_values=False)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                out &= pad[1 + dy:1 + dy + size[1], 1 + dx:1 + dx + size[0]]
        return out

    return hit.reshape(size[1], size[0]), core(floor & shade), core(floor & ~shade)


@pytest.mark.bpy
def test_world_sun_casts_the_reference_shadow(bpy, ext, sample, tmp_path):
    """Sphere on a floor under the HDRI with a small bright sun alone (no lamp): the floor in the sphere's shadow of
    the sun is as much darker than the lit floor as the reference (which traces shadow rays to the map's bright
    pixels) says, where the emission path shows next to no shadow; the whole surface near the reference."""
    p, wl = _sun_sky(tmp_path)
    size = (32, 32)
    hit, shadow, lit = _sun_floor_masks(wl, size)
    assert shadow.sum() >= 20 and lit.sum() >= 50
    truth = ref.render(sample["lf"], "sphere+floor", CAM, [f"env:{p}"], size=size)
    img, _, flat = _render(sample, "sphere+floor", CAM, [], size, 16, world=wl, env=p, tag="wsun_sphere",
                           flat_samples=16)
    e, e_flat = rel_rmse(img, truth, hit), rel_rmse(flat, truth, hit)
    r_ref, r_img = truth[shadow].mean() / truth[lit].mean(), img[shadow].mean() / img[lit].mean()
    r_flat = flat[shadow].mean() / flat[lit].mean()
    print(f"FIG world-sun shadow, Cycles {size[0]}²: surface {e:.4f} (emission path {e_flat:.4f}); shadowed / lit "
          f"floor {r_img:.3f}, reference {r_ref:.3f}, emission path {r_flat:.3f} ({shadow.sum()} / {lit.sum()} px)")
    # measured: 0.247 against the reference's 0.216 (the sky in the shadow is occluded by scalar AO, 4 rays × 16 spp),
    # the emission path 0.571; surface 0.093 (emission path 0.249)
    assert r_ref < 0.4 and abs(r_img - r_ref) < 0.08 and r_flat > 0.45
    assert e < 0.15 and e_flat > 0.2


@pytest.mark.bpy
def test_eevee_sees_the_world_sun_shadow(bpy, ext, sample, tmp_path):
    """EEVEE's "EEVEE Shadowed" output under the same HDRI: EEVEE turns the world's excess above World › Sun
    Threshold (default 10; this sun peaks at 600) into a shadowed sun of its own, and the group reads each world
    sun's visibility through Shader to RGB (``eevee_visibility``). Against the reference and EEVEE's emission path."""
    p, wl = _sun_sky(tmp_path)
    size = (32, 32)
    hit, shadow, lit = _sun_floor_masks(wl, size)
    truth = ref.render(sample["lf"], "sphere+floor", CAM, [f"env:{p}"], size=size)
    img, _, flat = _render(sample, "sphere+floor", CAM, [], size, 4, world=wl, env=p, engine="eevee", tag="wsun_eevee",
                           flat_samples=4)
    e, e_flat = rel_rmse(img, truth, hit), rel_rmse(flat, truth, hit)
    r_ref, r_img = truth[shadow].mean() / truth[lit].mean(), img[shadow].mean() / img[lit].mean()
    r_flat = flat[shadow].mean() / flat[lit].mean()
    lit_ratio = float(img[lit].mean() / truth[lit].mean())
    print(f"FIG world-sun shadow, EEVEE {size[0]}²: surface {e:.4f} (emission path {e_flat:.4f}); shadowed / lit "
          f"floor {r_img:.3f}, reference {r_ref:.3f}, emission path {r_flat:.3f}; lit floor / reference {lit_ratio:.3f}")
    assert np.all(np.isfinite(img))
    # measured: surface 0.142 (emission path 0.302), ratio 0.385 (reference 0.216, emission path 0.634): the sun's
    # shadow is there; what stays is the sky's occlusion by EEVEE's horizon scan in the shadow (1.7× the reference
    # there) and the lit floor 7 % dark (EEVEE's probe irradiance is not the group's SH estimate of it)
    assert r_img < 0.5 and r_flat > 0.55
    assert e < 0.2 and e_flat > 0.25
    assert 0.85 < lit_ratio < 1.1


def test_sun_share_is_the_suns_part_of_the_irradiance_facing_them():
    """``WorldLight.sun_share`` (what gates EEVEE's world-sun visibility): a sun of irradiance 2 at the zenith over a
    uniform sky of radiance 0.5 (SH order 0) gives 2 / (2 + 0.5 π) facing the sun; no suns, 0."""
    sh = np.zeros((1, 3))
    sh[0] = 0.5 * math.sqrt(4 * math.pi)         # ∫ L Y00 dω for L = 0.5, Y00 = 1 / √(4π)
    wl = W.WorldLight(np.array([[0.0, 0.0, 1.0]]), np.full((1, 3), 2.0), sh)
    assert abs(wl.sun_share() - 2.0 / (2.0 + 0.5 * math.pi)) < 1e-6
    assert W.WorldLight(np.zeros((0, 3)), np.zeros((0, 3)), sh).sun_share() == 0.0


def _soft_sky(tmp_path):
    """(path, map): the soft sky of the world-light tests (16 × 32, no sun) written as an HDRI."""
    env = envmap.synthetic_sky(16, 32, 0.3, (1.0, 0.9, 0.7))
    p = tmp_path / "soft.exr"
    write_exr(p, env)
    return p, env


def _sky_occlusion(size):
    """(surface, floor, cosine-weighted occluded fraction of each pixel's hemisphere) of the sphere+floor scene:
    the reference's geometry, 256 directions."""
    o, d = ref.camera_rays(parse_camera(CAM), size)
    hit, P, uv, F = ref.intersect("sphere+floor", o, d, N, N)
    floor = hit & (np.abs(P[:, 2] - ref.FLOOR_Z) < 1e-9)
    occl = np.zeros(len(hit))
    occl[hit] = ref.occluded_fraction("sphere+floor", P[hit], F[hit, 2])
    shape = (size[1], size[0])
    return hit.reshape(shape), floor.reshape(shape), occl.reshape(shape)


@pytest.mark.bpy
def test_traced_sky_darkens_the_contact_ring_as_the_reference(bpy, ext, sample, tmp_path):
    """A sphere on a floor under a soft HDRI (SH 2, no sun, no lamp): Cycles' Shadowed output occludes the SH part by
    a Diffuse BSDF traced under the world (``SKY_VISIBILITY`` "split", ``_Realtime.sky_split``). The floor's ring
    near the contact (15–60 % of its cosine-weighted hemisphere hidden by the sphere) is as much darker than the open
    floor as the reference says, nearer to it than the scalar AO factor ("ao"), and the surface error is lower."""
    RT = _mod("nodegroups.realtime")
    assert RT.SKY_VISIBILITY == "split"
    size = (24, 24)
    p, env = _soft_sky(tmp_path)
    wl = W.split_world(W.reduce_equirect(env.astype(np.float64), W.WORK_ROWS), 0, 2, math.inf)
    hit, floor, occl = _sky_occlusion(size)
    ring, open_ = floor & (occl > 0.15) & (occl < 0.6), floor & (occl < 0.05)
    assert ring.sum() >= 10 and open_.sum() >= 15
    truth = ref.render(sample["lf"], "sphere+floor", CAM, [f"env:{p}"], size=size)
    img, _ = _render(sample, "sphere+floor", CAM, [], size, 16, world=wl, env=p, tag="sky_traced")
    try:
        RT.SKY_VISIBILITY = "ao"
        ao, _ = _render(sample, "sphere+floor", CAM, [], size, 16, world=wl, env=p, tag="sky_ao")
    finally:
        RT.SKY_VISIBILITY = "split"
    r_ref, r_img, r_ao = (float(x[ring].mean() / x[open_].mean()) for x in (truth, img, ao))
    e, e_ao = rel_rmse(img, truth, hit), rel_rmse(ao, truth, hit)
    print(f"FIG traced sky, soft HDRI, Cycles {size[0]}² 16 spp: contact ring / open floor {r_img:.3f}, reference "
          f"{r_ref:.3f}, AO {r_ao:.3f} ({ring.sum()} / {open_.sum()} px); surface {e:.4f}, AO {e_ao:.4f}")
    assert r_ref < 0.9 and abs(r_img - r_ref) < 0.06 and abs(r_img - r_ref) < abs(r_ao - r_ref)
    assert e < e_ao


@pytest.mark.bpy
def test_traced_sky_lights_an_open_plane_as_the_emission_path(bpy, ext, sample, tmp_path):
    """A plane under a sun lamp and a soft HDRI, nothing occluding: the Shadowed output (the traced sky's Diffuse,
    which Cycles lights by the world and the lamp, and the lamp's toon lowered by what the Diffuse takes from the
    lamp) equals the emission path within noise: the lamp is not counted twice and no colour is clamped."""
    assert _mod("nodegroups.realtime").SKY_VISIBILITY == "split"
    size = (N, N)
    inside = _plane_interior(size)
    p, env = _soft_sky(tmp_path)
    wl = W.split_world(W.reduce_equirect(env.astype(np.float64), W.WORK_ROWS), 0, 2, math.inf)
    img, mat, flat = _render(sample, "plane", "orbit:40,30,2.2", [SUN], size, 64, world=wl, env=p, tag="sky_plane",
                             flat_samples=64)
    grp = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeGroup")
    assert any(n.bl_idname == "ShaderNodeBsdfDiffuse" for n in all_nodes(grp.node_tree))
    inside = flat.max(axis=2) > 0
    e = rel_rmse(img, flat, inside)
    bias = float(img[inside].mean() / flat[inside].mean()) - 1.0
    print(f"FIG traced sky plane, sun lamp + soft HDRI (64 spp): vs the emission path {e:.4f}, mean {bias:+.4f}")
    # measured (8², 64 spp): 0.3 % per pixel, mean −0.03 %; with the lamp counted twice the mean was +50 %
    assert e < 0.03 and abs(bias) < 0.01


@pytest.mark.bpy
def test_traced_sky_stays_bounded_where_the_factors_reconstruct_a_negative_value(bpy, ext, tmp_path):
    """An FMF-8 of the leather (32²) reconstructs some values below 0 (2 % of them in blue, down to −1.5): at the
    pair view (60°, 162°), light (75°, 330°) 13 % of the texels. Under that sun lamp, a second one and a soft HDRI
    the traced sky's Diffuse took ``C' = min(C, v/cos)`` < 0 there, and the other lamp's toon, lowered by
    ``C'·cos``, was raised instead (sphere on a floor, 96², 64 spp: blue fireflies 400× the pixel, rel. RMSE 1.66).
    The Shadowed output of an open plane must stay at the emission path's level."""
    s32 = fmf_sample(tmp_path / "fmf8", "leather", 32, components=8)
    from btf_addon.compress import encode
    dec = np.asarray(encode(s32["btf"], "fmf", components=8).decode_all())
    assert (dec[46, 79] < 0).any(axis=-1).mean() > 0.05         # the premise: negative values at this pair
    size = (16, 16)
    p, env = _soft_sky(tmp_path)
    wl = W.split_world(W.reduce_equirect(env.astype(np.float64), W.WORK_ROWS), 0, 2, math.inf)
    cam, suns = "orbit:60,162,2.2", ["sun:75,330,3.0", "sun:30,90,2.0"]
    img, _, flat = _render(s32, "plane", cam, suns, size, 64, world=wl, env=p, tag="neg_plane", texels=32,
                           flat_samples=64)
    inside = flat.max(axis=2) > 0
    e = rel_rmse(img, np.maximum(flat, 0.0), inside)
    ratio = float(img[inside].max() / flat[inside].max())
    print(f"FIG traced sky plane, FMF-8 with negative values (64 spp): vs the emission path {e:.4f}, "
          f"max / emission max {ratio:.3f}")
    # measured: 0.023 and 0.98 (before the fix 0.090: the Diffuse's negative weight clamped to 0 by Cycles and the
    # other lamp's toon raised)
    assert ratio < 1.3 and e < 0.04
