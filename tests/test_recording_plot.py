"""The run plot (tools.plotting.plot_run): figure structure, size, speed; no pixel checks."""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))     # the synthetic run lives in test_recording.py
from test_recording import JOINTS, LINES, write_synthetic_run
from redundant_hil.tools.plotting import plot_run
from redundant_hil.tools.recording import RunRecorder


def _png_size(path):
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def test_plot_has_the_expected_panels(tmp_path):
    folder = write_synthetic_run(tmp_path / "run", duration_s=2.0)
    out = tmp_path / "plots" / "run.png"
    fig = plot_run(folder, out, title="arm2 torque loss")
    assert _png_size(out) == (1600, 1200)
    assert 30_000 < out.stat().st_size < 2_000_000

    k = len(LINES)
    axes = fig.axes
    assert len(axes) == 2 + k + 1               # tracking, error, one per line, contact
    ax_q, ax_e, ax_c = axes[0], axes[1], axes[-1]
    # one shared time axis, labelled with units
    assert all(ax.get_shared_x_axes().joined(ax_q, ax) for ax in axes)
    assert ax_c.get_xlabel() == "time [s]"
    assert "[rad]" in ax_q.get_ylabel() and "[mrad]" in ax_e.get_ylabel()
    assert all("[N·m]" in ax.get_ylabel() for ax in axes[2:2 + k])
    assert fig.get_suptitle() == "arm2 torque loss"
    # q_ref and q per joint; error per joint
    assert len(ax_q.get_lines()) >= 2 * len(JOINTS)
    assert [t.get_text() for t in ax_q.get_legend().get_texts()][:2] == list(JOINTS)
    assert len(ax_e.get_legend().get_texts()) == len(JOINTS)
    # every panel shows the three mode bands, and the fault/detection markers
    for ax in axes:
        assert len(ax.patches) >= 3 or len(ax.collections) >= 1
        xs = sorted(round(line.get_xdata()[0], 6) for line in ax.get_lines()
                    if len(line.get_xdata()) == 2 and line.get_xdata()[0] == line.get_xdata()[1]
                    and line.get_linestyle() in ("--", ":"))
        assert xs == [0.8, 0.812, 1.5, 1.5]     # fault m2, detection, fault m3 and safe stop
    labels = sorted(t.get_text() for t in ax_q.texts)
    assert labels == ["SAFE_STOP: double_failure m3 (+0 ms)", "detected m2 (12 ms) → DEGRADED",
                      "fault m2: torque_loss", "fault m3: bus_off"]
    mode_legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert mode_legend[:3] == ["REDUNDANT", "DEGRADED", "SAFE_STOP"]
    # contact raster: one row per line, losses counted in the tick labels
    ticks = [t.get_text() for t in ax_c.get_yticklabels()][::-1]     # top row first
    assert len(ticks) == k and ticks[0] == "m1: 0 losses" and ticks[1].startswith("m2: ")
    assert int(ticks[1].split()[1]) > 0
    assert len(ax_c.collections) >= k            # broken_barh per line and state


def test_plot_of_loaded_run_wrist_sized_is_fast(tmp_path):
    """A 10 s run at 1 kHz with 3 joints and 6 lines: plot under ~2 s (decimated)."""
    joints, lines = ("roll", "pitch", "yaw"), tuple(f"m{i + 1}" for i in range(6))
    folder = tmp_path / "wrist"
    rng = np.random.default_rng(1)
    with RunRecorder(folder, joints, lines, can_log=None) as rec:
        for i in range(10_000):
            t = i * 1e-3
            mode = "REDUNDANT" if t < 5 else "DEGRADED"
            q_ref = np.sin(t + np.arange(3))
            xi = 2 + np.sin(3 * t + np.arange(6))
            contact = np.where(rng.random(6) < 0.01, 0, 1)
            rec.record_cycle(t, mode, q_ref, q_ref + 1e-4 * rng.standard_normal(3), q_ref, xi, xi * 0 + 0.5,
                             xi * 0 + 8, contact, xi)
        rec.event("fault_injected", 5.0, actuator=4, fault="stuck")
    run = RunRecorder.load(folder)
    t0 = time.perf_counter()
    fig = plot_run(run, tmp_path / "wrist.png")
    elapsed = time.perf_counter() - t0
    print(f"plot_run: {elapsed:.2f} s for 10 000 rows, n=3, k=6")
    assert len(fig.axes) == 2 + 6 + 1
    assert elapsed < 6.0        # ~1 s here; margin for a loaded CI machine
    assert fig.get_suptitle() == "wrist"      # default title: the folder name


def test_plot_of_a_run_that_died_at_once(tmp_path):
    folder = tmp_path / "empty"
    with pytest.raises(RuntimeError):
        with RunRecorder(folder, JOINTS, LINES) as rec:
            rec.event("fault_injected", 0.0, actuator=1, fault="torque_loss")
            raise RuntimeError("died before the first cycle")
    fig = plot_run(folder, tmp_path / "empty.png")
    assert len(fig.axes) == 2 + len(LINES) + 1
    assert (tmp_path / "empty.png").stat().st_size > 10_000
