"""Node-tree building blocks shared by the groups: a typed node builder, data images, local frames, hemi-octahedral lookups, small vector/colour arithmetic, engine outputs."""
from __future__ import annotations

import os

import bpy

from ...btf_addon.errors import BTFError


PATH_PROP = "btf_path"          # the material's reconstruction path: "osl" | "closures" | "realtime"
DIR_PROP = "btf_factor_dir"


# the interface socket type of a socket crossing into or out of a section (``_Tree.section``)
_IFACE = {"VALUE": "NodeSocketFloat", "VECTOR": "NodeSocketVector", "RGBA": "NodeSocketColor",
          "SHADER": "NodeSocketShader", "INT": "NodeSocketInt", "BOOLEAN": "NodeSocketBool"}
# a section is closed at the next ``section()`` once it holds this many nodes (0: no sections, one flat tree)
SECTION_NODES = 150


class _Tree:
    """Nodes and links with plain-number operands: ``t.math("ADD", a, 1.0)``."""

    def __init__(self, tree):
        self.t = tree
        self.root = tree
        self.x = 0
        self.dep = None     # the spare output of the last ``fetch`` (see there)
        self._open = None   # the open section: its tree, group input/output nodes, name, imports (socket pointer ->
        #                     input name) and their root sockets, in input order
        self._closed = {}   # a closed section's tree pointer -> {"node": its group node in root, "go", "exports"}

    def node(self, kind, **props):
        # bpy 5.0.1 updates the whole tree (its topology cache) on every node, link and property set, even one
        # that sets a property to the value it has (0.6 ms each at 700 nodes: a group's build is quadratic in
        # its size), so only what differs from the new node's defaults is set, and the positions are set
        # once per tree at the end (``lay_out``)
        n = self.t.nodes.new(kind)
        for k, v in props.items():
            if getattr(n, k) != v:
                setattr(n, k, v)
        self.x += 1
        return n

    def section(self, name="part"):
        """From here on, nodes go into a nested group (a *section* of the tree) once the open one holds
        ``SECTION_NODES``: bpy's per-call update then walks a section, not the whole group, so a large group
        builds in linear time (``benchmarks/bench_group_build.py``). Cycles and EEVEE inline nested groups,
        so the compiled shader is the same graph. Sockets cross sections on their own (``_resolve``): a root
        socket read in a section becomes one of its inputs, a closed section's socket read later one of its
        outputs. The one thing a caller must not do is link into a node of a section already closed (it
        would need a link back against the sections' order): build such a node where its inputs are known."""
        if not SECTION_NODES:
            return
        if self._open is not None:
            if len(self.t.nodes) < SECTION_NODES:
                return
            self._close()
        tree = bpy.data.node_groups.new(f"{self.root.name} · {name}", "ShaderNodeTree")
        tree["btf_section"] = True
        gi = tree.nodes.new("NodeGroupInput")
        go = tree.nodes.new("NodeGroupOutput")
        self._open = {"tree": tree, "gi": gi, "go": go, "imports": {}, "srcs": [], "name": name}
        self.t = tree

    def _close(self):
        o, self._open = self._open, None
        self.t = self.root
        g = self.root.nodes.new("ShaderNodeGroup")
        g.node_tree = o["tree"]
        g.label = o["name"]
        for i, src in enumerate(o["srcs"]):
            self.root.links.new(src, g.inputs[f"i{i}"])
        self._closed[o["tree"].as_pointer()] = {"node": g, "go": o["go"], "exports": {}}

    def _resolve(self, val, tree):
        """``val`` (a socket of this group's root or of one of its sections) as a socket of ``tree``."""
        vt = val.id_data
        if vt == tree:
            return val
        closed = self._closed.get(vt.as_pointer())
        if closed is not None:
            # a closed section's socket: one of its outputs (made the first time it is read outside)
            key = val.as_pointer()
            name = closed["exports"].get(key)
            if name is None:
                name = f"o{len(closed['exports'])}"
                vt.interface.new_socket(name, in_out="OUTPUT", socket_type=_IFACE[val.type])
                vt.links.new(val, closed["go"].inputs[name])
                closed["exports"][key] = name
            return self._resolve(closed["node"].outputs[name], tree)
        o = self._open
        if o is not None and vt == o["tree"] and tree == self.root:
            # read by the root (its outputs): the open section closes first
            self._close()
            return self._resolve(val, tree)
        if o is not None and tree == o["tree"] and vt == self.root:
            key = val.as_pointer()
            name = o["imports"].get(key)
            if name is None:
                name = f"i{len(o['srcs'])}"
                tree.interface.new_socket(name, in_out="INPUT", socket_type=_IFACE[val.type])
                o["imports"][key] = name
                o["srcs"].append(val)
            return o["gi"].outputs[name]
        raise BTFError(f"a node-group builder linked {val.node.name!r} of {vt.name!r} into {tree.name!r}: "
                       "a section closed already", self.root.name)

    def _in(self, sock, val):
        if isinstance(val, bpy.types.NodeSocket):
            self.link(val, sock)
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
        # setting the (identity) texture mapping runs its update, which flags it as a unit matrix: without
        # that EEVEE gives every image node a mat4 + 2 vec3 of uniforms (96 B; the material's uniform
        # block holds 64 KiB, so a group of more than ~680 fetches would not compile) and a matrix product
        n.texture_mapping.translation = (0.0, 0.0, 0.0)
        self._in(n.inputs["Vector"], vec)
        return n.outputs["Color"], n.outputs["Alpha"]

    def link(self, a, b):
        b.id_data.links.new(self._resolve(a, b.id_data), b)

    def fetch(self, img, u, v, need=4, interpolation="Closest", extension="EXTEND"):
        """RGBA scalars of ``img`` (Closest) at computed coordinates ``(u, v)``: a list of 4 float
        sockets, None where not needed (``need``: a count of leading channels or 4 booleans).

        Two rules of Cycles' SVM compiler (Blender 5.0, measured with its "Peak stack usage"
        report; the stack holds 255 floats and a shader that needs more renders black):
        a Separate node keeps a stack slot for every unlinked output until the shader ends,
        and a computed vector reaching an image's coordinate input goes through a conversion
        node that is compiled after everything else that is ready — so, unordered, the
        coordinates of every fetch of the group would be on the stack at the same time.
        Each fetch therefore takes the previous fetch's spare output as its z coordinate,
        which a flat 2D image lookup ignores (Cycles and EEVEE): the fetches are compiled one
        after the other, and the channels a fetch does not use are consumed by the next one.
        """
        if isinstance(need, int):
            need = [c < need for c in range(4)]
        vec = self.combine(u, v, 0.0 if self.dep is None else self.dep)
        col, alpha = self.image(img, vec, interpolation, extension)
        sep = self.node("ShaderNodeSeparateColor")
        self.link(col, sep.inputs[0])
        outs = list(sep.outputs)[:3] + [alpha]
        self.dep = next((outs[c] for c in range(4) if need[c]), alpha)
        self.sink([outs[c] for c in range(3) if not need[c]])
        return [outs[c] if need[c] else None for c in range(4)]

    def sink(self, socks):
        """Consume otherwise unlinked Separate outputs (see ``fetch``) into the chain value: Combine XYZ
        nodes (all inputs linked, so no EEVEE uniforms), read as a float by the next fetch."""
        items = ([] if self.dep is None else [self.dep]) + [s for s in socks if s is not None]
        while len(items) > 1:
            grp, items = items[:3], items[3:]
            items.insert(0, self.combine(*(grp + [grp[-1]] * (3 - len(grp)))))
        self.dep = items[0] if items else None


def lay_out(tree):
    """Put the nodes of ``tree`` and of the groups nested in it on a loose grid, in creation order, so that a
    built group stays inspectable (the editor's auto-layout is not available headless): one ``foreach_set``
    per tree, which bpy does not follow by a tree update per node (see ``_Tree.node``). Returns ``tree``."""
    todo, seen = [tree], set()
    while todo:
        t = todo.pop()
        if t.name in seen:
            continue
        seen.add(t.name)
        flat = []
        for i in range(1, len(t.nodes) + 1):
            flat += [(i // 40) * 220.0, -(i % 40) * 60.0]
        t.nodes.foreach_set("location", flat)
        todo += [n.node_tree for n in t.nodes if n.bl_idname == "ShaderNodeGroup" and n.node_tree is not None]
    return tree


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


UV_SCALE_PROP = "btf_uv_scale"   # object property: times the sample repeats per UV unit (``shaders.uv_scale``)


def scaled_uv(t, uv):
    """``uv`` (a vector socket) × the object's ``btf_uv_scale`` (an Attribute node of type Object: one value
    per object, the physical scale ``shaders.uv_scale`` writes; unset reads 0, which counts as 1): the
    Mapping-like input every BTF path's UV goes through. A uniform scale leaves the UV tangent, the BTF's
    frame, as it is."""
    a = t.node("ShaderNodeAttribute", attribute_type="OBJECT", attribute_name=UV_SCALE_PROP, label="UV scale")
    s = a.outputs["Fac"]
    s = t.math("ADD", s, t.math("COMPARE", s, 0.0, 0.0))
    return t.vmath("SCALE", uv, scale=s)


def _mapped_uv(t, scaled=True):
    """The group's UV: the active UV map through ``scaled_uv``, or as it is (``scaled`` False: an ID map's
    atlas, already at the physical scale)."""
    uv = t.node("ShaderNodeTexCoord").outputs["UV"]
    return scaled_uv(t, uv) if scaled else uv


def _local_frame(t):
    """(N, tangent x, bitangent y, view V, position P) sockets: the BTF local frame of the shading point."""
    geo = t.node("ShaderNodeNewGeometry")
    tg = t.node("ShaderNodeTangent", direction_type="UV_MAP")
    N = geo.outputs["Normal"]
    T = tg.outputs["Tangent"]
    # y = N × x with x the tangent made orthogonal to N: N × T already has y's direction, and
    # x = y × N (3 nodes, not Gram–Schmidt's 5; EEVEE's tangent is not orthogonal to N, Cycles' is)
    y = t.vmath("NORMALIZE", t.vmath("CROSS_PRODUCT", N, T))
    x = t.vmath("CROSS_PRODUCT", y, N)
    return N, x, y, geo.outputs["Incoming"], geo.outputs["Position"]


def _to_local(t, d, x, y, N):
    return t.vmath("DOT_PRODUCT", d, x), t.vmath("DOT_PRODUCT", d, y), t.vmath("DOT_PRODUCT", d, N)


def _octa_uv(t, lx, ly, lz, pair=False):
    """The hemi-octahedral lookup coordinate of a local direction (``factor_images.octa_encode``):
    a vector socket, or with ``pair`` the float sockets (u, v)."""
    z = t.math("MAXIMUM", lz, 0.0)
    s = t.math("ADD", t.math("ADD", t.math("ABSOLUTE", lx), t.math("ABSOLUTE", ly)), z)
    s = t.math("MAXIMUM", s, 1e-12)
    px, py = t.math("DIVIDE", lx, s), t.math("DIVIDE", ly, s)
    u = t.math("MULTIPLY_ADD", t.math("ADD", px, py), 0.5, 0.5)
    v = t.math("MULTIPLY_ADD", t.math("SUBTRACT", px, py), 0.5, 0.5)
    return (u, v) if pair else t.combine(u, v, 0.0)


def _lookup(t, idx_img, w_img, uv):
    """3 indices and 3 weights (lists of float sockets) from the lookup images at ``uv``.

    ``uv``: a vector socket, or a pair of float sockets (then fetched in order, ``_Tree.fetch``).
    """
    if isinstance(uv, tuple):
        return t.fetch(idx_img, uv[0], uv[1], 3)[:3], t.fetch(w_img, uv[0], uv[1], 3)[:3]
    ci, _ = t.image(idx_img, uv)
    cw, _ = t.image(w_img, uv)
    return list(t.separate(ci)), list(t.separate(cw))


def _set_output(mat, shader_socket):
    nt = mat.node_tree
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    out.location = (400, 0)
    nt.links.new(shader_socket, out.inputs["Surface"])


def _fresh_material(name):
    from ..compat import new_material
    mat = new_material(name)
    nt = mat.node_tree
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    return mat


def _vmadd(t, a, b, c=None):
    """Vector ``a·b + c`` (``a·b`` without ``c``) socket."""
    if c is None:
        return t.vmath("MULTIPLY", a, b)
    n = t.node("ShaderNodeVectorMath", operation="MULTIPLY_ADD")
    for i, v in enumerate((a, b, c)):
        t._in(n.inputs[i], v)
    return n.outputs["Vector"]


def _mix_vec(t, fac, a, b):
    """Vector ``a`` where ``fac`` is 0, ``b`` where it is 1 (a Mix node)."""
    n = t.node("ShaderNodeMix", data_type="VECTOR")
    t._in(n.inputs["Factor"], fac)
    t._in(n.inputs[4], a)
    t._in(n.inputs[5], b)
    return n.outputs[1]


def _engine_output(nt, group_tree, label, target, y, socket):
    """A group node of ``group_tree`` in material tree ``nt`` feeding a Material Output for ``target``
    ("ALL", "CYCLES", "EEVEE") at height ``y``, from the group's output ``socket``."""
    grp = nt.nodes.new("ShaderNodeGroup")
    grp.node_tree = group_tree
    grp.label = label
    grp.location = (0.0, y)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    out.target = target
    out.location = (400.0, y)
    nt.links.new(grp.outputs[socket], out.inputs["Surface"])
    return grp


def _branch(t, hint, slow, fast, label="B hint"):
    """Mix Shader of the two evaluations by the 0/1 ``hint``: Cycles' SVM skips the input it does not take."""
    mix = t.node("ShaderNodeMixShader", label=label)
    t.link(hint, mix.inputs["Fac"])
    t.link(slow, mix.inputs[1])
    t.link(fast, mix.inputs[2])
    return mix.outputs[0]


def _sub_group(name, inputs, outputs):
    """A helper node group: inputs (names of floats, or (name, socket type)), outputs (name, socket type);
    returns (tree, _Tree, input node, output node)."""
    ng, t = _new_group(name)
    for nm in inputs:
        nm, kind = (nm, "NodeSocketFloat") if isinstance(nm, str) else nm
        ng.interface.new_socket(nm, in_out="INPUT", socket_type=kind)
    for nm, kind in outputs:
        ng.interface.new_socket(nm, in_out="OUTPUT", socket_type=kind)
    return ng, t, t.node("NodeGroupInput"), t.node("NodeGroupOutput")


def _instance(t, tree, **inputs):
    """A group node of ``tree`` in ``t`` with its inputs linked / set by name."""
    n = t.node("ShaderNodeGroup")
    n.node_tree = tree
    for k, v in inputs.items():
        t._in(n.inputs[k], v)
    return n


def _matrix(t, z, M, off=None):
    """Sockets/floats z -> the 3 sockets (or floats) M·z + off."""
    out = []
    for r in range(3):
        acc = 0.0 if off is None else float(off[r])
        for c in range(len(z)):
            p = t.math("MULTIPLY", z[c], float(M[r][c]))
            acc = p if isinstance(acc, float) and acc == 0.0 else t.math("ADD", acc, p)
        out.append(acc)
    return out


def _color(t, z, color):
    """Model channels (sockets or floats) -> RGB vector socket, linear colour models ("rgb", "linear")."""
    if color["model"] == "rgb":
        return t.combine(*z[:3])
    M = color["matrix"]
    return t.combine(*_matrix(t, z, M, color.get("offset", [0.0] * len(M))))


def _exp80(t, v):
    """exp(clamp(v, −80, 80)), as ``factor_images.apply_color``."""
    return t.math("EXPONENT", t.math("MINIMUM", t.math("MAXIMUM", v, -80.0), 80.0))
