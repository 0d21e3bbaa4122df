"""Rigid-body attitude in unit quaternions: 7 states, one of them redundant.

State (q0, q1, q2, q3, w1, w2, w3): the attitude quaternion q (scalar part q0 first) and the
body rates w; input: body torques u (3). The kinematics and dynamics as usually published
(e.g. J. R. Wertz, "Spacecraft Attitude Determination and Control", 1978, eq. 17-3; Schaub
and Junkins, "Analytical Mechanics of Space Systems", eq. 3.111 and 4.33):

    q' = 1/2 Omega(w) q,   J w' = -w x (J w) + u,

with J = diag(10, 15, 20) kg m^2 (the ``attitude`` problem's satellite), the target the
identity q = (1, 0, 0, 0), w = 0, Q = diag(0, 100, 100, 100, 50, 50, 50) and R = I.

The scalar part q0 is fixed by the unit norm (q0 = sqrt(1 - |q_v|^2) near the identity): its
linearisation at the target is q0' = 0, an uncontrollable, marginal mode. Pinning it at T
makes the end conditions rank-deficient (the solvers refuse that at once and say which state
to free); ``make_problem()`` therefore pins only q_v and w, and leaves q0 free at T
(``fixed_final``), which the unit norm makes harmless. ``make_problem(pin_all=True)`` is the
model as a first attempt would declare it.
"""

import casadi as ca
import numpy as np

from octoolbox import ControlAffineProblem

INERTIA = np.diag([10.0, 15.0, 20.0])


def make_problem(pin_all: bool = False, T: float = 30.0) -> ControlAffineProblem:
    """The quaternion model; ``pin_all=True`` pins all 7 states at T (refused by the solvers)."""
    x = ca.SX.sym("x", 7)
    u = ca.SX.sym("u", 3)
    q, w = x[:4], x[4:]
    omega = ca.vertcat(
        ca.horzcat(0, -w[0], -w[1], -w[2]),
        ca.horzcat(w[0], 0, w[2], -w[1]),
        ca.horzcat(w[1], -w[2], 0, w[0]),
        ca.horzcat(w[2], w[1], -w[0], 0),
    )
    J = ca.DM(INERTIA)
    w_dot = ca.mtimes(ca.DM(np.linalg.inv(INERTIA)), -ca.cross(w, ca.mtimes(J, w)) + u)
    xdot = ca.vertcat(0.5 * ca.mtimes(omega, q), w_dot)
    fixed = None if pin_all else [False] + [True] * 6
    return ControlAffineProblem(
        x, u, xdot,
        Q=np.diag([0.0, 100.0, 100.0, 100.0, 50.0, 50.0, 50.0]), R=np.eye(3),
        x_target=[1.0, 0, 0, 0, 0, 0, 0], fixed_final=fixed, T=T, dt=0.05, name="quaternion_attitude",
    )


def rotation_state(axis, angle: float, rates=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The state of a rotation by ``angle`` (rad) about ``axis`` with body rates ``rates``."""
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis, rates])
