"""Handover time: from the owner's death (SIGKILL) to the first command of the new owner at the
robot's end, over repeated kills, against a lab without a standby measured in the same run.

Each kill is one run of ``deploy/failover-sim.toml`` as shipped (two secure routers on loopback
joined to each other, the sim robot, the bridge, ``primary`` owning the robot and ``standby``
standing by on the other router), on fresh ports, with throwaway secrets from
``deploy/zenoh/mksecrets.sh`` and the mirror off.  Once the robot has been driven for
``--warmup`` s, the primary is killed; the run then ends by itself.  Per kill:

* ``handover_s``: the kill to the first command of the standby that the bridge accepted (its
  fence's record, Unix time on this host), the issue's figure; target max < pose_timeout +
  0.1 s;
* ``gap_s``: the last command of the primary to the first of the standby, at the bridge;
* ``stops_at_robot``: stop commands and watchdog stops applied to the moving robot (0: it
  never stopped).

The baseline (``--baseline`` kills) is the same lab without a standby: the killed controller is
restarted by the launcher from its checkpoint and ``handover_s`` is the kill to its first
command at the bridge.  Printed: median and max of each, and the ratio of the medians.

    python bench/failover.py [--kills 10] [--baseline 3] [--json out.json]
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchkit import end, free_ports, lab_argv, parser, start, write_json

REPO = Path(__file__).resolve().parents[1]

SIM = REPO / "deploy" / "failover-sim.toml"
USERS = ("primary", "standby", "router-a", "router-b")


def make_secrets(d: Path) -> Path:
    users = [a for u in USERS for a in ("-u", u)]
    subprocess.run(
        ["bash", str(REPO / "deploy/zenoh/mksecrets.sh"), "-d", str(d), *users],
        check=True,
        capture_output=True,
        timeout=60,
    )
    router = (REPO / "deploy/zenoh/router.json5").read_text()
    (d / "router.json5").write_text(router.replace("deploy/zenoh/secrets", str(d)))
    return d


def write_config(tmp: Path, secrets: Path, standby: bool, duration: float) -> Path:
    """deploy/failover-sim.toml on fresh ports and these secrets (without its standby when
    ``standby`` is false: the single controller of every other lab)."""
    a, b = free_ports(2)
    (udp,) = free_ports(1, socket.SOCK_DGRAM)
    text = SIM.read_text()
    text = text.replace("deploy/zenoh/secrets", str(secrets))
    text = text.replace("deploy/zenoh/router.json5", str(secrets / "router.json5"))
    text = text.replace(":7446", f":{a}").replace(":7456", f":{b}").replace("9100", str(udp))
    text = text.replace('run_dir = "runs"', f'run_dir = "{tmp / "runs"}"')
    text = text.replace('mode = "record"', 'mode = "off"')
    text = text.replace(
        'trajectory = "paper-exp"', f'trajectory = "paper-exp"\nduration = {duration}'
    )
    if not standby:
        text = re.sub(r"\[\[controller\.roles\]\]\n(?:[^\n]+\n)*", "", text)
    path = tmp / ("failover.toml" if standby else "single.toml")
    path.write_text(text)
    return path


def one_kill(config: Path, run: Path, victim: str, warmup: float, duration: float) -> dict:
    """One lab run with one SIGKILL of ``victim`` after ``warmup`` s of driving; its figures."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    summary = run.parent / f"{run.name}-summary.json"
    argv = lab_argv(config, None, run, summary)  # the config's own duration
    lab = start(argv, env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, cwd=REPO)
    try:
        t0 = _wait(lambda: _driving_since(run), 90, "the robot driven")
        time.sleep(max(0.0, warmup - (time.time() - t0)))
        pid = json.loads((run / "nodes.json").read_text())[victim]["pid"]
        t_kill = time.time()
        os.kill(pid, signal.SIGKILL)
        lab.wait(duration + 90)
    finally:
        end(lab, 30.0)
    s = json.loads(summary.read_text())
    fence = json.loads((run / "bridge-stats.json").read_text())["robots"]["qbot1"]["fence"]
    early = [h for h in fence["handovers"] if h["t"] < t_kill]  # a live owner's robot taken
    if victim == "primary":
        h = next(h for h in fence["handovers"] if h["t"] > t_kill)
        first, gap = h["t"], h["gap_s"]
    else:  # the restarted controller's first command: the bridge's resume after the kill
        first = next(
            e["t"]
            for e in _events(run)
            if e["node"] == "bridge" and e["kind"] == "resume" and e["t"] > t_kill
        )
        gap = None
    return {
        "handover_s": first - t_kill,
        "gap_s": gap,
        "stops_at_robot": s["robots"]["qbot1"]["stops_at_robot"],
        "settle_s": s["robots"]["qbot1"]["settle_s"],
        "false_takeovers": len(early),
    }


def _events(run: Path) -> list[dict]:
    p = run / "events.jsonl"
    return [json.loads(ln) for ln in p.read_text().splitlines()] if p.exists() else []


def _driving_since(run: Path) -> float | None:
    return next(
        (e["t"] for e in _events(run) if e["node"] == "bridge" and e["kind"] == "resume"), None
    )


def _wait(pred, timeout, what):
    end = time.time() + timeout
    while time.time() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.1)
    raise TimeoutError(f"{what}: not within {timeout} s")


def _stats(xs) -> dict:
    xs = [x for x in xs if x is not None]
    if not xs:
        return {"median": None, "max": None, "n": 0}
    return {"median": statistics.median(xs), "max": max(xs), "n": len(xs)}


def main(argv=None) -> int:
    p = parser(__doc__, "write every figure here")
    p.add_argument("--kills", type=int, default=10, help="kills with a standby (default 10)")
    p.add_argument("--baseline", type=int, default=3, help="kills without a standby (default 3)")
    p.add_argument("--warmup", type=float, default=4.0, help="s of driving before the kill")
    a = p.parse_args(argv)
    from adp_service.config import load_config

    pose_timeout = load_config(SIM).controller.pose_timeout
    duration = a.warmup + 6.0
    rows: dict[str, list[dict]] = {"standby": [], "baseline": []}
    with tempfile.TemporaryDirectory(prefix="adp-failover-") as td:
        tmp = Path(td)
        secrets = make_secrets(tmp / "secrets")
        plan = [("standby", "primary")] * a.kills + [("baseline", "controller")] * a.baseline
        for i, (kind, victim) in enumerate(plan):
            cfg = write_config(tmp, secrets, kind == "standby", duration)
            r = one_kill(cfg, tmp / f"run{i}", victim, a.warmup, duration)
            rows[kind].append(r)
            gap = "n/a" if r["gap_s"] is None else f"{r['gap_s'] * 1e3:.1f} ms"
            print(
                f"{kind:8} kill {len(rows[kind]):2}: handover {r['handover_s'] * 1e3:7.1f} ms, "
                f"gap at the bridge {gap}, stops at the robot {r['stops_at_robot']}, "
                f"takeovers before the kill {r['false_takeovers']}",
                flush=True,
            )
    out = {
        k: {f: _stats([r[f] for r in v]) for f in ("handover_s", "gap_s")} for k, v in rows.items()
    }
    target = pose_timeout + 0.1
    print()
    for k, st in out.items():
        h = st["handover_s"]
        if h["n"]:
            print(
                f"{k:8}: handover median {h['median'] * 1e3:.1f} ms, max {h['max'] * 1e3:.1f} ms "
                f"(n={h['n']})"
            )
    hs, hb = out["standby"]["handover_s"], out["baseline"]["handover_s"]
    if hs["n"] and hb["n"]:
        print(f"ratio of the medians, standby / baseline: {hs['median'] / hb['median']:.3f}")
    if hs["n"]:
        ok = hs["max"] < target
        stops = sum(r["stops_at_robot"] or 0 for r in rows["standby"])
        early = sum(r["false_takeovers"] for r in rows["standby"])
        print(
            f"target: max handover < pose_timeout + 0.1 s = {target * 1e3:.0f} ms: "
            f"{'met' if ok else 'NOT met'}; over {hs['n']} kills: stops at the robot {stops}, "
            f"takeovers of a live owner's robot {early}"
        )
    write_json(a.json, {"summary": out, "runs": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
