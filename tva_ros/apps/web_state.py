"""What the web dashboard shows: the latest message of each topic as JSON, and the run's history.

The dashboard is a subscriber like any other: its subscription callbacks only keep the newest
serialized message of each topic (:meth:`LiveState.on_raw`, any thread, a dictionary store).
Decoding happens at the browser's rate, in :meth:`LiveState.tick` (the web server's thread):
the newest message of every topic that changed is deserialized once and turned into JSON-able
values, one history row is appended (a *cycle*: ``/tva/summary`` is published last in every
solver cycle, so the topics received before it belong to the same cycle), and the order
amplitudes at the measurement station are written into a speed map (the paper's Fig. 20: order
amplitude against speed, binned on a fixed speed grid, the newest cycle per bin).

Each browser gets, per frame, only what changed since its previous frame (:class:`Cursor`), so
a slow browser skips frames but loses no history. Nothing here imports rclpy: the ROS glue
passes a ``deserialize(type_name, data)`` function (``rclpy.serialization`` in
:mod:`tva_ros.apps.web_dashboard`).

Panels are keyed by topic: the page's panel registry names the topics it listens to, and a
topic of :data:`WEB_TOPICS` with a standard message type is decoded by :data:`DECODERS`
without further code, so a panel for a new topic needs the topic added here and a panel in
``tva_ros/data/web/dashboard.js``.
"""
from __future__ import annotations

import math
import re
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import numpy as np

from tva_ros.core.errors import TvaError
from tva_ros.ros import topics as T

SIM_TIME_LIMIT_S = 1e8          # stamps below are sim (engine) time, above wall-clock epoch time
STALE_AFTER_S = 2.0             # no /tva/summary for this long (wall s): the page shows STALE
SPEED_STEP_RPM = 5.0            # speed map bin width (the default step of ``tva sweep``)
MAX_FILL_RPM = 200.0            # speed map: bins skipped between two shown cycles are interpolated up to this
HISTORY_ROWS = 36_000           # 20 min at 30 rows/s; the oldest half is dropped beyond
MAIN_ORDERS = (3.0, 4.5, 6.0, 7.5, 9.0)     # the in-line six's resonating orders (Fig. 20, the layout)

#: Topics the page listens to (its panel registry is keyed by these names).
WEB_TOPICS = (T.SUMMARY, T.AMPLITUDE, T.DAMPER, T.CHECKS, T.MODES, T.CRITICAL, T.DIAGNOSTICS, T.ALARM,
              T.MEASURED_AMPLITUDE, T.ORDER_RESIDUAL, T.CALIBRATION)     # the measured channel (issue 11)
#: Published before /tva/summary in every solver cycle: bound to the summary that follows them.
CYCLE_TOPICS = (T.AMPLITUDE, T.DAMPER, T.CHECKS)

_BARRED = re.compile(r'^\s*(\d+(?:\.\d+)?)-(\d+(?:\.\d+)?) r/min: (.*)$')
_ORDER_CHECK = re.compile(r'^order_amplitude\[(.+)\]$')


class WebStateError(TvaError, ValueError):
    """A message the dashboard cannot show (its layout does not match what it claims)."""


# ----------------------------------------------------------------------------- decoding

def finite_or_none(values: Iterable[float]) -> list[float | None]:
    """JSON has no NaN or infinity: those become null (the page draws a gap)."""
    return [v if math.isfinite(v) else None for v in map(float, values)]


def stamp_s(header_stamp) -> float:
    return header_stamp.sec + header_stamp.nanosec * 1e-9


def level_int(level) -> int:
    """DiagnosticStatus.level (a byte in rclpy) as an int 0..3."""
    return int.from_bytes(level, 'little') if isinstance(level, (bytes, bytearray)) else int(level)


def decode_float64(msg) -> dict:
    return {'value': finite_or_none([msg.data])[0]}


def decode_multiarray(msg) -> dict:
    """A labelled Float64MultiArray: axes ``[{label, names}]``, shape, row-major data."""
    axes, shape = [], []
    for dim in msg.layout.dim:
        label, _, names = dim.label.partition(':')
        axes.append({'label': label, 'names': names.split(',') if names else []})
        shape.append(int(dim.size))
    data = np.asarray(msg.data, dtype=np.float64)[msg.layout.data_offset:]
    if data.size != int(np.prod(shape)):
        raise WebStateError(f'array data has {data.size} values, its layout says {" x ".join(map(str, shape))}')
    return {'axes': axes, 'shape': shape, 'data': finite_or_none(data)}


def decode_joint_state(msg) -> dict:
    """JointState as used by /tva/summary: name[i] -> position[i], and the header stamp."""
    if len(msg.name) != len(msg.position):
        raise WebStateError(f'{len(msg.name)} names but {len(msg.position)} positions')
    return {'stamp_s': stamp_s(msg.header.stamp),
            'values': dict(zip(msg.name, finite_or_none(msg.position)))}


def barred_ranges(values: dict[str, str]) -> list[dict]:
    """The ``barred_range[i]`` values of /tva/alarm (``SpeedRange.describe()`` text) as numbers."""
    out = []
    for key in sorted((k for k in values if k.startswith('barred_range[')),
                      key=lambda k: int(k[len('barred_range['):-1]) if k[len('barred_range['):-1].isdigit() else 0):
        m = _BARRED.match(values[key])
        if m:
            out.append({'low_rpm': float(m.group(1)), 'high_rpm': float(m.group(2)), 'description': m.group(3)})
    return out


def decode_status(msg) -> dict:
    values = {kv.key: kv.value for kv in msg.values}
    out = {'name': msg.name, 'hardware_id': msg.hardware_id, 'level': level_int(msg.level),
           'message': msg.message, 'values': values}
    ranges = barred_ranges(values)
    if ranges or 'barred_ranges' in values:
        out['barred_ranges'] = ranges
    return out


def decode_diagnostic_array(msg) -> dict:
    return {'stamp_s': stamp_s(msg.header.stamp), 'status': [decode_status(s) for s in msg.status]}


DECODERS: dict[str, Callable[[Any], dict]] = {
    'std_msgs/msg/Float64': decode_float64,
    'std_msgs/msg/Float64MultiArray': decode_multiarray,
    'sensor_msgs/msg/JointState': decode_joint_state,
    'diagnostic_msgs/msg/DiagnosticStatus': decode_status,
    'diagnostic_msgs/msg/DiagnosticArray': decode_diagnostic_array,
}


# ----------------------------------------------------------------------------- state

@dataclass
class Cursor:
    """What one browser has been sent: per topic the sequence number, history rows, speed map."""
    topic_seq: dict[str, int] = field(default_factory=dict)
    history_row: int = 0
    speedmap_seq: int = 0
    hello: bool = False


@dataclass
class _Raw:
    data: bytes
    pub_ns: int            # publisher's source timestamp (wall clock, ns)
    recv_wall: float       # time.time() when received here
    seq: int


class SpeedMap:
    """Order amplitudes at the measurement station on a fixed speed grid (newest cycle per bin).

    Cycles are shown at the frame rate, so a fast run-up skips bins between two shown cycles:
    those (at most ``max_fill_rpm`` apart) are filled by linear interpolation between them, as
    a line drawn from point to point would; :meth:`break_line` (a pause of the graph) stops that.
    """

    def __init__(self, speed_min_rpm: float, speed_max_rpm: float, step_rpm: float = SPEED_STEP_RPM,
                 max_fill_rpm: float = MAX_FILL_RPM):
        if not (math.isfinite(speed_min_rpm) and math.isfinite(speed_max_rpm) and speed_max_rpm > speed_min_rpm):
            raise WebStateError(f'speed range {speed_min_rpm}..{speed_max_rpm} r/min is not a range')
        if not step_rpm > 0:
            raise WebStateError(f'speed map step {step_rpm} r/min must be positive')
        self.step_rpm = float(step_rpm)
        self.speeds_rpm = np.arange(speed_min_rpm, speed_max_rpm + 0.5 * step_rpm, step_rpm)
        self.orders: list[float] = []
        self.amplitude_deg: np.ndarray | None = None      # (bins, orders)
        self.bin_seq = np.zeros(self.speeds_rpm.size, dtype=np.int64)
        self.seq = 0
        self.max_fill_bins = int(max_fill_rpm // step_rpm)
        self._last: tuple[int, np.ndarray] | None = None

    def break_line(self) -> None:
        """The next cycle starts a new line (no interpolation from the previous one)."""
        self._last = None

    def bin_of(self, speed_rpm: float) -> int | None:
        i = int(round((speed_rpm - self.speeds_rpm[0]) / self.step_rpm))
        return i if 0 <= i < self.speeds_rpm.size else None

    def update(self, speed_rpm: float, orders: list[float], amplitude_deg: np.ndarray) -> None:
        """One cycle: the amplitudes of ``orders`` at ``speed_rpm`` replace that bin's."""
        if not math.isfinite(speed_rpm):
            return
        i = self.bin_of(speed_rpm)
        if i is None:
            return
        amplitude_deg = np.asarray(amplitude_deg, dtype=np.float64)
        if self.amplitude_deg is None or orders != self.orders:
            self.orders = list(orders)
            self.amplitude_deg = np.full((self.speeds_rpm.size, len(orders)), np.nan)
            self.bin_seq[:] = 0
            self._last = None
        self.seq += 1
        if self._last is not None and 1 < abs(i - self._last[0]) <= self.max_fill_bins:
            j, previous = self._last
            d = i - j
            between = j + np.sign(d) * np.arange(1, abs(d))
            w = (np.arange(1, abs(d)) / abs(d))[:, None]
            self.amplitude_deg[between] = previous + w * (amplitude_deg - previous)
            self.bin_seq[between] = self.seq
        self.amplitude_deg[i] = amplitude_deg
        self.bin_seq[i] = self.seq
        self._last = (i, amplitude_deg)

    def since(self, seq: int) -> dict:
        """Bins changed after ``seq`` (all bins with data for seq 0)."""
        if self.amplitude_deg is None:
            return {'orders': [], 'bins': [], 'amplitude_deg': []}
        bins = np.flatnonzero(self.bin_seq > seq)
        return {'orders': self.orders, 'bins': bins.tolist(),
                'amplitude_deg': [finite_or_none(self.amplitude_deg[i]) for i in bins]}


class History:
    """Columns over run time, one row per cycle shown (decimated to the frame rate)."""

    def __init__(self, capacity: int = HISTORY_ROWS):
        self.capacity = capacity
        self.columns: dict[str, list[float | None]] = {'t_s': []}
        self.first_row = 0          # absolute index of columns[...][0]
        self.rows = 0               # rows appended since the start (absolute end index)

    def append(self, t_s: float, values: dict[str, float | None]) -> None:
        n = self.rows - self.first_row
        for name in values:
            if name not in self.columns:
                self.columns[name] = [None] * n
        for name, col in self.columns.items():
            col.append(t_s if name == 't_s' else values.get(name))
        self.rows += 1
        if n + 1 > self.capacity:
            drop = (n + 1) // 2
            for col in self.columns.values():
                del col[:drop]
            self.first_row += drop

    def since(self, row: int) -> dict:
        """Rows from absolute index ``row`` on (from the oldest kept row if that is gone)."""
        start = max(row, self.first_row)
        i = start - self.first_row
        return {'from_row': start, 'to_row': self.rows,
                'columns': {name: col[i:] for name, col in self.columns.items()}}


class LiveState:
    """The newest message of each web topic, decoded on demand, and the history of the run.

    ``on_raw`` may be called from any thread; everything else from one thread (the server's).
    """

    def __init__(self, deserialize: Callable[[str, bytes], Any], *, speed_range_rpm: tuple[float, float],
                 measurement_station: str = 'pulley', topics: Iterable[T.Topic] = WEB_TOPICS,
                 stale_after_s: float = STALE_AFTER_S, history_rows: int = HISTORY_ROWS,
                 speed_step_rpm: float = SPEED_STEP_RPM, clock: Callable[[], float] = time.time):
        self.topics = {t.name: t for t in topics}
        missing = [t.type for t in self.topics.values() if t.type not in DECODERS]
        if missing:
            raise WebStateError(f'no decoder for message type(s) {", ".join(sorted(set(missing)))}')
        self._deserialize = deserialize
        self._clock = clock
        self.stale_after_s = float(stale_after_s)
        self.speed_range_rpm = (float(speed_range_rpm[0]), float(speed_range_rpm[1]))
        self.default_station = measurement_station
        self._lock = threading.Lock()
        self._raw: dict[str, _Raw] = {}
        self._cycle: dict[str, _Raw] | None = None     # the newest summary and its cycle's messages
        self._seq = 0
        self._on_new_cycle: Callable[[], None] | None = None
        # owned by the server thread
        self.decoded: dict[str, dict] = {}               # topic -> {'seq', 'recv_wall', 'pub_wall', 'msg'}
        self.errors: dict[str, str] = {}
        self.history = History(history_rows)
        self.speedmap = SpeedMap(*self.speed_range_rpm, speed_step_rpm)
        self.cycles_received = 0
        self.cycles_shown = 0
        self._cycle_seq_shown = 0
        self._first_wall_stamp: float | None = None
        self._t_offset = 0.0
        self._last_t: float | None = None
        self._gap_pending = False
        self._diagnostics: dict[str, dict] = {}          # status name -> status (merged /diagnostics)

    # ------------------------------------------------------------------ any thread
    def set_wakeup(self, callback: Callable[[], None] | None) -> None:
        """``callback()`` runs (in the subscriber's thread) whenever a new cycle arrives."""
        self._on_new_cycle = callback

    def on_raw(self, topic: str, data: bytes, pub_ns: int = 0) -> None:
        """A serialized message of ``topic`` arrived (cheap: a store; decoded later, if shown)."""
        if topic not in self.topics:
            return
        wake = None
        with self._lock:
            self._seq += 1
            raw = _Raw(bytes(data), int(pub_ns), self._clock(), self._seq)
            self._raw[topic] = raw
            if topic == T.SUMMARY.name:
                self.cycles_received += 1
                self._cycle = {name: self._raw[name] for name in [t.name for t in CYCLE_TOPICS] + [topic]
                               if name in self._raw}
                wake = self._on_new_cycle
        if wake is not None:
            wake()

    # ------------------------------------------------------------------ server thread
    def new_cycle_waiting(self) -> bool:
        """A cycle arrived that :meth:`tick` has not shown yet."""
        cycle = self._cycle
        return cycle is not None and cycle[T.SUMMARY.name].seq != self._cycle_seq_shown

    def last_summary_age_s(self) -> float | None:
        raw = self._raw.get(T.SUMMARY.name)
        return None if raw is None else self._clock() - raw.recv_wall

    def stale(self) -> bool:
        age = self.last_summary_age_s()
        return age is None or age > self.stale_after_s

    def _decode(self, name: str, raw: _Raw) -> dict | None:
        entry = self.decoded.get(name)
        if entry is not None and entry['seq'] == raw.seq:
            return entry
        try:
            msg = DECODERS[self.topics[name].type](self._deserialize(self.topics[name].type, raw.data))
        except Exception as exc:          # a malformed message must not stop the page
            self.errors[name] = f'{type(exc).__name__}: {exc}'
            return None
        self.errors.pop(name, None)
        if name == T.DIAGNOSTICS.name:    # statuses of several publishers: merged by name
            for st in msg['status']:
                st['recv_wall'] = raw.recv_wall
                self._diagnostics[st['name']] = st
            msg = {'stamp_s': msg['stamp_s'], 'status': [self._diagnostics[k] for k in sorted(self._diagnostics)]}
        entry = {'seq': raw.seq, 'recv_wall': raw.recv_wall, 'pub_wall': raw.pub_ns * 1e-9, 'msg': msg}
        self.decoded[name] = entry
        return entry

    def measurement_station(self) -> str:
        """From the solver's check ``order_amplitude[<station>]``, else the configuration's."""
        checks = self.decoded.get(T.CHECKS.name)
        if checks:
            for name in checks['msg']['axes'][0]['names']:
                m = _ORDER_CHECK.match(name)
                if m:
                    return m.group(1)
        return self.default_station

    def run_time_s(self, stamp: float) -> float:
        """Engine time of a summary stamp, made monotonic across restarts (the history's x)."""
        if stamp >= SIM_TIME_LIMIT_S:
            if self._first_wall_stamp is None:
                self._first_wall_stamp = stamp
            stamp -= self._first_wall_stamp
        t = stamp + self._t_offset
        if self._last_t is not None and t < self._last_t:     # a new run from t = 0: continue the axis
            self._t_offset += self._last_t - t
            t = self._last_t
        self._last_t = t
        return t

    def engine_time_s(self, stamp: float) -> float:
        if stamp >= SIM_TIME_LIMIT_S:
            return stamp - (self._first_wall_stamp if self._first_wall_stamp is not None else stamp)
        return stamp

    def tick(self) -> bool:
        """Decode what changed; add the newest cycle to history and speed map. True if a new cycle."""
        with self._lock:
            raws = dict(self._raw)
            cycle = self._cycle
        if self.stale():
            self._gap_pending = self.history.rows > 0
        for name, raw in raws.items():
            self._decode(name, raw)
        if cycle is None or cycle[T.SUMMARY.name].seq == self._cycle_seq_shown:
            return False
        self._cycle_seq_shown = cycle[T.SUMMARY.name].seq
        summary = self._decode_cycle(T.SUMMARY.name, cycle)
        if summary is None:
            return False
        self.cycles_shown += 1
        values = dict(summary['values'])
        t = self.run_time_s(summary['stamp_s'])
        if self._gap_pending:                  # the graph stopped in between: no line across the gap
            self.history.append(t, {k: None for k in self.history.columns if k != 't_s'})
            self.speedmap.break_line()
            self._gap_pending = False
        damper = self._decode_cycle(T.DAMPER.name, cycle)
        if damper is not None and len(damper['axes']) == 2 and damper['shape'][0]:
            quantities = damper['axes'][1]['names']
            n_q = len(quantities)
            for i, element in enumerate(damper['axes'][0]['names']):
                for q in ('power_W', 'permissible_W'):
                    if q in quantities:
                        values[f'{q}[{element}]'] = damper['data'][i * n_q + quantities.index(q)]
        self.history.append(t, values)
        amplitude = self._decode_cycle(T.AMPLITUDE.name, cycle)
        if amplitude is not None and len(amplitude['axes']) == 2:
            stations = amplitude['axes'][1]['names']
            station = self.measurement_station()
            if station in stations:
                orders = [float(k) for k in amplitude['axes'][0]['names']]
                grid = np.array([np.nan if v is None else v for v in amplitude['data']]).reshape(amplitude['shape'])
                self.speedmap.update(values.get('speed_rpm') or math.nan, orders, grid[:, stations.index(station)])
        return True

    def _decode_cycle(self, name: str, cycle: dict[str, _Raw]) -> dict | None:
        raw = cycle.get(name)
        if raw is None:
            return None
        entry = self.decoded.get(name)
        if entry is not None and entry['seq'] == raw.seq:
            return entry['msg']
        try:                               # an older message of the cycle than the newest: decode it alone
            return DECODERS[self.topics[name].type](self._deserialize(self.topics[name].type, raw.data))
        except Exception as exc:
            self.errors[name] = f'{type(exc).__name__}: {exc}'
            return None

    # ------------------------------------------------------------------ frames
    def meta(self) -> dict:
        return {'topics': [{'name': t.name, 'type': t.type, 'units': t.units} for t in self.topics.values()],
                'speed_range_rpm': list(self.speed_range_rpm),
                'speed_grid_rpm': self.speedmap.speeds_rpm.tolist(),
                'main_orders': list(MAIN_ORDERS),
                'stale_after_s': self.stale_after_s}

    def status(self) -> dict:
        age = self.last_summary_age_s()
        return {'stale': self.stale(), 'summary_age_s': age, 'cycles_received': self.cycles_received,
                'cycles_shown': self.cycles_shown, 'measurement_station': self.measurement_station(),
                'errors': dict(self.errors)}

    def frame(self, cursor: Cursor) -> dict:
        """Everything that changed since ``cursor`` (all of it for a new cursor); advances it."""
        out: dict[str, Any] = {'type': 'frame', 'server_wall': self._clock(), 'status': self.status()}
        if not cursor.hello:
            out['type'] = 'hello'
            out['meta'] = self.meta()
            cursor.hello = True
        topics = {}
        for name, entry in self.decoded.items():
            if cursor.topic_seq.get(name) != entry['seq']:
                topics[name] = entry
                cursor.topic_seq[name] = entry['seq']
        out['topics'] = topics
        if cursor.history_row < self.history.rows:
            out['history'] = self.history.since(cursor.history_row)
            cursor.history_row = self.history.rows
        if cursor.speedmap_seq < self.speedmap.seq:
            out['speedmap'] = self.speedmap.since(cursor.speedmap_seq)
            cursor.speedmap_seq = self.speedmap.seq
        summary = self.decoded.get(T.SUMMARY.name)
        if summary is not None:
            out['engine_time_s'] = self.engine_time_s(summary['msg']['stamp_s'])
        return out

    def snapshot(self) -> dict:
        """The newest value of every quantity the page names with ``data-tva`` (GET /api/state)."""
        out: dict[str, Any] = {'status': self.status()}
        summary = self.decoded.get(T.SUMMARY.name)
        if summary is not None:
            out.update(summary['msg']['values'])
            out['engine_time_s'] = self.engine_time_s(summary['msg']['stamp_s'])
        alarm = self.decoded.get(T.ALARM.name)
        if alarm is not None:
            out['alarm_level'] = alarm['msg']['level']
            out['alarm_message'] = alarm['msg']['message']
            out['barred_ranges'] = alarm['msg'].get('barred_ranges', [])
        out['topics'] = {name: entry['msg'] for name, entry in self.decoded.items()}
        return out
