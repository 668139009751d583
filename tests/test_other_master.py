"""One master per bus (CiA 301: one SYNC producer, one NMT master).  Before it sends
anything, the master listens for another one (``bus.other_master_listen_ms``) and refuses to
start if it hears one, leaving the drives alone: on python-can's threaded ``virtual`` bus
shared with a foreign master, and end to end through ``rpmctl sim --listen`` and socketcand,
the path a second host or a second rpmctl on the robot's bus takes."""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import os
import queue
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import canopen
import pytest
import yaml

from benchmarks.procs import end
from rpmctl.rig import build_simulator, bus_kwargs, canopen_config
from rpmctl_hal.canopen.hardware import CanopenHardware
from rpmctl_hal.errors import HalInitError
from rpmctl_hal.types import Lifecycle

ROOT = Path(__file__).resolve().parent.parent
RPMCTL = [sys.executable, "-m", "rpmctl.cli"]
_n = itertools.count()


class _Observer(can.Listener):
    """Every frame on the channel, as a bus analyser sees it."""

    def __init__(self):
        self.ids: list[int] = []

    def on_message_received(self, msg: can.Message) -> None:
        self.ids.append(msg.arbitration_id)


@pytest.fixture
def shared_bus(profile, build, no_gc_pauses):
    """The simulated drives on a threaded virtual channel that other buses can join, and a bus
    analyser on it (every frame from the start)."""
    channel = f"shared-{os.getpid()}-{next(_n)}"
    sim = build_simulator(profile, build, clock="realtime", bus_kwargs_=bus_kwargs(profile, channel))
    sim.start()
    others = []

    def join():
        b = can.Bus(interface="virtual", channel=channel)
        others.append(b)
        return b

    cfg = dataclasses.replace(canopen_config(profile, lockstep=False, channel=channel), other_master_listen_s=0.15)
    obs = _Observer()
    notifier = can.Notifier(join(), [obs])
    yield sim, cfg, join, obs
    notifier.stop()
    for b in others:
        b.shutdown()
    sim.stop()


def _refused(cfg, must_name: str, observer: _Observer) -> str:
    hw = CanopenHardware(cfg)
    with pytest.raises(HalInitError) as exc:
        hw.configure()
    msg = str(exc.value)
    assert exc.value.step == "bus" and "another CANopen master (or a device acting as one) is active on this bus" \
        in msg, msg
    assert must_name in msg, msg
    assert hw.state is Lifecycle.UNCONFIGURED
    hw.shutdown()
    # nothing from this master reached the drives: no NMT command, no SDO request, no SYNC of its own
    sdo_requests = [i for i in observer.ids if 0x600 <= i < 0x680]
    assert not sdo_requests and 0x000 not in observer.ids, observer.ids[:20]
    return msg


def test_a_foreign_sync_producer_refuses_the_start_and_the_drives_are_left_alone(shared_bus):
    sim, cfg, join, obs = shared_bus
    foreign = join()
    task = foreign.send_periodic(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False), 0.01)
    try:
        states = sim.states()
        msg = _refused(cfg, "SYNC (0x080)", obs)
        assert sim.states() == states
        assert "systemctl stop rpmctl" in msg  # the way out
    finally:
        task.stop()


def test_rpdos_to_these_drives_or_this_master_s_node_id_refuse_the_start(shared_bus):
    sim, cfg, join, obs = shared_bus
    foreign = join()
    hb = foreign.send_periodic(can.Message(arbitration_id=0x700 + cfg.master_node_id, data=b"\x05",
                                           is_extended_id=False), 0.02)
    node = cfg.drives[1].node_id
    rpdo = foreign.send_periodic(can.Message(arbitration_id=0x200 + node, data=bytes(4), is_extended_id=False), 0.02)
    try:
        msg = _refused(cfg, f"RPDOs to node {node} (0x{0x200 + node:03X})", obs)
        assert f"a heartbeat from node {cfg.master_node_id}, this master's node id" in msg, msg
    finally:
        hb.stop()
        rpdo.stop()


def test_an_sdo_client_alone_refuses_the_start(shared_bus):
    """A master commissioning the drives, or a configuration tool: SDO only, no SYNC, no heartbeat."""
    sim, cfg, join, obs = shared_bus
    tool = canopen.Network(join())
    tool.connect()
    node = tool.add_node(cfg.drives[0].node_id, canopen.objectdictionary.ObjectDictionary())
    stop = threading.Event()

    def poll():
        while not stop.is_set():
            try:
                node.sdo.upload(0x6041, 0)
            except Exception:  # noqa: BLE001 - a tool that keeps trying
                pass
            time.sleep(0.005)

    t = threading.Thread(target=poll, daemon=True)
    t.start()
    try:
        time.sleep(0.05)
        n = cfg.drives[0].node_id
        hw = CanopenHardware(cfg)
        with pytest.raises(HalInitError) as exc:
            hw.configure()
        hw.shutdown()
        assert f"SDO requests to node {n} (0x{0x600 + n:03X})" in str(exc.value), str(exc.value)
        assert f"SDO responses from node {n}" in str(exc.value), str(exc.value)
        assert 0x000 not in obs.ids  # no NMT reset under the tool
    finally:
        stop.set()
        t.join(2)
        tool.disconnect()


def test_node_guarding_of_these_drives_refuses_the_start(shared_bus):
    """A master that guards its nodes (remote frames on 0x700 + node id) instead of producing a
    heartbeat: heard by its remote frames."""
    sim, cfg, join, obs = shared_bus
    n = cfg.drives[2].node_id
    guard = join().send_periodic(can.Message(arbitration_id=0x700 + n, is_remote_frame=True, dlc=1,
                                             is_extended_id=False), 0.02)
    try:
        _refused(cfg, f"node guarding of node {n} (remote frames on 0x{0x700 + n:03X})", obs)
    finally:
        guard.stop()


def test_29_bit_frames_with_canopen_numbers_are_not_a_master(shared_bus):
    """Another protocol's extended frames (say J1939) whose identifiers equal SYNC, NMT or an
    RPDO's COB-ID are no CANopen master: the start goes on."""
    sim, cfg, join, obs = shared_bus
    other = join()
    tasks = [other.send_periodic(can.Message(arbitration_id=cid, data=bytes(4), is_extended_id=True), 0.01)
             for cid in (0x080, 0x000, 0x200 + cfg.drives[0].node_id, 0x700 + cfg.master_node_id)]
    hw = CanopenHardware(cfg)
    try:
        hw.configure()
        assert hw.state is Lifecycle.INACTIVE
        assert sum(1 for i in obs.ids if i == 0x080) >= 5  # they were on the bus during the listen
    finally:
        for t in tasks:
            t.stop()
        hw.shutdown()


def test_a_busy_bus_of_drives_alone_starts_and_a_stranger_s_heartbeat_is_a_warning(shared_bus, caplog):
    """During the whole listen the drives heartbeat (0x1017 = 20 ms), are OPERATIONAL with their
    default PDOs, and one faults (an EMCY) halfway through: none of it is a master.  A
    heartbeat from node 42 (neither a drive nor this master) is a warning, not a refusal."""
    sim, cfg, join, obs = shared_bus
    for d in sim.drives:
        d.node.sdo.download(0x1017, 0, struct.pack("<H", 20))
    other = join()
    other.send(can.Message(arbitration_id=0x000, data=bytes([0x01, 0]), is_extended_id=False))  # NMT start, before
    time.sleep(0.2)
    stranger = other.send_periodic(can.Message(arbitration_id=0x700 + 42, data=b"\x05", is_extended_id=False), 0.05)
    hw = CanopenHardware(cfg)
    fault = threading.Timer(cfg.other_master_listen_s / 2, lambda: sim.fault(sim.drives[1], 0x2310))
    try:
        fault.start()
        t0 = time.monotonic()
        with caplog.at_level(logging.WARNING, logger="rpmctl_hal.canopen.hardware"):
            hw.configure()
        assert time.monotonic() - t0 >= cfg.other_master_listen_s
        assert hw.state is Lifecycle.INACTIVE
        during = obs.ids
        assert sum(1 for i in during if i == 0x701) >= 3, during[:40]  # heartbeats during the listen
        assert 0x082 in during, sorted(set(during))  # the fault's EMCY
        assert any("heartbeats on this bus from node 42" in r.getMessage() for r in caplog.records)
    finally:
        fault.cancel()
        stranger.stop()
        hw.shutdown()


def test_the_profile_key_is_validated_and_the_in_process_simulator_does_not_listen(profile, tmp_path):
    from rpmctl.config import load_profile
    from rpmctl.errors import ConfigError

    assert profile.bus.other_master_listen_ms == 1100
    assert canopen_config(profile, lockstep=False).other_master_listen_s == 0.0  # the virtual bus: a channel of its own
    for update in ({"simulate": False}, {"interface": "socketcan", "channel": "vcan0"}):  # buses others reach
        real = profile.model_copy(update={"bus": profile.bus.model_copy(update=update)})
        assert canopen_config(real, lockstep=False).other_master_listen_s == pytest.approx(1.1), update
    d = yaml.safe_load(open(ROOT / "profiles" / "robot.yaml"))
    d["drives"] = str(ROOT / "profiles" / "drives.yaml")
    d["bus"]["other_master_listen_ms"] = -5
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(d))
    with pytest.raises(ConfigError) as exc:
        load_profile(p)
    assert "other_master_listen_ms" in str(exc.value) and "5000" in str(exc.value), str(exc.value)


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT)
    return env


def test_end_to_end_a_second_master_on_the_simulator_s_socketcand_bus_is_refused(tmp_path):
    """``rpmctl sim --listen`` in its own process; a foreign master (a socketcand client sending
    SYNC every 10 ms, as another rpmctl or another host would) on the same bus.  ``rpmctl drives``
    exits 1 with the JSON error naming it; the drives report no state change; once the foreign
    master stops, the same command on the same profile commissions the drives."""
    sim = subprocess.Popen(RPMCTL + ["sim", "--listen", "127.0.0.1:0", "--rt-priority", "0"], cwd=ROOT, env=_env(),
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in sim.stdout], daemon=True).start()
    foreign = None
    try:
        ready = lines.get(timeout=60)
        assert "ready" in ready, ready
        port = int(ready.split(" on socketcand ")[1].split()[0].rpartition(":")[2])
        prof = yaml.safe_load(open(ROOT / "profiles" / "robot.yaml"))
        prof["drives"] = str(ROOT / "profiles" / "drives.yaml")
        prof["bus"]["eds"] = str(ROOT / "profiles" / "drive.eds")
        prof["bus"].update(interface="socketcand", channel="can0", simulate=False,
                           options={"host": "127.0.0.1", "port": port, "tcp_tune": True})
        pfile = tmp_path / "sock.yaml"
        pfile.write_text(yaml.safe_dump(prof))
        foreign = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=port, tcp_tune=True)
        task = foreign.send_periodic(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False), 0.01)
        time.sleep(0.3)  # the hub holds frames back for 50 ms after rawmode
        while not lines.empty():
            lines.get()
        cmd = RPMCTL + ["drives", "--profile", str(pfile), "--json"]
        p = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
        assert p.returncode == 1, (p.returncode, p.stdout[-2000:], p.stderr[-2000:])
        err = json.loads(p.stdout)
        assert "another CANopen master (or a device acting as one) is active on this bus" in err["error"], err
        assert "SYNC (0x080)" in err["error"], err
        time.sleep(0.2)
        changes = []
        while not lines.empty():
            changes.append(lines.get())
        assert not [x for x in changes if " node " in x], changes  # no drive changed state
        task.stop()
        foreign.shutdown()
        foreign = None
        time.sleep(0.3)  # the last foreign SYNC is well past
        p = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, (p.returncode, p.stdout[-2000:], p.stderr[-2000:])
    finally:
        if foreign is not None:
            foreign.shutdown()
        end(sim)
