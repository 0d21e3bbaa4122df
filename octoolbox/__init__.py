"""octoolbox: CasADi-centric optimal control with co-state neural networks.

The whole public surface lives here; see the README for a tour.
"""

from .exceptions import (
    BoundsError,
    FreeSymbolError,
    NonFiniteError,
    NotAffineError,
    NotDefiniteError,
    NotEquilibriumError,
    NotSymmetricError,
    OctoolboxError,
    ProblemDefinitionError,
    ProblemNotFoundError,
    ShapeError,
    SolverError,
    UnsupportedProblemError,
)
from .compare import Comparison, compare
from .library import list_problems, load_problem
from .lqr import LQR, lqr
from .pmp import PMPConditions, derive_pmp
from .problem import ControlAffineProblem
from .solvers import DirectCollocation, solve_direct, solve_indirect
from .trajectory import Trajectory

__version__ = "0.1.0"
