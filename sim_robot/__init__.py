"""The simulated robot and every stand-in for equipment: the robot end of each link with a simulated
base behind it, the motion capture, and the emulators the tests and dry runs use.

* :mod:`sim_robot.node` (``sim-robot``): the agent's own link end
  (:class:`robot_bridge.links.udp.robot.RobotEnd`) in front of :mod:`sim_robot.physics`
  for ``udp`` robots, :mod:`sim_robot.kobuki_emulator` for ``kobuki`` robots on
  ``link.tcp``, :mod:`sim_robot.ros2_peer` for ``ros2`` robots; poses from
  :mod:`sim_robot.mocap`.
* :mod:`sim_robot.agent`: ``robot-bridge agent``'s code with the simulated base.
* Stand-ins: :mod:`sim_robot.kobuki_emulator` (a Kobuki base on its serial
  protocol), :mod:`sim_robot.ros2_peer` (a ROS 2 base on Twist and Odometry),
  :mod:`sim_robot.natnet_emulator` (an OptiTrack Motive NatNet server),
  :mod:`sim_robot.ros2_pose_emulator` (a ROS 2 tracker's PoseStamped).
* :mod:`sim_robot.base`: the plant, pure.
"""
