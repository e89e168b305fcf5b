"""The emulator against an independent NatNet client (the ``natnet`` package, if installed), on
loopback.

Our parser and our emulator's encoder come from the same reading of the
SDK; a client written by someone else that reads the emulator's server info
and frames the same way is a check on both.  (That package is not used by
the node: see docs/mocap.md for why.)
"""

from __future__ import annotations

import socket
import time

import pytest

from adp_service.mocap import natnet as nn
from sim_robot.natnet_emulator import NatNetEmulator

from .labkit import free_ports

natnet = pytest.importorskip("natnet")


@pytest.mark.parametrize(
    "version, multicast",
    [((3, 0), None), ((3, 1), None), ((4, 0), None), ((4, 1), None), ((4, 1), "239.255.42.99")],
)
def test_natnet_package_reads_the_emulator(version, multicast):
    (data_port,) = free_ports(1, socket.SOCK_DGRAM)
    frames = []
    with NatNetEmulator(
        [(3, "qbot1")], data_port=data_port, multicast=multicast, version=version
    ) as emu:
        host, port = emu.command_address
        client = natnet.NatNetClient(
            server_ip_address=host,
            local_ip_address="127.0.0.1",
            multicast_address=multicast or "239.255.42.99",
            command_port=port,
            data_port=data_port,
            use_multicast=multicast is not None,
        )
        client.on_data_frame_received_event.handlers.append(frames.append)
        client.connect(timeout=5.0)
        seen = (client.server_info.application_name, str(client.protocol_version))
        try:
            client.run_async()
            time.sleep(0.3)
            for i in range(5):
                emu.send_frame(
                    [
                        nn.RigidBody(
                            3,
                            0.1 * i,
                            0.2,
                            -0.3,
                            0.0,
                            0.6,
                            0.0,
                            0.8,
                            tracked=i != 2,
                            mean_error=0.001,
                        )
                    ]
                )
                time.sleep(0.02)
            end = time.time() + 3.0
            while len(frames) < 5 and time.time() < end:
                time.sleep(0.02)
        finally:
            client.shutdown()
    assert seen == (emu.info.app, f"{version[0]}.{version[1]}.0.0")
    assert len(frames) == 5
    assert str(frames[0].suffix.stamp_camera_mid_exposure).isdigit()
    for i, f in enumerate(frames):
        (b,) = f.rigid_bodies
        assert b.id_num == 3 and b.tracking_valid == (i != 2)
        assert b.pos == pytest.approx((0.1 * i, 0.2, -0.3)) and b.rot == pytest.approx(
            (0.0, 0.6, 0.0, 0.8)
        )
        assert b.marker_error == pytest.approx(0.001)
