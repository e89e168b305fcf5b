"""``robot-bridge check``: look at every robot's link before driving, moving nothing.

Per robot, for about ``--time`` seconds:

* ``udp``: sends stop frames flagged keepalive (wheels 0) to the agent and
  reports replies, RTT, whether the replies authenticate under the robot's
  key, and the odometry and watchdog flag they carry;
* ``kobuki``: opens the serial port or TCP bridge, sends zero-speed Base
  Control only, and reports the feedback rate and period, refused packets,
  battery, bumper, cliff and wheel-drop flags, and the encoder odometry;
* ``ros2``: publishes nothing; reports whether anything subscribes to the
  command key (the ROS 2 base driver, through zenoh-bridge-ros2dds or
  rmw_zenoh) and the odometry topic's rate and last pose.

Before the robots: when ``zenoh.config_file`` is set (the secure router), whether
every node's client file and the certificates it names exist (else one line
naming the missing files and ``deploy/zenoh/mksecrets.sh``, and exit 2).

A healthy robot gets a few lines on stdout; a faulty one exactly one line on
stderr naming the fault.  Exit 0 when every robot is healthy, 2 otherwise
(and for a bad config or key).

Run it before starting the bridge: a ``udp`` robot accepts check's frames,
whose sequence numbers start at the current time, and would then refuse the
frames of a bridge started earlier as replays (it stops itself on its
watchdog) until that bridge restarts.
"""

from __future__ import annotations

import argparse
import select
import sys
import time
from collections import Counter
from pathlib import Path
from typing import NamedTuple

from adp_service.config import Config, ConfigError, RobotConfig, load_config

from .links.udp.codec import Command, LinkError, SequenceCounter, decode_reply, encode_command
from .links.udp.keys import resolve_key
from .meter import LinkMeter

__all__ = [
    "Health",
    "check_secrets",
    "check_udp",
    "check_kobuki",
    "check_ros2",
    "run_check",
    "main",
]


class Health(NamedTuple):
    """What check found on one robot: ``ok``, lines for a person (one, the fault, when not ok)."""

    ok: bool
    lines: list[str]


def _fault(robot: RobotConfig, where: str, why: str) -> Health:
    return Health(False, [f"{robot.id}: {where}: {why}"])


def check_udp(robot: RobotConfig, key: bytes, duration: float = 1.0, frames: int = 5) -> Health:
    """Send ``frames`` stop+keepalive frames over ``duration`` s to the robot's agent and judge the
    replies."""
    from .links.udp.host import open_link_socket

    where = f"udp {robot.link.host}:{robot.link.port}"
    try:
        sock = open_link_socket(robot)
    except OSError as e:
        return Health(False, [str(e)])
    seq = SequenceCounter()
    meter = LinkMeter(reply_timeout=duration)
    rejected: Counter[str] = Counter()
    refused = 0
    last = None
    gap = duration / max(frames, 1)
    try:
        t_end = time.monotonic() + duration
        next_send = time.monotonic()
        sent = 0
        while time.monotonic() < t_end:
            now = time.monotonic()
            if sent < frames and now >= next_send:
                s = seq.next()
                try:
                    sock.send(
                        encode_command(
                            Command(robot.id, s, time.time(), 0.0, 0.0, 0.0, True, True), key
                        )
                    )
                    meter.on_sent(s, now)
                except OSError as e:
                    if not isinstance(e, ConnectionRefusedError):
                        return _fault(robot, where, f"send failed: {e.strerror or e}")
                    refused += 1
                sent += 1
                next_send += gap
            wake = min(next_send, t_end) if sent < frames else t_end
            if not select.select([sock], [], [], max(0.0, wake - time.monotonic()))[0]:
                continue
            try:
                data = sock.recv(2048)
            except BlockingIOError:
                continue
            except ConnectionRefusedError:
                refused += 1
                continue
            try:
                rep = decode_reply(data, key, robot.id)
                meter.on_reply(rep.seq, time.monotonic())
                last = rep
            except LinkError as e:
                rejected[e.reason] += 1
    finally:
        sock.close()
    snap = meter.snapshot()
    if snap["acked"] == 0:
        if rejected.get("bad_tag"):
            return _fault(
                robot,
                where,
                f"{rejected['bad_tag']} replies do not authenticate: the robot's key differs "
                "from the bridge's",
            )
        if rejected:
            return _fault(robot, where, f"replies refused: {dict(rejected)}")
        if refused:
            return _fault(robot, where, "nothing listens there (connection refused)")
        return _fault(
            robot,
            where,
            f"no reply in {duration:g} s (robot off, wrong address or port, or its key "
            "differs: the agent ignores frames that do not authenticate)",
        )
    lines = [
        f"{robot.id}: {where}: reachable, {snap['acked']}/{snap['sent']} replies, "
        f"rtt p50 {snap['rtt_ms_p50']:.2f} ms (max {snap['rtt_ms_max']:.2f} ms), auth ok"
        + (f", {sum(rejected.values())} replies refused {dict(rejected)}" if rejected else "")
    ]
    state = (
        "stopped by its watchdog" if last.watchdog else ("stopped" if last.stopped else "moving")
    )
    lines.append(
        f"{robot.id}: odometry x={last.x:.3f} m y={last.y:.3f} m theta={last.theta:.3f} rad, "
        f"wheels {last.pos_left:.2f}/{last.pos_right:.2f} rad; robot {state}"
    )
    return Health(True, lines)


def check_kobuki(robot: RobotConfig, duration: float = 1.0) -> Health:
    """Open the Kobuki's port or bridge, send zero speed, and judge ``duration`` s of its
    feedback."""
    from .links.kobuki.byte_stream import describe
    from .links.kobuki.codec import FEEDBACK_HZ
    from .links.kobuki.driver import kobuki_driver_for

    lk = robot.link
    where = f"kobuki {describe(lk.device, lk.tcp)}"
    rejects: Counter[str] = Counter()
    drops: list[str] = []

    def on_event(kind, text, level):
        if kind == "disconnect":
            drops.append(text)

    try:
        drv = kobuki_driver_for(
            robot.id,
            lk.device,
            lk.tcp,
            lk.baud,
            robot.drive,
            robot.limits,
            on_reject=lambda reason, detail: rejects.update([reason]),
            on_event=on_event,
        )
    except OSError as e:
        return Health(False, [str(e)])
    try:
        drv.stop()
        t0 = time.monotonic()
        while time.monotonic() - t0 < duration:
            drv.poll(0.05)
        drv.stop()
    except OSError as e:
        return _fault(robot, where, str(e))
    finally:
        drv.close()
    snap = drv.snapshot()
    rate = snap["acked"] / duration
    if snap["acked"] == 0 and drops:
        return _fault(
            robot,
            where,
            f"the connection was closed at once ({len(drops)} times): is another program "
            "(a running bridge or agent) using the base?",
        )
    if snap["acked"] == 0:
        why = (
            f"no feedback in {duration:g} s (base switched off, wrong port, or not {lk.baud} baud)"
        )
        if rejects:
            why += f"; {sum(rejects.values())} packets refused {dict(rejects)}"
        return _fault(robot, where, why)
    if rate < 0.5 * FEEDBACK_HZ:
        return _fault(
            robot,
            where,
            f"feedback at {rate:.0f} Hz, expected {FEEDBACK_HZ:.0f} Hz "
            f"({sum(rejects.values())} packets refused {dict(rejects)})",
        )
    s = drv.sensor_summary()
    o = drv.state()
    flags = [
        name
        for name, v in (
            ("bumper", s["bumper"]),
            ("cliff", s["cliff"]),
            ("wheel drop", s["wheel_drop"]),
            ("overcurrent", s["overcurrent"]),
        )
        if v
    ]
    lines = [
        f"{robot.id}: {where}: reachable, feedback {rate:.0f} Hz "
        f"(period p50 {snap['rtt_ms_p50']:.1f} ms, "
        f"max {snap['rtt_ms_max']:.1f} ms), {snap['lost']} lost, "
        f"{snap['rejected']} refused, zero speed sent",
        f"{robot.id}: battery {s['battery_v']:.1f} V, charger {s['charger']}, "
        + (
            f"ALERT: {', '.join(flags)}"
            if flags
            else "no bumper, cliff, wheel-drop or overcurrent flag"
        ),
        f"{robot.id}: encoders {s['left_encoder']}/{s['right_encoder']} ticks, odometry "
        f"x={o.odom_x:.3f} m y={o.odom_y:.3f} m theta={o.odom_theta:.3f} rad",
    ]
    return Health(True, lines)


def check_ros2(robot: RobotConfig, session, duration: float = 1.0) -> Health:
    """Without publishing: is anything subscribed to the command key, and is odometry flowing?"""
    from .links.ros2 import codec as ros2

    lk = robot.link
    keys = ros2.link_keys(lk)
    cmd_key, odom_key = keys.cmd, keys.odom_any
    got: list = []
    bad: Counter[str] = Counter()

    def on_odom(sample):
        try:
            got.append((time.monotonic(), ros2.decode_odometry(sample.payload.to_bytes())))
        except ros2.CdrError as e:
            bad[e.reason] += 1

    pub = session.declare_publisher(cmd_key)
    sub = session.declare_subscriber(odom_key, on_odom)
    try:
        t0 = time.monotonic()
        matched = False
        while time.monotonic() - t0 < max(duration, 0.5):
            matched = matched or bool(pub.matching_status.matching)
            time.sleep(0.05)
    finally:
        sub.undeclare()
        pub.undeclare()
    where = f"ros2 {cmd_key}"
    if not matched:
        return _fault(
            robot,
            where,
            f"nothing subscribes to the command key in {max(duration, 0.5):g} s "
            f"(is the robot's zenoh-bridge-ros2dds or rmw_zenoh router reachable, and the "
            f"namespace and key_style '{lk.key_style}' right?)",
        )
    lines = [f"{robot.id}: {where}: a subscriber is there (nothing published)"]
    if got:
        rate = (
            (len(got) - 1) / (got[-1][0] - got[0][0])
            if len(got) > 1 and got[-1][0] > got[0][0]
            else 0.0
        )
        o = got[-1][1]
        lines.append(
            f"{robot.id}: odometry on {odom_key}: {len(got)} samples ({rate:.0f} Hz), "
            f"x={o.x:.3f} m y={o.y:.3f} m theta={o.theta:.3f} rad"
            + (f", {sum(bad.values())} refused {dict(bad)}" if bad else "")
        )
    else:
        lines.append(
            f"{robot.id}: no odometry on {odom_key}"
            + (f" ({sum(bad.values())} samples refused {dict(bad)})" if bad else " (optional)")
        )
    return Health(True, lines)


MKSECRETS = "deploy/zenoh/mksecrets.sh"


def check_secrets(cfg: Config) -> Health | None:
    """Do the Zenoh files the lab's nodes load exist, and the certificates they name?

    None when the config names no such file.

    ``zenoh.config_file`` (with ``{node}``) names one client file per node the
    launcher starts (:func:`adp_service.launcher.lab_nodes`); each must exist,
    and so must every certificate and dictionary it names.  The fault names
    the missing files and the command that makes them.
    """
    from adp_service.launcher import lab_nodes
    from adp_service.transport import node_config_file, zenoh_config

    if cfg.zenoh.config_file is None:
        return None
    nodes = lab_nodes(cfg)
    files = {n: node_config_file(cfg, n) for n in nodes}
    missing = [f for f in files.values() if not Path(f).is_file()]
    if missing:
        return Health(
            False,
            [
                f"zenoh: secrets missing: {', '.join(missing)}; make them with "
                f"{MKSECRETS} (docs/security.md)"
            ],
        )
    for n in nodes:
        try:
            zenoh_config(cfg, n)
        except ConfigError as e:
            return Health(False, [f"zenoh: {e}; {MKSECRETS} makes what is missing"])
    folder = Path(cfg.zenoh.config_file).parent
    router = [f for f in ("server.pem", "server.key", "users.txt") if (folder / f).is_file()]
    found = ", ".join(router) or "none (the router runs elsewhere?)"
    return Health(
        True,
        [
            f"zenoh: secrets present: {', '.join(files.values())} and the files they "
            f"name; router files in {folder}: {found}"
        ],
    )


def run_check(
    cfg: Config, run_dir: Path | None, duration: float = 1.0, out=sys.stdout, err=sys.stderr
) -> int:
    """Check every robot of ``cfg``; write the report to ``out``/``err``; returns 0 if all are
    healthy, else 2.

    Raises
    ------
    ConfigError
        A udp robot's key is missing or short.
    TransportError
        A ros2 robot's Zenoh session cannot be opened.
    """
    secrets = check_secrets(cfg)
    if secrets is not None:
        for line in secrets.lines:
            print(line, file=out if secrets.ok else err, flush=True)
    for n, ep in cfg.zenoh.open_endpoints().items():
        print(
            f"zenoh: warning: {n} listens on {ep} (open_peer = true): anyone on that network "
            "can put poses and commands",
            file=err,
            flush=True,
        )
    keys = {}
    for r in cfg.robots:
        if r.link.kind == "udp":
            if r.link.key_file is None and run_dir is None:
                raise ConfigError(
                    f"robot {r.id}: no key: set robots.link.key_file or pass --run-dir with "
                    f"keys/{r.id}.key"
                )
            keys[r.id] = resolve_key(r, run_dir or ".")
    session = None
    if any(r.link.kind == "ros2" for r in cfg.robots):
        from adp_service.transport import open_session

        # a client uses the bridge's credentials (check runs before the bridge); a peer connects
        session = open_session(cfg, "bridge" if cfg.zenoh.mode == "client" else "check")
    healthy = 0
    try:
        for r in cfg.robots:
            if r.link.kind == "udp":
                h = check_udp(r, keys[r.id], duration)
            elif r.link.kind == "kobuki":
                h = check_kobuki(r, duration)
            else:
                h = check_ros2(r, session, duration)
            for line in h.lines:
                print(line, file=out if h.ok else err, flush=True)
            healthy += h.ok
    finally:
        if session is not None:
            session.close()
    if healthy == len(cfg.robots) and (secrets is None or secrets.ok):
        print(f"check: {healthy} robot(s) healthy", file=out, flush=True)
        return 0
    return 2


def main(argv: list[str] | None = None) -> int:
    """``robot-bridge check --config FILE [--run-dir DIR] [--time S]``; returns the exit code."""
    p = argparse.ArgumentParser(
        prog="robot-bridge check",
        description=(
            "Look at every robot's link before driving, moving nothing: udp robots get stop frames "
            "only (replies, RTT, authentication, odometry), kobuki robots zero speed only "
            "(feedback rate, battery, bumper/cliff/wheel-drop flags, encoders), ros2 robots "
            "nothing at all (a subscriber on the command key, odometry). With zenoh.config_file "
            "set (the secure router), first whether every node's client file and the certificates "
            "it names exist (made by deploy/zenoh/mksecrets.sh).  Exit 0 when every robot is "
            "healthy and the secrets exist; 2 with the fault in one line otherwise.  Run it before "
            "starting the bridge: a udp robot would refuse a running bridge's frames afterwards."
        ),
    )
    p.add_argument("--config", metavar="FILE", required=True, help="lab config TOML")
    p.add_argument(
        "--run-dir",
        metavar="DIR",
        help="folder holding keys/{id}.key for udp robots without key_file",
    )
    p.add_argument(
        "--time",
        type=float,
        default=1.0,
        metavar="S",
        help="seconds to look at each robot (default 1)",
    )
    a = p.parse_args(argv)
    import zenoh

    from adp_service.transport import TransportError

    zenoh.init_log_from_env_or("error")
    try:
        cfg = load_config(a.config)
        return run_check(cfg, Path(a.run_dir) if a.run_dir else None, a.time)
    except (ConfigError, TransportError, OSError) as e:
        print(f"robot-bridge check: error: {e}", file=sys.stderr, flush=True)
        return 2
