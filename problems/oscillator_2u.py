"""Linear reference: a lightly damped harmonic oscillator with two coupled actuators.

    x' = A x + B u,  A = [[0, 1], [-w^2, -2 zeta w]],  B = [[1, 0], [0.5, 1]],
    w = 1 rad/s, zeta = 0.1,  Q = diag(1, 1),  R = [[1, 0.5], [0.5, 2]] (non-diagonal).

A textbook LTI system (e.g. K. J. Astrom and R. M. Murray, "Feedback Systems", 2nd ed.,
Sec. 2.2) chosen so that the infinite-horizon optimum is known exactly: V(x0) = 1/2 x0'P x0
and lam(0) = P x0 with P from the continuous algebraic Riccati equation. The closed loop
decays like exp(-0.9 t) or faster, so T = 20 s makes the fixed end x(T) = 0 cost less than
1e-10 relative.
"""

import casadi as ca
import numpy as np

from octoolbox import ControlAffineProblem

OMEGA = 1.0
ZETA = 0.1
A = np.array([[0.0, 1.0], [-OMEGA**2, -2 * ZETA * OMEGA]])
B = np.array([[1.0, 0.0], [0.5, 1.0]])
R = np.array([[1.0, 0.5], [0.5, 2.0]])


def make_problem(T: float = 20.0) -> ControlAffineProblem:
    """The oscillator; ``T`` defaults to 20 s (long enough to stand in for infinity)."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 2)
    return ControlAffineProblem(
        x, u, ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), u),
        Q=np.eye(2), R=R, T=T, dt=0.05, name="oscillator_2u",
    )
