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
from tva_ros.ros.messages import pressure_decoder
from tva_ros.condition.misfire import EVENT_COLUMNS
from tva_ros.condition.pipeline import (ConditionCycles, ConditionMonitor, ConditionSettings, slice_results,
                                        concat_conditions, solve_run)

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

    @property
    def rejected(self) -> dict[str, int]:
        return dict(self.rejections.counts)

    def reject(self, rejection: Rejection, t_ns: int, what: str) -> None:
        self.rejections.add(rejection, f'{what} at t={t_ns * 1e-9:.3f} s: {rejection.detail}')


def read_cycles(bag: BagReader, solver: Solver, remap: dict[str, str] | None = None,
                speed_timeout_s: float = DEFAULT_SPEED_TIMEOUT_S, speed_margin: float = DEFAULT_SPEED_MARGIN,
                keep_raw: bool = True) -> CycleInputs:
    """Pair every pressure message of a bag with its speed: ``InputPairing``, the live solver's rule.

    The stamps are the bag's log times (the recorder takes speed before pressure, so in a bag the
    pair keeps its order); the speed bound is the configuration's maximum x (1 + speed_margin).
    """
    cfg = solver.config
    out = CycleInputs()
    pairing = InputPairing(cfg.engine.speed_max_rpm * (1 + speed_margin), speed_timeout_s)
    wanted = {T.PRESSURE.name: T.PRESSURE.type, T.SPEED.name: T.SPEED.type}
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
            cycle = pairing.pressure(t_ns, pressure_decoder(msg, cfg.engine.cylinders), solver.validate_cycle)
            if isinstance(cycle, Rejection):
                out.reject(cycle, t_ns, 'pressure')
                continue
            out.time_ns.append(t_ns)
            out.speed_rpm.append(cycle.speed_rpm)
            out.pressure_bar.append(cycle.pressure_bar)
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
    condition: ConditionCycles | None = None    # per-cycle condition outputs (misfire, temperature, fatigue)
    monitor: ConditionMonitor | None = None     # the condition pipeline's state at the end of the run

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
            condition: ConditionSettings = ConditionSettings()) -> Analysis:
    """Read, pair and solve every cycle of a bag, and run the monitor's alarm logic over it."""
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        bag = open_bag(bag_path)
    solver = Solver(config)
    with bag:
        inputs = read_cycles(bag, solver, remap)
        if bag.truncated:
            inputs.problems.insert(0, f'{bag_path} is truncated (recording cut short): analysing what was recorded'
                                   + (f' ({caught[0].message})' if caught else ''))
    if not inputs.time_ns:
        why = inputs.problems + list(inputs.rejections.first.values())
        raise BagError(f'{bag_path}: no usable cycle: ' + ('; '.join(why) or 'no pressure messages'))
    monitor = ConditionMonitor(config, condition)
    if monitor.feedback is None:
        results, kept = solve_cycles(solver, inputs, progress)
        t_ns = np.asarray(inputs.time_ns)[kept]
        time_s = (t_ns - t_ns[0]) * 1e-9
        pressures = [inputs.pressure_bar[k] for k in kept]
        cond = feed_conditions(monitor, time_s, results, pressures)
    else:        # each cycle solved with the film at its modelled temperature, as the live node
        t_ns = np.asarray(inputs.time_ns)
        time_s = (t_ns - t_ns[0]) * 1e-9
        pressures = inputs.pressure_bar
        results, parts = solve_run(monitor, solver, time_s, np.asarray(inputs.speed_rpm), pressures, BATCH)
        cond = concat_conditions(parts)
    results.checks.extend(cond.checks)         # the damper temperature checks, as on /tva/checks live
    timeline = replay_alarms(solver, time_s, results.speed_rpm, results.checks, pressures, settings,
                             (cond.misfire_rate_per_1000, cond.imbalanced, cond.imbalance_loss), cond.model_film_C)
    return Analysis(config, solver, time_s, results, timeline, inputs, time.perf_counter() - t0, cond, monitor)


def feed_conditions(monitor: ConditionMonitor, time_s: NDArray, results: Results,
                    pressures: list[NDArray]) -> ConditionCycles:
    """Feed solved cycles to the condition pipeline in batches of one grid size, in cycle order."""
    parts, i = [], 0
    while i < len(time_s):
        j = i + 1
        while j < len(time_s) and j - i < BATCH and pressures[j].shape == pressures[i].shape:
            j += 1
        parts.append(monitor.update(time_s[i:j], results.speed_rpm[i:j], np.stack(pressures[i:j]),
                                    slice_results(results, i, j)))
        i = j
    return concat_conditions(parts)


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
    cond_msgs = None
    if a.condition is not None:
        from tva_ros.ros.condition_messages import ConditionMessages
        cond_msgs = ConditionMessages(a.monitor)
    t0_ns = a.inputs.time_ns[0] if a.inputs.time_ns else 0
    with BagWriter(path) as w:
        for t in T.INPUTS + T.SOLVER_OUTPUTS + (T.DIAGNOSTICS, T.ALARM):   # SOLVER_OUTPUTS: with the condition topics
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
            if cond_msgs is not None:
                for topic, msg in cond_msgs.cycle_messages(a.condition, i, a.results):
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
    paths = [out_dir / 'cycles.csv', out_dir / 'amplitudes.csv']
    if a.condition is not None:
        paths.append(write_events(a, out_dir / 'events.csv'))
    return paths


def write_events(a: Analysis, path: Path) -> Path:
    """events.csv: one row per condition event (misfire, imbalance on / off), in cycle order."""
    with open(path, 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(EVENT_COLUMNS)
        for e in a.condition.events:
            w.writerow([f'{e.time_s:.6f}', f'{e.speed_rpm:.2f}', e.kind, e.subject, f'{e.value:.6g}', e.unit,
                        e.message])
    return path


def condition_summary(a: Analysis) -> list[str]:
    """The summary's condition lines: misfires per cylinder, damper temperatures, fatigue."""
    if a.condition is None:
        return []
    c, m = a.condition, a.monitor
    d = m.misfire
    lines = ['', 'condition monitoring']
    counts = ', '.join(f'cylinder {q + 1} {int(n)}' for q, n in enumerate(d.misfires) if n)
    lines.append(f'misfire events: {int(d.misfires.sum())} in {d.cycles} cycles ({d.evaluated_cycles} evaluated)'
                 + (f': {counts}' if counts else ''))
    kinds = {}
    for e in c.events:
        kinds[e.kind] = kinds.get(e.kind, 0) + 1
    if kinds.get('imbalance'):
        lines.append(f'imbalance events: {kinds["imbalance"]}')
    for name, film in c.film_C.items():
        p = m.temperature.models[name].params
        lines.append(f'damper temperature [{name}]: {film[0]:.1f} -> {film[-1]:.1f} C, max {film.max():.1f} C '
                     f'(limit {p.max_temperature_C:.0f} C)')
    rep = m.fatigue_report()
    if rep is not None:
        lines.append(f'{"fatigue section":34s} {"damage":>10s} {"cycles":>8s} {"max tau_eq MPa":>15s} {"safety":>7s}')
        for s in rep.sections.values():
            lines.append(f'{s.section:34s} {s.damage:10.3g} {s.cycles:8.0f} {s.max_equivalent_MPa:15.4g} '
                         f'{s.safety_factor:7.2f}')
        lines.append(rep.describe())
    return lines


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
    out.append(plots.plot_alarm_timeline(a.time_s, a.results.speed_rpm, a.levels, out_dir / 'alarm_timeline.png',
                                         names=[c.name for c in a.results.checks]))
    return out


def summary_text(a: Analysis, bag_path: Path) -> str:
    from tva_ros.apps.sweep import worst_loads
    lines = [f'{bag_path}: {len(a.time_s)} cycles, {a.time_s[-1]:.1f} s, '
             f'{a.results.speed_rpm.min():.0f} .. {a.results.speed_rpm.max():.0f} r/min',
             f'configuration: {a.config.source} ({a.config.variant})',
             f'analysed in {a.elapsed_s:.2f} s ({a.cycles_per_s:.0f} cycles/s)']
    if a.inputs.rejected:
        lines.append('rejected: ' + ', '.join(f'{k} {v}' for k, v in sorted(a.inputs.rejected.items())))
    lines += [f'note: {p}' for p in a.inputs.problems]
    lines += [f'first rejected [{k}]: {v}' for k, v in sorted(a.inputs.rejections.first.items())]
    lines.append('')
    lines.append(f'{"load":34s} {"worst":>10s} {"unit":4s} {"at r/min":>8s} {"limit":>9s} {"used":>6s}  verdict')
    for row in worst_loads(a.results):
        verdict = 'FAIL' if row['level'] == 'ERROR' else 'pass'
        lines.append(f'{row["name"]:34s} {row["value"]:10.4g} {row["unit"]:4s} {row["speed_rpm"]:8.0f} '
                     f'{row["limit"]:9.4g} {100 * row["utilisation"]:5.0f}%  {verdict}')
    lines += condition_summary(a)
    first_error = np.flatnonzero(a.levels.max(axis=0) == int(Level.ERROR))
    if first_error.size:
        i = first_error[0]
        lines.append(f'\nfirst ERROR (debounced) at t={a.time_s[i]:.1f} s, {a.results.speed_rpm[i]:.0f} r/min')
    return '\n'.join(lines)


def run_analyze(bag_path: Path, out_dir: Path, config: EngineConfig, remap: dict[str, str] | None = None,
                plots: bool = True, results_bag: bool = True,
                condition: ConditionSettings = ConditionSettings()) -> Analysis:
    """The whole ``tva analyze``: analysis, results bag, tables, plots, summary.txt."""
    out_dir.mkdir(parents=True, exist_ok=True)
    a = analyze(bag_path, config, remap, progress=sys.stderr.isatty(), condition=condition)
    if results_bag:
        write_results_bag(a, out_dir)
    write_tables(a, out_dir)
    if plots:
        write_plots(a, out_dir)
    (out_dir / 'summary.txt').write_text(summary_text(a, bag_path) + '\n')
    return a
