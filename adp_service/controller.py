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
* at the end of the trajectory, on SIGINT/SIGTERM, or on an exception, stop
  commands are published before the node exits.

The trajectory clock starts at the capture time of the first valid pose.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from pathlib import Path

import numpy as np

from .config import Config, ConfigError, RobotConfig, load_config
from .core import (
    CostAccumulator,
    FigureEight,
    Limits,
    make_law,
    paper_exp_reference,
    paper_sim_reference,
    hold_sample,
    parse_profile_csv,
    saturate,
)
from .core.metrics import PAPER_PERIODS, RunningSummary
from .core.step import control_step
from .keys import Keys, robot_of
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
from . import checkpoint
from .pose_streams import TOLERANCE_FRAMES, CaptureStreams
from .runtime import Counters, EventLog, RejectLog, event_publisher, stop_on_signals, write_json_atomic

__all__ = ["RobotLoop", "StreamConflict", "intake_pose", "check_capture_time", "make_reference",
           "run_controller", "main"]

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
    if c.trajectory == "paper-sim":
        return paper_sim_reference()
    if c.trajectory == "paper-exp":
        return paper_exp_reference()
    if c.trajectory == "figure-eight":
        return FigureEight()
    try:
        text = Path(c.trajectory_file).read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"trajectory_file {c.trajectory_file}: {e.strerror}") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"trajectory_file {c.trajectory_file}: not UTF-8 text (byte {e.start}): "
                          "expected a CSV with header t,x,y") from None
    try:
        return parse_profile_csv(text)
    except ValueError as e:
        raise ConfigError(f"trajectory_file {c.trajectory_file}: {e}") from None


class RobotLoop:
    """The control loop of one robot: pure bookkeeping around the core, no I/O.

    ``on_pose(pose, now)`` returns the command to publish (or None when the
    pose is rejected: it raises MessageRejected); ``check_stale(now)``
    returns a stop command when the pose went stale.
    """

    def __init__(self, robot: RobotConfig, law, reference, duration: float, cfg: Config, R, Q):
        self.robot = robot
        self.law = law
        self.reference = reference
        self.duration = duration
        self.pose_timeout = cfg.controller.pose_timeout
        self.nominal_dt = 1.0 / cfg.controller.rate_hz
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
        # The summary's figures, kept running (no per-pose history: memory stays flat however long the run).
        self.metrics = RunningSummary(PAPER_PERIODS, SETTLE_THRESHOLD)
        self.stale_events = 0
        self.streams = CaptureStreams(TOLERANCE_FRAMES / cfg.controller.rate_hz)
        self.conflicts = 0  # times two pose streams claimed this robot and it was stopped

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def on_pose(self, p: Pose, now: float):
        """Run one step for a pose received at ``now`` (monotonic s); returns (v, w, w_left, w_right, stop).

        Raises :class:`MessageRejected` (nothing changes) for a pose not after the last one
        (``order``) or outside the robot's pose stream (``outlier``, see
        :mod:`adp_service.pose_streams`), and :class:`StreamConflict` when two streams claim
        the robot (``stopped`` tells whether this pose stopped it).
        """
        verdict = self.streams.judge(p.capture_time, now)
        if (self.last_capture is not None and p.capture_time <= self.last_capture
                and verdict.last_ok):
            raise MessageRejected("order", f"capture time {p.capture_time:.6f} not after the last one")
        if verdict.conflict:
            stopped = self.hold(now) if self.mode == "tracking" else False
            self.conflicts += stopped
            raise StreamConflict(stopped)
        if not verdict.take:
            raise MessageRejected("outlier", f"capture time {verdict.ahead_s:+.3f} s ahead of the robot's "
                                             "pose stream")
        self.streams.taken(p.capture_time, now)
        if self.last_capture is not None and p.capture_time <= self.last_capture:
            # the last pose taken was an outlier (taken while the window filled): start again from here
            self.stale_since = self.stale_since if self.stale_since is not None else now
        if self.mode == "done":
            self.last_capture, self.last_rx = p.capture_time, now
            return (0.0, 0.0, 0.0, 0.0, True)
        resumed = False
        if self.t_start is None:
            self.t_start = p.capture_time
            dt = self.nominal_dt
        else:
            dt = p.capture_time - self.last_capture
        if self.stale_since is not None:
            self.paused += p.capture_time - self.last_capture  # the gap does not advance the trajectory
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
        if self.mode == "tracking" and self.last_rx is not None and now - self.last_rx > self.pose_timeout:
            self.stale_events += 1
            return self.hold(now)
        return False

    def hold(self, now: float) -> bool:
        """Stop the robot: mode ``stale``, weights frozen, the trajectory clock paused until poses return."""
        self.mode = "stale"
        self.stale_since = now
        self.last_cmd = (0.0, 0.0)
        return True

    @property
    def steps(self) -> int:
        """Control steps taken."""
        return self.metrics.n

    def summary(self) -> dict:
        out = {"mode": self.mode, "steps": self.metrics.n, "W_final": list(self.W),
               "stale_events": self.stale_events, "stream_conflicts": self.conflicts}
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
        raise MessageRejected("stale", f"captured {now - p.capture_time:.3f} s ago (limit {max_age} s)")


def intake_pose(loop: RobotLoop, data: bytes, robot: str, wall: float, mono: float, max_age: float):
    """Decode, check and step one pose payload for ``robot``; returns (pose, loop.on_pose's tuple).

    ``wall`` (Unix s) judges the stamps' coarse window; ``mono`` (monotonic s) is the receive
    time every timeout runs on.  Raises :class:`MessageRejected`; a rejected pose changes nothing.
    """
    p = decode_as(Pose, data)
    check_header(p, robot, wall, max_age)
    check_capture_time(p, wall, max_age)
    return p, loop.on_pose(p, mono)


def _pct(a, q):
    return float(np.percentile(a, q)) if len(a) else None


class LatencyStats:
    """Pose-to-command latencies (ms) of one robot: exact max and count, percentiles over a sample.

    The sample is the first :attr:`KEEP` values and then every ``2**k``-th one
    (halved whenever full), so memory stays fixed however long the run.
    """

    KEEP = 8192

    def __init__(self):
        self.n = 0
        self.max: float | None = None
        self._kept: list[float] = []
        self._every = 1

    def add(self, ms: float) -> None:
        self.n += 1
        self.max = ms if self.max is None or ms > self.max else self.max
        if (self.n - 1) % self._every == 0:
            self._kept.append(ms)
            if len(self._kept) >= self.KEEP:
                self._kept = self._kept[::2]
                self._every *= 2

    def summary(self) -> dict:
        return {"p50": _pct(self._kept, 50), "p99": _pct(self._kept, 99), "max": self.max, "n": self.n}


def run_controller(cfg: Config, run_dir: Path, stop: threading.Event, duration: float | None = None) -> int:
    """Serve every robot in ``cfg`` until the trajectory ends or ``stop`` is set."""
    import zenoh

    from .transport import open_session

    adp, bc = cfg.gains()
    law = make_law(cfg.controller.law, adp, bc, cfg.controller.nh)
    reference = make_reference(cfg)
    duration = duration if duration is not None else cfg.duration()
    keys = Keys(cfg.prefix)
    counters = Counters()
    run_dir.mkdir(parents=True, exist_ok=True)
    loops = {r.id: RobotLoop(r, law, reference, duration, cfg, adp.R, adp.Q) for r in cfg.robots}
    locks = {r: threading.Lock() for r in loops}
    latencies = {r: LatencyStats() for r in loops}
    done = threading.Event()

    with open_session(cfg, NODE) as session:
        log = EventLog(run_dir, NODE, event_publisher(session, keys.event(NODE), NODE))
        rejects = RejectLog(log, counters)
        ckpt_dir = Path(cfg.controller.checkpoint_dir) if cfg.controller.checkpoint_dir else run_dir
        law_gains = bc if law.name == "bc" else adp
        for r, loop in loops.items():
            if not (cfg.controller.resume and law.n_weights):
                continue
            try:
                got = checkpoint.load(ckpt_dir, r, law.name, law_gains, law.n_weights)
            except checkpoint.CheckpointRefused as e:
                log.log("checkpoint_refused", f"{e}; starting from the configured initial weights", level="warn", robot=r)
                continue
            if got is not None:
                loop.W = tuple(got[0])
                log.log("checkpoint_resume", f"resuming from {checkpoint.path_for(ckpt_dir, r)} "
                        f"(saved at trajectory t = {got[1]['t']:.2f} s)", robot=r, W=list(loop.W))

        def save_checkpoints():
            if not law.n_weights:
                return
            for r, loop in loops.items():
                with locks[r]:
                    W, t = loop.W, loop.t
                try:
                    checkpoint.save(ckpt_dir, r, law.name, law_gains, W, t, time.time())
                except OSError as e:
                    log.log("checkpoint_error", f"cannot write checkpoint: {e.strerror}", level="error", robot=r)

        if cfg.controller.rate_check:
            _startup_rate_check(cfg, law.name, log)
        pubs = {
            r: (
                session.declare_publisher(keys.cmd(r), priority=zenoh.Priority.REAL_TIME, express=True,
                                          congestion_control=zenoh.CongestionControl.DROP),
                session.declare_publisher(keys.state(r)),
                session.declare_publisher(keys.reference(r)),
            )
            for r in loops
        }
        state_period = 1.0 / cfg.controller.state_rate_hz
        last_state = {r: -math.inf for r in loops}  # monotonic s of the last state published

        def cmd_msg(loop: RobotLoop, v, w, wl, wr, stop_flag, pose_time):
            return encode(WheelCommand(schema=SCHEMA_VERSION, robot=loop.robot.id, seq=loop.next_seq(), stamp=time.time(),
                                       w_left=wl, w_right=wr, v=v, w=w, stop=stop_flag, pose_time=pose_time))

        def state_msg(loop: RobotLoop, latency_ms: float):
            return ControllerState(schema=SCHEMA_VERSION, robot=loop.robot.id, seq=loop.seq, stamp=time.time(), t=loop.t,
                                   law=law.name, mode=loop.mode, z=loop.last_z, u=loop.last_cmd, W=list(loop.W),
                                   Jc=loop.cost.Jc, Je=loop.cost.Je, latency_ms=latency_ms)

        def reject(key, robot, e: MessageRejected):
            # counted every time; logged at most once a second per key and reason
            rejects.reject(key, e.reason, e.detail, robot=robot)

        def publish_stop(r: str, loop: RobotLoop) -> None:
            pubs[r][0].put(cmd_msg(loop, 0.0, 0.0, 0.0, 0.0, True, 0.0))
            pubs[r][1].put(encode(state_msg(loop, 0.0)))

        def on_pose(sample):
            rx, rx_mono = time.time(), time.monotonic()
            key = str(sample.key_expr)
            parts = robot_of(key, cfg.prefix)
            robot = parts[0] if parts else ""
            loop = loops.get(robot)
            if loop is None:
                reject(key, robot, MessageRejected("robot", f"no robot {robot!r} in the config"))
                return
            try:
                with locks[robot]:
                    was_stale = loop.mode == "stale"
                    try:
                        p, (v, w, wl, wr, stop_flag) = intake_pose(loop, sample.payload.to_bytes(), robot, rx,
                                                                   rx_mono, cfg.controller.max_pose_age)
                    except StreamConflict as e:
                        if e.stopped:
                            publish_stop(robot, loop)
                            log.log("two_streams", "two pose streams claim this robot: stopped, weights "
                                    "frozen, until one is left", level="warn", robot=robot)
                        raise
                    cmd_pub, state_pub, ref_pub = pubs[robot]
                    cmd_pub.put(cmd_msg(loop, v, w, wl, wr, stop_flag, p.capture_time))
                    lat = (time.monotonic() - rx_mono) * 1e3
                    latencies[robot].add(lat)
                    if was_stale:
                        log.log("resume", "poses are back: tracking resumes", robot=robot)
                    if rx_mono - last_state[robot] >= state_period:
                        last_state[robot] = rx_mono
                        state_pub.put(encode(state_msg(loop, lat)))
                        if loop.mode == "tracking":
                            r = loop.ref
                            ref_pub.put(encode(Reference(schema=SCHEMA_VERSION, robot=robot, seq=loop.seq, stamp=rx, t=loop.t,
                                                         x=r.x, y=r.y, theta=r.theta, v=r.v, w=r.w)))
                    if loop.mode == "done" and all(lp.mode == "done" for lp in loops.values()):
                        done.set()
                counters.ok(key)
            except MessageRejected as e:
                reject(key, robot, e)

        state_keys = {r: zenoh.KeyExpr(keys.state(r)) for r in loops}

        def on_query(query):
            with query:  # no reply for robots the query does not name (or names none of ours)
                for r, ke in state_keys.items():
                    if ke.intersects(query.key_expr):
                        with locks[r]:
                            payload = encode(state_msg(loops[r], 0.0))
                        query.reply(ke, payload)

        def on_alive(sample):
            node = str(sample.key_expr).rsplit("/", 1)[-1]
            if node == NODE:
                return
            if sample.kind == zenoh.SampleKind.PUT:
                log.log("peer_joined", f"{node} is up")
            else:
                log.log("peer_left", f"{node} went away", level="warn")

        subs = [session.declare_subscriber(keys.pose(r), on_pose) for r in loops]
        subs.append(session.liveliness().declare_subscriber(keys.all_alive, on_alive, history=True))
        qbl = session.declare_queryable(f"{cfg.prefix}/robots/*/state", on_query)
        token = session.liveliness().declare_token(keys.alive(NODE))
        log.log("start", f"law {law.name}, trajectory {cfg.controller.trajectory} ({duration:g} s), robots {', '.join(loops)}")
        next_ckpt = time.monotonic() + cfg.controller.checkpoint_interval
        try:
            while not stop.is_set() and not done.is_set():
                stop.wait(0.01)
                if time.monotonic() >= next_ckpt:
                    save_checkpoints()
                    next_ckpt = time.monotonic() + cfg.controller.checkpoint_interval
                now = time.monotonic()  # never the wall clock: a clock step must not fake or delay a stop
                for r, loop in loops.items():
                    with locks[r]:
                        if loop.check_stale(now):
                            publish_stop(r, loop)
                            log.log("stale_pose", f"no pose for {now - loop.last_rx:.3f} s: robot stopped, weights frozen",
                                    level="warn", robot=r)
            why = "trajectory finished" if done.is_set() else "stop signal"
        except BaseException as e:  # stop the robots whatever happened
            why = f"error: {e!r}"
            raise
        finally:
            for r, loop in loops.items():
                with locks[r]:
                    if loop.mode != "done":
                        loop.mode = "done"
                    for _ in range(3):
                        pubs[r][0].put(cmd_msg(loop, 0.0, 0.0, 0.0, 0.0, True, 0.0))
                    pubs[r][1].put(encode(state_msg(loop, 0.0)))
            save_checkpoints()
            log.log("stop", f"controller stopping ({why}); stop commands sent, weights checkpointed")
            for s in subs:
                s.undeclare()
            qbl.undeclare()
            token.undeclare()
            stats = {"law": law.name, "duration": duration, "robots": {}, "counters": counters.snapshot()}
            for r, loop in loops.items():
                s = loop.summary()
                s["latency_ms"] = latencies[r].summary()
                stats["robots"][r] = s
            write_json_atomic(run_dir / "controller-stats.json", stats)
            log.close()
    return 0


def _startup_rate_check(cfg: Config, law_name: str, log: EventLog) -> None:
    """Warn, with the numbers, when the configured loop rate is too low for the law and gains."""
    from .core import SCENARIOS
    from .study import rate_check

    sc = SCENARIOS[cfg.controller.scenario]
    adp, bc = cfg.gains()
    import msgspec

    sc = msgspec.structs.replace(sc, adp=adp, bc=bc, nh=cfg.controller.nh)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ok, msg = rate_check(law_name, sc, cfg.controller.rate_hz, cfg.robots[0].limits)
    if ok:
        log.log("rate_check", f"loop rate ok: {msg}")
    else:
        log.log("rate_check", f"loop rate too low for these gains: {msg}", level="warn")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="adp-service controller", description="The controller node alone (adp-service starts it for you).")
    p.add_argument("--config", metavar="FILE", help="lab config TOML (default: the embedded sim config)")
    p.add_argument("--run-dir", metavar="DIR", required=True, help="folder for stats and the event log")
    p.add_argument("--duration", type=float, metavar="S", help="trajectory length override, seconds")
    a = p.parse_args(argv)
    from .transport import TransportError

    stop = stop_on_signals()
    try:
        cfg = load_config(a.config)
        return run_controller(cfg, Path(a.run_dir), stop, a.duration)
    except (ConfigError, TransportError) as e:
        print(f"adp-service controller: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
