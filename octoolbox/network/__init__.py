"""The co-state neural network: model, training, and the CasADi-to-torch bridge."""

from .casadi_torch import casadi_to_torch, rk4_step
from .conn import CoNN
from .training import plot_history, train_conn

__all__ = ["CoNN", "casadi_to_torch", "plot_history", "rk4_step", "train_conn"]
