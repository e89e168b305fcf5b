"""Key expressions: every key the system uses, built in one place.

``{prefix}/robots/{id}/pose``       Pose, from motion capture or the sim robot
``{prefix}/robots/{id}/reference``  Reference, from the controller
``{prefix}/robots/{id}/wheels/cmd`` WheelCommand, from the controller
``{prefix}/robots/{id}/state``      ControllerState, from the controller (also a queryable)
``{prefix}/robots/{id}/link``       LinkStats, from the bridge
``{prefix}/robots/{id}/mission``    queryable of the controller in service mode: mission requests
``{prefix}/robots/{id}/mission/state``  MissionFeedback, from the controller (service mode)
``{prefix}/robots/{id}/mission/result`` MissionResult, from the controller, once per mission
``{prefix}/mocap/frame``            PoseFrame, every body of one capture (fleet)
``{prefix}/bridges/{bridge}/cmd``   CommandFrame, the commands for one bridge's robots (fleet)
``{prefix}/events/{node}``          Event, from any node
``{prefix}/alive/{node}``           liveliness token of each node
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

__all__ = ["Keys", "robot_of"]


class _RobotKey:
    """A per-robot key of :class:`Keys`, by its leaf: ``Keys.pose = _RobotKey("pose")`` makes
    ``keys.pose(robot)`` the key ``{prefix}/robots/{robot}/pose``."""

    def __init__(self, leaf: str):
        self.leaf = leaf

    def __get__(self, keys: Keys, owner: type | None = None) -> Callable[[str], str]:
        return partial(keys.robot, leaf=self.leaf)


class Keys:
    """The key expressions under one prefix."""

    def __init__(self, prefix: str):
        self.prefix = prefix.strip("/")
        self.pose_frame = f"{self.prefix}/mocap/frame"
        self.all = f"{self.prefix}/**"
        self.all_alive = f"{self.prefix}/alive/**"

    def robot(self, robot: str, leaf: str) -> str:
        return f"{self.prefix}/robots/{robot}/{leaf}"

    pose = _RobotKey("pose")
    reference = _RobotKey("reference")
    cmd = _RobotKey("wheels/cmd")
    state = _RobotKey("state")
    link = _RobotKey("link")
    mission = _RobotKey("mission")
    mission_state = _RobotKey("mission/state")
    mission_result = _RobotKey("mission/result")

    def bridge_cmd(self, bridge: str) -> str:
        return f"{self.prefix}/bridges/{bridge}/cmd"

    def event(self, node: str) -> str:
        return f"{self.prefix}/events/{node}"

    def alive(self, node: str) -> str:
        return f"{self.prefix}/alive/{node}"


def robot_of(key: str, prefix: str) -> tuple[str, str] | None:
    """Split ``{prefix}/robots/{id}/{leaf}`` into (id, leaf); None for any other key."""
    head = prefix.strip("/") + "/robots/"
    if not key.startswith(head):
        return None
    rest = key[len(head) :]
    robot, _, leaf = rest.partition("/")
    return (robot, leaf) if robot and leaf else None
