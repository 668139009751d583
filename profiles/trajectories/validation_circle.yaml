# The paper's validation circle: centre (216.5, 250) mm, radius 70 mm, twice around.
name: paper-validation-circle
path:
  kind: circle
  center_m: [0.2165, 0.25]
  radius_m: 0.07
  start_angle_deg: 0
  sweep_deg: 720
motion:
  kind: trapezoidal
  max_velocity_m_s: 0.1
  max_acceleration_m_s2: 1.0
# The approach from the calibration path's last station (a pose the master planned and
# measured) to the circle's first: at the circle's own 0.1 m/s and 1 m/s^2, not the default
# 0.05 m/s, at which it took 4.3 s of every calibration.  The trapezoid is not jerk-limited:
# 0.5 s to settle before the first station (at 0.2 s the noisy builds' AJ-RMSE came out 3 %
# worse on average over 14 noise seeds, 13 % at worst).
approach:
  max_velocity_m_s: 0.1
  max_acceleration_m_s2: 1.0
  settle_s: 0.5
samples:
  count: 100
  settle_s: 0.1
  average_s: 0.02
settle_s: 0.2
