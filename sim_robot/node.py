"""The sim-robot process: the robot end of each robot's link, a simulated base behind it, and mocap.

The sim robot is what a lab deploys, with the hardware simulated:

* a ``udp`` robot gets the very :class:`robot_bridge.links.udp.robot.RobotEnd` and
  watchdog that ``robot-bridge agent`` runs on a robot, in front of a
  :class:`~sim_robot.physics.SimulatedRobot` instead of a Kobuki;
* a ``kobuki`` robot with ``link.tcp`` gets the Kobuki emulator
  (:mod:`sim_robot.kobuki_emulator`: the base's serial protocol over TCP);
* a ``ros2`` robot gets the ROS-2-like peer (:mod:`sim_robot.ros2_peer`:
  Twist in, odometry out, CDR on Zenoh).

Every robot's true pose is published as Pose by the simulated motion capture
(:mod:`sim_robot.mocap`).  Threads: one physics thread for the UDP robots
(``sim.physics_rate_hz`` on absolute monotonic deadlines; late ticks are
caught up and counted; the robot ends' watchdogs are checked each tick,
before stepping), one link thread per robot, one mocap thread; with frames on
(:func:`run_fleet`), the physics thread serves every robot's link too.  Liveliness
token ``{prefix}/alive/sim``; events on ``{prefix}/events/sim``.  On stop the
wheels are zeroed and ``{run_dir}/sim-stats.json`` is written.
"""

from __future__ import annotations

import math
import threading
from pathlib import Path

import numpy as np

from adp_service.config import Config, ConfigError
from adp_service.latency import LatencyStats
from adp_service.runtime import Node
from robot_bridge.links.udp.keys import resolve_key
from robot_bridge.links.udp.robot import RobotEnd, bind_link_socket

from .base import BaseParams
from .fleet import FleetPhysics, FleetRobots, serve_fleet
from .mocap import FrameMocapModel, MocapModel, MocapTrack, run_capture, run_frame_capture
from .physics import Physics, SimulatedRobot

__all__ = ["run_sim", "run_fleet", "check_config", "STATS_FILE"]

STATS_FILE = "sim-stats.json"


def check_config(cfg: Config) -> None:
    """Refuse what the config types let through but the simulator cannot use.

    Raises
    ------
    ConfigError
        ``sim.enabled`` is false; ``sim.seed`` is negative; ``sim.disturbance``
        or a robot's start pose is NaN or infinite; a kobuki robot on a
        serial ``device`` (the simulator can only stand in on ``tcp``).
    """
    if not cfg.sim.enabled:
        raise ConfigError(
            "sim.enabled is false in this config: the sim robot will not stand in for real robots"
        )
    if cfg.sim.seed < 0:
        raise ConfigError(f"sim.seed must be >= 0, got {cfg.sim.seed} - at `$.sim.seed`")
    if not all(math.isfinite(a) for a in cfg.sim.disturbance):
        raise ConfigError(
            f"sim.disturbance must be finite, got {cfg.sim.disturbance} - at `$.sim.disturbance`"
        )
    for r in cfg.robots:
        if not all(math.isfinite(a) for a in cfg.x0(r)):
            raise ConfigError(f"robot {r.id}: start pose x0 must be finite, got {cfg.x0(r)}")
        if r.link.kind == "kobuki" and r.link.tcp is None:
            raise ConfigError(
                f"robot {r.id}: the sim robot emulates a Kobuki on link.tcp only, "
                f"not on the serial device {r.link.device} - at `$.robots.link`"
            )


class _Standin:
    """A non-UDP robot's stand-in: its summary and true pose for the mocap, and its threads."""

    def __init__(self, robot, index, cfg, session, log):
        self.id = robot.id
        self.model = MocapModel(cfg.sim, index)
        params = BaseParams.from_config(robot, cfg.sim)
        if robot.link.kind == "kobuki":
            from .kobuki_emulator import KobukiEmulator, TcpPort, serve

            host, _, port = robot.link.tcp.rpartition(":")
            try:
                self.port = TcpPort(host, int(port))
            except OSError as e:
                raise OSError(
                    f"robot {robot.id}: cannot listen on tcp {robot.link.tcp}: {e.strerror or e}"
                ) from None
            self.sim = KobukiEmulator(params, cfg.x0(robot))
            self.body = lambda halt: serve(self.sim, self.port, halt)
            self.where = f"kobuki emulator on tcp {robot.link.tcp}"
        else:
            from .ros2_peer import Ros2Peer

            self.port = None
            self.sim = Ros2Peer(robot, params, cfg.x0(robot), session, log)
            self.body = self.sim.run
            self.where = f"ros2 peer on {self.sim.cmd_key}"

    def true_pose(self):
        return self.sim.true_pose()

    def halt(self):
        if hasattr(self.sim, "halt"):
            self.sim.halt()

    def summary(self) -> dict:
        out = self.sim.summary()
        out["poses_captured"] = self.model.captured
        out["poses_dropped"] = self.model.dropped
        return out

    def close(self):
        if self.port is not None:
            self.port.close()
        if hasattr(self.sim, "close"):
            self.sim.close()


def run_sim(cfg: Config, run_dir: Path, stop: threading.Event) -> int:
    """Run the simulated robots until ``stop`` is set.

    Parameters
    ----------
    cfg : Config
        Robots (ids, links, limits, geometry, start poses), the ``[sim]``
        table, Zenoh endpoints.
    run_dir : Path
        The run folder: ``keys/{id}.key`` (unless the robot names its
        ``key_file``), ``events.jsonl`` and ``sim-stats.json``.
    stop : threading.Event
        Set it (e.g. from SIGTERM) to stop the robots and return.

    Returns
    -------
    int
        0 after a clean stop, 1 if a worker thread failed.

    Raises
    ------
    ConfigError
        See :func:`check_config`; or a link key is missing or short.
    TransportError
        The Zenoh session cannot be opened.
    OSError
        A robot's link address cannot be bound.
    """
    import zenoh

    check_config(cfg)
    run_dir = Path(run_dir)
    if cfg.use_frames():
        return run_fleet(cfg, run_dir, stop)
    udp = [(i, r) for i, r in enumerate(cfg.robots) if r.link.kind == "udp"]
    link_keys = {r.id: resolve_key(r, run_dir) for _, r in udp}
    with Node("sim", cfg, run_dir, stop) as node:
        keys, log, halt = node.keys, node.log, node.halt
        sims = [SimulatedRobot(cfg, r, i) for i, r in udp]
        ends = [
            RobotEnd(
                r.id,
                link_keys[r.id],
                cfg.sim.cmd_timeout,
                s,
                f"udp/{r.link.host}:{r.link.port}",
                log,
                node.counters,
                node.rejects,
                cfg.sim.frame_window,
            )
            for s, (_, r) in zip(sims, udp)
        ]
        physics = Physics(sims, cfg.sim.physics_rate_hz, ends)
        socks = []
        for s in sims:
            socks.append(bind_link_socket(s.id, s.cfg.link.host, s.cfg.link.port))
            node.on_close(socks[-1].close)
        standins = []
        for i, r in enumerate(
            cfg.robots
        ):  # the emulators' TCP ports are bound before the bridge can look
            if r.link.kind == "kobuki":
                standins.append(_Standin(r, i, cfg, None, log))
                node.on_close(standins[-1].close)
        session = node.open_session()
        for i, r in enumerate(cfg.robots):  # the ROS-2-like peers need the session
            if r.link.kind == "ros2":
                standins.append(_Standin(r, i, cfg, session, log))
                node.on_close(standins[-1].close)
        try:
            tracks = [
                MocapTrack(
                    s.id,
                    s.true_pose,
                    s.model,
                    session.declare_publisher(
                        keys.pose(s.id), priority=zenoh.Priority.REAL_TIME, express=True
                    ),
                )
                for s in [*sims, *standins]
            ]
            node.spawn("physics", physics.run, halt)
            for end, sock in zip(ends, socks):
                node.spawn(f"link-{end.id}", end.serve, sock, halt)
            for st in standins:
                node.spawn(f"link-{st.id}", st.body, halt)
            node.spawn("mocap", run_capture, tracks, cfg.sim.mocap_rate_hz, halt)
            up = [
                f"{s.id} on udp {s.cfg.link.host}:{s.cfg.link.port} at "
                f"{tuple(round(a, 3) for a in cfg.x0(s.cfg))}"
                for s in sims
            ]
            up += [f"{st.id} as {st.where}" for st in standins]
            log.log("start", "sim up: " + ", ".join(up), run_dir=str(run_dir))
            node.wait()
        finally:  # whatever happened: stop the threads, then the wheels
            node.join()
            for s in [*sims, *standins]:
                s.halt()
        robots = {end.id: end.summary() for end in ends}
        robots.update({st.id: st.summary() for st in standins})
        pooled = LatencyStats.pooled([end.gate.latency for end in ends]).summary()
        node.write_stats(physics=physics.summary(), latency_ms=pooled, robots=robots)
        log.log("shutdown", f"wheels zeroed on {len(robots)} robot(s); stats in {STATS_FILE}")
    return node.exit_code


def run_fleet(cfg: Config, run_dir: Path, stop: threading.Event) -> int:
    """:func:`run_sim` with frames on: every ``udp`` robot in one :class:`FleetRobots`, its
    robot ends served by the physics thread (:func:`~sim_robot.fleet.serve_fleet`), one PoseFrame
    per capture on ``{prefix}/mocap/frame`` (and each robot's Pose on its own key when
    ``cfg.per_robot_keys()``).

    The Kobuki and ROS 2 stand-ins run as in :func:`run_sim`; their true poses go into the same
    frames.  Returns, raises and writes what :func:`run_sim` does.
    """
    import zenoh

    udp = [r for r in cfg.robots if r.link.kind == "udp"]
    link_keys = {r.id: resolve_key(r, run_dir) for r in udp}
    with Node("sim", cfg, run_dir, stop) as node:
        keys, log, halt = node.keys, node.log, node.halt
        fleet = FleetRobots(cfg, udp)
        ends = [
            RobotEnd(
                r.id,
                link_keys[r.id],
                cfg.sim.cmd_timeout,
                view,
                f"udp/{r.link.host}:{r.link.port}",
                log,
                node.counters,
                node.rejects,
                cfg.sim.frame_window,
            )
            for view, r in zip(fleet.views, udp)
        ]
        # each robot's frames counted on their own, however many robots (Counters' max_keys)
        node.counters.reserve([e.link_key for e in ends])
        # The fleet's latency samples stay within one robot's default reservoir in all, so the
        # sim's memory is flat after the first minute whatever the fleet's size.
        share = max(2048, LatencyStats().capacity // max(1, len(ends)))
        for end in ends:
            end.gate.latency = LatencyStats(capacity=share)
        physics = FleetPhysics(fleet, cfg.sim.physics_rate_hz, ends)
        socks = []
        for r in udp:
            socks.append(bind_link_socket(r.id, r.link.host, r.link.port))
            node.on_close(socks[-1].close)
        index = {r.id: i for i, r in enumerate(cfg.robots)}
        standins = []
        for r in cfg.robots:  # the emulators' TCP ports are bound before the bridge can look
            if r.link.kind == "kobuki":
                standins.append(_Standin(r, index[r.id], cfg, None, log))
                node.on_close(standins[-1].close)
        session = node.open_session()
        for r in cfg.robots:
            if r.link.kind == "ros2":
                standins.append(_Standin(r, index[r.id], cfg, session, log))
                node.on_close(standins[-1].close)
        ids = fleet.ids + [st.id for st in standins]
        model = FrameMocapModel(cfg.sim, len(ids))

        def true_poses():
            x, y, th = fleet.true_poses()
            if not standins:
                return x, y, th
            more = np.array([st.true_pose() for st in standins], dtype=float).reshape(-1, 3)
            return np.r_[x, more[:, 0]], np.r_[y, more[:, 1]], np.r_[th, more[:, 2]]

        try:
            rt = dict(priority=zenoh.Priority.REAL_TIME, express=True)
            frame_pub = session.declare_publisher(keys.pose_frame, **rt)
            pose_pubs = (
                [session.declare_publisher(keys.pose(i), **rt) for i in ids]
                if cfg.per_robot_keys()
                else None
            )
            node.spawn("physics", serve_fleet, ends, socks, physics, halt)  # and the links
            for st in standins:
                node.spawn(f"link-{st.id}", st.body, halt)
            node.spawn(
                "mocap",
                run_frame_capture,
                ids,
                true_poses,
                model,
                frame_pub,
                cfg.sim.mocap_rate_hz,
                halt,
                pose_pubs,
            )
            where = f"udp {udp[0].link.host}:{udp[0].link.port}" if udp else ""
            if len(udp) > 1:
                where += f" .. {udp[-1].link.host}:{udp[-1].link.port}"
            up = [f"{len(udp)} udp robot(s) on {where}"] if udp else []
            up += [f"{st.id} as {st.where}" for st in standins]
            log.log(
                "start",
                f"sim fleet up ({len(ids)} bodies, one frame per capture on "
                f"{keys.pose_frame}): " + ", ".join(up),
                run_dir=str(run_dir),
            )
            node.wait()
        finally:  # whatever happened: stop the threads, then the wheels
            node.join()
            fleet.halt()
            for st in standins:
                st.halt()
        for i, v in enumerate(fleet.views):
            v.captured, v.dropped = int(model.captured[i]), int(model.dropped[i])
        robots = {end.id: end.summary() for end in ends}
        for j, st in enumerate(standins, start=len(udp)):
            st.model.captured, st.model.dropped = int(model.captured[j]), int(model.dropped[j])
            robots[st.id] = st.summary()
        pooled = LatencyStats.pooled([end.gate.latency for end in ends]).summary()
        node.write_stats(
            physics=physics.summary(), frames=model.frames, latency_ms=pooled, robots=robots
        )
        log.log("shutdown", f"wheels zeroed on {len(robots)} robot(s); stats in {STATS_FILE}")
    return node.exit_code
