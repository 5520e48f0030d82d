"""Steady-state frequency response against an independent time-domain integration.

The station torques are rebuilt here from the crank-throw torque of one cylinder (own DFT and
own firing phases from the YAML), the equations M th'' + C th' + K th = T(t) are integrated with
scipy's solve_ivp (LSODA) from rest until the transient has decayed, and the order amplitudes of the last
whole cycles are extracted by a least-squares harmonic fit (equivalent to an FFT over whole
cycles, plus a slowly varying polynomial that absorbs any residual rigid-body drift).

Two cases where the time domain is exact:
* all orders at once, loss factors set to 0 (no hysteretic damping) and absolute damping at
  every station (the free shaft then has a damped rigid-body mode);
* one order at a time with the shipped damping, the hysteretic parts replaced by their viscous
  equivalent at that order's frequency, c = d k / Omega_n.
The mean torque is dropped: it only accelerates the free shaft and does not affect the orders.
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
from scipy.integrate import solve_ivp  # noqa: E402

from tva_ros.core.config import parse_config, shipped_config_path  # noqa: E402
from tva_ros.core.excitation import ORDERS, ExcitationOperator, Kinematics  # noqa: E402
from tva_ros.core.model import TorsionalModel  # noqa: E402
from tva_ros.core.pressure import DigitisedPressure  # noqa: E402
from tva_ros.core.response import solve_orders  # noqa: E402

from excitation_reference import cylinder_torque  # noqa: E402

N_SAMPLES = 720
WINDOW_CYCLES = 4
POINTS_PER_CYCLE = 256


def raw(variant: str) -> dict:
    return yaml.safe_load(shipped_config_path(variant).read_text(encoding='utf-8'))


def own_matrices(data: dict) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Inertias, elastic K, loss stiffness (d k) and absolute damping, from the YAML numbers."""
    names = [s['name'] for s in data['stations']]
    n = len(names)
    inertia = np.array([float(s['inertia_kgm2']) for s in data['stations']])
    k, kd, c = np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, n))
    for con in data['connections']:
        a, b = names.index(con['from']), names.index(con['to'])
        for mat, val in ((k, con['stiffness_Nm_per_rad']),
                         (kd, con['loss_factor'] * con['stiffness_Nm_per_rad'])):
            mat[a, a] += val
            mat[b, b] += val
            mat[a, b] -= val
            mat[b, a] -= val
    for s in data['absolute_damping']['stations']:
        i = names.index(s)
        c[i, i] += data['absolute_damping']['damping_Nms_per_rad']
    return names, inertia, k, kd, c


def own_station_phasors(data: dict, cyl_torque: np.ndarray) -> np.ndarray:
    """T_n at each station (24, n): own DFT of each throw torque, own firing phases."""
    names = [s['name'] for s in data['stations']]
    firing = data['engine']['firing_order']
    n_cyl = data['engine']['cylinders']
    alpha = np.arange(N_SAMPLES) * (4 * math.pi / N_SAMPLES)     # 0 .. 720 deg
    out = np.zeros((24, len(names)), dtype=complex)
    for st_i, s in enumerate(data['stations']):
        q = s.get('cylinder')
        if q is None:
            continue
        phi_q = firing.index(q) * (4 * math.pi / n_cyl)
        for n_i, order in enumerate(ORDERS):
            f_n = 2.0 / N_SAMPLES * np.sum(cyl_torque[q - 1] * np.exp(-1j * order * alpha))
            out[n_i, st_i] = f_n * np.exp(-1j * order * phi_q)
    return out


def integrate(inertia, k, c, phasors, omegas, cycle_s, t_min_s):
    """Integrate from rest; return complex amplitudes (len(omegas), n) fitted on the last cycles."""
    n = len(inertia)
    minv = 1.0 / inertia
    a = np.block([[np.zeros((n, n)), np.eye(n)], [-minv[:, None] * k, -minv[:, None] * c]])
    t_re, t_im = phasors.real.T.copy(), phasors.imag.T.copy()

    def rhs(t, x):
        dx = a @ x
        dx[n:] += minv * (t_re @ np.cos(omegas * t) - t_im @ np.sin(omegas * t))
        return dx

    n_cyc = int(math.ceil(t_min_s / cycle_s)) + WINDOW_CYCLES
    t_eval = cycle_s * (n_cyc - WINDOW_CYCLES) + np.arange(WINDOW_CYCLES * POINTS_PER_CYCLE) * (
        cycle_s / POINTS_PER_CYCLE)
    # LSODA switches to its stiff (BDF) branch with the exact, constant Jacobian: the
    # gear-train / pulley modes (~3 kHz) would otherwise limit an explicit step size
    sol = solve_ivp(rhs, (0.0, n_cyc * cycle_s), np.zeros(2 * n), method='LSODA',
                    rtol=1e-8, atol=1e-13, t_eval=t_eval, jac=lambda t, x: a)
    assert sol.success, sol.message
    tt = (t_eval - t_eval[0]) / cycle_s
    cols = [np.ones_like(tt), tt, tt ** 2]
    for om in omegas:
        cols += [np.cos(om * t_eval), np.sin(om * t_eval)]
    coef, *_ = np.linalg.lstsq(np.array(cols).T, sol.y[:n].T, rcond=None)
    # x(t) = Re(X e^{i W t}) = Re X cos - Im X sin
    return coef[3::2] - 1j * coef[4::2]


def settling_time(inertia, k, c, rigid_efolds: float = 12.0) -> float:
    """Time for the transient from rest to decay: the elastic modes to e^-12 of their start and
    the rigid-body velocity mode to e^-rigid_efolds (what is left of it is a slow drift that the
    quadratic polynomial of the fit absorbs)."""
    n = len(inertia)
    minv = 1.0 / inertia
    a = np.block([[np.zeros((n, n)), np.eye(n)], [-minv[:, None] * k, -minv[:, None] * c]])
    rates = np.sort(-np.linalg.eigvals(a).real)
    rates = rates[rates > 1e-6]                                  # drop the rigid-body position
    assert rates[0] > 0
    return max(rigid_efolds / rates[0], 12.0 / rates[1])


def excitation(data: dict, cfg, model: TorsionalModel, speed_rpm: float):
    omega = speed_rpm * 2 * math.pi / 60
    p = DigitisedPressure(data['engine']['crankcase_pressure_bar']).traces_bar(speed_rpm, 1.0, N_SAMPLES)
    p = np.broadcast_to(p, (data['engine']['cylinders'], N_SAMPLES))
    torque = cylinder_torque(Kinematics(cfg.engine), p, omega)
    mine = own_station_phasors(data, torque)
    # the solver's own excitation must give the same station phasors
    _, code = ExcitationOperator(cfg.engine, model.cylinder_station, model.n_stations)(p[None], np.array([omega]))
    code = code[0]
    np.testing.assert_allclose(code, mine, rtol=0, atol=1e-9 * np.abs(mine).max())
    return omega, mine


CASES = [('none', 1800.0), ('rubber', 2000.0)]


@pytest.mark.parametrize('variant, speed_rpm', CASES)
def test_all_orders_no_hysteresis_matches_time_domain(variant, speed_rpm):
    data = raw(variant)
    for con in data['connections']:
        con['loss_factor'] = 0.0
    data['absolute_damping']['damping_Nms_per_rad'] = 5.0
    data['absolute_damping']['stations'] = [s['name'] for s in data['stations']]
    cfg = parse_config(data, source=f'{variant}-no-hysteresis')
    model = TorsionalModel(cfg)
    names, inertia, k, kd, c = own_matrices(data)
    assert not kd.any()
    omega, phasors = excitation(data, cfg, model, speed_rpm)
    theta = solve_orders(model, omega, phasors)                 # (24, n)

    t_min = settling_time(inertia, k, c)
    assert t_min < 1.5, t_min
    td = integrate(inertia, k, c, phasors, ORDERS * omega, 4 * math.pi / omega, t_min)
    for station in ('pulley', 'flywheel'):
        j = names.index(station)
        ref = np.abs(theta[:, j])
        dominant = ref >= 0.05 * ref.max()
        assert dominant.sum() >= 3
        err = np.abs(td[dominant, j] - theta[dominant, j]) / ref[dominant]
        assert err.max() < 0.01, (station, ORDERS[dominant], err)
        # every order, relative to the largest one
        assert np.abs(td[:, j] - theta[:, j]).max() < 1e-3 * ref.max()


PER_ORDER = [('none', 1800.0, (6.0, 7.5)), ('rubber', 2000.0, (3.0, 6.0))]


@pytest.mark.parametrize('variant, speed_rpm, orders', PER_ORDER)
def test_single_orders_equivalent_viscous_matches_time_domain(variant, speed_rpm, orders):
    data = raw(variant)
    cfg = parse_config(data, source=variant)
    model = TorsionalModel(cfg)
    names, inertia, k, kd, c = own_matrices(data)
    assert kd.any()
    omega, phasors = excitation(data, cfg, model, speed_rpm)
    theta = solve_orders(model, omega, phasors)
    for order in orders:
        n_i = int(np.argmin(np.abs(ORDERS - order)))
        big_omega = order * omega
        c_eq = c + kd / big_omega                                 # hysteretic -> viscous at Omega_n
        t_min = settling_time(inertia, k, c_eq, rigid_efolds=5.0)
        assert t_min < 1.5, t_min
        td = integrate(inertia, k, c_eq, phasors[n_i:n_i + 1], np.array([big_omega]),
                       4 * math.pi / omega, t_min)[0]
        for station in ('pulley', 'flywheel'):
            j = names.index(station)
            err = abs(td[j] - theta[n_i, j]) / abs(theta[n_i, j])
            assert err < 0.01, (station, order, err, abs(td[j]), abs(theta[n_i, j]))
