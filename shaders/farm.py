"""Farm-ready .blend files: every file a BTF material reads at render time is a path Blender itself keeps.

Blender Asset Tracer (BAT: ``bat pack``, what Flamenco moves jobs with) follows datablock paths only (image,
library, sound, font, movie-clip, cache-file and volume datablocks, modifiers' files, IES on lights); it reads
no string in a node socket and no custom property. Blender's own path tools (``report_missing_files``,
``find_missing_files``, ``make_paths_relative``, ``pack_all``) cover the same datablocks. So, at every save
(a ``save_pre`` handler, :func:`before_save`):

* each file a BTF material reads is an **image datablock** held in the ID-property group ``btf_files`` of
  what reads it: an OSL BTF node (its factor images, ID map, env table and ``factors.json``), a node group
  or a material with a factor / closure folder (the manifest; its images are datablocks already). An ID
  property counts as a user, so the images are saved, and BAT copies and rewrites them; an image datablock
  that names a ``.json`` is never decoded (nothing renders with it);
* the OSL node's file inputs are saved as paths relative to the .blend (``//btf/…``): Cycles resolves a
  script node's ``//`` string itself, so a bundle whose files keep their place beside the .blend (collected,
  or anywhere under BAT's project root) renders without the add-on;
* every path custom property (``btf_factor_dir``, ``btf_source``, the world's ``btf_env_path``, …) and the
  BTF image datablocks are saved relative: the saved file names no absolute path of this machine (except
  where no relative path exists, another drive on Windows);

and after every load (``load_post``, :func:`after_load`) the folders and the OSL inputs are derived from the
image datablocks again, wherever BAT (or a user's Find Missing Files) has put them, ``_outside_project/…``
included; the in-memory values are absolute, as the rest of the add-on expects (``save_post`` restores them).
"""
from __future__ import annotations

import json
import os
import sys

import bpy
from bpy.app.handlers import persistent

FILES_PROP = "btf_files"
MANIFEST_KEY = "btf:manifest"          # the reference to a holder's manifest (its folder follows from it)
DIR_PROPS = ("btf_factor_dir", "btf_closure_dir")
# path properties saved relative and resolved after loading (the folders of DIR_PROPS follow the images)
# (collect's btf_factor_dir_rel is relative already)
PATH_PROPS = DIR_PROPS + ("btf_source", "btf_import", "btf_env_path")
_stash = []                            # (holder, key, in-memory value) restored by save_post


def _is_rel(p):
    return isinstance(p, str) and p.startswith("//")


def _abs(p):
    """An absolute path for a stored one (``//`` = relative to the open .blend)."""
    return os.path.normpath(bpy.path.abspath(p)) if _is_rel(p) else os.path.abspath(p)


def _rel(p, start):
    """``p`` (absolute) relative to the folder ``start`` as Blender writes it (``//a/b``); ``p`` itself where no
    relative path exists (another drive)."""
    try:
        return "//" + os.path.relpath(p, start).replace(os.sep, "/")
    except ValueError:
        return p


def folder_files(folder):
    """Names of the files a BTF folder's materials read: its manifest first (``factors.json`` or
    ``closure.json``), then every image the manifest names. [] for a folder without a manifest."""
    from ..btf_addon.data.btf import read_manifest
    from ..btf_addon.compress.closurefit import CLOSURE_MANIFEST
    from ..btf_addon.errors import BTFError
    from ..btf_addon.render import coverage_images
    from ..btf_addon.render import factor_images as fi
    for name in (fi.MANIFEST, CLOSURE_MANIFEST):
        if not os.path.isfile(os.path.join(folder, name)):
            continue
        names = [name]
        try:
            m, _ = read_manifest(folder, name, "BTF folder")
            if name == fi.MANIFEST:
                names += fi.factor_files(m)
            else:
                names += list(m["images"].values())
                if m.get("coverage") is not None:
                    names += coverage_images.coverage_files(m["coverage"])
        except (BTFError, KeyError, TypeError, AttributeError):
            pass        # a damaged manifest: referenced itself; the render-time check names the problem
        return list(dict.fromkeys(names))
    return []


def _image_for(path):
    """The image datablock of file ``path`` (absolute): an existing one naming it, else a new one; a file that
    is missing now still gets its datablock (report_missing_files then names it)."""
    for img in bpy.data.images:
        if img.source == "FILE" and img.filepath and _abs(img.filepath) == path:
            return img
    name = "BTF " + os.path.join(os.path.basename(os.path.dirname(path)), os.path.basename(path))
    try:
        img = bpy.data.images.load(path, check_existing=False)
    except RuntimeError:
        img = bpy.data.images.new(name, 1, 1)
        img.source = "FILE"
        img.filepath = path
    img.name = name[-63:]
    if not path.endswith(".json"):
        img.colorspace_settings.is_data = True
        img.alpha_mode = "CHANNEL_PACKED"
    return img


def _holders():
    """What records BTF paths: materials, node groups, worlds and OSL BTF script nodes (in any tree); local
    data only (a linked library's data is its own file's: BAT follows the library)."""
    out = [h for coll in (bpy.data.materials, bpy.data.node_groups, bpy.data.worlds) for h in coll
           if h.library is None]
    trees = [m.node_tree for m in out if isinstance(m, bpy.types.Material) and m.node_tree] + \
        [g for g in out if isinstance(g, bpy.types.NodeTree)]
    out += [n for t in trees for n in t.nodes if n.bl_idname == "ShaderNodeScript" and "btf_factor_dir" in n]
    return out


def _osl_inputs(node):
    return [s for s in node.inputs if s.type == "STRING"] if getattr(node, "bl_idname", "") == "ShaderNodeScript" \
        else []


def link_files(holder):
    """Point ``holder``'s ``btf_files`` at image datablocks of every file it reads: its folder's manifest and
    the images the manifest names (an OSL node: also each file input, the env table included, under the
    input's name). Returns the references ({key: image})."""
    refs = {}
    for prop in DIR_PROPS:
        folder = holder.get(prop)
        if not isinstance(folder, str) or not folder:
            continue
        folder = _abs(folder)
        names = folder_files(folder)
        if not names:          # the folder is not here (opened without its files): keep what was recorded
            return _refs(holder)
        refs[MANIFEST_KEY] = _image_for(os.path.join(folder, names[0]))
        for fn in names[1:]:
            refs["+" + fn[:62]] = _image_for(os.path.join(folder, fn))
        break
    for s in _osl_inputs(holder):
        if s.default_value:
            refs[s.name] = _image_for(_abs(s.default_value))
    if refs or FILES_PROP in holder:
        holder[FILES_PROP] = refs
    return refs


def _refs(holder):
    group = holder.get(FILES_PROP)
    return {} if group is None else {k: v for k, v in group.items() if isinstance(v, bpy.types.Image)}


def btf_images():
    """Every image datablock a BTF holder references or a BTF node group / material reads (each once)."""
    from .materials import file_images
    imgs = {}
    for h in _holders():
        for img in _refs(h).values():
            imgs[img.name] = img
    for m in bpy.data.materials:
        if m.get("btf_path") or FILES_PROP in m:
            for img in file_images(m):
                imgs[img.name] = img
    from .compat import tree_nodes
    for ng in bpy.data.node_groups:
        if any(k in ng for k in DIR_PROPS):
            for n in tree_nodes(ng):       # a real-time group's fetches are in its sections (nested groups)
                if n.bl_idname == "ShaderNodeTexImage" and n.image is not None and n.image.source == "FILE":
                    imgs[n.image.name] = n.image
    return list(imgs.values())


def set_image_path(img, path):
    """Point ``img`` at ``path`` without reloading it; a packed image's packed files too: Blender re-reads a
    packed image from the path its packed file recorded (never re-based, never made relative by Blender:
    written as it is, an absolute source path otherwise stays in every saved file)."""
    img.filepath_raw = path
    for pf in img.packed_files:
        pf.filepath = path


def _set(holder, key, value):
    _stash.append((holder, key, holder[key]))
    holder[key] = value


def before_save(filepath):
    """Make what is about to be written farm-ready (module docstring): references, relative paths. The
    in-memory values are put back by :func:`after_save`."""
    from .osl_material import OPTIONS_PROP
    _stash.clear()
    target = os.path.dirname(os.path.abspath(filepath))
    current = os.path.dirname(os.path.abspath(bpy.data.filepath)) if bpy.data.filepath else None
    holders = _holders()
    for h in holders:
        try:
            link_files(h)
        except (OSError, RuntimeError, ValueError) as e:     # a save must never fail for this
            print(f"warning: BTF file references of {getattr(h, 'name', h)!r} not updated ({e})",
                  file=sys.stderr, flush=True)
    # image paths (checked with bpy 5.0): Blender writes an unsaved file's image paths relative to its new
    # place and re-bases relative ones on Save As, packed images' too, but keeps an absolute one; so a BTF
    # image's absolute path becomes relative to the current file first (Blender re-bases it). The path a
    # packed image's packed file records Blender neither re-bases nor makes relative: it is written relative
    # to the new place here (and put back after the save).
    for img in btf_images():
        if img.library is not None:
            continue
        if img.filepath and not _is_rel(img.filepath) and current is not None:
            img.filepath_raw = _rel(_abs(img.filepath), current)
        for pf in img.packed_files:
            if pf.filepath:
                _stash.append((pf, "filepath", pf.filepath))
                pf.filepath = _rel(_abs(pf.filepath), target)
    for h in holders:
        for key in PATH_PROPS:
            v = h.get(key)
            if isinstance(v, str) and v:
                _set(h, key, _rel(_abs(v), target))
        for s in _osl_inputs(h):
            if s.default_value:
                _stash.append((s, "default_value", s.default_value))
                s.default_value = _rel(_abs(s.default_value), target)
        if OPTIONS_PROP in h:
            opts = json.loads(h[OPTIONS_PROP])
            if opts.get("env_file"):
                opts["env_file"] = _rel(_abs(opts["env_file"]), target)
                _set(h, OPTIONS_PROP, json.dumps(opts))


def after_save(_filepath=None):
    """Put back the in-memory (absolute) values :func:`before_save` replaced."""
    while _stash:
        holder, key, value = _stash.pop()
        if key in ("default_value", "filepath"):
            setattr(holder, key, value)
        else:
            holder[key] = value


def after_load(_filepath=None):
    """Absolute in-memory paths again, each folder derived from its references (where BAT or Find Missing
    Files put the files), the OSL inputs from theirs; a world's HDRI from its Environment Texture image.
    Returns the number of holders whose folder moved."""
    from .osl_material import OPTIONS_PROP
    moved = 0
    for h in _holders():
        refs = _refs(h)
        man = refs.get(MANIFEST_KEY)
        for key in PATH_PROPS:
            v = h.get(key)
            if not isinstance(v, str) or not v:
                continue
            if key in DIR_PROPS and man is not None:
                new = os.path.dirname(_abs(man.filepath))
                moved += os.path.normpath(_abs(v)) != new
                h[key] = new
            elif _is_rel(v):
                h[key] = _abs(v)
        for s in _osl_inputs(h):
            img = refs.get(s.name)
            if img is not None:
                s.default_value = _abs(img.filepath)
            elif _is_rel(s.default_value):
                s.default_value = _abs(s.default_value)
        if OPTIONS_PROP in h:
            opts = json.loads(h[OPTIONS_PROP])
            env = refs.get("f_env")
            if opts.get("env_file"):
                opts["env_file"] = _abs(env.filepath) if env is not None else _abs(opts["env_file"])
                h[OPTIONS_PROP] = json.dumps(opts)
    for w in bpy.data.worlds:
        if "btf_env_path" in w and w.node_tree is not None:
            texs = [n.image for n in w.node_tree.nodes
                    if n.bl_idname == "ShaderNodeTexEnvironment" and n.image is not None]
            if len(texs) == 1 and texs[0].filepath:
                w["btf_env_path"] = _abs(texs[0].filepath)
    return moved


@persistent
def _on_save_pre(filepath="", *_):
    try:
        before_save(filepath or bpy.data.filepath)
    except Exception as e:      # never block a save; the file is written as before
        after_save()
        print(f"warning: BTF paths not made farm-ready ({type(e).__name__}: {e})", file=sys.stderr, flush=True)


@persistent
def _on_save_post(*_):
    after_save()


@persistent
def _on_load_post(*_):
    # a file that did not come renders magenta with one log line at render time (guard.py; without the
    # add-on the OSL shader's own check), and report_missing_files names it
    after_load()


_HANDLERS = (("save_pre", _on_save_pre), ("save_post", _on_save_post), ("load_post", _on_load_post))


def register():
    for kind, fn in _HANDLERS:
        lst = getattr(bpy.app.handlers, kind)
        if fn not in lst:
            lst.append(fn)


def unregister():
    for kind, fn in _HANDLERS:
        lst = getattr(bpy.app.handlers, kind)
        if fn in lst:
            lst.remove(fn)
