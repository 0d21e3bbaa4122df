"""Open-loop solvers: indirect (PMP boundary value problem) and direct (collocation NLP)."""

from .direct import DirectCollocation, solve_direct
from .indirect import solve_indirect

__all__ = ["DirectCollocation", "solve_direct", "solve_indirect"]
