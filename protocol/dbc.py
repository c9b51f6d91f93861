"""DBC database of the CANopen traffic, built from the PDO mapping (cantools).

- ``build_database(node_ids, od=None, rpdo_numbers=None, tpdo_numbers=None)
  -> cantools.database.can.Database``: for each node the enabled RPDOs and
  TPDOs of the object dictionary (default: the project's EDS with its default
  mapping) become messages ``RPDO<k>_node<n>`` / ``TPDO<k>_node<n>`` whose
  signals are the mapped objects (little endian, signedness from the OD,
  units from ``protocol.od.SIGNAL_UNITS``; torques stay in per mille of the
  rated torque as on the wire).  Also NMT, SYNC and per node EMCY, heartbeat,
  with value tables for NMT commands and states, and the master's own
  heartbeat (``master_node_id``, 0x7F by default as the supervisor's master;
  None leaves it out).
- ``dbc_string(node_ids, ...) -> str`` and ``write_dbc(path, node_ids, ...)``.

The DBC text is produced by cantools (``Database.as_dbc_string``).
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Optional

from cantools.database.can import Database, Message, Node, Signal
from cantools.database.conversion import BaseConversion

from redundant_hil.protocol.cia301 import (COB_NMT, COB_SYNC, NMT_STATE_NAMES, NmtCommand, cob_emcy,
                             cob_heartbeat)
from redundant_hil.protocol.od import SIGNAL_UNITS, load_object_dictionary, signal_name
from redundant_hil.protocol.pdo import PDO_NOT_VALID

MASTER = "Master"
_SIGNED_TYPES = (0x2, 0x3, 0x4, 0x15)


def _drive_node(node_id: int) -> str:
    return f"Drive{node_id}"


def _signal(name: str, start: int, length: int, signed: bool = False, unit: Optional[str] = None,
            choices: Optional[dict] = None, receivers: Optional[list] = None) -> Signal:
    conversion = BaseConversion.factory(scale=1, offset=0, choices=choices, is_float=False)
    return Signal(name=name, start=start, length=length, byte_order="little_endian",
                  is_signed=signed, conversion=conversion, unit=unit, receivers=receivers)


def _pdo_messages(od, node_id: int, is_rx: bool, numbers: Optional[Iterable[int]]) -> list[Message]:
    comm_base, map_base = (0x1400, 0x1600) if is_rx else (0x1800, 0x1A00)
    kind = "RPDO" if is_rx else "TPDO"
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
            signals.append(_signal(signal_name(index, subindex, var.name), offset, bits,
                                   var.data_type in _SIGNED_TYPES, SIGNAL_UNITS.get(index),
                                   receivers=[_drive_node(node_id) if is_rx else MASTER]))
            offset += bits
        if not signals:
            continue
        sender = MASTER if is_rx else _drive_node(node_id)
        out.append(Message(frame_id=cob & 0x7FF, name=f"{kind}{n + 1}_node{node_id}",
                           length=(offset + 7) // 8, signals=signals, senders=[sender]))
    return out


MASTER_NODE_ID = 0x7F  # supervisor.master.MasterConfig.master_node_id


def _heartbeat(node_id: int, name: str, sender: str, choices: dict) -> Message:
    return Message(frame_id=cob_heartbeat(node_id), name=name, length=1, senders=[sender],
                   signals=[_signal("NmtState", 0, 7, choices=choices)])


def build_database(node_ids: Iterable[int], od=None, rpdo_numbers: Optional[Iterable[int]] = None,
                   tpdo_numbers: Optional[Iterable[int]] = None,
                   master_node_id: Optional[int] = MASTER_NODE_ID) -> Database:
    node_ids = sorted(set(int(n) for n in node_ids))
    for n in node_ids:
        if not 1 <= n <= 127:
            raise ValueError(f"node id {n} out of range 1..127")
    if master_node_id is not None and (not 1 <= master_node_id <= 127 or master_node_id in node_ids):
        raise ValueError(f"master node id {master_node_id}: must be 1..127 and not a drive's")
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
        messages += _pdo_messages(node_od, node_id, True,
                                  None if rpdo_numbers is None else set(rpdo_numbers))
        messages += _pdo_messages(node_od, node_id, False,
                                  None if tpdo_numbers is None else set(tpdo_numbers))
        drive = _drive_node(node_id)
        messages.append(Message(frame_id=cob_emcy(node_id), name=f"EMCY_node{node_id}",
                                length=8, senders=[drive], signals=[
                                    _signal("EmcyErrorCode", 0, 16),
                                    _signal("EmcyErrorRegister", 16, 8),
                                    _signal("EmcyManufacturer", 24, 40)]))
        messages.append(_heartbeat(node_id, f"Heartbeat_node{node_id}", drive, state_choices))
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
