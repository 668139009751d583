"""Commissioning one CiA 402 drive by SDO: every write is read back and reported.

Called by :meth:`CanopenHardware.configure` after the NMT reset, with the drive in
PRE-OPERATIONAL (its default PDO set valid, its option codes at their factory values).
The order, and why:

1. identity (0x1018), device type (0x1000), CST supported (0x6502);
2. units: 0x6076 rated torque must match the profile; 0x608F encoder resolution, 0x6091
   gear and 0x607E polarity, where the drive has them, must not contradict the profile's
   counts_per_rev, gear_ratio and polarity (refused with the joint named);
3. every RPDO/TPDO communication object the drive has (the EDS's, and probed by SDO until
   the first that does not exist) other than RPDO1/TPDO1 is disabled (COB-ID bit 31);
4. RPDO1 and TPDO1 remapped in the CiA 301 order (invalid, sub0 = 0, entries, sub0 = n,
   transmission type 1, valid; TPDO COB-IDs with bit 30 = 1: no RTR); the EMCY (0x1014) on
   0x80 + node id and valid, or listened to where the drive keeps its own;
5. the drive's own reactions: 0x6007 abort connection, 0x605A quick stop, 0x605B/0x605C
   shutdown/disable operation, 0x605E fault reaction, 0x1029 error behaviour;
6. SYNC timing where the drive has it: 0x1006 communication cycle period, 0x60C2
   interpolation time period;
7. 0x6072 max torque, heartbeats (0x1017 producer, 0x1016 consumer of the master),
   target torque 0, torque offset 0x60B2 = 0 (CiA 402 adds it to 0x6071), mode 10 (CST)
   confirmed on 0x6061.

A missing object is reported in ``missing`` with its severity; where safety depends on it
(0x1016, 0x6007, the PDO objects) it is an error (HalInitError).  The report is plain dicts:
``rpmctl drives --json`` shows it and :func:`rpmctl_hal.canopen.pdo.bus_load_from_report`
counts exactly the frames it expects.
"""

from __future__ import annotations

import configparser
import hashlib
import io
import logging
import pickle
import threading
import time
from pathlib import Path

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from ..errors import DriveRefusedValue, HalConfigError, HalInitError, ProfileMismatch
from . import pdo

log = logging.getLogger(__name__)

CST_MODE = 10
CST_SUPPORTED_BIT = 1 << 9
ABSENT_CODES = (0x06020000, 0x06090011)  # object / sub-index does not exist
MAX_PDOS = 512
NO_RTR = 1 << 30

REACTIONS = (  # (index, sub, struct code, name, Reactions attribute, severity when missing)
    (0x6007, 0, "<h", "abort connection option code", "abort_connection", "error"),
    (0x605A, 0, "<h", "quick stop option code", "quick_stop", "warning"),
    (0x605B, 0, "<h", "shutdown option code", "shutdown", "info"),
    (0x605C, 0, "<h", "disable operation option code", "disable_operation", "info"),
    (0x605E, 0, "<h", "fault reaction option code", "fault_reaction", "warning"),
    (0x1029, 1, "<B", "error behaviour: communication error", "communication_error", "warning"),
)


_OD_CACHE: dict[tuple, bytes] = {}
_OD_CACHE_LOCK = threading.Lock()


def import_od_cached(eds: str, node_id: int):
    """``canopen.import_od(eds, node_id)``, parsed once per file content and node id in this
    process: a job opens the same EDS for three drives, on the master's side and (simulated)
    on the drives' side, and a calibration opens it again for its line check; canopen's
    parser took 8.5 ms a file here, a copy from the pickled parse 2 ms.  The key is a hash of
    the file's bytes (tens of us), so an EDS replaced on disk, whatever its size and times,
    is parsed again (a daemon's SIGHUP reload sees a new drive firmware's file).  Every call
    returns an object dictionary of its own: nothing is shared between nodes or callers."""
    p = Path(eds)
    data = p.read_bytes()
    key = (hashlib.sha256(data).digest(), node_id)
    with _OD_CACHE_LOCK:
        blob = _OD_CACHE.get(key)
    if blob is not None:
        return pickle.loads(blob)
    raw = io.BytesIO(data)
    raw.name = str(p)  # (import_od picks the format by the name's suffix)
    with io.TextIOWrapper(raw) as text:  # the bytes hashed, decoded as open() would decode the file
        od = canopen.import_od(text, node_id)
    try:
        blob = pickle.dumps(od, protocol=pickle.HIGHEST_PROTOCOL)
    except (pickle.PicklingError, TypeError, AttributeError, RecursionError):
        return od  # (not picklable in some canopen version: parsed every time, as before)
    with _OD_CACHE_LOCK:
        _OD_CACHE[key] = blob  # a snapshot in bytes: ``od`` itself is the caller's own
    return od


def load_od(eds: str, node_id: int):
    """The drive's object dictionary from its EDS; a missing or malformed file is a
    HalConfigError naming the file (canopen raises configparser/KeyError/ValueError...)."""
    p = Path(eds)
    if not p.is_file():
        raise HalConfigError(f"{eds}: EDS file not found")
    try:
        od = import_od_cached(str(p), node_id)
    except (configparser.Error, KeyError, ValueError, TypeError, UnicodeDecodeError, OSError, IndexError,
            AttributeError) as err:
        raise HalConfigError(f"{eds}: not a valid EDS: {type(err).__name__}: {err}") from err
    for need in (0x1000, 0x1018, 0x6040, 0x6041):
        if need not in od:
            raise HalConfigError(f"{eds}: not a CiA 402 drive EDS: object 0x{need:04X} is missing")
    return od


_RANGE_ABORTS = {0x06090030: "value range exceeded", 0x06090031: "value too high", 0x06090032: "value too low",
                 0x06090036: "maximum below minimum"}


_RANGE_HINTS = {0x1006: "; drives take the cycle period in steps of their own base cycle (often 125 or 250 us): "
                         "a loop period that is such a multiple (1 kHz, 500 Hz, 250 Hz) is accepted"}


def interpolation_period(period_s: float) -> tuple[int, int]:
    """0x60C2 (value, index) with value * 10**index = period, value an UNSIGNED8; a period it
    cannot express exactly (1/300 s) gets the nearest pair (33 x 10^-4 s): see
    :func:`interpolation_period_error`."""
    for exp in (-3, -4, -5, -6):
        v = period_s / 10.0**exp
        if abs(v - round(v)) < 1e-6 and 1 <= round(v) <= 255:
            return int(round(v)), exp
    pairs = [(max(1, min(255, int(round(period_s / 10.0**e)))), e) for e in (-2, -3, -4, -5, -6)]
    return min(pairs, key=lambda p: abs(p[0] * 10.0**p[1] - period_s))


def interpolation_period_error(period_s: float) -> float:
    """How far (relative) the 0x60C2 pair is from the period: 0 when it is exact."""
    v, e = interpolation_period(period_s)
    return abs(v * 10.0**e - period_s) / period_s


class _Commissioner:
    def __init__(self, hw, spec, node, i: int = 0):
        self.hw, self.spec, self.node, self.i = hw, spec, node, i
        self.rep: dict = {"node_id": spec.node_id, "name": spec.name, "written": [], "read": [], "missing": [],
                          "warnings": [], "pdos_disabled": [], "tpdos_per_sync": [], "rpdos_per_sync": []}

    # ---------------------------------------------------------------- SDO primitives
    def step(self, index: int, sub: int, name: str) -> str:
        return f"{name} (0x{index:04X}" + (f" sub {sub})" if sub else ")")

    def exists(self, index: int, sub: int = 0) -> bool:
        """Probe by SDO upload: the drive, not the EDS, says what exists."""
        try:
            self.node.sdo.upload(index, sub)
            return True
        except SdoAbortedError as err:
            if err.code in ABSENT_CODES:
                return False
            return True  # exists but not readable now: the write will tell
        except (SdoCommunicationError, OSError) as err:
            raise HalInitError(f"SDO failed: {err}", self.node.id, f"probing 0x{index:04X}") from err

    def up(self, index: int, sub: int, fmt: str, name: str):
        return self.hw._up(self.node, index, sub, fmt, self.step(index, sub, name))

    def read(self, index: int, sub: int, fmt: str, name: str, hex_: bool = False):
        v = self.up(index, sub, fmt, name)
        self.rep["read"].append({"object": f"0x{index:04X}", "sub": sub, "name": name, "value": _show(v, hex_)})
        return v

    def write(self, index: int, sub: int, fmt: str, value: int, name: str, why: str = "", hex_: bool = False) -> int:
        """``hex_``: identifiers (COB-IDs) are shown in hex whatever their size."""
        step = self.step(index, sub, name)
        try:
            self.hw._down(self.node, index, sub, fmt, value, step)
        except HalInitError as err:
            code = getattr(err.__cause__, "code", None)
            if code is not None and code & 0xFFFFFFF0 == 0x06090030:  # value range exceeded / too high / too low
                raise DriveRefusedValue(f"{name} = {_show(value, hex_)}: the drive refuses it (SDO abort 0x{code:08X}: "
                                        f"{_RANGE_ABORTS.get(code, 'value range')}){self._range_text(index, sub)}"
                                        f"{_RANGE_HINTS.get(index, '')}",
                                        self.node.id, step, index, sub, value) from err
            raise
        back = self.hw._up(self.node, index, sub, fmt, step + " read back")
        self.rep["written"].append({"object": f"0x{index:04X}", "sub": sub, "name": name, "written": _show(value, hex_),
                                    "read_back": _show(back, hex_), "ok": back == value,
                                    **({"why": why} if why else {})})
        if back != value:
            raise ReadBackMismatch(f"wrote {_show(value, hex_)}, read back {_show(back, hex_)}", self.node.id, step)
        return back

    def _range_text(self, index: int, sub: int) -> str:
        """'; its EDS allows [lo, hi]' when the drive's EDS (as loaded for this node) says."""
        try:
            obj = self.node.object_dictionary[index]
            var = obj if sub == 0 and not hasattr(obj, "subindices") else obj[sub]
        except (KeyError, TypeError):
            return ""
        lo, hi = getattr(var, "min", None), getattr(var, "max", None)
        if lo is None and hi is None:
            return ""
        return f"; its EDS allows [{'' if lo is None else lo}, {'' if hi is None else hi}]"

    def missing(self, index: int, sub: int, name: str, severity: str, consequence: str) -> None:
        self.rep["missing"].append({"object": f"0x{index:04X}", "sub": sub, "name": name, "severity": severity,
                                    "consequence": consequence})
        msg = f"node {self.node.id} ({self.spec.name}): {name} (0x{index:04X}) missing: {consequence}"
        if severity == "error":
            raise HalInitError(f"{name} (0x{index:04X}) missing: {consequence}", self.node.id, self.step(index, sub, name))
        if severity == "warning":
            self.rep["warnings"].append(msg)
            log.warning("%s", msg)

    # ---------------------------------------------------------------- the steps
    def identity(self) -> None:
        node = self.node
        ident = {}
        for sub, key in ((1, "vendor_id"), (2, "product_code"), (3, "revision"), (4, "serial")):
            ident[key] = self.up(0x1018, sub, "<I", "identity")
        self.rep["identity_raw"] = ident
        self.rep["identity"] = {k: f"0x{v:08X}" for k, v in ident.items()}
        devtype = self.up(0x1000, 0, "<I", "device type")
        self.rep["device_type"] = f"0x{devtype:08X}"
        if devtype & 0xFFFF != 402:
            self.rep["warnings"].append(f"node {node.id}: device type 0x{devtype:08X} is not a CiA 402 profile")
        modes = self.up(0x6502, 0, "<I", "supported modes")
        self.rep["supported_modes_raw"] = modes
        if not modes & CST_SUPPORTED_BIT:
            raise HalInitError(
                f"drive does not support cyclic synchronous torque: 0x6502 = 0x{modes:08X}, bit 9 clear",
                node.id, "supported modes (0x6502)")

    def units(self) -> None:
        spec, node, joint = self.spec, self.node, f"{self.spec.name} (node {self.node.id})"
        u = spec.units
        rated = self.read(0x6076, 0, "<I", "motor rated torque")
        want = u.motor_rated_torque_mnm
        if abs(rated - want) > 0.5:  # the drive holds whole mN*m: only that rounding is the same torque unit
            raise ProfileMismatch(
                f"0x6076 motor rated torque is {rated} mN*m but the profile says {want:g} mN*m: torque units "
                f"would be wrong; fix drives.motor_rated_torque_mnm of {spec.name}", node.id,
                "motor rated torque (0x6076)", index=0x6076)
        # what one unit of 0x6064 is (CiA 402 factor group): a drive with a feed constant
        # (0x6092) scales its internal increments: position units per shaft revolution =
        # 0x6092 feed / shaft revolutions, and a shaft revolution is 0x6091 motor revolutions
        # (as far as the drive knows).  Without 0x6092 a unit is an encoder increment (0x608F).
        # The profile means: counts_per_rev units per motor revolution.
        inc_per_rev = None
        if self.exists(0x608F, 1):
            inc = self.read(0x608F, 1, "<I", "encoder increments")
            revs = self.read(0x608F, 2, "<I", "motor revolutions") if self.exists(0x608F, 2) else 1
            inc_per_rev = inc / revs if revs else float("nan")
            if abs(inc_per_rev - u.counts_per_rev) > 1e-6 * u.counts_per_rev:
                raise ProfileMismatch(
                    f"joint {joint}: 0x608F says {inc}/{revs} = {inc_per_rev:g} encoder increments per motor revolution, "
                    f"drives.yaml counts_per_rev = {u.counts_per_rev}", node.id, "position encoder resolution (0x608F)", index=0x608F)
        else:
            self.missing(0x608F, 0, "position encoder resolution", "info",
                         "counts_per_rev cannot be checked against the drive (the closure check still applies)")
        g = 1.0
        gear_text = "0x6091 absent: 1:1"
        if self.exists(0x6091, 1):
            m = self.read(0x6091, 1, "<I", "gear ratio: motor revolutions")
            sh = self.read(0x6091, 2, "<I", "gear ratio: shaft revolutions") if self.exists(0x6091, 2) else 1
            g = m / sh if sh else float("nan")
            gear_text = f"0x6091 = {m}:{sh}"
            if not (abs(g - 1.0) < 1e-9 or abs(g - u.gear_ratio) <= 1e-6 * u.gear_ratio):
                raise ProfileMismatch(
                    f"joint {joint}: 0x6091 says a gear of {m}:{sh} = {g:g}, drives.yaml gear_ratio = {u.gear_ratio:g}",
                    node.id, "gear ratio (0x6091)", index=0x6091)
            if abs(g - 1.0) < 1e-9 and abs(u.gear_ratio - 1.0) > 1e-9:
                self.rep["warnings"].append(f"node {node.id}: 0x6091 is 1:1 (the drive does not know the gear); "
                                            "gear_ratio is checked by the closure check only")
        else:
            self.missing(0x6091, 0, "gear ratio", "info", "gear_ratio cannot be checked against the drive")
        if self.exists(0x6092, 1):
            feed = self.read(0x6092, 1, "<I", "feed constant: feed")
            fsh = self.read(0x6092, 2, "<I", "feed constant: shaft revolutions") if self.exists(0x6092, 2) else 1
            units_per_motor_rev = (feed / fsh) / g if fsh and g else float("nan")
            source = f"0x6092 = {feed}:{fsh} position units per shaft revolution, {gear_text}"
        elif inc_per_rev is not None:
            units_per_motor_rev = inc_per_rev
            source = "no 0x6092: 0x6064 in encoder increments (0x608F)"
        else:
            units_per_motor_rev = None
            source = "no 0x608F / 0x6092"
        self.rep["position_units"] = {"per_motor_rev": units_per_motor_rev, "source": source,
                                      "profile_counts_per_rev": u.counts_per_rev}
        if units_per_motor_rev is not None and not abs(units_per_motor_rev - u.counts_per_rev) <= 1e-6 * u.counts_per_rev:
            obj = "feed constant (0x6092)" if "0x6092" in source else "position encoder resolution (0x608F)"
            raise ProfileMismatch(
                f"joint {joint}: one 0x6064 position unit is 1/{units_per_motor_rev:g} motor revolution ({source}) "
                f"but drives.yaml counts_per_rev = {u.counts_per_rev}: positions would be scaled wrong", node.id, obj,
                index=0x6092 if "0x6092" in source else 0x608F)
        if self.exists(0x607E, 0):
            pol = self.read(0x607E, 0, "<B", "polarity")
            want_pol = getattr(spec, "polarity", 0)
            if (pol & 0xC0) != (want_pol & 0xC0):
                raise ProfileMismatch(
                    f"joint {joint}: 0x607E polarity is 0x{pol:02X} (position {'inverted' if pol & 0x80 else 'normal'}, "
                    f"velocity {'inverted' if pol & 0x40 else 'normal'}) but drives.yaml expects 0x{want_pol:02X}: "
                    "the sign of 0x6064 against 0x6071 would not be the profile's direction", node.id, "polarity (0x607E)", index=0x607E)

    def pdos(self) -> None:
        hw, node = self.hw, self.node
        od = node.object_dictionary
        for base, kind in ((0x1400, "RPDO"), (0x1800, "TPDO")):
            listed = [k for k in range(MAX_PDOS) if base + k in od]
            last_listed = max(listed) if listed else -1
            found = []
            for k in range(MAX_PDOS):
                if self.exists(base + k, 1):
                    found.append(k)
                elif k > last_listed:
                    break  # past the EDS's and the first that does not exist
            if 0 not in found:
                self.missing(base, 1, f"{kind}1 communication parameter", "error", f"rpmctl needs {kind}1")
            for k in listed:
                if k not in found:
                    self.rep["warnings"].append(f"node {node.id}: the EDS lists {kind}{k + 1} (0x{base + k:04X}) "
                                                "but the drive does not have it")
            for k in found:
                if k == 0:
                    continue
                idx = base + k
                cob = self.up(idx, 1, "<I", f"{kind}{k + 1} COB-ID")
                was_valid = not cob & pdo.PDO_DISABLED
                if was_valid:
                    self.write(idx, 1, "<I", cob | pdo.PDO_DISABLED, f"{kind}{k + 1} COB-ID",
                               why="not used by rpmctl: disabled (bit 31)", hex_=True)
                self.rep["pdos_disabled"].append({"pdo": f"{kind}{k + 1}", "object": f"0x{idx:04X}",
                                                  "cob_id": f"0x{(cob | pdo.PDO_DISABLED):08X}",
                                                  "was_valid": was_valid})
        # RPDO1 / TPDO1: the CiA 301 order
        rpdo_layout = pdo.PdoLayout(pdo.RPDO_FIELDS)
        for comm, mapping, cob, layout, kind in (
            (pdo.RPDO1_COMM, pdo.RPDO1_MAP, pdo.RPDO1_BASE + node.id, rpdo_layout, "RPDO1"),
            (pdo.TPDO1_COMM, pdo.TPDO1_MAP, (pdo.TPDO1_BASE + node.id) | NO_RTR, hw._tpdo, "TPDO1"),
        ):
            # step 1 sets bit 31 on the COB-ID as it is: a strict drive refuses any other change
            # of a valid PDO's COB-ID (bits 0-30) in the same write; the new identifier and
            # bit 30 go in while the PDO is invalid
            current = self.up(comm, 1, "<I", f"{kind} COB-ID")
            if not current & pdo.PDO_DISABLED:
                self.write(comm, 1, "<I", current | pdo.PDO_DISABLED, f"{kind} COB-ID", why="remap step 1: invalid",
                           hex_=True)
            if (current | pdo.PDO_DISABLED) != (cob | pdo.PDO_DISABLED):
                self.write(comm, 1, "<I", cob | pdo.PDO_DISABLED, f"{kind} COB-ID",
                           why="while invalid: the identifier" + (" and bit 30 = 1 (no RTR)" if kind == "TPDO1" else ""),
                           hex_=True)
            self.write(mapping, 0, "<B", 0, f"{kind} number of mapped objects", why="remap step 2: count 0")
            for k, entry in enumerate(layout.mappings, start=1):
                self.write(mapping, k, "<I", entry, f"{kind} mapped object {k}", why=f"remap step 3: {layout.fields[k - 1]}")
            self.write(mapping, 0, "<B", len(layout.mappings), f"{kind} number of mapped objects", why="remap step 4")
            self.write(comm, 2, "<B", pdo.SYNCHRONOUS, f"{kind} transmission type", why="remap step 5: every SYNC")
            if kind == "TPDO1":
                for sub, nm in ((3, "inhibit time"), (5, "event timer")):
                    if self.exists(comm, sub):
                        self.write(comm, sub, "<H", 0, f"TPDO1 {nm}", why="no frames beyond one per SYNC")
            self.write(comm, 1, "<I", cob, f"{kind} COB-ID",
                       why="remap step 6: valid" + (", bit 30 = 1 (no RTR)" if kind == "TPDO1" else ""), hex_=True)
        self.rep["tpdos_per_sync"] = [{"pdo": "TPDO1", "cob_id": f"0x{pdo.TPDO1_BASE + node.id:03X}",
                                       "bytes": hw._tpdo.size, "fields": list(hw._tpdo.fields), "transmission_type": 1}]
        self.rep["rpdos_per_sync"] = [{"pdo": "RPDO1", "cob_id": f"0x{pdo.RPDO1_BASE + node.id:03X}",
                                       "bytes": rpdo_layout.size, "fields": list(rpdo_layout.fields),
                                       "transmission_type": 1}]

    def _read_or_none(self, index: int, fmt: str, name: str, consequence: str):
        """An object that exists (exists() is True for any abort but "absent") and refuses to be
        read: None, with a warning saying what is not checked; a bus failure is raised."""
        try:
            return self.read(index, 0, fmt, name, hex_=fmt == "<I")
        except HalInitError as err:
            if not isinstance(_abort_of(err), SdoAbortedError):
                raise
            msg = f"node {self.node.id} ({self.spec.name}): {name} (0x{index:04X}) exists but cannot be read ({err}): " \
                  f"{consequence}"
            self.rep["warnings"].append(msg)
            log.warning("%s", msg)
            return None

    def emcy(self) -> None:
        """0x1014: the EMCY is how a fault's cause reaches the master.  CiA 301's default is
        0x80 + node id, valid; a drive with another identifier, or with its EMCY invalid (bit 31),
        is set to that (the identifier changes only while bit 31 = 1).  A drive that refuses
        (0x1014 read-only): a valid identifier of its own is listened to, unless rpmctl's frames
        use it; an invalid one leaves the faults without their codes, and the report says so."""
        node = self.node
        want = pdo.EMCY_BASE + node.id
        self.rep["emcy_cob_id"] = f"0x{want:03X}"
        if not self.exists(0x1014, 0):
            self.missing(0x1014, 0, "COB-ID EMCY", "info", f"the drive's EMCYs are taken on 0x{want:03X} (CiA 301)")
            self.hw._listen_emcy(self.i, want)
            return
        cob = self._read_or_none(0x1014, "<I", "COB-ID EMCY", f"the drive's EMCYs are taken on 0x{want:03X} (CiA 301)")
        if cob is None:
            self.hw._listen_emcy(self.i, want)
            return
        if cob == want:
            self.hw._listen_emcy(self.i, want)
            return
        invalid = bool(cob & pdo.PDO_DISABLED)
        invalidated = False
        attempt = cob | pdo.PDO_DISABLED
        try:
            if not invalid:  # step 1: invalid, the identifier as it is (a valid one cannot change)
                self.write(0x1014, 0, "<I", attempt, "COB-ID EMCY", why="to change its identifier: "
                           "invalid first (CiA 301)", hex_=True)
                invalidated = True
            attempt = want
            self.write(0x1014, 0, "<I", want, "COB-ID EMCY",
                       why=f"was 0x{cob:08X}: EMCY on 0x{want:03X} (CiA 301 default), valid", hex_=True)
            self.hw._listen_emcy(self.i, want)
            return
        except HalInitError as err:
            if not _refusal(err):  # the bus or the drive failed: not an answer about 0x1014
                raise
            refused = f"0x{attempt:08X}: {err}"
        # the drive keeps its own: as it was (put back if step 1 went through)
        now = self.up(0x1014, 0, "<I", "COB-ID EMCY")
        if invalidated and now != cob:
            try:
                self.write(0x1014, 0, "<I", cob, "COB-ID EMCY", why="refused the default: back as it was", hex_=True)
            except HalInitError as err:
                raise HalInitError(f"it took 0x{cob | pdo.PDO_DISABLED:08X} (EMCY invalid) and then refused both "
                                   f"{refused} and its own 0x{cob:08X} ({err}): rpmctl left its EMCY "
                                   "off; set 0x1014 with the vendor's tool", node.id, "COB-ID EMCY (0x1014)", index=0x1014) from err
            now = self.up(0x1014, 0, "<I", "COB-ID EMCY")
        ident = now & 0x7FF
        if now & pdo.PDO_DISABLED:
            self.rep["emcy_cob_id"] = None
            msg = (f"node {node.id} ({self.spec.name}): its EMCY is invalid (0x1014 = 0x{now:08X}) and the drive refused "
                   f"{refused}: a fault shows in its statusword without its error code (0x603F)")
            self.rep["warnings"].append(msg)
            log.warning("%s", msg)
            return
        if now & 0x3FFFF800:  # a 29-bit identifier (bit 29) or bits 11-28: not an 11-bit CAN identifier
            raise ProfileMismatch(f"its EMCY is on 0x{now & 0x1FFFFFFF:X} (0x1014 = 0x{now:08X}: not an 11-bit identifier) "
                                  f"and it refused {refused}: rpmctl's bus is 11-bit; set 0x1014 to 0x{want:03X} with "
                                  "the vendor's tool", node.id, "COB-ID EMCY (0x1014)", index=0x1014)
        taken = self.hw._cob_ids_in_use(node.id)
        if ident in taken:
            raise ProfileMismatch(f"its EMCY is on 0x{ident:03X} (0x1014 = 0x{now:08X}, refused {refused}), "
                                  f"which rpmctl's {taken[ident]} uses: set 0x1014 to 0x{want:03X} with the vendor's "
                                  "tool", node.id, "COB-ID EMCY (0x1014)", index=0x1014)
        self.rep["emcy_cob_id"] = f"0x{ident:03X}"
        self.hw._listen_emcy(self.i, ident)
        msg = (f"node {node.id} ({self.spec.name}): EMCY on 0x{ident:03X}, not 0x{want:03X} (the drive refused "
               f"{refused}): listened to there")
        self.rep["warnings"].append(msg)
        log.warning("%s", msg)

    def reactions(self) -> None:
        r = self.spec.reactions
        for index, sub, fmt, name, attr, severity in REACTIONS:
            if self.exists(index, sub):
                self.write(index, sub, fmt, getattr(r, attr), name, why="the drive's own reaction (drives.yaml)")
            else:
                consequence = {
                    0x6007: "what the drive does when the master is lost is unknown; rpmctl requires a stop",
                    0x605A: "the quick stop behaviour is the drive's fixed one",
                    0x605E: "the fault reaction is the drive's fixed one",
                    0x1029: "the NMT reaction to a communication error is the drive's fixed one",
                }.get(index, "the drive's fixed behaviour applies")
                self.missing(index, sub, name, severity, consequence)

    def sync_timing(self) -> None:
        cfg = self.hw.config
        period_us = int(round(cfg.period_s * 1e6))
        if self.exists(0x1005, 0):  # the drive must consume SYNC on 0x080 (bit 30 = 0: it does not produce it)
            cob = self.read(0x1005, 0, "<I", "COB-ID SYNC", hex_=True)
            if (cob & 0x7FF) != pdo.SYNC_COB_ID or cob & (1 << 30):
                self.write(0x1005, 0, "<I", pdo.SYNC_COB_ID, "COB-ID SYNC", why="SYNC consumer on 0x080", hex_=True)
        if self.exists(0x1007, 0):  # a non-zero window drops RPDOs that arrive late after the SYNC
            if self.up(0x1007, 0, "<I", "synchronous window length") != 0:
                self.write(0x1007, 0, "<I", 0, "synchronous window length",
                           why="0: no window (late RPDOs are applied at the next SYNC, not dropped)")
        watch = getattr(self.spec, "sync_supervision", True)
        self.rep["sync_period_us_raw"] = 0
        if self.exists(0x1006, 0):
            if watch:
                self.write(0x1006, 0, "<I", period_us, "communication cycle period",
                           why="the drive supervises SYNC (drives.yaml sync_supervision: true): SYNC missing for the "
                               "drive's window is a communication error (0x6007); cleared at shutdown")
                self.rep["sync_period_us_raw"] = period_us
            else:
                self.write(0x1006, 0, "<I", 0, "communication cycle period",
                           why="drives.yaml sync_supervision: false: the drive does not supervise SYNC (the "
                               "heartbeat consumer 0x1016 is the watch on the master)")
        else:
            self.missing(0x1006, 0, "communication cycle period", "info",
                         "the drive does not supervise SYNC; the heartbeat consumer is the only watch on the master")
        if self.exists(0x60C2, 1):
            v, e = interpolation_period(cfg.period_s)
            # index first: value and index only mean the period together, and a drive may
            # check the pair at each write (1 x 10^-4 would be an out-of-range 100 us on the way)
            self.write(0x60C2, 2, "<b", e, "interpolation time index")
            err = interpolation_period_error(cfg.period_s)
            if err < 1e-6:
                why = f"{v} x 10^{e} s = the loop period"
            else:  # a rate whose period 0x60C2 cannot express: the nearest, and said so
                why = (f"{v} x 10^{e} s, the nearest 0x60C2 can express to the loop period "
                       f"{cfg.period_s * 1e3:.6g} ms ({err * 100:.2g} % off)")
                msg = (f"node {self.node.id} ({self.spec.name}): 0x60C2 interpolation period {v} x 10^{e} s is "
                       f"{err * 100:.2g} % off the loop period {cfg.period_s * 1e3:.6g} ms (an UNSIGNED8 value "
                       "cannot express it): a drive that interpolates over it or checks SYNC against it is off "
                       "by as much; a control.rate_hz whose period is a whole number of 10 us avoids it")
                self.rep["warnings"].append(msg)
                log.warning("%s", msg)
            self.write(0x60C2, 1, "<B", v, "interpolation time period value", why=why)
        else:
            self.missing(0x60C2, 0, "interpolation time period", "info", "the drive assumes its own cycle time")

    def drive_limits_and_heartbeat(self) -> None:
        cfg, spec = self.hw.config, self.spec
        self.write(0x6072, 0, "<H", spec.max_torque_permille, "max torque")
        consumer_ms = int(round(cfg.master_heartbeat_ms * cfg.heartbeat_timeout_factor))
        self.write(0x1017, 0, "<H", cfg.drive_heartbeat_ms, "producer heartbeat time")
        if not self.exists(0x1016, 1):
            self.missing(0x1016, 1, "consumer heartbeat time", "error",
                         "the drive cannot watch the master: a dead host would leave it running")
        self.write(0x1016, 1, "<I", (cfg.master_node_id << 16) | consumer_ms, "consumer heartbeat time",
                   why=f"watch master node {cfg.master_node_id}: {consumer_ms} ms")

    def mode(self) -> None:
        cfg, node = self.hw.config, self.node
        self.write(0x6071, 0, "<h", 0, "target torque")
        if self.exists(0x60B2, 0):  # CiA 402: the torque demand is 0x6071 + 0x60B2 in the torque modes
            # read, and written only when not 0 (on some drives 0x60B2 is a PDO input that SDO cannot write)
            was = self._read_or_none(0x60B2, "<h", "torque offset", "the torque offset is not checked")
            if was:
                nm = was * self.spec.units.motor_rated_torque_mnm / 1e6
                try:
                    self.write(0x60B2, 0, "<h", 0, "torque offset",
                               why=f"rpmctl's 0x6071 is the whole torque demand (it was {was} per mille)")
                except HalInitError as err:
                    if not _refusal(err):
                        raise
                    raise ProfileMismatch(f"0x60B2 torque offset is {was} per mille ({nm:.3g} N*m at the motor) and the "
                                          f"drive refuses to clear it ({err}): it would be added to every torque "
                                          "rpmctl commands; clear it with the vendor's tool", node.id,
                                          "torque offset (0x60B2)", index=0x60B2) from err
                msg = (f"node {node.id} ({self.spec.name}): 0x60B2 torque offset was {was} per mille "
                       f"({nm:.3g} N*m at the motor), stored in the drive: cleared (it would have been added to every "
                       "torque rpmctl commands)")
                self.rep["warnings"].append(msg)
                log.warning("%s", msg)
        else:
            self.missing(0x60B2, 0, "torque offset", "info", "no offset: 0x6071 is the whole torque demand")
        self.hw._down(node, 0x6060, 0, "<b", CST_MODE, "mode of operation (0x6060)")
        deadline = time.monotonic() + cfg.state_timeout_s
        while True:
            shown = self.up(0x6061, 0, "<b", "mode display")
            if shown == CST_MODE:
                break
            if time.monotonic() > deadline:
                raise HalInitError(f"0x6061 shows mode {shown}, not {CST_MODE} (cyclic synchronous torque)",
                                   node.id, "mode of operation (0x6060)")
            time.sleep(0.005)
        self.rep["written"].append({"object": "0x6060", "sub": 0, "name": "modes of operation", "written": CST_MODE,
                                    "read_back": shown, "ok": True, "why": "cyclic synchronous torque (0x6061 confirms)"})
        self.rep["position_counts"] = self.up(0x6064, 0, "<i", "position actual")
        self.rep["statusword"] = self.up(0x6041, 0, "<H", "statusword")


class ReadBackMismatch(HalInitError):
    """A write the drive took without an abort, and reads back otherwise."""


# a lasting no (not a state that passes: 0x08000021 local control, 0x08000022 device state are
# not here; a retry, exit 1, may get through)
_REFUSALS = (0x06010000, 0x06010002,  # unsupported access, read only
             0x06040043, 0x06040047,  # general parameter / internal incompatibility
             0x06090030, 0x06090031, 0x06090032, 0x06090036,  # value range (exceeded, too high, too low, max < min)
             0x08000000, 0x08000020)  # general error; cannot be stored or transferred


def _refusal(err: HalInitError) -> bool:
    """The drive answered a write with no: an SDO abort for access, range or state, or a value
    read back other than written.  An SDO timeout or a bus error is not an answer."""
    if isinstance(err, ReadBackMismatch):
        return True
    cause = _abort_of(err)
    return isinstance(cause, SdoAbortedError) and cause.code in _REFUSALS


def _abort_of(err: BaseException):
    """The SDO abort (or the communication failure) behind a HalInitError, else None."""
    cause = err.__cause__
    while cause is not None and not isinstance(cause, (SdoAbortedError, SdoCommunicationError, OSError, can.CanError)):
        cause = cause.__cause__
    return cause


def _show(v, hex_: bool = False):
    return f"0x{v:08X}" if isinstance(v, int) and (hex_ or v > 0xFFFF) else v


def commission_drive(hw, i: int, spec, node) -> dict:
    c = _Commissioner(hw, spec, node, i)
    c.identity()
    c.units()
    c.pdos()
    c.emcy()
    c.reactions()
    c.sync_timing()
    c.drive_limits_and_heartbeat()
    c.mode()
    c.rep["tpdo_frames_per_sync"] = len(c.rep["tpdos_per_sync"])
    return c.rep
