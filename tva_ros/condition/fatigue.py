"""Crankshaft fatigue: section torque as a load history, rainflow counting, Miner damage.

- Load history: per cycle and section, T(phi) = T_mean + sum_n Re(T_n e^{i k_n phi}) from the
  solver's section phasors and mean (``Results.sections``), synthesised on ``n_points`` per cycle
  (float64). Only its extremes matter: the local extrema of each cycle are refined by a parabola
  through the extreme sample and its neighbours (as the solver's own peaks), and the cycles are
  joined in time order, so the history is the sequence of reversals of the run.
- Stress: the fillet shear stress tau = alpha_T T / W_p (``SectionFatigue``: polar section
  modulus W_p and stress concentration alpha_T from the configuration).
- Counting: four-point rainflow of the maintained ``fatpack`` library
  (``fatpack.find_rainflow_cycles``), streaming: the residue (the unclosed reversals) is kept
  and the next batch is appended to it, so memory stays bounded and the count equals a count of
  the whole history at once. Closing the run counts the residue as half cycles, as ASTM E1049-85
  does (tested equal to the ASTM count of the ``rainflow`` library).
- Mean stress: Goodman, tau_eq = tau_a / (1 - |tau_m| / tau_u) (the sign of a torsional mean
  does not matter); a cycle with |tau_m| >= tau_u is a failure (infinite damage).
- S-N curve and Miner: N(tau_eq) = N_knee (tau_e / tau_eq)^m at and above the endurance limit
  tau_e; below it no damage, or the slope ``slope_below_knee`` (Haibach) if configured.
  D = sum n_i / N_i per section over what was fed (damage per run); the worst section has the
  largest damage (or, without damage, the smallest safety factor); safety factor = tau_e / max
  tau_eq of the counted cycles.
- Kept per section (bounded): the damage, the cycle count, the largest equivalent amplitude and
  a histogram of the equivalent amplitudes (``HISTOGRAM_EDGES`` x tau_e), the residue and the
  reversals not yet counted. The library reprocesses the residue with every batch, and the
  residue of a diverging history (a run-up: every cycle's peak above the last) grows with it,
  so the monitor counts in batches of ``flush_reversals`` (a report counts what is pending) and
  caps the residue at ``max_residue`` reversals: beyond it the oldest part is counted as half
  cycles, as if the run ended there (an approximation only for runs that long).

Assumptions: the torsional stress alone (the bending from the gas force, which UR M53 combines
with it, is not in a torsional model); the synthesised steady-state torque of each cycle is
the cycle's real torque (transients between cycles are not modelled); the material data in the
YAML (IACS UR M53-style values, stated there as assumptions).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import fatpack
import numpy as np
from numpy.typing import ArrayLike, NDArray

from tva_ros.core.config import EngineConfig, Fatigue, SectionFatigue
from tva_ros.core.errors import TvaError
from tva_ros.core.excitation import ORDERS
from tva_ros.core.pipeline import Results

HISTOGRAM_EDGES = np.linspace(0.0, 2.0, 41)       # equivalent amplitude / endurance limit


class FatigueInputError(TvaError, ValueError):
    """A load history, section or S-N setting that the fatigue calculation cannot use."""


# --------------------------------------------------------------------------- load history

@lru_cache(maxsize=8)
def _synthesis_matrix(n_points: int) -> NDArray:
    phi = np.linspace(0.0, 4.0 * np.pi, n_points, endpoint=False)
    return np.concatenate([np.cos(np.outer(ORDERS, phi)), -np.sin(np.outer(ORDERS, phi))])


def torque_history(phasors_Nm: ArrayLike, mean_Nm: ArrayLike, n_points: int = 360) -> NDArray:
    """Section torque (S, n_points) over each cycle from its phasors (S, 24) and mean (S,)."""
    x = np.atleast_2d(np.asarray(phasors_Nm, dtype=complex))
    if x.shape[-1] != ORDERS.size:
        raise FatigueInputError(f'phasors need the {ORDERS.size} orders on the last axis, got {x.shape}')
    if n_points < 4 * ORDERS[-1]:
        raise FatigueInputError(f'n_points must resolve order {ORDERS[-1]:g}: at least {4 * ORDERS[-1]:g}')
    stacked = np.concatenate([x.real, x.imag], axis=-1)
    return stacked @ _synthesis_matrix(n_points) + np.atleast_1d(np.asarray(mean_Nm, dtype=float))[:, None]


def cycle_extrema(history: ArrayLike) -> NDArray:
    """The local extrema of each cycle's periodic history (S, M), parabola-refined, in time order."""
    y = np.atleast_2d(np.asarray(history, dtype=float))
    ym, yp = np.roll(y, 1, axis=1), np.roll(y, -1, axis=1)
    peak = ((y > ym) & (y >= yp)) | ((y < ym) & (y <= yp))
    rows, cols = np.nonzero(peak)
    y0, a, b = y[rows, cols], ym[rows, cols], yp[rows, cols]
    curv = a - 2.0 * y0 + b
    slope = a - b
    shift = np.divide(0.5 * slope, curv, out=np.zeros_like(curv), where=curv != 0.0)
    return y0 - 0.25 * slope * shift


def reversals(values: ArrayLike) -> NDArray:
    """Peak-valley filter: the turning points of a sequence, with its first and last point."""
    y = np.asarray(values, dtype=float).ravel()
    if y.size == 0:
        return y
    y = y[np.concatenate([[True], np.diff(y) != 0.0])]
    if y.size < 3:
        return y
    d = np.diff(y)
    return y[np.concatenate([[True], d[1:] * d[:-1] < 0.0, [True]])]


# --------------------------------------------------------------------------- S-N and Miner

@dataclass(frozen=True)
class SNCurve:
    """S-N curve of one section in shear stress amplitude (Pa), with the Goodman correction."""
    endurance_Pa: float
    slope: float
    knee_cycles: float
    ultimate_Pa: float
    slope_below_knee: float | None = None

    @classmethod
    def of(cls, fatigue: Fatigue, section: SectionFatigue) -> 'SNCurve':
        return cls(section.endurance_limit_MPa * 1e6, fatigue.sn_slope, fatigue.knee_cycles,
                   fatigue.ultimate_shear_strength_MPa * 1e6, fatigue.slope_below_knee)

    def equivalent_amplitude(self, amplitude_Pa: ArrayLike, mean_Pa: ArrayLike) -> NDArray:
        """Goodman: the fully reversed amplitude of the same damage (inf at |mean| >= ultimate)."""
        a = np.asarray(amplitude_Pa, dtype=float)
        ratio = 1.0 - np.abs(np.asarray(mean_Pa, dtype=float)) / self.ultimate_Pa
        with np.errstate(divide='ignore'):
            return np.where(ratio > 0.0, a / np.where(ratio > 0.0, ratio, 1.0), np.inf)

    def cycles_to_failure(self, equivalent_Pa: ArrayLike) -> NDArray:
        s = np.asarray(equivalent_Pa, dtype=float)
        with np.errstate(divide='ignore', over='ignore'):
            rel = self.endurance_Pa / s
            above = self.knee_cycles * rel ** self.slope
            if self.slope_below_knee is None:
                below = np.full_like(s, np.inf)
            else:
                below = self.knee_cycles * rel ** self.slope_below_knee
        return np.where(s >= self.endurance_Pa, above, below)

    def damage(self, amplitude_Pa: ArrayLike, mean_Pa: ArrayLike, count: ArrayLike) -> float:
        """Miner sum of cycles (amplitude, mean, count)."""
        n = self.cycles_to_failure(self.equivalent_amplitude(amplitude_Pa, mean_Pa))
        with np.errstate(divide='ignore', invalid='ignore'):
            d = np.where(np.isinf(n), 0.0, np.asarray(count, dtype=float) / n)
        return float(d.sum())


# --------------------------------------------------------------------------- streaming counter

def continue_rainflow(base: NDArray, points: NDArray) -> tuple[NDArray, NDArray]:
    """``fatpack.find_rainflow_cycles(concatenate([base, points]))`` for a ``base`` from which no
    four-point cycle can be extracted (a residue, or a part of one that starts with it): its
    points are only reached when the cycles closed by the new ones reach back into it, so the
    cost is that of the new points, not of the residue. (closed cycles (N, 2), residue)."""
    closed, residue, _ = _continue_rainflow(base, points)
    return closed, residue


def _continue_rainflow(base: NDArray, points: NDArray) -> tuple[NDArray, NDArray, int]:
    """``continue_rainflow``, and how many leading points of ``base`` the residue still starts with."""
    cut = base.size                    # base[:cut] is untouched, the rest is on the stack
    take = min(cut, 64)
    stack: list[float] = base[cut - take:].tolist()
    cut -= take
    n = len(stack)
    closed: list[list[float]] = []
    append, close = stack.append, closed.append
    for p in points.tolist():
        append(p)
        n += 1
        while n >= 4:
            s0, s1, s2 = stack[-4], stack[-3], stack[-2]
            d2 = s2 - s1 if s2 >= s1 else s1 - s2           # |.| without a call: the loop's cost
            d1 = s1 - s0 if s1 >= s0 else s0 - s1
            d3 = p - s2 if p >= s2 else s2 - p
            if d2 <= d1 and d2 <= d3:                       # fatpack's four-point rule
                close([s1, s2])
                del stack[-3:-1]
                n -= 2
                if n < 4 and cut:                     # reaching back into the base
                    take = min(cut, 64)
                    stack[:0] = base[cut - take:cut].tolist()
                    cut -= take
                    n += take
            else:
                break
    residue = np.concatenate([base[:cut], np.array(stack, dtype=float)])
    return np.array(closed, dtype=float).reshape(-1, 2), residue, cut



@dataclass
class RainflowCounter:
    """Streaming rainflow count and Miner damage of one stress history (bounded memory)."""
    curve: SNCurve
    keep_cycles: bool = False                  # keep every counted cycle (tests, small runs)
    max_residue: int = 20_000                  # reversals; the oldest beyond are counted as halves
    damage: float = 0.0                        # closed cycles only; see ``total_damage``
    cycles: float = 0.0
    max_equivalent_Pa: float = 0.0
    histogram: NDArray = field(default_factory=lambda: np.zeros(HISTOGRAM_EDGES.size, dtype=float))
    residue: NDArray = field(default_factory=lambda: np.zeros(0))
    counted: list = field(default_factory=list)    # (range, mean, count) if keep_cycles

    def add(self, stress_Pa: ArrayLike) -> None:
        """Append a piece of the history (its samples or its extrema, in time order)."""
        new = np.asarray(stress_Pa, dtype=float).ravel()
        if self.residue.size < 3:
            seq = reversals(np.concatenate([self.residue, new]))
            if seq.size < 4:
                self.residue = seq
                return
            closed, self.residue = fatpack.find_rainflow_cycles(seq)
        else:
            # the count continues from the residue instead of passing it again (a run-up's residue
            # grows to thousands of reversals): the same cycles and residue (``continue_rainflow``)
            d_old, eq_old = self._residue_terms()
            tail = reversals(np.concatenate([self.residue[-2:], new]))
            closed, self.residue, kept = _continue_rainflow(self.residue[:-2], tail)
            k = max(kept - 1, 0)                   # half cycles of the residue that did not change
            d_new, eq_new = self._half_terms(self.residue[k:])
            self._terms = (self.residue, np.concatenate([d_old[:k], d_new]), np.concatenate([eq_old[:k], eq_new]))
        if len(closed):
            self._count(np.abs(closed[:, 1] - closed[:, 0]), 0.5 * (closed[:, 0] + closed[:, 1]), 1.0)
        if self.residue.size > self.max_residue:
            cut = self.residue.size - self.max_residue // 2
            old = self.residue[:cut + 1]
            self._count(np.abs(np.diff(old)), 0.5 * (old[1:] + old[:-1]), 0.5)
            d, eq = self._residue_terms()
            self.residue = self.residue[cut:]
            self._terms = (self.residue, d[cut:], eq[cut:])

    def _count(self, rng: NDArray, mean: NDArray, count: float) -> None:
        amp = 0.5 * rng
        eq = self.curve.equivalent_amplitude(amp, mean)
        self.damage += self.curve.damage(amp, mean, np.full(rng.size, count))
        self.cycles += count * rng.size
        if rng.size:
            self.max_equivalent_Pa = max(self.max_equivalent_Pa, float(eq.max()))
        idx = np.minimum(np.searchsorted(HISTOGRAM_EDGES, eq / self.curve.endurance_Pa, side='right') - 1,
                         HISTOGRAM_EDGES.size - 1)
        np.add.at(self.histogram, idx, count)
        if self.keep_cycles:
            self.counted += [(float(r), float(m), count) for r, m in zip(rng, mean)]

    def residue_half_cycles(self) -> tuple[NDArray, NDArray]:
        """(ranges, means) of the residue, each a half cycle (ASTM E1049-85)."""
        r = self.residue
        return np.abs(np.diff(r)), 0.5 * (r[1:] + r[:-1])

    def _half_terms(self, r: NDArray) -> tuple[NDArray, NDArray]:
        """(damage, equivalent amplitude) of each half cycle of the reversals ``r`` (as
        ``SNCurve.damage`` computes them, element by element)."""
        rng, mean = np.abs(np.diff(r)), 0.5 * (r[1:] + r[:-1])
        eq = self.curve.equivalent_amplitude(0.5 * rng, mean)
        n = self.curve.cycles_to_failure(eq)
        with np.errstate(divide='ignore', invalid='ignore'):
            d = np.where(np.isinf(n), 0.0, np.full(rng.size, 0.5) / n)
        return d, eq

    def _residue_terms(self) -> tuple[NDArray, NDArray]:
        """``_half_terms`` of the residue, kept up to date by ``add`` (a report every few cycles
        would otherwise evaluate the S-N curve over the whole residue each time)."""
        terms = getattr(self, '_terms', None)
        if terms is None or terms[0] is not self.residue:
            terms = self._terms = (self.residue, *self._half_terms(self.residue))
        return terms[1], terms[2]

    @property
    def total_damage(self) -> float:
        """Damage so far with the open residue counted as half cycles (the run closed now)."""
        d, _ = self._residue_terms()
        return self.damage + float(d.sum())

    def close(self) -> None:
        """End of the run: count the residue as half cycles and start afresh."""
        rng, mean = self.residue_half_cycles()
        self._count(rng, mean, 0.5)
        self.residue = np.zeros(0)

    @property
    def safety_factor(self) -> float:
        """Endurance limit over the largest equivalent amplitude (closed and residue cycles)."""
        _, eq = self._residue_terms()
        top = self.max_equivalent_Pa
        if eq.size:
            top = max(top, float(eq.max()))
        return math.inf if top == 0.0 else self.curve.endurance_Pa / top


@dataclass(frozen=True)
class SectionDamage:
    section: str
    damage: float                  # Miner sum so far (residue as half cycles)
    cycles: float                  # rainflow cycles counted
    max_equivalent_MPa: float      # largest Goodman-equivalent shear stress amplitude
    safety_factor: float           # endurance limit / max_equivalent


@dataclass(frozen=True)
class FatigueReport:
    sections: dict[str, SectionDamage]
    engine_cycles: int

    @property
    def worst(self) -> SectionDamage:
        """The section with the largest damage; without damage the smallest safety factor."""
        return max(self.sections.values(), key=lambda s: (s.damage, -s.safety_factor))

    def describe(self) -> str:
        w = self.worst
        return (f'crankshaft fatigue: worst section {w.section}, damage {w.damage:.3g} this run, '
                f'safety factor {w.safety_factor:.2f} against the endurance limit')


class FatigueMonitor:
    """Cumulative fatigue of every configured section over a run, cycle batch by cycle batch."""

    def __init__(self, config: EngineConfig, n_points: int = 360, keep_cycles: bool = False,
                 flush_reversals: int = 2048, max_residue: int = 20_000):
        if config.fatigue is None:
            raise FatigueInputError(f'{config.source}: no fatigue block in the configuration')
        self.config = config
        self.n_points = n_points
        self.flush_reversals = flush_reversals
        self.sections = {s.section: s for s in config.fatigue.sections}
        self.counters = {name: RainflowCounter(SNCurve.of(config.fatigue, s), keep_cycles, max_residue)
                         for name, s in self.sections.items()}
        self._pending: dict[str, list[NDArray]] = {name: [] for name in self.sections}
        self._pending_size = dict.fromkeys(self.sections, 0)
        self.engine_cycles = 0

    def add_cycles(self, section: str, phasors_Nm: ArrayLike, mean_Nm: ArrayLike) -> None:
        """Feed S cycles of one section's torque (phasors (S, 24), mean (S,))."""
        if section not in self.counters:
            raise FatigueInputError(f'no fatigue data for section {section!r} (have {", ".join(self.counters)})')
        hist = torque_history(phasors_Nm, mean_Nm, self.n_points)
        ext = cycle_extrema(hist) * self.sections[section].stress_per_torque_Pa_per_Nm
        self._pending[section].append(ext)
        self._pending_size[section] += ext.size
        if self._pending_size[section] >= self.flush_reversals:
            self._flush(section)

    def _flush(self, section: str) -> None:
        if self._pending[section]:
            self.counters[section].add(np.concatenate(self._pending[section]))
            self._pending[section], self._pending_size[section] = [], 0

    def update(self, results: Results) -> None:
        """Feed every cycle of solved results, all sections."""
        for name in self.counters:
            sec = results.sections[name]
            self.add_cycles(name, sec.phasors_Nm, sec.mean_Nm)
        self.engine_cycles += int(results.speed_rpm.shape[0])

    def report(self) -> FatigueReport:
        out = {}
        for name, c in self.counters.items():
            self._flush(name)
            sf = c.safety_factor
            out[name] = SectionDamage(name, c.total_damage, c.cycles + 0.5 * max(c.residue.size - 1, 0),
                                      c.curve.endurance_Pa / sf / 1e6 if sf != math.inf else 0.0, sf)
        return FatigueReport(out, self.engine_cycles)
