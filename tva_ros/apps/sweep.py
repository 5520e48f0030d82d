"""Tables and the printed summary of a speed sweep (``tva sweep``) or a recorded run."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from tva_ros.core.pipeline import Results, Solver
from tva_ros.core.excitation import RESONANT_ORDERS
from tva_ros.core.limits import Level
from tva_ros.core.units import roman

def load_rows(results: Results):
    """(speed_rpm, name, value, unit, permissible) for every load, every speed."""
    series = []
    for check in results.checks:
        series.append((check.name, check.value, check.unit, check.error))
    overall = results.overall_deg
    for j, station in enumerate(results.station_names):
        series.append((f'overall_amplitude[{station}]', overall[:, j], 'deg', None))
    for i, n in enumerate(results.speed_rpm):
        for name, value, unit, perm in series:
            yield (float(n), name, float(value[i]), unit, '' if perm is None else float(perm[i]))


def write_sweep_tables(results: Results, solver: Solver, out: Path) -> None:
    """amplitudes.csv, loads.csv and modes.csv (columns fixed by the CLI contract)."""
    amp, phase = results.amplitude_deg, results.phase_deg
    with open(out / 'amplitudes.csv', 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(['speed_rpm', 'order', 'station', 'amplitude_deg', 'phase_deg'])
        for i, n in enumerate(results.speed_rpm):
            for k, order in enumerate(results.orders):
                for j, station in enumerate(results.station_names):
                    w.writerow([f'{n:g}', f'{order:g}', station, f'{amp[i, k, j]:.6g}', f'{phase[i, k, j]:.2f}'])
    with open(out / 'loads.csv', 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(['speed_rpm', 'name', 'value', 'unit', 'permissible'])
        for n, name, value, unit, perm in load_rows(results):
            w.writerow([f'{n:g}', name, f'{value:.6g}', unit, perm if perm == '' else f'{perm:.6g}'])
    with open(out / 'modes.csv', 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(['mode', 'frequency_hz'])
        for m in solver.modes:
            w.writerow([roman(m.number), f'{m.frequency_hz:.3f}'])


def worst_loads(results: Results) -> list[dict]:
    """For each check: its worst utilisation over the sweep, value, speed, limit and verdict."""
    rows = []
    for c in results.checks:
        i = int(np.argmax(c.utilisation))
        rows.append({'name': c.name, 'value': float(c.value[i]), 'unit': c.unit,
                     'speed_rpm': float(results.speed_rpm[i]), 'warn': float(c.warn[i]),
                     'limit': float(c.error[i]), 'utilisation': float(c.utilisation[i]),
                     'level': Level(int(c.level[i])).name})
    return rows


def sweep_summary(results: Results, solver: Solver) -> str:
    """Printed summary: critical speeds in range, then the worst value of each load."""
    lines = ['natural frequencies (Hz): ' + ', '.join(f'{roman(m.number)} {m.frequency_hz:.1f}'
                                                   for m in solver.modes[1:6])]
    resonant = [c for c in solver.critical_speeds if c.order in RESONANT_ORDERS]
    lines.append(f'critical speeds of orders {", ".join(f"{k:g}" for k in RESONANT_ORDERS)} (r/min): '
                 + ', '.join(f'{c.label} {c.speed_rpm:.0f}' for c in resonant))
    lines.append('')
    lines.append(f'{"load":34s} {"worst":>10s} {"unit":4s} {"at r/min":>8s} {"limit":>9s} {"used":>6s}  verdict')
    for r in worst_loads(results):
        verdict = {'OK': 'pass', 'WARN': 'pass (warn)', 'ERROR': 'FAIL'}[r['level']]
        lines.append(f'{r["name"]:34s} {r["value"]:10.4g} {r["unit"]:4s} {r["speed_rpm"]:8.0f} '
                     f'{r["limit"]:9.4g} {100 * r["utilisation"]:5.0f}%  {verdict}')
    return '\n'.join(lines)


def write_envelope(envelope, out: Path) -> Path:
    """envelope.csv: speed_rpm, safe_load (fraction of full load), limiting_check (fails above it)."""
    path = out / 'envelope.csv'
    with open(path, 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(['speed_rpm', 'safe_load', 'limiting_check'])
        for n, s, c in zip(envelope.speed_rpm, envelope.safe_load, envelope.limiting_check):
            # rounded down: a safe load as printed is safe (rounding up can cross the limit)
            w.writerow([f'{n:g}', f'{np.floor(s * 1e4) / 1e4:.4f}', c])
    return path


def envelope_summary(envelope) -> str:
    """The speed ranges where the envelope is below full load, each with its advice."""
    below = envelope.safe_load < envelope.max_load
    lines = ['safe operating envelope (highest load at which every check passes):']
    edges = np.flatnonzero(np.diff(np.concatenate([[0], below.astype(int), [0]])))
    if not edges.size:
        lines.append(f'  every speed passes at {100 * envelope.max_load:.0f} % load')
    for a, b in zip(edges[::2], edges[1::2]):
        lo, hi = float(envelope.speed_rpm[a]), float(envelope.speed_rpm[b - 1])
        i = a + int(np.argmin(envelope.safe_load[a:b]))
        lines.append(f'  {envelope.advice(lo, hi)} (lowest at {envelope.speed_rpm[i]:.0f} r/min: '
                     f'{envelope.limiting_check[i] or "-"})')
    return '\n'.join(lines)
