"""The bridge process: Zenoh wheel commands in, commands on each robot's own link out.

For every robot of the config: a subscriber on its WheelCommand key
(newest command only; replaced ones are counted ``dropped``), the link adapter
its ``robots.link.kind`` asks for (see :mod:`robot_bridge.links`: authenticated
UDP frames, Kobuki serial packets, or ROS 2 Twists on Zenoh) and a
:class:`~robot_bridge.channel.RobotChannel` with its two threads.  The node
declares the liveliness token ``{prefix}/alive/bridge``, mirrors its events
on ``{prefix}/events/bridge`` and, on stop, sends stop frames to every robot
and writes ``{run_dir}/bridge-stats.json``.

UDP sockets and serial ports are opened before Zenoh, so a robot that cannot
be reached stops the node at once (exit 2); ros2 links need the session.
"""

from __future__ import annotations

import threading
from pathlib import Path

from adp_service.config import Config
from adp_service.runtime import Node
from adp_service.transport import undeclare_all

from .channel import RobotChannel
from .fleet import FleetBridge
from .links.base import open_link
from .links.udp.host import SharedSocket
from .links.udp.host import open_link as open_udp_link
from .links.udp.keys import resolve_key

__all__ = ["run_bridge", "run_fleet_bridge", "STATS_FILE"]

STATS_FILE = "bridge-stats.json"


def run_bridge(cfg: Config, run_dir: Path, stop: threading.Event) -> int:
    """Run the bridge until ``stop`` is set.

    Parameters
    ----------
    cfg : Config
        The lab config: robots (ids, link addresses, limits, keys), bridge
        rates and timeouts, Zenoh endpoints.
    run_dir : Path
        The run folder: ``keys/{id}.key`` (unless the robot names its
        ``key_file``), ``events.jsonl`` and ``bridge-stats.json`` live here.
    stop : threading.Event
        Set it (e.g. from SIGTERM) to stop the robots and return.

    Returns
    -------
    int
        0 after a clean stop, 1 if a worker thread failed (the robots were
        still sent stop frames).

    Raises
    ------
    ConfigError
        A missing or short link key.
    TransportError
        The Zenoh session cannot be opened.
    OSError
        A robot's UDP socket, serial port or serial-over-TCP bridge cannot be opened.
    """
    run_dir = Path(run_dir)
    for r in cfg.robots:  # a missing key stops the node before it writes anything
        if r.link.kind == "udp":
            resolve_key(r, run_dir)
    if cfg.use_frames():
        return run_fleet_bridge(cfg, run_dir, stop)
    with Node("bridge", cfg, run_dir, stop) as node:
        log = node.log
        links, session = _open_links(cfg, run_dir, node)
        channels, subs = [], []
        stopping = node.halt
        try:
            for r in cfg.robots:
                ch = _channel(cfg, node, session, r, links[r.id])
                channels.append(ch)
                sub = session.declare_subscriber(ch.cmd_key, ch.mailbox.put)
                subs.append(sub)
                node.spawn(f"intake-{r.id}", ch.intake, ch.mailbox)
                node.spawn(f"link-{r.id}", ch.service, stopping)
            log.log(
                "start",
                "bridge up: "
                + ", ".join(f"{r.id} -> {links[r.id].describe()}" for r in cfg.robots),
                run_dir=str(run_dir),
            )
            node.wait()
        finally:  # whatever happened: quiet the intake, then stop every robot
            _quiet(stopping, subs, channels)
            node.join()
            for ch in channels:
                ch.send_stops()
        for ch in channels:
            ch.publish_stats()
        node.write_stats(robots={ch.id: ch.snapshot() for ch in channels})
        log.log("shutdown", f"stop frames sent to {len(channels)} robot(s); stats in {STATS_FILE}")
    return node.exit_code


def _quiet(stopping: threading.Event, subs, channels) -> None:
    """Take no more commands: ``stopping`` set, the subscribers undeclared, every mailbox
    closed (the intake threads return)."""
    stopping.set()
    undeclare_all(*subs)  # best effort: one whose callback runs now may raise "Already borrowed"
    for ch in channels:
        ch.mailbox.close()


def _open_links(cfg: Config, run_dir: Path, node: Node, shared: SharedSocket | None = None):
    """Every robot's link, and the node's session: what can fail first (keys, sockets, serial
    ports, the ``udp`` robots on ``shared`` when given), then Zenoh, then the ros2 links that
    need it.  ``(links by robot id, session)``."""
    links = {}
    for r in cfg.robots:
        if r.link.kind == "udp" and shared is not None:
            links[r.id] = open_udp_link(r, cfg.bridge, run_dir, node.rejects, shared=shared)
        elif r.link.kind != "ros2":
            links[r.id] = open_link(r, cfg.bridge, run_dir, node.rejects)
            node.on_close(links[r.id].close)
    session = node.open_session()
    for r in cfg.robots:
        if r.link.kind == "ros2":
            links[r.id] = open_link(r, cfg.bridge, run_dir, node.rejects, session)
            node.on_close(links[r.id].close)
    return links, session


def _channel(cfg: Config, node: Node, session, robot, link) -> RobotChannel:
    """The robot's channel over ``link``, its LinkStats publisher declared."""
    keys = node.keys
    return RobotChannel(
        cfg.bridge,
        robot,
        link,
        keys.cmd(robot.id),
        keys.link(robot.id),
        node.log,
        node.counters,
        node.rejects,
        session.declare_publisher(keys.link(robot.id)),
    )


def run_fleet_bridge(cfg: Config, run_dir: Path, stop: threading.Event) -> int:
    """:func:`run_bridge` with frames on: every robot served from the CommandFrames on
    ``{prefix}/bridges/{bridge.name}/cmd`` (and from its own WheelCommand key when
    ``cfg.per_robot_keys()``), every ``udp`` robot on one socket (:class:`FleetBridge`).

    Returns, raises and writes what :func:`run_bridge` does; the stats file adds ``fleet``.
    """
    with Node("bridge", cfg, run_dir, stop) as node:
        keys, log, counters, rejects = node.keys, node.log, node.counters, node.rejects
        shared = SharedSocket(rejects)
        node.on_close(shared.close)
        links, session = _open_links(cfg, run_dir, node, shared)
        frame_key = keys.bridge_cmd(cfg.bridge.name)
        counters.reserve([frame_key])
        channels = [_channel(cfg, node, session, r, links[r.id]) for r in cfg.robots]
        # each robot's replies counted on their own, however many robots (Counters' max_keys)
        counters.reserve([link.key for link in links.values()])
        if cfg.per_robot_keys():
            counters.reserve([ch.cmd_key for ch in channels])
        fleet = FleetBridge(
            cfg.bridge.name,
            frame_key,
            channels,
            shared,
            counters,
            rejects,
            log,
            cfg.bridge.cmd_timeout,
            cfg.bridge.stats_rate_hz,
        )
        subs = []
        stopping = node.halt
        try:
            subs.append(session.declare_subscriber(frame_key, fleet.on_frame))
            for i, ch in enumerate(channels):
                if fleet.served[i]:
                    if cfg.per_robot_keys():
                        subs.append(session.declare_subscriber(ch.cmd_key, fleet.on_command(i)))
                    continue
                if cfg.per_robot_keys():
                    subs.append(session.declare_subscriber(ch.cmd_key, ch.mailbox.put))
                node.spawn(f"intake-{ch.id}", ch.intake, ch.mailbox)
                node.spawn(f"link-{ch.id}", ch.service, stopping)
            node.spawn("fleet-send", fleet.send_loop)
            node.spawn("fleet-link", fleet.service, stopping)
            others = [
                f"{ch.id} -> {ch.link.describe()}" for ch, s in zip(channels, fleet.served) if not s
            ]
            log.log(
                "start",
                f"bridge up: {len(fleet.udp)} udp robot(s) on one socket"
                + (f" ({fleet.udp[0].id} .. {fleet.udp[-1].id})" if fleet.udp else "")
                + (", " + ", ".join(others) if others else "")
                + f"; commands from {frame_key}",
                run_dir=str(run_dir),
            )
            node.wait()
        finally:  # whatever happened: quiet the intake, then stop every robot
            fleet.close()
            _quiet(stopping, subs, channels)
            node.join()
            fleet.send_stops()
            for ch, served in zip(channels, fleet.served):
                if not served:
                    ch.send_stops()
        for ch in channels:
            ch.publish_stats()
        node.write_stats(robots={ch.id: ch.snapshot() for ch in channels}, fleet=fleet.summary())
        log.log("shutdown", f"stop frames sent to {len(channels)} robot(s); stats in {STATS_FILE}")
    return node.exit_code
