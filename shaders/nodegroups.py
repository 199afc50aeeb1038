"""Cycles/EEVEE node groups that reconstruct a BTF, built from Python (no .blend assets).

Two groups (seed §5.3–5.4):

``build_realtime_material(name, factor_dir, max_lights=4)``
    Direct evaluation of linear-basis factor images (``btf_addon.render.factor_images``
    layout, read exactly as ``LoadedFactors.decode_points`` reads it) for up to
    ``max_lights`` scene lights, no shadows, output through an Emission shader: the
    EEVEE preview path. Local view and light directions come from the Geometry and
    Tangent nodes; the hemi-octahedral lookup images (Closest) give the 3 nearest
    views and lights and their weights; the 9 angular texels of each light are fetched
    (Closest) and dotted with the spatial factors (Linear, Repeat). Lights reach the
    group through the ``L{i}_*`` input sockets that ``shaders.lights.wire_lights``
    drives from the scene (sun and point lights; a spot or area light is lit as a
    point light at its position).

``build_closure_material(name, closure_dir)``
    The native-closure BTF (``btf_addon.compress.closurefit``): the parameter atlases of
    the 3 nearest measured views (view lookup image) are interpolated and feed one
    Diffuse BSDF and one GGX Glossy BSDF with a shared shading normal, so Blender
    lights it natively (every light, shadows, world, GI) in Cycles and EEVEE.

Factor and parameter images are loaded as data (Non-Color, alpha Channel Packed);
index and lookup images use Closest interpolation. In Cycles render the groups with
the SVM shading system: with OSL on, Cycles sends image nodes through OIIO, which
MIP-filters even Closest lookups and so blends neighbouring view indices.

Measured (tests/test_nodegroups.py, 8² texels, 16² px): the closure group in Cycles is
0.2 % (top-ortho) / 0.04 % (orbit) relative RMSE from ``ClosureFit.eval_points``; the
real-time group 0.06 % from ``LoadedFactors.decode_points``; in EEVEE 6 % and 2 %.
"""
from __future__ import annotations

import math
import os

import bpy

from ..btf_addon.errors import BTFError
from .lights import socket_name

PATH_PROP = "btf_path"          # the material's reconstruction path: "osl" | "closures" | "realtime"
DIR_PROP = "btf_factor_dir"
REALTIME_COLORS = ("rgb", "linear")


# ---------------------------------------------------------------------------
# a tiny node-building helper
# ---------------------------------------------------------------------------

class _Tree:
    """Nodes and links with plain-number operands: ``t.math("ADD", a, 1.0)``."""

    def __init__(self, tree):
        self.t = tree
        self.x = 0

    def node(self, kind, **props):
        n = self.t.nodes.new(kind)
        for k, v in props.items():
            setattr(n, k, v)
        self.x += 1
        # a loose grid so the group stays inspectable; the editor's auto-layout is not available headless
        n.location = ((self.x // 40) * 220.0, -(self.x % 40) * 60.0)
        return n

    def _in(self, sock, val):
        if isinstance(val, bpy.types.NodeSocket):
            self.t.links.new(val, sock)
        elif val is not None:
            sock.default_value = val

    def math(self, op, a, b=None, c=None, clamp=False):
        n = self.node("ShaderNodeMath", operation=op, use_clamp=clamp)
        self._in(n.inputs[0], a)
        if b is not None:
            self._in(n.inputs[1], b)
        if c is not None:
            self._in(n.inputs[2], c)
        return n.outputs[0]

    def vmath(self, op, a, b=None, scale=None):
        n = self.node("ShaderNodeVectorMath", operation=op)
        self._in(n.inputs[0], a)
        if b is not None:
            self._in(n.inputs[1], b)
        if scale is not None:
            self._in(n.inputs["Scale"], scale)
        out = "Value" if op in ("DOT_PRODUCT", "LENGTH", "DISTANCE") else "Vector"
        return n.outputs[out]

    def combine(self, x, y, z):
        n = self.node("ShaderNodeCombineXYZ")
        for i, v in enumerate((x, y, z)):
            self._in(n.inputs[i], v)
        return n.outputs[0]

    def separate(self, vec):
        n = self.node("ShaderNodeSeparateXYZ")
        self._in(n.inputs[0], vec)
        return n.outputs[0], n.outputs[1], n.outputs[2]

    def image(self, img, vec, interpolation="Closest", extension="EXTEND"):
        n = self.node("ShaderNodeTexImage", interpolation=interpolation, extension=extension)
        n.image = img
        self._in(n.inputs["Vector"], vec)
        return n.outputs["Color"], n.outputs["Alpha"]

    def link(self, a, b):
        self.t.links.new(a, b)


def load_data_image(path):
    """An image as data: Non-Color, alpha Channel Packed (factor, parameter and lookup images)."""
    path = os.path.abspath(os.fspath(path))
    if not os.path.isfile(path):
        raise BTFError("image missing", path)
    try:
        img = bpy.data.images.load(path, check_existing=True)
    except RuntimeError as e:
        raise BTFError(f"Blender cannot load the image ({e})", path) from None
    img.colorspace_settings.is_data = True
    img.alpha_mode = "CHANNEL_PACKED"
    return img


def _new_group(name):
    ng = bpy.data.node_groups.new(name, "ShaderNodeTree")
    return ng, _Tree(ng)


def _local_frame(t):
    """(N, tangent x, bitangent y, view V) sockets: the BTF local frame of the shading point."""
    geo = t.node("ShaderNodeNewGeometry")
    tg = t.node("ShaderNodeTangent", direction_type="UV_MAP")
    N = geo.outputs["Normal"]
    T = tg.outputs["Tangent"]
    x = t.vmath("NORMALIZE", t.vmath("SUBTRACT", T, t.vmath("SCALE", N, scale=t.vmath("DOT_PRODUCT", T, N))))
    y = t.vmath("CROSS_PRODUCT", N, x)
    return N, x, y, geo.outputs["Incoming"], geo.outputs["Position"]


def _to_local(t, d, x, y, N):
    return t.vmath("DOT_PRODUCT", d, x), t.vmath("DOT_PRODUCT", d, y), t.vmath("DOT_PRODUCT", d, N)


def _octa_uv(t, lx, ly, lz):
    """The hemi-octahedral lookup coordinate of a local direction (``factor_images.octa_encode``)."""
    z = t.math("MAXIMUM", lz, 0.0)
    s = t.math("ADD", t.math("ADD", t.math("ABSOLUTE", lx), t.math("ABSOLUTE", ly)), z)
    s = t.math("MAXIMUM", s, 1e-12)
    px, py = t.math("DIVIDE", lx, s), t.math("DIVIDE", ly, s)
    u = t.math("MULTIPLY_ADD", t.math("ADD", px, py), 0.5, 0.5)
    v = t.math("MULTIPLY_ADD", t.math("SUBTRACT", px, py), 0.5, 0.5)
    return t.combine(u, v, 0.0)


def _lookup(t, idx_img, w_img, uv):
    """3 indices and 3 weights (lists of float sockets) from the lookup images at ``uv``."""
    ci, _ = t.image(idx_img, uv)
    cw, _ = t.image(w_img, uv)
    return list(t.separate(ci)), list(t.separate(cw))


def _set_output(mat, shader_socket):
    nt = mat.node_tree
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    out.location = (400, 0)
    nt.links.new(shader_socket, out.inputs["Surface"])


def _fresh_material(name):
    mat = bpy.data.materials.new(name)
    nt = mat.node_tree
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    return mat


# ---------------------------------------------------------------------------
# native closures
# ---------------------------------------------------------------------------

def build_closure_group(name, closure_dir):
    """The node group (output ``BSDF``) of a directory written by ``write_closure_images``."""
    from ..btf_addon.compress.closurefit import read_closure_manifest
    closure_dir = os.path.abspath(os.fspath(closure_dir))
    m = read_closure_manifest(closure_dir)
    lay = m["atlas"]
    imgs = {k: load_data_image(os.path.join(closure_dir, fn)) for k, fn in m["images"].items()}
    ng, t = _new_group(name)
    ng.interface.new_socket("BSDF", in_out="OUTPUT", socket_type="NodeSocketShader")
    gout = t.node("NodeGroupOutput")
    N, x, y, V, _ = _local_frame(t)
    vx, vy, vz = _to_local(t, V, x, y, N)
    iv, wv = _lookup(t, imgs["view_index"], imgs["view_weight"], _octa_uv(t, vx, vy, vz))
    uv = t.node("ShaderNodeTexCoord").outputs["UV"]
    us, vs, _ = t.separate(uv)
    fu, fv = t.math("FRACT", us), t.math("FRACT", vs)
    cols = float(lay["cols"])
    albedo = spec = nrm = rough = None
    for k in range(3):
        # tile of view index i: row = ⌊(i + ½)/cols⌋ (½ guards exact multiples), col = i − row·cols
        row = t.math("FLOOR", t.math("DIVIDE", t.math("ADD", iv[k], 0.5), cols))
        col = t.math("SUBTRACT", iv[k], t.math("MULTIPLY", row, cols))
        au = t.math("DIVIDE", t.math("ADD", t.math("MULTIPLY", col, float(lay["tile_w"])),
                                     t.math("MULTIPLY_ADD", fu, float(lay["tex_w"]), float(lay["pad"]))),
                    float(lay["width"]))
        av = t.math("DIVIDE", t.math("ADD", t.math("MULTIPLY", row, float(lay["tile_h"])),
                                     t.math("MULTIPLY_ADD", fv, float(lay["tex_h"]), float(lay["pad"]))),
                    float(lay["height"]))
        auv = t.combine(au, av, 0.0)
        ca, aa = t.image(imgs["albedo"], auv, "Linear", "EXTEND")
        cn, an = t.image(imgs["normal"], auv, "Linear", "EXTEND")
        w = wv[k]
        terms = (t.vmath("SCALE", ca, scale=w), t.math("MULTIPLY", aa, w),
                 t.vmath("SCALE", cn, scale=w), t.math("MULTIPLY", an, w))
        if albedo is None:
            albedo, spec, nrm, rough = terms
        else:
            albedo = t.vmath("ADD", albedo, terms[0])
            spec = t.math("ADD", spec, terms[1])
            nrm = t.vmath("ADD", nrm, terms[2])
            rough = t.math("ADD", rough, terms[3])
    nx, ny, nz = t.separate(nrm)
    nw = t.vmath("ADD", t.vmath("ADD", t.vmath("SCALE", x, scale=nx), t.vmath("SCALE", y, scale=ny)),
                 t.vmath("SCALE", N, scale=nz))
    nw = t.vmath("NORMALIZE", nw)
    dif = t.node("ShaderNodeBsdfDiffuse")
    t.link(albedo, dif.inputs["Color"])
    t.link(nw, dif.inputs["Normal"])
    gl = t.node("ShaderNodeBsdfGlossy", distribution="GGX")
    t.link(t.combine(spec, spec, spec), gl.inputs["Color"])
    t.link(rough, gl.inputs["Roughness"])
    t.link(nw, gl.inputs["Normal"])
    add = t.node("ShaderNodeAddShader")
    t.link(dif.outputs[0], add.inputs[0])
    t.link(gl.outputs[0], add.inputs[1])
    t.link(add.outputs[0], gout.inputs["BSDF"])
    ng["btf_closure_dir"] = closure_dir
    return ng


def ensure_closure_dir(src, out_dir=None, iterations=8):
    """A closure-image directory for ``src``: itself if it is one, else fit the BTF / compressed BTF there.

    ``out_dir`` defaults to ``<src>.closure`` beside it.
    """
    from ..btf_addon.compress import closurefit, encode, is_compressed_dir, load_compressed
    src = os.path.abspath(os.fspath(src))
    if os.path.isfile(os.path.join(src, closurefit.CLOSURE_MANIFEST)):
        return src
    out_dir = out_dir or src.rstrip(os.sep) + ".closure"
    if os.path.isfile(os.path.join(out_dir, closurefit.CLOSURE_MANIFEST)):
        return out_dir
    if is_compressed_dir(src):
        comp = load_compressed(src)
        if comp.method != "closure":
            raise BTFError(f"a {comp.method!r} compressed BTF has no closure parameters; give the BTF itself",
                           src)
    else:
        from ..btf_addon.formats import open_btf
        comp = encode(open_btf(src), "closure", iterations=iterations)
    closurefit.write_closure_images(comp, out_dir)
    return out_dir


def build_closure_material(name, closure_dir_or_btf_dir):
    """A material that is the native-closure BTF of a closure-image directory (or a BTF, fitted first)."""
    cdir = ensure_closure_dir(closure_dir_or_btf_dir)
    mat = _fresh_material(name)
    grp = mat.node_tree.nodes.new("ShaderNodeGroup")
    grp.node_tree = build_closure_group(f"BTF Closures {name}", cdir)
    grp.label = "BTF (native closures)"
    _set_output(mat, grp.outputs["BSDF"])
    mat[PATH_PROP] = "closures"
    mat[DIR_PROP] = cdir
    return mat


# ---------------------------------------------------------------------------
# real-time direct evaluation of factor images
# ---------------------------------------------------------------------------

def _factor_manifest(factor_dir):
    from ..btf_addon.render.factor_images import load_factor_images
    lf = load_factor_images(factor_dir)   # validates the folder, names a bad file
    m = lf.manifest
    md = m["model"]
    if md["set_mode"] != "shared" or m.get("cluster") is not None:
        raise BTFError(f"the real-time node group evaluates shared spatial factors without clusters "
                       f"(FMF-style); method {m['method']!r} has set mode {md['set_mode']!r}"
                       f"{' and clusters' if m.get('cluster') else ''}: use the OSL path", factor_dir)
    if md["color"]["model"] not in REALTIME_COLORS:
        raise BTFError(f"the real-time node group handles colour models {REALTIME_COLORS}, "
                       f"not {md['color']['model']!r}: use the OSL path", factor_dir)
    if len(m["channels"]) != 3:
        raise BTFError(f"the real-time node group needs RGB, the factors have {len(m['channels'])} channels",
                       factor_dir)
    return m


def _scalars(t, groups):
    """RGBA group sockets [(colour, alpha), …] -> flat list of float sockets (4 per group)."""
    out = []
    for col, alpha in groups:
        r, g, b = t.separate(col)
        out += [r, g, b, alpha]
    return out


def build_realtime_group(name, factor_dir, max_lights=4):
    """The node group (inputs ``L{i}_*`` light slots, output ``Emission``) of a factor-image folder."""
    factor_dir = os.path.abspath(os.fspath(factor_dir))
    m = _factor_manifest(factor_dir)
    md, sp, an, lk = m["model"], m["spatial"], m["angular"], m["lookup"]
    J, sg, sa, D = int(md["n_terms"]), int(md["spatial_channels"]), int(md["angular_channels"]), \
        int(md["n_model_channels"])
    NV, NL, bpr, nag = int(an["block_rows"]), int(an["block_cols"]), int(an["blocks_per_row"]), int(an["n_groups"])
    AW, AH = float(an["width"]), float(an["height"])
    img = lambda fn: load_data_image(os.path.join(factor_dir, fn))  # noqa: E731
    g_imgs = [img(fn) for fn in sp["levels"][0]["files"]]
    a_img = img(an["file"])
    vl = (img(lk["view"]["index"]), img(lk["view"]["weight"]))
    ll = (img(lk["light"]["index"]), img(lk["light"]["weight"]))

    ng, t = _new_group(name)
    for i in range(int(max_lights)):
        for field, kind in (("pos", "NodeSocketVector"), ("zaxis", "NodeSocketVector"),
                            ("color", "NodeSocketColor"), ("kind", "NodeSocketFloat")):
            s = ng.interface.new_socket(socket_name(i, field), in_out="INPUT", socket_type=kind)
            if field == "color":
                s.default_value = (0.0, 0.0, 0.0, 1.0)
    ng.interface.new_socket("Emission", in_out="OUTPUT", socket_type="NodeSocketShader")
    gin = t.node("NodeGroupInput")
    gout = t.node("NodeGroupOutput")
    N, x, y, V, P = _local_frame(t)
    vx, vy, vz = _to_local(t, V, x, y, N)
    iv, wv = _lookup(t, vl[0], vl[1], _octa_uv(t, vx, vy, vz))
    uv = t.node("ShaderNodeTexCoord").outputs["UV"]
    G = _scalars(t, [t.image(gi, uv, "Linear", "REPEAT") for gi in g_imgs])[:J * sg]
    # the angular block grid: view iv, light il, group qg -> texel (col, row from the top)
    view_rows = [t.math("ADD", iv[a], 0.5) for a in range(3)]     # row centre of view iv in block row 0
    total = None
    for i in range(int(max_lights)):
        kind = gin.outputs[socket_name(i, "kind")]
        is_sun = t.math("COMPARE", kind, 2.0, 0.25)
        on = t.math("GREATER_THAN", kind, 0.5)
        to_pt = t.vmath("SUBTRACT", gin.outputs[socket_name(i, "pos")], P)
        d2 = t.math("MAXIMUM", t.vmath("DOT_PRODUCT", to_pt, to_pt), 1e-12)
        ldir = t.vmath("ADD", t.vmath("SCALE", gin.outputs[socket_name(i, "zaxis")], scale=is_sun),
                       t.vmath("SCALE", t.vmath("NORMALIZE", to_pt), scale=t.math("SUBTRACT", 1.0, is_sun)))
        # irradiance facing the light: sun E = S, point E = P/(4π d²); then radiance = BTF · E / π
        att = t.math("ADD", is_sun, t.math("DIVIDE", t.math("SUBTRACT", 1.0, is_sun),
                                           t.math("MULTIPLY", d2, 4.0 * math.pi)))
        lx, ly, lz = _to_local(t, ldir, x, y, N)
        il, wl = _lookup(t, ll[0], ll[1], _octa_uv(t, lx, ly, lz))
        # Σ over the 9 (view, light) pairs of w·A: a linear colour model commutes with the blend.
        # Texel (col, row from top) of view iv, light il, group qg: col = bc·NL + il, row = br·NV + iv.
        us = {(b, qg): t.math("DIVIDE", t.math("ADD", il[b], float(divmod(qg, bpr)[1] * NL) + 0.5), AW)
              for b in range(3) for qg in range(nag)}
        vs = {(a, qg): t.math("SUBTRACT", 1.0, t.math("DIVIDE", view_rows[a], AH) if divmod(qg, bpr)[0] == 0
                              else t.math("DIVIDE", t.math("ADD", view_rows[a], float(divmod(qg, bpr)[0] * NV)), AH))
              for a in range(3) for qg in range(nag)}
        acc = [None] * nag
        for a in range(3):
            for b in range(3):
                w = t.math("MULTIPLY", wv[a], wl[b])
                for qg in range(nag):
                    col, alpha = t.image(a_img, t.combine(us[b, qg], vs[a, qg], 0.0))
                    term = (t.vmath("SCALE", col, scale=w), t.math("MULTIPLY", alpha, w))
                    acc[qg] = term if acc[qg] is None else (t.vmath("ADD", acc[qg][0], term[0]),
                                                            t.math("ADD", acc[qg][1], term[1]))
        Aw = _scalars(t, acc)[:J * sa]
        z = []
        for d in range(D):
            acc = None
            for j in range(J):
                gq = G[j * sg + (d if sg > 1 else 0)]
                aq = Aw[j * sa + (d if sa > 1 else 0)]
                p = t.math("MULTIPLY", gq, aq)
                acc = p if acc is None else t.math("ADD", acc, p)
            z.append(acc)
        val = _color(t, z, md["color"])
        scale = t.math("MULTIPLY", t.math("MULTIPLY", att, on), 1.0 / math.pi)
        scale = t.math("MULTIPLY", scale, t.math("GREATER_THAN", lz, 0.0))
        if not m["cosine_included"]:
            scale = t.math("MULTIPLY", scale, t.math("MAXIMUM", lz, 0.0))
        lit = t.vmath("MULTIPLY", t.vmath("SCALE", val, scale=scale), gin.outputs[socket_name(i, "color")])
        total = lit if total is None else t.vmath("ADD", total, lit)
    em = t.node("ShaderNodeEmission")
    if total is not None:
        t.link(total, em.inputs["Color"])
    else:
        em.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    em.inputs["Strength"].default_value = 1.0
    t.link(em.outputs[0], gout.inputs["Emission"])
    ng["btf_factor_dir"] = factor_dir
    return ng


def _color(t, z, color):
    """Model channels -> RGB vector socket (``factor_images.apply_color`` for rgb / linear)."""
    if color["model"] == "rgb":
        return t.combine(*z[:3])
    M = color["matrix"]
    off = color.get("offset", [0.0] * len(M))
    out = []
    for r in range(3):
        acc = off[r]
        for c in range(len(z)):
            p = t.math("MULTIPLY", z[c], float(M[r][c]))
            acc = p if isinstance(acc, float) and acc == 0.0 else t.math("ADD", acc, p)
        out.append(acc)
    return t.combine(*out)


def build_realtime_material(name, factor_dir, max_lights=4, scene=None):
    """A material evaluating factor images for up to ``max_lights`` lights of ``scene`` (the EEVEE preview)."""
    mat = _fresh_material(name)
    grp = mat.node_tree.nodes.new("ShaderNodeGroup")
    grp.node_tree = build_realtime_group(f"BTF Real-time {name}", factor_dir, max_lights)
    grp.label = "BTF (real-time)"
    _set_output(mat, grp.outputs["Emission"])
    # the surface emits what it reflects; Cycles must not sample it as a light
    mat.cycles.emission_sampling = "NONE"
    mat[PATH_PROP] = "realtime"
    mat[DIR_PROP] = os.path.abspath(os.fspath(factor_dir))
    from .lights import wire_lights
    wire_lights(mat, scene or bpy.context.scene, max_lights)
    return mat
