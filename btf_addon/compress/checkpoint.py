"""Pass checkpoints of the streamed factorizations: an interrupted compression restarts without redoing passes.

On a UBO2014-size BTF each pass of the streamed randomized SVD reads 11–22 GB. Inside
``with resumable(folder, key):`` every ``rsvd_streamed`` call saves its state after each pass to
``folder/<key>/rsvd-<n>.npz`` (atomically); a rerun with the same key (same input, method and
parameters) loads it and continues with the next pass, giving the same factors as an uninterrupted
run. The folder is removed when the job finishes.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil

import numpy as np

_active = None


def job_key(path, method, params):
    """Key of a compression job: the input (path, size and mtime of every file in it), method and params."""
    path = os.path.realpath(os.fspath(path))
    files = []
    if os.path.isdir(path):
        for name in sorted(os.listdir(path)):
            st = os.stat(os.path.join(path, name))
            files.append([name, st.st_size, st.st_mtime_ns])
    else:
        st = os.stat(path)
        files.append([os.path.basename(path), st.st_size, st.st_mtime_ns])
    blob = json.dumps([path, files, method, sorted((str(k), repr(v)) for k, v in params.items())])
    return hashlib.sha1(blob.encode()).hexdigest()[:20]


class resumable:
    """Context: streamed factorizations inside save and resume their passes under ``root/key``."""

    def __init__(self, root, key):
        self.dir = os.path.join(os.fspath(root), key)
        self.n = 0

    def __enter__(self):
        global _active
        os.makedirs(self.dir, exist_ok=True)
        self._prev, _active = _active, self
        return self

    def __exit__(self, exc_type, *_):
        global _active
        _active = self._prev
        if exc_type is None:
            shutil.rmtree(self.dir, ignore_errors=True)
        return False


class Slot:
    """The checkpoint file of one factorization call; ``tag`` must match for a saved state to be used."""

    def __init__(self, path, tag):
        self.path, self.tag = path, json.dumps(tag)

    def load(self):
        """The saved arrays (dict) or None (no file, another problem, or a damaged file)."""
        try:
            with np.load(self.path, allow_pickle=False) as z:
                if str(z["tag"]) != self.tag:
                    return None
                return {k: z[k] for k in z.files}
        except (OSError, ValueError, KeyError):
            return None

    def save(self, arrays):
        tmp = self.path + ".tmp.npz"
        np.savez(tmp, tag=np.array(self.tag), **arrays)
        os.replace(tmp, self.path)


def next_slot(tag):
    """The checkpoint slot of the next factorization call of the active job, or None outside ``resumable``."""
    if _active is None:
        return None
    _active.n += 1
    return Slot(os.path.join(_active.dir, f"rsvd-{_active.n}.npz"), tag)


def pack_state(it, Q, Qall, Zs, XZs, s, ss, mean, have_mean, done):
    out = {"it": np.array(it), "ss": np.asarray(ss), "have_mean": np.array(have_mean),
           "done": np.array(done, dtype=bool), "n_problems": np.array(len(Q))}
    for p in range(len(Q)):
        out[f"Q_{p}"], out[f"Qall_{p}"], out[f"s_{p}"], out[f"mean_{p}"] = Q[p], Qall[p], s[p], mean[p]
        out[f"nz_{p}"] = np.array(len(Zs[p]))
        for i, (z, xz) in enumerate(zip(Zs[p], XZs[p])):
            out[f"Z_{p}_{i}"], out[f"XZ_{p}_{i}"] = z, xz
    return out


def unpack_state(st):
    P = int(st["n_problems"])
    Q = [st[f"Q_{p}"] for p in range(P)]
    Qall = [st[f"Qall_{p}"] for p in range(P)]
    s = [st[f"s_{p}"] for p in range(P)]
    mean = [st[f"mean_{p}"] for p in range(P)]
    Zs = [[st[f"Z_{p}_{i}"] for i in range(int(st[f"nz_{p}"]))] for p in range(P)]
    XZs = [[st[f"XZ_{p}_{i}"] for i in range(int(st[f"nz_{p}"]))] for p in range(P)]
    return (int(st["it"]), Q, Qall, Zs, XZs, s, np.array(st["ss"]), mean, bool(st["have_mean"]),
            [bool(d) for d in st["done"]])
