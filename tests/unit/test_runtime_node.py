"""The node shell: stop signals, the launcher watch, workers, ordered close and the stats file."""

import json
import os
import signal
import threading
import time

import pytest

from adp_service.config import load_config
from adp_service.runtime import Node, Stop, stop_on_signals, watch_parent


@pytest.fixture
def restore_signals():
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    yield
    for s, h in old.items():
        signal.signal(s, h)


@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGTERM, signal.SIGINT])
def test_sighup_sigterm_and_sigint_stop_alike(restore_signals, sig):
    stop = stop_on_signals()
    os.kill(os.getpid(), sig)
    assert stop.wait(1.0) and stop.why == signal.Signals(sig).name
    os.kill(os.getpid(), sig)  # a repeated signal changes nothing
    assert stop.is_set() and stop.why == signal.Signals(sig).name


def test_launcher_gone_when_the_write_end_closes():
    r, w = os.pipe()
    stop = Stop()
    t = watch_parent(stop, r)
    assert not stop.wait(0.2)
    t0 = time.monotonic()
    os.close(w)  # what the kernel does when the launcher dies, SIGKILL included
    assert stop.wait(1.0) and stop.why == "launcher gone"
    assert time.monotonic() - t0 < 0.1
    t.join(1.0)
    os.close(r)


def test_no_pipe_no_watch(monkeypatch):
    monkeypatch.delenv("ADP_PARENT_FD", raising=False)
    assert watch_parent(Stop()) is None


def test_worker_fault_stops_the_node_and_close_runs_in_reverse(tmp_path):
    cfg = load_config(None)
    stop = Stop()
    order = []
    with Node("bridge", cfg, tmp_path, stop) as node:
        node.on_close(order.append, "first registered")
        node.on_close(order.append, "last registered")

        def boom():
            raise RuntimeError("worker broke")

        node.spawn("boom", boom)
        assert node.wait(period=0.05) == "fault"
        node.join()
        stats = node.write_stats(robots={"qbot1": {}})
    assert order == ["last registered", "first registered"]
    assert node.exit_code == 1 and node.halt.is_set()
    on_disk = json.loads((tmp_path / "bridge-stats.json").read_text())
    assert on_disk["exit"] == "fault" and on_disk["robots"] == {"qbot1": {}}
    assert on_disk == json.loads(json.dumps(stats))
    kinds = [json.loads(ln)["kind"] for ln in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert kinds == ["fault", "stopping"]


def test_wait_until_and_every(tmp_path):
    ticks = []
    with Node("mocap", load_config(None), tmp_path, threading.Event()) as node:
        why = node.wait(period=0.01, every=lambda: ticks.append(1), until=lambda: len(ticks) >= 3)
        assert why == "until"
    assert len(ticks) == 3 and node.exit_code == 0
