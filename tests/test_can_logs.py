"""CAN logs of `hil run` / `hil demo` (every python-can format, channel, wall-clock time, Tx/Rx,
where files go) and the exports that read them (DBC, EDS, `hil replay`, `hil scenarios`)."""
from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import can
import cantools
import pytest

from redundant_hil.tools.cli import main

REPO = Path(__file__).resolve().parents[1]
FORMATS = [".log", ".asc", ".blf", ".csv", ".mf4"]
# CANopen predefined connection set: what the supervisor (master, node 0x7F) sends
SUPERVISOR_IDS = {0x000, 0x080, 0x77F} | {0x200 + n for n in range(1, 128)} | {0x600 + n for n in range(1, 128)}
DRIVE_IDS = {base + n for n in (1, 2, 3) for base in (0x080, 0x180, 0x580, 0x700)}


def _short_demo(folder: Path) -> Path:
    """The demo scenario, 0.4 s with its fault at 0.2 s."""
    text = (REPO / "scenarios" / "demo.toml").read_text()
    text = text.replace("duration_s = 3.0", "duration_s = 0.4").replace("at_s = 1.5", "at_s = 0.2")
    path = folder / "short_demo.toml"
    path.write_text(text)
    return path


def _needs(suffix: str) -> None:
    if suffix == ".mf4":
        pytest.importorskip("asammdf", reason="the .mf4 format needs the mf4 extra (asammdf)")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """One short demo run per format, each into its own --out folder; the .log one on can0,
    written before and after the run's wall-clock start."""
    root = tmp_path_factory.mktemp("runs")
    scenario = _short_demo(root)
    out = {}
    for suffix in FORMATS:
        if suffix == ".mf4":
            try:
                import asammdf  # noqa: F401
            except ImportError:
                continue
        folder = root / suffix.strip(".")
        folder.mkdir()
        before = time.time()
        rc = main(["run", str(scenario), "--json", "--out", str(folder), "--log", f"run{suffix}"])
        assert rc == 0
        out[suffix] = (folder, folder / f"run{suffix}", before, time.time())
    return scenario, out


@pytest.mark.parametrize("suffix", FORMATS)
def test_each_format_reads_back_with_logreader(runs, suffix):
    _needs(suffix)
    _, by_format = runs
    folder, log, before, after = by_format[suffix]
    assert sorted(p.name for p in folder.iterdir()) == sorted(["run.json", "signals.csv", "events.jsonl", log.name, "plot.png"])
    meta = json.loads((folder / "run.json").read_text())
    assert meta["can_log"] == log.name and meta["can_channel"] == "can0"
    frames = list(can.LogReader(log))
    assert len(frames) == meta["frames"] > 1000
    reference = list(can.LogReader(by_format[".log"][1]))  # the lockstep run is deterministic
    assert [m.arbitration_id for m in frames] == [m.arbitration_id for m in reference]
    assert [bytes(m.data) for m in frames] == [bytes(m.data) for m in reference]
    stamps = [m.timestamp for m in frames]
    assert all(a <= b for a, b in zip(stamps, stamps[1:]))
    if suffix != ".asc":  # can.LogReader gives .asc times from the first frame
        assert before - 1.0 <= stamps[0] <= after and abs(stamps[0] - meta["start_epoch_s"]) < 1e-3
    if suffix != ".csv":  # python-can's CSV has no direction column
        for m in frames:
            assert m.is_rx == (m.arbitration_id not in SUPERVISOR_IDS), f"{m.arbitration_id:03X} is_rx={m.is_rx}"
        assert {m.arbitration_id for m in frames if m.is_rx} <= DRIVE_IDS


def test_log_channel_time_and_direction_in_candump_format(runs):
    _, by_format = runs
    _, log, before, after = by_format[".log"]
    lines = log.read_text().splitlines()
    first = lines[0].split()
    assert first[1] == "can0" and first[2] == "000#8201" and first[3] == "T"  # the supervisor's NMT reset, sent
    stamps_us = [round(float(line.split()[0].strip("()")) * 1e6) for line in lines]
    # every frame strictly later than the one before, by whole microseconds: boot frames included
    assert all(b - a >= 1 for a, b in zip(stamps_us, stamps_us[1:]))
    assert before - 1.0 <= stamps_us[0] / 1e6 <= after
    assert stamps_us[-1] / 1e6 - stamps_us[0] / 1e6 >= 0.4  # the run's 0.4 s on the time axis
    assert {line.split()[1] for line in lines} == {"can0"}


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".csv", ".mf4"])
def test_logconvert_converts_each_format(runs, suffix, tmp_path):
    _needs(suffix)
    _, by_format = runs
    log = by_format[suffix][1]
    target = tmp_path / "converted.log"
    proc = subprocess.run([sys.executable, "-m", "can.logconvert", str(log), str(target)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert len(target.read_text().splitlines()) == len(list(can.LogReader(log)))


def test_channel_option_and_log_alone(tmp_path, capsys):
    scenario = _short_demo(tmp_path)
    logs = tmp_path / "logs"
    logs.mkdir()
    assert main(["run", str(scenario), "--json", "--log", str(logs / "a.log"), "--channel", "vcan1"]) == 0
    assert [p.name for p in logs.iterdir()] == ["a.log"]  # no signals.csv, events.jsonl, run.json beside it
    assert {m.channel for m in can.LogReader(logs / "a.log")} == {"vcan1"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["logs", "short_demo.toml"]
    assert main(["run", str(scenario), "--json", "--plot", str(logs / "a.png")]) == 0
    assert sorted(p.name for p in logs.iterdir()) == ["a.log", "a.png"]


@pytest.mark.parametrize("argv, says", [
    (["--log", "{tmp}/missing/a.asc"], "does not exist"),
    (["--out", "{tmp}/missing"], "no such folder"),
    (["--plot", "{tmp}/missing/a.png"], "does not exist"),
    (["--log", "{tmp}/a.nope"], "unknown log format"),
    (["--out", "{tmp}", "--log", "sub/a.log"], "does not exist"),
    (["--channel", "my bus"], "without spaces"),
    (["--channel", "vcan70000", "--log", "{tmp}/a.blf"], "at most 254"),
])
def test_output_that_cannot_be_written_is_refused(tmp_path, capsys, argv, says):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main(["run", "demo", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hil run: error:") and says in err and "\n" not in err
    assert list(tmp_path.iterdir()) == []  # nothing created


def test_mf4_without_asammdf_is_one_line(tmp_path, monkeypatch):
    from redundant_hil.tools.canlog import CanLogError, check_log_path

    monkeypatch.setitem(sys.modules, "asammdf", None)  # import asammdf fails
    with pytest.raises(CanLogError, match=r"needs asammdf: pip install 'redundant-hil\[mf4\]'"):
        check_log_path(tmp_path / "a.mf4")


def test_logged_bus_of_rig_and_supervisor(tmp_path):
    from redundant_hil.tools.busargs import LoggedBus

    channel = f"logged-{time.monotonic_ns()}"
    mine, peer = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    logged = LoggedBus(mine, str(tmp_path / "p.log"), "vcan0")
    try:
        logged.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        peer.send(can.Message(arbitration_id=0x181, data=b"\x01\x02", is_extended_id=False))
        assert logged.recv(1.0) is not None
    finally:
        logged.shutdown()
        peer.shutdown()
    back = list(can.LogReader(tmp_path / "p.log"))
    assert [(m.arbitration_id, m.is_rx, m.channel) for m in back] == [(0x080, False, "vcan0"), (0x181, True, "vcan0")]
    assert abs(back[0].timestamp - time.time()) < 60


# --------------------------------------------------------------------------- exports

def test_scenario_dbc_decodes_every_frame_of_a_demo_log(runs, tmp_path):
    scenario, by_format = runs
    dbc = tmp_path / "demo.dbc"
    assert main(["export", "dbc", "--scenario", str(scenario), "-o", str(dbc)]) == 0
    db = cantools.database.load_file(dbc)  # strict, as users load it
    undecodable, names = [], set()
    frames = list(can.LogReader(by_format[".log"][1]))
    for msg in frames:
        try:
            db.decode_message(msg.arbitration_id, bytes(msg.data))
            names.add(db.get_message_by_frame_id(msg.arbitration_id).name)
        except Exception as exc:
            undecodable.append(f"{msg.arbitration_id:03X}#{bytes(msg.data).hex()}: {exc!r}")
    assert undecodable == [], undecodable[:5]
    assert {"NMT", "SYNC", "TPDO1_node2", "RPDO1_node2", "Heartbeat_node2", "Heartbeat_master",
            "SDO_request_node2", "SDO_response_node2"} <= names


def test_scenario_dbc_has_every_node_in_physical_units(tmp_path):
    from redundant_hil.tools.scenario import SCENARIO_DIR, load_scenario

    dbc = tmp_path / "rrr3.dbc"
    assert main(["export", "dbc", "--scenario", "rrr3_circle", "-o", str(dbc)]) == 0
    db = cantools.database.load_file(dbc)
    sc = load_scenario(SCENARIO_DIR / "rrr3_circle.toml")
    assert len(sc.node_ids) == 6
    for nid, line in zip(sc.node_ids, sc.mechanism.lines):
        for name, fid in [("TPDO1", 0x180), ("RPDO1", 0x200), ("EMCY", 0x080), ("Heartbeat", 0x700),
                          ("SDO_response", 0x580), ("SDO_request", 0x600)]:
            assert db.get_message_by_name(f"{name}_node{nid}").frame_id == fid + nid
        tpdo = db.get_message_by_name(f"TPDO1_node{nid}")
        torque, position = tpdo.get_signal_by_name("TorqueActual"), tpdo.get_signal_by_name("PositionActual")
        assert torque.unit == "Nm" and torque.scale == pytest.approx(round(line.rated_torque_nm * 1000) / 1e6)
        assert position.unit == "rad" and position.scale == pytest.approx(2 * math.pi / line.encoder_counts_per_rev)
        assert db.get_message_by_name(f"RPDO1_node{nid}").get_signal_by_name("TargetTorque").unit == "Nm"
    assert db.get_message_by_frame_id(0x000).name == "NMT" and db.get_message_by_frame_id(0x080).name == "SYNC"


def test_export_dbc_refuses_two_sources(capsys):
    with pytest.raises(SystemExit, match="one of --scenario, --machine, --nodes"):
        main(["export", "dbc", "--scenario", "demo", "--nodes", "1,2"])


def test_export_eds(tmp_path, capsys):
    from canopen.objectdictionary import import_od

    from redundant_hil.protocol.od import EDS_PATH, load_object_dictionary

    assert main(["export", "eds"]) == 0
    assert capsys.readouterr().out == EDS_PATH.read_text()
    out = tmp_path / "node5.eds"
    assert main(["export", "eds", "--node", "5", "-o", str(out)]) == 0
    text = out.read_text()
    assert "$NODEID" not in text
    mine, reference = import_od(str(out), 5), load_object_dictionary(5)
    assert mine[0x1014].default == reference[0x1014].default == 0x85
    for index in (0x1400, 0x1800, 0x1801):
        assert mine[index][1].default == reference[index][1].default
    with pytest.raises(SystemExit, match="1..127"):
        main(["export", "eds", "--node", "0"])


def test_replay_prints_every_frame_decoded(runs, capsys):
    _, by_format = runs
    log = by_format[".blf"][1]
    assert main(["replay", str(log)]) == 0
    out, err = capsys.readouterr()
    lines = out.splitlines()
    assert len(lines) == len(list(can.LogReader(log)))
    assert "0 not in the DBC" in err
    first = lines[0].split()
    assert first[:5] == ["0.000000", "can0", "Tx", "000", "NMT"]
    tpdo = next(line for line in lines if " TPDO1_node1 " in line)
    assert "SW[" in tpdo and "PositionActual=" in tpdo and " rad" in tpdo
    assert main(["replay", str(log), "--id", "0x181", "--limit", "3", "--scenario", "demo"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 3 and all(" 181  TPDO1_node1 " in line for line in out)


def test_replay_bad_input_is_one_line(tmp_path, capsys):
    assert main(["replay", str(tmp_path / "none.log")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hil replay: error:") and "\n" not in err


def test_scenarios_lists_every_shipped_scenario(capsys):
    from redundant_hil.tools.scenario import shipped_scenarios

    assert main(["scenarios", "--width", "100"]) == 0
    lines = capsys.readouterr().out.splitlines()
    shipped = shipped_scenarios()
    assert [line.split()[0] for line in lines] == [p.stem for p in shipped]
    assert all(len(line) <= 100 for line in lines)
    demo = next(line for line in lines if line.startswith("demo "))
    assert demo.split()[1] == "arm2" and "arm2 tracking a sine" in demo
    rrr3 = [line for line in lines if line.split()[1] == "rrr3"]
    assert len(rrr3) == sum(1 for p in shipped if 'mechanism = "rrr3"' in p.read_text())
    assert not any(line.rstrip().endswith(" 500 Hz") for line in rrr3)  # "500 Hz." alone says too little


def test_dbc_units_of_every_mapped_quantity():
    from redundant_hil.protocol.dbc import DriveUnits, build_database

    db = build_database([1], tpdo_numbers=[1, 2], rpdo_numbers=[1, 3], units={1: DriveUnits.of_drive(0.25, 16384)})
    signal = lambda message, name: db.get_message_by_name(message).get_signal_by_name(name)  # noqa: E731
    assert (signal("TPDO2_node1", "VelocityActual").scale, signal("TPDO2_node1", "VelocityActual").unit) == (
        pytest.approx(2 * math.pi / 16384), "rad/s")
    for name in ("PositiveTorqueLimit", "NegativeTorqueLimit", "MaxTorque"):
        assert signal("RPDO3_node1", name).scale == pytest.approx(0.25e-3) and signal("RPDO3_node1", name).unit == "Nm"
    # 1000 per mille of a 0.25 N m rated torque is 0.25 N m
    data = (0x0027).to_bytes(2, "little") + (1000).to_bytes(2, "little", signed=True) + (16384).to_bytes(4, "little", signed=True)
    decoded = db.decode_message(0x181, data)
    assert decoded["TorqueActual"] == pytest.approx(0.25) and decoded["PositionActual"] == pytest.approx(2 * math.pi)
    with pytest.raises(ValueError, match="rated torque"):
        DriveUnits(0.0, 4096)
