# The three CiA 402 servo drives: 200 W PMSM, 17-bit absolute encoder on the motor,
# harmonic gear 50:1.  Joint torque = motor torque x gear ratio.
drives:
  - name: joint1
    node_id: 1
    counts_per_rev: 131072       # encoder counts per motor revolution
    gear_ratio: 50               # motor revolutions per joint revolution
    motor_rated_torque_mnm: 640  # 0x6076; target torque 0x6071 is in per mille of it
    max_torque_permille: 3000    # 0x6072: 96 N*m at the joint
    direction: 1
    zero_offset_counts: 0
  - name: joint2
    node_id: 2
    counts_per_rev: 131072
    gear_ratio: 50
    motor_rated_torque_mnm: 640
    max_torque_permille: 3000
    direction: 1
    zero_offset_counts: 0
  - name: joint3
    node_id: 3
    counts_per_rev: 131072
    gear_ratio: 50
    motor_rated_torque_mnm: 640
    max_torque_permille: 3000
    direction: 1
    zero_offset_counts: 0
