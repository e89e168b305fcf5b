"""The layering of the links, read from the source: the bridge's package does not import the sim's,
the links' base imports no kind, and no kind imports another (but the Kobuki agent base, which takes
its frames from the udp codec)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
LINKS = ROOT / "robot_bridge" / "links"


def imported(path: Path) -> set[str]:
    """Every module ``path`` imports, at any depth of the file, relative imports made absolute."""
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = package.rsplit(".", node.level - 1)[0] if node.level else ""
            mod = ".".join(p for p in (base, node.module or "") if p)
            out.add(mod)
            out |= {f"{mod}.{a.name}" for a in node.names}
    return out


def test_robot_bridge_does_not_import_sim_robot():
    for path in (ROOT / "robot_bridge").rglob("*.py"):
        bad = {m for m in imported(path) if m.split(".")[0] == "sim_robot"}
        assert not bad, (path.relative_to(ROOT), bad)


def test_the_links_base_imports_no_kind():
    assert not {m for m in imported(LINKS / "base.py") if m.startswith("robot_bridge.links.")}


@pytest.mark.parametrize("kind", ["udp", "kobuki", "ros2"])
def test_no_kind_imports_another(kind):
    allowed = {("kobuki", "robot.py"): {"udp"}}
    for path in (LINKS / kind).glob("*.py"):
        others = {
            m.split(".")[2]
            for m in imported(path)
            if m.startswith("robot_bridge.links.") and m.split(".")[2] not in (kind, "base")
        }
        assert others <= allowed.get((kind, path.name), set()), (path.name, others)
