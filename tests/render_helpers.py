"""Helpers shared by the Blender render tests (plain functions, not fixtures)."""
import importlib

from btf_addon.data.metrics import relative_rmse


def blender_module(name):
    """``shaders.<name>`` of the extension package the ``bpy`` fixture loaded (``btf_material``)."""
    return importlib.import_module(f"btf_material.shaders.{name}")


def fmf_sample(folder, kind, texels, seed=1, components=4):
    """A simulated ``kind`` BTF (``texels``², ``seed``) and its FMF factor images in ``folder``/fmf: the dict the
    render tests' module fixtures share (``btf``, ``fdir``, ``lf`` the loaded factor images, ``tmp`` = folder)."""
    from btf_addon.capture import gonio
    from btf_addon.compress import encode, load_methods
    from btf_addon.render import factor_images as fi
    load_methods()
    btf = gonio.make_sample(kind, texels=texels, seed=seed)
    fi.write_factor_images(encode(btf, "fmf", components=components), folder / "fmf")
    return {"btf": btf, "fdir": str(folder / "fmf"), "lf": fi.load_factor_images(folder / "fmf"), "tmp": folder}


def rel_rmse(a, b, mask=None):
    """Relative RMSE of ``a`` against the truth ``b``."""
    return relative_rmse(b, a, mask)


def sun_lit_sphere_floor(samples, size):
    """``(scene, sphere, floor)``: a fresh scene with a sphere on a floor (8² grid), one sun (45°, 30°,
    strength 3) and an orbit camera, set up for Cycles at ``samples`` spp and ``size`` (w, h) pixels: the
    scene the farm and portability tests save, move and render."""
    S = blender_module("scene")
    scene = S.reset()
    sphere, floor = S.build_scene_objects(scene, "sphere+floor", 8, 8)
    S.add_light(scene, {"kind": "sun", "theta": 45.0, "phi": 30.0, "strength": 3.0})
    S.add_camera(scene, {"kind": "orbit", "theta": 60.0, "phi": -90.0, "dist": 2.2})
    S.setup_render(scene, "cycles", samples, size)
    return scene, sphere, floor


def inline_node_count(tree):
    """The nodes of node tree ``tree`` as Cycles and EEVEE compile it: nested groups inlined (a helper group counted
    once per instance), the group nodes themselves not."""
    return sum(inline_node_count(n.node_tree) if n.bl_idname == "ShaderNodeGroup" and n.node_tree else 1
               for n in tree.nodes)


def all_nodes(tree):
    """The nodes of node tree ``tree`` and of every group nested in it, group nodes included (a real-time group's
    sections, ``nodegroups.tree._Tree.section``, are nested groups)."""
    for n in tree.nodes:
        yield n
        if n.bl_idname == "ShaderNodeGroup" and n.node_tree:
            yield from all_nodes(n.node_tree)
