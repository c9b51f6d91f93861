"""The vcan tier: the rig and the supervisor as two processes on Linux SocketCAN (vcan0),
with can-utils as independent peers on the same bus.

- a fault scenario across processes over ``socketcan`` gives the in-process verdict,
  recorded by ``candump -L``; python-can's LogReader reads the recording and the DBC of
  ``hil export dbc`` decodes every PDO, EMCY and heartbeat frame in it;
- ``cansend`` stops one drive (NMT stop) mid-run: the supervisor isolates it and degrades
  as it does for a power loss of that drive;
- a ``cangen`` flood on an unused identifier raises no alarm;
- the rig behind the project's slcan endpoint, attached with ``slcand`` as ``slcan0`` and
  routed to ``vcan0`` by ``cangw``, runs the baseline with the supervisor on ``vcan0``.

Marked ``vcan``: `bash .ci/vcan` runs them (natively, or in a user-mode Linux guest where
the kernel has no SocketCAN); tests/conftest.py gates them.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import cantools
import pytest

from redundant_hil.tools.crossprocess import start_rig_process
from redundant_hil.tools.scenario import SCENARIO_DIR, load_scenario, run_scenario

from test_crossprocess import _assert_same_verdict, _short_power_loss

pytestmark = pytest.mark.vcan

REPO = Path(__file__).resolve().parents[1]
VCAN = ["-i", "socketcan", "-c", "vcan0"]
PROBE_ID = 0x7F0  # outside CANopen's predefined connection set: no node uses it
FLOOD_ID = 0x123  # likewise unused by the drives and the master
# Lockstep's first-TPDO wait: a user-mode guest with one CPU on a loaded host stalls the rig
# for longer than the default 0.25 s now and then (a stall is not a lost link here).
SV_WAITS = ["--rig-timeout", "1.0"]


def _tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        pytest.skip(f"{name} not on the PATH (Debian package can-utils)")
    return path


def _run(cmd: list[str], timeout: float = 10.0) -> None:
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"`{' '.join(cmd)}` failed ({r.returncode}): {r.stderr.strip()}"


@contextlib.contextmanager
def _peer(cmd: list[str], stdout=subprocess.DEVNULL):
    """A can-utils process for the duration of the block, then SIGINT (it flushes and exits)."""
    proc = subprocess.Popen(cmd, stdout=stdout, stderr=subprocess.PIPE, text=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def _wait_for(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"{what}: not within {timeout:g} s", pytrace=False)
        time.sleep(0.02)


def _candump_listening(path: Path) -> None:
    """Send probe frames until ``candump`` has written one: from then on it records."""
    with can.Bus(interface="socketcan", channel="vcan0") as bus:
        def seen() -> bool:
            bus.send(can.Message(arbitration_id=PROBE_ID, data=b"\x01", is_extended_id=False))
            time.sleep(0.05)
            return f"{PROBE_ID:03X}#" in path.read_text()
        _wait_for(seen, 10.0, "candump recording vcan0")


def _scenario_variant(source: str, tmp_path: Path, name: str, duration_s: float, drop_faults: bool = False) -> Path:
    text = (SCENARIO_DIR / f"{source}.toml").read_text()
    text = re.sub(r'^name = ".*"$', f'name = "{name}"', text, count=1, flags=re.M)
    text = re.sub(r"^duration_s = .*$", f"duration_s = {duration_s}", text, count=1, flags=re.M)
    text = text.replace("at_s = 1.5", "at_s = 0.8")
    if drop_faults:
        text = re.sub(r"\[\[faults\]\]\n(?:[a-z_]+ = .*\n)+\n?", "", text)
        assert "[[faults]]" not in text
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def _run_two_processes(scenario: Path, tmp_path: Path) -> tuple[dict, str]:
    """`hil rig` then `hil supervisor --json --rig-report` on vcan0 (lockstep); the combined result and the rig's output."""
    report = tmp_path / "rig.json"
    rig = start_rig_process(scenario, VCAN, "lockstep", report)
    try:
        sv = subprocess.run([sys.executable, "-m", "redundant_hil", "supervisor", str(scenario), *VCAN, "--timing", "lockstep",
                             *SV_WAITS, "--json", "--rig-report", str(report)], capture_output=True, text=True, timeout=180, cwd=REPO)
        rig_out, _ = rig.communicate(timeout=120)
    finally:
        if rig.poll() is None:
            rig.kill()
            rig.wait(timeout=10)
    assert sv.returncode in (0, 1), f"hil supervisor failed ({sv.returncode}): {sv.stderr.strip()}"
    assert rig.returncode == 0, f"hil rig exit code {rig.returncode}: {rig_out}"
    return json.loads(sv.stdout), rig_out


def _cob_class(can_id: int) -> str | None:
    if 0x181 <= can_id <= 0x57F:
        return "PDO"  # TPDO1..4 and RPDO1..4 of nodes 1..127
    if 0x081 <= can_id <= 0x0FF:
        return "EMCY"
    if 0x701 <= can_id <= 0x77F:
        return "heartbeat"
    return None


# --------------------------------------------------------------------------- fault scenario + candump
def test_fault_scenario_across_processes_recorded_by_candump_and_decoded_by_the_dbc(tmp_path):
    candump = _tool("candump")
    path = _scenario_variant("arm2_internal_m2", tmp_path, "arm2_internal_m2_short", 1.2)
    local = run_scenario(load_scenario(path))
    assert local.passed and local.metrics["modes"] == ["REDUNDANT", "DEGRADED"], local.criteria
    log = tmp_path / "candump.log"
    with log.open("w") as out, _peer([candump, "-L", "vcan0"], stdout=out) as dump:
        _candump_listening(log)
        cross, rig_out = _run_two_processes(path, tmp_path)
    assert dump.returncode == 0, dump.stderr.read()
    assert "stopped (NMT stop)" in rig_out
    _assert_same_verdict(cross, local)
    assert cross["metrics"]["contact_losses"] == local.metrics["contact_losses"]

    dbc = tmp_path / "drives.dbc"
    export = subprocess.run([sys.executable, "-m", "redundant_hil", "export", "dbc", "--nodes", "1,2,3", "-o", str(dbc)],
                            capture_output=True, text=True, timeout=60, cwd=REPO)
    assert export.returncode == 0, export.stderr
    db = cantools.database.load_file(dbc)
    counts = {"PDO": 0, "EMCY": 0, "heartbeat": 0}
    errors, emcy, syncs = [], [], 0
    for msg in can.LogReader(log):
        syncs += msg.arbitration_id == 0x080
        kind = _cob_class(msg.arbitration_id)
        if kind is None:
            continue
        counts[kind] += 1
        try:
            decoded = db.decode_message(msg.arbitration_id, bytes(msg.data))
        except Exception as exc:  # cantools: KeyError (unknown id), DecodeError (length), ...
            errors.append(f"{msg.arbitration_id:03X}#{bytes(msg.data).hex()}: {exc!r}")
            continue
        if kind == "EMCY":
            emcy.append((msg.arbitration_id, decoded["EmcyErrorCode"]))
    print(f"candump -L vcan0: {syncs} SYNC, {counts}, {len(errors)} decoding errors")
    assert errors == [], errors[:5]
    assert syncs >= 1200 and counts["PDO"] >= 2 * 1200 and counts["heartbeat"] > 0
    assert (0x082, 0x2310) in emcy, emcy  # the injected internal fault of drive m2 (node 2), as the DBC reads it


# --------------------------------------------------------------------------- NMT stop by cansend
def test_nmt_stop_by_cansend_isolates_the_drive_as_a_power_loss(tmp_path):
    cansend = _tool("cansend")
    reference = run_scenario(load_scenario(_short_power_loss(tmp_path)))  # m1 loses power at 0.8 s
    assert reference.metrics["modes"] == ["REDUNDANT", "DEGRADED"]
    path = _scenario_variant("arm2_power_loss_m1", tmp_path, "arm2_nmt_stop_m1", 1.2, drop_faults=True)
    sc = load_scenario(path)
    assert not sc.faults
    node = sc.node_ids[[line.name for line in sc.mechanism.lines].index("m1")]
    report = tmp_path / "rig.json"
    with can.Bus(interface="socketcan", channel="vcan0", can_filters=[{"can_id": 0x080, "can_mask": 0x7FF}]) as watch:
        rig = start_rig_process(path, VCAN, "lockstep", report)
        sv = subprocess.Popen([sys.executable, "-m", "redundant_hil", "supervisor", str(path), *VCAN, "--timing", "lockstep",
                               *SV_WAITS, "--json", "--rig-report", str(report)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, cwd=REPO)
        try:
            syncs, deadline = 0, time.monotonic() + 120
            while syncs < 800 and time.monotonic() < deadline and sv.poll() is None:
                syncs += watch.recv(0.5) is not None
            assert syncs == 800, f"the supervisor sent {syncs} SYNCs, not 800 (exit {sv.poll()})"
            _run([cansend, "vcan0", f"000#02{node:02X}"])  # NMT stop, this node only
            stopped_after = syncs
            out, err = sv.communicate(timeout=120)
            rig_out, _ = rig.communicate(timeout=120)
        finally:
            for p in (sv, rig):
                if p.poll() is None:
                    p.kill()
    assert sv.returncode in (0, 1), err
    assert rig.returncode == 0 and "stopped (NMT stop)" in rig_out, rig_out
    result = json.loads(out)
    got = result["metrics"]
    print(f"NMT stop to node {node} after SYNC {stopped_after}: modes {got['modes']}, detections {got['detections']}")
    assert got["modes"] == reference.metrics["modes"]
    assert [d["line"] for d in got["detections"]] == [d["line"] for d in reference.metrics["detections"]] == ["m1"]
    detected = got["detections"][0]
    # The drive stops its TPDOs at once; the frame reaches the rig within a few cycles of
    # SYNC 800 (cansend starts while the lockstep loop goes on), then silent_cycles.
    assert stopped_after * sc.period_s <= detected["t_s"] <= stopped_after * sc.period_s + 0.1, detected
    assert detected["kind"] == reference.metrics["detections"][0]["kind"] == "silent", detected  # the silence detector
    for name in ("wrong_sign_setpoints", "mode_sequence"):  # isolated_actuators expects the scenario's faults: none
        assert result["criteria"][name]["passed"], (name, result["criteria"][name])


# --------------------------------------------------------------------------- cangen flood
def test_cangen_flood_on_an_unused_id_raises_no_false_alarm(tmp_path):
    cangen, candump = _tool("cangen"), _tool("candump")
    path = _scenario_variant("arm2_baseline", tmp_path, "arm2_baseline_flooded", 1.0)
    count = tmp_path / "flood.log"
    # A 1 ms gap: up to 1000 frames/s on top of the control traffic (7 frames per cycle) that
    # every node's Python receive path must sort out; the guest has one CPU for all of them.
    with count.open("w") as out, _peer([candump, "-L", f"vcan0,{FLOOD_ID:03X}:7FF"], stdout=out), \
            _peer([cangen, "vcan0", "-I", f"{FLOOD_ID:03X}", "-L", "8", "-D", "r", "-g", "1"]) as gen:
        _wait_for(lambda: count.stat().st_size > 0, 10.0, "cangen flooding vcan0")
        cross, _ = _run_two_processes(path, tmp_path)
        assert gen.poll() is None, f"cangen ended early: {gen.stderr.read()}"
    flood = sum(1 for _ in count.open())
    print(f"cangen on {FLOOD_ID:03X}: {flood} frames during the run; criteria {({k: c['passed'] for k, c in cross['criteria'].items()})}")
    assert flood >= 500, f"only {flood} flood frames: not a flood"
    assert cross["metrics"]["detections"] == [] and cross["metrics"]["modes"] == ["REDUNDANT"]
    assert cross["passed"], cross["criteria"]


# --------------------------------------------------------------------------- slcand + cangw
def test_rig_behind_slcand_routed_by_cangw_runs_the_baseline(tmp_path):
    slcand, cangw = _tool("slcand"), _tool("cangw")
    if Path("/sys/class/net/slcan0").exists():
        pytest.fail("slcan0 exists already: another slcand is attached", pytrace=False)
    path = _scenario_variant("arm2_baseline", tmp_path, "arm2_baseline_slcan", 0.5)
    local = run_scenario(load_scenario(path))
    report = tmp_path / "rig.json"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    rig = subprocess.Popen([sys.executable, str(REPO / "tests" / "vcan_slcan_rig.py"), str(path), str(report)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=env)
    routes = False
    try:
        line = rig.stdout.readline()
        assert line.startswith("ready /dev/"), f"rig behind slcan did not start: {line!r} {rig.stderr.read() if rig.poll() is not None else ''}"
        pty = line.split()[1]
        # -o open, -c close at exit, -s8 1 Mbit/s, -F foreground: the kernel's slcan driver on our pty
        with _peer([slcand, "-o", "-c", "-s8", "-F", pty, "slcan0"]) as attach:
            _wait_for(lambda: Path("/sys/class/net/slcan0").exists() or attach.poll() is not None, 10.0, "slcand creating slcan0")
            assert attach.poll() is None, f"slcand ended: {attach.stderr.read()}"
            _run(["ip", "link", "set", "up", "slcan0"])
            for src, dst in (("vcan0", "slcan0"), ("slcan0", "vcan0")):
                _run([cangw, "-A", "-s", src, "-d", dst, "-e"])
            routes = True
            sv = subprocess.run([sys.executable, "-m", "redundant_hil", "supervisor", str(path), *VCAN, "--timing", "lockstep",
                                 *SV_WAITS, "--json", "--rig-report", str(report)], capture_output=True, text=True, timeout=180, cwd=REPO)
            rig_out, rig_err = rig.communicate(timeout=120)
    finally:
        if routes:
            subprocess.run([cangw, "-F"], capture_output=True, timeout=10)
        if rig.poll() is None:
            rig.kill()
            rig.wait(timeout=10)
    assert sv.returncode in (0, 1), sv.stderr
    assert rig.returncode == 0 and "stopped (NMT stop)" in rig_out, rig_out + rig_err
    counters = json.loads(rig_out.split("endpoint ", 1)[1])
    print(f"rig behind slcan0: {rig_out.strip()}")
    assert counters["bad_commands"] == 0 and counters["frames_dropped"] == 0
    assert counters["frames_to_bus"] >= 500 and counters["frames_from_bus"] >= 2 * 500  # SYNCs in, TPDOs out
    cross = json.loads(sv.stdout)
    _assert_same_verdict(cross, local)
    assert cross["passed"] and cross["metrics"]["modes"] == ["REDUNDANT"], cross["criteria"]


# --------------------------------------------------------------------------- vcan0 / vcan1
def test_vcan1_is_a_separate_bus_that_cangw_can_route(tmp_path):
    cansend, cangw = _tool("cansend"), _tool("cangw")
    with can.Bus(interface="socketcan", channel="vcan0", can_filters=[{"can_id": FLOOD_ID, "can_mask": 0x7FF}]) as bus:
        _run([cansend, "vcan1", f"{FLOOD_ID:03X}#01"])
        assert bus.recv(0.3) is None  # two interfaces, two buses
        _run([cangw, "-A", "-s", "vcan1", "-d", "vcan0", "-e", "-f", f"{FLOOD_ID:03X}:7FF"])
        try:
            _run([cansend, "vcan1", f"{FLOOD_ID:03X}#02"])
            got = bus.recv(5.0)
        finally:
            subprocess.run([cangw, "-F"], capture_output=True, timeout=10)
    assert got is not None and bytes(got.data) == b"\x02"
