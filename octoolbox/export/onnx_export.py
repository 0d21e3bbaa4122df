r"""ONNX export of the co-state network, checked against torch with onnxruntime.

The exported graph computes the CoNN forward pass (clamp, input scaling, MLP, gain
correction around the LQR gains, product with :math:`x - x_t`) from elementary ONNX
operators, with input ``x`` of shape ``(B, nx)`` (``B`` dynamic) and output ``lam`` of shape
``(B, n, nx)`` (all predicted co-states) or ``lam0`` of shape ``(B, nx)`` (``first_only=True``,
the one the controller needs; the box QP is not part of the ONNX graph, see
:func:`~octoolbox.export.controller_function` for the whole controller).

The activations are written out (softplus as ``where(a > 20, a, log(1 + exp(min(a, 20))))``,
torch's threshold-20 definition) because onnxruntime has no float64 kernel for ONNX's
``Softplus``; the graph is float64 by default, like the model.

Needs the optional extra ``pip install "octoolbox[onnx]"`` (``onnx``, ``onnxruntime`` and,
for torch's newer exporter, ``onnxscript``).
"""

from __future__ import annotations

import os
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

__all__ = ["check_onnx", "export_onnx"]


def _require(module: str):
    try:
        return __import__(module)
    except ImportError:
        raise ImportError(
            f"ONNX export needs the package {module!r}; install the extra with pip install \"octoolbox[onnx]\" "
            "(onnx, onnxruntime, onnxscript)"
        ) from None


def _activation(name: str):
    if name == "softplus":  # torch.nn.Softplus(beta=1, threshold=20)
        return lambda a: torch.where(a > 20.0, a, torch.log(1.0 + torch.exp(torch.clamp(a, max=20.0))))
    if name == "tanh":
        return torch.tanh
    if name == "relu":
        return lambda a: torch.clamp(a, min=0.0)
    if name == "silu":
        return lambda a: a / (1.0 + torch.exp(-a))
    if name == "elu":
        return lambda a: torch.where(a > 0.0, a, torch.exp(torch.clamp(a, max=0.0)) - 1.0)
    raise ValueError(f"activation: no ONNX version of {name!r}")


class _OnnxCoNN(nn.Module):
    """The CoNN forward pass from ONNX-friendly operators, with the constant ``phi(z_t)``."""

    def __init__(self, conn, first_only: bool, dtype: torch.dtype):
        super().__init__()
        nx, n = conn.nx, conn.n
        linears = [m for m in conn.mlp if isinstance(m, nn.Linear)]
        k = nx * nx if first_only else n * nx * nx
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for i, lin in enumerate(linears):
            W, b = lin.weight.detach().clone(), lin.bias.detach().clone()
            if i == len(linears) - 1:
                W, b = W[:k], b[:k]
            self.weights.append(nn.Parameter(W.to(dtype), requires_grad=False))
            self.biases.append(nn.Parameter(b.to(dtype), requires_grad=False))
        with torch.no_grad():
            zt = ((conn.x_target - conn.x_mean) / conn.x_std).unsqueeze(0)
            ct = conn.mlp(zt)[0, :k]
        self.register_buffer("ct", ct.detach().clone().to(dtype))
        self.register_buffer("P", (conn.P_lqr[:1] if first_only else conn.P_lqr).detach().clone().to(dtype))
        self.register_buffer("scale", conn.out_scale.detach().clone().to(dtype))
        self.register_buffer("x_target", conn.x_target.detach().clone().to(dtype))
        self.register_buffer("x_mean", conn.x_mean.detach().clone().to(dtype))
        self.register_buffer("x_std", conn.x_std.detach().clone().to(dtype))
        self.hold = conn.extrapolation == "hold"
        if self.hold:
            self.register_buffer("x_low", conn.x_low.detach().clone().to(dtype))
            self.register_buffer("x_high", conn.x_high.detach().clone().to(dtype))
        self.act = _activation(conn.activation)
        self.nx, self.m, self.first_only = nx, 1 if first_only else n, first_only

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = torch.maximum(torch.minimum(x, self.x_high), self.x_low) if self.hold else x
        h = (h - self.x_mean) / self.x_std
        for W, b in zip(list(self.weights)[:-1], list(self.biases)[:-1]):
            h = self.act(torch.matmul(h, W.t()) + b)
        raw = torch.matmul(h, self.weights[-1].t()) + self.biases[-1] - self.ct
        M = self.P + self.scale * raw.reshape(-1, self.m, self.nx, self.nx)
        dx = (x - self.x_target).reshape(-1, 1, self.nx, 1)
        lam = torch.matmul(M, dx).reshape(-1, self.m, self.nx)
        return lam.reshape(-1, self.nx) if self.first_only else lam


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
    """Write the network of ``conn`` as an ONNX model (atomically: temporary file, then rename).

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
    if not hasattr(conn, "mlp") or not hasattr(conn, "P_lqr"):
        raise TypeError(f"conn: expected a CoNN (octoolbox.CoNN), got {type(conn).__name__}")
    module = _OnnxCoNN(conn, first_only, dtypes[dtype]).eval()
    output = "lam0" if first_only else "lam"
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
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
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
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
