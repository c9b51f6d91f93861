"""Injectable faults: each behaves as specified, deterministically."""
import pytest

from redundant_hil.drive import FAULT_KINDS
from redundant_hil.drive.testing import DriveHarness
from redundant_hil.protocol import cia301, cia402
from redundant_hil.protocol.cia402 import State402 as S
from redundant_hil.protocol.pdo import decode_tpdo1


def enabled(**kw):
    kw.setdefault("node_id", 6)
    kw.setdefault("torque_bandwidth_hz", 1e5)
    kw.setdefault("torque_slew_nm_per_s", 1e6)
    h = DriveHarness(**kw)
    h.enable()
    for _ in range(3):
        h.cycle(0x0F, 800)
    return h


def test_power_loss_is_silent_and_recovers_with_bootup():
    h = enabled(heartbeat_producer_ms=10)
    h.drive.inject_fault("power_loss")
    n = len(h.sent)
    for _ in range(20):
        h.cycle(0x0F, 800)
        h.send(cia301.sdo_upload_request(6, 0x1000, 0))
    assert len(h.sent) == n                              # not a single frame
    assert h.drive.advance(1e-4) == 0.0
    assert h.drive.counters.rx_while_powered_off >= 40
    h.drive.clear_fault("power_loss")
    assert bytes(h.sent[-1].data) == b"\x00" and h.sent[-1].arbitration_id == 0x706
    assert h.drive.state is S.SWITCH_ON_DISABLED
    assert h.drive.nmt_state is cia301.NmtState.PRE_OPERATIONAL


@pytest.mark.parametrize("code, register_bit", [(0x2310, 0x02), (0x4310, 0x08), (0x7305, 0x20)])
def test_internal_fault_emcy_and_fault_state(code, register_bit):
    h = enabled(fault_reaction_option=0)
    h.drive.inject_fault("internal", code=code)
    assert h.drive.state is S.FAULT
    emcy = cia301.decode_emcy(h.frames(0x86)[-1])
    assert emcy.error_code == code
    assert emcy.error_register & 0x01 and emcy.error_register & register_bit
    assert h.drive.read_object(0x603F) == code
    assert h.drive.read_object(0x1001) == emcy.error_register
    h.sync()
    assert cia402.decode_statusword(h.tpdo1().statusword) is S.FAULT
    h.drive.clear_fault("internal")
    h.cycle(0, 0)
    h.cycle(0x80, 0)
    assert h.drive.state is S.SWITCH_ON_DISABLED
    assert cia301.decode_emcy(h.frames(0x86)[-1]).error_code == 0x0000     # error reset


def test_torque_loss_is_silent():
    h = enabled()
    h.drive.inject_fault("torque_loss")
    out = h.cycle(0x0F, 800)
    assert max(h.last_torques_nm) == 0.0                 # nothing reaches the mesh
    h.sync()
    t = h.tpdo1()
    assert t.torque_actual_permille == 800               # 0x6077 still reports the command
    assert cia402.decode_statusword(t.statusword) is S.OPERATION_ENABLED
    assert not [m for m in out if m.arbitration_id == 0x86]
    h.drive.clear_fault("torque_loss")
    h.cycle(0x0F, 800)
    assert min(h.last_torques_nm) > 0.7


def test_torque_stuck_freezes_output_while_enabled():
    h = enabled()
    h.drive.inject_fault("torque_stuck")
    for target in (0, -500, 1000):
        h.cycle(0x0F, target)
        assert h.last_torques_nm == [pytest.approx(0.8)] * 10
    h.sync()
    assert h.tpdo1().torque_actual_permille == 800       # reports the frozen value
    h.cycle(0x06, 0)                                     # shutdown cuts the power stage
    assert h.drive.advance(1e-4) == 0.0
    h.drive.clear_fault("torque_stuck")


def test_encoder_frozen():
    h = enabled()
    h.drive.set_encoder(100)
    h.sync()
    h.drive.inject_fault("encoder_frozen")
    for k in range(5):
        h.drive.set_encoder(100 + 10 * k)
        h.sync()
    assert h.tpdo1().position_actual_counts == 100
    assert h.drive.read_object(0x606C) == 0
    h.drive.clear_fault("encoder_frozen")
    assert h.drive.read_object(0x6064) == 140


def lost_pattern(seed, probability=0.3, n=200):
    h = enabled()
    h.drive.inject_fault("tpdo_loss", probability=probability, seed=seed)
    pattern = []
    for _ in range(n):
        pattern.append(bool([m for m in h.sync() if m.arbitration_id == 0x186]))
    return pattern, h


def test_tpdo_loss_probability_and_determinism():
    a, h = lost_pattern(seed=11)
    b, _ = lost_pattern(seed=11)
    c, _ = lost_pattern(seed=12)
    assert a == b and a != c
    lost = a.count(False)
    assert 30 < lost < 90                               # ~60 of 200
    assert h.drive.counters.tpdo_dropped == lost
    all_lost, _ = lost_pattern(seed=1, probability=1.0, n=20)
    assert not any(all_lost)


def test_tpdo_delay_in_sync_periods():
    h = enabled()
    h.drive.inject_fault("tpdo_delay", delay_syncs=2)
    positions = []
    for k in range(6):
        h.drive.set_encoder(k)
        out = h.sync()
        positions.append([decode_tpdo1(m.data).position_actual_counts
                          for m in out if m.arbitration_id == 0x186])
    assert positions == [[], [], [0], [1], [2], [3]]
    h.drive.clear_fault("tpdo_delay")
    h.drive.set_encoder(9)
    assert h.tpdo1().position_actual_counts == 3
    h.sync()
    assert h.tpdo1().position_actual_counts == 9


def test_babbling_floods_the_chosen_identifier():
    h = enabled()
    h.drive.inject_fault("babbling", cob_id=0x001, frames_per_cycle=25)
    for _ in range(4):
        h.sync()
    assert len(h.frames(0x001)) == 100
    assert h.drive.counters.babble_frames_sent == 100
    h.drive.clear_fault("babbling")
    h.sync()
    assert len(h.frames(0x001)) == 100


def test_fault_scheduled_at_a_given_time():
    h = enabled()
    h.drive.inject_fault("torque_loss", at_s=h.now_s + 0.0025)
    h.cycle(0x0F, 800)
    h.cycle(0x0F, 800)
    assert "torque_loss" not in h.drive.active_faults
    h.cycle(0x0F, 800)
    assert "torque_loss" in h.drive.active_faults
    h.cycle(0x0F, 800)
    assert max(h.last_torques_nm) == 0.0


def test_bad_fault_requests_are_clear_errors():
    h = enabled()
    with pytest.raises(ValueError, match="unknown fault kind"):
        h.drive.inject_fault("gremlins")
    with pytest.raises(ValueError, match="internal fault code"):
        h.drive.inject_fault("internal", code=0x1234)
    with pytest.raises(ValueError, match="probability"):
        h.drive.inject_fault("tpdo_loss", probability=1.5)
    with pytest.raises(ValueError, match="cob_id"):
        h.drive.inject_fault("babbling")
    with pytest.raises(ValueError, match="no parameters"):
        h.drive.inject_fault("torque_loss", amount=3)
    assert set(FAULT_KINDS) == {"power_loss", "internal", "torque_loss", "torque_stuck",
                                "encoder_frozen", "tpdo_loss", "tpdo_delay", "babbling"}
    assert h.drive.state is S.OPERATION_ENABLED
