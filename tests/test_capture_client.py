"""The simulated GRBL checked by an independent client: pygrbl-streamer (PyPI, test-only
requirement) streams a job to it over a pty, with its own character-counting flow control
(GRBL's 128-byte receive buffer), soft reset + banner handshake, $X unlock and '?' polling until
Idle — so the simulator is faithful to GRBL, not only to our own driver."""
import os
import time

import numpy as np
import pytest

from btf_addon.capture import sim

pygrbl = pytest.importorskip("pygrbl_streamer", reason="test-only requirement pygrbl-streamer (requirements-dev.txt)")

pytestmark = pytest.mark.skipif(not hasattr(os, "openpty"), reason="POSIX pty")


def _job():
    lines = ["G21 G90 (millimetres, absolute)", "", "; a comment line", "G0 X10 Y-20 Z5 A0"]
    rng = np.random.default_rng(7)
    for k in range(40):                           # more than the 15-block planner and the 128-byte buffer
        x, z = rng.uniform(0, 80, 2)
        y, a = rng.uniform(-180, 180, 2)
        lines.append(f"G1 X{x:.3f} Y{y:.3f} Z{z:.3f} A{a:.3f} F36000" if k % 3 else
                     f"G0 X{x:.3f} Y{y:.3f} Z{z:.3f} A{a:.3f}")
    lines += ["G4 P0.05", "G0 X12.5 Y45 Z30 A-90"]
    return lines


def test_pygrbl_streamer_streams_a_job_over_a_pty():
    dev = sim.SimGrbl(axes="XYZA", limits=sim.GONIO_LIMITS, rates=sim.GONIO_RATES, speed=200)
    path, stop = sim.serve_pty(dev)
    errors, alarms = [], []
    g = pygrbl.GrblStreamer(path, init_timeout=2.0)
    g.error_callback = errors.append
    g.alarm_callback = alarms.append
    try:
        g.connect(status_timeout=2.0)                 # Ctrl-X, waits for "Grbl 1.1h ['$' for help]", $X
        assert g.state == pygrbl.State.IDLE
        job = _job()
        assert g.stream(job, total=len(job), ack_timeout=5, completion_timeout=20) is True
        assert g.last_status["state"] == "Idle"
        # the firmware executed every command, in order, and its receive buffer never overflowed
        sent = [ln.split("(")[0].split(";")[0].strip() for ln in job]
        sent = [s for s in sent if s]
        got = [ln for ln in dev.lines_seen if ln and ln != "$X"]
        assert [s.replace(" ", "").upper() for s in got[-len(sent):]] == [s.replace(" ", "").upper() for s in sent]
        assert dev.rx_overflows == 0
        phys, moving = dev.physical()
        assert not moving and np.allclose(phys, [12.5, 45, 30, -90])
        assert errors == [] and alarms == []
        # GRBL's answer to a bad line reaches the client as error:N
        assert g.command("G5 X1", timeout=2) is False
        for _ in range(100):                          # callbacks run on the client's own thread
            if errors:
                break
            time.sleep(0.01)
        assert any("error:20" in e for e in errors), errors
    finally:
        g.disconnect()
        stop()
        dev.shutdown()
