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

``conn(x)`` is the torch forward pass, ``(B, nx) -> (B, n, nx)``. ``conn.lam0(x)`` is the
deployment path: float64, only the first co-state, no torch. For networks of up to
``CASADI_MAX_WEIGHTS`` weights it is one call of a CasADi MX Function into preallocated
buffers (``Function.buffer()``, as the controller's QP step): CasADi's virtual machine costs
about 1 ns per multiply-add plus one call, where NumPy pays about 0.5 us for every array
operation; larger networks use NumPy, whose BLAS matrix-vector products win there.
``conn.lam0_batch`` is NumPy, in row blocks spread over threads.

Extrapolation. Outside the box of its training states a network's output is arbitrary;
with ``extrapolation="hold"`` (the default) the MLP is evaluated at the nearest point of
that box, so the learned gain is *held* there and the co-state keeps growing linearly with
the distance to the target, as a frozen SDRE/LQR gain would. ``"network"`` lets the MLP
extrapolate freely (the paper's behaviour).
"""

from __future__ import annotations

import os
import tempfile
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Sequence

import casadi as ca
import numpy as np
import torch
from torch import nn

from ..exceptions import ArtifactError, ModelMismatchError

__all__ = ["CoNN"]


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

_ACTIVATIONS = {
    "softplus": (nn.Softplus, lambda a: np.where(a > 20.0, a, np.log1p(np.exp(np.minimum(a, 20.0))))),
    "tanh": (nn.Tanh, np.tanh),
    "relu": (nn.ReLU, lambda a: np.maximum(a, 0.0)),
    "silu": (nn.SiLU, lambda a: a / (1.0 + np.exp(-a))),
    "elu": (nn.ELU, lambda a: np.where(a > 0, a, np.expm1(np.minimum(a, 0.0)))),
}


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
        ``"hold"`` (evaluate the MLP at the nearest point of the box) or ``"network"``.
    problem_name, fingerprint : str
        The problem the model is for; loading checks them.
    meta : dict
        Free-form metadata stored with the model (training settings, history).
    """

    def __init__(self, nx: int, n: int, *, dt: float, x_target, P_lqr, x_mean, x_std, out_scale: float,
                 hidden: Sequence[int] = (64, 64), activation: str = "softplus", lqr_prior: bool = True,
                 x_low=None, x_high=None, extrapolation: str = "hold",
                 problem_name: str = "", fingerprint: str = "", meta: dict | None = None):
        super().__init__()
        if activation not in _ACTIVATIONS:
            raise ValueError(f"activation: expected one of {sorted(_ACTIVATIONS)}, got {activation!r}")
        if n < 1 or nx < 1:
            raise ValueError(f"n, nx: expected positive integers, got n = {n}, nx = {nx}")
        hidden = tuple(int(h) for h in hidden)
        if not hidden or min(hidden) < 1:
            raise ValueError(f"hidden: expected one or more positive layer widths, got {hidden}")
        if extrapolation not in ("hold", "network"):
            raise ValueError(f"extrapolation: expected 'hold' or 'network', got {extrapolation!r}")
        self.extrapolation = extrapolation
        self.nx, self.n, self.dt = int(nx), int(n), float(dt)
        self.hidden, self.activation, self.lqr_prior = hidden, activation, bool(lqr_prior)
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
            layers += [nn.Linear(width, h), _ACTIVATIONS[activation][0]()]
            width = h
        layers.append(nn.Linear(width, n * nx * nx))
        self.mlp = nn.Sequential(*layers).to(torch.float64)
        self._numpy = None
        self._deployed = None

    # ---------------------------------------------------------------- torch
    def _clamp(self, x: torch.Tensor) -> torch.Tensor:
        if self.extrapolation == "hold":
            return torch.maximum(torch.minimum(x, self.x_high), self.x_low)
        return x

    def gains(self, x: torch.Tensor) -> torch.Tensor:
        """State-dependent gains ``M_j(x)``, shape (B, n, nx, nx)."""
        z = (self._clamp(x) - self.x_mean) / self.x_std
        zt = ((self.x_target - self.x_mean) / self.x_std).unsqueeze(0)
        raw = self.mlp(z) - self.mlp(zt)
        return self.P_lqr + self.out_scale * raw.reshape(-1, self.n, self.nx, self.nx)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Predicted co-states ``lam_hat[0..n-1]``, shape (B, n, nx), for states ``x`` (B, nx)."""
        dx = x - self.x_target
        return torch.einsum("bjkl,bl->bjk", self.gains(x), dx)

    def train(self, mode: bool = True):  # any training invalidates the deployed copies
        self._numpy = None
        self._deployed = None
        return super().train(mode)

    def __getstate__(self):  # the deployed copy holds CasADi buffers: rebuilt on first use
        state = dict(super().__getstate__())
        state["_numpy"] = None
        state["_deployed"] = None
        return state

    # ----------------------------------------------------- deployment path
    def _weights(self):
        if self._numpy is None:
            linears = [m for m in self.mlp if isinstance(m, nn.Linear)]
            Ws = [m.weight.detach().cpu().double().numpy().copy() for m in linears]
            bs = [m.bias.detach().cpu().double().numpy().copy() for m in linears]
            k = self.nx * self.nx  # only the first co-state's gain rows are needed
            Ws[-1], bs[-1] = Ws[-1][:k], bs[-1][:k]
            xt = self.x_target.cpu().numpy()
            mean, std = self.x_mean.cpu().numpy(), self.x_std.cpu().numpy()
            act = _ACTIVATIONS[self.activation][1]
            h = (xt - mean) / std
            for W, b in zip(Ws[:-1], bs[:-1]):
                h = act(W @ h + b)
            c0 = Ws[-1] @ h + bs[-1]
            scale = float(self.out_scale)
            P0 = self.P_lqr[0].cpu().numpy().copy()
            if self.extrapolation == "hold":
                lo, hi = self.x_low.cpu().numpy().copy(), self.x_high.cpu().numpy().copy()
            else:
                lo, hi = np.full(self.nx, -np.inf), np.full(self.nx, np.inf)
            self._numpy = (Ws, bs, act, xt, mean, std, c0, scale, P0, lo, hi)
        return self._numpy

    def _deploy(self) -> "_Deployed":
        if self._deployed is None:
            self._deployed = _Deployed(self._weights(), self.nx)
        return self._deployed

    def lam0(self, x) -> np.ndarray:
        """First predicted co-state ``lam_hat[0]`` for one state, float64, without torch.

        Equal to ``conn(x)[0, 0]`` up to rounding. Evaluated into buffers preallocated on
        the first call; calls from a thread other than the first caller's take an
        allocating NumPy path, so concurrent calls are safe.

        Parameters
        ----------
        x : array, shape (nx,)

        Returns
        -------
        ndarray, shape (nx,)
            A new array.
        """
        deployed = self._deployed or self._deploy()
        if threading.get_ident() != deployed.owner:
            return self._lam0_numpy(x)
        deployed.x[:] = x
        deployed.run()
        return deployed.out.copy()

    def _lam0_numpy(self, x) -> np.ndarray:
        Ws, bs, act, xt, mean, std, c0, scale, P0, lo, hi = self._weights()
        x = np.asarray(x, dtype=np.float64)
        h = (np.minimum(np.maximum(x, lo), hi) - mean) / std
        for W, b in zip(Ws[:-1], bs[:-1]):
            h = act(W @ h + b)
        M = P0 + scale * (Ws[-1] @ h + bs[-1] - c0).reshape(self.nx, self.nx)
        return M @ (x - xt)

    def lam0_batch(self, X, *, threads: int | None = None) -> np.ndarray:
        """``lam_hat[0]`` for many states: (B, nx) -> (B, nx), float64 NumPy.

        Evaluated in row blocks small enough that each matrix product stays on one BLAS
        thread (OpenBLAS threads small products, which costs more than it gains and
        collapses on a busy machine), the activations in place, the blocks spread over
        ``threads`` Python threads (NumPy releases the GIL inside each operation).

        Parameters
        ----------
        X : array, shape (B, nx)
        threads : int, optional
            Threads to spread the blocks over; default: the number of CPUs, for batches of
            at least 8 blocks per thread, else 1. The result does not depend on it.
        """
        Ws, bs, act, xt, mean, std, c0, scale, P0, lo, hi = self._weights()
        nx = self.nx
        X = np.asarray(X, dtype=np.float64).reshape(-1, nx)
        B = X.shape[0]
        out = np.empty((B, nx))
        rows = int(np.clip(BATCH_BLOCK_MACS // max(W.size for W in Ws), 16, 1024))
        starts = range(0, B, rows)
        if threads is None:
            threads = min(os.cpu_count() or 1, len(starts) // 8)
        threads = max(1, min(int(threads), len(starts)))
        WT = [np.ascontiguousarray(W.T) for W in Ws]
        act_inplace = _ACTIVATIONS_INPLACE[self.activation]
        bias_out, P0_flat = bs[-1] - c0, P0.reshape(-1)

        def work(first: int) -> None:
            buffers = [np.empty((rows, W.shape[1])) for W in WT]
            for start in starts[first::threads]:
                Xb = X[start : start + rows]
                n = Xb.shape[0]
                H = np.maximum(Xb, lo)
                np.minimum(H, hi, out=H)
                H -= mean
                H /= std
                for W, b, buf in zip(WT[:-1], bs[:-1], buffers[:-1]):
                    A = np.matmul(H, W, out=buf[:n])
                    A += b
                    H = act_inplace(A)
                G = np.matmul(H, WT[-1], out=buffers[-1][:n])
                G += bias_out
                G *= scale
                G += P0_flat
                if nx == 1:
                    np.multiply(G, Xb - xt, out=out[start : start + n])
                else:
                    np.einsum("bkl,bl->bk", G.reshape(n, nx, nx), Xb - xt, out=out[start : start + n])

        if threads == 1:
            work(0)
        else:
            with ThreadPoolExecutor(max_workers=threads) as pool:
                list(pool.map(work, range(threads)))
        return out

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
        """Write the model atomically (temporary file, then rename); returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "config": self.config(),
            "meta": plain(self.meta),
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
        }
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                torch.save(payload, fh)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, problem=None) -> "CoNN":
        """Load a model saved by :meth:`save`.

        Parameters
        ----------
        path : str or Path
        problem : ControlAffineProblem, optional
            If given, the model must have been trained for it (same fingerprint, bounds aside).

        Raises
        ------
        ArtifactError
            Missing, truncated or corrupted file, a damaged one (an entry missing, or entries
            that do not fit together), or another format or format version.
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
            detail = str(exc).split(". ")[0].splitlines()[0] if str(exc).strip() else ""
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
        if problem is not None and fingerprint != problem.unbounded_fingerprint:
            raise ModelMismatchError(
                f"model file {str(path)!r} was trained for problem {trained_for!r} "
                f"(fingerprint {fingerprint[:12]}), not for {problem.name!r} (fingerprint "
                f"{problem.unbounded_fingerprint[:12]}); load the model trained for this problem or train a new one"
            )
        try:  # a file of the right format whose entries do not fit together
            model = cls(
                config["nx"], config["n"], dt=config["dt"], x_target=state["x_target"], P_lqr=state["P_lqr"],
                x_mean=state["x_mean"], x_std=state["x_std"], out_scale=float(state["out_scale"]),
                hidden=config["hidden"], activation=config["activation"], lqr_prior=config["lqr_prior"],
                x_low=state["x_low"], x_high=state["x_high"], extrapolation=config["extrapolation"],
                problem_name=trained_for, fingerprint=fingerprint, meta=payload.get("meta"),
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


# ------------------------------------------------------------- deployment helpers
def _softplus_inplace(a: np.ndarray) -> np.ndarray:
    """torch's softplus (threshold 20) in place: ``a`` if ``a > 20`` else ``log1p(exp(a))``."""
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


_ACTIVATIONS_INPLACE = {
    "softplus": _softplus_inplace,
    "tanh": lambda a: np.tanh(a, out=a),
    "relu": lambda a: np.maximum(a, 0.0, out=a),
    "silu": lambda a: np.divide(a, 1.0 + np.exp(-a), out=a),
    "elu": _elu_inplace,
}

_ACTIVATIONS_CASADI = {
    "softplus": lambda a: ca.if_else(a > 20.0, a, ca.log1p(ca.exp(ca.fmin(a, 20.0)))),
    "tanh": ca.tanh,
    "relu": lambda a: ca.fmax(a, 0.0),
    "silu": lambda a: a / (1.0 + ca.exp(-a)),
    "elu": lambda a: ca.if_else(a > 0.0, a, ca.expm1(ca.fmin(a, 0.0))),
}


class _Deployed:
    """``lam_hat[0]`` of one state into preallocated buffers: write ``x``, ``run()``, read ``out``.

    Small networks: one CasADi MX Function (dense matrix-vector products, no per-operation
    Python overhead) called through ``Function.buffer()``. Large ones: NumPy with
    preallocated per-layer buffers. ``owner`` is the thread the buffers belong to.
    """

    def __init__(self, weights, nx: int):
        Ws, bs, act, xt, mean, std, c0, scale, P0, lo, hi = weights
        self.owner = threading.get_ident()
        self.x = np.zeros(nx)
        self.out = np.zeros(nx)
        activation = next(k for k, v in _ACTIVATIONS.items() if v[1] is act)
        n_weights = sum(W.size for W in Ws)
        if n_weights <= CASADI_MAX_WEIGHTS:
            xs = ca.MX.sym("x", nx)
            h = (ca.fmin(ca.fmax(xs, ca.DM(lo)), ca.DM(hi)) - ca.DM(mean)) / ca.DM(std)
            for W, b in zip(Ws[:-1], bs[:-1]):
                h = _ACTIVATIONS_CASADI[activation](ca.mtimes(ca.DM(W), h) + ca.DM(b))
            g = ca.mtimes(ca.DM(Ws[-1]), h) + ca.DM(bs[-1] - c0)
            M = ca.DM(P0) + scale * ca.reshape(g, nx, nx).T  # g holds M row by row
            self.function = ca.Function("conn_lam0", [xs], [ca.mtimes(M, xs - ca.DM(xt))], ["x"], ["lam0"])
            buffer, self.run = self.function.buffer()
            buffer.set_arg(0, memoryview(self.x))
            buffer.set_res(0, memoryview(self.out))
            self._buffer = buffer  # keeps the evaluation memory alive
        else:
            self.function = None
            self._layers = [(W, b, np.zeros(W.shape[0])) for W, b in zip(Ws[:-1], bs[:-1])]
            self._act = _ACTIVATIONS_INPLACE[activation]
            self._last = (Ws[-1], bs[-1] - c0, np.zeros(Ws[-1].shape[0]))
            self._const = (xt, mean, std, scale, P0, lo, hi, np.zeros(nx))
            self.run = self._run_numpy

    def _run_numpy(self) -> None:
        xt, mean, std, scale, P0, lo, hi, z = self._const
        np.maximum(self.x, lo, out=z)
        np.minimum(z, hi, out=z)
        z -= mean
        z /= std
        h = z
        for W, b, a in self._layers:
            np.dot(W, h, out=a)
            a += b
            h = self._act(a)
        W, b, g = self._last
        np.dot(W, h, out=g)
        g += b
        g *= scale
        nx = self.x.size
        M = P0 + g.reshape(nx, nx)
        np.dot(M, self.x - xt, out=self.out)


def plain(value):
    """``value`` as plain Python (dicts, lists, floats, ints, bools, str), e.g. for metadata that
    ``weights_only`` loading accepts, or for JSON; anything else becomes its ``str``."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)
