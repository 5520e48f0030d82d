"""The measured channel cycle by cycle: encoder cycles -> orders at their stations -> beside the model.

One rule for the live solver node and ``tva analyze`` (pure numerics, no ROS): which encoder
sits on which station (``EncoderSpec``, ``parse_encoders``), the speed rate each cycle is
analysed with (``SpeedRateTracker``'s backward difference with the last good cycle, across a
short gap of lost or rejected cycles), the wheel's tooth-pitch calibration (``pitch``, a
``measurement.wheel`` file per encoder topic), the plausibility limits of ``measurement.encoder.analyse``, and the
comparison with the model (``measurement.comparison.compare``). Live, ``MeasuredChannel.process``
takes one solved cycle; offline, ``MeasuredChannel.process_batch`` takes a whole run in one
batched analysis per encoder and gives the same numbers (test_measured_live).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from tva_ros.core.config import EngineConfig
from tva_ros.core.errors import TvaError
from tva_ros.core.excitation import N_ORDERS, ORDERS
from tva_ros.core.pipeline import Results
from tva_ros.measurement.encoder import (
    DEFAULT_MAX_RESIDUAL_DEG,
    DEFAULT_MAX_VIBRATION_DEG,
    EncoderCycle,
    EncoderError,
    PitchCompensation,
    SpeedRateTracker,
    analyse,
    cycle_orders_deg,
    rates_across_gaps,
)

_RAD_TO_DEG = 180.0 / math.pi

DEFAULT_TOPIC = '/engine/crank_encoder'
#: the encoder's mean speed may differ this much from the cycle's speed message (else: another cycle)
DEFAULT_SPEED_TOLERANCE_RPM = 10.0
#: model mismatch band: |measured - model| > abs + rel x model amplitude (defaults: the paper's
#: own model-against-measurement agreement is of this order, Figs 20/21; an assumption)
DEFAULT_MISMATCH_ABS_DEG = 0.03
DEFAULT_MISMATCH_REL = 0.3


class ChannelError(TvaError, ValueError):
    """An encoder specification that cannot be used; the message names the problem."""


@dataclass(frozen=True)
class EncoderSpec:
    """One encoder: the topic its cycles arrive on and the station it measures."""
    topic: str
    station: str


def parse_encoders(text: str, config: EngineConfig) -> tuple[EncoderSpec, ...]:
    """``'topic[=station],...'`` -> specs; a topic without a station measures the configuration's
    ``measurement_station``; '' means no encoder. E.g. ``/engine/crank_encoder,/engine/flywheel_encoder=flywheel``.
    """
    specs: list[EncoderSpec] = []
    for item in (s.strip() for s in str(text).split(',')):
        if not item:
            continue
        topic, _, station = item.partition('=')
        topic, station = topic.strip(), (station.strip() or config.measurement_station)
        if not topic.startswith('/') or ' ' in topic:
            raise ChannelError(f'encoder {item!r}: the topic must be an absolute ROS name (e.g. {DEFAULT_TOPIC})')
        if station not in config.station_names:
            raise ChannelError(f'encoder {topic}: unknown station {station!r} (stations: '
                               f'{", ".join(config.station_names)})')
        if any(s.topic == topic for s in specs):
            raise ChannelError(f'encoder topic {topic} listed twice')
        specs.append(EncoderSpec(topic, station))
    return tuple(specs)


def default_encoders(config: EngineConfig) -> tuple[EncoderSpec, ...]:
    """``/engine/crank_encoder`` at the configuration's measurement station (the pulley when shipped)."""
    return (EncoderSpec(DEFAULT_TOPIC, config.measurement_station),)


@dataclass(frozen=True)
class MismatchBand:
    """Model and measurement disagree where |measured - model amplitude| > abs_deg + rel x model."""
    abs_deg: float = DEFAULT_MISMATCH_ABS_DEG
    rel: float = DEFAULT_MISMATCH_REL

    def __post_init__(self) -> None:
        if not (self.abs_deg > 0 and math.isfinite(self.abs_deg) and 0 <= self.rel < math.inf):
            raise ChannelError(f'mismatch band needs abs_deg > 0 and rel >= 0, got {self.abs_deg}, {self.rel}')

    def ratio(self, amplitude_deg: NDArray, model_amplitude_deg: NDArray) -> NDArray:
        """|measured - model| / band: above 1 outside the band (same shape; NaN where not measured)."""
        return self.ratio_of_residual(amplitude_deg - model_amplitude_deg, model_amplitude_deg)

    def ratio_of_residual(self, amplitude_residual_deg: NDArray, model_amplitude_deg: NDArray) -> NDArray:
        """|measured - model| / band from the amplitude residual (as ``/tva/order_residual`` carries it)."""
        return np.abs(amplitude_residual_deg) / (self.abs_deg + self.rel * model_amplitude_deg)


@dataclass(frozen=True)
class Measured:
    """Solved cycles (B) measured at the encoders' stations (S): NaN where a cycle had no valid encoder."""
    specs: tuple[EncoderSpec, ...]
    present: NDArray                 # (B, S) bool
    edges: NDArray                   # (B, S) distinct edges per cycle (0 where absent)
    amplitude_deg: NDArray           # (B, S, 24)
    phase_deg: NDArray
    model_amplitude_deg: NDArray     # (B, S, 24) the model's at the same stations (always filled)
    model_phase_deg: NDArray
    residual_phasor_deg: NDArray     # (B, S, 24) |measured - model| as phasors

    orders = ORDERS

    @property
    def stations(self) -> list[str]:
        return [s.station for s in self.specs]

    @property
    def residual_amplitude_deg(self) -> NDArray:
        return self.amplitude_deg - self.model_amplitude_deg

    def cycle(self, i: int) -> 'Measured':
        """Cycle ``i`` alone (B = 1), as ``process`` gives it live."""
        return self.rows(i, i + 1)

    def rows(self, a: int, b: int) -> 'Measured':
        """Cycles a .. b-1."""
        sl = slice(a, b)
        return Measured(self.specs, self.present[sl], self.edges[sl], self.amplitude_deg[sl], self.phase_deg[sl],
                        self.model_amplitude_deg[sl], self.model_phase_deg[sl], self.residual_phasor_deg[sl])

    def mismatch(self, band: MismatchBand) -> tuple[NDArray, NDArray]:
        """Per cycle the worst band ratio (B,) (NaN if nothing measured) and its (station, order) index (B, 2)."""
        r = band.ratio(self.amplitude_deg, self.model_amplitude_deg).reshape(len(self.present), -1)
        filled = np.where(np.isnan(r), -np.inf, r)
        k = np.argmax(filled, axis=1) if r.shape[1] else np.zeros(len(r), dtype=int)
        worst = filled[np.arange(len(r)), k] if r.shape[1] else np.full(len(r), -np.inf)
        worst = np.where(np.isfinite(worst), worst, np.nan)
        return worst, np.stack(np.divmod(k, N_ORDERS), axis=1)


def concat_measured(parts: Sequence[Measured]) -> Measured:
    """Consecutive parts of one run (the same encoders) as one ``Measured``."""
    if not parts:
        raise ChannelError('no measured cycles to concatenate')
    names = ('present', 'edges', 'amplitude_deg', 'phase_deg', 'model_amplitude_deg', 'model_phase_deg',
             'residual_phasor_deg')
    return Measured(parts[0].specs, *(np.concatenate([getattr(p, n) for p in parts]) for n in names))


def _empty(specs: Sequence[EncoderSpec], n: int) -> dict[str, NDArray]:
    s = len(specs)
    nan = np.full((n, s, N_ORDERS), np.nan)
    return dict(present=np.zeros((n, s), dtype=bool), edges=np.zeros((n, s), dtype=int),
                amplitude_deg=nan.copy(), phase_deg=nan.copy(), residual_phasor_deg=nan.copy())


class MeasuredChannel:
    """The encoders of one configuration: per solved cycle, their orders beside the model's.

    A cycle's encoder is rejected (``EncoderError``, reported by ``process``) when its edges do
    not follow the nominal angles (``measurement.encoder.analyse``'s plausibility limits), or
    do not fit the encoder's wheel calibration. The speed rate of a cycle is the backward
    difference with the last good one, across up to ``MAX_RATE_GAP_CYCLES`` cycles without a
    usable encoder (absent, rejected, a pressure rejected in between: ``gap``); 0 after a
    longer gap. ``pitch``: topic -> ``PitchCompensation`` (or ``measurement.wheel.WheelCalibration``)
    of that encoder's wheel, applied to its nominal angles.
    """

    def __init__(self, config: EngineConfig, specs: Sequence[EncoderSpec] | None = None, *,
                 max_vibration_deg: float = DEFAULT_MAX_VIBRATION_DEG,
                 max_residual_deg: float = DEFAULT_MAX_RESIDUAL_DEG,
                 speed_tolerance_rpm: float = DEFAULT_SPEED_TOLERANCE_RPM,
                 pitch: Mapping[str, object] | None = None):
        self.config = config
        self.specs = tuple(default_encoders(config) if specs is None else specs)
        self.index = {s.topic: i for i, s in enumerate(self.specs)}
        self.station_index = np.array([config.index(s.station) for s in self.specs], dtype=int)
        self.max_vibration_deg = max_vibration_deg
        self.max_residual_deg = max_residual_deg
        self.speed_tolerance_rpm = speed_tolerance_rpm
        self.trackers = {s.topic: SpeedRateTracker() for s in self.specs}
        # ``process``'s loop: (topic, its index, its station's column in the model, its tracker)
        self._live_rows = [(s.topic, i, int(self.station_index[i]), self.trackers[s.topic])
                           for i, s in enumerate(self.specs)]
        self.wheel_files: dict[str, object] = dict(pitch or {})
        unknown = [t for t in self.wheel_files if t not in self.index]
        if unknown:
            raise ChannelError(f'wheel calibration for {", ".join(unknown)}, which is not an encoder topic here '
                               f'({", ".join(self.index) or "no encoder"})')
        self.pitch: dict[str, PitchCompensation] = {t: getattr(w, 'pitch', w) for t, w in self.wheel_files.items()}
        self._pitch_cache: dict[str, tuple[NDArray, NDArray, str]] = {}

    @property
    def topics(self) -> list[str]:
        return [s.topic for s in self.specs]

    # ------------------------------------------------------------------ live: one cycle
    def process(self, encoders: Mapping[str, EncoderCycle], results: Results, gap: int = 0
                ) -> tuple[Measured, dict[str, str]]:
        """One solved cycle (``results`` of 1 cycle) with its encoder cycles by topic.

        Returns the measurement and the rejected encoders (topic -> reason text).
        ``gap``: pressures rejected since the previous call (a count; True = 1): the speed rate is
        differenced across them.
        """
        n_st = len(self.specs)
        # per station: measured phasor, model phasor, their difference, in deg (NaN: not measured)
        z = np.empty((3, n_st, N_ORDERS), dtype=complex)
        theta = results.theta[0]                                          # (24, stations) rad
        present, edges = [False] * n_st, [0] * n_st
        rejected: dict[str, str] = {}
        speed = results.speed_rpm.item(0)
        for topic, i, j, tracker in self._live_rows:
            np.multiply(theta[:, j], _RAD_TO_DEG, z[1, i])
            cycle = encoders.get(topic)
            if gap:
                tracker.skip(int(gap))              # pressures rejected since the last cycle
            if cycle is not None:
                why = self._measure_one(topic, tracker, cycle, speed, z[0, i])
                if not why:
                    present[i], edges[i] = True, cycle.n_edges
                    continue
                rejected[topic] = why
            tracker.skip()
            z[0, i] = np.nan
        np.subtract(z[0], z[1], out=z[2])
        amp = np.abs(z)
        zr = z[:2].view(float)                                            # re, im interleaved
        phase = np.arctan2(zr[..., 1::2], zr[..., 0::2])
        phase *= _RAD_TO_DEG
        m = object.__new__(Measured)                                      # frozen: its fields set once here
        m.__dict__.update(specs=self.specs, present=np.array([present]), edges=np.array([edges]),
                          amplitude_deg=amp[0:1], phase_deg=phase[0:1], model_amplitude_deg=amp[1:2],
                          model_phase_deg=phase[1:2], residual_phasor_deg=amp[2:3])
        return m, rejected

    def skip(self, gap: int = 0) -> None:
        """A solved cycle without any encoder cycle: what ``process`` does with ``encoders`` empty
        (every tracker told of the cycle, and of ``gap`` pressures rejected before it), without the
        model phasors and the all-NaN measurement no one reads (the live solver, no encoder message)."""
        for tracker in self.trackers.values():
            if gap:
                tracker.skip(int(gap))
            tracker.skip()

    def _measure_one(self, topic: str, tracker: SpeedRateTracker, cycle: EncoderCycle, solved_rpm: float,
                     out: NDArray) -> str:
        """One encoder cycle's phasors (deg) into ``out`` (24,), the tracker told of a good cycle;
        or why it is rejected (the tracker not yet told)."""
        angles, problem = cycle.nominal_angle_deg, self._speed_problem(cycle.speed_rpm, solved_rpm)
        if not problem and topic in self.pitch:
            angles, problem = self._true_angles(topic, angles)
        if problem:
            return problem
        duration = cycle.duration_s
        try:
            out[:], _, _ = cycle_orders_deg(angles, cycle.time_s, tracker.rate(duration), self.max_vibration_deg,
                                            self.max_residual_deg)
        except EncoderError as exc:
            return str(exc)
        tracker.accept(duration)
        return ''

    def _true_angles(self, topic: str, nominal_angle_deg: NDArray) -> tuple[NDArray, str]:
        """The wheel-calibrated angles of one cycle, or why the calibration does not fit it.

        A wheel's messages repeat the same nominal angles cycle after cycle: the last lookup is
        kept (the same numbers as ``analyse(..., pitch=...)`` of the batch path, at a fraction of
        the cost per cycle)."""
        hit = self._pitch_cache.get(topic)
        if hit is not None and hit[0].shape == nominal_angle_deg.shape and np.array_equal(hit[0], nominal_angle_deg):
            return hit[1], hit[2]
        pitch = self.pitch[topic]
        problem = pitch.wheel_problem(nominal_angle_deg)[0]
        true = nominal_angle_deg if problem else pitch.true_angle_deg(nominal_angle_deg)
        self._pitch_cache[topic] = (nominal_angle_deg.copy(), true, problem)
        return true, problem

    def _speed_problem(self, encoder_rpm: float, solved_rpm: float) -> str:
        if abs(encoder_rpm - solved_rpm) > self.speed_tolerance_rpm:
            return (f'encoder cycle at {encoder_rpm:.1f} r/min against the speed message of its cycle '
                    f'{solved_rpm:.1f} r/min (tolerance {self.speed_tolerance_rpm:g}): a message from another cycle')
        return ''

    @staticmethod
    def _fill(out: dict, b, i, phasor: NDArray, model: NDArray, edges) -> None:
        out['present'][b, i] = True
        out['edges'][b, i] = edges
        out['amplitude_deg'][b, i] = np.degrees(np.abs(phasor))
        out['phase_deg'][b, i] = np.degrees(np.angle(phasor))
        out['residual_phasor_deg'][b, i] = np.degrees(np.abs(phasor - model))

    def _measured(self, out: dict, results: Results) -> Measured:
        model = results.theta[:, :, self.station_index]                   # (B, 24, S)
        model = np.moveaxis(model, 2, 1)                                  # (B, S, 24)
        return Measured(self.specs, out['present'], out['edges'], out['amplitude_deg'], out['phase_deg'],
                        np.degrees(np.abs(model)), np.degrees(np.angle(model)), out['residual_phasor_deg'])

    # ------------------------------------------------------------------ offline: a run
    def process_batch(self, encoders: Sequence[Mapping[str, EncoderCycle]], results: Results,
                      gaps: Sequence[int] | None = None, carry: dict[str, tuple[float, int]] | None = None
                      ) -> tuple[Measured, list[tuple[int, str, str]]]:
        """B solved cycles in order, ``encoders[b]`` the encoder cycles of cycle b by topic; the same
        numbers as B calls of ``process`` (one batched analysis per encoder and wheel size).

        Returns the measurement and the rejected encoders as (cycle, topic, reason). ``gaps``: per
        cycle the pressures rejected before it (counts, or bools). An encoder none of whose cycles
        fits its wheel calibration: ``measurement.wheel.WheelFileError`` (the file is of another wheel).
        ``carry`` (a dict, updated in place): a run fed in consecutive parts gives the numbers of the
        whole run; per topic, the duration of the last usable cycle so far and the cycles from it to
        the end of the part (the next part's speed rate differences across them, as live).
        """
        n = len(encoders)
        if results.speed_rpm.shape[0] != n:
            raise ChannelError(f'{n} cycles of encoders against {results.speed_rpm.shape[0]} solved')
        gaps = np.zeros(n, dtype=np.int64) if gaps is None else np.asarray(gaps).astype(np.int64)
        out = _empty(self.specs, n)
        rejected: list[tuple[int, str, str]] = []
        for topic, i in self.index.items():
            idx = [b for b in range(n) if topic in encoders[b]]
            cycles = [encoders[b][topic] for b in idx]
            ok = np.ones(len(idx), dtype=bool)
            for k, (b, c) in enumerate(zip(idx, cycles)):
                problem = self._speed_problem(c.speed_rpm, float(results.speed_rpm[b]))
                if problem:
                    ok[k] = False
                    rejected.append((b, topic, problem))
            pitch = self.pitch.get(topic)
            if pitch is not None and cycles:
                self._check_wheel(topic, pitch, cycles, idx, ok, rejected)
            before = None if carry is None else carry.pop(topic, None)
            phasor, why = self._analyse_run(topic, np.array(idx, dtype=int), cycles, ok, gaps, before)
            if carry is not None:
                self._carry(topic, carry, idx, cycles, ok & ~np.array([bool(w) for w in why], dtype=bool),
                            gaps, n, before)
            for k, b in enumerate(idx):
                if why[k]:
                    rejected.append((b, topic, why[k]))
                elif ok[k]:
                    self._fill(out, b, i, phasor[k], results.theta[b, :, self.station_index[i]], cycles[k].n_edges)
        rejected.sort(key=lambda r: (r[0], self.index[r[1]]))
        return self._measured(out, results), rejected

    def _carry(self, topic: str, carry: dict, idx: list[int], cycles: list[EncoderCycle], usable: NDArray,
               gaps: NDArray, n: int, before: tuple[float, int] | None) -> None:
        """Keep the last usable cycle of this part (duration, cycles from it to the part's end) for
        the next part, while it is within the tracker's gap; ``before``: the carry this part got."""
        good = np.flatnonzero(usable)
        if good.size:
            k = int(good[-1])
            p = idx[k]
            d, duration = (n - 1 - p) + int(gaps[p + 1:n].sum()), cycles[k].duration_s
        elif before is not None:
            duration, d = before[0], before[1] + n + int(gaps[:n].sum())
        else:
            return
        if d <= self.trackers[topic].max_gap_cycles:
            carry[topic] = (float(duration), int(d))

    def _check_wheel(self, topic: str, pitch: PitchCompensation, cycles: list[EncoderCycle], idx: list[int],
                     ok: NDArray, rejected: list) -> None:
        """Reject (ok False) the cycles that do not fit the wheel calibration; none fitting: the
        file is refused (WheelFileError)."""
        from tva_ros.measurement.wheel import WheelFileError
        fits = np.zeros(len(cycles), dtype=bool)
        for group in _by_size(cycles, np.arange(len(cycles))):
            why = pitch.wheel_problem(np.stack([cycles[k].nominal_angle_deg for k in group]))
            for k, w in zip(group, why):
                fits[k] = not w
                if w and ok[k]:
                    ok[k] = False
                    rejected.append((idx[k], topic, w))
        if not fits.any():
            source = getattr(self.wheel_files.get(topic), 'source', '') or 'the wheel calibration'
            first = next(w for w in pitch.wheel_problem(cycles[0].nominal_angle_deg))
            raise WheelFileError(f'{source} does not fit the wheel of {topic}: {first}')

    def _analyse_run(self, topic: str, idx: NDArray, cycles: list[EncoderCycle], ok: NDArray, gaps: NDArray,
                     before: tuple[float, int] | None = None) -> tuple[NDArray, list[str]]:
        """Phasors (K, 24) of one encoder's cycles (solved-cycle indices ``idx``); ok False: not analysed;
        ``before``: (duration, cycles from it to solved cycle -1) of the last usable cycle of a previous part.

        The rate of cycle k needs cycle k-1 usable, which the analysis itself decides (the
        plausibility limits): analyse all, then re-analyse those whose predecessor failed, until stable.
        """
        k_all = len(cycles)
        phasor = np.full((k_all, N_ORDERS), np.nan, dtype=complex)
        why = [''] * k_all
        if not k_all:
            return phasor, why
        dur = np.array([c.duration_s for c in cycles])
        usable = ok.copy()
        analysed_rate = np.full(k_all, np.nan)
        pitch = self.pitch.get(topic)
        while True:
            # the backward difference with the last usable cycle, across a short gap (the tracker's rule)
            if before is None:
                rates = rates_across_gaps(idx, dur, usable, gaps, self.trackers[topic].max_gap_cycles)
            else:       # the previous part's last usable cycle, placed before this part's cycles
                d = int(before[1])
                rates = rates_across_gaps(np.concatenate([[0], idx + 1 + d]), np.concatenate([[before[0]], dur]),
                                          np.concatenate([[True], usable]),
                                          np.concatenate([np.zeros(1 + d, dtype=np.int64), gaps]),
                                          self.trackers[topic].max_gap_cycles)[1:]
            todo = np.flatnonzero(ok & (rates != analysed_rate))       # not analysed yet, or rate changed
            if not todo.size:
                break
            for group in _by_size(cycles, todo):
                a = np.stack([cycles[k].nominal_angle_deg for k in group])
                t = np.stack([cycles[k].time_s for k in group])
                m = analyse(a, t, rates[group], validate=False, max_vibration_deg=None, max_residual_deg=None,
                            pitch=pitch)
                phasor[group] = m.phasor_rad
                analysed_rate[group] = rates[group]
                for k, peak, resid in zip(group, m.peak_deviation_deg, m.residual_rms_deg):
                    why[k] = _implausible(peak, resid, self.max_vibration_deg, self.max_residual_deg)
                    usable[k] = not why[k]
        return phasor, why


def _by_size(cycles: list[EncoderCycle], which: NDArray) -> list[NDArray]:
    sizes = np.array([cycles[k].time_s.size for k in which], dtype=int)
    return [which[sizes == s] for s in np.unique(sizes)]


def _implausible(peak: float, resid: float, max_vibration_deg: float | None, max_residual_deg: float | None) -> str:
    """The text of ``measurement.encoder``'s plausibility error for one cycle ('' if plausible)."""
    try:
        from tva_ros.measurement.encoder import _check_plausible
        _check_plausible(np.array([peak]), np.array([resid]), max_vibration_deg, max_residual_deg)
    except EncoderError as exc:
        return str(exc)
    return ''


# --------------------------------------------------------------------------- live calibration

AUTO = 'auto'


def calibration_parameters(config: EngineConfig, text: str = AUTO) -> list[str]:
    """The parameters to fit: ``'auto'`` = without a damper the absolute damping (the paper's
    step: "running the engine without TVD"), with one the damper's condition (each silicone
    film's ``viscosity_rel``, each rubber ring's ``stiffness_rel``), the absolute damping held
    at its configured (calibrated) value: fitted together they trade off (on a simulated
    viscous run-up 4.2 +- 0.6 Nms/rad for a true 2.0); '' = none; else a comma-separated list of
    ``calibration.parameters`` names."""
    from tva_ros.measurement.calibration import ABSOLUTE_DAMPING, parameters
    text = str(text).strip()
    if not text:
        return []
    if text == AUTO:
        damper = ([f'{f.name}.viscosity_rel' for f in config.viscous_elements]
                  + [f'{r.name}.stiffness_rel' for r in config.rubber_elements])
        return damper or [ABSOLUTE_DAMPING]
    names = [n.strip() for n in text.split(',') if n.strip()]
    known = parameters(config)
    bad = [n for n in names if n not in known]
    if bad:
        raise ChannelError(f'calibration parameter(s) {", ".join(bad)} unknown for {config.source} '
                           f'(available: {", ".join(known)})')
    return names


DEFAULT_CALIBRATION_PERIOD_CYCLES = 200     # measured cycles between refits of the live calibration
DEFAULT_CALIBRATION_BIN_RPM = 10.0          # its speed bins


@dataclass(frozen=True)
class CalibrationSettings:
    """The solver node's live calibration (its parameters ``calibrate``, ``calibration_period_cycles``,
    ``calibration_bin_rpm``), which ``tva analyze`` replays."""
    parameters: str = AUTO
    period_cycles: int = DEFAULT_CALIBRATION_PERIOD_CYCLES
    bin_rpm: float = DEFAULT_CALIBRATION_BIN_RPM

    def live(self, config: EngineConfig, station: str) -> 'LiveCalibration | None':
        """The ``LiveCalibration`` of the encoder at ``station``, or None (no parameter to fit)."""
        names = calibration_parameters(config, self.parameters)
        return LiveCalibration(config, names, station, bin_rpm=self.bin_rpm,
                               period_cycles=self.period_cycles) if names else None


class LiveCalibration:
    """The calibration estimate as cycles arrive: ``CalibrationAccumulator`` speed bins, refitted
    every ``period_cycles`` measured cycles once enough of them lie near a resonance."""

    def __init__(self, config: EngineConfig, names: Sequence[str], station: str, *, bin_rpm: float = 10.0,
                 period_cycles: int = 50):
        from tva_ros.measurement.calibration import CalibrationAccumulator
        if period_cycles < 1:
            raise ChannelError(f'calibration period must be at least 1 cycle, got {period_cycles}')
        self.names = list(names)
        self.station = station
        self.j_station = config.index(station)
        self.period_cycles = int(period_cycles)
        self.accumulator = CalibrationAccumulator(config, bin_rpm)
        self.latest = None                 # the last Calibration
        self.problem = 'no cycle measured yet'
        self._since_fit = 0

    def add(self, speed_rpm: float, pressure_bar: NDArray, amplitude_deg: NDArray) -> bool:
        """One measured cycle ((cyl, N) pressure, (24,) amplitudes at the station); True when a refit is due."""
        self.accumulator.add(speed_rpm, pressure_bar, amplitude_deg)
        self._since_fit += 1
        return self._since_fit >= self.period_cycles

    def snapshot(self):
        """The bin means to fit (copies: the accumulator may go on meanwhile), or None (``problem``)."""
        from tva_ros.measurement.calibration import CalibrationError
        self._since_fit = 0
        try:
            return self.accumulator.binned()
        except CalibrationError as exc:
            self.problem = str(exc)
            return None

    def fit(self, snapshot=None):
        """Refit on the accumulated bins (or a ``snapshot``): the ``Calibration``, or None (``problem`` says why)."""
        from tva_ros.measurement.calibration import CalibrationError, fit_cycles
        snap = self.snapshot() if snapshot is None else snapshot
        if snap is None:
            return None
        speed, pressure, amplitude, _ = snap
        try:
            self.latest = fit_cycles(self.accumulator.config, speed, pressure, amplitude, self.names,
                                     station=self.station)
            self.problem = ''
        except CalibrationError as exc:
            self.problem = str(exc)
            return None
        return self.latest


def health_estimates(calibration) -> dict[str, tuple[float, float]]:
    """name -> (value, std) of a ``Calibration`` (or of a decoded /tva/calibration), for ``assess_damper``."""
    if isinstance(calibration, Mapping):
        return {n: (q['value'], q['std']) for n, q in calibration.items()}
    return {n: calibration[n] for n in calibration.names}
