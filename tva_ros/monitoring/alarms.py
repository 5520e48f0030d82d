"""Alarm logic of the monitor (no ROS): debounced limit states and the predictive speed check.

- ``LimitState`` turns a value per cycle into a level that does not flap: it rises only after
  ``debounce`` consecutive cycles at or above a threshold and falls only after ``debounce``
  consecutive cycles below the threshold lowered by the hysteresis fraction.
- ``predict_barred_ranges`` sweeps the model with the current pressure held fixed (the current
  load) over the speed range and returns the speed ranges in which a check would reach ERROR
  (barred) or WARN, each with its worst predicted load.
- ``approach_warning`` warns while the engine moves towards a barred range, before it enters.
- ``AlarmState``: the levels of all checks and the approach warning -> the one current
  ``Alarm`` (level, kind, subject, text), as the monitor node publishes it, ``tva analyze``
  writes it and the console prints it: consumers read ``kind`` and ``subject``, never the prose.
"""
from __future__ import annotations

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


#: Alarm kinds: what an alarm is about (``Alarm.kind``).
KINDS = ('ok', 'warn', 'approach', 'overload', 'stale', 'model_mismatch', 'damper_health')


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
    utilisation); ERROR beats an approach warning, which beats a WARN check.
    """
    debounce: int = 3
    hysteresis: float = 0.05
    states: dict[str, LimitState] = field(default_factory=dict)
    latest: dict[str, tuple[float, float, float]] = field(default_factory=dict)   # value, warn, error
    approach: SpeedRange | None = None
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
            _, subject, text = self.damper_health
            return Alarm(Level.WARN, 'damper_health', subject, text)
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
        if level == Level.ERROR:
            v, _, e = self.latest[worst]
            return Alarm(level, 'overload', worst, f'overload: {worst} {self._beyond(worst, v, e, "limit")} {at}')
        if self.approach is not None:
            return Alarm(Level.WARN, 'approach', range_subject(self.approach),
                         f'approaching barred speed range {self.approach.describe()}')
        if level == Level.WARN:
            v, w, _ = self.latest[worst]
            return Alarm(level, 'warn', worst, f'{worst} {self._beyond(worst, v, w, "warning level")} {at}')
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


def replay_alarms(solver: Solver, time_s: NDArray, speed_rpm: NDArray, checks: list, pressure_bar=None,
                  settings: MonitorSettings = MonitorSettings()) -> AlarmTimeline:
    """Run the monitor's alarm logic over solved cycles in engine time, as the node does live.

    ``checks``: the ``Check`` list of the solved cycles (arrays over cycles). ``pressure_bar``
    (cycles, cylinders, N) enables the barred-range prediction, once every
    ``prediction_period_s`` of engine time from that cycle's pressure (as the node does from the
    latest pressure); the speed rate is the same ``SpeedTrend`` fit.
    """
    from tva_ros.monitoring.speed_trend import SpeedTrend
    names = [c.name for c in checks]
    values = np.stack([np.stack([c.value, c.warn, c.error], axis=-1) for c in checks], axis=1)  # (S, checks, 3)
    e = solver.config.engine
    grid = np.arange(e.speed_min_rpm, e.speed_max_rpm + 1e-9, settings.prediction_step_rpm)
    state = AlarmState(settings.debounce_cycles, settings.hysteresis)
    trend = SpeedTrend()
    levels = np.zeros((len(names), len(time_s)), dtype=int)
    changes: list[tuple[int, Alarm, list[SpeedRange]]] = []
    barred: list[SpeedRange] = []
    next_prediction = -np.inf
    last_key = None
    for i, (t, n) in enumerate(zip(time_s, speed_rpm)):
        trend.add(float(t), float(n))
        state.update(names, values[i])
        levels[:, i] = [state.states[name].level for name in names]
        if pressure_bar is not None and t >= next_prediction:
            barred = predict_barred_ranges(solver, pressure_bar[i], grid)
            state.approach = approach_warning(barred, float(n), trend.rate_rpm_per_s(), settings.lookahead_s,
                                              settings.approach_margin_rpm)
            next_prediction = t + settings.prediction_period_s
        alarm = state.alarm(float(n))
        key = alarm.key + (tuple((r.low_rpm, r.high_rpm) for r in barred),)
        if key != last_key:
            changes.append((i, alarm, barred))
            last_key = key
    return AlarmTimeline(levels, changes)
