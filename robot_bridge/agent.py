"""``robot-bridge agent``: the robot end of the UDP link, on the robot's onboard computer.

It serves the UDP link of ``agent.robot`` on ``agent.listen``:<the robot's
``link.port``>, checks every frame with the robot's key
(:mod:`robot_bridge.links.udp.robot`: tag, robot id, replay window), and drives a
base:

* ``agent.base = "kobuki"``: a Kobuki over its serial port ``agent.device``
  or a serial-over-TCP bridge ``agent.tcp`` (:mod:`robot_bridge.links.kobuki.robot`);
  wheel speeds become Base Control packets, repeated at least every 0.1 s;
  replies carry the odometry of the base's encoders;
* ``agent.base = "sim"``: the sim robot's simulated base (no motion capture),
  run by ``python -m sim_robot.agent``: :func:`run_agent` takes the base as an
  argument, so this package never imports the sim's.

The agent stops the base itself when no valid frame arrived for
``agent.cmd_timeout`` seconds (its own watchdog; replies then carry the
watchdog flag until frames return), and on SIGINT/SIGTERM/SIGHUP, before writing
``{run_dir}/agent-stats.json``.  It needs no Zenoh: its events go to
``{run_dir}/events.jsonl`` and, for warnings, stderr.

The sim robot (:mod:`sim_robot.node`) runs the same
:class:`~robot_bridge.links.udp.robot.RobotEnd` and
watchdog with a simulated base behind them, plus a motion-capture feed.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

from adp_service.config import Config, ConfigError, RobotConfig
from adp_service.runtime import EventLog, Node, RejectLog

from .links.kobuki.robot import open_kobuki_base
from .links.udp.keys import resolve_key
from .links.udp.robot import RobotEnd, bind_link_socket, run_watchdog

__all__ = [
    "agent_robot",
    "check_base",
    "run_agent",
    "run_kobuki_agent",
    "BaseOpener",
    "STATS_FILE",
]

STATS_FILE = "agent-stats.json"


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
        raise ConfigError(
            f"agent.robot is not set: name the robot this agent serves, one of {ids} - at `$.agent`"
        )
    robot = next(r for r in cfg.robots if r.id == a.robot)
    if robot.link.kind != "udp":
        raise ConfigError(
            f"agent.robot {robot.id!r} has a {robot.link.kind} link: the agent serves the udp link "
            "- at `$.robots.link.kind`"
        )
    if a.base == "kobuki" and (a.device is None) == (a.tcp is None):
        raise ConfigError(
            "agent.base = 'kobuki' needs exactly one of agent.device (serial port) or agent.tcp "
            "(host:port) - at `$.agent`"
        )
    return robot


BaseOpener = Callable[[Config, RobotConfig, EventLog, RejectLog], object]
"""``open_base(cfg, robot, log, rejects)``: the base the agent drives, ready.  A base has ``name``,
``state()``, ``apply(Command)``, ``halt()``, ``run(halt)`` (its own thread), ``summary()``, and
optionally ``where`` (for the start line) and ``close()`` (called last)."""


def check_base(cfg: Config, base: str, which: str) -> None:
    """ConfigError (``agent.base = ...: {which} - at `$.agent.base```) unless ``agent.base`` is
    ``base``: each agent program drives one kind of base, and ``which`` says whose the other is."""
    if cfg.agent.base != base:
        raise ConfigError(f"agent.base = {cfg.agent.base!r}: {which} - at `$.agent.base`")


def run_kobuki_agent(cfg: Config, run_dir: Path, stop: threading.Event) -> int:
    """``robot-bridge agent``: :func:`run_agent` with the Kobuki of ``agent.device``/``agent.tcp``.

    Raises
    ------
    ConfigError
        ``agent.base`` is ``sim``: that agent is the sim package's (``python -m sim_robot.agent``).
    """
    check_base(
        cfg,
        "kobuki",
        "robot-bridge agent drives a Kobuki; "
        "the simulated base's agent is python -m sim_robot.agent",
    )
    return run_agent(cfg, run_dir, stop, open_kobuki_base)


def run_agent(cfg: Config, run_dir: Path, stop: threading.Event, open_base: BaseOpener) -> int:
    """Serve ``agent.robot``'s UDP link and drive the base of ``open_base`` until ``stop`` is set.

    Parameters
    ----------
    cfg : Config
        ``[agent]`` and the robot's ``link`` (port, key file), geometry and limits.
    run_dir : Path
        ``keys/{id}.key`` (unless the link names ``key_file``), ``events.jsonl``,
        ``agent-stats.json``.
    stop : threading.Event
        Set it (SIGINT/SIGTERM/SIGHUP) to stop the base and return.
    open_base : callable
        Opens the base (:data:`BaseOpener`):
        :func:`~robot_bridge.links.kobuki.robot.open_kobuki_base` here, the simulated base in
        :mod:`sim_robot.agent`.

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
        base = open_base(cfg, robot, log, node.rejects)
        if hasattr(base, "close"):
            node.on_close(base.close)
        sock = bind_link_socket(robot.id, cfg.agent.listen, robot.link.port)
        node.on_close(sock.close)
        end = RobotEnd(
            robot.id,
            key,
            cfg.agent.cmd_timeout,
            base,
            link_key,
            log,
            node.counters,
            node.rejects,
            cfg.agent.frame_window,
        )
        try:
            node.spawn("base", base.run, halt)
            node.spawn("link", end.serve, sock, halt)
            node.spawn("watchdog", run_watchdog, [end], halt)
            where = getattr(base, "where", "simulated")
            log.log(
                "start",
                f"agent up: {robot.id} on udp {cfg.agent.listen}:{robot.link.port}, "
                f"base {base.name} ({where}), watchdog {cfg.agent.cmd_timeout} s",
                run_dir=str(run_dir),
            )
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
