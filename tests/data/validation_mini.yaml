# A short validation collection for the golden log: 8 stations on the validation circle.
name: validation-mini
path:
  kind: circle
  center_m: [0.2165, 0.25]
  radius_m: 0.07
  sweep_deg: 360
motion:
  kind: trapezoidal
  max_velocity_m_s: 0.25
  max_acceleration_m_s2: 4.0
approach:
  max_velocity_m_s: 0.2
  max_acceleration_m_s2: 2.0
  settle_s: 0.05
samples:
  count: 8
  settle_s: 0.08
  average_s: 0.04
settle_s: 0.05
