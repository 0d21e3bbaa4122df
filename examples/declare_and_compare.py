"""How do I declare my own problem and check the indirect solution against the direct one?

A damped pendulum with a torque, swung up from 60 degrees to hanging still: the dynamics are
written with CasADi symbols, octoolbox splits them into f(x) + g(x) u, derives the Pontryagin
conditions, and solves the problem twice, as a boundary value problem (solve_bvp) and by
trapezoidal collocation (IPOPT). The two costs agree to the direct grid's O(dt^2) error.

Run: python examples/declare_and_compare.py [OUT_FOLDER]   (writes compare.png there)
"""

import sys
from pathlib import Path

import casadi as ca
import numpy as np

import octoolbox as ot

out = Path(sys.argv[1] if len(sys.argv) > 1 else "out/examples")
out.mkdir(parents=True, exist_ok=True)

# 1. Declare: states (angle, rate), one torque, quadratic cost about the target (0, 0).
x = ca.SX.sym("x", 2)
torque = ca.SX.sym("torque")
xdot = ca.vertcat(x[1], -9.81 * ca.sin(x[0]) - 0.5 * x[1] + 2.0 * torque)
pendulum = ot.ControlAffineProblem(x, torque, xdot, Q=np.diag([10.0, 1.0]), R=1.0, T=8.0, dt=0.05, name="pendulum")

# 2. Derived for you: the Hamiltonian's pieces and the optimal law u*(x, lam) as CasADi Functions.
print(pendulum)
print("u*(x, lam) at x = (1, 0), lam = (0, 1):", float(pendulum.pmp.u_unconstrained([1.0, 0.0], [0.0, 1.0])))

# 3. Solve both ways from 60 degrees and compare (prints a table, writes the overlay figure).
x0 = [np.pi / 3, 0.0]
cmp = ot.compare(pendulum, x0, N=640, figure=str(out / "compare.png"))
assert cmp.indirect.success and cmp.direct.success

# 4. The direct cost converges to the indirect one at second order: halving the grid step
#    quarters the difference.
coarse = ot.solve_direct(pendulum, x0, 320)
ratio = (coarse.cost - cmp.indirect.cost) / (cmp.direct.cost - cmp.indirect.cost)
print(f"indirect J = {cmp.indirect.cost:.6f}; direct J = {coarse.cost:.6f} (N = 320), {cmp.direct.cost:.6f} (N = 640); "
      f"error ratio {ratio:.2f} (second order: 4); figure: {out / 'compare.png'}")
assert abs(cmp.cost_rel_diff) < 1e-3 and 3.5 < ratio < 4.5
