"""CiA 402 scaling: the ONE place where physical units meet profile units.

The profile expresses torque in per mille (0.1 %) of the rated torque 0x6076
(which itself is given in mN·m), and positions in encoder increments
("counts"); velocities in counts per second.  Every conversion the drive or
the master needs lives here, so nobody re-derives a factor.

API (all pure functions, no state):

- ``torque_nm_to_permille(torque_nm, rated_torque_nm) -> int``
  rounded to nearest and saturated to INTEGER16 (0x6071 / 0x6077).
- ``permille_to_torque_nm(permille, rated_torque_nm) -> float``
- ``torque_limit_nm_to_permille(limit_nm, rated_torque_nm) -> int``
  for UNSIGNED16 limits (0x6072, 0x60E0, 0x60E1): magnitude, saturated 0..65535.
- ``rated_torque_nm_to_mnm(rated_torque_nm) -> int`` and
  ``rated_torque_mnm_to_nm(mnm) -> float`` for 0x6076.
- ``counts_to_rad(counts, counts_per_rev) -> float`` and
  ``rad_to_counts(angle_rad, counts_per_rev) -> int`` (floor, like an encoder).
- ``counts_per_s_to_rad_per_s(v, counts_per_rev) -> float`` and
  ``rad_per_s_to_counts_per_s(w, counts_per_rev) -> int`` (rounded, INTEGER32).
- ``wrap_int32(value) -> int`` two's-complement wrap (0x6064 overflows like a
  real position counter) and ``saturate(value, lo, hi)``.
"""
from __future__ import annotations

import math

PERMILLE_PER_UNIT = 1000.0
INT16_MIN, INT16_MAX = -0x8000, 0x7FFF
UINT16_MAX = 0xFFFF
INT32_MIN, INT32_MAX = -0x8000_0000, 0x7FFF_FFFF
TWO_PI = 2.0 * math.pi


def saturate(value: int, lo: int, hi: int) -> int:
    """Clamp an integer into [lo, hi]."""
    return lo if value < lo else hi if value > hi else value


def torque_nm_to_permille(torque_nm: float, rated_torque_nm: float) -> int:
    """Torque in N·m -> INTEGER16 per mille of rated torque (0x6071, 0x6077)."""
    raw = int(round(torque_nm * PERMILLE_PER_UNIT / rated_torque_nm))
    return saturate(raw, INT16_MIN, INT16_MAX)


def permille_to_torque_nm(permille: int, rated_torque_nm: float) -> float:
    """Per mille of rated torque -> N·m."""
    return permille * rated_torque_nm / PERMILLE_PER_UNIT


def torque_limit_nm_to_permille(limit_nm: float, rated_torque_nm: float) -> int:
    """A torque limit magnitude in N·m -> UNSIGNED16 per mille (0x6072, 0x60E0/1)."""
    raw = int(round(abs(limit_nm) * PERMILLE_PER_UNIT / rated_torque_nm))
    return saturate(raw, 0, UINT16_MAX)


def rated_torque_nm_to_mnm(rated_torque_nm: float) -> int:
    """Rated torque for 0x6076 (UNSIGNED32, mN·m)."""
    return int(round(rated_torque_nm * 1000.0))


def rated_torque_mnm_to_nm(rated_torque_mnm: int) -> float:
    return rated_torque_mnm / 1000.0


def counts_to_rad(counts: int, counts_per_rev: int) -> float:
    return counts * TWO_PI / counts_per_rev


def rad_to_counts(angle_rad: float, counts_per_rev: int) -> int:
    """Quantize an angle like an incremental encoder does (floor)."""
    return math.floor(angle_rad * counts_per_rev / TWO_PI)


def counts_per_s_to_rad_per_s(velocity_counts_per_s: float, counts_per_rev: int) -> float:
    return velocity_counts_per_s * TWO_PI / counts_per_rev


def rad_per_s_to_counts_per_s(velocity_rad_per_s: float, counts_per_rev: int) -> int:
    raw = int(round(velocity_rad_per_s * counts_per_rev / TWO_PI))
    return saturate(raw, INT32_MIN, INT32_MAX)


def wrap_int32(value: int) -> int:
    """Two's-complement wrap into INTEGER32 (position counters roll over)."""
    return ((value + 0x8000_0000) & 0xFFFF_FFFF) - 0x8000_0000
