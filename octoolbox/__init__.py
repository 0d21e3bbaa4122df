"""octoolbox: CasADi-centric optimal control with co-state neural networks.

The whole public surface lives here; see the README for a tour. The layout follows the
pipeline: problem -> pmp -> solvers -> data -> network -> control -> simulate.
"""

from .exceptions import (
    ArtifactError,
    BoundsError,
    FreeSymbolError,
    ModelMismatchError,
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
from .problem import ControlAffineProblem
from .pmp import PMPConditions, derive_pmp
from .lqr import LQR, lqr
from .trajectory import Trajectory
from .solvers import DirectCollocation, solve_direct, solve_indirect
from .compare import Comparison, compare
from .library import list_problems, load_problem
from .data import (
    CostateDataset,
    DatasetError,
    Windows,
    box_grid,
    box_random,
    generate_dataset,
    sliding_windows,
    split_trajectories,
    uniform_grid,
)
from .network import CoNN, casadi_to_torch, plot_history, train_conn
from .control import (
    BoxQP,
    ClipQP,
    CoNNController,
    ExpertController,
    LQRController,
    LQRCostate,
    NMPCController,
    OSQPQP,
    QpsolversQP,
    make_box_qp,
)
from .simulate import ClosedLoop, KickSchedule, paper_disturbance, simulate
from .sampled_data import SampledDataOptimum, sampled_data_optimum
from .reproduce import reproduce

__version__ = "0.1.0"
