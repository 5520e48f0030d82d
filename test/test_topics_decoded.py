"""Every solver output topic of the README's table, received over DDS from the solver node and
decoded, against an independent ``Solver.solve`` of the same cycle.

``/tva/order_phase`` with its convention: theta_j(phi) = sum_k A cos(k phi + phase), phi the
crank angle from cylinder 1 TDC, synthesised from the published amplitudes and phases over the
cycle, reproduces the solver's own angle Re(sum_k theta_k e^{i k phi}) (whose convention the
time-domain integration of test_core_timedomain.py checks) and its maximum the published
``/tva/overall_amplitude``. ``/tva/damper`` is empty without a damper. The inputs and the monitor's
topics are received by test_live.py, test_faults.py and test_replay.py (see the last test).
"""
from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip('rclpy')

from std_msgs.msg import Float64  # noqa: E402

from tva_ros.core.config import load_config  # noqa: E402
from tva_ros.core.excitation import ORDERS  # noqa: E402
from tva_ros.core.pipeline import Solver  # noqa: E402
from tva_ros.core.pressure import DigitisedPressure  # noqa: E402
from tva_ros.ros import topics as T  # noqa: E402
from tva_ros.ros.messages import axis_names, decode_labelled, pressure_message  # noqa: E402

SPEED = 1830.0
TEST_DIR = Path(__file__).resolve().parent


def received(variant: str, rclpy_context) -> tuple[dict, object]:
    """One cycle through a SolverNode over DDS: the last message of every solver output topic."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from tva_ros.ros.nodes.solver import SolverNode
    solver = SolverNode(context=rclpy_context, parameter_overrides=[Parameter('config', value=variant)])
    feeder, probe = Node('feeder', context=rclpy_context), Node('probe', context=rclpy_context)
    got: dict[str, object] = {}
    for topic in T.SOLVER_OUTPUTS:
        probe.create_subscription(T.message_class(topic.type), topic.name,
                                  lambda m, name=topic.name: got.__setitem__(name, m), T.qos_profile(topic.qos))
    speed = feeder.create_publisher(Float64, T.SPEED.name, T.qos_profile(T.SPEED.qos))
    pressure = feeder.create_publisher(T.message_class(T.PRESSURE.type), T.PRESSURE.name, T.qos_profile(T.PRESSURE.qos))
    ex = SingleThreadedExecutor(context=rclpy_context)
    for n in (solver, feeder, probe):
        ex.add_node(n)
    errors, stop = [], threading.Event()

    def spin():
        while not stop.is_set():
            try:
                ex.spin_once(timeout_sec=0.02)
            except Exception as exc:          # noqa: BLE001 - re-raised below
                errors.append(exc)
    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    p = np.repeat(DigitisedPressure().traces_bar(SPEED, 1.0, 720)[None, :], 6, axis=0)
    try:
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and not (pressure.get_subscription_count() and speed.get_subscription_count()
                                                   and probe.count_publishers(T.SUMMARY.name)):
            time.sleep(0.05)
        time.sleep(0.5)
        while time.monotonic() < deadline and len(got) < len(T.SOLVER_OUTPUTS):
            speed.publish(Float64(data=SPEED))
            time.sleep(0.005)
            pressure.publish(pressure_message(p))
            time.sleep(0.2)
        assert not errors, errors
        assert set(got) == {t.name for t in T.SOLVER_OUTPUTS}, sorted(set(t.name for t in T.SOLVER_OUTPUTS) - set(got))
    finally:
        stop.set()
        thread.join(timeout=5)
        for n in (solver, feeder, probe):
            n.destroy_node()
    return got, Solver(load_config(variant)).solve(SPEED, p)


@pytest.fixture(scope='module')
def rubber(rclpy_context):
    return received('rubber', rclpy_context)


@pytest.fixture(scope='module')
def no_damper(rclpy_context):
    return received('none', rclpy_context)


def test_order_phase_convention_reproduces_the_solver_angle(rubber):
    got, r = rubber
    a_axes, amp = decode_labelled(got[T.AMPLITUDE.name])
    (o_axis, orders), (s_axis, stations) = a_axes
    p_axes, phase = decode_labelled(got[T.PHASE.name])
    assert (o_axis, s_axis) == ('order', 'station') and p_axes == [(o_axis, orders), (s_axis, stations)]
    assert [float(o) for o in orders] == list(ORDERS) and stations == list(r.config.station_names)
    phi = np.linspace(0.0, 4 * math.pi, 7200, endpoint=False)            # 720 deg, 0 = cylinder 1 TDC
    k = np.asarray(ORDERS)[:, None, None]
    synth = np.sum(amp[:, None, :] * np.cos(k * phi[None, :, None] + np.radians(phase)[:, None, :]), axis=0)
    own = np.degrees(np.real(np.sum(r.theta[0][:, None, :] * np.exp(1j * k * phi[None, :, None]), axis=0)))
    np.testing.assert_allclose(synth, own, rtol=0, atol=1e-9 * np.abs(own).max())
    wrong_sign = np.sum(amp[:, None, :] * np.cos(k * phi[None, :, None] - np.radians(phase)[:, None, :]), axis=0)
    assert np.abs(wrong_sign - own).max() > 0.1 * np.abs(own).max()      # the check can tell the convention
    [(axis, names)], overall = decode_labelled(got[T.OVERALL.name])
    assert (axis, names) == ('station', stations)
    np.testing.assert_allclose(overall, np.abs(synth).max(axis=0), rtol=2e-3)   # max over the cycle
    np.testing.assert_allclose(overall, r.overall_deg[0], rtol=1e-12)


def test_loads_checks_and_scalars_decoded(rubber):
    got, r = rubber
    axes, sec = decode_labelled(got[T.SECTION_TORQUE.name])
    assert axes == [('section', ['front_end', 'rear_end']), ('quantity', ['peak', 'mean', 'vibratory_peak'])]
    for i, name in enumerate(('front_end', 'rear_end')):
        s = r.sections[name]
        np.testing.assert_allclose(sec[i], [s.peak_Nm[0], s.mean_Nm[0], s.vibratory_peak_Nm[0]], rtol=1e-12)
    axes, damper = decode_labelled(got[T.DAMPER.name])
    assert axes[0] == ('element', ['ring1', 'ring2'])
    np.testing.assert_allclose(damper[:, 0], [r.damper_power_W[e][0] for e in ('ring1', 'ring2')], rtol=1e-12)
    axes, checks = decode_labelled(got[T.CHECKS.name])
    core = len(r.checks)
    assert axes[0][1][:core] == [c.name for c in r.checks] and axes[1] == ('quantity', ['value', 'warn', 'error'])
    np.testing.assert_allclose(checks[:core], [[c.value[0], c.warn[0], c.error[0]] for c in r.checks], rtol=1e-12)
    # then the condition pipeline's damper temperature checks (issue 12): limits from the thermal
    # blocks, WARN at 90 % of the rise above ambient; a few seconds cannot heat a damper measurably
    thermal = {e.name: e.thermal for e in r.config.dampers if getattr(e, 'thermal', None) is not None}
    assert axes[0][1][core:] == [f'damper_temperature[{e}]' for e in thermal]
    for (value, warn, error), th in zip(checks[core:], thermal.values()):
        rise = th.max_temperature_C - th.ambient_temperature_C
        assert error == th.max_temperature_C and warn == pytest.approx(th.ambient_temperature_C + 0.9 * rise)
        assert th.ambient_temperature_C <= value < th.ambient_temperature_C + 0.5
    summary = dict(zip(got[T.SUMMARY.name].name, got[T.SUMMARY.name].position))
    assert got[T.SCALAR_SPEED.name].data == summary['speed_rpm'] == SPEED
    assert got[T.SCALAR_FRONT.name].data == summary['front_end_torque_Nm'] == pytest.approx(
        r.sections['front_end'].peak_Nm[0], rel=1e-12)
    assert got[T.SCALAR_REAR.name].data == summary['rear_end_torque_Nm'] == pytest.approx(
        r.sections['rear_end'].peak_Nm[0], rel=1e-12)
    assert got[T.SCALAR_DAMPER.name].data == summary['damper_power_W'] == pytest.approx(
        sum(r.damper_power_W[e][0] for e in ('ring1', 'ring2')), rel=1e-12)
    pulley = r.config.station_names.index('pulley')
    assert got[T.SCALAR_PULLEY.name].data == summary['pulley_max_amplitude_deg'] == pytest.approx(
        r.amplitude_deg[0][:, pulley].max(), rel=1e-12)
    axes, modes = decode_labelled(got[T.MODES.name])
    ref_modes = Solver(r.config).modes
    assert axes[0] == ('mode', ['0', 'I', 'II', 'III', 'IV', 'V', 'VI', 'VII', 'VIII', 'IX', 'X'][:len(ref_modes)])
    assert modes[0] == pytest.approx(0.0, abs=1e-6)                     # the rigid-body mode
    np.testing.assert_allclose(modes, [m.frequency_hz for m in ref_modes], rtol=1e-12)
    axes, crit = decode_labelled(got[T.CRITICAL.name])
    assert axes[1] == ('quantity', ['order', 'mode', 'speed_rpm', 'frequency_hz'])
    crit_ref = Solver(r.config).critical_speeds
    np.testing.assert_allclose(crit[:, 2], [c.speed_rpm for c in crit_ref], rtol=1e-12)


def test_damper_topic_empty_without_a_damper(no_damper):
    got, r = no_damper
    dim = got[T.DAMPER.name].layout.dim
    assert [axis_names(d) for d in dim][0] == ('element', []) and dim[0].size == 0
    assert list(got[T.DAMPER.name].data) == []
    assert got[T.SCALAR_DAMPER.name].data == 0.0
    assert r.config.dampers == ()


def test_every_topic_of_the_table_is_received_by_some_test():
    """The inputs and the monitor's outputs are subscribed in the live tests; the rest here."""
    here = {t.name for t in T.SOLVER_OUTPUTS}
    sources = {p.name: p.read_text(encoding='utf-8') for p in TEST_DIR.glob('test_*.py')}
    const = {t.name: name for name, t in vars(T).items() if isinstance(t, T.Topic)}
    for topic in T.ALL:
        if topic.name in here:
            continue
        users = [f for f, text in sources.items() if f'create_subscription' in text
                 and (f'T.{const[topic.name]}' in text or f"'{topic.name}'" in text)]
        assert users, f'no test subscribes to {topic.name}'
