"""Permissible limits: each check with its value, warn and error thresholds, level and utilisation."""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray


class Level(IntEnum):
    """Alarm level, the one definition: a check's verdict, the alarm's level and the byte of
    its diagnostic status (mapped in ``tva_ros.ros.diagnostics``). STALE: no current results."""
    OK = 0
    WARN = 1
    ERROR = 2
    STALE = 3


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
    def utilisation(self) -> NDArray:
        return self.value / self.error
