"""The zero-copy in-process bus plugin (python-can interface ``hil-lockstep``)."""
import threading
import time

import can
import pytest

from redundant_hil.protocol.lockstep_bus import INTERFACE_NAME


def _bus(channel, **kw):
    return can.Bus(interface=INTERFACE_NAME, channel=channel, **kw)


def test_frames_reach_every_peer_in_order_but_not_the_sender():
    a, b, c = _bus("t-order"), _bus("t-order"), _bus("t-order")
    try:
        for i in range(5):
            a.send(can.Message(arbitration_id=0x180 + i, data=bytes([i]), is_extended_id=False))
        for peer in (b, c):
            got = [peer.recv(0.0) for _ in range(5)]
            assert [m.arbitration_id for m in got] == [0x180 + i for i in range(5)]
            assert peer.recv(0.0) is None
        assert a.recv(0.0) is None
        other = _bus("t-other")
        try:
            assert other.recv(0.0) is None  # channels are separate
        finally:
            other.shutdown()
    finally:
        for x in (a, b, c):
            x.shutdown()


def test_filters_and_receive_own_messages():
    a = _bus("t-filter", receive_own_messages=True)
    b = _bus("t-filter", can_filters=[{"can_id": 0x181, "can_mask": 0x7FF}])
    try:
        a.send(can.Message(arbitration_id=0x182, data=b"", is_extended_id=False))
        a.send(can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False))
        assert b.recv(0.1).arbitration_id == 0x181  # BusABC.recv skips the filtered-out 0x182
        assert b.recv(0.01) is None
        assert a.recv(0.0).arbitration_id == 0x182
    finally:
        a.shutdown()
        b.shutdown()


def test_blocking_recv_wakes_on_a_frame_and_times_out_without_one():
    a, b = _bus("t-block"), _bus("t-block")
    try:
        t0 = time.monotonic()
        assert b.recv(0.05) is None
        assert time.monotonic() - t0 >= 0.045
        timer = threading.Timer(0.05, lambda: a.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)))
        timer.start()
        t0 = time.monotonic()
        msg = b.recv(2.0)
        assert msg is not None and msg.arbitration_id == 0x80
        assert time.monotonic() - t0 < 1.0
        timer.join()
    finally:
        a.shutdown()
        b.shutdown()


def test_closed_bus_raises():
    a = _bus("t-closed")
    a.shutdown()
    with pytest.raises(can.CanOperationError):
        a.send(can.Message(arbitration_id=1, data=b""))
    with pytest.raises(can.CanOperationError):
        a.recv(0.0)


def test_a_tap_sees_every_frame_with_its_sender_in_send_order():
    from redundant_hil.protocol.lockstep_bus import add_tap, open_pair, remove_tap

    channel = "tap-test"
    a, b = open_pair(channel)
    seen = []

    def tap(msg, sender):
        seen.append((msg.arbitration_id, sender))

    add_tap(channel, tap)
    try:
        a.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        b.send(can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False))
        remove_tap(channel, tap)
        a.send(can.Message(arbitration_id=0x201, data=b"\x02", is_extended_id=False))
    finally:
        a.shutdown()
        b.shutdown()
    assert seen == [(0x080, a), (0x181, b)]
