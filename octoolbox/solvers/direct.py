r"""Direct method: trapezoidal collocation, solved with IPOPT through CasADi.

On the uniform grid :math:`t_k = k h`, :math:`h = T/N`, the decision variables are the
node states :math:`X_k` and inputs :math:`U_k`, :math:`k = 0..N`, with

.. math:: X_{k+1} - X_k - \tfrac h2 (F(X_k, U_k) + F(X_{k+1}, U_{k+1})) = 0,\quad
          X_0 = x_0,\quad E X_N = E x_t,\quad u_{min} \le U_k \le u_{max},

(``E`` selects the states pinned at ``T``, by default all) and the trapezoidal cost
:math:`h \sum_k w_k L(X_k, U_k)` plus the terminal cost
:math:`\tfrac12 (X_N - x_t)^\top S (X_N - x_t)` on the free final states. The NLP is built
once per problem, ``N`` and options, with ``x_0`` as a parameter.

Co-states from the multipliers. With CasADi's Lagrangian :math:`J + \nu^\top c`, the
stationarity in :math:`X_k` is a trapezoidal discretisation of
:math:`\dot\lambda = -\partial H/\partial x` with :math:`\lambda(t_{k+1/2}) \approx -\nu_k`,
so the nodes get :math:`\lambda_k = -(\nu_{k-1} + \nu_k)/2`, and the end nodes the
multipliers of the boundary conditions, :math:`\lambda_0 = -\mu_0` (exactly
:math:`\partial J^*/\partial x_0`) and :math:`\lambda_N = S (X_N - x_t) + E^\top \mu_N`
(the transversality condition on the free states). That is the PMP sign and
scale of the indirect solver (``lam = dV/dx``), to :math:`O(h)` at the ends.

Every solve runs under a wall-clock limit (``time_limit``, default
:data:`DEFAULT_TIME_LIMIT`): IPOPT's iteration callback stops it there and the result is
``success=False`` with the reason.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import casadi as ca
import numpy as np

from ..exceptions import SolverError, UnsupportedProblemError
from ..lqr import check_final_conditions, lqr
from ..trajectory import Trajectory, tail_rate
from ..validation import check_x0, is_integer
from .limits import IpoptDeadline, check_time_limit

__all__ = ["DirectCollocation", "solve_direct"]

#: Number of NLPs built so far in this process (a test checks that re-solves build nothing).
BUILD_COUNT = 0
#: Default wall-clock limit of one direct solve, in seconds.
DEFAULT_TIME_LIMIT = 60.0


def _options_key(solver_options) -> tuple:
    if solver_options is None:
        return ()
    if not isinstance(solver_options, dict) or not all(isinstance(k, str) for k in solver_options):
        raise TypeError(
            f"solver_options: expected a dict of CasADi nlpsol options with str keys (IPOPT's as "
            f"'ipopt.<name>', e.g. {{'ipopt.mu_strategy': 'adaptive'}}), got {solver_options!r}"
        )
    try:
        key = tuple(sorted(solver_options.items()))
        hash(key)
    except TypeError:
        raise TypeError(f"solver_options: expected numbers or strings as values, got {solver_options!r}") from None
    return key


class DirectCollocation:
    """Trapezoidal-collocation NLP of one problem on one grid, built once.

    Prefer :func:`solve_direct`, which caches one instance per problem, ``N`` and options.

    Parameters
    ----------
    problem : ControlAffineProblem
    N : int
        Number of intervals.
    tol : float
        IPOPT's ``tol``.
    max_iter : int
        IPOPT's ``max_iter``.
    warm_start_multipliers : bool
        Build IPOPT with ``warm_start_init_point = yes`` so that a warm start also reuses
        the previous multipliers (best for re-solves from nearby states, as in NMPC).
    solver_options : dict, optional
        CasADi ``nlpsol`` options merged over octoolbox's (IPOPT's as ``"ipopt.<name>"``).
    """

    def __init__(self, problem, N: int, *, tol: float = 1e-10, max_iter: int = 500, warm_start_multipliers: bool = False,
                 solver_options: dict | None = None):
        global BUILD_COUNT
        if isinstance(N, bool) or not isinstance(N, (int, np.integer)) or N < 2:
            raise ValueError(f"N: expected an integer number of intervals >= 2, got {N!r}")
        self.problem, self.N = problem, int(N)
        options = _options_key(solver_options)
        self._key = (float(tol), int(max_iter), bool(warm_start_multipliers), options)
        nx, nu = problem.nx, problem.nu
        self.h = problem.T / self.N
        self.t = np.linspace(0.0, problem.T, self.N + 1)
        pmp = problem.pmp
        X = ca.SX.sym("X", nx, self.N + 1)
        U = ca.SX.sym("U", nu, self.N + 1)
        p = ca.SX.sym("x0", nx)
        F = pmp.dynamics(X, U)
        defects = X[:, 1:] - X[:, :-1] - 0.5 * self.h * (F[:, 1:] + F[:, :-1])
        self._pinned = np.flatnonzero(problem.fixed_final)
        dxN = X[:, -1] - ca.DM(problem.x_target)
        g = ca.vertcat(ca.vec(defects), X[:, 0] - p, dxN[self._pinned.tolist()])
        Lk = pmp.L(X, U)
        J = self.h * (ca.sum2(Lk) - 0.5 * (Lk[0] + Lk[-1]))
        if problem.has_terminal_cost:
            S = np.where(problem.fixed_final[:, None] | problem.fixed_final[None, :], 0.0, problem.terminal_cost)
            J = J + 0.5 * ca.dot(dxN, ca.mtimes(ca.DM(S), dxN))
        w = ca.vertcat(ca.vec(X), ca.vec(U))
        self._deadline = IpoptDeadline(w.shape[0], g.shape[0])
        opts = {
            "iteration_callback": self._deadline,
            "print_time": False,
            "show_eval_warnings": False,  # a NaN in a trial step: IPOPT backtracks or fails (reported)
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            # IPOPT relaxes bounds by ~1e-8 relative while it iterates; project the result
            # back so that the returned inputs honour u_min <= u <= u_max exactly.
            "ipopt.honor_original_bounds": "yes",
            "ipopt.tol": float(tol),
            "ipopt.max_iter": int(max_iter),
        }
        if warm_start_multipliers:
            opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-6,
                         "ipopt.warm_start_bound_push": 1e-9, "ipopt.warm_start_mult_bound_push": 1e-9})
        opts.update(dict(options))
        self.solver = ca.nlpsol("collocation", "ipopt", {"x": w, "p": p, "f": J, "g": g}, opts)
        self.nw_x = nx * (self.N + 1)
        lbu = np.tile(problem.u_min, self.N + 1)
        ubu = np.tile(problem.u_max, self.N + 1)
        self.lbx = np.concatenate([np.full(self.nw_x, -np.inf), lbu])
        self.ubx = np.concatenate([np.full(self.nw_x, np.inf), ubu])
        self.ng = g.shape[0]
        try:
            self._lqr = lqr(problem)
        except UnsupportedProblemError:
            self._lqr = None
        BUILD_COUNT += 1

    def _guess(self, x0: np.ndarray) -> np.ndarray:
        prob = self.problem
        if self._lqr is None:
            s = (self.t / self.t[-1])[:, None]
            x = (1 - s) * x0 + s * prob.x_target
            u = np.repeat(prob.u_target[None, :], self.t.size, axis=0)
        else:
            x, _ = self._lqr.linear_closed_loop(x0, self.t)
            u = prob.u_target - (x - prob.x_target) @ self._lqr.K.T
        u = np.clip(u, prob.u_min, prob.u_max)
        return np.concatenate([x.ravel(), u.ravel()])

    def shifted(self, solution: Trajectory, steps: int) -> Trajectory:
        """``solution`` (a result of this NLP) moved ``steps`` intervals earlier, as a warm start
        for the solve one sample later (receding horizon).

        The primal nodes and the multipliers of the bounds and defects move ``steps`` places
        towards ``t = 0``; the freed tail holds the target (states ``x_target``, inputs
        ``u_target``, zero multipliers). The boundary-condition multipliers are kept.
        ``steps = 0`` returns ``solution`` itself.
        """
        if not is_integer(steps) or not 0 <= steps < self.N:
            raise ValueError(f"steps: expected an integer in [0, {self.N}), got {steps!r}")
        if steps == 0:
            return solution
        if solution.info.get("grid_N") != self.N or "w" not in solution.info:
            raise ValueError(f"solution: expected a result of this DirectCollocation (N = {self.N}), got one with "
                             f"grid_N = {solution.info.get('grid_N')!r}; shift only this NLP's own results")
        prob, s = self.problem, int(steps)
        nx, nu, K = prob.nx, prob.nu, self.N + 1

        def shift_nodes(v, n, pad):
            block = v.reshape(K, n)
            return np.concatenate([block[s:], np.repeat(pad[None, :], s, axis=0)]).ravel()

        info = solution.info
        w, lam_x, lam_g = info["w"], info["lam_x"], info["lam_g"]
        nwx = self.nw_x
        w_new = np.concatenate([shift_nodes(w[:nwx], nx, prob.x_target), shift_nodes(w[nwx:], nu, prob.u_target)])
        lx_new = np.concatenate([shift_nodes(lam_x[:nwx], nx, np.zeros(nx)), shift_nodes(lam_x[nwx:], nu, np.zeros(nu))])
        nd = nx * self.N
        defects = lam_g[:nd].reshape(self.N, nx)
        lg_new = np.concatenate([np.concatenate([defects[s:], np.zeros((s, nx))]).ravel(), lam_g[nd:]])
        return dataclasses.replace(solution, info={**info, "w": w_new, "lam_x": lx_new, "lam_g": lg_new})

    def solve(self, x0, *, warm_start: Trajectory | None = None, raise_on_failure: bool = False,
              time_limit: float | None = DEFAULT_TIME_LIMIT) -> Trajectory:
        """Solve from ``x0``; ``warm_start`` (a previous result on the same grid, or any
        Trajectory, which is resampled) seeds the primal and, where available, the multipliers.
        ``time_limit`` (seconds, ``None`` for none) stops IPOPT with ``success=False``.

        Without a ``warm_start``, a bounded problem starts from the *unconstrained* optimum
        on this grid and follows a continuation in the bounds (the box about ``u_target``
        scaled by ..., 4, 2, 1, each solve started from the last), which avoids local optima
        that the LQR guess or a single jump to the bounds lead to (van der Pol with
        ``|u| <= 1``: an extra swing, +33 %); it falls back to the LQR guess if that fails.
        """
        limit = check_time_limit(time_limit)
        prob = self.problem
        x0 = check_x0(prob, x0)
        start = time.perf_counter()
        deadline = start + limit
        if warm_start is not None:
            result = self._run(x0, self._initial(warm_start), deadline, limit)
        elif not prob.is_bounded:
            result = self._run(x0, {"x0": self._guess(x0)}, deadline, limit)
        else:
            free = _cached(prob.unbounded(), self.N, *self._key).solve(x0, time_limit=limit)
            result, begun = None, "unconstrained"
            if free.success:
                result = self._bounds_continuation(x0, free, deadline, limit)
            if result is None or (not result.success and not self._deadline.reached):
                result, begun = self._run(x0, {"x0": self._guess(x0)}, deadline, limit), "lqr"
            result = dataclasses.replace(result, solve_time=time.perf_counter() - start, info={**result.info, "start": begun})
        if raise_on_failure and not result.success:
            raise SolverError(
                f"solve_direct: problem {prob.name!r} from x0 = {x0} failed: IPOPT returned {result.message!r}; "
                "try a larger max_iter, a finer N or a warm_start",
                result,
            )
        return result

    def _bounds_continuation(self, x0, free: Trajectory, deadline: float, limit: float) -> Trajectory:
        """From the unconstrained optimum ``free`` to the declared bounds: the box about
        ``u_target`` is scaled by factors 2^k, ..., 4, 2, 1 (starting at the largest below
        how far ``free`` leaves the box), each solve started from the last one."""
        prob = self.problem
        ut = prob.u_target
        with np.errstate(divide="ignore", invalid="ignore"):
            reach = np.where(free.u > ut, (free.u - ut) / (prob.u_max - ut), (free.u - ut) / (prob.u_min - ut))
        reach = float(np.max(np.where(np.isfinite(reach), reach, 0.0), initial=0.0))
        scales = [1.0]
        while 2.0 * scales[-1] < reach:
            scales.append(2.0 * scales[-1])
        initial = self._initial(free, duals=False)
        for scale in reversed(scales):
            lo = np.tile(ut + scale * (prob.u_min - ut), self.N + 1)
            hi = np.tile(ut + scale * (prob.u_max - ut), self.N + 1)
            bounds = (np.concatenate([self.lbx[: self.nw_x], lo]), np.concatenate([self.ubx[: self.nw_x], hi]))
            result = self._run(x0, initial, deadline, limit, bounds)
            if not result.success:
                return result
            initial = {"x0": result.info["w"]}
        return result

    def _initial(self, warm_start: Trajectory, duals: bool = True) -> dict:
        """IPOPT's start from a previous result on this grid (with its multipliers), or from
        any Trajectory resampled on this grid with its inputs clipped to the bounds."""
        prob = self.problem
        if duals and warm_start.info.get("grid_N") == self.N and "w" in warm_start.info:
            return {"x0": warm_start.info["w"], "lam_x0": warm_start.info["lam_x"], "lam_g0": warm_start.info["lam_g"]}
        if warm_start.info.get("grid_N") == self.N:
            xs, us = warm_start.x, warm_start.u
        else:
            xs, us, _ = warm_start(self.t)
        return {"x0": np.concatenate([xs.ravel(), np.clip(us, prob.u_min, prob.u_max).ravel()])}

    def _run(self, x0: np.ndarray, initial: dict, deadline: float, limit: float, bounds=None) -> Trajectory:
        prob = self.problem
        nx, nu, K = prob.nx, prob.nu, self.N + 1
        lbx, ubx = (self.lbx, self.ubx) if bounds is None else bounds
        args = {"p": x0, "lbx": lbx, "ubx": ubx, "lbg": 0.0, "ubg": 0.0, **initial}
        start = time.perf_counter()
        self._deadline.deadline, self._deadline.reached = deadline, False
        sol = self.solver(**args)
        elapsed = time.perf_counter() - start
        stats = self.solver.stats()
        w = np.asarray(sol["x"], dtype=float).ravel()
        lam_g = np.asarray(sol["lam_g"], dtype=float).ravel()
        x = w[: self.nw_x].reshape(K, nx)
        u = w[self.nw_x :].reshape(K, nu)
        nu_k = lam_g[: nx * self.N].reshape(self.N, nx)
        mu0 = lam_g[nx * self.N : nx * self.N + nx]
        muN = lam_g[nx * self.N + nx :]
        lam = np.empty((K, nx))
        lam[0] = -mu0
        lam[1:-1] = -0.5 * (nu_k[:-1] + nu_k[1:])
        lam[-1] = np.where(prob.fixed_final, 0.0, prob.terminal_cost @ (x[-1] - prob.x_target))
        lam[-1, self._pinned] += muN
        success = bool(stats.get("success", False)) and np.isfinite(w).all()
        message = str(stats.get("return_status", "unknown"))
        if self._deadline.reached:
            success, message = False, f"time limit of {limit:g} s reached (IPOPT: {message})"
        rates = np.asarray(prob.pmp.L(x.T, u.T), dtype=float).ravel()
        result = Trajectory(
            t=self.t.copy(), x=x, u=u, lam=lam, cost=float(sol["f"]), success=success,
            status=0 if success else 1, message=message, solve_time=elapsed, method="direct",
            T=prob.T, dt=prob.dt, niter=int(stats.get("iter_count", 0)), problem_name=prob.name,
            info={"grid_N": self.N, "w": w, "lam_x": np.asarray(sol["lam_x"], dtype=float).ravel(), "lam_g": lam_g},
            tail_rate=tail_rate(rates),
        )
        return result


@functools.lru_cache(maxsize=64)
def _cached(problem, N: int, tol: float, max_iter: int, warm_start_multipliers: bool, options: tuple) -> DirectCollocation:
    return DirectCollocation(problem, N, tol=tol, max_iter=max_iter, warm_start_multipliers=warm_start_multipliers,
                             solver_options=dict(options))


def solve_direct(
    problem,
    x0,
    N: int | None = None,
    *,
    tol: float = 1e-10,
    max_iter: int = 500,
    warm_start: Trajectory | None = None,
    warm_start_multipliers: bool = False,
    raise_on_failure: bool = False,
    time_limit: float | None = DEFAULT_TIME_LIMIT,
    max_cpu_time: float | None = None,
    solver_options: dict | None = None,
) -> Trajectory:
    """Solve ``problem`` from ``x0`` by trapezoidal collocation with IPOPT.

    Parameters
    ----------
    problem : ControlAffineProblem
        Input bounds are honoured as declared.
    x0 : array, shape (nx,)
    N : int, optional
        Number of grid intervals, default ``T / dt``.
    tol, max_iter : IPOPT options.
    warm_start : Trajectory, optional
        A previous solution to start from.
    warm_start_multipliers : bool
        See :class:`DirectCollocation`.
    raise_on_failure : bool
        Raise :class:`~octoolbox.SolverError` instead of returning ``success=False``.
    time_limit : float or None
        Wall-clock limit in seconds (default :data:`DEFAULT_TIME_LIMIT`; ``None`` for none).
        A solve stopped by it returns ``success=False`` with the reason in ``message``.
    max_cpu_time : float, optional
        IPOPT's own CPU-time limit (its ``max_cpu_time`` option), in seconds.
    solver_options : dict, optional
        CasADi ``nlpsol`` options merged over octoolbox's, IPOPT's as ``"ipopt.<name>"``
        (e.g. ``{"ipopt.mu_strategy": "adaptive"}``).

    Returns
    -------
    Trajectory
        On the collocation grid, with co-states from the multipliers (see module docstring).
        ``info`` holds the NLP's primal and dual vectors for warm starts.

    Raises
    ------
    UnsupportedProblemError
        A pinned final state that no input moves near the target (see
        :func:`~octoolbox.lqr.check_final_conditions`).
    SolverError
        Only with ``raise_on_failure=True``.

    Notes
    -----
    The NLP is built on the first call for a given problem, ``N`` and options and reused
    afterwards (``x0`` is a parameter), so a second solve builds nothing.
    """
    check_final_conditions(problem)
    N = problem.N if N is None else N
    if isinstance(N, bool) or not isinstance(N, (int, np.integer)) or N < 2:
        raise ValueError(f"N: expected an integer number of intervals >= 2, got {N!r}")
    options = dict(_options_key(solver_options))
    if max_cpu_time is not None:
        options["ipopt.max_cpu_time"] = check_time_limit(max_cpu_time, "max_cpu_time")
    nlp = _cached(problem, int(N), float(tol), int(max_iter), bool(warm_start_multipliers), _options_key(options))
    return nlp.solve(x0, warm_start=warm_start, raise_on_failure=raise_on_failure, time_limit=time_limit)
