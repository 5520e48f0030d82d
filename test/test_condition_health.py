"""Damper-health verdicts (tva_ros.condition.health) on estimated damper parameters."""
import pytest

from tva_ros.condition.health import HealthInputError, HealthThresholds, assess_damper, worst
from tva_ros.core.limits import Level


def test_viscosity_verdicts_and_the_issue_text():
    (c,) = assess_damper({'viscous_damper.viscosity_rel': (0.62, 0.02)})
    assert c.text.startswith('damper viscosity at 62 % of new: service')
    assert c.level == Level.WARN and c.verdict == 'service' and c.certain
    assert '95 % interval 58 ... 66 %' in c.text
    (c,) = assess_damper({'viscous_damper.viscosity_rel': (0.45, 0.01)})
    assert c.level == Level.ERROR and c.verdict == 'overhaul'           # the 50 % criterion
    (c,) = assess_damper({'viscous_damper.viscosity_rel': (0.97, 0.05)})
    assert c.level == Level.OK and c.certain
    (c,) = assess_damper({'viscous_damper.viscosity_rel': (0.52, 0.03)})
    assert c.level == Level.WARN and not c.certain and c.text.endswith(', uncertain)')


def test_thresholds_are_configurable():
    t = HealthThresholds(viscosity_service=0.6)
    (c,) = assess_damper({'f.viscosity_rel': (0.62, 0.0)}, t)
    assert c.level == Level.OK
    with pytest.raises(HealthInputError, match='viscosity_overhaul < viscosity_service'):
        HealthThresholds(viscosity_service=0.4)


def test_rubber_ring_stiffness_both_ways_and_loss_factor():
    est = {'ring1.stiffness_rel': (1.18, 0.02), 'ring2.stiffness_rel': (0.65, 0.02),
           'ring1.loss_factor_rel': (0.95, 0.05), 'ring2.loss_factor_rel': (0.6, 0.02),
           'absolute_damping_Nms_per_rad': (2.1, 0.1)}
    cond = {(c.element, c.quantity): c for c in assess_damper(est)}
    assert set(cond) == {('ring1', 'stiffness'), ('ring2', 'stiffness'), ('ring1', 'loss_factor'),
                         ('ring2', 'loss_factor')}                       # absolute damping ignored
    assert cond['ring1', 'stiffness'].level == Level.WARN            # hardened by 18 %
    assert cond['ring2', 'stiffness'].level == Level.ERROR           # softened by 35 %
    assert cond['ring1', 'loss_factor'].level == Level.OK
    assert cond['ring2', 'loss_factor'].level == Level.WARN
    assert cond['ring2', 'stiffness'].text.startswith(
        'rubber ring ring2 stiffness at 65 % of the configuration: overhaul')
    assert worst(list(cond.values())) is cond['ring2', 'stiffness']
    assert worst([]) is None


def test_bad_estimates_are_named():
    with pytest.raises(HealthInputError, match='f.viscosity: relative value'):
        assess_damper({'f.viscosity_rel': (-0.1, 0.01)})
    with pytest.raises(HealthInputError, match='std'):
        assess_damper({'f.viscosity_rel': (0.8, float('nan'))})


def test_condition_package_is_pure_numerics():
    """No rclpy, *_msgs or ament behind any condition module (the package rule)."""
    import subprocess
    import sys
    code = ('import sys, tva_ros.condition.misfire, tva_ros.condition.thermal, tva_ros.condition.fatigue, '
            'tva_ros.condition.envelope, tva_ros.condition.health, tva_ros.condition.bench; '
            'print(",".join(sorted(m for m in sys.modules if m.startswith(("rclpy", "ament")) '
            'or m.endswith("_msgs"))))')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ''
