"""Indirect method: the PMP two-point boundary value problem with scipy's ``solve_bvp``.

The unknown is ``y = [x; lam]`` on ``[0, T]`` with ``x(0) = x0`` and, at ``T``, the problem's
final conditions (``x_i(T) = x_{t,i}`` for a pinned state, ``lam_i(T) = (S (x(T) - x_t))_i``
for a free one; see :class:`~octoolbox.PMPConditions`).
Right-hand side and Jacobians come from the CasADi functions of
:class:`~octoolbox.PMPConditions`, evaluated on all mesh nodes in one call.

Start strategy (each stage runs only if the previous one failed):

0. **bounded seed** (finite bounds, no ``initial_guess``): constrained problems have local
   optima (van der Pol with ``|u| <= 1``: an extra swing, +33 %), and the LQR guess may lead to
   the wrong one. The direct solution on half the grid, which starts from the
   *unconstrained* optimum (a continuation in the bounds, see
   :meth:`~octoolbox.solvers.direct.DirectCollocation.solve`), seeds the TPBVP; its switching structure
   is then known, so the smoothing starts at ``eps_final`` and falls back to the schedule's
   last three entries;
1. **cold**: the LQR guess, the *linearised* closed loop ``x(t)`` of the Riccati
   feedback at the target, with ``lam = P (x - x_target)``, or ``initial_guess``;
2. **direct seed**: the direct collocation solution's ``x`` and ``lam`` (a few
   milliseconds of IPOPT, and robust far from the target);
3. **continuation**: solve for ``x_target + s (x0 - x_target)`` with ``s`` growing
   towards 1, each solve seeded with the last one; a failed step is halved.

Stages 1 and 3 may refine the mesh up to ``attempt_max_nodes`` only, so that a start that
is going nowhere fails fast; the direct-seeded solve may use up to ``max_nodes``.

With finite bounds, each stage solves the TPBVP under a smoothed argmin-H law whose
smoothing ``eps`` is driven to ``eps_final`` (:mod:`~octoolbox.solvers.canonical`: the smooth
clip of ``u*`` for a diagonal ``R``, the smoothed box-QP law for any positive definite
``R``): the result is the constrained solution up to an ``O(eps_final)`` rounding of the
switching corners.

The whole solve runs under a wall-clock limit (``time_limit``): every right-hand-side
evaluation checks it, and a solve that reaches it returns ``success=False`` with the reason.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_bvp

from ..exceptions import SolverError, UnsupportedProblemError
from ..lqr import check_final_conditions, lqr
from ..trajectory import HORIZON_TOL, Trajectory, tail_rate
from ..validation import check_x0
from .canonical import CanonicalSystem, TimeLimitReached, canonical_system
from .limits import check_time_limit

__all__ = ["solve_indirect"]

_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(5)

#: Default smoothing of the saturated law, relative to each input's bound range, driven down
#: in this order; the last entry is the accuracy of the constrained solution.
EPS_SCHEDULE = (1e-1, 1e-2, 1e-3, 1e-4, 1e-5)
#: Default wall-clock limit of one indirect solve (all stages), in seconds.
DEFAULT_TIME_LIMIT = 120.0


TIME_LIMIT_MESSAGE = "time limit reached"


@dataclass
class _Attempt:
    stage: str
    success: bool
    status: int
    message: str
    niter: int
    nodes: int
    sol: object = None


def _boundary(pmp, x0: np.ndarray, xT: np.ndarray):
    nx = pmp.nx
    eye, zero = np.eye(nx), np.zeros((nx, nx))
    dya = np.block([[eye, zero], [zero, zero]])
    dyb = np.block([[zero, zero], [pmp.final_dx, pmp.final_dlam]])

    def bc(ya, yb):
        return np.concatenate([ya[:nx] - x0, pmp.final_residual(yb[:nx], yb[nx:], xT)])

    def bc_jac(ya, yb):
        return dya, dyb

    return bc, bc_jac


def _quadrature_cost(sol, canonical: CanonicalSystem) -> float:
    """Gauss-Legendre (5 points) on every interval of solve_bvp's mesh, on its cubic interpolant."""
    a, b = sol.x[:-1], sol.x[1:]
    half = 0.5 * (b - a)
    nodes = (0.5 * (a + b))[:, None] + half[:, None] * _GAUSS_X[None, :]
    rates = canonical.rate(sol.sol(nodes.ravel())).reshape(nodes.shape)
    return float(np.sum(half[:, None] * _GAUSS_W[None, :] * rates))


def _run_bvp(problem, canonical, x0, t, y, tol, max_nodes, stage):
    bc, bc_jac = _boundary(problem.pmp, x0, problem.x_target)
    try:
        with np.errstate(all="ignore"):
            sol = solve_bvp(canonical.fun, bc, t, y, fun_jac=canonical.fun_jac, bc_jac=bc_jac, tol=tol, max_nodes=max_nodes)
    except TimeLimitReached:
        return _Attempt(stage, False, -2, TIME_LIMIT_MESSAGE, 0, t.size)
    except (ValueError, np.linalg.LinAlgError, FloatingPointError) as exc:
        return _Attempt(stage, False, -1, f"solve_bvp raised {type(exc).__name__}: {exc}", 0, t.size)
    ok = bool(sol.success) and np.isfinite(sol.y).all()
    return _Attempt(stage, ok, int(sol.status), str(sol.message), int(sol.niter), int(sol.x.size), sol)


def _solve_stages(problem, x0, t, y, eps_schedule, tol, max_nodes, stage, attempts, deadline):
    """Solve once per law in ``eps_schedule`` (None = unconstrained), seeding each from the last."""
    attempt = None
    for eps in eps_schedule:
        canonical = canonical_system(problem, eps, deadline)
        label = stage if eps is None else f"{stage} (eps={eps:g})"
        attempt = _run_bvp(problem, canonical, x0, t, y, tol, max_nodes, label)
        attempts.append(attempt)
        if not attempt.success:
            return attempt, canonical
        t, y = attempt.sol.x, attempt.sol.y
    return attempt, canonical


def _from_seed(problem, x0, seed, schedule, tol, max_nodes, stage, attempts, deadline):
    """The TPBVP from a solved trajectory: its switching structure is known, so the smoothing
    starts at ``eps_final`` and falls back to the schedule's last three entries."""
    t, y = seed.t, np.vstack([seed.x.T, seed.lam.T])
    best, canonical = _solve_stages(problem, x0, t, y, schedule[-1:], tol, max_nodes, stage, attempts, deadline)
    if not best.success and best.status != -2 and len(schedule) > 1:
        best, canonical = _solve_stages(problem, x0, t, y, schedule[-3:], tol, max_nodes, stage, attempts, deadline)
    return best, canonical


def _bounded_seed(problem, x0, deadline, attempts):
    """The direct solution of the bounded problem on half the problem's grid (started from
    the unconstrained optimum, see :meth:`DirectCollocation.solve`), every other node of it;
    None if it failed."""
    from .direct import solve_direct

    seed = solve_direct(problem, x0, max(problem.N // 2, 2), time_limit=max(deadline - time.perf_counter(), 1e-3))
    if not seed.success:
        attempts.append(_Attempt("bounded seed", False, seed.status, f"direct solve failed: {seed.message}", 0, 0))
        return None
    return dataclasses.replace(seed.thinned(), info={})


def _lqr_guess(problem, x0, t):
    try:
        gain = lqr(problem)
    except UnsupportedProblemError:
        s = (t / t[-1])[:, None]
        return ((1 - s) * x0 + s * problem.x_target).T, np.zeros((problem.nx, t.size))
    x, lam = gain.linear_closed_loop(x0, t)
    return x.T, lam.T


def solve_indirect(
    problem,
    x0,
    *,
    tol: float = 1e-6,
    max_nodes: int = 50_000,
    attempt_max_nodes: int = 5_000,
    initial_guess: Trajectory | None = None,
    continuation: bool = True,
    continuation_steps: int = 4,
    max_halvings: int = 4,
    direct_seed: bool = True,
    eps_schedule: tuple[float, ...] = EPS_SCHEDULE,
    raise_on_failure: bool = False,
    time_limit: float | None = DEFAULT_TIME_LIMIT,
    horizon: str | None = None,
) -> Trajectory:
    """Solve the PMP two-point boundary value problem of ``problem`` from ``x0``.

    Parameters
    ----------
    problem : ControlAffineProblem
        Solved as declared: with finite input bounds under the (smoothed) argmin-H law, for
        any positive definite ``R``; drop the bounds with ``problem.unbounded()`` for the
        unconstrained TPBVP.
    x0 : array, shape (nx,)
    tol : float
        solve_bvp's relative residual tolerance (also its boundary tolerance).
    max_nodes : int
        solve_bvp's mesh limit for the direct-seeded solve.
    attempt_max_nodes : int
        Mesh limit for the cold and continuation solves (at most ``max_nodes``).
    initial_guess : Trajectory, optional
        Seed for the cold stage instead of the LQR guess (e.g. a neighbouring solution).
    continuation : bool
        Whether to run the continuation in ``x0`` when the cold and direct-seeded starts fail.
    continuation_steps : int
        Initial number of equal steps from the target to ``x0``; failed steps are halved
        up to ``max_halvings`` times.
    direct_seed : bool
        Whether to seed from :func:`~octoolbox.solve_direct` when the cold start failed.
    eps_schedule : tuple of float
        Smoothing of the saturated law, relative to each input's bound range, driven down
        in this order (constrained problems only); the last entry is ``eps_final``.
    raise_on_failure : bool
        Raise :class:`~octoolbox.SolverError` instead of returning ``success=False``.
    time_limit : float or None
        Wall-clock limit of the whole solve in seconds (default :data:`DEFAULT_TIME_LIMIT`;
        ``None`` for none). A solve that reaches it returns ``success=False`` and says so.
    horizon : {None, "auto"}
        ``"auto"``: while the running-cost rate at ``T`` is not negligible
        (``tail_rate > HORIZON_TOL``), solve again on a horizon 1.5 times longer (a multiple
        of ``dt``, at most 8 times the problem's ``T``), seeded with the last solution held at
        its end. The result's ``T`` is the horizon used; ``info["horizon"]`` lists the tries.

    Returns
    -------
    Trajectory
        On solve_bvp's final mesh. ``success=False`` with solve_bvp's message when no
        stage converged; ``info["attempts"]`` lists every stage tried.

    Raises
    ------
    ValueError
        ``x0`` of the wrong shape or not finite.
    UnsupportedProblemError
        A pinned final state that no input moves near the target (see :func:`~octoolbox.lqr.check_final_conditions`).
    SolverError
        Only with ``raise_on_failure=True``.
    """
    x0 = check_x0(problem, x0)
    check_final_conditions(problem)
    if horizon is not None:
        if horizon != "auto":
            raise ValueError(f'horizon: expected None or "auto", got {horizon!r}')
        return _auto_horizon(problem, x0, dict(
            tol=tol, max_nodes=max_nodes, attempt_max_nodes=attempt_max_nodes, initial_guess=initial_guess,
            continuation=continuation, continuation_steps=continuation_steps, max_halvings=max_halvings,
            direct_seed=direct_seed, eps_schedule=eps_schedule, raise_on_failure=raise_on_failure, time_limit=time_limit))
    limit = check_time_limit(time_limit)
    quick_nodes = min(int(attempt_max_nodes), int(max_nodes))
    start = time.perf_counter()
    deadline = start + limit
    if problem.is_bounded:
        schedule = tuple(float(e) for e in eps_schedule)
        if not schedule:
            raise ValueError("eps_schedule: expected at least one smoothing value, got an empty sequence")
    else:
        schedule = (None,)
    nx = problem.nx
    attempts: list[_Attempt] = []

    def timed_out():
        return time.perf_counter() > deadline

    best = canonical = None
    seeded = problem.is_bounded and initial_guess is None and direct_seed
    if seeded:
        seed = _bounded_seed(problem, x0, deadline, attempts)
        if seed is not None:
            best, canonical = _from_seed(problem, x0, seed, schedule, tol, max_nodes, "bounded seed", attempts, deadline)
    if best is None or not best.success:
        if timed_out():
            best = best or _Attempt("cold", False, -2, TIME_LIMIT_MESSAGE, 0, 0)
        else:
            if initial_guess is not None:
                t0 = np.asarray(initial_guess.t, dtype=float)
                y0 = np.vstack([initial_guess.x.T, initial_guess.lam.T])
            else:
                t0 = problem.t_grid
                y0 = np.vstack(_lqr_guess(problem, x0, t0))
            best, canonical = _solve_stages(problem, x0, t0, y0, schedule, tol, quick_nodes, "cold", attempts, deadline)

    if not best.success and direct_seed and not seeded and not timed_out():
        from .direct import solve_direct

        direct = solve_direct(problem, x0, time_limit=max(deadline - time.perf_counter(), 1e-3))
        if direct.success:
            best, canonical = _from_seed(problem, x0, direct, schedule, tol, max_nodes, "direct seed", attempts, deadline)
        else:
            attempts.append(_Attempt("direct seed", False, direct.status, f"direct solve failed: {direct.message}", 0, 0))

    if not best.success and continuation and not timed_out():
        best, canonical = _continuation(problem, x0, schedule, tol, quick_nodes, continuation_steps, max_halvings,
                                        attempts, deadline) or (best, canonical)

    elapsed = time.perf_counter() - start
    if best.success:
        final = best
    else:
        # A failed continuation step solved for an intermediate state, not for x0: return the
        # last iterate of a stage that solved for x0 itself, so a failure still starts at x0.
        final = next((a for a in reversed(attempts) if a.sol is not None and not a.stage.startswith("continuation")), None)
    message = best.message
    if not best.success and (timed_out() or any(a.status == -2 for a in attempts)):
        message = f"time limit of {limit:g} s reached after {elapsed:.3g} s (last stage: {best.stage}: {best.message})"
    info = {
        "attempts": [(a.stage, bool(a.success), a.message, a.niter, a.nodes) for a in attempts],
        "constrained": problem.is_bounded,
        "eps_final": schedule[-1],
    }
    niter = sum(a.niter for a in attempts)
    if final is None:
        nan = np.full((1, nx), np.nan)
        result = Trajectory(
            t=np.array([0.0]), x=nan, u=np.full((1, problem.nu), np.nan), lam=nan, cost=float("nan"),
            success=False, status=best.status, message=message, solve_time=elapsed, method="indirect",
            T=problem.T, dt=problem.dt, niter=niter, problem_name=problem.name, info=info,
        )
    else:
        sol = final.sol
        law = canonical if final is best else canonical_system(problem, schedule[-1] if problem.is_bounded else None)

        def interpolant(t, _sol=sol, _law=law):
            y = _sol.sol(t)
            return y[:nx].T, _law.u(y).T, y[nx:].T

        x, u, lam = interpolant(sol.x)
        cost = _quadrature_cost(sol, law) + problem.terminal_value(x[-1])
        result = Trajectory(
            t=sol.x, x=x, u=u, lam=lam, cost=cost, success=best.success,
            status=best.status, message=message, solve_time=elapsed, method="indirect", T=problem.T,
            dt=problem.dt, niter=niter, problem_name=problem.name, info=info, interpolant=interpolant,
            tail_rate=tail_rate(law.rate(sol.y[:, [0, -1]])),
        )
    if raise_on_failure and not result.success:
        raise SolverError(
            f"solve_indirect: problem {problem.name!r} from x0 = {x0} did not converge: {result.message} "
            f"(stages tried: {[a[0] for a in info['attempts']]}); try a larger max_nodes, a looser tol or an "
            "initial_guess",
            result,
        )
    return result


def _auto_horizon(problem, x0, options: dict) -> Trajectory:
    """``solve_indirect(..., horizon="auto")``: lengthen T until the tail rate is negligible."""
    start = time.perf_counter()
    deadline = start + check_time_limit(options["time_limit"])
    result = solve_indirect(problem, x0, **options)
    tries = [(problem.T, bool(result.success), float(result.tail_rate))]
    current = problem
    while result.success and not result.tail_rate <= HORIZON_TOL and current.T < 8 * problem.T:
        remaining = deadline - time.perf_counter()
        if remaining <= 0:
            break
        T = min(current.dt * math.ceil(1.5 * current.N), current.dt * 8 * problem.N)
        current = current.replace(T=T)
        held = np.linspace(result.t[-1], T, 5)[1:]  # the last solution, held at its end
        seed = dataclasses.replace(
            result, t=np.r_[result.t, held], x=np.vstack([result.x, np.repeat(result.x[-1:], 4, axis=0)]),
            u=np.vstack([result.u, np.repeat(result.u[-1:], 4, axis=0)]),
            lam=np.vstack([result.lam, np.repeat(result.lam[-1:], 4, axis=0)]), interpolant=None)
        result = solve_indirect(current, x0, **{**options, "initial_guess": seed, "time_limit": remaining})
        tries.append((current.T, bool(result.success), float(result.tail_rate)))
    return dataclasses.replace(result, solve_time=time.perf_counter() - start, info={**result.info, "horizon": tries})


def _continuation(problem, x0, schedule, tol, max_nodes, steps, max_halvings, attempts, deadline):
    """Walk ``x_target + s (x0 - x_target)`` from s = 0 to 1; returns (attempt, canonical) or None."""
    xt = problem.x_target
    t = problem.t_grid
    y = np.vstack([np.repeat(xt[:, None], t.size, axis=1), np.zeros((problem.nx, t.size))])
    s, step, halvings = 0.0, 1.0 / max(1, steps), 0
    last = None
    while s < 1.0 - 1e-12:
        s_next = min(1.0, s + step)
        x0_s = xt + s_next * (x0 - xt)
        if s == 0.0:
            t, y = problem.t_grid, np.vstack(_lqr_guess(problem, x0_s, problem.t_grid))
        attempt, canonical = _solve_stages(problem, x0_s, t, y, schedule, tol, max_nodes, f"continuation s={s_next:.3g}",
                                           attempts, deadline)
        if attempt.status == -2:
            return attempt, canonical
        if attempt.success:
            s, t, y, last = s_next, attempt.sol.x, attempt.sol.y, (attempt, canonical)
            continue
        halvings += 1
        if halvings > max_halvings:
            return last if last is not None and s >= 1.0 - 1e-12 else (attempt, canonical)
        step *= 0.5
    return last
