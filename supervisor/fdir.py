"""Fault detection and isolation from CAN measurements alone.

Detectors (each debounced, each names the actuator it isolates):

* ``silent``        TPDO missing on ``silent_cycles`` consecutive SYNCs (power loss), more
                    on a bus seen to lose frames (see ``SilenceDetector``).
                    If every drive misses the same SYNC the bus is suspected, not a
                    drive: it counts for none; each silent drive is probed (SDO 0x1001).
* ``drive_fault``   EMCY with a device error code (classes 0x2..0x7), or the
                    statusword fault bit, or a heartbeat/NMT state that is not
                    operational.
* ``torque_stuck``  reported torque actual (0x6077) departs from the commanded
                    torque passed through the drive's known torque-loop lag, at
                    the TPDO age the other lines agree on (see ``update_line_detectors``).
* ``encoder_frozen`` a motor encoder does not move for ``frozen_cycles`` while the
                    other lines (redundant: they alone determine q) say it has left
                    the frozen reading by more than their own prediction noise
                    allows (see ``update_line_detectors``).
* ``torque_loss``   generalized-momentum observer: r -> A f_actual - A xi_reported.
                    A line that silently delivers no torque leaves a residual along
                    -A_j xi_j; the line whose column explains r best, with the sign
                    of a loss, is isolated. Debounced over ``torque_cycles``.
"""
from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .jit import compiled_lazily, kernel_helper
from .modes import LazyText

FRICTION_SMOOTHING_RAD_S = 0.05  # Coulomb friction of the model taken as F_c tanh(w / this)


@dataclass(frozen=True)
class FdirConfig:
    silent_cycles: int = 3  # SYNCs without any TPDO of the drive, late ones included
    torque_stuck_quanta: float = 3.0  # threshold in units of 0x6077's resolution (1 per mille of rated torque) ...
    torque_stuck_step_fraction: float = 0.05  # ... plus this share of the last command step (slew-limited loops)
    torque_stuck_cycles: int = 2
    # TPDO age (see update_line_detectors), a latency common to the drives (a slow adapter, a
    # loaded host, a rig running behind): the oldest TPDOs the loop is closed on (older: a
    # controlled stop), and the oldest that the supervisor can recognise; after a measurement
    # gap, by how much (summed squared misfit, in units of the stuck threshold) one age must
    # fit better than every other before it is taken, and after how many cycles the best one
    # is taken anyway.
    max_tpdo_age_syncs: int = 4
    tpdo_age_range_syncs: int = 16
    tpdo_age_margin: float = 4.0
    tpdo_age_max_acquire_cycles: int = 50
    # After a measurement gap, cycles of steady timing (TPDO age taken, no gap) before the
    # comparison detectors (torque stuck, encoder frozen, torque loss) resume: the transient
    # of a stall is not a fault. Paused longer than max_unmonitored_s: a controlled stop.
    settle_cycles: int = 20
    max_unmonitored_s: float = 0.25
    frozen_cycles: int = 6
    # Encoder frozen (update_line_detectors): the other lines' prediction of a still encoder
    # must leave the frozen reading (less the prediction's running bias) by more than
    # max(frozen_counts, frozen_sigmas x its running standard deviation) on frozen_confirm_cycles
    # cycles in a row. The deviation is learnt per line over frozen_noise_cycles (exponential
    # window) from the start-up on, starting from frozen_counts: at a standstill the
    # prediction of arm2's m3 through 24 / 5.12 carries +-40 counts from the encoder noise
    # of m1 + m2 (0.5 counts x 4.7) and from their deflection estimates (a 5 % stiffness
    # error on 0.1 N m torque steps), so a fixed 30 counts falsely isolated m3 in ~6 % of
    # noisy start-ups.
    frozen_counts: float = 30.0
    frozen_sigmas: float = 8.0
    frozen_confirm_cycles: int = 3
    frozen_noise_cycles: float = 500.0
    # Silence: a bus that loses TPDOs at random (rate p per frame) silences a healthy drive
    # for n SYNCs in a row with probability p^n per cycle; n is raised above silent_cycles
    # until p^n <= silent_false_alarm_per_cycle, p the rate of lost frames seen so far (TPDOs
    # of one drive missing and then back: a drive that stays silent does not count), the
    # posterior mean (lost + 1) / (drive-cycles + silent_prior_cycles) from a clean bus, 1 in
    # silent_prior_cycles, as the prior; at most silent_max_cycles.
    # At 1 % loss: 5 SYNCs instead of 3 (p^3 = 1e-6 per drive-cycle would isolate a healthy
    # drive about once in 130 runs of arm2's 2.5 s).
    # A silent drive is also probed once per silent SYNC (an SDO upload of 0x1001,
    # CanopenMaster.probe): a powered drive answers within probe_answer_cycles (the emulated
    # one before its next TPDO; real time adds WaitBounds.probe_answer_s), and each probe left
    # unanswered counts as one more lost frame, the probe's path taken to lose frames as the
    # TPDOs do. At 1 % loss the 5 of p^5 <= 1e-9 are then 3 silent SYNCs and 2 unanswered
    # probes: 3 SYNCs, as on a clean bus.
    probe_answer_cycles: int = 1
    silent_false_alarm_per_cycle: float = 1e-9
    silent_prior_cycles: float = 1000.0
    silent_max_cycles: int = 8
    observer_gain_per_s: float = 100.0
    torque_residual_threshold: float = 0.25  # relative: |r| / |A| per unit line torque, see TorqueResidual
    torque_residual_floor: float = 0.008  # floor of the threshold, as a fraction of sigma_max(A) x mean max drive torque
    torque_cycles: int = 6  # debounce on top of the observer's own 10 ms filter (gain 100 /s)
    # Torque loss, decision rules beside the relative threshold and floor above
    # (Supervisor._detect_torque_loss): (1) the residual must exceed what an error of the
    # model's inertia and bias of model_error_bound (the +-5 % the model is specified to)
    # can leave, model_error_residual_factor x model_error_bound x the decayed peak (at the
    # observer's bandwidth) of |M qdd_cmd| + |bias| -- on the 3-RRR circle a 5 % inertia
    # error alone left 0.26 x that peak while the platform accelerates into the circle,
    # and fitted b2's column; (2) a loss takes the line's whole torque: the fitted torque
    # error must reach loss_fraction of the line's command seen through the observer's
    # bandwidth (the same lag), where the 3-RRR transient fitted only 20-45 %. With a
    # pose-dependent A(q) the residual also carries the error of A at the estimated pose and
    # the rotor terms through it (J_m (A^T qdd + dA^T qd), large near a folded leg): the
    # factor is model_error_residual_factor_pose_dependent there (0.26 x the peak measured on
    # the circle needs more than 7 x 0.05 = 0.35 of margin: 3 in 1000 seeds still fitted b2);
    # on a constant-A machine 7 keeps arm2's smallest loss (m3 at its 0.02 N m preload, 0.48 N m
    # at the elbow) within 20 ms, 10 would not (29 ms).
    model_error_bound: float = 0.05
    model_error_residual_factor: float = 7.0
    model_error_residual_factor_pose_dependent: float = 10.0
    loss_fraction: float = 0.4
    fit_tolerance: float = 0.35  # max relative misfit of r to one column
    min_conditioning: float = 0.1  # sigma_min / sigma_max of A(q) below which a pose-dependent machine stops (force-uncertainty pose)
    # sigma_min / sigma_max of the remaining columns after a failure below which degraded
    # tracking is refused: only near rank loss (arm2 without m3, 0.06, is tracked).
    min_remainder_conditioning: float = 0.02


class Detection(NamedTuple):
    """One isolation: the line, the detector (kind), the master cycle, why (for the operator,
    read as ``detail``). A named tuple: made in the isolation cycle, where a frozen dataclass
    costs several us; its text is formatted when read (``modes.LazyText``)."""
    line: int
    kind: str
    cycle: int
    reason: str | LazyText

    @property
    def detail(self) -> str:
        return str(self.reason)


class SilenceDetector:
    """Power loss: a drive's TPDOs missing on ``cycles`` consecutive SYNCs -- more on a bus
    that loses frames (decision rule at FdirConfig.silent_false_alarm_per_cycle): with the
    rate p of lost frames seen so far (``loss_rate``), ``cycles`` is raised to the least n
    with p^n <= the allowed false isolations per drive-cycle. Each liveness probe the drive
    left unanswered (``unanswered``) counts as one more lost frame, never below
    ``min_cycles`` silent SYNCs."""

    def __init__(self, k: int, cycles: int, false_alarm_per_cycle: float = 1e-9, prior_cycles: float = 1000.0,
                 max_cycles: int = 8):
        # Plain lists: k is a handful of lines, and this runs every cycle (numpy's per-call
        # cost on arrays this small is most of the work).
        self.missing = [0] * k  # consecutive silent SYNCs per line
        self.min_cycles = self.cycles = cycles
        self.max_cycles = max(cycles, max_cycles)
        self.log_false_alarm = math.log(false_alarm_per_cycle)
        self.prior_cycles = prior_cycles
        self.drive_cycles = 0  # healthy drive-cycles seen (not in bus gaps)
        self.lost = 0  # frames lost: a drive's TPDOs missing, then back
        self.bus_suspect_cycles = 0

    def loss_rate(self) -> float:
        """Per-frame loss rate seen (posterior mean from the clean-bus prior)."""
        return (self.lost + 1.0) / (self.drive_cycles + self.prior_cycles)

    def silent_lines(self) -> list[int]:
        """The lines silent on the last SYNC counted."""
        return [i for i, m in enumerate(self.missing) if m]

    def update(self, alive: np.ndarray, healthy: np.ndarray, unanswered: list[int] | None = None) -> list[int]:
        """``alive``: the lines that sent a TPDO since the last SYNC (late ones count);
        ``unanswered``: per line, the probes of its current silence that went unanswered."""
        alive_l, healthy_l, missing = alive.tolist(), healthy.tolist(), self.missing
        n_healthy = sum(healthy_l)
        missing_now = [h and not a for a, h in zip(alive_l, healthy_l)]
        silent = sum(missing_now)
        if not silent and not any(missing):  # the common cycle: every healthy drive answered, as before
            self.drive_cycles += n_healthy
            return []
        back = sum(m for m, a in zip(missing, alive_l) if a)
        if back:  # lost frames, the drive alive: raise the count needed
            self.lost += back
            p = min(self.loss_rate(), 0.5)
            self.cycles = min(self.max_cycles, max(self.min_cycles, math.ceil(self.log_false_alarm / math.log(p) - 1e-9)))
        if not silent:
            self.drive_cycles += n_healthy
            self.missing = [0] * len(missing)
            return []
        if silent >= 2:
            # Several drives silent on the same SYNC. Every drive silent: the bus, not an
            # actuator -- it counts for none. Some drive answered: it counts for each silent
            # line (a dead drive's silence and another's lost TPDO meet on one SYNC in about
            # 2 % of power losses at 1 % loss); a powered drive among them answers its probe,
            # so its count stays below ``cycles`` on a lossy bus.
            self.bus_suspect_cycles += 1
            if silent == n_healthy:
                return []
        self.drive_cycles += n_healthy
        self.missing = missing = [m + 1 if now else 0 for now, m in zip(missing_now, missing)]
        extra = unanswered or [0] * len(missing)
        return [i for i, (m, u) in enumerate(zip(missing, extra)) if m >= self.min_cycles and m + u >= self.cycles]


# Rows of the per-line detector state (``update_line_detectors``), one column per line.
(STUCK_CYCLES, FROZEN_CYCLES, FROZEN_OVER_CYCLES, FROZEN_MOTION_COUNTS, PREVIOUS_COUNTS, PREDICTION_BIAS,
 PREDICTION_VARIANCE) = range(7)
LINE_STATE_ROWS = 7
# Entries of the kernel's ``limits`` (Supervisor._detector_limits).
(LIM_STUCK_QUANTA, LIM_STUCK_STEP, LIM_STUCK_CYCLES, LIM_FROZEN_CYCLES, LIM_FROZEN_COUNTS, LIM_AGE_MARGIN,
 LIM_AGE_CYCLES, LIM_FROZEN_SIGMAS, LIM_FROZEN_CONFIRM, LIM_FROZEN_NOISE_CYCLES, LIM_FROZEN_ARMED) = range(11)
DETECTOR_LIMITS = 11
# The TPDO-age state: the age taken (-1: being acquired), cycles spent acquiring, and the
# provisional age meanwhile (the best fit so far).
AGE_TAKEN, AGE_ACQUIRING_CYCLES, AGE_PROVISIONAL = range(3)
# The alarms ``update_line_detectors`` returns: these bits shifted by 2 x the line's index.
ALARM_STUCK, ALARM_FROZEN = 1, 2
MISFIT_CAP = 2.0  # one line adds at most this squared to an age's misfit score (a stuck line)


@compiled_lazily
def update_line_detectors(live, torque_nm, expected_by_age_nm, applied_nm, quantum_nm,
                          predicted_counts, counts, state, limits, age, age_score, monitor):
    """One SYNC of the ``torque_stuck`` and ``encoder_frozen`` debounce counters, for the
    lines with ``live`` (fresh TPDO, healthy, no measurement gap); ``state`` (rows above)
    is updated in place. Returns the alarms, ``ALARM_STUCK`` and ``ALARM_FROZEN`` of line i
    shifted by 2 i (0: nothing to report).

    TPDO age: a TPDO is taken for the SYNC in whose window it arrived, but a latency that
    all drives share (a USB adapter, a loaded host, a rig that runs behind) makes each one
    some SYNCs older than that, with no other sign on the bus. That age only changes
    across a measurement gap (a SYNC with no TPDO from any drive while it grows, bunched
    while it shrinks); the caller then sets ``age`` to acquiring (``AGE_TAKEN`` = -1, the
    rest and ``age_score`` 0). While acquiring, each age d adds the lines' squared misfit
    |torque - expected_by_age_nm[d]| / threshold (capped at ``MISFIT_CAP``) to
    ``age_score[d]``; the best age is taken once it leads every other by ``limits[5]``,
    or after ``limits[6]`` cycles, and the stuck counters hold until then. They also hold,
    as do the frozen counters, while not ``monitor`` (the caller lets a gap's transient pass).

    Torque stuck: the reported torque is off the lagged command at the taken age (and at
    one SYNC either side: the lag model is not exact to the sample) by more than the
    threshold, ``limits[0]`` TPDO quanta plus ``limits[1]`` x the last command step, for
    ``limits[2]`` cycles in a row. Two or more lines off at once are not one actuator
    failure: the age is acquired anew and the counters hold.

    Encoder frozen: e = ``predicted_counts`` - counts is the other lines' prediction error
    (NaN: no prediction); its bias b and variance s^2 are learnt per line over an
    exponential window of ``limits[9]`` cycles once armed (from s = ``limits[4]``; each
    sample clipped to the threshold, none taken while the line is over it or its counts
    have stood still for ``limits[3]`` cycles); before, while
    the start-up closes the gaps and ramps the preload, b follows e over ~20 cycles. The threshold is
    T = max(``limits[4]``, ``limits[7]`` s). A frozen encoder holds its counts while the
    prediction moves with the shaft, so |e - b| grows with the motion since it froze:
    alarm when the counts stand still for ``limits[3]`` cycles and |e - b| > T on the last
    ``limits[8]`` of them (a single outlier of the prediction -- a lost TPDO, a torque
    step -- does not make it). Alarms only while ``limits[10]`` (armed: after start-up);
    the statistics learn from the start."""
    k = live.size
    rows = expected_by_age_nm.shape[0]
    ages = rows - 1  # the last row only widens the oldest age's window
    misfit = np.zeros((rows, k))
    live_lines = 0
    for i in range(k):
        if live[i]:
            live_lines += 1
            threshold = limits[0] * quantum_nm[i] + limits[1] * abs(applied_nm[i] - expected_by_age_nm[1, i])
            for e in range(rows):
                misfit[e, i] = abs(torque_nm[i] - expected_by_age_nm[e, i]) / threshold
    if live_lines > 0 and age[AGE_TAKEN] < 0:
        for d in range(ages):
            for i in range(k):
                if live[i]:
                    age_score[d] += min(misfit[d, i], MISFIT_CAP) ** 2
        age[AGE_ACQUIRING_CYCLES] += 1
        best = 0
        for d in range(ages):
            if age_score[d] < age_score[best]:
                best = d
        lead = np.inf
        for d in range(ages):
            if d != best:
                lead = min(lead, age_score[d] - age_score[best])
        age[AGE_PROVISIONAL] = best
        if lead >= limits[5] or age[AGE_ACQUIRING_CYCLES] >= limits[6]:
            age[AGE_TAKEN] = best
    taken = age[AGE_TAKEN]
    off = np.zeros(k, np.bool_)
    off_lines = 0
    if taken >= 0 and monitor:
        for i in range(k):
            if live[i]:
                best_fit = np.inf
                for e in range(max(taken - 1, 0), taken + 2):
                    best_fit = min(best_fit, misfit[e, i])
                off[i] = best_fit > 1.0
                if off[i]:
                    off_lines += 1
        if off_lines >= 2:
            age[AGE_TAKEN] = -1
            age[AGE_ACQUIRING_CYCLES] = 0
            age_score[:] = 0.0
            taken = -1
    alarms = 0
    for i in range(k):
        if not live[i]:
            continue
        if not monitor:
            state[PREVIOUS_COUNTS, i] = counts[i]
            continue
        if taken >= 0:
            state[STUCK_CYCLES, i] = state[STUCK_CYCLES, i] + 1.0 if off[i] else 0.0
        if state[STUCK_CYCLES, i] >= limits[2]:
            alarms |= ALARM_STUCK << (2 * i)
        predicted = predicted_counts[i]
        if not math.isnan(predicted):
            err = predicted - counts[i]
            if state[PREDICTION_VARIANCE, i] <= 0.0:  # first prediction: the prior
                state[PREDICTION_BIAS, i] = err
                state[PREDICTION_VARIANCE, i] = limits[LIM_FROZEN_COUNTS] ** 2
            threshold = frozen_threshold(state, limits, i)
            dev = err - state[PREDICTION_BIAS, i]
            over = abs(dev) > threshold
            if counts[i] == state[PREVIOUS_COUNTS, i]:
                state[FROZEN_CYCLES, i] += 1.0
                state[FROZEN_OVER_CYCLES, i] = state[FROZEN_OVER_CYCLES, i] + 1.0 if over else 0.0
                state[FROZEN_MOTION_COUNTS, i] = abs(dev)
            else:
                state[FROZEN_CYCLES, i] = 0.0
                state[FROZEN_OVER_CYCLES, i] = 0.0
                state[FROZEN_MOTION_COUNTS, i] = 0.0
            if limits[LIM_FROZEN_ARMED] <= 0.0:
                # Start-up: the gaps close and the preload ramps, the bias moves by hundreds of
                # counts; it is followed closely and the deviation stays at its prior.
                state[PREDICTION_BIAS, i] += 0.05 * dev
            elif not over and state[FROZEN_CYCLES, i] < limits[LIM_FROZEN_CYCLES]:
                # Not from a run of still counts as long as the test's: a frozen encoder's
                # deviation ramps up slowly, and learnt it would lift the threshold with it.
                d = min(max(dev, -threshold), threshold)
                beta = 1.0 / limits[LIM_FROZEN_NOISE_CYCLES]
                state[PREDICTION_BIAS, i] += beta * d
                state[PREDICTION_VARIANCE, i] += beta * (d * d - state[PREDICTION_VARIANCE, i])
            if (limits[LIM_FROZEN_ARMED] > 0.0 and state[FROZEN_CYCLES, i] >= limits[LIM_FROZEN_CYCLES]
                    and state[FROZEN_OVER_CYCLES, i] >= limits[LIM_FROZEN_CONFIRM]):
                alarms |= ALARM_FROZEN << (2 * i)
        state[PREVIOUS_COUNTS, i] = counts[i]
    return alarms


@kernel_helper
def frozen_threshold(state, limits, i):
    """Line i's encoder-frozen threshold T of ``update_line_detectors`` now (counts): the
    floor, or ``frozen_sigmas`` standard deviations of the prediction's error."""
    return max(limits[LIM_FROZEN_COUNTS], limits[LIM_FROZEN_SIGMAS] * math.sqrt(max(state[PREDICTION_VARIANCE, i], 0.0)))


class TpdoTiming:
    """How many SYNCs old the TPDOs are (a latency all drives share, acquired after every
    measurement gap by ``update_line_detectors``), and whether the timing has been steady
    long enough for the comparison detectors (``settle_cycles``). The plain attributes
    are this cycle's, set by ``restart`` and ``end_cycle``."""

    def __init__(self, fd: FdirConfig):
        self.state = np.zeros(3, np.int64)  # AGE_TAKEN, AGE_ACQUIRING_CYCLES, AGE_PROVISIONAL (kernel in/out)
        self.score = np.zeros(fd.tpdo_age_range_syncs + 1)  # per age, while acquiring (kernel in/out)
        self.max_age_syncs = fd.max_tpdo_age_syncs
        self.settle_cycles = fd.settle_cycles
        self.steady_cycles = fd.settle_cycles  # cycles since the last gap with the age taken
        self.cycles_by_age: collections.Counter = collections.Counter()  # live cycles per age taken (-1: acquiring)
        self.unmonitored_since_s: float | None = None
        self.gaps_unmonitored = 0
        self.taken = True  # the age is known (not being acquired)
        self.age_syncs = 0  # the age taken, or while it is acquired the best fit so far
        self.too_old = False  # taken and older than max_tpdo_age_syncs: no loop is closed on it
        self.monitored = True  # the comparison detectors (stuck, frozen, torque loss) run
        self.unmonitored_s = 0.0  # how long they have been waiting for steady timing

    def restart(self) -> None:
        """A measurement gap: the age may have changed, it is acquired anew."""
        self.state[:] = (-1, 0, self.age_syncs)
        self.score[:] = 0.0

    def end_cycle(self, gap: bool, live: bool, t_s: float) -> None:
        """Book this cycle (after ``update_line_detectors``)."""
        taken = int(self.state[AGE_TAKEN])
        self.taken = taken >= 0
        self.age_syncs = taken if self.taken else int(self.state[AGE_PROVISIONAL])
        self.too_old = taken > self.max_age_syncs
        self.steady_cycles = self.steady_cycles + 1 if not gap and self.taken else 0
        self.monitored = self.steady_cycles >= self.settle_cycles
        if live:
            self.cycles_by_age[taken] += 1
        if self.monitored:
            self.unmonitored_since_s, self.gaps_unmonitored, self.unmonitored_s = None, 0, 0.0
            return
        if self.unmonitored_since_s is None:
            self.unmonitored_since_s = t_s
        self.gaps_unmonitored += gap
        self.unmonitored_s = t_s - self.unmonitored_since_s


class TorqueLagModel:
    """The drive's torque loop as the supervisor knows it from the datasheet:
    first-order lag; the value expected in the TPDO sampled at a SYNC, and in those
    sampled up to ``ages_syncs`` + 1 SYNCs before (the TPDO ages it can recognise, and
    one more to widen the oldest one's window)."""

    def __init__(self, k: int, bandwidth_hz: float, period_s: float, ages_syncs: int = 1):
        self.alpha = 1.0 - math.exp(-2.0 * math.pi * bandwidth_hz * period_s)
        self.applied = np.zeros(k)  # command made effective at the last SYNC
        self.upcoming = np.zeros(k)  # the loop output that the next SYNC's TPDO samples
        self.by_age = np.zeros((ages_syncs + 2, k))  # row d: expected in the TPDO of d SYNCs ago

    def sync(self) -> np.ndarray:
        """Advance to a new SYNC; returns the expectations by TPDO age (row 0: this SYNC's)."""
        h = self.by_age
        h[1:] = h[:-1]
        h[0] = self.upcoming
        self.upcoming = self.upcoming + self.alpha * (self.applied - self.upcoming)
        return h

    def command(self, xi_nm: np.ndarray) -> None:
        self.applied = xi_nm.copy()


class TorqueLossBounds:
    """What the torque-loss decision compares with (FdirConfig, torque loss), per cycle: the
    residual a model error of ``model_error_bound`` can leave (the decayed peak, at the
    observer's bandwidth, of the model's dynamic torque |M qdd_cmd| + |bias|), and each
    line's command as the observer sees it (through the same first-order bandwidth)."""

    def __init__(self, k: int, fd: FdirConfig, period_s: float, pose_dependent: bool = False):
        self.decay = math.exp(-fd.observer_gain_per_s * period_s)
        factor = fd.model_error_residual_factor_pose_dependent if pose_dependent else fd.model_error_residual_factor
        self.factor = factor * fd.model_error_bound
        self.dynamic_peak_nm = 0.0
        self.xi_seen = np.zeros(k)

    @property
    def model_error_nm(self) -> float:
        return self.factor * self.dynamic_peak_nm

    def update(self, m: np.ndarray, accel: np.ndarray, bias: np.ndarray, xi_cmd: np.ndarray) -> None:
        m_accel = m @ accel
        # |x| as np.linalg.norm computes it for a vector (sqrt of x . x), without its Python-level checks.
        dynamic = math.sqrt(m_accel @ m_accel) + math.sqrt(bias @ bias)
        self.dynamic_peak_nm = max(dynamic, self.dynamic_peak_nm * self.decay)
        self.xi_seen += (1.0 - self.decay) * (xi_cmd - self.xi_seen)


class MomentumObserver:
    """r' = K (p' - (tau - bias + M' qd)), p = M(q) qd: r estimates the joint torque
    that the model does not explain (first-order filtered with bandwidth K)."""

    def __init__(self, n: int, gain_per_s: float, period_s: float):
        self.gain = gain_per_s
        self.period = period_s
        self.r = np.zeros(n)
        self.integral = np.zeros(n)
        self.p0: np.ndarray | None = None
        self.m_prev: np.ndarray | None = None

    def reset(self) -> None:
        self.p0 = None

    def update(self, m: np.ndarray, qd: np.ndarray, tau: np.ndarray, bias: np.ndarray) -> np.ndarray:
        if self.p0 is None or self.m_prev is None:
            self.p0, self.m_prev = m @ qd, m
            self.integral[:] = 0.0
            self.r[:] = 0.0
            return self.r
        self.r = momentum_observer_step(m, self.m_prev, qd, tau, bias, self.r, self.integral, self.p0, self.gain, self.period)
        self.m_prev = m
        return self.r


@kernel_helper
def momentum_observer_terms(m, m_prev, qd, tau, bias, r, integral, p0, gain, period):
    """One period of MomentumObserver: ``integral`` += (tau - bias + M' qd + r) T (in place),
    returns the new r = K (M qd - p0 - integral); M' qd by the difference of M over the period."""
    n = qd.size
    p = np.zeros(n)        # M qd
    mdot_qd = np.zeros(n)  # (M - M_prev) qd / T
    for i in range(n):     # loops: numba's ``@`` calls BLAS, several times dearer at n <= 3
        for j in range(n):
            p[i] += m[i, j] * qd[j]
            mdot_qd[i] += (m[i, j] - m_prev[i, j]) * qd[j]
    integral += (tau - bias + mdot_qd / period + r) * period
    return gain * (p - p0 - integral)


momentum_observer_step = compiled_lazily(momentum_observer_terms)


@kernel_helper
def fit_column(r, a, healthy, xi, sense, tol):
    """Which healthy line's column explains the residual r as missing torque: (line, alpha,
    misfit) of the best candidate, (-1, 0, 0) for none. alpha is that line's torque error
    (r = alpha A_j; a loss has sign(alpha) = -sign(xi_j)). Per healthy line j, alpha =
    A_j.r / A_j.A_j and misfit = |r - alpha A_j| / |r|, plus 1 when alpha adds torque in the
    drive's own direction (sense, or the sign of its command where bidirectional); the
    least misfit, first on a tie, if within ``tol``. Dot products as loops, in numpy's order."""
    n, k = a.shape
    rr = 0.0
    for i in range(n):
        rr += r[i] * r[i]
    rn = math.sqrt(rr)
    best_j, best_alpha, best_misfit = -1, 0.0, 0.0
    if rn == 0.0:
        return best_j, best_alpha, best_misfit
    for j in range(k):
        if not healthy[j]:
            continue
        cr = 0.0
        cc = 0.0
        for i in range(n):
            cr += a[i, j] * r[i]
            cc += a[i, j] * a[i, j]
        alpha = cr / cc
        ee = 0.0
        for i in range(n):
            e = r[i] - alpha * a[i, j]
            ee += e * e
        misfit = math.sqrt(ee) / rn
        push = float(sense[j]) if sense[j] != 0 else math.copysign(1.0, xi[j]) if xi[j] != 0 else 0.0
        if push * alpha >= 0:  # adds torque in the drive's own direction: not a loss
            misfit += 1.0
        if best_j < 0 or misfit < best_misfit:
            best_j, best_alpha, best_misfit = j, alpha, misfit
    if best_j >= 0 and best_misfit <= tol:
        return best_j, best_alpha, best_misfit
    return -1, 0.0, 0.0


# The parity check's verdicts (``mesh_unloaded``).
MESH_UNKNOWN, MESH_LOADED, MESH_UNLOADED = -1, 0, 1


@kernel_helper
def mesh_unloaded(j, bidirectional, xi, stiffness_nm_per_rad, counts_per_rad, phi_from_others, phi, delta, sense, half_gap_rad):
    """Parity check of a torque-loss candidate j: from the *other* lines (redundancy), is
    line j's mesh deflection still what its commanded torque xi_j would give? The other
    lines' word is their leave-one-out motor angle of line j (``phi_from_others``: h_j(q)
    of their fit plus line j's expected deflection delta_j), so the mesh's deflection is
    phi_j - h_j. MESH_UNLOADED (a loss), MESH_LOADED (loaded as commanded) or MESH_UNKNOWN:
    a bidirectional line, a deflection below what the encoders resolve, no prediction."""
    if bidirectional[j]:
        return MESH_UNKNOWN
    load_deflection = abs(xi[j]) / stiffness_nm_per_rad[j]
    if load_deflection * counts_per_rad[j] < 8.0:
        return MESH_UNKNOWN  # a stiff mesh at a small torque
    if math.isnan(phi_from_others[j]):
        return MESH_UNKNOWN  # the other live lines do not span the joints (or line j sent nothing)
    deflection = sense[j] * (phi[j] - phi_from_others[j] + delta[j])
    return MESH_UNLOADED if deflection < half_gap_rad[j] + 0.5 * load_deflection else MESH_LOADED


@kernel_helper
def loss_candidate_terms(r, a, healthy, xi, sense_kept, tol, frozen_cycles, frozen_over_cycles, xi_seen, loss_fraction,
                         bidirectional, stiffness_nm_per_rad, counts_per_rad, phi_from_others, phi, delta, sense, half_gap_rad):
    """A residual over the floor: the line whose loss it fits, (j, alpha, misfit, parity), or
    j = -1. None when an encoder standing still explains r better (a line with 2 or more
    still cycles, one over its threshold: the encoder detector decides), when no column fits
    (``fit_column``, ``sense_kept`` the allocation's senses), or when only part of line j's
    torque is missing (|alpha| < loss_fraction |xi_seen_j|: a model error or a transient).
    ``parity``: ``mesh_unloaded`` for j. One call, as the isolation cycle makes it."""
    for i in range(frozen_cycles.size):
        if frozen_cycles[i] >= 2 and frozen_over_cycles[i] >= 1:
            return -1, 0.0, 0.0, MESH_UNKNOWN
    j, alpha, misfit = fit_column(r, a, healthy, xi, sense_kept, tol)
    if j < 0 or abs(alpha) < loss_fraction * abs(xi_seen[j]):
        return -1, 0.0, 0.0, MESH_UNKNOWN
    return j, alpha, misfit, mesh_unloaded(j, bidirectional, xi, stiffness_nm_per_rad, counts_per_rad, phi_from_others, phi,
                                           delta, sense, half_gap_rad)


loss_candidate = compiled_lazily(loss_candidate_terms)


@kernel_helper
def mesh_torque_terms(a, qd, healthy, torque_actual_nm, viscous_nms_per_rad, coulomb_nm, smoothing_rad_s):
    """``Supervisor._mesh_torque_estimate``: each healthy line's reported torque less the
    model's motor friction at its motor speed A_j^T qd (Coulomb smoothed by tanh), 0 elsewhere."""
    n, k = a.shape
    out = np.zeros(k)
    for j in range(k):
        if healthy[j]:
            w = 0.0
            for i in range(n):
                w += a[i, j] * qd[i]
            out[j] = torque_actual_nm[j] - (viscous_nms_per_rad[j] * w + coulomb_nm[j] * math.tanh(w / smoothing_rad_s))
    return out


@kernel_helper
def loss_bounds_terms(m, accel, bias, xi_cmd, xi_seen, peak_nm, decay):
    """``TorqueLossBounds.update``: the new decayed peak of |M accel| + |bias| (returned) and
    ``xi_seen`` (in place) through the observer's bandwidth."""
    n = bias.size
    ma2 = 0.0
    bb = 0.0
    for i in range(n):
        mai = 0.0
        for j in range(n):
            mai += m[i, j] * accel[j]
        ma2 += mai * mai
        bb += bias[i] * bias[i]
    xi_seen += (1.0 - decay) * (xi_cmd - xi_seen)
    return max(math.sqrt(ma2) + math.sqrt(bb), peak_nm * decay)


@compiled_lazily
def torque_loss_step(a, m, m_prev, qd, bias, accel, planned_nm, healthy, torque_actual_nm, xi_cmd,
                     viscous_nms_per_rad, coulomb_nm, smoothing_rad_s,
                     r, integral, p0, gain_per_s, period_s,
                     xi_seen, peak_nm, decay, floor_nm, threshold, judge,
                     sense_kept, tol, frozen_cycles, frozen_over_cycles, loss_fraction, bidirectional,
                     stiffness_nm_per_rad, counts_per_rad, phi_from_others, phi, delta, sense, half_gap_rad):
    """A REDUNDANT cycle of the torque-loss detector's numbers in one call, as
    ``LineDetection._torque_loss_numbers`` makes them one by one: the momentum observer fed
    A (mesh torque estimate) - planned load (``mesh_torque_terms``, ``momentum_observer_terms``),
    the loss bounds (``loss_bounds_terms``), the threshold max(floor_nm, threshold |A xi_cmd|)
    and, where ``judge`` and |r| clears it, the candidate (``loss_candidate_terms``). Returns
    (r, peak_nm, |r|, j, alpha, misfit, parity), j = -1 for no candidate. ``integral`` and
    ``xi_seen`` in place."""
    n, k = a.shape
    mesh = mesh_torque_terms(a, qd, healthy, torque_actual_nm, viscous_nms_per_rad, coulomb_nm, smoothing_rad_s)
    tau = np.zeros(n)
    for i in range(n):
        for j in range(k):
            tau[i] += a[i, j] * mesh[j]
    r_new = momentum_observer_terms(m, m_prev, qd, tau - planned_nm, bias, r, integral, p0, gain_per_s, period_s)
    peak = loss_bounds_terms(m, accel, bias, xi_cmd, xi_seen, peak_nm, decay)
    rr = 0.0
    cc = 0.0
    for i in range(n):
        rr += r_new[i] * r_new[i]
        ci = 0.0
        for j in range(k):
            ci += a[i, j] * xi_cmd[j]
        cc += ci * ci
    r_norm = math.sqrt(rr)
    if not judge or r_norm < max(floor_nm, threshold * math.sqrt(cc)):
        return r_new, peak, r_norm, -1, 0.0, 0.0, MESH_UNKNOWN
    j, alpha, misfit, parity = loss_candidate_terms(r_new, a, healthy, xi_cmd, sense_kept, tol, frozen_cycles, frozen_over_cycles,
                                                    xi_seen, loss_fraction, bidirectional, stiffness_nm_per_rad, counts_per_rad,
                                                    phi_from_others, phi, delta, sense, half_gap_rad)
    return r_new, peak, r_norm, j, alpha, misfit, parity
