# The recommended calibration path: about 100 stations on a grid over the part of the
# workspace that every chain reaches with a singularity margin of at least 0.3, computed
# from the profile's geometry (rpmctl.calibration.paths), visited in serpentine order.
# Condition number about 1.6e2 against 8e5 for the paper's circle (rpmctl calibrate --json).
name: calibration-grid
path:
  kind: grid
  count: 100
  min_singularity_margin: 0.3
motion:
  kind: ruckig            # jerk-limited: short settling at each station
  max_velocity_m_s: 0.15
  max_acceleration_m_s2: 2.0
  max_jerk_m_s3: 100.0
# The approach at the path's own speed, not the default 0.05 m/s: it starts from a pose the
# master measured (the validation circle's from the calibration path's last station), and
# the ~200 mm to the first station took 4.3 s of every calibration at the default.  The
# trapezoid is not jerk-limited: 0.5 s to settle before the first station (at 0.2 s the
# noisy builds' AJ-RMSE came out 3 % worse on average over 14 noise seeds, 13 % at worst).
approach:
  max_velocity_m_s: 0.15
  max_acceleration_m_s2: 1.0
  settle_s: 0.5
samples:
  count: 100
  settle_s: 0.12
  average_s: 0.05
settle_s: 0.2
