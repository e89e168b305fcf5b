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

__all__ = ["Keys", "robot_of"]


class Keys:
    """The key expressions under one prefix."""

    def __init__(self, prefix: str):
        self.prefix = prefix.strip("/")

    def robot(self, robot: str, leaf: str) -> str:
        return f"{self.prefix}/robots/{robot}/{leaf}"

    def pose(self, robot: str) -> str:
        return self.robot(robot, "pose")

    def reference(self, robot: str) -> str:
        return self.robot(robot, "reference")

    def cmd(self, robot: str) -> str:
        return self.robot(robot, "wheels/cmd")

    def state(self, robot: str) -> str:
        return self.robot(robot, "state")

    def link(self, robot: str) -> str:
        return self.robot(robot, "link")

    def mission(self, robot: str) -> str:
        return self.robot(robot, "mission")

    def mission_state(self, robot: str) -> str:
        return self.robot(robot, "mission/state")

    def mission_result(self, robot: str) -> str:
        return self.robot(robot, "mission/result")

    @property
    def pose_frame(self) -> str:
        return f"{self.prefix}/mocap/frame"

    def bridge_cmd(self, bridge: str) -> str:
        return f"{self.prefix}/bridges/{bridge}/cmd"

    def event(self, node: str) -> str:
        return f"{self.prefix}/events/{node}"

    def alive(self, node: str) -> str:
        return f"{self.prefix}/alive/{node}"

    @property
    def all(self) -> str:
        return f"{self.prefix}/**"

    @property
    def all_alive(self) -> str:
        return f"{self.prefix}/alive/**"


def robot_of(key: str, prefix: str) -> tuple[str, str] | None:
    """Split ``{prefix}/robots/{id}/{leaf}`` into (id, leaf); None for any other key."""
    head = prefix.strip("/") + "/robots/"
    if not key.startswith(head):
        return None
    rest = key[len(head) :]
    robot, _, leaf = rest.partition("/")
    return (robot, leaf) if robot and leaf else None
