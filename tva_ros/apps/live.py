"""``tva launch`` and ``tva demo``: the three nodes as processes, a live terminal line, a summary.

The nodes run as separate processes under ``launcher.Supervisor`` with one parameter file;
the CLI process runs a small observer node that prints what an operator watches and collects
the alarm history for the closing summary.
"""
from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from tva_ros.apps.launcher import NodeSpec, Supervisor
from tva_ros.core.limits import Level
from tva_ros.monitoring.alarms import Alarm

NODES = ('solver', 'monitor', 'source')          # the source last: the others are up when data flows
SIM_TIME_LIMIT_S = 1e8      # stamps below are sim (engine) time, above wall-clock epoch time


def node_specs(params_file: Path, record_dir: Path | None = None,
               overrides: dict[str, list[str]] | None = None, observer: bool = True) -> list[NodeSpec]:
    """argv of each node: ``python -m tva_ros.ros.nodes.<node> --ros-args --params-file FILE [-p ...]``.

    With ``record_dir`` the recorder node is started first, so that it sees everything.
    """
    specs = []
    nodes = (('recorder',) if record_dir is not None else ()) + NODES
    for node in nodes:
        argv = [sys.executable, '-m', f'tva_ros.ros.nodes.{node}', '--ros-args', '--params-file', str(params_file)]
        extra = list((overrides or {}).get(node, []))
        if node == 'recorder':
            extra.append(f'record_dir:={record_dir}')
        if node == 'source':      # hold the profile until solver, monitor, observer (and recorder) listen
            extra.insert(0, f'wait_for_subscribers:={2 + observer + (record_dir is not None)}')
        for p in extra:
            argv += ['-p', p]
        specs.append(NodeSpec(node, argv))
    return specs


@dataclass
class AlarmEvent:
    wall_s: float
    engine_s: float
    speed_rpm: float
    alarm: Alarm

    @property
    def level(self) -> int:
        return int(self.alarm.level)

    @property
    def message(self) -> str:
        return self.alarm.message


@dataclass
class RunLog:
    """What the observer saw: last values, maxima and the alarm history."""
    latest: dict[str, float] = field(default_factory=dict)
    maxima: dict[str, tuple[float, float]] = field(default_factory=dict)     # name -> (value, speed)
    alarms: list[AlarmEvent] = field(default_factory=list)
    cycles: int = 0
    first_stamp: float | None = None
    engine_s: float = 0.0
    alarm_level: int = 3
    alarm_message: str = 'waiting for the monitor'
    top_orders: list[tuple[float, float]] = field(default_factory=list)
    misfires: dict[int, int] = field(default_factory=dict)           # cylinder -> misfire cycles seen
    misfire_rate: dict[int, float] = field(default_factory=dict)     # cylinder -> latest rate per 1000

    def first(self, level: int) -> AlarmEvent | None:
        return next((a for a in self.alarms if a.level == level), None)

    def first_kind(self, kind: str) -> AlarmEvent | None:
        return next((a for a in self.alarms if a.alarm.kind == kind), None)

    def misfire_text(self) -> str:
        """'misfires: cylinder 3 in 41 cycles (28 per 1000 cycles at the end)', or 'misfires: none'."""
        if not self.misfires:
            return 'misfires: none'
        return 'misfires: ' + ', '.join(f'cylinder {q} in {n} cycles ({self.misfire_rate.get(q, 0.0):.0f} per 1000 '
                                        f'cycles at the end)' for q, n in sorted(self.misfires.items()))


class Observer:
    """rclpy node in the CLI process: subscribes the summary, amplitudes and alarm topics."""

    def __init__(self, log: RunLog):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticStatus
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray

        from tva_ros.ros import topics as T
        from tva_ros.ros.messages import decode_labelled
        self._rclpy = rclpy
        self._decode = decode_labelled
        self.context = rclpy.Context()
        rclpy.init(args=[], context=self.context)
        self.node = Node('tva_observer', context=self.context)
        self.log = log
        self.t0 = time.monotonic()
        self.node.create_subscription(JointState, T.SUMMARY.name, self._on_summary, T.qos_profile(T.SUMMARY.qos))
        self.node.create_subscription(Float64MultiArray, T.AMPLITUDE.name, self._on_amplitude,
                                      T.qos_profile(T.AMPLITUDE.qos))
        self.node.create_subscription(DiagnosticStatus, T.ALARM.name, self._on_alarm, T.qos_profile(T.ALARM.qos))
        self.node.create_subscription(Float64MultiArray, T.CYLINDER_IMEP.name, self._on_cylinder_imep,
                                      T.qos_profile(T.CYLINDER_IMEP.qos))
        # counted by the source's wait_for_subscribers: created once the observer has discovered
        # the solver's and the monitor's publishers, so the run starts when it can see all of it
        self._counted = False
        self._pressure_args = (Float64MultiArray, T.PRESSURE.name, lambda _raw: None, T.qos_profile(T.PRESSURE.qos))
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        from tva_ros.ros import topics as T
        try:
            while self.context.ok():
                self.executor.spin_once(timeout_sec=0.1)
                if not self._counted and self.node.count_publishers(T.SUMMARY.name) \
                        and self.node.count_publishers(T.ALARM.name):
                    time.sleep(0.3)                    # let the matching finish on both sides
                    self.node.create_subscription(*self._pressure_args, raw=True)
                    self._counted = True
        except Exception:          # context shut down while spinning
            pass

    def _on_summary(self, msg) -> None:
        values = dict(zip(msg.name, msg.position))
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        log = self.log
        if log.first_stamp is None:
            # sim time is engine time from the start of the run; wall time counts from the first cycle
            log.first_stamp = 0.0 if stamp < SIM_TIME_LIMIT_S else stamp
        log.engine_s = stamp - log.first_stamp
        log.cycles += 1
        log.latest = values
        speed = values.get('speed_rpm', math.nan)
        for k, v in values.items():
            if k not in ('speed_rpm', 'pulley_max_order', 'solve_time_ms') and v > log.maxima.get(k, (-math.inf,))[0]:
                log.maxima[k] = (v, speed)

    def _on_amplitude(self, msg) -> None:
        axes, data = self._decode(msg)
        stations = axes[1][1]
        col = stations.index('pulley') if 'pulley' in stations else 0
        orders = [float(o) for o in axes[0][1]]
        amp = data[:, col]
        top = sorted(range(len(orders)), key=lambda i: -amp[i])[:3]
        self.log.top_orders = [(orders[i], float(amp[i])) for i in top]

    def _on_cylinder_imep(self, msg) -> None:
        axes, data = self._decode(msg)
        q = axes[1][1]
        mis, rate = data[:, q.index('misfire')], data[:, q.index('misfire_rate_per_1000')]
        for i in range(data.shape[0]):
            if mis[i] > 0.5:
                self.log.misfires[i + 1] = self.log.misfires.get(i + 1, 0) + 1
            if i + 1 in self.log.misfires:
                self.log.misfire_rate[i + 1] = float(rate[i])

    def _on_alarm(self, msg) -> None:
        from tva_ros.ros.diagnostics import alarm_of
        alarm = alarm_of(msg)
        log = self.log
        log.alarm_level, log.alarm_message = int(alarm.level), alarm.message
        log.alarms.append(AlarmEvent(time.monotonic() - self.t0, log.engine_s,
                                     log.latest.get('speed_rpm', math.nan), alarm))

    def close(self) -> None:
        self._rclpy.try_shutdown(context=self.context)
        self.thread.join(timeout=2.0)


def status_line(log: RunLog) -> str:
    v = log.latest
    orders = ' '.join(f'{k:g}:{a:.3f}' for k, a in log.top_orders) or '-'
    return (f't={log.engine_s:6.1f}s  n={v.get("speed_rpm", math.nan):6.0f} r/min  orders(deg) {orders:30s} '
            f'front={v.get("front_end_torque_Nm", math.nan):6.0f} Nm rear={v.get("rear_end_torque_Nm", math.nan):6.0f} Nm '
            f'damper={v.get("damper_power_W", math.nan):6.0f} W  [{Level(log.alarm_level).name}] '
            f'{log.alarm_message[:90]}')


def describe_exit(code: int) -> str:
    """'exit code 3', or for a death by signal 'killed by SIGKILL (exit code 137)'."""
    import signal
    if code > 128:
        try:
            return f'killed by {signal.Signals(code - 128).name} (exit code {code})'
        except ValueError:
            pass
    return f'exit code {code}'


def event_text(sup: Supervisor, index: int) -> str:
    """One line for ``sup.events[index]``: which node, how it ended, what the supervisor did."""
    event = sup.events[index]
    how = 'finished' if event.returncode == 0 else 'exited unexpectedly'
    if event.action == 'restart':
        n = sum(1 for e in sup.events[:index + 1] if e.name == event.name and e.action == 'restart')
        what = f'restarting it (restart {n} of {sup.max_restarts})'
    else:
        what = 'shutting down the other nodes'
        if sup.on_exit == 'restart':
            what = f'no restarts left ({sup.max_restarts} used): ' + what
    return f'[launch] node {event.name} {how}: {describe_exit(event.returncode)}; {what}'


def stop_text(sup: Supervisor) -> str:
    """How every node ended: '[launch] stopped: solver exit code 0, ...'."""
    codes = []
    for child in sup._children:
        rc = None if child.proc is None else child.proc.returncode
        codes.append(f'{child.spec.name} ' + ('not stopped' if rc is None else describe_exit(128 - rc if rc < 0 else rc)))
    return '[launch] stopped: ' + ', '.join(codes)


def alarm_changes(events: Iterable[AlarmEvent], last_key: tuple | None = None
                  ) -> tuple[list[AlarmEvent], tuple | None]:
    """The alarms that start something new, and the key of the last one.

    The latched alarm is republished with new values as the engine moves (and whenever the
    predicted barred ranges shift); the console prints an alarm only when its level, kind or
    subject (``Alarm.key``, carried as KeyValues: no text is parsed) changes.
    """
    out = []
    for event in events:
        if event.alarm.key != last_key:
            out.append(event)
            last_key = event.alarm.key
    return out, last_key


def run_live(specs: list[NodeSpec], *, show_line: bool, node_output, duration_s: float | None = None,
             on_exit: str = 'shutdown', report=print) -> tuple[int, RunLog, Supervisor]:
    """Start the nodes and the observer, print the live line until a node ends, Ctrl-C or duration.

    Every exit of a node (and what the supervisor did: restart or shut the rest down) is reported
    at once through ``report`` (print by default; None: silent), and at the end how each node ended.
    """
    import signal
    log = RunLog()
    sup = Supervisor(specs, output=node_output, on_exit=on_exit)
    observer = Observer(log)
    stop = []
    previous = signal.signal(signal.SIGINT, lambda *_: stop.append(signal.SIGINT))
    prev_term = signal.signal(signal.SIGTERM, lambda *_: stop.append(signal.SIGTERM))
    tty = sys.stdout.isatty()
    t0 = time.monotonic()
    last_print = 0.0
    printed_alarms = 0
    last_key = None
    reported = 0

    def report_events() -> None:
        nonlocal reported
        if report is None:
            return
        for i in range(reported, len(sup.events)):
            report(('\r\033[K' if tty and show_line else '') + event_text(sup, i))
        reported = len(sup.events)
        sys.stdout.flush()
    try:
        sup.start()
        while not stop and sup.poll():
            report_events()
            time.sleep(0.1)
            now = time.monotonic()
            if duration_s is not None and now - t0 > duration_s:
                break
            if not show_line:
                continue
            events = log.alarms[printed_alarms:]
            printed_alarms += len(events)
            changes, last_key = alarm_changes(events, last_key)      # changes, not every re-publication
            for a in changes:
                prefix = '\r\033[K' if tty else ''
                print(f'{prefix}ALARM {a.alarm.level.name} at t={a.engine_s:.1f} s, '
                      f'{a.speed_rpm:.0f} r/min: {a.message}', flush=True)
            if tty:
                print('\r\033[K' + status_line(log)[:220], end='', flush=True)
            elif now - last_print >= 1.0:
                print(status_line(log), flush=True)
                last_print = now
        report_events()
        code = sup.stop(stop[0] if stop else signal.SIGINT)
        if report is not None:
            report(('\r\033[K' if tty and show_line else '') + stop_text(sup))
    finally:
        if tty and show_line:
            print()
        observer.close()
        signal.signal(signal.SIGINT, previous)
        signal.signal(signal.SIGTERM, prev_term)
    return code, log, sup
