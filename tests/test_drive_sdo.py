"""SDO server of the emulated drive: abort codes, PDO parameters over SDO."""
import struct

import pytest

from redundant_hil.drive.testing import DriveHarness
from redundant_hil.protocol import cia301
from redundant_hil.protocol.cia301 import SdoAbort
from redundant_hil.protocol.cia402 import State402 as S


def u16(v):
    return struct.pack("<H", v)


def u32(v):
    return struct.pack("<L", v)


@pytest.fixture
def h():
    h = DriveHarness(node_id=5)
    h.enable()
    h.cycle(0x0F, 200)
    return h


def assert_abort(resp, code):
    assert resp.kind == "abort", resp
    assert resp.abort_code == code, hex(resp.abort_code)


def keeps_running(h):
    before = h.drive.counters.tpdo_sent
    h.cycle(0x0F, 200)
    assert h.drive.state is S.OPERATION_ENABLED
    assert h.drive.counters.tpdo_sent == before + 1


def test_unknown_index(h):
    assert_abort(h.sdo_read(0x2345, 0), 0x06020000)
    assert_abort(h.sdo_write(0x5FFF, 0, u16(1)), 0x06020000)
    keeps_running(h)


def test_unknown_subindex(h):
    assert_abort(h.sdo_read(0x1018, 9), 0x06090011)
    assert_abort(h.sdo_read(0x6041, 1), 0x06090011)
    assert_abort(h.sdo_write(0x1016, 7, u32(0)), 0x06090011)
    keeps_running(h)


def test_wrong_size(h):
    assert_abort(h.sdo_write(0x6040, 0, u32(6)), 0x06070010)
    assert_abort(h.sdo_write(0x6072, 0, b"\x10"), 0x06070010)
    keeps_running(h)


def test_write_to_read_only(h):
    assert_abort(h.sdo_write(0x6041, 0, u16(0)), 0x06010002)
    assert_abort(h.sdo_write(0x1000, 0, u32(0)), 0x06010002)
    assert_abort(h.sdo_write(0x6077, 0, u16(0)), 0x06010002)
    keeps_running(h)


def test_value_out_of_range(h):
    assert_abort(h.sdo_write(0x6060, 0, b"\x04"), 0x06090030)    # profile torque: unsupported
    assert_abort(h.sdo_write(0x1800, 2, b"\xF5"), 0x06090030)    # reserved transmission type
    assert_abort(h.sdo_write(0x605A, 0, struct.pack("<h", 9)), 0x06090031)
    assert_abort(h.sdo_write(0x605E, 0, struct.pack("<h", -1)), 0x06090032)
    assert_abort(h.sdo_write(0x6007, 0, struct.pack("<h", 4)), 0x06090031)
    assert_abort(h.sdo_write(0x1A00, 0, b"\x09"), 0x06090031)
    assert h.drive.read_object(0x605A) == 2
    keeps_running(h)


def test_aborts_are_counted_and_expedited_reads_work(h):
    n = h.drive.counters.sdo_aborts_sent
    assert_abort(h.sdo_read(0x2000, 0), 0x06020000)
    assert h.drive.counters.sdo_aborts_sent == n + 1
    r = h.sdo_read(0x1000, 0)
    assert r.kind == "upload" and struct.unpack("<L", r.data)[0] == 0x00020192
    assert struct.unpack("<L", h.sdo_read(0x6502, 0).data)[0] == 0x200
    assert struct.unpack("<L", h.sdo_read(0x1800, 1).data)[0] == 0x185
    assert struct.unpack("<L", h.sdo_read(0x1A00, 3).data)[0] == 0x60640020
    assert h.sdo_read(0x1A00, 0).data == b"\x03"


def test_invalid_command_specifier_and_short_frames_do_not_crash(h):
    r = h._sdo(cia301.frame(0x605, bytes([0xE0, 0x00, 0x10, 0, 0, 0, 0, 0])))
    assert_abort(r, SdoAbort.INVALID_COMMAND_SPECIFIER)
    r = h._sdo(cia301.frame(0x605, bytes([0x60, 0x00, 0x10, 0, 0, 0, 0, 0])))  # segment w/o init
    assert r.kind == "abort"
    assert h.send(cia301.frame(0x605, b"\x40\x00")) == []       # wrong DLC: ignored
    assert h.drive.counters.sdo_bad_length == 1
    keeps_running(h)


def test_segmented_upload_of_device_name(h):
    r = h.sdo_read(0x1008, 0)
    assert r.kind == "upload" and r.data == b""                 # segmented initiate
    name = b""
    toggle = 0
    for _ in range(10):
        out = h.send(cia301.frame(0x605, bytes([0x60 | toggle]) + bytes(7)))
        data = bytes(out[0].data)
        n = 7 - ((data[0] >> 1) & 7)
        name += data[1:1 + n]
        toggle ^= 0x10
        if data[0] & 1:
            break
    assert name == b"redundant-hil emulated drive"


def test_torque_window_and_limits_by_sdo(h):
    assert h.sdo_write(0x60E1, 0, u16(0)).kind == "download"
    assert h.drive.read_object(0x60E1) == 0
    h.cycle(0x0F, -500)
    assert h.drive.command_torque_nm == 0.0
    assert h.drive.counters.clamp_negative_limit >= 1


def test_remap_tpdo1_over_sdo_and_reject_bad_mappings(h):
    # mapping cannot change while the PDO is valid
    assert_abort(h.sdo_write(0x1A00, 0, b"\x00"), SdoAbort.CANNOT_STORE_DEVICE_STATE)
    # cob id cannot change while valid
    assert_abort(h.sdo_write(0x1800, 1, u32(0x190)), 0x06090030)
    assert h.sdo_write(0x1800, 1, u32(0x80000185)).kind == "download"
    assert_abort(h.sdo_write(0x1A00, 1, u32(0x60410010)), SdoAbort.PARAMETER_INCOMPATIBLE)
    assert h.sdo_write(0x1A00, 0, b"\x00").kind == "download"
    assert_abort(h.sdo_write(0x1A00, 1, u32(0x20000010)), SdoAbort.NOT_MAPPABLE)
    assert_abort(h.sdo_write(0x1A00, 1, u32(0x10000020)), SdoAbort.NOT_MAPPABLE)   # not mappable
    assert_abort(h.sdo_write(0x1A00, 1, u32(0x60410020)), SdoAbort.NOT_MAPPABLE)   # wrong length
    assert h.sdo_write(0x1A00, 1, u32(0x60410010)).kind == "download"
    assert h.sdo_write(0x1A00, 2, u32(0x606C0020)).kind == "download"
    assert h.sdo_write(0x1A00, 3, u32(0x60640020)).kind == "download"
    assert_abort(h.sdo_write(0x1A00, 0, b"\x03"), SdoAbort.PDO_LENGTH_EXCEEDED)   # 80 bits
    assert h.sdo_write(0x1A00, 0, b"\x02").kind == "download"
    assert h.sdo_write(0x1800, 1, u32(0x185)).kind == "download"
    h.drive.set_encoder(0)
    h.cycle(0x0F, 0)
    h.drive.set_encoder(100)
    out = h.cycle(0x0F, 0)
    tpdo = [m for m in out if m.arbitration_id == 0x185]
    assert len(tpdo) == 1 and len(tpdo[0].data) == 6
    sw, vel = struct.unpack("<Hl", tpdo[0].data)
    assert vel == 100_000                                        # 100 counts in 1 ms


def test_transmission_type_every_third_sync(h):
    h.sdo_write(0x1800, 2, b"\x03")
    sent = [len([m for m in h.cycle(0x0F, 0) if m.arbitration_id == 0x185]) for _ in range(9)]
    assert sum(sent) == 3


def test_rpdo2_enable_with_mode_mapping(h):
    assert h.sdo_write(0x1401, 1, u32(0x305)).kind == "download"
    h.send(cia301.frame(0x305, struct.pack("<Hb", 0x0F, 0)))     # controlword, mode 0
    h.sync()
    assert h.drive.read_object(0x6061) == 0
    h.cycle(0x0F, 300)
    assert h.drive.command_torque_nm == 0.0                     # no mode: no torque
    h.send(cia301.frame(0x305, struct.pack("<Hb", 0x0F, 4)))     # unsupported mode
    h.sync()
    assert h.drive.counters.rpdo_value_rejected == 1
    assert h.drive.read_object(0x6061) == 0


def test_no_sdo_answer_in_stopped(h):
    h.nmt(cia301.NmtCommand.STOP)
    assert h.send(cia301.sdo_upload_request(5, 0x1000, 0)) == []


def test_predefined_error_field(h):
    h.drive.inject_fault("internal", code=0x4310)
    assert h.sdo_read(0x1003, 0).data == b"\x01"
    assert struct.unpack("<L", h.sdo_read(0x1003, 1).data)[0] == 0x4310
    assert_abort(h.sdo_write(0x1003, 0, b"\x02"), 0x06090030)
    assert_abort(h.sdo_write(0x1003, 1, u32(0)), 0x06010002)
    assert h.sdo_write(0x1003, 0, b"\x00").kind == "download"
    assert h.sdo_read(0x1003, 0).data == b"\x00"


def test_counters_readable_over_sdo(h):
    from redundant_hil.protocol.make_eds import COUNTER_OBJECTS
    h.sdo_write(0x60E1, 0, u16(0))
    h.cycle(0x0F, -100)
    sub = COUNTER_OBJECTS.index("clamp_negative_limit") + 1
    value = struct.unpack("<L", h.sdo_read(0x2100, sub).data)[0]
    assert value == h.drive.counters.clamp_negative_limit >= 1
    assert_abort(h.sdo_write(0x2100, sub, u32(0)), 0x06010002)
