"""Building BTF materials from a folder the user chose: what the folder is, what each path needs, the build.

The logic behind *Apply BTF material*, the import, packing and ``btf batch``; the operators
(``operators/apply_material.py``) are thin callers of it. No preference lookup here: where a read-only
source's derived files go (``cache_dir``) is a parameter the operator fills from the add-on preferences;
without one it is the core cache's ``blender`` folder (``btf_addon.capture.gonio.cache_dir``).
"""
from __future__ import annotations

import os

import bpy

from ..btf_addon.errors import BTFError

# a measured BTF has no factor images of its own: the real-time group (and OSL, when the raw table is too
# large) gets them from an FMF compression made beside it, as `compress --method fmf --components 8` would
REALTIME_FROM_MEASURED = {"method": "fmf", "components": 8}


def describe_source(source):
    """What a chosen folder is, read from its manifest only (cheap: the panel asks on every redraw).

    Returns ``{"kind": "factors" | "closure" | "compressed" | "measured", "method": str | None,
    "raw": bool}``; ``raw`` is a factor-image folder holding the raw table (set mode "pair").
    """
    from ..btf_addon.data.btf import read_manifest
    from ..btf_addon.compress import closurefit
    from ..btf_addon.compress.base import COMPRESSED_MANIFEST
    from ..btf_addon.render import factor_images as fi
    source = os.fspath(source)
    if os.path.isfile(os.path.join(source, fi.MANIFEST)):
        m, _ = read_manifest(source, fi.MANIFEST, "factor-image folder")
        model = m.get("model") if isinstance(m.get("model"), dict) else {}
        return {"kind": "factors", "method": m.get("method"), "raw": model.get("set_mode") == "pair"}
    if os.path.isfile(os.path.join(source, closurefit.CLOSURE_MANIFEST)):
        return {"kind": "closure", "method": "closure", "raw": False}
    if os.path.isfile(os.path.join(source, COMPRESSED_MANIFEST)):
        m, _ = read_manifest(source, COMPRESSED_MANIFEST, "compressed BTF container")
        return {"kind": "compressed", "method": m.get("method"), "raw": False}
    return {"kind": "measured", "method": None, "raw": False}


def unavailable_reason(path, info):
    """Why reconstruction ``path`` cannot be made from a source described by ``info`` (describe_source),
    or None when it can (directly, or from what is made beside the source)."""
    from ..btf_addon.render import factor_images as fi
    kind = info["kind"]
    if path == "closures":
        if kind == "factors":
            return "a factor-image folder holds no BTF to fit closures to: apply from the BTF or compressed BTF"
        return None
    # osl and realtime read factor images
    if kind == "closure":
        return "a closure-image folder holds only the closure fit: apply from the BTF it was fitted to"
    if kind == "compressed" and info["method"] not in fi.ADAPTERS and info["method"] != "raw":
        if path == "realtime":
            return f"method {info['method']!r} has no factor images for the real-time group (FMF, DFMF, PCMF, " \
                   "PVMF, tensor have)"
        return None                                   # OSL evaluates its decode as the raw table
    if path == "realtime" and kind == "factors" and info["raw"]:
        return "these factor images are the raw table, which the real-time group does not evaluate: apply " \
               "from the BTF or a compressed BTF"
    return None


def default_cache_dir():
    """The cache of a build without add-on preferences (scripts, ``btf batch``): ``<btf_addon cache>/blender``."""
    from ..btf_addon.capture.gonio import cache_dir as core_cache
    path = os.path.join(core_cache(), "blender")
    os.makedirs(path, exist_ok=True)
    return path


def derived_base(source, cache_dir=None):
    """Where files made from ``source`` go, less their suffix (``.factors``, ``.closure``): beside it when its
    folder is writable, else in ``cache_dir`` (``derived/<name>-<hash of the path>``): a folder, or a function
    returning one (asked only here: a preference lookup that creates the folder), or None (the default cache)
    — never a failed write beside a read-only source (a mounted library, a shared drive)."""
    source = os.path.abspath(os.fspath(source)).rstrip(os.sep)
    if os.access(os.path.dirname(source), os.W_OK):
        return source
    import hashlib
    key = hashlib.sha1(source.encode()).hexdigest()[:12]
    if callable(cache_dir):
        cache_dir = cache_dir()
    folder = os.path.join(cache_dir or default_cache_dir(), "derived")
    os.makedirs(folder, exist_ok=True)
    return os.path.join(folder, f"{os.path.basename(source)}-{key}")


def factor_dir_for(source, path="osl", cache_dir=None):
    """A factor-image folder for ``source`` and reconstruction ``path`` ("osl" | "realtime"), checked
    against the sizes and checksums its factors.json records.

    A factor-image folder is used as it is. From a compressed BTF with a factor-image layout (FMF, DFMF,
    PVMF, PCMF, tensor, Bonn) its factors are written beside it (``<source>.factors``). From a measured
    BTF (or a model without a layout) OSL gets the raw table when it fits, and the real-time group (or
    OSL, for a large BTF) an FMF compression (``<source>.fmf8.factors``). ``cache_dir``: see
    :func:`derived_base`.
    """
    from ..btf_addon.render import factor_images as fi
    source = os.path.abspath(os.fspath(source))
    info = describe_source(source)
    reason = unavailable_reason(path, info)
    if reason:
        raise BTFError(reason, source)
    if info["kind"] == "factors":
        fi.check_factor_files(source)
        return source
    direct = info["kind"] == "compressed" and (info["method"] in fi.ADAPTERS or info["method"] == "raw")
    base = derived_base(source, cache_dir)
    # (folder, how to make it), first choice first
    if direct:
        plans = [(base + ".factors", "factors")]
    else:
        plans = ([(base + ".factors", "raw")] if path == "osl" else []) + [(base + ".fmf8.factors", "fmf")]
    obj = None
    for out, how in plans:
        if os.path.isfile(os.path.join(out, fi.MANIFEST)):
            try:
                fi.check_factor_files(out)
                return out
            except BTFError:
                pass        # made by us from the source and damaged since: made again
        if obj is None:
            from ..btf_addon.formats import open_btf
            obj = open_btf(source)
        if how == "factors":
            fi.write_factor_images(obj, out)
        elif how == "raw":
            try:
                fi.write_factor_images(obj, out, raw=True)
            except BTFError as e:
                if "tiny" not in str(e):
                    raise
                continue    # too large for the raw table: the FMF below
        else:
            from ..btf_addon.compress import encode, load_methods
            load_methods()
            params = dict(REALTIME_FROM_MEASURED)
            fi.write_factor_images(encode(obj, params.pop("method"), **params), out)
        return out
    raise BTFError("no factor images could be made", source)   # unreachable: the FMF plan always returns


# the most model scalars (terms × (spatial + angular channels)) an OSL material's EEVEE output takes as they are:
# twice FMF-8's 36. The group's node count grows with them and its build time with the square of that (bpy
# 5.0.1 re-sorts the whole tree on every node and link): a full-rank DFMF (96 scalars at 8² texels, a Bonn
# file's hundreds) took ~200 s to apply for a preview EEVEE shows
EEVEE_MAX_SCALARS = 72


def _model_scalars(factor_dir):
    from ..btf_addon.data.btf import read_manifest
    from ..btf_addon.render.factor_images import MANIFEST
    m, mp = read_manifest(os.fspath(factor_dir), MANIFEST, "factor-image folder")
    try:
        md = m["model"]
        return int(md["n_terms"]) * (int(md["spatial_channels"]) + int(md["angular_channels"]))
    except (KeyError, TypeError, ValueError) as e:
        raise BTFError(f"corrupt manifest (model: {e!r})", mp) from None


def eevee_factor_dir(source, osl_dir, cache_dir=None):
    """The factor folder of an OSL material's EEVEE output (EEVEE has no OSL): the OSL folder when the exact
    real-time group evaluates it and it has at most ``EEVEE_MAX_SCALARS`` model scalars, else an FMF-8
    compression of ``source`` made beside it (``<source>.fmf8.factors``, as the real-time path makes from a
    measured BTF: the OSL folder of a small measured BTF is its raw table, that of a full-rank DFMF too large
    to build in seconds); a factor folder chosen as the source is used as it is (nothing to compress), None
    for one of raw-table images (no EEVEE output). ``cache_dir``: see :func:`derived_base`."""
    from .osl_material import realtime_reason
    from ..btf_addon.render import factor_images as fi
    evaluable = realtime_reason(osl_dir) is None
    if evaluable and _model_scalars(osl_dir) <= EEVEE_MAX_SCALARS:
        return osl_dir
    source = os.path.abspath(os.fspath(source))
    if describe_source(source)["kind"] == "factors":
        # a factor folder holds no BTF to compress: its own model however large, none for the raw table
        return osl_dir if evaluable else None
    out = derived_base(source, cache_dir) + ".fmf8.factors"
    if os.path.isfile(os.path.join(out, fi.MANIFEST)):
        try:
            fi.check_factor_files(out)
            return out
        except BTFError:
            pass            # made by us and damaged since: made again
    from ..btf_addon.compress import encode, load_methods
    from ..btf_addon.formats import open_btf
    load_methods()
    params = dict(REALTIME_FROM_MEASURED)
    fi.write_factor_images(encode(open_btf(source), params.pop("method"), **params), out)
    return out


# whether a material was built with its shadowed outputs (``build_material(shadows=…)``; a rebuild keeps it)
SHADOWS_PROP = "btf_shadows"


def build_material(path, source, scene, name="BTF", max_lights=4, closure_views="stochastic", cache_dir=None,
                   light_kinds=None, shadows=True, eevee=True):
    """One material of reconstruction ``path`` ("osl" | "closures" | "realtime") for ``source``;
    ``shadows``: the real-time group's shadowed outputs (Cycles: each lamp and world sun as a Toon BSDF
    pointed at it, so Cycles traces its shadow; EEVEE: their visibility through Shader to RGB), for the
    real-time path and the OSL material's EEVEE output (False: the noise-free emission-only outputs);
    ``eevee``: False gives the OSL material no EEVEE output (a Cycles-only render job: batch; the real-time
    group's build is most of an OSL material's); the other paths serve both engines from one group anyway;
    ``closure_views``: how the closures path combines views ("stochastic" | "values" | "blend",
    ``nodegroups.build_closure_group``); ``light_kinds``: the
    real-time group's light kinds (None: every slot a sun or a point light; see
    ``nodegroups.build_realtime_group``); ``cache_dir``: see :func:`derived_base`."""
    from . import nodegroups
    if path == "closures":
        reason = unavailable_reason(path, describe_source(source))
        if reason:
            raise BTFError(reason, source)
        closure_dir = nodegroups.ensure_closure_dir(source, out_dir=derived_base(source, cache_dir) + ".closure")
        return nodegroups.build_closure_material(name, closure_dir, views=closure_views)
    if path == "realtime":
        mat = nodegroups.build_realtime_material(name, factor_dir_for(source, "realtime", cache_dir), max_lights,
                                                 scene, light_kinds=light_kinds, lamp_shadows=shadows)
        mat[SHADOWS_PROP] = bool(shadows)
        return mat
    if path == "osl":
        from . import osl_material
        osl_dir = factor_dir_for(source, "osl", cache_dir)
        mat = osl_material.build_osl_material(name, osl_dir, scene,
                                              eevee=eevee_factor_dir(source, osl_dir, cache_dir) if eevee else None,
                                              eevee_lights=max_lights, eevee_shadows=shadows)
        mat[nodegroups.PATH_PROP] = "osl"
        mat[SHADOWS_PROP] = bool(shadows)
        return mat
    raise BTFError(f"unknown reconstruction path {path!r} (osl, closures, realtime)")


# the datablocks a material build creates: removed again when the build fails
_BUILT_COLLECTIONS = ("materials", "node_groups", "images", "texts")


def snapshot_datablocks():
    """The materials, node groups, images and texts that exist now (for :func:`remove_new_datablocks`)."""
    return {c: set(getattr(bpy.data, c)[:]) for c in _BUILT_COLLECTIONS}


def remove_new_datablocks(before):
    """Remove what was created since ``before`` (a failed build leaves no orphan material or group)."""
    for c in _BUILT_COLLECTIONS:
        coll = getattr(bpy.data, c)
        for block in [b for b in coll[:] if b not in before[c]]:
            coll.remove(block)


def apply_btf_material(objects, path, source, scene, max_lights=4, name=None, closure_views="stochastic",
                       cache_dir=None, light_kinds=None, shadows=True, eevee=True):
    """Give every mesh in ``objects`` one new BTF material (replacing its first slot); returns the material.

    The material records its path in ``material["btf_path"]`` and the folder the user chose in
    ``material["btf_source"]`` (the BTF or compressed BTF every path is made from); OSL needs Cycles'
    OSL shading system, which this switches on (:func:`assign`). On failure nothing is created or assigned.
    ``cache_dir``, ``light_kinds``, ``shadows``, ``eevee``: as :func:`build_material`.
    """
    if source is None or not os.fspath(source).strip():
        raise BTFError("choose a BTF: the BTF folder field is empty")
    meshes = [o for o in objects if o.type == "MESH"]
    if not meshes:
        raise BTFError("no mesh object selected")
    for o in meshes:
        if not o.data.uv_layers:
            raise BTFError(f"object {o.name!r} has no UV map; the BTF is addressed by UV")
    source = os.path.abspath(bpy.path.abspath(os.fspath(source)))
    if not os.path.isdir(source):
        raise BTFError("BTF source folder not found", source)
    before = snapshot_datablocks()
    try:
        mat = build_material(path, source, scene, name or f"BTF {os.path.basename(source.rstrip(os.sep))}",
                             max_lights, closure_views, cache_dir=cache_dir, light_kinds=light_kinds,
                             shadows=shadows, eevee=eevee)
    except BaseException:
        remove_new_datablocks(before)
        raise
    mat["btf_source"] = source
    assign(meshes, mat, scene)
    return mat


def apply_packed(mat, folder, scene, cache_dir=None):
    """Re-build BTF material ``mat`` on its packed ``folder`` for ``scene`` (``scene_analysis.pack_blend_scene``):
    same path, name, light slots, shadowed outputs and (OSL) EEVEE output or none on the same objects; a
    real-time group holds only the light code of the kinds the scene's wired lights have
    (``lights.scene_realtime_kinds``; adding another kind later rebuilds it, ``lights.wire_lights``). The full
    material stays, renamed ``<name> (full)``. Returns the new one."""
    from .lights import scene_realtime_kinds
    objs = [o for o in scene.objects if o.type == "MESH" and any(s.material is mat for s in o.material_slots)]
    name, path = mat.name, mat.get("btf_path", "osl")
    max_lights = int(mat.get("btf_max_lights", 4))
    max_lights = max_lights if max_lights >= 1 else 4
    kinds = scene_realtime_kinds(scene, max_lights) if path == "realtime" else None
    mat.name = f"{name} (full)"
    try:
        return apply_btf_material(objs, path, folder, scene, max_lights=max_lights, name=name, cache_dir=cache_dir,
                                  light_kinds=kinds, shadows=bool(mat.get(SHADOWS_PROP, True)),
                                  eevee=bool(mat.get("btf_eevee", True)))
    except BaseException:
        mat.name = name
        raise


def material_trees(mat):
    """The node trees of a material, nested groups included (each once)."""
    out, todo, seen = [], [mat.node_tree] if mat.node_tree else [], set()
    while todo:
        t = todo.pop()
        if t.name in seen:
            continue
        seen.add(t.name)
        out.append(t)
        todo += [n.node_tree for n in t.nodes if n.bl_idname == "ShaderNodeGroup" and n.node_tree]
    return out


def scene_materials(scene):
    """Materials on the scene's objects (every slot), each once."""
    mats = []
    for o in scene.objects:
        for s in getattr(o, "material_slots", []):
            if s.material is not None and s.material not in mats:
                mats.append(s.material)
    return mats


# Blender has one shading system per scene: OSL on => every material of the scene runs under OSL, on
# Cycles CPU only. Under OSL, Cycles reads image *files* through OIIO, which MIP-filters even Closest
# lookups: the node groups' view-index and tile lookups blend (a realtime sphere: relative RMSE 0.0028
# -> 0.229 against the reference). Packed images go through Cycles' own image manager instead, exactly
# as under SVM (0.0028 again): so in an OSL scene the node-group BTF materials get their images packed.
NODE_GROUP_PATHS = ("realtime", "closures")


def file_images(mat):
    """The file image datablocks a material's trees read (nested groups included)."""
    return [n.image for t in material_trees(mat) for n in t.nodes
            if n.bl_idname == "ShaderNodeTexImage" and n.image is not None and n.image.source == "FILE"]


def keep_node_groups_exact(scene):
    """Pack the images of the scene's node-group BTF materials when it renders with OSL (see above); returns
    the number of images packed now."""
    if not getattr(scene.cycles, "shading_system", False):
        return 0
    n = 0
    for mat in scene_materials(scene):
        if mat.get("btf_path") in NODE_GROUP_PATHS:
            for img in file_images(mat):
                if not img.packed_file:
                    img.pack()
                    n += 1
    return n


def assign(objects, mat, scene):
    """Put ``mat`` in the first slot of every mesh in ``objects``; an OSL material switches the scene to OSL
    (Cycles needs it) and keeps the scene's node-group BTF materials exact under it (packed images).
    Returns the number of images packed."""
    for o in objects:
        if o.type != "MESH":
            continue
        if o.material_slots:
            o.material_slots[0].material = mat
        else:
            o.data.materials.append(mat)
    if mat.get("btf_path") == "osl":
        scene.cycles.shading_system = True
    return keep_node_groups_exact(scene)
