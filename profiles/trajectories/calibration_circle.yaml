# The paper's calibration path: M = 100 points on a circle of centre (290, 250) mm,
# radius 40 mm.  Badly conditioned (FACTS.md); `rpmctl calibrate --path paper`.
name: paper-calibration-circle
path:
  kind: circle
  center_m: [0.29, 0.25]
  radius_m: 0.04
  start_angle_deg: 0
  sweep_deg: 360
motion:
  kind: trapezoidal
  max_velocity_m_s: 0.1
  max_acceleration_m_s2: 1.0
samples:
  count: 100
  settle_s: 0.15
  average_s: 0.05
settle_s: 0.2
