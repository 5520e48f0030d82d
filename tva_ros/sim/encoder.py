"""Simulated encoder: edge times of a toothed wheel or zebra tape from a "true" vibration (no ROS).

The inverse of ``tva_ros.measurement.encoder``. The shaft turns as psi(t) = phi(t) + theta(phi(t)):
phi the mean rotation, with a constant speed rate inside the cycle, and theta the vibration at
the encoder's station, given as order phasors (``Results.theta[..., station]`` of a model that
may differ from the solver's: other damping, an aged damper). An edge of nominal angle a and
fixed pitch error e passes the pickup when psi(t) = a + e. Disturbances of a real dyno, all
seeded: fixed tooth-pitch errors (part of the ``Wheel``), timing jitter (gaussian, about
0.2 us rms), and the counter's quantisation (80 MHz or coarser; the counter runs freely, so
its phase against the first edge is random).

The (2, E) array of one cycle is the ``/engine/crank_encoder`` message of issue 11: row 0
nominal angles (deg from cylinder 1's firing TDC), row 1 times (s) from the first edge; the
last edge is the first of the next cycle (+ 720 deg).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tva_ros.core.excitation import N_ORDERS, ORDERS

RPM_TO_RAD_S = 2.0 * math.pi / 60.0
DEFAULT_COUNTER_HZ = 80.0e6
DEFAULT_JITTER_S = 0.2e-6


@dataclass(frozen=True)
class Wheel:
    """Edge positions on the shaft: ``positions`` equal pitches per revolution, some absent.

    ``offset_deg``: nominal crank angle of position 0 from cylinder 1's firing TDC.
    ``pitch_error_deg``: fixed error of each position's true angle (zero mean over the present
    edges; the same in both revolutions of a cycle, so it lands on integer orders only).
    """
    name: str
    present: NDArray                       # (positions,) bool
    offset_deg: float = 0.0
    pitch_error_deg: NDArray = field(default=None)  # (positions,)

    def __post_init__(self) -> None:
        present = np.asarray(self.present, dtype=bool)
        if present.ndim != 1 or present.sum() < 2:
            raise ValueError('a wheel needs a 1-D mask of positions with at least two present edges')
        err = np.zeros(present.size) if self.pitch_error_deg is None else np.asarray(self.pitch_error_deg, float)
        if err.shape != present.shape:
            raise ValueError(f'pitch_error_deg has {err.shape}, the wheel has {present.size} positions')
        object.__setattr__(self, 'present', present)
        object.__setattr__(self, 'pitch_error_deg', err)

    @property
    def positions(self) -> int:
        return self.present.size

    @property
    def pitch_deg(self) -> float:
        return 360.0 / self.positions

    @classmethod
    def toothed(cls, teeth: int, missing: int = 0, *, offset_deg: float = 0.0) -> 'Wheel':
        """A trigger wheel ``teeth``-``missing`` (60-2, 36-1; 360-0): the last ``missing`` teeth absent."""
        if teeth < 2 or not 0 <= missing < teeth - 1:
            raise ValueError(f'invalid wheel {teeth}-{missing}')
        present = np.ones(teeth, dtype=bool)
        if missing:
            present[-missing:] = False
        return cls(f'{teeth}-{missing}' if missing else f'{teeth} teeth', present, offset_deg)

    @classmethod
    def zebra(cls, stripes: int, joint_edges: int = 1, *, offset_deg: float = 0.0) -> 'Wheel':
        """Zebra tape of ``stripes`` edges per revolution whose butt joint spoils ``joint_edges``
        edges (at the end of the revolution, before position 0): those edges are left out."""
        w = cls.toothed(stripes, joint_edges, offset_deg=offset_deg)
        return cls(f'zebra {stripes} (butt joint: {joint_edges} edge(s) out)', w.present, offset_deg)

    def with_pitch_errors(self, rms_deg: float, rng: np.random.Generator) -> 'Wheel':
        """A copy with gaussian fixed pitch errors of ``rms_deg`` (zero mean over the present edges)."""
        err = rng.normal(0.0, rms_deg, self.positions)
        err -= err[self.present].mean()
        err[~self.present] = 0.0
        return Wheel(self.name, self.present, self.offset_deg, err)

    def cycle_edges(self, start_deg: float = 0.0) -> tuple[NDArray, NDArray]:
        """Nominal angles (deg) and position indices of one cycle's edges, the closing edge included.

        The cycle starts at the first present edge at or after ``start_deg`` and ends at the
        same edge 720 deg later (two revolutions of a crankshaft wheel).
        """
        pitch = self.pitch_deg
        j0 = math.ceil((start_deg - self.offset_deg) / pitch - 1e-9)
        j = np.arange(j0, j0 + 2 * self.positions)
        pos = np.mod(j, self.positions)
        keep = self.present[pos]
        j, pos = j[keep], pos[keep]
        angles = self.offset_deg + j * pitch
        return np.append(angles, angles[0] + 720.0), np.append(pos, pos[0])


def station_phasors(results, station: str | None = None) -> NDArray:
    """Order phasors (S, 24) complex rad at ``station`` (default the measurement station) of ``Results``."""
    cfg = results.config
    return results.theta[:, :, cfg.index(station or cfg.measurement_station)]


def _theta(phasor: NDArray, phi: NDArray) -> tuple[NDArray, NDArray]:
    """theta(phi) and dtheta/dphi for phasors (B, 24) at angles (B, E) rad."""
    e = np.exp(1j * phi[..., None] * ORDERS)                 # (B, E, 24)
    pe = e * phasor[:, None, :]
    return pe.real.sum(-1), (pe * (1j * ORDERS)).real.sum(-1)


def run_edges(wheel: Wheel, speed_rpm: ArrayLike, speed_rate_rpm_per_s: ArrayLike, phasor_rad: ArrayLike, *,
              rng: np.random.Generator | None = None, counter_hz: float | None = DEFAULT_COUNTER_HZ,
              jitter_s: float = DEFAULT_JITTER_S, start_deg: float = 0.0) -> NDArray:
    """Encoder messages of B cycles, (B, 2, E): mean speeds (B,) r/min (720 deg / duration), speed
    rates (B,) r/min/s inside each cycle, true vibration phasors (B, 24) rad at the station.

    ``rng`` draws the jitter and the counter phase (None: no jitter, counter phase 0);
    ``counter_hz`` None: exact times. Pitch errors are the wheel's. Each cycle is drawn on its
    own: the closing edge of one cycle and the first of the next get independent jitter.
    """
    x = np.atleast_2d(np.asarray(phasor_rad, dtype=complex))
    n_cycles = x.shape[0]
    if x.shape[1] != N_ORDERS:
        raise ValueError(f'phasors must have {N_ORDERS} orders, got {x.shape[1]}')
    speed = np.broadcast_to(np.asarray(speed_rpm, dtype=float), (n_cycles,))
    rate = np.broadcast_to(np.asarray(speed_rate_rpm_per_s, dtype=float), (n_cycles,))
    if np.any(speed <= 0) or not np.all(np.isfinite(speed)) or not np.all(np.isfinite(rate)):
        raise ValueError('speeds must be positive and finite, rates finite')
    nominal, pos = wheel.cycle_edges(start_deg)
    target = np.radians(nominal + wheel.pitch_error_deg[pos])             # true shaft angle at each edge
    target = np.broadcast_to(target, (n_cycles, target.size))
    # mean angle of each edge: phi + theta(phi) = target (Newton; |dtheta/dphi| << 1)
    phi = target.copy()
    for _ in range(50):
        th, dth = _theta(x, phi)
        step = (phi + th - target) / (1.0 + dth)
        phi = phi - step
        if np.max(np.abs(step)) < 1e-13:
            break
    else:
        raise RuntimeError('edge angles did not converge (vibration slope near -1)')
    dphi = phi - phi[:, :1]
    # the closing edge is the first one a period later: exactly 4 pi of mean rotation
    dphi[:, -1] = 4.0 * math.pi
    w_mean = speed * RPM_TO_RAD_S
    period = 4.0 * math.pi / w_mean
    alpha = rate * RPM_TO_RAD_S
    w0 = w_mean - 0.5 * alpha * period
    if np.any(w0 <= 0):
        raise ValueError('speed rate too large for the speed: the shaft would stop inside the cycle')
    disc = w0[:, None] ** 2 + 2.0 * alpha[:, None] * dphi
    t = 2.0 * dphi / (w0[:, None] + np.sqrt(disc))                     # phi_0 + w0 t + alpha t^2 / 2 = phi
    if rng is not None and jitter_s > 0:
        t = t + rng.normal(0.0, jitter_s, t.shape)
    if counter_hz is not None:
        phase = rng.uniform(0.0, 1.0, (n_cycles, 1)) if rng is not None else np.zeros((n_cycles, 1))
        t = np.floor(t * counter_hz + phase) / counter_hz
    t = t - t[:, :1]
    out = np.empty((n_cycles, 2, nominal.size))
    out[:, 0] = nominal
    out[:, 1] = t
    return out


def cycle_edges(wheel: Wheel, speed_rpm: float, speed_rate_rpm_per_s: float, phasor_rad: ArrayLike, *,
                rng: np.random.Generator | None = None, counter_hz: float | None = DEFAULT_COUNTER_HZ,
                jitter_s: float = DEFAULT_JITTER_S, start_deg: float = 0.0) -> NDArray:
    """The (2, E) encoder message of one cycle (see ``run_edges``); phasors (24,) rad at the station."""
    return run_edges(wheel, [speed_rpm], [speed_rate_rpm_per_s], np.asarray(phasor_rad)[None], rng=rng,
                     counter_hz=counter_hz, jitter_s=jitter_s, start_deg=start_deg)[0]


def ramp_cycles(start_rpm: float, end_rpm: float, rate_rpm_per_s: float) -> tuple[NDArray, NDArray]:
    """Mean speeds (r/min) and rates (r/min/s) of consecutive cycles of a constant-rate ramp.

    Cycle i starts at n_i; its mean speed over its duration T = 120 / n_mean is n_i + r T / 2,
    so n_mean = (n_i + sqrt(n_i^2 + 240 r)) / 2, and the next cycle starts at n_i + r T.
    """
    if not (start_rpm > 0 and end_rpm > 0 and rate_rpm_per_s > 0):
        raise ValueError('ramp speeds and rate must be positive')
    r = rate_rpm_per_s if end_rpm > start_rpm else -rate_rpm_per_s
    speeds, n = [], float(start_rpm)
    while (n < end_rpm) if r > 0 else (n > end_rpm):
        mean = 0.5 * (n + math.sqrt(n * n + 240.0 * r))
        speeds.append(mean)
        n += r * 120.0 / mean
    return np.array(speeds), np.full(len(speeds), r)
