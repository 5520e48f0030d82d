"""The engine's speed and its rate of change, from a stream of (engine time, speed) samples."""
from __future__ import annotations

from collections import deque

import numpy as np

RATE_WINDOW_S = 2.0     # the rate is the slope of a line fitted over this much engine time


class SpeedTrend:
    """Keeps the last ``history`` speed samples; ``rate_rpm_per_s`` is their recent slope."""

    def __init__(self, history: int = 200, window_s: float = RATE_WINDOW_S):
        self.samples: deque[tuple[float, float]] = deque(maxlen=history)
        self.window_s = window_s

    def add(self, time_s: float, speed_rpm: float) -> None:
        self.samples.append((time_s, speed_rpm))

    def rate_rpm_per_s(self) -> float:
        """Least-squares slope (r/min per s) over the last ``window_s``; 0 with fewer than 3 samples."""
        if len(self.samples) < 3:
            return 0.0
        t, n = np.array(self.samples).T
        recent = t >= t[-1] - self.window_s
        if recent.sum() < 3 or np.ptp(t[recent]) <= 0:
            return 0.0
        # the least-squares line's slope in closed form (np.polyfit's value to rounding, without
        # its SVD: the prediction asks once per engine second)
        tc = t[recent] - t[recent].mean()
        return float(tc @ (n[recent] - n[recent].mean()) / (tc @ tc))
