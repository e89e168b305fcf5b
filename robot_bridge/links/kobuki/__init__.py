"""The ``kobuki`` link: the Kobuki base's serial protocol, from the host or the robot's agent."""
