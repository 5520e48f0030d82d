"""tva_solver: per engine cycle, pressure + speed in, torsional vibration results out.

A thin wrapper around ``tva_ros.core.pipeline.Solver``: it decodes the inputs, rejects (and counts)
what cannot be solved, publishes the result topics of ``tva_ros.ros.topics`` and its own input
diagnostics ("tva_solver: input") on /diagnostics.
"""
from __future__ import annotations

import math
import time
from collections import Counter

import numpy as np

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import SetParametersResult
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.time import Time
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64, Float64MultiArray

from tva_ros.ros import topics as T
from tva_ros.core.qos import HELD_INPUT_BYTES, INPUT_READER_DEPTH, OUTPUT_WRITER_DEPTH
from tva_ros.core.pipeline import Solver
from tva_ros.core.config import ConfigError, load_config
from tva_ros.monitoring.pairing import (DEFAULT_SPEED_MARGIN, DEFAULT_SPEED_TIMEOUT_S, Cycle, InputPairing,
                                        PublisherStreams, Rejection, Rejections)
from tva_ros.ros.messages import ResultMessages, SummaryBytes, cycle_messages, pressure_decoder
from tva_ros.ros.nodes._run import MAX_WAKE_INTERVAL_S, Param, check_wake_interval_s, declare_table, run_node
from tva_ros.condition.misfire import MisfireSettings
from tva_ros.condition.pipeline import (ConditionInputError, ConditionMonitor, ConditionSettings,
                                        concat_conditions, solve_run)
from tva_ros.core.errors import TvaError
from tva_ros.ros.condition_messages import ConditionMessages, condition_status
from tva_ros.ros.nodes import measured as _measured

QUEUE_DEPTH = INPUT_READER_DEPTH   # reader queue of the inputs (cycles), see tva_ros.core.qos
MIN_WAKE_INTERVAL_MS = 0.0    # coalescing off by default (issue 5's p99 <= 5 ms at 10x nominal); see the README
LOG_PERIOD_S = 2.0         # each rejection reason is logged at most this often (all are counted)
WANTED_REFRESH_S = 0.1     # subscriber counts of the outputs reused this long (below a DDS match's own time;
                           # at 0.02 they were refreshed at every coalesced wake-up)

PARAMETERS = (
    Param('config', 'rubber', 'engine configuration: shipped variant (none, viscous, rubber) or YAML path',
          read_only=True),
    Param('film_temperature_C', math.nan, 'viscous damper silicone film mean temperature, -40 .. 250 C, '
          'changeable at run time; NaN = the value of the configuration'),
    Param('speed_timeout_s', DEFAULT_SPEED_TIMEOUT_S, 'a speed older than this is not used: the cycle is rejected',
          range=(0.01, 60.0)),
    Param('stale_timeout_s', 1.5, 'no pressure for this long (wall time): input diagnostics STALE', range=(0.1, 60.0)),
    Param('film_feedback', False, 'viscous film at its modelled temperature (tva_ros.condition.thermal): the '
          'solver follows the damper temperature; excludes film_temperature_C', read_only=True),
    Param('misfire_fraction', MisfireSettings.misfire_fraction, "a cylinder misfires below this fraction of the "
          "others' median gross IMEP", range=(0.05, 0.95), read_only=True),
    Param('imbalance_fraction', MisfireSettings.imbalance_fraction, 'imbalance: mean gross IMEP loss against '
          'the others above this fraction (must be below 1 - misfire_fraction)', range=(0.01, 0.9), read_only=True),
    Param('min_wake_interval_ms', MIN_WAKE_INTERVAL_MS,
          'after a wake-up that solved cycles, wait at least this long (ms) before taking inputs again: the '
          'cycles that came meanwhile are solved in one batch and published back to back (less CPU per cycle at '
          'high cycle rates; a cycle waits at most this long; 0: every cycle at once)',
          range=(0.0, MAX_WAKE_INTERVAL_S * 1e3), read_only=True),
    Param('speed_margin', DEFAULT_SPEED_MARGIN,
          'accepted speeds: 0 < n <= speed_max_rpm x (1 + margin) of the configuration', range=(0.0, 1.0),
          read_only=True),
)


class SolverNode(Node):
    def __init__(self, **kwargs):
        super().__init__('tva_solver', **kwargs)
        declare_table(self, PARAMETERS + _measured.PARAMETERS)
        try:
            self.base_config = load_config(self.get_parameter('config').value)
        except ConfigError as exc:
            raise SystemExit(f'tva_solver: {exc}') from None
        film = self.get_parameter('film_temperature_C').value
        problem = self._film_problem(film)
        if problem:
            raise SystemExit(f'tva_solver: {problem}')
        self._build(film)
        try:
            self.min_wake_interval_s = check_wake_interval_s(self.get_parameter('min_wake_interval_ms').value * 1e-3)
        except ValueError as exc:
            raise SystemExit(f'tva_solver: parameter {exc}') from None
        self.deferring = False          # BatchedInputs sets it: cycles are solved by flush_inputs
        self._pending: list[tuple[Cycle, object]] = []     # paired cycles not yet solved, with their clock
        self._published_of_batch = 0
        self._cycle_bytes = 8 * self.base_config.engine.cylinders * 720    # input bytes of a cycle, the last one's
        try:
            settings = ConditionSettings(
                misfire=MisfireSettings(misfire_fraction=self.get_parameter('misfire_fraction').value,
                                        imbalance_fraction=self.get_parameter('imbalance_fraction').value),
                film_feedback=self.get_parameter('film_feedback').value)
            if settings.film_feedback and not math.isnan(film):
                raise ConditionInputError('film_feedback and film_temperature_C exclude each other: the film '
                                          'temperature is either modelled or set')
            self.condition = ConditionMonitor(self.base_config, settings)
        except TvaError as exc:
            raise SystemExit(f'tva_solver: {exc}') from None
        self.condition_messages = ConditionMessages(self.condition)
        self._condition_last = None
        self._modes_solver = self.solver            # whose natural frequencies were published last
        self.add_on_set_parameters_callback(self._on_params)
        self.add_post_set_parameters_callback(self._post_params)

        self.processed = 0
        self.rejections = Rejections()               # rejected input messages per reason
        self.lost: Counter[str] = Counter()          # messages DDS reported lost, per input topic
        self.last_rejection = ''
        self.speeds_taken = 0
        self._logged: dict[str, tuple[float, int]] = {}   # reason -> (last log time, count then)
        # more than one publisher per input: told apart by their sequence numbers (live) and
        # named from the graph (node, GID, type), see tva_ros.monitoring.pairing
        self.streams = {T.SPEED.name: PublisherStreams(), T.PRESSURE.name: PublisherStreams()}
        self.input_publishers: dict[str, list[tuple[str, str, str]]] = {}   # topic -> (node, gid, type)
        self.graph_problems: list[str] = []
        # a pressure is paired with the last speed published before it, by the publishers'
        # timestamps, so a backlog in the reader queues cannot mis-pair them (the rule of tva analyze)
        self.pairing = InputPairing(
            self.base_config.engine.speed_max_rpm * (1 + self.get_parameter('speed_margin').value),
            self.get_parameter('speed_timeout_s').value)

        # Without rclpy's default QoS-event handlers (two per publisher): the executor rebuilds
        # its wait set over every handler at each wake-up, 0.3 of 1.6 ms of CPU per cycle at 10x
        # nominal. An incompatible subscriber still gets the warning from its own side.
        quiet = PublisherEventCallbacks(use_default_callbacks=False)
        # deep writer histories: a coalesced wake-up publishes its cycles back to back (tva_ros.core.qos)
        self.publishers_by_topic = {t.name: self.create_publisher(T.message_class(t.type), t.name,
                                                                  T.qos_profile(t.qos, depth=OUTPUT_WRITER_DEPTH),
                                                                  event_callbacks=quiet)
                                    for t in T.SOLVER_OUTPUTS}
        self._wanted: set[str] = set()
        self._wanted_until = -math.inf
        self._cycle_stamp = None                     # the node clock when the cycle came
        self._cycle_summary: bytes | None = None     # its /tva/summary, serialized (SummaryBytes)
        self.pub_diag = self.create_publisher(DiagnosticArray, T.DIAGNOSTICS.name, T.qos_profile('reliable'),
                                              event_callbacks=quiet)
        # deep reader queues: a busy moment (2 cores shared with the rest) is caught up, not dropped
        speed = self.create_subscription(Float64, T.SPEED.name, self._on_speed,
                                         T.qos_profile(T.SPEED.qos, depth=QUEUE_DEPTH),
                                         event_callbacks=self._lost_events('speed'))
        # the encoders between speed and pressure: taken before the pressure they belong to
        self.measured = _measured.MeasuredIO(self, self.base_config, QUEUE_DEPTH, self._lost_events)
        pressure = self.create_subscription(Float64MultiArray, T.PRESSURE.name, self._on_pressure,
                                            T.qos_profile(T.PRESSURE.qos, depth=QUEUE_DEPTH),
                                            event_callbacks=self._lost_events('pressure'))
        # in the order a cycle's messages are published (the order of creation): run_node takes the
        # node's subscriptions in batches, in publication order (tva_ros.ros.nodes._run.BatchedInputs),
        # instead of one message per executor wake-up
        self.input_subscriptions = [speed, *self.measured.subscriptions, pressure]
        if self.get_parameter('use_sim_time').value:
            # rclpy's own /clock reader keeps one message (depth 1): while a coalesced wake-up's
            # inputs queue, the clocks published between them would be lost, and a cycle would be
            # timed with an earlier one. This deep reader, taken with the inputs in publication
            # order, sets the node clock to each /clock before the inputs published after it.
            clock = self.get_clock()
            self.create_subscription(ClockMsg, T.CLOCK.name,
                                     lambda msg: clock.set_ros_time_override(Time.from_msg(msg.clock)),
                                     T.qos_profile(T.CLOCK.qos, depth=QUEUE_DEPTH))
        # diagnostics on the wall clock (they must go on when /clock stops), and a watchdog that
        # reports STALE as soon as the pressure stops
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._last_pressure_wall: float | None = None
        self._stale_reported: bool | None = None
        self.create_timer(1.0, self._publish_diagnostics, clock=steady)
        self.create_timer(0.1, self._watch_stale, clock=steady)
        self._publish_modes()
        self.get_logger().info(f'solving {self.base_config.source} ({len(self.base_config.stations)} stations)')

    # ---------------------------------------------------------------- configuration
    def _build(self, film_temperature_C: float) -> None:
        cfg = self.base_config
        if not math.isnan(film_temperature_C) and cfg.viscous_elements:
            cfg = cfg.with_film_temperature(film_temperature_C)
        self.solver = Solver(cfg)
        self.messages = ResultMessages(self.solver)
        self.summary_bytes = SummaryBytes(self.messages)

    def _on_params(self, params) -> SetParametersResult:
        """Validate only: the batch may still be refused by another callback (rclpy's own)."""
        for p in params:
            if p.name == 'film_temperature_C':
                problem = self._film_problem(p.value)
                if not problem and self.condition.feedback is not None:
                    problem = 'film_temperature_C: the film follows its modelled temperature (film_feedback)'
                if problem:
                    return SetParametersResult(successful=False, reason=problem)
        return SetParametersResult(successful=True)

    def _post_params(self, params) -> None:
        """Apply a batch once the whole of it was accepted."""
        for p in params:
            if p.name == 'speed_timeout_s':
                self.pairing.speed_timeout_s = p.value
            if p.name == 'film_temperature_C':
                self._build(p.value)
                self._publish_modes()
                self.get_logger().info(f'film temperature {p.value} C: natural frequencies updated')

    def _film_problem(self, value) -> str:
        """Why a film temperature cannot be used ('' if it can)."""
        if not isinstance(value, float):
            return f'film_temperature_C must be a float (C), got {value!r}'
        if math.isnan(value):
            return ''
        if not -40.0 <= value <= 250.0:
            return f'film_temperature_C {value} outside -40 .. 250 C'
        if not self.base_config.viscous_elements:
            return 'film_temperature_C: this configuration has no viscous damper'
        return ''

    def _publish_modes(self) -> None:
        self.publishers_by_topic[T.MODES.name].publish(self.messages.modes())
        self.publishers_by_topic[T.CRITICAL.name].publish(self.messages.critical_speeds())

    # ---------------------------------------------------------------- inputs
    # Every input message is either used or counted: ``rejected[<reason>]`` per rejected message
    # (the reasons and the rule: tva_ros.monitoring.pairing), ``lost[<input>]`` for what DDS
    # reports lost before it reached the node.
    def _reject(self, rejection: Rejection) -> None:
        if rejection.reason in ('no_speed', 'stale_speed'):
            wrong = [p for p in self.graph_problems if f'on {T.SPEED.name},' in p]
            if wrong:        # not a stale speed: a speed of the wrong type, which never arrives
                rejection = Rejection(rejection.reason, f'no usable speed: {wrong[0]}')
        self.rejections.add(rejection)
        reason, detail = rejection.reason, rejection.detail
        self.last_rejection = detail
        now = time.monotonic()
        count_now = self.rejections.counts[reason]
        last, count = self._logged.get(reason, (-math.inf, 0))
        if now - last >= LOG_PERIOD_S:            # each reason at most every LOG_PERIOD_S, all counted
            more = count_now - count - 1
            note = f' ({more} more [{reason}] since the last report)' if more > 0 else ''
            self.get_logger().warning(f'rejected input [{reason}]: {detail}{note}')
            self._logged[reason] = (now, count_now)

    @property
    def rejected(self) -> Counter:
        """Rejected input messages per reason."""
        return self.rejections.counts

    def _lost_events(self, which: str) -> SubscriptionEventCallbacks:
        def lost(status) -> None:
            self.lost[which] += status.total_count_change
            self.last_rejection = f'{status.total_count_change} {which} message(s) lost before reaching the node'
            self.get_logger().warning(self.last_rejection, throttle_duration_sec=LOG_PERIOD_S)
        return SubscriptionEventCallbacks(message_lost=lost)

    def _several_sources(self) -> Rejection | None:
        """A Rejection while an input's messages come from more than one publisher at once."""
        many = [t for t, st in self.streams.items() if st.active > 1]
        if not many:
            return None
        pubs = '; '.join(f'{t}: {self._publishers_text(t)}' for t in many)
        return Rejection('several_sources', f'messages from {max(self.streams[t].active for t in many)} publishers '
                                            f'at once ({pubs}): a pressure could be paired with another engine\'s '
                                            f'speed, nothing is solved until one is left')

    def _publishers_text(self, topic: str) -> str:
        pubs = self.input_publishers.get(topic)
        if not pubs:
            return 'publishers not yet in the graph'
        return ', '.join(f'{node} (gid {gid})' for node, gid, _ in pubs)

    def _on_speed(self, msg: Float64, info: dict) -> None:
        try:
            self.speeds_taken += 1
            self.streams[T.SPEED.name].add(info.get('publication_sequence_number'), time.monotonic())
            several = self._several_sources()
            if several is not None:
                self.pairing.reject_speed(info['source_timestamp'], several)
                self._reject(several)
                return
            rejection = self.pairing.speed(info['source_timestamp'], msg.data)
            if rejection is not None:
                self._reject(rejection)
            elif self.pairing.confirmed_step is not None:
                before, after = self.pairing.confirmed_step
                self.get_logger().info(f'speed step {before:.0f} -> {after:.0f} r/min confirmed')
        except Exception as exc:                # noqa: BLE001 - the node must go on
            self._reject(Rejection('internal', f'speed message: {type(exc).__name__}: {exc}'))

    def _on_pressure(self, msg: Float64MultiArray, info: dict) -> None:
        now = time.monotonic()
        if self._last_pressure_wall is not None and self._stale_reported:
            self.get_logger().info(f'pressure resumed after {now - self._last_pressure_wall:.1f} s')
        self._last_pressure_wall = now
        try:
            self.streams[T.PRESSURE.name].add(info.get('publication_sequence_number'), now)
            several = self._several_sources()
            if several is not None:
                self._reject(several)
                return
            self._handle_pressure(msg, info['source_timestamp'])
        except Exception as exc:                # noqa: BLE001 - the node must go on
            self._reject(Rejection('internal', f'pressure message: {type(exc).__name__}: {exc}'))

    def check_graph(self) -> list[str]:
        """Publishers of the inputs from the graph: the problems (several, wrong message type)."""
        problems = []
        for topic in T.INPUTS:
            try:
                infos = self.get_publishers_info_by_topic(topic.name)
            except Exception:             # noqa: BLE001 - the graph cannot be read while shutting down
                return self.graph_problems
            # the node of an endpoint is known a little after the endpoint itself (its discovery data)
            pubs = [('an unknown node' if 'UNKNOWN' in i.node_name else f'{i.node_namespace.rstrip("/")}/{i.node_name}',
                     bytes(i.endpoint_gid).hex()[:24], i.topic_type) for i in infos]
            self.input_publishers[topic.name] = pubs
            wrong = [p for p in pubs if p[2] != topic.type]
            for node, gid, kind in wrong:
                problems.append(f'{node} (gid {gid}) publishes {kind} on {topic.name}, expected {topic.type}: '
                                f'its messages are not received')
            right = [p for p in pubs if p[2] == topic.type]
            if len(right) > 1:
                problems.append(f'{len(right)} publishers of {topic.name}: '
                                + ', '.join(f'{node} (gid {gid})' for node, gid, _ in right))
        if problems != self.graph_problems:
            for p in problems:
                if p not in self.graph_problems:
                    self.get_logger().warning(f'input graph: {p}')
        self.graph_problems = problems
        return problems

    def _handle_pressure(self, msg: Float64MultiArray, stamp: int) -> None:
        cycle = self.pairing.pressure(stamp, pressure_decoder(msg, self.base_config.engine.cylinders),
                                      self.solver.validate_cycle)
        self.measured.after_pressure()
        if isinstance(cycle, Rejection):
            self._reject(cycle)
            return
        # the node clock when the cycle came (with use_sim_time: the /clock published before it)
        self._pending.append((cycle, self.get_clock().now()))
        self._cycle_bytes = cycle.pressure_bar.nbytes
        if not self.deferring:
            self.flush_inputs()

    def hold_limit(self) -> int:
        """Cycles whose input (the last cycle's pressure) fits ``HELD_INPUT_BYTES``: at most this many
        queue while the spin coalesces (tva_ros.core.qos); 1 at least."""
        return max(1, HELD_INPUT_BYTES // max(1, self._cycle_bytes))

    def flush_inputs(self) -> int:
        """Solve the cycles paired since the last call in one batch and publish each one's outputs,
        in order; how many were solved. Called at once per cycle, or (``deferring``, spun by
        BatchedInputs) once per wake-up: the same numbers (``solve_run``, as ``tva analyze``)."""
        if not self._pending:
            return 0
        pending, self._pending = self._pending, []
        try:
            self._solve_cycles(pending)
        except Exception as exc:                # noqa: BLE001 - the node must go on
            for _ in pending[self._published_of_batch:]:
                self._reject(Rejection('internal', f'pressure message: {type(exc).__name__}: {exc}'))
        return len(pending)

    def _solve_cycles(self, pending: list[tuple[Cycle, object]]) -> None:
        t0 = time.perf_counter()
        self._published_of_batch = 0
        # engine time of each cycle: the node clock when it came, never backwards (a restarted /clock)
        times, last = [], self.condition.last_time_s
        for _, now in pending:
            t_s = now.nanoseconds * 1e-9
            last = t_s if last is None else max(t_s, last)
            times.append(last)
        speeds = np.array([c.speed_rpm for c, _ in pending])
        results, conds = solve_run(self.condition, self.solver, np.array(times), speeds,
                                   [c.pressure_bar for c, _ in pending])
        # the condition pipeline's checks (damper temperature) join the core's on /tva/checks
        cond = conds[0] if len(conds) == 1 else concat_conditions(conds)
        results.checks.extend(cond.checks)
        self._condition_last = cond
        feedback = self.condition.feedback
        size = len(pending)
        solve_ms = (time.perf_counter() - t0) * 1e3 / size      # each cycle's share of the batch
        wanted = self.wanted_topics()
        # the summaries of the batch as the bytes rclpy would send (built at once, published raw)
        summaries = (self.summary_bytes.encode(results, solve_ms, [now.nanoseconds for _, now in pending])
                     if T.SUMMARY.name in wanted else None)
        for i, (cycle, now) in enumerate(pending):
            # with film_feedback: the solver of this cycle (the film at its temperature); when the film
            # law moved the natural frequencies, they are published before the cycle's outputs
            solver = feedback.solver(float(cond.model_film_C[i])) if feedback is not None else self.solver
            if solver is not self._modes_solver:
                self._modes_solver = solver
                if solver is not self.solver:
                    m = ResultMessages(solver)
                    self.publishers_by_topic[T.MODES.name].publish(m.modes())
                    self.publishers_by_topic[T.CRITICAL.name].publish(m.critical_speeds())
            r = results if size == 1 else results.cycle(i)
            self._cycle_stamp = now
            self._cycle_summary = None if summaries is None else summaries[i]
            self.publish_results(r, solve_ms)
            for topic, msg in self.condition_messages.cycle_messages(cond, i, results, wanted):
                self.publishers_by_topic[topic].publish(msg)
            self.processed += 1
            self._published_of_batch += 1
            self.measured.on_cycle(cycle, r)

    def progress(self) -> int:
        """Input messages handled so far (solved or rejected): the stop drains until this stays."""
        return self.processed + self.rejections.total + self.speeds_taken

    def close(self) -> None:
        """Last diagnostics (the final counts) and a log line of what was solved."""
        self._publish_diagnostics()
        self.get_logger().info(f'stopped: {self.processed} cycles solved, {self.rejections.total} input messages '
                               f'rejected, {self.lost["pressure"]} pressure message(s) lost before reaching the '
                               f'node (reported by DDS)')

    # ---------------------------------------------------------------- outputs
    def wanted_topics(self) -> set[str]:
        """The output topics someone subscribes to, as the middleware counted them at most
        ``WANTED_REFRESH_S`` ago (17 counts per cycle were a tenth of the node's CPU at 10x nominal)."""
        now = time.monotonic()
        if now >= self._wanted_until:
            self._wanted = {t for t, pub in self.publishers_by_topic.items() if pub.get_subscription_count()}
            self._wanted_until = now + WANTED_REFRESH_S
        return self._wanted

    def publish_results(self, r, solve_ms: float) -> None:
        # lazily: a per-cycle topic (volatile) that no one subscribes to is neither built nor sent
        # (a recorder subscribes to every topic, so a recording has them all)
        # ``_cycle_stamp`` / ``_cycle_summary``: the cycle's clock and its summary's bytes (SummaryBytes),
        # set by the batch for this one call
        stamp = self._cycle_stamp if self._cycle_stamp is not None else self.get_clock().now()
        summary, self._cycle_stamp, self._cycle_summary = self._cycle_summary, None, None
        topics = self.wanted_topics()
        if summary is not None:
            topics = topics - {T.SUMMARY.name}
        if topics:
            for topic, msg in cycle_messages(self.messages, r, solve_ms, stamp.to_msg(), topics):
                self.publishers_by_topic[topic].publish(msg)
        if summary is not None:                 # the last of the cycle's messages, as in cycle_messages
            self.publishers_by_topic[T.SUMMARY.name].publish(summary)

    def stale(self) -> bool:
        last = self._last_pressure_wall
        return last is None or time.monotonic() - last > self.get_parameter('stale_timeout_s').value

    def _watch_stale(self) -> None:
        stale = self.stale()
        if stale != self._stale_reported:
            if stale and self._last_pressure_wall is not None:
                self.get_logger().warning(f'no pressure for {time.monotonic() - self._last_pressure_wall:.1f} s')
            self._publish_diagnostics()

    def _publish_diagnostics(self) -> None:
        status = DiagnosticStatus(name='tva_solver: input', hardware_id='tva_ros')
        total_rejected = self.rejections.total
        stale = self.stale()
        self._stale_reported = stale
        problems = self.check_graph()
        if stale:
            status.level = DiagnosticStatus.STALE
            status.message = ('waiting for pressure' if self._last_pressure_wall is None
                              else f'no pressure for {time.monotonic() - self._last_pressure_wall:.1f} s')
            wrong = [p for p in problems if 'expected' in p]
            if wrong:
                status.message += f': {wrong[0]}'
        elif problems:
            status.level, status.message = DiagnosticStatus.WARN, f'input publishers: {"; ".join(problems)}'
        elif (total_rejected or self.lost) and self.last_rejection:
            status.level, status.message = DiagnosticStatus.WARN, f'rejected input: {self.last_rejection}'
        else:
            status.level, status.message = DiagnosticStatus.OK, 'solving'
        status.values = [KeyValue(key='processed_cycles', value=str(self.processed)),
                         KeyValue(key='rejected_cycles', value=str(total_rejected))]
        status.values += [KeyValue(key=f'rejected[{k}]', value=str(v)) for k, v in sorted(self.rejected.items())]
        status.values += [KeyValue(key=f'lost[{k}]', value=str(v)) for k, v in sorted(self.lost.items())]
        status.values += [KeyValue(key=f'publishers[{t}]', value='; '.join(f'{n} gid {g} {k}' for n, g, k in pubs))
                          for t, pubs in sorted(self.input_publishers.items())]
        arr = DiagnosticArray(status=[status, condition_status(self.condition, self._condition_last)])
        encoder = self.measured.status(dict(self.rejected), self.rejections.first)
        if encoder is not None:
            arr.status.append(encoder)
        arr.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(arr)
        self.last_rejection = ''


def main(args: list[str] | None = None) -> int:
    return run_node(SolverNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
