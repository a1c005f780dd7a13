"""Per-tick control math: variable impedance law, energy tank, passivity layer (NumPy only)."""

from passivity.adaptive import AdaptiveEnergyTank, AdaptiveTankParams
from passivity.impedance import (
    K_ROT,
    KZ,
    XI,
    ImpedanceController,
    ImpedanceGains,
    impedance_gains,
    motion_frame,
    orientation_error,
)
from passivity.tank import EnergyTank, TankMode, TankParams, TankTick

__all__ = [
    "KZ",
    "K_ROT",
    "XI",
    "AdaptiveEnergyTank",
    "AdaptiveTankParams",
    "EnergyTank",
    "ImpedanceController",
    "ImpedanceGains",
    "TankMode",
    "TankParams",
    "TankTick",
    "impedance_gains",
    "motion_frame",
    "orientation_error",
]
