"""Light wiring: scene lights feed a shader's inputs through drivers, so moving a light re-lights the BTF.

OSL sees no lights and node groups have no light loop, so every light becomes
a *slot* of input sockets named ``L{i}_<field>``; :func:`wire_lights` puts a
driver on each socket present on the node, reading the light object's world
matrix and light data. Drivers are evaluated by the depsgraph, so a moved or
re-coloured light updates the viewport and final renders without any handler.

Slot fields (world space):

=========  ======  ==========================================================
``pos``    vector  light position (column 3 of ``matrix_world``)
``zaxis``  vector  the light's local +Z axis (column 2); it shines along −Z
``xaxis``  vector  local +X (column 0, includes object scale; area lights)
``yaxis``  vector  local +Y (column 1, includes object scale; area lights)
``color``  color   ``light.color × light.energy`` (W/m² for suns, W otherwise)
``spot``   vector  ``(cos(spot_size/2), (1 − cos(spot_size/2))·spot_blend, 0)``
``size``   vector  area ``(size_x, size_y, 0)`` in light-local units
``kind``   float   0 unused slot, 1 point, 2 sun, 3 spot, 4 area (constant)
``radius`` float   the light's extent: a sun's angular radius ``angle/2`` (rad), a point or
                   spot's ``shadow_soft_size`` (m), half an area light's diagonal (m, light-local
                   units); the real-time group's lamp cone (``nodegroups.realtime``) holds it
=========  ======  ==========================================================

Adding or removing a light, or changing a light's type or area shape, changes
the scene's *light signature*; the OSL shader's source depends on it (only
the light blocks the scene has are compiled), so :func:`wire_lights`
regenerates the script of an OSL node whose signature is stale, and the
``depsgraph_update_post`` handler (:func:`register`) calls it for every
material that was wired. The world HDRI is handled the same way: a changed
environment image or strength re-runs the median cut
(``osl_material.sync_environment``).

A real-time node group built for the scene's light kinds only (``nodegroups.build_realtime_group(…,
light_kinds=…)``, as packing builds it; recorded in the group's ``btf_light_kinds``) has no code for the
other kinds: when the lights wired to it include a kind it lacks (a point light added to a sun-only scene),
:func:`wire_lights` rebuilds the group with the union of both and swaps it in for every group node that
used it (any material: a group with more kinds renders the same for every one of them). A kind that goes
away keeps the larger group: it renders identically, and removing and re-adding a light (or undoing and
redoing it) would otherwise rebuild the group — about a second — each time.
"""
from __future__ import annotations

import bpy

KIND_CODE = {"POINT": 1, "SUN": 2, "SPOT": 3, "AREA": 4}
# the OSL shader's parameters per light kind (``osl_material.source``); "radius" is the real-time group's only
FIELDS_BY_KIND = {
    "POINT": ("pos", "color"),
    "SUN": ("zaxis", "color"),
    "SPOT": ("pos", "zaxis", "color", "spot"),
    "AREA": ("pos", "xaxis", "yaxis", "zaxis", "color", "size"),
}
ALL_FIELDS = ("pos", "zaxis", "xaxis", "yaxis", "color", "spot", "size", "kind", "radius")
SIGNATURE_PROP = "btf_light_signature"
_MATRIX_COLUMN = {"xaxis": 0, "yaxis": 1, "zaxis": 2, "pos": 3}


def socket_name(i, field):
    return f"L{i}_{field}"


def scene_lights(scene, max_lights=None):
    """The lights that render, in a stable order (by name); at most ``max_lights``."""
    lights = sorted((o for o in scene.objects
                     if o.type == "LIGHT" and not o.hide_render and o.data.type in KIND_CODE),
                    key=lambda o: o.name)
    return lights if max_lights is None else lights[:max_lights]


# what the real-time group lights each light type as (``nodegroups.LIGHT_KIND_OF``: spot and area as points)
REALTIME_KIND = {"POINT": "point", "SUN": "sun", "SPOT": "point", "AREA": "point"}
LIGHT_KINDS_PROP = "btf_light_kinds"


def realtime_kinds(lights):
    """The real-time group's kinds for these light objects: a sorted subset of ["point", "sun"]."""
    return sorted({REALTIME_KIND[o.data.type] for o in lights})


def scene_realtime_kinds(scene, max_lights=None):
    """:func:`realtime_kinds` of the lights a real-time group with ``max_lights`` slots is wired to."""
    return realtime_kinds(scene_lights(scene, max_lights))


def light_signature(lights):
    """What the OSL source depends on: the kinds (and area shapes) of the lights, in order."""
    return ";".join(f"{o.data.type}:{o.data.shape if o.data.type == 'AREA' else ''}" for o in lights)


def _clear_drivers(sock):
    n = len(sock.default_value) if hasattr(sock.default_value, "__len__") else 0
    if n:
        for k in range(n):
            sock.driver_remove("default_value", k)
    else:
        sock.driver_remove("default_value")


def _driver(sock, index, kind, variables):
    """A fresh driver of type ``kind`` on ``sock`` (component ``index``) reading
    ``variables`` = [(name, id_type, id, data_path)] as single properties."""
    fc = sock.driver_add("default_value", index) if index is not None else sock.driver_add("default_value")
    d = fc.driver
    d.type = kind
    for v in list(d.variables):
        d.variables.remove(v)
    for name, id_type, ident, path in variables:
        v = d.variables.new()
        v.name = name
        v.type = "SINGLE_PROP"
        v.targets[0].id_type = id_type
        v.targets[0].id = ident
        v.targets[0].data_path = path
    return fc


def _prop_driver(sock, index, obj, id_type, path):
    return _driver(sock, index, "SUM", [("p", id_type, obj, path)])


def _expr_driver(sock, index, light, expr, props):
    fc = _driver(sock, index, "SCRIPTED", [(name, "LIGHT", light, path) for name, path in props.items()])
    # only Blender's simple-expression subset, so the driver runs without Python auto-exec
    fc.driver.expression = expr
    return fc


def _wire_slot(node, i, obj):
    light = obj.data
    for field in ALL_FIELDS:
        sock = node.inputs.get(socket_name(i, field))
        if sock is None:
            continue
        _clear_drivers(sock)
        if field in _MATRIX_COLUMN:
            c = _MATRIX_COLUMN[field]
            for r in range(3):
                # RNA indexes matrix_world column first: [c][r] is row r of column c
                _prop_driver(sock, r, obj, "OBJECT", f"matrix_world[{c}][{r}]")
        elif field == "color":
            for k in range(3):
                _expr_driver(sock, k, light, "c*e", {"c": f"color[{k}]", "e": "energy"})
        elif field == "spot":
            if light.type == "SPOT":
                _expr_driver(sock, 0, light, "cos(s/2)", {"s": "spot_size"})
                _expr_driver(sock, 1, light, "(1-cos(s/2))*b", {"s": "spot_size", "b": "spot_blend"})
            sock.default_value[2] = 0.0
        elif field == "size":
            if light.type == "AREA":
                _prop_driver(sock, 0, light, "LIGHT", "size")
                _prop_driver(sock, 1, light, "LIGHT",
                             "size_y" if light.shape in ("RECTANGLE", "ELLIPSE") else "size")
            sock.default_value[2] = 0.0
        elif field == "kind":
            sock.default_value = float(KIND_CODE[light.type])
        elif field == "radius":
            if light.type == "SUN":
                _expr_driver(sock, None, light, "a/2", {"a": "angle"})
            elif light.type in ("POINT", "SPOT"):
                _prop_driver(sock, None, light, "LIGHT", "shadow_soft_size")
            elif light.shape in ("RECTANGLE", "ELLIPSE"):
                _expr_driver(sock, None, light, "sqrt(x*x+y*y)/2", {"x": "size", "y": "size_y"})
            else:
                _expr_driver(sock, None, light, "x*0.7071068", {"x": "size"})


def _clear_slot(node, i):
    for field in ALL_FIELDS:
        sock = node.inputs.get(socket_name(i, field))
        if sock is None:
            continue
        _clear_drivers(sock)
        if field in ("kind", "radius"):
            sock.default_value = 0.0
        elif field == "color":
            sock.default_value = (0.0, 0.0, 0.0, 1.0)


def slot_count(node):
    """How many light slots a node's inputs offer."""
    n = 0
    while any(node.inputs.get(socket_name(n, f)) is not None for f in ALL_FIELDS):
        n += 1
    return n


# An OSL BTF node regenerates its source when the lights or the world change. osl_material (above this
# module: it builds on wire_lights) installs how at import; shaders.register() gives a loader that imports
# it on first need, so registering stays light (numpy, the factor-image layer) until a BTF OSL node shows up.
_osl_hooks = {}
_osl_loader = []


def set_osl_loader(load):
    """``load()`` imports osl_material (which then calls :func:`set_osl_hooks`); called when a node needs it."""
    _osl_loader[:] = [load]


def set_osl_hooks(sync_environment, regenerate, env_stale):
    """Install the OSL node's callbacks: ``sync_environment(node, scene) -> bool`` (the world changed),
    ``regenerate(node, lights)`` (new source for these lights), ``env_stale(node, scene) -> bool``."""
    _osl_hooks.update(sync_environment=sync_environment, regenerate=regenerate, env_stale=env_stale)


def _osl():
    if not _osl_hooks and _osl_loader:
        _osl_loader[0]()
    if not _osl_hooks:     # an OSL BTF node exists only where osl_material was imported (or registered)
        raise RuntimeError("shaders.osl_material is not loaded: call shaders.register() first")
    return _osl_hooks


# A real-time group with recorded light kinds is rebuilt by nodegroups (above this module: it builds on the
# light slots); shaders.register() gives a loader that imports it when a group first needs a rebuild.
_realtime_loader = []


def set_realtime_loader(load):
    """``load()`` returns the module with ``build_realtime_group`` (shaders.nodegroups)."""
    _realtime_loader[:] = [load]


def _realtime_builder():
    if not _realtime_loader:
        raise RuntimeError("no real-time group builder: call shaders.register() first")
    return _realtime_loader[0]().build_realtime_group


def _kinds_missing(node, lights):
    """The kinds of ``lights`` that the real-time group of ``node`` has no code for (sorted; [] if none,
    or if the group evaluates every kind)."""
    tree = getattr(node, "node_tree", None)
    if node.bl_idname != "ShaderNodeGroup" or tree is None or LIGHT_KINDS_PROP not in tree:
        return []
    have = set(tree[LIGHT_KINDS_PROP])
    return [k for k in realtime_kinds(lights) if k not in have]


def _nested_trees(tree):
    out, todo = [], [tree]
    while todo:
        t = todo.pop()
        for n in t.nodes:
            if n.bl_idname == "ShaderNodeGroup" and n.node_tree is not None and n.node_tree not in out:
                out.append(n.node_tree)
                todo.append(n.node_tree)
    return out


def remove_unused_group(tree):
    """Remove node group ``tree`` (no users left) and every helper group nested in it that nothing else uses then
    (a helper used by two of them, the block group by the lamp slot and the world suns, goes once both are gone)."""
    names = [t.name for t in _nested_trees(tree)]
    bpy.data.node_groups.remove(tree)
    gone = True
    while gone:
        gone = False
        for nm in list(names):
            t = bpy.data.node_groups.get(nm)
            if t is None or t.users == 0:
                if t is not None:
                    bpy.data.node_groups.remove(t)
                names.remove(nm)
                gone = True


def rebuild_for_kinds(node, kinds):
    """Rebuild the real-time group of ``node`` with ``kinds`` (same folder, slots and fast path) and put the
    new group into every group node that used the old one; the old group and its nested groups are removed
    once nothing uses them, and the new one takes the old name. Returns the new group."""
    old = node.node_tree
    name = old.name
    world = old.get("btf_world")
    world = None if world is None else {"suns": int(world["suns"]), "order": int(world["order"]),
                                        "views": str(world.get("views", "blend"))}
    new = _realtime_builder()(f"{name} (kinds)", old["btf_factor_dir"], slot_count(node), sorted(kinds),
                              fast_path=bool(old.get("btf_fast_path", True)),
                              corners=str(old.get("btf_corners", "blend")), world=world)
    for k in old.keys():            # what other code recorded on the group carries over
        if k not in new:
            new[k] = old[k]
    for tree in [m.node_tree for m in bpy.data.materials if m.node_tree is not None] + list(bpy.data.node_groups):
        if tree == new:
            continue
        for n in tree.nodes:
            if n.bl_idname == "ShaderNodeGroup" and n.node_tree == old:
                # the world inputs (suns, SH: plain values on the node) carry over by name
                keep = {s.name: tuple(s.default_value) if hasattr(s.default_value, "__len__") else s.default_value
                        for s in n.inputs if not s.name.startswith("L") and hasattr(s, "default_value")}
                n.node_tree = new
                for s in n.inputs:
                    if s.name in keep:
                        s.default_value = keep[s.name]
    if old.users == 0:
        remove_unused_group(old)
        new.name = name
    return new


def _is_btf_osl(node):
    return node.bl_idname == "ShaderNodeScript" and bool(node.get("btf_osl"))


def _targets(material_or_node):
    if isinstance(material_or_node, bpy.types.Material):
        tree = material_or_node.node_tree
        return [n for n in tree.nodes if _is_btf_osl(n) or slot_count(n) > 0] if tree else []
    return [material_or_node]


def wire_lights(material_or_node, scene, max_lights=None):
    """Drive the light-slot inputs of a material's BTF nodes (or of one node) from ``scene``'s lights.

    An OSL BTF node gets exactly one slot per light (its script is regenerated
    when the light signature changed); any other node (a node group with
    ``L{i}_*`` inputs) gets the first ``min(slots, max_lights)`` lights and its
    remaining slots are switched off. A real-time group built for fewer light kinds than its wired lights
    have is rebuilt first (:func:`rebuild_for_kinds`). Returns the wired light objects.
    """
    lights = scene_lights(scene, max_lights)
    sig = light_signature(lights)
    for node in _targets(material_or_node):
        if _is_btf_osl(node):
            osl = _osl()
            env_changed = osl["sync_environment"](node, scene)
            if node.get(SIGNATURE_PROP) != sig or env_changed:
                osl["regenerate"](node, lights)
                node[SIGNATURE_PROP] = sig
            use = lights
        else:
            use = lights[:slot_count(node)]
            missing = _kinds_missing(node, use)
            if missing:
                rebuild_for_kinds(node, set(node.node_tree[LIGHT_KINDS_PROP]) | set(missing))
        for i, obj in enumerate(use):
            _wire_slot(node, i, obj)
        for i in range(len(use), slot_count(node)):
            _clear_slot(node, i)
        node["btf_max_lights"] = -1 if max_lights is None else int(max_lights)
    if isinstance(material_or_node, bpy.types.Material):
        material_or_node[SIGNATURE_PROP] = sig
        material_or_node["btf_max_lights"] = -1 if max_lights is None else int(max_lights)
    return lights


@bpy.app.handlers.persistent
def _on_depsgraph_update(scene, depsgraph=None):
    for mat in bpy.data.materials:
        if SIGNATURE_PROP not in mat:
            continue
        ml = int(mat.get("btf_max_lights", -1))
        lights = scene_lights(scene, None if ml < 0 else ml)
        stale = light_signature(lights) != mat[SIGNATURE_PROP]
        if not stale and mat.node_tree is not None:
            stale = any(_osl()["env_stale"](n, scene) for n in mat.node_tree.nodes if _is_btf_osl(n))
        if not stale and mat.node_tree is not None:
            # an undo can bring back a group of fewer kinds under the same lights
            stale = any(_kinds_missing(n, lights[:slot_count(n)]) for n in mat.node_tree.nodes
                        if n.bl_idname == "ShaderNodeGroup")
        if stale:
            wire_lights(mat, scene, None if ml < 0 else ml)


def register():
    if _on_depsgraph_update not in bpy.app.handlers.depsgraph_update_post:
        bpy.app.handlers.depsgraph_update_post.append(_on_depsgraph_update)


def unregister():
    if _on_depsgraph_update in bpy.app.handlers.depsgraph_update_post:
        bpy.app.handlers.depsgraph_update_post.remove(_on_depsgraph_update)
