"""The expert in the loop's warm start: the last solution shifted with its mesh (ExpertController's,
``WARM_MESH_FACTOR = 3``) against the same solution resampled onto the ``dt`` grid whenever solve_bvp refined it
(``WARM_MESH_FACTOR = 1``: the earlier warm start).

Closed loops of the expert (``fallback=False``) on van der Pol, unbounded and with its study's bound
abs(u) <= 1, from the first ``--states`` of its study's test states, over the study's 15 s: wall seconds per
run, mean solve_bvp iterations per sample, and the cost of both runs (they must agree to the solver's tolerance).

    python benchmarks/expert_warm.py [--states 4]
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
    parser.add_argument("--states", type=int, default=4, help="test states per problem (default 4)")
    count = parser.parse_args().states
    study, problem = ot.load_study("vanderpol"), ot.load_problem("vanderpol")
    states = study.tests.states(study.training, study.training.states())[:count]
    default = baselines.WARM_MESH_FACTOR
    header = ["problem", "x0", "dt grid [s]", "iterations", "shifted mesh [s]", "iterations", "speed-up",
              "cost difference"]
    rows = []
    try:
        for label, target in (("van der Pol, abs(u) <= 1", study.bounded_problem(problem)), ("van der Pol", problem)):
            for x0 in states:
                old, new = run(target, x0, study.sim_T, 1), run(target, x0, study.sim_T, default)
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
