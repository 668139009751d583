"""Fault injection, scriptable at a cycle or at a time (the simulated clock for the
simulator's faults, the loop's clock for the host-side ones).

Simulator kinds: ``drive_fault`` (EMCY ``code``, default 0x2310 over-current),
``emcy_warning`` (an EMCY ``code``, default 0x4210 temperature, with statusword bit 7
"warning": the drive keeps running, as real drives do for temperature or voltage warnings),
``heartbeat_loss`` (the drive stops producing heartbeats), ``drop_tpdo`` (``count`` TPDOs
not sent), ``encoder_glitch`` (``value`` rad added to the reading from then on),
``torque_limit`` (the drive caps its torque at ``value`` per mille), ``bus_error`` (an
error frame: ``code`` 0x40 bus off, else error passive).  ``node`` None means every drive.

Host-side kinds work on every bus, simulated or real: ``loop_stall`` (the loop thread
blocks for ``value`` s; the runner does it) and ``send_error`` (the master's bus
``send()`` raises from then on; the HAL does it).
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass
from typing import Iterable, Optional, Sequence

KINDS = ("drive_fault", "emcy_warning", "heartbeat_loss", "drop_tpdo", "encoder_glitch", "torque_limit", "bus_error",
         "loop_stall", "send_error")
HOST_KINDS = ("loop_stall", "send_error")

# the keys each kind takes (anything else is refused)
KEYS: dict[str, tuple[str, ...]] = {
    "drive_fault": ("node", "code"),
    "emcy_warning": ("node", "code"),
    "heartbeat_loss": ("node",),
    "drop_tpdo": ("node", "count"),
    "encoder_glitch": ("node", "value"),
    "torque_limit": ("node", "value"),
    "bus_error": ("code",),
    "loop_stall": ("value",),
    "send_error": (),
}
REQUIRED: dict[str, tuple[str, ...]] = {"loop_stall": ("value",), "encoder_glitch": ("value",), "torque_limit": ("value",)}
MAX_CYCLE = 100_000_000
MAX_TIME_S = 4 * 3600.0  # plans are refused beyond 4 h
VALUE_RANGE = {  # kind -> (low, high, unit)
    "loop_stall": (1e-4, 60.0, "s"),
    "encoder_glitch": (-2 * math.pi, 2 * math.pi, "rad"),
    "torque_limit": (0.0, 32767.0, "per mille"),
}
USAGE = "kind@CYCLE or kind@SECONDSs, then optionally :key=value,...  e.g. drive_fault@2000:node=2,code=0x2310"


def _suggest(word: str, options: Sequence[str]) -> str:
    close = difflib.get_close_matches(word, options, n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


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
            raise ValueError(f"fault kind {self.kind!r} unknown{_suggest(self.kind, KINDS)}; allowed: {', '.join(KINDS)}")
        if (self.at_cycle is None) == (self.at_time_s is None):
            raise ValueError("a fault event needs exactly one of at_cycle and at_time_s")
        if self.at_cycle is not None and not (isinstance(self.at_cycle, int) and 1 <= self.at_cycle <= MAX_CYCLE):
            raise ValueError(f"fault {self.kind}: cycle {self.at_cycle!r} out of range; allowed 1..{MAX_CYCLE}")
        if self.at_time_s is not None and not (math.isfinite(self.at_time_s) and 0.0 <= self.at_time_s <= MAX_TIME_S):
            raise ValueError(f"fault {self.kind}: time {self.at_time_s!r} s out of range; allowed 0..{MAX_TIME_S:g} s")
        if self.node is not None and not (isinstance(self.node, int) and 1 <= self.node <= 127):
            raise ValueError(f"fault {self.kind}: node {self.node!r} out of range; allowed 1..127 (a CANopen node id)")
        if not (0 <= self.code <= 0xFFFF):
            raise ValueError(f"fault {self.kind}: code 0x{self.code:X} out of range; allowed 0x0000..0xFFFF")
        if not (1 <= self.count <= 1_000_000):
            raise ValueError(f"fault {self.kind}: count {self.count} out of range; allowed 1..1000000")
        if not math.isfinite(self.value):
            raise ValueError(f"fault {self.kind}: value {self.value!r} must be a finite number")
        if self.kind in VALUE_RANGE:
            lo, hi, unit = VALUE_RANGE[self.kind]
            if not (lo <= self.value <= hi):
                raise ValueError(f"fault {self.kind}: value {self.value:g} {unit} out of range; allowed {lo:g}..{hi:g} {unit}")

    @property
    def host_side(self) -> bool:
        return self.kind in HOST_KINDS

    @classmethod
    def parse(cls, spec: str, nodes: Optional[Sequence[int]] = None) -> "FaultEvent":
        """``kind@cycle[:key=value,...]`` or ``kind@1.5s[:...]``, e.g.
        ``drive_fault@2000:node=2,code=0x2310``.  Every part is checked; the message names
        the argument, what is wrong and what is allowed.  ``nodes``: the configured drive
        node ids, when known (a node outside them is refused)."""
        where = f"--fault {spec!r}"
        if not isinstance(spec, str) or not spec.strip():
            raise ValueError(f"{where}: empty; expected {USAGE}")
        head, _, tail = spec.strip().partition(":")
        kind, at, when = head.partition("@")
        kind = kind.strip()
        if kind not in KINDS:
            raise ValueError(f"{where}: unknown fault kind {kind!r}{_suggest(kind, KINDS)}; allowed: {', '.join(KINDS)}")
        if not at or not when.strip():
            raise ValueError(f"{where}: missing the time; expected {USAGE}")
        when = when.strip()
        kw: dict = {}
        if when.endswith("s"):
            try:
                t = float(when[:-1])
            except ValueError:
                raise ValueError(f"{where}: time {when!r} is not a number of seconds (e.g. 1.5s)") from None
            if not (math.isfinite(t) and 0.0 <= t <= MAX_TIME_S):
                raise ValueError(f"{where}: time {when!r} out of range; allowed 0s..{MAX_TIME_S:g}s")
            kw["at_time_s"] = t
        else:
            try:
                c = int(when, 10)
            except ValueError:
                raise ValueError(f"{where}: {when!r} is neither a cycle number (e.g. 2000) nor a time in seconds "
                                 "(e.g. 1.5s)") from None
            if not (1 <= c <= MAX_CYCLE):
                raise ValueError(f"{where}: cycle {c} out of range; allowed 1..{MAX_CYCLE}")
            kw["at_cycle"] = c
        allowed = KEYS[kind]
        for item in tail.split(","):
            item = item.strip()
            if not item:
                continue
            k, eq, v = item.partition("=")
            k, v = k.strip(), v.strip()
            if not k or not eq or not v:
                raise ValueError(f"{where}: {item!r} is not key=value; {kind} takes " +
                                 (", ".join(f"{a}=..." for a in allowed) if allowed else "no keys"))
            if k not in allowed:
                raise ValueError(f"{where}: key {k!r} does not apply to {kind}{_suggest(k, allowed)}; " +
                                 (f"allowed: {', '.join(allowed)}" if allowed else f"{kind} takes no keys"))
            if k in kw:
                raise ValueError(f"{where}: key {k!r} given twice")
            if k in ("node", "code", "count"):
                try:
                    n = int(v, 0)
                except ValueError:
                    raise ValueError(f"{where}: {k}={v!r} is not an integer" +
                                     (" (decimal or 0x hex, e.g. 0x2310)" if k == "code" else "")) from None
                if k == "node":
                    if not 1 <= n <= 127:
                        raise ValueError(f"{where}: node={n} out of range; a CANopen node id is 1..127")
                    if nodes is not None and n not in nodes:
                        raise ValueError(f"{where}: node={n} is not a configured drive; the drives are nodes "
                                         f"{', '.join(str(x) for x in nodes)}")
                elif k == "code" and not 0 <= n <= 0xFFFF:
                    raise ValueError(f"{where}: code={v} out of range; allowed 0x0000..0xFFFF (a CiA 301 EMCY code)")
                elif k == "count" and not 1 <= n <= 1_000_000:
                    raise ValueError(f"{where}: count={n} out of range; allowed 1..1000000")
                kw[k] = n
            else:
                try:
                    x = float(v)
                except ValueError:
                    raise ValueError(f"{where}: value={v!r} is not a number") from None
                if not math.isfinite(x):
                    raise ValueError(f"{where}: value={v!r} must be finite")
                lo, hi, unit = VALUE_RANGE[kind]
                if not lo <= x <= hi:
                    raise ValueError(f"{where}: value={v} out of range for {kind}; allowed {lo:g}..{hi:g} {unit}")
                kw[k] = x
        for need in REQUIRED.get(kind, ()):
            if need not in kw:
                lo, hi, unit = VALUE_RANGE[kind]
                raise ValueError(f"{where}: {kind} needs {need}=... (allowed {lo:g}..{hi:g} {unit})")
        try:
            return cls(kind=kind, **kw)
        except ValueError as err:
            raise ValueError(f"{where}: {err}") from None


class FaultScript:
    def __init__(self, events: Iterable[FaultEvent] = ()):
        self._all = tuple(events)
        self._pending = sorted(self._all, key=lambda e: (e.at_cycle if e.at_cycle is not None else 0, e.at_time_s or 0.0))
        self.fired: list[tuple[int, FaultEvent]] = []

    @property
    def events(self) -> tuple[FaultEvent, ...]:
        """Every event given (fired or not)."""
        return self._all

    def host_events(self, kind: Optional[str] = None) -> tuple[FaultEvent, ...]:
        return tuple(e for e in self._all if e.host_side and (kind is None or e.kind == kind))

    def add(self, event: FaultEvent) -> None:
        self._all = self._all + (event,)
        self._pending.append(event)

    def mark_fired(self, cycle: int, event: FaultEvent) -> None:
        """A host-side event acted on by whoever injects it (the runner, the master's HAL): the
        cycle it fired at, beside the simulator's own (one list append: any thread)."""
        self.fired.append((cycle, event))

    def due(self, cycle: int, sim_time: float) -> Sequence[FaultEvent]:
        if not self._pending:
            return ()  # (asked every SYNC: no list made)
        out = [e for e in self._pending if (e.at_cycle is not None and cycle >= e.at_cycle) or
               (e.at_time_s is not None and sim_time >= e.at_time_s)]
        if out:
            self._pending = [e for e in self._pending if e not in out]
            self.fired.extend((cycle, e) for e in out)
        return out
