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
   e^{i phi_k / 2} (products of two harmonics are harmonics of order sum and difference), and
   the right side from 25 sums of y z^m. All of them come out of one real matrix product of 11
   rows of powers z^(7q) (and y z^(7q)) against 14 rows conj(z^r), i conj(z^r): one sine and
   cosine per edge, a dozen array products, the rest BLAS (comment at ``_sums``). The real normal
   equations are solved by Cholesky, whose pivots also estimate their condition number; an
   ill-conditioned cycle (edges clustered, so that the basis nearly loses rank) is fitted by
   an SVD of the explicit basis instead. A cycle costs O(E x 154) plus one 49 x 49 Cholesky.
   The live path (``cycle_orders_deg``: one cycle, as ``MeasuredChannel.process`` calls it)
   works in degrees and leaves out two constants the fit does not need (see there), and writes
   every array operation into this thread's buffers for the cycle's edge count, their views
   prepared once (``_OneCycle``): about 25 array operations and one LAPACK call. Where its time
   goes (60-2 wheel, 116 edges, 41 us of CPU on a busy machine, 52 before the buffers and the
   pivots' condition check): the Cholesky 11 us (LAPACK's arithmetic at n = 49: the
   factorisation alone 9), the sines, powers and product 10, the table gathers 4, the rest
   small array operations at 0.3 .. 1 us each. Not faster at n = 49 (measured): LAPACK's packed, band,
   LU and LDL^T solvers (11 .. 49 us), scipy's Levinson on the Hermitian Toeplitz form of the
   same equations (11 us and more), the powers by ``ufunc.accumulate`` (22 us) or by a sine of
   each (7 ns per value), the sums by a complex product (6 us against 2.5). Solving instead
   against a cached factor does not pay either. Of the wheel's nominal, uniformly rotating
   geometry: at a resonance (1.2 deg of 6th order) the two normal matrices differ by 6 .. 15 %
   (||I - N_nom^-1 N||, measured on the four wheels), so iterative refinement needs about ten
   steps of two 49 x 49 products for 1e-10, more than the Cholesky. Of the previous cycle's
   (the same wheel, the vibration of a moment ago): on the 'none' run-up (60-2, 918 cycles, 2 %
   cycle-to-cycle scatter of the cylinder pressures) consecutive cycles' matrices differ by
   median 1.7e-2, p99 0.11, at most 0.15, still 3 .. 6 steps for 1e-7 deg (about 3 us a step:
   two products and their small vector operations), as much as the Cholesky.

On an evenly spaced wheel (the 360-tooth wheel; a gapless zebra tape) and on a wheel whose gap
costs the fixed fit at most 6 % more noise (a zebra tape with its butt joint) steps 3 and 4 are
replaced by a fixed-geometry estimator (module comment at ``G_HARMONICS``): y' is fitted as a function G
of the edge angle by the wheel's cached pseudo-inverse (one matrix-vector product per cycle,
one matrix product per batch) and G is inverted to the mean rotation by the Lagrange-Buermann
series on a grid (a few fixed matrix products): 35 us instead of 77 for 720 edges, within
1.3e-4 deg of the least squares at 1.2 deg of 6th order with every disturbance (zebra 90: 5e-4
deg, the same p99 error against the truth). On 60-2 and 36-1 the least squares stays (there the
fixed fit doubles the noise, or has fewer edges than unknowns; a per-wheel number of harmonics
does not pay: table at ``G_HARMONICS``);
it is also the fallback of a cycle whose series does not converge. ``cycle_orders_deg`` (live)
and ``analyse`` (batch) make the same choice, so the live and offline numbers are the same.

Fixed tooth-pitch errors land on integer orders (about 2 sigma / sqrt(teeth) each, 0.0026 deg
for 0.01 deg rms on a 60-2 wheel); ``PitchCompensation`` learns them from a calibration run and
removes that floor. ``SpeedRateTracker`` gives the live path its speed rate.

Convention (as the model's ``Results``): theta(phi) = sum_n A_n cos(k_n phi + phase_n), phi the
crank angle from cylinder 1's firing TDC, theta the absolute angle as a pickup measures it;
``phasor_rad`` = A e^{i phase}.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Sequence

import numpy as np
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

_SCIPY: tuple | None = None        # (LAPACK dposv, scipy's compiled Levinson or None, dpotrs): ``load_scipy``


def load_scipy() -> tuple:
    """scipy's LAPACK ``dposv``, its compiled Levinson without the argument checks (a third of
    a cycle's time; None if scipy moved it) and LAPACK's ``dpotrs``, imported at the first use:
    ``tva analyze`` of a bag without an encoder does not pay the import of scipy.linalg (0.2 ..
    0.4 s). The live node loads them at its start."""
    global _SCIPY
    if _SCIPY is None:
        import scipy.linalg
        try:
            from scipy.linalg._solve_toeplitz import levinson
        except ImportError:         # pragma: no cover - a scipy that moved it: the public function
            levinson = None
        posv, potrs = scipy.linalg.get_lapack_funcs(('posv', 'potrs'), dtype=np.float64)
        _SCIPY = (posv, levinson, potrs)
    return _SCIPY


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
    if a.ndim == 2 and t.shape == a.shape and a.shape[1] - 1 >= MIN_EDGES and _plainly_valid(a, t):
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


def _plainly_valid(a: NDArray, t: NDArray) -> bool:
    """True when cycles (B, E) meet every rule of ``validate_edges``, in five array operations
    (the common case; NaN fails every comparison, so it falls through to the checks that name
    the problem)."""
    da = a[:, 1:] - a[:, :-1]
    dt = t[:, 1:] - t[:, :-1]
    if not (_MIN(da, axis=None) > 0 and _MIN(dt, axis=None) > 0 and _MAX(da, axis=None) <= MAX_GAP_DEG):
        return False
    if a.shape[0] == 1:                       # one cycle: its first and last edges as scalars
        t0, t_end, span = float(t[0, 0]), float(t[0, -1]), float(a[0, -1] - a[0, 0])
        return (t0 == 0.0 and abs(span - CYCLE_DEG) <= ANGLE_TOL_DEG
                and 120.0 / MAX_SPEED_RPM <= t_end < math.inf)
    return bool(not t[:, 0].any() and np.abs(a[:, -1] - a[:, 0] - CYCLE_DEG).max() <= ANGLE_TOL_DEG
                and 120.0 / MAX_SPEED_RPM <= t[:, -1].min() and t[:, -1].max() < math.inf)


_MIN, _MAX, _ADD = np.minimum.reduce, np.maximum.reduce, np.add.reduce


#: angle rows (their bytes) of messages found valid by ``EncoderCycle.from_array``: increasing, no
#: step above ``MAX_GAP_DEG``, spanning 720 deg (a wheel's nominal angles repeat every cycle)
_VALID_ANGLE_ROWS: set[bytes] = set()
VALID_ANGLE_ROWS_KEPT = 64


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
        if arr.shape[1] - 1 >= MIN_EDGES:
            # the common case: a wheel's angle row repeats cycle after cycle, so a row seen valid
            # (``_VALID_ANGLE_ROWS``, by its bytes) leaves the time row's rules alone, in one
            # subtraction and one reduction; else both rows' steps in one subtraction, every rule
            # in two reductions and four Python floats
            key = arr[0].tobytes()
            if key in _VALID_ANGLE_ROWS:
                t = arr[1]
                angles_ok = _MIN(t[1:] - t[:-1], None) > 0.0
            else:
                d = arr[:, 1:] - arr[:, :-1]
                angles_ok = (_MIN(d, None) > 0.0 and _MAX(d[0], None) <= MAX_GAP_DEG
                             and abs(arr.item(0, -1) - arr.item(0, 0) - CYCLE_DEG) <= ANGLE_TOL_DEG)
            if angles_ok and arr.item(1, 0) == 0.0 and 120.0 / MAX_SPEED_RPM <= arr.item(1, -1) < math.inf:
                if len(_VALID_ANGLE_ROWS) >= VALID_ANGLE_ROWS_KEPT:
                    _VALID_ANGLE_ROWS.clear()
                _VALID_ANGLE_ROWS.add(key)
                cycle = object.__new__(cls)                 # valid: no second pass of validate_edges
                object.__setattr__(cycle, 'nominal_angle_deg', arr[0])
                object.__setattr__(cycle, 'time_s', arr[1])
                return cycle
        return cls(arr[0], arr[1])                         # validate_edges names the problem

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
        last = self._last                   # ``rate_across`` in float arithmetic: the same numbers
        return (120.0 / duration_s - 120.0 / last) / (0.5 * float(self._skipped + 1) * (duration_s + last))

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
#
# The basis in half-angle harmonics: h = phi / 2, c_j = cos(j h), s_j = -sin(j h) for j = 1 .. 24
# (order j / 2), then f_0 = 1; unknowns x = [a_1, b_1, a_2, b_2 .. a_24, b_24, a_0], theta =
# sum a_j c_j + b_j s_j + a_0, so that X_j = a_j - i (-b_j) read as complex is x[:48] viewed as
# complex (no reordering after the solve) and c = a_0. The normal matrix N comes from the power
# sums S_m = sum_k w_k z_k^m = C_m + i D_m, z = e^{i h}, m = 0 .. 48 (products of two harmonics
# are harmonics of their sum and difference): 2 <c_i, c_j> = C_(i-j) + C_(i+j), 2 <s_i, s_j> =
# C_(i-j) - C_(i+j), 2 <c_i, s_j> = D_(i-j) - D_(i+j) (c_0 = f_0, D_(-m) = -D_m), and the right
# side from Y_m = sum w y z^m, m = 0 .. 24: <c_j, y> = Re Y_j, <s_j, y> = -Im Y_j. All 49 + 25
# sums of a cycle come out of ONE real matrix product: with m = 7 q + r (q, r = 0 .. 6), z^m =
# z^(7q) z^r, so the 7 rows z^(7q) and 4 rows y z^(7q) (complex, read as interleaved real and
# imaginary parts) against the 7 rows conj(z^r) and 7 rows i conj(z^r) give the real and
# imaginary part of every sum: 14 rows of powers per edge (repeated doubling) instead of 49, one
# sine and cosine per edge, the rest BLAS (OpenBLAS's real product of the interleaved parts takes
# half the time of its complex product of the same sums, zgemm, measured at 116 and 720 edges).

_SPLIT = 7                        # m = 7 q + r
_LEFT_ROWS = _SPLIT + 4           # z^(7q), q = 0 .. 6, then y z^(7q), q = 0 .. 3 (Y_0 .. Y_27)
_RIGHT_ROWS = 2 * _SPLIT          # conj(z^r), then i conj(z^r), r = 0 .. 6
_PRODUCT = _LEFT_ROWS * _RIGHT_ROWS
_CONST = _N_SUMS - 1              # the constant's place among the unknowns (last)
CHUNK_EDGES = 4000                # cycles x edges per block of a batch: its powers (1.6 MB) stay in cache
LEVINSON_MIN_BATCH = 12           # without scipy's compiled Levinson: from this many systems vectorise
#: the fit falls back to an orthogonal factorisation of the explicit basis (``_fit_lstsq``) when
#: the normal matrix's estimated condition number is above this (``_condition_ok``): the normal
#: equations lose about cond x 1e-16 of relative accuracy. On 3000 random, clustered and
#: jittered sample sets the probes' estimate was at least 1 % of the true condition number
#: (median 65 %; 6.5 % at least on 2459 others), so this limit keeps the true one below about
#: 1e7 (accuracy 1e-9); issue 11's four wheels have 2 .. 7 (estimated about 100, the norm taken
#: from above).
MAX_NORMAL_CONDITION = 1e5
#: ... a cycle whose Cholesky pivots alone estimate it within this share of that limit is
#: accepted without the probes: that estimate was at least 0.059 % of the true condition
#: number on 2459 such sets (median 240 %), so what it accepts is below about 1.7e6
#: (``_condition_ok``)
PIVOT_SHARE = 0.01
#: the estimate's probes: two fixed random unit vectors
_PROBES = np.random.default_rng(20261216).normal(size=(_N_SUMS, 2))
_PROBES = np.asfortranarray(_PROBES / np.linalg.norm(_PROBES, axis=0))
_RAD_TO_DEG = 180.0 / math.pi
_MINUS_HALF_DEG_TO_RAD = -math.pi / 360.0    # deg of crank angle -> rad of minus the half angle h


def _sum_position(m: NDArray, imag: bool | NDArray, y: bool = False) -> NDArray:
    """Position of Re S_m (Im with ``imag``; Y_m with ``y``) in the flattened (11, 14) product."""
    q, r = np.divmod(m, _SPLIT)
    return (q + (_SPLIT if y else 0)) * _RIGHT_ROWS + r + np.where(imag, _SPLIT, 0)


def _normal_tables() -> tuple[NDArray, NDArray, NDArray]:
    """Index tables I1, I2 (49, 49), IB (49,): 2 N = P[I1] + P[I2] and b = P[IB] for
    P = [M.ravel(), -M.ravel()], M the (11, 14) product of ``_sums`` (module comment above)."""
    harmonic = np.append(np.repeat(np.arange(1, N_ORDERS + 1), 2), 0)      # c_1 s_1 .. c_24 s_24 f_0
    sine = np.append(np.tile([False, True], N_ORDERS), False)
    i, j = harmonic[:, None], harmonic[None, :]
    si, sj = sine[:, None], sine[None, :]
    mixed = si != sj
    # first term: C_|i-j| (same kind) or D_(i-j) on a cosine row, D_(j-i) on a sine row, D_(-m) =
    # -D_m (D_0 is exactly 0: the imaginary part of w x 1); second: +C_(i+j) (cosines),
    # -C_(i+j) (sines), -D_(i+j) (mixed)
    first = _sum_position(np.abs(i - j), mixed) + np.where(mixed & (np.where(si, j - i, i - j) < 0), _PRODUCT, 0)
    second = _sum_position(i + j, mixed) + np.where(mixed | si, _PRODUCT, 0)
    rhs = _sum_position(harmonic, sine, y=True) + np.where(sine, _PRODUCT, 0)
    return first, second, rhs


_I1, _I2, _IB = _normal_tables()


def _sums(angle_rad: NDArray, y: NDArray, w: NDArray | None) -> NDArray:
    """The (B, 11 x 14) products of power sums (module comment above) of cycles (B, E): angles phi
    (rad), samples y, weights w (None: all 1)."""
    n_cyc, n_edges = y.shape
    right, left = _work_rows(n_cyc, n_edges)
    rv = right.view(float)                                       # (B, 14, 2E): re, im interleaved
    g = angle_rad * -0.5                                          # conj(z) = e^{-i phi / 2}
    np.cos(g, out=rv[:, 1, 0::2])
    np.sin(g, out=rv[:, 1, 1::2])
    np.multiply(right[:, 1], right[:, 1], out=right[:, 2])
    np.multiply(right[:, 1:3], right[:, 2:3], out=right[:, 3:5])
    np.multiply(right[:, 1:3], right[:, 4:5], out=right[:, 5:7])
    np.multiply(right[:, 1:_SPLIT], 1j, out=right[:, _SPLIT + 1:])
    np.multiply(right[:, 6], right[:, 1], out=left[:, 1])        # conj(z)^7
    np.conjugate(left[:, 1], out=left[:, 1])                      # z^7
    np.multiply(left[:, 1], left[:, 1], out=left[:, 2])
    np.multiply(left[:, 1:3], left[:, 2:3], out=left[:, 3:5])
    np.multiply(left[:, 1:3], left[:, 4:5], out=left[:, 5:7])
    if w is not None:
        left[:, 1:_SPLIT] *= w[:, None]
        left[:, 0] = w
    try:
        np.multiply(left[:, :4], y[:, None], out=left[:, _SPLIT:])
        lv = left.view(float)
        if n_cyc == 1:
            return (lv[0] @ rv[0].T).reshape(1, _PRODUCT)
        return (lv @ rv.transpose(0, 2, 1)).reshape(n_cyc, _PRODUCT)
    finally:
        if w is not None:
            left[:, 0] = 1.0                                      # the reused rows' constant again


_work = threading.local()          # per thread: the power rows of the fit, by block shape
_WORK_SHAPES = 8                   # block shapes kept per thread (missed teeth change the size)


def _work_rows(n_cyc: int, n_edges: int) -> tuple[NDArray, NDArray]:
    """This thread's (B, 14, E) and (B, 11, E) complex rows for ``_sums``, their constant rows set
    (z^0 = 1, i z^0 = i): reused, so that a cycle allocates (and the kernel maps) no new pages."""
    rows = getattr(_work, 'rows', None)
    if rows is None:
        rows = _work.rows = {}
    got = rows.get((n_cyc, n_edges))
    if got is None:
        if len(rows) >= _WORK_SHAPES:
            rows.clear()
        right = np.empty((n_cyc, _RIGHT_ROWS, n_edges), dtype=complex)
        left = np.empty((n_cyc, _LEFT_ROWS, n_edges), dtype=complex)
        right[:, 0], right[:, _SPLIT], left[:, 0] = 1.0, 1j, 1.0
        got = rows[(n_cyc, n_edges)] = (right, left)
    return got


class _OneCycle:
    """One thread's buffers and prepared views for the fit of one unweighted cycle of E edges
    (the live path, ``cycle_orders_deg``; ``fit_orders`` of a single cycle): the power rows of
    ``_sums``, the product and its negation, the normal matrix, the right side, and the cycle's
    mean rotation and samples. Every array operation of a cycle writes into
    them (positional ``out``, views prepared once), so that a cycle allocates almost nothing
    and pays no slicing: the same arithmetic as ``_sums`` and ``fit_orders``, in about 25 array
    operations and one LAPACK call."""

    def __init__(self, n_edges: int) -> None:
        right = np.empty((_RIGHT_ROWS, n_edges), dtype=complex)
        left = np.empty((_LEFT_ROWS, n_edges), dtype=complex)
        right[0], right[_SPLIT], left[0] = 1.0, 1j, 1.0
        rv = right.view(float)
        self.cos_out, self.sin_out = rv[1, 0::2], rv[1, 1::2]
        self.r1, self.r2, self.r4, self.r6 = right[1], right[2], right[4], right[6]
        self.r12, self.r34, self.r56 = right[1:3], right[3:5], right[5:7]
        self.r16, self.ir16 = right[1:_SPLIT], right[_SPLIT + 1:]
        self.l1, self.l2, self.l4 = left[1], left[2], left[4]
        self.l12, self.l34, self.l56 = left[1:3], left[3:5], left[5:7]
        self.l03, self.ly = left[:4], left[_SPLIT:]
        self.lv, self.rv_t = left.view(float), rv.T
        self.p = np.empty(2 * _PRODUCT)                 # the product's sums, then their negatives
        self.m = self.p[:_PRODUCT].reshape(_LEFT_ROWS, _RIGHT_ROWS)
        self.p_lo, self.p_hi = self.p[:_PRODUCT], self.p[_PRODUCT:]
        self.n2, self.n2b = np.empty((_N_SUMS, _N_SUMS)), np.empty((_N_SUMS, _N_SUMS))
        self.n2_t = self.n2.T                           # symmetric: its transpose is LAPACK's order
        self.b = np.empty(_N_SUMS)                      # the right side
        self.u, self.y = np.empty(n_edges), np.empty(n_edges)
        self.total_w = float(n_edges)

    def fit(self, minus_half_angle_rad: NDArray, y: NDArray) -> tuple[NDArray, float]:
        """x (49,), rss of the cycle from its angles as -phi / 2 (rad) and samples (E,)."""
        np.cos(minus_half_angle_rad, self.cos_out)
        np.sin(minus_half_angle_rad, self.sin_out)
        r1, l1 = self.r1, self.l1
        np.multiply(r1, r1, self.r2)
        np.multiply(self.r12, self.r2, self.r34)
        np.multiply(self.r12, self.r4, self.r56)
        np.multiply(self.r16, 1j, self.ir16)
        np.multiply(self.r6, r1, l1)                    # conj(z)^7
        np.conjugate(l1, l1)                            # z^7
        np.multiply(l1, l1, self.l2)
        np.multiply(self.l12, self.l2, self.l34)
        np.multiply(self.l12, self.l4, self.l56)
        np.multiply(self.l03, y, self.ly)
        np.matmul(self.lv, self.rv_t, self.m)
        p, n2, n2b = self.p, self.n2, self.n2b
        np.negative(self.p_lo, self.p_hi)
        p.take(_I1, None, n2, 'wrap')                   # 'wrap': every index is in range, and it is
        p.take(_I2, None, n2b, 'wrap')                  # the quickest of take's index checks
        np.add(n2, n2b, n2)
        b = self.b
        p.take(_IB, None, b, 'wrap')
        posv = (_SCIPY or load_scipy())[0]
        chol, z, info = posv(self.n2_t, b, overwrite_a=1, overwrite_b=0)
        if not info and _condition_ok(chol, self.total_w):
            x = z * 2.0
        else:
            x = _fit_lstsq(-2.0 * minus_half_angle_rad, y, None)
        return x, float(y @ y - x @ b)


def _one_cycle(n_edges: int) -> _OneCycle:
    """This thread's ``_OneCycle`` of ``n_edges`` edges (a few sizes kept: missed teeth change it)."""
    ones = getattr(_work, 'one', None)
    if ones is None:
        ones = _work.one = {}
    got = ones.get(n_edges)
    if got is None:
        if len(ones) >= _WORK_SHAPES:
            ones.clear()
        got = ones[n_edges] = _OneCycle(n_edges)
    return got


def _fit_one(minus_half_angle_rad: NDArray, y: NDArray) -> tuple[NDArray, float]:
    """x (49,), rss of one unweighted cycle from its angles as -phi / 2 (rad) and samples (E,):
    ``fit_orders``'s arithmetic in as few array operations as possible (``_OneCycle``)."""
    return _one_cycle(y.size).fit(minus_half_angle_rad, y)


def _solve_normal(n2: NDArray, b: NDArray, total_w: float) -> NDArray | None:
    """x of (N2 / 2) x = b by Cholesky (LAPACK posv); None when N2 is not positive definite or its
    estimated condition number is above ``MAX_NORMAL_CONDITION`` (``_condition_ok``)."""
    posv = (_SCIPY or load_scipy())[0]
    chol, z, info = posv(n2.T, b, overwrite_a=1, overwrite_b=0)     # symmetric: .T is Fortran order
    if info or not _condition_ok(chol, total_w):
        return None
    return 2.0 * z


def _condition_ok(chol: NDArray, total_w: float) -> bool:
    """Whether the normal matrix N2 whose Cholesky factor (posv's) is ``chol`` has an estimated
    condition number within ``MAX_NORMAL_CONDITION``; ``total_w`` the sum of its weights.

    ||N2|| is taken from above (no element exceeds 2 sum w: 98 sum w) and ||N2^-1|| from below,
    first by the pivots (1 / min r_ii^2, which is at most ||N2^-1||: each pivot's square is
    the reciprocal of a diagonal element of the inverse of a leading block), a cycle within
    ``PIVOT_SHARE`` of the limit accepted at no cost; else by two fixed random unit probes v
    solved on the factor (a step of inverse iteration, ||N2^-1 v|| <= ||N2^-1||), seldom much
    below the truth (see ``MAX_NORMAL_CONDITION``). LAPACK's own estimate (pocon) costs as much
    as the solve.
    """
    bound = 2.0 * _N_SUMS * total_w
    pivot = float(_MIN(chol.diagonal()))
    if bound <= PIVOT_SHARE * MAX_NORMAL_CONDITION * pivot * pivot:
        return True
    z, info = (_SCIPY or load_scipy())[2](chol, _PROBES)
    if info:
        return False
    z1, z2 = z[:, 0], z[:, 1]
    return bound * math.sqrt(max(z1 @ z1, z2 @ z2)) <= MAX_NORMAL_CONDITION


def _fit_lstsq(angle_rad: NDArray, y: NDArray, w: NDArray | None) -> NDArray:
    """x (49,) of one cycle by numpy's lstsq on the explicit basis (SVD): the ill-conditioned fallback."""
    h = 0.5 * angle_rad[:, None] * np.arange(1, N_ORDERS + 1)
    basis = np.concatenate([np.ones((y.size, 1)), np.cos(h), np.sin(h)], axis=1)
    sw = np.ones(y.size) if w is None else np.sqrt(w)
    coef = np.linalg.lstsq(basis * sw[:, None], y * sw, rcond=None)[0]     # [c, a_1 .. a_24, b_1 .. b_24]
    x = np.empty(_N_SUMS)
    x[0:_CONST:2], x[1:_CONST:2], x[_CONST] = coef[1:N_ORDERS + 1], -coef[N_ORDERS + 1:], coef[0]
    return x                                                            # in the order of the unknowns


def _phasors(x: NDArray) -> NDArray:
    """X (B, 24) complex of solutions x (B, 49): their first 48 reals read as complex."""
    return np.ascontiguousarray(x[:, :_CONST]).view(complex)


def fit_orders(angle_rad: NDArray, y: NDArray, weight: NDArray | None = None) -> tuple[NDArray, NDArray, NDArray]:
    """Least squares of samples y (B, E) at angles phi (B, E) on c + sum_n Re(X_n e^{i k_n phi}).

    Returns (X (B, 24) complex, c (B,), rms residual (B,)), all in the unit of y. ``weight``
    (B, E) of 0 or 1 masks padded samples. The normal equations from power sums (module
    comment above: one real matrix product per cycle), solved by Cholesky; a cycle whose normal
    matrix is ill-conditioned (``MAX_NORMAL_CONDITION``) is fitted by ``_fit_lstsq`` instead.
    """
    if weight is None and y.shape[0] == 1:
        x1, rss1 = _fit_one(-0.5 * angle_rad[0], y[0])
        return (_phasors(x1[None]), x1[_CONST:], np.array([math.sqrt(max(rss1, 0.0) / y.shape[1])]))
    w = None if weight is None else np.asarray(weight, dtype=float)
    n_cyc, n_edges = y.shape
    x = np.empty((n_cyc, _N_SUMS))
    rss = np.empty(n_cyc)
    total_w = np.full(n_cyc, float(n_edges)) if w is None else w.sum(axis=1)
    chunk = max(1, CHUNK_EDGES // n_edges)
    for i0 in range(0, n_cyc, chunk):
        sl = slice(i0, i0 + chunk)
        m = _sums(angle_rad[sl], y[sl], None if w is None else w[sl])
        p = np.concatenate([m, -m], axis=1)                       # (b, 308): the sums and their negatives
        yy = np.einsum('be,be->b', y[sl], y[sl] if w is None else y[sl] * w[sl])
        n2 = p.take(_I1, axis=1)
        n2 += p.take(_I2, axis=1)                                  # (b, 49, 49): twice the normal matrices
        rhs = p.take(_IB, axis=1)
        tw = total_w[sl].tolist()
        for k in range(p.shape[0]):
            sol = _solve_normal(n2[k], rhs[k], tw[k])
            if sol is None:
                i = i0 + k
                sol = _fit_lstsq(angle_rad[i], y[i], None if w is None else w[i])
            x[i0 + k] = sol
        rss[sl] = yy - np.einsum('bk,bk->b', x[sl], rhs)
    rms = np.sqrt(np.clip(rss, 0.0, None) / total_w)
    return _phasors(x), x[:, _CONST], rms


# --------------------------------------------------------------------------- fixed-geometry estimator
#
# Where a wheel's edges are evenly spaced (a 360-tooth wheel, a gapless zebra tape), the
# orders come from a projection fixed for the wheel instead of a least squares whose normal
# matrix changes every cycle. The samples y'_k = a_k - u_k are a function of the edge's true angle
# a_k: y' = G(a), periodic over 720 deg, and G is fitted on M = ``G_HARMONICS`` (48) half-order
# harmonics by a pseudo-inverse P of the wheel's basis (cached by the angles' bytes): one
# matrix-vector product per cycle, one matrix product for a batch of one wheel. The vibration
# theta is G seen from the mean rotation instead of the edge angle: with the fitted constant c
# (the mean of G, which is exactly the mean of y' over the mean rotation) and G~ = G - c on a
# grid b of absolute crank angle, theta(b) = G~(b + theta(b)), inverted by the Lagrange-Buermann
# series theta = sum_(n >= 1) 1/n! d^(n-1)/db^(n-1) [G~(b)^n] (``G_TERMS`` terms on a grid of
# ``G_GRID`` points: G~ from one product with a fixed synthesis matrix, its powers by repeated
# multiplication, and the orders 0.5 .. 12 of the whole sum from ONE product of the stacked
# powers with a fixed matrix holding the DFT and the series' weights (i k)^(n-1) / n!). The
# phasors come out at cylinder 1's TDC directly (b is the absolute angle), no turning.
#
# Where it is used (``_g_geometry``): the cycle's edges must be evenly spaced (no step between
# consecutive edges, the one across 720 deg included, above ``G_MAX_STEP_RATIO`` x the smallest:
# a complete wheel or tape, pitch errors allowed) or have a wheel's own gaps (the second
# revolution's edges the first's + 360 deg: 60-2, 36-1, a zebra tape's butt joint; a dropped edge
# breaks it), checked first, as a geometry costs an SVD of 10 .. 20 ms the first time, which a
# wheel dropping random edges must not pay every cycle. Then the noise gain decides
# (``_noise_gains``: per order 0.5 .. 12, the white-noise gain of G's M = 48-harmonic fit over
# the 24-harmonic fit's on the same edges, which is the least squares' noise to first order; 1
# on evenly spaced edges): at most ``G_MAX_NOISE_GAIN``. Refused geometries go to a set of their
# own, so a wheel is judged once. Measured (``python -m tva_ros.bench.encoder_estimators
# --harmonics [--order K]`` reproduces it to the spread of its seeds; 300 cycles at
# 2000 r/min, 25 r/min/s, 1.2 deg of a resonance order, every disturbance of issue 11, pitch
# errors known; p99 of each cycle's largest error against the truth, estimator / least squares):
#
#   wheel (edges)        noise gain  used by the rule     p99 (deg), resonance 6 / 4.5 / 7.5      |G - LS| max
#   360 teeth (720)      1.000       yes                  3.2e-3 = LS                             1.3e-4
#   zebra 90, 2 out (176) 1.052      yes                  2.8/2.8/2.8e-3, LS 2.8/2.8/2.8e-3       5.0e-4
#   60-2 (116), M = 48   1.97        no                   3.1/3.1/3.4e-3, LS 2.5/2.5/2.5e-3       3.6e-3
#   60-2, M = 40         -           (per-wheel M)        2.5/2.5/2.7e-3                          1.3e-3
#   36-1 (70)            -           no: 70 edges < 97    M = 32 (65 unknowns): 4e-3 off clean
#   60-1 (118)           1.030       yes                  2.9/-/2.9e-3, LS 2.9/-/2.9e-3           4.5e-4
#   zebra 90, 1 out (178) 1.004      yes                  2.8/-/2.8e-3, LS 2.8/-/2.8e-3           1.8e-4
#   120-2 (236)          1.015       yes                  3.0/-/3.0e-3, LS 3.0/-/3.0e-3           2.5e-4
#
# and on the shipped configurations' run-ups (``sim.measured_run.measured_ramp``, 1000 .. 2550
# r/min at 25 r/min/s, 918 cycles, every disturbance, pitch errors learned from a spin): 'none'
# (1.23 deg peak) and 'rubber', zebra 90 with its butt joint p99 3.0e-3 deg (least squares the
# same to 1e-5), 5.1e-4 deg apart at most, 100 % within 2 % + 0.004 deg for both; 60-1 the same.
#
# The question was whether a per-wheel M makes the estimator accurate on 60-2 and 36-1. It does
# not pay: G's content above order 12 depends on the
# vibration (the intermodulation of a 6th order lies at 12, 18, 24; of a 7.5th at 15, 22.5, 30),
# so a truncated G leaves a clean-cycle bias that moves with the resonance (60-2: M = 36 4e-5 deg
# at the 6th, 1.1e-3 at the 7.5th; M = 40 5e-5 and 7.5e-4), the same order as the noise it saves,
# while M = 48 doubles the noise on 60-2 (gain 1.97: p99 +25 .. 35 %); on 36-1 every M that 70
# edges carry loses 1e-3 .. 4e-3 deg. A ridge on G's harmonics above order 12 (weight r E / 2,
# M = 48 on 60-2) does not either: at the 6th-order resonance r = 0.1 .. 0.3 brings the p99 back
# to the least squares' 2.5e-3 deg with a clean bias of 6e-4, but a 7.5th-order resonance puts
# its double order (15th, about 0.08 deg) above 12 and r = 0.01 already biases it 3.3e-3 deg (the
# criterion fails from r = 0.03). The zebra tape's butt joint costs 5 % noise on the
# 97-parameter fit and its p99 error equals the least squares' (within 1 %), the criterion of the
# issue (>= 99 % of (cycle, order) within 2 % + 0.004 deg) holds for both: it takes the
# estimator. Rule: adopt where the p99 error is no worse than the least squares' by more than 5 %
# and the criterion holds; the noise gain is the geometry's own measure of that (1.052 taken,
# 1.97 refused). Elsewhere the exact least squares (``fit_orders``) is kept. On the 360- and
# 120-tooth wheels the two differ by at most 1.3e-4 and 2.6e-4 deg (the orders above 12 that G
# carries, with the noise weighted at the nominal instead of the mean-rotation angles). A cycle
# whose series has not converged (its last term above ``G_SERIES_TOL_DEG``: a vibration far
# above a resonance's) is fitted by the least squares as well: term n of the series has phasors
# of at most 2 kappa^(n-1) S^n / n! (kappa = 12 pi / 180, the largest order's derivative per deg,
# S = sum |Gamma_m| >= max |G~|), so the terms left out sum to at most
# (2 / kappa) (e^(kappa S) - sum_(n <= T) (kappa S)^n / n!); a cycle with S above
# ``G_SERIES_LIMIT_DEG`` (about 3.3 deg), where that bound exceeds ``G_SERIES_TOL_DEG``, is not
# inverted by the series.

G_HARMONICS = 48                  # M: half-order harmonics of G, orders 0.5 .. 24
G_GRID = 128                      # N: grid points of the inversion over 720 deg (aliasing of G~^n: 3e-8 deg)
G_TERMS = 8                       # terms of the Lagrange-Buermann series
G_MAX_STEP_RATIO = 1.5            # evenly spaced: the largest step between edges at most this x the smallest
G_PERIODIC_TOL_DEG = 1e-9         # ... or a wheel's gaps: revolution 2 = revolution 1 + 360 deg within this
G_MAX_NOISE_GAIN = 1.06           # ... and the fit's noise on orders 0.5 .. 12 at most this x the 24-harmonic fit's
G_SERIES_TOL_DEG = 1e-6           # the series' truncation bound above this: the cycle by the least squares
G_CACHE_SIZE = 8                  # wheel geometries kept (pitch-compensated and plain, two encoders)
#: cycles x edges per block of a batch: 8 cycles of 720 edges. The products stay small enough for
#: OpenBLAS to run them on one thread: a whole batch in one product (200 x 720 x 97) went to two
#: threads and, on this 2-core machine busy with other processes, took 12 .. 130 us per cycle
#: instead of 11
G_CHUNK_EDGES = 6000
#: ... and at most this many cycles: the series' product (cycles x 1024 x 48) of a block of 34 zebra
#: 90 cycles went to two threads as well (13 us per cycle, on the busy machine up to 360 us)
G_CHUNK_CYCLES = 8
_G_UNKNOWNS = 2 * G_HARMONICS + 1


def _g_series_matrices() -> tuple[NDArray, NDArray]:
    """Fixed matrices of the inversion: synthesis S (2M, N) (G~ on the grid = q[:2M] @ S, q the
    interleaved real and imaginary parts of G's phasors) and analysis K (T N, 48) (the interleaved
    phasors (deg) of orders 0.5 .. 12 of the series = stacked powers (T, N) raveled @ K)."""
    m = np.arange(1, G_HARMONICS + 1)[:, None]
    h = 2.0 * math.pi * np.arange(G_GRID)[None, :] / G_GRID          # half angle of grid point j
    synth = np.empty((2 * G_HARMONICS, G_GRID))
    synth[0::2], synth[1::2] = np.cos(m * h), -np.sin(m * h)         # Re(Gamma e^{i m h})
    n = np.arange(1, G_TERMS + 1)[:, None]
    k = ORDERS[None, :] * (math.pi / 180.0)                           # d/db per deg of order k
    weights = (1j * k) ** (n - 1) / np.array([math.factorial(i) for i in range(1, G_TERMS + 1)])[:, None]
    dft = np.exp(-1j * (2.0 * ORDERS[:, None]) * h) * (2.0 / G_GRID)   # (24, N): phasor of order k
    kc = weights[:, None, :] * dft.T[None, :, :]                      # (T, N, 24)
    kr = np.empty((G_TERMS, G_GRID, 2 * N_ORDERS))
    kr[..., 0::2], kr[..., 1::2] = kc.real, kc.imag
    return synth, kr.reshape(G_TERMS * G_GRID, 2 * N_ORDERS)


def _g_series_limit() -> float:
    """The largest S = sum |Gamma_m| (deg) whose truncation bound (comment above) is within
    ``G_SERIES_TOL_DEG``, by bisection."""
    kappa = float(ORDERS[-1]) * math.pi / 180.0

    def tail(s: float) -> float:
        x = kappa * s
        return 2.0 / kappa * (math.exp(x) - sum(x ** n / math.factorial(n) for n in range(G_TERMS + 1)))
    lo, hi = 0.0, 100.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if tail(mid) <= G_SERIES_TOL_DEG else (lo, mid)
    return lo


_G_SYNTH, _G_ANALYSIS = _g_series_matrices()
G_SERIES_LIMIT_DEG = _g_series_limit()


@dataclass(frozen=True)
class _GGeometry:
    """A wheel's fixed projection: ``proj`` (2M + 1, E): q = proj @ y' holds G's phasors (interleaved
    real and imaginary parts, harmonics of a / 2) then its constant; ``rnorm`` (2M + 1, 2M + 1):
    ||basis @ coefficients||^2 = ||rnorm @ q||^2 (the fitted part of y'^2, for the residual)."""
    proj: NDArray
    rnorm: NDArray
    condition: float                 # of the scaled basis (constant column / sqrt 2): 1 on evenly spaced edges
    noise_gain: float                # ``_noise_gains``' largest: 1 on evenly spaced edges


_g_cache: dict[bytes, _GGeometry | None] = {}
_g_uneven: set[bytes] = set()      # geometries with a gap seen (a 60-2 wheel: every cycle the same)
G_UNEVEN_KEPT = 64
_g_lock = threading.Lock()


def _g_geometry(angle_deg: NDArray) -> _GGeometry | None:
    """The fixed projection of the fitted edges' true angles (E,) deg, or None where the estimator
    is not used (too few edges, neither evenly spaced nor the same gaps in both revolutions, noise
    gain above ``G_MAX_NOISE_GAIN``); cached by the angles' bytes, least recently used out; the
    refused ones in a set of their own."""
    if angle_deg.size <= _G_UNKNOWNS:
        return None
    key = angle_deg.tobytes()
    with _g_lock:
        if key in _g_uneven:
            return None
        if key in _g_cache:
            geo = _g_cache.pop(key)
            _g_cache[key] = geo                                         # most recent last
            return geo
    geo = _g_build(angle_deg, G_MAX_NOISE_GAIN) if _wheel_like(angle_deg) else None
    with _g_lock:
        if geo is None:                 # a set of its own: dropped edges never evict a wheel's geometry
            if len(_g_uneven) >= G_UNEVEN_KEPT:
                _g_uneven.clear()
            _g_uneven.add(key)
            return None
        _g_cache[key] = geo
        while len(_g_cache) > G_CACHE_SIZE:
            del _g_cache[next(iter(_g_cache))]
    return geo


def _wheel_like(angle_deg: NDArray) -> bool:
    """Edges (E,) deg evenly spaced (no step, the one across 720 deg included, above
    ``G_MAX_STEP_RATIO`` x the smallest) or a wheel's own gaps: the second revolution's edges are
    the first's + 360 deg (``G_PERIODIC_TOL_DEG``). Random dropped edges are neither, and never
    cost the SVD of ``_g_build``."""
    steps = angle_deg[1:] - angle_deg[:-1]
    wrap = float(angle_deg[0]) + CYCLE_DEG - float(angle_deg[-1])
    if max(float(_MAX(steps)), wrap) <= G_MAX_STEP_RATIO * min(float(_MIN(steps)), wrap):
        return True
    half = angle_deg.size // 2
    return (angle_deg.size % 2 == 0
            and bool(np.all(np.abs(angle_deg[half:] - angle_deg[:half] - 0.5 * CYCLE_DEG) <= G_PERIODIC_TOL_DEG)))


def _noise_gains(basis: NDArray, pinv: NDArray) -> NDArray:
    """Per order 0.5 .. 12 (24,): the white-noise gain of G's harmonic (row norms of ``pinv``, the
    M-harmonic fit) over the 24-harmonic fit's on the same edges (basis columns [c, cos, sin])."""
    m = N_ORDERS
    sub = np.concatenate([basis[:, :m + 1], basis[:, G_HARMONICS + 1:G_HARMONICS + 1 + m]], axis=1)
    p24 = np.linalg.pinv(sub)
    n24 = np.hypot(np.linalg.norm(p24[1:m + 1], axis=1), np.linalg.norm(p24[m + 1:], axis=1))
    n48 = np.hypot(np.linalg.norm(pinv[1:m + 1], axis=1), np.linalg.norm(pinv[G_HARMONICS + 1:G_HARMONICS + 1 + m],
                                                                               axis=1))
    return n48 / n24


def _g_build(angle_deg: NDArray, max_noise_gain: float) -> _GGeometry | None:
    """The fixed projection of edges at ``angle_deg`` (E,), None with too few edges or a noise gain
    (``_noise_gains``, largest over the orders) above ``max_noise_gain``
    (``tva_ros.bench.encoder_estimators`` passes inf)."""
    if angle_deg.size <= _G_UNKNOWNS:
        return None
    h = angle_deg * (math.pi / 360.0)
    hm = np.outer(h, np.arange(1, G_HARMONICS + 1))
    scale = np.concatenate([[math.sqrt(0.5)], np.ones(2 * G_HARMONICS)])
    basis = np.concatenate([np.ones((h.size, 1)), np.cos(hm), np.sin(hm)], axis=1) * scale
    u, s, vt = np.linalg.svd(basis, full_matrices=False)
    condition = float(s[0] / s[-1])
    pinv = (vt.T / s) @ u.T * scale[:, None]             # coefficients [c, a_1 .. a_M, b_1 .. b_M]
    gain = float(_noise_gains(basis / scale, pinv).max())
    if not gain <= max_noise_gain:
        return None
    # G = c + sum a_m cos(m h) + b_m sin(m h) = c + Re(Gamma_m e^{i m h}), Gamma_m = a_m - i b_m
    layout = np.concatenate([np.stack([np.arange(1, G_HARMONICS + 1), np.arange(G_HARMONICS + 1, _G_UNKNOWNS)],
                                      axis=1).ravel(), [0]])
    sign = np.concatenate([np.tile([1.0, -1.0], G_HARMONICS), [1.0]])
    proj = np.ascontiguousarray(pinv[layout] * sign[:, None])
    rnorm = (s[:, None] * vt / scale)[:, layout] * sign            # ||B coef|| with coef from q
    return _GGeometry(proj, np.ascontiguousarray(rnorm), condition, gain)


def _g_fit_one(geo: _GGeometry, y: NDArray) -> tuple[NDArray, float, float] | None:
    """One cycle's samples y' (E,) deg on a fixed geometry -> (phasors (24,) complex deg at cylinder
    1's TDC, the constant c, rss); None where the series has not converged."""
    q = geo.proj @ y
    if not _ADD(np.abs(q[:-1].view(complex))) <= G_SERIES_LIMIT_DEG:
        return None                                   # the series' truncation bound too large
    pw = _g_powers()[0]
    np.dot(q[:-1], _G_SYNTH, out=pw[0])
    _raise_powers(pw)
    x = pw.reshape(-1) @ _G_ANALYSIS
    r = geo.rnorm @ q
    return x.view(complex), float(q[-1]), float(y @ y - r @ r)


def _g_fit(geo: _GGeometry, y: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Cycles (B, E) of one fixed geometry, y' in deg -> phasors (B, 24) complex deg, constants (B,),
    rss (B,), and which cycles' series converged (B,) bool (the others: least squares)."""
    q = y @ geo.proj.T                                                # (B, 2M + 1)
    pw = np.empty((y.shape[0], G_TERMS, G_GRID))
    np.matmul(q[:, :-1], _G_SYNTH, out=pw[:, 0])
    _raise_powers(pw, axis=1)
    ok = np.abs(q[:, :-1].view(complex)).sum(axis=1) <= G_SERIES_LIMIT_DEG
    x = pw.reshape(y.shape[0], -1) @ _G_ANALYSIS
    r = q @ geo.rnorm.T
    rss = np.einsum('be,be->b', y, y) - np.einsum('bk,bk->b', r, r)
    return x.view(complex), q[:, -1].copy(), rss, ok


def _power_plan(terms: int) -> list[tuple[int, int]]:
    """(done, step) of ``_raise_powers``: rows done .. done + step = rows 0 .. step x row done - 1."""
    plan, done = [], 1
    while done < terms:
        step = min(done, terms - done)
        plan.append((done, step))
        done += step
    return plan


def _raise_powers(pw: NDArray, axis: int = 0) -> None:
    """Rows 1 .. T-1 of ``pw`` (along ``axis``) = row 0 to the powers 2 .. T, by repeated
    multiplication: log2(T) array operations (g^2; g^3, g^4; g^5 .. g^8)."""
    p = pw if axis == 0 else np.moveaxis(pw, axis, 0)
    for done, step in (_POWER_PLAN if p.shape[0] == _POWER_TERMS else _power_plan(p.shape[0])):
        np.multiply(p[0:step], p[done - 1], out=p[done:done + step])


_POWER_PLAN = _power_plan(G_TERMS)
_POWER_TERMS = G_TERMS                # the terms the plan was made for


def _g_powers() -> NDArray:
    """This thread's (1, T, N) rows of the series' powers (reused: a cycle allocates nothing)."""
    pw = getattr(_work, 'g_powers', None)
    if pw is None:
        pw = _work.g_powers = np.empty((1, G_TERMS, G_GRID))
    return pw


def solve_hermitian_toeplitz(row: NDArray, rhs: NDArray) -> NDArray:
    """x (B, n) of T x = rhs for B Hermitian Toeplitz matrices T[i, j] = row[j - i] (conj below).

    Levinson recursion: O(n^2) per system instead of the O(n^3) of an LU, and no matrix is
    assembled; stable for positive definite T, which a least-squares normal matrix is.
    scipy's compiled recursion one system at a time is the fastest here; without it, the
    recursion vectorised over the batch (``levinson_batch``). (The order fit itself now solves
    the real normal equations by Cholesky, which also gives its condition check.)
    """
    n_sys = row.shape[0]
    if load_scipy()[1] is not None or n_sys < LEVINSON_MIN_BATCH:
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


def _solve_toeplitz_one(row: NDArray, rhs: NDArray) -> NDArray:
    """T x = rhs for one Hermitian Toeplitz T[i, j] = row[j - i]: scipy's Levinson (tested equal)."""
    levinson = load_scipy()[1]
    if levinson is not None:
        return levinson(np.concatenate((row[:0:-1], row.conj())), rhs)[0]
    import scipy.linalg
    return scipy.linalg.solve_toeplitz((row.conj(), row), rhs, check_finite=False)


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
    if n_cycles == 1 and weight is None and (isinstance(speed_rate_rpm_per_s, (float, int))
                                             or np.ndim(speed_rate_rpm_per_s) == 0):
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
    a_true = a if pitch is None else pitch.true_angle_deg(a)
    a_rad = np.radians(a_true)
    phi = a_rad[:, :1] + u
    y = (a_rad - a_rad[:, :1]) - u
    # the closing edge repeats edge 0 (one period later): leave it out of the fit
    if weight is None:
        phi, y, fit_w, n_fit = phi[:, :last], y[:, :last], None, np.full(n_cycles, last)
    else:
        fit_w = weight.astype(float).copy()
        fit_w[np.arange(n_cycles), last_idx] = 0.0
        n_fit = last_idx
    phasor, c, rms = _orders_of_rows(a_true, phi, y, fit_w, n_fit)
    dev = np.abs(y - c[:, None]) if fit_w is None else np.abs(y - c[:, None]) * fit_w
    peak = np.degrees(dev.max(axis=1))
    resid = np.degrees(rms)
    _check_plausible(peak, resid, max_vibration_deg, max_residual_deg)
    return MeasuredOrders(120.0 / duration, duration, rate.copy(), phasor, resid, peak)


def _orders_of_rows(angle_deg: NDArray, phi: NDArray, y: NDArray, fit_w: NDArray | None, n_fit: NDArray
                    ) -> tuple[NDArray, NDArray, NDArray]:
    """Phasors (B, 24) rad at cylinder 1's TDC, constants c (B,) and rms residuals (B,) rad of
    ``analyse``'s cycles: the fixed-geometry estimator for the cycles of a wheel that takes it
    (one matrix product per geometry), the least squares (``fit_orders``) for the others; the
    same choice and numbers as ``cycle_orders_deg`` cycle by cycle. ``n_fit`` (B,): each cycle's
    fitted edges (the first n_fit of its row, the closing and padded edges not)."""
    n_cyc = y.shape[0]
    phasor = np.empty((n_cyc, N_ORDERS), dtype=complex)
    c, rms = np.empty(n_cyc), np.empty(n_cyc)
    todo = np.ones(n_cyc, dtype=bool)
    for geo, rows, n in _geometry_groups(angle_deg, n_fit):
        chunk = max(1, min(G_CHUNK_EDGES // n, G_CHUNK_CYCLES))
        for i0 in range(0, rows.size, chunk):
            part = rows[i0:i0 + chunk]
            x, cg, rss, ok = _g_fit(geo, y[part, :n] * _RAD_TO_DEG)
            r = part[ok]
            phasor[r] = x[ok] * _DEG_TO_RAD
            c[r] = cg[ok] * _DEG_TO_RAD
            rms[r] = np.sqrt(np.clip(rss[ok], 0.0, None) / n) * _DEG_TO_RAD
            todo[r] = False
    if todo.all():
        x0, c0, rms0 = fit_orders(phi, y, fit_w)
        return x0 * np.exp(-1j * np.outer(c0, ORDERS)), c0, rms0
    if todo.any():
        i = np.flatnonzero(todo)
        x0, c0, rms0 = fit_orders(phi[i], y[i], None if fit_w is None else fit_w[i])
        phasor[i], c[i], rms[i] = x0 * np.exp(-1j * np.outer(c0, ORDERS)), c0, rms0
    return phasor, c, rms


def _geometry_groups(angle_deg: NDArray, n_fit: NDArray) -> list[tuple[_GGeometry, NDArray, int]]:
    """(fixed geometry, rows, fitted edges) of the cycles whose wheel takes the fixed-geometry
    estimator (``_g_geometry``), rows of one geometry together."""
    n_cyc = angle_deg.shape[0]
    n0 = int(n_fit[0])
    if n_cyc == 1 or (np.all(n_fit == n0) and (angle_deg[1:, :n0] == angle_deg[:1, :n0]).all()):
        geo = _g_geometry(np.ascontiguousarray(angle_deg[0, :n0]))       # one wheel: the usual batch
        return [] if geo is None else [(geo, np.arange(n_cyc), n0)]
    groups: dict[bytes, list[int]] = {}
    for b in range(n_cyc):
        groups.setdefault(np.ascontiguousarray(angle_deg[b, :int(n_fit[b])]).tobytes(), []).append(b)
    out = []
    for rows in groups.values():
        n = int(n_fit[rows[0]])
        geo = _g_geometry(np.ascontiguousarray(angle_deg[rows[0], :n]))
        if geo is not None:
            out.append((geo, np.array(rows), n))
    return out


_DEG_TO_RAD = math.pi / 180.0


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
    """``analyse`` of one validated cycle, (E,) angles and times: ``cycle_orders_deg`` wrapped."""
    if pitch is not None:
        a = np.concatenate((pitch.true_angle_deg(a[:-1]), a[-1:]))     # the closing edge is not fitted
    phasor_deg, peak, resid = cycle_orders_deg(a, t, rate, max_vibration_deg, max_residual_deg)
    duration = float(t[-1])
    return MeasuredOrders(np.array([120.0 / duration]), np.array([duration]), np.array([rate]),
                          (phasor_deg * (math.pi / 180.0))[None], np.array([resid]), np.array([peak]))


def cycle_orders_deg(nominal_angle_deg: NDArray, time_s: NDArray, speed_rate_rpm_per_s: float = 0.0,
                     max_vibration_deg: float | None = DEFAULT_MAX_VIBRATION_DEG,
                     max_residual_deg: float | None = DEFAULT_MAX_RESIDUAL_DEG) -> tuple[NDArray, float, float]:
    """One validated cycle, angles (deg, the wheel's true ones) and times (E,) -> (phasors (24,)
    complex in deg, peak deviation deg, residual rms deg): ``analyse``'s numbers for one cycle,
    worked in degrees with as few array operations as it takes (the live path, ``MeasuredChannel``).

    Two constants are left out of the arithmetic because they cost nothing to the fit: the
    samples are y' = a - u (u the mean rotation since edge 0, in deg), not a - a_0 - u, and the
    basis is sampled on u, not on a_0 + u. Shifting the angles by a constant turns each
    harmonic's cosine and sine into each other, so the span, the fitted values and the
    residuals are unchanged, and the fitted constant c' = c + a_0 absorbs the other: the phasor
    at cylinder 1's TDC is X(u) e^{-i k c'} exactly as ``analyse`` turns X(a_0 + u) by e^{-i k c}.
    """
    rate = speed_rate_rpm_per_s
    if not math.isfinite(rate):
        raise EncoderError('speed rate is not finite (NaN or inf)')
    duration = float(time_s[-1])
    alpha = rate * RPM_TO_RAD_S
    w0 = 4.0 * math.pi / duration - 0.5 * alpha * duration
    tt = time_s[:-1]                                     # the closing edge repeats edge 0
    angle = nominal_angle_deg[:-1]
    one = _one_cycle(tt.size)                            # this thread's buffers: the cycle writes into them
    u, y = one.u, one.y
    np.multiply(tt, 0.5 * alpha * _RAD_TO_DEG, u)
    u += w0 * _RAD_TO_DEG
    u *= tt                                              # mean rotation since edge 0, deg
    np.subtract(angle, u, y)                             # theta + a constant, deg
    geo = _g_geometry(angle)                             # a wheel that takes it: the fixed projection
    got = None if geo is None else _g_fit_one(geo, y)
    if got is not None:
        phasor, c, rss = got
    else:
        u *= _MINUS_HALF_DEG_TO_RAD                      # -h, h = phi / 2 the basis's half angle, rad
        x, rss = one.fit(u, y)
        c = float(x[_CONST])
        phasor = x[:_CONST].view(complex) * np.exp(_MINUS_I_ORDERS_RAD_PER_DEG * c)
    peak = max(float(_MAX(y)) - c, c - float(_MIN(y)))
    resid = math.sqrt(max(rss, 0.0) / y.size)
    if not ((max_vibration_deg is None or peak <= max_vibration_deg)
            and (max_residual_deg is None or resid <= max_residual_deg)):
        _check_plausible(np.array([peak]), np.array([resid]), max_vibration_deg, max_residual_deg)
    return phasor, peak, resid


_MINUS_I_ORDERS_RAD_PER_DEG = ORDERS * (-1j * math.pi / 180.0)     # e^{-i k c}, c in deg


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
