"""`hil bench --quick --json`: structure and exactness of the report (never timing), and
the bit-accurate frame lengths of protocol.busload."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import can
import pytest

from redundant_hil.protocol import busload

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.timeout(900)  # the report's fixture runs `hil bench --quick`: minutes on a loaded machine


@pytest.fixture(scope="module")
def report():
    proc = subprocess.run([sys.executable, "-m", "redundant_hil", "bench", "--quick", "--json"], cwd=ROOT,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout)


def test_report_names_date_machine_and_every_section(report):
    m = report["machine"]
    assert m["date_utc"] and m["nproc"] >= 1 and m["python"] and m["numpy"] and m["numba"]
    assert report["quick"] is True
    assert set(report["sections"]) == {"allocation", "plant", "lockstep", "bus_load", "memory",
                                       "realtime_cross_process", "campaign_throughput", "failure_reaction",
                                       "startup"}
    start = report["sections"]["startup"]  # whole processes: `hil --help`, a warm `hil demo`
    assert 0 < start["help_s"] == min(start["help_all_runs_s"]) and len(start["help_all_runs_s"]) == 3
    assert 0 < start["warm_demo_s"] == min(start["warm_demo_all_runs_s"]) and len(start["warm_demo_all_runs_s"]) == 1
    assert isinstance(start["help_target_met"], bool) and isinstance(start["warm_demo_target_met"], bool)
    rt = report["sections"]["realtime_cross_process"]
    assert rt["cycles"] > 0 and rt["achieved_rate_hz"] > 0 and rt["cycle_time_us"]["p50_us"] > 0
    # the supervisor's own compute + I/O is part of the full SYNC -> RPDO cycle
    assert 0 < rt["compute_io_time_us"]["p50_us"] <= rt["cycle_time_us"]["p50_us"]
    idle = rt["supervisor_step_idle_gap"]
    assert idle["back_to_back"]["p50_us"] > 0 and idle["after_idle_gap"]["p50_us"] > 0 and idle["p50_ratio"] > 0
    assert 0.0 <= rt["miss_fraction"] <= 1.0 and isinstance(rt["target_p99_met"], bool)
    assert rt["topology"] == "hub" and rt["processes"] == 3 and rt["spin"] is False
    hosted = rt["rig_hosted_spinning"]  # the same loop with the rig hosting the bus, both sides spinning
    assert hosted["topology"] == "rig-hosted" and hosted["processes"] == 2 and hosted["spin"] is True
    assert hosted["achieved_rate_hz"] > 0 and 0 < hosted["compute_io_time_us"]["p50_us"] <= hosted["cycle_time_us"]["p50_us"]
    assert 0.0 <= hosted["miss_fraction"] <= 1.0 and isinstance(hosted["target_misses_met"], bool)
    for mode, w in rt["host_wake_lateness"].items():  # the host's own timing, no work done
        assert w["spin"] is (mode == "spinning") and w["seconds"] > 0
        assert 0 <= w["p50_us"] <= w["p99_us"] <= w["p99_9_us"] <= w["max_us"]
        assert 0.0 <= w["late_for_budget_fraction"] <= 1.0
    camp = report["sections"]["campaign_throughput"]
    assert camp["runs"] == 4 and camp["runs_per_s_1_worker"] > 0 and camp["runs_per_s_2_workers"] > 0
    assert report["checks"] and all(report["checks"].values()), [k for k, ok in report["checks"].items() if not ok]


def test_allocation_is_exact_and_agrees_with_cvxpy(report):
    alloc = report["sections"]["allocation"]
    assert set(alloc) == {"arm2", "wrist3", "rrr3"}
    assert [alloc[m]["k"] for m in ("arm2", "wrist3", "rrr3")] == [3, 4, 6]
    for r in alloc.values():
        assert r["max_violation"] == 0.0 and r["wrong_sign_count"] == 0
        assert r["max_rel_diff"] <= 1e-6
        assert r["fast_median_us"] > 0 and r["cvxpy_median_us"] > 0 and r["speedup_median"] > 0
    assert alloc["rrr3"]["pose_dependent_A"] is True


def test_plant_kernel_agrees_with_reference(report):
    for r in report["sections"]["plant"].values():
        assert r["max_rel_diff_kernel_vs_reference"] <= 1e-9 and r["same_contact_counts"]
        assert r["contact_losses"] > 0  # the comparison went through backlash events
        assert r["reference_us_per_substep"] > 0 and r["kernel_us_per_substep"] > 0


def test_lockstep_runs_are_sane(report):
    lock = report["sections"]["lockstep"]
    assert "demo" in lock and "arm2_baseline" in lock
    for name, r in lock.items():
        if "not_measured" in r:
            continue
        run = r["kernel"]
        assert run["real_time_factor"] > 0 and run["simulated_s_per_cpu_s"] > 0 and run["wall_us_per_cycle"] > 0
        assert run["wrong_sign_setpoints"] == 0
        assert run["contact_losses_redundant"] == 0
    assert lock["demo"]["target_real_time_factor"] == 20.0
    breakdown = lock["demo"]["breakdown_per_cycle"]
    assert {"supervisor_step_us", "rig_integrate_period_us", "bus_send_us", "supervisor_allocation_us"} <= set(breakdown)
    assert 0 < breakdown["rig_integrate_period_us"] <= breakdown["rig_handle_all_frames_us"]  # nested in handle
    for name in ("demo", "rrr3_circle"):  # the floor: the cycle's frames, allocation and plant, replayed alone
        floor = lock[name]["floor_per_cycle"]
        assert min(floor["frames_us"], floor["allocation_us"], floor["plant_us"]) > 0
        assert floor["total_us"] == pytest.approx(floor["frames_us"] + floor["allocation_us"] + floor["plant_us"], abs=0.2)
        run = lock[name]["kernel"]  # period = real-time factor x wall time per cycle
        assert floor["ceiling_real_time_factor"] == pytest.approx(run["real_time_factor"] * run["wall_us_per_cycle"] / floor["total_us"], rel=0.02)
        assert floor["logic_us"] == pytest.approx(lock[name]["kernel"]["wall_us_per_cycle"] - floor["total_us"], abs=0.2)
        assert floor["achieved_fraction_of_ceiling"] == pytest.approx(run["real_time_factor"] / floor["ceiling_real_time_factor"], rel=0.02)
        assert floor["logic_share_of_cycle"] == pytest.approx(floor["logic_us"] / run["wall_us_per_cycle"], abs=0.002)
        # the speed is the cycles': the boot's planning (the 3-RRR's failure plans) is apart
        assert run["timed_cycles"] >= 100 and run["whole_run_wall_s"] > run["timed_cycles"] * run["wall_us_per_cycle"] * 1e-6
        # side by side in the same run: the supervisor's numpy path, against the same ceiling
        ref = lock[name]["supervisor_reference"]
        assert ref["passed"] == run["passed"] and ref["timed_cycles"] == run["timed_cycles"] and len(ref["real_time_factor_all_runs"]) == 5
        assert ref["achieved_fraction_of_ceiling"] == pytest.approx(ref["real_time_factor"] / floor["ceiling_real_time_factor"], rel=0.02)
        assert ref["logic_share_of_cycle"] == pytest.approx(1 - floor["total_us"] / ref["wall_us_per_cycle"], abs=0.002)
    # the replay carries the run's own traffic: SYNC + 3 RPDOs + 3 TPDOs per cycle, plus heartbeats
    assert 7.0 < lock["demo"]["floor_per_cycle"]["frames_per_cycle"] < 7.6


def test_bus_load_per_scenario(report):
    loads = report["sections"]["bus_load"]
    shipped = {p.stem for p in (ROOT / "scenarios").glob("*.toml")}
    assert set(loads) == shipped
    for name, r in loads.items():
        assert "error" not in r, (name, r)
        assert r["status"] == busload.classify(r["mean_load"])
        assert r["frames"] > 0 and 0 < r["mean_load"] <= r["peak_load"] + 1e-9
        assert abs(sum(r["load_by_kind"].values()) - r["mean_load"]) < 1e-3
    # arm2 at 1 kHz: SYNC + 3 RPDO1 (4 bytes) + 3 TPDO1 (8 bytes) per cycle, plus heartbeats
    demo = loads["demo"]
    assert demo["load_by_kind"]["tpdo1"] == pytest.approx(3 * 135 / 1000, rel=1e-3)
    assert demo["load_by_kind"]["sync"] == pytest.approx(55 / 1000, rel=1e-3)


def test_memory_section(report):
    mem = report["sections"]["memory"]
    assert mem["long_run_s"] > mem["short_run_s"] > 0
    assert mem["rss_at_long_bytes"] > 0 and mem["rss_at_short_bytes"] > 0
    assert math.isfinite(mem["growth_bytes_per_simulated_s"])


def test_failure_reaction_against_the_fault_free_cycles(report):
    from redundant_hil.tools.bench_reaction import SCENARIOS, WINDOW_CYCLES

    section = report["sections"]["failure_reaction"]
    assert set(section) == set(SCENARIOS)
    for name, r in section.items():
        assert "error" not in r, (name, r)
        assert r["isolation_cycle"] > r["fault_free_max_cycle"] > 1 and r["fault_free_cycles"] > 100
        assert 0 < r["fault_free_p50_us"] <= r["fault_free_max_us"]
        assert 0 < r["isolation_cycle_us"] <= r["reaction_max_us"]
        assert r["isolation_cycle"] <= r["reaction_max_cycle"] < r["isolation_cycle"] + WINDOW_CYCLES
        assert r["ratio"] == pytest.approx(r["reaction_max_us"] / r["fault_free_max_us"], abs=1e-3)  # rounded to 3 decimals
        assert r["target_met"] is (r["reaction_max_us"] <= r["fault_free_max_us"])


# ---------------------------------------------------------------------------- protocol.busload
def test_frame_bits_worst_case_stuffing():
    # Davis et al. 2007: 8-byte standard frame 135 bits, extended 160; empty standard 55
    assert busload.frame_bits(8) == 135
    assert busload.frame_bits(8, extended_id=True) == 160
    assert busload.frame_bits(0) == 55
    assert busload.frame_bits(4) == 34 + 32 + 13 + (34 + 32 - 1) // 4
    assert busload.frame_bits(8, remote=True) == busload.frame_bits(0)
    with pytest.raises(ValueError):
        busload.frame_bits(9)


def test_message_bits_and_kinds():
    tpdo = can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False)
    assert busload.message_bits(tpdo) == 135 and busload.canopen_kind(tpdo) == "tpdo1"
    assert busload.canopen_kind(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)) == "sync"
    assert busload.canopen_kind(can.Message(arbitration_id=0x701, data=b"\x05", is_extended_id=False)) == "heartbeat"
    with pytest.raises(ValueError, match="FD"):
        busload.message_bits(can.Message(arbitration_id=0x181, data=bytes(12), is_fd=True, is_extended_id=False))


def test_static_cyclic_load_matches_the_measured_run(report):
    """arm2 at 1 kHz on 1 Mbit/s: 55 + 3 (95 + 135) bits per ms + 4 heartbeats of 65 bits per 10 ms."""
    expected = (55 + 3 * (95 + 135)) / 1e-3 / 1e6 + 4 * 65 / 0.01 / 1e6
    assert busload.cyclic_load_fraction(1_000_000, 1e-3, 3) == pytest.approx(expected)
    measured = report["sections"]["bus_load"]["arm2_baseline"]["mean_load"]
    assert busload.cyclic_load_fraction(1_000_000, 1e-3, 3) == pytest.approx(measured, abs=0.005)
    status, message = busload.check_load(busload.cyclic_load_fraction(1_000_000, 1e-3, 6), "rrr3")
    assert status == "error" and "rrr3" in message and "exceeds" in message
    assert busload.check_load(0.5)[0] == "ok" and busload.check_load(0.8)[0] == "warning"


def test_classify_thresholds_and_meter_windows():
    assert busload.classify(0.70) == "ok" and busload.classify(0.71) == "warning"
    assert busload.classify(1.0) == "warning" and busload.classify(1.01) == "error"
    meter = busload.BusLoadMeter(bitrate_bps=125_000, window_s=0.01)
    frame = can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False)
    for i in range(10):
        meter.add(frame, 0.001 * i)  # 10 frames in the first 10 ms window
    meter.add(frame, 0.015)
    assert meter.peak_load() == pytest.approx(10 * 135 / (125_000 * 0.01))
    summary = meter.summary(0.02)
    assert summary["mean_load"] == pytest.approx(11 * 135 / (125_000 * 0.02), rel=1e-5)
    assert summary["status"] == "ok" and summary["peak_status"] == "error"  # 59 % on average, a 108 % burst
    assert summary["load_by_kind"] == {"tpdo1": summary["mean_load"]}


def test_bus_load_of_a_scenario_that_loses_its_bus_is_measured_up_to_the_loss():
    """arm2_bus_lost loses every frame at 1.2 s and its supervisor ends the run 5 SYNCs
    later (LinkLost), by design: the bench reports the load up to there, not an error."""
    import dataclasses

    from redundant_hil.tools.bench import measure_bus_load
    from redundant_hil.tools.scenario import SCENARIO_DIR, load_scenario

    sc = dataclasses.replace(load_scenario(SCENARIO_DIR / "arm2_bus_lost.toml"), duration_s=1.4)
    r = measure_bus_load(sc)
    assert "error" not in r and r["ended"].startswith("link lost in cycle 1205 ")
    assert r["duration_s"] == pytest.approx(1.205) and 0.0 < r["mean_load"] < 1.0
