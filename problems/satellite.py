"""Rigid satellite with three momentum wheels, with a terminal cost and a free final state.

State x = (v, w): Euler angles v = (phi, theta, psi) (3-2-1) and body rates w; input u: the
three control torques. As published with the HJB_NN examples (T. Nakamura-Zimmerer, Q. Gong
and W. Kang, "Adaptive deep learning for high-dimensional Hamilton-Jacobi-Bellman equations",
SIAM J. Sci. Comput. 2021; repository Tenavi/HJB_NN, ``examples/satellite``):

    v' = E(v) w,   w' = J^-1 (S(w) R(v) h + B u),

with J = diag(2, 3, 4), the wheels' total momentum h = (1, 1, 1) in the inertial frame,
S(w) = -[w x], R(v) the 3-2-1 rotation matrix and the torque map
B = [[1, 1/20, 1/10], [1/15, 1, 1/10], [1/10, 1/15, 1]]. The cost is
1/2 int_0^20 (|v|^2 + 10 |w|^2 + 0.5 |u|^2) dt + 1/2 (|v(20)|^2 + |w(20)|^2) with x(20)
free (the publication's W1..W5 = 1, 10, 0.5, 1, 1). Eight of the publication's optimal
solutions are in ``shared/peer/satellite_hjb_nn.npz`` and tests/test_terminal.py checks them.
"""

import casadi as ca
import numpy as np

from octoolbox import ControlAffineProblem

INERTIA = np.diag([2.0, 3.0, 4.0])
WHEEL_MOMENTUM = np.ones(3)
TORQUE_MAP = np.array([[1.0, 1 / 20, 1 / 10], [1 / 15, 1.0, 1 / 10], [1 / 10, 1 / 15, 1.0]])
W1, W2, W3, W4, W5 = 1.0, 10.0, 0.5, 1.0, 1.0


def _rotation(v):
    ph, th, ps = v[0], v[1], v[2]
    c, s = ca.cos, ca.sin
    return ca.vertcat(
        ca.horzcat(c(th) * c(ps), c(th) * s(ps), -s(th)),
        ca.horzcat(s(ph) * s(th) * c(ps) - c(ph) * s(ps), s(ph) * s(th) * s(ps) + c(ph) * c(ps), c(th) * s(ph)),
        ca.horzcat(c(ph) * s(th) * c(ps) + s(ph) * s(ps), c(ph) * s(th) * s(ps) - s(ph) * c(ps), c(th) * c(ph)),
    )


def make_problem(T: float = 20.0, terminal: bool = True) -> ControlAffineProblem:
    """The published problem; ``terminal=False`` pins x(T) = 0 instead of the terminal cost."""
    x = ca.SX.sym("x", 6)
    u = ca.SX.sym("u", 3)
    v, w = x[:3], x[3:]
    ph, th = v[0], v[1]
    E = ca.vertcat(
        ca.horzcat(1, ca.sin(ph) * ca.tan(th), ca.cos(ph) * ca.tan(th)),
        ca.horzcat(0, ca.cos(ph), -ca.sin(ph)),
        ca.horzcat(0, ca.sin(ph) / ca.cos(th), ca.cos(ph) / ca.cos(th)),
    )
    S_w = ca.vertcat(ca.horzcat(0, w[2], -w[1]), ca.horzcat(-w[2], 0, w[0]), ca.horzcat(w[1], -w[0], 0))
    torque = ca.mtimes(S_w, ca.mtimes(_rotation(v), ca.DM(WHEEL_MOMENTUM))) + ca.mtimes(ca.DM(TORQUE_MAP), u)
    xdot = ca.vertcat(ca.mtimes(E, w), ca.mtimes(ca.DM(np.linalg.inv(INERTIA)), torque))
    terminal_cost = np.diag([W4] * 3 + [W5] * 3) if terminal else None
    return ControlAffineProblem(
        x, u, xdot,
        Q=np.diag([W1] * 3 + [W2] * 3), R=W3 * np.eye(3), terminal_cost=terminal_cost,
        T=T, dt=0.05, name="satellite",
    )
