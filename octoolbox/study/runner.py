"""The generic study runner: ``octoolbox reproduce NAME`` for any problem that declares a study.

Stages: the training data (``generate_dataset`` on the study's training states), one CoNN
per variant, the closed loops (:mod:`octoolbox.study.evaluate`; the expert in the loop and
the other model-independent work run in a process pool during training), the report
(:mod:`octoolbox.study.report`) and the figures (:mod:`octoolbox.study.figures`).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from ..io import atomic_write_text, plain as _plain
from .aggregate import closed_loop_states, departure_states
from .evaluate import Evaluator, sections
from .report import acceptance, format_report
from .spec import ALTERNATIVE_KEYS

__all__ = ["reproduce"]


def reproduce(name_or_path, out, *, quick: bool = False, workers: int | None = None, reuse: bool = False,
              cache=None, progress: bool = True, verbose: bool = True, options: dict | None = None) -> dict:
    """Run the study of a problem and write its artifacts to ``out``.

    Parameters
    ----------
    name_or_path : str or Path
        A library problem that declares a study (see :func:`~octoolbox.list_studies`), or the
        path of a ``.py`` file that defines ``make_problem()`` and ``make_study()``.
    out : path
        Output folder: ``dataset.npz``, ``NAME.pt`` per variant, figures, ``report.json``.
    quick : bool
        A smoke run (:meth:`Study.quick`: fewer states, runs and epochs, a small network);
        its figures do not meet the acceptance targets.
    workers : int, optional
        Processes for data generation, for the expert runs and for the trainings of a variant
        with ``seeds > 1`` (default: all cores); ``1`` runs everything in this process.
    cache : path, optional
        Folder of the cached references (expert closed loops, sampled-data limits, direct
        solutions; see :mod:`octoolbox.study.cache`), default ``out/references``. They are
        keyed by problem fingerprint, task and octoolbox version, so any later run of a study
        with the same problem reuses them, whatever its networks.
    reuse : bool
        Load ``dataset.npz`` and the models from ``out`` instead of making them again when
        they exist and were made with this study's settings (re-run the evaluation only);
        the stage times of reused artifacts are about 0. A variant whose ``seeds`` or
        ``alternatives`` alone changed keeps its aggregation rounds' data
        (``dataset_NAME_aggregated.npz``, recorded in ``dataset_NAME_aggregated.json``) and
        trains only its final network again.
    progress, verbose : bool
        Progress bars; the printed table.
    options : dict, optional
        Keyword arguments of the study's ``make_study`` (:func:`~octoolbox.load_study`);
        recorded in the report as ``study_options``.

    Returns
    -------
    dict
        The report (also written to ``out/report.json``): ``problem``, ``study``, one entry
        per section (``interior``, ``unseen``, ...), ``acceptance`` (one row per target),
        ``stages_s``, ``quick`` and ``dataset``.

    Raises
    ------
    ProblemNotFoundError
        Unknown name, missing file, or a problem without ``make_study``.
    """
    import octoolbox as ot
    from ..library import load_study

    options = dict(options or {})
    study = load_study(name_or_path, **options)
    problem = ot.load_problem(name_or_path)
    if study.nx != problem.nx:
        raise ValueError(f"study: its training box has {study.nx} entries, problem {problem.name!r} has nx = {problem.nx}")
    if quick:
        study = study.quick()
    workers = (os.cpu_count() or 1) if workers is None else int(workers)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    variants = study.network.variants
    stages: dict[str, float] = {}
    start = time.perf_counter()

    t0 = time.perf_counter()
    x0s = study.training.states()
    dataset = _reused_dataset(out / "dataset.npz", problem, x0s) if reuse else None
    reused = {(False, False)} if dataset is not None else set()  # the kinds of data read back, not solved again
    if dataset is None:
        dataset = ot.generate_dataset(problem, x0s, workers=workers, progress=progress)
        dataset.save(out / "dataset.npz")
    stages["data"] = time.perf_counter() - t0
    datasets = {(False, False): dataset}
    # the other data the variants train on: the bounded problem's TPBVP (constrained data), the
    # sampled problem's optimum (sampled data), or the bounded sampled problem's
    # (continuous data first: they seed the sampled solves of the same states, octoolbox.data.seeds)
    kinds = sorted(dict.fromkeys((v.constrained, v.sampled) for v in variants), key=lambda kind: kind[1])
    for constrained, sampled in kinds:
        if (constrained, sampled) in datasets:
            continue
        t0 = time.perf_counter()
        name = _data_name(constrained, sampled)
        target = study.bounded_problem(problem) if constrained else problem
        path = out / f"{_data_name(constrained, sampled, 'dataset')}.npz"
        guesses = datasets.get((constrained, False)) if sampled else None
        data = _reused_dataset(path, target, x0s, seeded=guesses is not None) if reuse else None
        if data is None:
            data = ot.generate_dataset(target, x0s, workers=workers, progress=progress, constrained=constrained,
                                       sampled=sampled, guesses=guesses)
            data.save(path)
        else:
            reused.add((constrained, sampled))
        datasets[(constrained, sampled)] = data
        stages[name] = time.perf_counter() - t0

    # The expert runs do not need the networks: they start now and run during training.
    evaluator = Evaluator(study, problem, dataset.x0, workers, cache=out / "references" if cache is None else cache)
    evaluator.start()
    try:
        models, aggregated, selected = {}, {}, {}
        for variant in variants:
            t0 = time.perf_counter()
            settings = _settings(study, variant)
            path = out / f"{variant.name}.pt"
            data = datasets[(variant.constrained, variant.sampled)]
            served = data.problem if variant.constrained else problem
            # a model is reused only with the data it was trained on (data solved again train it again)
            data_reused = (variant.constrained, variant.sampled) in reused
            model = _reused_model(path, served, settings) if reuse and data_reused else None
            aggregating = 0.0
            rounds = variant.aggregation
            kept_rounds = None
            if model is None and reuse and rounds and data_reused:
                kept_rounds = _reused_rounds(out, variant.name, data, settings)
            trained = model is None
            if kept_rounds is not None:  # only the final training's seeds or alternatives changed
                data = kept_rounds
                model = _train(data, served, settings, progress, study, variant.seeds, workers, alternatives=True)
            elif trained:
                merged_path, record = _aggregated_paths(out, variant.name)
                record.unlink(missing_ok=True)  # written again once every round is done
                model = _train(data, served, settings, progress, study, 1 if rounds else variant.seeds, workers,
                               alternatives=not rounds)
                target = study.bounded_problem(problem) if variant.constrained else problem
                for round_, (source, count) in enumerate(rounds):  # closed-loop data aggregation
                    t1 = time.perf_counter()
                    if source == "departures":
                        states = departure_states(target, model, data, count=count, T=study.sim_T)
                    else:
                        states = closed_loop_states(target, model, data.x0, count=count, T=study.sim_T)
                    extra = ot.generate_dataset(target, states, workers=workers, progress=progress,
                                                constrained=variant.constrained, sampled=variant.sampled)
                    data = data.merge(extra)
                    data.save(merged_path)
                    aggregated.setdefault(variant.name, []).append(
                        {"from": source, "states": len(states), "solved": len(extra), "failed": len(extra.failures)})
                    key = f"aggregate_{variant.name}" + (f"_{round_ + 1}" if round_ else "")
                    stages[key] = time.perf_counter() - t1
                    aggregating += stages[key]
                    last = round_ == len(rounds) - 1
                    model = _train(data, served, settings, progress, study, variant.seeds if last else 1, workers,
                                   alternatives=last)
            if trained:
                model.meta["training"].update({k: settings[k] for k in ("aggregate", "aggregate_from", "seeds",
                                                                        "alternatives") if k in settings})
                model.save(path)
                if rounds and kept_rounds is None:
                    atomic_write_text(record, json.dumps({"rounds_settings": _rounds_settings(settings)}))
            stages[f"train_{variant.name}"] = time.perf_counter() - t0 - aggregating
            models[variant.name] = model
            if "selection" in model.meta:
                selected[variant.name] = model.meta["selection"]

        t0 = time.perf_counter()
        ev = evaluator.finish(models)
    finally:
        evaluator.close()
    names = [v.name for v in variants]
    report: dict = {"problem": problem.name, "study": study.as_dict(), "study_options": options}
    report.update(sections(study, ev, names))
    report["acceptance"] = acceptance(study, report, names)
    stages["evaluate"] = time.perf_counter() - t0
    stages["total"] = time.perf_counter() - start
    report["stages_s"] = stages
    report["quick"] = quick
    if aggregated:
        report["aggregated"] = aggregated
    if selected:
        report["selection"] = selected
    report["dataset"] = {"solved": len(dataset), "failed": len(dataset.failures), "points_per_trajectory": int(dataset.t.size)}
    for (constrained, sampled), data in datasets.items():
        if constrained or sampled:
            report[_data_name(constrained, sampled, "dataset")] = {
                "solved": len(data), "failed": len(data.failures),
                "failures": [{"x0": list(f.x0), "message": f.message} for f in data.failures]}
    from .figures import draw_figures

    draw_figures(study, ev, models, out, report)
    atomic_write_text(out / "report.json", json.dumps(_plain(report), indent=2))
    if verbose:
        print(format_report(report))
    return report


def _data_name(constrained: bool, sampled: bool, prefix: str = "data") -> str:
    """``data_sampled_constrained`` and the like: a stage, file and report key of a kind of data."""
    return "_".join([prefix] + ["sampled"] * sampled + ["constrained"] * constrained)


def _settings(study, variant) -> dict:
    """What ``variant``'s model is trained and recorded with (the reuse check compares them)."""
    return {"horizon": study.network.horizon, "continuity_weight": float(variant.continuity_weight),
            "epochs": study.network.epochs, "hidden": list(study.network.hidden),
            "aggregate": [c for _, c in variant.aggregation] if len(variant.aggregation) > 1
            else int(sum(c for _, c in variant.aggregation)), **_candidate(variant, variant.candidates[0]),
            **({"aggregate_from": [f for f, _ in variant.aggregation]} if variant.aggregation else {}),
            **({"seeds": int(variant.seeds)} if variant.seeds > 1 else {}),
            **({"alternatives": [_candidate(variant, c) for c in variant.candidates[1:]]}
               if len(variant.candidates) > 1 else {})}


def _candidate(variant, candidate: dict) -> dict:
    """One of ``variant``'s :attr:`~octoolbox.Variant.candidates` as it is recorded and trained with: an
    ``lbfgs_steps`` of None resolved as the variant's (:func:`_lbfgs_steps`), the weights as floats."""
    return {k: (_lbfgs_steps(variant) if candidate[k] is None else int(candidate[k])) if k == "lbfgs_steps"
            else float(candidate[k]) for k in ALTERNATIVE_KEYS}


def _lbfgs_steps(variant) -> int:
    """The L-BFGS iterations of ``variant``'s training: its own, else train_conn's default."""
    if variant.lbfgs_steps is not None:
        return int(variant.lbfgs_steps)
    return int(_train_defaults()["lbfgs_steps"])


#: The entries of a variant's recorded settings that are train_conn's arguments.
_TRAIN_ARGS = ("horizon", "continuity_weight", "epochs", "hidden") + ALTERNATIVE_KEYS


def _train(data, served, settings: dict, progress: bool, study, seeds: int = 1, workers: int = 1,
           alternatives: bool = False):
    """train_conn with the settings the model is recorded with (the reuse check compares them); with
    ``seeds > 1`` once per seed ``0 .. seeds-1``, and with ``alternatives`` also with each of the recorded
    ``settings["alternatives"]`` (``Variant(alternatives=...)``), ``seeds`` times each (in up to ``workers``
    processes: each training runs one thread), and the one :func:`~octoolbox.network.selection.select_conn`
    picks by its closed loops from the data's initial states (over the study's ``sim_T`` where that is longer
    than the data's horizon, reached within its ``settle_tol``)."""
    import octoolbox as ot

    arguments = {k: settings[k] for k in _TRAIN_ARGS}
    others = settings.get("alternatives", []) if alternatives else []
    jobs = [({**arguments, **other}, seed) for other in [{}] + others for seed in range(seeds)]
    if len(jobs) == 1:
        return ot.train_conn(data, problem=served, progress=progress, **arguments)
    from ..network.selection import select_conn

    processes = min(len(jobs), workers)
    if processes == 1:
        models = [_train_seed(data, served, job, seed, progress) for job, seed in jobs]
    else:
        import concurrent.futures as cf
        import multiprocessing

        from tqdm.auto import tqdm

        # spawned, not forked: a fork of a process whose torch has run can hang in its thread pools
        with cf.ProcessPoolExecutor(processes, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(_train_seed, data, served, job, seed) for job, seed in jobs]
            for _ in tqdm(cf.as_completed(futures), total=len(jobs), desc=f"train CoNN ({served.name}), {len(jobs)} "
                          "candidates", disable=not progress, leave=False):
                pass
            models = [future.result() for future in futures]
    horizon = float(data.t[-1] - data.t[0])
    T = study.sim_T if study.sim_T is not None and study.sim_T >= horizon else None
    return select_conn(models, data, served, tol=study.settle_tol, T=T)


def _train_seed(data, served, arguments: dict, seed: int, progress: bool = False):
    """One training of :func:`_train`'s seeds (in this process or a worker process)."""
    import octoolbox as ot

    return ot.train_conn(data, problem=served, progress=progress, seed=seed, **arguments)


def _train_defaults() -> dict:
    """train_conn's default arguments, by name."""
    import inspect

    from ..network.training import train_conn

    return {k: p.default for k, p in inspect.signature(train_conn).parameters.items()
            if p.default is not inspect.Parameter.empty}


def _reused_dataset(path: Path, problem, x0s, seeded: bool = False):
    """The dataset at ``path`` where it was solved from the same ``x0s`` (and, for sampled data, seeded
    from continuous optima or not as ``seeded`` says), else None."""
    import octoolbox as ot

    if not path.is_file():
        return None
    dataset = ot.CostateDataset.load(path, problem=problem)
    same = dataset.x0.shape[0] + len(dataset.failures) == len(x0s) and np.array_equal(dataset.x0, x0s[dataset.index])
    was_seeded = "seeded" in dataset.metadata.get("generation", {})
    return dataset if same and was_seeded == seeded else None


#: Settings of a variant that only its final training reads: its aggregation rounds do not depend on them.
_FINAL_ONLY = ("seeds", "alternatives")


def _rounds_settings(settings: dict) -> dict:
    """What a variant's aggregation rounds depend on: its settings but those of the final training alone, as
    plain JSON data (what the record beside the aggregated data holds, read back)."""
    return json.loads(json.dumps(_plain({k: v for k, v in settings.items() if k not in _FINAL_ONLY})))


def _aggregated_paths(out: Path, name: str) -> tuple[Path, Path]:
    """A variant's aggregated data and the record of the settings its rounds were made with."""
    return out / f"dataset_{name}_aggregated.npz", out / f"dataset_{name}_aggregated.json"


def _reused_rounds(out: Path, name: str, data, settings: dict):
    """The aggregated data of a variant's earlier run (``dataset_NAME_aggregated.npz``) where its rounds were
    made with the same settings from the same (reused) data, else None: a reused run that changes only ``seeds``
    or ``alternatives`` trains the final network again without solving the rounds again."""
    import octoolbox as ot

    path, record = _aggregated_paths(out, name)
    if not (path.is_file() and record.is_file()):
        return None
    try:
        recorded = json.loads(record.read_text()).get("rounds_settings")
    except (OSError, ValueError, AttributeError):
        return None
    current = _rounds_settings(settings)
    if not isinstance(recorded, dict) or set(recorded) - set(current):
        return None
    value = _recorded(recorded)
    if any(value(k) != v for k, v in current.items()):
        return None
    merged = ot.CostateDataset.load(path, problem=data.problem)
    base = len(data.x0)
    return merged if len(merged.x0) >= base and np.array_equal(merged.x0[:base], data.x0) else None


def _recorded(record: dict):
    """``key -> value`` of a recorded training's settings: a setting that a record written before it
    existed does not hold was train_conn's default then (None for what is not train_conn's)."""
    defaults = _train_defaults()
    return lambda k: record.get(k, defaults.get(k))


def _reused_model(path: Path, problem, settings: dict):
    import octoolbox as ot

    if not path.is_file():
        return None
    model = ot.CoNN.load(path, problem)
    value = _recorded(model.meta.get("training", {}))
    # the settings an alternative replaces: the kept model was trained with the variant's or one alternative's
    candidates = [{k: settings[k] for k in ALTERNATIVE_KEYS}] + settings.get("alternatives", [])
    same = all(value(k) == v for k, v in settings.items() if k not in ALTERNATIVE_KEYS)
    return model if same and any(all(value(k) == c[k] for k in ALTERNATIVE_KEYS) for c in candidates) else None

