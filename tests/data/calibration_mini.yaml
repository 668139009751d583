# A short calibration collection for the golden log: a coarse computed grid of 12 stations.
name: calibration-mini
path:
  kind: grid
  count: 12
  min_singularity_margin: 0.55
motion:
  kind: trapezoidal
  max_velocity_m_s: 0.3
  max_acceleration_m_s2: 5.0
approach:
  max_velocity_m_s: 0.2
  max_acceleration_m_s2: 2.0
  settle_s: 0.05
samples:
  count: 12
  settle_s: 0.08
  average_s: 0.04
settle_s: 0.05
