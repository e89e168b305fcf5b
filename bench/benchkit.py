"""What the benches share: a command line (description and ``--json``), the JSON it writes,
robot counts and targets as they are printed; for the lab benches free loopback
ports, a sim-lab config, a lab run and its ending.

The scripts of ``bench/`` import it as ``benchkit`` (a script's own folder is on
``sys.path``).  Every process started here is started in its own session and ended by
:func:`end`, its whole process group.
"""

from __future__ import annotations

import argparse
import json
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
    "counts",
    "end",
    "fmt_or_na",
    "free_ports",
    "lab_argv",
    "parser",
    "print_targets",
    "ratio",
    "run_in_tree",
    "run_lab",
    "start",
    "write_config",
    "write_json",
]

NODES = ("controller", "bridge", "sim", "mirror")
ROBOT = "qbot1"


def parser(doc: str | None, json_help: str = "write the rows as JSON") -> argparse.ArgumentParser:
    """A bench's command line: the first paragraph of ``doc`` (its module docstring) as the
    description, and ``--json PATH`` (what goes there: ``json_help``; see :func:`write_json`)."""
    ap = argparse.ArgumentParser(description=(doc or "").split("\n\n")[0])
    ap.add_argument("--json", metavar="PATH", help=json_help)
    return ap


def write_json(path: str | None, data, indent: int = 2) -> None:
    """``data`` as JSON to ``path`` (a bench's ``--json``); nothing when it is None or empty."""
    if path:
        Path(path).write_text(json.dumps(data, indent=indent))


def counts(text: str) -> list[int]:
    """Robot counts as an option gives them, comma-separated (``"1,10,100"``): an argparse
    ``type``."""
    try:
        return [int(x) for x in text.split(",") if x]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not comma-separated whole numbers: {text!r}") from None


def print_targets(results: list[tuple[str, bool]], heading: str | None = None) -> bool:
    """A bench's targets, one ``PASS`` / ``MISS`` line each (under ``heading`` when given and
    there are any); whether every one was met."""
    if results and heading:
        print(heading)
    for name, ok in results:
        print(f"  {'PASS' if ok else 'MISS'}  {name}")
    return all(ok for _, ok in results)


def ratio(row: dict, ref: dict | None, key: str) -> float | None:
    """``row[key] / ref[key]``: a figure against a reference row's; None without the reference
    row or either figure (or when either is zero)."""
    return row[key] / ref[key] if ref and ref[key] and row[key] else None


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


def lab_argv(cfg: Path, duration: float | None, run_dir: Path, summary: Path | None = None) -> list:
    """The command line of one lab run (``adp-service`` through this interpreter); ``duration``
    None leaves the trajectory's length to the config."""
    argv = [sys.executable, "-m", "adp_service.cli", "--config", str(cfg)]
    if duration is not None:
        argv += ["--duration", str(duration)]
    argv += ["--run-dir", str(run_dir)]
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


def run_in_tree(script: Path, tree: str, args: list[str], timeout: float) -> dict:
    """Run ``script --child *args`` with ``tree``'s code first on the path (a paired bench's
    baseline or its own tree) and return the JSON its last line of output holds."""
    env = {**os.environ, "PYTHONPATH": tree}
    cmd = [sys.executable, str(script), "--child", *args]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    if p.returncode != 0:
        raise SystemExit(f"child on {tree} failed:\n{p.stderr}")
    return json.loads(p.stdout.strip().splitlines()[-1])
