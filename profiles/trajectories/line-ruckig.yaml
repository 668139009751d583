# The paper's line with a jerk-limited (ruckig) profile instead of the trapezoid.
name: paper-line-ruckig
path:
  kind: line
  start_m: [0.22, 0.19]
  end_m: [0.35, 0.29]
motion:
  kind: ruckig
  max_velocity_m_s: 0.2
  max_acceleration_m_s2: 5.0
  max_jerk_m_s3: 200.0
repeats: 1
settle_s: 0.3
