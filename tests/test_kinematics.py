"""The paper's equations, checked numerically before anything is built on them."""


import numpy as np
import pytest

from rpmctl import kinematics as K

GEOMS = {"nominal": K.NOMINAL, "table1": K.TABLE_I}


def workspace_grid(g, n=25):
    xs = np.linspace(0.08, 0.46, n)
    ys = np.linspace(0.05, 0.45, n)
    P = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    q = K.inverse(g, P, check=False)
    ok = np.all(np.isfinite(q), axis=-1)
    P, q = P[ok], q[ok]
    c = K.conditioning(g, P, q)
    keep = c.margin > 0.05
    return P[keep], q[keep]


@pytest.mark.parametrize("name", GEOMS)
def test_fk_of_ik_round_trip(name):
    g = GEOMS[name]
    P, q = workspace_grid(g)
    assert len(P) > 200
    err = np.abs(K.forward(g, q) - P).max()
    assert err * 1e3 < 1e-9  # mm


@pytest.mark.parametrize("name", GEOMS)
def test_jacobian_against_central_differences(name):
    g = GEOMS[name]
    P, _ = workspace_grid(g, 12)
    h = 1e-6
    for O in P:
        S = K.jacobian(g, O)
        cols = [(K.inverse(g, O + h * e) - K.inverse(g, O - h * e)) / (2 * h) for e in np.eye(2)]
        fd = np.stack(cols, -1)
        rel = np.abs(S - fd).max() / np.abs(S).max()
        assert rel <= 1e-6, (O, rel)


def test_torque_map_is_a_right_inverse_of_st():
    P, _ = workspace_grid(K.TABLE_I, 10)
    S = K.jacobian(K.TABLE_I, P)
    T = K.torque_map(S)
    I = np.swapaxes(S, -1, -2) @ T
    assert np.abs(I - np.eye(2)).max() < 1e-12
    # and the minimum-norm property: T F is orthogonal to the null space of S^T
    F = np.array([3.0, -2.0])
    tau = T[0] @ F
    null = np.linalg.svd(S[0].T)[2][-1]
    assert abs(tau @ null) < 1e-9


def test_ee_velocity_inverts_jacobian():
    O = np.array([0.3, 0.27])
    S = K.jacobian(K.TABLE_I, O)
    v = np.array([0.12, -0.05])
    assert np.allclose(K.ee_velocity(S, S @ v), v, atol=1e-14)


def test_nominal_aj_rmse_on_table_i_build_matches_paper_figure():
    q = K.inverse(K.TABLE_I, K.circle_points([0.2165, 0.25], 0.07, 200, turns=2))
    assert K.aj_rmse(K.NOMINAL, q) == pytest.approx(3.842e-3, abs=5e-7)
    assert K.aj_rmse(K.TABLE_I, q) < 1e-12


def test_other_working_modes_are_worse():
    pts = K.circle_points([0.2165, 0.25], 0.07, 200, turns=2)
    for mode in ((-1, -1, -1),):
        m = np.array(mode, float)
        q = K.inverse(K.TABLE_I.replace(mode=m), pts)
        assert K.aj_rmse(K.NOMINAL.replace(mode=m), q) > 1.3e-2 * 0.9


def test_unreachable_point_names_the_chain():
    with pytest.raises(K.UnreachableError) as exc:
        K.inverse(K.NOMINAL, [0.9, 0.25])
    assert exc.value.chain == 1
    assert "chain 1" in str(exc.value) and "mm" in str(exc.value)
    with pytest.raises(K.UnreachableError) as exc:
        K.inverse(K.NOMINAL, [0.433, -0.49])
    assert exc.value.chain in (1, 3)


def test_scalar_cycle_path_matches_arrays():
    g = K.TABLE_I
    ck = K.CycleKinematics(g)
    P, q = workspace_grid(g, 9)
    for O, qq in zip(P, q):
        x, y, S, margin = ck.forward_jacobian(*qq)
        assert abs(x - O[0]) < 1e-12 and abs(y - O[1]) < 1e-12
        Sa = K.jacobian(g, O, qq)
        assert np.allclose(np.array(S).reshape(3, 2), Sa, rtol=1e-10, atol=1e-10)
        w = Sa @ np.array([0.1, 0.2])
        assert np.allclose(ck.velocity(S, *w), [0.1, 0.2], atol=1e-12)
        tau = ck.torques(S, 5.0, -7.0)
        assert np.allclose(Sa.T @ np.array(tau), [5.0, -7.0], atol=1e-9)
        assert margin == pytest.approx(K.conditioning(g, O, qq).chain_sine.min(), rel=1e-9)


def test_conditioning_goes_to_zero_at_a_singularity():
    g = K.NOMINAL
    # chain 1 stretched: O on the circle of radius la + lb around A1
    O = np.array([0.0, 0.25]) + (0.488 - 1e-7) * np.array([1.0, 0.0])
    c = K.conditioning(g, O)
    assert c.chain_sine[0] < 1e-2 and c.margin < 1e-2
    centre = K.conditioning(g, [0.29, 0.25])
    assert centre.margin > 0.5 and centre.jacobian_condition < 2


def test_vectorised_over_leading_axes():
    P = K.circle_points([0.29, 0.25], 0.04, 12).reshape(3, 4, 2)
    q = K.inverse(K.TABLE_I, P)
    assert q.shape == (3, 4, 3)
    assert K.forward(K.TABLE_I, q).shape == (3, 4, 2)
    assert K.jacobian(K.TABLE_I, P).shape == (3, 4, 3, 2)


# ------------------------------------------------------------------ closure (the redundant encoder)
@pytest.mark.parametrize("name", GEOMS)
def test_consistent_readings_close(name):
    g = GEOMS[name]
    P, q = workspace_grid(g)
    assert np.nanmax(K.closure_residuals(g, q)) * 1e3 < 1e-9  # mm


def test_a_chain_off_by_e_misses_the_other_two_by_exactly_e():
    """Readings of the Table I build; the model has chain k's passive link 1 mm too long:
    the other two chains meet at the true point, which chain k misses by exactly 1 mm."""
    P, q = workspace_grid(K.TABLE_I, 12)
    for k in range(3):
        lb = K.TABLE_I.passive.copy()
        lb[k] += 1e-3
        r = K.closure_residuals(K.TABLE_I.replace(passive=lb), q)
        assert np.abs(r[:, k] - 1e-3).max() < 1e-12


def test_one_reading_cannot_tell_which_chain_is_wrong():
    """r_i |n_j x n_k| is the same for every chain i (n the passive link directions): the
    closure is one number, whatever chain carries the error (checked to first order)."""
    g = K.NOMINAL
    P, q = workspace_grid(g, 10)
    lb = g.passive.copy()
    lb[1] += 1e-8  # small: where two passive links are nearly parallel the second order shows early
    r = K.closure_residuals(g.replace(passive=lb), q)
    qb = K.passive_angles(g, P, q)
    n = np.stack((np.cos(qb), np.sin(qb)), -1)
    cross = lambda a, b: np.abs(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0])  # noqa: E731
    inv = np.stack([r[:, i] * cross(n[:, (i + 1) % 3], n[:, (i + 2) % 3]) for i in range(3)], -1)
    assert (np.abs(inv - inv[:, 1:2]).max(-1) / inv[:, 1]).max() < 1e-3
    assert r.max() > 50 * r[:, 1].max()  # leaving out one chain of a near-parallel pair: far off


def test_closure_of_a_zero_offset_matches_its_first_order_effect():
    """Joint k read delta too high: chain k misses by la_k |sin(qb_k - th_k)| delta (finite difference)."""
    g = K.TABLE_I
    P, q = workspace_grid(g, 8)
    delta = 1e-7
    qb = K.passive_angles(g, P, q)
    th = q + g.bias
    for k in range(3):
        dq = np.zeros(3)
        dq[k] = delta
        r = K.closure_residuals(g, q + dq)[:, k]
        expect = g.active[k] * np.abs(np.sin(qb[:, k] - th[:, k])) * delta
        assert np.allclose(r, expect, rtol=1e-4, atol=1e-15)


def test_scalar_closure_matches_arrays():
    ck = K.CycleKinematics(K.NOMINAL)
    P, q = workspace_grid(K.TABLE_I, 9)
    for qq in (q, q * np.array([1.0, 50 / 51, 1.0]), q + np.array([0.0, 0.0, 0.02])):
        r = K.closure_residuals(K.NOMINAL, qq)
        O = K.forward(K.NOMINAL, qq)
        for i in range(len(qq)):
            c = ck.closure(*qq[i], *O[i])
            finite = np.isfinite(r[i])
            assert np.allclose(np.array(c)[finite], r[i][finite], rtol=1e-9, atol=1e-13)
            assert np.all(np.isinf(np.array(c)[~finite]))
