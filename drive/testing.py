"""A lockstep master stand-in for unit tests and for the rig's own tests.

``DriveHarness(config=None, **config_kwargs)`` owns one ``EmulatedDrive`` and a
simulated clock ``now_s``; every call returns the frames the drive sent in
response (a list of ``can.Message``).  All frames ever sent are in ``sent``.

- ``send(msg)``: pass a frame to the drive at the current time.
- ``nmt(command, node_id=None)``; ``start_operational()``.
- ``sync(period_s=1e-3, substeps=10)``: advance the torque loop by one period
  in ``substeps`` sub-steps (returns torques in ``last_torques_nm``), move the
  clock, tick, then send a SYNC.
- ``rpdo(controlword, target_torque_permille)``: RPDO1 with the default mapping.
- ``cycle(controlword, target_torque_permille, ...)``: RPDO1 then ``sync()``.
- ``enable()``: NMT start and the controlword walk to OPERATION ENABLED.
- ``sdo_read(index, sub) -> SdoResponse`` / ``sdo_write(index, sub, data)``
  expedited, decoded with ``protocol.cia301.decode_sdo_response``.
- ``tpdo1()``: the last TPDO1 decoded (``protocol.pdo.Tpdo1``).
"""
from __future__ import annotations

from typing import Optional

import can

from redundant_hil.protocol import cia301, cia402, pdo

from redundant_hil.drive.config import DriveConfig
from redundant_hil.drive.emulated import EmulatedDrive


class DriveHarness:
    def __init__(self, config: Optional[DriveConfig] = None, **config_kwargs):
        if config is None:
            config_kwargs.setdefault("node_id", 1)
            config = DriveConfig(**config_kwargs)
        self.config = config
        self.node_id = config.node_id
        self.sent: list[can.Message] = []
        self.now_s = 0.0
        self.last_torques_nm = []
        self.drive = EmulatedDrive(config, self.sent.append)
        self.drive.start(0.0)

    def _since(self, n: int) -> list[can.Message]:
        return self.sent[n:]

    def send(self, msg: can.Message) -> list[can.Message]:
        n = len(self.sent)
        self.drive.on_message(msg, self.now_s)
        return self._since(n)

    def nmt(self, command: int, node_id: Optional[int] = None) -> list[can.Message]:
        return self.send(cia301.nmt_frame(command, self.node_id if node_id is None else node_id))

    def start_operational(self) -> list[can.Message]:
        return self.nmt(cia301.NmtCommand.START)

    def advance(self, period_s: float = 1e-3, substeps: int = 10) -> list[float]:
        dt = period_s / substeps
        self.last_torques_nm = [self.drive.advance(dt) for _ in range(substeps)]
        self.now_s += period_s
        return self.last_torques_nm

    def sync(self, period_s: float = 1e-3, substeps: int = 10,
             counter: Optional[int] = None) -> list[can.Message]:
        n = len(self.sent)
        if substeps:
            self.advance(period_s, substeps)
        else:
            self.now_s += period_s
        self.drive.tick(self.now_s)
        self.drive.on_message(cia301.sync_frame(counter), self.now_s)
        return self._since(n)

    def tick(self, dt_s: float) -> list[can.Message]:
        n = len(self.sent)
        self.now_s += dt_s
        self.drive.tick(self.now_s)
        return self._since(n)

    def rpdo(self, controlword: int, target_torque_permille: int = 0) -> list[can.Message]:
        return self.send(pdo.rpdo1_frame(self.node_id, controlword, target_torque_permille))

    def cycle(self, controlword: int, target_torque_permille: int = 0, period_s: float = 1e-3,
              substeps: int = 10) -> list[can.Message]:
        out = self.rpdo(controlword, target_torque_permille)
        return out + self.sync(period_s, substeps)

    def enable(self) -> None:
        self.start_operational()
        for cw in (cia402.CMD_SHUTDOWN, cia402.CMD_SWITCH_ON, cia402.CMD_ENABLE_OPERATION):
            self.cycle(cw, 0)
        if self.drive.state is not cia402.State402.OPERATION_ENABLED:
            raise AssertionError(f"drive did not enable: {self.drive.state}")

    def frames(self, cob_id: int, since: int = 0) -> list[can.Message]:
        return [m for m in self.sent[since:] if m.arbitration_id == cob_id]

    def tpdo1(self) -> pdo.Tpdo1:
        frames = self.frames(cia301.cob_tpdo(1, self.node_id))
        if not frames:
            raise AssertionError("no TPDO1 sent yet")
        return pdo.decode_tpdo1(frames[-1].data)

    def _sdo(self, msg: can.Message) -> cia301.SdoResponse:
        out = [m for m in self.send(msg) if m.arbitration_id == cia301.cob_sdo_tx(self.node_id)]
        if len(out) != 1:
            raise AssertionError(f"expected one SDO response, got {out}")
        return cia301.decode_sdo_response(out[0])

    def sdo_read(self, index: int, subindex: int = 0) -> cia301.SdoResponse:
        return self._sdo(cia301.sdo_upload_request(self.node_id, index, subindex))

    def sdo_write(self, index: int, subindex: int, data: bytes) -> cia301.SdoResponse:
        return self._sdo(cia301.sdo_download_request(self.node_id, index, subindex, data))
