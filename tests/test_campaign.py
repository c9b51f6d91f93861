"""`hil campaign`: folder and sweep expansion, outputs, resumption, process pool, Dask, bad input.

Runs use a short arm2 scenario (0.6 s, fault at 0.4 s) so the whole file stays fast.
"""
from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from redundant_hil.tools.campaign import (
    CampaignError, Variant, _ResultsFile, campaign_throughput, expand, load_results, run_campaign, run_variant,
)  # fmt: skip
from redundant_hil.tools.cli import main
from redundant_hil.tools.scenario import SCENARIO_DIR, shipped_scenarios

SHORT_BASE = """
name = "short"
description = "arm2 sine, 0.6 s, silent torque loss on m1 at 0.4 s"
mechanism = "arm2"

[timing]
period_s = 0.001
duration_s = 0.6

[trajectory]
kind = "sine"
offset_rad = [0.0, 1.0]
amplitude_rad = [0.3, 0.2]
frequency_hz = [0.5, 0.7]

[control]
q0_rad = [0.0, 1.0]

[[faults]]
at_s = 0.4
target = "m1"
kind = "torque_loss"

[criteria]
expected_modes = ["REDUNDANT", "DEGRADED"]
"""


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


@pytest.fixture
def sweep3(tmp_path) -> Path:
    """Three short runs: torque loss on each drive of arm2."""
    write(tmp_path / "scen" / "short.toml", SHORT_BASE)
    return write(tmp_path / "sweep3.toml", 'base = "scen/short.toml"\n[sweep]\ndrive = ["m1", "m2", "m3"]\n')


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def jsonl_lines(path: Path) -> list[str]:
    return [line for line in path.read_text().splitlines() if line.strip()]


# ---------------------------------------------------------------------------- expansion
def test_folder_expands_to_every_toml_with_stable_ids(tmp_path):
    write(tmp_path / "b.toml", SHORT_BASE.replace('name = "short"', 'name = "short_m2"').replace('target = "m1"', 'target = "m2"'))
    write(tmp_path / "a.toml", SHORT_BASE)
    write(tmp_path / "notes.txt", "not a scenario")
    variants = expand(tmp_path)
    assert [v.name for v in variants] == ["short", "short_m2"]
    assert [v.params["drive"] for v in variants] == ["m1", "m2"]
    assert variants[0].params == {"fault_time_s": 0.4, "drive": "m1", "fault_kind": "torque_loss", "seed": 0}
    assert [v.run_id for v in expand(tmp_path)] == [v.run_id for v in variants]  # stable
    assert len({v.run_id for v in variants}) == 2
    write(tmp_path / "a.toml", SHORT_BASE.replace("at_s = 0.4", "at_s = 0.45"))
    assert expand(tmp_path)[0].run_id != variants[0].run_id  # a changed scenario is a new run


def test_sweep_is_the_cartesian_product_of_its_axes(tmp_path):
    write(tmp_path / "scen" / "short.toml", SHORT_BASE)
    sweep = write(tmp_path / "sw.toml", """
base = "scen/short.toml"
[sweep]
fault_time_s = [0.3, 0.4]
drive = ["m1", "m2", "m3"]
fault_kind = ["torque_loss", "power_loss"]
seed = [1, 2]
""")
    variants = expand(sweep)
    assert len(variants) == 24
    assert len({v.name for v in variants}) == len({v.run_id for v in variants}) == 24
    v = next(v for v in variants if v.params == {"fault_time_s": 0.3, "drive": "m2", "fault_kind": "power_loss", "seed": 2})
    assert v.name == "sw-t0.3-m2-power_loss-s2"
    assert v.data["faults"] == [{"at_s": 0.3, "target": "m2", "kind": "power_loss"}]
    assert v.data["noise"]["seed"] == 2
    assert v.data["timing"]["duration_s"] == 0.6  # the rest of the base is kept
    assert Path(v.path) == tmp_path / "scen" / "short.toml" and Path(v.source) == sweep
    # The axes in another order in the file: the same runs, the same ids (resumption is by content).
    swapped = write(tmp_path / "sw2.toml", """
base = "scen/short.toml"
name = "sw"
[sweep]
seed = [2, 1]
fault_kind = ["power_loss", "torque_loss"]
drive = ["m3", "m2", "m1"]
fault_time_s = [0.4, 0.3]
""")
    assert {w.run_id for w in expand(swapped)} == {v.run_id for v in variants}


def test_sweep_axes_left_out_come_from_the_base(tmp_path):
    write(tmp_path / "short.toml", SHORT_BASE)
    only_drive = expand(write(tmp_path / "d.toml", 'base = "short.toml"\nname = "d"\n[sweep]\ndrive = ["m2"]\n'))
    assert only_drive[0].data["faults"] == [{"at_s": 0.4, "target": "m2", "kind": "torque_loss"}]
    only_seed = expand(write(tmp_path / "s.toml", 'base = "short.toml"\n[sweep]\nseed = [5, 6]\n'))
    assert [v.data["faults"] for v in only_seed] == [[{"at_s": 0.4, "target": "m1", "kind": "torque_loss"}]] * 2
    assert [v.params["seed"] for v in only_seed] == [5, 6]


def test_shipped_sweep_expands_and_is_not_a_shipped_scenario():
    sweep = SCENARIO_DIR / "sweeps" / "arm2_fault_sweep.toml"
    variants = expand(sweep)
    assert len(variants) == 2 * 3 * 2 * 2
    assert {v.params["fault_kind"] for v in variants} == {"torque_loss", "power_loss"}
    assert sweep not in shipped_scenarios()


BAD_SWEEPS = {
    "unknown_key": ('base = "short.toml"\nbsae = 1\n[sweep]\nseed = [1]\n', ["bad.toml", "unknown key(s) ['bsae']"]),
    "unknown_axis": ('base = "short.toml"\n[sweep]\ndrives = ["m1"]\n', ["bad.toml", "unknown axis/axes ['drives']"]),
    "axis_not_a_list": ('base = "short.toml"\n[sweep]\ndrive = "m1"\n', ["bad.toml", "sweep.drive = 'm1'", "non-empty array"]),
    "empty_axis": ('base = "short.toml"\n[sweep]\nseed = []\n', ["bad.toml", "sweep.seed = []"]),
    "duplicate": ('base = "short.toml"\n[sweep]\nseed = [1, 1]\n', ["bad.toml", "sweep.seed", "duplicate"]),
    "bad_drive": ('base = "short.toml"\n[sweep]\ndrive = ["m1", "m9"]\n', ["bad.toml", "sweep.drive = 'm9'", "faults[0].target"]),
    "bad_kind": ('base = "short.toml"\n[sweep]\nfault_kind = ["melt"]\n', ["bad.toml", "sweep.fault_kind = 'melt'"]),
    "bad_time": ('base = "short.toml"\n[sweep]\nfault_time_s = [-1.0]\n', ["bad.toml", "sweep.fault_time_s = -1.0"]),
    "bad_seed": ('base = "short.toml"\n[sweep]\nseed = [1.5]\n', ["bad.toml", "sweep.seed = 1.5", "an integer seed"]),
    "no_base": ("[sweep]\nseed = [1]\n", ["bad.toml", "base = None"]),
    "base_missing": ('base = "nope.toml"\n[sweep]\nseed = [1]\n', ["nope.toml", "not found", "bad.toml"]),
    "no_sweep": ('base = "short.toml"\n', ["bad.toml", "[sweep]"]),
    "a_scenario": (SHORT_BASE, ["bad.toml", "a scenario file, not a sweep"]),
    "not_toml": ("base = \n", ["bad.toml", "not valid TOML"]),
}


@pytest.mark.parametrize("case", sorted(BAD_SWEEPS))
def test_bad_sweep_file_is_exit_2_naming_file_and_key(tmp_path, capsys, case):
    text, expected = BAD_SWEEPS[case]
    write(tmp_path / "short.toml", SHORT_BASE)
    sweep = write(tmp_path / "bad.toml", text)
    with pytest.raises(CampaignError):
        expand(sweep)
    assert main(["campaign", str(sweep), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    for part in expected:
        assert part in err, f"{part!r} not in {err!r}"
    assert not (tmp_path / "out").exists()


def test_bad_folder_and_bad_scenario_in_folder(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["campaign", str(tmp_path / "empty")]) == 2
    assert "no *.toml scenario files" in capsys.readouterr().err
    write(tmp_path / "f" / "bad.toml", SHORT_BASE.replace("[timing]", "[timing]\nperiod = 1"))
    assert main(["campaign", str(tmp_path / "f")]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "period" in err
    write(tmp_path / "base_no_fault.toml", SHORT_BASE.split("[[faults]]")[0])
    sweep = write(tmp_path / "nf.toml", 'base = "base_no_fault.toml"\n[sweep]\ndrive = ["m1"]\n')
    assert main(["campaign", str(sweep)]) == 2
    assert "sweep.fault_time_s missing" in capsys.readouterr().err


# ---------------------------------------------------------------------------- results file
def test_crashed_and_torn_entries_are_not_finished(tmp_path):
    entry = run_variant(Variant("x1", "broken", {"mechanism": "nope"}, str(tmp_path / "b.toml"), "b.toml", {}))
    assert entry["passed"] is False and entry["result"] is None and "ScenarioError" in entry["error"]
    good = {"run_id": "g1", "name": "g", "passed": True, "error": None, "result": {"criteria": {}}}
    path = tmp_path / "results.jsonl"
    path.write_text(json.dumps(entry) + "\n" + json.dumps(good) + "\n" + '{"run_id": "t1", "na')
    assert list(load_results(path)) == ["g1"]  # the crash is rerun, the torn line ignored
    results = _ResultsFile(path)
    results.append({**good, "run_id": "g2"})
    results.close()
    assert list(load_results(path)) == ["g1", "g2"]  # appended on a fresh line after the torn one


# ---------------------------------------------------------------------------- running
def test_process_pool_outputs_and_resume(sweep3, tmp_path, capsys):
    out = tmp_path / "out"
    jsonl = out / "results.jsonl"
    # 1. Two of three runs on a 2-worker pool, then stop (as if interrupted).
    rc = main(["campaign", str(sweep3), "--workers", "2", "--out", str(out), "--max-runs", "2", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 1 and (doc["ran"], doc["skipped"], doc["pending"]) == (2, 0, 1)
    first = jsonl_lines(jsonl)
    assert len(first) == 2
    assert len({json.loads(line)["worker"] for line in first}) == 2  # two processes ran them

    # 2. Rerun: only the missing run is run; finished entries are untouched.
    rc = main(["campaign", str(sweep3), "--workers", "2", "--out", str(out), "--progress"])
    captured = capsys.readouterr()
    assert "1 run(s) now, 2 already finished" in captured.out
    assert "3/3" in captured.err  # the forced progress bar
    lines = jsonl_lines(jsonl)
    assert lines[:2] == first and len(lines) == 3

    rows = read_csv(out / "results.csv")
    assert [r["name"] for r in rows] == ["sweep3-m1", "sweep3-m2", "sweep3-m3"]
    assert [r["drive"] for r in rows] == ["m1", "m2", "m3"]
    assert {r["fault_kind"] for r in rows} == {"torque_loss"} and {r["fault_time_s"] for r in rows} == {"0.4"}
    for key in ("detection_latency_s", "tracking_error_before_fault_rad", "tracking_error_after_fault_rad",
                "contact_losses_REDUNDANT", "contact_losses_DEGRADED", "contact_losses_SAFE_STOP", "wall_s"):  # fmt: skip
        assert rows[0][key] != "", key
    assert 0 < float(rows[0]["detection_latency_s"]) <= 0.02  # m1's silent torque loss is found in ~10 ms
    full = json.loads((out / "results.json").read_text())
    assert [e["name"] for e in full] == [r["name"] for r in rows]
    for e, r in zip(full, rows):
        assert set(e["result"]) == {"scenario", "passed", "criteria", "metrics", "events", "end"}
        assert e["result"]["scenario"] == e["name"] and str(e["passed"]) == r["passed"]
    all_passed = all(e["passed"] for e in full)
    assert rc == (0 if all_passed else 1)
    assert "torque_loss" in captured.out and "total" in captured.out  # the summary table

    # 3. Drop one entry from the results file: exactly that run is run again.
    m2 = next(line for line in lines if json.loads(line)["name"] == "sweep3-m2")
    jsonl.write_text("".join(line + "\n" for line in lines if line != m2))
    result = run_campaign(sweep3, out, workers=2)
    assert (result.ran, result.skipped, result.pending) == (1, 2, 0)
    assert json.loads(jsonl_lines(jsonl)[-1])["name"] == "sweep3-m2"


def test_ctrl_c_keeps_finished_runs(sweep3, tmp_path):
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "redundant_hil", "campaign", str(sweep3), "--workers", "1", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while not ((out / "results.jsonl").exists() and (out / "results.jsonl").read_text().endswith("\n")):
            assert proc.poll() is None and time.monotonic() < deadline, "campaign ended before a run finished"
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        proc.kill()
    finished = jsonl_lines(out / "results.jsonl")
    if len(finished) < 3:  # (on a very slow machine the campaign may be complete before the signal)
        assert proc.returncode == 130, stderr
        assert "interrupted" in stderr and "Traceback" not in stderr
    assert len(read_csv(out / "results.csv")) == len(finished)
    assert all(json.loads(line)["result"] is not None for line in finished)


@pytest.mark.timeout(150)
def test_dask_local_cluster(sweep3, tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    variants = expand(sweep3)[:2]
    with distributed.LocalCluster(processes=True, n_workers=2, threads_per_worker=1, host="127.0.0.1", dashboard_address=None) as cluster:
        result = run_campaign(variants, tmp_path / "out", scheduler=cluster.scheduler_address)
    assert (result.ran, result.pending) == (2, 0)
    assert all(e["error"] is None for e in result.entries.values())
    assert [r["name"] for r in read_csv(tmp_path / "out" / "results.csv")] == ["sweep3-m1", "sweep3-m2"]


def test_bad_scheduler_address_is_exit_2(sweep3, tmp_path, capsys, monkeypatch):
    pytest.importorskip("dask.distributed")
    monkeypatch.setattr("redundant_hil.tools.campaign.DASK_CONNECT_TIMEOUT_S", 1)
    assert main(["campaign", str(sweep3), "--scheduler", "tcp://127.0.0.1:1", "--out", str(tmp_path / "o")]) == 2
    assert "cannot connect" in capsys.readouterr().err


def test_campaign_throughput_is_runs_per_second(sweep3):
    rate = campaign_throughput(expand(sweep3)[:1], workers=1)
    assert rate > 0  # the number is for `hil bench`; no timing assertion here


def test_runs_are_started_longest_first():
    from redundant_hil.tools.campaign import Variant, longest_first

    runs = [Variant(run_id=str(i), name=f"r{i}", data={"timing": {"duration_s": d}}, path="", source="")
            for i, d in enumerate([1.0, 4.0, 2.5, 4.0])]
    assert [v.run_id for v in longest_first(runs)] == ["1", "3", "2", "0"]  # stable among equals
