# The README demo: a full-load run-up of the rubber-damper engine through its critical speeds,
# 1000 -> 2550 r/min at 25 r/min per second (62 s of engine time), run 5x faster than real time.
# The source publishes /clock; solver and monitor follow it (use_sim_time). The source also
# publishes the crank encoder of an aged damper (below).
/**:
  ros__parameters:
    config: rubber
tva_source:
  ros__parameters:
    profile: ramp
    ramp_from_rpm: 1000.0
    ramp_to_rpm: 2550.0
    ramp_rate_rpm_per_s: 25.0
    pressure_model: synthetic
    load: 1.0
    time_scale: 5.0
    stop_at_end: true
    # the measured channel: a 60-2 wheel at the pulley of a "true" engine whose first rubber ring
    # has aged (20 % softer than configured): the solver calibrates it live (/tva/calibration),
    # the monitor says the damper needs service (damper_health)
    encoder_wheel: '60-2'
    encoder_true_parameters: 'ring1.stiffness_rel=0.8'
tva_solver:
  ros__parameters:
    use_sim_time: true
tva_monitor:
  ros__parameters:
    use_sim_time: true
    lookahead_s: 15.0
tva_recorder:
  ros__parameters:
    use_sim_time: true
