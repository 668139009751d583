# The nominal profile at a 250 Hz loop: the golden replay logs are recorded with it so
# that each stays well under 1 MB.  Everything else as profiles/robot.yaml.
name: nominal-250hz
geometry:
  base_mm: [[0, 250], [433, 0], [433, 500]]
  active_link_mm: [244, 244, 244]
  passive_link_mm: [244, 244, 244]
  encoder_bias_rad: [0, 0, 0]
  working_mode: [1, 1, 1]
drives: ../../profiles/drives.yaml
control:
  rate_hz: 250
  kp_n_per_m: [10000, 10000]  # stable with the synchronous RPDO applied at the next SYNC (one more period of delay)
  kv_n_s_per_m: [150, 150]
  velocity_filter_hz: 60
  torque_limit_nm: [40, 40, 40]
  realtime: true
bus:
  interface: virtual
  channel: rpmctl
  simulate: true
  eds: ../../profiles/drive.eds
