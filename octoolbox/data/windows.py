"""The paper's sliding windows over stored trajectories, and train/validation splits.

For each trajectory ``i`` and each ``k = 0, ..., N - n - 1`` (``N - n`` windows per
trajectory, as in the paper, Sec. IV) a window holds the network input ``x_k``, the target
co-states ``lam_{k..k+n-1}`` and the state window ``x_{k..k+n-1}`` used by the continuity
loss.

On *sampled* data (``dataset.sampled``) the input held over ``[t_k, t_{k+1})`` is chosen
with the *next* discrete co-state (``u_k = argmin l(x_k, u) + p_{k+1}' Phi(x_k, u)``, see
:mod:`octoolbox.sampled_pmp`), so a window pairs ``x_k`` with ``p_{k+1..k+n}``: the network's
first output at ``x_k`` is what the controller at ``x_k`` needs. A trajectory of ``N`` points
then gives ``N - 1 - n`` windows.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from ..validation import is_integer
from .dataset import CostateDataset

__all__ = ["Windows", "sliding_windows", "split_trajectories"]


@dataclass(frozen=True, eq=False)
class Windows:
    """Sliding windows of length ``n``, flattened over trajectories and start indices.

    Windows are ordered by trajectory, then by ``k``. Arrays are read-only copies.

    Attributes
    ----------
    x_in : ndarray, shape (W, nx)
        Network input ``x_k``.
    lam_target : ndarray, shape (W, n, nx)
        Target co-states ``lam_k, ..., lam_{k+n-1}`` (sampled data: ``p_{k+1}, ..., p_{k+n}``).
    x_window : ndarray, shape (W, n, nx)
        States ``x_k, ..., x_{k+n-1}`` (``x_window[:, 0] == x_in``).
    traj_index : ndarray of int, shape (W,)
        Trajectory (row of the dataset) each window comes from.
    k : ndarray of int, shape (W,)
        Start index of each window on the grid.
    n : int
        Window length (the co-state prediction length; the paper: 11).
    dt : float or None
        Grid step, needed by the continuity loss (None if the source had none).
    """

    x_in: np.ndarray
    lam_target: np.ndarray
    x_window: np.ndarray
    traj_index: np.ndarray
    k: np.ndarray
    n: int
    dt: float | None = None

    def __len__(self) -> int:
        """Number of windows ``W``."""
        return int(self.x_in.shape[0])

    @property
    def nx(self) -> int:
        """Number of states."""
        return int(self.x_in.shape[1])


def _trajectory_arrays(data) -> tuple[np.ndarray, np.ndarray, float | None]:
    if isinstance(data, CostateDataset):
        if data.sampled:  # x_k with p_{k+1} (module docstring)
            return data.x[:, :-1], data.lam[:, 1:], data.dt
        return data.x, data.lam, data.dt
    if isinstance(data, (tuple, list)) and len(data) == 2:
        x, lam = (np.asarray(a, dtype=float) for a in data)
        if x.ndim == 2:
            x = x[None]
        if lam.ndim == 2:
            lam = lam[None]
        if x.ndim != 3 or x.shape != lam.shape:
            raise ValueError(
                f"data: expected x and lam of one shape (M, N, nx) (or (N, nx) for one trajectory), got "
                f"{np.shape(data[0])} and {np.shape(data[1])}"
            )
        return x, lam, None
    raise TypeError(
        f"data: expected a CostateDataset or a pair (x, lam) of arrays of shape (M, N, nx), got {type(data).__name__}"
    )


def sliding_windows(data, n: int, *, trajectories=None, dt: float | None = None) -> Windows:
    """Cut every trajectory into the paper's ``N - n`` overlapping windows of length ``n``.

    Parameters
    ----------
    data : CostateDataset or (x, lam)
        Trajectories; arrays of shape (M, N, nx), or (N, nx) for a single trajectory.
    n : int
        Window length, ``2 <= n <= N - 1`` (the paper: 11).
    trajectories : array of int, optional
        Only these trajectories (e.g. the training half of :func:`split_trajectories`);
        ``traj_index`` keeps their original numbers.
    dt : float, optional
        Grid step stored in the result; default: the dataset's ``dt`` (None for arrays).

    Returns
    -------
    Windows
        ``W = len(trajectories) * (N - n)`` windows (e.g. N = 201, n = 11: 190 per trajectory).

    Raises
    ------
    ValueError
        ``n`` out of range, bad array shapes, or trajectory indices out of range.
    TypeError
        ``n`` not an integer, or ``data`` of another type.
    """
    x, lam, data_dt = _trajectory_arrays(data)
    M, N, nx = x.shape
    if not is_integer(n):
        raise TypeError(f"n: expected an integer window length (the paper: 11), got {n!r} ({type(n).__name__})")
    if not 2 <= n <= N - 1:
        raise ValueError(
            f"n: expected 2 <= n <= N - 1 = {N - 1} for trajectories of N = {N} points, got {n}; choose a "
            "shorter window or a longer horizon (T / dt)"
        )
    n = int(n)
    if trajectories is None:
        rows = np.arange(M)
    else:
        rows = np.asarray(trajectories)
        if rows.dtype == bool:
            rows = np.flatnonzero(rows)
        rows = rows.astype(int).reshape(-1)
        if rows.size and (rows.min() < 0 or rows.max() >= M):
            raise ValueError(f"trajectories: expected indices in [0, {M - 1}], got min {rows.min()}, max {rows.max()}")
    per = N - n

    def windows(values: np.ndarray) -> np.ndarray:
        # (R, N-1, nx) -> view (R, N-n, nx, n) -> (R*(N-n), n, nx); the last point only
        # ever closes a window, as in the paper's k = 0 .. N-n-1.
        view = sliding_window_view(values[rows, : N - 1], n, axis=1)
        return np.ascontiguousarray(np.moveaxis(view, -1, 2)).reshape(rows.size * per, n, nx)

    x_window = windows(x)
    lam_target = windows(lam)
    x_in = x_window[:, 0].copy()
    traj_index = np.repeat(rows, per)
    k = np.tile(np.arange(per), rows.size)
    for arr in (x_in, lam_target, x_window, traj_index, k):
        arr.flags.writeable = False
    return Windows(
        x_in=x_in, lam_target=lam_target, x_window=x_window, traj_index=traj_index, k=k, n=n,
        dt=data_dt if dt is None else float(dt),
    )


def split_trajectories(data, *, validation: float = 0.2, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Split trajectories (not windows) into training and validation sets at random.

    Splitting whole trajectories keeps validation windows from overlapping training ones.

    Parameters
    ----------
    data : CostateDataset or int
        The dataset, or its number of trajectories ``M``.
    validation : float, default 0.2
        Fraction held out, ``0 <= validation < 1``; rounded, with at least one trajectory
        in each set when ``validation > 0`` and ``M >= 2``.
    seed : int, default 0
        Seed of ``numpy.random.default_rng``.

    Returns
    -------
    train, val : ndarray of int
        Sorted trajectory indices; together they are ``0 .. M-1``.

    Raises
    ------
    ValueError
        ``validation`` outside ``[0, 1)``, or ``M < 1``.
    """
    M = len(data) if isinstance(data, CostateDataset) else data
    if not is_integer(M) or M < 1:
        raise ValueError(f"data: expected a CostateDataset or a number of trajectories >= 1, got {data!r}")
    if not isinstance(validation, (numbers.Real, np.floating)) or not 0.0 <= validation < 1.0:
        raise ValueError(f"validation: expected a fraction in [0, 1), got {validation!r}; e.g. validation=0.2")
    M = int(M)
    n_val = int(round(validation * M))
    if validation > 0 and M >= 2:
        n_val = min(max(n_val, 1), M - 1)
    perm = np.random.default_rng(seed).permutation(M)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])
