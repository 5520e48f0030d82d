"""The monitor's measured-channel alarms (issue 11), one rule for the monitor node and ``tva analyze``.

- ``model_mismatch``: per solved cycle and encoder station, the worst order's
  |measured - model| amplitude over the band (``measurement.channel.MismatchBand``), debounced
  and hysteretic like a check (``AlarmState.update_mismatch``), WARN only.
- ``damper_health``: the verdict of ``condition.health.assess_damper`` on the latest calibration
  estimate (``AlarmState.set_damper_health``), WARN (service) or ERROR (overhaul).

``MeasuredMonitor`` holds that state beside the one ``AlarmState`` and gives the monitor's
``tva_monitor: model_mismatch[<station>]`` and ``tva_monitor: damper_health`` statuses as plain
data (``Status``; the ROS edge turns them into ``DiagnosticStatus``). Live, the monitor node feeds
it ``/tva/order_residual`` and ``/tva/calibration``; offline, ``MeasuredReplay`` feeds it the
same numbers cycle by cycle inside ``AlarmReplay`` and replays the solver node's live calibration
(``measurement.channel.LiveCalibration``: the same bins, refitted every ``period_cycles`` measured
cycles), so a bag analysed offline raises the alarms the live monitor raises on it.

What differs from live, by design: live the refit runs in a worker thread of the solver node and
its estimate reaches the monitor a fit time later (0.2 .. 1 s, machine dependent: a few cycles);
offline the estimate applies at the cycle that made the refit due. Within one cycle, live the
checks and the residual arrive on two topics and the alarm is composed after each, offline once
after both (an alarm that lives for less than one cycle live does not show offline).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, NamedTuple, Sequence

import numpy as np
from numpy.typing import NDArray

from tva_ros.condition.health import DamperCondition, HealthThresholds, assess_damper, worst
from tva_ros.core.excitation import ORDERS
from tva_ros.core.limits import Level
from tva_ros.measurement.channel import (
    DEFAULT_MISMATCH_ABS_DEG,
    DEFAULT_MISMATCH_REL,
    MismatchBand,
    health_estimates,
)
from tva_ros.monitoring.alarms import Alarm, AlarmState, LimitState

MISMATCH_STATUS = 'tva_monitor: model_mismatch[{station}]'
HEALTH_STATUS = 'tva_monitor: damper_health'


@dataclass(frozen=True)
class MeasuredSettings:
    """The monitor's measured-channel settings, with their defaults (node parameters and ``tva analyze``)."""
    mismatch_abs_deg: float = DEFAULT_MISMATCH_ABS_DEG
    mismatch_rel: float = DEFAULT_MISMATCH_REL
    thresholds: HealthThresholds = field(default_factory=HealthThresholds)

    @property
    def band(self) -> MismatchBand:
        return MismatchBand(self.mismatch_abs_deg, self.mismatch_rel)


class Status(NamedTuple):
    """A diagnostic status as plain data: name, level, message, (key, value) pairs."""
    name: str
    level: Level
    message: str
    values: list[tuple[str, str]]


def worst_order(ratio: NDArray) -> int | None:
    """Index of the largest finite band ratio of one station's (24,) ratios (the first of equals), None if none."""
    r = np.asarray(ratio, dtype=float)
    if not np.isfinite(r).any():
        return None
    return int(np.nanargmax(np.where(np.isnan(r), -np.inf, r)))


def calibration_table(calibration) -> dict[str, dict[str, float]]:
    """A ``Calibration`` as ``/tva/calibration`` carries it (``messages.decode_calibration``'s dict):
    {parameter: {value, std, configured, cycles_used, rms_residual_deg}}."""
    used, rms = float(calibration.n_cycles_used), float(calibration.rms_residual_deg)
    return {n: {'value': float(v), 'std': float(s), 'configured': float(i), 'cycles_used': used, 'rms_residual_deg': rms}
            for n, v, s, i in zip(calibration.names, calibration.value, calibration.std, calibration.initial)}


class MeasuredMonitor:
    """The measured channel's part of the monitor: residuals and calibrations in, ``state`` updated."""

    def __init__(self, state: AlarmState, settings: MeasuredSettings = MeasuredSettings()):
        self.state = state
        self.settings = settings
        self.band = settings.band
        self.residuals_received = 0
        self.calibration: dict[str, dict[str, float]] = {}
        self.conditions: list[DamperCondition] = []

    def residual(self, stations: Sequence[str], model_amplitude_deg: NDArray, amplitude_residual_deg: NDArray) -> bool:
        """One cycle's residual, (24, S) arrays as ``/tva/order_residual`` carries them (NaN: station not
        measured in this cycle); True if a mismatch level changed."""
        model = np.asarray(model_amplitude_deg, dtype=float)
        resid = np.asarray(amplitude_residual_deg, dtype=float)
        if model.shape != resid.shape or model.ndim != 2 or model.shape != (len(ORDERS), len(stations)):
            raise ValueError(f'residual arrays {model.shape} and {resid.shape}: expected ({len(ORDERS)}, '
                             f'{len(stations)}) (orders x stations)')
        ratio = self.band.ratio_of_residual(resid, model)
        self.residuals_received += 1
        changed = False
        for j, station in enumerate(stations):
            k = worst_order(ratio[:, j])
            if k is not None:
                changed |= self.state.update_mismatch(station, float(ratio[k, j]), float(ORDERS[k]))
        return changed

    def calibrated(self, calibration: Mapping[str, Mapping[str, float]]) -> bool:
        """A calibration estimate ({parameter: {value, std, ...}}); True if the damper_health alarm changed.

        Raises ``condition.health.HealthInputError`` for an estimate that cannot be judged."""
        conditions = assess_damper(health_estimates(calibration), self.settings.thresholds)
        self.calibration = {n: dict(q) for n, q in calibration.items()}
        self.conditions = conditions
        w = worst(conditions)
        return self.state.set_damper_health(w.level if w else Level.OK, f'{w.element}.{w.quantity}' if w else '',
                                            w.text if w else '')

    def statuses(self) -> list[Status]:
        """'tva_monitor: model_mismatch[<station>]' per station seen, 'tva_monitor: damper_health' once calibrated."""
        out = []
        for station, st in sorted(self.state.mismatch.items()):
            ratio, order = self.state.mismatch_latest[station]
            out.append(Status(MISMATCH_STATUS.format(station=station), st.level,
                              f'worst residual {ratio:.2g} x the band at {order}',
                              [('ratio', f'{ratio:.6g}'), ('order', order),
                               ('residuals_received', str(self.residuals_received))]))
        if self.calibration:
            w = worst(self.conditions)
            out.append(Status(HEALTH_STATUS, Level.WARN if w and w.level > Level.OK else Level.OK,
                              w.text if w else 'no damper parameter calibrated',
                              [(f'{n}.{q}', f'{v:.6g}') for n, d in self.calibration.items() for q, v in d.items()]))
        return out


@dataclass
class MeasuredCycles:
    """The measured inputs of a run of solved cycles (B) for ``MeasuredReplay.feed``."""
    measured: object                 # measurement.channel.Measured of these cycles (B)
    speed_rpm: NDArray               # (B,)
    pressure_bar: Sequence[NDArray]  # B x (cylinders, N): the live calibration bins them


class MeasuredReplay:
    """The live measured alarms over recorded cycles: what the monitor node does with the solver
    node's ``/tva/order_residual`` and ``/tva/calibration``, cycle by cycle (``AlarmReplay`` calls
    ``cycle`` for every solved cycle, before it composes the alarm).

    ``calibration``: the solver node's ``LiveCalibration`` (the same parameters, bins and period),
    or None (the solver calibrates nothing: no damper_health). Recorded per cycle for the results
    bag and the tables: ``level`` (the mismatch level per station, and damper health), ``changed``
    (a measured level changed: live the monitor publishes its diagnostics at once), the
    ``calibrations`` applied (cycle index, table) and their ``fits`` (cycle -> ``Calibration``).

    Cost: a refit is a least-squares fit over the occupied speed bins (0.06 .. 0.09 s here), one per
    ``period_cycles`` measured cycles, as live; ``CalibrationSettings(parameters='')`` replays none.
    """

    refit_in_thread = True          # False: each refit in the calling thread (the same numbers, no overlap)

    def __init__(self, state: AlarmState, stations: Sequence[str], settings: MeasuredSettings = MeasuredSettings(),
                 calibration=None):
        self.monitor = MeasuredMonitor(state, settings)
        self.stations = list(stations)
        self.live_calibration = calibration
        self.calibrations: list[tuple[int, dict]] = []
        self.fits: dict[int, object] = {}        # cycle -> the Calibration refitted there (/tva/calibration)
        self.problems: list[str] = []
        self.cycles = 0
        self._chunk: MeasuredCycles | None = None
        self._due: dict = {}                     # chunk index -> the refit (Future) due at that cycle
        self._pool = None
        self._offset = 0
        self._ratio: list[NDArray] = []          # (S,) worst ratio per station per cycle (NaN: none)
        self._order: list[NDArray] = []
        self._level: list[NDArray] = []          # (S + 1,) mismatch levels, damper health level
        self._received: list[int] = []
        self._changed: list[bool] = []
        self._n_cal: list[int] = []              # calibrations applied up to and including the cycle

    def chunk(self, cycles: MeasuredCycles | None) -> None:
        """The measured inputs of the cycles ``AlarmReplay.feed`` is about to take (None: no encoder).

        Their cycles go into the live calibration's bins now, and each refit falling due among them
        starts at once in a worker thread on the bins of its cycle (as the solver node does live): it
        runs while ``AlarmReplay`` predicts the barred ranges, and ``cycle`` takes its result at the
        cycle it fell due on (the same numbers as fitting there, earlier only).
        """
        self._chunk, self._offset = cycles, self.cycles
        self._due = {}
        cal = self.live_calibration
        if cycles is None or cal is None:
            return
        m = cycles.measured
        for i in np.flatnonzero(m.present[:, 0]).tolist():
            if cal.add(float(cycles.speed_rpm[i]), cycles.pressure_bar[i], m.amplitude_deg[i, 0]):
                snap = cal.snapshot()
                if snap is None:                    # not enough bins yet (``cal.problem``): no estimate
                    continue
                if not self.refit_in_thread:
                    from concurrent.futures import Future
                    self._due[i] = Future()
                    self._due[i].set_result(cal.fit(snap))
                    continue
                if self._pool is None:
                    from concurrent.futures import ThreadPoolExecutor
                    self._pool = ThreadPoolExecutor(1, thread_name_prefix='tva_refit')
                self._due[i] = self._pool.submit(cal.fit, snap)

    def cycle(self, i: int) -> None:
        """Cycle ``i`` of the current chunk: its residual (if measured) and a refit of the
        calibration when one is due, as the solver node does it (its first encoder)."""
        c, mon, state = self._chunk, self.monitor, self.monitor.state
        changed = False
        if c is not None and c.measured.present[i].any():
            m = c.measured
            changed |= mon.residual(self.stations, m.model_amplitude_deg[i].T, m.residual_amplitude_deg[i].T)
            if i in self._due:
                fit = self._due.pop(i).result()
                if not self._due and self._pool is not None:    # the chunk's refits done: no idle thread
                    self._pool.shutdown(wait=False)
                    self._pool = None
                if fit is not None:
                    table = calibration_table(fit)
                    self.fits[self.cycles] = fit          # published live whatever the monitor makes of it
                    try:
                        changed |= mon.calibrated(table)
                        self.calibrations.append((self.cycles, table))
                    except ValueError as exc:         # HealthInputError: the monitor keeps its verdict
                        self.problems.append(f'cycle {self.cycles}: calibration not judged: {exc}')
        ratios = np.full(len(self.stations), math.nan)
        orders = np.full(len(self.stations), math.nan)
        levels = np.zeros(len(self.stations) + 1, dtype=np.int8)
        for j, s in enumerate(self.stations):
            if s in state.mismatch_latest:
                ratios[j] = state.mismatch_latest[s][0]
                orders[j] = float(state.mismatch_latest[s][1].split()[-1])
                levels[j] = int(state.mismatch[s].level)
        levels[-1] = int(state.damper_health[0]) if state.damper_health else 0
        self._ratio.append(ratios)
        self._order.append(orders)
        self._level.append(levels)
        self._received.append(mon.residuals_received)
        self._changed.append(changed)
        self._n_cal.append(len(self.calibrations))
        self.cycles += 1

    # ------------------------------------------------------------------ what was recorded
    @property
    def names(self) -> list[str]:
        """The rows of ``levels``: 'model_mismatch[<station>]' per station, then 'damper_health'."""
        return [f'model_mismatch[{s}]' for s in self.stations] + ['damper_health']

    @property
    def levels(self) -> NDArray:
        """(S + 1, cycles) levels per cycle: model_mismatch per station, damper health."""
        return self.levels_of(0, self.cycles)

    def levels_of(self, start: int, stop: int) -> NDArray:
        """(S + 1, stop - start) levels of cycles ``start`` ... ``stop - 1`` (one batch, without
        building the whole run's array)."""
        return np.array(self._level[start:stop], dtype=int).T.reshape(len(self.stations) + 1, -1)

    @property
    def changed(self) -> NDArray:
        return np.array(self._changed, dtype=bool)

    def statuses_at(self, i: int) -> list[Status]:
        """The monitor's measured statuses after cycle ``i`` (the live ``MeasuredMonitor.statuses``)."""
        return self.monitor_at(i).statuses()

    def monitor_at(self, i: int) -> MeasuredMonitor:
        """A ``MeasuredMonitor`` in the measured state after cycle ``i`` (levels, latest ratios, calibration)."""
        shadow = MeasuredMonitor(AlarmState(), self.monitor.settings)
        st = shadow.state
        for j, s in enumerate(self.stations):
            if not math.isnan(self._ratio[i][j]):
                st.mismatch[s] = LimitState(level=Level(int(self._level[i][j])))
                st.mismatch_latest[s] = (float(self._ratio[i][j]), f'order {self._order[i][j]:g}')
        shadow.residuals_received = self._received[i]
        n = self._n_cal[i]
        if n:
            shadow.calibrated(self.calibrations[n - 1][1])
        return shadow


def measured_events(replay: MeasuredReplay, time_s: NDArray, speed_rpm: NDArray) -> list:
    """The measured alarms' changes as ``events.csv`` rows (``condition.misfire.Event``): kind
    ``model_mismatch`` / ``damper_health`` when raised (or when its level changes), ``<kind>_cleared``
    when it falls to OK; subject and message those of the monitor's alarm; value the band ratio
    (unit 'band') or the estimate relative to the configuration (unit 'rel')."""
    from tva_ros.condition.misfire import Event
    levels, out = replay.levels, []
    for j, row in enumerate(levels):
        changes = np.flatnonzero(np.diff(np.concatenate([[0], row])))
        for i in changes.tolist():
            mon = replay.monitor_at(i)
            st = mon.state
            if j < len(replay.stations):
                station = replay.stations[j]
                ratio, _ = st.mismatch_latest[station]
                st.damper_health = None                      # the alarm of this station's mismatch alone
                st.mismatch = {station: st.mismatch[station]}
                st.mismatch[station].level = Level.WARN
                alarm = st.measured_alarm()
                if row[i] == 0:                              # cleared: the status text (where it stands now)
                    status = next(x for x in mon.statuses() if x.name == MISMATCH_STATUS.format(station=station))
                    alarm = Alarm(Level.OK, alarm.kind, alarm.subject, status.message)
                value, unit = ratio, 'band'
            else:
                alarm = st.measured_alarm() if st.damper_health is not None else None
                w = worst(mon.conditions)
                value, unit = (w.value if w else math.nan), 'rel'
                if alarm is None:              # cleared: say what it was about
                    alarm = Alarm(Level.OK, 'damper_health', f'{w.element}.{w.quantity}' if w else '',
                                  w.text if w else 'no damper parameter calibrated')
            kind = alarm.kind if row[i] > 0 else f'{alarm.kind}_cleared'
            out.append(Event(float(time_s[i]), float(speed_rpm[i]), kind, alarm.subject, float(value), unit,
                             alarm.message))
    return sorted(out, key=lambda e: e.time_s)

