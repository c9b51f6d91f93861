"""Bus load from bit-accurate classical CAN frame lengths, with worst-case bit stuffing.

Frame length (Davis, Burns, Bril, Lukkien, "Controller Area Network (CAN)
schedulability analysis: refuted, revisited and revised", Real-Time Systems
35, 2007, eq. (1)), for a data frame with ``n`` data bytes:

    bits(n) = g + 8 n + 13 + floor((g + 8 n - 1) / 4)

``g`` = 34 bits of header and CRC that are subject to stuffing for an 11-bit
identifier (SOF 1, ID 11, RTR 1, IDE 1, r0 1, DLC 4, CRC 15), 54 for a 29-bit
identifier (SOF, ID 11, SRR, IDE, ID 18, RTR, r1, r0, DLC, CRC); 13 bits are not
stuffed (CRC delimiter 1, ACK 2, EOF 7, intermission 3). A stuff bit is inserted
after 5 equal bits, and the worst case is one after the first 5 and then one
every 4 bits, hence the floor term. A remote frame carries no data (n = 0).

So an 8-byte standard frame is 135 bits; 1 ms of a 1 Mbit/s bus holds 1000 bits.

CAN FD frames are not covered (their data phase runs at a second bitrate and
uses fixed stuff bits in the CRC field): :func:`frame_bits` rejects them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

STUFFED_HEADER_BITS_STANDARD = 34
STUFFED_HEADER_BITS_EXTENDED = 54
UNSTUFFED_TRAILER_BITS = 13

WARN_LOAD_FRACTION = 0.70  # above this, a scenario gets a warning
ERROR_LOAD_FRACTION = 1.00  # above this, the bus cannot carry the traffic: an error


def frame_bits(data_bytes: int, extended_id: bool = False, remote: bool = False) -> int:
    """Worst-case length in bits of one classical CAN data (or remote) frame, incl. intermission."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"data_bytes = {data_bytes}: a classical CAN frame carries 0..8 bytes")
    g = STUFFED_HEADER_BITS_EXTENDED if extended_id else STUFFED_HEADER_BITS_STANDARD
    payload_bits = 0 if remote else 8 * data_bytes
    return g + payload_bits + UNSTUFFED_TRAILER_BITS + (g + payload_bits - 1) // 4


def message_bits(msg) -> int:
    """:func:`frame_bits` of a python-can ``can.Message``."""
    if getattr(msg, "is_fd", False):
        raise ValueError("CAN FD frames are not covered by protocol.busload")
    if getattr(msg, "is_error_frame", False):
        raise ValueError("error frames have no defined length here")
    return frame_bits(msg.dlc, extended_id=bool(msg.is_extended_id), remote=bool(msg.is_remote_frame))


def canopen_kind(msg) -> str:
    """CANopen service of a frame by its COB-ID (predefined connection set), for load breakdowns."""
    if msg.is_extended_id:
        return "extended"
    cob = msg.arbitration_id
    fn = cob >> 7
    if cob == 0x000:
        return "nmt"
    if cob == 0x080:
        return "sync"
    if cob == 0x100:
        return "time"
    names = {1: "emcy", 3: "tpdo1", 4: "rpdo1", 5: "tpdo2", 6: "rpdo2", 7: "tpdo3", 8: "rpdo3", 9: "tpdo4",
             10: "rpdo4", 11: "sdo_tx", 12: "sdo_rx", 14: "heartbeat"}
    return names.get(fn, f"cob_0x{cob:03x}")


def classify(load_fraction: float) -> str:
    """"ok", "warning" (> 70 %) or "error" (> 100 %)."""
    if load_fraction > ERROR_LOAD_FRACTION:
        return "error"
    if load_fraction > WARN_LOAD_FRACTION:
        return "warning"
    return "ok"


# Default PDO mapping of the emulated drive (protocol.pdo / the EDS): RPDO1 = controlword
# (u16) + target torque (i16); TPDO1 = statusword (u16) + torque actual (i16) + position
# actual (i32). SYNC carries no counter; a heartbeat is one byte (the NMT state).
RPDO1_BYTES = 4
TPDO1_BYTES = 8
SYNC_BYTES = 0
HEARTBEAT_BYTES = 1


def cyclic_load_fraction(bitrate_bps: int, period_s: float, n_drives: int, heartbeat_period_s: float = 0.01,
                         rpdo_bytes: int = RPDO1_BYTES, tpdo_bytes: int = TPDO1_BYTES) -> float:
    """Static worst-case load of the lockstep cycle: per period one SYNC, one RPDO and one
    TPDO per drive; heartbeats from every drive and the master each ``heartbeat_period_s``.
    (What a scenario loader can check before running; ``BusLoadMeter`` measures a run.)"""
    per_period = frame_bits(SYNC_BYTES) + n_drives * (frame_bits(rpdo_bytes) + frame_bits(tpdo_bytes))
    heartbeats_per_s = (n_drives + 1) / heartbeat_period_s if heartbeat_period_s > 0 else 0.0
    bits_per_s = per_period / period_s + heartbeats_per_s * frame_bits(HEARTBEAT_BYTES)
    return bits_per_s / bitrate_bps


def check_load(load_fraction: float, what: str = "bus") -> tuple[str, str]:
    """(status, message) for a load: the message says what to do about a warning or an error."""
    status = classify(load_fraction)
    pct = f"{100 * load_fraction:.1f} %"
    if status == "error":
        return status, (f"{what}: worst-case bus load {pct} exceeds the bitrate: frames will be late every cycle "
                        "(lower the control rate, raise the bitrate, or split the drives over two buses)")
    if status == "warning":
        return status, f"{what}: worst-case bus load {pct} is above {100 * WARN_LOAD_FRACTION:.0f} %: little room for SDO, EMCY or retries"
    return status, f"{what}: worst-case bus load {pct}"


@dataclass
class BusLoadMeter:
    """Accumulates frames into fixed windows of simulated time and reports the load.

    ``add(msg, t_s)`` with the (simulated) time the frame was seen. The peak is
    over windows of ``window_s`` (default 10 ms: long enough to hold a whole
    cycle with its heartbeats, short enough to catch a burst).
    """

    bitrate_bps: int
    window_s: float = 0.01
    frames: int = 0
    bits: int = 0
    first_s: float | None = None
    last_s: float | None = None
    bits_by_kind: dict[str, int] = field(default_factory=dict)
    _window_bits: dict[int, int] = field(default_factory=dict)

    def add(self, msg, t_s: float) -> None:
        b = message_bits(msg)
        self.frames += 1
        self.bits += b
        self.first_s = t_s if self.first_s is None else min(self.first_s, t_s)
        self.last_s = t_s if self.last_s is None else max(self.last_s, t_s)
        w = int(math.floor(t_s / self.window_s + 1e-9))
        self._window_bits[w] = self._window_bits.get(w, 0) + b
        kind = canopen_kind(msg)
        self.bits_by_kind[kind] = self.bits_by_kind.get(kind, 0) + b

    def mean_load(self, duration_s: float) -> float:
        """Fraction of the bus's bit time used over ``duration_s`` of traffic."""
        return self.bits / (self.bitrate_bps * duration_s) if duration_s > 0 else 0.0

    def peak_load(self) -> float:
        """Highest load over one window."""
        if not self._window_bits:
            return 0.0
        return max(self._window_bits.values()) / (self.bitrate_bps * self.window_s)

    def summary(self, duration_s: float) -> dict:
        mean, peak = self.mean_load(duration_s), self.peak_load()
        return {
            "bitrate_bps": self.bitrate_bps,
            "frames": self.frames,
            "bits": self.bits,
            "duration_s": duration_s,
            "mean_load": round(mean, 6),
            "peak_load": round(peak, 6),
            "peak_window_s": self.window_s,
            "status": classify(mean),  # sustained load
            "peak_status": classify(peak),  # bursts (e.g. SDO reconfiguration after a fault)
            "load_by_kind": {k: round(v / (self.bitrate_bps * duration_s), 6) for k, v in sorted(self.bits_by_kind.items())}
            if duration_s > 0 else {},
        }
