# Configuration a) of Mendes et al. (2008): no torsional vibration damper (9 stations).
engine:
  name: MWM International 7.2 L in-line six, 4-stroke TC diesel (Mendes et al. 2008)
  cylinders: 6
  firing_order: [1, 5, 3, 6, 2, 4]
  strokes: 4
  bore_m: 0.105
  stroke_m: 0.137
  conrod_length_m: 0.207
  oscillating_mass_kg: 2.521
  speed_min_rpm: 600.0
  speed_max_rpm: 2550.0
  gear_train_torque_Nm: 86.0
  crankcase_pressure_bar: 1.0
  # Full-load brake torque. Anchors from the paper: 1100 Nm at 1200 r/min, 228 kW at
  # 2200 r/min (989.7 Nm), 2550 r/min maximum speed. The points between are a smooth diesel
  # torque curve assumed here (the paper does not tabulate it); above 2200 r/min the governor
  # breakaway follows the fall of the measured peak pressure (Fig. 19).
  full_load_torque:
    speed_rpm: [600.0, 800.0, 1000.0, 1200.0, 1400.0, 1600.0, 1800.0, 2000.0, 2200.0, 2300.0, 2400.0, 2550.0]
    torque_Nm: [560.0, 760.0, 980.0, 1100.0, 1100.0, 1085.0, 1060.0, 1030.0, 989.7, 880.0, 700.0, 250.0]
stations:
  - {name: pulley, inertia_kgm2: 0.0170}
  - {name: gear_train, inertia_kgm2: 0.0090}
  - {name: crank1, inertia_kgm2: 0.0467, cylinder: 1}
  - {name: crank2, inertia_kgm2: 0.0327, cylinder: 2}
  - {name: crank3, inertia_kgm2: 0.0467, cylinder: 3}
  - {name: crank4, inertia_kgm2: 0.0467, cylinder: 4}
  - {name: crank5, inertia_kgm2: 0.0327, cylinder: 5}
  - {name: crank6, inertia_kgm2: 0.0487, cylinder: 6}
  - {name: flywheel, inertia_kgm2: 2.0750}
connections:
  - {type: shaft, from: pulley, to: gear_train, stiffness_Nm_per_rad: 1106000.0, loss_factor: 0.035}
  - {type: shaft, from: gear_train, to: crank1, stiffness_Nm_per_rad: 1631000.0, loss_factor: 0.035}
  - {type: shaft, from: crank1, to: crank2, stiffness_Nm_per_rad: 1253000.0, loss_factor: 0.035}
  - {type: shaft, from: crank2, to: crank3, stiffness_Nm_per_rad: 1253000.0, loss_factor: 0.035}
  - {type: shaft, from: crank3, to: crank4, stiffness_Nm_per_rad: 1678000.0, loss_factor: 0.035}
  - {type: shaft, from: crank4, to: crank5, stiffness_Nm_per_rad: 1253000.0, loss_factor: 0.035}
  - {type: shaft, from: crank5, to: crank6, stiffness_Nm_per_rad: 1253000.0, loss_factor: 0.035}
  - {type: shaft, from: crank6, to: flywheel, stiffness_Nm_per_rad: 1976000.0, loss_factor: 0.035}
absolute_damping:
  # piston rings and oil film, fitted by the authors to the no-damper dyno measurement
  damping_Nms_per_rad: 2.0
  stations: [crank1, crank2, crank3, crank4, crank5, crank6]
sections:
  front_end: {from: pulley, to: gear_train}
  rear_end: {from: crank6, to: flywheel}
measurement_station: pulley
# station where the gear train takes its constant torque off the crankshaft
gear_train_station: gear_train
limits:
  # warn .. error; single-valued limits of the paper warn at 90 %
  front_end_torque_Nm: {warn: 1810.8, error: 2012.0}
  rear_end_torque_Nm: {warn: 4871.7, error: 5413.0}
  order_amplitude_deg: {warn: 0.20, error: 0.25}
fatigue:
  # Crankshaft fatigue (tva_ros.condition.fatigue). ASSUMPTIONS, not published by the paper:
  # nominal shear stress T / W_p with W_p = pi d^3 / 16 of an assumed solid journal, front
  # nose d = 62 mm, rear journal d = 85 mm; fillet stress = stress_concentration x nominal
  # (1.6, a typical torsional fillet factor: the fillet geometry is not published). Endurance
  # limit: IACS UR M53 journal-fillet fatigue strength sigma_DW = K (0.42 sB + 39.3)
  # [0.264 + 1.073 D^-0.2 + (785 - sB) / 4900 + 196 / sB sqrt(1 / R_G)] for sB = 800 MPa,
  # K = 1.05 (die-forged), R_G = 4 mm, in pure torsion tau_DW = sigma_DW / sqrt(3)
  # (UR M53's equivalent stress). S-N slope 5 (shear S-N curves of EN 1993-1-9) to the knee at
  # 1e7 cycles, Haibach slope 2 x 5 - 1 = 9 below it; Goodman with tau_u = sB / sqrt(3).
  sn_slope: 5.0
  knee_cycles: 1.0e+7
  slope_below_knee: 9.0
  ultimate_shear_strength_MPa: 461.9
  sections:
    front_end: {section_modulus_m3: 4.680e-5, stress_concentration: 1.6, endurance_limit_MPa: 194.2}
    rear_end: {section_modulus_m3: 1.2058e-4, stress_concentration: 1.6, endurance_limit_MPa: 187.6}
