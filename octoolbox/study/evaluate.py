"""The closed loops of a study: every run it needs, simulated once and kept.

The expert in the loop (the indirect problem re-solved at every sample), the sampled-data
limits and the direct-collocation references do not depend on the trained networks, so
:meth:`Evaluator.start` hands them to a process pool before training begins. While the
(single-threaded) training runs, one core is left to it: at most ``workers - 1`` tasks are in
flight; :meth:`Evaluator.finish` lets all ``workers`` run, runs the CoNN closed loops
(milliseconds each) in this process and collects everything in an :class:`Evaluation`, whose
runs are keyed by :class:`RunKey` for the report and the figures.
"""

from __future__ import annotations

import concurrent.futures as cf
import threading
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Evaluation", "Evaluator", "FailedRun", "RunKey", "conn_run"]

EXPERT = "expert"


@dataclass(frozen=True)
class RunKey:
    """Which closed loop: the controller (``"expert"`` or a variant name), the initial state,
    whether on the bounded problem and whether under the paper's disturbances."""

    controller: str
    x0: tuple
    bounded: bool = False
    disturbed: bool = False


@dataclass(frozen=True)
class FailedRun:
    """An expert closed loop stopped by a failed solve: its message, NaN cost and distance."""

    message: str
    cost: float = float("nan")
    final_distance: float = float("nan")
    bounds_held: bool = False
    success: bool = False


@dataclass
class Evaluation:
    """Everything a study simulated and solved.

    Attributes
    ----------
    problem, bounded : ControlAffineProblem
        The study's problem and its bounded variant (``None`` without bounds).
    tests : ndarray, shape (count, nx)
        The interior test states.
    runs : dict
        :class:`RunKey` -> :class:`~octoolbox.ClosedLoop` (or :class:`FailedRun` for an
        expert whose solve failed).
    directs : dict
        ``x0`` -> the direct-collocation solution on the bounded problem.
    limits : dict
        ``(x0, bounded)`` -> :class:`~octoolbox.SampledDataOptimum`.
    """

    problem: object
    bounded: object
    tests: np.ndarray
    runs: dict = field(default_factory=dict)
    directs: dict = field(default_factory=dict)
    limits: dict = field(default_factory=dict)

    def run(self, controller: str, x0, bounded: bool = False, disturbed: bool = False):
        """The stored closed loop of ``controller`` from ``x0``."""
        return self.runs[RunKey(controller, _key(x0), bool(bounded), bool(disturbed))]

    def has(self, controller: str, x0, bounded: bool = False, disturbed: bool = False) -> bool:
        """Whether ``controller`` ran from ``x0`` (a variant of constrained data runs only on the
        bounded problem it serves)."""
        return RunKey(controller, _key(x0), bool(bounded), bool(disturbed)) in self.runs

    def target(self, bounded: bool):
        """The bounded or the unbounded problem."""
        return self.bounded if bounded else self.problem


def _key(x0) -> tuple:
    return tuple(float(v) for v in np.atleast_1d(np.asarray(x0, dtype=float)))


# ------------------------------------------------------------------------------ workers
_WORKER: dict = {}


def _init_worker(problems: dict, T) -> None:
    _WORKER.update(problems=problems, T=T)


def _work(task: tuple):
    """One model-independent task: ``("expert", x0, bounded, disturbed)``, ``("limit", x0,
    bounded)`` or ``("direct", x0)``; run in a pool worker or in-process."""
    import octoolbox as ot

    kind, x0 = task[0], np.array(task[1])
    T = _WORKER["T"]
    if kind == EXPERT:
        from ..exceptions import SolverError

        problem = _WORKER["problems"][task[2]]
        try:
            return ot.simulate(problem, ot.ExpertController(problem, fallback=False), x0, T=T,
                               disturbance=ot.paper_disturbance() if task[3] else None)
        except SolverError as exc:
            return FailedRun(str(exc).splitlines()[0])
    if kind == "limit":
        return ot.sampled_data_optimum(_WORKER["problems"][task[2]], x0, T=T)
    if kind == "direct":
        return ot.solve_direct(_WORKER["problems"][True], x0)
    raise ValueError(f"unknown task {kind!r}")  # pragma: no cover


def conn_run(problem, model, x0, disturbed: bool = False, T=None):
    """One CoNN closed loop (the exact clip QP where it applies, else OSQP)."""
    import octoolbox as ot

    qp = "clip" if problem.R_is_diagonal or not problem.is_bounded else "osqp"
    return ot.simulate(problem, ot.CoNNController(model, problem, qp=qp), np.array(x0), T=T,
                       disturbance=ot.paper_disturbance() if disturbed else None)


# ---------------------------------------------------------------------------- evaluator
class Evaluator:
    """Plans, starts and finishes the closed loops of ``study``.

    Parameters
    ----------
    study : Study
    problem : ControlAffineProblem
    train_x0 : ndarray, shape (M, nx)
        The solved training states (the test states keep away from them).
    workers : int
        Processes for the model-independent tasks; ``<= 1`` runs everything in-process in
        :meth:`finish`.
    cache : path, optional
        A :class:`~octoolbox.study.cache.ReferenceCache` folder: model-independent results
        found there are not recomputed, new successful ones are added.
    """

    def __init__(self, study, problem, train_x0, workers: int, cache=None):
        self.study = study
        self.problem = problem
        self.bounded = study.bounded_problem(problem) if study.has_bounds else None
        self.tests = study.tests.states(study.training, train_x0)
        self.workers = int(workers)
        self.keys = self._plan()
        self._pool = None
        self._futures: dict = {}
        self.cache = None
        self._cached: dict = {}
        if cache is not None:
            from .cache import ReferenceCache

            self.cache = ReferenceCache(cache, self._problems(), study.sim_T)
            for task in self._all_tasks():
                hit = self.cache.get(task)
                if hit is not None:
                    self._cached[task] = hit

    def _plan(self) -> list:
        """Every (x0, bounded, disturbed) the study simulates, once each, in a fixed order."""
        s = self.study
        wanted = [(x0, False, False) for x0 in self.tests]
        wanted += [(x0, False, False) for x0 in s.unseen]
        wanted += [(x0, True, False) for x0 in s.bounded]
        wanted += [(r.x0, r.bounded, True) for r in s.disturbance]
        wanted += [(r.x0, r.bounded, False) for r in s.sampled_limit]
        if s.bounded_tests:
            wanted += [(x0, True, False) for x0 in self.tests]
        keys = []
        for x0, b, d in wanted:
            key = (_key(x0), bool(b), bool(d))
            if key not in keys:
                keys.append(key)
        return keys

    def _tasks(self) -> list:
        """The model-independent tasks still to compute (not in the cache), longest first."""
        return [task for task in self._all_tasks() if task not in self._cached]

    def _all_tasks(self) -> list:
        """The model-independent tasks, longest first: sampled-data limits and experts, directs."""
        s = self.study
        limits = list(dict.fromkeys(("limit", r.x0, r.bounded) for r in s.sampled_limit))
        experts = [(EXPERT, x0, b, d) for x0, b, d in self.keys]
        directs = list(dict.fromkeys(("direct", x0) for x0 in s.bounded))
        return limits + experts + directs

    def _problems(self) -> dict:
        return {False: self.problem, True: self.bounded}

    def start(self) -> None:
        """Start the model-independent tasks in a process pool of ``workers`` processes, at most
        ``workers - 1`` at a time until :meth:`finish` (nothing when ``workers <= 1``)."""
        tasks = self._tasks()
        if self.workers <= 1 or not tasks:
            return
        self._pool = cf.ProcessPoolExecutor(max_workers=min(self.workers, len(tasks)), initializer=_init_worker,
                                            initargs=(self._problems(), self.study.sim_T))
        self._slots = threading.Semaphore(self.workers - 1)
        self._stop = False
        # The first task from this thread: the pool forks its workers now, before training imports torch.
        self._submit(tasks[0])
        self._feeder = threading.Thread(target=self._feed, args=(tasks[1:],), name="study-feeder", daemon=True)
        self._feeder.start()

    def _submit(self, task) -> None:
        self._slots.acquire()
        if self._stop:
            return
        future = self._pool.submit(_work, task)
        future.add_done_callback(lambda _: self._slots.release())
        self._futures[task] = future

    def _feed(self, tasks) -> None:
        for task in tasks:
            self._submit(task)
            if self._stop:
                return

    def _widen(self) -> None:
        """Let every worker run (training is over)."""
        self._slots.release()

    def close(self) -> None:
        """Stop the pool (cancelling what has not started)."""
        if self._pool is not None:
            self._stop = True
            for _ in range(self.workers):
                self._slots.release()
            self._feeder.join()
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def finish(self, models: dict) -> Evaluation:
        """Run the CoNN closed loops of ``models`` (variant name -> CoNN) and collect the rest."""
        T = self.study.sim_T
        if self._pool is not None:
            self._widen()
        ev = Evaluation(self.problem, self.bounded, self.tests)
        for name, model in models.items():
            for x0, b, d in self.keys:
                if ev.target(b).matches(model.fingerprint):  # constrained data serve only their bounds
                    ev.runs[RunKey(name, x0, b, d)] = conn_run(ev.target(b), model, x0, d, T=T)
        try:
            if self._pool is None:
                _init_worker(self._problems(), T)
                results = {task: _work(task) for task in self._tasks()}
            else:
                self._feeder.join()
                results = {task: future.result() for task, future in self._futures.items()}
        finally:
            self.close()
        if self.cache is not None:
            for task, result in results.items():
                self.cache.put(task, result)
        results.update(self._cached)
        for task, result in results.items():
            if task[0] == EXPERT:
                ev.runs[RunKey(EXPERT, task[1], task[2], task[3])] = result
            elif task[0] == "limit":
                ev.limits[(task[1], task[2])] = result
            else:
                ev.directs[task[1]] = result
        return ev


# ----------------------------------------------------------------------------- sections
def _gap(J, J_ref) -> float:
    return float((J - J_ref) / J_ref)


def sections(study, ev: Evaluation, variants) -> dict:
    """The report's sections (``interior``, ``interior_constrained``, ``unseen``,
    ``constrained``, ``disturbance``, ``sampled_limit``) from the stored runs."""
    tol = study.settle_tol
    tests = ev.tests
    out: dict = {}
    experts = [ev.run(EXPERT, x0) for x0 in tests]
    interior = {"x0": tests, "J_expert": [e.cost for e in experts],
                "expert_final_distance": [e.final_distance for e in experts]}
    for key in [k for k in variants if ev.has(k, tests[0])]:
        runs = [ev.run(key, x0) for x0 in tests]
        gaps = [_gap(r.cost, e.cost) for r, e in zip(runs, experts)]
        interior[key] = {
            "J": [r.cost for r in runs], "gap": gaps, "final_distance": [r.final_distance for r in runs],
            "median_abs_gap": float(np.median(np.abs(gaps))), "max_abs_gap": float(np.max(np.abs(gaps))),
            "median_gap": float(np.median(gaps)),
            "max_final_distance": float(np.max([r.final_distance for r in runs])),
            "reached_fraction": float(np.mean([r.final_distance <= tol for r in runs])),
        }
    out["interior"] = interior

    if study.bounded_tests:
        b = ev.bounded
        experts = [ev.run(EXPERT, x0, True) for x0 in tests]
        ok = [e.success and e.final_distance <= tol for e in experts]
        con = {"u_min": b.u_min.tolist(), "u_max": b.u_max.tolist(),
               "expert_success": [e.success for e in experts], "J_expert": [e.cost for e in experts],
               "expert_reached_fraction": float(np.mean(ok))}
        for key in [k for k in variants if ev.has(k, tests[0], True)]:
            runs = [ev.run(key, x0, True) for x0 in tests]
            gaps = [_gap(r.cost, e.cost) for r, e, good in zip(runs, experts, ok) if good]
            con[key] = {"J": [r.cost for r in runs], "final_distance": [r.final_distance for r in runs],
                        "bounds_held_all": bool(all(r.bounds_held for r in runs)),
                        "reached_fraction": float(np.mean([r.final_distance <= tol for r in runs])),
                        "median_gap_where_expert_reached": float(np.median(gaps)) if gaps else float("nan"),
                        "p95_gap_where_expert_reached": float(np.percentile(gaps, 95)) if gaps else float("nan"),
                        "reached_where_expert_reached": float(np.mean([r.final_distance <= tol for r, good in
                                                                       zip(runs, ok) if good])) if any(ok) else float("nan"),
                        "max_abs_gap_where_expert_reached": float(np.max(np.abs(gaps))) if gaps else float("nan")}
        out["interior_constrained"] = con

    unseen = []
    for x0 in study.unseen:
        e = ev.run(EXPERT, x0)
        row = {"x0": list(x0), "J_expert": e.cost, "expert_final_distance": e.final_distance}
        for key in [k for k in variants if ev.has(k, x0)]:
            r = ev.run(key, x0)
            row[key] = {"J": r.cost, "gap": _gap(r.cost, e.cost), "final_distance": r.final_distance}
        unseen.append(row)
    out["unseen"] = unseen

    constrained = []
    for x0 in study.bounded:
        e, direct = ev.run(EXPERT, x0, True), ev.directs[x0]
        row = {"x0": list(x0), "u_max": _bound(ev.bounded.u_max), "J_expert": e.cost,
               "expert_bounds_held": e.bounds_held, "J_direct_open_loop": direct.cost, "direct_success": direct.success}
        if not np.array_equal(ev.bounded.u_min, -ev.bounded.u_max):
            row["u_min"] = _bound(ev.bounded.u_min)
        for key in [k for k in variants if ev.has(k, x0, True)]:
            r = ev.run(key, x0, True)
            xd = np.column_stack([np.interp(r.t, direct.t, direct.x[:, i]) for i in range(direct.x.shape[1])])
            row[key] = {"J": r.cost, "gap": _gap(r.cost, e.cost), "bounds_held": r.bounds_held,
                        "final_distance": r.final_distance, "max_dist_to_direct": float(np.max(np.abs(r.x - xd)))}
        constrained.append(row)
    out["constrained"] = constrained

    disturbance = []
    for run in study.disturbance:
        e = ev.run(EXPERT, run.x0, run.bounded, True)
        row = {"x0": list(run.x0), "constrained": run.bounded, "J_expert": e.cost, "expert_final_distance": e.final_distance}
        for key in [k for k in variants if ev.has(k, run.x0, run.bounded, True)]:
            r = ev.run(key, run.x0, run.bounded, True)
            row[key] = {"J": r.cost, "final_distance": r.final_distance, "bounds_held": r.bounds_held}
        disturbance.append(row)
    out["disturbance"] = disturbance

    limits = []
    for run in study.sampled_limit:
        opt = ev.limits[(run.x0, run.bounded)]
        row = {"x0": list(run.x0), "constrained": run.bounded, "J_sampled_limit": opt.cost, "success": opt.success,
               "J_expert": ev.run(EXPERT, run.x0, run.bounded).cost}
        for key in [k for k in variants if ev.has(k, run.x0, run.bounded)]:
            row[f"J_{key}"] = ev.run(key, run.x0, run.bounded).cost
        limits.append(row)
    out["sampled_limit"] = limits
    return out


def _bound(values):
    """A bound vector for the report: a number when every entry is the same."""
    values = np.asarray(values, dtype=float)
    return float(values[0]) if np.all(values == values[0]) else values.tolist()
