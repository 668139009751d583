"""The simulator is a real drive, and the master configures it completely (issue 12), on
both simulated drive models; the HAL side of supervision (issue 13).  Lockstep loopback
unless the test says otherwise: deterministic and fast."""

import json
import struct
from pathlib import Path

import can
import pytest
import yaml
from canopen.sdo import SdoAbortedError

from rpmctl import config as C
from rpmctl.errors import ConfigError
from rpmctl.rig import build_rig
from rpmctl_hal import cia402
from rpmctl_hal.canopen import pdo
from rpmctl_hal.errors import HalInitError, HalOperationError
from rpmctl_hal.sim.faults import FaultEvent, FaultScript
from rpmctl_hal.sim.loopback import LoopbackHub
from rpmctl_hal.types import ZERO_COMMAND, HalEventKind, JointCommand, Lifecycle
from rpmctl_profiles import PROFILES_DIR

S = cia402.State
BUILDS = ["table1", "table1-b"]
ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(params=BUILDS)
def build(request):
    return C.load_sim_build(request.param)


@pytest.fixture
def rigs():
    made = []
    yield made
    for r in made:
        r.close()


def make_rig(rigs, profile, build, events=(), **kw):
    rig = build_rig(profile, build, lockstep=True, faults=FaultScript(events), **kw)
    rigs.append(rig)
    return rig


def profile_with(tmp_path, edit) -> C.RobotProfile:
    """The nominal profile with drives inline, edited, loaded from a folder of its own."""
    d = yaml.safe_load((PROFILES_DIR / "robot.yaml").read_text())
    d["drives"] = yaml.safe_load((PROFILES_DIR / "drives.yaml").read_text())["drives"]
    d["bus"]["eds"] = str(PROFILES_DIR / "drive.eds")
    edit(d)
    p = tmp_path / "robot.yaml"
    p.write_text(yaml.safe_dump(d))
    return C.load_profile(p)


def cycle(hw, k, torque=(0.0, 0.0, 0.0), period=1e-3):
    js = hw.read(k * period)
    hw.write(JointCommand(torque) if hw.state is Lifecycle.ACTIVE else ZERO_COMMAND)
    return js


def enabled_rig(rigs, profile, build, cycles=3):
    """A rig commissioned and enabled, ``cycles`` cycles run at zero torque (cycles 100, 101 ...)."""
    rig = make_rig(rigs, profile, build)
    rig.hardware.configure()
    rig.hardware.activate()
    for k in range(cycles):
        cycle(rig.hardware, 100 + k)
    return rig


# ------------------------------------------------------------------ boot and PDOs
def test_default_pdo_set_is_on_at_boot_and_one_tpdo_per_sync_after_commissioning(profile, build, rigs):
    """Before the master configures them, the drives boot with their default PDOs valid
    and send several TPDOs per SYNC; after commissioning exactly one per drive."""
    hub = LoopbackHub()
    from rpmctl.rig import build_simulator

    sim = build_simulator(profile, build, clock="lockstep", bus_kwargs_={}, bus=hub.bus(channel="sim"))
    sim.start()
    try:
        raw = hub.bus(channel="raw")
        seen = []
        raw.attach([type("L", (can.Listener,), {"on_message_received": lambda self, m: seen.append(m.arbitration_id)})()])
        raw.send(can.Message(arbitration_id=0, data=bytes([1, 0]), is_extended_id=False))  # NMT start all
        for _ in range(3):
            raw.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        default = sim.frames_after_sync
        assert min(default) >= 2, default  # the defaults carry more than the master uses
        raw.shutdown()
    finally:
        sim.stop()
    rig = make_rig(rigs, profile, build)
    hw = rig.hardware
    hw.configure()
    for k in range(5):
        cycle(hw, k)
        assert rig.sim.frames_after_sync == [1, 1, 1]
    rep = hw.commissioning_report()
    assert [r["tpdo_frames_per_sync"] for r in rep] == [1, 1, 1]
    disabled = {p["pdo"] for p in rep[0]["pdos_disabled"]}
    n_tpdo, n_rpdo = rig.sim.drives[0].n_tpdo, rig.sim.drives[0].n_rpdo
    assert disabled == {f"TPDO{k}" for k in range(2, n_tpdo + 1)} | {f"RPDO{k}" for k in range(2, n_rpdo + 1)}
    for d in rig.sim.drives:  # every other communication object of the drive is invalid
        for k in range(1, d.n_tpdo):
            assert struct.unpack("<I", d.node.get_data(0x1800 + k, 1))[0] & pdo.PDO_DISABLED
        for k in range(1, d.n_rpdo):
            assert struct.unpack("<I", d.node.get_data(0x1400 + k, 1))[0] & pdo.PDO_DISABLED


def test_an_interpolation_period_0x60c2_cannot_express_is_the_nearest_and_said_so(tmp_path, build, rigs):
    """At 300 Hz (3.333 ms) 0x60C2 holds 33 x 10^-4 s: it was labelled "= the loop period"."""
    def edit(d):
        d["control"]["rate_hz"] = 300
        for x in d["drives"]:
            x["sync_supervision"] = False  # (0x1006 = 3333 us is a separate matter: the drive's base cycle)
    rig = make_rig(rigs, profile_with(tmp_path, edit), build)
    rig.hardware.configure()
    seen = 0
    for rep in rig.hardware.commissioning_report():
        w = {(x["object"], x["sub"]): x for x in rep["written"]}
        if ("0x60C2", 1) not in w:
            continue
        seen += 1
        assert w[("0x60C2", 1)]["written"] == 33 and w[("0x60C2", 2)]["written"] == -4, w[("0x60C2", 1)]
        assert "the nearest 0x60C2 can express to the loop period 3.33333 ms (1 % off)" in w[("0x60C2", 1)]["why"]
        assert any("0x60C2 interpolation period 33 x 10^-4 s is 1 % off" in m for m in rep["warnings"]), rep["warnings"]
    assert seen or build.name.endswith("-b"), "no drive of this build has 0x60C2"  # (drive model B has none)


def test_a_value_the_drive_refuses_is_a_configuration_error_naming_the_profile_setting(tmp_path, capsys):
    """0x6072 = 32767 (the EDS allows up to 5000) and 0x1006 = 3333 us (300 Hz: not a step of the
    drive's base cycle) were 'hardware' errors, exit 1, naming no setting; now exit 2 with the
    field, before anything is enabled."""
    from rpmctl.cli import main

    def torque(d):
        for x in d["drives"]:
            x["max_torque_permille"] = 32767

    def rate(d):
        d["control"]["rate_hz"] = 300

    for edit, field, needle in ((torque, "drives[0].max_torque_permille", "its EDS allows [0, 5000]"),
                                (rate, "control.rate_hz", "steps of their own base cycle")):
        d = tmp_path / field.replace("[", "").replace("]", "")
        d.mkdir()
        prof = profile_with(d, edit)
        assert main(["track", "line", "--profile", str(prof.source), "--json", "--output", str(d / "x.mcap")]) == 2
        err = json.loads(capsys.readouterr().out)
        assert err["kind"] == "configuration" and err["field"] == field and needle in err["error"], err
        from rpmctl.logs import open_log

        with open_log(d / "x.mcap") as lf:
            assert not any("enabl" in m["message"] for m in lf.messages("/events"))


def test_master_probes_pdos_the_eds_does_not_list(profile, rigs):
    """drive-b has 8 TPDOs (TPDO5 valid at boot); the master's EDS lists 4: probing finds it."""
    rig = make_rig(rigs, profile, C.load_sim_build("table1-b"))
    rig.hardware.configure()
    rep = rig.hardware.commissioning_report()[0]
    tpdo5 = next(p for p in rep["pdos_disabled"] if p["pdo"] == "TPDO5")
    assert tpdo5["was_valid"] and tpdo5["object"] == "0x1804"


def test_every_write_is_read_back_and_reactions_are_configured(profile, build, rigs):
    rig = make_rig(rigs, profile, build)
    rig.hardware.configure()
    for rep, d in zip(rig.hardware.commissioning_report(), rig.sim.drives):
        assert rep["written"] and all(w["ok"] and w["written"] == w["read_back"] for w in rep["written"])
        objs = {w["object"] for w in rep["written"]}
        assert {"0x6007", "0x605A", "0x605E", "0x1029", "0x1016", "0x1017", "0x6072", "0x1400", "0x1600",
                "0x1800", "0x1A00"} <= objs
        assert d.option(0x6007) == 1  # a lost master faults the drive (drive-b's factory value was 0)
        assert d.option(0x605A) == 2 and d.option(0x605E) == 2
        od = d.node.object_dictionary
        for index in (0x1006, 0x60C2, 0x605B, 0x608F, 0x6091):
            assert (f"0x{index:04X}" in objs or f"0x{index:04X}" in {r["object"] for r in rep["read"]}) == (index in od) \
                or index in (0x608F, 0x6091)
            if index not in od:
                assert f"0x{index:04X}" in {m["object"] for m in rep["missing"]}
        if 0x1006 in od:
            assert struct.unpack("<I", d.node.get_data(0x1006, 0))[0] == 1000
        tcob = struct.unpack("<I", d.node.get_data(0x1800, 1))[0]
        assert tcob & (1 << 30) and not tcob & pdo.PDO_DISABLED


# ------------------------------------------------------------------ CiA 301 remap rules
def test_a_remap_out_of_order_is_refused_with_the_real_abort_codes(profile, rigs):
    rig = make_rig(rigs, profile, C.load_sim_build("table1"))
    hw = rig.hardware
    hw.configure()
    sdo = hw.nodes[0].sdo

    def abort(index, sub, data):
        with pytest.raises(SdoAbortedError) as exc:
            sdo.download(index, sub, data)
        return exc.value.code

    u32 = lambda v: struct.pack("<I", v)  # noqa: E731
    # TPDO1 is valid: no entry, no count
    assert abort(0x1A00, 1, u32(0x60410010)) == 0x06010000
    assert abort(0x1A00, 0, bytes([1])) == 0x06010000
    # the COB-ID of a valid PDO cannot change; bit 30 = 0 (RTR) is refused by this model
    assert abort(0x1800, 1, u32(0x40000190)) == 0x06090030
    sdo.download(0x1800, 1, u32(0xC0000181))  # step 1: invalid
    assert abort(0x1A00, 1, u32(0x60410010)) == 0x06010000  # entries only with count 0
    sdo.download(0x1A00, 0, bytes([0]))
    assert abort(0x1A00, 1, u32(0x60720010)) == 0x06040041  # 0x6072 is not mappable
    assert abort(0x1A00, 1, u32(0x60640010)) == 0x06040041  # wrong length for 0x6064
    for k, e in enumerate((0x60640020, 0x606C0020, 0x60770010), start=1):
        sdo.download(0x1A00, k, u32(e))
    assert abort(0x1A00, 0, bytes([4])) == 0x06040043  # more entries than written
    sdo.download(0x1A00, 3, u32(0x60410010))
    sdo.download(0x1A00, 4, u32(0x60410010))
    assert abort(0x1A00, 0, bytes([4])) == 0x06040042  # 96 bits > 64
    assert abort(0x1800, 1, u32(0x00000181)) == 0x06090030  # no RTR on this model
    assert abort(0x1800, 2, bytes([245])) == 0x06090030  # reserved transmission type
    # TPDO2's factory mapping has two entries: after sub0 = 0 and one entry written, a count of 2
    # would take the factory's second entry along; it counts only what was written (0x06040043)
    sdo.download(0x1801, 1, u32(0xC0000281))
    sdo.download(0x1A01, 0, bytes([0]))
    sdo.download(0x1A01, 1, u32(0x60770010))
    assert abort(0x1A01, 0, bytes([2])) == 0x06040043
    sdo.download(0x1A01, 0, bytes([1]))  # the one written: accepted


def test_drive_b_accepts_rtr(profile, rigs):
    rig = make_rig(rigs, profile, C.load_sim_build("table1-b"))
    hw = rig.hardware
    hw.configure()
    sdo = hw.nodes[0].sdo
    sdo.download(0x1800, 1, struct.pack("<I", 0xC0000181))  # invalid first (bit 31 alone)...
    sdo.download(0x1800, 1, struct.pack("<I", 0x80000181))  # ...then bit 30 = 0: RTR allowed here
    sdo.download(0x1800, 1, struct.pack("<I", 0x00000181))


# ------------------------------------------------------------------ units and identity
def test_wrong_gear_or_counts_in_drives_yaml_is_refused_before_enabling(tmp_path, rigs):
    build = C.load_sim_build("table1")  # drive-a has 0x608F and 0x6091
    prof = profile_with(tmp_path, lambda d: d["drives"][1].update(gear_ratio=51))
    rig = make_rig(rigs, prof, build)
    with pytest.raises(HalInitError, match=r"node 2: gear ratio \(0x6091\): joint joint2 .*51") as exc:
        rig.hardware.configure()
    assert exc.value.node == 2
    assert all(s is S.SWITCH_ON_DISABLED for s in rig.sim.states())  # nothing was enabled
    prof = profile_with(tmp_path, lambda d: d["drives"][2].update(counts_per_rev=65536))
    rig = make_rig(rigs, prof, build)
    with pytest.raises(HalInitError, match=r"node 3: position encoder resolution \(0x608F\).*131072.*65536"):
        rig.hardware.configure()


def test_drive_b_cannot_tell_the_gear_and_says_so(tmp_path, rigs):
    """No 0x608F / 0x6091 on drive-b: configure succeeds, the report says what could not be
    checked (the closure check before torque is the loop's)."""
    prof = profile_with(tmp_path, lambda d: d["drives"][1].update(gear_ratio=51))
    rig = make_rig(rigs, prof, C.load_sim_build("table1-b"))
    rig.hardware.configure()
    missing = {m["object"]: m for m in rig.hardware.commissioning_report()[1]["missing"]}
    assert "0x6091" in missing and "0x608F" in missing and "0x1006" in missing
    assert "gear_ratio" in missing["0x6091"]["consequence"]


def test_polarity_that_contradicts_the_profile_is_refused(profile, build, rigs):
    rig = make_rig(rigs, profile, build)
    rig.sim.drives[0].node.set_data(0x607E, 0, bytes([0x80]))  # an installer inverted position
    with pytest.raises(HalInitError, match=r"node 1: polarity \(0x607E\).*0x80"):
        rig.hardware.configure()


# ------------------------------------------------------------------ the cycle drives the state machine
def test_controlword_by_rpdo_acts_one_sync_later_and_the_stop_sequence_completes(profile, build, rigs):
    rig = make_rig(rigs, profile, build)
    hw = rig.hardware
    hw.configure()
    hw.read(0.0)
    hw.write(ZERO_COMMAND)
    hw.begin_enable()
    assert hw.state is Lifecycle.ENABLING
    js = hw.read(1e-3)
    hw.write(ZERO_COMMAND)  # SHUTDOWN in the RPDO...
    assert rig.sim.drives[0].state is S.SWITCH_ON_DISABLED  # ...not applied yet: it waits for the SYNC
    assert rig.sim.drives[0].rx_latched
    js2 = hw.read(2e-3)  # the SYNC applies it...
    assert rig.sim.states() == (S.READY_TO_SWITCH_ON,) * 3
    # ...after sampling this SYNC's TPDO: the result shows in the TPDO of the next SYNC
    assert [cia402.decode_status(w) for w in js2.statusword] == [S.SWITCH_ON_DISABLED] * 3
    hw.write(ZERO_COMMAND)
    js3 = hw.read(3e-3)
    assert [cia402.decode_status(w) for w in js3.statusword] == [S.READY_TO_SWITCH_ON] * 3
    k = 3
    while hw.state is Lifecycle.ENABLING:
        hw.write(ZERO_COMMAND)
        k += 1
        hw.read(k * 1e-3)
    assert hw.state is Lifecycle.ACTIVE and rig.sim.states() == (S.OPERATION_ENABLED,) * 3
    assert k <= 7  # two SYNCs per transition (applied at one, shown at the next): SHUTDOWN, SWITCH ON, ENABLE
    for _ in range(5):
        k += 1
        cycle(hw, k, (1.0, -1.0, 0.5))
    hw.begin_disable()
    while hw.state is Lifecycle.DISABLING:
        k += 1
        cycle(hw, k)
    assert hw.state is Lifecycle.INACTIVE and rig.sim.states() == (S.SWITCH_ON_DISABLED,) * 3
    assert js.sample_time == 1e-3  # lockstep: the loop's clock


def test_torque_outside_active_is_refused(profile, rigs):
    rig = make_rig(rigs, profile, C.load_sim_build("table1"))
    hw = rig.hardware
    hw.configure()
    hw.read(0.0)
    hw.begin_enable()
    with pytest.raises(Exception, match="only allowed in active"):
        hw.write(JointCommand((0.5, 0.0, 0.0)))


def test_enabling_times_out_into_fault_with_a_reason(profile, rigs):
    rig = make_rig(rigs, profile, C.load_sim_build("table1"))
    hw = rig.hardware
    hw.configure()
    rig.sim.drives[2].node.nmt.send_command(128)  # node 3 falls to PRE-OPERATIONAL behind the master's back
    rig.sim.drives[2].node.nmt._state = 127
    hw.begin_enable()
    k = 0
    while hw.state is Lifecycle.ENABLING and k < 2000:
        k += 1
        rig.sim.drives[2].node.nmt._state = 127  # and stays there (ignores NMT start)
        cycle(hw, k)
    assert hw.state is Lifecycle.FAULT
    assert "did not complete within 0.5 s" in hw.fault_reason and "node 3" in hw.fault_reason


# ------------------------------------------------------------------ the drives' own reactions
def test_a_stalled_master_stops_the_drives_by_their_own_reaction(profile, build, rigs):
    """No SYNC, no heartbeat (the loop stalled): within the consumer time the drives fault
    (0x6007 = 1, written by the master) and stop on their ramp; the torque is not held."""
    rig = make_rig(rigs, profile, build)
    hw = rig.hardware
    hw.configure()
    hw.activate()
    for k in range(10):
        cycle(hw, 100 + k, (1.5, -1.0, 0.5))
    assert [d.target_permille for d in rig.sim.drives] != [0, 0, 0]
    rig.sim.advance(0.5)
    assert rig.sim.states() == (S.FAULT,) * 3
    assert all(0x8130 in d.emcy_sent for d in rig.sim.drives)
    assert all(d.torque_permille == 0 for d in rig.sim.drives)
    if 0x1006 in rig.sim.drives[0].node.object_dictionary:  # drive-a watches SYNC too, and noticed first
        assert all(d.emcy_sent[0] == 0x8700 for d in rig.sim.drives)
    # the master hears the EMCYs and reports them
    hw.read(1.0)
    report = hw.drives_report()
    assert all("0x8130" in d["emcy"] for d in report) and all(d["state"] == "FAULT" for d in report)


def test_without_the_masters_configuration_drive_b_keeps_its_torque(profile, rigs):
    """What a real drive with 0x6007 = 0 does: the hazard the commissioning removes."""
    rig = make_rig(rigs, profile, C.load_sim_build("table1-b"))
    hw = rig.hardware
    hw.configure()
    hw.activate()
    for k in range(5):
        cycle(hw, 100 + k, (1.6, 0.0, 0.0))
    hw.nodes[0].sdo.download(0x6007, 0, struct.pack("<h", 0))  # back to the factory value
    rig.sim.advance(0.5)
    d = rig.sim.drives[0]
    assert d.state is S.OPERATION_ENABLED and d.nmt_state == "PRE-OPERATIONAL"  # 0x1029 = 0
    assert d.torque_permille == 50  # the last torque, held open-loop
    assert rig.sim.drives[1].state is S.FAULT  # configured by rpmctl: stopped


def test_sync_loss_is_watched_only_where_0x1006_exists(profile, build, rigs):
    build = build.model_copy(update={"drives": tuple(d.model_copy(update={"sync_loss_periods": 20}) for d in build.drives)})
    rig = enabled_rig(rigs, profile, build, cycles=5)
    rig.sim.advance(0.05)  # 50 periods without SYNC, well inside the heartbeat consumer time
    has_1006 = 0x1006 in rig.sim.drives[0].node.object_dictionary
    assert all((0x8700 in d.emcy_sent) == has_1006 for d in rig.sim.drives)
    assert all((d.state in (S.FAULT_REACTION_ACTIVE, S.FAULT)) == has_1006 for d in rig.sim.drives)


@pytest.mark.parametrize("option,final", [(2, S.SWITCH_ON_DISABLED), (6, S.QUICK_STOP_ACTIVE)])
def test_group_fault_reaction_follows_the_quick_stop_option(tmp_path, build, rigs, option, final):
    prof = profile_with(tmp_path, lambda d: [x.update(reactions={"quick_stop_option": option}) for x in d["drives"]])
    rig = make_rig(rigs, prof, build)
    hw = rig.hardware
    hw.configure()
    hw.activate()
    for k in range(5):
        cycle(hw, 100 + k, (1.0, 1.0, 1.0))
    hw.mark_fault("test: group fault reaction")
    assert hw.state is Lifecycle.FAULT and hw.fault_reason == "test: group fault reaction"
    for k in range(300):
        cycle(hw, 200 + k)
    assert rig.sim.states() == (final,) * 3
    hw.reset()  # from QUICK STOP ACTIVE too: DISABLE VOLTAGE
    assert hw.state is Lifecycle.INACTIVE and rig.sim.states() == (S.SWITCH_ON_DISABLED,) * 3


def test_fault_is_left_only_once_the_cause_is_gone(profile, build, rigs):
    rig = make_rig(rigs, profile, build)
    hw = rig.hardware
    hw.configure()
    hw.activate()
    for k in range(5):
        cycle(hw, 100 + k)
    rig.sim.advance(0.5)  # the master falls silent: 0x8130, FAULT, PRE-OPERATIONAL (0x1029 = 0)
    hw.mark_fault("master stalled")
    d = rig.sim.drives[0]
    assert d.state is S.FAULT and "heartbeat" in d.fault_causes
    d.hb_lost = True  # the heartbeat is back only when the drive hears it: reset now fails...
    rig.sim._controlword(d, 0x00)
    rig.sim._controlword(d, 0x80)
    assert d.state is S.FAULT
    hw.reset()  # ...the cycling reset sends the heartbeat, restarts NMT, and gives the edge
    assert hw.state is Lifecycle.INACTIVE and rig.sim.states() == (S.SWITCH_ON_DISABLED,) * 3
    hw.activate()
    assert rig.sim.states() == (S.OPERATION_ENABLED,) * 3


def test_nmt_leaving_operational_while_enabled_is_an_abort_connection(profile, build, rigs):
    rig = make_rig(rigs, profile, build)
    hw = rig.hardware
    hw.configure()
    hw.activate()
    hw.nodes[1].nmt.send_command(0x80)
    assert rig.sim.drives[1].state in (S.FAULT_REACTION_ACTIVE, S.FAULT)
    assert rig.sim.drives[1].error_code == 0x8100


def test_an_nmt_reset_while_enabled_is_no_way_around_the_drives_reaction(profile, build, rigs):
    """Reset communication leaves OPERATIONAL too (the drive kept its last torque, enabled, with
    its heartbeat consumer gone); reset node restarts the application with its power stage off."""
    rig = make_rig(rigs, profile, build)
    hw = rig.hardware
    hw.configure()
    hw.activate()
    k = 0
    while hw.state is not Lifecycle.ACTIVE and k < 50:
        k += 1
        cycle(hw, k)
    assert rig.sim.states() == (S.OPERATION_ENABLED,) * 3
    hw.nodes[1].nmt.send_command(0x82)  # reset communication (the master configured 0x6007 = fault)
    assert rig.sim.drives[1].state in (S.FAULT_REACTION_ACTIVE, S.FAULT)
    assert rig.sim.drives[1].error_code == 0x8100
    hw.nodes[2].nmt.send_command(0x81)  # reset node
    d = rig.sim.drives[2]
    assert d.state is S.SWITCH_ON_DISABLED and d.target_permille == 0 and d.nmt_state == "PRE-OPERATIONAL"
    assert rig.sim.drives[0].state is S.OPERATION_ENABLED  # (the others are not addressed)


# ------------------------------------------------------------------ host-side failures
def test_send_error_raises_and_the_drives_stop_by_themselves(profile, build, rigs):
    rig = make_rig(rigs, profile, build, events=[FaultEvent("send_error", at_cycle=20)])
    hw = rig.hardware
    hw.configure()
    hw.activate()
    k = 0
    with pytest.raises(HalOperationError, match="injected send_error"):
        for k in range(100, 200):
            cycle(hw, k, (1.0, 0.0, 0.0))
    hw.mark_fault("send failed")  # never raises, although nothing can be sent
    assert hw.state is Lifecycle.FAULT
    hw.shutdown()  # cannot confirm the drives are off: supervision stays on
    assert all(d.consumer_time_s > 0 for d in rig.sim.drives)
    rig.sim.advance(0.5)
    assert rig.sim.states() == (S.FAULT,) * 3 and all(0x8130 in d.emcy_sent for d in rig.sim.drives)


def test_shutdown_clears_supervision_only_after_the_drives_confirm(profile, build, rigs):
    rig = make_rig(rigs, profile, build)
    hw = rig.hardware
    hw.configure()
    hw.activate()
    for k in range(5):
        cycle(hw, 100 + k, (0.5, 0.5, 0.5))
    hw.shutdown()
    assert rig.sim.states() == (S.SWITCH_ON_DISABLED,) * 3
    assert all(d.consumer_time_s == 0 for d in rig.sim.drives)
    assert all(d.nmt_state == "PRE-OPERATIONAL" for d in rig.sim.drives)


def test_error_frames_by_severity(profile, rigs):
    rig = make_rig(rigs, profile, C.load_sim_build("table1"), events=[
        FaultEvent("bus_error", at_cycle=2, code=0x30), FaultEvent("bus_error", at_cycle=3, code=0x40)])
    hw = rig.hardware
    hw.configure()
    events = []
    for k in range(6):
        events += cycle(hw, k).events
    bus = [(e.message, e.severity) for e in events if e.kind is HalEventKind.BUS_ERROR]
    assert ("error passive", "warning") in bus and ("bus off", "fault") in bus
    hw._events.append(type(events[0])(HalEventKind.BUS_ERROR, None, 0x100, "controller restarted", "info"))
    from rpmctl_hal.canopen.hardware import _ErrorFrames

    out = []
    ef = _ErrorFrames(out.append, {})
    for cid, d1, want in ((0x020, 0, "info"), (0x100, 0, "info"), (0x004, 0x04, "info"), (0x004, 0x10, "warning"),
                          (0x040, 0, "fault")):
        ef.on_message_received(can.Message(arbitration_id=cid, is_error_frame=True, data=bytes([0, d1, 0, 0, 0, 0, 0, 0])))
        assert out[-1].severity == want


def test_bus_load_counts_the_commissioned_frames(profile, build, rigs):
    rig = make_rig(rigs, profile, build)
    rig.hardware.configure()
    rep = rig.hardware.commissioning_report()
    planned = pdo.planned_report([d.node_id for d in profile.drives], profile.bus.tpdo_fields)
    load = pdo.bus_load_from_report(rep, 1000, 1_000_000, heartbeat_hz=10)
    assert load == pytest.approx(pdo.bus_load_from_report(planned, 1000, 1_000_000, heartbeat_hz=10))
    assert load == pytest.approx(0.6876, abs=1e-4)
    assert pdo.frames_per_sync(rep)["tpdo"] == 3


# ------------------------------------------------------------------ files beside the profile
def test_profile_set_copied_to_a_folder_of_its_own_runs_from_anywhere(tmp_path, monkeypatch, rigs):
    folder = tmp_path / "etc-rpmctl"
    folder.mkdir()
    for f in ("robot.yaml", "drives.yaml", "drive.eds"):
        (folder / f).write_bytes((PROFILES_DIR / f).read_bytes())
    elsewhere = tmp_path / "var-lib"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    prof = C.load_profile(folder / "robot.yaml")
    assert prof.eds_file == str(folder / "drive.eds")
    rig = make_rig(rigs, prof, None)  # the built-in simulated build, as package data
    rig.hardware.configure()
    rig.hardware.activate()
    assert rig.sim.states() == (S.OPERATION_ENABLED,) * 3


def test_bad_or_missing_eds_is_a_config_error_naming_the_file(tmp_path):
    folder = tmp_path / "p"
    folder.mkdir()
    (folder / "drives.yaml").write_bytes((PROFILES_DIR / "drives.yaml").read_bytes())
    robot = yaml.safe_load((PROFILES_DIR / "robot.yaml").read_text())
    robot["bus"].update(simulate=False, interface="socketcan", channel="can0")
    (folder / "robot.yaml").write_text(yaml.safe_dump(robot))
    prof = C.load_profile(folder / "robot.yaml")  # rpmctl check needs no EDS...
    with pytest.raises(ConfigError, match=r"drive\.eds not found"):
        build_rig(prof)  # ...the drives do: it must be beside the profile
    (folder / "drive.eds").write_text("[FileInfo]\nthis is = not\n[1000\n")
    with pytest.raises(ConfigError, match=r"robot\.yaml: bus\.eds .*drive\.eds: not a valid EDS"):
        build_rig(C.load_profile(folder / "robot.yaml"))
    (folder / "drive.eds").write_text("[FileInfo]\nFileName=x\n")
    with pytest.raises(ConfigError, match="not a CiA 402 drive EDS"):
        build_rig(C.load_profile(folder / "robot.yaml"))
    robot["bus"]["eds"] = "nope.eds"
    (folder / "robot.yaml").write_text(yaml.safe_dump(robot))
    with pytest.raises(ConfigError, match=r"nope\.eds not found"):
        build_rig(C.load_profile(folder / "robot.yaml"))
    robot["bus"].update(simulate=True, interface="virtual", eds=None)  # the simulator needs it too
    (folder / "robot.yaml").write_text(yaml.safe_dump(robot))
    with pytest.raises(ConfigError, match=r"drive\.eds"):
        build_rig(C.load_profile(folder / "robot.yaml"))


def test_missing_drives_file_and_sim_build_files(tmp_path):
    robot = yaml.safe_load((PROFILES_DIR / "robot.yaml").read_text())
    (tmp_path / "robot.yaml").write_text(yaml.safe_dump(robot))
    with pytest.raises(ConfigError, match=r"drives file .*drives\.yaml not found"):
        C.load_profile(tmp_path / "robot.yaml")
    build = yaml.safe_load((PROFILES_DIR / "sim" / "table1.yaml").read_text())
    build["drives"][0]["eds"] = "mine.eds"
    (tmp_path / "b.yaml").write_text(yaml.safe_dump(build))
    with pytest.raises(ConfigError, match=r"b\.yaml: drives\[0\]\.eds: EDS .*mine\.eds not found"):
        C.load_sim_build(tmp_path / "b.yaml")
    (tmp_path / "mine.eds").write_bytes((PROFILES_DIR / "sim" / "drive-b.eds").read_bytes())
    b = C.load_sim_build(tmp_path / "b.yaml")  # resolved beside the build, whatever the working directory
    assert b.drives[0].eds_file == str(tmp_path / "mine.eds")
    with pytest.raises(ConfigError, match=r"--sim-build 'tabel1'.*\(did you mean 'table1'\?\); built-in: .*table1-b"):
        C.load_sim_build("tabel1")
    with pytest.raises(ConfigError, match=r"trajectory 'lien'.*\(did you mean 'line'\?\)"):
        C.load_trajectory("lien")


def test_a_profile_names_its_simulated_build(tmp_path, rigs):
    d = yaml.safe_load((PROFILES_DIR / "robot.yaml").read_text())
    d["drives"] = str(PROFILES_DIR / "drives.yaml")
    d["bus"]["sim_build"] = "table1-b"
    (tmp_path / "robot.yaml").write_text(yaml.safe_dump(d))
    prof = C.load_profile(tmp_path / "robot.yaml")
    assert prof.sim_build_file == str(PROFILES_DIR / "sim" / "table1-b.yaml")
    assert C.load_sim_build(profile=prof).name == "table1-b"


# ------------------------------------------------------------------ --fault specs
@pytest.mark.parametrize("spec,message", [
    ("drive_fault@abc", r"'abc' is neither a cycle number"),
    ("drive_fault@2000:node=7", r"node=7 is not a configured drive; the drives are nodes 1, 2, 3"),
    ("drive_fault@2000:node=200", r"node=200 out of range; a CANopen node id is 1\.\.127"),
    ("drive_fault@99999999999", r"cycle 99999999999 out of range"),
    ("drive_falt@10", r"unknown fault kind 'drive_falt' \(did you mean 'drive_fault'\?\)"),
    ("drive_fault@10:nod=2", r"key 'nod' does not apply to drive_fault \(did you mean 'node'\?\)"),
    ("drive_fault@10:code=xyz", r"code='xyz' is not an integer"),
    ("loop_stall@1.0s", r"loop_stall needs value="),
    ("loop_stall@1.0s:value=100", r"value=100 out of range for loop_stall; allowed 0.0001\.\.60 s"),
    ("send_error@1.5s:node=1", r"send_error takes no keys"),
    ("drive_fault@-3s", r"time '-3s' out of range"),
    ("drive_fault", r"missing the time"),
    ("drive_fault@10:node", r"'node' is not key=value"),
])
def test_fault_specs_are_validated_with_messages_that_explain(spec, message):
    with pytest.raises(ValueError, match=message) as exc:
        FaultEvent.parse(spec, nodes=(1, 2, 3))
    assert str(exc.value).startswith(f"--fault {spec!r}")


def test_fault_specs_that_are_fine():
    assert FaultEvent.parse("drive_fault@2000:node=2,code=0x2310") == FaultEvent("drive_fault", at_cycle=2000, node=2,
                                                                                 code=0x2310)
    assert FaultEvent.parse("loop_stall@1.0s:value=1.0").value == 1.0
    assert FaultEvent.parse("send_error@1.5s").at_time_s == 1.5


# ------------------------------------------------------------------ real time: who feeds the consumers
def test_only_the_cycle_feeds_the_drives_while_enabled_and_the_keepalive_only_between_runs(profile, rigs, no_gc_pauses):
    """Real time on python-can's virtual bus (threads, wall clock).  INACTIVE with the
    keep-alive: the drives stay healthy without any cycle.  ACTIVE and the loop stops
    cycling: nothing else sends the heartbeat, the drives fault on their own (0x8130)."""
    import time

    rig = build_rig(profile, C.load_sim_build("table1-b"), lockstep=False, transport="bus")
    rigs.append(rig)
    hw = rig.hardware
    hw.configure()
    hw.keepalive_between_runs(True)
    for k in range(5):
        before = time.monotonic()
        js = hw.read(before)
        after = time.monotonic()
        hw.write(ZERO_COMMAND)
        time.sleep(0.001)
    assert before <= js.sample_time <= after  # real time: time.monotonic() at the read
    time.sleep(0.8)  # > 0.25 s consumer time, no cycle: the keep-alive feeds the consumers
    assert rig.sim.states() == (S.SWITCH_ON_DISABLED,) * 3 and not any(d.hb_lost for d in rig.sim.drives)
    hw.activate()
    assert hw.state is Lifecycle.ACTIVE
    t_hang = rig.sim.sim_time  # the loop "hangs" with the drives enabled (the simulated clock follows the wall's)
    deadline = time.monotonic() + 10.0  # a generous wait (early exit): nothing feeds the consumers
    while time.monotonic() < deadline and not all(d.hb_lost and d.state in (S.FAULT, S.FAULT_REACTION_ACTIVE)
                                                  for d in rig.sim.drives):
        time.sleep(0.01)
    assert all(d.hb_lost for d in rig.sim.drives), "something kept the drives alive"
    assert all(s in (S.FAULT, S.FAULT_REACTION_ACTIVE) for s in rig.sim.states())
    assert all(0x8130 in d.emcy_sent for d in rig.sim.drives)
    # the drives' own reaction, on their clock, well within 2 s of the hang (consumer: 0.25 s)
    reacted = [next(t for t, s in d.history if s in (S.FAULT, S.FAULT_REACTION_ACTIVE) and t >= t_hang)
               for d in rig.sim.drives]
    assert max(reacted) - t_hang < 2.0, [round(t - t_hang, 3) for t in reacted]


def test_the_simulator_takes_its_units_from_the_build_not_from_drives_yaml(tmp_path, rigs):
    """A zero offset or direction in drives.yaml that the build does not have shows up as a
    wrong reading (for the closure check to catch), not as a simulator that agrees."""
    build = C.load_sim_build("table1")
    good = profile_with(tmp_path, lambda d: None)
    rig = make_rig(rigs, good, build)
    rig.hardware.configure()
    q_good = cycle(rig.hardware, 1).position
    (tmp_path / "b").mkdir()
    bad = profile_with(tmp_path / "b", lambda d: (d["drives"][0].update(zero_offset_counts=100_000),
                                                   d["drives"][2].update(direction=-1)))
    rig = make_rig(rigs, bad, build)
    rig.hardware.configure()
    q_bad = cycle(rig.hardware, 1).position
    u = rig.hardware.config.drives[0].units
    assert q_bad[0] == pytest.approx(q_good[0] - 100_000 / u.counts_per_rad, abs=1e-6)
    assert q_bad[1] == pytest.approx(q_good[1], abs=1e-9)
    assert q_bad[2] == pytest.approx(-q_good[2], abs=1e-6)


def test_group_fault_reaction_escalates_to_sdo_when_a_drive_ignores_the_rpdo(profile, build, rigs):
    rig = make_rig(rigs, profile, build)
    hw = rig.hardware
    hw.configure()
    hw.activate()
    for k in range(3):
        cycle(hw, 100 + k, (0.5, 0.5, 0.5))
    deaf = rig.sim.drives[0]
    deaf.rpdos = {}  # a drive that no longer takes its RPDO (but still sends its TPDO)
    hw.mark_fault("test: escalation")
    for k in range(700):  # > state_timeout_s: the quick stop goes by SDO
        cycle(hw, 200 + k)
    assert deaf.state in (S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED)
    assert rig.sim.drives[1].state is S.SWITCH_ON_DISABLED


def test_reset_fails_while_the_cause_lasts(profile, build, rigs):
    rig = make_rig(rigs, profile, build)
    hw = rig.hardware
    hw.configure()
    hw.activate()
    for k in range(3):
        cycle(hw, 100 + k)
    rig.sim.advance(0.5)
    hw.mark_fault("master stalled")
    hw.stop_heartbeat()  # the cause (no master heartbeat) is still there
    with pytest.raises(HalOperationError, match="resetting did not complete"):
        hw.reset()
    assert hw.state is Lifecycle.FAULT
    assert rig.sim.states() == (S.FAULT,) * 3


def test_a_build_with_inverted_polarity_needs_a_profile_that_says_so(tmp_path, rigs):
    data = yaml.safe_load((PROFILES_DIR / "sim" / "table1.yaml").read_text())
    data["drives"][1]["polarity"] = 0x80  # an installer inverted the position of drive 2
    for k in range(3):
        data["drives"][k]["eds"] = str(PROFILES_DIR / "sim" / "drive-a.eds")
    (tmp_path / "b.yaml").write_text(yaml.safe_dump(data))
    build = C.load_sim_build(tmp_path / "b.yaml")
    rig = make_rig(rigs, C.load_profile(PROFILES_DIR / "robot.yaml"), build)
    with pytest.raises(HalInitError, match=r"node 2: polarity \(0x607E\)"):
        rig.hardware.configure()
    (tmp_path / "p").mkdir()
    prof = profile_with(tmp_path / "p", lambda d: d["drives"][1].update(polarity=0x80))
    rig = make_rig(rigs, prof, build)
    hw = rig.hardware
    hw.configure()  # declared: accepted, and the HAL inverts the position (not the torque)
    js = cycle(hw, 1)
    good = make_rig(rigs, C.load_profile(PROFILES_DIR / "robot.yaml"), C.load_sim_build("table1"))
    good.hardware.configure()
    assert js.position == pytest.approx(cycle(good.hardware, 1).position, abs=1e-6)
    hw.activate()
    for k in range(5):
        cycle(hw, 10 + k, (0.0, 3.2, 0.0))
    hw.read(0.1)
    assert rig.sim.drives[1].target_permille == 100  # the torque keeps the mechanical sign


def test_rig_lets_time_pass_for_the_drives_own_reaction(profile, rigs):
    rig = make_rig(rigs, profile, C.load_sim_build("table1-b"), events=[FaultEvent("send_error", at_cycle=30)])
    hw = rig.hardware
    hw.configure()
    hw.activate()
    with pytest.raises(HalOperationError):
        for k in range(100, 200):
            cycle(hw, k)
    hw.mark_fault("send failed")
    rig.let_time_pass(0.5)
    report = hw.drives_report()  # the master cannot send: what it heard (EMCY) and the last TPDO
    assert all(d["emcy"] == ["0x8130"] for d in report)
    assert rig.sim.states() == (S.FAULT,) * 3


def test_object_dictionary_cache_gives_each_caller_its_own_copy_of_the_parse(tmp_path):
    """import_od_cached: the same dictionary as canopen's parse, object by object; a copy per
    call (a change to one is not seen by the next); per node id ($NODEID); and an EDS replaced
    on disk is parsed again even with the same size and modification time (cp -p, a tarball)."""
    import os
    import shutil

    import canopen

    from rpmctl_hal.canopen.commission import import_od_cached

    eds = tmp_path / "drive.eds"
    shutil.copy(Path(PROFILES_DIR) / "drive.eds", eds)

    def dump(od):
        out = [od.node_id, od.bitrate, vars(od.device_information)]
        for index in sorted(od.indices):
            obj = od[index]
            subs = [obj] if isinstance(obj, canopen.objectdictionary.ODVariable) else [obj[k] for k in sorted(obj.subindices)]
            for v in subs:
                out.append((v.index, v.subindex, v.name, v.data_type, v.access_type, v.default, v.value, v.min, v.max,
                            v.pdo_mappable, dict(v.value_descriptions), dict(v.bit_definitions)))
        return out

    fresh = canopen.import_od(str(eds), 2)
    first, second = import_od_cached(str(eds), 2), import_od_cached(str(eds), 2)
    assert dump(first) == dump(fresh) and dump(second) == dump(fresh)
    assert first is not second and first[0x1018] is not second[0x1018]
    first[0x1000].default = 12345
    assert import_od_cached(str(eds), 2)[0x1000].default == fresh[0x1000].default
    assert dump(import_od_cached(str(eds), 3)) == dump(canopen.import_od(str(eds), 3))
    # the same size and mtime, other content: parsed again
    st = eds.stat()
    text = eds.read_text()
    name = fresh.device_information.product_name
    changed = text.replace(name, name[::-1], 1)
    assert changed != text and len(changed) == len(text)
    eds.write_text(changed)
    os.utime(eds, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert eds.stat().st_size == st.st_size and eds.stat().st_mtime_ns == st.st_mtime_ns
    assert import_od_cached(str(eds), 2).device_information.product_name == name[::-1]


# ------------------------------------------------------------------ torque offset and EMCY identifier
def _build_with(tmp_path, eds: str, edit) -> C.SimBuildModel:
    data = yaml.safe_load((PROFILES_DIR / "sim" / "table1.yaml").read_text())
    for k in range(3):
        data["drives"][k]["eds"] = str(PROFILES_DIR / "sim" / eds)
    edit(data["drives"])
    (tmp_path / "build.yaml").write_text(yaml.safe_dump(data))
    return C.load_sim_build(tmp_path / "build.yaml")


def test_a_torque_offset_stored_in_the_drive_is_added_to_the_target_until_the_master_clears_it(profile, tmp_path, rigs):
    """CiA 402: in the torque modes the demand is 0x6071 + 0x60B2.  A drive that arrives with an
    offset stored (a vendor tool's gravity compensation) applies it; commissioning clears it,
    reads it back and says what it was."""
    build = _build_with(tmp_path, "drive-a.eds", lambda d: d[1].update(torque_offset_permille=200))
    rig = make_rig(rigs, profile, build)
    hw = rig.hardware
    hw.configure()
    rep = hw.commissioning[1]
    assert [w for w in rep["written"] if w["object"] == "0x60B2"] == [
        {"object": "0x60B2", "sub": 0, "name": "torque offset", "written": 0, "read_back": 0, "ok": True,
         "why": "rpmctl's 0x6071 is the whole torque demand (it was 200 per mille)"}], rep["written"]
    assert any("0x60B2 torque offset was 200 per mille (0.128 N*m at the motor)" in w for w in rep["warnings"]), rep
    assert not any("0x60B2" in w for w in hw.commissioning[0]["warnings"])
    assert not any(w["object"] == "0x60B2" for w in hw.commissioning[0]["written"])  # 0 already: read, not written
    hw.activate()
    for k in range(3):
        cycle(hw, 100 + k)
    assert [d.torque_permille for d in rig.sim.drives] == [0, 0, 0]
    # the simulated drive does add it: the same offset written again shows in the applied torque
    hw.nodes[1].sdo.download(0x60B2, 0, struct.pack("<h", 150))
    for k in range(3):
        cycle(hw, 103 + k, (0.0, 0.0, 0.0))
    assert [d.torque_permille for d in rig.sim.drives] == [0, 150, 0]
    for k in range(3):
        cycle(hw, 106 + k, (0.0, 1.6, 0.0))  # 1.6 N*m at the joint = 50 per mille through the 50:1 gear
    assert rig.sim.drives[1].torque_permille == 200


def test_a_torque_offset_the_drive_will_not_clear_by_sdo_is_refused_before_torque(profile, tmp_path, rigs):
    """A drive whose 0x60B2 SDO cannot write (a PDO-only input on some drives): at 0 it is only
    read; a stored offset it will not clear stops commissioning, naming it."""
    import dataclasses

    from rpmctl_hal.sim import edsgen

    eds = edsgen.write_eds(dataclasses.replace(edsgen.MODEL_A, torque_offset_rw=False), tmp_path / "drive-ro.eds")
    (tmp_path / "a").mkdir()
    rig = make_rig(rigs, profile, _build_with(tmp_path / "a", str(eds), lambda d: None))
    rig.hardware.configure()  # nothing stored: nothing to write
    assert not any(w["object"] == "0x60B2" for w in rig.hardware.commissioning[0]["written"])
    (tmp_path / "b").mkdir()
    rig = make_rig(rigs, profile, _build_with(tmp_path / "b", str(eds), lambda d: d[2].update(torque_offset_permille=-80)))
    with pytest.raises(HalInitError, match=r"node 3: torque offset \(0x60B2\): 0x60B2 torque offset is -80 per mille "
                                           r"\(-0.0512 N\*m at the motor\) and the drive refuses to clear it.*0x06010002"):
        rig.hardware.configure()


def test_drive_b_without_a_torque_offset_object_is_reported_as_such(profile, rigs):
    rig = make_rig(rigs, profile, C.load_sim_build("table1-b"))
    rig.hardware.configure()
    miss = [m for m in rig.hardware.commissioning[0]["missing"] if m["object"] == "0x60B2"]
    assert miss and miss[0]["severity"] == "info", rig.hardware.commissioning[0]["missing"]


def _fault_events(hw, k0):
    got = []
    for k in range(20):
        got += [e for e in cycle(hw, k0 + k).events if e.kind is HalEventKind.DRIVE_FAULT]
    return got


def test_an_emcy_on_another_identifier_or_invalid_is_set_to_the_default_and_fault_codes_arrive(profile, tmp_path, rigs):
    """0x1014 as an installer left it: node 1 with its EMCY invalid (bit 31), node 2 on 0x0F2.
    Commissioning makes both 0x80 + node id and valid (the identifier changes only while
    invalid: CiA 301), and a drive fault's EMCY code reaches the master's fault event."""
    build = _build_with(tmp_path, "drive-a.eds",
                        lambda d: (d[0].update(emcy_cob_id=0x80000081), d[1].update(emcy_cob_id=0x0F2)))
    rig = make_rig(rigs, profile, build)
    # the simulated drive refuses a new identifier while its EMCY is valid
    rig.hardware.configure()
    with pytest.raises(SdoAbortedError) as e:
        rig.hardware.nodes[1].sdo.download(0x1014, 0, struct.pack("<I", 0x0F2))
    assert e.value.code == 0x06090030
    writes = [(w["written"], w["read_back"]) for w in rig.hardware.commissioning[1]["written"] if w["object"] == "0x1014"]
    assert writes == [("0x800000F2", "0x800000F2"), ("0x00000082", "0x00000082")], writes
    writes = [w["written"] for w in rig.hardware.commissioning[0]["written"] if w["object"] == "0x1014"]
    assert writes == ["0x00000081"]
    assert [(d.node.emcy.cob_id, d.emcy_on) for d in rig.sim.drives] == [(0x81, True), (0x82, True), (0x83, True)]
    hw = rig.hardware
    hw.activate()
    for k in range(3):
        cycle(hw, 100 + k)
    rig.sim.fault(rig.sim.drives[1], 0x2310)
    ev = _fault_events(hw, 103)
    assert [(e.node, e.code) for e in ev][:1] == [(2, 0x2310)], ev


def test_a_read_only_emcy_identifier_of_its_own_is_listened_to_and_an_invalid_one_is_said(profile, tmp_path, rigs):
    """Drive B's 0x1014 is read-only: node 2's EMCY on 0x0F2 is subscribed to (the fault names its
    code); node 3's, invalid, leaves its faults without a code, and the report says so before any
    torque."""
    build = _build_with(tmp_path, "drive-b.eds",
                        lambda d: (d[1].update(emcy_cob_id=0x0F2), d[2].update(emcy_cob_id=0x80000083)))
    rig = make_rig(rigs, profile, build)
    hw = rig.hardware
    hw.configure()
    assert hw.commissioning[1]["emcy_cob_id"] == "0x0F2" and hw.commissioning[2]["emcy_cob_id"] is None
    assert any("EMCY on 0x0F2, not 0x082 (the drive refused 0x800000F2: " in w and "SDO abort 0x06010002" in w
               and w.endswith("listened to there")
               for w in hw.commissioning[1]["warnings"]), hw.commissioning[1]["warnings"]
    assert any("its EMCY is invalid (0x1014 = 0x80000083)" in w and "without its error code" in w
               for w in hw.commissioning[2]["warnings"]), hw.commissioning[2]["warnings"]
    hw.activate()
    for k in range(3):
        cycle(hw, 100 + k)
    rig.sim.fault(rig.sim.drives[1], 0x2310)
    rig.sim.fault(rig.sim.drives[2], 0x2310)
    ev = _fault_events(hw, 103)
    by_node = {e.node: e for e in ev}
    assert by_node[2].code == 0x2310, ev
    assert by_node[3].code == 0 and "no EMCY received" in by_node[3].message, ev


def test_an_emcy_identifier_that_rpmctl_uses_is_refused_before_torque(profile, tmp_path, rigs):
    build = _build_with(tmp_path, "drive-b.eds", lambda d: d[0].update(emcy_cob_id=0x183))
    rig = make_rig(rigs, profile, build)
    with pytest.raises(HalInitError, match=r"node 1: COB-ID EMCY \(0x1014\).*EMCY is on 0x183.*TPDO1 of node 3"):
        rig.hardware.configure()
    # another drive's default EMCY identifier, even where that drive itself sends elsewhere: the
    # master hears 0x80 + n as node n's whatever, so node 3's faults would be filed under node 2
    (tmp_path / "b").mkdir()
    build = _build_with(tmp_path / "b", "drive-b.eds",
                        lambda d: (d[1].update(emcy_cob_id=0x0F2), d[2].update(emcy_cob_id=0x082)))
    rig = make_rig(rigs, profile, build)
    with pytest.raises(HalInitError, match=r"node 3: COB-ID EMCY \(0x1014\).*EMCY is on 0x082.*EMCY of node 2"):
        rig.hardware.configure()


def test_a_rated_torque_off_by_less_than_one_percent_is_still_a_wrong_torque_unit(profile, tmp_path, rigs):
    """0x6076 holds whole mN*m: anything beyond that rounding scales every torque (645 against
    640 is 0.8 % on every command); the profile must say what the drive has."""
    build = _build_with(tmp_path, "drive-a.eds", lambda d: d[2].update(motor_rated_torque_mnm=645))
    rig = make_rig(rigs, profile, build)
    with pytest.raises(HalInitError, match=r"node 3: motor rated torque \(0x6076\): .*645 mN\*m but the profile says 640"):
        rig.hardware.configure()


def test_an_rpdo_of_the_wrong_length_is_an_emcy_once_and_only_a_short_one_is_dropped(profile, build, rigs):
    """CiA 301: an RPDO shorter than its mapping is not processed (EMCY 0x8210); a longer one
    has its mapped bytes taken (EMCY 0x8220).  As CANopenNode's error status bit: one EMCY when
    the error begins, not one per frame, and the error-reset EMCY at the next frame of the right
    length.  The frames go over the bus; the EMCYs are counted as the master receives them."""
    rig = enabled_rig(rigs, profile, build)
    hw = rig.hardware
    d = rig.sim.drives[0]
    cob = pdo.RPDO1_BASE + d.spec.node_id
    heard = []
    hw.network.subscribe(pdo.EMCY_BASE + d.spec.node_id, lambda can_id, data, ts: heard.append(
        struct.unpack_from("<H", bytes(data))[0]))
    for _ in range(3):
        hw.network.send_message(cob, struct.pack("<Hh", 0x000F, 77) + b"\x00\x00")
    hw.read(0.104)  # the SYNC that applies it (before the master's own RPDO of this cycle)
    assert d.target_permille == 77 and heard == [0x8220], heard
    for _ in range(3):
        hw.network.send_message(cob, struct.pack("<Hh", 0x000F, 55)[:3])
    hw.read(0.105)
    assert d.target_permille == 77 and heard == [0x8220], heard  # dropped; the error goes on: no new EMCY
    hw.network.send_message(cob, struct.pack("<Hh", 0x000F, 33))
    hw.network.send_message(cob, struct.pack("<Hh", 0x000F, 33)[:3])
    hw.read(0.106)
    assert d.target_permille == 33 and heard == [0x8220, 0x0000, 0x8210], heard
    assert 0x8220 in hw.emcy_log[0] and 0x8210 in hw.emcy_log[0]


def test_a_drive_that_consumes_sync_elsewhere_is_set_to_the_masters_sync(profile, build, tmp_path, rigs, monkeypatch):
    """0x1005 as an installer stored it (0x0A0): the drive follows only that SYNC, so its
    synchronous TPDOs never come on the master's 0x080.  Commissioning reads 0x1005 and
    writes 0x080; without that write no TPDO of the drive arrives."""
    eds = "drive-a.eds" if build.name == "table1" else "drive-b.eds"
    b = _build_with(tmp_path, eds, lambda d: d[1].update(sync_cob_id=0x0A0))
    rig = make_rig(rigs, profile, b)
    hw = rig.hardware
    hw.configure()
    w = [x for x in hw.commissioning[1]["written"] if x["object"] == "0x1005"]
    assert [(x["written"], x["read_back"]) for x in w] == [("0x00000080", "0x00000080")], hw.commissioning[1]["written"]
    assert not any(x["object"] == "0x1005" for x in hw.commissioning[0]["written"])
    hw.activate()
    for k in range(5):
        js = cycle(hw, 100 + k)
    assert all(js.fresh), js.fresh
    # the same drive left on 0x0A0 (the master's write skipped): it sends nothing on the master's SYNC
    from rpmctl_hal.canopen import commission

    real = commission._Commissioner.sync_timing

    def no_1005(self):
        orig = self.exists
        self.exists = lambda index, sub=0: False if index == 0x1005 else orig(index, sub)
        try:
            real(self)
        finally:
            self.exists = orig

    monkeypatch.setattr(commission._Commissioner, "sync_timing", no_1005)
    (tmp_path / "b").mkdir()
    rig = make_rig(rigs, profile, _build_with(tmp_path / "b", eds, lambda d: d[1].update(sync_cob_id=0x0A0)))
    rig.hardware.configure()
    for k in range(5):
        js = cycle(rig.hardware, 100 + k)
    assert js.fresh == (True, False, True), js.fresh
    assert rig.sim.frames_after_sync == [1, 0, 1]


def test_a_refusal_is_a_lasting_no_and_a_state_or_a_timeout_is_not():
    """What commissioning takes as the drive refusing a write (its own EMCY identifier, a torque
    offset it keeps: exit 2, no restart) against what a retry may get through (exit 1)."""
    from canopen.sdo import SdoCommunicationError

    from rpmctl_hal.canopen import commission as K

    def failed(cause):
        try:
            try:
                raise cause
            except Exception as c:
                raise HalInitError("SDO failed", 1, "x") from c
        except HalInitError as err:
            return err

    for code in (0x06010002, 0x06010000, 0x06040043, 0x06090030, 0x06090031, 0x06090032, 0x08000000, 0x08000020):
        assert K._refusal(failed(SdoAbortedError(code))), hex(code)
    for code in (0x08000021, 0x08000022, 0x05040000):
        assert not K._refusal(failed(SdoAbortedError(code))), hex(code)
    assert not K._refusal(failed(SdoCommunicationError("no answer")))
    assert not K._refusal(failed(can.CanOperationError("bus off")))
    assert K._refusal(K.ReadBackMismatch("wrote 1, read back 2", 1, "x"))


def test_an_object_that_exists_but_will_not_be_read_is_a_warning_not_a_failed_commissioning(profile, rigs, monkeypatch):
    """exists() is True for any abort but "absent": a drive whose 0x60B2 or 0x1014 answers a read
    with an abort (write-only, say) still commissions, saying what was not checked."""
    from rpmctl_hal.canopen import commission as K

    real_up = K._Commissioner.up

    def up(self, index, sub, fmt, name):
        if index in (0x60B2, 0x1014):
            try:
                raise SdoAbortedError(0x06010001)  # attempt to read a write-only object
            except SdoAbortedError as e:
                raise HalInitError(f"SDO abort 0x{e.code:08X} ({e})", self.node.id, name) from e
        return real_up(self, index, sub, fmt, name)

    monkeypatch.setattr(K._Commissioner, "up", up)  # (exists() probes by upload itself: both objects exist)
    rig = make_rig(rigs, profile, C.load_sim_build("table1"))
    rig.hardware.configure()
    w = rig.hardware.commissioning[0]["warnings"]
    assert any("torque offset (0x60B2) exists but cannot be read" in x and "not checked" in x for x in w), w
    assert any("COB-ID EMCY (0x1014) exists but cannot be read" in x for x in w), w
