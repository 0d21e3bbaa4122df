"""Closed-loop data aggregation: label the states a trained CoNN's own closed loops visit.

A CoNN is trained on optimal trajectories; in closed loop its small errors take it to states
near, but not on, those trajectories, where its errors can be larger (van der Pol with
abs(u) <= 1: just inside the edge of the set it can catch directly, its co-state is too large
and the loop crawls along a near-equilibrium). Data aggregation (DAgger: Ross, Gordon and
Bagnell, "A reduction of imitation learning and structured prediction to no-regret online
learning", AISTATS 2011) runs the model's closed loops from the training states, solves the
optimal control problem from states drawn from them, exactly as the training data were made,
and trains again on the union.

Two ways to draw the states:

* :func:`closed_loop_states`: uniformly from all the loops;
* :func:`departure_states`: only from the loops that cost clearly more than their optimal
  trajectory, around the sample where each first leaves it. Most loops of a good model are
  near-optimal, so a uniform draw labels states the model already gets right; where an input
  bound holds for a second (cart-pole with abs(F) <= 10) a switch a few samples late takes the
  pole out of reach, and the states that decide it are the few around the departure.
"""

from __future__ import annotations

import numpy as np

from ..validation import is_integer

__all__ = ["closed_loop_states", "departure_states"]


def closed_loop_states(problem, model, x0s, *, count: int, T: float | None = None, every: int = 10,
                       seed: int = 0) -> np.ndarray:
    """``count`` states drawn (uniformly, without replacement) from the closed loops of ``model``
    on ``problem`` from ``x0s``: every ``every``-th sample of each run, the initial state and
    the states within ``problem``'s ``1e-3`` of the target left out.

    Parameters
    ----------
    problem : ControlAffineProblem
        The problem the model serves (its bounds are the closed loop's).
    model : CoNN
    x0s : array, shape (M, nx)
    count : int
        States to return (fewer if the runs visit fewer).
    T : float, optional
        Duration of the runs (default the problem's horizon).
    every : int
        Keep every ``every``-th sample of a run.
    seed : int
        Seeds the draw.

    Returns
    -------
    ndarray, shape (min(count, visited), nx)
    """
    from .evaluate import conn_run

    _check_counts(count=count, every=every)
    visited = [conn_run(problem, model, x0, T=T).x[every::every] for x0 in np.atleast_2d(np.asarray(x0s, dtype=float))]
    return _draw(problem, visited, count, seed)


def departure_states(problem, model, dataset, *, count: int, T: float | None = None, ratio: float = 1.1,
                     deviation: float = 0.2, before: int = 4, after: int = 6, every: int = 2,
                     seed: int = 0) -> np.ndarray:
    """``count`` states drawn (uniformly, without replacement) from where the closed loops of
    ``model`` leave the optimal trajectories of ``dataset``.

    A loop from ``dataset.x0[i]`` counts when its cost exceeds ``ratio * dataset.cost[i]``.
    Its departure is the first sample at which its distance to the optimal trajectory
    (interpolated on the loop's grid; per state in units of half the spread of
    ``dataset.x0``) exceeds ``deviation``, or the sample of largest distance where none does;
    the candidates are every ``every``-th sample from ``before`` samples before the departure
    to ``after`` samples after it (the initial state and states within ``1e-3`` of the
    target left out).

    Parameters
    ----------
    problem : ControlAffineProblem
        The problem the model serves (its bounds are the closed loop's).
    model : CoNN
    dataset : CostateDataset
        Optimal trajectories with their costs (``dataset.cost``), e.g. the model's training data;
        trajectories without a recorded cost are skipped.
    count : int
        States to return (fewer if the departures offer fewer).
    T : float, optional
        Duration of the runs (default the problem's horizon).
    ratio : float
        Loops costing more than ``ratio`` times the optimum count (> 1).
    deviation : float
        Distance that marks the departure (> 0).
    before, after, every : int
        The window of samples around the departure and its stride.
    seed : int
        Seeds the draw.

    Returns
    -------
    ndarray, shape (min(count, candidates), nx)

    Raises
    ------
    ValueError
        A dataset without costs, or an argument out of its range.
    """
    from .evaluate import conn_run

    _check_counts(count=count, every=every)
    for name, value in (("before", before), ("after", after)):
        if not is_integer(value) or value < 0:
            raise ValueError(f"{name}: expected an integer >= 0, got {value!r}")
    if not (np.isfinite(ratio) and ratio > 1.0):
        raise ValueError(f"ratio: expected a number > 1 (loops costing more than ratio * the optimum), got {ratio!r}")
    if not (np.isfinite(deviation) and deviation > 0.0):
        raise ValueError(f"deviation: expected a positive distance, got {deviation!r}")
    if not np.isfinite(dataset.cost).any():
        raise ValueError("dataset: departure_states compares each loop's cost with its optimal trajectory's, but this "
                         "dataset records no costs (dataset.cost is all NaN); regenerate it with generate_dataset")
    spread = np.ptp(dataset.x0, axis=0) / 2
    scale = np.where(spread > 0, spread, 1.0)
    windows = []
    t_opt = np.asarray(dataset.t, dtype=float)
    for x0, x_opt, J_opt in zip(dataset.x0, dataset.x, dataset.cost):
        run = conn_run(problem, model, x0, T=T)
        if not np.isfinite(J_opt) or (np.isfinite(run.cost) and run.cost <= ratio * J_opt):
            continue  # no recorded optimum, or a loop close to it (a failed run, with a NaN cost, counts)
        t = np.arange(len(run.x)) * problem.dt
        reference = np.column_stack([np.interp(t, t_opt, x_opt[:, j]) for j in range(problem.nx)])
        distance = np.linalg.norm((run.x - reference) / scale, axis=1)
        distance = np.where(np.isfinite(distance), distance, np.inf)
        beyond = np.flatnonzero(distance > deviation)
        k = int(beyond[0]) if beyond.size else int(np.argmax(distance))
        windows.append(run.x[max(1, k - before):k + after + 1:every])
    return _draw(problem, windows, count, seed)


def _check_counts(**values) -> None:
    for name, value in values.items():
        if not is_integer(value) or value < 1:
            raise ValueError(f"{name}: expected a positive integer, got {value!r}")


def _draw(problem, pieces, count: int, seed: int) -> np.ndarray:
    """``count`` of the finite states of ``pieces`` farther than 1e-3 from the target, drawn uniformly."""
    target = np.asarray(problem.x_target, dtype=float)
    states = np.concatenate(pieces) if pieces else np.empty((0, problem.nx))
    states = states[np.all(np.isfinite(states), axis=1) & (np.linalg.norm(states - target, axis=1) > 1e-3)]
    rng = np.random.default_rng(seed)
    return states[np.sort(rng.choice(len(states), size=min(int(count), len(states)), replace=False))]
