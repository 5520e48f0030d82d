"""Timings of the condition-monitoring numerics: ``python -m tva_ros.condition.bench``.

Prints the median and the range over repeats of: the misfire detector per cycle (one cycle at
a time, as live, and batched, as offline), the order-based identification, the fatigue counter
per cycle, the whole per-cycle condition pipeline, the thermal step and the safe operating envelope (rubber damper, 1000 ... 2550 r/min).
"""
from __future__ import annotations

import time
from typing import Callable

import numpy as np

from tva_ros.condition.envelope import envelope_from_model, envelope_from_pressure
from tva_ros.condition.fatigue import FatigueMonitor
from tva_ros.condition.misfire import (
    MisfireDetector,
    identify_misfire,
    order_signatures,
)
from tva_ros.condition.thermal import FilmFeedback, ThermalModel
from tva_ros.core.config import load_config
from tva_ros.core.pipeline import Solver
from tva_ros.core.pressure import SyntheticPressure
from tva_ros.sim.perturbations import motored_traces_bar


def _time(fn: Callable[[], object], repeats: int = 5) -> tuple[float, float, float]:
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return float(np.median(out)), min(out), max(out)


def _row(what: str, seconds: tuple[float, float, float], per: int = 1, unit: str = 'us') -> None:
    scale = {'us': 1e6, 'ms': 1e3}[unit] / per
    med, lo, hi = (s * scale for s in seconds)
    print(f'{what:<66} {med:>9.2f} {unit}   ({lo:.2f} .. {hi:.2f})')


def main() -> None:
    rubber = load_config('rubber')
    engine = rubber.engine
    solver = Solver(rubber)
    model = SyntheticPressure(engine)
    rng = np.random.default_rng(0)
    speeds = np.linspace(1000.0, 2550.0, 1000)
    base = model.traces_bar(speeds, 1.0, 360)
    p = 1.0 + (base[:, None, :] - 1.0) * (1.0 + 0.03 * rng.standard_normal((1000, 6)))[..., None]
    t = np.cumsum(120.0 / speeds)
    print('condition monitoring timings (median, min .. max over 5 repeats)')

    def live_misfire():
        det = MisfireDetector(engine)
        for i in range(200):
            det.update(t[i], speeds[i], p[i])
    _row('misfire detector, one cycle per call, per cycle', _time(live_misfire), 200)
    _row('misfire detector, 1000 cycles per call, per cycle',
         _time(lambda: MisfireDetector(engine).update(t, speeds, p)), 1000)
    motored = motored_traces_bar(engine, speeds[:1], 1.0, 360)
    _row('order signatures at one speed (7 solves in one batch)',
         _time(lambda: order_signatures(solver, speeds[:1], base[:1], motored)))
    sig, healthy = order_signatures(solver, speeds[:1], base[:1], motored)
    theta = solver.solve(speeds[:1], p[:1]).theta[..., rubber.index(rubber.measurement_station)]
    _row('order-based identification, one cycle', _time(lambda: identify_misfire(theta, sig, healthy)))
    res = solver.solve(speeds, p)
    cycles = [res.cycle(i) for i in range(200)]

    def live_fatigue():
        mon = FatigueMonitor(rubber)
        for r in cycles:
            mon.update(r)
    _row('fatigue, one cycle per call (2 sections), per cycle', _time(live_fatigue), 200)
    _row('fatigue, 1000 cycles per call (2 sections), per cycle',
         _time(lambda: FatigueMonitor(rubber).update(res)), 1000)
    from tva_ros.condition.pipeline import ConditionMonitor

    def live_pipeline():
        mon = ConditionMonitor(rubber)
        for i, r in enumerate(cycles):
            mon.update(t[i], speeds[i], p[i], r)
    _row('condition pipeline (misfire, temperature, fatigue), one cycle per call', _time(live_pipeline), 200)
    _row('condition pipeline, 1000 cycles per call, per cycle',
         _time(lambda: ConditionMonitor(rubber).update(t, speeds, p, res)), 1000)
    thermal = ThermalModel(rubber.rubber_elements[0].thermal)
    _row('thermal step, one call', _time(lambda: thermal.step(60.0, 0.1, 300.0, 2000.0)))
    _row('thermal simulate, 10 000 steps in one call, per step',
         _time(lambda: thermal.simulate(np.full(10_000, 0.1), 300.0, 2000.0)), 10_000)
    viscous = load_config('viscous')
    trace = np.repeat(SyntheticPressure(viscous.engine).traces_bar(1300.0, 1.0, 360)[None], 6, axis=0)

    def feedback():
        fb = FilmFeedback(viscous)
        for _ in range(100):
            fb.step(10.0, 1300.0, trace)
    _row('film feedback dwell, 100 steps of 10 s (solver rebuilds), per step', _time(feedback, 3), 100, 'ms')
    grid = np.arange(1000.0, 2551.0, 10.0)
    _row('envelope from the pressure model, 156 speeds', _time(lambda: envelope_from_model(solver, model, grid), 3),
         1, 'ms')
    current = np.repeat(base[500][None], 6, axis=0)
    _row('envelope from the current pressure (6 rows), 156 speeds',
         _time(lambda: envelope_from_pressure(solver, current, grid), 3), 1, 'ms')


if __name__ == '__main__':
    main()
