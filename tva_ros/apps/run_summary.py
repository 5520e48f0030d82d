"""What ``tva analyze`` keeps of a run while it streams: aggregates of a size independent of its length.

A bag is analysed batch by batch; the tables are written as the batches come (``CycleTables``)
and everything the summary, the plots and the fleet row need is accumulated here, so that no
per-cycle array of the run is kept (issue 13: memory flat in the length of the bag):

- ``SpeedBinEnvelope``: per fixed fine speed bin (``FINE_BIN_RPM``) the maximum of every load
  (limits: minimum, speed and mean torques: mean), merged at the end into at most ``MAX_BINS``
  equal-width bins over the run's speed range: the curves the plots draw (``apps.envelope``'s
  reduction, so every worst value of the summary is a point of a plotted curve);
- ``WorstLoads``: per check the cycle of its worst utilisation (``apps.sweep.worst_loads``'s rows);
- ``TimelineRuns``: the alarm timeline as runs of unchanged levels and a min/max-decimated
  speed line (every extreme kept);
- ``RunSummary``: the above plus cycles, duration, speed range, the first debounced ERROR,
  the damper temperatures' first / last / maximum and the largest damper power near a speed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from tva_ros.core.errors import ParameterError
from tva_ros.core.limits import Check, Level
from tva_ros.core.pipeline import Results, SectionLoad, _map_arrays

FINE_BIN_RPM = 1.0      # accumulation bins: a worst value is drawn within this of its cycle's speed
MAX_BINS = 400          # bins drawn (as ``apps.envelope.MAX_BINS``)
MAX_LINE_POINTS = 2000  # points of the timeline's speed line (min and max per bucket)

# how each per-cycle array is reduced per bin (``core.pipeline._arrays`` order is not relied on)
_PEAK, _LOW, _MEAN = 'peak', 'low', 'mean'


def _fields(r: Results, extra: dict[str, NDArray]) -> list[tuple[str, str, NDArray]]:
    """(name, reduction, per-cycle array (S, ...)) of every quantity an envelope keeps."""
    out = [('speed', _MEAN, r.speed_rpm), ('theta', _PEAK, np.abs(r.theta)), ('cyl_mean', _MEAN, r.cylinder_mean_Nm),
           ('overall', _PEAK, r.overall_deg)]
    for k, v in r.sections.items():
        out += [(f'sec.{k}.phasors', _PEAK, np.abs(v.phasors_Nm)), (f'sec.{k}.mean', _MEAN, v.mean_Nm),
                (f'sec.{k}.peak', _PEAK, v.peak_Nm), (f'sec.{k}.vib', _PEAK, v.vibratory_peak_Nm)]
    size = r.speed_rpm.shape
    for group, red, d in (('power', _PEAK, r.damper_power_W), ('perm', _LOW, r.permissible_power_W),
                          ('shear', _PEAK, r.shear_stress_Pa), ('deform', _PEAK, r.deformation_pct)):
        out += [(f'{group}.{k}', red, np.broadcast_to(v, size)) for k, v in d.items()]
    for i, c in enumerate(r.checks):
        out += [(f'check.{i}.value', _PEAK, c.value), (f'check.{i}.warn', _LOW, np.broadcast_to(c.warn, size)),
                (f'check.{i}.error', _LOW, np.broadcast_to(c.error, size))]
    out += [(f'extra.{k}', _PEAK, v) for k, v in extra.items()]
    return out


_INIT = {_PEAK: -np.inf, _LOW: np.inf, _MEAN: 0.0}


class SpeedBinEnvelope:
    """Per-speed-bin maxima of a run's results, accumulated batch by batch (``add``).

    ``envelope()`` gives what ``apps.envelope.speed_envelope`` gives for the whole run, with the
    cycles grouped first by fine bins (``fine_rpm``) and these into at most ``max_bins`` bins of
    equal width over the run's speeds (by each fine bin's mean speed): a worst value is a point
    of its curve at its bin's mean speed, within one bin width plus ``fine_rpm`` of its cycle's.
    Memory: the fine bins touched (at most the speed range / ``fine_rpm``), not the cycles.
    """

    def __init__(self, fine_rpm: float = FINE_BIN_RPM):
        if not fine_rpm > 0:
            raise ParameterError(f'fine_rpm must be positive, got {fine_rpm}')
        self.fine_rpm = float(fine_rpm)
        self.rows: dict[int, int] = {}                # fine bin index -> row of the arrays
        self.count = np.zeros(0)
        self.acc: dict[str, NDArray] = {}
        self.kinds: dict[str, str] = {}
        self.template: Results | None = None          # names, config, check units (first batch)
        self.extra_names: list[str] = []
        self.lo, self.hi = math.inf, -math.inf

    def _grow(self, rows: int, fields: list[tuple[str, str, NDArray]]) -> None:
        cap = self.count.size
        if rows <= cap and self.acc:
            return
        new = max(rows, 2 * cap, 64)
        self.count = np.concatenate([self.count, np.zeros(new - cap)])
        for name, kind, x in fields:
            old = self.acc.get(name)
            shape = (new - cap,) + np.shape(x)[1:]
            fill = np.full(shape, _INIT[kind])
            self.acc[name] = fill if old is None else np.concatenate([old, fill])
            self.kinds[name] = kind

    def add(self, r: Results, extra: dict[str, NDArray] | None = None) -> None:
        """The next solved cycles (any order), with more per-cycle arrays (S, ...) kept by their maximum."""
        extra = dict(extra or {})
        speed = np.asarray(r.speed_rpm, dtype=float)
        if speed.size == 0:
            return
        if self.template is None:
            self.template = _map_arrays(r.cycles(slice(0, 1)), np.array)     # copies: no view keeps the batch
            self.extra_names = list(extra)
        fields = _fields(r, extra)
        idx = np.floor(speed / self.fine_rpm).astype(np.int64)
        uniq, inverse = np.unique(idx, return_inverse=True)
        for b in uniq.tolist():
            if b not in self.rows:
                self.rows[b] = len(self.rows)
        self._grow(len(self.rows), fields)
        rows = np.array([self.rows[b] for b in uniq.tolist()])
        order = np.argsort(inverse, kind='stable')
        starts = np.flatnonzero(np.concatenate([[True], np.diff(inverse[order]) != 0]))
        np.add.at(self.count, rows, np.bincount(inverse, minlength=uniq.size))
        for name, kind, x in fields:
            xs = np.asarray(x, dtype=float)[order]
            acc = self.acc[name]
            if kind == _PEAK:
                acc[rows] = np.maximum(acc[rows], np.maximum.reduceat(xs, starts, axis=0))
            elif kind == _LOW:
                acc[rows] = np.minimum(acc[rows], np.minimum.reduceat(xs, starts, axis=0))
            else:
                acc[rows] += np.add.reduceat(xs, starts, axis=0)
        self.lo, self.hi = min(self.lo, float(speed.min())), max(self.hi, float(speed.max()))

    def envelope(self, max_bins: int = MAX_BINS) -> tuple[Results, dict[str, NDArray]]:
        """(Results per bin, ascending speed, phases dropped; extra arrays per bin), as ``speed_envelope``."""
        if self.template is None:
            raise ParameterError('no cycles accumulated: no envelope')
        if max_bins < 1:
            raise ParameterError(f'max_bins must be at least 1, got {max_bins}')
        n = len(self.rows)
        count = self.count[:n]
        fine_speed = self.acc['speed'][:n] / count
        if self.hi > self.lo:
            coarse = np.minimum(((fine_speed - self.lo) / (self.hi - self.lo) * max_bins).astype(int), max_bins - 1)
        else:
            coarse = np.zeros(n, dtype=int)
        order = np.argsort(coarse, kind='stable')
        starts = np.flatnonzero(np.concatenate([[True], np.diff(coarse[order]) != 0]))
        counts = np.add.reduceat(count[order], starts)
        out: dict[str, NDArray] = {}
        for name, acc in self.acc.items():
            xs = acc[:n][order]
            kind = self.kinds[name]
            if kind == _PEAK:
                out[name] = np.maximum.reduceat(xs, starts, axis=0)
            elif kind == _LOW:
                out[name] = np.minimum.reduceat(xs, starts, axis=0)
            else:
                out[name] = np.add.reduceat(xs, starts, axis=0) / counts.reshape((-1,) + (1,) * (xs.ndim - 1))
        t = self.template
        sections = {k: SectionLoad(out[f'sec.{k}.phasors'].astype(complex), out[f'sec.{k}.mean'],
                                   out[f'sec.{k}.peak'], out[f'sec.{k}.vib']) for k in t.sections}
        checks = [Check(c.name, c.unit, out[f'check.{i}.value'], out[f'check.{i}.warn'], out[f'check.{i}.error'])
                  for i, c in enumerate(t.checks)]
        env = Results(t.config, out['speed'], out['theta'].astype(complex), out['cyl_mean'], sections,
                      {k: out[f'power.{k}'] for k in t.damper_power_W},
                      {k: out[f'perm.{k}'] for k in t.permissible_power_W},
                      {k: out[f'shear.{k}'] for k in t.shear_stress_Pa},
                      {k: out[f'deform.{k}'] for k in t.deformation_pct}, out['overall'], checks)
        return env, {k: out[f'extra.{k}'] for k in self.extra_names}


class WorstLoads:
    """Per check, the cycle of its largest utilisation so far (the first such cycle on ties)."""

    def __init__(self) -> None:
        self.rows: list[dict] = []
        self._util: list[float] = []

    def add(self, r: Results) -> None:
        for k, c in enumerate(r.checks):
            util = np.asarray(c.value / c.error, dtype=float)
            i = int(np.argmax(util))
            if k == len(self.rows):
                self.rows.append({})
                self._util.append(-math.inf)
            if util[i] > self._util[k] or not self.rows[k]:
                value, warn, error = (float(np.broadcast_to(a, util.shape)[i]) for a in (c.value, c.warn, c.error))
                level = Level.ERROR if value >= error else Level.WARN if value >= warn else Level.OK
                self.rows[k] = {'name': c.name, 'value': value, 'unit': c.unit, 'speed_rpm': float(r.speed_rpm[i]),
                                'warn': warn, 'limit': error, 'utilisation': float(util[i]), 'level': level.name}
                self._util[k] = float(util[i])

    def table(self) -> list[dict]:
        """``apps.sweep.worst_loads``' rows over every cycle added."""
        return [dict(row) for row in self.rows]


class TimelineRuns:
    """The alarm timeline of a run as runs of unchanged levels and a decimated speed line.

    ``add`` takes each batch's times, speeds and (rows, S) levels. The cells are the runs, with
    edges halfway between cycle times (as ``plots.plot_alarm_timeline`` draws the whole arrays:
    the same cells); the speed line keeps the minimum and the maximum of buckets of cycles (the
    bucket doubles when there are more than ``max_points`` points), so every extreme stays on it.
    """

    def __init__(self, max_points: int | None = None):
        self.max_points = max(int(MAX_LINE_POINTS if max_points is None else max_points), 4)
        self.edges: list[float | None] = []      # left edge of each run (None: the first cycle's)
        self.run_levels: list[NDArray] = []      # (rows,) levels of each run
        self.head: list[float] = []              # the first two cycle times
        self.tail: list[float] = []              # the last two
        self.bucket = 1
        self._line: list[tuple[float, float]] = []   # (t, speed) points so far
        self._open: list[tuple[float, float]] = []   # cycles of the bucket being filled

    def add(self, time_s: NDArray, speed_rpm: NDArray, levels: NDArray) -> None:
        t = np.asarray(time_s, dtype=float)
        if t.size == 0:
            return
        lev = np.asarray(levels)
        prev_t = self.tail[-1] if self.tail else None
        prev_col = self.run_levels[-1] if self.run_levels else None
        change = np.any(lev[:, 1:] != lev[:, :-1], axis=0)
        first = np.concatenate([[prev_col is None or bool(np.any(lev[:, 0] != prev_col))], change])
        for i in np.flatnonzero(first).tolist():
            before = float(t[i - 1]) if i > 0 else prev_t
            self.edges.append(None if before is None else 0.5 * (float(t[i]) + before))
            self.run_levels.append(lev[:, i].copy())
        self.head = (self.head + t[:2].tolist())[:2]
        self.tail = (self.tail + t[-2:].tolist())[-2:]
        for ti, vi in zip(t.tolist(), np.asarray(speed_rpm, dtype=float).tolist()):
            self._open.append((ti, vi))
            if len(self._open) >= self.bucket:
                self._close_bucket()

    def _close_bucket(self) -> None:
        self._line.extend(_minmax(self._open))
        self._open = []
        if len(self._line) > self.max_points:       # buckets twice as long: min and max of each pair
            self._line = [p for k in range(0, len(self._line), 4) for p in _minmax(self._line[k:k + 4])]
            self.bucket *= 2

    def line(self) -> tuple[NDArray, NDArray]:
        """(times, speeds) of the speed line: every extreme of the run kept."""
        pts = self._line + _minmax(self._open)
        return np.array([p[0] for p in pts]), np.array([p[1] for p in pts])

    def cells(self) -> tuple[NDArray, NDArray]:
        """(edges (runs + 1,) in s, levels (rows, runs)): the cells ``plots.plot_alarm_timeline`` draws."""
        if not self.head:
            raise ParameterError('no cycles in the timeline')
        first, last = self.head[0], self.tail[-1]
        if len(self.head) == 1:
            start, end = first - 0.5, first + 0.5
        else:
            start = first - (0.5 * (self.head[1] + first) - first)
            end = last + (last - 0.5 * (last + self.tail[0]))
        edges = [start if e is None else e for e in self.edges] + [end]
        return np.array(edges), np.stack(self.run_levels, axis=1)


def _minmax(seg: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The points of the lowest and the highest speed of a segment, in time order."""
    if len(seg) <= 2:
        return list(seg)
    i = min(range(len(seg)), key=lambda k: seg[k][1])
    j = max(range(len(seg)), key=lambda k: seg[k][1])
    return [seg[k] for k in sorted({i, j})]


@dataclass
class FirstError:
    """The first cycle at a debounced ERROR: its index, time, speed and the checks at ERROR."""
    cycle: int
    time_s: float
    speed_rpm: float
    checks: list[str]


@dataclass
class RunSummary:
    """Everything ``tva analyze`` reports of a run, accumulated batch by batch (``add``).

    ``near_speed_rpm`` / ``near_window``: the largest damper power of the cycles within
    +-window x that speed is kept too (the fleet's damper power at the critical speed).
    """
    check_names: list[str] = field(default_factory=list)
    strip_names: list[str] = field(default_factory=list)    # the timeline's rows after the checks (measured alarms)
    cycles: int = 0
    duration_s: float = 0.0
    speed_min_rpm: float = math.inf
    speed_max_rpm: float = -math.inf
    worst: WorstLoads = field(default_factory=WorstLoads)
    envelope: SpeedBinEnvelope = field(default_factory=SpeedBinEnvelope)
    timeline: TimelineRuns = field(default_factory=TimelineRuns)
    first_error: FirstError | None = None
    film_C: dict[str, list[float]] = field(default_factory=dict)     # element -> [first, last, max]
    near_speed_rpm: float | None = None
    near_window: float = 0.015
    near_power_W: dict[str, float] = field(default_factory=dict)

    def add(self, time_s: NDArray, r: Results, levels: NDArray, alarm_levels: NDArray,
            extra: dict[str, NDArray] | None = None, film_C: dict[str, NDArray] | None = None,
            strips: tuple[list[str], NDArray] | None = None) -> None:
        """The next cycles in order: times (S,) s from the run's start, results (checks included),
        (checks, S) debounced levels, (S,) alarm levels, per-cycle extras for the envelope, the
        damper temperatures (element -> (S,) C); ``strips``: (names, (rows, S) levels) of the
        timeline's rows after the checks (the measured channel's alarms: not checks, no verdict)."""
        t = np.asarray(time_s, dtype=float)
        if t.size == 0:
            return
        if not self.check_names:
            self.check_names = [c.name for c in r.checks]
        speed = np.asarray(r.speed_rpm, dtype=float)
        self.speed_min_rpm = min(self.speed_min_rpm, float(speed.min()))
        self.speed_max_rpm = max(self.speed_max_rpm, float(speed.max()))
        self.duration_s = float(t[-1])
        self.worst.add(r)
        self.envelope.add(r, extra)
        lev = np.asarray(levels)
        rows = [np.asarray(alarm_levels)[None, :], lev]
        if strips is not None:
            self.strip_names = list(strips[0])
            rows.append(np.asarray(strips[1]))
        self.timeline.add(t, speed, np.vstack(rows))
        if self.first_error is None:
            hit = np.flatnonzero(lev.max(axis=0) == int(Level.ERROR)) if lev.size else np.zeros(0, dtype=int)
            if hit.size:
                i = int(hit[0])
                self.first_error = FirstError(self.cycles + i, float(t[i]), float(speed[i]),
                                              [c.name for c, v in zip(r.checks, lev[:, i]) if v == int(Level.ERROR)])
        for name, film in (film_C or {}).items():
            film = np.asarray(film, dtype=float)
            if film.size:
                top = float(film.max())
                s = self.film_C.setdefault(name, [float(film[0]), float(film[-1]), top])
                s[1], s[2] = float(film[-1]), max(s[2], top)
        if self.near_speed_rpm is not None:
            near = np.abs(speed - self.near_speed_rpm) <= self.near_window * self.near_speed_rpm
            for name, p in r.damper_power_W.items():
                top = float(np.max(np.asarray(p)[near])) if near.any() else -math.inf
                self.near_power_W[name] = max(self.near_power_W.get(name, -math.inf), top)
        self.cycles += int(t.size)

    def near_power(self) -> dict[str, float]:
        """Damper element -> the largest power near ``near_speed_rpm`` (NaN: no cycle there)."""
        return {k: (v if v > -math.inf else math.nan) for k, v in self.near_power_W.items()}
