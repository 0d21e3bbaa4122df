"""The co-state network: CasADi->torch bridge, structure, deployment path, storage, training."""

import numpy as np
import pytest
import scipy.linalg
import torch

import octoolbox as ot
from octoolbox.network.casadi_torch import rk4_step
from octoolbox.network.training import _Loss, _lqr_gains


@pytest.fixture(scope="module")
def paper():
    return ot.load_problem("paper_1d")


@pytest.fixture(scope="module")
def small_dataset(paper):
    return ot.generate_dataset(paper, ot.uniform_grid(-5.0, 5.0, 11), workers=1, progress=False)


@pytest.fixture(scope="module")
def trained(small_dataset, paper):
    return ot.train_conn(small_dataset, 11, 0.0, problem=paper, epochs=30, hidden=(16, 16), lbfgs_steps=50,
                         progress=False)


@pytest.mark.parametrize("name", ["paper_1d", "vanderpol", "cartpole", "attitude", "oscillator_2u"])
def test_casadi_to_torch_replays_the_pmp_functions_exactly(name):
    problem = ot.load_problem(name)
    rng = np.random.default_rng(0)
    for fun in (problem.pmp.ode, problem.pmp.ode_jac, problem.pmp.qp_q, problem.pmp.H):
        torch_fun = ot.casadi_to_torch(fun)
        args = [rng.normal(scale=0.5, size=(7, fun.size1_in(i))) for i in range(fun.n_in())]
        out = torch_fun(*[torch.tensor(a) for a in args])[0].numpy()
        for b in range(7):
            ref = np.array(fun(*[a[b] for a in args]), dtype=float)
            got = out[b] if ref.shape[1] > 1 else out[b].reshape(ref.shape)
            np.testing.assert_allclose(got, ref, rtol=1e-13, atol=1e-13)


def test_casadi_to_torch_is_differentiable(paper):
    ode = ot.casadi_to_torch(paper.pmp.ode)
    y = torch.tensor([[0.3, -0.7]], dtype=torch.float64, requires_grad=True)
    jac = torch.autograd.functional.jacobian(lambda v: ode(v)[0], y).reshape(2, 2).numpy()
    np.testing.assert_allclose(jac, np.array(paper.pmp.ode_jac([0.3, -0.7])), rtol=1e-12)


def test_casadi_to_torch_rejects_mx():
    import casadi as ca

    x = ca.MX.sym("x")
    with pytest.raises(ValueError, match="SX Function"):
        ot.casadi_to_torch(ca.Function("f", [x], [x * 2]))


def test_rk4_step_has_fourth_order_on_the_linear_canonical_system():
    problem = ot.load_problem("oscillator_2u")
    ode = ot.casadi_to_torch(problem.pmp.ode)
    y0 = torch.tensor([[1.0, -0.5, 0.3, 0.2]], dtype=torch.float64)
    A = np.array(problem.pmp.ode_jac(np.zeros(4)))  # the canonical system is linear
    errors = []
    for h in (0.2, 0.1, 0.05):
        exact = scipy.linalg.expm(A * h) @ y0.numpy()[0]
        errors.append(np.abs(rk4_step(lambda v: ode(v)[0], y0, h).numpy()[0] - exact).max())
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(orders > 4.6), orders  # local error of a 4th-order method is O(h^5)


def test_conn_is_zero_at_the_target_and_lqr_near_it(trained, paper):
    xt = torch.tensor(paper.x_target[None, :], dtype=torch.float64)
    assert torch.all(trained(xt) == 0)
    np.testing.assert_array_equal(trained.lam0(paper.x_target), np.zeros(1))
    gains = trained.gains(xt)[0].detach().numpy()
    np.testing.assert_allclose(gains, _lqr_gains(paper, 11), rtol=1e-12)
    P = ot.lqr(paper).P[0, 0]
    assert P == pytest.approx(1 + np.sqrt(2), rel=1e-12)  # Riccati of A = B = Q = R = 1


@pytest.mark.parametrize("x", [-4.3, -0.01, 0.7, 4.9, 20.0, -10.0])
def test_numpy_deployment_path_equals_torch(trained, x):
    ref = trained.predict(np.array([x]))[0]
    np.testing.assert_allclose(trained.lam0(np.array([x])), ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(trained.lam0_batch(np.array([[x], [x]]))[1], ref, rtol=1e-12, atol=1e-12)


def test_held_extrapolation_keeps_the_gain_of_the_box_edge(trained):
    edge = float(trained.x_high[0])
    g_edge = trained.lam0([edge])[0] / edge
    assert trained.lam0([3 * edge])[0] == pytest.approx(3 * edge * g_edge, rel=1e-12)


def test_save_load_round_trip_and_errors(trained, paper, tmp_path):
    path = trained.save(tmp_path / "m.pt")
    loaded = ot.CoNN.load(path, paper)
    xs = np.linspace(-6, 6, 13)[:, None]
    np.testing.assert_array_equal(loaded.predict(xs), trained.predict(xs))
    assert loaded.meta["training"]["horizon"] == 11
    # the bounded variant of the same problem is accepted: the model does not depend on bounds
    ot.CoNN.load(path, paper.replace(u_min=-20.1, u_max=20.1))
    with pytest.raises(ot.ModelMismatchError, match="trained for problem 'paper_1d'.*not for 'vanderpol'"):
        ot.CoNN.load(path, ot.load_problem("vanderpol"))
    data = path.read_bytes()
    bad = tmp_path / "truncated.pt"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(ot.ArtifactError, match="truncated.pt.*truncated or corrupted"):
        ot.CoNN.load(bad)
    with pytest.raises(ot.ArtifactError, match="does not exist"):
        ot.CoNN.load(tmp_path / "missing.pt")
    payload = torch.load(path, weights_only=True)
    payload["format_version"] = 999
    other = tmp_path / "future.pt"
    torch.save(payload, other)
    with pytest.raises(ot.ArtifactError, match="future.pt.*format version 999"):
        ot.CoNN.load(other)


def test_training_is_reproducible_with_a_seed(small_dataset, paper):
    kwargs = dict(problem=paper, epochs=2, hidden=(8,), lbfgs_steps=0, progress=False, seed=3)
    a = ot.train_conn(small_dataset, 5, 0.5, **kwargs)
    b = ot.train_conn(small_dataset, 5, 0.5, **kwargs)
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert ka == kb and torch.equal(va, vb)
    assert a.meta["history"]["val"] == b.meta["history"]["val"]


def test_training_fits_the_exact_costate(trained, paper):
    """The trained model's lam_hat[0] matches the HJB co-state V'(x) on the training range."""
    xs = np.linspace(-5, 5, 41)
    exact = xs * (1 - xs + np.sqrt((1 - xs) ** 2 + 1))
    pred = trained.lam0_batch(xs[:, None])[:, 0]
    rel = np.abs(pred - exact) / np.maximum(np.abs(exact), 1e-3)
    # 11 trajectories and 30 epochs: good where the co-state is large, looser where it is
    # small (x > 0, |lam| < 1); the paper-size run is measured by `octoolbox reproduce`.
    assert np.median(rel) < 0.02, np.median(rel)
    assert rel[xs <= 0].max() < 0.01, rel[xs <= 0].max()
    assert rel.max() < 0.5, rel.max()
    hist = trained.meta["history"]
    assert hist["val"][-1] < hist["val"][0]


def test_continuity_loss_vanishes_for_exact_costates_only():
    """On a linear problem, LQR co-states are exact: the continuity residual is RK4's error."""
    problem = ot.load_problem("oscillator_2u")
    n = 6
    model = ot.CoNN(2, n, dt=problem.dt, x_target=[0, 0], P_lqr=_lqr_gains(problem, n), x_mean=[0, 0],
                    x_std=[1, 1], out_scale=1.0, hidden=(4,))
    with torch.no_grad():
        model.mlp[-1].weight.zero_()
        model.mlp[-1].bias.zero_()
    gain = ot.lqr(problem)
    x0 = np.array([[1.0, -1.0], [0.5, 2.0]])
    step = scipy.linalg.expm(gain.A_cl * problem.dt)
    windows = [x0]
    for _ in range(n - 1):
        windows.append(windows[-1] @ step.T)
    x_window = torch.tensor(np.stack(windows, axis=1))
    lam = model(x_window[:, 0])
    loss = _Loss(problem, model, n, 1.0, 1e-9, 1e-9)
    _, pred_loss, cont = loss(model, x_window[:, 0], lam.detach(), x_window)
    assert float(pred_loss) == 0.0
    assert float(cont) < 1e-12
    with torch.no_grad():  # a state-dependent gain error (a constant one cancels at the target)
        model.mlp[-1].weight.fill_(0.05)
    _, _, cont_bad = loss(model, x_window[:, 0], lam.detach(), x_window)
    assert float(cont_bad) > 1e3 * float(cont)


def test_train_conn_rejects_a_dataset_of_another_problem(small_dataset):
    with pytest.raises(ValueError, match="problem: the dataset was generated for"):
        ot.train_conn(small_dataset, 11, problem=ot.load_problem("vanderpol"), epochs=1, progress=False)


def test_conn_argument_errors():
    with pytest.raises(ValueError, match="activation"):
        ot.CoNN(1, 3, dt=0.1, x_target=[0], P_lqr=np.zeros((3, 1, 1)), x_mean=[0], x_std=[1], out_scale=1.0,
                activation="sigmoidal")
    with pytest.raises(ValueError, match="extrapolation"):
        ot.CoNN(1, 3, dt=0.1, x_target=[0], P_lqr=np.zeros((3, 1, 1)), x_mean=[0], x_std=[1], out_scale=1.0,
                extrapolation="wild")
