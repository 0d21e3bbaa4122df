"""Argument checks, in one place: problem declarations, states, batches of initial
states, time grids and counts.

Every check raises a ``ValueError`` (or a subclass from :mod:`octoolbox.exceptions`) whose
message names the argument, the expected and the actual value or shape, and the fix.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import casadi as ca
import numpy as np

from .exceptions import NonFiniteError, NotDefiniteError, NotSymmetricError, ProblemDefinitionError, ShapeError

__all__ = [
    "check_grid", "check_state", "check_substeps", "check_symmetric", "check_x0", "check_x0s", "float_array",
    "is_integer", "is_symbolic", "piecewise_in_u", "positive_int", "stack_rows", "symbol_vector",
]


# ----------------------------------------------------------------- declarations


def short(expr: Any, limit: int = 80) -> str:
    text = str(expr)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def symbol_vector(value: Any, arg: str) -> ca.SX:
    if isinstance(value, ca.MX):
        raise ProblemDefinitionError(
            f"{arg}: expected a CasADi SX symbol, got an MX; declare it with "
            f"casadi.SX.sym('{arg}', n)"
        )
    if not isinstance(value, ca.SX):
        raise ProblemDefinitionError(
            f"{arg}: expected a CasADi SX column of symbols, got {type(value).__name__}; "
            f"declare it with casadi.SX.sym('{arg}', n)"
        )
    if value.shape[1] != 1 or value.shape[0] < 1:
        raise ShapeError(
            f"{arg}: expected a column vector of shape (n, 1) with n >= 1, got shape "
            f"{value.shape}; declare it with casadi.SX.sym('{arg}', n)"
        )
    # A sparse column passes is_valid_input (its structural zeros are no symbols), and a
    # repeated symbol does too, but CasADi refuses to build a Function from it.
    if not value.is_valid_input() or not value.is_dense() or len(ca.symvar(value)) != value.shape[0]:
        raise ProblemDefinitionError(
            f"{arg}: every entry must be a distinct free symbol, got {short(value)}; "
            f"declare it with casadi.SX.sym('{arg}', n) and build expressions from it"
        )
    return value


def is_symbolic(value: Any, depth: int = 0) -> bool:
    """Whether ``value`` (a CasADi matrix, or a list, tuple or object array of them) holds
    a symbolic entry; numpy would silently turn such an entry into NaN."""
    if isinstance(value, (ca.SX, ca.MX)):
        return not value.is_constant()
    if depth < 3 and isinstance(value, (list, tuple)):
        return any(is_symbolic(v, depth + 1) for v in value)
    if depth < 3 and isinstance(value, np.ndarray) and value.dtype == object:
        return any(is_symbolic(v, depth + 1) for v in value.flat)
    return False


def stack_rows(xdot: Any) -> Any:
    """``xdot`` given as a list, tuple or object array of expressions, stacked into one column."""
    entries = list(xdot.ravel()) if isinstance(xdot, np.ndarray) else list(xdot)
    try:
        return ca.vertcat(*entries)
    except (NotImplementedError, TypeError, RuntimeError):
        kinds = sorted({type(e).__name__ for e in entries})
        raise ProblemDefinitionError(
            f"xdot: cannot stack the given entries (of types {kinds}) into one column; give CasADi SX "
            "expressions of x and u, or numbers, and no MX or strings"
        ) from None


# CasADi operations that are piecewise constant in an argument (or select by it): u passing
# through one of them makes xdot non-affine in u although its jacobian in u can be zero
# (d floor(u)/du = 0), so the jacobian test alone would accept it.
_PIECEWISE_ALL = {getattr(ca, f"OP_{n}") for n in ("FLOOR", "CEIL", "SIGN", "FMOD", "REMAINDER", "LT", "LE",
                                                      "EQ", "NE", "NOT", "AND", "OR") if hasattr(ca, f"OP_{n}")}
_PIECEWISE_ARG = {ca.OP_IF_ELSE_ZERO: 0, ca.OP_COPYSIGN: 1}  # only the condition / the sign argument


def piecewise_in_u(x: ca.SX, u: ca.SX, xdot: ca.SX) -> list[int]:
    """Rows of ``xdot`` in which ``u`` passes through a piecewise-constant operation."""
    fun = ca.Function("xdot_ops", [x, u], [xdot], {"live_variables": False})
    in_u, bad, rows = set(), set(), set()  # work slots: depending on u / downstream of such an op
    nz_rows = xdot.sparsity().row()
    for k in range(fun.n_instructions()):
        op, args, out = fun.instruction_id(k), fun.instruction_input(k), fun.instruction_output(k)
        if op == ca.OP_INPUT:
            if args[0] == 1:
                in_u.add(out[0])
            continue
        if op == ca.OP_OUTPUT:
            if args[0] in bad:
                rows.add(int(nz_rows[out[1]]))
            continue
        if not args:
            continue
        if op in _PIECEWISE_ALL:
            watched = args
        elif op in _PIECEWISE_ARG:
            watched = args[_PIECEWISE_ARG[op] : _PIECEWISE_ARG[op] + 1]
        else:
            watched = ()
        if any(a in bad for a in args) or any(a in in_u for a in watched):
            bad.update(out)
        if any(a in in_u for a in args):
            in_u.update(out)
    return sorted(rows)


def is_diagonal(M) -> bool:
    """Whether the off-diagonal entries of the square ``M`` are all zero: structurally for a
    CasADi SX matrix (an expression that is not identically zero counts as nonzero), by value
    for a numeric one."""
    if isinstance(M, ca.SX):
        n = M.shape[0]
        return all(M[i, j].is_zero() for i in range(n) for j in range(n) if i != j)
    M = np.asarray(M, dtype=float)
    return bool(np.count_nonzero(M - np.diag(np.diag(M))) == 0)


def first_index(mask: np.ndarray) -> tuple[int, ...]:
    """The first True position of ``mask`` as plain ints (``(0, 1)``, not ``(np.int64(0), ...)``)."""
    return tuple(int(i) for i in np.argwhere(mask)[0])


def float_array(value: Any, arg: str, shape: tuple[int, ...], *, allow_inf: bool = False) -> np.ndarray:
    if value is None:
        raise ProblemDefinitionError(f"{arg}: expected an array of numbers of shape {shape}, got None")
    if is_symbolic(value):
        raise ProblemDefinitionError(
            f"{arg}: expected numbers of shape {shape}, got the symbolic expression {short(value)}; "
            "weights, bounds and targets are numeric constants: give numbers (or casadi.evalf of a constant)"
        )
    try:  # (not on CasADi matrices, which warn when given to a numpy function)
        complex_values = not isinstance(value, (ca.SX, ca.MX, ca.DM)) and bool(np.iscomplexobj(value))
    except (TypeError, ValueError):  # ragged and other non-arrays: the conversion below says why
        complex_values = False
    if complex_values:  # numpy would drop the imaginary part with only a warning
        raise ProblemDefinitionError(
            f"{arg}: expected real numbers of shape {shape}, got complex values; give the real part "
            "(numpy.real) if that is what you meant"
        )
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ProblemDefinitionError(
            f"{arg}: expected an array of numbers of shape {shape}, got {value!r} ({exc})"
        ) from None
    if arr.ndim == 0 and int(np.prod(shape)) == 1:
        arr = arr.reshape(shape)
    elif arr.ndim == 0 and len(shape) == 1:
        arr = np.full(shape, float(arr))
    if arr.shape != shape:
        raise ShapeError(f"{arg}: expected shape {shape}, got shape {arr.shape}")
    if np.isnan(arr).any():
        raise NonFiniteError(f"{arg}: contains NaN at index {first_index(np.isnan(arr))}; give finite numbers")
    if not allow_inf and np.isinf(arr).any():
        raise NonFiniteError(
            f"{arg}: contains an infinity at index {first_index(np.isinf(arr))}; give finite numbers"
        )
    arr.flags.writeable = False
    return arr


def check_symmetric(M: np.ndarray, arg: str) -> None:
    scale = max(1.0, float(np.abs(M).max()))
    with np.errstate(over="ignore", invalid="ignore"):  # |M| near the float limit: asym = inf refuses it
        asym = float(np.abs(M - M.T).max())
    if asym > 1e-10 * scale:
        raise NotSymmetricError(
            f"{arg}: expected a symmetric matrix, got max |{arg} - {arg}'| = {asym:.3g}; "
            f"pass ({arg} + {arg}.T) / 2 if that is what you meant"
        )


def check_semidefinite(M: np.ndarray, arg: str, why: str) -> None:
    """Refuse a symmetric ``M`` with a negative eigenvalue (beyond round-off); ``why`` says what it must not do."""
    smallest = float(np.linalg.eigvalsh(M).min())
    if smallest < -1e-10 * max(1.0, float(np.abs(M).max())):
        raise NotDefiniteError(
            f"{arg}: expected a positive semi-definite matrix, got smallest eigenvalue {smallest:.3g}; {why}"
        )


# ----------------------------------------------------------------- states and grids
def check_x0(problem, x0) -> np.ndarray:
    """``x0`` as a finite float array of shape (nx,), or a ValueError naming it."""
    try:
        arr = np.array(x0, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"x0: expected {problem.nx} numbers, got {x0!r}") from None
    if arr.size != problem.nx:
        raise ValueError(
            f"x0: expected shape ({problem.nx},) for problem {problem.name!r}, got {np.shape(x0)}; "
            f"give one number per state"
        )
    if not np.isfinite(arr).all():
        raise ValueError(f"x0: expected finite numbers, got {arr}; NaN and inf are not initial states")
    return arr


def check_x0s(problem, x0s) -> np.ndarray:
    try:
        arr = np.array(x0s, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"x0s: expected an array of initial states of shape (M, {problem.nx}), got {type(x0s).__name__}") from None
    if arr.ndim == 1 and problem.nx == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[1] != problem.nx or arr.shape[0] < 1:
        raise ValueError(
            f"x0s: expected shape (M, {problem.nx}) with M >= 1 (one initial state per row) for problem "
            f"{problem.name!r}, got shape {arr.shape}; build it with uniform_grid, box_grid or box_random"
        )
    bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
    if bad.size:
        raise ValueError(f"x0s: row {int(bad[0])} is not finite ({arr[bad[0]]}); give finite initial states")
    return arr


def check_state(x: Any, nx: int, arg: str = "x") -> np.ndarray:
    """``x`` as a float array of shape (nx,); ValueError naming ``arg`` if the size is
    wrong or an entry is NaN or infinite."""
    x = np.asarray(x, dtype=float)
    if x.shape != (nx,):
        if x.size != nx:
            raise ValueError(f"{arg}: expected shape ({nx},), got shape {x.shape}; give one number per state")
        x = x.reshape(nx)
    # One dot product catches NaN and inf; only a suspicious result pays for the full check
    # (huge finite states can overflow the dot product).
    if not math.isfinite(x.dot(x)) and not np.isfinite(x).all():
        raise ValueError(
            f"{arg}: the state contains NaN or inf ({x}); the controller cannot act on a non-finite "
            "state: check the simulation or the measurement"
        )
    return x


def check_grid(problem, T, dt) -> tuple[float, float, int]:
    T = problem.T if T is None else T
    dt = problem.dt if dt is None else dt
    T, dt = positive_number(T, "T"), positive_number(dt, "dt")
    K = int(round(T / dt))
    if K < 1 or abs(K * dt - T) > 1e-9 * max(1.0, T):
        raise ValueError(f"T, dt: T / dt must be a positive integer (the number of steps), got T = {T}, dt = {dt}; choose dt = T / K")
    return T, dt, K


def check_substeps(substeps) -> int:
    if not is_integer(substeps) or substeps < 1:
        raise ValueError(f"substeps: expected an integer >= 1, got {substeps!r}")
    return int(substeps)


def is_integer(value) -> bool:
    """Whether ``value`` is an integer (Python or NumPy); a bool is not, though Python counts
    it as one."""
    return not isinstance(value, (bool, np.bool_)) and isinstance(value, (numbers.Integral, np.integer))


def is_number(value) -> bool:
    """Whether ``value`` is a real number (a Python or NumPy integer or float); a bool is not."""
    return not isinstance(value, (bool, np.bool_)) and isinstance(value, (int, float, np.integer, np.floating))


def positive_number(value, arg: str) -> float:
    """``value`` as a float, if it is a finite positive real number (:func:`is_number`), else a
    ``ValueError`` that names ``arg``."""
    if not is_number(value) or not np.isfinite(value) or value <= 0:
        raise ValueError(f"{arg}: expected a finite positive number, got {value!r}")
    return float(value)


def positive_int(value, arg: str) -> int | None:
    if value is None:
        return None
    if not is_integer(value) or value < 1:
        raise ValueError(f"{arg}: expected a positive integer or None, got {value!r}")
    return int(value)
