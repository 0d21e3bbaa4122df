"""Rigid-body attitude regulation with three torques and a non-diagonal input weight.

State (sigma, omega): modified Rodrigues parameters sigma (3) and body rates omega (3);
input: body torques tau (3). Kinematics and dynamics (H. Schaub and J. L. Junkins,
"Analytical Mechanics of Space Systems", 4th ed., eqs. 3.163 and 4.33):

    sigma' = 1/4 [(1 - sigma'sigma) I + 2 [sigma x] + 2 sigma sigma'] omega,
    J omega' = -omega x (J omega) + tau,

with the principal inertia J = diag(10, 15, 20) kg m^2 of a small satellite. The weight
R couples the torques (a reaction-wheel cluster whose wheels share power: off-diagonals
0.4 and 0.3), so per-input clipping of u* is *not* the argmin of H under the bounds
|tau_i| <= 0.5 N m. Q = diag(100, 100, 100, 50, 50, 50) weights attitude and rates, scaled
to the inertia. The MRP set is singular only at 360 deg; the target (0, 0) is the identity.
"""

import casadi as ca
import numpy as np

from octoolbox import ControlAffineProblem

INERTIA = np.diag([10.0, 15.0, 20.0])
R = np.array([[1.0, 0.4, 0.0], [0.4, 1.0, 0.3], [0.0, 0.3, 1.0]])
TORQUE_MAX = 0.5


def _cross(v):
    return ca.vertcat(
        ca.horzcat(0, -v[2], v[1]),
        ca.horzcat(v[2], 0, -v[0]),
        ca.horzcat(-v[1], v[0], 0),
    )


def make_problem(constrained: bool = False, T: float = 30.0) -> ControlAffineProblem:
    """Attitude regulation; ``constrained=True`` adds |tau_i| <= 0.5 N m. T = 30 s by default
    (the slowest closed-loop mode of this tuning decays like exp(-0.3 t))."""
    x = ca.SX.sym("x", 6)
    tau = ca.SX.sym("tau", 3)
    sigma, omega = x[:3], x[3:]
    J = ca.DM(INERTIA)
    kin = 0.25 * ((1 - ca.dot(sigma, sigma)) * ca.SX.eye(3) + 2 * _cross(sigma) + 2 * ca.mtimes(sigma, sigma.T))
    sigma_dot = ca.mtimes(kin, omega)
    omega_dot = ca.mtimes(ca.DM(np.linalg.inv(INERTIA)), -ca.cross(omega, ca.mtimes(J, omega)) + tau)
    bound = TORQUE_MAX if constrained else None
    return ControlAffineProblem(
        x, tau, ca.vertcat(sigma_dot, omega_dot),
        Q=np.diag([100.0, 100.0, 100.0, 50.0, 50.0, 50.0]), R=R,
        u_min=None if bound is None else -bound, u_max=bound,
        T=T, dt=0.05, name="attitude",
    )
