"""Excitation: crank-throw torque from cylinder pressure and oscillating inertia, per order.

Convention: a periodic quantity over the 720 deg cycle is f(phi) = f_0 + sum_n Re(F_n e^{i k_n phi}),
k_n = n / 2 (n = 1 .. 24), phi the crankshaft angle. Cylinder q fires at phi_q, so its
harmonics carry the factor e^{-i k_n phi_q}. Gas pressure is taken as gauge pressure against
the crankcase (absolute minus ``crankcase_pressure_bar``, 1 bar for the paper's engine).
"""
from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from tva_ros.core.config import Engine
from tva_ros.core.pressure import BAR, crank_grid_deg

N_ORDERS = 24
ORDERS = np.arange(1, N_ORDERS + 1) / 2.0          # 0.5, 1.0, ... 12.0
MIN_SAMPLES = 2 * N_ORDERS + 2                      # Nyquist for order 12 over 720 deg

#: The orders whose resonances the paper plots and discusses (figs 20-25): the default order
#: set of the plots, the order panel of the dashboard and the critical speeds of a sweep summary.
RESONANT_ORDERS = (3.0, 4.5, 6.0, 7.5, 9.0)

#: Cycles of a batch transformed at a time by ``ExcitationOperator.orders``: a 6 x 720 pressure
#: is 35 KB, its torque on the grid as much and its spectrum half; 64 cycles of them stay in a
#: 4 MB cache, where a whole batch of 256 does not (5000 cycles of a run-up: 30 -> 16 us per
#: cycle, the same numbers).
ORDERS_BLOCK = 64


def main_orders(cylinders: int, strokes: int = 4, max_order: float = float(ORDERS[-1])) -> tuple[float, ...]:
    """Main (major) orders up to ``max_order``: the multiples of cylinders / (strokes / 2).

    Their harmonics add in phase over all cylinders of an evenly firing engine; the others
    largely cancel (3, 6, 9, 12 for an in-line six four-stroke).
    """
    step = cylinders / (strokes / 2.0)
    n = int(np.floor(max_order / step + 1e-9))
    return tuple(float(step * i) for i in range(1, n + 1))


class Kinematics:
    """Crank mechanism factors on a pressure grid, cached per grid size."""

    def __init__(self, engine: Engine):
        self.engine = engine
        self._cache: dict[int, tuple[NDArray, NDArray]] = {}

    def factors(self, n_samples: int) -> tuple[NDArray, NDArray]:
        """(lever, inertia_shape): torque = F_gas * lever + omega^2 * inertia_shape."""
        if n_samples not in self._cache:
            e = self.engine
            r, lam = e.crank_radius_m, e.crank_radius_m / e.conrod_length_m
            a = np.radians(crank_grid_deg(n_samples))
            sin_b = lam * np.sin(a)
            cos_b = np.sqrt(1.0 - sin_b ** 2)
            lever = r * np.sin(a + np.arcsin(sin_b)) / cos_b
            acc = (np.cos(a) + lam * np.cos(2 * a) - lam ** 3 / 4 * np.cos(4 * a)
                   + 9 * lam ** 5 / 128 * np.cos(6 * a))
            inertia_shape = -e.oscillating_mass_kg * r * acc * lever
            self._cache[n_samples] = (lever, inertia_shape)
        return self._cache[n_samples]


def harmonics(torque: NDArray) -> tuple[NDArray, NDArray]:
    """Mean and complex amplitudes of orders 0.5 .. 12 of a torque over 720 deg (last axis)."""
    n = torque.shape[-1]
    spec = np.fft.rfft(torque, axis=-1)
    return spec[..., 0].real / n, spec[..., 1:N_ORDERS + 1] * (2.0 / n)


class ExcitationOperator:
    """Pressure traces to station torque phasors: the per-cycle hot path (tested equal to the
    textbook path: crank-throw torque on the grid -> ``harmonics`` -> phasing per cylinder).

    The gas torque is one product with the lever arm and one real FFT; the harmonics of the
    oscillating-inertia torque depend only on speed (omega^2 times a fixed shape) and are
    computed once per grid size.
    """

    def __init__(self, engine: Engine, cylinder_station: dict[int, int], n_stations: int):
        self.engine = engine
        self.kinematics = Kinematics(engine)
        self.n_stations = n_stations
        cyls = range(1, engine.cylinders + 1)
        self.stations = np.array([cylinder_station[q] for q in cyls])
        angles = engine.firing_angles_rad
        self.phase = np.exp(-1j * np.outer([angles[q] for q in cyls], ORDERS))       # (n_cyl, 24)
        self._cache: dict[int, tuple] = {}

    def _operators(self, n: int) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
        """Per grid size: gas lever (Nm/bar), FFT scale x firing phase, and the constant parts."""
        if n not in self._cache:
            lever, inertia_shape = self.kinematics.factors(n)
            e = self.engine
            gas_lever = (BAR * e.piston_area_m2) * lever                      # Nm per bar
            scale = (2.0 / n) * self.phase                                    # rfft bins -> phased orders
            mean_c, harm_c = harmonics(-e.crankcase_pressure_bar * gas_lever)  # gauge pressure offset
            mean_i, harm_i = harmonics(inertia_shape)                         # per (rad/s)^2
            self._cache[n] = (gas_lever, scale, np.array([mean_c, mean_i]),
                              harm_c * self.phase, harm_i * self.phase)
        return self._cache[n]

    def orders(self, pressure_bar: NDArray, omega_rad_s: NDArray) -> tuple[NDArray, NDArray]:
        """(mean torque (S, n_cyl), phased crank-throw harmonics (S, n_cyl, 24)).

        A pressure with one row (S, 1, N) is the same trace on every cylinder: its harmonics
        are computed once and phased per cylinder (the mean then has one column). A batch is
        transformed ``ORDERS_BLOCK`` cycles at a time: the same numbers (each trace's FFT is its
        own), and the temporaries (the torque on the grid, its spectrum) stay in the cache.
        """
        size = pressure_bar.shape[0]
        if pressure_bar.ndim == 3 and size > ORDERS_BLOCK:
            parts = [self._orders(pressure_bar[i:i + ORDERS_BLOCK], omega_rad_s[i:i + ORDERS_BLOCK])
                     for i in range(0, size, ORDERS_BLOCK)]
            return np.concatenate([m for m, _ in parts]), np.concatenate([h for _, h in parts])
        return self._orders(pressure_bar, omega_rad_s)

    def _orders(self, pressure_bar: NDArray, omega_rad_s: NDArray) -> tuple[NDArray, NDArray]:
        n = pressure_bar.shape[-1]
        gas_lever, scale, means, harm_c, harm_i = self._operators(n)
        w2 = (omega_rad_s ** 2)[:, None]
        spec = np.fft.rfft(pressure_bar * gas_lever, axis=-1)
        harm = spec[..., 1:N_ORDERS + 1] * scale + (harm_c + w2[..., None] * harm_i)
        mean = spec[..., 0].real / n + (means[0] + w2 * means[1])
        return mean, harm

    def orders_held(self, pressure_bar: NDArray, omega_rad_s: NDArray) -> tuple[NDArray, NDArray]:
        """As ``orders`` for pressures (P, n_cyl, N) each held at every speed omega (S,): one FFT each.

        The gas torque's harmonics do not depend on speed; only the oscillating-inertia part
        does (omega^2 times a fixed spectrum), so each trace is transformed once. Returns
        (P, S, n_cyl) means and (P, S, n_cyl, 24) harmonics.
        """
        n = pressure_bar.shape[-1]
        gas_lever, scale, means, harm_c, harm_i = self._operators(n)
        w2 = (omega_rad_s ** 2)[:, None]
        spec = np.fft.rfft(pressure_bar * gas_lever, axis=-1)[:, None]          # (P, 1, n_cyl, N/2+1)
        # the same operations, in the same order, as ``orders`` on the broadcast pressure
        harm = spec[..., 1:N_ORDERS + 1] * scale + (harm_c + w2[..., None] * harm_i)
        mean = spec[..., 0].real / n + (means[0] + w2 * means[1])
        return mean, harm

    def __call__(self, pressure_bar: NDArray, omega_rad_s: NDArray) -> tuple[NDArray, NDArray]:
        """(mean torque (S, n_cyl), station phasors (S, 24, n_stations)) for pressure (S, n_cyl, N)."""
        mean, harm = self.orders(pressure_bar, omega_rad_s)
        exc = np.zeros((pressure_bar.shape[0], N_ORDERS, self.n_stations), dtype=complex)
        exc[:, :, self.stations] = np.swapaxes(harm, 1, 2)
        return np.broadcast_to(mean, (pressure_bar.shape[0], len(self.stations))), exc
