"""A drive found OPERATION ENABLED at start: a previous master enabled it, took its
supervision away (no heartbeat consumer, no SYNC watch: as a foreign tool might) and died.
The drive keeps its last torque.  The next master says so and stops it on the drive's own
quick-stop ramp by SDO before the NMT reset (which would cut the power stage mid-motion).
Real time on python-can's threaded virtual bus: the drives' ramps run on the wall clock."""

import logging
import struct
import time

from rpmctl.rig import build_rig
from rpmctl_hal import cia402
from rpmctl_hal.canopen.hardware import CanopenHardware
from rpmctl_hal.types import JointCommand, Lifecycle

S = cia402.State


def test_a_drive_left_enabled_is_reported_and_quick_stopped_before_the_reset(profile, build, caplog):
    rig = build_rig(profile, build, lockstep=False, transport="bus")
    nxt = None
    try:
        first = rig.hardware
        first.configure()
        first.activate()
        t0 = time.monotonic()
        for k in range(20):
            first.read(time.monotonic() - t0)
            first.write(JointCommand((0.0, 0.0, 0.0)))
            time.sleep(0.001)
        for node in first.nodes:  # the foreign master's settings: nobody watches the master any more
            node.sdo.download(0x1016, 1, struct.pack("<I", 0))
            node.sdo.download(0x1006, 0, struct.pack("<I", 0))
        first.network.disconnect()  # then it dies: no goodbye, its frames stop
        first.network = None
        t_dead = rig.sim.sim_time
        time.sleep(0.6)  # longer than any heartbeat consumer it had
        assert rig.sim.states() == (S.OPERATION_ENABLED,) * 3, rig.sim.states()

        nxt = CanopenHardware(first.config)  # the next master, on the same bus
        with caplog.at_level(logging.WARNING, logger="rpmctl_hal.canopen.hardware"):
            nxt.configure()
        assert nxt.state is Lifecycle.INACTIVE
        for i, spec in enumerate(nxt.config.drives):
            found = nxt.found_at_start[i]
            assert found["enabled"] and found["state"] == "OPERATION ENABLED" and not found["faulted"], found
            text = f"node {spec.node_id} ({spec.name}) was found OPERATION ENABLED at start"
            assert found["message"].startswith(text), found["message"]
            assert "quick stop by SDO" in found["stopped_at_start"], found
            assert "SWITCH ON DISABLED after" in found["stopped_at_start"], found  # 0x605A = 2: the ramp, then off
            assert found["torque_actual_permille"] == 0, found
            assert any(r.levelno == logging.WARNING and r.getMessage().startswith(text) for r in caplog.records)
            assert nxt.commissioning_report()[i]["warnings"][0] == found["message"]
            assert nxt.drives_report()[i]["found_at_start"]["stopped_at_start"] == found["stopped_at_start"]
            # the drive went through its quick stop (not straight to the NMT reset's power-off)
            d = rig.sim.drives[i]
            after = [s for t, s in d.history if t >= t_dead]
            assert S.QUICK_STOP_ACTIVE in after, after
        assert rig.sim.states() == (S.SWITCH_ON_DISABLED,) * 3
        nxt.activate()  # then as after any start
        assert rig.sim.states() == (S.OPERATION_ENABLED,) * 3
    finally:
        if nxt is not None:
            nxt.shutdown()
        rig.close()


def test_a_clean_start_stops_nothing(profile, build):
    rig = build_rig(profile, build, lockstep=False, transport="bus")
    try:
        hw = rig.hardware
        hw.configure()
        assert not any(f.get("enabled") or f.get("message") for f in hw.found_at_start), hw.found_at_start
        assert all(S.QUICK_STOP_ACTIVE not in [s for _, s in d.history] for d in rig.sim.drives)
    finally:
        rig.close()
