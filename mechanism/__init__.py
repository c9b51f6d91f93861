"""Mechanism descriptions: frozen data shared by the plant (physics) and the
supervisor (its own model copy). No CAN, no simulation state."""
from .builtins import load, names
from .files import load_file
from .model import (
    DiagonalInertia,
    LinearTransmission,
    Mechanism,
    MechanismError,
    Planar2R,
    TransmissionLine,
    structure_matrix_from_stages,
)

__all__ = [
    "DiagonalInertia", "LinearTransmission", "Mechanism", "MechanismError", "Planar2R",
    "TransmissionLine", "load", "load_file", "names", "structure_matrix_from_stages",
]
