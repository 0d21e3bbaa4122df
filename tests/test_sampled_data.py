"""Sampled training data: ``generate_dataset(..., sampled=True)`` against the sampled-data
optimum itself.

References: the stored discrete co-state is the gradient of the optimal sampled cost,
``p_0 = dJ/dx0`` (central differences of ``sampled_data_optimum``'s cost); along a stored
trajectory the sampled box QP at ``(x_k, p_{k+1})`` gives the input that maps ``x_k`` to the
stored ``x_{k+1}`` and, through the co-state recursion, ``p_{k+1}`` to the stored ``p_k``.
"""

from __future__ import annotations

import numpy as np
import pytest

from octoolbox import CostateDataset, DatasetError, generate_dataset, load_problem, sampled_data_optimum
from octoolbox.control import ClipQP
from octoolbox.sampled_pmp import discrete_lqr, sampled_conditions


@pytest.fixture(scope="module")
def paper():
    problem = load_problem("paper_1d")
    return problem, generate_dataset(problem, [-3.0, 2.0], sampled=True, workers=1, progress=False)


@pytest.fixture(scope="module")
def vdp():
    problem = load_problem("vanderpol")
    return problem, generate_dataset(problem, [[1.0, -0.5]], sampled=True, workers=1, progress=False)


def _fd_gradient(problem, x0, e=1e-4):
    J = lambda x: sampled_data_optimum(problem, x, terminal_cost="lqr").cost  # noqa: E731
    return np.array([(J(x0 + e * d) - J(x0 - e * d)) / (2 * e) for d in np.eye(problem.nx)])


@pytest.mark.parametrize("which", ["paper", "vdp"])
def test_stored_costate_is_the_gradient_of_the_optimal_sampled_cost(which, request):
    problem, data = request.getfixturevalue(which)
    assert data.sampled and len(data) == data.x0.shape[0] and not data.failures
    for i in range(len(data)):
        fd = _fd_gradient(problem, data.x0[i])
        assert np.allclose(data.lam[i, 0], fd, rtol=1e-6, atol=1e-7), (data.lam[i, 0], fd)
        assert np.isclose(data.cost[i], sampled_data_optimum(problem, data.x0[i], terminal_cost="lqr").cost, rtol=1e-9)
    # free final state with the discrete LQR's value as the terminal cost: p_K = P (x_K - x_t)
    P = discrete_lqr(problem)[0]
    assert np.allclose(data.lam[:, -1], (data.x[:, -1] - problem.x_target) @ P, atol=1e-9)
    assert data.metadata["solver_options"]["terminal_cost"] == "lqr"


def test_the_terminal_cost_is_the_discrete_lqr_value_and_bad_weights_are_refused():
    problem = load_problem("paper_1d")
    P, K = discrete_lqr(problem)
    # the scalar discrete Riccati equation of the linearisation, solved independently
    A, B, Q, R, S = sampled_conditions(problem).linearisation()
    a, b, q, r, s = (float(np.ravel(v)[0]) for v in (A, B, Q, R, S))
    riccati = lambda p: a * p * a + q - (a * p * b + s) ** 2 / (r + b * p * b) - p  # noqa: E731
    assert abs(riccati(float(P[0, 0]))) < 1e-9 * float(P[0, 0]) and P[0, 0] > 0
    assert abs(a - b * float(K[0, 0])) < 1.0  # the closed loop of the gain is stable
    free = sampled_data_optimum(problem, [2.0])
    lqr = sampled_data_optimum(problem, [2.0], terminal_cost="lqr")
    assert lqr.cost >= free.cost and np.isclose(lqr.lam[-1, 0], P[0, 0] * lqr.x[-1, 0], atol=1e-10)
    for bad, match in (("riccati", "expected None, 'lqr'"), (np.ones((2, 2)), r"\(1, 1\) weight"),
                       (-np.eye(1), "positive semi-definite")):
        with pytest.raises(ValueError, match=match):
            sampled_data_optimum(problem, [2.0], terminal_cost=bad)


def _replay(problem, data, i, qp_backend=None):
    """(max state defect, max co-state defect) of trajectory ``i`` under the exact sampled QP
    (the data's RK4 steps as its model)."""
    cond = sampled_conditions(problem, model_substeps=10, newton=3)
    x, p = data.x[i], data.lam[i]
    dx, dp = 0.0, 0.0
    for k in range(x.shape[0] - 1):
        P, q, _ = (np.asarray(v, dtype=float) for v in cond.qp(x[k], p[k + 1]))
        u = ClipQP(P, problem.u_min, problem.u_max).solve(q.ravel()) if problem.is_bounded else np.linalg.solve(P, -q).ravel()
        dx = max(dx, np.abs(np.asarray(cond.Phi(x[k], u)).ravel() - x[k + 1]).max())
        dp = max(dp, np.abs(np.asarray(cond.costate(x[k], u, p[k + 1])).ravel() - p[k]).max())
    return dx, dp


@pytest.mark.parametrize("which", ["paper", "vdp"])
def test_stored_trajectories_satisfy_the_discrete_optimality_conditions(which, request):
    problem, data = request.getfixturevalue(which)
    for i in range(len(data)):
        dx, dp = _replay(problem, data, i)
        scale = np.abs(data.lam[i]).max()
        assert dx <= 1e-7 and dp <= 1e-6 * scale, (dx, dp)


def test_constrained_sampled_data_hold_the_bounded_optimum():
    problem = load_problem("paper_1d", constrained=True)
    data = generate_dataset(problem, [-4.0, 3.0], sampled=True, constrained=True, workers=1, progress=False)
    assert data.sampled and data.constrained and len(data) == 2
    data.check_problem(problem)  # the bounded problem's data
    ref = sampled_data_optimum(problem, [-4.0], terminal_cost="lqr")
    assert np.isclose(data.cost[0], ref.cost, rtol=1e-9)
    assert np.allclose(data.lam[0], ref.lam, rtol=1e-6, atol=1e-8)
    dx, dp = _replay(problem, data, 0)
    assert dx <= 1e-7 and dp <= 1e-6 * np.abs(data.lam[0]).max()
    # the unbounded sampled problem from the same state costs less: the bound was active
    free = generate_dataset(problem, [-4.0], sampled=True, workers=1, progress=False)
    assert free.cost[0] < data.cost[0] * (1 - 1e-4)


def test_sampled_flag_is_saved_and_checked(paper, tmp_path):
    problem, data = paper
    path = data.save(tmp_path / "sampled.npz")
    back = CostateDataset.load(path, problem=problem)
    assert back.sampled and back.substeps == 10 and np.array_equal(back.lam, data.lam)
    assert "sampled_data_optimum" in back.metadata["solver"]
    continuous = generate_dataset(problem, [2.0], workers=1, progress=False)
    assert not continuous.sampled and continuous.substeps is None


def test_bad_sampled_arguments_raise(tmp_path):
    problem = load_problem("paper_1d")
    with pytest.raises(TypeError, match="sampled: expected True or False"):
        generate_dataset(problem, [1.0], sampled="yes", progress=False)
    with pytest.raises(TypeError, match="sampled_data_optimum has no option 'max_nodes'"):
        generate_dataset(problem, [1.0], sampled=True, solver_options={"max_nodes": 10}, progress=False)
    with pytest.raises(TypeError, match="'dt' is not allowed here"):
        generate_dataset(problem, [1.0], sampled=True, solver_options={"dt": 0.1}, progress=False)
    folder = tmp_path / "ck"
    generate_dataset(problem, [1.0], workers=1, progress=False, checkpoint=folder)
    with pytest.raises(DatasetError, match="made for other arguments.*sampled"):
        generate_dataset(problem, [1.0], sampled=True, workers=1, progress=False, checkpoint=folder)
