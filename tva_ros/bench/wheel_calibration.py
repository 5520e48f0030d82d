"""Tooth-pitch compensation through the wired chain (issue 11): a calibration bag and a run-up bag
of the same simulated wheel, ``tva calibrate-wheel``, then ``tva analyze`` of the run-up with and
without ``--pitch-file``; measured.csv against the true engine's orders, per order.

    python -m tva_ros.bench.wheel_calibration [--out DIR]

The wheel: 60-2, 0.01 deg rms fixed pitch errors, 0.2 us jitter, 80 MHz counter (issue 11's
disturbances); the calibration run 800 -> 1000 r/min at 10 r/min/s, the run-up 1000 -> 2550
r/min at 25 r/min/s; the true engine has 3.0 Nms/rad absolute damping, the configuration the
shipped 2.0 (so the model subtracted during calibration is not the truth either).
"""
from __future__ import annotations

import argparse
import csv
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tva_ros.core.config import load_config
from tva_ros.core.excitation import ORDERS
from tva_ros.core.pipeline import Solver

TOL_ABS_DEG, TOL_REL = 0.004, 0.02     # issue 11's target: 2 % + 0.004 deg of the truth
CONFIG = 'none'
TRUTH = {'absolute_damping_Nms_per_rad': 3.0}
WHEEL_SEED = 101          # the wheel of test_measurement_encoder's 60-2 round trip (83 % without compensation there)


@dataclass
class ChainResult:
    truth_phasor_rad: np.ndarray        # (B, 24) the true engine at the pulley
    plain_phasor_rad: np.ndarray        # (B, 24) tva analyze without --pitch-file (measured.csv)
    compensated_phasor_rad: np.ndarray  # (B, 24) with --pitch-file
    summary: str                        # what tva calibrate-wheel printed

    def within(self, which: str) -> np.ndarray:
        """(B, 24) bool: complex error within 2 % + 0.004 deg of the true amplitude."""
        x = getattr(self, f'{which}_phasor_rad')
        true_amp = np.degrees(np.abs(self.truth_phasor_rad))
        return np.degrees(np.abs(x - self.truth_phasor_rad)) <= TOL_REL * true_amp + TOL_ABS_DEG


def read_measured(path: Path, n_cycles: int) -> np.ndarray:
    """measured.csv -> (B, 24) phasors (rad) in cycle order."""
    rows = list(csv.DictReader(open(path)))
    amp = np.array([float(r['amplitude_deg']) for r in rows]).reshape(n_cycles, len(ORDERS))
    phase = np.array([float(r['phase_deg']) for r in rows]).reshape(n_cycles, len(ORDERS))
    orders = np.array([float(r['order']) for r in rows]).reshape(n_cycles, len(ORDERS))
    if not np.array_equal(orders[0], np.asarray(ORDERS)):
        raise AssertionError('measured.csv rows are not cycle-major, orders 0.5 .. 12')
    return np.radians(amp) * np.exp(1j * np.radians(phase))


def run_chain(root: Path, *, seed: int = 6) -> ChainResult:
    """Make both bags under ``root``, run the verbs, compare with the truth."""
    import contextlib
    import io

    from tva_ros.apps import cli
    from tva_ros.ros.input_bag import write_input_bag
    from tva_ros.sim.encoder import station_phasors
    from tva_ros.sim.measured_run import measured_ramp
    cfg = load_config(CONFIG)
    cal = measured_ramp(cfg, TRUTH, 800.0, 1000.0, 10.0, seed=seed - 1, wheel_seed=WHEEL_SEED)
    run = measured_ramp(cfg, TRUTH, 1000.0, 2550.0, 25.0, seed=seed, wheel_seed=WHEEL_SEED)
    cal_bag = write_input_bag(root / 'calibration_run', cal)
    run_bag = write_input_bag(root / 'run_up', run)
    wheel = root / 'wheel.yaml'
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = cli.main(['calibrate-wheel', str(cal_bag), '--config', CONFIG, '--out', str(wheel)])
    if code != 0:
        raise RuntimeError(f'tva calibrate-wheel failed ({code}): {out.getvalue()}')
    for name, extra in (('plain', []), ('compensated', ['--pitch-file', str(wheel)])):
        with contextlib.redirect_stdout(io.StringIO()):
            code = cli.main(['analyze', str(run_bag), '--config', CONFIG, '--out', str(root / name), '--no-bag',
                             '--no-plots'] + extra)
        if code != 0:
            raise RuntimeError(f'tva analyze ({name}) failed ({code})')
    truth = station_phasors(Solver(run.true_config).solve(run.speed_rpm, run.pressure_bar))
    n = run.speed_rpm.size
    return ChainResult(truth, read_measured(root / 'plain' / 'measured.csv', n),
                       read_measured(root / 'compensated' / 'measured.csv', n), out.getvalue())


def table(result: ChainResult) -> str:
    """Per order: truth max, fraction within tolerance and the p99 complex error, without and with the file."""
    lines = [f'{"order":>5} | {"truth max deg":>13} | {"within, no file":>15} | {"within, file":>12} | '
             f'{"p99 err no file":>15} | {"p99 err file":>12}']
    true_amp = np.degrees(np.abs(result.truth_phasor_rad))
    ok_p, ok_c = result.within('plain'), result.within('compensated')
    err_p = np.degrees(np.abs(result.plain_phasor_rad - result.truth_phasor_rad))
    err_c = np.degrees(np.abs(result.compensated_phasor_rad - result.truth_phasor_rad))
    for j, k in enumerate(ORDERS):
        lines.append(f'{k:5.1f} | {true_amp[:, j].max():13.4f} | {ok_p[:, j].mean():15.1%} | '
                     f'{ok_c[:, j].mean():12.1%} | {np.percentile(err_p[:, j], 99):15.5f} | '
                     f'{np.percentile(err_c[:, j], 99):12.5f}')
    lines.append(f'  all | {"":13} | {ok_p.mean():15.2%} | {ok_c.mean():12.2%} |')
    return '\n'.join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--out', help='directory for the bags and outputs (default: a temporary one)')
    args = p.parse_args(argv)
    if args.out:
        root = Path(args.out)
        root.mkdir(parents=True, exist_ok=True)
        result = run_chain(root)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            result = run_chain(Path(tmp))
    print(result.summary)
    print(table(result))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
