"""The shipped configs and docs say what the code accepts, in words any reader can run."""

from __future__ import annotations

import re
import typing
from pathlib import Path

import pytest

from adp_service.config import ControllerConfig

ROOT = Path(__file__).resolve().parents[2]
LAWS = set(typing.get_args(typing.get_type_hints(ControllerConfig)["law"]))


@pytest.mark.parametrize("name", ["lab.toml", "lab-ros2.toml", "sim.toml"])
def test_the_law_comment_of_each_deploy_config_lists_every_law(name):
    lines = (ROOT / "deploy" / name).read_text().splitlines()
    line = next(ln for ln in lines if ln.startswith("law ="))
    comment = line.split("#", 1)[1]
    assert set(re.findall(r"\b(?:bc|adp_\w+)\b", comment)) == LAWS, line


def test_the_docs_run_commands_a_reader_has():
    for doc in [ROOT / "README.md", *(ROOT / "docs").glob("*.md")]:
        text = doc.read_text()
        assert not re.search(r"/work/|venv/bin/", text), doc.name
