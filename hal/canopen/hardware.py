"""The CANopen master for three CiA 402 drives in cyclic synchronous torque mode.

canopen does the acyclic work (NMT, SDO, heartbeat, EMCY) over any python-can bus; the
cyclic SYNC / RPDO / TPDO frames are raw python-can messages packed with the layout in
:mod:`rpmctl_hal.canopen.pdo` (the simulator shares it).  Blocking steps (boot, SDO, the CiA 402
walk) live in configure() and activate(); read() and write() never do SDO.
"""

from __future__ import annotations

import collections
import logging
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Optional

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from .. import cia402
from ..base import Hardware
from ..errors import DriveFault, HalInitError, HalOperationError
from ..types import HalEvent, HalEventKind, JointCommand, JointState
from ..units import JointUnits
from . import pdo

log = logging.getLogger(__name__)

NAN = float("nan")
CST_MODE = 10
CST_SUPPORTED_BIT = 1 << 9


@dataclass(frozen=True)
class DriveSpec:
    node_id: int
    name: str
    units: JointUnits
    max_torque_permille: int = 3000


@dataclass(frozen=True)
class CanopenConfig:
    drives: tuple[DriveSpec, DriveSpec, DriveSpec]
    eds: str
    period_s: float
    bus_kwargs: dict = field(default_factory=dict)  # empty: python-can's config file / env
    lockstep: bool = False
    master_node_id: int = 127
    master_heartbeat_ms: int = 50
    drive_heartbeat_ms: int = 50
    heartbeat_timeout_factor: float = 3.0
    boot_timeout_s: float = 3.0
    sdo_timeout_s: float = 0.5
    tpdo_fields: tuple[str, ...] = pdo.DEFAULT_TPDO_FIELDS
    tpdo_wait_fraction: float = 0.5
    lockstep_timeout_s: float = 0.25
    state_timeout_s: float = 0.5


class _ErrorFrames(can.Listener):
    """python-can error frames (canopen drops them) -> HAL events."""

    def __init__(self, sink):
        self._sink = sink

    def on_message_received(self, msg: can.Message) -> None:
        if not msg.is_error_frame:
            return
        cid = msg.arbitration_id
        data1 = msg.data[1] if len(msg.data) > 1 else 0
        if cid & 0x040:
            text = "bus off"
        elif data1 & 0x30:
            text = "error passive"
        elif data1 & 0x0C:
            text = "error warning"
        else:
            text = f"error frame 0x{cid:03X}"
        self._sink(HalEvent(HalEventKind.BUS_ERROR, None, cid, text))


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
        self._cond = threading.Condition()
        self._seq = 0
        self._arrived_seq = [-1] * n
        self._values = [(0,) * len(self._tpdo.fields) for _ in range(n)]
        self._hb_last = [None] * n
        self._hb_state = [None] * n
        self._hb_lost_reported = [False] * n
        self._boot = [threading.Event() for _ in range(n)]
        self._events: collections.deque[HalEvent] = collections.deque(maxlen=256)
        self._master_hb = None
        self.identity: list[dict] = [{} for _ in range(n)]
        self.supported_modes = [0] * n
        self._cmd_cw = cia402.controlword(cia402.Command.ENABLE_OPERATION)
        self._cycles = 0
        self._now = 0.0  # the loop's clock at the last read()
        self._hb_next = 0.0
        self._hb_silent = False
        self._hb_msg = can.Message(arbitration_id=pdo.HEARTBEAT_BASE + config.master_node_id, data=bytes([0x05]),
                                   is_extended_id=False)
        # the cyclic frames, built once and refilled every cycle (no allocation per cycle)
        self._sync_msg = can.Message(arbitration_id=pdo.SYNC_COB_ID, data=b"", is_extended_id=False)
        self._rpdo_msgs = [can.Message(arbitration_id=pdo.RPDO1_BASE + d.node_id, data=bytes(4), is_extended_id=False)
                           for d in config.drives]

    # ================================================================ configure
    def _configure(self) -> None:
        cfg = self.config
        net = canopen.Network(self._bus)
        net.NOTIFIER_CYCLE = 0.1  # the notifier's recv timeout: bounds how long disconnect() waits
        net.listeners.append(_ErrorFrames(self._events.append))
        try:
            net.connect(**({} if self._bus is not None else cfg.bus_kwargs))
        except (can.CanError, OSError, ValueError, ImportError) as err:
            raise HalInitError(f"cannot open the CAN bus {cfg.bus_kwargs or '(python-can configuration)'}: {err}", step="bus") from err
        if hasattr(net.bus, "attach"):  # the lockstep loopback delivers in the sender's thread
            net.bus.attach(net.listeners)
        self.network = net
        for i, spec in enumerate(cfg.drives):
            node = canopen.RemoteNode(spec.node_id, canopen.import_od(cfg.eds, spec.node_id))
            net.add_node(node)
            node.sdo.RESPONSE_TIMEOUT = cfg.sdo_timeout_s
            node.sdo.MAX_RETRIES = 1
            net.subscribe(pdo.HEARTBEAT_BASE + spec.node_id, self._make_hb_cb(i))
            net.subscribe(pdo.TPDO1_BASE + spec.node_id, self._make_tpdo_cb(i))
            node.emcy.add_callback(self._make_emcy_cb(spec.node_id))
            self.nodes.append(node)

        # NMT: reset every node and wait for its boot-up message
        for i, node in enumerate(self.nodes):
            self._boot[i].clear()
            node.nmt.send_command(0x81)
        deadline = time.monotonic() + cfg.boot_timeout_s
        for i, spec in enumerate(cfg.drives):
            if not self._boot[i].wait(max(0.0, deadline - time.monotonic())):
                raise HalInitError(f"no boot-up message within {cfg.boot_timeout_s} s of NMT reset", spec.node_id, "NMT boot")

        for i, (spec, node) in enumerate(zip(cfg.drives, self.nodes)):
            self._configure_drive(i, spec, node)

        # our heartbeat, which every drive now watches: read() sends it on the loop's clock;
        # in real time a wall-clock thread as well, for the pauses between runs
        if not cfg.lockstep:
            self._master_hb = net.send_periodic(
                pdo.HEARTBEAT_BASE + cfg.master_node_id, [0x05], cfg.master_heartbeat_ms / 1000.0
            )
        else:
            with net.send_lock:
                net.bus.send(self._hb_msg)
        for i, node in enumerate(self.nodes):
            node.nmt.send_command(0x01)  # OPERATIONAL
        deadline = time.monotonic() + cfg.boot_timeout_s
        for i, spec in enumerate(cfg.drives):
            while self._hb_state[i] != 0x05:
                if time.monotonic() > deadline:
                    raise HalInitError(
                        f"heartbeat does not show OPERATIONAL (state {self._hb_state[i]}) within {cfg.boot_timeout_s} s",
                        spec.node_id, "NMT start")
                time.sleep(0.002)
        log.info("CANopen: %d drives operational", len(self.nodes))

    def _sdo(self, node, step: str, fn, *args):
        try:
            return fn(*args)
        except SdoAbortedError as err:
            raise HalInitError(f"SDO abort 0x{err.code:08X} ({err})", node.id, step) from err
        except (SdoCommunicationError, can.CanError) as err:
            raise HalInitError(f"SDO failed: {err}", node.id, step) from err

    def _up(self, node, index, sub, fmt, step):
        data = self._sdo(node, step, node.sdo.upload, index, sub)
        return struct.unpack(fmt, data[: struct.calcsize(fmt)])[0]

    def _down(self, node, index, sub, fmt, value, step):
        self._sdo(node, step, node.sdo.download, index, sub, struct.pack(fmt, value))

    def _configure_drive(self, i: int, spec: DriveSpec, node) -> None:
        cfg = self.config
        ident = {}
        for sub, key in ((1, "vendor_id"), (2, "product_code"), (3, "revision"), (4, "serial")):
            ident[key] = self._up(node, 0x1018, sub, "<I", "identity (0x1018)")
        self.identity[i] = ident
        modes = self._up(node, 0x6502, 0, "<I", "supported modes (0x6502)")
        self.supported_modes[i] = modes
        if not modes & CST_SUPPORTED_BIT:
            raise HalInitError(
                f"drive does not support cyclic synchronous torque: 0x6502 = 0x{modes:08X}, bit 9 clear",
                node.id, "supported modes (0x6502)")
        rated = self._up(node, 0x6076, 0, "<I", "motor rated torque (0x6076)")
        want = spec.units.motor_rated_torque_mnm
        if abs(rated - want) > 0.01 * want:
            raise HalInitError(
                f"0x6076 motor rated torque is {rated} mN*m but the profile says {want:g} mN*m: torque units "
                "would be wrong; fix drives.motor_rated_torque_mnm", node.id, "motor rated torque (0x6076)")
        self._down(node, 0x6072, 0, "<H", spec.max_torque_permille, "max torque (0x6072)")

        # PDO mapping from the shared table: disable, map, set synchronous, enable
        step = "PDO mapping"
        for comm, mapping, cob, layout in (
            (pdo.RPDO1_COMM, pdo.RPDO1_MAP, pdo.RPDO1_BASE + node.id, pdo.PdoLayout(pdo.RPDO_FIELDS)),
            (pdo.TPDO1_COMM, pdo.TPDO1_MAP, pdo.TPDO1_BASE + node.id, self._tpdo),
        ):
            self._down(node, comm, 1, "<I", cob | pdo.PDO_DISABLED, step)
            self._down(node, mapping, 0, "<B", 0, step)
            for k, entry in enumerate(layout.mappings, start=1):
                self._down(node, mapping, k, "<I", entry, step)
            self._down(node, mapping, 0, "<B", len(layout.mappings), step)
            self._down(node, comm, 2, "<B", pdo.SYNCHRONOUS, step)
            self._down(node, comm, 1, "<I", cob, step)

        # heartbeats both ways
        consumer_ms = int(round(cfg.master_heartbeat_ms * cfg.heartbeat_timeout_factor))
        self._down(node, 0x1017, 0, "<H", cfg.drive_heartbeat_ms, "heartbeat producer (0x1017)")
        self._down(node, 0x1016, 1, "<I", (cfg.master_node_id << 16) | consumer_ms, "heartbeat consumer (0x1016)")

        # cyclic synchronous torque, verified on the display (never trust a setter)
        self._down(node, 0x6071, 0, "<h", 0, "target torque (0x6071)")
        self._down(node, 0x6060, 0, "<b", CST_MODE, "mode of operation (0x6060)")
        deadline = time.monotonic() + cfg.state_timeout_s
        while True:
            shown = self._up(node, 0x6061, 0, "<b", "mode display (0x6061)")
            if shown == CST_MODE:
                break
            if time.monotonic() > deadline:
                raise HalInitError(f"0x6061 shows mode {shown}, not {CST_MODE} (cyclic synchronous torque)",
                                   node.id, "mode of operation (0x6060)")
            time.sleep(0.005)
        # a first position, so that read() before the first TPDO is not garbage
        counts = self._up(node, 0x6064, 0, "<i", "position actual (0x6064)")
        sw = self._up(node, 0x6041, 0, "<H", "statusword (0x6041)")
        with self._cond:
            vals = list(self._values[i])
            vals[self._idx["position_actual"]] = counts
            vals[self._idx["statusword"]] = sw
            self._values[i] = tuple(vals)  # always tuples: read() copies nothing

    # ================================================================ callbacks
    def _make_hb_cb(self, i: int):
        def cb(can_id, data, timestamp):
            state = data[0] & 0x7F
            self._hb_last[i] = self._now if self.config.lockstep else time.monotonic()
            self._hb_state[i] = state
            if state == 0:
                self._boot[i].set()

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
                                             f"TPDO of {len(data)} bytes, expected {self._tpdo.size}"))
                return
            with cond:
                values[i] = v
                arrived[i] = self._seq
                cond.notify_all()

        return cb

    def _make_emcy_cb(self, node_id: int):
        def cb(err):
            if err.code & 0xFF00 == 0:
                return  # error reset
            fault = DriveFault(node_id, err.code)  # node, CiA 402 error code and its meaning
            self._events.append(HalEvent(HalEventKind.DRIVE_FAULT, node_id, fault.code, fault.meaning))

        return cb

    # ================================================================ cyclic
    def _read(self, now: float) -> JointState:
        cfg = self.config
        net = self.network
        self._now = now
        with self._cond:
            self._seq += 1
            seq = self._seq
        try:
            with net.send_lock:
                # the loop sends our heartbeat itself (on its own clock), so that a delayed
                # heartbeat thread cannot make the drives fault while the loop is cycling; in
                # real time the thread covers the pauses between runs
                if not self._hb_silent and now >= self._hb_next:
                    self._hb_next = now + cfg.master_heartbeat_ms / 1000.0
                    net.bus.send(self._hb_msg)
                net.bus.send(self._sync_msg)
        except can.CanError as err:
            raise HalOperationError(f"sending SYNC failed: {err}") from err
        timeout = cfg.lockstep_timeout_s if cfg.lockstep else cfg.tpdo_wait_fraction * cfg.period_s
        arrived = self._arrived_seq
        with self._cond:
            if not (arrived[0] == seq and arrived[1] == seq and arrived[2] == seq):
                self._cond.wait_for(lambda: arrived[0] == seq and arrived[1] == seq and arrived[2] == seq, timeout)
            vals = list(self._values)  # the callback replaces whole tuples
            fresh = (arrived[0] == seq, arrived[1] == seq, arrived[2] == seq)
        self._cycles += 1
        idx = self._idx
        ip, isw = idx["position_actual"], idx["statusword"]
        iv, it = idx.get("velocity_actual"), idx.get("torque_actual")
        pos, vel, tq, cnt, sw = [], [], [], [], []
        for spec, v in zip(cfg.drives, vals):
            u = spec.units
            c = v[ip]
            cnt.append(c)
            pos.append(u.counts_to_rad(c))
            sw.append(v[isw])
            vel.append(u.velocity_to_rad_s(v[iv]) if iv is not None else NAN)
            tq.append(u.permille_to_nm(v[it]) if it is not None else NAN)
        events = self._collect_events(sw)
        return JointState(now, tuple(pos), tuple(vel), tuple(tq), tuple(cnt), tuple(sw), fresh, events)

    def _collect_events(self, sw) -> tuple:
        ev = []
        while self._events:
            ev.append(self._events.popleft())
        mono = self._now if self.config.lockstep else time.monotonic()
        limit = self.config.drive_heartbeat_ms * self.config.heartbeat_timeout_factor / 1000.0
        for i, spec in enumerate(self.config.drives):
            last = self._hb_last[i]
            if last is not None and mono - last > limit:
                if not self._hb_lost_reported[i]:
                    self._hb_lost_reported[i] = True
                    ev.append(HalEvent(HalEventKind.HEARTBEAT_LOST, spec.node_id, 0x8130,
                                       f"no heartbeat for {(mono - last) * 1e3:.0f} ms (limit {limit * 1e3:.0f} ms)"))
            else:
                self._hb_lost_reported[i] = False
            if cia402.decode_status(sw[i]) is cia402.State.FAULT:
                ev.append(HalEvent(HalEventKind.DRIVE_FAULT, spec.node_id, 0, "statusword shows FAULT"))
        if self._cycles % 100 == 0 and self.network is not None:
            try:
                state = self.network.bus.state
            except (NotImplementedError, AttributeError, can.CanError):
                state = can.BusState.ACTIVE
            if state is not can.BusState.ACTIVE:
                ev.append(HalEvent(HalEventKind.BUS_ERROR, None, 0, f"bus state {state.name}"))
        return tuple(ev)

    def _send_rpdos(self, cw: int, torques_permille) -> None:
        net = self.network
        pack = self._rpdo_struct.pack
        with net.send_lock:
            for msg, p in zip(self._rpdo_msgs, torques_permille):
                msg.data = pack(cw, p)
                net.bus.send(msg)

    def _write(self, command: JointCommand) -> None:
        d = self.config.drives
        t = command.torque
        try:
            self._send_rpdos(self._cmd_cw, (d[0].units.nm_to_permille(t[0]), d[1].units.nm_to_permille(t[1]),
                                            d[2].units.nm_to_permille(t[2])))
        except can.CanError as err:
            raise HalOperationError(f"sending RPDOs failed: {err}") from err

    def _quick_stop(self) -> None:
        try:
            self._send_rpdos(cia402.controlword(cia402.Command.QUICK_STOP), (0, 0, 0))
        except can.CanError as err:
            log.error("quick stop RPDOs could not be sent: %s", err)

    # ================================================================ CiA 402 walks
    def _state_of(self, node) -> cia402.State:
        return cia402.decode_status(self._up(node, 0x6041, 0, "<H", "statusword (0x6041)"))

    def _walk(self, node, target: cia402.State) -> None:
        cfg = self.config
        state = self._state_of(node)
        if state is cia402.State.FAULT_REACTION_ACTIVE:
            time.sleep(cfg.state_timeout_s)
            state = self._state_of(node)
        for cmd in cia402.path(state, target):
            step = f"CiA 402 {cmd.value}"
            if cmd is cia402.Command.FAULT_RESET:
                self._down(node, 0x6040, 0, "<H", 0x0000, step)  # bit 7 low, then the rising edge
            self._down(node, 0x6040, 0, "<H", cia402.controlword(cmd), step)
            expected = next((t.target for t in cia402.TRANSITIONS if t.source is state and t.command is cmd),
                            cia402.State.SWITCH_ON_DISABLED)
            deadline = time.monotonic() + cfg.state_timeout_s
            while True:
                state = self._state_of(node)
                if state is expected:
                    break
                if time.monotonic() > deadline:
                    raise HalInitError(f"expected {expected.value}, drive shows {state.value}", node.id, step)
                time.sleep(0.002)

    def _activate(self) -> None:
        for node in self.nodes:
            self._down(node, 0x6071, 0, "<h", 0, "target torque (0x6071)")
        try:
            for node in self.nodes:
                self._walk(node, cia402.State.OPERATION_ENABLED)
        except HalInitError:
            self._disable_all()
            raise
        self._send_rpdos(self._cmd_cw, (0, 0, 0))  # zero torque until the loop writes

    def _disable_all(self) -> None:
        try:
            self._send_rpdos(cia402.controlword(cia402.Command.SHUTDOWN), (0, 0, 0))
        except can.CanError:
            pass
        for node in self.nodes:
            try:
                self._down(node, 0x6040, 0, "<H", cia402.controlword(cia402.Command.DISABLE_VOLTAGE), "CiA 402 disable voltage")
            except HalInitError as err:
                log.warning("%s", err)

    def _deactivate(self) -> None:
        self._disable_all()
        deadline = time.monotonic() + self.config.state_timeout_s
        for node in self.nodes:
            while True:
                try:
                    state = self._state_of(node)
                except HalInitError as err:
                    log.warning("%s", err)
                    break
                if state in (cia402.State.SWITCH_ON_DISABLED, cia402.State.FAULT):
                    break
                if time.monotonic() > deadline:
                    raise HalOperationError(f"node {node.id}: still {state.value} after disable voltage")
                time.sleep(0.002)

    def _reset(self) -> None:
        deadline = time.monotonic() + self.config.state_timeout_s + 0.5
        for node in self.nodes:
            while self._state_of(node) is cia402.State.QUICK_STOP_ACTIVE and time.monotonic() < deadline:
                time.sleep(0.005)
            self._walk(node, cia402.State.SWITCH_ON_DISABLED)
        self._hb_lost_reported = [False] * len(self.nodes)
        self._events.clear()

    def _shutdown(self) -> None:
        if self._master_hb is not None:
            try:
                self._master_hb.stop()
            except Exception as err:  # best effort at the end
                log.debug("stopping heartbeat: %s", err)
            self._master_hb = None
        if self.network is not None:
            for node in self.nodes:
                try:  # an orderly goodbye: the drives stop watching us instead of faulting
                    node.sdo.download(0x1016, 1, struct.pack("<I", 0))
                except (SdoAbortedError, SdoCommunicationError, can.CanError) as err:
                    log.debug("node %d: clearing 0x1016: %s", node.id, err)
            try:
                for node in self.nodes:
                    node.nmt.send_command(0x80)  # PRE-OPERATIONAL: no more PDOs
            except can.CanError:
                pass
            try:
                self.network.disconnect()
            except Exception as err:
                log.debug("disconnect: %s", err)
            self.network = None

    def stop_heartbeat(self) -> None:
        """Silence the master heartbeat (tests of the drives' consumer)."""
        self._hb_silent = True
        if self._master_hb is not None:
            self._master_hb.stop()
            self._master_hb = None

    # ================================================================ info
    def describe(self) -> list[dict]:
        out = []
        for i, (spec, node) in enumerate(zip(self.config.drives, self.nodes)):
            try:
                state = self._state_of(node).value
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
