"""The CiA 402 drive state machine as data.

Statusword -> state is a table of (mask, value); each transition of the standard is a
row (number, from, to, command); each command is a (mask, value) on the controlword.
The master walks the rows (``path``), the simulated drive applies them (``next_state``),
and the tests walk every row.
"""

from __future__ import annotations

import enum
from typing import NamedTuple, Optional


class State(enum.Enum):
    NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
    SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
    READY_TO_SWITCH_ON = "READY TO SWITCH ON"
    SWITCHED_ON = "SWITCHED ON"
    OPERATION_ENABLED = "OPERATION ENABLED"
    QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
    FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
    FAULT = "FAULT"


# statusword (mask, value) per state; bits 0-3, 5, 6
STATUS: dict[State, tuple[int, int]] = {
    State.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),
    State.SWITCH_ON_DISABLED: (0x4F, 0x40),
    State.READY_TO_SWITCH_ON: (0x6F, 0x21),
    State.SWITCHED_ON: (0x6F, 0x23),
    State.OPERATION_ENABLED: (0x6F, 0x27),
    State.QUICK_STOP_ACTIVE: (0x6F, 0x07),
    State.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    State.FAULT: (0x4F, 0x08),
}

SW_VOLTAGE_ENABLED = 1 << 4
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_FAULT = 1 << 3


class Command(enum.Enum):
    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    ENABLE_OPERATION = "enable operation"
    FAULT_RESET = "fault reset"


# controlword (mask, value) that decodes a command; the value is what the master sends
CONTROL: dict[Command, tuple[int, int]] = {
    Command.SHUTDOWN: (0x87, 0x06),
    Command.SWITCH_ON: (0x8F, 0x07),
    Command.ENABLE_OPERATION: (0x8F, 0x0F),
    Command.DISABLE_VOLTAGE: (0x82, 0x00),
    Command.QUICK_STOP: (0x86, 0x02),
    Command.FAULT_RESET: (0x80, 0x80),
}
CW_FAULT_RESET_BIT = 0x80


class Transition(NamedTuple):
    number: int
    source: State
    target: State
    command: Optional[Command]  # None: internal (the drive does it by itself)


S = State
C = Command
TRANSITIONS: tuple[Transition, ...] = (
    Transition(1, S.NOT_READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED, None),
    Transition(2, S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, C.SHUTDOWN),
    Transition(3, S.READY_TO_SWITCH_ON, S.SWITCHED_ON, C.SWITCH_ON),
    Transition(4, S.SWITCHED_ON, S.OPERATION_ENABLED, C.ENABLE_OPERATION),
    Transition(5, S.OPERATION_ENABLED, S.SWITCHED_ON, C.SWITCH_ON),  # "disable operation" is 0x07 too
    Transition(6, S.SWITCHED_ON, S.READY_TO_SWITCH_ON, C.SHUTDOWN),
    Transition(7, S.READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED, C.DISABLE_VOLTAGE),
    Transition(7, S.READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED, C.QUICK_STOP),
    Transition(8, S.OPERATION_ENABLED, S.READY_TO_SWITCH_ON, C.SHUTDOWN),
    Transition(9, S.OPERATION_ENABLED, S.SWITCH_ON_DISABLED, C.DISABLE_VOLTAGE),
    Transition(10, S.SWITCHED_ON, S.SWITCH_ON_DISABLED, C.DISABLE_VOLTAGE),
    Transition(10, S.SWITCHED_ON, S.SWITCH_ON_DISABLED, C.QUICK_STOP),
    Transition(11, S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE, C.QUICK_STOP),
    Transition(12, S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED, C.DISABLE_VOLTAGE),
    Transition(13, S.OPERATION_ENABLED, S.FAULT_REACTION_ACTIVE, None),  # from any state on a fault
    Transition(14, S.FAULT_REACTION_ACTIVE, S.FAULT, None),
    Transition(15, S.FAULT, S.SWITCH_ON_DISABLED, C.FAULT_RESET),  # rising edge of bit 7
    Transition(16, S.QUICK_STOP_ACTIVE, S.OPERATION_ENABLED, C.ENABLE_OPERATION),
)

# the drive may apply torque only here
TORQUE_STATES = frozenset({State.OPERATION_ENABLED})


def decode_status(statusword: int) -> State:
    for state, (mask, value) in STATUS.items():
        if statusword & mask == value:
            return state
    return State.NOT_READY_TO_SWITCH_ON


_STATE_OF: dict = {}  # statusword -> state, filled as words are seen (at most 2**16 entries)


def state_of(statusword: int) -> State:
    """:func:`decode_status` with a memo (one dict lookup): for the cycle, which decodes the
    same few words every period."""
    st = _STATE_OF.get(statusword)
    if st is None:
        st = _STATE_OF[statusword] = decode_status(statusword)
    return st


def encode_status(state: State, extra: int = 0) -> int:
    """The statusword a drive in ``state`` shows (with voltage enabled when powered)."""
    _, value = STATUS[state]
    if state in (State.SWITCHED_ON, State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
        value |= SW_VOLTAGE_ENABLED
    return value | SW_REMOTE | extra


def decode_command(controlword: int) -> Optional[Command]:
    """The command a controlword carries (fault reset is edge-triggered: see next_state)."""
    for cmd in (C.SHUTDOWN, C.ENABLE_OPERATION, C.SWITCH_ON, C.QUICK_STOP, C.DISABLE_VOLTAGE):
        mask, value = CONTROL[cmd]
        if controlword & mask == value:
            return cmd
    return None


def controlword(cmd: Command) -> int:
    return CONTROL[cmd][1]


def next_state(state: State, controlword: int, previous_controlword: int) -> State:
    """Drive side: the state after receiving ``controlword`` (table lookup)."""
    if state is State.FAULT:
        rising = (controlword & CW_FAULT_RESET_BIT) and not (previous_controlword & CW_FAULT_RESET_BIT)
        return State.SWITCH_ON_DISABLED if rising else State.FAULT
    cmd = decode_command(controlword)
    if cmd is None:
        return state
    for t in TRANSITIONS:
        if t.source is state and t.command is cmd:
            return t.target
    return state


def path(source: State, target: State) -> list[Command]:
    """Master side: the commands that walk ``source`` to ``target`` (breadth first)."""
    if source is target:
        return []
    frontier = [(source, [])]
    seen = {source}
    while frontier:
        nxt = []
        for state, cmds in frontier:
            if state is State.FAULT:
                edges = [(State.SWITCH_ON_DISABLED, C.FAULT_RESET)]
            else:
                edges = [(t.target, t.command) for t in TRANSITIONS if t.source is state and t.command is not None]
            for s2, cmd in edges:
                if s2 in seen:
                    continue
                if s2 is target:
                    return cmds + [cmd]
                seen.add(s2)
                nxt.append((s2, cmds + [cmd]))
        frontier = nxt
    raise ValueError(f"no CiA 402 path from {source.value} to {target.value}")
