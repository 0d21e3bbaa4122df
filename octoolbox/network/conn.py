r"""The co-state neural network (CoNN): a state maps to the next ``n`` co-states.

Structure. The optimal co-state is exactly zero at the target and, near it, equals the
LQR co-state :math:`\lambda(t_j) = P e^{A_{cl} t_j} (x - x_t)`. The network is built so
that both hold by construction:

.. math:: \hat\lambda_j(x) = \bigl(P_j + s\,[\,\phi(z) - \phi(z_t)\,]_j\bigr)\,(x - x_t),
          \qquad z = (x - \mu)/\sigma,

with :math:`P_j = P e^{A_{cl} j\,dt}` from the Riccati equation at the target,
:math:`\phi` an MLP whose output is reshaped to ``(n, nx, nx)``, input scaling
:math:`\mu, \sigma` and output scale :math:`s` computed from the data. A controller
driven by it settles exactly at the target, and the network learns a state-dependent
gain (as in SDRE), whose range is far narrower than the co-state's: in paper_1d the
co-state spans 0 to 60 on [-5, 5] while the gain spans 0.12 to 12, and the gain grows
about linearly outside the data, which is how the true one behaves.

``conn(x)`` is the torch forward pass, ``(B, nx) -> (B, n, nx)``, what training uses: one
autograd node with a written-out backward pass (``_CoNNForward``), equal to the formula above
evaluated op by op (``conn._reference``) to rounding, values and gradients.
Everything else reads the model's deployed form, ``conn.deployed()``: one immutable
:class:`~octoolbox.network.deployed.DeployedCoNN` of float64 arrays (the same parameters,
the same activation table), built once. ``conn.lam0(x)`` is the deployment path: only the
first co-state, no torch. For networks of up to ``CASADI_MAX_WEIGHTS`` weights it is one
call of a CasADi MX Function into preallocated buffers (``Function.buffer()``, as the
controller's QP step): CasADi's virtual machine costs about 1 ns per multiply-add plus one
call, where NumPy pays about 0.5 us for every array operation; larger networks use NumPy,
whose BLAS matrix-vector products win there. ``conn.lam0_batch`` is NumPy, in blocks
spread over threads. The CasADi/C and ONNX exports read the same structure.

Extrapolation. Outside the box of its training states a network's output is arbitrary;
with ``extrapolation="hold"`` (the default) the MLP is evaluated at the nearest point of
that box, so the learned gain is *held* there and the co-state keeps growing linearly with
the distance to the target, as a frozen SDRE/LQR gain would. ``"linear"`` continues the
MLP's output to first order from the box's nearest point, :math:`\phi(z_c) + J_\phi(z_c)(z -
z_c)` (a directional derivative propagated through the layers with the activation table's
slopes), so the gain keeps the slope it has at the box's edge. That is right where the true
gain keeps growing at that rate (paper_1d below its box: :math:`V'(x) \approx 2(x - x^2)`
as :math:`x \to -\infty`, a gain linear in ``x``) and wrong where it levels off (paper_1d
above its box, where :math:`V'(x) \to 1/2`: the continued gain turns negative by
``x = 20``); measured there (``python -m benchmarks.sampled``), neither it nor ``"network"``
beats ``"hold"`` on both sides, which stays the default. ``"network"`` lets the MLP
extrapolate freely (the paper's behaviour).
"""

from __future__ import annotations

import os
import pickle
import threading
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import nn
from torch.autograd.function import once_differentiable

from ..exceptions import ArtifactError, ModelMismatchError
from ..io import atomic_path, package_versions, plain
from ..problem import ControlAffineProblem
from ..serialize import problem_from_spec
from .deployed import DeployedCoNN, StateEvaluator, lookup_activation, propagate, torch_onnx_ops

__all__ = ["CoNN", "EXTRAPOLATIONS"]

#: What the network does outside the box of its training states (see the module docstring).
EXTRAPOLATIONS = ("hold", "linear", "network")


def as_buffer(value) -> torch.Tensor:
    """A float64 tensor copy of an array, list or tensor."""
    if isinstance(value, torch.Tensor):
        return value.detach().to(dtype=torch.float64, device="cpu").clone()
    return torch.tensor(np.array(value, dtype=np.float64))

FORMAT = "octoolbox.conn"
FORMAT_VERSION = 1

#: Networks with at most this many weights evaluate ``lam0`` as one CasADi call, larger
#: ones with NumPy (the crossover on a 2-core AMD EPYC lies between 64x64 and 128x128
#: hidden layers; ``python benchmarks/bench.py --only scaling`` measures it).
CASADI_MAX_WEIGHTS = 8192
#: Multiply-adds per matrix product in a block of :meth:`CoNN.lam0_batch` (128 rows of a
#: 64x64 layer): below OpenBLAS's threshold for threading the product.
BATCH_BLOCK_MACS = 2**19


def _from_problem(problem, nx: int, problem_name: str, fingerprint: str) -> tuple[str, str]:
    """``(problem_name, fingerprint)`` of a model trained for ``problem``, checked against it."""
    if not isinstance(problem, ControlAffineProblem):
        raise TypeError(f"problem: expected a ControlAffineProblem (or None), got {type(problem).__name__}")
    if problem.nx != nx:
        raise ValueError(f"problem: the model has nx = {nx}, problem {problem.name!r} has nx = {problem.nx}; "
                         "pass the problem the model is trained for")
    unbounded = problem.unbounded_fingerprint
    if fingerprint and not problem.matches(fingerprint):
        raise ValueError(f"fingerprint: expected that of problem {problem.name!r} ({unbounded[:12]}...), got "
                         f"{str(fingerprint)[:12]}...; leave it out when passing problem")
    # Unconstrained training serves every bound (the unbounded fingerprint, the default); a
    # model of constrained data passes the bounded problem's fingerprint and serves only it.
    return problem_name or problem.name, fingerprint or unbounded


def _softplus(a: torch.Tensor) -> torch.Tensor:
    """The table's softplus, ``where(a > 20, a, log(1 + exp(min(a, 20))))`` (its reading from
    elementary operators, bit for bit), in three passes over ``a`` and a maximum: ``exp(a)`` may
    overflow to inf where the threshold replaces the value anyway, and the ``where`` (two slow
    boolean passes on a CPU) runs only when some entry is above the threshold (on a GPU always:
    no host synchronisation). torch's ``Softplus`` to rounding; on a CPU, where its ``log1p`` is
    not vectorised, 2.3x faster on a 64 x 1179 float32 block in isolation."""
    h = torch.exp(a).add_(1.0).log_()
    if a.device.type != "cpu" or a.amax().item() > 20.0:
        h = torch.where(a > 20.0, a, h)
    return h


_aten = torch.ops.aten
#: Activation name -> (its torch function, its derivative ``(g, a, h) -> g act'(a)`` for
#: ``h = act(a)``): the table's activations (:data:`~octoolbox.network.deployed.ACTIVATIONS`,
#: torch's modules with default arguments) and the backward kernels autograd runs for them.
_TORCH_FORMS = {
    "softplus": (_softplus, lambda g, a, h: _aten.softplus_backward(g, a, 1.0, 20.0)),
    "tanh": (torch.tanh, lambda g, a, h: _aten.tanh_backward(g, h)),
    "relu": (torch.relu, lambda g, a, h: _aten.threshold_backward(g, h, 0.0)),
    "silu": (nn.functional.silu, lambda g, a, h: _aten.silu_backward(g, a)),
    "elu": (nn.functional.elu, lambda g, a, h: _aten.elu_backward(g, 1.0, 1.0, 1.0, False, a)),
}


class _CoNNForward(torch.autograd.Function):
    r"""The co-states of a batch and their gradient with respect to the MLP's parameters, in one
    autograd node with a written-out backward pass.

    Feature-major throughout (a column per state, ``(width, B + 1)``), the target's
    :math:`z_t` appended as the last column, so that :math:`\phi(z_t)` comes from the same
    matrix products as the batch's. With :math:`G = W_L h_{L-1}` (rows of the last layer
    reordered to ``(l, k, j)``; its bias cancels in :math:`\phi(z) - \phi(z_t)`: its gradient
    is zero), :math:`\hat\lambda_{jk} = \sum_l G_{lkj}\, s\,dx_l + \sum_l (P_{jkl} - s\,
    G_{t,lkj})\, dx_l`: ``nx`` multiply-adds over the batch and one ``(n nx, nx)`` product,
    the result component-major ``(nx, n, B)``. What it replaces, per van der Pol training step
    (64x64, 1178 windows): autograd over the formula's operations (a node and saved tensors
    each), the MLP's second pass at the target (as many operations again, for one row) and the
    gains' product as an ``einsum`` (a ``bmm`` of 1178 tiny matrices, forward and backward
    dearer than a 64x64 layer); the node takes the forward and backward pass from about 1.9 to
    1.1-1.2 ms of CPU time on this machine.
    """

    @staticmethod
    def forward(ctx, x, constants, forms, *params):
        lo, hi, mean, std, xt, Pp, s, n = constants
        act, ctx.derivative = forms
        B, nx = x.shape
        xT = x.T
        h = torch.cat([xT if lo is None else torch.clamp(xT, lo, hi), xt], 1).sub_(mean).div_(std)
        saved = [h]
        layers = len(params) // 2 - 1
        for i in range(layers):
            a = torch.addmm(params[2 * i + 1][:, None], params[2 * i], h)
            h = act(a)
            saved += [a, h]
        H = h.shape[0]
        Wp = params[-2].view(n, nx, nx, H).permute(2, 1, 0, 3).reshape(nx * nx * n, H)
        G = torch.mm(Wp, h)
        dx = xT - xt
        sdx = dx * s
        Gb = G[:, :B].view(nx, nx * n, B)
        lam = Gb[0] * sdx[0]
        for l in range(1, nx):
            lam.addcmul_(Gb[l], sdx[l])
        lam.addmm_((Pp - s * G[:, B].view(nx, nx * n)).T, dx)
        ctx.save_for_backward(sdx, Wp, *saved, *params[0:-2:2])
        ctx.dims = (nx, n, B, layers)
        return lam.view(nx, n, B)

    @staticmethod
    @once_differentiable
    def backward(ctx, g):
        nx, n, B, layers = ctx.dims
        sdx, Wp, *rest = ctx.saved_tensors
        saved, weights = rest[: 1 + 2 * layers], rest[1 + 2 * layers :]
        g = g.reshape(nx * n, B)
        gG = torch.empty((nx, nx * n, B + 1), dtype=g.dtype, device=g.device)
        torch.mul(g, sdx[:, None], out=gG[:, :, :B])
        gG[:, :, B] = torch.mm(sdx, g.T).neg_()
        gG = gG.view(nx * nx * n, B + 1)
        h = saved[-1]
        H = h.shape[0]
        grads = [torch.mm(gG, h.T).view(nx, nx, n, H).permute(2, 1, 0, 3).reshape(n * nx * nx, H)]
        gh = torch.mm(Wp.T, gG)
        for i in reversed(range(layers)):
            ga = ctx.derivative(gh, saved[2 * i + 1], saved[2 * i + 2])
            grads += [ga.sum(1), torch.mm(ga, saved[2 * i].T)]
            if i:
                gh = torch.mm(weights[i].T, ga)
        return (None, None, None, *reversed(grads), Wp.new_zeros(Wp.shape[0]))


class CoNN(nn.Module):
    """Co-state network for one problem (see the module docstring for the structure).

    Parameters
    ----------
    nx : int
        State dimension.
    n : int
        Number of predicted co-states (the paper: 11).
    dt : float
        Grid step between predicted co-states.
    x_target : array, shape (nx,)
    P_lqr : array, shape (n, nx, nx)
        ``P expm(A_cl j dt)``, the LQR co-state gains at the target.
    x_mean, x_std : array, shape (nx,)
        Input scaling.
    out_scale : float
        Scale of the learned gain correction.
    hidden : sequence of int
        Hidden layer widths.
    activation : str
        One of ``"softplus"``, ``"tanh"``, ``"relu"``, ``"silu"``, ``"elu"``.
    lqr_prior : bool
        Use ``P_lqr`` as the gain at the target; with ``False`` the gain at the target is
        learned too (it is still exactly zero co-state at the target).
    x_low, x_high : array, shape (nx,), optional
        Box of the training states (default: unbounded).
    extrapolation : str
        ``"hold"`` (evaluate the MLP at the nearest point of the box), ``"linear"`` (the MLP
        continued to first order from that point) or ``"network"`` (the MLP anywhere); see the
        module docstring.
    problem_name, fingerprint : str
        The problem the model is for; loading checks them. Default: from ``problem``.
    meta : dict
        Free-form metadata stored with the model (training settings, history).
    problem : ControlAffineProblem, optional
        The problem as given to training (bounds included); :meth:`save` stores it and
        :meth:`load` rebuilds it, as :attr:`problem`. ``problem_name`` defaults to its name
        and ``fingerprint`` to its ``unbounded_fingerprint`` (a model does not depend on
        the input bounds); a ``fingerprint`` given with it must be its fingerprint or its
        unbounded fingerprint, and the model stores the latter.

    Raises
    ------
    ValueError
        An unknown ``activation`` or ``extrapolation``, non-positive ``n``, ``nx`` or layer
        widths, or a ``problem`` of another state dimension or another ``fingerprint``.
    TypeError
        ``problem`` is not a ControlAffineProblem.
    """

    def __init__(self, nx: int, n: int, *, dt: float, x_target, P_lqr, x_mean, x_std, out_scale: float,
                 hidden: Sequence[int] = (64, 64), activation: str = "softplus", lqr_prior: bool = True,
                 x_low=None, x_high=None, extrapolation: str = "hold",
                 problem_name: str = "", fingerprint: str = "", meta: dict | None = None,
                 problem: ControlAffineProblem | None = None):
        super().__init__()
        act = lookup_activation(activation)
        if n < 1 or nx < 1:
            raise ValueError(f"n, nx: expected positive integers, got n = {n}, nx = {nx}")
        hidden = tuple(int(h) for h in hidden)
        if not hidden or min(hidden) < 1:
            raise ValueError(f"hidden: expected one or more positive layer widths, got {hidden}")
        if extrapolation not in EXTRAPOLATIONS:
            raise ValueError(f"extrapolation: expected one of {', '.join(map(repr, EXTRAPOLATIONS))}, got "
                             f"{extrapolation!r}")
        self.extrapolation = extrapolation
        self.nx, self.n, self.dt = int(nx), int(n), float(dt)
        self.hidden, self.activation, self.lqr_prior = hidden, activation, bool(lqr_prior)
        if problem is not None:
            problem_name, fingerprint = _from_problem(problem, int(nx), problem_name, fingerprint)
        self._problem = problem
        self.problem_name, self.fingerprint = problem_name, fingerprint
        self.meta = dict(meta or {})
        self.register_buffer("x_target", as_buffer(x_target).reshape(nx))
        self.register_buffer("x_mean", as_buffer(x_mean).reshape(nx))
        self.register_buffer("x_std", as_buffer(x_std).reshape(nx))
        P = as_buffer(P_lqr).reshape(n, nx, nx)
        self.register_buffer("P_lqr", P if lqr_prior else torch.zeros_like(P))
        self.register_buffer("out_scale", as_buffer(out_scale).reshape(()))
        low = np.full(nx, -np.inf) if x_low is None else np.asarray(x_low, dtype=np.float64)
        high = np.full(nx, np.inf) if x_high is None else np.asarray(x_high, dtype=np.float64)
        self.register_buffer("x_low", as_buffer(low).reshape(nx))
        self.register_buffer("x_high", as_buffer(high).reshape(nx))
        layers: list[nn.Module] = []
        width = nx
        for h in hidden:
            layers += [nn.Linear(width, h), act.torch_module()]
            width = h
        layers.append(nn.Linear(width, n * nx * nx))
        self.mlp = nn.Sequential(*layers).to(torch.float64)
        self._structure: DeployedCoNN | None = None  # deployed(), built on first use
        self._deployed: StateEvaluator | None = None  # lam0's buffers, built on first use

    @property
    def problem(self) -> ControlAffineProblem | None:
        """The problem this model was trained for, as given to training (None if not recorded)."""
        return self._problem

    # ---------------------------------------------------------------- torch
    def _clamp(self, x: torch.Tensor) -> torch.Tensor:
        if self.extrapolation != "network":
            return torch.maximum(torch.minimum(x, self.x_high), self.x_low)
        return x

    def _outside(self, x: torch.Tensor) -> bool:
        """Whether a state of ``x`` lies outside the training box where that matters ("linear")."""
        return self.extrapolation == "linear" and bool(((x < self.x_low) | (x > self.x_high)).any())

    def gains(self, x: torch.Tensor) -> torch.Tensor:
        """State-dependent gains ``M_j(x)``, shape (B, n, nx, nx)."""
        clipped = self._clamp(x)
        z = (clipped - self.x_mean) / self.x_std
        zt = ((self.x_target - self.x_mean) / self.x_std).unsqueeze(0)
        raw = self.mlp(z) - self.mlp(zt)
        if self._outside(x):  # the MLP continued to first order: + J(z_c) (z - z_c), the table's slopes
            linears = [m for m in self.mlp if isinstance(m, nn.Linear)]
            layers = [(m.weight, m.bias) for m in linears[:-1]]
            matmul = lambda W, h: h @ W.T  # noqa: E731 (rows are states)
            t = propagate(layers, lookup_activation(self.activation), z, (x - clipped) / self.x_std,
                          torch_onnx_ops(), matmul)[1]
            raw = raw + t @ linears[-1].weight.T
        return self.P_lqr + self.out_scale * raw.reshape(-1, self.n, self.nx, self.nx)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Predicted co-states ``lam_hat[0..n-1]``, shape (B, n, nx), for states ``x`` (B, nx).

        One autograd node (``_CoNNForward``): the returned tensor is a ``(B, n, nx)`` view of a
        component-major ``(nx, n, B)`` one (what the loss reads, without a copy). Equal to the
        formula evaluated op by op (``_reference``) to rounding, values and gradients (the
        last layer's bias, which cancels, gets a zero gradient); a state that requires a
        gradient (differentiating with respect to ``x``) takes ``_reference``. The node's
        backward pass cannot be differentiated again (``once_differentiable``).
        """
        forms = _TORCH_FORMS.get(self.activation)
        if x.requires_grad or forms is None or self._outside(x):  # every activation of the table has its forms
            return self._reference(x)
        linears = [m for m in self.mlp if isinstance(m, nn.Linear)]
        params = [p for m in linears for p in (m.weight, m.bias)]
        nx, n = self.nx, self.n
        hold = self.extrapolation != "network"  # "linear" inside the box: the held form
        constants = (self.x_low[:, None] if hold else None, self.x_high[:, None] if hold else None,
                     self.x_mean[:, None], self.x_std[:, None], self.x_target[:, None],
                     self.P_lqr.permute(2, 1, 0).reshape(nx, nx * n), self.out_scale, n)
        return _CoNNForward.apply(x, constants, forms, *params).permute(2, 1, 0)

    def _reference(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` written plainly (the MLP at ``z`` and at ``z_t``, the gains, their
        product with ``x - x_t``), differentiated by autograd op by op."""
        dx = x - self.x_target
        return torch.einsum("bjkl,bl->bjk", self.gains(x), dx)

    def train(self, mode: bool = True):  # any training invalidates the deployed form
        self._structure = None
        self._deployed = None
        return super().train(mode)

    def __getstate__(self):  # the deployed form holds CasADi buffers: rebuilt on first use
        state = dict(super().__getstate__())
        state["_structure"] = None
        state["_deployed"] = None
        return state

    # ----------------------------------------------------- deployment path
    def deployed(self) -> DeployedCoNN:
        """The float64 deployed form of this model (built once; :meth:`train` discards it).

        Every evaluation outside torch (:meth:`lam0`, :meth:`lam0_batch`, the CasADi, C and
        ONNX exports) reads this one structure; see :mod:`octoolbox.network.deployed`.
        """
        if self._structure is None:
            linears = [m for m in self.mlp if isinstance(m, nn.Linear)]
            with torch.no_grad():
                zt = ((self.x_target - self.x_mean) / self.x_std).unsqueeze(0)
                c0 = self.mlp(zt)[0]
            cpu = lambda t: t.detach().cpu().double().numpy()  # noqa: E731
            if self.extrapolation != "network":
                lo, hi = cpu(self.x_low), cpu(self.x_high)
            else:
                lo, hi = np.full(self.nx, -np.inf), np.full(self.nx, np.inf)
            self._structure = DeployedCoNN(
                self.nx, self.n, self.activation, tuple(cpu(m.weight) for m in linears),
                tuple(cpu(m.bias) for m in linears), cpu(self.x_target), cpu(self.x_mean), cpu(self.x_std),
                float(self.out_scale), cpu(self.P_lqr), cpu(c0), lo, hi, linear=self.extrapolation == "linear",
            )
        return self._structure

    def _deploy(self) -> StateEvaluator:
        if self._deployed is None:
            first = self.deployed().head(1)
            self._deployed = StateEvaluator(first, casadi=first.n_weights <= CASADI_MAX_WEIGHTS)
        return self._deployed

    def lam0(self, x) -> np.ndarray:
        """First predicted co-state ``lam_hat[0]`` for one state, float64, without torch.

        Equal to ``conn(x)[0, 0]`` up to rounding. Networks of up to ``CASADI_MAX_WEIGHTS``
        weights evaluate one CasADi MX Function, larger ones NumPy, both into buffers
        preallocated on the first call; calls from a thread other than the first caller's
        take an allocating NumPy path, so concurrent calls are safe.

        Parameters
        ----------
        x : array, shape (nx,)

        Returns
        -------
        ndarray, shape (nx,)
            A new array.
        """
        evaluator = self._deployed or self._deploy()
        if threading.get_ident() != evaluator.owner:
            return evaluator.numpy(x)
        evaluator.x[:] = x
        evaluator.run()
        return evaluator.out.copy()

    def lam0_batch(self, X, *, threads: int | None = None) -> np.ndarray:
        """``lam_hat[0]`` for many states: (B, nx) -> (B, nx), float64 NumPy.

        Evaluated in blocks of states small enough that each matrix product stays on one BLAS
        thread (at most ``BATCH_BLOCK_MACS`` multiply-adds: OpenBLAS threads small products,
        which costs more than it gains and collapses on a busy machine), the activations in
        place, the blocks spread over ``threads`` Python threads (NumPy releases the GIL
        inside each operation).

        Parameters
        ----------
        X : array, shape (B, nx)
        threads : int, optional
            Threads to spread the blocks over; default: the number of CPUs, for batches of
            at least 8 blocks per thread, else 1. The result does not depend on it.
        """
        return self.deployed().head(1).numpy.batch(X, threads=threads, block_macs=BATCH_BLOCK_MACS)

    def predict(self, x) -> np.ndarray:
        """All ``n`` predicted co-states for states ``x`` (B, nx) or (nx,), as NumPy."""
        x = np.asarray(x, dtype=np.float64)
        single = x.ndim == 1
        with torch.no_grad():
            out = self(torch.as_tensor(x.reshape(-1, self.nx), device=self.x_target.device)).cpu().numpy()
        return out[0] if single else out

    # ------------------------------------------------------------- storage
    def config(self) -> dict:
        """Constructor arguments (plain Python values) that rebuild this model."""
        return {
            "nx": self.nx, "n": self.n, "dt": self.dt, "hidden": list(self.hidden), "activation": self.activation,
            "lqr_prior": self.lqr_prior, "extrapolation": self.extrapolation,
            "problem_name": self.problem_name, "fingerprint": self.fingerprint,
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Write the model atomically (:func:`octoolbox.io.atomic_path`); returns the path.

        The file holds plain data only (tensors, numbers, strings, lists, dicts; the problem
        as its spec, see :mod:`octoolbox.serialize`), so loading it runs no code.
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "config": self.config(),
            "meta": plain(self.meta),
            "problem": None if self._problem is None else self._problem.to_spec(),
            "versions": package_versions(),
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
        }
        with atomic_path(path) as tmp:
            torch.save(payload, tmp)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, problem=None) -> "CoNN":
        """Load a model saved by :meth:`save`.

        Parameters
        ----------
        path : str or Path
        problem : ControlAffineProblem, optional
            If given, the model must have been trained for it (same fingerprint, bounds aside).

        Returns
        -------
        CoNN
            In evaluation mode; its :attr:`problem` is the stored problem, rebuilt (None for
            a file that has none).

        Raises
        ------
        ArtifactError
            Missing, truncated or corrupted file, a damaged one (an entry missing, entries
            that do not fit together, a stored problem that is not the model's), another
            format or format version, or a file holding objects other than plain data (which
            is refused unread: unpickling them could run code).
        ModelMismatchError
            The model was trained for another problem.
        """
        path = Path(path)
        if not path.is_file():
            raise ArtifactError(f"model file {str(path)!r} does not exist; train one with octoolbox.train_conn and save it")
        try:
            with warnings.catch_warnings():  # torch warns about damaged pickles before it fails on them
                warnings.simplefilter("ignore")
                payload = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises many types for damaged files
            # weights_only refuses a pickle that names a callable (a GLOBAL other than tensor
            # types) before calling anything: such a file is built to run code, not damaged.
            named = [line.strip() for line in str(exc).splitlines() if "GLOBAL" in line]
            if isinstance(exc, pickle.UnpicklingError) and named:
                raise ArtifactError(
                    f"model file {str(path)!r} holds objects other than plain data (tensors, numbers, strings, "
                    f"lists, dicts): {named[0]} It is refused unread, since unpickling it could run code; "
                    "CoNN.save never writes such objects: save the model again, from a trusted source"
                ) from None
            detail = _first_line(str(exc))
            raise ArtifactError(
                f"model file {str(path)!r} is truncated or corrupted ({type(exc).__name__}: {detail}); "
                "save the model again"
            ) from None
        if not isinstance(payload, dict) or payload.get("format") != FORMAT:
            raise ArtifactError(f"model file {str(path)!r} is not an octoolbox CoNN file (format {payload.get('format') if isinstance(payload, dict) else type(payload).__name__!r})")
        if payload.get("format_version") != FORMAT_VERSION:
            raise ArtifactError(
                f"model file {str(path)!r} has format version {payload.get('format_version')}, this octoolbox reads "
                f"version {FORMAT_VERSION}; re-train or re-save it with a matching octoolbox"
            )
        try:
            config, state = payload["config"], payload["state_dict"]
            fingerprint, trained_for = str(config["fingerprint"]), config["problem_name"]
        except (KeyError, TypeError) as exc:
            raise ArtifactError(
                f"model file {str(path)!r} is damaged: it lacks the entry {exc}; save the model again"
            ) from None
        if problem is not None and not problem.matches(fingerprint):
            raise ModelMismatchError(
                f"model file {str(path)!r} was trained for problem {trained_for!r} "
                f"(fingerprint {fingerprint[:12]}), not for {problem.name!r} (fingerprint "
                f"{problem.unbounded_fingerprint[:12]}); load the model trained for this problem or train a new one"
            )
        trained_on = None
        if payload.get("problem") is not None:  # files written before models carried their problem have none
            trained_on = problem_from_spec(payload["problem"], source=f"model file {str(path)!r}")
            if not trained_on.matches(fingerprint):
                raise ArtifactError(
                    f"model file {str(path)!r} is damaged: its stored problem {trained_on.name!r} has the unbounded "
                    f"fingerprint {trained_on.unbounded_fingerprint[:12]}..., the model's is {fingerprint[:12]}...; "
                    "save the model again"
                )
        try:  # a file of the right format whose entries do not fit together
            model = cls(
                config["nx"], config["n"], dt=config["dt"], x_target=state["x_target"], P_lqr=state["P_lqr"],
                x_mean=state["x_mean"], x_std=state["x_std"], out_scale=float(state["out_scale"]),
                hidden=config["hidden"], activation=config["activation"], lqr_prior=config["lqr_prior"],
                x_low=state["x_low"], x_high=state["x_high"], extrapolation=config["extrapolation"],
                problem_name=trained_for, fingerprint=fingerprint, meta=payload.get("meta"), problem=trained_on,
            )
            model.load_state_dict(state)
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            detail = " ".join(str(exc).split())[:200] or type(exc).__name__  # one line
            raise ArtifactError(
                f"model file {str(path)!r} is damaged: its entries do not fit together ({type(exc).__name__}: "
                f"{detail}); save the model again"
            ) from None
        model.eval()
        return model

    def __repr__(self) -> str:
        return (f"CoNN(problem={self.problem_name!r}, nx={self.nx}, n={self.n}, hidden={list(self.hidden)}, "
                f"activation={self.activation!r}, lqr_prior={self.lqr_prior}, extrapolation={self.extrapolation!r})")


def _first_line(text: str) -> str:
    return text.split(". ")[0].splitlines()[0] if text.strip() else ""

