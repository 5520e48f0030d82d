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

N_SYNTHESIS = 360     # points over the 720 deg cycle; with parabolic refinement peaks are within 0.1 %


def solve_orders(model: TorsionalModel, omega_rad_s: ArrayLike, excitation: NDArray) -> NDArray:
    """Complex station amplitudes (..., 24, n_stations) for mean speeds omega (...).

    Direct solve of Z(Omega_n) theta_n = T_n for every order: works for every model, including
    the viscous damper whose stiffness and damping depend on frequency.
    """
    omega = np.asarray(omega_rad_s, dtype=float)
    z = model.dynamic_stiffness(omega[..., None] * ORDERS)
    return np.linalg.solve(z, excitation[..., None])[..., 0]


class ModalSolver:
    """The paper's state-space form, diagonalised once: g_n = V (i Omega_n - Lambda)^-1 V^-1 b_n.

    x = [theta; theta'], A = [[0, I], [-M^-1 K_h, -M^-1 C]] is constant when no element depends
    on frequency (no viscous damper; hysteretic damping is the constant complex K_h). Then
    theta_n = Q ((P T_n) / (i Omega_n - lambda)) with P = V^-1[:, n:] M^-1 and Q = V[:n, :]:
    two small matrix products per batch instead of one LU per order and speed.
    """

    def __init__(self, model: TorsionalModel):
        if model.viscous:
            raise ValueError('ModalSolver needs frequency-independent coefficients (no viscous damper)')
        n = model.n_stations
        m_inv = 1.0 / model.inertia
        a = np.zeros((2 * n, 2 * n), dtype=complex)
        a[:n, n:] = np.eye(n)
        a[n:, :n] = -m_inv[:, None] * model.K_h
        a[n:, n:] = -m_inv[:, None] * model.C_abs
        lam, v = np.linalg.eig(a)
        v_inv = np.linalg.inv(v)
        self.eigenvalues = lam
        self.P = (v_inv[:, n:] * m_inv[None, :]).T          # (n, 2n): T @ P -> modal loads
        self.Q = v[:n, :].T                                  # (2n, n): modal -> theta

    def solve(self, omega_rad_s: ArrayLike, excitation: NDArray) -> NDArray:
        """Same result as ``solve_orders`` for (..., 24, n) excitation."""
        omega = np.asarray(omega_rad_s, dtype=float)
        denom = 1j * (omega[..., None] * ORDERS)[..., None] - self.eigenvalues     # (..., 24, 2n)
        return ((excitation @ self.P) / denom) @ self.Q


_PHI = np.linspace(0.0, 4.0 * np.pi, N_SYNTHESIS, endpoint=False)
# Re(X e^{i k phi}) = Re X cos(k phi) - Im X sin(k phi): one real matrix product
_SYNTH_REAL = np.concatenate([np.cos(np.outer(ORDERS, _PHI)), -np.sin(np.outer(ORDERS, _PHI))])


def synthesise(phasors: NDArray) -> NDArray:
    """Time history over one cycle of sum_n Re(X_n e^{i k_n phi}): (..., 24) -> (..., N_SYNTHESIS).

    ``phasors`` has the order axis last.
    """
    stacked = np.concatenate([phasors.real, phasors.imag], axis=-1)
    return stacked @ _SYNTH_REAL


def peak_abs(history: NDArray, offset: NDArray | float = 0.0) -> NDArray:
    """max |y + offset| over the periodic last axis, refined by a parabola through the extremes.

    With 360 points (15 per period of order 12) the refined maximum is within 0.1 % of a
    dense evaluation (0.07 % seen on the paper's engine); the plain sample maximum can be 0.4 % low. ``offset`` is a constant per
    row (the mean torque of a section): max |y + c| = max(max y + c, max(-y) - c).
    """
    hi, lo = extremes(history)
    return np.maximum(hi + offset, lo - offset)


def extremes(history: NDArray) -> tuple[NDArray, NDArray]:
    """Refined (max y, max -y) over the last axis, in one pass for all rows."""
    both = _refined_max(np.stack([history, -history]))
    return both[0], both[1]


def _refined_max(y: NDArray) -> NDArray:
    flat = y.reshape(-1, y.shape[-1])
    n = flat.shape[1]
    rows = np.arange(flat.shape[0])
    i = flat.argmax(axis=1)
    y0, ym, yp = flat[rows, i], flat[rows, i - 1], flat[rows, (i + 1) % n]   # i - 1 = -1 wraps
    curv = ym - 2.0 * y0 + yp
    with np.errstate(divide='ignore', invalid='ignore'):
        shift = np.where(curv < 0, 0.5 * (ym - yp) / curv, 0.0)
    return (y0 - 0.25 * (ym - yp) * shift).reshape(y.shape[:-1])


def synthesis_angles_deg() -> NDArray:
    return np.degrees(_PHI)
