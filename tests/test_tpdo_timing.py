"""TPDOs that arrive late: a latency that all drives share is timing, not an actuator fault.

A slow adapter, a loaded host or a rig that runs behind makes every TPDO some SYNCs older
than the window it arrives in. The supervisor must then neither isolate a healthy drive
(it used to take the stale torques for stuck drives and stop the machine) nor close its
loop on data too old; and a real fault must still be found while the TPDOs are late.
"""
from __future__ import annotations

import numpy as np
import pytest

from redundant_hil.supervisor import fdir
from redundant_hil.tools.scenario import SCENARIO_DIR, load_scenario, run_scenario


def _delayed(tmp_path, delay_cycles: int, base: str = "arm2_bus_delay", extra: str = "") -> object:
    """arm2_bus_delay (TPDOs held for 0.5 s from t = 1 s) with another delay, or ``base``
    with that delay appended as a fault."""
    text = (SCENARIO_DIR / f"{base}.toml").read_text()
    if base == "arm2_bus_delay":
        text = text.replace("delay_cycles = 1", f"delay_cycles = {delay_cycles}")
    text += extra
    path = tmp_path / f"{base}_{delay_cycles}.toml"
    path.write_text(text)
    return run_scenario(load_scenario(path))


@pytest.mark.parametrize("delay_cycles", [2, 4])
def test_a_latency_all_drives_share_is_no_actuator_fault(tmp_path, delay_cycles):
    result = _delayed(tmp_path, delay_cycles)
    assert result.passed, {k: c for k, c in result.criteria.items() if not c["passed"]}
    assert result.metrics["detections"] == []
    ages = result.metrics["tpdo_age_cycles"]
    assert ages.get(str(delay_cycles), 0) > 300  # most of the 500 delayed cycles were seen at their age
    assert set(ages) <= {"-1", "0", str(delay_cycles)}


def test_a_latency_beyond_the_limit_stops_the_machine_without_blaming_a_drive(tmp_path):
    # 3 SYNCs late, then 7: each onset is a silence shorter than a lost link (5 SYNCs), and
    # TPDOs 7 SYNCs old are more than max_tpdo_age_syncs (4).
    later = "\n[[faults]]\nat_s = 1.3\ntarget = \"bus\"\nkind = \"delay\"\nduration_s = 0.2\ndelay_cycles = 7\n"
    text = (SCENARIO_DIR / "arm2_bus_delay.toml").read_text().replace("delay_cycles = 1", "delay_cycles = 3")
    text = text.replace("duration_s = 0.5", "duration_s = 0.3") + later
    path = tmp_path / "arm2_bus_delay_growing.toml"
    path.write_text(text)
    result = run_scenario(load_scenario(path))
    assert result.metrics["modes"] == ["REDUNDANT", "SAFE_STOP"]
    assert result.metrics["detections"] == []
    stop = result.events[-1]
    assert stop["cause"] == "TPDO latency" and stop["actuator"] is None
    assert "7 SYNCs old" in stop["detail"]
    assert result.end["cause"] == "safe_stop"


def test_a_silence_longer_than_any_usable_tpdo_is_a_lost_link(tmp_path):
    # TPDOs held 8 SYNCs at once: 5 SYNCs with nothing from any drive is the rig or the bus
    # gone, not an actuator: SAFE_STOP on no drive, and the run ends there (exit class 4).
    result = _delayed(tmp_path, 8)
    assert result.metrics["modes"] == ["REDUNDANT", "SAFE_STOP"]
    assert result.metrics["detections"] == []
    stop = result.events[-1]
    assert stop["cause"] == "link lost" and stop["actuator"] is None
    assert result.end["cause"] == "link_lost" and result.exit_code() == 4
    assert abs(result.end["t_s"] - 1.005) < 1e-9  # onset at 1.0 s + 5 SYNCs
    assert result.end["stop_frames"] == ["quick stop nodes 1, 2, 3", "SYNC", "NMT stop nodes 1, 2, 3"]


def test_a_stuck_drive_is_still_found_while_the_tpdos_run_late(tmp_path):
    late = "\n[[faults]]\nat_s = 0.8\ntarget = \"bus\"\nkind = \"delay\"\nduration_s = 1.5\ndelay_cycles = 3\n"
    result = _delayed(tmp_path, 3, base="arm2_torque_stuck_m1", extra=late)
    assert result.passed, {k: c for k, c in result.criteria.items() if not c["passed"]}
    assert [(d["line"], d["kind"]) for d in result.metrics["detections"]] == [("m1", "torque_stuck")]
    assert "3 SYNCs old" in result.metrics["detections"][0]["detail"]


def _line_detector_inputs(rng, k=3, rows=6):
    live = rng.random(k) < 0.8
    expected = np.cumsum(rng.normal(0.0, 0.01, (rows, k)), axis=0)[::-1].copy()
    torque = expected[rng.integers(0, rows)] + rng.normal(0.0, 0.002, k)
    applied = expected[0] + rng.normal(0.0, 0.01, k)
    quantum = np.full(k, 0.001)
    predicted = np.where(rng.random(k) < 0.5, np.nan, rng.normal(0.0, 50.0, k))
    counts = rng.integers(0, 3, k).astype(float)
    state = rng.integers(0, 3, (fdir.LINE_STATE_ROWS, k)).astype(float)
    limits = np.array([3.0, 0.05, 2.0, 6.0, 30.0, 4.0, 50.0, 8.0, 3.0, 500.0, 1.0])
    age = np.array([rng.integers(-1, rows - 1), rng.integers(0, 5), 0], np.int64)
    score = rng.random(rows - 1) * 5.0
    return live, torque, expected, applied, quantum, predicted, counts, state, limits, age, score, bool(rng.random() < 0.8)


def test_compiled_line_detectors_equal_the_numpy_reference():
    rng = np.random.default_rng(7)
    for _ in range(300):
        args = _line_detector_inputs(rng)
        copies = [a.copy() for a in args[:-1]] + [args[-1]]
        alarms = fdir.update_line_detectors(*args)
        reference = fdir.update_line_detectors.py_func(*copies)
        assert alarms == reference
        for got, want in zip(args[:-1], copies[:-1]):
            np.testing.assert_array_equal(got, want)


def test_one_line_alone_cannot_make_the_tpdos_look_older():
    """A stuck line's constant torque fits ever older expectations; with the other lines
    still fitting age 0 the age stays, and the stuck line counts."""
    k, rows = 3, 6
    ramp = np.array([0.02, 0.015, 0.001])  # N m per SYNC
    expected = np.array([ramp * (10 - d) for d in range(rows)])  # row d: d SYNCs ago
    torque = expected[0].copy()
    torque[0] = expected[3, 0]  # line 0 still reports what it had 3 SYNCs ago
    state = np.zeros((fdir.LINE_STATE_ROWS, k))
    age = np.zeros(3, np.int64)
    limits = np.array([3.0, 0.05, 2.0, 6.0, 30.0, 4.0, 50.0, 8.0, 3.0, 500.0, 1.0])
    args = (np.ones(k, bool), torque, expected, expected[0], np.full(k, 0.001), np.full(k, np.nan), np.zeros(k), state, limits,
            age, np.zeros(rows - 1), True)
    assert fdir.update_line_detectors(*args) == 0  # one cycle off: counting, no alarm yet (limits[2] = 2)
    assert age[fdir.AGE_TAKEN] == 0
    assert state[fdir.STUCK_CYCLES].tolist() == [1.0, 0.0, 0.0]
    assert fdir.update_line_detectors(*args) == fdir.ALARM_STUCK << 0  # a second cycle off: line 0's stuck alarm, and only its
    state[:] = 0.0
    torque[0], torque[2] = expected[0, 0], expected[3, 2] - 0.1  # now line 2, twice
    fdir.update_line_detectors(*args)
    assert fdir.update_line_detectors(*args) == fdir.ALARM_STUCK << 4
    torque[0], torque[2] = expected[3, 0], expected[0, 2]
    # The same staleness on two lines is a shared latency: the age is acquired anew, nothing counts.
    torque[1] = expected[3, 1]
    state[:] = 0.0
    fdir.update_line_detectors(*args)
    assert age[fdir.AGE_TAKEN] == -1 and not state[fdir.STUCK_CYCLES].any()


def test_a_bus_that_keeps_dropping_frames_stops_the_machine_on_no_drive(tmp_path):
    """Loss bursts every 20 ms: fault detection never gets 20 steady cycles, so after
    max_unmonitored_s the supervisor stops the machine itself ("TPDO timing")."""
    bursts = "".join(f"\n[[faults]]\nat_s = {1.0 + 0.02 * i:.2f}\ntarget = \"bus\"\nkind = \"loss_burst\"\nduration_s = 0.003\n"
                     for i in range(25))
    text = (SCENARIO_DIR / "arm2_bus_loss_burst.toml").read_text().split("[[faults]]")[0] + bursts + "\n[criteria]\n"
    path = tmp_path / "arm2_bursts.toml"
    path.write_text(text)
    result = run_scenario(load_scenario(path))
    assert result.metrics["detections"] == []
    stop = result.events[-1]
    assert stop["mode"] == "SAFE_STOP" and stop["cause"] == "TPDO timing" and stop["actuator"] is None
    assert 1.25 <= stop["t_s"] <= 1.3  # 0.25 s after the first burst


def test_a_frozen_encoder_whose_shaft_creeps_away_is_found_the_threshold_does_not_follow():
    """Line 0's counts freeze while the other lines' prediction of it creeps off by 3 counts
    a cycle: each sample is under the threshold, and learnt they would lift it with the
    ramp. The noise is not learnt from a still run as long as the test's: the alarm comes
    once the creep passes max(30, 8 s) -- s as learnt before the freeze."""
    k = 3
    rng = np.random.default_rng(3)
    limits = np.array([3.0, 0.05, 2.0, 6.0, 30.0, 4.0, 50.0, 8.0, 3.0, 500.0, 1.0])
    state = np.zeros((fdir.LINE_STATE_ROWS, k))
    age = np.zeros(3, np.int64)
    counts = np.zeros(k)
    expected = np.zeros((6, k))

    def cycle(c, frozen):
        if not frozen:
            counts[0] = c
        counts[1:] = c
        predicted = counts + rng.normal(0.0, 5.0, k)
        if frozen:
            predicted[0] = counts[0] + 3.0 * (c - frozen) + rng.normal(0.0, 5.0)
        return fdir.update_line_detectors(np.ones(k, bool), np.zeros(k), expected, np.zeros(k), np.full(k, 0.001),
                                          predicted, counts.astype(float), state, limits, age, np.zeros(5), True)

    for c in range(600):  # moving, the noise (s ~ 5 counts) learnt
        assert cycle(c, 0) == 0
    threshold = fdir.frozen_threshold(state, limits, 0)
    assert 30.0 < threshold < 240.0  # learning down from the 30-count prior
    alarm = next(c for c in range(600, 1200) if cycle(c, 600) and state[fdir.FROZEN_OVER_CYCLES, 0] >= 3)
    assert alarm - 600 <= threshold / 3.0 + 8  # once the creep passes it, and 3 cycles over
    assert fdir.frozen_threshold(state, limits, 0) == pytest.approx(threshold, rel=0.05)
