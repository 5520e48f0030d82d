"""Conversions between core results and common_interfaces messages (the ROS edge).

A labelled ``Float64MultiArray`` names its axis and entries in the dimension label,
``"<axis>:<name0>,<name1>,..."``, so dashboards and bag readers need no side channel.
"""
from __future__ import annotations

import array
from collections.abc import Container, Sequence

import numpy as np
from numpy.typing import NDArray
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout

from tva_ros.core.pipeline import MAX_SAMPLES, InputError, Results, Solver
from tva_ros.core.units import roman

PRESSURE_DIMS = ('cylinder', 'crank_angle')


def labelled_layout(axes: Sequence[tuple[str, Sequence[str] | int]]) -> MultiArrayLayout:
    """Row-major layout; each axis is (label, entry names) or (label, size)."""
    layout = MultiArrayLayout()
    sizes = [len(a[1]) if not isinstance(a[1], int) else a[1] for a in axes]
    stride = int(np.prod(sizes)) if sizes else 0
    for (label, names), size in zip(axes, sizes):
        text = label if isinstance(names, int) else f'{label}:{",".join(names)}'
        layout.dim.append(MultiArrayDimension(label=text, size=size, stride=stride))
        stride //= max(size, 1)
    return layout


def filled(layout: MultiArrayLayout, data: NDArray) -> Float64MultiArray:
    """A Float64MultiArray of ``layout`` holding ``data`` (its shape must match the layout)."""
    shape = tuple(d.size for d in layout.dim)
    if data.shape != shape:
        raise ValueError(f'data shape {data.shape} does not match the layout {shape}')
    msg = Float64MultiArray(layout=layout)
    # array.array is a memcpy into the message; assigning the numpy array converts element by
    # element (about 1 ms for a 6 x 720 pressure message)
    msg.data = array.array('d', np.ascontiguousarray(data, dtype=np.float64).tobytes())
    return msg


def labelled_array(axes: Sequence[tuple[str, Sequence[str] | int]], data: NDArray) -> Float64MultiArray:
    """Row-major Float64MultiArray; each axis is (label, entry names) or (label, size)."""
    return filled(labelled_layout(axes), np.asarray(data, dtype=np.float64))


def axis_names(dim: MultiArrayDimension) -> tuple[str, list[str]]:
    """('station', ['ring1', ...]) from a labelled dimension."""
    label, _, names = dim.label.partition(':')
    return label, names.split(',') if names else []


def pressure_message(pressure_bar: NDArray) -> Float64MultiArray:
    """The /engine/cylinder_pressure message for (n_cyl, N) absolute pressures (bar)."""
    n_cyl, n = pressure_bar.shape
    return labelled_array([(PRESSURE_DIMS[0], n_cyl), (PRESSURE_DIMS[1], n)], pressure_bar)


def decode_pressure(msg: Float64MultiArray, n_cylinders: int) -> NDArray:
    """(n_cyl, N) array from a pressure message, with a clear error for every malformed layout."""
    dims = msg.layout.dim
    if len(dims) != 2:
        raise InputError(f'pressure layout has {len(dims)} dimension(s), expected 2 (cylinder, crank_angle)')
    labels = tuple(d.label.partition(':')[0] for d in dims)
    if labels != PRESSURE_DIMS:
        raise InputError(f'pressure layout labels are {labels}, expected {PRESSURE_DIMS}')
    rows, cols = dims[0].size, dims[1].size
    if rows != n_cylinders:
        raise InputError(f'pressure has {rows} cylinder rows, the engine has {n_cylinders}')
    if cols > MAX_SAMPLES:      # before touching the data: one huge message must not cost memory
        raise InputError(f'pressure has {cols} samples per cycle, at most {MAX_SAMPLES} (0.1 deg) are accepted')
    # row-major (cylinder, crank_angle): stride[0] = rows x cols, stride[1] = cols (REP 'MultiArrayLayout')
    strides = (dims[0].stride, dims[1].stride)
    if strides != (rows * cols, cols):
        raise InputError(f'pressure layout strides are {strides}, a row-major {rows} x {cols} array has '
                         f'{(rows * cols, cols)} (column-major or padded layouts are not accepted)')
    offset = msg.layout.data_offset
    n = len(msg.data)
    if n - offset != rows * cols:
        raise InputError(f'pressure data has {n - offset} values after data_offset {offset}, '
                         f'layout says {rows} x {cols} = {rows * cols}')
    data = np.asarray(msg.data, dtype=np.float64)
    return data[offset:].reshape(rows, cols)


def layout_key(msg: Float64MultiArray) -> tuple:
    """The layout of an array message as a hashable value (for the duplicate rule)."""
    return tuple((d.label, d.size, d.stride) for d in msg.layout.dim), msg.layout.data_offset


def pressure_decoder(msg: Float64MultiArray, n_cylinders: int):
    """``decode()`` for ``InputPairing.pressure``: (pressure_bar, layout key), or InputError."""
    return lambda: (decode_pressure(msg, n_cylinders), layout_key(msg))


def order_names() -> list[str]:
    from tva_ros.core.excitation import ORDERS
    return [f'{k:g}' for k in ORDERS]


class ResultMessages:
    """Builds the solver's per-cycle messages for one configuration (layouts built once)."""

    def __init__(self, solver: Solver):
        cfg = solver.config
        self.solver = solver
        self.orders = order_names()
        self.stations = list(cfg.station_names)
        self.sections = ['front_end', 'rear_end']
        self.elements = [d.name for d in cfg.dampers]
        self.check_names: list[str] | None = None
        grid = [('order', self.orders), ('station', self.stations)]
        self._grid = labelled_layout(grid)
        self._stations = labelled_layout([('station', self.stations)])
        self._sections = labelled_layout([('section', self.sections), ('quantity', ['peak', 'mean', 'vibratory_peak'])])
        self._damper = labelled_layout([('element', self.elements),
                                        ('quantity', ['power_W', 'permissible_W', 'shear_stress_MPa', 'deformation_pct'])])
        self._checks: MultiArrayLayout | None = None

    def amplitude(self, r: Results) -> Float64MultiArray:
        return filled(self._grid, r.amplitude_deg[0])

    def phase(self, r: Results) -> Float64MultiArray:
        return filled(self._grid, r.phase_deg[0])

    def overall(self, r: Results) -> Float64MultiArray:
        return filled(self._stations, r.overall_deg[0])

    def section_torque(self, r: Results) -> Float64MultiArray:
        data = np.array([[r.sections[s].peak_Nm[0], r.sections[s].mean_Nm[0], r.sections[s].vibratory_peak_Nm[0]]
                         for s in self.sections])
        return filled(self._sections, data)

    def damper(self, r: Results) -> Float64MultiArray:
        rows = [[r.damper_power_W[e][0], r.permissible_power_W[e][0],
                 r.shear_stress_Pa[e][0] / 1e6 if e in r.shear_stress_Pa else np.nan,
                 r.deformation_pct[e][0] if e in r.deformation_pct else np.nan] for e in self.elements]
        return filled(self._damper, np.array(rows).reshape(len(self.elements), 4))

    def checks(self, r: Results) -> Float64MultiArray:
        if self._checks is None:
            names = [c.name for c in r.checks]
            self._checks = labelled_layout([('check', names), ('quantity', ['value', 'warn', 'error'])])
        return filled(self._checks, np.array([[c.value[0], c.warn[0], c.error[0]] for c in r.checks]))

    def modes(self) -> Float64MultiArray:
        modes = self.solver.modes
        return labelled_array([('mode', [roman(m.number) for m in modes])],
                              np.array([m.frequency_hz for m in modes]))

    def critical_speeds(self) -> Float64MultiArray:
        crit = self.solver.critical_speeds
        data = np.array([[c.order, c.mode, c.speed_rpm, c.frequency_hz] for c in crit]).reshape(len(crit), 4)
        return labelled_array([('resonance', [c.label for c in crit]),
                               ('quantity', ['order', 'mode', 'speed_rpm', 'frequency_hz'])], data)

    summary_names = ('speed_rpm', 'front_end_torque_Nm', 'rear_end_torque_Nm', 'damper_power_W',
                     'pulley_max_order', 'pulley_max_amplitude_deg', 'solve_time_ms')

    def summary_rows(self, r: Results, solve_time_ms: float) -> NDArray:
        """``summary_values`` of every cycle of ``r`` at once, (S, 7) in ``summary_names`` order
        (the same numbers: tested equal)."""
        meas = self.solver.config.index(self.solver.config.measurement_station)
        amp = np.degrees(np.abs(r.theta[:, :, meas]))                 # (S, 24)
        k = np.argmax(amp, axis=1)
        s = r.speed_rpm.shape[0]
        damper = sum(r.damper_power_W.values()) if r.damper_power_W else np.zeros(s)
        return np.stack([r.speed_rpm, r.sections['front_end'].peak_Nm, r.sections['rear_end'].peak_Nm,
                         np.broadcast_to(damper, (s,)), np.asarray(r.orders)[k], amp[np.arange(s), k],
                         np.full(s, float(solve_time_ms))], axis=-1).astype(float)

    def summary_values(self, r: Results, solve_time_ms: float) -> dict[str, float]:
        """The /tva/summary of the first cycle of ``r`` by name: ``summary_rows``' first row."""
        return dict(zip(self.summary_names, self.summary_rows(r, solve_time_ms)[0].tolist()))


def cycle_messages(m: ResultMessages, r: Results, solve_ms: float, stamp,
                   topics: Container[str] | None = None) -> list[tuple[str, object]]:
    """Every per-cycle solver output as (topic name, message), in publishing order.

    ``stamp`` (builtin_interfaces/Time) goes into the summary header. Shared by the solver node
    and ``tva analyze``, so that live and offline results are the same messages. ``topics``:
    build only these (the solver skips topics that no one subscribes to).
    """
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    from tva_ros.ros import topics as T

    def want(topic) -> bool:
        return topics is None or topic.name in topics
    values = m.summary_values(r, solve_ms)
    # the solved speed first (the monitor pairs the checks with it), the summary last: once it
    # arrives, the whole cycle has been published
    builders = ((T.SCALAR_SPEED, lambda: Float64(data=values['speed_rpm'])), (T.AMPLITUDE, lambda: m.amplitude(r)),
                (T.PHASE, lambda: m.phase(r)), (T.OVERALL, lambda: m.overall(r)),
                (T.SECTION_TORQUE, lambda: m.section_torque(r)), (T.DAMPER, lambda: m.damper(r)),
                (T.CHECKS, lambda: m.checks(r)))
    out = [(topic.name, build()) for topic, build in builders if want(topic)]
    for topic, key in ((T.SCALAR_FRONT, 'front_end_torque_Nm'), (T.SCALAR_REAR, 'rear_end_torque_Nm'),
                       (T.SCALAR_DAMPER, 'damper_power_W'), (T.SCALAR_PULLEY, 'pulley_max_amplitude_deg')):
        if want(topic):
            out.append((topic.name, Float64(data=values[key])))
    if want(T.SUMMARY):
        summary = JointState(name=list(values), position=list(values.values()))
        summary.header.stamp = stamp
        out.append((T.SUMMARY.name, summary))
    return out


class SummaryBytes:
    """/tva/summary of ``cycle_messages`` as the bytes rclpy would publish, for a batch of cycles.

    The live solver publishes them raw (``Publisher.publish(bytes)``): building a JointState and
    converting it in rclpy cost more than half of its publication on this machine. The bytes of
    two cycles' summaries differ only in the stamp and the seven values, so they are a template
    from one message serialized by rclpy (``serialize_message``, the bytes ``publish`` sends),
    the stamp and the values written in. Tested byte for byte against ``serialize_message`` of
    ``cycle_messages``'s summary; the values are ``ResultMessages.summary_values``'s, for S cycles.
    """

    def __init__(self, m: ResultMessages):
        self.m = m
        self._template: tuple[bytes, int, int] | None = None    # bytes, stamp offset, values offset

    def _learn(self) -> tuple[bytes, int, int]:
        from builtin_interfaces.msg import Time
        from rclpy.serialization import serialize_message
        from sensor_msgs.msg import JointState
        names = list(self.m.summary_names)
        probe = np.array([0.125 + k for k in range(len(names))])            # exact in float64
        msg = JointState(name=names, position=probe.tolist())
        msg.header.stamp = Time(sec=0x12345678, nanosec=0x0abcdef0)
        raw = bytes(serialize_message(msg))
        stamp_at = raw.find(np.array([0x12345678, 0x0abcdef0], dtype='<u4').tobytes())
        values_at = raw.find(probe.astype('<f8').tobytes())
        if stamp_at < 0 or values_at < 0 or raw.find(probe.astype('<f8').tobytes(), values_at + 1) >= 0:
            raise RuntimeError('/tva/summary: stamp or values not found once in the serialized message')
        return raw, stamp_at, values_at

    def encode(self, r: Results, solve_time_ms: float, stamps_ns: Sequence[int]) -> list[bytes]:
        """The serialized summary of every cycle of ``r``, stamped ``stamps_ns`` (ns, one per cycle)."""
        if self._template is None:
            self._template = self._learn()
        raw, stamp_at, values_at = self._template
        rows = self.m.summary_rows(r, solve_time_ms).astype('<f8')
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        if stamps.shape != (rows.shape[0],):
            raise ValueError(f'{stamps.size} stamp(s) for {rows.shape[0]} cycle(s)')
        sec_ns = np.stack([stamps // 1_000_000_000, stamps % 1_000_000_000], axis=-1).astype('<u4')
        out = []
        buf = bytearray(raw)
        width = 8 * rows.shape[1]
        for j in range(rows.shape[0]):
            buf[stamp_at:stamp_at + 8] = sec_ns[j].tobytes()
            buf[values_at:values_at + width] = rows[j].tobytes()
            out.append(bytes(buf))
        return out


def decode_labelled(msg: Float64MultiArray) -> tuple[list[tuple[str, list[str]]], NDArray]:
    """Inverse of ``labelled_array``: the axes and the data as an n-d array."""
    axes = [axis_names(d) for d in msg.layout.dim]
    shape = [d.size for d in msg.layout.dim]
    data = np.asarray(msg.data, dtype=np.float64)[msg.layout.data_offset:]
    return axes, data.reshape(shape)


_ROSBAGS_STORE = None
_ARRAY_PREFIX: dict[tuple, bytes] = {}


def cdr_bytes(msg) -> bytes:
    """Serialized CDR of an rclpy message, as a recorder would receive it from DDS.

    ``rclpy.serialization.serialize_message`` appends 8 bytes of alignment padding to messages
    that end in an empty float64 sequence (sensor_msgs/JointState with no velocity or effort);
    the strict rosbags reader rejects those bytes. Such messages are serialized with the rosbags
    serializer instead (same CDR, exact length); everything else keeps rclpy's bytes.
    """
    from rclpy.serialization import serialize_message
    kind = type(msg).__name__
    if kind == 'Float64MultiArray':
        # the bytes before the data depend only on the layout and the length: cached
        dims = msg.layout.dim
        key = (tuple((d.label, d.size, d.stride) for d in dims), msg.layout.data_offset, len(msg.data))
        prefix = _ARRAY_PREFIX.get(key)
        if prefix is None:
            raw = bytes(serialize_message(msg))
            prefix = raw[:len(raw) - 8 * len(msg.data)]
            if len(_ARRAY_PREFIX) < 256:
                _ARRAY_PREFIX[key] = prefix
            return raw
        return prefix + msg.data.tobytes()
    if kind != 'JointState':
        return bytes(serialize_message(msg))
    global _ROSBAGS_STORE
    if _ROSBAGS_STORE is None:
        from tva_ros.bags.common import typestore
        _ROSBAGS_STORE = typestore()
    store = _ROSBAGS_STORE
    Time = store.types['builtin_interfaces/msg/Time']
    Header = store.types['std_msgs/msg/Header']
    JointState = store.types['sensor_msgs/msg/JointState']
    obj = JointState(header=Header(stamp=Time(sec=msg.header.stamp.sec, nanosec=msg.header.stamp.nanosec),
                                   frame_id=msg.header.frame_id),
                     name=list(msg.name), position=np.asarray(msg.position, dtype=np.float64),
                     velocity=np.asarray(msg.velocity, dtype=np.float64), effort=np.asarray(msg.effort, dtype=np.float64))
    return bytes(store.serialize_cdr(obj, 'sensor_msgs/msg/JointState'))


class BatchEncoder:
    """The CDR bytes of ``cycle_messages`` for many cycles at once (``tva analyze``'s results bag).

    Building an rclpy message per topic and cycle costs most of the results bag's time. The
    bytes of a message differ between cycles only in its float64 payload (and, for the summary,
    the stamp), so each topic's bytes are a template from one message serialized the ordinary
    way plus the payload of the whole batch computed in one numpy operation. Tested byte for
    byte against ``cdr_bytes`` of ``cycle_messages``.
    """

    def __init__(self, m: ResultMessages):
        self.m = m
        self._templates: list[tuple[str, bytes, bytes, int]] | None = None   # topic, head, tail, stamp at

    def _payloads(self, r: Results) -> list[NDArray]:
        """Per topic, in ``cycle_messages`` order: the float64 payload of every cycle, (S, k)."""
        m, s = self.m, r.speed_rpm.shape[0]
        amp = r.amplitude_deg
        # the summary and its scalar topics from the one formula (``summary_rows``), solve time 0
        summary = m.summary_rows(r, 0.0)
        front, rear, damper_total, pulley_max = (summary[:, i] for i in (1, 2, 3, 5))
        nan = np.full(s, np.nan)
        sections = np.stack([np.stack([r.sections[n].peak_Nm, r.sections[n].mean_Nm, r.sections[n].vibratory_peak_Nm],
                                      axis=-1) for n in m.sections], axis=1)
        damper = np.stack([np.stack([r.damper_power_W[e], r.permissible_power_W[e],
                                     r.shear_stress_Pa[e] / 1e6 if e in r.shear_stress_Pa else nan,
                                     r.deformation_pct[e] if e in r.deformation_pct else nan], axis=-1)
                           for e in m.elements], axis=1) if m.elements else np.zeros((s, 0, 4))
        checks = np.stack([np.stack([np.broadcast_to(c.value, s), np.broadcast_to(c.warn, s),
                                     np.broadcast_to(c.error, s)], axis=-1) for c in r.checks], axis=1)
        flat = [r.speed_rpm, amp, np.degrees(np.angle(r.theta)), r.overall_deg, sections, damper, checks,
                front, rear, damper_total, pulley_max, summary]
        return [np.ascontiguousarray(x, dtype=np.float64).reshape(s, -1) for x in flat]

    def _learn(self, r: Results) -> None:
        """Templates from the first cycle's messages, serialized by ``cdr_bytes``."""
        from builtin_interfaces.msg import Time
        stamp = Time(sec=0x12345678, nanosec=0x0abcdef0)
        msgs = cycle_messages(self.m, r.cycle(0), 0.0, stamp)
        payloads = [p[0] for p in self._payloads(r.cycle(0))]
        out = []
        for (topic, msg), data in zip(msgs, payloads):
            raw = cdr_bytes(msg)
            body = data.tobytes()
            at = raw.rfind(body)
            if at < 0:
                raise RuntimeError(f'{topic}: payload not found in its serialized message')
            stamp_at = raw.find(np.array([stamp.sec, stamp.nanosec], dtype='<u4').tobytes())
            out.append((topic, raw[:at], raw[at + len(body):], stamp_at if type(msg).__name__ == 'JointState' else -1))
        self._templates = out

    def rows(self, r: Results, stamps_ns: NDArray) -> list[tuple[str, NDArray]]:
        """Per topic, in ``cycle_messages`` order: (topic, (S, n) uint8), row j the CDR bytes of
        cycle j's message (all of a topic's messages have one length): the template's head and
        tail around the payload, the summary's stamp put in, for the whole batch at once."""
        if self._templates is None:
            self._learn(r)
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        s = stamps.shape[0]
        sec_ns = np.stack([stamps // 1_000_000_000, stamps % 1_000_000_000], axis=-1).astype('<u4')
        out = []
        for (topic, head, tail, stamp_at), data in zip(self._templates, self._payloads(r)):
            body = data.astype('<f8', copy=False).view(np.uint8)
            rows = np.empty((s, len(head) + body.shape[1] + len(tail)), dtype=np.uint8)
            rows[:, :len(head)] = np.frombuffer(head, dtype=np.uint8)
            rows[:, len(head):len(head) + body.shape[1]] = body
            rows[:, len(head) + body.shape[1]:] = np.frombuffer(tail, dtype=np.uint8)
            if stamp_at >= 0:
                rows[:, stamp_at:stamp_at + 8] = sec_ns.view(np.uint8)
            out.append((topic, rows))
        return out

    def encode(self, r: Results, stamps_ns: NDArray) -> list[list[tuple[str, bytes]]]:
        """For every cycle of ``r``: [(topic, CDR bytes)] in ``cycle_messages`` order (``rows`` per cycle)."""
        rows = self.rows(r, stamps_ns)
        return [[(topic, data[j].tobytes()) for topic, data in rows] for j in range(len(stamps_ns))]
# --------------------------------------------------------------------------- measured channel (issue 11)

ENCODER_DIMS = ('quantity', 'edge')
ENCODER_QUANTITIES = ['nominal_angle_deg', 'time_s']


def encoder_message(edges: NDArray) -> Float64MultiArray:
    """The /engine/crank_encoder message of one cycle: (2, E) = nominal angles (deg), times (s)."""
    return labelled_array([(ENCODER_DIMS[0], ENCODER_QUANTITIES), (ENCODER_DIMS[1], int(edges.shape[1]))], edges)


def decode_encoder(msg: Float64MultiArray):
    """The ``EncoderCycle`` of an encoder message, validated by ``tva_ros.measurement.encoder``;
    ``EncoderError`` naming the problem (layout, non-increasing angles or times, too few edges, NaN)."""
    from tva_ros.measurement.encoder import EncoderCycle, EncoderError
    dims = msg.layout.dim
    if len(dims) != 2:
        raise EncoderError(f'encoder layout has {len(dims)} dimension(s), expected 2 '
                           f'(quantity:{",".join(ENCODER_QUANTITIES)} x edge)')
    label, names = axis_names(dims[0])
    if label != ENCODER_DIMS[0] or names != ENCODER_QUANTITIES or dims[0].size != 2:
        raise EncoderError(f'encoder dim[0] is {dims[0].label!r} (size {dims[0].size}), expected '
                           f'"quantity:{",".join(ENCODER_QUANTITIES)}" (size 2)')
    if dims[1].label.partition(':')[0] != ENCODER_DIMS[1]:
        raise EncoderError(f'encoder dim[1] label is {dims[1].label!r}, expected "edge"')
    data = np.asarray(msg.data, dtype=np.float64)[msg.layout.data_offset:]
    if data.size != 2 * dims[1].size:
        raise EncoderError(f'encoder data has {data.size} values, layout says 2 x {dims[1].size} = {2 * dims[1].size}')
    return EncoderCycle.from_array(data.reshape(2, dims[1].size))


def encoder_decoder(msg: Float64MultiArray):
    """``decode()`` for ``InputPairing.encoder``."""
    return lambda: decode_encoder(msg)


class MeasuredMessages:
    """The per-cycle measured-channel messages of one ``MeasuredChannel`` (layouts built once)."""

    RESIDUAL_QUANTITIES = ['model_amplitude_deg', 'model_phase_deg', 'amplitude_residual_deg', 'phasor_residual_deg']
    CALIBRATION_QUANTITIES = ['value', 'std', 'configured', 'cycles_used', 'rms_residual_deg']

    def __init__(self, stations: Sequence[str]):
        orders = order_names()
        self._grid = labelled_layout([('order', orders), ('station', list(stations))])
        self._residual = labelled_layout([('order', orders), ('station', list(stations)),
                                          ('quantity', self.RESIDUAL_QUANTITIES)])

    def messages(self, m) -> list[tuple[str, Float64MultiArray]]:
        """(topic, message) of one cycle's ``Measured`` (b = 0), in publishing order."""
        from tva_ros.ros import topics as T
        amp = m.amplitude_deg[0].T                                   # (24, S)
        resid = np.stack([m.model_amplitude_deg[0].T, m.model_phase_deg[0].T, m.residual_amplitude_deg[0].T,
                          m.residual_phasor_deg[0].T], axis=-1)     # (24, S, 4)
        return [(T.MEASURED_AMPLITUDE.name, filled(self._grid, amp)),
                (T.MEASURED_PHASE.name, filled(self._grid, m.phase_deg[0].T)),
                (T.ORDER_RESIDUAL.name, filled(self._residual, resid))]

    def calibration(self, cal) -> Float64MultiArray:
        """/tva/calibration of a ``Calibration``."""
        rows = [[v, s, i, cal.n_cycles_used, cal.rms_residual_deg]
                for v, s, i in zip(cal.value, cal.std, cal.initial)]
        return labelled_array([('parameter', list(cal.names)), ('quantity', self.CALIBRATION_QUANTITIES)],
                              np.array(rows, dtype=float).reshape(len(cal.names), 5))


def decode_calibration(msg: Float64MultiArray) -> dict[str, dict[str, float]]:
    """/tva/calibration -> {parameter: {value, std, configured, cycles_used, rms_residual_deg}}."""
    axes, data = decode_labelled(msg)
    return {name: dict(zip(axes[1][1], map(float, row))) for name, row in zip(axes[0][1], data)}
