"""Tests of the process supervisor (tva_ros.apps.launcher) with tiny Python child scripts, no ROS."""
from __future__ import annotations

import io
import logging
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from tva_ros.apps.launcher import NodeSpec, Supervisor, run_nodes

# A node that says it is ready, then waits; on SIGINT/SIGTERM it says so and exits 0.
WAITER = textwrap.dedent('''
    import os, signal, sys, time
    def bye(signum, frame):
        print('got', signal.Signals(signum).name, flush=True)
        sys.exit(0)
    signal.signal(signal.SIGINT, bye)
    signal.signal(signal.SIGTERM, bye)
    print('ready', os.getpid(), flush=True)
    while True:
        time.sleep(0.05)
''')


def py(code: str) -> list[str]:
    return [sys.executable, '-c', code]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_sigint_is_forwarded_to_all_children(tmp_path: Path) -> None:
    """SIGINT to the supervisor process stops every node; it then exits 0."""
    script = tmp_path / 'sup.py'
    script.write_text(textwrap.dedent(f'''
        import sys
        from tva_ros.apps.launcher import NodeSpec, run_nodes
        waiter = {WAITER!r}
        specs = [NodeSpec(n, [sys.executable, '-c', waiter]) for n in ('a', 'b')]
        sys.exit(run_nodes(specs, stop_timeout=5))
    '''))
    sup = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                           stdin=subprocess.DEVNULL)
    assert sup.stdout is not None
    pids, lines = {}, []
    deadline = time.monotonic() + 20
    while len(pids) < 2 and time.monotonic() < deadline:
        line = sup.stdout.readline()
        lines.append(line)
        if ' ready ' in line:
            pids[line.split()[0]] = int(line.split()[2])
    assert set(pids) == {'[a]', '[b]'}, lines
    sup.send_signal(signal.SIGINT)
    out, _ = sup.communicate(timeout=15)
    assert sup.returncode == 0, out
    assert '[a] got SIGINT' in out and '[b] got SIGINT' in out
    assert not any(alive(p) for p in pids.values())


def test_crash_is_reported_and_others_shut_down(caplog: pytest.LogCaptureFixture) -> None:
    """A node exiting with 3 ends the run with 3 and the other node gets SIGINT."""
    out = io.StringIO()
    specs = [NodeSpec('steady', py(WAITER)),
             NodeSpec('crasher', py('import sys, time; time.sleep(0.5); '
                                    'print("boom", flush=True); sys.exit(3)'))]
    with caplog.at_level(logging.INFO, logger='tva_ros.apps.launcher'):
        code = run_nodes(specs, output=out, stop_timeout=5)
    assert code == 3
    assert 'node crasher exited unexpectedly with code 3' in caplog.text
    text = out.getvalue()
    assert '[crasher] boom' in text
    assert '[steady] got SIGINT' in text


def test_restart_mode_restarts_up_to_max(tmp_path: Path) -> None:
    """In restart mode a failing node runs 1 + max_restarts times, then the run ends."""
    counter = tmp_path / 'runs.txt'
    flaky = f'open({str(counter)!r}, "a").write("x\\n"); raise SystemExit(3)'
    specs = [NodeSpec('steady', py(WAITER)), NodeSpec('flaky', py(flaky))]
    sup = Supervisor(specs, on_exit='restart', max_restarts=2, output=None,
                     stop_timeout=5, restart_delay=0.0)
    sup.start()
    deadline = time.monotonic() + 30
    while sup.poll() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert sup.returncode == 3
    assert counter.read_text().count('x') == 3
    assert [e.action for e in sup.events] == ['restart', 'restart', 'shutdown']
    assert 'got SIGINT' in sup.tail('steady')


def test_stubborn_child_is_killed_after_timeout() -> None:
    """A node ignoring SIGINT is SIGKILLed once the stop timeout has passed."""
    stubborn = ('import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); '
                'print("ready", flush=True); time.sleep(60)')
    lines: list[tuple[str, str]] = []
    with Supervisor([NodeSpec('stubborn', py(stubborn))],
                    output=lambda n, l: lines.append((n, l))) as sup:
        deadline = time.monotonic() + 20
        while ('stubborn', 'ready') not in lines and time.monotonic() < deadline:
            time.sleep(0.05)
        assert sup.poll()
        t0 = time.monotonic()
        assert sup.stop(timeout=0.5) == 0
        assert time.monotonic() - t0 < 5
    assert not alive(sup.pids['stubborn'])


def test_console_prints_alarm_changes_not_republications() -> None:
    """The demo's run-up: the latched alarm was republished about once a second with new values;
    the console prints each new level, kind and subject once. The alarms go through a real
    /tva/alarm DiagnosticStatus (alarm_status -> alarm_of), as the console receives them."""
    from tva_ros.apps.live import AlarmEvent, alarm_changes
    from tva_ros.core.limits import Level
    from tva_ros.monitoring.alarms import Alarm
    from tva_ros.ros.diagnostics import alarm_of, alarm_status
    S, O, W, E = Level.STALE, Level.OK, Level.WARN, Level.ERROR
    ring, shear = 'damper_power[ring1]', 'rubber_shear_stress[ring1]'
    low, high = 'barred_range[1320-1400]', 'barred_range[1700-2550]'
    published = [
        Alarm(S, 'stale', 'solver', 'no results from tva_solver'),
        Alarm(O, 'ok', '', 'all checks within limits'),
        Alarm(W, 'approach', low, 'approaching barred speed range 1320-1400 r/min: damper_power[ring1] up to 328.5 W'),
        Alarm(E, 'overload', ring, 'overload: damper_power[ring1] 268.6 above limit 250 at 1307 r/min'),
        Alarm(E, 'overload', ring, 'overload: damper_power[ring1] 409.8 above limit 250 at 1374 r/min'),
        Alarm(W, 'approach', high, 'approaching barred speed range 1700-2550 r/min: damper_power[ring1] up to 1197 W'),
        Alarm(W, 'approach', high, 'approaching barred speed range 1700-2550 r/min: damper_power[ring1] up to 1201 W'),
        Alarm(E, 'overload', ring, 'overload: damper_power[ring1] 255.1 above limit 250 at 1706 r/min'),
        Alarm(E, 'overload', ring, 'overload: damper_power[ring1] 1093 above limit 250 at 2026 r/min'),
        Alarm(E, 'overload', shear, 'overload: rubber_shear_stress[ring1] 0.52 above limit 0.5 at 2040 r/min'),
        Alarm(E, 'overload', ring, 'overload: damper_power[ring1] 236.1, back below limit 250: held until below 237.5'),
        Alarm(W, 'warn', ring, 'damper_power[ring1] 235 above warning level 225 at 2502 r/min'),
        Alarm(W, 'warn', ring, 'damper_power[ring1] 215.7, back below warning level 225: held until below 213.8'),
        Alarm(W, 'approach', low, 'approaching barred speed range 1320-1400 r/min: damper_power[ring1] up to 328.5 W'),
        Alarm(O, 'ok', '', 'all checks within limits'),
    ]
    received = [alarm_of(alarm_status(a, speed_rpm=1500.0)) for a in published]
    assert received == published
    events = [AlarmEvent(float(i), float(i), 1500.0, a) for i, a in enumerate(received)]
    printed, last = alarm_changes(events[:6])
    more, _ = alarm_changes(events[6:], last)
    assert [e.message for e in printed + more] == [published[i].message for i in (0, 1, 2, 3, 5, 7, 9, 10, 11, 13, 14)]
