"""The checks of held pressures on a fixed speed grid, from a precomputed response (``CheckSweep``).

The barred-range prediction holds the current pressure at every speed of a grid, and the
envelope's advice scales it: many evaluations of one model on one grid. At a fixed speed the
steady-state response is linear in the excitation, and so are the phasors of what the checks
read (section torques, damper relative angles, the elastic angle at the measurement station):

    D[s, n, c] = sum_q G[s, n, q, c] A[q, n] + I[s, n, c]

with A the crank-throw harmonics of each cylinder's gauge gas torque (they do not depend on
speed), I the oscillating-inertia part (omega^2 times a fixed spectrum: no pressure in it) and
G the response of the checked quantities to a unit torque at each throw. G is computed once per
model and grid (one solve per cylinder of the grid, by the solver's own method, so the viscous
film's frequency law and the rubber's hysteresis are in it); a held pressure then costs one FFT,
one small product per order and the cycle synthesis. A scaled pressure p0 + a (p - p0) has
a A + I: the envelope's loads cost no solve at all.

The cycle synthesis (``response.extremes``) is the dearest step left. With a ``level``, only
the rows whose triangle bound sum_n |X_n| + |mean| (with a margin for the synthesis' own
error) reaches their check's threshold of that level are synthesised; the others keep the bound, which is below the threshold, so every level
at or above ``level`` is the exact one and so is every value that reaches it.
"""
from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tva_ros.core import dampers
from tva_ros.core.excitation import MIN_SAMPLES, N_ORDERS, ORDERS
from tva_ros.core.limits import Check, Level
from tva_ros.core.response import ViscousSolver, extremes, solve_orders
from tva_ros.core.units import rpm_to_rad_s

if TYPE_CHECKING:
    from tva_ros.core.pipeline import Solver

# Products small enough that OpenBLAS computes them in the calling thread. Larger ones go to its
# threads: on a loaded 2-core machine the call then waits for a second core (20 to 50 times
# slower) and the threads spin on after it, burning the other core (measured: the helper of
# tva analyze used twice the CPU). Its thresholds: 4096 elements for a complex matrix-vector
# product, 65536 x 4 multiply-adds for a matrix product.
BLAS_BLOCK = 3072       # matrix elements per product of the gas part
SYNTHESIS_ROWS = 15     # rows per cycle synthesis: 15 x 48 x 364 multiply-adds
# The synthesised peak (360 samples, parabolic refinement, single precision) is within 0.1 % of
# the true maximum, which sum_n |X_n| bounds: the bound with a margin ten times that bounds it too.
BOUND_MARGIN = 1.01
CACHE_SIZE = 8          # sweeps kept (about 2 MB each for a 6-cylinder engine on 196 speeds)
_cache: OrderedDict[tuple, 'CheckSweep'] = OrderedDict()
FILM_CACHE_SIZE = 2     # film-free parts kept (one configuration, one grid: the monitor's)
_film_parts: OrderedDict[tuple, '_FilmParts'] = OrderedDict()
_lock = threading.Lock()


class CheckSweep:
    """A solver's checked quantities on a speed grid, linear in the gas torque (see the module).

    ``CheckSweep.of(solver, speeds)`` returns a cached one. ``checks(pressures)`` gives what
    ``Solver.check_sweep`` gives; ``scaled_checks`` the checks of a scaled pressure at pairs of
    (grid speed, scale), for the envelope's search.
    """

    def __init__(self, solver: Solver, speeds_rpm: ArrayLike):
        speeds = np.atleast_1d(np.asarray(speeds_rpm, dtype=float))
        if speeds.ndim != 1 or speeds.size == 0:
            from tva_ros.core.pipeline import InputError
            raise InputError(f'a check sweep needs a 1-d array of speeds, got shape {speeds.shape}')
        cfg = solver.config
        n_cyl = cfg.engine.cylinders
        p0 = np.full((2, n_cyl, MIN_SAMPLES), cfg.engine.crankcase_pressure_bar)
        solver.validate(np.array([speeds.min(), speeds.max()]), p0)     # names a bad speed
        self.solver = solver
        self.speeds = speeds.copy()
        self.speeds.flags.writeable = False
        self.omega = rpm_to_rad_s(self.speeds)
        self.n_sec, self.n_rub, self.n_film = len(solver._sections), len(solver._rubber), len(solver._films)
        n_synth = self.n_sec + self.n_rub
        # the columns of Solver._derive that the checks read: sections, rubber, films, elastic angle
        cols = list(range(n_synth)) + [solver._n_synth + i for i in range(self.n_film)] + [-1]
        s, c = speeds.size, len(cols)
        self.n_cols = c
        if isinstance(solver.modal, ViscousSolver):         # the film's part apart: shared over temperatures
            self._film_parts = _FilmParts.of(solver, self.speeds, cols)
            g = self._film_parts.unit_response(solver.modal, self.omega)
        else:
            unit = np.broadcast_to(np.eye(n_cyl, dtype=complex)[:, None, None, :], (n_cyl, s, N_ORDERS, n_cyl))
            theta = _response(solver, np.tile(self.omega, n_cyl), unit.reshape(n_cyl * s, N_ORDERS, n_cyl))
            g = (theta @ solver._derive[:, cols]).reshape(n_cyl, s, N_ORDERS, c)
        self._g_orders = np.ascontiguousarray(g.transpose(2, 0, 1, 3).reshape(N_ORDERS, n_cyl, s * c))
        # the film damping at the order frequencies, as Solver._loads passes it to damper_power
        if isinstance(solver.modal, ViscousSolver):
            self._film_c = [solver.modal.film_at_orders(self.omega)[1]]
        else:
            w = self.omega[:, None] * ORDERS
            self._film_c = [dampers.FilmLaw.of(e)(w / (2 * np.pi))[1] for e in solver._films]
        self._perm = [dampers.permissible_power(e, self.speeds) for e in solver._films]
        self._inertia: dict[int, tuple[NDArray, NDArray]] = {}
        lim, band = cfg.limits, {}
        band['front_end'], band['rear_end'] = lim.front_end_torque_Nm, lim.rear_end_torque_Nm
        self._section_bands = [band.get(name) for name, *_ in solver._sections]
        deform = dict(solver._rubber_deform)
        self._rubber_units = [(solver._rubber_stress[i] / 1e6, deform.get(i)) for i in range(self.n_rub)]

    @classmethod
    def of(cls, solver: Solver, speeds_rpm: ArrayLike) -> 'CheckSweep':
        """The sweep of ``solver`` on these speeds, from a small cache (the monitor predicts on
        one grid per prediction model)."""
        speeds = np.atleast_1d(np.asarray(speeds_rpm, dtype=float))
        key = (id(solver), speeds.tobytes())
        with _lock:
            sweep = _cache.get(key)
            if sweep is not None and sweep.solver is solver:
                _cache.move_to_end(key)
                return sweep
        sweep = cls(solver, speeds)
        with _lock:
            _cache[key] = sweep
            while len(_cache) > CACHE_SIZE:
                _cache.popitem(last=False)
        return sweep

    def index(self, speeds_rpm: ArrayLike) -> NDArray | None:
        """Indices of these speeds in the grid, or None if one of them is not a grid speed."""
        speeds = np.atleast_1d(np.asarray(speeds_rpm, dtype=float))
        i = np.clip(np.searchsorted(self.speeds, speeds), 0, self.speeds.size - 1)
        return i if np.array_equal(self.speeds[i], speeds) else None

    # ------------------------------------------------------------------ the linear parts
    def unit_response(self) -> NDArray:
        """G: the checked quantities' phasors per unit torque at each cylinder's throw, (n_cyl,
        S, 24, C); the columns: sections, rubber rings, viscous films (relative angles), the
        elastic angle at the measurement station."""
        n_cyl = self._g_orders.shape[1]
        return self._g_orders.reshape(N_ORDERS, n_cyl, self.speeds.size, self.n_cols).transpose(1, 2, 0, 3)

    def _inertia_part(self, n_samples: int) -> tuple[NDArray, NDArray]:
        """(phasors (S, C, 24), cylinder mean torque (S,)) of the oscillating inertia on the grid."""
        part = self._inertia.get(n_samples)
        if part is None:
            _, _, means, _, harm_i = self.solver.excitation._operators(n_samples)
            w2 = self.omega ** 2
            d = np.einsum('qsnc,qn->scn', self.unit_response(), harm_i) * w2[:, None, None]
            part = self._inertia[n_samples] = (np.ascontiguousarray(d), w2 * means[1])
        return part

    def _gas(self, pressures_bar: NDArray) -> tuple[NDArray, NDArray]:
        """(phasors (P, 24, S, C), cylinder mean torques (P, n_cyl)) of the gauge gas torque of
        pressures (P, n_cyl, N) at every grid speed; the crankcase pressure is the zero."""
        n = pressures_bar.shape[-1]
        gas_lever, scale, means, harm_c, _ = self.solver.excitation._operators(n)
        spec = np.fft.rfft(pressures_bar * gas_lever, axis=-1)                    # (P, q, N/2+1)
        harm = spec[..., 1:N_ORDERS + 1] * scale + harm_c                         # (P, q, 24)
        mean = spec[..., 0].real / n + means[0]                                   # (P, q)
        # one product per pressure: its phasors do not depend on the batch it came in (the
        # rounding of one product of the batch would); in blocks of columns (BLAS_BLOCK)
        p, x = pressures_bar.shape[0], self.speeds.size * self.n_cols
        d = np.empty((p, N_ORDERS, 1, x), dtype=complex)
        step = max(1, BLAS_BLOCK // harm.shape[1])
        for k in range(p):
            h = harm[k].T[:, None, :]                                             # (24, 1, q)
            for a in range(0, x, step):
                np.matmul(h, self._g_orders[..., a:a + step], out=d[k][..., a:a + step])
        return d.reshape(p, N_ORDERS, self.speeds.size, self.n_cols), mean

    # ------------------------------------------------------------------ checks
    def checks(self, pressures_bar: ArrayLike, level: Level | None = None) -> list[Check]:
        """The checks of each pressure (P, n_cyl, N) held at every grid speed: arrays (P, S).

        Values equal to ``Solver.solve`` of the broadcast pressure (to rounding: tested);
        with ``level``, a value below its threshold of that level may be an upper bound (its
        level is then below ``level`` too): what the barred-range prediction needs.
        """
        p = np.asarray(pressures_bar, dtype=float)
        if p.ndim != 3 or p.shape[0] == 0:
            from tva_ros.core.pipeline import InputError
            raise InputError(f'pressures must be (pressures, cylinders, samples), got shape {p.shape}')
        self.solver.validate(np.repeat(self.speeds[:1], p.shape[0]), p)
        gas, gas_mean = self._gas(p)
        inertia, inertia_mean = self._inertia_part(p.shape[-1])
        n_p, s = p.shape[0], self.speeds.size
        derived = np.empty((n_p, s, self.n_cols, N_ORDERS), dtype=complex)
        np.add(gas.transpose(0, 2, 3, 1), inertia, out=derived)                  # (P, S, C, 24)
        cyl_mean = (gas_mean[:, None, :] + inertia_mean[None, :, None]).reshape(n_p * s, -1)
        out = self._evaluate(np.tile(np.arange(s), n_p), derived.reshape(n_p * s, self.n_cols, N_ORDERS),
                             cyl_mean, level)
        shape = (n_p, s)
        return [Check(c.name, c.unit, c.value.reshape(shape), np.broadcast_to(c.warn, (n_p * s,)).reshape(shape),
                      np.broadcast_to(c.error, (n_p * s,)).reshape(shape)) for c in out]

    def held(self, pressure_bar: ArrayLike) -> 'HeldGas':
        """The gauge gas part of one pressure (n_cyl, N) (validated by the caller), for
        ``scaled_checks``."""
        p = np.asarray(pressure_bar, dtype=float)
        d, mean = self._gas(p[None])
        return HeldGas(np.ascontiguousarray(d[0].transpose(1, 2, 0)), mean[0], p.shape[-1])

    def scaled_checks(self, held: 'HeldGas', speed_index: ArrayLike, scale: ArrayLike,
                      level: Level | None = None) -> list[Check]:
        """The checks of the pressure p0 + scale (p - p0) (``held`` = ``held(p)``) at pairs of
        grid speed index and scale, (K,) each: arrays (K,). ``level`` as for ``checks``."""
        idx = np.asarray(speed_index, dtype=int)
        a = np.asarray(scale, dtype=float)
        inertia, inertia_mean = self._inertia_part(held.n_samples)
        derived = a[:, None, None] * held.phasors[idx] + inertia[idx]
        cyl_mean = a[:, None] * held.mean + inertia_mean[idx, None]
        return self._evaluate(idx, derived, cyl_mean, level)

    def _evaluate(self, idx: NDArray, derived: NDArray, cyl_mean: NDArray, level: Level | None) -> list[Check]:
        """The checks of K evaluations: grid speed indices (K,), phasors (K, C, 24), cylinder
        mean torques (K, n_cyl); the same quantities as ``Solver._loads`` (tested)."""
        from tva_ros.core.pipeline import Results, SectionLoad
        sv = self.solver
        n_sec, n_rub = self.n_sec, self.n_rub
        n_synth = n_sec + n_rub
        k = idx.shape[0]
        speed, omega = self.speeds[idx], self.omega[idx]
        sec_mean = cyl_mean @ sv._cyl_to_section + sv._section_const                 # (K, n_sec)
        rows = derived[:, :n_synth]                                                  # (K, R, 24)
        hi, lo = self._peaks(rows, sec_mean, level)
        peaks = np.maximum(hi, lo)
        sec_peak = np.maximum(hi[:, :n_sec] + sec_mean, lo[:, :n_sec] - sec_mean)
        sections = {name: SectionLoad(derived[:, i], sec_mean[:, i], sec_peak[:, i], peaks[:, i])
                    for i, (name, *_) in enumerate(sv._sections)}
        power, perm, shear, deform = {}, {}, {}, {}
        if n_rub:
            rel = derived[:, n_sec:n_synth]                                          # (K, n_rub, 24)
            p_rub = ((rel.real ** 2 + rel.imag ** 2) @ ORDERS) * (omega[:, None] * sv._rubber_power)
            stress = peaks[:, n_sec:n_synth] * sv._rubber_stress
            for i, elem in enumerate(sv._rubber):
                power[elem.name] = p_rub[:, i]
                perm[elem.name] = sv._const(elem.permissible_power_W, k)
                shear[elem.name] = stress[:, i]
            for i, factor in sv._rubber_deform:
                deform[sv._rubber[i].name] = stress[:, i] * factor
        for i, elem in enumerate(sv._films):
            rel = derived[:, n_synth + i]
            power[elem.name] = dampers.damper_power(elem, rel, omega, self._film_c[i][idx])
            perm[elem.name] = self._perm[i][idx]
        elastic = np.degrees(np.abs(derived[:, -1]).max(axis=-1))
        # the station phasors and angles are not computed (no check reads them): None
        res = Results(sv.config, speed, None, cyl_mean, sections, power, perm, shear, deform, None)
        return sv._checks(res, elastic)

    def _peaks(self, rows: NDArray, sec_mean: NDArray, level: Level | None) -> tuple[NDArray, NDArray]:
        """``extremes`` of rows (K, R, 24); with ``level``, only of the rows whose bound reaches
        their check's threshold (the others: the bound sum_n |X_n| x BOUND_MARGIN, as both
        extremes)."""
        if level is None or level <= Level.OK:          # every level is at or above OK: exact
            return extremes(rows, block_rows=SYNTHESIS_ROWS)
        bound = np.abs(rows).sum(axis=-1) * BOUND_MARGIN                              # (K, R)
        need = np.zeros(bound.shape, dtype=bool)
        for i, band in enumerate(self._section_bands):
            if band is not None:
                need[:, i] = bound[:, i] + np.abs(sec_mean[:, i]) >= _threshold(band, level)
        lim = self.solver.config.limits
        for j, (mpa_per_rad, pct_per_mpa) in enumerate(self._rubber_units):
            stress = bound[:, self.n_sec + j] * mpa_per_rad
            hit = stress >= _threshold(lim.rubber_shear_stress_MPa, level)
            if pct_per_mpa is not None:
                hit |= stress * 1e6 * pct_per_mpa >= _threshold(lim.rubber_deformation_pct, level)
            need[:, self.n_sec + j] = hit
        hi, lo = bound.copy(), bound.copy()
        if need.any():
            hi[need], lo[need] = extremes(rows[need], block_rows=SYNTHESIS_ROWS)
        return hi, lo


class _FilmParts:
    """The unit responses of a model with one viscous film, the film apart (``ViscousSolver``'s
    rank-one form on the checked columns): x = Z0^-1 e_q and w = Z0^-1 u of the reference film
    s0, and their ring-hub differences. The film s at any temperature then gives
    G = x - w ds (u.x) / (1 + ds (u.w)), ds = s - s0, exactly: the prediction's model at
    another film temperature costs an elementwise correction instead of a solve per throw
    (with film feedback the film moves by a step every few predictions). Shared by every
    configuration that differs in the film temperatures only (cached)."""

    def __init__(self, solver: Solver, speeds: NDArray, cols: list[int]):
        vs = solver.modal
        base = vs.base
        n_cyl = solver.config.engine.cylinders
        omega = rpm_to_rad_s(speeds)
        s = speeds.size
        unit = np.broadcast_to(np.eye(n_cyl, dtype=complex)[:, None, None, :], (n_cyl, s, N_ORDERS, n_cyl))
        x = base.solve_at(np.tile(omega, n_cyl), unit.reshape(n_cyl * s, N_ORDERS, n_cyl),
                          solver._crank_stations)                                        # (q S, 24, n)
        w = (vs._u_modal / base.denominators(omega)) @ base.Q                           # (S, 24, n)
        derive = solver._derive[:, cols]
        self.x = (x @ derive).reshape(n_cyl, s, N_ORDERS, len(cols))
        self.ux = (x[..., vs.ring] - x[..., vs.hub]).reshape(n_cyl, s, N_ORDERS)
        self.w = w @ derive                                                              # (S, 24, C)
        self.uw = w[..., vs.ring] - w[..., vs.hub]                                       # (S, 24)
        self.k0, self.c0 = vs.k0, vs.c0

    @classmethod
    def of(cls, solver: Solver, speeds: NDArray, cols: list[int]) -> '_FilmParts':
        key = (repr(solver.config.with_film_temperature(0.0)), speeds.tobytes())
        with _lock:
            parts = _film_parts.get(key)
            if parts is not None:
                _film_parts.move_to_end(key)
                return parts
        parts = cls(solver, speeds, cols)
        with _lock:
            _film_parts[key] = parts
            while len(_film_parts) > FILM_CACHE_SIZE:
                _film_parts.popitem(last=False)
        return parts

    def unit_response(self, vs: ViscousSolver, omega: NDArray) -> NDArray:
        """G (n_cyl, S, 24, C) with the film of ``vs`` (its temperature) at speeds omega (S,)."""
        k, c = vs.film_at_orders(omega)
        ds = (k - self.k0) + 1j * (omega[:, None] * ORDERS) * (c - self.c0)               # (S, 24)
        return self.x - self.w * (ds * self.ux / (1.0 + ds * self.uw))[..., None]


@dataclass(frozen=True)
class HeldGas:
    """The gauge gas part of one pressure on a grid: phasors (S, C, 24), cylinder means (n_cyl,),
    the pressure's samples per cycle."""
    phasors: NDArray
    mean: NDArray
    n_samples: int


def _threshold(band, level: Level) -> float:
    return band.error if level >= Level.ERROR else band.warn


def _response(solver: Solver, omega: NDArray, loads: NDArray) -> NDArray:
    """Station phasors (K, 24, n) of torques (K, 24, n_cyl) at the crank throws, by the solver's
    own method (modal, viscous rank-one correction, or the direct solve of several films)."""
    modal, stations = solver.modal, solver._crank_stations
    if isinstance(modal, ViscousSolver):
        return modal.solve_at(omega, loads, stations, modal.film_at_orders(omega))
    if modal is not None:
        return modal.solve_at(omega, loads, stations)
    to_stations = np.zeros((stations.size, solver.model.n_stations))
    to_stations[np.arange(stations.size), stations] = 1.0
    return solve_orders(solver.model, omega, loads @ to_stations)
