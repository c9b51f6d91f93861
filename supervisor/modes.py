"""The supervisor's modes: REDUNDANT (preload on every mesh), DEGRADED (a line lost),
SAFE_STOP (a controlled stop), and the event of a change."""
from __future__ import annotations

from dataclasses import dataclass

REDUNDANT, DEGRADED, SAFE_STOP = "REDUNDANT", "DEGRADED", "SAFE_STOP"


@dataclass
class ModeEvent:
    t_s: float
    mode: str
    cause: str
    actuator: int | None  # line index (0-based), None for none
    node_id: int | None
    detail: str = ""
