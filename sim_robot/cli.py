"""``sim-robot``: simulated differential-drive robots behind real UDP links, with a mocap feed.

Usage: ``sim-robot [--config FILE] [--run-dir DIR]``.  Exit codes: 0 after
SIGINT/SIGTERM/SIGHUP (wheels zeroed, stats written), 1 if a worker failed, 2 for
a bad config, a missing key, or a Zenoh or socket error.
"""

from __future__ import annotations

from adp_service.runtime import run_cli

from .node import run_sim

__all__ = ["main"]

DESCRIPTION = (
    "Stand in for the robots of the config: each one listens for authenticated command frames on "
    "its robots.link UDP address (key robots.link.key_file or {run_dir}/keys/{id}.key), drives a "
    "simulated differential-drive base (sim.physics_rate_hz, slip, disturbance), stops itself "
    "after sim.cmd_timeout without a valid frame, and is tracked by a simulated motion-capture "
    "feed publishing Pose on {prefix}/robots/{id}/pose (sim.mocap_rate_hz, noise, latency, "
    "dropout, seed).  SIGINT/SIGTERM/SIGHUP, or the death of the adp-service launcher that started "
    "it, zero the wheels and write {run_dir}/sim-stats.json."
)


def main(argv: list[str] | None = None) -> int:
    """Run the sim robots from the command line; returns the exit code."""
    return run_cli("sim-robot", "sim", DESCRIPTION, run_sim, argv)
