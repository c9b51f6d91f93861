"""The cross-process tier: `hil rig` and `hil supervisor` as two processes on one bus.

Lockstep over the `hil bus` hub (socketcand) must give the in-process verdict: the same
criteria pass, the same isolated actuator, the same mode sequence (over socketcan on ``vcan0``:
tests/test_vcan_tier.py). The real-time smoke test
runs 1.5 s at 1 kHz and checks completion, the overrun count and the plant criteria; it
asserts no timing numbers (those are `hil bench`'s, from ``realtime_crossprocess``).
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from redundant_hil.protocol.socketcand_hub import SocketcandHub
from redundant_hil.tools.crossprocess import combine, free_tcp_port, hosted_bus_args, realtime_crossprocess, socketcand_args, start_rig_process
from redundant_hil.tools.scenario import SCENARIO_DIR, load_scenario, run_scenario

PLANT_CRITERIA = ("contact_losses_redundant", "wrong_sign_setpoints", "tracking_error_before_fault_rad")


def _short_power_loss(tmp_path: Path) -> Path:
    """arm2_power_loss_m1 cut to 1.2 s, drive m1 losing power at 0.8 s."""
    text = (SCENARIO_DIR / "arm2_power_loss_m1.toml").read_text()
    text = text.replace('name = "arm2_power_loss_m1"', 'name = "arm2_power_loss_m1_short"')
    text = text.replace("duration_s = 2.5", "duration_s = 1.2").replace("at_s = 1.5", "at_s = 0.8")
    path = tmp_path / "arm2_power_loss_m1_short.toml"
    path.write_text(text)
    return path


def _run_two_processes(scenario: Path, bus_args: list[str], tmp_path: Path, timing: str = "lockstep") -> tuple[dict, str]:
    """`hil rig` then `hil supervisor --json --rig-report`; returns the combined result and the rig's output."""
    report = tmp_path / "rig.json"
    rig = start_rig_process(scenario, bus_args, timing, report)
    try:
        sv = subprocess.run([sys.executable, "-m", "redundant_hil", "supervisor", str(scenario), *bus_args, "--timing", timing,
                             "--json", "--rig-report", str(report), "--out", str(tmp_path / "supervisor.json")],
                            capture_output=True, text=True, timeout=120)
        rig_out, _ = rig.communicate(timeout=120)
    finally:
        if rig.poll() is None:
            rig.kill()
    assert sv.returncode in (0, 1), f"hil supervisor failed ({sv.returncode}):\n{sv.stderr}"
    assert rig.returncode == 0, f"hil rig exit code {rig.returncode}:\n{rig_out}"
    return json.loads(sv.stdout), rig_out


def _assert_same_verdict(cross: dict, local) -> None:
    assert {k: c["passed"] for k, c in cross["criteria"].items()} == {k: c["passed"] for k, c in local.criteria.items()}
    assert cross["passed"] == local.passed
    assert cross["metrics"]["modes"] == local.metrics["modes"]
    assert [d["line"] for d in cross["metrics"]["detections"]] == [d["line"] for d in local.metrics["detections"]]
    assert cross["metrics"]["detection_latency_s"] == local.metrics["detection_latency_s"]


def test_lockstep_over_the_hub_gives_the_in_process_verdict(tmp_path):
    path = _short_power_loss(tmp_path)
    local = run_scenario(load_scenario(path))
    assert local.passed, local.criteria
    hub = SocketcandHub(port=0).start()
    try:
        cross, rig_out = _run_two_processes(path, socketcand_args(hub.port), tmp_path)
    finally:
        hub.stop()
    assert "stopped (NMT stop)" in rig_out
    _assert_same_verdict(cross, local)
    # Same cycles, same seed: the plant truth matches too.
    assert cross["metrics"]["contact_losses"] == local.metrics["contact_losses"]
    assert cross["metrics"]["tracking_error_after_fault_rad"] == pytest.approx(local.metrics["tracking_error_after_fault_rad"], rel=1e-9)
    sup = json.loads((tmp_path / "supervisor.json").read_text())
    assert sup["timing"]["mode"] == "lockstep" and sup["cycles"] == 1200
    assert sup["timing"]["late_tpdo_cycles"] == 3  # only the silent m1, until it is isolated
    # Without the rig's report: the supervisor's own view (its estimate, no contact losses).
    alone = combine(load_scenario(path), sup, None)
    assert "contact_losses_redundant" not in alone.criteria and alone.metrics["contact_losses"] is None
    assert alone.metrics["modes"] == local.metrics["modes"] and alone.criteria["isolated_actuators"]["passed"]


def test_lockstep_with_the_rig_hosting_the_bus_gives_the_in_process_verdict(tmp_path):
    # Two processes: `hil rig -i hil-host` is the bus; the supervisor joins it with
    # python-can's socketcand client, unchanged, as it would join a real bus.
    path = _short_power_loss(tmp_path)
    local = run_scenario(load_scenario(path))
    port = free_tcp_port()
    report = tmp_path / "rig.json"
    rig = start_rig_process(path, hosted_bus_args(port), "lockstep", report)
    try:
        sv = subprocess.run([sys.executable, "-m", "redundant_hil", "supervisor", str(path), *socketcand_args(port),
                             "--timing", "lockstep", "--json", "--rig-report", str(report)],
                            capture_output=True, text=True, timeout=120)
        rig_out, _ = rig.communicate(timeout=120)
    finally:
        if rig.poll() is None:
            rig.kill()
    assert sv.returncode in (0, 1), sv.stderr
    assert rig.returncode == 0 and "stopped (NMT stop)" in rig_out, rig_out
    cross = json.loads(sv.stdout)
    _assert_same_verdict(cross, local)
    assert cross["metrics"]["contact_losses"] == local.metrics["contact_losses"]


def test_supervisor_side_needs_no_drive_emulation():
    code = "import sys, redundant_hil.tools.cmd_supervisor, redundant_hil.tools.crossprocess; print(' '.join(sorted(sys.modules)))"
    mods = set(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split())
    assert not {m for m in mods if m == "redundant_hil.drive" or m.startswith("redundant_hil.drive.")}
    assert "redundant_hil.tools.rig" not in mods and "numba" not in mods


SLOW_SINE = """
name = "arm2_slow_sine"
description = "arm2, a slow small sine: 1 kHz in real time across processes"
mechanism = "arm2"
[timing]
period_s = 0.001
duration_s = 1.5
mode = "realtime"
[trajectory]
kind = "sine"
offset_rad = [0.0, 1.0]
amplitude_rad = [0.05, 0.05]
frequency_hz = [0.3, 0.4]
ramp_s = 0.3
[control]
q0_rad = [0.0, 1.0]
[criteria]
max_tracking_error_rad = 0.02
max_contact_losses_redundant = 0
expected_modes = ["REDUNDANT"]
"""


def test_realtime_smoke_1khz_across_processes(tmp_path):
    # A slow motion: a TPDO that misses its cycle on a loaded machine then costs little.
    path = tmp_path / "arm2_slow_sine.toml"
    path.write_text(SLOW_SINE)
    out = realtime_crossprocess(1.5, path)
    print(json.dumps({k: v for k, v in out.items() if k != "criteria"}, indent=1))
    if out["end"]["cause"] == "safe_stop":
        # A starved host: the supervisor stopped the machine itself on its TPDO timing (and the
        # run ends there), never on an actuator.
        assert out["end"]["detail"].startswith(("TPDO timing", "TPDO latency")), out["end"]
    else:
        assert out["end"]["cause"] == "end" and out["cycles"] == 1500, out["end"]
    assert isinstance(out["overruns"], int) and isinstance(out["deadline_misses"], int)
    assert out["cycle_time_us"]["p50_us"] is not None and out["rig_work_per_sync_us"]["p50_us"] is not None
    assert "overruns" in out["criteria"]  # counted, and judged against max_overruns
    assert out["criteria"]["wrong_sign_setpoints"]["passed"]  # whatever the timing
    assert out["contact_losses"] is not None  # the rig's truth made it into the evaluation
    # Whatever the timing, it is never taken for an actuator fault (late TPDOs are timing).
    assert out["detections"] == [], out["detections"]
    failed = {k: c for k, c in out["criteria"].items() if k in PLANT_CRITERIA and not c["passed"]}
    if out["deadline_misses"] or out["late_tpdo_cycles"]:
        # A starved loop (a loaded machine) acts on late, mixed-cycle TPDOs: the plant criteria
        # are then reported, not asserted (timing is `hil bench`'s business, not a test's).
        print(f"real-time loop starved ({out['deadline_misses']} deadline misses, {out['late_tpdo_cycles']} cycles "
              f"with TPDOs late); plant criteria not asserted: failed {sorted(failed)}")
    else:
        assert not failed, failed
