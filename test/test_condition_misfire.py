"""Misfire and imbalance detection (tva_ros.condition.misfire), on the source's own simulation."""
import numpy as np
import pytest

from tva_ros.condition.misfire import (EVENT_COLUMNS, MisfireDetector, MisfireInputError, MisfireSettings,
                                       cylinder_volume_m3, default_order_mask,
                                       identify_misfire, imep_bar, order_signatures, phasors_from_deg)
from tva_ros.core.config import load_config
from tva_ros.core.excitation import ORDERS
from tva_ros.core.pipeline import Solver
from tva_ros.core.pressure import DigitisedPressure, SyntheticPressure
from tva_ros.sim.clock import CycleClock
from tva_ros.sim.cycle_pressure import CyclePressure
from tva_ros.sim.perturbations import Perturbation, motored_traces_bar
from tva_ros.sim.schedule import Ramp, Schedule, Steady

ENGINE = load_config('rubber').engine
# the perturbations of a realistic source: 2 % fixed spread between cylinders, 3 % cycle-to-cycle
# standard deviation (the upper end of a diesel's COV of IMEP), 0.2 bar sensor noise
NORMAL = dict(cylinder_variation_pct=2.0, cycle_variation_pct=3.0, noise_bar=0.2)


def run_source(schedule: Schedule, cycles: int, perturbation: Perturbation, samples: int = 360,
               seed: int = 3, scale: np.ndarray | None = None):
    """Cycles of the source's own pressure simulation: times, speeds, pressures, misfire masks."""
    model = SyntheticPressure(ENGINE)
    cp = CyclePressure(ENGINE, model, samples, perturbation, seed=seed)
    cp.prepare(schedule)
    if scale is not None:
        cp.cylinder_scale = cp.cylinder_scale * scale
    clock = CycleClock(schedule, loop=True)
    t, n, p, m = [], [], [], []
    for _ in range(cycles):
        c = clock.next_cycle()
        p.append(cp.cycle(c.speed_rpm, c.load))
        t.append(c.t_start_s)
        n.append(c.speed_rpm)
        m.append(cp.last_misfire.copy())
    return np.array(t), np.array(n), np.array(p), np.array(m)


# --------------------------------------------------------------------------- IMEP

@pytest.mark.parametrize('samples', [720, 360])
def test_imep_is_the_synthetic_cycles_design_value(samples):
    """The synthetic cycle's heat release is solved so that IMEP = BMEP + gear-train MEP (with the
    core's analytic dV/dalpha); this module integrates over exact volume differences instead."""
    model = SyntheticPressure(ENGINE)
    speed, load = np.meshgrid([800.0, 1200.0, 1800.0, 2200.0, 2550.0], [0.1, 0.5, 1.0])
    p = model.traces_bar(speed.ravel(), load.ravel(), samples)
    target = model.target_imep_bar(speed.ravel(), load.ravel())
    np.testing.assert_allclose(imep_bar(p, ENGINE), target, rtol=5e-4)
    assert target.min() > 1.5 and target.max() > 18.0         # part load to full load covered


def test_imep_converges_at_second_order():
    model = SyntheticPressure(ENGINE)
    err = [abs(imep_bar(model.traces_bar(2200.0, 1.0, n), ENGINE) - model.target_imep_bar(2200.0, 1.0))
           for n in (90, 180, 360)]
    assert err[0] > err[1] > err[2]
    assert 2.5 < err[0] / err[1] < 6.0 and 2.5 < err[1] / err[2] < 6.0      # about 4: O(h^2)


def test_imep_hand_case_constant_pressure_on_the_expansion_stroke():
    """p = c over the expansion stroke (0 .. 180 deg), p0 elsewhere: the strokes sweep V_d each, so
    the work is c V_d - p0 V_d and IMEP = c - p0 (gross and net)."""
    n = 7200
    deg = np.arange(n) * 720.0 / n
    p = np.where(deg < 180.0, 40.0, 1.0)
    assert imep_bar(p, ENGINE) == pytest.approx(39.0, rel=2e-3)
    assert imep_bar(p, ENGINE, gross=True) == pytest.approx(39.0, rel=2e-3)
    assert abs(imep_bar(np.full(n, 7.0), ENGINE)) < 1e-12
    # the volume: TDC to BDC sweeps the displacement of one cylinder
    v = cylinder_volume_m3(ENGINE, np.radians([0.0, 180.0]))
    assert v[1] - v[0] == pytest.approx(ENGINE.displacement_m3 / ENGINE.cylinders, rel=1e-12)


def test_motored_cylinder_has_a_gross_imep_near_zero():
    for speed, load in ((1000.0, 0.0), (2200.0, 1.0), (2550.0, 0.3)):
        fired = SyntheticPressure(ENGINE).traces_bar(speed, load, 360)
        motored = motored_traces_bar(ENGINE, speed, load, 360)
        assert abs(imep_bar(motored, ENGINE, gross=True)) < 0.02 * imep_bar(fired, ENGINE, gross=True)


# --------------------------------------------------------------------------- the detector

def test_every_simulated_misfire_is_found_in_its_cycle_with_its_cylinder():
    schedule = Schedule([Ramp(1000.0, 2550.0, 100.0, 1.0), Steady(1500.0, 3.0, 0.2), Ramp(1500.0, 800.0, 100.0, 0.6)])
    for cyl, seed in ((4, 1), (1, 2), (6, 5)):
        t, n, p, m = run_source(schedule, 3000, Perturbation(misfire_cylinder=cyl, misfire_probability=0.03,
                                                               **NORMAL), seed=seed)
        assert 50 < m.sum() < 150 and m[:, cyl - 1].sum() == m.sum()
        det = MisfireDetector(ENGINE)
        events = []
        for k in range(0, len(t), 700):                 # batches of any size
            events += det.update(t[k:k + 700], n[k:k + 700], p[k:k + 700])
        mis = [e for e in events if e.kind == 'misfire']
        truth = [(float(t[i]), f'cylinder {q + 1}') for i, q in zip(*np.nonzero(m))]
        assert [(e.time_s, e.subject) for e in mis] == truth
        assert len(events) == len(mis)                   # nothing else (no imbalance)
        assert all(e.value < 10.0 and e.unit == '% of others' for e in mis)
        assert det.misfires.sum() == m.sum()


def test_no_false_event_in_10000_healthy_cycles():
    schedule = Schedule([Ramp(800.0, 2550.0, 50.0, 1.0), Ramp(2550.0, 800.0, 50.0, 0.4),
                         Steady(1200.0, 60.0, 0.1)])
    t, n, p, _ = run_source(schedule, 10_000, Perturbation(**NORMAL))
    det = MisfireDetector(ENGINE)
    events = det.update(t, n, p)
    assert events == []
    assert det.evaluated_cycles == 10_000 and not det.rate_per_1000.any() and det.alarm_text() is None
    rel = det.last.relative
    assert 0.8 < rel.min() and rel.max() < 1.25     # the margin to the 0.5 threshold is real spread


def test_a_30_percent_imep_loss_is_flagged_as_imbalance_of_that_cylinder():
    scale = np.ones(6)
    scale[2] = 0.7                                     # cylinder 3 delivers 30 % less IMEP
    t, n, p, _ = run_source(Schedule([Ramp(1000.0, 2200.0, 100.0, 0.8)]), 1500, Perturbation(**NORMAL),
                            scale=scale)
    det = MisfireDetector(ENGINE)
    events = det.update(t, n, p)
    assert [(e.kind, e.subject) for e in events] == [('imbalance', 'cylinder 3')]
    assert events[0].time_s <= t[MisfireSettings().imbalance_cycles]        # raised once its window is full
    assert det.imbalance_loss[2] == pytest.approx(0.3, abs=0.03)
    assert np.all(np.abs(np.delete(det.imbalance_loss, 2)) < 0.06)
    assert det.imbalanced.tolist() == [False, False, True, False, False, False]
    assert det.alarm_text().startswith('imbalance: cylinder 3 ')
    # the cylinder recovers: cleared once, no misfire on the way
    healthy = run_source(Schedule([Steady(2200.0, 100.0, 0.8)]), 200, Perturbation(**NORMAL))
    ev2 = det.update(healthy[0] + t[-1] + 1.0, healthy[1], healthy[2])
    assert [(e.kind, e.subject) for e in ev2] == [('imbalance_cleared', 'cylinder 3')]


def test_rate_per_1000_cycles_over_the_window():
    """A steady misfire of cylinder 2 in every 10th cycle: 100 per 1000 cycles; the window forgets."""
    base = SyntheticPressure(ENGINE).traces_bar(1800.0, 0.7, 180)
    motored = motored_traces_bar(ENGINE, 1800.0, 0.7, 180)
    p = np.repeat(np.repeat(base[None, None], 6, axis=1), 2500, axis=0)
    p[::10, 1] = motored
    det = MisfireDetector(ENGINE, MisfireSettings(window_cycles=1000))
    t = np.arange(2500) * 120.0 / 1800.0
    ev = det.update(t[:1234], np.full(1234, 1800.0), p[:1234]) + det.update(t[1234:], np.full(1266, 1800.0), p[1234:])
    assert len(ev) == 250 and {e.subject for e in ev} == {'cylinder 2'}
    assert det.rate_per_1000.tolist() == [0.0, 100.0, 0.0, 0.0, 0.0, 0.0]
    assert 'per 1000 cycles' in ev[-1].message and ev[-1].message.endswith('100 per 1000 cycles')
    assert ev[0].message.endswith('1000 per 1000 cycles')            # 1 of 1 cycle seen
    assert det.alarm_text() == 'misfire: cylinder 2, 100 per 1000 cycles'
    det.update(t[-1] + t[1:1001], np.full(1000, 1800.0), p[1:1001] * 0 + base)   # 1000 healthy cycles
    assert not det.rate_per_1000.any()
    assert det.misfires.tolist() == [0, 250, 0, 0, 0, 0]


def test_event_record_has_the_events_csv_columns():
    base = SyntheticPressure(ENGINE).traces_bar(1500.0, 1.0, 360)
    p = np.repeat(base[None], 6, axis=0)
    p[4] = motored_traces_bar(ENGINE, 1500.0, 1.0, 360)
    (event,) = MisfireDetector(ENGINE).update(12.5, 1500.0, p)
    row = dict(zip(EVENT_COLUMNS, event.row()))
    assert row['time_s'] == 12.5 and row['speed_rpm'] == 1500.0 and row['kind'] == 'misfire'
    assert row['subject'] == 'cylinder 5' and row['message'].startswith('misfire: cylinder 5,')
    assert abs(row['value']) < 1.0


def test_engine_not_firing_is_not_evaluated():
    motored = motored_traces_bar(ENGINE, 1500.0, 0.0, 360)
    det = MisfireDetector(ENGINE)
    assert det.update([0.0, 0.08], [1500.0] * 2, np.repeat(motored[None, None], 6, axis=1).repeat(2, 0)) == []
    assert det.evaluated_cycles == 0 and det.cycles == 2


def test_bad_input_is_named():
    det = MisfireDetector(ENGINE)
    with pytest.raises(MisfireInputError, match='6 cylinders'):
        det.update(0.0, 1000.0, np.ones((4, 360)))
    bad = np.ones((6, 360))
    bad[2, 5] = np.nan
    with pytest.raises(MisfireInputError, match='not finite'):
        det.update(0.0, 1000.0, bad)
    with pytest.raises(MisfireInputError, match='as many times'):
        det.update([0.0, 1.0], 1000.0, np.ones((2, 6, 360)))
    with pytest.raises(MisfireInputError, match='misfire_fraction'):
        MisfireSettings(misfire_fraction=1.5)
    with pytest.raises(MisfireInputError, match='window_cycles'):
        MisfireSettings(window_cycles=0)


# --------------------------------------------------------------------------- from the orders

SPEEDS = np.arange(1000.0, 2551.0, 50.0)


@pytest.fixture(scope='module', params=['none', 'viscous', 'rubber'])
def model_and_signatures(request):
    cfg = load_config(request.param)
    solver = Solver(cfg)
    fired = SyntheticPressure(cfg.engine).traces_bar(SPEEDS, 1.0, 360)
    motored = motored_traces_bar(cfg.engine, SPEEDS, 1.0, 360)
    sig, healthy = order_signatures(solver, SPEEDS, fired, motored)
    return cfg, solver, fired, motored, sig, healthy


def _phasors(cfg, solver, p):
    """The phasors at the measurement station as the topics carry them (deg), back to rad."""
    res = solver.solve(SPEEDS, p)
    j = cfg.index(cfg.measurement_station)
    return phasors_from_deg(res.amplitude_deg[..., j], res.phase_deg[..., j])


def test_order_mask_is_the_non_major_low_orders():
    assert ORDERS[default_order_mask(6)].tolist() == [0.5, 1.0, 1.5, 2.0, 2.5, 3.5, 4.0, 4.5]


def test_orders_from_the_model_identify_the_cylinder_exactly(model_and_signatures):
    """Phasors of the same model with cylinder q motored: the fit is exact (linearity)."""
    cfg, solver, fired, motored, sig, healthy = model_and_signatures
    for q in range(6):
        p = np.repeat(fired[:, None], 6, axis=1)
        p[:, q] = motored
        r = identify_misfire(_phasors(cfg, solver, p), sig, healthy)
        assert (r.cylinder == q + 1).all()
        np.testing.assert_allclose(r.severity[:, q], 1.0, atol=1e-6)
        np.testing.assert_allclose(r.explained[:, q], 1.0, atol=1e-6)


def test_orders_of_another_pressure_with_spread_identify_the_cylinder(model_and_signatures):
    """'Measured' phasors from the digitised pressure (the paper's measured curve) with a 2 %
    cylinder spread, signatures from the synthetic cycle: the pattern still points at the
    cylinder. Cylinders firing 360 deg apart (1-6, 2-5, 3-4 for 1-5-3-6-2-4) differ only in the
    half orders, the only confusion allowed."""
    cfg, solver, fired, motored, sig, healthy = model_and_signatures
    twin = {1: 6, 6: 1, 2: 5, 5: 2, 3: 4, 4: 3}
    rng = np.random.default_rng(0)
    digitised = DigitisedPressure().traces_bar(SPEEDS, 1.0, 360)
    hits, total = 0, 0
    for q in range(1, 7):
        spread = 1.0 + 0.02 * rng.uniform(-1.0, 1.0, (SPEEDS.size, 6))
        p = 1.0 + (digitised[:, None] - 1.0) * spread[..., None]
        p[:, q - 1] = motored
        r = identify_misfire(_phasors(cfg, solver, p), sig, healthy)
        assert np.isin(r.best, [q, twin[q]]).all()
        assert (r.severity[:, q - 1] > 0.8).all() and (r.severity[:, q - 1] < 1.3).all()
        hits += int((r.cylinder == q).sum())
        total += SPEEDS.size
    assert hits >= 0.97 * total
    # healthy: nothing found; a 30 % loss of cylinder 3: its pattern, a partial severity
    spread = 1.0 + 0.02 * rng.uniform(-1.0, 1.0, (SPEEDS.size, 6))
    p = 1.0 + (digitised[:, None] - 1.0) * spread[..., None]
    r = identify_misfire(_phasors(cfg, solver, p), sig, healthy)
    assert (r.cylinder == 0).all() and r.severity.max() < 0.3
    p[:, 2] = 1.0 + (p[:, 2] - 1.0) * 0.7
    r = identify_misfire(_phasors(cfg, solver, p), sig, healthy)
    assert (r.cylinder == 0).all() and np.isin(r.best, [3, 4]).all()
    assert (0.2 < r.severity[:, 2]).all() and (r.severity[:, 2] < 0.5).all()


def test_identify_misfire_bad_input():
    with pytest.raises(MisfireInputError, match='24 orders'):
        identify_misfire(np.zeros((1, 12)), np.ones((6, 24)))
    with pytest.raises(MisfireInputError, match='zero'):
        identify_misfire(np.ones((1, 24)), np.zeros((6, 24)))


def test_imbalance_on_and_off_cycle_by_cycle_equals_the_batch():
    """The one-cycle path of ``update`` (the live solver's) against the batched one: the same
    events, rates, losses and imbalance flags, cycle for cycle, through an imbalance and its end."""
    scale = np.ones(6)
    scale[2] = 0.7
    t, n, p, _ = run_source(Schedule([Ramp(1000.0, 2200.0, 100.0, 0.8)]), 400, Perturbation(**NORMAL), scale=scale)
    healthy = run_source(Schedule([Steady(2200.0, 100.0, 0.8)]), 200, Perturbation(**NORMAL))
    t = np.concatenate([t, healthy[0] + t[-1] + 1.0])
    n, p = np.concatenate([n, healthy[1]]), np.concatenate([p, healthy[2]])
    batch, single = MisfireDetector(ENGINE), MisfireDetector(ENGINE)
    ev_batch = batch.update(t, n, p)
    rate, loss, flags = batch.last_rate, batch.last_loss, batch.last_imbalanced
    ev_single = []
    for i in range(len(t)):
        ev_single += single.update(t[i], n[i], p[i])
        np.testing.assert_array_equal(single.last_rate[0], rate[i])
        # the moving mean is a difference of running sums over each call's window: last-digit
        # differences between batchings (as before the one-cycle path)
        np.testing.assert_allclose(single.last_loss[0], loss[i], rtol=1e-9, atol=1e-15)
        np.testing.assert_array_equal(single.last_imbalanced[0], flags[i])
    assert [(e.time_s, e.kind, e.subject) for e in ev_single] == [(e.time_s, e.kind, e.subject) for e in ev_batch]
    np.testing.assert_allclose([e.value for e in ev_single], [e.value for e in ev_batch], rtol=1e-9)
    assert [e.kind for e in ev_batch] == ['imbalance', 'imbalance_cleared']
