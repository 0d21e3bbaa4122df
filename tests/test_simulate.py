"""Closed-loop simulation and the sampled-data limit, against exact references.

The reference for the integrator is the exact zero-order-hold closed loop of a linear
system, computed with matrix exponentials (Van Loan's method for the integrated quadratic
cost), which does not drift with the step count.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import scipy.linalg  # noqa: E402

from octoolbox import load_problem  # noqa: E402
from octoolbox.control import CoNNController, LQRController  # noqa: E402
from octoolbox.solvers import sampled_data_optimum  # noqa: E402
from octoolbox.simulate import KickSchedule, paper_disturbance, simulate, zoh_step_function  # noqa: E402


def paper_lam0(x):
    return x * (1 - x + np.sqrt((1 - x) ** 2 + 1))


def exact_zoh_lqr(problem, K, x0, dt, steps):
    """States and per-step costs of x' = Ax + Bu, u_k = -K x_k held over dt, exactly."""
    A, B = problem.pmp.A, problem.pmp.B
    nx, nu = B.shape
    F = np.zeros((nx + nu, nx + nu))
    F[:nx, :nx], F[:nx, nx:] = A, B
    W = scipy.linalg.block_diag(problem.Q, problem.R)
    n = nx + nu
    C = np.zeros((2 * n, 2 * n))
    C[:n, :n], C[:n, n:], C[n:, n:] = -F.T, W, F
    E = scipy.linalg.expm(C * dt)
    Phi = E[n:, n:]  # expm(F dt)
    M = Phi.T @ E[:n, n:]  # int_0^dt expm(F s)' W expm(F s) ds
    xs, costs = [np.asarray(x0, dtype=float)], []
    for _ in range(steps):
        z = np.concatenate([xs[-1], -K @ xs[-1]])
        costs.append(0.5 * z @ M @ z)
        xs.append((Phi @ z)[:nx])
    return np.array(xs), np.array(costs)


# ------------------------------------------------------------------------------ integrator
def test_zoh_cost_matches_the_matrix_exponential_reference_at_fourth_order():
    problem = load_problem("oscillator_2u")
    controller = LQRController(problem)
    x0, dt, T = np.array([1.5, -0.5]), 0.2, 6.0
    xs, costs = exact_zoh_lqr(problem, controller.K, x0, dt, int(round(T / dt)))
    errors = []
    for substeps in (1, 2, 4):
        run = simulate(problem, controller, x0, T=T, dt=dt, substeps=substeps)
        errors.append(abs(run.cost - costs.sum()))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(orders > 3.7), (errors, orders)  # RK4: fourth order in the substep

    run = simulate(problem, controller, x0, T=T, dt=dt, substeps=10)
    assert run.cost == pytest.approx(costs.sum(), rel=1e-9)
    np.testing.assert_allclose(run.step_costs, costs, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(run.x, xs, rtol=0, atol=1e-8)
    assert run.success and run.status == 0 and run.bounds_held
    assert run.final_distance == pytest.approx(np.linalg.norm(xs[-1]), rel=1e-6)


def test_paper_1d_exact_law_settles_with_the_paper_default_grid():
    problem = load_problem("paper_1d")
    run = simulate(problem, CoNNController(paper_lam0, problem, qp="clip"), [1.0])
    assert run.t.shape == (201,) and run.x.shape == (201, 1) and run.u.shape == (200, 1)
    assert run.final_distance < 1e-5 and run.success
    assert run.controller_time.shape == (200,) and np.all(run.controller_time > 0)


# ---------------------------------------------------------------------------- disturbances
@pytest.mark.parametrize("dt", [0.05, 0.1])
def test_paper_disturbance_kicks_at_the_right_instants(dt):
    problem = load_problem("paper_1d")
    controller = CoNNController(paper_lam0, problem, qp="clip")
    run = simulate(problem, controller, [1.0], dt=dt, disturbance=paper_disturbance())
    kicked = np.flatnonzero(run.kicks[:, 0])
    np.testing.assert_allclose(run.t[kicked], [1.0, 2.0, 3.0, 4.0, 5.0], atol=1e-12)
    np.testing.assert_array_equal(run.kicks[kicked, 0], [2.0, 2.0, -2.0, -2.0, 1.0])
    step = zoh_step_function(problem, dt, 10)
    for k in kicked:
        before = float(step(run.x[k - 1], run.u[k - 1])[0])
        assert run.x[k, 0] == pytest.approx(before + run.kicks[k, 0], abs=1e-12)
    assert run.final_distance < 1e-3  # the exact law settles after the paper's kicks


def test_paper_disturbance_along_a_direction_and_as_a_callable():
    problem = load_problem("double_integrator")
    controller = LQRController(problem)
    run = simulate(problem, controller, [0.0, 0.0], T=6.0, disturbance=paper_disturbance(direction=[0.0, 1.0]))
    kicked = np.flatnonzero(np.any(run.kicks != 0, axis=1))
    np.testing.assert_allclose(run.t[kicked], [1, 2, 3, 4, 5], atol=1e-12)
    assert np.all(run.kicks[:, 0] == 0) and run.kicks[kicked[0], 1] == 2.0
    default = simulate(problem, controller, [0.0, 0.0], T=6.0, disturbance=paper_disturbance())
    assert default.kicks[kicked[0], 0] == 2.0  # e_0 by default

    calls = []

    def kick(t, x):
        calls.append(t)
        return np.array([0.5, 0.0]) if abs(t - 0.5) < 1e-9 else None

    run = simulate(problem, controller, [0.0, 0.0], T=1.0, disturbance=kick)
    assert len(calls) == 20 and np.flatnonzero(run.kicks[:, 0]).tolist() == [10]
    listed = simulate(problem, controller, [0.0, 0.0], T=1.0, disturbance=[(0.5, [0.5, 0.0])])
    np.testing.assert_allclose(listed.x, run.x, rtol=0, atol=1e-15)


def test_bad_disturbances_and_grids_raise():
    problem = load_problem("paper_1d")
    controller = CoNNController(paper_lam0, problem, qp="clip")
    with pytest.raises(ValueError, match="outside the simulated steps"):
        simulate(problem, controller, [1.0], T=2.0, disturbance=paper_disturbance())
    with pytest.raises(ValueError, match="must be 1 finite numbers"):
        simulate(problem, controller, [1.0], disturbance=[(1.0, [1.0, 2.0])])
    with pytest.raises(ValueError, match="direction: expected shape"):
        simulate(problem, controller, [1.0], disturbance=KickSchedule((1.0,), (1.0,), (1.0, 0.0)))
    with pytest.raises(ValueError, match="T / dt must be a positive integer"):
        simulate(problem, controller, [1.0], T=1.0, dt=0.3)
    with pytest.raises(ValueError, match="substeps"):
        simulate(problem, controller, [1.0], substeps=0)
    with pytest.raises(ValueError, match="x0"):
        simulate(problem, controller, [np.nan])
    with pytest.raises(ValueError, match=r"controller: expected an input of shape \(1,\)"):
        simulate(problem, lambda x: np.zeros(2), [1.0], T=0.1)


# ---------------------------------------------------------------------- flags of the result
def test_bounds_held_flag():
    problem = load_problem("double_integrator", constrained=True)
    run = simulate(problem, LQRController(problem), [5.0, 0.0], T=2.0)
    assert run.bounds_held and np.abs(run.u).max() == 1.0  # saturated, inside
    outside = simulate(problem, lambda x: np.array([1.0 + 1e-12]), [5.0, 0.0], T=0.5)
    assert not outside.bounds_held


def test_divergence_is_a_failed_run_not_an_exception():
    problem = load_problem("paper_1d")  # xdot = -x^2 + x + u escapes to -inf in finite time from x0 < 0
    run = simulate(problem, lambda x: np.zeros(1), [-2.0], T=2.0)
    assert not run.success and run.status == 1 and "non-finite" in run.message
    assert np.isnan(run.cost) and np.isnan(run.final_distance)


def test_reset_is_called_before_the_run():
    problem = load_problem("paper_1d")

    class Counting:
        resets = 0

        def reset(self):
            self.resets += 1

        def __call__(self, x):
            return -paper_lam0(x)

    controller = Counting()
    simulate(problem, controller, [1.0], T=0.1)
    simulate(problem, controller, [1.0], T=0.1)
    assert controller.resets == 2


def test_plot_returns_a_figure_and_overlays():
    problem = load_problem("paper_1d", constrained=True)
    controller = CoNNController(paper_lam0, problem, qp="clip")
    run = simulate(problem, controller, [-4.0], disturbance=paper_disturbance())
    fig = run.plot(label="exact law")
    assert len(fig.axes) == 2
    run.plot(axes=fig.axes, label="again")
    assert len(fig.axes[0].lines) == 2 and len(fig.axes[1].lines) == 2
    import matplotlib.pyplot as plt

    plt.close(fig)


# ------------------------------------------------------------------------ sampled-data limit
def test_sampled_data_optimum_bounds_the_lqr_closed_loop_on_a_linear_problem():
    problem = load_problem("oscillator_2u")
    x0 = np.array([1.5, -0.5])
    run = simulate(problem, LQRController(problem), x0, T=8.0)
    best = sampled_data_optimum(problem, x0, T=8.0)
    assert best.success and best.u.shape == (161, 2) and best.x.shape == (161, 2)
    np.testing.assert_array_equal(best.u[-1], best.u[-2])  # the last held input, repeated on the grid
    assert best.cost <= run.cost
    assert run.cost <= best.cost * (1 + 1e-3)  # continuous LQR held at dt = 0.05 is near the limit
    # The optimum's states are reproduced by the same integration step.
    again = simulate(problem, lambda x, it=iter(best.u[:-1]): next(it), x0, T=8.0)
    assert again.cost == pytest.approx(best.cost, rel=1e-9)


def test_sampled_data_costates_are_the_cost_gradient():
    """p_0 = dJ*/dx0 (central differences of the optimal cost) and p_K = 0 (free end)."""
    problem = load_problem("vanderpol")
    x0, h = np.array([1.0, -0.5]), 1e-5
    best = sampled_data_optimum(problem, x0, T=5.0)
    assert best.success and best.method == "sampled" and best.lam.shape == (101, 2)
    fd = [(sampled_data_optimum(problem, x0 + h * e, T=5.0).cost - sampled_data_optimum(problem, x0 - h * e, T=5.0).cost) / (2 * h)
          for e in np.eye(2)]
    np.testing.assert_allclose(best.lam[0], fd, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(best.lam[-1], 0.0, atol=1e-8)
    # Each p_k is the cost-to-go gradient at x_k: the sampled problem from x_k over the rest.
    k = 40
    tail = sampled_data_optimum(problem, best.x[k], T=5.0 - k * problem.dt)
    np.testing.assert_allclose(tail.lam[0], best.lam[k], rtol=1e-5, atol=1e-7)
    x, u, lam = best(np.array([best.t[3] + 0.01]))
    np.testing.assert_array_equal(u[0], best.u[3])  # evaluation holds u


def test_sampled_data_optimum_honours_bounds():
    problem = load_problem("double_integrator", constrained=True)
    x0 = np.array([5.0, 0.0])
    best = sampled_data_optimum(problem, x0, T=10.0)
    run = simulate(problem, LQRController(problem), x0, T=10.0)
    assert best.success and np.all(np.abs(best.u) <= 1.0)
    assert best.cost <= run.cost


def test_exact_law_closed_loop_is_within_one_percent_of_the_sampled_data_limit():
    problem = load_problem("paper_1d")
    run = simulate(problem, CoNNController(paper_lam0, problem, qp="clip"), [1.0])
    best = sampled_data_optimum(problem, [1.0])
    assert best.success
    assert best.cost <= run.cost <= 1.01 * best.cost
    fig = best.plot()
    run.plot(axes=fig.axes)
    import matplotlib.pyplot as plt

    plt.close(fig)
