"""A ROS 2 tracker as zenoh-bridge-ros2dds shows it: geometry_msgs/PoseStamped (CDR) for the
config's robots on the Zenoh keys of mocap.topic, until SIGINT/SIGTERM.

:class:`Ros2Emulator` puts, for each robot, a ``geometry_msgs/msg/PoseStamped``
in CDR (with its encapsulation header, as the bridge forwards a DDS sample)
on the robot's key from ``mocap.topic``, stamped with the capture time and
``frame_id`` ``world``, its orientation a rotation about the up axis (z,
REP 103, by default).

Run as ``python -m sim_robot.ros2_pose_emulator --config F`` it
publishes the config's robots moving on circles, or with ``--follow
PREFIX`` the poses published under ``PREFIX`` (a sim robot run with another
prefix; with frames on in the config, every body of its PoseFrames), until
SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import sys

from adp_service.mocap.frames import UpAxis, body_quaternion, world_position
from adp_service.mocap.ros2_pose import encode_pose_stamped

__all__ = ["Ros2Emulator", "main"]


class Ros2Emulator:
    """Publish PoseStamped samples on the robots' keys.

    Parameters
    ----------
    session : zenoh.Session
        An open session.
    keys : dict
        Robot id -> Zenoh key (see :func:`~adp_service.mocap.ros2_source.topic_keys`).
    up : {"y", "z"}
        Up axis of the published poses.
    """

    def __init__(self, session, keys: dict[str, str], up: UpAxis = "z", frame_id: str = "world"):
        self.keys = dict(keys)
        self.up = up
        self.frame_id = frame_id
        self._pubs = {r: session.declare_publisher(k) for r, k in self.keys.items()}
        self.sent = 0

    def publish(self, robot: str, x: float, y: float, theta: float, capture_time: float) -> None:
        """Publish robot ``robot`` at (x m, y m, theta rad), stamped ``capture_time`` (Unix s)."""
        self.put_raw(
            robot,
            encode_pose_stamped(
                capture_time,
                world_position(x, y, self.up),
                body_quaternion(theta, self.up),
                self.frame_id,
            ),
        )

    def put_raw(self, robot: str, payload: bytes) -> None:
        """Publish any payload on the robot's key."""
        self._pubs[robot].put(payload)
        self.sent += 1


def main(argv: list[str] | None = None) -> int:
    """Run the emulator from the command line; returns the exit code."""
    from ._mocap_feed import add_motion_args, follow, follow_frames, run_synthetic

    p = argparse.ArgumentParser(prog="ros2-emulator", description=__doc__.split("\n\n")[0])
    add_motion_args(p, "z")
    args = p.parse_args(argv)
    from adp_service.config import ConfigError, load_config
    from adp_service.mocap.ros2_pose import RosbagsMissing
    from adp_service.mocap.ros2_source import topic_keys
    from adp_service.runtime import stop_on_signals
    from adp_service.transport import TransportError, open_session

    try:
        if not 0 < args.rate <= 1000:
            raise ConfigError(f"--rate must be in (0, 1000] Hz, got {args.rate:g}")
        cfg = load_config(args.config)
        keys = topic_keys(cfg.mocap.topic, cfg.robots)
        stop = stop_on_signals()
        with open_session(cfg, "ros2-emulator") as session:
            emu = Ros2Emulator(session, keys, args.up_axis)
            print(
                "ros2-emulator: PoseStamped on "
                + ", ".join(keys.values())
                + f", up axis {args.up_axis}",
                flush=True,
            )
            if args.follow:

                def one(b) -> None:
                    emu.publish(b.robot, b.x, b.y, b.theta, b.capture_time)

                if cfg.use_frames():  # a simulated fleet: every body of each PoseFrame
                    _sub = follow_frames(
                        session, args.follow, set(keys), lambda bs: [one(b) for b in bs]
                    )
                else:
                    _sub = follow(session, args.follow, set(keys), one)
                while not stop.wait(0.2):
                    pass
            else:
                run_synthetic(
                    list(keys),
                    args.motion,
                    args.rate,
                    lambda ps: [
                        emu.publish(b.robot, b.x, b.y, b.theta, b.capture_time) for b in ps
                    ],
                    stop,
                )
        return 0
    except (ConfigError, TransportError, OSError, RosbagsMissing) as e:
        print(f"ros2-emulator: error: {e}", file=sys.stderr, flush=True)
        return 2


if __name__ == "__main__":
    sys.exit(main())
