"""A campaign folder takes one campaign at a time and keeps no torn line (tools/campaign_folder.py)."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from redundant_hil.tools import campaign_folder
from redundant_hil.tools.campaign import CampaignError, load_results, run_campaign


def test_a_second_campaign_on_the_same_folder_is_refused(tmp_path):
    with campaign_folder.acquire(tmp_path, CampaignError):
        with pytest.raises(CampaignError, match=r"another campaign \(pid \d+\) is writing to this folder"):
            campaign_folder.acquire(tmp_path, CampaignError)
        with pytest.raises(CampaignError, match="another campaign"):
            run_campaign([], tmp_path, progress=False)
    with campaign_folder.acquire(tmp_path, CampaignError):  # released: free again
        pass


def test_the_lock_is_refused_across_processes_and_freed_when_the_holder_dies(tmp_path):
    code = ("import sys, time; from tools import campaign_folder; from tools.campaign import CampaignError; "
            f"lock = campaign_folder.acquire(__import__('pathlib').Path({str(tmp_path)!r}), CampaignError); "
            "print('held', flush=True); time.sleep(30)")
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        out = subprocess.run([sys.executable, "-m", "redundant_hil", "campaign", "scenarios/sweeps/arm2_fault_sweep.toml", "--out", str(tmp_path)],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 2 and f"pid {holder.pid}" in out.stderr and "Traceback" not in out.stderr
    finally:
        holder.kill()
        holder.wait()
    with campaign_folder.acquire(tmp_path, CampaignError):
        pass


def test_torn_and_malformed_lines_are_removed(tmp_path):
    path = tmp_path / "results.jsonl"
    good = [{"run_id": "a", "passed": True}, {"run_id": "b", "passed": False}]
    path.write_text(json.dumps(good[0]) + "\n" + "not json\n" + json.dumps(good[1]) + "\n" + '{"run_id": "c", "pas')
    assert campaign_folder.repair(path) == 2
    assert [json.loads(line) for line in path.read_text().splitlines()] == good
    assert path.read_text().endswith("\n")
    assert campaign_folder.repair(path) == 0  # a clean file is left alone


def test_run_campaign_repairs_the_results_file_before_resuming(tmp_path):
    entry = {"run_id": "x", "passed": True}
    (tmp_path / "results.jsonl").write_text(json.dumps(entry) + "\n" + '{"run_id": "y"')
    run_campaign([], tmp_path, progress=False)
    lines = (tmp_path / "results.jsonl").read_text().splitlines()
    assert [json.loads(line) for line in lines] == [entry]
    assert "y" not in load_results(tmp_path / "results.jsonl")
