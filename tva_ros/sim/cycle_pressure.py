"""The (n_cyl, N) cylinder pressures of one simulated engine cycle (no ROS).

:class:`CyclePressure` assembles them: base traces of the pressure model with the
perturbations of :mod:`tva_ros.sim.perturbations` applied. Base traces come from a
:class:`TraceCache`: exact traces for steady points and a precomputed speed table (vectorised
``traces_bar``, linear interpolation between rows, 1 r/min step by default) for ramps, so no
pressure model is evaluated in the per-cycle path.
"""
from __future__ import annotations

import math
from collections import OrderedDict
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from tva_ros.core.config import Engine
from tva_ros.core.errors import ParameterError
from tva_ros.sim.perturbations import (Perturbation, cycle_variation, cylinder_variation, measurement_noise,
                                       misfire_mask, motored_model, scale_above)
from tva_ros.sim.schedule import Schedule, Steady


TraceFn = Callable[[NDArray, float, int], NDArray]


class TraceCache:
    """Base traces (N,) per (speed, load): exact entries, interpolated speed tables, an LRU rest."""

    def __init__(self, fn: TraceFn, n_samples: int, step_rpm: float = 1.0,
                 max_table_bytes: float = 64e6, lru_size: int = 256):
        self.fn = fn
        self.n_samples = n_samples
        self.step_rpm = step_rpm
        self.max_table_bytes = max_table_bytes
        self._exact: OrderedDict[tuple[float, float], NDArray] = OrderedDict()
        self._lru_size = lru_size
        self._tables: list[tuple[float, float, float, float, NDArray]] = []   # load, lo, hi, step, rows

    def add_point(self, speed_rpm: float, load: float) -> None:
        key = (float(speed_rpm), float(load))
        if key not in self._exact:
            self._exact[key] = np.asarray(self.fn(np.asarray(key[0]), key[1], self.n_samples), dtype=float)

    def add_range(self, lo_rpm: float, hi_rpm: float, load: float) -> None:
        """Precompute a speed table over lo .. hi (one vectorised model call)."""
        max_rows = max(2, int(self.max_table_bytes // (8 * self.n_samples)))
        rows = int(min(max(math.ceil((hi_rpm - lo_rpm) / self.step_rpm) + 1, 2), max_rows))
        speeds = np.linspace(lo_rpm, hi_rpm, rows)
        step = (hi_rpm - lo_rpm) / (rows - 1) if rows > 1 else 1.0
        table = np.asarray(self.fn(speeds, float(load), self.n_samples), dtype=float)
        self._tables.append((float(load), float(lo_rpm), float(hi_rpm), step, table))

    def prepare(self, schedule: Schedule) -> None:
        """Exact traces for steady segments, tables for ramps."""
        ranges: dict[float, list[float]] = {}
        for seg in schedule.segments:
            if isinstance(seg, Steady):
                self.add_point(seg.speed_rpm, seg.load)
            else:
                lo, hi = seg.speeds()
                r = ranges.setdefault(seg.load, [lo, hi])
                r[0], r[1] = min(r[0], lo), max(r[1], hi)
        for load, (lo, hi) in ranges.items():
            self.add_range(lo, hi, load)

    def get(self, speed_rpm: float, load: float) -> NDArray:
        key = (float(speed_rpm), float(load))
        hit = self._exact.get(key)
        if hit is not None:
            return hit
        for t_load, lo, hi, step, table in self._tables:
            if t_load == key[1] and lo <= key[0] <= hi:
                x = (key[0] - lo) / step
                i = min(int(x), table.shape[0] - 2)
                w = x - i
                if w == 0.0:
                    return table[i]
                return (1.0 - w) * table[i] + w * table[i + 1]
        trace = np.asarray(self.fn(np.asarray(key[0]), key[1], self.n_samples), dtype=float)
        self._exact[key] = trace
        if len(self._exact) > self._lru_size:
            self._exact.popitem(last=False)
        return trace


def _model_fn(model) -> TraceFn:
    return lambda speed, load, n: model.traces_bar(speed, load, n)


class CyclePressure:
    """The (n_cyl, N) pressures of one cycle, rows in cylinder-number order, each relative to
    that cylinder's own firing TDC (bar abs), with the perturbations applied.

    Random streams (cylinder spread, cycle variation, misfire, noise) are independent children
    of ``seed``, so switching one perturbation on does not change the draws of another.
    """

    def __init__(self, engine: Engine, model, n_samples: int = 720,
                 perturbation: Perturbation = Perturbation(), seed: int | None = 0):
        self.engine = engine
        self.model = model
        self.n_samples = int(n_samples)
        self.n_cylinders = engine.cylinders
        self.p0 = engine.crankcase_pressure_bar
        seq = np.random.SeedSequence(seed)
        self._rng_cyl, self._rng_cycle, self._rng_misfire, self._rng_noise = (
            np.random.default_rng(s) for s in seq.spawn(4))
        self.fired = TraceCache(_model_fn(model), self.n_samples)
        self.motored = TraceCache(_model_fn(motored_model(engine)), self.n_samples)
        self._schedule: Schedule | None = None
        self._motored_ready = False
        self.perturbation = perturbation
        self.cylinder_scale = cylinder_variation(self.n_cylinders, perturbation.cylinder_variation_pct,
                                                 self._rng_cyl)
        self.set_perturbation(perturbation)
        self.misfires = 0          # misfired cylinder-cycles so far
        self.last_misfire = np.zeros(self.n_cylinders, dtype=bool)

    def set_perturbation(self, p: Perturbation) -> None:
        if not 0 <= p.misfire_cylinder <= self.n_cylinders:
            raise ParameterError(f'misfire_cylinder {p.misfire_cylinder}: the engine has cylinders '
                             f'1..{self.n_cylinders} (0 = none)')
        if p.cylinder_variation_pct != self.perturbation.cylinder_variation_pct:
            self.cylinder_scale = cylinder_variation(self.n_cylinders, p.cylinder_variation_pct, self._rng_cyl)
        if p.misfire_cylinder and self._schedule is not None and not self._motored_ready:
            self.motored.prepare(self._schedule)
            self._motored_ready = True
        self.perturbation = p

    def prepare(self, schedule: Schedule) -> None:
        """Precompute base traces for every operating point of ``schedule``."""
        self._schedule = schedule
        self.fired.prepare(schedule)
        self._motored_ready = False
        if self.perturbation.misfire_cylinder:
            self.motored.prepare(schedule)
            self._motored_ready = True

    def cycle(self, speed_rpm: float, load: float) -> NDArray:
        p = self.perturbation
        base = self.fired.get(speed_rpm, load)
        scale = self.cylinder_scale
        if p.cycle_variation_pct > 0.0:
            scale = scale * cycle_variation(self.n_cylinders, p.cycle_variation_pct, self._rng_cycle)
        out = scale_above(base, scale, self.p0)
        mask = misfire_mask(self.n_cylinders, p.misfire_cylinder, p.misfire_probability, self._rng_misfire)
        self.last_misfire = mask
        if mask.any():
            out[mask] = self.motored.get(speed_rpm, load)
            self.misfires += int(mask.sum())
        if p.noise_bar > 0.0:
            out += measurement_noise(out.shape, p.noise_bar, self._rng_noise)
            np.maximum(out, 0.0, out=out)
        return out
