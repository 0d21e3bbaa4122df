"""Cart-pole balancing upright (4 states, force input).

State (p, theta, p', theta') with theta = 0 upright; frictionless cart and a uniform pole,
with the parameters of A. G. Barto, R. S. Sutton and C. W. Anderson, "Neuronlike adaptive
elements that can solve difficult learning control problems", IEEE TSMC 1983: cart mass
1.0 kg, pole mass 0.1 kg, pole half-length 0.5 m, g = 9.8 m/s^2, force bound |F| <= 10 N;
equations of motion as corrected by R. V. Florian, "Correct equations for the dynamics of
the cart-pole system" (2007), without friction. Both accelerations are affine in F.
Weights Q = diag(1, 10, 0.1, 0.1), R = 0.1 (a common LQR tuning that favours the angle).
"""

import casadi as ca
import numpy as np

from octoolbox import ControlAffineProblem

M_CART, M_POLE, HALF_LENGTH, GRAVITY = 1.0, 0.1, 0.5, 9.8
FORCE_MAX = 10.0


def make_problem(constrained: bool = False, T: float = 10.0) -> ControlAffineProblem:
    """Cart-pole upright balancing; ``constrained=True`` adds |F| <= 10 N."""
    x = ca.SX.sym("x", 4)
    F = ca.SX.sym("F")
    theta, p_dot, theta_dot = x[1], x[2], x[3]
    total = M_CART + M_POLE
    s, c = ca.sin(theta), ca.cos(theta)
    tmp = (F + M_POLE * HALF_LENGTH * theta_dot**2 * s) / total
    theta_dd = (GRAVITY * s - c * tmp) / (HALF_LENGTH * (4.0 / 3.0 - M_POLE * c**2 / total))
    p_dd = tmp - M_POLE * HALF_LENGTH * theta_dd * c / total
    bound = FORCE_MAX if constrained else None
    return ControlAffineProblem(
        x, F, ca.vertcat(p_dot, theta_dot, p_dd, theta_dd),
        Q=np.diag([1.0, 10.0, 0.1, 0.1]), R=0.1,
        u_min=None if bound is None else -bound, u_max=bound,
        T=T, dt=0.05, name="cartpole",
    )
