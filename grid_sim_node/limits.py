"""The voltage band test, in one place: what counts as a violation and with which tolerance."""

from __future__ import annotations

import numpy as np

VOLTAGE_TOL_PU = 1e-9  # a voltage counts as outside the band only beyond this margin (float noise), p.u.


def over_voltage(voltage_pu: np.ndarray | float, upper_pu: float) -> np.ndarray:
    """True where a voltage is above the band's upper limit."""
    return np.asarray(voltage_pu) > upper_pu + VOLTAGE_TOL_PU


def under_voltage(voltage_pu: np.ndarray | float, lower_pu: float) -> np.ndarray:
    """True where a voltage is below the band's lower limit."""
    return np.asarray(voltage_pu) < lower_pu - VOLTAGE_TOL_PU


def outside_band(voltage_pu: np.ndarray | float, lower_pu: float, upper_pu: float) -> np.ndarray:
    """True where a voltage is outside [lower, upper]."""
    return over_voltage(voltage_pu, upper_pu) | under_voltage(voltage_pu, lower_pu)


def count_outside(voltage_pu: np.ndarray, lower_pu: float, upper_pu: float) -> int:
    """Number of voltages outside [lower, upper]."""
    return int(np.count_nonzero(outside_band(voltage_pu, lower_pu, upper_pu)))
