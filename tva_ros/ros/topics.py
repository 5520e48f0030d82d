"""The topic contract of tva_ros: names, message types and QoS kinds in one place.

The README's topic table is written from this module; nodes, recorder, replay and tests import
it so that a name is spelt once. QoS kinds (the table is ``tva_ros.core.qos``, shared with the
bags): ``sensor`` (best effort, volatile, keep last 5, as rclpy's qos_profile_sensor_data),
``reliable`` (reliable, volatile, keep last 10) and ``latched`` (reliable, transient local,
keep last 1: late subscribers get the last message).
"""
from __future__ import annotations

from dataclasses import dataclass

from tva_ros.core.qos import QOS_KINDS, qos_kind


@dataclass(frozen=True)
class Topic:
    name: str
    type: str          # 'pkg/msg/Type'
    qos: str           # 'sensor' | 'reliable' | 'latched'
    units: str
    layout: str


# inputs (indicating system and dyno controller, or the source node)
PRESSURE = Topic('/engine/cylinder_pressure', 'std_msgs/msg/Float64MultiArray', 'sensor', 'bar (absolute)',
                 'dim[0] "cylinder" (cylinders, in cylinder-number order) x dim[1] "crank_angle" '
                 '(N samples at 720 m / N deg, m = 0..N-1, 0 = that cylinder\'s firing TDC); one message per cycle')
SPEED = Topic('/engine/speed', 'std_msgs/msg/Float64', 'sensor', 'r/min', 'mean crankshaft speed')
ENCODER = Topic('/engine/crank_encoder', 'std_msgs/msg/Float64MultiArray', 'sensor', 'deg, s',
                'dim[0] "quantity:nominal_angle_deg,time_s" (2) x dim[1] "edge" (E), row-major: row 0 each tooth edge\'s '
                'nominal crank angle from cylinder 1\'s firing TDC, increasing; row 1 the edge times relative to the '
                'first edge; the last edge is the first of the next cycle (+720 deg); one message per cycle, '
                'published before that cycle\'s pressure (as the speed); missing teeth simply absent. Station: the '
                'configuration\'s measurement_station (solver parameter encoders: more encoders, e.g. a flywheel one)')
CLOCK = Topic('/clock', 'rosgraph_msgs/msg/Clock', 'sensor', 's', 'simulated time (source faster than real time, replay)')

# solver outputs, one set per cycle
AMPLITUDE = Topic('/tva/order_amplitude', 'std_msgs/msg/Float64MultiArray', 'reliable', 'deg (zero-to-peak)',
                  'dim[0] "order:0.5,1,...,12" (24) x dim[1] "station:<names front to rear>"')
PHASE = Topic('/tva/order_phase', 'std_msgs/msg/Float64MultiArray', 'reliable', 'deg',
              'as /tva/order_amplitude; theta_j(phi) = sum A cos(k phi + phase), phi crank angle of cylinder 1 TDC = 0')
OVERALL = Topic('/tva/overall_amplitude', 'std_msgs/msg/Float64MultiArray', 'reliable', 'deg',
                'dim[0] "station:<names>": synthesised maximum angle over the cycle')
SECTION_TORQUE = Topic('/tva/section_torque', 'std_msgs/msg/Float64MultiArray', 'reliable', 'Nm',
                       'dim[0] "section:front_end,rear_end" x dim[1] "quantity:peak,mean,vibratory_peak"')
DAMPER = Topic('/tva/damper', 'std_msgs/msg/Float64MultiArray', 'reliable', 'W, W, MPa, %',
               'dim[0] "element:<names>" x dim[1] "quantity:power_W,permissible_W,shear_stress_MPa,'
               'deformation_pct" (NaN where not applicable); empty without a damper')
CHECKS = Topic('/tva/checks', 'std_msgs/msg/Float64MultiArray', 'reliable', 'unit of each check',
               'dim[0] "check:<names>" x dim[1] "quantity:value,warn,error"')
SUMMARY = Topic('/tva/summary', 'sensor_msgs/msg/JointState', 'reliable', 'see names',
                'header.stamp = cycle time; name[i] / position[i]: speed_rpm, front_end_torque_Nm, '
                'rear_end_torque_Nm, damper_power_W, pulley_max_order, pulley_max_amplitude_deg, solve_time_ms')
MODES = Topic('/tva/natural_frequencies', 'std_msgs/msg/Float64MultiArray', 'latched', 'Hz',
              'dim[0] "mode:0,I,II,...": undamped natural frequencies (mode 0 rigid body); resent on change')
CRITICAL = Topic('/tva/critical_speeds', 'std_msgs/msg/Float64MultiArray', 'latched', '-, -, r/min, Hz',
                 'dim[0] "resonance:<k/mode,...>" x dim[1] "quantity:order,mode,speed_rpm,frequency_hz"; resent on change')
SCALAR_SPEED = Topic('/tva/speed_rpm', 'std_msgs/msg/Float64', 'reliable', 'r/min', 'speed of the solved cycle')
SCALAR_FRONT = Topic('/tva/front_end_torque_Nm', 'std_msgs/msg/Float64', 'reliable', 'Nm',
                     'synthesised max |torque| of the front-end section')
SCALAR_REAR = Topic('/tva/rear_end_torque_Nm', 'std_msgs/msg/Float64', 'reliable', 'Nm',
                    'synthesised max |torque| of the rear-end section')
SCALAR_DAMPER = Topic('/tva/damper_power_W', 'std_msgs/msg/Float64', 'reliable', 'W',
                      'total power dissipated in the damper (0 without a damper)')
SCALAR_PULLEY = Topic('/tva/pulley_amplitude_deg', 'std_msgs/msg/Float64', 'reliable', 'deg',
                      'largest order amplitude at the measurement station (pulley)')

# condition monitoring outputs of the solver (tva_ros.condition.pipeline), one set per cycle
CYLINDER_IMEP = Topic('/tva/cylinder_imep', 'std_msgs/msg/Float64MultiArray', 'reliable',
                      'bar, bar, -, 0/1, per 1000 cycles, -, 0/1',
                      'dim[0] "cylinder:1,...,<n>" x dim[1] "quantity:net_imep_bar,gross_imep_bar,relative,misfire,'
                      'misfire_rate_per_1000,imbalance_loss,imbalanced": relative = gross IMEP / median of the other '
                      'cylinders; the rate over the last 1000 cycles; imbalance_loss NaN until enough cycles')
DAMPER_TEMPERATURE = Topic('/tva/damper_temperature', 'std_msgs/msg/Float64MultiArray', 'reliable', 'C, C, W, C, C',
                           'dim[0] "element:<damper elements with a thermal block>" x dim[1] "quantity:film_C,body_C,'
                           'power_W,max_C,model_C": lumped model over engine time; model_C = film temperature the '
                           'cycle was solved with (NaN: the configured one)')
FATIGUE = Topic('/tva/fatigue', 'std_msgs/msg/Float64MultiArray', 'reliable', '-, -, MPa, -',
                'dim[0] "section:<sections with fatigue data>" x dim[1] "quantity:damage,cycles,max_equivalent_MPa,'
                'safety_factor": cumulative Miner damage since the solver started; every 20 cycles')
# measured channel (solver outputs, per cycle with an encoder; stations = the encoders')
MEASURED_AMPLITUDE = Topic('/tva/measured_order_amplitude', 'std_msgs/msg/Float64MultiArray', 'reliable',
                           'deg (zero-to-peak)', 'dim[0] "order:0.5,1,...,12" (24) x dim[1] "station:<encoder stations>": '
                           'measured from the encoder edges (absolute angle; NaN where that encoder\'s cycle was rejected)')
MEASURED_PHASE = Topic('/tva/measured_order_phase', 'std_msgs/msg/Float64MultiArray', 'reliable', 'deg',
                       'as /tva/measured_order_amplitude; the convention of /tva/order_phase')
ORDER_RESIDUAL = Topic('/tva/order_residual', 'std_msgs/msg/Float64MultiArray', 'reliable', 'deg',
                       'dim[0] "order:0.5,...,12" x dim[1] "station:<encoder stations>" x dim[2] "quantity:'
                       'model_amplitude_deg,model_phase_deg,amplitude_residual_deg,phasor_residual_deg": the model '
                       'beside the measurement, residual = measured - model (amplitude) and |measured - model| (phasor)')
CALIBRATION = Topic('/tva/calibration', 'std_msgs/msg/Float64MultiArray', 'latched', 'unit of each parameter',
                    'dim[0] "parameter:absolute_damping_Nms_per_rad,<damper>.viscosity_rel|<ring>.stiffness_rel,...'
                    '" x dim[1] "quantity:value,std,configured,cycles_used,rms_residual_deg": the live fit to the '
                    'measured orders (speed bins), refitted as cycles arrive')

# monitor outputs
DIAGNOSTICS = Topic('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray', 'reliable', '-',
                    'one status per check, "tva_monitor: <check>", values as KeyValue strings; about 1 Hz and on change')
ALARM = Topic('/tva/alarm', 'diagnostic_msgs/msg/DiagnosticStatus', 'latched', '-',
              'current alarm: level (OK, WARN, ERROR, STALE) and message; values: kind '
              '(ok|warn|approach|overload|stale|misfire|imbalance|temperature|damper_health|model_mismatch, '
              'precedence: stale, overload/temperature ERROR, damper_health ERROR, approach, misfire, warn/'
              'temperature WARN, imbalance, damper_health, model_mismatch), subject (the check, e.g. '
              'damper_power[ring1], or barred_range[<low>-<high>], cylinder <N>, <station>/order <k>, '
              '<damper>.viscosity, or solver), speed_rpm, speed_rate_rpm_per_s, barred_ranges (count), '
              'barred_range[i] (the barred speed ranges predicted at the current load)')
ENVELOPE = Topic('/tva/envelope', 'std_msgs/msg/Float64MultiArray', 'reliable', 'r/min, -',
                 'dim[0] "speed" (S) x dim[1] "quantity:speed_rpm,safe_load": highest scale of the current '
                 'pressure above crankcase (1 = the current load) at which every check passes, at the speeds of '
                 'the barred ranges the alarm shows; with the prediction (empty: none advised)')

# A publisher counts a subscriber as matched before that subscriber has matched the publisher:
# what is sent in between is lost on best-effort topics. Whoever waits for its subscribers
# (the source's wait_for_subscribers, tva replay) waits this much longer before sending.
# Measured on the 2-core CI machine with one core kept busy: the recorder (28 readers) matched
# the source's speed and pressure writers 2.0 s after they had matched it, and its bag lacked
# the first 1.5 s of inputs with 0.5 s here (test_live.py::test_recording_to_bag).
DISCOVERY_SETTLE_S = 2.0

INPUTS = (SPEED, ENCODER, PRESSURE)   # speed and encoder first: a recorder subscribes (and takes) in this order
SOLVER_OUTPUTS = (AMPLITUDE, PHASE, OVERALL, SECTION_TORQUE, DAMPER, CHECKS, SUMMARY, MODES, CRITICAL,
                  SCALAR_SPEED, SCALAR_FRONT, SCALAR_REAR, SCALAR_DAMPER, SCALAR_PULLEY)
CONDITION_OUTPUTS = (CYLINDER_IMEP, DAMPER_TEMPERATURE, FATIGUE)
SOLVER_OUTPUTS += CONDITION_OUTPUTS
MEASURED_OUTPUTS = (MEASURED_AMPLITUDE, MEASURED_PHASE, ORDER_RESIDUAL, CALIBRATION)
MONITOR_OUTPUTS = (DIAGNOSTICS, ALARM, ENVELOPE)
ALL = INPUTS + SOLVER_OUTPUTS + MEASURED_OUTPUTS + MONITOR_OUTPUTS
#: published only when an encoder is (source parameter encoder_wheel, or a dyno's encoder)
NEED_ENCODER = (ENCODER,) + MEASURED_OUTPUTS


def qos_profile(kind: str, depth: int | None = None):
    """The rclpy QoSProfile of a QoS kind (imports rclpy lazily: this module stays ROS-free).

    ``depth`` overrides the history depth (deep reader queues for subscribers that must not
    drop), except for a latched kind (``QosKind.history_depth``).
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    k = qos_kind(kind)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=k.history_depth(depth),
                      reliability=ReliabilityPolicy[k.reliability.upper()],
                      durability=DurabilityPolicy[k.durability.upper()])


def message_class(type_name: str):
    """The rclpy message class for 'pkg/msg/Type'."""
    import importlib
    pkg, _, name = type_name.split('/')
    return getattr(importlib.import_module(f'{pkg}.msg'), name)


QOS_TEXT = {name: kind.text for name, kind in QOS_KINDS.items()}


def markdown_table() -> str:
    """The README's topic table, written from this module (``tva topics``)."""
    groups = (('input', INPUTS + (CLOCK,)), ('solver', SOLVER_OUTPUTS), ('solver (measured)', MEASURED_OUTPUTS),
              ('monitor', MONITOR_OUTPUTS))
    lines = ['| topic | type | from | units | layout | QoS |', '|---|---|---|---|---|---|']
    for who, group in groups:
        for t in group:
            layout = t.layout.replace('|', '/')
            lines.append(f'| `{t.name}` | `{t.type}` | {who} | {t.units} | {layout} | {QOS_TEXT[t.qos]} |')
    return '\n'.join(lines)
