"""CiA 402 power state machine of the emulated drive: every transition, statusword bits."""
import pytest

from redundant_hil.drive.testing import DriveHarness
from redundant_hil.protocol import cia402 as p
from redundant_hil.protocol.cia402 import State402 as S

SHUT, ON, ENABLE, DISV, QS, RESET = (p.CMD_SHUTDOWN, p.CMD_SWITCH_ON, p.CMD_ENABLE_OPERATION,
                                     p.CMD_DISABLE_VOLTAGE, p.CMD_QUICK_STOP, p.CMD_FAULT_RESET)


def walk(h, *controlwords, torque=0):
    for cw in controlwords:
        h.cycle(cw, torque)
    h.sync()   # TPDO of the resulting state
    return h.drive.state


def reported_state(h):
    return p.decode_statusword(h.tpdo1().statusword)


def test_transition_0_1_not_ready_then_switch_on_disabled():
    h = DriveHarness(node_id=4, init_time_s=0.01)
    assert h.drive.state is S.NOT_READY_TO_SWITCH_ON
    assert p.decode_statusword(h.drive.statusword) is S.NOT_READY_TO_SWITCH_ON
    h.tick(0.005)
    assert h.drive.state is S.NOT_READY_TO_SWITCH_ON
    h.tick(0.006)
    assert h.drive.state is S.SWITCH_ON_DISABLED


def test_boot_state_and_statusword_switch_on_disabled():
    h = DriveHarness(node_id=4)
    assert h.drive.state is S.SWITCH_ON_DISABLED
    h.start_operational()
    h.sync()
    sw = h.tpdo1().statusword
    assert sw & 0x4F == 0x40
    assert sw & p.SW_REMOTE
    assert reported_state(h) is S.SWITCH_ON_DISABLED


@pytest.mark.parametrize("path, expected", [
    ((SHUT,), S.READY_TO_SWITCH_ON),                           # 2
    ((SHUT, ON), S.SWITCHED_ON),                               # 3
    ((SHUT, ON, ENABLE), S.OPERATION_ENABLED),                 # 4
    ((SHUT, ENABLE), S.OPERATION_ENABLED),                     # 3+4 (switch on + enable)
    ((SHUT, ON, ENABLE, ON), S.SWITCHED_ON),                   # 5
    ((SHUT, ON, SHUT), S.READY_TO_SWITCH_ON),                  # 6
    ((SHUT, DISV), S.SWITCH_ON_DISABLED),                      # 7 (disable voltage)
    ((SHUT, QS), S.SWITCH_ON_DISABLED),                        # 7 (quick stop)
    ((SHUT, ON, ENABLE, SHUT), S.READY_TO_SWITCH_ON),          # 8
    ((SHUT, ON, ENABLE, DISV), S.SWITCH_ON_DISABLED),          # 9
    ((SHUT, ON, DISV), S.SWITCH_ON_DISABLED),                  # 10 (disable voltage)
    ((SHUT, ON, QS), S.SWITCH_ON_DISABLED),                    # 10 (quick stop)
])
def test_command_transitions(path, expected):
    h = DriveHarness(node_id=2)
    h.start_operational()
    assert walk(h, *path) is expected
    assert reported_state(h) is expected


def test_statusword_bits_per_state():
    h = DriveHarness(node_id=2)
    h.start_operational()
    expected = {S.READY_TO_SWITCH_ON: 0x21, S.SWITCHED_ON: 0x23, S.OPERATION_ENABLED: 0x27}
    for cw, state in ((SHUT, S.READY_TO_SWITCH_ON), (ON, S.SWITCHED_ON),
                      (ENABLE, S.OPERATION_ENABLED)):
        walk(h, cw)
        sw = h.tpdo1().statusword
        assert sw & 0x6F == expected[state]
        assert sw & p.SW_VOLTAGE_ENABLED
        assert sw & p.SW_QUICK_STOP
        assert not sw & p.SW_FAULT
        assert sw & p.SW_REMOTE
    assert h.tpdo1().statusword & p.SW_FOLLOWS_COMMAND       # CST, operation enabled


def test_11_quick_stop_then_12_automatic_with_ramp_option():
    h = DriveHarness(node_id=2, quick_stop_option=2, torque_slew_nm_per_s=100.0)
    h.enable()
    for _ in range(5):
        h.cycle(ENABLE, 1000)         # 1 N·m
    assert h.drive.torque_nm > 0.4
    h.rpdo(QS, 1000)
    h.sync(substeps=0)                # applied at SYNC, nothing advanced yet
    assert h.drive.state is S.QUICK_STOP_ACTIVE
    h.sync(substeps=1, period_s=1e-5)
    sw = h.tpdo1().statusword
    assert sw & 0x6F == 0x07 and not sw & p.SW_QUICK_STOP
    assert reported_state(h) is S.QUICK_STOP_ACTIVE
    for _ in range(30):               # ramp down at 100 N·m/s
        h.cycle(QS, 1000)
    assert h.drive.state is S.SWITCH_ON_DISABLED      # transition 12 (automatic)
    assert h.drive.torque_nm == 0.0


def test_12_disable_voltage_from_quick_stop_and_16_reenable_with_stay_option():
    h = DriveHarness(node_id=2, quick_stop_option=6)
    h.enable()
    h.cycle(ENABLE, 500)
    h.cycle(QS, 500)
    for _ in range(20):
        h.cycle(QS, 500)
    assert h.drive.state is S.QUICK_STOP_ACTIVE        # option 6: stays
    assert h.drive.torque_nm == 0.0
    h.cycle(ENABLE, 500)                               # transition 16
    assert h.drive.state is S.OPERATION_ENABLED
    h.cycle(QS, 0)
    h.cycle(DISV, 0)                                   # transition 12 by command
    assert h.drive.state is S.SWITCH_ON_DISABLED


def test_16_not_allowed_with_option_below_5():
    h = DriveHarness(node_id=2, quick_stop_option=2, torque_slew_nm_per_s=1.0)
    h.enable()
    for _ in range(3):
        h.cycle(ENABLE, 1000)
    h.cycle(QS, 0)
    assert h.drive.state is S.QUICK_STOP_ACTIVE
    rejected = h.drive.counters.controlword_rejected
    h.cycle(ENABLE, 0)
    assert h.drive.state is S.QUICK_STOP_ACTIVE
    assert h.drive.counters.controlword_rejected == rejected + 1


def test_quick_stop_option_0_disables_at_once():
    h = DriveHarness(node_id=2, quick_stop_option=0)
    h.enable()
    h.cycle(ENABLE, 1000)
    h.cycle(QS, 1000)
    assert h.drive.state is S.SWITCH_ON_DISABLED
    assert h.drive.advance(1e-4) == 0.0


def test_13_14_fault_reaction_with_ramp_then_fault_and_15_reset_on_rising_edge():
    h = DriveHarness(node_id=2, fault_reaction_option=2, torque_slew_nm_per_s=100.0)
    h.enable()
    for _ in range(5):
        h.cycle(ENABLE, 1000)
    h.drive.inject_fault("internal", code=0x2310)
    assert h.drive.state is S.FAULT_REACTION_ACTIVE          # 13
    assert p.decode_statusword(h.drive.statusword) is S.FAULT_REACTION_ACTIVE
    assert h.drive.statusword & 0x4F == 0x0F
    for _ in range(30):
        h.cycle(ENABLE, 1000)
    assert h.drive.state is S.FAULT                          # 14
    sw = h.tpdo1().statusword
    assert sw & 0x4F == 0x08
    # reset refused while the condition persists
    h.cycle(RESET, 0)
    assert h.drive.state is S.FAULT and h.drive.counters.fault_reset_refused == 1
    h.drive.clear_fault("internal")
    h.cycle(RESET, 0)             # bit 7 still high: no rising edge
    assert h.drive.state is S.FAULT
    h.cycle(0, 0)
    h.cycle(RESET, 0)             # rising edge: 15
    assert h.drive.state is S.SWITCH_ON_DISABLED
    assert h.drive.read_object(0x603F) == 0 and h.drive.read_object(0x1001) == 0
    assert walk(h, SHUT, ON, ENABLE) is S.OPERATION_ENABLED


def test_fault_reaction_option_0_goes_to_fault_at_once():
    h = DriveHarness(node_id=2, fault_reaction_option=0)
    h.enable()
    h.cycle(ENABLE, 1000)
    h.drive.inject_fault("internal", code=0x4310)
    assert h.drive.state is S.FAULT
    assert h.drive.advance(1e-4) == 0.0


def test_fault_reset_in_fault_ignores_other_bits():
    h = DriveHarness(node_id=2, fault_reaction_option=0)
    h.enable()
    h.drive.inject_fault("internal", code=0x7305)
    h.drive.clear_fault("internal")
    for cw in (SHUT, ON, ENABLE, QS, DISV):
        h.cycle(cw, 0)
        assert h.drive.state is S.FAULT
    h.cycle(RESET | ENABLE, 0)
    assert h.drive.state is S.SWITCH_ON_DISABLED


@pytest.mark.parametrize("path, bad", [
    ((), ON),              # switch on from SWITCH ON DISABLED
    ((), ENABLE),          # enable operation from SWITCH ON DISABLED
    ((SHUT, ON, ENABLE), RESET),   # fault reset outside FAULT: no transition
])
def test_invalid_commands_make_no_transition(path, bad):
    h = DriveHarness(node_id=2)
    h.start_operational()
    before = walk(h, *path)
    rejected = h.drive.counters.controlword_rejected
    walk(h, bad)
    assert h.drive.state is before
    if bad != RESET:
        assert h.drive.counters.controlword_rejected == rejected + 1


def test_quick_stop_in_switch_on_disabled_and_shutdown_in_quick_stop_do_nothing():
    h = DriveHarness(node_id=2, quick_stop_option=6)
    h.start_operational()
    assert walk(h, QS) is S.SWITCH_ON_DISABLED
    walk(h, SHUT, ON, ENABLE, QS)
    assert h.drive.state is S.QUICK_STOP_ACTIVE
    walk(h, SHUT)
    assert h.drive.state is S.QUICK_STOP_ACTIVE


def test_controlword_over_sdo_acts_immediately():
    h = DriveHarness(node_id=2)
    assert h.sdo_write(0x6040, 0, SHUT.to_bytes(2, "little")).kind == "download"
    assert h.drive.state is S.READY_TO_SWITCH_ON
    r = h.sdo_read(0x6041, 0)
    assert p.decode_statusword(int.from_bytes(r.data, "little")) is S.READY_TO_SWITCH_ON


def test_protocol_transition_table_matches_profile_numbers():
    numbers = set()
    for state in S:
        for command in p.Command402:
            r = p.transition(state, command, quick_stop_option=6)
            if r is not None:
                numbers.add(r[1])
    assert numbers == {2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 15, 16}
    assert p.transition(S.QUICK_STOP_ACTIVE, p.Command402.ENABLE_OPERATION, 2) is None


def test_controlword_toward_walks_to_operation_enabled():
    h = DriveHarness(node_id=9, quick_stop_option=6)
    h.start_operational()
    for target in (S.OPERATION_ENABLED, S.SWITCH_ON_DISABLED, S.OPERATION_ENABLED,
                   S.SWITCHED_ON, S.READY_TO_SWITCH_ON):
        for _ in range(6):
            cw = p.controlword_toward(h.drive.state, target)
            if cw is None:
                break
            h.cycle(cw, 0)
        assert h.drive.state is target
