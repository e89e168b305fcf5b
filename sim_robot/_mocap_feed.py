"""Motion for the emulators: a synthetic path, or the poses published under another prefix.

``follow`` subscribes to ``{prefix}/robots/*/pose`` (for instance the sim
robot run under the prefix ``truth``) and hands each valid Pose to
``emit``: the emulator then presents the sim robot's true pose as a motion-
capture system would, and the real pipeline (mocap node, controller,
bridge) closes the loop through it.  ``follow_frames`` does the same with
the PoseFrames on ``{prefix}/mocap/frame`` (a simulated fleet), handing the
valid bodies of each frame to ``emit`` together, as one capture.
``run_synthetic`` moves each robot on a circle (radius 0.5 m, 0.5 rad/s,
centres 1.5 m apart) or holds it still, at a fixed rate, until ``stop``.
"""

from __future__ import annotations

import argparse
import math
import threading
import time
from collections.abc import Callable
from typing import NamedTuple

from adp_service.messages import MessageRejected, Pose, PoseFrame, check_frame, decode_as

__all__ = [
    "BodyPose",
    "circle_pose",
    "run_synthetic",
    "follow",
    "follow_frames",
    "add_motion_args",
    "emulator_bodies",
]


class BodyPose(NamedTuple):
    """A robot's true pose for an emulator: x, y (m), theta (rad), captured at ``capture_time``
    (Unix s)."""

    robot: str
    x: float
    y: float
    theta: float
    capture_time: float


def circle_pose(
    index: int, t: float, radius: float = 0.5, omega: float = 0.5
) -> tuple[float, float, float]:
    """Pose (m, m, rad) at time ``t`` (s) of robot ``index`` on its circle, heading along the
    path."""
    a = omega * t
    return (
        1.5 * index + radius * math.cos(a),
        radius * math.sin(a),
        math.remainder(a + math.pi / 2, math.tau),
    )


def run_synthetic(
    robots: list[str],
    motion: str,
    rate_hz: float,
    emit: Callable[[list[BodyPose]], None],
    stop: threading.Event,
) -> None:
    """Emit every robot's pose at ``rate_hz`` on absolute deadlines until ``stop`` (``motion``:
    circle or static)."""
    period = 1.0 / rate_hz
    t0 = time.time()
    nxt = time.monotonic()
    while not stop.is_set():
        now = time.time()
        t = (now - t0) if motion == "circle" else 0.0
        emit([BodyPose(r, *circle_pose(i, t), now) for i, r in enumerate(robots)])
        nxt += period
        delay = nxt - time.monotonic()
        if delay < 0:
            nxt = time.monotonic()
        else:
            stop.wait(delay)


def follow(session, prefix: str, robots: set[str], emit: Callable[[BodyPose], None]):
    """Subscribe to the Pose messages under ``prefix`` for ``robots``; returns the subscriber (keep
    it)."""
    head = prefix.strip("/") + "/robots/"

    def on_sample(sample):
        key = str(sample.key_expr)
        rid = key[len(head) :].split("/", 1)[0]
        if rid not in robots:
            return
        try:
            p = decode_as(Pose, sample.payload.to_bytes())
        except MessageRejected:
            return
        if p.robot == rid:
            emit(BodyPose(rid, p.x, p.y, p.theta, p.capture_time))

    return session.declare_subscriber(f"{head}*/pose", on_sample)


def follow_frames(session, prefix: str, robots: set[str], emit: Callable[[list[BodyPose]], None]):
    """Subscribe to the PoseFrames on ``{prefix}/mocap/frame``; each frame's valid bodies of
    ``robots`` go to ``emit`` as one list (none: no call).  Returns the subscriber (keep it)."""

    def on_sample(sample):
        try:
            f = decode_as(PoseFrame, sample.payload.to_bytes())
            check_frame(f)
        except MessageRejected:
            return
        got = [
            BodyPose(r, x, y, t, f.capture_time)
            for r, x, y, t, ok in zip(f.ids, f.x, f.y, f.theta, f.valid)
            if ok and r in robots
        ]
        if got:
            emit(got)

    return session.declare_subscriber(f"{prefix.strip('/')}/mocap/frame", on_sample)


def add_motion_args(p: argparse.ArgumentParser, default_up: str) -> None:
    """The options both emulators share."""
    p.add_argument(
        "--config", metavar="FILE", help="lab config: [mocap] addresses, robots, Zenoh endpoints"
    )
    p.add_argument(
        "--follow",
        metavar="PREFIX",
        help="present the poses published under PREFIX (e.g. a sim robot "
        "run with prefix = 'truth') instead of synthetic motion: its PoseFrames when the "
        "config has frames on, else its per-robot Poses",
    )
    p.add_argument(
        "--motion",
        choices=("circle", "static"),
        default="circle",
        help="synthetic motion (default circle)",
    )
    p.add_argument(
        "--rate", type=float, default=120.0, metavar="HZ", help="synthetic frame rate (default 120)"
    )
    p.add_argument(
        "--up-axis", choices=("y", "z"), default=default_up, help=f"up axis (default {default_up})"
    )


def emulator_bodies(robots) -> list[tuple[str, int, str]]:
    """(robot id, streaming ID, rigid-body name) per robot, as Motive would list them.

    A ``mocap_body`` of digits is the streaming ID (name ``RigidBody<ID>``);
    otherwise it, or the robot id, is the name and the ID is the robot's
    position in the config from 1 (skipping IDs taken by numeric bodies).
    """
    taken = {
        int(r.mocap_body) for r in robots if r.mocap_body is not None and r.mocap_body.isdigit()
    }
    out, nxt = [], 1
    for r in robots:
        body = r.mocap_body if r.mocap_body is not None else r.id
        if body.isdigit():
            out.append((r.id, int(body), f"RigidBody{body}"))
            continue
        while nxt in taken:
            nxt += 1
        taken.add(nxt)
        out.append((r.id, nxt, body))
    return out
