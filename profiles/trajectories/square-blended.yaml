# A 120 mm square with blended corners (stop_at_corners: false): each corner is replaced by a
# smooth (G2) blend that stays within blend_tolerance_mm of the corner, driven at the speed the
# acceleration and jerk limits allow through it; one jerk-limited profile along the whole square.
# square.yaml is the same path stopping at every corner, for comparison.
name: square-blended
path:
  kind: polyline
  points_m: [[0.23, 0.19], [0.35, 0.19], [0.35, 0.31], [0.23, 0.31], [0.23, 0.19]]
motion:
  kind: ruckig
  max_velocity_m_s: 0.2
  max_acceleration_m_s2: 5.0
  max_jerk_m_s3: 2000
  stop_at_corners: false
  blend_tolerance_mm: 2.0
settle_s: 0.3
