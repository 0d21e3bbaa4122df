"""Closed-loop data aggregation: label the states a trained CoNN's own closed loops visit.

A CoNN is trained on optimal trajectories; in closed loop its small errors take it to states
near, but not on, those trajectories, where its errors can be larger (van der Pol with
abs(u) <= 1: just inside the edge of the set it can catch directly, its co-state is too large
and the loop crawls along a near-equilibrium). Data aggregation (DAgger: Ross, Gordon and
Bagnell, "A reduction of imitation learning and structured prediction to no-regret online
learning", AISTATS 2011) runs the model's closed loops from the training states, solves the
optimal control problem from states drawn from them, exactly as the training data were made,
and trains again on the union.
"""

from __future__ import annotations

import numpy as np

from ..validation import is_integer

__all__ = ["closed_loop_states"]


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

    for name, value in (("count", count), ("every", every)):
        if not is_integer(value) or value < 1:
            raise ValueError(f"{name}: expected a positive integer, got {value!r}")
    target = np.asarray(problem.x_target, dtype=float)
    visited = [conn_run(problem, model, x0, T=T).x[every::every] for x0 in np.atleast_2d(np.asarray(x0s, dtype=float))]
    states = np.concatenate(visited) if visited else np.empty((0, problem.nx))
    states = states[np.all(np.isfinite(states), axis=1) & (np.linalg.norm(states - target, axis=1) > 1e-3)]
    rng = np.random.default_rng(seed)
    return states[np.sort(rng.choice(len(states), size=min(int(count), len(states)), replace=False))]
