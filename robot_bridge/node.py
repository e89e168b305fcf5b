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
        keys, log, counters, rejects = node.keys, node.log, node.counters, node.rejects
        links = {}
        for r in cfg.robots:  # fail before touching Zenoh: keys, sockets, serial ports
            if r.link.kind != "ros2":
                links[r.id] = open_link(r, cfg.bridge, run_dir, rejects)
                node.on_close(links[r.id].close)
        session = node.open_session()
        for r in cfg.robots:
            if r.link.kind == "ros2":
                links[r.id] = open_link(r, cfg.bridge, run_dir, rejects, session)
                node.on_close(links[r.id].close)
        channels, subs = [], []
        stopping = node.halt
        try:
            for r in cfg.robots:
                ch = RobotChannel(
                    cfg.bridge,
                    r,
                    links[r.id],
                    keys.cmd(r.id),
                    keys.link(r.id),
                    log,
                    counters,
                    rejects,
                    session.declare_publisher(keys.link(r.id)),
                )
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
            stopping.set()
            for sub in subs:
                sub.undeclare()
            for ch in channels:
                ch.mailbox.close()  # the intake threads return
            node.join()
            for ch in channels:
                ch.send_stops()
        for ch in channels:
            ch.publish_stats()
        node.write_stats(robots={ch.id: ch.snapshot() for ch in channels})
        log.log("shutdown", f"stop frames sent to {len(channels)} robot(s); stats in {STATS_FILE}")
    return node.exit_code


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
        links = {}
        for r in cfg.robots:  # fail before touching Zenoh: keys, sockets, serial ports
            if r.link.kind == "udp":
                links[r.id] = open_udp_link(r, cfg.bridge, run_dir, rejects, shared=shared)
            elif r.link.kind != "ros2":
                links[r.id] = open_link(r, cfg.bridge, run_dir, rejects)
                node.on_close(links[r.id].close)
        session = node.open_session()
        for r in cfg.robots:
            if r.link.kind == "ros2":
                links[r.id] = open_link(r, cfg.bridge, run_dir, rejects, session)
                node.on_close(links[r.id].close)
        frame_key = keys.bridge_cmd(cfg.bridge.name)
        counters.reserve([frame_key])
        channels = [
            RobotChannel(
                cfg.bridge,
                r,
                links[r.id],
                keys.cmd(r.id),
                keys.link(r.id),
                log,
                counters,
                rejects,
                session.declare_publisher(keys.link(r.id)),
            )
            for r in cfg.robots
        ]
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
            stopping.set()
            for sub in subs:
                sub.undeclare()
            fleet.close()
            for ch in channels:
                ch.mailbox.close()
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
