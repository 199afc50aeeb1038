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
