"""CANopen master for the supervisor: boot, configuration over SDO, cyclic PDO I/O.

Talks only CAN frames through a python-can bus (virtual, socketcand, socketcan,
slcan, a real adapter): it never imports drive/ or plant/.

Cyclic exchange per period (CiA 402 cyclic synchronous torque):
``send_sync()`` -> drives answer with TPDO1 (statusword, torque actual,
position actual) sampled at the SYNC -> ``collect()`` reads them ->
the control law runs -> ``send_targets()`` writes RPDO1 (controlword, target
torque) before the next SYNC, where the drives apply them.

Waiting loops take a ``pump`` callable: in lockstep it runs the in-process rig
until it is idle; against real drives or another process it is a no-op. Every wait
has a wall-clock bound, all of them in ``WaitBounds``; a send or receive that the bus
refuses is a ``BusError`` naming the frame, never a raw socket exception.
"""
from __future__ import annotations

import struct
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Sequence

import can

from redundant_hil.protocol import cia301, cia402, pdo, units

from . import boot as production_boot
from .boot import DriveExpectation
from .stops import BusError, LinkLost, one_line
from .waits import WaitBounds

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
    counts_per_rev: float = 1.0  # encoder increments per motor revolution (0x608F)
    identity: tuple[int, int, int] | None = None  # 0x1018:1..3 as read at boot
    booted: bool = False
    last_tpdo: pdo.Tpdo1 | None = None
    tpdo_cycle: int = -1  # cycle in which the last TPDO arrived
    tpdos_received: int = 0  # all TPDOs so far, late ones included (the drive is alive)
    heartbeat_time_s: float | None = None
    nmt_state: int | None = None
    emcy: list[cia301.Emcy] = field(default_factory=list)
    bad_frames: int = 0
    life_cycle: int = -1  # cycle of the last frame other than a TPDO (SDO answer, heartbeat, EMCY)
    probes: list[int] = field(default_factory=list)  # cycles of the liveness probes sent since its last TPDO
    probe_answers_due: int = 0  # probes sent and not answered yet (their answers are taken quietly)


# 0x6007 abort connection option code: what a drive does when it loses the master (heartbeat
# consumer timeout, NMT stop while enabled): 3 = quick stop (ramp to zero torque by 0x605A,
# then SWITCH ON DISABLED): a geared axis is braked by its own drive, not let go (2, disable
# voltage) and not latched in FAULT (1), so the machine can be restarted without a fault reset.
ABORT_CONNECTION_QUICK_STOP = 3
# The object a liveness probe reads: the error register, mandatory in every CANopen device.
PROBE_INDEX = 0x1001


@dataclass(frozen=True)
class MasterConfig:
    node_ids: tuple[int, ...]
    master_node_id: int = 0x7F
    period_s: float = 1e-3
    heartbeat_producer_ms: int = 10  # drives' 0x1017
    heartbeat_consumer_ms: int = 50  # drives watch the master's heartbeat (0x1016)
    master_heartbeat_ms: int = 10
    abort_connection_option: int = ABORT_CONNECTION_QUICK_STOP  # written to 0x6007 at boot, read back
    # The drives live in wall-clock time (real time): the master's heartbeat is produced on the
    # wall clock, not on SYNC time, and a lost link needs waits.link_lost_s of silence too.
    realtime: bool = False
    waits: WaitBounds = WaitBounds()
    # What each node is expected to be (identity, polarity, units); absent: read, not checked.
    expectations: dict[int, DriveExpectation] = field(default_factory=dict)


class CanopenMaster:
    def __init__(self, bus: can.BusABC, config: MasterConfig, pump: Pump = _no_pump, clock: Callable[[], float] = time.monotonic):
        self.bus = bus
        self.config = config
        self.pump = pump
        self.clock = clock  # wall clock for SDO/boot timeouts
        self.links = {nid: DriveLink(nid) for nid in config.node_ids}
        self.cycle = 0
        self.sim_time_s = 0.0
        self._last_master_hb_s = -1e9  # on the clock of send_heartbeat_when_due
        self.on_emcy: Callable[[cia301.Emcy, int], None] | None = None
        self.unexpected_frames = 0
        self._tpdo_cob = {cia301.cob_tpdo(1, nid): nid for nid in config.node_ids}
        self._emcy_cob = {cia301.cob_emcy(nid): nid for nid in config.node_ids}
        self._hb_cob = {cia301.cob_heartbeat(nid): nid for nid in config.node_ids}
        self._heard_cobs = set(self._tpdo_cob) | set(self._emcy_cob) | set(self._hb_cob)
        self.last_heard_s = -float("inf")  # clock of the last TPDO, EMCY or heartbeat of a node
        self.booted_once = False  # the drives have been heard from and configured
        self.boot_notes: list[str] = []  # what the boot found and repaired (a fault reset)
        self.on_boot_note: Callable[[str], None] | None = None
        # Torque windows written in the cycle without waiting (queue_torque_window): per node
        # the writes not sent yet and the one awaiting its answer (index, clock when sent).
        self._sdo_tx_cob = {cia301.cob_sdo_tx(nid): nid for nid in config.node_ids}
        self._window_writes: dict[int, deque] = {}
        self._window_frames: dict[tuple[int, float, float], tuple] = {}  # prepare_torque_window
        self._window_pending: dict[int, tuple[int, float]] = {}
        self._window_permille: dict[int, dict[int, int]] = {}  # per node, each limit as last written (0x60E0, 0x60E1)
        self._window_error: Exception | None = None
        self._probe_frames = {nid: cia301.sdo_upload_request(nid, PROBE_INDEX, 0) for nid in config.node_ids}

    # -- frame dispatch --------------------------------------------------------
    def _dispatch(self, msg: can.Message) -> None:
        cob = msg.arbitration_id
        if cob in self._heard_cobs:
            self.last_heard_s = self.clock()
        nid = self._tpdo_cob.get(cob)
        if nid is not None:
            link = self.links[nid]
            try:
                link.last_tpdo = pdo.decode_tpdo1(msg.data)
                link.tpdo_cycle = self.cycle
                link.tpdos_received += 1
                if link.probes:
                    link.probes.clear()
            except cia301.FrameError:
                link.bad_frames += 1
            return
        nid = self._emcy_cob.get(cob)
        if nid is not None:
            self.links[nid].life_cycle = self.cycle
            try:
                emcy = cia301.decode_emcy(msg)
            except cia301.FrameError:
                self.links[nid].bad_frames += 1
                return
            self.links[nid].emcy.append(emcy)
            if self.on_emcy is not None:
                self.on_emcy(emcy, self.cycle)
            return
        nid = self._sdo_tx_cob.get(cob)
        if nid is not None:
            link = self.links[nid]
            link.life_cycle = self.cycle
            if nid in self._window_pending:
                self._window_answer(nid, msg)
                return
            if link.probe_answers_due:  # a probe's answer (or abort): the drive is powered, nothing else to take
                link.probe_answers_due -= 1
                return
        nid = self._hb_cob.get(cob)
        if nid is not None and len(msg.data) == 1:
            link = self.links[nid]
            link.life_cycle = self.cycle
            link.nmt_state = msg.data[0]
            link.heartbeat_time_s = self.sim_time_s
            if msg.data[0] == 0:
                link.booted = True
            return
        self.unexpected_frames += 1

    def send(self, msg: can.Message) -> None:
        """Hand one frame to the bus; a refusal is a ``BusError`` naming the frame."""
        try:
            self.bus.send(msg, self.config.waits.send_s)
        except (can.CanError, OSError, ValueError) as exc:  # python-can, sockets, a closed bus
            raise BusError(f"sending 0x{msg.arbitration_id:03X} [{msg.data.hex(' ')}] failed: {one_line(exc)}") from None

    def recv(self, timeout_s: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout_s)
        except (can.CanError, OSError, ValueError) as exc:
            raise BusError(f"receiving failed: {one_line(exc)}") from None

    def drain(self) -> None:
        """Process every frame already received (non-blocking)."""
        while True:
            msg = self.recv(0.0)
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
            msg = self.recv(wait_s)
            while msg is not None:
                if intercept is None or not intercept(msg):
                    self._dispatch(msg)
                msg = self.recv(0.0)
            if predicate():
                return True
            if self.clock() > deadline:
                return False
            wait_s = 0.0 if spin else 0.0005  # nothing pending: block briefly unless told to spin

    # -- SDO (expedited client) ------------------------------------------------
    def _sdo(self, node_id: int, request: can.Message, index: int, subindex: int) -> cia301.SdoResponse:
        self.finish_torque_windows(node_id)  # one SDO transfer at a time per node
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

        self.send(request)
        wait_s = self.config.waits.sdo_s
        if not self._wait_for(lambda: bool(box), wait_s, intercept):
            what = f"node {node_id}: no SDO answer for 0x{index:04X}:{subindex} within {wait_s:g} s"
            if self.booted_once and self.clock() - self.last_heard_s > wait_s:
                # Not one frame from any node meanwhile (their heartbeats stopped too): the link is gone.
                raise LinkLost(f"no frame from any drive for {self.clock() - self.last_heard_s:.2f} s ({what})")
            raise BootError(what)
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
    def boot(self, torque_windows: dict[int, tuple[float, float]], max_torque_nm: dict[int, float],
             counts_per_rev: dict[int, float] | None = None) -> None:
        """The production boot (``supervisor.boot``): reset communication per node, await the
        boot-ups, check and configure every drive, start, enable.

        ``torque_windows[node] = (negative_limit_nm, positive_limit_nm)`` as magnitudes:
        a unidirectional drive pushing + gets (0, max), one pushing - gets (max, 0).
        ``counts_per_rev``: the encoder resolution of a drive without 0x608F.
        """
        self.pump()
        self.drain()  # boot-ups from before the reset must not count
        for link in self.links.values():
            link.booted = False
        self.nmt(cia301.NmtCommand.RESET_COMMUNICATION)
        wait_s = self.config.waits.boot_s
        if not self._wait_for(lambda: all(l.booted for l in self.links.values()), wait_s):
            missing = [nid for nid, l in self.links.items() if not l.booted]
            raise BootError(f"no boot-up message from node(s) {missing} within {wait_s:g} s")
        for nid in self.config.node_ids:
            try:
                self._configure(nid, torque_windows[nid], max_torque_nm[nid], (counts_per_rev or {}).get(nid, 1.0))
            except SdoAbortError as exc:
                raise BootError(f"configuring node {nid}: {exc}") from None
        self.nmt(cia301.NmtCommand.START)
        for nid in self.config.node_ids:
            try:
                self.enable(nid)
            except SdoAbortError as exc:
                raise BootError(f"enabling node {nid}: {exc}") from None
        self.booted_once = True

    def note_boot(self, line: str) -> None:
        self.boot_notes.append(line)
        if self.on_boot_note is not None:
            self.on_boot_note(line)

    def nmt(self, command: int, node_ids: Sequence[int] | None = None) -> None:
        """NMT ``command`` addressed to each of ``node_ids`` (default: this master's nodes),
        never to node 0: other devices on a shared bus are not this master's to command."""
        for nid in self.config.node_ids if node_ids is None else node_ids:
            self.send(cia301.nmt_frame(command, nid))

    def expectation(self, nid: int) -> DriveExpectation:
        return self.config.expectations.get(nid, DriveExpectation())

    def _configure(self, nid: int, window_nm: tuple[float, float], max_torque_nm: float, cpr: float) -> None:
        link = self.links[nid]
        expected = self.expectation(nid)
        device_type = self.sdo_read(nid, 0x1000, 0, "<L")
        if device_type & 0xFFFF != 402:
            raise BootError(f"node {nid}: device type 0x1000 is 0x{device_type:08X}, expected low 16 bits 402 (0x0192, a CiA 402 drive)")
        link.identity = production_boot.check_identity(self, nid, expected)
        modes = self.sdo_read(nid, 0x6502, 0, "<L")
        if not modes & cia402.supported_mode_bit(cia402.OperationMode.CYCLIC_SYNCHRONOUS_TORQUE):
            raise BootError(f"node {nid}: 0x6502 = 0x{modes:08X} does not list cyclic synchronous torque")
        link.rated_torque_nm, link.counts_per_rev = production_boot.read_units(self, nid, expected, cpr)
        production_boot.set_polarity(self, nid, expected.polarity)
        self.configure_pdos(nid)
        self.sdo_write(nid, 0x1017, 0, "<H", self.config.heartbeat_producer_ms)
        self.sdo_write(nid, 0x1016, 1, "<L", (self.config.master_node_id << 16) | self.config.heartbeat_consumer_ms)
        option = self.config.abort_connection_option
        self.sdo_write(nid, 0x6007, 0, "<h", option)
        read_back = self.sdo_read(nid, 0x6007, 0, "<h")
        if read_back != option:
            raise BootError(f"node {nid}: 0x6007 (abort connection option) reads {read_back} after writing {option}")
        self.sdo_write(nid, 0x6072, 0, "<H", units.torque_limit_nm_to_permille(max_torque_nm, link.rated_torque_nm))
        self.set_torque_window(nid, *window_nm)
        self.sdo_write(nid, 0x6060, 0, "<b", int(cia402.OperationMode.CYCLIC_SYNCHRONOUS_TORQUE))

    def configure_pdos(self, nid: int) -> None:
        """RPDO1 = controlword + target torque, TPDO1 = statusword + torque actual +
        position actual, both synchronous (transmission type 1), read back."""
        production_boot.configure_pdo(self, nid, 0x1400, 0x1600, pdo.DEFAULT_RPDO1, cia301.cob_rpdo(1, nid))
        production_boot.configure_pdo(self, nid, 0x1800, 0x1A00, pdo.DEFAULT_TPDO1, cia301.cob_tpdo(1, nid))

    def set_torque_window(self, nid: int, negative_nm: float, positive_nm: float) -> None:
        rated = self.links[nid].rated_torque_nm
        for index, value in ((0x60E0, units.torque_limit_nm_to_permille(positive_nm, rated)),
                             (0x60E1, units.torque_limit_nm_to_permille(negative_nm, rated))):
            self.sdo_write(nid, index, 0, "<H", value)
            self._window_permille.setdefault(nid, {})[index] = value

    # -- torque windows in the cycle ---------------------------------------------
    def queue_torque_window(self, nid: int, negative_nm: float, positive_nm: float) -> None:
        """Line ``nid``'s torque window (0x60E0, 0x60E1) without waiting in the cycle: the
        first write is sent now, the second on the first one's answer (one SDO transfer at a
        time per node; in lockstep the window holds two cycles later). The limit that opens
        goes first, so until both are confirmed the drive accepts the old setpoint sign and the
        new one, never neither. A newer window replaces the writes not sent yet. An abort, or
        no answer within ``waits.sdo_s``, is raised by the next ``send_sync``."""
        self.queue_window_frames(nid, self._window_frames.get((nid, negative_nm, positive_nm))
                                 or self.prepare_torque_window(nid, negative_nm, positive_nm))

    def queue_window_frames(self, nid: int, frames: tuple) -> None:
        """``queue_torque_window`` with the window's frames made already (``prepare_torque_window``)."""
        # A limit already at its value (as last written) is not written again.
        held = self._window_permille.setdefault(nid, {})
        writes: deque = deque()
        for index, value, request in frames:
            if held.get(index) != value:
                writes.append((index, request))
            held[index] = value
        if not writes:
            self._window_writes.pop(nid, None)
            return
        self._window_writes[nid] = writes
        if nid not in self._window_pending:  # else sent on the answer to the write in progress
            self._send_window_write(nid)

    def prepare_torque_window(self, nid: int, negative_nm: float, positive_nm: float) -> tuple:
        """The SDO requests of a torque window, in the order ``queue_torque_window`` sends
        them, made once (after the boot has read the drive's rated torque): a reaction that
        sends it then only hands frames to the bus."""
        rated = self.links[nid].rated_torque_nm
        writes = sorted([(0x60E0, units.torque_limit_nm_to_permille(positive_nm, rated)),
                         (0x60E1, units.torque_limit_nm_to_permille(negative_nm, rated))], key=lambda w: -w[1])
        frames = tuple((index, value, cia301.sdo_download_request(nid, index, 0, struct.pack("<H", value))) for index, value in writes)
        self._window_frames[(nid, negative_nm, positive_nm)] = frames
        return frames

    def window_confirmed(self, nid: int) -> bool:
        """Every write of the last window queued for ``nid`` answered (or none queued): the
        drive holds that window now. Before, it holds the old one or one that accepts both
        the old and the new setpoint sign (the opening limit goes first)."""
        return nid not in self._window_pending and nid not in self._window_writes

    def torque_windows_pending(self) -> bool:
        """True while a queued torque window is not confirmed by its drive."""
        return bool(self._window_pending or self._window_writes)

    def finish_torque_windows(self, nid: int | None = None) -> None:
        """Wait (pumping) until the queued torque windows of ``nid`` (default all) are confirmed."""
        def done() -> bool:
            return not self.torque_windows_pending() if nid is None else nid not in self._window_pending and nid not in self._window_writes

        if not done():
            self._wait_for(lambda: done() or self._window_error is not None, self.config.waits.sdo_s)
            self._check_torque_windows(force=not done())

    def _send_window_write(self, nid: int) -> None:
        queue = self._window_writes.get(nid)
        if not queue:
            self._window_writes.pop(nid, None)
            return
        index, request = queue.popleft()
        if not queue:
            del self._window_writes[nid]
        self._window_pending[nid] = (index, self.clock())
        self.send(request)

    def _window_answer(self, nid: int, msg: can.Message) -> None:
        index = self._window_pending[nid][0]
        try:
            resp = cia301.decode_sdo_response(msg)
        except cia301.FrameError:
            return
        if resp.index != index or resp.subindex != 0:
            return
        del self._window_pending[nid]
        if resp.kind == "abort":
            self._window_error = self._window_error or SdoAbortError(nid, index, 0, resp.abort_code)
            self._window_writes.pop(nid, None)
            return
        self._send_window_write(nid)

    def _check_torque_windows(self, force: bool = False) -> None:
        """Raise what a queued torque window met: an abort, or no answer in time (``force``:
        the caller waited its whole bound)."""
        if self._window_error is not None:
            error, self._window_error = self._window_error, None
            raise error
        wait_s = self.config.waits.sdo_s
        for nid, (index, sent_s) in self._window_pending.items():
            if force or self.clock() - sent_s > wait_s:
                what = f"node {nid}: no SDO answer for 0x{index:04X}:0 within {wait_s:g} s"
                if self.clock() - self.last_heard_s > wait_s:
                    raise LinkLost(f"no frame from any drive for {self.clock() - self.last_heard_s:.2f} s ({what})")
                raise BootError(what)

    # -- liveness probes -------------------------------------------------------
    def probe(self, nid: int) -> None:
        """Ask a drive whose TPDO is missing for its error register (SDO upload of 0x1001, which
        every CANopen device has), at most once per cycle and never across a transfer in
        progress: any answer, heartbeat or EMCY after it shows the drive powered."""
        link = self.links[nid]
        if nid in self._window_pending or (link.probes and link.probes[-1] == self.cycle):
            return
        link.probes.append(self.cycle)
        link.probe_answers_due += 1
        self.send(self._probe_frames[nid])

    def unanswered_probes(self, nid: int, answer_cycles: int) -> int:
        """Probes of ``nid`` sent at least ``answer_cycles`` cycles ago with no frame of the
        drive but TPDOs since (a powered drive answers within ``answer_cycles``)."""
        link = self.links[nid]
        return sum(1 for c in link.probes if c <= self.cycle - answer_cycles and link.life_cycle <= c)

    def enable(self, nid: int) -> None:
        """Walk the CiA 402 state machine to OPERATION ENABLED over SDO (``supervisor.boot``)."""
        production_boot.enable(self, nid)

    # -- cyclic ----------------------------------------------------------------
    def send_sync(self) -> None:
        if self._window_pending or self._window_error is not None:
            self._check_torque_windows()
        self.cycle += 1
        self.sim_time_s += self.config.period_s
        self.send(cia301.sync_frame())
        self.send_heartbeat_when_due()

    def send_heartbeat_when_due(self) -> None:
        """The master's heartbeat every ``master_heartbeat_ms``, on the clock its drives live in."""
        now_s = self.clock() if self.config.realtime else self.sim_time_s
        if (now_s - self._last_master_hb_s) * 1000.0 >= self.config.master_heartbeat_ms - 1e-9:
            self._last_master_hb_s = now_s
            self.send(cia301.heartbeat_frame(self.config.master_node_id, cia301.NmtState.OPERATIONAL))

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
            self.send(pdo.rpdo1_frame(nid, controlword, permille))

    # -- the controlled stop ---------------------------------------------------
    def controlled_stop(self) -> tuple[list[str], list[str]]:
        """Best effort, while the bus works: every node quick-stopped (RPDO1 quick stop, zero
        torque, made effective by one more SYNC), then NMT stop addressed to each node. Each
        frame is tried even when an earlier one failed. Returns (what was sent, what not)."""
        sent: list[str] = []
        failed: list[tuple[str, str]] = []

        def attempt(what: str, msg: can.Message) -> None:
            try:
                self.send(msg)
                sent.append(what)
            except BusError as exc:
                failed.append((what, str(exc).rsplit(" failed: ", 1)[-1]))

        nodes = list(self.config.node_ids)
        for nid in nodes:
            attempt(f"quick stop node {nid}", pdo.rpdo1_frame(nid, cia402.CMD_QUICK_STOP, 0))
        attempt("SYNC", cia301.sync_frame())
        self.cycle += 1
        for nid in nodes:
            attempt(f"NMT stop node {nid}", cia301.nmt_frame(cia301.NmtCommand.STOP, nid))
        if failed and not sent:  # the bus is gone: one reason for all
            why = failed[0][1]
            return [], [f"{'; '.join(_summarise([what for what, _ in failed]))} ({why})"]
        return _summarise(sent), [f"{what} ({why})" for what, why in failed]



def _summarise(sent: list[str]) -> list[str]:
    """'quick stop node 1', 'quick stop node 2' -> 'quick stop nodes 1, 2' (one entry per kind)."""
    kinds: dict[str, list[str]] = {}
    for what in sent:
        kind, sep, nid = what.rpartition(" node ")
        kinds.setdefault(kind if sep else what, []).extend([nid] if sep else [])
    return [f"{k} node{'s' if len(v) > 1 else ''} {', '.join(v)}" if v else k for k, v in kinds.items()]
