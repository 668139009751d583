# The three CiA 402 servo drives: 200 W PMSM, 17-bit absolute encoder on the motor,
# harmonic gear 50:1.  Joint torque = motor torque x gear ratio.
# sync_supervision: true writes 0x1006 = the loop period: the drive then faults (EMCY 0x8700,
# 0x6007) when SYNC is missing for its own window (typically 1.5-2 periods), in every state;
# the orderly shutdown clears it first.  Set it false on a host whose cycle gaps exceed that
# window (this VM shows 8-20 ms gaps in real time): 0x1006 = 0, and the heartbeat consumer
# (0x1016, 250 ms) is the only watch on the master.  See hal/canopen/OBJECTS.md.
drives:
  - name: joint1
    node_id: 1
    counts_per_rev: 131072       # encoder counts per motor revolution
    gear_ratio: 50               # motor revolutions per joint revolution
    motor_rated_torque_mnm: 640  # 0x6076; target torque 0x6071 is in per mille of it
    max_torque_permille: 3000    # 0x6072: 96 N*m at the joint
    direction: 1
    zero_offset_counts: 0
    sync_supervision: true
  - name: joint2
    node_id: 2
    counts_per_rev: 131072
    gear_ratio: 50
    motor_rated_torque_mnm: 640
    max_torque_permille: 3000
    direction: 1
    zero_offset_counts: 0
    sync_supervision: true
  - name: joint3
    node_id: 3
    counts_per_rev: 131072
    gear_ratio: 50
    motor_rated_torque_mnm: 640
    max_torque_permille: 3000
    direction: 1
    zero_offset_counts: 0
    sync_supervision: true
