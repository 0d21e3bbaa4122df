"""The discrete continuity loss of sampled data against a plain torch-autograd reference.

The reference is written here from the problems' equations: RK4 over the sample in torch,
the co-state recursion ``p_k = d/dx [l + p_{k+1}' Phi]`` by ``torch.autograd.grad``, the data's
input recovered from the stored *states* (Newton on ``Phi(x_k, u) = x_{k+1}``), not from the
co-states as the library does; the loss's value and its gradient in the predicted co-states
must agree to round-off.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from octoolbox import generate_dataset, load_problem, sliding_windows, train_conn
from octoolbox.network.loss import WindowLoss, recursion_coefficients
from octoolbox.sampled_pmp import sampled_conditions

DYNAMICS = {  # (f(x, u), L(x, u)) of the problems, written out in torch
    "paper_1d": (lambda x, u: -x**2 + x + u, lambda x, u: 0.5 * (x**2 + u**2).sum(-1, keepdim=True)),
    "vanderpol": (lambda x, u: torch.stack([x[..., 1], 2.0 * (1 - x[..., 0] ** 2) * x[..., 1] - x[..., 0] + u[..., 0]], -1),
                  lambda x, u: 0.5 * ((x**2).sum(-1, keepdim=True) + 4.0 * u**2)),
}


def _sample_map(name, dt=0.05, substeps=10):
    f, L = DYNAMICS[name]

    def step(x, u):  # RK4 of [x; c] over dt with u held
        h = dt / substeps
        c = torch.zeros(x.shape[:-1] + (1,), dtype=x.dtype)
        for _ in range(substeps):
            k1x, k1c = f(x, u), L(x, u)
            k2x, k2c = f(x + 0.5 * h * k1x, u), L(x + 0.5 * h * k1x, u)
            k3x, k3c = f(x + 0.5 * h * k2x, u), L(x + 0.5 * h * k2x, u)
            k4x, k4c = f(x + h * k3x, u), L(x + h * k3x, u)
            x = x + h / 6 * (k1x + 2 * k2x + 2 * k3x + k4x)
            c = c + h / 6 * (k1c + 2 * k2c + 2 * k3c + k4c)
        return x, c[..., 0]

    return step


def _inputs_from_states(step, x, x_next, nu=1):
    """u with Phi(x, u) = x_next (least squares, Gauss-Newton in torch)."""
    u = torch.zeros(x.shape[:-1] + (nu,), dtype=x.dtype)
    for _ in range(30):
        u = u.detach().requires_grad_(True)
        r = step(x, u)[0] - x_next
        J = torch.stack([torch.autograd.grad(r[..., i].sum(), u, retain_graph=True)[0] for i in range(r.shape[-1])], -2)
        du = torch.linalg.lstsq(J, -r[..., None]).solution[..., 0]
        u = u + du
    return u.detach()


def _case(name):
    problem = load_problem(name)
    x0s = [[-4.0], [2.0], [4.5]] if name == "paper_1d" else [[2.0, -1.5], [-1.0, 2.5]]
    data = generate_dataset(problem, np.array(x0s), sampled=True, workers=1, progress=False)
    return name, problem, data


@pytest.fixture(scope="module", params=["paper_1d", "vanderpol"])
def case(request):
    return _case(request.param)


def test_data_inputs_and_the_recursion_hold_on_the_data(case):
    name, problem, data = case
    nx = problem.nx
    exact = sampled_conditions(problem, model_substeps=10, newton=12)
    x, p = data.x[:, :-1].reshape(-1, nx), data.lam[:, 1:].reshape(-1, nx)
    u = exact.argmin(x, p)
    step = _sample_map(name)
    u_ref = _inputs_from_states(step, torch.tensor(x), torch.tensor(data.x[:, 1:].reshape(-1, nx))).numpy()
    assert np.allclose(u, u_ref, rtol=1e-7, atol=1e-8 * np.abs(u_ref).max())
    a, B = recursion_coefficients(exact, x, u)
    recursion = a + np.einsum("sij,sj->si", B, p)
    assert np.allclose(recursion, data.lam[:, :-1].reshape(-1, nx), rtol=1e-6, atol=1e-8 * np.abs(data.lam).max())


@pytest.mark.parametrize("samples", [None, 4])
def test_recursion_loss_and_gradient_match_autograd(case, samples):
    name, problem, data = case
    nx, n = problem.nx, 6
    w = sliding_windows(data, n)
    rows = np.arange(0, len(w), 7)
    xw, target = torch.tensor(w.x_window[rows]), torch.tensor(w.lam_target[rows])
    B = len(rows)
    # the library: the data's inputs from the exact QP, the coefficients of nodes 1 .. n-1
    exact = sampled_conditions(problem, model_substeps=10, newton=12)
    N = data.x.shape[1]
    u_all = exact.argmin(data.x[:, :-1].reshape(-1, nx), data.lam[:, 1:].reshape(-1, nx))
    a_all, B_all = recursion_coefficients(exact, data.x[:, :-1].reshape(-1, nx), u_all)
    nodes = w.traj_index[rows, None] * (N - 1) + w.k[rows, None] + np.arange(1, n)
    a = torch.tensor(a_all[nodes]).permute(2, 1, 0).contiguous()
    Bm = torch.tensor(B_all[nodes]).permute(2, 3, 1, 0).contiguous()

    class Model(torch.nn.Module):  # the predictions themselves, perturbed off the data
        nx = problem.nx
        x_target = torch.zeros(problem.nx, dtype=torch.float64)

        def __init__(self):
            super().__init__()
            g = torch.Generator().manual_seed(1)
            self.lam = torch.nn.Parameter(target * (1 + 0.05 * torch.randn(target.shape, generator=g, dtype=target.dtype)))

        def forward(self, x_in):
            return self.lam

    model = Model()
    loss = WindowLoss(None, model, n, problem.dt, 1.0, 1e-2, 1e-2, scheme="recursion")
    weights = loss.weights(target, xw)
    gen = torch.Generator().manual_seed(3)
    total, _, cont = loss(model, xw[:, 0], target, xw, samples=samples, generator=gen, weights=weights,
                          coefficients=(a, Bm))
    (grad,) = torch.autograd.grad(total, model.lam)
    steps = torch.arange(n - 1) if samples is None else torch.randperm(n - 1, generator=torch.Generator().manual_seed(3))[:samples]

    # the reference: autograd through the torch sample map, at the inputs from the states
    step = _sample_map(name)
    lam = model.lam
    x_nodes = xw[:, 1:]  # (B, n-1, nx), the window's nodes 1 .. n-1
    x_next = torch.tensor(data.x[:, 1:].reshape(-1, nx)[nodes])  # their successors on the data
    u = _inputs_from_states(step, x_nodes, x_next)
    xs = x_nodes.clone().requires_grad_(True)
    Phi, l = step(xs, u)
    h = l + (lam[:, 1:] * Phi).sum(-1)
    (p_k,) = torch.autograd.grad(h.sum(), xs, create_graph=True)
    defect = (lam[:, :-1] - p_k)[:, steps]
    w_lam = weights[nx:].T[:, None, :]  # (B, 1, nx)
    cont_ref = ((defect * w_lam) ** 2).sum() / (len(steps) * B * nx)
    pred_ref = ((lam - target) * w_lam).square().mean()
    (grad_ref,) = torch.autograd.grad(pred_ref + cont_ref, lam)
    assert cont_ref.item() > 1e-6  # the perturbation is seen
    assert np.isclose(cont.item(), cont_ref.item(), rtol=1e-9)
    assert torch.allclose(grad, grad_ref, rtol=1e-8, atol=1e-10 * grad_ref.abs().max().item())


def test_train_conn_uses_the_recursion_on_sampled_data():
    name, problem, data = _case("paper_1d")  # one training run suffices
    model = train_conn(data, hidden=(8, 8), horizon=5, epochs=20, lbfgs_steps=10, continuity_weight=1.0, progress=False)
    history = model.meta["history"]
    assert all(np.isfinite(history["continuity"])) and history["continuity"][-1] > 0
    assert history["continuity"][-1] < history["continuity"][0]
    assert model.meta["sampled"] == {"dt": problem.dt, "substeps": 10}
