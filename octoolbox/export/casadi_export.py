r"""The whole CoNN controller as one CasADi ``Function`` ``x -> u``.

The expression graph is the deployment path of :class:`~octoolbox.CoNN` and
:class:`~octoolbox.CoNNController`, written in CasADi ``SX`` from the float64 weights:

1. the network up to :math:`\hat\lambda_0(x) = (P_0 + s[\phi(z) - \phi(z_t)]_0)(x - x_t)`, built
   by :func:`~octoolbox.network.deployed.casadi_costates` from ``conn.deployed()``, the same
   structure and activation table as :meth:`CoNN.lam0` (whose small-network path is the
   same builder on an ``MX`` symbol); the training-box clamp is the same
   :func:`~octoolbox.network.deployed.casadi_clip` as the box QP's;
2. the linear term :math:`q = g(x)^\top\hat\lambda_0 - R u_t` of the argmin-H box QP;
3. the exact box-QP solution :math:`\arg\min_{u_{min} \le u \le u_{max}} \tfrac12 u^\top R u + q^\top u`:

   * ``"clip"``: the per-input clip of :math:`-R^{-1} q`, exact for a diagonal ``R`` or
     when no bound is finite;
   * ``"enumerate"``: *active-set enumeration*, exact for any positive definite ``R``. Each
     input is free, at its lower or at its upper bound (infinite bounds are never active),
     which gives at most :math:`3^{n_u}` candidate active sets. For each one the reduced
     linear system :math:`R_{FF} u_F = -(q_F + R_{FA} u_A)` is solved in closed form (the
     inverses of the constant blocks :math:`R_{FF}` are computed once, in float64), and its
     KKT residual is formed: bound violation of the free inputs, wrong-signed multipliers
     :math:`(R u + q)_i` of the active ones. The strictly convex QP has exactly one KKT
     point, so exactly one candidate has zero residual; the graph selects the candidate of
     smallest residual with a chain of ``if_else``, which is robust to round-off at
     degenerate points (where the candidates that tie give the same ``u``). The result is a
     pure ``SX`` expression, so it code-generates to branch-light, allocation-free C.
     Enumeration is meant for small ``nu`` (27 candidates for ``nu = 3``).

   The result is finally clipped into ``[u_min, u_max]``, so the function never returns an
   input outside the bounds.

Non-finite inputs. C's ``fmin``/``fmax`` (used by the clamp and the clip) turn a NaN into
a bound, which would make a NaN state look like a valid one. The graph therefore checks that
every entry of ``x`` and of ``q`` is finite (``|v| <= DBL_MAX``) and returns **NaN in every
entry of u** otherwise: the raw function (CasADi or generated C) never answers a NaN or
infinite state, or a state at which the network overflows, with a finite input. The Python
wrappers (:class:`~octoolbox.export.ExportedController`) raise :class:`ValueError` instead.
"""

from __future__ import annotations

import itertools

import casadi as ca
import numpy as np

from ..control.controller import check_model_problem
from ..exceptions import UnsupportedProblemError
from ..network.deployed import casadi_clip, casadi_costates

__all__ = ["QP_METHODS", "controller_function"]

#: Names accepted by ``controller_function(..., qp=...)``.
QP_METHODS = ("auto", "clip", "enumerate")

#: Largest ``nu`` for the active-set enumeration (3^6 = 729 candidate sets).
MAX_ENUMERATE_NU = 6

_DBL_MAX = float(np.finfo(np.float64).max)


def clip_qp_expression(q: ca.SX, R: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> ca.SX:
    """``clip(-R^{-1} q, lb, ub)``, computed as :class:`~octoolbox.ClipQP` does."""
    diagonal = np.count_nonzero(R - np.diag(np.diag(R))) == 0
    if diagonal:
        u_free = ca.DM(-1.0 / np.diag(R)) * q
    else:
        u_free = ca.mtimes(ca.DM(-np.linalg.inv(R)), q)
    return casadi_clip(u_free, lb, ub)


def enumerate_qp_expression(q: ca.SX, R: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> ca.SX:
    """Exact box-QP argmin by active-set enumeration (see the module docstring)."""
    nu = R.shape[0]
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
        if free.size:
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
            grad = ca.mtimes(ca.DM(R[fixed, :]), u) + q[fixed.tolist()]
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


def _resolve_qp(qp: str, problem) -> str:
    if not isinstance(qp, str) or qp not in QP_METHODS:
        raise ValueError(f"qp: expected one of {list(QP_METHODS)}, got {qp!r}")
    R = problem.R
    bounded = bool(np.isfinite(problem.u_min).any() or np.isfinite(problem.u_max).any())
    exact_clip = problem.R_is_diagonal or not bounded
    if qp == "auto":
        qp = "clip" if exact_clip else "enumerate"
    if qp == "clip" and not exact_clip:
        raise UnsupportedProblemError(
            'qp="clip": the per-input clip is the box-QP argmin only for a diagonal R, and problem '
            f"{problem.name!r} has a non-diagonal R with finite input bounds; use qp=\"enumerate\" "
            '(or "auto") for this problem'
        )
    if qp == "enumerate" and R.shape[0] > MAX_ENUMERATE_NU:
        raise UnsupportedProblemError(
            f'qp="enumerate": problem {problem.name!r} has nu = {R.shape[0]} inputs, 3^nu candidate active '
            f"sets are too many above nu = {MAX_ENUMERATE_NU}; use the Python CoNNController with "
            'qp="osqp" for this problem'
        )
    return qp


def controller_function(conn, problem, *, qp: str = "auto", name: str = "conn_controller") -> ca.Function:
    """The CoNN controller ``x -> u`` as one CasADi Function (see the module docstring).

    Parameters
    ----------
    conn : CoNN
        A trained co-state network (its float64 weights are copied into the graph).
    problem : ControlAffineProblem
        The problem to control, with the input bounds to enforce.
    qp : str
        ``"auto"`` (``"clip"`` when it is exact, else ``"enumerate"``), ``"clip"`` (diagonal
        ``R`` or no finite bound) or ``"enumerate"`` (exact active-set enumeration, any
        positive definite ``R``, ``nu <= 6``).
    name : str
        Name of the Function, which is also the C symbol of generated code (a C identifier).

    Returns
    -------
    casadi.Function
        ``name:(x[nx])->(u[nu])``, an ``SX`` Function with dense input ``x`` (nx x 1) and
        dense output ``u`` (nu x 1). It returns NaN in every entry of ``u`` when ``x``
        contains NaN or inf, or when the co-state overflows.

    Raises
    ------
    TypeError
        ``conn`` is not a CoNN.
    ValueError
        ``conn`` was trained for another problem, an unknown ``qp``, or ``name`` is not a
        C identifier.
    UnsupportedProblemError
        ``qp="clip"`` with a non-diagonal ``R`` and finite bounds, or ``qp="enumerate"`` with
        ``nu > 6``.
    """
    if not callable(getattr(conn, "deployed", None)) or not hasattr(conn, "activation"):
        raise TypeError(f"conn: expected a CoNN (octoolbox.CoNN), got {type(conn).__name__}")
    if not name.isidentifier() or not name.isascii():
        raise ValueError(f"name: expected a C identifier (letters, digits, underscores), got {name!r}")
    if conn.nx != problem.nx:
        raise ValueError(f"conn: the model has nx = {conn.nx}, problem {problem.name!r} has nx = {problem.nx}")
    check_model_problem(conn, problem)
    method = _resolve_qp(qp, problem)
    x = ca.SX.sym("x", problem.nx)
    lam = casadi_costates(conn.deployed().head(1), x)
    q = ca.densify(problem.pmp.qp_q(x, lam))
    R = np.asarray(problem.R, dtype=float)
    lb, ub = np.asarray(problem.u_min, dtype=float), np.asarray(problem.u_max, dtype=float)
    if method == "clip":
        u = clip_qp_expression(q, R, lb, ub)
    else:
        u = enumerate_qp_expression(q, R, lb, ub)
    finite = ca.SX(1.0)
    for v in ca.vertsplit(ca.vertcat(x, q)):
        finite = ca.logic_and(finite, ca.fabs(v) <= _DBL_MAX)
    u = ca.if_else(finite, u, ca.DM.nan(problem.nu, 1))
    return ca.Function(name, [x], [ca.densify(u)], ["x"], ["u"])
