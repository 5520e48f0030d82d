"""Damper health: the verdict on estimated damper parameters (the fit itself is the calibration's).

Input: estimates (value, standard deviation) relative to new / to the configuration, named as
the calibration names them (``tva_ros.measurement.calibration.parameters``):
``<film>.viscosity_rel`` (silicone viscosity relative to new), ``<ring>.stiffness_rel`` and
``<ring>.loss_factor_rel`` (rubber ring relative to the configuration). Unknown names are
ignored (the absolute damping is not a damper parameter).

Verdicts (``HealthThresholds``, configurable):

- Viscous damper: the silicone thins with age and overheating. Overhaul (ERROR) below 50 % of
  the new viscosity: the damper makers' criterion (silicone testing service: overhaul at 50 %
  viscosity loss, when the damping efficiency is about 80 %; measurement-notes.md). Service
  (WARN: take a fluid sample, plan the overhaul) below ``viscosity_service`` (75 %, an
  assumption: half-way to the overhaul criterion).
- Rubber ring: ageing hardens the rubber, heat softens it, both detune the ring (frequency
  ~ sqrt(k)). Service when the stiffness is off by more than ``stiffness_service`` (15 %, about
  7 % detuning), overhaul beyond ``stiffness_overhaul`` (30 %); loss factor service below 70 %,
  overhaul below 50 % of the configuration. These rubber thresholds are assumptions (no
  published criterion).

The level comes from the estimate; the text gives the 95 % interval (value +- 2 std) and says
"uncertain" when a threshold lies inside it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

from tva_ros.core.errors import TvaError
from tva_ros.core.limits import Level

VERDICT = {Level.OK: 'ok', Level.WARN: 'service', Level.ERROR: 'overhaul'}


class HealthInputError(TvaError, ValueError):
    """An estimate or a threshold that cannot be judged."""


@dataclass(frozen=True)
class HealthThresholds:
    viscosity_service: float = 0.75
    viscosity_overhaul: float = 0.5
    stiffness_service: float = 0.15
    stiffness_overhaul: float = 0.30
    loss_factor_service: float = 0.7
    loss_factor_overhaul: float = 0.5

    def __post_init__(self) -> None:
        if not 0.0 < self.viscosity_overhaul < self.viscosity_service < 1.0:
            raise HealthInputError('need 0 < viscosity_overhaul < viscosity_service < 1, got '
                                   f'{self.viscosity_overhaul}, {self.viscosity_service}')
        if not 0.0 < self.stiffness_service < self.stiffness_overhaul < 1.0:
            raise HealthInputError('need 0 < stiffness_service < stiffness_overhaul < 1, got '
                                   f'{self.stiffness_service}, {self.stiffness_overhaul}')
        if not 0.0 < self.loss_factor_overhaul < self.loss_factor_service < 1.0:
            raise HealthInputError('need 0 < loss_factor_overhaul < loss_factor_service < 1, got '
                                   f'{self.loss_factor_overhaul}, {self.loss_factor_service}')


@dataclass(frozen=True)
class DamperCondition:
    element: str
    quantity: str             # 'viscosity', 'stiffness', 'loss_factor'
    value: float              # relative (1 = new / as configured)
    std: float
    level: Level
    certain: bool             # no threshold within value +- 2 std
    text: str

    @property
    def verdict(self) -> str:
        return VERDICT[self.level]


def _judge(element: str, quantity: str, value: float, std: float, t: HealthThresholds) -> DamperCondition:
    if not (math.isfinite(value) and value > 0.0):
        raise HealthInputError(f'{element}.{quantity}: relative value must be positive and finite, got {value}')
    if not (math.isfinite(std) and std >= 0.0):
        raise HealthInputError(f'{element}.{quantity}: std must be finite and not negative, got {std}')
    lo, hi = value - 2.0 * std, value + 2.0 * std
    if quantity == 'stiffness':
        dev = abs(value - 1.0)
        level = Level.ERROR if dev > t.stiffness_overhaul else Level.WARN if dev > t.stiffness_service else Level.OK
        edges = [1.0 + s * d for d in (t.stiffness_service, t.stiffness_overhaul) for s in (-1.0, 1.0)]
        what, ref = f'rubber ring {element} stiffness', 'the configuration'
    else:
        service, overhaul = ((t.viscosity_service, t.viscosity_overhaul) if quantity == 'viscosity'
                             else (t.loss_factor_service, t.loss_factor_overhaul))
        level = Level.ERROR if value < overhaul else Level.WARN if value < service else Level.OK
        edges = [service, overhaul]
        what, ref = (('damper viscosity', 'new') if quantity == 'viscosity'
                     else (f'rubber ring {element} loss factor', 'the configuration'))
    certain = not any(lo < e < hi for e in edges)
    text = (f'{what} at {100 * value:.0f} % of {ref}: {VERDICT[level]} '
            f'(95 % interval {100 * max(lo, 0.0):.0f} ... {100 * hi:.0f} %{"" if certain else ", uncertain"})')
    return DamperCondition(element, quantity, float(value), float(std), level, certain, text)


_SUFFIX = {'.viscosity_rel': 'viscosity', '.stiffness_rel': 'stiffness', '.loss_factor_rel': 'loss_factor'}


def assess_damper(estimates: Mapping[str, tuple[float, float]],
                  thresholds: HealthThresholds = HealthThresholds()) -> list[DamperCondition]:
    """The condition of every damper parameter among ``estimates`` (name -> (value, std))."""
    out = []
    for name, (value, std) in estimates.items():
        for suffix, quantity in _SUFFIX.items():
            if name.endswith(suffix):
                out.append(_judge(name[:-len(suffix)], quantity, float(value), float(std), thresholds))
    return out


def worst(conditions: list[DamperCondition]) -> DamperCondition | None:
    """The condition to alarm on: highest level, then the furthest from its reference."""
    if not conditions:
        return None
    return max(conditions, key=lambda c: (c.level, abs(c.value - 1.0)))
