"""Lumped damper thermal model (tva_ros.condition.thermal) and the film temperature feedback."""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from tva_ros.condition.thermal import (DamperTemperature, FilmFeedback, ThermalInputError, ThermalModel,
                                       convection_coefficient_W_per_m2K)
from tva_ros.core.config import DamperThermal, load_config
from tva_ros.core.dampers import permissible_power
from tva_ros.core.pipeline import Solver
from tva_ros.core.pressure import SyntheticPressure

VISCOUS = load_config('viscous')
FILM = VISCOUS.viscous_elements[0]
MODEL = ThermalModel(FILM.thermal)


def test_convection_coefficient_by_hand():
    # D = 0.3 m at 2000 r/min: v = pi 0.3 2000 / 60 = 31.416 m/s, h = 7.56 x 31.416^0.8
    assert convection_coefficient_W_per_m2K(0.3, 2000.0) == pytest.approx(7.56 * 31.41593 ** 0.8, rel=1e-6)
    assert convection_coefficient_W_per_m2K(0.3, 2000.0) == pytest.approx(119.1, abs=0.1)
    g = MODEL.conductance_W_per_K(2000.0)
    assert g == pytest.approx(1.23 * 0.1396 * 7.56 * (math.pi * 0.298 * 2000.0 / 60.0) ** 0.8, rel=1e-12)


def test_steady_state_is_the_energy_balance():
    """After many time constants the body carries P away by convection: T = T_amb + P / (G)."""
    for speed, power in ((1300.0, 300.0), (2200.0, 826.0), (800.0, 40.0)):
        g = MODEL.conductance_W_per_K(speed)
        t = MODEL.simulate(np.full(400, 60.0), power, speed)          # 24 000 s, > 30 time constants
        assert t[-1] == pytest.approx(51.0 + power / g, abs=1e-6)
        assert g * (t[-1] - 51.0) == pytest.approx(power, rel=1e-9)   # heat out = heat in


def test_time_constant_is_heat_capacity_over_conductance():
    speed, power = 2000.0, 500.0
    tau = MODEL.time_constant_s(speed)
    assert tau == pytest.approx(9650.0 / MODEL.conductance_W_per_K(speed), rel=1e-12)
    rise = power / MODEL.conductance_W_per_K(speed)
    t = MODEL.simulate(np.full(1000, tau / 1000.0), power, speed)
    assert t[-1] - 51.0 == pytest.approx(rise * (1.0 - math.exp(-1.0)), rel=1e-9)   # 63.2 % after tau
    assert 300.0 < tau < 900.0          # minutes, as a damper of this size


def test_step_against_scipy_ode_integration():
    """Piecewise-constant power and speed (a run-up with a dwell): the exact step agrees with
    scipy's adaptive integration of C dT/dt = P - G(n) (T - T_amb) at every step end."""
    rng = np.random.default_rng(4)
    dt = rng.uniform(0.05, 40.0, 300)
    speed = np.concatenate([np.linspace(800.0, 2500.0, 200), np.full(100, 1300.0)])
    power = rng.uniform(0.0, 900.0, 300)
    ends = np.cumsum(dt)
    c, amb = FILM.thermal.heat_capacity_J_per_K, FILM.thermal.ambient_temperature_C

    def rhs(t, y):
        k = min(np.searchsorted(ends, t, side='right'), 299)
        return [(power[k] - MODEL.conductance_W_per_K(speed[k]) * (y[0] - amb)) / c]
    ref, y = [], [amb]
    start = 0.0
    for k in range(300):                 # integrate each piece on its own (inputs jump at the ends)
        sol = solve_ivp(rhs, (start, ends[k]), y, rtol=1e-11, atol=1e-11, method='DOP853')
        y = [sol.y[0, -1]]
        ref.append(y[0])
        start = ends[k]
    batched = MODEL.simulate(dt, power, speed)
    np.testing.assert_allclose(batched, ref, rtol=0, atol=1e-7)
    body, loop = amb, []
    for k in range(300):                 # the streaming step gives the same
        body = float(MODEL.step(body, dt[k], power[k], speed[k]))
        loop.append(body)
    np.testing.assert_allclose(loop, batched, rtol=0, atol=1e-9)


def test_step_is_stable_for_any_step_and_at_standstill():
    t = MODEL.step(51.0, 1.0e6, 500.0, 2000.0)              # far beyond the time constant
    assert t == pytest.approx(float(MODEL.steady_temperature_C(500.0, 2000.0)), rel=1e-12)
    assert MODEL.step(60.0, 10.0, 965.0, 0.0) == pytest.approx(61.0, rel=1e-12)   # no cooling: P dt / C
    # a long batch crosses many exponential blocks without overflow
    t = MODEL.simulate(np.full(5000, 50.0), 300.0, 1500.0)
    assert np.isfinite(t).all() and t[-1] == pytest.approx(float(MODEL.steady_temperature_C(300.0, 1500.0)))
    with pytest.raises(ThermalInputError, match='not negative'):
        MODEL.step(51.0, -1.0, 100.0, 1000.0)


def test_shipped_viscous_damper_is_consistent_with_the_iwamoto_limit():
    """Independent check of the assumed parameters: Iwamoto's permissible power is the power that
    brings the damper surface to 100 C (ambient 51 C); the lumped model reaches 94 C there."""
    speeds = np.array([1200.0, 1800.0, 2200.0, 2550.0])
    t = MODEL.steady_temperature_C(permissible_power(FILM, speeds), speeds)
    np.testing.assert_allclose(t, 51.0 + 0.88 * (100.0 - 51.0), atol=1.0)
    assert (np.abs(t - 100.0) < 0.15 * 49.0).all()


def test_damper_temperature_of_the_rubber_rings_follows_its_calibration():
    """Each ring's rubber reaches its 120 C limit at 250 W and 2200 r/min (how the shipped
    cooling factor was set: the paper's thermal FE result), with no feedback on the rubber; the time
    constants come out at 5 and 15 minutes."""
    rubber = load_config('rubber')
    for elem in rubber.rubber_elements:
        m = ThermalModel(elem.thermal)
        body = m.steady_temperature_C(250.0, 2200.0)
        assert float(m.film_temperature_C(body, 250.0)) == pytest.approx(120.0, abs=0.2)
        assert 200.0 < float(m.time_constant_s(2200.0)) < 1200.0


def test_feedback_dwell_at_resonance_heats_the_film_and_lowers_the_power():
    """A dwell at the viscous damper's 3/I resonance (about 1300 r/min): the film heats, its
    damping falls, the damper power falls; the end state is the fixed point of the energy balance
    with the film law at that temperature (independent solves at fixed temperatures)."""
    p = np.repeat(SyntheticPressure(VISCOUS.engine).traces_bar(1300.0, 1.0, 360)[None], 6, axis=0)
    fb = FilmFeedback(VISCOUS, resolution_K=0.1)
    powers, temps = [], []
    for _ in range(400):                                  # 4000 s, 6 time constants
        res = fb.step(10.0, 1300.0, p)
        powers.append(res.damper_power_W[FILM.name][0])
        temps.append(fb.film_temperature_C)
    assert temps[-1] > temps[0] + 15.0
    assert np.all(np.diff(powers) <= 1e-9) and powers[-1] < 0.985 * powers[0]
    # fixed point: the power at the final film temperature, by a solver built for it
    t_end = temps[-1]
    p_end = Solver(VISCOUS.with_film_temperature(t_end)).solve(1300.0, p).damper_power_W[FILM.name][0]
    assert powers[-1] == pytest.approx(p_end, rel=2e-3)
    body = MODEL.steady_temperature_C(p_end, 1300.0)
    assert t_end == pytest.approx(float(MODEL.film_temperature_C(body, p_end)), abs=0.1)
    # the power really depends on the temperature this way: a colder and a hotter fixed film
    cold = Solver(VISCOUS.with_film_temperature(51.0)).solve(1300.0, p).damper_power_W[FILM.name][0]
    assert cold > p_end


def test_damper_temperature_state_and_limit_utilisation():
    state = DamperTemperature(VISCOUS)
    assert state.body_C == {FILM.name: 51.0}
    trace = SyntheticPressure(VISCOUS.engine).traces_bar(2200.0, 1.0, 360)
    res = Solver(VISCOUS).solve(2200.0, np.repeat(trace[None], 6, axis=0))
    film = state.update(1.0e6, res)[FILM.name]
    power = res.damper_power_W[FILM.name][0]
    assert film == pytest.approx(float(MODEL.steady_temperature_C(power, 2200.0)) + 0.016 * power, rel=1e-9)
    assert state.utilisation()[FILM.name] == pytest.approx((film - 51.0) / (115.0 - 51.0), rel=1e-12)


def test_config_thermal_block_errors_name_the_key(tmp_path):
    import yaml
    from tva_ros.core.config import ConfigError, parse_config, shipped_config_path
    data = yaml.safe_load(shipped_config_path('viscous').read_text())
    data['connections'][0]['thermal']['heat_capacity_J_per_KK'] = 1.0
    with pytest.raises(ConfigError, match=r'connections\[0\]\.thermal\.heat_capacity_J_per_KK: unknown key'):
        parse_config(data, 'x.yaml')
    data = yaml.safe_load(shipped_config_path('rubber').read_text())
    del data['connections'][0]['thermal']['ambient_temperature_C']
    with pytest.raises(ConfigError, match=r'connections\[0\]\.thermal\.ambient_temperature_C: missing'):
        parse_config(data, 'x.yaml')
    data = yaml.safe_load(shipped_config_path('viscous').read_text())
    data['connections'][0]['thermal']['max_temperature_C'] = 40.0
    with pytest.raises(ConfigError, match='must exceed the ambient'):
        parse_config(data, 'x.yaml')
    assert isinstance(load_config('viscous').viscous_elements[0].thermal, DamperThermal)
    del data['connections'][0]['thermal']
    assert parse_config(data, 'x.yaml').viscous_elements[0].thermal is None      # optional


def test_one_step_path_equals_the_batched_recursion_exactly():
    """``simulate`` of one step (the live solver's call) against the same step inside a batch and
    against ``step``: the same number to the last digit as the batched loop's one-step block."""
    from tva_ros.condition.thermal import ThermalModel
    from tva_ros.core.config import load_config
    element = load_config('rubber').rubber_elements[0]
    model = ThermalModel(element.thermal)
    rng = np.random.default_rng(7)
    dt = rng.uniform(0.02, 5.0, 50)
    power = rng.uniform(0.0, 400.0, 50)
    speed = rng.uniform(800.0, 2600.0, 50)
    body = model.params.start_temperature_C
    for k in range(50):
        one = model.simulate(dt[k:k + 1], power[k:k + 1], speed[k:k + 1], start_C=body)
        # the loop of the batched path, where a step is a block of its own: a second step so long
        # that its exponent exceeds a block
        looped = model.simulate([dt[k], 1e9], [power[k], 0.0], [speed[k], speed[k]], start_C=body)
        assert one.shape == (1,)
        assert one[0] == looped[0]
        assert one[0] == pytest.approx(float(model.step(body, dt[k], power[k], speed[k])), rel=1e-12)
        body = float(one[0])
