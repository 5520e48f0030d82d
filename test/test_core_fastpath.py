"""The solver's fast path against the plain textbook path, quantity by quantity.

``Solver`` precomputes and fuses (one rFFT of the gas torque with the inertia harmonics cached,
the diagonalised state space, a rank-one correction for the viscous film, one product for every
derived phasor, a 362-point float32 synthesis refined by parabolas, the film law evaluated once
per cycle). Here the same cycle is computed the plain way from the same model: crank-throw
torque on the grid, its DFT, the phasors at the stations, one dense complex solve per order
(``solve_orders``), explicit differences of station phasors, and a dense float64 synthesis of
20 000 points per cycle for the peaks.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

if str(Path(__file__).resolve().parents[1]) not in sys.path:  # source checkout, not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from tva_ros.core import loads  # noqa: E402
from tva_ros.core.pipeline import Solver  # noqa: E402
from tva_ros.core.config import load_config  # noqa: E402
from tva_ros.core.excitation import ORDERS, Kinematics, harmonics  # noqa: E402
from tva_ros.core.dampers import FilmLaw, viscous_film_properties  # noqa: E402
from tva_ros.core.model import TorsionalModel  # noqa: E402
from tva_ros.core.pressure import SyntheticPressure  # noqa: E402
from tva_ros.core.response import solve_orders  # noqa: E402

from excitation_reference import cylinder_torque, station_excitation  # noqa: E402

SPEEDS = np.array([800.0, 1346.0, 1733.0, 2040.0, 2166.0, 2550.0])
PHI = np.linspace(0.0, 4.0 * math.pi, 20000, endpoint=False)
SYNTH = np.exp(1j * np.outer(ORDERS, PHI))                       # (24, 20000)


def dense(phasors: np.ndarray) -> np.ndarray:
    """sum_n Re(X_n e^{i k_n phi}) on the dense grid: (..., 24) -> (..., 20000)."""
    return (phasors @ SYNTH).real


def cycle_pressures(cfg, n_samples: int) -> np.ndarray:
    """(S, n_cyl, N): synthetic full-load traces with a cylinder spread (excites the minor orders)."""
    traces = SyntheticPressure(cfg.engine).traces_bar(SPEEDS, 1.0, n_samples)
    spread = 1.0 + 0.04 * np.sin(np.arange(cfg.engine.cylinders))
    return 1.0 + (traces[:, None, :] - 1.0) * spread[None, :, None]


def reference(cfg, speed_rpm: float, p: np.ndarray) -> dict:
    model = TorsionalModel(cfg)
    omega = speed_rpm * 2 * math.pi / 60
    torque = cylinder_torque(Kinematics(cfg.engine), p, omega)          # (n_cyl, N)
    cyl_mean, harm = harmonics(torque)
    theta = solve_orders(model, omega, station_excitation(harm, cfg.engine, model.cylinder_station,
                                                          model.n_stations))
    out = {'theta': theta, 'cyl_mean': cyl_mean, 'sections': {}, 'power': {}, 'shear': {}, 'deform': {}}
    for name, sec in cfg.sections.items():
        a, b = cfg.index(sec.front), cfg.index(sec.rear)
        phasor = loads.section_stiffness(cfg, sec) * (theta[:, a] - theta[:, b])
        ahead = loads.stations_ahead(cfg, sec)
        mean = sum(cyl_mean[q - 1] for q, j in model.cylinder_station.items() if j in ahead)
        if cfg.gear_train_station is not None and cfg.index(cfg.gear_train_station) in ahead:
            mean -= cfg.engine.gear_train_torque_Nm
        y = dense(phasor)
        out['sections'][name] = (phasor, mean, np.abs(y + mean).max(), np.abs(y).max())
    for elem in cfg.dampers:
        rel = theta[:, cfg.index(elem.rear)] - theta[:, cfg.index(elem.front)]
        w = ORDERS * omega
        if elem in cfg.viscous_elements:
            _, c = viscous_film_properties(elem, w / (2 * math.pi))
            out['power'][elem.name] = np.sum(0.5 * c * w ** 2 * np.abs(rel) ** 2)
        else:
            out['power'][elem.name] = np.sum(0.5 * elem.loss_factor * elem.stiffness_Nm_per_rad * w
                                             * np.abs(rel) ** 2)
            tau = np.abs(dense(rel)).max() * elem.stiffness_Nm_per_rad / elem.shear_section_modulus_m3
            out['shear'][elem.name] = tau
            if elem.outer_radius_m is not None:
                out['deform'][elem.name] = (tau * elem.shear_section_modulus_m3 / elem.stiffness_Nm_per_rad
                                            * elem.outer_radius_m / elem.thickness_m * 100.0)
    out['overall_deg'] = np.degrees(np.abs(dense(theta.T)).max(axis=-1))
    inertia = model.inertia
    elastic = theta[:, cfg.index(cfg.measurement_station)] - theta @ inertia / inertia.sum()
    out['elastic_deg'] = np.degrees(np.abs(elastic).max())
    return out


def close(actual, expected, rtol, what):
    actual, expected = np.asarray(actual), np.asarray(expected)
    scale = max(np.abs(expected).max(), 1e-300)
    err = np.abs(actual - expected).max() / scale
    assert err <= rtol, f'{what}: {err:.3g} relative to the largest value (allowed {rtol:g})'


@pytest.mark.parametrize('n_samples', [720, 500])
@pytest.mark.parametrize('variant', ['none', 'viscous', 'rubber'])
def test_fast_path_equals_textbook_path(variant, n_samples):
    cfg = load_config(variant)
    solver = Solver(cfg)
    p_all = cycle_pressures(cfg, n_samples)
    batch = solver.solve(SPEEDS, p_all)
    for s, rpm in enumerate(SPEEDS):
        ref = reference(cfg, rpm, p_all[s])
        for res, i, how in ((solver.solve(rpm, p_all[s]), 0, 'one cycle'), (batch, s, 'batch')):
            what = f'{variant} N={n_samples} {rpm:g} r/min {how}'
            close(res.theta[i], ref['theta'], 1e-11, f'{what} theta')
            close(res.cylinder_mean_Nm[i], ref['cyl_mean'], 1e-11, f'{what} cylinder mean')
            for name, (phasor, mean, peak, vib) in ref['sections'].items():
                sec = res.sections[name]
                close(sec.phasors_Nm[i], phasor, 1e-11, f'{what} {name} phasors')
                assert sec.mean_Nm[i] == pytest.approx(mean, rel=1e-11, abs=1e-9), f'{what} {name} mean'
                # the 362-point parabola-refined float32 synthesis against 20 000 float64 points
                assert sec.peak_Nm[i] == pytest.approx(peak, rel=1e-3), f'{what} {name} peak'
                assert sec.vibratory_peak_Nm[i] == pytest.approx(vib, rel=1e-3), f'{what} {name} vibratory'
            assert set(res.damper_power_W) == set(ref['power'])
            for name, pw in ref['power'].items():
                assert res.damper_power_W[name][i] == pytest.approx(pw, rel=1e-10), f'{what} {name} power'
            for name, tau in ref['shear'].items():
                assert res.shear_stress_Pa[name][i] == pytest.approx(tau, rel=1e-3), f'{what} {name} shear'
            assert set(res.deformation_pct) == set(ref['deform'])
            for name, eps in ref['deform'].items():
                assert res.deformation_pct[name][i] == pytest.approx(eps, rel=1e-3), f'{what} {name} deformation'
            close(res.overall_deg[i], ref['overall_deg'], 1e-3, f'{what} overall angle')
            meas = res.check(f'order_amplitude[{cfg.measurement_station}]').value[i]
            assert meas == pytest.approx(ref['elastic_deg'], rel=1e-11), f'{what} elastic amplitude'


def test_film_law_factorised_per_order_equals_the_silicone_law():
    """The viscous solver evaluates k(f), c(f) as fixed per-order factors times a power of the speed."""
    cfg = load_config('viscous')
    elem = cfg.viscous_elements[0]
    solver = Solver(cfg)
    omega = SPEEDS * 2 * math.pi / 60
    k, c = solver.modal.film_at_orders(omega)
    k_ref, c_ref = viscous_film_properties(elem, omega[:, None] * ORDERS / (2 * math.pi))
    np.testing.assert_allclose(k, k_ref, rtol=1e-12)
    np.testing.assert_allclose(c, c_ref, rtol=1e-12)
    # and the law at another temperature is the law's own evaluation there
    hot = FilmLaw.of(elem, temperature_C=140.0)
    assert hot(50.0)[0] < FilmLaw.of(elem)(50.0)[0]


@pytest.mark.parametrize('variant', ['none', 'viscous', 'rubber'])
def test_batch_in_blocks_equals_the_whole_batch_at_once(variant, monkeypatch):
    """``ExcitationOperator.orders`` and ``extremes`` take a long batch in blocks (the cache):
    the same numbers, bit for bit, as the whole batch at once (a length that is no multiple of
    the blocks), and as each cycle solved alone (to the last bits of the batched products)."""
    from tva_ros.core import excitation, response
    cfg = load_config(variant)
    solver = Solver(cfg)
    rng = np.random.default_rng(11)
    speeds = np.linspace(cfg.engine.speed_min_rpm, cfg.engine.speed_max_rpm, 203)
    traces = SyntheticPressure(cfg.engine).traces_bar(speeds, 1.0, 720)
    p = 1.0 + (traces[:, None, :] - 1.0) * rng.uniform(0.9, 1.1, (speeds.size, cfg.engine.cylinders, 1))
    assert speeds.size > 2 * excitation.ORDERS_BLOCK and speeds.size % response.EXTREMES_BLOCK
    blocks = solver.solve(speeds, p)
    monkeypatch.setattr(excitation, 'ORDERS_BLOCK', 10 ** 9)
    monkeypatch.setattr(response, 'EXTREMES_BLOCK', 10 ** 9)
    whole = solver.solve(speeds, p)
    np.testing.assert_array_equal(blocks.theta, whole.theta)
    np.testing.assert_array_equal(blocks.overall_deg, whole.overall_deg)
    np.testing.assert_array_equal(blocks.cylinder_mean_Nm, whole.cylinder_mean_Nm)
    for a, b in zip(blocks.checks, whole.checks):
        np.testing.assert_array_equal(a.value, b.value, err_msg=a.name)
    for i in (0, 64, 150, 202):
        one = solver.solve(speeds[i], p[i])
        np.testing.assert_allclose(blocks.theta[i], one.theta[0], rtol=1e-12, atol=1e-14 * np.abs(one.theta).max())
        np.testing.assert_allclose(blocks.overall_deg[i], one.overall_deg[0], rtol=1e-6)
