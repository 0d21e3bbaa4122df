"""A user's problem file (``octoolbox.load_problem`` and the command line read it by path):
a damped Duffing oscillator with a force input, regulated to rest.

    x1' = x2,   x2' = -x1 - x1^3 - 0.3 x2 + u,   L = 1/2 (5 x1^2 + x2^2 + u^2 / 2).
"""

import casadi as ca
import numpy as np

import octoolbox as ot


def make_problem() -> ot.ControlAffineProblem:
    """The Duffing oscillator, T = 8 s (its optimal closed loop settles within 4 s)."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u")
    xdot = ca.vertcat(x[1], -x[0] - x[0] ** 3 - 0.3 * x[1] + u)
    return ot.ControlAffineProblem(x, u, xdot, Q=np.diag([5.0, 1.0]), R=0.5, T=8.0, dt=0.05, name="duffing")
