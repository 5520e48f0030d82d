"""Speed of the measured channel: encoder cycle -> orders beside the model, against ``Solver.solve`` of one cycle.

``bench_encoder()`` times, in one run, the one-cycle solve (the reference) and per wheel the
encoder work of one cycle as the solver node does it (the message decoded and validated, the
orders, the model beside, the residual: ``MeasuredChannel.process``), its order fit alone
(``cycle_orders_deg``), the same per cycle when a run is analysed in one batch, and the ratio
of each to the solve measured beside it (each repeat times the solve and the encoder work back
to back, so that a busy machine shifts both).
``bench_measured_wiring()`` adds the throughput of ``tva analyze`` on a run-up bag with and
without the encoder topic. ``tva bench`` prints both (``--skip encoder`` leaves them out).
Nothing is asserted: the numbers are for the reader. Run alone: ``python -m tva_ros.bench.encoder``
(``--quick``: fewer repeats; ``--wiring``: the wired rows only).
"""
from __future__ import annotations

import statistics
import time

import numpy as np

from tva_ros.bench.benchmark import Row, _timeit, print_machine_state, print_table
from tva_ros.core.config import load_config
from tva_ros.core.pipeline import Solver
from tva_ros.core.pressure import SyntheticPressure
from tva_ros.measurement.calibration import fit_cycles
from tva_ros.measurement.encoder import _g_geometry, analyse, cycle_orders_deg, speed_rate_rpm_per_s
from tva_ros.sim.encoder import Wheel, cycle_edges, ramp_cycles, run_edges, station_phasors

SPEED_RPM = 2000.0
RATE_RPM_PER_S = 25.0


def bench_wheels() -> list[Wheel]:
    """The four simulated wheels of issue 11."""
    return [Wheel.toothed(60, 2), Wheel.toothed(36, 1), Wheel.toothed(360), Wheel.zebra(90, joint_edges=2)]


def _paired(reference, work, repeat: int, number: int) -> tuple[list[float], list[float]]:
    """Seconds per call of ``reference`` and ``work``, timed back to back in each repeat."""
    ref, out = [], []
    for _ in range(repeat):
        ref += _timeit(reference, 1, number)
        out += _timeit(work, 1, number)
    return ref, out


def bench_encoder(repeat: int = 7, batch: int = 500, calibration: bool = True) -> list[Row]:
    """One-cycle solve (reference); per wheel the solver node's encoder work per cycle and the
    batched analysis per cycle, each with its ratio to the solve timed beside it; a damping fit
    on a 918-cycle run-up (``calibration``)."""
    from tva_ros.measurement.channel import MeasuredChannel
    from tva_ros.ros.messages import decode_encoder, encoder_message
    cfg = load_config('rubber')
    solver = Solver(cfg)
    p = np.tile(SyntheticPressure(cfg.engine).traces_bar(SPEED_RPM, 1.0, 720), (cfg.engine.cylinders, 1))
    res = solver.solve(SPEED_RPM, p)
    x = station_phasors(res)[0]
    channel = MeasuredChannel(cfg)

    def solve() -> None:
        solver.solve(SPEED_RPM, p, validated=True)            # as the solver node calls it
    rows = [Row('one-cycle solve, rubber, 1 deg (reference)', [t * 1e6 for t in _timeit(solve, repeat, 200)], 'us',
                'as the solver node: validated pressure in; orders, stations, loads, checks out')]
    rng = np.random.default_rng(0)
    for wheel in bench_wheels():
        wheel = wheel.with_pitch_errors(0.01, rng)
        msg = encoder_message(cycle_edges(wheel, SPEED_RPM, RATE_RPM_PER_S, x, rng=rng))
        n_edges = msg.layout.dim[1].size - 1

        def live() -> None:
            channel.process({channel.topics[0]: decode_encoder(msg)}, res)
        ref, enc = _paired(solve, live, repeat, 200)
        ratio = [e / r for e, r in zip(enc, ref)]
        rows.append(Row(f'encoder per cycle in the solver node, {wheel.name}', [t * 1e6 for t in enc], 'us',
                        f'{n_edges} edges: message decoded and validated, orders, model beside, residual; '
                        f'{statistics.median(ratio):.2f}x the solve beside it ({min(ratio):.2f} .. {max(ratio):.2f})'))
        cycle = decode_encoder(msg)
        ref, fit = _paired(solve, lambda: cycle_orders_deg(cycle.nominal_angle_deg, cycle.time_s, RATE_RPM_PER_S),
                           repeat, 200)
        ratio = [e / r for e, r in zip(fit, ref)]
        how = ('fixed-geometry estimator: one projection, the series inverted on a grid'
               if _g_geometry(cycle.nominal_angle_deg[:-1]) is not None else
               'least squares: sums, normal equations, Cholesky, phasors')
        rows.append(Row(f'  of which the order fit, {wheel.name}', [t * 1e6 for t in fit], 'us',
                        f'cycle_orders_deg alone ({how}); {statistics.median(ratio):.2f}x the solve beside it'))
        msgs = run_edges(wheel, np.full(batch, SPEED_RPM), RATE_RPM_PER_S, np.tile(x, (batch, 1)), rng=rng)
        number = max(1, 2000 // batch)
        ref, enc = _paired(solve, lambda: analyse(msgs[0, 0], msgs[:, 1], RATE_RPM_PER_S), max(3, repeat // 2), number)
        ratio = [e / batch / r for e, r in zip(enc, ref)]
        rows.append(Row(f'encoder cycle -> orders, {wheel.name}, batch of {batch}', [t / batch * 1e6 for t in enc],
                        'us/cycle', f'validated, one batch (as tva analyze); {statistics.median(ratio):.2f}x the solve '
                                    f'({min(ratio):.2f} .. {max(ratio):.2f})'))
    if calibration:
        none = load_config('none')
        speeds, rates = ramp_cycles(1000.0, 2550.0, 25.0)
        pressure = SyntheticPressure(none.engine).traces_bar(speeds, 1.0, 720)[:, None, :].repeat(6, axis=1)
        truth = station_phasors(Solver(none).solve(speeds, pressure))
        msgs = run_edges(Wheel.toothed(60, 2), speeds, rates, truth, rng=rng)
        m = analyse(msgs[0, 0], msgs[:, 1], speed_rate_rpm_per_s(msgs[:, 1, -1]))
        times = []
        for _ in range(max(1, repeat // 3)):
            t0 = time.perf_counter()
            fit_cycles(none, m.speed_rpm, pressure, m.amplitude_deg)
            times.append(time.perf_counter() - t0)
        rows.append(Row(f'damping fit, run-up of {speeds.size} cycles, none', times, 's',
                        'selection, least squares, cluster-robust std'))
    return rows


def bench_measured_wiring(repeat: int = 7, cycles_end_rpm: float = 2550.0) -> list[Row]:
    """The wired channel on a run-up: the solver node's per-cycle encoder work (decode the message,
    validate, orders, beside the model) against the solve of the same cycle, and the whole ``tva
    analyze`` (read, pair, solve, measure, alarms; no results bag, no plots) on the run-up's bag
    with and without the encoder topic, in cycles per second."""
    import tempfile
    from pathlib import Path

    from tva_ros.apps.analyze import analyze
    from tva_ros.measurement.channel import MeasuredChannel
    from tva_ros.ros.input_bag import write_input_bag
    from tva_ros.ros.messages import decode_encoder, encoder_message
    from tva_ros.sim.measured_run import measured_ramp
    cfg = load_config('rubber')
    solver = Solver(cfg)
    run = measured_ramp(cfg, {}, 1000.0, cycles_end_rpm, 25.0)
    k = len(run.speed_rpm) // 2
    res = solver.solve(run.speed_rpm[k], run.pressure_bar[k])
    msg = encoder_message(run.edges[k])
    channel = MeasuredChannel(cfg)

    def solve() -> None:
        solver.solve(run.speed_rpm[k], run.pressure_bar[k], validated=True)

    def per_cycle() -> None:
        channel.process({'/engine/crank_encoder': decode_encoder(msg)}, res)
    ref, enc = _paired(solve, per_cycle, repeat, 200)
    ratio = [e / r for e, r in zip(enc, ref)]
    rows = [Row('one-cycle solve, rubber (reference)', [x * 1e6 for x in ref], 'us', 'as the node'),
            Row('encoder per cycle in the solver node, 60-2', [x * 1e6 for x in enc], 'us',
                f'message decoded and validated, orders, model beside, residual; {statistics.median(ratio):.2f}x '
                f'the solve beside it')]
    with tempfile.TemporaryDirectory() as tmp:
        with_enc = write_input_bag(Path(tmp) / 'with', run)
        without = write_input_bag(Path(tmp) / 'without', run, encoder=False)
        rates: dict[str, list[float]] = {'with': [], 'without': []}
        for _ in range(max(1, repeat // 3)):           # alternate, so that a busy machine shifts both
            for name, bag in (('with', with_enc), ('without', without)):
                t0 = time.perf_counter()
                analyze(bag, cfg)
                rates[name].append(len(run.speed_rpm) / (time.perf_counter() - t0))
        slow = statistics.median(rates['with']) / statistics.median(rates['without'])
        rows.append(Row(f'tva analyze of {len(run.speed_rpm)} cycles, with the encoder topic', rates['with'],
                        'cycles/s', f'read, pair, solve, measure, alarms; {slow:.2f}x the throughput without'))
        rows.append(Row(f'tva analyze of {len(run.speed_rpm)} cycles, without (pressure and speed)',
                        rates['without'], 'cycles/s', 'read, pair, solve, alarms'))
    return rows


def main(argv: list[str] | None = None) -> int:
    import sys
    argv = sys.argv[1:] if argv is None else argv
    repeat = 3 if '--quick' in argv else 7
    print_machine_state('before')
    rows = [] if '--wiring' in argv else bench_encoder(repeat, 200 if '--quick' in argv else 500,
                                                       calibration='--quick' not in argv)
    rows += bench_measured_wiring(repeat, 1600.0 if '--quick' in argv else 2550.0)
    print_machine_state('after')
    print_table(rows, 'measured channel')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
