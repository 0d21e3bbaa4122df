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

``make_study()`` declares the CoNN pipeline on it (``octoolbox reproduce attitude``).
"""

import casadi as ca
import numpy as np

from octoolbox import ControlAffineProblem, Network, Study, Target, TestStates, TrainingStates, Variant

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


#: Half-widths of the study box: MRP entries up to tan(15 deg) (every rotation up to 60 deg about
#: any axis has |sigma| = tan(angle / 4) <= tan(15 deg) = 0.268) and body rates up to 0.1 rad/s.
SIGMA_MAX, RATE_MAX = 0.27, 0.1


def make_study() -> Study:
    """The CoNN pipeline on attitude regulation (``octoolbox reproduce attitude``).

    Box: the MRP cube |sigma_i| <= 0.27 (it holds every rotation of up to 60 deg about any axis;
    its corners reach 99 deg) and rates |omega_i| <= 0.1 rad/s. Training: 2048 scrambled Sobol
    states in the box plus 256 in its middle half, on the unconstrained problem (the paper's
    data) and on the bounded one (|tau_i| <= 0.5 N m, non-diagonal R: the box QP, constrained
    data). The horizon T = 30 s gives 601 points per trajectory, so 30 epochs make as many
    optimiser steps as van der Pol's 200. Two networks: the paper's (unconstrained data, the box
    QP bounds the input) and one of constrained data, both without the continuity loss (a
    non-diagonal R's box-QP law has no explicit canonical ODE for it; on the unconstrained data
    it would multiply the training time on these 1.4 million windows). Tests: 200 random states in the box, 100 in the box
    scaled by 1.25, the first 50 also on the bounded problem. The expert in the loop re-solves
    the TPBVP 600 times per run (about 26 s unbounded, a minute bounded), so it runs from the
    first 10 states of each set; every test state is measured against the optimal open-loop
    value J*(x0) too (the slow attitude modes make the zero-order hold's loss small here).
    """
    low = (-SIGMA_MAX,) * 3 + (-RATE_MAX,) * 3
    high = (SIGMA_MAX,) * 3 + (RATE_MAX,) * 3
    return Study(
        training=TrainingStates(low=low, high=high, sobol=2048, seed=6,
                                refine=TrainingStates(low=tuple(0.5 * v for v in low), high=tuple(0.5 * v for v in high),
                                                      sobol=256, seed=7)),
        network=Network(hidden=(64, 64), horizon=11, epochs=30, variants=(
            Variant("conn", continuity_weight=0.0, label="CoNN (paper)"),
            Variant("conn_con", continuity_weight=0.0, label="CoNN (constrained data)", constrained=True))),
        tests=TestStates(count=200, seed=9),
        wide=TestStates(count=100, seed=10, scale=1.25),
        expert_runs=10,
        u_min=-TORQUE_MAX, u_max=TORQUE_MAX,
        bounded_tests=50,
        settle_tol=1e-2,
        targets=(
            Target("interior.reached_fraction >= 0.98", "{variant}: fraction reaching |x(T)| <= {settle_tol:g}, {n} test states"),
            Target("interior.median_gap <= 0.01", "{variant}: median gap vs the expert in the loop, test states"),
            Target("interior.p95_gap <= 0.05", "{variant}: 95th percentile gap vs the expert, test states"),
            Target("interior.median_gap_vs_optimum <= 0.01", "{variant}: median gap vs J*, all {n} test states"),
            Target("interior.p95_gap_vs_optimum <= 0.05", "{variant}: 95th percentile gap vs J*, all {n} test states"),
            Target("wide.reached_fraction >= 0.90", "{variant}: fraction reaching, box scaled by 1.25"),
            Target("wide.median_gap_vs_optimum reported", "{variant}: median gap vs J*, box scaled by 1.25"),
            Target("interior_constrained.bounds_held_all == True", "{variant}: bounded, bounds held at every step"),
            Target("interior_constrained.reached_fraction reported", "{variant}: bounded, fraction reaching"),
            Target("interior_constrained.median_gap_vs_optimum reported", "{variant}: bounded, median gap vs J*"),
            Target("interior_constrained.median_gap_active reported",
                   "{variant}: bounded, median gap vs J* where a torque is at 0.5 for >= 0.2 s ({n_active} states)"),
        ),
    )
