"""Speed of the measured channel: encoder cycle -> orders, against ``Solver.solve`` of one cycle.

``bench_encoder()`` prints a table (median and spread over repeats, as ``tva bench``) and
returns its rows, for ``tva bench`` to include. Nothing is asserted: the numbers are for the
reader. Run alone: ``python -m tva_ros.bench.encoder``; ``bench_measured_wiring()`` (``--wiring``)
times the channel as wired into the solver node and ``tva analyze``.
"""
from __future__ import annotations

import time

import numpy as np

from tva_ros.bench.benchmark import Row, _timeit, print_machine_state, print_table
from tva_ros.core.config import load_config
from tva_ros.core.pipeline import Solver
from tva_ros.core.pressure import SyntheticPressure
from tva_ros.measurement.calibration import fit_cycles
from tva_ros.measurement.encoder import EncoderCycle, analyse, speed_rate_rpm_per_s
from tva_ros.sim.encoder import Wheel, cycle_edges, ramp_cycles, run_edges, station_phasors


def bench_encoder(repeat: int = 7, batch: int = 500, calibration: bool = True) -> list[Row]:
    """One-cycle solve (reference), one-cycle encoder analysis per wheel (validation included),
    the same per cycle in batches of ``batch``, and a damping fit on a 918-cycle run-up."""
    cfg = load_config('rubber')
    solver = Solver(cfg)
    p = np.tile(SyntheticPressure(cfg.engine).traces_bar(2000.0, 1.0, 720), (cfg.engine.cylinders, 1))
    rows = [Row('one-cycle solve, rubber, 1 deg (reference)',
                [x * 1e6 for x in _timeit(lambda: solver.solve(2000.0, p), repeat, 200)], 'us',
                'pressure trace in; orders, stations, loads, checks out')]
    x = station_phasors(solver.solve(2000.0, p))[0]
    rng = np.random.default_rng(0)
    for wheel in (Wheel.toothed(60, 2), Wheel.toothed(36, 1), Wheel.toothed(360)):
        wheel = wheel.with_pitch_errors(0.01, rng)
        msg = cycle_edges(wheel, 2000.0, 25.0, x, rng=rng)
        n_edges = msg.shape[1] - 1

        def one() -> None:
            c = EncoderCycle.from_array(msg)
            analyse(c.nominal_angle_deg, c.time_s, 25.0, validate=False)
        rows.append(Row(f'encoder cycle -> orders, {wheel.name}, one cycle',
                        [t * 1e6 for t in _timeit(one, repeat, 200)], 'us',
                        f'{n_edges} edges; (2, E) array in, validated; 24 orders out'))
        msgs = run_edges(wheel, np.full(batch, 2000.0), 25.0, np.tile(x, (batch, 1)), rng=rng)
        t = _timeit(lambda: analyse(msgs[0, 0], msgs[:, 1], 25.0), max(3, repeat // 2), 1)
        rows.append(Row(f'encoder cycle -> orders, {wheel.name}, batch of {batch}',
                        [v / batch * 1e6 for v in t], 'us/cycle', 'validated, one batch'))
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
    """The wired channel: the solver node's per-cycle encoder work (decode the message, validate,
    orders, beside the model) against the solve of the same cycle, and ``tva analyze`` throughput
    on a run-up bag with and without the encoder topic (no results bag, no plots)."""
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
    rows = [Row('one-cycle solve, rubber (reference)',
                [x * 1e6 for x in _timeit(lambda: solver.solve(run.speed_rpm[k], run.pressure_bar[k],
                                                               validated=True), repeat, 200)], 'us', 'as the node')]

    def per_cycle() -> None:
        channel.process({'/engine/crank_encoder': decode_encoder(msg)}, res)
    rows.append(Row('encoder per cycle in the solver node, 60-2', [x * 1e6 for x in _timeit(per_cycle, repeat, 200)],
                    'us', 'message decoded and validated, orders, model beside, residual'))
    with tempfile.TemporaryDirectory() as tmp:
        with_enc = write_input_bag(Path(tmp) / 'with', run)
        without = write_input_bag(Path(tmp) / 'without', run, encoder=False)
        for name, bag in (('with the encoder topic', with_enc), ('without (pressure and speed)', without)):
            times = []
            for _ in range(max(1, repeat // 3)):
                t0 = time.perf_counter()
                analyze(bag, cfg)
                times.append(time.perf_counter() - t0)
            rows.append(Row(f'tva analyze of {len(run.speed_rpm)} cycles, {name}',
                            [len(run.speed_rpm) / t for t in times], 'cycles/s', 'read, pair, solve, measure, alarms'))
    return rows


def main(argv: list[str] | None = None) -> int:
    import sys
    argv = sys.argv[1:] if argv is None else argv
    print_machine_state('before')
    rows = bench_measured_wiring() if '--wiring' in argv else bench_encoder()
    print_machine_state('after')
    print_table(rows, 'measured channel')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
