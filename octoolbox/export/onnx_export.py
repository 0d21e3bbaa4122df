r"""ONNX export of the co-state network, checked against torch with onnxruntime.

The exported graph computes the CoNN forward pass (clamp, input scaling, MLP, gain
correction around the LQR gains, product with :math:`x - x_t`) from elementary ONNX
operators, reading the model's deployed form (``conn.deployed()``, see
:mod:`octoolbox.network.deployed`), with input ``x`` of shape ``(B, nx)`` (``B`` dynamic) and output ``lam`` of shape
``(B, n, nx)`` (all predicted co-states) or ``lam0`` of shape ``(B, nx)`` (``first_only=True``,
the one the controller needs; the box QP is not part of the ONNX graph, see
:func:`~octoolbox.export.controller_function` for the whole controller).

The activations are the table's formulas (:data:`~octoolbox.network.deployed.ACTIVATIONS`)
on elementary operators (softplus as ``where(a > 20, a, log(1 + exp(min(a, 20))))``, torch's
threshold-20 definition) because onnxruntime has no float64 kernel for ONNX's ``Softplus``;
the graph is float64 by default, like the model.

Needs the optional extra ``pip install "octoolbox[onnx]"`` (``onnx``, ``onnxruntime`` and,
for torch's newer exporter, ``onnxscript``).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..io import atomic_path
from ..network.deployed import ACTIVATIONS, propagate, torch_onnx_ops

__all__ = ["check_onnx", "export_onnx"]


def _require(module: str):
    try:
        return __import__(module)
    except ImportError:
        raise ImportError(
            f"ONNX export needs the package {module!r}; install the extra with pip install \"octoolbox[onnx]\" "
            "(onnx, onnxruntime, onnxscript)"
        ) from None


class _OnnxCoNN(nn.Module):
    """The co-states of a :class:`~octoolbox.network.deployed.DeployedCoNN` from elementary
    ONNX operators: ``(B, nx) -> (B, n, nx)``."""

    def __init__(self, deployed, dtype: torch.dtype):
        super().__init__()
        d = deployed
        constant = lambda a: nn.Parameter(torch.tensor(np.array(a), dtype=dtype), requires_grad=False)  # noqa: E731
        self.nx, self.n = d.nx, d.n
        self.weights_t = nn.ParameterList([constant(W.T) for W in d.weights])  # h @ W.T
        self.biases = nn.ParameterList([constant(b) for b in d.biases[:-1]] + [constant(d.last_bias)])
        for name in ("x_target", "x_mean", "x_std", "P", "out_scale"):
            self.register_buffer(name, constant(getattr(d, name)).data)
        # Infinite bounds give no operation (as in the CasADi graph).
        self.register_buffer("lower", constant(d.lo).data if np.isfinite(d.lo).any() else None)
        self.register_buffer("upper", constant(d.hi).data if np.isfinite(d.hi).any() else None)
        self.activation, self.linear = ACTIVATIONS[d.activation], d.linear

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        clipped = x if self.upper is None else torch.minimum(x, self.upper)
        clipped = clipped if self.lower is None else torch.maximum(clipped, self.lower)
        h = (clipped - self.x_mean) / self.x_std
        t = (x - clipped) / self.x_std if self.linear else None
        weights, biases = list(self.weights_t), list(self.biases)
        rows = lambda W_t, v: torch.matmul(v, W_t)  # noqa: E731 (states as rows, the weights stored transposed)
        h, t = propagate(list(zip(weights[:-1], biases[:-1])), self.activation, h, t, torch_onnx_ops(), rows)
        g = torch.matmul(h if t is None else h + t, weights[-1]) + biases[-1]
        M = self.P + self.out_scale * g.reshape(-1, self.n, self.nx, self.nx)
        dx = (x - self.x_target).reshape(-1, 1, self.nx, 1)
        return torch.matmul(M, dx).reshape(-1, self.n, self.nx)


class _FirstOnly(nn.Module):
    """``(B, 1, nx) -> (B, nx)``: the output ``lam0``."""

    def __init__(self, inner: nn.Module):
        super().__init__()
        self.inner = inner

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.inner(x).reshape(-1, self.inner.nx)


def _export(module: nn.Module, example: torch.Tensor, path: str, output: str, opset: int) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notices
        try:
            # The TorchScript exporter: fast, and needs no onnxscript.
            torch.onnx.export(module, (example,), path, input_names=["x"], output_names=[output],
                              dynamic_axes={"x": {0: "batch"}, output: {0: "batch"}}, opset_version=opset,
                              dynamo=False)
            return
        except (TypeError, NotImplementedError, RuntimeError, ImportError):
            pass  # a torch without it: the torch.export-based exporter below
        _require("onnxscript")
        torch.onnx.export(module, (example,), path, input_names=["x"], output_names=[output],
                          dynamic_shapes=({0: torch.export.Dim("batch")},), opset_version=opset,
                          dynamo=True, verbose=False)


def export_onnx(conn, path, *, first_only: bool = False, dtype: str = "float64", opset: int = 17) -> Path:
    """Write the network of ``conn`` as an ONNX model (atomically, :func:`octoolbox.io.atomic_path`).

    Parameters
    ----------
    conn : CoNN
    path : str or Path
        The ``.onnx`` file to write; its folder is created if missing.
    first_only : bool
        Output ``lam0`` (B, nx), the first co-state only, instead of ``lam`` (B, n, nx).
    dtype : str
        ``"float64"`` (default, the model's precision) or ``"float32"``.
    opset : int
        ONNX opset version.

    Returns
    -------
    Path
        ``path``. The model's metadata (``metadata_props``) records the problem name and
        fingerprint, ``nx``, ``n`` and the output.

    Raises
    ------
    ImportError
        ``onnx`` is not installed (the message gives the pip command).
    ValueError
        An unknown ``dtype``.
    """
    onnx = _require("onnx")
    dtypes = {"float64": torch.float64, "float32": torch.float32}
    if dtype not in dtypes:
        raise ValueError(f"dtype: expected 'float64' or 'float32', got {dtype!r}")
    if not callable(getattr(conn, "deployed", None)):
        raise TypeError(f"conn: expected a CoNN (octoolbox.CoNN), got {type(conn).__name__}")
    deployed = conn.deployed().head(1) if first_only else conn.deployed()
    module = _OnnxCoNN(deployed, dtypes[dtype]).eval()
    if first_only:
        module = _FirstOnly(module)
    output = "lam0" if first_only else "lam"
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        _export(module, torch.zeros(2, conn.nx, dtype=dtypes[dtype]), tmp, output, opset)
        model = onnx.load(tmp)
        model.doc_string = (f"octoolbox CoNN co-state network for problem {conn.problem_name!r}: x (B, {conn.nx}) -> "
                            + (f"lam0 (B, {conn.nx})" if first_only else f"lam (B, {conn.n}, {conn.nx})"))
        meta = {"problem_name": conn.problem_name, "fingerprint": conn.fingerprint, "nx": str(conn.nx),
                "n": str(conn.n), "output": output, "dtype": dtype}
        del model.metadata_props[:]
        for key, value in meta.items():
            entry = model.metadata_props.add()
            entry.key, entry.value = key, value
        onnx.save(model, tmp)
    return path


def check_onnx(conn, path, X) -> float:
    """Largest absolute difference between the ONNX model at ``path`` (run by onnxruntime)
    and the torch forward pass of ``conn`` on the states ``X`` (B, nx).

    The output (``lam`` or ``lam0``) and dtype are read from the model.

    Raises
    ------
    ImportError
        ``onnxruntime`` is not installed.
    """
    ort = _require("onnxruntime")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    inp, out = session.get_inputs()[0], session.get_outputs()[0]
    dtype = np.float32 if inp.type == "tensor(float)" else np.float64
    X = np.asarray(X, dtype=float).reshape(-1, conn.nx)
    got = session.run([out.name], {inp.name: X.astype(dtype)})[0].astype(np.float64)
    ref = conn.predict(X)
    if out.name == "lam0":
        ref = ref[:, 0, :]
    return float(np.abs(got - ref.reshape(got.shape)).max())
