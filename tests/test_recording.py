"""Run recording (tools.recording) and the run plot (tools.plotting)."""
from __future__ import annotations

import math
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import can
import numpy as np
import pytest

from redundant_hil.tools.recording import EVENTS_FILE, META_FILE, SIGNALS_FILE, RunRecorder, signal_columns

REPO = Path(__file__).resolve().parents[1]
JOINTS = ("shoulder", "elbow")
LINES = ("m1", "m2", "m3")
CAN_FORMATS = ["can.log", "can.asc", "can.blf"]


# ---------------------------------------------------------------------- a synthetic run


def synthetic_cycles(duration_s: float = 2.0, period_s: float = 1e-3, fault_s: float | None = None,
                     stop_s: float | None = None):
    """Plausible arm2-like cycles: (t, mode, q_ref, q, tau, xi, lo, hi, contact, mesh) per cycle.

    Drive m2 loses its torque at ``fault_s`` (detected 12 ms later, mode DEGRADED); at ``stop_s``
    the mode becomes SAFE_STOP.  Senses: m1 and m3 push the + flank, m2 the - flank.
    """
    fault_s = duration_s * 0.4 if fault_s is None else fault_s
    stop_s = duration_s * 0.75 if stop_s is None else stop_s
    detect_s = fault_s + 0.012
    sense = np.array([1.0, -1.0, 1.0])
    for i in range(int(round(duration_s / period_s))):
        t = i * period_s
        w = 2 * math.pi * 0.5
        q_ref = np.array([0.6 * math.sin(w * t), 0.4 * math.cos(w * t)])
        err = np.array([2e-4 * math.sin(7 * t), -1.5e-4 * math.cos(5 * t)])
        if t >= fault_s:
            err += np.array([4e-3, -2.5e-3]) * math.exp(-(t - fault_s) / 0.15)
        mode = "REDUNDANT" if t < detect_s else ("DEGRADED" if t < stop_s else "SAFE_STOP")
        if mode == "SAFE_STOP":
            q_ref = np.array([0.6 * math.sin(w * stop_s), 0.4 * math.cos(w * stop_s)])
        q = q_ref + err
        tau = np.array([3.0 * math.cos(w * t), -2.0 * math.sin(w * t)])
        lo = np.where(sense > 0, 0.5, -10.0)
        hi = np.where(sense > 0, 10.0, -0.5)
        xi = sense * (2.0 + 0.8 * np.array([math.cos(w * t), math.sin(w * t), -math.cos(w * t)]))
        contact = sense.astype(int).copy()
        mesh = xi * 0.97
        if t >= fault_s:                       # m2 lost its torque
            xi[1] = 0.0 if t >= detect_s else xi[1]
            mesh[1] = float("nan")
            if mode != "REDUNDANT":
                lo[1] = hi[1] = 0.0
            contact[1] = 0 if (int(t * 40) % 3) else -1   # chattering in and out of contact
        if mode == "SAFE_STOP":
            xi = np.where(sense > 0, 0.5, -0.5) * (np.arange(3) != 1)
        yield t, mode, q_ref, q, tau, xi, lo, hi, contact, mesh


def write_synthetic_run(folder: Path, duration_s: float = 2.0, can_log: str | None = "can.log",
                        frames_per_cycle: int = 2) -> Path:
    fault_s, stop_s = duration_s * 0.4, duration_s * 0.75
    with RunRecorder(folder, JOINTS, LINES, can_log=can_log) as rec:
        rec.event("mode", 0.0, mode="REDUNDANT", cause="start")
        for i, row in enumerate(synthetic_cycles(duration_s, fault_s=fault_s, stop_s=stop_s)):
            t = row[0]
            if i and abs(t - fault_s) < 1e-9:
                rec.event("fault_injected", t, actuator=1, line="m2", fault="torque_loss")
            if abs(t - (fault_s + 0.012)) < 1e-9:
                rec.event("detection", t, actuator=1, line="m2", latency_s=0.012)
                rec.event("mode", t, mode="DEGRADED", cause="torque_loss", actuator=1)
            if abs(t - stop_s) < 1e-9:
                rec.event("fault_injected", t, actuator=2, line="m3", fault="bus_off")
                rec.event("mode", t, mode="SAFE_STOP", cause="double_failure", actuator=2)
            rec.record_cycle(*row)
            for j in range(frames_per_cycle):
                rec.on_frame(can.Message(timestamp=t + 1e-4 * j, arbitration_id=0x181 + j,
                                         data=bytes([i & 0xFF, j, 1, 2]), is_extended_id=False))
    return folder


# ---------------------------------------------------------------------- round trips


@pytest.mark.parametrize("can_log", CAN_FORMATS)
def test_round_trip_signals_events_can(tmp_path, can_log):
    folder = tmp_path / "run"
    rows = list(synthetic_cycles(0.5))
    frames = []
    with RunRecorder(folder, JOINTS, LINES, can_log=can_log) as rec:
        for i, row in enumerate(rows):
            rec.record_cycle(*row)
            msg = can.Message(timestamp=row[0] + 2e-4, arbitration_id=0x200 + (i % 5), data=bytes([i & 0xFF, 7]),
                              is_extended_id=(i % 7 == 0))
            frames.append(msg)
            rec.on_frame(msg)
        rec.event("fault_injected", 0.2, actuator=2, fault="torque_loss", params={"gain": 0.0})
        rec.event("detection", 0.212, actuator=2, latency_s=0.012, residual=float("nan"), value=np.float64(1.5))
        rec.event("mode", 0.212, mode="DEGRADED", cause="torque_loss", actuator=2)

    assert sorted(p.name for p in folder.iterdir()) == sorted([SIGNALS_FILE, EVENTS_FILE, META_FILE, can_log])
    run = RunRecorder.load(folder)
    assert run.joint_names == JOINTS and run.line_names == LINES
    assert list(run.signals) == signal_columns(JOINTS, LINES)
    assert len(run) == len(rows)
    np.testing.assert_allclose(run.t, [r[0] for r in rows], atol=1e-9)
    assert run.mode[0] == "REDUNDANT" and run.mode[-1] == rows[-1][1]
    for idx, template in [(2, "q_ref_{}"), (3, "q_{}"), (4, "tau_{}_nm")]:
        np.testing.assert_allclose(run.joints(template), np.array([r[idx] for r in rows]), rtol=1e-8, atol=1e-12)
    for idx, template in [(5, "xi_{}_nm"), (6, "xi_lo_{}_nm"), (7, "xi_hi_{}_nm"), (9, "mesh_{}_nm")]:
        np.testing.assert_allclose(run.lines(template), np.array([r[idx] for r in rows]), rtol=1e-8, atol=1e-12)
    contact = run.lines("contact_{}")
    assert contact.dtype.kind == "i"
    np.testing.assert_array_equal(contact, np.array([r[8] for r in rows]))
    assert np.isnan(run.signals["mesh_m2_nm"][-1])          # NaN (unknown) survives

    assert [e["kind"] for e in run.events] == ["fault_injected", "detection", "mode"]
    assert run.events[0] == {"kind": "fault_injected", "t_s": 0.2, "actuator": 2, "fault": "torque_loss",
                             "params": {"gain": 0.0}}
    assert run.events[1]["latency_s"] == 0.012 and run.events[1]["residual"] is None and run.events[1]["value"] == 1.5
    assert run.events_of("mode")[0]["mode"] == "DEGRADED"
    assert run.meta["closed"] is True and run.meta["error"] is None and run.meta["rows"] == len(rows)

    back = list(can.LogReader(folder / can_log))
    assert len(back) == len(frames)
    assert [m.arbitration_id for m in back] == [m.arbitration_id for m in frames]
    assert [m.is_extended_id for m in back] == [m.is_extended_id for m in frames]
    assert [bytes(m.data) for m in back] == [bytes(m.data) for m in frames]
    t_back = np.array([m.timestamp for m in back])
    t_sent = np.array([m.timestamp for m in frames])
    if can_log.endswith(".asc"):
        t_sent = t_sent - t_sent[0]      # ASC stores time relative to the first frame
    np.testing.assert_allclose(t_back, t_sent, atol=2e-6)   # run-clock timestamps survive, also in .blf


def test_listener_with_notifier_and_restamping(tmp_path):
    folder = tmp_path / "run"
    with can.Bus(interface="virtual", channel="rec_test", receive_own_messages=False) as tx, \
            can.Bus(interface="virtual", channel="rec_test") as rx:
        with RunRecorder(folder, JOINTS, LINES, can_log="can.log") as rec:
            assert isinstance(rec.listener, can.Listener)
            notifier = can.Notifier(rx, [rec.listener])
            for i in range(50):
                tx.send(can.Message(arbitration_id=0x80 + i, data=bytes([i]), is_extended_id=False))
            deadline = time.monotonic() + 5
            while rec.frames < 50 and time.monotonic() < deadline:
                time.sleep(0.01)
            notifier.stop()
    back = list(can.LogReader(folder / "can.log"))
    assert [m.arbitration_id for m in back] == [0x80 + i for i in range(50)]

    for can_log in CAN_FORMATS:      # frames stamped with the run clock instead of their own time
        with RunRecorder(tmp_path / can_log, JOINTS, LINES, can_log=can_log) as rec:
            for i in range(3):
                msg = can.Message(timestamp=1.7e9 + i, arbitration_id=0x7FF, data=b"\x01")
                rec.on_frame(msg, t_s=0.25 + i * 1e-3)
                assert msg.timestamp == 1.7e9 + i       # the caller's message is left alone
        back = [m.timestamp for m in can.LogReader(tmp_path / can_log / can_log)]
        expected = [0.0, 1e-3, 2e-3] if can_log.endswith(".asc") else [0.25, 0.251, 0.252]
        np.testing.assert_allclose(back, expected, atol=2e-6)


def test_bad_inputs_are_rejected(tmp_path):
    with pytest.raises(ValueError, match="unknown log format"):
        RunRecorder(tmp_path / "x", JOINTS, LINES, can_log="can.nope")
    with pytest.raises(ValueError, match="does not exist"):
        RunRecorder(tmp_path / "y", JOINTS, LINES, can_log=tmp_path / "missing" / "can.log")
    assert not (tmp_path / "missing").exists()
    with pytest.raises(ValueError, match="unique"):
        RunRecorder(tmp_path / "a", ["j", "j"], LINES)
    with pytest.raises(ValueError, match="comma"):
        RunRecorder(tmp_path / "b", ["j,1"], LINES)
    with RunRecorder(tmp_path / "c", JOINTS, LINES, can_log=None) as rec:
        t, mode, q_ref, q, tau, xi, lo, hi, contact, mesh = next(synthetic_cycles(0.01))
        with pytest.raises(ValueError, match="expected 2 joint values"):
            rec.record_cycle(t, mode, q_ref[:1], q, tau, xi, lo, hi, contact, mesh)
        rec.record_cycle(t, mode, list(q_ref), tuple(q), tau, xi, lo, hi, list(contact), mesh)  # plain sequences
    run = RunRecorder.load(tmp_path / "c")
    assert len(run) == 1 and run.meta["can_log"] is None and list(run.can_messages()) == []


def test_enum_modes_and_event_values(tmp_path):
    import enum

    class Mode(str, enum.Enum):
        REDUNDANT = "redundant"
        DEGRADED = "degraded"

    with RunRecorder(tmp_path / "run", JOINTS, LINES, can_log=None) as rec:
        for i, row in enumerate(synthetic_cycles(0.01)):
            rec.record_cycle(row[0], Mode.REDUNDANT if i < 5 else Mode.DEGRADED, *row[2:])
        rec.event("mode", 0.005, mode=Mode.DEGRADED, lines=("m1", "m2"), residual=np.array([1.0, np.inf]),
                  path=tmp_path)
    run = RunRecorder.load(tmp_path / "run")
    assert list(run.mode) == ["REDUNDANT"] * 5 + ["DEGRADED"] * 5
    ev = run.events[0]
    assert ev["lines"] == ["m1", "m2"] and ev["residual"] == [1.0, None] and ev["path"] == str(tmp_path)
    assert ev["mode"] == "DEGRADED"                    # enums by name, as in the mode column


# ---------------------------------------------------------------------- failures midway


@pytest.mark.parametrize("can_log", CAN_FORMATS)
def test_exception_midway_keeps_everything(tmp_path, can_log):
    folder = tmp_path / "run"
    with pytest.raises(RuntimeError, match="plant diverged"):
        with RunRecorder(folder, JOINTS, LINES, can_log=can_log, flush_rows=10_000, flush_interval_s=1e9) as rec:
            for i, row in enumerate(synthetic_cycles(0.5)):
                rec.record_cycle(*row)
                rec.on_frame(can.Message(timestamp=row[0], arbitration_id=0x181, data=bytes([i & 0xFF])))
                if i == 300:
                    rec.event("fault_injected", row[0], actuator=1, fault="torque_loss")
                if i == 345:
                    raise RuntimeError("plant diverged")
    run = RunRecorder.load(folder)
    assert len(run) == 346
    assert [e["kind"] for e in run.events] == ["fault_injected"]
    assert run.meta["closed"] is True and "plant diverged" in run.meta["error"]
    assert len(list(can.LogReader(folder / can_log))) == 346


KILLED_RUN = textwrap.dedent("""
    import os, signal, sys
    import can
    sys.path.insert(0, sys.argv[3])
    from test_recording import JOINTS, LINES, synthetic_cycles
    from redundant_hil.tools.recording import RunRecorder
    rec = RunRecorder(sys.argv[1], JOINTS, LINES, can_log=sys.argv[2], flush_rows=200, flush_interval_s=1e9)
    for i, row in enumerate(synthetic_cycles(1.0)):
        if i == 750:
            os.kill(os.getpid(), signal.SIGKILL)     # no close(), no atexit, no finally
        if i == 500:
            rec.event("fault_injected", row[0], actuator=2, fault="torque_loss")
        rec.record_cycle(*row)
        for j in range(3):
            rec.on_frame(can.Message(timestamp=row[0], arbitration_id=0x181 + j, data=bytes(8)))
""")


@pytest.mark.parametrize("can_log", CAN_FORMATS)
def test_killed_process_leaves_readable_files(tmp_path, can_log):
    folder = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-c", KILLED_RUN, str(folder), can_log, str(Path(__file__).parent)],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    run = RunRecorder.load(folder)
    # flushed at rows 200, 400, at the event (before row 500), then 200 rows later: 700 rows
    assert len(run) == 700
    np.testing.assert_allclose(run.t[-1], 0.699, atol=1e-9)
    assert [e["kind"] for e in run.events] == ["fault_injected"]
    assert run.meta["closed"] is False
    back = list(can.LogReader(folder / can_log))
    assert len(back) == 3 * 699       # row 699's frames came after the flush in its record_cycle
    assert all(len(m.data) == 8 for m in back)      # no half-written frame at the end
    if not can_log.endswith(".asc"):
        assert back[-1].timestamp == pytest.approx(0.698, abs=1e-6)


def test_loader_skips_lines_cut_short(tmp_path):
    folder = tmp_path / "run"
    with RunRecorder(folder, JOINTS, LINES, can_log=None) as rec:
        for row in synthetic_cycles(0.05):
            rec.record_cycle(*row)
        rec.event("mode", 0.01, mode="DEGRADED")
    with open(folder / SIGNALS_FILE, "a") as f:
        f.write("0.050000,DEGRADED,0.1,0.2")             # a kill in the middle of a write
    with open(folder / EVENTS_FILE, "a") as f:
        f.write('{"kind": "detec')
    run = RunRecorder.load(folder)
    assert len(run) == 50 and [e["kind"] for e in run.events] == ["mode"]
    # a malformed row in the middle (not expected, but not fatal either): the slow path keeps the rest
    lines = (folder / SIGNALS_FILE).read_text().split("\n")
    lines[10] = lines[10][:20]
    (folder / SIGNALS_FILE).write_text("\n".join(lines))
    run = RunRecorder.load(folder)
    assert len(run) == 49 and run.signals["contact_m1"].dtype.kind == "i"


def test_atexit_closes_a_recorder_that_was_never_closed(tmp_path):
    folder = tmp_path / "run"
    code = textwrap.dedent(f"""
        import can
        from redundant_hil.tools.recording import RunRecorder
        rec = RunRecorder({str(folder)!r}, ["j"], ["a", "b"], can_log="can.blf", flush_interval_s=1e9)
        for i in range(10):
            rec.record_cycle(i * 1e-3, "REDUNDANT", [0.0], [0.0], [0.0], [1, -1], [0, -2], [2, 0], [1, -1], [1, -1])
            rec.on_frame(can.Message(timestamp=i * 1e-3, arbitration_id=1, data=b"x"))
        raise SystemExit("stopped without close()")
    """)
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    run = RunRecorder.load(folder)
    assert len(run) == 10 and run.meta["closed"] is True
    assert len(list(can.LogReader(folder / "can.blf"))) == 10


# ---------------------------------------------------------------------- speed


def test_record_cycle_is_fast(tmp_path):
    rows = list(synthetic_cycles(2.0))
    with RunRecorder(tmp_path / "run", JOINTS, LINES, can_log=None) as rec:
        t0 = time.perf_counter()
        for row in rows:
            rec.record_cycle(*row)
        per_row_us = (time.perf_counter() - t0) / len(rows) * 1e6
    print(f"record_cycle: {per_row_us:.1f} us/row (n=2, k=3)")
    assert per_row_us < 60    # ~4 us here; generous for a loaded CI machine
