"""Misfire and cylinder imbalance: from the cylinder pressure and from the low orders.

From the pressure (``MisfireDetector``), per cycle and cylinder:

- IMEP = (1 / V_d) closed-integral p dV, on the trace's own grid (0 = that cylinder's firing
  TDC), with the exact crank-slider volume V(alpha) = V_c + A [r (1 - cos a) + L (1 - sqrt(1 -
  lambda^2 sin^2 a))] and the trapezoidal rule on the volume differences. The net IMEP covers
  the 720 deg; the *gross* IMEP only the compression and expansion strokes (-180 .. 180 deg).
  The gross IMEP is what combustion adds: a motored cylinder (no heat release) compresses and
  expands the charge nearly isentropically, so its gross IMEP is close to zero (-0.02 bar on
  the synthetic cycle, against 1.4 bar of a firing cylinder at zero load and 18.6 bar at full
  load), whatever the gas exchange does. The clearance volume V_c is not needed (it drops out
  of dV).
- Each cylinder is compared with the median gross IMEP of the *other* cylinders (robust to one
  or two bad cylinders). A cycle's cylinder misfires when its gross IMEP is below
  ``misfire_fraction`` (default 0.5) of that reference: a complete misfire sits near 0, the
  normal cycle-to-cycle variation of a diesel (1 ... 3 % standard deviation of IMEP) is 15 or
  more standard deviations away.
- Imbalance is a persistent loss: the mean of the cylinder's relative gross IMEP over the last
  ``imbalance_cycles`` firing cycles (misfire cycles excluded) below 1 - ``imbalance_fraction``
  (default 20 % loss) raises it; it clears below 75 % of that loss (hysteresis).
- Cycles whose reference is below ``min_reference_imep_bar`` (the engine is not firing: motored
  by the dyno or fuel cut) are not evaluated.
- The rate is misfire events per 1000 engine cycles over the last ``window_cycles`` cycles (as
  OBD counts misfires per 1000 revolutions); the event record is what ``events.csv`` holds.

Assumptions: the pressure traces are phased to each cylinder's own firing TDC (a TDC error of 1
deg moves the gross IMEP by about 1 %, far below the thresholds); the cylinders have the same
geometry; the comparison is relative, so no motored reference curve is needed.

From the low orders (``order_signatures``, ``identify_misfire``): the response of the model
(``Solver``) to a missing cylinder is linear in the torque, so a complete misfire of cylinder q
changes the order phasors at a station by d_q = theta(cylinder q motored) - theta(all firing):
the *signature* of cylinder q. Measured (or modelled) phasors minus a healthy baseline are fitted
per cylinder by real least squares, r = a_q d_q, over the orders where a healthy in-line engine
cancels (the non-major low orders, 0.5 ... 4.5 without 3 for the six): a_q is the severity (1 = a
complete misfire), the explained fraction 1 - |r - a_q d_q|^2 / |r|^2 says how well the pattern
of cylinder q (its phase above all) fits. The cylinder with the best fit and a severity of at
least ``misfire_severity`` misfires. It works the same on phasors from an encoder and from the
model, and needs the fired and the motored pressure of the operating point.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tva_ros.core.config import Engine
from tva_ros.core.errors import TvaError
from tva_ros.core.excitation import ORDERS
from tva_ros.core.pipeline import Solver
from tva_ros.core.pressure import crank_grid_deg

EVENT_COLUMNS = ('time_s', 'speed_rpm', 'kind', 'subject', 'value', 'unit', 'message')


class MisfireInputError(TvaError, ValueError):
    """Pressure traces, phasors or settings that the misfire detection cannot use."""


# --------------------------------------------------------------------------- IMEP

def cylinder_volume_m3(engine: Engine, alpha_rad: ArrayLike, compression_ratio: float = 17.0) -> NDArray:
    """Cylinder volume at crank angle alpha (0 = TDC) of the crank-slider mechanism."""
    a = np.asarray(alpha_rad, dtype=float)
    r, l = engine.crank_radius_m, engine.conrod_length_m
    vd = engine.piston_area_m2 * engine.stroke_m
    x = r * (1.0 - np.cos(a)) + l * (1.0 - np.sqrt(1.0 - (r / l * np.sin(a)) ** 2))
    return vd / (compression_ratio - 1.0) + engine.piston_area_m2 * x


@lru_cache(maxsize=16)
def imep_weights(engine: Engine, n_samples: int) -> tuple[NDArray, NDArray]:
    """(net, gross) weights w (N,) with IMEP (bar) = p (bar) @ w on the topic grid.

    Trapezoidal rule on the exact volume differences: sum 1/2 (p_m + p_m+1)(V_m+1 - V_m)
    = sum p_m (V_m+1 - V_m-1) / 2, periodic over the cycle, divided by the swept volume.
    """
    if n_samples < 8:
        raise MisfireInputError(f'a pressure trace needs at least 8 samples per cycle, got {n_samples}')
    deg = crank_grid_deg(n_samples)
    v = cylinder_volume_m3(engine, np.radians(deg))
    net = (np.roll(v, -1) - np.roll(v, 1)) / (2.0 * engine.piston_area_m2 * engine.stroke_m)
    strokes = (deg < 180.0) | (deg >= 540.0)          # compression (-180 .. 0) and expansion (0 .. 180)
    gross = np.where(strokes, net, 0.0)
    net.flags.writeable = gross.flags.writeable = False    # cached: shared by every call
    return net, gross


@lru_cache(maxsize=8)
def _others(n_cyl: int) -> NDArray:
    """Row i: the indices of every cylinder but i."""
    return np.array([[j for j in range(n_cyl) if j != i] for i in range(n_cyl)])


def imep_bar(pressure_bar: ArrayLike, engine: Engine, gross: bool = False) -> NDArray:
    """Net (or gross) IMEP (bar) of traces (..., N) on the topic grid: one product for all."""
    p = np.asarray(pressure_bar, dtype=float)
    net, grs = imep_weights(engine, p.shape[-1])
    return p @ (grs if gross else net)


# --------------------------------------------------------------------------- events

@dataclass(frozen=True)
class Event:
    """One condition event, one row of ``events.csv`` (columns ``EVENT_COLUMNS``)."""
    time_s: float
    speed_rpm: float
    kind: str            # 'misfire', 'imbalance', 'imbalance_cleared'
    subject: str         # 'cylinder N'
    value: float
    unit: str
    message: str

    def row(self) -> tuple:
        return tuple(getattr(self, c) for c in EVENT_COLUMNS)


@dataclass(frozen=True)
class MisfireSettings:
    """Thresholds of the pressure-based detector (see the module docstring)."""
    misfire_fraction: float = 0.5
    imbalance_fraction: float = 0.2
    imbalance_cycles: int = 20
    min_reference_imep_bar: float = 0.5
    window_cycles: int = 1000

    def __post_init__(self) -> None:
        if not 0.0 < self.misfire_fraction < 1.0:
            raise MisfireInputError(f'misfire_fraction must be within 0 .. 1, got {self.misfire_fraction}')
        if not 0.0 < self.imbalance_fraction < 1.0 - self.misfire_fraction:
            raise MisfireInputError(f'imbalance_fraction must be within 0 .. {1.0 - self.misfire_fraction:g} '
                                    f'(1 - misfire_fraction), got {self.imbalance_fraction}')
        for name in ('imbalance_cycles', 'window_cycles'):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise MisfireInputError(f'{name} must be a positive integer, got {v!r}')
        if not self.min_reference_imep_bar > 0.0:
            raise MisfireInputError(f'min_reference_imep_bar must be positive, got {self.min_reference_imep_bar}')


@dataclass(frozen=True)
class CylinderImep:
    """IMEP of S cycles per cylinder, and the comparison with the other cylinders."""
    net_bar: NDArray          # (S, n_cyl)
    gross_bar: NDArray        # (S, n_cyl)
    reference_bar: NDArray    # (S, n_cyl) median gross IMEP of the other cylinders
    evaluated: NDArray        # (S,) the engine fires (every reference above the minimum)
    misfire: NDArray          # (S, n_cyl) bool

    @property
    def relative(self) -> NDArray:
        """Gross IMEP relative to the other cylinders' median (1 = like the others)."""
        with np.errstate(divide='ignore', invalid='ignore'):
            return self.gross_bar / self.reference_bar


def compare_cylinders(pressure_bar: ArrayLike, engine: Engine,
                      settings: MisfireSettings = MisfireSettings()) -> CylinderImep:
    """IMEP per cylinder of cycles (S, n_cyl, N) (or one cycle (n_cyl, N)) and the misfire flags."""
    p = np.asarray(pressure_bar, dtype=float)
    if p.ndim == 2:
        p = p[None]
    n_cyl = engine.cylinders
    if p.ndim != 3 or p.shape[1] != n_cyl:
        raise MisfireInputError(f'pressure must be (cycles, {n_cyl} cylinders, samples), got shape {p.shape}')
    if n_cyl < 3:
        raise MisfireInputError(f'comparing cylinders needs at least 3 cylinders, the engine has {n_cyl}')
    if not np.isfinite(p).all():
        raise MisfireInputError('pressure is not finite (NaN or inf)')
    net_w, gross_w = imep_weights(engine, p.shape[-1])
    net, gross = p @ net_w, p @ gross_w                                   # (S, n_cyl)
    rest = np.sort(gross[:, _others(n_cyl)], axis=-1)                    # (S, n_cyl, n_cyl - 1)
    mid = (n_cyl - 2) // 2
    ref = rest[..., mid] if n_cyl % 2 == 0 else 0.5 * (rest[..., mid] + rest[..., mid + 1])  # median
    evaluated = (ref >= settings.min_reference_imep_bar).all(axis=1)
    misfire = (gross < settings.misfire_fraction * ref) & evaluated[:, None]
    return CylinderImep(net, gross, ref, evaluated, misfire)


class MisfireDetector:
    """Streaming misfire and imbalance detector over cycles (bounded memory).

    ``update`` takes one cycle or a batch (every cycle of the batch in one vectorised pass) and
    returns the new events; the state (rates, imbalance flags, counts) carries over between calls.
    """

    def __init__(self, engine: Engine, settings: MisfireSettings = MisfireSettings()):
        self.engine = engine
        self.settings = settings
        n, s = engine.cylinders, settings
        self.cycles = 0                                   # cycles seen
        self.evaluated_cycles = 0
        self.misfires = np.zeros(n, dtype=int)            # misfire events per cylinder, whole run
        self.imbalanced = np.zeros(n, dtype=bool)
        self.last: CylinderImep | None = None               # the last update's cycles
        self.last_rate = self.last_loss = self.last_imbalanced = None     # (S, n_cyl) of the last update
        self._window = np.zeros((s.window_cycles, n), dtype=np.int32)      # ring buffer of misfires
        self._window_count = np.zeros(n, dtype=np.int64)                   # its column sums
        self._rel = np.zeros((s.imbalance_cycles, n))                      # last relative IMEPs
        self._rel_ok = np.zeros((s.imbalance_cycles, n), dtype=bool)
        self._loss = np.full(n, np.nan)                                    # averaged IMEP loss

    # ---------------------------------------------------------------- state
    @property
    def rate_per_1000(self) -> NDArray:
        """Misfire events per 1000 cycles over the last ``window_cycles`` cycles, per cylinder."""
        seen = min(self.cycles, self.settings.window_cycles)
        return self._window_count * (1000.0 / seen) if seen else np.zeros(self.engine.cylinders)

    @property
    def imbalance_loss(self) -> NDArray:
        """Averaged gross IMEP loss against the other cylinders (fraction), per cylinder."""
        return self._loss.copy()

    def alarm_text(self) -> str | None:
        """'misfire: cylinder 3, 12 per 1000 cycles' / 'imbalance: cylinder 2 ...', or None."""
        rate = self.rate_per_1000
        if rate.any():
            q = int(np.argmax(rate))
            more = [f'{i + 1}' for i in np.flatnonzero(rate) if i != q]
            tail = f' (also cylinder {", ".join(more)})' if more else ''
            return f'misfire: cylinder {q + 1}, {rate[q]:.0f} per 1000 cycles{tail}'
        if self.imbalanced.any():
            q = int(np.nanargmax(np.where(self.imbalanced, self._loss, -np.inf)))
            return f'imbalance: cylinder {q + 1} IMEP {100 * self._loss[q]:.0f} % below the others'
        return None

    # ---------------------------------------------------------------- update
    def update(self, time_s: ArrayLike, speed_rpm: ArrayLike, pressure_bar: ArrayLike) -> list[Event]:
        """Process cycles: times (S,), speeds (S,), pressures (S, n_cyl, N); scalars and
        (n_cyl, N) for one cycle. Returns the events in cycle order."""
        t = np.atleast_1d(np.asarray(time_s, dtype=float))
        n = np.atleast_1d(np.asarray(speed_rpm, dtype=float))
        cmp = compare_cylinders(pressure_bar, self.engine, self.settings)
        size = cmp.net_bar.shape[0]
        if t.shape != (size,) or n.shape != (size,):
            raise MisfireInputError(f'{size} pressure cycle(s) need as many times and speeds, '
                                    f'got {t.shape} and {n.shape}')
        self.last = cmp
        s, n_cyl = self.settings, self.engine.cylinders
        rel = cmp.relative
        # misfire rate over the window: the running count plus what enters less what leaves;
        # cycle c is kept at row c % w, so cycle c + i - w leaves as cycle c + i enters
        w = s.window_cycles
        mis = cmp.misfire.astype(np.int32)
        rows = (self.cycles + np.arange(min(size, w))) % w
        leaving = self._window[rows]
        if size > w:
            leaving = np.concatenate([leaving, mis[:size - w]])
        in_window = self._window_count + np.cumsum(mis - leaving, axis=0)
        seen = np.minimum(self.cycles + np.arange(1, size + 1), w)
        rate = in_window * (1000.0 / seen[:, None])                               # (S, n_cyl)
        # imbalance: moving mean of the relative gross IMEP of firing, non-misfire cycles
        m = s.imbalance_cycles
        ok = cmp.evaluated[:, None] & ~cmp.misfire
        vals = np.concatenate([self._rel, np.where(ok, rel, 0.0)])
        cnt = np.concatenate([self._rel_ok, ok]).astype(float)
        vs, cs = np.cumsum(vals, axis=0), np.cumsum(cnt, axis=0)      # (m + S, n_cyl)
        vsum, csn = vs[m:] - vs[:-m], cs[m:] - cs[:-m]                  # the sums over the last m
        with np.errstate(divide='ignore', invalid='ignore'):
            loss = np.where(csn >= 0.5 * m, 1.0 - vsum / csn, np.nan)             # (S, n_cyl)
        on_thr = s.imbalance_fraction
        decisive_on = loss >= on_thr
        decisive = decisive_on | (loss < 0.75 * on_thr)
        if size == 1:                     # one cycle (live): the same as below, fewer operations
            state = np.where(decisive, decisive_on, self.imbalanced[None, :])
        else:
            idx = np.where(decisive, np.arange(size)[:, None], -1)
            last = np.maximum.accumulate(idx, axis=0)
            state = np.where(last >= 0, np.take_along_axis(decisive_on, np.maximum(last, 0), axis=0),
                             self.imbalanced[None, :])
        prev = np.concatenate([self.imbalanced[None, :], state[:-1]])
        events = self._events(t, n, cmp, rate, loss, state, prev)
        self.last_rate, self.last_loss, self.last_imbalanced = rate, loss, state.astype(bool)   # per cycle
        # carry the state over
        last = np.arange(max(size - w, 0), size)
        self._window[(self.cycles + last) % w] = mis[last]
        if size:
            self._window_count = in_window[-1].copy()
        self._rel, self._rel_ok = vals[-m:], cnt[-m:].astype(bool)
        if size:
            self._loss = loss[-1]
            self.imbalanced = state[-1].copy()
        self.cycles += size
        self.evaluated_cycles += int(cmp.evaluated.sum())
        self.misfires += cmp.misfire.sum(axis=0)
        return events

    def _events(self, t: NDArray, n: NDArray, cmp: CylinderImep, rate: NDArray, loss: NDArray,
                state: NDArray, prev: NDArray) -> list[Event]:
        if not cmp.misfire.any() and np.array_equal(state, prev):
            return []                     # the usual cycle: nothing happened
        out: list[tuple[int, int, Event]] = []
        rel = cmp.relative
        for i, q in zip(*np.nonzero(cmp.misfire)):
            pct = 100.0 * rel[i, q]
            out.append((i, 0, Event(
                float(t[i]), float(n[i]), 'misfire', f'cylinder {q + 1}', float(pct), '% of others',
                f'misfire: cylinder {q + 1}, IMEP {cmp.net_bar[i, q]:.2f} bar (gross {pct:.0f} % of the '
                f'others, {cmp.reference_bar[i, q]:.2f} bar), {rate[i, q]:.0f} per 1000 cycles')))
        for i, q in zip(*np.nonzero(state & ~prev)):
            pct = 100.0 * (1.0 - loss[i, q])
            out.append((i, 1, Event(
                float(t[i]), float(n[i]), 'imbalance', f'cylinder {q + 1}', float(pct), '% of others',
                f'imbalance: cylinder {q + 1} IMEP {100 * loss[i, q]:.0f} % below the others '
                f'(mean of {self.settings.imbalance_cycles} cycles)')))
        for i, q in zip(*np.nonzero(~state & prev)):
            pct = 100.0 * (1.0 - loss[i, q]) if math.isfinite(loss[i, q]) else math.nan
            out.append((i, 2, Event(float(t[i]), float(n[i]), 'imbalance_cleared', f'cylinder {q + 1}',
                                    float(pct), '% of others',
                                    f'imbalance cleared: cylinder {q + 1} IMEP at {pct:.0f} % of the others')))
        out.sort(key=lambda e: (e[0], e[1]))
        return [e for *_, e in out]


# --------------------------------------------------------------------------- from the orders

def phasors_from_deg(amplitude_deg: ArrayLike, phase_deg: ArrayLike) -> NDArray:
    """Complex phasors (rad) from the topic layout (``/tva/order_amplitude``, ``/tva/order_phase``:
    theta(phi) = sum A cos(k phi + phase)), the convention of ``Results.theta``."""
    phase = np.radians(np.asarray(phase_deg, dtype=float))
    return np.radians(np.asarray(amplitude_deg, dtype=float)) * np.exp(1j * phase)


def default_order_mask(cylinders: int, max_order: float = 4.5) -> NDArray:
    """The low orders where a healthy in-line engine's cylinders cancel: k <= max_order, k not a
    multiple of cylinders / 2 (the major orders 3, 6 ... of a six)."""
    major = (ORDERS * 2.0) % cylinders == 0
    return (ORDERS <= max_order) & ~major


def order_signatures(solver: Solver, speed_rpm: ArrayLike, fired_bar: ArrayLike,
                     motored_bar: ArrayLike, station: str | None = None) -> tuple[NDArray, NDArray]:
    """(signatures (S, n_cyl, 24), healthy (S, 24)): the change of the order phasors (rad) at
    ``station`` (default: the measurement station) when cylinder q misfires, and the phasors with
    every cylinder firing, for traces fired / motored (S, N) or (N,) at speeds (S,).

    One batched solve of S x (1 + n_cyl) cycles.
    """
    cfg = solver.config
    j = cfg.index(station or cfg.measurement_station)
    speed = np.atleast_1d(np.asarray(speed_rpm, dtype=float))
    size, n_cyl = speed.shape[0], cfg.engine.cylinders
    fired = np.broadcast_to(np.asarray(fired_bar, dtype=float), (size, np.shape(fired_bar)[-1]))
    motored = np.broadcast_to(np.asarray(motored_bar, dtype=float), fired.shape)
    p = np.repeat(fired[:, None, None, :], 1 + n_cyl, axis=1).repeat(n_cyl, axis=2)   # (S, 1+n, n, N)
    q = np.arange(n_cyl)
    p[:, 1 + q, q, :] = motored[:, None, :]
    res = solver.solve(np.repeat(speed, 1 + n_cyl), p.reshape(size * (1 + n_cyl), n_cyl, -1))
    theta = res.theta[..., j].reshape(size, 1 + n_cyl, -1)
    return theta[:, 1:] - theta[:, :1], theta[:, 0]


@dataclass(frozen=True)
class OrderMisfire:
    """Least-squares identification of a missing cylinder from order phasors (S cycles)."""
    severity: NDArray       # (S, n_cyl) fitted fraction of a complete misfire
    explained: NDArray      # (S, n_cyl) fraction of the residual explained by that cylinder
    cylinder: NDArray       # (S,) 1-based cylinder that misfires, 0 = none

    @property
    def best(self) -> NDArray:
        """(S,) 1-based cylinder with the best fit (whatever its severity)."""
        return np.argmax(self.explained, axis=-1) + 1


def identify_misfire(phasors: ArrayLike, signatures: ArrayLike, healthy: ArrayLike | None = None,
                     orders: NDArray | None = None, misfire_severity: float = 0.5,
                     min_explained: float = 0.5) -> OrderMisfire:
    """Which cylinder's missing-torque pattern explains the order phasors (S, 24) (complex rad).

    ``signatures`` (S, n_cyl, 24) from ``order_signatures``; ``healthy`` (S, 24) the baseline
    (default 0: a healthy engine cancels at the non-major orders); ``orders`` a boolean mask of
    the 24 orders used (default ``default_order_mask``).
    """
    x = np.atleast_2d(np.asarray(phasors, dtype=complex))
    d = np.asarray(signatures, dtype=complex)
    if d.ndim == 2:
        d = d[None]
    if x.shape[-1] != ORDERS.size or d.shape[-1] != ORDERS.size:
        raise MisfireInputError(f'phasors and signatures need the {ORDERS.size} orders on the last axis, '
                                f'got {x.shape} and {d.shape}')
    d = np.broadcast_to(d, (x.shape[0],) + d.shape[1:])
    mask = default_order_mask(d.shape[1]) if orders is None else np.asarray(orders, dtype=bool)
    r = x if healthy is None else x - np.atleast_2d(np.asarray(healthy, dtype=complex))
    r, d = r[..., mask], d[..., mask]
    dd = (d.real ** 2 + d.imag ** 2).sum(axis=-1)                              # (S, n_cyl)
    if not (dd > 0).all():
        raise MisfireInputError('a cylinder signature is zero at the selected orders')
    rd = (d.conj() * r[:, None, :]).real.sum(axis=-1)                         # Re <d_q, r>
    a = rd / dd
    rr = (r.real ** 2 + r.imag ** 2).sum(axis=-1)[:, None]
    with np.errstate(divide='ignore', invalid='ignore'):
        explained = np.where(rr > 0, a * rd / rr, 0.0)                        # 1 - |r - a d|^2 / |r|^2
    best = np.argmax(explained, axis=-1)
    a_best = np.take_along_axis(a, best[:, None], axis=-1)[:, 0]
    e_best = np.take_along_axis(explained, best[:, None], axis=-1)[:, 0]
    cyl = np.where((a_best >= misfire_severity) & (e_best >= min_explained), best + 1, 0)
    return OrderMisfire(a, explained, cyl)
