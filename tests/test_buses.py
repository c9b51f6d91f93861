"""Buses: the socketcand hub (in-process), the slcan pty endpoint, the vcan tier.

The cross-process run of `hil bus` is in test_buses_cli.py, the latency
measurement in test_buses_latency.py.
"""
from __future__ import annotations

import os
import select
import socket
import threading
import time

import can
import pytest

from redundant_hil.protocol.slcan_endpoint import SlcanEndpoint, format_frame as slcan_format, parse_frame as slcan_parse
from redundant_hil.protocol.socketcand_hub import CommandError, SocketcandHub, format_frame, parse_send
from bus_helpers import recv_all

CHANNEL = "vcan0"


# ----------------------------------------------------------------- helpers

@pytest.fixture
def hub():
    h = SocketcandHub(port=0, join_settle=0.02).start()
    yield h
    h.stop()


def join(hub: SocketcandHub, channel: str = CHANNEL) -> can.BusABC:
    return can.Bus(interface="socketcand", host="127.0.0.1", port=hub.port, channel=channel, tcp_tune=True)


def assert_silent(bus: can.BusABC, wait: float = 0.15) -> None:
    msg = bus.recv(wait)
    assert msg is None, f"unexpected frame {msg}"


def wait_until_disconnected(hub: SocketcandHub, remaining: int = 0, timeout: float = 2.0) -> None:
    deadline = time.monotonic() + timeout
    while len(hub.stats()["clients"]) > remaining and time.monotonic() < deadline:
        time.sleep(0.01)
    assert len(hub.stats()["clients"]) == remaining


def key(msg: can.Message) -> tuple:
    return (msg.arbitration_id, msg.is_extended_id, bytes(msg.data), msg.dlc)


def sample_frames() -> list[can.Message]:
    """Standard and extended ids, edge ids, 0..8 data bytes."""
    frames = []
    for n in range(9):
        frames.append(can.Message(arbitration_id=0x100 + n, is_extended_id=False, data=bytes(range(0xF0, 0xF0 + n))))
        frames.append(can.Message(arbitration_id=0x1ABCDE00 + n, is_extended_id=True, data=bytes([n] * n)))
    frames += [
        can.Message(arbitration_id=0x000, is_extended_id=False, data=b""),
        can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"\x00\xff"),
        can.Message(arbitration_id=0x00000000, is_extended_id=True, data=b"\x01"),
        can.Message(arbitration_id=0x1FFFFFFF, is_extended_id=True, data=b"\xff" * 8),
        can.Message(arbitration_id=0x00000123, is_extended_id=True, data=b"\x0a"),  # extended, small id
    ]
    return frames


class RawClient:
    """A hand-driven TCP client speaking socketcand, for protocol-level checks."""

    def __init__(self, port: int, rcvbuf: int | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf is not None:  # before connect(), so the TCP window stays small
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.settimeout(2)
        self.sock.connect(("127.0.0.1", port))
        self.buf = b""

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def read_until(self, marker: bytes, timeout: float = 2.0) -> bytes:
        deadline = time.monotonic() + timeout
        while marker not in self.buf and time.monotonic() < deadline:
            ready, _, _ = select.select([self.sock], [], [], 0.05)
            if ready:
                chunk = self.sock.recv(4096)
                if not chunk:
                    break
                self.buf += chunk
        head, sep, rest = self.buf.partition(marker)
        self.buf = rest
        return head + sep

    def is_closed_by_peer(self, timeout: float = 2.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            ready, _, _ = select.select([self.sock], [], [], 0.05)
            if ready:
                try:
                    if not self.sock.recv(4096):
                        return True
                except ConnectionResetError:
                    return True
        return False

    def handshake(self, channel: str = CHANNEL) -> None:
        assert self.read_until(b">") == b"< hi >"
        self.send(f"< open {channel} >".encode())
        assert self.read_until(b">") == b"< ok >"
        self.send(b"< rawmode >")
        assert self.read_until(b">") == b"< ok >"

    def close(self) -> None:
        self.sock.close()


# ----------------------------------------------------------------- codec

def test_frame_line_format_matches_python_can_parser():
    from can.interfaces.socketcand.socketcand import convert_ascii_message_to_can_message

    line = format_frame(0x123, False, b"\x01\x0a\xff", 12.5)
    assert line == b"< frame 123 12.500000 010AFF >"
    empty = format_frame(0x1ABCDEF, True, b"", 1.0)
    assert empty == b"< frame 01ABCDEF 1.000000  >"  # the empty data field keeps its space
    for raw, (cid, ext, data) in ((line, (0x123, False, b"\x01\x0a\xff")), (empty, (0x1ABCDEF, True, b""))):
        msg = convert_ascii_message_to_can_message(raw.decode())
        assert (msg.arbitration_id, msg.is_extended_id, bytes(msg.data)) == (cid, ext, data)


def test_parse_send_accepts_python_can_syntax_and_rejects_garbage():
    from can.interfaces.socketcand.socketcand import convert_can_message_to_ascii_message

    for msg in sample_frames():
        tokens = convert_can_message_to_ascii_message(msg)[1:-1].split()
        assert tokens[0] == "send"
        assert parse_send(tokens[1:]) == (msg.arbitration_id, msg.is_extended_id, bytes(msg.data))
    for bad in (["xyz", "1", "00"], ["123"], ["123", "2", "01"], ["123", "9"] + ["0"] * 9,
                ["123", "1", "100"], ["800", "0"][:1], ["FFFFFFFFF", "0"], ["123", "1", "zz"]):
        with pytest.raises(CommandError):
            parse_send(bad)
    with pytest.raises(CommandError):
        parse_send(["800", "0"])  # a standard id above 0x7FF: refused, not widened


# ----------------------------------------------------------------- hub

def test_handshake_bytes_and_unknown_channel(hub):
    raw = RawClient(hub.port)
    raw.handshake()
    raw.send(b"< echo >")
    assert raw.read_until(b">") == b"< echo >"
    raw.close()

    other = RawClient(hub.port)
    assert other.read_until(b">") == b"< hi >"
    other.send(b"< rawmode >")  # before open: refused, connection kept
    assert other.read_until(b">").startswith(b"< error")
    other.send(b"< open can7 >")
    assert other.read_until(b">").startswith(b"< error")
    other.send(b"< open vcan0 >")
    assert other.read_until(b">") == b"< ok >"
    other.close()

    with pytest.raises(can.CanError):
        join(hub, channel="can7")


def test_two_clients_exchange_all_frame_shapes(hub):
    a, b = join(hub), join(hub)
    try:
        assert hub.wait_for_clients(2)
        frames = sample_frames()
        for msg in frames:
            a.send(msg)
        got = recv_all(b, len(frames))
        assert [key(m) for m in got] == [key(m) for m in frames]  # content and order
        assert all(m.channel == CHANNEL and m.is_rx for m in got)
        assert all(abs(m.timestamp - time.time()) < 5 for m in got)  # hub stamps wall-clock receipt time
        assert_silent(a)  # a real bus: the sender does not get its own frames back

        reply = can.Message(arbitration_id=0x581, is_extended_id=False, data=b"\x43\x00\x10\x00\x92\x01\x02\x00")
        b.send(reply)
        assert [key(m) for m in recv_all(a, 1)] == [key(reply)]
    finally:
        a.shutdown()
        b.shutdown()
    stats = hub.stats()
    assert stats["frames_received"] == len(frames) + 1
    assert stats["frames_forwarded"] == len(frames) + 1
    assert stats["frames_dropped"] == 0 and stats["bad_commands"] == 0


def test_three_clients_order_preserved_per_sender(hub):
    buses = [join(hub) for _ in range(3)]
    try:
        assert hub.wait_for_clients(3)
        n = 200
        for i in range(n):  # interleave the senders; data carries (sender, sequence)
            for s, bus in enumerate(buses):
                bus.send(can.Message(arbitration_id=0x180 + s, is_extended_id=(s == 2),
                                     data=bytes([s]) + i.to_bytes(2, "little")))
        for r, bus in enumerate(buses):
            got = recv_all(bus, 2 * n)
            assert len(got) == 2 * n
            for s in range(3):
                seq = [int.from_bytes(m.data[1:3], "little") for m in got if m.data[0] == s]
                if s == r:
                    assert seq == []
                else:
                    assert seq == list(range(n)), f"receiver {r}, sender {s}"
                    assert all(m.arbitration_id == 0x180 + s and m.is_extended_id == (s == 2)
                               for m in got if m.data[0] == s)
            assert_silent(bus, 0.05)
    finally:
        for bus in buses:
            bus.shutdown()
    wait_until_disconnected(hub)
    per_client = {c["name"]: c for c in hub.stats()["past_clients"]}
    assert len(per_client) == 3
    assert all(c["frames_in"] == n and c["frames_out"] == 2 * n for c in per_client.values())


def test_clients_join_and_leave_mid_run(hub):
    a, b = join(hub), join(hub)
    c = d = None
    try:
        assert hub.wait_for_clients(2)
        a.send(can.Message(arbitration_id=1, is_extended_id=False, data=b"\x01"))
        assert len(recv_all(b, 1)) == 1

        c = join(hub)  # joins mid-run: sees only what is sent after it joined
        assert hub.wait_for_clients(3)
        a.send(can.Message(arbitration_id=2, is_extended_id=False, data=b"\x02"))
        assert [m.arbitration_id for m in recv_all(c, 1)] == [2]
        assert [m.arbitration_id for m in recv_all(b, 1)] == [2]

        b.shutdown()  # leaves: the others carry on
        b = None
        wait_until_disconnected(hub, remaining=2)
        c.send(can.Message(arbitration_id=3, is_extended_id=True, data=b"\x03"))
        assert [m.arbitration_id for m in recv_all(a, 1)] == [3]

        d = join(hub)  # a newcomer after a departure
        assert hub.wait_for_clients(3)
        for i in range(20):
            a.send(can.Message(arbitration_id=0x10 + i, is_extended_id=False, data=b""))
        assert [m.arbitration_id for m in recv_all(c, 20)] == [0x10 + i for i in range(20)]
        assert [m.arbitration_id for m in recv_all(d, 20)] == [0x10 + i for i in range(20)]
    finally:
        for bus in (a, b, c, d):
            if bus is not None:
                bus.shutdown()
    assert hub.stats()["clients_total"] == 4


def test_malformed_input_is_ignored_or_dropped_and_others_carry_on(hub):
    a, b = join(hub), join(hub)
    bad = RawClient(hub.port)
    flood = RawClient(hub.port)
    try:
        bad.handshake()
        flood.handshake()
        assert hub.wait_for_clients(4)
        bad.send(b"garbage\r\n< send xyz 1 00 >< send 123 9 1 >< send 123 2 1 >< frob >"
                 b"< \xff\xfe >< >< send 123 1 100 >")
        bad.send(b"< send 0AA 2 de ad >")  # a valid frame after all that still goes through
        flood.send(b"< send " + b"1" * 10000)  # no closing '>': the hub drops this client
        assert flood.is_closed_by_peer()
        a.send(can.Message(arbitration_id=0x42, is_extended_id=False, data=b"ok"))

        got_b = recv_all(b, 2)
        assert sorted((m.arbitration_id, bytes(m.data)) for m in got_b) == [(0x042, b"ok"), (0x0AA, b"\xde\xad")]
        line = bad.read_until(b">")  # the misbehaving client still receives the bus
        assert line.startswith(b"< frame 042 ") and line.endswith(b" 6F6B >")
        stats = hub.stats()
        bad_stats = [c for c in stats["clients"] if c["bad_commands"]]
        assert len(bad_stats) == 1 and bad_stats[0]["bad_commands"] >= 7 and bad_stats[0]["frames_in"] == 1
        assert stats["clients_dropped"] == 1
    finally:
        a.shutdown()
        b.shutdown()
        bad.close()
        flood.close()


def test_slow_client_does_not_block_the_others():
    hub = SocketcandHub(port=0, join_settle=0.02, max_queue_bytes=16 * 1024, client_sndbuf=16 * 1024).start()
    stalled = RawClient(hub.port, rcvbuf=4096)
    a, b = join(hub), join(hub)
    try:
        stalled.handshake()  # then never reads again
        assert hub.wait_for_clients(3)
        n = 5000
        got: list[can.Message] = []
        reader = threading.Thread(target=lambda: got.extend(recv_all(b, n, timeout=15)))
        reader.start()  # b keeps up; the stalled client does not read at all
        t0 = time.monotonic()
        for i in range(n):
            a.send(can.Message(arbitration_id=0x200, is_extended_id=False, data=i.to_bytes(4, "little")))
            if i % 10 == 9:
                time.sleep(0.001)  # <= 10 frames/ms: faster than the 1 kHz loop (7/ms)
        reader.join()
        elapsed = time.monotonic() - t0
        assert [int.from_bytes(m.data, "little") for m in got] == list(range(n))
        assert elapsed < 10
        stats = hub.stats()
        stalled_stats = [c for c in stats["clients"] if c["drops"]]
        assert len(stalled_stats) == 1 and stalled_stats[0]["drops"] > 0
        assert stats["frames_dropped"] == stalled_stats[0]["drops"]
    finally:
        a.shutdown()
        b.shutdown()
        stalled.close()
        hub.stop()


def test_channels_are_separate_buses():
    hub = SocketcandHub(port=0, channels=None, join_settle=0.02).start()
    a0, b0, a1 = join(hub, "vcan0"), join(hub, "vcan0"), join(hub, "vcan1")
    try:
        assert hub.wait_for_clients(2, channel="vcan0") and hub.wait_for_clients(1, channel="vcan1")
        a0.send(can.Message(arbitration_id=0x10, is_extended_id=False, data=b"\x00"))
        assert len(recv_all(b0, 1)) == 1
        assert_silent(a1)
    finally:
        for bus in (a0, b0, a1):
            bus.shutdown()
        hub.stop()


def test_hub_stop_closes_clients_and_port():
    hub = SocketcandHub(port=0).start()
    port = hub.port
    raw = RawClient(port)
    assert raw.read_until(b">") == b"< hi >"
    hub.stop()
    assert raw.is_closed_by_peer()
    raw.close()
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()


# ----------------------------------------------------------------- slcan endpoint

@pytest.fixture
def slcan_pair():
    """(slcan client, virtual peer, endpoint): the client's pty bridged to a virtual bus."""
    channel = f"slcan-test-{os.getpid()}-{time.monotonic_ns()}"
    bridged = can.Bus(interface="virtual", channel=channel)
    peer = can.Bus(interface="virtual", channel=channel)
    endpoint = SlcanEndpoint(bridged).start()
    client = can.Bus(interface="slcan", channel=endpoint.device_path, sleep_after_open=0, bitrate=500000)
    yield client, peer, endpoint
    client.shutdown()
    endpoint.stop()
    bridged.shutdown()
    peer.shutdown()


def test_slcan_client_through_pty_endpoint(slcan_pair):
    client, peer, endpoint = slcan_pair
    assert client.get_version(2) == (10, 13)
    assert client.get_serial_number(2) == "HIL0"
    assert endpoint.bitrate == 500000 and endpoint.is_open

    frames = sample_frames() + [
        can.Message(arbitration_id=0x701, is_extended_id=False, is_remote_frame=True, dlc=1),
        can.Message(arbitration_id=0x1234567, is_extended_id=True, is_remote_frame=True, dlc=8),
    ]
    for msg in frames:  # slcan client -> pty -> endpoint -> virtual bus
        client.send(msg)
    got = recv_all(peer, len(frames))
    assert [(key(m), m.is_remote_frame) for m in got] == [(key(m), m.is_remote_frame) for m in frames]

    for msg in frames:  # virtual bus -> endpoint -> pty -> slcan client
        peer.send(msg)
    got = recv_all(client, len(frames))
    assert [(key(m), m.is_remote_frame) for m in got] == [(key(m), m.is_remote_frame) for m in frames]
    # the endpoint's counters are bumped just after the frame went through: allow it a moment
    deadline = time.monotonic() + 2
    while endpoint.frames_from_bus < len(frames) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert (endpoint.frames_to_bus, endpoint.frames_from_bus, endpoint.frames_dropped) == (len(frames), len(frames), 0)


def test_slcan_fd_frames(slcan_pair):
    client, peer, _ = slcan_pair
    msg = can.Message(arbitration_id=0x123, is_extended_id=False, is_fd=True, bitrate_switch=True, data=bytes(range(12)))
    client.send(msg)
    got = recv_all(peer, 1)
    assert len(got) == 1 and got[0].is_fd and got[0].bitrate_switch and bytes(got[0].data) == bytes(range(12))
    peer.send(can.Message(arbitration_id=0x1FFFFFFF, is_extended_id=True, is_fd=True, data=bytes(64)))
    got = recv_all(client, 1)
    assert len(got) == 1 and got[0].is_fd and got[0].is_extended_id and bytes(got[0].data) == bytes(64)


def test_slcan_raw_commands_on_the_pty():
    peer_channel = f"slcan-raw-{os.getpid()}"
    bridged = can.Bus(interface="virtual", channel=peer_channel)
    peer = can.Bus(interface="virtual", channel=peer_channel)
    endpoint = SlcanEndpoint(bridged, version="0102", serial_number="AB12").start()
    fd = os.open(endpoint.device_path, os.O_RDWR | os.O_NOCTTY)

    def cmd(text: str) -> bytes:
        os.write(fd, text.encode() + b"\r")
        out = b""
        deadline = time.monotonic() + 2
        while not out.endswith((b"\r", b"\a")) and time.monotonic() < deadline:
            if select.select([fd], [], [], 0.05)[0]:
                out += os.read(fd, 100)
        return out

    def read_line() -> bytes:
        out = b""
        deadline = time.monotonic() + 2
        while not out.endswith(b"\r") and time.monotonic() < deadline:
            if select.select([fd], [], [], 0.05)[0]:
                out += os.read(fd, 1)
        return out

    try:
        assert cmd("V") == b"V0102\r" and cmd("v") == b"v0102\r" and cmd("N") == b"NAB12\r"
        assert cmd("t1231AA") == b"\a"        # channel closed
        assert cmd("S6") == b"\r" and endpoint.bitrate == 500000
        assert cmd("S42") == b"\a" and cmd("Q") == b"\a" and cmd("t12") == b"\a"
        assert cmd("L") == b"\r" and cmd("t1231AA") == b"\a"  # listen-only
        assert cmd("C") == b"\r" and cmd("O") == b"\r"
        assert cmd("S4") == b"\a"              # bitrate only while closed
        assert cmd("F") == b"F00\r"
        assert cmd("t1232BEEF") == b"z\r" and cmd("T1ABCDEF00") == b"Z\r" and cmd("r7FF3") == b"z\r"
        got = recv_all(peer, 3)
        assert [(m.arbitration_id, m.is_extended_id, m.is_remote_frame, bytes(m.data)) for m in got] == [
            (0x123, False, False, b"\xbe\xef"), (0x1ABCDEF0, True, False, b""), (0x7FF, False, True, b"")]
        peer.send(can.Message(arbitration_id=0x55, is_extended_id=False, data=b"\x01\x02"))
        assert read_line() == b"t05520102\r"
        assert cmd("Z1") == b"\a"             # timestamps only while closed
        assert endpoint.bad_commands == 7
    finally:
        os.close(fd)
        endpoint.stop()
        bridged.shutdown()
        peer.shutdown()


def test_slcan_endpoint_drops_when_nobody_reads_the_pty():
    channel = f"slcan-drop-{os.getpid()}"
    bridged = can.Bus(interface="virtual", channel=channel)
    peer = can.Bus(interface="virtual", channel=channel)
    endpoint = SlcanEndpoint(bridged).start()
    fd = os.open(endpoint.device_path, os.O_RDWR | os.O_NOCTTY)
    try:
        os.write(fd, b"O\r")
        deadline = time.monotonic() + 2
        while not endpoint.is_open and time.monotonic() < deadline:
            time.sleep(0.01)
        n = 3000  # ~70 kB of slcan lines, far more than the pty buffers; fd is not read
        for i in range(n):
            peer.send(can.Message(arbitration_id=0x100, is_extended_id=False, data=i.to_bytes(8, "little")))
        deadline = time.monotonic() + 5
        while endpoint.frames_from_bus + endpoint.frames_dropped < n and time.monotonic() < deadline:
            time.sleep(0.01)
        assert endpoint.frames_from_bus + endpoint.frames_dropped == n  # the bridge never stalled
        assert endpoint.frames_dropped > 0
        # the reader now catches up: whole lines only, then F reports the overrun
        received = b""
        while select.select([fd], [], [], 0.2)[0]:
            received += os.read(fd, 65536)
        assert received.endswith(b"\r") and received[:-1].split(b"\r")[1].startswith(b"t1008")
        assert all(len(line) == 21 for line in received[:-1].split(b"\r")[1:])
        os.write(fd, b"F\r")
        reply = b""
        while not reply.endswith(b"\r") and select.select([fd], [], [], 1)[0]:
            reply += os.read(fd, 100)
        assert reply == b"F08\r"
    finally:
        os.close(fd)
        endpoint.stop()
        bridged.shutdown()
        peer.shutdown()


def test_slcan_codec_round_trip():
    for msg in sample_frames():
        line = slcan_format(msg)
        back = slcan_parse(line)
        assert key(back) == key(msg)
    assert slcan_format(can.Message(is_error_frame=True)) is None


# ----------------------------------------------------------------- vcan tier

def _vcan_available(name: str = "vcan0") -> str | None:
    """None when `name` is usable by python-can's socketcan interface, else the reason
    (the vcan tier, .ci/vcan, brings vcan0 and vcan1 up)."""
    from conftest import socketcan_unavailable

    return socketcan_unavailable(name)


@pytest.mark.vcan
def test_vcan_tier_socketcan_on_vcan0():
    reason = _vcan_available()
    if reason is not None:
        print(f"vcan tier skipped: {reason}")
        pytest.skip(f"vcan tier: {reason}")
    a = can.Bus(interface="socketcan", channel="vcan0")
    b = can.Bus(interface="socketcan", channel="vcan0")
    try:
        frames = sample_frames()
        for msg in frames:
            a.send(msg)
        assert [key(m) for m in recv_all(b, len(frames))] == [key(m) for m in frames]
    finally:
        a.shutdown()
        b.shutdown()


# ----------------------------------------------------------------- hosted bus (hil-host)
def test_hosted_bus_is_a_member_of_its_own_hub():
    # The rig-hosted topology: the hosting process is on the bus through python-can, the
    # others join with python-can's socketcand client; every frame reaches every other
    # member, in order, and no member gets its own frames back.
    import queue

    from redundant_hil.protocol.socketcand_hub import HostedBus

    host = HostedBus(channel=CHANNEL, port=0)
    got, outbox, stop = [], queue.Queue(), threading.Event()

    def own_the_bus() -> None:  # the hub runs inside recv: one thread owns the bus
        while not stop.is_set():
            while not outbox.empty():
                host.send(outbox.get())
            msg = host.recv(0.01)
            if msg is not None:
                got.append(msg)

    owner = threading.Thread(target=own_the_bus)
    owner.start()
    a = b = None
    try:
        a, b = can.Bus(interface="socketcand", host="127.0.0.1", port=host.port, channel=CHANNEL), \
            can.Bus(interface="socketcand", host="127.0.0.1", port=host.port, channel=CHANNEL)
        assert host.hub.wait_for_clients(2)
        frames = sample_frames()
        for msg in frames:
            a.send(msg)
        assert [key(m) for m in recv_all(b, len(frames))] == [key(m) for m in frames]
        deadline = time.monotonic() + 2.0
        while len(got) < len(frames) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert [key(m) for m in got] == [key(m) for m in frames]
        assert all(m.is_rx and m.channel == CHANNEL for m in got)
        for msg in frames:
            outbox.put(msg)
        for client in (a, b):
            assert [key(m) for m in recv_all(client, len(frames))] == [key(m) for m in frames]
        assert_silent(a, 0.05)
        assert len(got) == len(frames)  # the host does not hear itself
        with pytest.raises(can.CanOperationError, match="classic CAN data frames"):
            host.send(can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=2))
        with pytest.raises(can.CanOperationError, match="classic CAN data frames"):
            host.send(can.Message(arbitration_id=0x123, is_fd=True, data=bytes(12)))
    finally:
        stop.set()
        owner.join(5)
        for client in (a, b):
            if client is not None:
                client.shutdown()
    t0 = time.monotonic()
    assert host.recv(0.05) is None  # nobody sends: recv times out, as any python-can bus
    assert 0.04 <= time.monotonic() - t0 < 1.0
    host.shutdown()
    assert host.hub.stats()["frames_dropped"] == 0


def test_hosted_bus_is_a_python_can_interface():
    assert "hil-host" in can.VALID_INTERFACES
    from redundant_hil.tools.crossprocess import free_tcp_port

    port = free_tcp_port()
    bus = can.Bus(interface="hil-host", channel=CHANNEL, host="127.0.0.1", port=port)
    try:
        assert bus.port == port and "hil-host" in bus.channel_info
    finally:
        bus.shutdown()
