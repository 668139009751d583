"""Commissioning one CiA 402 drive by SDO: everything written is read back and reported.

Called by :meth:`CanopenHardware.configure` after the NMT reset, with the drive in
PRE-OPERATIONAL.  The report (plain dicts) is what ``rpmctl drives --json`` shows.
"""

from __future__ import annotations

import configparser
import logging
import struct
import time
from pathlib import Path

import canopen

from ..errors import HalConfigError, HalInitError
from . import pdo

log = logging.getLogger(__name__)

CST_MODE = 10
CST_SUPPORTED_BIT = 1 << 9


def load_od(eds: str, node_id: int):
    """The drive's object dictionary from its EDS; a missing or malformed file is a
    HalConfigError naming the file (canopen raises configparser/KeyError/ValueError...)."""
    p = Path(eds)
    if not p.is_file():
        raise HalConfigError(f"{eds}: EDS file not found")
    try:
        od = canopen.import_od(str(p), node_id)
    except (configparser.Error, KeyError, ValueError, TypeError, UnicodeDecodeError, OSError, IndexError) as err:
        raise HalConfigError(f"{eds}: not a valid EDS: {type(err).__name__}: {err}") from err
    for need in (0x1000, 0x1018, 0x6040, 0x6041):
        if need not in od:
            raise HalConfigError(f"{eds}: not a CiA 402 drive EDS: object 0x{need:04X} is missing")
    return od


def commission_drive(hw, i: int, spec, node) -> dict:
    cfg = hw.config
    up, down = hw._up, hw._down
    rep: dict = {"node_id": spec.node_id, "name": spec.name, "written": [], "missing": [], "warnings": [],
                 "pdos_disabled": [], "tpdos_per_sync": [], "rpdos_per_sync": []}
    ident = {}
    for sub, key in ((1, "vendor_id"), (2, "product_code"), (3, "revision"), (4, "serial")):
        ident[key] = up(node, 0x1018, sub, "<I", "identity (0x1018)")
    rep["identity_raw"] = ident
    rep["identity"] = {k: f"0x{v:08X}" for k, v in ident.items()}
    modes = up(node, 0x6502, 0, "<I", "supported modes (0x6502)")
    rep["supported_modes_raw"] = modes
    if not modes & CST_SUPPORTED_BIT:
        raise HalInitError(
            f"drive does not support cyclic synchronous torque: 0x6502 = 0x{modes:08X}, bit 9 clear",
            node.id, "supported modes (0x6502)")
    rated = up(node, 0x6076, 0, "<I", "motor rated torque (0x6076)")
    want = spec.units.motor_rated_torque_mnm
    if abs(rated - want) > 0.01 * want:
        raise HalInitError(
            f"0x6076 motor rated torque is {rated} mN*m but the profile says {want:g} mN*m: torque units "
            "would be wrong; fix drives.motor_rated_torque_mnm", node.id, "motor rated torque (0x6076)")
    down(node, 0x6072, 0, "<H", spec.max_torque_permille, "max torque (0x6072)")

    step = "PDO mapping"
    for comm, mapping, cob, layout in (
        (pdo.RPDO1_COMM, pdo.RPDO1_MAP, pdo.RPDO1_BASE + node.id, pdo.PdoLayout(pdo.RPDO_FIELDS)),
        (pdo.TPDO1_COMM, pdo.TPDO1_MAP, pdo.TPDO1_BASE + node.id, hw._tpdo),
    ):
        down(node, comm, 1, "<I", cob | pdo.PDO_DISABLED, step)
        down(node, mapping, 0, "<B", 0, step)
        for k, entry in enumerate(layout.mappings, start=1):
            down(node, mapping, k, "<I", entry, step)
        down(node, mapping, 0, "<B", len(layout.mappings), step)
        down(node, comm, 2, "<B", pdo.SYNCHRONOUS, step)
        down(node, comm, 1, "<I", cob, step)
    rep["tpdos_per_sync"] = [{"cob_id": f"0x{pdo.TPDO1_BASE + node.id:03X}", "bytes": hw._tpdo.size,
                              "fields": list(hw._tpdo.fields)}]
    rep["rpdos_per_sync"] = [{"cob_id": f"0x{pdo.RPDO1_BASE + node.id:03X}", "bytes": 4, "fields": list(pdo.RPDO_FIELDS)}]

    consumer_ms = int(round(cfg.master_heartbeat_ms * cfg.heartbeat_timeout_factor))
    down(node, 0x1017, 0, "<H", cfg.drive_heartbeat_ms, "heartbeat producer (0x1017)")
    down(node, 0x1016, 1, "<I", (cfg.master_node_id << 16) | consumer_ms, "heartbeat consumer (0x1016)")

    down(node, 0x6071, 0, "<h", 0, "target torque (0x6071)")
    down(node, 0x6060, 0, "<b", CST_MODE, "mode of operation (0x6060)")
    deadline = time.monotonic() + cfg.state_timeout_s
    while True:
        shown = up(node, 0x6061, 0, "<b", "mode display (0x6061)")
        if shown == CST_MODE:
            break
        if time.monotonic() > deadline:
            raise HalInitError(f"0x6061 shows mode {shown}, not {CST_MODE} (cyclic synchronous torque)",
                               node.id, "mode of operation (0x6060)")
        time.sleep(0.005)
    rep["position_counts"] = up(node, 0x6064, 0, "<i", "position actual (0x6064)")
    rep["statusword"] = up(node, 0x6041, 0, "<H", "statusword (0x6041)")
    return rep
