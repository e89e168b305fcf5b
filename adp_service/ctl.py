"""``adp-service ctl``: missions for a running service, from the command line.

::

    adp-service ctl follow qbot1 --trajectory figure-eight      # or --csv PATH, --waypoints ...
    adp-service ctl pause qbot1 | resume qbot1 | stop qbot1 | stop --all
    adp-service ctl status [--json]
    adp-service ctl watch qbot1

Each command sends one typed request (:mod:`adp_service.messages`, ``Mission*``) to the
controller's queryable ``{prefix}/robots/{id}/mission`` over the same Zenoh config as the nodes
(``--config``; as the node ``ctl``: in client mode with ``deploy/zenoh/secrets/ctl.json5``, the
user the router lets send mission requests).

Exit codes: 0 the request was accepted (``watch``: the mission completed), 1 it was refused (the
reason on one line; ``watch``: the mission ended otherwise), 2 a usage or connection error.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import threading
import time
from pathlib import Path

from .argtypes import add_config, positive_float

__all__ = ["main", "CtlError", "Client"]

NODE = "ctl"


class CtlError(Exception):
    """A usage or connection problem: one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise CtlError(message)


def _seconds(text: str) -> float:
    """A --timeout: a positive, finite number of seconds."""
    return positive_float(text, "number of seconds")


def _common(
    p: argparse.ArgumentParser,
    timeout: float = 5.0,
    what: str = "seconds to wait for the service's reply (default 5)",
) -> None:
    """``--config`` and ``--timeout`` (``timeout`` s by default, explained by ``what``)."""
    add_config(p, "the service's config TOML")
    p.add_argument("--timeout", type=_seconds, default=timeout, metavar="S", help=what)


EXIT_CODES = (
    "exit codes: 0 the request was accepted (watch: the mission completed; stop --all: also when "
    "nothing was running), 1 it was refused, the reason on one line (watch: the mission ended "
    "otherwise), 2 a usage or connection error (watch: nothing ended within --timeout)."
)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="adp-service ctl",
        description='Send mission requests to a running adp-service (mode = "service"), over the '
        "same Zenoh config as its nodes (--config, the same file as the service's).",
        epilog=EXIT_CODES,
    )
    sub = p.add_subparsers(dest="cmd", metavar="COMMAND", required=True, parser_class=_Parser)
    f = sub.add_parser(
        "follow",
        help="start a mission: a named trajectory, a CSV or waypoints",
        description="Start a mission on ROBOT (refused while one runs, unless --replace).",
        epilog=EXIT_CODES,
    )
    f.add_argument("robot", help="the robot's id in the config")
    src = f.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--trajectory",
        choices=("paper-sim", "paper-exp", "figure-eight"),
        help="a named trajectory (60 s, 60 s, 40 s)",
    )
    src.add_argument("--csv", metavar="PATH", help="CSV profile, header t,x,y[,theta,v,w]")
    src.add_argument(
        "--waypoints",
        metavar="X,Y,V;...",
        help="waypoints (m, m, m/s) separated by ';', driven from where the robot is",
    )
    f.add_argument(
        "--start",
        choices=("lead_in", "here", "absolute"),
        default="lead_in",
        help="lead_in (default): a short lead-in from the robot's pose; here: the trajectory "
        "moved to start at the robot; absolute: as given",
    )
    for option, metavar, what in (  # the request's times, 0 (the default) where not given
        ("--t-offset", "S", "begin at this trajectory time (default 0)"),
        (
            "--duration",
            "S",
            "seconds of the trajectory to follow, the lead-in not counted (default: its own)",
        ),
        (
            "--start-at",
            "UNIX_S",
            "start at this Unix time, at most an hour ahead (default: at once)",
        ),
    ):
        f.add_argument(option, type=float, default=0.0, metavar=metavar, help=what)
    f.add_argument(
        "--law", default="", help="the configured law (default) or one of its mission_laws"
    )
    f.add_argument("--replace", action="store_true", help="take over from a running mission")
    f.add_argument("--mission", metavar="ID", help="the mission's id (default: from the time)")
    for name, what in (
        ("pause", "pause the robot's mission (clock held, weights frozen)"),
        ("resume", "resume a paused mission"),
    ):
        sp = sub.add_parser(name, help=what, description=what, epilog=EXIT_CODES)
        sp.add_argument("robot", help="the robot's id in the config")
        _common(sp)
    what = "stop a robot's mission (or every robot's with --all); the robot holds still"
    s = sub.add_parser("stop", help=what, description=what, epilog=EXIT_CODES)
    s.add_argument("robot", nargs="?", help="the robot's id in the config")
    s.add_argument(
        "--all", action="store_true", help="every robot with a mission following or paused"
    )
    what = "every robot's mission state (or one robot's), as a table or JSON"
    st = sub.add_parser("status", help=what, description=what, epilog=EXIT_CODES)
    st.add_argument("robot", nargs="?", help="only this robot")
    st.add_argument(
        "--json",
        action="store_true",
        help='{"robots": {id: {"state", "mission", "progress", "error"}}} on stdout',
    )
    what = "print the robot's feedback (a line a second) until its mission ends, then its result"
    w = sub.add_parser("watch", help=what, description=what, epilog=EXIT_CODES)
    w.add_argument("robot", help="the robot's id in the config")
    for sp in (f, s, st):
        _common(sp)
    _common(w, 3600.0, "give up after S s (default 3600)")
    return p


class Client:
    """A Zenoh session as the node ``ctl`` and the requests it sends (use it as a context
    manager)."""

    def __init__(self, cfg, timeout: float):
        from .config import ConfigError
        from .keys import Keys
        from .transport import TransportError, open_session

        self.cfg, self.timeout, self.keys = cfg, timeout, Keys(cfg.prefix)
        try:
            self._cm = open_session(cfg, NODE)
            self.session = self._cm.__enter__()
        except (TransportError, ConfigError) as e:
            raise CtlError(str(e)) from None

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self._cm.__exit__(*exc)

    def wait_for_service(self) -> None:
        """Until the controller's liveliness token is seen (peer links take a moment)."""
        end = time.time() + self.timeout
        while time.time() < end:
            got = self.session.liveliness().get(self.keys.alive("controller"), timeout=0.5)
            if any(r.ok is not None for r in got):
                return
            time.sleep(0.1)
        raise CtlError(
            f"no controller reachable on prefix {self.cfg.prefix!r} within {self.timeout:g} s "
            "(is the service running, with this --config?)"
        )

    def request(self, robot: str, msg_cls, **fields) -> list:
        """Send one request (the key of ``robot``, or every robot for ``"*"``); the replies."""
        return self.send(robot, make_request(robot, msg_cls, **fields))

    def send(self, robot: str, payload: bytes) -> list:
        """Send one request payload on ``robot``'s mission key (``"*"``: every robot's); the
        decoded replies (none: CtlError)."""
        from .messages import MessageRejected, MissionReply, decode_as

        key = self.keys.robot(robot, "mission")
        out = []
        for r in self.session.get(key, payload=payload, timeout=self.timeout):
            if r.ok is None:
                continue
            try:
                out.append(decode_as(MissionReply, r.ok.payload.to_bytes()))
            except MessageRejected as e:
                raise CtlError(f"a reply that does not decode: {e}") from None
        if not out:
            raise CtlError(f"no reply from the service on {key} within {self.timeout:g} s")
        return out


_seqs = itertools.count(1)


def make_request(robot: str, msg_cls, **fields) -> bytes:
    """A request for ``robot`` (``"*"``: every robot, status only), checked against the message's
    bounds (CtlError naming the field), encoded."""
    import msgspec

    from .messages import SCHEMA_VERSION
    from .service import WILDCARD_ROBOT

    head = WILDCARD_ROBOT if robot == "*" else robot
    msg = msg_cls(schema=SCHEMA_VERSION, robot=head, seq=next(_seqs), stamp=time.time(), **fields)
    payload = msgspec.msgpack.encode(msg)
    try:  # construction does not check the bounds: decoding does
        msgspec.msgpack.decode(payload, type=msg_cls)
    except msgspec.ValidationError as e:
        raise CtlError(f"bad request: {_named(msg_cls, str(e))}") from None
    return payload


def _named(msg_cls, text: str) -> str:
    """msgspec's message with the field it names by array index (``$[11]``) named as the option
    (``--duration``); the message's tag is element 0."""
    import re

    import msgspec

    m = re.search(r" - at `\$\[(\d+)\]`", text)
    names = [f.name for f in msgspec.structs.fields(msg_cls)]
    if not m or not 0 < int(m.group(1)) <= len(names):
        return text
    name = names[int(m.group(1)) - 1]
    return f"--{name.replace('_', '-')}: {text[: m.start()]}"


def _load(a):
    from .config import ConfigError, load_config

    try:
        return load_config(a.config)
    except ConfigError as e:
        raise CtlError(str(e)) from None


def _waypoints(text: str) -> list[tuple[float, float, float]]:
    out = []
    for i, part in enumerate(p for p in text.split(";") if p.strip()):
        try:
            x, y, v = (float(c) for c in part.split(","))
        except ValueError:
            raise CtlError(f"--waypoints: waypoint {i} {part.strip()!r} is not x,y,v") from None
        out.append((x, y, v))
    if not out:
        raise CtlError("--waypoints: no waypoint given")
    return out


_FOLLOW_FIELDS = ("start", "t_offset", "duration", "start_at", "law", "replace")
"""The options of ``follow`` that are :class:`~adp_service.messages.MissionFollow` fields of the
same name (``--t-offset``: ``t_offset``), sent as given."""


def _follow_fields(a) -> dict:
    fields: dict = {name: getattr(a, name) for name in _FOLLOW_FIELDS}
    fields["mission"] = a.mission or time.strftime("m%Y%m%d-%H%M%S-") + f"{time.time() % 1:.3f}"[2:]
    if a.trajectory:
        fields["trajectory"] = a.trajectory
    elif a.csv:
        try:
            fields["csv"] = Path(a.csv).read_text(encoding="utf-8")
        except OSError as e:
            raise CtlError(f"--csv {a.csv}: {e.strerror}") from None
        except UnicodeDecodeError:
            raise CtlError(f"--csv {a.csv}: not UTF-8 text") from None
    else:
        fields["waypoints"] = _waypoints(a.waypoints)
    return fields


def _row(r) -> dict:
    return {"state": r.state, "mission": r.mission, "progress": r.progress, "error": r.error}


def _verdict(replies, out) -> int:
    """Print one line per reply; 0 if every one was accepted, else 1."""
    code = 0
    for r in replies:
        if r.accepted:
            print(
                f"{r.robot}: accepted: {r.state}"
                + (f" (mission {r.mission}, {100 * r.progress:.0f} %)" if r.mission else ""),
                file=out,
            )
        else:
            hint = " (ctl follow --replace)" if r.reason == "busy" else ""
            print(f"{r.robot}: refused: {r.reason}: {r.detail}{hint}", file=sys.stderr)
            code = 1
    return code


def run(a, out=sys.stdout) -> int:
    from .messages import (
        MissionFollow,
        MissionPause,
        MissionResume,
        MissionStatus,
        MissionStop,
    )

    cfg = _load(a)
    if a.cmd == "stop" and bool(a.all) == bool(a.robot):
        raise CtlError("stop: name a robot or --all (not both)")
    fields = _follow_fields(a) if a.cmd == "follow" else {}
    if a.cmd == "watch":
        return watch(cfg, a.robot, a.timeout, out)
    cls = {
        "follow": MissionFollow,
        "pause": MissionPause,
        "resume": MissionResume,
        "stop": MissionStop,
    }.get(a.cmd)
    payload = make_request(a.robot, cls, **fields) if cls and a.robot else b""  # checked first
    with Client(cfg, a.timeout) as c:
        c.wait_for_service()
        if a.cmd == "status":
            replies = c.request(a.robot or "*", MissionStatus)
            if a.json:
                print(json.dumps({"robots": {r.robot: _row(r) for r in replies}}), file=out)
                return 0 if all(r.accepted for r in replies) else 1
            refused = [r for r in replies if not r.accepted]
            if refused:  # (an unknown robot): its reason, no table
                return _verdict(refused, out)
            print(
                f"{'robot':<12} {'state':<10} {'mission':<24} {'progress':>8} {'error':>8}",
                file=out,
            )
            for r in sorted(replies, key=lambda r: r.robot):
                print(
                    f"{r.robot:<12} {r.state:<10} {r.mission or '-':<24} "
                    f"{100 * r.progress:>7.1f}% {r.error:>8.4f}",
                    file=out,
                )
            return 0
        if a.cmd == "stop" and a.all:
            robots = [
                r.robot for r in c.request("*", MissionStatus) if r.state in ("following", "paused")
            ]
            if not robots:
                print("no mission is running", file=out)
                return 0
            replies = [rep for r in robots for rep in c.request(r, MissionStop)]
            return _verdict(replies, out)
        return _verdict(c.send(a.robot, payload), out)


def watch(cfg, robot: str, timeout: float, out=sys.stdout) -> int:
    """Print the robot's feedback (one line a second at most) until its mission ends: 0 when it
    completed, 1 otherwise (the outcome on one line), 2 when nothing ended within ``timeout``."""
    from .messages import (
        MessageRejected,
        MissionFeedback,
        MissionResult,
        MissionStatus,
        decode_as,
    )

    done = threading.Event()
    ended: list = []
    last = [0.0]

    with Client(cfg, min(timeout, 5.0)) as c:

        def on_state(sample):
            try:
                fb = decode_as(MissionFeedback, sample.payload.to_bytes())
            except MessageRejected:
                return
            now = time.time()
            if now - last[0] >= 1.0:
                last[0] = now
                print(
                    f"{robot}: {fb.state} {fb.mission or '-'} t {fb.t:.1f}/{fb.length:.1f} s "
                    f"({100 * fb.progress:.0f} %) |z| {fb.error:.4f} Jc {fb.Jc:.3g} Je {fb.Je:.3g}",
                    file=out,
                    flush=True,
                )

        def on_result(sample):
            try:
                ended.append(decode_as(MissionResult, sample.payload.to_bytes()))
            except MessageRejected:
                return
            done.set()

        subs = [
            c.session.declare_subscriber(c.keys.mission_state(robot), on_state),
            c.session.declare_subscriber(c.keys.mission_result(robot), on_result),
        ]
        try:
            c.wait_for_service()
            (st,) = c.request(robot, MissionStatus)
            if not st.accepted:
                print(f"{robot}: refused: {st.reason}: {st.detail}", file=sys.stderr)
                return 1
            if st.state not in ("following", "paused"):
                print(f"{robot}: {st.state}, no mission running", file=out)
                return 0
            if not done.wait(timeout):
                raise CtlError(f"the mission did not end within {timeout:g} s")
        finally:
            for s in subs:
                s.undeclare()
    r = ended[0]
    settle = "never" if r.settle_s is None else f"{r.settle_s:.2f} s"
    line = (
        f"{robot}: {r.mission} {r.outcome}: {r.why}; t {r.t_end:.2f}/{r.length:.2f} s, "
        f"Jc {r.Jc:.4g}, Je {r.Je:.4g}, settle {settle}, final |z| {r.final_err:.4g}"
    )
    print(line, file=out if r.outcome == "completed" else sys.stderr)
    return 0 if r.outcome == "completed" else 1


def main(argv=None) -> int:
    """``adp-service ctl ...``; the exit code."""
    import zenoh

    zenoh.init_log_from_env_or("error")
    try:
        a = build_parser().parse_args(argv)
        return run(a)
    except CtlError as e:
        print(f"adp-service ctl: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
