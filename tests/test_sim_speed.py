"""The simulator's cyclic fast paths compute what the general code computes (issue 15)."""

import itertools

import numpy as np
import pytest

from rpmctl_hal import cia402
from rpmctl_hal.canopen import pdo
from rpmctl_hal.sim import drives as D
from rpmctl_hal.units import JointUnits
from rpmctl.rig import build_physics

State = cia402.State


def _sim(profile, build, **settings):
    spec = D.SimDriveSpec(1, JointUnits(4096, 50.0, 300.0))
    return D.SimulatedDrives((spec, spec, spec), build_physics(profile, build), D.SimSettings(period_s=1e-3, **settings))


def test_encoder_noise_drawn_in_blocks_is_the_stream_of_three_per_sync(profile, build):
    sim = _sim(profile, build, encoder_noise_rad=1e-4, seed=3)
    n = 2 * D.NOISE_BLOCK + 17  # across two block boundaries
    blocks = [sim._next_noise() for _ in range(n)]
    rng = np.random.default_rng(3)
    one_by_one = [rng.normal(0.0, 1e-4, 3).tolist() for _ in range(n)]
    assert blocks == one_by_one


def test_controlword_fast_path_is_exact():
    """_controlword returns at once for an unchanged controlword in OPERATION ENABLED: outside
    FAULT the next state does not depend on the previous controlword, and every controlword
    that leads into OPERATION ENABLED keeps the drive there."""
    for st in State:
        if st is State.FAULT:
            continue
        for cw in range(0x100):
            assert len({cia402.next_state(st, cw, prev) for prev in (0, 0x80, 0x0F, 0x8F, cw)}) == 1
    for st in State:
        for cw in range(0x10000):
            if cia402.next_state(st, cw, 0) is State.OPERATION_ENABLED:
                assert cia402.next_state(State.OPERATION_ENABLED, cw, cw) is State.OPERATION_ENABLED, (st, hex(cw))


def test_statusword_cache_is_encode_status(profile, build):
    sim = _sim(profile, build)
    d = D._Drive(spec=sim._specs[0], node=None, index=0)
    for st, warning, braking in itertools.product(State, (False, True), (False, True)):
        d.state, d.warning, d.brake_until = st, warning, (1.0 if braking else None)
        extra = cia402.SW_TARGET_REACHED if st is State.QUICK_STOP_ACTIVE and not braking else 0
        extra |= cia402.SW_WARNING if warning else 0
        assert sim._statusword(d) == cia402.encode_status(st, extra)


@pytest.mark.parametrize("fields", [("statusword",), ("statusword", "position_actual"),
                                    ("position_actual", "velocity_actual"), ("torque_actual", "mode_display", "statusword"),
                                    ("controlword", "target_torque"), ("mode_of_operation",), ()])
def test_tpdo_getters_pack_the_fields_by_name(fields):
    layout = pdo.PdoLayout(fields)
    p = D._Pdo(0, 0x181, layout, layout.struct, 1)
    d = D._Drive(spec=None, node=None, index=0, counts=-123456, velocity_counts=789, torque_permille=-42, mode=10)
    d.sw = 0x0237
    by_name = {"statusword": d.sw, "position_actual": d.counts, "velocity_actual": d.velocity_counts,
               "torque_actual": d.torque_permille, "mode_display": d.mode}
    assert p.get(d) == tuple(by_name.get(n, 0) for n in fields)
    assert p.pack(*p.get(d)) == layout.struct.pack(*(by_name.get(n, 0) for n in fields))
    assert p.cw_torque == (fields == pdo.RPDO_FIELDS)
