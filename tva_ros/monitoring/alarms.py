"""Alarm logic of the monitor (no ROS): debounced limit states and the predictive speed check.

- ``LimitState`` turns a value per cycle into a level that does not flap: it rises only after
  ``debounce`` consecutive cycles at or above a threshold and falls only after ``debounce``
  consecutive cycles below the threshold lowered by the hysteresis fraction.
- ``predict_barred_ranges`` sweeps the model with the current pressure held fixed (the current
  load) over the speed range and returns the speed ranges in which a check would reach ERROR
  (barred) or WARN, each with its worst predicted load.
- ``approach_warning`` warns while the engine moves towards a barred range, before it enters.
- ``AlarmState``: the levels of all checks, the approach warning and the condition alarms
  (misfire, imbalance, damper health, model mismatch) -> the one current ``Alarm`` (level,
  kind, subject, text), as the monitor node publishes it, ``tva analyze`` writes it and the
  console prints it: consumers read ``kind`` and ``subject``, never the prose.
- ``misfire_alarm``: the misfire / imbalance alarm of one cycle's per-cylinder state (rate per
  1000 cycles, imbalance flags), from ``/tva/cylinder_imep`` live and from the condition
  pipeline offline.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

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
    advice: str = ''         # what makes the range safe (the safe operating envelope), if known

    def describe(self) -> str:
        return (f'{self.low_rpm:.0f}-{self.high_rpm:.0f} r/min: {self.check} up to {self.worst_value:.4g} '
                f'{self.unit} at {self.worst_speed_rpm:.0f} r/min (limit {self.limit:.4g} {self.unit})')

    def with_advice(self, advice: str) -> 'SpeedRange':
        """The range with the envelope's advice ('2000-2100 r/min passes at <= 45 % load')."""
        from dataclasses import replace
        return replace(self, advice=advice)

    def contains(self, speed_rpm: float) -> bool:
        return self.low_rpm <= speed_rpm <= self.high_rpm


def prediction_grid(config, step_rpm: float) -> NDArray:
    """The speeds of the barred-range prediction: the configured speed range at ``step_rpm``."""
    e = config.engine
    return np.arange(e.speed_min_rpm, e.speed_max_rpm + 1e-9, step_rpm)


def predict_barred_ranges(solver: Solver, pressure_bar: NDArray, speeds_rpm: NDArray,
                          level: Level = Level.ERROR) -> list[SpeedRange]:
    """Contiguous speed ranges where any check reaches ``level`` with this pressure at every speed."""
    return predict_barred_ranges_many(solver, np.asarray(pressure_bar)[None], speeds_rpm, level)[0]


def predict_barred_ranges_many(solver: Solver, pressures_bar: NDArray, speeds_rpm: NDArray,
                               level: Level = Level.ERROR) -> list[list[SpeedRange]]:
    """``predict_barred_ranges`` for each of pressures (P, n_cyl, N), all in one batch.

    The checks come from the solver's ``CheckSweep`` of this grid (cached: one FFT and one small
    product per pressure), with the cycle synthesis only where a check can reach ``level``: the
    same ranges and worst checks as the plain solve, their values to rounding (tested).
    """
    from tva_ros.core.sweep import CheckSweep
    speeds_rpm = np.asarray(speeds_rpm, dtype=float)
    checks = CheckSweep.of(solver, speeds_rpm).checks(pressures_bar, level=level)     # (P, S) arrays
    at = np.array([c.level for c in checks]) >= level                    # (checks, P, S)
    masked = np.where(at, np.array([c.utilisation for c in checks]), -np.inf)
    hit = np.zeros((at.shape[1], at.shape[2] + 2), dtype=np.int8)
    hit[:, 1:-1] = at.any(axis=0)
    starts = np.argwhere(np.diff(hit, axis=1) == 1)                      # (pressure, first speed), in order
    stops = np.argwhere(np.diff(hit, axis=1) == -1)[:, 1]                # one past the last speed
    out: list[list[SpeedRange]] = [[] for _ in range(at.shape[1])]
    for (k, start), stop in zip(starts.tolist(), stops.tolist()):
        seg = masked[:, k, start:stop]
        ci, si = np.unravel_index(np.argmax(seg), seg.shape)           # the worst utilisation in the range
        c = checks[ci]
        i = start + si
        out[k].append(SpeedRange(float(speeds_rpm[start]), float(speeds_rpm[stop - 1]), level, c.name,
                                 float(c.value[k, i]), c.unit,
                                 float(c.error[k, i] if level == Level.ERROR else c.warn[k, i]),
                                 float(speeds_rpm[i])))
    return out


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


ADVICE_GRID_STEP = 0.1      # load grid of the advice's envelope (fraction of the current load)
ADVICE_TOLERANCE = 0.01     # its bisection tolerance: the advice is good to about 1 % of the load


def advise(solver: Solver, pressure_bar: NDArray, ranges: list[SpeedRange], speed_rpm: float,
           approach: SpeedRange | None, step_rpm: float, envelopes: bool = False,
           previous: list[SpeedRange] = ()):
    """The barred ranges with the envelope's advice for the two that an alarm shows: the one
    approached and the one the engine is in (``condition.envelope.envelope_from_pressure`` over
    the range's speeds only, at the prediction step: the current pressure scaled).

    A range of ``previous`` (the last prediction's) with the same bounds and level keeps its
    advice (an envelope costs about 1 ms per speed: it is recomputed when the range moves, which
    a change of load does). Returns (ranges, approach), and with ``envelopes`` also the
    ``Envelope`` of each range advised anew.
    """
    known = {(r.low_rpm, r.high_rpm, r.level): r.advice for r in previous if r.advice}
    from tva_ros.condition.envelope import envelope_from_pressure
    from tva_ros.core.sweep import CheckSweep
    out, envs = [], []
    sweep = None
    for r in ranges:
        if (r == approach or r.contains(speed_rpm)) and (r.low_rpm, r.high_rpm, r.level) in known:
            r = r.with_advice(known[(r.low_rpm, r.high_rpm, r.level)])
        elif r == approach or r.contains(speed_rpm):
            speeds = np.arange(r.low_rpm, r.high_rpm + 1e-9, step_rpm)
            if sweep is None:               # the prediction's (cached): its speeds hold the range's
                sweep = CheckSweep.of(solver, prediction_grid(solver.config, step_rpm))
            env = envelope_from_pressure(solver, pressure_bar, speeds, grid_step=ADVICE_GRID_STEP,
                                         tolerance=ADVICE_TOLERANCE, level=r.level, sweep=sweep)
            r = r.with_advice(env.advice(r.low_rpm, r.high_rpm))
            envs.append(env)
        if r.advice:
            if approach is not None and (approach.low_rpm, approach.high_rpm) == (r.low_rpm, r.high_rpm):
                approach = r
        out.append(r)
    return (out, approach, envs) if envelopes else (out, approach)


# ------------------------------------------------------------------------- the alarm

@dataclass(frozen=True)
class MonitorSettings:
    """The monitor's settings, with their defaults: the node's parameters and ``tva analyze``."""
    debounce_cycles: int = 3
    hysteresis: float = 0.05
    prediction_period_s: float = 1.0      # engine (ROS) time between barred-range predictions
    prediction_step_rpm: float = 10.0
    lookahead_s: float = 15.0
    approach_margin_rpm: float = 100.0


#: Alarm kinds: what an alarm is about (``Alarm.kind``), in the order of precedence (first wins):
#: stale (no results), overload (a check at ERROR), temperature (the damper temperature check at
#: ERROR, or at WARN below), damper_health (ERROR: overhaul), approach (heading into a barred
#: range: about to be an overload), misfire, warn (a check at WARN), imbalance, damper_health (WARN: service),
#: model_mismatch, ok. ``damper_health`` and ``model_mismatch`` are set by the measured channel
#: (issue 11), through ``AlarmState.set_damper_health`` and ``update_mismatch``.
KINDS = ('ok', 'warn', 'approach', 'overload', 'stale', 'misfire', 'imbalance', 'temperature', 'damper_health',
         'model_mismatch')
CONDITION_KINDS = ('misfire', 'imbalance')
#: checks whose alarm has a kind of its own (check name prefix -> kind)
CHECK_KINDS = {'damper_temperature[': 'temperature'}


def check_kind(name: str, default: str) -> str:
    """The alarm kind of a check at WARN or ERROR ('temperature' for damper_temperature[..])."""
    for prefix, kind in CHECK_KINDS.items():
        if name.startswith(prefix):
            return kind
    return default


def misfire_alarm(rate_per_1000: NDArray, imbalanced: NDArray, imbalance_loss: NDArray) -> tuple['Alarm | None', 'Alarm | None']:
    """(misfire alarm, imbalance alarm) of one cycle's per-cylinder state (arrays (n_cyl,)).

    Misfire: WARN while any cylinder has misfired within the detector's window (rate > 0),
    subject the cylinder with the highest rate; imbalance: WARN while a cylinder is flagged,
    subject the one with the largest loss.
    """
    rate = np.asarray(rate_per_1000, dtype=float)
    flags = np.asarray(imbalanced, dtype=bool)
    loss = np.asarray(imbalance_loss, dtype=float)
    mis = imb = None
    if (rate > 0).any():
        q = int(np.argmax(rate))
        more = [f'{i + 1}' for i in np.flatnonzero(rate > 0) if i != q]
        tail = f'; also cylinder {", ".join(more)}' if more else ''
        mis = Alarm(Level.WARN, 'misfire', f'cylinder {q + 1}',
                    f'misfire: cylinder {q + 1} misfires ({rate[q]:.0f} per 1000 cycles{tail})')
    if flags.any():
        q = int(np.nanargmax(np.where(flags, np.nan_to_num(loss, nan=0.0), -np.inf)))
        imb = Alarm(Level.WARN, 'imbalance', f'cylinder {q + 1}',
                    f'imbalance: cylinder {q + 1} IMEP {100 * loss[q]:.0f} % below the other cylinders')
    return mis, imb


@dataclass(frozen=True)
class Alarm:
    """The monitor's current alarm: level, what it is about, and the text for people."""
    level: Level
    kind: str          # one of KINDS
    subject: str       # the check (e.g. 'damper_power[ring1]'), 'barred_range[<low>-<high>]', 'solver' or ''
    message: str

    @property
    def key(self) -> tuple[Level, str, str]:
        """Identity of the alarm without its values: a change of key is a new alarm."""
        return self.level, self.kind, self.subject


def range_subject(r: SpeedRange) -> str:
    return f'barred_range[{r.low_rpm:.0f}-{r.high_rpm:.0f}]'


@dataclass
class AlarmState:
    """Debounced levels of every check, plus the approach warning: the alarm of the monitor.

    ``update`` takes one cycle's checks (name, value, warn, error); ``approach`` is set by the
    prediction; ``alarm`` composes the current ``Alarm``. The worst check wins (by level, then by
    utilisation); the precedence of the kinds is that of ``KINDS``' comment: an ERROR check first,
    then damper health at ERROR, an approach warning, a misfire, a WARN check, then the other
    condition alarms. ``condition`` holds the current condition alarms by kind
    (``set_condition``); ``barred`` the latest predicted ranges (with the envelope's advice,
    appended to an overload inside a barred range).
    """
    debounce: int = 3
    hysteresis: float = 0.05
    states: dict[str, LimitState] = field(default_factory=dict)
    latest: dict[str, tuple[float, float, float]] = field(default_factory=dict)   # value, warn, error
    approach: SpeedRange | None = None
    condition: dict[str, Alarm] = field(default_factory=dict)
    barred: list[SpeedRange] = field(default_factory=list)

    def set_condition(self, kind: str, alarm: Alarm | None) -> bool:
        """Set (or clear, None) the condition alarm of ``kind``; True if its key changed."""
        if kind not in CONDITION_KINDS:
            raise ValueError(f'condition alarm kind must be one of {CONDITION_KINDS}, got {kind!r}')
        before = self.condition.get(kind)
        if alarm is None:
            self.condition.pop(kind, None)
        else:
            self.condition[kind] = alarm
        return (before.key if before else None) != (alarm.key if alarm else None)
    # measured channel (issue 11): model against measurement per station, and the damper's condition
    mismatch: dict[str, LimitState] = field(default_factory=dict)          # station -> band ratio state
    mismatch_latest: dict[str, tuple[float, str]] = field(default_factory=dict)   # station -> (ratio, worst order)
    damper_health: tuple[Level, str, str] | None = None                     # (level, subject, text)

    def update_mismatch(self, station: str, ratio: float, order: float) -> bool:
        """One cycle's worst |measured - model| / band at ``station`` (above 1: outside the band),
        debounced like a check (WARN only); True if the level changed. NaN (not measured): no change."""
        if ratio != ratio:
            return False
        state = self.mismatch.setdefault(station, LimitState())
        state.debounce, state.hysteresis = self.debounce, self.hysteresis
        before = state.level
        state.update(float(ratio), 1.0, float('inf'))
        self.mismatch_latest[station] = (float(ratio), f'order {order:g}')
        return state.level != before

    def set_damper_health(self, level: Level, subject: str, text: str) -> bool:
        """The damper's condition from the calibration (``condition.health``); True if it changed."""
        new = (level, subject, text) if level > Level.OK else None
        changed = (new and new[:2]) != (self.damper_health and self.damper_health[:2])
        self.damper_health = new
        return bool(changed)

    def measured_alarm(self) -> Alarm | None:
        """WARN ``damper_health`` (subject the damper parameter: the diagnosis comes first) or
        ``model_mismatch`` (subject '<station>/order <k>'), or None."""
        if self.damper_health is not None:
            level, subject, text = self.damper_health
            return Alarm(level, 'damper_health', subject, text)
        bad = [s for s, st in self.mismatch.items() if st.level >= Level.WARN]
        if bad:
            station = max(bad, key=lambda s: self.mismatch_latest[s][0])
            ratio, order = self.mismatch_latest[station]
            return Alarm(Level.WARN, 'model_mismatch', f'{station}/{order}',
                         f'model and measurement disagree at the {station}, {order}: residual {ratio:.2g} x the band '
                         f'(the model no longer describes this engine: damper, configuration?)')
        return None

    def update(self, names: list[str], values: NDArray) -> bool:
        """One cycle's checks, ``values`` (checks, 3) = value, warn, error; True if a level changed."""
        changed = False
        for name, (value, warn, error) in zip(names, values):
            state = self.states.setdefault(name, LimitState())
            state.debounce, state.hysteresis = self.debounce, self.hysteresis
            before = state.level
            state.update(float(value), float(warn), float(error))
            self.latest[name] = (float(value), float(warn), float(error))
            changed |= state.level != before
        return changed

    def levels(self) -> dict[str, Level]:
        return {name: s.level for name, s in self.states.items()}

    def alarm(self, speed_rpm: float, stale_message: str | None = None) -> Alarm:
        """The current alarm at the solved cycle's ``speed_rpm``; ``stale_message``: no current results."""
        if stale_message is not None:
            return Alarm(Level.STALE, 'stale', 'solver', stale_message)
        worst = max(self.states, key=lambda n: (self.states[n].level, self.latest[n][0] / self.latest[n][2]),
                    default=None)
        level = self.states[worst].level if worst else Level.OK
        at = f'at {speed_rpm:.0f} r/min'
        cond = self.condition
        if level == Level.ERROR:
            v, _, e = self.latest[worst]
            kind = check_kind(worst, 'overload')
            inside = next((r for r in self.barred if r.contains(speed_rpm) and r.advice), None)
            advice = f' ({inside.advice})' if inside is not None else ''
            return Alarm(level, kind, worst, f'{kind}: {worst} {self._beyond(worst, v, e, "limit")}{advice} {at}')
        if self.damper_health is not None and self.damper_health[0] == Level.ERROR:
            return self.measured_alarm()
        if self.approach is not None:
            advice = f': {self.approach.advice}' if self.approach.advice else ''
            return Alarm(Level.WARN, 'approach', range_subject(self.approach),
                         f'approaching barred speed range {self.approach.describe()}{advice}')
        if 'misfire' in cond:
            return cond['misfire']
        if level == Level.WARN:
            v, w, _ = self.latest[worst]
            kind = check_kind(worst, 'warn')
            prefix = 'temperature: ' if kind == 'temperature' else ''
            return Alarm(level, kind, worst, f'{prefix}{worst} {self._beyond(worst, v, w, "warning level")} {at}')
        if 'imbalance' in cond:
            return cond['imbalance']
        measured = self.measured_alarm()
        if measured is not None:
            return measured
        return Alarm(Level.OK, 'ok', '', 'all checks within limits')

    def _beyond(self, name: str, value: float, threshold: float, what: str) -> str:
        """'<value> above <what> <threshold>', or, while the level is held on the way down
        (hysteresis and debounce), what it takes to fall."""
        if value >= threshold:
            return f'{value:.4g} above {what} {threshold:.4g}'
        st = self.states[name]
        return (f'{value:.4g}, back below {what} {threshold:.4g}: held until below '
                f'{threshold * (1.0 - st.hysteresis):.4g} for {st.debounce} cycles')


_PREDICTORS: dict[tuple[int, float], Solver] = {}


def prediction_solver(solver: Solver, film_C: float) -> Solver:
    """``solver``'s configuration with the viscous film at ``film_C`` (cached): the prediction
    uses the damper temperature the solver runs with."""
    key = (id(solver.config), float(film_C))
    s = _PREDICTORS.get(key)
    if s is None:
        if len(_PREDICTORS) > 64:
            _PREDICTORS.clear()
        s = _PREDICTORS[key] = Solver(solver.config.with_film_temperature(film_C))
    return s


@dataclass
class AlarmTimeline:
    """The monitor's verdicts over a recorded run: debounced levels and the alarm changes."""
    levels: NDArray                                            # (checks, cycles) Level values
    changes: list[tuple[int, Alarm, list[SpeedRange]]]         # (cycle index, alarm, barred ranges then)

    def alarm_levels(self, cycles: int) -> NDArray:
        """The alarm's level at every cycle (approach warnings included), (cycles,)."""
        out = np.zeros(cycles, dtype=int)
        for (i, alarm, _), nxt in zip(self.changes, self.changes[1:] + [(cycles, None, None)]):
            out[i:nxt[0]] = int(alarm.level)
        return out


PREDICTIONS_PER_SOLVE = 8       # barred-range predictions batched into one check sweep (16: +45 MB of
                                # temporaries at the peak of tva analyze, for no speed)


class AlarmReplay:
    """The monitor's alarm logic over solved cycles in engine time, fed chunk by chunk.

    ``tva analyze`` streams a bag: each batch of solved cycles is fed as it comes, so that
    neither the pressures nor the raw messages of the whole run are kept. The result does not
    depend on how the run is cut into chunks (the state carries over; tested).
    """

    def __init__(self, solver: Solver, settings: MonitorSettings = MonitorSettings(), keep_levels: bool = True):
        """``keep_levels=False``: ``feed`` returns each chunk's levels but they are not kept for
        ``timeline`` (its levels are then (checks, 0)): memory flat over a long run."""
        from tva_ros.monitoring.speed_trend import SpeedTrend
        self.solver = solver
        self.settings = settings
        self.grid = prediction_grid(solver.config, settings.prediction_step_rpm)
        self.state = AlarmState(settings.debounce_cycles, settings.hysteresis)
        self.trend = SpeedTrend()
        self.changes: list[tuple[int, Alarm, list[SpeedRange]]] = []
        self._levels: list[NDArray] = []
        self.keep_levels = keep_levels
        self._barred: list[SpeedRange] = []
        self._next_prediction = -np.inf
        self._last_key = None
        self.cycles = 0
        self.measured = None     # monitoring.measured.MeasuredReplay: the measured channel's alarms

    def measure(self, stations, settings=None, calibration=None):
        """Replay the measured channel's alarms too (``monitoring.measured.MeasuredReplay`` at these
        encoder stations, with the solver node's ``LiveCalibration`` or None); returns it."""
        from tva_ros.monitoring.measured import MeasuredReplay, MeasuredSettings
        self.measured = MeasuredReplay(self.state, stations, settings or MeasuredSettings(), calibration)
        return self.measured

    def schedule(self, time_s: NDArray) -> list[int]:
        """The cycles of the next chunk (times in order) that predict: engine time alone decides,
        once every ``prediction_period_s`` (the schedule moves on: call once per chunk, in order)."""
        due, nxt = [], self._next_prediction
        for i, t in enumerate(np.asarray(time_s, dtype=float).tolist()):
            if t >= nxt:
                due.append(i)
                nxt = t + self.settings.prediction_period_s
        self._next_prediction = nxt
        return due

    def predictions(self, due: list[int], pressure_bar, model_film_C: NDArray | None = None
                    ) -> dict[int, tuple[Solver, list[SpeedRange]]]:
        """The barred ranges predicted at the ``due`` cycles of a chunk (``schedule``), one batched
        solve per prediction model (the film temperature the cycle was solved with). Pure."""
        return predict_due(self.solver, self.grid, due, pressure_bar, model_film_C)

    def advisor(self) -> 'BarredPrediction':
        """A ``BarredPrediction`` of this replay's solver and settings: fed every chunk in order,
        it gives what ``feed(advised=)`` takes (it may run in another thread or process)."""
        return BarredPrediction(self.solver, self.settings)

    def feed(self, time_s: NDArray, speed_rpm: NDArray, checks: list, pressure_bar=None,
             misfire_state: tuple | None = None, model_film_C: NDArray | None = None,
             measured=None, predicted: dict | None = None, advised: dict | None = None) -> NDArray:
        """The next cycles, in order: their (checks, cycles) debounced levels.

        ``checks``: the ``Check`` list of these cycles (arrays over cycles); ``pressure_bar``
        (cycles, cylinders, N), or None for no barred-range prediction; ``misfire_state`` and
        ``model_film_C``: these cycles' condition state, as for ``replay_alarms``; ``measured``:
        these cycles' ``monitoring.measured.MeasuredCycles`` (after ``measure``; None: no encoder).
        ``predicted``: ``predictions(schedule(time_s), pressure_bar, model_film_C)`` of these
        cycles computed beforehand (the caller scheduled them); None: computed here. ``advised``
        instead: ``BarredPrediction.chunk`` of these cycles (ranges with the envelope's advice and
        the approach warning, computed beforehand, possibly in another process).
        """
        if self.measured is not None:
            self.measured.chunk(measured)
        names = [c.name for c in checks]
        # each cycle's (value, warn, error) per check as Python floats (what ``update`` makes of them)
        rows = np.stack([np.stack([c.value, c.warn, c.error], axis=-1) for c in checks], axis=1).tolist()
        st, settings = self.state, self.settings
        cycle_levels: list[list[int]] = []
        if misfire_state is not None:
            # the cycles where a cylinder misfires or is flagged: elsewhere ``misfire_alarm`` is
            # (None, None), so it is called only where it has something to say
            flagged = (np.asarray(misfire_state[0]) > 0).any(axis=1) | np.asarray(misfire_state[1], dtype=bool).any(axis=1)
            flagged = flagged.tolist()
        if advised is not None:
            predicted = {}
        elif pressure_bar is None:
            predicted, advised = {}, {}
        elif predicted is None:
            predicted = self.predictions(self.schedule(time_s), pressure_bar, model_film_C)
        if advised is None:
            advised = {}
        for i, (t, n) in enumerate(zip(np.asarray(time_s, dtype=float).tolist(),
                                       np.asarray(speed_rpm, dtype=float).tolist())):
            self.trend.add(t, n)
            st.update(names, rows[i])
            states = st.states
            cycle_levels.append([int(states[name].level) for name in names])
            if misfire_state is not None:
                if flagged[i]:
                    mis, imb = misfire_alarm(misfire_state[0][i], misfire_state[1][i], misfire_state[2][i])
                else:
                    mis = imb = None
                st.set_condition('misfire', mis)
                st.set_condition('imbalance', imb)
            if i in predicted:
                predictor, barred = predicted[i]
                approach = approach_warning(barred, float(n), self.trend.rate_rpm_per_s(),
                                            settings.lookahead_s, settings.approach_margin_rpm)
                barred, st.approach = advise(predictor, pressure_bar[i], barred, float(n), approach,
                                             settings.prediction_step_rpm, previous=st.barred)
                st.barred = self._barred = barred
            elif i in advised:
                st.barred, st.approach = advised[i]
                self._barred = st.barred
            if self.measured is not None:
                self.measured.cycle(i)
            alarm = st.alarm(float(n))
            key = alarm.key + (tuple((r.low_rpm, r.high_rpm) for r in self._barred),)
            if key != self._last_key:
                self.changes.append((self.cycles + i, alarm, self._barred))
                self._last_key = key
        self.cycles += len(time_s)
        levels = np.array(cycle_levels, dtype=int).T.reshape(len(names), len(cycle_levels))
        if self.keep_levels:
            self._levels.append(levels)
        return levels

    def timeline(self) -> AlarmTimeline:
        levels = np.concatenate(self._levels, axis=1) if self._levels else np.zeros((len(self.state.states), 0), dtype=int)
        return AlarmTimeline(levels, list(self.changes))


def predict_due(solver: Solver, grid: NDArray, due: list[int], pressure_bar, model_film_C: NDArray | None = None
                ) -> dict[int, tuple[Solver, list[SpeedRange]]]:
    """The barred ranges predicted at the ``due`` cycles of a chunk, one batched solve per
    prediction model (the film temperature the cycle was solved with): cycle -> (model, ranges).
    ``pressure_bar[i]`` and ``model_film_C[i]`` are read for the due cycles only."""
    predicted: dict[int, tuple[Solver, list[SpeedRange]]] = {}
    by_model: dict[int, tuple[Solver, list[int]]] = {}
    for i in due:
        film = math.nan if model_film_C is None else float(model_film_C[i])
        predictor = solver if math.isnan(film) else prediction_solver(solver, film)
        by_model.setdefault(id(predictor), (predictor, []))[1].append(i)
    for predictor, idx in by_model.values():
        for start in range(0, len(idx), PREDICTIONS_PER_SOLVE):
            part = idx[start:start + PREDICTIONS_PER_SOLVE]
            pressures = np.stack([pressure_bar[i] for i in part])
            for i, ranges in zip(part, predict_barred_ranges_many(predictor, pressures, grid)):
                predicted[i] = (predictor, ranges)
    return predicted


class BarredPrediction:
    """The monitor's barred-range prediction with the envelope's advice, chunk by chunk: what
    ``AlarmReplay.feed`` does at a predicting cycle, apart from the alarm state, so that it can
    run ahead in another thread or process (``tva analyze``).

    It depends on the cycles' time and speed (the speed trend of the approach warning, its own
    ``SpeedTrend`` fed the same cycles), the due cycles' pressure and film temperature, and the
    previous prediction's ranges (their advice is kept): not on the alarm state. Fed every chunk
    in order, it gives the ranges and approach warning ``feed`` would compute (tested)."""

    def __init__(self, solver: Solver, settings: MonitorSettings = MonitorSettings()):
        from tva_ros.monitoring.speed_trend import SpeedTrend
        self.solver = solver
        self.settings = settings
        self.grid = prediction_grid(solver.config, settings.prediction_step_rpm)
        self.trend = SpeedTrend()
        self.barred: list[SpeedRange] = []

    def chunk(self, time_s: NDArray, speed_rpm: NDArray, due: list[int], pressure_bar,
              model_film_C: NDArray | None = None) -> dict[int, tuple[list[SpeedRange], SpeedRange | None]]:
        """The next chunk's cycles (all of them, in order; ``due``: those that predict, from
        ``AlarmReplay.schedule``; ``pressure_bar`` / ``model_film_C`` indexable by chunk cycle,
        read at the due cycles only): due cycle -> (barred ranges with advice, approach or None)."""
        predicted = predict_due(self.solver, self.grid, due, pressure_bar, model_film_C)
        st = self.settings
        out: dict[int, tuple[list[SpeedRange], SpeedRange | None]] = {}
        for i, (t, n) in enumerate(zip(np.asarray(time_s, dtype=float).tolist(),
                                       np.asarray(speed_rpm, dtype=float).tolist())):
            self.trend.add(t, n)
            if i in predicted:
                predictor, barred = predicted[i]
                approach = approach_warning(barred, n, self.trend.rate_rpm_per_s(), st.lookahead_s,
                                            st.approach_margin_rpm)
                self.barred, approach = advise(predictor, pressure_bar[i], barred, n, approach,
                                               st.prediction_step_rpm, previous=self.barred)
                out[i] = (self.barred, approach)
        return out


def replay_alarms(solver: Solver, time_s: NDArray, speed_rpm: NDArray, checks: list, pressure_bar=None,
                  settings: MonitorSettings = MonitorSettings(), misfire_state: tuple | None = None,
                  model_film_C: NDArray | None = None) -> AlarmTimeline:
    """Run the monitor's alarm logic over solved cycles in engine time, as the node does live.

    ``checks``: the ``Check`` list of the solved cycles (arrays over cycles). ``pressure_bar``
    (cycles, cylinders, N) enables the barred-range prediction, once every
    ``prediction_period_s`` of engine time from that cycle's pressure (as the node does from the
    latest pressure); the speed rate is the same ``SpeedTrend`` fit. ``misfire_state``: (rate per
    1000, imbalanced, imbalance loss), each (cycles, cylinders), from the condition pipeline: the
    misfire and imbalance alarms. ``model_film_C`` (cycles,): the film temperature each cycle was
    solved with (NaN: the configured one), which the prediction then uses too.
    """
    replay = AlarmReplay(solver, settings)
    replay.feed(time_s, speed_rpm, checks, pressure_bar, misfire_state, model_film_C)
    return replay.timeline()
