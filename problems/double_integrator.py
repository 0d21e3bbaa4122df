"""Linear reference: the double integrator x1' = x2, x2' = u with Q = I, R = 1.

The classic LQR example (e.g. B. D. O. Anderson and J. B. Moore, "Optimal Control: Linear
Quadratic Methods", 1990): the Riccati solution is P = [[sqrt(3), 1], [1, sqrt(3)]], so
V(x0) = 1/2 x0'P x0 exactly. Closed-loop poles at (-sqrt(3) +- i)/2, hence T = 20 s.
Constrained variant |u| <= 1.
"""

import casadi as ca
import numpy as np

from octoolbox import ControlAffineProblem


def make_problem(constrained: bool = False, T: float = 20.0) -> ControlAffineProblem:
    """The double integrator; ``constrained=True`` adds |u| <= 1."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u")
    return ControlAffineProblem(
        x, u, ca.vertcat(x[1], u),
        Q=np.eye(2), R=1.0,
        u_min=-1.0 if constrained else None, u_max=1.0 if constrained else None,
        T=T, dt=0.05, name="double_integrator",
    )
