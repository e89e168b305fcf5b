"""The ``kobuki`` link's robot side: a Kobuki driven by ``robot-bridge agent`` on the robot.

The agent serves the UDP link (:mod:`robot_bridge.links.udp.robot`) and hands
each accepted frame to its base; :class:`KobukiBase` is that base for a
Kobuki: wheel speeds become Base Control packets through a
:class:`~robot_bridge.links.kobuki.driver.KobukiDriver`, repeated at least
every 0.1 s, and the reply's odometry is the encoders'.
"""

from __future__ import annotations

import threading
import time

from adp_service.config import Config, RobotConfig
from adp_service.core.plant import DiffDrive
from adp_service.runtime import EventLog, RejectLog

from ..base import odometry_fields
from ..udp.codec import Command
from .driver import KobukiDriver, kobuki_driver_for

__all__ = ["KobukiBase", "open_kobuki_base"]


class KobukiBase:
    """A Kobuki driven by the agent: wheel-speed frames in, Base Control packets out.

    Parameters
    ----------
    driver : KobukiDriver
        Connected; its :meth:`~KobukiDriver.poll` runs in :meth:`run`.
    drive : DiffDrive
        Geometry of the robot's wheel-speed commands (rad/s) to (v, w).
    log : EventLog
        Where write failures are reported (throttled by the driver's reconnect period).
    """

    name = "kobuki"

    def __init__(self, driver: KobukiDriver, drive: DiffDrive, log: EventLog):
        self.driver = driver
        self.drive = drive
        self.log = log
        self.write_errors = 0

    @property
    def where(self) -> str:
        """The driver's address (``serial /dev/kobuki``, ``tcp host:port``)."""
        return self.driver.name

    def close(self) -> None:
        """Close the driver's stream (after :meth:`halt`)."""
        self.driver.close()

    def state(self):
        return self.driver.state()

    def apply(self, cmd: Command) -> None:
        try:
            if cmd.stop:
                self.driver.stop()
            else:
                self.driver.command(*self.drive.from_wheels(cmd.w_left, cmd.w_right))
        except OSError:
            self.write_errors += 1  # kept and repeated once the driver reconnects

    def halt(self) -> None:
        try:
            self.driver.stop()
        except OSError:
            self.write_errors += 1

    def run(self, halt: threading.Event) -> None:
        """Thread body: the driver's feedback, resends and reconnects, until ``halt``."""
        while not halt.is_set():
            self.driver.poll(0.05)
            self.driver.expire(time.monotonic())

    def summary(self) -> dict:
        s = self.driver.state()
        return {
            "base": self.name,
            "address": self.driver.name,
            "feedback": self.driver.snapshot(),
            "sensors": self.driver.sensor_summary(),
            "write_errors": self.write_errors,
            "final_odometry": odometry_fields(s),
        }


def open_kobuki_base(
    cfg: Config, robot: RobotConfig, log: EventLog, rejects: RejectLog
) -> KobukiBase:
    """The agent's Kobuki on ``agent.device`` or ``agent.tcp``, connected.

    Raises
    ------
    OSError
        The serial port or TCP bridge cannot be opened (one line naming the robot).
    """
    key = (
        f"kobuki/{cfg.agent.device}"
        if cfg.agent.device is not None
        else f"kobuki/tcp/{cfg.agent.tcp}"
    )

    def on_reject(reason, detail):
        rejects.reject(key, reason, detail, robot=robot.id)

    def on_event(kind, text, level):
        log.log(kind, text, level=level, robot=robot.id)

    drv = kobuki_driver_for(
        f"robot {robot.id}",
        cfg.agent.device,
        cfg.agent.tcp,
        cfg.agent.baud,
        robot.drive,
        robot.limits,
        on_reject,
        on_event,
    )
    return KobukiBase(drv, robot.drive, log)
