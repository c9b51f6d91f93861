"""The supervisor's reaction to a failure (a part of ``supervisor.Supervisor``): the line
isolated, the plan made at boot applied (senses, torque windows, re-timing) or a pattern
chosen, the mode events, the controlled stop."""
from __future__ import annotations

import itertools

import numpy as np

from . import patterns
from .fdir import Detection
from .modes import DEGRADED, SAFE_STOP, LazyText, ModeEvent

# Failures after which the drive's reported torque is the torque it applies while it stops.
TORQUE_REPORTED_FAULTS = ("torque_stuck", "drive_fault")


class Reaction:
    """Isolation and reaction, on the supervisor's own state (``self``)."""

    def _prepare_reactions(self) -> None:
        """The allocation bounds every single failure's reaction will use -- its plan's
        senses, or every healthy line bidirectional (non-redundant, SAFE_STOP) -- cached now,
        so that the reaction's cycle is no longer than any other; the degraded tracking gains too."""
        self.tracker.prepare(self.config.degraded_gain_scale, self.config.non_redundant_gain_scale)
        # The remainder's conditioning after each single failure: a constant where A is (and
        # the first call loads its kernel now, not at the failure, where A depends on q).
        a = self.model.structure_matrix(self.q)
        if not self._pose_dependent:
            # The joint estimate's pseudo-inverse for every set of lines that spans the joints
            # (lines silent or isolated), so the first cycle without one does not make it.
            for bits in itertools.product((False, True), repeat=self.k):
                if sum(bits) >= self.n:
                    self._estimate_q(np.array(bits))
        self._remainder_conditioning = {}
        for j in range(self.k):
            healthy = np.ones(self.k, bool)
            healthy[j] = False
            value = self.conditioning(a, healthy)
            if not self._pose_dependent:
                self._remainder_conditioning[j] = value
            plan = self.failure_plans.get(j)
            senses = self.sense if plan is None or plan.senses is None else plan.senses
            self.allocator.prepare(np.where(self.bidirectional, 0, senses), healthy)
            self.allocator.prepare(np.where(healthy, 0, self.sense), healthy)  # non-redundant
            self.allocator.prepare(np.zeros(self.k, int), healthy)  # SAFE_STOP

    def _set_mode(self, mode: str, cause: str, line: int | None, detail: str | LazyText = "") -> None:
        self.mode = mode
        ev = ModeEvent(self.t_s, mode, cause, line, None if line is None else self.nodes[line], detail)
        self.events.append(ev)
        if self.on_event is not None:
            self.on_event(ev)

    def _fail(self, det: Detection) -> None:
        if not self.healthy[det.line]:
            return
        self.detections.append(det)
        self.healthy[det.line] = False
        self._applied_by_failed[det.line] = det.kind in TORQUE_REPORTED_FAULTS  # (the momentum residual stops with REDUNDANT)
        remaining = int(np.count_nonzero(self.healthy))
        conditioning = self._remainder_conditioning.get(det.line) if remaining == self.k - 1 else None
        if conditioning is None:
            conditioning = self.conditioning(self.model.structure_matrix(self.q), self.healthy)
        if remaining < self.n or conditioning < self.config.fdir.min_remainder_conditioning:
            # Too few lines, or a remainder close to rank loss: one joint direction is
            # (almost) out of reach; stop under control.
            self._enter_safe_stop(Detection(det.line, det.kind, det.cycle, LazyText("{}; remaining lines: sigma_min/sigma_max = {:.3f}", det.reason, conditioning)))
            return
        if remaining == self.n:
            # No antagonism left: the remaining drives must push both ways.
            self._open_healthy_both_ways()
        spare = remaining - self.n
        note = LazyText("still redundant: {} spare line(s), preload kept", spare) if spare > 0 else "non-redundant: remaining drives bidirectional"
        self._set_mode(DEGRADED, det.kind, det.line, LazyText("{}; {}", det.reason, note))
        if spare > 0:
            plan = self.failure_plans.get(det.line) if np.count_nonzero(~self.healthy) == 1 else None
            if plan is None:
                self._choose_sign_pattern(f"{self.model.lines[det.line].name} lost")
            else:
                self._apply_failure_plan(plan)

    def _apply_failure_plan(self, plan) -> None:
        """The reaction made at boot (patterns.failure_plans): new senses and, when the plan
        needs it, the rest of the trajectory re-timed slower; no pattern search and no text
        made here (the event is the plan's)."""
        if plan.senses is None:
            self._enter_safe_stop(None, plan.cause, plan.event)
            return
        if plan.rate < 1.0:
            t_traj = max(self.t_s - self.config.startup_s, 0.0)
            self.trajectory = patterns.SlowedDown(self.trajectory, t_traj, plan.rate, patterns.RETIME_RAMP_S)
        for i in plan.flipped:
            self.sense[i] = int(plan.senses[i])
            self._send_window(i)
        self._set_mode(self.mode, plan.cause, None, plan.event)

    def _open_healthy_both_ways(self) -> None:
        """Open the torque window of every healthy line both ways."""
        for i, (healthy, both_ways) in enumerate(zip(self.healthy.tolist(), self.bidirectional.tolist())):
            if healthy and not both_ways:
                self.bidirectional[i] = True
                self._send_window(i)

    def _enter_safe_stop(self, det: Detection | None, cause: str = "", detail: str = "") -> None:
        self.safe_stop_since = self.t_s
        self._open_healthy_both_ways()
        if det is None:
            self._set_mode(SAFE_STOP, cause, None, detail)
        else:
            self._set_mode(SAFE_STOP, det.kind, det.line, det.reason)

    def request_safe_stop(self, cause: str = "operator") -> None:
        """Controlled stop on request (Ctrl-C, end of a campaign run, ...)."""
        if self.mode != SAFE_STOP:
            self._enter_safe_stop(None, cause)
