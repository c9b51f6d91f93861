"""Acceptance: a stock CiA 402 master (canopen BaseNode402 + our EDS) drives the
emulated drive over a python-can virtual bus; recorded frames decode with the DBC."""
import time
import uuid

import can
import canopen
import cantools
import pytest

from redundant_hil.drive import DriveConfig, EmulatedDrive, ServeThread, bus_sender
from redundant_hil.protocol.od import EDS_PATH

NODE = 3


def wait_until(predicate, timeout_s=2.0, poll_s=0.005):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return predicate()


@pytest.fixture
def rig():
    channel = f"interop-{uuid.uuid4().hex}"
    drive_bus = can.Bus(interface="virtual", channel=channel)
    drive = EmulatedDrive(DriveConfig(node_id=NODE, rated_torque_nm=2.0, max_torque_nm=4.0,
                                      heartbeat_producer_ms=50, initial_mode_of_operation=0),
                          bus_sender(drive_bus))
    server = ServeThread(drive_bus, [drive]).start()
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    try:
        yield channel, drive, network
    finally:
        network.sync.stop()
        for pdo in network[NODE].rpdo.values() if NODE in network else ():
            pdo.stop()
        network.disconnect()
        server.stop()
        drive_bus.shutdown()


def test_base_node_402_reaches_operation_enabled_in_cst(rig, tmp_path):
    channel, drive, network = rig
    record_bus = can.Bus(interface="virtual", channel=channel)
    log_path = tmp_path / "traffic.asc"
    logger = can.Logger(str(log_path))
    notifier = can.Notifier(record_bus, [logger])
    try:
        node = canopen.BaseNode402(NODE, str(EDS_PATH))
        network.add_node(node)
        node.nmt.wait_for_heartbeat(timeout=2.0)
        assert node.nmt.state == "PRE-OPERATIONAL"

        # PDO configuration read over SDO
        node.setup_402_state_machine(read_pdos=True)
        tpdo, rpdo = node.tpdo[1], node.rpdo[1]
        assert tpdo.enabled and tpdo.cob_id == 0x180 + NODE and tpdo.trans_type == 1
        assert [v.index for v in tpdo] == [0x6041, 0x6077, 0x6064]
        assert rpdo.enabled and rpdo.cob_id == 0x200 + NODE and rpdo.trans_type == 1
        assert [v.index for v in rpdo] == [0x6040, 0x6071]
        assert not node.tpdo[2].enabled and not node.rpdo[2].enabled
        assert node.sdo[0x6076].raw == 2000                          # mN·m
        assert node.sdo[0x6072].raw == 2000                          # per mille

        rpdo["Controlword"].raw = 0
        rpdo["Target torque"].raw = 0
        rpdo.start(0.01)
        network.sync.start(0.01)
        node.nmt.state = "OPERATIONAL"
        assert wait_until(lambda: drive.nmt_state == 5)

        node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
        assert node.op_mode == "CYCLIC SYNCHRONOUS TORQUE"
        assert drive.read_object(0x6061) == 10

        node.state = "OPERATION ENABLED"
        assert node.state == "OPERATION ENABLED"
        assert drive.state.value == "OPERATION ENABLED"

        drive.set_encoder(123456)
        rpdo["Target torque"].raw = 500                              # 1 N·m
        assert wait_until(lambda: node.tpdo_values[0x6077] == 500)
        assert wait_until(lambda: node.tpdo_values[0x6064] == 123456)
        assert drive.command_torque_nm == pytest.approx(1.0)
        assert node.statusword & 0x6F == 0x27

        rpdo["Target torque"].raw = -300
        assert wait_until(lambda: node.tpdo_values[0x6077] == -300)
        node.state = "SWITCH ON DISABLED"
        assert wait_until(lambda: drive.state.value == "SWITCH ON DISABLED")
        assert wait_until(lambda: node.tpdo_values[0x6077] == 0)
    finally:
        network.sync.stop()
        node.rpdo[1].stop()
        time.sleep(0.03)
        notifier.stop()
        logger.stop()
        record_bus.shutdown()

    # the recording decodes with the exported DBC
    from redundant_hil.tools import cmd_export
    import argparse
    dbc_path = tmp_path / "drives.dbc"
    parser = argparse.ArgumentParser()
    cmd_export.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["export", "dbc", "-o", str(dbc_path), "--nodes", str(NODE)])
    assert args.func(args) == 0
    db = cantools.database.load_file(str(dbc_path))
    decoded = {}
    for msg in can.LogReader(str(log_path)):
        try:
            m = db.get_message_by_frame_id(msg.arbitration_id)
        except KeyError:
            continue
        if m.length and len(msg.data) != m.length:
            continue
        decoded.setdefault(m.name, []).append(db.decode_message(msg.arbitration_id, msg.data, scaling=False))
    assert {"TPDO1_node3", "RPDO1_node3", "SYNC", "NMT", "Heartbeat_node3"} <= set(decoded)
    torques = {d["TorqueActual"] for d in decoded["TPDO1_node3"]}
    assert {500, -300} <= torques
    assert 123456 in {d["PositionActual"] for d in decoded["TPDO1_node3"]}
    assert 500 in {d["TargetTorque"] for d in decoded["RPDO1_node3"]}
    cw_bits = [s for s in db.get_message_by_name("RPDO1_node3").signals if s.name.startswith("CW_")]
    assert {0x06, 0x07, 0x0F} <= {sum(d[s.name] << s.start for s in cw_bits) for d in decoded["RPDO1_node3"]}
    states = {str(d["NmtState"]) for d in decoded["Heartbeat_node3"]}
    assert {"PRE_OPERATIONAL", "OPERATIONAL"} <= states


def test_stock_master_remaps_a_tpdo_over_sdo(rig):
    channel, drive, network = rig
    node = canopen.BaseNode402(NODE, str(EDS_PATH))
    network.add_node(node)
    node.nmt.wait_for_heartbeat(timeout=2.0)
    node.tpdo.read()
    tpdo2 = node.tpdo[2]
    assert not tpdo2.enabled
    tpdo2.clear()
    tpdo2.add_variable(0x6041)
    tpdo2.add_variable(0x606C)
    tpdo2.trans_type = 2
    tpdo2.cob_id = 0x280 + NODE
    tpdo2.enabled = True
    tpdo2.save()                                   # canopen's own sequence of SDO writes
    assert drive.read_object(0x1A01, 0) == 2
    assert drive.read_object(0x1A01, 2) == 0x606C0020
    assert drive.read_object(0x1801, 1) == 0x280 + NODE and drive.read_object(0x1801, 2) == 2
    node.tpdo.read()                               # read back over SDO
    assert [v.index for v in node.tpdo[2]] == [0x6041, 0x606C] and node.tpdo[2].enabled
    node.nmt.state = "OPERATIONAL"
    network.sync.start(0.005)
    assert node.tpdo[2].wait_for_reception(timeout=1.0) is not None
    assert node.tpdo[2]["Statusword"].raw & 0x4F == 0x40


def test_serve_two_drives_for_a_duration():
    from redundant_hil.drive import serve
    channel = f"serve-{uuid.uuid4().hex}"
    drive_bus = can.Bus(interface="virtual", channel=channel)
    master = can.Bus(interface="virtual", channel=channel)
    try:
        drives = [EmulatedDrive(DriveConfig(node_id=n, heartbeat_producer_ms=20), bus_sender(drive_bus))
                  for n in (1, 2)]
        from redundant_hil.protocol import cia301
        for n in (1, 2):
            master.send(cia301.sdo_upload_request(n, 0x1018, 2))
        received = serve(drive_bus, drives, duration_s=0.15)
        assert received == 2
        frames = []
        while (m := master.recv(timeout=0.01)) is not None:
            frames.append(m)
        ids = [m.arbitration_id for m in frames]
        assert ids.count(0x701) >= 3 and ids.count(0x702) >= 3      # boot-up + heartbeats
        answers = [cia301.decode_sdo_response(m) for m in frames if m.arbitration_id in (0x581, 0x582)]
        assert [a.kind for a in answers] == ["upload", "upload"]
    finally:
        master.shutdown()
        drive_bus.shutdown()
