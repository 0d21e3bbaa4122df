"""The sampled-data CoNN of issue 11 on paper_1d: closed-loop gaps to the sampled-data limit.

    python -m benchmarks.sampled [--workers 2] [--no-expert-interior]

Closed loops with zero-order hold (``octoolbox.simulate``, the problem's dt = 0.05 s, 10 RK4
substeps), gap = (J - J_limit) / J_limit with J_limit from ``sampled_data_optimum`` from the
same x0 over the same T. Controllers: the expert in the loop (``ExpertController``), the
continuous CoNN (the study's paper variant: its training box, network and epochs), the
sampled CoNN (the same settings on ``generate_dataset(..., sampled=True)`` data, with the
study's ``extrapolation="hold"`` and with ``"network"``), and for |u| <= 20.1 the sampled CoNN
of constrained sampled data. Also: the step time (p50 over every closed-loop step, the same
run) of the sampled controller vs the continuous one, and the data-generation wall times.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import octoolbox as ot

TARGETS = {"x0=-5": 0.005, "x0=-10": 0.05, "interior median": 0.001, "interior max": 0.005, "bounded x0=-4": 0.0005}


def _gap(problem, controller, x0, limits):
    run = ot.simulate(problem, controller, x0)
    key = (problem.fingerprint, tuple(np.ravel(x0)))
    if key not in limits:
        limits[key] = ot.sampled_data_optimum(problem, x0).cost
    gap = (run.cost - limits[key]) / limits[key] if run.success else float("nan")
    return gap, run.controller_time[np.isfinite(run.controller_time)]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2, help="data-generation processes")
    parser.add_argument("--no-expert-interior", action="store_true", help="skip the expert on the 20 interior states")
    args = parser.parse_args(argv)

    study = ot.load_study("paper_1d")
    problem = ot.load_problem("paper_1d")
    bounded = problem.replace(u_min=study.u_min, u_max=study.u_max)
    x0s = study.training.states()
    interior = study.tests.states(study.training, x0s)
    net = {"hidden": tuple(study.network.hidden), "horizon": study.network.horizon, "epochs": study.network.epochs,
           "progress": False}

    gen = {}
    def timed(name, *a, **k):
        start = time.perf_counter()
        data = ot.generate_dataset(*a, workers=args.workers, progress=False, **k)
        gen[name] = (time.perf_counter() - start, len(data), len(data.failures))
        return data

    continuous = timed("continuous", problem, x0s)
    sampled = timed("sampled", problem, x0s, sampled=True)
    sampled_c = timed("sampled, constrained", bounded, x0s, sampled=True, constrained=True)

    models = {
        "continuous CoNN": ot.train_conn(continuous, **net),
        "sampled CoNN (hold)": ot.train_conn(sampled, **net),
        "sampled CoNN (network)": ot.train_conn(sampled, extrapolation="network", **net),
    }
    constrained_model = ot.train_conn(sampled_c, **net)

    limits: dict = {}
    rows, times = {}, {}
    controllers = {name: ot.CoNNController(m, problem, qp="clip") for name, m in models.items()}
    expert = ot.ExpertController(problem)
    for name, ctrl in [("expert", expert), *controllers.items()]:
        row = {}
        for label, x0 in (("x0=-5", [-5.0]), ("x0=-10", [-10.0])):
            row[label], t = _gap(problem, ctrl, x0, limits)
            times.setdefault(name, []).append(t)
        if name == "expert" and args.no_expert_interior:
            row["interior median"] = row["interior max"] = float("nan")
        else:
            gaps = []
            for x0 in interior:
                g, t = _gap(problem, ctrl, x0, limits)
                gaps.append(g)
                times.setdefault(name, []).append(t)
            row["interior median"], row["interior max"] = float(np.median(gaps)), float(np.max(gaps))
        rows[name] = row
    bounded_ctrls = {
        "expert": ot.ExpertController(bounded),
        "continuous CoNN": ot.CoNNController(models["continuous CoNN"], bounded, qp="clip"),
        "sampled CoNN (hold)": ot.CoNNController(models["sampled CoNN (hold)"], bounded, qp="clip"),
        "sampled CoNN (network)": ot.CoNNController(models["sampled CoNN (network)"], bounded, qp="clip"),
        "sampled CoNN, constrained data": ot.CoNNController(constrained_model, bounded, qp="clip"),
    }
    for name, ctrl in bounded_ctrls.items():
        rows.setdefault(name, {})["bounded x0=-4"], _ = _gap(bounded, ctrl, [-4.0], limits)

    cols = list(TARGETS)
    print("paper_1d, ZOH dt = 0.05 s, gap = (J - J_limit) / J_limit vs sampled_data_optimum (same x0, same T)")
    print(f"{'controller':32s}" + "".join(f"{c:>17s}" for c in cols))
    for name, row in rows.items():
        print(f"{name:32s}" + "".join(f"{100 * row[c]:+16.4f}%" if c in row and np.isfinite(row[c]) else f"{'-':>17s}"
                                      for c in cols))
    print(f"{'target (sampled CoNN)':32s}" + "".join(f"{'<= ' + format(100 * TARGETS[c], 'g') + ' %':>17s}" for c in cols))

    print("\nstep time, p50 over every closed-loop step of the unbounded runs above (same run):")
    for qp in ("clip", "exact", "osqp"):
        p50 = {}
        for name in ("continuous CoNN", "sampled CoNN (hold)"):
            ctrl = ot.CoNNController(models[name], problem, qp=qp)
            steps = np.concatenate([_gap(problem, ctrl, x0, limits)[1] for x0 in ([-5.0], *interior[:5])])
            p50[name] = float(np.median(steps))
        ratio = p50["sampled CoNN (hold)"] / p50["continuous CoNN"]
        print(f"  qp={qp:5s}: continuous {1e6 * p50['continuous CoNN']:7.2f} us, sampled "
              f"{1e6 * p50['sampled CoNN (hold)']:7.2f} us, ratio {ratio:.2f} (target <= 1.5)")
    print(f"\ndata generation ({args.workers} workers, {len(x0s)} states):")
    for name, (wall, ok, failed) in gen.items():
        print(f"  {name:22s} {wall:7.2f} s wall, {ok} solved, {failed} failed")
    print(f"  sampled / continuous: {gen['sampled'][0] / gen['continuous'][0]:.2f}")


if __name__ == "__main__":
    main()
