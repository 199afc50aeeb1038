"""Compression benchmark (not a test): FMF against scikit-learn's randomized SVD, PCMF, LAF.

    python benchmarks/bench_compress.py [--texels 256] [--kind corduroy] [--rank 32] [--repeat 3]
    python benchmarks/bench_compress.py --texels 128 --runs fmf,sklearn,fmf1,fmf2

On the cached procedural sample (``gonio.cached_sample``; 256² × 81 × 81
uint8 = 1.29 GB) it runs, each in its own subprocess so that peak memory is
per run, ``--repeat`` times interleaved (fmf, sklearn, fmf, sklearn, …; the
figures are the minimum over the repeats: the machine is shared):

* ``fmf``      our streamed block-Krylov SVD (``FMF.encode``: sample start, 3 passes, l = rank + 10),
               rank 32, no centring (the same problem as sklearn), from the uint8 file;
* ``fmf1``, ``fmf2``  the same with ``power_iters=1`` / ``2`` (one- and two-pass, out-of-core mode);
* ``fmf_random``  a Gaussian start instead of the sample start (4 passes);
* ``fmf_serial_tiles``  the default FMF with a stored block's tiles one after the other in one thread
               and the multi-threaded BLAS (``linear.TILE_THREADS_MAX = 1``, the code before the tile threads);
* ``sklearn``  ``sklearn.utils.extmath.randomized_svd(X, rank, random_state=0)`` with its defaults
               (n_oversamples=10 as FMF, n_iter='auto' = 7 power iterations here, LU normalizer) on
               the same matrix, built in memory as float32 first (the build is timed separately and
               not counted: sklearn needs X in memory, FMF reads the stored uint8);
* ``pcmf``     32 clusters × 8 components;
* ``laf``      2 Lafortune lobes, fitted in ``--laf-workers`` processes (0 = every core);
               its RMSE is the LM's final cost over every measurement.

FMF's time is ``FMF.encode`` (the factorization and its container arrays), not the measurement
pass that ``compress.encode`` adds; the RMSE of every rank-32 factorization is computed afterwards
from its decode factors (for FMF those of the container: dequantized ``h``, ``g·gs``) by one
streamed pass (``‖X − H Gᵀ‖² = ‖X‖² − 2 tr(Hᵀ X G) + tr(HᵀH GᵀG)``). Each worker reports wall
time, CPU time (user + system, its worker processes included: steadier than wall time on a shared
machine), peak RSS (VmHWM of the worker process, includes the memmapped file pages it touched) and the
peak of Python-tracked allocations (``tracemalloc``; numpy reports its buffers there). The header
names the CPU, the BLAS (threadpoolctl: library, version, kernel, threads) and OPENBLAS_* settings.
Targets (issue 24): FMF ≤ 0.6 × sklearn's wall and CPU time at ≤ its RMSE, peak RSS ≤ 0.6 ×
sklearn's; one-/two-pass FMF RMSE ≤ 1.05 × FMF's at ≤ 0.5 × its time; PCMF ≤ 4 × the FMF time.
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
    from btf_addon.capture import gonio
    return gonio.cached_sample(args.kind, args.texels)


def _cpu():
    t = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        r = resource.getrusage(who)
        t += r.ru_utime + r.ru_stime
    return t


def _own_peak_rss_gb():
    """This process's peak RSS: VmHWM (the high-water mark of its own address space). ``ru_maxrss`` is not
    used where VmHWM exists: Linux carries the parent's RSS at fork into a child's ru_maxrss across exec,
    so every worker started after the parent's RMSE pass reported the parent's 1.26 GB."""
    try:
        with open("/proc/self/status") as f:
            for ln in f:
                if ln.startswith("VmHWM:"):
                    return int(ln.split()[1]) / 2 ** 20
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20


def _peak():
    # worker processes (LAF) count separately: the largest child's peak
    return {"peak_rss_gb": _own_peak_rss_gb(),
            "child_peak_rss_gb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2 ** 20,
            "tracemalloc_peak_gb": tracemalloc.get_traced_memory()[1] / 2 ** 30}


FMF_RUNS = {"fmf": {}, "fmf1": {"power_iters": 1}, "fmf2": {"power_iters": 2},
            "fmf_random": {"start": "random"}, "fmf_serial_tiles": {}}
# fmf_serial_tiles: the default FMF with the tiles of a stored block taken one after the other in this
# thread with the multi-threaded BLAS (linear.TILE_THREADS_MAX = 1), as before the tile threads


def machine():
    """CPU model, BLAS (threadpoolctl) and the OPENBLAS/OMP settings of this process, as text lines."""
    model = "?"
    try:
        with open("/proc/cpuinfo") as f:
            model = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), "?")
    except OSError:
        pass
    lines = [f"CPU: {model}, {os.cpu_count()} logical CPUs, load average {os.getloadavg()[0]:.1f}"]
    try:
        from threadpoolctl import threadpool_info
        try:
            import sklearn.utils.extmath  # noqa: F401  (its scipy may load a BLAS of its own)
        except ImportError:
            pass
        for d in threadpool_info():
            lines.append(f"BLAS: {d.get('internal_api')} {d.get('version')} kernel {d.get('architecture')} "
                         f"threads {d.get('num_threads')} ({os.path.basename(d.get('filepath', ''))})")
    except ImportError:
        lines.append("BLAS: threadpoolctl not installed (pip install -r requirements-bench.txt)")
    env = {k: v for k, v in os.environ.items() if k.startswith(("OPENBLAS", "OMP_", "MKL_"))}
    lines.append("env: " + (", ".join(f"{k}={v}" for k, v in sorted(env.items())) or "no OPENBLAS_*/OMP_* set"))
    return lines


def worker(args):
    from btf_addon.compress import encode, load_methods
    load_methods()
    btf = _sample(args)
    out = {"run": args.worker}
    tracemalloc.start()
    if args.worker.startswith("fmf"):
        from btf_addon.compress import METHODS
        from btf_addon.compress import quant as qz
        kw = FMF_RUNS[args.worker]
        if args.worker == "fmf_serial_tiles":
            from btf_addon.compress import linear
            linear.TILE_THREADS_MAX = 1
        t0, c0 = time.perf_counter(), _cpu()
        comp = METHODS["fmf"].encode(btf, components=args.rank, center=False, **kw)
        out["time_s"], out["cpu_s"] = time.perf_counter() - t0, _cpu() - c0
        # the decode's own factors: X̂ = h gᵀ (+ o)
        h = qz.angular(comp.arrays, "").astype(np.float64)
        g, o = qz.spatial(comp.arrays, "")
        g = g.astype(np.float64)
        if o is not None:
            h = np.concatenate([h, np.ones((len(h), 1))], axis=1)
            g = np.concatenate([g, o.astype(np.float64)[:, None]], axis=1)
        np.savez(args.factors, h=h, g=g)
        out["fit_rel"] = comp.info_["fit_rel"]
        out["params"] = {k: comp.params[k] for k in ("oversample", "power_iters", "start")}
        out["start_used"] = comp.info_.get("start")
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
        U, S, Vt = randomized_svd(X, n_components=args.rank, n_oversamples=10, n_iter="auto", random_state=0)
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
        from btf_addon.tasks.parallel import n_workers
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
    load0 = os.getloadavg()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"run": name, "error": f"timed out after {timeout} s"}
    for line in p.stdout.splitlines():
        if line.startswith("RESULT "):
            r = json.loads(line[7:])
            r["wall_s"] = time.perf_counter() - t0
            # the 1-minute load average before and after: the machine is shared, every figure carries its load
            r["load"] = [round(load0[0], 1), round(os.getloadavg()[0], 1)]
            return r
    return {"run": name, "error": (p.stderr or p.stdout).strip().splitlines()[-1:] or ["no output"]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--texels", type=int, default=256)
    ap.add_argument("--kind", default="corduroy")
    ap.add_argument("--rank", type=int, default=32)
    ap.add_argument("--runs", default="fmf,sklearn,fmf1,fmf2,pcmf,laf")
    ap.add_argument("--repeat", type=int, default=3, help="interleaved repeats of the fmf*/sklearn runs (min taken)")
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
    for ln in machine():
        print(ln)
    tmp = tempfile.mkdtemp(prefix="bench-")
    res = {}
    per_rep = {}                              # run -> [(time_s, cpu_s)] per repeat: each pair's ratio
    names = args.runs.split(",")
    for rep in range(max(1, args.repeat)):
        for name in names:
            if name == "laf" and "laf" not in METHODS:
                res[name] = {"run": name, "error": "laf is not registered"}
                continue
            if rep and name in ("laf", "pcmf"):
                continue                      # slow fits: once
            f = os.path.join(tmp, f"{name}.npz")
            r = run(name, args, f, args.laf_timeout if name == "laf" else 3600)
            if "error" not in r:
                if os.path.isfile(f):
                    z = np.load(f)
                    r["rmse"], r["rel_rmse"] = rmse_of_factors(btf, z["h"], z["g"])
                elif "rmse" in r:
                    r["rel_rmse"] = r["rmse"] / rms_of(btf)
            print(f"  {name} #{rep + 1}: {r}", flush=True)
            if "error" not in r:
                per_rep.setdefault(name, []).append((r["time_s"], r["cpu_s"]))
            prev = res.get(name)
            if prev is None or "error" in prev:
                res[name] = dict(r, repeats=1)
            elif "error" not in r:
                # min of the times over the repeats (a shared machine only ever adds time), max of the RSS
                for k in ("time_s", "cpu_s", "wall_s"):
                    prev[k] = min(prev[k], r[k])
                for k in ("peak_rss_gb", "tracemalloc_peak_gb", "child_peak_rss_gb"):
                    prev[k] = max(prev[k], r[k])
                if abs(prev.get("rmse", 0) - r.get("rmse", 0)) > 1e-6 * max(prev.get("rmse", 0), 1e-30):
                    prev["rmse_varies"] = [prev.get("rmse"), r.get("rmse")]
                prev["repeats"] += 1
    print(f"load average after: {os.getloadavg()[0]:.1f}")
    print()
    sk = res.get("sklearn", {})
    print(f"{'run':10s} {'time s':>9s} {'CPU s':>9s} {'peak RSS GB':>12s} {'child RSS GB':>13s} {'tracemalloc GB':>15s} {'RMSE':>11s} {'rel':>8s}   ratio to sklearn (time/CPU/RSS/RMSE)")
    for name, r in res.items():
        if "error" in r:
            print(f"{name:10s} error: {r['error']}")
            continue
        rel = f"{r['rel_rmse']:.5f}" if "rel_rmse" in r else (f"{r['fit_rel']:.5f}" if "fit_rel" in r else "–")
        ratio = ""
        if "time_s" in sk and name != "sklearn" and "rmse" in r and "rmse" in sk:
            ratio = (f"   {r['time_s'] / sk['time_s']:.2f} / {r['cpu_s'] / sk['cpu_s']:.2f} / "
                     f"{r['peak_rss_gb'] / sk['peak_rss_gb']:.2f} / {r['rmse'] / sk['rmse']:.6f}")
        rm = f"{r['rmse']:.9f}" if "rmse" in r else "–"
        print(f"{name:10s} {r['time_s']:9.2f} {r.get('cpu_s', float('nan')):9.2f} {r['peak_rss_gb']:12.3f} {r.get('child_peak_rss_gb', 0.0):13.2f} {r['tracemalloc_peak_gb']:15.3f} {rm:>11s} {rel:>8s}{ratio}")
    f, s, p = res.get("fmf", {}), res.get("sklearn", {}), res.get("pcmf", {})
    checks = {}
    if "time_s" in f and "time_s" in s:
        checks["fmf_time_over_sklearn"] = f["time_s"] / s["time_s"]
        # the machine is shared: CPU seconds are the steadier measure of the work done
        checks["fmf_cpu_over_sklearn"] = f["cpu_s"] / s["cpu_s"]
        checks["fmf_time_target_0.6"] = checks["fmf_time_over_sklearn"] <= 0.6
        checks["fmf_cpu_target_0.6"] = checks["fmf_cpu_over_sklearn"] <= 0.6
    if per_rep.get("fmf") and per_rep.get("sklearn"):
        # each repeat's fmf run against the sklearn run that followed it (interleaved: similar load);
        # "every run" (issue 24) is the largest of these
        pairs = list(zip(per_rep["fmf"], per_rep["sklearn"]))
        checks["fmf_over_sklearn_per_repeat_time"] = [round(a[0] / b[0], 3) for a, b in pairs]
        checks["fmf_over_sklearn_per_repeat_cpu"] = [round(a[1] / b[1], 3) for a, b in pairs]
        checks["fmf_every_repeat_target_0.6"] = all(a[0] <= 0.6 * b[0] and a[1] <= 0.6 * b[1] for a, b in pairs)
    if "rmse" in f and "rmse" in s:
        checks["fmf_rmse_over_sklearn"] = f["rmse"] / s["rmse"]
        checks["fmf_rmse_target_le_1"] = f["rmse"] <= s["rmse"]
    if "peak_rss_gb" in f and "peak_rss_gb" in s:
        checks["fmf_rss_over_sklearn"] = f["peak_rss_gb"] / s["peak_rss_gb"]
        checks["fmf_rss_target_0.6"] = checks["fmf_rss_over_sklearn"] <= 0.6
    for short in ("fmf1", "fmf2", "fmf_random", "fmf_serial_tiles"):
        o = res.get(short, {})
        if "time_s" in o and "time_s" in f and "rmse" in o and "rmse" in f:
            checks[f"{short}_rmse_over_fmf"] = o["rmse"] / f["rmse"]
            checks[f"{short}_time_over_fmf"] = o["time_s"] / f["time_s"]
            checks[f"{short}_cpu_over_fmf"] = o["cpu_s"] / f["cpu_s"]
            if short in ("fmf1", "fmf2"):
                checks[f"{short}_target_rmse_1.05_time_0.5"] = (o["rmse"] <= 1.05 * f["rmse"]
                                                                and o["time_s"] <= 0.5 * f["time_s"])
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
