"""``python -m sim_robot.agent``: the onboard agent of ``robot-bridge agent`` with a simulated base.

For a bench test without wheels (``agent.base = "sim"``): the same UDP link
end, watchdog, replies and stats as :func:`robot_bridge.agent.run_agent`,
in front of the sim robot's simulated base (:class:`sim_robot.physics.SimulatedRobot`,
no motion capture).  The agent takes its base as an argument, so the
bridge's package never imports this one.

Usage: ``python -m sim_robot.agent --config FILE [--run-dir DIR]``; exit codes
as ``robot-bridge agent``'s.
"""

from __future__ import annotations

import sys
import threading
from pathlib import Path

from adp_service.config import Config, RobotConfig
from adp_service.runtime import run_cli
from robot_bridge.agent import check_base, run_agent

from .physics import SimulatedRobot

__all__ = ["open_sim_base", "run_sim_agent", "main"]

DESCRIPTION = (
    "The robot end of the UDP link with a simulated base: serve agent.robot's link on "
    "agent.listen:<robots.link.port>, check every frame with the robot's key, drive the simulated "
    "base (agent.base = sim), stop it after agent.cmd_timeout without a valid frame, and reply "
    "with its odometry.  SIGINT/SIGTERM stop the base and write {run_dir}/agent-stats.json."
)


def open_sim_base(cfg: Config, robot: RobotConfig, log, rejects) -> SimulatedRobot:
    """The robot's simulated base (geometry, limits, slip of the config), at its start pose."""
    return SimulatedRobot(cfg, robot, 0)


def run_sim_agent(cfg: Config, run_dir: Path, stop: threading.Event) -> int:
    """:func:`robot_bridge.agent.run_agent` with the simulated base.

    Raises
    ------
    ConfigError
        ``agent.base`` is not ``sim`` (a Kobuki is ``robot-bridge agent``'s).
    """
    check_base(
        cfg,
        "sim",
        "this agent drives the simulated base (agent.base = 'sim'); "
        "a Kobuki is robot-bridge agent's",
    )
    return run_agent(cfg, run_dir, stop, open_sim_base)


def main(argv: list[str] | None = None) -> int:
    """Run the agent with the simulated base from the command line; returns the exit code."""
    return run_cli("python -m sim_robot.agent", "agent", DESCRIPTION, run_sim_agent, argv)


if __name__ == "__main__":
    sys.exit(main())
