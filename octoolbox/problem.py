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
    ProblemDefinitionError,
    ShapeError,
)
from .validation import (check_semidefinite, check_symmetric, float_array, is_diagonal, is_number, piecewise_in_u, short,
                         stack_rows, symbol_vector)

__all__ = ["ControlAffineProblem"]

_EQUILIBRIUM_TOL = 1e-8

@dataclass(frozen=True, eq=False, repr=False)
class ControlAffineProblem:
    r"""An infinite-horizon-like, control-affine, quadratic-cost optimal control problem.

    Minimise

    .. math:: J = \int_0^T \tfrac12 (x - x_t)^\top Q (x - x_t) + \tfrac12 (u - u_t)^\top R (u - u_t)\,dt
              + \tfrac12 (x(T) - x_t)^\top S (x(T) - x_t)

    subject to :math:`\dot x = f(x) + g(x) u`, :math:`x(0) = x_0`, :math:`x_i(T) = x_{t,i}` for
    the pinned states (by default all, and then :math:`S` plays no role),
    :math:`u_{min} \le u \le u_{max}`. The long horizon ``T`` stands in for infinite time.
    The free final states get the transversality condition :math:`\lambda_i(T) = (S (x(T) - x_t))_i`.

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
    terminal_cost : array, shape (nx, nx), optional
        Symmetric positive semi-definite terminal weight ``S`` (default 0).
    fixed_final : bool or array of bool, shape (nx,), optional
        Which states are pinned to ``x_target`` at ``T``. Default: all of them without a
        ``terminal_cost`` (the fixed-final-state problem), none with one (``x(T)`` free).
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
    terminal_cost: Any = None
    fixed_final: Any = None
    T: float = 10.0
    dt: float = 0.05
    name: str = "problem"

    def __post_init__(self) -> None:
        set_ = functools.partial(object.__setattr__, self)
        x = symbol_vector(self.x, "x")
        u = symbol_vector(self.u, "u")
        nx, nu = x.shape[0], u.shape[0]
        names_x = {s.name() for s in ca.symvar(x)}
        overlap = names_x & {s.name() for s in ca.symvar(u)}
        if overlap:
            raise ProblemDefinitionError(
                f"x and u: share the symbol(s) {sorted(overlap)}; give states and inputs distinct symbols"
            )
        xdot = self.xdot
        if isinstance(xdot, (list, tuple)) or (isinstance(xdot, np.ndarray) and xdot.dtype == object):
            xdot = stack_rows(xdot)
        if isinstance(xdot, (int, float, np.ndarray, np.number, ca.DM)):
            try:
                xdot = ca.SX(ca.DM(np.asarray(xdot, dtype=float) if isinstance(xdot, np.ndarray) else xdot))
            except (NotImplementedError, TypeError, ValueError, RuntimeError):
                raise ProblemDefinitionError(
                    f"xdot: expected a CasADi SX expression or numbers of shape ({nx}, 1), got "
                    f"{short(xdot)} ({type(xdot).__name__}); build it from the SX symbols x and u"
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
                    f"xdot: state equation {i} (xdot[{i}] = {short(xdot[i])}) is not affine in u; "
                    "octoolbox needs xdot = f(x) + g(x) u: introduce the nonlinearity as a state "
                    "(e.g. an actuator state) or linearise it in u"
                )
        switching = piecewise_in_u(x, u, xdot)
        if switching:
            i = switching[0]
            raise NotAffineError(
                f"xdot: state equation {i} (xdot[{i}] = {short(xdot[i])}) is not affine in u: u passes through "
                "a piecewise-constant operation (floor, ceil, sign, fmod, a comparison or an if_else condition), "
                "whose derivative is zero; octoolbox needs xdot = f(x) + g(x) u: make such switching depend on "
                "x only"
            )
        set_("x", x)
        set_("u", u)
        set_("xdot", xdot)

        Q = float_array(self.Q, "Q", (nx, nx))
        check_symmetric(Q, "Q")
        check_semidefinite(Q, "Q", "state weights must not reward deviation from the target")
        R = float_array(self.R, "R", (nu, nu))
        check_symmetric(R, "R")
        r_min = float(np.linalg.eigvalsh(R).min())
        if r_min <= 1e-12 * max(1.0, float(np.abs(R).max())):
            raise NotDefiniteError(
                f"R: expected a positive definite matrix, got smallest eigenvalue {r_min:.3g}; "
                "every input needs a positive cost (make R's eigenvalues > 0)"
            )
        set_("Q", Q)
        set_("R", R)

        u_min = float_array(-np.inf if self.u_min is None else self.u_min, "u_min", (nu,), allow_inf=True)
        u_max = float_array(np.inf if self.u_max is None else self.u_max, "u_max", (nu,), allow_inf=True)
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

        x_target = float_array(0.0 if self.x_target is None else self.x_target, "x_target", (nx,))
        u_target = float_array(0.0 if self.u_target is None else self.u_target, "u_target", (nu,))
        outside = np.flatnonzero((u_target < u_min) | (u_target > u_max))
        if outside.size:
            i = int(outside[0])
            raise BoundsError(
                f"u_target: u_target[{i}] = {u_target[i]} lies outside [u_min[{i}], u_max[{i}]] = "
                f"[{u_min[i]}, {u_max[i]}]; the target must be reachable and holdable within the bounds"
            )
        set_("x_target", x_target)
        set_("u_target", u_target)
        self._set_terminal(set_, nx)

        for arg in ("T", "dt"):
            value = getattr(self, arg)
            if not is_number(value):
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

    def _set_terminal(self, set_, nx: int) -> None:
        if self.terminal_cost is None:
            S = np.zeros((nx, nx))
            S.flags.writeable = False
        else:
            S = float_array(self.terminal_cost, "terminal_cost", (nx, nx))
            check_symmetric(S, "terminal_cost")
            check_semidefinite(S, "terminal_cost", "a terminal weight must not reward deviation from the target")
        fixed = self.fixed_final
        if fixed is None:
            fixed = self.terminal_cost is None
        arr = np.asarray(fixed, dtype=object)
        if arr.ndim == 0:
            arr = np.full(nx, arr.item(), dtype=object)
        if arr.shape != (nx,) or not all(isinstance(v, (bool, np.bool_)) for v in arr):
            raise ShapeError(
                f"fixed_final: expected a bool or {nx} bools (True pins that state to x_target at T), got "
                f"{short(self.fixed_final)}; e.g. fixed_final=[True] * {nx}"
            )
        fixed = np.array([bool(v) for v in arr])
        fixed.flags.writeable = False
        set_("terminal_cost", S)
        set_("fixed_final", fixed)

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
    def pins_all_final(self) -> bool:
        """Whether every state is pinned to the target at ``T`` (the default problem)."""
        return bool(self.fixed_final.all())

    @property
    def has_terminal_cost(self) -> bool:
        """Whether a free final state carries terminal cost (``S`` acts on it)."""
        free = ~self.fixed_final
        return bool(np.abs(self.terminal_cost[np.ix_(free, free)]).max(initial=0.0) > 0.0)

    def terminal_value(self, x_T: np.ndarray) -> float:
        """The terminal cost ``1/2 (x(T) - x_t)' S (x(T) - x_t)`` (0 on pinned states)."""
        dx = np.where(self.fixed_final, 0.0, np.asarray(x_T, dtype=float) - self.x_target)
        return float(0.5 * dx @ self.terminal_cost @ dx)

    @property
    def R_is_diagonal(self) -> bool:
        """Whether ``R`` is diagonal (then the box QP's solution is a per-input clip)."""
        return is_diagonal(self.R)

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
        if not self.pins_all_final or np.any(self.terminal_cost):  # (so default problems keep their fingerprint)
            h.update(b"terminal")
            h.update(np.ascontiguousarray(self.terminal_cost, dtype=float).tobytes())
            h.update(self.fixed_final.astype(np.uint8).tobytes())
        return h.hexdigest()

    @functools.cached_property
    def unbounded_fingerprint(self) -> str:
        """Fingerprint of this problem without input bounds: what a co-state dataset or
        model depends on (they are made from unconstrained solutions)."""
        return (self.unbounded() if self.is_bounded else self).fingerprint

    def matches(self, fingerprint: str) -> bool:
        """Whether data or a model made with ``fingerprint`` applies to this problem.

        Unconstrained data and models carry :attr:`unbounded_fingerprint` (they serve the
        problem with any bounds); constrained ones carry the bounded problem's
        :attr:`fingerprint` (they serve exactly those bounds).
        """
        return fingerprint in (self.fingerprint, self.unbounded_fingerprint)

    def replace(self, **changes: Any) -> "ControlAffineProblem":
        """Return a validated copy with ``changes`` applied, e.g. ``problem.replace(u_max=1.0)``.

        As in the declaration, ``replace(terminal_cost=S)`` without ``fixed_final`` frees ``x(T)``.

        Raises ``TypeError`` for an unknown field and the usual declaration errors for bad values.
        """
        unknown = set(changes) - {f.name for f in dataclasses.fields(self) if f.name != "_"}
        if unknown:
            raise TypeError(
                f"replace: unknown field(s) {sorted(unknown)}; valid fields are "
                f"{[f.name for f in dataclasses.fields(self) if f.name != '_']}"
            )
        if "terminal_cost" in changes and "fixed_final" not in changes:
            changes["fixed_final"] = None  # as when declared: a terminal cost frees x(T)
        return dataclasses.replace(self, **changes)

    def bounded(self, u_min: Sequence[float] | float | None, u_max: Sequence[float] | float | None) -> "ControlAffineProblem":
        """Shorthand for ``replace(u_min=u_min, u_max=u_max)``."""
        return self.replace(u_min=u_min, u_max=u_max)

    def unbounded(self) -> "ControlAffineProblem":
        """Copy with the input bounds removed (built once per problem; ``self`` if unbounded)."""
        return self._unbounded

    @functools.cached_property
    def _unbounded(self) -> "ControlAffineProblem":
        return self.replace(u_min=None, u_max=None) if self.is_bounded else self

    # ------------------------------------------------------------ as data
    def to_spec(self) -> dict:
        """This problem as plain data (see :mod:`octoolbox.serialize`): what dataset and
        model files store and what pickling sends; :meth:`from_spec` rebuilds it."""
        from .serialize import problem_to_spec

        return problem_to_spec(self)

    @classmethod
    def from_spec(cls, spec: dict) -> "ControlAffineProblem":
        """The problem :meth:`to_spec` wrote, on fresh symbols, with the same fingerprint."""
        from .serialize import problem_from_spec

        return problem_from_spec(spec)

    def __reduce__(self):
        # CasADi expressions do not pickle: a problem travels as its spec and is rebuilt
        # (once per process, see octoolbox.serialize.unpickle_problem) on the other side.
        from .serialize import unpickle_problem

        return unpickle_problem, (self.to_spec(),)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ControlAffineProblem):
            return NotImplemented
        return self.fingerprint == other.fingerprint and self.name == other.name

    def __hash__(self) -> int:
        return hash((self.fingerprint, self.name))

    def __repr__(self) -> str:
        bounds = f", u in [{self.u_min}, {self.u_max}]" if self.is_bounded else ""
        return f"ControlAffineProblem(name={self.name!r}, nx={self.nx}, nu={self.nu}, T={self.T}, dt={self.dt}{bounds})"
