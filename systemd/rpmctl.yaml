# /etc/rpmctl/rpmctl.yaml: the service configuration (rpmctl serve --config ...).
profile: /etc/rpmctl/robot.yaml        # with bus: {interface: socketcan, channel: can0, simulate: false}
# sim_build: /etc/rpmctl/sim/table1.yaml  # only when the profile's bus simulates
socket: /run/rpmctl/control.sock
socket_mode: 0660                       # read/write for the owner and the group (octal)
socket_group: rpmctl                    # members of this group may command the robot
log_dir: /var/log/rpmctl                # one MCAP log per job
max_request_bytes: 65536
status_interval_s: 1.0
