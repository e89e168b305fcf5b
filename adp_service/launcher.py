"""``adp-service`` without a sub-command: start, supervise and summarise the lab.

It starts each node as its own process (``python -m`` the node's module with
``--config`` and ``--run-dir``), in the order mirror, sim robot, bridge,
controller, so that nothing the controller says goes unrecorded; restarts a
node that crashes (with backoff, at most ``MAX_RESTARTS`` times); and when the
controller finishes the trajectory, or on SIGINT/SIGTERM/SIGHUP (a repeated
one, such as a second Ctrl-C, changes nothing: the stop and the summary go
on, exit 0), stops the nodes in
the order controller, bridge, sim, mirror (each stops its robot or flushes
its recording on SIGTERM), reads their stats files and prints the summary.

Each node holds the read end of a pipe whose write end only the launcher
holds (``runtime.watch_parent``): if the launcher dies, even by SIGKILL, every
node reads end-of-file, stops its robot, writes its stats and exits.

A node that exits with code 2 has a problem the user must fix (config,
port, endpoint); the launcher stops everything and passes its one-line
message on, with exit code 2.
"""

from __future__ import annotations

import json
import math
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

from .config import Config
from .latency import pool_summaries
from .runtime import PARENT_FD_ENV, STOP_SIGNALS, EventLog, write_json_atomic

__all__ = [
    "run_lab",
    "lab_nodes",
    "node_module",
    "LaunchError",
    "build_summary",
    "format_summary",
    "NODES_FILE",
]

MAX_RESTARTS = 3
MODULES = {
    "mirror": "adp_service.mirror",
    "sim": "sim_robot",
    "bridge": "robot_bridge",
    "controller": "adp_service.controller",
    "mocap": "adp_service.mocap",
}


NODES_FILE = "nodes.json"
"""In the run folder: each node's name, module and current pid (rewritten on every start)."""


def node_module(cfg: Config, name: str) -> str:
    """The module that runs node ``name``: a router, one of the controllers, or a node kind."""
    if name in cfg.zenoh.routers:
        return "adp_service.transport"
    if name in cfg.controller.names():
        return MODULES["controller"]
    return MODULES[name]


def _write_nodes(rd: Path, children: dict) -> None:
    nodes = {
        n: {
            "module": c.argv[2],
            "pid": c.proc.pid if c.proc is not None else None,
            "restarts": c.restarts,
        }
        for n, c in children.items()
    }
    write_json_atomic(rd / NODES_FILE, nodes)


class LaunchError(Exception):
    """The lab cannot start; one line for the user (exit code 2)."""


@dataclass
class Child:
    name: str
    argv: list
    proc: subprocess.Popen | None = None
    restarts: int = 0
    next_start: float = 0.0
    stderr_path: Path | None = None
    exited: list = field(default_factory=list)


def _endpoint_port(ep: str) -> tuple[str, int] | None:
    try:
        proto, rest = ep.split("/", 1)
        host, port = rest.rsplit(":", 1)
        return host.strip("[]"), int(port)
    except ValueError:
        return None


def _check_port_free(host: str, port: int, kind: int, what: str) -> None:
    s = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, kind)
    if kind == socket.SOCK_STREAM:
        # as a server does: a port in TIME_WAIT from the last run is free, a listening one is not
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        s.bind((host, port))
    except OSError as e:
        raise LaunchError(f"{what}: {host}:{port} is not available ({e.strerror})") from None
    except OverflowError:  # the config refuses such ports; one line here too, whatever the caller
        raise LaunchError(f"{what}: port {port} is not in 1..65535") from None
    finally:
        s.close()


def _preflight(cfg: Config, nodes: list[str]) -> None:
    for n in nodes if cfg.zenoh.mode == "peer" else ():  # clients listen on nothing
        ep = cfg.zenoh.endpoints.get(n)
        hp = _endpoint_port(ep) if ep else None
        if hp and ep.startswith(("tcp/", "tls/", "ws/")):
            _check_port_free(hp[0], hp[1], socket.SOCK_STREAM, f"zenoh endpoint of {n} ({ep})")
    if "sim" in nodes:
        for r in cfg.robots:
            if r.link.kind == "udp":
                _check_port_free(
                    r.link.host,
                    r.link.port,
                    socket.SOCK_DGRAM,
                    f"UDP link port of sim robot {r.id}",
                )


def _check_files(cfg: Config, nodes: list[str]) -> None:
    """Everything the config names on disk, checked before any node starts (one clear line each)."""
    from .config import ConfigError
    from .controller import make_reference
    from .transport import router_config, zenoh_config

    try:
        make_reference(cfg)
        for n in nodes:
            if n in cfg.zenoh.routers:
                router_config(**_router_args(cfg, n))  # secure, and every file it names there
                continue
            zenoh_config(
                cfg, n
            )  # checks a config_file and the certificates and dictionaries it names
        from robot_bridge.links.udp.keys import load_key

        for r in cfg.robots:
            if r.link.kind == "udp" and r.link.key_file is not None:
                try:
                    load_key(r.link.key_file)
                except ConfigError as e:
                    raise ConfigError(f"robot {r.id}: {e}") from None
    except ConfigError as e:
        raise LaunchError(str(e)) from None


def _make_run_dir(cfg: Config, run_dir: str | None) -> Path:
    if run_dir:
        p = Path(run_dir)
    else:
        p = Path(cfg.run_dir) / (datetime.now().strftime("%Y%m%d-%H%M%S") + f"-{os.getpid()}")
    try:
        p.mkdir(parents=True, exist_ok=True)
        (p / "keys").mkdir(exist_ok=True)
    except OSError as e:
        raise LaunchError(f"cannot create run folder {p}: {e.strerror}") from None
    return p


def _write_keys(cfg: Config, run_dir: Path) -> None:
    """A fresh per-run HMAC key for every robot whose link names no key file."""
    for r in cfg.robots:
        if r.link.kind == "udp" and r.link.key_file is None:
            path = run_dir / "keys" / f"{r.id}.key"
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "w") as f:
                f.write(secrets.token_hex(32) + "\n")


def _start(
    child: Child, log: EventLog, lifeline: int | None = None, children: dict | None = None
) -> None:
    err = open(child.stderr_path, "ab")
    env = None if lifeline is None else {**os.environ, PARENT_FD_ENV: str(lifeline)}
    child.proc = subprocess.Popen(
        child.argv,
        stdout=None,
        stderr=err,
        stdin=subprocess.DEVNULL,
        env=env,
        pass_fds=() if lifeline is None else (lifeline,),
    )
    err.close()
    log.log("start", f"started {child.name} (pid {child.proc.pid})", node_name=child.name)
    if children is not None and child.stderr_path is not None:
        _write_nodes(child.stderr_path.parent, children)


def _router_args(cfg: Config, name: str) -> dict:
    """:func:`~adp_service.transport.router_config`'s arguments for router ``name``."""
    from .transport import node_config_file

    spec = cfg.zenoh.routers[name]
    cred = node_config_file(cfg, name) if spec.connect else None
    return {
        "path": spec.file,
        "listen": list(spec.listen),
        "connect": list(spec.connect),
        "credentials": cred,
    }


def _wait_listening(args: dict, child: Child, timeout: float) -> None:
    """Until the router started as ``child`` accepts connections on its listen endpoints (its
    clients fail at once otherwise); LaunchError if it exits or is not up in ``timeout`` s."""
    from .transport import router_config

    eps = json.loads(router_config(**args).get_json("listen/endpoints"))
    if isinstance(eps, dict):
        eps = eps.get("router") or []
    ports = [hp for hp in map(_endpoint_port, eps) if hp is not None]
    end = time.time() + timeout
    while ports:
        host, port = ports[0]
        host = "127.0.0.1" if host in ("0.0.0.0", "") else ("::1" if host == "::" else host)
        try:
            socket.create_connection((host, port), timeout=0.5).close()
            ports.pop(0)
            continue
        except OSError:
            pass
        if child.proc is not None and child.proc.poll() is not None:
            line = _last_line(child.stderr_path) if child.stderr_path else ""
            raise LaunchError(f"{child.name}: {line or f'exit code {child.proc.returncode}'}")
        if time.time() > end:
            raise LaunchError(f"{child.name}: not listening on {host}:{port} in {timeout:g} s")
        time.sleep(0.1)


def _last_line(path: Path) -> str:
    try:
        lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1] if lines else ""


def _stopped_by(stats: Path) -> str:
    """Why a controller that exited 0 stopped, from its stats file (``"trajectory finished"``,
    ``"SIGINT"``, ...); a file that cannot be read counts as the former."""
    try:
        why = json.loads(stats.read_text()).get("stopped_by")
    except (OSError, ValueError, AttributeError):
        why = None
    return why if isinstance(why, str) and why else "trajectory finished"


STOP_TIMEOUT = 8.0
"""Seconds a node has, after SIGTERM, to exit before it is killed."""
STOP_TIMEOUTS = {"mirror": 45.0}
"""Nodes that may take longer: the mirror drains its queue for up to
``mirror.DRAIN_BUDGET`` (15 s, its worker joined within 5 s more) and flushes each of its two
streams (the file, and in live mode the viewer's) for up to 10 s; it stops after the control
path, so waiting for it costs the robots nothing, and a killed mirror loses the recording's
tail and footer."""


def _stop(child: Child, timeout: float | None = None) -> int | None:
    if timeout is None:
        timeout = STOP_TIMEOUTS.get(child.name, STOP_TIMEOUT)
    p = child.proc
    if p is None or p.poll() is not None:
        return None if p is None else p.returncode
    p.send_signal(signal.SIGTERM)
    try:
        return p.wait(timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        return p.wait()


def lab_nodes(cfg: Config) -> list[str]:
    """The nodes ``cfg`` runs, in start order: routers first, controllers last."""
    nodes = list(cfg.zenoh.routers)
    if cfg.mirror.mode != "off":
        nodes.append("mirror")
    if cfg.sim.enabled:
        nodes.append("sim")
    if cfg.mocap.kind != "none":
        nodes.append("mocap")
    return nodes + ["bridge", *cfg.controller.names(here=True)]


def run_lab(
    cfg: Config, config_path=None, duration=None, summary_path=None, run_dir=None, robots=None
) -> int:
    """Run the lab described by ``cfg``; returns the process exit code.

    ``robots`` (``--robots N``, already applied to ``cfg``) is passed on to every node, which
    loads the config itself."""
    nodes = lab_nodes(cfg)
    _preflight(cfg, nodes)
    _check_files(cfg, nodes)
    rd = _make_run_dir(cfg, run_dir)
    _write_keys(cfg, rd)
    log = EventLog(
        rd, "launcher", echo=False
    )  # the launcher prints its own lines; the log keeps everything
    base = [sys.executable, "-m"]
    common = (["--config", str(config_path)] if config_path else []) + ["--run-dir", str(rd)]
    if robots is not None:
        common += ["--robots", str(int(robots))]
    children = {}
    controllers = cfg.controller.names(here=True)
    for n in nodes:
        if n in cfg.zenoh.routers:
            ra = _router_args(cfg, n)
            argv = base + [node_module(cfg, n), ra["path"], "--node", n]
            argv += [f"--listen={ep}" for ep in ra["listen"]]
            argv += [f"--connect={ep}" for ep in ra["connect"]]
            if ra["credentials"]:
                argv += ["--credentials", ra["credentials"]]
            if cfg.realtime.enabled:
                argv.append("--realtime")
        else:
            argv = base + [node_module(cfg, n)] + common + ["--node", n]
        if n in controllers and duration is not None:
            argv += ["--duration", repr(float(duration))]
        children[n] = Child(n, argv, stderr_path=rd / f"{n}.stderr.log")

    stopping = {"why": None, "signals": 0}

    def on_signal(signum, frame):
        # SIGINT, SIGTERM and SIGHUP stop the lab alike; a repeated one (a second Ctrl-C) is only
        # counted: the ordered stop and the summary go on, and the exit code stays 0.
        stopping["signals"] += 1
        if stopping["why"] is None:
            stopping["why"] = signal.Signals(signum).name

    # The handler stays installed when run_lab returns: a Ctrl-C repeated after the summary (the
    # nodes, in the terminal's process group, stop on the first one and the lab winds down fast)
    # must not turn the exit code into a KeyboardInterrupt.
    for s in STOP_SIGNALS:
        signal.signal(s, on_signal)
    # The lifeline: each node holds the read end and stops when it reads end-of-file, which the
    # kernel delivers when this process dies, even by SIGKILL (runtime.watch_parent).
    lifeline, lifeline_w = os.pipe()
    try:
        return _supervise(cfg, nodes, children, rd, log, stopping, lifeline, duration, summary_path)
    finally:
        os.close(lifeline_w)
        os.close(lifeline)


def _supervise(
    cfg: Config,
    nodes: list[str],
    children: dict,
    rd: Path,
    log: EventLog,
    stopping: dict,
    lifeline: int,
    duration,
    summary_path,
) -> int:
    """Start the nodes, restart crashed ones, stop them in order, and print the summary."""
    traj = duration if duration is not None else cfg.duration()
    service = cfg.controller.mode == "service"
    print(f"adp-service: run folder {rd}", flush=True)
    what = (
        "service mode, until SIGINT/SIGTERM: missions with adp-service ctl"
        if service
        else f"trajectory {cfg.controller.trajectory} for {traj:g} s"
    )
    print(
        f"adp-service: starting {', '.join(nodes)}; law {cfg.controller.law}, {what}",
        flush=True,
    )
    controllers = cfg.controller.names(here=True)
    for n, ep in cfg.zenoh.open_endpoints().items():
        if n in nodes:
            text = (
                f"{n} listens on {ep} (zenoh.open_peer = true): anyone on that network can "
                "join and put poses and commands; the lab's default is the secure router "
                "(docs/security.md)"
            )
            print(f"adp-service: warning: {text}", file=sys.stderr, flush=True)
            log.log("open_peer", text, level="warn")
    _warn_realtime(cfg, nodes, log)
    code = 0
    fatal = None
    try:
        for n in nodes:
            _start(children[n], log, lifeline, children)
            if n in cfg.zenoh.routers:
                _wait_listening(_router_args(cfg, n), children[n], 20.0)
            time.sleep(0.3 if n != controllers[-1] else 0.0)
        # generous: startup, first pose, wind-down; a service has no end of its own
        deadline = math.inf if service else time.time() + traj + 60.0
        while stopping["why"] is None:
            time.sleep(0.05)
            now = time.time()
            ctls = [children[n].proc for n in controllers]
            if all(p is not None and p.poll() == 0 for p in ctls):
                # The controller's own word for why it stopped: a terminal's Ctrl-C reaches it and
                # this process together, and it may exit before this process's handler has run.
                why = _stopped_by(rd / f"{controllers[0]}-stats.json")
                if stopping["why"] is None:
                    stopping["why"] = why
                break
            for c in children.values():
                rc = c.proc.poll() if c.proc is not None else None
                if rc == 0 and c.name in controllers:
                    continue  # finished (the others finish when they hear it)
                if c.proc is not None and rc is not None:
                    line = _last_line(c.stderr_path)
                    if rc == 2:
                        fatal = f"{c.name}: {line or 'exit code 2'}"
                        stopping["why"] = "fatal"
                        break
                    if c.restarts >= MAX_RESTARTS:
                        fatal = f"{c.name} crashed {c.restarts + 1} times (last exit {rc}): {line}"
                        stopping["why"] = "fatal"
                        break
                    c.restarts += 1
                    backoff = 0.5 * 2 ** (c.restarts - 1)
                    log.log(
                        "crash",
                        f"{c.name} exited with {rc} ({line}); restart {c.restarts} in "
                        f"{backoff:.1f} s",
                        level="warn",
                        node_name=c.name,
                    )
                    c.proc = None
                    c.next_start = now + backoff
                elif c.proc is None and now >= c.next_start:
                    _start(c, log, lifeline, children)
            if now > deadline and stopping["why"] is None:
                stopping["why"] = "deadline"
    finally:
        for n in (*controllers, "bridge", "mocap", "sim", "mirror", *cfg.zenoh.routers):
            if n in children:
                rc = _stop(children[n])
                if rc not in (0, None, -signal.SIGTERM):
                    log.log("exit", f"{n} exited with {rc}", level="warn", node_name=n)
    log.log("stop", f"lab stopped: {stopping['why']}")
    log.close()
    if fatal:
        raise LaunchError(fatal)
    summary = build_summary(rd, cfg)
    summary["stopped_by"] = stopping["why"]
    summary["restarts"] = {n: c.restarts for n, c in children.items()}
    if stopping["signals"] > 1:
        summary["signals"] = stopping["signals"]
    write_json_atomic(rd / "summary.json", summary)
    if summary_path is not None:
        write_json_atomic(summary_path, summary)
    print(format_summary(summary), flush=True)
    return code


def _warn_realtime(cfg: Config, nodes: list[str], log: EventLog) -> None:
    """One line when the nodes will not get the real-time scheduling ``[realtime]`` asks for."""
    from .realtime import GRANT_HINT, probe

    asked = {(rt.policy, rt.priority) for rt in map(cfg.realtime.of, nodes) if rt is not None}
    refused = next((why for why in (probe(p, prio) for p, prio in sorted(asked)) if why), None)
    if refused:
        text = (
            f"real-time scheduling not allowed ({refused}): the nodes run at normal priority; "
            f"{GRANT_HINT}"
        )
        print(f"adp-service: warning: {text}", file=sys.stderr, flush=True)
        log.log("realtime", text, level="warn")


def _read(path: Path) -> dict:
    import json

    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def build_summary(rd: Path, cfg: Config) -> dict:
    """Combine the nodes' stats files into the run summary.

    With several controllers, each robot's figures come from the one that drove it last (the
    owner at the highest epoch); ``handovers`` lists every change of owner the bridge saw and
    ``stops_at_robot`` per robot counts the stops (stop commands, the bridge's watchdog) applied
    to it while it was moving, before its mission ended.
    """
    ctls = {n: _read(rd / f"{n}-stats.json") for n in cfg.controller.names()}
    ctl = ctls[cfg.controller.names()[0]]
    sim = _read(rd / "sim-stats.json")
    bridge = _read(rd / "bridge-stats.json")
    mirror = _read(rd / "mirror-stats.json")
    mocap = _read(rd / "mocap-stats.json")
    robots = {}
    handovers: list[dict] = []
    for r in cfg.robots:
        c = _last_owner(ctls, r.id)
        fence = (bridge.get("robots", {}).get(r.id, {}) if bridge else {}).get("fence") or {}
        handovers += [
            {k: h.get(k) for k in ("robot", "from", "to", "t", "gap_s")}
            for h in fence.get("handovers", [])
        ]
        end = c.get("finished_at") or math.inf
        s = sim.get("robots", {}).get(r.id, {})
        robots[r.id] = {
            "Jc": c.get("Jc"),
            "Je": c.get("Je"),
            "settle_s": c.get("settle_s"),
            "final_err": c.get("final_err"),
            "W_final": c.get("W_final"),
            "latency_ms": s.get("latency_ms") or c.get("latency_ms"),
            "controller_latency_ms": c.get("latency_ms"),
            "link": bridge.get("robots", {}).get(r.id, {}).get("link") if bridge else None,
            "owner": c.get("owner"),
            "stops_at_robot": sum(1 for st in fence.get("stops", []) if st["t"] < end)
            if fence
            else None,
        }
        if "missions" in c:  # service mode: every mission's result
            robots[r.id]["missions"] = c["missions"]
    # Counters per node and key: a message on the pose key is received by the
    # controller and by the mirror; the totals count the control path only
    # (controller, bridge, sim), the mirror's own counts are kept beside them.
    per_node: dict[str, dict] = {}
    for name, st in (
        *ctls.items(),
        ("bridge", bridge),
        ("sim", sim),
        ("mocap", mocap),
        ("mirror", mirror),
    ):
        for k, v in (st.get("counters") or st.get("keys") or {}).items():
            per_node.setdefault(name, {})[k] = {
                f: int(v.get(f, 0) or 0) for f in ("received", "rejected", "dropped")
            }
    control = [d for n, ks in per_node.items() if n != "mirror" for d in ks.values()]
    first = robots[cfg.robots[0].id]
    rec = rd / cfg.mirror.path
    fleet = _fleet_figures(robots, sim, ctl)
    return {
        **fleet,
        "run_dir": str(rd),
        "law": ctl.get("law"),
        "periods": ctl.get("robots", {})
        .get(cfg.robots[0].id, {})
        .get("periods", ["0-30s", "30-60s"]),
        "Jc": first["Jc"],
        "Je": first["Je"],
        "settle_s": first["settle_s"],
        "latency_ms": fleet["latency_ms"],
        "rejected": sum(d["rejected"] for d in control),
        "dropped": sum(d["dropped"] for d in control),
        "recording": str(rec) if rec.exists() else None,
        "keys": per_node,
        "robots": robots,
        "controllers": list(ctls),
        "handovers": sorted(handovers, key=lambda h: h["t"] or 0.0),
        "nodes": {
            **{n: bool(st) for n, st in ctls.items()},
            "bridge": bool(bridge),
            "sim": bool(sim),
            "mocap": bool(mocap),
            "mirror": bool(mirror),
        },
    }


def _fleet_figures(robots: dict, sim: dict, ctl: dict) -> dict:
    """``robots_count``, ``settled_count`` and the pooled ``latency_ms`` with
    ``p99_worst_robot`` (and ``worst_robot``): the sim's own pooled pose-to-robot figures when
    it reports them, one robot's as today, the controller's pooled ones when they are what the
    robots show, else pooled from the robots' figures (``approx``)."""
    lats = {r: v.get("latency_ms") or {} for r, v in robots.items()}
    if isinstance(sim.get("latency_ms"), dict) and sim["latency_ms"].get("n") is not None:
        pooled = dict(sim["latency_ms"])
    elif len(robots) == 1:
        pooled = dict(next(iter(lats.values())) or {})
    elif isinstance(ctl.get("latency_ms"), dict) and not any(
        (sim.get("robots") or {}).get(r, {}).get("latency_ms") for r in robots
    ):
        pooled = dict(ctl["latency_ms"])
    else:
        pooled = pool_summaries(lats.values())
    worst = max(
        (r for r in lats if lats[r].get("p99") is not None),
        key=lambda r: lats[r]["p99"],
        default=None,
    )
    pooled["p99_worst_robot"] = lats[worst]["p99"] if worst is not None else None
    pooled["worst_robot"] = worst
    return {
        "robots_count": len(robots),
        "settled_count": sum(1 for v in robots.values() if v.get("settle_s") is not None),
        "latency_ms": pooled,
    }


WORST_SHOWN = 5
"""Robots the printed summary lists: all of them up to this many, else the worst this many."""


def _worst_first(robots: dict) -> list[str]:
    """Robot ids, the worst tracking first: never settled (largest final error first), then
    the latest to settle."""

    def badness(r):
        v = robots[r]
        st, fe = v.get("settle_s"), v.get("final_err")
        return (0 if st is None else 1, -(fe if fe is not None else math.inf), -(st or 0.0))

    return sorted(robots, key=badness)


def _last_owner(ctls: dict[str, dict], robot: str) -> dict:
    """``robot``'s figures from the controller that drove it last (owner at the highest epoch),
    with ``owner`` naming it; the first controller's when none owned it."""
    best, name = None, None
    for n, st in ctls.items():
        c = st.get("robots", {}).get(robot)
        if c and c.get("role", "owner") == "owner":
            if best is None or c.get("epoch", 0) > best.get("epoch", 0):
                best, name = c, n
    if best is None:
        name = next(iter(ctls))
        best = ctls[name].get("robots", {}).get(robot, {})
    return {**best, "owner": name}


def _n(x, fmt="{:.4g}"):
    return "n/a" if x is None else fmt.format(x)


def format_summary(s: dict) -> str:
    lines = [
        f"\nrun summary ({s['run_dir']}), law {s.get('law')}, stopped by: {s.get('stopped_by')}"
    ]
    shown = list(s["robots"])
    if len(shown) > WORST_SHOWN:
        lat = s.get("latency_ms") or {}
        lines.append(
            f"  {s.get('robots_count', len(shown))} robots, {s.get('settled_count')} settled; "
            f"latency over all: p50 {_n(lat.get('p50'), '{:.3f}')} ms, p99 "
            f"{_n(lat.get('p99'), '{:.3f}')} ms, max {_n(lat.get('max'), '{:.3f}')} ms "
            f"(n={lat.get('n', 0)}); worst robot's p99 {_n(lat.get('p99_worst_robot'), '{:.3f}')}"
            f" ms ({lat.get('worst_robot')})"
        )
        shown = _worst_first(s["robots"])[:WORST_SHOWN]
        lines.append(f"  the {WORST_SHOWN} worst robots (all of them in summary.json):")
    for rid in shown:
        r = s["robots"][rid]
        per = s.get("periods") or []
        jc = r.get("Jc") or []
        je = r.get("Je") or []
        lines.append(f"  robot {rid}:")
        # service mode: the robot's figures are its last mission's (each mission's line below)
        last = f"mission {r['missions'][-1]['mission']}" if r.get("missions") else ""
        tag = f" ({last})" if last else ""
        lines.append(f"    J_c{tag}  " + "  ".join(f"{p}: {_n(v)}" for p, v in zip(per, jc)))
        lines.append(f"    J_e{tag}  " + "  ".join(f"{p}: {_n(v)}" for p, v in zip(per, je)))
        st = r.get("settle_s")
        lines.append(
            f"    settle time ({last + ', ' if last else ''}|z| < 0.05 to the end): "
            f"{'never' if st is None else f'{st:.2f} s'}"
            f"   final |z|: {_n(r.get('final_err'))}"
        )
        lat = r.get("latency_ms") or {}
        lines.append(
            f"    pose-to-command latency: p50 {_n(lat.get('p50'), '{:.3f}')} ms, p99 "
            f"{_n(lat.get('p99'), '{:.3f}')} ms, max {_n(lat.get('max'), '{:.3f}')} ms "
            f"(n={lat.get('n', 0)})"
        )
        for ms in r.get("missions") or ():
            st = ms.get("settle_s")
            lines.append(
                f"    mission {ms['mission']}: {ms['outcome']} ({ms['why']}), t {ms['t_end']:.2f} "
                f"of {ms['length']:.2f} s, J_c {_n(ms['Jc'])}, J_e {_n(ms['Je'])}, settle "
                f"{'never' if st is None else f'{st:.2f} s'}"
            )
        if r.get("stops_at_robot") is not None and len(s.get("controllers") or ()) > 1:
            lines.append(
                f"    driven last by {r.get('owner')}; stops at the robot during the mission: "
                f"{r['stops_at_robot']}"
            )
        link = r.get("link") or {}
        if link:
            lines.append(
                f"    link: sent {link.get('sent')}, acked {link.get('acked')}, lost "
                f"{link.get('lost')}, rtt p50 {_n(link.get('rtt_ms_p50'), '{:.3f}')} ms"
            )
    for h in s.get("handovers") or []:
        gap = h.get("gap_s")
        lines.append(
            f"  handover: {h['robot']} from {h['from']} to {h['to']}, gap at the robot "
            f"{'n/a' if gap is None else f'{gap * 1e3:.0f} ms'}"
        )
    lines.append("  messages per node and key (received / rejected / dropped):")
    for node, ks in s["keys"].items():
        for k, d in sorted(ks.items()):
            lines.append(
                f"    {node:<10} {k:<36} {d['received']:>7} / {d['rejected']:>5} / "
                f"{d['dropped']:>5}"
            )
    lines.append(f"  totals on the control path: rejected {s['rejected']}, dropped {s['dropped']}")
    lines.append(f"  recording: {s.get('recording') or 'none'}")
    return "\n".join(lines)
