"""A study's CoNN before and after one more data-aggregation round from its closed loops' departures.

The round (:func:`octoolbox.study.aggregate.departure_states`, with the ``--ratio`` and ``--deviation`` given) runs
the model's closed loops from the initial states of its own training data (``--dataset``, e.g. the study's
aggregated data), never from the test states; it solves the states around where the loops that cost more than
``ratio`` times their optimum leave it, as the training data were made, and trains the model's settings again on
the union. Both models then run from the report's test states in the study's harness, and their gaps to the
study's expert and to the sampled-data limit are printed side by side with the round's wall times.

    octoolbox reproduce vanderpol --out out/vanderpol
    python -m benchmarks.departures --out out/vanderpol --variant conn_sc --dataset out/vanderpol/dataset_conn_sc_aggregated.npz --ratio 1.01 --deviation 0.05
"""

from __future__ import annotations

import argparse
import time

import octoolbox as ot
from octoolbox.study.aggregate import departure_states

from .refine import StudyTests
from .retrain import retrain


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    StudyTests.arguments(parser, "the model's training data")
    parser.add_argument("--count", type=int, default=400, help="departure states to solve (default 400)")
    parser.add_argument("--ratio", type=float, default=1.1, help="loops costing more than ratio x the optimum count")
    parser.add_argument("--deviation", type=float, default=0.2, help="distance that marks a departure")
    parser.add_argument("--workers", type=int, default=None)
    args = parser.parse_args(argv)
    model, tests = StudyTests.of(parser, args.out, args.variant, flag="--variant")
    problem, T = model.problem, tests.T
    data = ot.CostateDataset.load(args.dataset, problem=problem)
    t0 = time.perf_counter()
    states = departure_states(problem, model, data, count=args.count, T=T, ratio=args.ratio, deviation=args.deviation)
    t_draw = time.perf_counter() - t0
    t0 = time.perf_counter()
    extra = ot.generate_dataset(problem, states, workers=args.workers, progress=False, constrained=data.constrained,
                                sampled=data.sampled)
    t_solve = time.perf_counter() - t0
    t0 = time.perf_counter()
    again = retrain(model, data.merge(extra), problem)
    t_train = time.perf_counter() - t0
    print(f"{problem.name}: {args.variant} and one more round of {len(states)} departure states (ratio {args.ratio:g}, "
          f"deviation {args.deviation:g}, from its {len(data)} training states' closed loops: {t_draw:.0f} s; "
          f"{len(extra)} solved, {len(extra.failures)} failed: {t_solve:.0f} s; trained again: {t_train:.0f} s); "
          f"{len(tests.x0s)} test states of '{tests.section}'")
    tests.print_table(problem, {args.variant: model, f"{args.variant} + departures": again})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
