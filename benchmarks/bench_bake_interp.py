"""Interpolations at unmeasured (view, light) pairs that try to follow the glossy lobe, side by side on one bake
and its Cycles truths (issue 22: the unmeasured-pair maximum).

    .venv/bin/python benchmarks/bench_bake_interp.py --bake WORK/full --truth WORK/val6/truth --truth WORK/val4/truth
        [--json OUT]

``WORK`` is a ``bench_bake.py --accuracy --work WORK`` folder (its bake ``full`` and the truths ``btf validate``
rendered into ``--validate-out``). Every candidate weights the 3 × 3 measured (view, light) combinations the
barycentric view and light weights pick (``hold h``: 3 views × 3 lights of its own per view) — by the
half-vector or mirror direction (the issue's idea a) or through a lobe model of the tile mean (idea b) —
and is evaluated on the same bake and truth with the metrics of ``btf validate`` (``capture.bake.pair_errors``:
spatial-mean error, per-texel relative RMSE), split by what is interpolated. Measured pairs: every candidate keeps the
weights of ``BTF.decode`` where both directions are measured (checked: the figures are the same).

A truth direction counts as measured when it is within 0.01° of one of the bake's, so a bake of another plan
(``bench_bake.py --sampling ubo2014``) can be scored against the same truths.

For the worst pairs the ``coupling range`` line gives what any reweighting of the 3 × 3 combinations that
keeps the view and light marginals (so that light-only and view-only interpolation stay as they are) can
reach at all: the minimum and maximum over those weightings (two linear programs), as errors against the truth.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from btf_addon.capture.bake import angle_to_nearest, pair_errors  # noqa: E402
from btf_addon.data.btf import read_native  # noqa: E402


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _theta(h):
    return np.arccos(np.clip(h[..., 2], -1, 1))


def _mirror_angle(v, l):
    """Degrees between l and the mirror direction of v about the normal (z)."""
    return np.degrees(np.arccos(np.clip(-v[..., 0] * l[..., 0] - v[..., 1] * l[..., 1] + v[..., 2] * l[..., 2], -1, 1)))


class Candidates:
    """Weightings of measured (view, light) combinations for query pairs ``v, l (N, 3)``: each returns
    ``(view idx (N, K), light idx (N, K), weights (N, K))``."""

    def __init__(self, btf, data=None):
        self.b = btf
        self.V, self.L = btf.views.vectors, btf.lights.vectors
        if data is not None:
            self.means = data[..., :3].mean((2, 3, 4))

    def product(self, v, l, cosine=True):
        """``BTF.decode``: barycentric view weights × (cosine-weighted) barycentric light weights."""
        iv, wv = self.b.views.interp_weights(v)
        il, wl = self.b.lights.interp_weights(l, cosine=cosine)
        return np.repeat(iv, 3, 1), np.tile(il, (1, 3)), (wv[:, :, None] * wl[:, None, :]).reshape(len(v), 9)

    def h_kernel(self, v, l, sigma_deg):
        """(a) the product weights × a Gaussian in the angle between each combination's half-vector and the
        query's, renormalized to the product's total (measured pairs: weight 1 stays 1)."""
        pv, pl, w0 = self.product(v, l)
        ang = np.arccos(np.clip((_unit(self.V[pv] + self.L[pl]) * _unit(v + l)[:, None]).sum(-1), -1, 1))
        wk = w0 * np.exp(-(ang / np.radians(sigma_deg)) ** 2)
        wk = wk * (w0.sum(1) / wk.sum(1))[:, None]
        return pv, pl, np.where((w0.max(1) >= 1 - 1e-9)[:, None], w0, wk)

    def coupling(self, v, l, eps_deg2, cost="h", iters=300):
        """(a) with the marginals kept: the 3 × 3 weights with the product's view and light marginals that
        minimize the entropy-regularized cost (Sinkhorn; ε → ∞ is the product). Cost: the squared angle
        between the half-vectors (``h``) or between their polar angles θ_h (``theta_h``). Where either side
        is measured the product is kept (the marginals force it anyway). ``refl``: the squared difference of
        the angles between the light and the view's mirror direction about the normal, combination against
        query (a Phong-like lobe coordinate)."""
        iv, wv = self.b.views.interp_weights(v)
        il, wl = self.b.lights.interp_weights(l, cosine=True)
        n = len(v)
        a, tot = wv / wv.sum(1, keepdims=True), wl.sum(1)
        bb = wl / tot[:, None]
        hij = _unit(self.V[iv][:, :, None, :] + self.L[il][:, None, :, :])
        hq = _unit(v + l)[:, None, None, :]
        if cost == "h":
            c = np.degrees(np.arccos(np.clip((hij * hq).sum(-1), -1, 1))) ** 2
        elif cost == "refl":
            c = (_mirror_angle(self.V[iv][:, :, None, :], self.L[il][:, None, :, :])
                 - _mirror_angle(v, l)[:, None, None]) ** 2
        else:
            c = np.degrees(_theta(hij) - _theta(hq)) ** 2
        K = np.exp(-c / eps_deg2)
        u, w = np.ones((n, 3)), np.ones((n, 3))
        for _ in range(iters):
            u = a / np.maximum((K * w[:, None, :]).sum(2), 1e-300)
            w = bb / np.maximum((K * u[:, :, None]).sum(1), 1e-300)
        W = u[:, :, None] * K * w[:, None, :] * tot[:, None, None]
        keep = (wv.max(1) >= 1 - 1e-9) | (wl.max(1) >= 1 - 1e-9)
        W = np.where(keep[:, None, None], wv[:, :, None] * wl[:, None, :], W)
        return np.repeat(iv, 3, 1), np.tile(il, (1, 3)), W.reshape(n, 9)

    def lobe_transport(self, v, l, model, strength=1.0):
        """(b) each combination's lobe part (its share ρ of the tile mean by the model) rescaled so that the lobe
        parts together give the model's lobe at the query; the rest interpolated as now. Texel-independent
        weights; measured pairs keep the product."""
        pv, pl, w0 = self.product(v, l)
        Vk, Lk = self.V[pv], self.L[pl]
        Mk = self.means[pv, pl]
        rho = strength * np.clip(model.lobe(Vk, Lk) * Lk[..., 2] / np.maximum(Mk, 1e-9), 0, 1)
        delta = 1e-3 * self.means.max()         # keeps the ratio continuous where there is no lobe at all
        r = (strength * model.lobe(v, l) * np.maximum(l[:, 2], 0) + delta) / ((w0 * rho * Mk).sum(1) + delta)
        w = w0 * ((1 - rho) + rho * r[:, None])
        return pv, pl, np.where((w0.max(1) >= 1 - 1e-9)[:, None], w0, w)

    def hold_h(self, v, l, beta):
        """(a) the view interpolated at a fixed half-vector: view vertex v_i is paired with the light
        l_i' = reflect(v_i about h), blended towards l by 1 − β, light-interpolated there (cosine-free, the
        query's cosine put back). A measured view keeps the product."""
        n = len(v)
        iv, wv = self.b.views.interp_weights(v)
        h = _unit(v + l)
        Vi = self.V[iv]
        lb = beta * (2 * (Vi * h[:, None]).sum(-1, keepdims=True) * h[:, None] - Vi) + (1 - beta) * l[:, None]
        lb[..., 2] = np.maximum(lb[..., 2], 1e-6)
        lb = _unit(lb)
        il, wl = self.b.lights.interp_weights(lb.reshape(-1, 3), cosine=True)
        il, wl = il.reshape(n, 3, 3), wl.reshape(n, 3, 3)
        W = wv[:, :, None] * wl * (np.maximum(l[:, 2], 0)[:, None] / lb[..., 2])[..., None]
        pv, pl, w0 = self.product(v, l)
        keep = wv.max(1) >= 1 - 1e-9
        return (pv, np.where(keep[:, None], pl, il.reshape(n, 9)), np.where(keep[:, None], w0, W.reshape(n, 9)))


class LobeModel:
    """(b) the tile mean's cosine-free value as a floor plus a lobe: y = F(v, l) · c + [D0(θ_h) + D1(θ_h)
    (1 − cos θ_d)⁵] / (4 cos θ_v cos θ_l), D0, D1 piecewise linear in θ_h (knots every ``step``°, a
    second-difference penalty ``lam``), F a few smooth floor terms; linear least squares on every measured
    pair's spatial mean."""

    def __init__(self, step=4.0, lam=1.0):
        self.step, self.lam = step, lam

    def _design(self, v, l):
        h = _unit(v + l)
        g = int(np.ceil(90 / self.step)) + 1
        f = np.degrees(_theta(h)) / self.step
        i0 = np.clip(np.floor(f).astype(int), 0, g - 2)
        t = f - i0
        fr = (1 - np.clip((h * l).sum(-1), 0, 1)) ** 5
        geo = 1.0 / (4 * np.maximum(v[..., 2], 0.05) * np.maximum(l[..., 2], 0.05))
        idx = np.stack([i0, i0 + 1, g + i0, g + i0 + 1], -1)
        wt = np.stack([1 - t, t, (1 - t) * fr, t * fr], -1) * geo[..., None]
        cv, cl = v[..., 2], l[..., 2]
        sv, sl = np.sqrt(np.maximum(1 - cv ** 2, 0)), np.sqrt(np.maximum(1 - cl ** 2, 0))
        cd = (v[..., 0] * l[..., 0] + v[..., 1] * l[..., 1]) / np.maximum(sv * sl, 1e-9) * sv * sl
        F = np.stack([np.ones_like(cv), cv, cl, cv * cl, cv ** 2, cl ** 2, cd, cd ** 2, sv ** 4, sl ** 4,
                      sv ** 2 * sl ** 2 * cd], -1)
        return idx, wt, 2 * g, F

    def fit(self, v, l, y):
        idx, wt, G, F = self._design(v, l)
        A = np.zeros((len(y), G + F.shape[1]))
        for k in range(idx.shape[-1]):
            np.add.at(A, (np.arange(len(y)), idx[:, k]), wt[:, k])
        A[:, G:] = F
        g = G // 2
        R = np.zeros((2 * (g - 2), A.shape[1]))
        for off in (0, g):
            for r in range(g - 2):
                R[(off // g) * (g - 2) + r, off + r:off + r + 3] = (1, -2, 1)
        sol = np.linalg.lstsq(np.vstack([A, self.lam * R]), np.r_[y, np.zeros(len(R))], rcond=None)[0]
        self.D, self.c = sol[:G], sol[G:]
        return self

    def lobe(self, v, l):
        idx, wt, _, _ = self._design(v, l)
        return np.maximum((self.D[idx] * wt).sum(-1), 0.0)

    def total(self, v, l):
        idx, wt, _, F = self._design(v, l)
        return (self.D[idx] * wt).sum(-1) + F @ self.c


def lobe_model(btf, data, step=4.0, lam=1.0, folds=5):
    """The model fitted to every measured pair's spatial mean, and its k-fold cross-validated relative error."""
    vi, li = (a.ravel() for a in np.meshgrid(np.arange(btf.n_views), np.arange(btf.n_lights), indexing="ij"))
    v, l = btf.views.vectors[vi], btf.lights.vectors[li]
    y = data[..., :3].mean((2, 3, 4)).ravel() / l[:, 2]
    fold = np.random.default_rng(0).integers(0, folds, len(y))
    err = np.empty(len(y))
    for k in range(folds):
        m = LobeModel(step, lam).fit(v[fold != k], l[fold != k], y[fold != k])
        err[fold == k] = np.abs(m.total(v[fold == k], l[fold == k]) / y[fold == k] - 1)
    return LobeModel(step, lam).fit(v, l, y), err


def candidates(c, model=None):
    extra = [] if model is None else [
        ("lobe model, lobe part transported", lambda v, l: c.lobe_transport(v, l, model)),
        ("lobe model, half the lobe part transported", lambda v, l: c.lobe_transport(v, l, model, 0.5))]
    return extra + [
        ("plain barycentric (before issue 22 item 4)", lambda v, l: c.product(v, l, cosine=False)),
        ("cosine-weighted product (BTF.decode now)", c.product),
        ("half-vector kernel σ 15°", lambda v, l: c.h_kernel(v, l, 15)),
        ("half-vector kernel σ 5°", lambda v, l: c.h_kernel(v, l, 5)),
        ("coupling, h cost, ε 300 deg²", lambda v, l: c.coupling(v, l, 300)),
        ("coupling, h cost, ε 30 deg²", lambda v, l: c.coupling(v, l, 30)),
        ("coupling, θ_h cost, ε 100 deg²", lambda v, l: c.coupling(v, l, 100, "theta_h")),
        ("coupling, θ_h cost, ε 10 deg²", lambda v, l: c.coupling(v, l, 10, "theta_h")),
        ("coupling, mirror-angle cost, ε 1000 deg²", lambda v, l: c.coupling(v, l, 1000, "refl")),
        ("coupling, mirror-angle cost, ε 300 deg²", lambda v, l: c.coupling(v, l, 300, "refl")),
        ("coupling, mirror-angle cost, ε 100 deg²", lambda v, l: c.coupling(v, l, 100, "refl")),
        ("hold h, β 0.25", lambda v, l: c.hold_h(v, l, 0.25)),
        ("hold h, β 0.5", lambda v, l: c.hold_h(v, l, 0.5)),
    ]


def score(btf, data, truth, scheme):
    T = np.asarray(truth.data, np.float64)
    white = float(np.percentile(T, 99.5))
    mv = angle_to_nearest(truth.views.vectors, btf.views) < 0.01
    ml = angle_to_nearest(truth.lights.vectors, btf.lights) < 0.01
    vi, li = (a.ravel() for a in np.meshgrid(np.arange(truth.n_views), np.arange(truth.n_lights), indexing="ij"))
    pv, pl, pw = scheme(truth.views.vectors[vi], truth.lights.vectors[li])
    rows = []
    for k in range(len(vi)):
        pred = np.einsum("k,khwc->hwc", pw[k], data[pv[k], pl[k]])[..., :3]
        e = pair_errors(pred, T[vi[k], li[k], ..., :3], white)
        cls = ("measured" if mv[vi[k]] and ml[li[k]] else "light only" if mv[vi[k]] else
               "view only" if ml[li[k]] else "view and light")
        rows.append({"iv": int(vi[k]), "il": int(li[k]), "class": cls, **e})
    return rows


def summary(rows):
    def stat(rs, m="mean_rel"):
        a = np.array([r[m] for r in rs]) if rs else np.zeros(1)
        return float(np.median(a)), float(a.max())
    um = [r for r in rows if r["class"] != "measured"]
    out = {"n": len(um), "mean_rel": stat(um), "over_5pct": int(sum(r["mean_rel"] > 0.05 for r in um)),
           "texel_rel_rmse_median": stat(um, "texel_rel_rmse")[0],
           "measured": stat([r for r in rows if r["class"] == "measured"])}
    for cls in ("light only", "view only", "view and light"):
        out[cls] = stat([r for r in um if r["class"] == cls])
    return out


def coupling_range(btf, data, truth, iv, il):
    """min / max spatial mean over the 3 × 3 weightings with the product's view and light marginals."""
    from scipy.optimize import linprog
    v, l = truth.views.vectors[iv][None], truth.lights.vectors[il][None]
    jv, wv = btf.views.interp_weights(v)
    jl, wl = btf.lights.interp_weights(l, cosine=True)
    means = data.reshape(data.shape[0], data.shape[1], -1, data.shape[-1])[..., :3].mean((2, 3))
    c = means[jv[0][:, None], jl[0][None, :]].ravel()
    A = np.zeros((6, 9))
    for i in range(3):
        A[i, 3 * i:3 * i + 3] = 1
        A[3 + i, i::3] = 1
    b = np.r_[wv[0], wl[0] / wl[0].sum()]
    lo = linprog(c, A_eq=A, b_eq=b, bounds=(0, None)).fun * wl[0].sum()
    hi = -linprog(-c, A_eq=A, b_eq=b, bounds=(0, None)).fun * wl[0].sum()
    now = float((np.outer(wv[0], wl[0]).ravel() * c).sum())
    t = float(np.asarray(truth.data, np.float64)[iv, il, ..., :3].mean())
    return lo / t - 1, hi / t - 1, now / t - 1


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--bake", required=True, help="the baked BTF (bench_bake.py --accuracy --work WORK: WORK/full)")
    p.add_argument("--truth", action="append", required=True,
                   help="a truth BTF (WORK/<validate-out>/truth); repeatable")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    btf = read_native(args.bake)
    data = np.asarray(btf.data, np.float64)
    c = Candidates(btf, data)
    model, cv_err = lobe_model(btf, data)
    print(f"lobe model (b): 5-fold cross-validated relative error of the measured spatial means: median "
          f"{100 * np.median(cv_err):.2f} %, 95th percentile {100 * np.percentile(cv_err, 95):.2f} %")
    out = {"bake": os.path.abspath(args.bake), "load_average": os.getloadavg(), "truths": {},
           "lobe_model_cv_rel_err": {"median": float(np.median(cv_err)), "p95": float(np.percentile(cv_err, 95))}}
    for tdir in args.truth:
        truth = read_native(tdir)
        print(f"\n{tdir}: {truth.n_views} views × {truth.n_lights} lights; bake {btf.n_views} × {btf.n_lights}")
        print(f"{'candidate':44} {'n':>3} {'median':>7} {'max':>7} {'>5%':>4} {'rRMSE':>6} | light only  | "
              f"view only   | view and light | measured")
        res = {}
        for name, scheme in candidates(c, model):
            rows = score(btf, data, truth, scheme)
            s = summary(rows)
            res[name] = {"summary": s, "rows": rows}
            f = lambda t: f"{100 * t[0]:5.2f}/{100 * t[1]:5.2f}"     # noqa: E731
            print(f"{name:44} {s['n']:>3} {100 * s['mean_rel'][0]:6.2f}% {100 * s['mean_rel'][1]:6.2f}% "
                  f"{s['over_5pct']:>4} {100 * s['texel_rel_rmse_median']:5.2f}% | {f(s['light only'])} | "
                  f"{f(s['view only'])} | {f(s['view and light'])}    | {f(s['measured'])}")
        now = res["cosine-weighted product (BTF.decode now)"]["rows"]
        worst = sorted((r for r in now if r["class"] == "view and light"), key=lambda r: -r["mean_rel"])[:3]
        for r in worst:
            lo, hi, now = coupling_range(btf, data, truth, r["iv"], r["il"])
            print(f"  worst pair view {truth.views.degrees[r['iv']].round(1).tolist()} light "
                  f"{truth.lights.degrees[r['il']].round(1).tolist()}: now {100 * now:+.1f} %, "
                  f"coupling range {100 * lo:+.1f} % … {100 * hi:+.1f} %")
        out["truths"][tdir] = {k: v["summary"] for k, v in res.items()}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
