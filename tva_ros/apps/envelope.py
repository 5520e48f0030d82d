"""The envelope of a long recorded run per speed bin: what the plots of ``tva analyze`` draw.

A run of 60 000 cycles has many cycles at every speed; plotting them all is slow and draws a
smear. Per speed bin, every load is reduced to its maximum over the bin's cycles (the limits to
their minimum, the tighter value), so that the worst value of every check in the summary is a
point of the plotted curve (at the mean speed of its bin, within one bin width of the cycle's).
"""
from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from tva_ros.core.errors import ParameterError
from tva_ros.core.limits import Check
from tva_ros.core.pipeline import Results, SectionLoad

MAX_BINS = 400


def speed_bins(speed_rpm: NDArray, max_bins: int = MAX_BINS) -> tuple[NDArray, NDArray]:
    """(order of the cycles by bin, start of each non-empty bin in that order): equal-width bins."""
    if max_bins < 1:
        raise ParameterError(f'max_bins must be at least 1, got {max_bins}')
    speed = np.asarray(speed_rpm, dtype=float)
    lo, hi = float(speed.min()), float(speed.max())
    if hi > lo:
        idx = np.minimum(((speed - lo) / (hi - lo) * max_bins).astype(int), max_bins - 1)
    else:
        idx = np.zeros(speed.size, dtype=int)
    order = np.argsort(idx, kind='stable')
    sorted_idx = idx[order]
    starts = np.flatnonzero(np.concatenate([[True], sorted_idx[1:] != sorted_idx[:-1]]))
    return order, starts


def speed_envelope(r: Results, extra: dict[str, NDArray] | None = None,
                   max_bins: int = MAX_BINS) -> tuple[Results, dict[str, NDArray]]:
    """Per speed bin: the maximum of every load (``theta`` becomes the maximum |theta|, real).

    ``extra``: more per-cycle arrays (S, ...) reduced the same way (by their maximum). With no
    more cycles than ``max_bins`` the cycles are only sorted by speed. Phases are not kept.
    """
    extra = dict(extra or {})
    if r.speed_rpm.size <= max_bins:
        order = np.argsort(r.speed_rpm, kind='stable')
        starts = np.arange(order.size)
    else:
        order, starts = speed_bins(r.speed_rpm, max_bins)
    counts = np.diff(np.concatenate([starts, [order.size]]))

    def peak(x: NDArray) -> NDArray:
        return np.maximum.reduceat(np.asarray(x)[order], starts, axis=0)

    def low(x: NDArray) -> NDArray:
        return np.minimum.reduceat(np.broadcast_to(x, r.speed_rpm.shape)[order], starts, axis=0)

    def mean(x: NDArray) -> NDArray:
        return np.add.reduceat(np.asarray(x)[order], starts, axis=0) / counts.reshape((-1,) + (1,) * (x.ndim - 1))

    sections = {k: SectionLoad(peak(np.abs(v.phasors_Nm)).astype(complex), mean(v.mean_Nm), peak(v.peak_Nm),
                               peak(v.vibratory_peak_Nm)) for k, v in r.sections.items()}
    checks = [Check(c.name, c.unit, peak(c.value), low(c.warn), low(c.error)) for c in r.checks]
    env = Results(r.config, mean(r.speed_rpm), peak(np.abs(r.theta)).astype(complex), mean(r.cylinder_mean_Nm),
                  sections, {k: peak(v) for k, v in r.damper_power_W.items()},
                  {k: low(v) for k, v in r.permissible_power_W.items()},
                  {k: peak(v) for k, v in r.shear_stress_Pa.items()},
                  {k: peak(v) for k, v in r.deformation_pct.items()}, peak(r.overall_deg), checks)
    return env, {k: peak(v) for k, v in extra.items()}


def decimate_minmax(x: NDArray, y: NDArray, max_points: int = 2000) -> tuple[NDArray, NDArray]:
    """A line of at most ~``max_points`` that keeps every local extreme: min and max per bucket."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if x.size <= max_points:
        return x, y
    buckets = max_points // 2
    edges = np.linspace(0, x.size, buckets + 1).astype(int)
    xs, ys = [], []
    for a, b in zip(edges[:-1], edges[1:]):
        seg = y[a:b]
        i, j = a + int(np.argmin(seg)), a + int(np.argmax(seg))
        for k in sorted((i, j)):
            xs.append(x[k])
            ys.append(y[k])
    return np.array(xs), np.array(ys)
