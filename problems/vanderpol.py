"""Van der Pol oscillator with an additive input, regulated to the origin.

    x1' = x2,   x2' = mu (1 - x1^2) x2 - x1 + u,   mu = 2,
    L = 1/2 (x'Qx + R u^2),  Q = I,  R = 4,  constrained variant |u| <= 1.

The oscillator (B. van der Pol, "On relaxation-oscillations", Phil. Mag. 1926) in its
Lienard-free textbook form with the input added to the acceleration, as in the octoolbox
core issue; mu = 2 makes the origin an unstable focus-node (eigenvalues 1, 1 of the
linearisation), so the controller must stabilise it. The bound |u| <= 1 is the one of
CasADi's Van der Pol direct-collocation example (which uses mu = 1 and another cost).
T = 10 s and dt = 0.05 s follow the paper's grid.
"""

import casadi as ca
import numpy as np

from octoolbox import ControlAffineProblem

MU = 2.0


def make_problem(constrained: bool = False, T: float = 10.0) -> ControlAffineProblem:
    """Van der Pol regulation; ``constrained=True`` adds |u| <= 1."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u")
    xdot = ca.vertcat(x[1], MU * (1 - x[0] ** 2) * x[1] - x[0] + u)
    return ControlAffineProblem(
        x, u, xdot,
        Q=np.eye(2), R=4.0,
        u_min=-1.0 if constrained else None, u_max=1.0 if constrained else None,
        T=T, dt=0.05, name="vanderpol",
    )
