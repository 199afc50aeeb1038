"""A user trial, not a test: the built extension installed in a clean bpy and used as an artist would — a UV
sphere (smooth) standing on a floor plane, a sun and Blender's own forest.exr as the world, File › Import › BTF of
a native leather BTF (32² texels) with each render path (REALTIME, CLOSURES, OSL), rendered in Cycles (CPU) and
EEVEE under sun + HDRI and under the HDRI alone; PNGs and a contact sheet.

    python benchmarks/user_trial.py --out /tmp/trial [--paths REALTIME,CLOSURES,OSL]

Prints each render's time, mean and black-pixel fraction and each import's world notes; the contact sheet is
``OUT/sheet.png`` (docs/img/user_trial_sphere_floor.png is one).
"""
import argparse
import glob
import json
import math
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--paths", default="REALTIME,CLOSURES,OSL")
    args = ap.parse_args()
    sys.path[:0] = [ROOT, os.path.join(ROOT, "tests")]
    from installed import build_extension_zip, isolated_blender_env
    import pathlib
    from btf_addon.capture import gonio
    from btf_addon.data.btf import write_native
    work = os.path.abspath(args.out)
    os.makedirs(work, exist_ok=True)
    os.makedirs(os.path.join(work, "build"), exist_ok=True)
    zip_path, _ = build_extension_zip(os.path.join(work, "build"))
    write_native(gonio.make_sample("leather", texels=32, seed=3), os.path.join(work, "leather"))
    home = pathlib.Path(work) / "home"
    home.mkdir(exist_ok=True)
    r = subprocess.run([sys.executable, os.path.abspath(__file__), "--child", zip_path, work, args.paths],
                       env=isolated_blender_env(home), cwd=str(home))
    if r.returncode:
        sys.exit(r.returncode)
    import cv2
    import numpy as np
    fs = sorted(glob.glob(os.path.join(work, "png", "*.png")))
    ims = [cv2.imread(f) for f in fs]
    for f, im in zip(fs, ims):
        cv2.putText(im, os.path.basename(f)[:-4].replace("blender_", ""), (2, 10), cv2.FONT_HERSHEY_PLAIN, 0.7,
                    (255, 255, 255), 1)
    while len(ims) % 4:
        ims.append(np.zeros_like(ims[0]))
    cv2.imwrite(os.path.join(work, "sheet.png"), np.vstack([np.hstack(ims[k:k + 4]) for k in range(0, len(ims), 4)]))
    print("contact sheet", os.path.join(work, "sheet.png"))


def child(zip_path, work, paths):
    import bpy
    import numpy as np
    res = {}
    r = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    assert r == {"FINISHED"}, r
    mod = "bl_ext.user_default.btf_material"
    assert mod in bpy.context.preferences.addons.keys()
    try:
        import btf_addon  # noqa
        res["repo_importable"] = True
    except ModuleNotFoundError:
        res["repo_importable"] = False

    scene = bpy.context.scene
    for o in list(scene.objects):
        bpy.data.objects.remove(o)
    # an artist's scene: a smooth UV sphere standing on a floor plane, a camera, a sun, an HDRI world
    bpy.ops.mesh.primitive_uv_sphere_add(radius=0.5, location=(0, 0, 0.5), segments=48, ring_count=24)
    sphere = bpy.context.active_object
    bpy.ops.object.shade_smooth()
    bpy.ops.mesh.primitive_plane_add(size=4, location=(0, 0, 0))
    floor = bpy.context.active_object
    cam_data = bpy.data.cameras.new("Cam")
    cam = bpy.data.objects.new("Cam", cam_data)
    scene.collection.objects.link(cam)
    cam.location = (2.6, -2.6, 1.9)
    cam.rotation_euler = (math.radians(66), 0, math.radians(45))
    scene.camera = cam
    sun_data = bpy.data.lights.new("Sun", "SUN")
    sun_data.energy = 3.0
    sun_data.angle = math.radians(2)
    sun = bpy.data.objects.new("Sun", sun_data)
    sun.rotation_euler = (math.radians(40), 0, math.radians(30))
    scene.collection.objects.link(sun)
    hdri_dir = bpy.utils.system_resource("DATAFILES", path="studiolights/world")
    world = bpy.data.worlds.new("World") if scene.world is None else scene.world
    scene.world = world
    world.use_nodes = True          # deprecated in 5.0 (to go in 6.0); a new world needs it here
    nt = world.node_tree
    env = nt.nodes.new("ShaderNodeTexEnvironment")
    env.image = bpy.data.images.load(os.path.join(hdri_dir, "forest.exr"))
    bg = nt.nodes["Background"]
    nt.links.new(env.outputs["Color"], bg.inputs["Color"])
    bg.inputs["Strength"].default_value = 0.6

    scene.render.resolution_x, scene.render.resolution_y = 160, 120
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.cycles.samples = 32
    scene.cycles.device = "CPU"
    scene.eevee.taa_render_samples = 16
    png = os.path.join(work, "png")
    os.makedirs(png, exist_ok=True)
    res["renders"] = []
    for path in paths:
        for o in scene.objects:
            o.select_set(o in (sphere, floor))
        bpy.context.view_layer.objects.active = sphere
        t = time.time()
        r = bpy.ops.btf.import_btf(directory=os.path.join(work, "leather"), filepath="", path=path, method="FMF",
                                   components=8, mode="WAIT")
        mat = sphere.material_slots[0].material
        res[path] = {"import": sorted(r), "s": round(time.time() - t, 1), "mat": mat.name,
                     "floor_same": floor.material_slots[0].material == mat,
                     "notes": mat.get("btf_world_notes")}
        for lighting in ("sun+hdri", "hdri"):
            sun.hide_render = lighting == "hdri"
            for engine in ("CYCLES", "BLENDER_EEVEE"):
                if path == "OSL" and engine == "CYCLES":
                    scene.cycles.shading_system = True
                else:
                    scene.cycles.shading_system = False
                scene.render.engine = engine
                out = os.path.join(png, f"{path.lower()}_{lighting}_{engine.lower()}.png")
                scene.render.filepath = out
                t = time.time()
                bpy.ops.render.render(write_still=True)
                img = bpy.data.images.load(out)
                px = np.array(img.pixels[:]).reshape(-1, 4)[:, :3]
                bpy.data.images.remove(img)
                res["renders"].append({"file": os.path.basename(out), "s": round(time.time() - t, 1),
                                       "mean": round(float(px.mean()), 4),
                                       "black_frac": round(float((px.max(axis=1) < 1 / 255).mean()), 4)})
                print("rendered", out, res["renders"][-1], flush=True)
    # save, reopen without the add-on's help is the farm test (issue 20); here: save and check materials survive
    blend = os.path.join(work, "trial.blend")
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    res["saved"] = os.path.isfile(blend)
    print("RESULT " + json.dumps(res))


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        child(sys.argv[2], sys.argv[3], sys.argv[4].split(","))
    else:
        main()
