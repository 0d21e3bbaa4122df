r"""Box-constrained QP backends for the argmin-H step of the controllers.

Every backend solves

.. math:: \min_u \tfrac12 u^\top P u + q^\top u \quad\text{s.t.}\quad lb \le u \le ub

for one fixed positive definite ``P`` (the problem's ``R``) and bounds, and a ``q`` that
changes at every call. They are built once per problem and only ``q`` changes between
calls; the returned ``u`` always lies inside ``[lb, ub]`` (tolerance-level violations of an
iterative solver are projected back into the box). Infinite bounds mean no bound.

* :class:`ClipQP` -- exact and fastest: the per-input clip of ``-P^{-1} q``. That is the
  argmin only for a diagonal ``P`` (or with no finite bound at all).
* :class:`OSQPQP` -- OSQP, set up once, ``q`` updated in place, warm started.
* :class:`QpsolversQP` -- any solver that ``qpsolvers`` knows, by name;
* :func:`active_set_box_qp` -- an exact primal active-set method in NumPy, OSQP's fallback.

:func:`make_box_qp` picks one by name.
"""

from __future__ import annotations

import abc

import numpy as np

from ..exceptions import SolverError, UnsupportedProblemError

__all__ = ["BoxQP", "ClipQP", "OSQPQP", "QpsolversQP", "active_set_box_qp", "make_box_qp"]


def _box_data(P, lb, ub) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    P = np.array(P, dtype=float, ndmin=2)
    n = P.shape[0]
    if P.shape != (n, n):
        raise ValueError(f"P: expected a square matrix, got shape {P.shape}")
    lb = np.broadcast_to(np.asarray(lb, dtype=float), (n,)).copy()
    ub = np.broadcast_to(np.asarray(ub, dtype=float), (n,)).copy()
    if np.isnan(lb).any() or np.isnan(ub).any() or (lb > ub).any():
        raise ValueError(f"lb, ub: expected lb <= ub without NaN, got lb = {lb}, ub = {ub}")
    for arr in (P, lb, ub):
        arr.flags.writeable = False
    return P, lb, ub


class BoxQP(abc.ABC):
    """Interface of a box-QP backend: ``u = qp.solve(q)``.

    Attributes
    ----------
    P : ndarray, shape (nu, nu)
    lb, ub : ndarray, shape (nu,)
    name : str
        The name :func:`make_box_qp` knows it by.
    """

    name: str = ""

    def __init__(self, P, lb, ub):
        self.P, self.lb, self.ub = _box_data(P, lb, ub)
        self.nu = self.P.shape[0]

    @abc.abstractmethod
    def solve(self, q: np.ndarray) -> np.ndarray:
        """The minimiser ``u``, shape (nu,), for the linear term ``q``, shape (nu,).

        ``q`` must be finite (the controllers check it). The result is a new array that
        lies inside ``[lb, ub]``.
        """

    def reset(self) -> None:
        """Forget any warm-start state (a no-op for exact backends)."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(nu={self.nu})"


class ClipQP(BoxQP):
    """Exact box QP by clipping: ``u = clip(-P^{-1} q, lb, ub)``.

    That is the argmin only when ``P`` is diagonal (the problem separates per input), or
    when no bound is finite (then nothing is clipped and ``-P^{-1} q`` is the argmin for
    any ``P``).

    Raises
    ------
    UnsupportedProblemError
        ``P`` is not diagonal and some bound is finite.
    """

    name = "clip"

    def __init__(self, P, lb, ub):
        super().__init__(P, lb, ub)
        diagonal = np.count_nonzero(self.P - np.diag(np.diag(self.P))) == 0
        bounded = bool(np.isfinite(self.lb).any() or np.isfinite(self.ub).any())
        if not diagonal and bounded:
            raise UnsupportedProblemError(
                'qp="clip": the per-input clip is the box-QP argmin only for a diagonal R, and this '
                'problem has a non-diagonal R with finite input bounds; use qp="osqp" (or another QP '
                "solver by name) for this problem"
            )
        self.diagonal = bool(diagonal)
        self._bounded = bounded
        # -P^{-1}, applied as an elementwise product when diagonal.
        self._neg_inv = -1.0 / np.diag(self.P) if diagonal else -np.linalg.inv(self.P)

    def expression(self, q):
        """The solution as a CasADi expression of the linear term ``q`` (SX or MX, (nu, 1)):
        ``clip(-R^{-1} q, lb, ub)``, for building ``q`` and the clip into one compiled call."""
        from .exact_qp import clip_qp_expression

        return clip_qp_expression(q, self.P, self.lb, self.ub)

    def solve(self, q: np.ndarray) -> np.ndarray:
        u = q * self._neg_inv if self.diagonal else self._neg_inv @ q
        if self._bounded:
            np.maximum(u, self.lb, out=u)
            np.minimum(u, self.ub, out=u)
        return u

    def solve_batch(self, Q: np.ndarray) -> np.ndarray:
        """Row-wise solve for ``Q`` of shape (B, nu); returns shape (B, nu)."""
        U = Q * self._neg_inv if self.diagonal else Q @ self._neg_inv.T
        if self._bounded:
            np.maximum(U, self.lb, out=U)
            np.minimum(U, self.ub, out=U)
        return U


def active_set_box_qp(P: np.ndarray, q: np.ndarray, lb: np.ndarray, ub: np.ndarray,
                      u0: np.ndarray | None = None, max_iter: int | None = None) -> np.ndarray:
    """Exact box QP by the primal active-set method (Nocedal & Wright, Alg. 16.3).

    Finite for positive definite ``P``; meant for small ``nu`` and as the fallback of the
    iterative backends, not for the hot path. ``u0`` is a start (projected into the box).
    """
    n = q.size
    u = np.clip(np.zeros(n) if u0 is None else np.asarray(u0, dtype=float), lb, ub)
    # Working set: +1 at the upper bound, -1 at the lower bound, 0 free.
    work = np.where(u <= lb, -1, np.where(u >= ub, 1, 0))
    for _ in range(max_iter or 50 * (n + 1)):
        free = work == 0
        target = u.copy()
        if free.any():
            fixed = ~free
            rhs = q[free] + P[np.ix_(free, fixed)] @ u[fixed]
            target[free] = -np.linalg.solve(P[np.ix_(free, free)], rhs)
        step = target - u
        if np.abs(step).max(initial=0.0) <= 1e-14 * (1.0 + np.abs(u).max(initial=0.0)):
            grad = P @ u + q
            mult = np.where(work == -1, grad, np.where(work == 1, -grad, np.inf))
            i = int(np.argmin(mult))
            if mult[i] >= 0:
                return u
            work[i] = 0
            continue
        alpha, block = 1.0, -1
        for i in np.flatnonzero(free):
            # a bound blocks the step only if it lies closer than alpha * step; comparing
            # before dividing avoids overflow for subnormal steps
            if step[i] < 0 and np.isfinite(lb[i]) and lb[i] - u[i] > alpha * step[i]:
                alpha, block = (lb[i] - u[i]) / step[i], i
            elif step[i] > 0 and np.isfinite(ub[i]) and ub[i] - u[i] < alpha * step[i]:
                alpha, block = (ub[i] - u[i]) / step[i], i
        u = u + alpha * step
        if block >= 0:
            work[block] = -1 if step[block] < 0 else 1
            u[block] = lb[block] if step[block] < 0 else ub[block]
    raise SolverError(f"active_set_box_qp: no convergence in {max_iter or 50 * (n + 1)} iterations for q = {q}")


def _status_name(osqp_module, status_val: int) -> str:
    try:
        return osqp_module.SolverStatus(status_val).name
    except (AttributeError, ValueError):
        return str(status_val)


class OSQPQP(BoxQP):
    """OSQP set up once with ``P`` (upper triangle, CSC), ``A = I``, ``l = lb``, ``u = ub``.

    Each :meth:`solve` only writes the new ``q`` into the existing solver and solves,
    warm started from the previous solution. Tolerances ``eps_abs = eps_rel = 1e-10``
    without polishing: on these tiny problems that reaches the exact argmin to about
    1e-9 relative to ``|q|`` in the ~50 iterations OSQP takes anyway (it checks for
    termination every 25),
    and it keeps OSQP silent (OSQP 1.x prints "Polishing not needed" from C, even with
    ``verbose=False``, whenever polishing finds no active bound). The result is
    projected into ``[lb, ub]``.

    Parameters
    ----------
    P, lb, ub : the QP data (see :class:`BoxQP`).
    eps : float
        ``eps_abs`` and ``eps_rel``.
    max_iter : int
    **settings
        Further OSQP settings, passed to ``setup`` unchanged.

    Attributes
    ----------
    last_iter : int
        OSQP's iterations in the last solve.
    fallbacks : int
        How many solves OSQP did not report ``solved``, also after a retry from a cold start,
        and were answered by the exact :func:`active_set_box_qp` instead (a box QP with
        positive definite ``P`` always has a solution; this takes a hostile ``max_iter`` or
        a badly conditioned ``P``); ``last_fallback_status`` names OSQP's status then.
    """

    name = "osqp"

    def __init__(self, P, lb, ub, *, eps: float = 1e-10, max_iter: int = 10_000, **settings):
        super().__init__(P, lb, ub)
        import osqp
        import scipy.sparse as sp

        self._osqp_module = osqp
        major = int(str(getattr(osqp, "__version__", "1")).split(".")[0])
        polish_key = "polishing" if major >= 1 else "polish"
        options = {"verbose": False, "eps_abs": float(eps), "eps_rel": float(eps), "max_iter": int(max_iter),
                   polish_key: False, "warm_starting": True}
        options.update(settings)
        self._model = osqp.OSQP()
        n = self.nu
        self._model.setup(
            P=sp.csc_matrix(np.triu(self.P)), q=np.zeros(n), A=sp.identity(n, format="csc"),
            l=self.lb.copy(), u=self.ub.copy(), **options,
        )
        status_enum = getattr(osqp, "SolverStatus", None)
        self._solved = int(status_enum.OSQP_SOLVED) if status_enum is not None else int(osqp.constant("OSQP_SOLVED"))
        # OSQP >= 1.0: talk to the compiled solver directly (the same in-place update and
        # solve the public methods do, without their per-call dictionaries and copies).
        ext = getattr(self._model, "_solver", None)
        self._ext = ext if ext is not None and hasattr(ext, "update_data_vec") else None
        self.last_iter = 0
        self.fallbacks = 0
        self.last_fallback_status: str | None = None

    def _solve_once(self, q):
        if self._ext is not None:
            self._ext.update_data_vec(q=q, l=None, u=None)
            self._ext.solve()
            info = self._ext.info
            return info.status_val, info.iter, self._ext.solution.x
        self._model.update(q=q)
        try:
            res = self._model.solve(raise_error=False)
        except TypeError:  # OSQP < 1.0 has no raise_error
            res = self._model.solve()
        return res.info.status_val, res.info.iter, np.array(res.x, dtype=float)

    def solve(self, q: np.ndarray) -> np.ndarray:
        status, self.last_iter, u = self._solve_once(q)
        if status != self._solved:
            self.reset()
            status, self.last_iter, u = self._solve_once(q)
            if status != self._solved:
                self.fallbacks += 1
                self.last_fallback_status = _status_name(self._osqp_module, status)
                u = active_set_box_qp(self.P, np.array(q, dtype=float), self.lb, self.ub,
                                      u0=u if np.isfinite(u).all() else None)
        np.maximum(u, self.lb, out=u)  # the active-set steps, too, may round past a bound
        np.minimum(u, self.ub, out=u)
        return u

    def reset(self) -> None:
        """Cold-start the next solve (zero primal and dual warm start)."""
        self._model.warm_start(x=np.zeros(self.nu), y=np.zeros(self.nu))


class QpsolversQP(BoxQP):
    """Any QP solver that ``qpsolvers`` knows, called through ``qpsolvers.solve_qp``.

    Parameters
    ----------
    P, lb, ub : the QP data (see :class:`BoxQP`).
    solver_name : str
        A name in ``qpsolvers.available_solvers`` (installed) such as ``"quadprog"``.
    **options
        Passed to ``solve_qp`` (solver-specific settings).

    Attributes
    ----------
    fallbacks : int
        How many solves the solver answered with no (finite) solution and the exact
        :func:`active_set_box_qp` answered instead: a box QP with positive definite ``P``
        always has one, and quadprog, for one, gives up on boxes of nearly zero width.

    Raises
    ------
    ValueError
        ``solver_name`` is not installed (the message lists the installed ones).
    """

    def __init__(self, P, lb, ub, solver_name: str, **options):
        super().__init__(P, lb, ub)
        try:
            import qpsolvers
        except ImportError:  # pragma: no cover - qpsolvers is a dependency
            raise ValueError(f"qp={solver_name!r}: needs the qpsolvers package; pip install qpsolvers") from None
        if solver_name not in qpsolvers.available_solvers:
            raise ValueError(
                f"qp={solver_name!r}: this QP solver is not installed; installed solvers known to qpsolvers: "
                f"{sorted(qpsolvers.available_solvers)}; install it (e.g. pip install {solver_name}) or use "
                'qp="osqp" or qp="clip"'
            )
        self._qpsolvers = qpsolvers
        self.name = solver_name
        self.solver_name = solver_name
        sparse = solver_name in qpsolvers.sparse_solvers and solver_name not in qpsolvers.dense_solvers
        if sparse:
            import scipy.sparse as sp

            self._P = sp.csc_matrix(self.P)
        else:
            self._P = np.array(self.P)
        # An input fixed by lb == ub is an equality: as the bound pair lb <= u <= ub it is a
        # degenerate pair of inequalities that quadprog, for one, can declare infeasible.
        point = self.lb == self.ub
        lb, ub = np.where(point, -np.inf, self.lb), np.where(point, np.inf, self.ub)
        # Some solvers reject infinite bounds; give them None when a side has none.
        self._lb = None if np.isneginf(lb).all() else lb
        self._ub = None if np.isposinf(ub).all() else ub
        self._equality = {}
        if point.any():
            A = np.eye(self.nu)[point]
            self._equality = {"A": sp.csc_matrix(A) if sparse else A, "b": self.lb[point].copy()}
        self._options = {"verbose": False, **options}
        self.fallbacks = 0

    def solve(self, q: np.ndarray) -> np.ndarray:
        q = np.array(q, dtype=float)
        u = self._qpsolvers.solve_qp(self._P, q, lb=self._lb, ub=self._ub, solver=self.solver_name,
                                     **self._equality, **self._options)
        if u is None or not np.isfinite(u).all():
            self.fallbacks += 1
            u = active_set_box_qp(self.P, q, self.lb, self.ub)
        u = np.array(u, dtype=float).reshape(self.nu)
        np.maximum(u, self.lb, out=u)
        np.minimum(u, self.ub, out=u)
        return u

    def __repr__(self) -> str:
        return f"QpsolversQP({self.solver_name!r}, nu={self.nu})"


def _known_qpsolvers() -> list[str]:
    try:
        import qpsolvers.solvers as solvers
    except ImportError:  # pragma: no cover
        return []
    return sorted(n[: -len("_solve_qp")] for n in dir(solvers) if n.endswith("_solve_qp"))


def make_box_qp(problem, qp: str | BoxQP = "osqp", **options) -> BoxQP:
    """The box QP of ``problem`` (``P = R``, ``lb = u_min``, ``ub = u_max``) by name.

    Parameters
    ----------
    problem : ControlAffineProblem
    qp : str or BoxQP
        ``"clip"`` (exact; diagonal ``R`` or no finite bound), ``"exact"`` (:class:`ExactQP`:
        exact for any positive definite ``R``, small ``nu``), ``"osqp"`` (:class:`OSQPQP`),
        any solver name qpsolvers knows (``"quadprog"``, ``"clarabel"``, ...; prefix with
        ``"qpsolvers:"`` to reach qpsolvers' own OSQP wrapper), or a ready :class:`BoxQP`
        of matching size.
    **options
        Passed to the backend's constructor.

    Raises
    ------
    UnsupportedProblemError
        ``"clip"`` on a problem with a non-diagonal ``R`` and finite bounds.
    ValueError
        An unknown or not installed solver name, or a :class:`BoxQP` of the wrong size.
    """
    P, lb, ub = problem.R, problem.u_min, problem.u_max
    if isinstance(qp, BoxQP):
        if qp.nu != problem.nu:
            raise ValueError(f"qp: the given {qp!r} has nu = {qp.nu}, but problem {problem.name!r} has nu = {problem.nu}")
        return qp
    if not isinstance(qp, str):
        raise TypeError(f"qp: expected a solver name or a BoxQP, got {type(qp).__name__}")
    name = qp.strip().lower()
    if name == "clip":
        return ClipQP(P, lb, ub, **options)
    if name == "osqp":
        return OSQPQP(P, lb, ub, **options)
    if name == "exact":
        from .exact_qp import ExactQP

        return ExactQP(P, lb, ub, **options)
    if name.startswith("qpsolvers:"):
        name = name.split(":", 1)[1]
    known = _known_qpsolvers()
    if name not in known:
        raise ValueError(
            f"qp={qp!r}: unknown QP solver; use 'clip', 'exact', 'osqp' or one of the solvers qpsolvers knows: {known}"
        )
    return QpsolversQP(P, lb, ub, name, **options)
