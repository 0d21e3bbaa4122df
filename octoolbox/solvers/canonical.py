r"""The canonical (state/co-state) system as ``solve_bvp`` callbacks, one per input law.

:func:`canonical_system` picks the law for a problem and a smoothing ``eps``:

* ``eps = None``: the unconstrained law :math:`u^* = u_t - R^{-1} g^\top \lambda`;
* finite bounds, diagonal ``R``: the per-input smooth clip of :math:`u^*`, an explicit
  CasADi expression (:class:`CanonicalSystem`);
* finite bounds, any positive definite ``R`` (:class:`BoxQPSystem`): the argmin of ``H``
  over the box is the solution of a box QP, continuous and piecewise smooth in
  :math:`\lambda`. Its smoothed form is the root of

  .. math:: F(u; y, \epsilon) = u - \mathrm{smoothclip}_\epsilon\big(u - D^{-1}(R u + q(y))\big) = 0,
            \qquad D = \mathrm{diag}(R),

  the projected-gradient fixed point of the QP with a smooth projection: at
  :math:`\epsilon = 0` it is exactly the QP's KKT conditions (for any positive diagonal
  scaling ``D``), and for a diagonal ``R`` it reduces to ``u = smoothclip(u*)``. Its Jacobian
  :math:`F_u = (I - S) + S D^{-1} R` (``S`` the smooth clip's slopes, in (0, 1)) is
  nonsingular everywhere, so a damped Newton iteration, vectorised over the mesh nodes,
  finds ``u`` to round-off, and the implicit function theorem gives the ODE's Jacobian:
  :math:`du/dy = -F_u^{-1} F_y`. All derivatives come from CasADi
  (``pmp.box_residual``, ``pmp.ode_u``). ``eps -> 0`` drives the law to the exact QP solution.

Every callback checks a wall-clock ``deadline`` and raises :class:`TimeLimitReached` past it.
The CasADi Functions are called through ``fast_eval.column_function`` (the plain call's
arrays, bit for bit, written straight into numpy memory).
"""

from __future__ import annotations

import time

import numpy as np

from .fast_eval import column_function

__all__ = ["BoxQPSystem", "CanonicalSystem", "TimeLimitReached", "canonical_system"]

#: Newton iterations of the box-QP law per evaluation (it converges in a few; this bounds it).
MAX_NEWTON = 60


class TimeLimitReached(Exception):
    """A callback ran past its deadline (caught by the indirect solver)."""


class CanonicalSystem:
    """solve_bvp callbacks for one problem, one explicit law (unconstrained or smoothed clip) and one eps."""

    def __init__(self, problem, eps: float | None, deadline: float = float("inf")):
        pmp = problem.pmp
        self.nx = problem.nx
        self.eps = eps
        self.deadline = deadline
        if eps is None:
            functions = pmp.ode, pmp.ode_jac, pmp.cost_rate, pmp.u_unconstrained
            self._args = ()
        else:
            functions = pmp.ode_smooth, pmp.ode_smooth_jac, pmp.cost_rate_smooth, pmp.u_smooth
            self._args = (eps,)
        self._ode, self._jac, self._rate, self._law = (column_function(f) for f in functions)

    def _check_time(self) -> None:
        if time.perf_counter() > self.deadline:
            raise TimeLimitReached

    def fun(self, t, y):
        self._check_time()
        return self._ode(y, *self._args)

    def fun_jac(self, t, y):
        self._check_time()
        n, m = y.shape
        jac = self._jac(y, *self._args)
        return jac.reshape(n, m, n).transpose(0, 2, 1)

    def rate(self, y):
        return self._rate(y, *self._args).ravel()

    def u(self, y):
        x, lam = y[: self.nx], y[self.nx :]
        return self._law(x, lam, *self._args)


def _blocks(out: np.ndarray, rows: int, m: int, cols: int) -> np.ndarray:
    """An output of ``m`` column evaluations, ``(rows, cols * m)``, as ``(m, rows, cols)``."""
    return out.reshape(rows, m, cols).transpose(1, 0, 2)


class BoxQPSystem(CanonicalSystem):
    """solve_bvp callbacks under the smoothed box-QP law (any positive definite ``R``; see the module docstring)."""

    def __init__(self, problem, eps: float, deadline: float = float("inf")):
        super().__init__(problem, eps, deadline)
        pmp = problem.pmp
        self.nu = problem.nu
        # only the outputs each callback uses: F; dF/du (Newton); dF/du, dF/dy; ydot; dydot/dy, dydot/du
        self._F, self._Fu, self._dF = (column_function(pmp.box_F), column_function(pmp.box_residual, (1,)),
                                       column_function(pmp.box_residual, (1, 2)))
        self._ydot, self._dydot = column_function(pmp.ode_u, (0,)), column_function(pmp.ode_u, (1, 2))
        self._rate_u = column_function(pmp.rate_u)
        finite = np.concatenate([problem.u_min[np.isfinite(problem.u_min)], problem.u_max[np.isfinite(problem.u_max)]])
        self._tol = 1e-12 * max(1.0, float(np.abs(finite).max(initial=0.0)))
        self._cache: tuple[bytes, np.ndarray, np.ndarray] | None = None  # (key, y, u) of the last call

    def u(self, y):
        """The smoothed box-QP input at every column of ``y``, shape (nu, m), by damped Newton.

        Started from the per-input smooth clip of ``u*`` or, column by column where its
        residual is smaller, from the last call's input (solve_bvp evaluates nearby meshes).
        """
        key = y.tobytes()
        if self._cache is not None and self._cache[0] == key:
            return self._cache[2]
        u = super().u(y)
        residual = self._F
        F = residual(y, u, self.eps)
        if self._cache is not None and self._cache[1].shape == y.shape:
            previous = self._cache[2]
            F_prev = residual(y, previous, self.eps)
            better = np.abs(F_prev).max(axis=0) < np.abs(F).max(axis=0)
            u, F = np.where(better, previous, u), np.where(better, F_prev, F)
        m, nu = y.shape[1], self.nu
        for _ in range(MAX_NEWTON):
            norm = np.abs(F).max(axis=0)
            if norm.max() <= self._tol:
                break
            Fu = self._Fu(y, u, self.eps)
            step = np.linalg.solve(_blocks(Fu, nu, m, nu), -F.T[..., None])[..., 0].T
            step[:, norm <= self._tol] = 0.0
            alpha = np.ones(m)
            for _ in range(30):  # backtracking on |F| per column
                trial = u + alpha * step
                F_trial = residual(y, trial, self.eps)
                worse = np.abs(F_trial).max(axis=0) > np.maximum((1.0 - 1e-4 * alpha) * norm, self._tol)
                if not worse.any():
                    break
                alpha = np.where(worse, 0.5 * alpha, alpha)
            u, F = trial, F_trial
        else:
            raise FloatingPointError(f"the box-QP law did not converge in {MAX_NEWTON} Newton steps "
                                     f"(residual {np.abs(F).max():.2g})")
        self._cache = (key, y.copy(), u)
        return u

    def fun(self, t, y):
        self._check_time()
        return self._ydot(y, self.u(y))

    def fun_jac(self, t, y):
        self._check_time()
        n, m = y.shape
        u = self.u(y)
        Fu, Fy = self._dF(y, u, self.eps)
        Jy, Ju = self._dydot(y, u)
        du_dy = -np.linalg.solve(_blocks(Fu, self.nu, m, self.nu), _blocks(Fy, self.nu, m, n))
        total = _blocks(Jy, n, m, n) + _blocks(Ju, n, m, self.nu) @ du_dy
        return total.transpose(1, 2, 0)

    def rate(self, y):
        return self._rate_u(y, self.u(y)).ravel()


def canonical_system(problem, eps: float | None, deadline: float = float("inf")) -> CanonicalSystem:
    """The callbacks of ``problem``'s canonical system under the law for ``eps`` (see the module docstring)."""
    if eps is not None and not problem.R_is_diagonal:
        return BoxQPSystem(problem, eps, deadline)
    return CanonicalSystem(problem, eps, deadline)
