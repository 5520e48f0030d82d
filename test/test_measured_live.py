"""The measured channel live: real node processes over real DDS (the session's ROS_DOMAIN_ID).

1. The chain source -> solver -> monitor with the source's encoder of a "true" engine whose
   first rubber ring has aged (20 % softer than configured): the solver publishes the measured
   orders, the residuals and a latched calibration that finds the ring at about 0.8 of its
   configured stiffness; the monitor raises the damper_health WARN.
2. live == offline: a bag made as a dyno records it (speed, encoder, pressure per cycle) is
   replayed into a solver process; the measured orders it publishes are those ``tva analyze``
   computes from the same bag.
3. Bad encoder input published into a solver process: wrong layout, non-increasing angles or
   times, too few edges, NaN, a message from another cycle: each counted with its reason in
   'tva_solver: encoder', the node alive, the good cycles around them measured.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')

from diagnostic_msgs.msg import DiagnosticStatus  # noqa: E402
from std_msgs.msg import Float64, Float64MultiArray  # noqa: E402

from tva_ros.apps.analyze import analyze  # noqa: E402
from tva_ros.apps.launcher import NodeSpec  # noqa: E402
from tva_ros.apps.live import node_specs  # noqa: E402
from tva_ros.core.config import load_config  # noqa: E402
from tva_ros.ros import topics as T  # noqa: E402
from tva_ros.ros.input_bag import write_input_bag  # noqa: E402
from tva_ros.ros.messages import decode_calibration, decode_labelled, encoder_message, pressure_message  # noqa: E402
from tva_ros.ros.replay import replay  # noqa: E402
from tva_ros.sim.encoder import Wheel, cycle_edges  # noqa: E402
from tva_ros.sim.measured_run import measured_ramp  # noqa: E402

from graph_support import NodeGraph, SpinningNode, kv, level_of, write_params  # noqa: E402

START_TIMEOUT_S = 40.0


class Probe(SpinningNode):
    def __init__(self, name='tva_measured_probe'):
        super().__init__(name)
        self.received: dict[str, list] = {}

    def listen(self, topic: T.Topic, depth: int = 1000) -> list:
        store = self.received.setdefault(topic.name, [])
        profile = T.qos_profile(topic.qos, depth=None if topic.qos == 'latched' else depth)
        self.node.create_subscription(T.message_class(topic.type), topic.name, store.append, profile)
        return store


@pytest.fixture
def probe():
    p = Probe()
    try:
        yield p
    finally:
        p.close()


@pytest.fixture
def graph():
    g = NodeGraph(stop_timeout_s=10.0)
    try:
        yield g
    finally:
        g.stop()


def encoder_status(diags: list) -> dict | None:
    for arr in reversed(diags):
        for s in arr.status:
            if s.name == 'tva_solver: encoder':
                return {'level': level_of(s), 'message': s.message, **kv(s)}
    return None


# --------------------------------------------------------------------------- 1. the chain, aged damper

def test_live_chain_calibrates_an_aged_damper(tmp_path, probe, graph):
    params = write_params(
        tmp_path / 'params.yaml', {'config': 'rubber'},
        tva_source=dict(profile='ramp', ramp_from_rpm=1850.0, ramp_to_rpm=2250.0, ramp_rate_rpm_per_s=50.0,
                        pressure_model='synthetic', load=1.0, time_scale=2.0, stop_at_end=False,
                        encoder_wheel='60-2', encoder_true_parameters='ring1.stiffness_rel=0.8'),
        tva_solver={'use_sim_time': True, 'calibration_period_cycles': 40},
        tva_monitor={'use_sim_time': True})
    amp = probe.listen(T.MEASURED_AMPLITUDE)
    phase = probe.listen(T.MEASURED_PHASE)
    resid = probe.listen(T.ORDER_RESIDUAL)
    cal = probe.listen(T.CALIBRATION)
    alarms = probe.listen(T.ALARM)
    diags = probe.listen(T.DIAGNOSTICS)
    probe.listen(T.PRESSURE)                      # the observer the source waits for
    specs = node_specs(params)
    graph.start([s for s in specs if s.name != 'source'])
    graph.wait(lambda: alarms, START_TIMEOUT_S, 'the monitor')
    graph.start([s for s in specs if s.name == 'source'])

    def calibrated():
        if not cal:
            return None
        c = decode_calibration(cal[-1])
        return c if c['ring1.stiffness_rel']['cycles_used'] >= 15 else None
    c = graph.wait(calibrated, 120.0, 'a calibration from 15 speed bins')
    k1, k2 = c['ring1.stiffness_rel'], c['ring2.stiffness_rel']
    print(f"\nlive: ring1 {k1['value']:.3f} +- {k1['std']:.3f}, ring2 {k2['value']:.3f} +- {k2['std']:.3f} "
          f"from {k1['cycles_used']:.0f} bins")
    assert abs(k1['value'] - 0.8) < 0.03 and abs(k2['value'] - 1.0) < 0.03 and k1['configured'] == 1.0
    # at full load the ring is overloaded too: the alarm says ERROR overload (which beats the
    # damper_health WARN, test_measured_channel); the monitor's damper_health status says why
    def health_status():
        for arr in reversed(diags):
            for s in arr.status:
                if s.name == 'tva_monitor: damper_health' and level_of(s) == DiagnosticStatus.WARN:
                    return s
        return None
    health = graph.wait(health_status, 20.0, 'the damper_health WARN status')
    print(f'damper health: {health.message}; alarm: {alarms[-1].message}')
    assert 'rubber ring ring1 stiffness at 8' in health.message and 'service' in health.message
    assert kv(alarms[-1])['kind'] == 'overload'
    # the aged ring moves the 3rd order's resonance: model and measurement disagree there (WARN)
    mismatch = [s for arr in diags for s in arr.status if s.name == 'tva_monitor: model_mismatch[pulley]']
    assert mismatch and any(level_of(s) == DiagnosticStatus.WARN for s in mismatch)
    print('model mismatch: ' + next(s.message for s in mismatch if level_of(s) == DiagnosticStatus.WARN))
    # the measured orders: 24 x 1 station, the residual beside them, and the encoder diagnostics
    # the k-th message of each (reliable) topic is the k-th measured cycle (the source runs on:
    # the last message of one topic may be a cycle ahead of the other's)
    k = min(len(amp), len(phase), len(resid)) - 1
    axes, a_k = decode_labelled(amp[k])
    assert axes[1] == ('station', ['pulley']) and a_k.shape == (24, 1) and np.all(np.isfinite(a_k))
    axes, r_k = decode_labelled(resid[k])
    assert r_k.shape == (24, 1, 4) and np.allclose(a_k[:, 0] - r_k[:, 0, 0], r_k[:, 0, 2], atol=1e-12)
    # amplitude and phase of the measurement and of the model give the published phasor residual
    axes, ph = decode_labelled(phase[k])
    assert axes[1] == ('station', ['pulley']) and ph.shape == (24, 1) and np.all(np.abs(ph) <= 180.0)
    measured = a_k[:, 0] * np.exp(1j * np.radians(ph[:, 0]))
    model = r_k[:, 0, 0] * np.exp(1j * np.radians(r_k[:, 0, 1]))
    np.testing.assert_allclose(np.abs(measured - model), r_k[:, 0, 3], atol=1e-9)
    # the solver's diagnostics come once a second: wait for one that counts more than 50 cycles
    st = graph.wait(lambda: (s := encoder_status(diags)) is not None and int(s['measured_cycles']) > 50 and s,
                    20.0, 'tva_solver: encoder with more than 50 measured cycles')
    assert st['edges_per_cycle[/engine/crank_encoder]'] == '116'


# --------------------------------------------------------------------------- 2. live == offline

@pytest.mark.parametrize('wheel_file', [False, True], ids=['plain', 'wheel-file'])
def test_replayed_bag_gives_the_offline_measurement(tmp_path, probe, graph, wheel_file):
    """With a wheel calibration file (encoder_pitch_files live, pitch= offline) the same numbers too."""
    cfg = load_config('rubber')
    run = measured_ramp(cfg, {'ring1.stiffness_rel': 0.8}, 1900.0, 2100.0, 100.0, seed=3, wheel_seed=8)
    bag = write_input_bag(tmp_path / 'bag', run)
    solver_params = {'use_sim_time': True}
    pitch = None
    if wheel_file:
        from tva_ros.measurement.encoder import speed_rate_rpm_per_s
        from tva_ros.measurement.wheel import learn_wheel, parse_pitch_files
        cal = measured_ramp(cfg, {}, 800.0, 900.0, 25.0, seed=4, wheel_seed=8)      # the same wheel
        path = learn_wheel(cal.edges[:, 0], cal.edges[:, 1], speed_rate_rpm_per_s(cal.edges[:, 1, -1]), None,
                           encoder_topic=T.ENCODER.name).save(tmp_path / 'wheel.yaml')
        solver_params['encoder_pitch_files'] = str(path)
        pitch = parse_pitch_files([str(path)], [T.ENCODER.name])
        plain = analyze(bag, cfg).measured.amplitude_deg
    offline = analyze(bag, cfg, pitch=pitch).measured
    if wheel_file:         # the file changes the integer orders (else this case would prove nothing)
        assert np.abs(offline.amplitude_deg - plain).max() > 1e-4
    amp = probe.listen(T.MEASURED_AMPLITUDE)
    params = write_params(tmp_path / 'p.yaml', {'config': 'rubber'}, tva_solver=solver_params)
    graph.start([NodeSpec('solver', [*node_specs(params)[0].argv])])
    modes = probe.listen(T.MODES)
    graph.wait(lambda: modes, START_TIMEOUT_S, 'the solver')
    counts = replay(bag, rate=1.0, quiet=True, wait_s=30.0)
    assert counts[T.ENCODER.name] == len(run.speed_rpm)
    graph.wait(lambda: len(amp) >= 0.95 * len(run.speed_rpm), 20.0, 'the measured orders of the replayed cycles')
    time.sleep(0.5)
    live = np.stack([decode_labelled(m)[1][:, 0] for m in amp])                     # (received, 24)
    off = offline.amplitude_deg[:, 0]                                               # (cycles, 24)
    # each live cycle is one offline cycle (DDS may drop one: the next is then measured with rate 0)
    diff = np.abs(live[:, None, :] - off[None, :, :]).max(axis=2)
    best = diff.min(axis=1)
    print(f'\n{len(live)} of {len(off)} cycles measured live; {np.mean(best < 1e-9):.1%} equal offline to 1e-9 deg')
    assert np.mean(best < 1e-9) >= 0.95 and len(np.unique(diff.argmin(axis=1))) == len(live)


# --------------------------------------------------------------------------- 3. bad encoder input

def test_bad_encoder_input_is_counted_and_the_node_lives(tmp_path, probe, graph):
    params = write_params(tmp_path / 'p.yaml', {'config': 'rubber'}, tva_solver={'calibrate': ''})
    graph.start([NodeSpec('solver', [*node_specs(params)[0].argv])])
    diags = probe.listen(T.DIAGNOSTICS)
    amp = probe.listen(T.MEASURED_AMPLITUDE)
    node = probe.node
    pub_s = node.create_publisher(Float64, T.SPEED.name, T.qos_profile(T.SPEED.qos, depth=50))
    pub_e = node.create_publisher(Float64MultiArray, T.ENCODER.name, T.qos_profile(T.ENCODER.qos, depth=50))
    pub_p = node.create_publisher(Float64MultiArray, T.PRESSURE.name, T.qos_profile(T.PRESSURE.qos, depth=50))
    graph.wait(lambda: diags and min(p.get_subscription_count() for p in (pub_s, pub_e, pub_p)) >= 1,
               START_TIMEOUT_S, 'the solver to subscribe')
    time.sleep(T.DISCOVERY_SETTLE_S)
    from tva_ros.core.pressure import SyntheticPressure
    trace = SyntheticPressure(load_config('rubber').engine).traces_bar(1800.0, 1.0, 720)
    good = cycle_edges(Wheel.toothed(60, 2), 1800.0, 0.0, np.zeros(24), rng=None)
    n = [0]

    def cycle(*encoders):
        n[0] += 1
        pub_s.publish(Float64(data=1800.0))
        time.sleep(0.01)
        for e in encoders:
            pub_e.publish(e)
            time.sleep(0.01)
        pub_p.publish(pressure_message(np.repeat(trace[None], 6, axis=0) + 1e-3 * n[0]))
        time.sleep(0.05)

    def bad(change):
        e = good.copy()
        change(e)
        return encoder_message(e)
    wrong = encoder_message(good)
    wrong.layout.dim[0].label = 'quantity:time_s,nominal_angle_deg'
    few = encoder_message(cycle_edges(Wheel.toothed(24, 1), 1800.0, 0.0, np.zeros(24), rng=None))
    other_speed = encoder_message(cycle_edges(Wheel.toothed(60, 2), 1900.0, 0.0, np.zeros(24), rng=None))
    cycle(encoder_message(good))
    for msg in (wrong, bad(lambda e: e[0].__setitem__(5, e[0][4])), bad(lambda e: e[1].__setitem__(7, e[1][6])),
                few, bad(lambda e: e[1].__setitem__(9, math.nan))):
        cycle(msg)                                             # 5 x 'encoder'
    cycle(encoder_message(good), encoder_message(good))        # two before one pressure: 'encoder_cycle'
    cycle(other_speed)                                         # 1900 r/min edges in an 1800 cycle: 'encoder_cycle'
    cycle(encoder_message(good))

    def counted():
        st = encoder_status(diags)
        return st if st and st['rejected[encoder]'] == '5' and st['rejected[encoder_cycle]'] == '2' \
            and int(st['measured_cycles']) >= 3 else None
    st = graph.wait(counted, 20.0, 'the bad encoder messages counted')
    print(f"\n{st['message']}")
    assert level_of_name(st['level']) == 'WARN' and 'rejected encoder 5, encoder_cycle 2' in st['message']
    assert 'expected "quantity:nominal_angle_deg,time_s"' in st['first_rejected[encoder]']
    assert 'two encoder messages before one pressure' in st['first_rejected[encoder_cycle]']
    assert len(amp) == 3                                       # the first, the double one's second, the last
    assert graph.exit_codes()['solver'] is None                # alive


def level_of_name(level: bytes) -> str:
    return {DiagnosticStatus.OK: 'OK', DiagnosticStatus.WARN: 'WARN'}.get(level, repr(level))


@pytest.mark.parametrize('param, words', [
    ('encoder_wheel:=abc', "encoder wheel 'abc'"),
    ('encoder_true_parameters:=ring1.stiffness_rel', "is not 'name=value'"),
    ('encoder_true_parameters:=nonsense=1.0', "unknown parameter 'nonsense'"),
])
def test_source_encoder_parameters_are_checked(param, words):
    import os
    import subprocess
    import sys
    out = subprocess.run([sys.executable, '-m', 'tva_ros.ros.nodes.source', '--ros-args', '-p', 'encoder_wheel:=60-2',
                          '-p', param], env=dict(os.environ), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and words in out.stdout + out.stderr, out.stdout + out.stderr


def test_solver_encoder_parameters_are_checked():
    import os
    import subprocess
    import sys
    for param, words in (('encoders:=/engine/x=rear', "unknown station 'rear'"),
                         ('calibrate:=nonsense', 'calibration parameter(s) nonsense unknown'),
                         ('encoder_pitch_files:=/nonexistent/wheel.yaml', 'wheel.yaml not found')):
        out = subprocess.run([sys.executable, '-m', 'tva_ros.ros.nodes.solver', '--ros-args', '-p', param],
                             env=dict(os.environ), capture_output=True, text=True, timeout=60)
        assert out.returncode == 2 and words in out.stdout + out.stderr, out.stdout + out.stderr
