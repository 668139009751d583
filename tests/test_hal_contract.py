"""One contract, every backend: the CANopen master against the simulated CiA 402 drives,
on the lockstep loopback and on python-can's ``virtual`` bus (threads, as on a real bus),
plus the real-time clock."""

import time

import numpy as np
import pytest

from rpmctl_hal import cia402
from rpmctl_hal.canopen import pdo
from rpmctl_hal.errors import HalInitError, LifecycleError
from rpmctl_hal.sim.faults import FaultEvent, FaultScript
from rpmctl_hal.types import HalEventKind, JointCommand, Lifecycle
from rpmctl import kinematics as K
from rpmctl.rig import build_rig
from rpmctl_hal.canopen.hardware import CanopenHardware

@pytest.fixture(params=["table1", "table1-b"])
def build(request):
    """Every contract test on both drive models (sim/drive-a.eds and sim/drive-b.eds)."""
    from rpmctl.config import load_sim_build

    return load_sim_build(request.param)


TRANSPORTS = {
    "loopback-lockstep": dict(lockstep=True, transport="loopback"),
    "virtual-lockstep": dict(lockstep=True, transport="bus"),
    "virtual-realtime": dict(lockstep=False, transport="bus"),
}


@pytest.fixture(params=list(TRANSPORTS))
def make(request, profile, build):
    if request.param != "loopback-lockstep":  # threads: the simulator's answers are timed (conftest)
        request.getfixturevalue("no_gc_pauses")
    rigs = []

    def _make(events=(), **kw):
        opts = dict(TRANSPORTS[request.param])
        opts.update(kw)
        rig = build_rig(profile, build, faults=FaultScript(events), **opts)
        rigs.append(rig)
        return rig

    _make.transport = request.param
    yield _make
    for r in rigs:
        r.close()


def wait_until(done, timeout=10.0, step=None):
    """Poll ``done()`` until true or ``timeout`` s have passed (early exit: a generous deadline
    costs nothing when it holds); ``step()`` between polls (e.g. a paced cycle), else a 1 ms
    sleep.  The caller asserts the property afterwards, with the values in its message."""
    t_end = time.monotonic() + timeout
    while not done() and time.monotonic() < t_end:
        if step is not None:
            step()
        else:
            time.sleep(0.001)


def cycles(hw, n, torque=None, period=1e-3, realtime=False):
    """``n`` cycles; ``realtime``: paced by sleeping, on the wall clock (the HAL's clock in real
    time: the master heartbeat is due by it, and a loaded machine's slow sleeps must not make
    k * period run behind the drives' heartbeat consumers)."""
    js = None
    t0 = time.monotonic()
    for k in range(n):
        js = hw.read(time.monotonic() - t0 if realtime else k * period)
        if torque is not None:
            hw.write(JointCommand(torque))
        if realtime:
            time.sleep(period)
    return js


def test_lifecycle(make):
    rig = make()
    hw = rig.hardware
    assert hw.state is Lifecycle.UNCONFIGURED
    with pytest.raises(LifecycleError):
        hw.read(0.0)
    with pytest.raises(LifecycleError):
        hw.write(JointCommand((0.0, 0.0, 0.0)))
    hw.configure()
    assert hw.state is Lifecycle.INACTIVE
    hw.read(0.0)
    hw.write(JointCommand((0.0, 0.0, 0.0)))  # zero torque: DISABLE VOLTAGE in the RPDO
    with pytest.raises(LifecycleError, match="only allowed in active"):
        hw.write(JointCommand((0.1, 0.0, 0.0)))
    hw.activate()
    assert hw.state is Lifecycle.ACTIVE
    assert rig.sim.states() == (cia402.State.OPERATION_ENABLED,) * 3
    cycles(hw, 5, (0.0, 0.0, 0.0))
    hw.deactivate()
    assert hw.state is Lifecycle.INACTIVE
    assert rig.sim.states() == (cia402.State.SWITCH_ON_DISABLED,) * 3
    hw.shutdown()
    hw.shutdown()  # twice is fine
    assert hw.state is Lifecycle.FINALIZED


def test_boot_reads_identity_modes_and_writes_the_shared_pdo_table(make, profile):
    rig = make()
    hw = rig.hardware
    hw.configure()
    info = hw.describe()
    assert [d["node_id"] for d in info] == [d.node_id for d in profile.drives]
    for d, drive in zip(info, rig.sim.drives):
        assert d["identity"]["vendor_id"] == "0x000005A1"
        assert "cst" in d["supported_modes"] and d["mode_display"] == 10
        assert drive.mode == 10
        # the mapping the master wrote by SDO is the table's, read back from the drive's dictionary
        n = drive.node.get_data(pdo.TPDO1_MAP, 0)[0]
        entries = [int.from_bytes(drive.node.get_data(pdo.TPDO1_MAP, k), "little") for k in range(1, n + 1)]
        assert tuple(entries) == pdo.PdoLayout(tuple(profile.bus.tpdo_fields)).mappings
        assert drive.rpdo_fields == pdo.RPDO_FIELDS
        # heartbeats both ways
        assert drive.consumer_node == profile.bus.master_node_id
        assert drive.consumer_time_s == pytest.approx(profile.bus.master_heartbeat_ms * profile.bus.heartbeat_timeout_factor / 1000)
        assert int.from_bytes(drive.node.get_data(0x1017, 0), "little") == profile.bus.drive_heartbeat_ms


def test_positions_are_the_true_joint_angles_less_the_bias(make, build):
    rig = make()
    hw = rig.hardware
    hw.configure()
    js = cycles(hw, 3)
    g = build.geometry.to_geometry()
    q_true = K.inverse(g, [build.initial_position_mm[0] * 1e-3, build.initial_position_mm[1] * 1e-3])
    u = rig.hardware.config.drives[0].units
    assert np.allclose(np.array(js.position), q_true, atol=1.0 / u.counts_per_rad)


def test_torque_reaches_the_drive_in_per_mille(make):
    rig = make()
    hw = rig.hardware
    hw.configure()
    hw.activate()
    cycles(hw, 3, (3.2, -1.6, 0.0))
    hw.read(3e-3)  # a synchronous RPDO takes effect at the next SYNC
    # threaded transports: the simulator's thread may still be on it
    wait_until(lambda: [d.target_permille for d in rig.sim.drives] == [100, -50, 0])
    assert [d.target_permille for d in rig.sim.drives] == [100, -50, 0]


def test_emcy_becomes_a_drive_fault_event_with_code_and_meaning(make):
    rig = make([FaultEvent("drive_fault", at_cycle=20, node=2, code=0x2310)])  # enabling takes a few SYNCs
    hw = rig.hardware
    hw.configure()
    hw.activate()
    events = []
    realtime = make.transport == "virtual-realtime"
    t0 = time.monotonic()
    for k in range(150):  # the drive's fault reaction (0x605E = 2: quick-stop ramp, 0.1 s), then FAULT
        # in real time on the wall clock: the master heartbeat is due by it (k * 1 ms with 2 ms
        # sleeps, slower under load, would leave the drives' 250 ms consumers unfed)
        js = hw.read(time.monotonic() - t0 if realtime else k * 1e-3)
        events += js.events
        if hw.state is Lifecycle.ACTIVE:
            hw.write(JointCommand((0.0, 0.0, 0.0)))
        if realtime:
            time.sleep(0.002)
    emcy = [e for e in events if e.kind is HalEventKind.DRIVE_FAULT and e.code == 0x2310]
    assert emcy and emcy[0].node == 2 and "over-current" in emcy[0].message
    assert rig.sim.drives[1].state is cia402.State.FAULT


def test_dropped_tpdos_are_seen_as_stale(make):
    if make.transport == "virtual-realtime":
        pytest.skip("stale counting needs the lockstep clock to be exact")
    rig = make([FaultEvent("drop_tpdo", at_cycle=5, node=3, count=2)])
    hw = rig.hardware
    hw.configure()
    fresh = [hw.read(k * 1e-3).fresh for k in range(1, 10)]
    assert [f[2] for f in fresh] == [True, True, True, True, False, False, True, True, True]
    assert all(f[0] and f[1] for f in fresh)


def test_drives_stop_by_themselves_when_the_master_falls_silent(make, profile):
    """The drives' heartbeat consumers (0x1016).  In lockstep every heartbeat runs on the
    simulated clock, so the time is counted in cycles; in real time on the wall clock."""
    rig = make()
    hw = rig.hardware
    hw.configure()
    hw.activate()
    cycles(hw, 3, (0.0, 0.0, 0.0))
    hw.stop_heartbeat()
    realtime = make.transport == "virtual-realtime"
    t_silent = rig.sim.sim_time  # the simulated clock: in real time it follows the wall clock
    t0 = time.monotonic()
    k = 3
    while time.monotonic() - t0 < 10.0 and rig.sim.states() != (cia402.State.FAULT,) * 3:
        k += 1
        hw.read(k * 1e-3)
        if realtime:
            time.sleep(0.001)
    limit = profile.bus.master_heartbeat_ms * profile.bus.heartbeat_timeout_factor / 1000
    assert rig.sim.states() == (cia402.State.FAULT,) * 3
    assert all(d.error_code == 0x8130 for d in rig.sim.drives)
    for d in rig.sim.drives:  # the drive's own reaction (0x6007 = 1: fault; 0x605E: ramp) began on time
        reacted = next(t for t, s in d.history if s is cia402.State.FAULT_REACTION_ACTIVE and t >= t_silent)
        elapsed = reacted - t_silent
        assert limit - profile.bus.master_heartbeat_ms / 1000 - 0.01 < elapsed < limit + 0.2, elapsed


def test_lost_drive_heartbeat_is_reported(make, profile):
    rig = make([FaultEvent("heartbeat_loss", at_cycle=2, node=1)])
    hw = rig.hardware
    hw.configure()
    realtime = make.transport == "virtual-realtime"
    t0 = time.monotonic()
    seen = None
    k = 0
    # the loss shows 250 ms after the last heartbeat: of simulated time in lockstep (250 cycles),
    # of wall time in real time; a generous wall deadline either way (early exit)
    while time.monotonic() - t0 < 10.0 and seen is None:
        k += 1
        js = hw.read(time.monotonic() - t0 if realtime else k * 1e-3)
        seen = next((e for e in js.events if e.kind is HalEventKind.HEARTBEAT_LOST), None)
        time.sleep(0.002)
    assert seen is not None and seen.node == 1, (seen, k, time.monotonic() - t0)


def test_quick_stop_then_fault_reset(make):
    rig = make()
    hw = rig.hardware
    hw.configure()
    hw.activate()
    cycles(hw, 3, (0.0, 0.0, 0.0))
    hw.mark_fault("test")
    assert hw.state is Lifecycle.FAULT
    stopping = (cia402.State.QUICK_STOP_ACTIVE, cia402.State.SWITCH_ON_DISABLED)
    cycles(hw, 2)  # in lockstep the quick stop is in the drives after two SYNCs
    if make.transport == "virtual-realtime":  # the simulator's thread may still be on it: cycle on, paced
        wait_until(lambda: all(s in stopping for s in rig.sim.states()), step=lambda: cycles(hw, 1, realtime=True))
    assert all(s in stopping for s in rig.sim.states()), rig.sim.states()
    with pytest.raises(LifecycleError):
        hw.write(JointCommand((1.0, 0.0, 0.0)))  # no torque outside ACTIVE
    # drive-side fault too, then the reset walks through the rising edge of bit 7
    rig.sim.fault(rig.sim.drives[0], 0x7305)
    cycles(hw, 200, realtime=make.transport == "virtual-realtime")
    hw.reset()
    assert hw.state is Lifecycle.INACTIVE
    assert rig.sim.states() == (cia402.State.SWITCH_ON_DISABLED,) * 3
    hw.activate()
    assert rig.sim.states() == (cia402.State.OPERATION_ENABLED,) * 3


def test_lockstep_is_deterministic(profile, build):
    def run():
        rig = build_rig(profile, build, lockstep=True)
        try:
            hw = rig.hardware
            hw.configure()
            hw.activate()
            out = []
            for k in range(300):
                js = hw.read(k * 1e-3)
                hw.write(JointCommand((2.0 * np.sin(k / 30), -1.0, 0.5)))
                out.append(js.counts)
            return out, rig.sim.truth
        finally:
            rig.close()

    a, b = run(), run()
    assert a == b


def test_missing_drive_names_node_and_step(profile, build, monkeypatch):
    rig = build_rig(profile, build, lockstep=True)
    try:
        cfg = rig.hardware.config
        spec = cfg.drives[2]
        bad = type(cfg)(**{**cfg.__dict__, "drives": (cfg.drives[0], cfg.drives[1], type(spec)(9, "ghost", spec.units)),
                           "boot_timeout_s": 0.3})
        hw = CanopenHardware(bad, bus=rig.hardware._bus)
        with pytest.raises(HalInitError) as exc:
            hw.configure()
        assert exc.value.node == 9 and exc.value.step == "NMT boot"
        assert "node 9: NMT boot" in str(exc.value)
    finally:
        rig.close()


def test_wrong_rated_torque_is_refused(profile, build):
    rig = build_rig(profile, build, lockstep=True)
    try:
        rig.sim.drives[1].node.set_data(0x6076, 0, (500).to_bytes(4, "little"))
        with pytest.raises(HalInitError, match=r"node 2: motor rated torque \(0x6076\): .*500 mN\*m"):
            rig.hardware.configure()
    finally:
        rig.close()


def test_unsupported_torque_mode_is_refused(profile, build, monkeypatch):
    import rpmctl_hal.sim.drives as simdrives

    monkeypatch.setattr(simdrives, "SUPPORTED_MODES_WORD", 1 << 7)
    rig = build_rig(profile, build, lockstep=True)
    try:
        with pytest.raises(HalInitError, match=r"node 1: supported modes \(0x6502\)"):
            rig.hardware.configure()
    finally:
        rig.close()
