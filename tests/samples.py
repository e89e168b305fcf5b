"""Valid messages for the tests, one builder per message type: every field set, any of them
replaced by keyword (``pose(now, x=0.5)``), so a test names only what it is about; and
:data:`ASYM`, the laws' gains with no two alike."""

from __future__ import annotations

import time

from adp_service.core import ADPGains
from adp_service.messages import (
    SCHEMA_VERSION,
    ControllerState,
    Event,
    LinkStats,
    Pose,
    WheelCommand,
)

__all__ = ["ASYM", "header", "pose", "command", "controller_state", "link_stats", "event"]

ASYM = ADPGains(
    R=(1.7, 2.9),
    Q=(3.0, 5.0, 7.0),
    Gamma=(0.5, 1.5, 2.5, 3.5, 4.5, 5.5),
    k1=0.13,
    k2=0.37,
    lam=(0.3, 0.7, 1.1),
    mu=(1.3, 0.2, 0.9),
    alpha=(0.6, 1.4, 0.25),
    beta=(11.0, 3.0, 0.5),
    rho=2.5,
    p=5,
    q=7,
)
"""ADP gains with every weight, gain and exponent different across axes and from the paper's,
so that a law mixing up two of them differs from its oracle."""


def header(robot: str = "qbot1", seq: int = 1, stamp: float | None = None) -> dict:
    """The fields every message starts with: schema, robot, seq, stamp (default: now, Unix s)."""
    return dict(
        schema=SCHEMA_VERSION, robot=robot, seq=seq, stamp=time.time() if stamp is None else stamp
    )


def pose(now: float, robot: str = "qbot1", seq: int = 1, **fields) -> Pose:
    """A pose of ``robot`` at the origin, captured and stamped ``now``."""
    defaults = dict(x=0.0, y=0.0, theta=0.0, capture_time=now)
    return Pose(**header(robot, seq, now) | defaults | fields)


def command(now: float, robot: str = "qbot1", seq: int = 1, **fields) -> WheelCommand:
    """A wheel command to ``robot`` stamped ``now``: wheels still, not a stop, no pose time."""
    defaults = dict(w_left=0.0, w_right=0.0, v=0.0, w=0.0, stop=False, pose_time=0.0)
    return WheelCommand(**header(robot, seq, now) | defaults | fields)


def controller_state(now: float, robot: str = "qbot1", seq: int = 1, **fields) -> ControllerState:
    """The controller's state for ``robot`` stamped ``now``: tracking under adp_fxt at t = 1 s."""
    defaults = dict(
        t=1.0,
        law="adp_fxt",
        mode="tracking",
        z=(0.1, 0.0, 0.0),
        u=(0.3, 0.1),
        W=[0.1] * 6,
        Jc=1.0,
        Je=2.0,
        latency_ms=0.3,
    )
    return ControllerState(**header(robot, seq, now) | defaults | fields)


def link_stats(now: float, robot: str = "qbot1", seq: int = 1, **fields) -> LinkStats:
    """The bridge's link statistics for ``robot`` stamped ``now``: ``sent`` frames (default 10),
    every one acknowledged unless ``acked`` / ``lost`` say otherwise; ``loss`` follows from them
    unless given; round trips 0.3 ms (p99 0.5 ms)."""
    sent = fields.pop("sent", 10)
    acked = fields.pop("acked", sent)
    lost = fields.pop("lost", 0)
    defaults = dict(
        sent=sent,
        acked=acked,
        lost=lost,
        rejected=0,
        loss=lost / (acked + lost) if acked + lost else 0.0,
        rtt_ms_last=0.3,
        rtt_ms_p50=0.3,
        rtt_ms_p99=0.5,
    )
    return LinkStats(**header(robot, seq, now) | defaults | fields)


def event(now: float, robot: str = "qbot1", seq: int = 1, **fields) -> Event:
    """The controller's ``start`` event (info) stamped ``now``."""
    defaults = dict(node="controller", level="info", kind="start", text="hello")
    return Event(**header(robot, seq, now) | defaults | fields)
