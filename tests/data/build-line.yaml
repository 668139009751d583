# Table I, standing at the start of the paper's line (no approach move: a short log).
name: table1-at-line-start
geometry:
  base_mm: [[0, 250], [433, 2.1571], [436.5436, 500.4123]]
  active_link_mm: [243.4827, 243.5634, 242.3579]
  passive_link_mm: [243.8194, 243.9168, 246.7952]
  encoder_bias_rad: [2.2215e-3, 1.2223e-3, 2.7343e-3]
  working_mode: [1, 1, 1]
encoder:
  noise_rad: 1.0e-4
  seed: 7
initial_position_mm: [220, 190]
