"""Feedback controllers ``u = controller(x)``: the CoNN controller and its box-QP backends,
and the baselines it is compared with (LQR, the expert in the loop, direct NMPC)."""

from .baselines import ExpertController, LQRController, LQRCostate, NMPCController
from .controller import CoNNController, as_predictor
from .exact_qp import ExactQP
from .qp import BoxQP, ClipQP, OSQPQP, QpsolversQP, active_set_box_qp, make_box_qp

__all__ = [
    "BoxQP",
    "ClipQP",
    "CoNNController",
    "ExactQP",
    "ExpertController",
    "LQRController",
    "LQRCostate",
    "NMPCController",
    "OSQPQP",
    "QpsolversQP",
    "active_set_box_qp",
    "as_predictor",
    "make_box_qp",
]
