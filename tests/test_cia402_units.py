"""The CiA 402 tables walked row by row, and the unit conversions."""

import math

import pytest

from rpmctl_hal import cia402
from rpmctl_hal.cia402 import Command, State, TRANSITIONS
from rpmctl_hal.units import JointUnits


@pytest.mark.parametrize("row", [t for t in TRANSITIONS if t.command is not None and t.source is not State.FAULT],
                         ids=lambda t: f"{t.number}:{t.source.name}->{t.target.name}")
def test_every_commanded_transition(row):
    cw = cia402.controlword(row.command)
    assert cia402.next_state(row.source, cw, 0) is row.target


def test_fault_reset_needs_a_rising_edge():
    assert cia402.next_state(State.FAULT, 0x80, 0x80) is State.FAULT  # held high: nothing
    assert cia402.next_state(State.FAULT, 0x00, 0x00) is State.FAULT
    assert cia402.next_state(State.FAULT, 0x80, 0x00) is State.SWITCH_ON_DISABLED
    assert cia402.next_state(State.FAULT, 0x0F, 0x00) is State.FAULT  # enabling a faulted drive does nothing


@pytest.mark.parametrize("state", list(State))
def test_statusword_round_trip(state):
    sw = cia402.encode_status(state)
    assert cia402.decode_status(sw) is state


def test_paths_reach_operation_enabled_from_everywhere():
    for s in State:
        if s in (State.NOT_READY_TO_SWITCH_ON, State.FAULT_REACTION_ACTIVE):
            continue
        cmds = cia402.path(s, State.OPERATION_ENABLED)
        cur, prev = s, 0
        for c in cmds:
            cw = cia402.controlword(c)
            if c is Command.FAULT_RESET:
                cur = cia402.next_state(cur, 0x00, prev)
                prev = 0
            cur = cia402.next_state(cur, cw, prev)
            prev = cw
        assert cur is State.OPERATION_ENABLED, (s, cmds)
    assert cia402.path(State.SWITCH_ON_DISABLED, State.OPERATION_ENABLED) == [
        Command.SHUTDOWN, Command.SWITCH_ON, Command.ENABLE_OPERATION]


def test_quick_stop_from_operation_enabled():
    assert cia402.next_state(State.OPERATION_ENABLED, 0x02, 0x0F) is State.QUICK_STOP_ACTIVE
    assert cia402.next_state(State.QUICK_STOP_ACTIVE, 0x00, 0x02) is State.SWITCH_ON_DISABLED


@pytest.mark.parametrize("direction,offset", [(1, 0), (-1, 12345), (1, -777)])
def test_counts_round_trip(direction, offset):
    u = JointUnits(131072, 50, 640, direction, offset)
    for a in (-3.0, -0.1, 0.0, 0.5, 3.1):
        c = u.rad_to_counts(a)
        assert abs(u.counts_to_rad(c) - a) <= 0.5 / u.counts_per_rad + 1e-15
    assert u.rad_to_counts(2 * math.pi) - offset == direction * 131072 * 50


def test_torque_per_mille():
    u = JointUnits(131072, 50, 640, -1, 0)
    assert u.nm_per_permille == pytest.approx(0.032)
    assert u.nm_to_permille(3.2) == -100
    assert u.permille_to_nm(-100) == pytest.approx(3.2)
    assert u.nm_to_permille(1e9) == -32768  # clamped to the int16 range
