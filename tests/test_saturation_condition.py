"""The saturation condition (octoolbox.network.saturation): zero exactly where a co-state keeps the
data's saturated inputs saturated (the sign conditions of the box QP's KKT conditions, checked
against the exactly enumerated QP for a non-diagonal R), indifferent to a co-state pushed further
beyond the saturation edge and to the inputs inside the bounds, the shortfall in input units, the
sampled QP's sign conditions at sampled data, and train_conn's use and errors."""

import numpy as np
import pytest
import torch

import octoolbox as ot
from octoolbox.control.exact_qp import ExactQP
from octoolbox.network.loss import WindowLoss
from octoolbox.network.saturation import saturation_conditions, saturation_penalty, saturation_violations

from test_training_speed_paths import random_model, random_windows


def _component_major(conditions):
    c, G, scale, side = (torch.as_tensor(np.array(a)) for a in conditions)
    return c.T, G.permute(1, 2, 0), scale.T, side.T


def _violations(conditions, lam):
    return saturation_violations(torch.as_tensor(np.array(lam)).T, *_component_major(conditions)).numpy().T


def test_inside_the_bounds_it_is_zero():
    problem = ot.load_problem("paper_1d", constrained=True)  # xdot = -x^2 + x + u, R = 1, |u| <= 20.1
    x = np.array([[-1.0], [0.3], [2.0]])
    lam = np.array([[-3.0], [0.5], [4.0]])  # u* = -lam, inside the bounds
    conditions = saturation_conditions(problem, x, lam)
    assert np.all(conditions[3] == 0)
    assert np.all(_violations(conditions, lam + np.array([[0.2], [-0.1], [30.0]])) == 0)


def test_a_saturated_input_is_one_sided():
    problem = ot.load_problem("paper_1d", constrained=True)
    x, lam = np.array([[-3.5], [1.0]]), np.array([[-40.0], [30.0]])  # u* = 40 and -30: at +20.1 and -20.1
    conditions = saturation_conditions(problem, x, lam)
    np.testing.assert_array_equal(conditions[3], [[1.0], [-1.0]])
    assert np.all(_violations(conditions, lam) == 0)
    assert np.all(_violations(conditions, 5 * lam) == 0)  # further beyond the edge: the same input
    # short of the edge: the input the QP gives falls short of the data's, by (edge - lam_hat) / 20.1
    v = _violations(conditions, np.array([[-10.0], [15.0]]))
    np.testing.assert_allclose(v, [[10.1 / 20.1], [5.1 / 20.1]], rtol=1e-12)
    got = float(saturation_penalty(torch.tensor([[-10.0, 15.0]]), *_component_major(conditions)))
    assert got == pytest.approx(((10.1 / 20.1) ** 2 + (5.1 / 20.1) ** 2) / 2, rel=1e-12)


def test_zero_exactly_where_the_exact_box_qp_keeps_the_saturated_inputs():
    """attitude with |tau_i| <= 0.5 and a non-diagonal R: the sign conditions at the data's input
    against the active-set enumeration of the QP at the perturbed co-state, on the samples whose
    inputs are all saturated (there the sign conditions are the whole of the KKT conditions)."""
    problem = ot.load_problem("attitude", constrained=True)
    assert not problem.R_is_diagonal
    rng = np.random.default_rng(3)
    S = 400
    x = rng.uniform(-0.3, 0.3, (S, problem.nx))
    lam = rng.normal(size=(S, problem.nx)) * rng.choice([2.0, 50.0], size=(S, 1))  # some rows far beyond the edge
    conditions = saturation_conditions(problem, x, lam)
    assert np.any(conditions[3] != 0) and np.any(conditions[3] == 0)
    np.testing.assert_allclose(_violations(conditions, lam), 0.0, atol=1e-12)
    qp, pmp = ExactQP(problem.R, problem.u_min, problem.u_max), problem.pmp
    argmin = lambda lam_: qp.solve_batch(np.array(pmp.qp_q.map(S)(x.T, lam_.T)).T)  # noqa: E731
    u = argmin(lam)
    corner = np.all(conditions[3] != 0, axis=1)
    assert 20 < corner.sum() < S
    moves = []
    for size in (1e-3, 3.0, 30.0):
        lam_hat = lam + rng.normal(scale=size, size=lam.shape)
        moved = np.abs(argmin(lam_hat) - u).max(axis=1) > 1e-9
        violated = np.abs(_violations(conditions, lam_hat)).max(axis=1) > 1e-12
        np.testing.assert_array_equal(violated[corner], moved[corner])
        assert not violated[~np.any(conditions[3] != 0, axis=1)].any()  # nothing saturated: nothing to violate
        moves.append(int(moved[corner].sum()))
    assert moves[0] < moves[-1] and moves[-1] > 0  # both outcomes occur


def test_sampled_data_satisfy_the_sampled_qp_stationarity():
    problem = ot.load_problem("paper_1d", constrained=True)
    data = ot.generate_dataset(problem, [-4.0, -2.0, 1.5], constrained=True, sampled=True, workers=1, progress=False)
    nx = problem.nx
    x, p = data.x[:, :-1].reshape(-1, nx), data.lam[:, 1:].reshape(-1, nx)
    conditions = saturation_conditions(problem, x, p, (data.dt, data.substeps))
    assert np.any(conditions[3] == 1) and np.any(conditions[3] == 0)
    np.testing.assert_allclose(_violations(conditions, p), 0.0, atol=1e-7)
    assert np.abs(_violations(conditions, 0.5 * p)).max() > 1e-3  # short of the edge where the input saturates


def test_the_window_loss_adds_the_weighted_term():
    """vanderpol with |u| <= 1 (R = 4, u = -lam_2 / 4): windows whose first co-states saturate the input, a
    random network short of the edge; the term and its gradient as the weight says."""
    problem = ot.load_problem("vanderpol", constrained=True)
    n = 5
    conn = random_model(problem, n)
    x, lam = random_windows(problem.nx, n, 9)
    lam = lam * 20.0  # lam_2 up to about 50: u* = -lam_2 / 4 beyond the bound at most windows
    conditions = saturation_conditions(problem, x[:, 0].numpy(), lam[:, 0].numpy())
    assert np.any(conditions[3] != 0)
    args = _component_major(conditions)
    plain = WindowLoss(None, conn, n, problem.dt, 0.0, 0.1, 0.1)
    with_term = WindowLoss(None, conn, n, problem.dt, 0.0, 0.1, 0.1, saturation_weight=0.7)
    a = plain(conn, x[:, 0], lam, x)
    b = with_term(conn, x[:, 0], lam, x, saturation=args)
    S = saturation_penalty(conn(x[:, 0])[:, 0, :].T, *args)
    assert float(S.detach()) > 0  # the random network falls short of the edge somewhere
    torch.testing.assert_close(b[0], a[0] + 0.7 * S, rtol=1e-13, atol=0)
    params = list(conn.parameters())
    for p, q in zip(torch.autograd.grad(b[0], params), torch.autograd.grad(a[0] + 0.7 * S, params)):
        torch.testing.assert_close(p, q, rtol=1e-10, atol=1e-14)


@pytest.fixture(scope="module")
def constrained_data():
    problem = ot.load_problem("paper_1d", constrained=True)
    return ot.generate_dataset(problem, [-4.0, -3.0, -1.0, 0.5, 2.0], constrained=True, workers=1, progress=False)


def test_train_conn_records_the_condition(constrained_data):
    model = ot.train_conn(constrained_data, epochs=3, lbfgs_steps=5, saturation_weight=2.0, progress=False)
    assert model.meta["training"]["saturation_weight"] == 2.0
    assert np.isfinite(model.meta["training"]["best_val_loss"])


def test_errors(constrained_data):
    free = ot.generate_dataset(ot.load_problem("paper_1d"), [-1.0, 1.0], workers=1, progress=False)
    with pytest.raises(ValueError, match="saturation_weight: .*unconstrained data.*constrained=True"):
        ot.train_conn(free, saturation_weight=1.0, epochs=1, progress=False)
    for bad in (-1.0, float("nan"), "1"):
        with pytest.raises(ValueError, match="saturation_weight: expected a finite number >= 0"):
            ot.train_conn(constrained_data, saturation_weight=bad, epochs=1, progress=False)
