"""Why a supervisor run ended, and the exit code of each class of end.

Every way out of a run -- the normal end, failed criteria, SAFE_STOP, an operator's
signal, an exception in boot or in a cycle, a lost rig or bus, a non-finite number --
goes through one shutdown path (``supervisor.operation``) and ends in one ``RunEnd``:
a cause, one line of detail, and the documented exit code of its class:

====  ==========================================================================
code  class
====  ==========================================================================
0     passed: the run ended and its criteria held
1     criteria failed (a SAFE_STOP the scenario did not expect is one)
2     usage or file error (bad options, scenario or machine file)
3     boot refused: a drive did not boot, answer or accept its configuration
4     stopped by a failure of the system: bus, rig, drives' link, numbers, software
5     stopped by the operator (SIGINT, SIGTERM)
====  ==========================================================================
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

EXIT_PASSED, EXIT_CRITERIA, EXIT_USAGE, EXIT_BOOT, EXIT_SYSTEM, EXIT_OPERATOR = 0, 1, 2, 3, 4, 5

# Causes of an end and their exit class. "end" and "safe_stop" are judged by the criteria.
END, SAFE_STOP_END, OPERATOR, BOOT, LINK_LOST, BUS_ERROR, DRIVE_REFUSED, NON_FINITE, SOFTWARE = (
    "end", "safe_stop", "operator", "boot", "link_lost", "bus_error", "drive_refused", "non_finite", "software")
EXIT_OF_CAUSE = {END: None, SAFE_STOP_END: None, OPERATOR: EXIT_OPERATOR, BOOT: EXIT_BOOT, LINK_LOST: EXIT_SYSTEM,
                 BUS_ERROR: EXIT_SYSTEM, DRIVE_REFUSED: EXIT_SYSTEM, NON_FINITE: EXIT_SYSTEM, SOFTWARE: EXIT_SYSTEM}


class SystemFailure(RuntimeError):
    """The system around the supervisor failed (bus, rig, numbers): the run ends with a
    controlled stop. ``cause`` is one of the causes above."""

    cause = SOFTWARE


class LinkLost(SystemFailure):
    """No drive answers any more: the rig or the bus is gone (not an actuator failure)."""

    cause = LINK_LOST


class BusError(SystemFailure):
    """The bus itself refused: a send or receive failed (adapter gone, hub closed)."""

    cause = BUS_ERROR


class NonFiniteValue(SystemFailure):
    """A quantity of the cycle is NaN or infinite; it must never reach a drive."""

    cause = NON_FINITE


def one_line(exc: BaseException) -> str:
    """An exception's message on one line (some libraries put a traceback into it)."""
    text = str(exc).strip()
    return text.split("\n", 1)[0].split("  Traceback", 1)[0].strip() or type(exc).__name__


def require_finite(quantity: str, *arrays: np.ndarray) -> None:
    """Raise ``NonFiniteValue`` naming ``quantity`` when any element of ``arrays`` is NaN or
    infinite. One sum per array in the common case (a NaN or an infinity makes the sum
    non-finite; a finite overflow to inf is as unusable), over a list: for the cycle's few
    elements Python's sum costs a fifth of numpy's reduction."""
    for a in arrays:
        if not math.isfinite(sum(a.ravel().tolist())):
            break
    else:
        return
    a = np.concatenate([np.ravel(np.asarray(v, float)) for v in arrays])
    bad = np.flatnonzero(~np.isfinite(a)).tolist()
    shown = np.round(a, 6).tolist() if a.size <= 12 else f"{a.size} values"
    raise NonFiniteValue(f"{quantity} is not finite at element(s) {bad or 'sum overflow'}: {shown}")


@dataclass
class RunEnd:
    """How a run ended: ``cause`` (see above), ``detail`` (one line), the supervisor's
    clock and cycle then, and what the controlled stop did (``stop_frames``: the frames it
    sent, ``stop_errors``: what it could not send)."""

    cause: str
    detail: str
    t_s: float = 0.0
    cycle: int = 0
    stop_frames: list[str] = field(default_factory=list)
    stop_errors: list[str] = field(default_factory=list)

    @property
    def judged_by_criteria(self) -> bool:
        return EXIT_OF_CAUSE[self.cause] is None

    def exit_code(self, passed: bool | None = None) -> int:
        code = EXIT_OF_CAUSE[self.cause]
        if code is not None:
            return code
        return EXIT_PASSED if passed else EXIT_CRITERIA

    def line(self) -> str:
        """The one line a user reads: cause, detail and what the stop did."""
        where = f"t = {self.t_s:.3f} s (cycle {self.cycle})"
        stop = "; ".join(self.stop_frames) if self.stop_frames else "nothing sent"
        if self.stop_errors:
            stop += f"; not sent: {'; '.join(self.stop_errors)}"
        return f"{CAUSE_TEXT[self.cause]} at {where}: {self.detail} [controlled stop: {stop}]"

    def as_dict(self) -> dict:
        return {"t_s": round(self.t_s, 6), **self.event_fields()}

    def event_fields(self) -> dict:
        """What an events.jsonl "stop" record holds besides its time."""
        return {"cause": self.cause, "detail": self.detail, "cycle": self.cycle, "exit_class": EXIT_OF_CAUSE[self.cause],
                "stop_frames": list(self.stop_frames), "stop_errors": list(self.stop_errors)}


CAUSE_TEXT = {END: "run ended", SAFE_STOP_END: "safe stop", OPERATOR: "stopped by the operator", BOOT: "boot refused",
              LINK_LOST: "lost the drives (rig or bus gone)", BUS_ERROR: "bus failed, could no longer reach the drives",
              DRIVE_REFUSED: "a drive stopped answering or refused a request",
              NON_FINITE: "non-finite value", SOFTWARE: "software error"}
