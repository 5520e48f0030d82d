"""tva_solver: per engine cycle, pressure + speed in, torsional vibration results out.

A thin wrapper around ``tva_ros.analysis.Solver``: it decodes the inputs, rejects (and counts)
what cannot be solved, publishes the result topics of ``tva_ros.topics`` and its own input
diagnostics ("tva_solver: input") on /diagnostics.
"""
from __future__ import annotations

import math
import time
from collections import Counter, deque

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from std_msgs.msg import Float64, Float64MultiArray

from .. import topics as T
from ..analysis import InputError, Solver
from ..config import ConfigError, load_config
from ..messages import ResultMessages, cycle_messages, decode_pressure
from ._run import run_node

QUEUE_DEPTH = 100          # reader queue of the inputs (cycles)
SPEED_HISTORY = 200        # speeds kept for pairing


class SolverNode(Node):
    def __init__(self, **kwargs):
        super().__init__('tva_solver', **kwargs)
        self.declare_parameter('config', 'rubber', ParameterDescriptor(
            description='engine configuration: shipped variant (none, viscous, rubber) or YAML path',
            read_only=True))
        self.declare_parameter('film_temperature_C', math.nan, ParameterDescriptor(
            description='viscous damper silicone film mean temperature, -40 .. 250 C, changeable at run '
                        'time; NaN = the value of the configuration'))
        self.declare_parameter('speed_timeout_s', 1.0, ParameterDescriptor(
            description='a speed older than this is not used: the cycle is rejected',
            floating_point_range=[FloatingPointRange(from_value=0.01, to_value=60.0)]))
        self.declare_parameter('speed_margin', 0.1, ParameterDescriptor(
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

        self.processed = 0
        self.rejected: Counter[str] = Counter()
        self.last_rejection = ''
        # (source timestamp ns, r/min): a pressure is paired with the last speed published before
        # it, by the publisher's timestamps, so a backlog in the reader queues cannot mis-pair them
        self._speeds: deque[tuple[int, float]] = deque(maxlen=SPEED_HISTORY)

        self.publishers_by_topic = {t.name: self.create_publisher(T.message_class(t.type), t.name, T.qos_profile(t.qos))
                                    for t in T.SOLVER_OUTPUTS}
        self.pub_diag = self.create_publisher(DiagnosticArray, T.DIAGNOSTICS.name, T.qos_profile('reliable'))
        # deep reader queues: a busy moment (2 cores shared with the rest) is caught up, not dropped
        self.create_subscription(Float64, T.SPEED.name, self._on_speed, T.qos_profile(T.SPEED.qos, depth=QUEUE_DEPTH))
        self.create_subscription(Float64MultiArray, T.PRESSURE.name, self._on_pressure,
                                 T.qos_profile(T.PRESSURE.qos, depth=QUEUE_DEPTH))
        self.create_timer(1.0, self._publish_diagnostics)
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
        for p in params:
            if p.name == 'film_temperature_C':
                problem = self._film_problem(p.value)
                if problem:
                    return SetParametersResult(successful=False, reason=problem)
                self._build(p.value)
                self._publish_modes()
                self.get_logger().info(f'film temperature {p.value} C: natural frequencies updated')
        return SetParametersResult(successful=True)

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
    def _reject(self, reason: str, detail: str) -> None:
        self.rejected[reason] += 1
        self.last_rejection = detail
        self.get_logger().warning(f'rejected cycle: {detail}', throttle_duration_sec=2.0)

    def _on_speed(self, msg: Float64, info: dict) -> None:
        n = msg.data
        if not math.isfinite(n) or n <= 0 or n > self._max_speed:
            self._reject('speed', f'speed {n!r} r/min outside 0 .. {self._max_speed:.0f}')
            self._speeds.clear()
            return
        self._speeds.append((info['source_timestamp'], n))

    def paired_speed(self, stamp_ns: int) -> float | None:
        """The last speed published at or before ``stamp_ns`` and not older than the timeout."""
        timeout_ns = self.get_parameter('speed_timeout_s').value * 1e9
        for t, n in reversed(self._speeds):
            if t <= stamp_ns:
                if stamp_ns - t > timeout_ns:
                    self._reject('stale_speed', f'last speed is older than {timeout_ns * 1e-9:g} s')
                    return None
                return n
        self._reject('no_speed', 'pressure arrived without a valid speed published before it')
        return None

    def _on_pressure(self, msg: Float64MultiArray, info: dict) -> None:
        speed = self.paired_speed(info['source_timestamp'])
        if speed is None:
            return
        t0 = time.perf_counter()
        try:
            pressure = decode_pressure(msg, self.base_config.engine.cylinders)
            results = self.solver.solve(speed, pressure)
        except InputError as exc:
            self._reject('pressure', str(exc))
            return
        self.publish_results(results, (time.perf_counter() - t0) * 1e3)
        self.processed += 1

    # ---------------------------------------------------------------- outputs
    def publish_results(self, r, solve_ms: float) -> None:
        for topic, msg in cycle_messages(self.messages, r, solve_ms, self.get_clock().now().to_msg()):
            self.publishers_by_topic[topic].publish(msg)

    def _publish_diagnostics(self) -> None:
        status = DiagnosticStatus(name='tva_solver: input', hardware_id='tva_ros')
        total_rejected = sum(self.rejected.values())
        if total_rejected and self.last_rejection:
            status.level, status.message = DiagnosticStatus.WARN, f'rejected input: {self.last_rejection}'
        else:
            status.level, status.message = DiagnosticStatus.OK, 'solving'
        status.values = [KeyValue(key='processed_cycles', value=str(self.processed)),
                         KeyValue(key='rejected_cycles', value=str(total_rejected))]
        status.values += [KeyValue(key=f'rejected[{k}]', value=str(v)) for k, v in sorted(self.rejected.items())]
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(arr)
        self.last_rejection = ''


def main(args: list[str] | None = None) -> int:
    return run_node(SolverNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
