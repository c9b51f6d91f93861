"""Emulated CANopen CiA 402 servo drives (cyclic synchronous torque).

Depends only on ``protocol``.  Public API:

- ``DriveConfig`` (frozen dataclass, units in names) — see drive/config.py.
- ``EmulatedDrive(config, send)`` with
  ``on_message(msg, now_s)``, ``tick(now_s)``, ``advance(dt_s) -> torque_nm``,
  ``advance_period(dt_s, n_substeps) -> ndarray`` (``advance_period_into(out, dt_s)``
  writes it into an array), ``set_encoder(counts)``,
  ``inject_fault(kind, at_s=None, **params)``, ``clear_fault(kind)``,
  ``start(now_s=0.0)``, ``read_object(index, sub)``, ``write_object(index, sub, value)``,
  properties ``state`` (``State402``), ``nmt_state`` (``NmtState``),
  ``statusword``, ``torque_nm``, ``command_torque_nm``, ``active_faults``,
  attributes ``counters`` (``DriveCounters``), ``emcy_log``.
- ``FAULT_KINDS``: power_loss, internal(code), torque_loss, torque_stuck,
  encoder_frozen, tpdo_loss(probability, seed), tpdo_delay(delay_syncs),
  babbling(cob_id, frames_per_cycle).
- ``serve(bus, drives, ...)``, ``ServeThread``, ``bus_sender(bus)`` — real-time
  serving on a python-can bus (drive/serve.py).
"""
from redundant_hil.protocol.cia301 import NmtState
from redundant_hil.protocol.cia402 import State402

from redundant_hil.drive.config import DriveConfig
from redundant_hil.drive.emulated import FAULT_KINDS, INTERNAL_FAULT_CODES, DriveCounters, EmulatedDrive
from redundant_hil.drive.serve import ServeThread, bus_sender, serve

__all__ = ["DriveConfig", "EmulatedDrive", "DriveCounters", "FAULT_KINDS",
           "INTERNAL_FAULT_CODES", "State402", "NmtState", "serve", "ServeThread",
           "bus_sender"]
