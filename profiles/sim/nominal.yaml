# A simulated build exactly to the drawing: for controller tests without model error.
name: nominal-build
geometry:
  base_mm: [[0, 250], [433, 0], [433, 500]]
  active_link_mm: [244, 244, 244]
  passive_link_mm: [244, 244, 244]
  encoder_bias_rad: [0, 0, 0]
  working_mode: [1, 1, 1]
encoder:
  noise_rad: 0.0
  seed: 1
initial_position_mm: [290, 250]
