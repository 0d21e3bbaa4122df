"""A study's CoNN before and after closed-loop refinement (``ot.refine_closed_loop``), on the study's test states.

The refinement runs from the initial states of the model's own training data (``--dataset``, e.g. the aggregated
data of the constrained-data CoNN), never from the test states; the closed loops of both models then run from the
report's test states in the study's harness (its QP for the model, its run length), and their gaps to the study's
expert and to the sampled-data limit are printed side by side, with the refinement's wall time.

    octoolbox reproduce vanderpol --out out/vanderpol
    python benchmarks/refine.py --out out/vanderpol --variant conn_con --dataset out/vanderpol/dataset_conn_con_aggregated.npz
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import octoolbox as ot
from octoolbox.study.evaluate import conn_run


def _closed_loops(problem, model, x0s, T: float | None, tol: float) -> tuple[np.ndarray, np.ndarray]:
    runs = [conn_run(problem, model, x0, T=T) for x0 in x0s]  # the study's closed loop of this model
    return np.array([r.cost for r in runs]), np.array([r.final_distance <= tol for r in runs])


@dataclass(frozen=True)
class StudyTests:
    """A study's test states of one report section, with the reference costs its models are measured against."""

    section: str
    x0s: np.ndarray
    J_expert: np.ndarray
    J_limit: np.ndarray
    T: float | None
    tol: float

    @staticmethod
    def arguments(parser, dataset_help: str) -> None:
        """The arguments every study benchmark takes: ``--out`` (the study's folder), ``--variant``, ``--dataset``."""
        parser.add_argument("--out", required=True, type=Path, help="the study's output folder (report.json, VARIANT.pt)")
        parser.add_argument("--variant", required=True, help="the variant's model name, e.g. conn_con or conn_sc")
        parser.add_argument("--dataset", required=True, type=Path, help=dataset_help)

    @classmethod
    def of(cls, parser, out: Path, variant: str, section: str | None = None, flag: str = "--section"):
        """(the study's model of ``variant``, its tests): ``section`` by default the bounded tests for a model of a
        bounded problem, else the interior ones; a report without the variant's rows is ``parser``'s error."""
        report = json.loads((out / "report.json").read_text())
        model = ot.CoNN.load(out / f"{variant}.pt")
        section = section or ("interior_constrained" if model.problem.is_bounded else "interior")
        if section not in report or variant not in report[section]:
            parser.error(f"{flag}: {section!r} of {out / 'report.json'} has no {variant!r} rows")
        tests = report[section]
        x0s, J_expert, J_limit = (np.array(tests[k], dtype=float) for k in ("x0", "J_expert", "J_limit"))
        sim_T = report["study"]["sim_T"]  # None: the problem's horizon
        return model, cls(section, x0s, J_expert, J_limit, None if sim_T is None else float(sim_T),
                          float(report["study"]["settle_tol"]))

    def print_table(self, problem, models: dict) -> None:
        """One row per ``label: model``: reach and gaps to the expert where the expert reached, gaps to the
        sampled-data limit where it was solved too."""
        rows = [_row(label, *_closed_loops(problem, m, self.x0s, self.T, self.tol), self.J_expert, self.J_limit)
                for label, m in models.items()]
        header = ["model", "reach", "median gap vs expert", "p95", "max", "max |gap|", "median vs limit",
                  "p95 vs limit"]
        widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
        for line in [header, *rows]:
            print(" | ".join(c.rjust(w) for c, w in zip(line, widths)))


def _row(label: str, J, reached, J_expert, J_limit) -> list[str]:
    """Reach and gaps where the expert reached the target (the report's J_expert is NaN elsewhere), as the study
    counts them; the gaps vs the limit where it was solved too."""
    where = np.isfinite(J_expert)
    gap = (J / J_expert - 1.0)[where]
    vs_limit = (J / J_limit - 1.0)[where & np.isfinite(J_limit)]

    def pct(values, reduce):
        return f"{100 * reduce(values):+.2f} %" if values.size else "-"

    p95 = lambda v: np.percentile(v, 95)  # noqa: E731
    return [label, f"{100 * reached[where].mean():.0f} %" if where.any() else "-", pct(gap, np.median), pct(gap, p95),
            pct(gap, np.max), pct(np.abs(gap), np.max), pct(vs_limit, np.median), pct(vs_limit, p95)]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    StudyTests.arguments(parser, "the data whose initial states the refinement uses")
    parser.add_argument("--section", default=None, help="report section of the test states (default: "
                        "interior_constrained for a model of a bounded problem, else interior)")
    parser.add_argument("--iterations", type=int, default=150)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--substeps", type=int, default=2)
    parser.add_argument("--save", type=Path, default=None, help="write the refined model here")
    args = parser.parse_args(argv)
    model, tests = StudyTests.of(parser, args.out, args.variant, args.section)
    problem, T = model.problem, tests.T
    data = ot.CostateDataset.load(args.dataset)
    start = time.perf_counter()
    refined = ot.refine_closed_loop(model, data.x[:, 0, :], problem, iterations=args.iterations, lr=args.lr, T=T,
                                    substeps=args.substeps)
    wall = time.perf_counter() - start
    if args.save:
        refined.save(args.save)
    info = refined.meta["refinement"]
    print(f"{problem.name}: {args.variant} before and after refine_closed_loop ({info['iterations']} Adam steps, lr "
          f"{args.lr:g}, {info['states']} training states ({info['states_left_out']} at the target left out), "
          f"T = {T:g} s, {args.substeps} RK4 substeps; {wall:.0f} s; objective mean J / J_0 = "
          f"{info['best_objective']:.4f}, the iterate after {info['best']} steps); {len(tests.x0s)} test states of "
          f"'{tests.section}'")
    tests.print_table(problem, {args.variant: model, f"{args.variant} refined": refined})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
