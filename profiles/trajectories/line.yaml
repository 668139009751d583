# The paper's kinematic control experiment: a straight line, trapezoidal velocity.
name: paper-line
path:
  kind: line
  start_m: [0.22, 0.19]
  end_m: [0.35, 0.29]
motion:
  kind: trapezoidal
  max_velocity_m_s: 0.2
  max_acceleration_m_s2: 5.0
repeats: 1
approach:
  max_velocity_m_s: 0.05
  max_acceleration_m_s2: 0.5
  settle_s: 0.2
settle_s: 0.3
