"""Supervisor: package boundaries, boot errors, scenario-file errors, CLI exit codes."""
from __future__ import annotations

import json
import subprocess
import sys

import can
import pytest

from redundant_hil import mechanism
from redundant_hil.supervisor.control import Hold
from redundant_hil.supervisor.master import BootError, CanopenMaster, MasterConfig, WaitBounds
from redundant_hil.supervisor.supervisor import Supervisor, SupervisorConfig
from redundant_hil.tools.rig import Rig, RigConfig
from redundant_hil.tools.scenario import ScenarioError, load_scenario


def _imports(module: str) -> set[str]:
    code = (f"import sys, {module}; print(' '.join(sorted((m.split('.') + [''])[1] if m.startswith('redundant_hil.') "
            f"else m.split('.')[0] for m in sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return set(out.split())


def test_supervisor_never_imports_drive_or_plant():
    mods = _imports("redundant_hil.supervisor.supervisor")
    assert "drive" not in mods and "plant" not in mods


def test_plant_never_imports_can_code():
    mods = _imports("redundant_hil.plant")
    assert not {"can", "protocol", "drive", "supervisor"} & mods


def test_boot_reports_the_drive_that_does_not_answer():
    mech = mechanism.load("arm2")
    rig_bus = can.Bus(interface="virtual", channel="boot-missing")
    sv_bus = can.Bus(interface="virtual", channel="boot-missing")
    try:
        rig = Rig(RigConfig(mech, (1, 2, 3)), rig_bus)
        rig.drives[1].inject_fault("power_loss")
        master = CanopenMaster(sv_bus, MasterConfig((1, 2, 3), waits=WaitBounds(boot_s=0.2)), pump=rig.pump)
        sv = Supervisor(master, SupervisorConfig(mech, (1, 2, 3), Hold((0.0, 0.0)), (100.0, 100.0), (20.0, 20.0)))
        with pytest.raises(BootError, match=r"node\(s\) \[2\]"):
            sv.boot()
    finally:
        rig_bus.shutdown()
        sv_bus.shutdown()


@pytest.mark.parametrize(
    "patch,expected",
    [
        (("duration_s = 2.5", "duration_s = -1"), "timing.duration_s = -1"),
        (('mechanism = "arm2"', 'mechanism = "arm9"'), "mechanism = 'arm9'"),
        (("[timing]", "colour = 3\n[timing]"), "unknown key(s) ['colour']"),
        (("[control]", '[[faults]]\nat_s = 1.0\ntarget = "m7"\nkind = "torque_loss"\n\n[control]'), "faults[0].target = 'm7'"),
        (("[control]", '[[faults]]\nat_s = 1.0\ntarget = "m1"\nkind = "melt"\n\n[control]'), "faults[0].kind = 'melt'"),
        (("amplitude_rad = [0.3, 0.2]", "amplitude_rad = [0.3]"), "trajectory.amplitude_rad = [0.3]: expected 2 amplitudes"),
    ],
)
def test_bad_scenario_files_name_file_key_value_and_expectation(tmp_path, patch, expected):
    from redundant_hil.tools.scenario import SCENARIO_DIR

    text = (SCENARIO_DIR / "arm2_baseline.toml").read_text().replace(*patch)
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ScenarioError) as err:
        load_scenario(f)
    assert str(f) in str(err.value) and expected in str(err.value)


def test_hil_run_json_and_exit_codes(tmp_path):
    from redundant_hil.tools.scenario import SCENARIO_DIR

    text = (SCENARIO_DIR / "arm2_baseline.toml").read_text().replace("duration_s = 2.5", "duration_s = 0.6")
    good = tmp_path / "short.toml"
    good.write_text(text)
    out = subprocess.run([sys.executable, "-m", "redundant_hil", "run", str(good), "--json"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["passed"] and result["criteria"]["contact_losses_redundant"]["passed"]
    strict = tmp_path / "strict.toml"
    strict.write_text(text.replace("max_tracking_error_rad = 0.02", "max_tracking_error_rad = 1e-9"))
    out = subprocess.run([sys.executable, "-m", "redundant_hil", "run", str(strict)], capture_output=True, text=True)
    assert out.returncode == 1 and "[FAIL] tracking_error_before_fault_rad" in out.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text("mechanism = 3\n")
    out = subprocess.run([sys.executable, "-m", "redundant_hil", "run", str(bad)], capture_output=True, text=True)
    assert out.returncode == 2 and "mechanism = 3" in out.stderr and "Traceback" not in out.stderr


def test_hil_allocate_reports_setpoints_saturation_and_failures():
    from redundant_hil.tools.cmd_allocate import allocate

    ok = allocate("arm2", "2,0.5", [], None, 0.02)
    xi = list(ok["xi_nm"].values())
    assert ok["feasible"] and all(v >= 0.02 - 1e-12 for v in xi)
    assert abs(ok["allocated_tau_nm"][0] - 2.0) < 1e-9 and abs(ok["allocated_tau_nm"][1] - 0.5) < 1e-9
    huge = allocate("arm2", "200,0.5", [], None, 0.02)
    assert not huge["feasible"] and huge["unallocated_nm"][0] > 100
    assert all(v >= 0.02 - 1e-12 for v in huge["xi_nm"].values())  # saturated, never a wrong sign
    assert any(b["line"] == "m1" and b["side"] == "upper" for b in huge["binding"])
    degraded = allocate("arm2", "2,0.5", ["m2"], None, 0.02)
    assert degraded["xi_nm"]["m2"] == 0.0 and degraded["feasible"]
    out = subprocess.run([sys.executable, "-m", "redundant_hil", "allocate", "arm2", "--tau", "nan,1"], capture_output=True, text=True)
    assert out.returncode == 2 and "tau" in out.stderr and "Traceback" not in out.stderr
    out = subprocess.run([sys.executable, "-m", "redundant_hil", "allocate", "arm2", "--tau", "1,2,3"], capture_output=True, text=True)
    assert out.returncode == 2 and "expected 2" in out.stderr


def test_integral_action_removes_the_droop_of_an_unmodelled_load():
    """A constant load the model does not know: PD droops by load / (M kp); the
    integral term of the scenario's [control] takes it out (and FDIR stays quiet)."""
    import dataclasses

    from redundant_hil.mechanism.files import read_toml
    from redundant_hil.tools.scenario import SCENARIO_DIR, parse_scenario, run_scenario

    data = read_toml(SCENARIO_DIR / "arm2_baseline.toml", "scenario file")
    data["trajectory"] = {"kind": "hold", "q_rad": [0.0, 1.0]}
    data["timing"]["duration_s"] = 2.0
    data["load"] = {"constant_nm": [0.6, 0.2], "start_s": 0.3, "ramp_s": 1.2}  # slow: the droop, not the onset
    errors = {}
    for ki in (None, [3000.0, 3000.0]):
        d = dict(data, control=dict(data["control"]))
        if ki:
            d["control"]["ki_per_s3"] = ki
        sc = parse_scenario(d)
        sc = dataclasses.replace(sc, criteria=dataclasses.replace(sc.criteria, max_tracking_error_rad=1.0))
        result = run_scenario(sc)
        assert result.metrics["modes"] == ["REDUNDANT"] and not result.metrics["detections"]
        errors[bool(ki)] = result.metrics["tracking_error_before_fault_rad"]
    assert errors[False] > 3 * errors[True]


def test_scenario_the_bus_cannot_carry_is_rejected_and_a_busy_one_warned(tmp_path):
    from redundant_hil.tools.scenario import SCENARIO_DIR

    text = (SCENARIO_DIR / "wrist3_baseline.toml").read_text().replace("period_s = 0.00125", "period_s = 0.001")
    f = tmp_path / "wrist3_1khz.toml"
    f.write_text(text)
    with pytest.raises(ScenarioError, match=r"timing.period_s = 0.001: .*100.8 %"):
        load_scenario(f)
    arm2 = load_scenario(SCENARIO_DIR / "arm2_baseline.toml")
    assert 0.7 < arm2.bus_load < 1.0 and "77.1 %" in arm2.warnings[0]


def test_cycle_time_ring_keeps_memory_bounded():
    from redundant_hil.supervisor.supervisor import CycleTimes

    times = CycleTimes(capacity=4)
    for v in range(10):
        times.add(float(v))
    assert times.count == 10 and times.max_s == 9.0
    assert times.samples().tolist() == [6.0, 7.0, 8.0, 9.0]


def test_a_machine_leaving_its_model_ends_the_run_as_failed_not_as_a_crash():
    import dataclasses

    from redundant_hil.mechanism import MechanismError
    from redundant_hil.tools.scenario import SCENARIO_DIR, _run, build

    sc = load_scenario(SCENARIO_DIR / "arm2_baseline.toml")
    sc = dataclasses.replace(sc, duration_s=0.5)
    rig, master, sv, buses = build(sc)
    try:
        real_step, calls = rig.plant.step_period, []

        def step_then_leave(*args, **kwargs):
            calls.append(1)
            if len(calls) > 300:
                raise MechanismError("pose out of reach (injected)")
            return real_step(*args, **kwargs)

        rig.plant.step_period = step_then_leave
        result = _run(sc, rig, master, sv, None, None)
    finally:
        for b in buses:
            b.shutdown()
    assert not result.passed
    assert "out of reach (injected)" in result.criteria["completed"]["value"]


@pytest.mark.parametrize("name", ["arm2_baseline", "rrr3_circle"])
def test_leave_one_out_prediction_equals_refitting_without_the_line(name):
    # The encoder-frozen detector predicts each line's angle from the others with one fit
    # (the PRESS identity); it must be what a fit without that line gives.
    from redundant_hil.tools.scenario import SCENARIO_DIR, build

    sc = load_scenario(SCENARIO_DIR / f"{name}.toml")
    rig, master, sv, buses = build(sc)
    try:
        sv.boot()
        for _ in range(int(0.8 / sc.period_s)):
            master.send_sync()
            master.collect()
            sv.step()
        live = sv.healthy.copy()
        predicted = sv._leave_one_out_phi(live)
        for i in range(sv.k):
            others = live.copy()
            others[i] = False
            q_others = sv._estimate_q(others, sv.q, steps=1)
            refit = sv.model.phi(q_others)[i] + sv._delta[i]
            assert abs(predicted[i] - refit) * sv.counts_per_rad[i] < 1e-3  # well below one count
    finally:
        for b in buses:
            b.shutdown()


def test_losing_m3_is_tracked_only_on_the_low_passed_estimate_and_a_near_singular_remainder_stops():
    """arm2 without m3 (sigma ratio 0.06): on the raw encoder estimate (the path of the
    still-redundant modes) the derivative term feeds the rotor-on-mesh ringing (~112 Hz)
    back into m1 and the loop diverges; on the deviation low-passed at 6 Hz it tracks.
    Below min_remainder_conditioning the supervisor stops instead."""
    import dataclasses

    from redundant_hil.tools.scenario import SCENARIO_DIR, _run, build, run_scenario

    sc = load_scenario(SCENARIO_DIR / "arm2_power_loss_m3.toml")
    sc = dataclasses.replace(sc, duration_s=2.0)
    errors = {}
    for filtered in (True, False):
        rig, master, sv, buses = build(sc)
        try:
            if not filtered:
                sv._non_redundant = lambda: False
            result = _run(sc, rig, master, sv, None, None)
        finally:
            for b in buses:
                b.shutdown()
        assert result.metrics["modes"] == ["REDUNDANT", "DEGRADED"]
        errors[filtered] = result.metrics["tracking_error_after_fault_rad"]
    assert errors[True] < 0.05 and errors[False] > 0.3
    strict = dataclasses.replace(sc, duration_s=1.7, fdir=dataclasses.replace(sc.fdir, min_remainder_conditioning=0.1))
    assert run_scenario(strict).metrics["modes"] == ["REDUNDANT", "SAFE_STOP"]


def test_non_redundant_filter_must_be_resolved_by_the_period():
    mech = mechanism.load("arm2")
    with pytest.raises(ValueError, match="non_redundant_filter_hz"):
        Supervisor(None, SupervisorConfig(mech, (1, 2, 3), Hold((0.0, 1.0)), (400.0, 400.0), (40.0, 40.0), non_redundant_filter_hz=300.0))


def test_detection_and_mode_event_texts_are_made_when_read_from_the_isolations_values():
    import re

    from redundant_hil.supervisor.modes import LazyText
    from redundant_hil.supervisor.operation import Operation
    from redundant_hil.tools.scenario import SCENARIO_DIR, build

    text = LazyText("{}; {:.3f} at 0x{:04X}", LazyText("line {}", 2), 0.12345, 0x1001)
    assert str(text) == "line 2; 0.123 at 0x1001" == str(text) and repr(text) == repr("line 2; 0.123 at 0x1001")

    sc = load_scenario(SCENARIO_DIR / "arm2_power_loss_m1.toml")
    rig, master, sv, buses = build(sc)

    def cycle() -> None:
        master.send_sync()
        master.collect()
        sv.step()

    try:
        Operation(sv, cycle).run(int(round(sc.duration_s / sc.period_s)))
    finally:
        for b in buses:
            b.shutdown()
    det = sv.detections[0]
    assert (det.line, det.kind) == (0, "silent")
    found = re.fullmatch(r"no TPDO for (\d+) SYNCs(, no answer to (\d+) SDO probes of 0x1001)?", det.detail)
    assert found and int(found.group(1)) >= sv.silence.min_cycles, det.detail
    event = next(e for e in sv.events if e.mode == "DEGRADED")
    assert (event.cause, event.actuator, event.node_id) == ("silent", 0, sv.nodes[0])
    assert event.detail == f"{det.detail}; non-redundant: remaining drives bidirectional"
    assert json.loads(json.dumps(event.as_dict()))["detail"] == event.detail  # plain data for the logs
