"""Turn a CasADi SX Function into a batched, differentiable torch function.

The SX Function's algorithm (a flat list of scalar instructions) becomes the source of one
straight-line Python function of torch operations on columns of shape ``(B,)`` (or, with
``entries=True``, on one tensor per entry, of any one shape): constant-only arithmetic is
folded when the function is generated, the constants are 0-dim tensors of the inputs' dtype
and device (the program is made once per dtype and device), a product by a constant that
feeds a sum becomes one ``torch.add(..., alpha=c)``, and every intermediate is released after
its last use. Nothing is interpreted per call, so a call costs the torch operations and
nothing else. It runs on any device and dtype and autograd differentiates through it. This
is how the continuity loss uses the state/co-state ODE derived from *any* problem, with
nothing written per problem; :func:`rk4_function` fuses a whole RK4 step into one such
program.

The generated source is built only from CasADi's operation codes, work-slot numbers and
float constants (``repr`` of a float), never from strings of the user's.
"""

from __future__ import annotations

import math
import re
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
    ca.OP_TWICE: "({a} + {a})",  # exactly 2 a, without a Python number (see constant())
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


_NAME = re.compile(r"\bv\d+\b")  # the generated intermediates' names
_SCALED = re.compile(r"    (v\d+) = \((?:(_c\d+) \* (v\d+)|(v\d+) \* (_c\d+))\)")
_NEGATED = re.compile(r"    (v\d+) = \(-(v\d+)\)")
_SUM = re.compile(r"    (v\d+) = \((v\d+) ([+-]) (v\d+)\)")


def _fuse(statements: list[str], constants: dict[str, str]) -> list[str]:
    """``statements`` with each ``t = c * b`` (``c`` a constant) or ``t = -b`` whose only use is
    a sum ``a + t``, ``t + a`` or ``a - t`` folded into it: ``torch.add(a, b, alpha=c)``, ``a - b``
    (one operation instead of two: each costs about as much as the arithmetic at these sizes).
    ``constants``: name -> repr of its value."""
    uses: dict[str, int] = {}
    for line in statements:
        for name in _NAME.findall(line.split(" = ", 1)[1] if " = " in line else line):
            uses[name] = uses.get(name, 0) + 1
    defs = {}  # name -> (index, kind, operand, constant)
    for i, line in enumerate(statements):
        if (m := _SCALED.fullmatch(line)) and math.isfinite(float(constants[m[2] or m[5]])):
            defs[m[1]] = (i, "scaled", m[3] or m[4], constants[m[2] or m[5]])
        elif m := _NEGATED.fullmatch(line):
            defs[m[1]] = (i, "negated", m[2], None)
    dropped, out = set(), list(statements)
    for i, line in enumerate(statements):
        m = _SUM.fullmatch(line)
        if not m:
            continue
        name, a, op, b = m.groups()
        fold = lambda t: t in defs and uses[t] == 1 and defs[t][0] not in dropped  # noqa: E731
        if not fold(b) and op == "+" and fold(a):
            a, b = b, a
        if not fold(b):
            continue
        j, kind, operand, c = defs[b]
        if kind == "negated":
            out[i] = f"    {name} = ({a} {'-' if op == '+' else '+'} {operand})"
        else:
            out[i] = f"    {name} = torch.{'add' if op == '+' else 'sub'}({a}, {operand}, alpha={c})"
        dropped.add(j)
    return [line for i, line in enumerate(out) if i not in dropped]


def _release(statements: list[str]) -> list[str]:
    """``statements`` with a ``del`` of every intermediate right after its last use: torch
    then reuses the memory while it is still in cache (holding all of a long program's
    intermediates to the end costs up to 4x its time, its working set spilling out of the
    caches), and autograd frees what it does not save."""
    last: dict[str, int] = {}
    for i, line in enumerate(statements[:-1]):
        for name in _NAME.findall(line.split(" = ", 1)[1]):
            last[name] = i
    kept = set(_NAME.findall(statements[-1]))  # returned
    dead: dict[int, list[str]] = {}
    for name, i in last.items():
        if name not in kept:
            dead.setdefault(i, []).append(name)
    out = []
    for i, line in enumerate(statements):
        out.append(line)
        if i in dead:
            out.append(f"    del {', '.join(dead[i])}")
    return out


def casadi_to_torch(fun: ca.Function, *, entries: bool = False) -> Callable[..., list]:
    """Compile an SX ``Function`` with dense column-vector inputs into a torch function.

    Parameters
    ----------
    fun : casadi.Function
        An SX Function (``fun.is_a("SXFunction")``); inputs must be dense.
    entries : bool
        Pass and return every entry as a tensor of its own instead of one tensor per
        argument: no slicing of the inputs and no stacking of the outputs, and the entries
        may have any one shape (e.g. ``(n, B)`` views of a ``(n, n_i, B)`` tensor, each row
        contiguous, whose ``unbind(1)`` the caller passes).

    Returns
    -------
    callable
        ``torch_fun(*inputs)`` with each input a tensor of shape ``(B, n_i)``, returning a
        list of tensors of shape ``(B, rows, cols)`` (``(B, rows)`` for column outputs).
        With ``entries``, each input is a sequence of ``n_i`` tensors of one shape ``S``
        and each output a list of its ``rows * cols`` entries (column-major), tensors of
        shape ``S``. ``torch_fun.source`` is the generated Python source.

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
    constants: dict[str, str] = {}  # repr of a constant -> the name of its 0-dim tensor in the program

    def constant(a: float) -> str:
        # a 0-dim tensor of the inputs' dtype and device, not a Python float: torch converts a
        # Python number (or a tensor of another dtype) at every operation, half again the time of
        # an operation on a batch of 10^4; the result is the same (the constant in the operand's dtype)
        key = repr(a) if math.isfinite(a) else str(a)
        name = constants.setdefault(key, f"_c{len(constants)}")
        return name
    lines = [f"def generated({', '.join(f'in{i}' for i in range(n_in))}):",
             "    _dtype = in0[0].dtype" if entries else "    _dtype = in0.dtype",
             "    _zero = torch.zeros_like(in0[0])" if entries else "    _zero = in0.new_zeros(in0.shape[0])"]
    out_shapes = [(fun.size1_out(i), fun.size2_out(i)) for i in range(fun.n_out())]
    out_nz = [list(fun.sparsity_out(i).find()) for i in range(fun.n_out())]  # column-major linear indices
    outputs: list[list[str | float | None]] = [[None] * (r * c) for r, c in out_shapes]
    for k in range(fun.n_instructions()):
        op = fun.instruction_id(k)
        ins = list(fun.instruction_input(k))
        outs = list(fun.instruction_output(k))
        if op == ca.OP_INPUT:
            name = f"v{k}"
            lines.append(f"    {name} = in{ins[0]}[{ins[1]}]" if entries else f"    {name} = in{ins[0]}[:, {ins[1]}]")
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
            text = [a if isinstance(a, str) else constant(a) for a in args]
            template = _UNARY.get(op) or _BINARY[op]
            name = f"v{k}"
            lines.append(f"    {name} = {template.format(a=text[0], b=text[-1])}")
            value[outs[0]] = name
        else:
            raise ValueError(f"fun: operation code {op} at instruction {k} has no torch counterpart")
    results = []
    for (rows, cols), cells in zip(out_shapes, outputs):
        cells = ["_zero" if e is None else (e if isinstance(e, str) else f"torch.full_like(_zero, {e!r})") for e in cells]
        if entries:
            results.append(f"[{', '.join(cells)}]")
            continue
        stacked = f"torch.stack([{', '.join(cells)}], dim=1)" if cells else "in0.new_zeros(in0.shape[0], 0)"
        # CasADi stores column-major: (B, cols, rows), then transposed; a column stays (B, rows).
        results.append(stacked if cols == 1 else f"{stacked}.reshape(-1, {cols}, {rows}).transpose(1, 2)")
    lines.append(f"    return [{', '.join(results)}]")
    body = "\n".join(lines[3:])
    fused = _fuse(lines[3:], {name: key for key, name in constants.items()})
    lines = lines[:1] + [line for line in lines[1:3] if line.split()[0] in body] + _release(fused)
    body = "\n".join(lines)
    used = {name: float(key) for key, name in constants.items() if re.search(rf"\b{name}\b", body)}
    # the program is made once per dtype and device of the inputs, with its constants as 0-dim tensors of those
    source = (f"def make({', '.join(used)}):  # " + ", ".join(f"{n} = {v!r}" for n, v in used.items()) + "\n"
              + "\n".join("    " + line for line in lines) + "\n    return generated\n")
    namespace: dict = {"torch": torch}
    exec(compile(source, f"<casadi_to_torch {fun.name()}>", "exec"), namespace)  # noqa: S102 (generated above)
    make, programs = namespace["make"], {}

    def torch_fun(*inputs) -> list:
        if len(inputs) != n_in:
            raise ValueError(f"{fun.name()}: expected {n_in} inputs, got {len(inputs)}")
        first = inputs[0][0] if entries else inputs[0]
        key = (first.dtype, first.device)
        generated = programs.get(key)
        if generated is None:
            with torch.inference_mode(False):  # normal tensors even when first called in inference mode:
                # autograd may save them later (a program that autograd differentiates)
                generated = programs[key] = make(*(torch.tensor(v, dtype=first.dtype, device=first.device)
                                                   for v in used.values()))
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
