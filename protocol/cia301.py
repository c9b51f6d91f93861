"""CiA 301 services as plain frames: NMT, SYNC, heartbeat, EMCY, SDO (expedited).

Shared by the emulated drive (drive/) and the master (supervisor/), so both
sides use the same identifiers, command codes and layouts.  Everything here is
stateless; frames are ``can.Message`` objects with 11-bit identifiers.

Identifiers (predefined connection set):
    ``COB_NMT`` (0x000), ``COB_SYNC`` (0x080), ``cob_emcy(n)`` (0x080+n),
    ``cob_tpdo(k, n)`` (TPDO k=1..4: 0x180/0x280/0x380/0x480 + n),
    ``cob_rpdo(k, n)`` (RPDO k=1..4: 0x200/0x300/0x400/0x500 + n),
    ``cob_sdo_tx(n)`` (server->client 0x580+n), ``cob_sdo_rx(n)`` (client->server
    0x600+n), ``cob_heartbeat(n)`` (0x700+n).

NMT:
    ``NmtCommand`` (START, STOP, ENTER_PRE_OPERATIONAL, RESET_NODE,
    RESET_COMMUNICATION), ``NmtState`` (BOOTUP=0, STOPPED=4, OPERATIONAL=5,
    PRE_OPERATIONAL=0x7F), ``nmt_frame(command, node_id=0)`` (0 = all nodes),
    ``decode_nmt(msg) -> (NmtCommand, node_id)`` (raises ``FrameError``).
SYNC:
    ``sync_frame(counter=None)``; ``decode_sync(msg) -> counter or None``.
Heartbeat:
    ``heartbeat_frame(node_id, state)``; ``bootup_frame(node_id)``;
    ``decode_heartbeat(msg) -> (node_id, NmtState)``.
EMCY:
    ``emcy_frame(node_id, error_code, error_register, manufacturer=b"")``,
    ``decode_emcy(msg) -> Emcy(node_id, error_code, error_register, manufacturer)``;
    ``ErrorRegister`` bits for 0x1001.  Error codes are in ``protocol.cia402``.
SDO (expedited only on the client helpers; the drive's server also does
segmented transfers through the canopen library):
    ``SdoAbort`` codes, ``sdo_upload_request(node_id, index, subindex)``,
    ``sdo_download_request(node_id, index, subindex, data)`` (1..4 bytes),
    ``decode_sdo_response(msg) -> SdoResponse(kind, index, subindex, data, abort_code)``.

``FrameError`` (a ``ValueError``) is raised by the decoders for malformed
frames, with a message that says what is wrong.
"""
from __future__ import annotations

import enum
import struct
from typing import NamedTuple, Optional

import can

COB_NMT = 0x000
COB_SYNC = 0x080
EMCY_BASE = 0x080
TPDO_BASE = (0x180, 0x280, 0x380, 0x480)
RPDO_BASE = (0x200, 0x300, 0x400, 0x500)
SDO_TX_BASE = 0x580
SDO_RX_BASE = 0x600
HEARTBEAT_BASE = 0x700


class FrameError(ValueError):
    """A received frame does not have the layout its identifier requires."""


def cob_emcy(node_id: int) -> int:
    return EMCY_BASE + node_id


def cob_tpdo(pdo_number: int, node_id: int) -> int:
    return TPDO_BASE[pdo_number - 1] + node_id


def cob_rpdo(pdo_number: int, node_id: int) -> int:
    return RPDO_BASE[pdo_number - 1] + node_id


def cob_sdo_tx(node_id: int) -> int:
    return SDO_TX_BASE + node_id


def cob_sdo_rx(node_id: int) -> int:
    return SDO_RX_BASE + node_id


def cob_heartbeat(node_id: int) -> int:
    return HEARTBEAT_BASE + node_id


def check_node_id(node_id: int) -> int:
    if not 1 <= node_id <= 127:
        raise ValueError(f"CANopen node id must be 1..127, got {node_id}")
    return node_id


def frame(cob_id: int, data: bytes = b"", timestamp: float = 0.0) -> can.Message:
    """An 11-bit data frame."""
    return can.Message(arbitration_id=cob_id, data=data, is_extended_id=False,
                       timestamp=timestamp)


# --------------------------------------------------------------------- NMT
class NmtCommand(enum.IntEnum):
    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(enum.IntEnum):
    BOOTUP = 0x00          # also "initialising"; sent once as the boot-up message
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


NMT_STATE_NAMES = {
    NmtState.BOOTUP: "INITIALISING",
    NmtState.STOPPED: "STOPPED",
    NmtState.OPERATIONAL: "OPERATIONAL",
    NmtState.PRE_OPERATIONAL: "PRE-OPERATIONAL",
}


def nmt_frame(command: int, node_id: int = 0) -> can.Message:
    """NMT module control; node_id 0 addresses all nodes."""
    return frame(COB_NMT, bytes((int(NmtCommand(command)), node_id)))


def decode_nmt(msg: can.Message) -> tuple[NmtCommand, int]:
    if msg.dlc != 2 or len(msg.data) != 2:
        raise FrameError(f"NMT frame must have 2 data bytes, got {len(msg.data)}")
    try:
        command = NmtCommand(msg.data[0])
    except ValueError:
        raise FrameError(f"unknown NMT command specifier 0x{msg.data[0]:02X}") from None
    return command, msg.data[1]


# -------------------------------------------------------------------- SYNC
def sync_frame(counter: Optional[int] = None) -> can.Message:
    """SYNC without data, or with the optional 1-byte counter (1..240)."""
    return frame(COB_SYNC, b"" if counter is None else bytes((counter,)))


def decode_sync(msg: can.Message) -> Optional[int]:
    n = len(msg.data)
    if n == 0:
        return None
    if n == 1:
        return msg.data[0]
    raise FrameError(f"SYNC frame must have 0 or 1 data bytes, got {n}")


# --------------------------------------------------------------- heartbeat
def heartbeat_frame(node_id: int, state: int) -> can.Message:
    return frame(cob_heartbeat(node_id), bytes((int(state) & 0x7F,)))


def bootup_frame(node_id: int) -> can.Message:
    return frame(cob_heartbeat(node_id), b"\x00")


def decode_heartbeat(msg: can.Message) -> tuple[int, NmtState]:
    if len(msg.data) != 1:
        raise FrameError(f"heartbeat frame must have 1 data byte, got {len(msg.data)}")
    node_id = msg.arbitration_id - HEARTBEAT_BASE
    try:
        state = NmtState(msg.data[0] & 0x7F)
    except ValueError:
        raise FrameError(f"unknown NMT state 0x{msg.data[0]:02X} in heartbeat") from None
    return node_id, state


# -------------------------------------------------------------------- EMCY
class ErrorRegister(enum.IntFlag):
    """Bits of the error register 0x1001 (also byte 2 of every EMCY)."""
    GENERIC = 0x01
    CURRENT = 0x02
    VOLTAGE = 0x04
    TEMPERATURE = 0x08
    COMMUNICATION = 0x10
    DEVICE_PROFILE = 0x20
    MANUFACTURER = 0x80


class Emcy(NamedTuple):
    node_id: int
    error_code: int
    error_register: int
    manufacturer: bytes


_EMCY = struct.Struct("<HB5s")


def emcy_frame(node_id: int, error_code: int, error_register: int,
               manufacturer: bytes = b"") -> can.Message:
    return frame(cob_emcy(node_id), _EMCY.pack(error_code, error_register,
                                               bytes(manufacturer[:5])))


def decode_emcy(msg: can.Message) -> Emcy:
    if len(msg.data) != 8:
        raise FrameError(f"EMCY frame must have 8 data bytes, got {len(msg.data)}")
    code, register, manufacturer = _EMCY.unpack(bytes(msg.data))
    return Emcy(msg.arbitration_id - EMCY_BASE, code, register, manufacturer)


# --------------------------------------------------------------------- SDO
class SdoAbort(enum.IntEnum):
    TOGGLE_NOT_ALTERNATED = 0x05030000
    TIMEOUT = 0x05040000
    INVALID_COMMAND_SPECIFIER = 0x05040001
    UNSUPPORTED_ACCESS = 0x06010000
    WRITE_ONLY = 0x06010001
    READ_ONLY = 0x06010002
    OBJECT_DOES_NOT_EXIST = 0x06020000
    NOT_MAPPABLE = 0x06040041
    PDO_LENGTH_EXCEEDED = 0x06040042
    PARAMETER_INCOMPATIBLE = 0x06040043
    HARDWARE_ERROR = 0x06060000
    LENGTH_MISMATCH = 0x06070010
    LENGTH_TOO_HIGH = 0x06070012
    LENGTH_TOO_LOW = 0x06070013
    SUBINDEX_DOES_NOT_EXIST = 0x06090011
    VALUE_RANGE_EXCEEDED = 0x06090030
    VALUE_TOO_HIGH = 0x06090031
    VALUE_TOO_LOW = 0x06090032
    GENERAL_ERROR = 0x08000000
    CANNOT_STORE = 0x08000020
    CANNOT_STORE_DEVICE_STATE = 0x08000022
    NO_DATA_AVAILABLE = 0x08000024


class SdoResponse(NamedTuple):
    kind: str                 # "upload", "download", "abort", "segment" (other)
    index: int
    subindex: int
    data: bytes               # expedited upload payload (b"" otherwise)
    abort_code: int           # 0 unless kind == "abort"


_SDO_HEAD = struct.Struct("<BHB")
_SDO_ABORT = struct.Struct("<BHBL")


def sdo_upload_request(node_id: int, index: int, subindex: int) -> can.Message:
    return frame(cob_sdo_rx(node_id), _SDO_HEAD.pack(0x40, index, subindex) + b"\0\0\0\0")


def sdo_download_request(node_id: int, index: int, subindex: int, data: bytes) -> can.Message:
    """Expedited download of 1..4 bytes (size indicated)."""
    n = len(data)
    if not 1 <= n <= 4:
        raise ValueError(f"expedited SDO carries 1..4 bytes, got {n}")
    command = 0x23 | ((4 - n) << 2)
    return frame(cob_sdo_rx(node_id),
                 _SDO_HEAD.pack(command, index, subindex) + bytes(data) + bytes(4 - n))


def sdo_abort_frame(cob_id: int, index: int, subindex: int, code: int) -> can.Message:
    return frame(cob_id, _SDO_ABORT.pack(0x80, index, subindex, code))


def decode_sdo_response(msg: can.Message) -> SdoResponse:
    data = bytes(msg.data)
    if len(data) != 8:
        raise FrameError(f"SDO frame must have 8 data bytes, got {len(data)}")
    command, index, subindex = _SDO_HEAD.unpack_from(data)
    scs = command & 0xE0
    if scs == 0x80:
        return SdoResponse("abort", index, subindex, b"", struct.unpack_from("<L", data, 4)[0])
    if scs == 0x60:
        return SdoResponse("download", index, subindex, b"", 0)
    if scs == 0x40:
        if command & 0x02:   # expedited
            size = 4 - ((command >> 2) & 3) if command & 0x01 else 4
            return SdoResponse("upload", index, subindex, data[4:4 + size], 0)
        return SdoResponse("upload", index, subindex, b"", 0)   # segmented initiate
    return SdoResponse("segment", index, subindex, b"", 0)
