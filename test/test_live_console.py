"""The live terminal line of ``tva demo`` / ``tva launch --live``: it fits the terminal and runs to the end.

``status_line`` is checked at many widths; then a short ``tva demo`` runs in a pseudo-terminal of
100 columns (as a person's terminal would be): every live line it writes must fit in 99
columns (a full-width line wraps, and the ``\\r`` of the next update then rewrites only its
last row), and the engine time on the last one must be the run's end as the demo reports it.
"""
from __future__ import annotations

import math
import os
import re
import select
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tva_ros.apps.live import RunLog, status_line

REPO = Path(__file__).resolve().parents[1]
LONG_MESSAGE = ('approaching barred speed range 1970-2110 r/min: damper_power[ring1] up to 347.4 W at 2040 r/min '
                '(limit 250 W)')


def a_log() -> RunLog:
    log = RunLog()
    log.engine_s = 123.4
    log.latest = {'speed_rpm': 2041.6, 'front_end_torque_Nm': 851.7, 'rear_end_torque_Nm': 2548.2,
                  'damper_power_W': 476.9}
    log.top_orders = [(3.0, 0.2234), (6.0, 0.1571), (4.5, 0.0412)]
    log.alarm_level, log.alarm_message = 1, LONG_MESSAGE
    return log


@pytest.mark.parametrize('width', [24, 40, 60, 80, 100, 120, 160, 220, 300])
def test_status_line_fits_every_width(width):
    line = status_line(a_log(), width)
    assert len(line) <= width - 1, (width, len(line), line)
    assert line.startswith('t= 123.4s')
    if width >= 40:
        assert 'n= 2042 r/min' in line and '[WARN]' in line
    if width >= 100:
        assert 'front=  852 Nm' in line and 'rear= 2548 Nm' in line and '[WARN] approaching barred' in line
    if width >= 120:
        assert 'damper= 477 W' in line
    if width >= 300:
        assert line.endswith(LONG_MESSAGE) and 'orders(deg) 3:0.223 6:0.157 4.5:0.041' in line


def test_status_line_before_any_result():
    line = status_line(RunLog(), 100)
    assert line.startswith('t=   0.0s  n=  nan r/min') and '[STALE] waiting for the monitor' in line


def run_in_pty(argv: list[str], columns: int, timeout_s: float, env: dict) -> str:
    """``argv`` with its stdout and stderr on a pseudo-terminal of ``columns`` x 40; all it wrote."""
    import fcntl
    import pty
    import termios
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack('HHHH', 40, columns, 0, 0))
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=slave, stderr=slave, env=env, close_fds=True)
    os.close(slave)
    chunks = []
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 0.2)
            if ready:
                try:
                    data = os.read(master, 65536)
                except OSError:          # the child closed its side
                    break
                if not data:
                    break
                chunks.append(data)
            elif proc.poll() is not None:
                break
        proc.wait(max(1.0, deadline - time.monotonic()))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
    return b''.join(chunks).decode(errors='replace')


def test_demo_line_fits_a_100_column_terminal_and_reaches_the_end(tmp_path):
    pytest.importorskip('rclpy')
    params = tmp_path / 'params.yaml'
    params.write_text('\n'.join([
        '/**:', '  ros__parameters:', '    config: rubber',
        'tva_source:', '  ros__parameters:', '    profile: ramp', '    ramp_from_rpm: 1800.0',
        '    ramp_to_rpm: 2100.0', '    ramp_rate_rpm_per_s: 50.0', '    pressure_model: synthetic', '    load: 0.55',
        '    time_scale: 2.0', '    stop_at_end: true',
        'tva_solver:', '  ros__parameters:', '    use_sim_time: true',
        'tva_monitor:', '  ros__parameters:', '    use_sim_time: true', '']))
    env = {k: v for k, v in os.environ.items() if k not in ('COLUMNS', 'LINES')}
    env['PYTHONPATH'] = os.pathsep.join([str(REPO)] + ([env['PYTHONPATH']] if env.get('PYTHONPATH') else []))
    out = run_in_pty([sys.executable, '-m', 'tva_ros.apps.cli', 'demo', '--params', str(params), '--out',
                      str(tmp_path / 'out')], columns=100, timeout_s=120.0, env=env)
    text = out.replace('\x1b[K', '')
    segments = [s for s in re.split(r'[\r\n]+', text) if s.startswith('t=')]
    assert segments, out[-3000:]
    too_wide = [s for s in segments if len(s) > 99]
    assert not too_wide, too_wide[:3]
    times = [float(re.match(r't=\s*([0-9.]+)s', s).group(1)) for s in segments]
    assert times == sorted(times), 'engine time went backwards on the live line'
    m = re.search(r'(\d+) cycles solved[^\n]*?, ([0-9.]+) s of engine time', text)
    assert m, out[-3000:]
    end_s = float(m.group(2))
    print(f'\n{len(segments)} live lines, at most {max(map(len, segments))} columns; engine time '
          f'{times[0]:.1f} -> {times[-1]:.1f} s, the demo reports {end_s:.1f} s')
    assert math.isclose(times[-1], end_s, abs_tol=0.05), (times[-5:], end_s)
    assert end_s == pytest.approx(300.0 / 50.0, abs=0.5)          # the ramp's length in engine time
