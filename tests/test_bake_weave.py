"""samples/weave_demo.py's Geometry-Nodes weave: deterministic, one period, the same threads as the mesh
``shaders/bake_scenes.py weave`` builds in Python (independent construction: vertex for vertex)."""
import importlib
import importlib.util
import os

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _demo():
    spec = importlib.util.spec_from_file_location("weave_demo", os.path.join(ROOT, "samples", "weave_demo.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.bpy
def test_geometry_nodes_weave_is_the_python_weave(bpy, ext, tmp_path):
    W = _demo()
    info = W.build_weave_blend(str(tmp_path / "weave.blend"), amp=0.07)
    assert os.path.isfile(tmp_path / "weave.blend")
    ob = bpy.data.objects["Weave"]
    assert ob.modifiers[0].type == "NODES" and len(ob.data.vertices) == 0      # all of it from the nodes
    ev = ob.evaluated_get(bpy.context.evaluated_depsgraph_get())
    me = ev.to_mesh()
    co = np.array([v.co[:] for v in me.vertices])
    face_mat = [me.materials[p.material_index].name for p in me.polygons]
    # outward normals: on the tube's sides the normal's in-plane component points away from the thread's
    # axis (weft threads run along x at y = ±¼, warp along y at x = ±¼)
    cen = np.array([p.center[:] for p in me.polygons])
    nrm = np.array([p.normal[:] for p in me.polygons])
    ev.to_mesh_clear()
    scenes = importlib.import_module(ext.__name__ + ".shaders.bake_scenes")
    v, f, _ = scenes.weave_mesh(amp=0.07)
    assert np.array_equal(np.unique(np.round(co, 5), axis=0), np.unique(np.round(np.array(v), 5), axis=0))
    assert info["faces"] == len(f) == 1920
    x0, x1, y0, y1 = info["xy_bounds"]
    assert np.allclose([x0, x1, y0, y1], [-0.5, 0.5, -0.5, 0.5], atol=1e-6)       # one period
    weft = np.array([m == "weave weft" for m in face_mat])
    assert sorted(set(face_mat)) == ["weave warp", "weave weft"] and weft.sum() == 960
    across = np.where(weft, 1, 0)                         # the in-plane axis across the thread: y for weft
    c = cen[np.arange(len(cen)), across]
    side = c - np.sign(c) * 0.25
    nside = nrm[np.arange(len(nrm)), across]
    strong = np.abs(side) > 0.05                          # the tube's flanks (half width 0.1)
    assert strong.sum() > 500 and np.all(np.sign(side[strong]) == np.sign(nside[strong]))
