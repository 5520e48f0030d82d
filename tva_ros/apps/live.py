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
#: Stop order, upstream first: each node works off what the ones before it sent (the end of a run)
STOP_ORDER = ('source', 'solver', 'monitor', 'recorder')
#: Restarted when they exit (a crashed recorder must not take the monitoring down); the source's
#: end is the end of the run (``tva launch --restart``: the source is restarted as well)
RESTARTED = ('solver', 'monitor', 'recorder')
SIM_TIME_LIMIT_S = 1e8      # stamps below are sim (engine) time, above wall-clock epoch time


def restart_dir(record_dir: Path, restart: int) -> Path:
    """Bag directory of the recorder's ``restart``-th restart: ``<record_dir>_restart<n>`` beside it."""
    return record_dir.with_name(f'{record_dir.name}_restart{restart}')


def node_specs(params_file: Path, record_dir: Path | None = None,
               overrides: dict[str, list[str]] | None = None, observer: bool = True,
               restart_source: bool = False, restart: bool = True) -> list[NodeSpec]:
    """argv of each node: ``python -m tva_ros.ros.nodes.<node> --ros-args --params-file FILE [-p ...]``.

    With ``record_dir`` the recorder node is started first, so that it sees everything; restarted
    after a crash, it records into a new bag beside it (:func:`restart_dir`), the gap between the
    two reported by the launcher and in the new recorder's diagnostics. Solver, monitor and
    recorder are restarted when they exit; the source only with ``restart_source``. With
    ``restart=False`` no node has a policy of its own: the Supervisor's ``on_exit`` decides.
    """
    specs = []
    nodes = (('recorder',) if record_dir is not None else ()) + NODES

    def argv_of(node: str, extra: list[str]) -> list[str]:
        argv = [sys.executable, '-m', f'tva_ros.ros.nodes.{node}', '--ros-args', '--params-file', str(params_file)]
        for p in extra:
            argv += ['-p', p]
        return argv

    for node in nodes:
        extra = list((overrides or {}).get(node, []))
        if node == 'source':      # hold the profile until solver, monitor, observer (and recorder) listen
            extra.insert(0, f'wait_for_subscribers:={2 + observer + (record_dir is not None)}')
        policy = ('restart' if node in RESTARTED or restart_source else 'shutdown') if restart else None
        restart_argv = None
        if node == 'recorder':
            assert record_dir is not None
            base = list(extra)
            extra = base + [f'record_dir:={record_dir}']

            def restart_argv(n: int, base=base, record_dir=record_dir) -> list[str]:
                return argv_of('recorder', base + [f'record_dir:={restart_dir(record_dir, n)}',
                                                   f'continues:={record_dir if n == 1 else restart_dir(record_dir, n - 1)}'])
        specs.append(NodeSpec(node, argv_of(node, extra), on_exit=policy, restart_argv=restart_argv))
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
    solved: int | None = None             # the solver's own count (its diagnostics), not what the console saw
    rejected: int | None = None
    misfires: dict[int, int] = field(default_factory=dict)           # cylinder -> misfire cycles seen
    misfire_rate: dict[int, float] = field(default_factory=dict)     # cylinder -> latest rate per 1000
    calibration: str = ''          # the latest /tva/calibration, in words, with the damper's verdict
    damper_verdict: str = ''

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
        from diagnostic_msgs.msg import DiagnosticArray
        self.node.create_subscription(DiagnosticArray, T.DIAGNOSTICS.name, self._on_diagnostics,
                                      T.qos_profile('reliable', depth=50))
        self.node.create_subscription(Float64MultiArray, T.CYLINDER_IMEP.name, self._on_cylinder_imep,
                                      T.qos_profile(T.CYLINDER_IMEP.qos))
        self.node.create_subscription(Float64MultiArray, T.CALIBRATION.name, self._on_calibration,
                                      T.qos_profile(T.CALIBRATION.qos))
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

    def _on_diagnostics(self, msg) -> None:
        for st in msg.status:
            if st.name == 'tva_solver: input':
                values = {kv.key: kv.value for kv in st.values}
                if 'processed_cycles' in values:
                    self.log.solved = int(values['processed_cycles'])
                    self.log.rejected = int(values.get('rejected_cycles', 0))

    def _on_cylinder_imep(self, msg) -> None:
        axes, data = self._decode(msg)
        q = axes[1][1]
        mis, rate = data[:, q.index('misfire')], data[:, q.index('misfire_rate_per_1000')]
        for i in range(data.shape[0]):
            if mis[i] > 0.5:
                self.log.misfires[i + 1] = self.log.misfires.get(i + 1, 0) + 1
            if i + 1 in self.log.misfires:
                self.log.misfire_rate[i + 1] = float(rate[i])

    def _on_calibration(self, msg) -> None:
        from tva_ros.condition.health import assess_damper, worst
        from tva_ros.measurement.channel import health_estimates
        from tva_ros.ros.messages import decode_calibration
        try:
            cal = decode_calibration(msg)
            w = worst(assess_damper(health_estimates(cal)))
        except Exception:         # noqa: BLE001 - the console shows what it can
            return
        text = '; '.join(f"{n} = {q['value']:.4g} +- {q['std']:.2g} (configured {q['configured']:.4g})"
                         for n, q in cal.items())
        self.log.damper_verdict = w.text if w else ''
        self.log.calibration = text + (f'; damper: {w.text}' if w else '')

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


def terminal_width(default: int = 100) -> int:
    """Columns of the terminal (``COLUMNS`` if set, else the tty's, else ``default``)."""
    import shutil
    return shutil.get_terminal_size((default, 24)).columns


def status_line(log: RunLog, width: int | None = None) -> str:
    """The live line, at most ``width - 1`` characters (default: the terminal's width).

    A line as wide as the terminal wraps on most terminals, and ``\\r`` then rewrites only its
    last row: the line would scroll and repeat instead of updating in place. Fields are kept by
    importance (engine time, speed, alarm level, end torques, damper power, largest orders) and
    the alarm text gets the rest of the width.
    """
    width = terminal_width() if width is None else width
    room = max(20, width - 1)
    v = log.latest
    level = f'[{Level(log.alarm_level).name}]'
    fields = {   # display order; importance is the order of `keep` below
        't': f't={log.engine_s:6.1f}s',
        'n': f'n={v.get("speed_rpm", math.nan):5.0f} r/min',
        'orders': 'orders(deg) ' + (' '.join(f'{k:g}:{a:.3f}' for k, a in log.top_orders) or '-'),
        'front': f'front={v.get("front_end_torque_Nm", math.nan):5.0f} Nm',
        'rear': f'rear={v.get("rear_end_torque_Nm", math.nan):5.0f} Nm',
        'damper': f'damper={v.get("damper_power_W", math.nan):4.0f} W',
        'level': level,
    }
    keep = ['t', 'n', 'level', 'rear', 'front', 'damper', 'orders']
    message = log.alarm_message
    # the first 30 characters of the alarm text count for more than the order list
    budget = room - min(len(message) + 1, 31) if message else room
    chosen: list[str] = []
    for i, name in enumerate(keep):
        trial = chosen + [name]
        if len('  '.join(fields[k] for k in fields if k in trial)) <= (room if i < 3 else budget):
            chosen = trial
    line = '  '.join(fields[k] for k in fields if k in chosen)
    rest = room - len(line) - 1
    if rest >= 8 and message:
        line += ' ' + (message if len(message) <= rest else message[:rest - 3] + '...')
    return line[:room]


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
        spec = next((s for s in sup.specs if s.name == event.name), None)
        if spec is not None and spec.restart_argv is not None:
            new_dir = next((a.split(':=', 1)[1] for a in spec.restart_argv(n) if a.startswith('record_dir:=')), None)
            if new_dir:
                what += f', recording continues in {new_dir} (the gap is lost)'
        if event.name != 'source':
            what += '; the other nodes carry on'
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
    sup = Supervisor(specs, output=node_output, on_exit=on_exit,
                     stop_order=[n for n in STOP_ORDER if n in {s.name for s in specs}])
    observer = Observer(log)
    stop = []
    def on_signal(signum, _frame) -> None:
        if stop:               # a second signal: do not wait any longer
            sup.kill()
        stop.append(signum)
    previous = signal.signal(signal.SIGINT, on_signal)
    prev_term = signal.signal(signal.SIGTERM, on_signal)
    prev_hup = signal.signal(signal.SIGHUP, on_signal)      # a dropped ssh session: a clean stop
    tty = sys.stdout.isatty()
    t0 = time.monotonic()
    last_print = 0.0
    printed_alarms = 0
    printed_verdict = None
    last_key = None
    reported = 0
    line_open = False        # the live line is on screen without its newline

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
            verdict = log.damper_verdict.split(' (95 %')[0]
            if log.calibration and verdict != printed_verdict:      # the first estimate, a new verdict
                printed_verdict = verdict
                print(f"{chr(13) + chr(27) + '[K' if tty else ''}CALIBRATION at t={log.engine_s:.1f} s: "
                      f'{log.calibration}', flush=True)
            if tty:
                print('\r\033[K' + status_line(log), end='', flush=True)
                line_open = True
            elif now - last_print >= 1.0:
                print(status_line(log), flush=True)
                last_print = now
        if show_line and tty:       # the final state stays on screen above what follows
            print('\r\033[K' + status_line(log), flush=True)
            line_open = False
        elif show_line:
            print(status_line(log), flush=True)
        if show_line and log.calibration:
            print(f'calibration (final): {log.calibration}', flush=True)
        report_events()
        code = sup.stop(signal.SIGINT if not stop or stop[0] == signal.SIGHUP else stop[0])
        if report is not None:
            report(('\r\033[K' if tty and show_line else '') + stop_text(sup))
        time.sleep(0.3)        # the solver's last diagnostics (its final counts) reach the observer
    finally:
        sup.close()
        if line_open:
            print()
        observer.close()
        signal.signal(signal.SIGINT, previous)
        signal.signal(signal.SIGTERM, prev_term)
        signal.signal(signal.SIGHUP, prev_hup)
    return code, log, sup
