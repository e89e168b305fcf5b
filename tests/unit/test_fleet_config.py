"""The [fleet] table: expansion into robots, the frame switches, --robots, and bad fields."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from adp_service.config import MAX_ROBOTS, ConfigError, decode_config, load_config
from adp_service.core import paper_exp_reference
from adp_service.core.reference import hold_sample, shifted

ROOT = Path(__file__).resolve().parents[2]


def test_fleet_alone_replaces_the_default_robot_and_lays_out_a_grid():
    cfg = decode_config("[fleet]\ncount = 5\nspacing = 2.0\nlink = { port = 9300 }\n")
    assert [r.id for r in cfg.robots] == ["bot001", "bot002", "bot003", "bot004", "bot005"]
    # ceil(sqrt(5)) = 3 per row, robot 1 at the origin
    assert [r.offset for r in cfg.robots] == [
        (0.0, 0.0),
        (2.0, 0.0),
        (4.0, 0.0),
        (0.0, 2.0),
        (2.0, 2.0),
    ]
    assert [r.link.port for r in cfg.robots] == [9300, 9301, 9302, 9303, 9304]
    assert cfg.use_frames() and not cfg.per_robot_keys()


def test_fleet_robots_come_after_the_explicit_ones_with_the_templates():
    cfg = decode_config(
        '[[robots]]\nid = "lead"\nlink = { port = 9100 }\n'
        '[fleet]\ncount = 3\nid_pattern = "f{i}"\nlayout = "ring"\nspacing = 1.5\n'
        "link = { port = 9200 }\nlimits = { v_max = 0.4 }\ndrive = { wheel_radius = 0.05 }\n"
    )
    assert [r.id for r in cfg.robots] == ["lead", "f1", "f2", "f3"]
    assert cfg.robots[0].offset == (0.0, 0.0) and cfg.robots[0].limits.v_max == 0.7
    gen = cfg.robots[1:]
    assert all(r.limits.v_max == 0.4 and r.drive.wheel_radius == 0.05 for r in gen)
    for a, b in zip(gen, gen[1:] + gen[:1]):  # neighbours on the ring are `spacing` apart
        assert math.dist(a.offset, b.offset) == pytest.approx(1.5)


def test_the_start_pose_and_the_controller_reference_move_by_the_offset():
    cfg = decode_config("[fleet]\ncount = 2\nspacing = 3.0\n")
    r2 = cfg.robots[1]
    assert r2.offset == (3.0, 0.0)
    base = cfg.x0(cfg.robots[0])
    assert cfg.x0(r2) == (base[0] + 3.0, base[1], base[2])
    ref = paper_exp_reference()
    a, b = hold_sample(ref, 7.3), hold_sample(shifted(ref, r2.offset), 7.3)
    assert (b.x - a.x, b.y - a.y, b.theta, b.v, b.w) == (3.0, 0.0, a.theta, a.v, a.w)
    assert shifted(ref, (0.0, 0.0)) is ref


def test_one_robot_keeps_the_per_robot_keys_and_switches_override_auto():
    one = decode_config("")
    assert not one.use_frames() and one.per_robot_keys()
    both = decode_config('[fleet]\nframes = "on"\nper_robot_keys = "on"\n')
    assert len(both.robots) == 1 and both.use_frames() and both.per_robot_keys()
    many = decode_config('[fleet]\ncount = 3\nframes = "off"\n')
    assert not many.use_frames() and many.per_robot_keys()
    assert one.bridge.name == "bridge"


def test_a_thousand_robots_load_and_the_robots_override_applies(tmp_path):
    p = tmp_path / "f.toml"
    p.write_text("[fleet]\ncount = 4\n")
    assert len(load_config(p).robots) == 4
    cfg = load_config(p, robots=MAX_ROBOTS)
    assert len(cfg.robots) == MAX_ROBOTS and len({r.link.port for r in cfg.robots}) == MAX_ROBOTS
    assert len(load_config(ROOT / "deploy" / "fleet-sim.toml").robots) == 20


@pytest.mark.parametrize(
    "text, robots, where",
    [
        ("[fleet]\ncount = 1001\n", None, "$.fleet.count"),
        ("[fleet]\ncount = -1\n", None, "$.fleet.count"),
        ("[fleet]\ncount = 2\nspacing = 0.0\n", None, "$.fleet.spacing"),
        ('[fleet]\ncount = 2\nlayout = "hex"\n', None, "$.fleet.layout"),
        ("[fleet]\ncount = 2\nsize = 3\n", None, "$.fleet"),
        ('[fleet]\ncount = 3\nid_pattern = "bot"\n', None, "put {i} in it"),
        ('[fleet]\ncount = 3\nid_pattern = "bot {i}"\n', None, "an id is 1 to 32"),
        ('[fleet]\ncount = 3\nid_pattern = "bot{j}"\n', None, "not a format of i"),
        ("[fleet]\ncount = 10\nlink = { port = 65530 }\n", None, "beyond port 65535"),
        ('[fleet]\ncount = 2\nlink = { kind = "kobuki", device = "/dev/x" }\n', None, "kobuki"),
        ("[fleet]\ncount = 1000\nspacing = 100.0\n", None, "lower spacing"),
        ('[fleet]\nframes = "off"\nper_robot_keys = "off"\n', None, "no key"),
        ('[fleet]\nframes = "maybe"\n', None, "$.fleet.frames"),
        ('[bridge]\nname = "a b"\n', None, "$.bridge.name"),
        ('[[robots]]\nid = "a"\noffset = [1.0]\n', None, "$.robots[0].offset"),
        ('[[robots]]\nid = "bot001"\n[fleet]\ncount = 2\n', None, "unique"),
        ("[[robots]]\nid = 'a'\n[fleet]\ncount = 1000\nlink = {port = 9200}\n", None, "1001"),
        ("", 5, "--robots needs a [fleet]"),
        ("[fleet]\ncount = 2\n", 5000, "$.fleet.count"),
    ],
)
def test_bad_fleet_fields_are_one_clear_line(text, robots, where):
    with pytest.raises(ConfigError) as e:
        decode_config(text, "f.toml", robots=robots)
    msg = str(e.value)
    assert where in msg and "\n" not in msg and msg.startswith("f.toml: "), msg


def test_auto_never_leaves_the_lab_without_keys():
    one_frames = decode_config('[fleet]\nper_robot_keys = "off"\n')
    assert one_frames.use_frames() and not one_frames.per_robot_keys()


def test_the_robots_flag_without_a_fleet_is_one_line_and_exit_2(tmp_path, capsys):
    from adp_service.cli import main

    p = tmp_path / "one.toml"
    p.write_text("")
    assert main(["--config", str(p), "--robots", "3"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("adp-service: error: ") and "[fleet]" in err and "\n" not in err
    assert main(["--config", str(p), "--robots", "-2"]) == 2


def test_every_fleet_field_has_a_description():
    import typing

    from adp_service import config as c

    for name, t in typing.get_type_hints(c.FleetConfig, include_extras=True).items():
        if isinstance(t, type) and issubclass(t, c.msgspec.Struct):
            continue
        assert c._unit_and_description(t)[1], name


def test_missions_keep_the_per_robot_keys_and_refuse_frames():
    """Missions (service mode) run on the per-robot path: frames stay off on auto, and a config
    that forces them is refused in one line."""
    from adp_service.config import ConfigError, decode_config

    two = '[[robots]]\nid = "a"\n[[robots]]\nid = "b"\nlink = { port = 9200 }\n'
    run = decode_config(two)
    service = decode_config('[controller]\nmode = "service"\n' + two)
    assert run.use_frames() and not run.per_robot_keys()
    assert not service.use_frames() and service.per_robot_keys()
    for bad in ('frames = "on"', 'per_robot_keys = "off"'):
        with pytest.raises(ConfigError, match="per-robot keys"):
            decode_config(f'[controller]\nmode = "service"\n[fleet]\n{bad}\n')


def test_standbys_keep_the_per_robot_keys():
    """Failover runs on the per-robot path: a fleet on frames with a standby is refused in one
    line; with frames off it loads."""
    from adp_service.config import ConfigError, decode_config

    two = '[[robots]]\nid = "a"\n[[robots]]\nid = "b"\nlink = { port = 9200 }\n'
    with pytest.raises(ConfigError, match="failover"):
        decode_config('[controller]\nstandby_for = ["a"]\n' + two)
    cfg = decode_config('[controller]\nstandby_for = ["a"]\n[fleet]\nframes = "off"\n' + two)
    assert not cfg.use_frames() and cfg.controller.standby_for == ["a"]
