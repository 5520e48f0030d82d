# Full-load run-up 1000 -> 2550 r/min at 50 r/min/s (31 s ramp, 41 s of engine time in all),
# as on the dyno when the torsional vibration of the crankshaft is measured against speed.
# Use: python -m tva_ros.ros.nodes.source --ros-args -p profile:=schedule -p schedule_file:=schedule_runup.yaml
name: runup_full_load
description: settle 5 s at 1000 r/min, run up at 50 r/min/s to the maximum speed, hold 5 s
segments:
  - steady: {speed_rpm: 1000.0, duration_s: 5.0, load: 1.0}
  - ramp: {from_rpm: 1000.0, to_rpm: 2550.0, rate_rpm_per_s: 50.0, load: 1.0}
  - steady: {speed_rpm: 2550.0, duration_s: 5.0, load: 1.0}
