"""The OSQP box-QP backend's two stages (ADMM identification of the active set, then the
exact finish certified by the KKT conditions), not timed: against the enumerated exact QP
and :func:`active_set_box_qp` on random positive definite ``P`` (nu = 1..4) with none, some
and all bounds active, infinite, one-sided and degenerate bounds, sequences of close ``q``
(warm starts) and far jumps, wrong active-set guesses, the fallback counting, and silence
(OSQP prints nothing during a solve).
"""

from __future__ import annotations

import numpy as np
import pytest

import octoolbox as ot
from octoolbox import CoNNController, load_problem
from octoolbox.control import OSQPQP, active_set_box_qp
from octoolbox.control.exact_qp import ExactQP


def kkt_residual(P, q, lb, ub, u):
    """Natural residual of the box QP: zero exactly at the minimiser."""
    return float(np.abs(u - np.clip(u - (P @ u + q), lb, ub)).max())


def random_pd(rng, n, cond=10.0):
    """A random positive definite matrix with condition number ``cond`` and a random scale."""
    V, _ = np.linalg.qr(rng.normal(size=(n, n)))
    eig = np.geomspace(1.0, 1.0 / cond, n) * 10.0 ** rng.uniform(-1.0, 1.0)
    P = (V * eig) @ V.T
    return 0.5 * (P + P.T)


def random_bounds(rng, n, kinds=("box", "box", "lower", "upper", "free", "point")):
    lb, ub = np.empty(n), np.empty(n)
    for i in range(n):
        a, b = np.sort(rng.uniform(-2.0, 2.0, 2))
        kind = kinds[rng.integers(len(kinds))]
        lb[i], ub[i] = {"box": (a, b), "lower": (a, np.inf), "upper": (-np.inf, b), "free": (-np.inf, np.inf),
                        "point": (a, a)}[kind]
    return lb, ub


def linear_terms(rng, P, count):
    """``q`` whose unconstrained minimiser ``-P^{-1} q`` lies well inside, around and far outside
    a box of size ~1: none, some and all bounds active."""
    scales = np.repeat([0.05, 0.5, 1.5, 5.0, 50.0], -(-count // 5))[:count]
    U = rng.normal(size=(count, P.shape[0])) * scales[:, None]
    return -(U @ P.T)


def corner_terms(rng, P, lb, ub, count):
    """``q`` whose argmin is a corner of the box: every input at a finite bound (a random
    side where both are finite), with multipliers of the right sign."""
    out = []
    for _ in range(count):
        side = np.where(np.isfinite(lb) & (~np.isfinite(ub) | (rng.random(lb.size) < 0.5)), -1.0, 1.0)
        corner = np.where(side < 0, lb, ub)
        out.append(-(P @ corner) - side * rng.uniform(0.1, 5.0, lb.size))
    return np.array(out)


def assert_exact(qp, P, lb, ub, q, u, ref=None):
    scale = 1.0 + float(np.abs(q).max())
    assert u.shape == (P.shape[0],) and np.all(u >= lb) and np.all(u <= ub), (u, lb, ub)
    assert kkt_residual(P, q, lb, ub, u) <= 1e-11 * scale
    if ref is not None:
        assert np.abs(u - ref).max() <= 1e-9 * scale, (u, ref)


# ------------------------------------------------------------------ agreement with exact QPs
@pytest.mark.parametrize("nu", [1, 2, 3, 4])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_osqp_equals_the_enumerated_exact_qp(nu, seed):
    rng = np.random.default_rng(100 * nu + seed)
    P = random_pd(rng, nu, cond=10.0 ** rng.uniform(0.0, 3.0))
    # 0 inside every box (so that no bound is active for a small q), some one-sided bounds
    lb, ub = -rng.uniform(0.2, 2.0, nu), rng.uniform(0.2, 2.0, nu)
    side = rng.integers(0, 4, nu)
    lb[side == 2], ub[side == 3] = -np.inf, np.inf
    qp, exact = OSQPQP(P, lb, ub), ExactQP(P, lb, ub)
    Q = np.vstack([linear_terms(rng, P, 200), corner_terms(rng, P, lb, ub, 20)])
    rng.shuffle(Q)
    active_counts = set()
    for q in Q:
        u, ref = qp.solve(q), exact.solve(q)
        assert_exact(qp, P, lb, ub, q, u, ref)
        np.testing.assert_allclose(u, active_set_box_qp(P, q, lb, ub), rtol=0, atol=1e-9 * (1 + np.abs(q).max()))
        active_counts.add(int(np.sum((u == lb) | (u == ub))))
    assert {0, nu} <= active_counts  # no bound and every bound active both occurred
    assert qp.fallbacks == 0


@pytest.mark.parametrize("nu", [2, 3, 4])
def test_mixed_bound_kinds_infinite_one_sided_and_points(nu):
    rng = np.random.default_rng(7 + nu)
    for _ in range(6):
        P = random_pd(rng, nu, cond=100.0)
        lb, ub = random_bounds(rng, nu)
        qp, exact = OSQPQP(P, lb, ub), ExactQP(P, lb, ub)
        for q in linear_terms(rng, P, 60):
            u = qp.solve(q)
            assert_exact(qp, P, lb, ub, q, u, exact.solve(q))
            point = lb == ub
            assert np.array_equal(u[point], lb[point])
        assert qp.fallbacks == 0


def test_one_input_every_bound_kind():
    rng = np.random.default_rng(3)
    for lb, ub in [(-20.1, 20.1), (0.0, np.inf), (-np.inf, 0.0), (-np.inf, np.inf), (1.5, 1.5), (-3.0, -1.0)]:
        P = np.array([[10.0 ** rng.uniform(-2, 2)]])
        qp = OSQPQP(P, lb, ub)
        for q in rng.normal(scale=3.0 * P[0, 0] * max(1.0, abs(lb) if np.isfinite(lb) else 1.0), size=(100, 1)):
            u = qp.solve(q)
            expected = np.clip(-q / P[0, 0], lb, ub)
            assert np.array_equal(u, expected) or abs(u[0] - expected[0]) <= 1e-15 * (1 + abs(expected[0]))
        assert qp.full_solves == 0 and qp.fallbacks == 0


def test_no_finite_bound_is_the_linear_solve():
    rng = np.random.default_rng(4)
    P = random_pd(rng, 3, cond=50.0)
    qp = OSQPQP(P, -np.inf, np.inf)
    for q in rng.normal(scale=10.0, size=(50, 3)):
        np.testing.assert_allclose(qp.solve(q), -np.linalg.solve(P, q), rtol=1e-12, atol=1e-12)


def test_zero_q_and_box_without_zero():
    P = np.array([[2.0, 0.5], [0.5, 1.0]])
    qp = OSQPQP(P, [-1.0, -1.0], [1.0, 1.0])
    assert np.array_equal(qp.solve(np.zeros(2)), np.zeros(2))
    lb, ub = np.array([0.5, -3.0]), np.array([2.0, -1.0])  # 0 outside the box
    qp = OSQPQP(P, lb, ub)
    for q in (np.zeros(2), np.array([1e-12, 0.0])):
        assert_exact(qp, P, lb, ub, q, qp.solve(q), ExactQP(P, lb, ub).solve(q))


# ------------------------------------------------------------------ warm starts
@pytest.mark.parametrize("nu", [1, 3])
def test_close_sequences_and_far_jumps_stay_exact(nu):
    rng = np.random.default_rng(11)
    P = random_pd(rng, nu, cond=5.0)
    lb, ub = -np.ones(nu), np.ones(nu)
    qp, exact = OSQPQP(P, lb, ub), ExactQP(P, lb, ub)
    # a closed-loop-like walk that crosses the bounds back and forth, with far jumps in between
    walk = np.cumsum(rng.normal(scale=0.05, size=(600, nu)), axis=0)
    walk[::97] += rng.normal(scale=20.0, size=walk[::97].shape)
    Q = -(np.sin(walk) * 2.5) @ P.T
    for q in Q:
        assert_exact(qp, P, lb, ub, q, qp.solve(q), exact.solve(q))
    # well conditioned: the identification answers nearly every step
    assert qp.full_solves <= 0.02 * len(Q) and qp.fallbacks == 0


def test_reset_and_repeated_q():
    rng = np.random.default_rng(12)
    P = random_pd(rng, 2, cond=3.0)
    lb, ub = np.array([-1.0, -0.5]), np.array([1.0, 0.5])
    qp = OSQPQP(P, lb, ub)
    q = np.array([3.0, -0.2])
    first = qp.solve(q)
    for _ in range(3):
        assert np.array_equal(qp.solve(q), first)
    qp.reset()
    assert np.array_equal(qp.solve(q), first)
    assert qp.last_iter == qp.identify_iter == 5


# ------------------------------------------------------------------ wrong guesses, fallbacks
def test_a_wrong_active_set_is_rejected_by_the_certificate():
    P = np.array([[2.0, 0.5], [0.5, 1.0]])
    lb, ub = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    qp = OSQPQP(P, lb, ub)
    q = np.array([3.0, -4.0])  # the argmin is (-1, 1): lower bound on u0, upper bound on u1
    right = qp._certified(q, np.array([-1.0, 1.0]))
    np.testing.assert_array_equal(right, [-1.0, 1.0])
    for wrong in ([0.0, 0.0], [1.0, 1.0], [-1.0, 0.0], [0.0, 1.0], [-1.0, -1.0], [np.nan, np.nan]):
        assert qp._certified(q, np.array(wrong)) is None, wrong
    q_free = np.array([0.1, -0.1])  # the argmin is free
    np.testing.assert_allclose(qp._certified(q_free, np.zeros(2)), -np.linalg.solve(P, q_free), rtol=1e-14)
    assert qp._certified(q_free, np.array([1.0, 0.0])) is None


def test_guesses_that_always_fail_still_end_at_the_exact_argmin(monkeypatch):
    rng = np.random.default_rng(13)
    P = random_pd(rng, 3, cond=30.0)
    lb, ub = -np.ones(3), np.ones(3)
    qp, exact = OSQPQP(P, lb, ub), ExactQP(P, lb, ub)
    monkeypatch.setattr(qp, "_certified", lambda q, y: None)  # no active set ever certified
    Q = linear_terms(rng, P, 40)
    for q in Q:
        assert_exact(qp, P, lb, ub, q, qp.solve(q), exact.solve(q))  # active_set_box_qp from OSQP's x
    assert qp.full_solves == len(Q) and qp.fallbacks == 0


def test_short_identification_on_an_ill_conditioned_p_falls_through_exactly():
    rng = np.random.default_rng(14)
    P = random_pd(rng, 4, cond=1e5)
    lb, ub = -np.ones(4), np.ones(4)
    qp, exact = OSQPQP(P, lb, ub, identify_iter=1), ExactQP(P, lb, ub)
    Q = linear_terms(rng, P, 100)
    for q in Q:
        assert_exact(qp, P, lb, ub, q, qp.solve(q), exact.solve(q))
    assert 0 < qp.full_solves < len(Q) and qp.fallbacks == 0
    assert qp.last_iter >= 2


def test_fallback_counting():
    P = np.array([[2.0, 0.5], [0.5, 1.0]])
    lb, ub = [-1.0, -1.0], [1.0, 1.0]
    q = np.array([3.0, -4.0])
    # a max_iter not above identify_iter turns identification off: every solve runs OSQP to eps
    hopeless = OSQPQP(P, lb, ub, max_iter=1)
    assert hopeless.identify_iter == 0 and hopeless._fast_model is None
    u = hopeless.solve(q)
    assert hopeless.fallbacks == 1 and hopeless.last_fallback_status == "OSQP_MAX_ITER_REACHED"
    assert hopeless.full_solves == 0
    np.testing.assert_array_equal(u, [-1.0, 1.0])
    # identification off by request: OSQP to eps, then the exact finish; no fallback
    plain = OSQPQP(P, lb, ub, identify_iter=0)
    np.testing.assert_array_equal(plain.solve(q), [-1.0, 1.0])
    assert plain.fallbacks == 0 and plain.full_solves == 0 and plain.last_iter > 0
    # the default: identified and certified, no OSQP run to eps
    default = OSQPQP(P, lb, ub)
    np.testing.assert_array_equal(default.solve(q), [-1.0, 1.0])
    assert default.fallbacks == 0 and default.full_solves == 0 and default.last_iter == 5


def test_numpy_finish_equals_python_finish(monkeypatch):
    rng = np.random.default_rng(15)
    for nu in (2, 4):
        P = random_pd(rng, nu, cond=20.0)
        lb, ub = random_bounds(rng, nu)
        python_qp = OSQPQP(P, lb, ub)
        monkeypatch.setattr(OSQPQP, "python_finish_max_nu", 0)
        numpy_qp = OSQPQP(P, lb, ub)
        monkeypatch.undo()
        assert python_qp._python_finish and not numpy_qp._python_finish
        for q in linear_terms(rng, P, 60):
            a, b = python_qp.solve(q), numpy_qp.solve(q)
            assert_exact(python_qp, P, lb, ub, q, a, b)


def test_more_inputs_than_the_python_finish_takes():
    rng = np.random.default_rng(16)
    nu = OSQPQP.python_finish_max_nu + 4
    P = random_pd(rng, nu, cond=10.0)
    lb, ub = -np.ones(nu), np.ones(nu)
    qp = OSQPQP(P, lb, ub)
    assert not qp._python_finish
    for q in linear_terms(rng, P, 40):
        assert_exact(qp, P, lb, ub, q, qp.solve(q), active_set_box_qp(P, q, lb, ub))
    assert qp.fallbacks == 0


def test_the_active_set_cache_is_bounded():
    rng = np.random.default_rng(17)
    nu = 7  # 3**7 = 2187 active sets
    P = random_pd(rng, nu, cond=3.0)
    lb, ub = -np.ones(nu), np.ones(nu)
    qp = OSQPQP(P, lb, ub)
    seen = set()
    for q in linear_terms(rng, P, 600):
        u = qp.solve(q)
        assert_exact(qp, P, lb, ub, q, u, active_set_box_qp(P, q, lb, ub))
        seen.add(tuple(np.sign((u == ub).astype(int) - (u == lb).astype(int))))
        assert len(qp._patterns) <= 256
    assert len(seen) > 256  # the cache was emptied at least once


def test_a_numerically_singular_p_keeps_the_projected_osqp_solution():
    P = np.diag([1.0, 1e-15])  # cond 1e15: no identification, no exact finish
    lb, ub = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    qp = OSQPQP(P, lb, ub)
    assert qp.identify_iter == 0 and not qp._exact
    for q in (np.array([0.5, 1.0]), np.array([-3.0, -2.0])):
        u = qp.solve(q)
        assert np.all(u >= lb) and np.all(u <= ub) and kkt_residual(P, q, lb, ub, u) <= 1e-6


def test_q_as_a_list_a_column_or_ints():
    P = np.array([[2.0, 0.5], [0.5, 1.0]])
    qp = OSQPQP(P, [-1.0, -1.0], [1.0, 1.0])
    for q in ([3.0, -4.0], np.array([[3.0], [-4.0]]), np.array([3, -4]), np.array([3.0, 0.0, -4.0])[::2]):
        np.testing.assert_array_equal(qp.solve(q), [-1.0, 1.0])


# ------------------------------------------------------------------ silence
def test_solves_print_nothing(capfd):
    rng = np.random.default_rng(18)
    P = random_pd(rng, 2, cond=1e4)
    cases = [OSQPQP(P, -np.ones(2), np.ones(2)), OSQPQP(P, -np.ones(2), np.ones(2), identify_iter=0),
             OSQPQP(P, -np.ones(2), np.ones(2), max_iter=1), OSQPQP(np.eye(1), -1.0, 1.0),
             OSQPQP(P, -np.inf, np.inf)]
    capfd.readouterr()
    for qp in cases:
        for q in linear_terms(rng, qp.P, 30):
            qp.solve(q)  # free, partly and fully active; identified, run to eps, fallen back
        qp.reset()
    assert cases[0].full_solves > 0 and cases[2].fallbacks > 0
    out, err = capfd.readouterr()
    assert out == "" and err == ""


# ------------------------------------------------------------------ through the controller
def test_controller_osqp_equals_exact_on_a_non_diagonal_r():
    problem = load_problem("attitude", constrained=True)
    rng = np.random.default_rng(19)
    W = rng.normal(scale=3.0, size=(problem.nx, problem.nx))
    pred = lambda x: W @ x  # noqa: E731 - a plain callable predictor
    osqp_c = CoNNController(pred, problem, qp="osqp")
    exact_c = CoNNController(pred, problem, qp="exact")
    X = rng.uniform(-2.0, 2.0, size=(300, problem.nx))
    U = np.array([osqp_c(x) for x in X])
    np.testing.assert_allclose(U, np.array([exact_c(x) for x in X]), rtol=0, atol=1e-12)
    assert np.isin(U, [problem.u_min[0], problem.u_max[0]]).any()  # some bounds were active
    np.testing.assert_allclose(osqp_c.batch(X), U, rtol=0, atol=1e-12)
    assert osqp_c.qp.fallbacks == 0


@pytest.mark.parametrize("qp", ["osqp", "clip"])
def test_controller_state_and_costate_checks(qp):
    problem = load_problem("vanderpol").bounded(-1.0, 1.0)
    controller = CoNNController(lambda x: np.array([0.3, -0.2]), problem, qp=qp)
    ref = controller(np.array([0.5, -0.5]))
    # other types and dtypes of a good state are converted as before
    for x in ([0.5, -0.5], np.array([0.5, -0.5], dtype=np.float32), np.array([[0.5], [-0.5]])):
        np.testing.assert_allclose(controller(x), ref, rtol=1e-6)
    # a state whose sum overflows is still finite: no error from the state check
    with np.errstate(over="ignore"):
        assert np.isfinite(controller(np.array([1e308, 1e308]))).all()
    for bad in (np.array([np.nan, 0.0]), np.array([np.inf, -np.inf]), np.array([1.0, -np.inf])):
        with pytest.raises(ValueError, match=r"^x: the state contains NaN or inf"):
            controller(bad)
    with pytest.raises(ValueError, match=r"^x: expected shape \(2,\)"):
        controller(np.array([1.0, 2.0, 3.0]))
    nan_costate = CoNNController(lambda x: np.array([np.nan, np.nan]), problem, qp=qp)
    with pytest.raises(ValueError, match=r"^conn.lam0: returned the non-finite co-state"):
        nan_costate(np.array([0.5, -0.5]))
    huge = CoNNController(lambda x: np.array([1e160, 1e160]), problem, qp=qp)  # q'q overflows, q is finite
    u = huge(np.array([0.5, -0.5]))
    assert np.all(np.abs(u) <= 1.0)


def test_controller_osqp_closed_loop_equals_exact():
    problem = load_problem("paper_1d", constrained=True)
    pred = lambda x: 3.0 * x + 0.2 * x**3  # noqa: E731 - saturates the input for large |x|
    runs = {}
    for qp in ("osqp", "exact"):
        runs[qp] = ot.simulate(problem, CoNNController(pred, problem, qp=qp), np.array([4.0]), T=5.0)
    np.testing.assert_array_equal(runs["osqp"].u, runs["exact"].u)
    assert np.isin(runs["osqp"].u, [problem.u_min[0], problem.u_max[0]]).any()
