"""The emulated hardware: drives + plant + sensors on one python-can bus.

This is the one place where the drives and the plant are wired together
(motor torque out of each drive into the plant, encoder counts back), and where
bus-level faults (frame loss bursts, delays) are applied to the rig's traffic.

Time follows SYNC (lockstep): on every SYNC the drives sample and send their
TPDOs, make the RPDO targets effective, then the plant integrates one period in
fixed sub-steps with the drives' torque loops advanced per sub-step.

Across processes in lockstep (``defer_sync_output``), the frames a SYNC produces
go out together once the period is integrated, TPDOs last: a supervisor that has
every TPDO of the cycle has then also every EMCY and heartbeat of it, as the
in-process supervisor has after ``pump()``.
"""
from __future__ import annotations

import copy
import math
import random
import threading
from dataclasses import dataclass
from typing import Callable

import can
import numpy as np

from redundant_hil.drive import DriveConfig, EmulatedDrive
from redundant_hil.mechanism import Mechanism
from redundant_hil.plant import Plant, SensorConfig, Sensors
from redundant_hil.protocol import cia301
from redundant_hil.protocol.cia402 import ErrorCode, State402

LoadFn = Callable[[float], np.ndarray]
_POWERED_STATES = (State402.OPERATION_ENABLED, State402.QUICK_STOP_ACTIVE, State402.FAULT_REACTION_ACTIVE)


@dataclass(frozen=True)
class BusFault:
    """A bus-level fault on the rig's side of the bus during [at_s, at_s + duration_s).
    kind: "loss_burst" (every frame to and from the rig dropped), "delay" (the rig's
    TPDOs held back by ``delay_cycles`` SYNCs), "random_loss" (each TPDO dropped with
    ``probability``)."""

    at_s: float
    kind: str
    duration_s: float = math.inf
    delay_cycles: int = 1
    probability: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class RigConfig:
    mechanism: Mechanism
    node_ids: tuple[int, ...]
    period_s: float = 1e-3
    sensors: SensorConfig = SensorConfig()
    q0_rad: tuple[float, ...] | None = None
    torque_bandwidth_hz: float = 500.0
    torque_slew_nm_per_s: float = 5000.0
    heartbeat_producer_ms: int = 10
    load: LoadFn | None = None
    bus_faults: tuple[BusFault, ...] = ()
    # One protocol.profiles.DriveProfile per line (None: the project's own drives, no quirks).
    profiles: tuple | None = None


class Rig:
    def __init__(self, config: RigConfig, bus: can.BusABC, consumer_clock: Callable[[], float] | None = None):
        """``consumer_clock``: the clock the drives' heartbeat consumers run on (the wall clock
        for a rig in real time); None: the rig's SYNC time."""
        self.config = config
        self.bus = bus
        mech = config.mechanism
        self.plant = Plant(mech)
        self.substeps = max(1, round(config.period_s / self.plant.substep_s))  # nominal; see _integrate_period
        self.plant.substep_s = config.period_s / self.substeps
        self.sensors = Sensors(mech, config.sensors)
        self.state = self.plant.initial_state(config.q0_rad)
        self.drives = [self._make_drive(i, nid, line, consumer_clock) for i, (nid, line) in enumerate(zip(config.node_ids, mech.lines))]
        # Drives whose quirks run on the wall clock: polled whenever the rig is pumped.
        self._polled = [d for d in self.drives if getattr(d, "profile", None) is not None and d.profile.wall_clock]
        for i, d in enumerate(self.drives):  # a drive's own encoder resolution (0x608F:1)
            self.sensors.counts_per_rad[i] = d.config.encoder_counts_per_rev / (2.0 * math.pi)
        self.t_s = 0.0
        self.cycle = 0
        self.plant_failure: str | None = None  # set once the plant state went non-finite
        self.xi_applied = np.zeros(mech.k)
        self.dropped_frames = 0
        self._held: list[tuple[int, can.Message]] = []
        self._rng = {id(f): random.Random(f.seed) for f in config.bus_faults}
        self.on_cycle: Callable[[], None] | None = None  # e.g. a logger draining a sniffer bus
        self.lock = threading.Lock()  # for real-time serving from another thread
        self.defer_sync_output = False  # lockstep across processes (see the module docstring)
        self._deferred: list[can.Message] | None = None
        # COB-ID -> (drives that act on it, the others: they only count it); rebuilt
        # lazily when a drive's communication parameters change
        self._routes: dict[int, tuple[tuple[EmulatedDrive, ...], tuple[EmulatedDrive, ...]]] = {}
        for d in self.drives:
            d.on_cob_ids_changed = self._routes.clear
        self._update_encoders()
        for d in self.drives:
            d.start(0.0)

    def _make_drive(self, i: int, nid: int, line, consumer_clock):
        config = self.config
        kwargs = dict(
            node_id=nid, rated_torque_nm=line.rated_torque_nm, max_torque_nm=line.max_torque_nm,
            torque_bandwidth_hz=config.torque_bandwidth_hz, torque_slew_nm_per_s=config.torque_slew_nm_per_s,
            encoder_counts_per_rev=line.encoder_counts_per_rev, heartbeat_producer_ms=config.heartbeat_producer_ms,
        )  # fmt: skip
        send = self._send if config.bus_faults else self._emit  # no bus fault: nothing to filter
        if config.profiles is None:
            return EmulatedDrive(DriveConfig(**kwargs), send, consumer_clock)
        from redundant_hil.drive.profiles import ProfiledDrive, config_for

        profile = config.profiles[i]
        return ProfiledDrive(config_for(profile, **kwargs), send, profile, consumer_clock)

    # -- bus side --------------------------------------------------------------
    def _active(self, kind: str) -> BusFault | None:
        for f in self.config.bus_faults:
            if f.kind == kind and f.at_s <= self.t_s < f.at_s + f.duration_s:
                return f
        return None

    def _send(self, msg: can.Message) -> None:
        if not self.config.bus_faults:
            self._emit(msg)
            return
        if self._active("loss_burst") is not None:
            self.dropped_frames += 1
            return
        if self._is_tpdo(msg):
            lossy = self._active("random_loss")
            if lossy is not None and self._rng[id(lossy)].random() < lossy.probability:
                self.dropped_frames += 1
                return
            delay = self._active("delay")
            if delay is not None:
                self._held.append((self.cycle + delay.delay_cycles, msg))
                return
        self._emit(msg)

    def _is_tpdo(self, msg: can.Message) -> bool:
        return 0x180 <= msg.arbitration_id < 0x580 and msg.arbitration_id & 0x7F in self.config.node_ids

    def _emit(self, msg: can.Message) -> None:
        if self._deferred is not None:
            self._deferred.append(msg)
        else:
            self.bus.send(msg)

    def _flush_deferred(self) -> None:
        frames, self._deferred = self._deferred, None
        for m in [m for m in frames if not self._is_tpdo(m)] + [m for m in frames if self._is_tpdo(m)]:
            self.bus.send(m)

    def handle(self, msg: can.Message) -> None:
        lost = bool(self.config.bus_faults) and self._active("loss_burst") is not None
        if lost:
            self.dropped_frames += 1
        if msg.arbitration_id == cia301.COB_SYNC and not msg.is_extended_id:
            # Physical time goes on even when the drives do not hear the SYNC.
            self._on_sync(msg, deliver=not lost)
            return
        if lost:
            return
        now_s = self.t_s
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
            for d in self.drives:
                d.on_message(msg, now_s)
            return
        cob = msg.arbitration_id
        route = self._routes.get(cob)
        if route is None:
            route = self._routes[cob] = self._route(cob)
        handlers, others = route
        for d in handlers:
            d.on_message(msg, now_s)
        for d in others:
            d.on_frame_for_others(now_s)

    def _route(self, cob: int) -> tuple[tuple[EmulatedDrive, ...], tuple[EmulatedDrive, ...]]:
        """Which drives act on a standard data frame of this COB-ID (in rig order), which
        only count it: a drive decodes only its own frames and the broadcasts."""
        handlers = tuple(d for d in self.drives if cob in d.cob_ids_handled)
        return handlers, tuple(d for d in self.drives if d not in handlers)

    def pump(self) -> None:
        """Handle every frame waiting on the bus (lockstep: the supervisor calls this)."""
        self.poll_drives()
        while True:
            msg = self.bus.recv(0.0)
            if msg is None:
                return
            self.handle(msg)

    def poll_drives(self) -> None:
        """What is due on the wall clock in drives with a profile's timed quirks (drive.profiles)."""
        for d in self._polled:
            d.poll()

    def serve(self, stop: threading.Event, poll_s: float = 0.05) -> None:
        """Real time / other process: block on the bus and handle frames until ``stop``."""
        while not stop.is_set():
            self.poll_drives()
            msg = self.bus.recv(0.001 if self._polled else poll_s)
            if msg is not None:
                self.handle(msg)

    # -- the master's absence ------------------------------------------------------
    @property
    def powered_drives(self) -> int:
        """Drives whose power stage is on (OPERATION ENABLED, quick stop or fault reaction active)."""
        return sum(1 for d in self.drives if d.state in _POWERED_STATES)

    def master_silence_limit_s(self, floor_s: float) -> float:
        """How long the master may be silent on the wall clock: the drives' longest heartbeat
        consumer time, at least ``floor_s``."""
        return max([floor_s] + [d.heartbeat_consumer_s for d in self.drives])

    def master_lost(self) -> int:
        """A watchdog found the master silent: every drive with an armed consumer reacts as on
        a consumer timeout (EMCY 0x8130, 0x6007). Returns how many reacted."""
        return sum(1 for d in self.drives if d.master_lost())

    def check_heartbeats(self) -> None:
        """The drives' heartbeat consumers between SYNCs (drives with a consumer clock)."""
        for d in self.drives:
            d.check_heartbeats()

    def free_period(self) -> None:
        """One period of physical time with no SYNC (the master is gone): the drives' torque
        loops and reactions and the plant go on; no TPDO is sampled."""
        self._sync_period(None, deliver=False)

    # -- physics ---------------------------------------------------------------
    def _on_sync(self, msg: can.Message, deliver: bool = True) -> None:
        if self.defer_sync_output:
            self._deferred = []
            try:
                self._sync_period(msg, deliver)
            finally:
                self._flush_deferred()
        else:
            self._sync_period(msg, deliver)
        if self.on_cycle is not None:
            self.on_cycle()

    def _sync_period(self, msg: can.Message, deliver: bool) -> None:
        if deliver:
            for d in self.drives:
                d.on_message(msg, self.t_s)  # TPDOs sampled now; targets become effective
        if self._held:
            due = [m for c, m in self._held if c <= self.cycle]
            self._held = [(c, m) for c, m in self._held if c > self.cycle]
            for m in due:
                self._emit(m)
        self._integrate_period()
        self.cycle += 1
        self.t_s = self.cycle * self.config.period_s
        for d in self.drives:
            d.tick(self.t_s)

    def _integrate_period(self) -> None:
        # A torque loop does not depend on the plant state, so each drive first produces
        # its torques for every sub-step of the period (one call per drive), then the
        # plant integrates the whole period in one call (one compiled kernel call on the
        # fast path) with row s of xi_rows_nm applied during sub-step s.
        # More sub-steps where the pose makes the mesh modes stiff (Plant.substeps_for).
        substeps = self.plant.substeps_for(self.state.q, self.config.period_s)
        dt_s = self.config.period_s / substeps
        xi_rows_nm = np.empty((substeps, len(self.drives)))
        for i, d in enumerate(self.drives):
            d.advance_period_into(xi_rows_nm[:, i], dt_s)
        self.xi_applied = xi_rows_nm[-1].copy()
        if self.plant_failure is not None:
            return  # the plant stands at its last state; the drives' torque loops run on
        tau_ext = None if self.config.load is None else np.asarray(self.config.load(self.t_s), float)
        self.plant.step_period(self.state, xi_rows_nm, tau_ext, dt_s)
        st = self.state
        # Sums over lists: for a few elements Python's sum costs a fifth of numpy's reduction.
        if not math.isfinite(sum(st.q.tolist()) + sum(st.qd.tolist()) + sum(st.phi.tolist()) + sum(st.phid.tolist())):
            self._plant_failed()
            return
        self._update_encoders()

    def _plant_failed(self) -> None:
        """The plant state went non-finite (a load or a gain beyond the model): it stops
        there, and every drive sees its encoder fail (EMCY 0x7305, fault reaction: no torque)."""
        st = self.state
        self.plant_failure = (f"plant state not finite after t = {self.t_s:.4f} s: q = {st.q.tolist()}, "
                              f"motor angles = {st.phi.tolist()} (load {None if self.config.load is None else np.asarray(self.config.load(self.t_s)).tolist()} N m)")
        for d in self.drives:
            d.inject_fault("internal", code=ErrorCode.INCREMENTAL_SENSOR_1)

    def _update_encoders(self) -> None:
        for d, counts in zip(self.drives, self.sensors.motor_counts(self.state).tolist()):
            d.set_encoder(counts)

    def warm_up(self) -> None:
        """Run the plant once on a scratch copy of the state (compiles or loads a JIT kernel,
        fills caches), so that the first SYNC is answered as promptly as the others; the
        rig's own state is untouched. For a rig serving another process."""
        scratch = copy.deepcopy(self.state)
        self.plant.step_period(scratch, np.zeros((self.substeps, len(self.drives))))

    # -- faults ----------------------------------------------------------------
    def inject(self, line: int, kind: str, at_s: float, **params) -> None:
        self.drives[line].inject_fault(kind, at_s=at_s, **params)
