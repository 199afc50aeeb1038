"""GRBL 1.1 (and 0.9 status reports) over serial: parsing and a send–response driver.

Protocol facts (grbl/grbl ``doc/markdown/interface.md``): every line sent gets exactly one
``ok`` or ``error:N``; everything else is a push message (``<…>`` status, the welcome
``Grbl 1.1h ['$' for help]``, ``ALARM:N``, ``[MSG:…]``, ``[GC:…]``, ``$n=v``). Real-time commands
are single bytes without newline: ``?`` status, ``~`` resume, ``!`` hold, ``0x18`` soft reset.
``ok`` means *parsed and queued*, not *done*: motion is waited for with ``G4 P0.01`` (its ``ok``
comes once the planner is empty) and confirmed with a ``?`` poll (≤ 5 Hz) until ``Idle``.

The driver uses send–response flow control (one line in flight), which makes a lost or late
``ok`` recoverable: after a timeout it waits out stragglers and resynchronises on ``$G``, whose
``[GC:…]`` report cannot be confused with a stale ``ok``. All motion is absolute (``G90``), so
re-sending a move whose ``ok`` was lost is harmless.
"""
from __future__ import annotations

import re
import time

from ..errors import BTFError
from .ports import close_port, pop_line

# grbl/grbl doc/csv/error_codes_en_US.csv (1.1)
ERROR_CODES = {
    1: "G-code words consist of a letter and a value. Letter was not found.",
    2: "Numeric value format is not valid or missing an expected value.",
    3: "Grbl '$' system command was not recognized or supported.",
    4: "Negative value received for an expected positive value.",
    5: "Homing cycle is not enabled via settings.",
    6: "Minimum step pulse time must be greater than 3usec.",
    7: "EEPROM read failed. Reset and restored to default values.",
    8: "Grbl '$' command cannot be used unless Grbl is IDLE.",
    9: "G-code locked out during alarm or jog state.",
    10: "Soft limits cannot be enabled without homing also enabled.",
    11: "Max characters per line exceeded. Line was not processed and executed.",
    12: "Grbl '$' setting value exceeds the maximum step rate supported.",
    13: "Safety door detected as opened and door state initiated.",
    14: "Build info or startup line exceeded EEPROM line length limit.",
    15: "Jog target exceeds machine travel. Command ignored.",
    16: "Jog command with no '=' or contains prohibited g-code.",
    17: "Laser mode requires PWM output.",
    20: "Unsupported or invalid g-code command found in block.",
    21: "More than one g-code command from same modal group found in block.",
    22: "Feed rate has not yet been set or is undefined.",
    23: "G-code command in block requires an integer value.",
    24: "Two G-code commands that both require the use of the XYZ axis words were detected in the block.",
    25: "A G-code word was repeated in the block.",
    26: "A G-code command implicitly or explicitly requires XYZ axis words in the block, but none were detected.",
    27: "N line number value is not within the valid range of 1 - 9,999,999.",
    28: "A G-code command was sent, but is missing some required P or L value words in the line.",
    29: "Grbl supports six work coordinate systems G54-G59. G59.1, G59.2, and G59.3 are not supported.",
    30: "The G53 G-code command requires either a G0 seek or G1 feed motion mode to be active.",
    31: "There are unused axis words in the block and G80 motion mode cancel is active.",
    32: "A G2 or G3 arc was commanded but there are no XYZ axis words in the selected plane to trace the arc.",
    33: "The motion command has an invalid target.",
    34: "Arc radius definition error.",
    35: "A G2 or G3 arc, traced with the offset definition, is missing the IJK offset word in the selected plane.",
    36: "There are unused, leftover G-code words that aren't used by any command in the block.",
    37: "The G43.1 dynamic tool length offset command cannot apply an offset to an axis other than its configured axis.",
    38: "Tool number greater than max supported value.",
}
# grbl/grbl doc/csv/alarm_codes_en_US.csv (1.1)
ALARM_CODES = {
    1: "Hard limit triggered. Machine position is likely lost due to sudden and immediate halt.",
    2: "G-code motion target exceeds machine travel. Machine position safely retained.",
    3: "Reset while in motion. Grbl cannot guarantee position. Lost steps are likely.",
    4: "Probe fail. The probe is not in the expected initial state before starting probe cycle.",
    5: "Probe fail. Probe did not contact the workpiece within the programmed travel.",
    6: "Homing fail. Reset during active homing cycle.",
    7: "Homing fail. Safety door was opened during active homing cycle.",
    8: "Homing fail. Cycle failed to clear limit switch when pulling off.",
    9: "Homing fail. Could not find limit switch within search distance.",
}
# alarms after which the machine position cannot be trusted: home again before moving
POSITION_LOST_ALARMS = {1, 3, 6, 7, 8, 9}

STATES = ("Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep")
RT_STATUS = b"?"
RT_RESUME = b"~"
RT_HOLD = b"!"
RT_RESET = b"\x18"
WELCOME_RE = re.compile(r"^Grbl (\d+\.\d+[a-z]?) \['\$' for help\]")
VER_RE = re.compile(r"^\[VER:([0-9][0-9.]*[a-z]?)[.:]")
_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)"


class GrblError(BTFError):
    """An ``error:N`` response: the line was not executed."""

    def __init__(self, code, line, url=None):
        self.code = code
        self.line = line
        super().__init__(f"GRBL refused {line!r}: error:{code} ({ERROR_CODES.get(code, 'unknown error')})", url)


class GrblAlarm(BTFError):
    """An ``ALARM:N`` push message: motion stopped, G-code is locked until reset/unlock."""

    def __init__(self, code, url=None):
        self.code = code
        super().__init__(f"GRBL ALARM:{code} ({ALARM_CODES.get(code, 'unknown alarm')})", url)


class GrblTimeout(BTFError):
    """No response within the deadline (a lost ``ok``, a stalled or silent controller)."""


class GrblDisconnected(BTFError):
    """The port went away (USB unplugged, socket closed)."""


class GrblReset(BTFError):
    """The controller rebooted on its own (welcome line mid-session): its position is not trusted."""


# ---------------------------------------------------------------------------
# parsing
# ---------------------------------------------------------------------------

def classify(line):
    """Kind of one received line (stripped): 'ok', 'error', 'alarm', 'status', 'welcome', 'msg',
    'feedback' (other ``[…]``), 'setting' (``$n=v``), 'startup' (``>…:ok``) or 'unknown'."""
    if line == "ok":
        return "ok"
    if line.startswith("error:"):
        return "error"
    if line.startswith("ALARM:"):
        return "alarm"
    if line.startswith("<") and line.endswith(">"):
        return "status"
    if WELCOME_RE.match(line):
        return "welcome"
    if line.startswith("[MSG:") and line.endswith("]"):
        return "msg"
    if line.startswith("[") and line.endswith("]"):
        return "feedback"
    if re.match(r"^\$\d+=", line) or re.match(r"^\$N\d=", line):
        return "setting"
    if line.startswith(">") and line.endswith(":ok"):
        return "startup"
    return "unknown"


def parse_code(line):
    """N of ``error:N`` / ``ALARM:N`` (None if not a number, e.g. 0.9's ``error: Bad number format``)."""
    m = re.match(r"^(?:error|ALARM):\s*(\d+)$", line)
    return int(m.group(1)) if m else None


def _floats(text):
    return tuple(float(t) for t in text.split(","))


def parse_status(line):
    """Parse a status report, 1.1 (``<Idle|MPos:1.000,2.000,3.000|FS:0,0|WCO:…>``) or
    0.9 (``<Idle,MPos:1.000,2.000,3.000,WPos:1.000,2.000,3.000>``).

    Returns a dict: ``state`` (one of STATES), ``substate`` (int or None, e.g. Hold:1),
    ``mpos``/``wpos``/``wco`` (tuples of floats or None; MPos = WPos + WCO fills the missing one
    where WCO is known), ``fields`` (other fields as raw strings), ``format`` ('1.1' or '0.9').
    Raises ValueError for anything else.
    """
    if not (line.startswith("<") and line.endswith(">")):
        raise ValueError(f"not a status report: {line!r}")
    body = line[1:-1]
    out = {"mpos": None, "wpos": None, "wco": None, "fields": {}}
    if "|" in body or "," not in body:
        fmt = "1.1"
        parts = body.split("|")
        state = parts[0]
        for p in parts[1:]:
            key, _, val = p.partition(":")
            out["fields"][key] = val
    else:
        fmt = "0.9"
        # 0.9: state first, then KEY:v,v,v groups separated by commas; a group's values are the
        # numbers up to the next KEY:
        state, _, rest = body.partition(",")
        for m in re.finditer(rf"([A-Za-z]+):((?:{_NUM})(?:,{_NUM})*)", rest):
            out["fields"][m.group(1)] = m.group(2)
    name, _, sub = state.partition(":")
    if name not in STATES:
        raise ValueError(f"unknown machine state {state!r} in {line!r}")
    try:
        for key in ("MPos", "WPos", "WCO"):
            if key in out["fields"]:
                out[key.lower()] = _floats(out["fields"].pop(key))
    except ValueError:
        raise ValueError(f"bad coordinates in {line!r}") from None
    if out["wco"] is not None:
        if out["mpos"] is None and out["wpos"] is not None:
            out["mpos"] = tuple(w + o for w, o in zip(out["wpos"], out["wco"]))
        elif out["wpos"] is None and out["mpos"] is not None:
            out["wpos"] = tuple(m - o for m, o in zip(out["mpos"], out["wco"]))
    out.update(state=name, substate=int(sub) if sub.isdigit() else None, format=fmt)
    return out


def format_move(target, axes, rapid=True, decimals=3):
    """``G90 G0 X… Y…`` for ``target`` (sequence of floats in axis order ``axes``, e.g. 'XYZA')."""
    words = " ".join(f"{a}{v:.{decimals}f}" for a, v in zip(axes, target))
    return f"G90 {'G0' if rapid else 'G1'} {words}"


# ---------------------------------------------------------------------------
# driver
# ---------------------------------------------------------------------------

class GrblDriver:
    """Send–response GRBL client over any pyserial URL.

    Parameters
    ----------
    url : str
        Port or URL (``/dev/ttyACM0``, ``socket://127.0.0.1:PORT``, ``sim://grbl?…``).
    axes : str
        Axis letters in the order positions are given (``XYZ`` or ``XYZA``).
    timeout : float
        Seconds to wait for the ``ok`` of an ordinary line.
    home_timeout : float
        Seconds to wait for ``$H`` (homing runs for up to minutes on a real rig).
    wake_delay : float
        Wait after the wake-up ``\\r\\n\\r\\n`` (2 s for an Arduino that resets on open).
    poll_hz : float
        Status polling rate while waiting for Idle (GRBL recommends at most 5 Hz).
    log : callable(str) or None
        Receives every push message and every recovery step.
    """

    def __init__(self, url, axes="XYZ", timeout=5.0, home_timeout=120.0, wake_delay=2.0, poll_hz=5.0,
                 baudrate=115200, log=None, opener=None):
        if poll_hz > 5.0:
            raise BTFError(f"status polling at {poll_hz} Hz: GRBL asks for at most 5 Hz")
        self.url = url
        self.axes = axes
        self.timeout = timeout
        self.home_timeout = home_timeout
        self.wake_delay = wake_delay
        self.poll_interval = 1.0 / poll_hz
        self.baudrate = baudrate
        self.log = log or (lambda msg: None)
        self._opener = opener
        self.ser = None
        self.version = None
        self.alarm = None            # code of the last ALARM not yet cleared
        self.needs_homing = False    # boot/alarm message said '$H'|'$X' to unlock, or position lost
        self.last_status = None
        self.messages = []           # every push message received, in order (bounded)
        self._buf = bytearray()
        self._last_poll = 0.0
        self._reset_seen = False
        self._inflight = None
        self._ok_seen = False
        self.stats = {"timeouts": 0, "resyncs": 0, "reconnects": 0, "alarms": 0, "garbage": 0,
                      "errors": 0, "lines": 0}

    # -- port ---------------------------------------------------------------
    def open(self):
        from .ports import open_port
        self.close()
        self.ser = (self._opener or open_port)(self.url, baudrate=self.baudrate)
        self._buf.clear()
        self.wake()
        return self

    def close(self):
        self.ser = close_port(self.ser)

    def __enter__(self):
        return self.open() if self.ser is None else self

    def __exit__(self, *exc):
        self.close()

    def _write(self, data):
        import serial
        if self.ser is None:
            raise GrblDisconnected("the port is not open", self.url)
        try:
            self.ser.write(data)
            self.ser.flush()
        except (serial.SerialException, OSError) as e:
            raise GrblDisconnected(f"write failed ({e})", self.url) from None

    def _read_line(self, deadline):
        """The next non-empty line (str) or None at the deadline; handles push messages."""
        import serial
        while True:
            line, noise = pop_line(self._buf)
            if noise:
                self.stats["garbage"] += 1
                self.log(f"ignored {noise} garbage bytes")
            if line:
                return line
            if line is not None:
                continue
            if time.monotonic() >= deadline:
                return None
            if self.ser is None:
                raise GrblDisconnected("the port is not open", self.url)
            try:
                chunk = self.ser.read(max(1, self.ser.in_waiting))
            except (serial.SerialException, OSError, TypeError, AttributeError) as e:
                raise GrblDisconnected(f"read failed ({e})", self.url) from None
            if chunk:
                self._buf += chunk
                if len(self._buf) > 1 << 16:   # a babbling device: keep the tail only
                    self.stats["garbage"] += 1
                    del self._buf[:-256]

    def _push(self, line, kind):
        """Handle a push message; returns True if it was one."""
        if kind == "status":
            try:
                self.last_status = parse_status(line)
            except ValueError:
                self.stats["garbage"] += 1
                self.log(f"ignored malformed status {line!r}")
            return True
        self.messages.append(line)
        del self.messages[:-200]
        if kind == "welcome":
            self.version = WELCOME_RE.match(line).group(1)
            self._reset_seen = True
            self.log(f"controller: {line}")
            return True
        if kind == "alarm":
            self.alarm = parse_code(line) or 0
            self.stats["alarms"] += 1
            if self.alarm in POSITION_LOST_ALARMS:
                self.needs_homing = True
            self.log(f"{line}: {ALARM_CODES.get(self.alarm, 'unknown alarm')}")
            return True
        if kind == "msg":
            if "'$H'|'$X' to unlock" in line or "Reset to continue" in line:
                self.needs_homing = self.needs_homing or "'$H'" in line
            self.log(line)
            return True
        if kind in ("feedback", "setting", "startup"):
            return True
        if kind == "unknown":
            self.stats["garbage"] += 1
            self.log(f"ignored unexpected line {line[:60]!r}")
            return True
        return False

    # -- session ----------------------------------------------------------------
    def wake(self):
        """Wake-up: ``\\r\\n\\r\\n``, wait, read what came (the welcome), flush the rest."""
        self._write(b"\r\n\r\n")
        deadline = time.monotonic() + self.wake_delay
        while True:
            line = self._read_line(deadline)
            if line is None:
                break
            kind = classify(line)
            if kind not in ("ok", "error"):
                self._push(line, kind)
        try:
            self.ser.reset_input_buffer()
        except Exception:
            pass
        self._buf.clear()
        self._reset_seen = False
        if self.version is None:
            # no welcome: a serial-to-TCP bridge does not reset the board on connect (or the welcome came
            # late); GRBL 1.1 names itself in reply to $I ("[VER:1.1h.20190825:]")
            n = len(self.messages)
            try:
                self.send("$I")
            except (GrblError, GrblAlarm, GrblTimeout):
                pass
            for m in self.messages[n:]:
                v = VER_RE.match(m)
                if v:
                    self.version = v.group(1)
        st = self.status()
        if st["state"] == "Alarm":
            self.needs_homing = True if self.alarm is None or self.alarm in POSITION_LOST_ALARMS \
                else self.needs_homing
        return st

    def send(self, line, timeout=None, watch=False):
        """Send one line and wait for its ``ok``.

        ``watch``: while waiting (a ``G4`` behind a long move), poll ``?`` at ≤ poll_hz; once the
        machine has been Idle for ``self.timeout`` without the ``ok``, the response was lost
        (GrblTimeout) — no need to wait out the whole move timeout.
        Raises GrblError on ``error:N``, GrblAlarm if an ALARM arrives first, GrblReset if the
        controller rebooted, GrblTimeout if nothing answers within ``timeout``.
        """
        if "\n" in line or "\r" in line or len(line) > 80:
            raise BTFError(f"not one GRBL line (≤ 80 characters): {line[:90]!r}")
        timeout = self.timeout if timeout is None else timeout
        self.alarm = None
        self._write(line.encode("ascii") + b"\n")
        self.stats["lines"] += 1
        deadline = time.monotonic() + timeout
        self._inflight, self._ok_seen = line, False
        idle_since = None
        try:
            while True:
                if self._ok_seen:
                    return
                now = time.monotonic()
                resp = self._read_line(min(deadline, now + self.poll_interval) if watch else deadline)
                if resp is None:
                    if time.monotonic() >= deadline:
                        self.stats["timeouts"] += 1
                        raise GrblTimeout(f"no response to {line!r} within {timeout:g} s", self.url)
                    self._last_poll = time.monotonic()
                    st = self.status()                   # an ok arriving meanwhile sets _ok_seen
                    if self._ok_seen:
                        return
                    if st["state"] == "Alarm":
                        raise GrblAlarm(self.alarm or 0, self.url)
                    if st["state"] == "Idle":
                        idle_since = idle_since or time.monotonic()
                        if time.monotonic() - idle_since > self.timeout:
                            self.stats["timeouts"] += 1
                            raise GrblTimeout(f"Idle but no response to {line!r}: the ok was lost", self.url)
                    else:
                        idle_since = None
                    continue
                kind = classify(resp)
                if kind == "ok":
                    return
                if kind == "error":
                    self.stats["errors"] += 1
                    raise GrblError(parse_code(resp), line, self.url)
                self._push(resp, kind)
                if kind == "alarm":
                    raise GrblAlarm(self.alarm, self.url)
                if kind == "welcome":
                    raise GrblReset(f"the controller reset while {line!r} was pending", self.url)
        finally:
            self._inflight = None

    def status(self, timeout=None):
        """Send ``?`` once and return the parsed report (see :meth:`wait_idle` for the rate)."""
        timeout = self.timeout if timeout is None else timeout
        self.last_status = None
        self._write(RT_STATUS)
        deadline = time.monotonic() + timeout
        while True:
            resp = self._read_line(deadline)
            if resp is None:
                self.stats["timeouts"] += 1
                raise GrblTimeout(f"no status report within {timeout:g} s", self.url)
            kind = classify(resp)
            if kind == "ok" and self._inflight is not None:
                self._ok_seen = True      # the answer to the line being watched (send(watch=True))
                continue
            if kind == "error" and self._inflight is not None:
                raise GrblError(parse_code(resp), self._inflight, self.url)
            if kind in ("ok", "error"):
                continue      # a straggler from an earlier line (after a timeout): already accounted
            self._push(resp, kind)
            if kind == "alarm":
                raise GrblAlarm(self.alarm, self.url)
            if kind == "welcome":
                raise GrblReset("the controller reset during a status poll", self.url)
            if self.last_status is not None:
                return self.last_status

    def wait_idle(self, timeout):
        """Poll ``?`` until the state is Idle; returns the report.

        The first poll goes at once (after ``G4 P0.01`` the machine is normally Idle already);
        further polls of the same wait are at least ``1/poll_hz`` apart.
        """
        deadline = time.monotonic() + timeout
        first = True
        while True:
            if not first:
                # repeated polls at most poll_hz (≤ 5 Hz): status reports cost the controller cycles
                wait = self._last_poll + self.poll_interval - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            first = False
            self._last_poll = time.monotonic()
            st = self.status()
            if st["state"] == "Idle":
                return st
            if st["state"] == "Alarm":
                raise GrblAlarm(self.alarm or 0, self.url)
            if time.monotonic() > deadline:
                self.stats["timeouts"] += 1
                raise GrblTimeout(f"still {st['state']} after {timeout:g} s", self.url)

    def sync(self, timeout=None):
        """``G4 P0.01``: its ``ok`` arrives once every queued motion has finished."""
        self.send("G4 P0.01", timeout, watch=True)

    def resync(self, settle=None):
        """After a timeout: discard late responses, then send ``$G`` and wait for its ``[GC:…]`` + ``ok``.

        A stale ``ok`` cannot pass for the answer: only an ``ok`` after the ``[GC:…]`` report counts.
        """
        self.stats["resyncs"] += 1
        settle = min(0.5 * self.timeout, 0.5) if settle is None else settle
        end = time.monotonic() + settle
        while self._read_line(end) is not None:
            pass
        for _attempt in range(3):
            self._write(b"$G\n")
            deadline = time.monotonic() + self.timeout
            got_gc = False
            while True:
                resp = self._read_line(deadline)
                if resp is None:
                    break
                kind = classify(resp)
                if kind == "feedback" and resp.startswith("[GC:"):
                    got_gc = True
                elif kind == "ok" and got_gc:
                    return
                elif kind == "error" and got_gc is False and parse_code(resp) == 9:
                    return     # $G is allowed in alarm; an error:9 here still proves we are in step
                elif kind not in ("ok", "error", "feedback"):
                    self._push(resp, kind)
                    if kind == "welcome":
                        raise GrblReset("the controller reset during resync", self.url)
        raise GrblTimeout("the controller does not answer $G (resync failed)", self.url)

    def home(self):
        """``$H`` with the long timeout; clears ``needs_homing``."""
        self.log("homing ($H)")
        self.send("$H", timeout=self.home_timeout)
        self.needs_homing = False
        self.alarm = None

    def unlock(self):
        """``$X``: leave Alarm without homing (only where the position is known to be good)."""
        self.send("$X")
        self.alarm = None

    def soft_reset(self, timeout=None):
        """Ctrl-X: stops motion at once (the abort); waits for the welcome line."""
        self._write(RT_RESET)
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            resp = self._read_line(deadline)
            if resp is None:
                raise GrblTimeout("no welcome line after Ctrl-X", self.url)
            kind = classify(resp)
            if kind in ("ok", "error"):
                continue
            self._push(resp, kind)
            if kind == "welcome":
                break
        # the boot messages ([MSG:'$H'|'$X' to unlock]) follow the welcome
        end = time.monotonic() + min(0.2, self.timeout)
        while (resp := self._read_line(end)) is not None:
            kind = classify(resp)
            if kind not in ("ok", "error"):
                self._push(resp, kind)
        self._reset_seen = False

    def abort(self):
        """Abort the capture at once: Ctrl-X to the rig (never raises; the port may be gone)."""
        try:
            self._write(RT_RESET)
        except BTFError:
            pass

    # -- motion ----------------------------------------------------------------
    def move(self, target, timeout):
        """Move to absolute ``target`` (floats, axis order) and wait until it is reached.

        ``G90 G0 …``, then ``G4 P0.01`` (its ``ok`` = motion done), then ``?`` polls until Idle.
        Returns the final machine position (tuple). Raises GrblTimeout/GrblAlarm/GrblError/
        GrblDisconnected/GrblReset for the caller's recovery, or BTFError if the controller
        reports Idle somewhere else than the target.
        """
        self.send(format_move(target, self.axes))
        self.sync(timeout=timeout)
        st = self.wait_idle(timeout)
        pos = st["mpos"] if st["mpos"] is not None else st["wpos"]
        if pos is None or len(pos) < len(target):
            raise BTFError(f"status report has no position for {len(target)} axes: {st}", self.url)
        err = max(abs(p - t) for p, t in zip(pos, target))
        if err > 0.01:
            raise GrblPositionError(f"Idle at {pos}, commanded {tuple(target)} (off by {err:.3f})", self.url)
        return tuple(pos[:len(target)])


class GrblPositionError(BTFError):
    """Idle, but not where commanded (a move whose line was lost)."""
