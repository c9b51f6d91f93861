"""The production boot against a CANopen slave stack the project did not write: canopen's
LocalNode serving the project's EDS, with a minimal CiA 402 state machine on 0x6040."""
from __future__ import annotations

import time

import can
import canopen

from redundant_hil.protocol import cia301, cia402, pdo, units
from redundant_hil.protocol.od import EDS_PATH
from redundant_hil.supervisor.master import CanopenMaster, MasterConfig

NODE = 5
STATUS = {cia402.CMD_SHUTDOWN: 0x0221, cia402.CMD_SWITCH_ON: 0x0233, cia402.CMD_ENABLE_OPERATION: 0x0237,
          cia402.CMD_DISABLE_VOLTAGE: 0x0250}


def test_the_boot_configures_canopen_local_node_with_standard_services_only():
    channel = f"third-party-{time.monotonic_ns()}"
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel, receive_own_messages=False)
    node = canopen.LocalNode(NODE, str(EDS_PATH))
    network.add_node(node)
    node.sdo[0x6041].raw = 0x0250  # SWITCH ON DISABLED

    def on_write(index, subindex, od, data):  # the slave's CiA 402 logic: its own, minimal
        if index == 0x6040:
            node.sdo[0x6041].raw = STATUS.get(int.from_bytes(data, "little") & 0x8F, node.sdo[0x6041].raw)

    node.add_write_callback(on_write)

    def on_nmt(can_id, data, timestamp):  # boot-up after a reset, as CiA 301 asks of a slave
        if data[0] == cia301.NmtCommand.RESET_COMMUNICATION and data[1] == NODE:
            network.send_message(0x700 + NODE, [0])
            node.nmt.state = "PRE-OPERATIONAL"

    network.subscribe(0, on_nmt)
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    master = CanopenMaster(bus, MasterConfig(node_ids=(NODE,)))
    try:
        master.boot({NODE: (0.0, 0.25)}, {NODE: 0.3})
        od = node.sdo
        assert od[0x6041].raw & 0x6F == 0x27  # OPERATION ENABLED
        rated = units.rated_torque_mnm_to_nm(od[0x6076].raw)
        assert od[0x1600][0].raw == len(pdo.DEFAULT_RPDO1) and od[0x1A00][0].raw == len(pdo.DEFAULT_TPDO1)
        assert [od[0x1A00][i + 1].raw for i in range(len(pdo.DEFAULT_TPDO1))] == [pdo.encode_mapping_entry(e) for e in pdo.DEFAULT_TPDO1]
        assert od[0x1400][1].raw == cia301.cob_rpdo(1, NODE) and od[0x1800][2].raw == 1
        assert od[0x60E0].raw == units.torque_limit_nm_to_permille(0.25, rated) and od[0x60E1].raw == 0
        assert od[0x1017].raw == 10 and od[0x1016][1].raw == (0x7F << 16) | 50
        assert od[0x6007].raw == 3 and od[0x607E].raw == 0 and od[0x6060].raw == 10
        assert node.nmt.state == "OPERATIONAL"
    finally:
        bus.shutdown()
        network.disconnect()
