"""PDO mapping and codecs, shared by the drive and the master.

A mapping is a tuple of ``MappingEntry(index, subindex, bit_length, signed)``
(byte-aligned objects of 8, 16 or 32 bits).  ``PdoCodec(entries)`` compiles it
once into a ``struct.Struct`` so that packing/unpacking per cycle is one call:

    codec = PdoCodec(DEFAULT_TPDO1)
    data = codec.pack((statusword, torque_permille, position_counts))
    statusword, torque_permille, position_counts = codec.unpack(data)

``codec.size`` is the PDO length in bytes; ``unpack`` raises ``FrameError``
(from protocol.cia301) when the data length differs from the mapping.

Mapping parameter values (0x1600/0x1A00 sub 1..8): ``encode_mapping_entry``
/ ``decode_mapping_entry`` convert between ``MappingEntry`` and the UNSIGNED32
``0xIIIISSLL``.  ``OBJECT_SIGNED`` tells the signedness of the CiA 402 objects
used (other objects are looked up in the object dictionary by the caller).

Defaults (the predefined mapping of the emulated drive, one RPDO and one
TPDO per drive per cycle):

- ``DEFAULT_RPDO1``: controlword 0x6040 (u16) + target torque 0x6071 (i16), 4 bytes
- ``DEFAULT_TPDO1``: statusword 0x6041 (u16) + torque actual 0x6077 (i16) +
  position actual 0x6064 (i32), 8 bytes

Convenience for the master: ``rpdo1_frame(node_id, controlword,
target_torque_permille)`` and ``decode_tpdo1(data) -> Tpdo1``.
"""
from __future__ import annotations

import struct
from typing import Iterable, NamedTuple, Sequence

import can

from redundant_hil.protocol.cia301 import FrameError, cob_rpdo, frame

PDO_MAX_BITS = 64
PDO_NOT_VALID = 1 << 31          # COB-ID bit 31: PDO does not exist / disabled
PDO_RTR_NOT_ALLOWED = 1 << 30


class MappingEntry(NamedTuple):
    index: int
    subindex: int
    bit_length: int
    signed: bool = False


_FORMATS = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h",
            (32, False): "L", (32, True): "l"}

# Signedness of the objects this project maps.
OBJECT_SIGNED = {
    0x6040: False, 0x6041: False, 0x6060: True, 0x6061: True, 0x603F: False,
    0x6064: True, 0x606C: True, 0x6071: True, 0x6072: False, 0x6077: True,
    0x60E0: False, 0x60E1: False,
}


def encode_mapping_entry(entry: MappingEntry) -> int:
    return (entry.index << 16) | (entry.subindex << 8) | entry.bit_length


def decode_mapping_entry(value: int, signed: bool = False) -> MappingEntry:
    return MappingEntry((value >> 16) & 0xFFFF, (value >> 8) & 0xFF, value & 0xFF, signed)


def struct_format(entries: Iterable[MappingEntry]) -> str:
    fmt = "<"
    for e in entries:
        try:
            fmt += _FORMATS[(e.bit_length, bool(e.signed))]
        except KeyError:
            raise ValueError(f"unsupported mapped length {e.bit_length} bits for "
                             f"0x{e.index:04X}:{e.subindex:02X} (8, 16 or 32)") from None
    return fmt


class PdoCodec:
    """Precompiled pack/unpack for one PDO mapping."""

    __slots__ = ("entries", "size", "_struct", "pack_fields")

    def __init__(self, entries: Sequence[MappingEntry]):
        self.entries = tuple(entries)
        bits = sum(e.bit_length for e in self.entries)
        if bits > PDO_MAX_BITS:
            raise ValueError(f"PDO mapping of {bits} bits exceeds {PDO_MAX_BITS}")
        self._struct = struct.Struct(struct_format(self.entries))
        self.size = self._struct.size
        self.pack_fields = self._struct.pack  # pack_fields(*values): pack() without the tuple

    def pack(self, values: Sequence[int]) -> bytes:
        return self._struct.pack(*values)

    def unpack(self, data: bytes) -> tuple:
        if len(data) != self.size:
            raise FrameError(f"PDO length {len(data)} bytes, mapping needs {self.size}")
        return self._struct.unpack(data)


DEFAULT_RPDO1 = (MappingEntry(0x6040, 0, 16, False), MappingEntry(0x6071, 0, 16, True))
DEFAULT_TPDO1 = (MappingEntry(0x6041, 0, 16, False), MappingEntry(0x6077, 0, 16, True),
                 MappingEntry(0x6064, 0, 32, True))

_RPDO1 = PdoCodec(DEFAULT_RPDO1)
_TPDO1 = PdoCodec(DEFAULT_TPDO1)


class Tpdo1(NamedTuple):
    statusword: int
    torque_actual_permille: int
    position_actual_counts: int


def rpdo1_frame(node_id: int, controlword: int, target_torque_permille: int) -> can.Message:
    """RPDO1 with the default mapping (controlword, target torque)."""
    return frame(cob_rpdo(1, node_id), _RPDO1.pack((controlword, target_torque_permille)))


def decode_tpdo1(data: bytes) -> Tpdo1:
    """TPDO1 with the default mapping; raises FrameError on a wrong length."""
    return Tpdo1(*_TPDO1.unpack(bytes(data)))
