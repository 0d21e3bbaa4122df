"""The expert in the loop from every bound-active bounded test state of a study (the study runs it from the first
``expert_runs`` of each set only), against the CoNNs' closed loops of that study's report.

A study's bounded rows count the test states whose optimal input sits on a bound for at least ``active_time`` and
from which the bounded optimum reaches the target. This runs the expert (``fallback=False``, as in the study: the
continuous-time constrained law held over each sample) from all of them, in a pool of ``--workers`` processes, and
prints how many it brings to the target next to the CoNNs of ``--report``, the expert's failures with their reasons
and its median gap to J*.

    octoolbox reproduce cartpole --out out/cartpole
    python benchmarks/expert_active.py --report out/cartpole/report.json [--problem cartpole] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

import octoolbox as ot
from octoolbox.study import evaluate


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--report", required=True, help="report.json of `octoolbox reproduce NAME`")
    parser.add_argument("--problem", help="the study's problem (default: the report's)")
    parser.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    args = parser.parse_args(argv)
    with open(args.report) as f:
        report = json.load(f)
    name = args.problem or report["problem"]
    study = ot.load_study(name)
    problem = study.bounded_problem(ot.load_problem(name))
    section = report.get("interior_constrained")
    if not section or "reference_active_time" not in section:
        parser.error(f"--report: {args.report} has no bounded test section with active times; run a study with bounds")
    x0 = np.array(section["x0"], dtype=float)
    active = np.array(section["reference_active_time"], dtype=float)
    J_opt = np.array(section["J_optimum"], dtype=float) if "J_optimum" in section else None
    rows = np.flatnonzero(active >= study.active_time)
    if rows.size == 0:
        print(f"{name}: no bounded test state of {args.report} has a bound active for >= {study.active_time:g} s")
        return 0
    start = time.perf_counter()
    # the study's own expert task (octoolbox.study.evaluate): the same controller and failure handling as the report's
    with ProcessPoolExecutor(max(1, args.workers), initializer=evaluate._init_worker,
                             initargs=({True: problem}, study.sim_T)) as pool:
        runs = list(pool.map(evaluate._work, [(evaluate.EXPERT, list(x0[i]), True, False) for i in rows]))
    wall = time.perf_counter() - start
    tol = study.settle_tol
    reached = np.array([run.success and run.final_distance <= tol for run in runs])
    print(f"{name}: {len(rows)} bounded test states with a bound active for >= {study.active_time:g} s "
          f"(u in [{problem.u_min}, {problem.u_max}]), {wall:.0f} s on {args.workers} worker(s)")
    print(f"  expert in the loop: reached {reached.sum()} of {len(rows)} ({reached.mean():.0%})", end="")
    if J_opt is not None and reached.any():
        gaps = np.array([(run.cost - J_opt[i]) / J_opt[i] for i, run in zip(rows, runs)])
        print(f", median gap vs J* where it reached {np.median(gaps[reached]):+.2%}", end="")
    print()
    for variant, numbers in section.items():
        if isinstance(numbers, dict) and "final_distance" in numbers:
            hit = np.array(numbers["final_distance"], dtype=float)[rows] <= tol
            both = np.sum(~hit & ~reached)
            print(f"  {variant}: reached {hit.sum()} ({hit.mean():.0%}); where the expert reached "
                  f"{hit[reached].mean() if reached.any() else float('nan'):.0%}; where it did not "
                  f"{hit[~reached].mean() if (~reached).any() else float('nan'):.0%}; both failed {both}")
    for i, run in zip(rows, runs):
        if isinstance(run, evaluate.FailedRun):
            print(f"  expert failed from {np.round(x0[i], 3).tolist()}: {run.message[:160]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
