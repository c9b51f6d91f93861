"""The supervisor: CANopen master + tracking + allocation + FDIR + mode manager.

It sees the machine only through CAN frames (TPDO: statusword, torque actual,
motor position; EMCY; heartbeat) and its own model copy of the mechanism.

Per cycle (``step``, after ``master.send_sync()`` and ``master.collect()``):
measure -> detect/isolate -> react -> estimate q -> control -> allocate ->
verify -> send RPDOs. Modes: REDUNDANT -> DEGRADED -> SAFE_STOP, each change an
event with time, cause and actuator. The detectors (supervisor/detection.py) and the
reaction to a failure (supervisor/reaction.py) are parts of the class in modules of their own.

The per-cycle code counts the lines of a mask with ``np.count_nonzero``: on arrays of
2..6 lines, ``.sum()`` and ``.any()`` cost ~0.7 µs of Python wrapper each, 0.2 µs for it.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from redundant_hil.mechanism import DiagonalInertia, LinearTransmission, Mechanism, MechanismError, Planar2R
from redundant_hil.mechanism.body_terms import pack_body
from redundant_hil.protocol import cia402, pdo, units

from . import line_kernels, patterns
from .detection import LineDetection, torque_loss_text
from .modes import DEGRADED, REDUNDANT, SAFE_STOP, ModeEvent  # noqa: F401 (named here for the package's users)
from .reaction import Reaction
from .patterns import PlannedMotion
from .allocation import STATUS_NOT_ALLOCATABLE, STATUS_SATURATED, TorqueAllocator
from .control import JointTracker, Trajectory
from .fdir import (DETECTOR_LIMITS, FRICTION_SMOOTHING_RAD_S, FROZEN_CYCLES, FROZEN_MOTION_COUNTS, FROZEN_OVER_CYCLES, LINE_STATE_ROWS,
                   STUCK_CYCLES, Detection, FdirConfig, MomentumObserver, SilenceDetector, TorqueLagModel, TorqueLossBounds,
                   TpdoTiming)
from .jit import compiled_lazily
from .master import CanopenMaster, MasterConfig
from .stops import LinkLost, require_finite
from . import small_linalg

STARTUP_S = 0.2  # hold the start pose while the preload builds up; the trajectory's t = 0 is here
CW_ENABLE = cia402.CMD_ENABLE_OPERATION
CW_QUICK_STOP = cia402.CMD_QUICK_STOP
DEVICE_ERROR_CLASSES = range(0x2, 0x8)  # EMCY classes that mean the drive itself failed
_FAULT_STATES = (cia402.State402.FAULT, cia402.State402.FAULT_REACTION_ACTIVE)
# A torque computed from the TPDOs sampled at SYNC k becomes effective at SYNC k + 1 and is held
# until SYNC k + 2: on average it acts 1.5 periods after the measurement. With a pose-dependent
# A(q) the allocation is made for that pose: the internal preload (A xi = 0) is a wrench of
# d(A xi)/dq times the pose error, and near a folded leg of the 3-RRR on Mao's arc that
# geometric stiffness reaches ~950 /s^2 (per unit inertia) -- more than kp; allocated at the
# 3 ms old pose, the arc diverged in closed loop.
COMMAND_DELAY_PERIODS = 1.5


@compiled_lazily
def low_pass_step(x, x_rate, target, w, dt):
    """One explicit step of x'' = w^2 (target - x) - 2 w x' (critically damped, corner w
    rad/s), x and x_rate updated in place."""
    x_rate += (w * w * (target - x) - 2.0 * w * x_rate) * dt
    x += x_rate * dt


class SetpointViolation(AssertionError):
    """A setpoint about to be sent violates a sign or limit constraint: a bug."""


@dataclass(frozen=True)
class SupervisorConfig:
    model: Mechanism  # the supervisor's own copy (may carry parameter errors)
    node_ids: tuple[int, ...]
    trajectory: Trajectory
    kp_per_s2: tuple[float, ...]
    kd_per_s: tuple[float, ...]
    ki_per_s3: tuple[float, ...] | None = None  # integral action, off by default
    period_s: float = 1e-3
    preload_margin_nm: float = 0.01
    drive_torque_bandwidth_hz: float = 500.0
    startup_s: float = STARTUP_S
    brake_s: float = 0.3  # safe stop: brake with what is left before quick-stopping all
    degraded_gain_scale: float = 0.3  # softer tracking while degraded but still redundant
    # Non-redundant (n bidirectional lines left): track on the deviation from the reference
    # low-passed at this corner, far below the rotor-on-mesh mode (sqrt(k / J_m) ~ 112 Hz
    # for the servo line) that the open meshes ring at and the motor encoders see, with
    # the loop bandwidth scaled to stay well below the corner, and the motor friction fed
    # forward. See README, FDIR.
    non_redundant_gain_scale: float = 0.5
    non_redundant_filter_hz: float = 6.0
    fdir: FdirConfig = field(default_factory=FdirConfig)
    # Feedforward of a *known* process load (a machining controller knows its planned
    # cutting force): t_s (supervisor clock) -> the generalized wrench the drives must
    # add to hold it (the negative of the load acting on the machine). It enters the
    # allocated wrench, so the sign-constrained allocation accounts for it, and the
    # momentum observer's balance. None (default): loads are unknown disturbances.
    planned_load: Callable[[float], np.ndarray] | None = None
    # Sign-pattern choice after a failure that leaves spare lines: planned motion this far
    # ahead (one circle of the shipped scenarios), sampled at this many points.
    pattern_horizon_s: float = 1.0
    pattern_points: int = 50
    pattern_headroom: float = 0.7  # fraction of max torque the plan may use; the rest is for feedback
    # No TPDO from any healthy drive on this many consecutive SYNCs: the rig or the bus is
    # gone (every drive at once is not one actuator failure): SAFE_STOP, no drive isolated,
    # and the run ends (LinkLost). None: one more than fdir.max_tpdo_age_syncs -- a latency
    # that all drives share starts with that many silent SYNCs and is tolerated up to there.
    link_lost_syncs: int | None = None
    # Type-I (leg) singularity: stop under control when the smallest leg index
    # (ParallelTransmission.leg_singularity: |sin| of a 3-RRR elbow, a 3-RPR leg length
    # over the link length) of the estimate falls below this; a plan that goes below it
    # is refused at boot. Mao's arc reaches 0.049 on leg 2 of both machines.
    min_leg_index: float = 0.02


class CycleTimes:
    """Compute time per cycle in a fixed ring of the most recent samples (memory does
    not grow with run length), plus count and maximum over the whole run."""

    def __init__(self, capacity: int = 1 << 16):
        self._ring = np.zeros(capacity)
        self.count = 0
        self.max_s = 0.0
        self.last_s = 0.0

    def add(self, seconds: float) -> None:
        self._ring[self.count % self._ring.size] = seconds
        self.count += 1
        self.max_s = max(self.max_s, seconds)
        self.last_s = seconds

    def samples(self) -> np.ndarray:
        """The stored samples, oldest first."""
        n, cap = self.count, self._ring.size
        if n <= cap:
            return self._ring[:n].copy()
        i = n % cap
        return np.concatenate([self._ring[i:], self._ring[:i]])


class Supervisor(LineDetection, Reaction):
    def __init__(self, master: CanopenMaster, config: SupervisorConfig):
        if not 0.0 < 2 * math.pi * config.non_redundant_filter_hz * config.period_s <= 0.5:
            # The filter is integrated explicitly once per period: keep w T small.
            raise ValueError(f"non_redundant_filter_hz = {config.non_redundant_filter_hz}: expected 0 < 2 pi f T <= 0.5 at period_s = {config.period_s}")
        self.master = master
        self.config = config
        model = config.model
        self.model = model
        self.n, self.k = model.n, model.k
        self.nodes = list(config.node_ids)
        self.sense = model.array("preload_sense").astype(int)
        self.max_torque = model.array("max_torque_nm")
        self._max_torque_checked = (self.max_torque * (1 + 1e-12)).tolist()  # _verify's bound, rounding allowed
        self._mean_max_torque_nm = float(np.mean(self.max_torque))
        self.counts_per_rad = model.array("encoder_counts_per_rev") / (2 * math.pi)
        self.half_gap = model.array("clearance_rad") / 2
        self.stiffness = model.array("stiffness_nm_per_rad")
        self._row_scale = np.asarray(getattr(model.transmission, "conditioning_row_scale", np.ones(self.n)), float)
        self._gauss_newton_steps = 1 if isinstance(model.transmission, LinearTransmission) else 2
        self._pose_dependent = not isinstance(model.transmission, LinearTransmission)
        self._pinv: dict[bytes, np.ndarray] = {}  # constant A: pseudo-inverse per line set
        self._torque_quantum_nm = np.zeros(self.k)  # one TPDO count of 0x6077 per line, known after boot
        self._a_norm = float(np.linalg.norm(model.structure_matrix(), 2))
        self.viscous = model.array("viscous_friction_nms_per_rad")
        self.coulomb = model.array("coulomb_friction_nm")
        self.allocator = TorqueAllocator(
            n=self.n, k=self.k, sense=self.sense, preload_nm=config.preload_margin_nm, max_torque_nm=self.max_torque,
            period_s=config.period_s,
        )  # fmt: skip
        self.tracker = JointTracker(model, config.kp_per_s2, config.kd_per_s, config.ki_per_s3, config.period_s)
        # Both tracking laws in one compiled call (line_kernels.tracking_torque) where it covers
        # the machine: a constant A, a body it knows, no integral action. One kernel for both
        # keeps the non-redundant law's code warm for the failure that first needs it.
        self._law_body = None
        if (line_kernels.kernels_selected() and isinstance(model.transmission, LinearTransmission)
                and isinstance(model.body, (Planar2R, DiagonalInertia)) and not self.tracker.has_integral):
            self._law_body = (*pack_body(model.body, model.n), model.constant_rotor_inertia_kgm2)
        # The torque-loss detector's numbers in one compiled call (detection.py, fdir.torque_loss_step).
        self._loss_kernel = line_kernels.kernels_selected()
        self._no_friction = np.zeros(self.k)  # the redundant law feeds no friction forward (the preload hides it)
        self._a_constant = model.structure_matrix() if self._law_body is not None else None
        self.healthy = np.ones(self.k, bool)
        self.bidirectional = self.sense == 0  # torque window open both ways (set over SDO)
        self._window_changing: dict[int, int] = {}  # line -> cycles its torque is not judged once its new window is confirmed
        self._pattern_search_s = -math.inf  # last sign-pattern search (rate limit while saturated)
        self._booted = False
        self.trajectory = config.trajectory  # re-timed (patterns.SlowedDown) by a failure plan
        self.failure_plans: dict = {}  # line -> patterns.FailurePlan, made at boot
        self._remainder_conditioning: dict = {}  # line -> sigma ratio of the rest, made at boot (constant A)
        self._line_reactions: dict = {}  # line -> reaction.LineReaction to its loss from the boot state, made at boot
        self._legs = getattr(model.transmission, "leg_singularity", None)
        self.mode = REDUNDANT if self.k > self.n else DEGRADED
        self.events: list[ModeEvent] = [ModeEvent(0.0, self.mode, "start", None, None)]
        self.detections: list[Detection] = []
        self.on_event: Callable[[ModeEvent], None] | None = None
        fd = config.fdir
        self.silence = SilenceDetector(self.k, fd.silent_cycles, fd.silent_false_alarm_per_cycle, fd.silent_prior_cycles,
                                       fd.silent_max_cycles)
        # A powered drive answers a liveness probe within this many SYNCs (in real time, within
        # waits.probe_answer_s on the wall clock too).
        self._probe_answer_cycles = fd.probe_answer_cycles if not master.config.realtime else \
            max(fd.probe_answer_cycles, math.ceil(master.config.waits.probe_answer_s / config.period_s - 1e-9))
        self.lag = TorqueLagModel(self.k, config.drive_torque_bandwidth_hz, config.period_s, fd.tpdo_age_range_syncs)
        self.timing = TpdoTiming(fd)
        self._tpdos_received = [0] * self.k  # per line, at the last cycle (or boot)
        self.link_lost_syncs = config.link_lost_syncs or fd.max_tpdo_age_syncs + 1
        self._silent_syncs = 0  # consecutive SYNCs with no TPDO from any healthy drive
        self._last_alive_s = -math.inf  # master clock (wall) of the last cycle with one
        self.observer = MomentumObserver(self.n, fd.observer_gain_per_s, config.period_s)
        # Debounce state of the torque-stuck and encoder-frozen detectors (fdir.update_line_detectors),
        # and named views of its rows.
        self._line_state = np.zeros((LINE_STATE_ROWS, self.k))
        self.stuck_count = self._line_state[STUCK_CYCLES]
        self.frozen_count = self._line_state[FROZEN_CYCLES]
        self.frozen_motion = self._line_state[FROZEN_MOTION_COUNTS]  # counts the prediction is off the still encoder (less its bias)
        self.frozen_over = self._line_state[FROZEN_OVER_CYCLES]
        self._detector_limits = np.array([fd.torque_stuck_quanta, fd.torque_stuck_step_fraction, fd.torque_stuck_cycles,
                                          fd.frozen_cycles, fd.frozen_counts, fd.tpdo_age_margin, fd.tpdo_age_max_acquire_cycles,
                                          fd.frozen_sigmas, fd.frozen_confirm_cycles, fd.frozen_noise_cycles, 0.0], float)
        assert self._detector_limits.size == DETECTOR_LIMITS
        self._no_prediction = np.full(self.k, np.nan)
        self._phi_from_others = self._no_prediction  # this cycle's leave-one-out motor angles (detection.py)
        self._torque_loss_text = torque_loss_text(self.n)
        self.residual_count = 0  # torque-loss debounce: cycles the residual has fitted residual_line's loss
        self.residual_over_bound = 0  # ... of them, the last ones in a row over the model-error bound
        self.residual_line = -1
        self.loss_bounds = TorqueLossBounds(self.k, fd, config.period_s, self._pose_dependent)
        self.unexplained_residual_cycles = 0  # residuals that no lost line explains (unmodelled loads)
        self.device_faults: dict[int, str] = {}
        self._applied_by_failed = np.zeros(self.k, bool)  # failed lines whose reported torque still acts
        master.on_emcy = self._on_emcy
        # Cyclic state.
        self.t_s = 0.0
        self.phi = np.zeros(self.k)
        self.counts = np.zeros(self.k, np.int64)  # motor encoder counts of the latest TPDO per line
        self.torque_actual = np.zeros(self.k)
        self._delta = np.zeros(self.k)
        self.xi_cmd = np.zeros(self.k)
        # Start of the trajectory = the pose the machine is homed at: the initial guess of
        # the (possibly nonlinear) joint estimate.
        self.q = np.array(config.trajectory.sample(0.0)[0], float)
        self.qd = np.zeros(self.n)
        self.q_ref = np.zeros(self.n)
        self.tau = np.zeros(self.n)
        self._no_load = np.zeros(self.n)  # planned load when none is configured
        self.bounds = (np.zeros(self.k), np.zeros(self.k))
        self.last_allocation = None
        self.overruns = 0
        self.compute_times = CycleTimes()
        self.wrong_sign_setpoints = 0
        self.safe_stop_since: float | None = None
        self._started = False
        self._q_measured = np.zeros(self.n)
        self._q_measured_s: float | None = None
        self.q_filtered = self.q.copy()  # the low-passed joint estimate and its rate
        self.qd_filtered = np.zeros(self.n)
        self.deviation_filtered = np.zeros(self.n)  # low-passed q - q_ref and its rate
        self.deviation_rate_filtered = np.zeros(self.n)

    # -- boot --------------------------------------------------------------------
    def boot(self) -> None:
        if self._pose_dependent and self.k > self.n:
            # The sign pattern is chosen per trajectory: the planned motion (and planned
            # load) decides, before the first preload is applied; no feasible pattern on
            # the plan = refused at the start (SAFE_STOP with the cause), never driven.
            end = getattr(self.config.trajectory, "end_s", None)
            self._choose_sign_pattern("planned trajectory", horizon_s=end)
            legs = patterns.planned_motion(self, end).leg_index
            if self.mode != SAFE_STOP and self._legs is not None and np.min(legs) < self.config.min_leg_index:
                self._enter_safe_stop(None, "leg singularity ahead", f"the plan brings a leg to index {np.min(legs):.3f} "
                                      f"(type-I singularity at 0), below min_leg_index = {self.config.min_leg_index}")
        if self.k - self.n >= 2 and self.mode != SAFE_STOP:
            # Every single failure's reaction decided now, not in the cycle (patterns.failure_plans).
            self.failure_plans = patterns.failure_plans(self)
        self._prepare_reactions()
        self._rehearse_reactions()  # before the drives are enabled: no cycle waits for it
        windows, maxima, cpr = {}, {}, {}
        for i, nid in enumerate(self.nodes):
            line = self.model.lines[i]
            windows[nid] = self._window_nm(i)
            maxima[nid] = line.max_torque_nm
            cpr[nid] = line.encoder_counts_per_rev
        self.master.boot(windows, maxima, cpr)
        # The drives' own encoder resolution (0x608F), as the boot read it.
        self.counts_per_rad = np.array([self.master.links[nid].counts_per_rev for nid in self.nodes], float) / (2 * math.pi)
        self._torque_quantum_nm = np.array([units.permille_to_torque_nm(1, self.master.links[nid].rated_torque_nm) for nid in self.nodes])
        self._tpdos_received = [self.master.links[nid].tpdos_received for nid in self.nodes]
        for nid, line in zip(self.nodes, self.model.lines):  # every window a reaction can send: (0, m), (m, 0), (m, m)
            m = line.max_torque_nm
            for window in ((0.0, m), (m, 0.0), (m, m)):
                self.master.prepare_torque_window(nid, *window)
        self._booted = True
        self._ready_line_reactions()

    @property
    def booted(self) -> bool:
        return self._booted

    def is_still(self, speed_rad_s: float) -> bool:
        """Every joint speed estimate below ``speed_rad_s``."""
        return float(np.max(np.abs(self.qd))) < speed_rad_s

    def warm_up(self) -> None:
        """Run a start-up cycle and a tracking cycle of a scratch copy, on a bus of its own
        with made-up TPDOs at the start pose, so that every compiled kernel of the cycle is
        compiled or loaded from its cache now, before the drives are enabled and their
        heartbeat consumers armed: loading them in the first real cycles stalls those by
        30-60 ms each (150-265 ms in all), longer than a 50 ms consumer time."""
        with _ScratchCopy(self) as scratch:
            for c in (1, scratch.tracking, scratch.tracking + 1):  # start-up; tracking; the detectors once started
                scratch.cycle(c)
        # The torque-loss candidate (column fit, parity check) runs only once a residual clears its floor.
        self._loss_fit(np.ones(self.n), self.model.structure_matrix(self.q))

    def _rehearse_reactions(self) -> None:
        """Once per line, on a scratch copy that has this boot's plans: the line falls silent,
        is isolated and reacted to, and two cycles follow -- so that no reaction in the run is
        the first run of its code (Python's first pass through a code path takes 3-4x as long
        as the next one: 35-45 instead of 10-14 us for arm2's two torque windows)."""
        for j in range(self.k):
            with _ScratchCopy(self, booted=True) as scratch:
                c = scratch.tracking
                while scratch.sv.healthy[j] and c < scratch.tracking + 2 * self.silence.max_cycles:
                    scratch.cycle(c, silent=j)
                    c += 1
                for c in range(c, c + 2):
                    scratch.cycle(c, silent=j)

    def _send_window(self, i: int, frames: tuple | None = None) -> None:
        """Line i's torque window (0x60E0/0x60E1) over SDO, not waited for in the cycle
        (``CanopenMaster.queue_torque_window``); before boot, boot sends them all.
        ``frames``: the window's SDO frames where a reaction made ready has them."""
        if not self._booted:
            return
        # The write that opens goes first, ahead of this cycle's RPDO: the drive accepts the new
        # sign from this cycle on. A drive slower to take an SDO than its RPDO clamps it meanwhile:
        # its reported torque is not judged until the window is confirmed and its torque loop
        # has followed (WINDOW_HOLD_CYCLES).
        self._window_changing[i] = WINDOW_HOLD_CYCLES
        if frames is None:
            self.master.queue_torque_window(self.nodes[i], *self._window_nm(i))
        else:
            self.master.queue_window_frames(self.nodes[i], frames)

    def allocation_sense(self) -> np.ndarray:
        """The sign each line's setpoint must keep: its preload sense, 0 where bidirectional."""
        return np.where(self.bidirectional, 0, self.sense)

    def _follow_windows(self) -> None:
        """Count down the stuck-torque hold of lines whose new window the drive has confirmed."""
        for i in list(self._window_changing):
            if self.master.window_confirmed(self.nodes[i]):
                self._window_changing[i] -= 1
                if self._window_changing[i] <= 0:
                    del self._window_changing[i]

    def _window_nm(self, i: int) -> tuple[float, float]:
        """(negative limit, positive limit) magnitudes for line i's 0x60E1 / 0x60E0."""
        m = self.model.lines[i].max_torque_nm
        s = 0 if self.bidirectional[i] else self.sense[i]
        return (0.0 if s > 0 else m, 0.0 if s < 0 else m)

    # -- measurements ----------------------------------------------------------
    def _on_emcy(self, emcy, cycle: int) -> None:
        if not self._booted:
            return  # a fault from before the boot: the boot reports it and resets it (supervisor.boot)
        i = self.nodes.index(emcy.node_id)
        if (emcy.error_code >> 12) in DEVICE_ERROR_CLASSES and self.healthy[i]:
            self.device_faults[i] = f"EMCY 0x{emcy.error_code:04X}"

    def _measure(self) -> tuple[np.ndarray, np.ndarray, bool]:
        """Take this cycle's TPDOs: (which lines sent one in this cycle's window; which sent
        any since the last cycle, since a late TPDO too shows the drive alive; whether some
        came bunched, several from one drive since the last cycle: their timing is off)."""
        fresh = np.zeros(self.k, bool)
        alive = np.zeros(self.k, bool)
        late = False
        for i, nid in enumerate(self.nodes):
            link = self.master.links[nid]
            new = link.tpdos_received - self._tpdos_received[i]
            self._tpdos_received[i] = link.tpdos_received
            alive[i] = new > 0
            late = late or new > 1
            tp = link.last_tpdo
            if tp is None or not self.master.fresh(nid):
                continue
            fresh[i] = True
            self.counts[i] = tp.position_actual_counts
            # Floor-quantized counts: the shaft is somewhere in [c, c+1); take the middle.
            self.phi[i] = (tp.position_actual_counts + 0.5) / self.counts_per_rad[i]
            self.torque_actual[i] = units.permille_to_torque_nm(tp.torque_actual_permille, link.rated_torque_nm)
            state = cia402.decode_statusword(tp.statusword)
            if state in _FAULT_STATES and self.healthy[i]:
                self.device_faults.setdefault(i, f"statusword 0x{tp.statusword:04X} ({state.value})")
        return fresh, alive, late

    def _motor_friction_nm(self, phid: np.ndarray) -> np.ndarray:
        """The model's motor friction at motor speeds phid (Coulomb smoothed over
        FRICTION_SMOOTHING_RAD_S)."""
        return self.viscous * phid + self.coulomb * np.tanh(phid / FRICTION_SMOOTHING_RAD_S)

    def _mesh_torque_estimate(self, a: np.ndarray) -> np.ndarray:
        """Torque each healthy line hands to its mesh: reported motor torque less the
        model's motor friction."""
        return np.where(self.healthy, self.torque_actual - self._motor_friction_nm(a.T @ self.qd), 0.0)

    def _rotor_share_nm(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Torque each motor spends on its own rotor (inertia + friction) in the motion
        (q, qd, qdd): xi = mesh torque + this. With a pose-dependent A the rotors
        accelerate hard where a leg nears its stretched or folded pose (phi'' = A^T q'' + (dA/dt)^T q'),
        and a sign kept on xi alone would let the mesh torque reverse there."""
        phid, phidd = self.model.motor_rates(q, qd, qdd)
        return self.model.rotor_inertias_kgm2 * phidd + self._motor_friction_nm(phid)

    def _deflection_estimate(self) -> np.ndarray:
        """Expected mesh deflection from the reported torque (static mesh model)."""
        xi = self.torque_actual
        if not np.count_nonzero(self.bidirectional):  # every line on its preload flank
            return self.sense * (self.half_gap + np.abs(xi) / self.stiffness)
        # A bidirectional line crosses its gap when its torque reverses; blend the flank
        # smoothly (over +-10 mN m) so the joint estimate does not jump by b / ratio.
        return line_kernels.blended_deflection(xi, self.sense, self.bidirectional, self.half_gap, self.stiffness, 0.01)

    def _estimate_q(self, use: np.ndarray, q_guess: np.ndarray | None = None, steps: int | None = None) -> np.ndarray | None:
        """Joint estimate from the motor encoders of the lines in ``use``: least squares
        of h_use(q) = phi - delta (Gauss-Newton; one step is exact for a linear h)."""
        if np.count_nonzero(use) < self.n:
            return None
        target = self.phi - self._delta
        if not self._pose_dependent:
            # Constant A: the least-squares solve is one cached pseudo-inverse per line set.
            key = use.tobytes()
            pinv = self._pinv.get(key)
            if pinv is None:
                pinv = self._pinv[key] = np.linalg.pinv(self.model.structure_matrix()[:, use].T)
            return pinv @ target[use]
        try:
            return self.model.pose_from_motor_angles(target, use, self.q if q_guess is None else q_guess,
                                                     steps or self._gauss_newton_steps)
        except (MechanismError, np.linalg.LinAlgError):
            return None  # out of the model's reach, or the lines lost a direction: no estimate

    def _leave_one_out_phi(self, live: np.ndarray) -> np.ndarray:
        """For each live line, the motor angle (rad) that the *other* live lines predict
        (NaN where they do not span the joints): from one least-squares fit of all live
        lines, by the leave-one-out (PRESS) identity y_i - e_i / (1 - h_ii), instead of one
        fit per line. Linearised at the current estimate, as one Gauss-Newton step from it
        would be (exact for a constant A)."""
        target = self.phi - self._delta
        if self._pose_dependent:
            a, h = self.model.structure_and_phi(self.q)
            target = target - h
        else:
            a = self.model.structure_matrix()
        try:
            return self.phi - small_linalg.press_residuals(a, target, live)
        except np.linalg.LinAlgError:
            return np.full(self.k, np.nan)  # the live lines do not span the joints

    def conditioning(self, a: np.ndarray, lines: np.ndarray) -> float:
        """sigma_min / sigma_max of the healthy columns, rows made commensurate and
        columns normalised: how far the remaining lines are from losing a direction."""
        if np.count_nonzero(lines) < self.n:
            return 0.0
        lo, hi = small_linalg.gram_eigenvalue_range(a, lines, self._row_scale, True)
        return math.sqrt(max(lo, 0.0) / hi) if hi > 0.0 else 0.0

    # -- the plan ahead --------------------------------------------------------
    def planned_motion(self, horizon_s: float | None = None) -> PlannedMotion:
        """The planned motion ahead (``patterns.planned_motion``)."""
        return patterns.planned_motion(self, horizon_s)

    def pattern_margin(self, plan: PlannedMotion, senses) -> float:
        """A sign pattern's margin over a plan (``patterns.pattern_margin``)."""
        return patterns.pattern_margin(self, plan, senses)

    def _choose_sign_pattern(self, why: str, report_kept: bool = True, horizon_s: float | None = None) -> None:
        patterns.choose_sign_pattern(self, why, report_kept, horizon_s)

    # -- the cycle -------------------------------------------------------------
    def step(self) -> None:
        """One control cycle; call after ``master.send_sync()`` and ``master.collect()``."""
        t0 = time.perf_counter()
        cfg = self.config
        self.t_s = self.master.cycle * cfg.period_s
        fresh, alive, late = self._measure()
        if self._window_changing:
            self._follow_windows()
        self._check_link(alive)
        self._delta = self._deflection_estimate()  # once per cycle, from this cycle's torques
        # A measurement gap: every drive silent at once, or frames that arrive late in a bunch
        # -- the TPDOs' age may have changed (it grows across a SYNC with none, shrinks across
        # bunched ones). Frames lost at random leave the others' age as it was.
        silent = np.count_nonzero(self.healthy & ~fresh)
        gap = late or (silent >= 2 and silent == np.count_nonzero(self.healthy))
        age_before = self.timing.age_syncs
        found = self._detect(fresh, alive, gap)  # a gap restarts the TPDO-age acquisition
        self._stop_on_untrusted_timing()
        for det in found:
            if self.mode != SAFE_STOP:
                self._fail(det)
        timed = self.timing.taken
        age = self.timing.age_syncs
        if not timed or age != age_before:
            # A measurement gap, or TPDOs whose age is not known yet or just changed: restart
            # the momentum balance, and the velocity from two samples of known timing (it is
            # held meanwhile: a stalled rig or bus catching up can bring samples closer than
            # a period apart, and their torques may not tell).
            self.observer.reset()
            self._q_measured_s = None
        q_new = self._estimate_q(self.healthy & fresh)
        if q_new is not None:
            sampled_s = self.t_s - age * cfg.period_s  # when the drives sampled these TPDOs
            if self._q_measured_s is not None and sampled_s > self._q_measured_s:
                # Differentiate against the last *measured* q, not an extrapolation.
                qd_raw = (q_new - self._q_measured) / (sampled_s - self._q_measured_s)
                self.qd = 0.7 * self.qd + 0.3 * qd_raw
            if timed:
                self._q_measured, self._q_measured_s = q_new, sampled_s
            self.q = q_new + self.qd * (age * cfg.period_s) if age else q_new  # brought forward to this SYNC
        else:
            self.q = self.q + self.qd * cfg.period_s
        require_finite("joint estimate q", self.q)
        require_finite("joint speed estimate qd", self.qd)
        # The model at this cycle's estimate, once: structure matrix, inertia, bias.
        if self._law_body is None:
            a, m, bias = self.model.reflected_model(self.q, self.qd)
        else:  # the same, in one compiled call
            a = self._a_constant
            m, bias = line_kernels.reflected_inertia_bias(*self._law_body, self.q, self.qd)
        require_finite("model (A, M, bias) at the estimate", a, m, bias)
        self._a, self._m, self._bias = a, m, bias
        planned = self._no_load if cfg.planned_load is None else np.asarray(cfg.planned_load(self.t_s), float)
        if self.mode == REDUNDANT:  # the residual and its bounds serve the torque-loss detector alone, which needs redundancy
            for det in self._detect_torque_loss(a, m, bias, planned):
                if self.mode != SAFE_STOP:
                    self._fail(det)

        controlwords = [CW_ENABLE if h else CW_QUICK_STOP for h in self.healthy.tolist()]
        if self.mode == SAFE_STOP:
            xi = self._safe_stop_torque(a)
            if self.t_s - self.safe_stop_since >= cfg.brake_s:
                controlwords = [CW_QUICK_STOP] * self.k
                xi = np.zeros(self.k)
        else:
            t_traj = self.t_s - cfg.startup_s
            if t_traj < 0.0:
                # Start-up: ramp the internal preload (A xi = 0) so every rotor closes
                # its gap gently instead of hitting the flank; no tracking yet.
                self.q_ref = self.q.copy()
                self.tau = np.zeros(self.n)
                xi = self._allocate(self.tau, a) * (self.t_s / cfg.startup_s)
            else:
                self._started = True
                q_ref, qd_ref, qdd_ref = self.trajectory.sample(t_traj)
                self.q_ref = q_ref
                self._filter_deviation(q_ref, qd_ref)
                preload = None
                if self._non_redundant():
                    # Open meshes: track on the low-passed deviation at the softer bandwidth,
                    # with the model's motor friction fed forward (no preload hides it now).
                    # The model at the low-passed state too: taken at the estimate (which the
                    # rotor mode shakes) the tracking error after a failure grew by up to 1.6x
                    # (arm2 without m3, whose remainder is ill-conditioned).
                    self.tau = self._non_redundant_torque(a, q_ref, qd_ref, qdd_ref) + planned
                else:
                    # Softer only through bidirectional meshes (backlash in the loop); a degraded
                    # machine that is still redundant keeps every mesh closed and its full gains.
                    scale = cfg.degraded_gain_scale if np.count_nonzero(self.bidirectional & self.healthy) else 1.0
                    if self._pose_dependent:
                        # Model and allocation at the pose where this torque will act (see
                        # COMMAND_DELAY_PERIODS). The rotors' Coriolis terms through A(q) grow
                        # steeply near a folded leg and flip sign as it passes: at the filtered
                        # (lagging) velocity estimate they push the wrong way, so they take the
                        # planned velocity; taken at the reference *pose* their error grows with
                        # the tracking error (linearised: up to -1200 /s^2 against kp = 400 on
                        # the 6 s arc; measured 6.5 instead of 1.6 mrad there).
                        q_act = self.q + COMMAND_DELAY_PERIODS * cfg.period_s * qd_ref
                        a, m, bias = self.model.reflected_model(q_act, qd_ref)
                    if self._law_body is None:
                        self.tau = self.tracker.torque(self.q, self.qd, q_ref, qd_ref, qdd_ref, gain_scale=scale, m=m, bias=bias) + planned
                    else:  # the same operations, the model at the estimate made again in the kernel
                        self.tau = self._compiled_law(self.q, self.qd, q_ref, qd_ref, qdd_ref, scale, a, self._no_friction, self._no_friction) + planned
                    if self._pose_dependent:
                        # Keep the mesh torque xi - rotor share on the preload side, not only xi.
                        rotor = self._rotor_share_nm(q_act, qd_ref, self.tracker.accel)
                        preload = cfg.preload_margin_nm + np.maximum(0.0, self.sense * rotor)
                xi = self._allocate(self.tau - self._failed_lines_wrench(a, fresh), a, preload)
        require_finite("joint torque demand tau", self.tau)
        require_finite("torque setpoints xi", xi)
        self._verify(xi)
        self.xi_cmd = xi
        self.lag.command(xi)  # exactly 0 on failed lines (_verify)
        self.master.send_targets(list(zip(self.nodes, controlwords, xi.tolist())))
        self.compute_times.add(time.perf_counter() - t0)

    def _failed_lines_wrench(self, a: np.ndarray, fresh: np.ndarray) -> np.ndarray:
        """The wrench that failed lines still apply while their drives stop: a stuck or faulted
        drive applies the torque it reports (0x6077) until its quick stop or fault reaction has
        ramped it out (20-50 ms on a slow drive); the healthy lines take it into account. Lines
        lost silently or with a lying encoder are not trusted (their report is not the torque).
        One compiled call in every cycle, zero without a failure: ~0.7 us more than a numpy
        test would cost there, and the isolation cycle of a stuck torque finds it warm (a
        first call there cost ~10 us more)."""
        return line_kernels.failed_lines_wrench(a, self._applied_by_failed, fresh, self.torque_actual)

    def _check_link(self, alive: np.ndarray) -> None:
        """Every healthy drive silent for ``link_lost_syncs`` SYNCs in a row (in real time also
        for ``WaitBounds.link_lost_s`` of wall time): the rig or the bus is gone. SAFE_STOP on
        no drive, without the SDO of a brake (nobody would answer), and ``LinkLost`` ends the run."""
        master = self.master
        if np.count_nonzero(alive & self.healthy) or not np.count_nonzero(self.healthy):
            self._silent_syncs = 0
            self._last_alive_s = master.clock()
            return
        self._silent_syncs += 1
        if self._silent_syncs < self.link_lost_syncs:
            return
        if master.config.realtime and master.clock() - self._last_alive_s < master.config.waits.link_lost_s:
            return
        nodes = [nid for nid, h in zip(self.nodes, self.healthy.tolist()) if h]
        detail = f"no TPDO from any drive (nodes {', '.join(map(str, nodes))}) for {self._silent_syncs} SYNCs"
        self.safe_stop_since = self.t_s
        if self.mode != SAFE_STOP:
            self._set_mode(SAFE_STOP, "link lost", None, detail)
        raise LinkLost(detail)

    def _motor_friction_feedforward(self, a: np.ndarray, qd_ref: np.ndarray) -> np.ndarray:
        """Joint torque the model's motor friction takes at the reference velocity, for
        every rotor, failed ones too (a stopped drive's rotor is dragged along by its
        flank): at small demanded torques it is the main disturbance left (m3's Coulomb
        friction through 24 is 0.024 N m at the elbow)."""
        return line_kernels.friction_feedforward(a, qd_ref, self.viscous, self.coulomb, FRICTION_SMOOTHING_RAD_S)

    def _non_redundant_torque(self, a: np.ndarray, q_ref: np.ndarray, qd_ref: np.ndarray, qdd_ref: np.ndarray) -> np.ndarray:
        """The non-redundant law: computed torque on the low-passed state at the softer gains,
        plus the motor friction fed forward; one compiled call where it covers the machine."""
        scale = self.config.non_redundant_gain_scale
        if self._law_body is None:
            tau = self.tracker.torque(self.q_filtered, self.qd_filtered, q_ref, qd_ref, qdd_ref, gain_scale=scale)
            return tau + self._motor_friction_feedforward(a, qd_ref)
        return self._compiled_law(self.q_filtered, self.qd_filtered, q_ref, qd_ref, qdd_ref, scale, a, self.viscous, self.coulomb)

    def _compiled_law(self, q, qd, q_ref, qd_ref, qdd_ref, gain_scale: float, a, viscous, coulomb) -> np.ndarray:
        """Computed torque with the model at (q, qd), at ``gain_scale``, plus the friction of
        ``viscous`` / ``coulomb`` fed forward: one call of ``line_kernels.tracking_torque``."""
        kind, params, rotor = self._law_body
        kp, kd, _ = self.tracker.gains(gain_scale)
        tau, self.tracker.accel = line_kernels.tracking_torque(kind, params, rotor, kp, kd, q, qd, q_ref, qd_ref, qdd_ref, a,
                                                               viscous, coulomb, FRICTION_SMOOTHING_RAD_S)
        return tau

    def _non_redundant(self) -> bool:
        return self.mode == DEGRADED and np.count_nonzero(self.healthy) == self.n

    def _filter_deviation(self, q_ref: np.ndarray, qd_ref: np.ndarray) -> None:
        """Low-pass (2nd order, critically damped, ``non_redundant_filter_hz``) the
        deviation of the joint estimate from the reference, not the estimate itself: the
        reference motion passes without lag, the rotor mode (~112 Hz) that the open meshes
        excite and the encoders see is cut by (f_c / f)^2 before the derivative term.
        Run every cycle, so it is warm when a failure makes it the tracking input."""
        w = 2 * math.pi * self.config.non_redundant_filter_hz
        low_pass_step(self.deviation_filtered, self.deviation_rate_filtered, self.q - q_ref, w, self.config.period_s)
        self.q_filtered = q_ref + self.deviation_filtered
        self.qd_filtered = qd_ref + self.deviation_rate_filtered

    def _allocate(self, tau: np.ndarray, a: np.ndarray, preload_nm: np.ndarray | None = None) -> np.ndarray:
        if self._pose_dependent and self._started:
            c = self.conditioning(a, self.healthy)
            if c < self.config.fdir.min_conditioning:
                # A force-uncertainty pose (Mao ch. 3): never drive into it blindly.
                self._enter_safe_stop(None, f"near-singular pose: sigma_min/sigma_max = {c:.3f} at q = {np.round(self.q, 4).tolist()}")
                return self._safe_stop_torque(a)
            if self._legs is not None:
                legs = self._legs(self.q)
                if np.min(legs) < self.config.min_leg_index:
                    self._enter_safe_stop(None, "leg singularity", f"leg {int(np.argmin(legs)) + 1} at index {np.min(legs):.3f} (type-I singularity at 0) at q = {np.round(self.q, 4).tolist()}")
                    return self._safe_stop_torque(a)
        sense = self.allocation_sense()
        res = self.allocator.solve(tau, a, healthy=self.healthy, xi_prev=None, sense=sense, preload_nm=preload_nm)
        if (res.status == STATUS_SATURATED and self.mode == DEGRADED and np.count_nonzero(self.healthy) > self.n
                and self.t_s - self._pattern_search_s >= 0.1):
            # Still redundant, but this pattern cannot produce the demand: look again at the
            # planned motion from here (kept when it is only this cycle's feedback; switched,
            # or a controlled stop, when the plan itself needs it).
            self._choose_sign_pattern("sign-constrained demand saturated", report_kept=False)
            if self.mode == SAFE_STOP:
                return self._safe_stop_torque(a)
            sense = self.allocation_sense()
            res = self.allocator.solve(tau, a, healthy=self.healthy, xi_prev=None, sense=sense, preload_nm=preload_nm)
        self.last_allocation = res
        self.bounds = res.box_nm
        if res.status == STATUS_NOT_ALLOCATABLE:
            self._enter_safe_stop(None, "not allocatable: " + f"sigma_min/sigma_max = {res.sigma_min_ratio:.2e}")
            return self._safe_stop_torque(a)
        return np.asarray(res.xi, float)

    def _safe_stop_torque(self, a: np.ndarray) -> np.ndarray:
        """Brake the joints with whatever lines are healthy (least squares, bidirectional)."""
        self.q_ref = self.q.copy()
        tau = self.tracker.damping_torque(self.q, self.qd)
        self.tau = tau
        if not self.healthy.any():
            return np.zeros(self.k)
        res = self.allocator.solve(tau, a, healthy=self.healthy, sense=np.zeros(self.k, int))
        self.last_allocation = res
        self.bounds = res.box_nm
        return np.asarray(res.xi, float)

    def _verify(self, xi: np.ndarray) -> None:
        """Every setpoint inside its window and limits, and exactly zero on failed lines."""
        lines = zip(xi.tolist(), self.healthy.tolist(), self.bidirectional.tolist(), self.sense.tolist())
        for i, (x, healthy, bidirectional, sense) in enumerate(lines):
            if not abs(x) <= self._max_torque_checked[i]:  # also NaN
                raise SetpointViolation(f"line {i + 1}: setpoint {x!r} N m outside +-{self.max_torque[i]} N m")
            if not healthy and x != 0.0:
                raise SetpointViolation(f"line {i + 1} failed but its setpoint is {x} N m")
            if healthy and not bidirectional and sense * x < 0.0:
                self.wrong_sign_setpoints += 1
                raise SetpointViolation(f"line {i + 1}: setpoint {x} N m against its preload sense {sense:+d}")


# Cycles a line's reported torque is not judged after its drive confirmed a new torque window:
# the TPDO-age window (one SYNC either side) and the stuck debounce (2 cycles).
WINDOW_HOLD_CYCLES = 3


class _ScratchCopy:
    """A copy of a supervisor on a bus of its own (nobody listens), fed made-up TPDOs at the
    start pose: to run its code paths once before they count (``warm_up``,
    ``_rehearse_reactions``). ``booted``: with the original's sign pattern, failure plans and
    drive data, its torque windows sent (to nobody) as a booted supervisor's are."""

    def __init__(self, sv: Supervisor, booted: bool = False):
        import can

        cfg = sv.config
        self.bus = can.Bus(interface="virtual", channel=f"hil-scratch-{id(self)}", receive_own_messages=False)
        self.master = master = CanopenMaster(self.bus, MasterConfig(node_ids=tuple(sv.nodes), period_s=cfg.period_s))
        self.sv = scratch = Supervisor(master, cfg)
        rated = [line.rated_torque_nm for line in sv.model.lines]
        for nid, r in zip(sv.nodes, rated):
            master.links[nid].rated_torque_nm = r
        scratch._torque_quantum_nm = np.array([units.permille_to_torque_nm(1, r) for r in rated])
        self.counts = np.floor(sv.model.phi(scratch.q) * sv.counts_per_rad).astype(int).tolist()
        self.tracking = int(round(cfg.startup_s / cfg.period_s)) + 2
        if booted:
            scratch.sense = sv.sense.copy()
            scratch.failure_plans = sv.failure_plans
            scratch._prepare_reactions()
            scratch._booted = True
            scratch._ready_line_reactions()

    def cycle(self, c: int, silent: int | None = None) -> None:
        """Cycle ``c`` with every drive's TPDO at the start pose (none from line ``silent``)."""
        master = self.master
        master.cycle = c
        for i, (nid, count) in enumerate(zip(self.sv.nodes, self.counts)):
            if i == silent:
                continue
            link = master.links[nid]
            link.last_tpdo = pdo.Tpdo1(0x1237, 0, count)
            link.tpdo_cycle = c
            link.tpdos_received += 1
        self.sv.step()

    def __enter__(self) -> "_ScratchCopy":
        return self

    def __exit__(self, *exc) -> None:
        self.bus.shutdown()
