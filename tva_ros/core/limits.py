"""Permissible limits: each check with its value, warn and error thresholds, level and margin."""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray


class Level(IntEnum):
    OK = 0
    WARN = 1
    ERROR = 2


@dataclass(frozen=True)
class Check:
    """One limit check; arrays have the leading (speed) axes of the solve, scalars for one cycle."""
    name: str            # e.g. 'front_end_torque', 'damper_power[ring1]'
    unit: str
    value: NDArray
    warn: NDArray
    error: NDArray

    @property
    def level(self) -> NDArray:
        return np.where(self.value >= self.error, Level.ERROR,
                        np.where(self.value >= self.warn, Level.WARN, Level.OK))

    @property
    def margin(self) -> NDArray:
        """Fraction of the permissible value still available (negative when exceeded)."""
        return 1.0 - self.value / self.error

    @property
    def utilisation(self) -> NDArray:
        return self.value / self.error


def level_name(level: int) -> str:
    return Level(int(level)).name
