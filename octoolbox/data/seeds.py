"""Seeds of the sampled problem's solves from continuous optima of the same states.

The sampled problem (:func:`~octoolbox.sampled_data_optimum`) is a nonconvex NLP: from its
default initial guess (the direct-collocation optimum with a fixed end state) IPOPT may fail,
and a state re-seeded from a neighbour then lands in that neighbour's basin, which may not be
the best. The continuous optimum of the same state is a guess in the right basin: its input,
held over each sample, is a feasible input sequence of the sampled problem within a fraction
of a percent of the sampled optimum's cost. Measured on a torque-limited pendulum (``benchmarks/problems/pendulum.py``):
from the default guess 72 of 494 states were stored at a swing-up costing 34.2 where the
continuous optimum costs 18.1; from the continuous optimum IPOPT converges to 18.07 in 0.4 s.
"""

from __future__ import annotations

import hashlib
import types

import numpy as np

from ..problem import ControlAffineProblem


def seed_table(guesses, problem: ControlAffineProblem, x0s: np.ndarray, constrained: bool) -> list:
    """Per row of ``x0s``: a seed ``(t, x, u)`` (a namespace, as ``initial_guess`` takes it) from the
    trajectory of ``guesses`` that starts there, or None where ``guesses`` holds no such state. ``u``
    is the continuous optimal input along it: the argmin of the box QP at the stored co-state.

    Raises
    ------
    TypeError
        ``guesses`` is not a CostateDataset.
    ValueError
        ``guesses`` holds sampled data, or unconstrained data for a constrained solve or the converse.
    DatasetMismatchError
        ``guesses`` was made for another problem.
    """
    from ..control.exact_qp import data_inputs
    from .dataset import CostateDataset

    if not isinstance(guesses, CostateDataset):
        raise TypeError(f"guesses: expected a CostateDataset of continuous optima (generate_dataset(...)), got "
                        f"{type(guesses).__name__}")
    if guesses.sampled:
        raise ValueError("guesses: expected continuous data (generate_dataset(..., sampled=False)), got sampled data; "
                         "the seeds are the continuous optima of the same states")
    if bool(guesses.constrained) != bool(constrained):
        want = "constrained" if constrained else "unconstrained"
        have = "constrained" if guesses.constrained else "unconstrained"
        raise ValueError(f"guesses: expected {want} data for constrained={bool(constrained)}, got {have} data; "
                         f"generate the seeds with constrained={bool(constrained)}")
    guesses.check_problem(problem)
    lookup = {_key(x0): i for i, x0 in enumerate(guesses.x0)}
    rows = [lookup.get(_key(x0)) for x0 in x0s]
    used = sorted({i for i in rows if i is not None})
    if not used:
        return [None] * len(rows)
    nx, N = problem.nx, guesses.N
    _, u = data_inputs(problem, guesses.x[used].reshape(-1, nx), guesses.lam[used].reshape(-1, nx))  # one batch
    inputs = dict(zip(used, u.reshape(len(used), N, problem.nu)))
    t = np.asarray(guesses.t, dtype=float)
    return [None if i is None else types.SimpleNamespace(t=t, x=guesses.x[i], u=inputs[i]) for i in rows]


def seeds_digest(table: list) -> str:
    """A SHA-256 of the seeds (the checkpoint's key: other seeds give other results)."""
    h = hashlib.sha256()
    for seed in table:
        h.update(b"-" if seed is None else np.ascontiguousarray(seed.x).tobytes())
        h.update(b"" if seed is None else np.ascontiguousarray(seed.u).tobytes())
    return h.hexdigest()


def _key(x0) -> bytes:
    """A state as a lookup key: rounded to 1e-9 (a grid point computed twice may differ in its last
    bits), -0.0 as 0.0."""
    return np.ascontiguousarray(np.round(np.asarray(x0, dtype=float), 9) + 0.0).tobytes()
