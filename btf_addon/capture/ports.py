"""Opening a rig's port: every port goes through ``serial.serial_for_url``.

Real ports (``/dev/ttyACM0``, ``COM3``), ``socket://127.0.0.1:PORT`` and the simulator
(``sim://grbl?…``, ``sim://dome?…``) all open the same way. The simulator's URL handler is this
package's ``protocol_sim`` module, found by pyserial through ``serial.protocol_handler_packages``
(the package name is taken from ``__package__``, so it also works inside the installed
extension, where the core is ``bl_ext.<repo>.btf_material.btf_addon``).
"""
from __future__ import annotations

from ..errors import BTFError


def register_sim_handler():
    """Make ``sim://`` URLs known to pyserial (idempotent)."""
    import serial
    if __package__ not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append(__package__)


def open_port(url, baudrate=115200, timeout=0.05):
    """An open pyserial port for ``url``; one BTFError naming the URL if it does not open.

    ``timeout`` is the read timeout of one ``read`` call (s): the drivers poll in short reads and
    keep their own deadlines.
    """
    import serial
    register_sim_handler()
    try:
        return serial.serial_for_url(url, baudrate=baudrate, timeout=timeout, write_timeout=2.0)
    except (serial.SerialException, OSError, ValueError) as e:
        raise BTFError(f"the port does not open ({e})", url) from None


def close_port(ser):
    """Close a pyserial port, quietly: a port that is already gone (unplugged, a dropped socket, a
    simulator that disconnected) raises on close, and closing is what a driver does while
    recovering from exactly that. ``None`` is fine. Returns None, for ``self.ser = close_port(self.ser)``."""
    if ser is not None:
        try:
            ser.close()
        except Exception:
            pass
    return None


def pop_line(buf):
    """Take the next line off ``buf`` (a bytearray of received bytes).

    Returns ``None`` when no complete line is there yet, ``""`` for a blank line or line noise (bytes that
    are not printable ASCII: a cable, a board booting; never a response, never fatal), else the line
    without its ``\r``/blanks. ``(text, garbage)``: ``garbage`` is how many noise bytes were dropped.
    """
    nl = buf.find(b"\n")
    if nl < 0:
        return None, 0
    raw = bytes(buf[:nl]).strip(b"\r \t")
    del buf[:nl + 1]
    try:
        line = raw.decode("ascii")
    except UnicodeDecodeError:
        return "", len(raw)
    if not line.isprintable():
        return "", len(raw)
    return line, 0
