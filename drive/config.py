"""Configuration of one emulated drive (``DriveConfig``, frozen, units in names)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional


@dataclass(frozen=True)
class DriveConfig:
    """Everything that makes one emulated drive what it is.

    Torques are motor-shaft torques in N·m; the profile objects derived from
    them (0x6072, 0x6076, 0x60E0, 0x60E1) are computed by ``protocol.units``.
    """

    node_id: int
    rated_torque_nm: float = 1.0             # 0x6076 (sent as mN·m)
    max_torque_nm: float = 3.0               # 0x6072 default = max / rated in per mille
    torque_bandwidth_hz: float = 500.0       # first-order lag of the torque loop
    torque_slew_nm_per_s: float = 1.0e4      # slew limit of the torque loop (inf allowed)
    encoder_counts_per_rev: int = 4096       # 0x608F:1, motor revolutions 0x608F:2 = 1
    heartbeat_producer_ms: int = 100         # 0x1017 default (0 = off)
    # 0x1016 defaults: ((producer_node_id, timeout_ms), ...), at most 2 entries.
    heartbeat_consumer: tuple[tuple[int, int], ...] = ()
    rpdo_timeout_syncs: int = 0              # no RPDO for this many SYNCs -> abort connection (0 = off)
    abort_connection_option: int = 1        # 0x6007: 0 none, 1 fault, 2 disable voltage, 3 quick stop
    quick_stop_option: int = 2              # 0x605A (0..8)
    fault_reaction_option: int = 2          # 0x605E (0..4)
    positive_torque_limit_nm: Optional[float] = None   # 0x60E0 default (None = max torque)
    negative_torque_limit_nm: Optional[float] = None   # 0x60E1 default, magnitude (None = max)
    initial_mode_of_operation: int = 10     # 0x6060 after reset (10 = cyclic synchronous torque)
    init_time_s: float = 0.0                 # time spent in NOT READY TO SWITCH ON after power-on
    serial_number: Optional[int] = None      # 0x1018:4 (None = node id)

    def __post_init__(self):
        def bad(msg: str):
            raise ValueError(f"DriveConfig(node_id={self.node_id}): {msg}")

        if not isinstance(self.node_id, int) or not 1 <= self.node_id <= 127:
            bad("node_id must be an int in 1..127")
        if not self.rated_torque_nm > 0:
            bad(f"rated_torque_nm must be > 0, got {self.rated_torque_nm}")
        if not self.max_torque_nm >= 0:
            bad(f"max_torque_nm must be >= 0, got {self.max_torque_nm}")
        if self.max_torque_nm / self.rated_torque_nm * 1000 > 0xFFFF:
            bad("max_torque_nm / rated_torque_nm exceeds what 0x6072 (u16 per mille) holds")
        if not self.torque_bandwidth_hz > 0:
            bad(f"torque_bandwidth_hz must be > 0, got {self.torque_bandwidth_hz}")
        if not self.torque_slew_nm_per_s > 0:
            bad(f"torque_slew_nm_per_s must be > 0, got {self.torque_slew_nm_per_s}")
        if not isinstance(self.encoder_counts_per_rev, int) or self.encoder_counts_per_rev <= 0:
            bad("encoder_counts_per_rev must be a positive int")
        if not 0 <= self.heartbeat_producer_ms <= 0xFFFF:
            bad("heartbeat_producer_ms must be 0..65535")
        if len(self.heartbeat_consumer) > 2:
            bad("at most 2 heartbeat consumer entries (0x1016:1..2)")
        for node, ms in self.heartbeat_consumer:
            if not 1 <= node <= 127 or not 0 <= ms <= 0xFFFF:
                bad(f"heartbeat consumer entry ({node}, {ms}) out of range")
        if self.rpdo_timeout_syncs < 0:
            bad("rpdo_timeout_syncs must be >= 0")
        if self.abort_connection_option not in (0, 1, 2, 3):
            bad("abort_connection_option must be 0..3")
        if not 0 <= self.quick_stop_option <= 8:
            bad("quick_stop_option must be 0..8")
        if not 0 <= self.fault_reaction_option <= 4:
            bad("fault_reaction_option must be 0..4")
        for name in ("positive_torque_limit_nm", "negative_torque_limit_nm"):
            v = getattr(self, name)
            if v is not None and (not v >= 0 or math.isinf(v)):
                bad(f"{name} must be a finite magnitude >= 0")
        if self.initial_mode_of_operation not in (0, 10):
            bad("initial_mode_of_operation must be 0 (no mode) or 10 (CST)")
        if self.init_time_s < 0:
            bad("init_time_s must be >= 0")
