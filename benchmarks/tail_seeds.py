"""Tail seeds for data aggregation: ``generate_dataset(..., seeds=)`` against a plain solve, on a study's departures.

The states are those a data-aggregation round of departures would label: where the closed loops of a study's
trained CoNN (``--variant``) that cost more than 1.1 times their optimum leave their optimal trajectories
(``departure_states``, from the variant's training data, ``--dataset``). They are solved twice, the same
settings as the study: plainly (``solve_indirect``'s start strategy, then the second pass: the neighbour check and
the rescue from solved neighbours) and with the training data as tail seeds (in the second pass, each failed state
first from the tail of the stored trajectory point nearest to it, and each solved one where that tail predicts a
lower value). Printed: states solved, wall time of each pass, rescued and lowered states (by a tail), and how the
costs of the states both solve compare.

    octoolbox reproduce cartpole --out out/cartpole
    python benchmarks/tail_seeds.py --out out/cartpole --variant conn_con --dataset out/cartpole/dataset_conn_con_aggregated.npz
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import octoolbox as ot
from octoolbox.study.aggregate import departure_states


def _row(label: str, data, wall: float, n: int) -> list[str]:
    g = data.metadata["generation"]
    return [label, f"{len(data)} / {n}", f"{wall:.0f} s", f"{g['first_pass_wall_time']:.0f} s",
            f"{g['second_pass_wall_time']:.0f} s", str(g["rescued"]), str(g.get("tail_rescued", "-")),
            str(g["reseeded_lower"]), str(g.get("tail_lowered", "-"))]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, type=Path, help="the study's output folder (VARIANT.pt)")
    parser.add_argument("--variant", required=True, help="a variant with constrained or sampled data, e.g. conn_con")
    parser.add_argument("--dataset", required=True, type=Path, help="the variant's training data (the seeds)")
    parser.add_argument("--count", type=int, default=100, help="departure states to solve (default 100)")
    parser.add_argument("--workers", type=int, default=None)
    args = parser.parse_args(argv)
    model = ot.CoNN.load(args.out / f"{args.variant}.pt")
    problem = model.problem
    data = ot.CostateDataset.load(args.dataset, problem=problem)
    t0 = time.perf_counter()
    states = departure_states(problem, model, data, count=args.count)
    print(f"{len(states)} departure states of {args.variant}'s closed loops from its {len(data)} training states "
          f"({time.perf_counter() - t0:.0f} s)")
    kinds = {"constrained": data.constrained, "sampled": data.sampled}
    results = {}
    rows = [["", "solved", "wall", "first pass", "second pass", "rescued", "of these by a tail", "lowered",
             "of these by a tail"]]
    for label, seeds in (("plain", None), ("tail seeds", data)):
        t0 = time.perf_counter()
        results[label] = ot.generate_dataset(problem, states, workers=args.workers, progress=False, seeds=seeds, **kinds)
        rows.append(_row(label, results[label], time.perf_counter() - t0, len(states)))
    widths = [max(len(r[j]) for r in rows) for j in range(len(rows[0]))]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)))
    plain, seeded = (dict(zip(results[k].index, results[k].cost)) for k in ("plain", "tail seeds"))
    both = sorted(set(plain) & set(seeded))
    ratio = np.array([seeded[i] / plain[i] - 1.0 for i in both])
    print(f"solved by both: {len(both)}; by the tail seeds only: {len(set(seeded) - set(plain))}; "
          f"by the plain solve only: {len(set(plain) - set(seeded))}")
    if both:
        print(f"cost with tail seeds / plain - 1 where both solved: median {np.median(ratio):+.1e}, "
              f"min {ratio.min():+.1e}, max {ratio.max():+.1e}; lower by > 1e-6: {int(np.sum(ratio < -1e-6))}, "
              f"higher by > 1e-6: {int(np.sum(ratio > 1e-6))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
