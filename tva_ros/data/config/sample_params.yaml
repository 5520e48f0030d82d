# How bags/sample_runup was recorded: tva demo --params config/sample_params.yaml --record bags/sample_runup
# A full-load run-up of the rubber-damper engine, 1000 -> 2550 r/min at 100 r/min per second,
# 360 samples per cycle (0.5 deg), 2 % cylinder-to-cylinder spread, 4x real time.
/**:
  ros__parameters:
    config: rubber
tva_source:
  ros__parameters:
    profile: ramp
    ramp_from_rpm: 1000.0
    ramp_to_rpm: 2550.0
    ramp_rate_rpm_per_s: 100.0
    pressure_model: synthetic
    load: 1.0
    samples_per_cycle: 360
    cylinder_variation_pct: 2.0
    seed: 7
    time_scale: 4.0
    stop_at_end: true
tva_solver:
  ros__parameters:
    use_sim_time: true
tva_monitor:
  ros__parameters:
    use_sim_time: true
tva_recorder:
  ros__parameters:
    use_sim_time: true
