"""How long a report will take: a per-method cost model, and the progress/ETA line.

Cost model of one run (encode, evaluate, write the error maps)::

    t = encode_s(method) · N / N_REF · Π_p (p / p_ref)^e_p
      + (EVAL_S_PER_VALUE + decode_s(method) / N_REF) · T·C·P
      + DE_S_PER_VALUE · T·C·min(P, P_ΔE) + RUN_OVERHEAD_S

with N = texels · views · lights · channels of the BTF, P the evaluated
(view, light) pairs (``max_pairs`` or all), P_ΔE the pairs with CIEDE2000 (512, or 128 for ``--quick``),
T·C texels × channels; the report announces and uses ``machine_factor() · t``.

The constants were measured on the default sample (``python -m btf_addon
sample corduroy`` / ``gonio.cached_sample("corduroy", 64)``: 64² texels × 81
views × 81 lights × 3 channels = N_REF = 80 621 568 values, uint8), all 6561
pairs, on the 2-core development machine, and are written for its *reference
state* (no other job running, speed probe ≈ PROBE_REF_S):

* raw … cmf (encode and decode): one ``report`` run of the default set on
  2026-12-15 at 20:36–20:42 UTC while the machine was near idle (load 1–3);
* laf, slaf, rf-laf, rfp, closure: the encode/decode times of docs/methods.md's
  method table (the same code, measured on this machine at low load); the
  same 2026-12-15 run measured laf within 11 % of it and slaf at 2.9× under
  a load of ≈ 10 (other test suites), which the machine factor accounts for;
* closure: recalibrated for the batched fit on 2026-12-24 with
  ``benchmarks/bench_report_eta.py --calibrate --methods closure`` (load ≈ 15 from
  other jobs, machine factor 3.71: measured encode 181.7 s, decode 16.6 s); the
  old constant (560 s) was that of the per-start fit with finite-difference
  Jacobians. The load-based factor underestimates a load of 15 on 2 cores, so
  the constant is, if anything, high (docs/performance.md). Since the brightest-light
  start (2 iterations by default) the row scales that constant by the wall ratio of the
  two encodes measured side by side (0.468; docs/performance.md);
* laf: recalibrated for the variable-projection fit on 2026-12-24 with
  ``benchmarks/bench_report_eta.py --calibrate --methods laf:k=2`` (load ≈ 17,
  machine factor 9.21: measured encode 237.6 s → 25.8 s); the old constant
  (89 s) times the CPU ratio new / old that ``benchmarks/bench_fits.py`` measured
  side by side on this sample (0.2185) gives 19.4 s, so the constant is, if
  anything, high (docs/performance.md). Since the VP fit's second round
  (float32 Jacobian, larger batches, ftol 5e-4 / first damping 0.03) the
  constant is scaled by the CPU ratio new / old that
  ``benchmarks/bench_fits.py --runs laf --laf-texels 64 --baseline 4301b72``
  measured side by side on this sample (0.6161 at e184a34, 2026-12-25, load
  ≈ 2.1–2.2): 26.0 s → 16.0 s (not recalibrated; slaf's fits changed the same
  way, its constant was left as it was, unmeasured);
* the evaluation constants: that run's per-run wall time minus encode and
  decode (≈ 4.5 s at all pairs), split between the per-value part and
  CIEDE2000 by evaluating with and without ΔE pairs.

Check (``benchmarks/bench_report_eta.py``, 2026-12-15, the same machine at
load ≈ 7–8 from other jobs, machine factor 4.0–4.5): --quick set estimated
128 s, measured 155 s (1.21×); 12 runs of the default set at all pairs
(raw … cmf, rf-ptm, laf) estimated 8:04 min with the probe alone (factor
2.1), measured 14:57 min (1.86×) — the reason the load average joined the
probe; the other 7 runs but slaf and closure (fmf u8, dfmf model 11, svd
k=64, hf, cmf, rfp, rf-laf) at load ≈ 5–7, factor 3.1: estimated 17:42 min,
measured 11:25 min (0.64×).

The parameter exponents ``e_p`` are rough: they were not swept, only chosen
from the algorithms' cost (e.g. the randomized SVD of fmf costs ∝ components
+ oversampling). ``benchmarks/bench_report_eta.py`` prints estimate against
measured time (``--calibrate``: the constants, divided by the machine factor
measured around each run). While a report runs, the ETA rescales the
remaining estimates by the ratio of measured to estimated time of the runs
finished so far.
"""
from __future__ import annotations

import sys
import threading
import time

import numpy as np

from .report_rows import fmt_seconds

N_REF = 64 * 64 * 81 * 81 * 3
DE_PAIRS = 512               # metrics.evaluate's default delta_e_pairs
# evaluation of all N_REF values: reference conversion, the error sums, tone-mapped PSNR (per value), and
# CIEDE2000 on ≤ 512 pairs (per value of those)
EVAL_S_PER_VALUE = 2.6 / N_REF
DE_S_PER_VALUE = 2.0 / (64 * 64 * 3 * DE_PAIRS)
RUN_OVERHEAD_S = 0.3         # error maps (EXR + PNG) and bookkeeping
REPORT_FILES_S = 5.0         # the three figures (≈ 1.1 s CPU each), report.html/json/md

# method -> encode and decode seconds (all 6561 pairs) on the default sample at the reference parameters
# ``ref``; ``exp``: exponent per numeric parameter, in the offset form ((p + o) / (p_ref + o))^e with o from
# ``off`` (0 if absent); ``mult``: factor per parameter value ("set": any value but None)
COST = {
    "raw": {"encode": 0.0, "decode": 0.43},
    "fmf": {"encode": 3.4, "decode": 0.12, "ref": {"components": 8}, "exp": {"components": 1.0},
            "off": {"components": 48}},
    "dfmf": {"encode": 4.1, "decode": 0.93, "ref": {"components": 8}, "exp": {"components": 1.0},
             "off": {"components": 10}, "mult": {"color_model": {11: 2.3}}},
    "pvmf": {"encode": 0.8, "decode": 0.15, "ref": {"components": 4}, "exp": {"components": 0.5}},
    "pcmf": {"encode": 6.1, "decode": 1.8, "ref": {"clusters": 32, "components": 8},
             "exp": {"clusters": 0.5, "components": 0.5}},
    "tensor": {"encode": 2.4, "decode": 0.26, "ref": {"components": 8}, "exp": {"components": 0.5}},
    "svd": {"encode": 9.4, "decode": 3.2, "ref": {"components": 2}, "exp": {"components": 0.3}},
    "hf": {"encode": 6.6, "decode": 1.2},
    "cmf": {"encode": 35.3, "decode": 8.2, "mult": {"clusters": {"set": 0.63}}},
    # the variable-projection fit (issue 24): ``bench_report_eta.py --calibrate --methods laf:k=2``, 2026-12-24
    # (26.0 s), times the second round's measured CPU ratio 0.6161 (bench_fits.py side by side, 64²)
    "laf": {"encode": 16.0, "decode": 2.2, "ref": {"lobes": 2, "iterations": 60},
            "exp": {"lobes": 1.3, "iterations": 0.5}},
    "slaf": {"encode": 259.0, "decode": 2.6, "ref": {"lobes": 2, "iterations": 60, "rounds": 4},
             "exp": {"lobes": 1.3, "iterations": 0.5, "rounds": 1.0}},
    "rf-ptm": {"encode": 1.9, "decode": 2.6},
    "rf-laf": {"encode": 148.0, "decode": 2.2, "ref": {"lobes": 2, "iterations": 60},
               "exp": {"lobes": 1.3, "iterations": 0.5}},
    "rfp": {"encode": 75.0, "decode": 4.9, "ref": {"degree": 3, "iterations": 60},
            "exp": {"degree": 0.5, "iterations": 0.5}},
    # the closure fit (issue 24): 2 iterations from the brightest-light start by default. Encode: the
    # batched fit's calibrated 49.0 s (``bench_report_eta.py --calibrate --methods closure``, 2026-12-24,
    # 8 iterations) × 0.468, the wall ratio of the two encodes side by side (``bench_fits.py --runs closure
    # --baseline 2da16ec``, docs/performance.md); exponent 0.55: 2 → 8 iterations measured ×2.2 in CPU
    # time (the start grid is a fixed cost)
    "closure": {"encode": 22.9, "decode": 4.5, "ref": {"iterations": 2}, "exp": {"iterations": 0.55}},
}
UNKNOWN_METHOD = {"encode": 30.0, "decode": 3.0}   # a method without a measured cost

# the speed probe: a fixed ≈ 0.05 s (idle machine) mix of a BLAS product and elementwise passes (what the
# methods spend their time on); its median time now over PROBE_REF_S says how much slower (or faster) this
# CPU is than the reference state. ``machine_factor`` takes the larger of that and the contention factor
# from the load average, and scales every estimate by it.
PROBE_REF_S = 0.05


def _probe_once(A, B, X):
    t0 = time.perf_counter()
    for _ in range(4):
        C = A @ B
        Y = np.exp(-np.sqrt(X * X + 1.0))
        float(C.sum() + Y.sum())
    return time.perf_counter() - t0


def probe_seconds(repeats=3):
    """Median wall seconds of the fixed probe workload (``repeats`` runs)."""
    rng = np.random.default_rng(0)
    A = rng.random((256, 256), dtype=np.float32)
    B = rng.random((256, 4096), dtype=np.float32)
    X = rng.random(1 << 20, dtype=np.float32)
    ts = sorted(_probe_once(A, B, X) for _ in range(max(1, int(repeats))))
    return ts[len(ts) // 2]


def contention_factor():
    """(runnable processes + this one) / CPUs from the 1-minute load average; None where there is none.

    A short probe under-reads a busy machine: the scheduler runs a process that has just woken almost at
    once, while a run of minutes gets only its fair share. On the 2-core development machine at load ≈ 8
    the probe read 2.1 and the runs took ≈ 4–6× their reference times; (8 + 1) / 2 = 4.5.
    """
    import os
    try:
        load = os.getloadavg()[0]
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    except (OSError, AttributeError):
        return None
    return (load + 1.0) / max(cpus or 1, 1)


def machine_factor(repeats=5):
    """How much slower than the reference state this machine runs now, ≥ 0.1.

    The larger of the speed probe (probe time / PROBE_REF_S: a slower or faster CPU) and the contention
    factor (other jobs sharing the CPUs).
    """
    f = probe_seconds(repeats) / PROBE_REF_S
    c = contention_factor()
    return max(f, c if c is not None else 0.0, 0.1)


def _param_factor(cost, params):
    f = 1.0
    for name, table in cost.get("mult", {}).items():
        p = params.get(name)
        if p is not None:
            f *= table.get(p, table.get("set", 1.0))
    for name, e in cost.get("exp", {}).items():
        ref = cost["ref"][name]
        p = params.get(name, ref)
        if not isinstance(p, (int, float)) or isinstance(p, bool) or p is None or p <= 0:
            continue
        o = cost.get("off", {}).get(name, 0.0)
        f *= ((p + o) / (ref + o)) ** e
    return f


def estimate_run(btf, method, params, max_pairs=None, de_pairs=DE_PAIRS):
    """Estimated seconds of one report run (encode + evaluate + maps) of ``method`` with ``params`` on ``btf``.

    ``max_pairs``: evaluated pairs (None: all); ``de_pairs``: of those, the ones with CIEDE2000."""
    cost = COST.get(method, UNKNOWN_METHOD)
    tc = btf.n_texels * btf.n_channels
    n = tc * btf.n_views * btf.n_lights
    m = btf.n_views * btf.n_lights
    pairs = m if max_pairs is None else min(int(max_pairs), m)
    enc = cost["encode"] * n / N_REF * _param_factor(cost, params)
    ev = (EVAL_S_PER_VALUE + cost["decode"] / N_REF) * tc * pairs + DE_S_PER_VALUE * tc * min(pairs, de_pairs)
    return float(enc + ev + RUN_OVERHEAD_S)


class Progress:
    """The up-front estimate, a progress line with ETA (stderr), and the ``--budget`` decision.

    ``specs``/``ests``: the runs and their estimated seconds in the reference
    state (``estimate_run``); ``factor``: the machine factor now
    (``machine_factor``), which scales them up front. Once runs finish, the
    scale becomes (measured + 10 s · factor) / (estimated + 10 s) of the
    finished runs (the 10 s of prior keep one early outlier from swinging
    it). On a terminal the line is rewritten every second; otherwise one line
    is written when each run starts.
    """

    def __init__(self, specs, ests, stream=sys.stderr, budget_s=None, factor=1.0):
        self.specs, self.ests = list(specs), [float(e) for e in ests]
        self.stream, self.budget_s = stream, budget_s
        self.factor = float(factor)
        self.t0 = time.perf_counter()
        self.done_est = self.done_meas = 0.0
        self.skipped = set()
        self.finished = set()
        self.current = None
        self._cur_t0 = None
        self._stop = threading.Event()
        self._thread = None
        self._tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())
        self._lock = threading.Lock()

    @property
    def total_estimate(self):
        """Up-front seconds for every run and the report files (machine factor applied)."""
        return self.factor * (float(sum(self.ests)) + REPORT_FILES_S)

    def estimate(self, i):
        """Up-front seconds of run ``i``."""
        return self.factor * self.ests[i]

    def elapsed(self):
        return time.perf_counter() - self.t0

    def speed(self):
        return (self.done_meas + 10.0 * self.factor) / (self.done_est + 10.0)

    def _write(self, text, newline=True):
        if self.stream is None:
            return
        with self._lock:
            if self._tty:
                self.stream.write("\r\x1b[K" + text + ("\n" if newline else ""))
            else:
                self.stream.write(text + "\n")
            self.stream.flush()

    def announce(self, btf):
        big = sorted(zip(self.ests, self.specs), reverse=True)[:3]
        self._write(f"report: {len(self.specs)} runs on {btf.width}×{btf.height} texels × {btf.n_views} views × "
                    f"{btf.n_lights} lights ({btf.nbytes / 1e6:.1f} MB): estimated {fmt_seconds(self.total_estimate)}"
                    f" (longest: {', '.join(f'{s} {fmt_seconds(self.factor * e)}' for e, s in big)}; "
                    f"machine speed factor {self.factor:.2g})"
                    + (f"; budget {fmt_seconds(self.budget_s)}: runs that would end past it are skipped"
                       if self.budget_s else ""))

    def remaining(self, i, cur_elapsed=0.0):
        """Estimated seconds left from run ``i`` on (run ``i`` already ``cur_elapsed`` in)."""
        s = self.speed()
        cur = max(s * self.ests[i] - cur_elapsed, 0.0)
        rest = sum(s * self.ests[j] for j in range(i + 1, len(self.ests)) if j not in self.skipped)
        left = cur + rest + s * REPORT_FILES_S
        if self.budget_s:
            left = min(left, max(self.budget_s - self.elapsed(), 0.0))
        return left

    def should_skip(self, i):
        """None, or why run ``i`` is skipped (its estimate would end past the budget)."""
        if not self.budget_s:
            return None
        need = self.speed() * self.ests[i]
        left = self.budget_s - self.elapsed()
        if need <= left:
            return None
        self.skipped.add(i)
        why = (f"estimated {fmt_seconds(need)}, only {fmt_seconds(max(left, 0.0))} left of the "
               f"{fmt_seconds(self.budget_s)} budget")
        self._write(f"[{i + 1:>2}/{len(self.specs)}] {self.specs[i]}: skipped ({why})")
        return why

    def _line(self, i):
        cur = time.perf_counter() - self._cur_t0
        return (f"[{i + 1:>2}/{len(self.specs)}] {self.specs[i]}: {fmt_seconds(cur)} of ≈{fmt_seconds(self.speed() * self.ests[i])}"
                f" | elapsed {fmt_seconds(self.elapsed())} | ETA {fmt_seconds(self.remaining(i, cur))} left")

    def start(self, i):
        self.current, self._cur_t0 = i, time.perf_counter()
        self._write(self._line(i), newline=not self._tty)
        if self._tty and self._thread is None:
            self._thread = threading.Thread(target=self._tick, daemon=True)
            self._thread.start()

    def _tick(self):
        while not self._stop.wait(1.0):
            if self.current is not None:
                self._write(self._line(self.current), newline=False)

    def finish(self, i, wall_s):
        self.current = None
        self.finished.add(i)
        self.done_est += self.ests[i]
        self.done_meas += float(wall_s)
        if self._tty:
            self._write("", newline=False)

    def close(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        n = len(self.finished)
        self._write(f"report: {n} runs in {fmt_seconds(self.elapsed())} (estimated "
                    f"{fmt_seconds(sum(self.estimate(j) for j in self.finished))} for them up front"
                    + (f"; {len(self.skipped)} skipped for the budget" if self.skipped else "") + ")")
