"""A measured run of a "true" engine: speeds, pressures and encoder messages of a ramp (no ROS).

The true engine may differ from the configuration the solver uses (other absolute damping,
an aged damper: ``truth``, parameter names of ``measurement.calibration.parameters``); its
vibration at the encoder's station is turned into edge times by ``sim.encoder.run_edges`` with
the disturbances of a dyno (pitch errors, jitter, counter). Used by the tests, the benchmark
and ``tva_ros.ros.input_bag`` to make bags as a dyno records them.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
from numpy.typing import NDArray

from tva_ros.core.config import EngineConfig
from tva_ros.core.pipeline import Solver
from tva_ros.core.pressure import SyntheticPressure
from tva_ros.sim.encoder import DEFAULT_COUNTER_HZ, DEFAULT_JITTER_S, Wheel, ramp_cycles, run_edges, station_phasors


@dataclass(frozen=True)
class MeasuredRun:
    speed_rpm: NDArray        # (B,) mean speed of each cycle
    rate_rpm_per_s: NDArray   # (B,)
    pressure_bar: NDArray     # (B, cylinders, N)
    edges: NDArray            # (B, 2, E) encoder messages
    true_config: EngineConfig

    @property
    def duration_s(self) -> NDArray:
        return 120.0 / self.speed_rpm


def measured_ramp(config: EngineConfig, truth: Mapping[str, float], start_rpm: float = 1000.0,
                  end_rpm: float = 2550.0, rate_rpm_per_s: float = 25.0, *, station: str | None = None,
                  wheel: Wheel | None = None, seed: int = 0, load: float = 1.0, cycle_variation: float = 0.02,
                  pitch_rms_deg: float = 0.01, jitter_s: float = DEFAULT_JITTER_S,
                  counter_hz: float | None = DEFAULT_COUNTER_HZ, n_samples: int = 720,
                  wheel_seed: int | None = None) -> MeasuredRun:
    """A constant-rate ramp of the true engine ``apply_parameters(config, truth)``, 60-2 wheel by default.

    ``wheel_seed``: draw the wheel's pitch errors from their own generator, so that runs of
    other lengths and seeds (a calibration run and a run-up) see the same wheel; None: from
    the run's generator (``seed``), after the pressures.
    """
    from tva_ros.measurement.calibration import apply_parameters
    true_cfg = apply_parameters(config, dict(truth))
    speeds, rates = ramp_cycles(start_rpm, end_rpm, rate_rpm_per_s)
    rng = np.random.default_rng(seed)
    base = SyntheticPressure(config.engine).traces_bar(speeds, load, n_samples)
    scale = 1.0 + cycle_variation * rng.standard_normal((speeds.size, config.engine.cylinders))
    crank = config.engine.crankcase_pressure_bar
    pressure = crank + (base[:, None, :] - crank) * scale[:, :, None]
    x = station_phasors(Solver(true_cfg).solve(speeds, pressure), station)
    wheel_rng = rng if wheel_seed is None else np.random.default_rng(wheel_seed)
    wheel = (wheel or Wheel.toothed(60, 2)).with_pitch_errors(pitch_rms_deg, wheel_rng) if pitch_rms_deg else \
        (wheel or Wheel.toothed(60, 2))
    edges = run_edges(wheel, speeds, rates, x, rng=rng, counter_hz=counter_hz, jitter_s=jitter_s)
    return MeasuredRun(speeds, rates, pressure, edges, true_cfg)


def parse_wheel(text: str) -> Wheel:
    """'60-2', '36-1', '360' (teeth, none missing) or 'zebra:90' (zebra tape, butt joint: 1 edge out)."""
    t = str(text).strip()
    try:
        if t.startswith('zebra:'):
            return Wheel.zebra(int(t[6:]))
        teeth, _, missing = t.partition('-')
        return Wheel.toothed(int(teeth), int(missing or 0))
    except ValueError as exc:
        raise ValueError(f"encoder wheel {text!r}: expected 'teeth-missing' (60-2), 'teeth' (360) or "
                         f"'zebra:stripes' ({exc})") from None


class EncoderSource:
    """Encoder messages cycle by cycle, from a "true" engine (the source node's encoder channel).

    ``cycle(speed_rpm, pressure_bar)`` solves the true engine for that cycle's pressure and
    turns its vibration at ``station`` into the edges of ``wheel`` with the disturbances; the
    speed rate inside the cycle is the backward difference of consecutive cycles' speeds.
    """

    def __init__(self, config: EngineConfig, truth: Mapping[str, float], wheel: Wheel, *, station: str | None = None,
                 pitch_rms_deg: float = 0.01, jitter_s: float = DEFAULT_JITTER_S,
                 counter_hz: float | None = DEFAULT_COUNTER_HZ, seed: int | None = 0):
        from tva_ros.measurement.calibration import apply_parameters
        self.true_config = apply_parameters(config, dict(truth))
        self.solver = Solver(self.true_config)
        self.j = self.true_config.index(station or config.measurement_station)
        self.rng = np.random.default_rng(seed)
        self.wheel = wheel.with_pitch_errors(pitch_rms_deg, self.rng) if pitch_rms_deg > 0 else wheel
        self.jitter_s, self.counter_hz = jitter_s, counter_hz
        self._last: float | None = None

    def reset(self) -> None:
        """The next cycle does not follow the last one (a jump, a restart): its rate is 0."""
        self._last = None

    def cycle(self, speed_rpm: float, pressure_bar: NDArray) -> NDArray:
        x = self.solver.solve(speed_rpm, pressure_bar).theta[0, :, self.j]
        last, self._last = self._last, float(speed_rpm)
        if last is not None and abs(speed_rpm - last) > 100.0:      # a jump (loop restart): not a ramp
            last = None
        rate = 0.0 if last is None else (speed_rpm - last) / (60.0 / speed_rpm + 60.0 / last)
        return run_edges(self.wheel, [speed_rpm], [rate], x[None], rng=self.rng, counter_hz=self.counter_hz,
                         jitter_s=self.jitter_s)[0]
