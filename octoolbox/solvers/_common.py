"""Argument checks shared by the solvers."""

from __future__ import annotations

import numpy as np


def check_x0(problem, x0) -> np.ndarray:
    """``x0`` as a finite float array of shape (nx,), or a ValueError naming it."""
    try:
        arr = np.array(x0, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"x0: expected {problem.nx} numbers, got {x0!r}") from None
    if arr.size != problem.nx:
        raise ValueError(
            f"x0: expected shape ({problem.nx},) for problem {problem.name!r}, got {np.shape(x0)}; "
            f"give one number per state"
        )
    if not np.isfinite(arr).all():
        raise ValueError(f"x0: expected finite numbers, got {arr}; NaN and inf are not initial states")
    return arr
