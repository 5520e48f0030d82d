"""Engine operating schedules (no ROS): pure functions of engine time t (s) since the start.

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
The cycle clock that steps through a schedule is :mod:`tva_ros.sim.clock`.
"""
from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from tva_ros.core.errors import TvaError
from tva_ros.core.shipped import shipped_path

LOAD_MAX = 1.2


class ScheduleError(TvaError, ValueError):
    """A schedule or a segment is invalid (the message names file, segment and key)."""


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
    """``name`` as given if it exists, else the shipped schedule of that file name
    (``schedule_runup.yaml`` finds the shipped run-up)."""
    path = Path(name)
    if path.exists():
        return path
    shipped = shipped_path('config', path.name)
    return shipped if shipped.is_file() else path     # load_schedule reports "file not found" with the name given
