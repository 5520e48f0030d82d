"""tva_solver: per engine cycle, pressure + speed in, torsional vibration results out.

A thin wrapper around ``tva_ros.core.pipeline.Solver``: it decodes the inputs, rejects (and counts)
what cannot be solved, publishes the result topics of ``tva_ros.ros.topics`` and its own input
diagnostics ("tva_solver: input") on /diagnostics.
"""
from __future__ import annotations

import math
import time
from collections import Counter, deque

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from std_msgs.msg import Float64, Float64MultiArray

from tva_ros.ros import topics as T
from tva_ros.core.pipeline import InputError, Solver
from tva_ros.core.config import ConfigError, load_config
from tva_ros.ros.messages import ResultMessages, cycle_messages, decode_pressure
from tva_ros.ros.nodes._run import declare_checked, run_node

QUEUE_DEPTH = 500          # reader queue of the inputs (cycles): a burst of 200 cycles is caught up
SPEED_HISTORY = 200        # speeds kept for pairing
MAX_SPEED_STEP_RPM = 500.0  # largest credible change between two consecutive speed messages
LOG_PERIOD_S = 2.0         # each rejection reason is logged at most this often (all are counted)


class SolverNode(Node):
    def __init__(self, **kwargs):
        super().__init__('tva_solver', **kwargs)
        P = self._declare
        P('config', 'rubber', ParameterDescriptor(
            description='engine configuration: shipped variant (none, viscous, rubber) or YAML path',
            read_only=True))
        P('film_temperature_C', math.nan, ParameterDescriptor(
            description='viscous damper silicone film mean temperature, -40 .. 250 C, changeable at run '
                        'time; NaN = the value of the configuration'))
        P('speed_timeout_s', 1.0, ParameterDescriptor(
            description='a speed older than this is not used: the cycle is rejected',
            floating_point_range=[FloatingPointRange(from_value=0.01, to_value=60.0)]))
        P('stale_timeout_s', 1.5, ParameterDescriptor(
            description='no pressure for this long (wall time): input diagnostics STALE',
            floating_point_range=[FloatingPointRange(from_value=0.1, to_value=60.0)]))
        P('speed_margin', 0.1, ParameterDescriptor(
            description='accepted speeds: 0 < n <= speed_max_rpm x (1 + margin) of the configuration',
            floating_point_range=[FloatingPointRange(from_value=0.0, to_value=1.0)], read_only=True))

        config_arg = self.get_parameter('config').value
        try:
            self.base_config = load_config(config_arg)
        except ConfigError as exc:
            raise SystemExit(f'tva_solver: {exc}') from None
        self._max_speed = self.base_config.engine.speed_max_rpm * (1 + self.get_parameter('speed_margin').value)
        film = self.get_parameter('film_temperature_C').value
        problem = self._film_problem(film)
        if problem:
            raise SystemExit(f'tva_solver: {problem}')
        self._build(film)
        self.add_on_set_parameters_callback(self._on_params)
        self.add_post_set_parameters_callback(self._post_params)

        self.processed = 0
        self.rejected: Counter[str] = Counter()      # rejected input messages per reason
        self.lost: Counter[str] = Counter()          # messages DDS reported lost, per input topic
        self.last_rejection = ''
        self._logged: dict[str, tuple[float, int]] = {}   # reason -> (last log time, count then)
        # (source timestamp ns, r/min or None for a rejected speed, why): a pressure is paired with
        # the last speed published before it, by the publisher's timestamps, so a backlog in the
        # reader queues cannot mis-pair them
        self._speeds: deque[tuple[int, float | None, str]] = deque(maxlen=SPEED_HISTORY)
        self._accepted_speed: tuple[int, float] | None = None   # for the speed-step check
        self._step_candidate: float | None = None      # a speed step not yet confirmed
        self._newest = {'speed': -1, 'pressure': -1}   # newest source timestamp handled per input
        self._last_solved: tuple | None = None         # (speed stamp, layout, data) of the last solved cycle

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

    def _declare(self, name: str, default, descriptor: ParameterDescriptor):
        return declare_checked(self, name, default, descriptor)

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
    # Every input message is either used or counted: ``rejected[<reason>]`` per rejected message,
    # ``lost[<input>]`` for what DDS reports lost before it reached the node. Reasons:
    #   speed         speed NaN / inf / <= 0 / above speed_max x (1 + speed_margin)
    #   speed_jump    speed more than MAX_SPEED_STEP_RPM from the last accepted one (within the
    #                 timeout); accepted when the next speed confirms the new level (a real step
    #                 costs one cycle, a one-message glitch is dropped)
    #   no_speed      pressure without a usable speed before it (none yet, or the speed published
    #                 just before it was rejected)
    #   stale_speed   the last speed before the pressure is older than speed_timeout_s
    #   pressure      pressure layout or values unusable (decode_pressure / Solver.validate message)
    #   duplicate     the same pressure (layout and data) as the last solved one, paired with the
    #                 same speed message: a re-sent cycle, not solved twice
    #   out_of_order  a message published before one already handled on the same topic (by the
    #                 publisher's timestamp): results go out in cycle order, a late one is dropped
    #   internal      an unexpected exception in the input callback (logged with its type)
    def _reject(self, reason: str, detail: str) -> None:
        self.rejected[reason] += 1
        self.last_rejection = detail
        now = time.monotonic()
        last, count = self._logged.get(reason, (-math.inf, 0))
        if now - last >= LOG_PERIOD_S:            # each reason at most every LOG_PERIOD_S, all counted
            more = self.rejected[reason] - count - 1
            note = f' ({more} more [{reason}] since the last report)' if more > 0 else ''
            self.get_logger().warning(f'rejected input [{reason}]: {detail}{note}')
            self._logged[reason] = (now, self.rejected[reason])

    def _lost_events(self, which: str) -> SubscriptionEventCallbacks:
        def lost(status) -> None:
            self.lost[which] += status.total_count_change
            self.last_rejection = f'{status.total_count_change} {which} message(s) lost before reaching the node'
            self.get_logger().warning(self.last_rejection, throttle_duration_sec=LOG_PERIOD_S)
        return SubscriptionEventCallbacks(message_lost=lost)

    def _in_order(self, which: str, stamp_ns: int) -> bool:
        if stamp_ns < self._newest[which]:
            self._reject('out_of_order', f'{which} published {(self._newest[which] - stamp_ns) * 1e-6:.1f} ms '
                                         f'before the last {which} already handled: dropped')
            return False
        self._newest[which] = stamp_ns
        return True

    def _on_speed(self, msg: Float64, info: dict) -> None:
        try:
            self._handle_speed(msg.data, info['source_timestamp'])
        except Exception as exc:                # noqa: BLE001 - the node must go on
            self._reject('internal', f'speed message: {type(exc).__name__}: {exc}')

    def _handle_speed(self, n: float, stamp: int) -> None:
        if not self._in_order('speed', stamp):
            return
        if not math.isfinite(n) or n <= 0 or n > self._max_speed:
            why = f'speed {n!r} r/min outside 0 .. {self._max_speed:.0f}'
            self._reject('speed', why)
            self._speeds.append((stamp, None, why))
            return
        ref = self._accepted_speed
        timeout_ns = self.get_parameter('speed_timeout_s').value * 1e9
        if ref is not None and stamp - ref[0] <= timeout_ns and abs(n - ref[1]) > MAX_SPEED_STEP_RPM:
            if self._step_candidate is None or abs(n - self._step_candidate) > MAX_SPEED_STEP_RPM:
                why = (f'speed jumped {ref[1]:.0f} -> {n:.0f} r/min from one message to the next '
                       f'(more than {MAX_SPEED_STEP_RPM:.0f}): accepted only when the next speed confirms it')
                self._reject('speed_jump', why)
                self._step_candidate = n
                self._speeds.append((stamp, None, why))
                return
            self.get_logger().info(f'speed step {ref[1]:.0f} -> {n:.0f} r/min confirmed')
        self._step_candidate = None
        self._accepted_speed = (stamp, n)
        self._speeds.append((stamp, n, ''))

    def paired_speed(self, stamp_ns: int) -> tuple[int, float] | None:
        """(stamp, r/min) of the last speed published at or before ``stamp_ns``, if usable.

        None (and the reason counted) if there is none, it is older than the timeout, or it was
        rejected.
        """
        timeout_ns = self.get_parameter('speed_timeout_s').value * 1e9
        for t, n, why in reversed(self._speeds):
            if t <= stamp_ns:
                if stamp_ns - t > timeout_ns:
                    self._reject('stale_speed', f'last speed before the pressure is {(stamp_ns - t) * 1e-9:.2f} s '
                                                f'old (speed_timeout_s {timeout_ns * 1e-9:g} s)')
                    return None
                if n is None:
                    self._reject('no_speed', f'the speed published before the pressure was rejected ({why})')
                    return None
                return t, n
        self._reject('no_speed', 'pressure arrived without a speed published before it')
        return None

    def _on_pressure(self, msg: Float64MultiArray, info: dict) -> None:
        now = time.monotonic()
        if self._last_pressure_wall is not None and self._stale_reported:
            self.get_logger().info(f'pressure resumed after {now - self._last_pressure_wall:.1f} s')
        self._last_pressure_wall = now
        try:
            self._handle_pressure(msg, info['source_timestamp'])
        except Exception as exc:                # noqa: BLE001 - the node must go on
            self._reject('internal', f'pressure message: {type(exc).__name__}: {exc}')

    def _handle_pressure(self, msg: Float64MultiArray, stamp: int) -> None:
        if not self._in_order('pressure', stamp):
            return
        paired = self.paired_speed(stamp)
        if paired is None:
            return
        speed_stamp, speed = paired
        t0 = time.perf_counter()
        try:
            pressure = decode_pressure(msg, self.base_config.engine.cylinders)
        except InputError as exc:
            self._reject('pressure', str(exc))
            return
        layout = tuple((d.label, d.size, d.stride) for d in msg.layout.dim), msg.layout.data_offset
        last = self._last_solved
        if last is not None and last[0] == speed_stamp and last[1] == layout and np.array_equal(last[2], pressure):
            self._reject('duplicate', f'pressure identical to the last solved cycle and paired with the same '
                                      f'speed message ({speed:.0f} r/min): not solved twice')
            return
        try:
            results = self.solver.solve(speed, pressure)
        except InputError as exc:
            self._reject('pressure', str(exc))
            return
        self._last_solved = (speed_stamp, layout, pressure.copy())
        self.publish_results(results, (time.perf_counter() - t0) * 1e3)
        self.processed += 1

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
        total_rejected = sum(self.rejected.values())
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
        arr.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(arr)
        self.last_rejection = ''


def main(args: list[str] | None = None) -> int:
    return run_node(SolverNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
