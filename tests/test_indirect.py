"""The indirect (PMP boundary value problem) solver against exact references.

Oracles:

* the paper's 1-D problem, whose infinite-horizon value function follows in closed form
  from the stationary Hamilton-Jacobi-Bellman equation (see :func:`paper_1d_value`);
* a linear problem with a non-diagonal R, whose value is 1/2 x0'P x0 and whose co-state
  is P x with P from the algebraic Riccati equation (scipy's solve_continuous_are).
"""

import numpy as np
import pytest
import scipy.linalg

import octoolbox as ot


def paper_1d_value_gradient(x):
    """V'(x) = x (1 - x + sqrt((1 - x)^2 + 1)), the stabilising root of the stationary HJB."""
    x = np.asarray(x, dtype=float)
    return x * (1.0 - x + np.sqrt((1.0 - x) ** 2 + 1.0))


def paper_1d_value(x):
    r"""Exact infinite-horizon optimal cost of ``min 1/2 int (x^2 + u^2)``, ``xdot = -x^2 + x + u``.

    Derivation. The value function V satisfies the stationary HJB equation
    ``0 = min_u [1/2 x^2 + 1/2 u^2 + V'(x) (-x^2 + x + u)]``. The minimiser is ``u = -V'``,
    so ``0 = 1/2 x^2 - 1/2 V'^2 + V' (x - x^2)``, i.e. ``V'^2 - 2 x (1 - x) V' - x^2 = 0``,
    whose roots are ``V' = x (1 - x) +- |x| sqrt((1 - x)^2 + 1)``. The stabilising root (the
    closed loop ``xdot = -x sqrt((1 - x)^2 + 1)`` must drive x to 0 from either side, and
    V >= 0) is ``V'(x) = x (1 - x + sqrt((1 - x)^2 + 1))``. With V(0) = 0,

    ``V(x) = int_0^x s (1 - s) ds + int_0^x s sqrt((1 - s)^2 + 1) ds``.

    The first integral is ``x^2/2 - x^3/3``. In the second substitute ``z = s - 1``:
    ``int (z + 1) sqrt(z^2 + 1) dz = (z^2 + 1)^{3/2} / 3 + (z sqrt(z^2 + 1) + asinh z) / 2 =: F(z)``,
    so ``V(x) = x^2/2 - x^3/3 + F(x - 1) - F(-1)``. (A test below checks V' against the
    derivative of this V by finite differences, so the two formulas cannot drift apart.)
    """
    x = np.asarray(x, dtype=float)

    def F(z):
        r = np.sqrt(z * z + 1.0)
        return r**3 / 3.0 + 0.5 * (z * r + np.arcsinh(z))

    return x**2 / 2.0 - x**3 / 3.0 + F(x - 1.0) - F(-1.0)


def test_hjb_oracle_is_self_consistent():
    xs = np.linspace(-5.0, 5.0, 41)
    h = 1e-5
    np.testing.assert_allclose((paper_1d_value(xs + h) - paper_1d_value(xs - h)) / (2 * h), paper_1d_value_gradient(xs), rtol=1e-8, atol=1e-8)
    # and it solves the HJB: 1/2 x^2 - 1/2 V'^2 + V' (x - x^2) = 0
    dV = paper_1d_value_gradient(xs)
    np.testing.assert_allclose(0.5 * xs**2 - 0.5 * dV**2 + dV * (xs - xs**2), 0.0, atol=1e-9 * (1 + dV**2).max())
    assert paper_1d_value(0.0) == 0.0 and np.all(paper_1d_value(xs[xs != 0]) > 0)


@pytest.fixture(scope="module")
def paper_1d():
    return ot.load_problem("paper_1d")


# ----------------------------------------------------------------------------- acceptance
@pytest.mark.parametrize("x0", [-5.0, -2.0, 1.0, 5.0])
def test_paper_1d_indirect_cost_equals_the_hjb_value(paper_1d, x0):
    """ACCEPTANCE: cost within 0.1 % relative of the exact infinite-horizon value."""
    result = ot.solve_indirect(paper_1d, [x0])
    assert result.success, result.message
    V = paper_1d_value(x0)
    assert abs(result.cost - V) / V < 1e-3
    # what the solver actually achieves (about 1e-9): far inside the acceptance bound
    assert abs(result.cost - V) / V < 1e-6
    # lam(0) = V'(x0), and lam = V'(x) along the whole optimal path
    assert result.lam[0, 0] == pytest.approx(paper_1d_value_gradient(x0), rel=1e-6)
    scale = np.abs(result.lam).max()
    np.testing.assert_allclose(result.lam[:, 0], paper_1d_value_gradient(result.x[:, 0]), rtol=0, atol=1e-4 * scale)
    # boundary conditions, and the law u = -lam on the output
    assert result.x[0, 0] == pytest.approx(x0, abs=1e-9)
    assert abs(result.x[-1, 0]) < 1e-6
    np.testing.assert_allclose(result.u[:, 0], -result.lam[:, 0], rtol=1e-14)
    assert result.t[0] == 0.0 and result.t[-1] == paper_1d.T
    assert result.x.shape == (result.t.size, 1) and result.lam.shape == (result.t.size, 1)


@pytest.fixture(scope="module")
def oscillator():
    problem = ot.load_problem("oscillator_2u")
    assert not problem.R_is_diagonal
    pmp = problem.pmp
    P = scipy.linalg.solve_continuous_are(pmp.A, pmp.B, problem.Q, problem.R)
    return problem, P


@pytest.mark.parametrize("x0", [[1.0, 0.0], [0.0, 1.0], [-2.0, 1.5], [3.0, -1.0]])
def test_linear_non_diagonal_R_matches_riccati(oscillator, x0):
    """ACCEPTANCE: lam(0) = P x0 and cost = 1/2 x0'P x0, each within 1e-4 relative."""
    problem, P = oscillator
    x0 = np.array(x0)
    result = ot.solve_indirect(problem, x0)
    assert result.success, result.message
    lam0 = P @ x0
    assert np.linalg.norm(result.lam[0] - lam0) / np.linalg.norm(lam0) < 1e-4
    V = 0.5 * x0 @ P @ x0
    assert abs(result.cost - V) / V < 1e-4
    # the co-state is P x along the whole path, and u = -R^-1 B' lam
    np.testing.assert_allclose(result.lam, result.x @ P.T, rtol=0, atol=1e-4 * np.abs(lam0).max())
    np.testing.assert_allclose(result.u, -result.lam @ np.linalg.solve(problem.R, problem.pmp.B.T).T, rtol=1e-10, atol=1e-12)


def test_lqr_helper_matches_scipy(oscillator):
    problem, P = oscillator
    gain = ot.lqr(problem)
    np.testing.assert_allclose(gain.P, P, rtol=1e-12)
    np.testing.assert_allclose(gain.K, np.linalg.solve(problem.R, problem.pmp.B.T @ P), rtol=1e-12)
    assert np.all(np.linalg.eigvals(gain.A_cl).real < 0)


def test_double_integrator_textbook_riccati_solution():
    """P = [[sqrt 3, 1], [1, sqrt 3]] for Q = I, R = 1 (Anderson and Moore)."""
    problem = ot.load_problem("double_integrator")
    P = np.array([[np.sqrt(3.0), 1.0], [1.0, np.sqrt(3.0)]])
    np.testing.assert_allclose(ot.lqr(problem).P, P, rtol=1e-12)
    x0 = np.array([1.0, -2.0])
    result = ot.solve_indirect(problem, x0)
    assert result.success
    assert result.cost == pytest.approx(0.5 * x0 @ P @ x0, rel=1e-6)
    np.testing.assert_allclose(result.lam[0], P @ x0, rtol=1e-6)


# ----------------------------------------------------------------------------- constrained
def test_constrained_paper_1d_respects_bounds_and_saturates_at_the_start():
    problem = ot.load_problem("paper_1d", constrained=True)
    result = ot.solve_indirect(problem, [-4.0])
    assert result.success, result.message
    assert result.info["constrained"]
    assert np.all(np.abs(result.u) <= 20.1)
    assert result.u[0, 0] == pytest.approx(20.1, abs=1e-3)  # drift -20 at x = -4: full push
    # PMP with bounds: u = sat(-lam) along the path, up to the final smoothing eps * range / 2
    eps = result.info["eps_final"]
    np.testing.assert_allclose(result.u[:, 0], np.clip(-result.lam[:, 0], -20.1, 20.1), rtol=0, atol=0.5 * eps * 40.2 + 1e-9)
    # the bound costs something: more than the unconstrained optimum (x crawls away from -4)
    assert result.cost > paper_1d_value(-4.0) * (1 + 1e-3)
    # the unconstrained optimum violates the bound here, so the constraint is really active
    assert paper_1d_value_gradient(-4.0) < -20.1


def test_bounds_with_non_diagonal_R_solve_the_box_qp_law():
    """Attitude with |tau_i| <= 0.5 and a coupled R: the TPBVP under the smoothed box-QP law.

    Along the solution u must be the box QP's argmin of H at (x, lam): its KKT conditions
    (multipliers (R u + q)_i >= 0 at a lower bound, <= 0 at an upper one, 0 inside) hold to
    the smoothing's O(eps) order; the cost agrees with the direct solution on a fine grid and
    the bounds are active for a while (else this would test nothing new).
    """
    problem = ot.load_problem("attitude", constrained=True)
    x0 = [0.0, 0.4, 0.0, 0.05, 0.0, -0.05]
    result = ot.solve_indirect(problem, x0)
    assert result.success
    pmp = problem.pmp
    q = np.asarray(pmp.qp_q(result.x.T, result.lam.T), dtype=float).T
    grad = result.u @ problem.R.T + q
    lo, hi = result.u <= -0.5 + 1e-4, result.u >= 0.5 - 1e-4
    assert lo.any() or hi.any()
    scale = np.abs(grad).max()
    assert np.all(grad[lo] >= -1e-3 * scale) and np.all(grad[hi] <= 1e-3 * scale)
    assert np.abs(grad[~(lo | hi)]).max() < 1e-3 * scale
    assert np.all(np.abs(result.u) <= 0.5)
    direct = ot.solve_direct(problem, x0, N=1200)
    assert abs(direct.cost - result.cost) / result.cost < 1e-4


def test_empty_eps_schedule_is_rejected():
    with pytest.raises(ValueError, match=r"^eps_schedule: expected at least one"):
        ot.solve_indirect(ot.load_problem("paper_1d", constrained=True), [-4.0], eps_schedule=())


# ----------------------------------------------------------------------------- failure path
def test_bvp_that_cannot_converge_returns_failure_with_solve_bvps_message(paper_1d):
    # x0 = -5 needs ~440 mesh nodes; the LQR start has 201, so a 250-node cap must fail
    result = ot.solve_indirect(paper_1d, [-5.0], max_nodes=250, continuation=False, direct_seed=False)
    assert result.success is False
    assert result.status == 1  # solve_bvp: "maximum number of mesh nodes exceeded"
    assert result.message == "The maximum number of mesh nodes is exceeded."
    assert [a[0] for a in result.info["attempts"]] == ["cold"]
    assert not result.info["attempts"][0][1]


def test_bvp_failure_raises_solver_error_when_asked(paper_1d):
    with pytest.raises(ot.SolverError, match=r"solve_indirect: problem 'paper_1d' .*did not converge: The maximum number of mesh nodes is exceeded") as info:
        ot.solve_indirect(paper_1d, [-5.0], max_nodes=250, continuation=False, direct_seed=False, raise_on_failure=True)
    assert isinstance(info.value, RuntimeError)
    assert info.value.result is not None and info.value.result.success is False


def test_continuation_rescues_a_cold_start_that_fails():
    # cart-pole from 1.3 rad: the linearised-LQR guess is too far off for solve_bvp, while
    # walking x0 out from the target converges; the answer must match the direct optimum
    problem = ot.load_problem("cartpole")
    x0 = [0.0, 1.3, 0.0, 0.0]
    result = ot.solve_indirect(problem, x0, direct_seed=False, continuation=True)
    stages = [(a[0], bool(a[1])) for a in result.info["attempts"]]
    assert stages[0] == ("cold", False)
    assert stages[-1] == ("continuation s=1", True)
    assert result.success
    np.testing.assert_allclose(result.x[0], x0, atol=1e-9)
    direct = ot.solve_direct(problem, x0, 800)
    assert abs(direct.cost - result.cost) / result.cost < 5e-3


def test_failed_continuation_returns_an_iterate_from_x0_not_from_an_intermediate_state(paper_1d):
    result = ot.solve_indirect(paper_1d, [-5.0], max_nodes=300, direct_seed=False, continuation=True)
    assert result.success is False
    assert any(a[0].startswith("continuation") for a in result.info["attempts"])
    assert result.message == "The maximum number of mesh nodes is exceeded."
    assert result.x[0, 0] == pytest.approx(-5.0, abs=1e-9)


def test_initial_guess_from_a_neighbour_converges_to_the_same_solution(paper_1d):
    near = ot.solve_indirect(paper_1d, [-1.9])
    seeded = ot.solve_indirect(paper_1d, [-2.0], initial_guess=near)
    assert seeded.success and seeded.info["attempts"][0][0] == "cold"
    assert seeded.cost == pytest.approx(paper_1d_value(-2.0), rel=1e-6)


# ----------------------------------------------------------------------------- arguments
@pytest.mark.parametrize(
    "x0, pattern",
    [
        ([1.0, 2.0], r"^x0: expected shape \(1,\) for problem 'paper_1d', got \(2,\)"),
        ([np.nan], r"^x0: expected finite numbers"),
        ([np.inf], r"^x0: expected finite numbers"),
        ("abc", r"^x0: expected 1 numbers"),
    ],
)
def test_bad_x0_raises_value_error_naming_x0(paper_1d, x0, pattern):
    with pytest.raises(ValueError, match=pattern):
        ot.solve_indirect(paper_1d, x0)


def test_unknown_option_raises_type_error(paper_1d):
    with pytest.raises(TypeError, match="tolerance"):
        ot.solve_indirect(paper_1d, [1.0], tolerance=1e-3)


# ----------------------------------------------------------------------------- result
def test_trajectory_resample_and_plot(paper_1d):
    result = ot.solve_indirect(paper_1d, [2.0])
    grid = result.resample()
    assert grid.t.shape == (201,) and grid.x.shape == (201, 1) and grid.lam.shape == (201, 1)
    np.testing.assert_allclose(grid.t[1] - grid.t[0], 0.05)
    # the cubic interpolant of solve_bvp: the resampled co-state still satisfies lam = V'(x)
    np.testing.assert_allclose(grid.lam[:, 0], paper_1d_value_gradient(grid.x[:, 0]), atol=1e-4 * np.abs(grid.lam).max())
    assert grid.cost == result.cost
    with pytest.raises(ValueError, match=r"^dt: T / dt must be a positive integer"):
        result.resample(0.03)
    import matplotlib

    matplotlib.use("Agg")
    fig = result.plot()
    assert len(fig.axes) == 3
    assert [ax.get_ylabel() for ax in fig.axes] == ["x", "u", "lam"]
    import matplotlib.pyplot as plt

    plt.close(fig)
