"""Generate protocol/emulated_drive.eds from one table (``python -m redundant_hil.protocol.make_eds``).

The EDS file is committed; this module is its source.  A test checks that
the committed file equals ``eds_text()``, so edit the table here and rerun.
Defaults that depend on the drive's configuration (0x6072, 0x6076, 0x60E0,
0x60E1, 0x608F, 0x1017, identity serial) are written by the drive at
start-up; the EDS holds generic values.
"""
from __future__ import annotations

import sys
from pathlib import Path

U8, U16, U32, I8, I16, I32, VSTR = 0x0005, 0x0006, 0x0007, 0x0002, 0x0003, 0x0004, 0x0009

# (sub, name, type, access, pdo_mappable, default, low, high)
Var = tuple


def _var(name, dtype, access, default, pdo=0, low=None, high=None):
    return (0, name, dtype, access, pdo, default, low, high)


def _pdo_comm(index: int, rx: bool, cob: str):
    subs = [(0, "Highest sub-index supported", U8, "const", 0, "5" if not rx else "2", None, None),
            (1, "COB-ID used by PDO", U32, "rw", 0, cob, None, None),
            (2, "Transmission type", U8, "rw", 0, "1", None, None)]
    if not rx:
        subs[0] = (0, "Highest sub-index supported", U8, "const", 0, "6", None, None)
        subs += [(3, "Inhibit time", U16, "rw", 0, "0", None, None),
                 (5, "Event timer", U16, "rw", 0, "0", None, None),
                 (6, "SYNC start value", U8, "rw", 0, "0", None, None)]
    kind = "RPDO" if rx else "TPDO"
    return (index, f"{kind} communication parameter {index & 0xF}", 0x9, subs)


def _pdo_map(index: int, rx: bool, entries: list[str]):
    subs = [(0, "Number of mapped objects", U8, "rw", 0, str(len(entries)), 0, 8)]
    for i in range(1, 9):
        default = entries[i - 1] if i <= len(entries) else "0x00000000"
        subs.append((i, f"Mapped object {i}", U32, "rw", 0, default, None, None))
    kind = "RPDO" if rx else "TPDO"
    return (index, f"{kind} mapping parameter {index & 0xF}", 0x9, subs)


# 0x2100 sub 1.. (manufacturer specific): drive counters, readable over SDO.
# 0x1015 in 100 us units: at most one EMCY per millisecond (a bad-frame flood cannot
# turn into an EMCY flood); 0 sends every EMCY at once.
EMCY_INHIBIT_DEFAULT = 10

COUNTER_OBJECTS = ("clamp_max_torque", "clamp_positive_limit", "clamp_negative_limit",
                   "clamp_output", "rx_garbage", "rpdo_bad_length", "rx_not_for_me",
                   "sdo_aborts_sent", "emcy_sent", "tpdo_sent", "controlword_rejected",
                   "heartbeat_timeouts", "rpdo_timeouts")

# index -> object; an object is (index, name, object_type, subs) where a VAR
# has a single sub 0 entry.
OBJECTS = [
    (0x1000, "Device type", 0x7, [_var("Device type", U32, "ro", "0x00020192")]),
    (0x1001, "Error register", 0x7, [_var("Error register", U8, "ro", "0", pdo=1)]),
    (0x1003, "Pre-defined error field", 0x8,
     [(0, "Number of errors", U8, "rw", 0, "0", None, None)]
     + [(i, f"Standard error field {i}", U32, "ro", 0, "0", None, None) for i in range(1, 9)]),
    (0x1005, "COB-ID SYNC", 0x7, [_var("COB-ID SYNC", U32, "rw", "0x00000080")]),
    (0x1006, "Communication cycle period", 0x7,
     [_var("Communication cycle period", U32, "rw", "0")]),
    (0x1008, "Manufacturer device name", 0x7,
     [_var("Manufacturer device name", VSTR, "const", "redundant-hil emulated drive")]),
    (0x100A, "Manufacturer software version", 0x7,
     [_var("Manufacturer software version", VSTR, "const", "0.1.0")]),
    (0x1014, "COB-ID EMCY", 0x7, [_var("COB-ID EMCY", U32, "rw", "$NODEID+0x80")]),
    (0x1015, "Inhibit time EMCY", 0x7, [_var("Inhibit time EMCY", U16, "rw", str(EMCY_INHIBIT_DEFAULT))]),
    (0x1016, "Consumer heartbeat time", 0x8,
     [(0, "Highest sub-index supported", U8, "const", 0, "2", None, None),
      (1, "Consumer heartbeat time 1", U32, "rw", 0, "0", None, None),
      (2, "Consumer heartbeat time 2", U32, "rw", 0, "0", None, None)]),
    (0x1017, "Producer heartbeat time", 0x7,
     [_var("Producer heartbeat time", U16, "rw", "0")]),
    (0x1018, "Identity object", 0x9,
     [(0, "Highest sub-index supported", U8, "const", 0, "4", None, None),
      (1, "Vendor-ID", U32, "ro", 0, "0x00000000", None, None),
      (2, "Product code", U32, "ro", 0, "0x00000402", None, None),
      (3, "Revision number", U32, "ro", 0, "0x00010000", None, None),
      (4, "Serial number", U32, "ro", 0, "0x00000000", None, None)]),
    _pdo_comm(0x1400, True, "$NODEID+0x200"),
    _pdo_comm(0x1401, True, "$NODEID+0x80000300"),
    _pdo_comm(0x1402, True, "$NODEID+0x80000400"),
    _pdo_comm(0x1403, True, "$NODEID+0x80000500"),
    _pdo_map(0x1600, True, ["0x60400010", "0x60710010"]),
    _pdo_map(0x1601, True, ["0x60400010", "0x60600008"]),
    _pdo_map(0x1602, True, ["0x60E00010", "0x60E10010", "0x60720010"]),
    _pdo_map(0x1603, True, []),
    _pdo_comm(0x1800, False, "$NODEID+0x180"),
    _pdo_comm(0x1801, False, "$NODEID+0x80000280"),
    _pdo_comm(0x1802, False, "$NODEID+0x80000380"),
    _pdo_comm(0x1803, False, "$NODEID+0x80000480"),
    _pdo_map(0x1A00, False, ["0x60410010", "0x60770010", "0x60640020"]),
    _pdo_map(0x1A01, False, ["0x606C0020", "0x60610008", "0x603F0010"]),
    _pdo_map(0x1A02, False, ["0x60410010", "0x60610008", "0x10010008"]),
    _pdo_map(0x1A03, False, []),
    (0x2100, "Emulator counters", 0x9,
     [(0, "Highest sub-index supported", U8, "const", 0, str(len(COUNTER_OBJECTS)), None, None)]
     + [(i, name, U32, "ro", 0, "0", None, None)
        for i, name in enumerate(COUNTER_OBJECTS, start=1)]),
    (0x603F, "Error code", 0x7, [_var("Error code", U16, "ro", "0", pdo=1)]),
    (0x6007, "Abort connection option code", 0x7,
     [_var("Abort connection option code", I16, "rw", "1", low="0", high="3")]),
    (0x6040, "Controlword", 0x7, [_var("Controlword", U16, "rw", "0", pdo=1)]),
    (0x6041, "Statusword", 0x7, [_var("Statusword", U16, "ro", "0", pdo=1)]),
    (0x605A, "Quick stop option code", 0x7,
     [_var("Quick stop option code", I16, "rw", "2", low="0", high="8")]),
    (0x605E, "Fault reaction option code", 0x7,
     [_var("Fault reaction option code", I16, "rw", "2", low="0", high="4")]),
    (0x6060, "Modes of operation", 0x7,
     [_var("Modes of operation", I8, "rw", "10", pdo=1)]),
    (0x6061, "Modes of operation display", 0x7,
     [_var("Modes of operation display", I8, "ro", "10", pdo=1)]),
    (0x6064, "Position actual value", 0x7,
     [_var("Position actual value", I32, "ro", "0", pdo=1)]),
    (0x606C, "Velocity actual value", 0x7,
     [_var("Velocity actual value", I32, "ro", "0", pdo=1)]),
    (0x6071, "Target torque", 0x7, [_var("Target torque", I16, "rw", "0", pdo=1)]),
    (0x6072, "Max torque", 0x7, [_var("Max torque", U16, "rw", "3000", pdo=1)]),
    (0x6076, "Motor rated torque", 0x7, [_var("Motor rated torque", U32, "ro", "1000")]),
    (0x6077, "Torque actual value", 0x7, [_var("Torque actual value", I16, "ro", "0", pdo=1)]),
    (0x608F, "Position encoder resolution", 0x9,
     [(0, "Highest sub-index supported", U8, "const", 0, "2", None, None),
      (1, "Encoder increments", U32, "ro", 0, "4096", None, None),
      (2, "Motor revolutions", U32, "ro", 0, "1", None, None)]),
    (0x60E0, "Positive torque limit value", 0x7,
     [_var("Positive torque limit value", U16, "rw", "3000", pdo=1)]),
    (0x60E1, "Negative torque limit value", 0x7,
     [_var("Negative torque limit value", U16, "rw", "3000", pdo=1)]),
    (0x607E, "Polarity", 0x7, [_var("Polarity", U8, "rw", "0")]),
    (0x6502, "Supported drive modes", 0x7,
     [_var("Supported drive modes", U32, "ro", "0x00000200")]),
]

MANDATORY = (0x1000, 0x1001, 0x1018)


def eds_text() -> str:
    out: list[str] = []

    def section(name: str, items: list[tuple[str, str]]):
        out.append(f"[{name}]")
        out.extend(f"{k}={v}" for k, v in items)
        out.append("")

    section("FileInfo", [
        ("FileName", "emulated_drive.eds"), ("FileVersion", "1"), ("FileRevision", "0"),
        ("EDSVersion", "4.0"),
        ("Description", "Emulated CiA 402 servo drive, cyclic synchronous torque"),
        ("CreatedBy", "redundant-hil protocol/make_eds.py")])
    section("DeviceInfo", [
        ("VendorName", "redundant-hil"), ("VendorNumber", "0x00000000"),
        ("ProductName", "Emulated CST drive"), ("ProductNumber", "0x00000402"),
        ("RevisionNumber", "0x00010000"),
        ("BaudRate_10", "0"), ("BaudRate_20", "0"), ("BaudRate_50", "0"),
        ("BaudRate_125", "1"), ("BaudRate_250", "1"), ("BaudRate_500", "1"),
        ("BaudRate_800", "0"), ("BaudRate_1000", "1"),
        ("SimpleBootUpMaster", "0"), ("SimpleBootUpSlave", "1"), ("Granularity", "8"),
        ("DynamicChannelsSupported", "0"), ("GroupMessaging", "0"),
        ("NrOfRXPDO", "4"), ("NrOfTXPDO", "4"), ("LSS_Supported", "0")])
    section("DummyUsage", [(f"Dummy000{i}", "0") for i in range(1, 8)])
    section("Comments", [("Lines", "0")])
    mandatory = [o for o in OBJECTS if o[0] in MANDATORY]
    optional = [o for o in OBJECTS if o[0] not in MANDATORY and not 0x2000 <= o[0] < 0x6000]
    manufacturer = [o for o in OBJECTS if 0x2000 <= o[0] < 0x6000]
    section("MandatoryObjects", [("SupportedObjects", str(len(mandatory)))]
            + [(str(i + 1), f"0x{o[0]:04X}") for i, o in enumerate(mandatory)])
    section("OptionalObjects", [("SupportedObjects", str(len(optional)))]
            + [(str(i + 1), f"0x{o[0]:04X}") for i, o in enumerate(optional)])
    section("ManufacturerObjects", [("SupportedObjects", str(len(manufacturer)))]
            + [(str(i + 1), f"0x{o[0]:04X}") for i, o in enumerate(manufacturer)])

    def var_items(sub):
        _, name, dtype, access, pdo, default, low, high = sub
        items = [("ParameterName", name), ("ObjectType", "0x7"),
                 ("DataType", f"0x{dtype:04X}"), ("AccessType", access)]
        if low is not None:
            items.append(("LowLimit", str(low)))
        if high is not None:
            items.append(("HighLimit", str(high)))
        items += [("DefaultValue", default), ("PDOMapping", str(pdo))]
        return items

    for index, name, otype, subs in sorted(OBJECTS):
        if otype == 0x7:
            section(f"{index:04X}", var_items(subs[0]))
            continue
        section(f"{index:04X}", [("ParameterName", name), ("ObjectType", f"0x{otype:X}"),
                                 ("SubNumber", str(len(subs)))])
        for sub in subs:
            section(f"{index:04X}sub{sub[0]:X}", var_items(sub))
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    target = Path(__file__).with_name("emulated_drive.eds")
    target.write_text(eds_text())
    print(f"wrote {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
