"""The solve_bvp callbacks of octoolbox.solvers.canonical on the plain CasADi call (``np.asarray(f(y))``, the
old path: ``ColumnFunction.enabled = False``) against octoolbox.solvers.fast_eval (the new one).

Per callback, attitude (12-dim canonical system) at m = 601 nodes on its own optimal trajectory, best
per-call time; then the expert controller's warm solve of attitude without and with the torque bounds
(solve_indirect from the state one ``dt`` along the last solution, seeded with that solution shifted by
``dt``, final smoothing only: what ExpertController does at every call after the first), best of
``--reps``. Each row checks that both paths give the same arrays, bit for bit.

    python benchmarks/callbacks.py [--reps 7]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import octoolbox as ot
from octoolbox.control.baselines import _shifted
from octoolbox.solvers.canonical import BoxQPSystem, canonical_system
from octoolbox.solvers.fast_eval import ColumnFunction
from octoolbox.solvers.indirect import EPS_SCHEDULE

X0 = {False: [0.1, 0.1, 0.1, 0.05, 0.0, 0.0], True: [0.3, -0.2, 0.25, 0.0, 0.0, 0.0]}


def best(fn, reps: int, calls: int = 1) -> tuple[float, object]:
    """Best seconds per call over ``reps`` loops of ``calls`` calls, and the last result."""
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        for _ in range(calls):
            out = fn()
        times.append((time.perf_counter() - start) / calls)
    return min(times), out


def old_and_new(fn, reps: int, calls: int = 1):
    """(old seconds, new seconds, same results) of ``fn`` on the plain call and on fast_eval."""
    ColumnFunction.enabled = False
    try:
        fn()  # warm-up, builds nothing on this path
        old, a = best(fn, reps, calls)
    finally:
        ColumnFunction.enabled = True
    fn()  # warm-up: builds the chunk maps
    new, b = best(fn, reps, calls)
    same = all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    return old, new, same


def row(label, m, old, new, same, unit=1e3):
    return [label, str(m), f"{old * unit:.2f}", f"{new * unit:.2f}", f"{old / new:.1f}x", "yes" if same else "NO"]


def callback_rows(reps: int) -> list:
    rows = []
    for constrained in (False, True):
        problem = ot.load_problem("attitude", constrained=constrained)
        sol = ot.solve_indirect(problem, X0[constrained])
        x, _, lam = sol(problem.t_grid)
        y = np.vstack([x.T, lam.T])
        m = y.shape[1]
        eps = EPS_SCHEDULE[-1] if constrained else None
        system = canonical_system(problem, eps)
        name = type(system).__name__ + (f" (eps = {eps:g})" if constrained else "")
        for callback in ("fun", "fun_jac"):
            f = getattr(system, callback)
            rows.append(row(f"{name}.{callback}", m, *old_and_new(lambda f=f: [f(0.0, y)], reps, 20)))
        if isinstance(system, BoxQPSystem):  # a fresh system: Newton from the smooth clip, no last input
            rows.append(row(f"{name}.u", m, *old_and_new(lambda: [BoxQPSystem(problem, eps).u(y)], reps, 5)))
        else:
            rows.append(row(f"{name}.u", m, *old_and_new(lambda: [system.u(y)], reps, 20)))
        rows.append(row(f"{name}.rate", m, *old_and_new(lambda: [system.rate(y)], reps, 20)))
    return rows


def warm_rows(reps: int) -> list:
    rows = []
    for constrained in (False, True):
        problem = ot.load_problem("attitude", constrained=constrained)
        sol = ot.solve_indirect(problem, X0[constrained])
        x1 = sol(np.array([problem.dt]))[0][0]
        guess = _shifted(sol, problem.dt)
        extra = {"eps_schedule": EPS_SCHEDULE[-1:]} if constrained else {}

        def warm():
            s = ot.solve_indirect(problem, x1, initial_guess=guess, continuation=False, direct_seed=False, **extra)
            assert s.success, s.message
            return [s.t, s.x, s.u, s.lam]

        nodes = warm()[0].size
        label = f"attitude warm solve, {'constrained' if constrained else 'unconstrained'}"
        rows.append(row(label, f"{nodes} (final)", *old_and_new(warm, reps)))
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=7, help="timed repetitions (best of), default 7")
    reps = parser.parse_args().reps
    header = ["what", "m", "old (ms)", "new (ms)", "speed-up", "identical"]
    rows = callback_rows(reps) + warm_rows(reps)
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    for r in [header, ["-" * w for w in widths], *rows]:
        print("| " + " | ".join(c.ljust(w) for c, w in zip(r, widths)) + " |")


if __name__ == "__main__":
    main()
