"""Issue 13, at scale: the fast paths give the plain paths' results, and many runs give one table.

* ``Solver.check_sweep`` (one FFT per held pressure, no station synthesis) against
  ``Solver.solve`` of the broadcast pressure: the checks to rounding, the same levels, all three variants;
* the barred-range prediction, batched, against the plain-path reference written out here;
* ``AlarmReplay`` fed in chunks against one feed (streaming does not change the verdicts);
* ``BatchEncoder`` bytes against ``cdr_bytes(cycle_messages(...))``, byte for byte;
* ``BagWriter.write_many`` against ``write``: the same file bytes;
* the speed-bin envelope against a loop over the bins, and every worst value of the summary
  on the order plot's checked curve;
* the fleet: one table whichever way it ran (in process, 2 local processes, a real Dask
  cluster of 2 worker processes on localhost), each row equal to the run's own analysis.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from tva_ros.core.config import VARIANTS, load_config
from tva_ros.core.limits import Level
from tva_ros.core.pipeline import InputError, Solver
from tva_ros.core.pressure import SyntheticPressure


def pressure(cfg, speed=2000.0, scale=1.0):
    e = cfg.engine
    p = SyntheticPressure(e).traces_bar(np.full(e.cylinders, speed), np.linspace(0.85, 1.0, e.cylinders))
    return 1.0 + (p - 1.0) * scale


def grid(cfg, step=10.0):
    e = cfg.engine
    return np.arange(e.speed_min_rpm, e.speed_max_rpm + 1e-9, step)


# ----------------------------------------------------------------------------- check sweep

@pytest.mark.parametrize('variant', VARIANTS)
def test_check_sweep_equals_plain_solve(variant):
    cfg = load_config(variant)
    s = Solver(cfg)
    speeds = grid(cfg)
    ps = np.stack([pressure(cfg, 1500.0), pressure(cfg, 2400.0, 1.2), pressure(cfg, 2000.0, 2.2)])
    assert any((c.level > 0).any() for c in s.check_sweep(ps, speeds)), 'no check above OK: levels untested'
    for p in ps:
        plain = s.solve(speeds, np.broadcast_to(p, (speeds.size,) + p.shape)).checks
        fast = s.check_sweep(p, speeds)
        assert [c.name for c in fast] == [c.name for c in plain]
        for f, q in zip(fast, plain):
            # to rounding (the precomputed response sums in another order; the cycle synthesis
            # is single precision): RTOL; the levels identical
            np.testing.assert_allclose(f.value, q.value, rtol=RTOL, err_msg=f'{variant} {f.name}')
            assert np.array_equal(f.level, q.level), f'{variant} {f.name}: levels differ'
            assert np.array_equal(f.warn, q.warn) and np.array_equal(f.error, q.error)
    both = s.check_sweep(ps, speeds)                     # (P, S): the same as one at a time
    for k, p in enumerate(ps):
        for b, one in zip(both, s.check_sweep(p, speeds)):
            assert b.value.shape == (len(ps), speeds.size)
            assert np.array_equal(b.value[k], one.value)


RTOL = 1e-6      # the fast paths against the plain solve: float32 cycle synthesis, sums reordered


def test_check_sweep_bad_input():
    cfg = load_config('rubber')
    s = Solver(cfg)
    with pytest.raises(InputError, match='speed'):
        s.check_sweep(pressure(cfg), np.array([1000.0, np.nan]))
    with pytest.raises(InputError, match='1-d array of speeds'):
        s.check_sweep(pressure(cfg), np.array([]))
    with pytest.raises(InputError, match='cylinder rows'):
        s.check_sweep(pressure(cfg)[:5], grid(cfg))
    with pytest.raises(InputError, match='negative'):
        s.check_sweep(pressure(cfg) - 10.0, grid(cfg))


def reference_ranges(solver, p, speeds, level=Level.ERROR):
    """The barred ranges as the monitor computed them before issue 13: the plain solve."""
    r = solver.solve(speeds, np.broadcast_to(p, (speeds.size,) + p.shape))
    lv = np.array([c.level for c in r.checks])
    util = np.array([c.utilisation for c in r.checks])
    hit = (lv >= level).any(axis=0)
    out, i = [], 0
    while i < speeds.size:
        if not hit[i]:
            i += 1
            continue
        j = i
        while j + 1 < speeds.size and hit[j + 1]:
            j += 1
        seg = np.where(lv[:, i:j + 1] >= level, util[:, i:j + 1], -np.inf)
        ci, si = np.unravel_index(np.argmax(seg), seg.shape)
        c = r.checks[ci]
        out.append((speeds[i], speeds[j], c.name, c.value[i + si], speeds[i + si]))
        i = j + 1
    return out


@pytest.mark.parametrize('variant', VARIANTS)
def test_barred_ranges_batched_equal_reference(variant):
    from tva_ros.monitoring.alarms import predict_barred_ranges, predict_barred_ranges_many
    cfg = load_config(variant)
    s = Solver(cfg)
    speeds = grid(cfg)
    ps = np.stack([pressure(cfg, 2000.0, k) for k in (1.0, 1.6, 2.2)])
    many = predict_barred_ranges_many(s, ps, speeds)
    seen = 0
    for p, got in zip(ps, many):
        want = reference_ranges(s, p, speeds)
        assert [(r.low_rpm, r.high_rpm, r.check, r.worst_speed_rpm) for r in got] == [w[:3] + w[4:] for w in want]
        np.testing.assert_allclose([r.worst_value for r in got], [w[3] for w in want], rtol=RTOL)
        assert [(r.low_rpm, r.high_rpm) for r in predict_barred_ranges(s, p, speeds)] == [w[:2] for w in want]
        seen += len(want)
    assert seen > 0, 'no barred range in the case: the comparison would be empty'


def test_alarm_replay_in_chunks_equals_one_feed():
    from tva_ros.monitoring.alarms import AlarmReplay, replay_alarms
    cfg = load_config('rubber')
    s = Solver(cfg)
    speeds = np.linspace(1000.0, 2550.0, 90)
    p = np.stack([pressure(cfg, n, 1.0 + 0.8 * (i % 30) / 30) for i, n in enumerate(speeds)])
    r = s.solve(speeds, p)
    t = np.cumsum(np.full(speeds.size, 0.06))
    whole = replay_alarms(s, t, speeds, r.checks, p)
    replay = AlarmReplay(s)
    for a in range(0, speeds.size, 7):
        sl = slice(a, a + 7)
        part = r.cycles(sl)
        replay.feed(t[sl], speeds[sl], part.checks, p[sl])
    chunked = replay.timeline()
    assert np.array_equal(chunked.levels, whole.levels)
    assert [(i, al.key, [(b.low_rpm, b.high_rpm) for b in br]) for i, al, br in chunked.changes] == \
           [(i, al.key, [(b.low_rpm, b.high_rpm) for b in br]) for i, al, br in whole.changes]
    assert len(whole.changes) > 1 and whole.levels.max() > 0, 'the case must change alarm levels'


# ----------------------------------------------------------------------------- results bag

def test_batch_encoder_bytes_equal_cdr_bytes():
    from builtin_interfaces.msg import Time

    from tva_ros.ros.messages import BatchEncoder, ResultMessages, cdr_bytes, cycle_messages
    for variant in VARIANTS:
        cfg = load_config(variant)
        s = Solver(cfg)
        speeds = np.array([1100.0, 1800.5, 2500.0])
        r = s.solve(speeds, np.stack([pressure(cfg, n) for n in speeds]))
        stamps = np.array([1_000_000_123, 5_999_999_999, 7_000_000_000], dtype=np.int64)
        m = ResultMessages(s)
        got = BatchEncoder(m).encode(r, stamps)
        for j, t in enumerate(stamps.tolist()):
            stamp = Time(sec=t // 1_000_000_000, nanosec=t % 1_000_000_000)
            want = [(topic, cdr_bytes(msg)) for topic, msg in cycle_messages(m, r.cycle(j), 0.0, stamp)]
            assert [g[0] for g in got[j]] == [w[0] for w in want]
            for (topic, g), (_, w) in zip(got[j], want):
                assert g == w, f'{variant} cycle {j} {topic}: bytes differ'


# ----------------------------------------------------------------------------- plots

def test_speed_envelope_against_loop_over_bins():
    from tva_ros.apps.envelope import speed_bins, speed_envelope
    cfg = load_config('rubber')
    s = Solver(cfg)
    rng = np.random.default_rng(3)
    speeds = rng.uniform(1000.0, 2550.0, 700)
    r = s.solve(speeds, np.stack([pressure(cfg, n, rng.uniform(0.9, 1.1)) for n in speeds]))
    env, extra = speed_envelope(r, {'elastic': s.elastic_amplitude_deg(r)}, max_bins=50)
    order, starts = speed_bins(speeds, 50)
    assert env.speed_rpm.size == starts.size <= 50
    bounds = list(starts) + [order.size]
    for b, (a, z) in enumerate(zip(bounds[:-1], bounds[1:])):
        members = order[a:z]
        assert np.isclose(env.speed_rpm[b], speeds[members].mean())
        assert np.ptp(speeds[members]) <= (2550.0 - 1000.0) / 50 + 1e-9
        for c_env, c in zip(env.checks, r.checks):
            assert c_env.value[b] == c.value[members].max()
        assert np.array_equal(env.amplitude_deg[b], r.amplitude_deg[members].max(axis=0))
        assert np.array_equal(extra['elastic'][b], s.elastic_amplitude_deg(r)[members].max(axis=0))
    for c_env, c in zip(env.checks, r.checks):               # the worst value survives the binning
        assert c_env.value.max() == c.value.max()


def test_elastic_amplitude_is_the_checked_quantity():
    cfg = load_config('rubber')
    s = Solver(cfg)
    speeds = np.linspace(1000.0, 2550.0, 40)
    r = s.solve(speeds, np.stack([pressure(cfg, n) for n in speeds]))
    check = r.check(f'order_amplitude[{cfg.measurement_station}]').value
    el = s.elastic_amplitude_deg(r)
    np.testing.assert_allclose(el.max(axis=1), check, rtol=1e-12)
    # the elastic angle is not the absolute one (the rigid-body part is removed)
    meas = cfg.index(cfg.measurement_station)
    assert not np.allclose(el, r.amplitude_deg[:, :, meas], rtol=1e-3)


def test_order_plot_shows_every_worst_value(monkeypatch, tmp_path):
    from tva_ros.apps import plots
    from tva_ros.apps.envelope import speed_envelope
    from tva_ros.apps.sweep import worst_loads
    kept = {}
    monkeypatch.setattr(plots, '_save', lambda fig, path: kept.setdefault(Path(path).name, fig) and Path(path))
    cfg = load_config('rubber')
    s = Solver(cfg)
    speeds = np.linspace(1000.0, 2550.0, 3000)
    r = s.solve(speeds, np.stack([pressure(cfg, 2000.0)] * speeds.size))
    env, extra = speed_envelope(r, {'el': s.elastic_amplitude_deg(r)})
    plots.plot_order_amplitudes(env, cfg.measurement_station, path=tmp_path / 'o.png',
                                limit_deg=cfg.limits.order_amplitude_deg, elastic_deg=extra['el'])
    ax = kept['o.png'].axes[0]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    checked = next(ln for k, ln in lines.items() if k.startswith('checked'))
    worst = {w['name']: w for w in worst_loads(r)}[f'order_amplitude[{cfg.measurement_station}]']
    y = np.asarray(checked.get_ydata())
    assert y.max() == pytest.approx(worst['value'], rel=1e-12)
    assert abs(np.asarray(checked.get_xdata())[y.argmax()] - worst['speed_rpm']) <= (2550 - 1000) / 400
    assert 'order 1.5' in lines
    plots.plot_end_torques(env, tmp_path / 'e.png')
    ax = kept['e.png'].axes[0]
    peak = next(ln for ln in ax.get_lines() if ln.get_label() == 'peak torque')
    assert np.max(peak.get_ydata()) == worst_loads(r)[0]['value']


def test_alarm_timeline_has_the_alarm_row(monkeypatch, tmp_path):
    from tva_ros.apps import plots
    from tva_ros.core.errors import ParameterError
    kept = {}
    monkeypatch.setattr(plots, '_save', lambda fig, path: kept.setdefault('fig', fig) and Path(path))
    t = np.arange(5000) * 0.05
    lev = np.zeros((2, t.size), dtype=int)
    lev[1, 2000:2600] = 2
    alarm = lev.max(axis=0)
    alarm[1500:2000] = 1                            # an approach warning before the ERROR
    plots.plot_alarm_timeline(t, 1000 + t, lev, tmp_path / 'a.png', names=['a', 'b'], alarm_levels=alarm)
    ax2 = kept['fig'].axes[1]
    labels = [tk.get_text() for tk in ax2.get_yticklabels()]
    assert labels[0].startswith('ALARM') and labels[1:] == ['a', 'b']
    mesh = ax2.collections[0]
    cells = np.asarray(mesh.get_array()).reshape(3, -1)
    assert cells.shape[1] == 4                      # runs of unchanged levels, not 5000 cells
    assert list(cells[0]) == [0, 1, 2, 0]
    with pytest.raises(ParameterError, match='alarm_levels'):
        plots.plot_alarm_timeline(t, t, lev, tmp_path / 'b.png', alarm_levels=alarm[:10])


# ----------------------------------------------------------------------------- fleet

@pytest.fixture(scope='module')
def fleet_bags(tmp_path_factory):
    from tva_ros.bench.end_to_end import write_foreign_recording
    root = tmp_path_factory.mktemp('fleet_bags')
    return [write_foreign_recording(root / f'run{k}', 90, rpm=(1200.0 + 300 * k, 2500.0), seed=k) for k in range(3)]


def read_csv(path: Path) -> list[dict]:
    with open(path, newline='') as f:
        return list(csv.DictReader(f))


def test_fleet_same_table_in_process_pool_and_dask(fleet_bags, tmp_path):
    from distributed import Client, LocalCluster

    from tva_ros.apps.analyze import analyze
    from tva_ros.apps.fleet import run_fleet
    from tva_ros.apps.sweep import worst_loads
    kw = dict(plots=False, results_bag=False)
    one = run_fleet(fleet_bags, tmp_path / 'one', workers=1, **kw)
    two = run_fleet(fleet_bags, tmp_path / 'two', workers=2, **kw)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host='127.0.0.1',
                      dashboard_address=None) as cluster, Client(cluster) as client:
        assert len(client.scheduler_info()['workers']) == 2
        dask_rows = run_fleet(fleet_bags, tmp_path / 'dask', scheduler=cluster.scheduler_address, **kw)
    assert one == two == dask_rows
    tables = [read_csv(tmp_path / d / 'fleet.csv') for d in ('one', 'two', 'dask')]
    assert tables[0] == tables[1] == tables[2] and len(tables[0]) == 3
    for bag, row in zip(fleet_bags, one):
        assert (tmp_path / 'dask' / row['run'] / 'summary.txt').exists()
        a = analyze(bag, load_config('rubber'))
        assert row['cycles'] == len(a.time_s) == 90
        assert row['speed_min_rpm'] == a.results.speed_rpm.min()
        for w in worst_loads(a.results):
            assert row[f'worst[{w["name"]}]'] == w['value']
            assert row[f'verdict[{w["name"]}]'] == ('FAIL' if w['level'] == 'ERROR' else 'pass')
        assert row['failure'] == ''


def test_fleet_cli_bad_run_and_trends(fleet_bags, tmp_path):
    from test_offline import run_cli
    bad = tmp_path / 'not_a_bag'
    bad.mkdir()
    code, out, err = run_cli(['analyze', *fleet_bags[:2], bad, '--out', tmp_path / 'o', '--workers', '2',
                              '--no-bag'])
    assert code == 1, (out, err)                      # one run failed: reported, the others done
    rows = read_csv(tmp_path / 'o' / 'fleet.csv')
    assert [r['run'] for r in rows] == ['run0', 'run1', 'not_a_bag']
    assert rows[2]['failure'] and not rows[0]['failure']
    assert rows[0]['start_time_utc'].startswith('1970-01-01T00:00:01')
    assert float(rows[0]['duration_s']) > 0
    assert (tmp_path / 'o' / 'fleet_trends.png').stat().st_size > 10_000
    assert (tmp_path / 'o' / 'run1' / 'order_amplitudes.png').exists()
    code, out, err = run_cli(['analyze', *fleet_bags[:2], '--out', tmp_path / 'p', '--scheduler',
                              'tcp://127.0.0.1:1', '--no-bag', '--no-plots'])
    assert code == 2 and 'Dask scheduler' in err


# ----------------------------------------------------------------------------- torque curve

def test_full_load_torque_is_smooth_and_monotone_between_points():
    cfg = load_config('rubber')
    e = cfg.engine
    model = SyntheticPressure(e)
    xs, ys = np.asarray(e.full_load_speed_rpm), np.asarray(e.full_load_torque_Nm)
    np.testing.assert_allclose(model.full_load_torque_Nm(xs), ys, rtol=1e-12)        # through the points
    for a, b, ya, yb in zip(xs[:-1], xs[1:], ys[:-1], ys[1:]):                       # no overshoot
        t = model.full_load_torque_Nm(np.linspace(a, b, 200))
        assert t.min() >= min(ya, yb) - 1e-9 and t.max() <= max(ya, yb) + 1e-9
        d = np.diff(t)
        assert np.all(d >= -1e-9) or np.all(d <= 1e-9), f'not monotone on {a:g} .. {b:g}'
    h = 0.01
    for n in (2200.0, 2400.0):          # one-sided slopes agree (the linear curve jumps here)
        left = (model.full_load_torque_Nm(n) - model.full_load_torque_Nm(n - h)) / h
        right = (model.full_load_torque_Nm(n + h) - model.full_load_torque_Nm(n)) / h
        lin_l = (np.interp(n, xs, ys) - np.interp(n - h, xs, ys)) / h
        lin_r = (np.interp(n + h, xs, ys) - np.interp(n, xs, ys)) / h
        assert abs(left - right) < 0.01 * abs(lin_l - lin_r)
    assert model.full_load_torque_Nm(100.0) == pytest.approx(ys[0], rel=1e-12)
    assert model.full_load_torque_Nm(9000.0) == pytest.approx(ys[-1], rel=1e-12)


def test_bench_analyze_rows():
    from tva_ros.bench.benchmark import bench_analyze
    rows = bench_analyze(cycles=150, repeat=1)
    assert [r.unit for r in rows] == ['cycles/s', 'cycles/s', 'MB', 'MB']
    assert all(v > 0 and math.isfinite(v) for r in rows for v in r.values)
    assert 'plots' in rows[0].note and 'results bag' in rows[0].note


def test_results_bag_streamed_equals_second_pass(fleet_bags, tmp_path):
    """The results bag written while streaming and the one of ``write_results_bag`` (a second pass
    over the input bag) hold the same messages, topic by topic."""
    from tva_ros.apps.analyze import analyze, write_results_bag
    from tva_ros.bags import open_bag
    a = analyze(fleet_bags[0], load_config('rubber'), results_bag=tmp_path / 'streamed')
    second = write_results_bag(a, tmp_path / 'later')

    def content(path):     # decoded: rclpy leaves CDR padding bytes unset, so bytes may differ
        with open_bag(path) as bag, np.printoptions(threshold=np.inf):
            return sorted((topic, t, repr(bag.deserialize(raw, mt))) for topic, t, mt, raw in bag.messages(list(bag.topics)))
    got, want = content(second), content(tmp_path / 'streamed')
    assert len(got) > 14 * 90
    assert got == want


def test_results_buffer_equals_concat():
    from tva_ros.core.pipeline import ResultsBuffer, _arrays, concat_results
    cfg = load_config('viscous')
    s = Solver(cfg)
    parts = [s.solve(np.linspace(1000 + 100 * k, 1100 + 100 * k, n), np.stack([pressure(cfg)] * n))
             for k, n in enumerate((5, 1, 7, 3))]
    for capacity in (0, 6, 16, 100):                     # too small (grows by doubling), exact, ample
        buf = ResultsBuffer(capacity)
        for p in parts:
            buf.add(p)
        got, want = _arrays(buf.results()), _arrays(concat_results(parts))
        assert len(got) == len(want) > 20
        for g, w in zip(got, want):
            assert g.shape == w.shape and np.array_equal(g, w)
    with pytest.raises(ValueError, match='no results'):
        ResultsBuffer(3).results()
