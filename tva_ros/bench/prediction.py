"""The barred-range predictions with the envelope's advice, as ``tva analyze``'s helper runs them.

The cycles of the end-to-end bench's recording (``bench.end_to_end``: a run-up 1000 -> 2550
r/min, the synthetic 6 x 720 pressure with a cylinder spread, the rubber configuration) are fed
chunk by chunk (256 cycles, as ``tva analyze``) to ``monitoring.alarms.BarredPrediction``: its
CPU time split into the predictions (``predict_due``) and the rest (the envelope's advice and
the approach warning), and the verdicts' digest (every range, its worst check and value, the
advice), so that two code trees can be compared: ``--tree DIR`` runs each tree's tva_ros in
a fresh interpreter, the trees interleaved, ``--rounds`` times. Prints, never asserts.

    .venv/bin/python -m tva_ros.bench.prediction --cycles 5000 --tree /work/main --tree .
"""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

CHUNK = 256


def run_cycles(cycles: int, seed: int = 0, variant: str = 'rubber'):
    """(time_s, speed_rpm, pressures (cycles, 6, 720) bar) of the end-to-end bench's recording."""
    from tva_ros.core.config import load_config
    from tva_ros.core.pressure import SyntheticPressure
    engine = load_config(variant).engine
    spread = 1.0 + 0.02 * np.random.default_rng(seed).uniform(-1, 1, engine.cylinders)
    speeds = np.linspace(1000.0, 2550.0, cycles)
    traces = SyntheticPressure(engine).traces_bar(speeds, 1.0, 720)
    p = 1.0 + (traces[:, None, :] - 1.0) * spread[None, :, None]
    t = np.concatenate([[0.0], np.cumsum(120.0 / speeds[:-1])])
    return t, speeds, p


def measure(cycles: int, variant: str = 'rubber', film_ramp_C: tuple[float, float] | None = None) -> dict:
    """In this interpreter: the CPU of the predictions and of the whole ``BarredPrediction`` fed the run.

    ``film_ramp_C``: the viscous film's model temperature rising linearly over the run,
    quantised to 0.5 K as film feedback does (a prediction model per step)."""
    from tva_ros.core.config import load_config
    from tva_ros.core.pipeline import Solver
    from tva_ros.monitoring import alarms
    solver = Solver(load_config(variant))
    t, n, p = run_cycles(cycles, variant=variant)
    films = None
    if film_ramp_C is not None:
        films = np.round(np.linspace(film_ramp_C[0], film_ramp_C[1], cycles) / 0.5) * 0.5
    replay = alarms.AlarmReplay(solver)
    advisor = alarms.BarredPrediction(solver, replay.settings)
    predict_cpu = [0.0]
    plain = alarms.predict_due

    def timed(*args, **kw):
        c0 = time.process_time()
        out = plain(*args, **kw)
        predict_cpu[0] += time.process_time() - c0
        return out
    alarms.predict_due = timed
    digest, predictions, advised = hashlib.sha256(), 0, 0
    c0, w0 = time.process_time(), time.perf_counter()
    for k in range(0, cycles, CHUNK):
        sl = slice(k, k + CHUNK)
        due = replay.schedule(t[sl])
        out = advisor.chunk(t[sl], n[sl], due, p[sl], None if films is None else films[sl])
        predictions += len(due)
        for i in sorted(out):
            ranges, approach = out[i]
            advised += sum(1 for r in ranges if r.advice)
            digest.update(repr((k + i, [(r.low_rpm, r.high_rpm, int(r.level), r.check, f'{r.worst_value:.6g}',
                                         r.worst_speed_rpm, r.advice) for r in ranges],
                                approach and (approach.low_rpm, approach.high_rpm))).encode())
    total = time.process_time() - c0
    alarms.predict_due = plain
    return {'cycles': cycles, 'predictions': predictions, 'advised_ranges': advised,
            'cpu_s': total, 'wall_s': time.perf_counter() - w0, 'predict_cpu_s': predict_cpu[0],
            'advice_cpu_s': total - predict_cpu[0], 'digest': digest.hexdigest()[:16]}


def _in_tree(tree: Path, cycles: int, variant: str, film_ramp_C) -> dict:
    """``measure`` in a fresh interpreter importing the tva_ros of ``tree``."""
    call = f'm["measure"]({cycles}, {variant!r}, {film_ramp_C!r})'
    code = (f'import sys; sys.path.insert(0, {str(tree)!r}); import runpy; '
            f'm = runpy.run_path({__file__!r}); import json; print(json.dumps({call}))')
    env = {**os.environ, 'PYTHONPATH': str(tree)}
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, env=env, cwd=str(tree))
    if out.returncode:
        raise RuntimeError(f'{tree}: {out.stderr[-2000:]}')
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog='python -m tva_ros.bench.prediction', description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--cycles', type=int, default=5000)
    ap.add_argument('--tree', action='append', type=Path, help='a code tree to measure (repeatable); '
                    'default: this interpreter')
    ap.add_argument('--rounds', type=int, default=1)
    ap.add_argument('--config', default='rubber', help='shipped configuration (default rubber, as the end-to-end bench)')
    ap.add_argument('--film-ramp', type=float, nargs=2, metavar=('FROM_C', 'TO_C'),
                    help='the film model temperature over the run, 0.5 K steps (a viscous configuration)')
    args = ap.parse_args(argv)
    ramp = tuple(args.film_ramp) if args.film_ramp else None
    for r in range(args.rounds):
        for tree in args.tree or [None]:
            m = (measure(args.cycles, args.config, ramp) if tree is None
                 else _in_tree(tree.resolve(), args.cycles, args.config, ramp))
            load = ', '.join(f'{x:.2f}' for x in os.getloadavg())
            print(f'round {r + 1} {tree or "this"}: {m["predictions"]} predictions, CPU {m["cpu_s"]:.3f} s '
                  f'(predictions {m["predict_cpu_s"]:.3f} s = {1e3 * m["predict_cpu_s"] / max(m["predictions"], 1):.2f} '
                  f'ms each; advice and the rest {m["advice_cpu_s"]:.3f} s for {m["advised_ranges"]} advised ranges), '
                  f'wall {m["wall_s"]:.3f} s, verdicts {m["digest"]}; load {load}', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
