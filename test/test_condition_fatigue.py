"""Crankshaft fatigue (tva_ros.condition.fatigue): rainflow counting and Miner damage."""
import math

import numpy as np
import pytest
import rainflow

from tva_ros.condition.fatigue import (FatigueInputError, FatigueMonitor, RainflowCounter, SNCurve,
                                       cycle_extrema, reversals, torque_history)
from tva_ros.core.config import load_config
from tva_ros.core.excitation import ORDERS
from tva_ros.core.pipeline import Solver
from tva_ros.core.pressure import SyntheticPressure

RUBBER = load_config('rubber')
# a curve with round numbers for the counting tests (damage is not looked at there)
CURVE = SNCurve(endurance_Pa=100.0, slope=5.0, knee_cycles=1e7, ultimate_Pa=1e9)

# ASTM E1049-85, section 5.4.4, Fig. 6: the standard's example history A..I
ASTM_HISTORY = [-2.0, 1.0, -3.0, 5.0, -1.0, 3.0, -4.0, 4.0, -2.0]


def count(counter_cycles):
    """{range: total count} of (range, mean, count) tuples."""
    out: dict[float, float] = {}
    for r, _, c in counter_cycles:
        out[round(r, 9)] = out.get(round(r, 9), 0.0) + c
    return out


def counted(history, pieces=1):
    c = RainflowCounter(CURVE, keep_cycles=True)
    for part in np.array_split(np.asarray(history, dtype=float), pieces):
        c.add(part)
    c.close()
    return c.counted


def test_rainflow_of_the_astm_example_by_hand():
    """Hand count by the standard's three-point procedure (X the latest range, Y the one before,
    S the start): A-B-C: X 4 >= Y 3 holding S -> A-B half (3), S = B. B-C-D: 8 >= 4 holding S ->
    B-C half (4), S = C. C-D-E-F: 6 < 8, 4 < 6; G: X F-G 7 >= Y E-F 4 not holding S -> E-F one
    cycle (4); C-D-G: 9 >= 8 holding S -> C-D half (8), S = D. D-G-H-I: 8 < 9, 6 < 8, end: the
    rest D-G 9, G-H 8, H-I 6 are halves. Total: 3: 0.5, 4: 1.5, 6: 0.5, 8: 1.0, 9: 0.5 (the
    standard's table)."""
    assert count(counted(ASTM_HISTORY)) == {3.0: 0.5, 4.0: 1.5, 6.0: 0.5, 8.0: 1.0, 9.0: 0.5}


def test_rainflow_against_the_rainflow_library_streaming():
    """The streaming count (fatpack four-point + residue halves) equals the ASTM count of the
    ``rainflow`` library of the whole history, whatever the pieces."""
    lib = sorted((r, m, c) for r, m, c, *_ in rainflow.extract_cycles(ASTM_HISTORY))
    np.testing.assert_allclose(np.array(sorted(counted(ASTM_HISTORY))), np.array(lib), rtol=0, atol=1e-12)
    rng = np.random.default_rng(3)
    for pieces in (1, 7, 400):
        y = np.cumsum(rng.normal(size=4000)) + 3.0 * rng.normal(size=4000)
        lib = np.array(sorted((r, m, c) for r, m, c, *_ in rainflow.extract_cycles(y)))
        mine = np.array(sorted(counted(y, pieces)))
        assert mine.shape == lib.shape
        np.testing.assert_allclose(mine, lib, rtol=0, atol=1e-9)


def test_residue_memory_stays_bounded():
    c = RainflowCounter(CURVE)
    rng = np.random.default_rng(0)
    for _ in range(200):
        c.add(rng.normal(size=500))
    assert c.residue.size < 40 and c.cycles > 30_000


def test_reversals_and_cycle_extrema():
    assert reversals([0.0, 5.0, 6.0, 6.0, 1.0, 2.0, 3.0]).tolist() == [0.0, 6.0, 1.0, 3.0]
    phi = np.linspace(0.0, 4.0 * np.pi, 360, endpoint=False)
    y = 7.0 * np.cos(3.0 * phi + np.radians(3.0))    # extremes half-way between samples
    ext = cycle_extrema(y[None])
    assert ext.size == 12 and np.allclose(np.abs(ext), 7.0, rtol=5e-6)
    assert np.abs(y).max() < 7.0 * (1.0 - 1e-3)       # the samples alone miss the peak by 0.14 %


def test_torque_history_synthesis_convention():
    """T(phi) = mean + sum Re(T_n e^{i k_n phi}), as the solver's phasors."""
    ph = np.zeros((1, 24), dtype=complex)
    ph[0, ORDERS == 3.0] = 100.0 * np.exp(0.5j)
    h = torque_history(ph, [40.0], 720)
    phi = np.linspace(0.0, 4.0 * np.pi, 720, endpoint=False)
    np.testing.assert_allclose(h[0], 40.0 + 100.0 * np.cos(3.0 * phi + 0.5), atol=1e-9)


def test_damage_against_a_hand_calculation():
    """n engine cycles of T = T_m + T_a cos(3 phi) on the rear end: 6 load cycles per engine
    cycle (order 3 over the 720 deg cycle), 12 n reversals, so 6 n - 1/2 rainflow cycles of
    amplitude tau_a = alpha T_a / W_p at mean tau_m = alpha T_m / W_p. By hand, with the shipped
    data (W_p = 1.2058e-4 m^3, alpha = 1.6, tau_e = 187.6 MPa, m = 5, N_knee = 1e7,
    tau_u = 461.9 MPa): T_a = 20 kNm -> tau_a = 265.39 MPa, T_m = 2 kNm -> tau_m = 26.539 MPa,
    tau_eq = 265.39 / (1 - 26.539 / 461.9) = 281.57 MPa, N = 1e7 (187.6 / 281.57)^5 = 1.3129e6."""
    n = 50
    mon = FatigueMonitor(RUBBER)
    ph = np.zeros((n, 24), dtype=complex)
    ph[:, ORDERS == 3.0] = 20_000.0
    mon.add_cycles('rear_end', ph, np.full(n, 2000.0))
    tau_a = 1.6 * 20_000.0 / 1.2058e-4
    tau_m = 1.6 * 2_000.0 / 1.2058e-4
    tau_eq = tau_a / (1.0 - tau_m / 461.9e6)
    assert tau_eq == pytest.approx(281.57e6, rel=1e-4)
    n_fail = 1e7 * (187.6e6 / tau_eq) ** 5
    assert n_fail == pytest.approx(1.3129e6, rel=1e-3)
    rep = mon.report().sections['rear_end']
    assert rep.cycles == pytest.approx(6 * n - 0.5)
    assert rep.damage == pytest.approx((6 * n - 0.5) / n_fail, rel=1e-6)
    assert rep.max_equivalent_MPa == pytest.approx(tau_eq / 1e6, rel=1e-6)
    assert rep.safety_factor == pytest.approx(187.6e6 / tau_eq, rel=1e-6)
    # below the endurance limit: Haibach slope 9 (configured), none without it
    low = SNCurve.of(RUBBER.fatigue, RUBBER.fatigue.sections[1])
    assert low.damage([100e6], [0.0], [1000.0]) == pytest.approx(1000.0 / (1e7 * (187.6 / 100.0) ** 9), rel=1e-9)
    plain = SNCurve(187.6e6, 5.0, 1e7, 461.9e6)
    assert plain.damage([100e6], [0.0], [1000.0]) == 0.0
    assert math.isinf(plain.cycles_to_failure(100e6))
    assert plain.damage([100e6], [500e6], [1.0]) == math.inf or plain.equivalent_amplitude(100e6, 500e6) == math.inf


def test_fatigue_of_a_run_up_per_section_and_streaming_equals_batch():
    """A full-load run-up of the rubber engine solved as one batch and fed in pieces: the same
    damage; the worst section and the safety factors are reported."""
    solver = Solver(RUBBER)
    speeds = np.arange(1000.0, 2550.0, 1.0)
    res = solver.sweep(speeds, SyntheticPressure(RUBBER.engine), 1.0)
    whole = FatigueMonitor(RUBBER)
    whole.update(res)
    pieces = FatigueMonitor(RUBBER)
    for k in range(0, speeds.size, 97):
        pieces.update(res.cycle(k) if k + 1 == speeds.size else _slice(res, k, k + 97))
    a, b = whole.report(), pieces.report()
    assert a.engine_cycles == b.engine_cycles == speeds.size
    for name in ('front_end', 'rear_end'):
        assert a.sections[name].damage == pytest.approx(b.sections[name].damage, rel=1e-12)
        assert a.sections[name].safety_factor == pytest.approx(b.sections[name].safety_factor, rel=1e-12)
        assert a.sections[name].damage > 0.0
    # the largest equivalent amplitude is at least the largest vibratory peak of the section
    rear = res.sections['rear_end']
    tau_peak = 1.6 * rear.vibratory_peak_Nm.max() / 1.2058e-4
    assert a.sections['rear_end'].max_equivalent_MPa * 1e6 >= 0.99 * tau_peak
    assert a.worst.section in ('front_end', 'rear_end') and 'worst section' in a.describe()


def _slice(res, a, b):
    from tva_ros.core.pipeline import concat_results
    return concat_results([res.cycle(i) for i in range(a, min(b, res.speed_rpm.size))])


def test_fatigue_bad_input():
    from tva_ros.core.config import parse_config, shipped_config_path, ConfigError
    import yaml
    with pytest.raises(FatigueInputError, match='no fatigue data'):
        FatigueMonitor(RUBBER).add_cycles('crank3', np.zeros((1, 24)), [0.0])
    with pytest.raises(FatigueInputError, match='24 orders'):
        torque_history(np.zeros((1, 10)), [0.0])
    data = yaml.safe_load(shipped_config_path('rubber').read_text())
    del data['fatigue']
    with pytest.raises(FatigueInputError, match='no fatigue block'):
        FatigueMonitor(parse_config(data, 'x.yaml'))
    data = yaml.safe_load(shipped_config_path('rubber').read_text())
    data['fatigue']['sections']['middle'] = data['fatigue']['sections']['rear_end']
    with pytest.raises(ConfigError, match=r'fatigue\.sections\.middle: unknown section'):
        parse_config(data, 'x.yaml')
    data = yaml.safe_load(shipped_config_path('rubber').read_text())
    data['fatigue']['sn_slop'] = 5.0
    with pytest.raises(ConfigError, match=r'fatigue\.sn_slop: unknown key'):
        parse_config(data, 'x.yaml')


def test_residue_cap_keeps_memory_bounded_on_a_diverging_history():
    """A run-up's history diverges (each peak above the last): the residue grows with it. Capped,
    its oldest part is counted as half cycles early: the same damage as counting it at the end."""
    curve = SNCurve(100.0, 5.0, 1e7, 1e4, 9.0)
    k = np.arange(20_000)
    y = (50.0 + 100.0 * k / k.size) * np.where(k % 2, 1.0, -1.0) + 0.3 * np.sin(k)
    runs = {}
    for cap in (100_000, 200):
        c = RainflowCounter(curve, max_residue=cap)
        for part in np.array_split(y, 50):
            c.add(part)
        runs[cap] = c
    assert runs[100_000].residue.size > 4000 and runs[200].residue.size <= 200
    assert runs[200].total_damage == pytest.approx(runs[100_000].total_damage, rel=1e-9)
    assert runs[200].total_damage > 0.0
