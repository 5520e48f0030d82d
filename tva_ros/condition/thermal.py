"""Damper temperature: a lumped first-order thermal model, and the viscous film's feedback.

Model (one body per damper element, parameters in the element's ``thermal`` block):

    C dT/dt = P(t) - G(n) (T - T_amb),   G(n) = f_fin h(n) A,   h = 7.56 (pi D n / 60)^0.8

- C the heat capacity (J/K), A the cooled area, D the diameter (the peripheral speed pi D n / 60
  in m/s, n in r/min), f_fin the cooling factor of the fins, T_amb the ambient temperature; h is
  the mean convection coefficient at the damper faces of the method doc (section 6, from the
  paper's thermal analysis of the rubber damper), used here for both dampers.
- P the power dissipated in the element (the solver's cycle-mean damper power).
- The film (or the rubber) runs ``internal_resistance_K_per_W`` x P above the body: a quasi-
  static conduction drop (the film's own heat capacity is negligible).
- Step: for P and n held over a step of dt (zero-order hold), the exact solution
  T1 = T0 + (P - G (T0 - T_amb)) dt / C x (1 - exp(-x)) / x, x = G dt / C: stable for any step,
  exact for piecewise-constant inputs, also at standstill (G = 0: the body only heats).
- Steady state T_amb + P / G (the energy balance), time constant C / G.

Assumptions (stated with the values in the YAML): forced convection only (no natural convection
or radiation, so a damper at standstill does not cool); one temperature for the whole body;
ambient air at the configured temperature at every speed. The shipped viscous damper's values
are consistent with the paper's Iwamoto limit: at the permissible power its surface would reach
94 C against the 100 C that limit is built on.

Feedback (``FilmFeedback``): the silicone film's stiffness and damping follow its temperature
(the film law, ``EngineConfig.with_film_temperature``). Each step solves the cycle with the film
at its current temperature, then advances the temperature with that cycle's damper power. The
solver is rebuilt per temperature quantised to ``resolution_K`` (cached). On the shipped viscous
damper the sign of the feedback depends on the speed: around the 3/I resonance (about 1300
r/min) the heated film dissipates less (the damping falls), above about 1600 r/min more.
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tva_ros.core.config import (
    DamperThermal,
    EngineConfig,
    RubberElement,
    ViscousElement,
)
from tva_ros.core.errors import TvaError
from tva_ros.core.pipeline import Results, Solver

H_COEFFICIENT = 7.56      # W/m^2K per (m/s)^0.8, method doc section 6
H_EXPONENT = 0.8
_BLOCK = 600.0            # largest exponent inside one block of the batched recursion


class ThermalInputError(TvaError, ValueError):
    """A thermal step, element or temperature that the model cannot use."""


def convection_coefficient_W_per_m2K(diameter_m: float, speed_rpm: ArrayLike) -> NDArray:
    """h = 7.56 (pi D n / 60)^0.8 W/m^2K at the damper faces (n in r/min)."""
    n = np.asarray(speed_rpm, dtype=float)
    return H_COEFFICIENT * (math.pi * diameter_m * np.abs(n) / 60.0) ** H_EXPONENT


def _phi(x: NDArray) -> NDArray:
    """(1 - exp(-x)) / x, 1 at x = 0, without cancellation."""
    safe = np.where(x > 1e-12, x, 1.0)
    return np.where(x > 1e-12, -np.expm1(-safe) / safe, 1.0 - 0.5 * x)


@dataclass(frozen=True)
class ThermalModel:
    """The lumped model of one element: pure functions of its parameters."""
    params: DamperThermal

    def conductance_W_per_K(self, speed_rpm: ArrayLike) -> NDArray:
        p = self.params
        return p.cooling_factor * p.cooling_area_m2 * convection_coefficient_W_per_m2K(p.diameter_m, speed_rpm)

    def time_constant_s(self, speed_rpm: ArrayLike) -> NDArray:
        with np.errstate(divide='ignore'):
            return self.params.heat_capacity_J_per_K / self.conductance_W_per_K(speed_rpm)

    def steady_temperature_C(self, power_W: ArrayLike, speed_rpm: ArrayLike) -> NDArray:
        """Body temperature where the convection carries the power away."""
        with np.errstate(divide='ignore'):
            rise = np.asarray(power_W, dtype=float) / self.conductance_W_per_K(speed_rpm)
        return self.params.ambient_temperature_C + rise

    def film_temperature_C(self, body_C: ArrayLike, power_W: ArrayLike) -> NDArray:
        """Film (or rubber) temperature: the body plus the internal conduction drop."""
        drop = self.params.internal_resistance_K_per_W * np.asarray(power_W, dtype=float)
        return np.asarray(body_C, dtype=float) + drop

    def step(self, body_C: ArrayLike, dt_s: ArrayLike, power_W: ArrayLike, speed_rpm: ArrayLike) -> NDArray:
        """Body temperature after dt with P and n held (exact, any dt >= 0; arrays broadcast)."""
        dt = np.asarray(dt_s, dtype=float)
        if np.any(dt < 0) or not np.all(np.isfinite(dt)):
            raise ThermalInputError(f'time step must be finite and not negative, got {dt_s}')
        c = self.params.heat_capacity_J_per_K
        g = self.conductance_W_per_K(speed_rpm)
        t0 = np.asarray(body_C, dtype=float)
        u0 = t0 - self.params.ambient_temperature_C
        return t0 + (np.asarray(power_W, dtype=float) - g * u0) * dt / c * _phi(g * dt / c)

    def simulate(self, dt_s: ArrayLike, power_W: ArrayLike, speed_rpm: ArrayLike,
                 start_C: float | None = None) -> NDArray:
        """Body temperature after each of S steps (S,), the same as S calls of ``step``, batched.

        u_k = a_k u_k-1 + b_k (u = T - T_amb) is solved in closed form,
        u_k = e^-X_k (u_0 + sum_j<=k b_j e^X_j), X the cumulative G dt / C, in blocks that keep
        the exponentials finite.
        """
        if all(np.shape(v) == (1,) for v in (dt_s, power_W, speed_rpm)):
            dt, p, n = (np.asarray(v, dtype=float) for v in (dt_s, power_W, speed_rpm))   # one step (live)
        else:
            dt, p, n = (np.atleast_1d(v).astype(float) for v in np.broadcast_arrays(dt_s, power_W, speed_rpm))
        if dt.ndim != 1:
            raise ThermalInputError(f'simulate takes 1-D step arrays, got shape {dt.shape}')
        if np.any(dt < 0) or not np.all(np.isfinite(dt)):
            raise ThermalInputError('time steps must be finite and not negative')
        c, amb = self.params.heat_capacity_J_per_K, self.params.ambient_temperature_C
        x = self.conductance_W_per_K(n) * dt / c
        b = p * dt / c * _phi(x)
        u = (self.params.start_temperature_C if start_C is None else float(start_C)) - amb
        if dt.size == 1:                  # one step: the first block of the loop below, always one step
            return np.array([u * math.exp(-x[0]) + b[0] + amb])
        cum = np.cumsum(x)
        out = np.empty_like(dt)
        i, base = 0, 0.0
        while i < dt.size:
            j = max(int(np.searchsorted(cum, base + _BLOCK, side='right')), i + 1)
            if j == i + 1:
                out[i] = u * math.exp(-x[i]) + b[i]
            else:
                e = np.exp(cum[i:j] - base)
                out[i:j] = (u + np.cumsum(b[i:j] * e)) / e
            u, base, i = out[j - 1], cum[j - 1], j
        return out + amb


class DamperTemperature:
    """Streaming temperatures of every damper element with a ``thermal`` block."""

    def __init__(self, config: EngineConfig):
        self.models = {e.name: ThermalModel(e.thermal) for e in config.dampers if e.thermal is not None}
        self.body_C = {name: m.params.start_temperature_C for name, m in self.models.items()}
        self.power_W = {name: 0.0 for name in self.models}

    def film_C(self, name: str) -> float:
        return float(self.models[name].film_temperature_C(self.body_C[name], self.power_W[name]))

    def update(self, dt_s: float, results: Results) -> dict[str, float]:
        """Advance by dt with the damper powers of one solved cycle; film temperatures (C)."""
        speed = float(results.speed_rpm[-1])
        for name, model in self.models.items():
            p = float(results.damper_power_W[name][-1])
            self.body_C[name] = float(model.step(self.body_C[name], dt_s, p, speed))
            self.power_W[name] = p
        return {name: self.film_C(name) for name in self.models}

    def utilisation(self) -> dict[str, float]:
        """Film temperature rise over ambient as a fraction of the permitted rise (1 = at the limit)."""
        out = {}
        for name, m in self.models.items():
            p = m.params
            out[name] = (self.film_C(name) - p.ambient_temperature_C) / (p.max_temperature_C - p.ambient_temperature_C)
        return out


class FilmFeedback:
    """Solve cycles with the viscous film at its own, evolving temperature.

    ``step(dt, speed, pressure)`` solves the cycle with the film at its current temperature and
    then advances the damper temperature over dt with that cycle's damper power.
    """

    def __init__(self, config: EngineConfig, resolution_K: float = 0.5, cache_size: int = 32):
        films = [e for e in config.viscous_elements if e.thermal is not None]
        if len(films) != 1:
            raise ThermalInputError(f'film feedback needs one viscous damper with a thermal block, '
                                    f'the configuration has {len(films)}')
        if not resolution_K > 0:
            raise ThermalInputError(f'resolution_K must be positive, got {resolution_K}')
        self.config = config
        self.element: ViscousElement = films[0]
        self.temperatures = DamperTemperature(config)
        self.resolution_K = resolution_K
        self._cache: OrderedDict[float, Solver] = OrderedDict()
        self._cache_size = cache_size

    @property
    def film_temperature_C(self) -> float:
        return self.temperatures.film_C(self.element.name)

    def solver(self, film_C: float | None = None) -> Solver:
        """The solver with the film at ``film_C`` (default: its current temperature), quantised."""
        t = self.film_temperature_C if film_C is None else film_C
        key = round(t / self.resolution_K) * self.resolution_K
        s = self._cache.get(key)
        if s is None:
            s = self._cache[key] = Solver(self.config.with_film_temperature(key))
            if len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        return s

    def step(self, dt_s: float, speed_rpm: float, pressure_bar: ArrayLike) -> Results:
        res = self.solver().solve(speed_rpm, pressure_bar)
        self.temperatures.update(dt_s, res)
        return res


def thermal_elements(config: EngineConfig) -> tuple[RubberElement | ViscousElement, ...]:
    """The damper elements that carry a thermal block."""
    return tuple(e for e in config.dampers if e.thermal is not None)
