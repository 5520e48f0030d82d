"""Engine operating schedules, a cycle clock and cycle-by-cycle pressure perturbations (no ROS).

Profiles are pure functions of engine time t (s) since the start of the schedule:

* :class:`Steady` holds a speed and load for ``duration_s`` (``math.inf`` = for ever);
* :class:`Ramp` runs up or down from ``start_rpm`` to ``end_rpm`` at ``rate_rpm_per_s`` (duration
  ``|end - start| / rate``) at a constant load;
* :class:`Schedule` chains segments; :meth:`Schedule.speed_load_at` gives (speed r/min, load).
  After the end it holds the final point.

:func:`load_schedule` reads a YAML file: either a list of segments or a mapping with a
``segments`` list (and optional ``name`` / ``description``)::

    segments:
      - steady: {speed_rpm: 1000.0, duration_s: 10.0, load: 1.0}
      - ramp:   {from_rpm: 1000.0, to_rpm: 2550.0, rate_rpm_per_s: 50.0, load: 1.0}

``load`` is optional (default 1.0), range 0 .. 1.2 (fraction of the full-load torque). Every
error is a :class:`ScheduleError` naming the file, the segment index (0-based) and the key.

:class:`CycleClock` steps through the schedule one engine cycle at a time: a four-stroke cycle
(720 deg) at n r/min lasts 120 / n s. The speed is evaluated at the start of each cycle (a
ramp of 50 r/min/s changes the speed by about 3 r/min within one cycle at 1000 r/min).

Perturbations (pure numpy, seeded ``numpy.random.Generator``), all acting on the pressure
above the crankcase pressure p0, ``p = p0 + s (p_model - p0)``:

* :func:`cylinder_variation`: fixed per-cylinder scale factors (cylinder-to-cylinder spread),
  mean exactly 1 and every factor within +- spread;
* :func:`cycle_variation`: per cycle and cylinder, gaussian, standard deviation in percent;
* :func:`measurement_noise`: gaussian noise in bar added to every sample;
* :func:`misfire_mask` / :func:`motored_traces_bar`: a misfiring cylinder's trace is replaced by
  its motored curve. Choice made here, for both pressure models: the synthetic cycle's closed
  part with zero heat release (isentropic compression and expansion of the charge) and the same
  gas exchange, with the intake (boost) pressure of the current operating point, because the
  turbocharger is still driven by the firing cylinders. (``SyntheticPressure`` at load 0 would
  still burn fuel to overcome the gear-train torque, so it is not a motored curve.)

:class:`CyclePressure` assembles the (n_cyl, N) pressures of one cycle. Base traces come from a
:class:`TraceCache`: exact traces for steady points and a precomputed speed table (vectorised
``traces_bar``, linear interpolation between rows, 1 r/min step by default) for ramps, so no
pressure model is evaluated in the per-cycle path.
"""
from __future__ import annotations

import math
from bisect import bisect_right
from collections import OrderedDict
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Iterator, NamedTuple, Sequence

import numpy as np
from numpy.typing import NDArray

from tva_ros.core.config import Engine

LOAD_MAX = 1.2


class ScheduleError(ValueError):
    """A schedule or a segment is invalid (the message names file, segment and key)."""


# --------------------------------------------------------------------------- segments

def _check_load(load: float, where: str) -> float:
    load = float(load)
    if not (0.0 <= load <= LOAD_MAX):
        raise ScheduleError(f'{where}load: must be within 0 .. {LOAD_MAX}, got {load}')
    return load


def _check_speed(speed: float, key: str, where: str) -> float:
    speed = float(speed)
    if not math.isfinite(speed) or speed <= 0.0:
        raise ScheduleError(f'{where}{key}: must be a positive speed (r/min), got {speed}')
    return speed


@dataclass(frozen=True)
class Steady:
    """Constant speed (r/min) and load for ``duration_s`` seconds of engine time."""
    speed_rpm: float
    duration_s: float
    load: float = 1.0

    def __post_init__(self) -> None:
        _check_speed(self.speed_rpm, 'speed_rpm', 'steady: ')
        if not (self.duration_s > 0.0):
            raise ScheduleError(f'steady: duration_s: must be positive, got {self.duration_s}')
        _check_load(self.load, 'steady: ')

    def speed_load_at(self, tau: float) -> tuple[float, float]:
        return self.speed_rpm, self.load

    @property
    def end_rpm(self) -> float:
        return self.speed_rpm

    def speeds(self) -> tuple[float, float]:
        return self.speed_rpm, self.speed_rpm


@dataclass(frozen=True)
class Ramp:
    """Linear speed change (run-up or run-down) at ``rate_rpm_per_s`` and constant load."""
    start_rpm: float
    end_rpm: float
    rate_rpm_per_s: float
    load: float = 1.0

    def __post_init__(self) -> None:
        _check_speed(self.start_rpm, 'from_rpm', 'ramp: ')
        _check_speed(self.end_rpm, 'to_rpm', 'ramp: ')
        if not (math.isfinite(self.rate_rpm_per_s) and self.rate_rpm_per_s > 0.0):
            raise ScheduleError(f'ramp: rate_rpm_per_s: must be positive, got {self.rate_rpm_per_s}')
        if self.start_rpm == self.end_rpm:
            raise ScheduleError(f'ramp: to_rpm: equals from_rpm ({self.start_rpm}); use a steady segment')
        _check_load(self.load, 'ramp: ')

    @property
    def duration_s(self) -> float:
        return abs(self.end_rpm - self.start_rpm) / self.rate_rpm_per_s

    def speed_load_at(self, tau: float) -> tuple[float, float]:
        frac = min(max(tau / self.duration_s, 0.0), 1.0)
        return self.start_rpm + frac * (self.end_rpm - self.start_rpm), self.load

    def speeds(self) -> tuple[float, float]:
        return min(self.start_rpm, self.end_rpm), max(self.start_rpm, self.end_rpm)


Segment = Steady | Ramp


class Schedule:
    """Segments run one after the other; engine time t = 0 at the start of the first."""

    def __init__(self, segments: Sequence[Segment], name: str = ''):
        if not segments:
            raise ScheduleError('schedule has no segments')
        self.segments: tuple[Segment, ...] = tuple(segments)
        self.name = name
        starts = [0.0]
        for seg in self.segments[:-1]:
            starts.append(starts[-1] + seg.duration_s)
        self.starts: tuple[float, ...] = tuple(starts)
        self.duration_s: float = starts[-1] + self.segments[-1].duration_s

    def segment_index(self, t: float) -> int:
        return max(0, min(bisect_right(self.starts, t) - 1, len(self.segments) - 1))

    def speed_load_at(self, t: float) -> tuple[float, float]:
        """(speed r/min, load) at engine time t; before 0 the first point, after the end the last."""
        i = self.segment_index(t)
        return self.segments[i].speed_load_at(t - self.starts[i])

    def speed_range(self) -> tuple[float, float]:
        lo = min(s.speeds()[0] for s in self.segments)
        hi = max(s.speeds()[1] for s in self.segments)
        return lo, hi

    def loads(self) -> tuple[float, ...]:
        return tuple(sorted({s.load for s in self.segments}))

    def __repr__(self) -> str:
        return f'Schedule({list(self.segments)!r}, duration_s={self.duration_s:g})'


# --------------------------------------------------------------------------- YAML

_KEYS = {'steady': ('speed_rpm', 'duration_s'), 'ramp': ('from_rpm', 'to_rpm', 'rate_rpm_per_s')}


def parse_schedule(data: Any, source: str = '<schedule>') -> Schedule:
    """A :class:`Schedule` from parsed YAML data (errors name ``source``, segment and key)."""
    name = ''
    if isinstance(data, dict):
        unknown = set(data) - {'segments', 'name', 'description'}
        if unknown:
            raise ScheduleError(f'{source}: unknown top-level key(s) {sorted(unknown)}: '
                                'expected segments (and optional name, description)')
        name = str(data.get('name') or '')
        if 'segments' not in data:
            raise ScheduleError(f'{source}: segments: missing')
        data = data['segments']
    if not isinstance(data, list):
        raise ScheduleError(f'{source}: expected a list of segments, got {type(data).__name__}')
    if not data:
        raise ScheduleError(f'{source}: schedule has no segments')
    segments: list[Segment] = []
    for i, item in enumerate(data):
        where = f'{source}: segments[{i}]'
        if not isinstance(item, dict) or len(item) != 1:
            raise ScheduleError(f'{where}: expected a mapping with one key, steady or ramp, got {item!r}')
        kind, body = next(iter(item.items()))
        if kind not in _KEYS:
            raise ScheduleError(f'{where}: unknown segment kind {kind!r}: expected steady or ramp')
        if not isinstance(body, dict):
            raise ScheduleError(f'{where}: {kind}: expected a mapping of keys, got {body!r}')
        allowed = _KEYS[kind] + ('load',)
        extra = sorted(set(body) - set(allowed))
        if extra:
            raise ScheduleError(f'{where}: {kind}.{extra[0]}: unknown key (expected {", ".join(allowed)})')
        values: dict[str, float] = {}
        for key in allowed:
            if key not in body or body[key] is None:
                if key == 'load':
                    values[key] = 1.0
                    continue
                raise ScheduleError(f'{where}: {kind}.{key}: missing')
            v = body[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
                raise ScheduleError(f'{where}: {kind}.{key}: expected a finite number, got {v!r}')
            values[key] = float(v)
        try:
            if kind == 'steady':
                seg: Segment = Steady(values['speed_rpm'], values['duration_s'], values['load'])
            else:
                seg = Ramp(values['from_rpm'], values['to_rpm'], values['rate_rpm_per_s'], values['load'])
        except ScheduleError as exc:
            # "steady: duration_s: ..." -> "<file>: segments[i]: steady.duration_s: ..."
            text = str(exc)
            head, _, rest = text.partition(': ')
            raise ScheduleError(f'{where}: {head}.{rest}') from None
        segments.append(seg)
    return Schedule(segments, name=name)


def load_schedule(path: str | Path) -> Schedule:
    """Read and validate a schedule YAML file (``yaml.safe_load``)."""
    from tva_ros.core.config import read_yaml
    path = Path(path)
    return parse_schedule(read_yaml(path, ScheduleError), source=str(path))


def resolve_schedule_path(name: str | Path) -> Path:
    """``name`` as given if it exists, else ``config/<name>`` of the source checkout or the
    installed share directory (``schedule_runup.yaml`` finds the shipped run-up)."""
    path = Path(name)
    if path.exists():
        return path
    candidates = [Path(__file__).resolve().parents[1] / 'config' / path.name]
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.append(Path(get_package_share_directory('tva_ros')) / 'config' / path.name)
    except Exception:   # no ament index after a pip install: fall through
        pass
    for cand in candidates:
        if cand.exists():
            return cand
    return path          # load_schedule reports "file not found" with the name given


# --------------------------------------------------------------------------- cycle clock

def cycle_period_s(speed_rpm: float) -> float:
    """Duration of one four-stroke cycle (720 deg) at ``speed_rpm``: 120 / n seconds."""
    return 120.0 / speed_rpm


class Cycle(NamedTuple):
    t_start_s: float
    speed_rpm: float
    load: float

    @property
    def period_s(self) -> float:
        return cycle_period_s(self.speed_rpm)

    @property
    def t_end_s(self) -> float:
        return self.t_start_s + self.period_s


class CycleClock:
    """Steps engine cycles through a schedule; engine time keeps increasing when looping.

    ``next_cycle()`` returns (t_start_s, speed_rpm, load) of the next cycle, the speed taken at
    the cycle start, and advances engine time by 120 / speed. Without ``loop`` it raises
    ``StopIteration`` once engine time reaches the end of the schedule; with ``loop`` the
    schedule restarts (its time is engine time modulo its duration).
    """

    def __init__(self, schedule: Schedule, loop: bool = False, t0: float = 0.0):
        self.schedule = schedule
        self.loop = loop
        self.t = float(t0)           # engine time of the next cycle start
        self._offset = float(t0)     # engine time at which the schedule started
        self.cycles = 0

    def set_schedule(self, schedule: Schedule) -> None:
        """Switch to another schedule, starting it at the current engine time."""
        self.schedule = schedule
        self._offset = self.t

    def schedule_time(self, t: float | None = None) -> float:
        tau = (self.t if t is None else t) - self._offset
        d = self.schedule.duration_s
        if self.loop and math.isfinite(d) and tau >= d:
            tau = math.fmod(tau, d)
        return tau

    @property
    def finished(self) -> bool:
        return not self.loop and self.t - self._offset >= self.schedule.duration_s - 1e-12

    def next_cycle(self) -> Cycle:
        if self.finished:
            raise StopIteration
        speed, load = self.schedule.speed_load_at(self.schedule_time())
        cycle = Cycle(self.t, speed, load)
        self.t += cycle_period_s(speed)
        self.cycles += 1
        return cycle

    __next__ = next_cycle

    def __iter__(self) -> Iterator[Cycle]:
        return self


# --------------------------------------------------------------------------- perturbations

def cylinder_variation(n_cylinders: int, spread_pct: float, rng: np.random.Generator) -> NDArray:
    """Fixed per-cylinder scale factors: mean exactly 1, each within 1 +- spread_pct / 100.

    Drawn uniformly, the mean removed, then shrunk if needed to stay within the spread.
    """
    if spread_pct < 0:
        raise ValueError(f'spread_pct must not be negative, got {spread_pct}')
    spread = spread_pct / 100.0
    if spread == 0.0 or n_cylinders < 2:
        return np.ones(n_cylinders)
    dev = rng.uniform(-spread, spread, n_cylinders)
    dev -= dev.mean()
    peak = np.abs(dev).max()
    if peak > spread:
        dev *= spread / peak
    return 1.0 + dev


def cycle_variation(n_cylinders: int, std_pct: float, rng: np.random.Generator) -> NDArray:
    """Per-cycle scale factors, one per cylinder: gaussian around 1, std ``std_pct`` % (>= 0)."""
    if std_pct <= 0.0:
        return np.ones(n_cylinders)
    return np.maximum(1.0 + (std_pct / 100.0) * rng.standard_normal(n_cylinders), 0.0)


def measurement_noise(shape: tuple[int, ...], sigma_bar: float, rng: np.random.Generator) -> NDArray:
    """Gaussian measurement noise (bar), standard deviation ``sigma_bar``."""
    if sigma_bar <= 0.0:
        return np.zeros(shape)
    return sigma_bar * rng.standard_normal(shape)


def misfire_mask(n_cylinders: int, cylinder: int, probability: float, rng: np.random.Generator) -> NDArray:
    """Boolean (n_cyl,) mask of misfiring cylinders this cycle: ``cylinder`` (1-based, 0 = none)
    misfires with ``probability`` (>= 1: always, no random draw)."""
    mask = np.zeros(n_cylinders, dtype=bool)
    if cylinder <= 0 or probability <= 0.0:
        return mask
    if cylinder > n_cylinders:
        raise ValueError(f'misfire cylinder {cylinder} does not exist (engine has {n_cylinders})')
    mask[cylinder - 1] = True if probability >= 1.0 else bool(rng.random() < probability)
    return mask


def scale_above(trace_bar: NDArray, scale: NDArray, p0_bar: float) -> NDArray:
    """Rows p0 + scale_i (trace - p0): (N,) trace and (n_cyl,) scales -> (n_cyl, N)."""
    return p0_bar + (np.asarray(trace_bar)[None, :] - p0_bar) * np.asarray(scale)[:, None]


def motored_model(engine: Engine):
    """A pressure model whose ``traces_bar`` is the motored curve (no heat release) at the boost
    of the given operating point (see the module docstring)."""
    from tva_ros.core.pressure import SyntheticCycle, SyntheticPressure
    # A target IMEP far below the motored IMEP makes SyntheticPressure clip the heat to zero.
    return SyntheticPressure(engine, replace(SyntheticCycle(), friction_mep_bar=-1.0e4))


def motored_traces_bar(engine: Engine, speed_rpm, load=1.0, n_samples: int = 720) -> NDArray:
    """Motored (compression-only) trace(s), bar abs, on the topic grid."""
    return motored_model(engine).traces_bar(speed_rpm, load, n_samples)


@dataclass(frozen=True)
class Perturbation:
    """Settings of the perturbations applied to every cycle (all off by default)."""
    cylinder_variation_pct: float = 0.0   # fixed spread between cylinders (+-)
    cycle_variation_pct: float = 0.0      # cycle-to-cycle std
    noise_bar: float = 0.0                # measurement noise std
    misfire_cylinder: int = 0             # 1-based; 0 = none
    misfire_probability: float = 1.0      # per cycle; 1 = always


# --------------------------------------------------------------------------- trace cache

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
            raise ValueError(f'misfire_cylinder {p.misfire_cylinder}: the engine has cylinders '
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
