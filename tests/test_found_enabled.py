"""Drives found OPERATION ENABLED at start: a previous master enabled them, took their
supervision away (no heartbeat consumer, no SYNC watch: as a foreign tool might) and died.
They keep their last torque.  The next master says so and stops them on their own
quick-stop ramp by SDO before the NMT reset (which would cut the power stage mid-motion):
every drive's stop goes out before any is waited for, a drive that holds in QUICK STOP
ACTIVE (0x605A = 5..8) counts as stopped, and a drive in NMT STOPPED (no SDO there, as on a
real drive) is first brought to PRE-OPERATIONAL.  Real time on python-can's threaded virtual
bus: the drives' ramps and the robot's motion run on the wall clock."""

import logging
import struct
import time

import pytest

from rpmctl.rig import build_rig
from rpmctl_hal import cia402
from rpmctl_hal.canopen.hardware import CanopenHardware
from rpmctl_hal.types import JointCommand, Lifecycle

S = cia402.State


def leave_enabled(rig, torque, before_death=lambda node: None):
    """The first master: enable, command ``torque``, remove the drives' supervision, die."""
    first = rig.hardware
    first.configure()
    first.activate()
    t0 = time.monotonic()
    for k in range(20):
        first.read(time.monotonic() - t0)
        first.write(JointCommand(torque))
        time.sleep(0.001)
    for node in first.nodes:
        node.sdo.download(0x1016, 1, struct.pack("<I", 0))
        node.sdo.download(0x1006, 0, struct.pack("<I", 0))
        before_death(node)
    first.network.disconnect()  # no goodbye: its frames stop
    first.network = None
    t_dead = rig.sim.sim_time
    time.sleep(0.3)  # longer than any heartbeat consumer it had: the drives keep going
    assert rig.sim.states() == (S.OPERATION_ENABLED,) * 3, rig.sim.states()
    return first.config, t_dead


def next_master(cfg, caplog):
    nxt = CanopenHardware(cfg)
    with caplog.at_level(logging.WARNING, logger="rpmctl_hal.canopen.hardware"):
        nxt.configure()
    assert nxt.state is Lifecycle.INACTIVE
    return nxt


def check_reported(nxt, caplog, stopped_text):
    for i, spec in enumerate(nxt.config.drives):
        found = nxt.found_at_start[i]
        assert found["enabled"] and found["state"] == "OPERATION ENABLED" and not found["faulted"], found
        text = f"node {spec.node_id} ({spec.name}) was found OPERATION ENABLED at start"
        assert found["message"].startswith(text), found["message"]
        assert stopped_text in found["stopped_at_start"], found
        assert any(r.levelno == logging.WARNING and r.getMessage().startswith(text) for r in caplog.records)
        assert nxt.commissioning_report()[i]["warnings"][0] == found["message"]
        assert nxt.drives_report()[i]["found_at_start"]["stopped_at_start"] == found["stopped_at_start"]


@pytest.fixture
def rig(profile, build, no_gc_pauses):  # (the first master's cycles and SDOs must not stop longer than the 50 ms SYNC window)
    # a 1 s quick-stop ramp: every stop must go out while the first drive still ramps, on a loaded machine too
    slow = build.model_copy(update={"drives": tuple(d.model_copy(update={"quick_stop_time_s": 1.0})
                                                    for d in build.drives)})
    r = build_rig(profile, slow, lockstep=False, transport="bus")
    yield r
    r.close()


def test_moving_drives_left_enabled_are_all_quick_stopped_together_before_the_reset(rig, caplog):
    cfg, t_dead = leave_enabled(rig, (0.4, -0.4, 0.0))
    moving = rig.sim.physics.joint_velocities()
    assert max(abs(w) for w in moving) > 1e-3, moving  # the robot is moving under the torque nobody controls
    nxt = next_master(cfg, caplog)
    try:
        check_reported(nxt, caplog, "SWITCH ON DISABLED after")  # 0x605A = 2: the ramp, then off
        # each drive went through its quick stop, and every stop began before any drive had finished its
        # ramp: no joint of the closed chain kept its torque while another stopped
        began, ended = [], []
        for d in rig.sim.drives:
            h = [(t, s) for t, s in d.history if t >= t_dead]
            qs = next(t for t, s in h if s is S.QUICK_STOP_ACTIVE)
            began.append(qs)
            ended.append(next(t for t, s in h if t > qs and s is not S.QUICK_STOP_ACTIVE))
        assert max(began) < min(ended), (began, ended)
        assert rig.sim.states() == (S.SWITCH_ON_DISABLED,) * 3
        nxt.activate()  # then as after any start
        assert rig.sim.states() == (S.OPERATION_ENABLED,) * 3
    finally:
        nxt.shutdown()


def test_a_drive_that_holds_in_quick_stop_active_counts_as_stopped(rig, caplog):
    """0x605A = 6: stop on the quick-stop ramp, then stay in QUICK STOP ACTIVE ("target reached")."""
    cfg, _ = leave_enabled(rig, (0.0, 0.0, 0.0),
                           lambda node: node.sdo.download(0x605A, 0, struct.pack("<h", 6)))
    nxt = next_master(cfg, caplog)
    try:
        check_reported(nxt, caplog, "held in QUICK STOP ACTIVE (0x605A = 5..8)")
    finally:
        nxt.shutdown()


def test_a_drive_left_enabled_in_nmt_stopped_is_brought_to_pre_operational_and_stopped(rig, caplog):
    """No SDO in NMT STOPPED (CiA 301; the simulator too): the first probe gets no answer; NMT enter
    PRE-OPERATIONAL (leaving STOPPED is not leaving OPERATIONAL: 0x6007 does not fire), then the stop."""
    def stop_it(node):
        node.sdo.download(0x6007, 0, struct.pack("<h", 0))  # the foreign master: "do nothing" on NMT changes
        node.nmt.send_command(0x02)  # NMT STOPPED

    cfg, _ = leave_enabled(rig, (0.0, 0.0, 0.0), stop_it)
    assert all(d.nmt_state == "STOPPED" for d in rig.sim.drives)
    nxt = next_master(cfg, caplog)
    try:
        check_reported(nxt, caplog, "SWITCH ON DISABLED after")
        assert all(f.get("nmt_pre_operational_sent") for f in nxt.found_at_start), nxt.found_at_start
    finally:
        nxt.shutdown()


def test_a_clean_start_stops_nothing(rig):
    hw = rig.hardware
    hw.configure()
    assert not any(f.get("enabled") or f.get("message") or f.get("nmt_pre_operational_sent")
                   for f in hw.found_at_start), hw.found_at_start
    assert all(S.QUICK_STOP_ACTIVE not in [s for _, s in d.history] for d in rig.sim.drives)
