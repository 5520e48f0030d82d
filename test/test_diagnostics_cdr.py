"""/diagnostics and /tva/alarm of the results bag encoded from status fields (``diagnostic_array_cdr``,
``status_cdr``) against the message path: rclpy messages serialized by rclpy.

rclpy leaves the CDR alignment padding uninitialised (its bytes differ between two calls), so the
message path's bytes are compared with their padding zeroed: deserialized and serialized again by
rosbags, which writes zeros. Every other byte must be equal.
"""
from __future__ import annotations

import itertools
import os

os.environ.setdefault('TVA_ANALYZE_PROCESSES', '1')

import pytest  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402

from tva_ros.bags.common import typestore  # noqa: E402
from tva_ros.core.config import load_config  # noqa: E402
from tva_ros.core.limits import Level  # noqa: E402
from tva_ros.ros import topics as T  # noqa: E402
from tva_ros.ros.diagnostics import (DIAG_LEVEL, HARDWARE_ID, StatusFields, alarm_status,  # noqa: E402
                                     check_fields, diagnostic_array_cdr, status_cdr, status_fields)

STORE = typestore()
ARRAY, STATUS = 'diagnostic_msgs/msg/DiagnosticArray', 'diagnostic_msgs/msg/DiagnosticStatus'


def _zero_padded(raw: bytes, msgtype: str) -> bytes:
    """rclpy's bytes with the alignment padding zeroed (rosbags' serializer writes zeros)."""
    return bytes(STORE.serialize_cdr(STORE.deserialize_cdr(raw, msgtype), msgtype))


def _array(stamp_ns: int, statuses: list[DiagnosticStatus], frame_id: str = '') -> DiagnosticArray:
    arr = DiagnosticArray(status=statuses)
    arr.header.stamp.sec, arr.header.stamp.nanosec = stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000
    arr.header.frame_id = frame_id
    return arr


def _message_path_check_status(name, level, value, warn, error, speed_rpm) -> DiagnosticStatus:
    """``check_status`` as it was before the fields (the reference, kept independent here)."""
    st = DiagnosticStatus(name=f'tva_monitor: {name}', hardware_id=HARDWARE_ID)
    st.level = DIAG_LEVEL[level]
    st.message = f'{value:.4g} ({100 * value / error:.0f} % of limit {error:.4g})'
    st.values = [KeyValue(key=k, value=f'{v:.6g}') for k, v in
                 dict(value=value, warn=warn, error=error, margin=1 - value / error, speed_rpm=speed_rpm).items()]
    return st


def _assert_array(stamp_ns: int, fields: list[StatusFields], expected: DiagnosticArray, frame_id: str = '') -> None:
    raw = diagnostic_array_cdr(stamp_ns, fields, frame_id)
    ref = bytes(serialize_message(expected))
    assert len(raw) == len(ref)
    assert raw == _zero_padded(ref, ARRAY)
    assert deserialize_message(raw, DiagnosticArray) == expected


def test_strings_of_every_length_and_alignment():
    """Every field's string length mod 4 (and a multi-byte character), 0 to 2 values, after
    statuses that leave the position at each alignment: the padding before every string and count."""
    texts = ['', 'a', 'ab', 'abc', 'abcd', 'é', 'ñé°x']
    n = 0
    for name, message, hw in itertools.product(texts[:5], texts, texts[:5]):
        for k in range(3):
            values = [(texts[(n + m) % 7], texts[(n + 2 * m + 1) % 7]) for m in range(k)]
            fields = [StatusFields(n % 4, name, message, hw, values),
                      StatusFields((n + 1) % 4, texts[n % 7], name, message, values[::-1])]
            frame = texts[n % 5]
            stamp = 1_700_000_000_123_456_789 + n
            _assert_array(stamp, fields, _array(stamp, [_message(f) for f in fields], frame), frame)
            one = fields[0]
            raw = status_cdr(one)
            ref = bytes(serialize_message(_message(one)))
            assert raw == _zero_padded(ref, STATUS) and len(raw) == len(ref)
            n += 1
    _assert_array(5, [], _array(5, []))                       # no status at all


def _message(f: StatusFields) -> DiagnosticStatus:
    return DiagnosticStatus(level=bytes((f.level,)), name=f.name, message=f.message, hardware_id=f.hardware_id,
                            values=[KeyValue(key=k, value=v) for k, v in f.values])


def test_check_fields_every_level_is_check_status():
    for level in (Level.OK, Level.WARN, Level.ERROR):
        args = ('order_amplitude[pulley]', level, 0.3456789, 0.3, 0.4, 1990.25)
        _assert_array(7, [check_fields(*args)], _array(7, [_message_path_check_status(*args)]))
    stale = check_fields('x', None, 0.1, 0.3, 0.4, 1000.0)
    assert stale.level == DIAG_LEVEL[Level.STALE][0] and stale.message == 'no current results'


@pytest.fixture(scope='module')
def analysed(tmp_path_factory):
    """A results bag of a real analysis with the measured channel (an aged ring 1: its measured
    statuses go WARN) and the analysis it came from."""
    from tva_ros.apps.analyze import analyze
    from tva_ros.measurement.channel import CalibrationSettings
    from tva_ros.ros.input_bag import write_input_bag
    from tva_ros.sim.measured_run import measured_ramp
    cfg = load_config('rubber')
    tmp = tmp_path_factory.mktemp('diag')
    run = measured_ramp(cfg, {'ring1.stiffness_rel': 0.8}, 1850.0, 2250.0, 50.0, seed=3, load=0.3)
    bag = write_input_bag(tmp / 'bag', run)
    a = analyze(bag, cfg, results_bag=tmp / 'results_bag', calibration=CalibrationSettings(period_cycles=40))
    return a, tmp / 'results_bag'


def _records(path, topic: str) -> list[tuple[int, bytes]]:
    from rosbags.highlevel import AnyReader
    with AnyReader([path], default_typestore=STORE) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        return [(t, bytes(raw)) for _, t, raw in reader.messages(connections=conns)]


def test_results_bag_diagnostics_are_the_message_path(analysed):
    """Each /diagnostics record: the DiagnosticArray of the checks' statuses at its cycle and the
    monitor's measured statuses, as rclpy messages serialized by rclpy (zero padding)."""
    from tva_ros.ros.diagnostics import diagnostic_status
    a, path = analysed
    ma = a.measured_alarms
    index = {t: i for i, t in enumerate(a.inputs.time_ns)}
    records = _records(path, T.DIAGNOSTICS.name)
    assert len(records) > 5
    names, levels = set(), set()
    for t, raw in records:
        i = index[t]
        statuses = [_message_path_check_status(c.name, Level(int(lv)), float(c.value[i]), float(c.warn[i]),
                                               float(c.error[i]), float(a.results.speed_rpm[i]))
                    for c, lv in zip(a.results.checks, a.levels[:, i])]
        statuses += [diagnostic_status(st) for st in ma.statuses_at(i)]
        ref = bytes(serialize_message(_array(t, statuses)))
        assert raw == _zero_padded(ref, ARRAY)
        names.update(s.name for s in statuses)
        levels.update(s.level for s in statuses)
    # every kind: the solver's checks, the condition pipeline's (damper temperature), the measured ones
    assert {f'tva_monitor: {c.name}' for c in a.results.checks} <= names
    assert any('temperature' in n for n in names)
    assert 'tva_monitor: damper_health' in names and 'tva_monitor: model_mismatch[pulley]' in names
    assert {DiagnosticStatus.OK, DiagnosticStatus.WARN} <= levels


def test_results_bag_alarms_are_the_message_path(analysed):
    a, path = analysed
    records = _records(path, T.ALARM.name)
    assert len(records) == len(a.timeline.changes) > 0
    for (t, raw), (i, alarm, barred) in zip(records, a.timeline.changes):
        assert t == a.inputs.time_ns[i]
        ref = bytes(serialize_message(alarm_status(alarm, barred, speed_rpm=float(a.results.speed_rpm[i]))))
        assert raw == _zero_padded(ref, STATUS)


def test_condition_status_of_a_real_run(analysed):
    """The solver's 'tva_solver: condition' status (misfire counts, rates, temperatures) of the run."""
    from tva_ros.ros.condition_messages import condition_status
    a, _ = analysed
    st = condition_status(a.monitor, a.condition)
    assert len(st.values) > 10
    _assert_array(123_456_789_012, [status_fields(st)], _array(123_456_789_012, [st]))
