"""Who drives which robot: ownership by liveliness tokens, handover state, takeover by a standby.

Each robot is driven by one controller at a time, its *owner*.  The owner holds the liveliness
token ``{prefix}/robots/{id}/owner/{controller}``, stamps every command with its name and its
ownership *epoch*, and publishes a :class:`~adp_service.messages.Handover` (weights, trajectory
clock, cost integrals, running summary, epoch) at ``controller.handover_rate_hz`` on
``{prefix}/robots/{id}/handover``; its queryable there answers with the newest one.  A
*standby* (``controller.standby_for``) holds ``{prefix}/robots/{id}/standby/{controller}/
{priority}`` and keeps the newest handover it heard.

Takeover: when the owner's token goes away (its process died: Zenoh drops the token within
milliseconds) or its handover stream falls silent for longer than ``takeover_timeout`` (a frozen
process keeps its token until its lease expires), the live standby with the highest priority
(ties: the smaller name) declares its owner token, raises the epoch by one and goes on from the
newest handover: same weights, same trajectory clock, same costs.  The bridge refuses every
command with a lower epoch (:mod:`robot_bridge.fence`), so an owner that wakes up after a
takeover cannot move the robot again; it hears the new owner's handover (a higher epoch) and
stands by.  A standby takes over only a robot whose owner it has heard: it is there for
failover, not to start a robot no one started; and never one whose owner finished
(mode ``done``: the trajectory ended or the owner was stopped on purpose).

At start a controller that owns a robot first asks whether another controller owns it already
(a liveliness query on the owner tokens, and the handover queryable): if so it stands by, so a
restarted owner does not take its robot back; if not, it takes it at one more than the highest
epoch any handover reply names.

:class:`Claims` is the decision logic, pure (no I/O, no clock: times are given, monotonic s);
:class:`Ownership` wires it to a Zenoh session for the controller.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field

from .messages import SCHEMA_VERSION, Handover, MessageRejected, decode_as, encode

__all__ = ["Claim", "Claims", "Ownership", "SoleOwner", "handover_of", "adopt", "matches", "GRACE"]

GRACE = 0.05
"""Seconds a standby waits after the owner's token went before it takes over: when a link
between hosts breaks, every token behind it goes at once, the bridge's among them, in no set
order; within this grace the standby learns it is cut off and takes nothing."""


def matches(picks, robot: str) -> bool:
    """Whether ``robot`` is among ``picks`` (robot ids, or ``*``: every robot)."""
    return "*" in picks or robot in picks


@dataclass
class Claim:
    """One robot as this controller sees it."""

    robot: str
    role: str = "none"  # "owner", "standby" or "none" (neither owns it nor stands by)
    epoch: int = 0  # ours when owner; else the highest heard
    owner: str = ""  # the current owner as far as we know ("" unknown)
    latest: Handover | None = None  # the newest handover of the current owner
    heard: float | None = None  # when it arrived (monotonic s)
    owners: set[str] = field(default_factory=set)  # live owner tokens
    gone: dict[str, float] = field(default_factory=dict)  # owners whose token went: when
    standbys: dict[str, int] = field(default_factory=dict)  # live standby tokens: priority
    done: bool = False  # the owner finished: no takeover


class Claims:
    """The ownership decisions of controller ``name`` for ``robots`` (pure; thread-unsafe)."""

    def __init__(
        self,
        name: str,
        priority: int,
        owns,
        standby_for,
        robots,
        takeover_timeout: float,
    ):
        self.name, self.priority, self.timeout = name, priority, takeover_timeout
        self.owns, self.standby_for = list(owns), list(standby_for)
        self.reachable = True  # a bridge is in sight: a standby cut off from it takes nothing
        # until begin() decides from what the network says: a lone controller owns what it owns
        self.claims = {r: Claim(r) for r in robots}
        for r, c in self.claims.items():
            if matches(self.owns, r):
                c.role, c.owner, c.epoch = "owner", name, 1
            elif matches(self.standby_for, r):
                c.role = "standby"

    # --- start ------------------------------------------------------------------------------

    def begin(
        self, owners: dict[str, set[str]], latest: dict[str, Handover]
    ) -> dict[str, Handover | None]:
        """Decide each robot's role at start from the live owner tokens and handover replies.

        Returns the robots this controller takes now, each with the handover to go on from
        (None: start afresh).  Robots owned by another live controller are stood by for.
        """
        taken: dict[str, Handover | None] = {}
        for r, c in self.claims.items():
            # what the token subscriber's history brought already counts too
            c.owners |= {o for o in owners.get(r, set()) if o != self.name}
            h = latest.get(r)
            c.role, c.owner, c.epoch, c.latest = "none", "", 0, None
            if h is not None:
                c.epoch, c.owner, c.latest = h.epoch, h.owner, h
                c.done = h.mode == "done"
            if matches(self.owns, r) and not c.owners:
                c.role, c.owner = "owner", self.name
                c.epoch = c.epoch + 1
                taken[r] = h if h is not None and h.mode != "done" else None
            elif matches(self.owns, r) or matches(self.standby_for, r):
                c.role = "standby"
                if c.owners and not c.owner:
                    c.owner = sorted(c.owners)[0]
        return taken

    # --- what is heard ----------------------------------------------------------------------

    def on_owner_token(self, robot: str, controller: str, alive: bool, now: float = 0.0) -> None:
        """An owner token of ``controller`` for ``robot`` appeared or went (at ``now``)."""
        c = self.claims.get(robot)
        if c is None or controller == self.name:
            return
        if alive:
            c.owners.add(controller)
            c.gone.pop(controller, None)
            if not c.owner or c.role == "standby" and c.owner not in c.owners:
                c.owner = controller
        else:
            c.owners.discard(controller)
            c.gone[controller] = now

    def on_standby_token(self, robot: str, controller: str, priority: int, alive: bool) -> None:
        c = self.claims.get(robot)
        if c is None or controller == self.name:
            return
        if alive:
            c.standbys[controller] = priority
        else:
            c.standbys.pop(controller, None)

    def on_handover(self, h: Handover, now: float) -> str | None:
        """A handover heard at ``now``.  Returns ``"lost"`` when this controller owned the
        robot and must stand by (a higher epoch, or the same epoch from a controller that wins
        the tie), ``"raise"`` when it owns it and must raise its epoch (it won a tie), else
        None.  Handovers of an older epoch are ignored (an owner that woke up after a
        takeover)."""
        c = self.claims.get(h.robot)
        if c is None or h.owner == self.name or h.epoch < c.epoch:
            return None
        if c.role == "owner":
            if h.epoch == c.epoch and (self.priority, h.owner) > (h.priority, self.name):
                return "raise"  # a race to the same epoch that this controller wins
            c.role = "standby" if self._stands_by(h.robot) else "none"
            verdict = "lost"
        else:
            verdict = None
        c.epoch, c.owner, c.latest, c.heard = h.epoch, h.owner, h, now
        c.done = h.mode == "done"
        return verdict

    def set_reachable(self, reachable: bool, now: float) -> None:
        """Whether a bridge is in sight (its liveliness token) at ``now``.

        A standby cut off from the bridges (its router died, a link between hosts broke) takes
        no robot: its commands could not reach them.  When it sees a bridge again it judges
        afresh: what went away while it was cut off is forgotten and the silence rule counts
        from now, so a partition that heals hands nothing over by itself.
        """
        if reachable and not self.reachable:
            for c in self.claims.values():
                c.gone.clear()
                if c.heard is not None:
                    c.heard = now
        self.reachable = reachable

    def _stands_by(self, robot: str) -> bool:
        return matches(self.owns, robot) or matches(self.standby_for, robot)

    # --- deciding ---------------------------------------------------------------------------

    def due(self, now: float) -> dict[str, Handover | None]:
        """The robots to take over at ``now`` (monotonic s), each with the handover to go on
        from; their claims are this controller's from here, at one more epoch."""
        out: dict[str, Handover | None] = {}
        if not self.reachable:
            return out
        for r, c in self.claims.items():
            if c.role != "standby" or c.done or not c.owner or c.owner == self.name:
                continue
            dead = c.owner not in c.owners and now - c.gone.get(c.owner, math.inf) >= GRACE
            silent = c.heard is not None and now - c.heard > self.timeout
            if not (dead or silent):
                continue
            rivals = [(p, n) for n, p in c.standbys.items() if n != c.owner]
            best = min([(-self.priority, self.name)] + [(-p, n) for p, n in rivals])
            if best[1] != self.name:
                continue
            c.role, c.owner, c.epoch = "owner", self.name, c.epoch + 1
            out[r] = c.latest
        return out

    def raise_epoch(self, robot: str) -> int:
        """One more epoch for a robot this controller owns (after winning a tie); the new one."""
        c = self.claims[robot]
        c.epoch += 1
        return c.epoch

    def owns_now(self, robot: str) -> bool:
        c = self.claims.get(robot)
        return c is not None and c.role == "owner"

    def epoch(self, robot: str) -> int:
        return self.claims[robot].epoch


def handover_of(loop, name: str, priority: int, epoch: int, law: str, stamp: float) -> Handover:
    """The :class:`Handover` of ``loop`` (a :class:`~adp_service.controller.RobotLoop`) now."""
    m = loop.metrics.state()
    return Handover(
        schema=SCHEMA_VERSION,
        robot=loop.robot.id,
        seq=loop.seq,
        stamp=stamp,
        owner=name,
        priority=priority,
        epoch=max(epoch, 1),
        law=law,
        mode=loop.mode,
        t=max(loop.t, 0.0),
        pose_time=loop.last_capture if loop.last_capture is not None else 0.0,
        W=[float(x) for x in loop.W],
        u=(float(loop.last_cmd[0]), float(loop.last_cmd[1])),
        Jc=loop.cost.Jc,
        Je=loop.cost.Je,
        e_last=loop.cost._last_e,  # noqa: SLF001 - the accumulator's one piece of memory
        m_n=m["n"],
        m_first=m["first"],
        m_prev=m["prev"],
        m_err=m["err"],
        m_at=m["at"],
        m_flags=m["flags"],
        m_settle=m["settle"],
    )


def adopt(loop, h: Handover, now: float) -> None:
    """Go on from handover ``h`` in ``loop``: its weights, costs, summary and trajectory clock.

    The clock goes on as the old owner's did (``t = h.t + capture - h.pose_time``): the robot
    kept moving meanwhile.  The first step takes the nominal time step; ``now`` (monotonic s) is
    when the pose watchdog starts counting.
    """
    loop.W = tuple(h.W)
    loop.cost.Jc, loop.cost.Je = h.Jc, h.Je
    loop.cost._last_e = h.e_last  # noqa: SLF001
    loop.metrics.restore(
        {
            "n": h.m_n,
            "first": h.m_first,
            "prev": h.m_prev,
            "err": h.m_err,
            "at": h.m_at,
            "flags": h.m_flags,
            "settle": h.m_settle,
        }
    )
    loop.last_cmd = tuple(h.u)
    loop.t = h.t
    if h.pose_time > 0.0:
        loop.t_start = h.pose_time - h.t
    loop.paused = 0.0
    loop.last_capture = None  # the first pose steps with the nominal time step
    loop.stale_since = None
    loop.last_rx = now
    loop.mode = "tracking" if h.mode in ("tracking", "stale") else h.mode


class Ownership:
    """The controller's side of ownership on a Zenoh session: tokens, handovers, takeovers.

    ``ctl`` is the :class:`~adp_service.controller.Controller`; this object reads its loops
    and locks, and :meth:`tick` (called from the controller's wait loop) publishes handovers and
    applies takeovers.  Events go to the controller's log.
    """

    def __init__(self, ctl, name: str):
        c = ctl.cfg.controller
        role = c.role(name)
        self.ctl, self.name, self.priority = ctl, name, role.priority
        self.claims = Claims(
            name, role.priority, role.owns, role.standby_for, list(ctl.loops), c.takeover_timeout
        )
        self.period = 1.0 / c.handover_rate_hz
        self.lock = threading.Lock()
        self.tokens: dict[str, object] = {}  # robot -> our owner or standby token
        self.pubs: dict[str, object] = {}
        self.session = None
        self.client = False
        self.started = False  # start() has decided the roles
        self._next = 0.0
        self.takeovers: list[dict] = []  # {"robot", "from", "to", "epoch", "t", "handover_age_s"}
        self.lost: list[dict] = []
        self.finished: dict[str, float] = {}  # robot -> wall time its mission ended here
        self.bridges: set[str] = set()  # bridges whose liveliness token is in sight
        self.linked = True  # a client: its router is connected (no DELETEs come when it dies)
        self.in_sight = True  # what the claims were last told
        self.was_cut = False

    # --- the hooks the controller calls -------------------------------------------------------

    def drives(self, robot: str) -> bool:
        """Whether this controller drives ``robot`` now."""
        with self.lock:
            return self.claims.owns_now(robot)

    def epoch(self, robot: str) -> int:
        with self.lock:
            return self.claims.epoch(robot)

    def note_done(self, robot: str, mode: str) -> None:
        """A command goes out in ``mode``: the first one in mode ``done`` ends the mission."""
        if mode == "done" and robot not in self.finished:
            self.finished[robot] = self.ctl.wall()

    def start(self, session) -> list:
        """Declare what ownership needs, decide each robot's role; the handles to undeclare."""
        import zenoh

        self.session = session
        prefix = self.ctl.cfg.prefix
        self.client = self.ctl.cfg.zenoh.mode == "client"
        with self.lock:
            self.claims.set_reachable(False, self.ctl.mono())  # until a bridge's token is seen
            self.in_sight = False
        handles = [
            session.liveliness().declare_subscriber(
                f"{prefix}/alive/*", self._on_alive, history=True
            ),
            session.liveliness().declare_subscriber(
                f"{prefix}/robots/*/owner/*", self._on_owner, history=True
            ),
            session.liveliness().declare_subscriber(
                f"{prefix}/robots/*/standby/*/*", self._on_standby, history=True
            ),
            session.declare_subscriber(f"{prefix}/robots/*/handover", self._on_handover),
        ]
        self.pubs = {
            r: session.declare_publisher(
                self.ctl.node.keys.robot(r, "handover"),
                priority=zenoh.Priority.INTERACTIVE_HIGH,
                express=True,
            )
            for r in self.ctl.loops
        }
        owners: dict[str, set[str]] = {}
        for reply in session.liveliness().get(f"{prefix}/robots/*/owner/*", timeout=1.0):
            if reply.ok is not None:
                parts = str(reply.ok.key_expr).split("/")
                owners.setdefault(parts[-3], set()).add(parts[-1])
        latest: dict[str, Handover] = {}
        for reply in session.get(f"{prefix}/robots/*/handover", timeout=1.0):
            if reply.ok is None:
                continue
            try:
                h = decode_as(Handover, reply.ok.payload.to_bytes())
            except MessageRejected:
                continue
            if h.robot not in latest or h.epoch > latest[h.robot].epoch:
                latest[h.robot] = h
        for r, h in latest.items():  # an owner that answered with a fresh state is alive
            if h.mode != "done" and self.ctl.wall() - h.stamp < self.claims.timeout:
                owners.setdefault(r, set()).add(h.owner)
        with self.lock:
            taken = self.claims.begin(owners, latest)
        # answered from here on: our own provisional state must not answer our own question
        handles.append(session.declare_queryable(f"{prefix}/robots/*/handover", self._answer))
        self.started = True
        for r in self.ctl.loops:
            if r in taken:
                self._take(r, taken[r], "start")
            elif self.claims.claims[r].role == "standby":
                self._declare(r)
                self.ctl.log.log(
                    "standby",
                    f"standing by (owner {self.claims.claims[r].owner or 'not heard yet'}, "
                    f"priority {self.priority})",
                    robot=r,
                )
        return handles + [_Tokens(self)]

    def tick(self, now: float) -> None:
        """Publish handovers when due; take over the robots whose owner died or fell silent."""
        if self.client and self.session is not None:
            try:
                linked = bool(list(self.session.info.routers_zid()))
            except Exception:  # a closing session
                linked = False
            if linked != self.linked:
                self.linked = linked
                self._reach(now)
        with self.lock:
            due = self.claims.due(now)
        for r, h in due.items():
            self._take(r, h, "takeover")
        if now >= self._next or due:
            self._next = now + self.period
            self.publish_all()
        for r, loop in self.ctl.loops.items():  # a standby whose owner finished is done too
            c = self.claims.claims[r]
            if c.role != "owner" and c.done and loop.mode != "done":
                with self.ctl.locks[r]:
                    loop.mode = "done"
        roles = {r: c.role for r, c in self.claims.claims.items()}
        if getattr(self.ctl, "service", None) is None and all(  # a service waits for missions
            lp.mode == "done" or roles[r] == "none" for r, lp in self.ctl.loops.items()
        ):
            self.ctl.done.set()  # nothing left to drive or to stand by for

    def publish_all(self) -> None:
        """One handover for every robot this controller owns."""
        for r in self.ctl.loops:
            payload = self._handover(r)
            if payload is not None and r in self.pubs:
                try:
                    self.pubs[r].put(payload)
                except Exception:  # a closing session
                    pass

    def summary(self) -> dict:
        with self.lock:
            roles = {
                r: {"role": c.role, "epoch": c.epoch, "finished_at": self.finished.get(r)}
                for r, c in self.claims.claims.items()
            }
        return {"name": self.name, "roles": roles, "takeovers": self.takeovers, "lost": self.lost}

    # --- inside -------------------------------------------------------------------------------

    def _handover(self, r: str, only_owned: bool = True) -> bytes | None:
        with self.lock:
            c = self.claims.claims[r]
            owned = c.role == "owner"
            epoch = c.epoch
            kept = c.latest
        if not owned:
            return None if only_owned or kept is None else encode(kept)
        loop = self.ctl.loops[r]
        with self.ctl.locks[r]:
            h = handover_of(
                loop, self.name, self.priority, epoch, self.ctl.law.name, self.ctl.wall()
            )
        return encode(h)

    def _take(self, r: str, h: Handover | None, why: str) -> None:
        loop = self.ctl.loops[r]
        now = self.ctl.mono()
        with self.lock:
            c = self.claims.claims[r]
            epoch, old = c.epoch, (h.owner if h is not None else "")
        with self.ctl.locks[r]:
            if h is not None:
                adopt(loop, h, now)
            W = list(loop.W)  # what it goes on from: its poses step the loop from here on
        self._declare(r)
        rec = {
            "robot": r,
            "from": old,
            "to": self.name,
            "epoch": epoch,
            "t": self.ctl.wall(),
            "handover_age_s": None if h is None else self.ctl.wall() - h.stamp,
        }
        if why == "takeover":
            self.takeovers.append(rec)
        self.ctl.log.log(
            why if why == "takeover" else "own",
            f"driving at epoch {epoch}"
            + (f", going on from {old}'s handover (t = {h.t:.3f} s)" if h is not None else ""),
            level="warn" if why == "takeover" else "info",
            robot=r,
            epoch=epoch,
            previous=old,
            W=W,
            handover_seq=None if h is None else h.seq,
        )
        payload = self._handover(r)
        if payload is not None and r in self.pubs:
            self.pubs[r].put(payload)

    def _declare(self, r: str) -> None:
        """Our token for ``r``: owner or standby, whichever our role is now (the old one gone)."""
        prefix = self.ctl.cfg.prefix
        with self.lock:
            role = self.claims.claims[r].role
        old = self.tokens.pop(r, None)
        if role == "owner":
            key = f"{prefix}/robots/{r}/owner/{self.name}"
        elif role == "standby":
            key = f"{prefix}/robots/{r}/standby/{self.name}/{self.priority}"
        else:
            key = None
        if key is not None:
            self.tokens[r] = self.session.liveliness().declare_token(key)
        if old is not None:
            _undeclare(old)

    def _on_alive(self, sample) -> None:
        import zenoh

        name = str(sample.key_expr).rsplit("/", 1)[-1]
        if not name.startswith("bridge"):
            return
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.bridges.add(name)
            else:
                self.bridges.discard(name)
        self._reach(self.ctl.mono())

    def _reach(self, now: float) -> None:
        """Tell the claims whether a bridge is in sight (and our router linked); log a change."""
        with self.lock:
            sight = bool(self.bridges) and self.linked
            self.claims.set_reachable(sight, now)
            changed, self.in_sight = sight != self.in_sight, sight
        stands_by = any(c.role == "standby" for c in self.claims.claims.values())
        if changed and self.started and stands_by:
            if sight and self.was_cut:
                self.ctl.log.log("in_sight", "a bridge is in sight again: standing by as before")
            elif not sight:
                self.was_cut = True
                why = "no router" if not self.linked else "no bridge in sight"
                self.ctl.log.log(
                    "cut_off", f"{why}: taking no robot over until one is", level="warn"
                )

    def _on_owner(self, sample) -> None:
        import zenoh

        parts = str(sample.key_expr).split("/")
        with self.lock:
            self.claims.on_owner_token(
                parts[-3], parts[-1], sample.kind == zenoh.SampleKind.PUT, self.ctl.mono()
            )

    def _on_standby(self, sample) -> None:
        import zenoh

        parts = str(sample.key_expr).split("/")
        try:
            prio = int(parts[-1])
        except ValueError:
            return
        with self.lock:
            self.claims.on_standby_token(
                parts[-4], parts[-2], prio, sample.kind == zenoh.SampleKind.PUT
            )

    def _on_handover(self, sample) -> None:
        try:
            h = decode_as(Handover, sample.payload.to_bytes())
        except MessageRejected as e:
            self.ctl.node.rejects.reject(str(sample.key_expr), e.reason, e.detail)
            return
        with self.lock:
            verdict = self.claims.on_handover(h, self.ctl.mono())
            epoch = self.claims.epoch(h.robot) if h.robot in self.claims.claims else 0
            if verdict == "raise":
                epoch = self.claims.raise_epoch(h.robot)
        if verdict == "lost":
            self.lost.append(
                {"robot": h.robot, "to": h.owner, "epoch": h.epoch, "t": self.ctl.wall()}
            )
            with self.ctl.locks[h.robot]:
                self.ctl.loops[h.robot].mode = "idle"
            self._declare(h.robot)
            self.ctl.log.log(
                "lost_robot",
                f"{h.owner} drives this robot at epoch {h.epoch}: standing by",
                level="warn",
                robot=h.robot,
            )
        elif verdict == "raise":
            self.ctl.log.log(
                "epoch_raced",
                f"{h.owner} claimed the same epoch: keeping the robot at epoch {epoch}",
                level="warn",
                robot=h.robot,
            )

    def _answer(self, query) -> None:
        import zenoh

        with query:
            for r in self.ctl.loops:
                key = self.ctl.node.keys.robot(r, "handover")
                if zenoh.KeyExpr(key).intersects(query.key_expr):
                    payload = self._handover(r, only_owned=False)
                    if payload is not None:
                        query.reply(key, payload)


class _Tokens:
    """Undeclares the ownership tokens with the controller's other handles."""

    def __init__(self, own: Ownership):
        self.own = own

    def undeclare(self) -> None:
        for t in list(self.own.tokens.values()):
            _undeclare(t)
        self.own.tokens.clear()


def _undeclare(handle) -> None:
    try:
        handle.undeclare()
    except Exception:  # a closing session
        pass


class SoleOwner:
    """Ownership when one controller drives every robot and nobody stands by: the fleet's frame
    path (:mod:`adp_service.fleet`), which sends its CommandFrames at epoch 0 without tokens or
    handovers (failover runs on the per-robot keys; the config refuses standbys on frames).

    The same hooks as :class:`Ownership`, each one a no-op or a constant.
    """

    def __init__(self, name: str):
        self.name = name

    def drives(self, robot: str) -> bool:
        return True

    def epoch(self, robot: str) -> int:
        return 0

    def note_done(self, robot: str, mode: str) -> None:
        pass

    def start(self, session) -> list:
        return []

    def tick(self, now: float) -> None:
        pass

    def publish_all(self) -> None:
        pass

    def summary(self) -> dict:
        return {"name": self.name, "roles": {}, "takeovers": [], "lost": []}
