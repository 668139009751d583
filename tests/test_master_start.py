"""Drives found faulted at start (issue 17): a master that died left the drives in FAULT; the
next master reads each drive's state, error code and error history by SDO before any NMT or
fault reset, and says so (log WARNING, commissioning report, drives report).  Lockstep
simulator: the old master's death is a stop of its SYNC and heartbeat while the drives are
enabled, then simulated time passes (the drives' SYNC watch and heartbeat consumer fire)."""

import logging

import pytest

from rpmctl.rig import build_rig
from rpmctl_hal import cia402
from rpmctl_hal.canopen.hardware import CanopenHardware
from rpmctl_hal.types import Lifecycle

from test_real_drives import cycle, profile_with, rigs  # noqa: F401  (the real-drive tests' helpers and fixture)

S = cia402.State


def die_while_enabled(rig):
    """The first master enables the drives and then dies: no goodbye, no SYNC, no heartbeat."""
    hw = rig.hardware
    hw.configure()
    hw.activate()
    for k in range(3):
        cycle(hw, 1000 + k)
    hw.network.disconnect()  # the process is gone: its frames stop, nothing is cleared
    hw.network = None
    rig.sim.advance(0.5)  # > the drives' heartbeat consumer time
    assert rig.sim.states() == (S.FAULT,) * 3


def next_master(rig) -> CanopenHardware:
    hub = rig.sim.network.bus._hub
    return CanopenHardware(rig.hardware.config, bus=hub.bus(channel="next-master"))


@pytest.mark.parametrize("sync_supervision, code, meaning", [
    (False, 0x8130, "life guard or heartbeat error"),  # only the heartbeat consumer watches
    (True, 0x8700, "SYNC lost"),  # 0x1006 set: the SYNC watch fires first (2 periods)
])
def test_drives_left_faulted_by_a_dead_master_are_reported_before_the_reset(tmp_path, rigs, caplog, build,
                                                                             sync_supervision, code, meaning):
    prof = profile_with(tmp_path, lambda d: [x.update(sync_supervision=sync_supervision) for x in d["drives"]])
    rig = build_rig(prof, build, lockstep=True)
    rigs.append(rig)
    die_while_enabled(rig)
    hw = next_master(rig)
    try:
        with caplog.at_level(logging.WARNING, logger="rpmctl_hal.canopen.hardware"):
            hw.configure()
        for i, spec in enumerate(hw.config.drives):
            found = hw.found_at_start[i]
            assert found["faulted"] and found["state"] == "FAULT", found
            assert found["error_code"] == f"0x{code:04X}"
            assert meaning in found["meaning"]
            if found["error_history_newest"] is not None:  # a drive that keeps 0x1003: its newest entry
                assert int(found["error_history_newest"], 16) & 0xFFFF == code
            text = (f"node {spec.node_id} ({spec.name}) was found in FAULT at start, before any reset: "
                    f"error 0x{code:04X} ({found['meaning']})")
            assert found["message"].startswith(text)
            assert any(r.levelno == logging.WARNING and r.getMessage().startswith(text) for r in caplog.records)
            rep = hw.commissioning_report()[i]
            assert rep["found_at_start"]["error_code"] == f"0x{code:04X}" and rep["warnings"][0] == found["message"]
            assert hw.drives_report()[i]["found_at_start"]["error_code"] == f"0x{code:04X}"
        # then as today: the NMT reset cleared the faults, and the drives enable
        assert rig.sim.states() == (S.SWITCH_ON_DISABLED,) * 3
        hw.activate()
        assert hw.state is Lifecycle.ACTIVE and rig.sim.states() == (S.OPERATION_ENABLED,) * 3
    finally:
        hw.shutdown()


def test_a_clean_start_reports_the_states_found_and_no_warning(profile, build, rigs, caplog):
    rig = build_rig(profile, build, lockstep=True)
    rigs.append(rig)
    hw = rig.hardware
    with caplog.at_level(logging.WARNING, logger="rpmctl_hal.canopen.hardware"):
        hw.configure()
    assert not [r for r in caplog.records if "found in" in r.getMessage()]
    for i, found in enumerate(hw.found_at_start):
        assert not found["faulted"] and found["state"] == "SWITCH ON DISABLED", found
        assert "found_at_start" in hw.commissioning_report()[i]
        assert not any("found in" in w for w in hw.commissioning_report()[i]["warnings"])
