"""Cyclic synchronous torque: SYNC semantics, torque loop, limits, encoder, NMT, heartbeat."""
import math
import random

import numpy as np
import pytest

from redundant_hil.drive.testing import DriveHarness
from redundant_hil.protocol import cia301, units
from redundant_hil.protocol.cia301 import NmtCommand, NmtState
from redundant_hil.protocol.cia402 import State402 as S


def test_bootup_and_nmt_states():
    h = DriveHarness(node_id=7)
    boot = h.sent[0]
    assert boot.arbitration_id == 0x707 and bytes(boot.data) == b"\x00"
    assert h.drive.nmt_state is NmtState.PRE_OPERATIONAL
    h.nmt(NmtCommand.START)
    assert h.drive.nmt_state is NmtState.OPERATIONAL
    h.nmt(NmtCommand.ENTER_PRE_OPERATIONAL)
    assert h.drive.nmt_state is NmtState.PRE_OPERATIONAL
    h.nmt(NmtCommand.STOP)
    assert h.drive.nmt_state is NmtState.STOPPED
    out = h.nmt(NmtCommand.RESET_COMMUNICATION)
    assert [bytes(m.data) for m in out if m.arbitration_id == 0x707] == [b"\x00"]
    assert h.drive.nmt_state is NmtState.PRE_OPERATIONAL
    h.send(cia301.nmt_frame(NmtCommand.START, 0))       # broadcast
    assert h.drive.nmt_state is NmtState.OPERATIONAL


def test_reset_node_restores_defaults_and_boots():
    h = DriveHarness(node_id=7)
    h.sdo_write(0x60E1, 0, (0).to_bytes(2, "little"))
    h.enable()
    out = h.nmt(NmtCommand.RESET_NODE)
    assert any(m.arbitration_id == 0x707 and bytes(m.data) == b"\x00" for m in out)
    assert h.drive.state is S.SWITCH_ON_DISABLED
    assert h.drive.nmt_state is NmtState.PRE_OPERATIONAL
    assert h.drive.read_object(0x60E1) == 3000


def test_no_pdo_outside_operational():
    h = DriveHarness(node_id=7)
    out = h.cycle(0x06, 0)
    assert not [m for m in out if m.arbitration_id in (0x187,)]
    assert h.drive.state is S.SWITCH_ON_DISABLED
    assert h.drive.counters.rpdo_ignored_not_operational == 1


def test_target_takes_effect_at_sync_and_tpdo_reports_before_apply():
    h = DriveHarness(node_id=3, torque_bandwidth_hz=1e6, torque_slew_nm_per_s=1e9,
                     rated_torque_nm=2.0)
    h.enable()
    h.rpdo(0x0F, 250)                              # 0.5 N·m
    assert h.drive.command_torque_nm == 0.0        # not before the SYNC
    h.drive.advance(1e-4)
    assert h.drive.torque_nm == 0.0
    out = h.sync(substeps=0)
    tpdo = [m for m in out if m.arbitration_id == 0x183][0]
    assert cia301.decode_sync(cia301.sync_frame()) is None
    assert h.tpdo1().torque_actual_permille == 0   # sampled before the new target applies
    assert h.drive.command_torque_nm == pytest.approx(0.5)
    h.sync()
    assert h.tpdo1().torque_actual_permille == 250
    assert len(tpdo.data) == 8


def test_first_order_lag_and_slew_limit():
    bw, slew = 100.0, 50.0
    h = DriveHarness(node_id=3, torque_bandwidth_hz=bw, torque_slew_nm_per_s=1e9)
    h.enable()
    h.cycle(0x0F, 1000)                          # 1 N·m from the next SYNC on
    torques = h.drive.advance_period(1e-4, 20)
    expected = 1.0 - np.exp(-2 * math.pi * bw * 1e-4 * np.arange(1, 21))
    np.testing.assert_allclose(torques, expected, rtol=1e-12)
    h2 = DriveHarness(node_id=3, torque_bandwidth_hz=1e5, torque_slew_nm_per_s=slew)
    h2.enable()
    h2.cycle(0x0F, 1000)
    torques = h2.drive.advance_period(1e-3, 10)
    np.testing.assert_allclose(torques, slew * 1e-3 * np.arange(1, 11))


def test_period_closed_form_equals_substep_loop():
    # advance_period takes a closed form when no limit can act; it must give what
    # advance() gives step by step, in every regime (free lag, slew-limited, clamped).
    for slew, target in ((1e9, 700), (30.0, 900), (1e9, 1500)):
        runs = []
        for per_period in (True, False):
            h = DriveHarness(node_id=3, rated_torque_nm=1.0, max_torque_nm=1.2, torque_bandwidth_hz=300.0,
                             torque_slew_nm_per_s=slew)
            h.enable()
            h.cycle(0x0F, target)
            out = []
            for _ in range(3):
                out.extend(h.drive.advance_period(1e-4, 10) if per_period else [h.drive.advance(1e-4) for _ in range(10)])
            runs.append(np.array(out))
        np.testing.assert_allclose(runs[0], runs[1], rtol=1e-12, atol=1e-15)


def test_clamp_by_max_torque_and_window_counted():
    h = DriveHarness(node_id=3, rated_torque_nm=1.0, max_torque_nm=2.0,
                     positive_torque_limit_nm=1.5, negative_torque_limit_nm=0.5)
    h.enable()
    assert h.drive.read_object(0x6072) == 2000
    assert h.drive.read_object(0x6076) == 1000
    assert (h.drive.read_object(0x60E0), h.drive.read_object(0x60E1)) == (1500, 500)
    h.cycle(0x0F, 3000)
    assert h.drive.command_torque_nm == pytest.approx(1.5)
    c = h.drive.counters
    assert c.clamp_max_torque == 1 and c.clamp_positive_limit == 1
    h.sync()
    assert h.tpdo1().statusword & (1 << 11)             # internal limit active
    h.cycle(0x0F, -1000)
    assert h.drive.command_torque_nm == pytest.approx(-0.5)
    assert c.clamp_negative_limit >= 1
    h.cycle(0x0F, 100)
    h.sync()
    assert not h.tpdo1().statusword & (1 << 11)


def test_unidirectional_window_never_yields_negative_torque():
    rng = random.Random(1)
    h = DriveHarness(node_id=3, negative_torque_limit_nm=0.0, torque_bandwidth_hz=2000.0,
                     torque_slew_nm_per_s=1e5)
    h.enable()
    for _ in range(300):
        target = rng.randint(-32768, 32767)
        h.cycle(0x0F, target, substeps=7)
        assert min(h.last_torques_nm) >= 0.0
        assert h.drive.torque_nm >= 0.0
        assert h.tpdo1().torque_actual_permille >= 0
    assert h.drive.counters.clamp_negative_limit > 100


def test_window_narrowed_while_negative_clamps_output_at_once():
    h = DriveHarness(node_id=3)
    h.enable()
    for _ in range(5):
        h.cycle(0x0F, -1000)
    assert h.drive.torque_nm < -0.5
    h.drive.write_object(0x60E1, 0, 0)              # supervisor makes it unidirectional
    assert h.drive.advance(1e-5) >= 0.0
    assert h.drive.counters.clamp_output >= 1


def test_torque_zero_when_not_enabled_and_halt():
    h = DriveHarness(node_id=3)
    h.start_operational()
    h.cycle(0x06, 1000)
    h.cycle(0x07, 1000)
    assert max(h.last_torques_nm) == 0.0
    h.cycle(0x0F, 1000)
    h.cycle(0x0F | 0x100, 1000)                     # halt bit
    assert h.drive.command_torque_nm == 0.0


def test_encoder_position_and_velocity():
    h = DriveHarness(node_id=3, encoder_counts_per_rev=1000)
    h.enable()
    for k in range(5):
        h.drive.set_encoder(50 * k)
        h.cycle(0x0F, 0, period_s=2e-3)
    assert h.tpdo1().position_actual_counts == 200
    assert h.drive.read_object(0x606C) == 25_000     # 50 counts / 2 ms
    assert h.drive.read_object(0x608F, 1) == 1000
    h.drive.set_encoder(2**31 + 5)                   # 0x6064 wraps like a counter
    assert h.drive.read_object(0x6064) == -2**31 + 5
    assert units.counts_to_rad(500, 1000) == pytest.approx(math.pi)


def test_heartbeat_producer_period():
    h = DriveHarness(node_id=3, heartbeat_producer_ms=50)
    for _ in range(100):
        h.tick(0.005)                                # 0.5 s
    beats = h.frames(0x703)[1:]                      # after the boot-up
    assert len(beats) == 10
    assert all(bytes(m.data) == b"\x7f" for m in beats)
    h.sdo_write(0x1017, 0, (0).to_bytes(2, "little"))
    n = len(h.frames(0x703))
    h.tick(1.0)
    assert len(h.frames(0x703)) == n


@pytest.mark.parametrize("option, expected_state", [(1, S.FAULT), (2, S.SWITCH_ON_DISABLED),
                                                     (3, S.SWITCH_ON_DISABLED), (0, S.OPERATION_ENABLED)])
def test_heartbeat_consumer_timeout_runs_abort_connection_option(option, expected_state):
    h = DriveHarness(node_id=3, heartbeat_consumer=((0x7F, 100),), abort_connection_option=option,
                     fault_reaction_option=0, quick_stop_option=2)
    h.enable()
    h.cycle(0x0F, 0)
    h.send(cia301.heartbeat_frame(0x7F, NmtState.OPERATIONAL))
    for _ in range(9):
        h.cycle(0x0F, 0, period_s=0.01)
        h.send(cia301.heartbeat_frame(0x7F, NmtState.OPERATIONAL))
    assert h.drive.counters.heartbeat_timeouts == 0
    for _ in range(15):                               # master silent for 150 ms
        h.cycle(0x0F, 0, period_s=0.01)
    assert h.drive.counters.heartbeat_timeouts == 1
    assert h.drive.state is expected_state
    emcy = [cia301.decode_emcy(m) for m in h.frames(0x83)]
    assert [e.error_code for e in emcy][:1] == [0x8130]
    assert emcy[0].error_register & 0x10                  # communication


def test_heartbeat_consumer_set_over_sdo():
    h = DriveHarness(node_id=3)
    h.enable()
    assert h.sdo_write(0x1016, 1, ((0x01 << 16) | 20).to_bytes(4, "little")).kind == "download"
    h.send(cia301.heartbeat_frame(1, NmtState.OPERATIONAL))
    h.cycle(0x0F, 0, period_s=0.03)
    assert h.drive.state is S.FAULT
    r = h.sdo_write(0x1016, 2, ((200 << 16) | 20).to_bytes(4, "little"))
    assert r.kind == "abort" and r.abort_code == 0x06090030


def test_rpdo_timeout():
    h = DriveHarness(node_id=3, rpdo_timeout_syncs=3, abort_connection_option=1,
                     fault_reaction_option=0)
    h.enable()
    for _ in range(3):
        h.sync()
    assert h.drive.state is S.OPERATION_ENABLED
    h.sync()
    assert h.drive.state is S.FAULT
    assert h.drive.counters.rpdo_timeouts == 1
    assert 0x8250 in [c for _, c in h.drive.emcy_log]
    assert h.drive.read_object(0x603F) == 0x8250


def test_nmt_stop_while_operational_is_abort_connection():
    h = DriveHarness(node_id=3, abort_connection_option=2)
    h.enable()
    h.nmt(NmtCommand.STOP)
    assert h.drive.state is S.SWITCH_ON_DISABLED
    assert h.drive.advance(1e-4) == 0.0




def test_warning_after_master_loss_without_action_cleared_by_reset_edge():
    h = DriveHarness(node_id=3, heartbeat_consumer=((0x7F, 50),), abort_connection_option=0)
    h.enable()
    h.send(cia301.heartbeat_frame(0x7F, NmtState.OPERATIONAL))
    for _ in range(10):
        h.cycle(0x0F, 0, period_s=0.01)
    assert h.drive.state is S.OPERATION_ENABLED
    h.sync()
    assert h.tpdo1().statusword & (1 << 7)                   # warning
    assert h.drive.read_object(0x603F) == 0x8130
    h.cycle(0x8F, 0)
    h.sync()
    assert not h.tpdo1().statusword & (1 << 7)
    assert h.drive.read_object(0x603F) == 0 and h.drive.read_object(0x1001) == 0
    assert h.drive.state is S.OPERATION_ENABLED
    assert cia301.decode_emcy(h.frames(0x83)[-1]).error_code == 0
