"""Which wheels the fixed-geometry order estimator is used on (evenly spaced ones, a zebra tape
with its butt joint; not 60-2 or 36-1): the numbers.

For each wheel of issue 11 (``bench_wheels()``) and a gapless 120-tooth wheel, cycles at
2000 r/min with 1.2 deg of 6th order (a resonance: the intermodulation G carries is largest)
plus smaller orders, clean and with each disturbance of the issue alone and all together (80 MHz
counter, 0.2 us jitter, 0.01 deg rms pitch errors; always a 25 r/min/s run-up): the largest
difference per order between the fixed-geometry estimator (``measurement.encoder``, forced on
every wheel whose edges allow its 97 unknowns, whatever its basis condition) and the exact least
squares, and the 99th percentile of each one's largest per-order error against the truth.
``speed()`` (``--speed``): per wheel, in one run, the solver node's encoder work per cycle
(``MeasuredChannel.process`` with the message decoded), the order fit alone
(``cycle_orders_deg``) and the batched analysis per cycle (``analyse`` of 200 cycles), each as
its ratio to the one-cycle solve timed beside it, with the estimator each wheel takes and with
the least squares forced (the code before the fixed-geometry estimator), alternated so that a
busy machine shifts both. ``harmonics()`` (``--harmonics``): the table of the module comment at
``encoder.G_HARMONICS``, the estimator with M harmonics and a ridge on those above order 12, on
60-2, 36-1, zebra 90 and other gapped wheels, at a resonance of order 6, 4.5 or 7.5, pitch errors
known. Nothing is asserted (test_measurement_g_estimator checks the wheels that use it). Run:
``python -m tva_ros.bench.encoder_estimators [--cycles N] [--speed [--cpu]] [--harmonics [--order K]]``
(``--cpu``: timed by the thread's CPU time, for a machine busy with other processes).
"""
from __future__ import annotations

import math

import numpy as np

from tva_ros.bench.encoder import bench_wheels
from tva_ros.core.excitation import ORDERS
from tva_ros.measurement import encoder
from tva_ros.sim.encoder import Wheel, run_edges

R2D = 180.0 / math.pi
RATE_RPM_PER_S = 25.0
CASES = {'clean': dict(counter_hz=None, jitter_s=0.0, pitch=0.0),
         '80 MHz counter': dict(jitter_s=0.0, pitch=0.0),
         '0.2 us jitter': dict(counter_hz=None, pitch=0.0),
         '0.01 deg pitch': dict(counter_hz=None, jitter_s=0.0, pitch=0.01),
         'all': dict(pitch=0.01)}


def resonance() -> np.ndarray:
    """(24,) rad: 1.2 deg of 6th order, 0.15 deg of 3rd, 0.05 deg of 0.5th, 0.03 deg of 12th."""
    x = np.zeros(len(ORDERS), dtype=complex)
    for order, amp_deg, phase in ((6.0, 1.2, 0.7), (3.0, 0.15, -1.2), (0.5, 0.05, 0.0), (12.0, 0.03, 2.0)):
        x[list(ORDERS).index(order)] = math.radians(amp_deg) * np.exp(1j * phase)
    return x


def forced_fixed_geometry(a_deg: np.ndarray, t_s: np.ndarray, rate: float) -> np.ndarray | None:
    """Phasors (B, 24) rad of the fixed-geometry estimator on any wheel (None: fewer edges than its
    unknowns), with the mean rotation of ``analyse``."""
    geo = encoder._g_build(a_deg[:-1], math.inf)
    if geo is None:
        return None
    alpha = rate * encoder.RPM_TO_RAD_S
    dur = t_s[:, -1:]
    u = t_s * ((4.0 * math.pi / dur - 0.5 * alpha * dur) + 0.5 * alpha * t_s) * R2D
    x, _, _, _ = encoder._g_fit(geo, (a_deg[None, :] - u)[:, :-1])
    return x / R2D


def exact(a_deg: np.ndarray, t_s: np.ndarray, rate: float) -> np.ndarray:
    real = encoder._g_geometry
    encoder._g_geometry = lambda *_: None
    try:
        return encoder.analyse(a_deg, t_s, rate, max_vibration_deg=None, max_residual_deg=None).phasor_rad
    finally:
        encoder._g_geometry = real


def compare(cycles: int = 100, seed: int = 1) -> list[str]:
    rng = np.random.default_rng(seed)
    x = resonance()
    lines = []
    for wheel in bench_wheels() + [Wheel.toothed(120)]:
        a = wheel.cycle_edges()[0][:-1]
        built = encoder._g_build(a, math.inf)
        head = (f'{wheel.name}: {a.size} edges, basis condition '
                + (f'{built.condition:.3g}, noise gain {built.noise_gain:.3g}' if built
                   else f'- (fewer edges than {encoder._G_UNKNOWNS} unknowns)')
                + f'; used: {"fixed geometry" if encoder._g_geometry(a) is not None else "least squares"}')
        lines.append(head)
        if built is None:
            continue
        for name, kw in CASES.items():
            kw = dict(kw)
            pitch = kw.pop('pitch')
            w = wheel.with_pitch_errors(pitch, rng) if pitch else wheel
            msgs = run_edges(w, np.full(cycles, 2000.0), RATE_RPM_PER_S, np.tile(x, (cycles, 1)), rng=rng, **kw)
            ref = exact(msgs[0, 0], msgs[:, 1], RATE_RPM_PER_S)
            got = forced_fixed_geometry(msgs[0, 0], msgs[:, 1], RATE_RPM_PER_S)
            diff = np.abs(got - ref).max(axis=0) * R2D
            err_g = np.percentile(np.abs(got - x).max(axis=1), 99) * R2D
            err_ls = np.percentile(np.abs(ref - x).max(axis=1), 99) * R2D
            lines.append(f'  {name:15s} |fixed - LS| max {diff.max():.2g} deg (order {ORDERS[np.argmax(diff)]:g}); '
                         f'p99 of the largest error against the truth: fixed {err_g:.2g}, LS {err_ls:.2g} deg')
    return lines


def speed(repeat: int = 7, cpu: bool = False) -> list[str]:
    """Per wheel the median same-run ratios to the solve (module docstring). ``cpu``: each timed
    by the CPU time of this thread (``time.thread_time``) instead of the wall clock, so that
    other processes on a busy machine shift neither (their cache traffic still does)."""
    import os
    import statistics
    import time
    import timeit

    from tva_ros.core.config import load_config
    from tva_ros.core.pipeline import Solver
    from tva_ros.core.pressure import SyntheticPressure
    from tva_ros.measurement.channel import MeasuredChannel
    from tva_ros.ros.messages import decode_encoder, encoder_message
    from tva_ros.sim.encoder import cycle_edges, station_phasors
    cfg = load_config('rubber')
    solver = Solver(cfg)
    p = np.tile(SyntheticPressure(cfg.engine).traces_bar(2000.0, 1.0, 720), (cfg.engine.cylinders, 1))
    res = solver.solve(2000.0, p)
    x = station_phasors(res)[0]
    channel = MeasuredChannel(cfg)
    rng = np.random.default_rng(0)
    real = encoder._g_geometry
    lines = [f'load average before: {", ".join(f"{v:.2f}" for v in os.getloadavg())}']

    clock = time.thread_time if cpu else time.perf_counter
    lines[0] += '; ' + ('CPU time of the thread' if cpu else 'wall clock')

    def per_call(f, n):
        return timeit.Timer(f, timer=clock).timeit(n) / n

    def solve():
        solver.solve(2000.0, p, validated=True)
    for wheel in bench_wheels():
        wheel = wheel.with_pitch_errors(0.01, rng)
        msg = encoder_message(cycle_edges(wheel, 2000.0, RATE_RPM_PER_S, x, rng=rng))
        cycle = decode_encoder(msg)
        msgs = run_edges(wheel, np.full(200, 2000.0), RATE_RPM_PER_S, np.tile(x, (200, 1)), rng=rng)
        work = {'live': (lambda: channel.process({channel.topics[0]: decode_encoder(msg)}, res), 300, 1),
                'fit': (lambda: encoder.cycle_orders_deg(cycle.nominal_angle_deg, cycle.time_s, RATE_RPM_PER_S), 300, 1),
                'batch': (lambda: encoder.analyse(msgs[0, 0], msgs[:, 1], RATE_RPM_PER_S), 3, 200)}
        ratios: dict[str, list[float]] = {}
        for _ in range(repeat):
            for name, (f, n, per) in work.items():
                for forced in (False, True):
                    encoder._g_geometry = (lambda *_: None) if forced else real
                    try:
                        ref = per_call(solve, 200)
                        ratios.setdefault(name + (' (least squares)' if forced else ''), []).append(
                            per_call(f, n) / per / ref)
                    finally:
                        encoder._g_geometry = real
        used = 'fixed geometry' if real(cycle.nominal_angle_deg[:-1]) is not None else 'least squares'
        lines.append(f'{wheel.name} ({used}): ' + ', '.join(f'{k} {statistics.median(v):.2f}x'
                                                            for k, v in ratios.items()))
    lines.append(f'load average after: {", ".join(f"{v:.2f}" for v in os.getloadavg())}')
    return lines


def _fixed_fit(a_deg: np.ndarray, harmonics: int, ridge: float) -> tuple[np.ndarray, np.ndarray]:
    """Projection (2M + 1, E) (interleaved G phasors, then the constant) of an M-harmonic fit with
    a ridge ``ridge`` x E / 2 on the harmonics above order 12, and its synthesis on the grid (2M, N)."""
    h = a_deg * math.pi / 360.0
    m = np.arange(1, harmonics + 1)
    basis = np.concatenate([np.cos(np.outer(h, m)), np.sin(np.outer(h, m)), np.ones((h.size, 1))], axis=1)
    high = np.concatenate([m > 24, m > 24, [False]])
    proj = np.linalg.solve(basis.T @ basis + np.diag(high * (ridge * h.size / 2.0)), basis.T)
    q = np.empty_like(proj)
    q[0:-1:2], q[1:-1:2], q[-1] = proj[:harmonics], -proj[harmonics:-1], proj[-1]
    g = 2.0 * math.pi * np.arange(encoder.G_GRID) / encoder.G_GRID
    synth = np.empty((2 * harmonics, g.size))
    synth[0::2], synth[1::2] = np.cos(np.outer(m, g)), -np.sin(np.outer(m, g))
    return q, synth


def _fixed_orders(a_deg: np.ndarray, t_s: np.ndarray, rate: float, fit: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Phasors (B, 24) rad of the fixed-geometry estimator with the projection ``fit``."""
    alpha = rate * encoder.RPM_TO_RAD_S
    dur = t_s[:, -1:]
    u = t_s * ((4.0 * math.pi / dur - 0.5 * alpha * dur) + 0.5 * alpha * t_s) * R2D
    g = ((a_deg[None, :] - u)[:, :-1] @ fit[0].T)[:, :-1] @ fit[1]
    pw = np.stack([g ** (n + 1) for n in range(encoder.G_TERMS)], axis=1)
    return (pw.reshape(g.shape[0], -1) @ encoder._G_ANALYSIS).view(complex) / R2D


def harmonics(cycles: int = 300, order: float = 6.0, ms: tuple[int, ...] = (24, 32, 36, 40, 48),
              ridges: tuple[float, ...] = (0.0, 0.01, 0.1)) -> list[str]:
    """Per wheel with a gap and M, ridge: |estimator - least squares| largest, p99 of each cycle's
    largest error against the truth and the fraction within 2 % + 0.004 deg, every disturbance
    with the pitch errors known (as learned), at 1.2 deg of ``order`` (0.15 deg of 3rd, 0.05 of
    0.5th, 0.03 of 12th)."""
    x = np.zeros(len(ORDERS), dtype=complex)
    for k, amp_deg, phase in ((order, 1.2, 0.7), (3.0, 0.15, -1.2), (0.5, 0.05, 0.0), (12.0, 0.03, 2.0)):
        x[list(ORDERS).index(k)] += math.radians(amp_deg) * np.exp(1j * phase)

    def scores(z: np.ndarray) -> tuple[float, float]:
        err = np.abs(z - x) * R2D
        return float(np.percentile(err.max(axis=1), 99)), float(np.mean(err <= 0.02 * np.abs(x) * R2D + 0.004))
    lines = [f'1.2 deg of order {order:g}, {cycles} cycles at 2000 r/min, every disturbance, pitch errors known']
    for wheel in [Wheel.toothed(60, 2), Wheel.toothed(36, 1), Wheel.zebra(90, joint_edges=2), Wheel.toothed(60, 1),
                  Wheel.zebra(90, joint_edges=1), Wheel.toothed(120, 2)]:
        rng = np.random.default_rng(1)
        w = wheel.with_pitch_errors(0.01, rng)
        msgs = run_edges(w, np.full(cycles, 2000.0), RATE_RPM_PER_S, np.tile(x, (cycles, 1)), rng=rng)
        msgs[:, 0] += w.pitch_error_deg[w.cycle_edges()[1]][None]          # the true angles
        a = msgs[0, 0]
        ref = exact(a, msgs[:, 1], RATE_RPM_PER_S)
        built = encoder._g_build(a[:-1], math.inf)
        p99, within = scores(ref)
        lines.append(f'{wheel.name}: {a.size - 1} edges, noise gain (M = 48) '
                     f'{"-" if built is None else f"{built.noise_gain:.3f}"}; least squares p99 {p99:.2e} deg, '
                     f'within {within:.1%}')
        for m in ms:
            if 2 * m + 1 >= a.size - 1:
                continue
            for r in ridges:
                got = _fixed_orders(a, msgs[:, 1], RATE_RPM_PER_S, _fixed_fit(a[:-1], m, r))
                p99, within = scores(got)
                lines.append(f'  M = {m}, ridge {r:g}: |G - LS| max {np.abs(got - ref).max() * R2D:.2e} deg, '
                             f'p99 {p99:.2e} deg, within {within:.1%}')
    return lines


def main(argv: list[str] | None = None) -> int:
    import sys
    argv = sys.argv[1:] if argv is None else argv
    if '--speed' in argv:
        print('\n'.join(speed(cpu='--cpu' in argv)))
        return 0
    if '--harmonics' in argv:
        order = float(argv[argv.index('--order') + 1]) if '--order' in argv else 6.0
        print('\n'.join(harmonics(int(argv[argv.index('--cycles') + 1]) if '--cycles' in argv else 300, order)))
        return 0
    cycles = int(argv[argv.index('--cycles') + 1]) if '--cycles' in argv else 100
    print('\n'.join(compare(cycles)))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
