"""Compression benchmark (not a test): FMF against scikit-learn's randomized SVD, PCMF, LAF.

    python benchmarks/bench_compress.py [--texels 256] [--kind corduroy] [--rank 32]

On the cached procedural sample (``gonio.cached_sample``; 256² × 81 × 81
uint8 = 1.29 GB) it runs, each in its own subprocess so that peak memory is
per run:

* ``fmf``      our streamed randomized SVD, rank 32, no centring (the same problem as sklearn);
* ``sklearn``  ``sklearn.utils.extmath.randomized_svd`` (defaults: 10 oversamples,
               n_iter='auto') on the same matrix, built in memory as float32 first
               (the build is timed separately and not counted);
* ``pcmf``     32 clusters × 8 components;
* ``laf``      2 Lafortune lobes, fitted in ``--laf-workers`` processes (0 = every core);
               its RMSE is the LM's final cost over every measurement.

Each worker reports wall time, CPU time (user + system, its worker processes
included: steadier than wall
time on a shared machine), peak RSS (``resource.getrusage``, includes the
memmapped file pages it touched) and the peak of Python-tracked allocations
(``tracemalloc``; numpy reports its buffers there). The RMSE of both rank-32
factorizations is computed afterwards by one streamed pass
(``‖X − H Gᵀ‖² = ‖X‖² − 2 tr(Hᵀ X G) + tr(HᵀH GᵀG)``). Targets: FMF ≤ 0.75 × the
sklearn time at ≤ its RMSE with peak RSS ≤ 2.5 GB; PCMF ≤ 4 × the FMF time.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def _sample(args):
    from btf_addon import gonio
    return gonio.cached_sample(args.kind, args.texels)


def _cpu():
    t = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        r = resource.getrusage(who)
        t += r.ru_utime + r.ru_stime
    return t


def _peak():
    # worker processes (LAF) count separately: the largest child's peak
    return {"peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20,
            "child_peak_rss_gb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2 ** 20,
            "tracemalloc_peak_gb": tracemalloc.get_traced_memory()[1] / 2 ** 30}


def worker(args):
    from btf_addon.compress import encode, load_methods
    load_methods()
    btf = _sample(args)
    out = {"run": args.worker}
    tracemalloc.start()
    if args.worker == "fmf":
        t0, c0 = time.perf_counter(), _cpu()
        comp = encode(btf, "fmf", components=args.rank, center=False)
        out["time_s"], out["cpu_s"] = time.perf_counter() - t0, _cpu() - c0
        np.savez(args.factors, h=comp.arrays["h"].astype(np.float64),
                 g=(comp.arrays["g"].astype(np.float32) * comp.arrays["gs"]).astype(np.float64))
        out["fit_rel"] = comp.info_["fit_rel"]
    elif args.worker == "sklearn":
        from sklearn.utils.extmath import randomized_svd
        from btf_addon.compress.linear import column_blocks
        m, n = btf.n_views * btf.n_lights, btf.n_texels * btf.n_channels
        t0 = time.perf_counter()
        X = np.empty((m, n), dtype=np.float32)
        wc = btf.width * btf.n_channels
        for y0, y1, xb in column_blocks(btf):
            X[:, y0 * wc:y1 * wc] = xb
        out["load_s"] = time.perf_counter() - t0
        t0, c0 = time.perf_counter(), _cpu()
        U, S, Vt = randomized_svd(X, n_components=args.rank, random_state=0)
        out["time_s"], out["cpu_s"] = time.perf_counter() - t0, _cpu() - c0
        np.savez(args.factors, h=U.astype(np.float64), g=(Vt.T * S).astype(np.float64))
    elif args.worker == "pcmf":
        t0, c0 = time.perf_counter(), _cpu()
        comp = encode(btf, "pcmf", clusters=32, components=8)
        out["time_s"], out["cpu_s"] = time.perf_counter() - t0, _cpu() - c0
        out["fit_rel"] = comp.info_["fit_rel"]
        out["kl_iterations"] = comp.info_["kl_iterations"]
    elif args.worker == "laf":
        t0, c0 = time.perf_counter(), _cpu()
        comp = encode(btf, "laf", lobes=2, workers=args.laf_workers)
        out["time_s"], out["cpu_s"] = time.perf_counter() - t0, _cpu() - c0
        from btf_addon.parallel import n_workers
        out["workers"] = n_workers(args.laf_workers, btf.height)
        # the LM cost is over every measurement of every texel: its total is the model's error
        se = float(np.sum(comp.fit_maps["rmse"].astype(np.float64) ** 2)) * btf.n_views * btf.n_lights * btf.n_channels
        out["rmse"] = float(np.sqrt(se / (btf.n_texels * btf.n_views * btf.n_lights * btf.n_channels)))
        fit = comp.info_.get("fit", {})
        out["fit"] = {k: v for k, v in fit.items() if isinstance(v, (int, float, str, bool))} \
            if isinstance(fit, dict) else str(fit)
    out.update(_peak())
    print("RESULT " + json.dumps(out, default=str), flush=True)


def rmse_of_factors(btf, h, g):
    """RMSE of X ≈ h gᵀ, one streamed pass over X (column blocks)."""
    from btf_addon.compress.linear import column_blocks
    wc = btf.width * btf.n_channels
    xx, cross = 0.0, 0.0
    h32 = h.astype(np.float32)
    for y0, y1, xb in column_blocks(btf):
        xx += float(np.einsum("ij,ij->i", xb, xb).sum(dtype=np.float64))
        cross += float(np.einsum("ij,ij->", (h32.T @ xb).astype(np.float64), g[y0 * wc:y1 * wc].T))
    quad = float(np.sum((h.T @ h) * (g.T @ g)))
    se = max(0.0, xx - 2 * cross + quad)
    n = btf.n_views * btf.n_lights * btf.n_texels * btf.n_channels
    return float(np.sqrt(se / n)), float(np.sqrt(se / xx))


def rms_of(btf):
    """Root mean square of the BTF's values, one streamed pass."""
    from btf_addon.compress.linear import column_blocks
    xx = 0.0
    for _, _, xb in column_blocks(btf):
        xx += float(np.einsum("ij,ij->i", xb, xb).sum(dtype=np.float64))
    return float(np.sqrt(xx / (btf.n_views * btf.n_lights * btf.n_texels * btf.n_channels)))


def run(name, args, factors, timeout):
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", name, "--texels", str(args.texels),
           "--kind", args.kind, "--rank", str(args.rank), "--factors", factors,
           "--laf-workers", str(args.laf_workers)]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"run": name, "error": f"timed out after {timeout} s"}
    for line in p.stdout.splitlines():
        if line.startswith("RESULT "):
            r = json.loads(line[7:])
            r["wall_s"] = time.perf_counter() - t0
            return r
    return {"run": name, "error": (p.stderr or p.stdout).strip().splitlines()[-1:] or ["no output"]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--texels", type=int, default=256)
    ap.add_argument("--kind", default="corduroy")
    ap.add_argument("--rank", type=int, default=32)
    ap.add_argument("--runs", default="fmf,sklearn,pcmf,laf")
    ap.add_argument("--laf-timeout", type=int, default=3600)
    ap.add_argument("--laf-workers", type=int, default=0, help="LAF worker processes (0 = every core)")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--factors", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker(args)
    from btf_addon.compress import METHODS, load_methods
    load_methods()
    btf = _sample(args)
    print(f"sample: {btf} ({btf.nbytes / 2 ** 30:.2f} GiB), {os.cpu_count()} CPUs")
    tmp = tempfile.mkdtemp(prefix="bench-")
    res = {}
    for name in args.runs.split(","):
        if name == "laf" and "laf" not in METHODS:
            res[name] = {"run": name, "error": "laf is not registered"}
            continue
        f = os.path.join(tmp, f"{name}.npz")
        res[name] = run(name, args, f, args.laf_timeout if name == "laf" else 3600)
        if os.path.isfile(f):
            z = np.load(f)
            res[name]["rmse"], res[name]["rel_rmse"] = rmse_of_factors(btf, z["h"], z["g"])
        elif "rmse" in res[name]:
            res[name]["rel_rmse"] = res[name]["rmse"] / rms_of(btf)
        print(f"  {name}: {res[name]}", flush=True)
    print()
    print(f"{'run':10s} {'time s':>9s} {'CPU s':>9s} {'peak RSS GB':>12s} {'child RSS GB':>13s} {'tracemalloc GB':>15s} {'RMSE':>10s} {'rel':>8s}")
    for name, r in res.items():
        if "error" in r:
            print(f"{name:10s} error: {r['error']}")
            continue
        rm = f"{r['rmse']:.6f}" if "rmse" in r else "–"
        rel = f"{r['rel_rmse']:.5f}" if "rel_rmse" in r else (f"{r['fit_rel']:.5f}" if "fit_rel" in r else "–")
        print(f"{name:10s} {r['time_s']:9.1f} {r.get('cpu_s', float('nan')):9.1f} {r['peak_rss_gb']:12.2f} {r.get('child_peak_rss_gb', 0.0):13.2f} {r['tracemalloc_peak_gb']:15.2f} {rm:>10s} {rel:>8s}")
    f, s, p = res.get("fmf", {}), res.get("sklearn", {}), res.get("pcmf", {})
    checks = {}
    if "time_s" in f and "time_s" in s:
        checks["fmf_time_over_sklearn"] = f["time_s"] / s["time_s"]
        checks["fmf_time_target_0.75"] = checks["fmf_time_over_sklearn"] <= 0.75
        if "cpu_s" in f and "cpu_s" in s:
            # the machine is shared: CPU seconds are the steadier measure of the work done
            checks["fmf_cpu_over_sklearn"] = f["cpu_s"] / s["cpu_s"]
    if "rmse" in f and "rmse" in s:
        checks["fmf_rmse_over_sklearn"] = f["rmse"] / s["rmse"]
        checks["fmf_rmse_target_le_1"] = f["rmse"] <= s["rmse"]
    if "peak_rss_gb" in f:
        checks["fmf_peak_rss_target_2.5GB"] = f["peak_rss_gb"] <= 2.5
    if "time_s" in p and "time_s" in f:
        checks["pcmf_time_over_fmf"] = p["time_s"] / f["time_s"]
        checks["pcmf_time_target_4"] = checks["pcmf_time_over_fmf"] <= 4.0
    la = res.get("laf", {})
    if "time_s" in la and "time_s" in f:
        checks["laf_time_over_fmf"] = la["time_s"] / f["time_s"]
        checks["laf_workers"] = la.get("workers")
    print()
    for k, v in checks.items():
        print(f"{k}: {v}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"sample": repr(btf), "results": res, "checks": checks}, fh, indent=1, default=str)
    return 0


if __name__ == "__main__":
    sys.exit(main())
