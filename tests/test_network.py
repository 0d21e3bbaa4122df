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
    return ot.train_conn(small_dataset, horizon=11, continuity_weight=0.0, problem=paper, epochs=30, hidden=(16, 16), lbfgs_steps=50,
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
    a = ot.train_conn(small_dataset, horizon=5, continuity_weight=0.5, **kwargs)
    b = ot.train_conn(small_dataset, horizon=5, continuity_weight=0.5, **kwargs)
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
    loss = _Loss(problem.pmp.ode, model, n, problem.dt, 1.0, 1e-9, 1e-9)
    _, pred_loss, cont = loss(model, x_window[:, 0], lam.detach(), x_window)
    assert float(pred_loss) == 0.0
    assert float(cont) < 1e-12
    with torch.no_grad():  # a state-dependent gain error (a constant one cancels at the target)
        model.mlp[-1].weight.fill_(0.05)
    _, _, cont_bad = loss(model, x_window[:, 0], lam.detach(), x_window)
    assert float(cont_bad) > 1e3 * float(cont)
    # A training batch integrates a random subset of the steps: an unbiased estimate of the
    # mean over all of them (every subset of 2 of the n - 1 = 5 steps is equally likely).
    generator = torch.Generator().manual_seed(0)
    draws = [float(loss(model, x_window[:, 0], lam.detach(), x_window, samples=2, generator=generator)[2])
             for _ in range(4000)]
    assert np.mean(draws) == pytest.approx(float(cont_bad), rel=0.03)
    assert np.std(draws) > 0  # the subsets differ


def test_train_conn_rejects_a_dataset_of_another_problem(small_dataset):
    with pytest.raises(ValueError, match="problem: the dataset was generated for"):
        ot.train_conn(small_dataset, horizon=11, problem=ot.load_problem("vanderpol"), epochs=1, progress=False)


def test_conn_argument_errors():
    with pytest.raises(ValueError, match="activation"):
        ot.CoNN(1, 3, dt=0.1, x_target=[0], P_lqr=np.zeros((3, 1, 1)), x_mean=[0], x_std=[1], out_scale=1.0,
                activation="sigmoidal")
    with pytest.raises(ValueError, match="extrapolation"):
        ot.CoNN(1, 3, dt=0.1, x_target=[0], P_lqr=np.zeros((3, 1, 1)), x_mean=[0], x_std=[1], out_scale=1.0,
                extrapolation="wild")


# ------------------------------------------------------------------ the deployed form
def random_model(problem, *, hidden=(12, 12), activation="softplus", n=4, extrapolation="hold", gain=6.0, seed=0):
    """An untrained CoNN with the LQR prior of ``problem`` and first-layer weights large enough
    that softplus pre-activations cross torch's threshold 20 inside the box [-2, 2]."""
    torch.manual_seed(seed)
    nx = problem.nx
    model = ot.CoNN(nx, n, dt=problem.dt, x_target=problem.x_target, P_lqr=_lqr_gains(problem, n),
                    x_mean=np.full(nx, 0.1), x_std=np.full(nx, 0.7), out_scale=0.8, hidden=hidden,
                    activation=activation, x_low=np.full(nx, -2.0), x_high=np.full(nx, 2.0),
                    extrapolation=extrapolation, problem=problem)
    with torch.no_grad():
        model.mlp[0].weight.mul_(gain)
    return model.eval()


@pytest.mark.parametrize("activation", ["softplus", "tanh", "relu", "silu", "elu"])
def test_linear_extrapolation_is_the_mlps_first_order_continuation_from_the_box(activation):
    """extrapolation="linear": inside the box exactly the held model; outside it the MLP's
    output phi(z_c) + J_phi(z_c) (z - z_c), z_c the box's nearest point, with J_phi from torch's
    jvp (autograd.functional) of the MLP's own modules (not the table's slopes the readers use); its
    gain changes linearly along a ray out of the box (the held gain stays constant)."""
    problem = ot.load_problem("cartpole")
    linear = random_model(problem, activation=activation, extrapolation="linear", gain=2.0)
    held = random_model(problem, activation=activation, extrapolation="hold", gain=2.0)
    X = np.random.default_rng(3).uniform(-5, 5, (60, problem.nx))
    inside = np.clip(X, -2.0, 2.0)
    np.testing.assert_array_equal(linear.predict(inside), held.predict(inside))
    x = torch.tensor(X)
    clipped = x.clamp(-2.0, 2.0)
    z, zc, zt = ((v - linear.x_mean) / linear.x_std for v in (x, clipped, linear.x_target[None]))
    phi, slope = torch.autograd.functional.jvp(linear.mlp, (zc,), (z - zc,))
    with torch.no_grad():
        gains = linear.P_lqr + linear.out_scale * (phi + slope - linear.mlp(zt)).reshape(-1, linear.n, problem.nx,
                                                                                        problem.nx)
        ref = (gains @ (x - linear.x_target)[:, None, :, None])[..., 0].numpy()
    np.testing.assert_allclose(linear.predict(X), ref, rtol=1e-11, atol=1e-11 * np.abs(ref).max())
    ray = torch.tensor([[2.0, 1.0, -0.5, 0.3]]) + torch.tensor([[1.0, 0.0, 0.0, -0.0]]) * torch.arange(4.0)[:, None]
    with torch.no_grad():  # out of the box through the face p = 2: the gain is affine along the ray
        M = linear.gains(ray.double())
    torch.testing.assert_close(M[2] - M[1], M[1] - M[0], rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(M[3] - M[2], M[1] - M[0], rtol=1e-9, atol=1e-12)
    assert float((M[1] - M[0]).abs().max()) > 1e-3  # and not held


def test_every_activation_form_in_the_table_is_torchs(paper):
    """torch module, NumPy, NumPy in place, CasADi (SX and MX) and the ONNX operators agree;
    softplus keeps torch's threshold 20 (exactly ``a`` above it, not log1p(exp(a)))."""
    import casadi as ca

    from octoolbox.network.deployed import ACTIVATIONS

    a = np.concatenate([np.linspace(-40, 40, 801), [19.999, 20.0, 20.001, 700.0, 1e4, -1e4]])
    for name, act in ACTIVATIONS.items():
        ref = act.torch_module()(torch.tensor(a)).numpy()
        with np.errstate(over="ignore"):  # silu's exp(-a) overflows to inf at a = -1e4, as in torch: a / inf = -0
            got = {"numpy": act.numpy(a), "numpy_inplace": act.numpy_inplace(a.copy()),
                   "onnx": act.onnx(torch.tensor(a)).numpy()}
        for sym in (ca.SX, ca.MX):
            s = sym.sym("a", a.size)
            got[sym.__name__] = np.array(ca.Function("f", [s], [act.casadi(s)])(a)).ravel()
        for form, value in got.items():
            # ONNX has no log1p/expm1: log(1 + e^a) and e^a - 1 are exact to rounding in absolute terms only
            np.testing.assert_allclose(value, ref, rtol=1e-14, atol=1e-15 if form == "onnx" else 1e-300,
                                       err_msg=f"{name}, {form}")
    assert ACTIVATIONS["softplus"].numpy(np.array([20.5]))[0] == 20.5


def test_the_deployed_form_is_one_immutable_structure_rebuilt_after_training(paper):
    from dataclasses import FrozenInstanceError

    model = random_model(paper)
    d = model.deployed()
    assert model.deployed() is d and d.head(1) is d.head(1) and d.head(d.n) is d
    assert (d.nx, d.n, d.activation, len(d.weights)) == (1, 4, "softplus", 3)
    assert d.weights[-1].shape == (4, 12) and d.head(1).weights[-1].shape == (1, 12)
    with pytest.raises(FrozenInstanceError):
        d.out_scale = 2.0
    with pytest.raises(ValueError, match="read-only"):
        d.weights[0][0, 0] = 1.0
    # c0 is the MLP at the target, P the gains there
    zt = torch.tensor((paper.x_target - 0.1) / 0.7)[None, :]
    np.testing.assert_array_equal(d.c0, model.mlp(zt)[0].detach().numpy())
    np.testing.assert_array_equal(d.P, _lqr_gains(paper, 4))
    model.train()
    assert model.deployed() is not d
    with pytest.raises(ValueError, match=r"m: expected 1 <= m <= n = 4, got 5"):
        d.head(5)


@pytest.mark.parametrize("activation", ["softplus", "tanh", "relu", "silu", "elu"])
@pytest.mark.parametrize("extrapolation", ["hold", "linear", "network"])
def test_every_reader_of_the_structure_agrees_with_torch(activation, extrapolation):
    """NumPy one state and batch, the CasADi expression (SX and MX) for lam_hat[0] and for all
    n co-states, against the torch forward pass, inside and up to 3 times outside the box."""
    import casadi as ca

    from octoolbox.network.deployed import casadi_costates

    problem = ot.load_problem("vanderpol")
    model = random_model(problem, activation=activation, extrapolation=extrapolation, gain=4.0)
    X = np.random.default_rng(1).uniform(-6, 6, (200, 2))
    ref = model.predict(X)  # (B, n, nx)
    scale = np.abs(ref).max()
    d = model.deployed()
    np.testing.assert_allclose(d.numpy.batch(X, block_macs=2**19).reshape(ref.shape), ref, rtol=0, atol=1e-13 * scale)
    np.testing.assert_allclose(model.lam0_batch(X, threads=3), ref[:, 0], rtol=0, atol=1e-13 * scale)
    for i in (0, 17, 199):
        np.testing.assert_allclose(model.lam0(X[i]), ref[i, 0], rtol=0, atol=1e-13 * scale)
        np.testing.assert_allclose(d.numpy(X[i]).reshape(ref.shape[1:]), ref[i], rtol=0, atol=1e-13 * scale)
    for sym in (ca.SX, ca.MX):
        x = sym.sym("x", 2)
        full = ca.Function("f", [x], [casadi_costates(d, x)])
        first = ca.Function("f0", [x], [casadi_costates(d.head(1), x)])
        assert full.size_out(0) == (2, 4) and first.size_out(0) == (2, 1)
        # map() puts the (2, 4) outputs side by side: state b's co-state j is column 4 b + j
        np.testing.assert_allclose(np.array(full.map(len(X))(X.T)).T.reshape(ref.shape), ref, rtol=0,
                                   atol=1e-13 * scale)
        np.testing.assert_allclose(np.array(first.map(len(X))(X.T)).T, ref[:, 0], rtol=0, atol=1e-13 * scale)


def test_the_numpy_and_casadi_paths_of_lam0_agree_to_rounding(monkeypatch):
    """Small networks evaluate lam0 with CasADi, large ones with NumPy: the same structure,
    the same numbers (down to a few units in the last place), from any thread."""
    import octoolbox.network.conn as conn_module

    problem = ot.load_problem("cartpole")
    model = random_model(problem, hidden=(24, 24), gain=3.0)
    X = np.random.default_rng(2).uniform(-3, 3, (50, problem.nx))
    via_casadi = np.array([model.lam0(x) for x in X])
    assert model._deployed.function is not None
    monkeypatch.setattr(conn_module, "CASADI_MAX_WEIGHTS", 0)
    model._deployed = None
    via_numpy = np.array([model.lam0(x) for x in X])
    assert model._deployed.function is None
    scale = np.abs(via_numpy).max()
    np.testing.assert_allclose(via_casadi, via_numpy, rtol=0, atol=1e-14 * scale)
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=3) as pool:  # other threads: the allocating NumPy path
        others = np.array(list(pool.map(model.lam0, X)))
    np.testing.assert_array_equal(others, via_numpy)
    np.testing.assert_allclose(model.lam0_batch(X), via_numpy, rtol=0, atol=1e-14 * scale)



# -------------------------------------------------------- the model carries its problem
def pendulum(**bounds):
    """A problem declared here, not in the library: a damped pendulum with a torque input."""
    import casadi as ca

    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    xdot = ca.vertcat(x[1], -2.0 * ca.sin(x[0]) - 0.3 * x[1] + 1.5 * u)
    return ot.ControlAffineProblem(x, u, xdot, Q=np.diag([2.0, 0.5]), R=0.4, T=6.0, dt=0.1, name="test_pendulum",
                                   **bounds)


def test_a_model_records_the_problem_it_was_trained_for():
    bounded = pendulum(u_min=-1.0, u_max=1.0)
    model = random_model(bounded, n=3)
    assert model.problem is bounded
    assert model.problem_name == "test_pendulum" and model.fingerprint == bounded.unbounded_fingerprint
    assert model.fingerprint != bounded.fingerprint  # the model does not depend on the bounds
    # a fingerprint given with the problem is either of its two and is kept: the bounded one
    # (a model of constrained data) serves exactly those bounds
    kwargs = dict(dt=0.1, x_target=[0, 0], P_lqr=np.zeros((3, 2, 2)), x_mean=[0, 0], x_std=[1, 1], out_scale=1.0)
    again = ot.CoNN(2, 3, **kwargs, problem=bounded, fingerprint=bounded.fingerprint, problem_name="mine")
    assert again.fingerprint == bounded.fingerprint and again.problem_name == "mine"
    assert bounded.matches(again.fingerprint) and not bounded.unbounded().matches(again.fingerprint)
    assert ot.CoNN(2, 3, **kwargs).problem is None
    with pytest.raises(ValueError, match=r"fingerprint: expected that of problem 'test_pendulum'.*leave it out"):
        ot.CoNN(2, 3, **kwargs, problem=bounded, fingerprint="f" * 64)
    with pytest.raises(ValueError, match=r"problem: the model has nx = 1, problem 'test_pendulum' has nx = 2"):
        ot.CoNN(1, 3, dt=0.1, x_target=[0], P_lqr=np.zeros((3, 1, 1)), x_mean=[0], x_std=[1], out_scale=1.0,
                problem=bounded)
    with pytest.raises(TypeError, match="problem: expected a ControlAffineProblem"):
        ot.CoNN(2, 3, **kwargs, problem="test_pendulum")


def test_save_load_in_a_fresh_process_gives_back_the_problem(tmp_path):
    import subprocess
    import sys

    bounded = pendulum(u_min=-1.0, u_max=1.0)
    model = random_model(bounded, n=3)
    path = model.save(tmp_path / "pendulum.pt")
    assert torch.load(path, weights_only=True)["problem"]["name"] == "test_pendulum"  # plain data
    script = (
        "import sys, numpy as np, octoolbox as ot\n"
        "m = ot.CoNN.load(sys.argv[1])\n"
        "print(m.problem.fingerprint, m.problem.unbounded_fingerprint, m.problem.name, float(m.problem.u_max[0]))\n"
        "print(repr(m.lam0(np.array([0.7, -0.4])).tolist()))\n"
    )
    out = subprocess.run([sys.executable, "-c", script, str(path)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    first, second = out.stdout.strip().splitlines()
    assert first.split() == [bounded.fingerprint, bounded.unbounded_fingerprint, "test_pendulum", "1.0"]
    assert eval(second) == model.lam0(np.array([0.7, -0.4])).tolist()  # noqa: S307  (a list of floats)
    loaded = ot.CoNN.load(path, bounded.unbounded())
    assert loaded.problem.fingerprint == bounded.fingerprint
    with pytest.raises(ot.ModelMismatchError, match="trained for problem 'test_pendulum'"):
        ot.CoNN.load(path, ot.load_problem("vanderpol"))


def test_load_checks_the_stored_problem(tmp_path, paper):
    model = random_model(pendulum(), n=3)
    payload = torch.load(model.save(tmp_path / "m.pt"), weights_only=True)
    other = dict(payload, problem=pendulum(u_min=-1.0, u_max=1.0).replace(R=0.5).to_spec())
    torch.save(other, tmp_path / "other.pt")
    with pytest.raises(ot.ArtifactError, match=r"other.pt' is damaged: its stored problem 'test_pendulum' has the "
                                               r"unbounded fingerprint .*, the model's is"):
        ot.CoNN.load(tmp_path / "other.pt")
    broken = dict(payload, problem=dict(payload["problem"], xdot_ops=[[1, "x"]]))
    torch.save(broken, tmp_path / "broken.pt")
    with pytest.raises(ot.ArtifactError, match=r"broken.pt'.*damaged"):
        ot.CoNN.load(tmp_path / "broken.pt")
    older = {k: v for k, v in payload.items() if k != "problem"}  # a file written before models carried it
    torch.save(older, tmp_path / "older.pt")
    assert ot.CoNN.load(tmp_path / "older.pt").problem is None


class _RunsCode:
    """Unpickling this object runs a shell command (what a hostile model file would do)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        import os
        import shlex

        return os.system, (f"touch {shlex.quote(self.marker)}",)


@pytest.mark.parametrize("container", ["torch", "pickle"])
def test_a_model_file_that_would_run_code_is_refused_unread(tmp_path, container):
    import pickle

    model = random_model(pendulum(), n=3)
    payload = torch.load(model.save(tmp_path / "m.pt"), weights_only=True)
    marker = tmp_path / "code_ran"
    payload["meta"] = {"note": _RunsCode(marker)}
    hostile = tmp_path / "hostile.pt"
    if container == "torch":
        torch.save(payload, hostile)
    else:
        hostile.write_bytes(pickle.dumps(payload, protocol=2))
    with pytest.raises(ot.ArtifactError, match=r"hostile.pt' holds objects other than plain data .*GLOBAL \w+\.system"
                                               r".* refused unread"):
        ot.CoNN.load(hostile)
    assert not marker.exists()
    # the file is really hostile: an unrestricted unpickler runs its command
    if container == "torch":
        torch.load(hostile, weights_only=False)
    else:
        pickle.loads(hostile.read_bytes())  # noqa: S301
    assert marker.exists()
