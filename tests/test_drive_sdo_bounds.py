"""The drive's SDO server bounded and exact to CiA 301 (drive/sdo_server.py), its EMCY
inhibit time (0x1015) and bounded logs; a stock client's block transfers work."""
from __future__ import annotations

import struct
import uuid

import can
import canopen
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from redundant_hil.drive import DriveConfig, EmulatedDrive, ServeThread, bus_sender
from redundant_hil.drive.emulated import EMCY_LOG_LENGTH, EMCY_PENDING_CODES
from redundant_hil.drive.testing import DriveHarness
from redundant_hil.protocol import cia301
from redundant_hil.protocol.cia402 import State402 as S
from redundant_hil.protocol.od import EDS_PATH

NODE = 5
RX, TX = 0x600 + NODE, 0x580 + NODE


@pytest.fixture
def h():
    h = DriveHarness(node_id=NODE)
    h.enable()
    h.cycle(0x0F, 50)
    return h


def sdo(h, *data) -> list[cia301.SdoResponse]:
    return [m for m in h.send(cia301.frame(RX, bytes(data).ljust(8, b"\0"))) if m.arbitration_id == TX]


def abort_code(msgs) -> int:
    assert len(msgs) == 1 and msgs[0].data[0] == 0x80, msgs
    return struct.unpack_from("<L", msgs[0].data, 4)[0]


def test_segmented_download_is_limited_to_the_objects_size(h):
    # 0x6072 max torque: UNSIGNED16. A segmented download without a size, then segments.
    assert sdo(h, 0x20, 0x72, 0x60, 0)[0].data[0] == 0x60
    assert sdo(h, 0x00 | (5 << 1), 0x10, 0x27)[0].data[0] == 0x20   # 2 bytes, toggle 0
    out = sdo(h, 0x10, 1, 2, 3, 4, 5, 6, 7)                           # 7 more: too long
    assert abort_code(out) == 0x06070012
    assert h.drive._sdo.buffered_bytes == 0 and not h.drive._sdo.in_progress
    assert abort_code(sdo(h, 0x00, 1, 2, 3)) == 0x05040001              # the transfer is over
    for _ in range(1000):                                              # a hostile stream of segments
        sdo(h, 0x00, *range(7))
    assert h.drive._sdo.buffered_bytes == 0


def test_a_sized_download_longer_than_the_object_is_refused_at_initiate(h):
    assert abort_code(sdo(h, 0x21, 0x72, 0x60, 0, 100, 0, 0, 0)) == 0x06070012


def test_download_initiate_to_a_missing_object_is_aborted_at_once(h):
    assert abort_code(sdo(h, 0x21, 0xFF, 0x7F, 0, 100, 0, 0, 0)) == 0x06020000
    assert abort_code(sdo(h, 0x20, 0xFF, 0x7F, 0)) == 0x06020000
    assert abort_code(sdo(h, 0xC2, 0xFF, 0x7F, 0, 4, 0, 0, 0)) == 0x06020000   # block download
    assert abort_code(sdo(h, 0x20, 0x41, 0x60, 0)) == 0x06010002                 # read-only statusword


def test_a_toggle_error_aborts_and_ends_the_transfer(h):
    r = sdo(h, 0x40, 0x08, 0x10, 0)                    # device name: segmented upload
    assert r[0].data[0] == 0x41
    assert abort_code(sdo(h, 0x70)) == 0x05030000      # toggle 1 first
    assert abort_code(sdo(h, 0x60)) == 0x05040001      # no transfer left


def test_a_segment_after_the_end_is_answered_with_an_abort(h):
    size = struct.unpack_from("<L", sdo(h, 0x40, 0x08, 0x10, 0)[0].data, 4)[0]
    got, toggle = b"", 0
    while True:
        r = sdo(h, 0x60 | toggle)[0].data
        got += r[1:8 - ((r[0] >> 1) & 7)]
        toggle ^= 0x10
        if r[0] & 1:
            break
    assert got == b"redundant-hil emulated drive" and len(got) == size
    assert abort_code(sdo(h, 0x60 | toggle)) == 0x05040001
    assert abort_code(sdo(h, 0x00)) == 0x05040001


def test_emcy_inhibit_time_bounds_an_emcy_flood_and_logs_are_ring_buffers(h):
    d = h.drive
    assert d.read_object(0x1015, 0) == 10                # 1 ms by default
    before = d.counters.emcy_sent
    for _ in range(2000):                                # bad RPDO lengths, all at one instant
        h.send(cia301.frame(0x200 + NODE, b"\x0f"))
    assert d.counters.emcy_sent - before <= 1
    assert len(d._emcy_pending) <= EMCY_PENDING_CODES
    h.tick(0.002)                                        # the held-back EMCY goes out after 1 ms
    assert d.counters.emcy_sent - before <= 2 and not d._emcy_pending
    assert sdo(h, 0x2B, 0x15, 0x10, 0, 0, 0)[0].data[0] == 0x60   # inhibit 0: every EMCY at once
    before = d.counters.emcy_sent
    for _ in range(3 * EMCY_LOG_LENGTH):
        h.send(cia301.frame(0x200 + NODE, b"\x0f"))
    assert d.counters.emcy_sent - before == 3 * EMCY_LOG_LENGTH
    assert len(d.emcy_log) == EMCY_LOG_LENGTH and d.read_object(0x1003, 0) <= 8
    h.cycle(0x0F, 50)
    assert d.state is S.OPERATION_ENABLED


@pytest.fixture
def client():
    channel = f"sdo-block-{uuid.uuid4().hex}"
    drive_bus = can.Bus(interface="virtual", channel=channel)
    drive = EmulatedDrive(DriveConfig(node_id=NODE, heartbeat_producer_ms=0), bus_sender(drive_bus))
    server = ServeThread(drive_bus, [drive]).start()
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    node = network.add_node(NODE, str(EDS_PATH))
    try:
        yield node, drive
    finally:
        network.disconnect()
        server.stop()
        drive_bus.shutdown()


def test_a_stock_clients_block_and_segmented_transfers_work(client):
    node, drive = client
    with node.sdo.open(0x1008, 0, "rb", block_transfer=True) as fh:
        assert fh.read() == b"redundant-hil emulated drive"
    with node.sdo.open(0x6072, 0, "rb", block_transfer=True) as fh:
        assert len(fh.read()) == 2
    with node.sdo.open(0x6072, 0, "wb", size=2, block_transfer=True) as fh:
        fh.write(struct.pack("<H", 1234))
    assert drive.read_object(0x6072, 0) == 1234
    node.sdo.download(0x6072, 0, struct.pack("<H", 999), force_segment=True)
    assert node.sdo.upload(0x6072, 0) == struct.pack("<H", 999)
    with pytest.raises(canopen.SdoAbortedError) as err:
        with node.sdo.open(0x6072, 0, "wb", size=40, block_transfer=True) as fh:
            fh.write(bytes(40))
    assert err.value.code == 0x06070012


MAX_OBJECT = 64  # the largest object of the drive's dictionary, in bytes


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(st.lists(st.one_of(
    st.binary(min_size=8, max_size=8),
    st.tuples(st.sampled_from([0x00, 0x10, 0x20, 0x21, 0x40, 0x60, 0x70, 0x80, 0xA0, 0xA3, 0xA2, 0xA1, 0xC0, 0xC2, 0xC1, 0x81, 0x85]),
              st.sampled_from([(0x08, 0x10, 0), (0x72, 0x60, 0), (0xFF, 0x7F, 0), (0x18, 0x10, 1), (0x15, 0x10, 0)]),
              st.binary(min_size=4, max_size=4)).map(lambda t: bytes([t[0], *t[1]]) + t[2]),
), max_size=60))
def test_any_sdo_frame_sequence_is_answered_bounded_and_harmless(h, frames):
    for data in frames:
        out = h.send(cia301.frame(RX, data))
        for m in out:
            if m.arbitration_id == TX:
                assert len(m.data) == 8
        assert h.drive._sdo.buffered_bytes <= MAX_OBJECT + 7
    sdo(h, 0x80)  # end whatever is in progress
    r = h.sdo_read(0x6041, 0)
    assert r.kind == "upload" and len(r.data) == 2
    h.cycle(0x0F, 3)
