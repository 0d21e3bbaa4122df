"""LQR at the target: the Riccati solution used as a reference and as the indirect solver's start."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from .exceptions import UnsupportedProblemError

__all__ = ["LQR", "lqr"]


@dataclass(frozen=True)
class LQR:
    """Infinite-horizon LQR of the problem linearised at ``(x_target, u_target)``.

    Attributes
    ----------
    P : ndarray, shape (nx, nx)
        Solution of ``A'P + PA - P B R^-1 B'P + Q = 0``; the value is ``1/2 dx'P dx`` and
        the co-state ``lam = P dx`` with ``dx = x - x_target``.
    K : ndarray, shape (nu, nx)
        Gain ``R^-1 B'P``; the LQR law is ``u = u_target - K (x - x_target)``.
    A, B : ndarray
        The linearisation.
    """

    P: np.ndarray
    K: np.ndarray
    A: np.ndarray
    B: np.ndarray
    x_target: np.ndarray
    u_target: np.ndarray

    @property
    def A_cl(self) -> np.ndarray:
        """Closed-loop matrix ``A - B K``."""
        return self.A - self.B @ self.K

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """The LQR law ``u = u_target - K (x - x_target)``; x shape (nx,) -> u shape (nu,)."""
        return self.u_target - self.K @ (np.asarray(x, dtype=float) - self.x_target)

    def linear_closed_loop(self, x0: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """State and co-state of the *linearised* closed loop from ``x0`` at times ``t``.

        Returns ``x`` and ``lam``, each of shape (len(t), nx). Used as the indirect solver's
        initial guess (the nonlinear closed loop under the LQR law may diverge).
        """
        t = np.asarray(t, dtype=float)
        dx = np.empty((t.size, self.P.shape[0]))
        dx[0] = np.asarray(x0, dtype=float) - self.x_target
        steps = np.diff(t)
        uniform = steps.size > 0 and np.allclose(steps, steps[0], rtol=1e-12, atol=0.0)
        phi = scipy.linalg.expm(self.A_cl * steps[0]) if uniform else None
        for k in range(1, t.size):
            step = phi if uniform else scipy.linalg.expm(self.A_cl * steps[k - 1])
            dx[k] = step @ dx[k - 1]
        return dx + self.x_target, dx @ self.P.T


def lqr(problem) -> LQR:
    """LQR at the target of ``problem`` (solved once per problem, then cached).

    Raises
    ------
    UnsupportedProblemError
        If the Riccati equation has no stabilising solution (the linearisation is not
        stabilisable, or not detectable through ``Q``).
    """
    return _lqr_cached(problem)


@functools.lru_cache(maxsize=128)
def _lqr_cached(problem) -> LQR:
    pmp = problem.pmp
    A, B = pmp.A, pmp.B
    try:
        P = scipy.linalg.solve_continuous_are(A, B, problem.Q, problem.R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise UnsupportedProblemError(
            f"problem {problem.name!r}: the Riccati equation at the target has no stabilising "
            f"solution ({exc}); the linearisation (A, B) must be stabilisable and (Q, A) detectable"
        ) from None
    P = 0.5 * (P + P.T)
    K = np.linalg.solve(problem.R, B.T @ P)
    return LQR(P=P, K=K, A=A, B=B, x_target=problem.x_target, u_target=problem.u_target)
