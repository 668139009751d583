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
# The approach from the pose the robot was left in to the first station: 0.15 m/s and 1 m/s^2
# (the path's own speed, half its acceleration), not the default 0.05 m/s, at which the ~200 mm
# from the simulator's start took 4.5 s of every calibration.  The trapezoid is not
# jerk-limited: 0.5 s to settle before the first station (at 0.2 s the noisy builds' AJ-RMSE
# came out 3 % worse on average over 14 noise seeds, 13 % at worst).  On a new robot, slow it
# in a copy of this file (approach: max_velocity_m_s) if the first move worries you.
approach:
  max_velocity_m_s: 0.15
  max_acceleration_m_s2: 1.0
  settle_s: 0.5
samples:
  count: 100
  settle_s: 0.12
  average_s: 0.05
settle_s: 0.2
