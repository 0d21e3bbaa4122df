"""octoolbox: CasADi-centric optimal control with co-state neural networks.

The whole public surface lives here; see the README for a tour. The layout follows the
pipeline: problem -> pmp -> solvers -> data -> network -> control -> simulate.
"""

from .exceptions import (
    ArtifactError,
    BoundsError,
    DatasetError,
    DatasetMismatchError,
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
from .sampled_pmp import SampledConditions, discrete_lqr, sampled_conditions
from .lqr import LQR, lqr
from .trajectory import Trajectory
from .solvers import DirectCollocation, SampledDataOptimum, sampled_data_optimum, solve_direct, solve_indirect
from .compare import Comparison, compare
from .library import list_problems, list_studies, load_problem, load_study
from .study.spec import Network, Run, Study, Target, TestStates, TrainingStates, Variant
from .data import (
    CostateDataset,
    DistanceTable,
    HorizonWarning,
    SolveFailure,
    Windows,
    box_grid,
    box_random,
    generate_dataset,
    sliding_windows,
    split_trajectories,
    uniform_grid,
)
from .control import (
    BoxQP,
    ClipQP,
    ExactQP,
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
from .export import ExportedController, GeneratedC, HarnessTiming, controller_function, export_controller, generate_c

__version__ = "0.2.0"

# The network and everything built on it import torch (seconds): load them on first use,
# so that solvers, data-generation workers and the CLI start fast.
_LAZY = {
    "CoNN": "network", "casadi_to_torch": "network", "plot_history": "network", "train_conn": "network",
    "refine_closed_loop": "network", "closed_loop_score": "network", "select_conn": "network",
    "ClosedLoopScore": "network",
    "reproduce": "study.runner", "check_onnx": "export.onnx_export", "export_onnx": "export.onnx_export",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'octoolbox' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
