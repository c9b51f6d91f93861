"""Typed schemas of the project's TOML files and the one way they are read.

Every file (mechanism, scenario, sweep, machine) goes through :func:`read_toml`
(UTF-8, size and nesting bounded, never a traceback) and its values through the
typed models and value types below (pydantic): types, units, ranges, finiteness
and unknown keys. Each error is one line naming the file, the key path, the
value and what was expected::

    m.toml: lines[0].max_torque_nm = 1e+308: expected a motor torque in N m, 0 < T <= 10000

The bounds are physical ("a motor of this project's class"), wide enough for any
machine the emulator models and narrow enough that nothing overflows, runs for
hours or hangs on a value a file could carry.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Annotated, Any, Optional

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, TypeAdapter, ValidationError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

MAX_FILE_BYTES = 1 << 20  # a scenario, mechanism or machine file is a few kB
MAX_NESTING = 16  # tables and arrays inside one another (a stage list is 4 deep)
MAX_JOINTS = 6

# Physical bounds shared by the file kinds.
MAX_TORQUE_NM = 1.0e4
MAX_DURATION_S = 600.0  # a scenario run; longer soak runs are a machine's (hil supervisor)
MIN_SUBSTEP_S, MAX_SUBSTEP_S = 1.0e-6, 1.0e-2
MIN_PERIOD_S, MAX_PERIOD_S = 1.0e-4, 0.1
MAX_PLANT_SUBSTEPS = 10_000_000  # duration_s / substep_s of one run
MAX_ENCODER_COUNTS = 2**31


# ------------------------------------------------------------------ reading
def read_toml(path: Path, what: str, error: type[Exception]) -> dict[str, Any]:
    """The table of a TOML file; a missing, unreadable, non-UTF-8, oversized, malformed or
    too deeply nested file raises ``error`` naming it (``what``: e.g. "mechanism file")."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise error(f"{path}: {what} not found") from None
    except IsADirectoryError:
        raise error(f"{path}: {what} is a folder, expected a file") from None
    except OSError as exc:
        raise error(f"{path}: cannot read the {what}: {exc.strerror or exc}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise error(f"{path}: {what} larger than {MAX_FILE_BYTES} bytes: expected a TOML file of a few kB")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not UTF-8 text (byte {raw[exc.start]:#04x} at offset {exc.start}): expected a UTF-8 TOML file") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML: {exc}") from None
    except RecursionError:
        raise error(f"{path}: nested too deeply: expected at most {MAX_NESTING} levels of tables and arrays") from None
    where = _too_deep(data, MAX_NESTING)
    if where is not None:
        raise error(f"{path}: {where} nested too deeply: expected at most {MAX_NESTING} levels of tables and arrays")
    return data


def _too_deep(value: Any, budget: int, where: str = "") -> str | None:
    if isinstance(value, dict):
        items = ((f"{where}.{k}" if where else str(k), v) for k, v in value.items())
    elif isinstance(value, list):
        items = ((f"{where}[{i}]", v) for i, v in enumerate(value))
    else:
        return None
    if budget <= 0:
        return where or "top level"
    for sub, v in items:
        found = _too_deep(v, budget - 1, sub)
        if found is not None:
            return found
    return None


# ------------------------------------------------------------------ value types
def _real(v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError("a number")
    try:
        x = float(v)
    except OverflowError:
        raise ValueError("a finite number") from None
    if not math.isfinite(x):
        raise ValueError("a finite number")
    return x


def _integer(v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError("an integer")
    return v


def _text(v: Any) -> str:
    if not isinstance(v, str):
        raise ValueError("a string")
    return v


Real = Annotated[float, BeforeValidator(_real)]
Integer = Annotated[int, BeforeValidator(_integer)]
Text = Annotated[str, BeforeValidator(_text)]


def field(expected: str, default: Any = None, **bounds) -> Any:
    """A model field whose error says ``expected``; ``bounds`` as pydantic's (gt, ge, le, ...)."""
    return Field(default, description=expected, **bounds)


class Model(BaseModel):
    """A file table: unknown keys are errors, nothing is coerced."""

    model_config = ConfigDict(extra="forbid", frozen=True)


_adapters: dict[Any, TypeAdapter] = {}


def value(kind: Any, v: Any) -> Any:
    """``v`` validated as the annotated type ``kind``, or None if it is not one."""
    adapter = _adapters.get(kind)
    if adapter is None:
        adapter = _adapters[kind] = TypeAdapter(kind)
    try:
        return adapter.validate_python(v)
    except ValidationError:
        return None


def validate(model: type[Model], data: Any, path: Path | str | None, where: str, error: type[Exception]) -> Model:
    """``data`` as ``model``, or ``error`` with one line for the first problem (all unknown
    keys of a table at once)."""
    if not isinstance(data, dict):
        raise error(f"{path}: [{where or 'top level'}] expected a table, got {data!r}")
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise error(describe(exc, model, path, where)) from None


def _key_path(where: str, loc: tuple) -> str:
    out = where
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out = f"{out}.{part}" if out else str(part)
    return out


def _expectation(model: type[BaseModel], loc: tuple) -> str | None:
    current: Any = model
    expected = None
    for part in loc:
        if isinstance(part, int):
            continue
        fields = getattr(current, "model_fields", None)
        if not fields or part not in fields:
            break
        info = fields[part]
        expected = info.description or expected
        current = _inner_model(info.annotation)
    return expected


def _inner_model(annotation: Any) -> Any:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in getattr(annotation, "__args__", ()) or ():
        found = _inner_model(arg)
        if found is not None:
            return found
    return None


def describe(exc: ValidationError, model: type[BaseModel], path: Path | str | None, where: str) -> str:
    errors = exc.errors()
    first = errors[0]
    loc = tuple(first["loc"])
    if first["type"] == "extra_forbidden":
        parent = loc[:-1]
        unknown = sorted(str(e["loc"][-1]) for e in errors if e["type"] == "extra_forbidden" and tuple(e["loc"][:-1]) == parent)
        inner = model
        for part in parent:
            if not isinstance(part, int) and inner is not None and part in getattr(inner, "model_fields", {}):
                inner = _inner_model(inner.model_fields[part].annotation)
        known = sorted(getattr(inner, "model_fields", {}) or [])
        return f"{path}: [{_key_path(where, parent) or 'top level'}] unknown key(s) {unknown}; known: {known}"
    expected = _expectation(model, loc) or first["msg"]
    key = _key_path(where, loc)
    if first["type"] == "missing":
        return f"{path}: {key} missing: expected {expected}"
    return f"{path}: {key} = {_show(first.get('input'))}: expected {expected}"


def _show(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 80 else text[:77] + "..."


# ------------------------------------------------------------------ mechanism files
class LineParams(Model):
    """The fields of a mechanism.model.TransmissionLine as a file gives them."""

    name: Optional[Text] = field("a line name (a non-empty string of at most 32 characters)", min_length=1, max_length=32)
    preload_sense: Optional[Integer] = field("-1, 0 or +1", ge=-1, le=1)
    clearance_rad: Optional[Real] = field("a backlash in rad on the motor shaft, 0 <= c <= 6.3", ge=0, le=6.3)
    stiffness_nm_per_rad: Optional[Real] = field("a mesh stiffness in N m/rad, 0 < k <= 1e6", gt=0, le=1e6)
    damping_nms_per_rad: Optional[Real] = field("a mesh damping in N m s/rad, 0 <= d <= 1000", ge=0, le=1e3)
    rotor_inertia_kgm2: Optional[Real] = field("a rotor inertia in kg m^2, 0 < J <= 100", gt=0, le=100)
    viscous_friction_nms_per_rad: Optional[Real] = field("a viscous friction in N m s/rad, 0 <= b <= 1000", ge=0, le=1e3)
    coulomb_friction_nm: Optional[Real] = field(f"a Coulomb friction in N m, 0 <= f <= {MAX_TORQUE_NM:g}", ge=0, le=MAX_TORQUE_NM)
    encoder_counts_per_rev: Optional[Integer] = field(f"encoder increments per motor revolution, an integer 1..{MAX_ENCODER_COUNTS}", ge=1, le=MAX_ENCODER_COUNTS)
    rated_torque_nm: Optional[Real] = field(f"a motor torque in N m, 0 < T <= {MAX_TORQUE_NM:g}", gt=0, le=MAX_TORQUE_NM)
    max_torque_nm: Optional[Real] = field(f"a motor torque in N m, 0 < T <= {MAX_TORQUE_NM:g}", gt=0, le=MAX_TORQUE_NM)

    def given(self) -> dict:
        return self.model_dump(exclude_none=True)


class LineGeometry(Model):
    first_joint: Optional[Integer] = field(f"an integer joint number 1..{MAX_JOINTS}", ge=1, le=MAX_JOINTS)
    stages: Optional[list] = field("a list of stages, each a list of [N_a, N_b] gear pairs", max_length=32)
    motor_axis: Optional[Integer] = field("+1 or -1")
    column: Optional[list[Real]] = field("a column of numbers, one per joint", min_length=1, max_length=MAX_JOINTS)


class DiagonalBody(Model):
    kind: Text = field('"diagonal"')
    inertia_kgm2: list[Annotated[Real, Field(gt=0, le=1e4)]] = field(
        f"a non-empty list of numbers (kg m^2), one per joint, each 0 < I <= 1e4", ..., min_length=1, max_length=MAX_JOINTS)


class Planar2RBody(Model):
    kind: Text = field('"planar2r"')
    a1_m: Real = field("a link length in m, 0 < a <= 100", ..., gt=0, le=100)
    a2_m: Real = field("a link length in m, 0 < a <= 100", ..., gt=0, le=100)
    alpha_kgm2: Real = field("an inertia parameter in kg m^2, 0 <= alpha <= 1e4", ..., ge=0, le=1e4)
    beta_kgm2: Real = field("an inertia parameter in kg m^2, 0 <= beta <= 1e4", ..., ge=0, le=1e4)
    delta_kgm2: Real = field("an inertia parameter in kg m^2, 0 < delta <= 1e4", ..., gt=0, le=1e4)
    gravity_mps2: Real = field("an acceleration in m/s^2, -100 <= g <= 100", 0.0, ge=-100, le=100)
    m1_lc1_kgm: Real = field("a mass moment in kg m, |m lc| <= 1e4", 0.0, ge=-1e4, le=1e4)
    m2_lc2_kgm: Real = field("a mass moment in kg m, |m lc| <= 1e4", 0.0, ge=-1e4, le=1e4)
    m2_kg: Real = field("a mass in kg, 0 <= m <= 1e4", 0.0, ge=0, le=1e4)


BODY_MODELS = {"diagonal": DiagonalBody, "planar2r": Planar2RBody}


class MechanismTop(Model):
    name: Optional[Text] = field("a mechanism name (a non-empty string of at most 64 characters)", min_length=1, max_length=64)
    substep_s: Real = field(f"a plant sub-step in s, {MIN_SUBSTEP_S:g} <= substep_s <= {MAX_SUBSTEP_S:g}", 1.0e-4,
                            ge=MIN_SUBSTEP_S, le=MAX_SUBSTEP_S)
    joint_names: list[Text] = field(f"a list of joint names (strings), one per joint", [], max_length=MAX_JOINTS)
    source: Optional[Text] = field("a string naming where the data comes from", max_length=500)
    body: Any = field("a table [body]")
    line_defaults: dict = field("a table of line fields", {})
    lines: Any = field("an array of tables [[lines]]")
    structure_matrix: Optional[list[list[Real]]] = field("a list of rows of numbers", max_length=MAX_JOINTS)


class LineEntry(LineParams, LineGeometry):
    """One [[lines]] table: a line's fields and its geometry."""


class LineDefaults(LineParams):
    name: None = field("no name (each line names itself)")
