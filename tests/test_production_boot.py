"""The production boot against drives with real drives' quirks (protocol.profiles)."""
from __future__ import annotations

import dataclasses
import time

import pytest

from redundant_hil.protocol import cia301
from redundant_hil.protocol.profiles import AWKWARD, SHIPPED, TYPICAL_SERVO, DriveProfile
from redundant_hil.supervisor.boot import DriveExpectation
from redundant_hil.supervisor.master import BootError, WaitBounds
from redundant_hil.supervisor.operation import Operation
from redundant_hil.supervisor.stops import BOOT, EXIT_BOOT
from redundant_hil.tools.scenario import ScenarioError, build, load_scenario, open_lockstep_bus, parse_scenario, run_scenario

ARM2 = "scenarios/arm2_baseline.toml"


def arm2(profile: str | None = None, **replace):
    sc = load_scenario(ARM2)
    return dataclasses.replace(sc, drive_profiles=None if profile is None else (profile,) * len(sc.node_ids), **replace)


def booted(sc, expectations=None, waits=None, sniff=False):
    rig, master, sv, buses = build(sc)
    sniffer = open_lockstep_bus(buses[0].channel_id) if sniff else None
    changes = {}
    if expectations is not None:
        changes["expectations"] = expectations
    if waits is not None:
        changes["waits"] = waits
    master.config = dataclasses.replace(master.config, **changes)
    return rig, master, sv, [*buses, *([sniffer] if sniffer else [])]


def close(buses):
    for b in buses:
        b.shutdown()


def test_boot_against_the_slow_profile_takes_less_than_its_transitions_plus_a_second():
    rig, master, sv, buses = booted(arm2("typical_servo"))
    try:
        t0 = time.monotonic()
        sv.boot()
        boot_s = time.monotonic() - t0
    finally:
        close(buses)
    transitions = 3 * len(rig.drives)  # SWITCH ON DISABLED -> READY -> SWITCHED ON -> ENABLED, per drive
    lo, hi = TYPICAL_SERVO.transition_s
    assert boot_s < transitions * hi + 1.0
    # The drives did take their time: every transition at least its shortest delay, after the boot delay.
    assert boot_s >= transitions * lo + TYPICAL_SERVO.boot_delay_s
    assert all(d.state.name == "OPERATION_ENABLED" for d in rig.drives)


def test_a_drive_booting_in_fault_is_reported_then_reset_and_its_units_and_polarity_come_from_its_objects():
    rig, master, sv, buses = booted(arm2("awkward"))
    notes = []
    master.on_boot_note = notes.append
    try:
        sv.boot()
    finally:
        close(buses)
    assert len(notes) == len(rig.drives)
    for note, d in zip(notes, rig.drives):
        assert note.startswith(f"node {d.node_id}: in FAULT at boot, 0x603F (error code) = 0x3210")
        assert "0x1003 (error history) = 0x00003210" in note
    for d, line in zip(rig.drives, sc_lines()):
        link = master.links[d.node_id]
        assert d.state.name == "OPERATION_ENABLED"
        assert d.read_object(0x607E, 0) == 0  # the factory polarity 0xC0 overwritten
        assert link.counts_per_rev == AWKWARD.encoder_counts_per_rev != line.encoder_counts_per_rev
        assert link.rated_torque_nm == pytest.approx(line.rated_torque_nm * AWKWARD.rated_torque_scale)
        assert link.identity == AWKWARD.identity
    assert sv.counts_per_rad[0] == pytest.approx(AWKWARD.encoder_counts_per_rev / (2 * 3.141592653589793))


def sc_lines():
    return load_scenario(ARM2).mechanism.lines


def test_an_identity_mismatch_is_refused_with_one_line_naming_node_subindex_expected_and_seen():
    sc = arm2("typical_servo")
    vendor, product, _ = TYPICAL_SERVO.identity
    expect = {nid: DriveExpectation(identity=(vendor, product, None)) for nid in sc.node_ids}
    expect[2] = DriveExpectation(identity=(vendor, product + 1, None))
    rig, master, sv, buses = booted(sc, expect)
    try:
        end = Operation(sv, lambda: None).run(5)
    finally:
        close(buses)
    assert end.cause == BOOT and end.exit_code() == EXIT_BOOT
    assert end.detail == f"node 2: identity 0x1018:2 (product code) is 0x{product:08X}, expected 0x{product + 1:08X}"
    assert "\n" not in end.line()
    assert rig.drives[1].state.name != "OPERATION_ENABLED"


def test_a_transition_slower_than_its_bound_is_refused_on_the_wall_clock():
    from redundant_hil.protocol.profiles import IDEAL
    from redundant_hil.tools.rig import Rig, RigConfig
    from redundant_hil.tools.scenario import build_supervisor

    sc = arm2()
    slow = DriveProfile("slow", transition_s=(2.0, 2.0))  # node 1 only
    channel = f"hil-slow-{time.monotonic_ns()}"
    buses = [open_lockstep_bus(channel), open_lockstep_bus(channel)]
    rig = Rig(RigConfig(mechanism=sc.mechanism, node_ids=sc.node_ids, q0_rad=sc.q0_rad, profiles=(slow, IDEAL, IDEAL)), buses[0])
    master, sv = build_supervisor(sc, buses[1], pump=rig.pump, waits=WaitBounds(transition_s=0.2))
    try:
        t0 = time.monotonic()
        with pytest.raises(BootError) as err:
            sv.boot()
        elapsed = time.monotonic() - t0
    finally:
        close(buses)
    assert str(err.value) == "node 1: 0x6041 (statusword) = 0x0260 (SWITCH ON DISABLED) 0.2 s after controlword 0x0006"
    assert 0.2 <= elapsed < 1.0


def test_no_nmt_frame_is_addressed_to_node_0_during_a_run():
    sc = arm2("awkward", duration_s=0.2)
    rig, master, sv, buses = booted(sc, sniff=True)
    sniffer = buses[-1]

    def cycle():
        master.send_sync()
        master.collect()
        sv.step()

    try:
        end = Operation(sv, cycle).run(100)
        nmt = []
        msg = sniffer.recv(0.0)
        while msg is not None:
            if msg.arbitration_id == cia301.COB_NMT:
                nmt.append(bytes(msg.data))
            msg = sniffer.recv(0.0)
    finally:
        close(buses)
    assert end.cause == "end"
    commands = {(c, n) for c, n in nmt}
    assert commands == {(cmd, nid) for cmd in (cia301.NmtCommand.RESET_COMMUNICATION, cia301.NmtCommand.START, cia301.NmtCommand.STOP)
                        for nid in sc.node_ids}


@pytest.mark.parametrize("profile", sorted(SHIPPED))
@pytest.mark.parametrize("scenario", ["arm2_internal_m1", "arm2_torque_loss_m2", "arm2_power_loss_m3", "arm2_torque_stuck_m2"])
def test_arm2_fault_scenarios_pass_against_every_shipped_profile(profile, scenario):
    sc = load_scenario(f"scenarios/{scenario}.toml")
    sc = dataclasses.replace(sc, drive_profiles=(profile,) * len(sc.node_ids))
    result = run_scenario(sc)
    assert result.passed, {k: v for k, v in result.criteria.items() if not v["passed"]}


def test_profiles_per_line_in_a_scenario_file_and_their_errors(tmp_path):
    data = {"mechanism": "arm2", "drives": {"profile": "typical_servo", "m2": "awkward"}}
    assert parse_scenario(data).drive_profiles == ("typical_servo", "awkward", "typical_servo")
    assert parse_scenario({"mechanism": "arm2", "drives": {"m3": "awkward"}}).drive_profiles == ("ideal", "ideal", "awkward")
    with pytest.raises(ScenarioError, match=r"x\.toml: drives\.m1 = 'fast': expected a drive profile, one of \['awkward', 'ideal', 'typical_servo'\]"):
        parse_scenario({"mechanism": "arm2", "drives": {"m1": "fast"}}, tmp_path / "x.toml")


def test_tpdo_jitter_holds_tpdos_back_on_the_wall_clock():
    from redundant_hil.drive.profiles import ProfiledDrive
    from redundant_hil.drive.config import DriveConfig

    now = [0.0]
    sent = []
    d = ProfiledDrive(DriveConfig(node_id=1), sent.append, DriveProfile("j", tpdo_jitter_s=0.01), clock=lambda: now[0])
    d.start()
    d.on_message(cia301.nmt_frame(cia301.NmtCommand.START, 1), 0.0)
    d.on_message(cia301.sync_frame(), 0.001)
    assert not any(m.arbitration_id == 0x181 for m in sent)
    now[0] = 0.0101
    d.poll()
    assert [m.arbitration_id for m in sent].count(0x181) == 1
