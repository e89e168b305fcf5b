"""The controller in service mode: missions per robot, requested at run time over Zenoh.

``[controller] mode = "service"``: the controller runs until SIGINT/SIGTERM and every robot is
``idle`` (holding still: zero command) until a mission request arrives on the queryable
``{prefix}/robots/{id}/mission`` (docs/protocol.md, "Missions"; ``adp-service ctl`` sends them).

* :class:`MissionLoop` is :class:`~adp_service.controller.RobotLoop` with a mission: the
  loop's reference, length, clock, costs and summary are the mission's, started, paused,
  resumed and ended by the requests and by the loop itself (the end of the trajectory, an
  error above ``mission_max_error``, poses stale longer than ``mission_stale_limit``).  The
  states and their transitions are :class:`~adp_service.missions.MissionMachine`'s; the plan of
  a follow request is :func:`~adp_service.missions.plan_follow`'s.  No I/O: what happened is
  queued in ``events`` and ``results`` for the service to log and publish.
* :class:`MissionService` is the controller's side: the queryable, the bridge's liveliness
  and its robots' LinkStats (when the bridge goes, or a robot's link acknowledges nothing for
  ``mission_stale_limit``, running missions fail: link lost), the feedback
  (``.../mission/state`` at ``feedback_rate_hz`` and on every transition), the results
  (``.../mission/result``, once per mission), and the event log.  A request that does not
  decode, is for another robot, or does not apply is refused with a reason, counted under the
  mission key, and changes nothing.
"""

from __future__ import annotations

import itertools
import math
import re
import time

import msgspec

from .controller import SETTLE_THRESHOLD, RobotLoop
from .core import CostAccumulator, make_law
from .core.metrics import PAPER_PERIODS, RunningSummary
from .keys import robot_of
from .messages import (
    SCHEMA_VERSION,
    LinkStats,
    MessageRejected,
    MissionFeedback,
    MissionFollow,
    MissionPause,
    MissionReply,
    MissionResult,
    MissionResume,
    MissionStatus,
    MissionStop,
    check_header,
    decode_as,
    decode_request,
    encode,
)
from .missions import MissionMachine, MissionRefused, Plan, plan_follow

__all__ = [
    "MissionLoop",
    "MissionService",
    "LinkWatch",
    "REQUEST_MAX_AGE",
    "WILDCARD_ROBOT",
]

REQUEST_MAX_AGE = 30.0
"""s: a request stamped longer ago than this (or more than 0.5 s ahead) is refused."""
WILDCARD_ROBOT = "-"
"""The header's robot of a status request sent to every robot at once (key
``{prefix}/robots/*/mission``)."""
_ROBOT_ID = re.compile(r"[A-Za-z0-9_-]{1,32}")


class MissionLoop(RobotLoop):
    """One robot's loop in service mode: the mission's reference, clock and costs; no I/O.

    The trajectory clock of a mission starts at the first pose taken once it follows (and its
    ``start_at`` has passed); while paused it holds, weights frozen, the command zero; on resume
    it goes on from where it stopped, the pose gap not counted as trajectory time.
    """

    holding_modes = ("done", "idle")

    def __init__(self, robot, law, cfg, R, Q):
        super().__init__(robot, law, None, 0.0, cfg, R, Q)
        self.R, self.Q = R, Q
        self.machine = MissionMachine()
        self.configured = law.name
        adp, bc = cfg.gains()
        others = [n for n in cfg.controller.mission_laws if n != law.name]
        self.laws = {law.name: law, **{n: make_law(n, adp, bc, cfg.controller.nh) for n in others}}
        self.weights: dict[str, tuple] = {}  # law name -> weights, for the laws not running now
        self.max_error = cfg.controller.mission_max_error
        self.stale_limit = cfg.controller.mission_stale_limit
        self.plan: Plan | None = None
        self.start_at = 0.0
        self.pause_capture: float | None = None
        self.last_pose: tuple[float, float, float] | None = None
        self.events: list[tuple[str, str, str]] = []  # (kind, text, level) for the event log
        self.results: list[MissionResult] = []  # to publish
        self.history: list[dict] = []  # every finished mission, for the stats file

    # --- requests (under the robot's lock) --------------------------------------------------------

    def _transition(self, old_new: tuple[str, str], text: str, level: str = "info") -> None:
        old, new = old_new
        self.events.append(("mission", f"{self.machine.mission}: {old} -> {new}: {text}", level))

    def follow(self, req: MissionFollow, wall: float) -> None:
        """Start the mission ``req`` (ending a running one as ``replaced`` when it says so)."""
        self.machine.check("follow", req.replace)
        plan = plan_follow(
            req, self.last_pose, self.limits, self.robot.drive, list(self.laws), wall
        )
        if self.machine.active:
            self._end("replaced", f"replaced by {req.mission}")
        name = req.law or self.configured
        if name != self.law.name:  # each law keeps its own weights from mission to mission
            self.weights[self.law.name] = self.W
            self.law = self.laws[name]
            self.W = self.weights.pop(name, tuple(self.law.initial_weights()))
        old_new = self.machine.follow(req.mission, req.replace)
        self.plan, self.reference, self.duration = plan, plan.reference, plan.length
        self.start_at = req.start_at
        self.t_start, self.paused, self.stale_since, self.pause_capture = None, 0.0, None, None
        self.t, self.last_z, self.last_cmd = 0.0, (0.0, 0.0, 0.0), (0.0, 0.0)
        self.cost = CostAccumulator(self.R, self.Q)
        self.metrics = RunningSummary(PAPER_PERIODS, SETTLE_THRESHOLD)
        self.mode = "idle"  # until the first pose at or after start_at
        wait = f", starts at {req.start_at:.3f}" if req.start_at > wall else ""
        self._transition(old_new, f"{plan.source}, {plan.length:.2f} s, law {name}{wait}")

    def pause(self) -> None:
        old_new = self.machine.pause()
        self.pause_capture = self.last_capture
        self.mode, self.last_cmd, self.stale_since = "idle", (0.0, 0.0), None
        self._transition(old_new, f"paused at t = {self.t:.3f} s: clock held, weights frozen")

    def resume(self, now: float) -> None:
        old_new = self.machine.resume()
        if self.t_start is not None and self.pause_capture is not None:
            # the pause is not trajectory time; the next pose's gap neither (stale_since)
            self.paused += (self.last_capture or self.pause_capture) - self.pause_capture
            self.stale_since = now
            self.mode = "tracking"
        self.pause_capture = None
        self._transition(old_new, f"resumed at t = {self.t:.3f} s")

    def stop(self) -> None:
        self.machine.check("stop")
        self._end("stopped", "stop requested")

    # --- the loop ---------------------------------------------------------------------------------

    def on_pose(self, p, now):
        m = self.machine
        if (
            m.state == "following"
            and self.mode == "idle"
            and self.pause_capture is None
            and self.t_start is None
            and p.capture_time >= self.start_at
        ):
            self.mode = "tracking"  # the clock starts at this pose (RobotLoop.on_pose)
        out = super().on_pose(p, now)
        self.last_pose = (p.x, p.y, p.theta)
        if m.state == "following" and self.mode == "done":
            self._end("completed", f"trajectory finished at t = {self.t:.3f} s")
            return out
        if m.state == "following" and self.mode == "tracking":
            err = math.sqrt(sum(c * c for c in self.last_z))
            if err > self.max_error:
                self._end("failed", f"error {err:.3f} above the limit {self.max_error:g}")
                return (0.0, 0.0, 0.0, 0.0, True)
        return out

    def check_mission(self, now: float) -> bool:
        """Fail a following mission whose poses stayed stale past the limit; True when it did."""
        if (
            self.machine.state == "following"
            and self.mode == "stale"
            and self.stale_since is not None
            and now - self.stale_since > self.stale_limit
        ):
            self._end("failed", f"stale poses for longer than {self.stale_limit:g} s")
            return True
        return False

    def _end(self, outcome: str, why: str) -> None:
        """End the mission: state done (failed), hold still, queue its result."""
        m = self.machine
        if outcome == "failed":
            old_new = m.fail(why)
        elif outcome == "completed":
            old_new = m.complete()
        else:  # stopped, replaced
            old_new = m.stop()
            m.why = outcome
        self.mode, self.last_cmd, self.stale_since, self.pause_capture = (
            "idle",
            (0.0, 0.0),
            None,
            None,
        )
        s = self.metrics.summary()
        plan = self.plan
        res = MissionResult(
            schema=SCHEMA_VERSION,
            robot=self.robot.id,
            seq=len(self.history) + 1,
            stamp=time.time(),
            mission=m.mission,
            outcome=outcome,
            why=why[:512],
            t_end=max(0.0, self.t),
            length=plan.length if plan else 0.0,
            lead_in=plan.lead_in if plan else 0.0,
            Jc=self.cost.Jc,
            Je=self.cost.Je,
            settle_s=s["settle_s"],
            final_err=math.sqrt(sum(c * c for c in self.last_z)),
            steps=self.metrics.n,
            W=list(self.W),
            law=self.law.name,
        )
        self.results.append(res)
        self.history.append(msgspec.structs.asdict(res))
        if outcome == "failed":
            self._transition(old_new, why, "warn")
        else:
            self._transition(old_new, f"{outcome}: {why}")

    # --- what the robot's mission looks like ----------------------------------------------------

    def progress(self) -> float:
        length = self.plan.length if self.plan else 0.0
        return min(1.0, max(0.0, self.t / length)) if length > 0 else 0.0

    def error(self) -> float:
        return math.sqrt(sum(c * c for c in self.last_z))

    def feedback(self, stamp: float, seq: int) -> MissionFeedback:
        m = self.machine
        return MissionFeedback(
            schema=SCHEMA_VERSION,
            robot=self.robot.id,
            seq=seq,
            stamp=stamp,
            mission=m.mission,
            state=m.state,
            why=m.why[:512],
            t=max(0.0, self.t),
            length=self.plan.length if self.plan else 0.0,
            progress=self.progress(),
            error=self.error(),
            Jc=self.cost.Jc,
            Je=self.cost.Je,
        )

    def reply(self, stamp: float, seq: int, reason: str = "", detail: str = "") -> MissionReply:
        return MissionReply(
            schema=SCHEMA_VERSION,
            robot=self.robot.id,
            seq=seq,
            stamp=stamp,
            accepted=not reason,
            reason=reason[:32],
            detail=detail[:512],
            mission=self.machine.mission,
            state=self.machine.state,
            progress=self.progress(),
            error=self.error(),
        )

    def weights_of(self, law: str) -> tuple:
        if law == self.law.name:
            return self.W
        return self.weights.get(law, tuple(self.laws[law].initial_weights()))

    def summary(self) -> dict:
        out = super().summary()
        out["mission_state"] = self.machine.state
        out["missions"] = list(self.history)
        return out


class LinkWatch:
    """One robot's UDP link as its bridge's LinkStats tell it; no I/O, no clock of its own.

    The counts are the bridge's since it started; the link is *silent* from the first LinkStats
    that shows frames sent (or lost) but none acknowledged since the one before, until one that
    shows an acknowledged frame.  A bridge that restarts (counts going down) starts afresh.
    """

    def __init__(self) -> None:
        self.sent = self.acked = self.lost = -1
        self.silent_since: float | None = None

    def update(self, sent: int, acked: int, lost: int, now: float) -> None:
        """One LinkStats at ``now`` (monotonic s)."""
        if sent < self.sent or acked < self.acked or lost < self.lost:  # a new bridge
            self.sent = self.acked = self.lost = -1
            self.silent_since = None
        if self.acked >= 0:
            if acked > self.acked:
                self.silent_since = None
            elif (sent > self.sent or lost > self.lost) and self.silent_since is None:
                self.silent_since = now
        self.sent, self.acked, self.lost = sent, acked, lost

    def lost_for(self, now: float) -> float:
        """How long the link has been silent at ``now`` (0: it is not)."""
        return 0.0 if self.silent_since is None else max(0.0, now - self.silent_since)


class MissionService:
    """The controller's mission side in service mode (see the module's docstring).

    ``ctl`` is the :class:`~adp_service.controller.Controller`; this replaces its loops by
    :class:`MissionLoop` ones, and it calls :meth:`after_pose` after each pose (under the
    robot's lock), :meth:`tick` from its wait loop, :meth:`declare` once the session is open and
    :meth:`close` on the way out.
    """

    def __init__(self, ctl, R, Q):
        self.ctl = ctl
        cfg = ctl.cfg
        ctl.loops = {r.id: MissionLoop(r, ctl.law, cfg, R, Q) for r in cfg.robots}
        self.period = 1.0 / cfg.controller.feedback_rate_hz
        self.next_feedback = -math.inf
        self._seqs = itertools.count(1)  # one sequence for every message the service sends
        self.pubs: dict[str, tuple] = {}  # robot -> (feedback, result) publishers
        self.bridge_up: bool | None = None  # None: not known yet
        self.links = {r: LinkWatch() for r in ctl.loops}  # each robot's UDP link (LinkStats)
        # a link that acknowledges nothing for as long as poses may stay stale: link lost
        self.link_limit = cfg.controller.mission_stale_limit
        self.closing = False  # set by close(): requests are refused from then on
        self.owns = None
        """None, or a callable ``owns(robot) -> bool``: False refuses follow, pause, resume and
        stop with ``not_owned`` (status still answers).  The hook for a controller that shares
        its robots with another (ownership is decided elsewhere)."""

    def _seq(self) -> int:
        return next(self._seqs)  # atomic: the query, pose and wait-loop threads all send

    def declare(self, session) -> list:
        """The publishers and the queryable; returns what to undeclare on the way out."""
        keys = self.ctl.node.keys
        self.pubs = {
            r: (
                session.declare_publisher(keys.mission_state(r)),
                session.declare_publisher(keys.mission_result(r)),
            )
            for r in self.ctl.loops
        }
        self.ctl.node.counters.reserve(keys.mission(r) for r in self.ctl.loops)
        q = session.declare_queryable(keys.robot("*", "mission"), self.answer)
        alive = session.liveliness().declare_subscriber(
            keys.alive("bridge"), self._on_bridge, history=True
        )
        links = [
            session.declare_subscriber(
                keys.link(r), lambda s, r=r: self.on_link(r, s.payload.to_bytes())
            )
            for r in self.ctl.loops
        ]
        self.ctl.log.log(
            "service",
            f"service mode: robots {', '.join(self.ctl.loops)} idle until a mission request on "
            f"{keys.robot('*', 'mission')} (adp-service ctl); laws "
            f"{', '.join(next(iter(self.ctl.loops.values())).laws)}",
        )
        return [q, alive, *links, *(p for pair in self.pubs.values() for p in pair)]

    def on_link(self, robot: str, payload: bytes) -> None:
        """A LinkStats of ``robot`` (one that does not decode is ignored: the mirror counts it)."""
        try:
            st = decode_as(LinkStats, payload)
        except MessageRejected:
            return
        with self.ctl.locks[robot]:
            self.links[robot].update(st.sent, st.acked, st.lost, self.ctl.mono())

    def _on_bridge(self, sample) -> None:
        """The bridge's liveliness token: when it goes, every running mission fails (link lost),
        and no mission starts until it is back."""
        import zenoh

        self.bridge_up = sample.kind == zenoh.SampleKind.PUT
        if self.bridge_up or self.ctl.node.stop.is_set():  # (a Ctrl-C reaches every node at once)
            return
        for r, loop in self.ctl.loops.items():
            with self.ctl.locks[r]:
                if loop.machine.active:
                    loop._end("failed", "link lost: the bridge went away")
                self._flush(r, loop)

    # --- requests ---------------------------------------------------------------------------------

    def answer(self, query) -> None:
        """One request on the queryable: apply it and reply (a refusal changes nothing)."""
        with query:
            key = str(query.key_expr)
            parts = robot_of(key, self.ctl.cfg.prefix)
            robot = parts[0] if parts and parts[1] == "mission" else ""
            payload = query.payload.to_bytes() if query.payload is not None else b""
            for ke, reply in self.handle(robot, key, payload):
                try:
                    query.reply(ke, encode(reply))
                except Exception:  # a reply key outside an odd query's key expression
                    self.ctl.node.counters.drop(key)

    def handle(self, robot: str, key: str, payload: bytes) -> list[tuple[str, MissionReply]]:
        """The replies (key, message) to one request on ``key`` for ``robot`` ("*": every robot).

        A refused request is counted under ``key`` with its reason and logged (throttled).
        """
        ctl, keys = self.ctl, self.ctl.node.keys
        wall, mono = ctl.wall(), ctl.mono()
        try:
            try:
                req = decode_request(payload)
            except MessageRejected as e:
                raise MissionRefused(e.reason, e.detail) from None
            if robot == "*":
                if not isinstance(req, MissionStatus) or req.robot != WILDCARD_ROBOT:
                    raise MissionRefused(
                        "bad_request",
                        f"a request to every robot must be status with robot {WILDCARD_ROBOT!r}",
                    )
                check_header(req, WILDCARD_ROBOT, wall, REQUEST_MAX_AGE)
                out = []
                for r, loop in ctl.loops.items():
                    with ctl.locks[r]:
                        out.append((keys.mission(r), loop.reply(wall, self._seq())))
                ctl.node.counters.ok(key)
                return out
            loop = ctl.loops.get(robot)
            if loop is None:
                raise MissionRefused("unknown_robot", f"no robot {robot!r} is served here")
            try:
                check_header(req, robot, wall, REQUEST_MAX_AGE)
            except MessageRejected as e:
                raise MissionRefused(e.reason, e.detail) from None
            with ctl.locks[robot]:
                try:
                    if not isinstance(req, MissionStatus):
                        self._admit(robot)
                    self._apply(robot, loop, req, wall, mono)
                except MissionRefused as e:
                    ctl.node.rejects.reject(key, e.reason, e.detail, robot=robot)
                    return [
                        (keys.mission(robot), loop.reply(wall, self._seq(), e.reason, e.detail))
                    ]
                ctl.node.counters.ok(key)
                self._flush(robot, loop, force=not isinstance(req, MissionStatus))
                return [(keys.mission(robot), loop.reply(wall, self._seq()))]
        except MissionRefused as e:
            ctl.node.rejects.reject(key, e.reason, e.detail, robot=robot if robot != "*" else "")
            where = key if "*" not in key else keys.mission(WILDCARD_ROBOT)
            return [(where, self._refusal(robot, wall, e))]

    def _refusal(self, robot: str, wall: float, e: MissionRefused) -> MissionReply:
        """A refusal not about a served robot's state (bad payload, unknown robot)."""
        return MissionReply(
            schema=SCHEMA_VERSION,
            robot=robot if _ROBOT_ID.fullmatch(robot) else WILDCARD_ROBOT,
            seq=self._seq(),
            stamp=wall,
            accepted=False,
            reason=e.reason[:32],
            detail=e.detail[:512],
            mission="",
            state="idle",
            progress=0.0,
            error=0.0,
        )

    def _admit(self, robot: str) -> None:
        """Refuse a request that would change ``robot``'s mission when the service is stopping or
        the robot is not this controller's (under the robot's lock)."""
        if self.closing:
            raise MissionRefused("shutting_down", "the controller is stopping: no new requests")
        if self.owns is not None and not self.owns(robot):
            raise MissionRefused("not_owned", f"robot {robot!r} is not owned by this controller")

    def _apply(self, robot: str, loop: MissionLoop, req, wall: float, mono: float) -> None:
        if isinstance(req, MissionFollow):
            if self.bridge_up is False:
                raise MissionRefused("no_link", "the bridge is down: no link to the robot")
            silent = self.links[robot].lost_for(mono)
            if silent > self.link_limit:
                raise MissionRefused(
                    "no_link", f"the robot's link acknowledged no frame for {silent:.1f} s"
                )
            loop.follow(req, wall)
        elif isinstance(req, MissionPause):
            loop.pause()
        elif isinstance(req, MissionResume):
            loop.resume(mono)
        elif isinstance(req, MissionStop):
            loop.stop()

    # --- what goes out ----------------------------------------------------------------------------

    def _flush(self, robot: str, loop: MissionLoop, force: bool = False) -> None:
        """Log the loop's queued events, publish its results, and stop the robot if a mission
        just stopped being followed; feedback at once on a transition (under the lock)."""
        moved = bool(loop.events)
        for kind, text, level in loop.events:
            self.ctl.log.log(kind, text, level=level, robot=robot, state=loop.machine.state)
        loop.events.clear()
        fb, res = self.pubs.get(robot, (None, None))
        for r in loop.results:
            if res is not None:
                res.put(encode(r))
        if loop.results and loop.machine.state != "following" and self.ctl.pubs:
            self.ctl.publish_stop(robot, loop)  # (not when a mission replaced the one that ended)
        loop.results.clear()
        if (moved or force) and fb is not None:
            fb.put(encode(loop.feedback(self.ctl.wall(), self._seq())))
        if moved and loop.machine.state == "paused" and self.ctl.pubs:
            self.ctl.publish_stop(robot, loop)

    def after_pose(self, robot: str, loop: MissionLoop) -> None:
        """After each pose (under the lock): what the step changed goes out."""
        if loop.events or loop.results:
            self._flush(robot, loop)

    def tick(self, now: float) -> None:
        """The controller's wait loop: missions stale too long fail; feedback when due."""
        due = now >= self.next_feedback
        if due:
            self.next_feedback = now + self.period
        for r, loop in self.ctl.loops.items():
            with self.ctl.locks[r]:
                loop.check_mission(now)
                silent = self.links[r].lost_for(now)
                if loop.machine.active and silent > self.link_limit:
                    loop._end("failed", f"link lost: no frame acknowledged for {silent:.1f} s")
                if loop.events or loop.results:
                    self._flush(r, loop)
                elif due and r in self.pubs:
                    self.pubs[r][0].put(encode(loop.feedback(self.ctl.wall(), self._seq())))

    def close(self, why: str) -> None:
        """The controller stops: every running mission ends ``stopped``, its result published;
        requests from now on are refused (``shutting_down``)."""
        self.closing = True
        for r, loop in self.ctl.loops.items():
            with self.ctl.locks[r]:
                if loop.machine.active:
                    loop._end("stopped", f"controller stopping ({why})")
                try:
                    self._flush(r, loop)
                except Exception:  # a closing session: the stats file still has it
                    pass
