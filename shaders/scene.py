"""Scene, camera and light builders for ``btf render`` and the tests: the shared conventions.

Everything the numpy reference renderer (``btf_addon/render/reference.py``)
must reproduce is fixed here, in world units (metres) and radians/degrees as
stated. The CLI specs are parsed by ``btf_addon.render.specs.parse_camera`` /
``parse_light`` (no bpy), into the plain dicts these builders take.

Texture space and local frame
-----------------------------
A BTF texel ``(y, x)`` (row 0 = top, as ``BTF.slice``) covers
``u ∈ [x/W, (x+1)/W]``, ``v ∈ [1-(y+1)/H, 1-y/H]``: texture ``v`` grows
towards image row 0. The local frame at a shading point is ``x`` = direction
of increasing ``u`` (the UV tangent, made orthogonal to the normal), ``z`` =
the shading normal, ``y = z × x`` (direction of increasing ``v``). Local
(θ, φ): θ from ``z``, φ from ``x`` towards ``y`` — the BTF's own convention.

Scenes
------
``plane``
    A ``sx × sy`` plane in ``z = 0`` centred at the origin, normal ``+Z``,
    ``sx = W/max(W, H)``, ``sy = H/max(W, H)`` (1 × 1 m for a square BTF).
    UV (0, 0) at world ``(-sx/2, -sy/2)``, ``u`` along ``+X``, ``v`` along
    ``+Y``; the UV square covers the BTF once. So the local frame *is* the
    world frame and a world direction with spherical angles (θ, φ) about
    ``+Z`` (φ from ``+X`` towards ``+Y``) is the BTF direction (θ, φ).
``sphere``
    Radius 0.5 m centred at the origin, smooth-shaded mesh of 96 × 48 segments.
    A point ``r (sin ϑ cos ψ, sin ϑ sin ψ, cos ϑ)`` (ψ = atan2(y, x) mod 2π)
    has ``u = ψ / 2π``, ``v = 1 - ϑ / π`` (``v = 1`` at the north pole ``+Z``);
    tangent ``x = (-sin ψ, cos ψ, 0)``, normal = the radial direction,
    ``y = z × x`` points north. The BTF covers the sphere once.
``sphere+floor``
    That sphere on a ``3 × 3`` m floor square in ``z = -0.5`` centred under it
    (normal ``+Z``, the local frame is the world frame as on the plane), UV
    ``((x + 1.5)/sx, (y + 1.5)/sy)``: the BTF repeated, one tile per plane's
    ``sx × sy``. Both carry the BTF material and shadow each other.
``FILE.blend``
    Its objects whose material is named ``BTF`` get the BTF material; its own
    lights and camera are used unless ``--light`` / ``--camera`` are given.

Cameras
-------
``top-ortho``
    Orthographic, at ``(0, 0, 2)`` looking down ``-Z``, image right = ``+X``,
    image up = ``+Y``, ``ortho_scale = 1`` (the larger plane side). With
    ``--size W H`` in the BTF's aspect it frames the plane's UV square exactly,
    image row 0 = ``v = 1`` = BTF row 0, and every pixel sees view θ = 0.
    With ``--size`` = the BTF's texel size, pixel centres are texel centres.
``orbit:THETA,PHI,DIST`` (degrees, metres)
    Perspective, at ``c · DIST`` with ``c = (sin θ cos φ, sin θ sin φ, cos θ)``,
    looking at the origin; camera right ``r = (-sin φ, cos φ, 0)``, up
    ``u = c × r`` (so ``orbit:0,-90,D`` has the orientation of ``top-ortho``).
    Horizontal field of view ``2·atan(0.36)`` (50 mm lens on a 36 mm sensor,
    horizontal fit): the ray through pixel (row i, column j) of a ``W × H``
    image is ``normalize(a·r + b·u − c)`` with
    ``a = 0.36·(2(j+0.5)/W − 1)``, ``b = 0.36·(H/W)·(1 − 2(i+0.5)/H)``.

Pixel filter: by default a 0.01 px wide Blackman-Harris filter, i.e. every
sample sits at the pixel centre (±0.005 px), so Cycles and the reference
shade the same points.

Lights (world space; the units are Blender's, measured in Cycles)
-----------------------------------------------------------------
``sun:THETA,PHI[,S]``
    Towards the light ``(sin θ cos φ, sin θ sin φ, cos θ)``, strength ``S``
    W/m² (default 1): irradiance ``E = S`` on a surface facing it. Angle 0.
``point:X,Y,Z[,P]``
    Power ``P`` W (default 100), radius 0: ``E = P / (4π d²)`` facing it.
``spot:X,Y,Z[,P[,SIZE[,BLEND]]]``
    Aimed at the origin, cone ``SIZE`` degrees (default 60), ``BLEND``
    (default 0.15): ``E = P / (4π d²) · smoothstep(0, (1 - cos(SIZE/2))·BLEND,
    cos α - cos(SIZE/2))`` with α the angle off the axis (0 outside the cone).
``area:X,Y,Z[,P[,SIZE]]``
    A square of side ``SIZE`` m (default 0.25) facing the origin, emitting
    from one side as a Lambertian emitter of radiance ``P / (π A)``.
``env:FILE.exr[,S]``
    Equirectangular world, Blender's mapping: a direction ``d`` is at
    ``u = 0.5 − atan2(d_y, d_x)/2π``, ``v = 0.5 + asin(d_z)/π`` (``v = 1`` is
    the top row of the file), radiance × ``S`` (default 1).

Units of the result
-------------------
The BTF is in reflectance units (``π f_r cos θ_l``; a white Lambertian reads
``cos θ_l``), so the shader's outgoing radiance is
``L = Σ_lights BTF(x, v, l) · E / π`` (times ``cos θ_l`` when the BTF has no
cosine), the same as a Blender Diffuse BSDF of the same albedo. Hence a plane
seen from ``top-ortho`` under ``sun:θ,φ,S`` renders
``slice(view (0, 0), light (θ, φ)) · S / π`` (the factor ``S/π`` is measured
by ``tests/test_render_osl.py``).
"""
from __future__ import annotations

import math
import os

import bpy

from ..btf_addon.errors import BTFError

BTF_MATERIAL_NAME = "BTF"
ORBIT_TAN_HALF_FOV = 0.36        # 50 mm lens, 36 mm sensor, horizontal fit
SPHERE_SEGMENTS = (96, 48)
PLANE_OBJECT = "BTF Plane"
SPHERE_OBJECT = "BTF Sphere"
FLOOR_OBJECT = "BTF Floor"
FLOOR_Z, FLOOR_SIZE = -0.5, 3.0


def reset():
    """An empty scene (factory settings, no objects, no world)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy.context.scene


def _link(scene, obj):
    scene.collection.objects.link(obj)
    return obj


def build_plane(scene, width=1, height=1):
    """The ``plane`` scene object for a ``width × height`` texel BTF (aspect only)."""
    m = max(width, height)
    sx, sy = width / m, height / m
    me = bpy.data.meshes.new(PLANE_OBJECT)
    verts = [(-sx / 2, -sy / 2, 0), (sx / 2, -sy / 2, 0), (sx / 2, sy / 2, 0), (-sx / 2, sy / 2, 0)]
    me.from_pydata(verts, [], [(0, 1, 2, 3)])
    uv = me.uv_layers.new(name="UVMap")
    for loop, (u, v) in zip(me.loops, [(0, 0), (1, 0), (1, 1), (0, 1)]):
        uv.data[loop.index].uv = (u, v)
    me.update()
    return _link(scene, bpy.data.objects.new(PLANE_OBJECT, me))


def build_sphere(scene, radius=0.5, segments=SPHERE_SEGMENTS):
    """The ``sphere`` scene object: UVs and seams exactly as the module docstring says."""
    ns, nr = segments
    verts, uvs_at = [], []
    # one vertex column per segment boundary (seam duplicated) so every loop has its exact UV
    for k in range(nr + 1):
        th = math.pi * k / nr
        for j in range(ns + 1):
            ps = 2 * math.pi * j / ns
            verts.append((radius * math.sin(th) * math.cos(ps), radius * math.sin(th) * math.sin(ps),
                          radius * math.cos(th)))
            uvs_at.append((j / ns, 1 - k / nr))
    faces = []
    for k in range(nr):
        for j in range(ns):
            a, b = k * (ns + 1) + j, k * (ns + 1) + j + 1
            c, d = (k + 1) * (ns + 1) + j + 1, (k + 1) * (ns + 1) + j
            if k == 0:
                faces.append((a, d, c))
            elif k == nr - 1:
                faces.append((a, d, b))
            else:
                faces.append((a, d, c, b))
    me = bpy.data.meshes.new(SPHERE_OBJECT)
    me.from_pydata(verts, [], faces)
    uv = me.uv_layers.new(name="UVMap")
    for poly in me.polygons:
        poly.use_smooth = True
        for li in poly.loop_indices:
            uv.data[li].uv = uvs_at[me.loops[li].vertex_index]
    me.update()
    # one shared vertex per pole position would be cleaner, but merging them breaks the per-loop UVs
    return _link(scene, bpy.data.objects.new(SPHERE_OBJECT, me))


def build_floor(scene, width=1, height=1, z=FLOOR_Z, size=FLOOR_SIZE):
    """The floor of ``sphere+floor``: a ``size`` square in ``z``, UVs in plane tiles (module docstring)."""
    m = max(width, height)
    sx, sy = width / m, height / m
    h = size / 2
    corners = [(-h, -h), (h, -h), (h, h), (-h, h)]
    me = bpy.data.meshes.new(FLOOR_OBJECT)
    me.from_pydata([(x, y, z) for x, y in corners], [], [(0, 1, 2, 3)])
    uv = me.uv_layers.new(name="UVMap")
    for loop, (x, y) in zip(me.loops, corners):
        uv.data[loop.index].uv = ((x + h) / sx, (y + h) / sy)
    me.update()
    return _link(scene, bpy.data.objects.new(FLOOR_OBJECT, me))


def build_scene_objects(scene, kind, width=1, height=1):
    """The objects of a built-in scene ``plane`` | ``sphere`` | ``sphere+floor`` (they take the BTF)."""
    if kind == "plane":
        return [build_plane(scene, width, height)]
    if kind == "sphere":
        return [build_sphere(scene)]
    if kind == "sphere+floor":
        return [build_sphere(scene), build_floor(scene, width, height)]
    raise BTFError(f"unknown scene {kind!r} (plane, sphere, sphere+floor or a .blend file)")


def load_blend(path):
    """Open ``FILE.blend``; returns (scene, objects whose material is named ``BTF``)."""
    path = os.path.abspath(os.fspath(path))
    if not os.path.isfile(path):
        raise BTFError("scene file not found", path)
    try:
        bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
    except RuntimeError as e:
        raise BTFError(f"cannot open the .blend ({e})", path) from None
    scene = bpy.context.scene
    targets = [o for o in scene.objects if o.type == "MESH"
               and any(s.material is not None and s.material.name == BTF_MATERIAL_NAME for s in o.material_slots)]
    if not targets:
        raise BTFError(f"no mesh object has a material named {BTF_MATERIAL_NAME!r}", path)
    for o in targets:
        if not o.data.uv_layers:
            raise BTFError(f"object {o.name!r} has no UV map", path)
    return scene, targets


def _look_from(obj, eye, right, up):
    from mathutils import Matrix, Vector
    r, u = Vector(right).normalized(), Vector(up).normalized()
    back = r.cross(u)
    m = Matrix.Identity(4)
    for i in range(3):
        m[i][0], m[i][1], m[i][2], m[i][3] = r[i], u[i], back[i], eye[i]
    obj.matrix_world = m


def add_camera(scene, spec, width=1, height=1):
    """Add the camera of a parsed ``--camera`` spec and make it the scene camera."""
    cam = bpy.data.cameras.new("BTF Camera")
    obj = _link(scene, bpy.data.objects.new("BTF Camera", cam))
    if spec["kind"] == "top-ortho":
        cam.type = "ORTHO"
        cam.ortho_scale = 1.0
        cam.sensor_fit = "AUTO"
        _look_from(obj, (0, 0, 2), (1, 0, 0), (0, 1, 0))
    elif spec["kind"] == "orbit":
        th, ph, dist = math.radians(spec["theta"]), math.radians(spec["phi"]), spec["dist"]
        c = (math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th))
        r = (-math.sin(ph), math.cos(ph), 0.0)
        u = (c[1] * r[2] - c[2] * r[1], c[2] * r[0] - c[0] * r[2], c[0] * r[1] - c[1] * r[0])
        cam.type = "PERSP"
        cam.sensor_fit = "HORIZONTAL"
        cam.sensor_width = 36.0
        cam.lens = 18.0 / ORBIT_TAN_HALF_FOV
        _look_from(obj, tuple(dist * x for x in c), r, u)
    else:
        raise BTFError(f"unknown camera kind {spec['kind']!r}")
    cam.clip_start, cam.clip_end = 0.01, 1000.0
    scene.camera = obj
    return obj


def _aim(obj, pos, target=(0.0, 0.0, 0.0)):
    from mathutils import Vector
    d = Vector(target) - Vector(pos)
    obj.location = pos
    if d.length > 0:
        # a light shines along its local -Z
        obj.rotation_euler = d.to_track_quat("-Z", "Y").to_euler()


def add_light(scene, spec):
    """Add one parsed ``--light`` spec (sun/point/spot/area) as a Blender light; returns the object."""
    kind = spec["kind"]
    if kind == "sun":
        ld = bpy.data.lights.new("BTF Sun", "SUN")
        ld.energy = spec["strength"]
        ld.angle = 0.0
        obj = _link(scene, bpy.data.objects.new("BTF Sun", ld))
        th, ph = math.radians(spec["theta"]), math.radians(spec["phi"])
        to_light = (math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th))
        _aim(obj, tuple(10 * x for x in to_light))
        return obj
    if kind in ("point", "spot", "area"):
        ld = bpy.data.lights.new(f"BTF {kind.title()}", kind.upper())
        ld.energy = spec["power"]
        if kind in ("point", "spot"):
            ld.shadow_soft_size = 0.0
        if kind == "spot":
            ld.spot_size = math.radians(spec["size"])
            ld.spot_blend = spec["blend"]
        if kind == "area":
            ld.shape = "SQUARE"
            ld.size = spec["size"]
        obj = _link(scene, bpy.data.objects.new(ld.name, ld))
        _aim(obj, spec["pos"])
        return obj
    raise BTFError(f"add_light cannot add a {kind!r} light")


def set_world_env(scene, path, strength=1.0):
    """Equirectangular world from an image file (radiance × ``strength``)."""
    path = os.path.abspath(os.fspath(path))
    if not os.path.isfile(path):
        raise BTFError("environment map not found", path)
    from .compat import new_world
    world = new_world("BTF World")
    nt = world.node_tree
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    try:
        img = bpy.data.images.load(path, check_existing=True)
    except RuntimeError as e:
        raise BTFError(f"cannot load the environment map ({e})", path) from None
    tex = nt.nodes.new("ShaderNodeTexEnvironment")
    tex.image = img
    tex.interpolation = "Linear"
    bg = nt.nodes.new("ShaderNodeBackground")
    bg.inputs["Strength"].default_value = strength
    out = nt.nodes.new("ShaderNodeOutputWorld")
    nt.links.new(tex.outputs["Color"], bg.inputs["Color"])
    nt.links.new(bg.outputs["Background"], out.inputs["Surface"])
    scene.world = world
    world["btf_env_path"] = path
    world["btf_env_strength"] = float(strength)
    return world


def world_env(scene):
    """(path, strength) of a world made by :func:`set_world_env` or any world with one Environment Texture."""
    w = scene.world
    if w is None:
        return None
    if "btf_env_path" in w:
        return w["btf_env_path"], float(w["btf_env_strength"])
    if w.node_tree is None:
        return None
    texs = [n for n in w.node_tree.nodes if n.bl_idname == "ShaderNodeTexEnvironment" and n.image]
    bgs = [n for n in w.node_tree.nodes if n.bl_idname == "ShaderNodeBackground"]
    if len(texs) != 1:
        return None
    strength = float(bgs[0].inputs["Strength"].default_value) if bgs else 1.0
    return bpy.path.abspath(texs[0].image.filepath), strength


def world_color(scene):
    """RGB radiance of a plain-colour world (no environment texture): the World Output's Background
    with unlinked Color and Strength (colour × strength), or ``world.color`` for a world without
    nodes. None for no world, a black one, or a world whose colour comes from other nodes (a sky
    texture, …), which only Blender's own closures can sample."""
    w = scene.world
    if w is None:
        return None
    # before 5.0 a world with use_nodes off renders world.color (5.0 always uses its nodes)
    nt = w.node_tree if bpy.app.version >= (5, 0, 0) or w.use_nodes else None
    if nt is None:
        rgb = tuple(float(c) for c in w.color[:3])
    else:
        outs = [n for n in nt.nodes if n.bl_idname == "ShaderNodeOutputWorld"
                and n.inputs["Surface"].is_linked and n.target in ("ALL", "CYCLES")]
        out = next((n for n in outs if n.is_active_output), outs[0] if outs else None)
        if out is None:
            return None
        bg = out.inputs["Surface"].links[0].from_node
        if bg.bl_idname != "ShaderNodeBackground" or bg.inputs["Color"].is_linked or bg.inputs["Strength"].is_linked:
            return None
        k = float(bg.inputs["Strength"].default_value)
        rgb = tuple(float(c) * k for c in bg.inputs["Color"].default_value[:3])
    if not all(c >= 0 for c in rgb) or max(rgb) <= 0:
        return None
    return rgb


def setup_render(scene, engine="cycles", samples=16, size=(32, 32), filter_width=0.01, seed=0):
    """Render settings: linear output, no denoising, CPU, OSL on for Cycles."""
    w, h = int(size[0]), int(size[1])
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = w, h, 100
    r.film_transparent = False
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    r.image_settings.file_format = "OPEN_EXR"
    r.image_settings.color_depth = "32"
    r.image_settings.color_mode = "RGB"
    if engine == "cycles":
        r.engine = "CYCLES"
        c = scene.cycles
        c.device = "CPU"
        c.shading_system = True
        c.samples = int(samples)
        c.use_adaptive_sampling = False
        c.use_denoising = False
        # not BOX: Cycles jitters box-filtered samples over the whole pixel whatever the width
        c.pixel_filter_type = "BLACKMAN_HARRIS"
        c.filter_width = max(0.01, float(filter_width))
        c.seed = int(seed)
        c.use_light_tree = True
    elif engine == "eevee":
        from .compat import EEVEE_ENGINE
        r.engine = EEVEE_ENGINE
        scene.eevee.taa_render_samples = int(samples)
        r.filter_size = max(0.0, float(filter_width))
    else:
        raise BTFError(f"unknown engine {engine!r} (cycles, eevee)")
    if scene.world is None:
        # no world means black surroundings, not Blender's grey default
        world = bpy.data.worlds.new("BTF Black")
        world.color = (0.0, 0.0, 0.0)
        if world.node_tree is not None:
            for n in world.node_tree.nodes:
                if n.bl_idname == "ShaderNodeBackground":
                    n.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
                    n.inputs["Strength"].default_value = 0.0
        scene.world = world
    return scene


def render_to(scene, path):
    """Render the scene camera to a float EXR at ``path`` (Blender writes it; caller renames)."""
    if scene.camera is None:
        raise BTFError("the scene has no camera (give --camera)")
    scene.render.filepath = os.fspath(path)
    bpy.ops.render.render(write_still=True, scene=scene.name)
    return path
