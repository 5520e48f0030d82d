"""Energy balance per order: mean input power of the station torques equals the dissipated power.

The excitation is rebuilt here from the method document (gas force on gauge pressure, series
inertia force, tangential force, own DFT, own firing phases); the damping powers are computed
from the YAML numbers (absolute damping, hysteretic loss factors, the silicone law of the method
doc). Only theta comes from the solver. For each order n at Omega_n:

    1/2 Re(T_n . conj(i Omega_n theta_n))
        = 1/2 Omega^2 theta^H C_a theta + sum_shafts,rubber 1/2 d k Omega |dtheta|^2
          + sum_films 1/2 c(f) Omega^2 |dtheta|^2
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

if str(Path(__file__).resolve().parents[1]) not in sys.path:  # source checkout, not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import yaml  # noqa: E402

from tva_ros.core.pipeline import Solver  # noqa: E402
from tva_ros.core.config import load_config, shipped_config_path  # noqa: E402
from tva_ros.core.pressure import DigitisedPressure, SyntheticPressure  # noqa: E402

N = 720
ORD = np.arange(1, 25) / 2.0
KELVIN = 273.15


def raw(variant: str) -> dict:
    return yaml.safe_load(shipped_config_path(variant).read_text(encoding='utf-8'))


def throw_torque(e: dict, p_bar: np.ndarray, omega: float) -> np.ndarray:
    """M_t(alpha) of the method doc, section 2, on alpha = 0, 1, .. 719 deg."""
    r = e['stroke_m'] / 2
    lam = r / e['conrod_length_m']
    a = np.radians(np.arange(N) * 720.0 / N)
    beta = np.arcsin(lam * np.sin(a))
    f_g = math.pi * e['bore_m'] ** 2 / 4 * (p_bar - e['crankcase_pressure_bar']) * 1e5
    f_ia = -e['oscillating_mass_kg'] * r * omega ** 2 * (
        np.cos(a) + lam * np.cos(2 * a) - lam ** 3 / 4 * np.cos(4 * a) + 9 * lam ** 5 / 128 * np.cos(6 * a))
    return (f_g + f_ia) * np.sin(a + beta) / np.cos(beta) * r


def station_phasors(data: dict, p_bar: np.ndarray, omega: float) -> np.ndarray:
    """(24, n_stations) torque phasors, convention f = f0 + sum Re(F_n e^{i k phi})."""
    e = data['engine']
    alpha = np.arange(N) * (4 * math.pi / N)
    out = np.zeros((24, len(data['stations'])), dtype=complex)
    for j, s in enumerate(data['stations']):
        q = s.get('cylinder')
        if q is None:
            continue
        tq = throw_torque(e, p_bar[q - 1], omega)
        f_n = (2.0 / N) * (np.exp(-1j * np.outer(ORD, alpha)) @ tq)
        phi_q = e['firing_order'].index(q) * 4 * math.pi / e['cylinders']
        out[:, j] = f_n * np.exp(-1j * ORD * phi_q)
    return out


def film_c(elem: dict, f_hz: np.ndarray) -> np.ndarray:
    s = elem['silicone']
    t = elem['film_temperature_C'] + KELVIN
    g_v = s['G02'] * np.exp(s['B02'] / t) * f_hz ** (s['a02'] - s['a12'] / t)
    return g_v * elem['clearance_factor_m3'] / (2 * math.pi * f_hz)


def dissipation(data: dict, theta: np.ndarray, omega: float) -> tuple[np.ndarray, dict]:
    """Per-order dissipated power (24,) and per-damper-element power per order."""
    names = [s['name'] for s in data['stations']]
    big_omega = ORD * omega
    total = np.zeros(24)
    c_a = data['absolute_damping']['damping_Nms_per_rad']
    for s in data['absolute_damping']['stations']:
        total += 0.5 * c_a * big_omega ** 2 * np.abs(theta[:, names.index(s)]) ** 2
    per_damper = {}
    for con in data['connections']:
        name = con.get('name', f"{con['from']}-{con['to']}")
        rel2 = np.abs(theta[:, names.index(con['to'])] - theta[:, names.index(con['from'])]) ** 2
        if con['type'] == 'viscous':
            p = 0.5 * film_c(con, big_omega / (2 * math.pi)) * big_omega ** 2 * rel2
        else:
            p = 0.5 * con['loss_factor'] * con['stiffness_Nm_per_rad'] * big_omega * rel2
        if con['type'] != 'shaft':
            per_damper[name] = p
        total += p
    return total, per_damper


@pytest.mark.parametrize('variant', ['none', 'viscous', 'rubber'])
@pytest.mark.parametrize('pressure', ['digitised', 'synthetic'])
def test_energy_balance_per_order(variant, pressure):
    data = raw(variant)
    cfg = load_config(variant)
    solver = Solver(cfg)
    model = DigitisedPressure() if pressure == 'digitised' else SyntheticPressure(cfg.engine)
    speeds = np.array([1000.0, 1450.0, 1800.0, 2166.0, 2500.0])
    traces = model.traces_bar(speeds, 1.0, N)
    n_cyl = data['engine']['cylinders']
    for i, rpm in enumerate(speeds):
        # cylinders with slightly different pressures, so the minor orders are excited too
        p = traces[i][None, :] * (1.0 + 0.03 * np.arange(n_cyl))[:, None]
        res = solver.solve(rpm, p)
        theta = res.theta[0]
        omega = rpm * 2 * math.pi / 60
        t_n = station_phasors(data, p, omega)
        p_in = 0.5 * np.real(np.sum(t_n * np.conj(1j * ORD[:, None] * omega * theta), axis=-1))
        p_diss, per_damper = dissipation(data, theta, omega)
        assert np.all(p_diss > 0)
        np.testing.assert_allclose(p_in, p_diss, rtol=1e-6, atol=1e-9 * p_diss.max(),
                                   err_msg=f'{variant} {pressure} {rpm} r/min')
        # Results.damper_power_W: the cycle mean summed over orders, per damper element
        assert set(res.damper_power_W) == set(per_damper)
        for name, p_order in per_damper.items():
            assert res.damper_power_W[name][0] == pytest.approx(p_order.sum(), rel=1e-9), name


@pytest.mark.parametrize('variant', ['viscous', 'rubber'])
def test_damper_power_sweep_matches_own_sum(variant):
    data = raw(variant)
    res = Solver(load_config(variant)).sweep(np.arange(1000.0, 2551.0, 50.0), DigitisedPressure())
    for s, rpm in enumerate(res.speed_rpm):
        _, per_damper = dissipation(data, res.theta[s], rpm * 2 * math.pi / 60)
        for name, p_order in per_damper.items():
            assert res.damper_power_W[name][s] == pytest.approx(p_order.sum(), rel=1e-9)
    # a damper that does its job dissipates a noticeable power at the 6/I resonance region
    assert max(p.max() for p in res.damper_power_W.values()) > 1.0
