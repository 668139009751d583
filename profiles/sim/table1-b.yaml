# A simulated build: Table I again, built with the other drive model (sim/drive-b.eds):
# RPDO1-2 and TPDO1-3 + TPDO5 valid at boot (8 TPDO objects, more than the master's EDS
# lists), no 0x1006 / 0x60C2 / 0x608F / 0x6091 / 0x605B, 0x605A = 6 (stays in QUICK STOP
# ACTIVE), 0x6007 = 0 (keeps the last torque when the master is lost, until rpmctl writes
# it), 0x605E = 0 (power off on a fault), RTR allowed on its TPDOs.
name: table1-b
geometry:
  base_mm: [[0, 250], [433, 2.1571], [436.5436, 500.4123]]
  active_link_mm: [243.4827, 243.5634, 242.3579]
  passive_link_mm: [243.8194, 243.9168, 246.7952]
  encoder_bias_rad: [2.2215e-3, 1.2223e-3, 2.7343e-3]
  working_mode: [1, 1, 1]
encoder:
  noise_rad: 0.0          # Gaussian noise added to every reading (quantisation is always on)
  seed: 1
dynamics:
  # A 200 W servo motor has a rotor of about 1.4e-5 kg m^2; through a 50:1 harmonic gear
  # that is 0.035 kg m^2 at the joint, the largest inertia in the machine.
  rotor_inertia_kg_m2: 1.4e-5
  # Aluminium active link, 244 mm, about 0.3 kg: m l^2 / 3 = 6e-3 kg m^2 about the joint.
  active_link_inertia_kg_m2: 6.0e-3
  # Passive link about 0.3 kg, lumped half at B_i and half at O (documented model).
  passive_link_mass_kg: 0.3
  # End-effector joint and tool.
  end_effector_mass_kg: 0.5
  # Harmonic gear friction at the joint: a few per cent of the 32 N*m rated torque.
  viscous_nm_s_per_rad: 0.5
  coulomb_nm: 0.8
  # tanh smoothing of the Coulomb term: stiff enough to hold, soft enough for RK4 at 1 kHz
  coulomb_smoothing_rad_s: 0.02
initial_position_mm: [290, 250]
# The drives as built: each drive model's EDS (which objects it has, its default PDO set and
# option codes) and the drive's own units.  Nothing here comes from the master's drives.yaml:
# a profile that disagrees with these is wrong, and the checks before torque must say so.
# sync_loss_periods: the drive's SYNC window (with 0x1006 set, in every state).  Real drives
# fault after ~1.5-2 periods (the simulator's default, 2); this build allows 50 (50 ms at
# 1 kHz, below the 250 ms heartbeat consumer) because the in-process real-time simulator on
# this shared VM sees 8-20 ms gaps between cycles.  Tests of the realistic window use 2.
drives:
  - &drive {node_id: 1, eds: drive-b.eds, counts_per_rev: 131072, gear_ratio: 50, motor_rated_torque_mnm: 640,
            max_torque_permille: 3000, direction: 1, zero_offset_counts: 0, quick_stop_time_s: 0.1,
            sync_loss_periods: 50}
  - {<<: *drive, node_id: 2}
  - {<<: *drive, node_id: 3}
