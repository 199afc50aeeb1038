"""pyserial URL handler for ``sim://…``: the simulated rig of :mod:`.sim` as a serial port.

pyserial finds it as ``<package>.protocol_sim`` once :func:`.ports.register_sim_handler` has
added this package to ``serial.protocol_handler_packages``. Opening the port "plugs the cable in"
(the simulated board reboots, as an Arduino does on DTR); a ``disconnect`` fault makes reads and
writes raise ``SerialException`` until the port is opened again.
"""
from __future__ import annotations

import time

from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from .sim import SimDisconnected, device_for_url


class Serial(SerialBase):
    """A serial port whose other end is a simulated device."""

    def open(self):
        if self.is_open:
            raise SerialException("Port is already open.")
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        try:
            self.device = device_for_url(self._port)
        except Exception as e:   # BTFError with the reason: pyserial callers expect SerialException
            raise SerialException(str(e)) from None
        self._conn = self.device.connect()
        self.is_open = True

    def close(self):
        if self.is_open:
            self.is_open = False
            self._conn.close()
        super().close()

    def _reconfigure_port(self):
        pass

    def _check(self):
        if not self.is_open:
            raise PortNotOpenError()

    @property
    def in_waiting(self):
        self._check()
        try:
            return self._conn.in_waiting
        except SimDisconnected as e:
            raise SerialException(str(e)) from None

    def read(self, size=1):
        self._check()
        out = bytearray()
        end = None if self._timeout is None else time.monotonic() + self._timeout
        try:
            while len(out) < size:
                left = None if end is None else max(0.0, end - time.monotonic())
                chunk = self._conn.read(size - len(out), left)
                if not chunk:
                    break
                out += chunk
                if end is not None and time.monotonic() >= end:
                    break
        except SimDisconnected as e:
            if out:
                return bytes(out)
            raise SerialException(str(e)) from None
        return bytes(out)

    def write(self, data):
        self._check()
        try:
            self._conn.write(bytes(data))
        except SimDisconnected as e:
            raise SerialException(str(e)) from None
        return len(data)

    def flush(self):
        self._check()

    def reset_input_buffer(self):
        self._check()
        self._conn.reset_input()

    def reset_output_buffer(self):
        self._check()

    def _update_dtr_state(self):
        pass

    def _update_rts_state(self):
        pass

    def _update_break_state(self):
        pass

    @property
    def cts(self):
        return True

    @property
    def dsr(self):
        return True

    @property
    def ri(self):
        return False

    @property
    def cd(self):
        return True
