"""A byte stream to a serial device: a serial port (pyserial) or a serial-over-TCP bridge.

:func:`open_stream` returns a :class:`ByteStream` over either; both are read
without blocking after ``select`` says there is data, and written with a
short timeout so a peer that stopped reading cannot hang the caller.  Every
failure is an ``OSError`` whose message is one line naming the address.
"""

from __future__ import annotations

import select
import socket

__all__ = ["ByteStream", "open_stream", "describe"]

_WRITE_TIMEOUT = 0.2  # s: a write that cannot complete by then fails (the peer stopped reading)


def describe(device: str | None, tcp: str | None) -> str:
    """``serial /dev/ttyUSB0`` or ``tcp host:port``: the address as logs and counters name it."""
    return f"serial {device}" if device is not None else f"tcp {tcp}"


class ByteStream:
    """An open serial port or TCP connection.

    Use :func:`open_stream`.  ``fileno`` allows ``select``; :meth:`read`
    returns what is there without blocking; :meth:`write` sends all or
    raises; :meth:`close` is idempotent.
    """

    def __init__(self, name: str, sock: socket.socket | None = None, port=None):
        self.name = name
        self._sock = sock
        self._port = port

    def fileno(self) -> int:
        return self._sock.fileno() if self._sock is not None else self._port.fileno()

    def wait(self, timeout: float) -> bool:
        """True when bytes (or an end of stream) are there to read within ``timeout`` s."""
        try:
            return bool(select.select([self], [], [], max(0.0, timeout))[0])
        except (OSError, ValueError):  # closed under us: let read() say so
            return True

    def read(self, n: int = 4096) -> bytes:
        """The bytes available now (possibly none).

        Raises
        ------
        EOFError
            The peer closed the connection (TCP) or the device went away.
        OSError
            Any other read failure.
        """
        if self._sock is not None:
            try:
                data = self._sock.recv(n, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return b""
            if not data:
                raise EOFError(f"{self.name}: connection closed by the peer")
            return data
        import serial

        try:
            waiting = self._port.in_waiting
            return self._port.read(min(n, waiting)) if waiting else b""
        except serial.SerialException as e:
            raise EOFError(f"{self.name}: {e}") from None

    def write(self, data: bytes) -> None:
        """Send all of ``data`` within the write timeout, or raise ``OSError``."""
        if self._sock is not None:
            try:
                self._sock.sendall(data)
            except TimeoutError:
                raise OSError(f"{self.name}: write timed out (the peer is not reading)") from None
            return
        import serial

        try:
            n = self._port.write(data)
        except serial.SerialTimeoutException:
            raise OSError(f"{self.name}: write timed out") from None
        except serial.SerialException as e:
            raise OSError(f"{self.name}: {e}") from None
        if n != len(data):
            raise OSError(f"{self.name}: wrote {n} of {len(data)} bytes")

    def close(self) -> None:
        for h in (self._sock, self._port):
            if h is not None:
                try:
                    h.close()
                except OSError:
                    pass


def _host_port(tcp: str) -> tuple[str, int]:
    host, _, port = tcp.rpartition(":")
    try:
        p = int(port)
    except ValueError:
        raise OSError(f"tcp {tcp}: not host:port") from None
    if not host or not 0 < p < 65536:
        raise OSError(f"tcp {tcp}: not host:port")
    return host.strip("[]"), p


def open_stream(
    device: str | None = None,
    tcp: str | None = None,
    baud: int = 115200,
    connect_timeout: float = 2.0,
) -> ByteStream:
    """Open a serial port (8N1 at ``baud``, exclusive) or a TCP connection to a serial bridge.

    Parameters
    ----------
    device : str, optional
        Serial device path (e.g. ``/dev/kobuki``, ``/dev/ttyUSB0``).
    tcp : str, optional
        ``host:port`` of a serial-over-TCP bridge (e.g. ser2net in raw mode).
    baud : int
        Serial baud rate (the Kobuki's is 115200); ignored for TCP.
    connect_timeout : float
        Seconds to wait for the TCP connection.

    Raises
    ------
    OSError
        One line naming the address: no such device, permission denied, port
        busy (another program has it), connection refused, timed out.
    ValueError
        Neither or both of ``device`` and ``tcp``.
    """
    if (device is None) == (tcp is None):
        raise ValueError("open_stream needs exactly one of device or tcp")
    name = describe(device, tcp)
    if tcp is not None:
        host, port = _host_port(tcp)
        try:
            sock = socket.create_connection((host, port), timeout=connect_timeout)
        except TimeoutError:
            raise OSError(f"{name}: connection timed out after {connect_timeout:g} s") from None
        except OSError as e:
            raise OSError(f"{name}: {e.strerror or e}") from None
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(_WRITE_TIMEOUT)
        return ByteStream(name, sock=sock)
    try:
        import serial
    except ImportError:
        raise OSError(f"{name}: pyserial is not installed (pip install pyserial)") from None
    try:
        port = serial.Serial(
            device,
            baudrate=baud,
            bytesize=serial.EIGHTBITS,
            parity=serial.PARITY_NONE,
            stopbits=serial.STOPBITS_ONE,
            timeout=0,
            write_timeout=_WRITE_TIMEOUT,
            exclusive=True,
        )
    except serial.SerialException as e:
        if "exclusively lock" in str(e):
            err = "busy: another program has the port open"
        elif isinstance(e.__context__, OSError) and e.__context__.strerror:
            err = e.__context__.strerror
        else:
            err = str(e)
        raise OSError(f"{name}: {err}") from None
    return ByteStream(name, port=port)
