"""Declaration of a control-affine optimal control problem.

A :class:`ControlAffineProblem` is immutable and validated when it is built:
every check raises a specific subclass of
:class:`~octoolbox.exceptions.ProblemDefinitionError` (a ``ValueError``) that
names the argument, the expected and the actual value, and the fix.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from dataclasses import KW_ONLY, dataclass
from typing import Any, Sequence

import casadi as ca
import numpy as np

from .exceptions import (
    BoundsError,
    FreeSymbolError,
    NonFiniteError,
    NotAffineError,
    NotDefiniteError,
    NotEquilibriumError,
    NotSymmetricError,
    ProblemDefinitionError,
    ShapeError,
)

__all__ = ["ControlAffineProblem"]

_EQUILIBRIUM_TOL = 1e-8


def _short(expr: Any, limit: int = 80) -> str:
    text = str(expr)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _symbol_vector(value: Any, arg: str) -> ca.SX:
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
            f"{arg}: every entry must be a distinct free symbol, got {_short(value)}; "
            f"declare it with casadi.SX.sym('{arg}', n) and build expressions from it"
        )
    return value


def _is_symbolic(value: Any, depth: int = 0) -> bool:
    """Whether ``value`` (a CasADi matrix, or a list, tuple or object array of them) holds
    a symbolic entry; numpy would silently turn such an entry into NaN."""
    if isinstance(value, (ca.SX, ca.MX)):
        return not value.is_constant()
    if depth < 3 and isinstance(value, (list, tuple)):
        return any(_is_symbolic(v, depth + 1) for v in value)
    if depth < 3 and isinstance(value, np.ndarray) and value.dtype == object:
        return any(_is_symbolic(v, depth + 1) for v in value.flat)
    return False


def _stack_rows(xdot: Any) -> Any:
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


def _piecewise_in_u(x: ca.SX, u: ca.SX, xdot: ca.SX) -> list[int]:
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


def _index(mask: np.ndarray) -> tuple[int, ...]:
    """The first True position of ``mask`` as plain ints (``(0, 1)``, not ``(np.int64(0), ...)``)."""
    return tuple(int(i) for i in np.argwhere(mask)[0])


def _float_array(value: Any, arg: str, shape: tuple[int, ...], *, allow_inf: bool = False) -> np.ndarray:
    if value is None:
        raise ProblemDefinitionError(f"{arg}: expected an array of numbers of shape {shape}, got None")
    if _is_symbolic(value):
        raise ProblemDefinitionError(
            f"{arg}: expected numbers of shape {shape}, got the symbolic expression {_short(value)}; "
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
        raise NonFiniteError(f"{arg}: contains NaN at index {_index(np.isnan(arr))}; give finite numbers")
    if not allow_inf and np.isinf(arr).any():
        raise NonFiniteError(
            f"{arg}: contains an infinity at index {_index(np.isinf(arr))}; give finite numbers"
        )
    arr.flags.writeable = False
    return arr


def _check_symmetric(M: np.ndarray, arg: str) -> None:
    scale = max(1.0, float(np.abs(M).max()))
    with np.errstate(over="ignore", invalid="ignore"):  # |M| near the float limit: asym = inf refuses it
        asym = float(np.abs(M - M.T).max())
    if asym > 1e-10 * scale:
        raise NotSymmetricError(
            f"{arg}: expected a symmetric matrix, got max |{arg} - {arg}'| = {asym:.3g}; "
            f"pass ({arg} + {arg}.T) / 2 if that is what you meant"
        )


@dataclass(frozen=True, eq=False, repr=False)
class ControlAffineProblem:
    r"""An infinite-horizon-like, control-affine, quadratic-cost optimal control problem.

    Minimise

    .. math:: J = \int_0^T \tfrac12 (x - x_t)^\top Q (x - x_t) + \tfrac12 (u - u_t)^\top R (u - u_t)\,dt

    subject to :math:`\dot x = f(x) + g(x) u`, :math:`x(0) = x_0`, :math:`x(T) = x_t`,
    :math:`u_{min} \le u \le u_{max}`. The long horizon ``T`` stands in for infinite time.

    Parameters
    ----------
    x : casadi.SX, shape (nx, 1)
        State symbols.
    u : casadi.SX, shape (nu, 1)
        Input symbols.
    xdot : casadi.SX, shape (nx, 1)
        Dynamics, an expression in ``x`` and ``u`` that must be affine in ``u``;
        the split into ``f(x) + g(x) u`` is done here.
    Q : array, shape (nx, nx)
        Symmetric positive semi-definite state weight.
    R : array, shape (nu, nu)
        Symmetric positive definite input weight (need not be diagonal).
    u_min, u_max : array of shape (nu,), scalar or None
        Input bounds; ``None`` or ``-inf``/``+inf`` for unbounded.
    x_target : array, shape (nx,), default 0
    u_target : array, shape (nu,), default 0
        ``(x_target, u_target)`` must be an equilibrium of the dynamics.
    T : float
        Horizon in seconds (the paper: 10).
    dt : float
        Grid step of the uniform output grid (the paper: 0.05); ``T / dt`` must be an integer.
    name : str
        Name used in reports, datasets and models.

    Raises
    ------
    ProblemDefinitionError
        Or one of its subclasses (``ShapeError``, ``NotAffineError``, ``FreeSymbolError``,
        ``NotSymmetricError``, ``NotDefiniteError``, ``NonFiniteError``, ``BoundsError``,
        ``NotEquilibriumError``), all ``ValueError``.
    """

    x: ca.SX
    u: ca.SX
    xdot: ca.SX
    _: KW_ONLY
    Q: Any
    R: Any
    u_min: Any = None
    u_max: Any = None
    x_target: Any = None
    u_target: Any = None
    T: float = 10.0
    dt: float = 0.05
    name: str = "problem"

    def __post_init__(self) -> None:
        set_ = functools.partial(object.__setattr__, self)
        x = _symbol_vector(self.x, "x")
        u = _symbol_vector(self.u, "u")
        nx, nu = x.shape[0], u.shape[0]
        names_x = {s.name() for s in ca.symvar(x)}
        overlap = names_x & {s.name() for s in ca.symvar(u)}
        if overlap:
            raise ProblemDefinitionError(
                f"x and u: share the symbol(s) {sorted(overlap)}; give states and inputs distinct symbols"
            )
        xdot = self.xdot
        if isinstance(xdot, (list, tuple)) or (isinstance(xdot, np.ndarray) and xdot.dtype == object):
            xdot = _stack_rows(xdot)
        if isinstance(xdot, (int, float, np.ndarray, np.number, ca.DM)):
            try:
                xdot = ca.SX(ca.DM(np.asarray(xdot, dtype=float) if isinstance(xdot, np.ndarray) else xdot))
            except (NotImplementedError, TypeError, ValueError, RuntimeError):
                raise ProblemDefinitionError(
                    f"xdot: expected a CasADi SX expression or numbers of shape ({nx}, 1), got "
                    f"{_short(xdot)} ({type(xdot).__name__}); build it from the SX symbols x and u"
                ) from None
        if not isinstance(xdot, ca.SX):
            raise ProblemDefinitionError(
                f"xdot: expected a CasADi SX expression of shape ({nx}, 1), got {type(xdot).__name__}; "
                "build it from the SX symbols x and u"
            )
        if xdot.shape != (nx, 1):
            raise ShapeError(
                f"xdot: expected shape ({nx}, 1) (one equation per state), got shape {xdot.shape}; "
                "stack the state equations with casadi.vertcat"
            )
        # Checked before building the Function: CasADi >= 3.7 refuses free symbols there.
        declared = ca.vertcat(x, u)
        free = sorted(str(s) for s in ca.symvar(xdot) if not ca.depends_on(s, declared))
        if free:
            raise FreeSymbolError(
                f"xdot: depends on symbol(s) {free} that are neither x nor u; "
                "substitute numbers for parameters (casadi.substitute) or make them states or inputs"
            )
        fun = ca.Function("xdot", [x, u], [xdot])
        g_expr = ca.jacobian(xdot, u)
        for i in range(nx):
            if ca.depends_on(g_expr[i, :], u):
                raise NotAffineError(
                    f"xdot: state equation {i} (xdot[{i}] = {_short(xdot[i])}) is not affine in u; "
                    "octoolbox needs xdot = f(x) + g(x) u: introduce the nonlinearity as a state "
                    "(e.g. an actuator state) or linearise it in u"
                )
        switching = _piecewise_in_u(x, u, xdot)
        if switching:
            i = switching[0]
            raise NotAffineError(
                f"xdot: state equation {i} (xdot[{i}] = {_short(xdot[i])}) is not affine in u: u passes through "
                "a piecewise-constant operation (floor, ceil, sign, fmod, a comparison or an if_else condition), "
                "whose derivative is zero; octoolbox needs xdot = f(x) + g(x) u: make such switching depend on "
                "x only"
            )
        set_("x", x)
        set_("u", u)
        set_("xdot", xdot)

        Q = _float_array(self.Q, "Q", (nx, nx))
        _check_symmetric(Q, "Q")
        q_min = float(np.linalg.eigvalsh(Q).min())
        if q_min < -1e-10 * max(1.0, float(np.abs(Q).max())):
            raise NotDefiniteError(
                f"Q: expected a positive semi-definite matrix, got smallest eigenvalue {q_min:.3g}; "
                "state weights must not reward deviation from the target"
            )
        R = _float_array(self.R, "R", (nu, nu))
        _check_symmetric(R, "R")
        r_min = float(np.linalg.eigvalsh(R).min())
        if r_min <= 1e-12 * max(1.0, float(np.abs(R).max())):
            raise NotDefiniteError(
                f"R: expected a positive definite matrix, got smallest eigenvalue {r_min:.3g}; "
                "every input needs a positive cost (make R's eigenvalues > 0)"
            )
        set_("Q", Q)
        set_("R", R)

        u_min = _float_array(-np.inf if self.u_min is None else self.u_min, "u_min", (nu,), allow_inf=True)
        u_max = _float_array(np.inf if self.u_max is None else self.u_max, "u_max", (nu,), allow_inf=True)
        if np.isposinf(u_min).any():
            raise BoundsError(f"u_min: +inf at index {int(np.argmax(np.isposinf(u_min)))}; use -inf or None for no lower bound")
        if np.isneginf(u_max).any():
            raise BoundsError(f"u_max: -inf at index {int(np.argmax(np.isneginf(u_max)))}; use +inf or None for no upper bound")
        bad = np.flatnonzero(u_min > u_max)
        if bad.size:
            i = int(bad[0])
            raise BoundsError(
                f"u_min, u_max: expected u_min <= u_max, got u_min[{i}] = {u_min[i]} > u_max[{i}] = {u_max[i]}; "
                "swap them or fix the bounds"
            )
        set_("u_min", u_min)
        set_("u_max", u_max)

        x_target = _float_array(0.0 if self.x_target is None else self.x_target, "x_target", (nx,))
        u_target = _float_array(0.0 if self.u_target is None else self.u_target, "u_target", (nu,))
        outside = np.flatnonzero((u_target < u_min) | (u_target > u_max))
        if outside.size:
            i = int(outside[0])
            raise BoundsError(
                f"u_target: u_target[{i}] = {u_target[i]} lies outside [u_min[{i}], u_max[{i}]] = "
                f"[{u_min[i]}, {u_max[i]}]; the target must be reachable and holdable within the bounds"
            )
        set_("x_target", x_target)
        set_("u_target", u_target)

        for arg in ("T", "dt"):
            value = getattr(self, arg)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
                raise ProblemDefinitionError(f"{arg}: expected a positive number, got {value!r}")
            if not np.isfinite(value):
                raise NonFiniteError(f"{arg}: expected a finite positive number, got {value}")
            if value <= 0:
                raise ProblemDefinitionError(f"{arg}: expected a positive number, got {value}")
            set_(arg, float(value))
        steps = self.T / self.dt
        if not np.isfinite(steps):  # round() of an overflowed ratio would raise OverflowError
            raise ProblemDefinitionError(
                f"T, dt: T / dt overflows (T = {self.T}, dt = {self.dt}); choose dt = T / N with a moderate N"
            )
        if abs(steps - round(steps)) > 1e-9 * max(1.0, steps) or round(steps) < 1:
            raise ProblemDefinitionError(
                f"T, dt: T / dt must be a positive integer (the number of grid intervals), got "
                f"T = {self.T}, dt = {self.dt}, T / dt = {steps:.6g}; choose dt = T / N"
            )
        if not isinstance(self.name, str) or not self.name.strip():
            raise ProblemDefinitionError(f"name: expected a non-empty string, got {self.name!r}")

        residual = np.array(fun(x_target, u_target), dtype=float).ravel()
        if not np.isfinite(residual).all():
            raise NonFiniteError(
                f"xdot: evaluates to {residual} at (x_target, u_target) = ({x_target}, {u_target}); "
                "the dynamics must be finite at the target"
            )
        scale = 1.0 + float(np.abs(x_target).max(initial=0.0)) + float(np.abs(u_target).max(initial=0.0))
        if np.abs(residual).max() > _EQUILIBRIUM_TOL * scale:
            raise NotEquilibriumError(
                f"x_target, u_target: expected an equilibrium (xdot = 0), got xdot = {residual} at "
                f"x_target = {x_target}, u_target = {u_target}; choose u_target that holds x_target "
                "there, or a different x_target"
            )

    # ------------------------------------------------------------------ sizes
    @property
    def nx(self) -> int:
        """Number of states."""
        return int(self.x.shape[0])

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return int(self.u.shape[0])

    @property
    def N(self) -> int:
        """Number of grid intervals ``T / dt``."""
        return int(round(self.T / self.dt))

    @property
    def t_grid(self) -> np.ndarray:
        """Uniform output grid, shape (N + 1,)."""
        return np.linspace(0.0, self.T, self.N + 1)

    @property
    def is_bounded(self) -> bool:
        """Whether any input bound is finite."""
        return bool(np.isfinite(self.u_min).any() or np.isfinite(self.u_max).any())

    @property
    def R_is_diagonal(self) -> bool:
        """Whether ``R`` is diagonal (then the box QP's solution is a per-input clip)."""
        return bool(np.count_nonzero(self.R - np.diag(np.diag(self.R))) == 0)

    # ---------------------------------------------------------- derived data
    @functools.cached_property
    def f_expr(self) -> ca.SX:
        """Drift ``f(x)``, shape (nx, 1)."""
        return ca.substitute(self.xdot, self.u, ca.SX.zeros(self.nu))

    @functools.cached_property
    def g_expr(self) -> ca.SX:
        """Input matrix ``g(x)``, shape (nx, nu)."""
        return ca.jacobian(self.xdot, self.u)

    @functools.cached_property
    def pmp(self):
        """The derived Pontryagin conditions (:class:`~octoolbox.PMPConditions`), built once."""
        from .pmp import derive_pmp

        return derive_pmp(self)

    @functools.cached_property
    def fingerprint(self) -> str:
        """SHA-256 of the symbolic definition (dynamics with canonical symbol names, weights,
        bounds, targets and grid); the name is not part of it."""
        xs = ca.SX.sym("x", self.nx)
        us = ca.SX.sym("u", self.nu)
        expr = ca.substitute(self.xdot, ca.vertcat(self.x, self.u), ca.vertcat(xs, us))
        h = hashlib.sha256()
        h.update(str(expr).encode())
        for arr in (self.Q, self.R, self.u_min, self.u_max, self.x_target, self.u_target):
            h.update(np.ascontiguousarray(arr, dtype=float).tobytes())
        h.update(np.array([self.T, self.dt]).tobytes())
        return h.hexdigest()

    @functools.cached_property
    def unbounded_fingerprint(self) -> str:
        """Fingerprint of this problem without input bounds: what a co-state dataset or
        model depends on (they are made from unconstrained solutions)."""
        return (self.unbounded() if self.is_bounded else self).fingerprint

    def replace(self, **changes: Any) -> "ControlAffineProblem":
        """Return a validated copy with ``changes`` applied, e.g. ``problem.replace(u_max=1.0)``.

        Raises ``TypeError`` for an unknown field and the usual declaration errors for bad values.
        """
        unknown = set(changes) - {f.name for f in dataclasses.fields(self) if f.name != "_"}
        if unknown:
            raise TypeError(
                f"replace: unknown field(s) {sorted(unknown)}; valid fields are "
                f"{[f.name for f in dataclasses.fields(self) if f.name != '_']}"
            )
        return dataclasses.replace(self, **changes)

    def bounded(self, u_min: Sequence[float] | float | None, u_max: Sequence[float] | float | None) -> "ControlAffineProblem":
        """Shorthand for ``replace(u_min=u_min, u_max=u_max)``."""
        return self.replace(u_min=u_min, u_max=u_max)

    def unbounded(self) -> "ControlAffineProblem":
        """Copy with the input bounds removed."""
        return self.replace(u_min=None, u_max=None)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ControlAffineProblem):
            return NotImplemented
        return self.fingerprint == other.fingerprint and self.name == other.name

    def __hash__(self) -> int:
        return hash((self.fingerprint, self.name))

    def __repr__(self) -> str:
        bounds = f", u in [{self.u_min}, {self.u_max}]" if self.is_bounded else ""
        return f"ControlAffineProblem(name={self.name!r}, nx={self.nx}, nu={self.nu}, T={self.T}, dt={self.dt}{bounds})"
