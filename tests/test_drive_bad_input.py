"""Bad input never crashes the drive and never changes its state; counters show it."""
import random
import time

import can

from redundant_hil.drive.testing import DriveHarness
from redundant_hil.protocol import cia301
from redundant_hil.protocol.cia301 import NmtCommand, NmtState
from redundant_hil.protocol.cia402 import State402 as S

NODE = 8


def enabled():
    h = DriveHarness(node_id=NODE)
    h.enable()
    h.cycle(0x0F, 300)
    return h


def test_rpdo_wrong_length_is_ignored_with_emcy_8210():
    h = enabled()
    command = h.drive.command_torque_nm
    for data in (b"\x0f\x00\x10", b"\x0f\x00\x10\x27\x00", b"", bytes(8)):
        out = h.send(cia301.frame(0x200 + NODE, data))
        emcy = [cia301.decode_emcy(m) for m in out if m.arbitration_id == 0x80 + NODE]
        assert [e.error_code for e in emcy] == [0x8210]
        h.sync()
        assert h.drive.command_torque_nm == command
        assert h.drive.state is S.OPERATION_ENABLED
    assert h.drive.counters.rpdo_bad_length == 4


def test_nmt_addressed_to_another_node_is_ignored():
    h = enabled()
    for command in NmtCommand:
        h.nmt(command, node_id=NODE + 1)
    assert h.drive.nmt_state is NmtState.OPERATIONAL
    assert h.drive.state is S.OPERATION_ENABLED
    assert h.drive.counters.nmt_other_node == len(NmtCommand)
    h.send(cia301.frame(0, b"\x81"))            # wrong length
    h.send(cia301.frame(0, b"\x55\x00"))        # unknown command
    assert h.drive.nmt_state is NmtState.OPERATIONAL


def test_protocol_decoders_raise_clear_errors():
    import pytest
    with pytest.raises(cia301.FrameError, match="2 data bytes"):
        cia301.decode_nmt(cia301.frame(0, b"\x01"))
    with pytest.raises(cia301.FrameError, match="unknown NMT command"):
        cia301.decode_nmt(cia301.frame(0, b"\x07\x00"))
    with pytest.raises(cia301.FrameError, match="0 or 1"):
        cia301.decode_sync(cia301.frame(0x80, b"\x01\x02"))
    with pytest.raises(cia301.FrameError, match="8 data bytes"):
        cia301.decode_emcy(cia301.frame(0x81, b"\x01"))
    from redundant_hil.protocol.pdo import decode_tpdo1
    with pytest.raises(cia301.FrameError, match="mapping needs 8"):
        decode_tpdo1(b"\x00" * 7)


def _garbage(rng: random.Random) -> can.Message:
    """A random frame that is not a valid command to this node."""
    while True:
        kind = rng.random()
        n = rng.randint(0, 8)
        data = bytes(rng.getrandbits(8) for _ in range(n))
        if kind < 0.05:
            return can.Message(arbitration_id=rng.getrandbits(29), data=data, is_extended_id=True)
        if kind < 0.08:
            return can.Message(arbitration_id=rng.getrandbits(11), is_remote_frame=True,
                               dlc=n, is_extended_id=False)
        if kind < 0.10:
            return can.Message(is_error_frame=True, arbitration_id=0, is_extended_id=False)
        if kind < 0.12:
            return can.Message(arbitration_id=0x200 + NODE, is_fd=True, is_extended_id=False,
                               data=bytes(rng.getrandbits(8) for _ in range(64)))
        if kind < 0.30:     # aimed at this node's own identifiers
            cob = rng.choice((0x000, 0x080, 0x200 + NODE, 0x600 + NODE, 0x700 + NODE,
                              0x300 + NODE))
        else:
            cob = rng.getrandbits(11)
        if cob == 0x000 and n == 2:
            continue                    # might be a valid NMT command
        if cob == 0x080 and n <= 1:
            continue                    # a valid SYNC
        if cob == 0x200 + NODE and n == 4:
            continue                    # a valid RPDO
        if cob == 0x600 + NODE and n == 8 and data[0] & 0xE0 in (0x00, 0x20):
            continue                    # an SDO download could legally change parameters
        return can.Message(arbitration_id=cob, data=data, is_extended_id=False)


def test_garbage_at_full_bus_rate_for_three_seconds():
    """~8000 frames/s (1 Mbit/s bus) of garbage for 3 simulated seconds, 1 kHz cycle."""
    rng = random.Random(2024)
    h = enabled()
    c = h.drive.counters
    tpdo_before = c.tpdo_sent
    frames_per_cycle = 8
    cycles = 3000
    wall = time.perf_counter()
    n_garbage = 0
    for _ in range(cycles):
        for _ in range(frames_per_cycle):
            h.send(_garbage(rng))
            n_garbage += 1
        h.cycle(0x0F, 300)
    wall = time.perf_counter() - wall
    assert wall < 3.0
    assert h.drive.state is S.OPERATION_ENABLED
    assert h.drive.nmt_state is NmtState.OPERATIONAL
    assert h.drive.command_torque_nm == h.drive.config.rated_torque_nm * 0.3
    assert c.tpdo_sent == tpdo_before + cycles
    shown = (c.rx_garbage + c.rx_not_for_me + c.rx_extended_or_remote + c.nmt_other_node
             + c.sdo_requests)
    assert shown == n_garbage
    assert c.rx_garbage > 500 and c.rx_extended_or_remote > 1000 and c.rx_not_for_me > 10000
    assert c.rpdo_bad_length > 100 and c.sync_bad_length > 100


def test_random_sdo_requests_never_raise():
    rng = random.Random(7)
    h = DriveHarness(node_id=NODE)
    for _ in range(3000):
        data = bytes(rng.getrandbits(8) for _ in range(8))
        index = rng.choice((0x6040, 0x1A00, 0x1600, 0x1800, 0x1016, 0x6060, 0x1008,
                            rng.getrandbits(16)))
        data = data[:1] + index.to_bytes(2, "little") + bytes([rng.randint(0, 9)]) + data[4:]
        h.send(cia301.frame(0x600 + NODE, data))
    assert h.drive.counters.sdo_requests == 3000
    h.nmt(NmtCommand.RESET_NODE)
    h.enable()


def test_frames_outside_cob_ids_handled_only_count_as_on_frame_for_others_does():
    """The rig routes frames by COB-ID (tools.rig): for every 11-bit identifier outside
    cob_ids_handled, on_message answers nothing and changes nothing but the counters that
    on_frame_for_others changes; the set follows SDO writes (a consumed heartbeat)."""
    for consumers in ((), ((127, 100),)):
        routed, full = (DriveHarness(node_id=NODE, heartbeat_consumer=consumers) for _ in range(2))
        for h in (routed, full):
            h.enable()
        handled = full.drive.cob_ids_handled
        assert {0x000, 0x080, 0x200 + NODE, 0x600 + NODE} <= handled
        assert (0x700 + 127 in handled) is bool(consumers)
        for cob in range(0x800):
            if cob in handled:
                continue
            assert full.send(cia301.frame(cob, b"\x05")) == []
            routed.drive.on_frame_for_others(full.now_s)
        assert routed.drive.counters == full.drive.counters
        assert full.drive.counters.rx_not_for_me >= 0x800 - len(handled)
    changed = []
    full.drive.on_cob_ids_changed = lambda: changed.append(True)
    full.sdo_write(0x1016, 1, (126 << 16 | 50).to_bytes(4, "little"))
    assert changed and 0x700 + 126 in full.drive.cob_ids_handled
