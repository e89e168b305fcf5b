"""Checkpoints: round trip, and every corrupt or foreign file is refused with the reason."""

import json

import pytest

from adp_service import checkpoint as ck
from adp_service.core import ADPGains

G = ADPGains()
W = [0.1, -0.2, 0.3, 0.0, 1e-9, -5.0]


def test_round_trip_and_no_temp_files_left(tmp_path):
    p = ck.save(tmp_path, "qbot1", "adp_fxt", G, W, 12.5, 1000.0)
    assert p == tmp_path / "checkpoint-qbot1.json"
    got, doc = ck.load(tmp_path, "qbot1", "adp_fxt", G, 6)
    assert got == W and doc["t"] == 12.5
    assert [f.name for f in tmp_path.iterdir()] == ["checkpoint-qbot1.json"]


def test_missing_is_none(tmp_path):
    assert ck.load(tmp_path, "qbot1", "adp_fxt", G, 6) is None


def test_overwrite_keeps_the_newest(tmp_path):
    ck.save(tmp_path, "r", "adp_fxt", G, W, 1.0, 1.0)
    ck.save(tmp_path, "r", "adp_fxt", G, [0.0] * 6, 2.0, 2.0)
    assert ck.load(tmp_path, "r", "adp_fxt", G, 6)[0] == [0.0] * 6


@pytest.mark.parametrize(
    "mutate, why",
    [
        (lambda d: "not json {", "corrupt"),
        (lambda d: {**d, "format": "other"}, "not an adp-service checkpoint"),
        (lambda d: {**d, "schema": 2}, "schema"),
        (lambda d: {**d, "robot": "other"}, "foreign checkpoint (robot"),
        (lambda d: {**d, "law": "adp_uub"}, "foreign checkpoint (law"),
        (lambda d: {**d, "gains": "0" * 16}, "foreign checkpoint (gains"),
        (lambda d: {**d, "W": d["W"][:5]}, "5 weights, expected 6"),
        (lambda d: {**d, "W": [float("nan")] * 6}, "non-finite"),
        (lambda d: {**d, "W": [1e300] * 6}, "absurd"),
        (lambda d: [1, 2, 3], "not an adp-service checkpoint"),
    ],
)
def test_refused(tmp_path, mutate, why):
    p = ck.save(tmp_path, "qbot1", "adp_fxt", G, W, 1.0, 1.0)
    d = json.loads(p.read_text())
    m = mutate(d)
    p.write_text(m if isinstance(m, str) else json.dumps(m))
    with pytest.raises(ck.CheckpointRefused, match=why.replace("(", r"\(")):
        ck.load(tmp_path, "qbot1", "adp_fxt", G, 6)


def test_other_gains_make_it_foreign(tmp_path):
    ck.save(tmp_path, "qbot1", "adp_fxt", G, W, 1.0, 1.0)
    with pytest.raises(ck.CheckpointRefused, match="gains"):
        ck.load(tmp_path, "qbot1", "adp_fxt", ADPGains(rho=2.0), 6)


# --- the fleet's one file -------------------------------------------------------------------

IDS = [f"r{k:03d}" for k in range(50)]


def _fleet(tmp_path, saved_at=10.0, law="adp_fxt", gains=G, ids=IDS):
    W = [[0.01 * k + j for j in range(6)] for k in range(len(ids))]
    flat = [w for Wr in W for w in Wr]
    p = ck.save_fleet(
        tmp_path, ids, law, gains, 6, flat, [0.5 * k for k in range(len(ids))], saved_at
    )
    return p, W


def test_fleet_file_round_trip_for_every_robot(tmp_path):
    p, W = _fleet(tmp_path)
    assert p == tmp_path / "fleet-checkpoint.json" and p == ck.fleet_path(tmp_path)
    assert [f.name for f in tmp_path.iterdir()] == ["fleet-checkpoint.json"]  # no temp left
    for k, r in enumerate(IDS):
        got, doc = ck.load(tmp_path, r, "adp_fxt", G, 6)
        assert got == W[k] and doc["t"] == 0.5 * k and doc["robot"] == r
        assert doc["file"] == str(p) and doc["saved_at"] == 10.0
    assert ck.load(tmp_path, "not-in-it", "adp_fxt", G, 6) is None


def test_the_newer_of_own_file_and_fleet_entry_wins(tmp_path):
    _fleet(tmp_path, saved_at=10.0)
    ck.save(tmp_path, IDS[1], "adp_fxt", G, W, 3.0, 20.0)  # newer than the fleet file
    ck.save(tmp_path, IDS[2], "adp_fxt", G, W, 3.0, 5.0)  # older
    assert ck.load(tmp_path, IDS[1], "adp_fxt", G, 6)[0] == W
    got, doc = ck.load(tmp_path, IDS[2], "adp_fxt", G, 6)
    assert got != W and doc["file"].endswith("fleet-checkpoint.json")


def test_a_refused_own_file_is_superseded_by_a_fleet_entry_only(tmp_path):
    _fleet(tmp_path)
    for r in (IDS[0], "lone"):
        ck.path_for(tmp_path, r).write_text("not json {")
    assert ck.load(tmp_path, IDS[0], "adp_fxt", G, 6)[1]["file"]
    with pytest.raises(ck.CheckpointRefused, match="corrupt"):
        ck.load(tmp_path, "lone", "adp_fxt", G, 6)


@pytest.mark.parametrize(
    "write, why",
    [
        (lambda p: p.write_text("{"), "corrupt"),
        (lambda p: p.write_text(json.dumps({"format": "x"})), "not an adp-service fleet"),
        (lambda p: _fleet(p.parent, law="adp_uub"), "foreign checkpoint \\(law"),
        (lambda p: _fleet(p.parent, gains=ADPGains(rho=2.0)), "foreign checkpoint \\(gains"),
    ],
)
def test_a_refused_fleet_file_leaves_the_own_files_in_charge(tmp_path, write, why):
    write(ck.fleet_path(tmp_path))
    ck.save(tmp_path, "own", "adp_fxt", G, W, 1.0, 1.0)
    assert ck.load(tmp_path, "own", "adp_fxt", G, 6)[0] == W  # its own file decides
    with pytest.raises(ck.CheckpointRefused, match=why):  # no own file: the fleet file's reason
        ck.load(tmp_path, IDS[0], "adp_fxt", G, 6)


def test_a_bad_fleet_entry_is_refused_with_the_robot_named(tmp_path):
    p, _ = _fleet(tmp_path)
    d = json.loads(p.read_text())
    d["W"][3 * 6 + 2] = float("nan")
    d["t"][4] = None
    p.write_text(json.dumps(d))
    with pytest.raises(ck.CheckpointRefused, match=f"non-finite or absurd weights for {IDS[3]}"):
        ck.load(tmp_path, IDS[3], "adp_fxt", G, 6)
    with pytest.raises(ck.CheckpointRefused, match=f"no trajectory time for {IDS[4]}"):
        ck.load(tmp_path, IDS[4], "adp_fxt", G, 6)
    assert ck.load(tmp_path, IDS[5], "adp_fxt", G, 6) is not None  # the others resume
    with pytest.raises(ck.CheckpointRefused, match="6 weights, expected 5"):
        ck.load(tmp_path, IDS[5], "adp_fxt", G, 5)
    d["W"] = d["W"][:-1]  # not n_weights per robot: the whole file is corrupt
    p.write_text(json.dumps(d))
    with pytest.raises(ck.CheckpointRefused, match="corrupt"):
        ck.load(tmp_path, IDS[5], "adp_fxt", G, 6)


def test_save_fleet_refuses_columns_of_other_lengths(tmp_path):
    with pytest.raises(ValueError):
        ck.save_fleet(tmp_path, ["a", "b"], "adp_fxt", G, 6, [0.0] * 11, [0.0, 0.0], 1.0)
    with pytest.raises(ValueError):
        ck.save_fleet(tmp_path, ["a", "b"], "adp_fxt", G, 6, [0.0] * 12, [0.0], 1.0)
    assert not ck.fleet_path(tmp_path).exists()


def test_the_fleet_file_holds_no_container_per_robot(tmp_path):
    p, _ = _fleet(tmp_path)
    d = json.loads(p.read_text())
    assert {k: type(v).__name__ for k, v in d.items() if isinstance(v, (list, dict))} == {
        "robots": "list",
        "t": "list",
        "W": "list",
    }
    assert all(isinstance(w, float) for w in d["W"]) and len(d["W"]) == 6 * len(IDS)


def test_the_fleet_file_is_parsed_once_per_version(tmp_path, monkeypatch):
    calls = []
    parse = ck._parse_fleet
    monkeypatch.setattr(ck, "_parse_fleet", lambda p, b: calls.append(p) or parse(p, b))
    _fleet(tmp_path, saved_at=1.0)
    for r in IDS:
        ck.load(tmp_path, r, "adp_fxt", G, 6)
    assert len(calls) == 1
    _, W2 = _fleet(tmp_path, saved_at=2.0)  # a new version on disk is read again
    assert ck.load(tmp_path, IDS[7], "adp_fxt", G, 6)[0] == W2[7] and len(calls) == 2
