"""End-to-end studies: the paper's pipeline (``octoolbox reproduce paper_1d``) and the same
pipeline on van der Pol (``octoolbox reproduce vanderpol``).

Each study generates the training data, trains a CoNN without and one with the continuity
loss, runs both in closed loop next to the expert in the loop (the indirect problem
re-solved at every sample, held over it like the CoNN's input), and writes the models,
figures, ``report.json`` and a printed table with every acceptance figure.

The closed-loop reference is the expert law applied with the same zero-order hold; the
*gap* is ``(J_CoNN - J_expert) / J_expert`` over the run. The sampled-data limit (the best
cost any zero-order-hold input sequence reaches, with the same integration) shows how far
the whole scheme is from what sampling allows.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["reproduce", "STUDIES"]


@dataclass(frozen=True)
class Study:
    """Settings of one study; the paper's are the defaults of ``paper_1d``."""

    problem: str
    train_low: tuple
    train_high: tuple
    train_num: int
    horizon: int = 11
    continuity_weight: float = 1.0
    epochs: int = 100
    hidden: tuple = (64, 64)
    test_num: int = 20
    test_seed: int = 1
    unseen: tuple = ()
    constrained_x0: tuple = ()
    disturbance_runs: tuple = ()
    sampled_limit: tuple = ()
    settle_tol: float = 1e-4
    constrained_tests: bool = False
    sim_T: float | None = None  # closed-loop duration; None: the problem's horizon


STUDIES = {
    "paper_1d": Study(
        # 32x32: the accuracy targets hold with a quarter of the 64x64 network's arithmetic,
        # which is most of a controller step (BENCHMARKS.md, latency vs network size).
        problem="paper_1d", train_low=(-5.0,), train_high=(5.0,), train_num=101, hidden=(32, 32),
        unseen=((20.0,), (-10.0,)), constrained_x0=((-4.0,),),
        disturbance_runs=(((-4.0,), True), ((20.0,), False)),
        sampled_limit=(((-5.0,), False), ((-4.0,), True), ((5.0,), False), ((20.0,), False), ((-10.0,), False)),
        settle_tol=1e-4,
    ),
    "vanderpol": Study(
        problem="vanderpol", train_low=(-3.0, -3.0), train_high=(3.0, 3.0), train_num=21, epochs=60,
        test_num=100, test_seed=2, constrained_x0=(), settle_tol=1e-2, constrained_tests=True,
        # R = 4 makes the optimal closed loop slow: after 10 s even the expert is only within
        # 1e-2 of the target from 71 % of the states in the box, so the runs last 15 s (the
        # open-loop horizon of the data and of the expert stays T = 10 s).
        sim_T=15.0,
    ),
}


# --------------------------------------------------------------------------- workers
def _expert_run(name: str, constrained: bool, x0, disturbance: bool, T=None):
    """One expert-in-the-loop closed loop (run in a worker process); a failed solve is reported."""
    from .control import ExpertController
    from .exceptions import SolverError
    from .library import load_problem
    from .simulate import paper_disturbance, simulate

    problem = load_problem(name, constrained=constrained)
    try:
        run = simulate(problem, ExpertController(problem), x0, T=T, disturbance=paper_disturbance() if disturbance else None)
    except SolverError as exc:
        return {"cost": float("nan"), "final_distance": float("nan"), "bounds_held": False, "success": False,
                "message": str(exc).splitlines()[0]}
    return {"cost": run.cost, "final_distance": run.final_distance, "bounds_held": run.bounds_held,
            "success": run.success, "message": run.message}


def _map(fn, tasks, workers: int):
    if workers <= 1:
        return [fn(*task) for task in tasks]
    with cf.ProcessPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(fn, *zip(*tasks)))


def _conn_run(problem, model, x0, disturbance: bool, T=None):
    from .control import CoNNController
    from .simulate import paper_disturbance, simulate

    qp = "clip" if problem.R_is_diagonal or not problem.is_bounded else "osqp"
    return simulate(problem, CoNNController(model, problem, qp=qp), x0, T=T,
                    disturbance=paper_disturbance() if disturbance else None)


def _test_states(study: Study, train_x0: np.ndarray) -> np.ndarray:
    """Uniform random states in the training box, away from every training state."""
    rng = np.random.default_rng(study.test_seed)
    low, high = np.array(study.train_low), np.array(study.train_high)
    spacing = (high - low) / max(1, study.train_num - 1)
    states = []
    while len(states) < study.test_num:
        x = rng.uniform(low, high)
        if np.min(np.max(np.abs(train_x0 - x) / spacing, axis=1)) > 0.05:
            states.append(x)
    return np.array(states)


# ----------------------------------------------------------------------------- study
def reproduce(name: str, out: str | os.PathLike, *, quick: bool = False, workers: int | None = None,
              reuse: bool = False, progress: bool = True, verbose: bool = True) -> dict:
    """Run the study ``name`` (a key of :data:`STUDIES`) and write its artifacts to ``out``.

    Parameters
    ----------
    name : str
        ``"paper_1d"`` (the paper's settings) or ``"vanderpol"``.
    out : path
        Output folder: ``conn.pt``, ``conn_cl.pt``, ``dataset.npz``, figures, ``report.json``.
    quick : bool
        A smoke run with fewer states and epochs (for tests); its figures do not meet the
        acceptance targets.
    workers : int, optional
        Processes for data generation and expert runs (default: all cores).
    reuse : bool
        Load ``dataset.npz``, ``conn.pt`` and ``conn_cl.pt`` from ``out`` instead of making them
        again when they exist and were made with this study's settings (re-run the evaluation
        only); the stage times of reused artifacts are reported as 0.
    progress, verbose : bool
        Progress bars; the printed table.

    Returns
    -------
    dict
        The report (also written to ``out/report.json``).
    """
    from .data import box_grid, generate_dataset, uniform_grid
    from .library import load_problem
    from .network import train_conn
    from .network.conn import plain

    if name not in STUDIES:
        raise ValueError(f"name: no study {name!r}; available: {', '.join(sorted(STUDIES))}")
    study = STUDIES[name]
    if quick:
        study = Study(**{**study.__dict__, "train_num": 11 if len(study.train_low) == 1 else 5, "epochs": 3,
                         "test_num": 2, "hidden": (16,), "disturbance_runs": study.disturbance_runs[:1],
                         "sampled_limit": study.sampled_limit[:2]})
    workers = (os.cpu_count() or 1) if workers is None else int(workers)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    problem = load_problem(study.problem)
    stages: dict[str, float] = {}
    start = time.perf_counter()

    t0 = time.perf_counter()
    if len(study.train_low) == 1:
        x0s = uniform_grid(study.train_low[0], study.train_high[0], study.train_num)
    else:
        x0s = box_grid(study.train_low, study.train_high, study.train_num)
    dataset = _reused_dataset(out / "dataset.npz", problem, x0s) if reuse else None
    if dataset is None:
        dataset = generate_dataset(problem, x0s, workers=workers, progress=progress)
        dataset.save(out / "dataset.npz")
    stages["data"] = time.perf_counter() - t0

    models = {}
    for key, weight in (("conn", 0.0), ("conn_cl", study.continuity_weight)):
        t0 = time.perf_counter()
        settings = {"horizon": study.horizon, "continuity_weight": float(weight), "epochs": study.epochs,
                    "hidden": list(study.hidden)}
        model = _reused_model(out / f"{key}.pt", problem, settings) if reuse else None
        if model is None:
            model = train_conn(dataset, study.horizon, weight, problem=problem, epochs=study.epochs,
                               hidden=study.hidden, progress=progress)
            model.save(out / f"{key}.pt")
        models[key] = model
        stages[f"train_{key}"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    report = _evaluate(study, problem, dataset, models, out, workers)
    stages["evaluate"] = time.perf_counter() - t0
    stages["total"] = time.perf_counter() - start
    report["stages_s"] = stages
    report["quick"] = quick
    report["dataset"] = {"solved": len(dataset), "failed": len(dataset.failures), "points_per_trajectory": int(dataset.t.size)}
    _figures(study, problem, report, models, out)
    with open(out / "report.json", "w") as fh:
        json.dump(plain(report), fh, indent=2)
    if verbose:
        print(format_report(report))
    return report


def _reused_dataset(path: Path, problem, x0s):
    from .data import CostateDataset

    if not path.is_file():
        return None
    dataset = CostateDataset.load(path, problem=problem)
    same = dataset.x0.shape[0] + len(dataset.failures) == len(x0s) and np.array_equal(dataset.x0, x0s[dataset.index])
    return dataset if same else None


def _reused_model(path: Path, problem, settings: dict):
    from .network import CoNN

    if not path.is_file():
        return None
    model = CoNN.load(path, problem)
    trained = model.meta.get("training", {})
    return model if all(trained.get(k) == v for k, v in settings.items()) else None


def _gap(J, J_ref):
    return float((J - J_ref) / J_ref)


def _evaluate(study, problem, dataset, models, out, workers) -> dict:
    from .sampled_data import sampled_data_optimum

    T = study.sim_T

    from .library import load_problem

    report: dict = {"problem": problem.name, "study": dict(study.__dict__)}
    tests = _test_states(study, dataset.x0)
    tasks = [(problem.name, False, x0, False, T) for x0 in tests]
    tasks += [(problem.name, False, x0, False, T) for x0 in study.unseen]
    tasks += [(problem.name, True, x0, False, T) for x0 in study.constrained_x0]
    tasks += [(problem.name, c, x0, True, T) for x0, c in study.disturbance_runs]
    tasks += [(problem.name, c, x0, False, T) for x0, c in study.sampled_limit]
    if study.constrained_tests:
        tasks += [(problem.name, True, x0, False, T) for x0 in tests]
    experts = _map(_expert_run, tasks, workers)
    e_ctests = experts[len(experts) - len(tests):] if study.constrained_tests else []
    experts = experts[: len(experts) - len(e_ctests)]
    e_limit = experts[len(experts) - len(study.sampled_limit):] if study.sampled_limit else []
    experts = experts[: len(experts) - len(study.sampled_limit)]
    e_tests = experts[: len(tests)]
    e_unseen = experts[len(tests): len(tests) + len(study.unseen)]
    e_con = experts[len(tests) + len(study.unseen): len(tests) + len(study.unseen) + len(study.constrained_x0)]
    e_dist = experts[len(experts) - len(study.disturbance_runs):] if study.disturbance_runs else []
    bounded = load_problem(problem.name, constrained=True)

    interior = {"x0": tests, "J_expert": [e["cost"] for e in e_tests], "expert_final_distance": [e["final_distance"] for e in e_tests]}
    for key, model in models.items():
        runs = [_conn_run(problem, model, x0, False, T=T) for x0 in tests]
        gaps = [_gap(r.cost, e["cost"]) for r, e in zip(runs, e_tests)]
        reached = [r.final_distance <= study.settle_tol for r in runs]
        interior[key] = {
            "J": [r.cost for r in runs], "gap": gaps, "final_distance": [r.final_distance for r in runs],
            "median_abs_gap": float(np.median(np.abs(gaps))), "max_abs_gap": float(np.max(np.abs(gaps))),
            "median_gap": float(np.median(gaps)),
            "max_final_distance": float(np.max([r.final_distance for r in runs])),
            "reached_fraction": float(np.mean(reached)),
        }
    report["interior"] = interior
    if study.constrained_tests:
        ok = [e["success"] and e["final_distance"] <= study.settle_tol for e in e_ctests]
        con = {"u_min": bounded.u_min.tolist(), "u_max": bounded.u_max.tolist(),
               "expert_success": [e["success"] for e in e_ctests], "J_expert": [e["cost"] for e in e_ctests],
               "expert_reached_fraction": float(np.mean(ok))}
        for key, model in models.items():
            runs = [_conn_run(bounded, model, x0, False, T=T) for x0 in tests]
            gaps = [_gap(r.cost, e["cost"]) for r, e, good in zip(runs, e_ctests, ok) if good]
            con[key] = {"J": [r.cost for r in runs], "final_distance": [r.final_distance for r in runs],
                        "bounds_held_all": bool(all(r.bounds_held for r in runs)),
                        "reached_fraction": float(np.mean([r.final_distance <= study.settle_tol for r in runs])),
                        "median_gap_where_expert_reached": float(np.median(gaps)) if gaps else float("nan"),
                        "max_abs_gap_where_expert_reached": float(np.max(np.abs(gaps))) if gaps else float("nan")}
        report["interior_constrained"] = con

    unseen = []
    for x0, e in zip(study.unseen, e_unseen):
        row = {"x0": list(x0), "J_expert": e["cost"], "expert_final_distance": e["final_distance"]}
        for key, model in models.items():
            r = _conn_run(problem, model, x0, False, T=T)
            row[key] = {"J": r.cost, "gap": _gap(r.cost, e["cost"]), "final_distance": r.final_distance}
        unseen.append(row)
    report["unseen"] = unseen

    constrained = []
    if study.constrained_x0:
        from .solvers import solve_direct

        for x0, e in zip(study.constrained_x0, e_con):
            direct = solve_direct(bounded, x0)
            row = {"x0": list(x0), "u_max": float(bounded.u_max[0]), "J_expert": e["cost"], "expert_bounds_held": e["bounds_held"],
                   "J_direct_open_loop": direct.cost, "direct_success": direct.success}
            for key, model in models.items():
                r = _conn_run(bounded, model, x0, False, T=T)
                xd = np.interp(r.t, direct.t, direct.x[:, 0])
                row[key] = {"J": r.cost, "gap": _gap(r.cost, e["cost"]), "bounds_held": r.bounds_held,
                            "final_distance": r.final_distance, "max_dist_to_direct": float(np.max(np.abs(r.x[:, 0] - xd)))}
            constrained.append(row)
    report["constrained"] = constrained

    disturbance = []
    for (x0, con), e in zip(study.disturbance_runs, e_dist):
        target = bounded if con else problem
        row = {"x0": list(x0), "constrained": con, "J_expert": e["cost"], "expert_final_distance": e["final_distance"]}
        for key, model in models.items():
            r = _conn_run(target, model, x0, True, T=T)
            row[key] = {"J": r.cost, "final_distance": r.final_distance, "bounds_held": r.bounds_held}
        disturbance.append(row)
    report["disturbance"] = disturbance

    limits = []
    for (x0, con), e in zip(study.sampled_limit, e_limit):
        target = bounded if con else problem
        opt = sampled_data_optimum(target, x0, T=T)
        row = {"x0": list(x0), "constrained": con, "J_sampled_limit": opt.cost, "success": opt.success, "J_expert": e["cost"]}
        for key, model in models.items():
            row[f"J_{key}"] = _conn_run(target, model, x0, False, T=T).cost
        limits.append(row)
    report["sampled_limit"] = limits
    report["acceptance"] = _acceptance(study, report)
    return report


def _acceptance(study, report) -> list[dict]:
    rows = []

    def add(what, value, target, ok):
        rows.append({"criterion": what, "value": value, "target": target, "pass": bool(ok)})

    for key in ("conn", "conn_cl"):
        it = report["interior"][key]
        add(f"{key}: median |gap|, {len(it['gap'])} unseen interior states", it["median_abs_gap"],
            "<= 0.002" if study.problem == "paper_1d" else "<= 0.01", it["median_abs_gap"] <= (0.002 if study.problem == "paper_1d" else 0.01))
        if study.problem == "paper_1d":
            add(f"{key}: max |gap|, interior", it["max_abs_gap"], "<= 0.01", it["max_abs_gap"] <= 0.01)
            add(f"{key}: max |x(T)|, interior", it["max_final_distance"], "<= 1e-4", it["max_final_distance"] <= 1e-4)
        else:
            add(f"{key}: fraction reaching |x(T)| <= {study.settle_tol:g}", it["reached_fraction"], ">= 0.95", it["reached_fraction"] >= 0.95)
            add(f"{key}: median gap, interior", it["median_gap"], "<= 0.01", it["median_gap"] <= 0.01)
        if "interior_constrained" in report:
            con = report["interior_constrained"][key]
            add(f"{key}: bounded, bounds held at every step of every run", con["bounds_held_all"], "True", con["bounds_held_all"])
            rows.append({"criterion": f"{key}: bounded, fraction reaching |x(T)| <= {study.settle_tol:g} "
                         f"(expert: {report['interior_constrained']['expert_reached_fraction']:.2f})",
                         "value": con["reached_fraction"], "target": "reported", "pass": True})
            rows.append({"criterion": f"{key}: bounded, median gap where the expert reached the target",
                         "value": con["median_gap_where_expert_reached"], "target": "reported", "pass": True})
    if report["unseen"]:
        per_variant = {}
        for key in ("conn", "conn_cl"):
            ok = all(row[key]["final_distance"] <= 1e-3 and row[key]["J"] <= 1.05 * row["J_expert"] for row in report["unseen"])
            per_variant[key] = ok
            for row in report["unseen"]:
                add(f"{key}: unseen x0 = {row['x0'][0]:g}: J / J_expert (|x(T)| = {row[key]['final_distance']:.1e})",
                    row[key]["J"] / row["J_expert"], "<= 1.05 and |x(T)| <= 1e-3",
                    row[key]["J"] <= 1.05 * row["J_expert"] and row[key]["final_distance"] <= 1e-3)
        add("unseen: the better variant passes both", [k for k, v in per_variant.items() if v], "non-empty", any(per_variant.values()))
    for row in report["constrained"]:
        for key in ("conn", "conn_cl"):
            add(f"{key}: constrained x0 = {row['x0'][0]:g}: bounds held", row[key]["bounds_held"], "True", row[key]["bounds_held"])
            add(f"{key}: constrained x0 = {row['x0'][0]:g}: |gap|", abs(row[key]["gap"]), "<= 0.005", abs(row[key]["gap"]) <= 0.005)
    for row in report["disturbance"]:
        for key in ("conn", "conn_cl"):
            add(f"{key}: disturbance x0 = {row['x0'][0]:g}{' (constrained)' if row['constrained'] else ''}: |x(10 s)|",
                row[key]["final_distance"], "<= 1e-3", row[key]["final_distance"] <= 1e-3)
    return rows


def format_report(report: dict) -> str:
    """The report as a printed table."""
    lines = [f"octoolbox reproduce {report['problem']}{' (quick)' if report.get('quick') else ''}"]
    st = report.get("stages_s", {})
    lines.append("stages [s]: " + ", ".join(f"{k} {v:.1f}" for k, v in st.items()))
    ds = report.get("dataset", {})
    if ds:
        lines.append(f"dataset: {ds['solved']} solved, {ds['failed']} failed, {ds['points_per_trajectory']} points each")
    it = report["interior"]
    lines.append(f"interior unseen states: {len(it['x0'])}")
    for key in ("conn", "conn_cl"):
        r = it[key]
        lines.append(f"  {key:<8} median |gap| {r['median_abs_gap']:.2e}  max |gap| {r['max_abs_gap']:.2e}  "
                     f"max |x(T)| {r['max_final_distance']:.1e}  reached {100 * r['reached_fraction']:.0f} %")
    if "interior_constrained" in report:
        con = report["interior_constrained"]
        lines.append(f"  bounded u in [{con['u_min']}, {con['u_max']}]: expert reached {100 * con['expert_reached_fraction']:.0f} %")
        for key in ("conn", "conn_cl"):
            r = con[key]
            lines.append(f"  {key:<8} bounded: reached {100 * r['reached_fraction']:.0f} %, bounds held {r['bounds_held_all']}, "
                         f"median gap {r['median_gap_where_expert_reached']:.2e}, max |gap| {r['max_abs_gap_where_expert_reached']:.2e}")
    for row in report["unseen"]:
        lines.append(f"unseen x0 = {row['x0'][0]:g}: J_expert {row['J_expert']:.4f}  " + "  ".join(
            f"{k} J {row[k]['J']:.4f} ({100 * row[k]['gap']:+.2f} %, |x(T)| {row[k]['final_distance']:.1e})" for k in ("conn", "conn_cl")))
    for row in report["constrained"]:
        lines.append(f"constrained x0 = {row['x0'][0]:g}, |u| <= {row['u_max']}: J_expert {row['J_expert']:.4f}, "
                     f"direct (open loop) {row['J_direct_open_loop']:.4f}  " + "  ".join(
                         f"{k} J {row[k]['J']:.4f} ({100 * row[k]['gap']:+.3f} %, bounds held {row[k]['bounds_held']}, "
                         f"max |x - x_direct| {row[k]['max_dist_to_direct']:.2e})" for k in ("conn", "conn_cl")))
    for row in report["disturbance"]:
        lines.append(f"disturbance x0 = {row['x0'][0]:g}{' constrained' if row['constrained'] else ''}: expert |x(10)| "
                     f"{row['expert_final_distance']:.1e}  " + "  ".join(
                         f"{k} |x(10)| {row[k]['final_distance']:.1e} J {row[k]['J']:.4f}" for k in ("conn", "conn_cl")))
    if report["sampled_limit"]:
        lines.append("sampled-data limit (best zero-order-hold input sequence, same integration):")
        for row in report["sampled_limit"]:
            lines.append(f"  x0 = {row['x0'][0]:g}{' constrained' if row['constrained'] else ''}: "
                         f"J_limit {row['J_sampled_limit']:.4f}, expert {row['J_expert']:.4f} "
                         f"({100 * (row['J_expert'] / row['J_sampled_limit'] - 1):+.2f} %), conn {row['J_conn']:.4f} "
                         f"({100 * (row['J_conn'] / row['J_sampled_limit'] - 1):+.2f} %), conn_cl {row['J_conn_cl']:.4f} "
                         f"({100 * (row['J_conn_cl'] / row['J_sampled_limit'] - 1):+.2f} %)")
    lines.append("acceptance:")
    for row in report["acceptance"]:
        value = row["value"]
        text = f"{value:.3e}" if isinstance(value, float) else str(value)
        lines.append(f"  [{'pass' if row['pass'] else 'MISS'}] {row['criterion']}: {text} (target {row['target']})")
    return "\n".join(lines)


def _figures(study, problem, report, models, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from .library import load_problem
    from .network import plot_history
    from .solvers import solve_direct, solve_indirect

    for key, model in models.items():
        fig = plot_history(model)
        fig.savefig(out / f"loss_{key}.png", dpi=110)
        plt.close(fig)
    for row in report["unseen"]:
        ind = solve_indirect(problem, row["x0"])
        _overlay(problem, models, row["x0"], ind, "solve_bvp", f"{problem.name}: unseen x0 = {row['x0'][0]:g}, unconstrained",
                 out / f"unseen_x0_{row['x0'][0]:g}.png")
    for row in report["constrained"]:
        bounded = load_problem(problem.name, constrained=True)
        direct = solve_direct(bounded, row["x0"])
        _overlay(bounded, models, row["x0"], direct, "direct collocation",
                 f"{problem.name}: constrained x0 = {row['x0'][0]:g}, |u| <= {row['u_max']}",
                 out / f"constrained_x0_{row['x0'][0]:g}.png")
    if report["disturbance"]:
        fig, axes = plt.subplots(2, len(report["disturbance"]), figsize=(11, 5), constrained_layout=True, squeeze=False)
        for col, row in enumerate(report["disturbance"]):
            target = load_problem(problem.name, constrained=True) if row["constrained"] else problem
            for key, model in models.items():
                r = _conn_run(target, model, row["x0"], True)
                r.plot(axes=axes[:, col], label=f"CoNN{' (cl)' if key == 'conn_cl' else ''}")
            axes[0, col].set_title(f"x0 = {row['x0'][0]:g}{', constrained' if row['constrained'] else ', unconstrained'}")
        fig.suptitle(f"{problem.name}: the paper's disturbances")
        fig.savefig(out / "disturbance.png", dpi=110)
        plt.close(fig)


def _overlay(problem, models, x0, reference, ref_label, title, path) -> None:
    """Closed loops of both CoNNs with an open-loop reference trajectory, saved to ``path``."""
    import matplotlib.pyplot as plt

    fig = None
    for key, model in models.items():
        run = _conn_run(problem, model, x0, False)
        fig = run.plot(axes=None if fig is None else fig.axes, label=f"CoNN{' (cl)' if key == 'conn_cl' else ''}")
    fig.axes[0].plot(reference.t, reference.x[:, 0], "k:", label=ref_label)
    fig.axes[1].plot(reference.t, reference.u[:, 0], "k:", label=ref_label)
    for ax in fig.axes:
        ax.legend(fontsize="small")
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
