"""The cyclic frames, described once: the master writes this mapping by SDO, the
simulated drives read it back from their object dictionary, and both pack and unpack
the frames with the same :mod:`struct` formats.

Why raw frames: canopen's PDO objects cost about 46 us per cycle on the master against
about 1.6 us for the same frames packed with struct (FACTS.md; ``benchmarks`` measures
both).  canopen still does everything acyclic: NMT, SDO, heartbeat, EMCY.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Iterable

SYNC_COB_ID = 0x080
NMT_COB_ID = 0x000
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
HEARTBEAT_BASE = 0x700

RPDO1_COMM, RPDO1_MAP = 0x1400, 0x1600
TPDO1_COMM, TPDO1_MAP = 0x1800, 0x1A00
SYNCHRONOUS = 1  # transmission type: every SYNC
PDO_DISABLED = 1 << 31


@dataclass(frozen=True)
class Field:
    name: str
    index: int
    subindex: int
    code: str  # struct code, little endian

    @property
    def bits(self) -> int:
        return struct.calcsize("<" + self.code) * 8

    @property
    def mapping(self) -> int:
        """The 32-bit mapping entry written into 0x16xx / 0x1Axx."""
        return (self.index << 16) | (self.subindex << 8) | self.bits


FIELDS: dict[str, Field] = {
    f.name: f
    for f in (
        Field("controlword", 0x6040, 0, "H"),
        Field("target_torque", 0x6071, 0, "h"),
        Field("statusword", 0x6041, 0, "H"),
        Field("position_actual", 0x6064, 0, "i"),
        Field("velocity_actual", 0x606C, 0, "i"),
        Field("torque_actual", 0x6077, 0, "h"),
        Field("mode_of_operation", 0x6060, 0, "b"),
        Field("mode_display", 0x6061, 0, "b"),
    )
}
BY_MAPPING = {f.mapping: f for f in FIELDS.values()}

RPDO_FIELDS = ("controlword", "target_torque")
DEFAULT_TPDO_FIELDS = ("statusword", "position_actual")


@dataclass(frozen=True)
class PdoLayout:
    """One direction's frame: the fields in order, and the struct that packs them."""

    fields: tuple[str, ...]

    def __post_init__(self):
        for name in self.fields:
            if name not in FIELDS:
                raise ValueError(f"unknown PDO field {name!r}; known: {', '.join(FIELDS)}")
        if self.size > 8:
            raise ValueError(f"PDO fields {self.fields} need {self.size} bytes; a CAN frame holds 8")

    @property
    def struct(self) -> struct.Struct:
        return struct.Struct("<" + "".join(FIELDS[n].code for n in self.fields))

    @property
    def size(self) -> int:
        return struct.calcsize("<" + "".join(FIELDS[n].code for n in self.fields))

    @property
    def mappings(self) -> tuple[int, ...]:
        return tuple(FIELDS[n].mapping for n in self.fields)

    @classmethod
    def from_mappings(cls, entries: Iterable[int]) -> "PdoLayout":
        names = []
        for e in entries:
            if e not in BY_MAPPING:
                raise ValueError(f"mapping entry 0x{e:08X} is not a known object")
            names.append(BY_MAPPING[e].name)
        return cls(tuple(names))


def frame_bits(data_bytes: int, worst_case_stuffing: bool = True) -> int:
    """Bits on the wire of a standard (11-bit) data frame, with interframe space.

    47 bits of overhead + 8 per data byte; worst-case stuffing adds one bit per four of
    the 34 + 8n stuffable bits (SOF to CRC).
    """
    bits = 47 + 8 * data_bytes
    if worst_case_stuffing:
        bits += (34 + 8 * data_bytes - 1) // 4
    return bits


def cycle_bits(tpdo: PdoLayout, rpdo: PdoLayout = PdoLayout(RPDO_FIELDS), drives: int = 3, worst_case_stuffing=True) -> int:
    """One control cycle: SYNC + an RPDO and a TPDO per drive."""
    return frame_bits(0, worst_case_stuffing) + drives * (
        frame_bits(rpdo.size, worst_case_stuffing) + frame_bits(tpdo.size, worst_case_stuffing)
    )


def bus_load(rate_hz: float, bitrate: int, tpdo: PdoLayout, *, drives: int = 3, heartbeat_hz: float = 20.0,
             worst_case_stuffing: bool = True) -> float:
    """Fraction of the bus the cyclic traffic and the heartbeats (all nodes) take."""
    bits = rate_hz * cycle_bits(tpdo, drives=drives, worst_case_stuffing=worst_case_stuffing)
    bits += heartbeat_hz * (drives + 1) * frame_bits(1, worst_case_stuffing)
    return bits / bitrate


def frames_per_sync(report: list[dict]) -> dict:
    """From ``hw.commissioning_report()``: the frames each SYNC causes, per drive and in all."""
    per_drive = {d["node_id"]: {"tpdo": len(d.get("tpdos_per_sync", ())), "rpdo": len(d.get("rpdos_per_sync", ()))}
                 for d in report}
    return {"per_drive": per_drive, "sync": 1,
            "tpdo": sum(v["tpdo"] for v in per_drive.values()), "rpdo": sum(v["rpdo"] for v in per_drive.values())}


def cycle_bits_from_report(report: list[dict], worst_case_stuffing: bool = True) -> int:
    """One control cycle as commissioned: SYNC, then exactly the RPDOs and TPDOs the report
    lists for each drive (their sizes as mapped)."""
    bits = frame_bits(0, worst_case_stuffing)
    for d in report:
        for p in list(d.get("tpdos_per_sync", ())) + list(d.get("rpdos_per_sync", ())):
            bits += frame_bits(int(p["bytes"]), worst_case_stuffing)
    return bits


def bus_load_from_report(report: list[dict], rate_hz: float, bitrate: int, *, heartbeat_hz: float = 20.0,
                         master_heartbeat_hz: float | None = None, worst_case_stuffing: bool = True) -> float:
    """Fraction of the bus taken by the cyclic frames the commissioning report expects, plus
    the heartbeats (every drive's at ``heartbeat_hz``, the master's at ``master_heartbeat_hz``,
    default the same).  ``rpmctl check`` / ``rpmctl drives`` count exactly these frames."""
    bits = rate_hz * cycle_bits_from_report(report, worst_case_stuffing)
    mhb = heartbeat_hz if master_heartbeat_hz is None else master_heartbeat_hz
    bits += (heartbeat_hz * len(report) + mhb) * frame_bits(1, worst_case_stuffing)
    return bits / bitrate


def planned_report(node_ids, tpdo_fields=DEFAULT_TPDO_FIELDS) -> list[dict]:
    """The per-SYNC frames the master commissions (the ``tpdos_per_sync`` /
    ``rpdos_per_sync`` part of a commissioning report), computed without a bus: what
    ``rpmctl check`` counts before any drive is connected."""
    t, r = PdoLayout(tuple(tpdo_fields)), PdoLayout(RPDO_FIELDS)
    return [{"node_id": n,
             "tpdos_per_sync": [{"pdo": "TPDO1", "cob_id": f"0x{TPDO1_BASE + n:03X}", "bytes": t.size,
                                 "fields": list(t.fields), "transmission_type": SYNCHRONOUS}],
             "rpdos_per_sync": [{"pdo": "RPDO1", "cob_id": f"0x{RPDO1_BASE + n:03X}", "bytes": r.size,
                                 "fields": list(r.fields), "transmission_type": SYNCHRONOUS}]}
            for n in node_ids]
