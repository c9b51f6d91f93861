"""DBC database of the CANopen traffic, built from the PDO mapping (cantools).

- ``build_database(node_ids, od=None, rpdo_numbers=None, tpdo_numbers=None,
  master_node_id=0x7F, units=None) -> cantools.database.can.Database``: for each node
  the enabled RPDOs and TPDOs of the object dictionary (default: the project's EDS with
  its default mapping, the one the supervisor writes at boot) become messages
  ``RPDO<k>_node<n>`` / ``TPDO<k>_node<n>``; the mapped objects become signals in
  physical units (``DriveUnits`` per node: torques in N m from the rated torque 0x6076 --
  per mille on the wire --, position in rad and velocity in rad/s of the motor from the
  encoder increments per revolution 0x608F; default: the EDS's 0x6076 and 0x608F). The
  controlword and the statusword are split into their CiA 402 bits (``CW_*``, ``SW_*``).
  Also NMT (0x000), SYNC (0x080), and per node EMCY (0x080+n), heartbeat / NMT error
  control (0x700+n) and both SDO channels (request 0x600+n, response 0x580+n), with value
  tables for NMT commands and states and SDO command specifiers, and the master's own
  heartbeat (``master_node_id``; None leaves it out).
- ``dbc_string(node_ids, ...) -> str`` and ``write_dbc(path, node_ids, ...)``.

The DBC text is produced by cantools (``Database.as_dbc_string``). The values are the
drive's own sense (0x607E polarity not applied), as on the wire.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, Optional

from cantools.database.can import Database, Message, Node, Signal
from cantools.database.conversion import BaseConversion

from redundant_hil.protocol.cia301 import (COB_NMT, COB_SYNC, NMT_STATE_NAMES, NmtCommand, cob_emcy,
                                           cob_heartbeat, cob_sdo_rx, cob_sdo_tx)
from redundant_hil.protocol.od import load_object_dictionary, signal_name
from redundant_hil.protocol.pdo import PDO_NOT_VALID
from redundant_hil.protocol.units import PERMILLE_PER_UNIT, rated_torque_mnm_to_nm, rated_torque_nm_to_mnm

MASTER = "Master"
MASTER_NODE_ID = 0x7F  # supervisor.master.MasterConfig.master_node_id
_SIGNED_TYPES = (0x2, 0x3, 0x4, 0x15)
_TORQUE_OBJECTS = (0x6071, 0x6072, 0x6077, 0x60E0, 0x60E1)  # per mille of 0x6076

# CiA 402 bit fields (first bit, length, name): every bit of the word is covered once
CONTROLWORD_BITS = (
    (0, 1, "CW_SwitchOn"), (1, 1, "CW_EnableVoltage"), (2, 1, "CW_QuickStop"), (3, 1, "CW_EnableOperation"),
    (4, 3, "CW_OperationModeSpecific"), (7, 1, "CW_FaultReset"), (8, 1, "CW_Halt"), (9, 1, "CW_OperationModeSpecific9"),
    (10, 1, "CW_Reserved10"), (11, 5, "CW_ManufacturerSpecific"),
)
STATUSWORD_BITS = (
    (0, 1, "SW_ReadyToSwitchOn"), (1, 1, "SW_SwitchedOn"), (2, 1, "SW_OperationEnabled"), (3, 1, "SW_Fault"),
    (4, 1, "SW_VoltageEnabled"), (5, 1, "SW_QuickStop"), (6, 1, "SW_SwitchOnDisabled"), (7, 1, "SW_Warning"),
    (8, 1, "SW_ManufacturerSpecific8"), (9, 1, "SW_Remote"), (10, 1, "SW_TargetReached"), (11, 1, "SW_InternalLimitActive"),
    (12, 2, "SW_OperationModeSpecific"), (14, 2, "SW_ManufacturerSpecific"),
)
_WORD_BITS = {0x6040: CONTROLWORD_BITS, 0x6041: STATUSWORD_BITS}

# SDO command byte (CiA 301): the values the master and the drives use
SDO_COMMANDS = {
    0x40: "upload_request", 0x43: "upload_4_bytes", 0x47: "upload_3_bytes", 0x4B: "upload_2_bytes",
    0x4F: "upload_1_byte", 0x23: "download_4_bytes", 0x27: "download_3_bytes", 0x2B: "download_2_bytes",
    0x2F: "download_1_byte", 0x60: "download_response", 0x80: "abort",
}


@dataclass(frozen=True)
class DriveUnits:
    """What turns a drive's wire units into physical ones: 0x6076 and 0x608F:1."""

    rated_torque_nm: float
    encoder_counts_per_rev: int

    def __post_init__(self):
        if not (self.rated_torque_nm > 0 and math.isfinite(self.rated_torque_nm)):
            raise ValueError(f"rated torque {self.rated_torque_nm!r} N m: expected a finite value > 0")
        if not (isinstance(self.encoder_counts_per_rev, int) and self.encoder_counts_per_rev > 0):
            raise ValueError(f"encoder counts per revolution {self.encoder_counts_per_rev!r}: expected an integer > 0")

    @classmethod
    def of_drive(cls, rated_torque_nm: float, encoder_counts_per_rev: int) -> "DriveUnits":
        """As the drive holds them: 0x6076 on whole mN m."""
        return cls(rated_torque_mnm_to_nm(rated_torque_nm_to_mnm(rated_torque_nm)), int(encoder_counts_per_rev))

    @classmethod
    def of_od(cls, od) -> "DriveUnits":
        return cls(rated_torque_mnm_to_nm(od[0x6076].default), int(od[0x608F][1].default))

    def scale_unit(self, index: int) -> tuple[float, Optional[str]]:
        """(factor from the wire value, physical unit) of an object."""
        if index in _TORQUE_OBJECTS:
            return self.rated_torque_nm / PERMILLE_PER_UNIT, "Nm"
        if index == 0x6064:
            return 2.0 * math.pi / self.encoder_counts_per_rev, "rad"
        if index == 0x606C:
            return 2.0 * math.pi / self.encoder_counts_per_rev, "rad/s"
        return 1.0, None


def _drive_node(node_id: int) -> str:
    return f"Drive{node_id}"


def _signal(name: str, start: int, length: int, signed: bool = False, unit: Optional[str] = None,
            choices: Optional[dict] = None, receivers: Optional[list] = None, scale: float = 1.0) -> Signal:
    conversion = BaseConversion.factory(scale=scale, offset=0, choices=choices, is_float=False)
    return Signal(name=name, start=start, length=length, byte_order="little_endian",
                  is_signed=signed, conversion=conversion, unit=unit, receivers=receivers)


def _object_signals(index: int, subindex: int, var, offset: int, bits: int, units: DriveUnits,
                    receivers: list) -> list[Signal]:
    words = _WORD_BITS.get(index)
    if words is not None and subindex == 0 and bits == 16:
        return [_signal(name, offset + first, length, receivers=receivers) for first, length, name in words]
    scale, unit = units.scale_unit(index)
    return [_signal(signal_name(index, subindex, var.name), offset, bits, var.data_type in _SIGNED_TYPES, unit,
                    receivers=receivers, scale=scale)]


def _pdo_messages(od, node_id: int, is_rx: bool, numbers: Optional[Iterable[int]], units: DriveUnits) -> list[Message]:
    comm_base, map_base = (0x1400, 0x1600) if is_rx else (0x1800, 0x1A00)
    kind = "RPDO" if is_rx else "TPDO"
    receivers = [_drive_node(node_id) if is_rx else MASTER]
    out = []
    for n in range(4):
        if comm_base + n not in od:
            continue
        if numbers is not None and n + 1 not in numbers:
            continue
        cob = od[comm_base + n][1].default
        if numbers is None and cob & PDO_NOT_VALID:
            continue
        mapping = od[map_base + n]
        count = mapping[0].default
        signals, offset = [], 0
        for sub in range(1, count + 1):
            raw = mapping[sub].default
            index, subindex, bits = raw >> 16, (raw >> 8) & 0xFF, raw & 0xFF
            obj = od[index]
            var = obj if not hasattr(obj, "subindices") else obj[subindex]
            signals += _object_signals(index, subindex, var, offset, bits, units, receivers)
            offset += bits
        if not signals:
            continue
        sender = MASTER if is_rx else _drive_node(node_id)
        out.append(Message(frame_id=cob & 0x7FF, name=f"{kind}{n + 1}_node{node_id}",
                           length=(offset + 7) // 8, signals=signals, senders=[sender]))
    return out


def _heartbeat(node_id: int, name: str, sender: str, choices: dict) -> Message:
    return Message(frame_id=cob_heartbeat(node_id), name=name, length=1, senders=[sender],
                   signals=[_signal("NmtState", 0, 7, choices=choices), _signal("Toggle", 7, 1)])


def _sdo(frame_id: int, name: str, sender: str, receiver: str) -> Message:
    return Message(frame_id=frame_id, name=name, length=8, senders=[sender], signals=[
        _signal("SdoCommand", 0, 8, choices=dict(SDO_COMMANDS), receivers=[receiver]),
        _signal("SdoIndex", 8, 16, receivers=[receiver]),
        _signal("SdoSubindex", 24, 8, receivers=[receiver]),
        _signal("SdoData", 32, 32, receivers=[receiver])])


def build_database(node_ids: Iterable[int], od=None, rpdo_numbers: Optional[Iterable[int]] = None,
                   tpdo_numbers: Optional[Iterable[int]] = None,
                   master_node_id: Optional[int] = MASTER_NODE_ID,
                   units: Optional[Mapping[int, DriveUnits]] = None) -> Database:
    node_ids = sorted(set(int(n) for n in node_ids))
    for n in node_ids:
        if not 1 <= n <= 127:
            raise ValueError(f"node id {n} out of range 1..127")
    if master_node_id is not None and (not 1 <= master_node_id <= 127 or master_node_id in node_ids):
        raise ValueError(f"master node id {master_node_id}: must be 1..127 and not a drive's")
    units = dict(units or {})
    if set(units) - set(node_ids):
        raise ValueError(f"units given for nodes {sorted(set(units) - set(node_ids))} that are not in {node_ids}")
    nmt_choices = {int(c): c.name for c in NmtCommand}
    state_choices = {int(s): name.replace("-", "_").replace(" ", "_")
                     for s, name in NMT_STATE_NAMES.items()}
    messages = [
        Message(frame_id=COB_NMT, name="NMT", length=2, senders=[MASTER], signals=[
            _signal("NmtCommand", 0, 8, choices=nmt_choices),
            _signal("NmtNodeId", 8, 8)]),
        Message(frame_id=COB_SYNC, name="SYNC", length=0, senders=[MASTER], signals=[]),
    ]
    for node_id in node_ids:
        node_od = od if od is not None else load_object_dictionary(node_id)
        node_units = units.get(node_id) or DriveUnits.of_od(node_od)
        messages += _pdo_messages(node_od, node_id, True,
                                  None if rpdo_numbers is None else set(rpdo_numbers), node_units)
        messages += _pdo_messages(node_od, node_id, False,
                                  None if tpdo_numbers is None else set(tpdo_numbers), node_units)
        drive = _drive_node(node_id)
        messages.append(Message(frame_id=cob_emcy(node_id), name=f"EMCY_node{node_id}",
                                length=8, senders=[drive], signals=[
                                    _signal("EmcyErrorCode", 0, 16),
                                    _signal("EmcyErrorRegister", 16, 8),
                                    _signal("EmcyManufacturer", 24, 40)]))
        messages.append(_heartbeat(node_id, f"Heartbeat_node{node_id}", drive, state_choices))
        messages.append(_sdo(cob_sdo_rx(node_id), f"SDO_request_node{node_id}", MASTER, drive))
        messages.append(_sdo(cob_sdo_tx(node_id), f"SDO_response_node{node_id}", drive, MASTER))
    if master_node_id is not None:
        messages.append(_heartbeat(master_node_id, "Heartbeat_master", MASTER, state_choices))
    nodes = [Node(MASTER)] + [Node(_drive_node(n)) for n in node_ids]
    return Database(messages=messages, nodes=nodes, version="")


def dbc_string(node_ids: Iterable[int], **kwargs) -> str:
    return build_database(node_ids, **kwargs).as_dbc_string()


def write_dbc(path, node_ids: Iterable[int], **kwargs) -> Path:
    path = Path(path)
    path.write_text(dbc_string(node_ids, **kwargs))
    return path
