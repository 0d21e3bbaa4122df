"""Every exception octoolbox raises on purpose lives here.

Problem-declaration errors subclass :class:`ValueError`; solver failures the
caller asked to be raised subclass :class:`RuntimeError`. Each message names
the argument, the expected and the actual value or shape, and the fix.
"""

from __future__ import annotations


class OctoolboxError(Exception):
    """Base class of all octoolbox exceptions."""


class ProblemDefinitionError(OctoolboxError, ValueError):
    """A :class:`~octoolbox.ControlAffineProblem` was declared with bad input."""


class ShapeError(ProblemDefinitionError):
    """An argument has the wrong shape."""


class NotAffineError(ProblemDefinitionError):
    """The dynamics are not affine in the input ``u``."""


class FreeSymbolError(ProblemDefinitionError):
    """The dynamics depend on a symbol that is neither ``x`` nor ``u``."""


class NotSymmetricError(ProblemDefinitionError):
    """A weight matrix is not symmetric."""


class NotDefiniteError(ProblemDefinitionError):
    """``Q`` is not positive semi-definite or ``R`` is not positive definite."""


class NonFiniteError(ProblemDefinitionError):
    """NaN or infinity where a finite number is required."""


class BoundsError(ProblemDefinitionError):
    """Input bounds are inconsistent (``u_min > u_max``) or exclude the target input."""


class NotEquilibriumError(ProblemDefinitionError):
    """``(x_target, u_target)`` is not an equilibrium of the dynamics."""


class UnsupportedProblemError(OctoolboxError, ValueError):
    """The problem is valid but the requested method does not apply to it."""


class SolverError(OctoolboxError, RuntimeError):
    """A solve failed and the caller asked for an exception (``raise_on_failure=True``)."""

    def __init__(self, message: str, result=None):
        super().__init__(message)
        self.result = result


class ProblemNotFoundError(OctoolboxError, LookupError):
    """``load_problem`` got a name or path that names no problem."""


class ArtifactError(OctoolboxError, ValueError):
    """A saved dataset or model cannot be read: missing, truncated, corrupted, or another format version."""


class ModelMismatchError(ArtifactError):
    """A saved model or dataset belongs to another problem (its fingerprint differs)."""


class DatasetError(ArtifactError):
    """A dataset file is missing, truncated, corrupted, of another format version or made
    for another problem, or dataset arrays are inconsistent (a ``ValueError``). The message
    names the file."""


class DatasetMismatchError(DatasetError, ModelMismatchError):
    """A dataset was made for another problem (its fingerprint differs)."""
