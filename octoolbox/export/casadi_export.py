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
   * ``"enumerate"``: *active-set enumeration*, exact for any positive definite ``R``
     (:mod:`octoolbox.control.exact_qp`, the same expression as the controller's
     ``qp="exact"``), meant for small ``nu``.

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


import casadi as ca
import numpy as np

from ..control.controller import check_model_problem
from ..control.exact_qp import MAX_ENUMERATE_NU, clip_qp_expression, enumerate_qp_expression
from ..exceptions import UnsupportedProblemError
from ..network.deployed import casadi_costates

__all__ = ["QP_METHODS", "controller_function"]

#: Names accepted by ``controller_function(..., qp=...)``.
QP_METHODS = ("auto", "clip", "enumerate")

_DBL_MAX = float(np.finfo(np.float64).max)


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
