"""``robot-bridge``: forward the controller's wheel commands to each robot's link; or run on the
robot; or check.

Usage::

    robot-bridge [--config FILE] [--run-dir DIR]      # the bridge, on the lab's host
    robot-bridge agent --config FILE [--run-dir DIR]  # the robot end of the UDP link, on the robot
    robot-bridge check --config FILE [--run-dir DIR]  # look at every link, moving nothing

Exit codes: 0 after SIGINT/SIGTERM/SIGHUP (robots stopped, stats written), 1 if a
worker failed, 2 for a bad config, a missing key, or a Zenoh, socket or
serial-port error (one line on stderr).  ``check``: 0 when every robot is
healthy, 2 otherwise.
"""

from __future__ import annotations

import sys

from adp_service.runtime import run_cli

__all__ = ["main"]

DESCRIPTION = (
    "Bridge the controller's WheelCommand messages (Zenoh key {prefix}/robots/{id}/wheels/cmd) to "
    "each robot's link (robots.link.kind: udp, our authenticated frames to robot-bridge agent; "
    "kobuki, the base's serial protocol over link.device or link.tcp; ros2, geometry_msgs/Twist in "
    "CDR on a Zenoh key): clip to the robot's limits, cap the send rate, send keepalives, send "
    "stop frames when commands stop for bridge.cmd_timeout, and publish LinkStats on "
    "{prefix}/robots/{id}/link.  A udp robot's key is robots.link.key_file or "
    "{run_dir}/keys/{id}.key.  SIGINT/SIGTERM/SIGHUP, or the death of the adp-service launcher "
    "that started it, stop the robots and write {run_dir}/bridge-stats.json.  Subcommands: "
    "'robot-bridge agent --config FILE' runs the robot end of the UDP link on the robot's "
    "computer; 'robot-bridge check --config FILE' checks every link."
)

AGENT_DESCRIPTION = (
    "The robot end of the UDP link, on the robot's onboard computer: serve agent.robot's link on "
    "agent.listen:<robots.link.port>, check every frame with the robot's key (robots.link.key_file "
    "or {run_dir}/keys/{id}.key), drive the Kobuki (agent.base = kobuki, over agent.device or "
    "agent.tcp; a simulated base is python -m sim_robot.agent's), stop it after agent.cmd_timeout "
    "without a valid frame, and reply with its odometry.  SIGINT/SIGTERM/SIGHUP stop the base and "
    "write {run_dir}/agent-stats.json."
)


def main(argv: list[str] | None = None) -> int:
    """Run the bridge, the agent or the check from the command line; returns the exit code."""
    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] == "agent":
        from .agent import run_kobuki_agent

        return run_cli("robot-bridge agent", "agent", AGENT_DESCRIPTION, run_kobuki_agent, args[1:])
    if args and args[0] == "check":
        from .check import main as check_main

        return check_main(args[1:])
    from .node import run_bridge

    return run_cli("robot-bridge", "bridge", DESCRIPTION, run_bridge, args)
