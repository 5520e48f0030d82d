"""``tva analyze``: recompute a recorded run from its pressure and speed, as fast as possible.

No DDS in the loop: the bag is read with ``tva_ros.bags`` (rosbags), the cycles are solved in
batches by the same core as the live solver, and the results are written as the same messages
(``messages.cycle_messages``) into a results bag, with CSV tables, plots and a summary.
"""
from __future__ import annotations

import csv
import math
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tva_ros.ros import topics as T
from tva_ros.monitoring.alarms import AlarmTimeline, MonitorSettings, replay_alarms
from tva_ros.core.pipeline import Results, Solver, concat_results
from tva_ros.bags import BagError, BagReader, BagWriter, open_bag
from tva_ros.core.config import EngineConfig
from tva_ros.core.limits import Level
from tva_ros.monitoring.pairing import (DEFAULT_SPEED_MARGIN, DEFAULT_SPEED_TIMEOUT_S, InputPairing, Rejection,
                                        Rejections)
from tva_ros.ros.messages import encoder_decoder, pressure_decoder

BATCH = 256                      # cycles per batched solve


@dataclass
class CycleInputs:
    """Pressure cycles of a bag paired with their speeds by the live solver's rule."""
    time_ns: list[int] = field(default_factory=list)
    speed_rpm: list[float] = field(default_factory=list)
    pressure_bar: list[NDArray] = field(default_factory=list)
    raw: list[tuple[str, int, bytes]] = field(default_factory=list)   # input messages for the results bag
    rejections: Rejections = field(default_factory=Rejections)
    problems: list[str] = field(default_factory=list)                 # notes on the bag as a whole
    encoders: list[dict] = field(default_factory=list)                # per cycle: topic -> EncoderCycle
    gaps: list[bool] = field(default_factory=list)                    # per cycle: pressures rejected before it
    encoder_topics: list[str] = field(default_factory=list)           # the encoder topics read

    @property
    def rejected(self) -> dict[str, int]:
        return dict(self.rejections.counts)

    def reject(self, rejection: Rejection, t_ns: int, what: str) -> None:
        self.rejections.add(rejection, f'{what} at t={t_ns * 1e-9:.3f} s: {rejection.detail}')


def read_cycles(bag: BagReader, solver: Solver, remap: dict[str, str] | None = None,
                speed_timeout_s: float = DEFAULT_SPEED_TIMEOUT_S, speed_margin: float = DEFAULT_SPEED_MARGIN,
                keep_raw: bool = True, encoder_topics: list[str] | None = None) -> CycleInputs:
    """Pair every pressure message of a bag with its speed: ``InputPairing``, the live solver's rule.

    The stamps are the bag's log times (the recorder takes speed before pressure, so in a bag the
    pair keeps its order); the speed bound is the configuration's maximum x (1 + speed_margin).
    """
    cfg = solver.config
    out = CycleInputs()
    pairing = InputPairing(cfg.engine.speed_max_rpm * (1 + speed_margin), speed_timeout_s)
    wanted = {T.PRESSURE.name: T.PRESSURE.type, T.SPEED.name: T.SPEED.type}
    inverse = {new: old for old, new in (remap or {}).items()}
    present = [t for t in (encoder_topics or []) if t in bag.topics or inverse.get(t) in bag.topics]
    out.encoder_topics = present
    wanted.update({t: T.ENCODER.type for t in present})
    try:
        for topic, t_ns, msgtype, raw in bag.messages(list(wanted), remap, types=wanted):
            if keep_raw:
                out.raw.append((topic, t_ns, raw))
            msg = bag.deserialize(raw, msgtype)
            if topic == T.SPEED.name:
                rejection = pairing.speed(t_ns, msg.data)
                if rejection is not None:
                    out.reject(rejection, t_ns, 'speed')
                continue
            if topic != T.PRESSURE.name:              # an encoder
                rejection = pairing.encoder(topic, t_ns, encoder_decoder(msg))
                if rejection is not None:
                    out.reject(rejection, t_ns, topic)
                continue
            cycle = pairing.pressure(t_ns, pressure_decoder(msg, cfg.engine.cylinders), solver.validate_cycle)
            for enc_topic, rejection in pairing.encoder_rejections:
                out.reject(rejection, t_ns, enc_topic)
            if isinstance(cycle, Rejection):
                out.reject(cycle, t_ns, 'pressure')
                continue
            out.time_ns.append(t_ns)
            out.speed_rpm.append(cycle.speed_rpm)
            out.pressure_bar.append(cycle.pressure_bar)
            out.encoders.append(cycle.encoders)
            out.gaps.append(cycle.gap)
    except BagError as exc:
        out.problems.append(f'reading stopped early, analysing the part read so far: {exc}')
    return out


@dataclass
class Analysis:
    config: EngineConfig
    solver: Solver
    time_s: NDArray
    results: Results
    timeline: AlarmTimeline     # the monitor's levels and alarms over the run (its own code)
    inputs: CycleInputs
    elapsed_s: float
    measured: object = None     # measurement.channel.Measured at the encoders' stations, or None (no encoder)

    @property
    def levels(self) -> NDArray:
        """(checks, cycles) debounced monitor levels."""
        return self.timeline.levels

    @property
    def cycles_per_s(self) -> float:
        return len(self.time_s) / self.elapsed_s if self.elapsed_s > 0 else math.inf


def solve_cycles(solver: Solver, inputs: CycleInputs, progress: bool = False) -> tuple[Results, list[int]]:
    """Batched solve of the paired (already validated) cycles, in cycle order."""
    speeds = np.asarray(inputs.speed_rpm)
    order = range(0, len(speeds), BATCH)
    if progress:
        from tqdm import tqdm
        order = tqdm(order, desc='analyze', unit='batch', total=math.ceil(len(speeds) / BATCH))
    parts, kept = [], []
    for start in order:
        idx = list(range(start, min(start + BATCH, len(speeds))))
        by_size: dict[int, list[int]] = {}
        for i in idx:                         # a batch needs one grid size
            by_size.setdefault(inputs.pressure_bar[i].shape[1], []).append(i)
        for group in by_size.values():
            parts.append(solver.solve(speeds[group], np.stack([inputs.pressure_bar[i] for i in group]), validated=True))
            kept.extend(group)
    results = concat_results(parts)
    order_kept = np.argsort(kept, kind='stable')
    return _take(results, order_kept), [kept[i] for i in order_kept]


def _take(r: Results, idx: NDArray) -> Results:
    """Results reordered by cycle index (batches by grid size can interleave)."""
    if np.array_equal(idx, np.arange(len(idx))):
        return r
    return concat_results([r.cycle(int(i)) for i in idx])


def analyze(bag_path: Path, config: EngineConfig, remap: dict[str, str] | None = None,
            progress: bool = False, settings: MonitorSettings = MonitorSettings(),
            encoders: list | None = None) -> Analysis:
    """Read, pair and solve every cycle of a bag, and run the monitor's alarm logic over it.

    ``encoders`` (``measurement.channel.EncoderSpec``; default ``/engine/crank_encoder`` at the
    measurement station): those in the bag are measured (``Analysis.measured``), as the solver
    node does live.
    """
    from tva_ros.measurement.channel import MeasuredChannel
    channel = MeasuredChannel(config, encoders)
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        bag = open_bag(bag_path)
    solver = Solver(config)
    with bag:
        inputs = read_cycles(bag, solver, remap, encoder_topics=channel.topics)
        if bag.truncated:
            inputs.problems.insert(0, f'{bag_path} is truncated (recording cut short): analysing what was recorded'
                                   + (f' ({caught[0].message})' if caught else ''))
    if not inputs.time_ns:
        why = inputs.problems + list(inputs.rejections.first.values())
        raise BagError(f'{bag_path}: no usable cycle: ' + ('; '.join(why) or 'no pressure messages'))
    results, kept = solve_cycles(solver, inputs, progress)
    t_ns = np.asarray(inputs.time_ns)[kept]
    time_s = (t_ns - t_ns[0]) * 1e-9
    timeline = replay_alarms(solver, time_s, results.speed_rpm, results.checks,
                             [inputs.pressure_bar[k] for k in kept], settings)
    measured = None
    if inputs.encoder_topics and any(inputs.encoders):
        specs = [s for s in channel.specs if s.topic in inputs.encoder_topics]
        channel = MeasuredChannel(config, specs)
        measured, rejected = channel.process_batch([inputs.encoders[k] for k in kept], results,
                                                   [inputs.gaps[k] for k in kept])
        for b, topic, why in rejected:
            reason = 'encoder_cycle' if 'another cycle' in why else 'encoder'
            inputs.reject(Rejection(reason, why), int(t_ns[b]), topic)
    return Analysis(config, solver, time_s, results, timeline, inputs, time.perf_counter() - t0, measured)


# ------------------------------------------------------------------------- outputs

def write_results_bag(a: Analysis, out_dir: Path) -> Path:
    """A bag with the inputs as recorded and the solver outputs and diagnostics recomputed."""
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticArray

    from tva_ros.ros.diagnostics import alarm_status, check_status
    from tva_ros.ros.messages import ResultMessages, cdr_bytes, cycle_messages
    path = out_dir / 'results_bag'
    if (path / 'metadata.yaml').exists():          # a previous analysis: replace it
        import shutil
        shutil.rmtree(path)
    msgs = ResultMessages(a.solver)
    t0_ns = a.inputs.time_ns[0] if a.inputs.time_ns else 0
    with BagWriter(path) as w:
        for t in T.INPUTS + T.SOLVER_OUTPUTS + (T.DIAGNOSTICS, T.ALARM):
            w.add_topic(t.name, t.type, t.qos)
        for topic in a.inputs.encoder_topics:          # an encoder on another topic (a flywheel one)
            if topic not in {t.name for t in T.INPUTS}:
                w.add_topic(topic, T.ENCODER.type, T.ENCODER.qos)
        measured_msgs = None
        if a.measured is not None:
            from tva_ros.ros.messages import MeasuredMessages
            measured_msgs = MeasuredMessages(a.measured.stations)
            for t in T.MEASURED_OUTPUTS[:3]:
                w.add_topic(t.name, t.type, t.qos)
        for topic, t_ns, raw in a.inputs.raw:
            w.write(topic, t_ns, raw)
        w.write(T.MODES.name, t0_ns, cdr_bytes((msgs.modes())))
        w.write(T.CRITICAL.name, t0_ns, cdr_bytes((msgs.critical_speeds())))
        stamps = np.asarray(a.inputs.time_ns)
        kept_ns = (a.time_s * 1e9).astype(np.int64) + (stamps[0] if len(stamps) else 0)
        next_diag = -math.inf
        alarms = {i: (alarm, barred) for i, alarm, barred in a.timeline.changes}
        for i, t_ns in enumerate(kept_ns):
            r = a.results.cycle(i)
            stamp = Time(sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000))
            for topic, msg in cycle_messages(msgs, r, 0.0, stamp):
                w.write(topic, int(t_ns), cdr_bytes((msg)))
            if measured_msgs is not None and a.measured.present[i].any():
                for topic, msg in measured_msgs.messages(a.measured.cycle(i)):
                    w.write(topic, int(t_ns), cdr_bytes(msg))
            levels = a.levels[:, i]
            if t_ns >= next_diag or (i and np.any(levels != a.levels[:, i - 1])):
                arr = DiagnosticArray()
                arr.header.stamp = stamp
                arr.status = [check_status(c.name, Level(int(lv)), float(c.value[0]), float(c.warn[0]),
                                           float(c.error[0]), float(r.speed_rpm[0]))
                              for c, lv in zip(r.checks, levels)]
                w.write(T.DIAGNOSTICS.name, int(t_ns), cdr_bytes((arr)))
                next_diag = t_ns + 1_000_000_000
            if i in alarms:
                alarm, barred = alarms[i]
                w.write(T.ALARM.name, int(t_ns), cdr_bytes(alarm_status(alarm, barred, speed_rpm=float(r.speed_rpm[0]))))
    return path


def write_tables(a: Analysis, out_dir: Path) -> list[Path]:
    r = a.results
    meas = a.config.index(a.config.measurement_station)
    amp = r.amplitude_deg[:, :, meas]
    with open(out_dir / 'cycles.csv', 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(['time_s', 'speed_rpm'] + [c.name for c in r.checks] + [f'level[{c.name}]' for c in r.checks])
        for i in range(len(a.time_s)):
            w.writerow([f'{a.time_s[i]:.6f}', f'{r.speed_rpm[i]:.2f}'] + [f'{c.value[i]:.6g}' for c in r.checks]
                       + [Level(int(lv)).name for lv in a.levels[:, i]])
    with open(out_dir / 'amplitudes.csv', 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(['time_s', 'speed_rpm'] + [f'order_{k:g}_deg[{a.config.measurement_station}]' for k in r.orders])
        for i in range(len(a.time_s)):
            w.writerow([f'{a.time_s[i]:.6f}', f'{r.speed_rpm[i]:.2f}'] + [f'{v:.6g}' for v in amp[i]])
    out = [out_dir / 'cycles.csv', out_dir / 'amplitudes.csv']
    if a.measured is not None:
        out.append(write_measured_csv(a, out_dir / 'measured.csv'))
    return out


MEASURED_COLUMNS = ['time_s', 'speed_rpm', 'order', 'station', 'amplitude_deg', 'phase_deg', 'model_amplitude_deg',
                    'model_phase_deg']


def write_measured_csv(a: Analysis, path: Path) -> Path:
    """measured.csv: one row per solved cycle with an encoder, order and encoder station."""
    m = a.measured
    b, s = np.nonzero(m.present)                                       # cycle-major, station within
    n_orders = len(m.orders)
    bb, ss = np.repeat(b, n_orders), np.repeat(s, n_orders)
    kk = np.tile(np.arange(n_orders), b.size)
    cols = [np.char.mod('%.6f', a.time_s[bb]), np.char.mod('%.2f', a.results.speed_rpm[bb]),
            np.char.mod('%g', np.asarray(m.orders)[kk]), np.asarray(m.stations, dtype=object)[ss].astype(str)]
    cols += [np.char.mod('%.6g', v[bb, ss, kk]) for v in (m.amplitude_deg, m.phase_deg, m.model_amplitude_deg,
                                                            m.model_phase_deg)]
    with open(path, 'w', newline='') as f:
        f.write(','.join(MEASURED_COLUMNS) + '\n')
        if b.size:
            rows = np.stack(cols, axis=1)
            f.write('\n'.join(','.join(r) for r in rows) + '\n')
    return path


def write_plots(a: Analysis, out_dir: Path) -> list[Path]:
    from tva_ros.apps import plots
    by_speed = _take(a.results, np.argsort(a.results.speed_rpm, kind='stable'))
    station = a.config.measurement_station
    out = [plots.plot_order_amplitudes(by_speed, station, path=out_dir / 'order_amplitudes.png',
                                       critical_speeds=a.solver.critical_speeds,
                                       limit_deg=a.config.limits.order_amplitude_deg),
           plots.plot_order_map(by_speed, station, out_dir / 'order_map.png', modes=a.solver.modes),
           plots.plot_end_torques(by_speed, out_dir / 'end_torques.png')]
    damper = plots.plot_damper(by_speed, out_dir / 'damper.png')
    if damper is not None:
        out.append(damper)
    if a.measured is not None and a.measured.present.any():
        out.append(plots.plot_measured_orders(a.results.speed_rpm, a.measured, out_dir / 'measured_orders.png',
                                              critical_speeds=a.solver.critical_speeds))
    out.append(plots.plot_alarm_timeline(a.time_s, a.results.speed_rpm, a.levels, out_dir / 'alarm_timeline.png',
                                         names=[c.name for c in a.results.checks]))
    return out


def mismatch_lines(a: Analysis, settings: MonitorSettings = MonitorSettings()) -> list[str]:
    """The monitor's model_mismatch rule over the run (its default band, debounce, hysteresis): when
    the WARN would have been raised, and for how many cycles."""
    from tva_ros.measurement.channel import MismatchBand
    from tva_ros.monitoring.alarms import AlarmState
    m, band = a.measured, MismatchBand()
    ratio = band.ratio(m.amplitude_deg, m.model_amplitude_deg)              # (B, S, 24)
    state = AlarmState(settings.debounce_cycles, settings.hysteresis)
    first, warn = None, 0
    for i in range(ratio.shape[0]):
        for s, station in enumerate(m.stations):
            r = ratio[i, s]
            if np.isfinite(r).any():
                k = int(np.nanargmax(r))
                state.update_mismatch(station, float(r[k]), float(m.orders[k]))
        alarm = state.measured_alarm()
        if alarm is not None:
            warn += 1
            if first is None:
                first = (i, alarm)
    if first is None:
        return [f'model mismatch: none (band {band.abs_deg:g} deg + {band.rel:.0%}, debounce {settings.debounce_cycles})']
    i, alarm = first
    return [f'model mismatch: WARN in {warn} of {ratio.shape[0]} cycles (band {band.abs_deg:g} deg + {band.rel:.0%}, '
            f'debounce {settings.debounce_cycles}); first at t={a.time_s[i]:.1f} s, '
            f'{a.results.speed_rpm[i]:.0f} r/min: {alarm.subject}']


def summary_text(a: Analysis, bag_path: Path) -> str:
    from tva_ros.apps.sweep import worst_loads
    lines = [f'{bag_path}: {len(a.time_s)} cycles, {a.time_s[-1]:.1f} s, '
             f'{a.results.speed_rpm.min():.0f} .. {a.results.speed_rpm.max():.0f} r/min',
             f'configuration: {a.config.source} ({a.config.variant})',
             f'analysed in {a.elapsed_s:.2f} s ({a.cycles_per_s:.0f} cycles/s)']
    if a.inputs.rejected:
        lines.append('rejected: ' + ', '.join(f'{k} {v}' for k, v in sorted(a.inputs.rejected.items())))
    if a.measured is not None:
        m = a.measured
        lines.append(f'measured: {int(m.present.any(axis=1).sum())} cycles with an encoder at '
                     f'{", ".join(m.stations)}; rms |measured - model| over orders '
                     f'{float(np.sqrt(np.nanmean(m.residual_amplitude_deg ** 2))):.4f} deg (measured.csv)')
        lines += mismatch_lines(a)
    lines += [f'note: {p}' for p in a.inputs.problems]
    lines += [f'first rejected [{k}]: {v}' for k, v in sorted(a.inputs.rejections.first.items())]
    lines.append('')
    lines.append(f'{"load":34s} {"worst":>10s} {"unit":4s} {"at r/min":>8s} {"limit":>9s} {"used":>6s}  verdict')
    for row in worst_loads(a.results):
        verdict = 'FAIL' if row['level'] == 'ERROR' else 'pass'
        lines.append(f'{row["name"]:34s} {row["value"]:10.4g} {row["unit"]:4s} {row["speed_rpm"]:8.0f} '
                     f'{row["limit"]:9.4g} {100 * row["utilisation"]:5.0f}%  {verdict}')
    first_error = np.flatnonzero(a.levels.max(axis=0) == int(Level.ERROR))
    if first_error.size:
        i = first_error[0]
        lines.append(f'\nfirst ERROR (debounced) at t={a.time_s[i]:.1f} s, {a.results.speed_rpm[i]:.0f} r/min')
    return '\n'.join(lines)


def run_analyze(bag_path: Path, out_dir: Path, config: EngineConfig, remap: dict[str, str] | None = None,
                plots: bool = True, results_bag: bool = True, encoders: list | None = None) -> Analysis:
    """The whole ``tva analyze``: analysis, results bag, tables, plots, summary.txt."""
    out_dir.mkdir(parents=True, exist_ok=True)
    a = analyze(bag_path, config, remap, progress=sys.stderr.isatty(), encoders=encoders)
    if results_bag:
        write_results_bag(a, out_dir)
    write_tables(a, out_dir)
    if plots:
        write_plots(a, out_dir)
    (out_dir / 'summary.txt').write_text(summary_text(a, bag_path) + '\n')
    return a
