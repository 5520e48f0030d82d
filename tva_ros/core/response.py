"""Steady-state frequency response: all orders (and speeds) in one batched complex solve.

For each order n at Omega_n = k_n omega: Z(Omega_n) theta_n = T_n (method doc, section 5),
the same as g_n = (i Omega_n I - A)^-1 b_n of the paper's state-space form with the transient
dropped. theta_n are complex amplitudes (rad) in the convention of ``excitation``.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tva_ros.core.excitation import ORDERS
from tva_ros.core.dampers import FilmLaw
from tva_ros.core.model import TorsionalModel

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

    def __init__(self, model: TorsionalModel, k_extra: NDArray | None = None, c_extra: NDArray | None = None):
        """``k_extra``, ``c_extra``: constant stiffness and damping added to the model's (the
        viscous solver's reference film)."""
        if model.viscous and k_extra is None:
            raise ValueError('ModalSolver needs frequency-independent coefficients (no viscous damper)')
        n = model.n_stations
        m_inv = 1.0 / model.inertia
        k_h = model.K_h if k_extra is None else model.K_h + k_extra
        c = model.C_abs if c_extra is None else model.C_abs + c_extra
        a = np.zeros((2 * n, 2 * n), dtype=complex)
        a[:n, n:] = np.eye(n)
        a[n:, :n] = -m_inv[:, None] * k_h
        a[n:, n:] = -m_inv[:, None] * c
        lam, v = np.linalg.eig(a)
        v_inv = np.linalg.inv(v)
        self.eigenvalues = lam
        self.P = (v_inv[:, n:] * m_inv[None, :]).T          # (n, 2n): T @ P -> modal loads
        self.Q = v[:n, :].T                                  # (2n, n): modal -> theta
        self._rows: dict[tuple, NDArray] = {}

    def solve(self, omega_rad_s: ArrayLike, excitation: NDArray) -> NDArray:
        """Same result as ``solve_orders`` for (..., 24, n) excitation."""
        return self._modal(omega_rad_s, excitation @ self.P)

    def solve_at(self, omega_rad_s: ArrayLike, loads: NDArray, stations: NDArray,
                 denominators: NDArray | None = None) -> NDArray:
        """As ``solve`` for torques (..., 24, k) applied only at ``stations`` (the crank throws).

        ``denominators``: ``denominators(grid)`` of a speed grid (G, 24, 2n) when the loads are
        P sets of that grid, (P * G, 24, k) with omega the grid tiled P times: computed once
        for every set (the barred-range prediction), the same values.
        """
        return self._modal(omega_rad_s, self.loads_at(loads, stations), denominators)

    def _modal(self, omega_rad_s: ArrayLike, modal_loads: NDArray, denominators: NDArray | None = None) -> NDArray:
        if denominators is None:
            return (modal_loads / self.denominators(omega_rad_s)) @ self.Q
        sets = modal_loads.reshape((-1,) + denominators.shape)          # (P, G, 24, 2n) view
        return ((sets / denominators) @ self.Q).reshape(modal_loads.shape[:-1] + (self.Q.shape[1],))

    def denominators(self, omega_rad_s: ArrayLike) -> NDArray:
        """i Omega_n - lambda_r for every order and mode: (..., 24, 2n)."""
        omega = np.asarray(omega_rad_s, dtype=float)
        return (1j * omega)[..., None, None] * self._orders_col - self.eigenvalues

    def loads_at(self, loads: NDArray, stations: NDArray) -> NDArray:
        """Modal loads of torques (..., 24, k) applied at ``stations``."""
        key = tuple(stations)
        rows = self._rows.get(key)
        if rows is None:
            rows = self._rows[key] = np.ascontiguousarray(self.P[stations])
        return loads @ rows

    _orders_col = ORDERS[:, None]


class ViscousSolver:
    """One viscous damper: a constant modal part plus an exact rank-one correction per order.

    The silicone film is a spring-damper s(Omega) = k(f) + i Omega c(f) between hub and ring,
    u = e_ring - e_hub. Split s = s0 + ds with s0 the film at a reference frequency (constant,
    so Z0 = Z(s0) is diagonalised once, as for the other dampers); then Sherman-Morrison gives
    Z^-1 T = x - w ds (u.x) / (1 + ds (u.w)) with x = Z0^-1 T and w = Z0^-1 u. Same result as
    the direct solve per order (tested), at the cost of the modal one.
    """

    REFERENCE_HZ = 100.0

    def __init__(self, model: TorsionalModel):
        if len(model.viscous) != 1:
            raise ValueError('ViscousSolver handles exactly one viscous element')
        self.model = model
        self.elem, hub, ring = model.viscous[0]
        self.law = FilmLaw.of(self.elem)
        # k and c at the order frequencies k_n f1 (f1 = omega / 2 pi): fixed factors k_n^exp
        self._k_orders = self.law.k1 * ORDERS ** self.law.k_exp
        self._c_orders = self.law.c1 * ORDERS ** self.law.c_exp
        n = model.n_stations
        self.u = np.zeros(n)
        self.u[ring], self.u[hub] = 1.0, -1.0
        k0, c0 = self.law(self.REFERENCE_HZ)
        uu = np.outer(self.u, self.u)
        self.k0, self.c0 = float(k0), float(c0)
        self.base = ModalSolver(model, k_extra=uu * self.k0, c_extra=uu * self.c0)
        self.ring, self.hub = ring, hub
        self._u_modal = self.u @ self.base.P                                    # (2n,)

    def film_at_orders(self, omega_rad_s: NDArray) -> tuple[NDArray, NDArray]:
        """Film stiffness and damping at every order's frequency for mean speeds omega (S,): (S, 24)."""
        f1 = np.asarray(omega_rad_s, dtype=float)[:, None] * (1.0 / (2.0 * np.pi))
        return self._k_orders * f1 ** self.law.k_exp, self._c_orders * f1 ** self.law.c_exp

    def _solve_modal(self, omega: NDArray, modal_loads: NDArray,
                     film: tuple[NDArray, NDArray] | None = None) -> NDArray:
        base = self.base
        denom = base.denominators(omega)                                        # (..., 24, 2n)
        x = (modal_loads / denom) @ base.Q                                      # Z0^-1 T
        w = (self._u_modal / denom) @ base.Q                                    # Z0^-1 u
        k, c = self.film_at_orders(omega) if film is None else film
        ds = (k - self.k0) + 1j * (omega[:, None] * ORDERS) * (c - self.c0)
        ux = x[..., self.ring] - x[..., self.hub]
        uw = w[..., self.ring] - w[..., self.hub]
        return x - w * (ds * ux / (1.0 + ds * uw))[..., None]

    def solve(self, omega_rad_s: ArrayLike, excitation: NDArray) -> NDArray:
        """Same result as ``solve_orders`` for (S, 24, n) excitation."""
        return self._solve_modal(np.atleast_1d(np.asarray(omega_rad_s, dtype=float)), excitation @ self.base.P)

    def solve_at(self, omega_rad_s: ArrayLike, loads: NDArray, stations: NDArray,
                 film: tuple[NDArray, NDArray] | None = None) -> NDArray:
        """As ``solve`` for torques (S, 24, k) at ``stations``; ``film`` from ``film_at_orders``."""
        return self._solve_modal(np.atleast_1d(np.asarray(omega_rad_s, dtype=float)),
                                 self.base.loads_at(loads, stations), film)


_PHI = np.linspace(0.0, 4.0 * np.pi, N_SYNTHESIS, endpoint=False)
_STEP = 4.0 * np.pi / N_SYNTHESIS


def _synthesis_matrix(phi: NDArray) -> NDArray:
    """Re(X e^{i k phi}) = Re X cos(k phi) - Im X sin(k phi): one real matrix product."""
    return np.concatenate([np.cos(np.outer(ORDERS, phi)), -np.sin(np.outer(ORDERS, phi))]).astype(np.float32)


# one sample before the first and after the last: every interior sample has both neighbours
_SYNTH_PADDED = _synthesis_matrix(np.concatenate([[-_STEP], _PHI, [4.0 * np.pi]]))


def _stack(phasors: NDArray) -> NDArray:
    return np.concatenate([phasors.real, phasors.imag], axis=-1).astype(np.float32)


#: Leading rows (cycles) of ``extremes`` synthesised at a time: the float32 synthesis of 32 cycles
#: of 15 rows (0.7 MB) stays in the cache (10 % faster than 256 at once, the same numbers).
EXTREMES_BLOCK = 32


def extremes(phasors: NDArray, block_rows: int | None = None) -> tuple[NDArray, NDArray]:
    """``_extremes`` of ``phasors`` (..., 24): ``EXTREMES_BLOCK`` leading rows at a time, or, with
    ``block_rows``, the synthesis product of all rows in blocks of that many rows."""
    if block_rows is not None:
        return _extremes(phasors, block_rows)
    if phasors.ndim >= 3 and phasors.shape[0] > EXTREMES_BLOCK:
        parts = [_extremes(phasors[i:i + EXTREMES_BLOCK]) for i in range(0, phasors.shape[0], EXTREMES_BLOCK)]
        return np.concatenate([h for h, _ in parts]), np.concatenate([lo for _, lo in parts])
    return _extremes(phasors)


def _extremes(phasors: NDArray, block_rows: int | None = None) -> tuple[NDArray, NDArray]:
    """Refined (max y, max -y) over the cycle of the synthesis of ``phasors`` (..., 24), all rows at once.

    ``phasors`` has the order axis last; the synthesis is one single-precision matrix product
    (relative error ~1e-7, far below the 0.1 % of the peak sampling), which halves the cost of
    the largest product per cycle.

    The maximum of 360 samples (15 per period of order 12) is refined by a parabola through the
    extreme sample and its neighbours: within 0.1 % of a dense evaluation (0.07 % seen on the
    paper's engine), where the plain sample maximum can be 0.4 % low. With a constant offset c
    per row (a section's mean torque): max |y + c| = max(max y + c, max(-y) - c).

    ``block_rows``: the synthesis product in blocks of that many rows (``core.sweep``: products
    small enough for BLAS to keep them in the calling thread), the same values.
    """
    if block_rows is None:
        padded = _stack(phasors) @ _SYNTH_PADDED                 # (..., N + 2)
    else:
        stacked = _stack(phasors).reshape(-1, 2 * ORDERS.size)
        padded = np.empty((stacked.shape[0], _SYNTH_PADDED.shape[1]), dtype=np.float32)
        for a in range(0, stacked.shape[0], block_rows):
            np.matmul(stacked[a:a + block_rows], _SYNTH_PADDED, out=padded[a:a + block_rows])
        padded = padded.reshape(phasors.shape[:-1] + (padded.shape[1],))
    rows = padded.shape[:-1]
    flat = padded.reshape(-1)
    width = N_SYNTHESIS + 2
    inner = padded[..., 1:-1]
    base = np.arange(0, flat.size, width)
    centre = np.concatenate([base + 1 + inner.argmax(axis=-1).reshape(-1),
                             base + 1 + inner.argmin(axis=-1).reshape(-1)])
    sign = np.repeat(np.array([1.0, -1.0], dtype=np.float32), base.size)
    y0, ym, yp = sign * flat[centre], sign * flat[centre - 1], sign * flat[centre + 1]
    curv = ym - 2.0 * y0 + yp
    slope = ym - yp
    shift = np.divide(0.5 * slope, curv, out=np.zeros_like(curv), where=curv < 0)   # vertex offset
    vertex = (y0 - 0.25 * slope * shift).astype(np.float64)
    return vertex[:base.size].reshape(rows), vertex[base.size:].reshape(rows)
