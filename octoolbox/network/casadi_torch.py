"""Turn a CasADi SX Function into a batched, differentiable torch function.

The SX Function's algorithm (a flat list of scalar instructions) becomes the source of one
straight-line Python function of torch operations on columns of shape ``(B,)``: constants
are inlined as Python numbers (constant-only arithmetic is folded when the function is
generated), nothing is interpreted per call, so a call costs the torch operations and
nothing else. It runs on any device and dtype and autograd differentiates through it. This
is how the continuity loss uses the state/co-state ODE derived from *any* problem, with
nothing written per problem; :func:`rk4_function` fuses a whole RK4 step into one such
program.

The generated source is built only from CasADi's operation codes, work-slot numbers and
float constants (``repr`` of a float), never from strings of the user's.
"""

from __future__ import annotations

import math
from typing import Callable

import casadi as ca
import torch

__all__ = ["casadi_to_torch", "rk4_function", "rk4_step"]

# Operation code -> template of the torch expression ({a}, {b}: argument names).
_UNARY: dict[int, str] = {
    ca.OP_ASSIGN: "{a}",
    ca.OP_NEG: "(-{a})",
    ca.OP_EXP: "torch.exp({a})",
    ca.OP_LOG: "torch.log({a})",
    ca.OP_SQRT: "torch.sqrt({a})",
    ca.OP_SQ: "({a} * {a})",
    ca.OP_TWICE: "(2.0 * {a})",
    ca.OP_SIN: "torch.sin({a})",
    ca.OP_COS: "torch.cos({a})",
    ca.OP_TAN: "torch.tan({a})",
    ca.OP_ASIN: "torch.asin({a})",
    ca.OP_ACOS: "torch.acos({a})",
    ca.OP_ATAN: "torch.atan({a})",
    ca.OP_SINH: "torch.sinh({a})",
    ca.OP_COSH: "torch.cosh({a})",
    ca.OP_TANH: "torch.tanh({a})",
    ca.OP_ASINH: "torch.asinh({a})",
    ca.OP_ACOSH: "torch.acosh({a})",
    ca.OP_ATANH: "torch.atanh({a})",
    ca.OP_FABS: "torch.abs({a})",
    ca.OP_SIGN: "torch.sign({a})",
    ca.OP_INV: "torch.reciprocal({a})",
    ca.OP_ERF: "torch.erf({a})",
    ca.OP_FLOOR: "torch.floor({a})",
    ca.OP_CEIL: "torch.ceil({a})",
    ca.OP_EXPM1: "torch.expm1({a})",
    ca.OP_LOG1P: "torch.log1p({a})",
    ca.OP_NOT: "({a} == 0).to({a}.dtype)",
}

_BINARY: dict[int, str] = {
    ca.OP_ADD: "({a} + {b})",
    ca.OP_SUB: "({a} - {b})",
    ca.OP_MUL: "({a} * {b})",
    ca.OP_DIV: "({a} / {b})",
    ca.OP_POW: "torch.pow({a}, {b})",
    ca.OP_CONSTPOW: "torch.pow({a}, {b})",
    ca.OP_FMIN: "torch.minimum({a}, {b})",
    ca.OP_FMAX: "torch.maximum({a}, {b})",
    ca.OP_ATAN2: "torch.atan2({a}, {b})",
    ca.OP_HYPOT: "torch.hypot({a}, {b})",
    ca.OP_COPYSIGN: "torch.copysign({a}, {b})",
    ca.OP_FMOD: "torch.fmod({a}, {b})",
    ca.OP_LT: "({a} < {b}).to(_dtype)",
    ca.OP_LE: "({a} <= {b}).to(_dtype)",
    ca.OP_EQ: "({a} == {b}).to(_dtype)",
    ca.OP_NE: "({a} != {b}).to(_dtype)",
    ca.OP_AND: "(({a} != 0) & ({b} != 0)).to(_dtype)",
    ca.OP_OR: "(({a} != 0) | ({b} != 0)).to(_dtype)",
    ca.OP_IF_ELSE_ZERO: "torch.where({a} != 0, {b}, 0.0)",
}
# Operations whose torch form needs tensor arguments: a constant argument is made a tensor.
_TENSOR_ARGS = {ca.OP_FMIN, ca.OP_FMAX, ca.OP_ATAN2, ca.OP_HYPOT, ca.OP_COPYSIGN,
                ca.OP_FMOD, ca.OP_IF_ELSE_ZERO}


def _fold(op: int, args: list[float]) -> float:
    """A constant-only instruction, evaluated once by CasADi itself."""
    x = ca.SX.sym("x", len(args))
    expr = ca.SX.unary(op, x[0]) if len(args) == 1 else ca.SX.binary(op, x[0], x[1])
    return float(ca.Function("fold", [x], [expr])(args))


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
        ``torch_fun.source`` is the generated Python source.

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
    n_in = fun.n_in()
    value: dict[int, str | float] = {}  # work slot -> the name of its tensor, or its constant
    lines = [f"def generated({', '.join(f'in{i}' for i in range(n_in))}):", "    _dtype = in0.dtype",
             "    _zero = in0.new_zeros(in0.shape[0])"]
    out_shapes = [(fun.size1_out(i), fun.size2_out(i)) for i in range(fun.n_out())]
    out_nz = [list(fun.sparsity_out(i).find()) for i in range(fun.n_out())]  # column-major linear indices
    outputs: list[list[str | float | None]] = [[None] * (r * c) for r, c in out_shapes]
    for k in range(fun.n_instructions()):
        op = fun.instruction_id(k)
        ins = list(fun.instruction_input(k))
        outs = list(fun.instruction_output(k))
        if op == ca.OP_INPUT:
            name = f"v{k}"
            lines.append(f"    {name} = in{ins[0]}[:, {ins[1]}]")
            value[outs[0]] = name
        elif op == ca.OP_OUTPUT:
            outputs[outs[0]][out_nz[outs[0]][outs[1]]] = value[ins[0]]
        elif op == ca.OP_CONST:
            value[outs[0]] = float(fun.instruction_constant(k))
        elif op in _UNARY or op in _BINARY:
            args = [value[i] for i in ins[: 1 if op in _UNARY else 2]]
            if all(isinstance(a, float) for a in args):
                value[outs[0]] = _fold(op, args)
                continue
            if op in _TENSOR_ARGS:
                args = [a if isinstance(a, str) else f"torch.full_like(_zero, {a!r})" for a in args]
            text = [a if isinstance(a, str) else (repr(a) if math.isfinite(a) else f"float({str(a)!r})") for a in args]
            template = _UNARY.get(op) or _BINARY[op]
            name = f"v{k}"
            lines.append(f"    {name} = {template.format(a=text[0], b=text[-1])}")
            value[outs[0]] = name
        else:
            raise ValueError(f"fun: operation code {op} at instruction {k} has no torch counterpart")
    results = []
    for (rows, cols), entries in zip(out_shapes, outputs):
        cells = ["_zero" if e is None else (e if isinstance(e, str) else f"torch.full_like(_zero, {e!r})") for e in entries]
        stacked = f"torch.stack([{', '.join(cells)}], dim=1)" if cells else "in0.new_zeros(in0.shape[0], 0)"
        # CasADi stores column-major: (B, cols, rows), then transposed; a column stays (B, rows).
        results.append(stacked if cols == 1 else f"{stacked}.reshape(-1, {cols}, {rows}).transpose(1, 2)")
    lines.append(f"    return [{', '.join(results)}]")
    body = "\n".join(lines[3:])
    lines = lines[:1] + [line for line in lines[1:3] if line.split()[0] in body] + lines[3:]  # only what is used
    source = "\n".join(lines) + "\n"
    namespace: dict = {"torch": torch}
    exec(compile(source, f"<casadi_to_torch {fun.name()}>", "exec"), namespace)  # noqa: S102 (generated above)
    generated = namespace["generated"]

    def torch_fun(*inputs: torch.Tensor) -> list[torch.Tensor]:
        if len(inputs) != n_in:
            raise ValueError(f"{fun.name()}: expected {n_in} inputs, got {len(inputs)}")
        return generated(*inputs)

    torch_fun.source = source
    return torch_fun


def rk4_function(ode: ca.Function, h: float) -> ca.Function:
    """One classical RK4 step ``y -> y + h/6 (k1 + 2 k2 + 2 k3 + k4)`` of the autonomous SX ODE
    ``ode: y -> y'``, as one SX Function (for :func:`casadi_to_torch`: one fused program)."""
    y = ca.SX.sym("y", ode.size1_in(0))
    return ca.Function(f"{ode.name()}_rk4", [y], [rk4_step(ode, y, h)])


def rk4_step(ode: Callable[[torch.Tensor], torch.Tensor], y: torch.Tensor, h: float) -> torch.Tensor:
    """One classical Runge-Kutta step of size ``h`` for the ODE ``y' = ode(y)``: batched torch
    tensors, or CasADi symbols (as :func:`rk4_function` builds it)."""
    k1 = ode(y)
    k2 = ode(y + 0.5 * h * k1)
    k3 = ode(y + 0.5 * h * k2)
    k4 = ode(y + h * k3)
    return y + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
