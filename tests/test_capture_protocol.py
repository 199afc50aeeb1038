"""GRBL protocol: parsing against GRBL's documented responses, the driver against the simulated
firmware over every transport (sim:// URL handler, loopback socket://, pty), the line protocol."""
import os
import time

import numpy as np
import pytest

from btf_addon.capture import grbl as g
from btf_addon.capture import sim
from btf_addon.capture.rig import gonio_profile
from btf_addon.errors import BTFError


@pytest.fixture(autouse=True)
def _fresh_devices():
    yield
    sim.forget_devices()


# -- parsing (examples from grbl/grbl doc/markdown/interface.md) --------------------------------

def test_status_11_formats():
    st = g.parse_status("<Idle|MPos:0.000,0.000,0.000|FS:0.0,0>")
    assert st["state"] == "Idle" and st["mpos"] == (0.0, 0.0, 0.0) and st["format"] == "1.1"
    st = g.parse_status("<Run|MPos:-10.000,5.500,1.250|Bf:15,128|FS:500,8000|WCO:-2.000,1.000,0.500>")
    assert st["state"] == "Run" and st["mpos"] == (-10.0, 5.5, 1.25)
    assert st["wpos"] == (-8.0, 4.5, 0.75)              # WPos = MPos − WCO
    assert st["fields"]["Bf"] == "15,128" and st["fields"]["FS"] == "500,8000"
    st = g.parse_status("<Hold:1|WPos:1.000,2.000,3.000|FS:0,0|WCO:1.000,1.000,1.000>")
    assert st["state"] == "Hold" and st["substate"] == 1 and st["mpos"] == (2.0, 3.0, 4.0)
    st = g.parse_status("<Door:2|MPos:0.000,0.000,0.000,90.000|Pn:XZ>")
    assert st["state"] == "Door" and st["substate"] == 2 and st["mpos"][3] == 90.0
    assert g.parse_status("<Alarm|MPos:0.000,0.000,0.000>")["state"] == "Alarm"


def test_status_09_format():
    st = g.parse_status("<Idle,MPos:5.529,0.560,7.000,WPos:1.529,-5.440,-0.000>")
    assert st["format"] == "0.9" and st["state"] == "Idle"
    assert st["mpos"] == (5.529, 0.56, 7.0) and st["wpos"] == (1.529, -5.44, -0.0)
    st = g.parse_status("<Run,MPos:1.000,2.000,3.000,4.000,WPos:1.000,2.000,3.000,4.000,Buf:3,RX:0>")
    assert st["mpos"] == (1.0, 2.0, 3.0, 4.0) and st["fields"]["Buf"] == "3"


@pytest.mark.parametrize("bad", ["Idle|MPos:0,0,0", "<Dancing|MPos:0,0,0>", "<Idle|MPos:0,a,0>", "<>"])
def test_status_malformed(bad):
    with pytest.raises(ValueError):
        g.parse_status(bad)


def test_classify_and_codes():
    cases = {"ok": "ok", "error:20": "error", "ALARM:1": "alarm", "[MSG:Reset to continue]": "msg",
             "Grbl 1.1h ['$' for help]": "welcome", "Grbl 0.9j ['$' for help]": "welcome",
             "[GC:G0 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0]": "feedback", "$110=500.000": "setting",
             "$N0=": "setting", ">G54G20:ok": "startup", "<Idle|MPos:0.000,0.000,0.000|FS:0,0>": "status",
             "\x7f\x03garbage": "unknown"}
    for line, kind in cases.items():
        assert g.classify(line) == kind, line
    assert g.parse_code("error:38") == 38 and g.parse_code("ALARM:9") == 9
    assert g.parse_code("error: Bad number format") is None          # 0.9 wording
    assert set(g.ERROR_CODES) == set(range(1, 18)) | set(range(20, 39))
    assert set(g.ALARM_CODES) == set(range(1, 10))
    assert g.format_move([1, -2.5, 3.14159, 0], "XYZA") == "G90 G0 X1.000 Y-2.500 Z3.142 A0.000"


# -- the driver on the simulated firmware ----------------------------------------------------------

def _driver(url, **kw):
    kw.setdefault("timeout", 1.0)
    return g.GrblDriver(url, axes="XYZA", wake_delay=0.05, **kw)


def test_wake_home_move_and_responses():
    url = "sim://grbl?speed=100&rig=basic"
    with _driver(url) as d:
        assert d.version == "1.1h"
        assert d.needs_homing and d.last_status["state"] == "Alarm"      # boots locked: '$H'|'$X'
        assert any("'$H'|'$X' to unlock" in m for m in d.messages)
        with pytest.raises(g.GrblError) as e:
            d.send("G0 X1")                                               # locked by the alarm
        assert e.value.code == 9
        d.home()
        assert d.status()["state"] == "Idle"
        pos = d.move([10, -30, 45, 120], timeout=5)
        assert pos == (10.0, -30.0, 45.0, 120.0)
        dev = sim.device_for_url(url)
        phys, moving = dev.physical()
        assert not moving and np.allclose(phys, [10, -30, 45, 120])
        with pytest.raises(g.GrblError) as e:
            d.send("G5 X1")                                               # unsupported G-code
        assert e.value.code == 20
        with pytest.raises(g.GrblError) as e:
            d.send("G1 X2")                                               # no feed rate yet
        assert e.value.code == 22
        with pytest.raises(g.GrblError) as e:
            d.send("$Q")
        assert e.value.code == 3
        d.send("$X")
        d.resync()                                                        # $G answers [GC:…] + ok
        assert "G4 P0.01" in dev.lines_seen


def test_grbl_09_status_format():
    with _driver("sim://grbl?version=0.9j&speed=100&rig=old") as d:
        assert d.version == "0.9j"
        d.home()
        d.move([5, 5, 5, 5], timeout=5)
        assert d.last_status["format"] == "0.9" and d.last_status["mpos"] == (5.0, 5.0, 5.0, 5.0)


def test_status_polls_at_most_5hz_until_idle():
    url = "sim://grbl?speed=1&rig=slow"
    with _driver(url) as d:
        d.send("$X")                          # position is irrelevant here: skip the homing
        d.send("G90 G0 X15")                  # 0.5 s at 1800°/min
        polls = []
        orig = d.status

        def timed_status(timeout=None):
            polls.append(time.monotonic())
            return orig(timeout)
        d.status = timed_status
        st = d.wait_idle(5.0)
        assert st["state"] == "Idle" and st["mpos"][0] == pytest.approx(15.0)
        gaps = np.diff(polls)
        assert len(polls) >= 2 and gaps.min() >= 0.19, gaps          # ≤ 5 Hz


def test_ctrl_x_abort_during_motion():
    url = "sim://grbl?speed=1&rig=abort"
    with _driver(url) as d:
        d.send("$X")
        d.send("G90 G0 X60")                  # 2 s move
        time.sleep(0.3)
        d.soft_reset()
        assert any(m == "ALARM:3" for m in d.messages)   # reset in motion: position not guaranteed
        assert d.needs_homing
        phys, moving = sim.device_for_url(url).physical()
        assert not moving and 1.0 < phys[0] < 30.0      # stopped part-way


def test_soft_limits_never_sent():
    url = "sim://grbl?speed=100&rig=limits"
    from btf_addon.capture.rigctl import GrblRig
    rig = GrblRig(url, gonio_profile(), timeout=1.0, wake_delay=0.05).open()
    try:
        dev = sim.device_for_url(url)
        n = len(dev.lines_seen)
        with pytest.raises(BTFError, match="outside the soft limit"):
            rig.goto([85.0, 0.0, 10.0, 0.0])             # camera arm beyond 80°
        with pytest.raises(BTFError, match="outside the soft limit"):
            rig.goto([10.0, float("nan"), 10.0, 0.0])
        assert len(dev.lines_seen) == n                   # not one byte of either went out
        # the firmware would have alarmed (ALARM:2): the simulator enforces $20 itself
        rig.driver.send("$X")
        with pytest.raises(g.GrblAlarm) as e:
            rig.driver.send("G90 G0 X85")
            rig.driver.sync()
        assert e.value.code == 2
    finally:
        rig.close()


def test_socket_transport_on_loopback():
    dev = sim.SimGrbl(axes="XYZA", limits=sim.GONIO_LIMITS, rates=sim.GONIO_RATES, speed=100)
    url, stop = sim.serve_tcp(dev)
    try:
        assert url.startswith("socket://127.0.0.1:")
        # over TCP the welcome comes later than this 50 ms wake-up (as from a serial bridge that does not
        # reset the board): the driver asks $I for the version instead
        with _driver(url) as d:
            assert d.version == "1.1h"
            d.home()
            assert d.move([20, 90, 30, -90], timeout=5) == (20.0, 90.0, 30.0, -90.0)
        assert np.allclose(dev.physical()[0], [20, 90, 30, -90])
    finally:
        stop()
        dev.shutdown()


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="POSIX pty")
def test_pty_transport():
    dev = sim.SimGrbl(axes="XYZA", limits=sim.GONIO_LIMITS, rates=sim.GONIO_RATES, speed=100)
    path, stop = sim.serve_pty(dev)
    try:
        with _driver(path) as d:                    # a device path, exactly like /dev/ttyACM0
            d.soft_reset()
            assert d.version == "1.1h"
            d.home()
            assert d.move([1, 2, 3, 4], timeout=5) == (1.0, 2.0, 3.0, 4.0)
    finally:
        stop()
        dev.shutdown()


def test_port_that_does_not_open():
    from btf_addon.capture.ports import open_port
    with pytest.raises(BTFError, match="does not open"):
        open_port("/dev/does-not-exist-btf")
    with pytest.raises(BTFError, match="does not open"):
        open_port("sim://grbl?faults=fire")
    with pytest.raises(BTFError, match="does not open"):
        open_port("socket://127.0.0.1:1")


# -- line protocol -----------------------------------------------------------------------------------

def test_line_protocol_dome():
    from btf_addon.capture.rigctl import LineDriver, LineError
    url = "sim://dome?leds=20&speed=100&rig=dome1"
    d = LineDriver(url, timeout=1.0).open()
    try:
        assert d.ident.startswith("dome simfw-1.0 leds=20")
        assert d.send("LED 7") == ""
        assert sim.device_for_url(url).physical()[0]["led"] == 7
        d.send("ROT 90")
        d.send("WAIT")
        assert d.send("POS?").split() == ["90.000", "IDLE"]
        with pytest.raises(LineError) as e:
            d.send("LED 20")
        assert e.value.code == 3
        with pytest.raises(LineError) as e:
            d.send("FLY")
        assert e.value.code == 1
        d.send("LED OFF")
        assert sim.device_for_url(url).physical()[0]["led"] is None
    finally:
        d.close()


def test_rig_without_homing_switches_unlocks():
    from btf_addon.capture.rigctl import GrblRig
    url = "sim://grbl?speed=100&rig=nohome"
    dev = sim.device_for_url(url)
    dev.homing_enabled = False                 # $22=0: $H answers error:5
    logs = []
    rig = GrblRig(url, gonio_profile(), timeout=1.0, wake_delay=0.05, log=logs.append).open()
    try:
        rig.driver.send("G90 G0 X10")
        rig.driver.sync()
        rig.driver.soft_reset()                # no alarm: Idle, position kept
        rig.driver.needs_homing = True         # as after an alarm
        assert rig.goto([20.0, 0.0, 10.0, 0.0]) == (20.0, 0.0, 10.0, 0.0)
        assert any("$22=0" in m for m in logs)
    finally:
        rig.close()
