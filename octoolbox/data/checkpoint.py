"""Checkpoints of :func:`~octoolbox.generate_dataset`: finished chunks on disk, for resuming.

A checkpoint is a folder holding ``checkpoint.json`` (what the run is: problem fingerprint,
initial states, solver options) and one ``part-*.npz`` per finished chunk, each written
atomically, so a run killed at any moment leaves only whole parts. A run started again with
the same arguments reads the parts and solves only the initial states they lack; a folder
made for other arguments is refused, never mixed in. One run at a time per folder.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import zipfile
from pathlib import Path

import numpy as np

from ..exceptions import DatasetError
from ..io import atomic_path, atomic_write_text

__all__: list[str] = []

_FORMAT = "octoolbox.DatasetCheckpoint"
_FORMAT_VERSION = 1
_MANIFEST = "checkpoint.json"
_PART_FIELDS = ("rows", "success", "status", "iterations", "solve_time", "cost", "message", "x", "lam")


class Checkpoint:
    """The checkpoint folder of one dataset run (see the module docstring).

    Parameters
    ----------
    folder : path
        Created if missing.
    key : dict
        JSON-serialisable description of the run; a folder with another key is refused.
    n_points, nx : int
        Expected trajectory shape, to validate parts.
    """

    def __init__(self, folder: str | os.PathLike, key: dict, *, n_points: int, nx: int):
        self.folder = Path(folder)
        self.key = json.loads(json.dumps(key))
        self.n_points, self.nx = n_points, nx
        name = str(self.folder)
        manifest = self.folder / _MANIFEST
        if self.folder.exists() and not self.folder.is_dir():
            raise DatasetError(f"checkpoint {name!r} is a file, expected a folder; give a folder path")
        if manifest.is_file():
            try:
                stored = json.loads(manifest.read_text())
            except (OSError, ValueError) as exc:
                raise DatasetError(f"checkpoint {name!r}: {_MANIFEST} is unreadable ({exc}); delete the folder to start over") from None
            if stored.get("format") != _FORMAT or stored.get("format_version") != _FORMAT_VERSION:
                raise DatasetError(
                    f"checkpoint {name!r} has format {stored.get('format')!r} version {stored.get('format_version')!r}, "
                    f"expected {_FORMAT!r} version {_FORMAT_VERSION}; delete the folder to start over"
                )
            old = stored.get("key", {})
            differ = sorted(k for k in set(old) | set(self.key) if old.get(k) != self.key.get(k))
            if differ:
                raise DatasetError(
                    f"checkpoint {name!r} was made for other arguments (they differ in {', '.join(differ)}; "
                    f"it is for problem {old.get('problem_name')!r}); use another folder, or delete this one to "
                    "start over"
                )
        else:
            if self.folder.is_dir() and any(self.folder.iterdir()):
                raise DatasetError(
                    f"checkpoint {name!r} is a non-empty folder without {_MANIFEST}: not a dataset checkpoint; "
                    "give a new or empty folder"
                )
            self.folder.mkdir(parents=True, exist_ok=True)
            text = json.dumps({"format": _FORMAT, "format_version": _FORMAT_VERSION, "key": self.key}, indent=1)
            atomic_write_text(manifest, text)
        for stale in self.folder.glob(".part-*.tmp"):  # left by a killed run
            with contextlib.suppress(OSError):
                stale.unlink()

    def load(self) -> list[tuple[np.ndarray, dict]]:
        """Every readable part as ``(rows, chunk result)``, each row once."""
        parts, seen = [], set()
        for path in sorted(self.folder.glob("part-*.npz")):
            part = self._read(path)
            if part is None:
                continue  # unreadable: its rows are simply solved again
            rows, result = part
            keep = np.array([int(r) not in seen for r in rows], dtype=bool)
            if not keep.any():
                continue
            seen.update(int(r) for r in rows[keep])
            if not keep.all():
                result = {k: (np.asarray(v)[keep] if k != "message" else [m for m, f in zip(v, keep) if f]) for k, v in result.items()}
                rows = rows[keep]
            parts.append((rows, result))
        return parts

    def _read(self, path: Path):
        try:
            with np.load(path, allow_pickle=False) as npz:
                if not set(_PART_FIELDS) <= set(npz.files):
                    return None
                data = {k: npz[k] for k in _PART_FIELDS}
        except (zipfile.BadZipFile, EOFError, ValueError, OSError, KeyError):
            return None
        c = data["rows"].size
        if data["x"].shape != (c, self.n_points, self.nx) or data["lam"].shape != data["x"].shape:
            return None
        if any(data[k].shape != (c,) for k in _PART_FIELDS if k not in ("x", "lam")):
            return None
        if c and (data["rows"].min() < 0 or data["rows"].max() >= self.key["M"]):
            return None
        rows = data.pop("rows").astype(int)
        data["message"] = [str(m) for m in data["message"]]
        data["success"] = data["success"].astype(bool)
        return rows, data

    def write(self, rows: np.ndarray, result: dict) -> None:
        """Store one finished chunk atomically."""
        arrays = {k: v for k, v in result.items() if k != "message"}
        arrays["message"] = np.array(result["message"], dtype=str)
        arrays["rows"] = np.asarray(rows, dtype=int)
        with atomic_path(self.folder / f"part-{int(rows[0]):07d}-{secrets.token_hex(3)}.npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)
