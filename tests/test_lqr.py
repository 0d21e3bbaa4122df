"""The LQR at the target, with and without uncontrollable modes.

References that cannot drift: the Riccati residual itself, the closed-form Riccati solution
of the double integrator with Q = I, R = 1 (P = [[sqrt 3, 1], [1, sqrt 3]]), and SciPy's
plain Riccati solver called here on the matrices (what ``lqr`` returned before the
controllability fallback).
"""

import casadi as ca
import numpy as np
import pytest
import scipy.linalg

import octoolbox as ot
from octoolbox import ControlAffineProblem, UnsupportedProblemError
from octoolbox.lqr import LQR, _lqr_decomposed, lqr

SQRT3 = np.sqrt(3.0)
P_DOUBLE_INTEGRATOR = np.array([[SQRT3, 1.0], [1.0, SQRT3]])  # A = [[0, 1], [0, 0]], B = [0; 1], Q = I, R = 1


def are_residual(A, B, Q, R, P):
    """``A'P + PA - P B R^-1 B'P + Q``."""
    return A.T @ P + P @ A - P @ B @ np.linalg.solve(R, B.T @ P) + Q


def max_real(M):
    return float(np.linalg.eigvals(M).real.max())


def pvc_problem(cdot, name, *, pdot=None, nx=3):
    """States (p, v, c[, d]), p' = v (or ``pdot``), v' = u, c' = ``cdot``; Q = I, R = 1."""
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u")
    v = x[1]
    rest = cdot(x)
    xdot = ca.vertcat(v if pdot is None else pdot(x), u, rest)
    return ControlAffineProblem(x, u, xdot, Q=np.eye(nx), R=np.eye(1), name=name)


# ----------------------------------------------------------------------- (a) controllable
UNCONTROLLABLE_LIBRARY = {"quaternion_attitude"}  # q0 is fixed by the unit norm


@pytest.mark.parametrize("name", sorted(set(ot.list_problems()) - UNCONTROLLABLE_LIBRARY))
def test_controllable_problem_is_todays_plain_riccati_solution(name):
    problem = ot.load_problem(name)
    A, B, Q, R = problem.pmp.A, problem.pmp.B, problem.Q, problem.R
    P_ref = scipy.linalg.solve_continuous_are(A, B, Q, R)  # the former lqr, step by step
    P_ref = 0.5 * (P_ref + P_ref.T)
    K_ref = np.linalg.solve(R, B.T @ P_ref)
    gain = lqr(problem)
    np.testing.assert_array_equal(gain.P, P_ref)  # bit-identical
    np.testing.assert_array_equal(gain.K, K_ref)
    scale = max(1.0, np.abs(P_ref).max())
    assert np.abs(are_residual(A, B, Q, R, gain.P)).max() <= 1e-9 * scale
    assert max_real(gain.A_cl) < 0
    assert gain.uncontrollable.shape == (problem.nx, 0) and gain.marginal.shape == (problem.nx, 0)
    assert gain.uncontrollable_eigs.shape == (0,)


def test_double_integrator_is_the_closed_form():
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u")
    problem = ControlAffineProblem(x, u, ca.vertcat(x[1], u), Q=np.eye(2), R=np.eye(1), name="di")
    np.testing.assert_allclose(lqr(problem).P, P_DOUBLE_INTEGRATOR, rtol=1e-12)


def test_lqr_is_cached_and_old_constructor_works():
    problem = ot.load_problem("double_integrator")
    assert lqr(problem) is lqr(problem)
    g = lqr(problem)
    old = LQR(P=g.P, K=g.K, A=g.A, B=g.B, x_target=g.x_target, u_target=g.u_target)
    assert old.uncontrollable.shape == (2, 0) and old.marginal.shape == (2, 0)
    assert old.uncontrollable_eigs.shape == (0,) and old.uncontrollable_eigs.dtype == complex


# -------------------------------------------------------------- (b) marginal uncontrollable
@pytest.mark.parametrize("cdot", [lambda x: 0 * x[2], lambda x: x[0] * x[1]], ids=["c'=0", "c'=p*v"])
def test_marginal_uncontrollable_mode_is_left_alone(cdot):
    problem = pvc_problem(lambda x: cdot(x), "pvc_marginal")
    A, B, Q, R = problem.pmp.A, problem.pmp.B, problem.Q, problem.R
    np.testing.assert_array_equal(A[2], 0.0)  # linearised c' = 0
    with pytest.raises(np.linalg.LinAlgError):  # the plain solver refuses it (why the fallback exists)
        scipy.linalg.solve_continuous_are(A, B, Q, R)
    gain = lqr(problem)
    assert np.isfinite(gain.P).all() and np.isfinite(gain.K).all()
    np.testing.assert_array_equal(gain.P[2], 0.0)
    np.testing.assert_array_equal(gain.P[:, 2], 0.0)
    np.testing.assert_array_equal(gain.K[:, 2], 0.0)
    Pc = gain.P[:2, :2]
    assert np.abs(are_residual(A[:2, :2], B[:2], Q[:2, :2], R, Pc)).max() <= 1e-9
    np.testing.assert_allclose(Pc, P_DOUBLE_INTEGRATOR, rtol=1e-12, atol=1e-12)
    # the decomposition: c is the uncontrollable direction, eigenvalue 0, marginal
    assert gain.uncontrollable.shape == (3, 1) and gain.marginal.shape == (3, 1)
    np.testing.assert_allclose(np.abs(gain.uncontrollable[:, 0]), [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(gain.uncontrollable_eigs, [0.0], atol=1e-12)
    # A - B K on the controllable subspace (p, v) is Hurwitz; c is left alone
    Tc = scipy.linalg.null_space(gain.uncontrollable.T)
    assert max_real(Tc.T @ gain.A_cl @ Tc) < -0.5
    np.testing.assert_array_equal(gain.A_cl[2], 0.0)
    # the linearised closed loop converges in (p, v) and keeps c
    t = np.linspace(0.0, 20.0, 401)
    x, lam = gain.linear_closed_loop([1.0, -0.5, 0.3], t)
    assert np.isfinite(x).all() and np.isfinite(lam).all()
    np.testing.assert_allclose(x[-1], [0.0, 0.0, 0.3], atol=1e-6)
    np.testing.assert_allclose(lam[:, 2], 0.0, atol=0.0)


# -------------------------------------------------------- (c) strictly stable uncontrollable
def test_stable_uncontrollable_mode_gives_the_full_stabilising_solution():
    problem = pvc_problem(lambda x: -x[2], "pvc_stable")
    A, B, Q, R = problem.pmp.A, problem.pmp.B, problem.Q, problem.R
    gain = lqr(problem)
    assert np.abs(are_residual(A, B, Q, R, gain.P)).max() <= 1e-9
    assert max_real(gain.A_cl) < 0
    np.testing.assert_allclose(gain.P, scipy.linalg.block_diag(P_DOUBLE_INTEGRATOR, 0.5), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(gain.uncontrollable_eigs, [-1.0], atol=1e-12)
    assert gain.marginal.shape == (3, 0)


def test_stable_uncontrollable_coupled_mode_fallback_matches_the_riccati_solution():
    """The Sylvester/Lyapunov construction of the fallback against SciPy's full solution,
    on a problem where the uncontrollable mode drives the controllable part (p' = v + c)."""
    problem = pvc_problem(lambda x: -2.0 * x[2], "pvc_stable_coupled", pdot=lambda x: x[1] + x[2])
    A, B, Q, R = problem.pmp.A, problem.pmp.B, problem.Q, problem.R
    P_ref = scipy.linalg.solve_continuous_are(A, B, Q, R)
    gain = _lqr_decomposed(problem, A, B, "forced")  # the path the plain solver would skip
    assert np.abs(gain.P[:2, 2]).max() > 0.1  # a genuine coupling block
    assert np.abs(are_residual(A, B, Q, R, gain.P)).max() <= 1e-9
    np.testing.assert_allclose(gain.P, P_ref, rtol=1e-10, atol=1e-12)
    assert max_real(gain.A_cl) < 0


def test_stable_and_marginal_modes_mixed():
    """States (p, v, d, c): p' = v + d, v' = u, d' = -d + c, c' = 0. The stable mode d is in the
    value (the Riccati solution of the (p, v, d) system), the marginal c is left alone."""
    def rest(x):
        return ca.vertcat(-x[2] + x[3], 0 * x[3])

    problem = pvc_problem(rest, "pvdc", pdot=lambda x: x[1] + x[2], nx=4)
    A, B, Q, R = problem.pmp.A, problem.pmp.B, problem.Q, problem.R
    gain = lqr(problem)
    P3 = scipy.linalg.solve_continuous_are(A[:3, :3], B[:3], Q[:3, :3], R)
    np.testing.assert_allclose(gain.P[:3, :3], P3, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(gain.P[3], 0.0)
    np.testing.assert_array_equal(gain.P[:, 3], 0.0)
    assert np.abs(are_residual(A[:3, :3], B[:3], Q[:3, :3], R, gain.P[:3, :3])).max() <= 1e-9
    assert max_real(gain.A_cl[:3, :3]) < 0
    np.testing.assert_allclose(np.sort(gain.uncontrollable_eigs.real), [-1.0, 0.0], atol=1e-12)
    assert gain.marginal.shape == (4, 1)
    np.testing.assert_allclose(np.abs(gain.marginal[:, 0]), [0, 0, 0, 1], atol=1e-12)


# -------------------------------------------------------------- (d) unstable uncontrollable
def test_unstable_uncontrollable_mode_is_a_clear_error():
    problem = pvc_problem(lambda x: x[2], "pvc_unstable")
    with pytest.raises(UnsupportedProblemError) as info:
        lqr(problem)
    message = str(info.value)
    assert "'pvc_unstable'" in message and "x[2]" in message and "x[0]" not in message
    assert "eigenvalue 1" in message and "no stabilising feedback exists" in message
    assert "free that state at T or remove it" in message


def test_undetectable_controllable_mode_is_a_clear_error():
    """Double integrator with Q = diag(0, 1): the position is controllable but unseen and marginal."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u")
    problem = ControlAffineProblem(x, u, ca.vertcat(x[1], u), Q=np.diag([0.0, 1.0]), R=np.eye(1), name="unseen")
    with pytest.raises(UnsupportedProblemError) as info:
        lqr(problem)
    message = str(info.value)
    assert "'unseen'" in message and "detectable" in message and "x[0]" in message and "Q" in message


# ------------------------------------------------------------------- (e) quaternion attitude
def quaternion_problem():
    x = ca.SX.sym("x", 7)
    u = ca.SX.sym("u", 3)
    q, w = x[:4], x[4:]
    J = np.diag([1.0, 2.0, 3.0])
    w1, w2, w3 = w[0], w[1], w[2]
    omega = ca.vertcat(
        ca.horzcat(0, -w1, -w2, -w3),
        ca.horzcat(w1, 0, w3, -w2),
        ca.horzcat(w2, -w3, 0, w1),
        ca.horzcat(w3, w2, -w1, 0),
    )
    qdot = 0.5 * ca.mtimes(omega, q)
    wdot = ca.mtimes(ca.DM(np.linalg.inv(J)), -ca.cross(w, ca.mtimes(ca.DM(J), w)) + u)
    return ControlAffineProblem(x, u, ca.vertcat(qdot, wdot), Q=np.eye(7), R=np.eye(3),
                                x_target=[1, 0, 0, 0, 0, 0, 0], name="quaternion")


def test_quaternion_rigid_body():
    problem = quaternion_problem()
    gain = lqr(problem)
    assert np.isfinite(gain.P).all() and np.isfinite(gain.K).all()
    np.testing.assert_array_equal(gain.P[0], 0.0)
    np.testing.assert_array_equal(gain.P[:, 0], 0.0)
    np.testing.assert_array_equal(gain.K[:, 0], 0.0)
    np.testing.assert_allclose(np.abs(gain.marginal[:, 0]), np.eye(7)[0], atol=1e-12)
    A, B = problem.pmp.A, problem.pmp.B
    Pr = gain.P[1:, 1:]  # the controllable part: three decoupled (q_i, w_i) double integrators
    assert np.abs(are_residual(A[1:, 1:], B[1:], np.eye(6), np.eye(3), Pr)).max() <= 1e-9
    np.testing.assert_allclose(Pr, scipy.linalg.solve_continuous_are(A[1:, 1:], B[1:], np.eye(6), np.eye(3)),
                               rtol=1e-10, atol=1e-12)
    assert max_real(gain.A_cl[1:, 1:]) < 0
    t = problem.t_grid
    x0 = np.array([np.cos(0.2), np.sin(0.2), 0.0, 0.0, 0.1, -0.2, 0.05])
    x, lam = ot.lqr(problem).linear_closed_loop(x0, t)
    assert x.shape == lam.shape == (t.size, 7)
    assert np.isfinite(x).all() and np.isfinite(lam).all()
    np.testing.assert_allclose(x[:, 0], x0[0], rtol=1e-12)  # q0 is left alone
    assert np.linalg.norm(x[-1, 1:]) < 0.05 * np.linalg.norm(x0[1:])  # the rest decays


@pytest.mark.parametrize("pin_all", [False, True])
def test_library_quaternion_attitude(pin_all):
    from octoolbox.problems.quaternion_attitude import make_problem

    problem = make_problem(pin_all=pin_all)
    A, B, Q, R = problem.pmp.A, problem.pmp.B, problem.Q, problem.R
    gain = lqr(problem)
    np.testing.assert_array_equal(gain.P[0], 0.0)
    np.testing.assert_array_equal(gain.P[:, 0], 0.0)
    np.testing.assert_array_equal(gain.K[:, 0], 0.0)
    Pr = scipy.linalg.solve_continuous_are(A[1:, 1:], B[1:], Q[1:, 1:], R)
    np.testing.assert_allclose(gain.P[1:, 1:], Pr, rtol=1e-10, atol=1e-12 * np.abs(Pr).max())
    assert max_real(gain.A_cl[1:, 1:]) < 0
