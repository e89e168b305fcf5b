"""Fencing: the bridge forwards a robot's commands from its current owner only.

Every command names the controller that sent it (``owner``) and its ownership epoch
(``epoch``, see :mod:`adp_service.ownership`).  :class:`Fence` keeps, per robot, the highest
epoch seen and the owner at that epoch, and judges each command:

* an epoch higher than the highest seen is accepted: the robot has a new owner;
* the highest epoch is accepted from the owner at that epoch only (two standbys that raced to
  the same epoch: the first one heard keeps it, see ``docs/reliability.md``);
* a lower epoch is refused (``fenced_epoch``): an owner frozen past its takeover (SIGSTOP, a
  long pause) that wakes up must not move the robot again; so is another owner at the highest
  epoch (``fenced_owner``).

A command without an owner (``""``, epoch 0: a controller without ownership, or a tool) is
judged as any other: accepted until an owner with a higher epoch has been heard.

The fence also keeps what the run summary reports at the robot end: each change of owner with
the gap between the last command of the old owner and the first of the new one
(:attr:`Fence.handovers`), and the stops applied while the robot was moving (stop commands and
the bridge's watchdog, :meth:`Fence.watchdog`).  Pure: no I/O, no clock (times are given),
not thread-safe (the caller holds its lock or calls from one thread).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

__all__ = ["Fence", "Refusal"]


class Refusal(NamedTuple):
    """Why a command was refused: ``reason`` (a counter category) and ``detail`` (for the log)."""

    reason: str
    detail: str


@dataclass
class _Robot:
    epoch: int = -1  # highest epoch seen; -1: none yet
    owner: str = ""  # its owner
    last: float | None = None  # wall time of the last command accepted from that owner, s
    moving: bool = False  # the last accepted command was not a stop
    refused: dict[str, int] = field(default_factory=dict)
    refused_by_owner: dict[str, int] = field(default_factory=dict)
    accepted_by_owner: dict[str, int] = field(default_factory=dict)
    last_accepted_by_owner: dict[str, float] = field(default_factory=dict)
    stops: list[tuple[float, str]] = field(default_factory=list)  # (wall s, "command"/"watchdog")


class Fence:
    """Per robot: the highest epoch seen, its owner, refusals and owner changes."""

    MAX_EVENTS = 1000
    """Owner changes and stops kept per robot (the counts go on past it)."""

    def __init__(self) -> None:
        self._robots: dict[str, _Robot] = {}
        self.handovers: list[dict] = []  # {"robot", "from", "to", "epoch", "t", "gap_s"}

    def _of(self, robot: str) -> _Robot:
        r = self._robots.get(robot)
        if r is None:
            r = self._robots[robot] = _Robot()
        return r

    def accept(
        self, robot: str, owner: str, epoch: int, now: float, stop: bool = False
    ) -> Refusal | None:
        """Judge one command for ``robot`` received at ``now`` (Unix s); None: forward it.

        ``stop``: the command is a stop (counted as a stop at the robot end when the robot was
        moving).  A refusal is counted under its reason and the owner that sent it.
        """
        r = self._of(robot)
        if epoch < r.epoch or (epoch == r.epoch and owner != r.owner):
            reason = "fenced_epoch" if epoch < r.epoch else "fenced_owner"
            r.refused[reason] = r.refused.get(reason, 0) + 1
            r.refused_by_owner[owner] = r.refused_by_owner.get(owner, 0) + 1
            return Refusal(
                reason,
                f"command from {owner or '(no owner)'} at epoch {epoch}: the robot's owner is "
                f"{r.owner or '(no owner)'} at epoch {r.epoch}",
            )
        if epoch > r.epoch:
            if r.epoch >= 0 and owner != r.owner and len(self.handovers) < self.MAX_EVENTS:
                gap = None if r.last is None else now - r.last
                self.handovers.append(
                    {
                        "robot": robot,
                        "from": r.owner,
                        "to": owner,
                        "epoch": epoch,
                        "t": now,
                        "gap_s": gap,
                    }
                )
            r.epoch, r.owner = epoch, owner
        r.last = now
        r.accepted_by_owner[owner] = r.accepted_by_owner.get(owner, 0) + 1
        r.last_accepted_by_owner[owner] = now
        if stop and r.moving:
            self._stopped(r, now, "command")
        r.moving = not stop
        return None

    def watchdog(self, robot: str, now: float) -> None:
        """The bridge's command timeout stopped ``robot`` at ``now`` (Unix s)."""
        r = self._of(robot)
        if r.moving:
            self._stopped(r, now, "watchdog")
        r.moving = False

    def _stopped(self, r: _Robot, now: float, cause: str) -> None:
        if len(r.stops) < self.MAX_EVENTS:
            r.stops.append((now, cause))

    def owner(self, robot: str) -> tuple[str, int]:
        """``(owner, epoch)`` the robot's commands are accepted from now (``("", -1)``: none)."""
        r = self._of(robot)
        return r.owner, r.epoch

    def snapshot(self, robot: str) -> dict:
        """JSON-ready: owner and epoch, refusals (by reason and owner), accepted per owner, the
        last acceptance per owner (Unix s), stops at the robot end, owner changes."""
        r = self._of(robot)
        return {
            "owner": r.owner,
            "epoch": r.epoch,
            "refused": sum(r.refused.values()),
            "refused_by_reason": dict(r.refused),
            "refused_by_owner": dict(r.refused_by_owner),
            "accepted_by_owner": dict(r.accepted_by_owner),
            "last_accepted_by_owner": dict(r.last_accepted_by_owner),
            "stops": [{"t": t, "cause": c} for t, c in r.stops],
            "handovers": [h for h in self.handovers if h["robot"] == robot],
        }
