"""Sensors of the plant: quantized motor encoders, optional joint encoders, seeded noise."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from redundant_hil.mechanism import Mechanism

from .dynamics import PlantState


@dataclass(frozen=True)
class SensorConfig:
    """``motor_noise_counts`` / ``joint_noise_rad``: standard deviation of Gaussian noise
    added before quantization (0 = exact). ``joint_counts_per_rev`` = 0 disables joint encoders."""

    motor_noise_counts: float = 0.0
    joint_counts_per_rev: int = 0
    joint_noise_rad: float = 0.0
    seed: int = 0


class Sensors:
    """Reads the plant state into integer encoder counts (what a drive sees on its encoder port)."""

    def __init__(self, mechanism: Mechanism, config: SensorConfig = SensorConfig()):
        self.config = config
        self.counts_per_rad = mechanism.array("encoder_counts_per_rev") / (2.0 * math.pi)
        self._rng = np.random.default_rng(config.seed)

    def motor_counts(self, state: PlantState) -> np.ndarray:
        """Motor encoder counts, floor-quantized (an incremental encoder counts whole edges)."""
        counts = state.phi * self.counts_per_rad
        if self.config.motor_noise_counts > 0.0:
            counts = counts + self._rng.normal(0.0, self.config.motor_noise_counts, counts.shape)
        return np.floor(counts).astype(np.int64)

    def joint_angles_rad(self, state: PlantState) -> np.ndarray | None:
        """Joint encoder readings (quantized), or None when the mechanism has none."""
        cpr = self.config.joint_counts_per_rev
        if cpr <= 0:
            return None
        q = state.q
        if self.config.joint_noise_rad > 0.0:
            q = q + self._rng.normal(0.0, self.config.joint_noise_rad, q.shape)
        scale = cpr / (2.0 * math.pi)
        return np.floor(q * scale) / scale
