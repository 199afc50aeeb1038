"""The OSL node in a material: compile, the factor files as node inputs, options, regenerate on change."""
from __future__ import annotations

import json
import os
import sys

import bpy

from ...btf_addon.data.btf import read_manifest
from ...btf_addon.errors import BTFError
from ...btf_addon.render import factor_images as fi
from .env import env_stale, sync_environment
from .source import LEVEL_DISPATCH, NODE_FLAG, OPTIONS_PROP, SHADER_NAME, _Gen, generate_source, options


def _ensure_oslquery():
    try:
        import oslquery  # noqa: F401
    except ImportError:
        # bpy from PyPI keeps oslquery in Blender's own site-packages, off sys.path;
        # Blender proper has it on sys.path already, so this only runs outside Blender
        p = os.path.join(bpy.utils.resource_path("LOCAL"), "python", "lib",
                         f"python{sys.version_info[0]}.{sys.version_info[1]}", "site-packages")
        if os.path.isdir(p) and p not in sys.path:
            sys.path.append(p)


def compile_node(node):
    """Compile an INTERNAL script node; raises BTFError with the compiler's message."""
    _ensure_oslquery()
    from cycles import osl
    msgs = []
    osl.update_script_node(node, lambda kind, msg: msgs.append((set(kind), msg)))
    errors = [m for k, m in msgs if "ERROR" in k]
    if errors or not node.outputs.get("BSDF"):
        raise BTFError("OSL compilation failed: " + "; ".join(errors or [m for _, m in msgs] or ["no output"]),
                       node.script.name if node.script else None)


def _manifest(factor_dir):
    m, p = read_manifest(factor_dir, fi.MANIFEST, "factor-image folder")
    if m.get("format") != fi.FORMAT:
        raise BTFError(f"not a {fi.FORMAT} manifest", p)
    return m


def _file_inputs(manifest, factor_dir):
    """{script input name: absolute path} of every image a shader for ``manifest`` may read (all MIP
    levels: a shader reads those it was generated for, ``_Gen.n_levels``)."""
    sp, lk = manifest["spatial"], manifest["lookup"]
    files = {}
    for lv, info in enumerate(sp["levels"]):
        sfx = _Gen.level_suffix(lv)
        files.update({f"f_sg{g:02d}{sfx}": fn for g, fn in enumerate(info["files"])})
        if manifest.get("cluster"):
            files[f"f_cluster{sfx}"] = manifest["cluster"]["file"] if lv == 0 else info["cluster_file"]
    files["f_angular"] = manifest["angular"]["file"]
    if manifest.get("coverage"):
        files["f_cov"] = manifest["coverage"]["file"]
    files["f_lvi"], files["f_lvw"] = lk["view"]["index"], lk["view"]["weight"]
    files["f_lli"], files["f_llw"] = lk["light"]["index"], lk["light"]["weight"]
    out = {}
    for k, fn in files.items():
        p = os.path.join(factor_dir, fn)
        if not os.path.isfile(p):
            raise BTFError("factor image missing", p)
        out[k] = p
    return out


def regenerate(node, lights):
    """Rewrite and recompile a BTF script node's source for ``lights`` (light objects), keep its links."""
    opts = options(node)
    factor_dir = node["btf_factor_dir"]
    manifest = _manifest(factor_dir)
    kinds = [(o.data.type, o.data.shape if o.data.type == "AREA" else "") for o in lights]
    env = bool(opts["env_file"]) and opts["env_count"] > 0
    src = generate_source(manifest, kinds, env=env, ambient=opts["ambient"] > 0,
                          area_samples=opts["area_samples"], env_samples=opts["env_samples"],
                          mip=bool(opts["mip"]), level_dispatch=opts["level_dispatch"],
                          level_hint=bool(opts.get("level_hint", True)), folder=factor_dir,
                          wang_border=bool(opts.get("wang_border", True)),
                          three_fetch=bool(opts.get("three_fetch", True)))
    text = node.script or bpy.data.texts.new(f"{SHADER_NAME}.osl")
    text.clear()
    text.write(src)
    node.mode = "INTERNAL"
    # assigning the text makes Cycles compile it; only ever assign a complete source
    node.script = text
    compile_node(node)
    for k, p in _file_inputs(manifest, factor_dir).items():
        if k in node.inputs:
            node.inputs[k].default_value = p
    if env:
        node.inputs["f_env"].default_value = opts["env_file"]
        node.inputs["env_count"].default_value = int(opts["env_count"])
    if opts["ambient"] > 0:
        a = float(opts["ambient"])
        node.inputs["ambient"].default_value = (a, a, a, 1.0)
    return src


def build_osl_material(name, factor_dir, scene, max_lights=None, env_lights=64, env_samples=1, ambient=0.0,
                       area_samples=2, mip=True, level_dispatch="fetch", level_hint=True, wang_border=True,
                       three_fetch=True, eevee="auto", eevee_lights=4, eevee_shadows=True):
    """A material whose surface is the BTF OSL shader for ``factor_dir``, wired to ``scene``'s lights.

    ``env_lights``: median-cut directions for the scene's world HDRI (an
    Environment Texture world; 0 = ignore the world), ``env_samples`` of them
    drawn per shading sample; the table follows the world (see
    ``lights.wire_lights``). ``ambient``: uniform ambient radiance (0 = no
    ambient block at all). ``area_samples``: N for N×N strata per area light.
    ``mip``: MIP-filter the spatial factors by the ray footprint (anti-aliased
    minification; off = level 0, what ``LoadedFactors.decode_points`` emulates by default).
    ``level_dispatch``, ``level_hint``, ``wang_border``, ``three_fetch``: see :func:`generate_source`
    (``"block"``, ``level_hint=False``, ``wang_border=False``, ``three_fetch=False`` only to time the
    earlier shaders).

    ``eevee``: the factor folder of the EEVEE output (:func:`add_eevee_output`: EEVEE has no OSL, the
    script node alone renders black there), "auto" (default: ``factor_dir`` itself when the real-time group
    evaluates it, :func:`realtime_reason`) or None (no EEVEE output; ``material["btf_eevee"] = False``,
    and the panel and ``guard.engine_warning`` say EEVEE renders it black); ``eevee_lights``: its lamp slots.
    """
    if level_dispatch not in LEVEL_DISPATCH:
        raise BTFError(f"level_dispatch must be one of {LEVEL_DISPATCH}, not {level_dispatch!r}")
    _ensure_oslquery()    # setting a script node's script makes Cycles compile it at once
    factor_dir = os.path.abspath(os.fspath(factor_dir))
    manifest = _manifest(factor_dir)
    _file_inputs(manifest, factor_dir)
    from ..compat import new_material
    mat = new_material(name)
    nt = mat.node_tree
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    out.location = (400, 0)
    tc = nt.nodes.new("ShaderNodeTexCoord")
    tc.location = (-400, 100)
    tg = nt.nodes.new("ShaderNodeTangent")
    tg.direction_type = "UV_MAP"
    tg.location = (-400, -150)
    sn = nt.nodes.new("ShaderNodeScript")
    sn.name = sn.label = "BTF (OSL)"
    sn[NODE_FLAG] = True
    sn["btf_factor_dir"] = factor_dir
    sn[OPTIONS_PROP] = json.dumps({"area_samples": int(area_samples), "env_samples": int(env_samples),
                                   "env_lights": int(env_lights), "ambient": float(ambient),
                                   "mip": bool(mip), "level_dispatch": str(level_dispatch),
                                   "level_hint": bool(level_hint), "wang_border": bool(wang_border),
                                   "three_fetch": bool(three_fetch)})
    from ..lights import wire_lights
    wire_lights(sn, scene, max_lights)
    uv = tc.outputs["UV"]
    if not manifest.get("coverage"):                # physical scale (issue 22), not over an ID map's atlas
        from ..nodegroups.tree import _Tree, scaled_uv
        uv = scaled_uv(_Tree(nt), uv)
    nt.links.new(uv, sn.inputs["UV"])
    nt.links.new(tg.outputs["Tangent"], sn.inputs["Tangent"])
    nt.links.new(sn.outputs["BSDF"], out.inputs["Surface"])
    # the BTF surface emits what it reflects; Cycles must not sample it as a light
    mat.cycles.emission_sampling = "NONE"
    mat["btf_path"] = "osl"
    mat["btf_factor_dir"] = factor_dir
    from ..lights import SIGNATURE_PROP
    mat[SIGNATURE_PROP] = sn[SIGNATURE_PROP]
    mat["btf_max_lights"] = -1 if max_lights is None else int(max_lights)
    if eevee == "auto":
        eevee = factor_dir if realtime_reason(factor_dir) is None else None
    if eevee:
        add_eevee_output(mat, eevee, scene, eevee_lights, shadows=eevee_shadows)
    else:
        mat[EEVEE_PROP] = False
    return mat


# whether an OSL material has its EEVEE output (a flag, not a path: the folder is the group's own
# btf_factor_dir, which Collect BTF Files and the farm handlers re-point; a path here would be left behind)
EEVEE_PROP = "btf_eevee"
EEVEE_NODE = "BTF (exact node group, EEVEE)"


def eevee_factor_dir(mat):
    """The factor folder the EEVEE output of OSL material ``mat`` evaluates, or None (no EEVEE output)."""
    node = mat.node_tree.nodes.get(EEVEE_NODE) if mat.node_tree else None
    tree = getattr(node, "node_tree", None)
    return None if tree is None or not tree.get("btf_factor_dir") else tree["btf_factor_dir"]


def realtime_reason(factor_dir):
    """Why the exact real-time group cannot evaluate the factor folder (the raw table, a non-RGB or
    non-factor model), or None when it can; from factors.json only (what ``nodegroups._factor_manifest``
    refuses)."""
    from ..nodegroups import REALTIME_COLORS, REALTIME_SET_MODES
    m = _manifest(factor_dir)
    md = m.get("model") if isinstance(m.get("model"), dict) else {}
    if md.get("set_mode") not in REALTIME_SET_MODES:
        return f"the factor images are the raw table (set mode {md.get('set_mode')!r}), which the node group " \
               "does not evaluate"
    colour = md.get("color", {}).get("model") if isinstance(md.get("color"), dict) else None
    if colour not in REALTIME_COLORS:
        return f"colour model {colour!r} is not one the node group evaluates ({', '.join(REALTIME_COLORS)})"
    if len(m.get("channels", ())) != 3:
        return f"the node group needs RGB factors, these have {len(m.get('channels', ()))} channel(s)"
    return None


def add_eevee_output(mat, factor_dir, scene, max_lights=4, shadows=True):
    """Give OSL material ``mat`` a Material Output for EEVEE (which has no OSL: its script node renders black
    there) fed by the exact real-time group of ``factor_dir`` (``nodegroups.build_realtime_group``, EEVEE's
    shape: the 4 mapped corners through an ID map), lit by the first ``max_lights`` scene lamps and by the
    scene's world (``world_light``: suns + SH, refreshed when the world changes), and make the OSL output
    Cycles'. ``factor_dir``: the OSL folder itself when the group evaluates it, else an FMF folder made from
    the same source (``materials.build_material``). ``shadows``: the group's "EEVEE Shadowed" output (the lamps'
    and the world suns' visibility through Shader to RGB, as the OSL output traces them in Cycles) instead of
    "Emission". Returns the group node."""
    from .. import nodegroups, world_light
    from ..lights import wire_lights
    factor_dir = os.path.abspath(os.fspath(factor_dir))
    nt = mat.node_tree
    for n in nt.nodes:
        if n.bl_idname == "ShaderNodeOutputMaterial":
            n.target = "CYCLES"
    wl = world_light.world_light_for(scene, factor_dir)
    group = nodegroups.build_realtime_group(f"BTF Real-time {mat.name} (Eevee)", factor_dir, max_lights,
                                            fast_path=False, world=world_light._world_spec(wl))
    node = nodegroups._engine_output(nt, group, EEVEE_NODE, "EEVEE", -400.0,
                                     "EEVEE Shadowed" if shadows else "Emission")
    node.name = EEVEE_NODE
    mat[EEVEE_PROP] = True
    # the world data follows the scene's world (world_light.refresh); it is measured on the material's folder
    world_light.apply_to_material(mat, scene, wl, follow=True)
    wire_lights(mat, scene, None if int(mat.get("btf_max_lights", -1)) < 0 else int(mat["btf_max_lights"]))
    return node


def _install_light_hooks():
    from .. import lights
    lights.set_osl_hooks(sync_environment, regenerate, env_stale)


_install_light_hooks()
