"""``python -m adp_service.mocap``: the motion-capture node from the command line.

Usage: ``python -m adp_service.mocap [--config FILE] [--run-dir DIR] [--check S]``.
Exit codes: 0 after SIGINT/SIGTERM/SIGHUP (stats written); 1 if the source thread
failed, or with ``--check`` if a robot got no pose; 2 for a config,
address, socket or Zenoh error, as one line ``adp-service mocap: error: ...``.
"""

from __future__ import annotations

from adp_service.runtime import run_cli

__all__ = ["main", "PROG"]

PROG = "adp-service mocap"

DESCRIPTION = (
    "Publish the robots' poses from motion capture on {prefix}/robots/{id}/pose.  mocap.kind = "
    "'natnet': rigid bodies from an OptiTrack Motive server (mocap.server, command_port 1510, "
    "data_port 1511, multicast group or unicast); 'ros2': geometry_msgs/PoseStamped in CDR on the "
    "Zenoh key mocap.topic (zenoh-bridge-ros2dds).  Robots are matched by robots.mocap_body "
    "(default the robot id).  SIGINT/SIGTERM/SIGHUP stop it and write "
    "{run_dir}/mocap-stats.json.  See docs/mocap.md."
)


def _add_arguments(p) -> None:
    p.add_argument(
        "--check",
        type=float,
        metavar="S",
        help="run S seconds, print what arrived per robot, exit 0 only if every robot got a pose",
    )


def main(argv: list[str] | None = None) -> int:
    """Run the node through the shared node entry (:func:`adp_service.runtime.run_cli`)."""
    from .node import run_mocap

    return run_cli(PROG, "mocap", DESCRIPTION, run_mocap, argv, add_arguments=_add_arguments)
