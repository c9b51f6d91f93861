"""User-defined mechanisms from TOML files.

Two ways to give the transmission:

* ``structure_matrix = [[...], ...]`` (n x k) at top level, or
* per line, ``first_joint`` (1-based) and ``stages`` of tooth-number pairs,
  from which the column is derived (Chen eq. (7)-(10), see
  :func:`mechanism.model.structure_matrix_from_stages`), optionally
  ``motor_axis = -1`` to flip the motor's positive sense (Chang & Tsai eq. (17)).

Example::

    name = "my-arm"
    substep_s = 1e-4
    [body]
    kind = "diagonal"            # or "planar2r"
    inertia_kgm2 = [0.02, 0.01]
    [line_defaults]              # any TransmissionLine field
    clearance_rad = 0.04
    [[lines]]
    name = "m1"
    preload_sense = 1
    first_joint = 1
    stages = [[[96, 15], [96, 15]], [[16, 64], [12, 24]]]

Every error names the file, the key and what was expected; unknown keys are errors.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from . import schema
from .model import DiagonalInertia, LinearTransmission, Mechanism, MechanismError, Planar2R, TransmissionLine, structure_matrix_from_stages

LINE_FIELDS = {f.name for f in dataclasses.fields(TransmissionLine)}
LINE_GEOMETRY_KEYS = {"first_joint", "stages", "motor_axis", "column"}
TOP_KEYS = {"name", "substep_s", "joint_names", "body", "line_defaults", "lines", "structure_matrix", "source"}
BODY_KINDS = {
    "diagonal": (DiagonalInertia, {"inertia_kgm2"}),
    "planar2r": (Planar2R, {f.name for f in dataclasses.fields(Planar2R)}),
}


def _fail(path: Path, key: str, message: str) -> MechanismError:
    return MechanismError(f"{path}: [{key}] {message}")


def read_toml(path: Path, what: str, error: type[Exception] = MechanismError) -> dict[str, Any]:
    """The table of a TOML file; a missing, folder, non-UTF-8, oversized, too deeply nested or
    malformed file raises ``error`` naming it (``what`` says which file it is, e.g. "mechanism file")."""
    return schema.read_toml(path, what, error)


def load_file(path: str | Path) -> Mechanism:
    path = Path(path)
    return from_dict(read_toml(path, "mechanism file"), path)


def from_dict(data: dict[str, Any], path: Path | str = "<mechanism>") -> Mechanism:
    path = Path(path)
    top = schema.validate(schema.MechanismTop, data, path, "", MechanismError)
    lines_data = data.get("lines")
    if not isinstance(lines_data, list) or not lines_data or len(lines_data) > 32:
        raise _fail(path, "lines", "expected an array of tables [[lines]] with at least one line (at most 32)")
    defaults = schema.validate(schema.LineDefaults, data.get("line_defaults", {}), path, "line_defaults", MechanismError).given()
    body = _body(path, data.get("body"))
    n = body.n

    lines: list[TransmissionLine] = []
    columns: list[np.ndarray] = []
    for i, entry in enumerate(lines_data):
        where = f"lines[{i}]"
        if not isinstance(entry, dict):
            raise _fail(path, where, "expected a table")
        given = schema.validate(schema.LineEntry, entry, path, where, MechanismError)
        params = {**defaults, **given.model_dump(exclude_none=True, include=LINE_FIELDS)}
        params.setdefault("name", f"m{i + 1}")
        try:
            lines.append(TransmissionLine(**params))
        except (MechanismError, TypeError) as exc:
            raise _fail(path, where, str(exc)) from None
        columns.append(_line_column(path, where, entry, n, "structure_matrix" in data))

    if top.joint_names and len(top.joint_names) != n:
        raise MechanismError(f"{path}: joint_names = {list(top.joint_names)!r}: expected {n} joint names, one per joint")
    if "structure_matrix" in data:
        a = _matrix(path, data["structure_matrix"], n, len(lines))
    else:
        a = np.column_stack(columns)
    try:
        return Mechanism(
            name=top.name or path.stem,
            transmission=LinearTransmission(tuple(tuple(float(v) for v in row) for row in a)),
            body=body,
            lines=tuple(lines),
            joint_names=tuple(top.joint_names),
            substep_s=top.substep_s,
            source=top.source or f"user file {path}",
        )
    except MechanismError as exc:
        raise MechanismError(f"{path}: {exc}") from None


def _body(path: Path, body: Any):
    if not isinstance(body, dict) or "kind" not in body:
        raise _fail(path, "body", f"expected a table with kind = one of {sorted(BODY_KINDS)}")
    kind = body["kind"]
    if not isinstance(kind, str) or kind not in BODY_KINDS:
        raise _fail(path, "body.kind", f"{kind!r}: expected one of {sorted(BODY_KINDS)}")
    cls, _ = BODY_KINDS[kind]
    params = schema.validate(schema.BODY_MODELS[kind], body, path, "body", MechanismError).model_dump(exclude={"kind"})
    if kind == "diagonal":
        params["inertia_kgm2"] = tuple(params["inertia_kgm2"])
    try:
        return cls(**params)
    except TypeError as exc:
        raise _fail(path, "body", f"{exc}") from None
    except MechanismError as exc:
        raise _fail(path, "body", str(exc)) from None


def _line_column(path: Path, where: str, entry: dict, n: int, matrix_given: bool) -> np.ndarray | None:
    geometry = LINE_GEOMETRY_KEYS & set(entry)
    if matrix_given:
        if geometry:
            raise _fail(path, where, f"{sorted(geometry)} given although a top-level structure_matrix is given; use one or the other")
        return None
    if "column" in entry:
        col = np.asarray(entry["column"], dtype=float) if _numbers(entry["column"]) else None
        if col is None or col.shape != (n,):
            raise _fail(path, f"{where}.column", f"{entry['column']!r}: expected {n} numbers")
        return col
    if "stages" not in entry or "first_joint" not in entry:
        raise _fail(path, where, "expected first_joint and stages (tooth numbers), or column, or a top-level structure_matrix")
    first = entry["first_joint"]
    if not isinstance(first, int):
        raise _fail(path, f"{where}.first_joint", f"{first!r}: expected an integer joint number 1..{n}")
    axis = entry.get("motor_axis", 1)
    if axis not in (-1, 1):
        raise _fail(path, f"{where}.motor_axis", f"{axis!r}: expected +1 or -1")
    stages = entry["stages"]
    if not isinstance(stages, list):
        raise _fail(path, f"{where}.stages", "expected a list of stages, each a list of [N_a, N_b] gear pairs")
    try:
        return axis * structure_matrix_from_stages(n, first - 1, stages, where=f"{path}: [{where}]")
    except TypeError:
        raise _fail(path, f"{where}.stages", "expected a list of stages, each a list of [N_a, N_b] gear pairs") from None


def _numbers(value: Any) -> bool:
    return isinstance(value, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)


def _matrix(path: Path, value: Any, n: int, k: int) -> np.ndarray:
    if not isinstance(value, list) or not all(_numbers(row) for row in value):
        raise _fail(path, "structure_matrix", "expected a list of rows of numbers")
    a = np.asarray(value, dtype=float) if len({len(r) for r in value}) == 1 else None
    if a is None or a.shape != (n, k):
        raise _fail(path, "structure_matrix", f"expected {n} rows (joints) of {k} numbers (lines)")
    return a
