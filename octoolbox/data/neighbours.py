"""The second pass of :func:`~octoolbox.generate_dataset`: solved neighbours as seeds.

After every initial state has been solved once, the solved trajectories seed new solves:

* **neighbour check** (local minima): a constrained problem has local optima (van der Pol
  with ``|u| <= 1`` from (3, -2.3807): 29.93 where the optimum is 22.53). Each solved state
  is solved again from the trajectories of its ``k`` nearest solved neighbours (those whose
  first-order prediction of its value is below its cost, see :func:`plan`); a re-seeded
  solution whose cost is lower by more than ``RESEED_RTOL * |cost|`` replaces the first one
  (the lowest over the neighbours), and the state is counted as a local minimum;
* **rescue** (hard states): each failed state is solved from its nearest solved neighbours,
  nearest first, until one converges.

Neighbours are found in ``x0`` scaled by the per-coordinate standard deviation of all the
initial states, among the *first-pass* results only, and every task is a pure function of
its state and its seeds: the outcome does not depend on the order, the chunking or the
executor. A re-seeded solve is ``solve_indirect`` from the seed alone (no direct seed, no
continuation); on a bounded problem it smooths at ``eps_final`` directly (the seed's
switching structure is known) and falls back to the whole ``eps_schedule``. A check is
seeded with every other node of the neighbour's grid and may refine the mesh up to
``attempt_max_nodes`` (a speculative start, it should fail fast); a rescue is seeded with the
whole grid and may refine up to ``max_nodes``.

Also here: :class:`HorizonWarning` (trajectories that do not settle within ``T``), the
tail rates of stored trajectories, and :class:`DistanceTable` (success rate and solve time
against the distance from the target, :meth:`CostateDataset.by_distance`).
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import time

import numpy as np
from threadpoolctl import threadpool_limits

from ..solvers.canonical import canonical_system
from ..solvers.indirect import solve_indirect
from ..trajectory import Trajectory, tail_rate
from ..validation import is_integer

__all__ = ["DistanceTable", "HORIZON_WARN_RATE", "HorizonWarning", "RESEED_RTOL"]

#: A re-seeded solution replaces the first one when its cost is lower by more than this
#: fraction of ``|cost|`` (costs of one optimum from different seeds agree to ~1e-9).
RESEED_RTOL = 1e-6
#: :class:`HorizonWarning` when a stored trajectory's ``tail_rate`` (running-cost rate at
#: ``T`` relative to ``t = 0``) exceeds this.
HORIZON_WARN_RATE = 1e-3


class HorizonWarning(UserWarning):
    """Some solved trajectories do not settle within the horizon ``T``: their running-cost
    rate at ``T`` is above :data:`HORIZON_WARN_RATE` of its initial value, so ``T`` does not
    stand in for an infinite horizon there. Use a longer ``T`` in the problem, or
    ``solve_indirect(..., horizon="auto")`` for single states."""


# --------------------------------------------------------------------------- options
#: The re-seeding screen's tolerance: a neighbour's trapezoidal value prediction must lie this
#: fraction below a state's cost to seed it (see :func:`plan`).
SCREEN_RTOL = 1e-2


def check_neighbour_check(value, constrained: bool) -> int:
    """The number of neighbours of the check: ``None`` -> 1 for constrained data, else 0."""
    if value is None:
        return 1 if constrained else 0
    if not is_integer(value):
        raise TypeError(
            f"neighbour_check: expected None or an integer >= 0 (the number of solved neighbours each solved state "
            f"is re-seeded from), got {value!r} of type {type(value).__name__}; pass e.g. neighbour_check=2, or 0 to "
            "turn the check off"
        )
    if value < 0:
        raise ValueError(
            f"neighbour_check: expected None or an integer >= 0 (the number of solved neighbours each solved state "
            f"is re-seeded from), got {value}; pass e.g. neighbour_check=2, or 0 to turn the check off"
        )
    return int(value)


def check_rescue(value) -> bool:
    """``rescue`` as a bool; anything but True or False is refused."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"rescue: expected True or False, got {value!r} of type {type(value).__name__}; "
                        "pass rescue=False to leave failed states failed")
    return bool(value)


# --------------------------------------------------------------------------- planning
def plan(x0s: np.ndarray, success: np.ndarray, k: int, rescue: bool, cost: np.ndarray | None = None,
         lam0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The second pass's tasks from the first-pass results.

    With ``cost`` and ``lam0`` (the first-pass costs and initial co-states, ``lam0 = dV/dx0``),
    a check seeds state ``i`` from neighbour ``j`` only where the two solutions disagree
    about the value between them: the trapezoidal prediction
    ``cost[j] + (lam0[i] + lam0[j]) / 2 . (x0[i] - x0[j])`` (exact for a quadratic value, so
    for the LQR part of any problem) lies below ``cost[i]`` by more than ``SCREEN_RTOL`` of it
    (plus ``SCREEN_RTOL`` of the median cost, for the small values near the target).
    Two solutions on one smooth branch of optima agree to third order in the distance; a
    local optimum at ``i`` (another branch, a higher value) does not. This skips most
    re-solves (a first-order prediction from ``j`` alone lies below every convex value and
    would flag every state).

    Returns
    -------
    rows : ndarray of int, shape (n,)
        The states to solve again (positions in ``x0s``), in increasing order.
    is_rescue : ndarray of bool, shape (n,)
        True for a failed state (rescue), False for a solved one (check).
    seeds : ndarray of int, shape (n, m)
        Positions in ``x0s`` of each task's seeds, nearest first, ``-1`` padded.
    """
    from scipy.spatial import cKDTree

    solved = np.flatnonzero(success)
    failed = np.flatnonzero(~success)
    n_rescue = max(k, 2) if rescue else 0
    empty = np.zeros(0, dtype=int), np.zeros(0, dtype=bool), np.zeros((0, 0), dtype=int)
    if solved.size == 0 or (k == 0 and (n_rescue == 0 or failed.size == 0)):
        return empty
    spread = x0s.std(axis=0)
    scale = np.where(np.isfinite(spread) & (spread > 0), spread, 1.0)
    points = x0s / scale
    tree = cKDTree(points[solved])

    def nearest(rows: np.ndarray, count: int, drop_self: bool) -> np.ndarray:
        want = min(count + drop_self, solved.size)
        if rows.size == 0 or want == 0:
            return np.zeros((rows.size, 0), dtype=int)
        _, idx = tree.query(points[rows], k=want)
        found = solved[np.asarray(idx).reshape(rows.size, want)]
        if not drop_self:
            return found
        out = np.full((rows.size, min(count, want)), -1, dtype=int)
        for n, (i, line) in enumerate(zip(rows, found)):
            others = [j for j in line if j != i][: out.shape[1]]
            out[n, : len(others)] = others
        return out

    check_rows = solved if k > 0 else np.zeros(0, dtype=int)
    rescue_rows = failed if n_rescue > 0 else np.zeros(0, dtype=int)
    check_seeds = nearest(check_rows, k, True)
    if cost is not None and lam0 is not None and check_seeds.size:
        j = np.maximum(check_seeds, 0)
        slope = 0.5 * (lam0[j] + lam0[check_rows][:, None, :])
        predicted = cost[j] + np.einsum("rkn,rkn->rk", slope, x0s[check_rows][:, None, :] - x0s[j])
        own = cost[check_rows][:, None]
        typical = float(np.median(np.abs(cost[solved])))  # a floor near the target, where values vanish
        check_seeds = np.where(predicted < own - SCREEN_RTOL * (np.abs(own) + typical), check_seeds, -1)
    parts = [(check_rows, check_seeds), (rescue_rows, nearest(rescue_rows, n_rescue, False))]
    width = max(p[1].shape[1] for p in parts)
    rows = np.concatenate([p[0] for p in parts])
    seeds = np.full((rows.size, width), -1, dtype=int)
    start = 0
    for r, s in parts:
        seeds[start : start + r.size, : s.shape[1]] = s
        start += r.size
    is_rescue = np.concatenate([np.zeros(check_rows.size, bool), np.ones(rescue_rows.size, bool)])
    keep = (seeds >= 0).any(axis=1)
    order = np.argsort(rows[keep], kind="stable")
    return rows[keep][order], is_rescue[keep][order], seeds[keep][order]


# --------------------------------------------------------------------------- the pass
def second_pass(problem, x0s, merged, messages, options, k, rescue, chunksize, bar, run, sampled: bool = False) -> dict:
    """Re-seed solved states from their neighbours (``k`` > 0) and failed ones (``rescue``).

    ``merged`` (first-pass arrays over every state of ``x0s``) and ``messages`` are updated in
    place; ``run(fn, args, keys, done)`` calls ``done(key, fn(*arg))`` for every task, on the
    first pass's executor; ``bar`` is its progress bar; ``sampled``: the tasks solve the
    sampled problem (:func:`~octoolbox.sampled_data_optimum`). Returns the counts for the metadata.
    """
    start = time.perf_counter()
    rows, is_rescue, seeds = plan(x0s, merged["success"], k, rescue, merged["cost"], merged["lam"][:, 0])
    stats = {"reseeded_lower": 0, "rescued": 0, "second_pass_tasks": int(rows.size), "second_pass_wall_time": 0.0,
             "second_pass_solve_time": 0.0, "reseeded_lower_states": [], "rescued_states": []}
    if rows.size == 0:
        return stats
    first_cost = merged["cost"].copy()
    n_chunks = math.ceil(rows.size / chunksize)
    chunks = [np.arange(rows.size)[i::n_chunks] for i in range(n_chunks)]

    def payload(tasks: np.ndarray) -> tuple:
        s = seeds[tasks]
        seed_x = np.where((s >= 0)[..., None, None], merged["x"][np.maximum(s, 0)], np.nan)
        seed_lam = np.where((s >= 0)[..., None, None], merged["lam"][np.maximum(s, 0)], np.nan)
        base = np.where(is_rescue[tasks], np.nan, first_cost[rows[tasks]])
        return problem, x0s[rows[tasks]], is_rescue[tasks], seed_x, seed_lam, base, options, sampled

    results: list[tuple[np.ndarray, dict]] = []

    def done(tasks: np.ndarray, result: dict) -> None:
        results.append((tasks, result))
        bar.update(tasks.size)

    if not bar.disable:
        bar.total = bar.n + rows.size
        bar.set_description(f"re-seeding {problem.name} from neighbours")
        bar.refresh()
    args = (payload(tasks) for tasks in chunks)  # every seed from the first pass (made before any update)
    run(reseed_chunk, args, chunks, done)
    spent = np.zeros(rows.size)
    for tasks, result in results:
        spent[tasks] = result["time"]
        for j, t in enumerate(tasks):
            i = rows[t]
            if not result["replaced"][j]:
                if is_rescue[t]:
                    messages[i] = (f"{messages[i]} (re-seeded from {result['tries'][j]} solved neighbour(s): "
                                   f"failed too, last: {result['last_message'][j]})")
                continue
            for key in ("status", "iterations", "solve_time", "cost", "x", "lam"):
                merged[key][i] = result[key][j]
            merged["success"][i] = True
            messages[i] = result["message"][j]
            stats["rescued" if is_rescue[t] else "reseeded_lower"] += 1
            stats["rescued_states" if is_rescue[t] else "reseeded_lower_states"].append(int(i))
    for key in ("reseeded_lower_states", "rescued_states"):
        stats[key].sort()
    stats["second_pass_wall_time"] = time.perf_counter() - start
    stats["second_pass_solve_time"] = float(spent.sum())
    return stats


# --------------------------------------------------------------------------- the worker
def reseed_chunk(problem, x0s, is_rescue, seed_x, seed_lam, base_cost, options: dict, sampled: bool = False) -> dict:
    """Solve each task of a chunk from its seeds; the unit of work sent to an executor.

    ``seed_x``, ``seed_lam`` have shape (c, m, N, nx) (NaN rows are no seed); ``base_cost``
    is the first-pass cost (NaN for a rescue). Returns, over the chunk, ``replaced`` (a new
    solution is kept), ``seed`` (which of the task's seeds gave it, -1 none), ``tries``,
    ``time`` (seconds spent) and, where replaced, the new ``status``, ``iterations``,
    ``solve_time``, ``cost``, ``message``, ``x`` and ``lam``; ``last_message`` is
    the last failed try's message.
    """
    with threadpool_limits(limits=1, user_api="blas"):
        return _reseed_rows(problem, x0s, is_rescue, seed_x, seed_lam, base_cost, options, sampled)


def _reseed_rows(problem, x0s, is_rescue, seed_x, seed_lam, base_cost, options, sampled=False):
    c, m = seed_x.shape[:2]
    out = {
        "replaced": np.zeros(c, dtype=bool), "seed": np.full(c, -1), "tries": np.zeros(c, dtype=int),
        "time": np.zeros(c), "status": np.zeros(c, dtype=int), "iterations": np.zeros(c, dtype=int),
        "solve_time": np.zeros(c), "cost": np.full(c, np.nan), "message": [""] * c, "last_message": [""] * c,
        "x": np.full((c,) + seed_x.shape[2:], np.nan), "lam": np.full((c,) + seed_x.shape[2:], np.nan),
    }
    for i in range(c):
        start = time.perf_counter()
        best, rescue = base_cost[i], bool(is_rescue[i])
        for j in range(m):
            if not np.isfinite(seed_x[i, j]).all():
                continue
            out["tries"][i] += 1
            solve = _seeded_sampled_solve if sampled else _seeded_solve
            traj, grid, message = solve(problem, x0s[i], seed_x[i, j], seed_lam[i, j], options, rescue)
            if grid is None:
                out["last_message"][i] = message
                continue
            if rescue or traj.cost < best - RESEED_RTOL * abs(base_cost[i]):
                best = traj.cost
                out["replaced"][i], out["seed"][i] = True, j
                out["status"][i], out["iterations"][i], out["solve_time"][i] = traj.status, traj.niter, traj.solve_time
                out["cost"][i], out["message"][i] = traj.cost, traj.message
                out["x"][i], out["lam"][i] = grid.x, grid.lam
                if rescue:
                    break  # nearest first: the first success is kept
        out["time"][i] = time.perf_counter() - start
    return out


def _default(name: str):
    return inspect.signature(solve_indirect).parameters[name].default


def _seeded_solve(problem, x0, sx, slam, options: dict, rescue: bool):
    """(trajectory, its uniform-grid version or None when it failed, message).

    A check (speculative, the bulk of the pass) is seeded with every other node of the
    neighbour's grid, like solve_indirect's own bounded seed: on van der Pol it converges as
    often as from the whole grid, 25 % faster. A rescue gets the whole grid."""
    seed = Trajectory(
        t=problem.t_grid, x=sx, u=np.zeros((sx.shape[0], problem.nu)), lam=slam, cost=float("nan"),
        success=True, status=0, message="neighbour seed", solve_time=0.0, method="indirect", T=problem.T, dt=problem.dt,
    )
    if not rescue:
        seed = seed.thinned()
    opts = {**options, "initial_guess": seed, "direct_seed": False, "continuation": False}
    if rescue:  # like solve_indirect's direct-seeded stage, a trusted seed may use max_nodes
        opts["attempt_max_nodes"] = opts.get("max_nodes", _default("max_nodes"))
    schedules = [None]
    if problem.is_bounded:
        schedule = tuple(float(e) for e in opts.get("eps_schedule", _default("eps_schedule")))
        schedules = [schedule[-1:]] + ([schedule] if len(schedule) > 1 else [])
    traj, start, niter = None, time.perf_counter(), 0
    for schedule in schedules:
        if schedule is not None:
            opts["eps_schedule"] = schedule
        try:
            traj = solve_indirect(problem, x0, **opts)
        except Exception as exc:  # a bad seed must not lose the others
            return None, None, f"solve_indirect raised {type(exc).__name__}: {exc}"
        niter += traj.niter
        if traj.success or traj.status == -2:  # converged, or out of time
            break
    traj = dataclasses.replace(traj, solve_time=time.perf_counter() - start, niter=niter)  # both schedules
    if not traj.success:
        return traj, None, traj.message
    grid = traj.resample()
    if not (np.isfinite(grid.x).all() and np.isfinite(grid.lam).all()):
        return traj, None, "converged, but the trajectory on the uniform grid is not finite"
    return traj, grid, traj.message


def _seeded_sampled_solve(problem, x0, sx, slam, options: dict, rescue: bool):
    """:func:`_seeded_solve` for the sampled problem: :func:`~octoolbox.sampled_data_optimum`
    from the neighbour's states and the inputs of the sampled box-QP model at its co-states
    (``u_k`` from ``x_k`` and ``p_{k+1}``, :mod:`octoolbox.sampled_pmp`); the whole grid
    for a rescue and a check alike (IPOPT's cost does not grow with the seed)."""
    from ..solvers.sampled import sampled_data_optimum
    from ..sampled_pmp import sampled_conditions

    cond = sampled_conditions(problem, substeps=options.get("substeps", 10))
    K = sx.shape[0] - 1
    u = np.asarray(cond.u_expand.map(K)(sx[:-1].T, slam[1:].T), dtype=float).T.reshape(K, problem.nu)
    seed = Trajectory(
        t=problem.t_grid, x=sx, u=np.vstack([u, u[-1:]]), lam=slam, cost=float("nan"), success=True, status=0,
        message="neighbour seed", solve_time=0.0, method="sampled", T=problem.T, dt=problem.dt,
    )
    try:
        traj = sampled_data_optimum(problem, x0, initial_guess=seed, **options)
    except Exception as exc:  # a bad seed must not lose the others
        return None, None, f"sampled_data_optimum raised {type(exc).__name__}: {exc}"
    if not traj.success:
        return traj, None, traj.message
    return traj, traj, traj.message


# --------------------------------------------------------------------------- horizon
def tail_rates(problem, x: np.ndarray, lam: np.ndarray, eps: float | None) -> np.ndarray:
    """``tail_rate`` of each stored trajectory from its ends on the grid (running-cost rate
    at ``T`` over the rate at 0, with the law the TPBVP was solved with: ``eps`` for the
    smoothed argmin-H law, None for the unconstrained one)."""
    M = x.shape[0]
    if M == 0:
        return np.zeros(0)
    ends = np.concatenate([x[:, [0, -1]], lam[:, [0, -1]]], axis=2)  # (M, 2, 2 nx)
    y = ends.reshape(2 * M, -1).T
    rates = canonical_system(problem, eps).rate(y).reshape(M, 2)
    return np.array([tail_rate(r) for r in rates])


def horizon_message(name: str, T: float, x0: np.ndarray, tail: np.ndarray) -> str | None:
    """The :class:`HorizonWarning` text, or None when every trajectory settles within T."""
    bad = np.flatnonzero(tail > HORIZON_WARN_RATE)
    if bad.size == 0:
        return None
    worst = bad[np.argmax(tail[bad])]
    return (
        f"generate_dataset {name!r}: {bad.size} of {tail.size} solved trajectories do not settle within T = {T:g} s "
        f"(running-cost rate at T above {HORIZON_WARN_RATE:g} of its initial value; worst x0 = "
        f"{[float(v) for v in x0[worst]]} with tail_rate {tail[worst]:.3g}), so T does not stand in for an infinite "
        "horizon there (dataset.tail_rate has every rate); use a longer T in the problem (problem.replace(T=...)), "
        'or solve_indirect(..., horizon="auto") for single states'
    )


# --------------------------------------------------------------------------- reporting
class DistanceTable(list):
    """Rows (dicts) of success rate, median solve time and count against the distance of
    ``x0`` from the target, one per quantile bin; ``str()`` formats them as a table.

    Keys of each row: ``low``, ``high`` (distance range), ``count`` (initial states in the
    bin, failures included), ``solved``, ``failed``, ``success_rate``, ``median_solve_time``
    (seconds, over every state of the bin, failures included; NaN when unknown).
    """

    def __str__(self) -> str:
        head = f"{'distance':>19}  {'count':>6}  {'solved':>6}  {'failed':>6}  {'success':>7}  {'median time':>11}"
        lines = [head]
        for r in self:
            lines.append(
                f"[{r['low']:8.4g}, {r['high']:8.4g}]  {r['count']:6d}  {r['solved']:6d}  {r['failed']:6d}  "
                f"{100 * r['success_rate']:6.1f}%  {r['median_solve_time']:9.3g} s"
            )
        return "\n".join(lines)


def distance_table(distance: np.ndarray, solved: np.ndarray, solve_time: np.ndarray, bins: int) -> DistanceTable:
    """The rows of :class:`DistanceTable` from per-state distances, success flags and times."""
    table = DistanceTable()
    if distance.size == 0:
        return table
    edges = np.unique(np.quantile(distance, np.linspace(0.0, 1.0, bins + 1)))
    which = np.clip(np.searchsorted(edges, distance, side="right") - 1, 0, max(edges.size - 2, 0))
    for b in range(max(edges.size - 1, 1)):
        members = which == b
        if not members.any():
            continue
        times = solve_time[members]
        times = times[np.isfinite(times)]
        n, ok = int(members.sum()), int(solved[members].sum())
        table.append({
            "low": float(edges[b]), "high": float(edges[min(b + 1, edges.size - 1)]), "count": n, "solved": ok,
            "failed": n - ok, "success_rate": ok / n,
            "median_solve_time": float(np.median(times)) if times.size else float("nan"),
        })
    return table
