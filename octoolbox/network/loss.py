r"""The training loss of a CoNN on a batch of windows (paper eqs. L_prediction and L_continuity).

In *scaled* units, per window:

* prediction: :math:`\frac1n \sum_j \|(\hat\lambda_j - \lambda_j)/s_\lambda\|^2`;
* continuity: :math:`\frac1{n-1} \sum_j \frac1{n_x} (\|e^x_j / s_x\|^2 + \|e^\lambda_j / s_\lambda\|^2)`,
  :math:`e_j` the defect of the step :math:`j \to j + 1` (``dt``) of the problem's
  state/co-state ODE between the data's state and the prediction, ``y_j = [x_j; lam_hat_j]``,
  :math:`j = 0..n-2`.

The scales are per window, :math:`s_\lambda = \mathrm{rms}_j\|\lambda_j\| + f_\lambda` (and
the same for :math:`x - x_t`), with floors :math:`f` (``floor`` times the data's winsorised
RMS, :func:`~octoolbox.network.training.winsorised_rms`): the co-state spans orders of
magnitude, and a raw MSE would fit the largest co-states only. They depend on the data
only, so training computes them once (:meth:`WindowLoss.weights`).

The step's defect, ``f`` the canonical ODE, ``f_j = f(y_j)``, ``h = dt``, ``scheme``:

* ``"cubic"`` (the default): :math:`y_{j+1} - y_j - \int_{t_j}^{t_{j+1}} p`, ``p`` the cubic
  through the derivatives :math:`f_i` at the four nodes of the window nearest the step
  (:math:`j - 1 .. j + 2`, shifted inwards at the window's ends; all ``n`` where ``n < 4``):
  :math:`\frac h{24} (-f_{j-1} + 13 f_j + 13 f_{j+1} - f_{j+2})` inside the window. Fourth
  order, as RK4: on an exact trajectory both defects are :math:`O(h^5)`. One ODE evaluation
  per node, shared by the steps, where RK4 takes four per step in sequence.
* ``"hermite-simpson"``: the collocation defect
  :math:`y_{j+1} - y_j - \frac h6 (f_j + 4 f(y_m) + f_{j+1})` with
  :math:`y_m = \frac12 (y_j + y_{j+1}) + \frac h8 (f_j - f_{j+1})`; fourth order, from the
  step's own two nodes only.
* ``"rk4"``: :math:`\mathrm{RK4}(y_j) - y_{j+1}`, one classical Runge-Kutta step integrated
  from :math:`y_j` (the earlier releases' loss).
* ``"trapezoid"``: :math:`y_{j+1} - y_j - \frac h2 (f_j + f_{j+1})`; second order (the
  defect of an exact trajectory is :math:`O(h^3)`).

On *sampled* data (``dataset.sampled``: a window pairs ``x_k`` with ``p_{k+1..k+n}``) the
continuity term is the **discrete co-state recursion** of the sampled problem
(:mod:`octoolbox.sampled_pmp`) between the data's states and the predicted co-states,

.. math:: e_j = \hat p_{k+j} - \partial_x [l + \hat p_{k+j+1}^\top \Phi](x_{k+j}, u_{k+j}),
          \qquad j = 1 .. n - 1,

averaged as above (the state part is zero: ``x_{k+j+1} = Phi(x_{k+j}, u_{k+j})`` holds on the
data). ``u_{k+j}`` is the *data's* input: a sampled dataset stores no inputs, so it is
recovered once from the stored ``(x_k, p_{k+1})`` as the argmin of the exact sampled box QP
(the data's own RK4 steps, Newton to convergence: the stationarity the data satisfy). With
it the recursion is affine in the predicted co-states, :math:`e_j = \hat p_{k+j} - a_j -
B_j \hat p_{k+j+1}` with :math:`a = \nabla_x l`, :math:`B = \Phi_x^\top` at the data's
``(x, u)``: CasADi evaluates those coefficients once per sample
(:func:`recursion_coefficients`), and the term's gradient in the predictions is the
vector-Jacobian product :math:`-\Phi_x g` of the defect's adjoint ``g``. The input of the
predicted ``p_{k+j+1}`` (the controller's box QP) would instead make the term depend on the
network through the QP, a second path that vanishes on the data and only adds round-off and
cost; it is not used.

How it runs. Torch's autograd would record and replay every scalar operation of the ODE (an
order of magnitude more time than the arithmetic itself at these sizes), so the whole loss,
the prediction term and the continuity term, and its gradient with respect to the predicted
co-states are computed together in one :class:`torch.autograd.Function` (``_WindowLoss``),
which hands that gradient to autograd: one node after the network's, where the prediction
term alone took five recorded operations and their backward passes. The prediction term's
gradient is closed-form, ``2 (lam_hat - lam) w^2 / (nx n B)``, and the continuity term adds
its own to it in place. ``"cubic"`` and ``"trapezoid"`` are quadratures over the nodes: the
ODE and its vector-Jacobian product (CasADi's reverse mode), each compiled by
:func:`~octoolbox.network.casadi_torch.casadi_to_torch` into one straight-line torch program,
run once per node, the quadrature one batched matrix product over the window accumulated
onto the steps' differences, and the differences' part of the gradient, ``D^T g``, one more
accumulated onto the prediction term's (no index arithmetic, with sampled steps too).
``"hermite-simpson"`` and ``"rk4"`` compile one step's weighted squared defect and its
symbolic gradient into one program over all steps at once. Without gradients (validation)
the same functions compute the values only. Tensors are *component-major*, ``(nx, n, B)``:
every component of every node a contiguous row of the batch, every component's nodes one
contiguous block.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import torch
from torch.autograd.function import once_differentiable

from .casadi_torch import casadi_to_torch, rk4_step
from .saturation import saturation_penalty

__all__ = ["SCHEMES", "WindowLoss", "quadrature_weights", "recursion_coefficients", "step_defect"]

SCHEMES = ("cubic", "hermite-simpson", "rk4", "trapezoid")
#: Nodes of the interpolant of the node quadratures.
QUADRATURE_NODES = {"cubic": 4, "trapezoid": 2}


def quadrature_weights(n: int, nodes: int) -> np.ndarray:
    """``Q``, shape (n - 1, n): ``Q[j] @ f`` is the integral over step ``j`` (in units of ``h``)
    of the polynomial through ``f`` at the ``min(nodes, n)`` nodes nearest the step."""
    p = min(nodes, n)
    Q = np.zeros((n - 1, n))
    for j in range(n - 1):
        first = min(max(j - (p // 2 - 1), 0), n - p)
        stencil = range(first, first + p)
        for i in stencil:
            basis = np.polynomial.Polynomial([1.0])
            for m in stencil:
                if m != i:
                    basis = basis * np.polynomial.Polynomial([-m / (i - m), 1.0 / (i - m)])
            integral = basis.integ()
            Q[j, i] = integral(j + 1) - integral(j)
    return Q


def step_defect(ode, y0, y1, h: float, scheme: str = "hermite-simpson"):
    """The defect of the step ``y0 -> y1`` of size ``h`` of ``y' = ode(y)`` under one of the
    step schemes ``"hermite-simpson"``, ``"rk4"``, ``"trapezoid"`` (see the module docstring);
    ``ode`` a callable on CasADi symbols or torch tensors."""
    if scheme == "rk4":
        return rk4_step(ode, y0, h) - y1
    f0, f1 = ode(y0), ode(y1)
    if scheme == "trapezoid":
        return y1 - y0 - (0.5 * h) * (f0 + f1)
    if scheme == "hermite-simpson":
        fm = ode(0.5 * (y0 + y1) + (0.125 * h) * (f0 - f1))
        return y1 - y0 - (h / 6.0) * (f0 + 4.0 * fm + f1)
    raise ValueError(f"scheme: expected 'hermite-simpson', 'rk4' or 'trapezoid', got {scheme!r}")


def node_programs(ode: ca.Function):
    """``(f, vjp)``: torch programs (``casadi_to_torch(..., entries=True)``) of the ODE
    ``y -> f(y)`` and of ``(y, a) -> (J_f(y)^T a)[nx:]``, its vector-Jacobian product's
    co-state part."""
    m = ode.size1_in(0)
    y, a = ca.SX.sym("y", m), ca.SX.sym("a", m)
    vjp = ca.Function("ode_vjp", [y, a], [ca.jtimes(ode(y), y, a, True)[m // 2 :]])
    return casadi_to_torch(ode, entries=True), casadi_to_torch(vjp, entries=True)


def step_programs(ode: ca.Function, h: float, scheme: str):
    """``(value, value_and_gradient)``: torch programs (``casadi_to_torch(..., entries=True)``)
    of one step's weighted squared defect ``c = |w_x e_x|^2 + |w_lam e_lam|^2``, inputs
    ``(y0, y1, w_x, w_lam)``; the second also returns ``dc/dlam_0`` and ``dc/dlam_1``."""
    m = ode.size1_in(0)
    nx = m // 2
    y0, y1, wx, wl = ca.SX.sym("y0", m), ca.SX.sym("y1", m), ca.SX.sym("w_x"), ca.SX.sym("w_lam")
    e = step_defect(lambda y: ode(y), y0, y1, h, scheme)
    c = ca.sumsqr(wx * e[:nx]) + ca.sumsqr(wl * e[nx:])
    inputs = [y0, y1, wx, wl]
    value = ca.Function("continuity", inputs, [c])
    gradient = ca.Function("continuity_gradient", inputs, [c, ca.gradient(c, y0[nx:]), ca.gradient(c, y1[nx:])])
    return casadi_to_torch(value, entries=True), casadi_to_torch(gradient, entries=True)


def _prediction(lam, lam_target, w_lam):
    """The prediction term of component-major windows and ``G``, its gradient in ``lam``: with
    ``r = lam - lam_target``, ``G = 2 r w^2 / r.numel()`` and the term ``r . G / 2`` (the mean of
    ``(r w)^2``), one formula with and without gradients."""
    r = lam - lam_target
    G = r * (w_lam * w_lam).mul_(2.0 / r.numel())[:, None, :]
    return torch.dot(r.reshape(-1), G.reshape(-1)).mul_(0.5), G


def _quadrature_term(lam, x, weights, programs, Q, D, h, steps, grad=None, factor=1.0):
    """The continuity term of component-major windows under a node quadrature ``Q`` (with ``D``
    the steps' difference matrix, both (n - 1, n)); with ``grad`` (a tensor like ``lam``, the
    gradient so far, overwritten) also ``grad + factor * d term / d lam``, from the compiled
    vector-Jacobian product: ``(value, grad)``."""
    nx, n, B = lam.shape
    y = torch.cat([x, lam], dim=0)  # (2 nx, n, B)
    nodes = y.unbind(0)
    f = torch.stack(programs[0](nodes)[0])
    if steps is None:
        defect = y[:, 1:] - y[:, :-1]
    else:  # D y: differences of exact values, as the slices give them
        Q, D = Q.index_select(0, steps), D.index_select(0, steps)
        defect = torch.matmul(D, y)
    k = defect.shape[1]
    scale = 1.0 / (k * B * nx)  # the mean over steps and windows, / nx
    defect.baddbmm_(Q.expand(2 * nx, -1, -1), f, alpha=-h)  # y_{j+1} - y_j - h Q f, (2 nx, k, B)
    wd = defect * (weights * weights)[:, None, :]  # d term / d defect = 2 scale wd
    value = torch.dot(defect.view(-1), wd.view(-1)).mul_(scale)
    if grad is None:
        return value, None
    c = 2.0 * scale * factor
    adjoint = torch.matmul(Q.T, wd)  # d term / d (-h f) / c, (2 nx, n, B)
    vjp = programs[1](nodes, adjoint.unbind(0))[0]
    grad.baddbmm_(D.T.expand(nx, -1, -1), wd[nx:], alpha=c)  # the differences' part: c D^T wd_lam
    return value, grad.add_(torch.stack(vjp), alpha=-h * c)


def _steps_term(lam, x, weights, programs, steps, grad=None, factor=1.0):
    """The continuity term of component-major windows under a step scheme (and, with ``grad``,
    ``grad + factor * d term / d lam``, from the compiled program), as :func:`_quadrature_term`."""
    nx = x.shape[0]
    if steps is None:
        x0, x1, lam0, lam1 = x[:, :-1], x[:, 1:], lam[:, :-1], lam[:, 1:]
    else:
        x0, x1 = x.index_select(1, steps), x.index_select(1, steps + 1)
        lam0, lam1 = lam.index_select(1, steps), lam.index_select(1, steps + 1)
    args = ([*x0.unbind(0), *lam0.unbind(0)], [*x1.unbind(0), *lam1.unbind(0)], [weights[0:1]],
            [weights[nx : nx + 1]])
    scale = 1.0 / (lam0.shape[1] * lam0.shape[2] * nx)  # the mean over steps and windows, / nx
    if grad is None:
        return programs[0](*args)[0][0].sum() * scale, None
    c, g0, g1 = programs[1](*args)
    a = scale * factor
    if steps is None:
        grad[:, :-1].add_(torch.stack(g0), alpha=a)
        grad[:, 1:].add_(torch.stack(g1), alpha=a)
    else:
        grad.index_add_(1, steps, torch.stack(g0), alpha=a)
        grad.index_add_(1, steps + 1, torch.stack(g1), alpha=a)
    return c[0].sum() * scale, grad


def recursion_coefficients(conditions, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(a, B)`` of the sampled co-state recursion ``p_k = a + B p_{k+1}`` at the samples
    ``x`` (S, nx), ``u`` (S, nu): ``a = dl/dx`` (S, nx), ``B = (dPhi/dx)^T`` (S, nx, nx), from
    ``conditions`` (a :class:`~octoolbox.sampled_pmp.SampledConditions`), evaluated once."""
    nx, nu = conditions.nx, conditions.nu
    xs, us = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    Phi, l = conditions.Phi(xs, us), conditions.l(xs, us)
    fun = ca.Function("recursion", [xs, us], [ca.densify(ca.gradient(l, xs)), ca.densify(ca.jacobian(Phi, xs).T)])
    S = x.shape[0]
    a, B = fun.map(S)(np.asarray(x, dtype=float).T, np.asarray(u, dtype=float).T)
    a = np.asarray(a, dtype=float).T.reshape(S, nx)
    B = np.asarray(B, dtype=float).reshape(nx, S, nx).transpose(1, 0, 2)  # map stacks the (nx, nx) blocks side by side
    return a, B


def _recursion_term(lam, a, Bm, weights, steps, grad=None, factor=1.0):
    """The discrete continuity term of component-major windows: ``lam`` (nx, n, B), the
    coefficients ``a`` (nx, n - 1, B) and ``Bm`` (nx, nx, n - 1, B) of nodes ``1 .. n - 1``,
    ``weights`` the co-states' (nx, B); with ``grad`` also ``grad + factor * d term / d lam``,
    from the recursion's Jacobian (module docstring), as :func:`_quadrature_term`."""
    nx = lam.shape[0]
    head, tail = lam[:, :-1], lam[:, 1:]
    if steps is not None:
        head, tail = head.index_select(1, steps), tail.index_select(1, steps)
        a, Bm = a.index_select(1, steps), Bm.index_select(2, steps)
    defect = head - a - torch.einsum("ijkb,jkb->ikb", Bm, tail)  # (nx, k, B)
    scale = 1.0 / (defect.shape[1] * defect.shape[2] * nx)  # the mean over steps and windows, / nx
    w = weights[:, None, :]
    weighted = defect * w
    value = weighted.square().sum() * scale
    if grad is None:
        return value, None
    g = weighted * (w * (2.0 * scale * factor))  # factor * d term / d defect
    back = torch.einsum("ijkb,ikb->jkb", Bm, g)  # B^T g = Phi_x g
    if steps is None:
        grad[:, :-1] += g
        grad[:, 1:] -= back
    else:
        grad.index_add_(1, steps, g)
        grad.index_add_(1, steps + 1, back, alpha=-1.0)
    return value, grad


class _WindowLoss(torch.autograd.Function):
    """The whole loss of component-major windows as one autograd node: ``(total, prediction,
    continuity)``, the gradient of ``total`` in ``lam`` computed with the values (the prediction
    term's in closed form, the continuity term's by ``term``, one of the ``_*_term``
    functions, ``None`` without it); only ``total`` is differentiable."""

    @staticmethod
    def forward(ctx, lam, lam_target, w_lam, weight, term, args):
        pred, grad = _prediction(lam, lam_target, w_lam)
        if term is None:
            cont = torch.zeros((), dtype=lam.dtype, device=lam.device)
            total = pred.clone()
        else:
            cont, grad = term(lam, *args, grad=grad, factor=weight)
            total = torch.add(pred, cont, alpha=weight)
        ctx.save_for_backward(grad)
        ctx.mark_non_differentiable(pred, cont)
        return total, pred, cont

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_total, _pred, _cont):
        (grad,) = ctx.saved_tensors
        return grad * grad_total, None, None, None, None, None


class WindowLoss:
    """The loss on a batch of windows, in scaled units (see the module docstring).

    ``ode`` is an SX Function ``y -> y'`` of the canonical system, ``y = [x; lam]``. With
    ``samples`` set, a training batch uses that many of the ``n - 1`` steps, drawn at random
    per batch (an unbiased estimate of the same mean; cheaper with the step schemes); evaluation
    (``samples=None``) always uses every step. :meth:`components` takes component-major
    tensors, ``(nx, n, B)``, what training stores; :meth:`__call__` the windows as stored,
    ``(B, n, nx)``.

    ``descent``: a :class:`~octoolbox.network.descent.DescentTerm`, added to the total (its weight
    included), or None. ``saturation_weight``: the weight of the saturation condition
    (:mod:`octoolbox.network.saturation`), whose per-window data come with each batch
    (``saturation=(c, G, scale, side)``, component-major); 0 leaves it out.

    ``ode=None`` with ``scheme="recursion"``: sampled data; the continuity term is the discrete
    co-state recursion, whose coefficients (:func:`recursion_coefficients` of the window's
    nodes ``1 .. n - 1``) come with each batch (``coefficients=(a, Bm)``: (nx, n - 1, B) and
    (nx, nx, n - 1, B)).
    """

    def __init__(self, ode, model, n: int, dt: float, continuity_weight: float, lam_floor: float, x_floor: float,
                 scheme: str = "cubic", descent=None, saturation_weight: float = 0.0):
        self.descent = descent  # a DescentTerm (octoolbox.network.descent) added to the total, or None
        self.saturation_weight = float(saturation_weight)
        if scheme not in SCHEMES + ("recursion",):
            raise ValueError(f"continuity_scheme: expected one of {', '.join(map(repr, SCHEMES))}, got {scheme!r}")
        self.weight, self.scheme, self.h = float(continuity_weight), scheme, float(dt)
        self.n, self.nx = n, model.nx
        self.lam_floor, self.x_floor = lam_floor, x_floor
        self.x_target = model.x_target
        if self.weight > 0 and scheme != "recursion":
            if scheme in QUADRATURE_NODES:
                self.programs = node_programs(ode)
                Q = quadrature_weights(n, QUADRATURE_NODES[scheme])
                D = np.eye(n - 1, n, 1) - np.eye(n - 1, n)  # D y: the steps' differences y_{j+1} - y_j
                self._QD = (torch.tensor(Q), torch.tensor(D))
                self._Q_as: dict = {}
            else:
                self.programs = step_programs(ode, dt, scheme)

    def weights(self, lam_target: torch.Tensor, x_window: torch.Tensor) -> torch.Tensor:
        """Per-window inverse scales ``[1/s_x] * nx + [1/s_lam] * nx`` of windows (B, n, nx):
        shape (2 nx, B)."""
        n = lam_target.shape[1]  # rms over the window of the norm: sum over nodes and components / n
        s_lam = (lam_target.flatten(1).square().sum(-1) / n).sqrt() + self.lam_floor
        s_x = ((x_window - self.x_target.to(x_window.dtype)).flatten(1).square().sum(-1) / n).sqrt() + self.x_floor
        return torch.stack([s_x] * self.nx + [s_lam] * self.nx).reciprocal()

    def __call__(self, model, x_in, lam_target, x_window, samples: int | None = None, generator=None, weights=None,
                 coefficients=None, saturation=None):
        """``(total, prediction, continuity)`` (the last two detached) on windows ``x_in`` (B, nx),
        ``lam_target`` and ``x_window`` (B, n, nx); ``weights``: :meth:`weights` of these windows
        (computed here when None); ``coefficients`` and ``saturation``: the recursion's and the saturation
        condition's data, component-major (class docstring)."""
        if weights is None:
            weights = self.weights(lam_target, x_window)
        return self.components(model, x_in, lam_target.permute(2, 1, 0), x_window.permute(2, 1, 0).contiguous(),
                               weights, samples, generator, coefficients, saturation)

    def components(self, model, x_in, lam_target, x_window, weights, samples: int | None = None, generator=None,
                   coefficients=None, saturation=None):
        """:meth:`__call__` on component-major windows: ``lam_target`` and ``x_window`` of shape
        (nx, n, B), ``weights`` (2 nx, B)."""
        if self.descent is None:
            out = model(x_in)
        else:  # one network pass on the batch's inputs and the descent term's fixed states together
            x_all = self.descent.states(x_in)
            out_all = model(x_all)
            out = out_all[: x_in.shape[0]]
        lam = out.permute(2, 1, 0).contiguous()  # (nx, n, B)
        nx, n = self.nx, lam.shape[1]
        term, args = None, ()
        if self.weight > 0:
            steps = None
            if samples is not None and samples < n - 1:
                steps = torch.randperm(n - 1, generator=generator)[: int(samples)].to(lam.device)
            if self.scheme == "recursion":
                term, args = _recursion_term, (*coefficients, weights[nx:], steps)
            elif self.scheme in QUADRATURE_NODES:
                key = (lam.dtype, lam.device)
                if key not in self._Q_as:
                    self._Q_as[key] = tuple(M.to(dtype=lam.dtype, device=lam.device) for M in self._QD)
                term, args = _quadrature_term, (x_window, weights, self.programs, *self._Q_as[key], self.h, steps)
            else:
                term, args = _steps_term, (x_window, weights, self.programs, steps)
        if torch.is_grad_enabled() and lam.requires_grad:
            total, pred, cont = _WindowLoss.apply(lam, lam_target, weights[nx:], self.weight, term, args)
        else:
            pred = _prediction(lam, lam_target, weights[nx:])[0]
            cont = torch.zeros((), dtype=lam.dtype, device=lam.device) if term is None else term(lam, *args)[0]
            total = torch.add(pred, cont, alpha=self.weight)
        if self.descent is not None:
            total = total + self.descent.penalty(x_all, out_all[:, 0, :])
        if self.saturation_weight > 0:
            total = total + self.saturation_weight * saturation_penalty(lam[:, 0], *saturation)
        return total, pred, cont
