"""Opening Zenoh sessions the way every node of the lab does, and the lab's router.

``open_session(cfg, node)`` builds the Zenoh configuration from the typed
config, with multicast scouting off:

* ``peer`` mode (the default): listening on the node's own endpoint and
  connecting to every other node's (a full mesh on explicit addresses, no
  router), plus any extra ``connect`` endpoints;
* ``client`` mode (the secure lab, see ``docs/security.md``): listening on
  nothing and connecting to ``connect`` (the router), or to the other
  nodes' endpoints when ``connect`` is empty.

Zenoh's shared-memory transport is off unless ``zenoh.shared_memory`` is true, whatever the
file below says: left on, it sets a 16 MiB pool up at a node's first message over 3 KiB, an
8-11 ms stall in the middle of a fleet's first frames (``bench/zenoh_shm.py``).

A Zenoh JSON5 file named in ``zenoh.config_file`` is loaded first (TLS,
user and password); ``{node}`` in its path is replaced by the node's name,
so each node can have its own credentials
(``deploy/zenoh/secrets/{node}.json5``).  Every certificate, key and
dictionary file the Zenoh file names must exist, or :class:`ConfigError`
names the setting.

``open_router(path)`` opens the lab's router in this process from a Zenoh
JSON5 file such as ``deploy/zenoh/router.json5``, after checking that it
only accepts TLS connections with a user and password and enforces a
default-deny access-control list; ``python -m adp_service.transport FILE``
runs it until SIGINT/SIGTERM.

Always use a session as a context manager: a session left open hangs the
interpreter at exit.  Never print or log a ``zenoh.Config``: its text holds
the passwords.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from .config import Config, ConfigError

__all__ = [
    "zenoh_config",
    "open_session",
    "warn_open_peer",
    "undeclare_all",
    "node_config_file",
    "router_config",
    "open_router",
    "serve_router",
    "add_router_arguments",
    "router_overrides",
    "main",
    "TransportError",
    "SECURE_LISTEN",
    "RETRY",
]

SECURE_LISTEN = ("tls/", "quic/")
"""Endpoint protocols a secure router may listen on (both are TLS)."""

# Zenoh settings that name a file: checked before opening, since a missing
# root CA otherwise surfaces only as "Unable to connect to any of [...]".
_FILE_KEYS = (
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/connect_certificate",
    "transport/link/tls/connect_private_key",
    "transport/auth/usrpwd/dictionary_file",
)


RETRY = {"period_init_ms": 200, "period_max_ms": 1000, "period_increase_factor": 1.5}
"""How often a client retries its router, and a router the router of another host, once the
link broke (ms): a standby cut off from the bridge takes nothing until it is back."""


class TransportError(RuntimeError):
    """Zenoh could not be set up (bad endpoint, port in use, router refused the session)."""


def node_config_file(cfg: Config, node: str) -> str | None:
    """The Zenoh JSON5 file ``node`` loads: ``zenoh.config_file`` with ``{node}`` replaced, or
    None."""
    path = cfg.zenoh.config_file
    return None if path is None else path.replace("{node}", node)


def _get(zc, key: str):
    try:
        return json.loads(zc.get_json(key))
    except Exception:  # an unset optional section
        return None


def _load(path: str, what: str):
    """``zenoh.Config.from_file`` with ConfigError, and every file it names checked."""
    import zenoh

    try:
        zc = zenoh.Config.from_file(str(Path(path)))
    except Exception as e:  # zenoh raises ZError for both I/O and syntax
        raise ConfigError(f"{what} {path}: {str(e).split(' at /')[0]}") from None
    for key in _FILE_KEYS:
        name = _get(zc, key)
        if name and not Path(name).is_file():
            raise ConfigError(
                f"{what} {path}: {key} names {name}, which is not a file "
                f"(relative paths are from the working directory {Path.cwd()})"
            )
    return zc


def zenoh_config(cfg: Config, node: str):
    """The ``zenoh.Config`` for ``node`` (one of config.NODES)."""
    import zenoh

    z = cfg.zenoh
    path = node_config_file(cfg, node)
    zc = _load(path, "zenoh config_file") if path else zenoh.Config()
    listen, connect = _endpoints(cfg, node)
    zc.insert_json5("mode", json.dumps(z.mode))
    zc.insert_json5("scouting/multicast/enabled", "false")
    zc.insert_json5("listen/endpoints", json.dumps(listen))
    zc.insert_json5("connect/endpoints", json.dumps(connect))
    zc.insert_json5("transport/shared_memory/enabled", json.dumps(z.shared_memory))
    if z.mode == "client":  # back at its router soon after the router is (Zenoh's: up to 4 s)
        zc.insert_json5("connect/retry", json.dumps(RETRY))
    return zc


def _endpoints(cfg: Config, node: str) -> tuple[list[str], list[str]]:
    z = cfg.zenoh
    own = z.endpoints.get(node)
    others = [ep for n, ep in z.endpoints.items() if n != node]
    connect = list(z.connect_of.get(node, z.connect))  # a node on another host: its own router
    if z.mode == "client":
        return [], connect or others
    return ([own] if own else []), others + connect


def undeclare_all(*handles) -> None:
    """Undeclare Zenoh subscribers, publishers and tokens, best effort: the session may be closing
    already."""
    for h in handles:
        try:
            h.undeclare()
        except Exception:
            pass


def warn_open_peer(cfg: Config, node: str, out=None) -> str | None:
    """Print (to stderr) and return the warning for a node listening beyond loopback, if it does.

    Only a config with ``zenoh.open_peer = true`` gets this far with such an endpoint.
    """
    ep = cfg.zenoh.open_endpoints().get(node)
    if ep is None:
        return None
    line = (
        f"{node}: warning: zenoh listens on {ep} (open_peer = true): anyone on that network "
        "can join and put poses and commands; the lab's default is the secure router "
        "(docs/security.md)"
    )
    print(line, file=out if out is not None else sys.stderr, flush=True)
    return line


def open_session(cfg: Config, node: str):
    """Open the node's Zenoh session; TransportError with one clear line if it cannot.

    A client whose router is down, does not trust the router's certificate
    or is refused its user and password fails here at once (a peer in the
    same situation opens and stays alone: see ``docs/security.md``).
    """
    import zenoh

    warn_open_peer(cfg, node)
    try:
        return zenoh.open(zenoh_config(cfg, node))
    except zenoh.ZError as e:
        detail = str(e).split(" at /")[0].strip()  # drop the Rust source locations
        listen, connect = _endpoints(cfg, node)
        if cfg.zenoh.mode == "client":
            where = f"connect {', '.join(connect) or 'nothing'}"
            if "Unable to connect" in detail:
                detail += (
                    " (is the router up, its certificate trusted by root_ca_certificate, and this "
                    "node's user and password in its dictionary? config_file "
                    f"{node_config_file(cfg, node)})"
                )
        else:
            where = f"listen {listen[0] if listen else None}"
        raise TransportError(f"cannot open Zenoh session for {node} ({where}): {detail}") from None


# The lab's router -------------------------------------------------------------


def router_config(
    path: str | Path,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    credentials: str | Path | None = None,
):
    """Load a router's Zenoh JSON5 file and check that it is secure.

    ``listen`` and ``connect`` replace the file's endpoints when given (one file serves every
    router of a lab of several hosts); ``credentials`` names a client file (a
    ``deploy/zenoh/secrets/{name}.json5``) whose user, password and root CA the router uses on
    the links it opens to other routers.

    Mode is set to ``router`` and multicast scouting off.  Refused with
    :class:`ConfigError` (every problem listed): a listen endpoint other than
    ``tls/`` or ``quic/``; no ``transport/auth/usrpwd/dictionary_file``;
    ``access_control`` not enabled, or with ``default_permission`` other
    than ``deny`` (a deny rule on a key does not stop a put on a wildcard
    that covers it, so only an allow-list holds); a policy naming a rule or
    subject that is not defined (Zenoh accepts it silently).  What the rules
    allow is not checked: that is the test's job
    (``tests/integration/test_zenoh_security.py``).
    """
    path = str(path)
    zc = _load(path, "router config")
    if listen:
        zc.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        zc.insert_json5("connect/endpoints", json.dumps(list(connect)))
        zc.insert_json5("connect/retry", json.dumps(RETRY))  # the other host's router, soon
    if credentials is not None:
        cz = _load(str(credentials), "router credentials")
        for key in (
            "transport/auth/usrpwd/user",
            "transport/auth/usrpwd/password",
            "transport/link/tls/root_ca_certificate",
        ):
            value = _get(cz, key)
            if value:
                zc.insert_json5(key, json.dumps(value))
    problems = []
    listen = _get(zc, "listen/endpoints") or []
    if isinstance(listen, dict):  # per-mode form {router: [...], peer: [...]}
        listen = listen.get("router") or []
    if not listen:
        problems.append("listen/endpoints is empty")
    problems += [
        f"listen endpoint {ep} is not TLS (use tls/ or quic/)"
        for ep in listen
        if not str(ep).startswith(SECURE_LISTEN)
    ]
    if not _get(zc, "transport/auth/usrpwd/dictionary_file"):
        problems.append("no transport/auth/usrpwd/dictionary_file: any client could connect")
    acl = _get(zc, "access_control") or {}
    if not acl.get("enabled"):
        problems.append("access_control is not enabled")
    else:
        if acl.get("default_permission", "deny") != "deny":
            problems.append(
                'access_control/default_permission must be "deny": a deny rule does not stop '
                "a put on a wildcard key covering the denied key"
            )
        rules = {r.get("id") for r in acl.get("rules") or []}
        subjects = {s.get("id") for s in acl.get("subjects") or []}
        for i, p in enumerate(acl.get("policies") or []):
            problems += [
                f"access_control/policies[{i}] names undefined rule {r!r}"
                for r in p.get("rules") or []
                if r not in rules
            ]
            problems += [
                f"access_control/policies[{i}] names undefined subject {s!r}"
                for s in p.get("subjects") or []
                if s not in subjects
            ]
    if problems:
        raise ConfigError(f"router config {path}: " + "; ".join(problems))
    zc.insert_json5("mode", '"router"')
    zc.insert_json5("scouting/multicast/enabled", "false")
    return zc


def open_router(path: str | Path, **overrides):
    """Open the lab's router in this process from ``path`` (see :func:`router_config`).

    Returns the router's ``zenoh.Session``; close it (or use ``with``) to
    stop routing.  Raises ConfigError for an insecure or unreadable file and
    TransportError when Zenoh cannot listen (port in use, bad certificate).
    """
    return _open_router(router_config(path, **overrides), path)


def _open_router(zc, path):
    import zenoh

    try:
        return zenoh.open(zc)
    except zenoh.ZError as e:
        detail = str(e).split(" at /")[0].strip()
        raise TransportError(f"cannot open the Zenoh router from {path}: {detail}") from None


def serve_router(path: str | Path, stop, realtime: bool = False, **overrides) -> int:
    """Run the router from ``path`` until ``stop`` (a ``threading.Event``) is set; returns 0.

    ``overrides``: ``listen``, ``connect``, ``credentials`` of :func:`router_config`.
    ``realtime``: SCHED_FIFO 20 for its threads, as the other nodes of the control path (a
    router starved by other work delays every pose and command through it; a refusal is one
    warning line).  Prints one line when it listens.  Raises as :func:`open_router`.
    """
    zc = router_config(path, **overrides)
    if realtime:
        from .config import NodeRealtime
        from .realtime import apply

        applied = apply(NodeRealtime(policy="fifo", nice=0), "router")
        if applied.warning:
            print(applied.warning, file=sys.stderr, flush=True)
    listen = _get(zc, "listen/endpoints")
    with _open_router(zc, path) as router:
        print(
            f"adp-service router: {router.zid()} listening on {', '.join(map(str, listen))} "
            f"({path})",
            flush=True,
        )
        while not stop.wait(0.5):
            pass
    return 0


def add_router_arguments(p) -> None:
    """The options of ``adp-service router`` beyond its file: endpoints, credentials, name."""
    p.add_argument(
        "--listen", action="append", metavar="EP", help="listen here instead (repeatable)"
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="EP",
        help="connect to this router of another host (repeatable)",
    )
    p.add_argument(
        "--credentials",
        metavar="FILE",
        help="client JSON5 file (deploy/zenoh/secrets/NAME.json5): user, password and CA for "
        "the links this router opens",
    )
    p.add_argument("--node", metavar="NAME", help="this router's name (for process lists)")
    p.add_argument(
        "--realtime",
        action="store_true",
        help="run its threads at SCHED_FIFO 20, as the control path's nodes (docs/realtime.md)",
    )


def router_overrides(a) -> dict:
    """:func:`serve_router`'s overrides from the parsed :func:`add_router_arguments`."""
    return {
        "listen": a.listen,
        "connect": a.connect,
        "credentials": a.credentials,
        "realtime": a.realtime,
    }


def main(argv: list[str] | None = None) -> int:
    """``python -m adp_service.transport ROUTER_JSON5``: run the lab's router; exit 2 on a config
    error."""
    import argparse

    import zenoh

    from .runtime import stop_on_signals

    p = argparse.ArgumentParser(
        prog="python -m adp_service.transport",
        description=(
            "Run the lab's Zenoh router (TLS, user/password, access control) until SIGINT/SIGTERM; "
            "see docs/security.md."
        ),
    )
    p.add_argument(
        "config",
        metavar="ROUTER_JSON5",
        help="the router's Zenoh config, e.g. deploy/zenoh/router.json5",
    )
    add_router_arguments(p)
    a = p.parse_args(argv)
    zenoh.init_log_from_env_or("error")
    try:
        return serve_router(a.config, stop_on_signals(), **router_overrides(a))
    except (ConfigError, TransportError) as e:
        print(f"adp-service router: error: {e}", file=sys.stderr, flush=True)
        return 2


if __name__ == "__main__":
    sys.exit(main())
