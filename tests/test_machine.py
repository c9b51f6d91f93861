"""Machine files (tools.machine, docs/machine.md) and `hil supervisor --machine`."""
from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from redundant_hil.protocol import cia301
from redundant_hil.protocol.socketcand_hub import quiet_python_can_socketcand_logging
from redundant_hil.tools.crossprocess import socketcand_args, start_hub_process
from redundant_hil.tools.machine import MachineError, load_machine, parse_machine

EXAMPLE = Path(__file__).resolve().parent.parent / "docs" / "examples" / "arm2_machine.toml"


def lines(**first):
    base = [{"name": f"m{i}", "node_id": i} for i in (1, 2, 3)]
    base[0].update(first)
    return base


def test_the_documented_machine_file_loads_with_its_expectations():
    m = load_machine(EXAMPLE)
    assert m.node_ids == (1, 2, 3)
    assert m.expectations[3].identity == (0x00A1B2C3, 0x00002402, 0x00020003)
    assert m.expectations[1].identity == (0x00A1B2C3, 0x00002402, None)
    assert m.expectations[3].encoder_counts_per_rev == 16384 and m.expectations[1].encoder_counts_per_rev is None
    assert m.master["heartbeat_consumer_ms"] == 50 and m.master["abort_connection_option"] == 3
    sc = m.scenario()
    assert sc.expectations == m.expectations and sc.drive_profiles == ("typical_servo",) * 3
    assert sc.trajectory.sample(123.0)[0].tolist() == [0.0, 0.0]


@pytest.mark.parametrize("data, message", [
    ({"mechanism": "arm2", "lines": lines()[:2]}, r"m\.toml: lines = '2 tables': expected 3 tables \[\[lines\]\], one per line of arm2"),
    ({"mechanism": "arm2", "lines": lines(node_id=2)}, r"m\.toml: lines\[1\]\.node_id = 2: expected a node ID no other line has \(line 1 has 2\)"),
    ({"mechanism": "arm2", "lines": lines(polarity=1)}, r"m\.toml: lines\[0\]\.polarity = 1: expected a 0x607E value"),
    ({"mechanism": "arm2", "lines": lines(identity={"vendor": 1})}, r"m\.toml: \[lines\[0\]\.identity\] unknown key\(s\) \['vendor'\]"),
    ({"mechanism": "arm2", "lines": lines(name="x")}, r"m\.toml: lines\[0\]\.name = 'x': expected \"m1\""),
    ({"mechanism": "arm2", "lines": lines(eds="none.eds")}, r"m\.toml: lines\[0\]\.eds = 'none.eds': expected an existing EDS/DCF file"),
    ({"mechanism": "arm2", "heartbeat": {"consumer_ms": 5}, "lines": lines()}, r"m\.toml: heartbeat\.consumer_ms = 5: expected more than master_ms = 10"),
    ({"mechanism": "arm2", "stop": {"abort_connection_option": 7}, "lines": lines()}, r"m\.toml: stop\.abort_connection_option = 7: expected the 0x6007 code"),
])
def test_machine_file_errors_name_file_key_and_expectation(tmp_path, data, message):
    with pytest.raises(MachineError, match=message):
        parse_machine(data, tmp_path / "m.toml")


@pytest.fixture
def machine_file(tmp_path):
    # 4 ms: what a 2-core host keeps in real time across three processes
    text = EXAMPLE.read_text().replace("period_s = 0.002", "period_s = 0.004")
    path = tmp_path / "bench.toml"
    path.write_text(text)
    return path


def test_hil_supervisor_machine_holds_the_pose_until_sigint_then_stops_each_node(machine_file, tmp_path):
    hub, port = start_hub_process()
    quiet_python_can_socketcand_logging()
    sniffer = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="vcan0")
    frames: list[can.Message] = []
    done = threading.Event()

    def sniff():
        while not done.is_set():
            try:
                msg = sniffer.recv(0.05)
            except Exception:
                return
            if msg is not None:
                frames.append(msg)

    thread = threading.Thread(target=sniff, daemon=True)
    thread.start()
    rig = sv = None
    try:
        bus = socketcand_args(port)
        rig = subprocess.Popen([sys.executable, "-m", "redundant_hil", "rig", "--machine", str(machine_file), *bus, "--report", str(tmp_path / "rig.json")],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = rig.stdout.readline()
        assert line.startswith("hil rig: ready"), (line, rig.poll())
        sv = subprocess.Popen([sys.executable, "-m", "redundant_hil", "supervisor", "--machine", str(machine_file), *bus, "--json"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 60
        while sum(1 for m in frames if m.arbitration_id == cia301.COB_SYNC) < 300:  # 1.2 s of holding
            if sv.poll() is not None:
                out, err = sv.communicate(timeout=5)
                if "TPDO timing" in err or "TPDO latency" in err:
                    # the supervisor's own timing stop: this host did not keep 4 ms in real time
                    pytest.skip(f"host too loaded for real time: {err.strip().splitlines()[-1]}")
                raise AssertionError(err)
            assert time.monotonic() < deadline
            time.sleep(0.05)
        sv.send_signal(signal.SIGINT)
        out, err = sv.communicate(timeout=120)
        rig.send_signal(signal.SIGTERM)
        rig.communicate(timeout=120)
    finally:
        done.set()
        thread.join(2)
        for p in (sv, rig, hub):
            if p is not None and p.poll() is None:
                p.kill()
        sniffer.shutdown()
    assert sv.returncode == 5, err
    assert "stopped by the operator" in err and "Traceback" not in err
    nmt = [bytes(m.data) for m in frames if m.arbitration_id == cia301.COB_NMT]
    assert nmt and all(node != 0 for _, node in nmt)
    assert [(c, n) for c, n in nmt[-3:]] == [(cia301.NmtCommand.STOP, n) for n in (1, 2, 3)]
