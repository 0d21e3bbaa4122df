"""Open-loop solvers: indirect (PMP boundary value problem), direct (collocation NLP) and
sampled (multiple shooting of the zero-order-hold problem, the sampled-data limit)."""

from .direct import DirectCollocation, solve_direct
from .indirect import solve_indirect
from .sampled import SampledDataOptimum, sampled_data_optimum

__all__ = ["DirectCollocation", "SampledDataOptimum", "sampled_data_optimum", "solve_direct", "solve_indirect"]
