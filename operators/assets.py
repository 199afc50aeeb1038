"""An asset library of ready BTF materials and their node groups (Asset Browser › "BTF Materials").

:func:`write_asset_library` simulates a few built-in samples, compresses them (FMF), builds their real-time
and native-closure materials, packs their images (the asset file is self-contained, and packed images stay
exact under OSL too: see ``apply_material.keep_node_groups_exact``), marks the materials and their node
groups as assets in two catalogs, writes ``btf_assets.blend`` and ``blender_assets.cats.txt`` into the add-on
cache and registers the folder as an asset library in the preferences. The datablocks it built are removed
from the open file again: writing the library changes nothing in the user's scene.
"""
from __future__ import annotations

import os

import bpy

from ..btf_addon.errors import BTFError

ASSET_FILE = "btf_assets.blend"
CATS_FILE = "blender_assets.cats.txt"
LIBRARY_NAME = "BTF Materials"
CATALOG_PATHS = ("BTF", "BTF/Materials", "BTF/Materials/Real-time", "BTF/Materials/Native closures",
                 "BTF/Node Groups")


def catalogs():
    """``{catalog path: id}``; the ids are uuid5 of the path, stable: re-writing the library keeps the user's
    catalog references (uuid imported here, not when the add-on registers)."""
    import uuid
    ns = uuid.UUID("6f1b1c2e-8a7e-4bde-9d55-0b7c0d2f3a11")
    return {path: str(uuid.uuid5(ns, path)) for path in CATALOG_PATHS}
READY = (("corduroy", "realtime"), ("leather", "realtime"), ("plaster", "closures"), ("stone", "closures"))


def catalog_text():
    """``blender_assets.cats.txt``: version line, then ``uuid:path:simple name`` per catalog."""
    lines = ["# BTF Materials asset catalogs (written by the add-on)", "VERSION 1", ""]
    lines += [f"{cid}:{path}:{path.replace('/', '-')}" for path, cid in catalogs().items()]
    return "\n".join(lines) + "\n"


def _groups(mat):
    from .collect import _trees
    return [t for t in _trees(mat)[1:]]


def write_asset_library(folder, ready=READY, texels=32, register=True):
    """Write the library into ``folder``; returns ``{"blend", "catalogs", "materials", "node_groups",
    "library"}`` (names; ``library`` the preferences entry's name or None)."""
    from ..btf_addon.capture import gonio
    from ..btf_addon.data.btf import write_native
    from ..btf_addon.compress import encode, load_methods
    from ..btf_addon.render import factor_images as fi
    from ..shaders import nodegroups
    os.makedirs(folder, exist_ok=True)
    work = os.path.join(folder, "sources")
    load_methods()
    from .apply_material import _remove_new, _snapshot
    before = _snapshot()
    ids, mats, groups, cats = set(), [], [], catalogs()
    try:
        for kind, path in ready:
            src = os.path.join(work, f"{kind}-{texels}")
            if not os.path.isfile(os.path.join(src, "btf.json")):
                write_native(gonio.make_sample(kind, texels=texels, seed=0), src)
            name = f"BTF {kind.capitalize()} ({'real-time' if path == 'realtime' else 'closures'})"
            if path == "realtime":
                fdir = src + ".fmf4.factors"
                if not os.path.isfile(os.path.join(fdir, fi.MANIFEST)):
                    from ..btf_addon.formats import open_btf
                    fi.write_factor_images(encode(open_btf(src), "fmf", components=4), fdir)
                mat = nodegroups.build_realtime_material(name, fdir, 4, None)
                cat = "BTF/Materials/Real-time"
            else:
                cdir = nodegroups.ensure_closure_dir(src, out_dir=src + ".closure")
                mat = nodegroups.build_closure_material(name, cdir)
                cat = "BTF/Materials/Native closures"
            mat["btf_source"] = src
            # the material's own groups are assets; the groups nested in them (blocks, lamp slots, sections) are
            # parts of those, written with them but not offered alone in the Asset Browser
            for t in (n.node_tree for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeGroup" and n.node_tree):
                if t not in groups:
                    groups.append(t)
            for n in (n for t in [mat.node_tree] + _groups(mat) for n in t.nodes):
                if n.bl_idname == "ShaderNodeTexImage" and n.image is not None and not n.image.packed_file:
                    n.image.pack()
            mat.asset_mark()
            mat.asset_data.catalog_id = cats[cat]
            mat.asset_data.description = f"Simulated {kind} BTF ({texels}² texels), {path} path"
            mat.asset_data.tags.new(kind)
            mat.asset_data.tags.new("BTF")
            mats.append(mat)
        for g in groups:
            g.asset_mark()
            g.asset_data.catalog_id = cats["BTF/Node Groups"]
        ids = set(mats) | set(groups)
        blend = os.path.join(folder, ASSET_FILE)
        tmp = blend + ".tmp.blend"
        bpy.data.libraries.write(tmp, ids, fake_user=True, path_remap="NONE", compress=True)
        os.replace(tmp, blend)
        cats = os.path.join(folder, CATS_FILE)
        with open(cats + ".tmp", "w") as f:
            f.write(catalog_text())
        os.replace(cats + ".tmp", cats)
        result = {"blend": blend, "catalogs": cats, "materials": [m.name for m in mats],
                  "node_groups": [g.name for g in groups], "library": None}
    finally:
        _remove_new(before)     # the open file is left as it was
    if register:
        result["library"] = register_library(folder)
    return result


def register_library(folder, name=LIBRARY_NAME):
    """An asset-library entry in the preferences for ``folder`` (reused when one points there); its name."""
    libs = bpy.context.preferences.filepaths.asset_libraries
    folder = os.path.abspath(folder)
    for lib in libs:
        if os.path.abspath(bpy.path.abspath(lib.path)) == folder:
            return lib.name
    try:
        lib = libs.new(name=name, directory=folder)
    except TypeError:                         # older signature: the operator
        bpy.ops.preferences.asset_library_add(directory=folder)
        lib = libs[-1]
        lib.name = name
    return lib.name


class BTF_OT_write_asset_library(bpy.types.Operator):
    """Write ready BTF materials and their node groups as an asset library (in the add-on cache) and add it to
    the Asset Browser"""

    bl_idname = "btf.write_asset_library"
    bl_label = "Write BTF Asset Library"
    bl_options = {"REGISTER"}

    texels: bpy.props.IntProperty(name="Texels", default=32, min=4, max=256)

    def execute(self, context):
        from .prefs import cache_dir
        try:
            res = write_asset_library(os.path.join(cache_dir(context), "assets"), texels=self.texels)
        except (BTFError, OSError, RuntimeError) as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"{len(res['materials'])} materials, {len(res['node_groups'])} node groups -> "
                              f"{res['blend']} (asset library {res['library']!r})")
        return {"FINISHED"}


classes = (BTF_OT_write_asset_library,)
register, unregister = bpy.utils.register_classes_factory(classes)
