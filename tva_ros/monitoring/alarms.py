"""Alarm logic of the monitor (no ROS): debounced limit states and the predictive speed check.

- ``LimitState`` turns a value per cycle into a level that does not flap: it rises only after
  ``debounce`` consecutive cycles at or above a threshold and falls only after ``debounce``
  consecutive cycles below the threshold lowered by the hysteresis fraction.
- ``predict_barred_ranges`` sweeps the model with the current pressure held fixed (the current
  load) over the speed range and returns the speed ranges in which a check would reach ERROR
  (barred) or WARN, each with its worst predicted load.
- ``approach_warning`` warns while the engine moves towards a barred range, before it enters.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tva_ros.core.pipeline import Solver
from tva_ros.core.limits import Level


@dataclass
class LimitState:
    """Debounced, hysteretic level of one check."""
    debounce: int = 3
    hysteresis: float = 0.05
    level: Level = Level.OK
    _pending: Level = Level.OK
    _count: int = 0

    def update(self, value: float, warn: float, error: float) -> Level:
        raw = Level.ERROR if value >= error else Level.WARN if value >= warn else Level.OK
        if raw < self.level:
            # falling: only below the threshold of the current level minus the hysteresis
            threshold = error if self.level == Level.ERROR else warn
            if value >= threshold * (1.0 - self.hysteresis):
                raw = self.level
        if raw == self.level:
            self._pending, self._count = raw, 0
            return self.level
        if raw == self._pending:
            self._count += 1
        else:
            self._pending, self._count = raw, 1
        if self._count >= self.debounce:
            self.level, self._count = raw, 0
        return self.level


@dataclass(frozen=True)
class SpeedRange:
    low_rpm: float
    high_rpm: float
    level: Level
    check: str               # the check with the worst utilisation in the range
    worst_value: float
    unit: str
    limit: float
    worst_speed_rpm: float

    def describe(self) -> str:
        return (f'{self.low_rpm:.0f}-{self.high_rpm:.0f} r/min: {self.check} up to {self.worst_value:.4g} '
                f'{self.unit} at {self.worst_speed_rpm:.0f} r/min (limit {self.limit:.4g} {self.unit})')

    def contains(self, speed_rpm: float) -> bool:
        return self.low_rpm <= speed_rpm <= self.high_rpm


def predict_barred_ranges(solver: Solver, pressure_bar: NDArray, speeds_rpm: NDArray,
                          level: Level = Level.ERROR) -> list[SpeedRange]:
    """Contiguous speed ranges where any check reaches ``level`` with this pressure at every speed."""
    p = np.broadcast_to(pressure_bar, (speeds_rpm.size,) + pressure_bar.shape)
    results = solver.solve(speeds_rpm, p)
    util = np.array([c.utilisation for c in results.checks])                 # (checks, S)
    levels = np.array([c.level for c in results.checks])
    hit = (levels >= level).any(axis=0)
    ranges = []
    edges = np.flatnonzero(np.diff(np.concatenate([[0], hit.astype(int), [0]])))
    for start, stop in zip(edges[::2], edges[1::2]):
        seg = slice(start, stop)
        masked = np.where(levels[:, seg] >= level, util[:, seg], -np.inf)
        ci, si = np.unravel_index(np.argmax(masked), masked.shape)
        c = results.checks[ci]
        i = start + si
        ranges.append(SpeedRange(float(speeds_rpm[start]), float(speeds_rpm[stop - 1]), level, c.name,
                                 float(c.value[i]), c.unit, float(c.error[i] if level == Level.ERROR else c.warn[i]),
                                 float(speeds_rpm[i])))
    return ranges


def approach_warning(ranges: list[SpeedRange], speed_rpm: float, rate_rpm_per_s: float,
                     lookahead_s: float, min_distance_rpm: float) -> SpeedRange | None:
    """The barred range the engine is heading into within the look-ahead, if any.

    Ahead means within max(|rate| x lookahead, min_distance) in the direction of travel, or
    within min_distance either way when the speed is steady.
    """
    reach = max(abs(rate_rpm_per_s) * lookahead_s, min_distance_rpm)
    best, best_dist = None, np.inf
    for r in ranges:
        if r.contains(speed_rpm):
            continue
        if r.low_rpm > speed_rpm:
            dist, ahead = r.low_rpm - speed_rpm, rate_rpm_per_s >= -1.0
        else:
            dist, ahead = speed_rpm - r.high_rpm, rate_rpm_per_s <= 1.0
        if ahead and dist <= reach and dist < best_dist:
            best, best_dist = r, dist
    return best
