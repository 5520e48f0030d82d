"""``tva bench``: measured speed and memory of the core, the offline analysis and the live graph.

Every figure is the median and spread (min .. max) over repeated runs, printed as a table
with the machine's core count. Nothing here asserts a target: the numbers are for the reader.
"""
from __future__ import annotations

import math
import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import topics as T
from .analysis import Solver
from .config import VARIANTS, load_config
from .pressure import SyntheticPressure

NOMINAL_RPM = 2550.0


@dataclass
class Row:
    what: str
    values: list[float]
    unit: str
    note: str = ''

    def cells(self) -> tuple[str, str, str]:
        v = sorted(self.values)
        med = statistics.median(v)
        return (f'{med:.4g} {self.unit}', f'{v[0]:.4g} .. {v[-1]:.4g}', self.note)


def _timeit(fn, repeat: int, number: int) -> list[float]:
    """Seconds per call, one value per repeat (each the mean over ``number`` calls)."""
    fn()
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        out.append((time.perf_counter() - t0) / number)
    return out


def bench_core(repeat: int = 7) -> list[Row]:
    rows = []
    for variant in VARIANTS:
        cfg = load_config(variant)
        solver = Solver(cfg)
        model = SyntheticPressure(cfg.engine)
        for n_samples, label in ((720, '1 deg'), (7200, '0.1 deg')):
            p = np.tile(model.traces_bar(2000.0, 1.0, n_samples), (cfg.engine.cylinders, 1))
            t = _timeit(lambda: solver.solve(2000.0, p), repeat, 200)
            rows.append(Row(f'one-cycle solve, {variant}, {label}', [x * 1e6 for x in t], 'us',
                            'pressure trace in; orders, stations, loads, checks out'))
    speeds = np.linspace(1000.0, NOMINAL_RPM, 300)
    solvers = {v: Solver(load_config(v)) for v in VARIANTS}
    traces = {v: np.broadcast_to(SyntheticPressure(s.config.engine).traces_bar(speeds)[:, None, :],
                                 (300, s.config.engine.cylinders, 720)) for v, s in solvers.items()}
    total = np.zeros(repeat)
    for v, s in solvers.items():
        t = np.array(_timeit(lambda: s.solve(speeds, traces[v]), repeat, 3))
        total += t
        rows.append(Row(f'300-speed sweep, {v}', list(t * 1e3), 'ms', 'pressure given, all outputs'))
    rows.append(Row('300-speed sweep, all three variants', list(total * 1e3), 'ms'))
    return rows


def make_recording(path: Path, cycles: int, *, variant: str = 'rubber', n_samples: int = 720,
                   rpm: tuple[float, float] = (1000.0, NOMINAL_RPM), seed: int = 0) -> Path:
    """A long input-only recording (speed + pressure per cycle), written like the recorder does."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64

    from .bag import BagWriter
    from .messages import pressure_message
    cfg = load_config(variant)
    speeds = np.linspace(rpm[0], rpm[1], cycles)
    traces = SyntheticPressure(cfg.engine).traces_bar(speeds, 1.0, n_samples)
    spread = 1.0 + 0.02 * np.random.default_rng(seed).uniform(-1, 1, cfg.engine.cylinders)
    t_ns = 0
    with BagWriter(path) as w:
        w.add_topic(T.SPEED.name, T.SPEED.type, T.SPEED.qos)
        w.add_topic(T.PRESSURE.name, T.PRESSURE.type, T.PRESSURE.qos)
        for n, trace in zip(speeds, traces):
            p = 1.0 + (trace[None, :] - 1.0) * spread[:, None]
            w.write(T.SPEED.name, t_ns, bytes(serialize_message(Float64(data=float(n)))))
            w.write(T.PRESSURE.name, t_ns + 1000, bytes(serialize_message(pressure_message(p))))
            t_ns += int(120.0 / n * 1e9)
    return path
