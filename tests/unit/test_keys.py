"""Every key of :class:`adp_service.keys.Keys` against the table of docs/protocol.md."""

import re
from pathlib import Path

import pytest

from adp_service.keys import Keys, robot_of

PROTOCOL = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"

# The key each method builds, as docs/protocol.md writes it ({prefix}, {id}, {bridge}, {node}).
BUILT = {
    "pose": "{prefix}/robots/{id}/pose",
    "cmd": "{prefix}/robots/{id}/wheels/cmd",
    "reference": "{prefix}/robots/{id}/reference",
    "state": "{prefix}/robots/{id}/state",
    "link": "{prefix}/robots/{id}/link",
    "mission": "{prefix}/robots/{id}/mission",
    "mission_state": "{prefix}/robots/{id}/mission/state",
    "mission_result": "{prefix}/robots/{id}/mission/result",
    "bridge_cmd": "{prefix}/bridges/{bridge}/cmd",
    "event": "{prefix}/events/{node}",
    "alive": "{prefix}/alive/{node}",
}


def test_every_key_is_in_the_protocol_table():
    documented = set(re.findall(r"^\| `([^`]+)` \|", PROTOCOL.read_text(), re.M))
    assert set(BUILT.values()) <= documented
    assert "{prefix}/mocap/frame" in documented


@pytest.mark.parametrize("method", sorted(BUILT))
@pytest.mark.parametrize("prefix", ["adp", "/lab/one/"])
def test_key_built_as_documented(method, prefix):
    keys = Keys(prefix)
    arg = "qbot_7"
    want = (
        BUILT[method]
        .replace("{prefix}", prefix.strip("/"))
        .replace("{id}", arg)
        .replace("{bridge}", arg)
        .replace("{node}", arg)
    )
    assert getattr(keys, method)(arg) == want


def test_per_robot_keys_split_back_and_prefix_wide_keys():
    keys = Keys("/lab/")
    for method, pattern in BUILT.items():
        if "{id}" in pattern:
            leaf = pattern.split("{id}/", 1)[1]
            assert robot_of(getattr(keys, method)("r1"), "lab") == ("r1", leaf)
    assert keys.pose_frame == "lab/mocap/frame"
    assert keys.all == "lab/**" and keys.all_alive == "lab/alive/**"
    assert robot_of(keys.pose_frame, "lab") is None
    # Two Keys under different prefixes do not share what they build.
    assert Keys("a").pose("r") == "a/robots/r/pose" and keys.pose("r") == "lab/robots/r/pose"
