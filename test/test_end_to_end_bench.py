"""``python -m tva_ros.bench.end_to_end --rounds N``: each round's figures and their medians, and
the machine's parallel capacity (issue 13: a shared machine varies by more than most changes)."""
from __future__ import annotations

import re
import statistics

import pytest

from tva_ros.bench import end_to_end


def test_capacity_of():
    assert end_to_end.capacity_of(1.0, 1.0) == 2.0          # two at once as fast as one: two cores
    assert end_to_end.capacity_of(1.0, 2.0) == 1.0          # twice as long: one core's worth


def test_rounds_print_their_medians(capsys):
    pytest.importorskip('rclpy')
    assert end_to_end.main(['--cycles', '250', '--rounds', '3']) == 0
    out = capsys.readouterr().out
    rounds = [tuple(float(x) for x in m) for m in
              re.findall(r'round \d: whole ([\d.]+) s, alone ([\d.]+) s net, ratio ([\d.]+)', out)]
    assert len(rounds) == 3, out
    med = re.search(r'median of 3 rounds: whole ([\d.]+) s net = (\d+) cycles/s, alone ([\d.]+) s net = (\d+) '
                    r'cycles/s, ratio ([\d.]+)', out)
    assert med, out
    w, a = float(med.group(1)), float(med.group(3))
    assert w == pytest.approx(statistics.median(r[0] for r in rounds), abs=0.006)
    assert a == pytest.approx(statistics.median(r[1] for r in rounds), abs=0.006)
    assert int(med.group(2)) == pytest.approx(250 / w, rel=0.01)
    for when in ('before', 'after'):       # the probe of the machine around the measurement
        assert re.search(rf'parallel capacity {when}: \d+\.\d\d cores', out), out
    assert 'stages of the whole command' in out
