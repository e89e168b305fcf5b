"""The ``udp`` link's sockets: one opener for both ends of a robot's link address."""

from __future__ import annotations

import socket

__all__ = ["udp_socket"]


def udp_socket(robot_id: str, host: str, port: int, bind: bool) -> socket.socket:
    """A UDP socket on the robot's link address (host, port): bound to it (``bind``: the robot's
    end) or connected to it and non-blocking (the host's end).

    Raises
    ------
    OSError
        One line naming the robot and the address.
    """
    what = f"cannot bind UDP {host}:{port}" if bind else f"cannot open UDP link to {host}:{port}"
    try:
        family, kind, proto, _, addr = socket.getaddrinfo(host, port, 0, socket.SOCK_DGRAM)[0]
        sock = socket.socket(family, kind, proto)
    except OSError as e:
        raise OSError(f"robot {robot_id}: {what}: {e.strerror or e}") from None
    try:
        if bind:
            sock.bind(addr)
        else:
            sock.connect(addr)
            sock.setblocking(False)
    except OSError as e:
        sock.close()
        raise OSError(f"robot {robot_id}: {what}: {e.strerror or e}") from None
    return sock
