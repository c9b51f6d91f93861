"""Scenario files (TOML), the in-process lockstep run of supervisor + rig, and the
one evaluation of a run against its criteria.

A scenario names the mechanism, the bus, timing, trajectory, loads, noise and
model errors, faults, and pass criteria. Every error names the file, the key,
the bad value and what was expected; unknown keys are errors.

The evaluation (``Evaluation`` fed cycle by cycle, then ``evaluate``) is shared by
the in-process run (fed live from the supervisor and the rig) and the
cross-process run (fed from the supervisor's record and the rig's report, see
tools/crossprocess.py). This module imports the rig (drive/, plant dynamics)
only inside ``build_rig``, so the supervisor side can load scenarios without it.
"""
from __future__ import annotations

import dataclasses
import itertools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import can
import numpy as np

from redundant_hil import mechanism
from redundant_hil.mechanism import DiagonalInertia, Mechanism, Planar2R
from redundant_hil.mechanism import parallel_paths
from redundant_hil.mechanism.files import read_toml
from redundant_hil.mechanism.schema import MAX_DURATION_S, MAX_PLANT_SUBSTEPS
from redundant_hil.protocol import lockstep_bus

from . import schema
from redundant_hil.protocol.busload import check_load, cyclic_load_fraction
from redundant_hil.plant import SensorConfig
from redundant_hil.supervisor.control import CUTTING_TIMINGS, CuttingPath, Hold, Piecewise, Quintic, Sine
from redundant_hil.supervisor.timing_law import TimedPath, TimingError, resolve_timing
from redundant_hil.supervisor.fdir import FdirConfig
from redundant_hil.supervisor.master import CanopenMaster, MasterConfig, WaitBounds
from redundant_hil.supervisor.operation import Operation
from redundant_hil.supervisor.stops import EXIT_OF_CAUSE, EXIT_SYSTEM, RunEnd
from redundant_hil.supervisor.supervisor import DEGRADED, REDUNDANT, SAFE_STOP, STARTUP_S, Supervisor, SupervisorConfig

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"
ACTUATOR_FAULTS = {"power_loss", "internal", "torque_loss", "torque_stuck", "encoder_frozen"}
DRIVE_COMM_FAULTS = {"tpdo_loss", "tpdo_delay", "babbling"}
BUS_FAULTS = {"loss_burst", "delay", "random_loss"}
# Detection budgets (fault onset -> decision) at the 1 kHz default, in cycles.
LATENCY_BUDGET_CYCLES = {"power_loss": 3, "internal": 1, "torque_loss": 20, "torque_stuck": 20, "encoder_frozen": 20}
# Which detector a fault class should trip.
DETECTOR_OF = {"power_loss": "silent", "internal": "drive_fault", "torque_loss": "torque_loss", "torque_stuck": "torque_stuck", "encoder_frozen": "encoder_frozen"}


# Ends a scenario may expect (criteria.expected_stop): the system failures of supervisor.stops.
SYSTEM_STOP_CAUSES = tuple(cause for cause, code in EXIT_OF_CAUSE.items() if code == EXIT_SYSTEM)
MAX_FAULTS = 64
MAX_SEGMENTS = 1000


class ScenarioError(ValueError):
    pass


@dataclass(frozen=True)
class Fault:
    at_s: float
    target: str  # a line name or "bus"
    kind: str
    params: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Criteria:
    max_tracking_error_rad: float = 0.02
    max_tracking_error_after_fault_rad: float = 0.1
    max_contact_losses_redundant: int = 0
    expected_modes: tuple[str, ...] | None = None
    max_detection_latency_s: float | None = None
    max_overruns: int = 0
    min_contact_losses: int = 0  # for baselines that must show backlash
    max_contact_losses_degraded_healthy: int | None = None  # still-redundant degraded modes: losses on the healthy lines
    expected_stop: str | None = None  # a run meant to end by a failure of the system (supervisor.stops cause)


@dataclass(frozen=True)
class Scenario:
    name: str
    path: Path | None
    mechanism: Mechanism
    model: Mechanism
    description: str = ""
    bus: dict = field(default_factory=lambda: {"interface": "virtual", "channel": None, "bitrate": 1_000_000})
    period_s: float = 1e-3
    timing_mode: str = "lockstep"
    duration_s: float = 3.0
    trajectory: Any = None
    kp_per_s2: tuple[float, ...] = ()
    kd_per_s: tuple[float, ...] = ()
    ki_per_s3: tuple[float, ...] | None = None
    preload_margin_nm: float = 0.02
    q0_rad: tuple[float, ...] | None = None
    load_constant_nm: tuple[float, ...] | None = None
    load_sine_nm: tuple[float, ...] | None = None
    load_sine_hz: float = 1.0
    load_sine_phase_rad: tuple[float, ...] | None = None
    load_start_s: float = 0.0  # the load fades in over load_ramp_s from here (rig time)
    load_ramp_s: float = 0.0
    load_path_force_n: float = 0.0  # cutting force tangent to a "path" trajectory (Mao: 100 N)
    feedforward_load: bool = False  # the supervisor knows the planned load (SupervisorConfig.planned_load)
    sensors: SensorConfig = SensorConfig()
    tpdo_loss: float = 0.0
    faults: tuple[Fault, ...] = ()
    criteria: Criteria = Criteria()
    node_ids: tuple[int, ...] = ()
    fdir: FdirConfig = FdirConfig()
    bus_load: float = 0.0  # static worst-case load of the cyclic traffic (protocol.busload)
    warnings: tuple[str, ...] = ()
    drive_profiles: tuple[str, ...] | None = None  # per line, protocol.profiles (None: the project's drives)
    master: dict = field(default_factory=dict)  # MasterConfig keyword arguments (a machine file's)
    expectations: dict = field(default_factory=dict)  # node -> supervisor.boot.DriveExpectation


# ---------------------------------------------------------------------------- loading
class _Table:
    """A TOML table that remembers where it came from and which keys were used."""

    def __init__(self, data: dict, where: str, path: Path | None):
        if not isinstance(data, dict):
            raise ScenarioError(f"{path}: [{where}] expected a table, got {data!r}")
        self.data, self.where, self.path = data, where, path
        self.used: set[str] = set()

    def fail(self, key: str, value: Any, expected: str) -> ScenarioError:
        prefix = f"{self.where}." if self.where else ""
        return ScenarioError(f"{self.path}: {prefix}{key} = {value!r}: expected {expected}")

    def get(self, key: str, default: Any = None, kind: Callable | None = None, expected: str = "") -> Any:
        self.used.add(key)
        if key not in self.data:
            return default
        value = self.data[key]
        if kind is None:
            return value
        try:
            ok = kind(value)
        except (TypeError, ValueError):
            ok = None
        if ok is None:
            raise self.fail(key, value, expected)
        return ok

    def table(self, key: str) -> "_Table":
        self.used.add(key)
        where = f"{self.where}.{key}" if self.where else key
        return _Table(self.data.get(key, {}), where, self.path)

    def finish(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise ScenarioError(f"{self.path}: [{self.where or 'top level'}] unknown key(s) {unknown}; known: {sorted(self.used)}")


# The value kinds of the table readers: tools.schema's typed, bounded checks.
_number = schema.number
_positive = schema.positive
_nonneg = schema.nonneg
_probability = schema.probability
_count = schema.integer(0, 10**9)
_scale = schema.bounded(0.0, 100.0, lo_open=True)
ANGLE_LIMIT_RAD = 1000.0
TRAJECTORY_DURATION = f"a duration in s > 0, at most {MAX_DURATION_S:g}"


def _vector(n: int, lo: float | None = None, hi: float | None = None, lo_open: bool = False):
    return schema.vector(n, lo, hi, lo_open)


def _angles(n: int):
    return schema.vector(n, -ANGLE_LIMIT_RAD, ANGLE_LIMIT_RAD)


def load_scenario(path: str | Path) -> Scenario:
    path = Path(path)
    return parse_scenario(read_toml(path, "scenario file", ScenarioError), path)


def parse_scenario(data: dict, path: Path | None = None) -> Scenario:
    top = _Table(data, "", path)
    name = top.get("name", path.stem if path else "scenario", lambda v: v if isinstance(v, str) and v else None, "a non-empty string")
    description = top.get("description", "", lambda v: v if isinstance(v, str) else None, "a string")
    mech = load_mechanism_key(top, path)
    n, k = mech.n, mech.k

    bus_t = top.table("bus")
    bus = {
        "interface": bus_t.get("interface", "virtual", lambda v: v if v in schema.INTERFACES else None, f"a python-can interface, one of {list(schema.INTERFACES)}"),
        "channel": bus_t.get("channel", None, lambda v: v if isinstance(v, str) and len(v) <= 256 or schema.integer(0, 2**31)(v) is not None else None, "a channel name"),
        "bitrate": bus_t.get("bitrate", 1_000_000, schema.integer(10_000, 1_000_000), "an integer bitrate 10000..1000000"),
    }
    bus_t.finish()

    timing = top.table("timing")
    period_s = timing.get("period_s", 1e-3, schema.period, schema.PERIOD_EXPECTED)
    timing_mode = timing.get("mode", "lockstep", lambda v: v if v in ("lockstep", "realtime") else None, '"lockstep" or "realtime"')
    duration_s = timing.get("duration_s", 3.0, schema.duration, schema.DURATION_EXPECTED)
    if duration_s / mech.substep_s > MAX_PLANT_SUBSTEPS:
        raise timing.fail("duration_s", duration_s, f"at most {MAX_PLANT_SUBSTEPS:g} plant sub-steps of {mech.substep_s:g} s (the mechanism's substep_s), "
                          f"a duration <= {MAX_PLANT_SUBSTEPS * mech.substep_s:g} s")
    timing.finish()
    # Bit-accurate worst-case load of SYNC + k RPDO + k TPDO + heartbeats: a scenario the
    # bus cannot carry is an error, one near the limit a warning (the product's bus-load thresholds).
    bus_load = cyclic_load_fraction(bus["bitrate"], period_s, k)
    load_status, load_message = check_load(bus_load, f"{k} drives at {1 / period_s:g} Hz on {bus['bitrate']} bit/s")
    if load_status == "error":
        raise timing.fail("period_s", period_s, f"a period the bus can carry: {load_message}")
    scenario_warnings = (load_message,) if load_status == "warning" else ()

    traj = _trajectory(top.table("trajectory"), n)

    control = top.table("control")
    kp = control.get("kp_per_s2", (400.0,) * n, _vector(n, 0.0, schema.MAX_GAIN, lo_open=True), f"{n} numbers (1/s^2), each 0 < kp <= {schema.MAX_GAIN:g}")
    kd = control.get("kd_per_s", (40.0,) * n, _vector(n, 0.0, schema.MAX_GAIN), f"{n} numbers (1/s), each 0 <= kd <= {schema.MAX_GAIN:g}")
    ki = control.get("ki_per_s3", None, _vector(n, 0.0, schema.MAX_GAIN), f"{n} numbers (1/s^3), each 0 <= ki <= {schema.MAX_GAIN:g}")
    max_torque = min(line.max_torque_nm for line in mech.lines)
    preload = control.get("preload_margin_nm", 0.02, lambda v: x if (x := _nonneg(v)) is not None and x < max_torque else None,
                          f"a torque margin in N m >= 0, below {max_torque:g} (the smallest max_torque_nm of {mech.name})")
    q0 = control.get("q0_rad", None, _angles(n), f"{n} joint angles (rad)")
    feedforward_load = control.get("feedforward_load", False, lambda v: v if isinstance(v, bool) else None, "true or false")
    if q0 is None and isinstance(traj, (CuttingPath, TimedPath)):
        q0 = tuple(float(v) for v in traj.sample(0.0)[0])  # a platform path starts where it is homed
    control.finish()

    load = top.table("load")
    lim = schema.MAX_LOAD_NM
    load_constant = load.get("constant_nm", None, _vector(n, -lim, lim), f"{n} joint torques (N m), each |tau| <= {lim:g}")
    load_sine = load.get("sine_amplitude_nm", None, _vector(n, -lim, lim), f"{n} joint torque amplitudes (N m), each |tau| <= {lim:g}")
    load_hz = load.get("sine_frequency_hz", 1.0, schema.bounded(0.0, 1000.0, lo_open=True), "a frequency in Hz > 0, at most 1000")
    load_phase = load.get("sine_phase_rad", None, _angles(n), f"{n} phases (rad)")
    load_start = load.get("start_s", 0.0, schema.time_s, f"a time in s >= 0, at most {MAX_DURATION_S:g}")
    load_ramp = load.get("ramp_s", 0.0, schema.time_s, f"a fade-in time in s >= 0, at most {MAX_DURATION_S:g}")
    path_force = load.get("path_force_n", 0.0, schema.bounded(0.0, 1.0e5), "a force in N >= 0, at most 1e5")
    if path_force and not isinstance(traj, (CuttingPath, TimedPath)):
        raise load.fail("path_force_n", path_force, 'a force along a [trajectory] of kind "path" (it is tangent to that path)')
    load.finish()
    if feedforward_load and load_constant is None and load_sine is None and not path_force:
        raise control.fail("feedforward_load", True, "false, or a [load] to feed forward")

    noise = top.table("noise")
    sensors = SensorConfig(
        motor_noise_counts=noise.get("motor_counts", 0.0, schema.bounded(0.0, 1.0e6), "a standard deviation in counts >= 0, at most 1e6"),
        seed=noise.get("seed", 0, schema.integer(0, 2**32 - 1), "an integer seed, 0..2^32-1"),
    )
    tpdo_loss = noise.get("tpdo_loss", 0.0, _probability, "a probability 0..1")
    noise.finish()

    err = top.table("model_error")
    model = _with_model_errors(
        mech,
        err.get("inertia_scale", 1.0, _scale, "a positive scale factor <= 100"),
        err.get("stiffness_scale", 1.0, _scale, "a positive scale factor <= 100"),
        err.get("clearance_scale", 1.0, _scale, "a positive scale factor <= 100"),
    )
    err.finish()
    try:  # a path of timing "time_optimal": timed now, for the supervisor's model and margins
        traj = resolve_timing(traj, model, preload, cut_force_n=path_force if feedforward_load else 0.0)
    except TimingError as exc:
        raise ScenarioError(f"{path}: [trajectory] timing = \"time_optimal\": {exc}") from None

    line_names = [line.name for line in mech.lines]
    drive_profiles = _drive_profiles(top.table("drives"), line_names)
    faults = []
    top.used.add("faults")
    raw_faults = data.get("faults", [])
    if not isinstance(raw_faults, list) or len(raw_faults) > MAX_FAULTS:
        raise top.fail("faults", raw_faults, f"an array of at most {MAX_FAULTS} tables [[faults]]")
    for i, raw in enumerate(raw_faults):
        ft = _Table(raw, f"faults[{i}]", path)
        within = f"a time in seconds >= 0, within the run (at_s < duration_s = {duration_s:g})"
        at_s = ft.get("at_s", None, lambda v: x if (x := _nonneg(v)) is not None and x < duration_s else None, within)
        if at_s is None:
            raise ft.fail("at_s", None, within)
        target = ft.get("target", None, lambda v: v if v == "bus" or v in line_names else None, f'"bus" or one of {line_names}')
        if target is None:
            raise ft.fail("target", None, f'"bus" or one of {line_names}')
        kinds = BUS_FAULTS if target == "bus" else ACTUATOR_FAULTS | DRIVE_COMM_FAULTS
        kind = ft.get("kind", None, lambda v: v if v in kinds else None, f"one of {sorted(kinds)} for target {target!r}")
        if kind is None:
            raise ft.fail("kind", None, f"one of {sorted(kinds)}")
        raw_params = {key: v for key, v in raw.items() if key not in ("at_s", "target", "kind")}
        params = schema.fault_params(kind, raw_params, path, ft.where, ScenarioError)
        ft.used |= set(raw_params)
        ft.finish()
        faults.append(Fault(at_s, target, kind, params))

    crit = top.table("criteria")
    modes = crit.get("expected_modes", None, lambda v: tuple(v) if isinstance(v, list) and v and all(m in (REDUNDANT, DEGRADED, SAFE_STOP) for m in v) else None, f"a list of modes from {[REDUNDANT, DEGRADED, SAFE_STOP]}")
    criteria = Criteria(
        max_tracking_error_rad=crit.get("max_tracking_error_rad", 0.02, _positive, "an angle in rad > 0"),
        max_tracking_error_after_fault_rad=crit.get("max_tracking_error_after_fault_rad", 0.1, _positive, "an angle in rad > 0"),
        max_contact_losses_redundant=crit.get("max_contact_losses_redundant", 0, _count, "an integer >= 0"),
        expected_modes=modes,
        max_detection_latency_s=crit.get("max_detection_latency_s", None, _positive, "a time in seconds > 0"),
        max_overruns=crit.get("max_overruns", 0, _count, "an integer >= 0"),
        min_contact_losses=crit.get("min_contact_losses", 0, _count, "an integer >= 0"),
        max_contact_losses_degraded_healthy=crit.get("max_contact_losses_degraded_healthy", None, _count, "an integer >= 0"),
        expected_stop=crit.get("expected_stop", None, lambda v: v if v in SYSTEM_STOP_CAUSES else None, f"one of {list(SYSTEM_STOP_CAUSES)}"),
    )
    crit.finish()
    top.finish()
    return Scenario(
        name=name, path=path, mechanism=mech, model=model, description=description, bus=bus, period_s=period_s,
        timing_mode=timing_mode, duration_s=duration_s, trajectory=traj, kp_per_s2=kp, kd_per_s=kd, ki_per_s3=ki,
        preload_margin_nm=preload, q0_rad=q0, load_constant_nm=load_constant, load_sine_nm=load_sine,
        load_sine_hz=load_hz, load_sine_phase_rad=load_phase, load_start_s=load_start, load_ramp_s=load_ramp, load_path_force_n=path_force, feedforward_load=feedforward_load, sensors=sensors, tpdo_loss=tpdo_loss, faults=tuple(faults), criteria=criteria,
        node_ids=tuple(range(1, k + 1)), bus_load=bus_load, warnings=scenario_warnings,
        drive_profiles=drive_profiles,
    )  # fmt: skip


def _drive_profiles(t: _Table, line_names: list[str]) -> tuple[str, ...] | None:
    """``[drives] profile = "typical_servo"`` for every line, ``m2 = "awkward"`` for one."""
    from redundant_hil.protocol.profiles import SHIPPED

    names = sorted(SHIPPED)
    known = lambda v: v if v in SHIPPED else None
    default = t.get("profile", None, known, f"a drive profile, one of {names}")
    per_line = [t.get(name, default, known, f"a drive profile, one of {names}") for name in line_names]
    t.finish()
    if all(p is None for p in per_line):
        return None
    return tuple(p or "ideal" for p in per_line)


def load_mechanism_key(top: _Table, path: Path | None) -> Mechanism:
    """The ``mechanism`` key of a scenario or machine file: a built-in name, or a .toml path
    relative to the file."""
    mech_name = top.get("mechanism", None, lambda v: v if isinstance(v, str) else None, "a built-in mechanism name or a .toml path")
    if mech_name is None:
        raise top.fail("mechanism", None, f"one of {mechanism.names()} or a .toml path")
    if mech_name.endswith(".toml") and path is not None and not Path(mech_name).is_absolute():
        mech_name = str(path.parent / mech_name)
    try:
        return mechanism.load(mech_name)
    except mechanism.MechanismError as exc:
        raise top.fail("mechanism", mech_name, str(exc)) from None


def _trajectory(t: _Table, n: int):
    kind = t.get("kind", "hold", lambda v: v if v in ("hold", "sine", "quintic", "path", "piecewise") else None, '"hold", "sine", "quintic", "path" or "piecewise"')
    vec = _angles(n)
    dur = schema.duration
    if kind == "path":
        if n != 3:
            raise t.fail("kind", kind, "a joint-space kind: \"path\" is a planar platform path (x, y, psi) for the 3-RRR / 3-RPR")
        name = t.get("path", None, lambda v: v if v in parallel_paths.ALL_PATHS else None, f"one of {list(parallel_paths.ALL_PATHS)}")
        if name is None:
            raise t.fail("path", None, f"one of {list(parallel_paths.ALL_PATHS)}")
        traj = CuttingPath(
            path=name,
            duration_s=t.get("duration_s", 1.0, dur, TRAJECTORY_DURATION),
            start_s=t.get("start_s", 0.0, schema.time_s, f"a start time in s >= 0, at most {MAX_DURATION_S:g}"),
            timing=t.get("timing", "quintic", lambda v: v if v in CUTTING_TIMINGS else None, f"one of {list(CUTTING_TIMINGS)}"),
            speed_factor=t.get("speed_factor", 1.0, schema.bounded(0.0, 1.0, lo_open=True), "a factor 0 < f <= 1 on the path speed"),
        )
    elif kind == "hold":
        traj = Hold(t.get("q_rad", (0.0,) * n, vec, f"{n} joint angles (rad)"))
    elif kind == "sine":
        traj = Sine(
            offset_rad=t.get("offset_rad", (0.0,) * n, vec, f"{n} joint angles (rad)"),
            amplitude_rad=t.get("amplitude_rad", (0.1,) * n, vec, f"{n} amplitudes (rad)"),
            frequency_hz=t.get("frequency_hz", (0.5,) * n, _vector(n, 0.0, 1000.0), f"{n} frequencies (Hz), each 0 <= f <= 1000"),
            phase_rad=t.get("phase_rad", None, vec, f"{n} phases (rad)"),
            ramp_s=t.get("ramp_s", 0.5, schema.time_s, f"a ramp time in s >= 0, at most {MAX_DURATION_S:g}"),
        )
    elif kind == "quintic":
        traj = Quintic(
            q0_rad=t.get("q0_rad", (0.0,) * n, vec, f"{n} joint angles (rad)"),
            q1_rad=t.get("q1_rad", (0.0,) * n, vec, f"{n} joint angles (rad)"),
            duration_s=t.get("duration_s", 1.0, dur, TRAJECTORY_DURATION),
            start_s=t.get("start_s", 0.0, schema.time_s, f"a start time in s >= 0, at most {MAX_DURATION_S:g}"),
        )
    else:
        segs = f"a non-empty array of at most {MAX_SEGMENTS} tables [[trajectory.segments]]"
        raw = t.get("segments", None, lambda v: v if isinstance(v, list) and 0 < len(v) <= MAX_SEGMENTS else None, segs)
        if raw is None:
            raise t.fail("segments", None, segs)
        segments = []
        for i, seg in enumerate(raw):
            st = _Table(seg, f"{t.where}.segments[{i}]", t.path)
            start = st.get("start_s", 0.0, schema.time_s, f"a start time in s >= 0, at most {MAX_DURATION_S:g}")
            inner = _Table({k: v for k, v in seg.items() if k != "start_s"}, st.where, t.path)
            if inner.data.get("kind") == "piecewise":
                raise st.fail("kind", "piecewise", "a non-piecewise trajectory kind")
            segments.append((start, _trajectory(inner, n)))
            st.used |= set(seg)
        traj = Piecewise(tuple(sorted(segments, key=lambda s: s[0])))
    t.finish()
    return traj


def _with_model_errors(mech: Mechanism, inertia: float, stiffness: float, clearance: float) -> Mechanism:
    body = mech.body
    if inertia != 1.0:
        if isinstance(body, Planar2R):
            body = dataclasses.replace(body, alpha_kgm2=body.alpha_kgm2 * inertia, beta_kgm2=body.beta_kgm2 * inertia, delta_kgm2=body.delta_kgm2 * inertia)
        elif isinstance(body, DiagonalInertia):
            body = DiagonalInertia(tuple(v * inertia for v in body.inertia_kgm2))
    lines = tuple(
        dataclasses.replace(l, stiffness_nm_per_rad=l.stiffness_nm_per_rad * stiffness, clearance_rad=l.clearance_rad * clearance,
                            rotor_inertia_kgm2=l.rotor_inertia_kgm2 * inertia)
        for l in mech.lines
    )  # fmt: skip
    return dataclasses.replace(mech, body=body, lines=lines)


def shipped_scenarios() -> list[Path]:
    return sorted(SCENARIO_DIR.glob("*.toml"))


# ---------------------------------------------------------------------------- running
@dataclass
class RunResult:
    scenario: str
    passed: bool
    criteria: dict[str, dict]
    metrics: dict[str, Any]
    events: list[dict]

    end: dict | None = None  # RunEnd.as_dict(): why the run ended and what the controlled stop sent

    def as_dict(self) -> dict:
        return {"scenario": self.scenario, "passed": self.passed, "criteria": self.criteria, "metrics": self.metrics, "events": self.events,
                "end": self.end}

    def exit_code(self) -> int:
        """0 passed; else the class of a system end (3 boot, 4 system, 5 operator), else 1."""
        if self.passed:
            return 0
        code = EXIT_OF_CAUSE.get((self.end or {}).get("cause"))
        return 1 if code is None else code


_channel_counter = itertools.count()


def _load_fn(sc: Scenario):
    """The external load tau_ext(t) acting on the machine (rig clock), or None. A path
    cutting force is the reaction to the force the tool applies along the planned path
    (the trajectory's time starts after the supervisor's start-up)."""
    if sc.load_constant_nm is None and sc.load_sine_nm is None and not sc.load_path_force_n:
        return None
    n = sc.mechanism.n
    const = np.array(sc.load_constant_nm or (0.0,) * n)
    amp = np.array(sc.load_sine_nm or (0.0,) * n)
    phase = np.array(sc.load_sine_phase_rad or (0.0,) * n)
    w = 2 * math.pi * sc.load_sine_hz

    def load(t: float) -> np.ndarray:
        fade = _smooth_step(t, sc.load_start_s, sc.load_ramp_s)
        tau = const + amp * np.sin(w * t + phase)
        if sc.load_path_force_n:
            tau = tau - sc.trajectory.process_wrench(t - STARTUP_S, sc.load_path_force_n)
        return fade * tau

    return load


def _planned_load_fn(sc: Scenario):
    """What the supervisor is told about the load when ``feedforward_load``: the wrench
    its drives must add, -tau_ext(t), from the same definition the rig uses."""
    load = _load_fn(sc) if sc.feedforward_load else None
    return None if load is None else (lambda t: -load(t))


def _smooth_step(t: float, start_s: float, ramp_s: float) -> float:
    if t < start_s:
        return 0.0
    if ramp_s <= 0.0 or t >= start_s + ramp_s:
        return 1.0
    u = (t - start_s) / ramp_s
    return u * u * (3.0 - 2.0 * u)


def build_rig(sc: Scenario, bus: can.BusABC, consumer_clock=None):
    """The emulated hardware of ``sc`` (drives + plant + its injected faults) on ``bus``;
    ``consumer_clock``: the clock of the drives' heartbeat consumers (wall clock in real time)."""
    from .rig import BusFault, Rig, RigConfig  # drive/ and plant/: only the rig side needs them

    bus_faults = [BusFault(at_s=f.at_s, kind=f.kind, **f.params) for f in sc.faults if f.target == "bus"]
    if sc.tpdo_loss > 0:
        bus_faults.append(BusFault(at_s=0.0, kind="random_loss", probability=sc.tpdo_loss, seed=sc.sensors.seed))
    rig = Rig(
        RigConfig(mechanism=sc.mechanism, node_ids=sc.node_ids, period_s=sc.period_s, sensors=sc.sensors, q0_rad=sc.q0_rad,
                  load=_load_fn(sc), bus_faults=tuple(bus_faults), profiles=_profiles(sc)),
        bus, consumer_clock,
    )  # fmt: skip
    line_index = {line.name: i for i, line in enumerate(sc.mechanism.lines)}
    for f in sc.faults:
        if f.target != "bus":
            rig.inject(line_index[f.target], f.kind, at_s=f.at_s, **f.params)
    return rig


def _profiles(sc: Scenario):
    from redundant_hil.protocol.profiles import profile

    return None if sc.drive_profiles is None else tuple(profile(name) for name in sc.drive_profiles)


def build_supervisor(sc: Scenario, bus: can.BusABC, pump=None, waits: WaitBounds = WaitBounds(),
                     realtime: bool = False) -> tuple[CanopenMaster, Supervisor]:
    """Master + supervisor of ``sc`` on ``bus``; ``pump`` runs an in-process rig (lockstep);
    ``realtime`` for drives that live in wall-clock time (MasterConfig.realtime)."""
    master_config = MasterConfig(**{"period_s": sc.period_s, **sc.master}, node_ids=sc.node_ids, waits=waits, realtime=realtime,
                                 expectations=dict(sc.expectations))
    master = CanopenMaster(bus, master_config) if pump is None else CanopenMaster(bus, master_config, pump=pump)
    sv = Supervisor(
        master,
        SupervisorConfig(model=sc.model, node_ids=sc.node_ids, trajectory=sc.trajectory, kp_per_s2=sc.kp_per_s2, kd_per_s=sc.kd_per_s, ki_per_s3=sc.ki_per_s3,
                         period_s=sc.period_s, preload_margin_nm=sc.preload_margin_nm, fdir=sc.fdir, planned_load=_planned_load_fn(sc)),
    )  # fmt: skip
    return master, sv


def open_lockstep_bus(channel, **kwargs) -> can.BusABC:
    """One node on the in-process bus of a lockstep run (python-can, zero-copy plugin)."""
    return can.Bus(interface=lockstep_bus.INTERFACE_NAME, channel=channel, **kwargs)


def build(sc: Scenario, channel: str | None = None):
    """Rig + master + supervisor on an embedded virtual bus (lockstep, one process)."""
    channel = channel or f"hil-{sc.name}-{next(_channel_counter)}-{time.monotonic_ns()}"
    rig_bus = open_lockstep_bus(channel, bitrate=sc.bus["bitrate"])
    sv_bus = open_lockstep_bus(channel, bitrate=sc.bus["bitrate"])
    rig = build_rig(sc, rig_bus)
    master, sv = build_supervisor(sc, sv_bus, pump=rig.pump)
    return rig, master, sv, (rig_bus, sv_bus)


def run_scenario(sc: Scenario, recorder=None, progress: Callable[[float], None] | None = None, stop=None) -> RunResult:
    rig, master, sv, buses = build(sc)
    try:
        return _run(sc, rig, master, sv, recorder, progress, stop)
    finally:
        for b in buses:
            b.shutdown()


def _run(sc: Scenario, rig, master: CanopenMaster, sv: Supervisor, recorder, progress, stop=None, on_end=None) -> RunResult:
    """The in-process lockstep run: ``Operation`` (boot, cycles, the one way out) with the rig
    pumped inside the master's waits; the evaluation fed live from the supervisor and the rig.
    Its wall time is that of boot and cycles (the way out's brake is not the run's)."""
    if recorder is not None:
        sv.on_event = lambda ev: recorder.event("mode", ev.t_s, mode=ev.mode, cause=ev.cause, actuator=ev.actuator, node_id=ev.node_id, detail=ev.detail)
        for f in sc.faults:
            recorder.event("fault_scheduled", f.at_s, target=f.target, fault=f.kind, **f.params)
    cycles = int(round(sc.duration_s / sc.period_s))
    ev = Evaluation(sc, sv.config.startup_s)

    def cycle() -> None:
        master.send_sync()
        master.collect()
        sv.step()

    def after_cycle(c: int) -> None:
        st = rig.state
        ev.cycle(c, sv.t_s, sv.mode, sv.q_ref, st.q, st.contact_losses)
        if recorder is not None:
            lo, hi = sv.bounds
            recorder.record_cycle(sv.t_s, sv.mode, sv.q_ref, st.q, sv.tau, sv.xi_cmd, lo, hi, st.contact_side, st.mesh_torque_nm)
        if progress is not None and c % 100 == 0:
            progress(c / cycles)

    def ended(end: RunEnd) -> None:
        if recorder is not None:
            recorder.event("stop", end.t_s, **end.event_fields())
        if on_end is not None:
            on_end(end)

    op = Operation(sv, cycle, stop, on_end=ended, warm_up=False)  # the rig lives in SYNC time: no stall can starve it
    end = op.run(cycles, after_cycle)
    return evaluate(sc, ev, supervisor_summary(sv, op.events_in_run), plant_summary(rig), op.run_wall_s, end)


# ---------------------------------------------------------------------------- evaluation
def first_actuator_fault_s(sc: Scenario) -> float:
    return min((f.at_s for f in sc.faults if f.kind in ACTUATOR_FAULTS), default=math.inf)


class Evaluation:
    """The per-cycle part of the criteria: tracking error before/after the first actuator
    fault and contact losses per mode. Fed once per control cycle ``c`` (0-based; the
    supervisor's time ``t_s`` and ``mode`` after its step, its reference ``q_ref``, the
    joint angles ``q`` -- the plant's truth, or the supervisor's estimate when the truth
    is not available -- and the plant's cumulative ``contact_losses`` per line, or None)."""

    def __init__(self, sc: Scenario, startup_s: float):
        k = sc.mechanism.k
        self.startup_cycles = int(round(startup_s / sc.period_s))
        self.first_fault_s = first_actuator_fault_s(sc)
        self.losses_by_mode = {REDUNDANT: np.zeros(k, int), DEGRADED: np.zeros(k, int), SAFE_STOP: np.zeros(k, int)}
        self.losses_before_fault = np.zeros(k, int)  # the backlash-free claim: none while every drive is healthy
        self.err_before = 0.0
        self.err_after = 0.0
        self.has_truth = True  # False once fed without contact losses (supervisor-only evaluation)
        self.non_finite_cycles = 0  # cycles whose q_ref or q had a NaN or an infinity
        self._prev_losses = None
        self._started = False

    def cycle(self, c: int, t_s: float, mode: str, q_ref, q, contact_losses) -> None:
        if c == self.startup_cycles:
            self._started = True  # engagement at start-up is not a loss in operation
            if contact_losses is not None:
                self._prev_losses = np.array(contact_losses, int)
        if not self._started:
            return
        if contact_losses is None:
            self.has_truth = False
        else:
            losses = np.asarray(contact_losses, int)
            new = losses - self._prev_losses
            if np.count_nonzero(new):
                self.losses_by_mode[mode] += new
                if t_s < self.first_fault_s:
                    self.losses_before_fault += new
                self._prev_losses = losses.copy()
        d = np.subtract(q_ref, q).tolist()  # n <= 3: plain floats are cheaper
        if not math.isfinite(sum(d)):  # max() would let a NaN vanish
            self.non_finite_cycles += 1
        elif mode != SAFE_STOP:
            e = max(map(abs, d))
            if t_s < self.first_fault_s:
                self.err_before = max(self.err_before, e)
            else:
                self.err_after = max(self.err_after, e)


def supervisor_summary(sv: Supervisor, events: int | None = None) -> dict:
    """What the evaluation needs from the supervisor, as plain (JSON) data; ``events``: how
    many of its mode events belong to the run (the way out's brake comes after)."""
    return {
        "startup_s": sv.config.startup_s,
        "events": [dataclasses.asdict(e) for e in sv.events[:events]],
        "detections": [{"line": int(d.line), "kind": d.kind, "cycle": int(d.cycle), "detail": d.detail} for d in sv.detections],
        "wrong_sign_setpoints": int(sv.wrong_sign_setpoints),
        "bus_suspect_cycles": int(sv.silence.bus_suspect_cycles),
        # cycles per TPDO age in SYNCs (a latency all drives share; "-1": being acquired after a gap)
        "tpdo_age_cycles": {str(age): n for age, n in sorted(sv.timing.cycles_by_age.items())},
        "compute_p50_us": round(float(np.median(sv.compute_times.samples())) * 1e6, 1) if sv.compute_times.count else None,
        "overruns": int(sv.overruns),
    }


def plant_summary(rig) -> dict:
    """What the evaluation needs from the rig at the end of a run, as plain (JSON) data."""
    st = rig.state
    return {
        "mesh_reversals": st.mesh_reversals.tolist(),
        "time_out_of_contact_s": np.round(st.time_out_of_contact_s, 6).tolist(),
        "dropped_frames": int(rig.dropped_frames),
        "non_finite_plant": rig.plant_failure,
    }


def contact_loss_phases(ev: Evaluation, modes: list[str], faulted: bool) -> dict[str, np.ndarray]:
    """Contact losses per line after the start-up, split into the phases of the run: REDUNDANT
    before the first actuator fault (what ``contact_losses_redundant`` counts), REDUNDANT after
    it (the failed line's mesh opening before it is isolated), then each later mode entered."""
    redundant = ev.losses_by_mode[REDUNDANT]
    phases = {"REDUNDANT before the fault" if faulted else REDUNDANT: ev.losses_before_fault}
    if faulted:
        phases["REDUNDANT after the fault"] = redundant - ev.losses_before_fault
    for mode in (DEGRADED, SAFE_STOP):
        if mode in modes or ev.losses_by_mode[mode].any():
            phases[mode] = ev.losses_by_mode[mode]
    return phases


def evaluate(sc: Scenario, ev: Evaluation, sup: dict, plant: dict | None, wall_s: float, end: RunEnd | dict,
             timing: dict | None = None) -> RunResult:
    """The pass criteria of ``sc`` from the per-cycle ``ev``, the ``supervisor_summary``, the
    ``plant_summary`` (None: no plant truth, contact-loss criteria are not evaluated) and how
    the run ended (``end``: a run cut short by the system or the operator has not completed,
    unless the scenario expects that stop). ``timing`` (cross-process runs): in real time, its
    ``overruns`` are checked against ``max_overruns``."""
    end = end.as_dict() if isinstance(end, RunEnd) else end
    cr = sc.criteria
    line_names = [l.name for l in sc.mechanism.lines]
    truth = plant is not None and ev.has_truth
    results: dict[str, dict] = {}

    def check(name, value, limit, ok):
        results[name] = {"value": value, "limit": limit, "passed": bool(ok)}

    err_before, err_after = ev.err_before, ev.err_after
    check("tracking_error_before_fault_rad", err_before, cr.max_tracking_error_rad, err_before <= cr.max_tracking_error_rad)
    actuator_faults = [f for f in sc.faults if f.kind in ACTUATOR_FAULTS]
    if actuator_faults:
        check("tracking_error_after_fault_rad", err_after, cr.max_tracking_error_after_fault_rad, err_after <= cr.max_tracking_error_after_fault_rad)
    if truth:
        # Losses counted while REDUNDANT and before the first actuator fault: after the onset,
        # the failed line's own mesh opens before the supervisor can know (and that is the fault).
        red = int(ev.losses_before_fault.sum()) if sc.mechanism.k > sc.mechanism.n else 0
        check("contact_losses_redundant", red, cr.max_contact_losses_redundant, red <= cr.max_contact_losses_redundant)
        if cr.min_contact_losses:
            total = int(sum(v.sum() for v in ev.losses_by_mode.values()))
            check("contact_losses_min", total, cr.min_contact_losses, total >= cr.min_contact_losses)
    check("wrong_sign_setpoints", sup["wrong_sign_setpoints"], 0, sup["wrong_sign_setpoints"] == 0)
    events = sup["events"]
    modes = [events[0]["mode"]] + [e["mode"] for e in events[1:] if e["mode"] != events[0]["mode"]]
    modes = [m for i, m in enumerate(modes) if i == 0 or m != modes[i - 1]]
    expected = list(cr.expected_modes) if cr.expected_modes else ([events[0]["mode"]] if not actuator_faults else None)
    if expected is not None:
        check("mode_sequence", modes, expected, modes == expected)
    detections = sup["detections"]
    latencies = {}
    for f in actuator_faults:
        line = line_names.index(f.target)
        det = next((d for d in detections if d["line"] == line), None)
        budget = cr.max_detection_latency_s or LATENCY_BUDGET_CYCLES[f.kind] * sc.period_s
        key = f"detection_{f.target}_{f.kind}"
        if det is None:
            check(key, None, budget, False)
            continue
        latency = det["cycle"] * sc.period_s - f.at_s
        latencies[key] = latency
        check(key + "_latency_s", round(latency, 9), budget, -1e-9 <= latency <= budget + 1e-9)
    isolated = sorted(line_names[d["line"]] for d in detections)
    wanted = sorted({f.target for f in actuator_faults})
    check("isolated_actuators", isolated, wanted, isolated == wanted)
    if truth and cr.max_contact_losses_degraded_healthy is not None:
        # Backlash-free with a spare line left: no healthy line's mesh may open in DEGRADED
        # (the failed line's own mesh rattles; that is not the claim).
        failed = {d["line"] for d in detections}
        losses = int(sum(v for i, v in enumerate(ev.losses_by_mode[DEGRADED]) if i not in failed))
        check("contact_losses_degraded_healthy_lines", losses, cr.max_contact_losses_degraded_healthy, losses <= cr.max_contact_losses_degraded_healthy)
    if timing is not None and timing.get("mode") == "realtime":
        check("overruns", timing["overruns"], cr.max_overruns, timing["overruns"] <= cr.max_overruns)
    ended_by_system = EXIT_OF_CAUSE[end["cause"]] is not None
    if ended_by_system or cr.expected_stop is not None:
        check("completed", f"{end['cause']}: {end['detail']}", cr.expected_stop or "end",
              end["cause"] == cr.expected_stop if cr.expected_stop else not ended_by_system)
    if ev.non_finite_cycles or (plant is not None and plant.get("non_finite_plant")):
        # NaN vanishes inside max(): a run with a non-finite sample never passes.
        check("finite_samples", {"non_finite_cycles": ev.non_finite_cycles, "plant": plant.get("non_finite_plant") if plant else None}, 0, False)
    per_line = lambda values: None if values is None else dict(zip(line_names, values))  # noqa: E731
    phases = contact_loss_phases(ev, modes, bool(actuator_faults)) if truth else None
    metrics = {
        "mechanism": sc.mechanism.name,
        "bus_load_worst_case": round(sc.bus_load, 4),
        "warnings": list(sc.warnings),
        "duration_s": sc.duration_s,
        "wall_s": round(wall_s, 3),
        "real_time_factor": round(sc.duration_s / wall_s, 2) if wall_s > 0 else None,
        "tracking_error_before_fault_rad": err_before,
        "tracking_error_after_fault_rad": err_after,
        "contact_losses": {mode: dict(zip(line_names, v.tolist())) for mode, v in ev.losses_by_mode.items()} if truth else None,
        "contact_losses_before_fault": dict(zip(line_names, ev.losses_before_fault.tolist())) if truth else None,
        # the same counts split by phase (they add up to the total; the first is the criterion's)
        "contact_losses_by_phase": {name: dict(zip(line_names, v.tolist())) for name, v in phases.items()} if truth else None,
        "mesh_reversals": per_line(plant["mesh_reversals"]) if plant else None,
        "time_out_of_contact_s": per_line(plant["time_out_of_contact_s"]) if plant else None,
        "modes": modes,
        "detection_latency_s": latencies,
        "detections": [{"line": line_names[d["line"]], "kind": d["kind"], "t_s": d["cycle"] * sc.period_s, "detail": d["detail"]} for d in detections],
        "bus_suspect_cycles": sup["bus_suspect_cycles"],
        "tpdo_age_cycles": sup["tpdo_age_cycles"],
        "rig_dropped_frames": plant["dropped_frames"] if plant else None,
        "compute_p50_us": sup["compute_p50_us"],
        "overruns": sup["overruns"],
        "end": end,
    }
    if not truth:
        metrics["tracking_error_of"] = "supervisor estimate (no plant truth)"
    if timing is not None:
        metrics["timing"] = timing
    return RunResult(sc.name, all(r["passed"] for r in results.values()), results, metrics, events, end)
