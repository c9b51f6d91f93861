"""The emulated CiA 402 drive (``EmulatedDrive``): CANopen slave + torque loop.

Synchronous and single-threaded: every received frame goes through
``on_message(msg, now_s)``, timers through ``tick(now_s)``, the physics
through ``advance(dt_s)`` / ``set_encoder(counts)``.  The drive answers only
through the ``send`` callable given at construction.  It starts (boot-up
message, PRE-OPERATIONAL) on the first ``start()``/``on_message()``/``tick()``.

Behaviour worth knowing (see also the package docstring):

- SYNC: (1) velocity is estimated from the encoder positions at the last two
  SYNCs, synchronous TPDOs (type 1..240 every n-th SYNC, type 0 when changed)
  are sampled and sent; (2) the synchronous RPDOs received since the last
  SYNC are applied (controlword, then target torque latched: CST).
- RPDOs with transmission type 254/255 are applied on reception.
- A wrong RPDO length is ignored and signalled with EMCY 0x8210.
- Loss of the master (heartbeat consumer 0x1016 timeout, RPDO timeout of
  ``rpdo_timeout_syncs``, NMT STOPPED or reset communication while
  operational, ``master_lost()`` from a watchdog outside) sends an EMCY
  (0x8130 / 0x8250) and executes 0x6007. The heartbeat consumer runs on the
  time the drive lives in: the ``now_s`` of on_message/tick (SYNC time in
  lockstep), or the ``consumer_clock`` given at construction (the wall clock
  of a drive in real time), checked by ``check_heartbeats()`` between SYNCs.
- Quick stop and fault reaction "ramp" options ramp the torque to zero through
  the torque loop (lag + slew); the automatic transitions 12 (options 1..4)
  and 14 happen in ``advance()`` once |torque| < 1 per mille of rated torque.
  Option 0 disables the power stage at once.
- Faults (``inject_fault``): see ``FAULT_KINDS``.  ``torque_stuck`` freezes
  the loop output while OPERATION ENABLED (0x6077 reports the frozen value);
  leaving OPERATION ENABLED ramps/cuts as usual.  ``tpdo_delay`` delays this
  node's TPDOs by ``delay_syncs`` SYNC periods.  ``babbling`` sends
  ``frames_per_cycle`` frames on ``cob_id`` at every SYNC.  ``internal`` is a
  persistent condition: fault reset is refused until ``clear_fault("internal")``.
  ``power_loss`` silences the node; clearing it powers the drive up again
  (boot-up, parameters back to defaults).  Clearing ``tpdo_delay`` drops the
  TPDOs still held back.
- A rising edge of controlword bit 7 outside FAULT clears warnings and the
  error code / register of non-fatal errors (with an EMCY 0x0000).
"""
from __future__ import annotations

import math
import random
import struct
from collections import deque
from dataclasses import asdict, dataclass
from typing import Callable, Optional

import can
import numpy as np
from canopen.sdo import SdoAbortedError

from redundant_hil.protocol import cia402 as p402
from redundant_hil.protocol import units
from redundant_hil.protocol.cia301 import (COB_NMT, HEARTBEAT_BASE, NmtCommand, NmtState,
                             SdoAbort, bootup_frame, frame, heartbeat_frame)
from redundant_hil.protocol.cia402 import Command402, ErrorCode, State402
from redundant_hil.protocol.make_eds import COUNTER_OBJECTS
from redundant_hil.protocol.od import load_object_dictionary
from redundant_hil.protocol.pdo import PDO_NOT_VALID, MappingEntry, PdoCodec

from redundant_hil.drive.config import DriveConfig
from redundant_hil.drive.sdo_server import SdoServer

S = State402
FAULT_KINDS = ("power_loss", "internal", "torque_loss", "torque_stuck", "encoder_frozen",
               "tpdo_loss", "tpdo_delay", "babbling")
EMCY_LOG_LENGTH = 256      # emcy_log keeps the newest EMCYs sent
EMCY_PENDING_CODES = 8     # distinct error codes waiting for the EMCY inhibit time

INTERNAL_FAULT_CODES = (ErrorCode.CONTINUOUS_OVERCURRENT, ErrorCode.EXCESS_TEMPERATURE_DRIVE,
                        ErrorCode.INCREMENTAL_SENSOR_1)

_POWERED = (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE, S.FAULT_REACTION_ACTIVE)
_HOLDING = {  # commands that keep a state where it is (not counted as rejected)
    S.SWITCH_ON_DISABLED: (Command402.DISABLE_VOLTAGE, Command402.QUICK_STOP),
    S.READY_TO_SWITCH_ON: (Command402.SHUTDOWN,),
    S.SWITCHED_ON: (Command402.SWITCH_ON,),
    S.OPERATION_ENABLED: (Command402.ENABLE_OPERATION,),
    S.QUICK_STOP_ACTIVE: (Command402.QUICK_STOP,),
}
_MODES_ACCEPTED = (0, 10)
_RPDO_COMM, _RPDO_MAP, _TPDO_COMM, _TPDO_MAP = 0x1400, 0x1600, 0x1800, 0x1A00


@dataclass
class DriveCounters:
    """What the drive saw and did; every clamp and every rejected input counts."""
    rx_frames: int = 0                 # every frame passed to on_message (while powered)
    rx_not_for_me: int = 0             # valid frames of other nodes / unused identifiers
    rx_garbage: int = 0                # malformed frames on this node's identifiers
    rx_extended_or_remote: int = 0     # 29-bit, remote, error or FD frames (ignored)
    rx_while_powered_off: int = 0
    nmt_received: int = 0
    nmt_other_node: int = 0
    sync_received: int = 0
    sync_bad_length: int = 0
    rpdo_received: int = 0
    rpdo_bad_length: int = 0
    rpdo_value_rejected: int = 0
    rpdo_ignored_not_operational: int = 0
    rpdo_timeouts: int = 0
    heartbeat_timeouts: int = 0
    sdo_requests: int = 0
    sdo_aborts_sent: int = 0
    sdo_bad_length: int = 0
    emcy_sent: int = 0
    emcy_inhibited: int = 0            # EMCYs merged into one already waiting for the inhibit time
    tpdo_sent: int = 0
    tpdo_dropped: int = 0
    tpdo_delayed: int = 0
    babble_frames_sent: int = 0
    heartbeats_sent: int = 0
    tx_errors: int = 0
    controlword_rejected: int = 0      # command not valid in the current state
    fault_resets: int = 0
    fault_reset_refused: int = 0
    clamp_max_torque: int = 0          # target beyond 0x6072 (per SYNC)
    clamp_positive_limit: int = 0      # target beyond 0x60E0 (per SYNC)
    clamp_negative_limit: int = 0      # target below -0x60E1 (per SYNC)
    clamp_output: int = 0              # loop output outside the window (per sub-step)

    def as_dict(self) -> dict:
        return asdict(self)


class _Pdo:
    """Runtime view of one PDO channel, compiled from its OD parameters."""
    __slots__ = ("number", "is_rx", "cob_id", "valid", "trans_type", "event_timer_ms",
                 "codec", "keys", "getters", "hooks", "pending", "sync_count", "last_data",
                 "next_event_s")

    def __init__(self, number: int, is_rx: bool):
        self.number = number
        self.is_rx = is_rx
        self.cob_id = 0
        self.valid = False
        self.trans_type = 1
        self.event_timer_ms = 0
        self.codec: Optional[PdoCodec] = None
        self.keys: tuple = ()
        self.getters: tuple = ()
        self.hooks: tuple = ()   # RPDO: the write hook of each mapped object, or None
        self.pending: Optional[bytes] = None
        self.sync_count = 0
        self.last_data: Optional[bytes] = None
        self.next_event_s = 0.0


def _abort(code: int) -> SdoAbortedError:
    return SdoAbortedError(int(code))


class EmulatedDrive:
    """One emulated CiA 402 servo drive in cyclic synchronous torque mode."""

    def __init__(self, config: DriveConfig, send: Callable[[can.Message], None],
                 consumer_clock: Optional[Callable[[], float]] = None):
        self.config = config
        self._consumer_clock = consumer_clock
        self.node_id = config.node_id
        self._send = send
        self.object_dictionary = load_object_dictionary(config.node_id)
        self.counters = DriveCounters()
        self.emcy_log: deque[tuple[float, int]] = deque(maxlen=EMCY_LOG_LENGTH)  # (time s, error code), newest last
        self._emcy_inhibit_s = 0.0
        self._emcy_last_s = -math.inf
        self._emcy_pending: dict[int, bytes] = {}   # code -> frame data, held back by the inhibit time 0x1015
        self._sdo_tx_cob = 0x580 + self.node_id
        self._sdo = SdoServer(lambda data: self._tx(frame(self._sdo_tx_cob, data)), self._sdo_read, self._sdo_write,
                              self._sdo_download_size, on_abort=self._count_sdo_abort)
        self._sdo_rx_cob = 0x600 + self.node_id
        self.on_cob_ids_changed: Optional[Callable[[], None]] = None
        self._rated_torque_nm = config.rated_torque_nm
        self._permille_per_nm = 1000.0 / config.rated_torque_nm
        self._faults: dict[str, dict] = {}
        self._scheduled: list[tuple[float, str, dict]] = []
        self._internal_codes: set[int] = set()
        self._started = False
        self._powered_off = False
        self._now_s = 0.0
        self._encoder_counts = 0
        self._rng = random.Random(0)
        self._delayed: list[tuple[int, can.Message]] = []
        self._sync_index = 0
        self._reset_all_state()

    # ================================================================ API
    @property
    def state(self) -> State402:
        return self._state

    @property
    def nmt_state(self) -> NmtState:
        return self._nmt

    @property
    def torque_nm(self) -> float:
        """Torque loop output (what 0x6077 reports), N·m."""
        return self._torque_nm

    @property
    def command_torque_nm(self) -> float:
        """Clamped torque command in effect (after the last SYNC), N·m."""
        return self._command_nm

    @property
    def active_faults(self) -> dict:
        return dict(self._faults)

    def start(self, now_s: float = 0.0) -> None:
        """Power on (idempotent): boot-up message, PRE-OPERATIONAL."""
        if not self._started:
            self._started = True
            self._power_on(now_s)

    def on_message(self, msg: can.Message, now_s: float) -> None:
        """Handle one received frame. Never raises on bad frames."""
        if not self._started:
            self.start(now_s)
        self._now_s = now_s
        if self._scheduled:
            self._time(now_s)
        if self._powered_off:
            self.counters.rx_while_powered_off += 1
            return
        if self._emcy_pending:
            self._release_emcy()
        c = self.counters
        c.rx_frames += 1
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
            c.rx_extended_or_remote += 1
            return
        cob = msg.arbitration_id
        if cob == self._sync_cob:
            self._on_sync(msg, now_s)
            return
        pdo = self._rpdo_by_cob.get(cob)
        if pdo is not None:
            self._on_rpdo(pdo, msg)
            return
        if cob == self._sdo_rx_cob:
            self._on_sdo(msg)
            return
        if cob == COB_NMT:
            self._on_nmt(msg)
            return
        if HEARTBEAT_BASE < cob <= HEARTBEAT_BASE + 127 and (cob - HEARTBEAT_BASE) in self._hb_consumers:
            if len(msg.data) == 1:
                entry = self._hb_consumers[cob - HEARTBEAT_BASE]
                entry[1] = now_s if self._consumer_clock is None else self._consumer_clock()
                entry[2] = True
            else:
                c.rx_garbage += 1
            return
        c.rx_not_for_me += 1

    @property
    def cob_ids_handled(self) -> frozenset:
        """The COB-IDs of the standard data frames on_message() acts on: SYNC, this node's
        RPDOs and SDO request, NMT, the heartbeats it consumes. It changes with the
        communication parameters; ``on_cob_ids_changed`` (if set) is called then."""
        return self._cob_ids_handled

    def on_frame_for_others(self, now_s: float) -> None:
        """What on_message() does with a standard (11-bit, data, classic) frame whose COB-ID
        is not in cob_ids_handled: it counts it, nothing else. For a rig that routes frames
        by COB-ID, so that a drive need not look at every frame meant for another node."""
        if not self._started:
            self.start(now_s)
        self._now_s = now_s
        if self._scheduled:
            self._time(now_s)
        c = self.counters
        if self._powered_off:
            c.rx_while_powered_off += 1
            return
        c.rx_frames += 1
        c.rx_not_for_me += 1

    def _communication_changed(self) -> None:
        handled = {self._sync_cob, self._sdo_rx_cob, COB_NMT, *self._rpdo_by_cob}
        handled.update(HEARTBEAT_BASE + node for node in self._hb_consumers if 0 < node <= 127)
        self._cob_ids_handled = frozenset(handled)
        if self.on_cob_ids_changed is not None:
            self.on_cob_ids_changed()

    def tick(self, now_s: float) -> None:
        """Timers: heartbeat producer (0x1017), consumer (0x1016), event TPDOs, EMCYs held
        back by the inhibit time (0x1015)."""
        if not self._started:
            self.start(now_s)
        self._time(now_s)
        if self._powered_off:
            return
        if self._emcy_pending:
            self._release_emcy()
        if self._state is S.NOT_READY_TO_SWITCH_ON and not self._faults.get("internal") and \
                now_s >= self._ready_at_s:
            self._set_state(S.SWITCH_ON_DISABLED)             # transition 1
        if self._hb_period_s > 0 and now_s >= self._next_hb_s and self._nmt is not NmtState.BOOTUP:
            self._tx(heartbeat_frame(self.node_id, self._nmt))
            self.counters.heartbeats_sent += 1
            self._next_hb_s += self._hb_period_s
            if self._next_hb_s <= now_s:
                self._next_hb_s = now_s + self._hb_period_s
        self.check_heartbeats(now_s)
        if self._event_tpdos and self._nmt is NmtState.OPERATIONAL:
            for pdo in self._event_tpdos:
                if now_s >= pdo.next_event_s:
                    pdo.next_event_s = now_s + pdo.event_timer_ms / 1000.0
                    self._send_tpdo(pdo)

    def check_heartbeats(self, now_s: Optional[float] = None) -> None:
        """The heartbeat consumers (0x1016): a producer silent for its consumer time is a lost
        master (EMCY 0x8130, the 0x6007 reaction). On the consumer clock when the drive has
        one, else at ``now_s``. Monitoring starts with a producer's first heartbeat."""
        if self._powered_off or not self._hb_consumers:
            return
        if self._consumer_clock is not None:
            now_s = self._consumer_clock()
        elif now_s is None:
            return
        for entry in self._hb_consumers.values():
            timeout_s, last_s, armed = entry
            if armed and timeout_s > 0 and now_s - last_s > timeout_s:
                entry[2] = False                             # re-armed by the next heartbeat
                self.counters.heartbeat_timeouts += 1
                self._connection_lost(ErrorCode.HEARTBEAT_ERROR)

    def master_lost(self) -> bool:
        """A watchdog outside the drive (master silent on the wall clock while the drive's own
        time stands still, in lockstep) found the master gone: the same reaction as a consumer
        timeout, once per arming. Returns whether it acted (a consumer was armed)."""
        armed = [entry for entry in self._hb_consumers.values() if entry[2]]
        if self._powered_off or not armed:
            return False
        for entry in armed:
            entry[2] = False
        self.counters.heartbeat_timeouts += 1
        self._connection_lost(ErrorCode.HEARTBEAT_ERROR)
        return True

    @property
    def heartbeat_consumer_s(self) -> float:
        """The longest consumer time configured in 0x1016 (0: none)."""
        return max((entry[0] for entry in self._hb_consumers.values()), default=0.0)

    def advance(self, dt_s: float) -> float:
        """Advance the torque loop by dt_s; returns the torque applied to the motor (N·m)."""
        if self._powered_off:
            return 0.0
        state = self._state
        if state is S.OPERATION_ENABLED:
            if "torque_stuck" in self._faults:
                tau = self._torque_nm
            else:
                tau = self._loop_step(self._command_nm, dt_s)
        elif state is S.QUICK_STOP_ACTIVE or state is S.FAULT_REACTION_ACTIVE:
            if self._ramping:
                tau = self._loop_step(0.0, dt_s)
                if -self._zero_nm < tau < self._zero_nm:
                    tau = 0.0
                    self._torque_nm = 0.0
                    self._reaction_done()
            else:
                tau = 0.0
        else:
            tau = 0.0
        self._torque_nm = tau
        if "torque_loss" in self._faults:
            return 0.0
        return tau

    def advance_period(self, dt_s: float, n_substeps: int):
        """``n_substeps`` calls of advance(dt_s); returns the torques as a numpy array."""
        out = np.empty(n_substeps)
        self.advance_period_into(out, dt_s)
        return out

    def advance_period_into(self, out: np.ndarray, dt_s: float) -> None:
        """advance_period(dt_s, len(out)) written into ``out`` (1-D, e.g. this drive's
        column of the rig's torque-per-sub-step matrix)."""
        if self._free_lag_period(out, dt_s):
            return
        adv = self.advance
        for i in range(out.shape[0]):
            out[i] = adv(dt_s)

    def _free_lag_period(self, out: np.ndarray, dt_s: float) -> bool:
        """The common case in closed form, into ``out``; False (nothing written) otherwise.
        The common case: enabled, no fault, and neither the slew limit nor
        the output clamp can act this period. The lag step shrinks geometrically and the
        torque moves monotonically from one in-window value to another, so if the first
        step is within the slew limit every step is, and no step leaves the window; then
        tau_k = cmd + (tau_0 - cmd) (1 - alpha)^k, which is what advance() computes."""
        if self._state is not S.OPERATION_ENABLED or self._faults or self._powered_off:
            return False
        if dt_s != self._alpha_dt:
            self._loop_step(self._torque_nm, dt_s)  # refreshes alpha and the slew step only
        cmd, tau0 = self._command_nm, self._torque_nm
        lo, hi = self._out_lo, self._out_hi
        if abs(cmd - tau0) * self._alpha > self._slew_step or not (lo <= cmd <= hi and lo <= tau0 <= hi):
            return False
        n_substeps = out.shape[0]
        decay = self._decay_powers
        if decay.shape[0] != n_substeps or self._decay_dt != dt_s:
            decay = self._decay_powers = (1.0 - self._alpha) ** np.arange(1, n_substeps + 1)
            self._decay_dt = dt_s
        np.multiply(decay, tau0 - cmd, out=out)  # (tau0 - cmd) (1 - alpha)^k
        np.add(out, cmd, out=out)                # + cmd
        self._torque_nm = float(out[-1])
        return True

    def set_encoder(self, position_counts: int) -> None:
        """Quantized motor encoder reading (counts) from the plant."""
        self._encoder_counts = int(position_counts)
        if "encoder_frozen" not in self._faults:
            self._position_counts = units.wrap_int32(self._encoder_counts)

    def inject_fault(self, kind: str, at_s: Optional[float] = None, **params) -> None:
        """Switch a fault on now, or at time ``at_s`` (checked on on_message/tick).

        kinds and params: power_loss; internal(code=0x2310|0x4310|0x7305);
        torque_loss; torque_stuck; encoder_frozen; tpdo_loss(probability, seed=0);
        tpdo_delay(delay_syncs=1); babbling(cob_id, frames_per_cycle=10).
        """
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault kind {kind!r}; kinds: {', '.join(FAULT_KINDS)}")
        params = self._check_fault_params(kind, params)
        if at_s is not None and at_s > self._now_s:
            self._scheduled.append((float(at_s), kind, params))
            self._scheduled.sort(key=lambda item: item[0])
            return
        self._activate_fault(kind, params)

    def clear_fault(self, kind: str) -> None:
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault kind {kind!r}; kinds: {', '.join(FAULT_KINDS)}")
        self._scheduled = [s for s in self._scheduled if s[1] != kind]
        if self._faults.pop(kind, None) is None:
            return
        if kind == "internal":
            self._internal_codes.clear()
        elif kind == "power_loss":
            self._powered_off = False
            self._power_on(self._now_s)
        elif kind == "encoder_frozen":
            self._position_counts = units.wrap_int32(self._encoder_counts)
        elif kind == "tpdo_delay":
            self._delayed.clear()

    # ----------------------------------------------------- object access
    def read_object(self, index: int, subindex: int = 0):
        """Current value of an OD entry (like an SDO upload, decoded)."""
        getter = self._getters.get((index, subindex))
        if getter is not None:
            return getter()
        self._find(index, subindex)
        return self._values[(index, subindex)]

    def write_object(self, index: int, subindex: int, value) -> None:
        """Write an OD entry like an SDO download (raises SdoAbortedError)."""
        var = self._find(index, subindex)
        self._sdo_write(index, subindex, var.encode_raw(value))

    @property
    def statusword(self) -> int:
        return self._statusword()

    def _statusword(self) -> int:
        state = self._state
        sw = _STATE_BITS[state]
        if self._warning:
            sw |= _SW_WARNING
        if self._limit_active:
            sw |= _SW_INTERNAL_LIMIT
        if state is S.OPERATION_ENABLED and self._mode == 10:
            sw |= _SW_FOLLOWS_COMMAND
            if abs(self._torque_nm - self._command_nm) <= 0.01 * self._rated_torque_nm:
                sw |= _SW_TARGET_REACHED
        return sw

    # =========================================================== internals
    def _time(self, now_s: float) -> None:
        self._now_s = now_s
        if self._scheduled and self._scheduled[0][0] <= now_s:
            while self._scheduled and self._scheduled[0][0] <= now_s:
                _, kind, params = self._scheduled.pop(0)
                self._activate_fault(kind, params)

    def _tx(self, msg: can.Message) -> None:
        if self._powered_off:
            return
        msg.timestamp = self._now_s
        try:
            self._send(msg)
        except Exception:  # a full bus or a closed rig must not kill the drive
            self.counters.tx_errors += 1

    # ------------------------------------------------------------ resets
    def _reset_all_state(self) -> None:
        self._state = S.NOT_READY_TO_SWITCH_ON
        self._nmt = NmtState.BOOTUP
        self._controlword = 0
        self._idle_controlword: Optional[tuple] = None  # (controlword, state, 0x605A) that changes nothing
        self._mode = self.config.initial_mode_of_operation
        self._torque_nm = 0.0
        self._command_nm = 0.0
        self._limit_active = False
        self._warning = False
        self._ramping = False
        self._error_code = 0
        self._error_register = 0
        self._error_history: list[int] = []       # 0x1003, newest first
        self._position_counts = units.wrap_int32(self._encoder_counts)
        self._velocity_counts_per_s = 0
        self._last_sync_s: Optional[float] = None
        self._last_sync_counts = self._encoder_counts
        self._syncs_without_rpdo = 0
        self._rpdo_monitor_armed = False
        self._alpha_dt = -1.0
        self._alpha = 1.0
        self._slew_step = 0.0
        self._decay_powers = np.empty(0)  # (1 - alpha)^k, k = 1..n: the free lag over a period
        self._decay_dt = -1.0
        self._zero_nm = 1e-3 * self._rated_torque_nm
        self._ready_at_s = 0.0
        self._load_defaults(communication_only=False)

    def _power_on(self, now_s: float) -> None:
        self._reset_all_state()
        self._boot(now_s)
        self._ready_at_s = now_s + self.config.init_time_s
        if self._internal_codes:
            self._fault(next(iter(self._internal_codes)))
        elif self.config.init_time_s <= 0:
            self._set_state(S.SWITCH_ON_DISABLED)            # transition 1

    def _boot(self, now_s: float) -> None:
        self._nmt = NmtState.BOOTUP
        self._tx(bootup_frame(self.node_id))
        self._nmt = NmtState.PRE_OPERATIONAL
        self._next_hb_s = now_s + self._hb_period_s
        self._rpdo_monitor_armed = False
        for entry in self._hb_consumers.values():
            entry[2] = False

    def _load_defaults(self, communication_only: bool) -> None:
        cfg = self.config
        rated = cfg.rated_torque_nm
        overrides = {
            (0x6072, 0): units.torque_limit_nm_to_permille(cfg.max_torque_nm, rated),
            (0x6076, 0): units.rated_torque_nm_to_mnm(rated),
            (0x60E0, 0): units.torque_limit_nm_to_permille(
                cfg.max_torque_nm if cfg.positive_torque_limit_nm is None
                else cfg.positive_torque_limit_nm, rated),
            (0x60E1, 0): units.torque_limit_nm_to_permille(
                cfg.max_torque_nm if cfg.negative_torque_limit_nm is None
                else cfg.negative_torque_limit_nm, rated),
            (0x608F, 1): cfg.encoder_counts_per_rev,
            (0x1017, 0): cfg.heartbeat_producer_ms,
            (0x1018, 4): cfg.node_id if cfg.serial_number is None else cfg.serial_number,
            (0x6007, 0): cfg.abort_connection_option,
            (0x605A, 0): cfg.quick_stop_option,
            (0x605E, 0): cfg.fault_reaction_option,
            (0x6060, 0): cfg.initial_mode_of_operation,
            (0x6061, 0): cfg.initial_mode_of_operation,
        }
        for i, (node, ms) in enumerate(cfg.heartbeat_consumer, start=1):
            overrides[(0x1016, i)] = (node << 16) | ms
        if not communication_only:
            self._values: dict[tuple[int, int], object] = {}
        for obj in self.object_dictionary.values():
            if communication_only and not 0x1000 <= obj.index < 0x2000:
                continue
            subs = obj.subindices.values() if hasattr(obj, "subindices") else (obj,)
            for var in subs:
                key = (var.index, var.subindex)
                default = var.value if var.value is not None else var.default
                self._values[key] = overrides.get(key, 0 if default is None else default)
        self._build_hooks()
        self._apply_communication()
        self._update_limits()

    def _build_hooks(self) -> None:
        self._getters = {
            (0x6041, 0): self._statusword,
            (0x6061, 0): lambda: self._mode,
            (0x6064, 0): lambda: self._position_counts,
            (0x606C, 0): lambda: self._velocity_counts_per_s,
            (0x6077, 0): self._torque_actual_permille,
            (0x603F, 0): lambda: self._error_code,
            (0x1001, 0): lambda: self._error_register,
            (0x6040, 0): lambda: self._controlword,
            (0x1003, 0): lambda: len(self._error_history),
        }
        for sub, name in enumerate(COUNTER_OBJECTS, start=1):
            self._getters[(0x2100, sub)] = (
                lambda name=name: getattr(self.counters, name) & 0xFFFFFFFF)
        for sub in range(1, 9):
            self._getters[(0x1003, sub)] = (
                lambda sub=sub: self._error_history[sub - 1]
                if sub <= len(self._error_history) else 0)
        hooks = {
            (0x6040, 0): self._on_controlword,
            (0x6060, 0): self._on_mode,
            (0x6072, 0): self._limit_hook((0x6072, 0)),
            (0x60E0, 0): self._limit_hook((0x60E0, 0)),
            (0x60E1, 0): self._limit_hook((0x60E1, 0)),
            (0x1017, 0): self._on_heartbeat_producer,
            (0x1005, 0): self._on_sync_cob,
            (0x1014, 0): self._on_emcy_cob,
            (0x1015, 0): self._on_emcy_inhibit,
            (0x1003, 0): self._on_error_history,
        }
        for sub in (1, 2):
            hooks[(0x1016, sub)] = self._consumer_hook((0x1016, sub))
        for n in range(4):
            for base, is_rx in ((_RPDO_COMM, True), (_TPDO_COMM, False)):
                for sub in (1, 2, 3, 5, 6):
                    hooks[(base + n, sub)] = self._make_pdo_comm_hook(base + n, sub, is_rx)
            for base, is_rx in ((_RPDO_MAP, True), (_TPDO_MAP, False)):
                for sub in range(0, 9):
                    hooks[(base + n, sub)] = self._make_pdo_map_hook(base + n, sub, is_rx)
        self._hooks = hooks

    def _apply_communication(self) -> None:
        v = self._values
        self._sync_cob = v[(0x1005, 0)] & 0x7FF
        emcy = v[(0x1014, 0)]
        self._emcy_cob = None if emcy & PDO_NOT_VALID else emcy & 0x7FF
        self._emcy_inhibit_s = v[(0x1015, 0)] * 1e-4
        self._emcy_pending.clear()
        self._hb_period_s = v[(0x1017, 0)] / 1000.0
        self._hb_consumers: dict[int, list] = {}
        for sub in (1, 2):
            raw = v[(0x1016, sub)]
            node, ms = (raw >> 16) & 0xFF, raw & 0xFFFF
            if node and ms:
                self._hb_consumers[node] = [ms / 1000.0, 0.0, False]
        self._rpdos = [self._compile_pdo(n, True) for n in range(4)]
        self._tpdos = [self._compile_pdo(n, False) for n in range(4)]
        self._index_pdos()

    def _apply_pdo(self, n: int, is_rx: bool) -> None:
        """PDO n (0-based) changed over SDO: only it is compiled again (boot writes ~20
        parameters per drive)."""
        (self._rpdos if is_rx else self._tpdos)[n] = self._compile_pdo(n, is_rx)
        self._index_pdos()

    def _index_pdos(self) -> None:
        self._rpdo_by_cob = {p.cob_id: p for p in self._rpdos if p.valid}
        self._sync_tpdos = [p for p in self._tpdos if p.valid and p.trans_type <= 240]
        self._event_tpdos = [p for p in self._tpdos if p.valid and p.trans_type >= 254 and p.event_timer_ms > 0]
        self._sync_rpdos = [p for p in self._rpdos if p.valid and p.trans_type <= 240]  # the only ones held pending
        self._communication_changed()

    def _compile_pdo(self, n: int, is_rx: bool) -> _Pdo:
        v = self._values
        comm, mapping = (_RPDO_COMM, _RPDO_MAP) if is_rx else (_TPDO_COMM, _TPDO_MAP)
        pdo = _Pdo(n + 1, is_rx)
        cob = v[(comm + n, 1)]
        pdo.cob_id = cob & 0x7FF
        pdo.valid = not cob & PDO_NOT_VALID
        pdo.trans_type = v[(comm + n, 2)]
        if not is_rx:
            pdo.event_timer_ms = v[(comm + n, 5)]
        entries = []
        for sub in range(1, v[(mapping + n, 0)] + 1):
            raw = v[(mapping + n, sub)]
            index, subindex, bits = raw >> 16, (raw >> 8) & 0xFF, raw & 0xFF
            var = self._find(index, subindex)
            entries.append(MappingEntry(index, subindex, bits,
                                        var.data_type in (0x2, 0x3, 0x4)))
        pdo.codec = PdoCodec(entries)
        pdo.keys = tuple((e.index, e.subindex) for e in entries)
        if is_rx:
            pdo.hooks = tuple(self._hooks.get(k) for k in pdo.keys)
        else:
            pdo.getters = tuple(self._getters.get(k) or (lambda k=k: self._values[k])
                                for k in pdo.keys)
        if pdo.valid and pdo.codec.size == 0:
            pdo.valid = False
        return pdo

    # -------------------------------------------------------- OD access
    def _find(self, index: int, subindex: int):
        od = self.object_dictionary
        if index not in od:
            raise _abort(SdoAbort.OBJECT_DOES_NOT_EXIST)
        obj = od[index]
        subs = getattr(obj, "subindices", None)
        if subs is None:
            if subindex != 0:
                raise _abort(SdoAbort.SUBINDEX_DOES_NOT_EXIST)
            return obj
        var = subs.get(subindex)
        if var is None:
            raise _abort(SdoAbort.SUBINDEX_DOES_NOT_EXIST)
        return var

    def _sdo_read(self, index: int, subindex: int) -> bytes:
        var = self._find(index, subindex)
        if not var.readable:
            raise _abort(SdoAbort.WRITE_ONLY)
        getter = self._getters.get((index, subindex))
        value = getter() if getter is not None else self._values[(index, subindex)]
        return var.encode_raw(value)

    def _sdo_download_size(self, index: int, subindex: int) -> int:
        """The most bytes a download to this object may carry (aborts a missing or read-only one)."""
        var = self._find(index, subindex)
        if not var.writable:
            raise _abort(SdoAbort.READ_ONLY)
        return max(1, len(var) // 8)

    def _sdo_write(self, index: int, subindex: int, data: bytes) -> None:
        var = self._find(index, subindex)
        if not var.writable:
            raise _abort(SdoAbort.READ_ONLY)
        if len(var) != 8 * len(data):
            raise _abort(SdoAbort.LENGTH_MISMATCH)
        value = var.decode_raw(data)
        self._check_range(var, value)
        self._store(index, subindex, value)

    @staticmethod
    def _check_range(var, value) -> None:
        if var.max is not None and value > var.max:
            raise _abort(SdoAbort.VALUE_TOO_HIGH)
        if var.min is not None and value < var.min:
            raise _abort(SdoAbort.VALUE_TOO_LOW)

    def _store(self, index: int, subindex: int, value) -> None:
        key = (index, subindex)
        hook = self._hooks.get(key)
        if hook is not None:
            hook(value)            # validates (may raise SdoAbortedError) and applies
        else:
            self._values[key] = value

    # ----------------------------------------------------------- hooks
    def _on_mode(self, mode: int) -> None:
        if mode not in _MODES_ACCEPTED:
            raise _abort(SdoAbort.VALUE_RANGE_EXCEEDED)
        self._values[(0x6060, 0)] = mode
        self._mode = mode
        self._latch_target(count=False)

    def _limit_hook(self, key):
        def hook(value: int) -> None:
            self._values[key] = value
            self._update_limits()
        return hook

    def _on_heartbeat_producer(self, ms: int) -> None:
        self._values[(0x1017, 0)] = ms
        self._hb_period_s = ms / 1000.0
        self._next_hb_s = self._now_s + self._hb_period_s

    def _consumer_hook(self, key):
        def hook(value: int) -> None:
            node, ms = (value >> 16) & 0xFF, value & 0xFFFF
            if value >> 24 or (ms and not 1 <= node <= 127):
                raise _abort(SdoAbort.VALUE_RANGE_EXCEEDED)
            self._values[key] = value
            old = self._hb_consumers
            self._apply_communication()
            for n, entry in self._hb_consumers.items():     # keep the monitoring state
                if n in old:
                    entry[1], entry[2] = old[n][1], old[n][2]
        return hook

    def _on_error_history(self, value: int) -> None:
        if value != 0:
            raise _abort(SdoAbort.VALUE_RANGE_EXCEEDED)    # only 0 (clear) may be written
        self._error_history.clear()

    def _on_sync_cob(self, value: int) -> None:
        if value & (1 << 30) or value & (1 << 29):   # we are no SYNC producer; 11-bit only
            raise _abort(SdoAbort.VALUE_RANGE_EXCEEDED)
        self._values[(0x1005, 0)] = value
        self._sync_cob = value & 0x7FF
        self._communication_changed()

    def _on_emcy_inhibit(self, value: int) -> None:
        self._values[(0x1015, 0)] = value
        self._emcy_inhibit_s = value * 1e-4

    def _on_emcy_cob(self, value: int) -> None:
        if value & (1 << 29):
            raise _abort(SdoAbort.VALUE_RANGE_EXCEEDED)
        self._values[(0x1014, 0)] = value
        self._emcy_cob = None if value & PDO_NOT_VALID else value & 0x7FF

    def _make_pdo_comm_hook(self, index: int, sub: int, is_rx: bool):
        def hook(value: int) -> None:
            key = (index, sub)
            cob_key = (index, 1)
            currently_valid = not self._values[cob_key] & PDO_NOT_VALID
            if sub == 1:
                if value & (1 << 29):
                    raise _abort(SdoAbort.VALUE_RANGE_EXCEEDED)      # no 29-bit PDOs
                new_valid = not value & PDO_NOT_VALID
                if currently_valid and new_valid and \
                        (value & 0x7FF) != (self._values[cob_key] & 0x7FF):
                    raise _abort(SdoAbort.VALUE_RANGE_EXCEEDED)      # change id only when invalid
                if new_valid:
                    self._check_mapping(index - _RPDO_COMM + _RPDO_MAP if is_rx
                                        else index - _TPDO_COMM + _TPDO_MAP, is_rx, None)
            elif sub == 2:
                if not (value <= 240 or value in (254, 255)):
                    raise _abort(SdoAbort.VALUE_RANGE_EXCEEDED)
            self._values[key] = value
            self._apply_pdo(index - (_RPDO_COMM if is_rx else _TPDO_COMM), is_rx)
        return hook

    def _make_pdo_map_hook(self, index: int, sub: int, is_rx: bool):
        comm_index = index - (_RPDO_MAP - _RPDO_COMM) if is_rx else index - (_TPDO_MAP - _TPDO_COMM)

        def hook(value: int) -> None:
            if not self._values[(comm_index, 1)] & PDO_NOT_VALID:
                raise _abort(SdoAbort.CANNOT_STORE_DEVICE_STATE)   # PDO must be disabled first
            if sub == 0:
                if value:
                    self._check_mapping(index, is_rx, value)
            else:
                if self._values[(index, 0)] != 0:
                    raise _abort(SdoAbort.PARAMETER_INCOMPATIBLE)  # set sub 0 to 0 first
                if value:
                    self._check_entry(value, is_rx)
            self._values[(index, sub)] = value
            self._apply_pdo(index - (_RPDO_MAP if is_rx else _TPDO_MAP), is_rx)
        return hook

    def _check_entry(self, raw: int, is_rx: bool) -> int:
        index, subindex, bits = raw >> 16, (raw >> 8) & 0xFF, raw & 0xFF
        try:
            var = self._find(index, subindex)
        except SdoAbortedError:
            raise _abort(SdoAbort.NOT_MAPPABLE) from None
        if not var.pdo_mappable or len(var) != bits or \
                (is_rx and not var.writable) or (not is_rx and not var.readable):
            raise _abort(SdoAbort.NOT_MAPPABLE)
        return bits

    def _check_mapping(self, map_index: int, is_rx: bool, count: Optional[int]) -> None:
        if count is None:
            count = self._values[(map_index, 0)]
        total = 0
        for sub in range(1, count + 1):
            total += self._check_entry(self._values[(map_index, sub)], is_rx)
        if total > 64:
            raise _abort(SdoAbort.PDO_LENGTH_EXCEEDED)

    # ------------------------------------------------------------ NMT
    def _on_nmt(self, msg: can.Message) -> None:
        c = self.counters
        data = msg.data
        if len(data) != 2:
            c.rx_garbage += 1
            return
        command, node = data[0], data[1]
        if node != 0 and node != self.node_id:
            c.nmt_other_node += 1
            return
        c.nmt_received += 1
        if command == NmtCommand.START:
            if self._nmt in (NmtState.PRE_OPERATIONAL, NmtState.STOPPED):
                self._nmt = NmtState.OPERATIONAL
        elif command == NmtCommand.STOP:
            was_operational = self._nmt is NmtState.OPERATIONAL
            self._nmt = NmtState.STOPPED
            if was_operational:
                self._connection_lost(None)
        elif command == NmtCommand.ENTER_PRE_OPERATIONAL:
            self._nmt = NmtState.PRE_OPERATIONAL
        elif command == NmtCommand.RESET_NODE:
            self._power_on(self._now_s)
        elif command == NmtCommand.RESET_COMMUNICATION:
            was_operational = self._nmt is NmtState.OPERATIONAL
            self._load_defaults(communication_only=True)
            if was_operational:
                self._connection_lost(None)
            self._boot(self._now_s)
        else:
            c.nmt_received -= 1
            c.rx_garbage += 1

    # ------------------------------------------------------------ SDO
    def _on_sdo(self, msg: can.Message) -> None:
        c = self.counters
        if self._nmt is NmtState.STOPPED:
            c.rx_not_for_me += 1
            return
        data = bytes(msg.data)
        if len(data) != 8:
            c.sdo_bad_length += 1
            c.rx_garbage += 1
            return
        c.sdo_requests += 1
        try:
            self._sdo.on_request(data)
        except Exception:      # a hook's own bug: answer, never crash
            self._sdo.on_request(bytes([0x80]) + bytes(7))  # the transfer ends
            self._tx(frame(self._sdo_tx_cob, struct.pack("<BHBL", 0x80, *struct.unpack_from("<HB", data, 1), SdoAbort.GENERAL_ERROR)))
            self._count_sdo_abort(SdoAbort.GENERAL_ERROR)

    def _count_sdo_abort(self, code: int) -> None:
        self.counters.sdo_aborts_sent += 1

    # ------------------------------------------------------------ PDO
    def _on_rpdo(self, pdo: _Pdo, msg: can.Message) -> None:
        c = self.counters
        if self._nmt is not NmtState.OPERATIONAL:
            c.rpdo_ignored_not_operational += 1
            return
        data = bytes(msg.data)
        if len(data) != pdo.codec.size:
            c.rpdo_bad_length += 1
            c.rx_garbage += 1
            self._emcy(ErrorCode.PDO_LENGTH_ERROR, latch=False)
            return
        c.rpdo_received += 1
        self._syncs_without_rpdo = 0
        self._rpdo_monitor_armed = True
        if pdo.trans_type <= 240:
            pdo.pending = data
        else:
            self._apply_rpdo(pdo, data)
            self._latch_target(count=True)

    def _apply_rpdo(self, pdo: _Pdo, data: bytes) -> None:
        values = pdo.codec.unpack(data)
        store = self._values
        for key, hook, value in zip(pdo.keys, pdo.hooks, values):
            if hook is None:
                store[key] = value
                continue
            try:
                hook(value)
            except SdoAbortedError:
                self.counters.rpdo_value_rejected += 1

    def _on_sync(self, msg: can.Message, now_s: float) -> None:
        c = self.counters
        c.sync_received += 1
        if len(msg.data) > 1:
            c.sync_bad_length += 1
            c.rx_garbage += 1
            self._emcy(ErrorCode.UNEXPECTED_SYNC_LENGTH, latch=False)
            return
        if self._nmt is NmtState.STOPPED:
            return
        self._sync_index += 1
        if "babbling" in self._faults:
            self._babble()
        # (1) sample actual values, send synchronous TPDOs
        last = self._last_sync_s
        if last is not None and now_s > last:
            v = int(round((self._position_counts - self._last_sync_counts) / (now_s - last)))
            self._velocity_counts_per_s = _INT32_MIN if v < _INT32_MIN else _INT32_MAX if v > _INT32_MAX else v
        self._last_sync_s = now_s
        self._last_sync_counts = self._position_counts
        if self._nmt is not NmtState.OPERATIONAL:
            return
        if self._delayed:
            self._flush_delayed()
        for pdo in self._sync_tpdos:
            if pdo.trans_type == 0:
                self._send_tpdo(pdo, only_if_changed=True)
            else:
                pdo.sync_count += 1
                if pdo.sync_count >= pdo.trans_type:
                    pdo.sync_count = 0
                    self._send_tpdo(pdo)
        # (2) make the RPDO targets received since the last SYNC effective
        applied = False
        for pdo in self._sync_rpdos:
            if pdo.pending is not None:
                data, pdo.pending = pdo.pending, None
                self._apply_rpdo(pdo, data)
                applied = True
        self._latch_target(count=True)
        if not applied and self.config.rpdo_timeout_syncs and self._rpdo_monitor_armed:
            self._syncs_without_rpdo += 1
            if self._syncs_without_rpdo > self.config.rpdo_timeout_syncs:
                self._rpdo_monitor_armed = False         # re-armed by the next RPDO
                c.rpdo_timeouts += 1
                self._connection_lost(ErrorCode.RPDO_TIMEOUT)

    def _send_tpdo(self, pdo: _Pdo, only_if_changed: bool = False) -> None:
        data = pdo.codec.pack_fields(*[g() for g in pdo.getters])
        if only_if_changed:
            if data == pdo.last_data:
                return
            pdo.last_data = data
        faults = self._faults
        if faults:
            loss = faults.get("tpdo_loss")
            if loss is not None and self._rng.random() < loss["probability"]:
                self.counters.tpdo_dropped += 1
                return
            delay = faults.get("tpdo_delay")
            if delay is not None:
                self._delayed.append((self._sync_index + delay["delay_syncs"],
                                      frame(pdo.cob_id, data)))
                self.counters.tpdo_delayed += 1
                return
        self._tx(frame(pdo.cob_id, data))
        self.counters.tpdo_sent += 1

    def _flush_delayed(self) -> None:
        due = [m for t, m in self._delayed if t <= self._sync_index]
        self._delayed = [(t, m) for t, m in self._delayed if t > self._sync_index]
        for m in due:
            self._tx(m)
            self.counters.tpdo_sent += 1

    def _babble(self) -> None:
        p = self._faults["babbling"]
        for i in range(p["frames_per_cycle"]):
            self._tx(frame(p["cob_id"], bytes((i & 0xFF,)) + b"\xBA\xBB\x1E" * 2 + b"\x00"))
        self.counters.babble_frames_sent += p["frames_per_cycle"]

    # --------------------------------------------------- torque command
    def _update_limits(self) -> None:
        v = self._values
        k = self._rated_torque_nm / 1000.0
        max_nm = v[(0x6072, 0)] * k
        self._max_nm = max_nm
        self._pos_nm = v[(0x60E0, 0)] * k
        self._neg_nm = v[(0x60E1, 0)] * k
        self._out_hi = min(max_nm, self._pos_nm)
        self._out_lo = -min(max_nm, self._neg_nm)
        self._latch_target(count=False)

    def _latch_target(self, count: bool) -> None:
        """Target torque 0x6071 -> clamped command (at SYNC in CST)."""
        target_permille = self._values[(0x6071, 0)]
        if self._controlword & p402.CW_HALT or self._mode != 10:
            target_permille = 0
        cmd = target_permille * self._rated_torque_nm / 1000.0
        limited = False
        c = self.counters
        if cmd > self._max_nm or cmd < -self._max_nm:
            limited = True
            if count:
                c.clamp_max_torque += 1
            cmd = self._max_nm if cmd > 0 else -self._max_nm
        if cmd > self._pos_nm:
            limited = True
            if count:
                c.clamp_positive_limit += 1
            cmd = self._pos_nm
        elif cmd < -self._neg_nm:
            limited = True
            if count:
                c.clamp_negative_limit += 1
            cmd = -self._neg_nm
        self._command_nm = cmd
        self._limit_active = limited

    def _loop_step(self, cmd: float, dt_s: float) -> float:
        if dt_s != self._alpha_dt:
            self._alpha_dt = dt_s
            self._alpha = -math.expm1(-2.0 * math.pi * self.config.torque_bandwidth_hz * dt_s)
            self._slew_step = self.config.torque_slew_nm_per_s * dt_s
        tau = self._torque_nm
        d = (cmd - tau) * self._alpha
        s = self._slew_step
        if d > s:
            d = s
        elif d < -s:
            d = -s
        tau += d
        if tau > self._out_hi:
            tau = self._out_hi
            self.counters.clamp_output += 1
        elif tau < self._out_lo:
            tau = self._out_lo
            self.counters.clamp_output += 1
        return tau

    def _torque_actual_permille(self) -> int:
        raw = int(round(self._torque_nm * self._permille_per_nm))
        return _INT16_MIN if raw < _INT16_MIN else _INT16_MAX if raw > _INT16_MAX else raw

    # --------------------------------------------------- state machine
    def _on_controlword(self, cw: int) -> None:
        prev = self._controlword
        self._controlword = cw
        self._values[(0x6040, 0)] = cw
        state = self._state
        option = self._values[(0x605A, 0)]
        # The cyclic case: the same controlword again where it made no transition before.
        if cw == prev and self._idle_controlword == (cw, state, option):
            return
        command = p402.decode_controlword(cw)
        if command is Command402.FAULT_RESET:
            if prev & p402.CW_FAULT_RESET:
                return                                   # no rising edge
            if state is S.FAULT:
                if self._internal_codes:
                    self.counters.fault_reset_refused += 1
                    return
                self.counters.fault_resets += 1
                self._clear_errors()
                self._set_state(S.SWITCH_ON_DISABLED)   # transition 15
            else:
                self._clear_errors()                     # clears warnings, EMCY 0x0000
            return
        result = p402.transition(state, command, option)
        if result is None:
            if cw == prev:
                self._idle_controlword = (cw, state, option)   # transition() is a pure function
            elif command not in _HOLDING.get(state, ()):
                self.counters.controlword_rejected += 1
            return
        new_state, number = result
        if number == 11:
            self._enter_quick_stop()
        else:
            self._set_state(new_state)
        self._latch_target(count=False)

    def _set_state(self, state: State402) -> None:
        if state not in _POWERED:
            self._torque_nm = 0.0
            self._ramping = False
        self._state = state

    def _enter_quick_stop(self) -> None:
        option = self._values[(0x605A, 0)]
        self._state = S.QUICK_STOP_ACTIVE
        if option == 0:
            self._set_state(S.SWITCH_ON_DISABLED)           # disable drive function, 12
            return
        self._ramping = True
        if abs(self._torque_nm) < self._zero_nm:
            self._torque_nm = 0.0
            self._reaction_done()

    def _reaction_done(self) -> None:
        self._ramping = False
        if self._state is S.QUICK_STOP_ACTIVE:
            if self._values[(0x605A, 0)] <= 4:
                self._set_state(S.SWITCH_ON_DISABLED)       # transition 12
        elif self._state is S.FAULT_REACTION_ACTIVE:
            self._set_state(S.FAULT)                        # transition 14

    def _fault(self, code: int) -> None:
        """Transition 13 (+14): fault reaction per 0x605E, EMCY."""
        self._error_code = code
        self._error_register |= p402.error_register_bits(code)
        self._emcy(code, latch=True)
        if self._state in (S.FAULT, S.FAULT_REACTION_ACTIVE):
            return
        was_powered = self._state in _POWERED
        self._state = S.FAULT_REACTION_ACTIVE
        if not was_powered or self._values[(0x605E, 0)] == 0 or \
                abs(self._torque_nm) < self._zero_nm:
            self._torque_nm = 0.0
            self._set_state(S.FAULT)                        # transition 14
        else:
            self._ramping = True

    def _clear_errors(self) -> None:
        had = self._error_code or self._error_register
        self._error_code = 0
        self._error_register = 0
        self._warning = False
        if had:
            self._emcy(ErrorCode.NO_ERROR, latch=False)

    def _connection_lost(self, code: Optional[int]) -> None:
        """Loss of the master: EMCY (if a code) and the 0x6007 reaction."""
        option = self._values[(0x6007, 0)]
        if code is not None:
            self._error_register |= p402.error_register_bits(code)
            if option == 1 and self._state not in (S.FAULT, S.FAULT_REACTION_ACTIVE):
                self._fault(code)                          # sends the EMCY itself
                return
            self._error_code = code
            self._warning = True
            self._emcy(code, latch=True)
        if option == 1:
            if self._state not in (S.FAULT, S.FAULT_REACTION_ACTIVE):
                self._fault(code or ErrorCode.COMMUNICATION)
        elif option == 2:
            result = p402.transition(self._state, Command402.DISABLE_VOLTAGE)
            if result is not None:
                self._set_state(result[0])
        elif option == 3:
            if self._state is S.OPERATION_ENABLED:
                self._enter_quick_stop()
            else:
                result = p402.transition(self._state, Command402.QUICK_STOP)
                if result is not None:
                    self._set_state(result[0])

    def _emcy(self, code: int, latch: bool) -> None:
        if self._nmt is NmtState.STOPPED or self._emcy_cob is None:
            return
        register = self._error_register if latch else \
            self._error_register | p402.error_register_bits(code)
        if code:
            self._error_history.insert(0, int(code))
            del self._error_history[8:]
        data = struct.pack("<HB5s", int(code), register, b"")
        if self._emcy_pending or self._now_s - self._emcy_last_s < self._emcy_inhibit_s:
            # CiA 301 0x1015: held back; one frame per code waits (a newer one replaces it)
            if int(code) in self._emcy_pending or len(self._emcy_pending) >= EMCY_PENDING_CODES:
                self.counters.emcy_inhibited += 1
                if int(code) not in self._emcy_pending:
                    return
            self._emcy_pending[int(code)] = data
            return
        self._send_emcy(int(code), data)

    def _send_emcy(self, code: int, data: bytes) -> None:
        self._tx(frame(self._emcy_cob, data))
        self._emcy_last_s = self._now_s
        self.counters.emcy_sent += 1
        self.emcy_log.append((self._now_s, code))

    def _release_emcy(self) -> None:
        """The oldest EMCY held back, once the inhibit time since the last one has passed."""
        if self._now_s - self._emcy_last_s < self._emcy_inhibit_s:
            return
        if self._nmt is NmtState.STOPPED or self._emcy_cob is None:
            self._emcy_pending.clear()
            return
        code = next(iter(self._emcy_pending))
        self._send_emcy(code, self._emcy_pending.pop(code))

    # ------------------------------------------------------------ faults
    @staticmethod
    def _check_fault_params(kind: str, params: dict) -> dict:
        p = dict(params)
        if kind == "internal":
            code = p.get("code", ErrorCode.CONTINUOUS_OVERCURRENT)
            if code not in INTERNAL_FAULT_CODES:
                raise ValueError(f"internal fault code must be one of "
                                 f"{[hex(c) for c in INTERNAL_FAULT_CODES]}, got {code!r}")
            p["code"] = int(code)
        elif kind == "tpdo_loss":
            prob = float(p.get("probability", 1.0))
            if not 0.0 <= prob <= 1.0:
                raise ValueError(f"tpdo_loss probability must be in [0, 1], got {prob}")
            p["probability"] = prob
            p["seed"] = int(p.get("seed", 0))
        elif kind == "tpdo_delay":
            delay = int(p.pop("delay", p.get("delay_syncs", 1)))
            if delay < 1:
                raise ValueError(f"tpdo_delay needs delay_syncs >= 1, got {delay}")
            p["delay_syncs"] = delay
        elif kind == "babbling":
            if "cob_id" not in p:
                raise ValueError("babbling needs cob_id")
            cob = int(p["cob_id"])
            frames = int(p.get("frames_per_cycle", 10))
            if not 0 <= cob <= 0x7FF or frames < 1:
                raise ValueError(f"babbling needs cob_id in 0..0x7FF and frames_per_cycle >= 1, "
                                 f"got {cob:#x}, {frames}")
            p["cob_id"], p["frames_per_cycle"] = cob, frames
        elif p:
            raise ValueError(f"fault {kind!r} takes no parameters, got {sorted(p)}")
        return p

    def _activate_fault(self, kind: str, params: dict) -> None:
        self._faults[kind] = params
        if kind == "power_loss":
            self._powered_off = True
            self._torque_nm = 0.0
        elif kind == "internal":
            self._internal_codes.add(params["code"])
            self._fault(params["code"])
        elif kind == "tpdo_loss":
            self._rng = random.Random(params["seed"])


# Statusword bits per state, with "remote" (always set) included.
_STATE_BITS = {state: p402.statusword_state_bits(state) | p402.SW_REMOTE for state in State402
               if state is not S.UNKNOWN}
_SW_WARNING, _SW_INTERNAL_LIMIT = p402.SW_WARNING, p402.SW_INTERNAL_LIMIT
_SW_FOLLOWS_COMMAND, _SW_TARGET_REACHED = p402.SW_FOLLOWS_COMMAND, p402.SW_TARGET_REACHED
_INT16_MIN, _INT16_MAX, _INT32_MIN, _INT32_MAX = units.INT16_MIN, units.INT16_MAX, units.INT32_MIN, units.INT32_MAX


