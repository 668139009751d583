# The daemon tests' profile: 250 Hz and a generous following-error bound, so that a loaded
# CI machine (late cycles: the real-time simulator then advances with the torque held)
# does not fault the protocol tests, nor a heartbeat thread delayed by the load, nor one
# long scheduling stall (the drives' own 500 ms consumer still watches the master).
name: service-test-250hz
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
  heartbeat_timeout_factor: 5.0   # 500 ms: a loaded CI machine can delay the heartbeat thread
limits:
  following_error_mm: 40
  following_error_per_m_s_mm: 50
  missed_cycle_streak: 50
  max_stall_s: 0.2                # the default 50 ms faulted 1 run in ~20 on a loaded 2-core VM (60 ms stall)
