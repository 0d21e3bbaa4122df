"""The sampled-data CoNN of issue 11 on paper_1d and van der Pol: closed-loop gaps to the sampled-data limit.

    python -m benchmarks.sampled [--workers 2] [--no-expert-interior] [--vanderpol] [--vanderpol-epochs E]
    python -m benchmarks.sampled --attitude N [--attitude-tests K]

Closed loops with zero-order hold (``octoolbox.simulate``, the problem's dt = 0.05 s, 10 RK4
substeps), gap = (J - J_limit) / J_limit with J_limit from ``sampled_data_optimum`` from the
same x0 over the same T. Controllers: the expert in the loop (``ExpertController``), the
continuous CoNN (the study's paper variant: its training box, network and epochs), the
sampled CoNN (the same settings on ``generate_dataset(..., sampled=True)`` data, with the
study's ``extrapolation="hold"``, with ``"linear"`` and with ``"network"``; x0 = 20, the other
side of the box, shows what each costs there), and for |u| <= 20.1 the sampled CoNN
of constrained sampled data. Also: the step time (p50 over every closed-loop step, the same
run) of the sampled controller vs the continuous one, and the data-generation wall times.

``--vanderpol`` adds issue 11's van der Pol row (instead of the paper_1d table): |u| <= 1, the
study's training states (21x21 + 11x11 grids) and network (64x64, horizon 11, its epochs or
``--vanderpol-epochs``), 100 seeded random test states in [-3, 3]^2 (the study's, not training
states), closed loops of 15 s; median gap vs the sampled-data limit of the bounded problem over
the same 15 s, and the fraction with |x(15)| <= 1e-2. Two sampled CoNNs: unconstrained sampled
data with the bounded sampled QP, and constrained sampled data. ``--vanderpol-data-T`` sets the
sampled data's horizon: their final state is free with no terminal cost, and at the problem's
T = 10 s the optimum from much of the box does not bother to settle (138 of 562 trajectories),
which the network learns as a law that never reaches the target.

``--attitude N`` measures issue 11's attitude row on a subset of the study: ``N`` scrambled
Sobol states in the study's training box (its seed, without the refinement; the study's 2304
would take about 65 CPU-minutes of sampled problems, 1.7 s each), the study's network and
epochs, on sampled and on continuous data of the same states; gaps vs the sampled-data limit
(unbounded) of the first ``K`` of the study's test states, closed loops of the problem's T,
the controllers' exact QP (non-diagonal R).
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


def _closed_loops(problem, controller, tests, limits, T: float, tol: float):
    """Gaps to the sampled-data ``limits`` (where both solved), whether each loop ended within ``tol`` of the
    target, and every step's controller time, of ``controller``'s closed loops from ``tests`` over ``T``."""
    gaps, reach, steps = [], [], []
    for x0, limit in zip(tests, limits):
        run = ot.simulate(problem, controller, x0, T=T)
        reach.append(run.success and run.final_distance <= tol)
        steps.append(run.controller_time[np.isfinite(run.controller_time)])
        if limit.success and run.success:
            gaps.append((run.cost - limit.cost) / limit.cost)
    return np.array(gaps), np.array(reach), np.concatenate(steps)


def vanderpol_row(workers: int, epochs: int | None, data_T: float | None) -> None:
    """Issue 11's van der Pol row (module docstring)."""
    study = ot.load_study("vanderpol")
    problem = ot.load_problem("vanderpol")
    if data_T is not None:  # the sampled data's horizon (their final state is free: a short T makes them lazy)
        problem = problem.replace(T=float(data_T))
    bounded = problem.replace(u_min=study.u_min, u_max=study.u_max)
    x0s = study.training.states()
    tests = study.tests.states(study.training, x0s)
    T, tol = float(study.sim_T), float(study.settle_tol)
    net = {"hidden": tuple(study.network.hidden), "horizon": study.network.horizon,
           "epochs": study.network.epochs if epochs is None else int(epochs), "progress": False}
    wall = {}
    start = time.perf_counter()
    free = ot.generate_dataset(problem, x0s, sampled=True, workers=workers, progress=False)
    wall["data, unconstrained"] = time.perf_counter() - start
    start = time.perf_counter()
    held = ot.generate_dataset(bounded, x0s, sampled=True, constrained=True, workers=workers, progress=False)
    wall["data, constrained"] = time.perf_counter() - start
    models = {}
    for name, data in (("sampled CoNN, unconstrained data", free), ("sampled CoNN, constrained data", held)):
        start = time.perf_counter()
        models[name] = ot.train_conn(data, **net)
        wall[f"train: {name}"] = time.perf_counter() - start
    start = time.perf_counter()
    limits = [ot.sampled_data_optimum(bounded, x0, T=T) for x0 in tests]
    wall["sampled-data limits"] = time.perf_counter() - start
    ok = np.array([r.success for r in limits])
    print(f"vanderpol |u| <= {float(np.ravel(study.u_max)[0]):g}, ZOH dt = {problem.dt:g} s, {len(tests)} test states, closed loops "
          f"{T:g} s; gap vs the sampled-data limit over the same {T:g} s ({int(ok.sum())} limits solved); "
          f"{len(free)} + {len(held)} trajectories ({len(free.failures)} + {len(held.failures)} failed), "
          f"{net['epochs']} epochs")
    print(f"{'controller':36s}{'median gap':>14s}{'p95 gap':>12s}{'max gap':>12s}{'reach':>9s}")
    for name, model in models.items():
        gaps, reach, _ = _closed_loops(bounded, ot.CoNNController(model, bounded, qp="clip"), tests, limits, T, tol)
        print(f"{name:36s}{100 * np.median(gaps):+13.4f}%{100 * np.percentile(gaps, 95):+11.4f}%"
              f"{100 * gaps.max():+11.4f}%{np.mean(reach):9.2f}")
    print(f"{'target (sampled CoNN)':36s}{'<= 0.1 %':>14s}{'':>12s}{'':>12s}{'>= 0.95':>9s}")
    print("\nwall times (2 shared cores): " + ", ".join(f"{k} {v:.0f} s" for k, v in wall.items()))


def attitude_row(workers: int, count: int, tests_count: int) -> None:
    """Issue 11's attitude row on ``count`` of the study's kind of training states (module docstring)."""
    from dataclasses import replace

    study = ot.load_study("attitude")
    problem = ot.load_problem("attitude")
    training = replace(study.training, sobol=int(count), refine=None)
    x0s = training.states()
    tests = study.tests.states(study.training, study.training.states())[: int(tests_count)]
    net = {"hidden": tuple(study.network.hidden), "horizon": study.network.horizon, "epochs": study.network.epochs,
           "progress": False}
    wall, models = {}, {}
    for name, kind in (("sampled CoNN", True), ("continuous CoNN", False)):
        start = time.perf_counter()
        data = ot.generate_dataset(problem, x0s, sampled=kind, workers=workers, progress=False)
        wall[f"data, {'sampled' if kind else 'continuous'}"] = time.perf_counter() - start
        failed = len(data.failures)
        start = time.perf_counter()
        models[name] = (ot.train_conn(data, **net), len(data), failed)
        wall[f"train: {name}"] = time.perf_counter() - start
    start = time.perf_counter()
    limits = [ot.sampled_data_optimum(problem, x0) for x0 in tests]
    wall["sampled-data limits"] = time.perf_counter() - start
    print(f"attitude (unbounded), ZOH dt = {problem.dt:g} s, {len(x0s)} Sobol training states of the study's box "
          f"(the study: {study.training.count}), {len(tests)} of its test states, closed loops {problem.T:g} s; gap vs "
          f"the sampled-data limit ({sum(r.success for r in limits)} solved), {net['epochs']} epochs, qp='exact'")
    print(f"{'controller':20s}{'trajectories':>14s}{'median gap':>13s}{'p95 gap':>12s}{'max gap':>12s}{'reach':>8s}"
          f"{'step p50':>11s}")
    for name, (model, solved, failed) in models.items():
        gaps, reach, steps = _closed_loops(problem, ot.CoNNController(model, problem, qp="exact"), tests, limits,
                                           problem.T, 1e-2)
        print(f"{name:20s}{f'{solved} ({failed} failed)':>14s}{100 * np.median(gaps):+12.4f}%"
              f"{100 * np.percentile(gaps, 95):+11.4f}%{100 * gaps.max():+11.4f}%{np.mean(reach):8.2f}"
              f"{1e6 * np.median(steps):9.2f} us")
    print(f"{'target (sampled)':20s}{'':>14s}{'<= 0.5 %':>13s}")
    print("\nwall times (2 shared cores): " + ", ".join(f"{k} {v:.0f} s" for k, v in wall.items()))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2, help="data-generation processes")
    parser.add_argument("--no-expert-interior", action="store_true", help="skip the expert on the 20 interior states")
    parser.add_argument("--vanderpol", action="store_true", help="issue 11's van der Pol row instead of paper_1d")
    parser.add_argument("--vanderpol-epochs", type=int, default=None, help="epochs (default: the study's)")
    parser.add_argument("--vanderpol-data-T", type=float, default=None,
                        help="horizon of the sampled data (default: the problem's T = 10 s)")
    parser.add_argument("--attitude", type=int, default=None, metavar="N",
                        help="issue 11's attitude row on N Sobol training states instead of paper_1d")
    parser.add_argument("--attitude-tests", type=int, default=30, metavar="K", help="attitude test states (default 30)")
    args = parser.parse_args(argv)
    if args.attitude is not None:
        attitude_row(args.workers, args.attitude, args.attitude_tests)
        return
    if args.vanderpol:
        vanderpol_row(args.workers, args.vanderpol_epochs, args.vanderpol_data_T)
        return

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
        "sampled CoNN (linear)": ot.train_conn(sampled, extrapolation="linear", **net),
        "sampled CoNN (network)": ot.train_conn(sampled, extrapolation="network", **net),
    }
    constrained_model = ot.train_conn(sampled_c, **net)

    limits: dict = {}
    rows, times = {}, {}
    controllers = {name: ot.CoNNController(m, problem, qp="clip") for name, m in models.items()}
    expert = ot.ExpertController(problem)
    for name, ctrl in [("expert", expert), *controllers.items()]:
        row = {}
        for label, x0 in (("x0=-5", [-5.0]), ("x0=-10", [-10.0]), ("x0=20", [20.0])):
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
        "sampled CoNN (linear)": ot.CoNNController(models["sampled CoNN (linear)"], bounded, qp="clip"),
        "sampled CoNN (network)": ot.CoNNController(models["sampled CoNN (network)"], bounded, qp="clip"),
        "sampled CoNN, constrained data": ot.CoNNController(constrained_model, bounded, qp="clip"),
    }
    for name, ctrl in bounded_ctrls.items():
        rows.setdefault(name, {})["bounded x0=-4"], _ = _gap(bounded, ctrl, [-4.0], limits)

    cols = list(TARGETS) + ["x0=20"]  # the other side of the box: no target, where extrapolations differ
    print("paper_1d, ZOH dt = 0.05 s, gap = (J - J_limit) / J_limit vs sampled_data_optimum (same x0, same T)")
    print(f"{'controller':32s}" + "".join(f"{c:>17s}" for c in cols))
    for name, row in rows.items():
        print(f"{name:32s}" + "".join(f"{100 * row[c]:+16.4f}%" if c in row and np.isfinite(row[c]) else f"{'-':>17s}"
                                      for c in cols))
    print(f"{'target (sampled CoNN)':32s}" + "".join(f"{'<= ' + format(100 * TARGETS[c], 'g') + ' %':>17s}"
                                                     if c in TARGETS else f"{'-':>17s}" for c in cols))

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
