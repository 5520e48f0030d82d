"""The per-cycle condition pipeline: one class for the live solver node and ``tva analyze``.

``ConditionMonitor.update(time_s, speed_rpm, pressure_bar, results)`` takes solved cycles (one,
or a batch in cycle order; a batch gives the same numbers as its cycles one by one) and keeps,
over the run:

- misfire and imbalance (``misfire.MisfireDetector``): the events (one ``Event`` per misfire
  cycle and cylinder, imbalance on / off), the misfire rate per 1000 cycles per cylinder and the
  imbalance flags, per cycle (what the alarm is made from);
- the damper temperatures (``thermal.DamperTemperature``) integrated over engine time: each
  cycle's damper power and speed held over the cycle's own duration 120 / n (zero-order hold;
  after a gap in the cycles, over the time since the previous one: ``steps_s``); with ``film_feedback`` the viscous film's temperature is fed back
  into the film law: ``solver()`` is the solver with the film at its current temperature
  (``thermal.FilmFeedback``, quantised to ``film_resolution_K`` with a hysteresis of a quarter
  step), the one the next cycle is solved with;
- the cumulative fatigue damage per crankshaft section (``fatigue.FatigueMonitor``), with the
  worst section and the safety factor against the endurance limit;
- the extra checks, ``Check`` objects next to the core's: ``damper_temperature[<element>]``
  (film or rubber temperature, C; ERROR at the element's ``max_temperature_C``, WARN at
  ``temperature_warn_fraction`` of the permitted rise above ambient), so the monitor's limit
  and alarm machinery handles them like any other check.

``solve_run`` solves a recorded run with the feedback, cycle-exact with the live node: a batch
is solved with the current film temperature and accepted up to the first cycle after which the
quantised temperature changes; the rest is solved again with the new one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tva_ros.condition.fatigue import FatigueMonitor, FatigueReport
from tva_ros.condition.misfire import Event, MisfireDetector, MisfireSettings
from tva_ros.condition.thermal import DamperTemperature, FilmFeedback, ThermalInputError
from tva_ros.core.config import EngineConfig
from tva_ros.core.errors import TvaError
from tva_ros.core.limits import Check
from tva_ros.core.pipeline import Results, Solver, concat_results

TEMPERATURE_CHECK = 'damper_temperature'


class ConditionInputError(TvaError, ValueError):
    """Cycles or settings that the condition pipeline cannot use."""


@dataclass(frozen=True)
class ConditionSettings:
    """Settings of the condition pipeline (the solver node's parameters and ``tva analyze``)."""
    misfire: MisfireSettings = MisfireSettings()
    film_feedback: bool = False            # the solver's film follows the modelled temperature
    film_resolution_K: float = 0.5
    temperature_warn_fraction: float = 0.9
    fatigue_report_cycles: int = 20         # a fatigue report (published) every this many cycles
    gap_s: float = 1.0                      # cycles further apart than their duration + this: a gap

    def __post_init__(self) -> None:
        if isinstance(self.fatigue_report_cycles, bool) or not isinstance(self.fatigue_report_cycles, int) \
                or self.fatigue_report_cycles < 1:
            raise ConditionInputError(f'fatigue_report_cycles must be a positive integer, '
                                      f'got {self.fatigue_report_cycles!r}')
        if not 0.0 < self.temperature_warn_fraction <= 1.0:
            raise ConditionInputError(f'temperature_warn_fraction must be within 0 .. 1, '
                                      f'got {self.temperature_warn_fraction}')
        if not self.film_resolution_K > 0.0:
            raise ConditionInputError(f'film_resolution_K must be positive, got {self.film_resolution_K}')


@dataclass(frozen=True)
class ConditionCycles:
    """What ``update`` computed for S cycles, per cycle."""
    events: list[Event]
    net_imep_bar: NDArray           # (S, n_cyl)
    gross_imep_bar: NDArray         # (S, n_cyl)
    relative_imep: NDArray          # (S, n_cyl) gross IMEP / median of the others
    misfire: NDArray                # (S, n_cyl) bool
    misfire_rate_per_1000: NDArray  # (S, n_cyl)
    imbalance_loss: NDArray         # (S, n_cyl) averaged IMEP loss (fraction), NaN: not enough cycles
    imbalanced: NDArray             # (S, n_cyl) bool
    film_C: dict[str, NDArray]      # element -> (S,) film (or rubber) temperature
    body_C: dict[str, NDArray]      # element -> (S,) body temperature
    model_film_C: NDArray           # (S,) film temperature the cycle was solved with (NaN: configured)
    checks: list[Check]             # damper_temperature[<element>], arrays over the S cycles
    fatigue: list[tuple[int, FatigueReport]]   # (cycle index within these S, report after it)


@dataclass
class ConditionMonitor:
    """Misfire, damper temperature and crankshaft fatigue over a run, cycle by cycle."""
    config: EngineConfig
    settings: ConditionSettings = ConditionSettings()
    misfire: MisfireDetector = field(init=False)
    temperature: DamperTemperature = field(init=False)
    fatigue: FatigueMonitor | None = field(init=False)
    feedback: FilmFeedback | None = field(init=False)
    last_time_s: float | None = field(init=False, default=None)
    events: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        self.misfire = MisfireDetector(self.config.engine, self.settings.misfire)
        self.feedback = None
        if self.settings.film_feedback:
            try:
                self.feedback = FilmFeedback(self.config, self.settings.film_resolution_K)
            except ThermalInputError as exc:
                raise ConditionInputError(f'film_feedback: {exc}') from None
        self.temperature = self.feedback.temperatures if self.feedback else DamperTemperature(self.config)
        self._film_key = math.nan
        if self.feedback:
            r = self.settings.film_resolution_K
            self._film_key = round(self.feedback.film_temperature_C / r) * r
        self.fatigue = FatigueMonitor(self.config) if self.config.fatigue is not None else None
        self._fatigue_kept: list[tuple[Results, int, int]] = []   # cycles a .. b - 1 of solved results
        self._fatigue_cycles = 0                                   # not yet fed to the fatigue monitor

    # ---------------------------------------------------------------- the solver
    def solver(self, base: Solver) -> Solver:
        """The solver for the next cycle: ``base``, or with the feedback the film at its temperature."""
        return self.feedback.solver(self._film_key) if self.feedback else base

    def model_film_C(self) -> float:
        """The film temperature the next cycle is solved with (NaN: the configured one): the
        film's temperature quantised to ``film_resolution_K``, moved only once the film is 0.75
        of a step away from it (a film on a rounding boundary does not flip every cycle)."""
        return self._film_key

    def _next_film_key(self, film_C: ArrayLike) -> NDArray:
        """Whether each film temperature moves the quantised one (the hysteresis of ``model_film_C``)."""
        return np.abs(np.asarray(film_C, dtype=float) - self._film_key) >= 0.75 * self.settings.film_resolution_K

    # ---------------------------------------------------------------- update
    def update(self, time_s: ArrayLike, speed_rpm: ArrayLike, pressure_bar: ArrayLike,
               results: Results) -> ConditionCycles:
        """Feed S solved cycles (times (S,) engine s, speeds (S,), pressures (S, n_cyl, N), their
        results); scalars and (n_cyl, N) for one cycle."""
        t = np.atleast_1d(np.asarray(time_s, dtype=float))
        n = np.atleast_1d(np.asarray(speed_rpm, dtype=float))
        size = t.shape[0]
        if results.speed_rpm.shape[0] != size:
            raise ConditionInputError(f'{size} cycle time(s) for {results.speed_rpm.shape[0]} solved cycle(s)')
        if np.any(np.diff(t) < 0) or (self.last_time_s is not None and size and t[0] < self.last_time_s):
            raise ConditionInputError('cycle times must not go backwards')
        model_C = np.full(size, self.model_film_C())
        events = self.misfire.update(t, n, pressure_bar)
        d = self.misfire
        cmp = d.last
        # temperatures: S exact steps in one batched recursion per element
        dt = self.steps_s(t, results.speed_rpm)
        film, body = {}, {}
        for name, model in self.temperature.models.items():
            p = np.asarray(results.damper_power_W[name], dtype=float)
            b = model.simulate(dt, p, results.speed_rpm, start_C=self.temperature.body_C[name])
            body[name] = b
            film[name] = model.film_temperature_C(b, p)
            self.temperature.body_C[name] = float(b[-1])
            self.temperature.power_W[name] = float(p[-1])
        reports = []
        if self.fatigue is not None:
            # kept until a report is due (the report after cycle c, c + 1 a multiple of
            # fatigue_report_cycles of the run), then fed in one batch: the same reports however
            # cycles are batched, and one fatigue pass per report instead of one per cycle live
            every = self.settings.fatigue_report_cycles
            start = self.fatigue.engine_cycles + self._fatigue_cycles
            first = (-(start + 1)) % every                  # the first k with (start + k + 1) % every == 0
            a = 0
            for b in list(range(first, size, every)):
                self._keep_fatigue(results, a, b + 1)
                a = b + 1
                reports.append((b, self.fatigue_report()))
            if a < size:
                self._keep_fatigue(results, a, size)
        self.last_time_s = float(t[-1])
        self.events += len(events)
        if self.feedback and self._next_film_key(self.feedback.film_temperature_C):
            r = self.settings.film_resolution_K
            self._film_key = round(self.feedback.film_temperature_C / r) * r
        return ConditionCycles(events, cmp.net_bar, cmp.gross_bar, cmp.relative, cmp.misfire,
                               d.last_rate, d.last_loss, d.last_imbalanced, film, body, model_C,
                               self.temperature_checks(film), reports)

    def steps_s(self, time_s: NDArray, speed_rpm: NDArray) -> NDArray:
        """The engine time each cycle stands for: its own duration 120 / n (a four-stroke cycle),
        or, after a gap (the time since the previous cycle beyond the duration by more than
        ``gap_s``: cycles not received), the time since the previous cycle. From the data, not
        the clocks, so that live (the node's clock when it solves) and offline (the bag's log
        times) integrate the same steps."""
        duration = 120.0 / np.asarray(speed_rpm, dtype=float)
        t = np.asarray(time_s, dtype=float)
        prev = t[0] if self.last_time_s is None else self.last_time_s
        since = np.diff(np.concatenate([[prev], t]))
        return np.where(since > duration + self.settings.gap_s, since, duration)

    def temperature_checks(self, film_C: dict[str, NDArray]) -> list[Check]:
        """``damper_temperature[<element>]`` of cycles' film temperatures (arrays over cycles)."""
        out = []
        f = self.settings.temperature_warn_fraction
        for name, value in film_C.items():
            p = self.temperature.models[name].params
            warn = p.ambient_temperature_C + f * (p.max_temperature_C - p.ambient_temperature_C)
            value = np.asarray(value, dtype=float)
            out.append(Check(f'{TEMPERATURE_CHECK}[{name}]', 'C', value, np.full(value.shape, warn),
                             np.full(value.shape, p.max_temperature_C)))
        return out

    # ---------------------------------------------------------------- state
    def _keep_fatigue(self, results: Results, a: int, b: int) -> None:
        if b > a:
            self._fatigue_kept.append((results, a, b))
            self._fatigue_cycles += b - a

    def _feed_fatigue(self) -> None:
        """The kept cycles into the fatigue monitor, one batch per section."""
        kept, self._fatigue_kept, self._fatigue_cycles = self._fatigue_kept, [], 0
        if not kept:
            return
        for name in self.fatigue.counters:
            phasors = np.concatenate([r.sections[name].phasors_Nm[a:b] for r, a, b in kept])
            mean = np.concatenate([r.sections[name].mean_Nm[a:b] for r, a, b in kept])
            self.fatigue.add_cycles(name, phasors, mean)
        self.fatigue.engine_cycles += sum(b - a for _, a, b in kept)

    def fatigue_report(self) -> FatigueReport | None:
        """Fatigue over every cycle so far (None without fatigue data)."""
        if self.fatigue is None:
            return None
        self._feed_fatigue()
        return self.fatigue.report()

    def film_temperatures_C(self) -> dict[str, float]:
        return {name: self.temperature.film_C(name) for name in self.temperature.models}


def solve_run(monitor: ConditionMonitor, base: Solver, time_s: NDArray, speed_rpm: NDArray,
              pressure_bar: list[NDArray], batch: int = 256) -> tuple[Results, list[ConditionCycles]]:
    """Solve validated cycles in order and feed them to ``monitor``, each cycle with the solver
    the live node would use (``monitor.solver``): batched, and with the film feedback exact."""
    parts, conds = [], []
    i, size = 0, len(speed_rpm)
    while i < size:
        j = min(i + batch, size)
        while j > i + 1 and len({pressure_bar[k].shape for k in range(i, j)}) > 1:   # one grid per batch
            j -= 1
        solver = monitor.solver(base)
        p = np.stack(pressure_bar[i:j])
        res = solver.solve(speed_rpm[i:j], p, validated=True)
        if monitor.feedback is not None:
            k = _accepted(monitor, time_s[i:j], res)
            res, p = _head(res, k), p[:k]
            j = i + k
        conds.append(monitor.update(time_s[i:j], speed_rpm[i:j], p, res))
        parts.append(res)
        i = j
    return (parts[0] if len(parts) == 1 else concat_results(parts)), conds     # one part: no copy


def _accepted(monitor: ConditionMonitor, time_s: NDArray, res: Results) -> int:
    """How many cycles of a batch solved at the current film temperature stand: up to and with the
    first one after which the quantised film temperature changes."""
    fb = monitor.feedback
    name = fb.element.name
    model = monitor.temperature.models[name]
    dt = monitor.steps_s(time_s, res.speed_rpm)
    p = np.asarray(res.damper_power_W[name], dtype=float)
    body = model.simulate(dt, p, res.speed_rpm, start_C=monitor.temperature.body_C[name])
    changed = np.flatnonzero(monitor._next_film_key(model.film_temperature_C(body, p)))
    return int(changed[0]) + 1 if changed.size else len(time_s)


def _head(res: Results, k: int) -> Results:
    return slice_results(res, 0, k)


def slice_results(res: Results, a: int, b: int) -> Results:
    """Cycles a .. b - 1 of results (the same object for all of them)."""
    if a == 0 and b == res.speed_rpm.shape[0]:
        return res
    return res.cycles(slice(a, b))


def concat_conditions(parts: list[ConditionCycles]) -> ConditionCycles:
    """Join the per-cycle condition outputs of several batches."""
    cat = np.concatenate
    first = parts[0]
    return ConditionCycles(
        [e for p in parts for e in p.events], *(cat([getattr(p, a) for p in parts]) for a in (
            'net_imep_bar', 'gross_imep_bar', 'relative_imep', 'misfire', 'misfire_rate_per_1000',
            'imbalance_loss', 'imbalanced')),
        {k: cat([p.film_C[k] for p in parts]) for k in first.film_C},
        {k: cat([p.body_C[k] for p in parts]) for k in first.body_C},
        cat([p.model_film_C for p in parts]),
        [Check(c.name, c.unit, cat([p.checks[i].value for p in parts]), cat([p.checks[i].warn for p in parts]),
               cat([p.checks[i].error for p in parts])) for i, c in enumerate(first.checks)],
        [(k + off, rep) for p, off in zip(parts, np.cumsum([0] + [p.model_film_C.size for p in parts]))
         for k, rep in p.fatigue])


def slice_conditions(c: ConditionCycles, a: int, b: int) -> ConditionCycles:
    """Cycles a .. b-1 of the per-cycle condition outputs (events: those of these cycles' times)."""
    return ConditionCycles(
        [],  # events carry times, not cycle indices: a slice is for the per-cycle messages
        *(getattr(c, f)[a:b] for f in ('net_imep_bar', 'gross_imep_bar', 'relative_imep', 'misfire',
                                        'misfire_rate_per_1000', 'imbalance_loss', 'imbalanced')),
        {k: v[a:b] for k, v in c.film_C.items()},
        {k: v[a:b] for k, v in c.body_C.items()},
        c.model_film_C[a:b],
        [Check(k.name, k.unit, k.value[a:b], k.warn[a:b], k.error[a:b]) for k in c.checks],
        [(k - a, rep) for k, rep in c.fatigue if a <= k < b])
