"""``robot-bridge agent``: the robot end of the UDP link, on the robot's onboard computer.

It serves the UDP link of ``agent.robot`` on ``agent.listen``:<the robot's
``link.port``>, checks every frame with the robot's key
(:mod:`robot_bridge.agent_link`: tag, robot id, replay window), and drives a
base:

* ``agent.base = "kobuki"``: a Kobuki over its serial port ``agent.device``
  or a serial-over-TCP bridge ``agent.tcp`` (:mod:`robot_bridge.kobuki_driver`);
  wheel speeds become Base Control packets, repeated at least every 0.1 s;
  replies carry the odometry of the base's encoders;
* ``agent.base = "sim"``: the sim robot's simulated base (no motion capture).

The agent stops the base itself when no valid frame arrived for
``agent.cmd_timeout`` seconds (its own watchdog; replies then carry the
watchdog flag until frames return), and on SIGINT/SIGTERM/SIGHUP, before writing
``{run_dir}/agent-stats.json``.  It needs no Zenoh: its events go to
``{run_dir}/events.jsonl`` and, for warnings, stderr.

The sim robot (:mod:`sim_robot.node`) runs the same :class:`RobotEnd` and
watchdog with a simulated base behind them, plus a motion-capture feed.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

from adp_service.config import Config, ConfigError, RobotConfig
from adp_service.core.plant import DiffDrive
from adp_service.runtime import Counters, EventLog, Node, RejectLog

from .agent_link import Agent, bind_link_socket, serve
from .kobuki_driver import KobukiDriver
from .link import Command, resolve_key

__all__ = ["RobotEnd", "KobukiBase", "run_watchdog", "agent_robot", "run_agent", "STATS_FILE"]

STATS_FILE = "agent-stats.json"
_WATCHDOG_PERIOD = 0.01  # s between watchdog checks


class RobotEnd:
    """One robot's end of the UDP link: the :class:`Agent` in front of a base.

    Parameters
    ----------
    robot_id : str
        The robot this end answers for.
    key : bytes
        Its link key.
    cmd_timeout : float
        The watchdog: no valid frame for this long (s) and the base is halted.
    base
        What is driven: ``state()`` (odometry fields, see
        :mod:`robot_bridge.agent_link`), ``apply(Command)``, ``halt()``,
        ``summary() -> dict``.
    link_key : str
        Counter key of the frames received (``udp/{host}:{port}``).
    log, counters, rejects
        The node's event log, counters and throttled reject log.
    """

    def __init__(self, robot_id: str, key: bytes, cmd_timeout: float, base, link_key: str, log: EventLog,
                 counters: Counters, rejects: RejectLog):
        self.id = robot_id
        self.agent = Agent(robot_id, key, cmd_timeout)
        self.base = base
        self.link_key = link_key
        self.log, self.counters, self.rejects = log, counters, rejects

    def _apply(self, cmd: Command) -> None:
        self.counters.ok(self.link_key)
        self.base.apply(cmd)

    def _on_reject(self, e, addr) -> None:
        self.rejects.reject(self.link_key, e.reason, f"{e.detail} (from {addr[0]}:{addr[1]})", robot=self.id)

    def serve(self, sock, halt: threading.Event) -> None:
        """Thread body: frames from ``sock`` to the base, replies back, until ``halt``."""
        serve(self.agent, sock, self.base.state, self._apply, halt, self._on_reject)

    def watchdog(self, mono: float) -> bool:
        """Halt the base once when no valid frame came within the timeout at monotonic ``mono`` (s)."""
        if not self.agent.watchdog(mono):
            return False
        self.base.halt()
        self.log.log("watchdog", f"no valid frame for {self.agent.cmd_timeout} s: robot stopped itself",
                     level="warn", robot=self.id)
        return True

    def last_valid(self) -> float | None:
        """Monotonic arrival of the last accepted frame (s), or None."""
        with self.agent.lock:
            return self.agent.last_valid_mono

    def summary(self) -> dict:
        """The agent's counts and latency with the base's own summary, JSON-ready."""
        out = self.agent.summary()
        out.update(self.base.summary())
        return out


def run_watchdog(ends: list[RobotEnd], halt: threading.Event, period: float = _WATCHDOG_PERIOD) -> None:
    """Thread body: check every end's watchdog each ``period`` s until ``halt``."""
    while not halt.wait(period):
        now = time.monotonic()
        for e in ends:
            e.watchdog(now)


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
        return {"base": self.name, "address": self.driver.name, "feedback": self.driver.snapshot(),
                "sensors": self.driver.sensor_summary(), "write_errors": self.write_errors,
                "final_odometry": {"x": s.odom_x, "y": s.odom_y, "theta": s.odom_theta, "pos_left": s.pos_left,
                                   "pos_right": s.pos_right}}


def agent_robot(cfg: Config) -> RobotConfig:
    """The robot ``agent.robot`` names, checked for the agent's use.

    Raises
    ------
    ConfigError
        ``agent.robot`` unset; its link not ``udp``; a kobuki base without
        exactly one of ``agent.device`` and ``agent.tcp``.
    """
    a = cfg.agent
    if a.robot is None:
        ids = [r.id for r in cfg.robots]
        raise ConfigError(f"agent.robot is not set: name the robot this agent serves, one of {ids} - at `$.agent`")
    robot = next(r for r in cfg.robots if r.id == a.robot)
    if robot.link.kind != "udp":
        raise ConfigError(f"agent.robot {robot.id!r} has a {robot.link.kind} link: the agent serves the udp link "
                          "- at `$.robots.link.kind`")
    if a.base == "kobuki" and (a.device is None) == (a.tcp is None):
        raise ConfigError("agent.base = 'kobuki' needs exactly one of agent.device (serial port) or agent.tcp "
                          "(host:port) - at `$.agent`")
    return robot


def _open_base(cfg: Config, robot: RobotConfig, log: EventLog, rejects: RejectLog):
    if cfg.agent.base == "sim":
        from sim_robot.physics import SimulatedRobot

        return SimulatedRobot(cfg, robot, 0)
    from .kobuki_link import kobuki_driver_for

    key = f"kobuki/{cfg.agent.device}" if cfg.agent.device is not None else f"kobuki/tcp/{cfg.agent.tcp}"

    def on_reject(reason, detail):
        rejects.reject(key, reason, detail, robot=robot.id)

    def on_event(kind, text, level):
        log.log(kind, text, level=level, robot=robot.id)

    drv = kobuki_driver_for(f"robot {robot.id}", cfg.agent.device, cfg.agent.tcp, cfg.agent.baud, robot.drive,
                            robot.limits, on_reject, on_event)
    return KobukiBase(drv, robot.drive, log)


def run_agent(cfg: Config, run_dir: Path, stop: threading.Event) -> int:
    """Serve ``agent.robot``'s UDP link and drive its base until ``stop`` is set.

    Parameters
    ----------
    cfg : Config
        ``[agent]`` and the robot's ``link`` (port, key file), geometry and limits.
    run_dir : Path
        ``keys/{id}.key`` (unless the link names ``key_file``), ``events.jsonl``, ``agent-stats.json``.
    stop : threading.Event
        Set it (SIGINT/SIGTERM/SIGHUP) to stop the base and return.

    Returns
    -------
    int
        0 after a clean stop, 1 if a worker thread failed (the base was still stopped).

    Raises
    ------
    ConfigError
        See :func:`agent_robot`; a missing or short key.
    OSError
        The UDP port cannot be bound; the Kobuki's port or bridge cannot be opened.
    """
    robot = agent_robot(cfg)
    run_dir = Path(run_dir)
    key = resolve_key(robot, run_dir)
    link_key = f"udp/{cfg.agent.listen}:{robot.link.port}"
    with Node("agent", cfg, run_dir, stop) as node:  # no Zenoh: events go to the file and stderr
        log, halt = node.log, node.halt
        base = _open_base(cfg, robot, log, node.rejects)
        if isinstance(base, KobukiBase):
            node.on_close(base.driver.close)
        sock = bind_link_socket(robot.id, cfg.agent.listen, robot.link.port)
        node.on_close(sock.close)
        end = RobotEnd(robot.id, key, cfg.agent.cmd_timeout, base, link_key, log, node.counters,
                       node.rejects)
        try:
            node.spawn("base", base.run, halt)
            node.spawn("link", end.serve, sock, halt)
            node.spawn("watchdog", run_watchdog, [end], halt)
            where = base.driver.name if isinstance(base, KobukiBase) else "simulated"
            log.log("start", f"agent up: {robot.id} on udp {cfg.agent.listen}:{robot.link.port}, "
                             f"base {base.name} ({where}), watchdog {cfg.agent.cmd_timeout} s", run_dir=str(run_dir))
            node.wait()
        finally:  # whatever happened: stop the base, more than once
            node.join()
            for i in range(3):
                base.halt()
                if i < 2:
                    time.sleep(0.02)
        node.write_stats(robots={robot.id: end.summary()})
        log.log("shutdown", f"base stopped; stats in {STATS_FILE}")
    return node.exit_code
