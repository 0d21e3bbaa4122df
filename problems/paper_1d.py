"""The one-dimensional example of Lian & Inyang-Udoh, "Co-state Neural Network for Real-time
Nonlinear Optimal Control with Input Constraints", Sec. V.

    min 1/2 int_0^inf (x^2 + u^2) dt,   xdot = -x^2 + x + u,   x(inf) = 0.

The paper uses T = 10 s and dt = 0.05 s (N = 201 points) for the infinite horizon,
training states in [-5, 5], and |u| <= 20.1 for the constrained case (at x = -4 the
drift is -20, so u must exceed 20 to move towards the target).
"""

import casadi as ca

from octoolbox import ControlAffineProblem

#: The paper's input bound for the constrained case.
U_MAX_CONSTRAINED = 20.1


def make_problem(constrained: bool = False) -> ControlAffineProblem:
    """The paper's problem; ``constrained=True`` adds the bound |u| <= 20.1."""
    x = ca.SX.sym("x")
    u = ca.SX.sym("u")
    bound = U_MAX_CONSTRAINED if constrained else None
    return ControlAffineProblem(
        x, u, -x**2 + x + u,
        Q=1.0, R=1.0,
        u_min=None if bound is None else -bound, u_max=bound,
        T=10.0, dt=0.05, name="paper_1d",
    )
