"""The robot links, one folder per ``robots.link.kind``, over a small base.

* :mod:`robot_bridge.links.base`: what the bridge needs from any link
  (:class:`~robot_bridge.links.base.Frame`,
  :class:`~robot_bridge.links.base.RobotLink`) and the kinds by name
  (:data:`~robot_bridge.links.base.KINDS`, :func:`~robot_bridge.links.base.open_link`).
* :mod:`robot_bridge.links.udp`: our authenticated UDP frames; ``codec``,
  ``keys`` (the key files), ``host`` (the bridge's end), ``robot`` (the
  agent's and the sim robot's end).
* :mod:`robot_bridge.links.kobuki`: the Kobuki's serial protocol; ``codec``,
  ``byte_stream`` (serial port or TCP), ``driver``, ``host`` (the bridge
  drives the base), ``robot`` (the agent drives the base).
* :mod:`robot_bridge.links.ros2`: Twist and Odometry in CDR on Zenoh;
  ``codec`` (messages and keys), ``graph`` (rmw_zenoh's liveliness tokens),
  ``host``.  The robot side is the robot's own ROS 2 base driver; its
  stand-in is :mod:`sim_robot.ros2_peer`.

Each kind imports the base, never the base a kind, and no kind another
(but the kobuki robot side, which takes its frames from the udp codec).
"""
