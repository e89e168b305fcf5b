"""The base stand-ins' choice of the robot they stand in for (sim_robot._standin)."""

from pathlib import Path

import pytest

from adp_service.config import ConfigError, load_config
from sim_robot._standin import standin_robot

SIM = load_config(None)  # the embedded deploy/sim.toml: udp robots only
ROS2 = load_config(Path(__file__).parents[2] / "deploy" / "lab-ros2.toml")


def test_the_named_robot_or_the_first_of_the_kind():
    first = SIM.robots[0]
    assert standin_robot(SIM, first.id, "kobuki") is first
    ros2 = next(r for r in ROS2.robots if r.link.kind == "ros2")
    assert standin_robot(ROS2, None, "ros2") is ros2


def test_without_one_of_the_kind_the_first_robot_only_when_any_kind_will_do():
    assert standin_robot(SIM, None, "kobuki", any_kind=True) is SIM.robots[0]
    with pytest.raises(ConfigError, match="no robot with a kobuki link"):
        standin_robot(SIM, None, "kobuki")


def test_an_unknown_robot_is_a_config_error():
    with pytest.raises(ConfigError, match="no robot 'nobody' in the config"):
        standin_robot(SIM, "nobody", "kobuki", any_kind=True)
