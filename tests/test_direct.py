"""The direct (trapezoidal collocation + IPOPT) solver.

References: the indirect solution at a tight tolerance (itself checked against the HJB
value in test_indirect.py) for the convergence order; the Riccati co-state P x for the
multiplier convention; finite differences of the optimal NLP cost in x0 for lam(0).
"""

import numpy as np
import pytest
import scipy.linalg

import octoolbox as ot
import octoolbox.solvers.direct as direct_module  # only for BUILD_COUNT, the build counter

GRIDS = (200, 400, 800, 1600)


def fitted_order(errors, Ns):
    """Least-squares slope of log(error) against log(dt) with dt = T / N."""
    return float(np.polyfit(np.log(1.0 / np.asarray(Ns, dtype=float)), np.log(errors), 1)[0])


@pytest.mark.parametrize(
    "constrained, x0",
    [(False, -4.0), (False, 3.0), (True, -4.0)],
    ids=["unbounded x0=-4", "unbounded x0=3", "|u|<=20.1 x0=-4"],
)
def test_direct_cost_converges_to_indirect_cost_at_second_order(constrained, x0):
    """ACCEPTANCE: slope 2 +- 0.2 over N = 200..1600 and within 0.1 % at N = 1600."""
    problem = ot.load_problem("paper_1d", constrained=constrained)
    reference = ot.solve_indirect(problem, [x0], tol=1e-8)
    assert reference.success, reference.message
    errors = []
    for N in GRIDS:
        result = ot.solve_direct(problem, [x0], N)
        assert result.success, result.message
        errors.append(abs(result.cost - reference.cost) / reference.cost)
    errors = np.array(errors)
    order = fitted_order(errors, GRIDS)
    assert abs(order - 2.0) <= 0.2, f"fitted order {order:.3f}, errors {errors}"
    # the pairwise order tends to 2 as the grid refines (pre-asymptotic at the coarsest grid)
    last_pair = float(np.log2(errors[-2] / errors[-1]))
    assert abs(last_pair - 2.0) <= 0.1, f"order on the two finest grids {last_pair:.3f}"
    assert errors[-1] < 1e-3
    assert np.all(np.diff(errors) < 0)


# ----------------------------------------------------------------------------- multipliers
@pytest.fixture(scope="module")
def oscillator():
    problem = ot.load_problem("oscillator_2u")
    pmp = problem.pmp
    P = scipy.linalg.solve_continuous_are(pmp.A, pmp.B, problem.Q, problem.R)
    return problem, P


@pytest.mark.parametrize("x0", [[3.0, -1.0], [-2.0, 1.5]])
def test_direct_multipliers_are_the_pmp_costate(oscillator, x0):
    """ACCEPTANCE: direct lam agrees with the indirect lam and with P x(t) within O(dt)."""
    problem, P = oscillator
    x0 = np.array(x0)
    indirect = ot.solve_indirect(problem, x0)
    assert indirect.success
    errors, dts = [], []
    for N in (200, 400, 800):
        result = ot.solve_direct(problem, x0, N)
        assert result.success
        _, _, lam_ind = indirect(result.t)
        scale = np.abs(lam_ind).max()
        err_ind = np.abs(result.lam - lam_ind).max() / scale
        err_ric = np.abs(result.lam - result.x @ P.T).max() / scale
        dt = problem.T / N
        assert err_ind <= dt and err_ric <= dt  # O(dt) with constant 1 in relative terms
        errors.append(err_ind)
        dts.append(dt)
    errors = np.array(errors)
    assert np.all(errors[1:] / errors[:-1] < 0.6), f"co-state error does not shrink like dt or faster: {errors}"
    # sign and scale at t = 0: lam(0) = P x0 (a flipped sign would give an error of about 2)
    final = ot.solve_direct(problem, x0, 800)
    assert np.linalg.norm(final.lam[0] - P @ x0) / np.linalg.norm(P @ x0) < 1e-2


def test_direct_lam0_is_the_gradient_of_the_optimal_nlp_cost():
    problem = ot.load_problem("vanderpol")
    x0, h, N = np.array([0.8, -0.5]), 1e-4, 200
    base = ot.solve_direct(problem, x0, N)
    grad = []
    for e in np.eye(2):
        plus = ot.solve_direct(problem, x0 + h * e, N, warm_start=base)
        minus = ot.solve_direct(problem, x0 - h * e, N, warm_start=base)
        assert plus.success and minus.success
        grad.append((plus.cost - minus.cost) / (2 * h))
    np.testing.assert_allclose(base.lam[0], grad, rtol=1e-5, atol=1e-7)


# ----------------------------------------------------------------------------- build once
def test_second_solve_builds_nothing_and_warm_start_does_not_cost_more():
    # a name no other test uses: the name is part of the problem's identity, so the first
    # solve here must build, whatever other tests have cached
    problem = ot.load_problem("paper_1d").replace(name="build_once_check")
    N = 300
    before = direct_module.BUILD_COUNT
    cold = ot.solve_direct(problem, [-2.0], N)
    assert direct_module.BUILD_COUNT == before + 1
    again = ot.solve_direct(problem, [-2.1], N)
    warm = ot.solve_direct(problem, [-2.1], N, warm_start=cold)
    same_problem_new_object = ot.load_problem("paper_1d").replace(name="build_once_check")
    other = ot.solve_direct(same_problem_new_object, [1.0], N)
    assert direct_module.BUILD_COUNT == before + 1, "a re-solve of the same problem and N rebuilt the NLP"
    assert cold.success and again.success and warm.success and other.success
    assert warm.niter <= again.niter
    assert warm.cost == pytest.approx(again.cost, rel=1e-9)
    # a warm start from a (resampled) indirect solution converges too, in no more iterations
    seeded = ot.solve_direct(problem, [-2.1], N, warm_start=ot.solve_indirect(problem, [-2.1]))
    assert seeded.success and seeded.niter <= again.niter
    assert direct_module.BUILD_COUNT == before + 1
    # a different N is a different NLP
    ot.solve_direct(problem, [-2.0], N + 2)
    assert direct_module.BUILD_COUNT == before + 2


# ----------------------------------------------------------------------------- bounds
@pytest.mark.parametrize("name, x0, bound", [("paper_1d", [-4.0], 20.1), ("vanderpol", [1.0, 1.0], 1.0)])
def test_bounds_are_honoured_and_active(name, x0, bound):
    problem = ot.load_problem(name, constrained=True)
    result = ot.solve_direct(problem, x0)
    assert result.success, result.message
    assert np.all(result.u <= bound + 1e-8) and np.all(result.u >= -bound - 1e-8)
    assert np.abs(result.u).max() == pytest.approx(bound, abs=1e-6)  # the bound is active somewhere
    free = ot.solve_direct(problem.unbounded(), x0)
    assert np.abs(free.u).max() > bound * 1.05  # and the unbounded optimum would violate it
    assert result.cost > free.cost


def test_x_and_boundary_conditions_and_shapes():
    problem = ot.load_problem("cartpole")
    x0 = np.array([0.5, 0.2, 0.0, 0.0])
    result = ot.solve_direct(problem, x0)
    assert result.success
    assert result.t.shape == (problem.N + 1,) and result.x.shape == (problem.N + 1, 4)
    assert result.u.shape == (problem.N + 1, 1) and result.lam.shape == (problem.N + 1, 4)
    np.testing.assert_allclose(result.x[0], x0, atol=1e-9)
    np.testing.assert_allclose(result.x[-1], 0.0, atol=1e-9)
    # the trapezoidal defects vanish at the solution
    F = np.asarray(problem.pmp.dynamics(result.x.T, result.u.T), dtype=float).T
    h = problem.T / problem.N
    defects = result.x[1:] - result.x[:-1] - 0.5 * h * (F[1:] + F[:-1])
    assert np.abs(defects).max() < 1e-8


# ----------------------------------------------------------------------------- failure
def test_max_iter_one_returns_failure_with_ipopts_status():
    problem = ot.load_problem("vanderpol")
    result = ot.solve_direct(problem, [2.0, -1.0], max_iter=1)
    assert result.success is False
    assert result.status != 0
    assert result.message == "Maximum_Iterations_Exceeded"
    with pytest.raises(ot.SolverError, match=r"solve_direct: problem 'vanderpol' .*Maximum_Iterations_Exceeded") as info:
        ot.solve_direct(problem, [2.0, -1.0], max_iter=1, raise_on_failure=True)
    assert info.value.result.success is False


@pytest.mark.parametrize("N", [1, 0, 2.5, True, "100"])
def test_bad_grid_size_raises_value_error_naming_N(N):
    with pytest.raises(ValueError, match=r"^N: expected an integer number of intervals >= 2"):
        ot.solve_direct(ot.load_problem("paper_1d"), [1.0], N)


@pytest.mark.parametrize("x0, pattern", [([1.0], r"^x0: expected shape \(2,\)"), ([np.nan, 0.0], r"^x0: expected finite")])
def test_bad_x0_raises_value_error_naming_x0(x0, pattern):
    with pytest.raises(ValueError, match=pattern):
        ot.solve_direct(ot.load_problem("vanderpol"), x0)


def test_direct_collocation_object_solves_many_initial_states():
    problem = ot.load_problem("double_integrator")
    nlp = ot.DirectCollocation(problem, 400)
    P = np.array([[np.sqrt(3.0), 1.0], [1.0, np.sqrt(3.0)]])  # Riccati solution, Q = I, R = 1
    for x0 in ([1.0, 0.0], [0.0, 1.0], [-2.0, 0.5]):
        x0 = np.array(x0)
        res = nlp.solve(x0)
        assert res.success and res.method == "direct"
        # trapezoid error at dt = 0.05 is O(dt^2) ~ 1e-3 relative (measured 4e-4 .. 1.2e-3)
        assert res.cost == pytest.approx(0.5 * x0 @ P @ x0, rel=2e-3)
        assert res.cost == pytest.approx(ot.solve_direct(problem, x0, 400).cost, rel=1e-9)
