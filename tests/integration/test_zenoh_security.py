"""Zenoh transport security, measured on the PyPI build of zenoh 1.10.2 over loopback with real TLS.

Router mode, the shipped setup: ``deploy/zenoh/router.json5`` opened in this
process (:func:`adp_service.transport.open_router`), certificates from
:mod:`.certs`, users and client files from ``deploy/zenoh/mksecrets.sh``, and
a real ``robot-bridge`` process as a client.  Sessions without a user, with a
wrong password, an unknown user, an untrusted certificate or plain TCP are
refused; peers without a valid user and password open but get no link; a
valid user that is not ``controller`` opens, as a client or a peer, but none
of its commands, on any key, reaches the bridge's subscriber or its UDP link;
the controller's do.

Peer mode (no router), recorded as observed, see docs/security.md: TLS and
user/password are enforced on each link, but a refused peer still opens; an
access-control list keyed on user names only knows the user of a peer that
opened the link to it, while certificate common names (mutual TLS) work both
ways.  And a router with a default-allow list and a deny rule on the command
key lets a put on a wildcard key through: why the shipped list is default-deny.
"""

from __future__ import annotations

import contextlib
import json
import re
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

from adp_service.config import ConfigError, load_config
from adp_service.messages import (
    Event,
    LinkStats,
    MessageRejected,
    decode,
    encode,
)
from adp_service.transport import (
    TransportError,
    open_router,
    open_session,
    router_config,
    zenoh_config,
)
from robot_bridge.links.udp.codec import LinkError, decode_command

from .. import samples
from .certs import make_ca, make_cert, make_server_certs
from .labkit import free_ports, run_module, wait_for, write_config

REPO = Path(__file__).resolve().parents[2]
ROUTER_JSON5 = REPO / "deploy" / "zenoh" / "router.json5"
MKSECRETS = REPO / "deploy" / "zenoh" / "mksecrets.sh"
ROBOT = "qbot1"
CMD_KEY = f"adp/robots/{ROBOT}/wheels/cmd"
CTL_TAG, ATTACK_TAG = (
    2222.0,
    1111.0,
)  # pose_time of the controller's / the intruders' commands: the bridge copies it into its frames
LINK_KEY = bytes(range(32))


def command(tag: float) -> bytes:
    return encode(
        samples.command(time.time(), ROBOT, w_left=1.0, w_right=1.0, v=0.035, pose_time=tag)
    )


def zconf(mode: str, listen=(), connect=(), tls=None, usrpwd=None, acl=None) -> zenoh.Config:
    d = {
        "mode": mode,
        "scouting": {"multicast": {"enabled": False}},
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        "transport": {},
    }
    if tls:
        d["transport"]["link"] = {"tls": tls}
    if usrpwd:
        d["transport"]["auth"] = {"usrpwd": usrpwd}
    if acl:
        d["access_control"] = acl
    return zenoh.Config.from_json5(json.dumps(d))


def edited(text: str, old: str, new: str) -> str:
    assert old in text, f"{old!r} is no longer in {ROUTER_JSON5.name}: update this test"
    return text.replace(old, new)


# The shipped setup: certificates, users, the router -----------------------------


@pytest.fixture(scope="module")
def secrets(tmp_path_factory) -> Path:
    """A secrets folder as deploy/zenoh/mksecrets.sh makes it, with the certificates from
    certs.py."""
    d = tmp_path_factory.mktemp("secrets")
    make_server_certs(d)
    r = subprocess.run(
        ["bash", str(MKSECRETS), "-d", str(d)], capture_output=True, text=True, timeout=30
    )
    assert r.returncode == 0, r.stderr
    assert "server.pem" not in r.stdout and "ca.pem" not in r.stdout  # kept, not re-made
    return d


def passwords(secrets: Path) -> dict[str, str]:
    return dict(line.split(":", 1) for line in (secrets / "users.txt").read_text().split())


def shipped_router(secrets: Path, port: int, out: Path, edits=()) -> Path:
    """deploy/zenoh/router.json5, after ``edits`` (old, new), with its files in ``secrets``, on
    loopback ``port``."""
    text = ROUTER_JSON5.read_text()
    for old, new in edits:
        text = edited(text, old, new)
    text = edited(text, "deploy/zenoh/secrets", str(secrets))
    text = edited(text, "/0.0.0.0:7446", f"/127.0.0.1:{port}")
    out.write_text(text)
    return out


@pytest.fixture(scope="module")
def router(secrets, tmp_path_factory):
    """The shipped router, in this process; yields the endpoint clients connect to."""
    (port,) = free_ports(1, socket.SOCK_STREAM)
    path = shipped_router(secrets, port, tmp_path_factory.mktemp("router") / "router.json5")
    with open_router(path):
        yield f"tls/localhost:{port}"


def write_lab(
    tmp: Path, secrets: Path, router_ep: str, udp_port: int, config_file: str | None = None
) -> Path:
    """A lab TOML whose nodes are clients of the router, each with secrets/{node}.json5."""
    key = tmp / "qbot1.key"
    key.write_text(LINK_KEY.hex())
    zenoh_table = {
        "mode": "client",
        "connect": [router_ep],
        "config_file": str(config_file or secrets / "{node}.json5"),
    }
    return write_config(
        tmp,
        prefix="adp",
        law=None,
        mirror="off",
        zenoh=zenoh_table,
        bridge={"cmd_timeout": 0.5, "keepalive_hz": 20.0, "stats_rate_hz": 5.0},
        sim="enabled = false",
        link=f'{{ kind = "udp", host = "127.0.0.1", port = {udp_port}, key_file = "{key}" }}',
    )


# Router mode: the shipped setup -------------------------------------------------


def test_mksecrets_keeps_what_exists_and_files_are_private(secrets):
    before = (secrets / "users.txt").read_text()
    (secrets / "sim.json5").unlink()
    r = subprocess.run(
        ["bash", str(MKSECRETS), "-d", str(secrets), "-u", "viewer"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == [
        f"made {secrets}/sim.json5",
        f"added user viewer to {secrets}/users.txt",
        f"made {secrets}/viewer.json5",
    ]
    pw = passwords(secrets)
    assert (secrets / "users.txt").read_text().startswith(before)  # existing passwords untouched
    assert sorted(pw) == ["bridge", "controller", "ctl", "mirror", "mocap", "sim", "viewer"]
    assert all(re.fullmatch(r"[0-9a-f]{48}", p) for p in pw.values())
    sim = zenoh.Config.from_file(str(secrets / "sim.json5"))
    assert (
        json.loads(sim.get_json("transport/auth/usrpwd/password")) == pw["sim"]
    )  # re-made with the same password
    assert json.loads(sim.get_json("transport/link/tls/root_ca_certificate")) == str(
        secrets / "ca.pem"
    )
    assert oct(secrets.stat().st_mode & 0o777) == "0o700"
    assert {oct(p.stat().st_mode & 0o777) for p in secrets.glob("*.json5")} | {
        oct((secrets / "users.txt").stat().st_mode & 0o777)
    } == {"0o600"}


@pytest.mark.parametrize(
    "case", ["no user", "wrong password", "unknown user", "untrusted certificate", "plain tcp"]
)
def test_router_refuses_the_session(secrets, router, case):
    ca = {"root_ca_certificate": str(secrets / "ca.pem")}
    good = {"user": "controller", "password": passwords(secrets)["controller"]}
    tls, usrpwd, ep = {
        "no user": (ca, None, router),
        "wrong password": (ca, {**good, "password": "guess"}, router),
        "unknown user": (ca, {"user": "eve", "password": "guess"}, router),
        "untrusted certificate": (
            None,
            good,
            router,
        ),  # the right password, but the router's CA is not trusted
        "plain tcp": (None, good, router.replace("tls/localhost", "tcp/127.0.0.1")),
    }[case]
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(zconf("client", connect=[ep], tls=tls, usrpwd=usrpwd)).close()


def test_open_session_says_why_a_client_was_refused(secrets, router, tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "controller.json5").write_text(
        (secrets / "controller.json5")
        .read_text()
        .replace(passwords(secrets)["controller"], "guess")
    )
    cfg = load_config(
        write_lab(tmp_path, secrets, router, 9, config_file=str(bad / "{node}.json5"))
    )
    with pytest.raises(TransportError) as e:
        open_session(cfg, "controller")
    assert str(e.value).startswith(
        f"cannot open Zenoh session for controller (connect {router}): Unable to connect"
    )
    assert "user and password" in str(e.value) and "guess" not in str(e.value)


def test_only_the_controllers_session_gets_a_command_to_the_bridge(
    secrets, router, tmp_path, nodes
):
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.setblocking(False)
    config = write_lab(tmp_path, secrets, router, udp.getsockname()[1])
    cfg = load_config(config)
    pw = passwords(secrets)
    seen = []  # (key, payload) as a valid non-controller user subscribed to adp/** sees them
    wildcards = [
        f"adp/robots/{ROBOT}/wheels/*",
        "adp/robots/*/wheels/cmd",
        f"adp/robots/{ROBOT}/**",
        "adp/**",
        "**",
    ]
    with contextlib.ExitStack() as stack:
        stack.callback(udp.close)
        watch = stack.enter_context(open_session(cfg, "mirror"))
        watch.declare_subscriber(
            "adp/**", lambda s: seen.append((str(s.key_expr), s.payload.to_bytes()))
        )
        bridge = nodes.start("bridge", config)

        def started():
            assert bridge.poll() is None, nodes.output("bridge")
            return any(
                k == "adp/events/bridge" and decode(p).kind == "start" for k, p in list(seen)
            )

        # published after its subscribers are declared
        wait_for(started, 15.0, "the bridge's start event", step=0.02)

        # Intruders. Clients without a valid user and password cannot open
        # (test_router_refuses_the_session); peers can (they retry), with no link at all: one with
        # no user, one with the controller's name.
        ca = {"root_ca_certificate": str(secrets / "ca.pem")}

        def peer(usrpwd=None):
            return stack.enter_context(
                zenoh.open(zconf("peer", connect=[router], tls=ca, usrpwd=usrpwd))
            )

        anon = peer()
        lost = peer({"user": "controller", "password": "guess"})
        for s in (anon, lost):
            assert list(s.info.routers_zid()) == [] and list(s.info.peers_zid()) == []
        # A valid user that is not the controller: as a client (through transport.py, mocap.json5)
        # and as a peer.
        mocap = stack.enter_context(open_session(cfg, "mocap"))
        mocap_peer = peer({"user": "mocap", "password": pw["mocap"]})
        wait_for(
            lambda: list(mocap_peer.info.routers_zid()),
            5.0,
            "the mocap peer's link to the router",
            step=0.02,
        )
        intruders = [
            (s, s.declare_publisher(CMD_KEY, priority=zenoh.Priority.REAL_TIME, express=True))
            for s in (anon, lost, mocap, mocap_peer)
        ]

        def intrude(rounds: int = 10):
            for _ in range(rounds):
                for s, pub in intruders:
                    for key in [CMD_KEY, *wildcards]:
                        s.put(key, command(ATTACK_TAG))
                    s.delete(
                        CMD_KEY
                    )  # would reach the bridge as an empty sample, counted as rejected
                    pub.put(command(ATTACK_TAG))
                time.sleep(0.03)

        intrude()
        mocap.put(
            f"adp/robots/{ROBOT}/pose", b"not a pose"
        )  # everyone may put poses: the watcher sees it
        ctl = stack.enter_context(open_session(cfg, "controller"))
        pub = ctl.declare_publisher(
            CMD_KEY,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
            congestion_control=zenoh.CongestionControl.DROP,
        )
        frames = []

        def drain() -> bool:
            while True:
                try:
                    frames.append(decode_command(udp.recv(2048), LINK_KEY, ROBOT))
                except BlockingIOError:
                    return any(f.pose_time == CTL_TAG for f in frames)
                except LinkError as e:
                    raise AssertionError(f"the bridge sent a bad frame: {e}") from None

        def controller_reached() -> bool:
            pub.put(command(CTL_TAG))
            return drain()

        wait_for(
            controller_reached, 5.0, "the controller's command on the robot's UDP link", step=0.02
        )
        intrude()  # again, now that the path to the bridge demonstrably works
        time.sleep(0.3)  # anything still in flight
        drain()
        bridge.send_signal(signal.SIGTERM)
        assert bridge.wait(10) == 0

    # the robot's link carried the controller's commands and stop/keepalive frames, never an
    # intruder's
    assert {f.pose_time for f in frames} <= {0.0, CTL_TAG}
    assert any(f.pose_time == CTL_TAG and f.w_left > 0 for f in frames)
    stats = json.loads((tmp_path / "run" / "bridge-stats.json").read_text())
    c = stats["counters"][CMD_KEY]
    assert c["received"] >= 1 and c["rejected"] == 0, (
        c
    )  # no intruder's put or delete arrived, not even to be rejected

    def tag(payload):
        try:
            return decode(payload).pose_time
        except (MessageRejected, AttributeError):
            return None

    assert {k for k, p in seen if tag(p) == ATTACK_TAG} == set()
    assert {k for k, p in seen if tag(p) == CTL_TAG} == {CMD_KEY}
    assert (f"adp/robots/{ROBOT}/pose", b"not a pose") in seen
    assert any(
        k == f"adp/robots/{ROBOT}/link" and isinstance(decode(p), LinkStats) for k, p in seen
    )
    assert any(k == "adp/events/bridge" and isinstance(decode(p), Event) for k, p in seen)


USERS = ("controller", "bridge", "sim", "mirror", "mocap")
# What each user may put, from the lab's roles (docs/security.md), not read from router.json5:
# poses from the motion capture and the sim standing in for it, the control keys and the state
# queryable from the controller, link stats from the bridge, and each node's own events and token.
MAY_PUT = {
    "pose": {"mocap", "sim"},
    "wheels/cmd": {"controller"},
    "reference": {"controller"},
    "state": {"controller"},
    "link": {"bridge"},
    **{f"events/{u}": {u} for u in USERS},
}


def test_access_list_lets_each_user_put_only_its_own_keys(secrets, router):
    """Poses, commands, state replies and liveliness tokens from the wrong users never pass."""
    pw = passwords(secrets)
    ca = {"root_ca_certificate": str(secrets / "ca.pem")}
    seen, tokens = [], []
    state_key = f"adp/robots/{ROBOT}/state"

    def client(user):
        return zenoh.open(
            zconf("client", connect=[router], tls=ca, usrpwd={"user": user, "password": pw[user]})
        )

    with contextlib.ExitStack() as st:
        ses = {u: st.enter_context(client(u)) for u in USERS}
        watch = st.enter_context(client("mirror"))
        watch.declare_subscriber(
            "adp/**", lambda s: seen.append((str(s.key_expr), s.payload.to_bytes().decode()))
        )
        watch.liveliness().declare_subscriber(
            "adp/alive/**", lambda s: tokens.append(str(s.key_expr))
        )
        # every user answers the state queryable, as the controller does
        for u, s in ses.items():
            s.declare_queryable(
                state_key, lambda q, u=u: (q.reply(state_key, u.encode()), q.drop())
            )
        time.sleep(0.5)
        for u, s in ses.items():
            for leaf in ("pose", "wheels/cmd", "reference", "state", "link"):
                s.put(f"adp/robots/{ROBOT}/{leaf}", u)
            for v in USERS:
                s.put(f"adp/events/{v}", u)
        replies = []
        for _ in range(5):
            replies += [
                r.ok.payload.to_bytes().decode()
                for r in watch.get(state_key, timeout=2.0)
                if r.ok is not None
            ]
        # tokens: first every user declares every node's name but its own, then its own
        wrong = [
            ses[u].liveliness().declare_token(f"adp/alive/{v}")
            for u in USERS
            for v in USERS
            if v != u
        ]
        time.sleep(0.5)
        forged = list(tokens) + [
            str(r.ok.key_expr)
            for r in watch.liveliness().get("adp/alive/**", timeout=2.0)
            if r.ok is not None
        ]
        own = [ses[u].liveliness().declare_token(f"adp/alive/{u}") for u in USERS]
        wait_for(lambda: len(set(tokens)) >= len(USERS), 5.0, "the nodes' own tokens")
        time.sleep(0.3)
        for t in wrong + own:
            t.undeclare()
    got: dict[str, set] = {}
    for key, user in seen:
        leaf = key.removeprefix(f"adp/robots/{ROBOT}/").removeprefix("adp/")
        got.setdefault(leaf, set()).add(user)
    assert got == MAY_PUT
    assert len(replies) == 5 and set(replies) == {"controller"}
    assert forged == []
    assert sorted(set(tokens)) == sorted(f"adp/alive/{u}" for u in USERS)


def test_only_ctl_may_send_mission_requests_and_only_the_controller_serves_them(secrets, router):
    """Every user serves the mission queryable and (from a second session) sends a request on
    it: only the request of ``ctl`` gets through the router, to the controller alone; every user
    may still query the state."""
    pw = passwords(secrets)
    ca = {"root_ca_certificate": str(secrets / "ca.pem")}
    key, state_key = f"adp/robots/{ROBOT}/mission", f"adp/robots/{ROBOT}/state"
    users = (*USERS, "ctl")
    served: dict[str, list[str]] = {u: [] for u in users}

    def client(user):
        return zenoh.open(
            zconf("client", connect=[router], tls=ca, usrpwd={"user": user, "password": pw[user]})
        )

    def serve(u):
        def on_query(q):
            with q:
                served[u].append(q.payload.to_bytes().decode() if q.payload else "")
                q.reply(q.key_expr, u.encode())

        return on_query

    with contextlib.ExitStack() as st:
        # a session's own queryable would answer its query inside the session, without the
        # router: each user serves from one session and asks from another
        servers = {u: st.enter_context(client(u)) for u in users}
        askers = {u: st.enter_context(client(u)) for u in users}
        for u, s in servers.items():
            s.declare_queryable(key, serve(u))
            s.declare_queryable(
                state_key, lambda q, u=u: (q.reply(state_key, u.encode()), q.drop())
            )
        time.sleep(0.5)
        answers = {
            u: sorted(
                r.ok.payload.to_bytes().decode()
                for r in s.get(key, payload=u.encode(), timeout=2.0)
                if r.ok is not None
            )
            for u, s in askers.items()
        }
        states = {
            u: [r.ok.payload.to_bytes().decode() for r in s.get(state_key, timeout=2.0) if r.ok]
            for u, s in askers.items()
        }
    assert answers == {u: (["controller"] if u == "ctl" else []) for u in users}, answers
    assert served == {u: (["ctl"] if u == "controller" else []) for u in users}, served
    assert states == {u: ["controller"] for u in users}, states


def test_ctl_reaches_the_service_through_the_router_with_its_own_user_only(
    secrets, router, tmp_path, nodes
):
    """The controller in service mode and ``adp-service ctl`` as clients of the shipped router:
    ctl (secrets/ctl.json5) gets its answers; the same command with the mirror's credentials
    gets none (exit 2)."""

    def lab(name, config_file):
        return write_config(
            tmp_path,
            prefix="adp",
            mirror="off",
            zenoh={"mode": "client", "connect": [router], "config_file": config_file},
            controller='mode = "service"\nrate_check = false',
            sim="enabled = false",
            link="",
            name=name,
        )

    cfg = lab("lab.toml", str(secrets / "{node}.json5"))
    as_mirror = lab("as-mirror.toml", str(secrets / "mirror.json5"))
    nodes.start("controller", cfg)
    r = run_module(
        "adp_service.cli",
        "ctl",
        "status",
        "--json",
        "--config",
        str(cfg),
        "--timeout",
        "20",
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["robots"][ROBOT]["state"] == "idle"
    r = run_module(
        "adp_service.cli",
        "ctl",
        "follow",
        ROBOT,
        "--trajectory",
        "figure-eight",
        "--config",
        str(cfg),
        timeout=60,
    )
    assert r.returncode == 1 and "no_pose" in r.stderr, r.stderr  # no pose source in this lab
    r = run_module("adp_service.cli", "ctl", "stop", ROBOT, "--config", str(as_mirror), timeout=60)
    assert r.returncode == 2 and "no reply" in r.stderr, r.stderr
    assert r.stderr.count("\n") == 1, r.stderr


def test_router_entry_point_runs_until_sigterm(secrets, tmp_path, nodes):
    (port,) = free_ports(1, socket.SOCK_STREAM)
    path = shipped_router(secrets, port, tmp_path / "router.json5")
    nodes.spawn("router", "adp_service.transport", str(path), split=True)
    out = nodes.wait_output("router", "\n", timeout=30, stream="stdout")
    line = out.splitlines(keepends=True)[0]
    assert re.fullmatch(
        rf"adp-service router: [0-9a-f]+ listening on tls/127\.0\.0\.1:{port} "
        rf"\({re.escape(str(path))}\)\n",
        line,
    ), line
    ca = {"root_ca_certificate": str(secrets / "ca.pem")}
    zenoh.open(
        zconf(
            "client",
            connect=[f"tls/localhost:{port}"],
            tls=ca,
            usrpwd={"user": "controller", "password": passwords(secrets)["controller"]},
        )
    ).close()
    assert nodes.stop("router") == 0, nodes.output("router")
    bad = shipped_router(
        secrets,
        port,
        tmp_path / "bad.json5",
        edits=[('default_permission: "deny"', 'default_permission: "allow"')],
    )
    r = run_module("adp_service.transport", str(bad))
    assert (
        r.returncode == 2
        and r.stderr.startswith("adp-service router: error: router config ")
        and r.stderr.count("\n") == 1
    )


@pytest.mark.parametrize(
    "edit,problem",
    [
        (("tls/0.0.0.0", "tcp/0.0.0.0"), "is not TLS"),
        (
            ('dictionary_file: "deploy/zenoh/secrets/users.txt"', 'user: "x", password: "y"'),
            "no transport/auth/usrpwd/dictionary_file",
        ),
        (("enabled: true", "enabled: false"), "access_control is not enabled"),
        (
            ('default_permission: "deny"', 'default_permission: "allow"'),
            'default_permission must be "deny"',
        ),
        (('rules: ["put_pose"]', 'rules: ["put_pos"]'), "names undefined rule 'put_pos'"),
        (('subjects: ["pose_sources"]', 'subjects: ["poses"]'), "names undefined subject 'poses'"),
    ],
)
def test_router_config_refuses_an_insecure_file(secrets, tmp_path, edit, problem):
    path = shipped_router(secrets, 7446, tmp_path / "router.json5", edits=[edit])
    with pytest.raises(ConfigError, match=re.escape(problem)):
        router_config(path)


def test_zenoh_config_names_each_nodes_file_and_checks_the_files_it_names(secrets, tmp_path):
    cfg = load_config(write_lab(tmp_path, secrets, "tls/localhost:7446", 9))
    for node in ("controller", "bridge"):
        zc = zenoh_config(cfg, node)
        assert json.loads(zc.get_json("transport/auth/usrpwd/user")) == node
        assert json.loads(zc.get_json("mode")) == "client"
        assert json.loads(zc.get_json("listen/endpoints")) == []
        assert json.loads(zc.get_json("connect/endpoints")) == ["tls/localhost:7446"]
    (tmp_path / "nofile").mkdir()
    (tmp_path / "nofile" / "bridge.json5").write_text(
        '{transport: {link: {tls: {root_ca_certificate: "no/ca.pem"}}}}'
    )
    cfg = load_config(
        write_lab(
            tmp_path,
            secrets,
            "tls/localhost:7446",
            9,
            config_file=str(tmp_path / "nofile" / "{node}.json5"),
        )
    )
    with pytest.raises(
        ConfigError,
        match=r"transport/link/tls/root_ca_certificate names no/ca\.pem, which is not a file",
    ):
        zenoh_config(cfg, "bridge")


# Peer mode and a default-allow list: what the build does, recorded ---------------


def peer_tls(secrets: Path, cert: str = "server") -> dict:
    return {
        "listen_certificate": str(secrets / f"{cert}.pem"),
        "listen_private_key": str(secrets / f"{cert}.key"),
        "root_ca_certificate": str(secrets / "ca.pem"),
    }


def peer_auth(secrets: Path, user: str | None, password: str | None = None) -> dict:
    d = {"dictionary_file": str(secrets / "users.txt")}
    if user:
        d.update(user=user, password=password or passwords(secrets)[user])
    return d


def allow_list(subject: dict) -> dict:
    """The shipped list's shape, for a peer: observe and poses for everyone, commands for
    ``subject`` only."""
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {
                "id": "observe",
                "permission": "allow",
                "messages": ["declare_subscriber"],
                "key_exprs": ["adp/**"],
            },
            {
                "id": "poses",
                "permission": "allow",
                "messages": ["put"],
                "key_exprs": ["adp/robots/*/pose"],
            },
            {
                "id": "cmd",
                "permission": "allow",
                "messages": ["put"],
                "key_exprs": ["adp/robots/*/wheels/cmd"],
            },
        ],
        "subjects": [{"id": "everyone"}, {"id": "controller", **subject}],
        "policies": [
            {"rules": ["observe", "poses"], "subjects": ["everyone"]},
            {"rules": ["cmd"], "subjects": ["controller"]},
        ],
    }


def delivered(receiver, senders: dict, linked: int, expect: set[str]) -> set[str]:
    """Which of ``senders`` (name -> session) get a command to ``receiver``'s subscriber on CMD_KEY.

    Each sender puts every 50 ms until ``expect`` arrived and at least 0.6 s passed (5 s at most).
    """
    got = set()
    receiver.declare_subscriber(CMD_KEY, lambda s: got.add(s.payload.to_bytes().decode()))
    wait_for(
        lambda: len(list(receiver.info.peers_zid())) >= linked,
        5.0,
        f"{linked} peer link(s)",
        step=0.02,
    )
    now = time.monotonic()
    quiet, deadline = now + 0.6, now + 5.0
    while time.monotonic() < deadline and not (got >= expect and time.monotonic() >= quiet):
        for name, s in senders.items():
            s.put(CMD_KEY, name.encode())
        time.sleep(0.05)
    return set(got)


def deliveries_both_ways(security, acl: dict, expect: tuple[set[str], set[str]]):
    """The bridge (with ``acl``) and the senders ``controller`` and ``mocap``, each peer with
    ``security(name)`` (zconf's ``tls``/``usrpwd`` keywords), linked the two ways a link can open:
    the senders connect to the listening bridge, then the bridge connects to the listening senders.
    Which senders' commands reached the bridge, each way (:func:`delivered`, ``expect`` each)."""
    p1, p2, p3 = free_ports(3, socket.SOCK_STREAM)
    senders_of = ("controller", "mocap")
    with contextlib.ExitStack() as st:
        bridge = st.enter_context(
            zenoh.open(zconf("peer", listen=[f"tls/localhost:{p1}"], acl=acl, **security("bridge")))
        )
        senders = {
            n: st.enter_context(
                zenoh.open(zconf("peer", connect=[f"tls/localhost:{p1}"], **security(n)))
            )
            for n in senders_of
        }
        connecting = delivered(bridge, senders, 2, expect[0])
    with contextlib.ExitStack() as st:
        senders = {
            n: st.enter_context(
                zenoh.open(zconf("peer", listen=[f"tls/localhost:{p}"], **security(n)))
            )
            for n, p in zip(senders_of, (p2, p3))
        }
        bridge = st.enter_context(
            zenoh.open(
                zconf(
                    "peer",
                    connect=[f"tls/localhost:{p2}", f"tls/localhost:{p3}"],
                    acl=acl,
                    **security("bridge"),
                )
            )
        )
        listening = delivered(bridge, senders, 2, expect[1])
    return connecting, listening


def test_peer_mode_enforces_tls_and_password_but_a_refused_peer_still_opens(secrets):
    (port,) = free_ports(1, socket.SOCK_STREAM)
    ep = f"tls/localhost:{port}"
    with contextlib.ExitStack() as st:
        bridge = st.enter_context(
            zenoh.open(
                zconf(
                    "peer", listen=[ep], tls=peer_tls(secrets), usrpwd=peer_auth(secrets, "bridge")
                )
            )
        )
        ok = st.enter_context(
            zenoh.open(
                zconf(
                    "peer", connect=[ep], tls=peer_tls(secrets), usrpwd=peer_auth(secrets, "mocap")
                )
            )
        )
        # zenoh.open succeeds for all of these (a peer keeps retrying; a client would raise): they
        # just have no link
        wrong = st.enter_context(
            zenoh.open(
                zconf(
                    "peer",
                    connect=[ep],
                    tls=peer_tls(secrets),
                    usrpwd=peer_auth(secrets, "controller", "guess"),
                )
            )
        )
        nouser = st.enter_context(zenoh.open(zconf("peer", connect=[ep], tls=peer_tls(secrets))))
        tcp = st.enter_context(
            zenoh.open(
                zconf(
                    "peer",
                    connect=[ep.replace("tls/localhost", "tcp/127.0.0.1")],
                    usrpwd=peer_auth(secrets, "mocap"),
                )
            )
        )
        assert delivered(
            bridge, {"ok": ok, "wrong": wrong, "nouser": nouser, "tcp": tcp}, 1, {"ok"}
        ) == {"ok"}
        assert [len(list(s.info.peers_zid())) for s in (ok, wrong, nouser, tcp)] == [1, 0, 0, 0]


def test_peer_mode_acl_by_user_name_only_knows_peers_that_opened_the_link(secrets):
    # usrpwd authenticates the side that opens a link to the side that listens, never the reverse
    # (measured: a listener with a user and password but no dictionary refuses everyone). So a
    # peer's access-control list sees the user name of a peer that connected to it, and no user name
    # for a peer it connected to: the bridge then drops the real controller's commands. In the lab's
    # full mesh both sides connect and either link may win, so a user-name list in peers is
    # unreliable.
    acl = allow_list({"usernames": ["controller"]})
    tls = peer_tls(secrets)
    connecting, listening = deliveries_both_ways(
        lambda n: dict(tls=tls, usrpwd=peer_auth(secrets, n)), acl, ({"controller"}, set())
    )
    assert connecting == {"controller"}  # the controller and mocap opened the links to the bridge
    assert listening == set()  # the bridge opened them: the controller's user name is unknown here


def test_peer_mode_acl_by_certificate_name_works_both_ways(secrets, tmp_path):
    # With mutual TLS each side of a link shows its certificate, whoever opened it, so a peer's
    # list keyed on cert_common_names holds in a full mesh. It needs one certificate per node.
    ca = make_ca(tmp_path)
    for n in ("controller", "mocap", "bridge"):
        make_cert(tmp_path, n, ca)

    def mtls(n):
        return {
            **peer_tls(tmp_path, n),
            "enable_mtls": True,
            "connect_certificate": str(tmp_path / f"{n}.pem"),
            "connect_private_key": str(tmp_path / f"{n}.key"),
        }

    acl = allow_list({"cert_common_names": ["controller"]})
    got = deliveries_both_ways(lambda n: dict(tls=mtls(n)), acl, ({"controller"}, {"controller"}))
    assert got == ({"controller"}, {"controller"})


def test_default_allow_list_with_a_deny_rule_lets_a_wildcard_put_through(secrets, tmp_path):
    # A rule matches a message only if the rule's key expression includes the message's key. A put
    # on adp/robots/qbot1/wheels/* is not included in the denied adp/robots/*/wheels/cmd, so a
    # default "allow" passes it, and Zenoh delivers it to the bridge's subscriber on the exact key.
    # Hence the shipped router is an allow-list (default "deny"), and router_config refuses "allow".
    (port,) = free_ports(1, socket.SOCK_STREAM)
    path = shipped_router(
        secrets,
        port,
        tmp_path / "router.json5",
        edits=[('default_permission: "deny"', 'default_permission: "allow"')],
    )
    with pytest.raises(ConfigError, match="default_permission"):
        router_config(path)
    acl = {
        "enabled": True,
        "default_permission": "allow",
        "rules": [
            {
                "id": "no_cmd",
                "permission": "deny",
                "flows": ["ingress"],
                "messages": ["put", "delete"],
                "key_exprs": ["adp/robots/*/wheels/cmd"],
            }
        ],
        "subjects": [{"id": "not_controller", "usernames": ["mocap"]}],
        "policies": [{"rules": ["no_cmd"], "subjects": ["not_controller"]}],
    }
    ep = f"tls/localhost:{port}"
    ca = {"root_ca_certificate": str(secrets / "ca.pem")}
    pw = passwords(secrets)
    with contextlib.ExitStack() as st:
        st.enter_context(
            zenoh.open(
                zconf(
                    "router",
                    listen=[ep],
                    tls=peer_tls(secrets),
                    usrpwd=peer_auth(secrets, None),
                    acl=acl,
                )
            )
        )
        bridge, mocap = (
            st.enter_context(
                zenoh.open(
                    zconf("client", connect=[ep], tls=ca, usrpwd={"user": u, "password": pw[u]})
                )
            )
            for u in ("bridge", "mocap")
        )
        got = []
        bridge.declare_subscriber(
            CMD_KEY, lambda s: got.append((str(s.key_expr), s.payload.to_bytes()))
        )
        time.sleep(0.3)
        for key in (CMD_KEY, f"adp/robots/{ROBOT}/wheels/*", "adp/**"):
            mocap.put(key, key.encode())
        wait_for(lambda: len(got) >= 2, 3.0, "the wildcard puts", step=0.02)
        time.sleep(0.2)
        assert sorted(got) == [
            ("adp/**", b"adp/**"),
            (f"adp/robots/{ROBOT}/wheels/*", f"adp/robots/{ROBOT}/wheels/*".encode()),
        ]
