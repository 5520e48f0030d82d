"""diagnostic_msgs statuses of the tva checks, shared by the monitor node and ``tva analyze``."""
from __future__ import annotations

from collections.abc import Sequence

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

from tva_ros.core.limits import Level
from tva_ros.monitoring.alarms import Alarm, SpeedRange

HARDWARE_ID = 'tva_ros'
DIAG_LEVEL = {Level.OK: DiagnosticStatus.OK, Level.WARN: DiagnosticStatus.WARN, Level.ERROR: DiagnosticStatus.ERROR,
              Level.STALE: DiagnosticStatus.STALE}
ALARM_STATUS_NAME = 'tva_monitor: alarm'


def level_of(status: DiagnosticStatus) -> Level:
    """The Level of a received status (its level is a byte)."""
    return Level(status.level[0] if isinstance(status.level, (bytes, bytearray)) else int(status.level))


def key_values(**values) -> list[KeyValue]:
    """KeyValues with numbers as strings (viewers parse them back)."""
    return [KeyValue(key=k, value=v if isinstance(v, str) else f'{v:.6g}') for k, v in values.items()]


def check_status(name: str, level: Level | None, value: float, warn: float, error: float,
                 speed_rpm: float) -> DiagnosticStatus:
    """Status 'tva_monitor: <check>'; level None means STALE (no current results)."""
    st = DiagnosticStatus(name=f'tva_monitor: {name}', hardware_id=HARDWARE_ID)
    if level is None or level == Level.STALE:
        st.level, st.message = DiagnosticStatus.STALE, 'no current results'
    else:
        st.level = DIAG_LEVEL[level]
        st.message = f'{value:.4g} ({100 * value / error:.0f} % of limit {error:.4g})'
    st.values = key_values(value=value, warn=warn, error=error, margin=1 - value / error, speed_rpm=speed_rpm)
    return st


def diagnostic_status(status) -> DiagnosticStatus:
    """The ``DiagnosticStatus`` of a ``monitoring.measured.Status`` (name, level, message, (key, value)s)."""
    st = DiagnosticStatus(name=status.name, hardware_id=HARDWARE_ID, message=status.message)
    st.level = DIAG_LEVEL[Level(int(status.level))]
    st.values = [KeyValue(key=k, value=v) for k, v in status.values]
    return st


def alarm_status(alarm: Alarm, barred: Sequence[SpeedRange] = (), **values: float) -> DiagnosticStatus:
    """/tva/alarm: the alarm's level and text; values ``kind`` and ``subject`` first (what it is
    about, for programs: no consumer parses the text), then ``values``, the barred range count and
    each barred range."""
    st = DiagnosticStatus(name=ALARM_STATUS_NAME, hardware_id=HARDWARE_ID, message=alarm.message)
    st.level = DIAG_LEVEL[alarm.level]
    st.values = [KeyValue(key='kind', value=alarm.kind), KeyValue(key='subject', value=alarm.subject)]
    st.values += key_values(**values, barred_ranges=str(len(barred)))
    st.values += [KeyValue(key=f'barred_range[{i}]', value=r.describe()) for i, r in enumerate(barred)]
    return st


def alarm_of(status: DiagnosticStatus) -> Alarm:
    """The Alarm a received /tva/alarm status carries."""
    values = {kv.key: kv.value for kv in status.values}
    return Alarm(level_of(status), values.get('kind', ''), values.get('subject', ''), status.message)
