"""protocol/: scaling, frame codecs, statusword decoding, PDO codecs, EDS, DBC."""
import argparse
import math

import cantools
import pytest
from canopen.objectdictionary import import_od

from redundant_hil.protocol import cia301, cia402, pdo, units
from redundant_hil.protocol.cia301 import NmtCommand, NmtState
from redundant_hil.protocol.cia402 import State402 as S
from redundant_hil.protocol.dbc import build_database
from redundant_hil.protocol.make_eds import eds_text
from redundant_hil.protocol.od import EDS_PATH, load_object_dictionary


# ------------------------------------------------------------------ units
def test_torque_scaling_per_mille_of_rated():
    assert units.torque_nm_to_permille(1.5, 2.0) == 750
    assert units.torque_nm_to_permille(-0.0014, 1.0) == -1
    assert units.torque_nm_to_permille(1e6, 1.0) == 32767        # INTEGER16 saturation
    assert units.torque_nm_to_permille(-1e6, 1.0) == -32768
    assert units.permille_to_torque_nm(750, 2.0) == pytest.approx(1.5)
    assert units.torque_limit_nm_to_permille(-3.0, 1.0) == 3000
    assert units.torque_limit_nm_to_permille(1e9, 1.0) == 0xFFFF
    assert units.rated_torque_nm_to_mnm(2.5) == 2500
    assert units.rated_torque_mnm_to_nm(2500) == 2.5


def test_count_scaling_and_wrap():
    assert units.counts_to_rad(1024, 4096) == pytest.approx(math.pi / 2)
    assert units.rad_to_counts(math.pi / 2, 4096) == 1024
    assert units.rad_to_counts(-1e-9, 4096) == -1                # floor, like an encoder
    assert units.rad_per_s_to_counts_per_s(2 * math.pi, 4096) == 4096
    assert units.counts_per_s_to_rad_per_s(4096, 4096) == pytest.approx(2 * math.pi)
    assert units.wrap_int32(2**31) == -2**31
    assert units.wrap_int32(-2**31 - 1) == 2**31 - 1


# ----------------------------------------------------------------- frames
def test_nmt_sync_heartbeat_frames():
    m = cia301.nmt_frame(NmtCommand.RESET_NODE, 5)
    assert m.arbitration_id == 0 and bytes(m.data) == b"\x81\x05" and not m.is_extended_id
    assert cia301.decode_nmt(m) == (NmtCommand.RESET_NODE, 5)
    assert bytes(cia301.sync_frame().data) == b"" and cia301.sync_frame().arbitration_id == 0x80
    assert cia301.decode_sync(cia301.sync_frame(7)) == 7
    hb = cia301.heartbeat_frame(5, NmtState.OPERATIONAL)
    assert hb.arbitration_id == 0x705 and cia301.decode_heartbeat(hb) == (5, NmtState.OPERATIONAL)
    assert bytes(cia301.bootup_frame(5).data) == b"\x00"
    with pytest.raises(ValueError):
        cia301.nmt_frame(0x33, 1)


def test_emcy_roundtrip():
    m = cia301.emcy_frame(9, 0x2310, 0x03, b"\x01\x02")
    assert m.arbitration_id == 0x89 and len(m.data) == 8
    e = cia301.decode_emcy(m)
    assert (e.node_id, e.error_code, e.error_register) == (9, 0x2310, 0x03)
    assert e.manufacturer == b"\x01\x02\x00\x00\x00"
    assert cia402.error_register_bits(0x2310) == 0x03
    assert cia402.error_register_bits(0x4310) == 0x09
    assert cia402.error_register_bits(0x8130) == 0x11
    assert cia402.error_register_bits(0) == 0


def test_sdo_helpers():
    up = cia301.sdo_upload_request(4, 0x6041, 0)
    assert up.arbitration_id == 0x604 and bytes(up.data) == b"\x40\x41\x60\x00\x00\x00\x00\x00"
    down = cia301.sdo_download_request(4, 0x6040, 0, b"\x06\x00")
    assert bytes(down.data) == b"\x2b\x40\x60\x00\x06\x00\x00\x00"
    r = cia301.decode_sdo_response(cia301.frame(0x584, b"\x4b\x41\x60\x00\x37\x02\x00\x00"))
    assert r.kind == "upload" and r.data == b"\x37\x02"
    r = cia301.decode_sdo_response(cia301.sdo_abort_frame(0x584, 0x6041, 0, 0x06010002))
    assert r.kind == "abort" and r.abort_code == cia301.SdoAbort.READ_ONLY
    with pytest.raises(ValueError):
        cia301.sdo_download_request(4, 0x6040, 0, b"12345")


# ----------------------------------------------------------------- CiA 402
@pytest.mark.parametrize("sw, state", [
    (0x0000, S.NOT_READY_TO_SWITCH_ON), (0x0250, S.SWITCH_ON_DISABLED),
    (0x0231, S.READY_TO_SWITCH_ON), (0x0233, S.SWITCHED_ON), (0x1237, S.OPERATION_ENABLED),
    (0x0217, S.QUICK_STOP_ACTIVE), (0x021F, S.FAULT_REACTION_ACTIVE), (0x0208, S.FAULT),
    (0x0218, S.FAULT), (0x0001, S.UNKNOWN),
])
def test_decode_statusword(sw, state):
    assert cia402.decode_statusword(sw) is state


def test_state_bits_decode_to_their_state():
    for state in S:
        if state is not S.UNKNOWN:
            assert cia402.decode_statusword(cia402.statusword_state_bits(state)) is state


def test_decode_controlword_commands():
    C = cia402.Command402
    assert cia402.decode_controlword(0x06) is C.SHUTDOWN
    assert cia402.decode_controlword(0x07) is C.SWITCH_ON
    assert cia402.decode_controlword(0x0F) is C.ENABLE_OPERATION
    assert cia402.decode_controlword(0x00) is C.DISABLE_VOLTAGE
    assert cia402.decode_controlword(0x0D) is C.DISABLE_VOLTAGE      # bit 1 clear
    assert cia402.decode_controlword(0x02) is C.QUICK_STOP
    assert cia402.decode_controlword(0x0B) is C.QUICK_STOP
    assert cia402.decode_controlword(0x80) is C.FAULT_RESET
    assert cia402.decode_controlword(0x10F) is C.ENABLE_OPERATION    # halt bit is separate


# --------------------------------------------------------------------- PDO
def test_pdo_codec_default_mappings():
    codec = pdo.PdoCodec(pdo.DEFAULT_TPDO1)
    assert codec.size == 8
    data = codec.pack((0x1237, -250, -123456))
    assert pdo.decode_tpdo1(data) == (0x1237, -250, -123456)
    m = pdo.rpdo1_frame(2, 0x0F, -100)
    assert m.arbitration_id == 0x202 and bytes(m.data) == b"\x0f\x00\x9c\xff"
    e = pdo.decode_mapping_entry(0x60770010, signed=True)
    assert e == pdo.MappingEntry(0x6077, 0, 16, True)
    assert pdo.encode_mapping_entry(e) == 0x60770010
    with pytest.raises(ValueError, match="exceeds 64"):
        pdo.PdoCodec(pdo.DEFAULT_TPDO1 + (pdo.MappingEntry(0x6041, 0, 16),))
    with pytest.raises(ValueError, match="unsupported mapped length"):
        pdo.PdoCodec((pdo.MappingEntry(0x6041, 0, 12),))


# --------------------------------------------------------------------- EDS
def test_eds_file_is_generated_from_the_table():
    assert EDS_PATH.read_text() == eds_text(), "rerun: python -m redundant_hil.protocol.make_eds"


def test_eds_loads_with_canopen_import_od():
    od = import_od(str(EDS_PATH), 12)
    for index in (0x1000, 0x1001, 0x1005, 0x1006, 0x1014, 0x1016, 0x1017, 0x1018,
                  0x1400, 0x1401, 0x1402, 0x1403, 0x1600, 0x1601, 0x1602, 0x1603,
                  0x1800, 0x1801, 0x1802, 0x1803, 0x1A00, 0x1A01, 0x1A02, 0x1A03,
                  0x6007, 0x603F, 0x6040, 0x6041, 0x605A, 0x605E, 0x6060, 0x6061,
                  0x6064, 0x606C, 0x6071, 0x6072, 0x6076, 0x6077, 0x60E0, 0x60E1, 0x6502):
        assert index in od, hex(index)
    assert od[0x1800][1].default == 0x18C and od[0x1400][1].default == 0x20C
    assert od[0x1801][1].default == 0x8000028C
    assert od[0x1A00][0].default == 3 and od[0x1A00][3].default == 0x60640020
    assert od[0x6071].pdo_mappable and od[0x6041].access_type == "ro"
    assert od[0x1014].default == 0x8C
    assert load_object_dictionary(12)[0x1018][2].default == 0x402


# --------------------------------------------------------------------- DBC
def test_dbc_from_pdo_mapping_roundtrip(tmp_path):
    db = build_database([1, 2])
    text = db.as_dbc_string()
    loaded = cantools.database.load_string(text, database_format="dbc")
    tpdo = loaded.get_message_by_name("TPDO1_node2")
    assert tpdo.frame_id == 0x182 and tpdo.length == 8
    names = [s.name for s in tpdo.signals]
    assert names[:7] == ["SW_ReadyToSwitchOn", "SW_SwitchedOn", "SW_OperationEnabled", "SW_Fault",
                         "SW_VoltageEnabled", "SW_QuickStop", "SW_SwitchOnDisabled"]
    assert names[-2:] == ["TorqueActual", "PositionActual"]
    assert tpdo.get_signal_by_name("TorqueActual").is_signed
    assert tpdo.get_signal_by_name("TorqueActual").unit == "Nm"
    data = pdo.PdoCodec(pdo.DEFAULT_TPDO1).pack((0x1237, -5, 1024))
    decoded = loaded.decode_message(0x182, data)
    # EDS defaults: 0x6076 = 1000 mN m, 0x608F:1 = 4096 counts per revolution
    assert decoded["TorqueActual"] == pytest.approx(-0.005) and decoded["PositionActual"] == pytest.approx(math.pi / 2)
    raw = loaded.decode_message(0x182, data, scaling=False)
    sw_bits = [s for s in tpdo.signals if s.name.startswith("SW_")]
    assert sum(raw[s.name] << s.start for s in sw_bits) == 0x1237  # the bits cover the statusword once
    assert decoded["SW_OperationEnabled"] == 1 and decoded["SW_Fault"] == 0 and decoded["SW_TargetReached"] == 0
    rpdo = loaded.get_message_by_name("RPDO1_node1")
    assert rpdo.frame_id == 0x201 and rpdo.length == 4
    cmd = loaded.decode_message(0x201, bytes(pdo.rpdo1_frame(1, 0x0F, -7).data))
    assert cmd["TargetTorque"] == pytest.approx(-0.007)
    assert [cmd[f"CW_{b}"] for b in ("SwitchOn", "EnableVoltage", "QuickStop", "EnableOperation", "FaultReset")] == [1, 1, 1, 1, 0]
    sdo = loaded.decode_message(0x601, bytes([0x40, 0x41, 0x60, 0, 0, 0, 0, 0]))
    assert str(sdo["SdoCommand"]) == "upload_request" and sdo["SdoIndex"] == 0x6041
    assert str(loaded.decode_message(0, b"\x01\x00")["NmtCommand"]) == "START"
    with pytest.raises(ValueError):
        build_database([0])


def test_hil_export_dbc_command(tmp_path, capsys):
    from redundant_hil.tools import cmd_export
    parser = argparse.ArgumentParser()
    cmd_export.register(parser.add_subparsers(dest="command"))
    out = tmp_path / "x.dbc"
    args = parser.parse_args(["export", "dbc", "-o", str(out), "--nodes", "4,5"])
    assert args.func(args) == 0
    names = {m.name for m in cantools.database.load_file(str(out)).messages}
    assert {"TPDO1_node4", "RPDO1_node5", "EMCY_node4", "Heartbeat_node5", "SYNC"} <= names
    args = parser.parse_args(["export", "dbc", "--nodes", "1"])
    assert args.func(args) == 0
    assert "TPDO1_node1" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        args = parser.parse_args(["export", "dbc", "--nodes", "0,x"])
        args.func(args)


def test_cli_registers_export():
    import redundant_hil.tools.cli as cli
    assert "redundant_hil.tools.cmd_export" in cli.COMMAND_MODULES


def test_statusword_table_decodes_as_the_masks_do():
    # decode_statusword looks the state up by bits 0..6; every statusword must decode
    # as the CiA 402 masks say (first matching state, else UNKNOWN).
    from redundant_hil.protocol import cia402

    for sw in range(0x10000):
        want = next((state for state, (mask, value) in cia402.STATUSWORD_MASKS.items() if sw & mask == value),
                    cia402.State402.UNKNOWN)
        assert cia402.decode_statusword(sw) is want, hex(sw)
