"""Closed-loop simulation: any controller ``x -> u`` applied with zero-order hold.

Each sample interval ``[t_k, t_k + dt]`` holds ``u_k = controller(x_k)`` constant (the
paper's setting) and integrates the augmented system ``[x; c]``, ``c' = L(x, u_k)``, with
``substeps`` classical RK4 steps, so the running cost is integrated along with the state.
The step is one CasADi Function ``(x, u) -> (x_next, cost increment)``, built once per
problem, ``dt`` and ``substeps`` (:func:`zoh_step_function`) and shared with
:func:`~octoolbox.solvers.sampled_data_optimum`.

Disturbances are state kicks ``x_k <- x_k + dx`` at the start of a step, before the
controller sees the state: a callable ``disturbance(t, x) -> dx`` (or ``None``), a
schedule ``[(time, dx), ...]``, or :func:`paper_disturbance`.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import casadi as ca
import numpy as np

from .validation import check_grid, check_substeps, check_x0, is_integer, positive_number

__all__ = ["ClosedLoop", "KickSchedule", "paper_disturbance", "simulate", "zoh_step_function"]


# ----------------------------------------------------------------------------- integrator
@functools.lru_cache(maxsize=64)
def _zoh_step(problem, dt: float, substeps: int) -> ca.Function:
    pmp = problem.pmp
    nx = problem.nx
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u", problem.nu)
    z = ca.SX.sym("z", nx + 1)
    rhs = ca.Function("aug", [z, u], [ca.vertcat(pmp.dynamics(z[:nx], u), pmp.L(z[:nx], u))])
    h = dt / substeps
    zk = ca.vertcat(x, 0)
    for _ in range(substeps):
        k1 = rhs(zk, u)
        k2 = rhs(zk + 0.5 * h * k1, u)
        k3 = rhs(zk + 0.5 * h * k2, u)
        k4 = rhs(zk + h * k3, u)
        zk = zk + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function(
        "zoh_step", [x, u], [ca.densify(zk[:nx]), ca.densify(zk[nx])], ["x", "u"], ["x_next", "cost"]
    )


def zoh_step_function(problem, dt: float | None = None, substeps: int = 10) -> ca.Function:
    """The zero-order-hold step ``(x, u) -> (x_next, cost)`` of ``problem`` over ``dt``.

    ``substeps`` RK4 steps of the augmented system ``[x; c]``, ``c' = L(x, u)``, ``c(0) = 0``;
    ``cost`` is the running cost integrated over the step. Built once per
    ``(problem, dt, substeps)`` and cached.
    """
    dt = positive_number(problem.dt if dt is None else dt, "dt")
    return _zoh_step(problem, dt, check_substeps(substeps))


# ---------------------------------------------------------------------------- disturbances
@dataclass(frozen=True)
class KickSchedule:
    """State kicks ``x(t_i) <- x(t_i) + magnitude_i * direction`` at times ``t_i``.

    ``direction`` ``None`` means the first unit vector ``e_0`` of the simulated problem.
    A kick at a time between samples acts at the first sample at or after it.
    """

    times: tuple[float, ...]
    magnitudes: tuple[float, ...]
    direction: tuple[float, ...] | None = None

    def resolve(self, nx: int) -> list[tuple[float, np.ndarray]]:
        """The kicks as ``[(time, dx), ...]`` with ``dx`` of shape (nx,)."""
        if self.direction is None:
            d = np.zeros(nx)
            d[0] = 1.0
        else:
            d = np.asarray(self.direction, dtype=float)
            if d.shape != (nx,):
                raise ValueError(f"direction: expected shape ({nx},) for this problem, got shape {d.shape}")
        return [(float(t), float(m) * d) for t, m in zip(self.times, self.magnitudes)]


def paper_disturbance(direction: Sequence[float] | None = None) -> KickSchedule:
    """The disturbance of the paper (Sec. V): kicks of +2 at t = 1 s and 2 s, -2 at 3 s and
    4 s, +1 at 5 s, added to the state along ``direction`` (default: the first state)."""
    d = None if direction is None else tuple(float(v) for v in np.ravel(direction))
    return KickSchedule(times=(1.0, 2.0, 3.0, 4.0, 5.0), magnitudes=(2.0, 2.0, -2.0, -2.0, 1.0), direction=d)


def _kick_table(disturbance, nx: int, t: np.ndarray, dt: float) -> np.ndarray | None:
    """Kicks per step, shape (K, nx), for a schedule; None for no disturbance or a callable."""
    if disturbance is None or callable(disturbance):
        return None
    if isinstance(disturbance, KickSchedule):
        entries = disturbance.resolve(nx)
    else:
        try:
            entries = [(float(tk), dx) for tk, dx in disturbance]
        except (TypeError, ValueError):
            raise TypeError(
                "disturbance: expected None, a callable disturbance(t, x) -> dx, a KickSchedule or a "
                f"list of (time, dx) pairs, got {disturbance!r}"
            ) from None
    K = t.size - 1
    kicks = np.zeros((K, nx))
    for tk, dx in entries:
        dx = np.asarray(dx, dtype=float)
        if dx.size != nx or not np.isfinite(dx).all():
            raise ValueError(f"disturbance: the kick at t = {tk} must be {nx} finite numbers, got {dx}")
        k = int(math.ceil(tk / dt - 1e-9))
        if not np.isfinite(tk) or k < 0 or k >= K:
            raise ValueError(
                f"disturbance: a kick at t = {tk} lies outside the simulated steps [0, {t[-1]}); it would never act"
            )
        kicks[k] += dx.reshape(nx)
    return kicks


# --------------------------------------------------------------------------------- result
@dataclass(frozen=True, eq=False)
class ClosedLoop:
    """The result of :func:`simulate`.

    Attributes
    ----------
    t : ndarray, shape (K + 1,)
    x : ndarray, shape (K + 1, nx)
        ``x[k]`` is the state the controller saw at ``t[k]`` (after any kick at ``t[k]``);
        ``x[K]`` the state at ``T``.
    u : ndarray, shape (K, nu)
        The input held over ``[t[k], t[k+1])``.
    kicks : ndarray, shape (K, nx)
        The disturbance added to the state at ``t[k]`` (zeros without disturbance).
    cost : float
        The running cost integrated over the run.
    step_costs : ndarray, shape (K,)
    final_distance : float
        ``|x(T) - x_target|`` (Euclidean norm).
    bounds_held : bool
        Every applied ``u`` lies within ``[u_min, u_max]`` (no tolerance).
    controller_time : ndarray, shape (K,)
        Seconds per controller call.
    success : bool
        The run reached ``T`` with finite states and inputs.
    status : int
        0 success, 1 a non-finite state or input stopped the run early.
    message : str
        Says how many controller steps fell back, when any did.
    dt, T : float
    substeps : int
    problem_name, controller_name : str
    info : dict
    fallback_steps : int
        Controller calls that fell back instead of applying their own solution (e.g. an
        :class:`~octoolbox.ExpertController` whose solve failed): the growth of the
        controller's ``fallback_count`` over the run; 0 for controllers without one.
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    kicks: np.ndarray
    cost: float
    step_costs: np.ndarray
    final_distance: float
    bounds_held: bool
    controller_time: np.ndarray
    success: bool
    status: int
    message: str
    dt: float
    T: float
    substeps: int
    problem_name: str = ""
    controller_name: str = ""
    info: dict = field(default_factory=dict)
    fallback_steps: int = 0

    def plot(self, axes=None, *, label: str | None = None, **line_kwargs):
        """Plot ``x`` and the held ``u`` against ``t`` in two stacked axes; returns the figure.

        Kicks show as vertical jumps of ``x``. Pass ``axes`` (two Axes) to overlay runs.
        """
        import matplotlib.pyplot as plt

        if axes is None:
            fig, axes = plt.subplots(2, 1, sharex=True, figsize=(7, 5), constrained_layout=True)
        else:
            fig = axes[0].figure
        label = label or self.controller_name or "closed loop"
        # Insert the pre-kick state so that a kick is drawn as a jump at its instant.
        kicked = np.flatnonzero(np.any(self.kicks != 0, axis=1))
        tt, xx = self.t, self.x
        if kicked.size:
            tt = np.insert(tt, kicked, tt[kicked])
            xx = np.insert(xx, kicked, xx[kicked] - self.kicks[kicked], axis=0)
        nx, nu = self.x.shape[1], self.u.shape[1]
        for i in range(nx):
            ax_label = f"{label} x[{i}]" if nx > 1 else f"{label}"
            axes[0].plot(tt, xx[:, i], label=ax_label, **line_kwargs)
        u_steps = np.vstack([self.u, self.u[-1:]]) if self.u.size else self.u
        for i in range(nu):
            ax_label = f"{label} u[{i}]" if nu > 1 else f"{label}"
            axes[1].step(self.t[: u_steps.shape[0]], u_steps[:, i], where="post", label=ax_label, **line_kwargs)
        axes[0].set_ylabel("x")
        axes[1].set_ylabel("u")
        axes[1].set_xlabel("t [s]")
        for ax in axes:
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize="small", loc="best")
        return fig


# ------------------------------------------------------------------------------- simulate
def _as_input(u: Any, nu: int) -> np.ndarray:
    u = np.asarray(u, dtype=float)
    if u.size != nu:
        raise ValueError(f"controller: expected an input of shape ({nu},), got shape {u.shape}")
    return u.reshape(nu)


def _fallback_count(controller) -> int:
    """The controller's ``fallback_count`` (0 where it has none)."""
    count = getattr(controller, "fallback_count", 0)
    return int(count) if is_integer(count) else 0


def simulate(
    problem,
    controller: Callable[[np.ndarray], np.ndarray],
    x0,
    *,
    T: float | None = None,
    dt: float | None = None,
    disturbance: Callable | KickSchedule | Sequence | None = None,
    substeps: int = 10,
) -> ClosedLoop:
    """Run ``controller`` in closed loop on ``problem`` from ``x0`` with zero-order hold.

    Parameters
    ----------
    problem : ControlAffineProblem
    controller : callable
        ``x (nx,) -> u (nu,)``; e.g. a :class:`~octoolbox.control.CoNNController` or a
        baseline. Its ``reset()``, if it has one, is called first, so a run does not depend
        on earlier runs.
    x0 : array, shape (nx,)
    T, dt : float, optional
        Duration and sample time; default the problem's. ``T / dt`` must be an integer.
    disturbance : callable, KickSchedule or list of (time, dx), optional
        ``disturbance(t, x) -> dx`` (or ``None``) is called at the start of every step; a
        schedule kicks at the first sample at or after each time. See :func:`paper_disturbance`.
    substeps : int
        RK4 steps per sample interval.

    Returns
    -------
    ClosedLoop
        With ``success=False`` (and the arrays filled with NaN from there on) if the state or
        the input became non-finite.

    Raises
    ------
    ValueError
        Bad ``x0``, ``T``, ``dt``, ``substeps`` or disturbance, or a controller output of the
        wrong size. Exceptions of the controller propagate (an
        :class:`~octoolbox.ExpertController` falls back instead of raising when its
        solve fails, unless built with ``fallback=False``; the steps that fell back are
        counted in ``ClosedLoop.fallback_steps``).
    """

    x0 = check_x0(problem, x0)
    T, dt, K = check_grid(problem, T, dt)
    substeps = check_substeps(substeps)
    nx, nu = problem.nx, problem.nu
    t = np.linspace(0.0, T, K + 1)
    kick_table = _kick_table(disturbance, nx, t, dt)
    kick_fn = disturbance if callable(disturbance) and not isinstance(disturbance, KickSchedule) else None

    step = zoh_step_function(problem, dt, substeps)
    buf, trigger = step.buffer()
    xb, ub = np.zeros(nx), np.zeros(nu)
    xn, cn = np.zeros(nx), np.zeros(1)
    for i, a in enumerate((xb, ub)):
        buf.set_arg(i, memoryview(a))
    buf.set_res(0, memoryview(xn))
    buf.set_res(1, memoryview(cn))

    X = np.full((K + 1, nx), np.nan)
    U = np.full((K, nu), np.nan)
    kicks = np.zeros((K, nx))
    costs = np.full(K, np.nan)
    ctime = np.full(K, np.nan)
    reset = getattr(controller, "reset", None)
    if callable(reset):
        reset()
    fallbacks_before = _fallback_count(controller)
    x = x0.copy()
    status, message = 0, "reached T"
    perf = time.perf_counter
    for k in range(K):
        if kick_table is not None:
            dx = kick_table[k]
        elif kick_fn is not None:
            dx = kick_fn(t[k], x.copy())
            dx = np.zeros(nx) if dx is None else np.asarray(dx, dtype=float).reshape(nx)
        else:
            dx = None
        if dx is not None:
            kicks[k] = dx
            x = x + dx
        X[k] = x
        if not np.isfinite(x).all():
            status, message = 1, f"the state became non-finite at t = {t[k]:g}"
            break
        c0 = perf()
        u = controller(x.copy())
        ctime[k] = perf() - c0
        u = _as_input(u, nu)
        U[k] = u
        if not np.isfinite(u).all():
            status, message = 1, f"the controller returned the non-finite input {u} at t = {t[k]:g}"
            break
        xb[:] = x
        ub[:] = u
        trigger()
        costs[k] = cn[0]
        x = xn.copy()
    else:
        X[K] = x
        if not np.isfinite(x).all():
            status, message = 1, f"the state became non-finite at t = {T:g}"

    fallback_steps = max(0, _fallback_count(controller) - fallbacks_before)
    if fallback_steps > 0:
        steps = int(np.isfinite(ctime).sum())
        message = (f"{message}; {fallback_steps} of {steps} controller steps fell back "
                   "(the controller's own solve failed there)")
    success = status == 0
    applied = U[np.isfinite(U).all(axis=1)]
    bounds_held = bool(np.all(applied >= problem.u_min) and np.all(applied <= problem.u_max))
    final = float(np.linalg.norm(X[K] - problem.x_target)) if success else float("nan")
    return ClosedLoop(
        t=t, x=X, u=U, kicks=kicks, cost=float(np.sum(costs)) if success else float("nan"), step_costs=costs,
        final_distance=final, bounds_held=bounds_held, controller_time=ctime, success=success, status=status,
        message=message, dt=dt, T=T, substeps=substeps, problem_name=problem.name,
        controller_name=getattr(controller, "name", None) or type(controller).__name__,
        fallback_steps=fallback_steps,
    )
