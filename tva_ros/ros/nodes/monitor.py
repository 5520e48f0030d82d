"""tva_monitor: limit checks with debounce and hysteresis, predictive alarm, diagnostics.

Inputs: the solver's ``/tva/checks`` (value, warn, error of every check, per cycle) and the
engine inputs (speed, pressure) for the prediction. Outputs: ``/diagnostics`` (one status per
check, about 1 Hz and at once on a level change) and the latched ``/tva/alarm``. Recording is
the job of the recorder node (``tva_ros.ros.nodes.recorder``), a process of its own.

Faults: the staleness of the solver results is judged on the monotonic wall clock, by a
watchdog timer on the steady clock (it runs on when ``/clock`` stops with ``use_sim_time``):
``tva_monitor: inputs``, every check and ``/tva/alarm`` go STALE at most ``WATCHDOG_PERIOD_S``
after ``stale_timeout_s`` without ``/tva/checks``, and leave STALE with the first result that
returns ('solver results resumed after X s', counted in ``gaps``). A solver that is restarted
(a new ``/tva/checks`` publisher in the graph, e.g. after a crash) is counted in
``solver_restarts`` and named in ``tva_monitor: inputs``; a dead publisher (kill -9) stays in
the DDS graph until its lease expires (about 20 s with Fast DDS), so a restart is recognised
by the new publisher's endpoint GID, not by the publisher count.
"""
from __future__ import annotations

import math
import threading
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64, Float64MultiArray

from tva_ros.ros import topics as T
from tva_ros.monitoring.alarms import (Alarm, AlarmState, MonitorSettings, SpeedRange, advise, approach_warning,
                                      misfire_alarm, predict_barred_ranges, prediction_grid, prediction_solver)
from tva_ros.monitoring.speed_trend import SpeedTrend
from tva_ros.core.pipeline import InputError, Solver
from tva_ros.core.config import ConfigError, load_config
from tva_ros.ros.diagnostics import HARDWARE_ID, alarm_status, check_status
from tva_ros.ros.diagnostics import key_values as _kv
from tva_ros.core.limits import Level
from tva_ros.ros.messages import decode_labelled, decode_pressure
from tva_ros.ros.nodes._run import Param, declare_table, run_node
from tva_ros.ros.condition_messages import envelope_message
from tva_ros.ros.nodes import monitor_measured as _measured

WATCHDOG_PERIOD_S = 0.1      # wall seconds between staleness checks (STALE at most this late)
GRAPH_PERIOD_S = 0.5         # wall seconds between looks at the /tva/checks publishers
SPEED_FRESH_S = 1.0          # /engine/speed older than this (wall s): use the solved cycles' speed


_D = MonitorSettings()          # the defaults tva analyze uses too
PARAMETERS = (
    Param('config', 'rubber', 'engine configuration (as the solver): variant name or YAML path', read_only=True),
    Param('debounce_cycles', _D.debounce_cycles, 'consecutive cycles beyond a threshold before the level changes',
          range=(1, 100)),
    Param('hysteresis', _D.hysteresis, 'a level falls only below its threshold x (1 - hysteresis)', range=(0.0, 0.5)),
    Param('stale_timeout_s', 1.5, 'no results for this long: checks STALE', range=(0.1, 60.0)),
    Param('diagnostics_period_s', 1.0, 'period of /diagnostics', range=(0.1, 10.0), read_only=True),
    Param('prediction_period_s', _D.prediction_period_s, 'period of the barred-range prediction', range=(0.1, 60.0),
          read_only=True),
    Param('prediction_step_rpm', _D.prediction_step_rpm, 'speed step of the predictive sweep', range=(1.0, 100.0),
          read_only=True),
    Param('lookahead_s', _D.lookahead_s, 'warn this long (engine time) before entering a barred range',
          range=(0.0, 600.0)),
    Param('approach_margin_rpm', _D.approach_margin_rpm, 'warn at least this close to a barred range',
          range=(0.0, 1000.0)),
)


class MonitorNode(Node):
    def __init__(self, **kwargs):
        super().__init__('tva_monitor', **kwargs)
        declare_table(self, PARAMETERS + _measured.PARAMETERS)
        try:
            self.config = load_config(self.get_parameter('config').value)
        except ConfigError as exc:
            raise SystemExit(f'tva_monitor: {exc}') from None
        self.solver = Solver(self.config)
        self.speeds = prediction_grid(self.config, self.get_parameter('prediction_step_rpm').value)

        self.alarms = AlarmState()                  # debounced levels of every check, approach warning
        self.last_result_time: float | None = None
        self.results_received = 0
        self.gaps: int = 0
        self.last_gap_s = 0.0
        self.solver_restarts = 0
        self._solver_gids: set[bytes] = set()      # /tva/checks publishers seen (endpoint GIDs)
        self._solver_publishers = 0                 # /tva/checks publishers in the graph now
        self._stale_published: bool | None = None   # the staleness last published
        self.speed_rpm = math.nan                   # latest /engine/speed (prediction, approach)
        self._speed_wall: float | None = None       # when it arrived (monotonic s)
        self.solved_speed_rpm = math.nan            # speed of the cycle the latest checks belong to
        self.speed_trend = SpeedTrend()             # (engine time s, r/min) -> rate
        self._pressure_msg: bytes | None = None     # the latest pressure, serialized (CDR)
        self.barred: list[SpeedRange] = []
        self.prediction_error = ''
        self._published_alarm: tuple | None = None

        self.pub_diag = self.create_publisher(DiagnosticArray, T.DIAGNOSTICS.name, T.qos_profile('reliable'))
        self.pub_alarm = self.create_publisher(DiagnosticStatus, T.ALARM.name, T.qos_profile(T.ALARM.qos))
        # the solved cycle's speed comes just before its checks (subscribed first: taken first)
        self.create_subscription(Float64, T.SCALAR_SPEED.name, self._on_solved_speed,
                                 T.qos_profile(T.SCALAR_SPEED.qos, depth=200))
        self.create_subscription(Float64MultiArray, T.CHECKS.name, self._on_checks, T.qos_profile(T.CHECKS.qos, depth=200))
        self.create_subscription(Float64, T.SPEED.name, self._on_speed, T.qos_profile(T.SPEED.qos))
        # condition monitoring: the misfire / imbalance alarm, and the film temperature the solver
        # runs with (the prediction uses it too)
        self.model_film_C = math.nan
        self.pub_envelope = self.create_publisher(Float64MultiArray, T.ENVELOPE.name, T.qos_profile(T.ENVELOPE.qos))
        self.create_subscription(Float64MultiArray, T.CYLINDER_IMEP.name, self._on_cylinder_imep,
                                 T.qos_profile(T.CYLINDER_IMEP.qos, depth=200))
        self.create_subscription(Float64MultiArray, T.DAMPER_TEMPERATURE.name, self._on_damper_temperature,
                                 T.qos_profile(T.DAMPER_TEMPERATURE.qos))
        # raw: only the latest pressure is used, once per prediction; deserializing every cycle's
        # (cylinders x N) array would cost more than everything else the monitor does
        self.create_subscription(Float64MultiArray, T.PRESSURE.name, self._on_pressure, T.qos_profile(T.PRESSURE.qos),
                                 raw=True)
        self.create_timer(self.get_parameter('diagnostics_period_s').value, self.publish_diagnostics)
        # wall-clock (steady) timers: with use_sim_time a ROS-time timer stops when /clock stops,
        # which is exactly when the inputs go STALE; the watchdog then also keeps /diagnostics going
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._last_diag_wall = time.monotonic()
        self.create_timer(WATCHDOG_PERIOD_S, self._watchdog, clock=self._steady)
        self.create_timer(GRAPH_PERIOD_S, self._watch_solver, clock=self._steady)
        # the prediction (a sweep of ~0.1 s) runs in a worker thread, started by the timer when
        # the previous one is done: checks, diagnostics and /clock are handled meanwhile
        self._lock = threading.RLock()
        self._predicting = threading.Event()
        self.measured = _measured.MonitorMeasured(self, self.alarms, self._lock, self._on_measured_change)
        self.create_timer(self.get_parameter('prediction_period_s').value, self._start_prediction)
        self.publish_alarm(force=True)

    def progress(self) -> int:
        """Solver results taken so far: the stop drains the queue until this stays the same."""
        return self.results_received

    # ---------------------------------------------------------------- inputs
    def _engine_time(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_speed(self, msg: Float64) -> None:
        if math.isfinite(msg.data) and msg.data > 0:
            self.speed_rpm = msg.data
            self._speed_wall = time.monotonic()
            self.speed_trend.add(self._engine_time(), msg.data)

    def _on_solved_speed(self, msg: Float64) -> None:
        self.solved_speed_rpm = msg.data
        # /engine/speed is best effort (and its endpoints may match seconds late): without it,
        # the solved cycles' speed (reliable, one cycle behind) drives the approach warning
        if not self._engine_speed_fresh() and math.isfinite(msg.data) and msg.data > 0:
            self.speed_trend.add(self._engine_time(), msg.data)

    def _engine_speed_fresh(self) -> bool:
        return self._speed_wall is not None and time.monotonic() - self._speed_wall < SPEED_FRESH_S

    def current_speed_rpm(self) -> float:
        """The engine speed now: /engine/speed if it is arriving, else the last solved cycle's."""
        return self.speed_rpm if self._engine_speed_fresh() else self.solved_speed_rpm

    def _on_pressure(self, raw: bytes) -> None:
        self._pressure_msg = raw            # deserialized and decoded only when the prediction runs

    def _on_cylinder_imep(self, msg: Float64MultiArray) -> None:
        try:
            axes, data = decode_labelled(msg)
            q = axes[1][1]
            rate, flags, loss = (data[:, q.index(k)] for k in ('misfire_rate_per_1000', 'imbalanced', 'imbalance_loss'))
        except (ValueError, IndexError) as exc:
            self.get_logger().warning(f'malformed {T.CYLINDER_IMEP.name}: {exc}', throttle_duration_sec=2.0)
            return
        mis, imb = misfire_alarm(rate, flags > 0.5, loss)
        with self._lock:
            changed = self.alarms.set_condition('misfire', mis) | self.alarms.set_condition('imbalance', imb)
            if changed:
                self.publish_alarm()

    def _on_damper_temperature(self, msg: Float64MultiArray) -> None:
        try:
            axes, data = decode_labelled(msg)
            if data.shape[0]:
                self.model_film_C = float(data[0, axes[1][1].index('model_C')])
        except (ValueError, IndexError) as exc:
            self.get_logger().warning(f'malformed {T.DAMPER_TEMPERATURE.name}: {exc}', throttle_duration_sec=2.0)

    def _on_checks(self, msg: Float64MultiArray) -> None:
        with self._lock:
            self._update_checks(msg)

    def _update_checks(self, msg: Float64MultiArray) -> None:
        now = time.monotonic()
        resumed = self.stale()
        if self.last_result_time is not None and resumed:
            self.gaps += 1
            self.last_gap_s = now - self.last_result_time
            self.get_logger().warning(f'solver results resumed after {self.last_gap_s:.1f} s (gap {self.gaps})')
        self.last_result_time = now
        self.results_received += 1
        try:
            axes, data = decode_labelled(msg)
            names = axes[0][1]
            if data.shape != (len(names), 3):
                raise ValueError(f'checks array shape {data.shape} does not match {len(names)} names x 3')
        except ValueError as exc:
            self.get_logger().warning(f'malformed /tva/checks: {exc}', throttle_duration_sec=2.0)
            return
        self.alarms.debounce = self.get_parameter('debounce_cycles').value
        self.alarms.hysteresis = self.get_parameter('hysteresis').value
        changed = self.alarms.update(names, data)
        if changed or resumed:
            self._publish_diagnostics()
        self.publish_alarm()

    def _on_measured_change(self) -> None:
        with self._lock:
            self._publish_diagnostics()
            self.publish_alarm()

    # ---------------------------------------------------------------- faults
    def _watchdog(self) -> None:
        """STALE as soon as stale_timeout_s has passed without results (not at the next 1 s tick)."""
        with self._lock:
            stale = self.stale()
            if stale == self._stale_published:
                # the ROS-time timer stands still while /clock does (use_sim_time): publish anyway
                if time.monotonic() - self._last_diag_wall > 1.5 * self.get_parameter('diagnostics_period_s').value:
                    self._publish_diagnostics()
                return
            if stale and self.last_result_time is not None:
                self.get_logger().warning(
                    f'no results from tva_solver for {time.monotonic() - self.last_result_time:.1f} s: STALE')
            self._publish_diagnostics()
            self.publish_alarm()

    def _watch_solver(self) -> None:
        """Count solver restarts: a /tva/checks publisher appears after another one was seen."""
        try:
            infos = self.get_publishers_info_by_topic(T.CHECKS.name)
        except Exception as exc:          # the graph cannot be read while shutting down
            self.get_logger().debug(f'graph query failed: {exc}')
            return
        gids = {bytes(i.endpoint_gid) for i in infos}
        with self._lock:
            new = gids - self._solver_gids
            if new and self._solver_gids:
                self.solver_restarts += len(new)
                self.get_logger().warning(f'{self._restart_text()}: carrying on with the new solver')
            self._solver_gids |= new
            if self._solver_publishers and not gids:
                self.get_logger().warning('tva_solver is gone (no /tva/checks publisher)')
            changed = len(gids) != self._solver_publishers or new
            self._solver_publishers = len(gids)
            if changed and self._solver_gids:
                self._publish_diagnostics()

    def _restart_text(self) -> str:
        n = self.solver_restarts
        return f"tva_solver restarted ({n} restart{'s' if n != 1 else ''})"

    # ---------------------------------------------------------------- prediction
    def speed_rate(self) -> float:
        """Speed change rate (r/min per engine second) over the last ~2 s of speed messages."""
        return self.speed_trend.rate_rpm_per_s()

    def _start_prediction(self) -> None:
        if self._pressure_msg is None or self._predicting.is_set():
            return
        self._predicting.set()
        threading.Thread(target=self._predict_worker, name='tva_prediction', daemon=True).start()

    def _predict_worker(self) -> None:
        try:
            self.predict()
        except Exception as exc:          # never let the worker die silently
            self.prediction_error = f'{type(exc).__name__}: {exc}'
            self.get_logger().error(f'prediction failed: {self.prediction_error}')
        finally:
            self._predicting.clear()

    def predict(self) -> None:
        """Barred speed ranges at the current pressure, and the approach warning."""
        raw = self._pressure_msg
        if raw is None:
            return
        try:
            pressure = decode_pressure(deserialize_message(raw, Float64MultiArray), self.config.engine.cylinders)
            self.solver.validate(np.array([1.0]), pressure[None])
            film = self.model_film_C        # the film temperature the solver runs with (film_feedback)
            predictor = self.solver if math.isnan(film) else prediction_solver(self.solver, film)
            barred = predict_barred_ranges(predictor, pressure, self.speeds)
        except InputError as exc:
            self.prediction_error = str(exc)
            return
        speed = self.current_speed_rpm()
        approach = None
        if math.isfinite(speed):
            approach = approach_warning(barred, speed, self.speed_rate(), self.get_parameter('lookahead_s').value,
                                        self.get_parameter('approach_margin_rpm').value)
        # the safe operating envelope of the ranges the alarm shows: what makes them pass
        barred, approach, envelopes = advise(predictor, pressure, barred, speed, approach,
                                             self.get_parameter('prediction_step_rpm').value, envelopes=True,
                                             previous=self.barred)
        if envelopes:
            self.pub_envelope.publish(envelope_message(envelopes))
        with self._lock:
            self.barred, self.prediction_error = barred, ''
            self.alarms.barred = barred
            self.alarms.approach = approach
            self.publish_alarm()

    # ---------------------------------------------------------------- outputs
    def stale(self) -> bool:
        return (self.last_result_time is None
                or time.monotonic() - self.last_result_time > self.get_parameter('stale_timeout_s').value)

    def alarm(self) -> Alarm:
        """The current alarm (tva_ros.monitoring.alarms: the rule tva analyze and the console share)."""
        stale = None
        if self.stale():
            stale = ('no results from tva_solver' if self.last_result_time is None else
                     f'no results from tva_solver for {time.monotonic() - self.last_result_time:.1f} s')
        return self.alarms.alarm(self.solved_speed_rpm, stale)

    def publish_alarm(self, force: bool = False) -> None:
        """Latched /tva/alarm, republished when its level, kind, subject or the barred ranges change."""
        alarm = self.alarm()
        key = alarm.key + (tuple((r.low_rpm, r.high_rpm) for r in self.barred),)
        if not force and key == self._published_alarm:
            return
        self._published_alarm = key
        self.pub_alarm.publish(alarm_status(alarm, self.barred, speed_rpm=self.current_speed_rpm(),
                                            speed_rate_rpm_per_s=self.speed_rate()))
        if alarm.level in (Level.WARN, Level.ERROR):
            self.get_logger().warning(f'ALARM {alarm.level.name}: {alarm.message}')

    def publish_diagnostics(self) -> None:
        with self._lock:
            self._publish_diagnostics()

    def _publish_diagnostics(self) -> None:
        stale = self.stale()
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        for name, state in sorted(self.alarms.states.items()):
            value, warn, error = self.alarms.latest[name]
            arr.status.append(check_status(name, None if stale else state.level, value, warn, error,
                                           self.solved_speed_rpm))
        inputs = DiagnosticStatus(name='tva_monitor: inputs', hardware_id=HARDWARE_ID)
        inputs.level = DiagnosticStatus.STALE if stale else DiagnosticStatus.OK
        message = self.alarm().message if stale else 'receiving solver results'
        if stale and self._solver_gids and not self._solver_publishers:
            message += ' (tva_solver is not running)'
        if self.solver_restarts:
            message += f'; {self._restart_text()}'
        inputs.message = message
        inputs.values = _kv(results_received=str(self.results_received), gaps=str(self.gaps),
                            last_gap_s=self.last_gap_s, solver_restarts=str(self.solver_restarts),
                            solver_publishers=str(self._solver_publishers))
        arr.status.append(inputs)
        self._stale_published = stale
        self._last_diag_wall = time.monotonic()
        pred = DiagnosticStatus(name='tva_monitor: prediction', hardware_id=HARDWARE_ID)
        if self.prediction_error:
            pred.level, pred.message = DiagnosticStatus.WARN, f'prediction failed: {self.prediction_error}'
        elif self.alarms.approach is not None:
            pred.level, pred.message = DiagnosticStatus.WARN, f'approaching {self.alarms.approach.describe()}'
        else:
            pred.level = DiagnosticStatus.OK
            pred.message = f'{len(self.barred)} barred speed range(s)' if self._pressure_msg else 'waiting for pressure'
        pred.values = [KeyValue(key=f'barred_range[{i}]', value=r.describe()) for i, r in enumerate(self.barred)]
        arr.status.append(pred)
        arr.status += self.measured.statuses()
        self.pub_diag.publish(arr)


def main(args: list[str] | None = None) -> int:
    return run_node(MonitorNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
