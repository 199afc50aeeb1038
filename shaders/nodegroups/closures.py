"""The native-closures group (seed §5.4): fitted BSDF closures from images, for Cycles and EEVEE."""
from __future__ import annotations

import os

from ...btf_addon.errors import BTFError
from .coverage import (
    _bilinear_closest,
    _cover_lookup_vec,
    _grid_vec,
    _level0_hint,
    _rotate_frame,
    _wang_inside,
    _wang_neighbours)
from .tree import (
    DIR_PROP,
    PATH_PROP,
    _branch,
    _engine_output,
    _fresh_material,
    _local_frame,
    _mix_vec,
    _new_group,
    _octa_uv,
    _to_local,
    _vmadd,
    lay_out,
    load_data_image)


CLOSURE_FILTERS = ("linear", "bilinear")
# how the group combines the 3 nearest views: the numpy model's combinations (closurefit.VIEW_COMBINATIONS:
# "stochastic", "blend" = the parameters blended) and "values", the 3 views' closures mixed by their weights,
# whose numpy truth is the "stochastic" one (its expectation, Σ_k w_k·f_k)
GROUP_VIEWS = ("stochastic", "values", "blend")
NUMPY_VIEWS = {"stochastic": "stochastic", "values": "stochastic", "blend": "blend"}


def check_group_views(views):
    """``views`` if the closure group builds it (``GROUP_VIEWS``), else one BTFError."""
    if views not in GROUP_VIEWS:
        raise BTFError(f"unknown closure view combination {views!r} ({', '.join(GROUP_VIEWS)})")
    return views


def _closure_cover_offsets(t, cov, img, grid, src0, lay, cells=None, neighbours=None):
    """[(atlas UV offset of the source texel centre from a view's tile origin, bilinear weight)] of the 4
    output-grid taps of a coverage map, ``grid`` = (top-left tap vector (c, r, 0), (tx, ty, 0)) as
    ``_grid_vec``, corner 0's map colour ``src0`` given (``closurefit.atlas_layout``: texel (x, y) of a tile
    sits at ``origin + ((x + 0.5)/W_A, (H − y − 0.5)/H_A)``). ``neighbours``: corners 1–3's map colours
    already read (``_wang_neighbours``), else each is looked up (``_cover_lookup_vec``)."""
    tap0, frac = grid
    tx, ty, _ = t.separate(frac)
    sx, sy = t.math("SUBTRACT", 1.0, tx), t.math("SUBTRACT", 1.0, ty)
    wts = [t.math("MULTIPLY", sx, sy), t.math("MULTIPLY", tx, sy), t.math("MULTIPLY", sx, ty),
           t.math("MULTIPLY", tx, ty)]
    wa, ha, th = float(lay["width"]), float(lay["height"]), float(lay["tex_h"])
    out = []
    for k, (step, w) in enumerate(zip((None, (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (1.0, 1.0, 0.0)), wts)):
        if k == 0:
            col = src0
        elif neighbours is not None:
            col = neighbours[k - 1]
        else:
            col = _cover_lookup_vec(t, cov, img, t.vmath("ADD", tap0, step), cells)[0]
        # (x, y, B) -> ((x + 0.5)/W_A, (H − 0.5 − y)/H_A, 0): B drops out with the zero z scale
        out.append((_vmadd(t, col, (1.0 / wa, -1.0 / ha, 0.0), (0.5 / wa, (th - 0.5) / ha, 0.0)), w))
    return out


def build_closure_group(name, closure_dir, views="stochastic", texture_filter="linear", fast_path=True,
                        values_rgb=True):
    """The node group (output ``BSDF``) of a directory written by ``write_closure_images``.

    ``texture_filter``: how the parameter atlases are filtered, bilinearly either way:
    ``"linear"`` by Blender's Linear lookups (Cycles, which does not MIP-map image nodes), or
    ``"bilinear"`` from 4 Closest lookups weighted in the group (EEVEE, whose Linear lookups
    MIP-map across the atlas tiles, ``_bilinear_closest``).

    ``views``: how the 3 nearest measured views (lookup weights w_k) are combined.

    * ``"stochastic"``: one view per shading sample, view k with probability w_k (a white-noise
      hash of the shading position, which differs at every sample). Its expectation is
      Σ_k w_k·f_k, the BTF-value interpolation of the reference renderer, and it costs one view's
      fetches and closures; the choice adds noise that converges with the samples, like the
      lighting's (Cycles; EEVEE accumulates it over its TAA samples).
    * ``"values"``: the 3 views' closure pairs mixed by w_k through two Mix Shader nodes (linear in
      radiance: exactly Σ_k w_k·closures_k, the stochastic mode's expectation and the reference's
      value interpolation), noise-free at any sample count (EEVEE viewport); 3 views' fetches and
      closures (numpy truth: ``eval_points(views="stochastic")``, ``NUMPY_VIEWS``). In the EEVEE group
      (``"bilinear"`` filter) with ``values_rgb`` (default) each pair is lit on its own through a Shader
      to RGB node and the 3 colours are weighted into one Emission: EEVEE does not keep 6 closures of a
      mixed material apart (measured with Mix Shader nodes on view-dependent normals: 12 % from the value
      interpolation, 0.8 % through Shader to RGB; ``docs/rendering.md``); the surface then emits its lit
      colour, as the real-time group does.
    * ``"blend"``: the parameters of the 3 views blended with w_k, then one closure pair:
      noise-free, 3 views' fetches, one pair's closures, and between views an approximation of the
      value interpolation (blended normals and roughness; numpy: ``eval_points(views="blend")``).

    Through a coverage ID map the 4 output-grid taps are read through the map, the atlases
    Closest at their source texels and blended per corner. With ``fast_path`` and the
    ``"linear"`` filter (Cycles) corner 0's map texel is fetched once and its B hint selects,
    through a Mix Shader (Cycles' SVM skips the unselected input of a 0/1 factor), between that
    per-corner evaluation (B = 0) and one Linear fetch per atlas at corner 0's source position
    (B = 1: a translated 2×2 block, so the bilinear filter there equals the 4-corner blend; the
    tiles' periodic padding holds the wrapped neighbours), each with its own closures. B = 0 with
    ``"blend"`` views: the 4 corners' parameters blended (a Wang map's points inside a cell read corners
    1–3 as corner 0's atlas neighbours, a nested branch on an exact 0/1 "inside cell" factor; only the
    points on a cell's last row or column pay 3 cell lookups); with ``"stochastic"`` views one corner per
    sample as well, corner k with probability its bilinear weight (two more hashes of the same white
    noise), so the expectation is Σ_k w_k·closures(corner k), the per-corner blend of reconstructions
    (the view choice's value interpolation, applied to the corners; at the seams it differs from blending
    the parameters by 1.7–2.2 % relative RMSE in tests/test_nodegroup_fastpath.py), at one lookup and 2
    Closest fetches per seam point instead of 3 lookups and 8 fetches. With
    ``frame_rotation`` the local frame is turned by corner 0's α (the map's alpha) for the view
    lookup and the fitted normal (``_rotate_frame``).
    """
    from ...btf_addon.compress.closurefit import read_closure_manifest
    check_group_views(views)
    if texture_filter not in CLOSURE_FILTERS:
        raise BTFError(f"unknown closure texture filter {texture_filter!r} ({', '.join(CLOSURE_FILTERS)})")
    closure_dir = os.path.abspath(os.fspath(closure_dir))
    m = read_closure_manifest(closure_dir)
    lay = m["atlas"]
    imgs = {k: load_data_image(os.path.join(closure_dir, m["images"][k]))
            for k in ("albedo", "normal", "view_lookup_a", "view_lookup_b")}
    ng, t = _new_group(name)
    ng.interface.new_socket("BSDF", in_out="OUTPUT", socket_type="NodeSocketShader")
    gout = t.node("NodeGroupOutput")
    N, x, y, V, P = _local_frame(t)
    from .tree import _mapped_uv
    uv = _mapped_uv(t, not m.get("coverage"))      # physical scale (issue 22), not over an ID map's atlas
    cov = m.get("coverage")
    fast_path = bool(fast_path and cov and texture_filter == "linear")
    rotate = bool(cov and cov.get("frame_rotation") and cov.get("wang") is None)
    if cov:
        cov_img = load_data_image(os.path.join(closure_dir, cov["file"]))
        cells = load_data_image(os.path.join(closure_dir, cov["wang"]["cells_file"])) if cov.get("wang") else None
        grid = _grid_vec(t, uv, cov["width"], cov["height"])
        # corner 0 through the map, shared: source texel, B hint, and α where the frame turns
        parts = {}
        src0, alpha0 = _cover_lookup_vec(t, cov, cov_img, grid[0], cells, parts)
        hint = _level0_hint(t, t.separate(src0)[2])
        if rotate:
            x, y = _rotate_frame(t, x, y, N, alpha0)
    vx, vy, vz = _to_local(t, V, x, y, N)
    ouv = _octa_uv(t, vx, vy, vz)
    # 2 lookup fetches (closurefit.write_closure_images): weights w0, w1 (w2 = 1 − w0 − w1) and the
    # atlas origins of the 3 nearest views (closurefit.tile_origins), so that addressing a view's tile
    # is one vector add here instead of index -> tile arithmetic at every shading point
    ca_, aa_ = t.image(imgs["view_lookup_a"], ouv)
    cb_, ab_ = t.image(imgs["view_lookup_b"], ouv)
    w0, w1, u00 = t.separate(ca_)
    u02, v00, v01 = t.separate(cb_)
    origins = [t.combine(u, v, 0.0) for u, v in ((u00, v00), (aa_, v01), (u02, ab_))]
    wa, ha, th = float(lay["width"]), float(lay["height"]), float(lay["tex_h"])
    if not cov:
        # the tile texel offset, shared by the views: fract (the BTF repeats over UV) scaled to one tile
        fuv = t.vmath("MULTIPLY", t.vmath("FRACTION", uv), (float(lay["tex_w"]) / wa, th / ha, 0.0))
    elif fast_path:
        # corner 0's source position (texel x + tx, y + ty) in a tile's atlas UV, filtered Linear there
        fuv = _vmadd(t, t.vmath("ADD", src0, grid[1]), (1.0 / wa, -1.0 / ha, 0.0), (0.5 / wa, (th - 0.5) / ha, 0.0))
    corner_offsets = None

    def params(origin):
        if corner_offsets is not None:
            # a coverage map: the 4 output-grid taps, each at its own source texel (Closest), blended per corner
            ca = aa = cn = an = None
            for off, w in corner_offsets:
                auv = t.vmath("ADD", off, origin)
                c1, a1 = t.image(imgs["albedo"], auv, "Closest", "EXTEND")
                c2, a2 = t.image(imgs["normal"], auv, "Closest", "EXTEND")
                if w is None:           # one corner, chosen per sample (its weight is its probability)
                    return c1, a1, c2, a2
                w3 = t.combine(w, w, w)
                ca, cn = _vmadd(t, c1, w3, ca), _vmadd(t, c2, w3, cn)
                aa = t.math("MULTIPLY", a1, w) if aa is None else t.math("MULTIPLY_ADD", a1, w, aa)
                an = t.math("MULTIPLY", a2, w) if an is None else t.math("MULTIPLY_ADD", a2, w, an)
            return ca, aa, cn, an
        auv = t.vmath("ADD", fuv, origin)
        if texture_filter == "bilinear":
            (ca, aa), (cn, an) = _bilinear_closest(t, (imgs["albedo"], imgs["normal"]), auv,
                                                   (lay["width"], lay["height"]))
            return ca, aa, cn, an
        ca, aa = t.image(imgs["albedo"], auv, "Linear", "EXTEND")
        cn, an = t.image(imgs["normal"], auv, "Linear", "EXTEND")
        return ca, aa, cn, an

    if views == "stochastic":
        noise = t.node("ShaderNodeTexWhiteNoise", noise_dimensions="3D")
        t.link(P, noise.inputs["Vector"])
        r = noise.outputs["Value"]
        # view 0 where r < w0, view 1 where w0 ≤ r < w0 + w1, else view 2
        first = t.math("LESS_THAN", r, w0)
        second = t.math("LESS_THAN", r, t.math("ADD", w0, w1))
        chosen = _mix_vec(t, first, _mix_vec(t, second, origins[2], origins[1]), origins[0])
    else:
        wv = [w0, w1, t.math("SUBTRACT", t.math("SUBTRACT", 1.0, w0), w1)]

    def closures():
        """The Diffuse + GGX pair of the parameters ``params`` reads (shader socket); with ``"values"`` views
        the 3 views' pairs mixed by their weights."""
        if views == "stochastic":
            return closure_pair(*params(chosen))
        if views == "values":
            pairs = [closure_pair(*params(origins[k])) for k in range(3)]
            if texture_filter == "bilinear" and values_rgb:
                # EEVEE: each pair lit on its own (Shader to RGB), the 3 colours weighted, one Emission
                col = None
                for k, pair in enumerate(pairs):
                    rgb = t.node("ShaderNodeShaderToRGB")
                    t.link(pair, rgb.inputs["Shader"])
                    col = _vmadd(t, rgb.outputs["Color"], t.combine(wv[k], wv[k], wv[k]), col)
                em = t.node("ShaderNodeEmission")
                t.link(col, em.inputs["Color"])
                return em.outputs[0]
            # Σ w_k·pair_k as two Mix Shaders (linear in radiance): (1 − w2)·mix(pair0, pair1, w1/(w0 + w1)) +
            # w2·pair2; w0 + w1 = 0 (all weight on view 2): Blender's DIVIDE gives 0, and w2 = 1 takes pair 2
            first = _branch(t, t.math("DIVIDE", w1, t.math("ADD", w0, w1)), pairs[0], pairs[1], "view weights 0-1")
            return _branch(t, wv[2], first, pairs[2], "view weight 2")
        # "blend": the 3 views' parameters blended with their weights, then one pair
        albedo = spec = nrm = rough = None
        for k in range(3):
            ca, aa, cn, an = params(origins[k])
            # weighted sums as multiply-adds: one node per term and view
            w = wv[k]
            w3 = t.combine(w, w, w)
            albedo = _vmadd(t, ca, w3, albedo)
            nrm = _vmadd(t, cn, w3, nrm)
            spec = t.math("MULTIPLY", aa, w) if spec is None else t.math("MULTIPLY_ADD", aa, w, spec)
            rough = t.math("MULTIPLY", an, w) if rough is None else t.math("MULTIPLY_ADD", an, w, rough)
        return closure_pair(albedo, spec, nrm, rough)

    def closure_pair(albedo, spec, nrm, rough):
        """Diffuse (``albedo``) + GGX (grey ``spec``, ``rough``) with the fitted normal ``nrm`` (local frame)."""
        nx, ny, nz = t.separate(nrm)
        # not normalised here: both engines' closures normalise their normal input (Cycles'
        # svm_node_closure_bsdf: safe_normalize_fallback)
        nw = t.vmath("ADD", t.vmath("ADD", t.vmath("SCALE", x, scale=nx), t.vmath("SCALE", y, scale=ny)),
                     t.vmath("SCALE", N, scale=nz))
        dif = t.node("ShaderNodeBsdfDiffuse")
        t.link(albedo, dif.inputs["Color"])
        t.link(nw, dif.inputs["Normal"])
        gl = t.node("ShaderNodeBsdfGlossy", distribution="GGX")
        t.link(t.combine(spec, spec, spec), gl.inputs["Color"])
        t.link(rough, gl.inputs["Roughness"])
        t.link(nw, gl.inputs["Normal"])
        add = t.node("ShaderNodeAddShader")
        t.link(dif.outputs[0], add.inputs[0])
        t.link(gl.outputs[0], add.inputs[1])
        return add.outputs[0]

    if not cov:
        out = closures()
    else:
        # the per-corner evaluation; with the fast path, B selects it (0) or the one-fetch one (1), and
        # Cycles runs only the selected input's nodes (svm.cpp generate_multi_closure)
        if fast_path and views == "stochastic":
            # B = 0 with stochastic views: one corner per sample as well, corner (i, j) (i, j ∈ {0, 1}) with
            # probability its bilinear weight (i: right with probability tx, j: lower with probability ty, from
            # two more hashes of the view choice's white noise), so the expectation is the per-corner blend and
            # a seam point pays one lookup and 2 Closest fetches instead of 3 lookups and 8 fetches
            r1, r2, _ = t.separate(noise.outputs["Color"])
            tx, ty, _ = t.separate(grid[1])
            step = t.combine(t.math("LESS_THAN", r1, tx), t.math("LESS_THAN", r2, ty), 0.0)
            wa_, ha_ = 1.0 / float(lay["width"]), -1.0 / float(lay["height"])
            off = (0.5 / float(lay["width"]), (float(lay["tex_h"]) - 0.5) / float(lay["height"]), 0.0)
            col = _cover_lookup_vec(t, cov, cov_img, t.vmath("ADD", grid[0], step), cells)[0]
            corner_offsets = [(_vmadd(t, col, (wa_, ha_, 0.0), off), None)]
            out = closures()
            if cells is not None:
                # inside a cell the chosen corner is corner 0's atlas neighbour: one fetch, no cell lookup
                d = 1.0 / (4 * int(cov["wang"]["tile"]))
                col = t.image(cov_img, _vmadd(t, step, (d, -d, 0.0), parts["atlas_uv"]), "Closest", "REPEAT")[0]
                corner_offsets = [(_vmadd(t, col, (wa_, ha_, 0.0), off), None)]
                out = _branch(t, _wang_inside(t, cov, parts), out, closures(), "inside cell")
        else:
            corner_offsets = _closure_cover_offsets(t, cov, cov_img, grid, src0, lay, cells)
            out = closures()
        if fast_path and cells is not None and views != "stochastic":
            # B = 0 inside a cell (lx, ly ≤ T − 2): corners 1–3 are corner 0's atlas neighbours, 3 fetches instead
            # of 3 cell lookups; only the points on a cell's last row or column pay those (a nested branch)
            corner_offsets = _closure_cover_offsets(t, cov, cov_img, grid, src0, lay, cells,
                                                    _wang_neighbours(t, cov, cov_img, parts))
            out = _branch(t, _wang_inside(t, cov, parts), out, closures(), "inside cell")
        if fast_path:
            corner_offsets = None
            fast = closures()
            out = _branch(t, hint, out, fast)
    t.link(out, gout.inputs["BSDF"])
    ng["btf_closure_dir"] = closure_dir
    ng["btf_closure_views"] = views
    ng["btf_closure_filter"] = texture_filter
    ng["btf_fast_path"] = fast_path
    ng["btf_frame_rotation"] = rotate
    return lay_out(ng)


def ensure_closure_dir(src, out_dir=None, iterations=8):
    """A closure-image directory for ``src``: itself if it is one, else fit the BTF / compressed BTF there.

    ``out_dir`` defaults to ``<src>.closure`` beside it.
    """
    from ...btf_addon.compress import closurefit, encode
    from ...btf_addon.errors import BTFError
    src = os.path.abspath(os.fspath(src))
    if os.path.isfile(os.path.join(src, closurefit.CLOSURE_MANIFEST)):
        closurefit.read_closure_manifest(src, checksum=True)      # the user's folder: refused if damaged
        return src
    out_dir = out_dir or src.rstrip(os.sep) + ".closure"
    if os.path.isfile(os.path.join(out_dir, closurefit.CLOSURE_MANIFEST)):
        try:
            closurefit.read_closure_manifest(out_dir, checksum=True)
            return out_dir
        except BTFError:
            pass                                                     # ours: written again below
    from ...btf_addon.formats import open_btf
    source = open_btf(src)
    # a closure container (compress --method closure) is used as it is; any other source (a measured
    # table, a Bonn file, another model's decode) is fitted
    comp = source if source.method == "closure" else encode(source, "closure", iterations=iterations)
    closurefit.write_closure_images(comp, out_dir)
    return out_dir


def build_closure_material(name, closure_dir_or_btf_dir, views="stochastic", fast_path=True, values_rgb=True):
    """A material that is the native-closure BTF of a closure-image directory (or a BTF, fitted first).

    ``views``: "stochastic" | "values" | "blend" and ``values_rgb`` (``build_closure_group``); ``fast_path``: through an ID map, the Cycles group's B-hint branch
    (``build_closure_group``; False: per-corner only).
    """
    cdir = ensure_closure_dir(closure_dir_or_btf_dir)
    mat = _fresh_material(name)
    nt = mat.node_tree
    # one group per engine (the material output's target): Cycles filters the atlases with its
    # Linear lookups, EEVEE must not (its Linear lookups MIP-map across tiles, _bilinear_closest)
    for target, filt, y in (("CYCLES", "linear", 0.0), ("EEVEE", "bilinear", -300.0)):
        _engine_output(nt, build_closure_group(f"BTF Closures {name} ({target.title()})", cdir, views, filt,
                                               fast_path, values_rgb),
                       f"BTF (native closures, {views} views, {target.title()})", target, y, "BSDF")
    # the fitted normals are part of the reflectance model, not a bump map: Cycles' bump-map
    # correction (a GGX shadowing factor on diffuse closures whose normal departs from the smooth
    # one, growing towards the smooth normal's horizon) would darken every curved surface towards
    # its terminator, which the BTF does not do (measured: 15 % relative RMSE on a sphere)
    if hasattr(mat.cycles, "use_bump_map_correction"):
        mat.cycles.use_bump_map_correction = False
    mat[PATH_PROP] = "closures"
    mat[DIR_PROP] = cdir
    mat["btf_closure_views"] = views
    return mat
