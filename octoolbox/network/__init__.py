"""The co-state neural network: model, training, the CasADi-to-torch bridge, and the
deployed form (:mod:`octoolbox.network.deployed`, NumPy and CasADi only).

The model, training and bridge import torch (seconds), so they load on first use: the
exports can read a deployed network without it (as :mod:`octoolbox` loads this package).
"""

from importlib import import_module

_HOME = {"CoNN": ".conn", "casadi_to_torch": ".casadi_torch", "rk4_step": ".casadi_torch",
         "plot_history": ".training", "train_conn": ".training", "refine_closed_loop": ".refine",
         "ClosedLoopScore": ".selection", "closed_loop_score": ".selection", "select_conn": ".selection"}
__all__ = sorted(_HOME)


def __getattr__(name: str):
    if name not in _HOME:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(import_module(_HOME[name], __name__), name)


def __dir__():
    return sorted(set(globals()) | set(_HOME))
