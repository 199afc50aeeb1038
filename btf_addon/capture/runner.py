"""A capture running in a worker thread: what the Blender panel drives (no bpy here).

Serial I/O and image writing run in the worker; the UI thread only reads :meth:`CaptureJob.snapshot`
(a copy taken under a lock) from a timer, and sets the pause/abort events. Abort sends Ctrl-X
(GRBL) / STOP (line protocol) to the rig at once.
"""
from __future__ import annotations

import collections
import threading
import time

from ..errors import BTFError


class CaptureJob:
    """One capture (or resume) in a background thread.

    ``kwargs`` go to :func:`.cli.capture` (port, plan_spec, out, camera, resume, exposures, …).
    """

    def __init__(self, **kwargs):
        self.kwargs = kwargs
        self.pause_event = threading.Event()
        self.abort_event = threading.Event()
        self._lock = threading.Lock()
        self._log = collections.deque(maxlen=200)
        self._state = {"status": "idle", "done": 0, "total": 0, "eta_s": None, "elapsed_s": 0.0,
                       "error": None, "summary": None, "preview": None, "preview_serial": 0}
        self._thread = None

    # -- worker side ------------------------------------------------------------
    def _logline(self, msg):
        with self._lock:
            self._log.append(f"{time.strftime('%H:%M:%S')} {msg}")

    def _progress(self, p):
        with self._lock:
            self._state.update(done=p["done"], total=p["total"], eta_s=p["eta_s"], elapsed_s=p["elapsed_s"],
                               preview=p.get("last"), preview_serial=self._state["preview_serial"] + 1)

    def _run(self):
        from .cli import capture
        try:
            s = capture(log=self._logline, progress=self._progress, pause=self.pause_event,
                        abort=self.abort_event, **self.kwargs)
            with self._lock:
                self._state.update(status="done", summary={k: v for k, v in s.items() if k != "recoveries"})
            self._logline(f"capture complete: {s['poses']} poses, {len(s['recoveries'])} recoveries")
        except BTFError as e:
            with self._lock:
                self._state.update(status="aborted" if self.abort_event.is_set() else "error", error=str(e))
            self._logline(f"error: {e}")
        except Exception as e:      # a bug must reach the panel, not vanish with the thread
            with self._lock:
                self._state.update(status="error", error=f"{type(e).__name__}: {e}")
            self._logline(f"internal error: {type(e).__name__}: {e}")

    # -- UI side ----------------------------------------------------------------------
    def start(self, wait=False):
        """Start the worker; ``wait`` runs it in the calling thread (background mode, tests)."""
        if self._thread is not None:
            raise BTFError("this capture has started already")
        with self._lock:
            self._state["status"] = "running"
        if wait:
            self._thread = threading.current_thread()
            self._run()
            return self
        self._thread = threading.Thread(target=self._run, daemon=True, name="btf-capture")
        self._thread.start()
        return self

    def pause(self):
        self.pause_event.set()
        with self._lock:
            if self._state["status"] == "running":
                self._state["status"] = "paused"

    def resume(self):
        self.pause_event.clear()
        with self._lock:
            if self._state["status"] == "paused":
                self._state["status"] = "running"

    def abort(self):
        self.abort_event.set()
        self.pause_event.clear()

    def running(self):
        return self._thread is not None and self._thread is not threading.current_thread() and \
            self._thread.is_alive()

    def join(self, timeout=None):
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def snapshot(self):
        """A copy of the state and the last log lines (for the UI thread)."""
        with self._lock:
            st = dict(self._state)
            st["log"] = list(self._log)[-12:]
        return st
