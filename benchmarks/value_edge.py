"""The bounded optimum along a segment of states next to a CoNN of constrained data: where the co-state is steep.

For ``--points`` states evenly spaced from ``--start`` to ``--end`` it prints the bounded problem's optimal cost J*,
first input u* and co-state lam* (``solve_direct``, the study's bounds; a failed solve is printed as failed) and the
model's ``lam0`` with the input its box QP gives. Near the edge of the set from which the bounds still bring the
state straight to the target, J* jumps and lam* spikes; a smooth network blurs that edge, and the input it gives
on either side of it shows which way its closed loop errs.

    octoolbox reproduce vanderpol --out out/vanderpol
    python benchmarks/value_edge.py --model out/vanderpol/conn_con.pt --start=-0.8,0.1 --end=-0.8,0.45 [--points 15]
"""

from __future__ import annotations

import argparse

import numpy as np

import octoolbox as ot
from octoolbox.exceptions import SolverError
from octoolbox.study.evaluate import conn_controller


def _fmt(v) -> str:
    return "[" + ", ".join(f"{e:.3f}" for e in np.atleast_1d(v)) + "]"


def _state(text: str, nx: int, name: str, parser) -> np.ndarray:
    try:
        x = np.array([float(v) for v in text.split(",")])
    except ValueError:
        parser.error(f"{name}: expected {nx} comma-separated numbers, got {text!r}")
    if x.shape != (nx,):
        parser.error(f"{name}: expected {nx} comma-separated numbers (the problem's states), got {x.size}")
    return x


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="a CoNN of constrained data (conn_con.pt of a study)")
    parser.add_argument("--start", required=True, help="first state, comma-separated (use --start=-0.8,0.1)")
    parser.add_argument("--end", required=True, help="last state, comma-separated")
    parser.add_argument("--points", type=int, default=15, help="states on the segment (default 15)")
    args = parser.parse_args(argv)
    model = ot.CoNN.load(args.model)
    problem = model.problem
    if problem is None or not problem.is_bounded:
        parser.error(f"--model: {args.model} records no bounded problem; give a model trained on constrained data")
    if args.points < 2:
        parser.error(f"--points: expected at least 2, got {args.points}")
    start, end = (_state(t, problem.nx, n, parser) for t, n in ((args.start, "--start"), (args.end, "--end")))
    controller = conn_controller(problem, model)  # the study's QP for this model and problem
    print(f"{problem.name}, bounds [{', '.join(map(str, problem.u_min))}] .. [{', '.join(map(str, problem.u_max))}], "
          f"model {args.model}")
    print(f"{'x':>24s} {'J*':>10s} {'u*':>16s} {'lam*':>26s} {'lam0 (model)':>26s} {'u (model)':>16s}")
    for s in np.linspace(0.0, 1.0, args.points):
        x = start + s * (end - start)
        lam_hat = model.lam0(x)
        u_hat = controller(x)
        try:
            sol = ot.solve_direct(problem, x, raise_on_failure=True)
            row = f"{sol.cost:10.4f} {_fmt(sol.u[0]):>16s} {_fmt(sol.lam[0]):>26s}"
        except SolverError as exc:
            row = f"{'failed: ' + str(exc).splitlines()[0][:50]:>54s}"
        print(f"{_fmt(x):>24s} {row} {_fmt(lam_hat):>26s} {_fmt(u_hat):>16s}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
