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
  the past or future, or is older than the last one is rejected, counted and
  logged, and changes nothing;
* when the newest pose is older than ``pose_timeout`` the robot is stopped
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

import numpy as np

from .config import Config, ConfigError, RobotConfig
from .core import (
    CostAccumulator,
    FigureEight,
    Limits,
    make_law,
    paper_exp_reference,
    paper_sim_reference,
    hold_sample,
    parse_profile_csv,
    period_integral,
    saturate,
    settle_time,
)
from .core.metrics import PAPER_PERIODS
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
from .runtime import Counters, EventLog, RejectLog, event_publisher, write_json_atomic

__all__ = ["RobotLoop", "make_reference", "run_controller", "main"]

NODE = "controller"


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
        # Per-step history for the summary (t, Jc, Je, |z|): 60 s at 120 Hz is 7200 rows.
        self.hist: list[tuple[float, float, float, float]] = []
        self.stale_events = 0

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def on_pose(self, p: Pose, now: float):
        """Run one step for an accepted pose; returns (v, w, w_left, w_right, stop)."""
        if self.last_capture is not None and p.capture_time <= self.last_capture:
            raise MessageRejected("order", f"capture time {p.capture_time:.6f} not after the last one")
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
        self.hist.append((self.t, self.cost.Jc, self.cost.Je, math.sqrt(sum(c * c for c in step.z))))
        return (sat.v, sat.w, sat.w_left, sat.w_right, False)

    def check_stale(self, now: float) -> bool:
        """True once when the pose goes stale (the caller publishes a stop)."""
        if self.mode == "tracking" and self.last_rx is not None and now - self.last_rx > self.pose_timeout:
            self.mode = "stale"
            self.stale_since = now
            self.last_cmd = (0.0, 0.0)
            self.stale_events += 1
            return True
        return False

    def summary(self, periods=PAPER_PERIODS, threshold: float = 0.05) -> dict:
        h = np.array(self.hist) if self.hist else np.zeros((0, 4))
        out = {"mode": self.mode, "steps": len(self.hist), "W_final": list(self.W), "stale_events": self.stale_events}
        if len(h) >= 2:
            out["Jc"] = [period_integral(h[:, 0], h[:, 1], p) for p in periods.values()]
            out["Je"] = [period_integral(h[:, 0], h[:, 2], p) for p in periods.values()]
            out["settle_s"] = settle_time(h[:, 0], h[:, 3], threshold)
            out["final_err"] = float(h[-1, 3])
            out["t_end"] = float(h[-1, 0])
        else:
            out.update(Jc=[0.0] * len(periods), Je=[0.0] * len(periods), settle_s=None, final_err=None, t_end=0.0)
        out["periods"] = list(periods)
        return out


def check_capture_time(p: Pose, now: float, max_age: float, max_future: float = 0.5) -> None:
    """Reject a pose whose capture time is in the future or older than ``max_age`` (s).

    The header's ``stamp`` is checked by :func:`check_header`; the capture
    time drives the trajectory clock, so it gets the same window.
    """
    if p.capture_time > now + max_future:
        raise MessageRejected("future", f"captured {p.capture_time - now:.3f} s in the future")
    if p.capture_time < now - max_age:
        raise MessageRejected("stale", f"captured {now - p.capture_time:.3f} s ago (limit {max_age} s)")


def _pct(a, q):
    return float(np.percentile(a, q)) if len(a) else None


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
    latencies: dict[str, list[float]] = {r: [] for r in loops}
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
        last_state = {r: 0.0 for r in loops}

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

        def on_pose(sample):
            rx = time.time()
            key = str(sample.key_expr)
            parts = robot_of(key, cfg.prefix)
            robot = parts[0] if parts else ""
            loop = loops.get(robot)
            if loop is None:
                reject(key, robot, MessageRejected("robot", f"no robot {robot!r} in the config"))
                return
            try:
                p = decode_as(Pose, sample.payload.to_bytes())
                check_header(p, robot, rx, cfg.controller.max_pose_age)
                check_capture_time(p, rx, cfg.controller.max_pose_age)
                with locks[robot]:
                    was_stale = loop.mode == "stale"
                    v, w, wl, wr, stop_flag = loop.on_pose(p, rx)
                    cmd_pub, state_pub, ref_pub = pubs[robot]
                    cmd_pub.put(cmd_msg(loop, v, w, wl, wr, stop_flag, p.capture_time))
                    lat = (time.time() - rx) * 1e3
                    latencies[robot].append(lat)
                    if was_stale:
                        log.log("resume", "poses are back: tracking resumes", robot=robot)
                    if rx - last_state[robot] >= state_period:
                        last_state[robot] = rx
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
                now = time.time()
                for r, loop in loops.items():
                    with locks[r]:
                        if loop.check_stale(now):
                            pubs[r][0].put(cmd_msg(loop, 0.0, 0.0, 0.0, 0.0, True, 0.0))
                            pubs[r][1].put(encode(state_msg(loop, 0.0)))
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
                lat = latencies[r]
                s = loop.summary()
                s["latency_ms"] = {"p50": _pct(lat, 50), "p99": _pct(lat, 99), "max": max(lat) if lat else None, "n": len(lat)}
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
    """``python -m adp_service.controller --config FILE --run-dir DIR [--duration S]``.

    The shared node entry (:func:`~adp_service.runtime.run_cli`): SIGINT, SIGTERM and SIGHUP stop
    it, and so does the death of the launcher that started it.
    """
    from .runtime import run_cli

    def add_arguments(p):
        p.add_argument("--duration", type=float, metavar="S",
                       help="trajectory length override, seconds")

    return run_cli("adp-service controller", NODE,
                   "The controller node alone (adp-service starts it for you).",
                   run_controller, argv, add_arguments=add_arguments, run_dir_required=True)


if __name__ == "__main__":
    sys.exit(main())
