"""What a run prints and draws: one contact-loss count everywhere, rows for the modes
entered, 3 significant digits with units, a versioned JSON document."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from redundant_hil.tools.plotting import plot_run
from redundant_hil.tools.runner import run_with_logs
from redundant_hil.tools.scenario import load_scenario
from redundant_hil.tools.summary import RUN_SCHEMA, RUN_SCHEMA_VERSION, quantity, sig3, summary_text

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """The demo scenario with its logs (a silent torque loss on m2, then DEGRADED)."""
    folder = tmp_path_factory.mktemp("demo")
    sc = load_scenario(SCENARIOS / "demo.toml")
    result = run_with_logs(sc, folder, show_progress=False)
    return sc, result, folder


def test_the_contact_loss_phases_add_up_to_the_per_mode_counts(demo_run):
    sc, result, _ = demo_run
    m = result.metrics
    phases, by_mode = m["contact_losses_by_phase"], m["contact_losses"]
    names = [l.name for l in sc.mechanism.lines]
    assert list(phases) == ["REDUNDANT before the fault", "REDUNDANT after the fault", "DEGRADED"]
    for name in names:
        assert phases["REDUNDANT before the fault"][name] + phases["REDUNDANT after the fault"][name] == by_mode["REDUNDANT"][name]
        assert phases["DEGRADED"][name] == by_mode["DEGRADED"][name]
    # the criterion counts the first phase, nothing else
    assert result.criteria["contact_losses_redundant"]["value"] == sum(phases["REDUNDANT before the fault"].values())


def test_the_summary_shows_rows_only_for_modes_entered_and_3_digits(demo_run):
    sc, result, _ = demo_run
    text = summary_text(result, sc)
    assert "SAFE_STOP" not in text.split("contact losses per line")[1].split("criteria:")[0]
    assert "DEGRADED                    m1=" in text or re.search(r"^\s+DEGRADED\s+m1=\d+", text, re.M)
    for line in text.split("criteria:")[1].splitlines():
        for number in re.findall(r"\d+\.\d+", line):
            digits = number.replace(".", "").lstrip("0")
            assert len(digits) <= 3, f"more than 3 significant digits in {line!r}"
    assert re.search(r"tracking_error_before_fault_rad: [\d.]+ mrad \(limit 20\.0 mrad\)", text)
    assert re.search(r"detection_m2_torque_loss_latency_s: [\d.]+ ms \(limit 20\.0 ms\)", text)


def test_the_plot_labels_each_line_with_the_runs_own_count(demo_run, tmp_path):
    sc, result, folder = demo_run
    fig = plot_run(folder, tmp_path / "demo.png")
    labels = {t.get_text().split(":")[0]: t.get_text() for t in fig.axes[-1].get_yticklabels()}
    for name in (l.name for l in sc.mechanism.lines):
        total = sum(phase[name] for phase in result.metrics["contact_losses_by_phase"].values())
        assert re.search(rf": {total} loss", labels[name]), labels[name]
    texts = [t.get_text() for t in fig.texts]
    assert not any("SAFE_STOP" in t for t in texts)  # the way out's brake is not a mode the run entered


def test_quantities_carry_their_unit_and_three_digits():
    assert sig3(0.004752088499081597) == "0.00475"
    assert sig3(38.9563766) == "39.0"
    assert sig3(1234.5) == "1234"  # integers above 3 digits are not rounded away
    assert quantity("tracking_error_after_fault_rad", 0.0389563766339478) == "39.0 mrad"
    assert quantity("detection_m2_torque_loss_latency_s", 0.011) == "11.0 ms"
    assert quantity("contact_losses_redundant", 0) == "0"
    assert quantity("detection_m2_torque_loss", None) == "none"


def test_hil_run_json_has_a_schema_and_version(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "redundant_hil", "run", str(SCENARIOS / "arm2_baseline.toml"), "--json"],
                          capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert (doc["schema"], doc["schema_version"]) == (RUN_SCHEMA, RUN_SCHEMA_VERSION)
    assert {"scenario", "passed", "criteria", "metrics", "events", "end"} <= set(doc)
    assert list(doc["metrics"]["contact_losses_by_phase"]) == ["REDUNDANT"]
    assert list(tmp_path.iterdir()) == []  # --json alone writes nothing
