"""``tva bench`` runs and prints every row it promises (no timing is asserted: the numbers are for
the reader, see the README's Performance section), and it notices a busy machine."""
from __future__ import annotations

import math
import os
import random
import re
import subprocess
import sys
from pathlib import Path

os.environ.setdefault('ROS_DOMAIN_ID', str(random.randint(1, 100)))  # conftest may set it first
if str(Path(__file__).resolve().parents[1]) not in sys.path:  # source checkout, not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tva_ros.bench import benchmark  # noqa: E402


def table_rows(text: str) -> dict[str, tuple[float, str]]:
    """what -> (median value, note) of the printed Markdown table."""
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip('|').split('|')]
        if len(cells) == 4 and cells[0] not in ('what', '') and not set(cells[0]) <= {'-'}:
            rows[cells[0]] = (float(cells[1].split()[0]), cells[3])
    return rows


def test_quick_bench_prints_every_row(capsys):
    assert benchmark.main(['--quick', '--skip', 'analyze', 'opentorsion']) == 0
    out = capsys.readouterr().out
    assert re.search(r'tva bench: \d+ cores', out)
    assert re.search(r'machine before: load average [\d.]+, [\d.]+, [\d.]+; ', out)
    assert 'machine after:' in out
    rows = table_rows(out)
    expected = [f'one-cycle solve, {v}, {res}' for v in ('none', 'viscous', 'rubber') for res in ('1 deg', '0.1 deg')]
    expected += [f'300-speed sweep, {v}' for v in ('none', 'viscous', 'rubber')]
    expected += ['300-speed sweep, all three variants']
    for rate in ('nominal', '10x nominal'):
        expected += [f'live latency p50, {rate}', f'live latency p99, {rate}', f'solver CPU share, {rate}',
                     f'solver peak resident memory (VmHWM), after the {rate} runs']
    assert [w for w in expected if w not in rows] == [], out
    for what, (value, note) in rows.items():
        assert math.isfinite(value) and value > 0, (what, value)
    # every latency row says how many cycles were dropped per run, and each run received cycles
    drops = re.findall(r'dropped cycles per run: ([\d, ]+)', out)
    assert len(drops) == 2
    sweep = sum(rows[f'300-speed sweep, {v}'][0] for v in ('none', 'viscous', 'rubber'))
    assert rows['300-speed sweep, all three variants'][0] <= sweep * 1.5   # the sum of the same runs


def test_busy_processes_sees_a_busy_neighbour():
    spin = subprocess.Popen([sys.executable, '-c', 'import time\nt = time.time() + 20\nwhile time.time() < t: pass'])
    try:
        busy = benchmark.busy_processes(sample_s=1.0, threshold_pct=30.0)
    finally:
        spin.kill()
        spin.wait()
    assert spin.pid in [pid for pid, _, _ in busy], busy
    pct = next(p for pid, _, p in busy if pid == spin.pid)
    assert 30.0 < pct <= 105.0
