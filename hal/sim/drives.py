"""Three simulated CiA 402 servo drives on a python-can bus, over the robot's physics.

Each drive is a canopen ``LocalNode`` over the same EDS the master loads: NMT (boot-up,
reset, start), SDO (the whole object dictionary, with live values for the statusword,
position, torque, mode display), heartbeat production (0x1017) and consumption (0x1016:
the drive faults with EMCY 0x8130 when the master falls silent), EMCY.  The cyclic
frames are raw: on SYNC the simulator applies the latched torques, advances the shared
physics and sends each drive's TPDO packed with the mapping the master wrote by SDO.

Two clocks: ``lockstep`` advances the physics by exactly one period per SYNC, so a run
is deterministic; ``realtime`` advances it by the wall time since the previous SYNC.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import can
import canopen
import numpy as np
from canopen.sdo import SdoAbortedError

from .. import cia402
from ..canopen import pdo
from ..units import JointUnits
from .faults import FaultEvent, FaultScript
from .physics import PhysicsError, RobotPhysics

log = logging.getLogger(__name__)

State = cia402.State
CST_MODE = 10
SUPPORTED_MODES = {8: 1 << 7, 9: 1 << 8, CST_MODE: 1 << 9}  # csp, csv, cst
SUPPORTED_MODES_WORD = sum(SUPPORTED_MODES.values())


@dataclass(frozen=True)
class SimDriveSpec:
    node_id: int
    units: JointUnits
    max_torque_permille: int = 3000


@dataclass(frozen=True)
class SimSettings:
    period_s: float
    clock: str = "lockstep"  # or "realtime"
    encoder_bias_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    encoder_noise_rad: float = 0.0
    seed: int = 1
    vendor_id: int = 0x05A1
    product_code: int = 0x402
    revision: int = 1
    quick_stop_time_s: float = 0.1
    quick_stop_damping_nm_s: float = 30.0
    watchdog_period_s: float = 0.005

    def __post_init__(self):
        if self.clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock must be 'lockstep' or 'realtime', got {self.clock!r}")


@dataclass
class _Drive:
    spec: SimDriveSpec
    node: canopen.LocalNode
    index: int
    state: State = State.SWITCH_ON_DISABLED
    controlword: int = 0
    mode: int = 0
    target_permille: int = 0
    max_permille: int = 3000
    error_code: int = 0
    counts: int = 0
    velocity_counts: int = 0
    torque_permille: int = 0
    tpdo: Optional[struct.Struct] = None
    tpdo_fields: tuple[str, ...] = ()
    rpdo: Optional[struct.Struct] = None
    rpdo_fields: tuple[str, ...] = ()
    tpdo_cob: int = 0
    tpdo_msg: Optional[can.Message] = None
    consumer_node: int = 0
    consumer_time_s: float = 0.0
    last_master_hb: Optional[float] = None
    quick_stop_until: float = 0.0
    drop_tpdo: int = 0
    glitch_rad: float = 0.0
    torque_cap_permille: Optional[int] = None
    history: list = field(default_factory=list)  # (sim time, state) transitions, for tests
    hb_period_s: float = 0.0  # lockstep: heartbeats produced on the simulated clock
    hb_next: float = 0.0
    hb_silenced: bool = False

    @property
    def nmt_state(self) -> str:
        return self.node.nmt.state


class SimulatedDrives:
    """The robot on the wire.  ``start()`` boots the three nodes; ``stop()`` leaves."""

    def __init__(
        self,
        drives: tuple[SimDriveSpec, SimDriveSpec, SimDriveSpec],
        physics: RobotPhysics,
        settings: SimSettings,
        eds: str | Path,
        bus: Optional[can.BusABC] = None,
        bus_kwargs: Optional[dict] = None,
        faults: Optional[FaultScript] = None,
    ):
        self.settings = settings
        self.physics = physics
        self.faults = faults or FaultScript()
        self._bus_kwargs = dict(bus_kwargs or {"interface": "virtual", "channel": "rpmctl"})
        self._bus = bus
        self._eds = str(eds)
        self._specs = drives
        self._lock = threading.RLock()
        self._rng = np.random.default_rng(settings.seed)
        self.network: Optional[canopen.Network] = None
        self.drives: list[_Drive] = []
        self.cycle = 0
        self.sim_time = 0.0
        self._last_sync_wall: Optional[float] = None
        self._watchdog: Optional[threading.Thread] = None
        self._stopping = threading.Event()
        self.truth = (0.0, physics.x, physics.y, 0.0, 0.0)
        self.mechanical_fault: Optional[str] = None
        self.on_cycle: Optional[Callable[[int], None]] = None

    # ------------------------------------------------------------- set-up
    def start(self) -> "SimulatedDrives":
        net = canopen.Network(self._bus)
        net.NOTIFIER_CYCLE = 0.1  # the notifier's recv timeout: bounds how long disconnect() waits
        net.connect(**({} if self._bus is not None else self._bus_kwargs))
        if hasattr(net.bus, "attach"):  # the lockstep loopback delivers in the sender's thread
            net.bus.attach(net.listeners)
        self.network = net
        for i, spec in enumerate(self._specs):
            node = canopen.LocalNode(spec.node_id, canopen.import_od(self._eds, spec.node_id))
            net.add_node(node)
            d = _Drive(spec=spec, node=node, index=i, max_permille=spec.max_torque_permille)
            self._factory_defaults(d)
            node.add_read_callback(self._make_read_cb(d))
            node.add_write_callback(self._make_write_cb(d))
            net.subscribe(pdo.RPDO1_BASE + spec.node_id, self._make_rpdo_cb(d))
            self.drives.append(d)
        net.subscribe(pdo.NMT_COB_ID, self._on_nmt)
        net.subscribe(pdo.SYNC_COB_ID, self._on_sync)
        self._sample_encoders()
        for d in self.drives:
            self._boot(d)
        if not self.lockstep:  # in lockstep the consumer is checked on every SYNC instead
            self._watchdog = threading.Thread(target=self._watch, name="sim-heartbeat-consumer", daemon=True)
            self._watchdog.start()
        return self

    @property
    def lockstep(self) -> bool:
        return self.settings.clock == "lockstep"

    def _clock(self) -> float:
        """Heartbeat time: the simulated clock in lockstep (deterministic, and no thread can
        starve), the wall clock in real time."""
        return self.sim_time if self.lockstep else time.monotonic()

    def stop(self) -> None:
        self._stopping.set()
        if self._watchdog is not None:
            self._watchdog.join(1.0)
        if self.network is not None:
            for d in self.drives:
                d.node.nmt.stop_heartbeat()
            try:
                self.network.disconnect()
            except Exception as err:  # leaving anyway
                log.debug("sim disconnect: %s", err)
            self.network = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def _factory_defaults(self, d: _Drive) -> None:
        node, s = d.node, self.settings
        # identity and the motor's rated torque are properties of the device: they survive a reset
        keep = {i: node.data_store[i] for i in (0x1018, 0x6076) if i in node.data_store}
        node.data_store.clear()
        node.data_store.update(keep)
        put = node.set_data
        if 0x1018 not in keep:
            put(0x1018, 1, struct.pack("<I", s.vendor_id))
            put(0x1018, 2, struct.pack("<I", s.product_code))
            put(0x1018, 3, struct.pack("<I", s.revision))
            put(0x1018, 4, struct.pack("<I", 0x1000 + d.spec.node_id))
        if 0x6076 not in keep:
            put(0x6076, 0, struct.pack("<I", int(round(d.spec.units.motor_rated_torque_mnm))))
        put(0x6072, 0, struct.pack("<H", d.spec.max_torque_permille))
        d.state = State.SWITCH_ON_DISABLED
        d.controlword = 0
        d.mode = 0
        d.target_permille = 0
        d.max_permille = d.spec.max_torque_permille
        d.error_code = 0
        d.tpdo = d.rpdo = None
        d.consumer_time_s = 0.0
        d.last_master_hb = None
        d.hb_period_s = 0.0

    def _boot(self, d: _Drive) -> None:
        d.node.nmt.send_command(129)  # INITIALISING: sends the boot-up message
        d.node.nmt.send_command(128)  # automatically to PRE-OPERATIONAL

    # ------------------------------------------------------------- object dictionary
    def _make_read_cb(self, d: _Drive):
        def cb(index, subindex, od):
            if index == 0x6041:
                return self._statusword(d)
            if index == 0x6061:
                return d.mode
            if index == 0x6060:
                return d.mode
            if index == 0x6064:
                return d.counts
            if index == 0x606C:
                return d.velocity_counts
            if index == 0x6077:
                return d.torque_permille
            if index == 0x603F:
                return d.error_code
            if index == 0x1001:
                return 0x01 if d.state in (State.FAULT, State.FAULT_REACTION_ACTIVE) else 0
            if index == 0x6502:
                return SUPPORTED_MODES_WORD
            if index == 0x6040:
                return d.controlword
            if index == 0x6071:
                return d.target_permille
            return None

        return cb

    def _make_write_cb(self, d: _Drive):
        def cb(index, subindex, od, data):
            with self._lock:
                if index == 0x6040:
                    self._controlword(d, struct.unpack("<H", data)[0])
                elif index == 0x6060:
                    mode = struct.unpack("<b", data)[0]
                    if mode not in SUPPORTED_MODES:
                        raise SdoAbortedError(0x06090030)  # value range exceeded
                    d.mode = mode
                elif index == 0x6071:
                    d.target_permille = struct.unpack("<h", data)[0]
                elif index == 0x6072:
                    d.max_permille = struct.unpack("<H", data)[0]
                elif index == 0x1017:
                    ms = struct.unpack("<H", data)[0]
                    if self.lockstep:
                        # LocalNode starts a wall-clock thread for this (NmtSlave.on_write ran
                        # first); in lockstep the SYNC handler produces the heartbeats instead
                        d.node.nmt.stop_heartbeat()
                        d.hb_period_s = ms / 1000.0
                        d.hb_next = self.sim_time
                elif index == 0x1016 and subindex == 1:
                    v = struct.unpack("<I", data)[0]
                    d.consumer_node = (v >> 16) & 0x7F
                    d.consumer_time_s = (v & 0xFFFF) / 1000.0
                    d.last_master_hb = None
                    if d.consumer_node:
                        self.network.subscribe(pdo.HEARTBEAT_BASE + d.consumer_node, self._on_master_heartbeat)
                elif index in (pdo.TPDO1_MAP, pdo.RPDO1_MAP, pdo.TPDO1_COMM, pdo.RPDO1_COMM):
                    if d.nmt_state == "OPERATIONAL":
                        raise SdoAbortedError(0x08000022)  # not in the present device state
                    d.tpdo = d.rpdo = None  # rebuilt on NMT start

        return cb

    def _read_mapping(self, d: _Drive, comm: int, mapping: int):
        get = d.node.get_data
        cob = struct.unpack("<I", get(comm, 1))[0]
        n = get(mapping, 0)[0]
        entries = [struct.unpack("<I", get(mapping, k))[0] for k in range(1, n + 1)]
        layout = pdo.PdoLayout.from_mappings(entries)
        return cob, layout

    def _start_pdos(self, d: _Drive) -> None:
        tcob, tl = self._read_mapping(d, pdo.TPDO1_COMM, pdo.TPDO1_MAP)
        rcob, rl = self._read_mapping(d, pdo.RPDO1_COMM, pdo.RPDO1_MAP)
        d.tpdo = tl.struct if not tcob & pdo.PDO_DISABLED and tl.fields else None
        d.tpdo_fields = tl.fields
        d.tpdo_cob = tcob & 0x7FF
        d.tpdo_msg = can.Message(arbitration_id=d.tpdo_cob, data=bytes(tl.size), is_extended_id=False)
        d.rpdo = rl.struct if not rcob & pdo.PDO_DISABLED and rl.fields else None
        d.rpdo_fields = rl.fields

    # ------------------------------------------------------------- CiA 402 (drive side)
    def _statusword(self, d: _Drive) -> int:
        return cia402.encode_status(d.state)

    def _set_state(self, d: _Drive, new: State) -> None:
        if new is not d.state:
            d.history.append((self.sim_time, new))
            if new is State.QUICK_STOP_ACTIVE:
                d.quick_stop_until = self.sim_time + self.settings.quick_stop_time_s
            d.state = new

    def _controlword(self, d: _Drive, cw: int) -> None:
        prev = d.controlword
        d.controlword = cw
        new = cia402.next_state(d.state, cw, prev)
        if new is State.SWITCH_ON_DISABLED and d.state is State.FAULT:
            d.error_code = 0
            d.node.emcy.reset()
        self._set_state(d, new)

    def fault(self, d: _Drive, code: int, register: int = 0x01) -> None:
        """Drive-side fault: EMCY, FAULT, torque off."""
        with self._lock:
            if d.state is State.FAULT:
                return
            d.error_code = code
            self._set_state(d, State.FAULT)
            d.target_permille = 0
            if self.network is not None:
                d.node.emcy.send(code, register)

    def _applied_torque(self, d: _Drive, joint_velocity: float) -> tuple[float, int]:
        u = d.spec.units
        if d.state is State.OPERATION_ENABLED and d.mode == CST_MODE:
            cap = d.max_permille if d.torque_cap_permille is None else min(d.max_permille, d.torque_cap_permille)
            p = max(-cap, min(cap, d.target_permille))
            return u.permille_to_nm(p), p
        if d.state is State.QUICK_STOP_ACTIVE:
            tau = -self.settings.quick_stop_damping_nm_s * joint_velocity
            cap = d.max_permille * u.nm_per_permille
            tau = max(-cap, min(cap, tau))
            return tau, u.nm_to_permille(tau)
        return 0.0, 0

    # ------------------------------------------------------------- bus callbacks
    def _on_nmt(self, can_id, data, timestamp):
        cmd, node_id = data[0], data[1]
        announce = []
        for d in self.drives:
            if node_id not in (0, d.spec.node_id):
                continue
            with self._lock:
                if cmd in (129, 130):
                    d.node.nmt.stop_heartbeat()
                    self._factory_defaults(d)
                    self._boot(d)
                elif cmd == 1:
                    try:
                        self._start_pdos(d)
                    except (ValueError, KeyError, SdoAbortedError) as err:
                        log.warning("node %d: bad PDO mapping: %s", d.spec.node_id, err)
                        self.fault(d, 0x8210)  # PDO not processed due to length error
                elif cmd in (2, 128):
                    if d.state is State.OPERATION_ENABLED:
                        self._set_state(d, State.QUICK_STOP_ACTIVE)
                if self.lockstep and d.hb_period_s > 0 and cmd not in (129, 130):
                    announce.append(d)
        # in lockstep heartbeats follow the simulated clock; a state change is announced at once
        for d in announce:
            self.network.send_message(pdo.HEARTBEAT_BASE + d.spec.node_id, bytes([d.node.nmt._state]))

    def _on_master_heartbeat(self, can_id, data, timestamp):
        now = self._clock()
        node_id = can_id - pdo.HEARTBEAT_BASE
        for d in self.drives:
            if d.consumer_node == node_id and d.consumer_time_s > 0:
                d.last_master_hb = now

    def _make_rpdo_cb(self, d: _Drive):
        def cb(can_id, data, timestamp):
            if d.rpdo is None or d.nmt_state != "OPERATIONAL":
                return
            try:
                values = d.rpdo.unpack(bytes(data))
            except struct.error:
                return
            with self._lock:
                for name, v in zip(d.rpdo_fields, values):
                    if name == "target_torque":
                        d.target_permille = v
                    elif name == "controlword":
                        if v != d.controlword:
                            self._controlword(d, v)

        return cb

    def _on_sync(self, can_id, data, timestamp):
        if can_id != pdo.SYNC_COB_ID:
            return
        with self._lock:
            self.cycle += 1
            s = self.settings
            if s.clock == "lockstep":
                dt = s.period_s
            else:
                now = time.monotonic()
                dt = s.period_s if self._last_sync_wall is None else min(now - self._last_sync_wall, 20 * s.period_s)
                self._last_sync_wall = now
            for ev in self.faults.due(self.cycle, self.sim_time):
                self._inject(ev)
            w = self.physics.joint_velocities() if any(d.state is State.QUICK_STOP_ACTIVE for d in self.drives) else (0.0, 0.0, 0.0)
            taus = []
            for d in self.drives:
                tau, p = self._applied_torque(d, w[d.index])
                d.torque_permille = p
                taus.append(tau)
            if self.mechanical_fault is None:
                n = max(1, int(math.ceil(dt / s.period_s - 1e-9)))
                try:
                    for _ in range(n):
                        self.physics.step(taus, dt / n)
                except PhysicsError as err:
                    self.mechanical_fault = str(err)
                    for d in self.drives:
                        self.fault(d, 0x8612)
            self.sim_time += dt
            for d in self.drives:
                if d.state is State.QUICK_STOP_ACTIVE and self.sim_time >= d.quick_stop_until:
                    self._set_state(d, State.SWITCH_ON_DISABLED)
            self._sample_encoders()
            frames = []
            if self.lockstep:
                self._check_consumers(self.sim_time)
                for d in self.drives:
                    if d.hb_period_s > 0 and not d.hb_silenced and self.sim_time >= d.hb_next - 1e-12:
                        d.hb_next += d.hb_period_s
                        frames.append(can.Message(arbitration_id=pdo.HEARTBEAT_BASE + d.spec.node_id,
                                                  data=bytes([d.node.nmt._state]), is_extended_id=False))
            for d in self.drives:
                if d.tpdo is None or d.nmt_state != "OPERATIONAL":
                    continue
                if d.drop_tpdo > 0:
                    d.drop_tpdo -= 1
                    continue
                msg = d.tpdo_msg
                msg.data = self._pack_tpdo(d)
                frames.append(msg)
            net = self.network
        with net.send_lock:
            for msg in frames:
                net.bus.send(msg)
        if self.on_cycle is not None:
            self.on_cycle(self.cycle)

    def _pack_tpdo(self, d: _Drive) -> bytes:
        vals = []
        for name in d.tpdo_fields:
            if name == "statusword":
                vals.append(self._statusword(d))
            elif name == "position_actual":
                vals.append(d.counts)
            elif name == "velocity_actual":
                vals.append(d.velocity_counts)
            elif name == "torque_actual":
                vals.append(d.torque_permille)
            else:
                vals.append(0)
        return d.tpdo.pack(*vals)

    def _sample_encoders(self) -> None:
        th = self.physics.joint_angles()
        w = self.physics.joint_velocities() if self.mechanical_fault is None else (0.0, 0.0, 0.0)
        noise = self.settings.encoder_noise_rad
        bias = self.settings.encoder_bias_rad
        eps = self._rng.normal(0.0, noise, 3) if noise > 0 else (0.0, 0.0, 0.0)
        for d in self.drives:
            i = d.index
            q = th[i] - bias[i] + eps[i] + d.glitch_rad
            u = d.spec.units
            c = u.rad_to_counts(q)
            d.counts = max(-(2**31), min(2**31 - 1, c))
            d.velocity_counts = int(round(u.direction * w[i] * u.counts_per_rad))
        p = self.physics
        self.truth = (self.sim_time, p.x, p.y, p.vx, p.vy)

    # ------------------------------------------------------------- faults
    def _inject(self, ev: FaultEvent) -> None:
        if ev.host_side:
            return  # the master's side does these (the HAL, the runner)
        targets = [d for d in self.drives if ev.node in (None, d.spec.node_id)]
        log.info("sim: injecting %s at cycle %d", ev.kind, self.cycle)
        for d in targets:
            if ev.kind == "drive_fault":
                self.fault(d, ev.code or 0x2310)
            elif ev.kind == "heartbeat_loss":
                d.node.nmt.stop_heartbeat()
                d.hb_silenced = True
            elif ev.kind == "drop_tpdo":
                d.drop_tpdo = ev.count
            elif ev.kind == "encoder_glitch":
                d.glitch_rad = ev.value
            elif ev.kind == "torque_limit":
                d.torque_cap_permille = int(ev.value)
        if ev.kind == "bus_error":
            # an error frame as a controller reports it (CAN_ERR_CRTL / CAN_ERR_BUSOFF)
            err_id = 0x040 if ev.code == 0x40 else 0x004
            msg = can.Message(arbitration_id=err_id, is_error_frame=True, data=bytes([0, ev.code & 0xFF, 0, 0, 0, 0, 0, 0]))
            self.network.bus.send(msg)

    def _watch(self) -> None:
        while not self._stopping.wait(self.settings.watchdog_period_s):
            self._check_consumers(time.monotonic())

    def _check_consumers(self, now: float) -> None:
        """Each drive's heartbeat consumer (0x1016): fault with 0x8130 when the master is silent."""
        for d in self.drives:
            if d.consumer_time_s <= 0 or d.last_master_hb is None:
                continue
            if now - d.last_master_hb > d.consumer_time_s and d.state is not State.FAULT:
                log.warning("node %d: master heartbeat lost (%.0f ms)", d.spec.node_id, d.consumer_time_s * 1e3)
                self.fault(d, 0x8130, register=0x11)
                d.last_master_hb = None

    # ------------------------------------------------------------- views
    def states(self) -> tuple[State, State, State]:
        return tuple(d.state for d in self.drives)
