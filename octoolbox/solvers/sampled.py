r"""The third open-loop solver, direct multiple shooting of the sampled problem: the
sampled-data limit, the best cost any zero-order-hold input sequence can reach.

A closed loop that holds its input over each sample interval (as :func:`~octoolbox.simulate`
does) applies *some* piecewise-constant input sequence, so its cost over ``[0, T]`` can be no
lower than

.. math:: \min_{U_0..U_{K-1}} \sum_k c(X_k, U_k)\quad\text{s.t.}\quad X_{k+1} = F(X_k, U_k),\
          X_0 = x_0,\ u_{min} \le U_k \le u_{max},

with the *same* RK4 step ``F`` (:func:`~octoolbox.simulate.zoh_step_function`) and a free
final state. It is solved by direct multiple shooting with IPOPT; comparing a closed loop
with it shows how far the whole scheme is from what sampling allows.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..exceptions import SolverError
from ..simulate import zoh_step_function
from ..trajectory import Trajectory, tail_rate
from ..validation import check_grid, check_substeps, check_x0
from .direct import DEFAULT_TIME_LIMIT
from .limits import IpoptDeadline, check_time_limit

__all__ = ["SampledDataOptimum", "sampled_data_optimum"]


@dataclass(frozen=True, eq=False)
class SampledDataOptimum(Trajectory):
    """The result of :func:`sampled_data_optimum`: a :class:`~octoolbox.Trajectory` on the
    sample grid (``method="sampled"``), with the held inputs and the discrete co-states.
    The attributes below are those it adds to, or reads differently from, a Trajectory's.

    Attributes
    ----------
    u : ndarray, shape (K + 1, nu)
        ``u[k]`` is held over ``[t[k], t[k+1])``; the last row repeats ``u[K-1]`` so that
        ``t``, ``x``, ``u`` and ``lam`` share one grid (evaluating the trajectory holds ``u``).
    lam : ndarray, shape (K + 1, nx)
        Discrete co-states ``p_k = dV_k/dx (x_k)`` of the sampled problem, where ``V_k`` is the
        optimal cost-to-go from sample ``k``; ``p_K = 0`` (free final state). Read off the
        shooting constraints' multipliers: with ``g_k = X_k - F(X_{k-1}, U_{k-1})``,
        ``p_k = -lambda_{g_k}`` (and ``p_0 = dJ/dx0``).
    cost : float
        The optimal integrated running cost over ``[0, T]``.
    step_costs : ndarray, shape (K,)
        The running cost of each sample interval.
    substeps : int
        RK4 steps per sample.
    """

    step_costs: np.ndarray | None = None
    substeps: int = 10

    def _values(self, t: np.ndarray):
        """``(x, u, lam)`` at ``t``: ``x`` and ``lam`` interpolated linearly, ``u`` held."""
        k = np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, self.t.size - 1)

        def interp(values):
            return np.stack([np.interp(t, self.t, values[:, i]) for i in range(values.shape[1])], axis=1)

        return interp(self.x), self.u[k], interp(self.lam)


class _ShootingNLP:
    """Multiple-shooting NLP over K held inputs, built once per problem, grid and options."""

    def __init__(self, problem, dt: float, K: int, substeps: int, tol: float, max_iter: int):
        nx, nu = problem.nx, problem.nu
        F = zoh_step_function(problem, dt, substeps).map(K)
        X = ca.MX.sym("X", nx, K + 1)
        U = ca.MX.sym("U", nu, K)
        p = ca.MX.sym("x0", nx)
        S = ca.MX.sym("S", nx, nx)  # the terminal weight, a parameter: one NLP serves every S
        Xn, C = F(X[:, :-1], U)
        g = ca.vertcat(ca.vec(X[:, 0] - p), ca.vec(X[:, 1:] - Xn))
        w = ca.vertcat(ca.vec(X), ca.vec(U))
        dxT = X[:, -1] - np.asarray(problem.x_target, dtype=float)
        self.deadline = IpoptDeadline(w.shape[0], g.shape[0])
        # show_eval_warnings: a NaN met in a trial step is IPOPT's to handle (it backtracks, or the
        # solve fails and says so); CasADi would print a warning to stderr for each
        opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "iteration_callback": self.deadline,
                "ipopt.tol": float(tol), "ipopt.max_iter": int(max_iter), "show_eval_warnings": False}
        self.solver = ca.nlpsol("sampled_data", "ipopt", {"x": w, "p": ca.vertcat(p, ca.vec(S)),
                                                          "f": ca.sum2(C) + 0.5 * ca.bilin(S, dxT, dxT), "g": g}, opts)
        self.costs = ca.Function("step_costs", [w], [C])
        self.nx, self.nu, self.K = nx, nu, K
        self.nw_x = nx * (K + 1)
        self.lbx = np.concatenate([np.full(self.nw_x, -np.inf), np.tile(problem.u_min, K)])
        self.ubx = np.concatenate([np.full(self.nw_x, np.inf), np.tile(problem.u_max, K)])


def _terminal_weight(problem, terminal_cost, dt: float, substeps: int) -> np.ndarray:
    """The terminal weight ``S`` (nx, nx) of :func:`sampled_data_optimum`'s ``terminal_cost``."""
    nx = problem.nx
    if terminal_cost is None:
        return np.zeros((nx, nx))
    if isinstance(terminal_cost, str):
        if terminal_cost != "lqr":
            raise ValueError(f"terminal_cost: expected None, 'lqr' or an (nx, nx) weight, got {terminal_cost!r}")
        from ..sampled_pmp import discrete_lqr

        return discrete_lqr(problem, dt=dt, substeps=substeps)[0]
    S = np.asarray(terminal_cost, dtype=float)
    if S.shape != (nx, nx) or not np.all(np.isfinite(S)) or not np.allclose(S, S.T):
        raise ValueError(f"terminal_cost: expected a finite symmetric ({nx}, {nx}) weight, got shape {S.shape}; pass "
                         "(S + S.T) / 2, or 'lqr'")
    if np.linalg.eigvalsh(S).min() < -1e-10 * max(1.0, np.abs(S).max()):
        raise ValueError("terminal_cost: the weight must be positive semi-definite (it must not reward distance from "
                         "the target)")
    return S


@functools.lru_cache(maxsize=32)
def _nlp(problem, dt, K, substeps, tol, max_iter) -> _ShootingNLP:
    return _ShootingNLP(problem, dt, K, substeps, tol, max_iter)


def _default_guess(problem, x0, T, dt, t):
    """The direct-collocation optimum (fixed end state) on the sample grid, or a constant guess."""
    from .direct import solve_direct

    same = abs(T - problem.T) < 1e-12 and abs(dt - problem.dt) < 1e-12
    prob = problem if same else problem.replace(T=T, dt=dt)
    try:
        direct = solve_direct(prob, x0)
    except Exception:  # the guess is only a guess; any failure falls back to a constant one
        direct = None
    if direct is not None and direct.success:
        x, u, _ = direct(t)
        return x, u[:-1]
    return np.repeat(x0[None, :], t.size, axis=0), np.repeat(problem.u_target[None, :], t.size - 1, axis=0)


def sampled_data_optimum(
    problem,
    x0,
    *,
    T: float | None = None,
    dt: float | None = None,
    substeps: int = 10,
    initial_guess=None,
    tol: float = 1e-10,
    max_iter: int = 1000,
    raise_on_failure: bool = False,
    time_limit: float | None = DEFAULT_TIME_LIMIT,
    terminal_cost=None,
) -> SampledDataOptimum:
    """The lowest cost over ``[0, T]`` that any zero-order-hold input sequence reaches from ``x0``.

    Parameters
    ----------
    problem : ControlAffineProblem
        Input bounds honoured as declared; the final state is free.
    x0 : array, shape (nx,)
    T, dt : float, optional
        Horizon and sample time, default the problem's (as in :func:`~octoolbox.simulate`).
    substeps : int
        RK4 steps per sample: use the value the closed loop was simulated with.
    initial_guess : object with ``t``, ``x``, ``u``, optional
        E.g. a :class:`~octoolbox.simulate.ClosedLoop` or a Trajectory; default the
        direct-collocation solution.
    tol, max_iter : IPOPT options.
    raise_on_failure : bool
        Raise :class:`~octoolbox.SolverError` instead of returning ``success=False``.
    time_limit : float or None
        Wall-clock limit of IPOPT in seconds (default 60 s, ``None`` for none): past it the
        result is ``success=False`` and its message says so.
    terminal_cost : array, shape (nx, nx), or "lqr", optional
        A weight ``S`` of ``1/2 (x_K - x_t)' S (x_K - x_t)`` added to the cost (default none:
        the limit of a closed loop's cost over ``[0, T]``); ``"lqr"``: the value of the sampled
        problem's discrete LQR at the target (:func:`~octoolbox.sampled_pmp.discrete_lqr`), the
        cost beyond ``T`` of an infinite horizon near the target, the stand-in that training
        data use. ``p_K = S (x_K - x_t)`` then; the returned ``cost`` includes the term.

    Returns
    -------
    SampledDataOptimum
    """

    x0 = check_x0(problem, x0)
    limit = check_time_limit(time_limit)
    T, dt, K = check_grid(problem, T, dt)
    substeps = check_substeps(substeps)
    S = _terminal_weight(problem, terminal_cost, dt, substeps)
    nlp = _nlp(problem, dt, K, substeps, float(tol), int(max_iter))
    t = np.linspace(0.0, T, K + 1)
    if initial_guess is None:
        xg, ug = _default_guess(problem, x0, T, dt, t)
    else:
        tg = np.asarray(initial_guess.t, dtype=float)
        xs, us = np.asarray(initial_guess.x, dtype=float), np.asarray(initial_guess.u, dtype=float)
        xg = np.stack([np.interp(t, tg, xs[:, i]) for i in range(problem.nx)], axis=1)
        ug = np.stack([np.interp(t[:-1], tg[: us.shape[0]], us[:, i]) for i in range(problem.nu)], axis=1)
    ug = np.clip(ug, problem.u_min, problem.u_max)
    w0 = np.concatenate([xg.ravel(), ug.ravel()])  # column-major vec of (nx, K+1) = row-major (K+1, nx)
    start = time.perf_counter()
    nlp.deadline.deadline, nlp.deadline.reached = start + limit, False
    sol = nlp.solver(x0=w0, p=np.concatenate([x0, S.ravel(order="F")]), lbx=nlp.lbx, ubx=nlp.ubx, lbg=0.0, ubg=0.0)
    elapsed = time.perf_counter() - start
    stats = nlp.solver.stats()
    w = np.asarray(sol["x"], dtype=float).ravel()
    x = w[: nlp.nw_x].reshape(K + 1, problem.nx)
    u = np.clip(w[nlp.nw_x :].reshape(K, problem.nu), problem.u_min, problem.u_max)
    step_costs = np.asarray(nlp.costs(w), dtype=float).ravel()
    lam = -np.asarray(sol["lam_g"], dtype=float).reshape(K + 1, problem.nx)  # p_k = -multiplier of g_k
    success = bool(stats.get("success", False)) and np.isfinite(w).all()
    message = str(stats.get("return_status", "unknown"))
    if nlp.deadline.reached:
        success, message = False, f"time limit of {limit:g} s reached (IPOPT: {message})"
    result = SampledDataOptimum(
        t=t, x=x, u=np.vstack([u, u[-1:]]), lam=lam, cost=float(sol["f"]), success=success, status=0 if success else 1,
        message=message, solve_time=elapsed, method="sampled", T=T, dt=dt, niter=int(stats.get("iter_count", 0)),
        problem_name=problem.name, info={"hold": True}, step_costs=step_costs, substeps=substeps,
        tail_rate=tail_rate(step_costs),  # cost of the last sample over the first's
    )
    if raise_on_failure and not success:
        raise SolverError(
            f"sampled_data_optimum: problem {problem.name!r} from x0 = {x0} failed: IPOPT returned {message!r}; "
            "try a larger max_iter or an initial_guess (e.g. a closed loop)",
            result,
        )
    return result
