"""What the lab benches share: free loopback ports, a sim-lab config, a lab run and its ending.

``bench/loop_latency.py`` and ``bench/loop_under_load.py`` import it as ``benchkit`` (a
script's own folder is on ``sys.path``).  Every process started here is started in its own
session and ended by :func:`end`, its whole process group.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

# free ports come from the integration tests' kit, as in fleet.py and fleet_lab.py
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.integration.labkit import free_ports  # noqa: E402

__all__ = [
    "ROBOT",
    "end",
    "fmt_or_na",
    "free_ports",
    "lab_argv",
    "run_lab",
    "start",
    "write_config",
]

NODES = ("controller", "bridge", "sim", "mirror")
ROBOT = "qbot1"


def fmt_or_na(x, fmt: str = "{:.2f}") -> str:
    """``x`` in ``fmt``, or ``n/a`` for None: a bench table's cell."""
    return "n/a" if x is None else fmt.format(x)


def write_config(
    tmp: Path,
    name: str,
    *,
    mirror: str = "record",
    law: str = "adp_fxt",
    realtime: bool | None = None,
) -> Path:
    """``{tmp}/{name}.toml``: the sim lab of one robot on fresh loopback ports.

    ``mirror`` is the mirror's mode (``live`` gets its own gRPC and web ports); ``realtime``
    None leaves ``[realtime]`` out (the defaults), else sets ``enabled``.
    """
    tcp = free_ports(len(NODES) + 2)
    (udp,) = free_ports(1, socket.SOCK_DGRAM)
    eps = ", ".join(f'{n} = "tcp/127.0.0.1:{p}"' for n, p in zip(NODES, tcp))
    mirror_table = f'mode = "{mirror}"'
    if mirror == "live":
        mirror_table += f"\ngrpc_port = {tcp[-2]}\nweb_port = {tcp[-1]}"
    rt = "" if realtime is None else f"[realtime]\nenabled = {'true' if realtime else 'false'}\n"
    cfg = tmp / f"{name}.toml"
    cfg.write_text(
        f'prefix = "bench"\nrun_dir = "{tmp}"\n[zenoh]\nendpoints = {{ {eps} }}\n'
        f'[controller]\nlaw = "{law}"\n[mirror]\n{mirror_table}\n{rt}'
        f'[[robots]]\nid = "{ROBOT}"\n'
        f'link = {{ kind = "udp", host = "127.0.0.1", port = {udp} }}\n'
    )
    return cfg


def lab_argv(cfg: Path, duration: float, run_dir: Path, summary: Path | None = None) -> list:
    """The command line of one lab run (``adp-service`` through this interpreter)."""
    argv = [sys.executable, "-m", "adp_service.cli", "--config", str(cfg)]
    argv += ["--duration", str(duration), "--run-dir", str(run_dir)]
    if summary is not None:
        argv += ["--summary-json", str(summary)]
    return argv


def start(argv: list, env: dict | None = None, **kw) -> subprocess.Popen:
    """Start a process in a session of its own (so :func:`end` ends its children too)."""
    return subprocess.Popen(argv, start_new_session=True, env=env, **kw)


def end(p: subprocess.Popen, timeout: float = 20.0) -> None:
    """SIGTERM the process group of ``p``, SIGKILL it after ``timeout`` s; nothing if gone."""
    if p.poll() is None:
        try:
            os.killpg(p.pid, signal.SIGTERM)
        except ProcessLookupError:
            return
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(5)


def run_lab(
    cfg: Path, duration: float, run_dir: Path, env: dict | None = None
) -> subprocess.CompletedProcess:
    """One lab run to its end (ended if it overruns by 120 s); exits with its output when it
    fails."""
    p = start(
        lab_argv(cfg, duration, run_dir),
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        out, _ = p.communicate(timeout=duration + 120)
    except subprocess.TimeoutExpired:
        end(p)
        raise SystemExit(f"lab run overran {duration + 120:g} s") from None
    finally:
        end(p)
    if p.returncode != 0:
        raise SystemExit(f"lab run failed ({p.returncode}):\n{out[-3000:]}")
    return subprocess.CompletedProcess(p.args, p.returncode, out, "")
