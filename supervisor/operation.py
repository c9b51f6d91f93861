"""One run of the supervisor: boot, the cycles, and the one way out of it.

``Operation.run`` is the only place a run ends, whatever the cause (``supervisor.stops``):
the normal end, SAFE_STOP (once braked), an operator's stop (the ``stop`` event set by a
signal handler, or ``KeyboardInterrupt``), an exception in boot or in a cycle (SDO timeout
or abort, bus error, lost link, non-finite value, allocation or setpoint error). Every end
then takes the same steps, best effort while the bus works:

1. the configured brake, where the supervisor's own numbers can still be trusted (normal
   end, operator stop): SAFE_STOP braking with the healthy lines until the joints are
   still or ``brake_s`` has passed;
2. ``CanopenMaster.controlled_stop``: quick stop to each node, one SYNC, NMT stop to each
   node (never a broadcast);
3. one ``RunEnd`` naming the cause, handed to ``on_end`` (the caller prints its line and
   writes its event) before the caller closes its logs.

The cycle itself (SYNC, waiting for the TPDOs, ``Supervisor.step``) is the caller's: it
differs between an in-process rig, a rig in another process in lockstep, and real time.
"""
from __future__ import annotations

import threading
import time
from typing import Callable

from .master import BootError, SdoAbortError
from .stops import BOOT, DRIVE_REFUSED, END, OPERATOR, SAFE_STOP_END, SOFTWARE, RunEnd, SystemFailure
from .supervisor import SAFE_STOP, Supervisor

STILL_RAD_S = 0.02  # the brake ends once every joint speed estimate is below this


class Operation:
    """Boot and run ``sv`` with ``cycle()`` (one whole control cycle: SYNC, TPDOs in,
    ``sv.step()``, RPDOs out), ending through the one shutdown path above."""

    def __init__(self, sv: Supervisor, cycle: Callable[[], None], stop: threading.Event | None = None,
                 on_end: Callable[[RunEnd], None] | None = None, warm_up: bool = True):
        """``warm_up``: ``Supervisor.warm_up`` before the boot, for drives that live in wall-clock
        time (another process, real drives); an in-process lockstep rig lives in SYNC time only."""
        self.warm_up = warm_up
        self.sv = sv
        self.cycle = cycle
        self.stop = stop
        self.on_end = on_end
        self.end: RunEnd | None = None
        self.events_in_run = 0  # sv.events up to the end of the run (the brake's come after)
        self.run_wall_s = 0.0  # wall time of boot and cycles, without the way out

    def run(self, cycles: int, after_cycle: Callable[[int], None] | None = None) -> RunEnd:
        """Boot, then up to ``cycles`` cycles (``after_cycle(c)`` after each), then the way out."""
        sv = self.sv
        end: RunEnd | None = None
        brake = False
        wall0 = time.perf_counter()
        try:
            try:
                if self.warm_up:
                    sv.warm_up()
                sv.boot()
            except (BootError, SdoAbortError) as exc:
                end = self._end(BOOT, str(exc))
            else:
                for c in range(cycles):
                    if self.stop is not None and self.stop.is_set():
                        end, brake = self._end(OPERATOR, "stop requested (signal)"), True
                        break
                    self.cycle()
                    if after_cycle is not None:
                        after_cycle(c)
                    if sv.mode == SAFE_STOP and sv.t_s - sv.safe_stop_since >= sv.config.brake_s:
                        last = next(e for e in reversed(sv.events) if e.mode == SAFE_STOP)
                        end = self._end(SAFE_STOP_END, f"{last.cause}: {last.detail}" if last.detail else last.cause)
                        break
                else:
                    end, brake = self._end(END, f"{cycles} cycles run"), True
        except KeyboardInterrupt:
            end, brake = self._end(OPERATOR, "interrupted (Ctrl-C)"), True
        except BaseException as exc:  # every other way out of boot or a cycle ends here too
            end = self._end(*classify(exc))
        self.events_in_run = len(sv.events)
        self.run_wall_s = time.perf_counter() - wall0
        if brake:
            self._brake(end)
        try:
            end.stop_frames, end.stop_errors = sv.master.controlled_stop()
        except BaseException as exc:  # a second Ctrl-C, or worse: say so, never raise from here
            end.stop_errors.append(f"controlled stop interrupted: {type(exc).__name__}: {exc}")
        self.end = end
        if self.on_end is not None:
            try:
                self.on_end(end)
            except Exception as exc:  # a log that cannot be written must not hide the end
                end.stop_errors.append(f"reporting the end failed: {type(exc).__name__}: {exc}")
        return end

    def _end(self, cause: str, detail: str) -> RunEnd:
        cycle = self.sv.master.cycle
        return RunEnd(cause, detail, cycle * self.sv.config.period_s, cycle)

    def _brake(self, end: RunEnd) -> None:
        """SAFE_STOP braking until the joints are still or ``brake_s`` has passed. A failure
        here ends the brake (the quick stop follows); it is noted, not raised."""
        sv = self.sv
        if not sv.booted:
            return
        try:
            if sv.mode != SAFE_STOP:
                if sv.is_still(STILL_RAD_S):
                    return
                sv.request_safe_stop(f"{end.cause}: braking")
            while sv.t_s - sv.safe_stop_since < sv.config.brake_s and not sv.is_still(STILL_RAD_S):
                if self.stop is not None and self.stop.is_set() and end.cause != OPERATOR:
                    end.stop_errors.append("brake cut short by a stop request")
                    return
                self.cycle()
        except BaseException as exc:
            end.stop_errors.append(f"brake ended early: {classify(exc)[1]}")


def classify(exc: BaseException) -> tuple[str, str]:
    """(cause, one line) of an exception that ended a run."""
    if isinstance(exc, SystemFailure):
        return exc.cause, str(exc)
    if isinstance(exc, KeyboardInterrupt):
        return OPERATOR, "interrupted (Ctrl-C)"
    if isinstance(exc, (BootError, SdoAbortError)):
        return DRIVE_REFUSED, str(exc)
    return SOFTWARE, f"{type(exc).__name__}: {exc}"
