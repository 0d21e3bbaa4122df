"""The data pipeline: initial states, optimal trajectories (the training set) and windows.

``uniform_grid`` / ``box_grid`` / ``box_random`` give initial states; :func:`generate_dataset`
solves the unconstrained TPBVP from each (in parallel) into a :class:`CostateDataset`;
:func:`sliding_windows` cuts it into the paper's training windows.
"""

from ..exceptions import DatasetError, DatasetMismatchError
from .dataset import FORMAT_VERSION, CostateDataset, SolveFailure
from .generate import generate_dataset
from .neighbours import DistanceTable, HorizonWarning
from .sampling import box_grid, box_random, uniform_grid
from .windows import Windows, sliding_windows, split_trajectories

__all__ = [
    "FORMAT_VERSION",
    "CostateDataset",
    "DatasetError",
    "DatasetMismatchError",
    "DistanceTable",
    "HorizonWarning",
    "SolveFailure",
    "Windows",
    "box_grid",
    "box_random",
    "generate_dataset",
    "sliding_windows",
    "split_trajectories",
    "uniform_grid",
]
