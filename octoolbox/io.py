"""Files, in one place: plain-data conversion (for JSON and ``weights_only`` payloads),
atomic writes, and the package versions recorded in every artifact.

Every artifact octoolbox writes (datasets, checkpoints, models, exported controllers,
reports) goes through :func:`atomic_path`: the content is written to a temporary file in
the target's folder, synced, and renamed over the target, so a reader sees the old file or
the complete new one, never a partial write.
"""

from __future__ import annotations

import contextlib
import numbers
import os
import secrets
from importlib import metadata as _importlib_metadata
from pathlib import Path
from typing import Any, Iterator

import numpy as np

__all__ = ["atomic_path", "atomic_write_text", "package_versions", "plain"]

_VERSIONED_PACKAGES = ("octoolbox", "numpy", "scipy", "casadi", "torch")


def plain(value: Any) -> Any:
    """``value`` as plain Python: dicts (str keys), lists, bool, int, float, str and None.

    Tuples and arrays become lists, NumPy scalars Python numbers; anything else its
    ``repr``. The result is JSON-serialisable and loads with ``torch.load(weights_only=True)``.
    """
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return plain(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (numbers.Integral, np.integer)):
        return int(value)
    if isinstance(value, (numbers.Real, np.floating)):
        return float(value)
    if value is None or isinstance(value, str):
        return value
    return repr(value)


def package_versions() -> dict[str, str | None]:
    """Installed versions of the packages an artifact depends on (None where missing)."""
    versions: dict[str, str | None] = {}
    for name in _VERSIONED_PACKAGES:
        try:
            versions[name] = _importlib_metadata.version(name)
        except _importlib_metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def _fsync_folder(folder: Path) -> None:
    with contextlib.suppress(OSError, AttributeError):  # POSIX; harmless where unsupported
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[str]:
    """A temporary path next to ``path``; renamed over ``path`` when the block succeeds.

    Write the content to the yielded path (any writer: ``numpy.savez``, ``torch.save``,
    ``casadi.Function.save``, ``onnx.save``). On success the file is synced and renamed
    over ``path`` (and the rename synced); on any exception the temporary file is removed
    and ``path`` is left as it was.
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    tmp = folder / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    try:
        yield str(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
    _fsync_folder(folder)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_path`); returns the path."""
    with atomic_path(path) as tmp:
        with open(tmp, "w") as fh:
            fh.write(text)
    return Path(path)
