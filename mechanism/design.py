"""From a task to a machine: gear ratios, tooth numbers, motor sizes and a mechanism file.

A task (TOML, documented in docs/design.md) names the equivalent open-loop chain
(a planar 2R arm: link lengths and the lumped inertia of ``mechanism.Planar2R``),
the design reference pose, the structure-matrix pattern (a label of
``hil enumerate`` or a 0/1 matrix) or a structure matrix, end-effector velocity
and acceleration specifications at poses (Chang & Tsai eq. (14)), a process force,
the preload margin and a motor: one to size, or a catalogue to choose from.

:func:`synthesise` then
1. takes K_v from the acceleration capacity (Chen eq. (33)) and the gear ratios
   from the isotropy condition (eq. (13)/(16)) for the pattern, with the motor
   axes chosen so that the null vector is positive (Chang & Tsai sec. 3);
2. rounds every stage to spur pairs (``mechanism.gearing``) and reports the error;
3. sizes every line from the specifications (Chang & Tsai sec. 6, preload
   included, redundant and after each single failure: ``mechanism.synthesis``)
   with the rotors' inertia seen through the realised matrix;
4. picks the smallest catalogue motor that covers each line (and repeats from 1
   with the chosen rotor inertias until the choice settles);
5. reports the isotropy reached, the torque domain and the mechanism TOML.
"""
from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from . import analysis, gearing, synthesis
from .builtins import SERVO_LINE, _mesh_damping
from .files import read_toml
from .model import LinearTransmission, Mechanism, MechanismError, Planar2R

TOP_KEYS = {"name", "mechanism", "spec", "motor", "catalogue", "gears", "verify"}
MECH_KEYS = {"family", "a1_m", "a2_m", "alpha_kgm2", "beta_kgm2", "delta_kgm2", "design_pose_deg", "pattern",
             "structure_matrix", "joint_names"}
SPEC_KEYS = {"poses_deg", "acceleration_mps2", "velocity_mps", "weight_acceleration", "weight_velocity",
             "process_force_n", "preload_margin_nm", "headroom"}
MOTOR_KEYS = {"name", "rotor_inertia_kgm2", "rated_torque_nm", "max_torque_nm"}
GEAR_KEYS = {"min_teeth", "max_teeth", "max_pairs"}
VERIFY_KEYS = {"duration_s", "fault_at_s", "amplitude_deg", "max_tracking_error_rad", "max_tracking_error_after_fault_rad"}
MAX_ITERATIONS = 5


class TaskError(ValueError):
    """A task file or table is wrong; the message names the file, the key and what was expected."""


class _T:
    def __init__(self, data: Any, where: str, path: str, allowed: set[str]):
        if not isinstance(data, dict):
            raise TaskError(f"{path}: [{where}] expected a table, got {data!r}")
        unknown = sorted(set(data) - allowed)
        if unknown:
            raise TaskError(f"{path}: [{where}] unknown key(s) {unknown}; expected some of {sorted(allowed)}")
        self.data, self.where, self.path = data, where, path

    def fail(self, key: str, expected: str) -> TaskError:
        return TaskError(f"{self.path}: {self.where}.{key} = {self.data.get(key)!r}: expected {expected}")

    def number(self, key: str, default: float | None = None, positive: bool = True, allow_zero: bool = False) -> float:
        if key not in self.data:
            if default is None:
                raise TaskError(f"{self.path}: {self.where}.{key} is missing: expected a number")
            return default
        v = self.data[key]
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        ok = ok and (not positive or v > 0 or (allow_zero and v == 0))
        if not ok:
            raise self.fail(key, "a finite number" + (" >= 0" if allow_zero else " > 0" if positive else ""))
        return float(v)

    def matrix(self, key: str, rows: int | None, cols: int | None, default: Any = None) -> np.ndarray | None:
        """A matrix, or with rows = 1 a plain list of ``cols`` numbers (returned as one row)."""
        if key not in self.data:
            return default
        value = self.data[key]
        try:
            if rows == 1:
                if not isinstance(value, list) or any(isinstance(v, list) for v in value):
                    raise ValueError(f"{key}: expected a list of {cols} numbers")
                value = [value]
            return analysis.as_matrix(value, key, n=rows, k=cols)
        except ValueError as exc:
            raise self.fail(key, f"a matrix ({exc})") from None


def load_task(path: str | Path) -> dict:
    path = Path(path)
    return parse_task(read_toml(path, "task file", TaskError), str(path))


def parse_task(data: dict, path: str = "<task>") -> dict:
    """Validate a task table; returns plain values (see docs/design.md for the keys)."""
    top = _T(data, "top level", path, TOP_KEYS)
    name = data.get("name", Path(path).stem)
    if not isinstance(name, str) or not name:
        raise top.fail("name", "a non-empty string")
    m = _T(data.get("mechanism"), "mechanism", path, MECH_KEYS)
    if m.data.get("family", "planar2r") != "planar2r":
        raise m.fail("family", '"planar2r" (the 2R equivalent open-loop chain of Chen sec. 6.2)')
    try:
        body = Planar2R(a1_m=m.number("a1_m"), a2_m=m.number("a2_m"), alpha_kgm2=m.number("alpha_kgm2"),
                        beta_kgm2=m.number("beta_kgm2", allow_zero=True), delta_kgm2=m.number("delta_kgm2"))
    except MechanismError as exc:
        raise TaskError(f"{path}: [mechanism] {exc}") from None
    pose = m.matrix("design_pose_deg", 1, 2)
    if pose is None:
        raise TaskError(f"{path}: mechanism.design_pose_deg is missing: expected [q1, q2] in degrees")
    if "pattern" in m.data and "structure_matrix" in m.data:
        raise TaskError(f"{path}: [mechanism] give pattern or structure_matrix, not both")
    pattern = m.data.get("pattern")
    if pattern is not None:
        try:
            synthesis._pattern(pattern, 2)
        except ValueError as exc:
            raise m.fail("pattern", f"a pattern label or 0/1 rows ({exc})") from None
    matrix = m.matrix("structure_matrix", 2, None)
    if pattern is None and matrix is None:
        raise TaskError(f"{path}: [mechanism] expected pattern (e.g. \"g2s-2\") or structure_matrix")
    joints = m.data.get("joint_names", ["shoulder", "elbow"])
    if not (isinstance(joints, list) and len(joints) == 2 and all(isinstance(j, str) and j for j in joints)):
        raise m.fail("joint_names", "two names")

    s = _T(data.get("spec"), "spec", path, SPEC_KEYS)
    poses = s.matrix("poses_deg", None, 2)
    if poses is None:
        raise TaskError(f"{path}: spec.poses_deg is missing: expected a list of [q1, q2] poses in degrees")
    spec = {
        "poses_rad": np.radians(poses), "accel": s.number("acceleration_mps2", allow_zero=True),
        "speed": s.number("velocity_mps", allow_zero=True),
        "w_accel": s.matrix("weight_acceleration", 2, 2), "w_speed": s.matrix("weight_velocity", 2, 2),
        "force": s.matrix("process_force_n", 1, 2, np.zeros((1, 2)))[0],
        "preload": s.number("preload_margin_nm", 0.02, allow_zero=True), "headroom": s.number("headroom", 2.0),
    }
    if spec["headroom"] < 1:
        raise s.fail("headroom", "a factor >= 1 on the sized torque")
    motors = []
    if "motor" in data:
        mo = _T(data["motor"], "motor", path, MOTOR_KEYS)
        motors.append({"name": str(mo.data.get("name", "sized")), "rotor_inertia_kgm2": mo.number("rotor_inertia_kgm2"),
                       "max_torque_nm": None, "rated_torque_nm": None})
    cat = data.get("catalogue", [])
    if not isinstance(cat, list):
        raise top.fail("catalogue", "an array of tables [[catalogue]]")
    for i, entry in enumerate(cat):
        c = _T(entry, f"catalogue[{i}]", path, MOTOR_KEYS)
        motors.append({"name": str(c.data.get("name", f"motor{i + 1}")), "rotor_inertia_kgm2": c.number("rotor_inertia_kgm2"),
                       "max_torque_nm": c.number("max_torque_nm"), "rated_torque_nm": c.number("rated_torque_nm")})
    if not motors or (cat and "motor" in data):
        raise TaskError(f"{path}: expected either [motor] (a motor to size) or [[catalogue]] entries to choose from")
    g = _T(data.get("gears", {}), "gears", path, GEAR_KEYS)
    gears = {"min_teeth": int(g.number("min_teeth", gearing.MIN_TEETH)), "max_teeth": int(g.number("max_teeth", gearing.MAX_TEETH)),
             "max_pairs": int(g.number("max_pairs", 2))}
    v = _T(data.get("verify", {}), "verify", path, VERIFY_KEYS)
    verify = {"duration_s": v.number("duration_s", 3.0), "fault_at_s": v.number("fault_at_s", 1.5),
              "amplitude_deg": v.matrix("amplitude_deg", 1, 2, np.array([[10.0, 8.0]]))[0],
              "max_tracking_error_rad": v.number("max_tracking_error_rad", 0.02),
              "max_tracking_error_after_fault_rad": v.number("max_tracking_error_after_fault_rad", 0.1)}
    if verify["fault_at_s"] >= verify["duration_s"]:
        raise v.fail("fault_at_s", f"a time before duration_s = {verify['duration_s']}")
    return {"name": name, "path": path, "body": body, "pose_rad": np.radians(pose[0]), "pattern": pattern,
            "matrix": matrix, "joint_names": tuple(joints), "spec": spec, "motors": motors, "sized": "motor" in data,
            "gears": gears, "verify": verify}


def _machine(task: dict, a: np.ndarray, inertias: np.ndarray, max_torque: np.ndarray, rated: np.ndarray) -> Mechanism:
    lines = tuple(replace(SERVO_LINE, name=f"m{i + 1}", preload_sense=1, rotor_inertia_kgm2=float(j),
                          damping_nms_per_rad=_mesh_damping(SERVO_LINE.stiffness_nm_per_rad, float(j)),
                          max_torque_nm=float(t), rated_torque_nm=float(r))
                  for i, (j, t, r) in enumerate(zip(inertias, max_torque, rated)))
    return Mechanism(name=task["name"], transmission=LinearTransmission(tuple(map(tuple, a.tolist()))), body=task["body"],
                     lines=lines, joint_names=task["joint_names"], substep_s=1.0e-4, source=f"hil design {task['path']}")


def _round_up(x: float) -> float:
    e = math.floor(math.log10(x)) - 2
    return round(math.ceil(x / 10**e) * 10**e, 12)


def synthesise(task: dict) -> dict:
    """The design of ``task`` (see the module doc); raises TaskError when no motor covers a line."""
    body, pose, spec = task["body"], task["pose_rad"], task["spec"]
    jtj = body.jacobian(pose).T @ body.jacobian(pose)
    mp = body.mass_matrix(pose)
    k = 3 if task["pattern"] is None else int(synthesis._pattern(task["pattern"], 2).shape[1])
    if task["matrix"] is not None:
        k = task["matrix"].shape[1]
    motors = sorted(task["motors"], key=lambda mo: (mo["max_torque_nm"] or 0.0))
    choice = [motors[0]] * k
    history = []
    for _ in range(MAX_ITERATIONS):
        inertias = np.array([mo["rotor_inertia_kgm2"] for mo in choice])
        kv = synthesis.optimal_kv(jtj, mp, inertias)
        if task["pattern"] is not None:
            iso = synthesis.isotropic_matrix(jtj, task["pattern"], u=inertias / kv["lm"])
            ideal = np.asarray(iso["matrix"]) / kv["kv"]
        else:
            iso, ideal = None, np.asarray(task["matrix"], dtype=float)
        senses = analysis.default_senses(ideal)
        if 0 in senses:
            raise TaskError(f"{task['path']}: the structure matrix has a zero in its null vector (rule R2): "
                            "no line can hold a preload")
        ideal = ideal * np.asarray(senses, dtype=float)  # motor axes turned so that the null vector is positive
        try:
            teeth = gearing.realise_matrix(ideal, **task["gears"])
        except ValueError as exc:
            raise TaskError(f"{task['path']}: [gears] {exc}") from None
        a = np.asarray(teeth["matrix"])
        probe = _machine(task, a, inertias, np.ones(k), np.ones(k))
        specs = [synthesis.dynamics_coefficients(probe, q, ext_force=spec["force"]) for q in spec["poses_rad"]]
        sizing = synthesis.size_from_specs(a, [1] * k, specs, spec["accel"], spec["speed"], spec["w_accel"],
                                           spec["w_speed"], spec["preload"])
        need = np.asarray(sizing["envelope"]) * spec["headroom"]
        if task["sized"]:
            new = [dict(motors[0], max_torque_nm=_round_up(t), rated_torque_nm=_round_up(t / 3.0)) for t in need]
        else:
            new = []
            for j, t in enumerate(need):
                fit = [mo for mo in motors if mo["max_torque_nm"] >= t]
                if not fit:
                    raise TaskError(f"{task['path']}: line m{j + 1} needs {t:.4g} N m (with headroom {spec['headroom']:g}); "
                                    f"the largest catalogue motor gives {motors[-1]['max_torque_nm']:g} N m")
                new.append(fit[0])
        history.append([mo["name"] for mo in new])
        settled = [mo["rotor_inertia_kgm2"] for mo in new] == list(inertias)
        choice = new
        if settled:
            break
    max_t = np.array([mo["max_torque_nm"] for mo in choice])
    rated = np.array([mo["rated_torque_nm"] for mo in choice])
    mech = _machine(task, a, inertias, max_t, rated)
    lo, hi = analysis.actuator_bounds([1] * k, max_t, spec["preload"])
    domain = analysis.torque_domain(a, lo, hi).to_dict(list(task["joint_names"]))
    reached = analysis.isotropy(jtj, a)
    mi = (a * inertias) @ a.T
    return {
        "name": task["name"], "jtj": jtj.tolist(), "mp_kgm2": mp.tolist(), "kv": kv,
        "kv_reached": reached["kv_mean"], "isotropy": {"condition_number": reached["condition_number"],
                                                       "eq13_residual": reached["eq13_residual"]},
        "acceleration_capacity": synthesis.acceleration_capacity(jtj, a, mp + mi),
        "isotropic_solution": iso, "ideal_matrix": ideal.tolist(), "matrix": a.tolist(), "teeth": teeth,
        "sizing": sizing, "required_nm": need.tolist(), "motors": [mo["name"] for mo in choice],
        "max_torque_nm": max_t.tolist(), "rated_torque_nm": rated.tolist(), "motor_choice_history": history,
        "failure_conditioning": synthesis.failure_conditioning(a), "domain": domain, "mechanism": mech,
        "mechanism_toml": mechanism_toml(task, teeth, inertias, max_t, rated),
    }


def _toml_value(v: Any) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return repr(float(v))


def mechanism_toml(task: dict, teeth: dict, inertias, max_t, rated) -> str:
    """The designed machine as a mechanism file (``mechanism.files``), lines from tooth numbers."""
    b: Planar2R = task["body"]
    out = [f"name = {_toml_value(task['name'])}", "substep_s = 1e-4",
           f"joint_names = {_toml_value(list(task['joint_names']))}",
           f"source = {_toml_value('hil design ' + str(task['path']))}", "", "[body]", 'kind = "planar2r"']
    out += [f"{f} = {_toml_value(getattr(b, f))}" for f in ("a1_m", "a2_m", "alpha_kgm2", "beta_kgm2", "delta_kgm2")]
    out += ["", "[line_defaults]"]
    out += [f"{f} = {_toml_value(getattr(SERVO_LINE, f))}" for f in
            ("clearance_rad", "stiffness_nm_per_rad", "viscous_friction_nms_per_rad", "coulomb_friction_nm", "encoder_counts_per_rev")]
    for j, ln in enumerate(teeth["lines"]):
        out += ["", "[[lines]]", f'name = "m{j + 1}"', "preload_sense = 1", f"first_joint = {ln['first_joint']}",
                f"motor_axis = {ln['motor_axis']}", f"stages = {_toml_value(ln['stages'])}",
                f"rotor_inertia_kgm2 = {_toml_value(inertias[j])}",
                f"damping_nms_per_rad = {_toml_value(_mesh_damping(SERVO_LINE.stiffness_nm_per_rad, float(inertias[j])))}",
                f"rated_torque_nm = {_toml_value(rated[j])}", f"max_torque_nm = {_toml_value(max_t[j])}"]
    return "\n".join(out) + "\n"


def example_task_toml() -> str:
    """The shipped example: Chen's 2R arm (sec. 6.2 geometry, arm2's inertia) with Chang & Tsai's
    g2s-2 drive train (three lines), a servo to size."""
    from .builtins import arm2_body

    b = arm2_body()
    return f'''name = "arm2-designed"

[mechanism]
family = "planar2r"
a1_m = 0.2286
a2_m = 0.1778
alpha_kgm2 = {b.alpha_kgm2!r}
beta_kgm2 = {b.beta_kgm2!r}
delta_kgm2 = {b.delta_kgm2!r}
design_pose_deg = [0.0, 112.885]
pattern = "g2s-2"

[spec]
poses_deg = [[0.0, 112.885], [0.0, 102.0], [0.0, 124.0]]  # the design pose and the verification sine's ends
acceleration_mps2 = 3.0
velocity_mps = 0.4
process_force_n = [0.0, 0.0]
preload_margin_nm = 0.02
headroom = 2.0

[motor]
name = "servo"
rotor_inertia_kgm2 = 1e-5

[verify]
duration_s = 3.0
fault_at_s = 1.5
amplitude_deg = [10.0, 8.0]
'''
