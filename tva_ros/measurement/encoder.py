"""Torsional vibration from tooth timing: one engine cycle of encoder edges -> orders 0.5 .. 12.

Input contract (issue 11): a (2, E) array per engine cycle. Row 0 holds each edge's nominal
crank angle in degrees from cylinder 1's firing TDC, increasing; row 1 the edge times in
seconds relative to the first edge. The last edge is the first edge of the next cycle (nominal
angle + 720), so a cycle is self-contained. Any wheel fits (60-2, 36-1, 360 teeth, zebra tape):
missing edges are simply absent.

Method, per cycle (all cycles of a batch in one set of array operations):

1. Mean rotation. The shaft angle is psi(t) = phi(t) + theta(phi(t)), phi the mean rotation,
   theta the vibration, periodic over the cycle (steady-state orders). phi(t) = phi_0 + w0 t +
   alpha t^2 / 2 with the speed rate alpha given (from consecutive cycles: inside one cycle the
   rate is not separable from the 0.5th order, see ``speed_rate_rpm_per_s``) and w0 fixed by the
   cycle duration T: theta is periodic, so 720 deg of mean rotation take exactly T.
2. Vibration samples y_k = a_k - a_0 - u(t_k), u(t) = w0 t + alpha t^2 / 2: y_k = theta(phi_k)
   + c with one unknown constant c = phi_0 - a_0 (and minus the edge's pitch error).
3. Least squares of y on c + sum_n Re(X_n e^{i k_n phi}) sampled on the MEAN-rotation angles
   phi_k = a_0 + u(t_k), not on the nominal a_k: the nominal angle already carries the
   vibration (a_k = phi_k + theta_k), and sampling on it folds theta dtheta/dphi into the
   double order (1.2 deg of 6th order gives about 0.08 deg of false 12th). The span of the
   basis does not change when phi is shifted by a constant, so the unknown phi_0 costs nothing:
   the fitted constant c gives it, and the phasors are turned by e^{-i k_n c} afterwards.
4. The 49 x 49 normal equations come from the 49 power sums S_m = sum_k z_k^m, z_k =
   e^{i phi_k / 2} (products of two harmonics are harmonics of order sum and difference): in
   complex form they are one Hermitian Toeplitz system, solved by the Levinson recursion. A
   cycle costs O(E x 49) plus O(49^2), whatever the number of teeth.

Fixed tooth-pitch errors land on integer orders (about 2 sigma / sqrt(teeth) each, 0.0026 deg
for 0.01 deg rms on a 60-2 wheel); ``PitchCompensation`` learns them from a calibration run and
removes that floor. ``SpeedRateTracker`` gives the live path its speed rate.

Convention (as the model's ``Results``): theta(phi) = sum_n A_n cos(k_n phi + phase_n), phi the
crank angle from cylinder 1's firing TDC, theta the absolute angle as a pickup measures it;
``phasor_rad`` = A e^{i phase}.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from tva_ros.core.errors import TvaError
from tva_ros.core.excitation import MIN_SAMPLES, N_ORDERS, ORDERS

CYCLE_DEG = 720.0
MIN_EDGES = MIN_SAMPLES            # distinct edges per cycle: 2 x 24 + 2, as for a pressure trace
MAX_GAP_DEG = 30.0                 # half a period of order 12: every half wave holds an edge
MAX_SPEED_RPM = 1.0e5              # as the solver: above any piston engine
ANGLE_TOL_DEG = 1e-6               # last edge = first + 720 within this
DEFAULT_MAX_VIBRATION_DEG = 5.0    # |theta| beyond this: the times do not follow the angles
DEFAULT_MAX_RESIDUAL_DEG = 0.1     # rms of the edges about orders 0.5 .. 12 beyond this: the same

try:        # scipy's compiled Levinson without its argument checks: a third of a cycle's time
    from scipy.linalg._solve_toeplitz import levinson as _levinson
except ImportError:         # pragma: no cover - a scipy that moved it: the public function
    _levinson = None

_N_SUMS = 2 * N_ORDERS + 1         # power sums S_0 .. S_48 (49 unknowns: a constant, cos and sin of 24 orders)
RPM_TO_RAD_S = 2.0 * math.pi / 60.0


class EncoderError(TvaError, ValueError):
    """An encoder cycle that cannot be analysed; the message names the problem."""


# --------------------------------------------------------------------------- input contract

def validate_edges(nominal_angle_deg: NDArray, time_s: NDArray) -> None:
    """EncoderError unless angles and times (B, E) are B valid cycles of E edges each.

    Rules: finite; angles and times strictly increasing; times relative to the first edge
    (first time 0); the cycle spans 720 deg (last edge = first edge of the next cycle); at
    least ``MIN_EDGES`` (50) distinct edges, the closing one not counted: the fit has 49
    unknowns (a constant and the cosine and sine of 24 orders) and, like a pressure trace,
    needs 2 x 24 + 2 samples over the cycle for order 12; no gap between consecutive edges
    above ``MAX_GAP_DEG`` (30 deg, half a period of order 12), or the 12th order is not
    resolved there (a 60-2 wheel has an 18 deg gap, a 36-1 wheel 20 deg).
    """
    a, t = nominal_angle_deg, time_s
    if a.ndim == 2 and t.shape == a.shape and a.shape[1] - 1 >= MIN_EDGES:
        # the common case in a few reductions (NaN fails every comparison, so it falls through
        # to the checks below, which name the problem)
        da, dt = a[:, 1:] - a[:, :-1], t[:, 1:] - t[:, :-1]
        if (da.min() > 0 and dt.min() > 0 and da.max() <= MAX_GAP_DEG and not t[:, 0].any()
                and np.abs(a[:, -1] - a[:, 0] - CYCLE_DEG).max() <= ANGLE_TOL_DEG
                and 120.0 / MAX_SPEED_RPM <= t[:, -1].min() and t[:, -1].max() < math.inf):
            return
    if a.ndim != 2 or t.shape != a.shape:
        raise EncoderError(f'angles and times must have the same shape (cycles, edges); got {a.shape} and {t.shape}')
    n_cycles, n_edges = a.shape
    where = (lambda i: f'cycle {i}: ') if n_cycles > 1 else (lambda i: '')
    for name, arr in (('nominal angle', a), ('time', t)):
        bad = ~np.isfinite(arr)
        if bad.any():
            i, j = np.argwhere(bad)[0]
            raise EncoderError(f'{where(i)}{name} is not finite (NaN or inf) at edge {j}')
    if n_edges - 1 < MIN_EDGES:
        raise EncoderError(f'{n_edges - 1} distinct edges per cycle (the closing edge not counted); order '
                           f'{ORDERS[-1]:g} needs at least {MIN_EDGES} (2 x {N_ORDERS} + 2)')
    da = np.diff(a, axis=1)
    if (da <= 0).any():
        i, j = np.argwhere(da <= 0)[0]
        raise EncoderError(f'{where(i)}nominal angles must increase: edge {j + 1} ({a[i, j + 1]:g} deg) '
                           f'follows edge {j} ({a[i, j]:g} deg)')
    if (t[:, 0] != 0.0).any():
        i = int(np.flatnonzero(t[:, 0] != 0.0)[0])
        raise EncoderError(f'{where(i)}times are relative to the first edge, so the first must be 0; '
                           f'got {t[i, 0]:g} s')
    dt = np.diff(t, axis=1)
    if (dt <= 0).any():
        i, j = np.argwhere(dt <= 0)[0]
        raise EncoderError(f'{where(i)}edge times must increase: edge {j + 1} ({t[i, j + 1]:.9g} s) '
                           f'follows edge {j} ({t[i, j]:.9g} s)')
    span = a[:, -1] - a[:, 0]
    off = np.abs(span - CYCLE_DEG) > ANGLE_TOL_DEG
    if off.any():
        i = int(np.flatnonzero(off)[0])
        raise EncoderError(f'{where(i)}the cycle spans {span[i]:.9g} deg from the first to the last edge; it must '
                           f'be {CYCLE_DEG:g} (the last edge is the first edge of the next cycle)')
    gap = da.max(axis=1)
    wide = gap > MAX_GAP_DEG
    if wide.any():
        i = int(np.flatnonzero(wide)[0])
        j = int(np.argmax(da[i]))
        raise EncoderError(f'{where(i)}gap of {gap[i]:g} deg between edges {j} and {j + 1} exceeds {MAX_GAP_DEG:g} deg '
                           f'(half a period of order {ORDERS[-1]:g}): the 12th order is not resolved')
    fast = t[:, -1] < 120.0 / MAX_SPEED_RPM
    if fast.any():
        i = int(np.flatnonzero(fast)[0])
        raise EncoderError(f'{where(i)}cycle of {t[i, -1]:g} s is {120.0 / t[i, -1]:g} r/min, above the plausible '
                           f'maximum of {MAX_SPEED_RPM:g} r/min')


@dataclass(frozen=True)
class EncoderCycle:
    """One engine cycle of encoder edges, validated: nominal angles (deg) and times (s), (E,) each."""
    nominal_angle_deg: NDArray
    time_s: NDArray

    def __post_init__(self) -> None:
        a = np.asarray(self.nominal_angle_deg, dtype=float)
        t = np.asarray(self.time_s, dtype=float)
        if a.ndim != 1 or t.ndim != 1:
            raise EncoderError(f'nominal angles and times must be 1-D (edges); got {a.shape} and {t.shape}')
        validate_edges(a[None], t[None])
        object.__setattr__(self, 'nominal_angle_deg', a)
        object.__setattr__(self, 'time_s', t)

    @classmethod
    def from_array(cls, data: ArrayLike) -> 'EncoderCycle':
        """From the topic's (2, E) layout: row 0 nominal angles (deg), row 1 times (s)."""
        try:
            arr = np.asarray(data, dtype=float)
        except (TypeError, ValueError) as exc:
            raise EncoderError(f'encoder cycle is not a numeric array: {exc}') from None
        if arr.ndim != 2 or arr.shape[0] != 2:
            raise EncoderError(f'encoder cycle must be a (2, E) array (row 0 nominal angle in deg, row 1 time '
                               f'in s); got shape {arr.shape}')
        return cls(arr[0], arr[1])

    def as_array(self) -> NDArray:
        """The topic's (2, E) layout."""
        return np.stack([self.nominal_angle_deg, self.time_s])

    @property
    def n_edges(self) -> int:
        """Distinct edges of the cycle (the closing edge, first of the next cycle, not counted)."""
        return self.time_s.size - 1

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1])

    @property
    def speed_rpm(self) -> float:
        """Mean speed over the cycle: 720 deg in ``duration_s``."""
        return 120.0 / self.duration_s

    def orders(self, speed_rate_rpm_per_s: float = 0.0, **kwargs) -> 'MeasuredOrders':
        """``analyse`` of this (validated) cycle: orders 0.5 .. 12 at the encoder's station."""
        return analyse(self.nominal_angle_deg, self.time_s, speed_rate_rpm_per_s, validate=False, **kwargs)


# --------------------------------------------------------------------------- speed rate

def speed_rate_rpm_per_s(duration_s: ArrayLike) -> NDArray:
    """Speed rate (r/min/s) of each of consecutive cycles, from their durations alone.

    Cycle i runs at 120 / T_i r/min, centred at the time sum(T_<i) + T_i / 2 (consecutive
    cycles share their boundary edge); the rate is the derivative of speed over those times
    (second-order central differences, one-sided at the ends; 0 for a single cycle). The
    cycle's own edges cannot give it: over one cycle the parabola of a speed change is
    almost exactly a sum of low orders (0.5, 1, 1.5 ...), and 0.01 deg of tooth-pitch error
    hides the small remainder.
    """
    dur = np.asarray(duration_s, dtype=float)
    if dur.ndim != 1 or not np.all(np.isfinite(dur)) or np.any(dur <= 0):
        raise EncoderError('cycle durations must be a 1-D array of positive finite seconds')
    if dur.size < 2:
        return np.zeros(dur.size)
    centre = np.cumsum(dur) - 0.5 * dur
    return np.gradient(120.0 / dur, centre)


#: cycles without a usable encoder (lost, rejected, absent) across which the speed rate is still
#: differenced with the last good cycle; after a longer gap it restarts at 0
MAX_RATE_GAP_CYCLES = 4


def rate_across(prev_duration_s: ArrayLike, duration_s: ArrayLike, steps: ArrayLike = 1) -> NDArray:
    """Backward difference of the mean speed (r/min/s) between two cycles ``steps`` cycles apart.

    Consecutive cycles (``steps`` 1) are centred (T_j + T_k) / 2 apart. Across ``steps - 1``
    cycles that have no usable encoder, their durations are taken as the mean of the two
    (speed is smooth over a few cycles), so the centres are steps (T_j + T_k) / 2 apart: the
    error is second order in the duration change, far below the jitter's.
    """
    p, d = np.asarray(prev_duration_s, dtype=float), np.asarray(duration_s, dtype=float)
    return (120.0 / d - 120.0 / p) / (0.5 * np.asarray(steps, dtype=float) * (d + p))


class SpeedRateTracker:
    """Live speed rate from the last good cycle: the backward difference of their mean speeds.

    ``rate(duration_s)`` is the rate for a cycle (0 for the first); ``accept(duration_s)`` keeps
    that cycle as the last good one; ``skip(cycles)`` notes cycles without a usable encoder
    (absent, rejected, a pressure rejected in between): the next rate differences across them
    (``rate_across``) while at most ``max_gap_cycles`` were skipped, else restarts at 0. (A
    rate restarted at 0 in a 25 r/min/s run-up leaves a false 0.5th order of about 0.1 deg.)
    ``update(d)`` = ``rate(d)`` then ``accept(d)``; ``reset`` forgets the last good cycle.
    ``rates_across_gaps`` gives the same numbers for a whole run at once.
    """

    def __init__(self, max_gap_cycles: int = MAX_RATE_GAP_CYCLES) -> None:
        if max_gap_cycles < 0:
            raise EncoderError(f'max_gap_cycles must be >= 0, got {max_gap_cycles}')
        self.max_gap_cycles = int(max_gap_cycles)
        self._last: float | None = None
        self._skipped = 0

    def reset(self) -> None:
        self._last = None
        self._skipped = 0

    def skip(self, cycles: int = 1) -> None:
        """``cycles`` engine cycles passed without a usable encoder since the last good one."""
        if cycles < 0:
            raise EncoderError(f'skipped cycles must be >= 0, got {cycles}')
        self._skipped += int(cycles)
        if self._skipped > self.max_gap_cycles:
            self.reset()

    def rate(self, duration_s: float) -> float:
        if not (math.isfinite(duration_s) and duration_s > 0):
            raise EncoderError(f'cycle duration must be positive and finite, got {duration_s}')
        if self._last is None:
            return 0.0
        return float(rate_across(self._last, duration_s, self._skipped + 1))

    def accept(self, duration_s: float) -> None:
        self._last = float(duration_s)
        self._skipped = 0

    def update(self, duration_s: float) -> float:
        r = self.rate(duration_s)
        self.accept(duration_s)
        return r


def rates_across_gaps(position: ArrayLike, duration_s: ArrayLike, usable: ArrayLike,
                      skipped_before: ArrayLike | None = None,
                      max_gap_cycles: int = MAX_RATE_GAP_CYCLES) -> NDArray:
    """The rates ``SpeedRateTracker`` gives K encoder cycles of a run, all at once.

    ``position`` (K,) increasing: each encoder cycle's index among the run's solved cycles;
    ``duration_s`` (K,); ``usable`` (K,) bool: the cycle is a good one to difference with;
    ``skipped_before`` (n_solved,) ints: cycles lost before each solved cycle (pressures
    rejected), None for none. Cycle k takes the last usable cycle j < k, ``steps`` = solved
    cycles from j to k plus the pressures lost between them; 0 without one or when more than
    ``max_gap_cycles`` cycles lie between.
    """
    pos = np.asarray(position, dtype=np.int64)
    dur = np.asarray(duration_s, dtype=float)
    ok = np.asarray(usable, dtype=bool)
    k_all = pos.size
    rates = np.zeros(k_all)
    if k_all < 2:
        return rates
    last = np.where(ok, np.arange(k_all), -1)
    prev = np.empty(k_all, dtype=np.int64)
    prev[0] = -1
    prev[1:] = np.maximum.accumulate(last)[:-1]               # last usable index before k
    has = prev >= 0
    j = np.where(has, prev, 0)
    steps = pos - pos[j]
    if skipped_before is not None:
        lost = np.concatenate([[0], np.cumsum(np.asarray(skipped_before, dtype=np.int64))])   # lost[b]: before b
        steps = steps + lost[pos + 1] - lost[pos[j] + 1]
    has &= (steps >= 1) & (steps - 1 <= max_gap_cycles)
    i = np.flatnonzero(has)
    rates[i] = rate_across(dur[j[i]], dur[i], steps[i])
    return rates


# --------------------------------------------------------------------------- order fit

CHUNK_EDGES = 8000           # edges per block (cycles x E): the (cycles, 49, E) powers stay in cache
LEVINSON_MIN_BATCH = 12      # without scipy's compiled Levinson: from this many systems vectorise


def _powers(z: NDArray) -> NDArray:
    """z^0 .. z^48 for z (B, E): (B, 49, E), by repeated doubling (contiguous products)."""
    p = np.empty((z.shape[0], _N_SUMS, z.shape[1]), dtype=complex)
    p[:, 0] = 1.0
    p[:, 1] = z
    k = 2
    while k < _N_SUMS:
        m = min(k, _N_SUMS - k)
        np.multiply(p[:, :m], (p[:, k - 1] * z)[:, None], out=p[:, k:k + m])      # z^(k..k+m-1)
        k += m
    return p


def solve_hermitian_toeplitz(row: NDArray, rhs: NDArray) -> NDArray:
    """x (B, n) of T x = rhs for B Hermitian Toeplitz matrices T[i, j] = row[j - i] (conj below).

    Levinson recursion: O(n^2) per system instead of the O(n^3) of an LU, and no matrix is
    assembled; stable for positive definite T, which a least-squares normal matrix is.
    scipy's compiled recursion one system at a time is the fastest here; without it, the
    recursion vectorised over the batch (``levinson_batch``).
    """
    n_sys = row.shape[0]
    if _levinson is not None or n_sys < LEVINSON_MIN_BATCH:
        return np.stack([_solve_toeplitz_one(row[i], rhs[i]) for i in range(n_sys)])
    return levinson_batch(row, rhs)


def levinson_batch(row: NDArray, rhs: NDArray) -> NDArray:
    """``solve_hermitian_toeplitz`` by the Levinson recursion vectorised over the batch."""
    n_sys, n = row.shape
    col_rev = np.ascontiguousarray(row.conj()[:, ::-1])      # col_rev[:, n-1-k] = T[k, 0]
    f = np.zeros((n_sys, n), dtype=complex)                   # forward vector of the leading block
    x = np.zeros((n_sys, n), dtype=complex)
    r0 = row[:, 0].real
    f[:, 0] = 1.0 / r0
    x[:, 0] = rhs[:, 0] / r0
    for m in range(1, n):
        lower = col_rev[:, n - 1 - m:n - 1]                   # T[m, 0 .. m-1]
        e_f = np.einsum('bi,bi->b', lower, f[:, :m])
        e_x = np.einsum('bi,bi->b', lower, x[:, :m])
        fm = f[:, :m + 1]
        # Hermitian: the backward vector is the conjugate reverse of the forward one
        f_new = (fm - e_f[:, None] * fm[:, ::-1].conj()) * (1.0 / (1.0 - (e_f.real ** 2 + e_f.imag ** 2)))[:, None]
        f[:, :m + 1] = f_new
        x[:, :m + 1] += (rhs[:, m] - e_x)[:, None] * f_new[:, ::-1].conj()
    return x


def _sums_block(angle_rad: NDArray, y: NDArray, w: NDArray) -> tuple[NDArray, NDArray]:
    """Power sums S_m = sum w z^m (m = 0 .. 48) and Y_m = sum w y z^m (m = 0 .. 24) of a block."""
    n_cyc, n_edges = y.shape
    powers = _powers(np.exp(0.5j * angle_rad)).view(float)               # (B, 49, 2E): re, im interleaved
    wy = w * y
    # real sums of the interleaved parts (a complex matmul is far slower here)
    cols = np.zeros((n_cyc, n_edges, 2, 4))
    cols[:, :, 0, 0], cols[:, :, 1, 1], cols[:, :, 0, 2], cols[:, :, 1, 3] = w, w, wy, wy
    sums = powers @ cols.reshape(n_cyc, 2 * n_edges, 4)                 # (B, 49, 4)
    return sums[..., 0] + 1j * sums[..., 1], sums[:, :N_ORDERS + 1, 2] + 1j * sums[:, :N_ORDERS + 1, 3]


def _solve_toeplitz_one(row: NDArray, rhs: NDArray) -> NDArray:
    """T x = rhs for one Hermitian Toeplitz T[i, j] = row[j - i]: scipy's Levinson (tested equal)."""
    if _levinson is not None:
        return _levinson(np.concatenate((row[:0:-1], row.conj())), rhs)[0]
    return scipy.linalg.solve_toeplitz((row.conj(), row), rhs, check_finite=False)


def _fit_one(angle_rad: NDArray, y: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """``fit_orders`` of one unweighted cycle with as few array operations as possible (live path)."""
    n_edges = y.size
    powers = _powers(np.exp(0.5j * angle_rad)[None])[0].view(float)   # (49, 2E)
    cols = np.zeros((n_edges, 2, 4))
    cols[:, 0, 0] = cols[:, 1, 1] = 1.0
    cols[:, 0, 2] = cols[:, 1, 3] = y
    sums = powers @ cols.reshape(2 * n_edges, 4)                       # (49, 4)
    row = sums[:, 0] + 1j * sums[:, 1]
    ys = sums[:N_ORDERS + 1, 2] + 1j * sums[:N_ORDERS + 1, 3]
    rhs = np.concatenate([ys[::-1], ys[1:].conj()])
    u = _solve_toeplitz_one(row, rhs)
    rss = float(y @ y) - float(np.vdot(u, rhs).real)
    return (2.0 * u[None, N_ORDERS + 1:], np.array([u[N_ORDERS].real]),
            np.array([math.sqrt(max(rss, 0.0) / n_edges)]))


def fit_orders(angle_rad: NDArray, y: NDArray, weight: NDArray | None = None) -> tuple[NDArray, NDArray, NDArray]:
    """Least squares of samples y (B, E) at angles phi (B, E) on c + sum_n Re(X_n e^{i k_n phi}).

    Returns (X (B, 24) complex, c (B,), rms residual (B,)), all in the unit of y. ``weight``
    (B, E) of 0 or 1 masks padded samples.

    With z = e^{i phi / 2} the model is sum_{j=-24..24} U_j z^j, U_0 = c, U_n = X_n / 2,
    U_-n = conj(U_n); its normal equations are T U = b with the Hermitian Toeplitz matrix
    T[n, j] = S_(j-n) of the power sums S_m = sum_k z_k^m and b_n = sum_k y_k z_k^-n. The sums
    cost O(E x 49) (module doc, step 4), the Levinson solve O(49^2).
    """
    if weight is None and y.shape[0] == 1:
        return _fit_one(angle_rad[0], y[0])
    w = np.ones_like(y) if weight is None else np.asarray(weight, dtype=float)
    n = y.shape[0]
    s = np.empty((n, _N_SUMS), dtype=complex)
    ys = np.empty((n, N_ORDERS + 1), dtype=complex)
    chunk = max(1, CHUNK_EDGES // y.shape[1])
    for i in range(0, n, chunk):
        sl = slice(i, i + chunk)
        s[sl], ys[sl] = _sums_block(angle_rad[sl], y[sl], w[sl])
    rhs = np.concatenate([ys[:, ::-1], ys[:, 1:].conj()], axis=1)        # b_n, n = -24 .. 24
    u = solve_hermitian_toeplitz(s, rhs)
    rss = np.einsum('be,be->b', w * y, y) - np.einsum('bk,bk->b', u.conj(), rhs).real
    rms = np.sqrt(np.clip(rss, 0.0, None) / w.sum(axis=-1))
    return 2.0 * u[:, N_ORDERS + 1:], u[:, N_ORDERS].real, rms


@dataclass(frozen=True)
class MeasuredOrders:
    """Orders 0.5 .. 12 of B cycles at the encoder's station (absolute angle)."""
    speed_rpm: NDArray               # (B,) mean speed, 720 deg / duration
    duration_s: NDArray              # (B,)
    speed_rate_rpm_per_s: NDArray    # (B,) the rate the mean rotation was taken with
    phasor_rad: NDArray              # (B, 24) complex: theta = sum Re(X e^{i k phi})
    residual_rms_deg: NDArray        # (B,) edges against the fitted orders: pitch error, jitter, orders > 12
    peak_deviation_deg: NDArray      # (B,) max |theta| over the edges

    orders = ORDERS

    @property
    def amplitude_deg(self) -> NDArray:
        """Zero-to-peak order amplitudes (B, 24)."""
        return np.degrees(np.abs(self.phasor_rad))

    @property
    def phase_deg(self) -> NDArray:
        """theta(phi) = sum A cos(k phi + phase), phi from cylinder 1's firing TDC: (B, 24)."""
        return np.degrees(np.angle(self.phasor_rad))

    def __len__(self) -> int:
        return self.speed_rpm.shape[0]


def analyse(nominal_angle_deg: ArrayLike, time_s: ArrayLike, speed_rate_rpm_per_s: ArrayLike = 0.0, *,
            weight: NDArray | None = None, validate: bool = True,
            max_vibration_deg: float | None = DEFAULT_MAX_VIBRATION_DEG,
            max_residual_deg: float | None = DEFAULT_MAX_RESIDUAL_DEG,
            pitch: 'PitchCompensation | None' = None) -> MeasuredOrders:
    """Orders of B cycles: angles (E,) shared by all cycles (one wheel) or (B, E), times (B, E) or (E,).

    ``speed_rate_rpm_per_s`` (scalar or (B,)): the speed change inside each cycle, from
    consecutive cycles (``speed_rate_rpm_per_s()`` offline, ``SpeedRateTracker`` live).
    ``weight`` (B, E) of 0/1 marks padded edges (``analyse_cycles`` pads cycles of different
    wheels); with padding, pass ``validate=False`` and validate the cycles beforehand.
    ``max_vibration_deg``, ``max_residual_deg``: a cycle whose edges deviate more from the mean
    rotation, or scatter more about the fitted orders (pitch error and jitter leave about
    0.002 deg rms, a tooth missed but still listed 0.4 deg), is not a vibration but times that
    do not belong to the angles (a missed tooth, another wheel): EncoderError naming the cycle.
    ``pitch``: the wheel's learned tooth-pitch errors, added to the nominal angles.
    """
    t = np.asarray(time_s, dtype=float)
    t = t[None] if t.ndim == 1 else t
    a = np.asarray(nominal_angle_deg, dtype=float)
    if a.ndim == 1 and t.ndim == 2 and a.shape[0] == t.shape[1]:
        a = a[None] if t.shape[0] == 1 else np.broadcast_to(a, t.shape)
    if a.shape != t.shape:
        raise EncoderError(f'angles and times must have the same shape (cycles, edges); got {a.shape} and {t.shape}')
    if validate:
        validate_edges(a, t)
    n_cycles = t.shape[0]
    if n_cycles == 1 and weight is None and np.ndim(speed_rate_rpm_per_s) == 0:
        return _analyse_one(a[0], t[0], float(speed_rate_rpm_per_s), pitch, max_vibration_deg, max_residual_deg)
    rate = np.asarray(speed_rate_rpm_per_s, dtype=float)
    rate = np.full(n_cycles, float(rate)) if rate.ndim == 0 else np.broadcast_to(rate, (n_cycles,))
    if not np.all(np.isfinite(rate)):
        raise EncoderError('speed rate is not finite (NaN or inf)')
    if weight is None:
        duration = t[:, -1]
        last = t.shape[1] - 1
    else:
        last_idx = weight.shape[1] - np.argmax(weight[:, ::-1] > 0, axis=1) - 1       # closing edge
        duration = t[np.arange(n_cycles), last_idx]
    alpha = rate * RPM_TO_RAD_S                                              # rad/s^2
    w0 = 4.0 * math.pi / duration - 0.5 * alpha * duration                   # rad/s at the first edge
    u = t * (w0[:, None] + 0.5 * alpha[:, None] * t)                          # mean rotation since edge 0
    a_rad = np.radians(a if pitch is None else pitch.true_angle_deg(a))
    phi = a_rad[:, :1] + u
    y = (a_rad - a_rad[:, :1]) - u
    # the closing edge repeats edge 0 (one period later): leave it out of the fit
    if weight is None:
        phi, y, fit_w = phi[:, :last], y[:, :last], None
    else:
        fit_w = weight.astype(float).copy()
        fit_w[np.arange(n_cycles), last_idx] = 0.0
    x0, c, rms = fit_orders(phi, y, fit_w)
    phasor = x0 * np.exp(-1j * np.outer(c, ORDERS))
    dev = np.abs(y - c[:, None]) if fit_w is None else np.abs(y - c[:, None]) * fit_w
    peak = np.degrees(dev.max(axis=1))
    resid = np.degrees(rms)
    _check_plausible(peak, resid, max_vibration_deg, max_residual_deg)
    return MeasuredOrders(120.0 / duration, duration, rate.copy(), phasor, resid, peak)


def _check_plausible(peak: NDArray, resid: NDArray, max_vibration_deg: float | None,
                     max_residual_deg: float | None) -> None:
    for value, limit, what in ((peak, max_vibration_deg, 'deviate'), (resid, max_residual_deg, 'scatter (rms)')):
        if limit is not None and (value > limit).any():
            i = int(np.flatnonzero(value > limit)[0])
            raise EncoderError(f'{"cycle %d: " % i if value.size > 1 else ""}edges {what} {value[i]:.3g} deg '
                               f'{"from the mean rotation" if what == "deviate" else "about orders 0.5 .. 12"} '
                               f'(limit {limit:g} deg): the times do not follow the nominal angles (a missed tooth '
                               f'still listed, another wheel)')


def _analyse_one(a: NDArray, t: NDArray, rate: float, pitch: 'PitchCompensation | None',
                 max_vibration_deg: float | None, max_residual_deg: float | None) -> MeasuredOrders:
    """``analyse`` of one validated cycle, (E,) angles and times, in scalar arithmetic where it can."""
    if not math.isfinite(rate):
        raise EncoderError('speed rate is not finite (NaN or inf)')
    duration = float(t[-1])
    alpha = rate * RPM_TO_RAD_S
    w0 = 4.0 * math.pi / duration - 0.5 * alpha * duration
    tt = t[:-1]                                          # the closing edge repeats edge 0
    u = tt * (w0 + 0.5 * alpha * tt)
    a_rad = (a[:-1] if pitch is None else pitch.true_angle_deg(a[:-1])) * (math.pi / 180.0)
    a0 = float(a_rad[0])
    y = a_rad - (a0 + u)
    x0, c, rms = _fit_one(u + a0, y)
    phasor = x0 * np.exp(-1j * c[0] * ORDERS)
    peak = np.array([math.degrees(float(np.abs(y - c[0]).max()))])
    resid = np.degrees(rms)
    _check_plausible(peak, resid, max_vibration_deg, max_residual_deg)
    return MeasuredOrders(np.array([120.0 / duration]), np.array([duration]), np.array([rate]), phasor, resid, peak)


def analyse_cycles(cycles: Sequence[EncoderCycle], speed_rate_rpm_per_s: ArrayLike | None = None,
                   **kwargs) -> MeasuredOrders:
    """Orders of validated cycles of any wheels, in one batch (shorter cycles padded).

    ``speed_rate_rpm_per_s`` None: the cycles are taken as consecutive and the rate comes from
    their durations (``speed_rate_rpm_per_s()``).
    """
    if not cycles:
        raise EncoderError('no encoder cycle given (empty batch)')
    sizes = np.array([c.time_s.size for c in cycles])
    if speed_rate_rpm_per_s is None:
        speed_rate_rpm_per_s = speed_rate_rpm_per_s_of(cycles)
    if np.all(sizes == sizes[0]):
        a = np.stack([c.nominal_angle_deg for c in cycles])
        t = np.stack([c.time_s for c in cycles])
        return analyse(a, t, speed_rate_rpm_per_s, validate=False, **kwargs)
    n = int(sizes.max())
    a = np.empty((len(cycles), n))
    t = np.empty((len(cycles), n))
    w = np.zeros((len(cycles), n))
    for i, c in enumerate(cycles):                    # padding only; the analysis is one batch
        m = c.time_s.size
        a[i, :m], t[i, :m], w[i, :m] = c.nominal_angle_deg, c.time_s, 1.0
        a[i, m:], t[i, m:] = c.nominal_angle_deg[-1], c.time_s[-1]
    return analyse(a, t, speed_rate_rpm_per_s, weight=w, validate=False, **kwargs)


def speed_rate_rpm_per_s_of(cycles: Sequence[EncoderCycle]) -> NDArray:
    """``speed_rate_rpm_per_s`` of consecutive validated cycles."""
    return speed_rate_rpm_per_s(np.array([c.duration_s for c in cycles]))


# --------------------------------------------------------------------------- tooth-pitch compensation

PITCH_KEY_DEG = 1e-6          # nominal angles equal modulo 360 within this are the same edge


@dataclass(frozen=True)
class PitchCompensation:
    """Fixed tooth-pitch errors of a wheel, by nominal edge angle modulo 360 deg.

    A pitch error is the same at every revolution, so it lands on integer orders only, where it
    is indistinguishable, in one run, from an engine's order-synchronous vibration (about
    2 sigma / sqrt(teeth) per order: 0.0026 deg for 0.01 deg rms on a 60-2 wheel). It is
    therefore learned from a calibration run whose vibration is known (``learn``): the wheel
    spun without vibration (bench spindle, engine turned slowly), or with a reference's
    phasors; time-synchronous averaging per edge (Resor, Trethewey and Maynard 2005) takes the
    jitter down by the square root of the cycles averaged.
    """
    angle_mod360_deg: NDArray        # (P,) sorted
    error_deg: NDArray               # (P,) true edge angle - nominal
    cycles: int = 0                  # calibration cycles averaged
    std_error_deg: NDArray | None = None   # (P,) standard error of each edge's mean (None: not known)

    @property
    def edges_per_revolution(self) -> int:
        return int(self.angle_mod360_deg.size)

    def _lookup(self, nominal_angle_deg: NDArray) -> tuple[NDArray, NDArray]:
        """Table index of each angle and its distance (deg) from that entry's key (modulo 360)."""
        key = np.mod(nominal_angle_deg, 360.0)
        i = np.clip(np.searchsorted(self.angle_mod360_deg, key), 1, self.angle_mod360_deg.size - 1)
        lo, hi = self.angle_mod360_deg[i - 1], self.angle_mod360_deg[i]
        i = np.where(np.abs(key - lo) <= np.abs(key - hi), i - 1, i)
        miss = np.abs(self.angle_mod360_deg[i] - key)
        # the first entry seen from just below 360 deg
        wrap = np.abs(self.angle_mod360_deg[0] + 360.0 - key)
        i = np.where(wrap < miss, 0, i)
        return i, np.minimum(miss, wrap)

    def wheel_problem(self, nominal_angle_deg: NDArray) -> list[str]:
        """Per cycle (rows of (B, E) angles, the closing edge included) why this table does not
        fit its wheel ('' where it does): each revolution must have exactly the table's edges.

        A table of another wheel is refused here, not silently applied: a 360-edge table covers
        every edge of a 60-2 wheel by key, but not by count.
        """
        a = np.atleast_2d(np.asarray(nominal_angle_deg, dtype=float))
        per_rev = (a.shape[1] - 1) / 2.0
        _, miss = self._lookup(a[:, :-1])
        bad = (miss > PITCH_KEY_DEG).any(axis=1)
        out = []
        for b in range(a.shape[0]):
            if per_rev != self.edges_per_revolution:
                out.append(f'the wheel calibration was learned on a wheel of {self.edges_per_revolution} edges per '
                           f'revolution; this cycle has {a.shape[1] - 1} edges ({per_rev:g} per revolution): '
                           f'another wheel')
            elif bad[b]:
                j = int(np.argmax(miss[b]))
                out.append(f'edge at {a[b, j]:g} deg is not in the wheel calibration (its edges sit elsewhere: '
                           f'learned on another wheel, or with another angle offset)')
            else:
                out.append('')
        return out

    def true_angle_deg(self, nominal_angle_deg: NDArray) -> NDArray:
        """Nominal angles + their learned pitch errors; EncoderError for an edge not in the table."""
        i, miss = self._lookup(nominal_angle_deg)
        if (miss > PITCH_KEY_DEG).any():
            bad = nominal_angle_deg[np.unravel_index(int(np.argmax(miss)), miss.shape)]
            raise EncoderError(f'edge at {bad:g} deg is not in the pitch compensation table '
                               f'(learned on another wheel?)')
        return nominal_angle_deg + self.error_deg[i]

    @classmethod
    def learn(cls, nominal_angle_deg: ArrayLike, time_s: ArrayLike, speed_rate_rpm_per_s: ArrayLike = 0.0,
              known_phasor_rad: ArrayLike | None = None) -> 'PitchCompensation':
        """Average, per edge, the deviation from the mean rotation less the known vibration.

        Angles (E,) or (B, E) and times (B, E) of calibration cycles, validated;
        ``known_phasor_rad`` (B, 24) or (24,) the vibration during the run (None: none).
        """
        t = np.atleast_2d(np.asarray(time_s, dtype=float))
        a = np.broadcast_to(np.asarray(nominal_angle_deg, dtype=float), t.shape)
        validate_edges(a, t)
        n_cycles = t.shape[0]
        rate = np.broadcast_to(np.asarray(speed_rate_rpm_per_s, dtype=float), (n_cycles,))
        alpha = rate * RPM_TO_RAD_S
        duration = t[:, -1]
        u = t * ((4.0 * math.pi / duration - 0.5 * alpha * duration)[:, None] + 0.5 * alpha[:, None] * t)
        a_rad = np.radians(a)
        y = ((a_rad - a_rad[:, :1]) - u)[:, :-1]                  # theta - e + constant, closing edge out
        if known_phasor_rad is not None:
            x = np.broadcast_to(np.asarray(known_phasor_rad, dtype=complex), (n_cycles, N_ORDERS))
            phi = a_rad[:, :1] + u[:, :-1]
            # the known vibration at the edges (its constant phase offset is a second-order effect)
            y = y - (np.exp(1j * phi[..., None] * ORDERS) * x[:, None, :]).real.sum(-1)
        dev = -np.degrees(y - y.mean(axis=1, keepdims=True))     # e - its mean over the cycle
        keys = np.round(np.mod(a[:, :-1], 360.0) / PITCH_KEY_DEG).astype(np.int64)
        keys = np.where(keys == round(360.0 / PITCH_KEY_DEG), 0, keys)   # 360 - a rounding = 0
        uniq, inv = np.unique(keys, return_inverse=True)
        inv = inv.ravel()
        count = np.bincount(inv)
        err = np.bincount(inv, weights=dev.ravel()) / count
        # each edge's samples (two per cycle) scatter by jitter and by the cycle's unknown
        # vibration; the standard error of their mean (NaN with a single sample)
        scatter = np.bincount(inv, weights=(dev.ravel() - err[inv]) ** 2)
        with np.errstate(invalid='ignore', divide='ignore'):
            std = np.sqrt(scatter / (count - 1) / count)
        return cls(uniq * PITCH_KEY_DEG, err - err.mean(), n_cycles, std)
