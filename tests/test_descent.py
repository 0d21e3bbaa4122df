"""The descent condition (octoolbox.network.descent): zero for the exact LQR co-state of a linear
problem (the Riccati equation), kappa L / (L + f) at a false equilibrium, the right value for a
scaled co-state, added to the window loss as its weight says, and train_conn's errors."""

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
import torch

import octoolbox as ot
from octoolbox.network.descent import DescentTerm
from octoolbox.network.loss import WindowLoss

from test_training_speed_paths import random_model, random_windows


def _linear():
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    A, B = np.array([[0.0, 1.0], [-2.0, -0.3]]), np.array([[0.0], [1.5]])
    Q, R = np.diag([2.0, 0.5]), np.array([[0.7]])
    return ot.ControlAffineProblem(x, u, ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), u), Q=Q, R=R, T=5.0, dt=0.05), A, B, Q, R


class _Costate:
    """A stand-in model: x (B, nx) -> lam(x) (B, 1, nx)."""

    def __init__(self, lam):
        self.lam = lam

    def __call__(self, x):
        return self.lam(x)[:, None, :]


def test_the_lqr_costate_descends_at_the_rate_of_the_running_cost():
    problem, A, B, Q, R = _linear()
    P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    X = torch.tensor(np.random.default_rng(0).normal(size=(64, 2)))
    for scale, margin in ((1.0, 0.999), (0.5, 0.5), (0.2, 0.9)):
        term = DescentTerm(problem, np.zeros((0, 2)), weight=1.0, margin=margin, floor=1e-3, constrained=False)
        got = term.violations(_Costate(lambda x: scale * x @ torch.tensor(P)), X).numpy()
        x = X.numpy()
        lam = scale * x @ P
        u = -lam @ B @ np.linalg.inv(R)  # u* = -R^-1 B' lam
        L = 0.5 * np.einsum("bi,ij,bj->b", x, Q, x) + 0.5 * np.einsum("bi,ij,bj->b", u, R, u)
        descent = np.einsum("bi,bi->b", lam, x @ A.T + u @ B.T)
        ref = np.maximum(0.0, descent + margin * L) / (L + 1e-3)
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-14)
        if scale == 1.0:  # the Riccati equation: lam . xdot = -L exactly, no violation below margin 1
            np.testing.assert_allclose(descent, -L, rtol=1e-9)
            assert np.all(got == 0.0)
    assert np.any(ref > 0)  # 0.2 P descends too slowly at some states: the check can fail


def test_a_false_equilibrium_violates_by_kappa_l():
    problem = ot.load_problem("paper_1d")  # xdot = -x^2 + x + u, L = (x^2 + u^2) / 2
    X = torch.linspace(-3.0, 3.0, 13, dtype=torch.float64)[:, None]
    stall = _Costate(lambda x: x - x * x)  # u* = -lam = x^2 - x: xdot = 0 everywhere
    term = DescentTerm(problem, np.zeros((0, 1)), weight=1.0, margin=0.4, floor=0.01, constrained=False)
    got = term.violations(stall, X).numpy()
    x = X.numpy()[:, 0]
    L = 0.5 * (x**2 + (x**2 - x) ** 2)
    np.testing.assert_allclose(got, 0.4 * L / (L + 0.01), rtol=1e-12)
    assert got[6] == 0.0 and got.min() == 0.0 and got.max() > 0.39  # zero only at the target


def test_the_bounded_law_is_the_clip():
    problem = ot.load_problem("paper_1d", constrained=True)  # |u| <= 20.1
    X = torch.tensor([[-4.0], [2.0]], dtype=torch.float64)
    model = _Costate(lambda x: torch.full_like(x, -100.0))  # u* = 100: clipped to 20.1
    term = DescentTerm(problem, np.zeros((0, 1)), weight=1.0, margin=0.5, floor=0.0, constrained=True)
    got = term.violations(model, X).numpy()
    x = X.numpy()[:, 0]
    u = 20.1
    L = 0.5 * (x**2 + u**2)
    np.testing.assert_allclose(got, np.maximum(0.0, -100.0 * (-x**2 + x + u) + 0.5 * L) / L, rtol=1e-12)


class _Uphill(torch.nn.Module):
    def __init__(self, conn):
        super().__init__()
        self.conn = conn

    def forward(self, x):
        return -self.conn(x)


def test_the_window_loss_adds_the_weighted_term():
    problem = ot.load_problem("vanderpol")
    n = 5
    conn = random_model(problem, n)
    model = _Uphill(conn)  # minus the co-state: its loop ascends, so the term is far from zero
    x, lam = random_windows(problem.nx, n, 7)
    extra = np.random.default_rng(1).uniform(-3, 3, (41, 2))
    term = DescentTerm(problem, extra, weight=0.3, margin=0.99, floor=1e-3, constrained=False)
    plain = WindowLoss(problem.pmp.ode, conn, n, problem.dt, 1.0, 0.1, 0.1)
    with_term = WindowLoss(problem.pmp.ode, conn, n, problem.dt, 1.0, 0.1, 0.1, descent=term)
    a, b = plain(model, x[:, 0], lam, x), with_term(model, x[:, 0], lam, x)
    states = torch.cat([x[:, 0], torch.tensor(extra)])
    D = term.violations(model, states).square().mean()
    assert float(D.detach()) > 0  # some states violate it: the term is not trivially zero
    torch.testing.assert_close(b[0], a[0] + 0.3 * D, rtol=1e-13, atol=0)
    torch.testing.assert_close(b[1], a[1], rtol=0, atol=0)
    params = list(conn.parameters())
    g_b = torch.autograd.grad(b[0], params)
    g_ref = torch.autograd.grad(a[0] + 0.3 * D, params)
    for p, q in zip(g_b, g_ref):
        torch.testing.assert_close(p, q, rtol=1e-10, atol=1e-14)


def test_the_term_made_first_in_inference_mode_still_trains():
    """Validation (inference mode) may be the first to use a dtype: its states must still serve a gradient."""
    problem = ot.load_problem("vanderpol")
    conn = random_model(problem, 3)
    term = DescentTerm(problem, np.ones((4, 2)), weight=1.0, margin=0.9, floor=1e-3, constrained=False)
    x = torch.tensor([[1.0, -2.0]], dtype=torch.float64)
    with torch.inference_mode():
        first = term(_Uphill(conn), x)
    again = term(_Uphill(conn), x)
    torch.testing.assert_close(again.detach(), first, rtol=0, atol=0)
    assert all(g is not None for g in torch.autograd.grad(again, list(conn.parameters())))


@pytest.fixture(scope="module")
def small_data():
    problem = ot.load_problem("paper_1d", constrained=True)
    return ot.generate_dataset(problem, [-3.0, -1.0, 0.5, 2.0, 4.0], constrained=True, workers=1, progress=False)


def test_train_conn_with_the_descent_term(small_data):
    model = ot.train_conn(small_data, horizon=5, hidden=(8,), epochs=3, lbfgs_steps=5, descent_weight=0.1,
                          descent_states=32, progress=False)
    assert model.meta["training"]["descent_weight"] == 0.1 and model.meta["training"]["descent_states"] == 32
    assert np.isfinite(model.meta["training"]["best_val_loss"])


@pytest.mark.parametrize("kwargs, match", [
    ({"descent_weight": -1.0}, "descent_weight: expected a finite number >= 0, got -1.0"),
    ({"descent_weight": float("nan")}, "descent_weight: expected a finite number >= 0"),
    ({"descent_weight": "0.1"}, "descent_weight: expected a finite number >= 0, got '0.1'"),
    ({"descent_margin": 1.0}, r"descent_margin: expected a number in \(0, 1\), got 1.0"),
    ({"descent_states": -2}, "descent_states: expected an integer >= 0, got -2"),
])
def test_train_conn_refuses_bad_descent_settings(small_data, kwargs, match):
    with pytest.raises(ValueError, match=match):
        ot.train_conn(small_data, horizon=5, progress=False, **kwargs)


def test_sampled_data_have_no_descent_term():
    problem = ot.load_problem("paper_1d")
    data = ot.generate_dataset(problem, [[-2.0], [1.0], [3.0]], sampled=True, workers=1, progress=False)
    with pytest.raises(ot.UnsupportedProblemError, match="descent_weight: the descent condition is the continuous"):
        ot.train_conn(data, horizon=5, hidden=(8,), epochs=1, lbfgs_steps=0, descent_weight=0.1, progress=False)
