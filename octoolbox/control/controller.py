r"""The CoNN controller: a predicted co-state and one box QP per step (paper Sec. IV-C).

At a state ``x`` the co-state predictor gives :math:`\hat\lambda_0(x)` and the input is
the argmin of the Hamiltonian over the input box,

.. math:: u = \arg\min_{u_{min} \le u \le u_{max}} \tfrac12 u^\top R u + q^\top u,\qquad
          q = g(x)^\top \hat\lambda_0 - R u_t .

A CoNN trained on *sampled* data (``conn.meta["sampled"]``, from ``generate_dataset(...,
sampled=True)``) predicts the next discrete co-state :math:`p_{k+1}` at :math:`x_k`, and the
controller solves the sampled problem's box QP instead (:mod:`octoolbox.sampled_pmp`):

.. math:: u = \arg\min_{u_{min} \le u \le u_{max}} \tfrac12 u^\top P u + q^\top u,\qquad
          (P, q) = \text{the second-order model of } l(x, u) + \hat p^\top \Phi(x, u),

with a state-dependent Hessian ``P`` of the sample's model. Where ``P`` is a multiple of ``R``
(``nu = 1``, or the leading Hessian ``dt R``: ``conditions.hessian_is_proportional``) the QP
is handed to the backend as the continuous one with the linear term ``conditions.qp_R``, so
every backend runs as it does for the continuous law (OSQP set up once, no matrix update);
otherwise ``P`` and ``q`` (and, for the clip and the exact backends, the solution) come from
one CasADi call per step and OSQP gets the new ``P`` through ``OSQPQP.set_hessian``.

A *co-state predictor* is any object with ``lam0(x) -> (nx,)``, optionally
``lam0_batch(X) -> (B, nx)`` and a ``fingerprint`` attribute (the fingerprint of the
problem it was trained for, or ``None``); a plain callable ``x -> lam0`` is accepted too.
"""

from __future__ import annotations

import math
import time
from typing import Any

import casadi as ca
import numpy as np

from ..exceptions import ModelMismatchError
from ..validation import check_state
from .qp import BoxQP, make_box_qp

__all__ = ["CoNNController", "as_predictor"]

_perf = time.perf_counter
_isfinite = math.isfinite
_ndarray = np.ndarray
_float64 = np.dtype(float)


class _CallablePredictor:
    """A plain callable ``x -> lam0`` seen as a co-state predictor."""

    fingerprint = None

    def __init__(self, fn):
        self._fn = fn

    def lam0(self, x: np.ndarray) -> np.ndarray:
        return self._fn(x)

    def __repr__(self) -> str:
        return f"as_predictor({self._fn!r})"


def as_predictor(obj: Any):
    """``obj`` if it has a ``lam0`` method, else a wrapper around the callable ``obj``.

    Raises
    ------
    TypeError
        ``obj`` has no ``lam0`` method and is not callable.
    """
    if callable(getattr(obj, "lam0", None)):
        return obj
    if callable(obj):
        return _CallablePredictor(obj)
    raise TypeError(
        f"conn: expected a co-state predictor (an object with a lam0(x) method, such as a CoNN) "
        f"or a callable x -> lam0, got {type(obj).__name__}"
    )


def check_model_problem(conn, problem) -> None:
    """Raise :class:`~octoolbox.ModelMismatchError` if ``conn.fingerprint`` (when it has one) is
    not that of ``problem``; a CoNN is trained on the unconstrained TPBVP, so the problem's
    bounded and unbounded variants both match."""
    fingerprint = getattr(conn, "fingerprint", None) or None
    if fingerprint is None or problem.matches(fingerprint):
        return
    raise ModelMismatchError(
        f"conn: the model was trained for another problem, {getattr(conn, 'problem_name', '?')!r} (fingerprint "
        f"{str(fingerprint)[:12]}...), not for problem {problem.name!r} (fingerprint "
        f"{problem.unbounded_fingerprint[:12]}...); use the model trained for this problem, or train one on it"
    )


class _Evaluator:
    """A CasADi Function evaluated into preallocated NumPy buffers (no per-call allocation):
    ``args`` and ``outs`` (dense column vectors), ``out = outs[0]``; ``trigger()`` evaluates."""

    def __init__(self, fun: ca.Function):
        self.args = [np.zeros(fun.size1_in(i)) for i in range(fun.n_in())]
        self.outs = [np.zeros(fun.size1_out(i)) for i in range(fun.n_out())]
        self.out = self.outs[0]
        self._buffer, self.trigger = fun.buffer()
        for i, a in enumerate(self.args):
            self._buffer.set_arg(i, memoryview(a))
        for i, o in enumerate(self.outs):
            self._buffer.set_res(i, memoryview(o))

    def __call__(self) -> np.ndarray:
        self.trigger()
        return self.out


class CoNNController:
    """``u = controller(x)``: the predicted co-state ``conn.lam0(x)`` and one box QP.

    Parameters
    ----------
    conn : co-state predictor or callable
        An object with ``lam0(x) -> ndarray (nx,)`` (optionally ``lam0_batch`` and
        ``fingerprint``), such as a trained CoNN, or a plain callable ``x -> lam0``.
    problem : ControlAffineProblem, optional
        The problem to control, with the input bounds to enforce; default ``conn.problem``,
        the problem the model was trained for (with its bounds). Give it to control another
        bounded variant of the same problem (``conn.problem.replace(u_max=...)``).
    qp : str or BoxQP
        The QP backend (see :func:`~octoolbox.control.make_box_qp`): ``"osqp"`` (default,
        any positive definite ``R``), ``"clip"`` (exact and fastest; diagonal ``R`` or no
        finite bound), ``"exact"`` (closed form for any positive definite ``R`` and small
        ``nu``: the clip where it is exact, else active-set enumeration; fused with ``q`` into
        one compiled call), or a qpsolvers solver name such as ``"quadprog"``.
    compiled : bool
        Run the whole step (network, ``q`` and the exact box QP) as generated C code called
        through ctypes (:func:`~octoolbox.export.generate_c`; needs a C compiler and a CoNN;
        ``qp`` must be ``"exact"`` or ``"clip"``). Compiled once per model and problem and
        cached; equal to the Python step to rounding.
    compile_dir : str, optional
        Where the compiled library is kept (default: under the temporary directory).
    sampled : bool or SampledConditions, optional
        Solve the sampled box QP with the prediction as ``p_{k+1}`` (see the module
        docstring). Default: whether the model was trained on sampled data
        (``conn.meta["sampled"]``, whose ``dt`` and ``substeps`` it then uses); ``True`` for
        a plain predictor of ``p_{k+1}`` uses the problem's ``dt`` and 10 substeps. A model
        trained on the other kind of data is refused. A
        :class:`~octoolbox.sampled_pmp.SampledConditions` of ``problem`` (from
        ``sampled_conditions(problem, ..., model_substeps=, newton=, hessian=)``) sets the
        QP's model; the default is ``sampled_conditions(problem, dt, substeps)``.

    Attributes
    ----------
    last_network_time, last_qp_time : float
        Seconds of the last call spent in the predictor, and in everything else (the state
        check, ``q`` and the QP); ``last_timing`` gives both as a dict.

    Raises
    ------
    ValueError
        ``conn.fingerprint`` is not the fingerprint of ``problem`` (the model was trained for
        another problem), ``conn.lam0`` gives the wrong shape, or an unknown ``qp``.
    UnsupportedProblemError
        ``qp="clip"`` with a non-diagonal ``R`` and finite bounds.

    Examples
    --------
    >>> controller = CoNNController(conn, problem, qp="osqp")    # doctest: +SKIP
    >>> u = controller(np.array([1.0]))                           # doctest: +SKIP
    """

    def __init__(self, conn, problem=None, *, qp: str | BoxQP = "osqp", compiled: bool = False,
                 compile_dir: str | None = None, sampled: bool | None = None):
        self.conn = as_predictor(conn)
        if problem is None:
            problem = getattr(conn, "problem", None)
            if problem is None:
                raise TypeError(
                    "problem: this predictor carries no problem (conn.problem is missing or None); pass the "
                    "problem to control, CoNNController(conn, problem)"
                )
        self.problem = problem
        check_model_problem(self.conn, problem)
        self.qp = make_box_qp(problem, qp)
        nx, nu = problem.nx, problem.nu
        self.nx, self.nu = nx, nu
        xs, ls = ca.SX.sym("x", nx), ca.SX.sym("lam", nx)
        self.sampled = _sampled_setting(conn, sampled, problem)
        self._fused = callable(getattr(self.qp, "expression", None))  # the clip and the exact QP
        self._set_hessian = None
        #: The step's input as a CasADi Function ``(x, lam) -> u`` (the box QP's argmin in closed
        #: form: the clip and the exact backends only; None for OSQP), what the closed-loop
        #: refinement (:func:`octoolbox.network.refine.refine_closed_loop`) differentiates.
        self.law = None
        self._state_hessian = False  # the sampled QP with a P that is not a multiple of R
        if self.sampled is not None:
            if compiled:
                raise ValueError("compiled=True: the generated C step solves the continuous-time box QP; a sampled "
                                 "model is not exported yet, pass compiled=False")
            self.conditions = cond = _sampled_conditions(sampled, self.sampled, problem)
            if cond.hessian_is_proportional:  # the continuous QP's Hessian R, the linear term q_R
                q_expr = ca.densify(cond.qp_R(xs, ls))
            elif not self._fused and not callable(getattr(self.qp, "set_hessian", None)):
                raise ValueError(
                    f"qp={self.qp.name!r}: this sampled QP's Hessian changes with the state (hessian='model', nu > 1), "
                    "and this backend keeps one fixed Hessian; use qp='clip', 'exact' or 'osqp', or "
                    "sampled_conditions(..., hessian='leading')"
                )
            else:
                self._state_hessian = True
                P_expr, q_expr, _ = cond.qp(xs, ls)
                self._q_fun = ca.Function("sampled_qp_q", [xs, ls], [q_expr])
                tail = self.qp.expression(q_expr, P_expr) if self._fused else ca.vec(P_expr)
                if self._fused:
                    self.law = ca.Function("law", [xs, ls], [tail], ["x", "lam"], ["u"])
                self._q = _Evaluator(ca.Function("sampled_qp_step", [xs, ls], [ca.vertcat(q_expr, tail),
                                                                             ca.sumsqr(q_expr)]))
                self._set_hessian = None if self._fused else self.qp.set_hessian
        else:
            q_expr = ca.densify(problem.pmp.qp_q(xs, ls))
        if not self._state_hessian:
            self._q_fun = ca.Function("qp_q_dense", [xs, ls], [q_expr])
            # The step's one CasADi call gives q and q'q: a non-finite q'q flags a NaN or inf in
            # q at the cost of one float (only then, or on overflow, is q checked entry by entry).
            if self._fused:
                # An exact box QP in closed form runs inside the same compiled call as q; q is
                # still returned and checked for finiteness first (fmin/fmax would hide a NaN).
                u_exact = self.qp.expression(q_expr)
                self.law = ca.Function("law", [xs, ls], [u_exact], ["x", "lam"], ["u"])
                self._q = _Evaluator(ca.Function("qp_q_exact", [xs, ls], [ca.vertcat(q_expr, u_exact),
                                                                         ca.sumsqr(q_expr)]))
            else:
                self._q = _Evaluator(ca.Function("qp_q_checked", [xs, ls], [q_expr, ca.sumsqr(q_expr)]))
        self._x_buf, self._lam_buf = self._q.args
        self._q_out, self._q_sumsqr = self._q.outs
        self._q_trigger = self._q.trigger
        self._x_shape = (nx,)
        self._small_state = nx <= 16  # its finiteness checked by a Python sum (faster than a dot product)
        self._lam0 = self.conn.lam0
        # g(x) constant (linear input matrix): batches need no CasADi call.
        g_expr = problem.g_expr
        self._G = None if ca.depends_on(g_expr, problem.x) else np.array(ca.evalf(g_expr), dtype=float).reshape(nx, nu)
        self._Rut = problem.R @ problem.u_target
        self.last_network_time = 0.0
        self.last_qp_time = 0.0
        self._check_predictor()
        self.compiled = None
        if compiled:
            self.compiled = _compiled_step(conn, problem, self.qp, compile_dir)

    def _check_predictor(self) -> None:
        lam = np.asarray(self._lam0(np.array(self.problem.x_target, dtype=float)), dtype=float)
        if lam.size != self.nx:
            raise ValueError(
                f"conn.lam0: expected a co-state of shape ({self.nx},) for problem {self.problem.name!r}, got "
                f"shape {lam.shape}; the predictor must return lam_hat[0], one entry per state"
            )

    @property
    def last_timing(self) -> dict:
        """Seconds of the last call: ``{"network": ..., "qp": ..., "total": ...}``."""
        return {"network": self.last_network_time, "qp": self.last_qp_time,
                "total": self.last_network_time + self.last_qp_time}

    def __call__(self, x) -> np.ndarray:
        """The input ``u``, shape (nu,), at the state ``x``, shape (nx,).

        Raises
        ------
        ValueError
            ``x`` has the wrong size or contains NaN or inf, or the predictor returned a
            non-finite co-state.
        """
        t0 = _perf()
        if self.compiled is not None:
            u = self.compiled(x)  # checks x (ValueError for a wrong size, NaN or inf)
            self.last_network_time, self.last_qp_time = 0.0, _perf() - t0
            return u
        # A finite float array of the right shape passes as it is; anything else goes to
        # check_state (conversion, or the ValueError). A sum of finite entries is non-finite
        # only on overflow, which check_state then checks entry by entry.
        if (x.__class__ is not _ndarray or x.dtype is not _float64 or x.shape != self._x_shape
                or not _isfinite(sum(x.tolist()) if self._small_state else x.dot(x))):
            x = check_state(x, self.nx)
        tn = _perf()
        lam = self._lam0(x)
        t1 = _perf()
        self._x_buf[:] = x
        try:
            self._lam_buf[:] = lam
        except ValueError:
            self._lam_buf[:] = np.asarray(lam, dtype=float).reshape(self.nx)
        self._q_trigger()
        out = self._q_out
        if not _isfinite(self._q_sumsqr[0]) and not np.isfinite(out).all():
            raise ValueError(
                f"conn.lam0: returned the non-finite co-state {np.asarray(lam)} at x = {x} (QP linear term "
                f"q = {out[: self.nu]}); the predictor is outside its valid range or broken"
            )
        if self._fused:
            u = out[self.nu :].copy()
        elif self._set_hessian is not None:
            nu = self.nu
            self._set_hessian(out[nu:].reshape(nu, nu, order="F"))
            u = self.qp.solve(out[:nu])
        else:
            u = self.qp.solve(out)
        t2 = _perf()
        self.last_network_time = t1 - tn
        self.last_qp_time = (t2 - t1) + (tn - t0)
        return u

    def batch(self, X) -> np.ndarray:
        """Inputs for many states at once: ``X`` shape (B, nx) -> ``U`` shape (B, nu).

        Vectorised (the predictor's ``lam0_batch`` if it has one, then one QP step for all
        rows) on the clip path; a loop over the rows with the other QP backends.
        """
        X = np.asarray(X, dtype=float)
        if X.ndim != 2 or X.shape[1] != self.nx:
            raise ValueError(f"X: expected shape (B, {self.nx}), got shape {X.shape}")
        if not np.isfinite(X).all():
            bad = int(np.argwhere(~np.isfinite(X))[0, 0])
            raise ValueError(f"X: row {bad} contains NaN or inf ({X[bad]}); the controller cannot act on a non-finite state")
        if self.compiled is not None:
            return self.compiled.batch(X)
        if self._state_hessian:
            return np.array([self(x) for x in X]).reshape(X.shape[0], self.nu)  # a state-dependent P per row
        batch_fn = getattr(self.conn, "lam0_batch", None)
        if callable(batch_fn):
            LAM = np.asarray(batch_fn(X), dtype=float).reshape(X.shape[0], self.nx)
        else:
            LAM = np.array([np.asarray(self._lam0(x), dtype=float).reshape(self.nx) for x in X]).reshape(X.shape[0], self.nx)
        if self._G is not None and self.sampled is None:
            Q = LAM @ self._G - self._Rut
        else:
            Q = np.asarray(self._q_fun(X.T, LAM.T), dtype=float).T.reshape(X.shape[0], self.nu)
        if not np.isfinite(Q).all():
            bad = int(np.argwhere(~np.isfinite(Q))[0, 0])
            raise ValueError(f"conn.lam0_batch: returned a non-finite co-state {LAM[bad]} at X[{bad}] = {X[bad]}")
        if callable(getattr(self.qp, "solve_batch", None)):
            return self.qp.solve_batch(Q)
        return np.array([self.qp.solve(q) for q in Q]).reshape(X.shape[0], self.nu)

    def reset(self) -> None:
        """Forget the QP's warm start (called by :func:`~octoolbox.simulate` before a run)."""
        if self.compiled is not None:
            self.compiled.reset()
        self.qp.reset()

    def __repr__(self) -> str:
        return (f"CoNNController(problem={self.problem.name!r}, qp={self.qp.name!r}"
                f"{', compiled=True' if self.compiled is not None else ''}"
                f"{', sampled=True' if self.sampled is not None else ''})")


def _sampled_conditions(sampled, setting: dict, problem):
    """The SampledConditions of the controller: the given ones (checked against ``problem``
    and the model's grid) or ``sampled_conditions(problem, dt, substeps)``."""
    from ..sampled_pmp import SampledConditions, sampled_conditions

    if not isinstance(sampled, SampledConditions):
        return sampled_conditions(problem, setting["dt"], setting["substeps"])
    if sampled.fingerprint != problem.fingerprint:
        raise ValueError(
            f"sampled: these SampledConditions were built for another problem (or other input bounds) than problem "
            f"{problem.name!r}; build them with sampled_conditions(problem, ...) for the problem you control"
        )
    if (sampled.dt, sampled.substeps) != (setting["dt"], setting["substeps"]):
        raise ValueError(
            f"sampled: the conditions' grid (dt = {sampled.dt:g}, substeps = {sampled.substeps}) is not the model's "
            f"(dt = {setting['dt']:g}, substeps = {setting['substeps']}); build them with "
            f"sampled_conditions(problem, {setting['dt']:g}, {setting['substeps']}, ...)"
        )
    return sampled


def _sampled_setting(conn, sampled, problem) -> dict | None:
    """``{"dt", "substeps"}`` of the sampled QP, or None for the continuous one (see
    CoNNController's ``sampled``)."""
    from ..sampled_pmp import SampledConditions

    meta = getattr(conn, "meta", None)
    trained = meta.get("sampled") if isinstance(meta, dict) else None
    given = sampled if isinstance(sampled, SampledConditions) else None
    if given is not None:
        sampled = True
    if sampled is not None and not isinstance(sampled, (bool, np.bool_)):
        raise TypeError(f"sampled: expected None, True, False or a SampledConditions, got {sampled!r}")
    if sampled is None:
        sampled = trained is not None
    if trained is not None and not sampled:
        raise ModelMismatchError(
            "sampled: the model was trained on sampled data (it predicts the discrete co-states p_{k+1} of the "
            "sampled problem), so the continuous-time QP would misread it; leave sampled out (or pass True), or "
            "use a model trained on continuous data"
        )
    if trained is None and sampled and meta is not None and hasattr(conn, "deployed"):
        raise ModelMismatchError(
            "sampled=True: the model was trained on continuous-time data (it predicts lambda(t), not the sampled "
            "problem's p_{k+1}); train one on generate_dataset(..., sampled=True) data, or leave sampled out"
        )
    if not sampled:
        return None
    if trained is not None:
        return {"dt": float(trained["dt"]), "substeps": int(trained["substeps"])}
    if given is not None:
        return {"dt": given.dt, "substeps": given.substeps}
    return {"dt": float(problem.dt), "substeps": 10}


def _compiled_step(conn, problem, qp: BoxQP, compile_dir):
    """The whole controller step as C (:func:`~octoolbox.export.controller_function`, compiled
    by :func:`~octoolbox.export.generate_c`), loaded through ctypes. The library is cached in
    ``compile_dir`` (default: a folder under the system's temporary directory) by the hash
    of the Function, so the same model and problem compile once per machine."""
    import hashlib
    import tempfile
    from pathlib import Path

    from ..export import ExportedController, controller_function, generate_c

    if not hasattr(conn, "deployed"):
        raise TypeError(f"compiled=True: needs a CoNN (its weights become C code), got {type(conn).__name__}")
    if qp.name not in ("clip", "exact"):
        raise ValueError(
            f"compiled=True: the C step solves the box QP exactly in closed form (clip or active-set "
            f"enumeration); pass qp='exact' (any R) or qp='clip' (diagonal R), not qp={qp.name!r}"
        )
    method = "clip" if qp.name == "clip" or getattr(qp, "method", "") == "clip" else "enumerate"
    function = controller_function(conn, problem, qp=method)
    digest = hashlib.sha256(function.serialize().encode()).hexdigest()[:20]
    folder = Path(compile_dir) if compile_dir is not None else Path(tempfile.gettempdir()) / "octoolbox-c" / digest
    library = folder / f"lib{function.name()}.so"
    if not library.is_file():  # compiled in a private folder, then renamed into place (processes may race)
        import os

        folder.mkdir(parents=True, exist_ok=True)
        private = Path(tempfile.mkdtemp(dir=folder, prefix="build-"))
        os.replace(generate_c(function, private).library, library)
    return ExportedController(library, name=function.name())
