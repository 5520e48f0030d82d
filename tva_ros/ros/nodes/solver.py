"""tva_solver: per engine cycle, pressure + speed in, torsional vibration results out.

A thin wrapper around ``tva_ros.core.pipeline.Solver``: it decodes the inputs, rejects (and counts)
what cannot be solved, publishes the result topics of ``tva_ros.ros.topics`` and its own input
diagnostics ("tva_solver: input") on /diagnostics.
"""
from __future__ import annotations

import math
import time
from collections import Counter

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import SetParametersResult
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from std_msgs.msg import Float64, Float64MultiArray

from tva_ros.ros import topics as T
from tva_ros.core.pipeline import Solver
from tva_ros.core.config import ConfigError, load_config
from tva_ros.monitoring.pairing import (DEFAULT_SPEED_MARGIN, DEFAULT_SPEED_TIMEOUT_S, InputPairing, Rejection,
                                        Rejections)
from tva_ros.ros.messages import ResultMessages, cycle_messages, pressure_decoder
from tva_ros.ros.nodes._run import Param, declare_table, run_node
from tva_ros.ros.nodes import measured as _measured

QUEUE_DEPTH = 500          # reader queue of the inputs (cycles): a burst of 200 cycles is caught up
LOG_PERIOD_S = 2.0         # each rejection reason is logged at most this often (all are counted)

PARAMETERS = (
    Param('config', 'rubber', 'engine configuration: shipped variant (none, viscous, rubber) or YAML path',
          read_only=True),
    Param('film_temperature_C', math.nan, 'viscous damper silicone film mean temperature, -40 .. 250 C, '
          'changeable at run time; NaN = the value of the configuration'),
    Param('speed_timeout_s', DEFAULT_SPEED_TIMEOUT_S, 'a speed older than this is not used: the cycle is rejected',
          range=(0.01, 60.0)),
    Param('stale_timeout_s', 1.5, 'no pressure for this long (wall time): input diagnostics STALE', range=(0.1, 60.0)),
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
        self.add_on_set_parameters_callback(self._on_params)
        self.add_post_set_parameters_callback(self._post_params)

        self.processed = 0
        self.rejections = Rejections()               # rejected input messages per reason
        self.lost: Counter[str] = Counter()          # messages DDS reported lost, per input topic
        self.last_rejection = ''
        self._logged: dict[str, tuple[float, int]] = {}   # reason -> (last log time, count then)
        # a pressure is paired with the last speed published before it, by the publishers'
        # timestamps, so a backlog in the reader queues cannot mis-pair them (the rule of tva analyze)
        self.pairing = InputPairing(
            self.base_config.engine.speed_max_rpm * (1 + self.get_parameter('speed_margin').value),
            self.get_parameter('speed_timeout_s').value)

        # Without rclpy's default QoS-event handlers (two per publisher): the executor rebuilds
        # its wait set over every handler at each wake-up, 0.3 of 1.6 ms of CPU per cycle at 10x
        # nominal. An incompatible subscriber still gets the warning from its own side.
        quiet = PublisherEventCallbacks(use_default_callbacks=False)
        self.publishers_by_topic = {t.name: self.create_publisher(T.message_class(t.type), t.name, T.qos_profile(t.qos),
                                                                  event_callbacks=quiet)
                                    for t in T.SOLVER_OUTPUTS}
        self.pub_diag = self.create_publisher(DiagnosticArray, T.DIAGNOSTICS.name, T.qos_profile('reliable'))
        # deep reader queues: a busy moment (2 cores shared with the rest) is caught up, not dropped
        self.create_subscription(Float64, T.SPEED.name, self._on_speed, T.qos_profile(T.SPEED.qos, depth=QUEUE_DEPTH),
                                 event_callbacks=self._lost_events('speed'))
        # the encoders between speed and pressure: taken before the pressure they belong to
        self.measured = _measured.MeasuredIO(self, self.base_config, QUEUE_DEPTH, self._lost_events)
        self.create_subscription(Float64MultiArray, T.PRESSURE.name, self._on_pressure,
                                 T.qos_profile(T.PRESSURE.qos, depth=QUEUE_DEPTH),
                                 event_callbacks=self._lost_events('pressure'))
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

    def _on_params(self, params) -> SetParametersResult:
        """Validate only: the batch may still be refused by another callback (rclpy's own)."""
        for p in params:
            if p.name == 'film_temperature_C':
                problem = self._film_problem(p.value)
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

    def _on_speed(self, msg: Float64, info: dict) -> None:
        try:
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
            self._handle_pressure(msg, info['source_timestamp'])
        except Exception as exc:                # noqa: BLE001 - the node must go on
            self._reject(Rejection('internal', f'pressure message: {type(exc).__name__}: {exc}'))

    def _handle_pressure(self, msg: Float64MultiArray, stamp: int) -> None:
        t0 = time.perf_counter()
        cycle = self.pairing.pressure(stamp, pressure_decoder(msg, self.base_config.engine.cylinders),
                                      self.solver.validate_cycle)
        self.measured.after_pressure()
        if isinstance(cycle, Rejection):
            self._reject(cycle)
            return
        results = self.solver.solve(cycle.speed_rpm, cycle.pressure_bar, validated=True)
        self.publish_results(results, (time.perf_counter() - t0) * 1e3)
        self.processed += 1
        self.measured.on_cycle(cycle, results)

    # ---------------------------------------------------------------- outputs
    def publish_results(self, r, solve_ms: float) -> None:
        for topic, msg in cycle_messages(self.messages, r, solve_ms, self.get_clock().now().to_msg()):
            self.publishers_by_topic[topic].publish(msg)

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
        if stale:
            status.level = DiagnosticStatus.STALE
            status.message = ('waiting for pressure' if self._last_pressure_wall is None
                              else f'no pressure for {time.monotonic() - self._last_pressure_wall:.1f} s')
        elif (total_rejected or self.lost) and self.last_rejection:
            status.level, status.message = DiagnosticStatus.WARN, f'rejected input: {self.last_rejection}'
        else:
            status.level, status.message = DiagnosticStatus.OK, 'solving'
        status.values = [KeyValue(key='processed_cycles', value=str(self.processed)),
                         KeyValue(key='rejected_cycles', value=str(total_rejected))]
        status.values += [KeyValue(key=f'rejected[{k}]', value=str(v)) for k, v in sorted(self.rejected.items())]
        status.values += [KeyValue(key=f'lost[{k}]', value=str(v)) for k, v in sorted(self.lost.items())]
        arr = DiagnosticArray(status=[status])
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
