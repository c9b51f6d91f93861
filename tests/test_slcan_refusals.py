"""slcan answers a remote or FD frame the bridged bus cannot carry with BEL, never silence."""
from __future__ import annotations

import os
import time

import can

from bus_helpers import pty_command
from redundant_hil.protocol.slcan_endpoint import SlcanEndpoint


def test_frames_the_bus_cannot_carry_are_refused_with_bel():
    channel = f"slcan-refuse-{os.getpid()}-{time.monotonic_ns()}"
    bridged = can.Bus(interface="virtual", channel=channel)
    peer = can.Bus(interface="virtual", channel=channel)
    endpoint = SlcanEndpoint(bridged, fd=False, remote=False).start()
    fd = os.open(endpoint.device_path, os.O_RDWR | os.O_NOCTTY)
    try:
        assert pty_command(fd, "O") == b"\r"
        assert pty_command(fd, "r1231") == b"\a"
        assert pty_command(fd, "R123456788") == b"\a"
        assert pty_command(fd, "d1232AABB") == b"\a"
        assert pty_command(fd, "b12300") == b"\a"
        assert pty_command(fd, "t1231AA") == b"z\r"
        got = peer.recv(1.0)
        assert got is not None and bytes(got.data) == b"\xaa" and not got.is_remote_frame
        assert peer.recv(0.1) is None  # nothing else reached the bus
        assert endpoint.bad_commands == 4 and endpoint.frames_to_bus == 1
    finally:
        os.close(fd)
        endpoint.stop()
        bridged.shutdown()
        peer.shutdown()


def test_a_socketcand_style_bus_is_known_to_carry_no_remote_frames():
    from redundant_hil.protocol.slcan_endpoint import _carries_fd, _carries_remote

    hosted = type("HostedBus", (), {"protocol": can.CanProtocol.CAN_20})()
    assert not _carries_remote(hosted) and not _carries_fd(hosted)
    virtual = type("VirtualBus", (), {})()
    assert _carries_remote(virtual) and _carries_fd(virtual)
