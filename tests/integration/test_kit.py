"""The kit itself: no test module borrows from another, and the config writer's options give
configs that load."""

from __future__ import annotations

import ast
from pathlib import Path

from adp_service.config import load_config

from .labkit import LIMITS, LINK_TESTS, NODES, write_config

HERE = Path(__file__).resolve().parent


def test_no_test_module_imports_another():
    borrowed = {}
    for path in sorted(HERE.glob("test_*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = (
                [node.module or ""]
                if isinstance(node, ast.ImportFrom)
                else [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else []
            )
            if any(n.split(".")[-1].startswith("test_") for n in names):
                borrowed.setdefault(path.name, []).extend(names)
    assert borrowed == {}, f"take helpers from labkit.py: {borrowed}"


def test_write_config_options_load(tmp_path):
    path = write_config(tmp_path, robots=("qbot1", "qbot2"), controller="rate_check = false")
    cfg = load_config(path)
    assert cfg.prefix == "e2e" and list(cfg.zenoh.endpoints) == list(NODES)
    assert cfg.mirror.mode == "record" and cfg.controller.rate_check is False
    assert len({r.link.port for r in cfg.robots}) == 2
    link = '{ kind = "kobuki", tcp = "127.0.0.1:9" }'
    path = write_config(tmp_path, link=link, x0="x0 = [1.0, 0.0, 0.0]", name="k.toml", **LINK_TESTS)
    cfg = load_config(path)
    assert cfg.prefix == "kit" and cfg.bridge.cmd_timeout == 0.5 and cfg.sim.mocap_rate_hz == 120.0
    assert cfg.robots[0].link.tcp == "127.0.0.1:9" and cfg.robots[0].x0 == (1.0, 0.0, 0.0)
    assert LIMITS.startswith("{ v_max = 0.7") and cfg.robots[0].limits.v_max == 0.7
    eps = dict(cfg.zenoh.endpoints)
    path = write_config(
        tmp_path,
        prefix="truth",
        law=None,
        link="",
        endpoints=eps,
        name="t.toml",
        zenoh={"mode": "client", "connect": ["tcp/127.0.0.1:7447"]},
        mirror={"mode": "off", "bind": "127.0.0.1"},
        sim={"enabled": False},
    )
    cfg = load_config(path)
    assert cfg.zenoh.endpoints == eps and cfg.zenoh.mode == "client"
    assert list(cfg.zenoh.connect) == ["tcp/127.0.0.1:7447"]
    assert cfg.mirror.mode == "off" and cfg.sim.enabled is False
