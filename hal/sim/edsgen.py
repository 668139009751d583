"""Write CiA 306 EDS files for CiA 402 servo drive models (the simulator's drive models,
and the generic EDS the master ships for the built-in profile).

A model is a plain description: which objects exist, their factory defaults and the
default PDO set.  ``python -m rpmctl_hal.sim.edsgen`` rewrites the built-in files in
``rpmctl_profiles`` (``drive.eds``, ``sim/drive-a.eds``, ``sim/drive-b.eds``); tests use
:func:`write_eds` to make odd models.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

U8, U16, U32, I8, I16, I32 = 0x0005, 0x0006, 0x0007, 0x0002, 0x0003, 0x0004

# mappable objects: index -> (name, type, access)
DRIVE_OBJECTS = {
    0x603F: ("Error code", U16, "ro", False),
    0x6040: ("Controlword", U16, "rw", True),
    0x6041: ("Statusword", U16, "ro", True),
    0x6060: ("Modes of operation", I8, "rw", True),
    0x6061: ("Modes of operation display", I8, "ro", True),
    0x6064: ("Position actual value", I32, "ro", True),
    0x606C: ("Velocity actual value", I32, "ro", True),
    0x6071: ("Target torque", I16, "rw", True),
    0x6072: ("Max torque", U16, "rw", False),
    0x6076: ("Motor rated torque", U32, "rw", False),
    0x6077: ("Torque actual value", I16, "ro", True),
    0x6502: ("Supported drive modes", U32, "ro", False),
}
# value ranges a drive enforces (LowLimit / HighLimit in the EDS): (index, sub) -> (low, high)
LIMITS = {
    (0x6072, 0): (0, 5000),  # max torque, per mille of 0x6076: the power stage's peak
    (0x6076, 0): (10, 100_000),  # motor rated torque, mN*m
    (0x60C2, 1): (1, 255),  # interpolation time period value
    (0x60C2, 2): (-6, -1),  # interpolation time index (10^-6 .. 10^-1 s)
    (0x1006, 0): (0, 100_000),  # communication cycle period, us
}
OPTION_CODES = {  # index -> name (INTEGER16, rw)
    0x6007: "Abort connection option code",
    0x605A: "Quick stop option code",
    0x605B: "Shutdown option code",
    0x605C: "Disable operation option code",
    0x605E: "Fault reaction option code",
}


@dataclass
class Pdo:
    cob_offset: int  # 0x180, 0x280, ... (the node id is added)
    entries: tuple[int, ...]  # mapping entries (index << 16 | sub << 8 | bits)
    transmission: int = 1
    valid: bool = True
    rtr_bit: bool = True  # TPDO: bit 30 set in the default COB-ID


@dataclass
class DriveModelEds:
    product: str
    vendor_id: int = 0x000005A1
    product_code: int = 0x402
    rpdos: list = field(default_factory=list)
    tpdos: list = field(default_factory=list)
    options: dict = field(default_factory=dict)  # index -> default (absent index: the object is absent)
    error_behaviour: Optional[int] = 0  # 0x1029 sub1; None: no 0x1029
    has_1006: bool = True
    has_60c2: bool = True
    has_608f: bool = True
    has_6091: bool = True
    has_6092: bool = True  # feed constant: with it the drive scales 0x6064 (CiA 402 factor group)
    sync_window_us: Optional[int] = None  # 0x1007 synchronous window length (default); None: no 0x1007
    has_607e: bool = True
    has_60b2: bool = True  # torque offset, added to 0x6071 in CST
    torque_offset_rw: bool = True  # False: 0x60B2 not writable by SDO (a PDO-only input on some drives)
    emcy_cob_rw: bool = True  # 0x1014 writable (bits 0-10 only while bit 31 = 1, CiA 301)
    description: str = ""


def _m(index: int, bits: int, sub: int = 0) -> int:
    return (index << 16) | (sub << 8) | bits


CW, TQ, MODE = _m(0x6040, 16), _m(0x6071, 16), _m(0x6060, 8)
SW, POS, VEL, TQA, MODED = _m(0x6041, 16), _m(0x6064, 32), _m(0x606C, 32), _m(0x6077, 16), _m(0x6061, 8)

MODEL_A = DriveModelEds(
    product="rpmctl sim servo A (CiA 402, CST; default TPDOs with velocity and torque)",
    product_code=0x0402_000A,
    rpdos=[Pdo(0x200, (CW, TQ), 1), Pdo(0x300, (CW, MODE), 255), Pdo(0x400, (TQ,), 255), Pdo(0x500, (CW,), 255)],
    tpdos=[Pdo(0x180, (SW,), 255), Pdo(0x280, (SW, POS), 1), Pdo(0x380, (VEL, TQA), 1), Pdo(0x480, (POS, VEL), 1)],
    options={0x6007: 1, 0x605A: 2, 0x605B: 0, 0x605C: 1, 0x605E: 2},
    error_behaviour=0,
    description="4 RPDO + 4 TPDO valid at boot; 0x6007 = 1 (fault); 0x1006, 0x60C2, 0x608F, 0x6091, 0x607E, "
                "0x60B2 present; 0x1014 writable; TPDO COB-IDs must have bit 30 set (no RTR)",
)
MODEL_B = DriveModelEds(
    product="rpmctl sim servo B (CiA 402, CST; 8 TPDOs, no SYNC supervision)",
    product_code=0x0402_000B,
    rpdos=[Pdo(0x200, (CW, MODE), 255), Pdo(0x300, (CW, TQ), 1), Pdo(0x400, (CW,), 255, valid=False),
           Pdo(0x500, (CW,), 255, valid=False)],
    tpdos=[Pdo(0x180, (SW, POS), 1, rtr_bit=False), Pdo(0x280, (SW, MODED), 255, rtr_bit=False),
           Pdo(0x380, (POS, VEL), 1, rtr_bit=False), Pdo(0x480, (SW,), 255, valid=False, rtr_bit=False),
           # TPDO5..8 beyond the CiA 301 default COB-IDs: at 0x680 + node.. (vendor choice)
           Pdo(0x1A0, (TQA,), 1, rtr_bit=False), Pdo(0x2A0, (VEL,), 255, valid=False, rtr_bit=False),
           Pdo(0x3A0, (SW,), 255, valid=False, rtr_bit=False), Pdo(0x4A0, (SW,), 255, valid=False, rtr_bit=False)],
    options={0x6007: 0, 0x605A: 6, 0x605C: 1, 0x605E: 0},
    error_behaviour=0,
    has_1006=False, has_60c2=False, has_608f=False, has_6091=False, has_6092=False, has_607e=True,
    has_60b2=False, emcy_cob_rw=False, sync_window_us=400,
    description="RPDO1-2 and TPDO1-3 + TPDO5 valid at boot; 0x6007 = 0 (keeps the last torque!), 0x605A = 6 "
                "(stays in QUICK STOP ACTIVE), 0x605E = 0; no 0x1006, 0x60C2, 0x608F, 0x6091, 0x605B; accepts RTR; "
                "0x1007 = 400 us (drops synchronous RPDOs that arrive later after the SYNC); no 0x60B2; 0x1014 read-only",
)
# the generic EDS the master ships: every object rpmctl knows, 4 + 4 PDOs
MASTER_GENERIC = DriveModelEds(
    product="generic CiA 402 servo drive (cyclic synchronous torque) as rpmctl configures it",
    rpdos=[Pdo(0x200, (CW, TQ), 1), Pdo(0x300, (CW,), 255), Pdo(0x400, (CW,), 255), Pdo(0x500, (CW,), 255)],
    tpdos=[Pdo(0x180, (SW, POS), 1), Pdo(0x280, (SW,), 255), Pdo(0x380, (SW,), 255), Pdo(0x480, (SW,), 255)],
    options={0x6007: 1, 0x605A: 2, 0x605B: 0, 0x605C: 1, 0x605E: 2},
    description="the objects rpmctl reads and writes; the master probes the drive for the rest",
)


class _Writer:
    def __init__(self):
        self.sections: list[tuple[str, list[str]]] = []
        self.objects: list[int] = []

    def var(self, key: str, name: str, dtype: int, access: str, default, mappable: bool = False):
        d = f"0x{default:X}" if isinstance(default, int) and not isinstance(default, bool) and default >= 0 else str(default)
        index, _, sub = key.partition("sub")
        lim = LIMITS.get((int(index, 16), int(sub or 0)))
        extra = [f"LowLimit={lim[0]}", f"HighLimit={lim[1]}"] if lim else []
        self.sections.append((key, [f"ParameterName={name}", "ObjectType=0x7", f"DataType=0x{dtype:04X}",
                                    f"AccessType={access}", f"DefaultValue={d}", *extra, f"PDOMapping={int(mappable)}"]))

    def obj(self, index: int, name: str, dtype: int, access: str, default, mappable=False):
        self.objects.append(index)
        self.var(f"{index:04X}", name, dtype, access, default, mappable)

    def record(self, index: int, name: str, subs: list, kind: int = 0x9):
        self.objects.append(index)
        self.sections.append((f"{index:04X}", [f"ParameterName={name}", f"ObjectType=0x{kind:X}",
                                               f"SubNumber={len(subs)}"]))
        for sub, (sname, dtype, access, default, *rest) in subs:
            self.var(f"{index:04X}sub{sub}", sname, dtype, access, default, bool(rest and rest[0]))


def render(model: DriveModelEds, file_name: str) -> str:
    w = _Writer()
    w.obj(0x1000, "Device type", U32, "ro", 0x00020192)
    w.obj(0x1001, "Error register", U8, "ro", 0)
    w.record(0x1003, "Pre-defined error field", [(0, ("Number of errors", U8, "rw", 0))] +
             [(k, (f"Standard error field {k}", U32, "ro", 0)) for k in range(1, 5)], kind=0x8)
    w.obj(0x1005, "COB-ID SYNC", U32, "rw", 0x80)
    if model.has_1006:
        w.obj(0x1006, "Communication cycle period", U32, "rw", 0)
    if model.sync_window_us is not None:
        w.obj(0x1007, "Synchronous window length", U32, "rw", model.sync_window_us)
    w.obj(0x1014, "COB-ID EMCY", U32, "rw" if model.emcy_cob_rw else "ro", "$NODEID+0x80")
    w.record(0x1016, "Consumer heartbeat time", [(0, ("Number of entries", U8, "ro", 1)),
                                                  (1, ("Consumer heartbeat time 1", U32, "rw", 0))], kind=0x8)
    w.obj(0x1017, "Producer heartbeat time", U16, "rw", 0)
    w.record(0x1018, "Identity object", [(0, ("Number of entries", U8, "ro", 4)),
                                          (1, ("Vendor-ID", U32, "ro", model.vendor_id)),
                                          (2, ("Product code", U32, "ro", model.product_code)),
                                          (3, ("Revision number", U32, "ro", 1)),
                                          (4, ("Serial number", U32, "ro", 0))])
    if model.error_behaviour is not None:
        w.record(0x1029, "Error behaviour", [(0, ("Highest sub-index supported", U8, "ro", 1)),
                                              (1, ("Communication error", U8, "rw", model.error_behaviour))], kind=0x8)
    for k, p in enumerate(model.rpdos):
        cob = f"$NODEID+0x{p.cob_offset | (0 if p.valid else 0x80000000):X}"
        w.record(0x1400 + k, f"RPDO{k + 1} communication parameter",
                 [(0, ("Highest sub-index supported", U8, "ro", 2)), (1, ("COB-ID used by RPDO", U32, "rw", cob)),
                  (2, ("Transmission type", U8, "rw", p.transmission))])
    for k, p in enumerate(model.rpdos):
        w.record(0x1600 + k, f"RPDO{k + 1} mapping parameter", [(0, ("Number of mapped objects", U8, "rw", len(p.entries)))] +
                 [(j, (f"Mapped object {j}", U32, "rw", p.entries[j - 1] if j <= len(p.entries) else 0)) for j in range(1, 9)])
    for k, p in enumerate(model.tpdos):
        cob = f"$NODEID+0x{p.cob_offset | (0 if p.valid else 0x80000000) | (0x40000000 if p.rtr_bit else 0):X}"
        w.record(0x1800 + k, f"TPDO{k + 1} communication parameter",
                 [(0, ("Highest sub-index supported", U8, "ro", 5)), (1, ("COB-ID used by TPDO", U32, "rw", cob)),
                  (2, ("Transmission type", U8, "rw", p.transmission)), (3, ("Inhibit time", U16, "rw", 0)),
                  (5, ("Event timer", U16, "rw", 0))])
    for k, p in enumerate(model.tpdos):
        w.record(0x1A00 + k, f"TPDO{k + 1} mapping parameter", [(0, ("Number of mapped objects", U8, "rw", len(p.entries)))] +
                 [(j, (f"Mapped object {j}", U32, "rw", p.entries[j - 1] if j <= len(p.entries) else 0)) for j in range(1, 9)])
    for index, default in sorted(model.options.items()):
        w.obj(index, OPTION_CODES[index], I16, "rw", default)
    for index, (name, dtype, access, mappable) in DRIVE_OBJECTS.items():
        w.obj(index, name, dtype, access, 0, mappable)
    if model.has_607e:
        w.obj(0x607E, "Polarity", U8, "rw", 0)
    if model.has_60b2:
        w.obj(0x60B2, "Torque offset", I16, "rw" if model.torque_offset_rw else "ro", 0, True)
    if model.has_608f:
        w.record(0x608F, "Position encoder resolution", [(0, ("Highest sub-index supported", U8, "ro", 2)),
                                                          (1, ("Encoder increments", U32, "ro", 0)),
                                                          (2, ("Motor revolutions", U32, "ro", 1))], kind=0x8)
    if model.has_6091:
        w.record(0x6091, "Gear ratio", [(0, ("Highest sub-index supported", U8, "ro", 2)),
                                         (1, ("Motor revolutions", U32, "rw", 1)),
                                         (2, ("Shaft revolutions", U32, "rw", 1))], kind=0x8)
    if model.has_6092:
        w.record(0x6092, "Feed constant", [(0, ("Highest sub-index supported", U8, "ro", 2)),
                                            (1, ("Feed", U32, "rw", 1)),
                                            (2, ("Shaft revolutions", U32, "rw", 1))], kind=0x8)
    if model.has_60c2:
        w.record(0x60C2, "Interpolation time period", [(0, ("Highest sub-index supported", U8, "ro", 2)),
                                                        (1, ("Interpolation time period value", U8, "rw", 1)),
                                                        (2, ("Interpolation time index", I8, "rw", -3))])
    objs = sorted(w.objects)
    mandatory = [o for o in objs if o in (0x1000, 0x1001, 0x1018)]
    optional = [o for o in objs if o not in mandatory]
    head = [
        "[FileInfo]", f"FileName={file_name}", "FileVersion=1", "FileRevision=0", "EDSVersion=4.0",
        f"Description={model.description or model.product}", "CreatedBy=rpmctl_hal.sim.edsgen", "",
        "[DeviceInfo]", "VendorName=rpmctl", f"VendorNumber=0x{model.vendor_id:08X}", f"ProductName={model.product}",
        f"ProductNumber=0x{model.product_code:08X}", "RevisionNumber=1",
        *[f"BaudRate_{b}=1" for b in (10, 20, 50, 125, 250, 500, 800, 1000)],
        "SimpleBootUpMaster=0", "SimpleBootUpSlave=1", "Granularity=8", "DynamicChannelsSupported=0",
        "GroupMessaging=0", f"NrOfRXPDO={len(model.rpdos)}", f"NrOfTXPDO={len(model.tpdos)}", "LSS_Supported=0", "",
        "[DummyUsage]", *[f"Dummy000{k}=0" for k in range(1, 8)], "",
        "[MandatoryObjects]", f"SupportedObjects={len(mandatory)}",
        *[f"{k}=0x{o:04X}" for k, o in enumerate(mandatory, 1)], "",
        "[OptionalObjects]", f"SupportedObjects={len(optional)}",
        *[f"{k}=0x{o:04X}" for k, o in enumerate(optional, 1)], "",
        "[ManufacturerObjects]", "SupportedObjects=0", "",
    ]
    body = []
    for key, lines in w.sections:
        body += [f"[{key}]", *lines, ""]
    return "\n".join(head + body)


def write_eds(model: DriveModelEds, path) -> Path:
    path = Path(path)
    path.write_text(render(model, path.name))
    return path


def main() -> None:  # pragma: no cover - a maintenance tool
    from rpmctl_profiles import PROFILES_DIR

    write_eds(MASTER_GENERIC, PROFILES_DIR / "drive.eds")
    write_eds(MODEL_A, PROFILES_DIR / "sim" / "drive-a.eds")
    write_eds(MODEL_B, PROFILES_DIR / "sim" / "drive-b.eds")


if __name__ == "__main__":  # pragma: no cover
    main()
