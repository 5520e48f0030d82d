# A typical dyno test schedule: full-load steady points at the maximum-torque and rated-power
# speeds, part-load points, a full-load run-up and a part-load run-down (226 s of engine time).
# Speeds must lie within the engine's speed range (600 .. 2550 r/min); load is the fraction of
# full-load torque, 0 .. 1.2 (default 1.0).
name: dyno_test
description: steady points, full-load run-up, part-load run-down
segments:
  - steady: {speed_rpm: 800.0, duration_s: 10.0, load: 0.0}      # idle-ish warm-up, no brake load
  - ramp: {from_rpm: 800.0, to_rpm: 1200.0, rate_rpm_per_s: 40.0, load: 0.5}
  - steady: {speed_rpm: 1200.0, duration_s: 20.0, load: 1.0}     # maximum torque, 1100 Nm
  - steady: {speed_rpm: 1200.0, duration_s: 15.0, load: 0.5}
  - ramp: {from_rpm: 1200.0, to_rpm: 2200.0, rate_rpm_per_s: 50.0, load: 1.0}
  - steady: {speed_rpm: 2200.0, duration_s: 20.0, load: 1.0}     # rated power, 228 kW
  - steady: {speed_rpm: 2200.0, duration_s: 15.0, load: 0.25}
  - steady: {speed_rpm: 1800.0, duration_s: 15.0, load: 0.75}
  - ramp: {from_rpm: 1800.0, to_rpm: 1000.0, rate_rpm_per_s: 100.0, load: 0.25}
  - ramp: {from_rpm: 1000.0, to_rpm: 2550.0, rate_rpm_per_s: 25.0, load: 1.0}   # slow full-load run-up
  - ramp: {from_rpm: 2550.0, to_rpm: 1000.0, rate_rpm_per_s: 50.0, load: 0.5}   # part-load run-down
