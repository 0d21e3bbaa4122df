"""Baseline controllers with the CoNN controller's signature ``u = controller(x)``.

* :class:`LQRController` -- the Riccati feedback at the target, clipped into the box;
* :class:`ExpertController` -- the expert in the loop: the indirect (PMP boundary value)
  problem re-solved from the current state at every call, warm started;
* :class:`NMPCController` -- direct collocation (IPOPT), built once, warm started;

and :class:`LQRCostate`, the co-state predictor ``lam0(x) = P (x - x_target)`` (exact on
linear problems), for the CoNN controller.
"""

from __future__ import annotations

import dataclasses
import time

import casadi as ca
import numpy as np

from ..exceptions import SolverError, UnsupportedProblemError
from ..lqr import lqr
from ..solvers.indirect import EPS_SCHEDULE
from ..validation import check_state

__all__ = ["ExpertController", "LQRController", "LQRCostate", "NMPCController"]


class LQRCostate:
    """Co-state predictor of the LQR at the target: ``lam0(x) = P (x - x_target)``.

    The exact optimal co-state on linear problems without bounds (then the CoNN controller
    with this predictor is the LQR law); an approximation near the target otherwise.
    ``fingerprint`` is ``None`` (it fits any problem with the same linearisation).
    """

    fingerprint = None

    def __init__(self, problem):
        self.P = lqr(problem).P
        self.x_target = np.array(problem.x_target, dtype=float)

    def lam0(self, x: np.ndarray) -> np.ndarray:
        """``P (x - x_target)``, shape (nx,)."""
        return self.P @ (x - self.x_target)

    def lam0_batch(self, X: np.ndarray) -> np.ndarray:
        """Row-wise ``lam0``: ``X`` shape (B, nx) -> shape (B, nx)."""
        return (np.asarray(X, dtype=float) - self.x_target) @ self.P.T


class LQRController:
    """The LQR law at the target, ``u = clip(u_t - K (x - x_t), u_min, u_max)``.

    The clip is the exact argmin of the box QP (``min 1/2 u'Ru + q'u`` over the box, with
    ``lam = P (x - x_t)``) only for a diagonal ``R``. For a non-diagonal ``R`` with bounds,
    use the CoNN controller's box QP with the LQR co-state instead:
    ``CoNNController(LQRCostate(problem), problem, qp="osqp")``.

    Parameters
    ----------
    problem : ControlAffineProblem

    Attributes
    ----------
    K : ndarray, shape (nu, nx)
    P : ndarray, shape (nx, nx)
    """

    def __init__(self, problem):
        gain = lqr(problem)
        self.problem = problem
        self.K, self.P = gain.K, gain.P
        self._xt, self._ut = np.array(problem.x_target), np.array(problem.u_target)
        self._lb, self._ub = np.array(problem.u_min), np.array(problem.u_max)

    def __call__(self, x) -> np.ndarray:
        """The input, shape (nu,), at ``x``, shape (nx,); ValueError for a non-finite ``x``."""
        x = check_state(x, self.problem.nx)
        u = self._ut - self.K @ (x - self._xt)
        np.maximum(u, self._lb, out=u)
        np.minimum(u, self._ub, out=u)
        return u

    def __repr__(self) -> str:
        return f"LQRController(problem={self.problem.name!r})"


#: The expert's warm start keeps a mesh that solve_bvp refined up to this multiple of the
#: problem's N + 1 nodes, and is resampled onto the dt grid beyond it.
WARM_MESH_FACTOR = 3


def _shifted(traj, shift: float):
    """``traj`` moved earlier in time by ``shift``, its mesh with it: the values at ``t + shift``
    on the nodes ``t - shift`` after 0, node 0, and nodes every ``traj.dt`` over the last ``shift``
    (the tail held at T). Nodes that solve_bvp added where the solution is steep (a bound's
    switch) move with it, so the next solve starts on a mesh refined where it is needed."""
    t = np.asarray(traj.t, dtype=float)
    T = float(t[-1])
    moved = t[t > shift + 1e-9 * T] - shift
    last = moved[-1] if moved.size else 0.0
    nodes = np.unique(np.r_[0.0, moved, np.arange(last, T, float(traj.dt))[1:], T])
    nodes = nodes[np.r_[True, np.diff(nodes) > 1e-9 * T]]  # no two nodes at one time
    x, u, lam = traj(np.minimum(nodes + shift, T))
    return dataclasses.replace(traj, t=nodes, x=x, u=u, lam=lam, interpolant=None)


def argmin_h_law(problem):
    """The exact argmin of ``H`` over the box as a CasADi Function ``(x, lam) -> u``: the per-input
    clip of ``u*`` for a diagonal ``R`` (or without bounds), else the box QP solved exactly by
    active-set enumeration (at most ``MAX_ENUMERATE_NU`` inputs)."""
    pmp = problem.pmp
    if not problem.is_bounded or problem.R_is_diagonal:
        return pmp.u_saturated
    from .exact_qp import MAX_ENUMERATE_NU, enumerate_qp_expression

    if problem.nu > MAX_ENUMERATE_NU:
        raise UnsupportedProblemError(
            f"problem {problem.name!r}: the exact argmin of H over the box for a non-diagonal R is enumerated for "
            f"nu <= {MAX_ENUMERATE_NU}, got nu = {problem.nu}; use a diagonal R or the NMPCController"
        )
    x, lam = ca.SX.sym("x", problem.nx), ca.SX.sym("lam", problem.nx)
    u = enumerate_qp_expression(pmp.qp_q(x, lam), problem.R, problem.u_min, problem.u_max)
    return ca.Function("u_argmin_h", [x, lam], [u], ["x", "lam"], ["u"])


class ExpertController:
    """The expert in the loop: re-solve the indirect problem from ``x`` at every call.

    Each call solves the PMP boundary value problem of ``problem`` as declared (with
    bounds: the smoothed argmin-H law, see :func:`~octoolbox.solve_indirect`) from the current
    state over the full horizon ``T`` and returns the exact argmin-H input at ``t = 0``
    (:func:`argmin_h_law`: ``u_saturated(x, lam(0))`` for a diagonal ``R``, the box QP solved
    exactly by enumeration otherwise; ``-R^-1 g' lam(0) + u_t`` without bounds).

    Warm start: each solve starts from the last successful solution shifted by the time
    elapsed since it was solved (``dt`` after a successful call: what the open-loop optimum
    predicts for the next sample), its mesh shifted with it (nodes that ``solve_bvp`` added at
    a bound's switch move with the switch; a mesh grown past ``WARM_MESH_FACTOR`` times the
    problem's ``N + 1`` nodes is resampled onto the ``dt`` grid). On bounded van der Pol this
    takes the warm solves from 3.4-5.4 to 1.5-2.3 solve_bvp iterations a sample (the runs
    1.7-2.1x faster than on the ``dt`` grid, costs equal to 3e-10;
    ``benchmarks/expert_warm.py``). With bounds, that warm solve
    uses only the final smoothing ``eps``. If the warm solve fails, the full robust
    :func:`~octoolbox.solve_indirect` (LQR start, continuation, direct seed) runs from
    scratch. A failed solution is never applied, nor kept as the warm start.

    Fallback: if the cold solve fails too, the controller (with ``fallback=True``, the
    default) still returns an input, in this order:

    1. ``"shifted"`` -- the last successful solution moved forward by the time elapsed
       since it was solved, ``s = n dt`` after ``n`` consecutive fallback calls: the
       open-loop input it predicts now, the argmin-H law at ``(x*(s), lam*(s))``, its own state
       and co-state at ``s`` (the same exact argmin-H law), while one exists and ``s``
       lies within its horizon;
    2. ``"lqr"`` -- else the LQR law at the target clipped into the box,
       ``clip(u_t - K (x - x_t), u_min, u_max)`` (:func:`~octoolbox.lqr`);
    3. ``"hold"`` -- else (the problem has no LQR, :class:`~octoolbox.UnsupportedProblemError`)
       ``u_t`` clipped into the box.

    The next call tries the solve again (warm from the last successful solution). With
    ``fallback=False`` a :class:`~octoolbox.SolverError` is raised instead.

    Parameters
    ----------
    problem : ControlAffineProblem
    method : {"indirect"}
        The open-loop solver (the direct NMPC is :class:`NMPCController`).
    dt : float, optional
        Sample time the controller is called at, for the warm-start and fallback shift;
        default ``problem.dt``.
    tol : float
        solve_bvp's tolerance.
    warm_start : bool
    fallback : bool
        Whether a failed solve falls back (see above) instead of raising ``SolverError``.

    Attributes
    ----------
    last_solution : Trajectory or None
        The last successful solution.
    history : list of dict
        Per call: ``x``, ``solve_time`` (seconds of the whole call), ``niter``, ``warm``
        (whether the warm solve was enough), ``fallback`` (``None`` when a solve succeeded,
        else ``"shifted"``, ``"lqr"`` or ``"hold"``) and, for a fallback, ``message`` (the
        failed solve's).
    fallback_count : int
        Calls that fell back since the last :meth:`reset`.
    time_since_solve : float
        Time since the call of ``last_solution``: consecutive fallback calls times ``dt``
        (0 after a successful call).
    """

    def __init__(self, problem, *, method: str = "indirect", dt: float | None = None, tol: float = 1e-6,
                 warm_start: bool = True, fallback: bool = True):
        if method != "indirect":
            raise ValueError(
                f'method: expected "indirect", got {method!r}; the re-solved direct method is NMPCController'
            )
        if not isinstance(fallback, (bool, np.bool_)):
            raise TypeError(f"fallback: expected True or False, got {fallback!r}")
        self.problem, self.method, self.tol, self.warm_start = problem, method, float(tol), bool(warm_start)
        self.fallback = bool(fallback)
        self.dt = problem.dt if dt is None else float(dt)
        self._law = argmin_h_law(problem)
        self._final_eps = EPS_SCHEDULE[-1:]  # warm solves need no smoothing continuation
        self._gain = None  # the LQR gain K for the fallback, computed at the first need
        self._lb, self._ub = np.asarray(problem.u_min, dtype=float), np.asarray(problem.u_max, dtype=float)
        self.reset()

    def reset(self) -> None:
        """Forget the warm start, the history and the fallback count."""
        self.last_solution = None
        self.history: list[dict] = []
        self.fallback_count = 0
        self._missed = 0  # consecutive fallback calls since last_solution was solved

    @property
    def time_since_solve(self) -> float:
        """Time since the call that solved ``last_solution`` (fallback calls times ``dt``)."""
        return self._missed * self.dt

    def _clip(self, u) -> np.ndarray:
        u = np.asarray(u, dtype=float).reshape(self.problem.nu)
        return np.minimum(np.maximum(u, self._lb), self._ub)

    def _solve(self, x):
        from ..solvers import solve_indirect

        prob = self.problem
        if self.warm_start and self.last_solution is not None:
            guess = _shifted(self.last_solution, (self._missed + 1) * self.dt)
            if guess.t.size > WARM_MESH_FACTOR * (prob.N + 1):  # a grown mesh costs every iteration
                guess = guess.resample()
            extra = {"eps_schedule": self._final_eps} if prob.is_bounded else {}
            sol = solve_indirect(prob, x, tol=self.tol, initial_guess=guess, continuation=False,
                                 direct_seed=False, **extra)
            if sol.success:
                return sol, True
        return solve_indirect(prob, x, tol=self.tol), False

    def _fallback(self, x) -> tuple[np.ndarray, str]:
        """The fallback input at ``x`` and its kind, after a failed solve (see the class)."""
        last, shift = self.last_solution, self._missed * self.dt
        if last is not None and shift <= float(last.t[-1]) * (1 + 1e-12):
            xs, _, lam = last(np.array([shift]))
            return self._clip(self._law(xs[0], lam[0])), "shifted"
        if self._gain is None:
            try:
                self._gain = lqr(self.problem).K
            except UnsupportedProblemError:
                self._gain = False
        ut = np.asarray(self.problem.u_target, dtype=float)
        if self._gain is False:
            return self._clip(ut), "hold"
        return self._clip(ut - self._gain @ (x - np.asarray(self.problem.x_target, dtype=float))), "lqr"

    def __call__(self, x) -> np.ndarray:
        """The expert's input, shape (nu,), at ``x``, shape (nx,).

        Falls back (see the class docstring) when the solve fails, unless ``fallback=False``.

        Raises
        ------
        SolverError
            Only with ``fallback=False``: the indirect solve failed from ``x`` (also from a
            cold start).
        """
        x = check_state(x, self.problem.nx)
        start = time.perf_counter()
        sol, warm = self._solve(x)
        if not sol.success:
            if not self.fallback:
                raise SolverError(
                    f"ExpertController: the indirect solve from x = {x} failed ({sol.message}); the expert has "
                    "no input to apply; try a looser tol, fallback=True, or the NMPCController",
                    sol,
                )
            self._missed += 1
            self.fallback_count += 1
            u, kind = self._fallback(x)
            self.history.append({"x": x.copy(), "solve_time": time.perf_counter() - start, "niter": sol.niter,
                                 "warm": False, "fallback": kind, "message": sol.message})
            return u
        self.last_solution = sol
        self._missed = 0
        self.history.append({"x": x.copy(), "solve_time": time.perf_counter() - start, "niter": sol.niter,
                             "warm": warm, "fallback": None})
        return self._clip(self._law(x, sol.lam[0]))

    def __repr__(self) -> str:
        return f"ExpertController(problem={self.problem.name!r}, method={self.method!r})"


class NMPCController:
    """Direct NMPC: trapezoidal collocation over the full horizon, built once, warm started.

    Each call solves :class:`~octoolbox.DirectCollocation` (IPOPT, multipliers warm
    started) from the current state and returns the first node's input ``U_0``. The warm
    start is the previous solution (primal and dual) shifted by the sample time ``dt``
    when that is a whole number of collocation intervals, else unshifted. A failed warm
    solve is retried from the LQR guess; if that fails too a
    :class:`~octoolbox.SolverError` is raised.

    Parameters
    ----------
    problem : ControlAffineProblem
        Input bounds honoured as declared (any positive definite ``R``).
    N : int, optional
        Collocation intervals over ``problem.T``; default ``problem.N``.
    dt : float, optional
        The sample time, for the warm-start shift; default ``problem.dt``.
    tol, max_iter : IPOPT options.
    """

    def __init__(self, problem, *, N: int | None = None, dt: float | None = None, tol: float = 1e-8,
                 max_iter: int = 500):
        from ..solvers import DirectCollocation

        self.problem = problem
        self.nlp = DirectCollocation(problem, problem.N if N is None else N, tol=tol, max_iter=max_iter,
                                     warm_start_multipliers=True)
        dt = problem.dt if dt is None else float(dt)
        steps = dt / self.nlp.h
        self._shift = int(round(steps)) if abs(steps - round(steps)) < 1e-9 and round(steps) < self.nlp.N else 0
        self.last_solution = None
        self.history: list[dict] = []

    def reset(self) -> None:
        """Forget the warm start and the history."""
        self.last_solution = None
        self.history = []

    def __call__(self, x) -> np.ndarray:
        """``U_0`` of the NLP solved from ``x``; shape (nu,).

        Raises
        ------
        SolverError
            IPOPT failed from ``x``, also from a cold start.
        """
        x = check_state(x, self.problem.nx)
        start = time.perf_counter()
        warm = self.last_solution is not None
        sol = self.nlp.solve(x, warm_start=self.nlp.shifted(self.last_solution, self._shift) if warm else None)
        if not sol.success and warm:
            warm = False
            sol = self.nlp.solve(x)
        if not sol.success:
            raise SolverError(
                f"NMPCController: IPOPT failed from x = {x} ({sol.message}); try a larger max_iter or a finer N",
                sol,
            )
        self.last_solution = sol
        self.history.append({"x": x.copy(), "solve_time": time.perf_counter() - start, "niter": sol.niter, "warm": warm})
        return np.minimum(np.maximum(sol.u[0], self.problem.u_min), self.problem.u_max)

    def __repr__(self) -> str:
        return f"NMPCController(problem={self.problem.name!r}, N={self.nlp.N})"
