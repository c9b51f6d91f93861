"""CANopen master for the supervisor: boot, configuration over SDO, cyclic PDO I/O.

Talks only CAN frames through a python-can bus (virtual, socketcand, socketcan,
slcan, a real adapter): it never imports drive/ or plant/.

Cyclic exchange per period (CiA 402 cyclic synchronous torque):
``send_sync()`` -> drives answer with TPDO1 (statusword, torque actual,
position actual) sampled at the SYNC -> ``collect()`` reads them ->
the control law runs -> ``send_targets()`` writes RPDO1 (controlword, target
torque) before the next SYNC, where the drives apply them.

Waiting loops take a ``pump`` callable: in lockstep it runs the in-process rig
until it is idle; against real drives or another process it is a no-op.
"""
from __future__ import annotations

import struct
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import can

from protocol import cia301, cia402, pdo, units

Pump = Callable[[], None]


def _no_pump() -> None:
    return None


class SdoAbortError(RuntimeError):
    def __init__(self, node_id: int, index: int, subindex: int, code: int):
        name = cia301.SdoAbort(code).name if code in cia301.SdoAbort._value2member_map_ else "unknown"
        super().__init__(f"node {node_id}: SDO 0x{index:04X}:{subindex} aborted with 0x{code:08X} ({name})")
        self.node_id, self.index, self.subindex, self.code = node_id, index, subindex, code


class BootError(RuntimeError):
    """A drive did not boot or could not be configured; names the node and what was missing."""


@dataclass
class DriveLink:
    """What the master knows of one drive, from its frames."""

    node_id: int
    rated_torque_nm: float = 1.0
    counts_per_rev: int = 1
    booted: bool = False
    last_tpdo: pdo.Tpdo1 | None = None
    tpdo_cycle: int = -1  # cycle in which the last TPDO arrived
    tpdos_received: int = 0  # all TPDOs so far, late ones included (the drive is alive)
    heartbeat_time_s: float | None = None
    nmt_state: int | None = None
    emcy: list[cia301.Emcy] = field(default_factory=list)
    bad_frames: int = 0


@dataclass(frozen=True)
class MasterConfig:
    node_ids: tuple[int, ...]
    master_node_id: int = 0x7F
    period_s: float = 1e-3
    heartbeat_producer_ms: int = 10  # drives' 0x1017
    heartbeat_consumer_ms: int = 50  # drives watch the master's heartbeat (0x1016)
    master_heartbeat_ms: int = 10
    boot_timeout_s: float = 2.0
    sdo_timeout_s: float = 0.5


class CanopenMaster:
    def __init__(self, bus: can.BusABC, config: MasterConfig, pump: Pump = _no_pump, clock: Callable[[], float] = time.monotonic):
        self.bus = bus
        self.config = config
        self.pump = pump
        self.clock = clock  # wall clock for SDO/boot timeouts
        self.links = {nid: DriveLink(nid) for nid in config.node_ids}
        self.cycle = 0
        self.sim_time_s = 0.0
        self._last_master_hb_s = -1e9
        self.on_emcy: Callable[[cia301.Emcy, int], None] | None = None
        self.unexpected_frames = 0
        self._tpdo_cob = {cia301.cob_tpdo(1, nid): nid for nid in config.node_ids}
        self._emcy_cob = {cia301.cob_emcy(nid): nid for nid in config.node_ids}
        self._hb_cob = {cia301.cob_heartbeat(nid): nid for nid in config.node_ids}

    # -- frame dispatch --------------------------------------------------------
    def _dispatch(self, msg: can.Message) -> None:
        cob = msg.arbitration_id
        nid = self._tpdo_cob.get(cob)
        if nid is not None:
            link = self.links[nid]
            try:
                link.last_tpdo = pdo.decode_tpdo1(msg.data)
                link.tpdo_cycle = self.cycle
                link.tpdos_received += 1
            except cia301.FrameError:
                link.bad_frames += 1
            return
        nid = self._emcy_cob.get(cob)
        if nid is not None:
            try:
                emcy = cia301.decode_emcy(msg)
            except cia301.FrameError:
                self.links[nid].bad_frames += 1
                return
            self.links[nid].emcy.append(emcy)
            if self.on_emcy is not None:
                self.on_emcy(emcy, self.cycle)
            return
        nid = self._hb_cob.get(cob)
        if nid is not None and len(msg.data) == 1:
            link = self.links[nid]
            link.nmt_state = msg.data[0]
            link.heartbeat_time_s = self.sim_time_s
            if msg.data[0] == 0:
                link.booted = True
            return
        self.unexpected_frames += 1

    def drain(self) -> None:
        """Process every frame already received (non-blocking)."""
        while True:
            msg = self.bus.recv(0.0)
            if msg is None:
                return
            self._dispatch(msg)

    def _wait_for(self, predicate: Callable[[], bool], timeout_s: float, intercept: Callable[[can.Message], bool] | None = None,
                  spin: bool = False) -> bool:
        """Pump and receive until ``predicate()`` holds or the wall-clock timeout passes.
        ``intercept(msg)`` may claim a frame (e.g. an SDO answer) before normal dispatch.
        ``spin``: poll without blocking (a real-time loop that must not sleep)."""
        deadline = self.clock() + timeout_s
        wait_s = 0.0
        while True:
            self.pump()
            msg = self.bus.recv(wait_s)
            while msg is not None:
                if intercept is None or not intercept(msg):
                    self._dispatch(msg)
                msg = self.bus.recv(0.0)
            if predicate():
                return True
            if self.clock() > deadline:
                return False
            wait_s = 0.0 if spin else 0.0005  # nothing pending: block briefly unless told to spin

    # -- SDO (expedited client) ------------------------------------------------
    def _sdo(self, node_id: int, request: can.Message, index: int, subindex: int) -> cia301.SdoResponse:
        cob = cia301.cob_sdo_tx(node_id)
        box: list[cia301.SdoResponse] = []

        def intercept(msg: can.Message) -> bool:
            if msg.arbitration_id != cob:
                return False
            try:
                resp = cia301.decode_sdo_response(msg)
            except cia301.FrameError:
                return True
            if resp.index == index and resp.subindex == subindex:
                box.append(resp)
            return True

        self.bus.send(request)
        if not self._wait_for(lambda: bool(box), self.config.sdo_timeout_s, intercept):
            raise BootError(f"node {node_id}: no SDO answer for 0x{index:04X}:{subindex} within {self.config.sdo_timeout_s} s")
        resp = box[0]
        if resp.kind == "abort":
            raise SdoAbortError(node_id, index, subindex, resp.abort_code)
        return resp

    def sdo_read(self, node_id: int, index: int, subindex: int, fmt: str) -> int:
        resp = self._sdo(node_id, cia301.sdo_upload_request(node_id, index, subindex), index, subindex)
        size = struct.calcsize(fmt)
        if len(resp.data) != size:
            raise BootError(f"node {node_id}: 0x{index:04X}:{subindex} returned {len(resp.data)} bytes, expected {size}")
        return struct.unpack(fmt, resp.data)[0]

    def sdo_write(self, node_id: int, index: int, subindex: int, fmt: str, value: int) -> None:
        self._sdo(node_id, cia301.sdo_download_request(node_id, index, subindex, struct.pack(fmt, value)), index, subindex)

    # -- boot ------------------------------------------------------------------
    def boot(self, torque_windows: dict[int, tuple[float, float]], max_torque_nm: dict[int, float], counts_per_rev: dict[int, int]) -> None:
        """Reset communication, wait for boot-ups, configure every drive, start, enable.

        ``torque_windows[node] = (negative_limit_nm, positive_limit_nm)`` as magnitudes:
        a unidirectional drive pushing + gets (0, max), one pushing - gets (max, 0).
        """
        self.pump()
        self.drain()  # boot-ups from before the reset must not count
        for link in self.links.values():
            link.booted = False
        self.bus.send(cia301.nmt_frame(cia301.NmtCommand.RESET_COMMUNICATION, 0))
        if not self._wait_for(lambda: all(l.booted for l in self.links.values()), self.config.boot_timeout_s):
            missing = [nid for nid, l in self.links.items() if not l.booted]
            raise BootError(f"no boot-up message from node(s) {missing} within {self.config.boot_timeout_s} s")
        for nid in self.config.node_ids:
            try:
                self._configure(nid, torque_windows[nid], max_torque_nm[nid], counts_per_rev[nid])
            except SdoAbortError as exc:
                raise BootError(f"configuring node {nid}: {exc}") from None
        self.bus.send(cia301.nmt_frame(cia301.NmtCommand.START, 0))
        for nid in self.config.node_ids:
            self.enable(nid)

    def _configure(self, nid: int, window_nm: tuple[float, float], max_torque_nm: float, cpr: int) -> None:
        link = self.links[nid]
        link.counts_per_rev = cpr
        device_type = self.sdo_read(nid, 0x1000, 0, "<L")
        if device_type & 0xFFFF != 402:
            raise BootError(f"node {nid}: device type 0x{device_type:08X} is not a CiA 402 drive")
        modes = self.sdo_read(nid, 0x6502, 0, "<L")
        if not modes & cia402.supported_mode_bit(cia402.OperationMode.CYCLIC_SYNCHRONOUS_TORQUE):
            raise BootError(f"node {nid}: 0x6502 = 0x{modes:08X} does not list cyclic synchronous torque")
        link.rated_torque_nm = units.rated_torque_mnm_to_nm(self.sdo_read(nid, 0x6076, 0, "<L"))
        self.configure_pdos(nid)
        self.sdo_write(nid, 0x1017, 0, "<H", self.config.heartbeat_producer_ms)
        self.sdo_write(nid, 0x1016, 1, "<L", (self.config.master_node_id << 16) | self.config.heartbeat_consumer_ms)
        self.sdo_write(nid, 0x6072, 0, "<H", units.torque_limit_nm_to_permille(max_torque_nm, link.rated_torque_nm))
        self.set_torque_window(nid, *window_nm)
        self.sdo_write(nid, 0x6060, 0, "<b", int(cia402.OperationMode.CYCLIC_SYNCHRONOUS_TORQUE))

    def configure_pdos(self, nid: int) -> None:
        """RPDO1 = controlword + target torque, TPDO1 = statusword + torque actual +
        position actual, both synchronous (transmission type 1)."""
        for comm, mapping, entries, cob in (
            (0x1400, 0x1600, pdo.DEFAULT_RPDO1, cia301.cob_rpdo(1, nid)),
            (0x1800, 0x1A00, pdo.DEFAULT_TPDO1, cia301.cob_tpdo(1, nid)),
        ):
            self.sdo_write(nid, comm, 1, "<L", cob | pdo.PDO_NOT_VALID)
            self.sdo_write(nid, mapping, 0, "<B", 0)
            for sub, entry in enumerate(entries, start=1):
                self.sdo_write(nid, mapping, sub, "<L", pdo.encode_mapping_entry(entry))
            self.sdo_write(nid, mapping, 0, "<B", len(entries))
            self.sdo_write(nid, comm, 2, "<B", 1)
            self.sdo_write(nid, comm, 1, "<L", cob)

    def set_torque_window(self, nid: int, negative_nm: float, positive_nm: float) -> None:
        rated = self.links[nid].rated_torque_nm
        self.sdo_write(nid, 0x60E0, 0, "<H", units.torque_limit_nm_to_permille(positive_nm, rated))
        self.sdo_write(nid, 0x60E1, 0, "<H", units.torque_limit_nm_to_permille(negative_nm, rated))

    def enable(self, nid: int) -> None:
        """Walk the CiA 402 state machine to OPERATION ENABLED over SDO."""
        for _ in range(6):
            state = cia402.decode_statusword(self.sdo_read(nid, 0x6041, 0, "<H"))
            if state == cia402.State402.OPERATION_ENABLED:
                return
            cw = cia402.controlword_toward(state, cia402.State402.OPERATION_ENABLED)
            if cw is None:
                break
            self.sdo_write(nid, 0x6040, 0, "<H", cw)
        raise BootError(f"node {nid}: did not reach OPERATION ENABLED (statusword state {state.value})")

    # -- cyclic ----------------------------------------------------------------
    def send_sync(self) -> None:
        self.cycle += 1
        self.sim_time_s += self.config.period_s
        self.bus.send(cia301.sync_frame())
        if (self.sim_time_s - self._last_master_hb_s) * 1000.0 >= self.config.master_heartbeat_ms - 1e-9:
            self._last_master_hb_s = self.sim_time_s
            self.bus.send(cia301.heartbeat_frame(self.config.master_node_id, cia301.NmtState.OPERATIONAL))

    def collect(self) -> None:
        """Pump the rig (lockstep) and take in every frame that arrived for this cycle."""
        self.pump()
        self.drain()

    def wait_for_tpdos(self, node_ids: Sequence[int], timeout_s: float, at_least: int | None = None, spin: bool = False) -> bool:
        """Receive until every node in ``node_ids`` (or ``at_least`` of them) has sent its TPDO
        of the current cycle, or the wall-clock ``timeout_s`` passes (across processes: there
        is no pump). Returns True when they arrived; frames that came before are dispatched too."""
        nodes = tuple(node_ids)
        need = len(nodes) if at_least is None else at_least
        return self._wait_for(lambda: sum(self.links[n].tpdo_cycle == self.cycle for n in nodes) >= need, timeout_s, spin=spin)

    def fresh(self, nid: int) -> bool:
        """True when the drive's TPDO of the current cycle arrived."""
        return self.links[nid].tpdo_cycle == self.cycle

    def send_targets(self, targets: Sequence[tuple[int, int, float]]) -> None:
        """RPDO1 per drive: (node_id, controlword, target torque in N m)."""
        for nid, controlword, torque_nm in targets:
            permille = units.torque_nm_to_permille(torque_nm, self.links[nid].rated_torque_nm)
            self.bus.send(pdo.rpdo1_frame(nid, controlword, permille))
