# Nominal profile of the robot: the geometry from the drawing (PAPER.md), the drives,
# the controller of the paper's kinematic control experiment and the bus.
# Units are in the key names; everything else is SI.
name: nominal
geometry:
  base_mm: [[0, 250], [433, 0], [433, 500]]
  active_link_mm: [244, 244, 244]
  passive_link_mm: [244, 244, 244]
  encoder_bias_rad: [0, 0, 0]
  working_mode: [1, 1, 1]      # +1: th = alpha + acos(...); best singularity margin (FACTS.md)
drives: drives.yaml            # node ids, encoder and gear, rated torque
control:
  rate_hz: 1000                # 100..1000; the CAN budget tops out near 1 kHz (check prints it)
  kp_n_per_m: [35000, 35000]   # the paper's gains
  kv_n_s_per_m: [300, 300]
  velocity_filter_hz: 150      # first-order low-pass on the differenced joint angles
  torque_limit_nm: [40, 40, 40]  # joint side, applied by scaling the whole torque vector
  realtime: true               # SCHED_FIFO + mlockall + /dev/cpu_dma_latency when permitted
  rt_priority: 80
  spin_us: 0                   # e.g. 200: sleep to 200 us before each deadline, then spin (lateness p99 ~20-40 us
                               # instead of ~170, for a fifth of a core; starves other processes on 2 cores)
  idle_rate_hz: 50             # real time, every drive disabled and nothing asked: cycle at this rate (0: never);
                               # the drives' SYNC supervision (0x1006) is off meanwhile, their heartbeat consumer watches
  idle_after_s: 1.0            # quiescent this long first
limits:
  max_velocity_m_s: 0.5
  max_acceleration_m_s2: 20
  max_jerk_m_s3: 2000
  max_joint_velocity_rad_s: 6.0
  min_singularity_margin: 0.15
  workspace_x_mm: [40, 500]
  workspace_y_mm: [20, 480]
  following_error_mm: 5.0
  following_error_per_m_s_mm: 20.0
  saturation_time_s: 0.2
  missed_cycle_streak: 10
  encoder_jump_factor: 3.0
  stop_time_s: 0.15
  task_mass_estimate_kg: 3.0   # effective task-space mass, for the torque check before motion
bus:
  # The built-in simulator on python-can's in-process 'virtual' bus.  On the robot:
  #   interface: socketcan, channel: can0, simulate: false
  # interface: null uses python-can's own config file / CAN_INTERFACE etc.
  interface: virtual
  channel: rpmctl
  bitrate: 1000000
  options: {}
  simulate: true
  master_node_id: 127
  master_heartbeat_ms: 100       # the drives (0x1016) fault 250 ms after the master falls silent
  drive_heartbeat_ms: 100        # 0x1017; the master faults 250 ms after a drive falls silent
  heartbeat_timeout_factor: 2.5
  boot_timeout_s: 3.0
  sdo_timeout_s: 0.5
  tpdo_fields: [statusword, position_actual]   # 6 bytes; add torque_actual below 1 kHz
  tpdo_wait_fraction: 0.5
  stale_cycles_fault: 3
  other_master_listen_ms: 1100   # on a bus others reach (not the built-in virtual one): another master's SYNC,
                                 # NMT, SDO with or RPDOs to these drives, or node id 127's heartbeat refuses the start
