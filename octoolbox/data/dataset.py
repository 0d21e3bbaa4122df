"""Training data: optimal state and co-state trajectories from many initial states.

:func:`generate_dataset` solves the *unconstrained* two-point boundary value problem of a
problem (as in the paper, Sec. IV) from every initial state, in parallel, and keeps ``x``
and ``lam`` on the problem's uniform grid. The result is a :class:`CostateDataset`, saved
and loaded as one ``.npz`` file with JSON metadata.

Parallelism: the problem's CasADi expressions do not pickle, so what travels to a worker
is a *spec* (the dynamics as a serialized CasADi Function plus the numeric data, see
:func:`_problem_to_spec`); each worker process rebuilds the problem once and caches it by
fingerprint. Every path, serial included, solves with the rebuilt problem and assembles
the results in input order, so the arrays do not depend on the number of workers.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import hashlib
import inspect
import json
import math
import numbers
import os
import secrets
import sys
import time
import zipfile
import zlib
from dataclasses import KW_ONLY, dataclass, field
from datetime import datetime, timezone
from importlib import metadata as _importlib_metadata
from pathlib import Path
from typing import Any, Sequence

import casadi as ca
import numpy as np

from ..exceptions import OctoolboxError, SolverError
from ..problem import ControlAffineProblem
from ..solvers.indirect import solve_indirect

__all__ = ["CostateDataset", "DatasetError", "FORMAT_VERSION", "SolveFailure", "generate_dataset"]

#: Version of the ``.npz`` layout written by :meth:`CostateDataset.save`. Bump it when the
#: layout changes; :meth:`CostateDataset.load` refuses other versions.
FORMAT_VERSION = 1
_FORMAT = "octoolbox.CostateDataset"
_SPEC_VERSION = 1
_VERSIONED_PACKAGES = ("octoolbox", "numpy", "scipy", "casadi", "torch")
# solve_indirect options that make no sense per data set: a single seed trajectory for
# every initial state, and raising (generate_dataset has its own raise_on_failure).
_RESERVED_OPTIONS = {
    "initial_guess": "a single seed trajectory cannot serve every initial state; leave it out",
    "raise_on_failure": "pass generate_dataset(..., raise_on_failure=True) instead",
}


class DatasetError(OctoolboxError, ValueError):
    """A dataset file is missing, truncated, corrupted, of another format version or made
    for another problem, or dataset arrays are inconsistent. The message names the file."""


@dataclass(frozen=True)
class SolveFailure:
    """One initial state whose TPBVP did not converge (left out of the data).

    Attributes
    ----------
    index : int
        Position of the state in the ``x0s`` given to :func:`generate_dataset`.
    x0 : tuple of float, length nx
    status : int
        ``solve_indirect``'s status (solve_bvp's convention; -1 when it raised).
    message : str
    iterations : int
    solve_time : float
        Seconds.
    """

    index: int
    x0: tuple[float, ...]
    status: int
    message: str
    iterations: int
    solve_time: float


def _package_versions() -> dict[str, str | None]:
    versions: dict[str, str | None] = {}
    for name in _VERSIONED_PACKAGES:
        try:
            versions[name] = _importlib_metadata.version(name)
        except _importlib_metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def _jsonable(value: Any) -> Any:
    """Solver options and metadata as plain JSON types (tuples -> lists, numpy -> Python)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (numbers.Integral, np.integer)):
        return int(value)
    if isinstance(value, (numbers.Real, np.floating)):
        return float(value)
    if value is None or isinstance(value, str):
        return value
    return repr(value)


def _atomic_savez(path: Path, arrays: dict) -> None:
    """``numpy.savez`` to a temporary file in ``path``'s folder, then rename it over ``path``:
    readers see the old file or the complete new one, never a partial write."""
    folder = path.parent if str(path.parent) else Path(".")
    tmp = folder / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    try:
        with open(tmp, "xb") as fh:
            np.savez(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError, AttributeError):
        # Make the rename itself durable (POSIX); harmless where unsupported.
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


# --------------------------------------------------------------------------- the dataset
@dataclass(frozen=True, eq=False, repr=False)
class CostateDataset:
    """Optimal state and co-state trajectories on a uniform grid, one per initial state.

    Only converged solves are stored; the others are listed in ``failures``. Arrays are
    read-only. ``N`` is the number of grid *points* (the paper's convention: ``T / dt + 1``,
    201 for the paper's problem), not ``problem.N`` (the number of intervals).

    Attributes
    ----------
    x0 : ndarray, shape (M, nx)
        Initial states of the stored trajectories.
    t : ndarray, shape (N,)
        The uniform grid ``0, dt, ..., T``.
    x : ndarray, shape (M, N, nx)
        Optimal states; ``x[i, 0] = x0[i]`` and ``x[i, -1] = x_target``.
    lam : ndarray, shape (M, N, nx)
        Optimal co-states (``lam = dV/dx`` along the path).
    index : ndarray of int, shape (M,)
        Position of each stored trajectory in the ``x0s`` given to :func:`generate_dataset`.
    status, iterations : ndarray of int, shape (M,)
        solve_indirect's status and iterations (summed over its stages).
    solve_time : ndarray, shape (M,)
        Seconds per solve (NaN where unknown).
    cost : ndarray, shape (M,)
        Optimal cost ``J`` from ``x0`` over ``[0, T]`` (NaN where unknown).
    failures : tuple of SolveFailure
        The initial states that were left out, with their messages.
    problem_name : str
    fingerprint : str
        :attr:`ControlAffineProblem.fingerprint` of the *unbounded* problem whose TPBVP was
        solved (the same data serve the bounded variants).
    metadata : dict
        Grid, solver options, package versions, format version, creation time and the run's
        statistics; JSON-serialisable.

    Raises
    ------
    DatasetError
        Arrays of inconsistent shapes or non-finite values.
    """

    x0: np.ndarray
    t: np.ndarray
    x: np.ndarray
    lam: np.ndarray
    _: KW_ONLY
    index: np.ndarray | None = None
    status: np.ndarray | None = None
    iterations: np.ndarray | None = None
    solve_time: np.ndarray | None = None
    cost: np.ndarray | None = None
    failures: Sequence[SolveFailure] = ()
    problem_name: str = ""
    fingerprint: str = ""
    metadata: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        set_ = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731
        x = self._float(self.x, "x", ndim=3)
        M, N, nx = x.shape
        shapes = {"x0": (M, nx), "t": (N,), "lam": (M, N, nx)}
        arrays = {"x": x}
        for name, shape in shapes.items():
            arrays[name] = self._float(getattr(self, name), name, ndim=len(shape))
            if arrays[name].shape != shape:
                raise DatasetError(
                    f"{name}: expected shape {shape} to match x of shape {x.shape} (M, N, nx), got "
                    f"{arrays[name].shape}"
                )
        t = arrays["t"]
        if N < 2 or not np.all(np.diff(t) > 0):
            raise DatasetError(f"t: expected an increasing grid of at least 2 points, got {t[:5]}... ({N} points)")
        defaults = {
            "index": (np.arange(M), int),
            "status": (np.zeros(M), int),
            "iterations": (np.zeros(M), int),
            "solve_time": (np.full(M, np.nan), float),
            "cost": (np.full(M, np.nan), float),
        }
        for name, (default, dtype) in defaults.items():
            value = getattr(self, name)
            arr = np.array(default if value is None else value, dtype=dtype).reshape(-1)
            if arr.size != M:
                raise DatasetError(f"{name}: expected {M} entries (one per trajectory), got shape {np.shape(value)}")
            arrays[name] = arr
        for name, arr in arrays.items():
            arr.flags.writeable = False
            set_(name, arr)
        failures = tuple(f if isinstance(f, SolveFailure) else SolveFailure(**f) for f in self.failures)
        set_("failures", failures)
        set_("metadata", dict(self.metadata))
        if not isinstance(self.problem_name, str) or not isinstance(self.fingerprint, str):
            raise DatasetError(
                f"problem_name, fingerprint: expected strings, got {self.problem_name!r} and {self.fingerprint!r}"
            )

    @staticmethod
    def _float(value: Any, name: str, *, ndim: int) -> np.ndarray:
        try:
            arr = np.array(value, dtype=float)
        except (TypeError, ValueError):
            raise DatasetError(f"{name}: expected an array of numbers, got {type(value).__name__}") from None
        if arr.ndim != ndim:
            raise DatasetError(f"{name}: expected a {ndim}-D array, got shape {arr.shape}")
        if not np.isfinite(arr).all():
            where = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
            raise DatasetError(f"{name}: contains a non-finite value at index {where}; store converged solves only")
        return arr

    # ----------------------------------------------------------------- sizes
    def __len__(self) -> int:
        """Number of stored trajectories ``M``."""
        return int(self.x.shape[0])

    @property
    def M(self) -> int:
        """Number of stored trajectories."""
        return len(self)

    @property
    def N(self) -> int:
        """Number of grid points per trajectory (``T / dt + 1``)."""
        return int(self.t.size)

    @property
    def nx(self) -> int:
        """Number of states."""
        return int(self.x.shape[2])

    @property
    def T(self) -> float:
        """Horizon in seconds."""
        return float(self.metadata.get("T", self.t[-1]))

    @property
    def dt(self) -> float:
        """Grid step in seconds."""
        return float(self.metadata.get("dt", self.t[1] - self.t[0]))

    # ------------------------------------------------------------- reporting
    def summary(self) -> str:
        """A few lines: sizes, failures, solve times and iterations."""
        requested = len(self) + len(self.failures)
        lines = [
            f"CostateDataset {self.problem_name!r}: {len(self)} of {requested} initial states solved "
            f"({len(self.failures)} failed), N = {self.N} points (T = {self.T:g} s, dt = {self.dt:g} s), nx = {self.nx}"
        ]
        if len(self):
            lo, hi = self.x0.min(axis=0), self.x0.max(axis=0)
            lines.append(f"  x0 in [{np.array2string(lo, precision=4)}, {np.array2string(hi, precision=4)}]")
            st = self.solve_time[np.isfinite(self.solve_time)]
            if st.size:
                lines.append(
                    f"  solve time: total {st.sum():.3g} s, median {np.median(st):.3g} s, max {st.max():.3g} s; "
                    f"iterations: median {np.median(self.iterations):g}, max {self.iterations.max()}"
                )
        for failure in self.failures[:5]:
            lines.append(f"  failed: x0 = {list(failure.x0)} (index {failure.index}): {failure.message}")
        if len(self.failures) > 5:
            lines.append(f"  ... and {len(self.failures) - 5} more (see .failures)")
        if self.fingerprint:
            lines.append(f"  problem fingerprint {self.fingerprint[:16]}...")
        return "\n".join(lines)

    def __repr__(self) -> str:
        return (
            f"CostateDataset(problem_name={self.problem_name!r}, M={len(self)}, N={self.N}, nx={self.nx}, "
            f"failures={len(self.failures)})"
        )

    # ------------------------------------------------------------- selection
    def subset(self, indices) -> "CostateDataset":
        """The trajectories at positions ``indices`` (int array or boolean mask), same metadata."""
        idx = np.arange(len(self))[np.asarray(indices)] if np.size(indices) else np.array([], dtype=int)
        return dataclasses.replace(
            self, x0=self.x0[idx], x=self.x[idx], lam=self.lam[idx], index=self.index[idx], status=self.status[idx],
            iterations=self.iterations[idx], solve_time=self.solve_time[idx], cost=self.cost[idx],
        )

    def check_problem(self, problem: ControlAffineProblem, *, source: str | os.PathLike | None = None) -> None:
        """Raise :class:`DatasetError` unless this data was made for ``problem``.

        Compares fingerprints of the unbounded problems, so a dataset matches the bounded
        and unbounded variants of its problem alike (input bounds do not enter the data).
        """
        if not isinstance(problem, ControlAffineProblem):
            raise TypeError(f"problem: expected a ControlAffineProblem, got {type(problem).__name__}")
        expected = (problem.unbounded() if problem.is_bounded else problem).fingerprint
        if expected != self.fingerprint:
            where = f"dataset file {str(source)!r}" if source is not None else "this dataset"
            raise DatasetError(
                f"{where} was made for problem {self.problem_name!r} (fingerprint {self.fingerprint[:16]}...), "
                f"not for the given problem {problem.name!r} (fingerprint {expected[:16]}...): the dynamics, "
                "weights, targets or grid differ; generate a dataset for this problem or load the matching file"
            )

    # ----------------------------------------------------------------- files
    def save(self, path: str | os.PathLike) -> Path:
        """Write the dataset to ``path`` (an ``.npz`` archive) atomically.

        The archive holds the arrays and a JSON ``metadata`` entry (format and format
        version, problem name and fingerprint, grid, solver options, package versions,
        failures). It is written to a temporary file in the same folder and renamed over
        ``path``, so a crash never leaves a half-written dataset under ``path``.

        Returns
        -------
        Path
            ``path``, exactly as given (no suffix is added).

        Raises
        ------
        DatasetError
            The folder of ``path`` does not exist.
        """
        path = Path(path)
        folder = path.parent if str(path.parent) else Path(".")
        if not folder.is_dir():
            raise DatasetError(f"{str(path)!r}: folder {str(folder)!r} does not exist; create it first")
        meta = {
            **_jsonable(self.metadata),
            "format": _FORMAT,
            "format_version": FORMAT_VERSION,
            "problem_name": self.problem_name,
            "fingerprint": self.fingerprint,
            "failures": [_jsonable(dataclasses.asdict(f)) for f in self.failures],
        }
        arrays = {
            "x0": self.x0, "t": self.t, "x": self.x, "lam": self.lam, "index": self.index, "status": self.status,
            "iterations": self.iterations, "solve_time": self.solve_time, "cost": self.cost,
            "metadata": np.array(json.dumps(meta)),
        }
        _atomic_savez(path, arrays)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, *, problem: ControlAffineProblem | None = None) -> "CostateDataset":
        """Read a dataset written by :meth:`save`.

        Parameters
        ----------
        path : str or Path
        problem : ControlAffineProblem, optional
            If given, the dataset must have been made for it (bounded or not; see
            :meth:`check_problem`).

        Raises
        ------
        DatasetError
            Naming the file: it does not exist, is truncated or corrupted, is no octoolbox
            dataset, has another format version, or (with ``problem``) was made for another
            problem.
        """
        path = Path(path)
        name = str(path)
        if not path.is_file():
            raise DatasetError(f"dataset file {name!r} does not exist; check the path or create it with generate_dataset(...).save(path)")
        try:
            archive = np.load(path, allow_pickle=False)
        except (zipfile.BadZipFile, EOFError, ValueError, OSError) as exc:
            raise DatasetError(
                f"dataset file {name!r} is truncated or corrupted ({type(exc).__name__}: {exc}); "
                "regenerate it with generate_dataset or restore a copy"
            ) from None
        if not isinstance(archive, np.lib.npyio.NpzFile):
            raise DatasetError(f"dataset file {name!r} is a single numpy array, not an octoolbox dataset (.npz written by CostateDataset.save)")
        try:
            with archive:
                if "metadata" not in archive.files:
                    raise DatasetError(
                        f"dataset file {name!r} has no 'metadata' entry: it is not an octoolbox dataset "
                        "(write one with CostateDataset.save)"
                    )
                meta = json.loads(str(archive["metadata"][()]))
                if not isinstance(meta, dict) or meta.get("format") != _FORMAT:
                    raise DatasetError(f"dataset file {name!r} is not an octoolbox dataset (format {meta.get('format') if isinstance(meta, dict) else None!r})")
                version = meta.get("format_version")
                if version != FORMAT_VERSION:
                    written_by = (meta.get("versions") or {}).get("octoolbox")
                    raise DatasetError(
                        f"dataset file {name!r} has format version {version!r}, this octoolbox reads version "
                        f"{FORMAT_VERSION}; regenerate the dataset, or load it with the octoolbox that wrote it "
                        f"(version {written_by})"
                    )
                fields = ("x0", "t", "x", "lam", "index", "status", "iterations", "solve_time", "cost")
                missing = [f for f in fields if f not in archive.files]
                if missing:
                    raise DatasetError(f"dataset file {name!r} lacks the entries {missing}; it is damaged, regenerate it")
                arrays = {f: archive[f] for f in fields}
        except DatasetError:
            raise
        except (zipfile.BadZipFile, EOFError, ValueError, OSError, KeyError, zlib.error, UnicodeDecodeError) as exc:
            raise DatasetError(
                f"dataset file {name!r} is truncated or corrupted ({type(exc).__name__}: {exc}); "
                "regenerate it with generate_dataset or restore a copy"
            ) from None
        failures = meta.pop("failures", [])
        problem_name = meta.pop("problem_name", "")
        fingerprint = meta.pop("fingerprint", "")
        try:
            dataset = cls(
                **arrays,
                failures=[SolveFailure(**{**f, "x0": tuple(f["x0"])}) for f in failures],
                problem_name=problem_name, fingerprint=fingerprint, metadata=meta,
            )
        except (DatasetError, TypeError, KeyError) as exc:
            raise DatasetError(f"dataset file {name!r} holds inconsistent data: {exc}; regenerate it") from None
        if problem is not None:
            dataset.check_problem(problem, source=name)
        return dataset


# ------------------------------------------------------------ problem <-> picklable spec
def _problem_to_spec(problem: ControlAffineProblem) -> dict:
    """A picklable description of ``problem``: the dynamics as a serialized CasADi Function
    (a string) and the numeric data as arrays. Rebuild with :func:`_problem_from_spec`."""
    fun = ca.Function("xdot", [problem.x, problem.u], [problem.xdot])
    return {
        "spec_version": _SPEC_VERSION,
        "name": problem.name,
        "nx": problem.nx,
        "nu": problem.nu,
        "xdot": fun.serialize(),
        **{k: np.array(getattr(problem, k)) for k in ("Q", "R", "u_min", "u_max", "x_target", "u_target")},
        "T": problem.T,
        "dt": problem.dt,
        "fingerprint": problem.fingerprint,
    }


def _problem_from_spec(spec: dict) -> ControlAffineProblem:
    """The problem described by ``spec``, on fresh symbols; its fingerprint is checked."""
    if spec.get("spec_version") != _SPEC_VERSION:
        raise RuntimeError(f"problem spec version {spec.get('spec_version')!r} is not {_SPEC_VERSION}: mixed octoolbox versions")
    fun = ca.Function.deserialize(spec["xdot"])
    x = ca.SX.sym("x", spec["nx"])
    u = ca.SX.sym("u", spec["nu"])
    problem = ControlAffineProblem(
        x, u, fun(x, u),
        **{k: spec[k] for k in ("Q", "R", "u_min", "u_max", "x_target", "u_target", "T", "dt", "name")},
    )
    if problem.fingerprint != spec["fingerprint"]:
        raise RuntimeError(
            f"problem {spec['name']!r} rebuilt in a worker has fingerprint {problem.fingerprint[:16]}..., expected "
            f"{spec['fingerprint'][:16]}...: the worker's casadi ({ca.__version__}) or numpy differs from the "
            "client's; install the same versions on every worker"
        )
    return problem


_PROBLEM_CACHE: dict[tuple[str, str], ControlAffineProblem] = {}
_PROBLEM_CACHE_SIZE = 8


def _cached_problem(spec: dict) -> ControlAffineProblem:
    """Per-process cache: a worker builds each problem (and its CasADi functions) once."""
    key = (spec["fingerprint"], spec["name"])
    problem = _PROBLEM_CACHE.get(key)
    if problem is None:
        problem = _problem_from_spec(spec)
        while len(_PROBLEM_CACHE) >= _PROBLEM_CACHE_SIZE:
            _PROBLEM_CACHE.pop(next(iter(_PROBLEM_CACHE)))
        _PROBLEM_CACHE[key] = problem
    return problem


def _solve_chunk(spec: dict, x0s: np.ndarray, options: dict) -> dict:
    """Solve the TPBVP from each row of ``x0s``; the unit of work sent to an executor.

    Returns arrays over the chunk: ``success``, ``status``, ``iterations``, ``solve_time``,
    ``cost``, ``message`` and ``x``, ``lam`` of shape (c, N, nx) (NaN for failed rows).
    """
    problem = _cached_problem(spec)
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
def _check_x0s(problem: ControlAffineProblem, x0s) -> np.ndarray:
    try:
        arr = np.array(x0s, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"x0s: expected an array of initial states of shape (M, {problem.nx}), got {type(x0s).__name__}") from None
    if arr.ndim == 1 and problem.nx == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[1] != problem.nx or arr.shape[0] < 1:
        raise ValueError(
            f"x0s: expected shape (M, {problem.nx}) with M >= 1 (one initial state per row) for problem "
            f"{problem.name!r}, got shape {arr.shape}; build it with uniform_grid, box_grid or box_random"
        )
    bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
    if bad.size:
        raise ValueError(f"x0s: row {int(bad[0])} is not finite ({arr[bad[0]]}); give finite initial states")
    return arr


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
    return options, _jsonable(effective)


def _positive_int(value, arg: str) -> int | None:
    if value is None:
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (numbers.Integral, np.integer)) or value < 1:
        raise ValueError(f"{arg}: expected a positive integer or None, got {value!r}")
    return int(value)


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
        Default: a local process pool of ``workers`` processes.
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
    unbounded = problem.unbounded() if problem.is_bounded else problem
    x0s = _check_x0s(unbounded, x0s)
    options, effective_options = _check_solver_options(solver_options)
    workers = _positive_int(workers, "workers")
    chunksize = _positive_int(chunksize, "chunksize")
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

    spec = _problem_to_spec(unbounded)
    _cached_problem(spec)  # fail here, not in a worker, if the spec does not rebuild

    store = None
    parts: list[tuple[np.ndarray, dict]] = []  # (rows of x0s, chunk result), in any order
    if checkpoint is not None:
        from .checkpoint import Checkpoint

        key = {
            "problem_name": problem.name,
            "fingerprint": unbounded.fingerprint,
            "M": M,
            "x0s_sha256": hashlib.sha256(np.ascontiguousarray(x0s).tobytes()).hexdigest(),
            "solver_options": effective_options,
        }
        store = Checkpoint(checkpoint, key, n_points=unbounded.N + 1, nx=unbounded.nx)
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
                finish(rows, _solve_chunk(spec, x0s[rows], options))
        elif chunks:
            futures = {run_executor.submit(_solve_chunk, spec, x0s[rows], options): rows for rows in chunks}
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
        "fingerprint": unbounded.fingerprint,
        "source_fingerprint": problem.fingerprint,
        "T": unbounded.T,
        "dt": unbounded.dt,
        "N": unbounded.N + 1,
        "nx": unbounded.nx,
        "nu": unbounded.nu,
        "solver": "solve_indirect (unconstrained TPBVP)",
        "solver_options": effective_options,
        "versions": _package_versions(),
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
        x0=x0s[ok], t=unbounded.t_grid, x=merged["x"][ok], lam=merged["lam"][ok],
        index=np.flatnonzero(ok), status=merged["status"][ok], iterations=merged["iterations"][ok],
        solve_time=merged["solve_time"][ok], cost=merged["cost"][ok], failures=failures,
        problem_name=problem.name, fingerprint=unbounded.fingerprint, metadata=meta,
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
