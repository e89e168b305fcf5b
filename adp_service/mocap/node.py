"""The motion-capture node: a pose source in, Pose messages out on ``{prefix}/robots/{id}/pose``,
and with frames on (``cfg.use_frames()``) one PoseFrame per capture on ``{prefix}/mocap/frame``.

``mocap.kind`` picks the source: ``natnet`` (OptiTrack Motive over UDP,
:mod:`~adp_service.mocap.natnet_source`) or ``ros2`` (PoseStamped on Zenoh,
:mod:`~adp_service.mocap.ros2_source`).  Every robot of the config is
tracked, as its ``mocap_body`` (default its id).  The node holds the
liveliness token ``{prefix}/alive/mocap``, writes events to
``{run_dir}/events.jsonl`` and ``{prefix}/events/mocap``, and on stop
writes ``{run_dir}/mocap-stats.json``: frames, bodies published, untracked
bodies skipped, bodies matching no robot, rejects by reason, per-robot
figures (with capture-to-publish age), with frames ``frames_out`` (PoseFrames
published, timer ticks with no new pose, bodies sent stale, valid entries per
robot, capture-to-publish age) and the source's own state (server version,
clock mode and offset, rigid bodies known).  The per-robot Pose keys are
used when ``cfg.per_robot_keys()``; both can be on.

The up axis is ``mocap.up_axis`` when the config has that field
(``auto``, ``y`` or ``z``), else ``auto``: y for NatNet (Motive's default),
z for ROS 2.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

from adp_service.config import Config, ConfigError
from adp_service.runtime import Node

from .frames import UpAxis, resolve_up_axis
from .sink import FrameSink, PoseSink

__all__ = ["run_mocap", "check_config", "up_axis", "frame_rate", "STATS_FILE"]

STATS_FILE = "mocap-stats.json"


def up_axis(cfg: Config) -> UpAxis:
    """The up axis of the configured source (see the module docstring)."""
    try:
        return resolve_up_axis(cfg.mocap.up_axis, cfg.mocap.kind)
    except ValueError as e:
        raise ConfigError(f"mocap.up_axis: {e}") from None


def check_config(cfg: Config) -> None:
    """Refuse a config the node cannot run.

    Raises
    ------
    ConfigError
        ``mocap.kind`` is ``none``; two robots track one body or share one
        key; a topic key is not a plain Zenoh key; the up axis is unknown.
    """
    if cfg.mocap.kind == "none":
        raise ConfigError(
            "mocap.kind is 'none' in this config: there is no pose source to run "
            "(set mocap.kind = 'natnet' or 'ros2')"
        )
    up_axis(cfg)
    if cfg.mocap.kind == "natnet":
        from .natnet_source import body_targets

        body_targets(cfg.robots)
    else:
        from .ros2_source import topic_keys

        topic_keys(cfg.mocap.topic, cfg.robots)


def _report(stats: dict, seconds: float) -> str:
    lines = [
        f"mocap check ({stats['kind']}, {seconds:g} s): {stats['frames']} frames, "
        f"{stats['bodies_published']} poses published, {stats['untracked_skipped']} untracked, "
        f"{stats['unmatched_bodies']} bodies of no robot, rejected {stats['rejected'] or 'none'}"
    ]
    src = stats.get("source", {})
    if stats["kind"] == "natnet":
        lines.append(
            f"  server: {src.get('app') or 'no answer'}, NatNet {src.get('natnet_version')}, "
            f"{src.get('mode')}, capture times from {src.get('time_mode')}, "
            f"rigid bodies {src.get('rigid_bodies')}"
        )
    fo = stats.get("frames_out")
    if fo is not None:
        age = fo["capture_to_publish_ms"]["p50"]
        lines.append(
            f"  frames: {fo['published']} PoseFrames ({fo['published'] / seconds:.1f}/s), "
            f"{fo['stale_bodies']} bodies sent stale, capture-to-publish p50 "
            f"{age if age is None else round(age, 3)} ms"
        )
    for rid, r in stats["robots"].items():
        age = r["capture_to_publish_ms"]
        rate = r["published"] / seconds if seconds > 0 else 0.0
        framed = "" if fo is None else f", valid in {fo['valid'][rid]} frames"
        lines.append(
            f"  {rid} ({r['body']}): {r['published']} poses ({rate:.1f}/s){framed}, untracked "
            f"{r['untracked_skipped']}, rejected {r['rejected'] or 'none'}, capture-to-publish "
            f"p50 {age['p50'] if age['p50'] is None else round(age['p50'], 3)} ms"
            + ("" if _got(stats, rid) else "  <- NO POSES")
        )
    return "\n".join(lines)


def run_mocap(cfg: Config, run_dir: Path, stop: threading.Event, check: float | None = None) -> int:
    """Run the configured pose source until ``stop`` is set (or for ``check`` seconds).

    Parameters
    ----------
    cfg : Config
        ``[mocap]``, the robots, the Zenoh endpoints and the prefix.
    run_dir : Path
        Where ``events.jsonl`` and ``mocap-stats.json`` go.
    stop : threading.Event
        Set it (e.g. from SIGTERM) to stop.
    check : float, optional
        Run this many seconds, print a report and return 0 only if every
        robot got a pose.

    Returns
    -------
    int
        0 after a clean stop, 1 if the source thread failed (or, with
        ``check``, a robot got no pose).

    Raises
    ------
    ConfigError
        ``check`` outside (0, 3600] s; see :func:`check_config`; an address
        that does not resolve; rosbags missing.
    TransportError
        The Zenoh session cannot be opened.
    OSError
        A NatNet socket cannot be bound.
    """
    import zenoh

    if check is not None and not 0 < check <= 3600:
        raise ConfigError(f"--check must be between 0 and 3600 s, got {check:g}")
    check_config(cfg)
    up = up_axis(cfg)
    kind = cfg.mocap.kind
    pubs: dict = {}
    labels = {r.id: (r.mocap_body if r.mocap_body is not None else r.id) for r in cfg.robots}
    if kind == "natnet":
        from .natnet_source import body_targets

        labels = body_targets(cfg.robots)[2]
    per_robot, use_frames = cfg.per_robot_keys(), cfg.use_frames()
    frame_pub: list = []
    with Node("mocap", cfg, run_dir, stop) as node:
        sink = PoseSink(
            labels,
            (lambda robot, payload: pubs[robot].put(payload)) if per_robot else None,
            node.rejects,
        )
        frames = (
            FrameSink(
                [r.id for r in cfg.robots],
                cfg.controller.pose_timeout,
                lambda payload: frame_pub[0].put(payload),
            )
            if use_frames
            else None
        )
        if kind == "natnet":
            from .natnet_source import NatNetSource

            source = NatNetSource(cfg.mocap, cfg.robots, up, sink, node.log, frames)
            source.open()  # a bind error is the user's to fix: before anything else starts
            node.on_close(source.close)
        else:
            from .ros2_pose import RosbagsMissing, require_rosbags

            try:
                require_rosbags()
            except RosbagsMissing as e:
                raise ConfigError(str(e)) from None
        session = node.open_session()
        for r in cfg.robots if per_robot else ():
            pubs[r.id] = session.declare_publisher(
                node.keys.pose(r.id), priority=zenoh.Priority.REAL_TIME, express=True
            )
        if use_frames:
            frame_pub.append(
                session.declare_publisher(
                    node.keys.pose_frame, priority=zenoh.Priority.REAL_TIME, express=True
                )
            )
        try:
            if kind == "natnet":
                node.spawn("natnet", source.run, node.halt)
                where = (
                    f"NatNet server {cfg.mocap.server}:{cfg.mocap.command_port} "
                    f"({source.client.mode})"
                )
            else:
                from .ros2_source import Ros2Source

                source = Ros2Source(session, cfg.mocap.topic, cfg.robots, up, sink, frames)
                source.start()
                where = "PoseStamped on " + ", ".join(source.keys.values())
                if frames is not None:
                    rate = frame_rate(cfg)
                    node.spawn("frames", source.run_frames, rate, node.halt)
                    where += f", assembled into frames at {rate:g} Hz"
            outs = (("per-robot Pose", per_robot), (f"PoseFrame on {node.keys.pose_frame}", frames))
            keys = [what for what, on in outs if on]
            node.log.log(
                "start",
                f"mocap up: {where}, up axis {up}; publishing {' and '.join(keys)}; tracking "
                + ", ".join(f"{rid} as {b}" for rid, b in labels.items()),
                run_dir=str(run_dir),
            )
            deadline = None if check is None else time.monotonic() + check
            node.wait(0.1, until=None if deadline is None else lambda: time.monotonic() >= deadline)
        finally:
            node.join()
            if kind == "ros2":
                source.stop()
        extra = {} if frames is None else {"frames_out": frames.stats()}
        stats = node.write_stats(
            kind=kind, up_axis=up, **sink.stats(), **extra, source=source.stats()
        )
        node.log.log(
            "shutdown",
            f"{stats['bodies_published']} poses published from {stats['frames']} frames"
            + ("" if frames is None else f", {stats['frames_out']['published']} PoseFrames")
            + f"; stats in {STATS_FILE}",
        )
    if node.fault.is_set():
        return 1
    if check is not None:
        print(_report(stats, check), flush=True)
        return 0 if all(_got(stats, rid) for rid in stats["robots"]) else 1
    return 0


def frame_rate(cfg: Config) -> float:
    """PoseFrames per second the ros2 source assembles: ``mocap.frame_rate_hz``, default
    ``controller.rate_hz``."""
    r = cfg.mocap.frame_rate_hz
    return cfg.controller.rate_hz if r is None else r


def _got(stats: dict, rid: str) -> int:
    """Poses of robot ``rid`` that went out: per-robot Poses, or valid entries of frames."""
    framed = stats.get("frames_out", {}).get("valid", {}).get(rid, 0)
    return stats["robots"][rid]["published"] or framed
