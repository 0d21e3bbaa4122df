"""Loading declared problems and their studies by name (from ``problems/``) or from a user's file."""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import pkgutil
from pathlib import Path

from .exceptions import ProblemNotFoundError
from .problem import ControlAffineProblem

__all__ = ["list_problems", "list_studies", "load_problem", "load_study"]

_PACKAGE = "octoolbox.problems"


def list_problems() -> list[str]:
    """Names of the problems shipped in octoolbox's problem library."""
    package = importlib.import_module(_PACKAGE)
    return sorted(m.name for m in pkgutil.iter_modules(package.__path__) if not m.name.startswith("_"))


def _module_from_file(path: Path):
    spec = importlib.util.spec_from_file_location(f"octoolbox_user_problem_{path.stem}", path)
    if spec is None or spec.loader is None:
        raise ProblemNotFoundError(f"problem: cannot import {str(path)!r} as a Python file; give a .py file")
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except SyntaxError as exc:  # not Python at all: a bad file, not a bug to trace
        raise ProblemNotFoundError(
            f"problem: file {str(path)!r} is not valid Python ({exc.msg}, line {exc.lineno}); give a .py file "
            "that defines make_problem"
        ) from None
    return module


def _module(name_or_path: str | Path):
    """The module of a library name or of a ``.py`` file, and how to name it in messages."""
    text = str(name_or_path)
    if text.endswith(".py") or "/" in text or "\\" in text:
        path = Path(text)
        if not path.is_file():
            raise ProblemNotFoundError(f"problem: file {text!r} does not exist; give the path of a .py file or a library name")
        return _module_from_file(path), f"file {text!r}"
    if text not in list_problems():
        raise ProblemNotFoundError(
            f"problem: no problem named {text!r} in the library; available: {', '.join(list_problems())} "
            "(or give the path of a .py file that defines make_problem)"
        )
    return importlib.import_module(f"{_PACKAGE}.{text}"), f"library problem {text!r}"


def _check_options(caller: str, factory, origin: str, options: dict) -> None:
    """TypeError naming the options that ``factory`` (``make_problem``, ``make_study``) does not take."""
    accepted = inspect.signature(factory).parameters
    unknown = [k for k in options if k not in accepted and not any(p.kind is p.VAR_KEYWORD for p in accepted.values())]
    if unknown:
        raise TypeError(
            f"{caller}: {origin} does not take option(s) {unknown}; {factory.__name__} accepts {list(accepted)}"
        )


def load_problem(name_or_path: str | Path, **options) -> ControlAffineProblem:
    """Build a problem from the library by name, or from a Python file.

    Parameters
    ----------
    name_or_path : str or Path
        A library name such as ``"paper_1d"`` (see :func:`list_problems`), or the path of a
        ``.py`` file that defines ``make_problem(**options) -> ControlAffineProblem``.
    **options
        Passed to ``make_problem``, e.g. ``constrained=True``.

    Raises
    ------
    ProblemNotFoundError
        Unknown name, missing file, a file that is not valid Python, or a file without
        ``make_problem``.
    TypeError
        ``make_problem`` does not accept the given options, or returns something else.
    """
    module, origin = _module(name_or_path)
    factory = getattr(module, "make_problem", None)
    if not callable(factory):
        raise ProblemNotFoundError(f"problem: {origin} defines no function make_problem(); add one that returns a ControlAffineProblem")
    _check_options("load_problem", factory, origin, options)
    problem = factory(**options)
    if not isinstance(problem, ControlAffineProblem):
        raise TypeError(f"load_problem: make_problem() of {origin} returned {type(problem).__name__}, expected a ControlAffineProblem")
    return problem


def list_studies() -> list[str]:
    """Names of the library problems that declare a study (``make_study``), for ``octoolbox reproduce``."""
    return [name for name in list_problems()
            if callable(getattr(importlib.import_module(f"{_PACKAGE}.{name}"), "make_study", None))]


def load_study(name_or_path: str | Path, **options):
    """The study declared next to a problem: ``make_study()`` of a library module or a ``.py`` file.

    The study's problem is ``make_problem()`` of the same module (:func:`load_problem` with
    the same argument).

    Parameters
    ----------
    name_or_path : str or Path
        A library name (see :func:`list_studies`) or the path of a ``.py`` file that defines
        ``make_problem()`` and ``make_study() -> octoolbox.Study``.
    **options
        Keyword arguments of ``make_study`` (e.g. ``load_study("cartpole", departures=400)``;
        ``octoolbox reproduce NAME --option KEY=VALUE``).

    Returns
    -------
    Study

    Raises
    ------
    ProblemNotFoundError
        Unknown name, missing or invalid file, or a module without ``make_study``.
    TypeError
        ``make_study()`` returns something other than a :class:`~octoolbox.Study`.
    """
    from .study.spec import Study

    module, origin = _module(name_or_path)
    factory = getattr(module, "make_study", None)
    if not callable(factory):
        raise ProblemNotFoundError(
            f"study: {origin} defines no function make_study(); add one that returns an octoolbox.Study next to "
            f"make_problem (as problems/paper_1d.py does), or pick a problem with a study: {', '.join(list_studies())}"
        )
    _check_options("load_study", factory, origin, options)
    study = factory(**options)
    if not isinstance(study, Study):
        raise TypeError(f"load_study: make_study() of {origin} returned {type(study).__name__}, expected an octoolbox.Study")
    return study
