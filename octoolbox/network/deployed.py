r"""The deployed form of a co-state network: one immutable structure, read four ways.

A trained :class:`~octoolbox.CoNN` is, for deployment, the float64 arrays of

.. math:: \hat\lambda_j(x) = \bigl(P_j + s\,[\,\phi(z) - c_0\,]_j\bigr)\,(x - x_t),
          \qquad z = (\mathrm{clip}(x, x_{lo}, x_{hi}) - \mu)/\sigma,
          \qquad c_0 = \phi(z_t),

held by :class:`DeployedCoNN` (``conn.deployed()``). Every evaluation outside torch reads
that one structure:

* :class:`NumpyCoNN` (``deployed.numpy``): one NumPy kernel on preallocated buffers, for one
  state (``conn.lam0`` of large networks, and of threads other than the first caller's) or
  for blocks of a batch (states as columns) spread over threads (``conn.lam0_batch``);
* :func:`casadi_costates`: the co-states as a CasADi expression of an ``SX`` or ``MX``
  symbol, which both the ``MX`` Function of ``conn.lam0`` (small networks, see
  :class:`StateEvaluator`) and the exported controller
  (:func:`~octoolbox.export.controller_function`) are built from;
* the ONNX export (:mod:`octoolbox.export.onnx_export`).

The activations live in one table, :data:`ACTIVATIONS`: each :class:`Activation` is written
once as a formula over a backend's primitive operations (:data:`NUMPY_OPS`,
:data:`CASADI_OPS`, :func:`torch_onnx_ops`) and has its torch module (what training uses,
the reference) and an in-place NumPy form. Softplus is torch's ``Softplus(beta=1,
threshold=20)`` everywhere: :math:`a` above 20, :math:`\log(1 + e^{a})` below.

This module imports neither torch nor a CoNN: a deployed network needs NumPy and CasADi only.
"""

from __future__ import annotations

import functools
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import casadi as ca
import numpy as np

__all__ = ["ACTIVATIONS", "CASADI_OPS", "NUMPY_OPS", "Activation", "DeployedCoNN", "NumpyCoNN", "Ops",
           "StateEvaluator", "casadi_clip", "casadi_costates", "lookup_activation", "propagate", "torch_onnx_ops"]


# ------------------------------------------------------------------ activations
class Ops(NamedTuple):
    """The primitive element-wise operations an activation formula is written with."""

    where: Callable
    exp: Callable
    log1p: Callable
    expm1: Callable
    tanh: Callable
    minimum: Callable
    maximum: Callable


#: NumPy's primitives.
NUMPY_OPS = Ops(np.where, np.exp, np.log1p, np.expm1, np.tanh, np.minimum, np.maximum)
#: CasADi's primitives (``SX``, ``MX`` and ``DM`` alike).
CASADI_OPS = Ops(ca.if_else, ca.exp, ca.log1p, ca.expm1, ca.tanh, ca.fmin, ca.fmax)


@functools.cache
def torch_onnx_ops() -> Ops:
    """torch's primitives restricted to elementary ONNX operators (ONNX has no ``Log1p`` or
    ``Expm1``, and onnxruntime no float64 ``Softplus``); imports torch."""
    import torch

    return Ops(torch.where, torch.exp, lambda a: torch.log(1.0 + a), lambda a: torch.exp(a) - 1.0, torch.tanh,
               lambda a, c: torch.clamp(a, max=c), lambda a, c: torch.clamp(a, min=c))


def _softplus(a, ops: Ops):  # torch.nn.Softplus(beta=1, threshold=20)
    return ops.where(a > 20.0, a, ops.log1p(ops.exp(ops.minimum(a, 20.0))))


def _softplus_inplace(a: np.ndarray) -> np.ndarray:
    big = None
    if a.max(initial=-np.inf) > 20.0:  # rare; torch passes these inputs through unchanged
        big = a > 20.0
        keep = a[big]
        np.minimum(a, 20.0, out=a)
    np.exp(a, out=a)
    np.log1p(a, out=a)
    if big is not None:
        a[big] = keep
    return a


def _elu_inplace(a: np.ndarray) -> np.ndarray:
    neg = a < 0
    a[neg] = np.expm1(a[neg])
    return a


@dataclass(frozen=True)
class Activation:
    """One activation function in every form the network is evaluated in.

    Attributes
    ----------
    name : str
    torch_name : str
        Its module in ``torch.nn`` (default arguments), which training uses.
    formula : callable
        ``formula(a, ops)``: the function written once over the primitives ``ops``
        (an :class:`Ops`); :meth:`numpy`, :meth:`casadi` and :meth:`onnx` apply it.
    numpy_inplace : callable
        The same on a float64 array, overwriting and returning it.
    slope : callable
        ``slope(a, h, ops)``: its derivative at ``a``, given ``h`` its value there, over the
        same primitives (what ``extrapolation="linear"`` propagates a direction with).
    """

    name: str
    torch_name: str
    formula: Callable[[Any, Ops], Any]
    numpy_inplace: Callable[[np.ndarray], np.ndarray]
    slope: Callable[[Any, Any, Ops], Any]

    def torch_module(self):
        """A new ``torch.nn`` module of this activation (imports torch)."""
        from torch import nn

        return getattr(nn, self.torch_name)()

    def numpy(self, a):
        """The activation of a NumPy array (a new array)."""
        return self.formula(a, NUMPY_OPS)

    def casadi(self, a):
        """The activation of a CasADi expression, element-wise."""
        return self.formula(a, CASADI_OPS)

    def onnx(self, a):
        """The activation of a torch tensor from elementary ONNX operators."""
        return self.formula(a, torch_onnx_ops())


def _silu_slope(a, h, ops):  # d/da a sigma(a) = sigma + a sigma (1 - sigma) = sigma + h (1 - sigma)
    sigma = 1.0 / (1.0 + ops.exp(-a))
    return sigma + h * (1.0 - sigma)


#: Activation name -> :class:`Activation`: the one table every evaluation of a CoNN reads.
ACTIVATIONS: dict[str, Activation] = {a.name: a for a in (
    # softplus' = sigmoid = 1 - exp(-softplus) (above the threshold, where h = a: 1 - exp(-a))
    Activation("softplus", "Softplus", _softplus, _softplus_inplace, lambda a, h, ops: -ops.expm1(-h)),
    Activation("tanh", "Tanh", lambda a, ops: ops.tanh(a), lambda a: np.tanh(a, out=a), lambda a, h, ops: 1.0 - h * h),
    Activation("relu", "ReLU", lambda a, ops: ops.maximum(a, 0.0), lambda a: np.maximum(a, 0.0, out=a),
               lambda a, h, ops: ops.where(a > 0.0, 1.0 + 0.0 * a, 0.0 * a)),
    Activation("silu", "SiLU", lambda a, ops: a / (1.0 + ops.exp(-a)), lambda a: np.divide(a, 1.0 + np.exp(-a), out=a),
               _silu_slope),
    Activation("elu", "ELU", lambda a, ops: ops.where(a > 0.0, a, ops.expm1(ops.minimum(a, 0.0))), _elu_inplace,
               lambda a, h, ops: ops.where(a > 0.0, 1.0 + 0.0 * a, h + 1.0)),
)}


def propagate(layers, activation: Activation, h, t, ops: Ops, matmul: Callable):
    """The hidden layers of an MLP, written once for every reader: ``layers`` pairs ``(W, b)``
    applied as ``act(matmul(W, h) + b)``; with a direction ``t`` (None: none) also the
    directional derivative along it, ``act'(a) * matmul(W, t)`` layer by layer (forward
    mode). Returns ``(h, t)`` after the last hidden layer."""
    for W, b in layers:
        a = matmul(W, h) + b
        h = activation.formula(a, ops)
        if t is not None:
            t = activation.slope(a, h, ops) * matmul(W, t)
    return h, t


def lookup_activation(name: str) -> Activation:
    """The table entry of ``name``; ``ValueError`` naming the known ones otherwise."""
    try:
        return ACTIVATIONS[name]
    except (KeyError, TypeError):
        raise ValueError(f"activation: expected one of {sorted(ACTIVATIONS)}, got {name!r}") from None


# -------------------------------------------------------------------- structure
def _frozen(value, shape=None, name: str = "array") -> np.ndarray:
    """A read-only float64 copy of ``value`` (reshaped to ``shape``) whose data starts on a
    64-byte boundary: BLAS's gemv runs measurably slower on a matrix only 16-byte aligned."""
    value = np.asarray(value, dtype=np.float64)
    shape = value.shape if shape is None else tuple(shape)
    size = int(np.prod(shape))
    if value.size != size:
        raise ValueError(f"{name}: expected {size} entries (shape {shape}), got shape {value.shape}")
    raw = np.empty(size + 8)
    start = (-raw.ctypes.data % 64) // 8
    out = raw[start : start + size].reshape(shape)
    out[...] = value.reshape(shape)
    out.flags.writeable = False
    return out


@dataclass(frozen=True, eq=False)
class DeployedCoNN:
    r"""The float64 arrays of a CoNN's co-state formula (see the module docstring).

    Built by ``conn.deployed()``; immutable (its arrays are read-only). It may hold all
    ``n`` co-states or, from :meth:`head`, the first few.

    Attributes
    ----------
    nx : int
        State dimension.
    n : int
        Number of co-states held.
    activation : str
        A key of :data:`ACTIVATIONS`.
    weights, biases : tuple of ndarray
        The MLP's layers, ``weights[i]`` of shape (out, in); the last layer has
        ``n * nx * nx`` rows, the gain of co-state ``j`` row by row (``M_j[k, l]`` at
        ``j * nx * nx + k * nx + l``).
    x_target, x_mean, x_std : ndarray, shape (nx,)
        Target and input scaling.
    out_scale : float
        Scale ``s`` of the learned gain correction.
    P : ndarray, shape (n, nx, nx)
        The gains at the target: the LQR gains ``P expm(A_cl j dt)`` (zero without the
        LQR prior).
    c0 : ndarray, shape (n * nx * nx,)
        The MLP's output at the target, ``phi(z_t)``.
    lo, hi : ndarray, shape (nx,)
        The box the MLP's input is clamped to: the training box for
        ``extrapolation="hold"`` and ``"linear"``, infinite for ``"network"``.
    linear : bool
        ``extrapolation="linear"``: outside the box the MLP's output is continued to first
        order from the box's nearest point, :math:`\phi(z_c) + J_\phi(z_c)(z - z_c)`
        (the direction through the layers by :func:`propagate`), instead of held at :math:`\phi(z_c)`.
    """

    nx: int
    n: int
    activation: str
    weights: tuple
    biases: tuple
    x_target: np.ndarray
    x_mean: np.ndarray
    x_std: np.ndarray
    out_scale: float
    P: np.ndarray
    c0: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    linear: bool = False

    def __post_init__(self):
        nx, n = int(self.nx), int(self.n)
        lookup_activation(self.activation)
        if len(self.weights) != len(self.biases) or not self.weights:
            raise ValueError(f"weights, biases: expected as many layers of each (at least one), got "
                             f"{len(self.weights)} and {len(self.biases)}")
        weights = tuple(_frozen(W, name=f"weights[{i}]") for i, W in enumerate(self.weights))
        biases = tuple(_frozen(b, name=f"biases[{i}]").reshape(-1) for i, b in enumerate(self.biases))
        width = nx
        for i, (W, b) in enumerate(zip(weights, biases)):
            rows = n * nx * nx if i == len(weights) - 1 else W.shape[0]
            if W.shape != (rows, width) or b.shape != (rows,):
                raise ValueError(f"weights[{i}], biases[{i}]: expected shapes ({rows}, {width}) and ({rows},), "
                                 f"got {W.shape} and {b.shape}")
            width = W.shape[0]
        fields = {"nx": nx, "n": n, "weights": weights, "biases": biases, "out_scale": float(self.out_scale),
                  "linear": bool(self.linear),
                  "P": _frozen(self.P, (n, nx, nx), "P"), "c0": _frozen(self.c0, (n * nx * nx,), "c0")}
        for name in ("x_target", "x_mean", "x_std", "lo", "hi"):
            fields[name] = _frozen(getattr(self, name), (nx,), name)
        for name, value in fields.items():
            object.__setattr__(self, name, value)

    @property
    def n_weights(self) -> int:
        """Number of weights (matrix entries, biases aside)."""
        return sum(W.size for W in self.weights)

    @functools.cached_property
    def last_bias(self) -> np.ndarray:
        """``biases[-1] - c0``: the last layer's bias with the output at the target removed."""
        return _frozen(self.biases[-1] - self.c0)

    def head(self, m: int) -> "DeployedCoNN":
        """The structure of the first ``m`` co-states only (``head(1)`` for ``lam_hat[0]``)."""
        m = int(m)
        if not 1 <= m <= self.n:
            raise ValueError(f"m: expected 1 <= m <= n = {self.n}, got {m}")
        if m == self.n:
            return self
        heads = self.__dict__.setdefault("_heads", {})  # built once per m (the structure is immutable)
        if m not in heads:
            k = m * self.nx * self.nx
            heads[m] = DeployedCoNN(self.nx, m, self.activation, self.weights[:-1] + (self.weights[-1][:k],),
                                    self.biases[:-1] + (self.biases[-1][:k],), self.x_target, self.x_mean,
                                    self.x_std, self.out_scale, self.P[:m], self.c0[:k], self.lo, self.hi, self.linear)
        return heads[m]

    @functools.cached_property
    def numpy(self) -> "NumpyCoNN":
        """The NumPy reader of this structure (built once)."""
        return NumpyCoNN(self)


# ----------------------------------------------------------------- NumPy reader
class NumpyCoNN:
    """NumPy evaluation of a :class:`DeployedCoNN`: one kernel for one state or a block of states.

    ``reader(x)`` gives the ``n * nx`` co-states of one state (``lam_hat[j][k]`` at
    ``j * nx + k``) in a new array; :meth:`batch` those of many states; :meth:`evaluate`
    is the kernel on caller-owned work arrays (:meth:`buffers`) and allocates nothing
    beyond the activation's masks (softplus: only above its threshold; elu). A block holds
    its states as columns, so that every layer is ``W @ h`` on ``W``'s rows for one state
    (BLAS gemv) and for a block (gemm) alike.
    """

    def __init__(self, deployed: DeployedCoNN):
        d = self.deployed = deployed
        self.nx, self.width = d.nx, d.n * d.nx  # co-states flattened
        biases = d.biases[:-1] + (d.last_bias,)
        self.largest = max(W.size for W in d.weights)

        act = ACTIVATIONS[d.activation].numpy_inplace

        def constants(shape):  # vectors as (size,) for one state, (size, 1) columns for a block
            return (*(v.reshape(shape(v.size)) for v in (d.lo, d.hi, d.x_mean, d.x_std, d.x_target)),
                    tuple((W, b.reshape(shape(b.size))) for W, b in zip(d.weights[:-1], biases[:-1])),
                    d.weights[-1], biases[-1].reshape(shape(biases[-1].size)), d.out_scale,
                    d.P.reshape(shape(d.P.size)), act)

        self._const = (constants(lambda k: (k, 1)), constants(lambda k: (k,)))  # indexed by "one state"
        self._activation = ACTIVATIONS[d.activation]
        self._hidden_sizes = tuple(W.shape[0] for W in d.weights[:-1])

    def buffers(self, columns: int | None = None) -> tuple:
        """Work arrays of :meth:`evaluate` for one state (``columns=None``) or a block of
        ``columns`` states: ``(z, dx, hidden, g, G)``, ``hidden`` one array per hidden layer,
        ``G`` a view of ``g`` with the gains as matrices."""
        tail = () if columns is None else (columns,)
        hidden = tuple(np.empty((size,) + tail) for size in self._hidden_sizes)
        g = np.empty((self.width * self.nx,) + tail)
        G = g.reshape((self.width, self.nx) + tail)
        return np.empty((self.nx,) + tail), np.empty((self.nx,) + tail), hidden, g, G

    def evaluate(self, x: np.ndarray, out: np.ndarray, work: tuple) -> None:
        """The co-states of ``x`` into ``out``: one state, (nx,) -> (n nx,), or a block of
        states as columns, (nx, b) -> (n nx, b); ``work`` from :meth:`buffers`."""
        z, dx, hidden, g, G = work
        single = x.ndim == 1
        lo, hi, mean, std, xt, layers, last, last_bias, scale, P, act = self._const[single]
        np.maximum(x, lo, out=z)
        np.minimum(z, hi, out=z)
        t = (x - z) / std if self.deployed.linear and not np.array_equal(x, z) else None  # outside the box
        z -= mean
        z /= std
        if t is not None:  # the first-order continuation: layers and direction together (rare: allocates)
            h, t = propagate(layers, self._activation, z, t, NUMPY_OPS, np.dot)
            h += t
        else:
            h = z
            for (W, b), a in zip(layers, hidden):
                np.dot(W, h, out=a)
                a += b
                h = act(a)
        np.dot(last, h, out=g)
        g += last_bias
        g *= scale
        g += P
        np.subtract(x, xt, out=dx)
        if single:
            np.dot(G, dx, out=out)
        elif self.nx == 1:
            np.multiply(g, dx, out=out)
        else:
            np.einsum("klb,lb->kb", G, dx, out=out)

    def __call__(self, x) -> np.ndarray:
        """The co-states of one state ``x`` (nx,), shape (n * nx,), in a new array."""
        x = np.asarray(x, dtype=np.float64).reshape(self.nx)
        out = np.empty(self.width)
        self.evaluate(x, out, self.buffers())
        return out

    def batch(self, X, *, threads: int | None = None, block_macs: int) -> np.ndarray:
        """The co-states of many states: (B, nx) -> (B, n * nx).

        Blocks of at most ``block_macs`` multiply-adds per matrix product (clipped to
        16..1024 states) keep each product on one BLAS thread; the blocks are spread over
        ``threads`` Python threads (default: the CPUs, for at least 8 blocks per thread).
        """
        X = np.asarray(X, dtype=np.float64).reshape(-1, self.nx)
        B = X.shape[0]
        out = np.empty((B, self.width))
        size = int(np.clip(block_macs // self.largest, 16, 1024))
        starts = range(0, B, size)
        if threads is None:
            threads = min(os.cpu_count() or 1, len(starts) // 8)
        threads = max(1, min(int(threads), len(starts)))

        def work(first: int) -> None:
            buffers = self.buffers(size)
            block = np.empty((self.width, size))
            for start in starts[first::threads]:
                b = min(size, B - start)
                if b < size:  # the last block: BLAS writes only into contiguous arrays
                    buffers, block = self.buffers(b), np.empty((self.width, b))
                self.evaluate(X[start : start + b].T, block, buffers)
                out[start : start + b] = block.T

        if threads == 1:
            work(0)
        else:
            with ThreadPoolExecutor(max_workers=threads) as pool:
                list(pool.map(work, range(threads)))
        return out


# ---------------------------------------------------------------- CasADi reader
def casadi_clip(v, lower: np.ndarray, upper: np.ndarray):
    """``v`` (SX or MX column) clipped entry-wise into ``[lower, upper]``; infinite bounds
    give no operation (no infinite constants in generated C code)."""
    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    if np.isfinite(lower).all() and np.isfinite(upper).all():
        return ca.fmin(ca.fmax(v, ca.DM(lower)), ca.DM(upper))
    if not (np.isfinite(lower).any() or np.isfinite(upper).any()):
        return v
    out = []
    for i in range(v.shape[0]):
        vi = v[i]
        if np.isfinite(lower[i]):
            vi = ca.fmax(vi, float(lower[i]))
        if np.isfinite(upper[i]):
            vi = ca.fmin(vi, float(upper[i]))
        out.append(vi)
    return ca.vertcat(*out)


def casadi_costates(deployed: DeployedCoNN, x):
    """The co-states as a CasADi expression of the symbol ``x`` (SX or MX, nx x 1).

    Returns
    -------
    SX or MX, shape (nx, n)
        Column ``j`` is ``lam_hat[j](x)``; for ``deployed.head(1)`` the column ``lam_hat[0]``.
    """
    d = deployed
    clipped = casadi_clip(x, d.lo, d.hi)
    h = (clipped - ca.DM(d.x_mean)) / ca.DM(d.x_std)
    t = (x - clipped) / ca.DM(d.x_std) if d.linear else None
    layers = [(ca.DM(W), ca.DM(b)) for W, b in zip(d.weights[:-1], d.biases[:-1])]
    h, t = propagate(layers, ACTIVATIONS[d.activation], h, t, CASADI_OPS, ca.mtimes)
    out = ca.mtimes(ca.DM(d.weights[-1]), h if t is None else h + t) + ca.DM(d.last_bias)
    g = ca.DM(d.P.reshape(-1)) + d.out_scale * out
    # CasADi reshapes column-major: column j * nx + k of G is row k of M_j, so G.T (x - x_t)
    # stacks the co-states.
    G = ca.reshape(g, d.nx, d.n * d.nx)
    lam = ca.mtimes(G.T, x - ca.DM(d.x_target))
    return lam if d.n == 1 else ca.reshape(lam, d.nx, d.n)


# ------------------------------------------------------------- one-state buffers
class StateEvaluator:
    """The co-states of one state into preallocated buffers: write ``x``, ``run()``, read ``out``.

    With ``casadi=True`` one CasADi ``MX`` Function of :func:`casadi_costates` (dense
    matrix-vector products, no per-operation Python overhead) called through
    ``Function.buffer()``; else the NumPy kernel on preallocated work arrays. The buffers
    belong to the thread that built it, ``owner``; ``numpy`` (a :class:`NumpyCoNN`,
    allocating) serves other threads.

    Attributes
    ----------
    x : ndarray, shape (nx,)
    out : ndarray, shape (n * nx,)
    run : callable
        Evaluates ``x`` into ``out``.
    function : casadi.Function or None
        The ``MX`` Function, when ``casadi=True``.
    """

    def __init__(self, deployed: DeployedCoNN, *, casadi: bool):
        self.owner = threading.get_ident()
        self.numpy = deployed.numpy
        self.x = np.zeros(deployed.nx)
        self.out = np.zeros(deployed.n * deployed.nx)
        if casadi:
            xs = ca.MX.sym("x", deployed.nx)
            lam = ca.vec(casadi_costates(deployed, xs))  # lam_hat[j][k] at j * nx + k
            name = "lam0" if deployed.n == 1 else "lam"
            self.function = ca.Function(f"conn_{name}", [xs], [lam], ["x"], [name])
            buffer, self.run = self.function.buffer()
            buffer.set_arg(0, memoryview(self.x))
            buffer.set_res(0, memoryview(self.out))
            self._buffer = buffer  # keeps the evaluation memory alive
        else:
            self.function = None
            self.run = functools.partial(self.numpy.evaluate, self.x, self.out, self.numpy.buffers())
