"""Sampled constrained data of the van der Pol study's training states, from the default guess and seeded from the
continuous constrained data of a study run (generate_dataset(..., guesses=...)): wall time and IPOPT iterations.

    octoolbox reproduce vanderpol --out out/vdp
    python benchmarks/seeded_data.py out/vdp
"""
import sys
import time

import octoolbox as ot
from octoolbox.library import load_study


def main(out: str) -> None:
    study = load_study("vanderpol")
    problem = study.bounded_problem(ot.load_problem("vanderpol"))
    x0s = study.training.states()
    continuous = ot.CostateDataset.load(f"{out}/dataset_constrained.npz", problem=problem)
    for label, guesses in (("default guess", None), ("seeded", continuous)):
        t0 = time.perf_counter()
        d = ot.generate_dataset(problem, x0s, constrained=True, sampled=True, guesses=guesses, workers=2,
                                progress=False)
        first = d.metadata["generation"]["first_pass_wall_time"]
        print(f"{label}: {len(d)} solved, {len(d.failures)} failed, {time.perf_counter() - t0:.1f} s wall, "
              f"mean IPOPT iterations {d.iterations.mean():.1f}, first pass {first:.1f} s", flush=True)


if __name__ == "__main__":
    main(sys.argv[1])
