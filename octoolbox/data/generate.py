"""Dataset generation: the unconstrained TPBVP from many initial states, in parallel.

:func:`generate_dataset` solves the *unconstrained* two-point boundary value problem of a
problem (as in the paper, Sec. IV) from every initial state and keeps ``x`` and ``lam`` on
the problem's uniform grid, in a :class:`~octoolbox.CostateDataset`.

Parallelism: the problem itself travels to the workers (it pickles as plain data, see
:mod:`octoolbox.serialize`; each worker process rebuilds a problem once and reuses it for
every later chunk). Every path, serial included, solves with the problem rebuilt from its
spec and puts the results back in input order, so the arrays do not depend on the number
of workers, the chunking or the executor.

A second pass (:mod:`octoolbox.data.neighbours`) re-seeds states from their solved
neighbours: solved ones to escape local minima (``neighbour_check``), failed ones to rescue
them (``rescue``).
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import inspect
import math
import os
import pickle
import sys
import time
import warnings
from datetime import datetime, timezone

import numpy as np
from threadpoolctl import threadpool_limits

from ..exceptions import SolverError
from ..problem import ControlAffineProblem
from ..solvers.indirect import solve_indirect
from ..solvers.sampled import sampled_data_optimum
from ..trajectory import tail_rate
from ..validation import check_x0s, positive_int
from .checkpoint import Checkpoint
from ..io import package_versions, plain
from .dataset import FORMAT_VERSION, CostateDataset, SolveFailure
from . import neighbours as nb
from .seeds import seed_table, seeds_digest

__all__ = ["generate_dataset"]

# solver options that make no sense per data set: a single seed trajectory for every
# initial state, raising (generate_dataset has its own raise_on_failure), another grid.
_GRID = "the dataset's grid is the problem's: give the problem another T or dt (problem.replace(T=..., dt=...))"
_RESERVED_OPTIONS = {
    "initial_guess": "a single seed trajectory cannot serve every initial state; leave it out",
    "raise_on_failure": "pass generate_dataset(..., raise_on_failure=True) instead",
    "horizon": "the dataset's grid is the problem's: give the problem a longer T (problem.replace(T=...))",
    "T": _GRID,
    "dt": _GRID,
}


def _solve_chunk(problem: ControlAffineProblem, x0s: np.ndarray, options: dict, sampled: bool = False,
                 seeds: list | None = None) -> dict:
    """Solve the TPBVP (``sampled``: the sampled problem) from each row of ``x0s``; the unit
    of work sent to an executor. ``seeds``: per row an ``initial_guess`` of the sampled solve or
    None (:mod:`octoolbox.data.seeds`); a seeded solve that fails is solved again from the default
    guess.

    Returns arrays over the chunk: ``success``, ``status``, ``iterations``, ``solve_time``,
    ``cost``, ``message`` and ``x``, ``lam`` of shape (c, N, nx) (NaN for failed rows).
    """
    # solve_bvp's linear algebra is small: BLAS threads only compete with the other workers
    # (and slow a serial run down too), so every chunk runs on one BLAS thread.
    with threadpool_limits(limits=1, user_api="blas"):
        return _solve_rows(problem, x0s, options, sampled, seeds)


def _solve_rows(problem: ControlAffineProblem, x0s: np.ndarray, options: dict, sampled: bool = False,
                seeds: list | None = None) -> dict:
    c, nx = x0s.shape
    n_points = problem.N + 1
    out = {
        "success": np.zeros(c, dtype=bool),
        "status": np.zeros(c, dtype=int),
        "iterations": np.zeros(c, dtype=int),
        "solve_time": np.zeros(c),
        "cost": np.full(c, np.nan),
        "message": [""] * c,
        "x": np.full((c, n_points, nx), np.nan),
        "lam": np.full((c, n_points, nx), np.nan),
    }
    solver = sampled_data_optimum if sampled else solve_indirect
    for i in range(c):
        start = time.perf_counter()
        seed = seeds[i] if seeds is not None else None
        traj = None
        try:
            if seed is not None:
                try:
                    traj = solver(problem, x0s[i], initial_guess=seed, **options)
                except Exception:  # the seed did not serve; the default guess's solve below is recorded
                    traj = None
            if traj is None or not traj.success:  # no seed, or it did not serve: the default guess
                traj = solver(problem, x0s[i], **options)
        except Exception as exc:  # one bad solve must not lose the others: recorded as a failure
            out["status"][i] = -1
            out["message"][i] = f"{solver.__name__} raised {type(exc).__name__}: {exc}"
            out["solve_time"][i] = time.perf_counter() - start
            continue
        out["status"][i] = traj.status
        out["iterations"][i] = traj.niter
        out["solve_time"][i] = traj.solve_time
        out["message"][i] = traj.message
        if not traj.success:
            continue
        grid = traj if sampled else traj.resample()  # the sampled optimum lies on the grid already
        if not (np.isfinite(grid.x).all() and np.isfinite(grid.lam).all()):
            out["message"][i] = "converged, but the trajectory on the uniform grid is not finite"
            out["status"][i] = -1
            continue
        out["success"][i] = True
        out["cost"][i] = traj.cost
        out["x"][i] = grid.x
        out["lam"][i] = grid.lam
    return out


# --------------------------------------------------------------------------- generation
def _check_solver_options(solver_options, solver=solve_indirect) -> tuple[dict, dict]:
    """(options passed to ``solver``, every option with defaults filled in for the metadata)."""
    options = dict(solver_options or {})
    params = inspect.signature(solver).parameters
    allowed = [p for p in params if p not in ("problem", "x0") and p not in _RESERVED_OPTIONS]
    for key in options:
        if key in _RESERVED_OPTIONS:
            raise TypeError(f"solver_options: {key!r} is not allowed here: {_RESERVED_OPTIONS[key]}")
        if key not in allowed:
            raise TypeError(f"solver_options: {solver.__name__} has no option {key!r}; valid options are {allowed}")
    effective = {p: options.get(p, params[p].default) for p in allowed}
    return options, plain(effective)


def generate_dataset(
    problem: ControlAffineProblem,
    x0s,
    *,
    executor: cf.Executor | None = None,
    workers: int | None = None,
    chunksize: int | None = None,
    progress: bool = True,
    solver_options: dict | None = None,
    raise_on_failure: bool = False,
    checkpoint: str | os.PathLike | None = None,
    constrained: bool = False,
    neighbour_check: int | None = None,
    rescue: bool = True,
    sampled: bool = False,
    guesses=None,
) -> CostateDataset:
    """Solve the unconstrained TPBVP from every initial state and collect the trajectories.

    Each solve is ``solve_indirect(problem.unbounded(), x0, **solver_options)`` (the paper
    trains on unconstrained solutions; bounds are handled later by the controller's QP); its
    ``x`` and ``lam`` are kept on the problem's uniform grid of ``N = T / dt + 1`` points.
    Solves that do not converge are counted, listed in ``dataset.failures`` and left out.

    Parameters
    ----------
    problem : ControlAffineProblem
        Its input bounds, if any, are dropped.
    x0s : array_like, shape (M, nx), or (M,) when nx = 1
        Initial states, e.g. from :func:`uniform_grid`, :func:`box_grid` or :func:`box_random`.
    executor : concurrent.futures.Executor, optional
        Used as given (never shut down), e.g. a Dask cluster's ``Client.get_executor()``.
        Default: a local process pool of ``workers`` processes. Process-based executors
        are the useful ones: the solves are Python-bound and a thread pool gains little.
    workers : int, optional
        Local processes, default ``os.cpu_count()``; ``1`` solves serially in this process
        with no pool. With ``executor``, only a hint for the chunk size.
    chunksize : int, optional
        Initial states per task; default ``ceil(M / (8 workers))`` capped at 16, so each
        worker gets several tasks to balance uneven solve times. Chunks are strided
        (chunk ``j`` holds states ``j, j + n_chunks, ...``) to spread hard neighbours.
    progress : bool, default True
        A tqdm progress bar on stderr and a one-line summary there at the end;
        ``False`` prints nothing.
    solver_options : dict, optional
        Keyword options of :func:`~octoolbox.solve_indirect` (``tol``, ``max_nodes``,
        ``continuation``, ...), except ``initial_guess`` and ``raise_on_failure``.
    raise_on_failure : bool, default False
        Raise :class:`~octoolbox.SolverError` at the first failed solve (and cancel the rest)
        instead of leaving it out.
    constrained : bool, default False
        Solve the *bounded* problem's TPBVP instead (the input is the argmin of H over the
        box along the whole trajectory: the smoothed argmin-H law driven to the last eps of
        ``solver_options["eps_schedule"]``, for any positive definite ``R``), for a CoNN that
        knows the bounds. The problem must have finite bounds. States from which the bounded problem cannot reach the target within ``T`` do
        not converge and are failures with solve_indirect's message, never stored. The
        dataset records it (``dataset.constrained``) and carries the bounded problem's
        fingerprint, so it serves exactly those bounds.
    checkpoint : str or Path, optional
        A folder where every finished chunk is stored as it completes. A run killed at any
        point and started again with the same ``problem``, ``x0s`` and ``solver_options``
        solves only what is missing and returns the same arrays as an uninterrupted run
        (``metadata["generation"]["from_checkpoint"]`` counts the states read back). A folder
        made for other arguments is refused. Delete it when the dataset is saved. The
        second pass (below) is not stored: a resumed run runs it again, with the same result.
    neighbour_check : int, optional
        The local-minimum check: after the first pass, each solved state is solved again from
        the trajectories of its ``k`` nearest solved neighbours (in ``x0`` scaled by the
        spread of ``x0s``) whose first-order prediction of its value is lower than its cost
        (:func:`~octoolbox.data.neighbours.plan`), and a solution whose cost is lower by more
        than ``1e-6 |cost|`` replaces the first one (the lowest over the neighbours).
        Default: 1 for ``constrained=True`` data (bounded problems have local optima), 0 (off)
        otherwise.
    rescue : bool, default True
        Solve each failed state again from its ``max(k, 2)`` nearest solved neighbours,
        nearest first, until one converges (a continuation from solved neighbours for hard
        states); a rescued state is stored like any other.
    sampled : bool, default False
        Solve the *sampled* problem instead of the TPBVP: the best zero-order-hold input
        sequence on the problem's ``dt`` grid (:func:`~octoolbox.sampled_data_optimum`,
        multiple shooting with IPOPT, the simulator's RK4 step), the unbounded problem's
        unless ``constrained=True``. Its final state is free, with the problem's terminal cost
        where it declares one and otherwise the value of the sampled problem's discrete LQR
        (``solver_options["terminal_cost"] = "lqr"``: the cost beyond ``T`` of an infinite
        horizon near the target; without it the optimum stops steering before ``T``). The
        dataset stores the states ``x_k`` and the *discrete* co-states ``p_k = dV_k/dx(x_k)``
        (``p_0 = dJ/dx0``, ``p_K = S (x_K - x_t)``; :mod:`octoolbox.sampled_pmp`), records it
        (``dataset.sampled``, with the ``substeps`` in ``metadata["solver_options"]``), and
        trains a CoNN for the sampled box-QP controller. ``solver_options`` are then :func:`~octoolbox.sampled_data_optimum`'s
        (``substeps``, ``tol``, ``max_iter``, ``time_limit``); the second pass re-seeds from a
        neighbour's states and the sampled model's inputs at its co-states.
    guesses : CostateDataset, optional
        With ``sampled=True``: continuous data of the same problem (``generate_dataset(problem,
        ..., constrained=constrained)``) whose optima seed the sampled solves of the states they
        hold (:mod:`octoolbox.data.seeds`: the sampled optimum lies next to the continuous one,
        where the default guess may fail and a neighbour's seed may lead to a worse local
        optimum); a seeded solve that fails is solved again from the default guess.
        ``metadata["generation"]["seeded"]`` counts the seeded states.

    Notes
    -----
    Both parts of the second pass run in chunks on the same executor as the first pass,
    seeded from the first-pass results only, so they do not depend on the order either. A
    re-seeded solve runs only ``solve_indirect``'s cold stage from the seed (no direct seed,
    no continuation; on a bounded problem at ``eps_final`` first, then the whole
    ``eps_schedule``); a rescue starts from the neighbour's whole grid and may refine up to
    ``max_nodes``, a check from every other node and up to ``attempt_max_nodes``. A replaced
    or rescued state stores the new solve's ``status``, ``iterations`` and ``solve_time``.
    The check costs about ``k`` solves per solved state: on van der Pol (``|u| <= 1``, 21 x 21
    states, T = 10, serial) the second pass took twice the first.

    ``metadata["generation"]`` records ``neighbour_check``, ``rescue``, ``reseeded_lower``
    (states whose cost dropped: they were at local minima), ``rescued``, their positions in
    ``x0s`` (``reseeded_lower_states``, ``rescued_states``), ``first_pass_wall_time``,
    ``second_pass_wall_time``, ``second_pass_solve_time`` and ``unsettled`` (trajectories with
    a ``tail_rate`` above :data:`~octoolbox.data.neighbours.HORIZON_WARN_RATE`).

    Returns
    -------
    CostateDataset
        Trajectories in the order of ``x0s`` (failed ones skipped; ``dataset.index`` maps back).
        The arrays do not depend on ``workers``, ``chunksize`` or ``executor``.

    Warns
    -----
    HorizonWarning
        Some solved trajectories do not settle within ``T`` (``tail_rate`` above 1e-3): the
        message names how many, the worst ``x0`` and the fix (a longer ``T``).

    Raises
    ------
    ValueError
        ``x0s`` of the wrong shape or not finite; bad ``workers``, ``chunksize`` or a
        negative ``neighbour_check``.
    TypeError
        Unknown or reserved ``solver_options``; ``executor`` without ``submit``; a
        ``neighbour_check`` that is not an integer, a ``rescue`` that is not a bool.
    SolverError
        Only with ``raise_on_failure=True``.
    DatasetError
        ``checkpoint`` is a folder made for other arguments, or not a checkpoint.
    """
    if not isinstance(problem, ControlAffineProblem):
        raise TypeError(f"problem: expected a ControlAffineProblem, got {type(problem).__name__}; build one or use load_problem")
    if constrained and not problem.is_bounded:
        raise ValueError(f"constrained: problem {problem.name!r} has no finite input bounds; give it bounds "
                         "(problem.replace(u_min=..., u_max=...)) or leave constrained=False")
    # the problem whose TPBVP is solved: the bounded one for constrained data, else the unbounded one
    if not isinstance(sampled, (bool, np.bool_)):
        raise TypeError(f"sampled: expected True or False, got {sampled!r} of type {type(sampled).__name__}")
    sampled = bool(sampled)
    solved = problem if constrained else (problem.unbounded() if problem.is_bounded else problem)
    x0s = check_x0s(solved, x0s)
    if guesses is not None and not sampled:
        raise ValueError("guesses: seeds only the sampled problem's solves; pass sampled=True, or leave guesses out")
    seeds = None if guesses is None else seed_table(guesses, solved, x0s, constrained)
    if sampled and "terminal_cost" not in (solver_options or {}):
        # the stand-in for an infinite horizon: the problem's own terminal cost where it declares one
        # (x(T) free), else the discrete LQR's value beyond T; a free end with no terminal cost
        # lets the optimum stop steering towards T, and the network learns a law that never arrives
        terminal = solved.terminal_cost if solved.has_terminal_cost else "lqr"
        solver_options = {**(solver_options or {}), "terminal_cost": terminal}
    options, effective_options = _check_solver_options(solver_options, sampled_data_optimum if sampled else solve_indirect)
    k = nb.check_neighbour_check(neighbour_check, constrained)
    rescue = nb.check_rescue(rescue)
    workers = positive_int(workers, "workers")
    chunksize = positive_int(chunksize, "chunksize")
    if executor is not None and not callable(getattr(executor, "submit", None)):
        raise TypeError(
            f"executor: expected a concurrent.futures.Executor (with .submit), got {type(executor).__name__}; "
            "for Dask pass Client.get_executor()"
        )
    M = x0s.shape[0]
    n_workers = workers or os.cpu_count() or 1
    if chunksize is None:
        chunksize = max(1, min(16, math.ceil(M / (8 * n_workers))))

    # Solve with the problem as a worker gets it (rebuilt from its spec), serial runs too,
    # so the arrays do not depend on the executor; this fails here, not in a worker, if the
    # spec does not rebuild.
    travelling = pickle.loads(pickle.dumps(solved))

    store = None
    parts: list[tuple[np.ndarray, dict]] = []  # (rows of x0s, chunk result), in any order
    if checkpoint is not None:
        key = {
            "problem_name": problem.name,
            "fingerprint": solved.fingerprint,
            "M": M,
            "x0s_sha256": hashlib.sha256(np.ascontiguousarray(x0s).tobytes()).hexdigest(),
            "solver_options": effective_options,
            **({"sampled": True} if sampled else {}),
            **({"seeds_sha256": seeds_digest(seeds)} if seeds is not None else {}),
        }
        store = Checkpoint(checkpoint, key, n_points=solved.N + 1, nx=solved.nx)
        parts = store.load()
        for rows, result in parts:
            _raise_if_failed(raise_on_failure, result, x0s, rows, problem.name)
    resumed = sum(rows.size for rows, _ in parts)
    todo = np.setdiff1d(np.arange(M), np.concatenate([rows for rows, _ in parts])) if parts else np.arange(M)
    # Strided chunks: neighbouring initial states are often equally hard (continuation,
    # mesh growth), so spreading them over chunks balances the workers' loads.
    n_chunks = math.ceil(todo.size / chunksize)
    chunks = [todo[i::n_chunks] for i in range(n_chunks)]

    start = time.perf_counter()
    # One pool serves both passes, made when a pass first has several chunks (sized for the
    # larger pass: the neighbour check has up to M tasks); a single chunk is solved here.
    pools: list[cf.ProcessPoolExecutor] = []
    pool_size = min(n_workers, math.ceil(M / chunksize))
    window = max(4 * n_workers, 256)  # chunks in flight

    def executor_for(n: int):
        if executor is not None:
            return executor
        if n_workers == 1 or n <= 1:
            return None
        if not pools:
            pools.append(cf.ProcessPoolExecutor(max_workers=pool_size))
        return pools[0]

    from tqdm import tqdm

    bar = tqdm(
        total=M, initial=resumed, desc=f"solving {problem.name}", unit="x0", disable=not progress, file=sys.stderr,
        leave=False,
    )

    def finish(rows: np.ndarray, result: dict) -> None:
        parts.append((rows, result))
        if store is not None:
            store.write(rows, result)
        bar.update(rows.size)
        _raise_if_failed(raise_on_failure, result, x0s, rows, problem.name)

    try:
        chunk_args = ((travelling, x0s[rows], options, sampled, None if seeds is None else [seeds[r] for r in rows])
                      for rows in chunks)
        _run(executor_for(len(chunks)), _solve_chunk, chunk_args, chunks, finish, window)
        first_wall = time.perf_counter() - start
        order = np.argsort(np.concatenate([rows for rows, _ in parts]), kind="stable")  # back to the order of x0s
        merged = {
            key: np.concatenate([result[key] for _, result in parts])[order]
            for key in ("success", "status", "iterations", "solve_time", "cost", "x", "lam")
        }
        flat_messages = [m for _, result in parts for m in result["message"]]
        messages = [flat_messages[j] for j in order]
        run = lambda fn, args, keys, done: _run(executor_for(len(keys)), fn, args, keys, done, window)  # noqa: E731
        second = nb.second_pass(travelling, x0s, merged, messages, options, k, rescue, chunksize, bar, run, sampled)
    finally:
        bar.close()
        for pool in pools:
            pool.shutdown(wait=True, cancel_futures=True)
    wall = time.perf_counter() - start
    serial = executor is None and not pools
    used_workers = 1 if serial else (pool_size if pools else workers)
    executor_name = "serial" if serial else type(executor if executor is not None else pools[0]).__name__

    ok = merged["success"]
    failures = tuple(
        SolveFailure(
            index=int(i), x0=tuple(float(v) for v in x0s[i]), status=int(merged["status"][i]), message=messages[i],
            iterations=int(merged["iterations"][i]), solve_time=float(merged["solve_time"][i]),
        )
        for i in np.flatnonzero(~ok)
    )
    if sampled:
        tail = _sampled_tail_rates(travelling, merged["x"][ok], merged["lam"][ok], effective_options["substeps"])
    else:
        eps = float(effective_options["eps_schedule"][-1]) if constrained else None  # eps_final
        tail = nb.tail_rates(travelling, merged["x"][ok], merged["lam"][ok], eps)
    horizon = nb.horizon_message(problem.name, solved.T, x0s[ok], tail)
    meta = {
        "problem_name": problem.name,
        "problem_repr": repr(problem),
        "fingerprint": solved.fingerprint,
        "source_fingerprint": problem.fingerprint,
        "T": solved.T,
        "dt": solved.dt,
        "N": solved.N + 1,
        "nx": solved.nx,
        "nu": solved.nu,
        "solver": _SOLVER_NAMES[(sampled, bool(constrained))],
        "constrained": bool(constrained),
        "sampled": sampled,
        "solver_options": effective_options,
        "versions": package_versions(),
        "format_version": FORMAT_VERSION,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "generation": {
            "requested": M,
            "solved": int(ok.sum()),
            "failed": int((~ok).sum()),
            "wall_time": wall,
            "first_pass_wall_time": first_wall,
            "workers": used_workers,
            "executor": executor_name,
            "chunksize": chunksize,
            "from_checkpoint": resumed,
            "solved_now": M - resumed,
            "neighbour_check": k,
            "rescue": rescue,
            **second,
            "unsettled": int(np.sum(tail > nb.HORIZON_WARN_RATE)),
            **({"seeded": sum(seed is not None for seed in seeds)} if seeds is not None else {}),
        },
    }
    dataset = CostateDataset(
        x0=x0s[ok], t=solved.t_grid, x=merged["x"][ok], lam=merged["lam"][ok],
        index=np.flatnonzero(ok), status=merged["status"][ok], iterations=merged["iterations"][ok],
        solve_time=merged["solve_time"][ok], cost=merged["cost"][ok], tail_rate=tail, failures=failures,
        problem_name=problem.name, fingerprint=solved.fingerprint, metadata=meta, problem=problem,
    )
    if progress:
        where = f"{used_workers} worker(s)" if not serial else "serial"
        tail_text = (f"; {resumed} read from the checkpoint" if resumed else "")
        if second["reseeded_lower"]:
            tail_text += f"; {second['reseeded_lower']} lowered by a neighbour's seed (local minima)"
        if second["rescued"]:
            tail_text += f"; {second['rescued']} rescued from a neighbour"
        tail_text += "; see dataset.failures" if failures else ""
        tqdm.write(
            f"generate_dataset {problem.name!r}: {int(ok.sum())}/{M} solved, {len(failures)} failed, "
            f"{wall:.2f} s wall ({where}){tail_text}",
            file=sys.stderr,
        )
    if horizon is not None:
        warnings.warn(horizon, nb.HorizonWarning, stacklevel=2)
    return dataset


_SOLVER_NAMES = {
    (False, False): "solve_indirect (unconstrained TPBVP)",
    (False, True): "solve_indirect (constrained TPBVP, smoothed argmin-H law)",
    (True, False): "sampled_data_optimum (unbounded sampled problem, multiple shooting on the dt grid)",
    (True, True): "sampled_data_optimum (bounded sampled problem, multiple shooting on the dt grid)",
}


def _sampled_tail_rates(problem, x: np.ndarray, lam: np.ndarray, substeps: int) -> np.ndarray:
    """``tail_rate`` of each sampled trajectory: the stage cost of its last sample over its
    first's, with the inputs of the sampled box-QP model at the stored co-states."""
    from ..sampled_pmp import sampled_conditions

    M = x.shape[0]
    if M == 0:
        return np.zeros(0)
    cond = sampled_conditions(problem, substeps=substeps)
    xs = np.concatenate([x[:, 0], x[:, -2]]).T  # (nx, 2M): the first and the last sample
    ps = np.concatenate([lam[:, 1], lam[:, -1]]).T
    u = cond.u_expand.map(2 * M)(xs, ps)
    rates = np.asarray(cond.l.map(2 * M)(xs, u), dtype=float).reshape(2, M).T
    return np.array([tail_rate(r) for r in rates])


def _run(executor, fn, args, keys: list, done, window: int) -> None:
    """``done(key, fn(*arg))`` for every task, here (``executor`` None) or on ``executor``
    (any order, at most ``window`` tasks in flight, so lazy ``args`` stay small in memory)."""
    if executor is None:
        for key, arg in zip(keys, args):
            done(key, fn(*arg))
        return
    pending: dict = {}
    try:
        for key, arg in zip(keys, args):
            if len(pending) >= window:
                finished, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
                for future in finished:
                    done(pending.pop(future), future.result())
            pending[executor.submit(fn, *arg)] = key
        for future in cf.as_completed(list(pending)):
            done(pending.pop(future), future.result())
    except BaseException:
        for future in pending:
            future.cancel()
        raise


def _raise_if_failed(raise_on_failure: bool, chunk: dict, x0s: np.ndarray, rows: np.ndarray, name: str) -> None:
    if not raise_on_failure or chunk["success"].all():
        return
    j = int(np.flatnonzero(~chunk["success"])[0])
    i = int(rows[j])
    failure = SolveFailure(
        index=i, x0=tuple(float(v) for v in x0s[i]), status=int(chunk["status"][j]), message=chunk["message"][j],
        iterations=int(chunk["iterations"][j]), solve_time=float(chunk["solve_time"][j]),
    )
    raise SolverError(
        f"generate_dataset: problem {name!r}, initial state {i} (x0 = {list(failure.x0)}) did not converge: "
        f"{failure.message}; pass raise_on_failure=False to leave failed states out, or loosen solver_options "
        "(tol, max_nodes)",
        failure,
    )
