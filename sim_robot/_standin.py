"""What the stand-ins for one robot's base share (:mod:`sim_robot.kobuki_emulator`,
:mod:`sim_robot.ros2_peer`): their options and the choice of the robot they stand in for."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from adp_service.config import Config, RobotConfig

__all__ = ["add_standin_args", "standin_robot"]


def add_standin_args(
    p: argparse.ArgumentParser, kind: str, config_help: str, required: bool = False
) -> None:
    """``--config FILE`` (``required`` or not) and ``--robot ID`` (default: the first robot with
    a ``kind`` link)."""
    p.add_argument("--config", metavar="FILE", required=required, help=config_help)
    p.add_argument(
        "--robot",
        metavar="ID",
        help=f"which robot of the config (default: the first with a {kind} link)",
    )


def standin_robot(
    cfg: Config, robot_id: str | None, kind: str, any_kind: bool = False
) -> RobotConfig:
    """The robot ``robot_id`` of ``cfg``, else the first with a ``kind`` link (else, with
    ``any_kind``, the first robot); a ConfigError names what the config lacks."""
    from adp_service.config import ConfigError

    if robot_id is not None:
        for r in cfg.robots:
            if r.id == robot_id:
                return r
        raise ConfigError(f"no robot {robot_id!r} in the config")
    for r in cfg.robots:
        if r.link.kind == kind:
            return r
    if any_kind:
        return cfg.robots[0]
    raise ConfigError(f"no robot with a {kind} link in the config")
