"""Turn a CasADi SX Function into a batched, differentiable torch function.

The SX Function's algorithm (a flat list of scalar instructions) is replayed with torch
operations on tensors of shape ``(B,)``, so the result runs on any device and dtype and
autograd differentiates through it. This is how the continuity loss uses the
state/co-state ODE derived from *any* problem, with nothing written per problem.
"""

from __future__ import annotations

from typing import Callable

import casadi as ca
import torch

__all__ = ["casadi_to_torch", "rk4_step"]

_UNARY: dict[int, Callable] = {
    ca.OP_ASSIGN: lambda a: a,
    ca.OP_NEG: torch.neg,
    ca.OP_EXP: torch.exp,
    ca.OP_LOG: torch.log,
    ca.OP_SQRT: torch.sqrt,
    ca.OP_SQ: lambda a: a * a,
    ca.OP_TWICE: lambda a: 2 * a,
    ca.OP_SIN: torch.sin,
    ca.OP_COS: torch.cos,
    ca.OP_TAN: torch.tan,
    ca.OP_ASIN: torch.asin,
    ca.OP_ACOS: torch.acos,
    ca.OP_ATAN: torch.atan,
    ca.OP_SINH: torch.sinh,
    ca.OP_COSH: torch.cosh,
    ca.OP_TANH: torch.tanh,
    ca.OP_ASINH: torch.asinh,
    ca.OP_ACOSH: torch.acosh,
    ca.OP_ATANH: torch.atanh,
    ca.OP_FABS: torch.abs,
    ca.OP_SIGN: torch.sign,
    ca.OP_INV: torch.reciprocal,
    ca.OP_ERF: torch.erf,
    ca.OP_FLOOR: torch.floor,
    ca.OP_CEIL: torch.ceil,
    ca.OP_EXPM1: torch.expm1,
    ca.OP_LOG1P: torch.log1p,
    ca.OP_NOT: lambda a: (a == 0).to(a.dtype),
}

_BINARY: dict[int, Callable] = {
    ca.OP_ADD: torch.add,
    ca.OP_SUB: torch.sub,
    ca.OP_MUL: torch.mul,
    ca.OP_DIV: torch.div,
    ca.OP_POW: torch.pow,
    ca.OP_CONSTPOW: torch.pow,
    ca.OP_FMIN: torch.minimum,
    ca.OP_FMAX: torch.maximum,
    ca.OP_ATAN2: torch.atan2,
    ca.OP_HYPOT: torch.hypot,
    ca.OP_COPYSIGN: torch.copysign,
    ca.OP_FMOD: torch.fmod,
    ca.OP_LT: lambda a, b: (a < b).to(a.dtype),
    ca.OP_LE: lambda a, b: (a <= b).to(a.dtype),
    ca.OP_EQ: lambda a, b: (a == b).to(a.dtype),
    ca.OP_NE: lambda a, b: (a != b).to(a.dtype),
    ca.OP_AND: lambda a, b: ((a != 0) & (b != 0)).to(a.dtype),
    ca.OP_OR: lambda a, b: ((a != 0) | (b != 0)).to(a.dtype),
    ca.OP_IF_ELSE_ZERO: lambda c, a: torch.where(c != 0, a, torch.zeros_like(a)),
}


def _as_tensor(value, like: torch.Tensor) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        return value
    return torch.full_like(like, float(value))


def casadi_to_torch(fun: ca.Function) -> Callable[..., list[torch.Tensor]]:
    """Compile an SX ``Function`` with dense column-vector inputs into a torch function.

    Parameters
    ----------
    fun : casadi.Function
        An SX Function (``fun.is_a("SXFunction")``); inputs must be dense.

    Returns
    -------
    callable
        ``torch_fun(*inputs)`` with each input a tensor of shape ``(B, n_i)``, returning a
        list of tensors of shape ``(B, rows, cols)`` (``(B, rows)`` for column outputs).

    Raises
    ------
    ValueError
        If ``fun`` is not an SX Function or uses an operation with no torch counterpart.
    """
    if not fun.is_a("SXFunction"):
        raise ValueError(f"fun: expected an SX Function, got {fun.class_name()}; build it from casadi.SX symbols")
    for i in range(fun.n_in()):
        if not fun.sparsity_in(i).is_dense():
            raise ValueError(f"fun: input {i} ({fun.name_in(i)}) must be dense, got sparsity {fun.sparsity_in(i).dim()}")
    program = []
    for k in range(fun.n_instructions()):
        op = fun.instruction_id(k)
        ins = list(fun.instruction_input(k))
        outs = list(fun.instruction_output(k))
        if op == ca.OP_CONST:
            program.append((op, ins, outs, float(fun.instruction_constant(k))))
        elif op in (ca.OP_INPUT, ca.OP_OUTPUT) or op in _UNARY or op in _BINARY:
            program.append((op, ins, outs, None))
        else:
            raise ValueError(f"fun: operation code {op} at instruction {k} has no torch counterpart")
    out_shapes = [(fun.size1_out(i), fun.size2_out(i)) for i in range(fun.n_out())]
    out_nz = [fun.sparsity_out(i).find() for i in range(fun.n_out())]  # column-major linear indices
    n_work = fun.sz_w()

    def torch_fun(*inputs: torch.Tensor) -> list[torch.Tensor]:
        if len(inputs) != fun.n_in():
            raise ValueError(f"{fun.name()}: expected {fun.n_in()} inputs, got {len(inputs)}")
        like = inputs[0][:, 0] if inputs[0].ndim == 2 else inputs[0]
        batch = like.shape[0]
        work: list = [0.0] * n_work
        outputs = [[None] * (r * c) for r, c in out_shapes]
        for op, ins, outs, const in program:
            if op == ca.OP_INPUT:
                work[outs[0]] = inputs[ins[0]][:, ins[1]]
            elif op == ca.OP_OUTPUT:
                outputs[outs[0]][out_nz[outs[0]][outs[1]]] = work[ins[0]]
            elif op == ca.OP_CONST:
                work[outs[0]] = const
            elif op in _UNARY:
                a = work[ins[0]]
                work[outs[0]] = _UNARY[op](a) if isinstance(a, torch.Tensor) else _scalar_unary(op, a, like)
            else:
                a, b = work[ins[0]], work[ins[1]]
                if not isinstance(a, torch.Tensor) and not isinstance(b, torch.Tensor):
                    work[outs[0]] = _BINARY[op](torch.tensor(a, dtype=like.dtype, device=like.device), torch.tensor(b, dtype=like.dtype, device=like.device))
                elif op in (ca.OP_ADD, ca.OP_SUB, ca.OP_MUL, ca.OP_DIV):
                    work[outs[0]] = _BINARY[op](a, b) if isinstance(a, torch.Tensor) else _BINARY[op](_as_tensor(a, b), b)
                else:
                    work[outs[0]] = _BINARY[op](_as_tensor(a, like), _as_tensor(b, like))
        result = []
        zeros = like.new_zeros(batch)
        for (rows, cols), values in zip(out_shapes, outputs):
            cols_t = [_as_tensor(v, like) if v is not None else zeros for v in values]
            stacked = torch.stack(cols_t, dim=1) if cols_t else like.new_zeros(batch, 0)
            # CasADi stores column-major: reshape (B, cols, rows) then transpose.
            mat = stacked.reshape(batch, cols, rows).transpose(1, 2)
            result.append(mat[:, :, 0] if cols == 1 else mat)
        return result

    return torch_fun


def _scalar_unary(op: int, a: float, like: torch.Tensor):
    return _UNARY[op](torch.tensor(a, dtype=like.dtype, device=like.device))


def rk4_step(ode: Callable[[torch.Tensor], torch.Tensor], y: torch.Tensor, h: float) -> torch.Tensor:
    """One classical Runge-Kutta step of size ``h`` for the batched ODE ``y' = ode(y)``."""
    k1 = ode(y)
    k2 = ode(y + 0.5 * h * k1)
    k3 = ode(y + 0.5 * h * k2)
    k4 = ode(y + h * k3)
    return y + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
