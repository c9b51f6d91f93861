"""Plant emulator: mechanism dynamics with gear clearances, sensors, loads. No CAN code."""
from .dynamics import Plant, PlantState
from .sensors import SensorConfig, Sensors

__all__ = ["Plant", "PlantState", "SensorConfig", "Sensors"]
