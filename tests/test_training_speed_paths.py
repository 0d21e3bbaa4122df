"""The fast paths of training (CoNN.forward's one autograd node, octoolbox.network.loss and
its one node for the whole loss, training._Table and _Adam, casadi_to_torch's entry form)
against plain references: same values and gradients to round-off, no timing."""

import numpy as np
import pytest
import torch

import octoolbox as ot
from octoolbox.network.casadi_torch import casadi_to_torch, rk4_function
from octoolbox.network.loss import SCHEMES, WindowLoss, quadrature_weights, step_defect
from octoolbox.network.training import _lqr_gains, _Table

PROBLEMS = ["paper_1d", "vanderpol", "cartpole", "oscillator_2u"]


def random_model(problem, n, seed=0, hidden=(8, 8)):
    torch.manual_seed(seed)
    nx = problem.nx
    model = ot.CoNN(nx, n, dt=problem.dt, x_target=problem.x_target, P_lqr=_lqr_gains(problem, n),
                    x_mean=np.zeros(nx), x_std=np.ones(nx), out_scale=0.5, hidden=hidden)
    with torch.no_grad():  # a gain far from the LQR one: large continuity defects
        model.mlp[-1].weight.normal_(0.0, 0.3)
    return model


def random_windows(nx, n, B, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = 0.5 * torch.randn(B, n, nx, generator=g, dtype=torch.float64)
    lam = torch.randn(B, n, nx, generator=g, dtype=torch.float64)
    return x, lam


def reference_defect(f, y, h, scheme, steps=None):
    """Defects of windows ``y`` (B, n, 2 nx) in plain torch (autograd differentiates them)."""
    j = torch.arange(y.shape[1] - 1) if steps is None else steps
    if scheme == "cubic":
        Q = torch.tensor(quadrature_weights(y.shape[1], 4), dtype=y.dtype)[j]
        return y[:, j + 1] - y[:, j] - h * torch.einsum("ji,bic->bjc", Q, f(y))
    return step_defect(f, y[:, j], y[:, j + 1], h, scheme)


def test_the_cubic_quadrature_weights():
    """Inside the window the central four-point rule, at its ends the Adams-Moulton one; exact
    for cubics on every step; short windows use every node."""
    Q = quadrature_weights(6, 4)
    np.testing.assert_allclose(24 * Q[0], [9, 19, -5, 1, 0, 0], atol=1e-13)
    np.testing.assert_allclose(24 * Q[2], [0, -1, 13, 13, -1, 0], atol=1e-13)
    np.testing.assert_allclose(24 * Q[4], [0, 0, 1, -5, 19, 9], atol=1e-13)
    t = np.arange(6.0)
    for poly in ([1.0], [0.0, 1.0], [0.3, -1.0, 2.0], [1.0, 0.5, -0.2, 0.7]):
        P = np.polynomial.Polynomial(poly)
        np.testing.assert_allclose(Q @ P(t), P.integ()(t[1:]) - P.integ()(t[:-1]), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(quadrature_weights(2, 4), [[0.5, 0.5]])
    np.testing.assert_allclose(quadrature_weights(4, 2), [[0.5, 0.5, 0, 0], [0, 0.5, 0.5, 0], [0, 0, 0.5, 0.5]])


def sequential_rk4_loss(problem, model, x_window, lam_target, lam_floor, x_floor):
    """The continuity loss as earlier releases computed it: one RK4 program on (B (n-1), 2 nx) rows."""
    step = casadi_to_torch(rk4_function(problem.pmp.ode, problem.dt))
    pred = model(x_window[:, 0])
    B, n, nx = pred.shape
    s_lam = lam_target.square().sum(-1).mean(-1).sqrt() + lam_floor
    pred_loss = ((pred - lam_target) / s_lam[:, None, None]).square().mean()
    y = torch.cat([x_window[:, :-1], pred[:, :-1]], dim=-1).reshape(-1, 2 * nx)
    y_next = step(y)[0].reshape(B, n - 1, 2 * nx)
    s_x = (x_window - model.x_target).square().sum(-1).mean(-1).sqrt() + x_floor
    cont = (((y_next[..., :nx] - x_window[:, 1:]) / s_x[:, None, None]).square().sum(-1)
            + ((y_next[..., nx:] - pred[:, 1:]) / s_lam[:, None, None]).square().sum(-1)).mean() / nx
    return pred_loss + cont, pred_loss, cont


@pytest.mark.parametrize("name", PROBLEMS)
def test_the_entry_form_equals_the_row_form(name):
    """casadi_to_torch(entries=True) on rows of a node-major tensor gives the row form's values."""
    problem = ot.load_problem(name)
    rng = np.random.default_rng(1)
    for fun in (problem.pmp.ode, rk4_function(problem.pmp.ode, problem.dt)):
        rows, entries = casadi_to_torch(fun), casadi_to_torch(fun, entries=True)
        y = torch.tensor(rng.normal(scale=0.5, size=(3, fun.size1_in(0), 5)))  # (k, entries, B)
        got = torch.stack(entries(y.unbind(1))[0], dim=1)
        ref = rows(y.permute(0, 2, 1).reshape(-1, fun.size1_in(0)))[0].reshape(3, 5, -1).permute(0, 2, 1)
        torch.testing.assert_close(got, ref, rtol=0, atol=0)
        assert "del " in rows.source  # intermediates are released after their last use


@pytest.mark.parametrize("scheme", SCHEMES)
@pytest.mark.parametrize("name", ["vanderpol", "cartpole"])
def test_the_compiled_continuity_and_its_gradient_equal_autograd(name, scheme):
    """WindowLoss (symbolic gradient, compiled program) = the defect in torch through autograd."""
    problem = ot.load_problem(name)
    n, nx = 6, problem.nx
    model = random_model(problem, n)
    x, lam = random_windows(nx, n, 9)
    loss = WindowLoss(problem.pmp.ode, model, n, problem.dt, 1.0, 0.1, 0.1, scheme=scheme)
    ode = casadi_to_torch(problem.pmp.ode)

    def reference():
        pred = model(x[:, 0])
        w = loss.weights(lam, x).T  # (B, 2 nx)
        y = torch.cat([x, pred], dim=-1)
        e = reference_defect(lambda v: ode(v.reshape(-1, 2 * nx))[0].reshape(v.shape), y, problem.dt, scheme)
        return ((pred - lam) * w[:, None, nx:]).square().mean(), 2.0 * (e * w[:, None, :]).square().mean()

    got = loss(model, x[:, 0], lam, x)
    ref = reference()
    torch.testing.assert_close(got[1], ref[0], rtol=1e-13, atol=0)
    torch.testing.assert_close(got[2], ref[1], rtol=1e-12, atol=0)
    params = list(model.parameters())
    g_got = torch.autograd.grad(got[0], params)
    g_ref = torch.autograd.grad(ref[0] + ref[1], params)
    for a, b in zip(g_got, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize("name", PROBLEMS)
def test_the_rk4_scheme_is_the_earlier_sequential_loss(name):
    """scheme='rk4' reproduces the earlier releases' loss (one RK4 step from each node, on rows)
    to round-off: loss terms and their gradients with respect to every weight."""
    problem = ot.load_problem(name)
    n = 5
    model = random_model(problem, n, seed=2)
    x, lam = random_windows(problem.nx, n, 13, seed=3)
    loss = WindowLoss(problem.pmp.ode, model, n, problem.dt, 1.0, 0.05, 0.02, scheme="rk4")
    got = loss(model, x[:, 0], lam, x)
    ref = sequential_rk4_loss(problem, model, x, lam, 0.05, 0.02)
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=0)
    params = list(model.parameters())
    for a, b in zip(torch.autograd.grad(got[0], params), torch.autograd.grad(ref[0], params)):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-14)


def test_the_fourth_order_schemes_agree_to_high_order_on_smooth_trajectories():
    """On exact trajectories of the linear canonical system the cubic, Hermite-Simpson and RK4
    defects are O(h^5) (the trapezoid's O(h^3)); on a perturbed co-state the continuity terms
    of all schemes agree to leading order."""
    import scipy.linalg

    problem = ot.load_problem("oscillator_2u")
    A = np.array(problem.pmp.ode_jac(np.zeros(4)))
    ode = casadi_to_torch(problem.pmp.ode)
    f = lambda v: ode(v.reshape(-1, 4))[0].reshape(v.shape)  # noqa: E731
    y0 = np.array([1.0, -0.5, 0.3, 0.2])
    errors = {s: [] for s in SCHEMES}
    for h in (0.2, 0.1, 0.05):
        y = torch.tensor(np.stack([scipy.linalg.expm(A * h * j) @ y0 for j in range(6)]))[None]  # (1, 6, 4)
        for s in SCHEMES:
            errors[s].append(float(reference_defect(f, y, h, s).abs().max()))
    for s, order in (("cubic", 4.6), ("hermite-simpson", 4.6), ("rk4", 4.6), ("trapezoid", 2.6)):
        rates = np.log2(np.array(errors[s][:-1]) / np.array(errors[s][1:]))
        assert np.all(rates > order), (s, rates)
    n = 6
    model = random_model(problem, n, seed=4)
    step = scipy.linalg.expm(ot.lqr(problem).A_cl * problem.dt)  # exact LQR closed-loop states
    x = [np.array([[1.0, -1.0], [0.5, 2.0], [-1.0, 0.3]])]
    for _ in range(n - 1):
        x.append(x[-1] @ step.T)
    x = torch.tensor(np.stack(x, axis=1))
    conts = {s: float(WindowLoss(problem.pmp.ode, model, n, problem.dt, 1.0, 1e-3, 1e-3, scheme=s)(
        model, x[:, 0], torch.zeros_like(x), x)[2]) for s in SCHEMES}
    for s in SCHEMES:
        assert conts[s] == pytest.approx(conts["rk4"], rel=0.05), s


@pytest.mark.parametrize("scheme", SCHEMES)
def test_sampled_steps_average_exactly_the_chosen_steps(scheme):
    """With samples, the term is the mean over the drawn steps; its gradient is autograd's."""
    problem = ot.load_problem("vanderpol")
    n = 7
    model = random_model(problem, n, seed=5)
    x, lam = random_windows(2, n, 11, seed=6)
    loss = WindowLoss(problem.pmp.ode, model, n, problem.dt, 1.0, 0.1, 0.1, scheme=scheme)
    g = torch.Generator().manual_seed(3)
    steps = torch.randperm(n - 1, generator=torch.Generator().manual_seed(3))[:2]
    got = loss(model, x[:, 0], lam, x, samples=2, generator=g)[2]
    ode = casadi_to_torch(problem.pmp.ode)
    pred = model(x[:, 0])
    w = loss.weights(lam, x).T
    y = torch.cat([x, pred], dim=-1)
    e = reference_defect(lambda v: ode(v.reshape(-1, 4))[0].reshape(v.shape), y, problem.dt, scheme, steps)
    ref = 2.0 * (e * w[:, None, :]).square().mean()
    torch.testing.assert_close(got, ref, rtol=1e-12, atol=0)
    params = list(model.parameters())
    g2 = torch.Generator().manual_seed(3)
    got_grad = torch.autograd.grad(loss(model, x[:, 0], lam, x, samples=2, generator=g2)[0], params)
    ref_grad = torch.autograd.grad(((pred - lam) * w[:, None, 2:]).square().mean() + ref, params)
    for a, b in zip(got_grad, ref_grad):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("scheme", SCHEMES)
def test_without_gradients_the_value_program_gives_the_same_value(scheme):
    problem = ot.load_problem("vanderpol")
    model = random_model(problem, 6)
    x, lam = random_windows(2, 6, 8)
    loss = WindowLoss(problem.pmp.ode, model, 6, problem.dt, 1.0, 0.1, 0.1, scheme=scheme)
    with_grad = loss(model, x[:, 0], lam, x)
    with torch.inference_mode():
        without = loss(model, x[:, 0], lam, x)
    for a, b in zip(with_grad, without):
        torch.testing.assert_close(a.detach(), b, rtol=1e-14, atol=0)


@pytest.mark.parametrize("scheme", SCHEMES)
@pytest.mark.parametrize("weight", [0.0, 0.4])
def test_the_loss_as_one_node_equals_autograd_for_any_weight(scheme, weight):
    """The fused node (prediction term in closed form, the continuity term's gradient added to
    it, weighted): total, both terms and the gradient of the total with respect to every weight
    equal autograd over the plain formulas (weight 0: the prediction term only, as one node);
    only the total is differentiable, and its gradient cannot be differentiated again (it
    carries no graph)."""
    problem = ot.load_problem("cartpole")
    n, nx = 5, problem.nx
    model = random_model(problem, n, seed=7)
    x, lam = random_windows(nx, n, 10, seed=8)
    loss = WindowLoss(problem.pmp.ode, model, n, problem.dt, weight, 0.1, 0.05, scheme=scheme)
    ode = casadi_to_torch(problem.pmp.ode)
    total, pred, cont = loss(model, x[:, 0], lam, x)
    ref_pred_out = model(x[:, 0])
    w = loss.weights(lam, x).T
    ref_pred = ((ref_pred_out - lam) * w[:, None, nx:]).square().mean()
    e = reference_defect(lambda v: ode(v.reshape(-1, 2 * nx))[0].reshape(v.shape),
                         torch.cat([x, ref_pred_out], dim=-1), problem.dt, scheme)
    ref_cont = 2.0 * (e * w[:, None, :]).square().mean()
    torch.testing.assert_close(pred, ref_pred.detach(), rtol=1e-13, atol=0)
    if weight > 0:
        torch.testing.assert_close(cont, ref_cont.detach(), rtol=1e-12, atol=0)
    else:
        assert float(cont) == 0.0
    ref_total = ref_pred + weight * ref_cont
    torch.testing.assert_close(total, ref_total, rtol=1e-12, atol=0)
    assert total.requires_grad and not pred.requires_grad and not cont.requires_grad
    params = list(model.parameters())
    for a, b in zip(torch.autograd.grad(3.0 * total, params), torch.autograd.grad(3.0 * ref_total, params)):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-13)
    lam_hat = model(x[:, 0]).detach().requires_grad_()  # the node on its own: double backward raises
    total = loss.components(lambda _: lam_hat, None, lam.permute(2, 1, 0), x.permute(2, 1, 0).contiguous(),
                            loss.weights(lam, x))[0]
    (g,) = torch.autograd.grad(2.0 * total, lam_hat, create_graph=True)
    assert not g.requires_grad  # no graph to differentiate again: an error, never a wrong second derivative
    with pytest.raises(RuntimeError, match="does not require grad"):
        g.sum().backward()


def test_the_direct_fused_adam_is_torchs_fused_adam_bit_for_bit():
    """training._Adam (the fused kernel called directly, one step counter) = torch.optim.Adam(
    fused=True) with the learning rate changed every step, bit for bit, in float32 and float64,
    also when a parameter has no gradient in some steps (its counter then stays behind)."""
    from octoolbox.network.training import _Adam

    for dtype in (torch.float32, torch.float64):
        g = torch.Generator().manual_seed(0)
        ours = [torch.randn(5, 3, generator=g, dtype=dtype, requires_grad=True),
                torch.randn(7, generator=g, dtype=dtype, requires_grad=True)]
        theirs = [t.detach().clone().requires_grad_() for t in ours]
        adam, ref = _Adam(ours, 1e-2), torch.optim.Adam(theirs, lr=1e-2, fused=True)
        assert adam.fused
        for k in range(20):
            adam.lr = 1e-2 * (k + 1) / 20
            for group in ref.param_groups:
                group["lr"] = adam.lr
            adam.zero_grad()
            ref.zero_grad(set_to_none=True)
            x = torch.randn(3, generator=g, dtype=dtype)
            for params in (ours, theirs):
                value = (params[0] @ x).square().sum() + (params[1].sin().sum() if k % 3 != 1 else 0.0)
                value.backward()
            adam.step()
            ref.step()
            for a, b in zip(ours, theirs):
                assert torch.equal(a, b), (dtype, k)


def test_an_epochs_gather_holds_every_window_once():
    g = torch.Generator().manual_seed(0)
    parts = [torch.randn(4, 3, 50, generator=g), torch.randn(4, 3, 50, generator=g), torch.randn(6, 50, generator=g)]
    table = _Table(parts)
    for view, part in zip(table.parts(), parts):
        assert torch.equal(view, part)
    order = torch.randperm(50, generator=g)
    gathered = table.gathered(order)
    for got, part in zip(gathered, parts):
        assert got.shape == part.shape
        assert torch.equal(got, part[..., order])
    # every window exactly once: the gathered columns are a permutation of the originals
    columns = lambda t: sorted(map(tuple, t.reshape(-1, 50).T.tolist()))  # noqa: E731
    assert columns(gathered[0]) == columns(parts[0])


def test_train_conn_takes_every_scheme_and_refuses_others():
    problem = ot.load_problem("paper_1d")
    data = ot.generate_dataset(problem, ot.uniform_grid(-2.0, 2.0, 4), workers=1, progress=False)
    vals = {}
    for scheme in SCHEMES:
        model = ot.train_conn(data, horizon=5, continuity_weight=1.0, epochs=2, hidden=(8,), lbfgs_steps=2,
                              continuity_scheme=scheme, progress=False)
        assert model.meta["training"]["continuity_scheme"] == scheme
        vals[scheme] = model.meta["history"]["val"][0]
    assert np.all(np.isfinite(list(vals.values())))
    with pytest.raises(ValueError, match="continuity_scheme"):
        ot.train_conn(data, horizon=5, continuity_weight=1.0, epochs=1, continuity_scheme="euler", progress=False)


def test_winsorised_rms_ignores_a_heavy_tail_and_keeps_plain_data():
    from octoolbox.network.training import winsorised_rms

    rng = np.random.default_rng(0)
    rows = rng.normal(size=(10_000, 3))
    plain = float(np.sqrt(np.mean(rows**2)))
    assert winsorised_rms(rows) == pytest.approx(plain, rel=1e-12)  # well-behaved data: the plain RMS
    tail = rows.copy()
    tail[:50] *= 1e6  # half a percent of the windows carry co-states a million times larger
    assert float(np.sqrt(np.mean(tail**2))) > 1e4 * plain
    assert winsorised_rms(tail) < 3 * plain  # capped at 10x the 99th percentile: a bounded influence
    assert winsorised_rms(np.zeros((4, 2))) == 1.0


# ------------------------------------------------------------------ the CoNN's forward pass
def plain_conn(model, x):
    """The CoNN written out from its definition, autograd differentiating every operation:
    lam_j = (P_j + s [phi(z) - phi(z_t)]_j) (x - x_t), z = (clip(x) - mu) / sigma, phi the MLP of
    torch's own modules (nn.Softplus & co.), run once on the batch and once on the target."""
    clip = torch.clamp(x, model.x_low, model.x_high) if model.extrapolation == "hold" else x
    z = (clip - model.x_mean) / model.x_std
    zt = ((model.x_target - model.x_mean) / model.x_std)[None]
    gains = model.P_lqr + model.out_scale * (model.mlp(z) - model.mlp(zt)).reshape(-1, model.n, model.nx, model.nx)
    return (gains @ (x - model.x_target)[:, None, :, None])[..., 0]


@pytest.mark.parametrize("activation", ["softplus", "tanh", "relu", "silu", "elu"])
@pytest.mark.parametrize("extrapolation", ["hold", "network"])
@pytest.mark.parametrize("name", ["paper_1d", "vanderpol", "cartpole", "attitude"])
def test_the_conn_forward_pass_and_its_gradient_equal_the_plain_formula(name, activation, extrapolation):
    """CoNN.forward (one autograd node, feature-major, the target a column of the same products)
    = the formula written plainly, values and gradients with respect to every parameter, to
    round-off in float64: inside the box, outside it (held gain), softplus past its threshold
    20, the target itself (exactly zero), one state; the last layer's bias, which cancels, gets
    a zero gradient; under no_grad and inference_mode the same values."""
    problem = ot.load_problem(name)
    nx, n = problem.nx, 5
    torch.manual_seed(1)
    model = ot.CoNN(nx, n, dt=problem.dt, x_target=problem.x_target, P_lqr=_lqr_gains(problem, n),
                    x_mean=np.full(nx, 0.1), x_std=np.full(nx, 0.7), out_scale=0.8, hidden=(12, 9),
                    activation=activation, x_low=np.full(nx, -1.5), x_high=np.full(nx, 1.5),
                    extrapolation=extrapolation)
    with torch.no_grad():
        model.mlp[0].weight.mul_(15.0)  # pre-activations beyond softplus's threshold 20
        model.mlp[-1].bias.normal_()
    g = torch.Generator().manual_seed(2)
    x = 2.5 * torch.randn(40, nx, generator=g, dtype=torch.float64)
    x[0] = torch.tensor(problem.x_target)
    z = (x.clamp(-1.5, 1.5) - 0.1) / 0.7
    assert activation != "softplus" or float((model.mlp[0](z) > 20).sum()) > 0
    weights = torch.randn(40, n, nx, generator=g, dtype=torch.float64)
    params = list(model.parameters())
    for rows in (slice(None), slice(1, 2)):
        got, ref = model(x[rows]), plain_conn(model, x[rows])
        assert got.shape == ref.shape == (x[rows].shape[0], n, nx)
        assert got.permute(2, 1, 0).is_contiguous()  # component-major, what the loss reads without a copy
        torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)
        g_got = torch.autograd.grad((got * weights[rows]).sum(), params)
        g_ref = torch.autograd.grad((ref * weights[rows]).sum(), params)
        for a, b in zip(g_got, g_ref):
            torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-12)
    assert torch.all(model(x[:1]) == 0)
    assert torch.all(g_got[-1] == 0)  # d lam / d (last bias) = 0: it cancels in phi(z) - phi(z_t)
    with torch.no_grad():
        torch.testing.assert_close(model(x), plain_conn(model, x), rtol=1e-12, atol=1e-12)
    with torch.inference_mode():
        torch.testing.assert_close(model(x), plain_conn(model, x), rtol=1e-12, atol=1e-12)


def test_the_conn_forward_pass_differentiates_with_respect_to_the_state_and_only_once():
    """A state that requires a gradient takes the reference path (autograd throughout: the
    Jacobian with respect to x is the plain formula's); differentiating the fast node's gradient
    again raises instead of returning a wrong second derivative."""
    problem = ot.load_problem("vanderpol")
    model = random_model(problem, 4)
    x = torch.tensor([[0.3, -0.8], [1.1, 0.4]], dtype=torch.float64)
    jac = torch.autograd.functional.jacobian(lambda v: model(v), x)
    ref = torch.autograd.functional.jacobian(lambda v: plain_conn(model, v), x)
    torch.testing.assert_close(jac, ref, rtol=1e-12, atol=1e-12)
    weight = model.mlp[0].weight
    (grad,) = torch.autograd.grad(model(x).square().sum(), weight, create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable"):
        grad.sum().backward()


def test_the_training_softplus_is_the_tables_formula_bit_for_bit():
    """conn._softplus (three passes, the threshold applied only where needed) equals the table's
    softplus read from elementary operators exactly, and torch's Softplus to rounding."""
    from octoolbox.network.conn import _softplus
    from octoolbox.network.deployed import ACTIVATIONS

    for dtype in (torch.float32, torch.float64):
        a = torch.cat([torch.linspace(-120, 120, 2401, dtype=dtype), torch.tensor([19.999, 20.0, 20.001], dtype=dtype)])
        for part in (a, a[a <= 20]):  # with and without entries above the threshold
            got = _softplus(part)
            assert torch.equal(got, ACTIVATIONS["softplus"].onnx(part))
            eps = torch.finfo(dtype).eps
            torch.testing.assert_close(got, torch.nn.Softplus()(part), rtol=4 * eps, atol=2 * eps)
