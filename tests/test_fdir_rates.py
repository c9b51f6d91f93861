"""Detection quality as rates: the campaign's quality report (classification, observability,
outputs) and small versions of the shipped sweeps (scenarios/sweeps/*_fault_free_sweep.toml,
*_fault_rates_sweep.toml) that assert the rates: no false isolation, every observable fault
isolated on the right actuator with the right class within its budget."""
from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from redundant_hil.tools.campaign import CampaignError, expand, run_campaign
from redundant_hil.tools.campaign_quality import CONFUSION_PNG, QUALITY_JSON, QUALITY_MD, classify, quality_report, toml_text
import numpy as np

from redundant_hil.supervisor.fdir import SilenceDetector
from redundant_hil.tools.scenario import SCENARIO_DIR, parse_scenario

SWEEPS = SCENARIO_DIR / "sweeps"


def _entry(kind=None, drive="m1", at_s=1.0, observable_s=1.0, detections=(), budget_s=0.02, seed=1):
    faults = [] if kind is None else [{"target": drive, "kind": kind, "at_s": at_s, "budget_s": budget_s, "observable_s": observable_s}]
    dets = [{"line": line, "kind": k, "t_s": t, "detail": "d"} for line, k, t in detections]
    return {"run_id": f"id{kind}{drive}{at_s}{seed}{len(dets)}", "name": f"run-{kind}-{drive}-s{seed}", "params": {"seed": seed},
            "observability": {"duration_s": 2.2, "startup_s": 0.2, "faults": faults},
            "result": {"criteria": {}, "metrics": {"mechanism": "arm2", "detections": dets}}}


def _silence_at_one_percent() -> SilenceDetector:
    """A detector that has learnt a 1 % loss rate on three drives (it needs 5 lost frames)."""
    det = SilenceDetector(3, 3)
    every, healthy = np.ones(3, bool), np.ones(3, bool)
    for c in range(6000):
        alive = every.copy()
        if c % 100 in (0, 33, 66):  # each drive loses 1 TPDO in 100
            alive[(c % 100) // 33] = False
        det.update(alive, healthy)
    assert det.cycles == 5
    return det


def test_silence_needs_five_lost_frames_at_one_percent_loss_probes_included():
    healthy, dead = np.ones(3, bool), np.array([True, False, True])
    det = _silence_at_one_percent()
    assert [det.update(dead, healthy) for _ in range(4)] == [[]] * 4 and det.missing[1] == 4
    assert det.update(dead, healthy) == [1]  # 5 silent SYNCs, no probe answered or not
    det = _silence_at_one_percent()
    # Probes sent on each silent SYNC, answered within one: 0, 1, then 2 left unanswered.
    found = [det.update(dead, healthy, [0, n, 0]) for n in (0, 1, 2)]
    assert found == [[], [], [1]]  # 3 silent SYNCs + 2 unanswered probes
    det = _silence_at_one_percent()
    assert [det.update(dead, healthy, [0, 5, 0]) for _ in range(3)] == [[], [], [1]]  # never under 3 SYNCs
    det = _silence_at_one_percent()
    # Answered probes (a powered drive whose TPDOs are lost) add nothing.
    assert [det.update(dead, healthy, [0, 0, 0]) for _ in range(4)] == [[], [], [], []]


def test_silence_of_several_drives_counts_for_each_unless_every_drive_is_silent():
    healthy = np.ones(3, bool)
    only_b, b_and_c, none = np.array([True, False, True]), np.array([True, False, False]), np.zeros(3, bool)
    # b dead; c loses TPDOs on b's first two silent SYNCs: b's silence still counts each time.
    det = SilenceDetector(3, 3)
    assert det.update(b_and_c, healthy) == [] and det.update(b_and_c, healthy) == [] and det.silent_lines() == [1, 2]
    assert det.update(only_b, healthy, [0, 2, 0]) == [1] and det.lost == 2  # c's two lost frames are learnt
    # Every drive silent (the bus): counts for none, and a count already running holds.
    det = SilenceDetector(3, 3)
    assert det.update(only_b, healthy) == [] and [det.update(none, healthy) for _ in range(5)] == [[]] * 5
    assert det.missing == [0, 1, 0]
    # On a bus seen to lose 1 %, two silent drives that answer their probes are never isolated.
    det = _silence_at_one_percent()
    assert [det.update(b_and_c, healthy, [0, 0, 0]) for _ in range(4)] == [[]] * 4
    det = _silence_at_one_percent()
    found = [det.update(b_and_c, healthy, [0, n, 0]) for n in (0, 1, 2)]
    assert found == [[], [], [1]]  # b's probes unanswered, c's answered


def test_classification_of_fault_runs():
    assert classify(_entry("torque_stuck", detections=[("m1", "torque_stuck", 1.015)]))["outcome"] == "right"
    assert classify(_entry("torque_stuck", detections=[("m1", "torque_stuck", 1.025)]))["outcome"] == "late"
    # Latency counts from when the fault could show: observable 0.5 s after the onset.
    late_show = classify(_entry("torque_stuck", observable_s=1.5, detections=[("m1", "torque_stuck", 1.51)]))
    assert late_show["outcome"] == "right" and late_show["latency_s"] == pytest.approx(0.51)
    assert late_show["latency_from_observable_s"] == pytest.approx(0.01)
    assert classify(_entry("torque_stuck", detections=[("m2", "torque_stuck", 1.005)]))["outcome"] == "wrong_actuator"
    assert classify(_entry("torque_stuck", detections=[("m1", "torque_loss", 1.005)]))["outcome"] == "wrong_class"
    assert classify(_entry("torque_stuck", detections=[("m3", "encoder_frozen", 0.3)]))["outcome"] == "early"
    assert classify(_entry("torque_stuck"))["outcome"] == "missed"
    assert classify(_entry("torque_stuck", observable_s=None))["outcome"] == "not_observable"
    assert classify(_entry())["outcome"] == "quiet"
    assert classify(_entry(detections=[("m3", "silent", 0.4)]))["outcome"] == "false_alarm"


def test_report_counts_rates_apart_and_lists_the_worst():
    entries = [_entry(seed=s) for s in range(3)] + [_entry(detections=[("m3", "encoder_frozen", 0.25)], seed=9)]
    entries += [_entry("torque_stuck", detections=[("m1", "torque_stuck", 1.01)], seed=s) for s in range(4)]
    entries += [_entry("torque_stuck", observable_s=None, seed=5), _entry("torque_stuck", seed=6)]
    report = quality_report(entries)
    ff = report["fault_free"]["arm2"]
    assert (ff["runs"], ff["false_isolations"], ff["runs_with_false_isolation"]) == (4, 1, 1)
    assert ff["per_hour"] == pytest.approx(1 / (4 * 2.0 / 3600), rel=1e-3)
    row = report["faults"][0]
    assert (row["runs"], row["within_budget"], row["missed"], row["not_observable"]) == (6, 4, 1, 1)
    assert row["latency_p50_ms"] == row["latency_max_ms"] == pytest.approx(10.0)
    assert report["isolation_rate"] == pytest.approx(4 / 5)  # the unobservable run is counted apart
    assert report["confusion"]["torque_stuck"]["not observable"] == 1
    assert report["confusion"]["none"]["encoder_frozen"] == 1
    assert [w["seed"] for w in report["worst"][:2]] == [9, 6]  # the false alarm and the miss first


def test_seed_ranges_and_disturbance_sets_expand(tmp_path):
    variants = expand(SWEEPS / "arm2_fault_free_sweep.toml")
    assert len(variants) == 1000 and len({v.run_id for v in variants}) == 1000
    by = {v.name: v.data for v in variants}
    assert by["arm2_ff-noise-s7"]["noise"] == {"motor_counts": 0.5, "seed": 7, "tpdo_loss": 0.0}
    assert by["arm2_ff-model_error-s7"]["model_error"] == {"inertia_scale": 1.05, "stiffness_scale": 0.95}
    assert by["arm2_ff-model_error-s7"]["noise"]["motor_counts"] == 0.0
    assert by["arm2_ff-all-s250"]["noise"] == {"motor_counts": 0.5, "seed": 250, "tpdo_loss": 0.01}
    for mech in ("arm2", "wrist3", "rrr3"):
        assert len(expand(SWEEPS / f"{mech}_fault_free_sweep.toml")) >= 1000
        assert len(expand(SWEEPS / f"{mech}_fault_rates_sweep.toml")) >= 500
    bad = tmp_path / "bad.toml"
    bad.write_text(f'base = "{SCENARIO_DIR / "arm2_noise_model_error.toml"}"\n[sweep]\nseed = {{first = 1, count = 0}}\n')
    with pytest.raises(CampaignError, match="sweep.seed"):
        expand(bad)
    bad.write_text(f'base = "{SCENARIO_DIR / "arm2_noise_model_error.toml"}"\n[sweep]\ndisturbance = ["fog"]\n')
    with pytest.raises(CampaignError, match=r"no \[disturbances.fog\] table"):
        expand(bad)


def test_replay_files_are_the_runs_scenarios():
    v = expand(SWEEPS / "arm2_fault_rates_sweep.toml")[0]
    text = toml_text(v.data)
    assert tomllib.loads(text) == v.data
    assert parse_scenario(tomllib.loads(text)).name == v.name


def _sweep(tmp_path: Path, name: str, base: str, axes: str, duration_s: float) -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(f'base = "{SWEEPS / base}"\nname = "{name}"\n[sweep]\ndisturbance = ["short"]\n{axes}\n'
                    f"[disturbances.short]\ntiming = {{duration_s = {duration_s}}}\n")
    return path


@pytest.mark.timeout(600)
def test_small_sweeps_hold_the_rates(tmp_path):
    """Seeds 1.. of the shipped disturbance set (all combined): no false isolation on any
    mechanism; one fault of every class on every arm2 drive isolated right within budget,
    or classed not observable by the report's criterion."""
    sweeps = [
        _sweep(tmp_path, "arm2_ff", "../arm2_noise_model_error.toml", "seed = {first = 1, count = 16}", 1.2),
        _sweep(tmp_path, "rrr3_ff", "rrr3_circle_disturbed.toml", "seed = {first = 1, count = 12}", 1.5),
        _sweep(tmp_path, "wrist3_ff", "wrist3_disturbed.toml", "seed = {first = 1, count = 6}", 1.0),
        _sweep(tmp_path, "arm2_faults", "../arm2_noise_model_error.toml",
               'fault_time_s = [0.9]\ndrive = ["m1", "m2", "m3"]\n'
               'fault_kind = ["power_loss", "internal", "torque_loss", "torque_stuck", "encoder_frozen"]\nseed = [3]', 1.2),
        # Cases the rules were changed for (docs/fdir_rates.md): b1's loss where the model-error
        # bound is high; m1 frozen while its shaft creeps off the reading; a power loss with
        # another drive's TPDOs lost on the SYNCs after it; a loss right after two TPDOs lost
        # on one SYNC (a measurement gap before).
        _sweep(tmp_path, "rrr3_b1_loss", "rrr3_circle_disturbed.toml",
               'fault_time_s = [1.2]\ndrive = ["b1"]\nfault_kind = ["torque_loss"]\nseed = [1]', 1.3),
        _sweep(tmp_path, "wrist3_m1_frozen", "wrist3_disturbed.toml",
               'fault_time_s = [0.7]\ndrive = ["m1"]\nfault_kind = ["encoder_frozen"]\nseed = [3]', 1.0),
        _sweep(tmp_path, "wrist3_at_1s1", "wrist3_disturbed.toml",
               'fault_time_s = [1.1]\ndrive = ["m1"]\nfault_kind = ["power_loss"]\nseed = [6]', 1.2),
        _sweep(tmp_path, "wrist3_m2_loss", "wrist3_disturbed.toml",
               'fault_time_s = [1.1]\ndrive = ["m2"]\nfault_kind = ["torque_loss"]\nseed = [9]', 1.2),
    ]
    variants = [v for s in sweeps for v in expand(s)]
    result = run_campaign(variants, tmp_path / "out", workers=2, progress=False)
    assert result.pending == 0
    report = json.loads((tmp_path / "out" / QUALITY_JSON).read_text())
    assert (tmp_path / "out" / QUALITY_MD).exists() and (tmp_path / "out" / CONFUSION_PNG).stat().st_size > 0
    for mech in ("arm2", "rrr3", "wrist3"):
        assert report["fault_free"][mech]["false_isolations"] == 0, report["worst"]
    for r in report["faults"]:
        if r["mechanism"] != "arm2":
            assert r["within_budget"] == r["runs"] == 1, (r, report["worst"])
    rows = [r for r in report["faults"] if r["mechanism"] == "arm2"]
    assert sum(r["runs"] for r in rows) == 15
    for r in rows:
        # Seed 3 at 0.9 s: another drive loses a TPDO on a SYNC the dead one is silent (the
        # silence still counts for it), and the 1 % loss needs 5 lost frames: 3 silent SYNCs and
        # 2 unanswered SDO probes.
        assert r["within_budget"] + r["not_observable"] == r["runs"], (r, report["worst"])
        assert r["early"] == r["missed"] == r["then_false"] == 0, (r, report["worst"])
