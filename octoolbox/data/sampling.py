"""Initial states for a training set: the paper's uniform grid, tensor grids and random
samples in a box.

Every function returns a float array of shape ``(num_points, nx)``, the ``x0s`` argument of
:func:`~octoolbox.generate_dataset`.
"""

from __future__ import annotations

import numpy as np

from ..validation import is_integer

__all__ = ["box_grid", "box_random", "uniform_grid"]


def _count(value, arg: str, *, minimum: int = 1) -> int:
    if not is_integer(value):
        raise TypeError(f"{arg}: expected an integer >= {minimum}, got {value!r} ({type(value).__name__}); give a whole number")
    if value < minimum:
        raise ValueError(f"{arg}: expected an integer >= {minimum}, got {value}; give at least {minimum} point(s)")
    return int(value)


def _box(low, high) -> tuple[np.ndarray, np.ndarray]:
    """``low`` and ``high`` as finite float arrays of one shape (d,) with low < high."""
    arrays = []
    for arg, value in (("low", low), ("high", high)):
        try:
            arr = np.array(value, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{arg}: expected a number or a sequence of numbers, got {value!r}") from None
        if arr.ndim > 1:
            raise ValueError(f"{arg}: expected a number or a 1-D sequence (one entry per state), got shape {arr.shape}")
        if not np.isfinite(arr).all():
            raise ValueError(f"{arg}: expected finite numbers, got {arr}; a sampling box must be bounded")
        arrays.append(np.atleast_1d(arr))
    lo, hi = arrays
    if lo.shape != hi.shape:
        if lo.size == 1:
            lo = np.full(hi.shape, lo[0])
        elif hi.size == 1:
            hi = np.full(lo.shape, hi[0])
        else:
            raise ValueError(
                f"low, high: expected the same number of entries (one per state), got shapes {lo.shape} and "
                f"{hi.shape}; give both with nx entries"
            )
    bad = np.flatnonzero(lo >= hi)
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"low, high: expected low < high in every entry, got low[{i}] = {lo[i]} >= high[{i}] = {hi[i]}; "
            "swap them or widen the box"
        )
    return lo, hi


def uniform_grid(low: float, high: float, num: int) -> np.ndarray:
    """Evenly spaced scalar initial states, endpoints included (the paper's training set).

    Parameters
    ----------
    low, high : float
        Ends of the interval, ``low < high``.
    num : int
        Number of points, ``>= 1`` (``num = 1`` gives ``low``).

    Returns
    -------
    ndarray, shape (num, 1)
        ``numpy.linspace(low, high, num)`` as a column, one state per row.

    Examples
    --------
    The paper's 101 initial states in [-5, 5]:

    >>> uniform_grid(-5.0, 5.0, 101).shape
    (101, 1)

    Raises
    ------
    ValueError
        ``low`` or ``high`` not a finite number, ``low >= high``, or ``num < 1``.
    TypeError
        ``num`` not an integer.
    """
    for arg, value in (("low", low), ("high", high)):
        if np.ndim(value) != 0:
            raise ValueError(
                f"{arg}: uniform_grid samples one state, expected a number, got shape {np.shape(value)}; "
                "use box_grid(low, high, num_per_dim) for nx > 1"
            )
    lo, hi = _box(low, high)
    num = _count(num, "num")
    return np.linspace(lo[0], hi[0], num)[:, None]


def box_grid(low, high, num_per_dim) -> np.ndarray:
    """Tensor grid of initial states in the box ``low <= x <= high``, endpoints included.

    Parameters
    ----------
    low, high : array_like, shape (nx,), or float
        Corners of the box, ``low < high`` in every entry; a number is broadcast.
    num_per_dim : int or sequence of int, shape (nx,)
        Points along each axis (each ``>= 1``); an integer is used for every axis.

    Returns
    -------
    ndarray, shape (prod(num_per_dim), nx)
        All grid points; the last state varies fastest (``numpy.meshgrid(..., indexing="ij")``).

    Examples
    --------
    >>> box_grid([-3, -3], [3, 3], 20).shape
    (400, 2)

    Raises
    ------
    ValueError
        Bad box (see :func:`uniform_grid`), ``num_per_dim`` with the wrong number of entries
        or an entry ``< 1``.
    TypeError
        An entry of ``num_per_dim`` that is not an integer.
    """
    lo, hi = _box(low, high)
    nx = lo.size
    if np.ndim(num_per_dim) == 0:
        counts = [_count(num_per_dim, "num_per_dim")] * nx
    else:
        entries = list(num_per_dim)
        if len(entries) != nx:
            raise ValueError(
                f"num_per_dim: expected one count per state ({nx}), got {len(entries)} entries {entries}; "
                "give an integer or nx integers"
            )
        counts = [_count(c, f"num_per_dim[{i}]") for i, c in enumerate(entries)]
    axes = [np.linspace(lo[i], hi[i], counts[i]) for i in range(nx)]
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([m.ravel() for m in mesh], axis=1)


def box_random(low, high, num: int, *, seed: int | np.random.Generator = 0) -> np.ndarray:
    """Initial states drawn uniformly at random in the box ``low <= x < high``.

    Parameters
    ----------
    low, high : array_like, shape (nx,), or float
        Corners of the box, ``low < high`` in every entry; a number is broadcast.
    num : int
        Number of states, ``>= 1``.
    seed : int or numpy.random.Generator, default 0
        Seed of ``numpy.random.default_rng``: the same seed gives the same states.

    Returns
    -------
    ndarray, shape (num, nx)

    Raises
    ------
    ValueError
        Bad box (see :func:`uniform_grid`) or ``num < 1``.
    TypeError
        ``num`` not an integer, or ``seed`` neither an integer nor a Generator.
    """
    lo, hi = _box(low, high)
    num = _count(num, "num")
    if isinstance(seed, np.random.Generator):
        rng = seed
    elif is_integer(seed):
        rng = np.random.default_rng(int(seed))
    else:
        raise TypeError(f"seed: expected an integer or a numpy.random.Generator, got {seed!r}; give e.g. seed=0")
    return rng.uniform(lo, hi, size=(num, lo.size))
