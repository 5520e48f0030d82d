"""Unit conversions and the names of things shared by every layer (speed, mode numerals).

SI inside the package: angular speed in rad/s. Engine speed enters and leaves in r/min
(``speed_rpm``); this is the one place that converts.
"""
from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

RAD_S_PER_RPM = 2.0 * math.pi / 60.0

_ROMAN = ((100, 'C'), (90, 'XC'), (50, 'L'), (40, 'XL'), (10, 'X'), (9, 'IX'), (5, 'V'), (4, 'IV'), (1, 'I'))


def rpm_to_rad_s(speed_rpm: ArrayLike) -> NDArray:
    """Angular speed (rad/s) of crankshaft speeds in r/min (a numpy scalar for a scalar)."""
    return np.asarray(speed_rpm, dtype=float) * RAD_S_PER_RPM


def roman(n: int) -> str:
    """Roman numeral of a mode number as in resonance names (6/I, 7.5/II ...); '0' for the rigid mode."""
    if n < 0:
        raise ValueError(f'mode number must not be negative, got {n}')
    out = ''
    for v, s in _ROMAN:
        while n >= v:
            out += s
            n -= v
    return out or '0'
