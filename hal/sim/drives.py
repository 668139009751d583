"""Three simulated CiA 402 servo drives on a python-can bus, over the robot's physics.

Each drive is a real drive model, not the master's mirror: a canopen ``LocalNode`` over
its *own* EDS (the drive model: which objects exist, the factory defaults, the default
PDO set) and its own parameters from the simulated build (units, gear, counts, direction,
zero offset, 0x6076).  It behaves as REAL-DRIVES.md says a drive does:

- boot: PRE-OPERATIONAL with the default PDO set valid; on NMT START every valid TPDO
  sends (synchronous ones every n-th SYNC, event-driven ones when their data changes);
- CiA 301 remap rules with the real SDO abort codes (entries only while the PDO is invalid
  and sub0 = 0; mappable objects only; at most 64 bits; sub0 never beyond the entries
  written; a valid PDO's COB-ID cannot change; TPDO COB-ID bit 30 = 0 refused when the
  model supports no RTR);
- a synchronous RPDO is applied at the next SYNC, an event-driven one at once;
- heartbeat consumer (0x1016), SYNC supervision (0x1006 > 0, where the model has it), NMT
  leaving OPERATIONAL while enabled: EMCY, then 0x1029 (NMT reaction) and 0x6007 (abort
  connection: nothing / fault / disable voltage / quick stop);
- quick stop per 0x605A (ramp, then SWITCH ON DISABLED or stay in QUICK STOP ACTIVE; 0 = off
  at once), disable operation 0x605C and shutdown 0x605B (slow down first when 1), fault
  reaction 0x605E (FAULT REACTION ACTIVE with a ramp, or power off at once);
- FAULT is left only on a rising edge of controlword bit 7, once the cause is gone.

Two clocks: ``lockstep`` advances the physics by exactly one period per SYNC (a run is
deterministic; :meth:`SimulatedDrives.advance` lets time pass without SYNC, as a stalled
master would); ``realtime`` advances it by the wall time since the previous SYNC, with a
watchdog thread for the consumers.
"""

from __future__ import annotations

import functools
import logging
import math
import operator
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
from ..base import mid_period_delay
from ..canopen import pdo
from ..canopen.commission import import_od_cached
from ..units import JointUnits
from .faults import FaultEvent, FaultScript
from .physics import PhysicsError, RobotPhysics

log = logging.getLogger(__name__)

State = cia402.State
CST_MODE = 10
SUPPORTED_MODES = {8: 1 << 7, 9: 1 << 8, CST_MODE: 1 << 9}  # csp, csv, cst
SUPPORTED_MODES_WORD = sum(SUPPORTED_MODES.values())

# SDO abort codes (CiA 301)
ABORT_UNSUPPORTED = 0x06010000  # unsupported access to an object
ABORT_NO_OBJECT = 0x06020000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042  # the number and length of the objects would exceed the PDO length
ABORT_PARAM_INCOMPATIBLE = 0x06040043  # general parameter incompatibility
ABORT_VALUE_RANGE = 0x06090030  # value range of parameter exceeded
ABORT_VALUE_TOO_HIGH = 0x06090031
ABORT_VALUE_TOO_LOW = 0x06090032
ABORT_NO_SUBINDEX = 0x06090011
ABORT_DEVICE_STATE = 0x08000022
EMCY_HEARTBEAT = 0x8130
EMCY_SYNC = 0x8700  # vendor-specific "sync controller" communication error
EMCY_PDO_LENGTH = 0x8210  # PDO not processed due to length error (shorter than its mapping)
EMCY_PDO_LENGTH_EXCEEDED = 0x8220  # PDO length exceeded (longer: the mapped bytes are used)
EMCY_COMMUNICATION = 0x8100  # NMT left OPERATIONAL while enabled
COMM_ERROR_REGISTER = 0x11  # generic + communication

NMT_OPERATIONAL, NMT_PRE_OPERATIONAL, NMT_STOPPED = "OPERATIONAL", "PRE-OPERATIONAL", "STOPPED"
NMT_OPERATIONAL_CODE = 5  # canopen's NmtBase._state in OPERATIONAL (what .state spells "OPERATIONAL")
# where a TPDO field's value lives on _Drive (statusword: "sw", set just before packing); others send 0
TPDO_ATTRIBUTES = {"statusword": "sw", "position_actual": "counts", "velocity_actual": "velocity_counts",
                   "torque_actual": "torque_permille", "mode_display": "mode"}
NOISE_BLOCK = 1024  # encoder noise drawn this many SYNCs at a time (the same stream: see _next_noise)
POWER_ENABLED = (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)
# properties of the device, or parameters its installer stored (0x1010): they survive a reset
DEVICE_OBJECTS = (0x1018, 0x6076, 0x608F, 0x6091, 0x6092, 0x607E)


@dataclass(frozen=True)
class SimDriveSpec:
    """One drive as built (from the simulated build, never from the master's profile)."""

    node_id: int
    units: JointUnits
    eds: str = ""  # the drive model's EDS
    max_torque_permille: int = 3000
    quick_stop_time_s: float = 0.1
    quick_stop_damping_nm_s: float = 30.0
    sync_loss_periods: float = 2.0  # the SYNC window: 0x1006 x this (real drives: ~1.5-2 periods)
    fault_reset_min_s: float = 0.0  # bit 7 must stay high this long before the drive takes the reset
    sync_base_us: int = 125  # 0x1006 must be a multiple of this (the drive's base cycle), up to 100 ms
    feed_constant: Optional[tuple[int, int]] = None  # 0x6092 (feed, shaft revs) at power-on; None: units = increments
    rtr_supported: Optional[bool] = None  # None: from the EDS (defaults without bit 30 mean RTR allowed)
    knows_gear: bool = True  # 0x6091 shows the mechanical gear (else 1:1)
    polarity: int = 0  # 0x607E as stored at power-on
    # 0x60B2 as stored at power-on (a vendor tool's gravity compensation, say): CiA 402 adds it to
    # 0x6071 in the torque modes, so a master that leaves it has a torque it never asked for
    torque_offset_permille: int = 0
    emcy_cob_id: Optional[int] = None  # 0x1014 as stored (None: 0x80 + node id; bit 31 set: no EMCY sent)
    sync_cob_id: int = 0x80  # 0x1005 as stored: the SYNC the drive consumes


def watch_wait(now: float, last_sync: Optional[float], period_s: float, poll_s: float) -> float:
    """How long the real-time supervision thread sleeps: a poll, stretched to the middle of a
    SYNC period while SYNCs come (at most a period more).  The master's cycle follows each
    SYNC (its read, compute and write); in one process with it, this thread's turn at the GIL
    there would land in the middle of the master's compute.  (Whether it shows in the loop's
    compute p99 at 1 kHz was not measurable here beside the machine's own noise: 117-173 us with
    this thread waking every 50 ms instead, 87-127 us with it aligned, three runs each.)"""
    if last_sync is None or not period_s > 0:
        return poll_s
    return mid_period_delay(now, last_sync, period_s, poll_s)


@dataclass(frozen=True)
class SimSettings:
    period_s: float
    clock: str = "lockstep"  # or "realtime"
    encoder_bias_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    encoder_noise_rad: float = 0.0
    seed: int = 1
    vendor_id: int = 0x05A1
    product_code: Optional[int] = None  # None: the EDS's
    revision: int = 1
    watchdog_period_s: float = 0.005

    def __post_init__(self):
        if self.clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock must be 'lockstep' or 'realtime', got {self.clock!r}")


@dataclass
class _Pdo:
    number: int  # 0-based
    cob: int
    layout: pdo.PdoLayout
    struct: struct.Struct
    transmission: int
    msg: Optional[can.Message] = None
    last: Optional[bytes] = None
    counter: int = 0
    get: Optional[Callable] = None  # TPDO: the drive's values in field order (see TPDO_ATTRIBUTES)
    cw_torque: bool = False  # RPDO: exactly (controlword, target torque), the master's layout

    def __post_init__(self):
        self.pack = self.struct.pack
        self.unpack = self.struct.unpack
        names = tuple(TPDO_ATTRIBUTES.get(n, "zero") for n in self.layout.fields)
        if len(names) > 1:
            self.get = operator.attrgetter(*names)
        elif names:
            one = operator.attrgetter(names[0])
            self.get = lambda d: (one(d),)
        else:
            self.get = lambda d: ()
        self.cw_torque = self.layout.fields == ("controlword", "target_torque")


@dataclass
class _Drive:
    spec: SimDriveSpec
    node: canopen.LocalNode
    index: int
    n_rpdo: int = 0
    n_tpdo: int = 0
    state: State = State.SWITCH_ON_DISABLED
    controlword: int = 0
    mode: int = 0
    target_permille: int = 0
    offset_permille: int = 0  # 0x60B2 torque offset: added to the target torque
    max_permille: int = 3000
    error_code: int = 0
    counts: int = 0
    velocity_counts: int = 0
    torque_permille: int = 0
    polarity: int = 0
    rpdos: dict = field(default_factory=dict)  # cob -> _Pdo
    tpdos: list = field(default_factory=list)
    rx_latched: list = field(default_factory=list)  # synchronous RPDO data for the next SYNC
    # per mapping object: the entries written since its sub0 was last set to 0 (CiA 301: sub0
    # may then count only those); absent: no remap since boot (the factory entries stand)
    map_written: dict = field(default_factory=dict)
    nmt_prev: str = "INITIALISING"
    consumer_node: int = 0
    consumer_time_s: float = 0.0
    last_master_hb: Optional[float] = None
    hb_lost: bool = False
    last_sync: Optional[float] = None
    sync_lost: bool = False
    fault_causes: set = field(default_factory=set)  # "heartbeat", "sync", "mechanical": FAULT stays while one lasts
    brake_until: Optional[float] = None  # braking on the drive's own ramp until then
    after_brake: Optional[State] = None
    drop_tpdo: int = 0
    glitch_rad: float = 0.0
    torque_cap_permille: Optional[int] = None
    history: list = field(default_factory=list)  # (sim time, state) transitions, for tests
    hb_period_s: float = 0.0  # lockstep: heartbeats produced on the simulated clock
    hb_next: float = 0.0
    hb_silenced: bool = False
    emcy_sent: list = field(default_factory=list)  # codes, for tests
    sync_period_us: int = 0  # 0x1006 as written (0: SYNC not supervised)
    warning: bool = False  # statusword bit 7 (a warning EMCY was sent)
    sync_deaf: bool = False  # its 0x1005 names an identifier other than the master's SYNC (0x080)
    rpdo_length_error: int = 0  # the EMCY code of an RPDO length error going on (0: none)
    emcy_on: bool = True  # 0x1014 bit 31 clear: the drive sends its EMCYs (on node.emcy.cob_id)
    sync_window_us: int = 0  # 0x1007 (real time only: lockstep has no time between SYNC and RPDO)
    rpdos_dropped: int = 0
    reset_high_since: Optional[float] = None
    pos_factor: float = 1.0  # 0x6064 units per internal increment (0x608F, 0x6091, 0x6092)
    rtr_supported: bool = False
    # the cyclic code's copies of fixed things (set once in start(); the spec's units are frozen)
    nmt: Optional[object] = None  # node.nmt (canopen keeps the one object for the node's life)
    direction: int = 1
    position_sign: int = 1
    counts_per_rad: float = 1.0
    zero_offset_counts: int = 0
    nm_per_permille: float = 0.0
    hb_msg: Optional[can.Message] = None  # the heartbeat frame, reused (sent synchronously)
    sw: int = 0  # statusword as last packed into a TPDO
    sw_state: Optional[State] = None  # the state sw_base is for
    sw_base: int = 0  # cia402.encode_status(sw_state)
    zero: int = 0  # the value of a mapped field the simulator does not model

    @property
    def nmt_state(self) -> str:
        return self.node.nmt.state

    @property
    def rpdo_fields(self) -> tuple[str, ...]:
        """The fields of RPDO1 (for tests)."""
        for p in self.rpdos.values():
            if p.number == 0:
                return p.layout.fields
        return ()

    def option(self, index: int, default: int = 0) -> int:
        if index not in self.node.object_dictionary:
            return default
        return struct.unpack("<h", self.node.get_data(index, 0))[0]


class SimulatedDrives:
    """The robot on the wire.  ``start()`` boots the three nodes; ``stop()`` leaves."""

    def __init__(
        self,
        drives: tuple[SimDriveSpec, SimDriveSpec, SimDriveSpec],
        physics: RobotPhysics,
        settings: SimSettings,
        eds: str | Path | None = None,
        bus: Optional[can.BusABC] = None,
        bus_kwargs: Optional[dict] = None,
        faults: Optional[FaultScript] = None,
    ):
        self.settings = settings
        self.physics = physics
        self.faults = faults or FaultScript()
        # the clock an event's "@1.5s" is read on: by default the simulated time (from the first
        # SYNC); a master in the same process that stamps its log on its own loop clock sets
        # that clock here, so "@1.5s" is the same instant for both sides (see rpmctl.jobs)
        self.fault_clock: Optional[Callable[[], float]] = None
        self._bus_kwargs = dict(bus_kwargs or {"interface": "virtual", "channel": "rpmctl"})
        self._bus = bus
        self._default_eds = str(eds) if eds is not None else None
        self._specs = drives
        self._lock = threading.RLock()
        self._rng = np.random.default_rng(settings.seed)
        self._noise: list = []  # drawn ahead (NOISE_BLOCK SYNCs); consumed from the end
        self._lockstep = settings.clock == "lockstep"
        self._timers = False  # a drive may be braking on its own ramp (set by _brake)
        self._hb_due = -math.inf  # no heartbeat is due before this (recomputed by _heartbeats)
        self.network: Optional[canopen.Network] = None
        self.drives: list[_Drive] = []
        self.cycle = 0
        self.sim_time = 0.0
        self.sync_count = 0
        self._last_sync_wall: Optional[float] = None
        self._watchdog: Optional[threading.Thread] = None
        self._stopping = threading.Event()
        self.truth = (0.0, physics.x, physics.y, 0.0, 0.0)
        self.mechanical_fault: Optional[str] = None
        self.on_cycle: Optional[Callable[[int], None]] = None
        self.frames_after_sync: list[int] = []  # TPDOs sent by the last SYNC, per drive (tests)

    # ------------------------------------------------------------- set-up
    def start(self) -> "SimulatedDrives":
        net = canopen.Network(self._bus)
        net.NOTIFIER_CYCLE = 0.1  # the notifier's recv timeout: bounds how long disconnect() waits
        net.connect(**({} if self._bus is not None else self._bus_kwargs))
        if hasattr(net.bus, "attach"):  # the lockstep loopback delivers in the sender's thread
            net.bus.attach(net.listeners, net.notifier)
        self.network = net
        for i, spec in enumerate(self._specs):
            eds = spec.eds or self._default_eds
            if not eds:
                raise ValueError(f"simulated drive node {spec.node_id}: no EDS (drive model) given")
            node = canopen.LocalNode(spec.node_id, import_od_cached(str(eds), spec.node_id))
            net.add_node(node)
            # CiA 301: a node in NMT STOPPED answers no SDO (canopen's LocalNode would, in every state)
            net.unsubscribe(node.sdo.rx_cobid, node.sdo.on_request)
            net.subscribe(node.sdo.rx_cobid, self._sdo_unless_stopped(node))
            u = spec.units
            d = _Drive(spec=spec, node=node, index=i, max_permille=spec.max_torque_permille, nmt=node.nmt,
                       direction=u.direction, position_sign=u.position_sign, counts_per_rad=u.counts_per_rad,
                       zero_offset_counts=u.zero_offset_counts, nm_per_permille=u.nm_per_permille,
                       hb_msg=can.Message(arbitration_id=pdo.HEARTBEAT_BASE + spec.node_id, data=b"\x00",
                                          is_extended_id=False))
            d.n_rpdo = sum(1 for k in range(512) if 0x1400 + k in node.object_dictionary)
            d.n_tpdo = sum(1 for k in range(512) if 0x1800 + k in node.object_dictionary)
            if spec.rtr_supported is None:
                d.rtr_supported = not all(
                    node.object_dictionary[0x1800 + k][1].default & 0x40000000 for k in range(d.n_tpdo)
                    if 0x1800 + k in node.object_dictionary)
            else:
                d.rtr_supported = spec.rtr_supported
            self._factory_defaults(d)
            node.add_read_callback(self._make_read_cb(d))
            node.add_write_callback(self._make_write_cb(d))
            self.drives.append(d)
        net.subscribe(pdo.NMT_COB_ID, self._on_nmt)
        net.subscribe(pdo.SYNC_COB_ID, self._on_sync)
        self._sample_encoders()
        for d in self.drives:
            self._boot(d)
        if not self.lockstep:  # in lockstep the consumer is checked on every SYNC / advance() instead
            self._watchdog = threading.Thread(target=self._watch, name="sim-supervision", daemon=True)
            self._watchdog.start()
        return self

    @property
    def lockstep(self) -> bool:
        return self._lockstep

    def _clock(self) -> float:
        """Supervision time: the simulated clock in lockstep (deterministic, and no thread can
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

    def _factory_defaults(self, d: _Drive, communication_only: bool = False) -> None:
        node, s, spec = d.node, self.settings, d.spec
        d.map_written = {}  # the PDO mappings are the factory's again
        if communication_only:  # NMT reset communication: 0x1000-0x1FFF only
            for i in [i for i in node.data_store if 0x1000 <= i < 0x2000 and i != 0x1018]:
                del node.data_store[i]
            self._stored_emcy_cob(d)
            self._stored_sync_cob(d)
        else:
            keep = {i: node.data_store[i] for i in DEVICE_OBJECTS if i in node.data_store}
            node.data_store.clear()
            node.data_store.update(keep)
            od = node.object_dictionary
            put = node.set_data
            if 0x1018 not in keep:
                put(0x1018, 1, struct.pack("<I", s.vendor_id))
                if s.product_code is not None:
                    put(0x1018, 2, struct.pack("<I", s.product_code))
                put(0x1018, 3, struct.pack("<I", s.revision))
                put(0x1018, 4, struct.pack("<I", 0x1000 + spec.node_id))
            if 0x6076 not in keep:
                node.data_store.setdefault(0x6076, {})[0] = struct.pack("<I", int(round(spec.units.motor_rated_torque_mnm)))
            if 0x608F in od and 0x608F not in keep:
                node.data_store.setdefault(0x608F, {})[1] = struct.pack("<I", spec.units.counts_per_rev)
                node.data_store[0x608F][2] = struct.pack("<I", 1)
            if 0x6091 in od and 0x6091 not in keep:
                g = spec.units.gear_ratio if spec.knows_gear else 1
                num, den = (int(round(g)), 1) if abs(g - round(g)) < 1e-9 else (int(round(g * 1000)), 1000)
                node.data_store.setdefault(0x6091, {})[1] = struct.pack("<I", num)
                node.data_store[0x6091][2] = struct.pack("<I", den)
            if 0x6092 in od and 0x6092 not in keep:
                if spec.feed_constant is not None:
                    feed, fsh = spec.feed_constant
                else:  # as installed: one position unit = one encoder increment (factor 1)
                    g = struct.unpack("<I", node.get_data(0x6091, 1))[0] / struct.unpack("<I", node.get_data(0x6091, 2))[0] \
                        if 0x6091 in od else 1.0
                    feed, fsh = int(round(spec.units.counts_per_rev * g)), 1
                node.data_store.setdefault(0x6092, {})[1] = struct.pack("<I", feed)
                node.data_store[0x6092][2] = struct.pack("<I", fsh)
            if 0x607E in od and 0x607E not in keep:
                node.data_store.setdefault(0x607E, {})[0] = bytes([spec.polarity & 0xFF])
            node.data_store.setdefault(0x6072, {})[0] = struct.pack("<H", spec.max_torque_permille)  # as built
            d.offset_permille = spec.torque_offset_permille if 0x60B2 in od else 0
            if 0x60B2 in od:
                node.data_store.setdefault(0x60B2, {})[0] = struct.pack("<h", d.offset_permille)
            self._stored_emcy_cob(d)
            self._stored_sync_cob(d)
            d.state = State.SWITCH_ON_DISABLED
            d.controlword = 0
            d.mode = 0
            d.target_permille = 0
            d.max_permille = spec.max_torque_permille
            d.error_code = 0
            d.polarity = node.data_store.get(0x607E, {}).get(0, b"\x00")[0]
            d.fault_causes = set()
            d.brake_until = None
            d.after_brake = None
            d.warning = False
            self._update_factor(d)
        d.rpdos, d.tpdos, d.rx_latched = {}, [], []
        d.rpdo_length_error = 0  # (the error status goes with the communication reset)
        d.consumer_node = 0
        d.consumer_time_s = 0.0
        d.last_master_hb = None
        d.hb_lost = False
        d.last_sync = None
        d.sync_lost = False
        d.hb_period_s = 0.0
        self._hb_due = -math.inf
        d.sync_period_us = 0
        d.sync_window_us = struct.unpack("<I", node.get_data(0x1007, 0))[0] if 0x1007 in node.object_dictionary else 0

    def _update_factor(self, d: _Drive) -> None:
        """CiA 402 factor group: 0x6064 = internal increments x feed (0x6092 per shaft rev) /
        (increments per motor rev (0x608F) x motor revs per shaft rev (0x6091)).  Without 0x6092
        the drive does not scale (a unit is an increment)."""
        od, get = d.node.object_dictionary, d.node.get_data
        if 0x6092 not in od:
            d.pos_factor = 1.0
            return

        def ratio(index, default):
            if index not in od:
                return default
            a, b = struct.unpack("<I", get(index, 1))[0], struct.unpack("<I", get(index, 2))[0]
            return a / b if b else float("nan")

        per_motor_rev = ratio(0x608F, float(d.spec.units.counts_per_rev))
        d.pos_factor = ratio(0x6092, per_motor_rev) / (per_motor_rev * ratio(0x6091, 1.0))

    def _boot(self, d: _Drive) -> None:
        d.node.nmt.send_command(129)  # INITIALISING: sends the boot-up message
        d.node.nmt.send_command(128)  # automatically to PRE-OPERATIONAL
        d.nmt_prev = d.nmt_state

    # ------------------------------------------------------------- object dictionary
    def _check_sub(self, d: _Drive, index: int, subindex: int) -> None:
        """A real drive has only the sub-indices its EDS lists (canopen's arrays answer any)."""
        obj = d.node.object_dictionary.get(index) if hasattr(d.node.object_dictionary, "get") else None
        if obj is None:
            return  # canopen answers 0x06020000 itself
        if isinstance(obj, canopen.objectdictionary.ODVariable):
            if subindex != 0:
                raise SdoAbortedError(ABORT_NO_SUBINDEX)
        elif subindex not in obj.subindices:
            raise SdoAbortedError(ABORT_NO_SUBINDEX)

    def _check_range(self, d: _Drive, index: int, subindex: int, var, data: bytes) -> None:
        """The value ranges of a real drive: the EDS's LowLimit/HighLimit, and the rules the
        standard gives (0x1016 reserved bits, 0x1006 in steps of the drive's base cycle)."""
        if var.data_type in canopen.objectdictionary.NUMBER_TYPES and len(data) * 8 == len(var):
            value = var.decode_raw(data)
            if var.max is not None and value > var.max:
                raise SdoAbortedError(ABORT_VALUE_TOO_HIGH)
            if var.min is not None and value < var.min:
                raise SdoAbortedError(ABORT_VALUE_TOO_LOW)
        if index == 0x1016 and subindex >= 1 and struct.unpack("<I", data)[0] >> 24:
            raise SdoAbortedError(ABORT_VALUE_RANGE)  # bits 24-31 reserved
        if index == 0x1006:
            us = struct.unpack("<I", data)[0]
            base = d.spec.sync_base_us
            if us and (us % base or not base <= us <= 100_000):
                raise SdoAbortedError(ABORT_VALUE_RANGE)  # the drive's cycle times: multiples of its base cycle

    @staticmethod
    def _stored_sync_cob(d: _Drive) -> None:
        """0x1005 as stored (what a reset brings back): a drive consumes SYNC on that identifier."""
        if 0x1005 in d.node.object_dictionary:
            d.node.data_store.setdefault(0x1005, {})[0] = struct.pack("<I", d.spec.sync_cob_id)
        d.sync_deaf = (d.spec.sync_cob_id & 0x7FF) != pdo.SYNC_COB_ID

    @staticmethod
    def _stored_emcy_cob(d: _Drive) -> None:
        """0x1014 as stored (what a reset brings back), and the EMCY producer on it."""
        cob = d.spec.emcy_cob_id if d.spec.emcy_cob_id is not None else 0x80 + d.spec.node_id
        if 0x1014 in d.node.object_dictionary:
            d.node.data_store.setdefault(0x1014, {})[0] = struct.pack("<I", cob)
        d.node.emcy.cob_id = cob & 0x7FF
        d.emcy_on = not cob & pdo.PDO_DISABLED

    def _make_read_cb(self, d: _Drive):
        def cb(index, subindex, od):
            self._check_sub(d, index, subindex)
            if index == 0x6041:
                return self._statusword(d)
            if index in (0x6061, 0x6060):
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

    @staticmethod
    def _sdo_unless_stopped(node):
        serve = node.sdo.on_request
        nmt = node.nmt

        def cb(can_id, data, timestamp):
            if nmt.state != NMT_STOPPED:
                serve(can_id, data, timestamp)

        return cb

    def _u32(self, d: _Drive, index: int, sub: int) -> int:
        return struct.unpack("<I", d.node.get_data(index, sub))[0]

    def _make_write_cb(self, d: _Drive):
        def cb(index, subindex, od, data):
            with self._lock:
                self._check_sub(d, index, subindex)
                self._check_range(d, index, subindex, od, data)
                if 0x1400 <= index < 0x1C00:
                    self._pdo_write(d, index, subindex, data)
                    return
                if index == 0x6040:
                    self._controlword(d, struct.unpack("<H", data)[0])
                elif index == 0x6060:
                    mode = struct.unpack("<b", data)[0]
                    if mode not in SUPPORTED_MODES:
                        raise SdoAbortedError(ABORT_VALUE_RANGE)
                    d.mode = mode
                elif index == 0x6071:
                    d.target_permille = struct.unpack("<h", data)[0]
                elif index == 0x6072:
                    d.max_permille = struct.unpack("<H", data)[0]
                elif index == 0x60B2:
                    d.offset_permille = struct.unpack("<h", data)[0]
                elif index == 0x1005:
                    v = struct.unpack("<I", data)[0]
                    if v & ((1 << 30) | (1 << 29)) or v & 0x1FFFF800:
                        raise SdoAbortedError(ABORT_VALUE_RANGE)  # a servo drive produces no SYNC; 11-bit only
                    d.sync_deaf = (v & 0x7FF) != pdo.SYNC_COB_ID
                elif index == 0x1014:
                    new, old = struct.unpack("<I", data)[0], self._u32(d, 0x1014, 0)
                    if new & (1 << 29) or new & 0x1FFFF800:
                        raise SdoAbortedError(ABORT_VALUE_RANGE)  # 29-bit identifiers not supported
                    if not old & pdo.PDO_DISABLED and (new & ~pdo.PDO_DISABLED) != (old & ~pdo.PDO_DISABLED):
                        # CiA 301: bits 0-29 only change while the EMCY is invalid (bit 31 = 1)
                        raise SdoAbortedError(ABORT_VALUE_RANGE)
                    d.node.emcy.cob_id = new & 0x7FF
                    d.emcy_on = not new & pdo.PDO_DISABLED
                elif index == 0x607E:
                    d.polarity = data[0]
                elif index in (0x608F, 0x6091, 0x6092):
                    if struct.unpack("<I", data)[0] == 0 and subindex in (1, 2):
                        raise SdoAbortedError(ABORT_VALUE_TOO_LOW)
                    d.node.data_store.setdefault(index, {})[subindex] = bytes(data)  # (canopen stores after us)
                    self._update_factor(d)
                elif index in (0x6007,):
                    if struct.unpack("<h", data)[0] not in (0, 1, 2, 3):
                        raise SdoAbortedError(ABORT_VALUE_RANGE)
                elif index == 0x605A:
                    if struct.unpack("<h", data)[0] not in range(0, 9):
                        raise SdoAbortedError(ABORT_VALUE_RANGE)
                elif index in (0x605B, 0x605C):
                    if struct.unpack("<h", data)[0] not in (0, 1):
                        raise SdoAbortedError(ABORT_VALUE_RANGE)
                elif index == 0x605E:
                    if struct.unpack("<h", data)[0] not in range(0, 5):
                        raise SdoAbortedError(ABORT_VALUE_RANGE)
                elif index == 0x1029 and subindex == 1:
                    if data[0] not in (0, 1, 2):
                        raise SdoAbortedError(ABORT_VALUE_RANGE)
                elif index == 0x1017:
                    ms = struct.unpack("<H", data)[0]
                    if self.lockstep:
                        # LocalNode starts a wall-clock thread for this (NmtSlave.on_write ran
                        # first); in lockstep the SYNC handler produces the heartbeats instead
                        d.node.nmt.stop_heartbeat()
                        d.hb_period_s = ms / 1000.0
                        d.hb_next = self.sim_time
                        self._hb_due = -math.inf
                elif index == 0x1016 and subindex == 1:
                    v = struct.unpack("<I", data)[0]
                    d.consumer_node = (v >> 16) & 0x7F
                    d.consumer_time_s = (v & 0xFFFF) / 1000.0
                    d.last_master_hb = None  # the consumer starts with the first heartbeat heard
                    d.hb_lost = False
                    if d.consumer_node:
                        self.network.subscribe(pdo.HEARTBEAT_BASE + d.consumer_node, self._on_master_heartbeat)
                elif index == 0x1007:
                    d.sync_window_us = struct.unpack("<I", data)[0]
                elif index == 0x1006:
                    d.sync_period_us = struct.unpack("<I", data)[0]
                    d.last_sync = None
                    d.sync_lost = False

        return cb

    # ------------------------------------------------------------- PDOs (CiA 301 rules)
    def _pdo_write(self, d: _Drive, index: int, sub: int, data: bytes) -> None:
        is_map = index >= 0x1600 and (index < 0x1800 or index >= 0x1A00)
        is_tpdo = index >= 0x1800
        comm = index - 0x200 if is_map else index
        valid = not self._u32(d, comm, 1) & pdo.PDO_DISABLED
        if is_map:
            mapping = index
            if sub == 0:
                n = data[0]
                if valid:
                    raise SdoAbortedError(ABORT_UNSUPPORTED)  # mapping of a valid PDO
                if n > 8:
                    raise SdoAbortedError(ABORT_PDO_LENGTH)
                if n == 0:
                    d.map_written[mapping] = set()
                    return
                written = d.map_written.get(mapping)
                bits = 0
                for k in range(1, n + 1):
                    e = self._u32(d, mapping, k)
                    if e == 0 or (written is not None and k not in written):
                        # sub0 beyond the entries written since it was 0 (a factory entry left over counts not)
                        raise SdoAbortedError(ABORT_PARAM_INCOMPATIBLE)
                    bits += e & 0xFF
                if bits > 64:
                    raise SdoAbortedError(ABORT_PDO_LENGTH)
                return
            if valid or d.node.get_data(mapping, 0)[0] != 0:
                raise SdoAbortedError(ABORT_UNSUPPORTED)  # entries only while invalid and sub0 = 0
            e = struct.unpack("<I", data)[0]
            if e == 0:
                d.map_written.setdefault(mapping, set()).discard(sub)
                return
            oi, os_, ob = e >> 16, (e >> 8) & 0xFF, e & 0xFF
            od = d.node.object_dictionary
            if oi not in od:
                raise SdoAbortedError(ABORT_NOT_MAPPABLE)
            var = od[oi]
            if not isinstance(var, canopen.objectdictionary.ODVariable):
                if os_ not in var:
                    raise SdoAbortedError(ABORT_NOT_MAPPABLE)
                var = var[os_]
            elif os_ != 0:
                raise SdoAbortedError(ABORT_NOT_MAPPABLE)
            if not getattr(var, "pdo_mappable", False) or len(var) != ob:
                raise SdoAbortedError(ABORT_NOT_MAPPABLE)
            if (not is_tpdo and not var.writable) or (is_tpdo and not var.readable):
                raise SdoAbortedError(ABORT_NOT_MAPPABLE)
            if e not in pdo.BY_MAPPING:  # the simulator packs only the table's objects
                raise SdoAbortedError(ABORT_NOT_MAPPABLE)
            d.map_written.setdefault(mapping, set()).add(sub)
            return
        # communication parameter
        if sub == 1:
            new = struct.unpack("<I", data)[0]
            old = self._u32(d, comm, 1)
            if new & (1 << 29):
                raise SdoAbortedError(ABORT_VALUE_RANGE)  # 29-bit identifiers not supported
            if valid and (new & ~pdo.PDO_DISABLED) != (old & ~pdo.PDO_DISABLED):
                # a valid PDO's COB-ID: bits 0-30 cannot change, not even in the write that sets bit 31
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            if is_tpdo and not new & (1 << 30) and not d.rtr_supported:
                raise SdoAbortedError(ABORT_VALUE_RANGE)  # no RTR: bit 30 must be 1
            self._store_and_rebuild(d, index, sub, data)
            return
        if sub == 3 and valid:
            raise SdoAbortedError(ABORT_UNSUPPORTED)  # inhibit time only while the PDO is invalid (CiA 301)
        if sub == 2:
            t = data[0]
            ok = t <= 240 or t in ((254, 255) if not is_tpdo else (252, 253, 254, 255))
            if not ok:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            self._store_and_rebuild(d, index, sub, data)

    def _store_and_rebuild(self, d: _Drive, index: int, sub: int, data: bytes) -> None:
        """A communication parameter changed: in OPERATIONAL it takes effect at once (the
        store happens after the write callbacks, so store here first)."""
        if d.nmt_state == NMT_OPERATIONAL:
            d.node.data_store.setdefault(index, {})[sub] = bytes(data)
            self._build_pdos(d)

    def _read_pdo(self, d: _Drive, comm: int):
        cob = self._u32(d, comm, 1)
        if cob & pdo.PDO_DISABLED:
            return None
        ttype = d.node.get_data(comm, 2)[0]
        mapping = comm + 0x200
        n = d.node.get_data(mapping, 0)[0]
        entries = [self._u32(d, mapping, k) for k in range(1, n + 1)]
        layout = pdo.PdoLayout.from_mappings(entries)
        return cob & 0x7FF, layout, ttype

    def _build_pdos(self, d: _Drive) -> None:
        """The valid PDOs, read back from the dictionary (on NMT START and on changes while OPERATIONAL)."""
        net = self.network
        for cob in list(d.rpdos):
            net.unsubscribe(cob, self._rpdo_cb_for(d))
        d.rpdos, d.tpdos, d.rx_latched = {}, [], []
        for k in range(d.n_rpdo):
            r = self._read_pdo(d, 0x1400 + k)
            if r is None:
                continue
            cob, layout, ttype = r
            d.rpdos[cob] = _Pdo(k, cob, layout, layout.struct, ttype)  # (a layout's struct is built per call)
            net.subscribe(cob, self._rpdo_cb_for(d))
        for k in range(d.n_tpdo):
            r = self._read_pdo(d, 0x1800 + k)
            if r is None:
                continue
            cob, layout, ttype = r
            if ttype in (252, 253):
                continue  # RTR only: never sent by itself
            d.tpdos.append(_Pdo(k, cob, layout, layout.struct, ttype,
                                can.Message(arbitration_id=cob, data=bytes(layout.size), is_extended_id=False)))

    def _rpdo_cb_for(self, d: _Drive):
        cb = getattr(d, "_rpdo_cb", None)
        if cb is None:
            cb = d._rpdo_cb = functools.partial(self._on_rpdo, d)  # (can_id, data, timestamp)
        return cb

    def _on_rpdo(self, d: _Drive, can_id: int, data, timestamp=None) -> None:
        p = d.rpdos.get(can_id)
        if p is None or d.nmt._state != NMT_OPERATIONAL_CODE:
            return
        try:
            values = p.unpack(data)
        except struct.error:
            # CiA 301: shorter than mapped, not processed; longer, the mapped bytes are taken.  As
            # CANopenNode's error status bit: one EMCY when the error begins (short or long, not one
            # per frame), the error-reset EMCY (0x0000) at the next RPDO of the right length
            short = len(data) < p.struct.size
            with self._lock:
                if not d.rpdo_length_error:
                    d.rpdo_length_error = code = EMCY_PDO_LENGTH if short else EMCY_PDO_LENGTH_EXCEEDED
                    self._emcy(d, code, 0x11)  # error register: generic + communication
            if short:
                return
            values = p.unpack(bytes(data[:p.struct.size]))
        else:
            if d.rpdo_length_error:
                with self._lock:
                    d.rpdo_length_error = 0
                    if not d.error_code and not d.warning:  # the error reset only when no other error is left
                        d.emcy_sent.append(0)
                        if self.network is not None and d.emcy_on:
                            d.node.emcy.reset()
        with self._lock:
            if p.transmission <= 240:
                win = d.sync_window_us
                if win and self._last_sync_wall is not None and (time.monotonic() - self._last_sync_wall) * 1e6 > win:
                    d.rpdos_dropped += 1  # outside the synchronous window (0x1007): discarded, as real drives do
                    return
                d.rx_latched.append((p, values))  # applied at the next SYNC
            else:
                self._apply_rpdo(d, p, values)

    def _apply_rpdo(self, d: _Drive, p: _Pdo, values) -> None:
        """The data of one RPDO take effect, field by field in the frame's order."""
        if p.cw_torque:  # the master's layout, without a name comparison per field
            self._controlword(d, values[0])
            d.target_permille = values[1]
            return
        self._apply_fields(d, p.layout.fields, values)

    def _apply_fields(self, d: _Drive, fields, values) -> None:
        for name, v in zip(fields, values):
            if name == "target_torque":
                d.target_permille = v
            elif name == "controlword":
                self._controlword(d, v)
            elif name == "mode_of_operation":
                if v in SUPPORTED_MODES:
                    d.mode = v

    # ------------------------------------------------------------- CiA 402 (drive side)
    def _statusword(self, d: _Drive) -> int:
        st = d.state
        if st is not d.sw_state:  # encode_status(st, extra) == encode_status(st) | extra: cache the first part
            d.sw_base = cia402.encode_status(st)
            d.sw_state = st
        sw = d.sw_base
        if st is State.QUICK_STOP_ACTIVE and d.brake_until is None:
            sw |= cia402.SW_TARGET_REACHED
        if d.warning:
            sw |= cia402.SW_WARNING
        return sw

    def _set_state(self, d: _Drive, new: State) -> None:
        if new is not d.state:
            d.history.append((self.sim_time, new))
            d.state = new

    def _brake(self, d: _Drive, after: Optional[State]) -> None:
        d.brake_until = self.sim_time + d.spec.quick_stop_time_s
        d.after_brake = after
        self._timers = True  # (the only place brake_until gets a time)

    def _controlword(self, d: _Drive, cw: int) -> None:
        if cw == d.controlword and d.state is State.OPERATION_ENABLED and d.after_brake is None:
            # the cyclic case, skipped exactly: outside FAULT the next state does not depend on the
            # previous controlword, and in OPERATION ENABLED (not slowing down) the current one was
            # taken there, or brought the drive there (ENABLE OPERATION), so it leads to OPERATION ENABLED
            return
        prev = d.controlword
        d.controlword = cw
        st = d.state
        if st is State.FAULT:
            bit7, was = cw & cia402.CW_FAULT_RESET_BIT, prev & cia402.CW_FAULT_RESET_BIT
            if bit7 and not was:
                d.reset_high_since = self._clock()
            if not bit7:
                d.reset_high_since = None
            hold = d.spec.fault_reset_min_s
            if bit7 and d.reset_high_since is not None and (
                    (not was and hold <= 0) or (hold > 0 and self._clock() - d.reset_high_since >= hold - 1e-9)):
                # a rising edge; a drive that samples the controlword in a slower task needs bit 7
                # held for fault_reset_min_s before it sees the edge
                d.reset_high_since = None
                if self._cause_active(d):
                    log.info("node %d: fault reset refused: the cause (%s) is still there", d.spec.node_id,
                             ", ".join(sorted(d.fault_causes)))
                    return
                d.error_code = 0
                d.fault_causes = set()
                if self.network is not None and d.emcy_on:
                    d.node.emcy.reset()
                self._set_state(d, State.SWITCH_ON_DISABLED)
            return
        if st is State.FAULT_REACTION_ACTIVE:
            return
        if d.after_brake is not None and st is State.OPERATION_ENABLED:
            return  # slowing down for 0x605B/0x605C: the transition completes after the ramp
        new = cia402.next_state(st, cw, prev)
        if new is st:
            return
        if st is State.OPERATION_ENABLED and new is State.QUICK_STOP_ACTIVE:
            self._quick_stop(d)
            return
        if st is State.OPERATION_ENABLED and new is State.SWITCHED_ON and d.option(0x605C, 1) == 1:
            self._brake(d, State.SWITCHED_ON)  # disable operation: slow down, then off
            return
        if st is State.OPERATION_ENABLED and new is State.READY_TO_SWITCH_ON and d.option(0x605B, 0) == 1:
            self._brake(d, State.READY_TO_SWITCH_ON)
            return
        if st is State.QUICK_STOP_ACTIVE:
            d.brake_until = d.after_brake = None
        self._set_state(d, new)

    def _quick_stop(self, d: _Drive) -> None:
        opt = d.option(0x605A, 2)
        if opt == 0:
            self._set_state(d, State.SWITCH_ON_DISABLED)  # disable at once: the motor coasts
            return
        self._set_state(d, State.QUICK_STOP_ACTIVE)
        self._brake(d, State.SWITCH_ON_DISABLED if opt <= 4 else None)

    def _cause_active(self, d: _Drive) -> bool:
        active = {"heartbeat": d.hb_lost, "sync": d.sync_lost, "mechanical": self.mechanical_fault is not None}
        return any(active.get(c, False) for c in d.fault_causes)

    def _emcy(self, d: _Drive, code: int, register: int) -> None:
        d.emcy_sent.append(code)
        if self.network is not None and d.emcy_on:
            d.node.emcy.send(code, register)

    def fault(self, d: _Drive, code: int, register: int = 0x01, cause: Optional[str] = None) -> None:
        """Drive-side fault: EMCY, then the fault reaction (0x605E), then FAULT."""
        with self._lock:
            if cause is not None:
                d.fault_causes.add(cause)
            if d.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                return
            d.error_code = code
            self._emcy(d, code, register)
            if d.state in POWER_ENABLED and d.option(0x605E, 2) != 0:
                self._set_state(d, State.FAULT_REACTION_ACTIVE)
                self._brake(d, State.FAULT)
            else:
                d.brake_until = d.after_brake = None
                self._set_state(d, State.FAULT)  # power off at once
            d.target_permille = 0

    def _communication_error(self, d: _Drive, code: int, cause: str) -> None:
        """Heartbeat or SYNC lost: EMCY, the abort connection option (0x6007), then 0x1029."""
        log.warning("node %d: communication error 0x%04X (%s)", d.spec.node_id, code, cause)
        opt = d.option(0x6007, 1)
        enabled = d.state in POWER_ENABLED
        if d.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            d.fault_causes.add(cause)  # already faulted: one more cause to be gone before a reset
            self._emcy(d, code, COMM_ERROR_REGISTER)
        elif opt == 1:
            self.fault(d, code, COMM_ERROR_REGISTER, cause=cause)
        else:
            self._emcy(d, code, COMM_ERROR_REGISTER)
            if enabled and opt == 2:
                d.brake_until = d.after_brake = None
                self._set_state(d, State.SWITCH_ON_DISABLED)
            elif enabled and opt == 3 and d.state is State.OPERATION_ENABLED:
                self._quick_stop(d)
            # opt 0: nothing; the motor keeps its last torque target
        self._error_behaviour(d)

    def _error_behaviour(self, d: _Drive) -> None:
        """0x1029 sub1: 0 -> PRE-OPERATIONAL (if OPERATIONAL), 1 -> no change, 2 -> STOPPED."""
        eb = d.node.get_data(0x1029, 1)[0] if 0x1029 in d.node.object_dictionary else 0
        if eb == 0 and d.nmt_state == NMT_OPERATIONAL:
            self._nmt_self(d, 128)
        elif eb == 2:
            self._nmt_self(d, 2)

    def _nmt_self(self, d: _Drive, code: int) -> None:
        d.node.nmt.send_command(code)
        d.nmt_prev = d.nmt_state
        d.rx_latched = []
        if self.lockstep and d.hb_period_s > 0 and self.network is not None:
            self.network.send_message(pdo.HEARTBEAT_BASE + d.spec.node_id, bytes([d.node.nmt._state]))

    def _applied_torque(self, d: _Drive, joint_velocity: float) -> tuple[float, int]:
        u = d.spec.units
        braking = d.brake_until is not None or (d.state is State.QUICK_STOP_ACTIVE)
        if d.state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE) and braking:
            tau = -d.spec.quick_stop_damping_nm_s * joint_velocity
            cap = d.max_permille * u.nm_per_permille
            tau = max(-cap, min(cap, tau))
            return tau, u.nm_to_permille(tau)
        if d.state is State.OPERATION_ENABLED and d.mode == CST_MODE:
            cap = d.max_permille if d.torque_cap_permille is None else min(d.max_permille, d.torque_cap_permille)
            p = max(-cap, min(cap, d.target_permille + d.offset_permille))  # CiA 402: target + 0x60B2
            return u.permille_to_nm(p), p
        return 0.0, 0

    def _update_timers(self) -> None:
        if not self._timers:  # no drive has braked since the last check found none braking
            return
        busy = False
        for d in self.drives:
            if d.brake_until is not None:
                if self.sim_time >= d.brake_until - 1e-12:
                    after = d.after_brake
                    d.brake_until = None
                    d.after_brake = None
                    if after is not None:
                        self._set_state(d, after)
                else:
                    busy = True
        self._timers = busy

    # ------------------------------------------------------------- bus callbacks
    def _connection_aborted(self, d: _Drive) -> None:
        """Leaving OPERATIONAL while enabled: the drive reacts as its abort connection option
        (0x6007) says (0: it goes on with its last torque)."""
        if d.state is State.OPERATION_ENABLED:
            opt = d.option(0x6007, 1)
            if opt == 1:
                self.fault(d, EMCY_COMMUNICATION, COMM_ERROR_REGISTER)
            elif opt == 2:
                self._set_state(d, State.SWITCH_ON_DISABLED)
            elif opt == 3:
                self._quick_stop(d)

    def _on_nmt(self, can_id, data, timestamp):
        cmd, node_id = data[0], data[1]
        announce = []
        for d in self.drives:
            if node_id not in (0, d.spec.node_id):
                continue
            with self._lock:
                prev = d.nmt_prev
                if cmd in (129, 130):
                    d.rx_latched = []
                    if cmd == 129:
                        # reset node: the application restarts, its power stage off (the motor
                        # coasts) and its state machine from the start: SWITCH ON DISABLED
                        d.target_permille = 0
                        d.controlword = 0
                        d.brake_until = d.after_brake = None
                        if d.state is not State.SWITCH_ON_DISABLED:
                            self._set_state(d, State.SWITCH_ON_DISABLED)
                    elif prev == NMT_OPERATIONAL:
                        # reset communication leaves OPERATIONAL like any NMT change: enabled,
                        # the abort connection option (0x6007, application data: it survives)
                        self._connection_aborted(d)
                    d.node.nmt.stop_heartbeat()
                    self._factory_defaults(d, communication_only=(cmd == 130))
                    self._boot(d)
                    continue
                now_state = d.nmt_state
                d.nmt_prev = now_state
                if cmd == 1:
                    try:
                        self._build_pdos(d)
                    except (ValueError, KeyError, SdoAbortedError) as err:
                        log.warning("node %d: bad PDO mapping: %s", d.spec.node_id, err)
                        self.fault(d, EMCY_PDO_LENGTH)
                elif prev == NMT_OPERATIONAL and now_state != NMT_OPERATIONAL:
                    d.rx_latched = []
                    self._connection_aborted(d)
                if self.lockstep and d.hb_period_s > 0:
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
                d.hb_lost = False

    def _on_sync(self, can_id, data, timestamp):
        if can_id != pdo.SYNC_COB_ID:
            return
        with self._lock:
            self.cycle += 1
            s = self.settings
            lockstep = self._lockstep
            if lockstep:
                dt = s.period_s
            else:  # the wall time since the physics last advanced (the watchdog advances it in a stall)
                now = time.monotonic()
                dt = s.period_s if self._last_sync_wall is None else max(1e-6, min(now - self._last_sync_wall, 0.5))
                self._last_sync_wall = now
            fc = self.fault_clock
            for ev in self.faults.due(self.cycle, self.sim_time if fc is None else fc()):
                self._inject(ev)
            # the interval since the last SYNC, with what the drives applied then
            self._step_physics(dt)
            self._update_timers()
            self._sample_encoders()
            clock = self.sim_time if lockstep else time.monotonic()  # self._clock()
            for d in self.drives:
                if not d.sync_deaf:  # (a drive whose 0x1005 names another identifier never hears it)
                    d.last_sync = clock
                    d.sync_lost = False
            if lockstep:
                self._supervise(clock, sync_seen=True)
                frames = self._heartbeats()
                # the TPDO data are sampled at the SYNC, before anything the SYNC triggers...
                frames += self._tpdo_frames(sync=True)
            else:
                frames = self._tpdo_frames(sync=True)
            # ...then the synchronous RPDOs received since the last SYNC take effect: their result
            # shows in the TPDO of the next SYNC
            oe = State.OPERATION_ENABLED
            for d in self.drives:
                if d.rx_latched and not d.sync_deaf:
                    latched, d.rx_latched = d.rx_latched, []
                    for p, values in latched:
                        if p.cw_torque:  # _apply_rpdo inline, with _controlword's first test
                            cw = values[0]
                            if not (cw == d.controlword and d.state is oe and d.after_brake is None):
                                self._controlword(d, cw)
                            d.target_permille = values[1]
                        else:
                            self._apply_rpdo(d, p, values)
            net = self.network
        with net.send_lock:
            send = net.bus.send
            for msg in frames:
                send(msg)
        if self.on_cycle is not None:
            self.on_cycle(self.cycle)

    def _step_physics(self, dt: float) -> None:
        s = self.settings
        oe, qsa = State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE
        taus = [0.0, 0.0, 0.0]
        w = None  # the joint rates, for a drive braking on its own ramp
        for d in self.drives:
            if d.state is oe and d.brake_until is None and d.mode == CST_MODE and d.torque_cap_permille is None:
                # _applied_torque's cyclic case (torque mode, not braking, no injected cap; the cap >= 0)
                cap = d.max_permille
                p = d.target_permille + d.offset_permille
                p = cap if p > cap else -cap if p < -cap else p
                taus[d.index] = d.direction * p * d.nm_per_permille  # JointUnits.permille_to_nm
                d.torque_permille = p
                continue
            if w is None:
                braking = any(x.brake_until is not None or x.state is qsa for x in self.drives)
                w = self.physics.joint_velocities() if braking else (0.0, 0.0, 0.0)
            tau, p = self._applied_torque(d, w[d.index])
            d.torque_permille = p
            taus[d.index] = tau
        if self.mechanical_fault is None:
            # one step of the period in lockstep; substeps of at most a period for a longer interval
            n = 1 if dt == s.period_s else max(1, int(math.ceil(dt / s.period_s - 1e-9)))
            try:
                if n == 1:
                    self.physics.step(taus, dt)  # (dt / 1 is dt)
                else:
                    for _ in range(n):
                        self.physics.step(taus, dt / n)
            except PhysicsError as err:
                self.mechanical_fault = str(err)
                for d in self.drives:
                    self.fault(d, 0x8612, cause="mechanical")
        self.sim_time += dt

    def _heartbeats(self) -> list:
        now = self.sim_time
        if now < self._hb_due - 1e-12:  # the earliest hb_next of the producing drives: none is due
            return []
        frames = []
        due = math.inf
        for d in self.drives:
            if d.hb_period_s > 0 and not d.hb_silenced:
                if now >= d.hb_next - 1e-12:
                    d.hb_next += d.hb_period_s
                    if d.hb_next < now:
                        d.hb_next = now + d.hb_period_s
                    msg = d.hb_msg  # reused: delivered (or copied by the bus) before the next one
                    msg.data = bytes([d.nmt._state])
                    frames.append(msg)
                due = min(due, d.hb_next)
        self._hb_due = due
        return frames

    def _tpdo_frames(self, sync: bool) -> list:
        frames = []
        counts = []
        oe = State.OPERATION_ENABLED
        for d in self.drives:
            n = 0
            if d.nmt._state == NMT_OPERATIONAL_CODE and d.tpdos:
                heard = sync and not d.sync_deaf  # the SYNC on the drive's own 0x1005 identifier
                # the one computed value (p.get reads the rest off the drive); inline for the cyclic case
                st = d.state
                d.sw = d.sw_base if st is d.sw_state and st is oe and not d.warning else self._statusword(d)
                for p in d.tpdos:
                    t = p.transmission
                    data = p.pack(*p.get(d))
                    if 1 <= t <= 240:
                        if not heard:
                            continue
                        p.counter += 1
                        if p.counter < t:
                            continue
                        p.counter = 0
                    elif t == 0:
                        if not heard or data == p.last:
                            continue
                    else:  # 254/255: on change of the data
                        if data == p.last:
                            continue
                    p.last = data
                    if p.number == 0 and d.drop_tpdo > 0 and 1 <= t <= 240:
                        d.drop_tpdo -= 1
                        continue
                    msg = p.msg
                    msg.data = data
                    frames.append(msg)
                    n += 1
            counts.append(n)
        if sync:
            self.frames_after_sync = counts
        return frames

    def _next_noise(self) -> list:
        """The next SYNC's three encoder noise draws.  Drawn NOISE_BLOCK SYNCs at a time: the
        generator fills an array element by element, so the stream is the one of drawing three
        per SYNC (tests/test_sim_speed.py checks it)."""
        if not self._noise:
            block = self._rng.normal(0.0, self.settings.encoder_noise_rad, (NOISE_BLOCK, 3)).tolist()
            block.reverse()
            self._noise = block
        return self._noise.pop()

    def _sample_encoders(self) -> None:
        th = self.physics._th  # (joint_angles() and joint_velocities() without the tuple copies)
        w = self.physics._w if self.mechanical_fault is None else (0.0, 0.0, 0.0)
        bias = self.settings.encoder_bias_rad
        eps = self._next_noise() if self.settings.encoder_noise_rad > 0 else (0.0, 0.0, 0.0)
        for d in self.drives:
            i = d.index
            q = th[i] - bias[i] + eps[i] + d.glitch_rad
            # d's copies of spec.units (polarity 0: the mechanics; the drive's 0x607E applies on top);
            # round() of a float is already an int (JointUnits.rad_to_counts wraps it in int())
            c = round(d.position_sign * q * d.counts_per_rad) + d.zero_offset_counts
            if d.polarity & 0x80:
                c = 2 * d.zero_offset_counts - c  # 0x6064 inverted about its value at joint angle 0
            f = d.pos_factor
            if f != 1.0:  # the factor group scales internal increments into position units
                c = round(c * f)
            d.counts = -(2**31) if c < -(2**31) else 2**31 - 1 if c > 2**31 - 1 else c
            v = round(d.direction * w[i] * d.counts_per_rad * f)
            d.velocity_counts = -v if d.polarity & 0x40 else v
        p = self.physics
        self.truth = (self.sim_time, p.x, p.y, p.vx, p.vy)

    # ------------------------------------------------------------- time without SYNC
    def advance(self, seconds: float) -> None:
        """Let simulated time pass without SYNC (a stalled master, in lockstep): the drives
        keep applying what they last applied, brake on their own ramps, produce heartbeats
        and supervise the master (heartbeat consumer, SYNC with 0x1006 set)."""
        if not self.lockstep:
            raise RuntimeError("advance() is for the lockstep clock; in real time, wait")
        steps = max(1, int(round(seconds / self.settings.period_s)))
        for _ in range(steps):
            with self._lock:
                self._step_physics(self.settings.period_s)
                self._update_timers()
                self._sample_encoders()
                self._supervise(self.sim_time)
                frames = self._heartbeats() + self._tpdo_frames(sync=False)
                net = self.network
            with net.send_lock:
                for msg in frames:
                    net.bus.send(msg)

    # ------------------------------------------------------------- faults
    def _inject(self, ev: FaultEvent) -> None:
        if ev.host_side:
            return  # the master's side does these (the HAL, the runner)
        targets = [d for d in self.drives if ev.node in (None, d.spec.node_id)]
        log.info("sim: injecting %s at cycle %d", ev.kind, self.cycle)
        for d in targets:
            if ev.kind == "drive_fault":
                self.fault(d, ev.code or 0x2310)
            elif ev.kind == "emcy_warning":
                d.warning = True  # statusword bit 7; the drive stays in its state
                self._emcy(d, ev.code or 0x4210, 0x09)  # error register: generic + temperature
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
            data1 = 0 if ev.code == 0x40 else (ev.code & 0xFF or 0x30)
            msg = can.Message(arbitration_id=err_id, is_error_frame=True, data=bytes([0, data1, 0, 0, 0, 0, 0, 0]))
            self.network.bus.send(msg)

    def _watch(self) -> None:
        """Real time: supervision on the wall clock, and time goes on without SYNC (a real drive
        keeps applying its torque while the master stalls, and brakes on its own ramps)."""
        period = self.settings.period_s
        poll = self.settings.watchdog_period_s
        wait = poll
        while not self._stopping.wait(wait):
            with self._lock:
                now = time.monotonic()
                last = self._last_sync_wall
                # only a real stall (not a late cycle): the SYNC handler covers ordinary jitter
                if last is not None and now - last > max(20 * period, 0.02) and self.network is not None:
                    self._step_physics(min(now - last, 0.5))
                    self._last_sync_wall = now
                    self._update_timers()
                    self._sample_encoders()
                self._supervise(now)
            wait = watch_wait(time.monotonic(), self._last_sync_wall, period, poll)

    def _supervise(self, now: float, sync_seen: bool = False) -> None:
        """Heartbeat consumer (0x1016) and SYNC supervision (0x1006 > 0, a SYNC seen).  With
        ``sync_seen`` (the SYNC handler, which has just set every last_sync to ``now``) the SYNC
        test is skipped: now - last_sync = 0 is inside any window."""
        for d in self.drives:
            if d.consumer_time_s > 0 and d.last_master_hb is not None and not d.hb_lost:
                if now - d.last_master_hb > d.consumer_time_s + 1e-9:
                    d.hb_lost = True
                    self._communication_error(d, EMCY_HEARTBEAT, "heartbeat")
            # SYNC: watched in every CiA 402 state once 0x1006 is set and a SYNC has been seen, while
            # the drive consumes SYNC (PRE-OPERATIONAL and OPERATIONAL); the window is the drive's
            if sync_seen:
                continue
            period_us = d.sync_period_us  # 0x1006 (only a model that has it can be written)
            if period_us and not d.sync_lost and d.last_sync is not None \
                    and now - d.last_sync > d.spec.sync_loss_periods * period_us * 1e-6 + 1e-9:
                if d.nmt_state in (NMT_OPERATIONAL, NMT_PRE_OPERATIONAL):
                    d.sync_lost = True
                    self._communication_error(d, EMCY_SYNC, "sync")

    # ------------------------------------------------------------- views
    def states(self) -> tuple[State, State, State]:
        return tuple(d.state for d in self.drives)
