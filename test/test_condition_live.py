"""Condition monitoring live: source (misfiring cylinder 3), solver, monitor and recorder as real
processes over real DDS, then ``tva analyze`` of the recorded bag (live == offline).

Checked: the solver publishes /tva/cylinder_imep, /tva/damper_temperature and /tva/fatigue per
cycle (fatigue every 20 cycles); its misfire flags are the cycles the source made misfire
(motored trace: the source's own simulation); the monitor's /tva/alarm says
``misfire: cylinder 3 misfires (R per 1000 cycles)`` with kind ``misfire``, subject
``cylinder 3`` and R the solver's rate at that cycle; the solver's diagnostics count the misfires
per cylinder; ``tva analyze`` of the recording gives the same cylinder IMEP messages and fatigue
reports (1e-9) and the same damper temperatures (the steps are the cycles' durations; the live node uses
its clock, the analysis the bag's log times: equal but after a gap), and one events.csv row per
misfire.
"""
from __future__ import annotations

import csv
import re
import signal
import time

import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')

from tva_ros.apps.live import node_specs  # noqa: E402
from tva_ros.ros import topics as T  # noqa: E402

from graph_support import write_params  # noqa: E402
from test_live import STEADY_SOURCE, graph, probe, rel_close, start_staged  # noqa: E402,F401
from test_offline import read_topic, run_cli  # noqa: E402

CYCLES = 150
MISFIRE_CYL = 3


def _array(msg) -> np.ndarray:
    return np.asarray(msg.data, dtype=float)[msg.layout.data_offset:].reshape([d.size for d in msg.layout.dim])


def test_misfire_live_alarm_and_live_equals_analyze(tmp_path, probe, graph):
    record = tmp_path / 'bag'
    sim = {'use_sim_time': True}
    params = write_params(tmp_path / 'params.yaml', {'config': 'rubber'},
                          tva_source=dict(STEADY_SOURCE, speed_rpm=1100.0, time_scale=4.0, cycle_variation_pct=2.0,
                                          misfire_cylinder=MISFIRE_CYL, misfire_probability=0.1),
                          tva_solver=sim, tva_monitor=sim, tva_recorder=sim)
    specs = node_specs(params, record_dir=record)
    imep = probe.listen(T.CYLINDER_IMEP)
    alarms = probe.listen(T.ALARM)
    diags = probe.listen(T.DIAGNOSTICS)
    start_staged(graph, probe, specs)
    graph.wait(lambda: len(imep) >= CYCLES, 90.0, f'{CYCLES} /tva/cylinder_imep messages')
    graph.wait(lambda: any(m.message.startswith('misfire:') for _, m in alarms), 10.0, 'the misfire alarm')
    time.sleep(1.5)                                   # one more diagnostics period
    codes = graph.stop(signal.SIGINT)
    assert all(c == 0 for c in codes), (codes, graph.output())

    # the alarm: kind, subject, text and the rate of the solver at that cycle
    first = next(m for _, m in alarms if m.message.startswith('misfire:'))
    values = {kv.key: kv.value for kv in first.values}
    print(f'\nlive alarm: {first.message} (kind {values["kind"]}, subject {values["subject"]})')
    assert (values['kind'], values['subject']) == ('misfire', f'cylinder {MISFIRE_CYL}')
    m = re.fullmatch(rf'misfire: cylinder {MISFIRE_CYL} misfires \((\d+) per 1000 cycles\)', first.message)
    assert m, first.message
    recorded = [msg for _, msg in read_topic(record, T.CYLINDER_IMEP.name)]
    data = np.array([_array(msg) for msg in recorded])             # (S, 6, 7)
    flags = data[:, :, 3] > 0.5
    # the alarm's rate is the solver's rate of one of cylinder 3's misfire cycles (the first one
    # the monitor saw: a reliable topic, but the recorder may have matched it a moment later)
    rates = {round(r) for r in data[flags[:, MISFIRE_CYL - 1], MISFIRE_CYL - 1, 4]}
    assert int(m.group(1)) in rates, (m.group(1), sorted(rates))
    # only cylinder 3 misfires; a misfire cycle's gross IMEP is near zero against ~19 bar
    assert flags[:, MISFIRE_CYL - 1].sum() >= 3 and flags.sum() == flags[:, MISFIRE_CYL - 1].sum()
    assert (data[flags[:, MISFIRE_CYL - 1], MISFIRE_CYL - 1, 1] < 1.0).all()
    assert (data[~flags[:, MISFIRE_CYL - 1], MISFIRE_CYL - 1, 1] > 10.0).all()
    # the solver's diagnostics count them per cylinder
    cond = [s for _, arr in diags for s in arr.status if s.name == 'tva_solver: condition']
    last = {kv.key: kv.value for kv in cond[-1].values}
    assert int(last[f'misfires[cylinder {MISFIRE_CYL}]']) >= 1
    assert all(int(last[f'misfires[cylinder {q}]']) == 0 for q in range(1, 7) if q != MISFIRE_CYL)
    assert 'misfire: cylinder 3' in cond[-1].message

    # live == offline: analyze the recording
    out = tmp_path / 'analysis'
    code, stdout, stderr = run_cli(['analyze', record, '--out', out, '--no-plots'])
    assert code == 0, stderr
    offline = [msg for _, msg in read_topic(out / 'results_bag', T.CYLINDER_IMEP.name)]
    assert len(offline) == len(recorded), (f'{len(offline)} cycles analysed, {len(recorded)} recorded: the '
                                           f'recording misses inputs or outputs')
    for i, (g, w) in enumerate(zip(offline, recorded)):
        assert [d.label for d in g.layout.dim] == [d.label for d in w.layout.dim]
        rel_close(_array(g), _array(w), f'{T.CYLINDER_IMEP.name}[{i}]')
    fat_live = [_array(msg) for _, msg in read_topic(record, T.FATIGUE.name)]
    fat_off = [_array(msg) for _, msg in read_topic(out / 'results_bag', T.FATIGUE.name)]
    assert len(fat_live) == len(fat_off) == len(recorded) // 20
    for i, (g, w) in enumerate(zip(fat_off, fat_live)):
        rel_close(g, w, f'{T.FATIGUE.name}[{i}]')
    temp_live = np.array([_array(msg) for _, msg in read_topic(record, T.DAMPER_TEMPERATURE.name)])
    temp_off = np.array([_array(msg) for _, msg in read_topic(out / 'results_bag', T.DAMPER_TEMPERATURE.name)])
    assert temp_live.shape == temp_off.shape
    np.testing.assert_allclose(temp_off[:, :, 2], temp_live[:, :, 2], rtol=1e-9)     # damper power
    rise = temp_live[-1, 0, 0] - temp_live[0, 0, 0]
    print(f'ring1 film {temp_live[0, 0, 0]:.3f} -> {temp_live[-1, 0, 0]:.3f} C live, '
          f'{temp_off[-1, 0, 0]:.3f} C offline')
    assert rise > 0
    # the steps are the cycles' durations on both sides (the clocks only tell a gap), so the
    # temperatures agree unless the live solver lagged by more than gap_s (1 s) on the busy machine
    diff = np.abs(temp_off[:, :, 0] - temp_live[:, :, 0]).max()
    print(f'live - offline film temperature: max {diff:.2e} K')
    np.testing.assert_allclose(temp_off[:, :, 0], temp_live[:, :, 0], atol=0.02 * rise + 1e-6)
    with open(out / 'events.csv', newline='') as f:
        rows = [r for r in csv.DictReader(f) if r['kind'] == 'misfire']
    assert len(rows) == flags.sum()
    assert {r['subject'] for r in rows} == {f'cylinder {MISFIRE_CYL}'}


def test_film_feedback_live_solves_with_the_modelled_film_temperature(tmp_path, probe, graph):
    """Viscous damper, ``film_feedback``: a 1300 r/min dwell heats the film; each cycle's damper
    power is that of the solver with the film at the published ``model_C`` (recomputed here from
    the source's pressure), and the natural frequencies are republished as the film heats."""
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    from tva_ros.core.config import load_config
    from tva_ros.core.pipeline import Solver
    from tva_ros.core.pressure import SyntheticPressure
    sim = {'use_sim_time': True}
    params = write_params(tmp_path / 'params.yaml', {'config': 'viscous'},
                          tva_source=dict(STEADY_SOURCE, speed_rpm=1300.0, time_scale=10.0, samples_per_cycle=720),
                          tva_solver=dict(sim, film_feedback=True), tva_monitor=sim)
    specs = node_specs(params)
    temps = probe.listen(T.DAMPER_TEMPERATURE)
    damper = probe.listen(T.DAMPER)
    modes = probe.listen(T.MODES)
    start_staged(graph, probe, specs)
    # the first cycle is solved at the start temperature, the next with the film above the body
    graph.wait(lambda: len(temps) > 10 and _array(temps[-1][1])[0, 4] >= _array(temps[1][1])[0, 4] + 2.0, 90.0,
               'the modelled film 2 K warmer')
    client = AsyncParameterClient(probe.node, 'tva_solver')
    assert client.wait_for_services(timeout_sec=10.0)
    future = client.set_parameters([Parameter('film_temperature_C', Parameter.Type.DOUBLE, 80.0)])
    graph.wait(future.done, 10.0, 'the SetParameters response')
    refused = future.result().results[0]
    graph.stop(signal.SIGINT)
    assert not refused.successful and 'film_feedback' in refused.reason
    n = min(len(temps), len(damper))
    model_C = np.array([_array(m)[0, 4] for _, m in temps[:n]])
    power = np.array([_array(m)[0, 0] for _, m in damper[:n]])
    print(f'\nfilm (model) {model_C[0]:.1f} -> {model_C[-1]:.1f} C over {n} cycles; damper power '
          f'{power[0]:.1f} -> {power[-1]:.1f} W; natural frequencies published {len(modes)} times')
    cfg = load_config('viscous')
    trace = np.tile(SyntheticPressure(cfg.engine).traces_bar(1300.0, 1.0, 720), (6, 1))
    for k in sorted({0, n // 2, n - 1}):
        want = Solver(cfg.with_film_temperature(model_C[k])).solve(1300.0, trace).damper_power_W['viscous_damper'][0]
        rel_close([power[k]], [want], f'damper power at cycle {k} (film {model_C[k]} C)')
    assert len(set(model_C)) >= 4 and np.all(np.diff(model_C) >= 0)     # the quantisation's hysteresis: no flip-flop
    assert len(modes) >= 3
    first, last = _array(modes[0][1]), _array(modes[-1][1])
    assert not np.allclose(first, last)
