"""Built-in mechanisms, each from its source (see README, "Mechanisms").

* ``twin1``  Chang & Tsai Fig. 1: one follower, two unidirectional drives (n = 1, k = 2).
* ``arm2``   Chang & Tsai Fig. 3 2-DOF arm, eq. (17) from tooth numbers (erratum:
             N14 = N16 = N18 = N20 = 15, N4 = 16), Chen section 6.2 2R geometry (n = 2, k = 3).
* ``arm2-direct`` the same arm driven by lines 1 and 3 only, bidirectional (n = k = 2).
* ``wrist3`` a 3-DOF wrist with four base-mounted drives, a g4 structure matrix (n = 3, k = 4).
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from .model import (
    DiagonalInertia,
    LinearTransmission,
    Mechanism,
    MechanismError,
    Planar2R,
    TransmissionLine,
    structure_matrix_from_stages,
)
from . import parallel as _parallel

# Chang & Tsai eq. (15) tooth numbers, with the erratum of REFERENCES.md.
ARM2_TEETH = dict(
    N3=64, N4=16, N5=24, N6=12, N7=20, N8=10, N9=48, N10=20, N11=120, N12=24,
    N13=96, N14=15, N15=96, N16=15, N17=96, N18=15, N19=96, N20=15,
)  # fmt: skip


def _matrix(columns: list[np.ndarray]) -> tuple[tuple[float, ...], ...]:
    a = np.column_stack(columns)
    return tuple(tuple(float(v) for v in row) for row in a)


def _mesh_damping(stiffness: float, rotor_inertia: float, zeta: float = 0.1) -> float:
    """Mesh damping for a damping ratio zeta of the rotor-on-mesh mode."""
    return 2.0 * zeta * math.sqrt(stiffness * rotor_inertia)


# Small servo motor with a spur-gear first stage: Chen's input-link inertia
# 8.79e-6 kg m^2 plus pinion, 5 N m/rad mesh stiffness at the motor shaft,
# 0.05 rad motor-side backlash (about 4 arcmin at a 41:1 joint).
SERVO_LINE = TransmissionLine(
    name="template",
    preload_sense=1,
    clearance_rad=0.05,
    stiffness_nm_per_rad=5.0,
    damping_nms_per_rad=_mesh_damping(5.0, 1.0e-5),
    rotor_inertia_kgm2=1.0e-5,
    viscous_friction_nms_per_rad=1.0e-5,
    coulomb_friction_nm=1.0e-3,
    encoder_counts_per_rev=16384,
    rated_torque_nm=0.1,
    max_torque_nm=0.3,
)


def arm2_structure_matrix(flip_motor2: bool = True) -> np.ndarray:
    """Eq. (15) evaluated from tooth numbers: eq. (16), or eq. (17) with motor 2's axis flipped."""
    t = ARM2_TEETH
    col1 = structure_matrix_from_stages(2, 0, [[[t["N17"], t["N18"]], [t["N19"], t["N20"]]], [[t["N4"], t["N3"]], [t["N6"], t["N5"]]]])
    col2 = structure_matrix_from_stages(2, 0, [[[t["N13"], t["N14"]], [t["N15"], t["N16"]]]])
    # External meshes reverse the sense: -N7 marks the one in line 3.
    col3 = structure_matrix_from_stages(2, 1, [[[-t["N7"], t["N8"]], [t["N9"], t["N10"]], [t["N11"], t["N12"]]]])
    if flip_motor2:
        col2 = 0.0 - col2  # 0.0 - x keeps zeros positive
    return np.column_stack([col1, col2, col3])


def arm2_body() -> Planar2R:
    """2R arm, a1 = 0.2286 m, a2 = 0.1778 m (Chen eq. (35)); inertia parameters fitted
    to Chen eq. (36), Mp = [[958, 29.4], [29.4, 107]] 1e-4 kg m^2 at q2 = 112.885 deg."""
    c2 = math.cos(math.radians(112.885))
    delta = 107e-4
    beta = (29.4e-4 - delta) / c2
    alpha = 958e-4 - 2.0 * beta * c2
    return Planar2R(a1_m=0.2286, a2_m=0.1778, alpha_kgm2=alpha, beta_kgm2=beta, delta_kgm2=delta)


def _lines(senses: list[int], prefix: str = "m") -> tuple[TransmissionLine, ...]:
    return tuple(replace(SERVO_LINE, name=f"{prefix}{i + 1}", preload_sense=s) for i, s in enumerate(senses))


def twin1() -> Mechanism:
    # Eq. (1): phi_i = -(Nf / N_i) theta, Nf = 60, N1 = N2 = 20; null vector [N1, -N2]
    # so D1 pushes clockwise (+) and D2 counter-clockwise (-).
    a = ((-3.0, -3.0),)
    # A 3:1 reduction reflects little stiffness to the follower, so the meshes are
    # stiffer than the servo template (50 N m/rad) to keep the mesh mode (~50 Hz)
    # well above the tracking bandwidth.
    lines = tuple(replace(line, stiffness_nm_per_rad=50.0, damping_nms_per_rad=_mesh_damping(50.0, line.rotor_inertia_kgm2)) for line in _lines([1, -1]))
    return Mechanism(
        name="twin1",
        transmission=LinearTransmission(a),
        body=DiagonalInertia((0.01,)),
        lines=lines,
        joint_names=("follower",),
        substep_s=1.0e-4,
        source="Chang & Tsai, Fig. 1 and eq. (1)-(3); Nf = 60, N1 = N2 = 20",
    )


def arm2() -> Mechanism:
    return Mechanism(
        name="arm2",
        transmission=LinearTransmission(_matrix(list(arm2_structure_matrix().T))),
        body=arm2_body(),
        lines=_lines([1, 1, 1]),  # null vector [75, 75, 16] > 0
        joint_names=("shoulder", "elbow"),
        substep_s=1.0e-4,
        source="Chang & Tsai Fig. 3, eq. (15)-(17) with the tooth-number erratum; Chen section 6.2 geometry, eq. (36) inertia",
    )


def arm2_direct() -> Mechanism:
    base = arm2()
    direct = base.subset([0, 2], name="arm2-direct")
    lines = tuple(replace(line, preload_sense=0, name=f"m{i + 1}") for i, line in enumerate(direct.lines))
    return replace(direct, lines=lines, source="arm2 with lines 1 and 3 only, bidirectional: the non-redundant baseline")


# g4: all four motors on the base axis (Chang & Tsai, Table 2 family g4), which keeps
# every motor off the moving links. Columns of types [#,0,0], [#,#,0], [#,#,#], [#,#,#]
# (R3: consecutive from joint 1); every 3x3 column-deleted minor is non-zero (R2),
# each row has >= 2 non-zeros (R1); null vector [1, 1, 1, 1], so every sense is +1.
WRIST3_MATRIX = ((-16.0, 16.0, 16.0, -16.0), (0.0, -24.0, 12.0, 12.0), (0.0, 0.0, 18.0, -18.0))


def wrist3() -> Mechanism:
    return Mechanism(
        name="wrist3",
        transmission=LinearTransmission(WRIST3_MATRIX),
        body=DiagonalInertia((4.0e-3, 3.0e-3, 1.5e-3)),
        lines=_lines([1, 1, 1, 1]),
        joint_names=("roll", "pitch", "yaw"),
        substep_s=1.0e-4,
        source="3-DOF wrist, g4 structure matrix (Chang & Tsai Table 2 family g4), base-mounted motors",
    )


BUILTINS = {
    "twin1": twin1,
    "arm2": arm2,
    "arm2-direct": arm2_direct,
    "wrist3": wrist3,
    # Mao (2012) planar parallel manipulators, pose-dependent A(q) (mechanism/parallel.py)
    "rrr3": _parallel.rrr3,
    "rrr3-base": _parallel.rrr3_base,
    "rrr3-second": _parallel.rrr3_second,
    "rpr3": _parallel.rpr3,
    "rpr3-base": _parallel.rpr3_base,
    "rpr3-second": _parallel.rpr3_second,
}


def names() -> list[str]:
    return list(BUILTINS)


def load(name: str) -> Mechanism:
    """A built-in mechanism by name, or a TOML description by path."""
    if name in BUILTINS:
        return BUILTINS[name]()
    if name.endswith(".toml"):
        from .files import load_file

        return load_file(name)
    raise MechanismError(f"unknown mechanism {name!r}: expected one of {', '.join(BUILTINS)} or a path to a .toml file")
