"""The ``tva`` command: offline analysis, the live launcher, replay, bag analysis and benchmarks.

Bad input (a ``TvaError``: broken configuration, missing bag, bad schedule, an option out of
range) is printed once, here, as ``tva <verb>: <message>`` with exit code 2; any other
exception is a bug and keeps its traceback. ``tva --debug <verb>`` shows the traceback of a
``TvaError`` too.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from tva_ros.core.config import VARIANT_TEXT, load_config
from tva_ros.core.errors import ParameterError, TvaError
from tva_ros.core.excitation import ORDERS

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
    from tva_ros.core.pipeline import Solver
    from tva_ros.core.units import roman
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
    from tva_ros.core.pipeline import Solver
    from tva_ros.core.pressure import make_pressure_model
    from tva_ros.apps.sweep import write_sweep_tables, sweep_summary
    cfg = load_config(args.config)
    if args.rpm_max <= args.rpm_min:
        raise ParameterError(f'--rpm-max ({args.rpm_max:g}) must exceed --rpm-min ({args.rpm_min:g})')
    if args.load > 1.2:
        raise ParameterError(f'--load {args.load:g} above 1.2 is not a plausible engine load')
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
        from tva_ros.apps.plots import plot_sweep_set
        pngs = plot_sweep_set(results, solver, out)
    variant = VARIANT_TEXT.get(cfg.variant, cfg.source)
    print(f'{cfg.engine.name}: {variant}, {args.pressure} pressure, load {args.load:g}')
    print(f'{len(speeds)} speeds {speeds[0]:.0f} .. {speeds[-1]:.0f} r/min solved in {solve_s * 1e3:.0f} ms\n')
    print(sweep_summary(results, solver))
    # the safe operating envelope of the same pressure model (tva_ros.condition.envelope)
    from tva_ros.apps.sweep import envelope_summary, write_envelope
    from tva_ros.condition.envelope import envelope_from_model
    envelope = envelope_from_model(solver, pressure, speeds, max_load=max(args.load, 1.0), n_samples=args.samples)
    write_envelope(envelope, out)
    if not args.no_plots:
        from tva_ros.apps.plots import plot_envelope
        pngs.append(plot_envelope(envelope, cfg, out / 'envelope.png'))
    print('\n' + envelope_summary(envelope))
    print(f'\nwrote {out}/amplitudes.csv, loads.csv, modes.csv, envelope.csv'
          + (f' and {len(pngs)} plots' if pngs else ''))
    return 0


def _sweep_with_progress(solver, speeds, pressure, load, n_samples):
    """Batched sweep; a progress bar when it takes more than a moment (large sweeps)."""
    from tva_ros.core.pipeline import concat_results
    batches = [speeds[i:i + SWEEP_BATCH] for i in range(0, len(speeds), SWEEP_BATCH)]
    if len(batches) <= 4:
        return solver.sweep(speeds, pressure, load, n_samples)
    from tqdm import tqdm
    parts = [solver.sweep(b, pressure, load, n_samples)
             for b in tqdm(batches, desc='sweep', unit='batch', disable=not sys.stderr.isatty())]
    return concat_results(parts)


# --------------------------------------------------------------------------- live

def _record_dir(arg: str | None, default_root: Path | None) -> Path | None:
    if arg:
        out = Path(arg)
    elif default_root is not None:
        out = default_root / time.strftime('tva_%Y%m%d_%H%M%S')
    else:
        return None
    if out.exists():
        raise ParameterError(f'recording directory {out} exists already: give a new one')
    out.parent.mkdir(parents=True, exist_ok=True)
    return out.resolve()


def _params_file(arg: str | None, default: str) -> Path:
    from tva_ros.core.shipped import shipped_path
    path = Path(arg) if arg else shipped_path('config', default)
    if not path.is_file():
        raise ParameterError(f'parameter file {path} not found')
    import yaml
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ParameterError(f'parameter file {path} is not valid YAML: {exc}') from None
    if not isinstance(data, dict) or not all(isinstance(v, dict) and 'ros__parameters' in v for v in data.values()):
        raise ParameterError(f'parameter file {path}: expected "<node name or /**>: ros__parameters: ..." entries')
    _check_node_inputs(data, path)
    return path.resolve()


def _check_node_inputs(data: dict, path: Path) -> None:
    """Load the configuration and the source's schedule file that the nodes will read, so that a
    broken one is reported here (ConfigError, ScheduleError) before any node is started."""
    from tva_ros.sim.schedule import load_schedule, resolve_schedule_path
    sections = {node.lstrip('/'): s['ros__parameters'] for node, s in data.items()
                if isinstance(s['ros__parameters'], dict)}
    common = sections.get('**', {})
    for config in {str(p['config']) for p in sections.values() if 'config' in p}:
        load_config(config)
    source = {**common, **sections.get('tva_source', {})}
    if source.get('profile') == 'schedule' and source.get('schedule_file'):
        load_schedule(resolve_schedule_path(str(source['schedule_file'])))


def _report_recording(record: Path | None) -> None:
    if record is None:
        return
    from tva_ros.bags import BagError, open_bag
    try:
        with open_bag(record) as bag:
            counts = bag.message_counts
        print(f'recording: {record} ({sum(counts.values())} messages on {len(counts)} topics)')
    except BagError as exc:
        print(f'recording: {record} could not be read back: {exc}', file=sys.stderr)


def _discovery(network: bool) -> None:
    """DDS discovery on this machine only, unless asked (or set by the user beforehand)."""
    if not network:
        os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')


def cmd_launch(args: argparse.Namespace) -> int:
    from tva_ros.apps.live import node_specs, run_live
    _discovery(args.network)
    params = _params_file(args.params, 'tva_params.yaml')
    record = _record_dir(args.record, None)
    specs = node_specs(params, record, restart_source=args.restart)
    print(f'tva launch: source, solver and monitor with {params}' + (f', recording to {record}' if record else '')
          + ' (Ctrl-C stops)')
    from tva_ros.apps.web_dashboard import dashboard_while
    with dashboard_while(args.dashboard, params):
        code, log, sup = run_live(specs, show_line=args.live, node_output=sys.stdout)
    for event in sup.events:
        print(f'node {event.name} exited with code {event.returncode} ({event.action})')
    _report_recording(record)
    return code


def cmd_demo(args: argparse.Namespace) -> int:
    from tva_ros.apps.live import node_specs, run_live
    _discovery(False)
    params = _params_file(args.params, 'demo_params.yaml')
    record = _record_dir(args.record, Path(args.out))
    overrides = {}
    if args.misfire:         # the source's misfire simulation: the cylinder's trace is the motored one
        overrides['source'] = [f'misfire_cylinder:={args.misfire}', f'misfire_probability:={args.misfire_probability}']
    specs = node_specs(params, record, overrides)
    log_path = (record.parent if record else Path(args.out)) / 'demo_nodes.log'
    print(f'tva demo: run-up of the rubber-damper engine through its critical speeds ({params.name})'
          + (f', cylinder {args.misfire} misfiring in {100 * args.misfire_probability:g} % of its cycles'
             if args.misfire else ''))
    print(f'node output in {log_path}; recording to {record}\n')
    from tva_ros.apps.web_dashboard import dashboard_while
    with open(log_path, 'w') as node_log, dashboard_while(args.dashboard, params):
        code, log, sup = run_live(specs, show_line=True, node_output=node_log)
    solved = log.cycles if log.solved is None else log.solved
    print(f'\n{solved} cycles solved (by the solver; {log.cycles} results seen by this console), '
          f'{log.engine_s:.1f} s of engine time')
    warn, error = log.first(1), log.first(2)
    for name, ev in (('first warning', warn), ('first overload error', error)):
        if ev is None:
            print(f'{name}: none')
        else:
            print(f'{name}: t={ev.engine_s:.1f} s at {ev.speed_rpm:.0f} r/min: {ev.message}')
    for k, (v, n) in sorted(log.maxima.items()):
        print(f'max {k:28s} {v:10.4g} at {n:.0f} r/min')
    misfire = log.first_kind('misfire')
    print(log.misfire_text() + (f'; first misfire alarm t={misfire.engine_s:.1f} s: {misfire.message}'
                                if misfire is not None else ''))
    for event in sup.events:
        if event.returncode != 0:
            print(f'node {event.name} exited with code {event.returncode}: see {log_path}')
    _report_recording(record)
    return code


# --------------------------------------------------------------------------- bags

def cmd_replay(args: argparse.Namespace) -> int:
    from tva_ros.ros.replay import parse_remaps, replay
    counts = replay(Path(args.bag), rate=args.rate, start_s=args.start, loop=args.loop,
                    remap=parse_remaps(args.remap), topics=args.topics, clock=not args.no_clock, wait_s=args.wait)
    print(f'published {sum(counts.values())} messages on {len(counts)} topics', file=sys.stderr)
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    from tva_ros.apps.analyze import run_analyze, summary_text
    from tva_ros.ros.replay import parse_remaps
    if len(args.bag) > 1 or args.workers is not None or args.scheduler is not None:
        return _analyze_fleet(args)
    cfg = load_config(args.config)
    from tva_ros.condition.pipeline import ConditionSettings
    a = run_analyze(Path(args.bag[0]), Path(args.out), cfg, parse_remaps(args.remap), plots=not args.no_plots,
                    results_bag=not args.no_bag, condition=ConditionSettings(film_feedback=args.film_feedback),
                    encoders=_encoder_specs(args.encoder, cfg),
                    pitch=_pitch_files(args.pitch_file, _encoder_specs(args.encoder, cfg), cfg))
    print(summary_text(a, Path(args.bag[0])))
    print(f'\nwrote {args.out}/: summary.txt, cycles.csv, amplitudes.csv, events.csv'
          + (', measured.csv' if a.measured is not None else '')
          + ('' if args.no_bag else ', results_bag/') + ('' if args.no_plots else ' and plots'))
    return 0


def _analyze_fleet(args: argparse.Namespace) -> int:
    """Several runs: one subfolder each, DIR/fleet.csv and DIR/fleet_trends.png."""
    import time

    from tva_ros.apps.fleet import run_fleet
    if args.remap:
        raise ParameterError('--remap applies to one bag; analyse runs with other topic names one by one')
    if args.film_feedback or args.encoder:
        raise ParameterError('--film-feedback and --encoder apply to one bag; analyse such runs one by one')
    load_config(args.config)                      # a bad configuration fails here, not in every worker
    t0 = time.perf_counter()
    _pitch_files(args.pitch_file, None, load_config(args.config))    # a bad file fails here, not in every worker
    rows = run_fleet(args.bag, args.out, args.config, workers=args.workers, scheduler=args.scheduler,
                     plots=not args.no_plots, results_bag=not args.no_bag, pitch_files=args.pitch_file or ())
    where = f'Dask scheduler {args.scheduler}' if args.scheduler else f'{args.workers or os.cpu_count()} local worker(s)'
    failed = [r for r in rows if r.get('failure')]
    print(f'{len(rows)} runs analysed in {time.perf_counter() - t0:.1f} s on {where}; '
          f'{len(failed)} failed')
    for r in rows:
        verdicts = [k for k, v in r.items() if k.startswith('verdict[') and v == 'FAIL']
        state = r['failure'] or ('FAIL: ' + ', '.join(v[8:-1] for v in verdicts) if verdicts else 'pass')
        print(f'  {r["run"]:24s} {r.get("cycles", 0):>7} cycles  {state}')
    print(f'\nwrote {args.out}/: fleet.csv' + ('' if args.no_plots else ', fleet_trends.png')
          + ' and one subfolder per run')
    return 1 if failed else 0
def _encoder_specs(items: list[str] | None, cfg):
    """--encoder TOPIC[=STATION] options -> EncoderSpecs (None: /engine/crank_encoder at the measurement station)."""
    from tva_ros.measurement.channel import parse_encoders
    return parse_encoders(','.join(items), cfg) if items else None


def cmd_calibrate(args: argparse.Namespace) -> int:
    from tva_ros.apps.calibrate import calibrate_bags, calibrate_peaks, write_calibration
    from tva_ros.core.errors import ParameterError
    cfg = load_config(args.config)
    fit = [n.strip() for n in args.fit.split(',') if n.strip()] if args.fit else None
    if args.peaks:
        if args.bags:
            raise ParameterError('give either bags or --peaks FILE, not both')
        run = calibrate_peaks(Path(args.peaks), cfg, fit, args.orders)
    else:
        if not args.bags:
            raise ParameterError('give one or more bags, or --peaks FILE')
        if not args.out and not args.write_config:
            raise ParameterError('--out DIR is required with bags (or --write-config FILE)')
        specs = _encoder_specs(args.encoder, cfg)
        run = calibrate_bags([Path(b) for b in args.bags], cfg, fit, specs, _pitch_files(args.pitch_file, specs, cfg))
    print(run.summary())
    for path in write_calibration(run, cfg, args.config, Path(args.out) if args.out else None,
                                  Path(args.write_config) if args.write_config else None):
        print(f'wrote {path}')
    return 0


def _pitch_files(items: list[str] | None, specs, cfg) -> dict | None:
    """--pitch-file [TOPIC=]FILE options -> topic -> WheelCalibration (None: none)."""
    if not items:
        return None
    from tva_ros.measurement.channel import default_encoders
    from tva_ros.measurement.wheel import parse_pitch_files
    return parse_pitch_files(items, [s.topic for s in (specs or default_encoders(cfg))])


def cmd_calibrate_wheel(args: argparse.Namespace) -> int:
    from tva_ros.apps.calibrate_wheel import calibrate_wheel
    cfg = load_config(args.config)
    specs = _encoder_specs([args.encoder] if args.encoder else None, cfg)
    cal = calibrate_wheel([Path(b) for b in args.bags], cfg, specs[0] if specs else None, args.config)
    print(cal.summary())
    print(f'wrote {cal.save(Path(args.out))}')
    return 0


def cmd_recover(args: argparse.Namespace) -> int:
    from tva_ros.bags import open_bag, recover_bag
    out = recover_bag(Path(args.bag), Path(args.out) if args.out else None)
    with open_bag(out) as bag:
        n = sum(bag.message_counts.values())
    print(f'recovered {n} messages into {out}')
    return 0


def cmd_topics(_args: argparse.Namespace) -> int:
    from tva_ros.ros.topics import markdown_table
    print(markdown_table())
    return 0


# --------------------------------------------------------------------------- parser

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='tva', description=__doc__.split('\n\n')[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--debug', action='store_true',
                   help='show the traceback of a bad-input error too (given before the verb)')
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

    la = sub.add_parser('launch', help='start source, solver and monitor as separate processes')
    la.add_argument('--params', help='ROS parameter file (default: the shipped tva_params.yaml)')
    la.add_argument('--record', help='record all tva topics to this new bag directory')
    la.add_argument('--live', action='store_true', help='print a live status line')
    la.add_argument('--restart', action='store_true',
                    help='restart the source too when it exits (solver, monitor and recorder always are)')
    la.add_argument('--network', action='store_true',
                    help='DDS discovery beyond this machine (an indicating system on another host); '
                         'default: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unless already set')
    la.add_argument('--dashboard', nargs='?', const='127.0.0.1:8080', metavar='[HOST:]PORT',
                    help='serve the live web dashboard (default http://127.0.0.1:8080/; localhost unless a HOST is given)')
    la.set_defaults(func=cmd_launch)

    d = sub.add_parser('demo', help='the live demo: accelerated run-up with alarms, recorded to MCAP')
    d.add_argument('--params', help='ROS parameter file (default: the shipped demo_params.yaml)')
    d.add_argument('--out', default='out', help='directory for the recording and the node log')
    d.add_argument('--record', help='recording directory (default: OUT/tva_<date>_<time>)')
    d.add_argument('--dashboard', nargs='?', const='127.0.0.1:8080', metavar='[HOST:]PORT',
                   help='serve the live web dashboard (default http://127.0.0.1:8080/; localhost unless a HOST is given)')
    d.add_argument('--misfire', type=int, default=0, metavar='CYLINDER',
                   help='let this cylinder misfire (the source simulation; 0 = none)')
    d.add_argument('--misfire-probability', type=float, default=0.05,
                   help='with --misfire: probability of a misfire per cycle (default 0.05)')
    d.set_defaults(func=cmd_demo)

    r = sub.add_parser('replay', help='play a recorded bag into the live graph (with /clock)')
    r.add_argument('bag', help='bag directory, or a single .mcap / .db3 file')
    r.add_argument('--rate', type=_positive, default=1.0, help='playback rate (2 = twice as fast)')
    r.add_argument('--start', type=float, default=0.0, help='skip the first S seconds')
    r.add_argument('--loop', action='store_true')
    r.add_argument('--remap', action='append', default=[], metavar='OLD:=NEW')
    r.add_argument('--topics', nargs='+', help='only these topics (e.g. the inputs, to feed a live solver)')
    r.add_argument('--no-clock', action='store_true', help='do not publish /clock')
    r.add_argument('--wait', type=float, default=None, metavar='S',
                   help='wait at most S seconds for the subscribers to match before playing (default 5; 0: at once)')
    r.set_defaults(func=cmd_replay)

    a = sub.add_parser('analyze', help='recompute a recorded run offline: results bag, tables, plots, summary')
    a.add_argument('bag', nargs='+', help='bag directory, or a single .mcap / .db3 file; several: one run each '
                   '(DIR/<run>/, DIR/fleet.csv, DIR/fleet_trends.png)')
    a.add_argument('--out', required=True, help='output directory')
    a.add_argument('--config', default='rubber', help='configuration to compute with (another damper variant)')
    a.add_argument('--remap', action='append', default=[], metavar='OLD:=NEW',
                   help='topic names in the bag that differ from /engine/speed, /engine/cylinder_pressure')
    a.add_argument('--no-plots', action='store_true')
    a.add_argument('--no-bag', action='store_true', help='do not write the results bag')
    a.add_argument('--workers', type=int, default=None, metavar='N',
                   help='several runs: local worker processes (default: one per core)')
    a.add_argument('--scheduler', default=None, metavar='ADDRESS',
                   help='several runs: a Dask distributed scheduler (tcp://host:8786) instead of local workers')
    a.add_argument('--film-feedback', action='store_true',
                   help='solve each cycle with the viscous film at its modelled temperature (as the solver '
                        'node with film_feedback)')
    a.add_argument('--encoder', action='append', metavar='TOPIC[=STATION]',
                   help='encoder topic and its station (default /engine/crank_encoder at the measurement station)')
    a.add_argument('--pitch-file', action='append', metavar='[TOPIC=]FILE',
                   help='wheel calibration of tva calibrate-wheel, applied to that encoder (no TOPIC: the topic it '
                        'was learned on, or the only encoder); refused for another wheel')
    a.set_defaults(func=cmd_analyze)

    cb = sub.add_parser('calibrate', help='fit absolute damping / damper condition to measured orders (bags or peaks)')
    cb.add_argument('bags', nargs='*', help='bags with an encoder topic (one estimate from all of them)')
    cb.add_argument('--config', default='rubber', help='configuration to calibrate (variant or YAML path)')
    cb.add_argument('--out', help='output directory: calibration.yaml')
    cb.add_argument('--peaks', help='CSV of measured resonance peaks: order,speed_rpm,amplitude_deg[,label]')
    cb.add_argument('--fit', help="parameters, comma-separated (default: no damper the absolute damping, a damper "
                                  "its condition; with --peaks the absolute damping)")
    cb.add_argument('--orders', type=float, nargs='+', help='with --peaks: only the peaks of these orders')
    cb.add_argument('--write-config', metavar='FILE', help='write a calibrated copy of the configuration')
    cb.add_argument('--encoder', action='append', metavar='TOPIC[=STATION]', help='as for analyze')
    cb.add_argument('--pitch-file', action='append', metavar='[TOPIC=]FILE', help='as for analyze')
    cb.set_defaults(func=cmd_calibrate)

    cw = sub.add_parser('calibrate-wheel', help="learn an encoder wheel's tooth-pitch errors from a calibration run",
                        description='Learn the tooth-pitch errors of an encoder wheel from calibration bags (the same '
                        'wheel, a low-vibration run: motored, or low speed far from resonances). Each edge\'s '
                        'deviation from the mean rotation is averaged over the cycles after subtracting the model\'s '
                        'predicted vibration of each cycle; the model\'s error then enters the file only times the '
                        'small vibration of that run. Prints the rms pitch error, the per-edge standard error, the '
                        'largest model vibration at an integer order and a warning when the run is not a good '
                        'calibration run. Apply the file with the pitch-file option of tva analyze or the solver '
                        'parameter encoder_pitch_files.')
    cw.add_argument('bags', nargs='+', help='calibration bags with the encoder topic (one wheel)')
    cw.add_argument('--config', default='rubber', help='configuration whose model vibration is subtracted')
    cw.add_argument('--out', required=True, help='wheel calibration file to write (YAML)')
    cw.add_argument('--encoder', metavar='TOPIC[=STATION]',
                    help='the encoder (default /engine/crank_encoder at the measurement station)')
    cw.set_defaults(func=cmd_calibrate_wheel)

    rc = sub.add_parser('recover', help='rebuild index, summary and metadata.yaml of a bag cut short')
    rc.add_argument('bag')
    rc.add_argument('--out', help='output bag directory (default: <bag>_recovered)')
    rc.set_defaults(func=cmd_recover)

    sub.add_parser('bench', add_help=False, help='benchmark: core solve, sweeps, analyze, live latency, openTorsion')

    tp = sub.add_parser('topics', help='the topic contract as a Markdown table')
    tp.set_defaults(func=cmd_topics)

    db = sub.add_parser('dashboard', add_help=False,
                        help='live web dashboard (http://127.0.0.1:8080/) and Foxglove WebSocket bridge for the tva topics')
    db.set_defaults(func=None)
    return p


def _own_parser(verb: str):
    """The main() of a verb that parses its own arguments, or None."""
    if verb == 'dashboard':                     # tva dashboard [--host H] [--port P] ...
        from tva_ros.apps.dashboard import main
        return main
    if verb == 'bench':                         # tva bench [--quick] [--skip ...]
        from tva_ros.bench.benchmark import main
        return main
    return None


def main(argv: list[str] | None = None) -> int:
    """Run one verb; a ``TvaError`` becomes ``tva <verb>: <message>`` on stderr and exit code 2."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = argv[:1] == ['--debug']
    if debug:
        argv = argv[1:]
    verb = argv[0] if argv else ''
    own = _own_parser(verb)
    try:
        if own is not None:
            return own(argv[1:])
        args = build_parser().parse_args(['--debug'] * debug + argv)
        verb = args.command
        return args.func(args)
    except TvaError as exc:
        if debug:
            raise
        print(f'tva {verb}: {exc}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == '__main__':
    sys.exit(main())
