"""The CoNN controller, its box-QP backends and the baselines, against exact references.

References: on linear problems the optimal co-state is lam0 = P (x - x_t) with P from the
Riccati equation, so the controller must reproduce the LQR law; on paper_1d the HJB equation
gives lam0(x) = V'(x) = x (1 - x + sqrt((1 - x)^2 + 1)); a box QP is checked through its
KKT conditions (the natural residual u - clip(u - (R u + q))).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import qpsolvers
import scipy.linalg
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from octoolbox import ControlAffineProblem, UnsupportedProblemError, load_problem
from octoolbox.control import (
    ClipQP,
    CoNNController,
    ExpertController,
    LQRController,
    LQRCostate,
    NMPCController,
    OSQPQP,
    active_set_box_qp,
    make_box_qp,
)
from octoolbox.control.exact_qp import ExactQP

HAVE_QUADPROG = "quadprog" in qpsolvers.available_solvers
needs_quadprog = pytest.mark.skipif(not HAVE_QUADPROG, reason="quadprog is not installed (pip install quadprog)")


def riccati(problem):
    """P and K of the continuous LQR, computed here independently of octoolbox.lqr."""
    A, B = problem.pmp.A, problem.pmp.B
    P = scipy.linalg.solve_continuous_are(A, B, problem.Q, problem.R)
    return P, np.linalg.solve(problem.R, B.T @ P)


def paper_lam0(x):
    """Exact co-state of paper_1d from its HJB equation (V' > 0 for x > 0)."""
    return x * (1 - x + np.sqrt((1 - x) ** 2 + 1))


class SetPredictor:
    """A predictor returning whatever co-state the test set last."""

    fingerprint = None

    def __init__(self, nx):
        self.lam = np.zeros(nx)

    def lam0(self, x):
        return self.lam


def kkt_residual(P, q, lb, ub, u):
    """Natural residual of the box QP: zero exactly at the minimiser."""
    return float(np.abs(u - np.clip(u - (P @ u + q), lb, ub)).max())


def two_input_problem(R, u_min, u_max):
    """A small nonlinear 2-state, 2-input problem with a state-dependent g(x)."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 2)
    f = ca.vertcat(x[1], -x[0] + 0.3 * ca.sin(x[0]) - 0.1 * x[1])
    g = ca.vertcat(ca.horzcat(1.0, 0.5 * x[0]), ca.horzcat(0.2, 1.0 + x[1] ** 2))
    return ControlAffineProblem(x, u, f + ca.mtimes(g, u), Q=np.eye(2), R=R, u_min=u_min, u_max=u_max, T=5.0, dt=0.05,
                                name="two_input")


# ------------------------------------------------------------------------ the LQR reference
@pytest.mark.parametrize("qp", ["clip", "osqp", pytest.param("quadprog", marks=needs_quadprog)])
def test_controller_with_riccati_costate_is_the_lqr_law(qp):
    problem = load_problem("oscillator_2u")  # non-diagonal R, unbounded: the clip is exact too
    P, K = riccati(problem)
    controller = CoNNController(lambda x: P @ x, problem, qp=qp)
    rng = np.random.default_rng(0)
    X = rng.normal(scale=3.0, size=(20, 2))
    for x in X:
        np.testing.assert_allclose(controller(x), -K @ x, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(controller.batch(X), -X @ K.T, rtol=1e-8, atol=1e-8)


def test_lqr_costate_and_lqr_controller_match_riccati():
    problem = load_problem("oscillator_2u")
    P, K = riccati(problem)
    x = np.array([0.7, -1.3])
    np.testing.assert_allclose(LQRCostate(problem).lam0(x), P @ x, rtol=1e-12)
    np.testing.assert_allclose(LQRCostate(problem).lam0_batch(np.array([x, 2 * x])), [P @ x, 2 * P @ x], rtol=1e-12)
    np.testing.assert_allclose(LQRController(problem)(x), -K @ x, rtol=1e-12)


def test_lqr_controller_clips_into_the_box():
    problem = load_problem("double_integrator", constrained=True)
    controller = LQRController(problem)
    u = controller(np.array([10.0, 0.0]))
    assert u.shape == (1,) and u[0] == -1.0
    with pytest.raises(ValueError, match="x: .*NaN or inf"):
        controller(np.array([np.nan, 0.0]))


# ---------------------------------------------------------------- OSQP against exact answers
def test_osqp_equals_clip_on_diagonal_r():
    R = np.diag([0.5, 2.0])
    problem = two_input_problem(R, [-1.0, -0.5], [2.0, 0.5])
    pred = SetPredictor(2)
    by_osqp = CoNNController(pred, problem, qp="osqp")
    by_clip = CoNNController(pred, problem, qp="clip")
    rng = np.random.default_rng(1)
    for _ in range(200):
        x = rng.normal(scale=2.0, size=2)
        pred.lam = rng.normal(scale=5.0, size=2)
        np.testing.assert_allclose(by_osqp(x), by_clip(x), atol=1e-6)


def test_osqp_on_non_diagonal_r_with_bounds_solves_the_box_qp_not_the_clip():
    problem = load_problem("attitude", constrained=True)
    pred = SetPredictor(problem.nx)
    controller = CoNNController(pred, problem, qp="osqp")
    lb, ub = problem.u_min, problem.u_max
    rng = np.random.default_rng(2)
    largest_difference = 0.0
    for _ in range(100):
        x = rng.normal(scale=0.3, size=problem.nx)
        pred.lam = rng.normal(scale=10.0, size=problem.nx)
        u = controller(x)
        q = np.asarray(problem.pmp.qp_q(x, pred.lam), dtype=float).ravel()
        assert np.all(u >= lb) and np.all(u <= ub)
        assert kkt_residual(problem.R, q, lb, ub, u) <= 1e-6
        clipped = np.asarray(problem.pmp.u_saturated(x, pred.lam), dtype=float).ravel()
        largest_difference = max(largest_difference, float(np.abs(u - clipped).max()))
    assert largest_difference > 1e-2  # the per-input clip is not the argmin for this R


def test_clip_is_refused_for_non_diagonal_r_with_bounds():
    problem = load_problem("attitude", constrained=True)
    with pytest.raises(UnsupportedProblemError, match='qp="clip".*non-diagonal R.*qp="osqp"'):
        CoNNController(SetPredictor(problem.nx), problem, qp="clip")


@pytest.mark.parametrize("qp", ["clip", "osqp", pytest.param("quadprog", marks=needs_quadprog)])
def test_infinite_bounds_work_with_every_backend(qp):
    R = np.diag([1.0, 3.0])
    problem = two_input_problem(R, [-1.0, -np.inf], [np.inf, 0.5])
    pred = SetPredictor(2)
    controller = CoNNController(pred, problem, qp=qp)
    rng = np.random.default_rng(3)
    for _ in range(30):
        x = rng.normal(size=2)
        pred.lam = rng.normal(scale=4.0, size=2)
        exact = np.asarray(problem.pmp.u_saturated(x, pred.lam), dtype=float).ravel()  # diagonal R: exact
        np.testing.assert_allclose(controller(x), exact, atol=1e-6)


spd_2x2 = st.tuples(
    st.floats(0.3, 3.0), st.floats(0.3, 3.0), st.floats(-0.9, 0.9)
).map(lambda a: np.array([[a[0] ** 2, a[2] * a[0] * a[1]], [a[2] * a[0] * a[1], a[1] ** 2]]))
lower = st.one_of(st.just(-np.inf), st.floats(-5.0, 0.0))
upper = st.one_of(st.just(np.inf), st.floats(0.0, 5.0))
vec2 = st.lists(st.floats(-3.0, 3.0), min_size=2, max_size=2).map(np.array)
costate2 = st.lists(st.floats(-20.0, 20.0), min_size=2, max_size=2).map(np.array)


@pytest.mark.parametrize("qp, tol", [("osqp", 1e-6), ("exact", 1e-12)])
@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(R=spd_2x2, lo=st.tuples(lower, lower), hi=st.tuples(upper, upper), x=vec2, lam=costate2)
def test_box_qp_input_is_inside_the_bounds_and_optimal(qp, tol, R, lo, hi, x, lam):
    """OSQP to its tolerance, the exact QP (clip or enumeration fused with q) to rounding."""
    problem = two_input_problem(R, list(lo), list(hi))
    pred = SetPredictor(2)
    controller = CoNNController(pred, problem, qp=qp)
    pred.lam = lam
    u = controller(x)
    assert np.all(u >= problem.u_min) and np.all(u <= problem.u_max)  # no tolerance
    q = np.asarray(problem.pmp.qp_q(x, lam), dtype=float).ravel()
    assert kkt_residual(problem.R, q, problem.u_min, problem.u_max, u) <= tol * (1 + np.abs(q).max())
    exact = active_set_box_qp(problem.R, q, problem.u_min, problem.u_max)
    assert kkt_residual(problem.R, q, problem.u_min, problem.u_max, exact) <= 1e-9
    np.testing.assert_allclose(u, exact, atol=tol)
    if qp == "exact":
        np.testing.assert_allclose(controller.qp.solve(q), u, rtol=0, atol=1e-14)  # fused or not: the same
    elif HAVE_QUADPROG:
        np.testing.assert_allclose(u, CoNNController(pred, problem, qp="quadprog")(x), atol=1e-6)


def test_exact_qp_three_inputs_and_its_limits():
    rng = np.random.default_rng(7)
    A = rng.normal(size=(3, 3))
    P = A @ A.T + 0.3 * np.eye(3)
    qp = ExactQP(P, [-1.0, -np.inf, -0.5], [1.0, 2.0, np.inf])
    Q = rng.normal(scale=4.0, size=(300, 3))
    U = qp.solve_batch(Q)
    for q, u in zip(Q, U):
        assert kkt_residual(P, q, qp.lb, qp.ub, u) <= 1e-12 * (1 + np.abs(q).max())
    assert qp.method == "enumerate"
    with pytest.raises(UnsupportedProblemError, match="too many above nu = 6"):
        B = rng.normal(size=(7, 7))
        ExactQP(B @ B.T + np.eye(7), -np.ones(7), np.ones(7))


def test_osqp_backend_is_set_up_once_and_falls_back_explicitly():
    P = np.array([[2.0, 0.5], [0.5, 1.0]])
    qp = OSQPQP(P, [-1.0, -1.0], [1.0, 1.0])
    model = qp._model
    for q in np.random.default_rng(4).normal(size=(10, 2)):
        qp.solve(q)
    assert qp._model is model and qp.fallbacks == 0
    hopeless = OSQPQP(P, [-1.0, -1.0], [1.0, 1.0], max_iter=1)
    q = np.array([3.0, -4.0])
    u = hopeless.solve(q)  # OSQP stops unsolved: the exact active-set method answers, counted
    assert hopeless.fallbacks == 1 and hopeless.last_fallback_status == "OSQP_MAX_ITER_REACHED"
    assert kkt_residual(P, q, hopeless.lb, hopeless.ub, u) <= 1e-12


def test_batch_equals_single_calls():
    problem = load_problem("vanderpol").bounded(-1.0, 1.0)  # state-dependent g(x)
    rng = np.random.default_rng(5)
    X = rng.uniform(-3, 3, size=(50, 2))
    W = rng.normal(size=(2, 2))
    pred = lambda x: W @ x + np.sin(x)  # noqa: E731 - a plain callable predictor
    for qp in ("clip", "osqp"):
        controller = CoNNController(pred, problem, qp=qp)
        np.testing.assert_allclose(controller.batch(X), np.array([controller(x) for x in X]), atol=1e-6)


# -------------------------------------------------------------------------- user errors
def test_non_finite_state_raises():
    controller = CoNNController(paper_lam0, load_problem("paper_1d"), qp="clip")
    for bad in (np.array([np.nan]), np.array([np.inf])):
        with pytest.raises(ValueError, match="x: .*NaN or inf"):
            controller(bad)
    with pytest.raises(ValueError, match=r"x: expected shape \(1,\)"):
        controller(np.array([1.0, 2.0]))


def test_non_finite_costate_raises():
    problem = load_problem("paper_1d")
    pred = SetPredictor(1)
    controller = CoNNController(pred, problem, qp="clip")
    pred.lam = np.array([np.nan])
    with pytest.raises(ValueError, match="non-finite co-state"):
        controller(np.array([1.0]))


def test_fingerprint_mismatch_raises_and_the_unbounded_twin_is_accepted():
    paper = load_problem("paper_1d")

    class Trained(SetPredictor):
        def __init__(self, fingerprint):
            super().__init__(1)
            self.fingerprint = fingerprint

    with pytest.raises(ValueError, match="trained for another problem, .*not for problem"):
        CoNNController(Trained(load_problem("paper_1d").replace(Q=2.0).fingerprint), paper)
    # Trained on the unconstrained TPBVP, applied with the bounds: fine.
    CoNNController(Trained(paper.fingerprint), load_problem("paper_1d", constrained=True), qp="clip")


def test_wrong_predictor_and_qp_arguments_raise():
    problem = load_problem("paper_1d")
    with pytest.raises(ValueError, match=r"conn.lam0: expected a co-state of shape \(1,\)"):
        CoNNController(lambda x: np.zeros(3), problem)
    with pytest.raises(TypeError, match="co-state predictor"):
        CoNNController(42, problem)
    with pytest.raises(ValueError, match="unknown QP solver"):
        CoNNController(paper_lam0, problem, qp="no_such_solver")
    with pytest.raises(ValueError, match="not installed.*installed solvers"):
        make_box_qp(problem, "mosek")


def test_timing_is_split_into_network_and_qp():
    controller = CoNNController(paper_lam0, load_problem("paper_1d"), qp="osqp")
    controller(np.array([0.5]))
    timing = controller.last_timing
    assert set(timing) == {"network", "qp", "total"}
    assert timing["network"] > 0 and timing["qp"] > 0


def test_normal_path_prints_nothing(capfd):
    problem = load_problem("paper_1d")  # unbounded: OSQP 1.x would print "Polishing not needed"
    controller = CoNNController(paper_lam0, problem, qp="osqp")
    for x in np.linspace(-3, 3, 20):
        controller(np.array([x]))
    NMPCController(problem, N=40)(np.array([1.0]))
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_clip_qp_solves_unbounded_non_diagonal_exactly():
    P = np.array([[2.0, 0.5], [0.5, 1.0]])
    q = np.array([1.0, -2.0])
    np.testing.assert_allclose(ClipQP(P, -np.inf, np.inf).solve(q), -np.linalg.solve(P, q), rtol=1e-14)


# ---------------------------------------------------------------------------- baselines
def test_expert_first_input_is_the_exact_law_on_paper_1d():
    problem = load_problem("paper_1d")
    expert = ExpertController(problem)
    for x0 in (1.0, -2.0):
        expert.reset()
        u = expert(np.array([x0]))
        np.testing.assert_allclose(u, [-paper_lam0(x0)], rtol=1e-5)


def test_expert_in_the_loop_follows_the_exact_law_and_warm_starts():
    from octoolbox.simulate import simulate

    problem = load_problem("paper_1d")
    expert = ExpertController(problem)
    run = simulate(problem, expert, [2.0], T=0.25)
    exact = simulate(problem, CoNNController(paper_lam0, problem, qp="clip"), [2.0], T=0.25)
    np.testing.assert_allclose(run.u, exact.u, rtol=1e-5)
    assert [h["warm"] for h in expert.history] == [False, True, True, True, True]


def test_expert_with_bounds_and_non_diagonal_r_applies_the_exact_box_qp():
    problem = load_problem("attitude", constrained=True)
    expert = ExpertController(problem)
    x = np.array([0.0, 0.4, 0.0, 0.05, 0.0, -0.05])
    u = expert(x)
    lam0 = expert.last_solution.lam[0]
    q = np.asarray(problem.pmp.qp_q(x, lam0), dtype=float).ravel()
    grad = problem.R @ u + q  # KKT of the box QP: the multipliers' signs, zero gradient on free inputs
    at_lo, at_hi = u <= -0.5 + 1e-12, u >= 0.5 - 1e-12
    assert at_lo.any() or at_hi.any()
    assert np.all(grad[at_lo] >= -1e-9) and np.all(grad[at_hi] <= 1e-9)
    assert np.abs(grad[~(at_lo | at_hi)]).max(initial=0.0) < 1e-9
    assert np.all(np.abs(u) <= 0.5)


def test_expert_with_bounds_applies_the_saturated_law():
    problem = load_problem("paper_1d", constrained=True)
    u = ExpertController(problem)(np.array([-4.0]))
    assert u[0] == pytest.approx(20.1, abs=1e-9) and u[0] <= 20.1


def test_nmpc_first_input_is_close_to_the_expert():
    problem = load_problem("paper_1d")
    nmpc = NMPCController(problem)
    for x0 in (1.0, 2.0):
        nmpc.reset()
        np.testing.assert_allclose(nmpc(np.array([x0])), [-paper_lam0(x0)], rtol=2e-2)
    u_next = nmpc(np.array([1.9]))  # warm started from the shifted previous solution
    np.testing.assert_allclose(u_next, [-paper_lam0(1.9)], rtol=2e-2)
    assert nmpc.history[-1]["warm"] and nmpc.history[-1]["niter"] <= 5


def test_nmpc_first_input_converges_to_the_expert_at_first_order():
    # Trapezoidal collocation's first-node input differs from u*(0) by O(h) on fast
    # transients (about 10 % at x0 = -2 with dt = 0.05): halving h about halves it (the
    # observed order rises towards 1: 0.73, 0.84).
    problem = load_problem("paper_1d")
    exact = -paper_lam0(-2.0)
    errors = [abs(NMPCController(problem, N=N)(np.array([-2.0]))[0] - exact) for N in (100, 200, 400)]
    rates = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert rates[1] > rates[0] > 0.6, (errors, rates)


def test_nmpc_first_input_is_near_the_best_held_input():
    # That O(h) difference is towards the input that is optimal when held over dt: U_0 is
    # within 1.5 % of the sampled-data optimum's first input, u*(0) is 12 % away from it.
    from octoolbox.solvers import sampled_data_optimum

    problem = load_problem("paper_1d")
    held = sampled_data_optimum(problem, [-2.0]).u[0, 0]
    u0 = NMPCController(problem)(np.array([-2.0]))[0]
    assert abs(u0 - held) <= 0.015 * abs(held) < 0.2 * abs(-paper_lam0(-2.0) - held)
