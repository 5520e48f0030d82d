"""Issue 13, the whole ``tva analyze`` fast and flat in memory: the streamed outputs are those of
the per-cycle implementation, and nothing per cycle is kept.

* ``run_analyze`` (tables written batch by batch, summary / plots / fleet row from ``RunSummary``)
  against the outputs built from an analysis that kept every cycle, written the way the previous
  implementation wrote them (CSV rows, summary lines, worst loads, first error);
* ``SpeedBinEnvelope`` against ``apps.envelope.speed_envelope`` of the whole run, bin by bin;
* ``TimelineRuns`` against the cells and the extremes of the whole arrays;
* memory: a streamed analysis of a short and of a four times longer bag holds the same numpy
  bytes (no per-cycle array anywhere in it);
* the predictions computed in a helper thread against ``replay_alarms`` of the whole run;
* the condition messages encoded per batch against ``cdr_bytes`` of the message path;
* the incremental rainflow count against ``fatpack`` over the whole residue each time (the
  previous streaming count), on random histories with plateaus and a capped residue.
"""
from __future__ import annotations

import csv
import gc
import math
from pathlib import Path

import numpy as np
import pytest

from tva_ros.core.config import load_config
from tva_ros.core.limits import Level


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    from tva_ros.bench.end_to_end import write_foreign_recording
    root = tmp_path_factory.mktemp('e2e_bags')
    return {n: write_foreign_recording(root / f'run{n}', n, rpm=(1200.0, 2500.0), seed=n) for n in (600,)}


def read_rows(path: Path) -> list[list[str]]:
    with open(path, newline='') as f:
        return list(csv.reader(f))


def reference_tables(a, out: Path) -> None:
    """cycles.csv and amplitudes.csv as the previous implementation wrote them, from kept cycles."""
    r = a.results
    meas = a.config.index(a.config.measurement_station)
    amp = r.amplitude_deg[:, :, meas]
    with open(out / 'cycles.csv', 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(['time_s', 'speed_rpm'] + [c.name for c in r.checks] + [f'level[{c.name}]' for c in r.checks])
        for i in range(len(a.time_s)):
            w.writerow([f'{a.time_s[i]:.6f}', f'{r.speed_rpm[i]:.2f}'] + [f'{c.value[i]:.6g}' for c in r.checks]
                       + [Level(int(lv)).name for lv in a.levels[:, i]])
    with open(out / 'amplitudes.csv', 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(['time_s', 'speed_rpm'] + [f'order_{k:g}_deg[{a.config.measurement_station}]' for k in r.orders])
        for i in range(len(a.time_s)):
            w.writerow([f'{a.time_s[i]:.6f}', f'{r.speed_rpm[i]:.2f}'] + [f'{v:.6g}' for v in amp[i]])


@pytest.mark.parametrize('variant', ['rubber', 'viscous'])
def test_streamed_outputs_equal_the_kept_cycles_ones(bags, tmp_path, variant):
    from tva_ros.apps.analyze import analyze, run_analyze
    from tva_ros.apps.sweep import worst_loads
    cfg = load_config(variant)
    bag = bags[600]
    streamed = run_analyze(bag, tmp_path / 'streamed', cfg, plots=False, results_bag=False)
    kept = analyze(bag, cfg)
    assert streamed.results is None and kept.results is not None
    (tmp_path / 'ref').mkdir()
    reference_tables(kept, tmp_path / 'ref')
    for name in ('cycles.csv', 'amplitudes.csv'):
        got, want = read_rows(tmp_path / 'streamed' / name), read_rows(tmp_path / 'ref' / name)
        assert len(got) == len(kept.time_s) + 1 > 500
        assert got == want
    sm = streamed.summary
    assert sm.cycles == len(kept.time_s)
    assert sm.duration_s == kept.time_s[-1]
    assert (sm.speed_min_rpm, sm.speed_max_rpm) == (kept.results.speed_rpm.min(), kept.results.speed_rpm.max())
    assert sm.worst.table() == worst_loads(kept.results)
    first = np.flatnonzero(kept.levels.max(axis=0) == int(Level.ERROR))
    assert first.size or variant != 'rubber', 'the rubber case must reach ERROR'
    if first.size:
        assert sm.first_error.cycle == first[0] and sm.first_error.time_s == kept.time_s[first[0]]
        assert sm.first_error.checks == [c.name for c, lv in zip(kept.results.checks, kept.levels[:, first[0]])
                                         if lv == int(Level.ERROR)]
    else:
        assert sm.first_error is None
    for name, film in kept.condition.film_C.items():
        assert sm.film_C[name] == [film[0], film[-1], film.max()]
    assert sm.check_names == [c.name for c in kept.results.checks]
    # the timeline's cells: the alarm's level (from the alarm changes, batch by batch) over the
    # check levels, as runs of unchanged columns of the whole arrays
    lev = np.vstack([kept.timeline.alarm_levels(len(kept.time_s))[None, :], kept.levels])
    first_col = np.concatenate([[0], np.flatnonzero(np.any(lev[:, 1:] != lev[:, :-1], axis=0)) + 1])
    edges, cells = sm.timeline.cells()
    np.testing.assert_array_equal(cells, lev[:, first_col])
    assert cells.shape[1] > 2 and len(edges) == cells.shape[1] + 1


def test_envelope_accumulated_equals_speed_envelope_of_the_run():
    from tva_ros.apps.envelope import speed_envelope
    from tva_ros.apps.run_summary import SpeedBinEnvelope
    from tva_ros.core.pipeline import Solver, _arrays
    from tva_ros.core.pressure import SyntheticPressure
    cfg = load_config('rubber')
    s = Solver(cfg)
    rng = np.random.default_rng(5)
    speeds = np.round(rng.uniform(1000.0, 2550.0, 900), 1)
    p = SyntheticPressure(cfg.engine).traces_bar(speeds, rng.uniform(0.8, 1.0, speeds.size))
    r = s.solve(speeds, np.repeat(p[:, None, :], cfg.engine.cylinders, axis=1))
    el = s.elastic_amplitude_deg(r)
    acc = SpeedBinEnvelope(fine_rpm=1e-6)            # fine bins narrower than any speed step: one per speed
    for a in range(0, speeds.size, 128):
        sl = slice(a, a + 128)
        acc.add(r.cycles(sl), {'el': el[sl]})
    got, got_extra = acc.envelope(max_bins=50)
    want, want_extra = speed_envelope(r, {'el': el}, max_bins=50)
    g, w = _arrays(got), _arrays(want)
    assert len(g) == len(w) > 20
    for x, y in zip(g, w):
        np.testing.assert_allclose(np.asarray(x, dtype=complex), np.asarray(y, dtype=complex), rtol=1e-12, atol=0)
    np.testing.assert_array_equal(got_extra['el'], want_extra['el'])
    # default fine bins (1 r/min): the worst value of every check is still a point of its curve
    coarse = SpeedBinEnvelope()
    coarse.add(r, {'el': el})
    env, _ = coarse.envelope()
    for c_env, c in zip(env.checks, r.checks):
        i = int(np.argmax(c.value))
        k = int(np.argmax(c_env.value))
        assert c_env.value[k] == c.value[i]
        assert abs(env.speed_rpm[k] - speeds[i]) <= (speeds.max() - speeds.min()) / 400 + 1.0


def test_timeline_runs_equal_the_cells_of_the_whole_arrays():
    from tva_ros.apps.envelope import decimate_minmax
    from tva_ros.apps.run_summary import TimelineRuns
    rng = np.random.default_rng(2)
    t = np.cumsum(rng.uniform(0.05, 0.07, 3000))
    speed = 1500 + 400 * np.sin(t / 20) + rng.normal(0, 5, t.size)
    lev = np.zeros((3, t.size), dtype=int)
    lev[0, 500:900] = 1
    lev[1, 899:1400] = 2
    lev[2, 2999] = 1
    tl = TimelineRuns(max_points=200)
    for a in range(0, t.size, 256):
        tl.add(t[a:a + 256], speed[a:a + 256], lev[:, a:a + 256])
    edges, cells = tl.cells()
    # the whole arrays as plot_alarm_timeline reduces them
    mid = 0.5 * (t[1:] + t[:-1])
    t_edges = np.concatenate([[t[0] - (mid[0] - t[0])], mid, [t[-1] + (t[-1] - mid[-1])]])
    first = np.concatenate([[0], np.flatnonzero(np.any(lev[:, 1:] != lev[:, :-1], axis=0)) + 1])
    np.testing.assert_array_equal(edges, np.concatenate([t_edges[first], [t_edges[-1]]]))
    np.testing.assert_array_equal(cells, lev[:, first])
    lt, lv = tl.line()
    assert lt.size <= 2 * 200 + 2 and np.all(np.diff(lt) > 0)
    assert lv.max() == speed.max() and lv.min() == speed.min()
    assert lt[np.argmax(lv)] == t[np.argmax(speed)]
    assert decimate_minmax(t, speed)[1].max() == lv.max()


def _held(obj) -> tuple[int, int]:
    """(bytes of every numpy array, length of the largest container) reachable from ``obj``."""
    seen: set[int] = set()
    total, largest, stack = 0, 0, [obj]
    while stack:
        o = stack.pop()
        if o is None or isinstance(o, (str, bytes, int, float, type)) or id(o) in seen:
            continue
        seen.add(id(o))
        if isinstance(o, np.ndarray):
            base = o
            while isinstance(base.base, np.ndarray):
                base = base.base
            if base is o or id(base) not in seen:
                seen.add(id(base))
                total += base.nbytes
            largest = max(largest, o.shape[0] if o.ndim else 1)
            continue
        if isinstance(o, dict):
            largest = max(largest, len(o))
            stack.extend(o.values())
        elif isinstance(o, (list, tuple, set, frozenset)):
            largest = max(largest, len(o))
            stack.extend(o)
        elif hasattr(o, '__dict__'):
            stack.extend(vars(o).values())
    return total, largest


def test_streamed_analysis_keeps_nothing_per_cycle(tmp_path, monkeypatch):
    """A streamed analysis of a bag four times longer holds the same numpy bytes and no container
    as long as its cycles (structural: what is retained, not a resident-memory threshold). The
    speeds stay within 40 r/min, so the fine speed bins are the same few; the speed line of the
    timeline is capped lower than the cycles."""
    from tva_ros.apps import run_summary
    from tva_ros.apps.analyze import run_analyze
    from tva_ros.bench.end_to_end import write_foreign_recording
    monkeypatch.setattr(run_summary, 'MAX_LINE_POINTS', 100)
    cfg = load_config('rubber')
    held = {}
    for n in (150, 600):
        bag = write_foreign_recording(tmp_path / f'steady{n}', n, rpm=(1800.0, 1840.0), seed=1)
        a = run_analyze(bag, tmp_path / f'out{n}', cfg, plots=False, results_bag=False)
        assert a.summary.cycles == n and a.results is None and a.time_s is None and a.condition is None
        assert a.timeline.levels.shape[1] == 0
        assert not (a.inputs.time_ns or a.inputs.speed_rpm or a.inputs.encoders or a.inputs.gaps)
        del a.solver, a.config, a.monitor          # built from the configuration, not from the bag
        gc.collect()
        held[n] = _held(a)
    (short_bytes, short_largest), (long_bytes, long_largest) = held[150], held[600]
    assert long_largest < 150 and short_largest < 150, held
    assert long_bytes <= short_bytes * 1.02 + 4096, held
    assert long_bytes < 1_000_000, held


def test_incremental_rainflow_equals_fatpack_over_the_whole_residue():
    import fatpack

    from tva_ros.condition.fatigue import RainflowCounter, SNCurve, reversals
    curve = SNCurve(100e6, 5.0, 2e6, 800e6)

    def previous_add(c, stress):          # the count before: fatpack over residue + new each time
        seq = reversals(np.concatenate([c.residue, np.asarray(stress, dtype=float).ravel()]))
        if seq.size < 4:
            c.residue = seq
            return
        closed, c.residue = fatpack.find_rainflow_cycles(seq)
        if len(closed):
            c._count(np.abs(closed[:, 1] - closed[:, 0]), 0.5 * (closed[:, 0] + closed[:, 1]), 1.0)
        if c.residue.size > c.max_residue:
            cut = c.residue.size - c.max_residue // 2
            old = c.residue[:cut + 1]
            c._count(np.abs(np.diff(old)), 0.5 * (old[1:] + old[:-1]), 0.5)
            c.residue = c.residue[cut:]

    rng = np.random.default_rng(1)
    closed_total = 0
    for case in range(120):
        n = int(rng.integers(50, 2500))
        if case % 3 == 0:
            x = rng.normal(size=n) * 50e6
        elif case % 3 == 1:                       # diverging, a run-up: the residue grows
            x = np.cumsum(rng.normal(size=n)) * 5e6 + np.linspace(0, 300e6, n) * np.sign(np.sin(np.arange(n)))
        else:                                     # plateaus and repeated values
            x = np.round(rng.normal(size=n) * 3) * 20e6
        new = RainflowCounter(curve, keep_cycles=True, max_residue=int(rng.integers(50, 400)))
        old = RainflowCounter(curve, keep_cycles=True, max_residue=new.max_residue)
        for piece in np.split(x, np.sort(rng.integers(0, n, size=int(rng.integers(1, 40))))):
            new.add(piece)
            previous_add(old, piece)
            # the report's figures, from the whole residue as before (bit-equal: same terms, same sum)
            r = old.residue
            rr, mm = np.abs(np.diff(r)), 0.5 * (r[1:] + r[:-1])
            assert new.total_damage == old.damage + curve.damage(0.5 * rr, mm, np.full(rr.size, 0.5))
            top = max([old.max_equivalent_Pa] + ([float(curve.equivalent_amplitude(0.5 * rr, mm).max())]
                                                 if rr.size else []))
            assert new.safety_factor == (math.inf if top == 0.0 else curve.endurance_Pa / top)
        assert np.array_equal(new.residue, old.residue)
        assert new.counted == old.counted and new.damage == old.damage and new.cycles == old.cycles
        assert np.array_equal(new.histogram, old.histogram)
        closed_total += len(new.counted)
    assert closed_total > 10_000


def test_plots_drawn_by_two_processes_are_the_same_files(bags, tmp_path):
    """``write_plots(workers=2)`` (half of the figures in a forked process) writes the same set of
    figures as one process, each a PNG of the same size in pixels."""
    from PIL import Image

    from tva_ros.apps.analyze import run_analyze, write_plots
    a = run_analyze(bags[600], tmp_path / 'one', load_config('rubber'), plots=True, results_bag=False)
    one = sorted(p.name for p in (tmp_path / 'one').glob('*.png'))
    (tmp_path / 'two').mkdir()
    written = write_plots(a, tmp_path / 'two', workers=2)
    two = sorted(p.name for p in (tmp_path / 'two').glob('*.png'))
    assert one == two == sorted(p.name for p in written) and len(one) == 5
    for name in one:
        assert Image.open(tmp_path / 'one' / name).size == Image.open(tmp_path / 'two' / name).size


@pytest.mark.parametrize('variant', ['rubber', 'viscous', 'none'])
def test_condition_bytes_equal_the_message_path(bags, variant):
    """The results bag's condition messages encoded per batch (``condition_bytes``) are the bytes
    of ``cdr_bytes(ConditionMessages.cycle_messages(...))``, cycle by cycle, fatigue reports included."""
    from tva_ros.apps.analyze import condition_bytes, feed_conditions
    from tva_ros.bags import open_bag
    from tva_ros.condition.pipeline import ConditionMonitor
    from tva_ros.core.pipeline import Solver
    from tva_ros.ros import topics as T
    from tva_ros.ros.condition_messages import ConditionMessages
    from tva_ros.ros.messages import cdr_bytes
    cfg = load_config(variant)
    s = Solver(cfg)
    speeds, pressures = [], []
    with open_bag(bags[600]) as bag:
        for topic, _, mt, raw in bag.messages([T.PRESSURE.name], types={T.PRESSURE.name: T.PRESSURE.type}):
            msg = bag.deserialize(raw, mt)
            pressures.append(np.asarray(msg.data, dtype=float).reshape(cfg.engine.cylinders, -1))
            if len(pressures) == 90:
                break
    speeds = np.linspace(1300.0, 1400.0, len(pressures))
    r = s.solve(speeds, np.stack(pressures))
    monitor = ConditionMonitor(cfg)
    cond = feed_conditions(monitor, np.arange(len(speeds)) * 0.1, r, pressures)
    cm = ConditionMessages(monitor)
    got = condition_bytes(cm, cond, r)
    fatigue = 0
    for j in range(len(speeds)):
        want = [(topic, cdr_bytes(msg)) for topic, msg in cm.cycle_messages(cond, j, r)]
        assert got[j] == want
        fatigue += sum(topic == T.FATIGUE.name for topic, _ in want)
    assert fatigue == (4 if cfg.fatigue is not None else 0)


def test_prefetched_predictions_give_the_one_feed_timeline(bags):
    """``analyze`` schedules each batch's predictions and computes them in a helper thread
    (``AlarmReplay.schedule`` / ``predictions`` / ``feed(predicted=)``): the levels and alarm
    changes are those of ``replay_alarms`` fed the whole run at once (the plain path)."""
    from tva_ros.apps.analyze import analyze
    from tva_ros.monitoring.alarms import replay_alarms
    cfg = load_config('rubber')
    a = analyze(bags[600], cfg, keep_pressure=True)
    c = a.condition
    whole = replay_alarms(a.solver, a.time_s, a.results.speed_rpm, a.results.checks, np.stack(a.inputs.pressure_bar),
                          misfire_state=(c.misfire_rate_per_1000, c.imbalanced, c.imbalance_loss),
                          model_film_C=c.model_film_C)
    assert np.array_equal(a.timeline.levels, whole.levels)

    def key(changes):
        return [(i, al.key, al.message, [r.describe() + r.advice for r in br]) for i, al, br in changes]
    assert key(a.timeline.changes) == key(whole.changes)
    assert len(whole.changes) > 3 and any(al.kind == 'approach' for _, al, _ in whole.changes), \
        'the case must have predicted ranges and an approach warning'
