"""The supervisor's fault detection in the cycle (a part of ``supervisor.Supervisor``):
silent drives, drive faults, torque stuck and encoder frozen per line, a torque loss
from the momentum residual, and the stop on TPDO timing that cannot be trusted."""
from __future__ import annotations

import math

import numpy as np

from . import small_linalg
from .fdir import (ALARM_FROZEN, ALARM_STUCK, FRICTION_SMOOTHING_RAD_S, LIM_FROZEN_ARMED, MESH_LOADED, MESH_UNKNOWN, Detection,
                   frozen_threshold, loss_candidate, torque_loss_step, update_line_detectors)
from .master import PROBE_INDEX
from .modes import SAFE_STOP, LazyText, LazyValue


def _sigma_max(a: np.ndarray) -> float:
    """Spectral norm of a wide n x k matrix (as np.linalg.norm(a, 2))."""
    every = np.ones(a.shape[1], bool)
    return math.sqrt(max(small_linalg.gram_eigenvalue_range(a, every, np.ones(a.shape[0]), False)[1], 0.0))



def _nearest_off_nm(actual_nm: float, expected_by_age_nm: np.ndarray, age: int, i: int) -> float:
    """How far line i's reported torque is off the nearest of those its healthy drive's lag
    would report at the TPDO ages compared (``age`` and one SYNC either side)."""
    return float(np.min(np.abs(actual_nm - expected_by_age_nm[max(age - 1, 0):age + 2, i])))


def torque_loss_text(n: int) -> str:
    """The template of a torque-loss detection's text, for n joints (made once: the isolation
    cycle only hands it the numbers)."""
    residual = ", ".join(["{:.3f}"] * n)
    return f"joint residual [{residual}] N m fits line {{}} (torque error {{:.4f}} N m, misfit {{:.2f}}){{}}"


class LineDetection:
    """The detectors of ``Supervisor.step``, on the supervisor's own state (``self``)."""

    def _detect(self, fresh: np.ndarray, alive: np.ndarray, gap: bool = False) -> list[Detection]:
        cycle = self.master.cycle
        found: list[Detection] = []
        silence = self.silence
        unanswered = self._unanswered_probes() if any(silence.missing) else None
        for i in silence.update(alive, self.healthy, unanswered):
            if unanswered and unanswered[i]:
                why = LazyText("no TPDO for {} SYNCs, no answer to {} SDO probes of 0x{:04X}", silence.missing[i], unanswered[i], PROBE_INDEX)
            else:
                why = LazyText("no TPDO for {} SYNCs", silence.missing[i])
            found.append(Detection(i, "silent", cycle, why))
        isolated = [d.line for d in found]
        for i in silence.silent_lines():  # still silent and not isolated now: probe them
            if self.healthy[i] and i not in isolated:
                self.master.probe(self.nodes[i])
        for i, why in list(self.device_faults.items()):
            if self.healthy[i]:
                found.append(Detection(i, "drive_fault", cycle, why))
        expected = self.lag.sync()
        # In a measurement gap (every drive silent, or late frames caught up) the
        # samples' timing is unknown: the comparison detectors hold their counts.
        live = self.healthy & fresh & (not gap)
        if gap:
            self.timing.restart()
        # Torque stuck: the drive's own torque actual departs from the lagged command, at
        # the TPDO age the lines agree on. Encoder frozen: counts still while the other
        # lines say it moved.
        n_live = np.count_nonzero(live)
        # Predictions from the start (the frozen detector learns their noise), alarms after it.
        # (Kept for the torque-loss parity check later in the cycle, fdir.mesh_unloaded.)
        self._phi_from_others = self._leave_one_out_phi(live) if n_live > self.n else self._no_prediction
        predicted_counts = self._phi_from_others * self.counts_per_rad
        self._detector_limits[LIM_FROZEN_ARMED] = 1.0 if self._started else 0.0
        judged = live
        if self._window_changing:  # lines whose new torque window the drive may not hold yet
            judged = live.copy()
            judged[list(self._window_changing)] = False
        alarms = update_line_detectors(judged, self.torque_actual, expected, self.lag.applied, self._torque_quantum_nm,
                                       predicted_counts, self.counts, self._line_state, self._detector_limits,
                                       self.timing.state, self.timing.score, self.timing.monitored)
        self.timing.end_cycle(gap, n_live > 0, self.t_s)
        if alarms:
            # An isolation cycle: the kernel's alarm bits decide, and the texts take numbers
            # only (numpy calls no other cycle makes cost 20-30 us each here, their code gone cold).
            age = self.timing.age_syncs
            for i in range(self.k):
                line_alarms = alarms >> (2 * i)
                if line_alarms & ALARM_STUCK:
                    off = LazyValue(_nearest_off_nm, float(self.torque_actual[i]), expected.copy(), age, i)
                    found.append(Detection(i, "torque_stuck", cycle, LazyText("torque actual off the command by {:.4f} N m "
                                                                              "(TPDOs {} SYNCs old)", off, age)))
                if line_alarms & ALARM_FROZEN:
                    threshold = self.frozen_threshold_counts(i)
                    found.append(Detection(i, "encoder_frozen", cycle, LazyText("still for {} cycles, the other lines say {:.0f} counts off "
                                                                                "(threshold {:.0f})", int(self.frozen_count[i]),
                                                                                float(self.frozen_motion[i]), threshold)))
        return found

    def _unanswered_probes(self) -> list[int]:
        """Per line, the liveness probes of its current silence left unanswered."""
        out = [0] * self.k
        for i in self.silence.silent_lines():
            out[i] = self.master.unanswered_probes(self.nodes[i], self._probe_answer_cycles)
        return out

    def _stop_on_untrusted_timing(self) -> None:
        """A controlled stop, on no drive, when the TPDO timing cannot be trusted: TPDOs
        older than ``max_tpdo_age_syncs``, or fault detection waiting for steady timing
        longer than ``max_unmonitored_s`` (no machine runs blind to a torque loss)."""
        if self.mode == SAFE_STOP:
            return
        fd, t = self.config.fdir, self.timing
        if t.too_old:
            self._enter_safe_stop(None, "TPDO latency", f"the drives' TPDOs are {t.age_syncs} SYNCs old "
                                  f"({t.age_syncs * self.config.period_s * 1e3:g} ms), more than max_tpdo_age_syncs = "
                                  f"{fd.max_tpdo_age_syncs}: no loop is closed on data that old")
        elif t.unmonitored_s > fd.max_unmonitored_s:
            self._enter_safe_stop(None, "TPDO timing", f"fault detection has waited {t.unmonitored_s:.3f} s for steady TPDO timing "
                                  f"({t.gaps_unmonitored} measurement gaps since): the bus, the drives or this host miss the cycle")

    def frozen_threshold_counts(self, i: int) -> float:
        """Line i's encoder-frozen threshold now (counts): how far the other lines' prediction
        must be off its still encoder before it counts as frozen (``fdir.frozen_threshold``)."""
        return float(frozen_threshold(self._line_state, self._detector_limits, i))

    def torque_loss_threshold_nm(self, a: np.ndarray, floor_nm: float | None = None) -> float:
        """The joint residual |r| a torque loss must exceed now (FdirConfig, torque loss):
        the floor (joint torque per unit drive torque x drive size), the share of the
        commanded wrench, and what a model error of ``model_error_bound`` can leave.
        ``floor_nm``: ``torque_loss_floor_nm(a)`` where the caller has it already."""
        return max(self.torque_loss_floor_nm(a) if floor_nm is None else floor_nm, self.loss_bounds.model_error_nm)

    def torque_loss_floor_nm(self, a: np.ndarray) -> float:
        """The floor and the commanded share of ``torque_loss_threshold_nm`` (no model error):
        what the residual must exceed on each cycle the debounce counts."""
        commanded = a @ self.xi_cmd
        return max(self._residual_floor_nm(a), self.config.fdir.torque_residual_threshold * math.sqrt(commanded @ commanded))

    def _residual_floor_nm(self, a: np.ndarray) -> float:
        """The floor alone: ``torque_residual_floor`` x joint torque per unit drive torque
        (sigma_max(A)) x the mean drive size."""
        a_norm = self._a_norm if not self._pose_dependent else _sigma_max(a)
        return self.config.fdir.torque_residual_floor * a_norm * self._mean_max_torque_nm

    def _detect_torque_loss(self, a: np.ndarray, m: np.ndarray, bias: np.ndarray, planned: np.ndarray) -> list[Detection]:
        """The torque-loss detector's cycle, with the model (a, m, bias) at the estimate and
        the planned load: its numbers (``_torque_loss_numbers``), the debounce. Called while
        REDUNDANT only: with n bidirectional drives every torque reversal crosses a gap,
        during which the mesh carries nothing -- indistinguishable from a loss."""
        fd = self.config.fdir
        found = self._torque_loss_numbers(a, m, bias, planned)
        if not self._started:
            return []
        if found is None:
            self.residual_count = self.residual_over_bound = 0
            return []
        j, alpha, misfit, r_norm, parity = found
        bound = self.loss_bounds.model_error_nm
        same = j == self.residual_line
        self.residual_count = self.residual_count + 1 if same else 1
        self.residual_over_bound = (self.residual_over_bound + 1 if same else 1) if r_norm >= bound else 0
        self.residual_line = j
        # The debounce counts the cycles r has fitted one line's loss since it cleared the
        # floor, and ends with r over the model-error bound: a loss builds r along its column
        # through the observer's 10 ms filter, and where the bound is high (the 3-RRR's fast
        # poses) waiting out the debounce over it overran the budget. That takes the parity
        # check's word that the mesh has unloaded; where it cannot tell, r must stay over the
        # bound for the whole debounce (the 3-RRR circle's start fits b2 for many cycles below it).
        if self.residual_count < fd.torque_cycles or r_norm < bound:
            return []
        if parity == MESH_LOADED:
            # The residual looks like line j's torque, but its mesh is still loaded as
            # commanded: an unmodelled load on the machine, not a lost drive. Wait.
            self.unexplained_residual_cycles += 1
            return []
        if parity == MESH_UNKNOWN and self.residual_over_bound < fd.torque_cycles:
            return []
        how = "" if parity == MESH_UNKNOWN else "; its mesh has unloaded"
        return [Detection(j, "torque_loss", self.master.cycle,
                          LazyText(self._torque_loss_text, *self.observer.r.tolist(), j + 1, alpha, misfit, how))]

    def _torque_loss_numbers(self, a: np.ndarray, m: np.ndarray, bias: np.ndarray, planned: np.ndarray) -> tuple | None:
        """The momentum residual r of this cycle (the observer fed A (mesh torque estimate) -
        planned load), the loss bounds, and the line whose loss r fits (``_torque_loss_candidate``),
        judged once started with steady TPDO timing (a stall's transient is not a loss):
        (line, torque error, misfit, |r|, parity) or None. One compiled call
        (``fdir.torque_loss_step``) where the kernels are selected and the observer runs."""
        obs = self.observer
        judge = self._started and self.timing.monitored
        if not self._loss_kernel or obs.p0 is None or obs.m_prev is None:
            r = obs.update(m, self.qd, a @ self._mesh_torque_estimate(a) - planned, bias)
            self.loss_bounds.update(m, self.tracker.accel, bias, self.xi_cmd)
            return self._torque_loss_candidate(r) if judge else None
        fd, bounds = self.config.fdir, self.loss_bounds
        obs.r, bounds.dynamic_peak_nm, r_norm, j, alpha, misfit, parity = torque_loss_step(
            a, m, obs.m_prev, self.qd, bias, self.tracker.accel, planned, self.healthy, self.torque_actual, self.xi_cmd,
            self.viscous, self.coulomb, FRICTION_SMOOTHING_RAD_S,
            obs.r, obs.integral, obs.p0, obs.gain, obs.period,
            bounds.xi_seen, bounds.dynamic_peak_nm, bounds.decay, self._residual_floor_nm(a),
            fd.torque_residual_threshold, judge,
            self.allocation_sense(), fd.fit_tolerance, self.frozen_count, self.frozen_over, fd.loss_fraction, self.bidirectional,
            self.stiffness, self.counts_per_rad, self._phi_from_others, self.phi, self._delta, self.sense, self.half_gap)
        obs.m_prev = m
        return None if j < 0 else (j, alpha, misfit, r_norm, parity)

    def _torque_loss_candidate(self, r: np.ndarray) -> tuple[int, float, float, float, int] | None:
        """The line whose loss the residual r fits this cycle, (line, torque error, misfit,
        |r|, parity verdict), or None: r under the floor, or no loss fits it (``fdir.loss_candidate``)."""
        a = self._a
        r_norm = math.sqrt(r @ r)
        if r_norm < self.torque_loss_floor_nm(a):
            return None
        j, alpha, misfit, parity = self._loss_fit(r, a)
        return None if j < 0 else (j, alpha, misfit, r_norm, parity)

    def _loss_fit(self, r: np.ndarray, a: np.ndarray) -> tuple[int, float, float, int]:
        """``fdir.loss_candidate`` on this cycle's state: (line or -1, torque error, misfit, parity verdict)."""
        fd = self.config.fdir
        return loss_candidate(r, a, self.healthy, self.xi_cmd, self.allocation_sense(), fd.fit_tolerance,
                              self.frozen_count, self.frozen_over, self.loss_bounds.xi_seen, fd.loss_fraction,
                              self.bidirectional, self.stiffness, self.counts_per_rad, self._phi_from_others,
                              self.phi, self._delta, self.sense, self.half_gap)
