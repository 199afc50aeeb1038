"""The numpy reference renderer and the environment-map tools, against analytic truth."""
import math

import numpy as np
import pytest

from btf_addon import BTF, BTFError, Sampling
from btf_addon.compress import encode, load_methods
from btf_addon.fileio.imageio import write_exr
from btf_addon.render import envmap, reference
from btf_addon.render import factor_images as fi

load_methods()
INV_PI = 1 / math.pi


def lambert_btf(n=4, phi_gain=0.0, albedo=None):
    """One view (the normal), UBO2003 lights; value = albedo · cos θ_l · (1 + phi_gain · sin φ_l)."""
    views = Sampling.from_degrees([0], [0], name="normal")
    # UBO2003 plus a 90° ring (value 0): the interpolated cosine then follows cos θ to the horizon
    rings = [(0, 1), (15, 6), (30, 12), (45, 18), (60, 20), (75, 24), (90, 24)]
    th = [t for t, k in rings for _ in range(k)]
    ph = [360.0 * i / k if k > 1 else 0.0 for t, k in rings for i in range(k)]
    lights = Sampling.from_degrees(th, ph, name="ubo2003+90")
    L = lights.vectors
    th, ph = lights.theta, lights.phi
    ang = (np.cos(th) * (1 + phi_gain * np.sin(ph))).astype(np.float32)
    alb = np.ones((n, n, 3), np.float32) if albedo is None else albedo.astype(np.float32)
    data = ang[None, :, None, None, None] * alb[None, None]
    return BTF(np.ascontiguousarray(data), views, lights)


_INTEGRALS = {}


def interpolated_hemisphere_integral(b, n_theta=120, n_phi=480):
    """(1/π) ∫ BTF_interp(view = normal, l) dω for a texel of ``b``, by a fine midpoint rule (the lights
    interpolated as ``BTF.decode`` does: for a cosine-included BTF, ``interp_weights(…, cosine=True)``)."""
    key = (b.lights.name, float(np.asarray(b.abrdf(0, 0)).sum()), bool(b.cosine_included))
    if key not in _INTEGRALS:
        _INTEGRALS[key] = _hemisphere_integral(b, n_theta, n_phi)
    return _INTEGRALS[key]


def _hemisphere_integral(b, n_theta, n_phi):
    th = (np.arange(n_theta) + 0.5) / n_theta * (math.pi / 2)
    ph = (np.arange(n_phi) + 0.5) / n_phi * 2 * math.pi
    T, P = np.meshgrid(th, ph, indexing="ij")
    d = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    idx, w = b.lights.interp_weights(d, cosine=bool(b.cosine_included))
    vals = (b.abrdf(0, 0)[0, :, 0][idx] * w).sum(1)
    dom = (np.sin(T) * (math.pi / 2 / n_theta) * (2 * math.pi / n_phi)).ravel()
    return float((vals * dom).sum() / math.pi)


def textured_btf(h=8, w=8):
    th = [0] + [30] * 6 + [60] * 8
    ph = [0] + list(range(0, 360, 60)) + list(range(0, 360, 45))
    s = Sampling.from_degrees(th, ph)
    rng = np.random.default_rng(3)
    base = rng.uniform(0.1, 0.9, (h, w, 3))
    V, L = s.vectors, s.vectors
    data = np.zeros((len(V), len(L), h, w, 3), np.float32)
    for i in range(len(V)):
        for j in range(len(L)):
            data[i, j] = base * L[j, 2] * (1 + 0.2 * V[i, 0]) + 0.1 * max(0, V[i] @ [-L[j, 0], -L[j, 1], L[j, 2]]) ** 4
    return BTF(data, s, s)


# ---------------------------------------------------------------------------
# units and the top-ortho plane
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("il", [0, 5, 11])
def test_top_ortho_sun_reproduces_measured_image(il):
    """Under a sun from a measured direction the plane renders slice(view 0, that light) · S/π."""
    b = textured_btf()
    th, ph = np.degrees(b.lights.theta[il]), np.degrees(b.lights.phi[il])
    img = reference.render(b, "plane", "top-ortho", [f"sun:{th},{ph},2.5"], size=(8, 8))
    want = b.slice(b.views.vectors[0], b.lights.vectors[il]) * 2.5 * INV_PI
    assert np.allclose(img, want, rtol=1e-5, atol=1e-7)
    assert np.allclose(want, b.image(0, il) * 2.5 * INV_PI, rtol=1e-6)


def test_compressed_and_factor_images_render_the_same(tmp_path):
    b = textured_btf()
    comp = encode(b, "fmf", components=6)
    fi.write_factor_images(comp, tmp_path / "f")
    lf = fi.load_factor_images(tmp_path / "f")
    spec = ["sun:30,60"]
    a = reference.render(comp, "plane", "top-ortho", spec, size=(8, 8))
    c = reference.render(lf, "plane", "top-ortho", spec, size=(8, 8))
    want = comp.decode_image(0, 2) * INV_PI      # light 2 is (30°, 60°)
    assert np.allclose(a, want, rtol=1e-5, atol=1e-7)
    assert np.allclose(c, want, rtol=2e-3, atol=1e-6)


def test_lambertian_sun_and_point_units():
    b = lambert_btf()
    img = reference.render(b, "plane", "top-ortho", ["sun:60,18"], size=(4, 4))
    # cos 60° lies on a measured ring: exact
    assert np.allclose(img, 0.5 * INV_PI, rtol=1e-6)
    # a 100 W point light 1 m above the centre: E = P/(4π d²) · cos, radiance E/π
    n = 16
    img = reference.render(b, "plane", "top-ortho", ["point:0,0,1,100"], size=(n, n))
    c = (np.arange(n) + 0.5) / n - 0.5
    X, Y = np.meshgrid(c, -c)
    d2 = X ** 2 + Y ** 2 + 1
    E = 100 / (4 * math.pi * d2)
    # the BTF's own (barycentric) value towards the light, from BTF.slice
    val = np.array([[b.slice([0, 0, 1], [-X[i, j], -Y[i, j], 1])[0, 0, 0] for j in range(n)] for i in range(n)])
    assert np.allclose(img[..., 0], E * val * INV_PI, rtol=1e-5)
    # and that is the Lambertian cosine to within the interpolation error (≤ 2%)
    assert np.allclose(img[..., 0], E / np.sqrt(d2) * INV_PI, rtol=0.02)


def test_cosine_not_included_is_applied():
    b = lambert_btf()
    flat = BTF(np.ones_like(b.data), b.views, b.lights, cosine_included=False)
    a = reference.render(flat, "plane", "top-ortho", ["sun:45,0"], size=(4, 4))
    assert np.allclose(a, math.cos(math.radians(45)) * INV_PI, rtol=1e-6)


def test_spot_and_area_lights():
    b = lambert_btf()
    # spot straight above, aimed down: inside the cone = a point light; outside = 0
    s = reference.render(b, "plane", "top-ortho", ["spot:0,0,1,100,20,0"], size=(16, 16))
    p = reference.render(b, "plane", "top-ortho", ["point:0,0,1,100"], size=(16, 16))
    assert np.allclose(s[7:9, 7:9], p[7:9, 7:9])
    assert np.all(s[0, 0] == 0)           # corner: 35° off the axis, cone half-angle 10°
    # a small area light ≈ a point light of the same power (its radiance P/(πA), cosine-weighted, integrates to E ≈ P/(π d²)·...)
    a = reference.render(b, "plane", "top-ortho", ["area:0,0,2,100,0.05"], size=(4, 4))
    # a Lambertian emitter of power P seen along its normal: E = (P/π)/d²
    c = (np.arange(4) + 0.5) / 4 - 0.5
    X, Y = np.meshgrid(c, -c)
    d2 = X ** 2 + Y ** 2 + 4
    cos = 2 / np.sqrt(d2)
    want = 100 / math.pi * cos * cos / d2 * INV_PI
    assert np.allclose(a[..., 0], want, rtol=0.02)


def test_shadow_by_occluder():
    b = lambert_btf()
    occ = {"center": (0.0, 0.0, 0.5), "size": 0.25}
    img = reference.render(b, "plane", "top-ortho", ["sun:0,0"], size=(16, 16), occluder=occ)
    c = (np.arange(16) + 0.5) / 16 - 0.5
    X, Y = np.meshgrid(c, -c)
    shadow = (np.abs(X) <= 0.125) & (np.abs(Y) <= 0.125)
    assert np.all(img[shadow] == 0)
    assert np.allclose(img[~shadow], INV_PI)
    # a sun at 45° towards +X throws the shadow to −X: centre at x = −0.5 · tan 45° = −0.5
    img = reference.render(b, "plane", "top-ortho", ["sun:45,0"], size=(16, 16), occluder=occ)
    shadow = (np.abs(X + 0.5) <= 0.125) & (np.abs(Y) <= 0.125)
    assert np.all(img[shadow] == 0) and np.all(img[~shadow] > 0)


# ---------------------------------------------------------------------------
# sphere and orbit camera
# ---------------------------------------------------------------------------

def test_sphere_uv_and_tangent_frame():
    """Camera on +Y: the centre pixel sees (0, 0.5, 0): u = 1/4, v = 1/2, view = normal, local y = +Z."""
    n = 8
    alb = np.zeros((n, n, 3), np.float32)
    alb[:, :, 0] = ((np.arange(n) + 0.5) / n)[None, :]         # R = u
    alb[:, :, 1] = (1 - (np.arange(n) + 0.5) / n)[:, None]     # G = v
    alb[:, :, 2] = 1
    b = lambert_btf(n, phi_gain=0.5, albedo=alb)
    # there the local frame is x = (−sin ψ, cos ψ, 0) = −X, z = radial = +Y, y = z × x = +Z (north):
    # a light at local (θ 45°, φ 100°) (a measured direction) is world (−l_x, l_z, l_y)
    lv = np.array([math.sin(math.radians(45)) * math.cos(math.radians(100)),
                   math.sin(math.radians(45)) * math.sin(math.radians(100)), math.cos(math.radians(45))])
    wv = np.array([-lv[0], lv[2], lv[1]])
    sun = f"sun:{math.degrees(math.acos(wv[2]))},{math.degrees(math.atan2(wv[1], wv[0]))}"
    img = reference.render(b, "sphere", "orbit:90,90,3", [sun], size=(33, 33))
    centre = img[16, 16]
    ang = math.cos(math.radians(45)) * (1 + 0.5 * math.sin(math.radians(100))) * INV_PI
    assert centre[2] == pytest.approx(ang, rel=1e-5)
    assert centre[0] / centre[2] == pytest.approx(0.25, abs=0.01)
    assert centre[1] / centre[2] == pytest.approx(0.5, abs=0.01)
    # silhouette (ambient lights every hit): radius 0.5 seen from 3 m has tan α = 0.5/√(9 − 0.25),
    # i.e. tan α / 0.36 of the image half-width
    amb = reference.render(b, "sphere", "orbit:90,90,3", [], size=(33, 33), ambient=1.0)
    half_w = 0.5 / math.sqrt(9 - 0.25) / 0.36 * 16.5
    assert abs((amb[16, :, 2] > 0).sum() - 2 * half_w) <= 1.0
    assert abs((amb[:, 16, 2] > 0).sum() - 2 * half_w) <= 1.0
    # ambient A reads A · BTF(view, light = normal): the albedo
    assert amb[16, 16, 2] == pytest.approx(1.0, rel=1e-5)


def test_orbit_camera_rays():
    o, d = reference.camera_rays({"kind": "orbit", "theta": 0, "phi": -90, "dist": 2}, (5, 3))
    assert np.allclose(o, [0, 0, 2])
    centre = d[1 * 5 + 2]
    assert np.allclose(centre, [0, 0, -1])
    # image right is +X, up is +Y (the top-ortho orientation), half-width tan = 0.36
    right = d[1 * 5 + 4]
    assert right[0] > 0 and abs(right[1]) < 1e-12
    assert right[0] / -right[2] == pytest.approx(0.36 * (2 * 4.5 / 5 - 1))
    top = d[0 * 5 + 2]
    assert top[1] > 0


# ---------------------------------------------------------------------------
# environment lighting
# ---------------------------------------------------------------------------

def test_constant_env_on_lambertian(tmp_path):
    b = lambert_btf()
    env = np.full((32, 64, 3), 0.7, np.float32)
    write_exr(tmp_path / "env.exr", env)
    spec = [f"env:{tmp_path / 'env.exr'}"]
    exact = reference.render(b, "plane", "top-ortho", spec, size=(4, 4))
    # (1/π) ∫ L BTF dω of the interpolated BTF, integrated independently on a fine grid
    truth = 0.7 * interpolated_hemisphere_integral(b)
    assert np.allclose(exact, truth, rtol=3e-3)
    assert abs(truth / 0.7 - 1) < 0.03      # ≈ the Lambertian's ∫ cos dω / π = 1
    mc = reference.render(b, "plane", "top-ortho", spec, size=(4, 4), env_mode="median-cut", env_lights=64)
    assert np.allclose(mc, truth, rtol=0.05)
    # the camera sees the environment where it misses the object
    sph = reference.render(b, "sphere", "orbit:90,0,3", spec, size=(16, 16))
    assert np.allclose(sph[0, 0], 0.7, rtol=1e-6)


def test_env_shadow_by_occluder(tmp_path):
    """A large occluder above the centre hides part of a constant sky: the centre gets less light."""
    b = lambert_btf()
    env = np.full((16, 32, 3), 1.0, np.float32)
    write_exr(tmp_path / "env.exr", env)
    occ = {"center": (0, 0, 0.1), "size": 0.2}
    img = reference.render(b, "plane", "top-ortho", [f"env:{tmp_path / 'env.exr'}"], size=(4, 4), occluder=occ)
    # a pixel centre right under the square's corner region misses at least the solid angle of the
    # quadrant-sized part of the square above it; corner pixels lose less than central ones
    assert np.all(img < 0.99)
    assert img[1, 1, 0] < img[0, 0, 0] - 0.05
    # the unshadowed result is ≈ 1 (see test_constant_env_on_lambertian)
    free = reference.render(b, "plane", "top-ortho", [f"env:{tmp_path / 'env.exr'}"], size=(4, 4))
    assert np.allclose(free, interpolated_hemisphere_integral(b), rtol=5e-3)


def test_direction_mapping_is_blenders():
    """Measured in Cycles: +X at u = 0.5, +Y at u = 0.25, −Y at 0.75; t = acos(z)/π from the top."""
    u, t = envmap.direction_to_uv(np.array([[1, 0, 0], [0, 1, 0], [0, -1, 0], [1, 0, 1], [0, 0.5, 0.866],
                                            [0.866, 0, -0.5]]))
    assert np.allclose(u, [0.5, 0.25, 0.75, 0.5, 0.25, 0.5])
    assert np.allclose(t, [0.5, 0.5, 0.5, 0.25, 1 / 6, 2 / 3], atol=1e-4)
    d = envmap.pixel_directions(8, 16)
    u, t = envmap.direction_to_uv(d)
    assert np.allclose(u, ((np.arange(16) + 0.5) / 16)[None])
    assert np.allclose(t, ((np.arange(8) + 0.5) / 8)[:, None])


def disk_env(h=64, w=128, centre=(0.3, -0.5, 0.81), radius_deg=6, bright=500.0):
    c = np.asarray(centre, float)
    c /= np.linalg.norm(c)
    d = envmap.pixel_directions(h, w)
    env = np.full((h, w, 3), 0.01, np.float32)
    inside = d @ c > math.cos(math.radians(radius_deg))
    env[inside] = bright
    return env, c


def test_median_cut_finds_the_disk_and_keeps_power():
    env, c = disk_env()
    dirs, power = envmap.median_cut(env, 16)
    total = (env * envmap.pixel_solid_angles(*env.shape[:2])[..., None]).sum((0, 1))
    assert np.allclose(power.sum(0), total, rtol=1e-10)
    # the disk's energy ends up in lights inside it, and their power-weighted mean is its centre
    near = dirs @ c > math.cos(math.radians(9))
    disk_power = 500 * (envmap.pixel_solid_angles(*env.shape[:2]) * (env[..., 0] == 500)).sum()
    assert power[near, 0].sum() >= 0.98 * disk_power
    mean = (dirs[near] * power[near, :1]).sum(0)
    assert math.degrees(math.acos(np.clip(mean @ c / np.linalg.norm(mean), -1, 1))) < 1.5
    assert near.sum() >= 8           # half the lights go where the energy is
    d1, p1 = envmap.median_cut(env, 1)
    assert math.degrees(math.acos(np.clip(d1[0] @ c, -1, 1))) < 3
    assert len(envmap.median_cut(env, 5)[0]) == 5


def test_sh_constant_env_is_exact():
    env = np.full((32, 64, 3), 2.0, np.float32)
    c = envmap.sh_project(env, lmax=2)
    dirs = np.random.default_rng(0).normal(size=(20, 3))
    assert np.allclose(c[0], 2.0 * math.sqrt(4 * math.pi), rtol=1e-12)
    assert np.allclose(c[1:], 0, atol=1e-12)
    assert np.allclose(envmap.sh_eval(c, dirs), 2.0, rtol=1e-12)
    assert np.allclose(envmap.sh_irradiance(c, dirs), 2.0 * math.pi, rtol=1e-12)


def test_sh_basis_orthonormal_and_linear_env():
    h, w = 64, 128
    Y = envmap.sh_basis(envmap.pixel_directions(h, w), lmax=3)
    dom = envmap.pixel_solid_angles(h, w)
    G = np.einsum("hwi,hwj,hw->ij", Y, Y, dom)
    assert np.allclose(G, np.eye(16), atol=5e-3)     # midpoint quadrature on 64 × 128 pixels
    # L(ω) = 1 + z is band-limited to l ≤ 1: projection + evaluation is exact
    d = envmap.pixel_directions(h, w)
    env = np.repeat((1 + d[..., 2])[..., None], 3, -1)
    c = envmap.sh_project(env, lmax=2)
    assert np.allclose(envmap.sh_eval(c, d), env, atol=1e-3)   # only the pixelization of 1 + z is lost
    # its irradiance at the zenith: ∫ (1 + cos θ) cos θ dω = π + 2π/3
    assert envmap.sh_irradiance(c, np.array([0, 0, 1.0]))[0] == pytest.approx(math.pi + 2 * math.pi / 3, rel=1e-3)


def test_binned_env_conserves_hemisphere_energy():
    env, _ = disk_env(32, 64)
    s = Sampling.ubo2003()
    E = envmap.binned_env(env, s)
    d = envmap.pixel_directions(32, 64)
    dom = envmap.pixel_solid_angles(32, 64)
    up = d[..., 2] > 0
    assert np.allclose(E.sum(0), (env * dom[..., None])[up].sum(0), rtol=1e-9)
    En = envmap.binned_env(env, s, mode="nearest")
    assert np.allclose(En.sum(0), E.sum(0), rtol=1e-9)
    # the disk (θ ≈ 36°, φ ≈ −59°) lands on lights near it
    top = np.argmax(En[:, 0])
    assert math.degrees(math.acos(s.vectors[top] @ (np.array([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81])))) < 12
    with pytest.raises(BTFError):
        envmap.binned_env(env, s, mode="bogus")


def test_bad_inputs(tmp_path):
    b = lambert_btf()
    with pytest.raises(BTFError, match=r"plane, sphere, sphere\+floor"):
        reference.render(b, "cube", "top-ortho", ["sun:0,0"])
    with pytest.raises(BTFError, match="environment map not found"):
        reference.render(b, "plane", "top-ortho", [f"env:{tmp_path / 'missing.exr'}"])
    (tmp_path / "bad.exr").write_bytes(b"not an exr")
    with pytest.raises(BTFError, match="bad.exr"):
        envmap.read_env(tmp_path / "bad.exr")
    with pytest.raises(BTFError):
        envmap.median_cut(np.ones((4, 8, 3)), 0)


def test_sphere_under_constant_env(tmp_path):
    """Every point of a sphere sees the same constant sky through its own frame: one value everywhere."""
    b = lambert_btf()
    write_exr(tmp_path / "env.exr", np.full((32, 64, 3), 0.5, np.float32))
    img = reference.render(b, "sphere", "orbit:70,20,3", [f"env:{tmp_path / 'env.exr'}"], size=(32, 32))
    o, d = reference.camera_rays({"kind": "orbit", "theta": 70, "phi": 20, "dist": 3}, (32, 32))
    hit = reference.intersect("sphere", o, d, 4, 4)[0].reshape(32, 32)
    truth = 0.5 * interpolated_hemisphere_integral(b)
    assert hit.sum() * 32 * 64 > reference.ENV_EXACT_BUDGET     # so the table path runs
    # many frames: the weights come from the 256² table (≤ 0.5% off the exact barycentrics)
    assert np.allclose(img[hit], truth, rtol=5e-3)
    assert np.allclose(img[~hit], 0.5)            # the sky itself behind the sphere


def test_parse_occluder():
    assert reference.parse_occluder("0,0.1,0.5,0.25") == {"center": (0.0, 0.1, 0.5), "size": 0.25}
    assert reference.parse_occluder(None) is None
    for bad in ("1,2,3", "0,0,1,-1", "a,b,c,d", "0,0,nan,1"):
        with pytest.raises(BTFError, match="occluder"):
            reference.parse_occluder(bad)
