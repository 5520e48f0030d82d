"""PNG plots of a sweep: every plot is written, non-empty and a real PNG, for every variant."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from tva_ros.apps import plots
from tva_ros.core.pipeline import Solver
from tva_ros.core.config import load_config
from tva_ros.core.pressure import DigitisedPressure

PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'
VARIANTS = ('none', 'rubber', 'viscous')
SPEEDS = np.arange(1000, 2551, 25.0)


def assert_png(path, min_bytes: int = 5_000) -> None:
    path = Path(path)
    assert path.is_file(), path
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, f'{path} is not a PNG'
    assert len(data) > min_bytes, f'{path} is only {len(data)} bytes'
    # IHDR: width and height of a real figure, not a 1x1 placeholder
    width = int.from_bytes(data[16:20], 'big')
    height = int.from_bytes(data[20:24], 'big')
    assert width >= 600 and height >= 300, (width, height)


@pytest.fixture(scope='module', params=VARIANTS)
def sweep(request):
    cfg = load_config(request.param)
    solver = Solver(cfg)
    return solver, solver.sweep(SPEEDS, DigitisedPressure())


def test_order_amplitudes(sweep, tmp_path):
    solver, r = sweep
    cfg = r.config
    out = plots.plot_order_amplitudes(r, cfg.measurement_station, path=tmp_path / 'a.png',
                                      critical_speeds=solver.critical_speeds,
                                      limit_deg=cfg.limits.order_amplitude_deg)
    assert out == tmp_path / 'a.png'
    assert_png(out)
    # explicit orders, a station by index, a single limit value, no critical speeds
    assert_png(plots.plot_order_amplitudes(r, 0, orders=(6, 7.5), path=tmp_path / 'b.png',
                                           limit_deg=0.25))


def test_order_amplitudes_rejects_unknown_order_and_station(sweep, tmp_path):
    _, r = sweep
    with pytest.raises(ValueError, match='order 6.3'):
        plots.plot_order_amplitudes(r, r.config.measurement_station, orders=(6.3,),
                                    path=tmp_path / 'x.png')
    with pytest.raises(ValueError, match='unknown station'):
        plots.plot_order_amplitudes(r, 'no_such_station', path=tmp_path / 'x.png')


def test_order_map(sweep, tmp_path):
    solver, r = sweep
    assert_png(plots.plot_order_map(r, r.config.measurement_station, tmp_path / 'map.png'))
    assert_png(plots.plot_order_map(r, r.config.measurement_station, tmp_path / 'map2.png',
                                    modes=solver.modes))


def test_end_torques(sweep, tmp_path):
    _, r = sweep
    assert_png(plots.plot_end_torques(r, tmp_path / 'sub' / 'torques.png'))   # creates sub/


def test_damper(sweep, tmp_path):
    _, r = sweep
    out = plots.plot_damper(r, tmp_path / 'damper.png')
    if r.config.variant == 'none':
        assert out is None
        assert not (tmp_path / 'damper.png').exists()
    else:
        assert_png(out)


def test_campbell(sweep, tmp_path):
    solver, r = sweep
    eng = r.config.engine
    assert_png(plots.plot_campbell(solver.modes, solver.critical_speeds, r.orders,
                                   (eng.speed_min_rpm, eng.speed_max_rpm), tmp_path / 'c.png'))
    assert_png(plots.plot_campbell(solver.modes, solver.critical_speeds, r.orders,
                                   (eng.speed_min_rpm, eng.speed_max_rpm), tmp_path / 'c2.png',
                                   config=r.config, label_orders=(6,)))


def test_sweep_set(sweep, tmp_path):
    import matplotlib.pyplot as plt
    solver, r = sweep
    open_before = len(plt.get_fignums())
    start = time.perf_counter()
    written = plots.plot_sweep_set(r, solver, tmp_path / 'set')
    elapsed = time.perf_counter() - start
    assert len(plt.get_fignums()) == open_before, 'figures left open'
    expected = ['order_amplitudes.png', 'order_map.png', 'end_torques.png', 'campbell.png']
    if r.config.dampers:
        expected.insert(3, 'damper.png')
    assert [p.name for p in written] == expected
    assert all(p.parent == tmp_path / 'set' for p in written)
    for p in written:
        assert_png(p)
    assert sorted(x.name for x in (tmp_path / 'set').iterdir()) == sorted(expected)
    assert elapsed < 10.0, f'plot set took {elapsed:.1f} s'


def test_alarm_timeline_synthetic(tmp_path):
    t = np.linspace(0.0, 60.0, 601)
    speed = 1000.0 + 25.0 * t
    levels = np.zeros((4, t.size), dtype=int)
    levels[0, 200:300] = 1
    levels[0, 300:350] = 2
    levels[2, 400:] = 1
    names = ['front_end_torque', 'rear_end_torque', 'order_amplitude[pulley]', 'damper_power[ring1]']
    assert_png(plots.plot_alarm_timeline(t, speed, levels, tmp_path / 'alarm.png', names=names))
    # default names, one check as a 1-D array, irregular time stamps
    t2 = np.sort(np.random.default_rng(0).uniform(0, 10, 50))
    assert_png(plots.plot_alarm_timeline(t2, np.full(50, 1800.0), np.arange(50) % 3,
                                         tmp_path / 'alarm1.png'))


def test_alarm_timeline_shape_errors(tmp_path):
    t = np.arange(10.0)
    with pytest.raises(ValueError, match='same number of samples'):
        plots.plot_alarm_timeline(t, t, np.zeros((2, 9), int), tmp_path / 'x.png')
    with pytest.raises(ValueError, match='names'):
        plots.plot_alarm_timeline(t, t, np.zeros((2, 10), int), tmp_path / 'x.png', names=['a'])
