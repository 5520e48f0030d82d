"""diagnostic_msgs statuses of the tva checks, shared by the monitor node and ``tva analyze``."""
from __future__ import annotations

import struct
from collections.abc import Iterable, Sequence
from typing import NamedTuple

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

from tva_ros.core.limits import Level
from tva_ros.monitoring.alarms import Alarm, SpeedRange

HARDWARE_ID = 'tva_ros'
DIAG_LEVEL = {Level.OK: DiagnosticStatus.OK, Level.WARN: DiagnosticStatus.WARN, Level.ERROR: DiagnosticStatus.ERROR,
              Level.STALE: DiagnosticStatus.STALE}
ALARM_STATUS_NAME = 'tva_monitor: alarm'


class StatusFields(NamedTuple):
    """A DiagnosticStatus as plain data (level as an int): what ``status_message`` builds and
    ``diagnostic_array_cdr`` encodes."""
    level: int
    name: str
    message: str
    hardware_id: str
    values: list[tuple[str, str]]


def status_message(f: StatusFields) -> DiagnosticStatus:
    """The rclpy DiagnosticStatus of ``f``."""
    return DiagnosticStatus(level=bytes((f.level,)), name=f.name, message=f.message, hardware_id=f.hardware_id,
                            values=[KeyValue(key=k, value=v) for k, v in f.values])


def status_fields(st: DiagnosticStatus) -> StatusFields:
    """The ``StatusFields`` of an rclpy DiagnosticStatus."""
    return StatusFields(level_of(st), st.name, st.message, st.hardware_id, [(kv.key, kv.value) for kv in st.values])


def _level(level: Level) -> int:
    return DIAG_LEVEL[level][0]


def level_of(status: DiagnosticStatus) -> Level:
    """The Level of a received status (its level is a byte)."""
    return Level(status.level[0] if isinstance(status.level, (bytes, bytearray)) else int(status.level))


def number_values(**values) -> list[tuple[str, str]]:
    """(key, value) pairs with numbers as strings (viewers parse them back)."""
    return [(k, v if isinstance(v, str) else f'{v:.6g}') for k, v in values.items()]


def key_values(**values) -> list[KeyValue]:
    """KeyValues with numbers as strings (viewers parse them back)."""
    return [KeyValue(key=k, value=v) for k, v in number_values(**values)]


def check_fields(name: str, level: Level | None, value: float, warn: float, error: float,
                 speed_rpm: float) -> StatusFields:
    """Status 'tva_monitor: <check>'; level None means STALE (no current results)."""
    if level is None or level == Level.STALE:
        code, message = _level(Level.STALE), 'no current results'
    else:
        code, message = _level(level), f'{value:.4g} ({100 * value / error:.0f} % of limit {error:.4g})'
    return StatusFields(code, f'tva_monitor: {name}', message, HARDWARE_ID,
                        number_values(value=value, warn=warn, error=error, margin=1 - value / error,
                                      speed_rpm=speed_rpm))


def check_status(name: str, level: Level | None, value: float, warn: float, error: float,
                 speed_rpm: float) -> DiagnosticStatus:
    """Status 'tva_monitor: <check>'; level None means STALE (no current results)."""
    return status_message(check_fields(name, level, value, warn, error, speed_rpm))


def measured_fields(status) -> StatusFields:
    """The fields of a ``monitoring.measured.Status`` (name, level, message, (key, value)s)."""
    return StatusFields(_level(Level(int(status.level))), status.name, status.message, HARDWARE_ID,
                        [(k, v) for k, v in status.values])


def diagnostic_status(status) -> DiagnosticStatus:
    """The ``DiagnosticStatus`` of a ``monitoring.measured.Status`` (name, level, message, (key, value)s)."""
    return status_message(measured_fields(status))


def alarm_fields(alarm: Alarm, barred: Sequence[SpeedRange] = (), **values: float) -> StatusFields:
    """The fields of ``alarm_status``."""
    kv = [('kind', alarm.kind), ('subject', alarm.subject)] + number_values(**values, barred_ranges=str(len(barred)))
    kv += [(f'barred_range[{i}]', r.describe()) for i, r in enumerate(barred)]
    return StatusFields(_level(alarm.level), ALARM_STATUS_NAME, alarm.message, HARDWARE_ID, kv)


def alarm_status(alarm: Alarm, barred: Sequence[SpeedRange] = (), **values: float) -> DiagnosticStatus:
    """/tva/alarm: the alarm's level and text; values ``kind`` and ``subject`` first (what it is
    about, for programs: no consumer parses the text), then ``values``, the barred range count and
    each barred range."""
    return status_message(alarm_fields(alarm, barred, **values))


# ------------------------------------------------------------------ CDR without rclpy messages

_CDR_HEAD = b'\x00\x01\x00\x00'            # encapsulation: CDR little endian
_PADS = (b'', b'\x00', b'\x00\x00', b'\x00\x00\x00')
_U32 = struct.Struct('<I').pack
_STAMP = struct.Struct('<iI').pack
_LEVELS = [bytes((i,)) for i in range(256)]
_STRINGS: dict[str, bytes] = {}           # string -> its CDR (length, UTF-8, NUL), the common ones
_STRINGS_MAX = 4096


def _cdr_string(s: str) -> bytes:
    raw = _STRINGS.get(s)
    if raw is None:
        b = s.encode()
        raw = _U32(len(b) + 1) + b + b'\x00'
        if len(_STRINGS) < _STRINGS_MAX:
            _STRINGS[s] = raw
    return raw


def _put_statuses(parts: list[bytes], pos: int, statuses: Iterable[StatusFields]) -> int:
    """Append the CDR of ``statuses`` (each a DiagnosticStatus) at ``pos`` (bytes after the
    encapsulation); the new position. Padding is zeros: rclpy's is left uninitialised."""
    put = parts.append
    for level, name, message, hardware_id, values in statuses:
        put(_LEVELS[level])
        pos += 1
        for s in (name, message, hardware_id):
            raw = _cdr_string(s)
            pad = -pos & 3
            put(_PADS[pad])
            put(raw)
            pos += pad + len(raw)
        pad = -pos & 3
        put(_PADS[pad])
        put(_U32(len(values)))
        pos += pad + 4
        for key, value in values:
            for s in (key, value):
                raw = _cdr_string(s)
                pad = -pos & 3
                put(_PADS[pad])
                put(raw)
                pos += pad + len(raw)
    return pos


def diagnostic_array_cdr(stamp_ns: int, statuses: Sequence[StatusFields], frame_id: str = '') -> bytes:
    """The serialized CDR of a diagnostic_msgs/DiagnosticArray (header stamp ``stamp_ns``) of
    ``statuses``: the bytes rclpy's ``serialize_message`` gives, with zeros as padding."""
    frame = _cdr_string(frame_id)
    pos = 8 + len(frame)
    pad = -pos & 3
    parts = [_CDR_HEAD, _STAMP(stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000), frame, _PADS[pad],
             _U32(len(statuses))]
    _put_statuses(parts, pos + pad + 4, statuses)
    return b''.join(parts)


def status_cdr(status: StatusFields) -> bytes:
    """The serialized CDR of one diagnostic_msgs/DiagnosticStatus (/tva/alarm), zero padding."""
    parts = [_CDR_HEAD]
    _put_statuses(parts, 0, (status,))
    return b''.join(parts)


def alarm_of(status: DiagnosticStatus) -> Alarm:
    """The Alarm a received /tva/alarm status carries."""
    values = {kv.key: kv.value for kv in status.values}
    return Alarm(level_of(status), values.get('kind', ''), values.get('subject', ''), status.message)
