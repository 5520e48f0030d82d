"""Model against measurement: per cycle and order, the model's amplitude and phase beside the measured.

The model no longer describes the engine (a damper failing, a wrong configuration) when the
measured orders leave a band around the model's. ``compare`` gives, for B cycles, the model's
amplitude and phase at the encoder's station, the measured ones, and the residuals;
``Comparison.outside`` applies a band of ``abs_deg`` + ``rel`` x model amplitude.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tva_ros.core.errors import TvaError
from tva_ros.core.excitation import ORDERS
from tva_ros.core.pipeline import Results
from tva_ros.measurement.encoder import MeasuredOrders


class ComparisonError(TvaError, ValueError):
    """Measured orders and model results that cannot be compared; the message names the problem."""


@dataclass(frozen=True)
class Comparison:
    """B cycles x 24 orders at one station; degrees."""
    station: str
    speed_rpm: NDArray                 # (B,) the model's (solved) speeds
    amplitude_deg: NDArray             # (B, 24) measured
    phase_deg: NDArray
    model_amplitude_deg: NDArray       # (B, 24)
    model_phase_deg: NDArray
    residual_phasor_deg: NDArray       # (B, 24) |measured - model| as phasors (amplitude and phase)

    orders = ORDERS

    @property
    def residual_amplitude_deg(self) -> NDArray:
        """Measured minus model amplitude (B, 24)."""
        return self.amplitude_deg - self.model_amplitude_deg

    def outside(self, abs_deg: float, rel: float = 0.0, *, phase: bool = False) -> NDArray:
        """(B, 24) True where the measurement leaves the band abs_deg + rel x model amplitude
        (amplitude residual; ``phase``: the phasor residual, which also sees a phase shift)."""
        r = self.residual_phasor_deg if phase else np.abs(self.residual_amplitude_deg)
        return r > abs_deg + rel * self.model_amplitude_deg


def compare(measured: MeasuredOrders, results: Results, station: str | None = None,
            max_speed_mismatch_rpm: float = 5.0) -> Comparison:
    """Measured orders of B cycles beside the model's results of the same B cycles.

    The cycles pair by position; a speed mismatch beyond ``max_speed_mismatch_rpm`` between the
    encoder's mean speed and the solved speed means they are not the same cycles.
    """
    cfg = results.config
    station = station or cfg.measurement_station
    if station not in cfg.station_names:
        raise ComparisonError(f'unknown station {station!r} (stations: {", ".join(cfg.station_names)})')
    if len(measured) != results.speed_rpm.shape[0]:
        raise ComparisonError(f'{len(measured)} measured cycle(s) against {results.speed_rpm.shape[0]} solved')
    gap = np.abs(measured.speed_rpm - results.speed_rpm)
    if gap.size and gap.max() > max_speed_mismatch_rpm:
        i = int(np.argmax(gap))
        raise ComparisonError(f'cycle {i}: encoder speed {measured.speed_rpm[i]:.1f} r/min against solved '
                              f'{results.speed_rpm[i]:.1f} r/min: not the same cycle')
    model = results.theta[:, :, cfg.index(station)]
    return Comparison(station, results.speed_rpm, measured.amplitude_deg, measured.phase_deg,
                      np.degrees(np.abs(model)), np.degrees(np.angle(model)),
                      np.degrees(np.abs(measured.phasor_rad - model)))
