"""The controller node: poses in, wheel commands out, one loop per robot.

For every robot in the config it subscribes to ``{prefix}/robots/{id}/pose``
and, on each new valid pose, runs the configured law through the control
core (:func:`adp_service.core.control_step`) with the measured time step,
limits the command to the robot's actuators, and publishes a
:class:`~adp_service.messages.WheelCommand` at once; the reference and a
:class:`~adp_service.messages.ControllerState` follow at ``state_rate_hz``.
A queryable on ``{prefix}/robots/*/state`` answers with the current state.

Safety, owned here and not in the core:

* a pose that does not decode, is for another robot, is stamped too far in
  the past or future, is older than the last one, or is captured ahead of
  the robot's own pose stream (:mod:`adp_service.pose_streams`) is
  rejected, counted and logged, and changes nothing;
* when two pose streams claim one robot it is stopped (``two_streams``
  event) until one is left;
* when the newest pose is older than ``pose_timeout`` (on the monotonic
  clock: a wall-clock step neither fakes nor delays it) the robot is stopped
  (stop command), its weights are frozen and the trajectory clock pauses, so
  tracking resumes where it left off when poses return;
* at the end of the trajectory, on SIGINT/SIGTERM/SIGHUP, or on an exception, stop
  commands are published before the node exits.

The trajectory clock starts at the capture time of the first valid pose.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from pathlib import Path

from . import checkpoint
from .config import Config, ConfigError, RobotConfig
from .core import (
    TRAJECTORIES,
    CostAccumulator,
    Limits,
    hold_sample,
    make_law,
    named_trajectory,
    parse_profile_csv,
    saturate,
)
from .core.metrics import PAPER_PERIODS, RunningSummary
from .core.reference import shifted
from .core.step import control_step
from .keys import robot_of
from .latency import LatencyStats
from .messages import (
    SCHEMA_VERSION,
    ControllerState,
    MessageRejected,
    Pose,
    Reference,
    WheelCommand,
    check_header,
    decode_as,
    encode,
)
from .ownership import Ownership, SoleOwner
from .pose_streams import TOLERANCE_FRAMES, CaptureStreams
from .transport import undeclare_all

__all__ = [
    "Controller",
    "RobotLoop",
    "StreamConflict",
    "intake_pose",
    "check_capture_time",
    "make_reference",
    "run_controller",
    "main",
]

NODE = "controller"
SETTLE_THRESHOLD = 0.05
"""Error norm (m) below which the summary counts the robot as settled."""


class StreamConflict(MessageRejected):
    """Two pose streams claim one robot (reason ``conflict``); ``stopped``: this pose stopped it."""

    def __init__(self, stopped: bool):
        super().__init__("conflict", "two pose streams claim this robot: stopped until one is left")
        self.stopped = stopped


def make_reference(cfg: Config):
    """The reference the config asks for."""
    c = cfg.controller
    if c.trajectory in TRAJECTORIES:
        return named_trajectory(c.trajectory)
    try:
        text = Path(c.trajectory_file).read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"trajectory_file {c.trajectory_file}: {e.strerror}") from None
    except UnicodeDecodeError as e:
        raise ConfigError(
            f"trajectory_file {c.trajectory_file}: not UTF-8 text (byte {e.start}): "
            "expected a CSV with header t,x,y"
        ) from None
    try:
        return parse_profile_csv(text)
    except ValueError as e:
        raise ConfigError(f"trajectory_file {c.trajectory_file}: {e}") from None


class ControlLoop:
    """What every control loop takes from the config, one robot's (:class:`RobotLoop`) or a
    fleet's (:class:`~adp_service.fleet.FleetLoop`): the law, the reference it tracks, the
    run's ``duration`` (s), the ``pose_timeout`` (s), the ``nominal_dt`` (s: the step of a first
    pose and of one after a pause) and the judge of the pose stream (``streams``)."""

    def __init__(self, law, reference, duration: float, cfg: Config):
        self.law = law
        self.reference = reference
        self.duration = duration
        self.pose_timeout = cfg.controller.pose_timeout
        self.nominal_dt = 1.0 / cfg.controller.rate_hz
        self.streams = CaptureStreams(TOLERANCE_FRAMES / cfg.controller.rate_hz)


class RobotLoop(ControlLoop):
    """The control loop of one robot: pure bookkeeping around the core, no I/O.

    ``on_pose(pose, now)`` returns the command to publish (or None when the
    pose is rejected: it raises MessageRejected); ``check_stale(now)``
    returns a stop command when the pose went stale.
    """

    holding_modes: tuple[str, ...] = ("done",)
    """Modes in which a pose is taken (clock, streams) but answered with a stop, no step."""

    def __init__(self, robot: RobotConfig, law, reference, duration: float, cfg: Config, R, Q):
        super().__init__(law, reference, duration, cfg)
        self.robot = robot
        self.limits: Limits = robot.limits
        self.W = tuple(law.initial_weights())
        self.cost = CostAccumulator(R, Q)
        self.mode = "idle"
        self.t_start: float | None = None  # trajectory time 0 (pose capture clock)
        self.paused = 0.0  # seconds the trajectory clock was paused while stale
        self.stale_since: float | None = None
        self.last_capture: float | None = None
        self.last_rx: float | None = None
        self.last_cmd = (0.0, 0.0)
        self.last_z = (0.0, 0.0, 0.0)
        self.t = 0.0
        self.seq = 0
        # The summary's figures, kept running: no per-pose history, memory flat however long.
        self.metrics = RunningSummary(PAPER_PERIODS, SETTLE_THRESHOLD)
        self.stale_events = 0
        self.conflicts = 0  # times two pose streams claimed this robot and it was stopped

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def on_pose(self, p: Pose, now: float):
        """Step for a pose received at ``now`` (monotonic s); returns (v, w, w_left, w_right, stop).

        Raises :class:`MessageRejected` (nothing changes) for a pose not after the last one
        (``order``) or outside the robot's pose stream (``outlier``, see
        :mod:`adp_service.pose_streams`), and :class:`StreamConflict` when two streams claim
        the robot (``stopped`` tells whether this pose stopped it).
        """
        verdict = self.streams.judge(p.capture_time, now)
        if (
            self.last_capture is not None
            and p.capture_time <= self.last_capture
            and verdict.last_ok
        ):
            raise MessageRejected(
                "order", f"capture time {p.capture_time:.6f} not after the last one"
            )
        if verdict.conflict:
            stopped = self.hold(now) if self.mode == "tracking" else False
            self.conflicts += stopped
            raise StreamConflict(stopped)
        if not verdict.take:
            raise MessageRejected(
                "outlier", f"capture time {verdict.ahead_s:+.3f} s ahead of the robot's pose stream"
            )
        self.streams.taken(p.capture_time, now)
        if self.last_capture is not None and p.capture_time <= self.last_capture:
            # the last pose taken was an outlier (taken while the window filled): go on from here
            self.stale_since = self.stale_since if self.stale_since is not None else now
        if self.mode in self.holding_modes:
            self.last_capture, self.last_rx = p.capture_time, now
            return (0.0, 0.0, 0.0, 0.0, True)
        resumed = False
        if self.t_start is None:
            self.t_start = p.capture_time
            dt = self.nominal_dt
        elif self.last_capture is None:  # the first pose after a takeover (ownership.adopt)
            dt = self.nominal_dt
        else:
            dt = p.capture_time - self.last_capture
        if self.stale_since is not None:
            self.paused += (
                p.capture_time - self.last_capture
            )  # the gap does not advance the trajectory
            self.stale_since = None
            dt = self.nominal_dt
            resumed = True
        self.last_capture, self.last_rx = p.capture_time, now
        self.t = p.capture_time - self.t_start - self.paused
        if self.t > self.duration:
            self.mode = "done"
            return (0.0, 0.0, 0.0, 0.0, True)
        self.mode = "tracking"
        ref = hold_sample(self.reference, self.t)
        step = control_step(self.law, (p.x, p.y, p.theta), ref, self.W, dt)
        sat = saturate(step.v, step.w, self.limits, self.robot.drive, self.last_cmd, dt)
        if not resumed:
            self.cost.add(dt, self.last_cmd[0], self.last_cmd[1], step.z)
        self.W = step.W
        self.last_cmd = (sat.v, sat.w)
        self.last_z = tuple(step.z)
        self.ref = ref
        self.metrics.add(self.t, self.cost.Jc, self.cost.Je, math.sqrt(sum(c * c for c in step.z)))
        return (sat.v, sat.w, sat.w_left, sat.w_right, False)

    def check_stale(self, now: float) -> bool:
        """True once when the pose goes stale (the caller publishes a stop); ``now`` monotonic s."""
        if (
            self.mode == "tracking"
            and self.last_rx is not None
            and now - self.last_rx > self.pose_timeout
        ):
            self.stale_events += 1
            return self.hold(now)
        return False

    def hold(self, now: float) -> bool:
        """Stop the robot: mode ``stale``, weights frozen, trajectory clock paused; True."""
        self.mode = "stale"
        self.stale_since = now
        self.last_cmd = (0.0, 0.0)
        return True

    def weights_of(self, law: str) -> tuple:
        """The weights this loop holds for ``law`` (the checkpoint's): its own law's."""
        return self.W

    @property
    def steps(self) -> int:
        """Control steps taken."""
        return self.metrics.n

    def summary(self) -> dict:
        out = {
            "mode": self.mode,
            "steps": self.metrics.n,
            "W_final": list(self.W),
            "stale_events": self.stale_events,
            "stream_conflicts": self.conflicts,
        }
        out.update(self.metrics.summary())
        return out


def check_capture_time(p: Pose, now: float, max_age: float, max_future: float = 0.5) -> None:
    """Reject a pose whose capture time is in the future or older than ``max_age`` (s).

    The header's ``stamp`` is checked by :func:`check_header`; the capture
    time drives the trajectory clock, so it gets the same coarse window
    (``now`` is wall time).  The fine check is the robot's own pose stream
    (:mod:`adp_service.pose_streams`), in :meth:`RobotLoop.on_pose`.
    """
    if p.capture_time > now + max_future:
        raise MessageRejected("future", f"captured {p.capture_time - now:.3f} s in the future")
    if p.capture_time < now - max_age:
        raise MessageRejected(
            "stale", f"captured {now - p.capture_time:.3f} s ago (limit {max_age} s)"
        )


def intake_pose(loop: RobotLoop, data: bytes, robot: str, wall: float, mono: float, max_age: float):
    """Decode, check and step one pose payload for ``robot``; returns (pose, loop.on_pose's tuple).

    ``wall`` (Unix s) judges the stamps' coarse window; ``mono`` (monotonic s) is the receive
    time every timeout runs on.  Raises :class:`MessageRejected`; a rejected pose changes nothing.
    """
    p = decode_as(Pose, data)
    check_header(p, robot, wall, max_age)
    check_capture_time(p, wall, max_age)
    return p, loop.on_pose(p, mono)


class Controller:
    """The controller node: one owner of the loop, with named steps.

    In the spirit of nav2's controller server (``computeControl``,
    ``computeAndPublishVelocity``, ``publishZeroVelocity``): :meth:`run`
    owns the session, the wait loop and the order of shutdown, on the
    shared :class:`~adp_service.runtime.Node` shell; each thing it does is
    one method:

    * :meth:`resume_from_checkpoint`, :meth:`save_checkpoints`: the learned
      weights across restarts;
    * :meth:`check_rate`: the start-up rate check (the core's
      :func:`~adp_service.core.sim.rate_check`, a pure simulation);
    * :meth:`intake`: one pose sample in (decode, check, :meth:`step`,
      :meth:`publish`), or a rejection counted and logged;
    * :meth:`step`: the robot's loop for one pose (:func:`intake_pose`,
      :meth:`RobotLoop.on_pose`);
    * :meth:`publish`: the command at once, the state and reference at
      ``state_rate_hz``;
    * :meth:`publish_stop`: the one place a stop goes out (stale pose, two
      pose streams, shutdown);
    * :meth:`tick`: the wait loop's period: checkpoints and the stale-pose
      watchdog;
    * :meth:`answer_state`: the state queryable;
    * :meth:`summary`: what ``controller-stats.json`` holds.

    ``wall`` and ``mono`` are the clocks (Unix s, monotonic s), injectable
    for tests: wall time only judges stamps; every timeout runs on ``mono``.
    """

    def __init__(
        self,
        cfg: Config,
        run_dir: Path,
        stop: threading.Event,
        duration: float | None = None,
        *,
        wall=time.time,
        mono=time.monotonic,
        name: str | None = None,
    ):
        from .runtime import Node

        self.name = name or cfg.controller.name  # the node's name and its commands' owner
        cfg.controller.role(self.name)  # ConfigError for a name the config does not know
        self.cfg = cfg
        self.wall, self.mono = wall, mono
        adp, bc = cfg.gains()
        self.law = make_law(cfg.controller.law, adp, bc, cfg.controller.nh)
        self.law_gains = bc if self.law.name == "bc" else adp
        self.reference = make_reference(cfg)
        self.duration = duration if duration is not None else cfg.duration()
        self.loops = {  # each robot tracks the trajectory moved by its offset
            r.id: RobotLoop(
                r, self.law, shifted(self.reference, r.offset), self.duration, cfg, adp.R, adp.Q
            )
            for r in cfg.robots
        }
        self.service = None  # service mode: missions at run time (adp_service/service.py)
        if cfg.controller.mode == "service":
            from .service import MissionService

            self.service = MissionService(self, adp.R, adp.Q)  # replaces the loops
        self.locks = {r: threading.Lock() for r in self.loops}
        # one robot's latencies: {p50, p99, max, n} over a sample of 8192 at most
        self.latencies = {r: LatencyStats(capacity=8192, quartiles=False) for r in self.loops}
        self.done = threading.Event()
        self.node = Node(self.name, cfg, run_dir, stop)
        self.log = self.node.log
        self.ckpt_dir = (
            Path(cfg.controller.checkpoint_dir) if cfg.controller.checkpoint_dir else Path(run_dir)
        )
        self.state_period = 1.0 / cfg.controller.state_rate_hz
        self.last_state = {
            r: -math.inf for r in self.loops
        }  # monotonic s of the last state published
        self.pubs: dict[str, tuple] = {}  # robot -> (command, state, reference) publishers
        self._next_ckpt = math.inf
        self.fleet = None  # the frame path (adp_service.fleet), when the lab uses pose frames
        if cfg.use_frames():
            from .fleet import FleetNode

            self.fleet = FleetNode(self)
        # which robots this controller drives now; on frames, the one controller drives them all
        self.own = Ownership(self, self.name) if self.fleet is None else SoleOwner(self.name)
        c = cfg.controller
        if self.service is not None and (c.roles or c.standby_for):
            # several controllers share the robots: a mission goes to the robot's owner only
            self.service.owns = self.own.drives

    # --- the weights across restarts ----------------------------------------------------------

    def resume_from_checkpoint(self) -> None:
        """Start each robot from its checkpointed weights when ``resume`` is on and one is valid."""
        if not (self.cfg.controller.resume and self.law.n_weights):
            return
        for r, loop in self.loops.items():
            try:
                got = checkpoint.load(
                    self.ckpt_dir, r, self.law.name, self.law_gains, self.law.n_weights
                )
            except checkpoint.CheckpointRefused as e:
                self.log.log(
                    "checkpoint_refused",
                    f"{e}; starting from the configured initial weights",
                    level="warn",
                    robot=r,
                )
                continue
            if got is not None:
                loop.W = tuple(got[0])
                self.log.log(
                    "checkpoint_resume",
                    f"resuming from {got[1].get('file') or checkpoint.path_for(self.ckpt_dir, r)} "
                    f"(saved at trajectory t = {got[1]['t']:.2f} s)",
                    robot=r,
                    W=list(loop.W),
                )

    def save_checkpoints(self) -> None:
        """Write every robot's weights and trajectory time (a write error is logged, not raised)."""
        if not self.law.n_weights:
            return
        if self.fleet is not None:  # one file for the whole fleet, which this controller drives
            # alone: the config refuses standbys on frames, so no robot's weights here are idle
            loops = self.loops.values()
            W = [w for loop in loops for w in loop.weights_of(self.law.name)]
            self.save_fleet_checkpoint(list(self.loops), W, [loop.t for loop in loops])
            return
        for r, loop in self.loops.items():
            if not self.own.drives(r):  # the owner's checkpoint, not a standby's idle weights
                continue
            with self.locks[r]:
                W, t = loop.weights_of(self.law.name), loop.t
            self.save_checkpoint(r, W, t)

    def save_checkpoint(self, robot: str, W, t: float) -> None:
        """Write one robot's weights ``W`` at trajectory time ``t`` (s); a write error is
        logged, not raised (the fleet's checkpoint worker writes through this too)."""
        try:
            checkpoint.save(self.ckpt_dir, robot, self.law.name, self.law_gains, W, t, self.wall())
        except OSError as e:
            self.log.log(
                "checkpoint_error",
                f"cannot write checkpoint: {e.strerror}",
                level="error",
                robot=robot,
            )

    def save_fleet_checkpoint(self, robots: list[str], W, t) -> None:
        """Write the fleet's one checkpoint file (``W`` robot by robot, ``t[k]`` for
        ``robots[k]``: :func:`~adp_service.checkpoint.save_fleet`); a write error is logged,
        not raised."""
        try:
            checkpoint.save_fleet(
                self.ckpt_dir,
                robots,
                self.law.name,
                self.law_gains,
                self.law.n_weights,
                W,
                t,
                self.wall(),
            )
        except OSError as e:
            self.log.log(
                "checkpoint_error",
                f"cannot write the fleet checkpoint: {e.strerror}",
                level="error",
            )

    def check_rate(self) -> None:
        """Warn, with the numbers, when the configured loop rate is too low for the law, gains."""
        import warnings

        import msgspec

        from .core import SCENARIOS
        from .core.sim import rate_check

        cfg = self.cfg
        adp, bc = cfg.gains()
        sc = msgspec.structs.replace(
            SCENARIOS[cfg.controller.scenario], adp=adp, bc=bc, nh=cfg.controller.nh
        )
        law = make_law(self.law.name, sc.adp, sc.bc, sc.nh)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            r = rate_check(
                law,
                sc.make_reference(),
                sc.x0,
                sc.duration,
                cfg.controller.rate_hz,
                R=sc.adp.R,
                Q=sc.adp.Q,
                limits=cfg.robots[0].limits,
            )
        msg = r.describe(self.law.name, sc.name)
        if r.ok:
            self.log.log("rate_check", f"loop rate ok: {msg}")
        else:
            self.log.log("rate_check", f"loop rate too low for these gains: {msg}", level="warn")

    # --- messages -------------------------------------------------------------------------------

    def cmd_msg(self, loop: RobotLoop, v, w, wl, wr, stop_flag, pose_time) -> bytes:
        return encode(
            WheelCommand(
                schema=SCHEMA_VERSION,
                robot=loop.robot.id,
                seq=loop.next_seq(),
                stamp=self.wall(),
                w_left=wl,
                w_right=wr,
                v=v,
                w=w,
                stop=stop_flag,
                pose_time=pose_time,
                owner=self.name,
                epoch=self.own.epoch(loop.robot.id),
            )
        )

    def state_msg(self, loop: RobotLoop, latency_ms: float) -> ControllerState:
        return ControllerState(
            schema=SCHEMA_VERSION,
            robot=loop.robot.id,
            seq=loop.seq,
            stamp=self.wall(),
            t=loop.t,
            law=loop.law.name,
            mode=loop.mode,
            z=loop.last_z,
            u=loop.last_cmd,
            W=list(loop.W),
            Jc=loop.cost.Jc,
            Je=loop.cost.Je,
            latency_ms=latency_ms,
        )

    def reference_msg(self, loop: RobotLoop, stamp: float) -> bytes:
        """The reference ``loop`` tracked at its last step, encoded."""
        r = loop.ref
        return encode(
            Reference(
                schema=SCHEMA_VERSION,
                robot=loop.robot.id,
                seq=loop.seq,
                stamp=stamp,
                t=loop.t,
                x=r.x,
                y=r.y,
                theta=r.theta,
                v=r.v,
                w=r.w,
            )
        )

    # --- the named steps ------------------------------------------------------------------------

    def intake(self, key: str, payload: bytes) -> None:
        """One pose sample in: step and publish, or count and log why it was refused (no change)."""
        rx, rx_mono = self.wall(), self.mono()
        parts = robot_of(key, self.cfg.prefix)
        robot = parts[0] if parts else ""
        loop = self.loops.get(robot)
        try:
            if loop is None:
                raise MessageRejected("robot", f"no robot {robot!r} in the config")
            if not self.own.drives(robot):  # standing by: another controller drives it
                self.node.counters.ok(key)
                return
            with self.locks[robot]:
                was_stale = loop.mode == "stale"
                p, out = self.step(robot, loop, payload, rx, rx_mono)
                self.publish(robot, loop, out, p, rx, rx_mono)
                if self.service is not None:
                    self.service.after_pose(robot, loop)
                if was_stale:
                    self.log.log("resume", "poses are back: tracking resumes", robot=robot)
                if loop.mode == "done" and all(lp.mode == "done" for lp in self.loops.values()):
                    self.done.set()
            self.node.counters.ok(key)
        except MessageRejected as e:
            # counted every time; logged at most once a second per key and reason
            self.node.rejects.reject(key, e.reason, e.detail, robot=robot)

    def step(self, robot: str, loop: RobotLoop, payload: bytes, rx: float, rx_mono: float):
        """The robot's loop for one pose payload: (pose, (v, w, w_left, w_right, stop)).

        Raises MessageRejected.

        Two pose streams claiming the robot stop it here (once, with a ``two_streams`` event).
        """
        try:
            return intake_pose(loop, payload, robot, rx, rx_mono, self.cfg.controller.max_pose_age)
        except StreamConflict as e:
            if e.stopped:
                self.publish_stop(robot, loop)
                self.log.log(
                    "two_streams",
                    "two pose streams claim this robot: stopped, weights frozen, until one is left",
                    level="warn",
                    robot=robot,
                )
            raise

    def publish(self, robot: str, loop: RobotLoop, out, p: Pose, rx: float, rx_mono: float) -> None:
        """The command now; the state and the reference at ``state_rate_hz``."""
        if not self.own.drives(robot):
            return
        v, w, wl, wr, stop_flag = out
        cmd_pub, state_pub, ref_pub = self.pubs[robot]
        self.own.note_done(robot, loop.mode)
        cmd_pub.put(self.cmd_msg(loop, v, w, wl, wr, stop_flag, p.capture_time))
        lat = (self.mono() - rx_mono) * 1e3
        self.latencies[robot].add(lat)
        if rx_mono - self.last_state[robot] >= self.state_period:
            self.last_state[robot] = rx_mono
            state_pub.put(encode(self.state_msg(loop, lat)))
            if loop.mode == "tracking":
                ref_pub.put(self.reference_msg(loop, rx))

    def publish_stop(self, robot: str, loop: RobotLoop, times: int = 1) -> None:
        """Zero speed ``times`` times, then the state: the stop for every cause (under the lock)."""
        if not self.own.drives(robot):  # only the owner commands the robot, stops included
            return
        cmd_pub, state_pub, _ = self.pubs[robot]
        self.own.note_done(robot, loop.mode)
        for _ in range(times):
            cmd_pub.put(self.cmd_msg(loop, 0.0, 0.0, 0.0, 0.0, True, 0.0))
        state_pub.put(encode(self.state_msg(loop, 0.0)))

    def tick(self) -> None:
        """The wait loop's period: checkpoints when due, the stale-pose watchdog (monotonic)."""
        now = self.mono()
        if self.fleet is not None:  # checkpoints from its worker thread
            self.fleet.tick()
            return
        if now >= self._next_ckpt:
            self.save_checkpoints()
            self._next_ckpt = self.mono() + self.cfg.controller.checkpoint_interval
        for r, loop in self.loops.items():
            with self.locks[r]:
                if loop.check_stale(now):
                    self.publish_stop(r, loop)
                    self.log.log(
                        "stale_pose",
                        f"no pose for {now - loop.last_rx:.3f} s: robot stopped, weights frozen",
                        level="warn",
                        robot=r,
                    )
        if self.service is not None:
            self.service.tick(now)
        self.own.tick(now)

    def answer_state(self, query, state_keys) -> None:
        """Reply with the state of every robot whose state key the query names (none for others)."""
        with query:
            for r, ke in state_keys.items():
                if ke.intersects(query.key_expr):
                    if self.fleet is not None:
                        self.fleet.sync(r)
                    with self.locks[r]:
                        payload = encode(self.state_msg(self.loops[r], 0.0))
                    query.reply(ke, payload)

    def summary(self) -> dict:
        """``controller-stats.json`` beyond the node's fields: law, duration, robots' figures."""
        if self.fleet is not None:
            self.fleet.sync()
        robots = {}
        for r, loop in self.loops.items():
            s = loop.summary()
            s["latency_ms"] = self.latencies[r].summary()
            robots[r] = s
        own = self.own.summary()
        for r, s in robots.items():
            s.update(own["roles"].get(r, {}))  # role, epoch, finished_at
        out = {"law": self.law.name, "duration": self.duration, "robots": robots, "ownership": own}
        if self.fleet is not None:
            out.update(self.fleet.summary_into(robots))
        else:
            out["latency_ms"] = LatencyStats.pooled(self.latencies.values()).summary()
        return out

    # --- the loop owner -------------------------------------------------------------------------

    def run(self) -> int:
        """Serve every robot until the trajectory ends or ``stop`` is set; stops on the way out."""
        import zenoh

        cfg, node, keys = self.cfg, self.node, self.node.keys
        with node:
            session = node.open_session(token=False)  # the token once the subscribers are declared
            self.resume_from_checkpoint()
            if cfg.controller.rate_check:
                self.check_rate()
            per_robot = self.loops if self.fleet is None else {}  # frames: the fleet's own keys
            self.pubs = {
                r: (
                    session.declare_publisher(
                        keys.cmd(r),
                        priority=zenoh.Priority.REAL_TIME,
                        express=True,
                        congestion_control=zenoh.CongestionControl.DROP,
                    ),
                    session.declare_publisher(keys.state(r)),
                    session.declare_publisher(keys.reference(r)),
                )
                for r in per_robot
            }
            subs = self.own.start(session)  # owner or standby for each robot (ownership.py)
            state_keys = {r: zenoh.KeyExpr(keys.state(r)) for r in self.loops}
            subs += [
                session.declare_subscriber(
                    keys.pose(r), lambda s: self.intake(str(s.key_expr), s.payload.to_bytes())
                )
                for r in per_robot
            ]
            if self.fleet is not None:  # every robot from the pose frames
                subs += self.fleet.open(session)
                node.spawn(
                    "checkpoints",
                    self.fleet.save_checkpoints,
                    node.halt,
                    cfg.controller.checkpoint_interval,
                )
            subs.append(
                session.liveliness().declare_subscriber(
                    keys.all_alive, self._on_alive, history=True
                )
            )
            subs.append(
                session.declare_queryable(
                    f"{cfg.prefix}/robots/*/state", lambda q: self.answer_state(q, state_keys)
                )
            )
            if self.service is not None:
                subs += self.service.declare(session)
            subs.append(session.liveliness().declare_token(keys.alive(self.name)))
            self.log.log(
                "start",
                f"law {self.law.name}, trajectory {cfg.controller.trajectory} "
                f"({self.duration:g} s), robots {', '.join(self.loops)}",
            )
            self._next_ckpt = self.mono() + cfg.controller.checkpoint_interval
            why = "stop signal"
            try:
                why = node.wait(0.01, until=self.done.is_set, every=self.tick)
                if why == "until":
                    why = "trajectory finished"
            except BaseException as e:  # stop the robots whatever happened
                why = f"error: {e!r}"
                raise
            finally:
                if self.service is not None:
                    self.service.close(why)
                if self.fleet is not None:
                    self.fleet.stop_all(times=3)
                    node.join()  # the checkpoint worker
                    self.fleet.sync()
                for r, loop in per_robot.items():
                    with self.locks[r]:
                        loop.mode = "done"
                        self.publish_stop(r, loop, times=3)
                if not why.startswith("error"):  # finished: no standby takes over (mode done)
                    self.own.publish_all()
                    time.sleep(0.05)  # the last handover before the tokens go
                self.save_checkpoints()
                self.log.log(
                    "stop", f"controller stopping ({why}); stop commands sent, weights checkpointed"
                )
                # best effort: a subscriber whose callback runs at this moment raises
                # "Already borrowed" (seen once in CI), and the session's close undeclares it
                undeclare_all(*subs)
                node.write_stats(stopped_by=why, **self.summary())
        return node.exit_code

    def _on_alive(self, sample) -> None:
        import zenoh

        node = str(sample.key_expr).rsplit("/", 1)[-1]
        if node == self.name:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            self.log.log("peer_joined", f"{node} is up")
        else:
            self.log.log("peer_left", f"{node} went away", level="warn")


def run_controller(
    cfg: Config,
    run_dir: Path,
    stop: threading.Event,
    duration: float | None = None,
    node: str | None = None,
) -> int:
    """Serve every robot in ``cfg`` until the trajectory ends or ``stop`` is set (a Controller);
    ``node``: which of the config's controllers this is (default ``controller.name``)."""
    return Controller(cfg, Path(run_dir), stop, duration, name=node).run()


def main(argv=None) -> int:
    """``python -m adp_service.controller --config FILE --run-dir DIR [--duration S]``.

    The shared node entry (:func:`~adp_service.runtime.run_cli`): SIGINT, SIGTERM and SIGHUP stop
    it, and so does the death of the launcher that started it.
    """
    from .runtime import run_cli

    def add_arguments(p):
        p.add_argument(
            "--duration", type=float, metavar="S", help="trajectory length override, seconds"
        )

    return run_cli(
        "adp-service controller",
        NODE,
        "The controller node alone (adp-service starts it for you).",
        run_controller,
        argv,
        add_arguments=add_arguments,
        run_dir_required=True,
        named=True,
    )


if __name__ == "__main__":
    sys.exit(main())
