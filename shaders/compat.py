"""What differs between the Blender versions the manifest claims (4.2 LTS, 4.5 LTS, 5.0), in one place.

* Before 5.0 a new material or world has no node tree until ``use_nodes`` is set
  (5.0 always gives one and deprecates the switch).
* EEVEE's engine id is ``BLENDER_EEVEE_NEXT`` in 4.2–4.5 and ``BLENDER_EEVEE`` from 5.0.
"""
from __future__ import annotations

import bpy

NODES_ALWAYS = bpy.app.version >= (5, 0, 0)
EEVEE_ENGINE = "BLENDER_EEVEE" if bpy.app.version >= (5, 0, 0) else "BLENDER_EEVEE_NEXT"


def with_nodes(idblock):
    """``idblock`` (a material or world) with its node tree (Blender's default nodes in it); returns it."""
    if not NODES_ALWAYS and idblock.node_tree is None:
        idblock.use_nodes = True
    return idblock


def new_material(name):
    """A new material that has a node tree on every supported Blender."""
    return with_nodes(bpy.data.materials.new(name))


def new_world(name):
    """A new world that has a node tree on every supported Blender."""
    return with_nodes(bpy.data.worlds.new(name))


def tree_nodes(tree):
    """Every node of ``tree`` and of the node groups nested in it, each group's tree once (None: nothing)."""
    trees, seen = [tree] if tree is not None else [], set()
    while trees:
        t = trees.pop()
        if t.name in seen:
            continue
        seen.add(t.name)
        for n in t.nodes:
            yield n
            if n.bl_idname == "ShaderNodeGroup" and n.node_tree is not None:
                trees.append(n.node_tree)
