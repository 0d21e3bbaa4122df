r"""Exact box QPs as CasADi expressions, and :class:`ExactQP`, the backend built on them.

``argmin_{lb <= u <= ub} 1/2 u'R u + q'u`` for positive definite ``R``:

* :func:`clip_qp_expression`: ``clip(-R^{-1} q, lb, ub)``, exact for a diagonal ``R`` or
  when no bound is finite;
* :func:`enumerate_qp_expression`: *active-set enumeration*, exact for any positive
  definite ``R``. Each input is free, at its lower or at its upper bound (infinite bounds
  are never active), which gives at most :math:`3^{n_u}` candidate active sets. For each one
  the reduced linear system :math:`R_{FF} u_F = -(q_F + R_{FA} u_A)` is solved in closed form
  (the inverses of the constant blocks :math:`R_{FF}` are computed once, in float64), and its
  KKT residual is formed: bound violation of the free inputs, wrong-signed multipliers
  :math:`(R u + q)_i` of the active ones. The strictly convex QP has exactly one KKT point,
  so exactly one candidate has zero residual; the graph selects the candidate of smallest
  residual with a chain of ``if_else``, which is robust to round-off at degenerate points
  (where the candidates that tie give the same ``u``). The result is a pure ``SX``
  expression: it code-generates to branch-light, allocation-free C (the exported
  controller) and fuses with ``q`` into one compiled call (:class:`ExactQP` in
  :class:`~octoolbox.CoNNController`). Meant for small ``nu`` (27 candidates for ``nu = 3``).

Both results are finally clipped into ``[lb, ub]``.
"""

from __future__ import annotations

import itertools

import casadi as ca
import numpy as np

from ..exceptions import UnsupportedProblemError
from ..network.deployed import casadi_clip
from ..validation import is_diagonal
from .qp import BoxQP

__all__ = ["MAX_ENUMERATE_NU", "ExactQP", "clip_qp_expression", "enumerate_qp_expression"]

#: Largest ``nu`` for the active-set enumeration (3^6 = 729 candidate sets).
MAX_ENUMERATE_NU = 6


def clip_qp_expression(q: ca.SX, R, lb: np.ndarray, ub: np.ndarray) -> ca.SX:
    """``clip(-R^{-1} q, lb, ub)``, computed as :class:`~octoolbox.ClipQP` does. ``R`` is a
    constant matrix, or an SX expression (the sampled QP's state-dependent Hessian), whose
    diagonal alone is used: the caller has checked that it is diagonal."""
    if isinstance(R, ca.SX):
        return casadi_clip(-q / ca.diag(R), lb, ub)
    if is_diagonal(R):
        u_free = ca.DM(-1.0 / np.diag(R)) * q
    else:
        u_free = ca.mtimes(ca.DM(-np.linalg.inv(R)), q)
    return casadi_clip(u_free, lb, ub)


def enumerate_qp_expression(q: ca.SX, R, lb: np.ndarray, ub: np.ndarray) -> ca.SX:
    """Exact box-QP argmin by active-set enumeration (see the module docstring). ``R`` is a
    constant positive definite matrix, or an SX expression of one (the sampled QP's
    state-dependent Hessian: each reduced system is then solved symbolically)."""
    nu = R.shape[0]
    symbolic = isinstance(R, ca.SX)
    choices = []
    for i in range(nu):
        options = [0]
        if np.isfinite(lb[i]):
            options.append(-1)
        if np.isfinite(ub[i]):
            options.append(1)
        choices.append(options)
    best_u, best_v = None, None
    for pattern in itertools.product(*choices):
        pattern = np.array(pattern)
        free = np.flatnonzero(pattern == 0)
        fixed = np.flatnonzero(pattern != 0)
        u_fixed = np.where(pattern == -1, lb, ub)[fixed]
        entries = [None] * nu
        for k, i in enumerate(fixed):
            entries[i] = ca.SX(float(u_fixed[k]))
        if free.size and symbolic:
            rhs = q[free.tolist()]
            if fixed.size:
                rhs = rhs + ca.mtimes(R[free.tolist(), fixed.tolist()], ca.DM(u_fixed))
            u_f = -ca.solve(R[free.tolist(), free.tolist()], rhs)
            for k, i in enumerate(free):
                entries[i] = u_f[k]
        elif free.size:
            inv_ff = np.linalg.inv(R[np.ix_(free, free)])
            rhs = q[free.tolist()]
            if fixed.size:
                rhs = rhs + ca.DM(R[np.ix_(free, fixed)] @ u_fixed)
            u_f = ca.mtimes(ca.DM(-inv_ff), rhs)
            for k, i in enumerate(free):
                entries[i] = u_f[k]
        u = ca.vertcat(*entries)
        residual = []
        for i in free:
            if np.isfinite(lb[i]):
                residual.append(float(lb[i]) - u[i])
            if np.isfinite(ub[i]):
                residual.append(u[i] - float(ub[i]))
        if fixed.size:
            R_fixed = R[fixed.tolist(), :] if symbolic else ca.DM(R[fixed, :])
            grad = ca.mtimes(R_fixed, u) + q[fixed.tolist()]
            for k, i in enumerate(fixed):
                # At the lower bound the multiplier grad_i must be >= 0, at the upper <= 0.
                residual.append(-grad[k] if pattern[i] == -1 else grad[k])
        v = ca.SX(0.0)
        for r in residual:
            v = ca.fmax(v, r)
        if best_u is None:
            best_u, best_v = u, v
        else:
            take = v < best_v
            best_u = ca.if_else(take, u, best_u)
            best_v = ca.if_else(take, v, best_v)
    return casadi_clip(best_u, lb, ub)


class ExactQP(BoxQP):
    """Exact box QP for any positive definite ``P`` and small ``nu``: the clip where that is
    exact (diagonal ``P`` or no finite bound), else the active-set enumeration.

    :meth:`expression` is the solution as a CasADi expression of ``q`` (the controller fuses
    it with ``q`` into one compiled call); :meth:`solve` evaluates the same expression.

    Raises
    ------
    UnsupportedProblemError
        ``nu > MAX_ENUMERATE_NU`` with a non-diagonal ``P`` and finite bounds.
    """

    name = "exact"

    def __init__(self, P, lb, ub):
        super().__init__(P, lb, ub)
        diagonal = is_diagonal(self.P)
        bounded = bool(np.isfinite(self.lb).any() or np.isfinite(self.ub).any())
        self.method = "clip" if diagonal or not bounded else "enumerate"
        if self.method == "enumerate" and self.nu > MAX_ENUMERATE_NU:
            raise UnsupportedProblemError(
                f'qp="exact": nu = {self.nu} inputs with a non-diagonal R and finite bounds give 3^nu candidate '
                f'active sets, too many above nu = {MAX_ENUMERATE_NU}; use qp="osqp" for this problem'
            )
        q = ca.SX.sym("q", self.nu)
        self._fun = ca.Function("exact_box_qp", [q], [self.expression(q)])

    def expression(self, q, P=None):
        """The argmin as a CasADi expression of ``q`` (SX, shape (nu, 1)); ``P``: an SX
        Hessian that replaces the constant one (the sampled QP's), else ``self.P``: the clip
        where it is structurally diagonal, the enumeration otherwise."""
        bounded = bool(np.isfinite(self.lb).any() or np.isfinite(self.ub).any())
        if P is None:
            P, diagonal = self.P, self.method == "clip"
        else:
            diagonal = is_diagonal(P)
            if not diagonal and not bounded:
                return -ca.solve(P, q)
        if diagonal:
            return clip_qp_expression(q, P, self.lb, self.ub)
        return enumerate_qp_expression(q, P, self.lb, self.ub)

    def solve(self, q: np.ndarray) -> np.ndarray:
        return np.asarray(self._fun(q), dtype=float).reshape(self.nu)

    def solve_batch(self, Q: np.ndarray) -> np.ndarray:
        """Row-wise solve for ``Q`` of shape (B, nu); returns shape (B, nu)."""
        return np.asarray(self._fun.map(Q.shape[0])(Q.T), dtype=float).T.reshape(Q.shape[0], self.nu)


def data_inputs(problem, x, lam) -> tuple[np.ndarray, np.ndarray]:
    """``(q, u)`` of continuous data: the box QP's linear term ``q`` (S, nu) at the stored states and
    co-states ``x``, ``lam`` (S, nx), and its exact argmin ``u`` (S, nu) over ``problem``'s bounds, the
    optimal input the data hold (:func:`octoolbox.sampled_pmp.data_inputs` is the sampled data's twin)."""
    x, lam = np.asarray(x, dtype=float), np.asarray(lam, dtype=float)
    S = x.shape[0]
    q = np.asarray(problem.pmp.qp_q.map(S)(x.T, lam.T), dtype=float).T.reshape(S, problem.nu)
    return q, ExactQP(problem.R, problem.u_min, problem.u_max).solve_batch(q)
