"""Terminal conditions declared as data: a terminal cost S and which states are pinned at T.

References that cannot drift: with S = P (the infinite-horizon Riccati solution) a linear
problem's finite-horizon optimum *is* the infinite-horizon LQR (lam = P x, J = x0'P x0 / 2)
for any T; the transversality condition lam(T) = S x(T); and eight optimal solutions of the
satellite published with HJB_NN (shared/peer/satellite_hjb_nn.npz).
"""

from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import scipy.linalg

import octoolbox as ot
from octoolbox.exceptions import NotDefiniteError, ShapeError
from problems import double_integrator, satellite, vanderpol

PEER = Path(__file__).resolve().parents[1].parent / "shared" / "peer" / "satellite_hjb_nn.npz"


def _linear(S=None, fixed_final=None, T=3.0):
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u")
    A = np.array([[0.0, 1.0], [-1.0, 0.3]])
    xdot = ca.mtimes(ca.DM(A), x) + ca.vertcat(0, 1) * u
    return ot.ControlAffineProblem(x, u, xdot, Q=np.diag([2.0, 1.0]), R=0.5, terminal_cost=S,
                                   fixed_final=fixed_final, T=T, dt=0.05, name="lin"), A


def test_riccati_terminal_cost_gives_the_infinite_horizon_lqr():
    base, A = _linear()
    P = scipy.linalg.solve_continuous_are(A, np.array([[0.0], [1.0]]), base.Q, base.R)
    problem, _ = _linear(S=P)
    x0 = np.array([1.0, -0.5])
    ind = ot.solve_indirect(problem, x0, tol=1e-9)
    assert ind.success
    assert ind.cost == pytest.approx(0.5 * x0 @ P @ x0, rel=1e-7)
    np.testing.assert_allclose(ind.lam, ind.x @ P.T, atol=1e-6)
    direct = ot.solve_direct(problem, x0, N=600)
    assert direct.success
    assert direct.cost == pytest.approx(0.5 * x0 @ P @ x0, rel=1e-4)  # trapezoidal error O(h^2)
    np.testing.assert_allclose(direct.lam[-1], P @ direct.x[-1], atol=1e-9)  # transversality, exactly


def test_free_final_state_without_cost_has_zero_final_costate():
    problem, _ = _linear(fixed_final=[True, False])
    r = ot.solve_indirect(problem, [1.0, 0.0], tol=1e-9)
    assert r.success and abs(r.x[-1, 0]) < 1e-8 and abs(r.lam[-1, 1]) < 1e-8
    d = ot.solve_direct(problem, [1.0, 0.0], N=600)
    assert d.success and abs(d.lam[-1, 1]) < 1e-12 and abs(d.x[-1, 0]) < 1e-10
    assert d.cost == pytest.approx(r.cost, rel=1e-3)


def test_free_end_costs_less_than_pinned_end_and_both_solvers_agree():
    pinned = vanderpol.make_problem()
    free = pinned.replace(terminal_cost=np.eye(2))
    assert not free.fixed_final.any() and free.has_terminal_cost
    x0 = [2.0, -1.0]
    a, b = ot.solve_indirect(pinned, x0), ot.solve_indirect(free, x0)
    assert a.success and b.success and b.cost <= a.cost + 1e-9
    cmp = ot.compare(free, x0, verbose=False)
    assert abs(cmp.indirect.cost - cmp.direct.cost) / cmp.indirect.cost < 1e-3


@pytest.mark.skipif(not PEER.exists(), reason="the peer data are not in ../shared/peer")
def test_satellite_matches_the_published_optima():
    data = np.load(PEER)
    problem = satellite.make_problem()
    for x0, V, lam0 in zip(data["x0"], data["V"], data["lam0"]):
        r = ot.solve_indirect(problem, x0, tol=1e-8)
        assert r.success
        assert abs(r.cost - V) / V < 5e-6
        assert np.abs(r.lam[0] - lam0).max() < 1e-4
        assert np.abs(r.lam[-1] - problem.terminal_cost @ r.x[-1]).max() < 1e-6


def test_terminal_data_travel_and_leave_default_fingerprints_alone():
    default = double_integrator.make_problem()
    explicit = default.replace(fixed_final=True)
    assert explicit.fingerprint == default.fingerprint
    free = default.replace(terminal_cost=np.eye(2))
    assert free.fingerprint != default.fingerprint
    back = ot.ControlAffineProblem.from_spec(free.to_spec())
    assert back.fingerprint == free.fingerprint
    np.testing.assert_array_equal(back.fixed_final, free.fixed_final)
    assert "terminal_cost" not in default.to_spec()


def test_terminal_declaration_errors_name_the_argument():
    with pytest.raises(ShapeError, match="terminal_cost"):
        _linear(S=np.eye(3))
    with pytest.raises(NotDefiniteError, match="terminal_cost"):
        _linear(S=-np.eye(2))
    with pytest.raises(ShapeError, match="fixed_final"):
        _linear(fixed_final=[True])
    with pytest.raises(ShapeError, match="fixed_final"):
        _linear(fixed_final=[1, 0])


def test_pinned_unsteerable_state_is_refused_at_once_naming_it():
    from problems import quaternion_attitude

    pinned = quaternion_attitude.make_problem(pin_all=True)
    x0 = quaternion_attitude.rotation_state([1, 2, 3], 1.0, [0.05, -0.05, 0.1])
    for solve in (ot.solve_direct, ot.solve_indirect):
        with pytest.raises(ot.UnsupportedProblemError, match=r"x\[0\].*fixed_final=\[False, True"):
            solve(pinned, x0)
    free = quaternion_attitude.make_problem()
    assert np.isfinite(ot.lqr(free).P).all()
    a, b = ot.solve_indirect(free, x0), ot.solve_direct(free, x0)
    assert a.success and b.success and abs(b.cost - a.cost) / a.cost < 5e-3
    assert abs(np.linalg.norm(a.x[-1, :4]) - 1.0) < 1e-6  # the unit norm holds, q0 -> 1 by itself
    assert abs(a.x[-1, 0] - 1.0) < 1e-6 and abs(a.lam[-1, 0]) < 1e-8
