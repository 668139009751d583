"""The HAL review's defects (/tmp/team/review-hal.md, 2026-12-16), each on the simulator
behaving as a real drive does: a test that would have caught it, then the master's fix.
Lockstep loopback: deterministic and fast."""

import struct

import pytest
from canopen.sdo import SdoAbortedError

from rpmctl import config as C
from rpmctl.rig import build_rig
from rpmctl_hal import cia402
from rpmctl_hal.errors import HalInitError, ProfileMismatch
from rpmctl_hal.sim.faults import FaultEvent, FaultScript
from rpmctl_hal.types import ZERO_COMMAND, HalEventKind, JointCommand, Lifecycle

S = cia402.State
BUILDS = ["table1", "table1-b"]
T = 1e-3


# both drive models, a rig per test, closed after it: the same fixtures as the real-drive tests
from test_real_drives import build, make_rig, rigs  # noqa: E402,F401


def with_sim_drives(build, **update):
    return build.model_copy(update={"drives": tuple(d.model_copy(update=update) for d in build.drives)})


class Clock:
    """The loop's cycle in lockstep: read(now) then write, one period apart."""

    def __init__(self, hw, k=0):
        self.hw, self.k = hw, k

    def cycle(self, torque=(0.0, 0.0, 0.0)):
        self.k += 1
        js = self.hw.read(self.k * T)
        self.hw.write(JointCommand(torque) if self.hw.state is Lifecycle.ACTIVE else ZERO_COMMAND)
        return js

    def until(self, done, limit=3000):
        for _ in range(limit):
            if done():
                return
            self.cycle()
        raise AssertionError("timed out")


def enabled(rig, clock):
    hw = rig.hardware
    hw.configure()
    clock.cycle()
    hw.begin_enable()
    clock.until(lambda: hw.state is Lifecycle.ACTIVE)


# ------------------------------------------------------------------ 1: disable never cuts power to a moving motor
def test_disable_from_motion_brakes_on_the_drives_ramp_before_power_off(profile, build, rigs):
    """Review 1: DISABLE VOLTAGE from OPERATION ENABLED is transition 9 (power stage off at once,
    the motor runs free); 0x605C = 1 acts only on DISABLE OPERATION.  The drives must pass
    SWITCHED ON after their ramp, and the joints must be at rest when the power goes off."""
    rig = make_rig(rigs, profile, build)
    hw, sim, clock = rig.hardware, rig.sim, None
    clock = Clock(hw)
    enabled(rig, clock)
    for _ in range(60):
        clock.cycle((1.5, -1.5, 1.0))
    w0 = sim.physics.joint_velocities()
    assert max(abs(w) for w in w0) > 0.3, w0  # moving
    hw.begin_disable()
    speed_at_off = [None, None, None]
    while hw.state is Lifecycle.DISABLING:
        clock.cycle()
        w = sim.physics.joint_velocities()
        for i, d in enumerate(sim.drives):
            if speed_at_off[i] is None and d.state not in (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE):
                speed_at_off[i] = abs(w[i])
    assert hw.state is Lifecycle.INACTIVE and sim.states() == (S.SWITCH_ON_DISABLED,) * 3
    for d, v in zip(sim.drives, speed_at_off):
        after = [s for _, s in d.history[-3:]]
        assert after == [S.SWITCHED_ON, S.READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED], d.history[-5:]
        t_on = next(t for t, s in reversed(d.history) if s is S.SWITCHED_ON)
        t_en = next(t for t, s in reversed(d.history) if s is S.OPERATION_ENABLED)
        assert t_on - t_en >= d.spec.quick_stop_time_s  # the drive's own ramp (0x605C = 1) ran
        assert v < 0.02, speed_at_off  # at rest when the power stage went off


def test_shutdown_while_moving_brakes_too(profile, rigs):
    rig = make_rig(rigs, profile, C.load_sim_build("table1"))
    hw, sim = rig.hardware, rig.sim
    clock = Clock(hw)
    enabled(rig, clock)
    for _ in range(60):
        clock.cycle((1.5, -1.5, 1.0))
    hw.shutdown()
    for d in sim.drives:
        assert S.SWITCHED_ON in [s for _, s in d.history[-4:]], d.history[-4:]
    assert max(abs(w) for w in sim.physics.joint_velocities()) < 0.02


# ------------------------------------------------------------------ 2: an EMCY is not a fault by itself
def test_a_warning_emcy_is_logged_and_does_not_stop_the_drives(profile, build, rigs):
    rig = make_rig(rigs, profile, build, events=[FaultEvent("emcy_warning", at_cycle=30, node=2, code=0x4210)])
    hw = rig.hardware
    clock = Clock(hw)
    enabled(rig, clock)
    events = []
    for _ in range(40):
        events += clock.cycle((0.5, 0.5, 0.5)).events
    assert hw.state is Lifecycle.ACTIVE and rig.sim.states() == (S.OPERATION_ENABLED,) * 3
    assert not [e for e in events if e.kind is HalEventKind.DRIVE_FAULT]
    warn = [e for e in events if e.kind is HalEventKind.DRIVE_WARNING]
    assert len(warn) == 1 and warn[0].node == 2 and warn[0].code == 0x4210 and warn[0].severity == "warning"
    assert "did not fault" in warn[0].message
    assert [d["emcy"] for d in hw.drives_report()] == [[], ["0x4210"], []]


def test_a_warning_emcy_does_not_fault_the_loop(profile, build, tmp_path):
    from rpmctl import jobs

    res = jobs.track(profile, build, C.load_trajectory("line"), output=tmp_path / "w.mcap",
                     faults=("emcy_warning@300:node=2,code=0x4210",))
    assert res.fault is None, res.fault
    assert any("0x4210" in d["emcy"] for d in res.summary["drives_after"])
    from rpmctl.logs import LogFile

    msgs = [e["message"] for e in LogFile(tmp_path / "w.mcap").messages("/events")]
    assert any("EMCY 0x4210" in m and "did not fault" in m for m in msgs), msgs  # seen, not silent


def test_a_drive_fault_is_named_by_its_emcy_code(profile, build, rigs):
    rig = make_rig(rigs, profile, build, events=[FaultEvent("drive_fault", at_cycle=30, node=3, code=0x2310)])
    hw = rig.hardware
    clock = Clock(hw)
    enabled(rig, clock)
    events = []
    while not events:
        events = [e for e in clock.cycle().events if e.kind is HalEventKind.DRIVE_FAULT]
    assert events[0].node == 3 and events[0].code == 0x2310 and events[0].message.startswith("continuous over-current")
    assert "FAULT" in events[0].message  # decided by the statusword


def test_an_emcy_during_commissioning_is_no_fault_of_the_first_cycle(profile, build, rigs):
    rig = make_rig(rigs, profile, build)
    d0 = rig.sim.drives[0]

    def boot_warning(index, subindex, od, data):
        if index == 0x6072:
            rig.sim._emcy(d0, 0x3120, 0x05)  # undervoltage warning while the master commissions

    d0.node.add_write_callback(boot_warning)
    hw = rig.hardware
    hw.configure()
    js = hw.read(T)
    assert js.events == ()
    assert hw.commissioning_report()[0]["emcy_during_commissioning"] == ["0x3120"]


def test_a_drive_that_leaves_operation_enabled_by_itself_is_a_fault(tmp_path, rigs):
    """0x6007 = 3: a drive that loses its master quick-stops (no FAULT, no fault EMCY): the master
    must see that the drive no longer follows its torque."""
    from test_real_drives import profile_with

    prof = profile_with(tmp_path, lambda d: [x.update(reactions={"abort_connection_option": 3,
                                                                 "communication_error": 1}) for x in d["drives"]])
    rig = make_rig(rigs, prof, C.load_sim_build("table1"))
    hw = rig.hardware
    clock = Clock(hw)
    enabled(rig, clock)
    hw.nodes[1].nmt.send_command(0x80)  # node 2 leaves OPERATIONAL
    hw.nodes[1].nmt.send_command(0x01)  # and is back, but quick-stopped
    events = []
    for _ in range(3):
        events += [e for e in clock.cycle().events if e.kind is HalEventKind.DRIVE_FAULT]
    assert events and events[0].node == 2 and "left OPERATION ENABLED" in events[0].message, events


# ------------------------------------------------------------------ 3: no SYNC outside the schedule
def test_the_fault_reaction_sends_no_extra_sync_and_the_next_cycle_stops_the_drives(profile, build, rigs):
    rig = make_rig(rigs, profile, build)
    hw, sim = rig.hardware, rig.sim
    clock = Clock(hw)
    enabled(rig, clock)
    for _ in range(5):
        clock.cycle((1.0, 1.0, 1.0))
    n = sim.cycle
    hw.mark_fault("test")
    assert sim.cycle == n  # no SYNC from the fault reaction: the period stays the loop's
    clock.cycle()
    assert sim.cycle == n + 1
    assert all(s is not S.OPERATION_ENABLED for s in sim.states())  # applied at the next scheduled SYNC


# ------------------------------------------------------------------ 4: what a position unit is
def test_a_drive_that_scales_positions_by_its_feed_constant_is_refused(profile, rigs):
    """Review 4: with 0x6091 = 50:1 and 0x6092 = 1:1 one 0x6064 unit is a shaft revolution."""
    rig = make_rig(rigs, profile, C.load_sim_build("table1"))
    d = rig.sim.drives[1]
    d.node.set_data(0x6092, 1, struct.pack("<I", 1))  # the installer's factor group: shaft revolutions
    d.node.set_data(0x6092, 2, struct.pack("<I", 1))
    rig.sim._sample_encoders()
    turns = struct.unpack("<i", d.node.get_data(0x6064, 0))[0]
    assert abs(turns) <= 1  # the drive itself reports shaft revolutions now
    with pytest.raises(ProfileMismatch, match=r"node 2: feed constant \(0x6092\).*1/0\.02 motor revolution.*131072"):
        rig.hardware.configure()


def test_position_units_are_reported_and_match_the_profile(profile, build, rigs):
    rig = make_rig(rigs, profile, build)
    rig.hardware.configure()
    for rep, d in zip(rig.hardware.commissioning_report(), rig.sim.drives):
        if 0x6092 in d.node.object_dictionary:
            assert rep["position_units"]["per_motor_rev"] == pytest.approx(131072)
            assert "0x6092 = 6553600:1" in rep["position_units"]["source"]
        else:
            assert rep["position_units"]["per_motor_rev"] is None


# ------------------------------------------------------------------ 5: a controlword shows one SYNC later
def test_the_tpdo_is_sampled_before_the_rpdo_of_the_same_sync_is_applied(profile, build, rigs):
    rig = make_rig(rigs, profile, build)
    hw = rig.hardware
    hw.configure()
    clock = Clock(hw)
    clock.cycle()
    hw.begin_enable()
    clock.cycle()  # SHUTDOWN sent after SYNC 2
    js = clock.cycle()  # SYNC 3 applies it, after sampling
    assert rig.sim.states() == (S.READY_TO_SWITCH_ON,) * 3
    assert [cia402.decode_status(w) for w in js.statusword] == [S.SWITCH_ON_DISABLED] * 3
    js = clock.cycle()
    assert [cia402.decode_status(w) for w in js.statusword] == [S.READY_TO_SWITCH_ON] * 3


# ------------------------------------------------------------------ 6: SYNC supervision in every state
def test_a_stall_while_disabled_faults_a_drive_that_watches_sync(profile, rigs):
    build = with_sim_drives(C.load_sim_build("table1"), sync_loss_periods=2)  # a realistic window
    rig = make_rig(rigs, profile, build)
    hw = rig.hardware
    hw.configure()
    clock = Clock(hw)
    for _ in range(5):
        clock.cycle()
    rig.sim.advance(1.5 * T)  # within the window: nothing
    assert rig.sim.states() == (S.SWITCH_ON_DISABLED,) * 3
    rig.sim.advance(2 * T)  # beyond it, disabled as they are
    assert rig.sim.states() == (S.FAULT,) * 3 and all(d.emcy_sent == [0x8700] for d in rig.sim.drives)
    assert all(d.nmt_state == "PRE-OPERATIONAL" for d in rig.sim.drives)  # 0x1029 = 0


def test_sync_supervision_off_in_drives_yaml_writes_0x1006_zero(tmp_path, rigs):
    from test_real_drives import profile_with

    prof = profile_with(tmp_path, lambda d: [x.update(sync_supervision=False) for x in d["drives"]])
    build = with_sim_drives(C.load_sim_build("table1"), sync_loss_periods=2)
    rig = make_rig(rigs, prof, build)
    hw = rig.hardware
    hw.configure()
    assert all(struct.unpack("<I", d.node.get_data(0x1006, 0))[0] == 0 for d in rig.sim.drives)
    clock = Clock(hw)
    for _ in range(5):
        clock.cycle()
    rig.sim.advance(0.1)  # within the heartbeat consumer time (250 ms): nothing watches SYNC
    assert rig.sim.states() == (S.SWITCH_ON_DISABLED,) * 3 and not any(d.emcy_sent for d in rig.sim.drives)


def test_an_orderly_shutdown_ends_sync_supervision_first(profile, rigs):
    build = with_sim_drives(C.load_sim_build("table1"), sync_loss_periods=2)
    rig = make_rig(rigs, profile, build)
    hw = rig.hardware
    clock = Clock(hw)
    enabled(rig, clock)
    for _ in range(5):
        clock.cycle((0.5, 0.5, 0.5))
    hw.shutdown()
    assert all(struct.unpack("<I", d.node.get_data(0x1006, 0))[0] == 0 for d in rig.sim.drives)
    rig.sim.advance(1.0)  # no SYNC any more, long after
    assert rig.sim.states() == (S.SWITCH_ON_DISABLED,) * 3 and not any(d.emcy_sent for d in rig.sim.drives)


# ------------------------------------------------------------------ 9: remap step 1 on the COB-ID as it is
def test_a_valid_pdo_cob_id_changes_only_bit_31_in_one_write(profile, rigs):
    rig = make_rig(rigs, profile, C.load_sim_build("table1-b"))  # TPDO1 boots as 0x00000181
    hw = rig.hardware
    hw.configure()
    rep = hw.commissioning_report()[0]
    tpdo1 = [w for w in rep["written"] if w["object"] == "0x1800" and w["sub"] == 1]
    assert [w["written"] for w in tpdo1] == ["0x80000181", "0xC0000181", "0x40000181"]
    sdo = hw.nodes[0].sdo
    for cob in (0xC0000181, 0x80000181, 0x00000181):  # bit 31 alone, bit 30 while invalid, valid (RTR allowed here)
        sdo.download(0x1800, 1, struct.pack("<I", cob))
    with pytest.raises(SdoAbortedError) as exc:  # bit 31 and bit 30 in one write: refused
        sdo.download(0x1800, 1, struct.pack("<I", 0xC0000181))
    assert exc.value.code == 0x06090030


# ------------------------------------------------------------------ 10: fault reset held, and a long fault reaction
def test_fault_reset_holds_bit_7_and_waits_out_a_long_fault_reaction(profile, rigs):
    """Review 10: a drive that samples its controlword in a slower task sees the reset edge only
    when bit 7 stays high (here 5 ms); and a long fault reaction (1 s on the ramp) outlasts
    state_timeout_s (0.5 s): RESETTING must wait for it."""
    build = with_sim_drives(C.load_sim_build("table1"), quick_stop_time_s=1.0,  # 1 s in FAULT REACTION ACTIVE
                            fault_reset_min_s=0.005)
    rig = make_rig(rigs, profile, build, events=[FaultEvent("drive_fault", at_cycle=20, node=1)])
    hw, sim = rig.hardware, rig.sim
    assert sim.drives[0].spec.fault_reset_min_s == 0.005
    clock = Clock(hw)
    enabled(rig, clock)
    while hw.state is Lifecycle.ACTIVE:
        js = clock.cycle()
        if any(e.kind is HalEventKind.DRIVE_FAULT for e in js.events):
            hw.mark_fault("drive fault")
    assert sim.drives[0].state is S.FAULT_REACTION_ACTIVE
    hw.begin_reset()  # at once: node 1 is still braking
    sent = []
    while hw.state is Lifecycle.RESETTING:
        clock.cycle()
        sent.append(hw._cw[0])
    assert hw.state is Lifecycle.INACTIVE, hw.fault_reason
    assert sim.states() == (S.SWITCH_ON_DISABLED,) * 3
    assert len(sent) * T > 0.9  # longer than state_timeout_s: the timeout covers the drive's ramp
    first_high = next(k for k, cw in enumerate(sent) if cw & 0x80)
    run = next((k for k in range(first_high, len(sent)) if not sent[k] & 0x80), len(sent)) - first_high
    assert run * T >= 0.005  # held high long enough for the drive to see it


# ------------------------------------------------------------------ 7, 8: a real drive's SDO answers
@pytest.mark.parametrize("index,sub", [(0x1016, 5), (0x6091, 3), (0x6041, 1), (0x1018, 9)])
def test_sub_indices_the_eds_does_not_list_abort(profile, rigs, index, sub):
    rig = make_rig(rigs, profile, C.load_sim_build("table1"))
    hw = rig.hardware
    hw.configure()
    sdo = hw.nodes[0].sdo
    with pytest.raises(SdoAbortedError) as exc:
        sdo.upload(index, sub)
    assert exc.value.code == 0x06090011
    with pytest.raises(SdoAbortedError) as exc:
        sdo.download(0x1016, 2, struct.pack("<I", 0))
    assert exc.value.code == 0x06090011


@pytest.mark.parametrize("index,sub,data,code", [
    (0x6072, 0, struct.pack("<H", 60000), 0x06090031),
    (0x1006, 0, struct.pack("<I", 1234), 0x06090030),
    (0x60C2, 1, bytes([0]), 0x06090032),
    (0x1016, 1, struct.pack("<I", 0x017F00FA), 0x06090030),
    (0x6076, 0, struct.pack("<I", 1), 0x06090032),
    (0x1800, 3, struct.pack("<H", 10), 0x06010000),  # inhibit time of a valid TPDO
])
def test_values_out_of_range_abort(profile, rigs, index, sub, data, code):
    rig = make_rig(rigs, profile, C.load_sim_build("table1"))
    hw = rig.hardware
    hw.configure()
    with pytest.raises(SdoAbortedError) as exc:
        hw.nodes[0].sdo.download(index, sub, data)
    assert exc.value.code == code


def test_a_profile_torque_limit_the_drive_cannot_take_fails_commissioning(tmp_path, rigs):
    from test_real_drives import profile_with

    prof = profile_with(tmp_path, lambda d: d["drives"][0].update(max_torque_permille=6000))
    rig = make_rig(rigs, prof, C.load_sim_build("table1"))
    with pytest.raises(HalInitError, match=r"node 1: max torque \(0x6072\).*0x06090031"):
        rig.hardware.configure()


# ------------------------------------------------------------------ 11: the report in hex, 0x60C2 in pair order
def test_report_shows_cob_ids_in_hex_and_writes_the_interpolation_index_first(profile, rigs):
    rig = make_rig(rigs, profile, C.load_sim_build("table1"))
    rig.hardware.configure()
    rep = rig.hardware.commissioning_report()[0]
    rpdo1 = [w["written"] for w in rep["written"] if w["object"] == "0x1400" and w["sub"] == 1]
    assert rpdo1 == ["0x80000201", "0x00000201"]
    c2 = [w["sub"] for w in rep["written"] if w["object"] == "0x60C2"]
    assert c2 == [2, 1]


def test_real_time_a_fault_reaction_without_a_next_cycle_escalates_by_sdo(tmp_path, rigs, no_gc_pauses):
    """Review 3, the other half: with no extra SYNC, a quick-stop RPDO waits for the loop's
    next SYNC; when none comes (the loop is dead), the master stops the drives by SDO.  The
    heartbeat consumer is set long (3 s) so that only the escalation can stop them here."""
    import time

    from test_real_drives import profile_with

    prof = profile_with(tmp_path, lambda d: d["bus"].update(master_heartbeat_ms=1000, heartbeat_timeout_factor=3.0))
    build = with_sim_drives(C.load_sim_build("table1"), sync_loss_periods=1000)
    rig = build_rig(prof, build, lockstep=False)
    rigs.append(rig)
    hw = rig.hardware
    hw.configure()
    hw.activate()
    hw.mark_fault("test: the loop died")
    # the escalation is due 50 ms after the quick stop: a generous deadline, left at the stop
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and any(s is S.OPERATION_ENABLED for s in rig.sim.states()):
        time.sleep(0.01)
    assert hw._escalated
    for d in rig.sim.drives:
        assert d.state is not S.OPERATION_ENABLED and 0x8130 not in d.emcy_sent, d.history[-3:]


def test_a_synchronous_window_is_switched_off(profile, rigs):
    """drive-b boots with 0x1007 = 400 us: late RPDOs would be dropped; the master writes 0."""
    rig = make_rig(rigs, profile, C.load_sim_build("table1-b"))
    assert rig.sim.drives[0].sync_window_us == 400
    rig.hardware.configure()
    assert all(d.sync_window_us == 0 for d in rig.sim.drives)
    rep = rig.hardware.commissioning_report()[0]
    assert [w["written"] for w in rep["written"] if w["object"] == "0x1007"] == [0]


def test_an_emcy_followed_by_silence_is_a_fault(profile, rigs):
    """A drive that sends an EMCY and then no TPDO (0x1029 = 0 put it in PRE-OPERATIONAL) has
    faulted, although no statusword could say so."""
    rig = make_rig(rigs, profile, C.load_sim_build("table1"))
    hw = rig.hardware
    clock = Clock(hw)
    enabled(rig, clock)
    d = rig.sim.drives[2]
    rig.sim._emcy(d, 0x8700, 0x11)
    rig.sim._nmt_self(d, 128)  # silent from now on, and the master has not heard its heartbeat yet
    hw._hb_state[2] = 0x05
    events = []
    for _ in range(2):
        events += [e for e in clock.cycle().events if e.kind in (HalEventKind.DRIVE_FAULT, HalEventKind.DRIVE_WARNING)]
    assert [(e.kind, e.node, e.code) for e in events] == [(HalEventKind.DRIVE_FAULT, 3, 0x8700)], events
    assert "no TPDO from the drive since" in events[0].message


def test_a_builds_feed_constant_reaches_the_simulated_drive(profile, rigs):
    build = C.load_sim_build("table1")
    build = build.model_copy(update={"drives": (build.drives[0].model_copy(update={"feed_constant": (360000, 1)}),)
                                     + tuple(build.drives[1:])})
    rig = make_rig(rigs, profile, build)
    assert rig.sim.drives[0].pos_factor == pytest.approx(360000 / 6553600)  # 0x6064 in 1/1000 degree of the shaft
    with pytest.raises(ProfileMismatch, match=r"node 1: feed constant \(0x6092\)"):
        rig.hardware.configure()
