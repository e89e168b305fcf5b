"""The bridge from Zenoh wheel commands to each robot's own link, the robot end, and the link check.

* ``robot-bridge`` (:mod:`robot_bridge.node`): one :class:`~robot_bridge.channel.RobotChannel`
  per robot over the link its ``robots.link.kind`` asks for (:mod:`robot_bridge.links`:
  ``udp``, ``kobuki``, ``ros2``, each a folder with its codec, host side and robot side).
* ``robot-bridge agent`` (:mod:`robot_bridge.agent`): the robot end of the UDP link,
  on the robot, driving a Kobuki (:mod:`robot_bridge.links.kobuki.robot`).
* ``robot-bridge check`` (:mod:`robot_bridge.check`): every link, before driving.

See ``docs/robot-links.md``.
"""
