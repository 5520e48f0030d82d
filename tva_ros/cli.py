"""The ``tva`` command: offline analysis, the live launcher, replay, bag analysis and benchmarks."""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

from .config import ConfigError, load_config
from .excitation import ORDERS

SWEEP_BATCH = 64          # speeds per batched solve (a progress-bar step)


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a number') from None
    if not np.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f'{text!r} must be a positive number')
    return value


# --------------------------------------------------------------------------- modes

def cmd_modes(args: argparse.Namespace) -> int:
    from .analysis import Solver
    from .model import roman
    solver = Solver(load_config(args.config))
    cfg = solver.config
    if args.json:
        print(json.dumps({
            'config': cfg.source,
            'natural_frequencies_hz': [m.frequency_hz for m in solver.modes],
            'critical_speeds': [{'resonance': c.label, 'order': c.order, 'mode': c.mode,
                                 'speed_rpm': round(c.speed_rpm, 1), 'frequency_hz': round(c.frequency_hz, 2)}
                                for c in solver.critical_speeds],
        }, indent=2))
        return 0
    print(f'{cfg.engine.name}\n{cfg.source}: {len(cfg.stations)} stations ({", ".join(cfg.station_names)})\n')
    print('mode  frequency_hz')
    for m in solver.modes:
        print(f'{roman(m.number):>4}  {m.frequency_hz:12.1f}')
    lo, hi = cfg.engine.speed_min_rpm, cfg.engine.speed_max_rpm
    print(f'\ncritical speeds in {lo:.0f} .. {hi:.0f} r/min (order/mode):')
    print('order  ' + '  '.join(f'{roman(m.number):>7}' for m in solver.modes[1:]))
    table = {(c.order, c.mode): c.speed_rpm for c in solver.critical_speeds}
    for k in ORDERS:
        cells = [f'{table[(k, m.number)]:7.0f}' if (k, m.number) in table else '      -'
                 for m in solver.modes[1:]]
        if any(c.strip() != '-' for c in cells):
            print(f'{k:5g}  ' + '  '.join(cells))
    return 0


# --------------------------------------------------------------------------- sweep

def cmd_sweep(args: argparse.Namespace) -> int:
    from .analysis import Solver
    from .pressure import make_pressure_model
    from .sweep import write_sweep_tables, sweep_summary
    cfg = load_config(args.config)
    if args.rpm_max <= args.rpm_min:
        raise SystemExit(f'tva sweep: --rpm-max ({args.rpm_max:g}) must exceed --rpm-min ({args.rpm_min:g})')
    if args.load > 1.2:
        raise SystemExit(f'tva sweep: --load {args.load:g} above 1.2 is not a plausible engine load')
    speeds = np.arange(args.rpm_min, args.rpm_max + 0.5 * args.rpm_step, args.rpm_step)
    solver = Solver(cfg)
    pressure = make_pressure_model(args.pressure, cfg.engine)
    t0 = time.perf_counter()
    results = _sweep_with_progress(solver, speeds, pressure, args.load, args.samples)
    solve_s = time.perf_counter() - t0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_sweep_tables(results, solver, out)
    pngs = []
    if not args.no_plots:
        from .plots import plot_sweep_set
        pngs = plot_sweep_set(results, solver, out)
    print(f'{cfg.engine.name}: {cfg.variant} damper variant, {args.pressure} pressure, load {args.load:g}')
    print(f'{len(speeds)} speeds {speeds[0]:.0f} .. {speeds[-1]:.0f} r/min solved in {solve_s * 1e3:.0f} ms\n')
    print(sweep_summary(results, solver))
    print(f'\nwrote {out}/amplitudes.csv, loads.csv, modes.csv' + (f' and {len(pngs)} plots' if pngs else ''))
    return 0


def _sweep_with_progress(solver, speeds, pressure, load, n_samples):
    """Batched sweep; a progress bar when it takes more than a moment (large sweeps)."""
    from .analysis import concat_results
    batches = [speeds[i:i + SWEEP_BATCH] for i in range(0, len(speeds), SWEEP_BATCH)]
    if len(batches) <= 4:
        return solver.sweep(speeds, pressure, load, n_samples)
    from tqdm import tqdm
    parts = [solver.sweep(b, pressure, load, n_samples)
             for b in tqdm(batches, desc='sweep', unit='batch', disable=not sys.stderr.isatty())]
    return concat_results(parts)


# --------------------------------------------------------------------------- parser

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='tva', description=__doc__)
    sub = p.add_subparsers(dest='command', required=True)

    m = sub.add_parser('modes', help='natural frequencies and critical speeds of a configuration')
    m.add_argument('config', help="configuration YAML, or a shipped variant: none, viscous, rubber")
    m.add_argument('--json', action='store_true', help='machine-readable output')
    m.set_defaults(func=cmd_modes)

    s = sub.add_parser('sweep', help='steady-state response over a speed range: CSV tables, plots, summary')
    s.add_argument('config', help="configuration YAML, or a shipped variant: none, viscous, rubber")
    s.add_argument('--out', required=True, help='output directory')
    s.add_argument('--rpm-min', type=_positive, default=1000.0)
    s.add_argument('--rpm-max', type=_positive, default=2550.0)
    s.add_argument('--rpm-step', type=_positive, default=5.0)
    s.add_argument('--pressure', choices=('digitised', 'synthetic'), default='digitised')
    s.add_argument('--load', type=_positive, default=1.0, help='load factor (1 = full load)')
    s.add_argument('--samples', type=int, default=720, help='pressure samples per cycle')
    s.add_argument('--no-plots', action='store_true')
    s.set_defaults(func=cmd_sweep)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f'tva {args.command}: configuration error: {exc}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == '__main__':
    sys.exit(main())
