"""The real-time factor-image group (seed §5.3): exact reconstruction of the factors for scene lamps."""
from __future__ import annotations

import math
import os
from types import SimpleNamespace

import bpy
import numpy as np

from ...btf_addon.errors import BTFError
from ..lights import socket_name
from ..world_light import TRANSFER_VIEWS
from ..world_light import WORLD_SPEC_PROP
from ..world_light import _world_spec
from .coverage import _cover_lookup, _grid_taps, _has_coverage, _level0_hint, _next_texel, _rotate_frame
from .tree import (
    DIR_PROP,
    PATH_PROP,
    _branch,
    _color,
    _engine_output,
    _exp80,
    _fresh_material,
    _instance,
    _local_frame,
    _lookup,
    _new_group,
    _octa_uv,
    _set_output,
    _sub_group,
    _to_local,
    lay_out,
    load_data_image)
from .world import WORLD_AO_DISTANCE, WORLD_AO_SAMPLES, bent_image, transfer_image


REALTIME_COLORS = ("rgb", "linear", "ylog-ratio", "exp")
REALTIME_SET_MODES = ("shared", "view")
# how the real-time group's B = 0 branch (Cycles, through a map) combines the 4 mapped corners
REALTIME_CORNERS = ("blend", "stochastic")


def _factor_manifest(factor_dir):
    """(manifest, LoadedFactors) of a factor-image folder; BTFError for what the group cannot evaluate."""
    from ...btf_addon.render.factor_images import load_factor_images
    lf = load_factor_images(factor_dir)   # validates the folder, names a bad file
    m = lf.manifest
    md = m["model"]
    if md["set_mode"] not in REALTIME_SET_MODES:
        raise BTFError(f"the real-time node group evaluates factor models (set modes "
                       f"{', '.join(REALTIME_SET_MODES)}); method {m['method']!r} is written as the raw table "
                       f"(set mode {md['set_mode']!r}: one spatial set per measured image): use the OSL path "
                       f"or a compressed BTF", factor_dir)
    if md["color"]["model"] not in REALTIME_COLORS:
        raise BTFError(f"the real-time node group handles colour models {REALTIME_COLORS}, "
                       f"not {md['color']['model']!r}: use the OSL path", factor_dir)
    if len(m["channels"]) != 3:
        raise BTFError(f"the real-time node group needs RGB, the factors have {len(m['channels'])} channels: "
                       f"use the OSL path", factor_dir)
    return m, lf


def _zero_angular(lf):
    """Angular scalars q that are 0 in every block: their products are left out (exact: 0·G adds 0).

    A DFMF term lives in one model channel (sa = 3, the other two scalars are 0), so this
    cuts its per-pair dot products to one product per term.
    """
    import numpy as np
    K = int(lf.manifest["model"]["n_clusters"])
    iv, il = (a.ravel() for a in np.meshgrid(np.arange(lf.NV), np.arange(lf.NL), indexing="ij"))
    nz = np.zeros(lf.Q, bool)
    for k in range(K):
        nz |= np.any(lf.angular(np.full(len(iv), k), iv, il) != 0, axis=0)
    return {int(q) for q in np.flatnonzero(~nz)}


def _scalars(t, groups):
    """RGBA group sockets [(colour, alpha), …] -> flat list of float sockets (4 per group)."""
    out = []
    for col, alpha in groups:
        sep = t.node("ShaderNodeSeparateColor")     # a colour input: no conversion node (see ``_Tree.fetch``)
        t.link(col, sep.inputs[0])
        out += list(sep.outputs)[:3] + [alpha]
    return out


class _Realtime:
    """Builds the real-time group of one factor-image folder (``build_realtime_group``).

    Nested groups keep it quick to build (every new node costs Blender a tree update in
    proportion to the tree's size: one flat group of a PCMF-8 with 4 lights took 3 minutes):
    a *pair* group (the angular fetches of one measured (view, light) pair, weighted, and
    for a non-linear colour model its non-linear part), a *block* group (one light at one
    spatial corner: the corner's cluster id and G, the angular texel addresses, 9 pair
    instances, the dot product and colour), for view sets a *view G* group (one view's tile,
    filtered by hand) and the outer group (local frame, view lookup, spatial filtering, per
    light its direction, lookup, weights and one block per corner). Blender inlines them
    before Cycles and EEVEE compile. Every fetch with a computed coordinate is ordered
    through ``_Tree.dep`` (see ``_Tree.fetch``), across the groups too.
    """

    def __init__(self, name, factor_dir):
        self.name = name
        self.dir = factor_dir
        m, lf = _factor_manifest(factor_dir)
        self.m, self.lf = m, lf
        md, sp, an, lk = m["model"], m["spatial"], m["angular"], m["lookup"]
        self.J, self.sg, self.sa, self.D = int(md["n_terms"]), int(md["spatial_channels"]), \
            int(md["angular_channels"]), int(md["n_model_channels"])
        self.P, self.Q = self.J * self.sg, self.J * self.sa
        self.color = md["color"]
        self.linear = self.color["model"] in ("rgb", "linear")
        self.shared = md["set_mode"] == "shared"
        self.clustered = m.get("cluster") is not None
        self.NV, self.NL = int(an["block_rows"]), int(an["block_cols"])
        self.bpr, self.nag = int(an["blocks_per_row"]), int(an["n_groups"])
        self.AW, self.AH = float(an["width"]), float(an["height"])
        lv0 = sp["levels"][0]
        self.TW, self.TH = int(lv0["tile_w"]), int(lv0["tile_h"])
        self.SW, self.SH = float(lv0["width"]), float(lv0["height"])
        self.tiles_x = float(sp["tiles_x"])
        img = lambda fn: load_data_image(os.path.join(factor_dir, fn))  # noqa: E731
        self.g_imgs = [img(fn) for fn in lv0["files"]]
        self.a_img = img(an["file"])
        self.k_img = img(m["cluster"]["file"]) if self.clustered else None
        self.vl = (img(lk["view"]["index"]), img(lk["view"]["weight"]))
        self.ll = (img(lk["light"]["index"]), img(lk["light"]["weight"]))
        self.cov = m.get("coverage")
        self.cov_img = img(self.cov["file"]) if self.cov else None
        self.cov_cells = img(self.cov["wang"]["cells_file"]) if self.cov and self.cov.get("wang") else None
        self.zero = _zero_angular(lf)
        self.a_need = {qg: [4 * qg + c < self.Q and 4 * qg + c not in self.zero for c in range(4)]
                       for qg in range(self.nag)}
        self.live = [qg for qg in range(self.nag) if any(self.a_need[qg])]

    # -- shared helpers ------------------------------------------------------------------
    def pixel(self, t, col, row, tile=None, atlas=True):
        """(u, v) of the centre of tile texel (col, row from the top) in the spatial atlas (tile: (tc, tr)
        sockets, or None for tile 0), or with ``atlas=False`` in the one-tile cluster map."""
        if tile is not None:
            col = t.math("MULTIPLY_ADD", tile[0], float(self.TW), col)
            row = t.math("MULTIPLY_ADD", tile[1], float(self.TH), row)
        w, h = (self.SW, self.SH) if atlas else (float(self.TW), float(self.TH))
        return (t.math("DIVIDE", t.math("ADD", col, 0.5), w),
                t.math("SUBTRACT", 1.0, t.math("DIVIDE", t.math("ADD", row, 0.5), h)))

    def fetch_g(self, t, col, row, tile=None):
        """G (P scalars) of one texel, Closest."""
        u, v = self.pixel(t, col, row, tile)
        out = []
        for gi, gimg in enumerate(self.g_imgs):
            out += t.fetch(gimg, u, v, min(4, self.P - 4 * gi))
        return out[:self.P]

    def tile(self, t, iv):
        """(tile column, tile row) of view iv's spatial set (set s = iv: s % tiles_x, s // tiles_x)."""
        tr = t.math("FLOOR", t.math("DIVIDE", t.math("ADD", iv, 0.5), self.tiles_x))   # ½ guards exact multiples
        return t.math("SUBTRACT", iv, t.math("MULTIPLY", tr, self.tiles_x)), tr

    def dot(self, t, Gs, As):
        """z_d = Σ_j G[j·sg + d·(sg>1)] · A[j·sa + d·(sa>1)], leaving out the all-zero angular scalars."""
        z = []
        for d in range(self.D):
            acc = None
            for j in range(self.J):
                q = j * self.sa + (d if self.sa > 1 else 0)
                if q in self.zero:
                    continue
                gq = Gs[j * self.sg + (d if self.sg > 1 else 0)]
                acc = t.math("MULTIPLY", gq, As[q]) if acc is None else t.math("MULTIPLY_ADD", gq, As[q], acc)
            z.append(0.0 if acc is None else acc)
        return z

    def view_g_group(self):
        """Inputs dep, iv, x0–x3/y0–y3 (the 4 tap texels: col, row), t0–t3 (their bilinear weights); outputs
        dep and g{p}: G of view iv's spatial set, bilinear with periodic wrap inside its atlas tile (the
        taps come wrapped, or from a coverage map)."""
        ng, t, gin, gout = _sub_group(f"{self.name} · view G", ["dep", "iv"] +
                                      [f"{a}{c}" for c in range(4) for a in "xy"] +
                                      [f"t{c}" for c in range(4)],
                                      [("dep", "NodeSocketFloat")] + [(f"g{p}", "NodeSocketFloat")
                                                                      for p in range(self.P)])
        g = gin.outputs
        t.dep = g["dep"]
        til, acc = self.tile(t, g["iv"]), [None] * self.P
        for c, (col, row) in enumerate((f"x{k}", f"y{k}") for k in range(4)):
            w = g[f"t{c}"]
            for p, gq in enumerate(self.fetch_g(t, g[col], g[row], til)):
                acc[p] = t.math("MULTIPLY", gq, w) if acc[p] is None else t.math("MULTIPLY_ADD", gq, w, acc[p])
        for p in range(self.P):
            t.link(acc[p], gout.inputs[f"g{p}"])
        t.link(t.dep, gout.inputs["dep"])
        return ng

    def cover_group(self):
        """Inputs dep, c, r (a level-0 output texel of the coverage grid, any integer); outputs dep and x, y:
        the source texel the coverage map gives it (``coverage_images.CoverageMap.source_xy``)."""
        ng, t, gin, gout = _sub_group(f"{self.name} · coverage", ["dep", "c", "r"],
                                      [("dep", "NodeSocketFloat"), ("x", "NodeSocketFloat"), ("y", "NodeSocketFloat")])
        g = gin.outputs
        t.dep = g["dep"]
        x, y = _cover_lookup(t, self.cov, self.cov_img, g["c"], g["r"], self.cov_cells)
        t.link(x, gout.inputs["x"])
        t.link(y, gout.inputs["y"])
        t.link(t.dep, gout.inputs["dep"])
        return ng

    # -- one measured pair ----------------------------------------------------------------
    def pair_group(self):
        """One measured pair. Inputs dep, w, u{qg}/v{qg} (the pair's texel centres of the angular groups) and
        linear colour: c{qg} (vector) / a{qg} (float), the running Σ w·A of group qg's RGB / alpha;
        non-linear colour: g{p} (G). Outputs dep and c{qg}/a{qg} (linear: + w·A) or rgb = w·pre-colour
        (``_color_pre``: the non-linear part of the colour model, per pair)."""
        ins = ["dep", "w"] + [f"{c}{qg}" for qg in self.live for c in "uv"]
        outs = [("dep", "NodeSocketFloat")]
        if self.linear:
            for qg in self.live:
                ins.append((f"c{qg}", "NodeSocketVector"))
                outs.append((f"c{qg}", "NodeSocketVector"))
                if self.a_need[qg][3]:
                    ins.append(f"a{qg}")
                    outs.append((f"a{qg}", "NodeSocketFloat"))
        else:
            ins += [f"g{p}" for p in range(self.P)]
            outs.append(("rgb", "NodeSocketVector"))
        ng, t, gin, gout = _sub_group(f"{self.name} · pair", ins, outs)
        g = gin.outputs
        t.dep = g["dep"]
        if self.linear:
            # the whole RGBA group weighted at once (vector multiply-add), no Separate node per fetch
            wv = t.combine(g["w"], g["w"], g["w"])
            for qg in self.live:
                col, alpha = t.image(self.a_img, t.combine(g[f"u{qg}"], g[f"v{qg}"], t.dep))
                t.dep = alpha
                acc = t.node("ShaderNodeVectorMath", operation="MULTIPLY_ADD")
                for i, val in enumerate((col, wv, g[f"c{qg}"])):
                    t.link(val, acc.inputs[i])
                t.link(acc.outputs["Vector"], gout.inputs[f"c{qg}"])
                if self.a_need[qg][3]:
                    t.link(t.math("MULTIPLY_ADD", alpha, g["w"], g[f"a{qg}"]), gout.inputs[f"a{qg}"])
        else:
            A = []
            for qg in range(self.nag):
                A += t.fetch(self.a_img, g[f"u{qg}"], g[f"v{qg}"], self.a_need[qg]) if qg in self.live else [None] * 4
            z = self.dot(t, [g[f"g{p}"] for p in range(self.P)], A)
            t.link(t.vmath("SCALE", _color_pre(t, z, self.color), scale=g["w"]), gout.inputs["rgb"])
        t.link(t.dep, gout.inputs["dep"])
        return ng

    # -- one light at one spatial corner ----------------------------------------------------------
    def block_group(self, pair, n_lights=3, label="block", n_views=3):
        """Inputs dep, iv0–2, il0–2, w0–8 (w_ab at 3a + b) and the corner: tc, tr (tap texel, clustered
        models) or g{p} (filtered G, shared sets) or g{a}_{p} (G of the 3 views' sets); outputs dep, rgb.
        ``n_lights`` 1 (the radiance-transfer block, ``world_parts``): one light index il0 and weights w0, w3, w6
        (3 pairs, one per view). ``n_views`` 1 (the stochastic transfer: shared or clustered sets): view iv0 alone."""
        P = self.P
        nb, nv = int(n_lights), int(n_views)
        ins = ["dep"] + [f"iv{a}" for a in range(nv)] + [f"il{b}" for b in range(nb)] + \
            [f"w{3 * a + b}" for a in range(nv) for b in range(nb)]
        if self.clustered:
            ins += ["tc", "tr"]
        elif self.shared:
            ins += [f"g{p}" for p in range(P)]
        else:
            ins += [f"g{a}_{p}" for a in range(3) for p in range(P)]
        ng, t, gin, gout = _sub_group(f"{self.name} · {label}", ins,
                                      [("dep", "NodeSocketFloat"), ("rgb", "NodeSocketVector")])
        g = gin.outputs
        t.dep = g["dep"]
        iv = [g[f"iv{a}"] for a in range(nv)]
        il = [g[f"il{b}"] for b in range(nb)]
        if self.clustered:
            k = t.fetch(self.k_img, *self.pixel(t, g["tc"], g["tr"], atlas=False), 1)[0]
            if self.shared:
                gc = self.fetch_g(t, g["tc"], g["tr"])
                G = lambda a: gc  # noqa: E731
            else:
                cache = {}

                def G(a):
                    if a not in cache:
                        cache[a] = self.fetch_g(t, g["tc"], g["tr"], self.tile(t, iv[a]))
                    return cache[a]
        else:
            k = None
            if self.shared:
                gs = [g[f"g{p}"] for p in range(P)]
                G = lambda a: gs  # noqa: E731
            else:
                G = lambda a: [g[f"g{a}_{p}"] for p in range(P)]  # noqa: E731
        # angular texel of (view iv, light il) in block k·nag + qg: ((blk % bpr)·NL + il, (blk // bpr)·NV + iv)
        ucol, vrow = {}, {}
        for qg in self.live:
            if k is None:
                br, bc = divmod(qg, self.bpr)
                cb, rb = float(bc * self.NL) + 0.5, float(br * self.NV) + 0.5
            else:
                blk = t.math("MULTIPLY_ADD", k, float(self.nag), float(qg))
                br = t.math("FLOOR", t.math("DIVIDE", t.math("ADD", blk, 0.5), float(self.bpr)))
                bc = t.math("SUBTRACT", blk, t.math("MULTIPLY", br, float(self.bpr)))
                cb, rb = t.math("MULTIPLY_ADD", bc, float(self.NL), 0.5), t.math("MULTIPLY_ADD", br, float(self.NV), 0.5)
            for b in range(nb):
                ucol[b, qg] = t.math("DIVIDE", t.math("ADD", il[b], cb), self.AW)
            for a in range(nv):
                vrow[a, qg] = t.math("SUBTRACT", 1.0, t.math("DIVIDE", t.math("ADD", iv[a], rb), self.AH))

        def run_pair(a, b, **extra):
            uvs = {f"{c}{qg}": (ucol[b, qg] if c == "u" else vrow[a, qg]) for qg in self.live for c in "uv"}
            n = _instance(t, pair, dep=t.dep, w=g[f"w{3 * a + b}"], **uvs, **extra)
            t.dep = n.outputs["dep"]
            return n

        if self.linear:
            # a linear colour model commutes with the blend: weight the angular factors, then one dot
            # product per spatial set (shared: Σ_j G_j · Σ_pairs w·A_j; view sets: per view a)
            z = [None] * self.D
            for views in ([tuple(range(nv))] if self.shared else [(a,) for a in range(nv)]):
                acc = {}
                for qg in self.live:
                    acc[f"c{qg}"] = (0.0, 0.0, 0.0)
                    if self.a_need[qg][3]:
                        acc[f"a{qg}"] = 0.0
                for a in views:
                    for b in range(nb):
                        n = run_pair(a, b, **acc)
                        acc = {key: n.outputs[key] for key in acc}
                As = [None] * (4 * self.nag)
                for qg in self.live:
                    sep = t.separate(acc[f"c{qg}"])
                    t.sink([sep[c] for c in range(3) if not self.a_need[qg][c]])
                    for c in range(3):
                        if self.a_need[qg][c]:
                            As[4 * qg + c] = sep[c]
                    if self.a_need[qg][3]:
                        As[4 * qg + 3] = acc[f"a{qg}"]
                za = self.dot(t, G(views[0]), As)
                z = [zd if zs is None else t.math("ADD", zs, zd) for zs, zd in zip(z, za)]
            rgb = _color(t, z, self.color)
        else:
            rgb = None          # non-linear colour: per measured pair, then the 9-pair blend
            for a in range(nv):
                Ga = G(a)
                for b in range(nb):
                    n = run_pair(a, b, **{f"g{p}": Ga[p] for p in range(P)})
                    rgb = n.outputs["rgb"] if rgb is None else t.vmath("ADD", rgb, n.outputs["rgb"])
            rgb = _color_post(t, rgb, self.color)
        t.link(rgb, gout.inputs["rgb"])
        t.link(t.dep, gout.inputs["dep"])
        return ng

    # -- the outer group ---------------------------------------------------------------------
    def mapped_taps(self, t, grid, src0):
        """[(col, row)] source texels of the 4 output-grid taps, each through the map (corner 0's given)."""
        x0f, y0f = grid[0], grid[1]
        x1f, y1f = t.math("ADD", x0f, 1.0), t.math("ADD", y0f, 1.0)
        cover = self.cover_group()
        pts = [tuple(src0)]
        for col, row in ((x1f, y0f), (x0f, y1f), (x1f, y1f)):
            n = _instance(t, cover, dep=t.dep, c=col, r=row)
            t.dep = n.outputs["dep"]
            pts.append((n.outputs["x"], n.outputs["y"]))
        return pts

    def corners(self, t, uv, grid, iv, taps, fast=False):
        """The spatial corners, [(bilinear weight | None, block inputs)].

        ``taps``: None (no map: the surface UV addresses the sample itself), the 4 mapped source texels
        (blend per corner), or with ``fast`` corner 0's source texel (x, y) of a translated 2×2 block: the
        other taps are its neighbours (x + 1, y + 1, periodic), and shared unclustered factors are filtered
        by Blender there (Linear, Repeat at the source position: equal to the 4-corner blend)."""
        P = self.P
        if not self.clustered and self.shared and (taps is None or fast):      # G filtered by Blender
            if taps is None:
                Gs = _scalars(t, [t.image(gi, uv, "Linear", "REPEAT") for gi in self.g_imgs])
            else:
                tx, ty = grid[2], grid[3]
                u = t.math("MULTIPLY_ADD", t.math("ADD", taps[0], tx), 1.0 / self.TW, 0.5 / self.TW)
                v = t.math("MULTIPLY_ADD", t.math("ADD", taps[1], ty), -1.0 / self.TH, 1.0 - 0.5 / self.TH)
                Gs = []
                for gi, gimg in enumerate(self.g_imgs):
                    Gs += t.fetch(gimg, u, v, min(4, P - 4 * gi), "Linear", "REPEAT")
            return [(None, {f"g{p}": Gs[p] for p in range(P)})]
        x0f, y0f, _, _, wts = grid
        if taps is None or fast:
            if taps is None:
                x0, y0 = t.math("FLOORED_MODULO", x0f, float(self.TW)), t.math("FLOORED_MODULO", y0f, float(self.TH))
            else:
                x0, y0 = taps
            x1, y1 = _next_texel(t, x0, self.TW), _next_texel(t, y0, self.TH)
            pts = [(x0, y0), (x1, y0), (x0, y1), (x1, y1)]
        else:
            pts = taps
        taps = [(col, row, w) for (col, row), w in zip(pts, wts)]
        if self.clustered:      # each tap reconstructed with its own cluster (in the block)
            return [(w, {"tc": col, "tr": row}) for col, row, w in taps]
        if self.shared:         # coverage, one spatial set: G of the 4 mapped corners, blended
            acc = [None] * P
            for col, row, w in taps:
                for p, gq in enumerate(self.fetch_g(t, col, row)):
                    acc[p] = t.math("MULTIPLY", gq, w) if acc[p] is None else t.math("MULTIPLY_ADD", gq, w, acc[p])
            return [(None, {f"g{p}": acc[p] for p in range(P)})]
        # view sets: G of each view's tile, filtered by hand, for all lights
        # one view-G group for both branches (built once: every group costs Blender a tree update)
        if getattr(self, "_view_g", None) is None:
            self._view_g = self.view_g_group()
        vg, ins = self._view_g, {}
        tap_in = {**{f"x{c}": taps[c][0] for c in range(4)}, **{f"y{c}": taps[c][1] for c in range(4)},
                  **{f"t{c}": taps[c][2] for c in range(4)}}
        for a in range(3):
            n = _instance(t, vg, dep=t.dep, iv=iv[a], **tap_in)
            t.dep = n.outputs["dep"]
            ins.update({f"g{a}_{p}": n.outputs[f"g{p}"] for p in range(P)})
        return [(None, ins)]

    def chosen_corner(self, t, grid, iv, Pos):
        """One output-grid tap per sample, tap (x0 + i, y0 + j) (i, j ∈ {0, 1}) with probability its bilinear
        weight (i = 1 with probability tx, j = 1 with probability ty, two hashes of a white noise of the shading
        position, which moves with every sample's pixel jitter), read through the map: [(None, block inputs)]
        of that tap's source texel. The real-time evaluation is linear in the corner values the per-corner
        group blends (G of a linear colour model; a clustered model's whole reconstruction per corner), so the
        expectation is that blend exactly; a non-linear unclustered model blends G before its colour model
        and is not offered this (``build``)."""
        noise = t.node("ShaderNodeTexWhiteNoise", noise_dimensions="3D")
        t.link(Pos, noise.inputs["Vector"])
        r1, r2, _ = t.separate(noise.outputs["Color"])
        c = t.math("ADD", grid[0], t.math("LESS_THAN", r1, grid[2]))
        r = t.math("ADD", grid[1], t.math("LESS_THAN", r2, grid[3]))
        col, row = _cover_lookup(t, self.cov, self.cov_img, c, r, self.cov_cells)
        if self.clustered:
            return [(None, {"tc": col, "tr": row})]
        if self.shared:
            return [(None, {f"g{p}": gq for p, gq in enumerate(self.fetch_g(t, col, row))})]
        ins = {}
        for a in range(3):      # view sets: the tap's G in each of the 3 views' tiles
            ins.update({f"g{a}_{p}": gq for p, gq in enumerate(self.fetch_g(t, col, row, self.tile(t, iv[a])))})
        return [(None, ins)]

    def light_value(self, t, block, frame, corners, ldir):
        """(Σ over ``corners`` of the BTF for the light direction ``ldir`` (world, unit) — rgb vector socket,
        the local z of ``ldir``): the per-light body every lamp slot and world sun shares."""
        N, x, y, Pos, iv, wv = frame
        lx, ly, lz = _to_local(t, ldir, x, y, N)
        il, wl = _lookup(t, self.ll[0], self.ll[1], _octa_uv(t, lx, ly, lz, pair=True))
        w = {f"w{3 * a + b}": t.math("MULTIPLY", wv[a], wl[b]) for a in range(3) for b in range(3)}
        val = None
        for wc, ins in corners:
            n = _instance(t, block, dep=t.dep, **{f"iv{a}": iv[a] for a in range(3)},
                          **{f"il{b}": il[b] for b in range(3)}, **w, **ins)
            t.dep = n.outputs["dep"]
            vc = n.outputs["rgb"] if wc is None else t.vmath("SCALE", n.outputs["rgb"], scale=wc)
            val = vc if val is None else t.vmath("ADD", val, vc)
        return val, lz

    def lamp_slot_group(self, block, corners, light_kinds):
        """``(tree, {input: socket})``: the body of one lamp slot of ``shade`` as a helper group, instanced for every
        slot, with the inputs of ``corners`` it reads. bpy 5.0.1 updates a whole tree on every node and link, so a
        group's build time grows with the square of its size; inline, the slots were 70 % of the main tree's nodes
        (FMF-8, 4 slots). Cycles and EEVEE inline nested groups: the shader is the one the inline slots made.

        Inputs: the slot's ``LAMP_SLOT_FIELDS``, the frame (N, x, y, Pos, iv0–2, wv0–2), the corners (``c{k}_w``,
        ``c{k}_<block input>``) and the fetch chain's ``dep``. Outputs: the BTF value ``val`` and local z ``lz``
        of the light, ``on``, its direction ``ldir``, its emission term ``term`` (``lit``), the toon cone's ``half`` angle, the
        ``bound`` (``response_per_cos``), its irradiance facing it ``e`` (mean of the colour) and on N, ``direct``
        (per colour) and ``direct mean``, and ``dep``."""
        V, F = "NodeSocketVector", "NodeSocketFloat"
        kinds = {"VALUE": F, "VECTOR": V, "RGBA": "NodeSocketColor"}
        inputs = [("pos", V), ("zaxis", V), ("color", "NodeSocketColor"), ("kind", F), ("radius", F),
                  ("N", V), ("x", V), ("y", V), ("Pos", V)] + [f"iv{a}" for a in range(3)] + \
            [f"wv{a}" for a in range(3)] + ["dep"]
        corner_in = {}
        for c, (wc, ins) in enumerate(corners):
            if wc is not None:
                corner_in[f"c{c}_w"] = wc
            corner_in.update({f"c{c}_{k}": v for k, v in ins.items()})
        inputs += [(k, kinds.get(getattr(v, "type", "VALUE"), F)) for k, v in corner_in.items()]
        outputs = [("val", V), ("lz", F), ("on", F), ("ldir", V), ("term", V), ("half", F), ("bound", V), ("e", F),
                   ("direct", V), ("direct mean", F), ("dep", F)]
        ng, t, gi, go = _sub_group(f"{self.name} · lamp slot", inputs, outputs)
        t.dep = gi.outputs["dep"]
        slot = SimpleNamespace(outputs={socket_name(0, f): gi.outputs[f] for f in LAMP_SLOT_FIELDS})
        N, Pos, color = gi.outputs["N"], gi.outputs["Pos"], gi.outputs["color"]
        frame = (N, gi.outputs["x"], gi.outputs["y"], Pos, [gi.outputs[f"iv{a}"] for a in range(3)],
                 [gi.outputs[f"wv{a}"] for a in range(3)])
        cs = [(None if wc is None else gi.outputs[f"c{c}_w"], {k: gi.outputs[f"c{c}_{k}"] for k in ins})
              for c, (wc, ins) in enumerate(corners)]
        on = t.math("GREATER_THAN", gi.outputs["kind"], 0.5)
        ldir, att = _light_dir_att(t, slot, 0, Pos, light_kinds)
        val, lz = self.light_value(t, block, frame, cs, ldir)
        att_on = t.math("MULTIPLY", att, on)
        # the lamp's irradiance facing it (mean of the colour): what a white Diffuse facing it receives
        e = t.math("MULTIPLY", att_on, t.vmath("DOT_PRODUCT", color, (1 / 3, 1 / 3, 1 / 3)))
        cos_n = t.math("MAXIMUM", t.vmath("DOT_PRODUCT", N, t.vmath("NORMALIZE", ldir)), 0.0)
        got = {"val": val, "lz": lz, "on": on, "ldir": ldir, "term": self.lit(t, val, lz, att_on, color),
               "half": _light_half_angle(t, slot, 0, Pos, light_kinds), "bound": self.response_per_cos(t, val, lz, on),
               "e": e, "direct": t.vmath("SCALE", color, scale=t.math("MULTIPLY", att_on, cos_n)),
               "direct mean": t.math("MULTIPLY", e, cos_n), "dep": t.dep}
        for k, sock in got.items():
            t.link(sock, go.inputs[k])
        return ng, corner_in

    def lit(self, t, val, lz, scale, color):
        """``val · scale / π · [l_z > 0] (· max(l_z, 0) without the cosine) ⊙ color`` (vector socket)."""
        scale = t.math("MULTIPLY", scale, 1.0 / math.pi)
        scale = t.math("MULTIPLY", scale, t.math("GREATER_THAN", lz, 0.0))
        if not self.m["cosine_included"]:
            scale = t.math("MULTIPLY", scale, t.math("MAXIMUM", lz, 0.0))
        return t.vmath("MULTIPLY", t.vmath("SCALE", val, scale=scale), color)

    def lamp_bsdf(self, t, val, lz, on, ldir, half_angle, minus=None):
        """A Diffuse Toon BSDF standing for one lamp slot, so that Cycles traces the lamp's shadow itself
        (Cycles 5.0 has no ray-cast shader node).

        Cycles' diffuse toon (``kernel/closure/bsdf_toon.h``) evaluates to ``1 / (2π (1 − cos a))`` inside the cone
        of half-angle ``a = Size · π/2`` about its Normal and 0 outside, with no cosine; Cycles multiplies that by
        the lamp's radiance (strength, colour, fall-off, spot cone, its own sampling and shadow ray). With the
        Normal pointing at the lamp and the cone holding its disc (``half_angle``), the colour
        ``C = BTF · [l_z > 0] · 2 (1 − cos a)`` makes the outgoing radiance ``BTF · E / π``, what ``lit`` gives
        by emission for the irradiance E. ``2 (1 − cos a)`` is its Taylor polynomial (``_two_one_minus_cos``): no
        cancellation in float for a cone of a fraction of a degree. Measured against that formula on an unshadowed plane (bpy 5.0.1,
        use_bump_map_correction off): sun 0.99997, point 0.99997 (docs/world-light.md, "Shadows").

        Cycles drops a closure whose mean weight is below ``CLOSURE_WEIGHT_CUTOFF`` (1e-5, ``bsdf_alloc``), and C
        is the BTF times the cone's solid angle / π: a 0.5° cone would drop every BTF value under 0.13. So where C
        would fall below ``LAMP_WEIGHT_MIN`` the cone is widened until it does not (at most a hemisphere): the
        lamp's term stays exact (C / solid angle is unchanged), and what else the wider cone lets in (another
        lamp, the sky) is weighted by that dark BTF value."""
        scale = t.math("MULTIPLY", on, t.math("GREATER_THAN", lz, 0.0))
        if not self.m["cosine_included"]:
            scale = t.math("MULTIPLY", scale, t.math("MAXIMUM", lz, 0.0))
        v = t.vmath("SCALE", val, scale=scale)
        if minus is not None:
            # what the traced sky's Diffuse receives from this lamp already (``sky_split``)
            v = t.vmath("MAXIMUM", t.vmath("SUBTRACT", v, minus), (0.0, 0.0, 0.0))
        vbar = t.vmath("DOT_PRODUCT", v, (1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0))
        # 4 sin²(a/2) ≥ W / v̄ (Blender's Divide gives 0 for v̄ = 0 and Sqrt 0 below 0: no cone widening, C = 0)
        need = t.math("MULTIPLY", t.math("ARCSINE", t.math("MINIMUM", t.math("SQRT", t.math(
            "DIVIDE", LAMP_WEIGHT_MIN / 4.0, vbar)), 1.0)), 2.0)
        a = t.math("MINIMUM", t.math("MAXIMUM", half_angle, need), math.pi / 2)
        toon = t.node("ShaderNodeBsdfToon", component="DIFFUSE")
        toon.inputs["Smooth"].default_value = 0.0
        t.link(t.vmath("SCALE", v, scale=_two_one_minus_cos(t, a)), toon.inputs["Color"])
        t.link(t.math("MULTIPLY", a, 2.0 / math.pi), toon.inputs["Size"])
        # through a node: a BSDF's Normal fed straight by a group input (the sun-only slot's zaxis) is unlinked once
        # Cycles inlines the group, and an unlinked Normal is the shading normal, not the socket's value
        t.link(t.vmath("NORMALIZE", ldir), toon.inputs["Normal"])
        return toon.outputs[0]

    def world_sun_bsdf(self, t, gin, k, val, lz, minus=None):
        """World sun k as a Diffuse Toon BSDF (Cycles' Shadowed output), the world-sun twin of ``lamp_bsdf``.

        Cycles lights a toon from the world too (its importance map, with shadow rays and MIS), so a toon
        pointed at ``W{k}_dir`` with half-angle ``a`` = ``W{k}_cone`` collects ``Q_k^vis / (2π (1 − cos a))`` ⊙ its
        colour, ``Q_k^vis`` the world's ``∫ L dω`` inside the cone that the scene leaves visible. Colour
        ``C = BTF · [l_z > 0] · 2 (1 − cos a) ⊙ P_k / Q_k`` (``W{k}_gain`` = P_k / Q_k, Q_k of the whole map in the
        cone, ``worldlight.sun_cones``) makes it, unoccluded, exactly the emission term ``BTF · P_k / π``;
        occluded, that term × the cone's visible share of its radiance.

        Where C would fall under Cycles' closure weight cutoff the cone is widened as a lamp's is; the wider
        cone lets in about ``ring · 2π (cos a_k − cos a)`` more (``W{k}_ring`` = that mean radiance / Q_k), so
        the gain is divided by ``1 + W{k}_ring · π (2 (1 − cos a) − 2 (1 − cos a_k))``."""
        scale = t.math("GREATER_THAN", lz, 0.0)
        if not self.m["cosine_included"]:
            scale = t.math("MULTIPLY", scale, t.math("MAXIMUM", lz, 0.0))
        vs = t.vmath("SCALE", val, scale=scale)
        if minus is not None:
            vs = t.vmath("MAXIMUM", t.vmath("SUBTRACT", vs, minus), (0.0, 0.0, 0.0))
        vg = t.vmath("MULTIPLY", vs, gin.outputs[f"W{k}_gain"])
        vbar = t.vmath("DOT_PRODUCT", vg, (1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0))
        need = t.math("MULTIPLY", t.math("ARCSINE", t.math("MINIMUM", t.math("SQRT", t.math(
            "DIVIDE", LAMP_WEIGHT_MIN / 4.0, vbar)), 1.0)), 2.0)
        a0 = gin.outputs[f"W{k}_cone"]
        a = t.math("MINIMUM", t.math("MAXIMUM", a0, need), math.pi / 2)
        ta = _two_one_minus_cos(t, a)
        spill = t.vmath("ADD", t.vmath("SCALE", gin.outputs[f"W{k}_ring"], scale=t.math(
            "MULTIPLY", t.math("SUBTRACT", ta, _two_one_minus_cos(t, a0)), math.pi)), (1.0, 1.0, 1.0))
        col = t.vmath("DIVIDE", t.vmath("SCALE", vg, scale=ta), spill)
        toon = t.node("ShaderNodeBsdfToon", component="DIFFUSE")
        toon.inputs["Smooth"].default_value = 0.0
        t.link(col, toon.inputs["Color"])
        t.link(t.math("MULTIPLY", a, 2.0 / math.pi), toon.inputs["Size"])
        t.link(t.vmath("NORMALIZE", gin.outputs[f"W{k}_dir"]), toon.inputs["Normal"])
        return toon.outputs[0]

    def world_transfer(self, t, gin, frame, corners, parts):
        """The world's SH remainder by radiance transfer, unoccluded: ``max((1/π) Σ_t rgb_t ⊙ c_t^local, 0)``
        (vector socket; the caller occludes it). ``rgb_t``: the transfer block (coefficient t as its one "light", the 3 view
        weights); ``c_0`` = input SH0; band 1: ``c_t^local = (axis_t · SH1_r, axis_t · SH1_g, axis_t · SH1_b)``
        with axis = x, y, N (the band-1 coefficients rotate into the local frame as vectors)."""
        N, x, y, Pos, iv, wv = frame
        tblock, T, fix, stochastic = parts
        if stochastic:
            # one of the 3 nearest views per sample, view a with probability w_a (a white noise of the shading
            # position, which moves with each sample's jitter): the expectation is the 3-view blend exactly (the
            # transfer is linear in the view's factors), at a third of the fetches
            noise = t.node("ShaderNodeTexWhiteNoise", noise_dimensions="3D")
            t.link(t.vmath("ADD", Pos, (0.37, 0.71, 0.13)), noise.inputs["Vector"])
            r = t.separate(noise.outputs["Color"])[2]
            s0 = t.math("LESS_THAN", r, wv[0])
            s01 = t.math("LESS_THAN", r, t.math("ADD", wv[0], wv[1]))
            s1 = t.math("SUBTRACT", s01, s0)
            s2 = t.math("SUBTRACT", 1.0, s01)
            ivs = t.math("ADD", t.math("ADD", t.math("MULTIPLY", s0, iv[0]), t.math("MULTIPLY", s1, iv[1])),
                         t.math("MULTIPLY", s2, iv[2]))
            iv_in, w = {"iv0": ivs}, {"w0": 1.0}
        else:
            iv_in, w = {f"iv{a}": iv[a] for a in range(3)}, {f"w{3 * a}": wv[a] for a in range(3)}
        total = None
        band2 = {}
        if T > 4:
            # band 2 is ωᵀ S ω per colour (inputs SH2_{c}{row}: S's rows, world); its local coefficients are the
            # entries of F S Fᵀ: S_xx = x·Sx, S_yy = y·Sy, S_xy = x·Sy, S_xz = x·SN, S_yz = y·SN
            for ch in "rgb":
                t.section("world transfer")
                rows = [gin.outputs[f"SH2_{ch}{r}"] for r in range(3)]
                Sx, Sy, SN = (t.combine(*(t.vmath("DOT_PRODUCT", row, a) for row in rows)) for a in (x, y, N))
                band2[ch] = [t.vmath("DOT_PRODUCT", x, Sx), t.vmath("DOT_PRODUCT", y, Sy), t.vmath("DOT_PRODUCT", x, Sy),
                             t.vmath("DOT_PRODUCT", x, SN), t.vmath("DOT_PRODUCT", y, SN)]
        band3 = {}
        if T > 9:
            # band 3 is Σ T_abc ω_a ω_b ω_c per colour (inputs SH3_{c}{r}{s} = T[r, s, :], world); its local
            # coefficients T(a, b, c) for frame axes a, b, c are bᵀ A_a c with A_a[r][s] = T[r, s, :] · a
            # (worldlight.BAND3_ENTRIES: xxx, yyy, xxy, xyy, xxN, yyN, xyN)
            for ch in "rgb":
                t.section("world transfer")

                def A_times(a, c):
                    return t.combine(*(t.vmath("DOT_PRODUCT", t.combine(*(t.vmath(
                        "DOT_PRODUCT", gin.outputs[f"SH3_{ch}{r}{s}"], a) for s in range(3))), c) for r in range(3)))
                Axx, Axy, Ayy = A_times(x, x), A_times(x, y), A_times(y, y)
                band3[ch] = [t.vmath("DOT_PRODUCT", x, Axx), t.vmath("DOT_PRODUCT", y, Ayy), t.vmath("DOT_PRODUCT", y, Axx),
                             t.vmath("DOT_PRODUCT", y, Axy), t.vmath("DOT_PRODUCT", N, Axx), t.vmath("DOT_PRODUCT", N, Ayy),
                             t.vmath("DOT_PRODUCT", N, Axy)]
        for tt in range(T):
            t.section("world transfer")
            val = None
            for wc, ins in corners:
                n = _instance(t, tblock, dep=t.dep, **iv_in, il0=float(tt), **w, **ins)
                t.dep = n.outputs["dep"]
                vc = n.outputs["rgb"] if wc is None else t.vmath("SCALE", n.outputs["rgb"], scale=wc)
                val = vc if val is None else t.vmath("ADD", val, vc)
            if fix is not None and any(fix[tt]):
                val = t.vmath("ADD", val, tuple(fix[tt]))
            if tt == 0:
                c = gin.outputs["SH0"]
            elif tt < 4:
                axis = (x, y, N)[tt - 1]
                c = t.combine(*(t.vmath("DOT_PRODUCT", axis, gin.outputs[f"SH1_{ch}"]) for ch in "rgb"))
            elif tt < 9:
                c = t.combine(*(band2[ch][tt - 4] for ch in "rgb"))
            else:
                c = t.combine(*(band3[ch][tt - 9] for ch in "rgb"))
            term = t.vmath("MULTIPLY", val, c)
            total = term if total is None else t.vmath("ADD", total, term)
        # clamped at 0 per colour: a sharp horizon rings in the SH remainder (negative radiance below it), and the
        # response of a normal facing down went negative in blue (the red-brown crescent under the sphere)
        return t.vmath("MAXIMUM", t.vmath("SCALE", total, scale=1.0 / math.pi), (0.0, 0.0, 0.0))

    def sh_irradiance_rgb(self, t, gin, n, order, prefix=None, radiance=False):
        """The SH remainder's irradiance on a surface of normal ``n``, per colour (vector socket):
        ``π c00 Y00 + 2π/3 Y1 (n · c1) + π/4 nᵀ S n`` (``world_irradiance``'s bands, not averaged over colour).
        ``prefix`` "Sky E": from the order-2 inputs ``Sky E0``, ``Sky E1_c``, ``Sky E2_cr`` (``irr_sh``) instead of
        the transfer's SH inputs. ``radiance``: the radiance towards ``n`` instead (the bands without the cosine
        lobe's factors π, 2π/3, π/4)."""
        n0, n1, n2 = ("SH0", "SH1_", "SH2_") if prefix is None else (f"{prefix}0", f"{prefix}1_", f"{prefix}2_")
        a0, a1, a2 = (1.0, 1.0, 1.0) if radiance else (math.pi, 2 * math.pi / 3, math.pi / 4)
        e = t.vmath("SCALE", gin.outputs[n0], scale=a0 * 0.28209479177387814)
        if order >= 1:
            e = t.vmath("ADD", e, t.vmath("SCALE", t.combine(
                *(t.vmath("DOT_PRODUCT", n, gin.outputs[f"{n1}{ch}"]) for ch in "rgb")), scale=a1 * 0.4886025119029199))
        if order >= 2:
            q = []
            for ch in "rgb":
                Sn = t.combine(*(t.vmath("DOT_PRODUCT", gin.outputs[f"{n2}{ch}{r}"], n) for r in range(3)))
                q.append(t.vmath("DOT_PRODUCT", n, Sn))
            e = t.vmath("ADD", e, t.vmath("SCALE", t.combine(*q), scale=a2))
        return e

    def sky_diffuse(self, t, gin, N, sky, order, direct=None):
        """(Diffuse BSDF socket, its colour C): the SH part with a traced, world-weighted visibility (Cycles'
        Shadowed output, ``SKY_VISIBILITY`` "traced"). Cycles lights a Diffuse BSDF of colour C from the world by
        its importance map with shadow rays: ``C/π · E_vis(n)``. With ``C = π · sky / E_SH(n)`` (E_SH the
        remainder's unoccluded irradiance from its order-2 SH, ``sh_irradiance_rgb``) it returns ``sky``
        unoccluded and ``sky · E_vis / E_SH`` occluded: the visible share of the sky's irradiance, not of the
        hemisphere's solid angle as the AO node gives. The Diffuse also sees the world's suns and the lamps, which
        their toons already light, and Cycles cannot take them out again (it clamps a closure's weight at 0,
        ``bsdf_alloc``: a toon of negative colour renders 0): with ``direct`` (their unoccluded irradiance on
        ``n``, per colour) E is ``E_SH + direct``, exact unoccluded, but then the sky's visibility is mixed with
        theirs. E_SH is floored at ``SKY_E_FLOOR`` × the mean irradiance ``π c00 Y00``: the SH rings negative below
        a sharp horizon and C would blow up there."""
        e = self.sky_irradiance(t, gin, N)
        if direct is not None:
            e = t.vmath("ADD", e, direct)
        col = t.vmath("DIVIDE", t.vmath("SCALE", sky, scale=math.pi), e)
        return _diffuse(t, col, N), col

    def sky_irradiance(self, t, gin, N):
        """E_SH: the SH remainder's unoccluded irradiance on N per colour from its order-2 inputs ``Sky E*``
        (``sh_irradiance_rgb``), floored at ``SKY_E_FLOOR`` × the mean irradiance ``π c00 Y00`` (the SH rings
        negative below a sharp horizon, and what is divided by it would blow up there)."""
        return self.sky_floored(t, gin, self.sh_irradiance_rgb(t, gin, N, 2, prefix="Sky E"))

    def sky_floored(self, t, gin, e):
        """``e`` floored at ``SKY_E_FLOOR`` × the SH remainder's mean irradiance ``π c00 Y00`` (and at 1e-12)."""
        floor = t.vmath("SCALE", gin.outputs["Sky E0"], scale=math.pi * 0.28209479177387814 * SKY_E_FLOOR)
        return t.vmath("MAXIMUM", e, t.vmath("MAXIMUM", floor, (1e-12, 1e-12, 1e-12)))

    def cut_sky_irradiance(self, t, gin, N, B):
        """What a Diffuse on the bent normal B receives of the SH remainder, unoccluded (vector socket): Cycles
        lights a closure only from above the surface, so ``E_SH(B)`` less the lune above B's horizon and below N's.
        That lune holds ``π (1 − B·N) / 2`` of a cosine lobe about B; its radiance is read at its middle, N's
        horizon towards B (the SH is smooth there; clamped at 0: it rings under a sharp horizon). Floored as
        ``sky_irradiance``."""
        Nn = t.vmath("NORMALIZE", N)
        cb = t.vmath("DOT_PRODUCT", B, Nn)
        hd = t.vmath("NORMALIZE", t.vmath("SUBTRACT", B, t.vmath("SCALE", Nn, scale=cb)))
        lune = t.math("MULTIPLY", t.math("SUBTRACT", 1.0, cb), math.pi / 2)
        radiance = self.sh_irradiance_rgb(t, gin, hd, 2, prefix="Sky E", radiance=True)
        loss = t.vmath("SCALE", t.vmath("MAXIMUM", radiance, (0.0, 0.0, 0.0)), scale=lune)
        return self.sky_floored(t, gin, t.vmath("SUBTRACT", self.sh_irradiance_rgb(t, gin, B, 2, prefix="Sky E"), loss))

    def response_per_cos(self, t, val, lz, on, cd=None):
        """``v / cos`` (vector socket): a light's response per unit of the irradiance a Diffuse facing N would take
        from it (``v`` as the toons weight it, cos = the light's local z), and 1e6 where the light is off or below
        N's horizon (it bounds nothing there). ``cd``: the Diffuse's cosine of the light when its normal is not N
        (the bent normal's, ``SKY_DIFFUSE_NORMAL``)."""
        cd = lz if cd is None else cd
        lit = t.math("MULTIPLY", t.math("MULTIPLY", on, t.math("GREATER_THAN", lz, 1e-4)),
                     t.math("GREATER_THAN", cd, 1e-4))
        v = val if self.m["cosine_included"] else t.vmath("SCALE", val, scale=t.math("MAXIMUM", lz, 0.0))
        r = t.vmath("SCALE", v, scale=t.math("DIVIDE", 1.0, t.math("MAXIMUM", cd, 1e-4)))
        return t.vmath("ADD", t.vmath("SCALE", r, scale=lit), t.vmath("SCALE", (1e6, 1e6, 1e6),
                                                                          scale=t.math("SUBTRACT", 1.0, lit)))

    def sky_split(self, t, gin, N, sky, order, bounds, B=None):
        """(Diffuse BSDF, its colour C', the rest of the SH response): the SH part with a traced, world-weighted
        visibility (Cycles' Shadowed output, ``SKY_VISIBILITY`` "split").

        Cycles lights a Diffuse BSDF of colour C from the world by its importance map, with shadow rays:
        ``C/π · E_vis(n)``. With ``C = π · sky / E_SH(n)`` (E_SH the remainder's unoccluded irradiance from the same
        SH data, ``sh_irradiance_rgb``) it returns ``sky`` unoccluded and ``sky · E_vis / E_SH`` occluded: the
        visible share of the sky's irradiance, not of the hemisphere's solid angle (the AO node's). The Diffuse
        also receives every lamp and world sun, ``C/π · cos · E · V`` each, which their toons light already, and
        Cycles cannot subtract it with a toon of negative colour (it clamps a closure's weight at 0,
        ``bsdf_alloc``; measured: 0). So each toon's colour is lowered by exactly that (``minus`` of
        ``lamp_bsdf`` / ``world_sun_bsdf``: ``v − C' cos``), which needs ``C' cos ≤ v``: the Diffuse takes
        ``C' = min(C, v_k / cos_k)`` over the lights (``bounds``, ``response_per_cos``), and the rest of the
        response, ``sky − C' E_SH / π``, stays AO-occluded emission. For a Lambertian BTF ``v_k / cos_k`` = C:
        all of it traced. E_SH is floored at ``SKY_E_FLOOR`` × the mean irradiance ``π c00 Y00``: the SH rings
        negative below a sharp horizon and C would blow up there."""
        if B is None:
            e = self.sky_irradiance(t, gin, N)
        else:
            e = self.cut_sky_irradiance(t, gin, N, B)
        col = t.vmath("DIVIDE", t.vmath("SCALE", sky, scale=math.pi), e)
        col = t.vmath("MINIMUM", col, (SKY_C_MAX, SKY_C_MAX, SKY_C_MAX))
        for b in bounds:
            col = t.vmath("MINIMUM", col, b)
        if bounds:
            # a factored BTF can reconstruct a light's value below 0 in a colour (an FMF-8 of the leather did, in
            # blue): a negative bound made C' negative, and the toons, lowered by C'·cos, were raised by it instead
            # (fireflies 400× the pixel's value)
            col = t.vmath("MAXIMUM", col, (0.0, 0.0, 0.0))
        rest = t.vmath("MAXIMUM", t.vmath("SUBTRACT", sky, t.vmath("SCALE", t.vmath("MULTIPLY", col, e),
                                                                     scale=1.0 / math.pi)), (0.0, 0.0, 0.0))
        return _diffuse(t, col, N if B is None else B), col, rest

    def world_ao(self, t, gin, N, bent=False):
        """The world's occlusion factor ``1 − f + f·AO`` (f = the "World AO" input, 0 turns it off): one Ambient
        Occlusion node per group and kind (Cycles: ``WORLD_AO_SAMPLES`` traced rays; EEVEE: its horizon scan).

        ``bent`` (the BTF's own response to the world, with ``WORLD_AO_NORMAL`` "bent"): the AO about the BTF's
        bent normal B (``bent_normal``) instead of N, over ``(1 + B·N) / 2`` and at most 1 — the share of a cosine
        lobe about B above N's horizon, which a closed object's own surface occludes (a floor's open underside
        does not: there it is 1 by the clamp). Without ``bent`` (a white Diffuse's light: EEVEE's lamp-visibility
        estimates) the AO about N.

        The clamp makes the quotient read low where nothing occludes: a 4-ray estimate over the share, clamped at 1
        per sample (0.965 instead of 1 on a lone sphere; docs/world-light.md, "What is left of the occlusion")."""
        key = "_world_occ_bent" if bent and WORLD_AO_NORMAL == "bent" and getattr(t, "_bent_frame", None) else \
            "_world_occ"
        if getattr(t, key, None) is None:
            ao = t.node("ShaderNodeAmbientOcclusion", samples=WORLD_AO_SAMPLES, only_local=False, inside=False)
            t.link(gin.outputs["AO Distance"], ao.inputs["Distance"])
            vis = ao.outputs["AO"]
            if key == "_world_occ_bent":
                B = self.bent(t)
                t.link(B, ao.inputs["Normal"])
                share = t.math("MULTIPLY", t.math("ADD", 1.0, t.vmath("DOT_PRODUCT", B, t.vmath("NORMALIZE", N))), 0.5)
                vis = t.math("MINIMUM", t.math("DIVIDE", vis, t.math("MAXIMUM", share, 0.5)), 1.0)
            else:
                t.link(N, ao.inputs["Normal"])
            f = gin.outputs["World AO"]
            setattr(t, key, t.math("ADD", t.math("SUBTRACT", 1.0, f), t.math("MULTIPLY", f, vis)))
        return getattr(t, key)

    def bent(self, t):
        """``bent_normal`` of the shading frame, built once per tree."""
        if getattr(t, "_bent_B", None) is None:
            t._bent_B = self.bent_normal(t, t._bent_frame)
        return t._bent_B

    def bent_normal(self, t, frame):
        """B (vector socket, world space, unit): the BTF's bent normals of the 3 nearest measured views
        (``worldlight.bent_normals``: a packed NV × 1 float image, ``bent_image``) in the shading frame
        ``x, y, N``, blended by the views' weights."""
        N, x, y, Pos, iv, wv = frame
        img = bent_image(self.lf)
        nv = float(img.size[0])
        acc = None
        for a in range(3):
            u = t.math("DIVIDE", t.math("ADD", iv[a], 0.5), nv)
            bx, by, bz, _ = t.fetch(img, u, 0.5, need=3)
            va = t.vmath("ADD", t.vmath("ADD", t.vmath("SCALE", x, scale=bx), t.vmath("SCALE", y, scale=by)),
                         t.vmath("SCALE", N, scale=bz))
            va = t.vmath("SCALE", va, scale=wv[a])
            acc = va if acc is None else t.vmath("ADD", acc, va)
        return t.vmath("NORMALIZE", acc)

    def shade(self, t, gin, block, frame, corners, max_lights, light_kinds, world=None, bsdfs=True):
        """(Emission, Shadowed, EEVEE Shadowed) shader sockets; with ``bsdfs`` False the Emission one three times.

        Emission: Σ over the light slots of the BTF at ``corners`` (``corners``), plus with ``world`` ({"suns": K,
        "parts": transfer parts or None}) the world's K suns (inputs ``W{k}_dir``, ``W{k}_color``: the lamp-slot
        body, a sun's irradiance) and its SH remainder (``world_transfer``), all as one emission: no lamp casts a
        shadow (EEVEE's output). Shadowed (Cycles' output with ``build_realtime_material(…, lamp_shadows=True)``):
        each lamp slot as its ``lamp_bsdf`` and each world sun with a cone as its ``world_sun_bsdf``, whose shadows
        Cycles traces, and the SH part as emission. EEVEE Shadowed (EEVEE's output with ``lamp_shadows``): the
        Emission one with each lamp's term × its visibility as EEVEE's own lighting gives it
        (``eevee_visibility``), and with input "EEVEE Sun Shadow" 1 the world suns' terms × their joint one."""
        N, x, y, Pos, iv, wv = frame
        t.section("shade")
        t._bent_frame = frame if world else None
        t._bent_B = None
        lamps, world_total, toons, slots = None, None, [], []
        # the world without its toon-lit suns (the Shadowed output's emission part), and those suns' toons
        sun_rest, sun_toons, sky, world_suns = None, [], None, []
        # the lamps' and world suns' unoccluded irradiance on N (per colour, mean), which the traced sky's Diffuse
        # sees too (``sky_diffuse``)
        direct, sky_bsdf, sun_rest_bsdf = [], None, None
        # every light's unoccluded response (lamps, world suns, SH part): the "diffuse-all" Diffuse's numerator
        unocc = None
        # "split": the SH part's traced Diffuse, below which every lamp and world sun toon is lowered (``sky_split``)
        split = bool(bsdfs and world and world.get("parts") is not None and SKY_VISIBILITY == "split")
        deferred, bounds = [], []
        # the split's Diffuse on the BTF's bent normal (``SKY_DIFFUSE_NORMAL``): each light's cosine as it sees it
        Bd = self.bent(t) if split and SKY_DIFFUSE_NORMAL == "bent" else None

        def cos_d(ldir, lz):
            if Bd is None:
                return t.math("MAXIMUM", lz, 0.0)
            return t.math("MULTIPLY", t.math("MAXIMUM", t.vmath("DOT_PRODUCT", Bd, t.vmath("NORMALIZE", ldir)), 0.0),
                          t.math("GREATER_THAN", lz, 0.0))

        def plus(a, b):
            return b if a is None else t.vmath("ADD", a, b)

        def emission(total):
            em = t.node("ShaderNodeEmission")
            if total is not None:
                t.link(total, em.inputs["Color"])
            else:
                em.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
            em.inputs["Strength"].default_value = 1.0
            return em.outputs[0]

        def sun_mix(has, em_k, bsdf):
            mix = t.node("ShaderNodeMixShader")
            t.link(has, mix.inputs["Fac"])
            t.link(em_k, mix.inputs[1])
            t.link(bsdf, mix.inputs[2])
            return mix.outputs[0]

        slot = None
        for i in range(int(max_lights) if light_kinds is None or light_kinds else 0):
            t.section("lamp")
            if slot is None:
                slot, corner_in = self.lamp_slot_group(block, corners, light_kinds)
            n = _instance(t, slot, dep=t.dep, N=N, x=x, y=y, Pos=Pos, **{f"iv{a}": iv[a] for a in range(3)},
                          **{f"wv{a}": wv[a] for a in range(3)}, **corner_in,
                          **{f: gin.outputs[socket_name(i, f)] for f in LAMP_SLOT_FIELDS})
            val, lz, on, ldir, term = (n.outputs[k] for k in ("val", "lz", "on", "ldir", "term"))
            # the chain goes on from the slot's last fetch only where the slot is on: an unused slot's kind is a
            # constant 0, Cycles folds ``dep + on · (slot dep − dep)`` to ``dep``, and the slot's fetches, which
            # nothing else then needs, are left out of the shader (measured: a world-lit group with 4 empty slots
            # cost 1.6× the one with none, docs/world-light.md "Measured: cost")
            before = 0.0 if t.dep is None else t.dep
            t.dep = t.math("ADD", before, t.math("MULTIPLY", on, t.math("SUBTRACT", n.outputs["dep"], before)))
            lamps = plus(lamps, term)
            unocc = plus(unocc, term)
            if bsdfs:
                half = n.outputs["half"]
                if split:
                    # built once the Diffuse's colour is known (``sky_split``)
                    deferred.append(("lamp", len(toons), (val, lz, on, ldir, half)))
                    bounds.append(n.outputs["bound"] if Bd is None else
                                  self.response_per_cos(t, val, lz, on, cos_d(ldir, lz)))
                    toons.append(None)
                else:
                    toons.append(self.lamp_bsdf(t, val, lz, on, ldir, half))
                direct.append((n.outputs["direct"], n.outputs["direct mean"]))
                slots.append((term, ldir, n.outputs["e"]))
        if world:
            sun_occ = None
            if int(world["suns"]):
                # "Sun AO" 1: the suns stand for the whole world (a non-linear colour model has no transfer), so
                # they are occluded like it; 0 (the default): a sun of the world's excess, unshadowed like a lamp
                s_ = gin.outputs["Sun AO"]
                sun_occ = t.math("ADD", t.math("SUBTRACT", 1.0, s_), t.math("MULTIPLY", s_, self.world_ao(t, gin, N,
                                                                                                      bent=True)))
            for k in range(int(world["suns"])):
                t.section("world sun")
                val, lz = self.light_value(t, block, frame, corners, gin.outputs[f"W{k}_dir"])
                t.section("world sun")      # a sun's fetches and its terms are ~150 nodes each
                term = self.lit(t, val, lz, sun_occ, gin.outputs[f"W{k}_color"])
                world_total = plus(world_total, term)
                unocc = plus(unocc, self.lit(t, val, lz, 1.0, gin.outputs[f"W{k}_color"]))
                if bsdfs:
                    # a sun with a shadow cone (W{k}_cone > 0) is its toon in the Shadowed output, one without (suns
                    # standing for the whole world, AO-occluded) stays emission there: a Mix Shader, whose branch a
                    # factor of exactly 0 or 1 leaves out SVM skips, and which keeps the sun's BTF value on the SVM
                    # stack only while this one closure is compiled
                    has = t.math("GREATER_THAN", gin.outputs[f"W{k}_cone"], 0.0)
                    em_k = emission(term)
                    if split:
                        # the Mix is built with its toon (``sun_mix``), after ``sky_split``: a node is linked
                        # into only while its section is open (``_Tree.section``)
                        deferred.append(("sun", len(sun_toons), (k, val, lz, has, em_k)))
                        bounds.append(self.response_per_cos(t, val, lz, has, None if Bd is None else
                                                            cos_d(gin.outputs[f"W{k}_dir"], lz)))
                        sun_toons.append(None)
                    else:
                        sun_toons.append(sun_mix(has, em_k, self.world_sun_bsdf(t, gin, k, val, lz)))
                    e_k = t.vmath("DOT_PRODUCT", gin.outputs[f"W{k}_color"], (1 / 3, 1 / 3, 1 / 3))
                    world_suns.append((term, gin.outputs[f"W{k}_dir"], e_k, has))
                    cos_n = t.math("MAXIMUM", t.vmath("DOT_PRODUCT", N, t.vmath("NORMALIZE", gin.outputs[f"W{k}_dir"])),
                                   0.0)
                    direct.append((t.vmath("SCALE", gin.outputs[f"W{k}_color"], scale=cos_n),
                                   t.math("MULTIPLY", e_k, cos_n)))
            if world.get("parts") is not None:
                sky_raw = self.world_transfer(t, gin, frame, corners, world["parts"])
                sky = t.vmath("SCALE", sky_raw, scale=self.world_ao(t, gin, N, bent=True))
                world_total = plus(world_total, sky)
                if split:
                    t.section("sky")
                    sky_bsdf, cprime, rest = self.sky_split(t, gin, N, sky_raw, world["order"], bounds, Bd)
                    for kind, where, args in deferred:
                        t.section("toon")
                        if kind == "lamp":
                            val, lz, on, ldir, half = args
                            minus = t.vmath("SCALE", cprime, scale=t.math("MULTIPLY", on, cos_d(ldir, lz)))
                            toons[where] = self.lamp_bsdf(t, val, lz, on, ldir, half, minus)
                        else:
                            k, val, lz, has, em_k = args
                            minus = t.vmath("SCALE", cprime, scale=cos_d(gin.outputs[f"W{k}_dir"], lz))
                            sun_toons[where] = sun_mix(has, em_k, self.world_sun_bsdf(t, gin, k, val, lz, minus))
                    # the rest of the response, AO-occluded; a factor of exactly 0 (none left but float rounding)
                    # skips it and its AO rays
                    mix = t.node("ShaderNodeMixShader")
                    t.link(t.math("GREATER_THAN", t.vmath("DOT_PRODUCT", rest, (1.0, 1.0, 1.0)), t.vmath(
                        "DOT_PRODUCT", sky_raw, (1e-4, 1e-4, 1e-4))), mix.inputs["Fac"])
                    t.link(emission(t.vmath("SCALE", rest, scale=self.world_ao(t, gin, N, bent=True))), mix.inputs[2])
                    sun_rest_bsdf = mix.outputs[0]
                elif bsdfs and SKY_VISIBILITY == "diffuse-all":
                    # one Diffuse for every light: C = π · (all responses) / (all irradiance), unoccluded exact,
                    # occluded the response × the visible share of the irradiance Cycles traces; no toons
                    d_rgb = _direct_sums(t, direct)[0]
                    sky_bsdf, _ = self.sky_diffuse(t, gin, N, plus(unocc, sky_raw), world["order"], d_rgb)
                    toons, sun_toons = [], []
                elif bsdfs and SKY_VISIBILITY == "traced":
                    d_rgb, d_mean = _direct_sums(t, direct)
                    if d_rgb is None:
                        sky_bsdf, _ = self.sky_diffuse(t, gin, N, sky_raw, world["order"], d_rgb)
                    else:
                        # "traced": the Diffuse only where no lamp or world sun lights N (it would see them again),
                        # the AO-occluded emission elsewhere; a factor of exactly 0 or 1, so SVM runs one branch
                        mix = t.node("ShaderNodeMixShader")
                        t.link(t.math("GREATER_THAN", d_mean, 0.0), mix.inputs["Fac"])
                        t.link(self.sky_diffuse(t, gin, N, sky_raw, world["order"])[0], mix.inputs[1])
                        t.link(emission(sky), mix.inputs[2])
                        sky_bsdf = mix.outputs[0]
                else:
                    sun_rest = plus(sun_rest, sky)
        if not bsdfs or (not sun_toons and sky_bsdf is None):
            sun_rest = world_total

        em = emission(world_total if lamps is None else plus(world_total, lamps))
        if not toons and not sun_toons and sky_bsdf is None:
            return em, em, em
        # closures in the order of the fetch chain (``_Tree.fetch``: lamps, then world suns, then the SH part):
        # Cycles' SVM compiles an Add Shader's first input with all its dependencies before the second, and a
        # closure late in the chain depends on every earlier fetch, so compiled first it would leave every
        # earlier light's fetched values on the stack until their own closures (out of SVM stack space at 2 suns)
        shadowed = None
        rest = [] if sky_bsdf is not None and sun_rest is None else [emission(sun_rest)]
        for cl in toons + sun_toons + ([] if sky_bsdf is None else [sky_bsdf]) + rest + \
                ([] if sun_rest_bsdf is None else [sun_rest_bsdf]):
            if shadowed is None:
                shadowed = cl
                continue
            add = t.node("ShaderNodeAddShader")
            t.link(shadowed, add.inputs[0])
            t.link(cl, add.inputs[1])
            shadowed = add.outputs[0]
        t.section("eevee")
        if EEVEE_WORLD_SUN_VISIBILITY and world_suns:
            # the world suns × one visibility as EEVEE's lighting gives it: EEVEE turns the world's excess above
            # World › Sun Threshold into one shadowed sun of its own, whose shadow Shader to RGB sees. One for all
            # suns, read facing their power-weighted mean direction and divided by their irradiance there: EEVEE
            # has one sun, and per sun the error of the estimate would be divided by that sun's share alone
            seen = sky
            mean_dir = None
            for _, sdir, e_k, _ in world_suns:
                mean_dir = plus(mean_dir, t.vmath("SCALE", sdir, scale=e_k))
            mean_dir = t.vmath("NORMALIZE", mean_dir)
            e_all = None
            for _, sdir, e_k, _ in world_suns:
                c = t.math("MULTIPLY", e_k, t.math("MAXIMUM", t.vmath("DOT_PRODUCT", mean_dir, sdir), 0.0))
                e_all = c if e_all is None else t.math("ADD", e_all, c)
            v = self.eevee_visibility(t, gin, N, mean_dir, e_all, [(ldir, e) for _, ldir, e in slots],
                                      dict(world, suns=0))
            t.section("eevee")
            for term, sdir, e_k, has in world_suns:
                f = t.math("MULTIPLY", has, gin.outputs["EEVEE Sun Shadow"])
                seen = plus(seen, t.vmath("SCALE", term, scale=t.math(
                    "ADD", t.math("SUBTRACT", 1.0, f), t.math("MULTIPLY", f, v))))
        else:
            seen = world_total
        if EEVEE_SKY_VISIBILITY == "shader-to-rgb" and sky is not None:
            # EEVEE's own occlusion of its world light (its horizon scan on its probe) read back: a white Diffuse on
            # N through Shader to RGB gives E_vis/π; over the SH irradiance, the sky's visibility. Only where no lamp
            # or world sun lights N (their light would be in the reading, and their shadows unknown): AO elsewhere
            got = _eevee_irradiance(t, N)
            e_sh = t.math("MAXIMUM", t.vmath("DOT_PRODUCT", self.sh_irradiance_rgb(t, gin, N, 2, prefix="Sky E"),
                                             (1 / 3, 1 / 3, 1 / 3)), 1e-9)
            v = t.math("DIVIDE", got, e_sh, clamp=True)
            d_mean = _direct_sums(t, direct)[1]
            if d_mean is not None:
                g = t.math("GREATER_THAN", d_mean, 0.0)
                v = t.math("ADD", t.math("MULTIPLY", g, self.world_ao(t, gin, N, bent=True)),
                           t.math("MULTIPLY", t.math("SUBTRACT", 1.0, g), v))
            seen = plus(seen, t.vmath("SUBTRACT", t.vmath("SCALE", sky_raw, scale=v), sky))
        for i, (term, ldir, e) in enumerate(slots):
            t.section("eevee")
            others = [(slots[j][1], slots[j][2]) for j in range(len(slots)) if j != i]
            seen = plus(seen, t.vmath("SCALE", term, scale=self.eevee_visibility(t, gin, N, ldir, e, others, world)))
        return em, shadowed, emission(seen)

    def eevee_visibility(self, t, gin, N, ldir, e, others, world):
        """EEVEE's visibility of one lamp (float socket in [0, 1]): a white Diffuse BSDF whose normal points at the
        lamp, read back by Shader to RGB (EEVEE only: Cycles has no Shader to RGB), receives ``(E·V + W + O) / π``
        — the lamp's irradiance ``e`` × its shadow-map visibility V, the world's diffuse light W on that normal and
        the other lamps' O. W is estimated from the group's world inputs (SH remainder × the world's AO factor, plus
        the world's suns), O as the other lamps unshadowed: ``V ≈ clamp((π·D − W − O) / e, 0, 1)``. Exact for one
        lamp and no world; otherwise the error of those estimates over e (measured in docs/world-light.md)."""
        got = _eevee_irradiance(t, ldir)
        for odir, oe in others:
            got = t.math("SUBTRACT", got, t.math("MULTIPLY", oe, t.math("MAXIMUM", t.vmath("DOT_PRODUCT", ldir, odir), 0.0)))
        if world:
            got = t.math("SUBTRACT", got, self.world_irradiance(t, gin, N, ldir, world))
        return t.math("DIVIDE", got, e, clamp=True)

    def world_irradiance(self, t, gin, N, n, world):
        """The mean (over colour) irradiance the group's world inputs give a surface of normal ``n`` (float socket):
        the SH remainder ``π c00 Y00 + 2π/3 K1 (n · c1) + π/4 nᵀ S n`` (``envmap.sh_irradiance``'s cosine bands; the
        inputs as ``world_light.set_inputs`` writes them) × the world's AO factor at ``N``, plus ``Σ_k P_k max(n·d_k, 0)``
        over the world's suns."""
        third = (1 / 3, 1 / 3, 1 / 3)
        total = None

        def plus(a, b):
            return b if a is None else t.math("ADD", a, b)

        order = world.get("order")
        if order is not None:
            sh = t.math("MULTIPLY", t.vmath("DOT_PRODUCT", gin.outputs["SH0"], third), math.pi * 0.28209479177387814)
            if order >= 1:
                k1 = 2 * math.pi / 3 * 0.4886025119029199 / 3
                for ch in "rgb":
                    sh = t.math("MULTIPLY_ADD", t.vmath("DOT_PRODUCT", n, gin.outputs[f"SH1_{ch}"]), k1, sh)
            if order >= 2:
                for ch in "rgb":
                    Sn = t.combine(*(t.vmath("DOT_PRODUCT", gin.outputs[f"SH2_{ch}{r}"], n) for r in range(3)))
                    sh = t.math("MULTIPLY_ADD", t.vmath("DOT_PRODUCT", n, Sn), math.pi / 4 / 3, sh)
            total = t.math("MULTIPLY", sh, self.world_ao(t, gin, N))
        for k in range(int(world["suns"])):
            pk = t.vmath("DOT_PRODUCT", gin.outputs[f"W{k}_color"], third)
            total = plus(total, t.math("MULTIPLY", pk, t.math("MAXIMUM", t.vmath("DOT_PRODUCT", n, gin.outputs[f"W{k}_dir"]), 0.0)))
        return 0.0 if total is None else total

    def world_parts(self, order, views="blend"):
        """(transfer block group, T, offset fixes or None, stochastic) for the SH remainder of ``order`` (0–3): the
        radiance-transfer texture (``worldlight.transfer_atlas``) as a packed float image of this folder, and
        a copy of this builder reading it in place of the angular atlas (T columns per block)."""
        import copy
        from ...btf_addon.render import worldlight
        if not self.linear:
            raise BTFError(f"the world's SH part needs a linear colour model (rgb, linear), not "
                           f"{self.color['model']!r}: the world is lit by suns only", self.dir)
        lf = self.lf
        img = transfer_image(lf, order)
        T = worldlight.TRANSFER_COLUMNS[order]
        tb = copy.copy(self)
        tb.a_img, tb.NL, tb.AW = img, T, float(self.bpr * T)
        tb.name = f"{self.name} · transfer"
        # one view per sample only where a view's G is the group's (shared sets, or clustered ones, which fetch G
        # per view in the block); view sets without clusters blend the 3 views
        stochastic = views == "stochastic" and (self.shared or self.clustered)
        block = tb.block_group(tb.pair_group(), n_lights=1, label="transfer block", n_views=1 if stochastic else 3)
        fix = None
        off = self.color.get("offset") if self.color["model"] == "linear" else None
        if off is not None and any(float(o) != 0 for o in off):
            S = worldlight.transfer_offset_scale(lf.lights, order, not lf.cosine_included)
            fix = [[float(o) * (float(S[tt]) - 1.0) for o in off[:3]] for tt in range(T)]
        return block, T, fix, stochastic

    def build(self, max_lights, light_kinds=None, fast_path=True, slow_group=None, corners="blend", world=None):
        if corners not in REALTIME_CORNERS:
            raise BTFError(f"unknown real-time corner mode {corners!r} ({', '.join(REALTIME_CORNERS)})", self.dir)
        # one corner per sample only where its expectation is the per-corner blend (``chosen_corner``)
        stochastic = bool(corners == "stochastic" and fast_path and self.cov is not None
                          and (self.linear or self.clustered))
        if stochastic:
            slow_group = None
        block = None if slow_group is not None else self.block_group(self.pair_group())
        ng, t = _new_group(self.name)
        # the outputs first: their identifiers (Socket_0, Socket_1) then stay the same when a rebuild with more
        # or fewer inputs swaps the group in, and the material's links to them survive the swap
        ng.interface.new_socket("Emission", in_out="OUTPUT", socket_type="NodeSocketShader")
        ng.interface.new_socket("Shadowed", in_out="OUTPUT", socket_type="NodeSocketShader")
        ng.interface.new_socket("EEVEE Shadowed", in_out="OUTPUT", socket_type="NodeSocketShader")
        for i in range(int(max_lights)):
            for field, kind in (("pos", "NodeSocketVector"), ("zaxis", "NodeSocketVector"),
                                ("color", "NodeSocketColor"), ("kind", "NodeSocketFloat"),
                                ("radius", "NodeSocketFloat")):
                s = ng.interface.new_socket(socket_name(i, field), in_out="INPUT", socket_type=kind)
                if field == "color":
                    s.default_value = (0.0, 0.0, 0.0, 1.0)
        wspec = _world_spec(world)
        if wspec:
            for k in range(wspec["suns"]):
                ng.interface.new_socket(f"W{k}_dir", in_out="INPUT", socket_type="NodeSocketVector")
                s = ng.interface.new_socket(f"W{k}_color", in_out="INPUT", socket_type="NodeSocketColor")
                s.default_value = (0.0, 0.0, 0.0, 1.0)
                # the sun's shadow cone (``world_sun_bsdf``): half-angle (0: no cone, emission), P/Q, ring/Q
                s = ng.interface.new_socket(f"W{k}_cone", in_out="INPUT", socket_type="NodeSocketFloat")
                s.default_value = 0.0
                for field in ("gain", "ring"):
                    s = ng.interface.new_socket(f"W{k}_{field}", in_out="INPUT", socket_type="NodeSocketVector")
                    s.default_value = (0.0, 0.0, 0.0)
            if wspec["suns"]:
                s = ng.interface.new_socket("Sun AO", in_out="INPUT", socket_type="NodeSocketFloat")
                s.default_value = 0.0
                # 1: EEVEE's shadowed output reads the world suns' visibility (world_light.set_inputs: where the
                # suns' share of the light makes that reading reliable, worldlight.EEVEE_SUN_SHARE_MIN)
                s = ng.interface.new_socket("EEVEE Sun Shadow", in_out="INPUT", socket_type="NodeSocketFloat")
                s.default_value = 0.0
            if wspec["order"] is not None:
                s = ng.interface.new_socket("SH0", in_out="INPUT", socket_type="NodeSocketColor")
                s.default_value = (0.0, 0.0, 0.0, 1.0)
                if wspec["order"] >= 1:
                    for ch in "rgb":
                        ng.interface.new_socket(f"SH1_{ch}", in_out="INPUT", socket_type="NodeSocketVector")
                if wspec["order"] >= 2:
                    for ch in "rgb":
                        for r in range(3):
                            ng.interface.new_socket(f"SH2_{ch}{r}", in_out="INPUT", socket_type="NodeSocketVector")
                if wspec["order"] >= 3:
                    for ch in "rgb":
                        for r in range(3):
                            for s_ in range(3):
                                ng.interface.new_socket(f"SH3_{ch}{r}{s_}", in_out="INPUT",
                                                        socket_type="NodeSocketVector")
                # the remainder's order-2 SH for its unoccluded irradiance (``sky_split``, ``WorldLight.irr_sh``)
                s = ng.interface.new_socket("Sky E0", in_out="INPUT", socket_type="NodeSocketColor")
                s.default_value = (0.0, 0.0, 0.0, 1.0)
                for ch in "rgb":
                    ng.interface.new_socket(f"Sky E1_{ch}", in_out="INPUT", socket_type="NodeSocketVector")
                    for r in range(3):
                        ng.interface.new_socket(f"Sky E2_{ch}{r}", in_out="INPUT", socket_type="NodeSocketVector")
            s = ng.interface.new_socket("World AO", in_out="INPUT", socket_type="NodeSocketFloat")
            s.default_value = 1.0
            s = ng.interface.new_socket("AO Distance", in_out="INPUT", socket_type="NodeSocketFloat")
            s.default_value = WORLD_AO_DISTANCE
            wspec = dict(wspec, parts=self.world_parts(wspec["order"], wspec["views"])
                         if wspec["order"] is not None else None)
        gin = t.node("NodeGroupInput")
        gout = t.node("NodeGroupOutput")
        N, x, y, V, Pos = _local_frame(t)
        from .tree import _mapped_uv
        uv = _mapped_uv(t, self.cov is None)        # physical scale (issue 22), not over an ID map's atlas
        grid = None
        if self.cov is not None or self.clustered or not self.shared:
            # bilinear taps with periodic wrap (``factor_images.bilinear_taps``), rows from the top; with a
            # coverage map the taps of its output grid
            GW, GH = (self.TW, self.TH) if self.cov is None else (int(self.cov["width"]), int(self.cov["height"]))
            grid = _grid_taps(t, uv, GW, GH)
        hint = None
        if self.cov is not None:
            # corner 0 (top-left tap) through the map, shared by both branches: its source texel, B (the 2×2
            # block from it is a translated source block) and, with frame rotation, α
            rotate = bool(self.cov.get("frame_rotation")) and self.cov.get("wang") is None
            got = _cover_lookup(t, self.cov, self.cov_img, grid[0], grid[1], self.cov_cells, 4 if rotate else 3)
            src0, hint = got[:2], _level0_hint(t, got[2])
            if rotate:
                x, y = _rotate_frame(t, x, y, N, got[3])
        vx, vy, vz = _to_local(t, V, x, y, N)
        iv, wv = _lookup(t, self.vl[0], self.vl[1], _octa_uv(t, vx, vy, vz, pair=True))
        frame = (N, x, y, Pos, iv, wv)
        if self.cov is None:
            em = self.shade(t, gin, block, frame, self.corners(t, uv, grid, iv, None), max_lights, light_kinds, wspec)
        elif not fast_path:
            em = self.shade(t, gin, block, frame, self.corners(t, uv, grid, iv, self.mapped_taps(t, grid, src0)),
                            max_lights, light_kinds, wspec)
        else:
            # Cycles' SVM skips the nodes only one input of a Mix Shader needs when its factor is exactly 0 or 1
            # (svm.cpp, generate_multi_closure: NODE_JUMP_IF_ONE / _ZERO), so each shading point pays one
            # branch: B = 1 the source position is known from corner 0 alone, B = 0 the 4 mapped corners. Each
            # branch starts its fetch chain from the shared part's, so neither depends on the other's nodes.
            dep0 = t.dep
            if slow_group is not None:
                # the per-corner group (the EEVEE output's) as the B = 0 input: one build of that evaluation
                n = _instance(t, slow_group, **{s_.name: gin.outputs[s_.name] for s_ in slow_group.interface.items_tree
                                               if getattr(s_, "in_out", None) == "INPUT"})
                slow = (n.outputs["Emission"], n.outputs["Shadowed"], n.outputs["EEVEE Shadowed"])
                block = self.block_group(self.pair_group())
            elif stochastic:
                slow = self.shade(t, gin, block, frame, self.chosen_corner(t, grid, iv, Pos), max_lights,
                                  light_kinds, wspec)
            else:
                slow = self.shade(t, gin, block, frame,
                                  self.corners(t, uv, grid, iv, self.mapped_taps(t, grid, src0)), max_lights,
                                  light_kinds, wspec)
            t.dep = dep0
            fast = self.shade(t, gin, block, frame, self.corners(t, uv, grid, iv, src0, fast=True),
                              max_lights, light_kinds, wspec, bsdfs=False)
            # Shadowed: the B = 0 evaluation everywhere (per-corner or one corner, right at every point); the fast
            # branch serves the Emission output only, so the group keeps its one B-hint Mix Shader (a second one
            # for the toons would double the branch code Cycles and the editor carry)
            em = (_branch(t, hint, slow[0], fast[0]), slow[1], slow[2])
        t.link(em[0], gout.inputs["Emission"])
        t.link(em[1], gout.inputs["Shadowed"])
        t.link(em[2], gout.inputs["EEVEE Shadowed"])
        ng["btf_fast_path"] = bool(fast_path and self.cov is not None)
        ng["btf_corners"] = "stochastic" if stochastic else "blend"
        ng["btf_frame_rotation"] = bool(self.cov is not None and self.cov.get("frame_rotation")
                                        and self.cov.get("wang") is None)
        ng["btf_factor_dir"] = self.dir
        if light_kinds is not None:
            ng["btf_light_kinds"] = sorted(light_kinds)
        if wspec:
            ng[WORLD_SPEC_PROP] = {"suns": int(wspec["suns"]), "order": -1 if wspec["order"] is None else int(wspec["order"]),
                                   "views": "stochastic" if wspec.get("parts") and wspec["parts"][3] else "blend"}
        return ng


LIGHT_KINDS = ("point", "sun")
# the group inputs of one lamp slot (``L{i}_<field>``, ``lights.socket_name``) its body reads (``lamp_slot_group``)
LAMP_SLOT_FIELDS = ("pos", "zaxis", "color", "kind", "radius")
# what a light type is lit as (``lights.KIND_CODE``: the slot's kind socket 1 point, 2 sun, 3 spot, 4 area):
# the real-time group lights a spot or an area light as a point light at its position
LIGHT_KIND_OF = {"point": "point", "sun": "sun", "spot": "point", "area": "point"}


def _diffuse(t, color, normal):
    """A Diffuse BSDF of ``color`` (socket or RGBA) on ``normal`` (through a node: see ``lamp_bsdf``)."""
    dif = t.node("ShaderNodeBsdfDiffuse")
    t._in(dif.inputs["Color"], color)
    t.link(t.vmath("NORMALIZE", normal), dif.inputs["Normal"])
    return dif.outputs[0]


def _direct_sums(t, direct):
    """(per-colour vector, mean float) sums of the lights' ``direct`` irradiance pairs on N; (None, None) for none."""
    rgb = mean = None
    for dv, dm in direct:
        rgb = dv if rgb is None else t.vmath("ADD", rgb, dv)
        mean = dm if mean is None else t.math("ADD", mean, dm)
    return rgb, mean


def _eevee_irradiance(t, normal):
    """EEVEE's irradiance (mean of the colour, float socket) on a surface facing ``normal``, every light and
    shadow as EEVEE gives them: π × Shader to RGB of a white Diffuse BSDF with that normal (EEVEE only)."""
    s2r = t.node("ShaderNodeShaderToRGB")
    t.link(_diffuse(t, (1.0, 1.0, 1.0, 1.0), normal), s2r.inputs[0])
    return t.math("MULTIPLY", t.vmath("DOT_PRODUCT", s2r.outputs["Color"], (1 / 3, 1 / 3, 1 / 3)), math.pi)


def realtime_light_kinds(light_kinds):
    """None (every slot may be a sun or a point light) or the frozenset of kinds the group evaluates: a
    subset of ``LIGHT_KINDS`` ("spot" and "area" count as "point", as the group lights them)."""
    if light_kinds is None:
        return None
    if isinstance(light_kinds, str):
        light_kinds = (light_kinds,)
    out = set()
    for k in light_kinds:
        kk = str(k).lower()
        if kk not in LIGHT_KIND_OF:
            raise BTFError(f"unknown light kind {k!r} for the real-time group ({', '.join(sorted(LIGHT_KIND_OF))})")
        out.add(LIGHT_KIND_OF[kk])
    return frozenset(out)


def _light_dir_att(t, gin, i, Pos, light_kinds):
    """(unit direction towards light slot ``i``, its irradiance factor) sockets at position ``Pos``.

    Irradiance facing the light: sun E = S, point E = P/(4π d²) (then radiance = BTF · E / π). With
    ``light_kinds`` one kind only, only that kind's nodes are made: no kind compare, and for suns no
    distance, normalisation or fall-off at all (a plain group input); None or both kinds: the general
    slot, a sun where its kind socket is 2, else a point light."""
    zaxis = gin.outputs[socket_name(i, "zaxis")]
    if light_kinds == frozenset({"sun"}):
        return zaxis, 1.0
    to_pt = t.vmath("SUBTRACT", gin.outputs[socket_name(i, "pos")], Pos)
    d2 = t.math("MAXIMUM", t.vmath("DOT_PRODUCT", to_pt, to_pt), 1e-12)
    if light_kinds == frozenset({"point"}):
        return t.vmath("NORMALIZE", to_pt), t.math("DIVIDE", 1.0, t.math("MULTIPLY", d2, 4.0 * math.pi))
    is_sun = t.math("COMPARE", gin.outputs[socket_name(i, "kind")], 2.0, 0.25)
    ldir = t.vmath("ADD", t.vmath("SCALE", zaxis, scale=is_sun),
                   t.vmath("SCALE", t.vmath("NORMALIZE", to_pt), scale=t.math("SUBTRACT", 1.0, is_sun)))
    att = t.math("ADD", is_sun, t.math("DIVIDE", t.math("SUBTRACT", 1.0, is_sun),
                                       t.math("MULTIPLY", d2, 4.0 * math.pi)))
    return ldir, att


# added to a lamp's own angular radius for the half-angle of its toon cone (``_Realtime.lamp_bsdf``): the cone must
# hold every direction Cycles samples on the lamp, and float32 acos near 1 (Cycles' toon compares angles) errs by
# ~0.02° at a direction the group computes and Cycles computes again; 0.5° covers that with room, and lets in only
# ~2e-4 sr of anything else (the world seen through the cone: ~1e-4 of a sun's light)
LAMP_CONE_MARGIN = math.radians(0.5)
# EEVEE's "EEVEE Shadowed" output: the world's suns × their visibility read back through Shader to RGB (True) or
# unshadowed (False); measured in docs/world-light.md ("World suns in EEVEE")
EEVEE_WORLD_SUN_VISIBILITY = True
# Cycles' "Shadowed" output: how the SH part is occluded. "split" (``_Realtime.sky_split``): a Diffuse BSDF traced
# under the world for the part of the response the lamp and sun toons can give up, the rest by the AO factor;
# "traced": a Diffuse BSDF (``sky_diffuse``) only where no lamp or world sun lights N, else AO; "diffuse-all": one
# Diffuse for every light (no toons); "ao": the scalar AO factor on an emission. Measured in docs/world-light.md
# ("Occlusion of the SH part"): split has the least bias with lamps and world suns, at more noise at 16 spp
SKY_VISIBILITY = "split"
# How the world's AO node occludes the BTF's response to the world: "bent", about the BTF's bent normal (the
# direction of its response-weighted mean light, per measured view: ``worldlight.bent_normals``), so a glossy
# lobe's occlusion follows the mirror direction; "normal", about N (a white Diffuse's). docs/world-light.md,
# "Occlusion about the bent normal".
WORLD_AO_NORMAL = "bent"
# The normal of the split's traced Diffuse (``SKY_VISIBILITY`` "split"): "bent" (the BTF's bent normal, as the AO) or
# "normal" (N).
SKY_DIFFUSE_NORMAL = "bent"
# EEVEE's "EEVEE Shadowed" output: the SH part × the AO node's horizon scan ("ao") or × the visibility read back
# through Shader to RGB of a white Diffuse where no lamp or world sun lights N ("shader-to-rgb"); measured in
# docs/world-light.md
EEVEE_SKY_VISIBILITY = "ao"
# the floor of the unoccluded SH irradiance ``sky_diffuse`` divides by, as a fraction of the world's mean irradiance
SKY_E_FLOOR = 0.05
# the most the split's traced Diffuse reflects (its colour C', a white surface's 1): Cycles lights it by everything
# the group has no estimate for — indirect light off the floor, lamps beyond the slots, emissive meshes — and where
# the unoccluded sky irradiance it divides by is small (a bent normal facing the ground), C = π·sky/E would scale
# that light up (a bright rim under a sphere on a sunlit floor, 4 bounces). What a cap leaves goes to the AO-occluded
# rest of the response.
SKY_C_MAX = 1.0
# the least mean colour a lamp toon is given (3 × Cycles' CLOSURE_WEIGHT_CUTOFF, 1e-5: float32 headroom)
LAMP_WEIGHT_MIN = 3e-5


def _two_one_minus_cos(t, a):
    """``2 (1 − cos a)`` for ``0 ≤ a ≤ π/2`` (float socket) as ``a² (1 − a²/12 (1 − a²/30 (1 − a²/56 (1 − a²/90))))``,
    its Taylor polynomial to a¹⁰: the first term left out, ``2 a¹²/12!``, is ≤ 4.7e-7 of the value at π/2 and
    less below; unlike ``1 − cos a`` in float32 it keeps full precision for small cones (as Cycles'
    ``one_minus_cos`` does)."""
    a2 = t.math("MULTIPLY", a, a)
    p = t.math("MULTIPLY_ADD", a2, -1.0 / 90.0, 1.0)
    for k in (56.0, 30.0, 12.0):
        p = t.math("MULTIPLY_ADD", t.math("MULTIPLY", a2, -1.0 / k), p, 1.0)
    return t.math("MULTIPLY", a2, p)


def _light_half_angle(t, gin, i, Pos, light_kinds):
    """Half-angle (radians) of the cone that holds light slot ``i`` seen from ``Pos``, plus ``LAMP_CONE_MARGIN``.

    The slot's ``radius`` (``lights``): a sun's angular radius (half its angle), else the light's radius in
    metres (a point or spot's soft size, half an area light's diagonal), seen at distance d as asin(r / d)
    (π/2 inside it)."""
    r = gin.outputs[socket_name(i, "radius")]
    if light_kinds == frozenset({"sun"}):
        a = r
    else:
        to_pt = t.vmath("SUBTRACT", gin.outputs[socket_name(i, "pos")], Pos)
        d = t.math("SQRT", t.math("MAXIMUM", t.vmath("DOT_PRODUCT", to_pt, to_pt), 1e-12))
        a = t.math("ARCSINE", t.math("MINIMUM", t.math("DIVIDE", r, d), 1.0))
        if light_kinds != frozenset({"point"}):
            is_sun = t.math("COMPARE", gin.outputs[socket_name(i, "kind")], 2.0, 0.25)
            a = t.math("ADD", t.math("MULTIPLY", is_sun, r), t.math("MULTIPLY", t.math("SUBTRACT", 1.0, is_sun), a))
    return t.math("MINIMUM", t.math("ADD", a, LAMP_CONE_MARGIN), math.pi / 2)


def build_realtime_group(name, factor_dir, max_lights=4, light_kinds=None, fast_path=True, slow_group=None,
                         corners="blend", world=None):
    """The node group (inputs ``L{i}_*`` light slots, output ``Emission``) of a factor-image folder.

    Evaluates what ``LoadedFactors.decode_points`` computes (level 0, no MIP) for
    set modes "shared" (FMF, DFMF, PCMF, tensor) and "view" (PVMF), with or without
    clusters, and every colour model. Three shapes of the per-light sum:

    * shared sets, linear colour ("rgb", "linear"): ``Σ_j G_j · (Σ_pairs w·A_j)``, one
      spatial fetch per group for all lights (Linear, Repeat), 9 angular fetches per group
      and light;
    * "view" sets (PVMF), linear colour: ``Σ_a Σ_j G_j(iv_a) · (Σ_b w_ab A_j(iv_a, il_b))``,
      G of each of the 3 views' tiles filtered by hand (4 Closest fetches, periodic wrap
      inside the tile), shared by all lights;
    * non-linear colour ("ylog-ratio", "exp"): ``Σ_pairs w · colour(Σ_j G_j A_j)`` (the
      colour is applied per measured pair, before the blend).

    Clustered models (PCMF, spatial filter "bilinear-per-corner") are evaluated exactly:
    the whole reconstruction at each of the 4 bilinear taps (Closest G and cluster id
    fetches, periodic wrap) with that tap's angular block ``k·n_groups + QG``, blended
    with the bilinear weights — 4× the angular fetches of an unclustered model (the tap's
    id and G are fetched again for each light, which keeps Cycles' SVM stack small).
    Angular scalars that are 0 in every block (a DFMF term has one non-zero channel of 3)
    are left out of the products. Refused (BTFError): the raw table (set mode "pair") and
    non-RGB factors.

    ``light_kinds``: None (every slot may be a sun or a point light, chosen by its ``kind``
    socket) or the kinds present in the scene, a subset of {"sun", "point"} ("spot", "area"
    count as "point"): the group then holds only those kinds' light code (sun only: no
    distance, fall-off or kind compare; empty: no light code, black emission) and records
    them as ``ng["btf_light_kinds"]`` (sorted list; absent for None).

    Through a coverage ID map: corner 0 (the top-left bilinear tap) is fetched through the map once,
    and its B (the 2×2 output block from it is a translated source block) is the factor of a Mix
    Shader whose two inputs are whole evaluations (spatial values, light loop, Emission): B = 1 the
    *fast* one, the taps are corner 0's source texel and its neighbours (shared unclustered factors:
    one Linear, Repeat fetch per group at the source position, as without a map; clustered and view
    sets: their per-tap fetches there, as without a map), B = 0 the 4 taps each through the map.
    Cycles' SVM skips the input a 0/1 factor does not select, so a shading point pays one of them;
    EEVEE evaluates both and must not MIP-map the fast one's Linear lookups (their coordinates jump
    at seams), so ``build_realtime_material`` gives EEVEE a ``fast_path=False`` group (the 4 mapped
    taps only). With ``frame_rotation`` in the map's entry the local frame is turned by corner 0's
    α (the map's alpha) before the view and light directions are expressed in it
    (``_rotate_frame``); without it no rotation node exists. Recorded: ``ng["btf_fast_path"]``,
    ``ng["btf_frame_rotation"]``. ``slow_group``: a ``fast_path=False`` group of the same folder, slots and
    kinds, used (one group node) as the B = 0 input instead of building that evaluation again
    (``build_realtime_material`` passes its EEVEE group; Cycles merges the duplicated corner-0 and view
    lookup nodes: measured the same shading instruction count).

    ``corners`` ("blend" | "stochastic", ``REALTIME_CORNERS``): with the fast path, "stochastic" makes the B = 0
    branch read **one corner per sample**, tap k with probability its bilinear weight (``_Realtime.chosen_corner``:
    one map lookup and one tap's spatial fetches instead of 4), whose expectation is the per-corner blend for
    linear colour models and clustered models (it then ignores ``slow_group``); it adds noise that falls with
    the samples. Non-linear unclustered models keep the blend. Recorded: ``ng["btf_corners"]`` (what was built).

    ``world`` (None, {"suns": K, "order": None | 0 | 1} or a ``worldlight.WorldLight``): world light — inputs
    ``W{k}_dir`` / ``W{k}_color`` (K suns, each evaluated by the lamp-slot body), ``SH0``, for order ≥ 1
    ``SH1_r/g/b`` (band 1 as world vectors), for order 2 ``SH2_{r,g,b}{0,1,2}`` (band 2 as the rows of ωᵀSω;
    ``worldlight.band2_matrices``) (the world's SH remainder, by the radiance-transfer texture ``transfer_image``: linear colour
    models only), ``World AO`` (occlusion on 1 / off 0) and ``AO Distance``. ``shaders.worldlight`` sets them from
    the scene's world. Recorded: ``ng["btf_world"]`` = {"suns": K, "order": n or −1}.
    """
    factor_dir = os.path.abspath(os.fspath(factor_dir))
    return lay_out(_Realtime(name, factor_dir).build(max_lights, realtime_light_kinds(light_kinds), fast_path,
                                                     slow_group, corners, world))


def _color_pre(t, z, color):
    """The per-pair, non-linear part of a colour model (vector socket): "exp" e_d = exp(z_d);
    "ylog-ratio" (Bonn model 11) (e, z1·e, z2·e) with e = exp(z0) = Y + ε.

    The rest is linear and so is applied once after the 9-pair blend (``_color_post``):
    Σ w·(e − ε) = Σ w·e − ε (the weights sum to 1) and M commutes with the blend.
    """
    e = _exp80(t, z[0])
    if color["model"] == "exp":
        return t.combine(e, _exp80(t, z[1]), _exp80(t, z[2]))
    return t.combine(e, t.math("MULTIPLY", z[1], e), t.math("MULTIPLY", z[2], e))


def _color_post(t, vec, color):
    """After the blend: "exp" value = Σw·e − ε; "ylog-ratio" rgb = M·(Σw·e − ε, U, V)."""
    eps = float(color.get("eps", 1e-5))
    if color["model"] == "exp":
        return t.vmath("SUBTRACT", vec, (eps, eps, eps))
    yuv = t.vmath("SUBTRACT", vec, (eps, 0.0, 0.0))
    return t.combine(*(t.vmath("DOT_PRODUCT", yuv, tuple(float(c) for c in row)) for row in color["matrix"]))


# Cycles' SVM evaluates a shader on a stack of 255 floats and renders black when a shader needs more;
# a real-time group measured at a peak of 253 already did, hence the margin
SVM_STACK_FLOATS = 255
SVM_STACK_SAFE = 250


def svm_stack_estimate(factor_dir, max_lights):
    """Estimated peak of Cycles' SVM stack (floats) for the real-time group of ``factor_dir``.

    Fitted to Cycles' own "Peak stack usage" report (Blender 5.0, 8² texels, 1 and 4 light
    slots) and rounded up: shared sets 101–217 for FMF-8…32 and 163 for DFMF-8 against
    estimates 104–225 and 171; clustered (PCMF-8…24) 126–212 against 130–220; view sets
    (PVMF-4…16) 110–239 against 115–247. It grows with the spatial scalars ``P`` the group
    holds (3 views' for view sets), the angular ones ``Q`` and ~4 floats per light slot.
    """
    from ...btf_addon.data.btf import read_manifest
    from ...btf_addon.render.factor_images import MANIFEST
    m, mp = read_manifest(os.fspath(factor_dir), MANIFEST, "factor-image folder")
    try:
        md = m["model"]
        J, sg, sa = int(md["n_terms"]), int(md["spatial_channels"]), int(md["angular_channels"])
        view_sets = md["set_mode"] == "view"
    except (KeyError, TypeError, ValueError) as e:
        raise BTFError(f"corrupt manifest (model: {e!r})", mp) from None
    P, Q = J * sg, J * sa
    extra = 5 * max(0, int(max_lights) - 1)
    if m.get("cluster") is not None:
        return int(math.ceil(80 + 1.4 * (P + Q) + extra))
    if view_sets:
        return int(math.ceil(60 + 1.1 * (3 * P + Q) + extra))
    return int(math.ceil(65 + 1.1 * (P + Q) + extra))


def build_realtime_material(name, factor_dir, max_lights=4, scene=None, light_kinds=None, fast_path=True,
                            corners="blend", world="scene", transfer_views=TRANSFER_VIEWS, lamp_shadows=False):
    """A material evaluating factor images for up to ``max_lights`` lights of ``scene`` (the EEVEE preview).

    ``light_kinds``: None (each slot a sun or a point light) or the kinds the scene has (``build_realtime_group``).
    ``fast_path``: through an ID map, the Cycles group's B-hint branch (False: per-corner only, the old
    group, kept for the benchmark's side-by-side figures). ``corners``: the Cycles group's B = 0 branch,
    "blend" (the 4 mapped corners, noise-free) or "stochastic" (one corner per sample, ``build_realtime_group``).

    In a Cycles scene a model too large for Cycles' SVM stack (``svm_stack_estimate`` above
    ``SVM_STACK_SAFE``: it would render black) is refused; EEVEE has no such limit.

    ``world``: "scene" (default) lights the BTF with ``scene``'s world too (``shaders.world_light``: suns + SH
    remainder chosen from a measured error, refreshed when the world changes); None: lamps only (the old group);
    or a ``worldlight.WorldLight``. ``transfer_views``: "blend" or "stochastic" (``TRANSFER_VIEWS``).

    ``lamp_shadows``: True, Cycles renders the group's "Shadowed" output (each lamp slot and each of the world's
    suns a toon BSDF whose shadow Cycles traces, ``_Realtime.lamp_bsdf`` / ``world_sun_bsdf``) and EEVEE its
    "EEVEE Shadowed" output (the lamps' and, where the suns carry enough of the light, the world suns' terms ×
    their visibility read through Shader to RGB, ``eevee_visibility``; EEVEE renders a Toon BSDF as a plain
    Diffuse); False (default), both engines the Emission output, noise-free: with the toons Cycles picks one lamp
    per sample and samples the world inside each sun's cone, so they add noise (a 4 spp render with several lamps
    departs up to 3 % per pixel from the noise-free one; docs/world-light.md, "Shadows"). Every group has all
    outputs, so switching is relinking the Material Outputs.
    """
    scene = scene or bpy.context.scene
    wl = None
    if world == "scene":
        from .. import world_light
        wl = world_light.world_light_for(scene, factor_dir)
    elif world is not None:
        wl = world
    wspec = _world_spec(wl)
    if wspec:
        wspec = _world_spec(dict(wspec, views=transfer_views))
    est = svm_stack_estimate(factor_dir, max_lights + (0 if not wspec else wspec["suns"] + (
        0 if wspec["order"] is None else {0: 1, 1: 2, 2: 4, 3: 6}[wspec["order"]])))
    if scene.render.engine == "CYCLES" and est > SVM_STACK_SAFE:
        raise BTFError(f"the real-time group of this model needs about {est} of the {SVM_STACK_FLOATS} floats of "
                       f"Cycles' shader stack with {max_lights} light slot(s) and would render black: use EEVEE, "
                       f"fewer components or light slots, or the OSL path", factor_dir)
    mat = _fresh_material(name)
    mat["btf_svm_stack_estimate"] = est
    if not _has_coverage(factor_dir):
        grp = mat.node_tree.nodes.new("ShaderNodeGroup")
        grp.node_tree = build_realtime_group(f"BTF Real-time {name}", factor_dir, max_lights, light_kinds,
                                             world=wspec)
        grp.label = "BTF (real-time)"
        if lamp_shadows:
            # one group node, one output per engine: each engine compiles only what its output needs
            nt = mat.node_tree
            for target, sock, yy in (("CYCLES", "Shadowed", 0.0), ("EEVEE", "EEVEE Shadowed", -200.0)):
                out = nt.nodes.new("ShaderNodeOutputMaterial")
                out.target = target
                out.location = (400.0, yy)
                nt.links.new(grp.outputs[sock], out.inputs["Surface"])
        else:
            _set_output(mat, grp.outputs["Emission"])
    else:
        # through a map, one group per engine: Cycles' skips the branch a shading point does not take, EEVEE
        # would evaluate both (and MIP-map the fast one's Linear lookups across seams); the EEVEE group (the 4
        # mapped corners) is also the Cycles branch's B = 0 input, so that evaluation is built once
        nt = mat.node_tree
        eevee = build_realtime_group(f"BTF Real-time {name} (Eevee)", factor_dir, max_lights, light_kinds,
                                     fast_path=False, world=wspec)
        cycles = build_realtime_group(f"BTF Real-time {name} (Cycles)", factor_dir, max_lights, light_kinds,
                                      fast_path=True, slow_group=eevee, corners=corners,
                                      world=wspec) if fast_path else eevee
        for target, tree, yy in (("CYCLES", cycles, 0.0), ("EEVEE", eevee, -300.0)):
            _engine_output(nt, tree, f"BTF (real-time, {target.title()})", target, yy,
                           "Emission" if not lamp_shadows else "Shadowed" if target == "CYCLES" else "EEVEE Shadowed")
    # the surface emits what it reflects; Cycles must not sample it as a light
    mat.cycles.emission_sampling = "NONE"
    # Cycles scales a diffuse closure whose normal leaves the smooth normal by a GGX shadowing term of that
    # angle (bsdf.h bump_shadowing_term, "bump map correction"): the lamp toons' normals point at the lamps, so
    # it would darken a lamp at 60° by 19 % (measured: 0.814), at 80° by 70 %; the group has no bump to correct
    mat.cycles.use_bump_map_correction = False
    mat[PATH_PROP] = "realtime"
    mat[DIR_PROP] = os.path.abspath(os.fspath(factor_dir))
    if world == "scene" or wl is not None:
        from .. import world_light
        world_light.apply_to_material(mat, scene, wl, follow=world == "scene")
    from ..lights import wire_lights
    wire_lights(mat, scene, max_lights)
    return mat
