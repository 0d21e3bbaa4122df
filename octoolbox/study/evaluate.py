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

__all__ = ["TEST_SECTIONS", "Evaluation", "Evaluator", "FailedRun", "RunKey", "conn_controller", "conn_run"]

EXPERT = "expert"
OPTIMUM = "optimum"

#: The sets of random test states: report section, :class:`Evaluation` attribute, whether run
#: on the bounded problem, and the title the printed report and the figures give them.
TEST_SECTIONS = (("interior", "tests", False, "interior unseen states"), ("wide", "wide", False, "states of the wider box"),
                 ("interior_constrained", "bounded_tests", True, "bounded"),
                 ("wide_constrained", "wide_bounded", True, "bounded, states of the wider box"))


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
    optima : dict
        ``(x0, bounded)`` -> the open-loop optimum from ``x0`` (a :class:`~octoolbox.Trajectory`
        of ``solve_indirect``), for a study with ``expert_runs`` set.
    wide : ndarray, shape (count, nx)
        The test states of the wider box (none without ``study.wide``).
    bounded_tests : ndarray, shape (count, nx)
        The test states run on the bounded problem (none without ``study.bounded_tests``).
    wide_bounded : ndarray, shape (count, nx)
        The test states of the wider box run on the bounded problem (none without ``study.wide_bounded``).
    """

    problem: object
    bounded: object
    tests: np.ndarray
    runs: dict = field(default_factory=dict)
    directs: dict = field(default_factory=dict)
    limits: dict = field(default_factory=dict)
    optima: dict = field(default_factory=dict)
    wide: np.ndarray | None = None
    bounded_tests: np.ndarray | None = None
    wide_bounded: np.ndarray | None = None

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


def _unique(items) -> list:
    """``items`` (tuples whose first entry is a state) with states as keys, first occurrence kept."""
    return list(dict.fromkeys((_key(item[0]),) + tuple(bool(v) for v in item[1:]) for item in items))


# ------------------------------------------------------------------------------ workers
_WORKER: dict = {}


def _init_worker(problems: dict, T) -> None:
    _WORKER.update(problems=problems, T=T)


def _work(task: tuple):
    """One model-independent task: ``("expert", x0, bounded, disturbed)``, ``("limit", x0,
    bounded)``, ``("optimum", x0, bounded)`` or ``("direct", x0)``; run in a pool worker or in-process."""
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
    if kind == OPTIMUM:
        import dataclasses

        # the solution's dense interpolant is a closure: not picklable, and the report needs the mesh only
        return dataclasses.replace(ot.solve_indirect(_WORKER["problems"][task[2]], x0), interpolant=None)
    raise ValueError(f"unknown task {kind!r}")  # pragma: no cover


def conn_controller(problem, model):
    """The study's controller of a CoNN on ``problem``: the exact clip QP where it applies,
    else OSQP; for a model of sampled data with several bounded inputs, the exact enumerated
    box QP."""
    import octoolbox as ot

    if model.meta.get("sampled") is not None:  # the sampled QP's Hessian couples inputs through the sample map
        qp = "clip" if problem.nu == 1 or not problem.is_bounded else "exact"
    else:
        qp = "clip" if problem.R_is_diagonal or not problem.is_bounded else "osqp"
    return ot.CoNNController(model, problem, qp=qp)


def conn_run(problem, model, x0, disturbed: bool = False, T=None):
    """One CoNN closed loop with :func:`conn_controller`."""
    import octoolbox as ot

    return ot.simulate(problem, conn_controller(problem, model), np.array(x0), T=T,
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
        if study.expert_runs is not None and study.sim_T is not None and study.sim_T != problem.T:
            raise ValueError(f"study: expert_runs = {study.expert_runs} measures the gaps against the open-loop optimum "
                             f"over the horizon T = {problem.T:g}, but sim_T = {study.sim_T:g}; leave sim_T out (the "
                             "closed loops then last T) or set expert_runs=None")
        self.tests = study.tests.states(study.training, train_x0)
        none = np.empty((0, study.nx))
        self.wide = study.wide.states(study.training, train_x0) if study.wide is not None else none
        self.bounded_tests = study.bounded_states(self.tests, train_x0)
        self.wide_bounded = (study.wide_bounded.states(study.training, train_x0) if study.wide_bounded is not None
                             else none)
        self.workers = int(workers)
        self.keys, self.expert_keys, self.optimum_keys = self._plan()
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

    def _sets(self) -> list:
        """The test sets, each with whether it runs on the bounded problem."""
        return [(getattr(self, attr), bounded) for _, attr, bounded, _ in TEST_SECTIONS]

    def _plan(self) -> tuple[list, list, list]:
        """Every closed loop (x0, bounded, disturbed) the study simulates, those of them the
        expert runs too, and the open-loop optima (x0, bounded); once each, in a fixed order."""
        s = self.study
        sets = self._sets()
        tests = [(x0, b) for states, b in sets for x0 in states]
        singles = [(x0, False, False) for x0 in s.unseen]
        singles += [(x0, True, False) for x0 in s.bounded]
        singles += [(r.x0, r.bounded, True) for r in s.disturbance]
        singles += [(r.x0, r.bounded, False) for r in s.sampled_limit]
        runs = _unique([(x0, b, False) for x0, b in tests] + singles)
        if s.expert_runs is None:
            return runs, runs, []
        checked = [(x0, b, False) for states, b in sets for x0 in states[: s.expert_runs]]
        return runs, _unique(checked + singles), _unique(tests)

    def _tasks(self) -> list:
        """The model-independent tasks still to compute (not in the cache), longest first."""
        return [task for task in self._all_tasks() if task not in self._cached]

    def _all_tasks(self) -> list:
        """The model-independent tasks, longest first: sampled-data limits and experts, directs."""
        s = self.study
        tested = [] if s.limit_runs is None else [("limit", _key(x0), b) for states, b in self._sets()
                                                  for x0 in states[: s.limit_runs]]
        limits = list(dict.fromkeys([("limit", r.x0, r.bounded) for r in s.sampled_limit] + tested))
        experts = [(EXPERT, x0, b, d) for x0, b, d in self.expert_keys]
        optima = [(OPTIMUM, x0, b) for x0, b in self.optimum_keys]
        directs = list(dict.fromkeys(("direct", x0) for x0 in s.bounded))
        return limits + experts + directs + optima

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
        ev = Evaluation(self.problem, self.bounded, self.tests, wide=self.wide, bounded_tests=self.bounded_tests,
                        wide_bounded=self.wide_bounded)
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
            elif task[0] == OPTIMUM:
                ev.optima[(task[1], task[2])] = result
            else:
                ev.directs[task[1]] = result
        return ev


# ----------------------------------------------------------------------------- sections
def _gap(J, J_ref) -> float:
    return float((J - J_ref) / J_ref)


@dataclass(frozen=True)
class Reference:
    """What a test state's gaps are measured against: the expert's closed loop, or the
    open-loop optimum (``study.expert_runs`` set). ``active_time``: seconds its input lies on a bound."""

    cost: float
    success: bool
    final_distance: float
    active_time: float


def bound_active_time(t, u, lb, ub, rtol: float = 1e-3) -> float:
    """Seconds an input lies on a bound: ``u`` held over the intervals of ``t`` (``len(t) - 1``
    rows) or sampled at ``t`` (left point of each interval); within ``rtol`` of the box width
    (or of ``1 + |bound|`` where the other side is open)."""
    t, u = np.asarray(t, dtype=float), np.asarray(u, dtype=float).reshape(len(t) - 1 if len(u) < len(t) else len(t), -1)
    lb, ub = np.broadcast_to(lb, u.shape[1:]), np.broadcast_to(ub, u.shape[1:])
    finite = np.isfinite(lb) | np.isfinite(ub)
    one_side = np.where(np.isfinite(ub), np.abs(ub), np.where(np.isfinite(lb), np.abs(lb), 0.0))
    width = np.where(np.isfinite(ub - lb), ub - lb, 1.0 + one_side)
    held = u[: len(t) - 1]
    with np.errstate(invalid="ignore"):
        on = finite & ((np.abs(held - ub) <= rtol * width) | (np.abs(held - lb) <= rtol * width))
    return float(np.sum(np.diff(t) * on.any(axis=1)))


def _expert_reference(ev: Evaluation, x0, bounded: bool) -> Reference | None:
    """The expert's closed loop from ``x0``, or None where it did not run."""
    if not ev.has(EXPERT, x0, bounded):
        return None
    problem, e = ev.target(bounded), ev.run(EXPERT, x0, bounded)
    active = bound_active_time(e.t, e.u, problem.u_min, problem.u_max) if e.success else float("nan")
    return Reference(float(e.cost), bool(e.success), float(e.final_distance), active)


def _optimum_reference(ev: Evaluation, x0, bounded: bool) -> Reference | None:
    """The open-loop optimum from ``x0``, or None where it was not solved."""
    opt = ev.optima.get((_key(x0), bool(bounded)))
    if opt is None:
        return None
    if not opt.success:
        return Reference(float("nan"), False, float("nan"), float("nan"))
    problem = ev.target(bounded)
    dist = float(np.linalg.norm(opt.x[-1] - np.asarray(problem.x_target, dtype=float)))
    return Reference(float(opt.cost), True, dist, bound_active_time(opt.t, opt.u, problem.u_min, problem.u_max))


def _percentile(values, q) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


def _gap_numbers(gaps: np.ndarray, suffix: str = "") -> dict:
    """Median, 95th percentile and largest magnitude of the finite ``gaps``, and how many."""
    g = gaps[np.isfinite(gaps)]
    nan = float("nan")
    return {f"median_gap{suffix}": float(np.median(g)) if g.size else nan, f"p95_gap{suffix}": _percentile(g, 95),
            f"median_abs_gap{suffix}": float(np.median(np.abs(g))) if g.size else nan,
            f"max_abs_gap{suffix}": float(np.max(np.abs(g))) if g.size else nan, f"n_gap{suffix}": int(g.size)}


def _test_section(study, ev: Evaluation, states, bounded: bool, variants) -> dict:
    """Reach and gaps of every variant over ``states`` (on the bounded problem when ``bounded``).

    Gaps vs the expert's closed loop where it ran (every state, or the first
    ``study.expert_runs``), and vs the open-loop optimum ``J*`` (``*_vs_optimum``) where that was
    solved. A reference counts where it succeeded and, on the bounded problem, reached the
    target; the bound-active subset (``*_active``) uses the optimum where there is one."""
    tol = study.settle_tol
    experts = [_expert_reference(ev, x0, bounded) for x0 in states]
    optima = [_optimum_reference(ev, x0, bounded) for x0 in states]

    def usable(ref):
        return ref is not None and ref.success and (ref.final_distance <= tol or not bounded)

    main = [o if o is not None else e for e, o in zip(experts, optima)]  # reach and bound activity
    ok = np.array([usable(r) for r in main], dtype=bool)
    active = ok & np.array([r is not None and r.active_time >= study.active_time for r in main])
    out = {"x0": np.asarray(states).tolist(), "n_expert": sum(e is not None for e in experts),
           "J_expert": [e.cost if e is not None else float("nan") for e in experts],
           "reference_active_time": [r.active_time if r is not None else float("nan") for r in main],
           "expert_reached_fraction": float(np.mean(ok)), "n_active": int(active.sum())}
    if study.expert_runs is not None:
        out["J_optimum"] = [o.cost if o is not None else float("nan") for o in optima]
    if bounded:
        out.update(u_min=ev.bounded.u_min.tolist(), u_max=ev.bounded.u_max.tolist())
    vs = [_gap(e.cost, o.cost) for e, o in zip(experts, optima) if usable(e) and usable(o)]
    if vs:
        out.update(expert_vs_optimum_median=float(np.median(vs)), expert_vs_optimum_max=float(np.max(vs)),
                   expert_checked=len(vs))
    if study.limit_runs is not None:  # the sampled-data limit: no zero-order-hold closed loop beats it
        limits = [ev.limits.get((_key(x0), bool(bounded))) for x0 in states]
        limit_J = np.array([lim.cost if lim is not None and lim.success else np.nan for lim in limits])
        out["J_limit"] = limit_J.tolist()
        vs = np.array([_gap(e.cost, J) if usable(e) else np.nan for e, J in zip(experts, limit_J)])
        out.update({f"expert_{k}": v for k, v in _gap_numbers(vs, "_vs_limit").items()})
    for key in [k for k in variants if ev.has(k, states[0], bounded)]:
        runs = [ev.run(key, x0, bounded) for x0 in states]
        reached = np.array([r.final_distance <= tol for r in runs], dtype=bool)
        vs_expert = np.array([_gap(r.cost, e.cost) if usable(e) else np.nan for r, e in zip(runs, experts)])
        vs_opt = np.array([_gap(r.cost, o.cost) if usable(o) else np.nan for r, o in zip(runs, optima)])
        primary = vs_opt if study.expert_runs is not None else vs_expert  # the bound-active subset's gaps
        row = {"J": [r.cost for r in runs], "gap": vs_expert.tolist(), "final_distance": [r.final_distance for r in runs],
               "bounds_held_all": bool(all(r.bounds_held for r in runs)), "reached_fraction": float(np.mean(reached)),
               "max_final_distance": float(np.max([r.final_distance for r in runs])),
               "reached_where_expert_reached": float(np.mean(reached[ok])) if ok.any() else float("nan"),
               "reached_where_active": float(np.mean(reached[active])) if active.any() else float("nan"),
               **_gap_numbers(vs_expert), **_gap_numbers(primary[active], "_active")}
        if study.expert_runs is not None:
            row.update(gap_vs_optimum=vs_opt.tolist(), **_gap_numbers(vs_opt, "_vs_optimum"))
        if study.limit_runs is not None:
            vs_lim = np.array([_gap(r.cost, J) for r, J in zip(runs, limit_J)])
            row.update(gap_vs_limit=vs_lim.tolist(), **_gap_numbers(vs_lim, "_vs_limit"))
        out[key] = row
    return out


def sections(study, ev: Evaluation, variants) -> dict:
    """The report's sections (those of :data:`TEST_SECTIONS` that have states, ``unseen``,
    ``constrained``, ``disturbance``, ``sampled_limit``) from the stored runs."""
    out: dict = {}
    for name, attr, bounded, _ in TEST_SECTIONS:
        states = getattr(ev, attr)
        if states is not None and len(states):
            out[name] = _test_section(study, ev, states, bounded, variants)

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
