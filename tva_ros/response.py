"""Steady-state frequency response: all orders (and speeds) in one batched complex solve.

For each order n at Omega_n = k_n omega: Z(Omega_n) theta_n = T_n (method doc, section 5),
the same as g_n = (i Omega_n I - A)^-1 b_n of the paper's state-space form with the transient
dropped. theta_n are complex amplitudes (rad) in the convention of ``excitation``.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .excitation import ORDERS
from .model import TorsionalModel

N_SYNTHESIS = 720                      # points over the 720 deg cycle for synthesised maxima


def solve_orders(model: TorsionalModel, omega_rad_s: ArrayLike, excitation: NDArray) -> NDArray:
    """Complex station amplitudes (..., 24, n_stations) for mean speeds omega (...)."""
    omega = np.asarray(omega_rad_s, dtype=float)
    z = model.dynamic_stiffness(omega[..., None] * ORDERS)
    return np.linalg.solve(z, excitation[..., None])[..., 0]


_PHI = np.linspace(0.0, 4.0 * np.pi, N_SYNTHESIS, endpoint=False)
# Re(X e^{i k phi}) = Re X cos(k phi) - Im X sin(k phi): one real matrix product
_SYNTH_REAL = np.concatenate([np.cos(np.outer(ORDERS, _PHI)), -np.sin(np.outer(ORDERS, _PHI))])


def synthesise(phasors: NDArray) -> NDArray:
    """Time history over one cycle of sum_n Re(X_n e^{i k_n phi}): (..., 24) -> (..., N_SYNTHESIS).

    ``phasors`` has the order axis last.
    """
    stacked = np.concatenate([phasors.real, phasors.imag], axis=-1)
    return stacked @ _SYNTH_REAL


def synthesis_angles_deg() -> NDArray:
    return np.degrees(_PHI)
