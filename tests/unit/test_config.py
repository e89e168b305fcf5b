"""Config: the shipped files decode, and every kind of bad field is named."""

from pathlib import Path

import pytest

from adp_service.config import ConfigError, decode_config, default_config_path, load_config

ROOT = Path(__file__).resolve().parents[2]


def test_embedded_default_is_deploy_sim_toml():
    assert default_config_path().read_bytes() == (ROOT / "deploy" / "sim.toml").read_bytes()


@pytest.mark.parametrize("name", ["sim.toml", "lab.toml", "lab-ros2.toml"])
def test_shipped_configs_decode(name):
    p = ROOT / "deploy" / name
    if not p.exists():
        pytest.fail(f"deploy/{name} is missing")
    cfg = load_config(p)
    assert cfg.robots and cfg.gains()[0].p == 17


def test_default_gains_are_the_experiment_scenario():
    adp, bc = load_config(None).gains()
    assert adp.beta == (200.0, 200.0, 0.3) and adp.rho == 1.0 and bc.xi1 == 1.5


@pytest.mark.parametrize(
    "text, where",
    [
        (b"[bridge]\ncmd_timeout = 0", "$.bridge.cmd_timeout"),
        (b"[bridge]\ncmd_timout = 0.5", "cmd_timout"),
        (b'[controller]\nlaw = "pid"', "$.controller.law"),
        (b"[controller]\nadp = { lam = [1, 1, -1] }", "$.controller.adp.lam[2]"),
        (b"[controller]\nadp = { p = 4 }", "$.controller.adp"),
        (b'[zenoh]\nendpoints = { controller = "nowhere" }', "$.zenoh.endpoints"),
        (b'[[robots]]\nid = "a b"', "$.robots[0].id"),
        (b"[sim]\ndropout = 1.5", "$.sim.dropout"),
        (b"[controller.nh]\nky = -1", "$.controller.nh.ky"),
        (b"[controller.nh]\nk_y = 5", "k_y"),
        (b"prefix = ", "not valid TOML"),
    ],
)
def test_bad_fields_are_named(text, where):
    with pytest.raises(ConfigError) as e:
        decode_config(text, "test.toml")
    assert where in str(e.value) and str(e.value).startswith("test.toml:")


def test_variant_gains_reach_the_law():
    from adp_service.core import make_law

    cfg = decode_config(b'[controller]\nlaw = "adp_fxt_nh"\n[controller.nh]\nky = 16\nktheta = 8\n')
    adp, bc = cfg.gains()
    law = make_law(cfg.controller.law, adp, bc, cfg.controller.nh)
    assert law.nh.ky == 16 and law.nh.ktheta == 8 and law.nh.w_bound == 3.0
    assert load_config(None).controller.nh.ky == 100.0


def test_duplicate_robot_ids_refused():
    with pytest.raises(ConfigError, match="unique"):
        decode_config(b'[[robots]]\nid = "a"\n[[robots]]\nid = "a"\nlink = {port = 9101}\n')


def test_missing_file_is_one_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.toml")


def test_configuration_reference_is_current():
    from adp_service.config import config_reference

    assert (ROOT / "docs" / "configuration.md").read_text() == config_reference() + "\n", (
        "docs/configuration.md is stale: run python -m adp_service.config > docs/configuration.md"
    )


def test_link_kinds_decode_to_their_own_structs():
    from adp_service.config import KobukiLinkConfig, Ros2LinkConfig, UdpLinkConfig

    cfg = decode_config(
        b'[[robots]]\nid = "a"\nlink = { port = 9101 }\n'
        b'[[robots]]\nid = "b"\n'
        b'link = { kind = "kobuki", tcp = "127.0.0.1:9200" }\n'
        b'[[robots]]\nid = "c"\nlink = { kind = "ros2", topic = "cmd" }\n'
    )
    a, b, c = (r.link for r in cfg.robots)
    assert isinstance(a, UdpLinkConfig) and a.kind == "udp" and a.port == 9101
    assert isinstance(b, KobukiLinkConfig) and b.kind == "kobuki" and not hasattr(b, "host")
    assert isinstance(c, Ros2LinkConfig) and c.kind == "ros2" and c.topic == "cmd"


def test_every_config_field_has_a_description_and_numbers_a_unit():
    import typing

    from adp_service import config as c

    for cls in (
        c.Config,
        c.ZenohConfig,
        c.ControllerConfig,
        c.BridgeConfig,
        c.SimConfig,
        c.MirrorConfig,
        c.MocapConfig,
        c.AgentConfig,
        c.RobotConfig,
        c.UdpLinkConfig,
        c.KobukiLinkConfig,
        c.Ros2LinkConfig,
    ):
        for name, t in typing.get_type_hints(cls, include_extras=True).items():
            if name == "kind" or (isinstance(t, type) and issubclass(t, c.msgspec.Struct)):
                continue
            unit, desc = c._unit_and_description(t)
            assert desc, f"{cls.__name__}.{name} has no description"
            if name.endswith(("_hz", "timeout", "interval", "latency", "age")):
                assert unit, f"{cls.__name__}.{name} has no unit"


@pytest.mark.parametrize("name", ["lab.toml", "lab-ros2.toml"])
def test_lab_configs_default_to_the_secure_router(name):
    text = (ROOT / "deploy" / name).read_text()
    z = load_config(ROOT / "deploy" / name).zenoh
    assert z.mode == "client" and z.connect == ["tls/localhost:7446"], z
    assert z.config_file == "deploy/zenoh/secrets/{node}.json5" and not z.open_peer
    assert z.open_endpoints() == {}
    for needle in (
        "deploy/zenoh/mksecrets.sh",
        "adp-service router deploy/zenoh/router.json5",
        "robot-bridge check",
    ):
        assert needle in text, needle


def test_open_peer_endpoints_are_opt_in():
    wide = b'[zenoh]\nendpoints = { controller = "tcp/0.0.0.0:7447" }\n'
    with pytest.raises(
        ConfigError,
        match=r"controller listens on tcp/0.0.0.0:7447, open to the "
        r"network.*open_peer = true",
    ):
        decode_config(wide, "x.toml")
    for host in ("192.0.2.1", "[::]", "labhost"):  # a name is not resolved: it counts as open
        with pytest.raises(ConfigError, match="open_peer"):
            decode_config(f'[zenoh]\nendpoints = {{ bridge = "tcp/{host}:7448" }}\n'.encode())
    cfg = decode_config(wide.replace(b"[zenoh]\n", b"[zenoh]\nopen_peer = true\n"))
    assert cfg.zenoh.open_endpoints() == {"controller": "tcp/0.0.0.0:7447"}
    for host in ("127.0.0.1", "127.0.0.2", "localhost", "[::1]"):
        cfg = decode_config(f'[zenoh]\nendpoints = {{ bridge = "tcp/{host}:7448" }}\n'.encode())
        assert cfg.zenoh.open_endpoints() == {}
    client = decode_config(
        b'[zenoh]\nmode = "client"\nendpoints = { controller = "tcp/0.0.0.0:7447" }\n'
    )
    assert client.zenoh.open_endpoints() == {}  # a client listens on nothing
