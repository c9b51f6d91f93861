"""Fail-safe at the edges: every failure around the supervisor ends in a controlled stop.

Cross-process (`hil bus` hub, `hil rig`, `hil supervisor` as separate processes, a sniffer
on the hub in this process): kill -9 of the rig, kill -9 of the supervisor, the hub killed,
SIGINT / SIGTERM to each process, an SDO timeout during boot, an exception forced inside a
cycle. In process: a non-finite plant, a forced exception, the end's frames on the bus.
Each asserts the exit code, the cause line, the last frames on the bus, the drives' state
afterwards and that the logs read to the end.
"""
from __future__ import annotations

import dataclasses

import json
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from redundant_hil.protocol import cia301, cia402
from redundant_hil.protocol.socketcand_hub import quiet_python_can_socketcand_logging
from redundant_hil.tools.crossprocess import socketcand_args, start_hub_process, start_rig_process
from redundant_hil.tools.scenario import SCENARIO_DIR, load_scenario, run_scenario

NODES = (1, 2, 3)
QUICK_STOP = cia402.CMD_QUICK_STOP
SUPERVISOR_CMD = os.environ.get("HIL_TEST_SUPERVISOR", "-m redundant_hil").split()


def _scenario(tmp_path: Path, duration_s: float = 20.0, period_s: float = 0.001, mode: str = "lockstep", extra: str = "") -> Path:
    """arm2_baseline, longer (a run the test cuts short), at ``period_s``."""
    text = (SCENARIO_DIR / "arm2_baseline.toml").read_text()
    text = text.replace("duration_s = 2.5", f"duration_s = {duration_s}\nmode = \"{mode}\"").replace("period_s = 0.001", f"period_s = {period_s}")
    path = tmp_path / "arm2_long.toml"
    path.write_text(text + extra)
    return path


class Sniffer:
    """Every frame on the hub's channel, with its wall-clock arrival time, in a thread."""

    def __init__(self, port: int):
        quiet_python_can_socketcand_logging()
        self.bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="vcan0")
        self.frames: list[tuple[float, can.Message]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.05)
            except Exception:  # the hub went away
                return
            if msg is not None:
                self.frames.append((time.monotonic(), msg))

    def syncs(self) -> int:
        return sum(1 for _, m in self.frames if m.arbitration_id == cia301.COB_SYNC)

    def wait_for_syncs(self, n: int, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while self.syncs() < n:
            assert time.monotonic() < deadline, f"only {self.syncs()} SYNCs within {timeout_s} s"
            time.sleep(0.02)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        try:
            self.bus.shutdown()
        except Exception:
            pass

    def after(self, t: float, quiet_s: float = 0.3, timeout_s: float = 10.0) -> list[can.Message]:
        """The frames that arrived from ``t`` on, once the hub has forwarded what it still holds
        (no new frame for ``quiet_s``; the senders have ended by now, a loaded host delays the tail)."""
        deadline = time.monotonic() + timeout_s
        seen = -1
        while len(self.frames) != seen and time.monotonic() < deadline:
            seen = len(self.frames)
            time.sleep(quiet_s)
        return [m for at, m in self.frames if at >= t]


def _assert_controlled_stop(frames: list[can.Message]) -> None:
    """Quick stop (RPDO1, zero torque) to each node, then NMT stop addressed to each node; no
    NMT broadcast."""
    nmt = [(m.data[0], m.data[1]) for m in frames if m.arbitration_id == cia301.COB_NMT]
    assert (cia301.NmtCommand.STOP, 0) not in nmt, "an NMT broadcast"
    assert [n for c, n in nmt if c == cia301.NmtCommand.STOP] == list(NODES), nmt
    last_rpdo = {}
    for m in frames:
        if 0x200 < m.arbitration_id <= 0x200 + max(NODES):
            last_rpdo[m.arbitration_id - 0x200] = struct.unpack("<Hh", bytes(m.data))
    assert last_rpdo == {nid: (QUICK_STOP, 0) for nid in NODES}, last_rpdo


def _no_traceback(*texts: str) -> None:
    for text in texts:
        assert "Traceback" not in text, text


def _events(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _supervisor(scenario: Path, port: int, tmp_path: Path, timing: str = "lockstep", *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, *SUPERVISOR_CMD, "supervisor", str(scenario), *socketcand_args(port), "--timing", timing,
                             "--events", str(tmp_path / "events.jsonl"), "--json", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.fixture
def hub():
    proc, port = start_hub_process()
    sniffer = Sniffer(port)
    yield proc, port, sniffer
    sniffer.close()
    if proc.poll() is None:
        proc.terminate()
        proc.wait(timeout=60)


def _start_pair(hub, tmp_path: Path, timing: str = "lockstep", scenario: Path | None = None, rig_args: tuple[str, ...] = ()):
    proc, port, sniffer = hub
    # Real time at a period this machine keeps under load (4 ms); lockstep at the scenario's.
    scenario = scenario or _scenario(tmp_path, mode=timing, period_s=0.004 if timing == "realtime" else 0.001)
    rig = start_rig_process(scenario, socketcand_args(port), timing, tmp_path / "rig.json", extra_args=rig_args)
    sv = _supervisor(scenario, port, tmp_path, timing)
    sniffer.wait_for_syncs(100 if timing == "realtime" else 400)  # booted, warmed up, past the start-up
    return rig, sv


def _finish(proc: subprocess.Popen, timeout_s: float = 120.0) -> tuple[str, str]:
    try:
        return proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.parametrize("timing", ["lockstep", "realtime"])
def test_kill_9_of_the_rig_stops_the_supervisor_within_a_second(hub, tmp_path, timing):
    _, _, sniffer = hub
    rig, sv = _start_pair(hub, tmp_path, timing)
    assert sv.poll() is None, f"the supervisor ended before the kill: {sv.communicate()[1]}"
    killed = time.monotonic()
    rig.kill()
    rig.wait()
    first_line = sv.stderr.readline()
    stopped = time.monotonic() - killed  # the controlled stop is sent just before this line
    out, err = _finish(sv)
    exited = time.monotonic() - killed
    err = first_line + err
    print(f"kill -9 of the rig ({timing}): controlled stop and cause line {stopped:.3f} s, exit {exited:.3f} s after the kill")
    _no_traceback(err)
    result = json.loads(out)
    assert result["metrics"]["detections"] == []
    time.sleep(0.2)
    _assert_controlled_stop(sniffer.after(killed))
    assert exited < 1.0, f"exited {exited:.2f} s after the kill"
    if timing == "realtime" and result["end"]["cause"] == "safe_stop":
        # A host too loaded to keep even 4 ms: the supervisor had stopped the machine on its
        # TPDO timing already, and ended when braked -- a controlled stop all the same.
        assert result["end"]["detail"].startswith("TPDO timing"), result["end"]
        return
    assert sv.returncode == 4, err
    # Found by the silent SYNCs, or (a SAFE_STOP's torque window under way) by an SDO that no
    # drive answered while none was heard at all.
    assert "lost the drives (rig or bus gone)" in err and ("no TPDO from any drive" in err or "no frame from any drive" in err)
    assert result["end"]["cause"] == "link_lost"
    events = _events(tmp_path / "events.jsonl")
    assert events[-1]["kind"] == "stop" and events[-1]["cause"] == "link_lost"
    assert events[-2]["kind"] == "mode" and events[-2]["mode"] == "SAFE_STOP" and events[-2]["actuator"] is None


@pytest.mark.parametrize("timing", ["lockstep", "realtime"])
def test_kill_9_of_the_supervisor_makes_every_drive_stop_itself(hub, tmp_path, timing):
    _, _, sniffer = hub
    rig, sv = _start_pair(hub, tmp_path, timing, rig_args=("--idle-timeout", "1.5"))
    sv.kill()
    sv.wait()
    out, err = _finish(rig)
    assert rig.returncode == 0, err
    _no_traceback(out, err)
    report = json.loads((tmp_path / "rig.json").read_text())
    loss = report["master_loss"]
    print(f"kill -9 of the supervisor ({timing}): drives reacted {loss and loss['after_silence_s']} s after the master's "
          f"last frame, all off after {loss and loss.get('drives_off_after_s')} s")
    assert loss is not None and loss["drives_reacted"] == 3, loss
    # Real time: the drives' own consumers (50 ms, set by the supervisor over 0x1016) on the
    # wall clock, checked every 2 ms; lockstep: the rig's wall-clock watchdog (0.5 s).
    budget = 0.05 + 0.1 if timing == "realtime" else 1.0
    assert loss["after_silence_s"] <= budget, loss
    for d in report["drives"]:
        assert d["state"] == "SWITCH ON DISABLED" and d["torque_nm"] == 0.0, d  # 0x6007 = 3: quick stop, then off
        assert "0x8130" in d["emcy"], d
    assert "master lost" in err and "EMCY 0x8130" in err
    emcy = {m.arbitration_id - 0x80 for m in sniffer.after(0) if 0x80 < m.arbitration_id <= 0x83 and m.data[:2] == b"\x30\x81"}
    assert emcy == set(NODES)


def test_the_hub_dying_ends_both_sides_with_one_line(hub, tmp_path):
    proc, _, _ = hub
    rig, sv = _start_pair(hub, tmp_path)
    killed = time.monotonic()
    proc.kill()
    proc.wait()
    sv_out, sv_err = _finish(sv)
    sv_s = time.monotonic() - killed
    rig_out, rig_err = _finish(rig)
    rig_s = time.monotonic() - killed
    print(f"hub killed: the supervisor exited after {sv_s:.3f} s, the rig after {rig_s:.3f} s")
    assert rig_s < 10.0
    _no_traceback(sv_err, rig_out, rig_err)
    assert sv.returncode == 4, sv_err
    assert "could no longer reach the drives" in sv_err or "lost the drives" in sv_err, sv_err
    assert json.loads(sv_out)["end"]["cause"] in ("bus_error", "link_lost")
    assert rig.returncode == 0 and "bus lost" in rig_out, rig_out
    report = json.loads((tmp_path / "rig.json").read_text())  # the rig still wrote its report
    assert report["stop_reason"].startswith("bus lost") and report["cycles"] > 300
    assert all(d["state"] != "OPERATION ENABLED" for d in report["drives"]), report["drives"]
    assert _events(tmp_path / "events.jsonl")[-1]["kind"] == "stop"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_to_the_supervisor_is_a_controlled_operator_stop(hub, tmp_path, sig):
    _, _, sniffer = hub
    rig, sv = _start_pair(hub, tmp_path)
    sent = time.monotonic()
    sv.send_signal(sig)
    out, err = _finish(sv)
    rig_out, rig_err = _finish(rig)
    assert sv.returncode == 5, err
    assert "stopped by the operator" in err
    _no_traceback(err, rig_out, rig_err)
    assert json.loads(out)["end"]["cause"] == "operator"
    assert "stopped (NMT stop)" in rig_out
    _assert_controlled_stop(sniffer.after(sent))
    report = json.loads((tmp_path / "rig.json").read_text())
    assert all(d["state"] != "OPERATION ENABLED" for d in report["drives"]), report["drives"]
    assert report["master_loss"] is None  # a stop the master made itself: no drive needed its watchdog


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_to_the_rig_writes_its_report_and_the_supervisor_stops(hub, tmp_path, sig):
    rig, sv = _start_pair(hub, tmp_path)
    rig.send_signal(sig)
    rig_out, rig_err = _finish(rig)
    out, err = _finish(sv)
    assert rig.returncode == 0 and "stopped (signal)" in rig_out
    assert json.loads((tmp_path / "rig.json").read_text())["stop_reason"] == "signal"
    assert sv.returncode == 4 and "lost the drives" in err
    _no_traceback(err, rig_out, rig_err)


def test_an_sdo_timeout_during_boot_is_a_refused_boot(hub, tmp_path):
    """Drives that answer NMT (boot-up) but never an SDO: exit 3, the node and object named,
    NMT stop to each node."""
    _, port, sniffer = hub
    peer = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="vcan0")
    done = threading.Event()

    def mute_drives():
        while not done.is_set():
            msg = peer.recv(0.05)
            if msg is not None and msg.arbitration_id == cia301.COB_NMT and msg.data[0] == cia301.NmtCommand.RESET_COMMUNICATION:
                peer.send(cia301.bootup_frame(msg.data[1]))

    thread = threading.Thread(target=mute_drives, daemon=True)
    thread.start()
    try:
        sv = _supervisor(_scenario(tmp_path), port, tmp_path)
        out, err = _finish(sv)
    finally:
        done.set()
        thread.join(2.0)
        peer.shutdown()
    assert sv.returncode == 3, err
    assert "boot refused" in err and "node 1: no SDO answer for 0x1000:0 within 0.5 s" in err
    _no_traceback(err)
    time.sleep(0.2)
    nmt = [(m.data[0], m.data[1]) for m in sniffer.after(0) if m.arbitration_id == cia301.COB_NMT]
    assert nmt[:3] == [(cia301.NmtCommand.RESET_COMMUNICATION, n) for n in NODES]  # addressed, not broadcast
    assert nmt[-3:] == [(cia301.NmtCommand.STOP, n) for n in NODES]


FORCED = """
import sys
from redundant_hil.supervisor.supervisor import Supervisor
step = Supervisor.step
def failing_step(self):
    if self.master.cycle == 500:
        raise ZeroDivisionError("forced in cycle 500")
    step(self)
Supervisor.step = failing_step
from redundant_hil.tools.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_an_exception_inside_a_cycle_is_a_controlled_stop(hub, tmp_path):
    proc, port, sniffer = hub
    scenario = _scenario(tmp_path, duration_s=2.0)
    rig = start_rig_process(scenario, socketcand_args(port), "lockstep", tmp_path / "rig.json")
    sv = subprocess.run([sys.executable, "-c", FORCED, "supervisor", str(scenario), *socketcand_args(port), "--events",
                         str(tmp_path / "events.jsonl")], capture_output=True, text=True, timeout=120)
    rig_out, _ = _finish(rig)
    assert sv.returncode == 4, sv.stderr
    assert "software error at t = 0.500 s (cycle 500): ZeroDivisionError: forced in cycle 500" in sv.stderr
    _no_traceback(sv.stderr, sv.stdout)
    _assert_controlled_stop(sniffer.after(0))
    assert "stopped (NMT stop)" in rig_out
    report = json.loads((tmp_path / "rig.json").read_text())
    assert report["cycles"] == 501  # the failing cycle sent no RPDOs; the stop's SYNC is the last
    assert all(d["state"] != "OPERATION ENABLED" for d in report["drives"]), report["drives"]
    assert _events(tmp_path / "events.jsonl")[-1]["cause"] == "software"


def test_wall_clock_drives_see_no_heartbeat_loss_in_a_baseline(hub, tmp_path):
    """Real time at a period this machine holds (4 ms): the drives' 50 ms consumers on the
    wall clock never fire; the kernels are warm before the drives are enabled."""
    proc, port, sniffer = hub
    scenario = _scenario(tmp_path, duration_s=3.0, period_s=0.004, mode="realtime")
    rig = start_rig_process(scenario, socketcand_args(port), "realtime", tmp_path / "rig.json")
    sv = _supervisor(scenario, port, tmp_path, "realtime", "--out", str(tmp_path / "sup.json"))
    out, err = _finish(sv)
    _finish(rig)
    report = json.loads((tmp_path / "rig.json").read_text())
    assert report["master_loss"] is None, report["master_loss"]
    assert all("0x8130" not in d["emcy"] for d in report["drives"]), report["drives"]
    first = json.loads((tmp_path / "sup.json").read_text())["timing"]["first_cycles_max_us"]
    print(f"wall-clock drives, 4 ms: longest of the first 10 cycles {first} us (consumer time 50 ms)")
    assert first < 50_000, f"first cycles up to {first} us: longer than the consumer time"
    # A starved host may still make the supervisor stop on its TPDO timing; never on its link.
    assert json.loads(out)["end"]["cause"] in ("end", "safe_stop")


# ---------------------------------------------------------------------------- in process
def test_a_non_finite_plant_never_passes_and_its_drives_stop(tmp_path):
    text = (SCENARIO_DIR / "arm2_baseline.toml").read_text().replace("duration_s = 2.5", "duration_s = 0.6")
    path = tmp_path / "arm2_nan.toml"
    path.write_text(text)
    # A load no file may give (the schema bounds it), set on the loaded scenario: the plant overflows.
    result = run_scenario(dataclasses.replace(load_scenario(path), load_constant_nm=(1e300, 0.0), load_start_s=0.3))
    assert not result.passed and result.exit_code() == 1
    assert result.criteria["finite_samples"]["passed"] is False
    assert "plant state not finite after t = 0.3" in result.criteria["finite_samples"]["value"]["plant"]
    assert {d["detail"] for d in result.metrics["detections"]} == {"EMCY 0x7305"}  # the drives' encoders failed
    assert result.metrics["modes"][-1] == "SAFE_STOP"


def test_a_non_finite_number_in_the_supervisor_stops_before_it_reaches_a_drive(tmp_path, monkeypatch):
    from redundant_hil.supervisor.supervisor import Supervisor

    real = Supervisor._estimate_q

    def estimate(self, use, q_guess=None, steps=None):
        q = real(self, use, q_guess, steps)
        return q * float("nan") if self.master.cycle == 300 and q is not None else q

    monkeypatch.setattr(Supervisor, "_estimate_q", estimate)
    sc = load_scenario(SCENARIO_DIR / "arm2_baseline.toml")
    result = run_scenario(sc)
    assert result.exit_code() == 4
    assert result.end["cause"] == "non_finite" and result.end["cycle"] == 300
    assert result.end["detail"].startswith("joint estimate q is not finite")
    assert result.end["stop_frames"] == ["quick stop nodes 1, 2, 3", "SYNC", "NMT stop nodes 1, 2, 3"]
    assert result.criteria["completed"]["passed"] is False


def test_a_non_finite_element_is_named_in_the_arrays_checked_together():
    """The cycle checks the model (A, M, bias) in one call: the error names the element in
    their concatenation; a sum that overflows from finite elements is refused as well."""
    import numpy as np

    from redundant_hil.supervisor.stops import NonFiniteValue, require_finite

    a, m, bias = np.ones((2, 3)), np.eye(2), np.zeros(2)
    require_finite("model", a, m, bias)  # finite: no error
    m[1, 0] = float("inf")
    with pytest.raises(NonFiniteValue, match=r"^model is not finite at element\(s\) \[8\]"):
        require_finite("model", a, m, bias)
    with pytest.raises(NonFiniteValue, match=r"sum overflow"):
        require_finite("torque setpoints xi", np.array([1e308, 1e308]))


def test_the_normal_end_brakes_then_stops_each_node(tmp_path):
    from redundant_hil.tools.recording import RunRecorder
    from redundant_hil.tools.runner import run_with_logs

    sc = load_scenario(SCENARIO_DIR / "arm2_baseline.toml")
    result = run_with_logs(sc, tmp_path, show_progress=False)
    assert result.passed and result.exit_code() == 0 and result.end["cause"] == "end"
    run = RunRecorder.load(tmp_path)
    frames = list(run.can_messages())
    _assert_controlled_stop(frames[-12:])
    assert frames[-1].arbitration_id == cia301.COB_NMT
    assert run.events_of("stop")[-1]["cause"] == "end"
    # The sine ends moving: the brake ran (SAFE_STOP after the run, not part of its verdict).
    assert result.metrics["modes"] == ["REDUNDANT"]
