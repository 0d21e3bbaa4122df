"""The expert in the loop's warm start: the last solution shifted with its mesh (ExpertController's,
``WARM_MESH_FACTOR = 3``) against the same solution resampled onto the ``dt`` grid whenever solve_bvp refined it
(``WARM_MESH_FACTOR = 1``: the earlier warm start).

Closed loops of the expert (``fallback=False``) on a study's problem (default van der Pol), with its study's
bounds and without, from the first ``--states`` of its study's test states, over the study's closed-loop time:
wall seconds per run, mean solve_bvp iterations per sample, and the cost of both runs (they must agree to the
solver's tolerance).

    python benchmarks/expert_warm.py [--problem vanderpol] [--states 4]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import octoolbox as ot
import octoolbox.control.baselines as baselines


def run(problem, x0, T: float, factor: int):
    baselines.WARM_MESH_FACTOR = factor
    expert = ot.ExpertController(problem, fallback=False)
    start = time.perf_counter()
    loop = ot.simulate(problem, expert, x0, T=T)
    return time.perf_counter() - start, loop.cost, float(np.mean([h["niter"] for h in expert.history]))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problem", default="vanderpol", help="a problem with a study (default vanderpol)")
    parser.add_argument("--states", type=int, default=4, help="test states per problem (default 4)")
    args = parser.parse_args()
    count, name = args.states, args.problem
    study, problem = ot.load_study(name), ot.load_problem(name)
    T = float(study.sim_T) if study.sim_T is not None else problem.T
    states = study.tests.states(study.training, study.training.states())[:count]
    default = baselines.WARM_MESH_FACTOR
    header = ["problem", "x0", "dt grid [s]", "iterations", "shifted mesh [s]", "iterations", "speed-up",
              "cost difference"]
    rows = []
    try:
        problems = ([(f"{name}, bounded", study.bounded_problem(problem))] if study.has_bounds else []) + [(name, problem)]
        for label, target in problems:
            for x0 in states:
                old, new = run(target, x0, T, 1), run(target, x0, T, default)
                rows.append([label, np.array2string(np.asarray(x0), precision=2), f"{old[0]:.2f}", f"{old[2]:.1f}",
                             f"{new[0]:.2f}", f"{new[2]:.1f}", f"{old[0] / new[0]:.2f}x",
                             f"{abs(new[1] - old[1]) / old[1]:.1e}"])
    finally:
        baselines.WARM_MESH_FACTOR = default
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    for r in [header, ["-" * w for w in widths], *rows]:
        print("| " + " | ".join(c.ljust(w) for c, w in zip(r, widths)) + " |")


if __name__ == "__main__":
    main()
