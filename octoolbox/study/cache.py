"""The study's expensive references, kept on disk: expert closed loops, sampled-data limits
and direct-collocation solutions.

None of them depends on the trained networks, so a study run again (another network, more
epochs, a changed target) reuses them. An entry is keyed by the SHA-256 of the task (kind,
initial state, bounded, disturbed), the closed-loop duration, the fingerprint of the problem
it was solved on and the octoolbox version, so a changed problem, grid or octoolbox never
reads a stale entry. Only successful results are stored; a failed expert is solved again.

An entry is one ``.npz`` file (arrays, plus a JSON entry for the scalar fields), written
atomically and read with ``allow_pickle=False``: reading the cache cannot run code. An
unreadable entry is ignored and recomputed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import zipfile
from pathlib import Path

import numpy as np

from ..io import atomic_path, plain

__all__ = ["ReferenceCache"]

_FORMAT = "octoolbox.study.reference/1"


class ReferenceCache:
    """A folder of cached references (see the module docstring).

    Parameters
    ----------
    folder : path
        Created when the first entry is written.
    problems : dict
        ``False`` / ``True`` -> the unbounded / bounded problem the tasks are solved on.
    T : float or None
        The closed-loop duration of the study's runs.
    """

    def __init__(self, folder, problems: dict, T):
        import octoolbox

        self.folder = Path(folder)
        self.version = octoolbox.__version__
        self.fingerprints = {k: (p.fingerprint if p is not None else None) for k, p in problems.items()}
        self.T = T

    def _path(self, task: tuple) -> Path:
        bounded = bool(task[2]) if len(task) > 2 else True  # a "direct" task is solved on the bounded problem
        key = {"task": plain(list(task)), "T": self.T, "fingerprint": self.fingerprints[bounded],
               "octoolbox": self.version, "format": _FORMAT}
        digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:32]
        return self.folder / f"{task[0]}-{digest}.npz"

    def get(self, task: tuple):
        """The cached result of ``task``, or None."""
        path = self._path(task)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as npz:
                meta = json.loads(str(npz["meta"][()]))
                if meta.get("format") != _FORMAT:
                    return None
                arrays = {k: npz[k] for k in npz.files if k != "meta"}
        except (zipfile.BadZipFile, EOFError, ValueError, OSError, KeyError):
            return None
        from ..simulate import ClosedLoop
        from ..solvers import SampledDataOptimum
        from ..trajectory import Trajectory

        types = {"ClosedLoop": ClosedLoop, "SampledDataOptimum": SampledDataOptimum, "Trajectory": Trajectory}
        cls = types.get(meta.get("type"))
        if cls is None:
            return None
        try:
            result = cls(**arrays, **meta["scalars"])
        except TypeError:
            return None
        return result

    def put(self, task: tuple, result) -> None:
        """Store a successful ``result`` (a ClosedLoop, SampledDataOptimum or Trajectory)."""
        if not getattr(result, "success", False) or not dataclasses.is_dataclass(result):
            return
        arrays, scalars = {}, {}
        for f in dataclasses.fields(result):
            value = getattr(result, f.name)
            if isinstance(value, np.ndarray):
                arrays[f.name] = value
            elif f.name == "interpolant":
                continue  # a callable: rebuilt as linear interpolation on the mesh
            else:
                scalars[f.name] = plain(value)
        meta = {"format": _FORMAT, "type": type(result).__name__, "scalars": scalars}
        self.folder.mkdir(parents=True, exist_ok=True)
        with atomic_path(self._path(task)) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, meta=np.array(json.dumps(meta)), **arrays)
