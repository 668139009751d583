"""The CANopen master for three CiA 402 drives in cyclic synchronous torque mode.

canopen does the acyclic work (NMT, SDO, EMCY) over any python-can bus; the cyclic SYNC /
RPDO / TPDO frames and the master heartbeat are raw python-can messages packed with the
layout in :mod:`rpmctl_hal.canopen.pdo` (the simulator shares it).  Commissioning (boot,
every SDO write read back) lives in :mod:`rpmctl_hal.canopen.commission` and runs in
configure(); read() and write() never do SDO.

The drives change CiA 402 state through the cycle: write() puts into each RPDO the
controlword of the next step toward the current transition's target, chosen from that
drive's last statusword, so SYNC, RPDOs and the heartbeat never pause (a drive applies a
synchronous RPDO at the next SYNC, after sampling that SYNC's TPDO: the TPDO of the SYNC
after confirms).  A running drive is disabled with DISABLE OPERATION (its own 0x605C ramp),
then SHUTDOWN and DISABLE VOLTAGE: never DISABLE VOLTAGE while it is enabled (the motor
would run free).  An EMCY alone is a warning; a fault is what the statusword says.

The master heartbeat is sent only by read(), on the loop's clock: a loop that stops
cycling stops the heartbeat, and the drives' own consumer (0x1016) and abort-connection
reaction (0x6007, written at commissioning) stop the robot.  Between runs,
``keepalive_between_runs(True)`` sends it from a thread while the lifecycle is INACTIVE.

configure() first reads, by SDO and before any NMT or fault reset, how the previous master left
each drive (``found_at_start``: a FAULT it left, e.g. 0x8130 after a host death, is a WARNING
and the first of the commissioning report's warnings).  At the runner's idle rate (every drive
disabled) ``enter_idle_rate()`` sets 0x1006 = 0 on the drives that watch SYNC and
``leave_idle_rate()`` restores it at the full rate before any enable (begin_enable() refuses
meanwhile).
"""

from __future__ import annotations

import collections
import functools
import logging
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from .. import cia402
from ..base import Hardware
from ..errors import DriveFault, HalInitError, HalOperationError, LifecycleError, emcy_meaning
from ..types import ZERO_COMMAND, HalEvent, HalEventKind, JointCommand, JointState, Lifecycle
from ..units import JointUnits
from . import pdo

log = logging.getLogger(__name__)

NAN = float("nan")
NAN3 = (NAN, NAN, NAN)
CST_MODE = 10
CST_SUPPORTED_BIT = 1 << 9
S = cia402.State
FAULT_STATES = (S.FAULT, S.FAULT_REACTION_ACTIVE)
CW_DISABLE_VOLTAGE = cia402.controlword(cia402.Command.DISABLE_VOLTAGE)
CW_QUICK_STOP = cia402.controlword(cia402.Command.QUICK_STOP)
CW_ENABLE = cia402.controlword(cia402.Command.ENABLE_OPERATION)
CW_ENABLE3 = (CW_ENABLE, CW_ENABLE, CW_ENABLE)
CW_DISABLE_OPERATION = cia402.controlword(cia402.Command.SWITCH_ON)  # 0x07 from OPERATION ENABLED: transition 5 (0x605C)
CW_SHUTDOWN = cia402.controlword(cia402.Command.SHUTDOWN)  # 0x06
CW_FAULT_RESET = cia402.CW_FAULT_RESET_BIT
NMT_OPERATIONAL = 0x05


@dataclass(frozen=True)
class Reactions:
    """What a drive does on its own (CiA 301 0x1029, CiA 402 0x6007 / 0x605A-0x605E).

    The defaults are the safe ones: a lost master (heartbeat, SYNC, bus off, NMT leaving
    OPERATIONAL) is a quick stop, never "keep the last torque"."""

    abort_connection: int = 1  # 0x6007: 0 nothing, 1 fault (then 0x605E), 2 disable voltage, 3 quick stop
    quick_stop: int = 2  # 0x605A: 2 = quick-stop ramp, then SWITCH ON DISABLED
    shutdown: int = 0  # 0x605B: 0 = power stage off
    disable_operation: int = 1  # 0x605C: 1 = slow down, then off
    fault_reaction: int = 2  # 0x605E: 2 = quick-stop ramp
    communication_error: int = 0  # 0x1029 sub1: 0 = PRE-OPERATIONAL, 1 = no change, 2 = STOPPED


@dataclass(frozen=True)
class DriveSpec:
    node_id: int
    name: str
    units: JointUnits
    max_torque_permille: int = 3000
    reactions: Reactions = Reactions()
    polarity: int = 0  # 0x607E the drive must show
    sync_supervision: bool = True  # 0x1006 = the period (the drive watches SYNC); False: 0x1006 = 0


@dataclass(frozen=True)
class CanopenConfig:
    drives: tuple[DriveSpec, DriveSpec, DriveSpec]
    eds: str  # the drives' EDS (the profile names it; resolved beside the profile)
    period_s: float
    bus_kwargs: dict = field(default_factory=dict)  # empty: python-can's config file / env
    lockstep: bool = False
    master_node_id: int = 127
    master_heartbeat_ms: int = 50
    drive_heartbeat_ms: int = 50
    heartbeat_timeout_factor: float = 3.0
    boot_timeout_s: float = 3.0
    sdo_timeout_s: float = 0.5
    idle_sdo_busy_s: float = 2.0  # the idle rate's SDOs wait at most this long for another thread's transfer
    tpdo_fields: tuple[str, ...] = pdo.DEFAULT_TPDO_FIELDS
    tpdo_wait_fraction: float = 0.5
    lockstep_timeout_s: float = 0.25
    state_timeout_s: float = 0.5
    stop_settle_s: float = 0.3  # shutdown from a quick stop: at most this long before disable voltage
    stop_timeout_s: float = 2.0  # DISABLING / RESETTING may take state_timeout_s + this: the drive's own stop ramp
    fault_reset_pulse_s: float = 0.01  # fault reset: bit 7 low this long, then high this long, repeated
    send_error: tuple = ()  # FaultEvents of kind send_error (host-side injection, loop clock)
    on_fault_fired: Optional[Callable] = None  # called (cycle, event) when a send_error takes effect
    other_master_listen_s: float = 0.0  # configure() listens this long for another master first (0: not at all)


class _HeardOnBus(can.Listener):
    """The other-master window's listener (on the notifier's thread): (remote, id) of each
    11-bit frame on ``data_ids`` (data frames) or ``remote_ids`` (remote frames); error
    frames and 29-bit frames are another matter."""

    def __init__(self, data_ids: set, remote_ids: set):
        self._data, self._remote = data_ids, remote_ids
        self.seen: list[tuple[bool, int]] = []  # appended by the notifier thread (atomic)

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_extended_id:
            return
        c = msg.arbitration_id
        if msg.is_remote_frame:
            if c in self._remote:
                self.seen.append((True, c))
        elif c in self._data:
            self.seen.append((False, c))


class _ErrorFrames(can.Listener):
    """python-can error frames (canopen drops them) -> HAL events with a severity.

    SocketCAN error classes (linux/can/error.h): 0x040 bus off = fault; controller
    problems (0x004) with data[1] error passive (0x10/0x20) = warning; everything else
    (single bit/ACK/protocol errors, error warning level, "controller restarted" 0x100,
    back to error active) = info: counted, CAN retransmits."""

    def __init__(self, sink, counts: dict):
        self._sink = sink
        self.counts = counts

    def on_message_received(self, msg: can.Message) -> None:
        if not msg.is_error_frame:
            return
        cid = msg.arbitration_id
        data1 = msg.data[1] if len(msg.data) > 1 else 0
        if cid & 0x040:
            text, sev = "bus off", "fault"
        elif cid & 0x004 and data1 & 0x30:
            text, sev = "error passive", "warning"
        elif cid & 0x100:
            text, sev = "controller restarted", "info"
        elif cid & 0x004 and data1 & 0x40:
            text, sev = "back to error active", "info"
        elif cid & 0x004 and data1 & 0x0C:
            text, sev = "error warning", "info"
        elif cid & 0x020:
            text, sev = "no ACK", "info"
        else:
            text, sev = f"error frame 0x{cid:03X}", "info"
        self.counts[text] = self.counts.get(text, 0) + 1
        self._sink(HalEvent(HalEventKind.BUS_ERROR, None, cid, text, sev))


def _broken_send(msg, timeout=None):
    raise can.CanOperationError("injected send_error: the bus refuses to send")


REBOOTED = ("rebooted: a boot-up message after commissioning (power glitch, watchdog or an NMT reset from "
            "elsewhere); commissioning lost (PDO mapping, SYNC and heartbeat supervision at the drive's defaults): "
            "shut down and configure again")


class CanopenHardware(Hardware):
    def __init__(self, config: CanopenConfig, bus: Optional[can.BusABC] = None):
        super().__init__()
        self.config = config
        self._bus = bus
        self.network: Optional[canopen.Network] = None
        self.nodes: list[canopen.RemoteNode] = []
        n = len(config.drives)
        self._tpdo = pdo.PdoLayout(tuple(config.tpdo_fields))
        self._tpdo_struct = self._tpdo.struct
        self._rpdo_struct = pdo.PdoLayout(pdo.RPDO_FIELDS).struct
        self._idx = {f: i for i, f in enumerate(self._tpdo.fields)}
        self._isw = self._idx["statusword"]
        self._cond = threading.Condition()
        self._seq = 0
        self._arrived_seq = [-1] * n
        self._fresh = (False,) * n
        self._values = [(0,) * len(self._tpdo.fields) for _ in range(n)]
        self._hb_last = [None] * n
        self._hb_state = [None] * n
        self._hb_lost_reported = [False] * n
        self._boot = [threading.Event() for _ in range(n)]
        self._commissioned = False  # configure() done: a boot-up message from now on is a reboot
        self._rebooted: set = set()  # drive indexes that sent a boot-up since commissioning
        # the bus state (error passive, bus off) is checked every this many cycles: 100 ms at the
        # full rate (100 at 1 kHz), 5 at the idle rate (100 ms at 50 Hz, not 2 s)
        self._bus_every = 100
        self._events: collections.deque[HalEvent] = collections.deque(maxlen=256)
        self._emcy_pending: collections.deque = collections.deque(maxlen=256)  # (drive index, code, register)
        self._emcy_deferred: list = []  # EMCYs of a cycle without that drive's TPDO: decided at the next
        self._emcy_last = [0] * n  # the last EMCY code of each drive (named in its fault event)
        self._emcy_extra: dict[int, int] = {}  # drive index -> its EMCY identifier, where not 0x80 + node id
        self.error_frame_counts: dict[str, int] = {}
        self.emcy_log: list[list[int]] = [[] for _ in range(n)]
        self.identity: list[dict] = [{} for _ in range(n)]
        self.supported_modes = [0] * n
        self.commissioning: list[dict] = [{} for _ in range(n)]
        self.found_at_start: list[dict] = [{} for _ in range(n)]  # configure(): each drive's state before any reset
        self._cw = [CW_DISABLE_VOLTAGE] * n  # the controlword last sent to each drive
        self._qs_since: list[Optional[float]] = [None] * n
        self._reset_t0: list[Optional[float]] = [None] * n  # RESETTING: when each drive was first seen in FAULT
        self._final_disable = False
        self._idle_sync: dict[int, int] = {}  # at the idle rate: drive index -> the 0x1006 to restore (us)
        # canopen's SDO client has no lock: SDO from other threads (reports) and the loop thread's
        # idle-rate writes take turns (the loop thread never waits for it: it retries a cycle later)
        self._sdo_lock = threading.RLock()
        self._cycles = 0
        self._now = 0.0  # the loop's clock at the last read()
        self._hb_sent: Optional[float] = None
        self._hb_silent = False
        self._fault_t0: Optional[float] = None
        self._escalated = False
        self._send_error = tuple(config.send_error)
        self._send_broken = False
        self._synchronous_bus = False
        self._keepalive: Optional[threading.Thread] = None
        self._keepalive_stop = threading.Event()
        self._hb_msg = can.Message(arbitration_id=pdo.HEARTBEAT_BASE + config.master_node_id, data=bytes([0x05]),
                                   is_extended_id=False)
        # the cyclic frames, built once and refilled every cycle (no allocation per cycle)
        self._sync_msg = can.Message(arbitration_id=pdo.SYNC_COB_ID, data=b"", is_extended_id=False)
        self._rpdo_msgs = [can.Message(arbitration_id=pdo.RPDO1_BASE + d.node_id, data=bytes(4), is_extended_id=False)
                           for d in config.drives]
        self._sync_only = (self._sync_msg,)
        self._hb_and_sync = (self._hb_msg, self._sync_msg)
        self._hb_period_s = config.master_heartbeat_ms * 1e-3
        self._hb_limit_s = config.drive_heartbeat_ms * config.heartbeat_timeout_factor / 1000.0
        # the cycle's unit conversions, each drive's JointUnits factors taken once: the same
        # floats and the same operations, in the same order, as JointUnits.counts_to_rad,
        # velocity_to_rad_s, permille_to_nm and nm_to_permille (so the results are identical)
        self._ip = self._idx["position_actual"]
        self._iv = self._idx.get("velocity_actual")
        self._it = self._idx.get("torque_actual")
        us = [d.units for d in config.drives]
        self._conv = tuple((u.position_sign, u.zero_offset_counts, u.counts_per_rad, u.velocity_sign, u.direction,
                            u.nm_per_permille) for u in us)

    # ================================================================ configure
    def _configure(self) -> None:
        from .commission import commission_drive, load_od

        cfg = self.config
        self._commissioned = False
        self._rebooted = set()
        ods = [load_od(cfg.eds, spec.node_id) for spec in cfg.drives]  # a bad EDS fails before the bus opens
        net = canopen.Network(self._bus)
        net.NOTIFIER_CYCLE = 0.1  # the notifier's recv timeout: bounds how long disconnect() waits
        net.listeners.append(_ErrorFrames(self._events.append, self.error_frame_counts))
        try:
            net.connect(**({} if self._bus is not None else cfg.bus_kwargs))
        except (can.CanError, OSError, ValueError, ImportError) as err:
            raise HalInitError(f"cannot open the CAN bus {cfg.bus_kwargs or '(python-can configuration)'}: {err}", step="bus") from err
        if hasattr(net.bus, "attach"):  # the lockstep loopback delivers in the sender's thread
            net.bus.attach(net.listeners, net.notifier)
            self._synchronous_bus = True  # TPDOs are in when send(SYNC) returns: never wait for one
        if cfg.other_master_listen_s > 0 and not cfg.lockstep and not self._synchronous_bus:
            try:
                self._listen_for_another_master(net)
            except BaseException:
                try:
                    net.disconnect()  # nothing was sent: the other master's drives are left alone
                except Exception as err:  # noqa: BLE001 - the refusal matters more
                    log.debug("disconnect: %s", err)
                raise
        self.network = net
        self._emcy_extra = {}  # (subscriptions of an earlier network are gone with it)
        for i, spec in enumerate(cfg.drives):
            node = canopen.RemoteNode(spec.node_id, ods[i])
            net.add_node(node)
            node.sdo.RESPONSE_TIMEOUT = cfg.sdo_timeout_s
            node.sdo.MAX_RETRIES = 1
            net.subscribe(pdo.HEARTBEAT_BASE + spec.node_id, self._make_hb_cb(i))
            net.subscribe(pdo.TPDO1_BASE + spec.node_id, self._make_tpdo_cb(i))
            node.emcy.add_callback(self._make_emcy_cb(i, spec.node_id))
            self.nodes.append(node)

        # before any reset: how the previous master left each drive (a FAULT it left behind,
        # e.g. 0x8130 after a host death, is reported here; the NMT reset below clears it)
        self.found_at_start = self._states_at_start()

        # NMT: reset every node and wait for its boot-up message
        for i, node in enumerate(self.nodes):
            self._boot[i].clear()
            node.nmt.send_command(0x81)
        deadline = time.monotonic() + cfg.boot_timeout_s
        for i, spec in enumerate(cfg.drives):
            if not self._boot[i].wait(max(0.0, deadline - time.monotonic())):
                raise HalInitError(f"no boot-up message within {cfg.boot_timeout_s} s of NMT reset", spec.node_id, "NMT boot")

        for i, (spec, node) in enumerate(zip(cfg.drives, self.nodes)):
            rep = commission_drive(self, i, spec, node)
            found = self.found_at_start[i]
            rep["found_at_start"] = found
            if found.get("message"):  # found in FAULT, or enabled and stopped first
                rep["warnings"].insert(0, found["message"])
            self.commissioning[i] = rep
            self.identity[i] = rep["identity_raw"]
            self.supported_modes[i] = rep["supported_modes_raw"]
            with self._cond:
                vals = list(self._values[i])
                vals[self._idx["position_actual"]] = rep["position_counts"]
                vals[self._isw] = rep["statusword"]
                self._values[i] = tuple(vals)  # always tuples: read() copies nothing
        for rep, lst in zip(self.commissioning, self.emcy_log):
            rep["emcy_during_commissioning"] = [f"0x{c:04X}" for c in lst]  # in the report, not faults of the cycle
            lst.clear()

        # no master heartbeat yet: the drives' consumers start with the first one, which the
        # first read() sends (a consumer watches only a producer it has heard)
        for node in self.nodes:
            node.nmt.send_command(0x01)  # OPERATIONAL
        deadline = time.monotonic() + cfg.boot_timeout_s
        for i, spec in enumerate(cfg.drives):
            while self._hb_state[i] != NMT_OPERATIONAL:
                if time.monotonic() > deadline:
                    raise HalInitError(
                        f"heartbeat does not show OPERATIONAL (state {self._hb_state[i]}) within {cfg.boot_timeout_s} s",
                        spec.node_id, "NMT start")
                time.sleep(0.002)
        self._cw = [CW_DISABLE_VOLTAGE] * len(self.nodes)
        # whatever the drives said during boot and commissioning is in the report and the EMCY
        # log, not a fault of the first cycle
        self._events.clear()
        self._emcy_pending.clear()
        self._emcy_deferred = []
        self._emcy_last = [0] * len(self.nodes)
        self._commissioned = True
        log.info("CANopen: %d drives operational", len(self.nodes))

    def _listen_for_another_master(self, net) -> None:
        """Before this master sends anything: listen ``other_master_listen_s`` for another
        master on the bus (CiA 301 allows one SYNC producer and one NMT master): a SYNC, an NMT
        command, SDO traffic with one of these drives (another master commissioning them, a
        configuration tool), an RPDO to one of them, a heartbeat with this master's node id,
        or node guarding of one of these drives (remote frames on 0x700 + node id).  Any of
        them refuses the start (HalInitError, step "bus"), and the drives are not touched: two
        masters writing one drive's controlword is a robot that nobody controls.  Only 11-bit
        frames count (CANopen's identifiers; a 29-bit frame with the same number is another
        protocol's).  A heuristic: a master whose only traffic is rarer than the window (a
        heartbeat slower than it) is not heard, nor node guarding over socketcand (its rawmode
        carries no remote frames).  Frames reach this window through canopen's notifier thread:
        never on the synchronous lockstep loopback (nobody else is on it; the caller skips it).
        Heartbeats of nodes that are neither these
        drives nor this master are a WARNING (another device, or a master with another id)."""
        cfg = self.config
        mine = {pdo.HEARTBEAT_BASE + d.node_id for d in cfg.drives}
        me = pdo.HEARTBEAT_BASE + cfg.master_node_id
        ids = {pdo.SYNC_COB_ID: "SYNC (0x080)", 0x000: "NMT commands (0x000)",
               me: f"a heartbeat from node {cfg.master_node_id}, this master's node id (0x{me:03X})"}
        guarded = {}  # remote frames: another master guarding one of these drives
        for d in cfg.drives:
            n = d.node_id
            for base in (0x200, 0x300, 0x400, 0x500):
                ids[base + n] = f"RPDOs to node {n} (0x{base + n:03X})"
            ids[0x600 + n] = f"SDO requests to node {n} (0x{0x600 + n:03X})"
            ids[0x580 + n] = f"SDO responses from node {n} (0x{0x580 + n:03X})"
            guarded[pdo.HEARTBEAT_BASE + n] = f"node guarding of node {n} (remote frames on 0x{pdo.HEARTBEAT_BASE + n:03X})"
        others = {c for c in range(pdo.HEARTBEAT_BASE + 1, pdo.HEARTBEAT_BASE + 128) if c not in mine and c != me}
        listener = _HeardOnBus(set(ids) | others, set(guarded))
        net.notifier.add_listener(listener)
        try:
            time.sleep(cfg.other_master_listen_s)
        finally:
            net.notifier.remove_listener(listener)
        counts = collections.Counter(listener.seen[:])
        strangers = sorted(c - pdo.HEARTBEAT_BASE for (remote, c) in counts if not remote and c in others)
        if strangers:
            log.warning("heartbeats on this bus from node %s: neither the profile's drives (%s) nor this master (%d); "
                        "another device, or a master with another node id", ", ".join(map(str, strangers)),
                        ", ".join(str(d.node_id) for d in cfg.drives), cfg.master_node_id)
        # (the listener records remote frames on guarded ids only; data frames on ids or others)
        heard = sorted((remote, c, n) for (remote, c), n in counts.items() if remote or c in ids)  # by COB-ID
        if heard:
            what = "; ".join(f"{guarded[c] if remote else ids[c]} x{n}" for remote, c, n in heard)
            raise HalInitError(
                f"another CANopen master (or a device acting as one) is active on this bus: within "
                f"{cfg.other_master_listen_s * 1e3:.0f} ms, before this master sent anything, it saw {what}. Stop it "
                "first (`rpmctl status` / `systemctl stop rpmctl` if it is the rpmctl service; a configuration tool; "
                "the other host's master); the drives were not touched", step="bus")

    def _states_at_start(self) -> list[dict]:
        """Each drive's CiA 402 state by SDO before any NMT or fault reset, and what is done about it.

        * FAULT: its error code (0x603F) and the newest entry of its error history (0x1003 sub 1)
          where the drive has one; a WARNING naming node, joint, code and meaning.
        * OPERATION ENABLED (a master left it enabled and its supervision did not stop it): a
          quick stop by SDO (SDO writes act at once) the moment it is seen, before the next drive
          is probed, so that no joint of the closed chain keeps its torque while another stops;
          then the NMT reset, which would otherwise cut the power stage mid-motion, waits (one
          deadline for all, state_timeout_s + stop_timeout_s) until each has stopped: SWITCH ON
          DISABLED (0x605A = 1..4), or QUICK STOP ACTIVE with "target reached" (5..8).
        * FAULT REACTION ACTIVE (its own ramp): the reset waits for it to reach FAULT.
        * No answer: a drive in NMT STOPPED answers no SDO (CiA 301); NMT "enter PRE-OPERATIONAL"
          (leaving STOPPED is not leaving OPERATIONAL: 0x6007 does not fire), then one more
          probe; still none: a WARNING that its state is unknown.
        Best effort: configure goes on (an absent drive fails at the NMT boot that follows)."""
        cfg = self.config
        outs = []
        pending: dict[int, tuple] = {}  # drive index -> (what it is waiting for, t0)
        for i, (spec, node) in enumerate(zip(cfg.drives, self.nodes)):
            out: dict = {"node_id": spec.node_id, "name": spec.name, "statusword": None, "state": None,
                         "faulted": False}
            outs.append(out)
            sw, err = self._probe_statusword(node)
            if sw is None:
                try:
                    node.nmt.send_command(0x80)  # enter PRE-OPERATIONAL: SDO works there
                except (can.CanError, OSError) as e:
                    err = f"{err}; NMT enter PRE-OPERATIONAL failed: {e}"
                else:
                    time.sleep(0.05)
                    sw, err2 = self._probe_statusword(node)
                    out["nmt_pre_operational_sent"] = True
                    err = err if sw is not None else f"{err}; again after NMT enter PRE-OPERATIONAL: {err2}"
            if sw is None:
                out["error"] = f"no answer by SDO before the NMT reset: {err}"
                out["message"] = (f"node {spec.node_id} ({spec.name}) did not answer SDO at start, not even after NMT "
                                  f"enter PRE-OPERATIONAL ({err}): its state is unknown; had it been enabled, the NMT "
                                  "reset now switches its power stage off")
                log.warning("%s", out["message"])
                continue
            st = cia402.decode_status(sw)
            out.update(statusword=f"0x{sw:04X}", state=st.value)
            if st is S.OPERATION_ENABLED:  # its power stage applies a torque that nobody controls
                out["enabled"] = True
                t0 = time.monotonic()
                try:
                    self._down(node, 0x6040, 0, "<H", CW_QUICK_STOP, "quick stop (controlword 0x6040 = 0x0002)")
                except HalInitError as e:
                    out["stopped_at_start"] = f"the quick stop by SDO failed ({e}): the NMT reset now switches its " \
                                              "power stage off"
                else:
                    pending[i] = ("stop", t0)
            elif st is S.QUICK_STOP_ACTIVE:  # stopping (or held) on its own ramp already
                pending[i] = ("stop", time.monotonic())
            elif st is S.FAULT_REACTION_ACTIVE:
                pending[i] = ("fault", time.monotonic())
        for i, out in enumerate(outs):  # the faulted drives' codes, once every enabled drive has its stop
            if out["state"] in (S.FAULT.value, S.FAULT_REACTION_ACTIVE.value):
                self._fault_details(cfg.drives[i], self.nodes[i], out)
        self._wait_stopped_at_start(outs, pending)
        for i, (spec, out) in enumerate(zip(cfg.drives, outs)):
            if out.get("enabled"):
                unchecked = "" if cfg.other_master_listen_s > 0 else \
                    " (no live master was ruled out: bus.other_master_listen_ms is 0 here)"
                out["message"] = (f"node {spec.node_id} ({spec.name}) was found OPERATION ENABLED at start, before this "
                                  "master sent anything: a master left it enabled and the drive's own supervision "
                                  f"(0x1016 heartbeat consumer, 0x6007) did not stop it{unchecked}; "
                                  + out["stopped_at_start"])
                log.warning("%s", out["message"])
            elif out["faulted"]:
                log.warning("%s", out["message"])
        return outs

    def _probe_statusword(self, node):
        """(statusword, None) or (None, why): short and not retried (a drive in NMT STOPPED does not answer)."""
        timeout, retries = node.sdo.RESPONSE_TIMEOUT, node.sdo.MAX_RETRIES
        node.sdo.RESPONSE_TIMEOUT, node.sdo.MAX_RETRIES = min(timeout, 0.2), 1  # (canopen: 1 = one try; 0 = for ever)
        try:
            return self._up(node, 0x6041, 0, "<H", "statusword (0x6041)"), None
        except HalInitError as err:
            return None, str(err)
        finally:
            node.sdo.RESPONSE_TIMEOUT, node.sdo.MAX_RETRIES = timeout, retries

    def _wait_stopped_at_start(self, outs: list[dict], pending: dict) -> None:
        """Poll the drives that are stopping (a quick stop) or in their fault reaction, all under one deadline."""
        cfg = self.config
        limit = cfg.state_timeout_s + cfg.stop_timeout_s
        deadline = time.monotonic() + limit
        while pending:
            for i in list(pending):
                what, t0 = pending[i]
                out = outs[i]
                try:
                    sw = self._up(self.nodes[i], 0x6041, 0, "<H", "statusword (0x6041)")
                except HalInitError as err:
                    out["stopped_at_start" if what == "stop" else "waited"] = (
                        f"its statusword could not be read back ({err}): the NMT reset follows")
                    del pending[i]
                    continue
                st = cia402.decode_status(sw)
                took = time.monotonic() - t0
                if what == "fault" and st is not S.FAULT_REACTION_ACTIVE:
                    out["waited"] = f"its fault reaction ramp ended ({st.value}) {took:.2f} s later, before the reset"
                    del pending[i]
                elif what == "stop" and st not in (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE):
                    out["stopped_at_start"] = (f"quick stop by SDO (controlword 0x0002, the drive's own 0x605A ramp): "
                                               f"{st.value} after {took:.2f} s")
                    del pending[i]
                elif what == "stop" and st is S.QUICK_STOP_ACTIVE and sw & cia402.SW_TARGET_REACHED:
                    out["stopped_at_start"] = (f"quick stop by SDO (controlword 0x0002): stopped after {took:.2f} s, "
                                               "held in QUICK STOP ACTIVE (0x605A = 5..8)")
                    del pending[i]
            if not pending or time.monotonic() > deadline:
                break
            time.sleep(0.01)
        for i, (what, _) in pending.items():  # the deadline passed
            if what == "stop":
                outs[i]["stopped_at_start"] = (f"quick stop by SDO sent; not stopped after {limit:g} s: the NMT reset "
                                               "now switches its power stage off")
            else:
                outs[i]["waited"] = f"its fault reaction ramp did not end within {limit:g} s: the NMT reset cuts it"
        for i, out in enumerate(outs):
            if out.get("waited") and out.get("message"):
                out["message"] += f"; {out['waited']}"

    def _fault_details(self, spec: DriveSpec, node, out: dict) -> None:
        """A drive found in FAULT (or its reaction): error code, newest history entry, the message."""
        out["faulted"] = True
        code = history = None
        try:
            code = self._up(node, 0x603F, 0, "<H", "error code (0x603F)")
        except HalInitError as err:
            out["error_code_error"] = str(err)
        if 0x1003 in node.object_dictionary:
            try:
                if self._up(node, 0x1003, 0, "<B", "error history count (0x1003 sub 0)"):
                    history = self._up(node, 0x1003, 1, "<I", "newest error (0x1003 sub 1)")
            except HalInitError as err:
                out["error_history_error"] = str(err)
        shown = code if code else (history & 0xFFFF if history else 0)
        out["error_code"] = None if code is None else f"0x{code:04X}"
        out["error_history_newest"] = None if history is None else f"0x{history:08X}"
        out["meaning"] = emcy_meaning(shown) if shown else "no error code given"
        what = f"error 0x{shown:04X} ({out['meaning']})" if shown else "no error code (0x603F is 0)"
        if history is not None:
            what += f"; newest error history entry (0x1003 sub 1) 0x{history:08X}"
        out["message"] = (f"node {spec.node_id} ({spec.name}) was found in {out['state']} at start, before any reset: "
                          f"{what}. Left so by the previous master or a fault before this start; "
                          "the NMT reset now clears it")

    # SDO helpers for the commissioning module (translate canopen's errors at the boundary)
    def _sdo(self, node, step: str, fn, *args):
        try:
            with self._sdo_lock:
                return fn(*args)
        except SdoAbortedError as err:
            raise HalInitError(f"SDO abort 0x{err.code:08X} ({err})", node.id, step) from err
        except (SdoCommunicationError, can.CanError, OSError) as err:
            raise HalInitError(f"SDO failed: {err}", node.id, step) from err

    def _up(self, node, index, sub, fmt, step):
        data = self._sdo(node, step, node.sdo.upload, index, sub)
        return struct.unpack(fmt, data[: struct.calcsize(fmt)])[0]

    def _down(self, node, index, sub, fmt, value, step):
        self._sdo(node, step, node.sdo.download, index, sub, struct.pack(fmt, value))

    # ================================================================ callbacks
    def _make_hb_cb(self, i: int):
        def cb(can_id, data, timestamp):
            state = data[0] & 0x7F
            self._hb_last[i] = self._now if self.config.lockstep else time.monotonic()
            self._hb_state[i] = state
            if state == 0:
                self._boot[i].set()
                if self._commissioned and i not in self._rebooted:
                    # after commissioning only a reboot sends one (a power glitch, a watchdog, an NMT
                    # reset from elsewhere): the drive is back at its defaults (PRE-OPERATIONAL,
                    # default PDOs, 0x1006 and 0x1016 as in its EDS): read() reports it in every
                    # state from now on, until configure() runs again
                    self._rebooted.add(i)
                    log.error("node %d rebooted (boot-up message after commissioning): commissioning lost",
                              self.config.drives[i].node_id)

        return cb

    def _make_tpdo_cb(self, i: int):
        unpack = self._tpdo_struct.unpack
        cond = self._cond
        values = self._values
        arrived = self._arrived_seq

        def cb(can_id, data, timestamp):
            try:
                v = unpack(data)
            except struct.error:
                self._events.append(HalEvent(HalEventKind.BUS_ERROR, self.config.drives[i].node_id, can_id,
                                             f"TPDO of {len(data)} bytes, expected {self._tpdo.size}", "warning"))
                return
            if self._synchronous_bus:  # delivered inside the loop's own send(SYNC): nobody waits
                values[i] = v
                arrived[i] = self._seq
                return
            with cond:
                values[i] = v
                arrived[i] = self._seq
                cond.notify_all()

        return cb

    def _listen_emcy(self, i: int, cob: int) -> None:
        """Drive ``i``'s EMCYs arrive on ``cob``: canopen's node listens on 0x80 + node id; any
        other identifier (a drive whose 0x1014 is its own) is subscribed here as well."""
        node = self.nodes[i]
        old = self._emcy_extra.pop(i, None)
        if old is not None:
            self.network.unsubscribe(old, node.emcy.on_emcy)
        if cob != pdo.EMCY_BASE + node.id:
            self.network.subscribe(cob, node.emcy.on_emcy)
            self._emcy_extra[i] = cob

    def _cob_ids_in_use(self, node_id: int) -> dict:
        """The identifiers of rpmctl's own frames, and of the other drives' EMCYs: {cob: what}."""
        cfg = self.config
        used = {pdo.NMT_COB_ID: "NMT", pdo.SYNC_COB_ID: "SYNC",
                pdo.HEARTBEAT_BASE + cfg.master_node_id: "master heartbeat"}
        for k, d in enumerate(cfg.drives):
            n = d.node_id
            used.update({pdo.TPDO1_BASE + n: f"TPDO1 of node {n}", pdo.RPDO1_BASE + n: f"RPDO1 of node {n}",
                         0x580 + n: f"SDO of node {n}", 0x600 + n: f"SDO of node {n}",
                         pdo.HEARTBEAT_BASE + n: f"heartbeat of node {n}"})
            if n != node_id:  # canopen's node listens on 0x80 + n whatever its drive uses
                used[pdo.EMCY_BASE + n] = f"EMCY of node {n}"
                if k in self._emcy_extra:
                    used[self._emcy_extra[k]] = f"EMCY of node {n}"
        return used

    def _make_emcy_cb(self, i: int, node_id: int):
        """An EMCY is not a fault by itself (drives send them for warnings: temperature,
        voltage, at boot...): it is logged, and read() decides with the statusword of the
        same cycle (FAULT / FAULT REACTION ACTIVE: a fault named by this code; else a warning)."""

        def cb(err):
            if err.code & 0xFF00 == 0:
                return  # error reset
            if err.code not in self.emcy_log[i]:
                self.emcy_log[i].append(err.code)
            self._emcy_last[i] = err.code
            self._emcy_pending.append((i, err.code, err.register))

        return cb

    # ================================================================ sending
    def _send(self, msgs, what: str) -> None:
        net = self.network
        if net is None:
            raise HalOperationError(f"sending {what} failed: the bus is closed")
        try:
            with net.send_lock:
                send = net.bus.send  # looked up per call: send_error injection replaces it
                for m in msgs:
                    send(m)
        except (can.CanError, OSError) as err:
            raise HalOperationError(f"sending {what} failed: {err}") from err

    def _check_send_error(self, now: float) -> None:
        """The injected host fault: from its cycle or time on, the master's send() raises."""
        if self._send_broken or not self._send_error:
            return
        cyc = self._cycles + 1
        for ev in self._send_error:
            if (ev.at_cycle is not None and cyc >= ev.at_cycle) or (ev.at_time_s is not None and now >= ev.at_time_s):
                log.warning("injecting send_error at cycle %d (t = %.3f s): the bus's send() raises from now on", cyc, now)
                self._send_broken = True
                if self.network is not None:
                    self.network.bus.send = _broken_send  # canopen's SDO/NMT go through it too
                if self.config.on_fault_fired is not None:
                    self.config.on_fault_fired(cyc, ev)
                return

    # ================================================================ cyclic
    def _read(self, now: float) -> JointState:
        cfg = self.config
        self._now = now
        if self._send_error:
            self._check_send_error(now)
        # the TPDO callback stamps each frame with this number; on a threaded bus under the
        # condition (a callback storing a late frame's value and stamp is not split by the
        # increment); on the synchronous loopback no callback runs now: a plain store
        if self._synchronous_bus:
            seq = self._seq = self._seq + 1
        else:
            with self._cond:
                self._seq += 1
                seq = self._seq
        hb = self._hb_sent
        if not self._hb_silent and (hb is None or now - hb >= self._hb_period_s or now < hb):
            self._hb_sent = now
            self._send(self._hb_and_sync, "heartbeat and SYNC")
        else:
            self._send(self._sync_only, "SYNC")
        sample_time = now if cfg.lockstep else time.monotonic()
        arrived = self._arrived_seq
        if self._synchronous_bus:
            # the lockstep loopback delivered every TPDO inside send(): nothing to wait for, and
            # no other thread writes _values now (the callback replaces whole tuples anyway)
            v0, v1, v2 = self._values
        else:
            nmt = self._hb_state
            timeout = cfg.lockstep_timeout_s if cfg.lockstep else cfg.tpdo_wait_fraction * cfg.period_s
            with self._cond:
                if not (arrived[0] == seq and arrived[1] == seq and arrived[2] == seq):
                    # wait for the TPDOs of the drives that can send one (OPERATIONAL by their heartbeat)
                    self._cond.wait_for(lambda: all(arrived[i] == seq or nmt[i] != NMT_OPERATIONAL for i in range(3)),
                                        timeout)
                v0, v1, v2 = self._values  # the callback replaces whole tuples
        fresh = (arrived[0] == seq, arrived[1] == seq, arrived[2] == seq)
        self._fresh = fresh
        self._cycles += 1
        ip, isw, iv, it = self._ip, self._isw, self._iv, self._it
        (ps0, z0, k0, vs0, d0, n0), (ps1, z1, k1, vs1, d1, n1), (ps2, z2, k2, vs2, d2, n2) = self._conv
        c0, c1, c2 = v0[ip], v1[ip], v2[ip]
        sw = (v0[isw], v1[isw], v2[isw])
        return JointState(
            now,
            (ps0 * (c0 - z0) / k0, ps1 * (c1 - z1) / k1, ps2 * (c2 - z2) / k2),  # JointUnits.counts_to_rad
            (vs0 * v0[iv] / k0, vs1 * v1[iv] / k1, vs2 * v2[iv] / k2) if iv is not None else NAN3,  # velocity_to_rad_s
            (d0 * v0[it] * n0, d1 * v1[it] * n1, d2 * v2[it] * n2) if it is not None else NAN3,  # permille_to_nm
            (c0, c1, c2), sw, fresh, self._collect_events(sw), sample_time)

    def _collect_events(self, sw) -> tuple:
        dec = cia402.state_of
        s0, s1, s2 = states = (dec(sw[0]), dec(sw[1]), dec(sw[2]))
        mono = self._now if self.config.lockstep else time.monotonic()
        limit = self._hb_limit_s
        if not (self._events or self._emcy_pending or self._emcy_deferred or self._rebooted) and self._cycles % self._bus_every:
            # the quiet cycle, decided exactly as the full pass below would decide it: nothing
            # queued, every heartbeat within its limit with no loss reported, no drive in FAULT
            # and, while ACTIVE, every drive with a TPDO enabled and every drive OPERATIONAL
            h0, h1, h2 = self._hb_last
            if ((h0 is None or not mono - h0 > limit) and (h1 is None or not mono - h1 > limit)
                    and (h2 is None or not mono - h2 > limit)
                    and not (self._hb_lost_reported[0] or self._hb_lost_reported[1] or self._hb_lost_reported[2])
                    and s0 is not S.FAULT and s1 is not S.FAULT and s2 is not S.FAULT
                    and s0 is not S.FAULT_REACTION_ACTIVE and s1 is not S.FAULT_REACTION_ACTIVE
                    and s2 is not S.FAULT_REACTION_ACTIVE):
                if self._state is not Lifecycle.ACTIVE:
                    return ()
                f = self._fresh
                n0, n1, n2 = self._hb_state
                if ((s0 is S.OPERATION_ENABLED or not f[0]) and (s1 is S.OPERATION_ENABLED or not f[1])
                        and (s2 is S.OPERATION_ENABLED or not f[2])
                        and (n0 is None or n0 == NMT_OPERATIONAL) and (n1 is None or n1 == NMT_OPERATIONAL)
                        and (n2 is None or n2 == NMT_OPERATIONAL)):
                    return ()
        ev = []
        while self._events:
            ev.append(self._events.popleft())
        drives = self.config.drives
        pending, self._emcy_deferred = self._emcy_deferred, []
        while self._emcy_pending:
            pending.append(self._emcy_pending.popleft() + (0,))
        fresh = self._fresh
        for i, code, register, age in pending:
            if states[i] in FAULT_STATES:
                continue  # the fault event below names it
            w = DriveFault(drives[i].node_id, code)
            if not fresh[i]:
                if age == 0:  # no TPDO to tell: decide with the next one
                    self._emcy_deferred.append((i, code, register, 1))
                else:  # an EMCY and then silence (e.g. 0x1029: the drive went PRE-OPERATIONAL): a fault
                    ev.append(HalEvent(HalEventKind.DRIVE_FAULT, w.node, code,
                                       f"{w.meaning} (EMCY, error register 0x{register:02X}; no TPDO from the drive since)"))
                continue
            ev.append(HalEvent(HalEventKind.DRIVE_WARNING, w.node, code,
                               f"{w.meaning} (EMCY, error register 0x{register:02X}; the drive did not fault)",
                               "warning"))
        for i in sorted(self._rebooted):  # (sorted: a copy made in C, safe against the callback thread)
            ev.append(HalEvent(HalEventKind.DRIVE_FAULT, drives[i].node_id, 0, REBOOTED))
        for i, spec in enumerate(self.config.drives):
            last = self._hb_last[i]
            if last is not None and mono - last > limit:
                if not self._hb_lost_reported[i]:
                    self._hb_lost_reported[i] = True
                    ev.append(HalEvent(HalEventKind.HEARTBEAT_LOST, spec.node_id, 0x8130,
                                       f"no heartbeat for {(mono - last) * 1e3:.0f} ms (limit {limit * 1e3:.0f} ms)"))
            else:
                self._hb_lost_reported[i] = False
            s = states[i]
            if s in FAULT_STATES:
                code = self._emcy_last[i]
                why = DriveFault(spec.node_id, code).meaning if code else "no EMCY received"
                ev.append(HalEvent(HalEventKind.DRIVE_FAULT, spec.node_id, code, f"{why} (statusword shows {s.value})"))
            elif self._state is Lifecycle.ACTIVE and self._fresh[i] and s is not S.OPERATION_ENABLED:
                code = self._emcy_last[i]
                ev.append(HalEvent(HalEventKind.DRIVE_FAULT, spec.node_id, code,
                                   f"left OPERATION ENABLED by itself: shows {s.value}"
                                   + (f" after EMCY 0x{code:04X} ({DriveFault(spec.node_id, code).meaning})" if code else "")))
            elif self._state is Lifecycle.ACTIVE and self._hb_state[i] not in (None, NMT_OPERATIONAL):
                ev.append(HalEvent(HalEventKind.DRIVE_FAULT, spec.node_id, self._emcy_last[i],
                                   f"left NMT OPERATIONAL by itself (heartbeat state {self._hb_state[i]}): no PDO taken"))

        if self._cycles % self._bus_every == 0 and self.network is not None:
            try:
                state = self.network.bus.state
            except (NotImplementedError, AttributeError, can.CanError):
                state = can.BusState.ACTIVE
            if state is can.BusState.PASSIVE:
                ev.append(HalEvent(HalEventKind.BUS_ERROR, None, 0, "bus state PASSIVE (error passive)", "warning"))
            elif state is can.BusState.ERROR:
                ev.append(HalEvent(HalEventKind.BUS_ERROR, None, 0x40, "bus state ERROR (bus off)", "fault"))
        return tuple(ev)

    def _send_rpdos(self, cws, torques_permille) -> None:
        pack = self._rpdo_struct.pack
        m0, m1, m2 = self._rpdo_msgs
        c0, c1, c2 = cws
        p0, p1, p2 = torques_permille
        m0.data = pack(c0, p0)
        m1.data = pack(c1, p1)
        m2.data = pack(c2, p2)
        cw = self._cw
        cw[0], cw[1], cw[2] = c0, c1, c2
        self._send(self._rpdo_msgs, "RPDOs")

    def _write(self, command: JointCommand) -> None:
        # JointUnits.nm_to_permille with each drive's factors taken once (the same operations)
        t0, t1, t2 = command.torque
        (_, _, _, _, d0, n0), (_, _, _, _, d1, n1), (_, _, _, _, d2, n2) = self._conv
        p0, p1, p2 = int(round(d0 * t0 / n0)), int(round(d1 * t1 / n1)), int(round(d2 * t2 / n2))
        self._send_rpdos(CW_ENABLE3, (-32768 if p0 < -32768 else 32767 if p0 > 32767 else p0,
                                      -32768 if p1 < -32768 else 32767 if p1 > 32767 else p1,
                                      -32768 if p2 < -32768 else 32767 if p2 > 32767 else p2))

    # ================================================================ CiA 402 by the cycle
    def _drive_states(self) -> list:
        dec, isw = cia402.state_of, self._isw
        return [dec(v[isw]) for v in self._values]

    def _halted(self, i: int) -> bool:
        """QUICK STOP ACTIVE and at standstill: statusword bit 10 (target reached)."""
        return bool(self._values[i][self._isw] & cia402.SW_TARGET_REACHED)

    def _quick_stop_then_off(self, i: int, s) -> int:
        """The controlword that stops drive i on its quick-stop ramp and powers it off only
        at standstill (bit 10 in QUICK STOP ACTIVE, or after ``stop_settle_s`` at the latest)."""
        if s is S.OPERATION_ENABLED:
            return CW_QUICK_STOP
        if s is S.QUICK_STOP_ACTIVE:
            if self._qs_since[i] is None:
                self._qs_since[i] = self._now
            settled = self._halted(i) or self._now - self._qs_since[i] >= self.config.stop_settle_s
            return CW_DISABLE_VOLTAGE if settled else CW_QUICK_STOP
        self._qs_since[i] = None
        return CW_DISABLE_VOLTAGE

    def _write_idle(self, state: Lifecycle) -> None:
        states = self._drive_states()
        cws = [CW_DISABLE_VOLTAGE] * len(states)
        if self._final_disable:
            # shutdown: stop with the drive's quick stop, then power off once it has settled
            for i, s in enumerate(states):
                cws[i] = self._quick_stop_then_off(i, s)
        elif state is Lifecycle.FAULT:
            cws = [CW_QUICK_STOP] * len(states)
        elif state is Lifecycle.ENABLING:
            for i, s in enumerate(states):
                if s in (S.FAULT, S.FAULT_REACTION_ACTIVE, S.NOT_READY_TO_SWITCH_ON):
                    continue  # never reset a fault while enabling
                steps = cia402.path(s, S.OPERATION_ENABLED)
                cws[i] = cia402.controlword(steps[0]) if steps else CW_ENABLE
        elif state is Lifecycle.DISABLING:
            # never DISABLE VOLTAGE from OPERATION ENABLED (transition 9: power off at once, the
            # motor runs free): DISABLE OPERATION (transition 5, the drive slows down as 0x605C
            # says, then SWITCHED ON), SHUTDOWN (6), DISABLE VOLTAGE (7)
            for i, s in enumerate(states):
                if s is S.OPERATION_ENABLED:
                    cws[i] = CW_DISABLE_OPERATION
                elif s is S.SWITCHED_ON:
                    cws[i] = CW_SHUTDOWN
                elif s is S.QUICK_STOP_ACTIVE:
                    cws[i] = self._quick_stop_then_off(i, s)
        elif state is Lifecycle.RESETTING:
            pulse = max(self.config.fault_reset_pulse_s, 2.0 * self.config.period_s)
            for i, s in enumerate(states):
                if s is not S.FAULT:
                    self._reset_t0[i] = None
                if s is S.FAULT:
                    # from the first cycle the drive shows FAULT: bit 7 low for a pulse, then high
                    # for a pulse (a rising edge held), repeated
                    if self._reset_t0[i] is None:
                        self._reset_t0[i] = self._now
                    high = int((self._now - self._reset_t0[i]) / pulse + 1e-9) % 2 == 1
                    cws[i] = CW_FAULT_RESET if high else CW_DISABLE_VOLTAGE
                elif s in (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE):
                    cws[i] = self._quick_stop_then_off(i, s)
                # FAULT REACTION ACTIVE: the drive is braking on its own; wait (bit 7 low)
        # INACTIVE: DISABLE VOLTAGE (0x0000) to every drive
        self._send_rpdos(cws, (0, 0, 0))

    def _transition_check(self, state: Lifecycle):
        states = self._drive_states()
        fresh = self._fresh
        if state is Lifecycle.ENABLING:
            for spec, s in zip(self.config.drives, states):
                if s in (S.FAULT, S.FAULT_REACTION_ACTIVE):
                    return f"node {spec.node_id} ({spec.name}) shows {s.value}"
            target = S.OPERATION_ENABLED
        else:
            if state is Lifecycle.DISABLING:
                for spec, s in zip(self.config.drives, states):
                    if s in (S.FAULT, S.FAULT_REACTION_ACTIVE):
                        return f"node {spec.node_id} ({spec.name}) shows {s.value}"
            target = S.SWITCH_ON_DISABLED
        if all(fresh) and all(s is target for s in states):
            return True
        return None

    def _transition_detail(self, state: Lifecycle) -> str:
        parts = []
        for i, (spec, s) in enumerate(zip(self.config.drives, self._drive_states())):
            nmt = self._hb_state[i]
            nmt_txt = {0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL", 0x04: "STOPPED"}.get(nmt, str(nmt))
            parts.append(f"node {spec.node_id} {s.value}" + ("" if self._fresh[i] else f" (no TPDO; NMT {nmt_txt})"))
        return "; ".join(parts)

    def _on_transition(self, state: Lifecycle) -> None:
        if state in (Lifecycle.RESETTING, Lifecycle.ENABLING):
            # a drive that fell to PRE-OPERATIONAL (0x1029) takes no RPDO: start it again (one frame, no SDO)
            for i, node in enumerate(self.nodes):
                if self._hb_state[i] not in (None, NMT_OPERATIONAL):
                    try:
                        node.nmt.send_command(0x01)
                    except (can.CanError, OSError) as err:
                        log.warning("node %d: NMT start failed: %s", node.id, err)
        elif state is Lifecycle.INACTIVE:
            self._emcy_last = [0] * len(self.nodes)  # a fault after this one names its own EMCY
            self._hb_lost_reported = [False] * len(self.nodes)
            self._fault_t0 = None
            self._escalated = False
        if state is Lifecycle.ENABLING:
            self._qs_since = [None] * len(self.nodes)
        if state is Lifecycle.RESETTING:
            self._reset_t0 = [None] * len(self.nodes)

    def _any_enabled(self) -> bool:
        return any(s is S.OPERATION_ENABLED for s in self._drive_states())

    # ================================================================ the group fault reaction
    def _fault_reaction(self, reason: str) -> None:
        self._fault_t0 = None
        self._escalated = False
        try:
            # a drive applies a synchronous RPDO at the next SYNC, which the loop's next read()
            # sends on its schedule (an extra SYNC here would break the drives' SYNC timing
            # checks); if the loop does not cycle again, the watchdog below escalates by SDO
            self._send_rpdos((CW_QUICK_STOP,) * 3, (0, 0, 0))
            self._watch_for_dead_loop()
            return
        except HalOperationError as err:
            log.error("fault reaction: quick-stop RPDOs could not be sent (%s); trying SDO, then NMT", err)
        self._escalate()

    def _watch_for_dead_loop(self) -> None:
        """Real time: when no read() follows the fault reaction within a few periods, the
        quick-stop RPDOs were never applied (no SYNC): escalate by SDO, then NMT, from a
        thread.  In lockstep no time passes without cycles (the drives' own supervision acts
        when the test lets time pass)."""
        if self.config.lockstep:
            return
        cycles = self._cycles
        wait = max(5 * self.config.period_s, 0.05)

        def check():
            if self._cycles == cycles and self._state is Lifecycle.FAULT and not self._escalated \
                    and self.network is not None:
                self._escalated = True
                log.error("fault reaction: no cycle within %.0f ms of the quick stop (the loop is not cycling); "
                          "escalating by SDO, then NMT", wait * 1e3)
                self._escalate()

        t = threading.Timer(wait, check)
        t.daemon = True
        t.start()

    def _escalate(self) -> None:
        """Quick stop by SDO; where that fails, NMT PRE-OPERATIONAL (the drive's 0x6007 reaction)."""
        for node in self.nodes:
            try:
                node.sdo.download(0x6040, 0, struct.pack("<H", CW_QUICK_STOP))
                continue
            except (SdoAbortedError, SdoCommunicationError, can.CanError, OSError) as err:
                log.error("node %d: quick stop by SDO failed: %s; sending NMT PRE-OPERATIONAL", node.id, err)
            try:
                node.nmt.send_command(0x80)
            except (can.CanError, OSError) as err:
                log.error("node %d: NMT PRE-OPERATIONAL failed too: %s (the drive's heartbeat consumer must stop it)",
                          node.id, err)

    def _fault_watch(self, now: float) -> None:
        if self._escalated:
            return
        if self._fault_t0 is None:
            self._fault_t0 = now
            return
        states, fresh = self._drive_states(), self._fresh
        unconfirmed = [spec.node_id for spec, s, f in zip(self.config.drives, states, fresh)
                       if s is S.OPERATION_ENABLED or not f]
        if now - self._fault_t0 > self.config.state_timeout_s and unconfirmed:
            self._escalated = True
            log.error("fault reaction: nodes %s do not confirm the stop %.3f s after the quick stop "
                      "(OPERATION ENABLED or no TPDO); escalating by SDO, then NMT", unconfirmed, now - self._fault_t0)
            if self.config.lockstep:
                self._escalate()
            else:  # SDO must not block the cycle
                threading.Thread(target=self._escalate, name="hal-fault-escalation", daemon=True).start()

    # ================================================================ the idle rate
    # Real drives with 0x1006 set treat missing SYNCs as a communication error in every CiA 402
    # state (REAL-DRIVES.md), so a loop that slows down while the drives are disabled first sets
    # 0x1006 = 0 on the drives that watch SYNC, and restores it at the full rate before any enable.
    # The heartbeat consumers (0x1016) stay on: read() sends the master heartbeat when due.
    IDLE_OK_STATES = (S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON)  # no torque, no fault

    def max_idle_period_s(self) -> Optional[float]:
        """The master heartbeat goes out from read(): at a cycle period P it leaves up to P late,
        so P may take half of the drives' slack (consumer time heartbeat_timeout_factor x the
        heartbeat period, minus one heartbeat period).  None in lockstep: the simulated clock
        runs only with the cycles, there is nothing to save."""
        if self.config.lockstep:
            return None
        c = self.config
        return max(0.0, (c.heartbeat_timeout_factor - 1.0) * c.master_heartbeat_ms * 1e-3 / 2.0)

    @property
    def at_idle_rate(self) -> bool:
        """True between enter_idle_rate() and leave_idle_rate() (0x1006 = 0 on the drives that watch SYNC)."""
        return bool(self._idle_sync)

    def enter_idle_rate(self) -> bool:
        """INACTIVE with every drive confirmed disabled (a fresh statusword, no torque, no fault):
        0x1006 = 0 on each drive that watches SYNC, the SDOs beside cycles at the full rate (SYNC
        keeps its schedule meanwhile: ``_cycle_with_tasks``).  True when done; False, with the drives as they were, when
        they are not all confirmed disabled, in lockstep, or a write failed."""
        if self.config.lockstep or self._state is not Lifecycle.INACTIVE or self.network is None or self._send_broken:
            return False
        if not (all(self._fresh) and all(s in self.IDLE_OK_STATES for s in self._drive_states())):
            return False
        # the drives that watch SYNC now (after a restore that failed on some, only the others)
        todo = [(i, rep["sync_period_us_raw"]) for i, rep in enumerate(self.commissioning)
                if rep.get("sync_period_us_raw") and i not in self._idle_sync]
        if not todo:
            self._bus_every = 5
            return True
        failed = []

        def clear(i, period_us):
            if failed:
                return
            try:
                self.nodes[i].sdo.download(0x1006, 0, struct.pack("<I", 0))
                self._idle_sync[i] = period_us
            except (SdoAbortedError, SdoCommunicationError, can.CanError, OSError) as err:
                failed.append(f"node {self.nodes[i].id}: clearing 0x1006 for the idle rate: {err}")

        if not self._cycle_with_tasks([functools.partial(clear, i, us) for i, us in todo]):
            failed.append("another thread kept the SDO channel busy")
        if failed or self._state is not Lifecycle.INACTIVE:
            log.warning("idle rate not entered: %s", "; ".join(failed) or f"the hardware is {self._state.value}")
            try:
                self.leave_idle_rate()
            except HalOperationError as err:
                log.error("%s", err)
            return False
        self._bus_every = 5
        log.info("idle rate: SYNC supervision (0x1006) off on nodes %s while every drive is disabled",
                 [self.nodes[i].id for i in self._idle_sync] or "none")
        return True

    def leave_idle_rate(self) -> None:
        """Back to the full rate before any enable: cycles at the full period first, then 0x1006
        = the period again on each drive that watched SYNC, each read back, the SDOs beside the
        cycles (``_cycle_with_tasks``); a drive rebooted since commissioning is not written.  Raises HalOperationError naming the drive when one could not be restored (its
        0x1006 stays 0: the loop faults rather than enable a drive that does not watch SYNC)."""
        self._bus_every = 100
        if not self._idle_sync:
            return
        errors = []
        tasks = []
        for i, period_us in sorted(self._idle_sync.items()):
            node = self.nodes[i]
            if i in self._rebooted:  # not on a drive at its defaults: nothing it watches is ours
                errors.append(f"node {node.id}: rebooted since commissioning (commissioning lost): 0x1006 not restored")
                continue

            def write(node=node, period_us=period_us):
                try:
                    node.sdo.download(0x1006, 0, struct.pack("<I", period_us))
                except (SdoAbortedError, SdoCommunicationError, can.CanError, OSError) as err:
                    errors.append(f"node {node.id}: restoring 0x1006 = {period_us} us: {err}")

            def check(i=i, node=node, period_us=period_us):
                try:
                    back = struct.unpack("<I", node.sdo.upload(0x1006, 0)[:4])[0]
                except (SdoAbortedError, SdoCommunicationError, can.CanError, OSError) as err:
                    errors.append(f"node {node.id}: reading 0x1006 back: {err}")
                    return
                if back == period_us:
                    del self._idle_sync[i]
                elif not any(e.startswith(f"node {node.id}:") for e in errors):
                    errors.append(f"node {node.id}: 0x1006 reads back {back} us, not {period_us} us")

            tasks += [write, check]
        if self.network is None or self.config.lockstep:
            raise HalOperationError("leaving the idle rate: the bus is closed")
        # (the first cycle at the full rate goes before the first write: the drive starts watching at once)
        if not self._cycle_with_tasks(tasks):
            errors.append("another thread kept the SDO channel busy")
        if errors or self._idle_sync:
            raise HalOperationError("leaving the idle rate: SYNC supervision not restored: " + "; ".join(errors))
        log.info("idle rate left: SYNC supervision (0x1006) restored")

    def _rebooted_nodes(self) -> list:
        return sorted(self.config.drives[i].node_id for i in self._rebooted)

    def _cycle_with_tasks(self, tasks) -> bool:
        """Real time: the SDO ``tasks`` run one after the other on a helper thread, each holding
        the SDO channel (``_sdo_lock``: another thread's transfer, a report, goes first), while
        this thread (the loop's) cycles read()/write() at the full period on the loop's clock,
        from one cycle before the first task until the period in which the last one ended.  So
        SYNC and the master heartbeat keep their schedule however long an SDO takes: a drive
        that answers late or not at all (canopen's timeout, one try) fails its task, never the
        drives' SYNC or heartbeat supervision (a drive whose 0x1006 was just restored watches
        SYNC at once).  False when another thread kept the SDO channel for longer than
        ``idle_sdo_busy_s``.  The readings are not the loop's (it does not step meanwhile); the
        events they collected are kept for the loop's next read (each once: a fault statusword
        shows it again anyway, a heartbeat loss or an EMCY only here)."""
        period = self.config.period_s
        offset = (self._last_now - self._last_mono) if self._last_now is not None and self._last_mono is not None else 0.0
        busy_s = self.config.idle_sdo_busy_s
        done = threading.Event()
        stop = threading.Event()  # this thread's read() or write() raised: no further SDO
        ok = [True]

        def worker():
            try:
                for task in tasks:
                    if stop.is_set():
                        ok[0] = False
                        return
                    if not self._sdo_lock.acquire(timeout=busy_s):
                        ok[0] = False
                        return
                    try:
                        task()
                    finally:
                        self._sdo_lock.release()
            except Exception:  # a task catches the SDO errors itself: anything else is a bug
                log.exception("idle rate: an SDO task failed")
                ok[0] = False
            finally:
                done.set()

        helper = None
        carry: list = []
        deadline = time.monotonic()
        try:
            while True:
                js = self.read(time.monotonic() + offset)
                for ev in js.events:
                    if ev not in carry:
                        carry.append(ev)
                self.write(ZERO_COMMAND)
                if helper is None:
                    helper = threading.Thread(target=worker, name="hal-idle-rate-sdo", daemon=True)
                    helper.start()
                deadline += period
                time.sleep(max(0.0, deadline - time.monotonic()))
                if done.is_set():
                    break
        except BaseException:
            stop.set()
            raise
        finally:
            if helper is not None:
                helper.join()
            self._events.extend(carry)
        return ok[0]

    def begin_enable(self) -> None:
        if self._rebooted:
            raise LifecycleError(f"begin_enable(): node(s) {self._rebooted_nodes()} rebooted since commissioning "
                                 "(commissioning lost): configure again")
        if self._idle_sync:
            raise LifecycleError("begin_enable() at the idle rate: the drives' SYNC supervision (0x1006) is off; "
                                 "leave_idle_rate() first")
        super().begin_enable()

    # ================================================================ shutdown
    def _cycle_period(self) -> tuple[float, bool]:
        return self.config.period_s, self.config.lockstep

    def _state_timeout_s(self) -> float:
        return self.config.state_timeout_s

    def _transition_timeout_s(self, state: Lifecycle) -> float:
        """DISABLING and RESETTING include the drives' own stop ramps (0x605C, 0x605E)."""
        if state in (Lifecycle.DISABLING, Lifecycle.RESETTING):
            return self.config.state_timeout_s + self.config.stop_timeout_s
        return self.config.state_timeout_s

    def _off_confirmed(self) -> bool:
        return all(self._fresh) and all(s in (S.SWITCH_ON_DISABLED, S.FAULT) for s in self._drive_states())

    def _disable_for_shutdown(self) -> bool:
        if self.network is None:
            return True
        if self._state in (Lifecycle.ACTIVE, Lifecycle.ENABLING, Lifecycle.DISABLING):
            try:
                self.deactivate()
            except HalOperationError as err:
                log.warning("shutdown: disable failed: %s", err)
                if self._send_broken:
                    return False
        self._final_disable = True
        try:
            self._cycle_until(self._off_confirmed, self.config.state_timeout_s + self.config.stop_settle_s, "shutdown")
        finally:
            self._final_disable = False
        if self._off_confirmed():
            self._end_sync_supervision()
            return True
        # no TPDOs (a drive in PRE-OPERATIONAL, say): ask each drive by SDO
        for spec, node in zip(self.config.drives, self.nodes):
            try:
                s = cia402.decode_status(self._up(node, 0x6041, 0, "<H", "statusword (0x6041)"))
            except HalInitError as err:
                log.error("shutdown: %s", err)
                return False
            if s not in (S.SWITCH_ON_DISABLED, S.FAULT):
                log.error("shutdown: node %d (%s) still shows %s", spec.node_id, spec.name, s.value)
                return False
        self._end_sync_supervision()
        return True

    def _end_sync_supervision(self) -> None:
        """The drives are confirmed off: before SYNC stops for good, 0x1006 = 0 on every drive
        that watches SYNC (else it reports a SYNC loss, 0x8700, and faults once the master is
        gone).  SYNC keeps its schedule meanwhile: in real time the SDOs go beside the cycles
        (``_cycle_with_tasks``: a slow drive's SDO does not stop the SYNC the others still watch),
        in lockstep one SDO write per cycle."""
        todo = [i for i, rep in enumerate(self.commissioning) if rep.get("sync_period_us_raw")]
        if not todo or self._send_broken:
            return
        def clear(i: int) -> None:
            node = self.nodes[i]
            try:
                node.sdo.download(0x1006, 0, struct.pack("<I", 0))
                self.commissioning[i]["sync_period_us_raw"] = 0
            except (SdoAbortedError, SdoCommunicationError, can.CanError, OSError) as err:
                log.warning("node %d: clearing 0x1006 (SYNC supervision): %s", node.id, err)

        if not self.config.lockstep and self.network is not None:
            try:
                if not self._cycle_with_tasks([functools.partial(clear, i) for i in todo]):
                    log.warning("shutdown: another thread kept the SDO channel busy: 0x1006 left on some drives")
            except HalOperationError as err:
                log.warning("shutdown: %s", err)
            return

        def done() -> bool:
            if todo:
                clear(todo.pop(0))
            return not todo

        try:
            self._cycle_until(done, self.config.state_timeout_s, "ending SYNC supervision")
        except HalOperationError as err:
            log.warning("shutdown: %s", err)

    def _shutdown(self, confirmed_off: bool) -> None:
        self.keepalive_between_runs(False)
        if self.network is not None:
            if confirmed_off:
                def clear(node):
                    try:  # an orderly goodbye: the drives stop watching us instead of faulting
                        node.sdo.download(0x1016, 1, struct.pack("<I", 0))
                    except (SdoAbortedError, SdoCommunicationError, can.CanError, OSError) as err:
                        log.warning("node %d: clearing 0x1016: %s", node.id, err)

                tasks = [functools.partial(clear, node) for node in self.nodes]
                cycled = False
                if not self.config.lockstep and not self._send_broken:
                    # in real time beside the cycles: the master heartbeat goes on while slow drives
                    # answer (serial SDOs paused it for their total time, near the consumer's)
                    try:
                        cycled = self._cycle_with_tasks(tasks)
                    except HalOperationError as err:
                        log.warning("shutdown: %s", err)
                if not cycled:
                    for task in tasks:
                        task()
                try:
                    for node in self.nodes:
                        node.nmt.send_command(0x80)  # PRE-OPERATIONAL: no more PDOs
                except (can.CanError, OSError):
                    pass
            else:
                log.error("shutdown: heartbeat consumers (0x1016) left on and NMT left OPERATIONAL: "
                          "the drives react to the silent master as 0x6007 says")
            try:
                self.network.disconnect()
            except Exception as err:
                log.debug("disconnect: %s", err)
            self.network = None

    def stop_heartbeat(self) -> None:
        """Silence the master heartbeat (tests of the drives' consumer)."""
        self._hb_silent = True
        self.keepalive_between_runs(False)

    def keepalive_between_runs(self, enabled: bool = True) -> None:
        """Between runs (no loop cycling), send the master heartbeat from a thread, but only
        while the lifecycle is INACTIVE and no drive's last statusword shows it enabled; in
        every other state the thread sends nothing (the loop's read() must prove it is
        alive).  A no-op in lockstep (the simulated clock does not run between cycles)."""
        if not enabled:
            if self._keepalive is not None:
                self._keepalive_stop.set()
                if self._keepalive is not threading.current_thread():
                    self._keepalive.join(1.0)
                self._keepalive = None
            return
        if self.config.lockstep or self._keepalive is not None:
            return
        self._keepalive_stop = threading.Event()
        stop = self._keepalive_stop
        period = self.config.master_heartbeat_ms * 1e-3

        def run():
            while not stop.wait(period):
                if self._state is not Lifecycle.INACTIVE or self._hb_silent or self.network is None:
                    continue
                if any(s in cia402.TORQUE_STATES or s is S.QUICK_STOP_ACTIVE for s in self._drive_states()):
                    continue
                try:
                    with self.network.send_lock:
                        self.network.bus.send(self._hb_msg)
                except (can.CanError, OSError, AttributeError) as err:
                    log.warning("keep-alive heartbeat: %s", err)

        self._keepalive = threading.Thread(target=run, name="hal-keepalive", daemon=True)
        self._keepalive.start()

    # ================================================================ info
    def _sdo_state(self, node) -> str:
        return cia402.decode_status(self._up(node, 0x6041, 0, "<H", "statusword (0x6041)")).value

    def describe(self) -> list[dict]:
        out = []
        for i, (spec, node) in enumerate(zip(self.config.drives, self.nodes)):
            try:
                state = self._sdo_state(node)
                counts = self._up(node, 0x6064, 0, "<i", "position actual (0x6064)")
                mode = self._up(node, 0x6061, 0, "<b", "mode display (0x6061)")
            except HalInitError as err:
                state, counts, mode = f"error: {err}", None, None
            modes = self.supported_modes[i]
            names = [n for b, n in ((7, "csp"), (8, "csv"), (9, "cst"), (0, "pp"), (2, "pv"), (3, "tq")) if modes >> b & 1]
            hb = self._hb_last[i]
            out.append({
                "name": spec.name,
                "node_id": spec.node_id,
                "identity": {k: f"0x{v:08X}" for k, v in self.identity[i].items()},
                "state": state,
                "mode_display": mode,
                "supported_modes": names,
                "supported_modes_word": f"0x{modes:08X}",
                "position_counts": counts,
                "position_rad": spec.units.counts_to_rad(counts) if counts is not None else None,
                "heartbeat_age_ms": None if hb is None else round(
                    ((self._now if self.config.lockstep else time.monotonic()) - hb) * 1e3, 1),
                "nmt_state": self._hb_state[i],
            })
        return out

    def drives_report(self) -> list[dict]:
        """Per drive: the CiA 402 state read back (SDO; the last TPDO when SDO fails) and
        every EMCY code received since configure() or clear_emcy_log() (hex strings)."""
        out = []
        for i, spec in enumerate(self.config.drives):
            source = "sdo"
            try:
                if self.network is None or i >= len(self.nodes):
                    raise HalInitError("not connected")
                state = self._sdo_state(self.nodes[i])
            except HalInitError:
                state, source = cia402.decode_status(self._values[i][self._isw]).value, "last tpdo"
            found = self.found_at_start[i]
            out.append({"node_id": spec.node_id, "name": spec.name, "state": state, "state_source": source,
                        "emcy": [f"0x{c:04X}" for c in self.emcy_log[i]],
                        "found_at_start": {k: found[k] for k in ("state", "error_code", "meaning", "error_history_newest",
                                                                  "stopped_at_start", "waited",
                                                                  "message") if found.get(k) is not None} or None})
        return out

    def clear_emcy_log(self) -> None:
        for lst in self.emcy_log:
            lst.clear()

    def commissioning_report(self) -> list[dict]:
        """Per drive, plain dicts: every object written with the value read back, the PDOs
        disabled, the TPDOs expected per SYNC, objects missing (see commission.py)."""
        return [{k: v for k, v in rep.items() if not k.endswith("_raw")} for rep in self.commissioning]


__all__ = ["CanopenHardware", "CanopenConfig", "DriveSpec", "Reactions"]
