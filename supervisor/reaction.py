"""The supervisor's reaction to a failure (a part of ``supervisor.Supervisor``): the line
isolated, the plan made at boot applied (senses, torque windows, re-timing) or a pattern
chosen, the mode events, the controlled stop."""
from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np

from . import patterns
from .fdir import Detection
from .modes import DEGRADED, SAFE_STOP, LazyText, ModeEvent

# Failures after which the drive's reported torque is the torque it applies while it stops.
TORQUE_REPORTED_FAULTS = ("torque_stuck", "drive_fault")


class LineReaction(NamedTuple):
    """What losing a line does to the rest, decided ahead (``Reaction._line_reaction``): the
    lines left, the remainder's conditioning (None where A depends on the pose: taken at the
    failure), the lines whose torque windows then open both ways (a non-redundant remainder)
    with their window's SDO frames, and the mode event's note. Made at boot for every
    single failure, so that the isolation cycle only applies one."""
    remaining: int
    conditioning: float | None
    opens: tuple[tuple[int, tuple | None], ...]  # (line, frames of its (m, m) window; None before boot)
    note: str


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

    def _ready_line_reactions(self) -> None:
        """Every single failure's ``LineReaction`` from the boot state, once the drives'
        rated torques (and so the windows' frames) are known."""
        self._line_reactions = {}
        for j in range(self.k):
            healthy = np.ones(self.k, bool)
            healthy[j] = False
            self._line_reactions[j] = self._line_reaction(healthy, self._remainder_conditioning.get(j))

    def _line_reaction(self, healthy: np.ndarray, conditioning: float | None = None) -> LineReaction:
        """The reaction to a failure that leaves the lines ``healthy`` (``LineReaction``)."""
        remaining = int(np.count_nonzero(healthy))
        opens = self._openings(healthy) if remaining == self.n else ()  # no antagonism left: the drives must push both ways
        spare = remaining - self.n
        note = f"still redundant: {spare} spare line(s), preload kept" if spare > 0 else "non-redundant: remaining drives bidirectional"
        return LineReaction(remaining, conditioning, opens, note)

    def _openings(self, healthy: np.ndarray) -> tuple[tuple[int, tuple | None], ...]:
        """(line, its torque window open both ways as SDO frames; None before the boot) for
        each line of ``healthy`` not open both ways yet."""
        opens = []
        for i in range(self.k):
            if healthy[i] and not self.bidirectional[i]:
                m = self.model.lines[i].max_torque_nm
                opens.append((i, self.master.prepare_torque_window(self.nodes[i], m, m) if self._booted else None))
        return tuple(opens)

    def _set_mode(self, mode: str, cause: str, line: int | None, detail: str | LazyText = "") -> None:
        self.mode = mode
        ev = ModeEvent(self.t_s, mode, cause, line, None if line is None else self.nodes[line], detail)
        self.events.append(ev)
        if self.on_event is not None:
            self.on_event(ev)

    def _fail(self, det: Detection) -> None:
        j = det.line
        if not self.healthy[j]:
            return
        first = not self.detections  # every line healthy until now
        self.detections.append(det)
        self.healthy[j] = False
        self._applied_by_failed[j] = det.kind in TORQUE_REPORTED_FAULTS  # (the momentum residual stops with REDUNDANT)
        reaction = self._line_reactions.get(j) if first else None  # made after the boot
        if reaction is None:
            reaction = self._line_reaction(self.healthy)
        conditioning = reaction.conditioning
        if conditioning is None:
            conditioning = self.conditioning(self.model.structure_matrix(self.q), self.healthy)
        if reaction.remaining < self.n or conditioning < self.config.fdir.min_remainder_conditioning:
            # Too few lines, or a remainder close to rank loss: one joint direction is
            # (almost) out of reach; stop under control.
            self._enter_safe_stop(Detection(j, det.kind, det.cycle, LazyText("{}; remaining lines: sigma_min/sigma_max = {:.3f}", det.reason, conditioning)))
            return
        self._open_healthy_both_ways(reaction.opens)
        self._set_mode(DEGRADED, det.kind, j, LazyText("{}; {}", det.reason, reaction.note))
        if reaction.remaining > self.n:
            plan = self.failure_plans.get(j) if first else None
            if plan is None:
                self._choose_sign_pattern(f"{self.model.lines[j].name} lost")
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

    def _open_healthy_both_ways(self, opens: tuple | None = None) -> None:
        """Open the torque window of every healthy line both ways; ``opens``: those lines
        and their windows' frames where a reaction has them ready (``LineReaction``)."""
        for i, frames in self._openings(self.healthy) if opens is None else opens:
            self.bidirectional[i] = True
            self._send_window(i, frames)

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
