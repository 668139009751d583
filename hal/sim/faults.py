"""Fault injection for the simulator, scriptable at a cycle or at a simulated time.

Kinds: ``drive_fault`` (EMCY ``code``, default 0x2310 over-current), ``heartbeat_loss``
(the drive stops producing heartbeats), ``drop_tpdo`` (``count`` TPDOs not sent),
``encoder_glitch`` (``value`` rad added to the reading from then on), ``torque_limit``
(the drive caps its torque at ``value`` per mille), ``bus_error`` (an error frame:
``code`` 0x40 bus off, else error passive).  ``node`` None means every drive.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Optional

KINDS = ("drive_fault", "heartbeat_loss", "drop_tpdo", "encoder_glitch", "torque_limit", "bus_error",
         "loop_stall", "send_error")
# host-side faults: they work on every bus, simulated or real (the loop thread blocks for
# ``value`` s; the master's bus ``send()`` raises from then on)
HOST_KINDS = ("loop_stall", "send_error")


@dataclass(frozen=True)
class FaultEvent:
    kind: str
    at_cycle: Optional[int] = None
    at_time_s: Optional[float] = None
    node: Optional[int] = None
    code: int = 0
    count: int = 1
    value: float = 0.0

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"fault kind {self.kind!r} unknown; allowed: {', '.join(KINDS)}")
        if (self.at_cycle is None) == (self.at_time_s is None):
            raise ValueError("a fault event needs exactly one of at_cycle and at_time_s")

    @classmethod
    def parse(cls, spec: str) -> "FaultEvent":
        """``kind@cycle[:key=value,...]`` or ``kind@1.5s[:...]``, e.g.
        ``drive_fault@2000:node=2,code=0x2310``."""
        head, _, tail = spec.partition(":")
        kind, _, when = head.partition("@")
        if not when:
            raise ValueError(f"fault {spec!r}: expected kind@cycle or kind@<time>s")
        kw: dict = {}
        if when.endswith("s"):
            kw["at_time_s"] = float(when[:-1])
        else:
            kw["at_cycle"] = int(when)
        for item in filter(None, tail.split(",")):
            k, _, v = item.partition("=")
            if k in ("node", "code", "count"):
                kw[k] = int(v, 0)
            elif k == "value":
                kw[k] = float(v)
            else:
                raise ValueError(f"fault {spec!r}: unknown key {k!r} (node, code, count, value)")
        return cls(kind=kind.strip(), **kw)


class FaultScript:
    def __init__(self, events: Iterable[FaultEvent] = ()):
        self._pending = sorted(events, key=lambda e: (e.at_cycle if e.at_cycle is not None else 0, e.at_time_s or 0.0))
        self.fired: list[tuple[int, FaultEvent]] = []

    def add(self, event: FaultEvent) -> None:
        self._pending.append(event)

    def due(self, cycle: int, sim_time: float) -> list[FaultEvent]:
        if not self._pending:
            return []
        out = [e for e in self._pending if (e.at_cycle is not None and cycle >= e.at_cycle) or
               (e.at_time_s is not None and sim_time >= e.at_time_s)]
        if out:
            self._pending = [e for e in self._pending if e not in out]
            self.fired.extend((cycle, e) for e in out)
        return out
