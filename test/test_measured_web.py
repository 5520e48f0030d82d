"""The web dashboard's measured-channel panel: measured against model at the encoder station, the
calibration estimate and the damper health.

1. ``LiveState`` fed with the serialized measured messages of a real cycle hands the page exactly
   those numbers.
2. In headless Chromium (skips loudly without it, as test_web_dashboard), the panel shows the
   published measured and model amplitudes of the main orders, the calibration and the monitor's
   damper-health text.
"""
from __future__ import annotations

import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402

from tva_ros.apps import web_state as W  # noqa: E402
from tva_ros.core.config import load_config  # noqa: E402
from tva_ros.core.pipeline import Solver  # noqa: E402
from tva_ros.measurement.calibration import fit_cycles  # noqa: E402
from tva_ros.measurement.channel import MeasuredChannel  # noqa: E402
from tva_ros.measurement.encoder import EncoderCycle  # noqa: E402
from tva_ros.ros import topics as T  # noqa: E402
from tva_ros.ros.messages import MeasuredMessages  # noqa: E402
from tva_ros.sim.measured_run import measured_ramp  # noqa: E402

from test_web_dashboard import (B, Cycle, Publisher, all_messages, deserialize, open_page,  # noqa: E402,F401
                                pw, wait_value, web)


def measured_messages():
    """The measured messages of one cycle at 2000 r/min of an aged rubber damper, and a calibration."""
    cfg = load_config('rubber')
    run = measured_ramp(cfg, {'ring1.stiffness_rel': 0.8}, 1900.0, 2150.0, 50.0)
    res = Solver(cfg).solve(run.speed_rpm, run.pressure_bar)
    ch = MeasuredChannel(cfg)
    m, _ = ch.process_batch([{T.ENCODER.name: EncoderCycle.from_array(e)} for e in run.edges], res)
    cal = fit_cycles(cfg, run.speed_rpm, run.pressure_bar, m.amplitude_deg[:, 0], ['ring1.stiffness_rel'])
    mm = MeasuredMessages(m.stations)
    one = m.cycle(len(run.speed_rpm) // 2)
    msgs = dict(mm.messages(one))
    msgs[T.CALIBRATION.name] = mm.calibration(cal)
    return one, cal, msgs


def test_state_hands_the_page_the_measured_numbers():
    one, cal, msgs = measured_messages()
    state = W.LiveState(deserialize, speed_range_rpm=(1000.0, 2550.0))
    for name, msg in msgs.items():
        state.on_raw(name, serialize_message(msg), 1_000_000_000)
    state.tick()
    frame = state.frame(W.Cursor())
    topics = frame['topics']
    amp = topics[T.MEASURED_AMPLITUDE.name]['msg']
    assert amp['axes'][1]['names'] == ['pulley'] and amp['data'] == one.amplitude_deg[0, 0].tolist()
    resid = topics[T.ORDER_RESIDUAL.name]['msg']
    assert resid['shape'] == [24, 1, 4]
    assert np.array_equal(np.array(resid['data']).reshape(24, 4)[:, 0], one.model_amplitude_deg[0, 0])
    c = topics[T.CALIBRATION.name]['msg']
    assert c['axes'][0]['names'] == ['ring1.stiffness_rel'] and c['data'][0] == cal.value[0]


def test_page_shows_measured_model_calibration_and_damper_health(pw, web):
    one, cal, msgs = measured_messages()
    cycle = Cycle('rubber', 2000.0)
    base = all_messages(cycle, cycle.alarm(DiagnosticStatus.WARN, 'rubber ring ring1 stiffness at 80 %'))
    diag = base[T.DIAGNOSTICS.name]
    health = DiagnosticStatus(name='tva_monitor: damper_health', hardware_id='tva_ros', level=DiagnosticStatus.WARN,
                              message='rubber ring ring1 stiffness at 80 % of the configuration: service')
    health.values = [KeyValue(key='ring1.stiffness_rel.value', value=f'{cal.value[0]:.6g}')]
    arr = DiagnosticArray(status=list(diag.status) + [health])
    arr.header = diag.header
    base[T.DIAGNOSTICS.name] = arr
    base.update(msgs)
    pub = Publisher()
    try:
        pub.repeat(base)
        with B.browser(pw) as context:
            page = open_page(context, web.url)
            page.wait_for_function("() => document.querySelectorAll('#measured tbody tr').length === 5",
                                   timeout=30_000)
            wait_value(page, 'damper_health', "t.includes('stiffness at 80 %')")
            wait_value(page, 'calibration', "t.includes('ring1.stiffness_rel')")
            rows = page.evaluate("() => [...document.querySelectorAll('#measured tbody tr')]"
                                 ".map(r => [...r.children].map(td => td.textContent))")
            texts = page.evaluate("() => ['calibration', 'damper_health', 'measured_station'].map("
                                  "n => document.querySelector(`[data-tva=${n}]`).textContent)")
            page.locator('#panel-measured').screenshot(path=str(web_shot()))
    finally:
        pub.close()
    print(f'\n{rows}\n{texts}')
    main = [3.0, 4.5, 6.0, 7.5, 9.0]
    assert [float(r[0]) for r in rows] == main
    for r, k in zip(rows, main):
        j = int(2 * k) - 1
        assert float(r[1]) == pytest.approx(one.amplitude_deg[0, 0, j], rel=1e-3)
        assert float(r[2]) == pytest.approx(one.model_amplitude_deg[0, 0, j], rel=1e-3)
    assert texts[2] == 'pulley' and f'{cal.value[0]:.4g}' in texts[0] and texts[1].startswith('WARN')


def web_shot():
    from pathlib import Path
    out = Path(__file__).resolve().parents[1] / 'out'
    out.mkdir(exist_ok=True)
    return out / 'test_measured_web_panel.png'
