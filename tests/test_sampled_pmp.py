"""The sampled problem's discrete optimality conditions (octoolbox.sampled_pmp) against the
sampled-data optimum that IPOPT finds by multiple shooting, and against finite differences.

The references: the discrete co-states ``p_k = -multiplier`` of the shooting constraints
satisfy the recursion ``p_k = d/dx [l + p_{k+1}' Phi]`` and the stationarity
``d/du [l + p_{k+1}' Phi] = 0`` at unconstrained optimal inputs; the box QP at the optimal
state and the stored ``p_{k+1}`` must return the optimal input.
"""

from __future__ import annotations

import numpy as np
import pytest

from octoolbox import load_problem, sampled_data_optimum
from octoolbox.sampled_pmp import sampled_conditions


@pytest.fixture(scope="module")
def paper():
    problem = load_problem("paper_1d")
    return problem, {x0: sampled_data_optimum(problem, [x0]) for x0 in (-5.0, -10.0)}


@pytest.fixture(scope="module")
def vdp():
    problem = load_problem("vanderpol")
    return problem, sampled_data_optimum(problem, [2.0, -1.5])


def _recursion(cond, r):
    K = r.x.shape[0] - 1
    return np.array([np.asarray(cond.costate(r.x[k], r.u[k], r.lam[k + 1])).ravel() for k in range(K)])


def test_costate_recursion_reproduces_the_shooting_multipliers(paper, vdp):
    problem, runs = paper
    cond = sampled_conditions(problem)
    for r in runs.values():
        assert r.success
        assert np.allclose(r.lam[-1], 0.0, atol=1e-9)  # free final state: p_K = 0
        assert np.allclose(_recursion(cond, r), r.lam[:-1], rtol=1e-8, atol=1e-8 * np.abs(r.lam).max())
    problem, r = vdp
    assert r.success
    assert np.allclose(_recursion(sampled_conditions(problem), r), r.lam[:-1], rtol=1e-7, atol=1e-9)


def test_optimal_inputs_are_stationary_points_of_the_discrete_hamiltonian(paper, vdp):
    problem, runs = paper
    cond = sampled_conditions(problem)
    r = runs[-5.0]
    g = np.array([float(cond.h_u(r.x[k], r.u[k], r.lam[k + 1])) for k in range(r.x.shape[0] - 1)])
    scale = np.abs(np.array([float(cond.l_u(r.x[k], r.u[k])) for k in range(r.x.shape[0] - 1)])).max()
    assert np.abs(g).max() <= 1e-8 * scale
    problem, r = vdp
    cond = sampled_conditions(problem)
    g = np.array([float(cond.h_u(r.x[k], r.u[k], r.lam[k + 1])) for k in range(r.x.shape[0] - 1)])
    assert np.abs(g).max() <= 1e-8


def test_derivatives_in_u_match_central_differences():
    problem = load_problem("vanderpol")
    cond = sampled_conditions(problem)
    x, u, p = np.array([1.2, -0.7]), np.array([0.8]), np.array([3.0, -2.0])
    e = 1e-5
    Phi = lambda v: np.asarray(cond.Phi(x, v)).ravel()  # noqa: E731
    l = lambda v: float(cond.l(x, v))  # noqa: E731
    h_u = lambda v: np.asarray(cond.h_u(x, v, p)).ravel()  # noqa: E731
    assert np.allclose(np.asarray(cond.Phi_u(x, u)).ravel(), (Phi(u + e) - Phi(u - e)) / (2 * e), rtol=1e-7, atol=1e-10)
    assert np.isclose(float(cond.l_u(x, u)), (l(u + e) - l(u - e)) / (2 * e), rtol=1e-7)
    assert np.isclose(float(cond.h_uu(x, u, p)), (h_u(u + e) - h_u(u - e))[0] / (2 * e), rtol=1e-6)
    # the co-state recursion is the gradient in x of l + p' Phi
    h = lambda y: float(cond.l(y, u)) + p @ np.asarray(cond.Phi(y, u)).ravel()  # noqa: E731
    fd = [(h(x + e * d) - h(x - e * d)) / (2 * e) for d in np.eye(2)]
    assert np.allclose(np.asarray(cond.costate(x, u, p)).ravel(), fd, rtol=1e-7)


@pytest.mark.parametrize("newton, tol", [(0, 2e-1), (1, 1e-6), (2, 1e-10)])
def test_box_qp_at_the_optimal_costate_returns_the_optimal_input(paper, newton, tol):
    # the QP is a Newton model: its error falls quadratically with the Newton steps taken
    problem, runs = paper
    cond = sampled_conditions(problem, newton=newton)
    r = runs[-5.0]
    for k in range(40):
        P, q, convex = (np.asarray(v, dtype=float) for v in cond.qp(r.x[k], r.lam[k + 1]))
        assert convex == 1
        u = -q.item() / P.item()
        assert abs(u - r.u[k, 0]) <= tol * max(1.0, abs(r.u[k, 0]))


def test_bounded_box_qp_returns_the_bounded_optimum():
    problem = load_problem("paper_1d", constrained=True)
    r = sampled_data_optimum(problem, [-4.0])
    assert r.success and np.isclose(r.u[0, 0], problem.u_max[0])  # the bound is active at first
    cond = sampled_conditions(problem)
    from octoolbox.control import ClipQP

    for k in range(r.x.shape[0] - 1):
        P, q, _ = (np.asarray(v, dtype=float) for v in cond.qp(r.x[k], r.lam[k + 1]))
        u = ClipQP(P, problem.u_min, problem.u_max).solve(q.reshape(1))
        assert abs(u[0] - r.u[k, 0]) <= 1e-6 * max(1.0, abs(r.u[k, 0]))
    assert cond.hessian_is_diagonal


def test_conditions_are_cached_and_checked():
    problem = load_problem("paper_1d")
    assert sampled_conditions(problem) is sampled_conditions(problem, problem.dt, 10)
    with pytest.raises(ValueError, match="newton: expected an integer >= 0"):
        sampled_conditions(problem, newton=-1)
    with pytest.raises(ValueError, match="dt: expected a finite positive number"):
        sampled_conditions(problem, dt=0.0)
