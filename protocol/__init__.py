"""The wire: CANopen CiA 301 services and the CiA 402 objects of this project.

Depends on nothing of the project (python-can, canopen for the EDS import,
cantools for the DBC export).  Modules:

- ``protocol.cia301`` — identifiers, NMT, SYNC, heartbeat, EMCY, SDO frames.
- ``protocol.cia402`` — controlword/statusword bits, ``State402``,
  ``decode_statusword``, the transition table, modes, error codes.
- ``protocol.pdo`` — ``MappingEntry``, ``PdoCodec``, default mappings,
  ``rpdo1_frame`` / ``decode_tpdo1``.
- ``protocol.units`` — all CiA 402 scaling (per mille torque, counts).
- ``protocol.od`` — the EDS (``EDS_PATH``) and ``load_object_dictionary``.
- ``protocol.dbc`` — DBC database from the PDO mapping (cantools).
- ``protocol.make_eds`` — the source of ``emulated_drive.eds``.
"""
