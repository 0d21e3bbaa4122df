"""A problem as plain data: what pickling, dataset files and model files hold.

:func:`problem_to_spec` writes a :class:`~octoolbox.ControlAffineProblem` as a dict of plain
Python values (str, int, float, lists): the dynamics as the instruction list of their CasADi
SX Function (CasADi's own operation codes, work-slot indices and constants, read off
``Function.instruction_*``), the weights, bounds, targets and grid as numbers.
:func:`problem_from_spec` replays the instructions with ``casadi.SX.unary`` and
``casadi.SX.binary`` on fresh symbols and checks the rebuilt problem's fingerprint.

Nothing in a spec names code: no Python pickle, no CasADi function call nodes, no external
libraries (a serialised CasADi Function may reference a shared library that deserialising
it would load, so that form is not used in files). A spec can be stored as JSON (dataset
files) or in a ``torch.load(weights_only=True)`` payload (model files), and loading either
cannot run code.
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

from .exceptions import ArtifactError

__all__ = ["SPEC_VERSION", "problem_from_spec", "problem_to_spec"]

#: Version of the spec layout; :func:`problem_from_spec` refuses others.
SPEC_VERSION = 1
_ARRAYS = ("Q", "R", "u_min", "u_max", "x_target", "u_target")
# Operations that would make a spec reference code or other Functions: refused both ways.
_REFUSED = {getattr(ca, name) for name in ("OP_CALL", "OP_PARAMETER") if hasattr(ca, name)}


def expression_to_ops(x: ca.SX, u: ca.SX, expr: ca.SX) -> list[list]:
    """The instruction list of ``Function([x, u], [expr])`` as plain lists.

    Each entry is ``[op, inputs, outputs, constant]``: CasADi's operation code, the work
    slots (or, for ``OP_INPUT``, the input index and entry; for ``OP_OUTPUT``, the output
    index and entry) and the constant of an ``OP_CONST`` (else 0.0).
    """
    fun = ca.Function("xdot", [x, u], [expr], {"live_variables": False})
    ops = []
    for k in range(fun.n_instructions()):
        op = int(fun.instruction_id(k))
        if op in _REFUSED:
            raise ValueError(f"xdot: contains a CasADi operation ({op}) that calls another Function; "
                             "inline it (build xdot from SX operations only)")
        constant = float(fun.instruction_constant(k)) if op == ca.OP_CONST else 0.0
        ops.append([op, [int(i) for i in fun.instruction_input(k)], [int(i) for i in fun.instruction_output(k)], constant])
    return ops


def expression_from_ops(ops: Any, x: ca.SX, u: ca.SX, n_out: int, *, source: str = "spec") -> ca.SX:
    """Replay :func:`expression_to_ops`'s list on the symbols ``x``, ``u``; a column of ``n_out``."""
    inputs = [x, u]
    work: dict[int, ca.SX] = {}
    out = [ca.SX(0.0) for _ in range(n_out)]
    try:
        for op, ins, outs, constant in ops:
            op = int(op)
            if op in _REFUSED:
                raise ValueError(f"operation {op} calls another Function")
            if op == ca.OP_INPUT:
                work[int(outs[0])] = inputs[int(ins[0])][int(ins[1])]
            elif op == ca.OP_OUTPUT:
                if int(outs[0]) != 0:
                    raise ValueError(f"output index {outs[0]}, expected 0")
                out[int(outs[1])] = work[int(ins[0])]
            elif op == ca.OP_CONST:
                work[int(outs[0])] = ca.SX(float(constant))
            elif len(ins) == 1:
                work[int(outs[0])] = ca.SX.unary(op, work[int(ins[0])])
            elif len(ins) == 2:
                work[int(outs[0])] = ca.SX.binary(op, work[int(ins[0])], work[int(ins[1])])
            else:
                raise ValueError(f"operation {op} with {len(ins)} arguments")
    except (KeyError, IndexError, TypeError, ValueError, RuntimeError, NotImplementedError) as exc:
        raise ArtifactError(f"{source}: the stored dynamics are damaged ({type(exc).__name__}: {exc}); "
                            "save the dataset or model again") from None
    return ca.vertcat(*out)


def _plain_array(value: np.ndarray) -> list:
    return np.asarray(value, dtype=float).tolist()


def problem_to_spec(problem) -> dict:
    """``problem`` as a dict of plain values; :func:`problem_from_spec` rebuilds it."""
    return {
        "spec_version": SPEC_VERSION,
        "name": problem.name,
        "nx": problem.nx,
        "nu": problem.nu,
        "xdot_ops": expression_to_ops(problem.x, problem.u, problem.xdot),
        **{k: _plain_array(getattr(problem, k)) for k in _ARRAYS},
        "T": float(problem.T),
        "dt": float(problem.dt),
        "fingerprint": problem.fingerprint,
        **({} if problem.pins_all_final and not problem.terminal_cost.any() else {
            "terminal_cost": _plain_array(problem.terminal_cost),
            "fixed_final": [bool(v) for v in problem.fixed_final],
        }),
    }


def problem_from_spec(spec: Any, *, source: str = "problem spec"):
    """The problem described by ``spec`` (from :func:`problem_to_spec`), on fresh symbols.

    Raises
    ------
    ArtifactError
        ``spec`` is not a spec of this version, is damaged, or rebuilds to another
        fingerprint (the CasADi or NumPy that wrote it differs from this one).
    """
    from .exceptions import ProblemDefinitionError
    from .problem import ControlAffineProblem

    if not isinstance(spec, dict) or spec.get("spec_version") != SPEC_VERSION:
        version = spec.get("spec_version") if isinstance(spec, dict) else type(spec).__name__
        raise ArtifactError(f"{source}: problem spec version {version!r}, this octoolbox reads version {SPEC_VERSION}; "
                            "save it again with this octoolbox")
    try:
        nx, nu = int(spec["nx"]), int(spec["nu"])
        if not (1 <= nx <= 10_000 and 1 <= nu <= 10_000):
            raise ValueError(f"nx = {nx}, nu = {nu}")
        x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        xdot = expression_from_ops(spec["xdot_ops"], x, u, nx, source=source)
        numbers = {k: np.array(spec[k], dtype=float) for k in _ARRAYS}
        for k in ("u_min", "u_max"):  # None in a spec written by hand: unbounded
            numbers[k] = np.where(np.isnan(numbers[k]), -math.inf if k == "u_min" else math.inf, numbers[k])
        if "terminal_cost" in spec:
            numbers["terminal_cost"] = np.array(spec["terminal_cost"], dtype=float)
            numbers["fixed_final"] = [bool(v) for v in spec["fixed_final"]]
        problem = ControlAffineProblem(x, u, xdot, **numbers, T=float(spec["T"]), dt=float(spec["dt"]), name=str(spec["name"]))
    except ArtifactError:
        raise
    except (KeyError, TypeError, ValueError, ProblemDefinitionError) as exc:
        raise ArtifactError(f"{source}: the stored problem is damaged ({type(exc).__name__}: {exc}); "
                            "save the dataset or model again") from None
    if "fingerprint" in spec and problem.fingerprint != spec["fingerprint"]:
        raise ArtifactError(
            f"{source}: problem {spec['name']!r} rebuilt with fingerprint {problem.fingerprint[:16]}..., expected "
            f"{str(spec['fingerprint'])[:16]}...: the casadi ({ca.__version__}) or numpy here differs from the one "
            "that wrote it; install the same versions"
        )
    return problem


_CACHE: dict[tuple[str, str], Any] = {}
_CACHE_SIZE = 8


def unpickle_problem(spec: dict):
    """``pickle``'s way back (see ``ControlAffineProblem.__reduce__``): per process, each
    problem is rebuilt once (with its CasADi functions) and shared by later unpicklings."""
    key = (str(spec.get("fingerprint")), str(spec.get("name")))
    problem = _CACHE.get(key)
    if problem is None:
        problem = problem_from_spec(spec)
        while len(_CACHE) >= _CACHE_SIZE:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = problem
    return problem
