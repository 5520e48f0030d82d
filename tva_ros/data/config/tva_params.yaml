# Parameters of the three tva nodes (tva launch --params FILE, or ros2 launch tva_ros tva.launch.py).
# Floats must be written with a decimal point: ROS rejects an integer for a float parameter.
/**:
  ros__parameters:
    config: rubber              # engine configuration: none, viscous, rubber, or a YAML path
tva_source:
  ros__parameters:
    profile: ramp               # steady | ramp | schedule
    ramp_from_rpm: 1000.0
    ramp_to_rpm: 2550.0
    ramp_rate_rpm_per_s: 20.0
    pressure_model: synthetic   # synthetic | digitised
    load: 1.0
    time_scale: 1.0             # 1 = real cycle timing
    loop: true
tva_solver:
  ros__parameters:
    speed_timeout_s: 1.0
tva_monitor:
  ros__parameters:
    debounce_cycles: 3
    hysteresis: 0.05
    lookahead_s: 15.0
tva_recorder:
  ros__parameters:
    use_sim_time: false
