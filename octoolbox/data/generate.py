"""Dataset generation: the unconstrained TPBVP from many initial states, in parallel.

:func:`generate_dataset` solves the *unconstrained* two-point boundary value problem of a
problem (as in the paper, Sec. IV) from every initial state and keeps ``x`` and ``lam`` on
the problem's uniform grid, in a :class:`~octoolbox.CostateDataset`.

Parallelism: the problem itself travels to the workers (it pickles as plain data, see
:mod:`octoolbox.serialize`; each worker process rebuilds a problem once and reuses it for
every later chunk). Every path, serial included, solves with the problem rebuilt from its
spec and puts the results back in input order, so the arrays do not depend on the number
of workers, the chunking or the executor.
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
from datetime import datetime, timezone

import numpy as np
from threadpoolctl import threadpool_limits

from ..exceptions import SolverError
from ..problem import ControlAffineProblem
from ..solvers.indirect import solve_indirect
from ..validation import check_x0s, positive_int
from .checkpoint import Checkpoint
from ..io import package_versions, plain
from .dataset import FORMAT_VERSION, CostateDataset, SolveFailure

__all__ = ["generate_dataset"]

# solve_indirect options that make no sense per data set: a single seed trajectory for
# every initial state, and raising (generate_dataset has its own raise_on_failure).
_RESERVED_OPTIONS = {
    "initial_guess": "a single seed trajectory cannot serve every initial state; leave it out",
    "raise_on_failure": "pass generate_dataset(..., raise_on_failure=True) instead",
}


def _solve_chunk(problem: ControlAffineProblem, x0s: np.ndarray, options: dict) -> dict:
    """Solve the TPBVP from each row of ``x0s``; the unit of work sent to an executor.

    Returns arrays over the chunk: ``success``, ``status``, ``iterations``, ``solve_time``,
    ``cost``, ``message`` and ``x``, ``lam`` of shape (c, N, nx) (NaN for failed rows).
    """
    # solve_bvp's linear algebra is small: BLAS threads only compete with the other workers
    # (and slow a serial run down too), so every chunk runs on one BLAS thread.
    with threadpool_limits(limits=1, user_api="blas"):
        return _solve_rows(problem, x0s, options)


def _solve_rows(problem: ControlAffineProblem, x0s: np.ndarray, options: dict) -> dict:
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
    for i in range(c):
        start = time.perf_counter()
        try:
            traj = solve_indirect(problem, x0s[i], **options)
        except Exception as exc:  # one bad solve must not lose the others: recorded as a failure
            out["status"][i] = -1
            out["message"][i] = f"solve_indirect raised {type(exc).__name__}: {exc}"
            out["solve_time"][i] = time.perf_counter() - start
            continue
        out["status"][i] = traj.status
        out["iterations"][i] = traj.niter
        out["solve_time"][i] = traj.solve_time
        out["message"][i] = traj.message
        if not traj.success:
            continue
        grid = traj.resample()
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
def _check_solver_options(solver_options) -> tuple[dict, dict]:
    """(options passed to solve_indirect, every option with defaults filled in for the metadata)."""
    options = dict(solver_options or {})
    params = inspect.signature(solve_indirect).parameters
    allowed = [p for p in params if p not in ("problem", "x0") and p not in _RESERVED_OPTIONS]
    for key in options:
        if key in _RESERVED_OPTIONS:
            raise TypeError(f"solver_options: {key!r} is not allowed here: {_RESERVED_OPTIONS[key]}")
        if key not in allowed:
            raise TypeError(f"solver_options: solve_indirect has no option {key!r}; valid options are {allowed}")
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
        box along the whole trajectory: the smoothed saturated law driven to the last eps of
        ``solver_options["eps_schedule"]``), for a CoNN that knows the bounds. The problem
        must have finite bounds and a diagonal ``R`` (the per-input clip is then the argmin
        of H). States from which the bounded problem cannot reach the target within ``T`` do
        not converge and are failures with solve_indirect's message, never stored. The
        dataset records it (``dataset.constrained``) and carries the bounded problem's
        fingerprint, so it serves exactly those bounds.
    checkpoint : str or Path, optional
        A folder where every finished chunk is stored as it completes. A run killed at any
        point and started again with the same ``problem``, ``x0s`` and ``solver_options``
        solves only what is missing and returns the same arrays as an uninterrupted run
        (``metadata["generation"]["from_checkpoint"]`` counts the states read back). A folder
        made for other arguments is refused. Delete it when the dataset is saved.

    Returns
    -------
    CostateDataset
        Trajectories in the order of ``x0s`` (failed ones skipped; ``dataset.index`` maps back).
        The arrays do not depend on ``workers``, ``chunksize`` or ``executor``.

    Raises
    ------
    ValueError
        ``x0s`` of the wrong shape or not finite; bad ``workers`` or ``chunksize``.
    TypeError
        Unknown or reserved ``solver_options``; ``executor`` without ``submit``.
    SolverError
        Only with ``raise_on_failure=True``.
    DatasetError
        ``checkpoint`` is a folder made for other arguments, or not a checkpoint.
    """
    if not isinstance(problem, ControlAffineProblem):
        raise TypeError(f"problem: expected a ControlAffineProblem, got {type(problem).__name__}; build one or use load_problem")
    if constrained:
        from ..exceptions import UnsupportedProblemError

        if not problem.is_bounded:
            raise ValueError(f"constrained: problem {problem.name!r} has no finite input bounds; give it bounds "
                             "(problem.replace(u_min=..., u_max=...)) or leave constrained=False")
        if not problem.pmp.saturated_is_exact:
            raise UnsupportedProblemError(
                f"constrained: problem {problem.name!r} has a non-diagonal R with finite bounds; its constrained TPBVP "
                "needs the box QP inside the boundary value problem, which solve_indirect does not have yet; "
                "generate unconstrained data (constrained=False) and let the controller's box QP enforce the bounds"
            )
    # the problem whose TPBVP is solved: the bounded one for constrained data, else the unbounded one
    solved = problem if constrained else (problem.unbounded() if problem.is_bounded else problem)
    x0s = check_x0s(solved, x0s)
    options, effective_options = _check_solver_options(solver_options)
    workers = positive_int(workers, "workers")
    chunksize = positive_int(chunksize, "chunksize")
    if executor is not None and not callable(getattr(executor, "submit", None)):
        raise TypeError(
            f"executor: expected a concurrent.futures.Executor (with .submit), got {type(executor).__name__}; "
            "for Dask pass Client.get_executor()"
        )
    M = x0s.shape[0]
    n_workers = workers or os.cpu_count() or 1
    serial = executor is None and n_workers == 1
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
    pool = None
    if executor is None and not serial:
        if n_chunks <= 1:
            serial = True
        else:
            pool = cf.ProcessPoolExecutor(max_workers=min(n_workers, n_chunks))
    run_executor = executor if executor is not None else pool
    used_workers = 1 if serial else (min(n_workers, n_chunks) if pool is not None else workers)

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
        if serial:
            for rows in chunks:
                finish(rows, _solve_chunk(travelling, x0s[rows], options))
        elif chunks:
            futures = {run_executor.submit(_solve_chunk, travelling, x0s[rows], options): rows for rows in chunks}
            try:
                for future in cf.as_completed(futures):
                    finish(futures[future], future.result())
            except BaseException:
                for future in futures:
                    future.cancel()
                raise
    finally:
        bar.close()
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    wall = time.perf_counter() - start

    order = np.argsort(np.concatenate([rows for rows, _ in parts]), kind="stable")  # back to the order of x0s
    merged = {
        key: np.concatenate([result[key] for _, result in parts])[order]
        for key in ("success", "status", "iterations", "solve_time", "cost", "x", "lam")
    }
    flat_messages = [m for _, result in parts for m in result["message"]]
    messages = [flat_messages[j] for j in order]
    ok = merged["success"]
    failures = tuple(
        SolveFailure(
            index=int(i), x0=tuple(float(v) for v in x0s[i]), status=int(merged["status"][i]), message=messages[i],
            iterations=int(merged["iterations"][i]), solve_time=float(merged["solve_time"][i]),
        )
        for i in np.flatnonzero(~ok)
    )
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
        "solver": "solve_indirect (constrained TPBVP, smoothed saturated law)" if constrained
        else "solve_indirect (unconstrained TPBVP)",
        "constrained": bool(constrained),
        "solver_options": effective_options,
        "versions": package_versions(),
        "format_version": FORMAT_VERSION,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "generation": {
            "requested": M,
            "solved": int(ok.sum()),
            "failed": int((~ok).sum()),
            "wall_time": wall,
            "workers": used_workers,
            "executor": "serial" if serial else type(run_executor).__name__,
            "chunksize": chunksize,
            "from_checkpoint": resumed,
            "solved_now": M - resumed,
        },
    }
    dataset = CostateDataset(
        x0=x0s[ok], t=solved.t_grid, x=merged["x"][ok], lam=merged["lam"][ok],
        index=np.flatnonzero(ok), status=merged["status"][ok], iterations=merged["iterations"][ok],
        solve_time=merged["solve_time"][ok], cost=merged["cost"][ok], failures=failures,
        problem_name=problem.name, fingerprint=solved.fingerprint, metadata=meta, problem=problem,
    )
    if progress:
        where = f"{used_workers} worker(s)" if not serial else "serial"
        tail = (f"; {resumed} read from the checkpoint" if resumed else "") + ("; see dataset.failures" if failures else "")
        tqdm.write(
            f"generate_dataset {problem.name!r}: {int(ok.sum())}/{M} solved, {len(failures)} failed, "
            f"{wall:.2f} s wall ({where}){tail}",
            file=sys.stderr,
        )
    return dataset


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
