"""The training set: :class:`CostateDataset`, its ``.npz`` file format and its errors.

A dataset holds optimal state and co-state trajectories on a uniform grid, one per initial
state, made by :func:`~octoolbox.generate_dataset`. :meth:`CostateDataset.save` writes one
``.npz`` archive (arrays plus JSON metadata with a format version, the problem fingerprint
and package versions) atomically; :meth:`CostateDataset.load` refuses a missing, truncated,
corrupted or other-version file, or one made for another problem, naming the file.
"""

from __future__ import annotations

import dataclasses
import json
import os
import zipfile
import zlib
from dataclasses import KW_ONLY, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..exceptions import ArtifactError, DatasetError, DatasetMismatchError
from ..io import atomic_path, plain
from ..problem import ControlAffineProblem
from ..serialize import problem_from_spec
from ..validation import is_integer
from .neighbours import HORIZON_WARN_RATE, DistanceTable, distance_table

__all__ = ["CostateDataset", "DatasetError", "DatasetMismatchError", "FORMAT_VERSION", "SolveFailure"]

#: Version of the ``.npz`` layout written by :meth:`CostateDataset.save`. Bump it when the
#: layout changes; :meth:`CostateDataset.load` refuses other versions.
FORMAT_VERSION = 1
_FORMAT = "octoolbox.CostateDataset"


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
    tail_rate : ndarray, shape (M,)
        The horizon check of each trajectory: its running-cost rate at ``T`` relative to
        ``t = 0`` (see :attr:`~octoolbox.Trajectory.tail_rate`; NaN where unknown, e.g. in
        files written before it was stored). Above 1e-3, ``T`` does not stand in for an
        infinite horizon there.
    failures : tuple of SolveFailure
        The initial states that were left out, with their messages.
    problem_name : str
    fingerprint : str
        :attr:`ControlAffineProblem.fingerprint` of the *unbounded* problem whose TPBVP was
        solved (the same data serve the bounded variants).
    metadata : dict
        Grid, solver options, package versions, format version, creation time and the run's
        statistics; JSON-serialisable.
    problem : ControlAffineProblem, optional
        The problem the data were generated for, as given to :func:`generate_dataset`
        (input bounds included). Stored in the file as plain data (see
        :mod:`octoolbox.serialize`) and rebuilt by :meth:`load`, so a dataset of a problem
        declared in a user's script carries it along.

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
    tail_rate: np.ndarray | None = None
    failures: Sequence[SolveFailure] = ()
    problem_name: str = ""
    fingerprint: str = ""
    metadata: dict = field(default_factory=dict)
    problem: ControlAffineProblem | None = None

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
            "tail_rate": (np.full(M, np.nan), float),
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
        if self.problem is not None:
            if not isinstance(self.problem, ControlAffineProblem):
                raise DatasetError(f"problem: expected a ControlAffineProblem or None, got {type(self.problem).__name__}")
            if self.fingerprint and not self.problem.matches(self.fingerprint):
                raise DatasetMismatchError(
                    f"problem: {self.problem.name!r} (fingerprint {self.problem.fingerprint[:16]}..., without bounds "
                    f"{self.problem.unbounded_fingerprint[:16]}...) is not the problem these data were made for "
                    f"(fingerprint {self.fingerprint[:16]}...); give the problem the data were generated for"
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

    @property
    def constrained(self) -> bool:
        """Whether the trajectories solve the bounded problem's TPBVP (``generate_dataset(...,
        constrained=True)``) rather than the unconstrained one (the paper's data)."""
        return bool(self.metadata.get("constrained", False))

    @property
    def sampled(self) -> bool:
        """Whether the trajectories solve the *sampled* problem (``generate_dataset(...,
        sampled=True)``): ``lam`` then holds the discrete co-states ``p_k = dV_k/dx(x_k)`` of
        the zero-order-hold problem on the ``dt`` grid (``p_K = S (x_K - x_t)``), not the continuous
        ``lambda(t_k)``, and a CoNN trained on them is for the sampled box-QP controller."""
        return bool(self.metadata.get("sampled", False))

    @property
    def substeps(self) -> int | None:
        """RK4 steps per sample of a sampled dataset's step (None for continuous data)."""
        if not self.sampled:
            return None
        return int((self.metadata.get("solver_options") or {}).get("substeps", 10))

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
            box = " x ".join(f"[{a:.4g}, {b:.4g}]" for a, b in zip(lo, hi))
            lines.append(f"  x0 in {box}")
            st = self.solve_time[np.isfinite(self.solve_time)]
            if st.size:
                lines.append(
                    f"  solve time: total {st.sum():.3g} s, median {np.median(st):.3g} s, max {st.max():.3g} s; "
                    f"iterations: median {np.median(self.iterations):g}, max {self.iterations.max()}"
                )
        tail = self.tail_rate[np.isfinite(self.tail_rate)]
        if tail.size:
            lines.append(f"  tail rate at T: max {tail.max():.3g}, {int(np.sum(tail > HORIZON_WARN_RATE))} above "
                         f"{HORIZON_WARN_RATE:g} (those do not settle within T)")
        for failure in self.failures[:5]:
            lines.append(f"  failed: x0 = {list(failure.x0)} (index {failure.index}): {failure.message}")
        if len(self.failures) > 5:
            lines.append(f"  ... and {len(self.failures) - 5} more (see .failures)")
        if self.fingerprint:
            lines.append(f"  problem fingerprint {self.fingerprint[:16]}...")
        return "\n".join(lines)

    def by_distance(self, bins: int = 5, *, target=None) -> DistanceTable:
        """Success rate, median solve time and count against the distance from the target.

        Every initial state of the run counts, the failures (:attr:`failures`) included; the
        states are split into ``bins`` quantile bins of ``|x0 - target|`` (fewer when
        distances repeat).

        Parameters
        ----------
        bins : int, default 5
        target : array_like, shape (nx,), optional
            Default: the problem's ``x_target`` (the dataset must carry its problem).

        Returns
        -------
        DistanceTable
            A list of dict rows (``low``, ``high``, ``count``, ``solved``, ``failed``,
            ``success_rate``, ``median_solve_time``); ``print()`` shows it as a table. The
            counts add up to ``len(self) + len(self.failures)``.

        Raises
        ------
        ValueError
            ``bins`` is not a positive integer; no ``target`` and no problem; a ``target`` of
            the wrong shape.
        """
        if not is_integer(bins) or bins < 1:
            raise ValueError(f"bins: expected a positive integer (the number of distance bins), got {bins!r}; "
                             "pass e.g. bins=5")
        if target is None:
            if self.problem is None:
                raise ValueError("target: this dataset carries no problem, so its target is unknown; pass "
                                 "target=problem.x_target")
            target = self.problem.x_target
        target = np.asarray(target, dtype=float).reshape(-1)
        if target.shape != (self.nx,):
            raise ValueError(f"target: expected {self.nx} entries (one per state), got shape {target.shape}; "
                             "pass the problem's x_target")
        x0 = np.vstack([self.x0, np.array([f.x0 for f in self.failures], dtype=float).reshape(-1, self.nx)])
        times = np.concatenate([self.solve_time, [f.solve_time for f in self.failures]])
        solved = np.r_[np.ones(len(self), bool), np.zeros(len(self.failures), bool)]
        return distance_table(np.linalg.norm(x0 - target, axis=1), solved, times, int(bins))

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
            tail_rate=self.tail_rate[idx],
        )

    def merge(self, other: "CostateDataset") -> "CostateDataset":
        """This dataset's trajectories followed by ``other``'s: the same problem (fingerprint),
        grid and kind of data (constrained, sampled) are required; ``index`` of ``other``'s rows
        is shifted past this dataset's ``x0s`` (solved and failed), failures are kept, the
        metadata are this dataset's.

        Raises
        ------
        DatasetMismatchError
            Another problem, grid or kind of data.
        """
        if not isinstance(other, CostateDataset):
            raise TypeError(f"other: expected a CostateDataset, got {type(other).__name__}")
        mine, theirs = (self.fingerprint, self.t.shape, self.constrained, self.sampled), (
            other.fingerprint, other.t.shape, other.constrained, other.sampled)
        if mine != theirs or not np.allclose(self.t, other.t):
            raise DatasetMismatchError(
                f"other: (fingerprint, grid, constrained, sampled) = ({other.fingerprint[:12]}, {other.t.shape}, "
                f"{other.constrained}, {other.sampled}) differ from this dataset's ({self.fingerprint[:12]}, "
                f"{self.t.shape}, {self.constrained}, {self.sampled}); merge data of one problem and kind only"
            )
        shift = len(self) + len(self.failures)
        arrays = {k: np.concatenate([getattr(self, k), getattr(other, k)])
                  for k in ("x0", "x", "lam", "status", "iterations", "solve_time", "cost", "tail_rate")}
        return dataclasses.replace(self, index=np.concatenate([self.index, other.index + shift]),
                                   failures=tuple(self.failures) + tuple(other.failures), **arrays)

    def check_problem(self, problem: ControlAffineProblem, *, source: str | os.PathLike | None = None) -> None:
        """Raise :class:`DatasetMismatchError` unless this data was made for ``problem``.

        Unconstrained data (the default) carry the unbounded problem's fingerprint and match
        the bounded and unbounded variants of their problem alike; constrained data
        (:attr:`constrained`) match only the bounds they were solved with
        (:meth:`ControlAffineProblem.matches`).
        """
        if not isinstance(problem, ControlAffineProblem):
            raise TypeError(f"problem: expected a ControlAffineProblem, got {type(problem).__name__}")
        expected = problem.fingerprint if self.constrained else problem.unbounded_fingerprint
        if not problem.matches(self.fingerprint):
            where = f"dataset file {str(source)!r}" if source is not None else "this dataset"
            raise DatasetMismatchError(
                f"{where} was made for problem {self.problem_name!r} (fingerprint {self.fingerprint[:16]}...), "
                f"not for the given problem {problem.name!r} (fingerprint {expected[:16]}...): the dynamics, "
                "weights, targets or grid differ; generate a dataset for this problem or load the matching file"
            )

    # ----------------------------------------------------------------- files
    def save(self, path: str | os.PathLike) -> Path:
        """Write the dataset to ``path`` (an ``.npz`` archive) atomically.

        The archive holds the arrays and a JSON ``metadata`` entry (format and format
        version, problem name and fingerprint, grid, solver options, package versions,
        failures). ``tail_rate`` is an optional entry of format version 1: :meth:`load` gives
        NaN for files written without it. It is written to a temporary file in the same
        folder and renamed over ``path``, so a crash never leaves a half-written dataset under
        ``path``.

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
        if path.is_dir():
            raise DatasetError(f"{str(path)!r} is a folder; give a file path such as {str(path / 'dataset.npz')!r}")
        meta = {
            **plain(self.metadata),
            "format": _FORMAT,
            "format_version": FORMAT_VERSION,
            "problem_name": self.problem_name,
            "fingerprint": self.fingerprint,
            "failures": [plain(dataclasses.asdict(f)) for f in self.failures],
            "problem": None if self.problem is None else self.problem.to_spec(),
        }
        arrays = {
            "x0": self.x0, "t": self.t, "x": self.x, "lam": self.lam, "index": self.index, "status": self.status,
            "iterations": self.iterations, "solve_time": self.solve_time, "cost": self.cost,
            "tail_rate": self.tail_rate, "metadata": np.array(json.dumps(meta)),
        }
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)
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
                if "tail_rate" in archive.files:  # optional: files written before it have NaN
                    arrays["tail_rate"] = archive["tail_rate"]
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
        spec = meta.pop("problem", None)
        try:
            stored = None if spec is None else problem_from_spec(spec, source=f"dataset file {name!r}")
        except ArtifactError as exc:
            raise DatasetError(str(exc)) from None
        try:
            dataset = cls(
                **arrays,
                failures=[SolveFailure(**{**f, "x0": tuple(f["x0"])}) for f in failures],
                problem_name=problem_name, fingerprint=fingerprint, metadata=meta, problem=stored,
            )
        except DatasetMismatchError as exc:
            raise DatasetError(f"dataset file {name!r} holds inconsistent data: {exc}; regenerate it") from None
        except (DatasetError, TypeError, KeyError) as exc:
            raise DatasetError(f"dataset file {name!r} holds inconsistent data: {exc}; regenerate it") from None
        if problem is not None:
            dataset.check_problem(problem, source=name)  # DatasetMismatchError
        return dataset
