"""``tva_source``: a simulated indicating system and dyno speed signal for tva_ros.

Each engine cycle it publishes ``/engine/speed`` (std_msgs/Float64, r/min) and then
``/engine/cylinder_pressure`` (labelled Float64MultiArray, (n_cyl, N) bar abs, rows in
cylinder-number order, each relative to that cylinder's own firing TDC), with the QoS of the
topic contract (``tva_ros.ros.topics``). With ``time_scale`` != 1 it also publishes ``/clock``
(engine time, first), so that nodes with ``use_sim_time`` follow the engine.

A cycle's message is published when the cycle is complete: cycle k covering engine time
[t_k, t_k + 120/n_k] goes out at wall time ``start + (t_k + 120/n_k) / time_scale`` on the
monotonic clock. Deadlines are computed from engine time, not accumulated, so there is no
drift; the next cycle's pressures are computed before waiting. If the node falls more than
0.5 s (wall) behind, it re-anchors and counts an overrun.

    python -m tva_ros.ros.nodes.source --ros-args -p profile:=ramp -p ramp_from_rpm:=1000.0 \
        -p ramp_to_rpm:=2550.0 -p ramp_rate_rpm_per_s:=50.0 -p time_scale:=10.0

``wait_for_subscribers`` (N > 0) holds engine time at 0 until N subscribers are matched on the
pressure topic (and ``topics.DISCOVERY_SETTLE_S`` more, for them to match this side), so that a
recorder or a test sees the profile from its first cycle.

Exit codes: 0 after Ctrl-C / SIGTERM or at the end of the profile with ``stop_at_end``;
2 for an invalid parameter, configuration or schedule (the error is logged).
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import replace
from typing import Any

from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64

from tva_ros.core.config import ConfigError, load_config
from tva_ros.core.errors import ParameterError
from tva_ros.core.pressure import make_pressure_model
from tva_ros.ros import topics
from tva_ros.ros.messages import encoder_message, pressure_message
from tva_ros.ros.nodes._run import Param, declare_checked, run_node
from tva_ros.sim.clock import CycleClock
from tva_ros.sim.cycle_pressure import CyclePressure
from tva_ros.sim.perturbations import Perturbation
from tva_ros.sim.schedule import Ramp, Schedule, ScheduleError, Steady, load_schedule, resolve_schedule_path

NODE_NAME = 'tva_source'
PROFILES = ('steady', 'ramp', 'schedule')
PRESSURE_MODELS = ('digitised', 'synthetic')
MAX_LAG_S = 0.5          # wall seconds behind schedule before re-anchoring
STATUS_PERIOD_S = 5.0    # wall seconds between status log lines


class SourceError(ParameterError):
    """Invalid parameters, configuration or schedule: the node cannot start (or a change is refused)."""


#: The node's parameters. ``profile`` is declared first: the set-points of the steady profile
#: (``STEADY_SETPOINTS``) may be changed at run time with profile steady, and are read-only else.
PARAMETERS = (
    Param('config', 'rubber', "engine configuration: variant 'none' | 'viscous' | 'rubber' or a YAML path",
          read_only=True),
    Param('pressure_model', 'synthetic', "'digitised' (paper Fig. 18/19) or 'synthetic' (single-zone cycle)",
          read_only=True),
    Param('profile', 'steady', "'steady' (speed_rpm, load), 'ramp' (ramp_*), 'schedule' (schedule_file)",
          read_only=True),
    Param('speed_rpm', 1800.0, 'steady speed (r/min); may be changed at run time with profile steady',
          range=(100.0, 5000.0)),
    Param('duration_s', 0.0, 'steady profile: duration in engine seconds (0 = unlimited)', range=(0.0, 1.0e7),
          read_only=True),
    Param('ramp_from_rpm', 1000.0, 'ramp profile: start speed (r/min)', range=(100.0, 5000.0), read_only=True),
    Param('ramp_to_rpm', 2550.0, 'ramp profile: end speed (r/min); below ramp_from_rpm = run-down',
          range=(100.0, 5000.0), read_only=True),
    Param('ramp_rate_rpm_per_s', 50.0, 'ramp profile: speed rate (r/min per s of engine time)',
          range=(0.1, 10000.0), read_only=True),
    Param('schedule_file', '', 'schedule profile: YAML schedule (path, or the file name of a shipped schedule)',
          read_only=True),
    Param('load', 1.0, 'fraction of full-load torque (steady and ramp profiles; the schedule file has its own)',
          range=(0.0, 1.2)),
    Param('samples_per_cycle', 720, 'pressure samples per 720 deg cycle (N)', range=(50, 7200), read_only=True),
    Param('time_scale', 1.0, 'engine time / wall time; != 1 also publishes /clock with engine time',
          range=(0.1, 100.0), read_only=True),
    Param('cylinder_variation_pct', 0.0, 'fixed cylinder-to-cylinder spread of the pressure above crankcase (+- %)',
          range=(0.0, 20.0), read_only=True),
    Param('cycle_variation_pct', 0.0, 'cycle-to-cycle variation (std, %) of the pressure above crankcase',
          range=(0.0, 20.0)),
    Param('noise_bar', 0.0, 'gaussian measurement noise (std, bar)', range=(0.0, 10.0)),
    Param('misfire_cylinder', 0, 'misfiring cylinder number (0 = none): its trace is the motored curve',
          range=(0, 16)),
    Param('misfire_probability', 1.0, 'probability of a misfire per cycle (1 = always)', range=(0.0, 1.0)),
    Param('seed', 0, 'random seed of the perturbations (-1 = from OS entropy)', range=(-1, 2**31 - 1),
          read_only=True),
    Param('wait_for_subscribers', 0, 'hold engine time at 0 until this many subscribers on the pressure topic',
          range=(0, 100), read_only=True),
    Param('loop', False, 'repeat the profile when it ends', read_only=True),
    Param('stop_at_end', False, 'exit (code 0) when the profile ends; otherwise hold the final point',
          read_only=True),
    Param('encoder_wheel', '', "publish /engine/crank_encoder from this wheel: '60-2', '36-1', '360', 'zebra:90' "
          "('' = no encoder)", read_only=True),
    Param('encoder_true_parameters', '', "the true engine the encoder measures, 'name=value,...' "
          "(absolute_damping_Nms_per_rad=3.0, viscous_damper.viscosity_rel=0.62, ring1.stiffness_rel=0.8; "
          "'' = the configuration)", read_only=True),
    Param('encoder_pitch_error_deg', 0.01, 'fixed tooth-pitch errors of the wheel (rms, deg)', range=(0.0, 1.0),
          read_only=True),
    Param('encoder_jitter_s', 0.2e-6, 'edge timing jitter (rms, s)', range=(0.0, 1e-4), read_only=True),
    Param('encoder_counter_hz', 80.0e6, 'edge timestamp counter frequency (Hz; 0 = exact times)',
          range=(0.0, 1e10), read_only=True),
)
STEADY_SETPOINTS = ('speed_rpm', 'load')


class SourceNode(Node):
    """Publishes one speed and one pressure message per engine cycle (see module docstring).

    The cycle loop (a thread) starts when an executor first spins the node, and stops in
    ``close()``. Bad parameters raise SystemExit with the problem named (exit code 2).
    """

    def __init__(self, **kwargs: Any):
        super().__init__(NODE_NAME, **kwargs)
        try:
            self._setup()
        except SourceError as exc:
            self.destroy_node()
            raise SystemExit(f'{NODE_NAME}: {exc}') from None
        except BaseException:
            self.destroy_node()
            raise

    # ------------------------------------------------------------------ set-up
    def _declare_parameters(self) -> dict[str, Any]:
        """Declare the table, ``profile`` first (it decides whether the steady set-points are writable)."""
        table = {p.name: p for p in PARAMETERS}
        profile = table['profile']
        self._profile = declare_checked(self, profile.name, profile.default, profile.descriptor()).value
        values = {'profile': self._profile}
        for p in PARAMETERS:
            if p.name in STEADY_SETPOINTS:
                p = replace(p, read_only=self._profile != 'steady')
            if p.name != 'profile':
                values[p.name] = declare_checked(self, p.name, p.default, p.descriptor()).value
        return values

    def _setup(self) -> None:
        values = self._declare_parameters()
        self.params = values
        if self._profile not in PROFILES:
            raise SourceError(f"parameter profile: {self._profile!r} is not one of {', '.join(PROFILES)}")
        if values['pressure_model'] not in PRESSURE_MODELS:
            raise SourceError(f"parameter pressure_model: {values['pressure_model']!r} is not one of "
                              f"{', '.join(PRESSURE_MODELS)}")
        try:
            self.config = load_config(values['config'])
        except ConfigError as exc:
            raise SourceError(f'parameter config: {exc}') from None
        engine = self.config.engine
        self.engine = engine
        if values['misfire_cylinder'] > engine.cylinders:
            raise SourceError(f"parameter misfire_cylinder: {values['misfire_cylinder']}: the engine has "
                              f'cylinders 1..{engine.cylinders} (0 = none)')
        self.schedule = self._build_schedule(values)
        self._check_speeds(self.schedule, {'steady': 'parameter speed_rpm',
                                           'ramp': 'parameters ramp_from_rpm / ramp_to_rpm',
                                           'schedule': f"schedule_file {values['schedule_file']}"}[self._profile])

        seed = values['seed']
        self.pressure = CyclePressure(engine, make_pressure_model(values['pressure_model'], engine),
                                      values['samples_per_cycle'], self._perturbation(values),
                                      seed=None if seed < 0 else seed)
        t0 = time.perf_counter()
        self.pressure.prepare(self.schedule)
        prep_ms = (time.perf_counter() - t0) * 1e3
        self.encoder = self._encoder_source(values, seed)
        self.cycle_clock = CycleClock(self.schedule, loop=values['loop'])
        self.time_scale = float(values['time_scale'])
        self.publish_clock = self.time_scale != 1.0

        self.pub_speed = self.create_publisher(Float64, topics.SPEED.name, topics.qos_profile(topics.SPEED.qos))
        self.pub_pressure = self.create_publisher(
            topics.message_class(topics.PRESSURE.type), topics.PRESSURE.name, topics.qos_profile(topics.PRESSURE.qos))
        self.pub_encoder = (self.create_publisher(topics.message_class(topics.ENCODER.type), topics.ENCODER.name,
                                                  topics.qos_profile(topics.ENCODER.qos))
                            if self.encoder is not None else None)
        self.pub_clock = (self.create_publisher(Clock, topics.CLOCK.name, topics.qos_profile(topics.CLOCK.qos))
                          if self.publish_clock else None)

        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.finished = threading.Event()
        self.cycles_published = 0
        self.overruns = 0
        self._thread: threading.Thread | None = None
        self.add_on_set_parameters_callback(self._on_set)
        self.add_post_set_parameters_callback(self._post_set)
        self._start_timer = self.create_timer(0.0, self._start_when_spun)
        self.get_logger().info(
            f"config {self.config.variant} ({engine.name}), model {values['pressure_model']}, "
            f"profile {self._profile}: {self._describe(self.schedule)}, N = {values['samples_per_cycle']}, "
            f"time_scale {self.time_scale:g}{' (publishing /clock)' if self.publish_clock else ''}, "
            f"traces precomputed in {prep_ms:.0f} ms")

    def _encoder_source(self, v: dict, seed: int):
        """The encoder channel (``sim.measured_run.EncoderSource``), or None without ``encoder_wheel``."""
        if not v['encoder_wheel']:
            return None
        from tva_ros.measurement.calibration import CalibrationError
        from tva_ros.sim.measured_run import EncoderSource, parse_wheel
        truth = {}
        for item in (i.strip() for i in v['encoder_true_parameters'].split(',')):
            if item:
                name, _, value = item.partition('=')
                try:
                    truth[name.strip()] = float(value)
                except ValueError:
                    raise SourceError(f"parameter encoder_true_parameters: {item!r} is not 'name=value'") from None
        try:
            return EncoderSource(self.config, truth, parse_wheel(v['encoder_wheel']),
                                 pitch_rms_deg=v['encoder_pitch_error_deg'], jitter_s=v['encoder_jitter_s'],
                                 counter_hz=v['encoder_counter_hz'] or None, seed=None if seed < 0 else seed + 1)
        except (ValueError, CalibrationError) as exc:
            raise SourceError(f'encoder: {exc}') from None

    @staticmethod
    def _perturbation(v: dict) -> Perturbation:
        return Perturbation(cylinder_variation_pct=v['cylinder_variation_pct'],
                            cycle_variation_pct=v['cycle_variation_pct'], noise_bar=v['noise_bar'],
                            misfire_cylinder=v['misfire_cylinder'], misfire_probability=v['misfire_probability'])

    @staticmethod
    def _describe(s: Schedule) -> str:
        lo, hi = s.speed_range()
        span = f'{lo:g} r/min' if lo == hi else f'{lo:g} .. {hi:g} r/min'
        dur = 'unlimited' if math.isinf(s.duration_s) else f'{s.duration_s:g} s'
        return f'{len(s.segments)} segment(s), {span}, {dur}'

    def _build_schedule(self, v: dict) -> Schedule:
        try:
            if v['profile'] == 'steady':
                duration = v['duration_s'] if v['duration_s'] > 0 else math.inf
                return Schedule([Steady(v['speed_rpm'], duration, v['load'])], name='steady')
            if v['profile'] == 'ramp':
                return Schedule([Ramp(v['ramp_from_rpm'], v['ramp_to_rpm'], v['ramp_rate_rpm_per_s'], v['load'])],
                                name='ramp')
            if not v['schedule_file']:
                raise SourceError('parameter schedule_file: required with profile schedule')
            return load_schedule(resolve_schedule_path(v['schedule_file']))
        except ScheduleError as exc:
            raise SourceError(f"profile {v['profile']}: {exc}") from None

    def _check_speeds(self, schedule: Schedule, what: str) -> None:
        e = self.engine
        lo, hi = schedule.speed_range()
        if lo < e.speed_min_rpm or hi > e.speed_max_rpm:
            span = f'speed {lo:g} r/min is' if lo == hi else f'speeds {lo:g} .. {hi:g} r/min are'
            raise SourceError(f'{what}: {span} outside the engine speed range '
                              f'{e.speed_min_rpm:g} .. {e.speed_max_rpm:g} r/min of config {self.config.source}')

    # ------------------------------------------------------------------ run-time parameters
    def _on_set(self, params: list[Parameter]) -> SetParametersResult:
        v = dict(self.params)
        v.update({p.name: p.value for p in params})
        try:
            if v['misfire_cylinder'] > self.engine.cylinders:
                raise SourceError(f"misfire_cylinder {v['misfire_cylinder']}: the engine has cylinders "
                                  f'1..{self.engine.cylinders}')
            if any(p.name in ('speed_rpm', 'load') for p in params):
                self._check_speeds(self._build_schedule(v), 'speed_rpm')
        except (SourceError, ScheduleError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _post_set(self, params: list[Parameter]) -> None:
        names = {p.name for p in params}
        self.params.update({p.name: p.value for p in params})
        with self._lock:
            self.pressure.set_perturbation(self._perturbation(self.params))
            if names & {'speed_rpm', 'load'} and self._profile == 'steady':
                schedule = self._build_schedule(self.params)
                self.pressure.prepare(schedule)
                self.cycle_clock.set_schedule(schedule)
                self.schedule = schedule
        self.get_logger().info('set ' + ', '.join(f'{p.name} = {p.value}' for p in params))

    # ------------------------------------------------------------------ cycle loop
    def _start_when_spun(self) -> None:
        """One-shot timer: the cycle loop starts with the first spin of the node."""
        self.destroy_timer(self._start_timer)
        if self._thread is None:
            self.start()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name='tva_source_cycles', daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def close(self) -> None:
        """Stop the cycle loop (before the context goes down: run_node) and log what was published."""
        self.stop()
        wall = max(self.wall_running_s, 1e-9)
        self.get_logger().info(
            f'published {self.cycles_published} cycles in {wall:.2f} s '
            f'({self.cycles_published / wall:.1f}/s; engine time {self.cycle_clock.t:.3f} s, '
            f'overruns {self.overruns})')

    def _next_cycle(self):
        with self._lock:
            try:
                return self.cycle_clock.next_cycle()
            except StopIteration:
                pass
            if self.params['stop_at_end']:
                return None
            speed, load = self.schedule.speed_load_at(self.schedule.duration_s)
            hold = Schedule([Steady(speed, math.inf, load)], name='hold')
            self.get_logger().info(f'profile ended at engine time {self.cycle_clock.t:.2f} s: holding '
                                   f'{speed:g} r/min, load {load:g}')
            self.pressure.prepare(hold)
            self.cycle_clock.set_schedule(hold)
            self.schedule = hold
            return self.cycle_clock.next_cycle()

    def _run(self) -> None:
        log = self.get_logger()
        try:
            self._loop(log)
        except Exception as exc:  # a failure in the loop must not leave a silent zombie node
            if self.context.ok() and not self._stop.is_set():
                log.error(f'cycle loop failed: {type(exc).__name__}: {exc}')
                self.exit_code = 1
        finally:
            self.finished.set()

    def _loop(self, log) -> None:
        speed_msg = Float64()
        clock_msg = Clock()
        ts = self.time_scale
        wanted = self.params['wait_for_subscribers']
        if wanted:
            log.info(f'waiting for {wanted} subscriber(s) on {topics.PRESSURE.name}')
            while self.pub_pressure.get_subscription_count() < wanted:
                if self._stop.wait(0.02) or not self.context.ok():
                    return
            if self._stop.wait(topics.DISCOVERY_SETTLE_S):   # the subscribers match this side in turn
                return
            log.info('subscriber(s) matched: starting the profile')
        eng0 = self.cycle_clock.t
        wall0 = start = time.monotonic()
        status_wall = wall0 + STATUS_PERIOD_S
        status_cycles = 0
        while not self._stop.is_set() and self.context.ok():
            cycle = self._next_cycle()
            if cycle is None:
                log.info(f'profile ended at engine time {self.cycle_clock.t:.3f} s after '
                         f'{self.cycles_published} cycles: stopping')
                break
            with self._lock:
                data = self.pressure.cycle(cycle.speed_rpm, cycle.load)
            msg = pressure_message(data)
            enc_msg = (encoder_message(self.encoder.cycle(cycle.speed_rpm, data))
                       if self.encoder is not None else None)
            t_end = cycle.t_end_s
            deadline = wall0 + (t_end - eng0) / ts
            delay = deadline - time.monotonic()
            if delay > 0.0:
                if self._stop.wait(delay):
                    break
            elif -delay > MAX_LAG_S:
                self.overruns += 1
                wall0 -= delay
                log.warning(f'{-delay:.2f} s behind at {cycle.speed_rpm:.0f} r/min x {ts:g}: '
                            f'cannot keep up, re-anchoring (overrun {self.overruns})',
                            throttle_duration_sec=5.0)
            if self.pub_clock is not None:
                ns = int(round(t_end * 1e9))
                clock_msg.clock.sec, clock_msg.clock.nanosec = divmod(ns, 1_000_000_000)
                self.pub_clock.publish(clock_msg)
            speed_msg.data = float(cycle.speed_rpm)
            self.pub_speed.publish(speed_msg)
            if enc_msg is not None:          # before the pressure of its cycle, as the speed
                self.pub_encoder.publish(enc_msg)
            self.pub_pressure.publish(msg)
            self.cycles_published += 1
            now = time.monotonic()
            self.wall_running_s = now - start
            if now >= status_wall:
                rate = (self.cycles_published - status_cycles) / (now - status_wall + STATUS_PERIOD_S)
                log.info(f'{self.cycles_published} cycles published ({rate:.1f}/s), engine time '
                         f'{t_end:.2f} s, {cycle.speed_rpm:.0f} r/min, load {cycle.load:g}, '
                         f'misfires {self.pressure.misfires}, overruns {self.overruns}')
                status_wall, status_cycles = now + STATUS_PERIOD_S, self.cycles_published

    exit_code = 0
    wall_running_s = 0.0


def main(args: list[str] | None = None) -> int:
    return run_node(SourceNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
