"""Safe operating envelope: per speed, the highest load at which every check passes.

Two bases:

- ``envelope_from_model``: the pressure model (the synthetic cycle does part load properly: boost,
  heat release) at loads 0 .. ``max_load`` (fraction of the full-load torque of the torque curve);
  what ``tva sweep`` can draw.
- ``envelope_from_pressure``: the current cycle's pressure scaled above the crankcase pressure,
  p0 + s (p - p0), s = 0 .. ``max_load``, at every speed (the live monitor's view, as its barred-
  range prediction holds the current pressure at every speed). s is a fraction of the current
  IMEP (scaling above p0 scales IMEP exactly), not of the full-load torque.

Every check of ``Solver`` (section torques, order amplitude, damper power, rubber stress and
deformation) must stay below its ERROR threshold (``level=Level.WARN``: below its WARN
threshold). Method: one batched solve of speeds x a grid of loads (step ``grid_step``); per
speed the safe load is the last grid load before the first failing one (the monotone part from
zero load up), then refined by bisection between that pair, all speeds of an iteration in one
batch, to ``tolerance``. The result passes by construction; a failing island narrower than the
grid step above a passing grid load would be missed (the test checks against a grid four times
finer). Cost: about speeds x (grid loads + 5) cycle solves for the pressure model; from the
current pressure no solve (a scaled pressure's response is a combination of two precomputed
ones, ``core.sweep.CheckSweep``); for the advice on a barred range, pass only the speeds of
that range. Loads are clipped at ``max_load``. At zero load the
inertia torque remains (with the pressure model also the compression and the fuel that drives
the gear train), so a speed near a resonance can fail at any load.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tva_ros.core.errors import TvaError
from tva_ros.core.limits import Level
from tva_ros.core.pipeline import Results, Solver
from tva_ros.core.pressure import PressureModel

if TYPE_CHECKING:
    from tva_ros.core.sweep import CheckSweep

CHUNK_CYCLES = 256          # cycles per solve (bounds the memory of a 6-row pressure batch)


class EnvelopeInputError(TvaError, ValueError):
    """Speeds, loads or a pressure that the envelope cannot be computed for."""


@dataclass(frozen=True)
class Envelope:
    """Highest passing load per speed, and the check that fails just above it."""
    speed_rpm: NDArray          # (S,)
    safe_load: NDArray          # (S,) 0 .. max_load
    limiting_check: tuple[str, ...]   # (S,) failing just above the safe load; '' if none up to max
    max_load: float
    basis: str                  # 'load' (fraction of full-load torque) or 'pressure' (of the current)

    @property
    def unit_text(self) -> str:
        return 'load' if self.basis == 'load' else 'of the current load'

    def safe_load_between(self, low_rpm: float, high_rpm: float) -> float:
        """The lowest safe load over the speeds within low .. high (the range's safe load)."""
        inside = (self.speed_rpm >= low_rpm - 1e-9) & (self.speed_rpm <= high_rpm + 1e-9)
        if not inside.any():
            raise EnvelopeInputError(f'no envelope speed within {low_rpm:g} .. {high_rpm:g} r/min '
                                     f'(envelope {self.speed_rpm[0]:g} .. {self.speed_rpm[-1]:g})')
        return float(self.safe_load[inside].min())

    def advice(self, low_rpm: float, high_rpm: float) -> str:
        """'2000-2100 r/min passes at <= 45 % load': what makes a barred range safe."""
        safe = self.safe_load_between(low_rpm, high_rpm)
        span = f'{low_rpm:.0f}-{high_rpm:.0f} r/min'
        if safe >= self.max_load:
            return f'{span} passes at {100 * self.max_load:.0f} % {self.unit_text}'
        if safe <= 0.0:
            return f'{span} does not pass at any load'
        return f'{span} passes at <= {math.floor(100 * safe):.0f} % {self.unit_text}'


def _passes(res: Results, level: Level) -> tuple[NDArray, NDArray]:
    """(every check passes (K,), index of the worst check (K,)) of solved cycles."""
    return _passes_checks(res.checks, level)


def _passes_checks(checks: list, level: Level) -> tuple[NDArray, NDArray]:
    """``_passes`` of checks with arrays of any (same) shape."""
    values = np.array([c.value for c in checks])
    limit = np.array([np.broadcast_to(c.error if level == Level.ERROR else c.warn, np.shape(c.value)) for c in checks])
    ok = (values < limit).all(axis=0)
    return ok, np.argmax(values / limit, axis=0)


def _search(evaluate: Callable[[NDArray, NDArray], tuple[NDArray, NDArray, list[str]]], speeds: NDArray,
            max_load: float, grid_step: float, tolerance: float, basis: str,
            evaluate_grid: Callable[[NDArray, NDArray], tuple[NDArray, NDArray, list[str]]] | None = None) -> Envelope:
    """``evaluate(speeds, loads)`` of pairs; ``evaluate_grid(speeds, grid)``, if given, the same for
    every speed x every grid load (speed-major), faster."""
    if not (max_load > 0 and grid_step > 0 and tolerance > 0):
        raise EnvelopeInputError(f'max_load, grid_step and tolerance must be positive, got '
                                 f'{max_load}, {grid_step}, {tolerance}')
    grid = np.linspace(0.0, max_load, int(math.ceil(max_load / grid_step - 1e-9)) + 1)
    s, g = speeds.size, grid.size
    ok, worst, names = (evaluate(np.repeat(speeds, g), np.tile(grid, s)) if evaluate_grid is None
                        else evaluate_grid(speeds, grid))
    ok, worst = ok.reshape(s, g), worst.reshape(s, g)
    first_fail = np.where(ok.all(axis=1), g, np.argmin(ok, axis=1))
    lo = np.where(first_fail > 0, grid[np.maximum(first_fail - 1, 0)], 0.0)
    hi = np.where(first_fail < g, grid[np.minimum(first_fail, g - 1)], max_load)
    limiting = np.where(first_fail < g, worst[np.arange(s), np.minimum(first_fail, g - 1)], -1)
    todo = np.flatnonzero((first_fail > 0) & (first_fail < g))
    while todo.size and (hi[todo] - lo[todo]).max() > tolerance:
        mid = 0.5 * (lo[todo] + hi[todo])
        ok_mid, worst_mid, _ = evaluate(speeds[todo], mid)
        lo[todo] = np.where(ok_mid, mid, lo[todo])
        hi[todo] = np.where(ok_mid, hi[todo], mid)
        limiting[todo] = np.where(ok_mid, limiting[todo], worst_mid)
        todo = todo[(hi[todo] - lo[todo]) > tolerance]
    safe = np.where(first_fail == g, max_load, np.where(first_fail == 0, 0.0, lo))
    return Envelope(speeds.copy(), safe, tuple(names[i] if i >= 0 else '' for i in limiting), float(max_load), basis)


def _speeds(speeds_rpm: ArrayLike) -> NDArray:
    speeds = np.atleast_1d(np.asarray(speeds_rpm, dtype=float))
    if speeds.ndim != 1 or speeds.size == 0 or not np.all(np.isfinite(speeds)) or np.any(speeds <= 0):
        raise EnvelopeInputError(f'speeds must be a non-empty list of positive r/min, got {speeds_rpm!r}')
    if np.any(np.diff(speeds) <= 0):
        raise EnvelopeInputError('speeds must be strictly increasing')
    return speeds


def envelope_from_model(solver: Solver, pressure: PressureModel, speeds_rpm: ArrayLike,
                        max_load: float = 1.0, grid_step: float = 0.05, tolerance: float = 0.002,
                        level: Level = Level.ERROR, n_samples: int = 360) -> Envelope:
    """Safe load (fraction of full-load torque) per speed with the pressure model at part load."""
    speeds = _speeds(speeds_rpm)

    def evaluate(n: NDArray, load: NDArray):
        ok, worst, names = [], [], []
        for k in range(0, n.size, 4 * CHUNK_CYCLES):          # one trace per cycle: larger chunks
            res = solver.sweep(n[k:k + 4 * CHUNK_CYCLES], pressure, load[k:k + 4 * CHUNK_CYCLES], n_samples)
            o, w = _passes(res, level)
            ok.append(o)
            worst.append(w)
            names = [c.name for c in res.checks]
        return np.concatenate(ok), np.concatenate(worst), names
    return _search(evaluate, speeds, max_load, grid_step, tolerance, 'load')


def envelope_from_pressure(solver: Solver, pressure_bar: ArrayLike, speeds_rpm: ArrayLike,
                           max_load: float = 1.0, grid_step: float = 0.05, tolerance: float = 0.002,
                           level: Level = Level.ERROR, sweep: CheckSweep | None = None) -> Envelope:
    """Safe scale of the current pressure above crankcase, (n_cyl, N) or one trace (N,), per speed.

    The scaled pressure p0 + s (p - p0) excites s times the gauge gas torque plus the
    oscillating inertia, so every load of the search is a combination of two precomputed
    responses (``core.sweep.CheckSweep``: no solve), the cycle synthesis only where a check can
    reach ``level``; the same safe loads and limiting checks as solving each scaled pressure
    (tested). ``sweep``: a ``CheckSweep`` of this solver whose grid holds these speeds (the
    prediction's); otherwise one of these speeds is made (cached).
    """
    from tva_ros.core.sweep import CheckSweep
    speeds = _speeds(speeds_rpm)
    cfg = solver.config
    p = np.asarray(pressure_bar, dtype=float)
    if p.ndim == 1:
        p = np.broadcast_to(p, (cfg.engine.cylinders, p.size))
    if p.ndim != 2 or p.shape[0] != cfg.engine.cylinders:
        raise EnvelopeInputError(f'pressure must be ({cfg.engine.cylinders} cylinders, samples) or one trace, '
                                 f'got shape {np.shape(pressure_bar)}')
    solver.validate(speeds[:1], p[None])
    if sweep is None or sweep.solver is not solver or sweep.index(speeds) is None:
        sweep = CheckSweep.of(solver, speeds)
    held = sweep.held(p)

    def evaluate(n: NDArray, scale: NDArray):
        idx = sweep.index(n)
        ok, worst, names = [], [], []
        for k in range(0, n.size, 4 * CHUNK_CYCLES):
            checks = sweep.scaled_checks(held, idx[k:k + 4 * CHUNK_CYCLES], scale[k:k + 4 * CHUNK_CYCLES], level)
            o, w = _passes_checks(checks, level)
            ok.append(o)
            worst.append(w)
            names = [c.name for c in checks]
        return np.concatenate(ok), np.concatenate(worst), names
    return _search(evaluate, speeds, max_load, grid_step, tolerance, 'pressure')
