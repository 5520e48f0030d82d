"""``tva analyze``: recompute a recorded run from its pressure and speed, as fast as possible.

No DDS in the loop: the bag is read with ``tva_ros.bags`` (rosbags), the cycles are solved in
batches by the same core as the live solver, and the results are written as the same messages
(``messages.cycle_messages``) into a results bag, with CSV tables, plots and a summary.

Streamed (issue 13): batch by batch (``BATCH`` cycles) read -> pair -> solve -> condition
pipeline -> alarm logic -> results bag, tables (``CycleTables``) and the run's aggregates
(``apps.run_summary.RunSummary``: what the summary, the plots and the fleet row need), so
``tva analyze`` keeps no per-cycle array. Two helper threads: the barred-range predictions of
a batch are computed while the previous batch is finished and the next one read and solved,
and the results bag's records are written (compressed) while the next batch is encoded.
"""
from __future__ import annotations

import csv
import math
import os
import sys
import time
import warnings
from collections import deque
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tva_ros.apps.run_summary import RunSummary
from tva_ros.bags import BagError, BagReader, BagWriter, PublicationOrder, RowRecords, open_bag
from tva_ros.condition.misfire import EVENT_COLUMNS
from tva_ros.condition.pipeline import (
    ConditionCycles,
    ConditionMonitor,
    ConditionSettings,
    concat_conditions,
    slice_conditions,
    slice_results,
    solve_run,
)
from tva_ros.core.config import EngineConfig
from tva_ros.core.limits import Level
from tva_ros.core.pipeline import Results, ResultsBuffer, Solver, concat_results
from tva_ros.monitoring.alarms import AlarmReplay, AlarmTimeline, MonitorSettings
from tva_ros.monitoring.pairing import (
    DEFAULT_SPEED_MARGIN,
    DEFAULT_SPEED_TIMEOUT_S,
    InputPairing,
    Rejection,
    Rejections,
)
from tva_ros.ros import topics as T
from tva_ros.ros.messages import encoder_decoder, pressure_decoder

BATCH = 256                      # cycles per batched solve
#: A batch goes through the alarm logic once the next LAG - 1 are solved: its predictions had
#: that long in the helper process or thread. The results bag's records keep their order: a
#: batch's input messages are written after the outputs of the batch two before (as with a lag
#: of one, the input messages of a batch before the outputs of the previous one).
LAG = 2


@dataclass
class CycleInputs:
    """What the pairing made of a bag: the paired cycles' stamps and speeds, the rejections.

    The pressures and raw messages are not kept: the bag is streamed in batches (``Batch``).
    """
    time_ns: list[int] = field(default_factory=list)
    speed_rpm: list[float] = field(default_factory=list)
    rejections: Rejections = field(default_factory=Rejections)
    problems: list[str] = field(default_factory=list)                 # notes on the bag as a whole
    encoders: list[dict] = field(default_factory=list)                # per cycle: topic -> EncoderCycle
    gaps: list[int] = field(default_factory=list)                     # per cycle: pressures rejected before it
    encoder_topics: list[str] = field(default_factory=list)           # the encoder topics read
    pressure_bar: list[NDArray] | None = None     # per cycle, only when asked for (tva calibrate fits from them)
    keep_cycles: bool = True      # False: the per-cycle lists stay empty (memory flat), first_ns and count only
    first_ns: int | None = None   # the first paired cycle's stamp
    count: int = 0                # paired cycles
    reordered: int = 0            # messages that arrived after one published later: paired in publication order

    @property
    def rejected(self) -> dict[str, int]:
        return dict(self.rejections.counts)

    def reject(self, rejection: Rejection, t_ns: int, what: str) -> None:
        """Count a rejection; ``t_ns`` is the message's log time (its time differences in the
        detail are in the pairing's clock: publish times where the bag has them)."""
        self.rejections.add(rejection, f'{what} at t={t_ns * 1e-9:.3f} s (log time): {rejection.detail}')


@dataclass
class Batch:
    """Up to ``BATCH`` paired cycles of a streamed bag, and the raw input messages read with them."""
    time_ns: list[int] = field(default_factory=list)
    speed_rpm: list[float] = field(default_factory=list)
    pressure_bar: list[NDArray] = field(default_factory=list)
    raw: list[tuple[str, int, bytes, int | None]] = field(default_factory=list)   # results bag: publish time last
    read: int = 0                      # input records taken from the stream for this batch
    skipped: list[int] = field(default_factory=list)   # of those, the undecodable ones (their positions)


def stream_cycles(bag: BagReader, solver: Solver, inputs: CycleInputs, remap: dict[str, str] | None = None,
                  speed_timeout_s: float = DEFAULT_SPEED_TIMEOUT_S, speed_margin: float = DEFAULT_SPEED_MARGIN,
                  keep_raw: bool = False, batch: int = BATCH, encoder_topics: list[str] | None = None
                  ) -> Iterator[Batch]:
    """Pair every pressure message of a bag with its speed (``InputPairing``, the live solver's
    rule) and yield the paired cycles in batches; rejections and problems go into ``inputs``, and
    so do the encoder cycles of ``encoder_topics`` (issue 11) that the bag has, paired with their
    cycles by the same rule (``inputs.encoders``: the measured channel needs the whole run).

    Pairing order and stamps are the live solver's: the publishers' source timestamps, which the
    recorder keeps as each message's publish time. Across topics the bag's log (arrival) order
    is not the publication order (the encoder of cycle n+1 can arrive before the pressure of
    cycle n), so the messages are read back in publish-time order (``PublicationOrder``, a
    bounded reorder) and paired on their publish times; a bag without publish times (rosbags,
    sqlite3) is paired in log-time order on its log times, as before. The cycles are stamped
    with their pressure's log time (the node clock, as the live results), and the rejection
    texts say "log time" for that stamp. The speed bound is the configuration's maximum x
    (1 + speed_margin).
    """
    cfg = solver.config
    pairing = InputPairing(cfg.engine.speed_max_rpm * (1 + speed_margin), speed_timeout_s)
    wanted = {T.PRESSURE.name: T.PRESSURE.type, T.SPEED.name: T.SPEED.type}
    clock = LogTimes()
    out = Batch()
    inverse = {new: old for old, new in (remap or {}).items()}
    present = [t for t in (encoder_topics or []) if t in bag.topics or inverse.get(t) in bag.topics]
    inputs.encoder_topics = present
    wanted.update({t: T.ENCODER.type for t in present})
    order = PublicationOrder()
    try:
        for topic, t_ns, pub_ns, msgtype, raw in input_records(bag, wanted, remap, order):
            stamp = t_ns if pub_ns is None else pub_ns     # the pairing's clock: the publishers', as live
            clock.add(topic, t_ns)
            out.read += 1
            try:                  # a damaged message costs that message only: counted, the rest goes on
                msg = bag.deserialize(raw, msgtype)
            except BagError as exc:
                inputs.reject(Rejection('undecodable', str(exc).split(': ', 1)[-1]), t_ns, topic)
                out.skipped.append(out.read - 1)
                continue
            if keep_raw:
                out.raw.append((topic, t_ns, raw, pub_ns))
            if topic == T.SPEED.name:
                rejection = pairing.speed(stamp, msg.data)
                if rejection is not None:
                    inputs.reject(rejection, t_ns, 'speed')
                continue
            if topic != T.PRESSURE.name:              # an encoder
                rejection = pairing.encoder(topic, stamp, encoder_decoder(msg))
                if rejection is not None:
                    inputs.reject(rejection, t_ns, topic)
                continue
            cycle = pairing.pressure(stamp, pressure_decoder(msg, cfg.engine.cylinders), solver.validate_cycle)
            for enc_topic, rejection in pairing.encoder_rejections:
                inputs.reject(rejection, t_ns, enc_topic)
            if isinstance(cycle, Rejection):
                inputs.reject(cycle, t_ns, 'pressure')
                continue
            if inputs.first_ns is None:
                inputs.first_ns = t_ns
            inputs.count += 1
            if inputs.keep_cycles:
                inputs.time_ns.append(t_ns)
                inputs.speed_rpm.append(cycle.speed_rpm)
                inputs.encoders.append(cycle.encoders)
                inputs.gaps.append(getattr(cycle, 'skipped', int(cycle.gap)))
            if inputs.pressure_bar is not None:
                inputs.pressure_bar.append(cycle.pressure_bar)
            out.time_ns.append(t_ns)
            out.speed_rpm.append(cycle.speed_rpm)
            out.pressure_bar.append(cycle.pressure_bar)
            if len(out.time_ns) >= batch:
                yield out
                out = Batch()
    except BagError as exc:
        inputs.problems.append(f'reading stopped early, analysing the part read so far: {exc}')
    if inputs.rejections.counts['undecodable']:
        inputs.problems.append(f'{inputs.rejections.counts["undecodable"]} message(s) could not be decoded (damaged '
                               f'bag): left out, the worst loads may be missing from those cycles')
    inputs.problems += clock.problems() + order.problems()
    inputs.reordered = order.inverted
    if out.time_ns or out.read:
        yield out


def input_records(bag: BagReader, wanted: dict[str, str], remap: dict[str, str] | None,
                  order: PublicationOrder | None = None) -> Iterator:
    """The input records ``stream_cycles`` pairs, in its order: (topic, log time, publish time,
    type, payload) of the ``wanted`` topics in publication order (``PublicationOrder``). The
    helper process reads the same records from its own reader to copy them into the results
    bag (``analyze_helper``: the batches' ``read`` and ``skipped`` say which)."""
    return (order or PublicationOrder())(bag.stamped_messages(list(wanted), remap, types=wanted))


LOG_TIME_JUMP_S = 5.0            # a gap in one topic's log times longer than this is reported


class LogTimes:
    """Log times per topic that go backwards or jump (a clock reset, a recorder restart, a gap).

    Seen in the order the messages are paired (one topic's log times keep their order in the
    publication order ``stream_cycles`` restores): an intact bag is read in log-time order (rosbags),
    where a clock set back cannot show (the two stretches interleave, and the pairing rejects
    what does not fit as out_of_order or speed_jump); a bag cut short is streamed as written.
    """

    def __init__(self, jump_s: float = LOG_TIME_JUMP_S):
        self.jump_ns = int(jump_s * 1e9)
        self.last: dict[str, int] = {}
        self.backwards: dict[str, list[float]] = {}     # topic -> [count, largest step back s, at s]
        self.jumps: dict[str, list[float]] = {}
        self.first_ns: int | None = None                # times in the notes count from the first message

    def add(self, topic: str, t_ns: int) -> None:
        if self.first_ns is None:
            self.first_ns = t_ns
        last = self.last.get(topic)
        self.last[topic] = t_ns
        if last is None:
            return
        step = t_ns - last
        for kind, hit in ((self.backwards, step < 0), (self.jumps, step > self.jump_ns)):
            if hit:
                entry = kind.setdefault(topic, [0, 0.0, 0.0])
                entry[0] += 1
                if abs(step) * 1e-9 > entry[1]:
                    entry[1], entry[2] = abs(step) * 1e-9, (t_ns - self.first_ns) * 1e-9

    def problems(self) -> list[str]:
        out = [f'{topic}: log time went backwards {n:.0f} time(s), by up to {s:.3f} s (at t={t:.3f} s)'
               for topic, (n, s, t) in sorted(self.backwards.items())]
        out += [f'{topic}: log time jumped {n:.0f} time(s) by more than {self.jump_ns * 1e-9:g} s, up to {s:.1f} s '
                f'(at t={t:.3f} s)' for topic, (n, s, t) in sorted(self.jumps.items())]
        return out


@dataclass
class Analysis:
    """A finished analysis. ``summary`` has what the tables, plots, summary and fleet row need;
    ``time_s``, ``results``, ``condition`` and the timeline's levels are the per-cycle arrays,
    kept only with ``analyze(keep_cycles=True)`` (the default; ``tva analyze`` keeps none)."""
    config: EngineConfig
    solver: Solver
    time_s: NDArray | None
    results: Results | None
    timeline: AlarmTimeline     # the monitor's levels and alarms over the run (its own code)
    inputs: CycleInputs
    elapsed_s: float
    bag_path: Path | None = None
    timings: dict[str, float] = field(default_factory=dict)   # seconds per stage (wall)
    condition: ConditionCycles | None = None    # per-cycle condition outputs (misfire, temperature, fatigue)
    monitor: ConditionMonitor | None = None     # the condition pipeline's state at the end of the run
    measured: object = None     # measurement.channel.Measured at the encoders' stations, or None (no encoder)
    remap: dict[str, str] | None = None         # the topic remapping the bag was read with
    summary: RunSummary = field(default_factory=RunSummary)   # the run's aggregates (always)
    events: list = field(default_factory=list)  # the condition events (misfire, imbalance), in order
    cpu_timings: dict[str, float] = field(default_factory=dict)   # CPU seconds of the main thread per stage
    measured_alarms: object = None   # monitoring.measured.MeasuredReplay: model_mismatch / damper_health per cycle
    alarm_rows: list = field(default_factory=list)   # (time_s, speed_rpm, Alarm) at every alarm change (alarms.csv)
    helper_peak_rss_mb: float | None = None   # run_analyze's helper process (apps.analyze_helper), if one ran

    @property
    def levels(self) -> NDArray:
        """(checks, cycles) debounced monitor levels."""
        return self.timeline.levels

    @property
    def cycles_per_s(self) -> float:
        return self.summary.cycles / self.elapsed_s if self.elapsed_s > 0 else math.inf


def stack_pressures(pressure_bar: list[NDArray]) -> NDArray | list[NDArray]:
    """The batch's pressures as one (S, n_cyl, N) array when they share a grid size (stacked once
    for the solve and the condition pipeline), else the list as it is."""
    shape = pressure_bar[0].shape if pressure_bar else None
    if shape is not None and all(p.shape == shape for p in pressure_bar):
        return np.stack(pressure_bar)
    return pressure_bar


def solve_batch(solver: Solver, speed_rpm: NDArray, pressure_bar: list[NDArray] | NDArray) -> Results:
    """Batched solve of paired (already validated) cycles, in cycle order (one solve per grid size);
    ``pressure_bar`` a list of (n_cyl, N) or one stacked (S, n_cyl, N) array."""
    if isinstance(pressure_bar, np.ndarray):
        return solver.solve(speed_rpm, pressure_bar, validated=True)
    by_size: dict[int, list[int]] = {}
    for i, p in enumerate(pressure_bar):                 # a batch needs one grid size
        by_size.setdefault(p.shape[1], []).append(i)
    if len(by_size) == 1:
        return solver.solve(speed_rpm, np.stack(pressure_bar), validated=True)
    parts, kept = [], []
    for group in by_size.values():
        parts.append(solver.solve(speed_rpm[group], np.stack([pressure_bar[i] for i in group]), validated=True))
        kept.extend(group)
    return _take(concat_results(parts), np.argsort(kept, kind='stable'))


def _take(r: Results, idx: NDArray) -> Results:
    """Results reordered by cycle index (batches by grid size can interleave)."""
    if np.array_equal(idx, np.arange(len(idx))):
        return r
    return concat_results([r.cycle(int(i)) for i in idx])


class _Clock:
    """Seconds spent per stage, summed over the batches: wall time (``spent``) and the CPU time of
    the calling thread (``cpu``: on a loaded machine the wall time shows the load, the CPU time the
    work; the threads of the results bag's writes and the helper's pipe sends are not in it, so a
    stage's CPU is its own, not what another thread did meanwhile)."""

    def __init__(self) -> None:
        self.spent: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self._t = time.perf_counter()
        self._c = time.thread_time()

    def lap(self, stage: str) -> None:
        now, cpu = time.perf_counter(), time.thread_time()
        self.spent[stage] = self.spent.get(stage, 0.0) + now - self._t
        self.cpu[stage] = self.cpu.get(stage, 0.0) + cpu - self._c
        self._t, self._c = now, cpu


def analyze(bag_path: Path, config: EngineConfig, remap: dict[str, str] | None = None,
            progress: bool = False, settings: MonitorSettings = MonitorSettings(),
            results_bag: Path | None = None, condition: ConditionSettings = ConditionSettings(),
            encoders: list | None = None, keep_pressure: bool = False, keep_cycles: bool = True,
            sinks: Sequence[BatchSink] = (), pitch: dict | None = None, measured_settings=None,
            calibration=None, helper=None, defer_close: list | None = None) -> Analysis:
    """Read, pair and solve every cycle of a bag, and run the condition pipeline, the measured
    channel and the monitor's alarm logic over it.

    The bag is streamed: each batch is solved, fed to the condition pipeline and the alarm logic
    as it is read, accumulated into ``Analysis.summary`` (``RunSummary``: what the summary, the
    plots and the fleet row need), handed to ``sinks`` (``BatchSink``: the tables of ``tva
    analyze``) and, with ``results_bag`` (a directory to create), written out with the recomputed
    outputs. ``keep_cycles`` (default): the per-cycle results, times, condition outputs and levels
    are kept as well (``Analysis.results`` ...); without, memory holds none of them (flat in the
    length of the bag). ``encoders`` (``measurement.channel.EncoderSpec``; default
    ``/engine/crank_encoder`` at the measurement station): those in the bag are measured
    (``Analysis.measured``), as the solver node does live; a bag with an encoder keeps its cycles
    whatever ``keep_cycles`` says (measured.csv, the measured alarms' statuses), and its results
    bag is written after the run.
    ``keep_pressure``: keep every cycle's pressure in ``inputs.pressure_bar`` (memory grows with
    the run; ``tva calibrate`` fits from them). ``pitch``: encoder topic -> wheel calibration
    (``measurement.wheel``, ``--pitch-file``), applied by ``MeasuredChannel`` as live. The measured
    channel is processed part by part as the bag streams (the speed rate carried across the parts);
    its alarms (model_mismatch, damper_health) are the live monitor's (``monitoring.measured``,
    ``measured_settings``) with the solver node's live calibration replayed
    (``measurement.channel.CalibrationSettings``, ``calibration``), in the one alarm timeline.
    ``defer_close`` (a list): a results bag written by this process is not closed here once
    the analysis succeeded: its ``close`` is appended, for the caller to call (``run_analyze``:
    while the helper draws the plots; its writes and metadata take a few tenths of a second).
    ``helper`` (``apps.analyze_helper.Helper``, not started): the barred-range predictions with
    the envelope's advice (and the outputs of ``HELPER_OUTPUTS``) are done by that second
    process, started here (its outputs finished at the end, the process left to the caller's
    ``Helper.close``: it draws plots too); None: in threads of this one.
    """
    from tva_ros.measurement.channel import CalibrationSettings, MeasuredChannel, concat_measured
    from tva_ros.monitoring.measured import MeasuredCycles
    channel = MeasuredChannel(config, encoders, pitch=pitch)
    meas_channel, meas_parts, carry = None, [], {}
    alarm_rows: list = []
    t0 = time.perf_counter()
    clock = _Clock()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        bag = open_bag(bag_path)
    solver = Solver(config)
    inputs = CycleInputs(pressure_bar=[] if keep_pressure else None)
    parts: ResultsBuffer | None = None
    monitor = ConditionMonitor(config, condition)
    cond_parts: list[ConditionCycles] = []
    summary = RunSummary(near_speed_rpm=damper_critical_speed(solver))
    events: list = []
    alarm_carry = _AlarmLevels()
    measuring = False          # the bag has an encoder topic: the results bag is written after the run
    writer = None
    bar = None
    pending: deque = deque()   # (batch number, the solved batch waiting for its predictions), at most LAG
    read = 0                   # batches read
    if helper is not None:     # forked before any thread of this process exists
        helper.start(solver, monitor, settings)
    predictor = ThreadPoolExecutor(1, thread_name_prefix='tva-predict')
    advisor = None
    bag_changes = 0            # alarm changes sent to the helper's results bag so far
    streamed = False           # the whole bag went through: the results bag may be closed later
    if progress:
        from tqdm import tqdm
        bar = tqdm(desc='analyze', unit='cycle')
    try:
        with bag:
            renamed = {(remap or {}).get(k, k) for k in bag.topics}
            measuring = any(topic in renamed for topic in channel.topics)
            keep = keep_cycles or measuring
            inputs.keep_cycles = keep
            replay = AlarmReplay(solver, settings, keep_levels=keep)
            if keep:
                wanted = {k for k in bag.topics if (remap or {}).get(k, k) == T.PRESSURE.name}
                parts = ResultsBuffer(sum(bag.message_counts.get(k, 0) for k in wanted))
            from tva_ros.apps.analyze_helper import HELPER_OUTPUTS
            to_helper = helper is not None and results_bag is not None and not measuring \
                and HELPER_OUTPUTS['results bag']
            if to_helper:              # the helper copies the inputs from its own reader of the bag
                helper.results_bag(results_bag, (bag_path, remap, {T.PRESSURE.name: T.PRESSURE.type,
                                                                   T.SPEED.name: T.SPEED.type}))
            elif results_bag is not None and not measuring:      # encoded here; written here or by the helper
                remote = helper.bag_writes(results_bag) if helper is not None and HELPER_OUTPUTS['bag writes'] \
                    else None
                writer = ResultsBagWriter(results_bag, solver, monitor, bag=remote)
            advisor = replay.advisor() if helper is None else None

            def finish(b: Batch, t_ns: NDArray, time_s: NDArray, r: Results, cond: ConditionCycles, future,
                       mc) -> None:
                """A solved batch through the alarm logic into the results bag, summary and sinks."""
                nonlocal bag_changes
                first = replay.cycles
                seen = len(replay.changes)
                advised = future.result() if helper is None else helper.advised()
                clock.lap('alarms')
                levels = replay.feed(time_s, r.speed_rpm, r.checks, b.pressure_bar,
                                     (cond.misfire_rate_per_1000, cond.imbalanced, cond.imbalance_loss),
                                     cond.model_film_C, mc, advised=advised)
                alarm_rows.extend((float(time_s[i - first]), float(r.speed_rpm[i - first]), alarm)
                                  for i, alarm, _ in replay.changes[seen:])
                strips = None
                if replay.measured is not None:       # the measured channel's strips of the timeline
                    strips = (replay.measured.names, replay.measured.levels_of(first, first + len(t_ns)))
                clock.lap('alarms')
                if writer is not None:
                    writer.cycles(r, t_ns, levels, replay.changes, cond)
                    clock.lap('results bag')
                alarm_levels = alarm_carry.levels(replay.changes, first, len(t_ns))
                batch = SolvedBatch(first, time_s, t_ns, r, levels, alarm_levels, cond, solver.elastic_amplitude_deg(r))
                if helper is not None and (to_helper or helper.has_tables):    # its results bag, tables
                    helper.cycles(batch, replay.changes[bag_changes:])
                    bag_changes = len(replay.changes)
                    clock.lap('results bag')
                summary.add(batch.time_s, r, levels, batch.alarm_levels, {'elastic_deg': batch.elastic_deg},
                            cond.film_C, strips=strips)
                events.extend(cond.events)
                clock.lap('summary')
                for sink in sinks:
                    sink.add(batch)
                clock.lap('tables')
                if keep:
                    parts.add(r)
                    cond_parts.append(cond)
            clock.lap('open')
            for b in stream_cycles(bag, solver, inputs, remap, keep_raw=writer is not None,
                                   encoder_topics=channel.topics):
                clock.lap('read')
                number, read = read, read + 1

                def write_inputs(b: Batch = b, number: int = number) -> None:
                    """The batch's input messages, after the outputs of the batch two before."""
                    while pending and pending[0][0] <= number - 2:
                        finish(*pending.popleft()[1])
                    if writer is not None:
                        writer.inputs(b.raw)
                        clock.lap('results bag')
                    elif to_helper:
                        helper.inputs(b.read, b.skipped)
                        clock.lap('results bag')
                if not b.time_ns:
                    write_inputs()
                    continue
                speeds = np.asarray(b.speed_rpm)
                t_ns = np.asarray(b.time_ns, dtype=np.int64)
                time_s = (t_ns - inputs.first_ns) * 1e-9
                if monitor.feedback is None:
                    stacked = stack_pressures(b.pressure_bar)
                    r = solve_batch(solver, speeds, stacked)
                    clock.lap('solve')
                    cond = feed_conditions(monitor, time_s, r, stacked)
                    stacked = None
                else:    # each cycle solved with the film at its modelled temperature, as the live node
                    r, cond_batches = solve_run(monitor, solver, time_s, speeds, b.pressure_bar, BATCH)
                    cond = concat_conditions(cond_batches)
                r.checks.extend(cond.checks)        # the damper temperature checks, as on /tva/checks live
                clock.lap('condition')
                mc = None
                if inputs.encoder_topics:           # the measured channel, part by part as the stream goes
                    if meas_channel is None:
                        specs = [s for s in channel.specs if s.topic in inputs.encoder_topics]
                        wheels = {t: w for t, w in channel.wheel_files.items() if t in inputs.encoder_topics}
                        meas_channel = MeasuredChannel(config, specs, pitch=wheels)
                        replay.measure([s.station for s in specs], measured_settings,
                                       (calibration or CalibrationSettings()).live(config, specs[0].station))
                    n = len(b.time_ns)
                    m_b, rejected = meas_channel.process_batch(inputs.encoders[-n:], r, inputs.gaps[-n:], carry)
                    for j, topic, why in rejected:
                        reason = 'encoder_cycle' if 'another cycle' in why else 'encoder'
                        inputs.reject(Rejection(reason, why), int(t_ns[j]), topic)
                    meas_parts.append(m_b)
                    mc = MeasuredCycles(m_b, r.speed_rpm, b.pressure_bar)
                    clock.lap('measured')
                # the barred-range predictions of this batch (with the envelope's advice) in the
                # helper process or thread while this one finishes the previous batch and reads
                # and solves the next
                due = replay.schedule(time_s)
                if helper is None:
                    future = predictor.submit(advisor.chunk, time_s, r.speed_rpm, due, b.pressure_bar,
                                              cond.model_film_C)
                else:
                    helper.predict(time_s, r.speed_rpm, due, b.pressure_bar, cond.model_film_C)
                    future = None
                pending.append((number, (b, t_ns, time_s, r, cond, future, mc)))
                while len(pending) > LAG:
                    finish(*pending.popleft()[1])
                write_inputs()
                if bar is not None:
                    bar.update(len(b.time_ns))
            while pending:
                finish(*pending.popleft()[1])
            if bag.truncated:
                inputs.problems.insert(0, f'{bag_path} is truncated (recording cut short): analysing what was '
                                       'recorded' + (f' ({caught[0].message})' if caught else ''))
        if not inputs.count:
            why = inputs.problems + list(inputs.rejections.first.values())
            raise BagError(f'{bag_path}: no usable cycle: ' + ('; '.join(why) or 'no pressure messages'))
        streamed = True
    finally:
        predictor.shutdown(wait=True, cancel_futures=True)
        if bar is not None:
            bar.close()
        if writer is not None and defer_close is not None and streamed:
            defer_close.append(writer.close)
        elif writer is not None:
            writer.close(ok=inputs.count > 0)
            clock.lap('results bag')
        if helper is not None and defer_close is not None and streamed:
            defer_close.append(helper.finish_outputs)      # after the plot jobs: they start first there
        elif helper is not None:
            helper.finish_outputs(ok=inputs.count > 0)
    results = time_s = None
    if keep:
        results = parts.results()
        t_ns = np.asarray(inputs.time_ns, dtype=np.int64)
        time_s = (t_ns - t_ns[0]) * 1e-9
    inputs.problems += [f'wheel calibration {getattr(w, "source", "") or "given"} not used: the bag has no {t}'
                        for t, w in channel.wheel_files.items() if t not in inputs.encoder_topics]
    measured = concat_measured(meas_parts) if meas_parts and any(inputs.encoders) else None
    if measured is not None:
        inputs.problems += replay.measured.problems
    a = Analysis(config, solver, time_s, results, replay.timeline(), inputs, time.perf_counter() - t0,
                 Path(bag_path), clock.spent, concat_conditions(cond_parts) if keep else None, monitor, measured, remap,
                 summary, events, clock.cpu, replay.measured if measured is not None else None, alarm_rows)
    if results_bag is not None and measuring:
        _write_results_bag(a, results_bag)
        clock.lap('results bag')
        a.elapsed_s = time.perf_counter() - t0
    return a


@dataclass
class SolvedBatch:
    """One streamed batch of solved cycles, as the sinks of ``analyze`` get it."""
    first: int                      # index of its first cycle in the run
    time_s: NDArray                 # (S,) s from the run's first cycle
    time_ns: NDArray                # (S,) the bag's stamps
    results: Results                # the condition pipeline's checks included
    levels: NDArray                 # (checks, S) debounced monitor levels
    alarm_levels: NDArray           # (S,) the alarm's level (approach warnings included)
    condition: ConditionCycles
    elastic_deg: NDArray            # (S, 24) the measurement station's elastic order amplitudes


class BatchSink:
    """What ``analyze`` hands each solved batch to (``CycleTables``)."""

    def add(self, batch: SolvedBatch) -> None:     # pragma: no cover - interface
        raise NotImplementedError


class _AlarmLevels:
    """The alarm's level per cycle of consecutive batches, from the alarm changes so far
    (``AlarmTimeline.alarm_levels`` of the whole run, batch by batch)."""

    def __init__(self) -> None:
        self.level = 0
        self.seen = 0          # changes consumed

    def levels(self, changes: list, first: int, n: int) -> NDArray:
        out = np.empty(n, dtype=int)
        start = 0
        for i, alarm, _ in changes[self.seen:]:
            k = i - first
            out[start:k] = self.level
            self.level, start = int(alarm.level), max(k, 0)
        out[start:] = self.level
        self.seen = len(changes)
        return out


def damper_critical_speed(solver: Solver) -> float | None:
    """The critical speed of the lowest main order on mode I (the damper's mode) inside the
    engine's range, or None: where the fleet compares the damper power run after run."""
    from tva_ros.core.excitation import main_orders
    e = solver.config.engine
    main = main_orders(e.cylinders, e.strokes)
    crit = [c for c in solver.critical_speeds
            if c.mode == 1 and any(np.isclose(c.order, k) for k in main)
            and e.speed_min_rpm <= c.speed_rpm <= e.speed_max_rpm]
    return min(crit, key=lambda c: c.order).speed_rpm if crit else None


def feed_conditions(monitor: ConditionMonitor, time_s: NDArray, results: Results,
                    pressures: list[NDArray] | NDArray) -> ConditionCycles:
    """Feed solved cycles to the condition pipeline in batches of one grid size, in cycle order;
    ``pressures`` a list of (n_cyl, N) or one stacked (S, n_cyl, N) array (its slices passed on)."""
    stacked = isinstance(pressures, np.ndarray)
    parts, i = [], 0
    while i < len(time_s):
        j = i + 1
        while j < len(time_s) and j - i < BATCH and (stacked or pressures[j].shape == pressures[i].shape):
            j += 1
        parts.append(monitor.update(time_s[i:j], results.speed_rpm[i:j],
                                    pressures[i:j] if stacked else np.stack(pressures[i:j]),
                                    slice_results(results, i, j)))
        i = j
    return concat_conditions(parts)



# ------------------------------------------------------------------------- outputs

def write_records(bag, item: list | RowRecords) -> None:
    """Records of the results bag into ``bag`` (``bags.BagWriter``): a list as ``write_many``
    takes it, or ``RowRecords`` (``write_rows``); in its writer thread, or in the helper."""
    if isinstance(item, RowRecords):
        bag.write_rows(item)
    else:
        bag.write_many(item)


class ResultsBagWriter:
    """The results bag, written as the analysis goes: the inputs as recorded, the solver outputs
    and diagnostics recomputed, the monitor's alarm at every change (the live topics)."""

    def __init__(self, path: Path, solver: Solver, monitor: ConditionMonitor | None = None,
                 encoder_topics: Sequence[str] = (), measured_stations: Sequence[str] | None = None,
                 bag=None):
        """``bag``: where the records go instead of a ``BagWriter`` of this process
        (``analyze_helper.RemoteBag``: the helper process compresses and writes them)."""
        from tva_ros.ros.condition_messages import ConditionMessages
        from tva_ros.ros.messages import BatchEncoder, MeasuredMessages, ResultMessages
        if (path / 'metadata.yaml').exists():          # a previous analysis: replace it
            import shutil
            shutil.rmtree(path)
        self.path = path
        self.solver = solver
        self.msgs = ResultMessages(solver)
        self.encoder = BatchEncoder(self.msgs)
        self.cond_msgs = ConditionMessages(monitor) if monitor is not None else None
        self._remote = bag is not None
        self._bag = BagWriter(path) if bag is None else bag
        self._bag.__enter__()
        self._w = self._bag
        for t in T.INPUTS + T.SOLVER_OUTPUTS + (T.DIAGNOSTICS, T.ALARM):   # SOLVER_OUTPUTS: with the condition topics
            self._w.add_topic(t.name, t.type, t.qos)
        for topic in encoder_topics:                   # an encoder on another topic (a flywheel one)
            if topic not in {t.name for t in T.INPUTS}:
                self._w.add_topic(topic, T.ENCODER.type, T.ENCODER.qos)
        self.measured_msgs = None
        if measured_stations is not None:
            self.measured_msgs = MeasuredMessages(list(measured_stations))
            for t in T.MEASURED_OUTPUTS:               # /tva/calibration: the live refits, replayed
                self._w.add_topic(t.name, t.type, t.qos)
        self._cycles = 0
        self._changes = 0                    # alarm changes written so far
        self._next_diag = -math.inf
        self._last_levels: NDArray | None = None
        self.measured_alarms = None        # monitoring.measured.MeasuredReplay: its statuses join /diagnostics
        self._ma_changed: NDArray | None = None
        from tva_ros.apps.analyze_helper import OrderedWorker
        # the topics are added: the records go to a thread of their own (compression, writes),
        # or to the helper process
        self._w = self._bag if self._remote else OrderedWorker(self._write, 'tva-results-bag', 2)

    def _write(self, item: list | RowRecords) -> None:
        """In the writer thread: ``write_records``."""
        write_records(self._bag, item)

    def inputs(self, raw: list[tuple[str, int, bytes, int | None]]) -> None:
        self._w.put(raw)

    def cycles(self, r: Results, t_ns: NDArray, levels: NDArray,
               changes: list[tuple[int, object, list]], cond: ConditionCycles | None = None,
               measured=None) -> None:
        """The next cycles' outputs: results ``r``, stamps (ns), (checks, n) levels; ``changes``:
        the alarm changes so far (cycle index over the run, alarm, barred ranges); ``cond``: these
        cycles' condition outputs (their topics); ``measured``: their ``Measured`` (issue 11)."""
        from tva_ros.ros.diagnostics import (alarm_fields, check_fields, diagnostic_array_cdr, measured_fields,
                                             status_cdr)
        from tva_ros.ros.messages import cdr_bytes
        ma = self.measured_alarms
        if ma is not None and self._ma_changed is None:
            self._ma_changed = ma.changed
        ma_changed = self._ma_changed
        msgs = self.msgs
        if self._cycles == 0:
            self._w.put([(T.MODES.name, int(t_ns[0]), cdr_bytes(msgs.modes())),
                         (T.CRITICAL.name, int(t_ns[0]), cdr_bytes(msgs.critical_speeds()))])
        alarms = {i: (alarm, barred) for i, alarm, barred in changes[self._changes:]}
        self._changes = len(changes)
        rows = self.encoder.rows(r, t_ns)            # cycle_messages' bytes, the whole batch at once
        extras: dict[int, list[tuple[str, bytes]]] = {}
        if cond is not None and self.cond_msgs is not None:
            cond_rows, extras = condition_rows(self.cond_msgs, cond, r)
            rows += cond_rows
        # the checks' columns and speeds as Python floats, for /diagnostics (float() of each element)
        checks = [(c.name, c.value.tolist(), c.warn.tolist(), c.error.tolist()) for c in r.checks]
        speeds = r.speed_rpm.tolist()
        # the cycles whose /diagnostics is due: a level changed or a second since the last one
        changed = np.zeros(len(t_ns), dtype=bool)
        if len(t_ns):
            prev = self._last_levels if self._last_levels is not None else levels[:, 0]
            changed = np.any(levels != np.concatenate([prev[:, None], levels[:, :-1]], axis=1), axis=0)
            if self._last_levels is None:
                changed[0] = False
            if ma_changed is not None:
                changed |= ma_changed[self._cycles:self._cycles + len(t_ns)]
        for j, t in enumerate(t_ns.tolist()):
            i = self._cycles + j
            more = extras.setdefault(j, [])
            if measured is not None and self.measured_msgs is not None and measured.present[j].any():
                more += [(topic, cdr_bytes(msg)) for topic, msg in self.measured_msgs.messages(measured.cycle(j))]
            if ma is not None and self.measured_msgs is not None and i in ma.fits:
                more.append((T.CALIBRATION.name, cdr_bytes(self.measured_msgs.calibration(ma.fits[i]))))
            if t >= self._next_diag or changed[j]:
                # the DiagnosticArray of check_status (and diagnostic_status) messages, encoded
                # from their fields (byte-equal but for rclpy's uninitialised padding, tested)
                statuses = [check_fields(name, Level(int(v)), value[j], warn[j], error[j], speeds[j])
                            for (name, value, warn, error), v in zip(checks, levels[:, j].tolist())]
                if ma is not None:          # the monitor's measured statuses, as live after the checks'
                    statuses += [measured_fields(st) for st in ma.statuses_at(i)]
                more.append((T.DIAGNOSTICS.name, diagnostic_array_cdr(t, statuses)))
                self._next_diag = t + 1_000_000_000
            if i in alarms:
                alarm, barred = alarms[i]
                more.append((T.ALARM.name, status_cdr(alarm_fields(alarm, barred, speed_rpm=speeds[j]))))
            if not more:
                del extras[j]
        if len(t_ns):
            self._last_levels = levels[:, -1]
        self._w.put(RowRecords(t_ns, [topic for topic, _ in rows], [data for _, data in rows], extras))
        self._cycles += len(t_ns)

    def close(self, ok: bool = True) -> None:
        """Finish the bag; ``ok=False`` (nothing analysed): remove it."""
        try:
            self._w.join()
        finally:
            self._bag.__exit__(None, None, None)
        if not ok and not self._remote:           # a remote bag: removed by the helper
            import shutil
            shutil.rmtree(self.path, ignore_errors=True)


def condition_rows(cm, c: ConditionCycles, r: Results
                   ) -> tuple[list[tuple[str, NDArray]], dict[int, list[tuple[str, bytes]]]]:
    """The CDR bytes of ``ConditionMessages.cycle_messages`` (``cm``) for every cycle of ``c``, the
    whole batch at once: the per-cycle arrays (imep, damper temperature) as (topic, (S, n) uint8)
    rows, one numpy payload per topic after the bytes of the first cycle's message before its
    data; the fatigue reports (some cycles only) as {cycle: [(topic, bytes)]} (byte-equal, tested)."""
    from tva_ros.ros.messages import cdr_bytes
    size = c.model_film_C.shape[0]
    imep = np.stack([c.net_imep_bar, c.gross_imep_bar, c.relative_imep, c.misfire.astype(float),
                     c.misfire_rate_per_1000, c.imbalance_loss, c.imbalanced.astype(float)], axis=-1)
    temp = np.stack([np.stack([c.film_C[e], c.body_C[e], np.asarray(r.damper_power_W[e], dtype=float),
                               np.full(size, m), c.model_film_C], axis=-1)
                     for e, m in zip(cm.elements, cm._max_C)], axis=1) if cm.elements else np.zeros((size, 0))
    first = cm.cycle_messages(c, 0, r)
    rows = []
    for (topic, msg), data in zip(first[:2], (imep, temp)):
        raw = cdr_bytes(msg)
        head = np.frombuffer(raw[:len(raw) - 8 * len(msg.data)], dtype=np.uint8)
        body = np.ascontiguousarray(data, dtype='<f8').reshape(size, -1).view(np.uint8)
        out = np.empty((size, head.size + body.shape[1]), dtype=np.uint8)
        out[:, :head.size] = head
        out[:, head.size:] = body
        rows.append((topic, out))
    extras: dict[int, list[tuple[str, bytes]]] = {}
    for k, rep in c.fatigue:
        extras.setdefault(k, []).append((T.FATIGUE.name, cdr_bytes(cm.fatigue(rep))))
    return rows, extras


def condition_bytes(cm, c: ConditionCycles, r: Results) -> list[list[tuple[str, bytes]]]:
    """For every cycle of ``c``: the CDR bytes of ``ConditionMessages.cycle_messages`` (``cm``),
    in its order (``condition_rows`` per cycle)."""
    rows, extras = condition_rows(cm, c, r)
    return [[(topic, data[j].tobytes()) for topic, data in rows] + extras.get(j, [])
            for j in range(c.model_film_C.shape[0])]


def write_results_bag(a: Analysis, out_dir: Path) -> Path:
    """The results bag of a finished analysis, ``out_dir/results_bag``: a second streaming pass
    over its input bag."""
    return _write_results_bag(a, out_dir / 'results_bag')


def _write_results_bag(a: Analysis, path: Path) -> Path:
    m = a.measured
    w = ResultsBagWriter(path, a.solver, a.monitor, a.inputs.encoder_topics, m.stations if m is not None else None)
    w.measured_alarms = a.measured_alarms
    wanted = {T.PRESSURE.name: T.PRESSURE.type, T.SPEED.name: T.SPEED.type}
    wanted.update({topic: T.ENCODER.type for topic in a.inputs.encoder_topics})
    try:
        with open_bag(a.bag_path) as bag:
            chunk: list[tuple[str, int, bytes, int | None]] = []
            for topic, t_ns, pub_ns, _, raw in bag.stamped_messages(list(wanted), a.remap, types=wanted):
                chunk.append((topic, t_ns, raw, pub_ns))        # the inputs as recorded, publish times kept
                if len(chunk) >= 4 * BATCH:
                    w.inputs(chunk)
                    chunk = []
            w.inputs(chunk)
        t_ns = np.asarray(a.inputs.time_ns, dtype=np.int64)
        for start in range(0, len(t_ns), BATCH):
            sl = slice(start, start + BATCH)
            cond = None if a.condition is None else slice_conditions(a.condition, sl.start, sl.start + BATCH)
            w.cycles(a.results.cycles(sl), t_ns[sl], a.levels[:, sl], a.timeline.changes, cond,
                     None if m is None else m.rows(sl.start, sl.start + BATCH))
    finally:
        w.close()
    return path


class CycleTables(BatchSink):
    """cycles.csv and amplitudes.csv, written batch by batch as ``analyze`` streams (a sink):
    one row per solved cycle, nothing of the run kept."""

    def __init__(self, out_dir: Path, config: EngineConfig):
        self.paths = [out_dir / 'cycles.csv', out_dir / 'amplitudes.csv']
        self.config = config
        self._meas = config.index(config.measurement_station)
        self._files = [open(p, 'w', newline='') for p in self.paths]
        self._writers = [csv.writer(f) for f in self._files]
        self._header = False

    def add(self, batch: SolvedBatch) -> None:
        r, t = batch.results, batch.time_s
        cyc, amp_w = self._writers
        if not self._header:
            cyc.writerow(['time_s', 'speed_rpm'] + [c.name for c in r.checks] + [f'level[{c.name}]' for c in r.checks])
            amp_w.writerow(['time_s', 'speed_rpm'] + [f'order_{k:g}_deg[{self.config.measurement_station}]'
                                                      for k in r.orders])
            self._header = True
        names = np.array([Level(i).name for i in range(len(Level))], dtype=object)
        stamp = [f'{x:.6f}' for x in t.tolist()]
        speed = [f'{x:.2f}' for x in r.speed_rpm.tolist()]
        values = [[f'{v:.6g}' for v in c.value.tolist()] for c in r.checks]
        levels = names[np.asarray(batch.levels, dtype=int)].tolist()
        cyc.writerows([stamp[i], speed[i]] + [v[i] for v in values] + [lv[i] for lv in levels]
                      for i in range(len(stamp)))
        amp = r.amplitude_deg[:, :, self._meas].tolist()
        amp_w.writerows([stamp[i], speed[i]] + [f'{v:.6g}' for v in amp[i]] for i in range(len(stamp)))

    def close(self) -> None:
        for f in self._files:
            f.close()


def write_tables(a: Analysis, out_dir: Path) -> list[Path]:
    """cycles.csv and amplitudes.csv of an analysis that kept its cycles (``CycleTables`` streams
    them), events.csv and measured.csv."""
    tables = CycleTables(out_dir, a.config)
    try:
        r = a.results
        for start in range(0, len(a.time_s), BATCH):
            sl = slice(start, start + BATCH)
            tables.add(SolvedBatch(start, a.time_s[sl], np.zeros(0), r.cycles(sl), a.levels[:, sl], np.zeros(0),
                                   None, np.zeros(0)))
    finally:
        tables.close()
    return tables.paths + write_other_tables(a, out_dir)


def write_other_tables(a: Analysis, out_dir: Path) -> list[Path]:
    """alarms.csv, events.csv (with a condition pipeline) and measured.csv (with an encoder)."""
    paths = [write_alarms(a, out_dir / 'alarms.csv')]
    if a.monitor is not None:
        paths.append(write_events(a, out_dir / 'events.csv'))
    if a.measured is not None:
        paths.append(write_measured_csv(a, out_dir / 'measured.csv'))
    return paths


ALARM_COLUMNS = ('time_s', 'speed_rpm', 'level', 'kind', 'subject', 'message')


def write_alarms(a: Analysis, path: Path) -> Path:
    """alarms.csv: the monitor's alarm at every change (as /tva/alarm in the results bag: the checks,
    the approach warning, the condition and the measured alarms composed by the one ``AlarmState``)."""
    with open(path, 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(ALARM_COLUMNS)
        for t, speed, alarm in a.alarm_rows:
            w.writerow([f'{t:.6f}', f'{speed:.2f}', alarm.level.name, alarm.kind, alarm.subject, alarm.message])
    return path


def write_events(a: Analysis, path: Path) -> Path:
    """events.csv: one row per condition event (misfire, imbalance on / off) and per measured alarm
    change (model_mismatch, damper_health on / ``_cleared``, ``monitoring.measured.measured_events``),
    in time order."""
    from tva_ros.monitoring.measured import measured_events
    events = list(a.events)
    if a.measured_alarms is not None:
        events = sorted(events + measured_events(a.measured_alarms, a.time_s, a.results.speed_rpm),
                        key=lambda e: e.time_s)          # stable: condition events first at one time
    with open(path, 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(EVENT_COLUMNS)
        for e in events:
            w.writerow([f'{e.time_s:.6f}', f'{e.speed_rpm:.2f}', e.kind, e.subject, f'{e.value:.6g}', e.unit,
                        e.message])
    return path


def condition_summary(a: Analysis) -> list[str]:
    """The summary's condition lines: misfires per cylinder, damper temperatures, fatigue."""
    if a.monitor is None:
        return []
    m = a.monitor
    d = m.misfire
    lines = ['', 'condition monitoring']
    counts = ', '.join(f'cylinder {q + 1} {int(n)}' for q, n in enumerate(d.misfires) if n)
    lines.append(f'misfire events: {int(d.misfires.sum())} in {d.cycles} cycles ({d.evaluated_cycles} evaluated)'
                 + (f': {counts}' if counts else ''))
    kinds = {}
    for e in a.events:
        kinds[e.kind] = kinds.get(e.kind, 0) + 1
    if kinds.get('imbalance'):
        lines.append(f'imbalance events: {kinds["imbalance"]}')
    for name, (first, last, top) in a.summary.film_C.items():
        p = m.temperature.models[name].params
        lines.append(f'damper temperature [{name}]: {first:.1f} -> {last:.1f} C, max {top:.1f} C '
                     f'(limit {p.max_temperature_C:.0f} C)')
    rep = m.fatigue_report()
    if rep is not None:
        lines.append(f'{"fatigue section":34s} {"damage":>10s} {"cycles":>8s} {"max tau_eq MPa":>15s} {"safety":>7s}')
        for s in rep.sections.values():
            lines.append(f'{s.section:34s} {s.damage:10.3g} {s.cycles:8.0f} {s.max_equivalent_MPa:15.4g} '
                         f'{s.safety_factor:7.2f}')
        lines.append(rep.describe())
    return lines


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


def plot_jobs(a: Analysis) -> list[tuple[str, str, tuple, dict]]:
    """The plots of an analysis as (file name, function of ``apps.plots``, arguments, keywords),
    all of them picklable (the helper process draws some): the speed-bin envelope accumulated as
    the run streamed (``RunSummary``), so fast and legible at any length, and every worst value
    of the summary is a point of a plotted curve."""
    env, extra = a.summary.envelope.envelope()
    station = a.config.measurement_station
    tl = a.summary.timeline
    edges, cells = tl.cells()
    jobs = [('order_amplitudes.png', 'plot_order_amplitudes', (env, station),
             dict(critical_speeds=list(a.solver.critical_speeds), limit_deg=a.config.limits.order_amplitude_deg,
                  elastic_deg=extra['elastic_deg'])),
            ('order_map.png', 'plot_order_map', (env, station), dict(modes=list(a.solver.modes))),
            ('end_torques.png', 'plot_end_torques', (env,), {}),
            ('damper.png', 'plot_damper', (env,), {}),
            ('alarm_timeline.png', 'plot_alarm_runs', (tl.line(), edges, cells[1:]),
             dict(names=a.summary.check_names + a.summary.strip_names, alarm_levels=cells[0]))]
    if a.measured is not None and a.measured.present.any():
        jobs.append(('measured_orders.png', 'plot_measured_orders', (a.results.speed_rpm, a.measured),
                     dict(critical_speeds=list(a.solver.critical_speeds))))
    return jobs


def draw_plot(job: tuple[str, str, tuple, dict], out_dir: Path) -> None:
    """Draw one of ``plot_jobs`` into ``out_dir``."""
    from tva_ros.apps import plots
    name, func, args, kwargs = job
    getattr(plots, func)(*args, path=out_dir / name, **kwargs)


def write_plots(a: Analysis, out_dir: Path, workers: int = 1, helper=None, meanwhile=None) -> list[Path]:
    """The plots (``plot_jobs``); ``meanwhile``: called once the helper has its plots (before
    this process draws any), to overlap other work with them (``run_analyze``: the results bag's
    close, the other tables, the summary).

    ``helper`` (``apps.analyze_helper.Helper``, running): it draws the plots of
    ``helper_plots()`` (all of them by default, two at a time: its warm plot workers),
    and this process the others (then it imported matplotlib in a thread during the analysis:
    when it waited for the helper's predictions, ``Helper.split_plots``). With all of them
    there, this process never imports matplotlib (0.4 s of CPU) and spends the analysis on the
    analysis (measured, README "tva analyze, end to end").
    ``workers=2``: about half of the figures are drawn by a forked copy of this process at the
    same time (``draw_plots``; not the default without a helper: on this shared 2-core machine
    under a load of 2.5 it took 2.2 s against 1.6 s in one process, median of 6).
    """
    from tva_ros.apps.analyze_helper import helper_plots
    jobs = plot_jobs(a)
    env_damper = bool(jobs[0][2][0].damper_power_W)           # the envelope: no damper, no damper plot
    written = [out_dir / job[0] for job in jobs if job[0] != 'damper.png' or env_damper]
    if helper is not None:
        there = helper_plots([j[0] for j in jobs], split=helper.split_plots())
        helper.draw([j for j in jobs if j[0] in there], out_dir)
        if meanwhile is not None:
            meanwhile()
        for job in jobs:
            if job[0] not in there:
                draw_plot(job, out_dir)
        helper.drawn()
        return written
    if meanwhile is not None:
        meanwhile()
    draw_plots(jobs, out_dir, workers)
    return written


def draw_plots(jobs: list[tuple[str, str, tuple, dict]], out_dir: Path, workers: int = 1) -> None:
    """Draw plot jobs (``plot_jobs``); ``workers=2``: every second one in a forked copy of this
    process at the same time (matplotlib draws with the GIL held; the heap of a streamed
    analysis is small, so the fork is cheap): order map, damper (and measured) there."""
    forked = jobs[1::2] if workers >= 2 and len(jobs) > 1 and hasattr(os, 'fork') else []
    mine = [j for j in jobs if j[0] not in {f[0] for f in forked}]
    pid = os.fork() if forked else 0
    if forked and pid == 0:                          # the child: draw, and leave without cleanup
        code = 0
        try:
            for job in forked:
                draw_plot(job, out_dir)
        except BaseException:                        # noqa: BLE001 - reported through the exit code
            import traceback
            traceback.print_exc()
            code = 1
        finally:
            os._exit(code)
    try:
        for job in mine:
            draw_plot(job, out_dir)
    finally:
        if forked:
            _, status = os.waitpid(pid, 0)
    if forked and os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f'drawing {", ".join(j[0] for j in forked)} failed (see the error above)')


def mismatch_lines(a: Analysis) -> list[str]:
    """The summary's measured-alarm lines: when the live monitor's model_mismatch and damper_health
    (``monitoring.measured``, replayed in the alarm timeline) were raised, and for how many cycles."""
    ma = a.measured_alarms
    if ma is None:
        return []
    band, debounce = ma.monitor.band, ma.monitor.state.debounce
    lv, n = ma.levels, len(a.time_s)
    lines = []
    for j, (row, name) in enumerate(zip(lv, ma.names)):
        on = np.flatnonzero(row >= int(Level.WARN))
        mismatch = name.startswith('model_mismatch')
        what = ('model mismatch' + (f'[{ma.stations[j]}]' if len(ma.stations) > 1 else '') if mismatch
                else 'damper health')
        detail = f' (band {band.abs_deg:g} deg + {band.rel:.0%}, debounce {debounce})' if mismatch else ''
        if not on.size:
            lines.append(f'{what}: none{detail}')
            continue
        i = int(on[0])
        st = next(s for s in ma.statuses_at(i) if s.name == f'tva_monitor: {name}')
        subject = f'{ma.stations[j]}/{dict(st.values)["order"]}' if mismatch else st.message
        lines.append(f'{what}: {Level(int(row.max())).name} in {on.size} of {n} cycles{detail}; first at '
                     f't={a.time_s[i]:.1f} s, {a.results.speed_rpm[i]:.0f} r/min: {subject}')
    lines.append(f'live calibration replayed: {len(ma.calibrations)} refit(s)'
                 + (f', the last at t={a.time_s[ma.calibrations[-1][0]]:.1f} s' if ma.calibrations else ''))
    return lines


def summary_text(a: Analysis, bag_path: Path) -> str:
    sm = a.summary
    lines = [f'{bag_path}: {sm.cycles} cycles, {sm.duration_s:.1f} s, '
             f'{sm.speed_min_rpm:.0f} .. {sm.speed_max_rpm:.0f} r/min',
             f'configuration: {a.config.source} ({a.config.variant})',
             f'analysed in {a.elapsed_s:.2f} s ({a.cycles_per_s:.0f} cycles/s)']
    if a.inputs.reordered:
        lines.append(f'paired in publication order: {a.inputs.reordered} message(s) the recorder received after '
                     f'one published later (publish times)')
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
    for row in sm.worst.table():
        verdict = 'FAIL' if row['level'] == 'ERROR' else 'pass'
        lines.append(f'{row["name"]:34s} {row["value"]:10.4g} {row["unit"]:4s} {row["speed_rpm"]:8.0f} '
                     f'{row["limit"]:9.4g} {100 * row["utilisation"]:5.0f}%  {verdict}')
    lines += condition_summary(a)
    if sm.first_error is not None:
        lines.append(f'\nfirst ERROR (debounced) at t={sm.first_error.time_s:.1f} s, '
                     f'{sm.first_error.speed_rpm:.0f} r/min')
    return '\n'.join(lines)


def run_analyze(bag_path: Path, out_dir: Path, config: EngineConfig, remap: dict[str, str] | None = None,
                plots: bool = True, results_bag: bool = True, progress: bool | None = None,
                condition: ConditionSettings = ConditionSettings(), encoders: list | None = None,
                pitch: dict | None = None, measured_settings=None, calibration=None,
                processes: int | None = None) -> Analysis:
    """The whole ``tva analyze``: analysis (with the tables and the results bag written as it
    streams, no per-cycle array kept), plots, summary.txt; ``Analysis.timings`` has the seconds
    of each stage (wall, this process; the helper's CPU seconds as ``helper: <stage>``).

    ``processes`` (default ``analyze_helper.analyze_processes``: 2 with two usable cores,
    ``TVA_ANALYZE_PROCESSES``): with 2, the predictions, the results bag, the tables and some
    plots are done by a helper process (``apps.analyze_helper``); the outputs are the same bytes."""
    from tva_ros.apps.analyze_helper import Helper, analyze_processes
    out_dir.mkdir(parents=True, exist_ok=True)
    progress = sys.stderr.isatty() if progress is None else progress
    from tva_ros.apps.analyze_helper import HELPER_OUTPUTS
    helper = Helper(plots=plots) if analyze_processes(processes) >= 2 else None
    tables = None
    from contextlib import ExitStack
    from tva_ros.apps.blas import limit_blas_threads
    blas = ExitStack()
    if helper is not None:          # two processes on two cores: one BLAS thread each (apps.blas)
        blas.enter_context(limit_blas_threads(1))
    deferred: list = []             # the results bag's close, once the helper draws the plots

    def close_bag() -> None:
        while deferred:
            deferred.pop(0)()
    try:
        if helper is not None and HELPER_OUTPUTS['tables']:
            helper.tables(out_dir, config)
        else:
            tables = CycleTables(out_dir, config)
        try:
            a = analyze(bag_path, config, remap, progress=progress,
                        results_bag=out_dir / 'results_bag' if results_bag else None, condition=condition,
                        encoders=encoders, keep_cycles=False, sinks=[tables] if tables is not None else [],
                        pitch=pitch, measured_settings=measured_settings, calibration=calibration, helper=helper,
                        defer_close=deferred)
        finally:
            if tables is not None:
                tables.close()
        clock = _Clock()
        rest_done: list[bool] = []

        def the_rest() -> None:     # what does not need the plots: while the helper draws them
            close_bag()
            clock.lap('results bag')
            write_other_tables(a, out_dir)
            clock.lap('tables')
            (out_dir / 'summary.txt').write_text(summary_text(a, bag_path) + '\n')
            clock.lap('summary')
            rest_done.append(True)
        if plots:
            def meanwhile() -> None:
                clock.lap('plots')
                the_rest()
            write_plots(a, out_dir, helper=helper, meanwhile=meanwhile)
            clock.lap('plots')
        if not rest_done:
            the_rest()
        if helper is not None:
            helper.close()
            clock.lap('helper (wait)')
    except BaseException:
        try:                            # the results bag closed as it stands; the first error is ours
            close_bag()
        except Exception:               # noqa: BLE001 - the error being raised comes first
            pass
        if helper is not None:
            helper.close(raise_errors=False)
        raise
    finally:
        blas.close()
    for k, v in clock.spent.items():
        a.timings[k] = a.timings.get(k, 0.0) + v
        a.cpu_timings[k] = a.cpu_timings.get(k, 0.0) + clock.cpu[k]
    if helper is not None:
        a.cpu_timings.update({f'helper: {k}': v for k, v in helper.timings.items()})
        a.helper_peak_rss_mb = helper.peak_rss_mb
    return a
