# The 120 mm square of square-blended.yaml, stopping at every corner (for comparison).
name: square
path:
  kind: polyline
  points_m: [[0.23, 0.19], [0.35, 0.19], [0.35, 0.31], [0.23, 0.31], [0.23, 0.19]]
motion:
  kind: ruckig
  max_velocity_m_s: 0.2
  max_acceleration_m_s2: 5.0
  max_jerk_m_s3: 2000
  stop_at_corners: true
settle_s: 0.3
