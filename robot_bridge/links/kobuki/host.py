"""The ``kobuki`` link's host side: the bridge drives a Kobuki base over its own serial protocol.

``robots.link``: ``device`` (a serial port, ``baud`` 115200 8N1) or ``tcp``
(``host:port`` of a serial-over-TCP bridge).  Each frame becomes one Base
Control packet (:mod:`robot_bridge.links.kobuki.codec`); the channel's keepalive and
this link's :attr:`max_silence` keep a packet going out at least every
0.1 s, and the driver repeats the current one on its own too.  After
``bridge.cmd_timeout`` the channel's frames are zero-speed stops, repeated.

What comes back is the base's 50 Hz feedback: ``acked`` counts its packets,
``lost`` the ones missing (from the base's millisecond timestamps, and from
silence), the ``rtt_ms_*`` fields hold the feedback period (a round trip
cannot be measured on this protocol) and ``measure`` says so.  Odometry is
from the wheel encoders.  A packet with a bad checksum or malformed
sub-payload is rejected and counted under ``kobuki/{device}`` or
``kobuki/tcp/{host:port}``.
"""

from __future__ import annotations

from adp_service.config import RobotConfig

from ..base import Frame, RobotLink, odometry_fields
from .byte_stream import describe
from .driver import kobuki_driver_for

__all__ = ["KobukiLink", "open_link"]

_NOTE_INTERVAL = 10.0


class KobukiLink(RobotLink):
    """The bridge's end of one Kobuki base's serial link.

    Parameters
    ----------
    robot : RobotConfig
        Id, ``link.device``/``link.tcp``/``link.baud``, drive geometry, limits.
    rejects : RejectLog
        Counts feedback (``ok``) and refused packets under :attr:`key`.

    Raises
    ------
    OSError
        The port or TCP bridge cannot be opened.
    """

    kind = "kobuki"
    max_silence = 0.1

    def __init__(self, robot: RobotConfig, rejects):
        lk = robot.link
        self.id = robot.id
        self.key = f"kobuki/{lk.device}" if lk.device is not None else f"kobuki/tcp/{lk.tcp}"
        self.rejects = rejects
        self._addr = describe(lk.device, lk.tcp)

        def on_reject(reason, detail):
            rejects.reject(self.key, reason, detail, robot=robot.id)

        def on_event(kind, text, level):
            if level == "info":
                rejects.log.log(kind, text, robot=robot.id)
            else:
                rejects.note(kind, self.key, kind, text, robot.id, interval=_NOTE_INTERVAL)

        self.driver = kobuki_driver_for(
            f"robot {robot.id}",
            lk.device,
            lk.tcp,
            lk.baud,
            robot.drive,
            robot.limits,
            on_reject,
            on_event,
        )
        self._acked = 0

    def describe(self) -> str:
        return f"kobuki {self._addr}"

    def send(self, frame: Frame) -> None:
        if frame.stop:
            self.driver.stop()
        else:
            self.driver.command(frame.v, frame.w)

    def poll(self, timeout: float) -> None:
        self.driver.poll(timeout)
        acked = self.driver.meter.acked
        for _ in range(acked - self._acked):
            self.rejects.counters.ok(self.key)
        self._acked = acked

    def expire(self, now: float) -> None:
        self.driver.expire(now)

    def snapshot(self) -> dict:
        out = self.driver.snapshot()
        out["reconnects"] = self.driver.reconnects
        out["connected"] = self.driver.connected
        return out

    def odometry(self) -> dict | None:
        d = self.driver
        sensors = d.sensor_summary()
        if sensors is None:
            return None
        s = d.state()
        return {
            "robot_time": d.sensors_time,
            **odometry_fields(s),
            "watchdog": False,
            "stopped": d.stopped,
            "sensors": sensors,
        }

    def close(self) -> None:
        self.driver.close()


def open_link(robot: RobotConfig, bridge, run_dir, rejects, session=None) -> KobukiLink:
    """The registry's opener (:data:`robot_bridge.links.base.KINDS`)."""
    return KobukiLink(robot, rejects)
