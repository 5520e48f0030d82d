"""One engine cycle (or a speed sweep) from pressure to checked loads: the core pipeline.

config -> model -> excitation -> response -> loads -> limits. ``Solver`` builds what does not
change between cycles once; ``Solver.solve`` takes one cycle or many speeds in one batch.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tva_ros.core import dampers, loads
from tva_ros.core.config import EngineConfig
from tva_ros.core.errors import TvaError
from tva_ros.core.excitation import MIN_SAMPLES, ORDERS, ExcitationOperator
from tva_ros.core.limits import Check
from tva_ros.core.model import CriticalSpeed, Mode, TorsionalModel
from tva_ros.core.pressure import PressureModel
from tva_ros.core.response import ModalSolver, ViscousSolver, extremes, solve_orders
from tva_ros.core.units import rpm_to_rad_s

MAX_PRESSURE_BAR = 400.0          # above any diesel peak: a reading beyond is a sensor fault
MAX_SPEED_RPM = 1.0e5             # above any piston engine (nodes bound speeds to the configuration)
#: Upper bound on samples per cycle: 7200 = 0.1 deg crank-angle resolution, ten times the usual
#: 0.5 deg indicating system. A larger message is refused before it is solved, so one huge
#: message cannot take a node's memory (the monitor's prediction grows with the samples).
MAX_SAMPLES = 7200


class InputError(TvaError, ValueError):
    """A pressure trace or speed that cannot be solved; the message names the problem."""


@dataclass(frozen=True)
class SectionLoad:
    phasors_Nm: NDArray        # (S, 24) complex
    mean_Nm: NDArray           # (S,)
    peak_Nm: NDArray           # (S,) max |T| over the cycle, mean included
    vibratory_peak_Nm: NDArray  # (S,) max |T - mean| over the cycle


@dataclass(frozen=True)
class Excitation:
    """The order excitation of S cycles (``Solver.excite``): what ``Solver.response`` solves."""
    omega: NDArray            # (S,) rad/s
    mean: NDArray             # (S, n_cyl) cycle-mean torque per cylinder, N m
    loads: NDArray            # (S, 24, n_cyl) complex N m at the crank throws (direct path: (S, 24, n_stations))
    key: tuple                # the engine and shaft layout it belongs to


@dataclass(frozen=True)
class Results:
    """Everything computed for S cycles (S speeds); SI units, angles in rad."""
    config: EngineConfig
    speed_rpm: NDArray                       # (S,)
    theta: NDArray                           # (S, 24, n_stations) complex rad
    cylinder_mean_Nm: NDArray                # (S, n_cyl)
    sections: dict[str, SectionLoad]
    damper_power_W: dict[str, NDArray]
    permissible_power_W: dict[str, NDArray]
    shear_stress_Pa: dict[str, NDArray]
    deformation_pct: dict[str, NDArray]
    overall_deg: NDArray                     # (S, n_stations) synthesised max angle over the cycle
    checks: list[Check] = field(default_factory=list)

    orders = ORDERS

    @property
    def amplitude_deg(self) -> NDArray:
        """Order amplitudes, zero-to-peak (S, 24, n_stations)."""
        return np.degrees(np.abs(self.theta))

    @property
    def phase_deg(self) -> NDArray:
        """theta_j(phi) = sum A cos(k phi + phase): phase of each order (S, 24, n_stations)."""
        return np.degrees(np.angle(self.theta))

    @property
    def station_names(self) -> tuple[str, ...]:
        return self.config.station_names

    def cycle(self, i: int) -> 'Results':
        """The results of cycle (speed) i alone, as S = 1 views."""
        return self.cycles(slice(i, i + 1))

    def cycles(self, sl: slice) -> 'Results':
        """The results of the cycles (speeds) of a slice, as views."""
        return Results(self.config, self.speed_rpm[sl], self.theta[sl], self.cylinder_mean_Nm[sl],
                       {k: SectionLoad(v.phasors_Nm[sl], v.mean_Nm[sl], v.peak_Nm[sl], v.vibratory_peak_Nm[sl])
                        for k, v in self.sections.items()},
                       {k: v[sl] for k, v in self.damper_power_W.items()},
                       {k: v[sl] for k, v in self.permissible_power_W.items()},
                       {k: v[sl] for k, v in self.shear_stress_Pa.items()},
                       {k: v[sl] for k, v in self.deformation_pct.items()},
                       self.overall_deg[sl],
                       [Check(c.name, c.unit, c.value[sl], c.warn[sl], c.error[sl]) for c in self.checks])

    def check(self, name: str) -> Check:
        for c in self.checks:
            if c.name == name:
                return c
        raise KeyError(name)


class Solver:
    """Precomputed model of one configuration; solves cycles and sweeps.

    What does not change between cycles is built once: the excitation operator, the
    diagonalised state-space form (``ModalSolver``; with a viscous damper, whose coefficients
    depend on frequency, ``ViscousSolver`` adds an exact rank-one correction per order), and
    one matrix that turns the station
    amplitudes into every derived quantity (section torques, damper relative angles, the
    elastic angle at the measurement station).
    """

    def __init__(self, config: EngineConfig):
        self.config = config
        self.model = TorsionalModel(config)
        self.excitation = ExcitationOperator(config.engine, self.model.cylinder_station, self.model.n_stations)
        if not self.model.viscous:
            self.modal = ModalSolver(self.model)
        elif len(self.model.viscous) == 1:
            self.modal = ViscousSolver(self.model)
        else:                                   # several viscous films: direct solve per order
            self.modal = None
        self._measurement = config.index(config.measurement_station)
        self._sections = [(name, loads.section_stiffness(config, sec), config.index(sec.front),
                           config.index(sec.rear), loads.stations_ahead(config, sec))
                          for name, sec in config.sections.items()]
        self._rubber = list(config.rubber_elements)
        self._films = list(config.viscous_elements)
        n = self.model.n_stations
        eye = np.eye(n)
        # One product theta @ derive gives every derived phasor; its columns, in this order:
        # section torques, rubber relative angles, the stations themselves (all three
        # synthesised over the cycle, so one slice), film relative angles, the elastic angle
        cols = [k * (eye[a] - eye[b]) for _, k, a, b, _ in self._sections]
        cols += [eye[config.index(e.rear)] - eye[config.index(e.front)] for e in self._rubber]
        cols += list(eye)
        cols += [eye[config.index(e.rear)] - eye[config.index(e.front)] for e in self._films]
        inertia = self.model.inertia
        cols.append(eye[self._measurement] - inertia / inertia.sum())
        self._derive = np.array(cols).T                            # theta @ derive -> (.., 24, cols)
        n_sec, n_rub = len(self._sections), len(self._rubber)
        self._n_synth = n_sec + n_rub + n
        # mean torque of each section: cylinders ahead of it, less the gear train if ahead
        self._cyl_to_section = np.zeros((config.engine.cylinders, n_sec))
        self._section_const = np.zeros(n_sec)
        for i, (*_, ahead) in enumerate(self._sections):
            for q, j in self.model.cylinder_station.items():
                self._cyl_to_section[q - 1, i] = float(j in ahead)
            if config.gear_train_station is not None and config.index(config.gear_train_station) in ahead:
                self._section_const[i] = -config.engine.gear_train_torque_Nm
        self._rubber_power = np.array([dampers.rubber_power_factor(e) for e in self._rubber])
        self._rubber_stress = np.array([dampers.shear_stress_per_rad(e) for e in self._rubber])
        factors = [dampers.deformation_per_stress(e) for e in self._rubber]     # None: no ring geometry
        self._rubber_deform = [(i, f) for i, f in enumerate(factors) if f is not None]
        self._crank_stations = self.excitation.stations
        self._const_cache: dict[tuple[float, int], NDArray] = {}

    @functools.cached_property
    def modes(self) -> list[Mode]:
        """The modes of the model, computed at first use (a prediction model at another film
        temperature, one per step of film feedback, never reads them)."""
        return self.model.modes()

    @functools.cached_property
    def critical_speeds(self) -> list[CriticalSpeed]:
        return self.model.critical_speeds(ORDERS, self.modes)

    # ---------------------------------------------------------------- input checks
    def validate(self, speed_rpm: NDArray, pressure_bar: NDArray, rows: int | None = None) -> None:
        """InputError unless speeds (S,) and pressures (S, rows, N) can be solved.

        ``rows`` is the number of pressure rows expected (the cylinders; 1 for a sweep's trace
        shared by every cylinder).
        """
        n_cyl = self.config.engine.cylinders if rows is None else rows
        if speed_rpm.ndim != 1 or pressure_bar.ndim != 3 or pressure_bar.shape[0] != speed_rpm.shape[0]:
            raise InputError(f'pressure must be (cylinders, samples) per speed; got {pressure_bar.shape[1:]} '
                             f'for {speed_rpm.shape[0]} speed(s)')
        if speed_rpm.size == 0:
            raise InputError('no speed given (empty batch)')
        lo_n, hi_n = (float(speed_rpm[0]),) * 2 if speed_rpm.size == 1 else (speed_rpm.min(), speed_rpm.max())
        if not (math.isfinite(lo_n) and math.isfinite(hi_n)):
            raise InputError('speed is not finite (NaN or inf)')
        if lo_n <= 0:
            raise InputError(f'speed must be positive, got {lo_n:g} r/min')
        if hi_n > MAX_SPEED_RPM:
            raise InputError(f'speed {hi_n:g} r/min exceeds the plausible maximum of {MAX_SPEED_RPM:g} r/min')
        if pressure_bar.shape[1] != n_cyl:
            raise InputError(f'pressure has {pressure_bar.shape[1]} cylinder rows, the engine has {n_cyl}')
        if pressure_bar.shape[2] < MIN_SAMPLES:
            raise InputError(f'pressure has {pressure_bar.shape[2]} samples per cycle, at least '
                             f'{MIN_SAMPLES} are needed for order {ORDERS[-1]:g}')
        if pressure_bar.shape[2] > MAX_SAMPLES:
            raise InputError(f'pressure has {pressure_bar.shape[2]} samples per cycle, at most {MAX_SAMPLES} '
                             f'(0.1 deg) are accepted')
        lo, hi = float(pressure_bar.min()), float(pressure_bar.max())   # NaN propagates into both
        if not (math.isfinite(lo) and math.isfinite(hi)):
            bad = np.argwhere(~np.isfinite(pressure_bar))[0]
            raise InputError(f'pressure is not finite (NaN or inf) at cylinder {bad[1] + 1}, sample {bad[2]}')
        if lo < 0:
            raise InputError(f'pressure is absolute (bar) and must not be negative, got {lo:g} bar')
        if hi > MAX_PRESSURE_BAR:
            raise InputError(f'pressure {hi:g} bar exceeds the plausible maximum of {MAX_PRESSURE_BAR:g} bar')

    def validate_cycle(self, speed_rpm: float, pressure_bar: NDArray) -> None:
        """InputError unless one cycle, speed (r/min) and pressure (n_cyl, N) bar abs, can be solved."""
        self.validate(np.array([float(speed_rpm)]), np.asarray(pressure_bar, dtype=float)[None])

    # ---------------------------------------------------------------- solve
    def solve(self, speed_rpm: ArrayLike, pressure_bar: ArrayLike, validated: bool = False,
              stations: bool = True) -> Results:
        """Solve cycles: speed (S,) or scalar, pressure (S, n_cyl, N) or (n_cyl, N), bar abs.

        ``validated``: the input already passed ``validate`` / ``validate_cycle`` (not checked again).
        ``stations=False``: the station angles are not synthesised over the cycle (``overall_deg``
        NaN), for callers that read only the checks (the safe envelope's search): same checks.
        """
        speed = np.atleast_1d(np.asarray(speed_rpm, dtype=float))
        p = np.asarray(pressure_bar, dtype=float)
        if p.ndim == 2:
            p = p[None] if speed.shape[0] == 1 else np.broadcast_to(p, (speed.shape[0],) + p.shape)
        if not validated:
            self.validate(speed, p)
        return self._solve(speed, p, stations)

    def _solve(self, speed: NDArray, p: NDArray, stations: bool = True) -> Results:
        """Validated speeds (S,) and pressures (S, n_cyl or 1, N)."""
        ex = self._excite(speed, p)
        film = self.modal.film_at_orders(ex.omega) if isinstance(self.modal, ViscousSolver) else None
        theta = self._response(ex, film)
        mean = ex.mean
        if mean.shape[-1] != self.config.engine.cylinders:      # one trace for all cylinders
            mean = np.broadcast_to(mean, (speed.shape[0], self.config.engine.cylinders))
        return self._loads(speed, ex.omega, theta, mean, film, stations)

    def excite(self, speed_rpm: ArrayLike, pressure_bar: ArrayLike) -> 'Excitation':
        """The order excitation of cycles (speed (S,), pressure (S, n_cyl, N) bar abs, validated
        here): what ``response`` takes, also that of another solver of the same engine and shaft
        layout (a calibration varies damping and stiffness, not the excitation: transformed once)."""
        speed = np.atleast_1d(np.asarray(speed_rpm, dtype=float))
        p = np.asarray(pressure_bar, dtype=float)
        self.validate(speed, p)
        return self._excite(speed, p)

    def response(self, ex: 'Excitation') -> NDArray:
        """The station order phasors (S, 24, n_stations) complex rad of ``excite``'s cycles, as
        ``solve(...).theta`` (the same operations: equal to the last bit)."""
        if ex.key != self._excitation_key:
            raise ValueError('an excitation of another engine or shaft layout (cylinders, their stations, '
                             'the number of stations): excite it with this solver')
        film = self.modal.film_at_orders(ex.omega) if isinstance(self.modal, ViscousSolver) else None
        return self._response(ex, film)

    @property
    def _excitation_key(self) -> tuple:
        return (self.config.engine, tuple(self._crank_stations.tolist()), self.model.n_stations,
                self.modal is not None)

    def _excite(self, speed: NDArray, p: NDArray) -> 'Excitation':
        omega = rpm_to_rad_s(speed)
        if self.modal is not None:
            mean, harm = self.excitation.orders(p, omega)        # (S, n_cyl), (S, n_cyl, 24)
            loads = np.swapaxes(harm, 1, 2)                      # (S, 24, n_cyl) at the crank throws
        else:
            mean, loads = self.excitation(p, omega)              # (S, n_cyl), (S, 24, n_st)
        return Excitation(omega, mean, loads, self._excitation_key)

    def _response(self, ex: 'Excitation', film: tuple[NDArray, NDArray] | None) -> NDArray:
        if self.modal is None:
            return solve_orders(self.model, ex.omega, ex.loads)
        if film is not None:                                     # shared with the damper power
            return self.modal.solve_at(ex.omega, ex.loads, self._crank_stations, film)
        return self.modal.solve_at(ex.omega, ex.loads, self._crank_stations)

    def sweep(self, speeds_rpm: ArrayLike, pressure: PressureModel, load: float = 1.0,
              n_samples: int = 720) -> Results:
        """All speeds in one batch, the same pressure model on every cylinder."""
        speeds = np.atleast_1d(np.asarray(speeds_rpm, dtype=float))
        trace = pressure.traces_bar(speeds, load, n_samples)[:, None, :]     # (S, 1, N)
        self.validate(speeds, trace, rows=1)
        return self._solve(speeds, trace)          # one FFT per speed, phased per cylinder

    def check_sweep(self, pressure_bar: ArrayLike, speeds_rpm: ArrayLike) -> list[Check]:
        """The checks of a pressure (n_cyl, N) held at every speed of a grid (S,): arrays (S,).

        The barred-range prediction of the monitor: what the checks would be at each speed with
        the current load. Pressures (P, n_cyl, N) give arrays (P, S), all in one batch. Same
        values as ``solve(speeds, broadcast pressure).checks`` (to rounding, tested), at a
        fraction of the cost: the checked quantities are linear in the gas torque, whose
        harmonics do not depend on speed, so their response to each throw on this grid is
        computed once (``core.sweep.CheckSweep``, cached) and a pressure costs one FFT and
        one small product; the station angles that no check reads are not synthesised.
        """
        from tva_ros.core.sweep import CheckSweep
        speeds = np.atleast_1d(np.asarray(speeds_rpm, dtype=float))
        p = np.asarray(pressure_bar, dtype=float)
        single = p.ndim == 2
        if single:
            p = p[None]
        if p.ndim != 3 or p.shape[0] == 0:
            raise InputError(f'pressure must be (cylinders, samples) or (pressures, cylinders, samples) '
                             f'for a check sweep, got shape {np.shape(pressure_bar)}')
        if speeds.ndim != 1 or speeds.size == 0:
            raise InputError(f'a check sweep needs a 1-d array of speeds, got shape {speeds.shape}')
        ends = np.array([speeds.min(), speeds.max()] * p.shape[0])     # NaN propagates into both
        self.validate(ends, np.repeat(p, 2, axis=0))
        checks = CheckSweep.of(self, speeds).checks(p)
        if single:
            return [Check(c.name, c.unit, c.value[0], c.warn[0], c.error[0]) for c in checks]
        return checks

    def elastic_amplitude_deg(self, r: Results) -> NDArray:
        """Order amplitudes (S, 24) of the measurement station's elastic angle, deg zero-to-peak.

        The angle relative to the rigid-body rotation (the inertia-weighted mean of all
        stations), which the order-amplitude check limits: its value is the largest of these.
        """
        return np.degrees(np.abs(r.theta @ self._derive[:, -1]))

    # ---------------------------------------------------------------- loads and limits
    def _loads(self, speed: NDArray, omega: NDArray, theta: NDArray, cyl_mean: NDArray,
               film: tuple[NDArray, NDArray] | None = None, stations: bool = True) -> Results:
        """Loads of S solved cycles; ``film``: (k, c) (S, 24) of a single viscous film, if known.

        ``stations=False``: the station angles are not synthesised (``overall_deg`` is NaN);
        every check is computed as usual.
        """
        n_sec, n_rub = len(self._sections), len(self._rubber)
        derived = theta @ self._derive                             # (S, 24, cols)
        sec_mean = cyl_mean @ self._cyl_to_section + self._section_const        # (S, n_sec)
        # sections, rubber rings and all stations synthesised over the cycle in one product
        n_synth = self._n_synth if stations else n_sec + n_rub
        hi, lo = extremes(np.swapaxes(derived[..., :n_synth], -1, -2))
        peaks = np.maximum(hi, lo)
        sec_peak = np.maximum(hi[:, :n_sec] + sec_mean, lo[:, :n_sec] - sec_mean)
        sections = {name: SectionLoad(derived[..., i], sec_mean[:, i], sec_peak[:, i], peaks[:, i])
                    for i, (name, *_) in enumerate(self._sections)}
        power, perm, shear, deform = {}, {}, {}, {}
        if self._rubber:
            rel = derived[..., n_sec:n_sec + n_rub]                # (S, 24, n_rub)
            # cycle-mean power 1/2 d k Omega_n |rel_n|^2, summed over the orders
            p_rub = (ORDERS @ (rel.real ** 2 + rel.imag ** 2)) * (omega[:, None] * self._rubber_power)
            stress = peaks[:, n_sec:n_sec + n_rub] * self._rubber_stress
            for i, elem in enumerate(self._rubber):
                power[elem.name] = p_rub[:, i]
                perm[elem.name] = self._const(elem.permissible_power_W, speed.shape[0])
                shear[elem.name] = stress[:, i]
            for i, factor in self._rubber_deform:
                deform[self._rubber[i].name] = stress[:, i] * factor
        for i, elem in enumerate(self._films):
            rel = derived[..., self._n_synth + i]
            damping = film[1] if film is not None else None
            power[elem.name] = dampers.damper_power(elem, rel, omega, damping)
            perm[elem.name] = dampers.permissible_power(elem, speed)
        overall = (np.degrees(peaks[:, n_sec + n_rub:]) if stations
                   else np.full((speed.shape[0], self.model.n_stations), np.nan))
        elastic_meas = np.degrees(np.abs(derived[..., -1]).max(axis=-1))
        res = Results(self.config, speed, theta, cyl_mean, sections, power, perm, shear, deform, overall)
        res.checks.extend(self._checks(res, elastic_meas))
        return res

    def _const(self, v: float, size: int) -> NDArray:
        """A constant over the speeds; shared read-only arrays (a cycle builds many)."""
        arr = self._const_cache.get((v, size))
        if arr is None:
            arr = np.full(size, v)
            arr.flags.writeable = False
            if len(self._const_cache) < 64:
                self._const_cache[(v, size)] = arr
        return arr

    def _checks(self, r: Results, elastic_meas_deg: NDArray) -> list[Check]:
        lim = self.config.limits
        size = r.speed_rpm.shape[0]

        def const(v: float) -> NDArray:
            return self._const(v, size)
        out = [
            Check('front_end_torque', 'Nm', r.sections['front_end'].peak_Nm,
                  const(lim.front_end_torque_Nm.warn), const(lim.front_end_torque_Nm.error)),
            Check('rear_end_torque', 'Nm', r.sections['rear_end'].peak_Nm,
                  const(lim.rear_end_torque_Nm.warn), const(lim.rear_end_torque_Nm.error)),
            Check(f'order_amplitude[{self.config.measurement_station}]', 'deg', elastic_meas_deg,
                  const(lim.order_amplitude_deg.warn), const(lim.order_amplitude_deg.error)),
        ]
        for name, p in r.damper_power_W.items():
            perm = r.permissible_power_W[name]
            out.append(Check(f'damper_power[{name}]', 'W', p, lim.damper_power_warn_fraction * perm, perm))
        for name, tau in r.shear_stress_Pa.items():
            band = lim.rubber_shear_stress_MPa
            out.append(Check(f'rubber_shear_stress[{name}]', 'MPa', tau / 1e6, const(band.warn), const(band.error)))
        for name, eps in r.deformation_pct.items():
            band = lim.rubber_deformation_pct
            out.append(Check(f'rubber_deformation[{name}]', '%', eps, const(band.warn), const(band.error)))
        return out


def concat_results(parts: list[Results]) -> Results:
    """Join the results of several batches of one configuration along the speed axis."""
    first = parts[0]
    cat = np.concatenate

    def join(attr: str) -> dict:
        return {k: cat([getattr(p, attr)[k] for p in parts]) for k in getattr(first, attr)}
    sections = {k: SectionLoad(cat([p.sections[k].phasors_Nm for p in parts]),
                               cat([p.sections[k].mean_Nm for p in parts]),
                               cat([p.sections[k].peak_Nm for p in parts]),
                               cat([p.sections[k].vibratory_peak_Nm for p in parts])) for k in first.sections}
    checks = [Check(c.name, c.unit, cat([p.checks[i].value for p in parts]),
                    cat([p.checks[i].warn for p in parts]), cat([p.checks[i].error for p in parts]))
              for i, c in enumerate(first.checks)]
    return Results(first.config, cat([p.speed_rpm for p in parts]), cat([p.theta for p in parts]),
                   cat([p.cylinder_mean_Nm for p in parts]), sections, join('damper_power_W'),
                   join('permissible_power_W'), join('shear_stress_Pa'), join('deformation_pct'),
                   cat([p.overall_deg for p in parts]), checks)


def _map_arrays(r: Results, f) -> Results:
    """A Results whose every per-cycle array is f(array) (same structure)."""
    return Results(r.config, f(r.speed_rpm), f(r.theta), f(r.cylinder_mean_Nm),
                   {k: SectionLoad(f(v.phasors_Nm), f(v.mean_Nm), f(v.peak_Nm), f(v.vibratory_peak_Nm))
                    for k, v in r.sections.items()},
                   {k: f(v) for k, v in r.damper_power_W.items()},
                   {k: f(v) for k, v in r.permissible_power_W.items()},
                   {k: f(v) for k, v in r.shear_stress_Pa.items()},
                   {k: f(v) for k, v in r.deformation_pct.items()}, f(r.overall_deg),
                   [Check(c.name, c.unit, f(c.value), f(c.warn), f(c.error)) for c in r.checks])


def _arrays(r: Results) -> list[NDArray]:
    """Every per-cycle array of a Results, in ``_map_arrays`` order."""
    out: list[NDArray] = []
    _map_arrays(r, lambda a: out.append(a) or a)
    return out


class ResultsBuffer:
    """The results of a run, batch after batch, in arrays allocated for ``capacity`` cycles.

    ``concat_results`` of all batches holds every batch and the joined copy at once (twice the
    run's results at the peak); this copies each batch into place as it comes (grown by
    doubling if the capacity was short), and ``results()`` returns views of the filled part.
    """

    def __init__(self, capacity: int):
        self.capacity = max(int(capacity), 1)
        self.size = 0
        self._buf: Results | None = None

    def add(self, r: Results) -> None:
        n = r.speed_rpm.shape[0]
        if self._buf is None:
            cap = max(self.capacity, n)
            self._buf = _map_arrays(r, lambda a: np.empty((cap,) + np.shape(a)[1:], dtype=np.asarray(a).dtype))
            self.capacity = cap
        elif self.size + n > self.capacity:
            cap = max(2 * self.capacity, self.size + n)
            old, size = self._buf, self.size

            def grow(a: NDArray) -> NDArray:
                b = np.empty((cap,) + a.shape[1:], dtype=a.dtype)
                b[:size] = a[:size]
                return b
            self._buf = _map_arrays(old, grow)
            self.capacity = cap
        for dst, src in zip(_arrays(self._buf), _arrays(r)):
            dst[self.size:self.size + n] = src
        self.size += n

    def results(self) -> Results:
        if self._buf is None:
            raise ValueError('no results added')
        return _map_arrays(self._buf, lambda a: a[:self.size])
