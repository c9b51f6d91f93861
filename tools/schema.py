"""Schemas of the scenario and machine files (the value types and bounds are
mechanism.schema's): the checked value kinds the table readers use, and one
model per fault kind, so a fault's parameters are checked when the file is
loaded, not when the rig is built or mid-run.
"""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Callable, Optional

import can
from pydantic import AfterValidator, Field

from redundant_hil.mechanism.schema import (MAX_DURATION_S, MAX_PERIOD_S, MAX_TORQUE_NM, MIN_PERIOD_S, Integer, Model,
                              Real, field, validate, value)
from redundant_hil.protocol.cia402 import ErrorCode

# The internal faults a drive can be given (drive.emulated.INTERNAL_FAULT_CODES).
INTERNAL_CODES = (int(ErrorCode.CONTINUOUS_OVERCURRENT), int(ErrorCode.EXCESS_TEMPERATURE_DRIVE), int(ErrorCode.INCREMENTAL_SENSOR_1))
MAX_DELAY_CYCLES = 1000
MAX_BABBLE_FRAMES = 1000
MAX_GAIN = 1.0e9
MAX_LOAD_NM = MAX_TORQUE_NM
INTERFACES = tuple(sorted(can.VALID_INTERFACES))


# ------------------------------------------------------------------ value kinds for _Table.get
def kind(annotation: Any, check: Callable[[Any], bool] | None = None) -> Callable[[Any], Any]:
    """A ``_Table.get`` kind: the value as ``annotation`` (a mechanism.schema type with its
    bounds), or None; ``check`` a further rule on the validated value."""

    def convert(v):
        out = value(annotation, v)
        return out if out is not None and (check is None or check(out)) else None

    return convert


def bounded(lo: float | None = None, hi: float | None = None, lo_open: bool = False) -> Callable[[Any], Any]:
    bounds = {} if lo is None else ({"gt": lo} if lo_open else {"ge": lo})
    if hi is not None:
        bounds["le"] = hi
    return kind(Annotated[Real, Field(**bounds)])


def vector(n: int, lo: float | None = None, hi: float | None = None, lo_open: bool = False) -> Callable[[Any], Any]:
    """n numbers (a single number for all n), each within the bounds."""
    one = bounded(lo, hi, lo_open)

    def check(v):
        if not isinstance(v, list):
            v = [v] * n
        if len(v) != n:
            return None
        out = [one(x) for x in v]
        return None if any(x is None for x in out) else tuple(out)

    return check


def integer(lo: int, hi: int) -> Callable[[Any], Any]:
    return kind(Annotated[Integer, Field(ge=lo, le=hi)])


number = bounded()
positive = bounded(0.0, lo_open=True)
nonneg = bounded(0.0)
probability = bounded(0.0, 1.0)
duration = bounded(0.0, MAX_DURATION_S, lo_open=True)
period = bounded(MIN_PERIOD_S, MAX_PERIOD_S)
time_s = bounded(0.0, MAX_DURATION_S)

DURATION_EXPECTED = f"a duration in seconds > 0, at most {MAX_DURATION_S:g}"
PERIOD_EXPECTED = f"a period in seconds, 0 < period <= {MAX_PERIOD_S:g} (at least {MIN_PERIOD_S:g})"


# ------------------------------------------------------------------ fault parameters
class _NoParams(Model):
    pass


def _internal_code(code: int) -> int:
    if code not in INTERNAL_CODES:
        raise ValueError("an internal fault code")
    return code


class InternalParams(Model):
    code: Annotated[Integer, AfterValidator(_internal_code)] = field(f"an internal fault code, one of {[hex(c) for c in INTERNAL_CODES]}",
                                                                     INTERNAL_CODES[0])


class TpdoLossParams(Model):
    probability: Real = field("a probability 0..1", 1.0, ge=0, le=1)
    seed: Integer = field("an integer seed 0..2^32-1", 0, ge=0, le=2**32 - 1)


class TpdoDelayParams(Model):
    delay_syncs: Integer = field(f"a delay in SYNC periods, 1..{MAX_DELAY_CYCLES}", 1, ge=1, le=MAX_DELAY_CYCLES)


class BabblingParams(Model):
    cob_id: Integer = field("the COB-ID the drive babbles on, 0..0x7FF", ..., ge=0, le=0x7FF)
    frames_per_cycle: Integer = field(f"frames per cycle, 1..{MAX_BABBLE_FRAMES}", 10, ge=1, le=MAX_BABBLE_FRAMES)


class _BusFaultParams(Model):
    duration_s: Optional[Real] = field(f"a fault duration in s, 0 < d <= {MAX_DURATION_S:g} (left out: to the end)", gt=0, le=MAX_DURATION_S)


class LossBurstParams(_BusFaultParams):
    pass


class DelayParams(_BusFaultParams):
    delay_cycles: Integer = field(f"a delay in cycles, 1..{MAX_DELAY_CYCLES}", 1, ge=1, le=MAX_DELAY_CYCLES)


class RandomLossParams(_BusFaultParams):
    probability: Real = field("a probability 0..1", 0.0, ge=0, le=1)
    seed: Integer = field("an integer seed 0..2^32-1", 0, ge=0, le=2**32 - 1)


FAULT_PARAMS: dict[str, type[Model]] = {
    "power_loss": _NoParams, "internal": InternalParams, "torque_loss": _NoParams, "torque_stuck": _NoParams,
    "encoder_frozen": _NoParams, "tpdo_loss": TpdoLossParams, "tpdo_delay": TpdoDelayParams, "babbling": BabblingParams,
    "loss_burst": LossBurstParams, "delay": DelayParams, "random_loss": RandomLossParams,
}  # fmt: skip


def fault_params(kind_name: str, params: dict, path: Path | None, where: str, error: type[Exception]) -> dict:
    """The parameters of a fault of ``kind_name``, checked (ranges, types, required, unknown)
    and with only the keys the file gave (the drive and the rig keep their defaults)."""
    model = FAULT_PARAMS[kind_name]
    try:
        checked = validate(model, params, path, where, error)
    except error as exc:
        text = str(exc)
        if "unknown key(s)" in text:
            known = sorted(model.model_fields)
            text = text.split(" unknown key(s)")[0] + f" unknown parameter(s) {sorted(set(params) - set(known))} for a {kind_name!r} fault; known: {known or 'none'}"
        raise error(text) from None
    return {k: getattr(checked, k) for k in params}

