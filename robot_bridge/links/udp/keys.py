"""The ``udp`` link's key files: each robot's HMAC key, read from its file.

A file holding only hex digits (whitespace allowed) is hex text; anything
else is the raw key; either way at least
:data:`~robot_bridge.links.udp.codec.MIN_KEY_BYTES` bytes.  A robot's key is
``robots.link.key_file``, or ``{run_dir}/keys/{id}.key`` (the launcher
writes a fresh one per run for robots that name no file).  Errors name the
file, never its contents.
"""

from __future__ import annotations

import re
from pathlib import Path

from adp_service.config import ConfigError, RobotConfig, read_file

from .codec import MIN_KEY_BYTES

__all__ = ["load_key", "resolve_key"]

_HEX = re.compile(rb"[0-9A-Fa-f]+")


def load_key(path: str | Path) -> bytes:
    """Read a link key file.

    A file holding only hex digits (and whitespace) is hex text; anything
    else is the raw key.  Either way the key must be at least 16 bytes.

    Parameters
    ----------
    path : str or Path
        The key file.

    Returns
    -------
    bytes
        The key.

    Raises
    ------
    ConfigError
        The file is missing or unreadable, odd-length hex, or the key is short.
        The message names the file, never its contents.
    """
    p = Path(path)
    data = read_file(p, "link key file")
    compact = re.sub(rb"\s+", b"", data)
    if compact and _HEX.fullmatch(compact):
        if len(compact) % 2:
            raise ConfigError(f"link key file {p}: odd number of hex digits")
        key = bytes.fromhex(compact.decode("ascii"))
    else:
        key = data
    if len(key) < MIN_KEY_BYTES:
        raise ConfigError(
            f"link key file {p}: key is {len(key)} bytes, need at least {MIN_KEY_BYTES}"
        )
    return key


def resolve_key(robot: RobotConfig, run_dir: str | Path) -> bytes:
    """The robot's link key: ``robot.link.key_file`` if set, else ``{run_dir}/keys/{robot.id}.key``.

    Raises
    ------
    ConfigError
        One line naming the robot and the file.
    """
    path = (
        Path(robot.link.key_file)
        if robot.link.key_file
        else Path(run_dir) / "keys" / f"{robot.id}.key"
    )
    try:
        return load_key(path)
    except ConfigError as e:
        hint = "" if robot.link.key_file else " (set robots.link.key_file or create the run's key)"
        raise ConfigError(f"robot {robot.id}: {e}{hint}") from None
