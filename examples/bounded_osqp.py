"""How do I deploy a CoNN with input bounds and a non-diagonal R, and know the bounds hold?

With a non-diagonal R the per-input clip of the unconstrained optimum is not the argmin of the
Hamiltonian over the box, so octoolbox refuses qp="clip" and solves the box QP
min 1/2 u'R u + q(x, lam_hat)'u, u_min <= u <= u_max, with OSQP (set up once, warm started).
Here: two coupled actuators on a pendulum, |u_i| <= 1.5; every applied input is checked
against the bounds and against the exact box-QP solution.

Run: python examples/bounded_osqp.py [OUT_FOLDER]   (writes bounded_inputs.png)
"""

import sys
from pathlib import Path

import casadi as ca
import numpy as np

import octoolbox as ot
from octoolbox.control import active_set_box_qp

out = Path(sys.argv[1] if len(sys.argv) > 1 else "out/examples")
out.mkdir(parents=True, exist_ok=True)

x = ca.SX.sym("x", 2)
u = ca.SX.sym("u", 2)
xdot = ca.vertcat(x[1] + 0.3 * u[1], -9.81 * ca.sin(x[0]) - 0.5 * x[1] + 2.0 * u[0] + u[1])
R = np.array([[1.0, 0.6], [0.6, 2.0]])  # coupled actuator costs
problem = ot.ControlAffineProblem(x, u, xdot, Q=np.diag([10.0, 1.0]), R=R, T=8.0, dt=0.05, name="pendulum_2u")
bounded = problem.replace(u_min=[-1.5, -1.5], u_max=[1.5, 1.5])

data = ot.generate_dataset(problem, ot.box_grid([-1.0, -2.0], [1.0, 2.0], 7), progress=False)
conn = ot.train_conn(data, horizon=11, hidden=(32, 32), epochs=40, progress=False)

try:
    ot.CoNNController(conn, bounded, qp="clip")
except ot.UnsupportedProblemError as exc:
    print("clip refused:", str(exc).split(";")[0])
controller = ot.CoNNController(conn, bounded, qp="osqp")
run = ot.simulate(bounded, controller, [1.0, 1.5])

# Check every step: inside the box, and equal to the exact box-QP solution for that state.
worst = 0.0
for xk, uk in zip(run.x[:-1], run.u):
    q = np.asarray(bounded.pmp.qp_q(xk, conn.lam0(xk)), dtype=float).ravel()
    exact = active_set_box_qp(bounded.R, q, bounded.u_min, bounded.u_max)
    worst = max(worst, float(np.abs(uk - exact).max()))
active = np.mean(np.any(np.abs(run.u) >= 1.5 - 1e-9, axis=1))
print(f"bounds held at every one of {len(run.u)} steps: {run.bounds_held}; a bound active in {100 * active:.0f} % of them; "
      f"max |u_OSQP - u_exact| = {worst:.1e}; |x(T)| = {run.final_distance:.1e}")
fig = run.plot(label="CoNN + OSQP")
for ax in fig.axes[1:2]:
    ax.axhline(1.5, color="k", linewidth=0.8)
    ax.axhline(-1.5, color="k", linewidth=0.8)
fig.savefig(out / "bounded_inputs.png", dpi=100)
assert run.bounds_held and worst < 1e-6 and active > 0
