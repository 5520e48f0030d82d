"""Faults with real node processes over real Fast DDS: the inputs stop, the solver dies.

* the source stops: the monitor's 'tva_monitor: inputs', every check and /tva/alarm go STALE
  at stale_timeout_s (1.5 s) after the last result, not up to a diagnostics period later; they
  recover on their own when the source comes back ('results resumed', counted in gaps);
* the solver's own 'tva_solver: input' goes STALE when no pressure arrived for 2 s (needs the
  solver change, see test_solver_reports_stale);
* kill -9 of the solver under Supervisor(on_exit='restart'): restarted, the monitor reports
  'tva_solver restarted (1 restart)' and carries on, results resume (outage measured);
* on_exit='shutdown': the exit is reported (ExitEvent with code 137) and the other nodes are
  stopped cleanly (exit code 0); `tva launch --restart` prints the events as they happen.

Every wait is bounded; conftest.py gives the session its own ROS_DOMAIN_ID on localhost.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Callable

import pytest

rclpy = pytest.importorskip('rclpy')

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402

from tva_ros.ros import topics as T  # noqa: E402
from tva_ros.apps.launcher import ExitEvent  # noqa: E402
from tva_ros.apps.live import node_specs  # noqa: E402
from tva_ros.ros.nodes.monitor import GRAPH_PERIOD_S  # noqa: E402

from graph_support import NodeGraph, SpinningNode, by_name, kv, level_of  # noqa: E402
from graph_support import write_params as params_file  # noqa: E402

START_TIMEOUT_S = 30.0
STALE_TIMEOUT_S = 1.5            # the monitor's and the solver's default stale_timeout_s
STALE_SLACK_S = 0.5              # watchdog period 0.1 s + DDS + a busy 2-core machine
STALE = DiagnosticStatus.STALE
OK = DiagnosticStatus.OK


def write_params(path: Path, **source: Any) -> Path:
    src = dict(profile='steady', speed_rpm=1800.0, pressure_model='synthetic', load=1.0, time_scale=1.0)
    src.update(source)
    return params_file(path, {'config': 'rubber'}, tva_source=src)


class Probe(SpinningNode):
    """Test node in its own Context: /diagnostics statuses by name, alarm, checks, summary, modes."""

    def __init__(self) -> None:
        super().__init__('tva_fault_probe')
        self.status: dict[str, list[tuple[float, Any]]] = defaultdict(list)
        self.topic: dict[str, list[tuple[float, Any]]] = defaultdict(list)
        self.lock = threading.Lock()
        n = self.node
        n.create_subscription(DiagnosticArray, T.DIAGNOSTICS.name, self._on_diag, T.qos_profile('reliable', depth=50))
        for topic in (T.ALARM, T.CHECKS, T.SUMMARY, T.MODES):
            n.create_subscription(T.message_class(topic.type), topic.name,
                                  lambda m, _n=topic.name: self._store(_n, m), T.qos_profile(topic.qos))
        # counted by the source's wait_for_subscribers (node_specs counts an observer)
        n.create_subscription(T.message_class(T.PRESSURE.type), T.PRESSURE.name, lambda _m: None,
                              T.qos_profile(T.PRESSURE.qos), raw=True)

    def _store(self, name: str, msg: Any) -> None:
        with self.lock:
            self.topic[name].append((time.monotonic(), msg))

    def _on_diag(self, arr: DiagnosticArray) -> None:
        t = time.monotonic()
        with self.lock:
            for st in arr.status:
                self.status[st.name].append((t, st))

    def statuses(self, name: str, since: float = 0.0) -> list[tuple[float, Any]]:
        with self.lock:
            return [(t, s) for t, s in self.status[name] if t >= since]

    def msgs(self, name: str, since: float = 0.0) -> list[tuple[float, Any]]:
        with self.lock:
            return [(t, m) for t, m in self.topic[name] if t >= since]

    def first_status(self, name: str, cond: Callable[[Any], bool], since: float = 0.0):
        return next(((t, s) for t, s in self.statuses(name, since) if cond(s)), None)

@pytest.fixture
def probe():
    p = Probe()
    try:
        yield p
    finally:
        p.close()


@pytest.fixture
def nodes():
    n = NodeGraph(poll_supervisors=True)
    try:
        yield n
    finally:
        n.stop()


def inputs_level(probe: Probe, level: bytes, since: float = 0.0):
    return probe.first_status('tva_monitor: inputs', lambda s: level_of(s) == level, since)


# ----------------------------------------------------------------------------- source stops

def test_source_stop_goes_stale_and_recovers(tmp_path, probe, nodes):
    specs = node_specs(write_params(tmp_path / 'params.yaml'))
    nodes.start(by_name(specs, 'solver', 'monitor'))
    nodes.wait(lambda: probe.msgs(T.MODES.name) and probe.msgs(T.ALARM.name), START_TIMEOUT_S,
               'solver and monitor up (latched modes and alarm)')
    source = nodes.start(by_name(specs, 'source'))
    nodes.wait(lambda: inputs_level(probe, OK), 20.0, "'tva_monitor: inputs' OK")
    nodes.wait(lambda: len(probe.msgs(T.CHECKS.name)) >= 30, 10.0, '30 cycles of /tva/checks')

    # ---- the source stops
    t_stop = time.monotonic()
    assert source.stop() == 0
    t_stopped = time.monotonic()
    time.sleep(0.3)                                             # what was in flight has arrived
    t_last = probe.msgs(T.CHECKS.name)[-1][0]
    assert t_last < t_stopped + 0.2
    t_stale, st = nodes.wait(lambda: inputs_level(probe, STALE, t_last), STALE_TIMEOUT_S + 3.0,
                             "'tva_monitor: inputs' STALE")
    delay = t_stale - t_last
    same_array = [s for t, s in probe.statuses('tva_monitor: rear_end_torque', t_stale - 1e-3) if t == t_stale]
    alarm = nodes.wait(lambda: next(((t, m) for t, m in probe.msgs(T.ALARM.name, t_last) if level_of(m) == STALE),
                                    None), 2.0, '/tva/alarm STALE')
    print(f'\nsource stopped (SIGINT, {t_stopped - t_stop:.2f} s to exit); last /tva/checks '
          f'{t_last - t_stop:+.2f} s after the stop; monitor STALE {delay:.2f} s after the last result '
          f'({t_stale - t_stop:.2f} s after the stop): {st.message!r}; /tva/alarm STALE '
          f'{alarm[0] - t_last:.2f} s after the last result: {alarm[1].message!r}')
    assert STALE_TIMEOUT_S - 0.05 <= delay <= STALE_TIMEOUT_S + STALE_SLACK_S, delay
    assert alarm[0] - t_last <= STALE_TIMEOUT_S + STALE_SLACK_S
    assert same_array and level_of(same_array[0]) == STALE, 'the checks go STALE with the inputs'
    assert 'no results from tva_solver' in st.message

    # while stale, /diagnostics goes on (1 Hz) and says STALE
    time.sleep(1.5)
    later = probe.statuses('tva_monitor: inputs', t_stale + 0.5)
    assert later and all(level_of(s) == STALE for _, s in later), [s.message for _, s in later]

    # ---- the source comes back
    t_back = time.monotonic()
    nodes.start(by_name(specs, 'source'))
    t_first, _ = nodes.wait(lambda: next(iter(probe.msgs(T.CHECKS.name, t_back)), None), START_TIMEOUT_S,
                            'results again')
    t_ok, st = nodes.wait(lambda: inputs_level(probe, OK, t_back), 5.0, "'tva_monitor: inputs' OK again")
    alarm = nodes.wait(lambda: next(((t, m) for t, m in probe.msgs(T.ALARM.name, t_back)
                                     if level_of(m) != STALE), None), 5.0, '/tva/alarm out of STALE')
    check = nodes.wait(lambda: next(((t, s) for t, s in probe.statuses('tva_monitor: rear_end_torque', t_back)
                                     if level_of(s) != STALE), None), 5.0, 'checks out of STALE')
    values = kv(st)
    print(f'source restarted: first result {t_first - t_back:.2f} s after the start, inputs OK '
          f'{t_ok - t_first:.3f} s after it, alarm {level_of(alarm[1])!r} {alarm[1].message!r} '
          f'{alarm[0] - t_first:.3f} s after it; inputs values {values}')
    assert t_ok - t_first <= 0.5 and alarm[0] - t_first <= 0.5 and check[0] - t_first <= 0.5
    assert values['gaps'] == '1', values
    assert float(values['last_gap_s']) >= STALE_TIMEOUT_S
    nodes.wait(lambda: 'solver results resumed after' in nodes.text(), 5.0, "'results resumed' in the monitor log")


def test_solver_reports_stale(tmp_path, probe, nodes):
    """'tva_solver: input' STALE within 2 s (+ its diagnostics latency) after the last pressure."""
    specs = node_specs(write_params(tmp_path / 'params.yaml'))
    nodes.start(by_name(specs, 'solver', 'monitor'))
    nodes.wait(lambda: probe.msgs(T.MODES.name), START_TIMEOUT_S, 'solver up')
    source = nodes.start(by_name(specs, 'source'))
    nodes.wait(lambda: len(probe.msgs(T.CHECKS.name)) >= 15, 20.0, 'results')
    source.stop()
    time.sleep(0.3)
    t_last = probe.msgs(T.CHECKS.name)[-1][0]
    t_stale, st = nodes.wait(lambda: probe.first_status('tva_solver: input', lambda s: level_of(s) == STALE, t_last),
                             STALE_TIMEOUT_S + 2.0, "'tva_solver: input' STALE")
    print(f'\ntva_solver: input STALE {t_stale - t_last:.2f} s after the last result: {st.message!r}')
    assert t_stale - t_last <= STALE_TIMEOUT_S + STALE_SLACK_S
    t_back = time.monotonic()
    nodes.start(by_name(specs, 'source'))
    nodes.wait(lambda: probe.first_status('tva_solver: input', lambda s: level_of(s) == OK, t_back),
               START_TIMEOUT_S, "'tva_solver: input' OK again")


# ----------------------------------------------------------------------------- the solver dies

def test_solver_kill9_restarted_monitor_carries_on(tmp_path, probe, nodes):
    specs = node_specs(write_params(tmp_path / 'params.yaml'))
    nodes.start(by_name(specs, 'monitor'))
    nodes.wait(lambda: probe.msgs(T.ALARM.name), START_TIMEOUT_S, 'monitor up')
    sup = nodes.start(by_name(specs, 'solver', 'source'), on_exit='restart', max_restarts=2, restart_delay=0.5)
    nodes.wait(lambda: len(probe.msgs(T.SUMMARY.name)) >= 30, START_TIMEOUT_S, '30 results')
    nodes.wait(lambda: probe.first_status('tva_monitor: inputs', lambda s: kv(s).get('solver_publishers') == '1'),
               3.0, 'the monitor sees the solver')
    old_pid = sup.pids['solver']
    received_before = int(kv(probe.statuses('tva_monitor: inputs')[-1][1])['results_received'])

    t_kill = time.monotonic()
    os.kill(old_pid, signal.SIGKILL)
    nodes.wait(lambda: sup.events, 5.0, 'the supervisor to see the exit')
    t_restarted = time.monotonic()
    assert sup.events == [ExitEvent('solver', 137, 'restart')], sup.events
    assert sup.pids['solver'] != old_pid
    time.sleep(0.2)
    last_old = [t for t, _ in probe.msgs(T.SUMMARY.name) if t < t_kill + 0.1][-1]
    t_first, _ = nodes.wait(lambda: next(iter(probe.msgs(T.SUMMARY.name, t_kill + 0.2)), None), START_TIMEOUT_S,
                            'results from the restarted solver')
    # the new solver's publisher may be seen before the monitor went STALE: the restart is said then
    t_said, said = nodes.wait(
        lambda: probe.first_status('tva_monitor: inputs', lambda s: 'tva_solver restarted (1 restart)' in s.message,
                                   t_kill), 10.0, "'tva_solver restarted (1 restart)'")
    # and once results are back, with inputs OK
    t_ok, st = nodes.wait(
        lambda: probe.first_status('tva_monitor: inputs',
                                   lambda s: 'tva_solver restarted (1 restart)' in s.message and level_of(s) == OK
                                   and int(kv(s)['results_received']) > received_before, t_first - 0.1),
        10.0, "'tva_solver restarted (1 restart)' with inputs OK and results counting again")
    values = kv(st)
    outage = t_first - last_old
    print(f'\nsolver kill -9: supervisor restarted it {t_restarted - t_kill:.2f} s after the kill; '
          f'results resumed {t_first - t_kill:.2f} s after the kill (outage {outage:.2f} s between the last '
          f'and the first result); the monitor said {said.message!r} ({level_of(said)!r}) {t_said - t_kill:.2f} s '
          f'after the kill, inputs OK again {t_ok - t_kill:.2f} s after it: {st.message!r}, values {values}')
    assert values['solver_restarts'] == '1'
    assert int(values['results_received']) > received_before
    # a gap (STALE, then 'results resumed') only if the outage outlasted stale_timeout_s: a restart
    # with the files in the page cache can take less (1.3 s seen) than a cold one (2.5 ... 4 s)
    assert values['gaps'] in ('0', '1'), values
    assert values['gaps'] == '0' or float(values['last_gap_s']) > STALE_TIMEOUT_S, values
    assert outage < 20.0
    # it carries on: results keep coming, the monitor stays OK
    n = len(probe.msgs(T.SUMMARY.name))
    time.sleep(1.0)
    assert len(probe.msgs(T.SUMMARY.name)) >= n + 10
    assert level_of(probe.statuses('tva_monitor: inputs')[-1][1]) == OK
    assert 'restarted (1 restart): carrying on' in nodes.text()


def test_shutdown_mode_reports_exit_and_stops_the_rest(tmp_path, probe, nodes):
    specs = node_specs(write_params(tmp_path / 'params.yaml'), restart=False)     # no per-node restart policy
    sup = nodes.start(specs, on_exit='shutdown')
    nodes.wait(lambda: len(probe.msgs(T.SUMMARY.name)) >= 15, START_TIMEOUT_S, 'results')
    t_kill = time.monotonic()
    os.kill(sup.pids['solver'], signal.SIGKILL)
    deadline = time.monotonic() + 15.0
    while sup.poll() and time.monotonic() < deadline:
        time.sleep(0.05)
    took = time.monotonic() - t_kill
    codes = {c.spec.name: c.proc.returncode for c in sup._children}
    print(f'\nshutdown mode: events {sup.events}, supervisor exit code {sup.returncode}, node exit codes {codes}, '
          f'all stopped {took:.2f} s after the kill')
    assert sup.events == [ExitEvent('solver', 137, 'shutdown')]
    assert sup.returncode == 137
    assert codes == {'solver': -signal.SIGKILL, 'monitor': 0, 'source': 0}
    assert took < 12.0


def _children_of(pid: int) -> dict[int, str]:
    """pid -> command line of the processes whose parent is ``pid`` (from /proc)."""
    out = {}
    for entry in os.listdir('/proc'):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f'/proc/{entry}/stat').read_text()
            ppid = int(stat.rsplit(')', 1)[1].split()[1])
            if ppid == pid:
                out[int(entry)] = Path(f'/proc/{entry}/cmdline').read_bytes().replace(b'\0', b' ').decode()
        except (OSError, ValueError, IndexError):
            continue
    return out


def test_tva_launch_restart_prints_events(tmp_path):
    """`tva launch --restart`: kill -9 of the solver is printed with the action, then Ctrl-C: exit 0."""
    params = write_params(tmp_path / 'params.yaml')
    proc = subprocess.Popen([sys.executable, '-m', 'tva_ros.apps.cli', 'launch', '--params', str(params), '--restart'],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: [lines.append(l.rstrip('\n')) for l in proc.stdout], daemon=True)
    reader.start()

    def wait(cond, timeout, what):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if cond():
                return
            assert proc.poll() is None, '\n'.join(lines[-40:])
            time.sleep(0.05)
        raise AssertionError(f'timed out waiting for {what}:\n' + '\n'.join(lines[-40:]))
    try:
        wait(lambda: any('subscriber(s) matched' in l for l in lines), START_TIMEOUT_S, 'the source to start')
        # the monitor has had results (rubber at 1800 r/min, full load: the ring 1 power overload) and has
        # seen this solver: a restart is a new /tva/checks publisher after one was seen
        wait(lambda: any(l.startswith('[monitor]') and 'ALARM' in l for l in lines), 20.0, "the monitor's alarm")
        time.sleep(GRAPH_PERIOD_S + 0.2)
        solver = [p for p, cmd in _children_of(proc.pid).items() if 'tva_ros.ros.nodes.solver' in cmd]
        assert len(solver) == 1, _children_of(proc.pid)
        os.kill(solver[0], signal.SIGKILL)
        wait(lambda: any(l.startswith('[launch] node solver') for l in lines), 10.0, 'the exit event')
        wait(lambda: any('tva_solver restarted (1 restart)' in l for l in lines), START_TIMEOUT_S,
             "the monitor's restart warning")
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=20.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        reader.join(timeout=5.0)
    text = '\n'.join(lines)
    event = next(l for l in lines if l.startswith('[launch] node solver'))
    stopped = next((l for l in lines if l.startswith('[launch] stopped:')), '')
    print(f'\n{event}\n{stopped}\nexit code {proc.returncode}')
    assert event == ('[launch] node solver exited unexpectedly: killed by SIGKILL (exit code 137); '
                     'restarting it (restart 1 of 3); the other nodes carry on'), event
    assert stopped == ('[launch] stopped: solver exit code 0, monitor exit code 0, source exit code 0'), text[-3000:]
    assert proc.returncode == 0, text[-3000:]
