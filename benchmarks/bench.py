"""octoolbox benchmark suite: the CoNN controller against the alternatives, measured side by side.

Every comparison runs in this one process on this one machine and is reported as a ratio.
Sections (``--only NAME`` runs one):

* ``floor``        -- primitives that bound the other figures from below: an empty Python
  call, a CasADi ``Function.buffer()`` call, one NumPy array operation, BLAS throughput,
  OSQP's own solve time;
* ``latency``      -- controller step latency (p50, p99 over >= 10,000 steps after warm-up),
  split into network and QP (``CoNNController.last_timing``), for every QP backend, on
  paper_1d, cartpole (4 states) and attitude (6 states, 3 inputs, non-diagonal R);
* ``alternatives`` -- paper_1d, T = 10 s, dt = 0.05 s: the expert (indirect re-solve), the
  direct NMPC (IPOPT, built once, warm started), a naive published-style baseline (torch
  eager forward plus a QP set up anew every step) and the CoNN, with closed-loop costs;
* ``batch``        -- ``CoNNController.batch`` over 10^5 states (states/s);
* ``datagen``      -- BVP solves per second, analytic CasADi Jacobians vs finite
  differences, 1 vs 2 worker processes, a Dask LocalCluster run (bitwise the same data);
* ``scaling``      -- data generation vs number of states and state dimension, controller
  latency vs network size, training time vs dataset size;
* ``training``     -- training throughput (windows/s) and the wall time to the accuracy the
  CoNN issue requires on paper_1d;
* ``solvers``      -- constrained van der Pol (T = 30, |u| <= 1) from edge states of [-3, 3]^2
  against the lowest known value and main's solve_indirect (cost, solve time), the satellite
  with a terminal cost against published optima, the 7-state quaternion attitude problem.

Usage::

    python benchmarks/bench.py               # the full suite (about 10-15 minutes on 2 cores)
    python benchmarks/bench.py --quick       # a smoke run of every section (the test suite runs it)
    python benchmarks/bench.py --only latency
    python benchmarks/bench.py --write       # also write BENCHMARKS.md at the repository root

Trained models and datasets are cached under ``--cache`` (default ``out/bench``); delete it
to train from scratch (the ``training`` section always trains anew, it measures that).

Layout: one module per section (``floor.py`` ... ``solvers.py``, each with ``run(ctx)`` and,
where it has one, ``prose(ctx)`` for "where the time goes"), ``common.py`` (settings, the
Context with its dataset and model cache, timing helpers, the machine's description) and
``report.py`` (the targets table and BENCHMARKS.md). This file is the command.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from datetime import datetime, timezone
from pathlib import Path

if __package__ in (None, ""):  # run as a script (python benchmarks/bench.py): import the folder as a package
    sys.path.append(str(Path(__file__).resolve().parent.parent))

from benchmarks import alternatives, batch, datagen, floor, latency, scaling, solvers, training  # noqa: E402
from benchmarks.common import FULL, QUICK, REPO, Context, cpu_model, load_average, perf, versions  # noqa: E402
from benchmarks.report import targets_table, where_the_time_goes, write_markdown  # noqa: E402

RUNNERS = {"floor": floor, "latency": latency, "alternatives": alternatives, "batch": batch, "datagen": datagen,
           "scaling": scaling, "training": training, "solvers": solvers}  # name -> section module (run(ctx)), in order
SECTIONS = tuple(RUNNERS)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="smoke-test sizes: every section in seconds")
    parser.add_argument("--only", choices=SECTIONS, help="run one section")
    parser.add_argument("--write", action="store_true", help="write the report (BENCHMARKS.md at the repository root)")
    parser.add_argument("--output", default=str(REPO / "BENCHMARKS.md"), help="where --write writes (default: %(default)s)")
    parser.add_argument("--cache", default="out/bench", help="folder for cached datasets and models (default: %(default)s)")
    args = parser.parse_args(argv)
    settings = QUICK if args.quick else FULL
    ctx = Context(args, settings)
    started = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    load_start = load_average()
    print(f"octoolbox benchmarks{' (quick)' if args.quick else ''}: {cpu_model()}, {os.cpu_count()} cores, "
          f"load average {load_start}, {started}")
    print("versions: " + ", ".join(f"{k} {v}" for k, v in versions().items()))
    start = perf()
    logging.getLogger("distributed").setLevel(logging.ERROR)
    for name in ([args.only] if args.only else SECTIONS):
        ctx.log(f"section {name}")
        RUNNERS[name].run(ctx)
    wall = perf() - start
    print("\n" + targets_table(ctx).markdown())
    lines = where_the_time_goes(ctx)
    if lines:
        print("\n### where the time goes\n\n" + "\n".join(lines))
    load_end = load_average()
    print(f"\nwall {wall / 60:.1f} min; load average at the end {load_end}")
    if args.write:
        write_markdown(ctx, Path(args.output), started, load_start, load_end, wall)
        print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
