"""Motion-capture pose sources: OptiTrack NatNet and ROS 2 PoseStamped, to the lab's Pose messages.

``python -m adp_service.mocap --config F --run-dir D`` runs the source named
by ``mocap.kind`` (:func:`run_mocap`); docs/mocap.md says what runs where,
which ports to open and how to check the feed before driving.

Modules: :mod:`.frames` (floor projection and heading, the up axis),
:mod:`.clock` (server clock to Unix time), :mod:`.natnet` (the NatNet wire
format), :mod:`.natnet_source` (the UDP client), :mod:`.ros2_pose` (CDR
PoseStamped via rosbags), :mod:`.ros2_source` (the Zenoh subscriber),
:mod:`.sink` (ordering, publication, counters), :mod:`.assemble` (one
PoseFrame per capture, when frames are on), :mod:`.node` and
:mod:`.cli` (the process).  The stand-ins for Motive and for a ROS 2
tracker are the sim's: :mod:`sim_robot.natnet_emulator`,
:mod:`sim_robot.ros2_pose_emulator`.
"""

from .clock import ServerClock
from .frames import (
    FloorPose,
    Rejected,
    body_quaternion,
    floor_pose,
    resolve_up_axis,
    world_position,
)
from .node import STATS_FILE, check_config, run_mocap

__all__ = [
    "ServerClock",
    "FloorPose",
    "Rejected",
    "body_quaternion",
    "floor_pose",
    "resolve_up_axis",
    "world_position",
    "STATS_FILE",
    "check_config",
    "run_mocap",
]
