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


#: The exact sampled QP: the data's 10 RK4 steps as the QP's model.
EXACT = {"model_substeps": 10, "newton": 3}


@pytest.mark.parametrize("newton, tol", [(0, 1e-3), (1, 5e-6), (2, 2e-8), (3, 1e-10)])
def test_exact_box_qp_at_the_optimal_costate_returns_the_optimal_input(paper, newton, tol):
    # the QP is a chord-Newton model: its error falls geometrically with the steps taken
    problem, runs = paper
    cond = sampled_conditions(problem, model_substeps=10, newton=newton)
    r = runs[-5.0]
    for k in range(40):
        P, q, convex = (np.asarray(v, dtype=float) for v in cond.qp(r.x[k], r.lam[k + 1]))
        assert convex == 1
        u = -q.item() / P.item()
        assert abs(u - r.u[k, 0]) <= tol * max(1.0, abs(r.u[k, 0]))


def _model_error(problem, r, **options):
    cond = sampled_conditions(problem, **options)
    K = r.x.shape[0] - 1
    u = np.array([np.asarray(cond.qp_R(r.x[k], r.lam[k + 1])).ravel() for k in range(K)]) / -np.diag(problem.R)
    return np.abs(u - r.u[:K]).max() / np.abs(r.u[:K]).max()


def test_the_qp_model_converges_with_fourth_order_in_its_rk4_steps(paper):
    # RK4's sensitivities are fourth order: each doubling of the model's steps divides the
    # input error by about 16 (newton=3 leaves the model's own error)
    problem, runs = paper
    errors = [_model_error(problem, runs[-5.0], model_substeps=m, newton=3) for m in (1, 2, 4)]
    assert errors[0] <= 1e-3  # the default one-step model in the training box
    for coarse, fine in zip(errors, errors[1:]):
        assert 10.0 <= coarse / fine <= 20.0, errors


def test_leading_hessian_is_dt_R_and_qp_R_has_the_same_argmin(paper):
    problem, runs = paper
    r = runs[-5.0]
    for hessian in ("model", "leading"):
        cond = sampled_conditions(problem, hessian=hessian)
        assert cond.hessian_is_proportional
        for k in (0, 10, 30):
            P, q, _ = (np.asarray(v, dtype=float) for v in cond.qp(r.x[k], r.lam[k + 1]))
            q_R = np.asarray(cond.qp_R(r.x[k], r.lam[k + 1]), dtype=float)
            assert np.isclose(-q.item() / P.item(), -q_R.item() / problem.R.item(), rtol=1e-13)
            if hessian == "leading":
                assert P.item() == problem.dt * problem.R.item()
    # the chord steps with dt R converge more slowly where dt^2 |p| is large (x0 = -5)
    assert _model_error(problem, r, hessian="leading") <= 5e-3
    oscillator = load_problem("oscillator_2u")
    assert sampled_conditions(oscillator).hessian == "leading" and sampled_conditions(oscillator).hessian_is_proportional
    assert not sampled_conditions(oscillator, hessian="model").hessian_is_proportional
    assert sampled_conditions(oscillator, hessian="model").qp_R is None


def test_bounded_box_qp_returns_the_bounded_optimum():
    problem = load_problem("paper_1d", constrained=True)
    r = sampled_data_optimum(problem, [-4.0])
    assert r.success and np.isclose(r.u[0, 0], problem.u_max[0])  # the bound is active at first
    cond = sampled_conditions(problem, **EXACT)
    from octoolbox.control import ClipQP

    for k in range(r.x.shape[0] - 1):
        P, q, _ = (np.asarray(v, dtype=float) for v in cond.qp(r.x[k], r.lam[k + 1]))
        u = ClipQP(P, problem.u_min, problem.u_max).solve(q.reshape(1))
        assert abs(u[0] - r.u[k, 0]) <= 1e-6 * max(1.0, abs(r.u[k, 0]))
    assert cond.hessian_is_diagonal


def test_conditions_are_cached_and_checked():
    problem = load_problem("paper_1d")
    assert sampled_conditions(problem) is sampled_conditions(problem, problem.dt, 10)
    assert sampled_conditions(problem) is sampled_conditions(problem, model_substeps=1, hessian="model")
    with pytest.raises(ValueError, match="newton: expected an integer >= 0"):
        sampled_conditions(problem, newton=-1)
    with pytest.raises(ValueError, match="dt: expected a finite positive number"):
        sampled_conditions(problem, dt=0.0)
    with pytest.raises(ValueError, match="model_substeps: expected an integer >= 1.*pass 1 .fast. or 10"):
        sampled_conditions(problem, model_substeps=0)
    with pytest.raises(ValueError, match="hessian: expected 'model'.*or 'leading'.*got 'exact'"):
        sampled_conditions(problem, hessian="exact")
