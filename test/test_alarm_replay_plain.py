"""``AlarmReplay.feed`` against the live state machine driven cycle by cycle (the plain path).

The replay of ``tva analyze`` precomputes per chunk (the checks' values as Python floats, the
cycles with a misfire or imbalance flag) and gathers the levels at the end; the monitor node
calls ``AlarmState.update``, ``misfire_alarm`` and ``AlarmState.alarm`` once per cycle. Both must
give the same levels and the same alarm changes, whatever the chunking.
"""
import numpy as np
import pytest

from tva_ros.core.config import load_config
from tva_ros.core.limits import Check, Level
from tva_ros.core.pipeline import Solver
from tva_ros.monitoring.alarms import AlarmReplay, AlarmState, MonitorSettings, misfire_alarm


def _run(n: int, seed: int):
    """Checks that cross WARN and ERROR back and forth (with plateaus near the thresholds, where
    the hysteresis and the debounce act) and misfire / imbalance states switched on and off."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.04, 0.08, n))
    speed = np.linspace(1000.0, 2500.0, n)
    checks = []
    for k in range(4):
        base = 0.5 + 0.6 * np.sin(np.linspace(0, (3 + k) * np.pi, n)) ** 2
        value = np.where(rng.random(n) < 0.1, base * rng.uniform(0.9, 1.1, n), base) * 100.0
        checks.append(Check(f'check{k}', 'W', value, np.full(n, 80.0), np.full(n, 100.0)))
    rate = np.zeros((n, 6))
    on = (np.arange(n) // 37) % 5 == 1                            # misfire stretches
    rate[on, rng.integers(0, 6)] = rng.uniform(1, 30, on.sum())
    flags = np.zeros((n, 6), dtype=bool)
    flags[(np.arange(n) // 53) % 4 == 2, 2] = True                # imbalance stretches
    loss = np.where(flags, 0.2, np.nan)
    return t, speed, checks, (rate, flags, loss)


def _plain(t, speed, checks, misfire, settings):
    """The monitor node's loop: one ``AlarmState`` fed cycle by cycle."""
    st = AlarmState(settings.debounce_cycles, settings.hysteresis)
    names = [c.name for c in checks]
    levels, changes, last = [], [], None
    for i in range(len(t)):
        st.update(names, np.array([[c.value[i], c.warn[i], c.error[i]] for c in checks]))
        levels.append([int(st.states[nm].level) for nm in names])
        mis, imb = misfire_alarm(misfire[0][i], misfire[1][i], misfire[2][i])
        st.set_condition('misfire', mis)
        st.set_condition('imbalance', imb)
        alarm = st.alarm(float(speed[i]))
        if alarm.key != last:
            changes.append((i, alarm))
            last = alarm.key
    return np.array(levels).T, changes


@pytest.mark.parametrize('chunk', [1, 7, 256, 10_000])
def test_feed_equals_the_state_machine_cycle_by_cycle(chunk):
    settings = MonitorSettings()
    t, speed, checks, misfire = _run(3000, seed=chunk)
    want_levels, want_changes = _plain(t, speed, checks, misfire, settings)
    replay = AlarmReplay(Solver(load_config('rubber')), settings)
    got = []
    for a in range(0, len(t), chunk):
        sl = slice(a, a + chunk)
        got.append(replay.feed(t[sl], speed[sl], [Check(c.name, c.unit, c.value[sl], c.warn[sl], c.error[sl])
                                                  for c in checks], None, tuple(m[sl] for m in misfire)))
    levels = np.concatenate(got, axis=1)
    assert levels.shape == want_levels.shape
    np.testing.assert_array_equal(levels, want_levels)
    assert [(i, a) for i, a, _ in replay.changes] == want_changes
    # the case exercises what it claims: every level, and misfire and imbalance alarms
    assert set(np.unique(levels)) == {int(Level.OK), int(Level.WARN), int(Level.ERROR)}
    kinds = {a.kind for _, a in want_changes}
    assert {'misfire', 'imbalance', 'overload', 'warn', 'ok'} <= kinds, kinds
