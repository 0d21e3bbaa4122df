r"""Model selection by closed loop: which of several trained CoNNs steers best.

``train_conn`` keeps the iterate with the lowest validation *loss*, the fit of the co-states
along optimal trajectories. Two trainings that differ only in their seed fit about equally
well and can still steer very differently where the inputs sit on their bounds: on the
cart-pole's bounded tests, seeds of the same data and settings reached the target from 48 to
88 % of the states. :func:`closed_loop_score` measures what a user measures, on states that
are not test states: from the initial states of the training data's own trajectories it runs
the model's closed loops (the controller's box-QP law held over each sample, in torch, as
:func:`~octoolbox.network.refine.refine_closed_loop` simulates them) and compares their costs
with the optimal costs the data store,

.. math:: g_i = J_i / J^*_i - 1 \text{ over the data's horizon } [0, T_{data}],

a state counting as reached when ``|x(T) - x_target| <= tol``. The score is the mean of
``min(g_i, cap)`` with every state that is not reached (or whose loop diverged) counted as
``cap``: a tail of expensive loops and a few false equilibria both raise it.
:func:`select_conn` trains nothing: it scores given models and returns the best.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import torch

from ..validation import check_grid, positive_int, positive_number
from .refine import NEGLIGIBLE_COST, closed_loop_program, rollout_costs
from .training import torch_threads

__all__ = ["ClosedLoopScore", "closed_loop_score", "select_conn"]


@dataclasses.dataclass(frozen=True)
class ClosedLoopScore:
    """A model's closed loops from a dataset's initial states (:func:`closed_loop_score`).

    Attributes
    ----------
    states : int
        Initial states scored.
    reached_fraction : float
        Fraction whose closed loop ends within ``tol`` of the target.
    median_gap, p95_gap : float
        Median and 95th percentile of ``J / J* - 1`` over the reached states (NaN if none).
    score : float
        Mean of ``min(gap, cap)``, the states not reached counted as ``cap``: lower is better.
    """

    states: int
    reached_fraction: float
    median_gap: float
    p95_gap: float
    score: float

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _check_dataset(dataset):
    from ..data.dataset import CostateDataset

    if not isinstance(dataset, CostateDataset):
        raise TypeError(f"dataset: expected a CostateDataset (its stored optimal costs are the reference), got "
                        f"{type(dataset).__name__}")
    cost = np.asarray(dataset.cost, dtype=float)
    finite = np.isfinite(cost)
    if not finite.any():
        raise ValueError(f"dataset: none of its {len(cost)} trajectories stores a finite optimal cost; generate it "
                         "with generate_dataset (which records each solve's cost)")
    # a state at the target has a cost of round-off: its gap would be round-off over round-off
    rows = np.flatnonzero(finite & (cost > NEGLIGIBLE_COST * np.median(cost[finite])))
    if rows.size == 0:
        raise ValueError(f"dataset: every one of its {len(cost)} trajectories starts at the target (optimal cost "
                         f"{np.max(cost[finite]):.3g} at most); score on data from states away from it")
    return rows


def closed_loop_score(conn, dataset, problem=None, *, tol: float = 1e-2, T: float | None = None,
                      max_states: int | None = 512, cap: float = 1.0, substeps: int = 4, seed: int = 0,
                      num_threads: int | None = 1) -> ClosedLoopScore:
    """Score a trained CoNN by its closed loops from the initial states of ``dataset``.

    Parameters
    ----------
    conn : CoNN
        The model (left unchanged).
    dataset : CostateDataset
        Data of the problem the model serves, with the optimal cost of each trajectory: the
        model's own training data, or any other of the same problem. Continuous or sampled.
    problem : ControlAffineProblem, optional
        The problem of the closed loops (default: ``dataset.problem``, else ``conn.problem``),
        with the bounds the controller serves.
    tol : float
        ``|x(T) - x_target|`` (2-norm) below which a loop has reached the target.
    T : float, optional
        Length of the closed loops, a multiple of ``problem.dt`` (default: the data's horizon).
        The gaps are always over the data's horizon; a longer ``T`` only gives slow loops the
        time to settle before ``tol`` is checked.
    max_states : int or None
        Score at most this many states, drawn at random (``seed``); None: all of them.
    cap : float
        The largest gap one state contributes to the score, and what a state not reached
        contributes.
    substeps : int
        RK4 steps per sample of the simulation (the study harness uses 10; on six cart-pole
        models 4 gave the same scores to 1e-5, one closed loop of 512 reached at 10 and not at
        4, for 55-60 % of the time: 0.8 s against 1.3-1.5 s).
    seed : int
        Seeds the draw of states.
    num_threads : int or None
        torch CPU threads while scoring (None leaves torch's setting alone).

    Returns
    -------
    ClosedLoopScore

    Raises
    ------
    TypeError
        ``dataset`` is not a CostateDataset.
    ValueError
        Non-positive ``tol`` or ``cap``; a ``T`` that is not a multiple of ``dt`` or shorter than
        the data's horizon; a dataset without finite costs or whose problem has another ``nx``.
    UnsupportedProblemError
        A law without a closed form (as ``CoNNController(qp="exact")`` reports).
    """
    rows = _check_dataset(dataset)
    tol, cap = positive_number(tol, "tol"), positive_number(cap, "cap")
    max_states = positive_int(max_states, "max_states")
    problem = problem if problem is not None else dataset.problem
    program, problem = closed_loop_program(conn, problem, substeps=substeps)
    if dataset.x0.shape[1] != problem.nx:
        raise ValueError(f"dataset: its states have {dataset.x0.shape[1]} entries, the problem "
                         f"{problem.name!r} has nx = {problem.nx}; score the model on data of its own problem")
    T_data, _, horizon = check_grid(problem, float(dataset.t[-1] - dataset.t[0]), problem.dt)
    T, _, samples = check_grid(problem, T_data if T is None else T, problem.dt)
    if samples < horizon:
        raise ValueError(f"T: expected at least the data's horizon {T_data:g} (the gaps are over it), got {T:g}")
    if max_states is not None and len(rows) > max_states:
        rows = np.sort(np.random.default_rng(seed).choice(rows, max_states, replace=False))
    x = torch.as_tensor(dataset.x0[rows], dtype=torch.float64)
    with torch_threads(positive_int(num_threads, "num_threads")), torch.no_grad():
        model = conn if next(conn.parameters()).dtype == torch.float64 else copy.deepcopy(conn).to(torch.float64)
        training = model.training
        model.eval()
        J, x = rollout_costs(model, program, x, horizon)
        if samples > horizon:  # time to settle; the gaps stay those over the data's horizon
            x = rollout_costs(model, program, x, samples - horizon)[1]
        model.train(training)
    J, x = J.numpy(), x.numpy()
    gap = J / np.asarray(dataset.cost)[rows] - 1.0
    error = np.linalg.norm(x - np.asarray(problem.x_target), axis=1)
    reached = np.isfinite(gap) & np.isfinite(error) & (error <= tol)
    kept = gap[reached]
    return ClosedLoopScore(
        states=int(len(rows)), reached_fraction=float(reached.mean()),
        median_gap=float(np.median(kept)) if kept.size else float("nan"),
        p95_gap=float(np.percentile(kept, 95)) if kept.size else float("nan"),
        score=float(np.mean(np.where(reached, np.minimum(gap, cap), cap))),
    )


def select_conn(models, dataset, problem=None, **options):
    """The model with the lowest :func:`closed_loop_score` on ``dataset`` (ties: the first).

    Parameters
    ----------
    models : sequence of CoNN
        Candidates of the same problem, e.g. trainings with different seeds.
    dataset, problem, **options
        As :func:`closed_loop_score` (the same states score every model).

    Returns
    -------
    CoNN
        The chosen model itself (not a copy), with ``meta["selection"]``: every candidate's
        score, training seed and the training settings in which the candidates differ
        (``settings``, e.g. ``descent_weight``; empty where they differ only in the seed), and the
        position of the chosen one.

    Raises
    ------
    ValueError
        No models, or anything :func:`closed_loop_score` refuses.
    TypeError
        A candidate that is not a CoNN.
    """
    from .conn import CoNN

    models = list(models)
    if not models:
        raise ValueError("models: expected at least one trained CoNN, got none")
    for i, model in enumerate(models):
        if not isinstance(model, CoNN):
            raise TypeError(f"models[{i}]: expected a CoNN, got {type(model).__name__}")
    scores = [closed_loop_score(model, dataset, problem, **options) for model in models]
    values = [s.score if math.isfinite(s.score) else math.inf for s in scores]
    chosen = int(np.argmin(values))
    model = models[chosen]
    trained = [m.meta.get("training", {}) for m in models]
    keys = sorted({k for t in trained for k in t} - {"seed"} - _RUN_RECORDS)
    differ = [k for k in keys if any(t.get(k) != trained[0].get(k) for t in trained)]
    model.meta["selection"] = {
        "chosen": chosen, "scores": [s.as_dict() for s in scores],
        "seeds": [t.get("seed") for t in trained],
        "settings": [{k: t.get(k) for k in differ} for t in trained],
        "options": {k: v for k, v in options.items() if k != "num_threads"},
    }
    return model


#: What a training records about its run rather than its settings (left out of the settings compared).
_RUN_RECORDS = {"epochs_run", "windows_train", "windows_val", "best_val_loss", "adam_windows_per_s", "wall_time_s"}
