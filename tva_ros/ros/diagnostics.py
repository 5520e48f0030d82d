"""diagnostic_msgs statuses of the tva checks, shared by the monitor node and ``tva analyze``."""
from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

from tva_ros.core.limits import Level

HARDWARE_ID = 'tva_ros'
DIAG_LEVEL = {Level.OK: DiagnosticStatus.OK, Level.WARN: DiagnosticStatus.WARN, Level.ERROR: DiagnosticStatus.ERROR}


def key_values(**values) -> list[KeyValue]:
    """KeyValues with numbers as strings (viewers parse them back)."""
    return [KeyValue(key=k, value=v if isinstance(v, str) else f'{v:.6g}') for k, v in values.items()]


def check_status(name: str, level: Level | None, value: float, warn: float, error: float,
                 speed_rpm: float) -> DiagnosticStatus:
    """Status 'tva_monitor: <check>'; level None means STALE (no current results)."""
    st = DiagnosticStatus(name=f'tva_monitor: {name}', hardware_id=HARDWARE_ID)
    if level is None:
        st.level, st.message = DiagnosticStatus.STALE, 'no current results'
    else:
        st.level = DIAG_LEVEL[level]
        st.message = f'{value:.4g} ({100 * value / error:.0f} % of limit {error:.4g})'
    st.values = key_values(value=value, warn=warn, error=error, margin=1 - value / error, speed_rpm=speed_rpm)
    return st
