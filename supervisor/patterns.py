"""Sign-pattern planning of the supervisor: the planned motion ahead, a pattern's margin
over it, the choice of a pattern (at boot, after a failure, when the demand saturates),
the failure plans made at boot, and the leg-singularity report ahead.

Functions of the :class:`~supervisor.supervisor.Supervisor` (``sv``): they read its
model, configuration, healthy lines and trajectory, and change its senses and mode.

**Failure plans.** At boot, for every single line that can fail, the pattern of the
other lines and the rate of the trajectory (1 = as planned, < 1 = re-timed slower, see
``timing_law.SlowedDown``) are chosen over the whole planned motion -- the slowed motion
from every one of ``FAILURE_PLAN_STARTS`` failure times, including its transition from
the planned speed --, so that the reaction to a failure applies a ready plan (new torque
windows over SDO, the slower timing) without a pattern search in the cycle. A failure
with no admissible plan leads to SAFE_STOP with the cause, which names the best margin of
the patterns within reach with the machine at rest on the path (:func:`at_rest_margin`,
the limit of a re-timing at rate -> 0): below the preload margin, no re-timing can help.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from .timing_law import SlowedDown

# Rates tried for a failure plan, fastest first (1 = no re-timing).
FAILURE_RATES = (1.0, 0.8, 0.65, 0.5, 0.4, 0.3, 0.2)
# At most this many lines flipped by a failure plan. rrr3 losing b2 on the circle needs two
# (+++++ at 0.65 x, margin 0.066 N m): flipped at once, both cross their gaps together and
# the three lines left hold no preload (the closed loop diverged); one after the other, each
# crossing while the other four hold it, the closed loop still rang at the rotor-on-mesh
# mode on a margin 16 mN m above the preload margin, and with tracking on the low-passed
# deviation it tracked (1.3-1.9 mm) but 10-12 healthy meshes opened in the 70 ms after the
# failure. Such a failure is stopped under control instead.
MAX_PLAN_FLIPS = 1
FAILURE_PLAN_STARTS = 8  # failure times sampled over the planned motion, each with its transition
RETIME_RAMP_S = 0.15  # the rate changes from 1 to the plan's over this long (quintic blend)
# The motion a failure plan covers when the trajectory has no end: this many pattern horizons.
OPEN_ENDED_HORIZONS = 2


@dataclass(frozen=True)
class PlannedMotion:
    """Samples of the planned motion for a sign-pattern decision (:func:`planned_motion`)."""

    lines: np.ndarray  # indices of the healthy lines the columns belong to
    t_s: np.ndarray  # supervisor clock of each sample
    a: list  # A_H per sample, (n, len(lines))
    tau: list  # wrench the drives produce per sample (n,)
    rotor_nm: np.ndarray  # each drive's rotor share per sample, (samples, len(lines))
    conditioning: np.ndarray  # sigma_min / sigma_max of A_H per sample
    leg_index: np.ndarray | None = None  # the type-I (leg) singularity index per sample (smallest leg)

    def every(self, stride: int) -> "PlannedMotion":
        """Every ``stride``-th sample (and the last): a cheap screen, since a pattern
        infeasible on some samples is infeasible on all."""
        idx = sorted(set(range(0, len(self.a), stride)) | {len(self.a) - 1})
        return PlannedMotion(self.lines, self.t_s[idx], [self.a[i] for i in idx], [self.tau[i] for i in idx],
                             self.rotor_nm[idx], self.conditioning[idx],
                             None if self.leg_index is None else self.leg_index[idx])

    def joined(self, other: "PlannedMotion") -> "PlannedMotion":
        """Both sets of samples (one pattern must hold on both)."""
        legs = None if self.leg_index is None or other.leg_index is None else np.r_[self.leg_index, other.leg_index]
        return PlannedMotion(self.lines, np.r_[self.t_s, other.t_s], self.a + other.a, self.tau + other.tau,
                             np.vstack([self.rotor_nm, other.rotor_nm]), np.r_[self.conditioning, other.conditioning], legs)


@dataclass(frozen=True)
class FailurePlan:
    """What the supervisor does when ``line`` fails (made at boot, :func:`failure_plans`)."""

    line: int
    senses: np.ndarray | None  # the preload senses of all lines after it (failed line kept), None = no plan
    rate: float  # the trajectory's rate after it (1 = as planned)
    margin_nm: float
    detail: str
    # The reaction, ready for the cycle: the lines it flips and its mode event (cause, detail).
    flipped: tuple[int, ...] = ()
    cause: str = ""
    event: str = ""


def leg_index(sv, q) -> float:
    """The smallest leg's type-I singularity index at q (``ParallelTransmission.leg_singularity``);
    inf for machines without legs."""
    legs = getattr(sv.model.transmission, "leg_singularity", None)
    return float(np.min(legs(q))) if legs is not None else math.inf


def planned_motion(sv, horizon_s: float | None = None, trajectory=None, times=None, healthy=None) -> PlannedMotion:
    """The next ``horizon_s`` (default ``pattern_horizon_s``) of the trajectory from now,
    at ``pattern_points`` points, for the healthy lines: structure matrix, the wrench the
    drives produce (reflected inertia and bias + the planned load) and each drive's
    rotor share of it. ``trajectory`` / ``times`` (trajectory clock) / ``healthy``: other
    than the supervisor's own (failure plans)."""
    cfg = sv.config
    healthy = sv.healthy if healthy is None else healthy
    trajectory = sv.trajectory if trajectory is None else trajectory
    live = np.flatnonzero(healthy)
    if times is None:
        t0 = max(sv.t_s - cfg.startup_s, 0.0)
        times = np.linspace(t0, t0 + (cfg.pattern_horizon_s if horizon_s is None else horizon_s), cfg.pattern_points)
    a_list, tau_list, rotor_list, cond, legs = [], [], [], [], []
    for t in times:
        q, qd, qdd = trajectory.sample(t)
        a, m, bias = sv.model.reflected_model(q, qd)
        tau = m @ qdd + bias
        if cfg.planned_load is not None:
            tau = tau + np.asarray(cfg.planned_load(t + cfg.startup_s), float)
        a_list.append(a[:, live])
        tau_list.append(tau)
        rotor_list.append(sv._rotor_share_nm(q, qd, qdd)[live])
        cond.append(sv.conditioning(a, healthy))
        legs.append(leg_index(sv, q))
    return PlannedMotion(live, np.asarray(times) + cfg.startup_s, a_list, tau_list, np.asarray(rotor_list), np.asarray(cond),
                         np.asarray(legs))


def pattern_margin(sv, plan: PlannedMotion, senses) -> float:
    """Largest uniform margin t of a sign pattern (of ``plan.lines``) over the plan, on
    xi (the drive's window) *and* on the mesh torque xi - rotor share, as every cycle
    holds them: s xi >= t + d with d = max(0, s rotor); xi shifted by s d has a uniform
    margin t and the upper bound headroom * xi_max - d (one LP, mechanism.parallel)."""
    from redundant_hil.mechanism.parallel import pattern_margin as margin_lp

    s = np.asarray(senses, float)
    d = np.maximum(0.0, s * plan.rotor_nm)
    shifted = [tau - a @ (s * di) for a, tau, di in zip(plan.a, plan.tau, d)]
    return margin_lp(plan.a, shifted, s, sv.config.pattern_headroom * sv.max_torque[plan.lines] - d)


def best_pattern(sv, plan: PlannedMotion, current: np.ndarray):
    """Among the patterns of ``plan.lines`` whose margin reaches the preload margin, the
    one with the fewest flips from ``current``, then the largest margin: (flips, -margin,
    senses) or None. Fewest flips first: the first flip count with a feasible pattern is
    the answer (one LP when the current pattern holds)."""
    best = None
    patterns = sorted(itertools.product((1, -1), repeat=plan.lines.size),
                      key=lambda senses: int(np.count_nonzero(np.asarray(senses) != current)))
    screen = plan.every(6)
    margin_needed = sv.config.preload_margin_nm
    for senses in patterns:
        flips = int(np.count_nonzero(np.asarray(senses) != current))
        if best is not None and flips > best[0]:
            break
        if pattern_margin(sv, screen, senses) < margin_needed:
            continue
        margin = pattern_margin(sv, plan, senses)
        if margin >= margin_needed and (best is None or -margin < best[1]):
            best = (flips, -margin, np.asarray(senses))
    return best


def ahead_report(sv, plan: PlannedMotion) -> str:
    """The worst conditioning of A_H ahead, the largest rotor torque and, on a machine
    with legs, the leg closest to its type-I singularity."""
    names = [sv.model.lines[i].name for i in plan.lines]
    p, j = np.unravel_index(int(np.argmax(np.abs(plan.rotor_nm))), plan.rotor_nm.shape)
    w = int(np.argmin(plan.conditioning))
    text = (f"worst sigma_min/sigma_max ahead {plan.conditioning[w]:.3f} at t = {plan.t_s[w]:.3f} s; "
            f"largest rotor torque {abs(plan.rotor_nm[p, j]):.2f} N m on {names[j]} at t = {plan.t_s[p]:.3f} s")
    if plan.leg_index is not None and np.all(np.isfinite(plan.leg_index)):
        leg = int(np.argmin(plan.leg_index))
        text += f"; smallest leg singularity index ahead {plan.leg_index[leg]:.3f} at t = {plan.t_s[leg]:.3f} s"
    return text


def choose_sign_pattern(sv, why: str, report_kept: bool = True, horizon_s: float | None = None) -> None:
    """Re-choose the preload senses of the healthy lines on the planned motion
    (:func:`planned_motion`, :func:`best_pattern`); the current pattern, when feasible, is
    kept. A flipped line gets its new torque window over SDO and crosses its gap once. No
    feasible pattern: a controlled SAFE_STOP with that cause -- never a machine that keeps
    switching or runs with open windows. The event reports what :func:`ahead_report` says
    (what grows near a folded (3-RRR) or short (3-RPR) leg)."""
    cfg = sv.config
    sv._pattern_search_s = sv.t_s
    plan = planned_motion(sv, horizon_s)
    best = best_pattern(sv, plan, sv.sense[plan.lines])
    names = [sv.model.lines[i].name for i in plan.lines]
    ahead = ahead_report(sv, plan)
    if best is None:
        horizon = plan.t_s[-1] - plan.t_s[0]
        sv._enter_safe_stop(None, "no feasible sign pattern", f"{why}: no sign pattern of the healthy lines {names} holds the preload margin within {cfg.pattern_headroom:.0%} of max torque over the next {horizon:g} s of the plan; {ahead}")
        return
    apply_senses(sv, plan.lines, best[2], why, -best[1], ahead, report_kept)


def pattern_event(sv, lines: np.ndarray, senses: np.ndarray, why: str, margin: float, ahead: str, extra: str = "") -> tuple[list[int], str, str]:
    """(the lines whose sense changes, the mode event's cause, its detail) of setting the
    senses of ``lines`` to ``senses``."""
    names = [sv.model.lines[i].name for i in lines]
    label = "".join("+" if v > 0 else "-" for v in senses)
    flipped = [int(i) for i, v in zip(lines, senses) if v != sv.sense[i]]
    if not flipped:
        return flipped, "sign pattern kept", f"{why}: {names} {label} stays feasible, margin {margin:.3f} N m{extra}; {ahead}"
    return flipped, "sign pattern re-chosen", (f"{why}: {names} -> {label} (flipped {[sv.model.lines[i].name for i in flipped]}), "
                                               f"margin {margin:.3f} N m{extra}; {ahead}")


def apply_senses(sv, lines: np.ndarray, senses: np.ndarray, why: str, margin: float, ahead: str, report_kept: bool = True,
                 extra: str = "") -> None:
    """Set the senses of ``lines`` (new torque windows for the flipped ones) and report it."""
    flipped, cause, detail = pattern_event(sv, lines, senses, why, margin, ahead, extra)
    for i in flipped:
        sv.sense[i] = int(-sv.sense[i])
        sv._send_window(i)
    if flipped or report_kept:
        sv._set_mode(sv.mode, cause, None, detail)


def plan_span_s(sv) -> float:
    """The trajectory time a failure plan covers: to the end of the motion, or
    ``OPEN_ENDED_HORIZONS`` pattern horizons when it has none."""
    end = getattr(sv.trajectory, "end_s", None)
    return float(end) if end is not None else OPEN_ENDED_HORIZONS * sv.config.pattern_horizon_s


def failure_plans(sv) -> dict[int, FailurePlan]:
    """For every line whose loss leaves spare lines: the pattern and rate (module doc) with
    the fewest flips from the boot pattern (each flipped line crosses its gap while the
    machine moves), then the fastest rate."""
    cfg = sv.config
    span = plan_span_s(sv)
    plans = {}
    for j in range(sv.k):
        healthy = np.ones(sv.k, bool)
        healthy[j] = False
        if np.count_nonzero(healthy) <= sv.n or sv.conditioning(sv.model.structure_matrix(sv.q), healthy) < cfg.fdir.min_remainder_conditioning:
            continue
        plan = None
        for rate in FAILURE_RATES:
            motion = None
            for t_fail in np.linspace(0.0, span, FAILURE_PLAN_STARTS, endpoint=False):
                slowed = SlowedDown(sv.trajectory, float(t_fail), rate, RETIME_RAMP_S)
                # From the failure to the end of the span, at the slowed rate (transition included).
                end = slowed.time_at(span)
                times = np.linspace(t_fail, end, max(cfg.pattern_points // FAILURE_PLAN_STARTS * 2, 8))
                part = planned_motion(sv, trajectory=slowed, times=times, healthy=healthy)
                motion = part if motion is None else motion.joined(part)
            best = best_pattern(sv, motion, sv.sense[motion.lines])
            if best is not None and best[0] <= MAX_PLAN_FLIPS and (plan is None or best[0] < plan[0]):
                plan = (best[0], rate, best)
            if plan is not None and plan[0] == 0:
                break  # the fastest rate that keeps every sense
        why = f"{sv.model.lines[j].name} lost (plan made at boot)"
        if plan is not None:
            flips, rate, best = plan
            senses = sv.sense.copy()
            senses[motion.lines] = best[2]
            label = "".join("+" if v > 0 else "-" for v in best[2])
            detail = f"pattern {label} at {rate:g} x the planned speed, margin {-best[1]:.3f} N m"
            extra = f"; re-timed: the rest of the motion at {rate:g} x the planned speed" if rate < 1.0 else ""
            flipped, cause, event = pattern_event(sv, motion.lines, best[2], why, -best[1], detail, extra)
            plan = FailurePlan(j, senses, rate, -best[1], detail, tuple(flipped), cause, event)
        if plan is None:
            rest = at_rest_margin(sv, healthy, span, MAX_PLAN_FLIPS)
            detail = (f"no sign pattern of the other lines with at most {MAX_PLAN_FLIPS} flip(s) holds the preload margin down to "
                      f"{FAILURE_RATES[-1]:g} x the planned speed; at rest on the path the best of them keeps {max(0.0, rest):.3f} N m "
                      f"of the {cfg.preload_margin_nm:g} N m needed")
            plan = FailurePlan(j, None, 0.0, -math.inf, detail, (), "no feasible sign pattern", f"{why}: {detail}")
        plans[j] = plan
    return plans


def at_rest_margin(sv, healthy: np.ndarray, span_s: float, max_flips: int) -> float:
    """The best margin (N m) of the patterns of the ``healthy`` lines with at most
    ``max_flips`` flips from the current senses, with the machine at rest at every pose of
    the plan's first ``span_s`` (no speed, no acceleration: the limit of a re-timing at
    rate -> 0), when the drives produce only the planned load and gravity, if any. Below
    the preload margin, slowing down further cannot make such a pattern admissible."""
    motion = planned_motion(sv, trajectory=_AtRest(sv.trajectory, sv.n), times=np.linspace(0.0, span_s, sv.config.pattern_points),
                            healthy=healthy)
    current = sv.sense[motion.lines]
    return max(pattern_margin(sv, motion, senses) for senses in itertools.product((1, -1), repeat=motion.lines.size)
               if np.count_nonzero(np.asarray(senses) != current) <= max_flips)


@dataclass(frozen=True)
class _AtRest:
    """The poses of ``base`` with no motion (``at_rest_margin``)."""

    base: object
    n: int

    def sample(self, t_s: float):
        return self.base.sample(t_s)[0], np.zeros(self.n), np.zeros(self.n)
