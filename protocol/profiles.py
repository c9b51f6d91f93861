"""Drive profiles: how a CiA 402 drive of a given make behaves on the bus.

A profile is data only (this module imports nothing of the emulation): the scenario and
machine files name profiles per node, the rig's emulated drives take them on
(``drive.profiles.ProfiledDrive``), and the supervisor knows nothing of them -- it learns
each drive's polarity, units and identity from its objects at boot.

Quirks a profile describes (all times wall clock, seconds):

- ``boot_delay_s``: from power-on or an NMT reset to the boot-up message; the drive is
  silent meanwhile.
- ``transition_s = (low, high)``: each state change the controlword asks for takes a
  time drawn uniformly from this range (seeded per node).
- ``not_ready_s``: time in NOT READY TO SWITCH ON after power-on.
- ``boot_fault_code``: the drive powers on in FAULT with this error code (0x603F, 0x1003)
  until a fault reset (controlword bit 7 rising edge).
- ``polarity``: the drive's default 0x607E (bit 7 position, bit 6 velocity and torque).
- ``rated_torque_scale``: 0x6076 relative to the mechanism's rated motor torque.
- ``encoder_counts_per_rev``: the drive's 0x608F:1 (None: the mechanism's encoder).
- ``tpdo_jitter_s``: each TPDO goes out up to this long after its SYNC.
- ``identity``: 0x1018:1..3 (vendor ID, product code, revision number).
"""
from __future__ import annotations

from dataclasses import dataclass

# 0x1018 of the project's own emulated drive (protocol/emulated_drive.eds).
DEFAULT_IDENTITY = (0x00000000, 0x00000402, 0x00010000)
POLARITY_POSITION, POLARITY_VELOCITY = 0x80, 0x40  # 0x607E bits


@dataclass(frozen=True)
class DriveProfile:
    name: str
    boot_delay_s: float = 0.0
    transition_s: tuple[float, float] = (0.0, 0.0)
    not_ready_s: float = 0.0
    boot_fault_code: int = 0
    polarity: int = 0
    rated_torque_scale: float = 1.0
    encoder_counts_per_rev: int | None = None
    tpdo_jitter_s: float = 0.0
    identity: tuple[int, int, int] = DEFAULT_IDENTITY
    description: str = ""

    def __post_init__(self):
        lo, hi = self.transition_s
        checks = [
            (self.boot_delay_s >= 0, "boot_delay_s >= 0"),
            (0 <= lo <= hi, "transition_s = (low, high) with 0 <= low <= high"),
            (self.not_ready_s >= 0, "not_ready_s >= 0"),
            (0 <= self.boot_fault_code <= 0xFFFF, "boot_fault_code a 16-bit error code"),
            (0 <= self.polarity <= 0xFF and not self.polarity & 0x3F, "polarity a 0x607E value (bits 6, 7)"),
            (self.rated_torque_scale > 0, "rated_torque_scale > 0"),
            (self.encoder_counts_per_rev is None or self.encoder_counts_per_rev > 0, "encoder_counts_per_rev > 0"),
            (self.tpdo_jitter_s >= 0, "tpdo_jitter_s >= 0"),
            (len(self.identity) == 3 and all(0 <= v <= 0xFFFFFFFF for v in self.identity), "identity: three 32-bit values"),
        ]
        for ok, expected in checks:
            if not ok:
                raise ValueError(f"drive profile {self.name!r}: expected {expected}")

    @property
    def transitions_timed(self) -> bool:
        return self.transition_s[1] > 0

    @property
    def wall_clock(self) -> bool:
        """The profile has timed behaviour that runs on the wall clock."""
        return bool(self.boot_delay_s or self.transitions_timed or self.not_ready_s or self.tpdo_jitter_s)


IDEAL = DriveProfile("ideal", description="answers at once, the project's units and identity")
TYPICAL_SERVO = DriveProfile(
    "typical_servo", boot_delay_s=0.15, transition_s=(0.020, 0.050), not_ready_s=0.1,
    identity=(0x00A1B2C3, 0x00002402, 0x00020003),
    description="an industrial servo drive: 150 ms boot, 100 ms NOT READY, 20-50 ms per state change")
AWKWARD = DriveProfile(
    "awkward", boot_delay_s=0.05, transition_s=(0.005, 0.015), boot_fault_code=0x3210, polarity=0xC0,
    rated_torque_scale=0.5, encoder_counts_per_rev=10_000, identity=(0x00D0E0F0, 0x00000017, 0x00000105),
    description="boots in FAULT (0x3210 DC link over-voltage), inverted polarity, 0x6076 half the motor's "
                "rated torque, 10000 counts per revolution")

SHIPPED = {p.name: p for p in (IDEAL, TYPICAL_SERVO, AWKWARD)}


def profile(name: str) -> DriveProfile:
    try:
        return SHIPPED[name]
    except KeyError:
        raise ValueError(f"unknown drive profile {name!r}: expected one of {sorted(SHIPPED)}") from None
