"""The input condition (octoolbox.network.inputs): zero exactly where a co-state gives the data's
input (the box QP's KKT conditions, checked against the exactly enumerated QP for a non-diagonal R),
indifferent to a co-state pushed further beyond the saturation edge, the hand formula inside the
bounds, the sampled QP's stationarity at sampled data, and train_conn's use and errors."""

import numpy as np
import pytest
import torch

import octoolbox as ot
from octoolbox.control.exact_qp import ExactQP
from octoolbox.network.inputs import input_conditions, input_penalty, input_violations


def _component_major(conditions):
    c, G, scale, side = (torch.as_tensor(np.array(a)) for a in conditions)
    return c.T, G.permute(1, 2, 0), scale.T, side.T


def _violations(conditions, lam):
    return input_violations(torch.as_tensor(np.array(lam)).T, *_component_major(conditions)).numpy().T


def test_inside_the_bounds_it_is_the_costate_error_through_the_input_map():
    problem = ot.load_problem("paper_1d", constrained=True)  # xdot = -x^2 + x + u, R = 1, |u| <= 20.1
    x = np.array([[-1.0], [0.3], [2.0]])
    lam = np.array([[-3.0], [0.5], [4.0]])  # u* = -lam, inside the bounds
    conditions = input_conditions(problem, x, lam)
    assert np.all(conditions[3] == 0)
    lam_hat = lam + np.array([[0.2], [-0.1], [0.05]])
    np.testing.assert_allclose(_violations(conditions, lam_hat), (lam_hat - lam) / 20.1, rtol=1e-12)
    got = float(input_penalty(torch.as_tensor(lam_hat).T, *_component_major(conditions)))
    assert got == pytest.approx(np.mean(((lam_hat - lam) / 20.1) ** 2), rel=1e-12)


def test_a_saturated_input_is_one_sided():
    problem = ot.load_problem("paper_1d", constrained=True)
    x, lam = np.array([[-3.5], [1.0]]), np.array([[-40.0], [30.0]])  # u* = 40 and -30: at +20.1 and -20.1
    conditions = input_conditions(problem, x, lam)
    np.testing.assert_array_equal(conditions[3], [[1.0], [-1.0]])
    assert np.all(_violations(conditions, lam) == 0)
    assert np.all(_violations(conditions, 5 * lam) == 0)  # further beyond the edge: the same input
    # short of the edge: the input the QP gives falls short of the data's, by (edge - lam_hat) / 20.1
    v = _violations(conditions, np.array([[-10.0], [15.0]]))
    np.testing.assert_allclose(v, [[10.1 / 20.1], [5.1 / 20.1]], rtol=1e-12)


def test_zero_exactly_where_the_exact_box_qp_returns_the_data_input():
    """attitude with |tau_i| <= 0.5 and a non-diagonal R: the KKT conditions at the data's input
    against the active-set enumeration of the QP at the perturbed co-state."""
    problem = ot.load_problem("attitude", constrained=True)
    assert not problem.R_is_diagonal
    rng = np.random.default_rng(3)
    S = 400
    x = rng.uniform(-0.3, 0.3, (S, problem.nx))
    lam = rng.normal(scale=2.0, size=(S, problem.nx))
    conditions = input_conditions(problem, x, lam)
    assert np.any(conditions[3] != 0) and np.any(conditions[3] == 0)
    np.testing.assert_allclose(_violations(conditions, lam), 0.0, atol=1e-12)
    qp, pmp = ExactQP(problem.R, problem.u_min, problem.u_max), problem.pmp
    argmin = lambda lam_: qp.solve_batch(np.array(pmp.qp_q.map(S)(x.T, lam_.T)).T)  # noqa: E731
    u = argmin(lam)
    for size in (1e-3, 0.3, 3.0):
        lam_hat = lam + rng.normal(scale=size, size=lam.shape)
        moved = np.abs(argmin(lam_hat) - u).max(axis=1) > 1e-9
        violated = np.abs(_violations(conditions, lam_hat)).max(axis=1) > 1e-12
        np.testing.assert_array_equal(violated, moved)
        assert moved.any()


def test_sampled_data_satisfy_the_sampled_qp_stationarity():
    problem = ot.load_problem("paper_1d", constrained=True)
    data = ot.generate_dataset(problem, [-4.0, -2.0, 1.5], constrained=True, sampled=True, workers=1, progress=False)
    nx = problem.nx
    x, p = data.x[:, :-1].reshape(-1, nx), data.lam[:, 1:].reshape(-1, nx)
    conditions = input_conditions(problem, x, p, (data.dt, data.substeps))
    assert np.any(conditions[3] == 1) and np.any(conditions[3] == 0)
    np.testing.assert_allclose(_violations(conditions, p), 0.0, atol=1e-7)
    assert np.abs(_violations(conditions, 0.5 * p)).max() > 1e-3


@pytest.fixture(scope="module")
def constrained_data():
    problem = ot.load_problem("paper_1d", constrained=True)
    return ot.generate_dataset(problem, [-4.0, -3.6, -3.0, -2.0, -1.0, 0.5, 2.0, 4.0], constrained=True, workers=1,
                               progress=False)


def test_training_with_the_condition_lowers_it(constrained_data):
    problem = constrained_data.problem
    x, lam = constrained_data.x.reshape(-1, 1), constrained_data.lam.reshape(-1, 1)
    conditions = _component_major(input_conditions(problem, x, lam))
    penalties = []
    for weight in (0.0, 10.0):
        model = ot.train_conn(constrained_data, epochs=40, lbfgs_steps=0, input_weight=weight, progress=False)
        assert model.meta["training"]["input_weight"] == weight
        with torch.no_grad():
            lam0 = model(torch.as_tensor(x))[:, 0, :].T
        penalties.append(float(input_penalty(lam0, *conditions)))
    assert penalties[1] < penalties[0]


def test_errors(constrained_data):
    free = ot.generate_dataset(ot.load_problem("paper_1d"), [-1.0, 1.0], workers=1, progress=False)
    with pytest.raises(ValueError, match="input_weight: .*unconstrained data.*constrained=True"):
        ot.train_conn(free, input_weight=1.0, epochs=1, progress=False)
    for bad in (-1.0, float("nan"), "1"):
        with pytest.raises(ValueError, match="input_weight: expected a finite number >= 0"):
            ot.train_conn(constrained_data, input_weight=bad, epochs=1, progress=False)
