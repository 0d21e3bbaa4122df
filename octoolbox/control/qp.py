r"""Box-constrained QP backends for the argmin-H step of the controllers.

Every backend solves

.. math:: \min_u \tfrac12 u^\top P u + q^\top u \quad\text{s.t.}\quad lb \le u \le ub

for one fixed positive definite ``P`` (the problem's ``R``) and bounds, and a ``q`` that
changes at every call. They are built once per problem and only ``q`` changes between
calls; the returned ``u`` always lies inside ``[lb, ub]`` (tolerance-level violations of an
iterative solver are projected back into the box). Infinite bounds mean no bound.

* :class:`ClipQP` -- exact and fastest: the per-input clip of ``-P^{-1} q``. That is the
  argmin only for a diagonal ``P`` (or with no finite bound at all).
* :class:`OSQPQP` -- OSQP, set up once, ``q`` updated in place, warm started: a few ADMM
  iterations name the active set, whose reduced KKT system is then solved exactly and
  certified by the KKT conditions (OSQP run to convergence where that check fails).
* :class:`QpsolversQP` -- any solver that ``qpsolvers`` knows, by name;
* :func:`active_set_box_qp` -- an exact primal active-set method in NumPy, OSQP's fallback.

:func:`make_box_qp` picks one by name.
"""

from __future__ import annotations

import abc

import numpy as np

from ..exceptions import SolverError, UnsupportedProblemError
from ..validation import is_diagonal

__all__ = ["BoxQP", "ClipQP", "OSQPQP", "QpsolversQP", "active_set_box_qp", "make_box_qp"]


def _box_data(P, lb, ub) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    P = np.array(P, dtype=float, ndmin=2)
    n = P.shape[0]
    if P.shape != (n, n):
        raise ValueError(f"P: expected a square matrix, got shape {P.shape}")
    lb = np.broadcast_to(np.asarray(lb, dtype=float), (n,)).copy()
    ub = np.broadcast_to(np.asarray(ub, dtype=float), (n,)).copy()
    if np.isnan(lb).any() or np.isnan(ub).any() or (lb > ub).any():
        raise ValueError(f"lb, ub: expected lb <= ub without NaN, got lb = {lb}, ub = {ub}")
    for arr in (P, lb, ub):
        arr.flags.writeable = False
    return P, lb, ub


class BoxQP(abc.ABC):
    """Interface of a box-QP backend: ``u = qp.solve(q)``.

    Attributes
    ----------
    P : ndarray, shape (nu, nu)
    lb, ub : ndarray, shape (nu,)
    name : str
        The name :func:`make_box_qp` knows it by.
    """

    name: str = ""

    def __init__(self, P, lb, ub):
        self.P, self.lb, self.ub = _box_data(P, lb, ub)
        self.nu = self.P.shape[0]

    @abc.abstractmethod
    def solve(self, q: np.ndarray) -> np.ndarray:
        """The minimiser ``u``, shape (nu,), for the linear term ``q``, shape (nu,).

        ``q`` must be finite (the controllers check it). The result is a new array that
        lies inside ``[lb, ub]``.
        """

    def reset(self) -> None:
        """Forget any warm-start state (a no-op for exact backends)."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(nu={self.nu})"


class ClipQP(BoxQP):
    """Exact box QP by clipping: ``u = clip(-P^{-1} q, lb, ub)``.

    That is the argmin only when ``P`` is diagonal (the problem separates per input), or
    when no bound is finite (then nothing is clipped and ``-P^{-1} q`` is the argmin for
    any ``P``).

    Raises
    ------
    UnsupportedProblemError
        ``P`` is not diagonal and some bound is finite.
    """

    name = "clip"

    def __init__(self, P, lb, ub):
        super().__init__(P, lb, ub)
        diagonal = is_diagonal(self.P)
        bounded = bool(np.isfinite(self.lb).any() or np.isfinite(self.ub).any())
        if not diagonal and bounded:
            raise UnsupportedProblemError(
                'qp="clip": the per-input clip is the box-QP argmin only for a diagonal R, and this '
                'problem has a non-diagonal R with finite input bounds; use qp="osqp" (or another QP '
                "solver by name) for this problem"
            )
        self.diagonal = bool(diagonal)
        self._bounded = bounded
        # -P^{-1}, applied as an elementwise product when diagonal.
        self._neg_inv = -1.0 / np.diag(self.P) if diagonal else -np.linalg.inv(self.P)

    def expression(self, q, P=None):
        """The solution as a CasADi expression of the linear term ``q`` (SX or MX, (nu, 1)):
        ``clip(-R^{-1} q, lb, ub)``, for building ``q`` and the clip into one compiled call.
        ``P``: an SX Hessian that replaces ``R`` (the sampled QP's); it must be structurally
        diagonal where a bound is finite.

        Raises
        ------
        UnsupportedProblemError
            A ``P`` that is not structurally diagonal, with finite bounds.
        """
        from .exact_qp import clip_qp_expression

        if P is None:
            return clip_qp_expression(q, self.P, self.lb, self.ub)
        if not is_diagonal(P):
            if self._bounded:
                raise UnsupportedProblemError(
                    'qp="clip": the sampled QP\'s Hessian of this problem is not diagonal (its inputs couple through '
                    'the sample map), so the per-input clip is not its box-QP argmin; use qp="exact" or qp="osqp"'
                )
            import casadi as ca

            return -ca.solve(P, q)
        return clip_qp_expression(q, P, self.lb, self.ub)

    def solve(self, q: np.ndarray) -> np.ndarray:
        u = q * self._neg_inv if self.diagonal else self._neg_inv @ q
        if self._bounded:
            np.maximum(u, self.lb, out=u)
            np.minimum(u, self.ub, out=u)
        return u

    def solve_batch(self, Q: np.ndarray) -> np.ndarray:
        """Row-wise solve for ``Q`` of shape (B, nu); returns shape (B, nu)."""
        U = Q * self._neg_inv if self.diagonal else Q @ self._neg_inv.T
        if self._bounded:
            np.maximum(U, self.lb, out=U)
            np.minimum(U, self.ub, out=U)
        return U


def active_set_box_qp(P: np.ndarray, q: np.ndarray, lb: np.ndarray, ub: np.ndarray,
                      u0: np.ndarray | None = None, max_iter: int | None = None) -> np.ndarray:
    """Exact box QP by the primal active-set method (Nocedal & Wright, Alg. 16.3).

    Finite for positive definite ``P``; meant for small ``nu`` and as the fallback of the
    iterative backends, not for the hot path. ``u0`` is a start (projected into the box).
    """
    n = q.size
    u = np.clip(np.zeros(n) if u0 is None else np.asarray(u0, dtype=float), lb, ub)
    # Working set: +1 at the upper bound, -1 at the lower bound, 0 free.
    work = np.where(u <= lb, -1, np.where(u >= ub, 1, 0))
    for _ in range(max_iter or 50 * (n + 1)):
        free = work == 0
        target = u.copy()
        if free.any():
            fixed = ~free
            rhs = q[free] + P[np.ix_(free, fixed)] @ u[fixed]
            target[free] = -np.linalg.solve(P[np.ix_(free, free)], rhs)
        step = target - u
        if np.abs(step).max(initial=0.0) <= 1e-14 * (1.0 + np.abs(u).max(initial=0.0)):
            grad = P @ u + q
            mult = np.where(work == -1, grad, np.where(work == 1, -grad, np.inf))
            i = int(np.argmin(mult))
            if mult[i] >= 0:
                return u
            work[i] = 0
            continue
        alpha, block = 1.0, -1
        for i in np.flatnonzero(free):
            # a bound blocks the step only if it lies closer than alpha * step; comparing
            # before dividing avoids overflow for subnormal steps
            if step[i] < 0 and np.isfinite(lb[i]) and lb[i] - u[i] > alpha * step[i]:
                alpha, block = (lb[i] - u[i]) / step[i], i
            elif step[i] > 0 and np.isfinite(ub[i]) and ub[i] - u[i] < alpha * step[i]:
                alpha, block = (ub[i] - u[i]) / step[i], i
        u = u + alpha * step
        if block >= 0:
            work[block] = -1 if step[block] < 0 else 1
            u[block] = lb[block] if step[block] < 0 else ub[block]
    raise SolverError(f"active_set_box_qp: no convergence in {max_iter or 50 * (n + 1)} iterations for q = {q}")


def _status_name(osqp_module, status_val: int) -> str:
    try:
        return osqp_module.SolverStatus(status_val).name
    except (AttributeError, ValueError):
        return str(status_val)


#: OSQP's dual ``y`` counts a bound as active above this fraction of ``max |q|`` (the ``y`` of
#: a free input is round-off, some 1e-16 of ``|q|``).
_ACTIVE_Y = 1e-9
#: The KKT certificate's tolerance against round-off, relative to the bounds and ``max |q|``.
_KKT_TOL = 1e-12
#: At most this many active sets' solution maps are cached (the cache is emptied when full).
_MAX_PATTERNS = 256
_array = np.array
_ndarray = np.ndarray


class OSQPQP(BoxQP):
    """OSQP set up once with ``P`` (upper triangle, CSC), ``A = I``, ``l = lb``, ``u = ub``;
    its active set, finished exactly.

    Each :meth:`solve` writes the new ``q`` into the existing solvers and solves, warm
    started from the previous solve, in two stages:

    1. *Identification*: ``identify_iter`` ADMM iterations of a second OSQP solver of the
       same QP (no termination checks, no scaling, ``rho`` fixed at ``sqrt(lambda_min(P)
       lambda_max(P))``, the ADMM step that balances ``P``'s extreme curvatures). Its dual
       ``y`` names the active set: ``y_i > 0`` at the upper bound, ``y_i < 0`` at the lower
       one, free where ``|y_i|`` is below 1e-9 of ``max |q|`` (plus the round-off that the
       bounds' magnitude brings).
    2. *Exact finish*: for that active set the reduced KKT system ``P_FF u_F = -(q_F + P_FA
       u_A)`` is solved (the inverse of ``P_FF`` is computed once per active set and cached)
       and the KKT conditions are checked: every free input inside its bounds and every
       active bound's multiplier ``(P u + q)_i`` of the right sign, both to round-off
       (1e-12). They are sufficient for this convex QP, so a passed check certifies that
       ``u`` is the exact argmin, whatever the accuracy of the ADMM iterate. This is what
       OSQP's own polishing does (kept off: OSQP 1.x prints "Polishing not needed" from C,
       even with ``verbose=False``).

    If the check fails, a second identification round (``identify_iter`` more iterations)
    is checked; if that fails too, OSQP runs on to ``eps_abs = eps_rel = eps`` (the solver
    set up with adaptive rho, scaling and ``settings``, warm started from the
    identification's iterate; ``full_solves`` counts these solves) and its ``y`` is finished
    the same way; where even that active set fails the check, :func:`active_set_box_qp`
    from OSQP's ``x`` answers, exactly. The result lies inside ``[lb, ub]``.

    Parameters
    ----------
    P, lb, ub : the QP data (see :class:`BoxQP`).
    eps : float
        ``eps_abs`` and ``eps_rel`` of the run to convergence.
    max_iter : int
        Its iteration limit.
    identify_iter : int
        ADMM iterations of one identification round (0 turns identification off; so does
        a ``max_iter`` not above it: every solve is then a run to ``eps``).
    **settings
        Further OSQP settings of the run to convergence, passed to ``setup`` unchanged.

    Attributes
    ----------
    last_iter : int
        OSQP's ADMM iterations in the last solve (identification and run to ``eps``).
    full_solves : int
        How many solves needed the run to ``eps`` (the identification's active set failed
        the KKT check twice).
    fallbacks : int
        How many solves OSQP did not report ``solved``, also after a retry from a cold start,
        and were answered by the exact :func:`active_set_box_qp` instead (a box QP with
        positive definite ``P`` always has a solution; this takes a hostile ``max_iter`` or
        a badly conditioned ``P``); ``last_fallback_status`` names OSQP's status then.

    Notes
    -----
    The exact finish needs a numerically positive definite ``P`` (``cond(P) < 1e14``); for
    any other ``P`` there is no identification stage and the result is OSQP's ``x`` after the
    run to ``eps``, projected into the box. The finish runs in plain Python floats for ``nu <=
    8`` (fastest at that size) and in NumPy above.
    """

    name = "osqp"
    #: The largest ``nu`` whose exact finish runs in Python floats (NumPy above).
    python_finish_max_nu = 8

    def __init__(self, P, lb, ub, *, eps: float = 1e-10, max_iter: int = 10_000, identify_iter: int = 5,
                 **settings):
        super().__init__(P, lb, ub)
        import osqp
        import scipy.sparse as sp

        n = self.nu
        self._osqp_module = osqp
        major = int(str(getattr(osqp, "__version__", "1")).split(".")[0])
        polish_key = "polishing" if major >= 1 else "polish"

        # every upper-triangle entry stored, zeros included, so set_hessian keeps the pattern
        rows, cols = np.triu_indices(n)
        order = np.lexsort((rows, cols))  # CSC: column by column
        self._triu = (rows[order], cols[order])
        upper = sp.csc_matrix((self.P[self._triu], self._triu), shape=(n, n))

        def setup(options):
            model = osqp.OSQP()
            model.setup(P=upper, q=np.zeros(n), A=sp.identity(n, format="csc"),
                        l=self.lb.copy(), u=self.ub.copy(), **options)
            return model

        options = {"verbose": False, "eps_abs": float(eps), "eps_rel": float(eps), "max_iter": int(max_iter),
                   polish_key: False, "warm_starting": True}
        options.update(settings)
        self._model = setup(options)
        status_enum = getattr(osqp, "SolverStatus", None)
        self._solved = int(status_enum.OSQP_SOLVED) if status_enum is not None else int(osqp.constant("OSQP_SOLVED"))
        # OSQP >= 1.0: talk to the compiled solver directly (the same in-place update and
        # solve the public methods do, without their per-call dictionaries and copies).
        ext = getattr(self._model, "_solver", None)
        self._full_ext = ext if ext is not None and hasattr(ext, "update_data_vec") else None
        self._ext = self._full_ext  # the solver every solve() runs (the identification's, if any)

        ev = np.linalg.eigvalsh(self.P) if n else np.ones(1)
        self._exact = bool(ev[-1] > 0 and ev[0] > 1e-14 * ev[-1])
        self._python_finish = n <= self.python_finish_max_nu
        self._patterns: dict = {}
        self._weights = [3**i for i in range(n)]  # an active set as a balanced-ternary number
        finite = np.concatenate([np.abs(self.lb[np.isfinite(self.lb)]), np.abs(self.ub[np.isfinite(self.ub)])])
        rho = float(np.sqrt(ev[0] * ev[-1])) if self._exact else 0.0
        # y-noise from the bounds' own magnitude: rho * |z| * 1e-16 at worst
        self._tau0 = _ACTIVE_Y * rho * float(finite.max(initial=0.0))

        self.identify_iter = int(identify_iter)
        self._fast_model = None
        if self._full_ext is not None and self._exact and 0 < self.identify_iter < int(max_iter):
            self._fast_model = setup({"verbose": False, polish_key: False, "warm_starting": True,
                                      "max_iter": self.identify_iter, "check_termination": 0,
                                      "adaptive_rho": False, "rho": rho, "scaling": 0,
                                      "eps_abs": float(eps), "eps_rel": float(eps)})
            self._ext = self._fast_model._solver
        else:
            self.identify_iter = 0
        self._sol = self._ext.solution if self._ext is not None else None  # a live view of the solution
        self.last_iter = 0
        self.full_solves = 0
        self.fallbacks = 0
        self.last_fallback_status: str | None = None

    def set_hessian(self, P: np.ndarray) -> None:
        """Replace ``P`` (a positive definite (nu, nu) matrix) for the next solves: the sampled
        QP's Hessian changes with the state. OSQP's matrix data are updated in place (the
        pattern is the whole upper triangle) and the active sets' cached maps are dropped;
        an unchanged ``P`` costs one comparison."""
        if P.shape == self.P.shape and np.array_equal(P, self.P):
            return
        P = np.array(P, dtype=float).reshape(self.nu, self.nu)
        P.flags.writeable = False
        if not (P[0, 0] > 0 if self.nu == 1 else np.linalg.eigvalsh(P)[0] > 1e-14 * abs(P).max()):
            raise ValueError(f"P: expected a positive definite matrix, got {P.tolist()}; the sampled QP replaces a "
                             "Hessian that is not positive definite by dt R before it gets here")
        data = P[self._triu]
        for model in (self._model, self._fast_model):
            if model is None:
                continue
            ext = getattr(model, "_solver", None)
            if ext is not None and hasattr(ext, "update_data_mat"):  # OSQP >= 1.0, as solve() does
                ext.update_data_mat(data, None, None, None)
            else:
                model.update(Px=data)
        self.P = P
        self._patterns.clear()

    # ------------------------------------------------------------------ the exact finish
    def _pattern(self, key: int):
        """The solution map of one active set (``key``: sum of ``+-3**i`` over the inputs at
        their upper / lower bound), cached. Infinite bounds are never active; an input with
        ``lb == ub`` is fixed whatever ``y`` says, with a multiplier of either sign."""
        P, lb, ub, n = self.P, self.lb, self.ub, self.nu
        side, code = np.zeros(n, dtype=int), key
        for i in range(n):
            digit = code % 3
            side[i] = -1 if digit == 2 else digit
            code = (code - int(side[i])) // 3
        side[(side == 1) & ~np.isfinite(ub)] = 0
        side[(side == -1) & ~np.isfinite(lb)] = 0
        point = lb == ub
        side[point & (side == 0)] = 1
        free, fixed = np.flatnonzero(side == 0), np.flatnonzero(side != 0)
        u = np.where(side < 0, lb, np.where(side > 0, ub, 0.0))
        signed = fixed[~point[fixed]]  # active bounds whose multiplier sign is checked
        if free.size:
            K = -np.linalg.inv(P[np.ix_(free, free)])
            c = K @ (P[np.ix_(free, fixed)] @ u[fixed])
        else:
            K, c = np.zeros((0, 0)), np.zeros(0)
        lo = np.where(np.isfinite(lb), lb - _KKT_TOL * np.abs(lb), -np.inf)[free]
        hi = np.where(np.isfinite(ub), ub + _KKT_TOL * np.abs(ub), np.inf)[free]
        d = P[np.ix_(signed, fixed)] @ u[fixed]  # the active part of (P u)_i
        dtol = _KKT_TOL * (np.abs(P[np.ix_(signed, fixed)]) @ np.abs(u[fixed]))
        sign = side[signed].astype(float)
        if self._python_finish:
            ff = free.tolist()
            free_rows = tuple((i, tuple(zip(ff, K[r].tolist())), float(c[r]), float(lo[r]), float(hi[r]),
                               float(lb[i]), float(ub[i])) for r, i in enumerate(ff))
            active_rows = tuple((int(i), float(sign[r]), float(d[r]), float(dtol[r]),
                                 tuple(zip(ff, P[i, free].tolist()))) for r, i in enumerate(signed))
            entry = (u.tolist(), free_rows, active_rows)
        else:
            entry = (u, free, K, c, lo, hi, lb[free], ub[free], signed, sign, d, dtol, P[np.ix_(signed, free)])
        if len(self._patterns) >= _MAX_PATTERNS:
            self._patterns.clear()
        self._patterns[key] = entry
        return entry

    def _certified(self, q: np.ndarray, y: np.ndarray):
        """The exact argmin for the active set that ``y`` names, if the KKT conditions
        certify it (else None)."""
        if self.nu == 1:
            return self._certified_scalar(q.item(), y.item())
        ql = q.tolist()
        qmax = max(map(abs, ql))
        tau = _ACTIVE_Y * qmax + self._tau0
        key = 0
        for v, w in zip(y.tolist(), self._weights):
            if v > tau:
                key += w
            elif v < -tau:
                key -= w
        entry = self._patterns.get(key)
        if entry is None:
            entry = self._pattern(key)
        if not self._python_finish:
            return self._certified_numpy(q, qmax, entry)
        u, free_rows, active_rows = entry
        if free_rows:
            u = u.copy()
            for i, row, c, lo, hi, low, high in free_rows:
                s = c
                for j, k in row:
                    s += k * ql[j]
                if not lo <= s <= hi:
                    return None
                u[i] = low if s < low else (high if s > high else s)
        if active_rows:
            tol = _KKT_TOL * qmax
            for i, sign, d, dtol, row in active_rows:
                g = ql[i] + d
                for j, p in row:
                    g += p * u[j]
                if not sign * g <= tol + dtol:
                    return None
        return _array(u)

    def _certified_scalar(self, q: float, y: float):
        """:meth:`_certified` for ``nu = 1``, unrolled (the same steps on Python floats)."""
        qmax = abs(q)
        tau = _ACTIVE_Y * qmax + self._tau0
        key = (y > tau) - (y < -tau)
        entry = self._patterns.get(key)
        if entry is None:
            entry = self._pattern(key)
        u, free_rows, active_rows = entry
        if free_rows:
            _, ((_, k),), c, lo, hi, low, high = free_rows[0]
            s = c + k * q
            if not lo <= s <= hi:
                return None
            return _array([low if s < low else (high if s > high else s)])
        if active_rows:
            _, sign, d, dtol, _ = active_rows[0]
            if not sign * (q + d) <= _KKT_TOL * qmax + dtol:
                return None
        return _array(u)

    @staticmethod
    def _certified_numpy(q, qmax, entry):
        u, free, K, c, lo, hi, low, high, signed, sign, d, dtol, P_sf = entry
        s = K @ q[free] + c
        if not ((lo <= s) & (s <= hi)).all():
            return None
        u = u.copy()
        u[free] = np.minimum(np.maximum(s, low), high)
        g = q[signed] + d + P_sf @ u[free]
        if not (sign * g <= _KKT_TOL * qmax + dtol).all():
            return None
        return u

    # ------------------------------------------------------------------ solving
    def solve(self, q: np.ndarray) -> np.ndarray:
        if q.__class__ is not _ndarray or q.ndim != 1:
            q = np.asarray(q, dtype=float).reshape(self.nu)
        if self._fast_model is not None:
            ext = self._ext
            ext.update_data_vec(q, None, None)
            ext.solve()
            u = self._certified(q, self._sol.y)
            if u is not None:
                self.last_iter = self.identify_iter
                return u
            ext.solve()  # a second identification round, on from the first one's iterate
            u = self._certified(q, self._sol.y)
            if u is not None:
                self.last_iter = 2 * self.identify_iter
                return u
        return self._solve_full(q)

    def _solve_once(self, q):
        if self._full_ext is not None:
            self._full_ext.update_data_vec(q, None, None)
            self._full_ext.solve()
            info, sol = self._full_ext.info, self._full_ext.solution
            return info.status_val, info.iter, sol.x, sol.y
        self._model.update(q=q)
        try:
            res = self._model.solve(raise_error=False)
        except TypeError:  # OSQP < 1.0 has no raise_error
            res = self._model.solve()
        return res.info.status_val, res.info.iter, np.array(res.x, dtype=float), np.array(res.y, dtype=float)

    def _solve_full(self, q: np.ndarray) -> np.ndarray:
        """OSQP run to ``eps`` (retried from a cold start), its active set finished exactly."""
        q = np.array(q, dtype=float).reshape(self.nu)
        iters = 2 * self.identify_iter
        if self._fast_model is not None:
            self.full_solves += 1
            self._model.warm_start(x=self._sol.x, y=self._sol.y)
        status, it, x, y = self._solve_once(q)
        iters += it
        if status != self._solved:
            self._model.warm_start(x=np.zeros(self.nu), y=np.zeros(self.nu))
            status, it, x, y = self._solve_once(q)
            iters += it
        u = None
        if status != self._solved:
            self.fallbacks += 1
            self.last_fallback_status = _status_name(self._osqp_module, status)
            u = active_set_box_qp(self.P, q, self.lb, self.ub, u0=x if np.isfinite(x).all() else None)
        elif self._exact:
            u = self._certified(q, y)
            if u is None:  # a degenerate or ill-conditioned active set: finish it exactly
                u = active_set_box_qp(self.P, q, self.lb, self.ub, u0=x)
        else:
            u = np.array(x, dtype=float)
        np.maximum(u, self.lb, out=u)  # the active-set steps, too, may round past a bound
        np.minimum(u, self.ub, out=u)
        if self._fast_model is not None:  # the next identification starts from this solution
            mult = -(self.P @ u + q)
            mult[(u > self.lb) & (u < self.ub)] = 0.0
            self._fast_model.warm_start(x=u, y=mult)
        self.last_iter = iters
        return u

    def reset(self) -> None:
        """Cold-start the next solve (zero primal and dual warm start)."""
        for model in (self._model, self._fast_model):
            if model is not None:
                model.warm_start(x=np.zeros(self.nu), y=np.zeros(self.nu))


class QpsolversQP(BoxQP):
    """Any QP solver that ``qpsolvers`` knows, called through ``qpsolvers.solve_qp``.

    Parameters
    ----------
    P, lb, ub : the QP data (see :class:`BoxQP`).
    solver_name : str
        A name in ``qpsolvers.available_solvers`` (installed) such as ``"quadprog"``.
    **options
        Passed to ``solve_qp`` (solver-specific settings).

    Attributes
    ----------
    fallbacks : int
        How many solves the solver answered with no (finite) solution and the exact
        :func:`active_set_box_qp` answered instead: a box QP with positive definite ``P``
        always has one, and quadprog, for one, gives up on boxes of nearly zero width.

    Raises
    ------
    ValueError
        ``solver_name`` is not installed (the message lists the installed ones).
    """

    def __init__(self, P, lb, ub, solver_name: str, **options):
        super().__init__(P, lb, ub)
        try:
            import qpsolvers
        except ImportError:  # pragma: no cover - qpsolvers is a dependency
            raise ValueError(f"qp={solver_name!r}: needs the qpsolvers package; pip install qpsolvers") from None
        if solver_name not in qpsolvers.available_solvers:
            raise ValueError(
                f"qp={solver_name!r}: this QP solver is not installed; installed solvers known to qpsolvers: "
                f"{sorted(qpsolvers.available_solvers)}; install it (e.g. pip install {solver_name}) or use "
                'qp="osqp" or qp="clip"'
            )
        self._qpsolvers = qpsolvers
        self.name = solver_name
        self.solver_name = solver_name
        sparse = solver_name in qpsolvers.sparse_solvers and solver_name not in qpsolvers.dense_solvers
        if sparse:
            import scipy.sparse as sp

            self._P = sp.csc_matrix(self.P)
        else:
            self._P = np.array(self.P)
        # An input fixed by lb == ub is an equality: as the bound pair lb <= u <= ub it is a
        # degenerate pair of inequalities that quadprog, for one, can declare infeasible.
        point = self.lb == self.ub
        lb, ub = np.where(point, -np.inf, self.lb), np.where(point, np.inf, self.ub)
        # Some solvers reject infinite bounds; give them None when a side has none.
        self._lb = None if np.isneginf(lb).all() else lb
        self._ub = None if np.isposinf(ub).all() else ub
        self._equality = {}
        if point.any():
            A = np.eye(self.nu)[point]
            self._equality = {"A": sp.csc_matrix(A) if sparse else A, "b": self.lb[point].copy()}
        self._options = {"verbose": False, **options}
        self.fallbacks = 0

    def solve(self, q: np.ndarray) -> np.ndarray:
        q = np.array(q, dtype=float)
        u = self._qpsolvers.solve_qp(self._P, q, lb=self._lb, ub=self._ub, solver=self.solver_name,
                                     **self._equality, **self._options)
        if u is None or not np.isfinite(u).all():
            self.fallbacks += 1
            u = active_set_box_qp(self.P, q, self.lb, self.ub)
        u = np.array(u, dtype=float).reshape(self.nu)
        np.maximum(u, self.lb, out=u)
        np.minimum(u, self.ub, out=u)
        return u

    def __repr__(self) -> str:
        return f"QpsolversQP({self.solver_name!r}, nu={self.nu})"


def _known_qpsolvers() -> list[str]:
    try:
        import qpsolvers.solvers as solvers
    except ImportError:  # pragma: no cover
        return []
    return sorted(n[: -len("_solve_qp")] for n in dir(solvers) if n.endswith("_solve_qp"))


def make_box_qp(problem, qp: str | BoxQP = "osqp", **options) -> BoxQP:
    """The box QP of ``problem`` (``P = R``, ``lb = u_min``, ``ub = u_max``) by name.

    Parameters
    ----------
    problem : ControlAffineProblem
    qp : str or BoxQP
        ``"clip"`` (exact; diagonal ``R`` or no finite bound), ``"exact"`` (:class:`ExactQP`:
        exact for any positive definite ``R``, small ``nu``), ``"osqp"`` (:class:`OSQPQP`),
        any solver name qpsolvers knows (``"quadprog"``, ``"clarabel"``, ...; prefix with
        ``"qpsolvers:"`` to reach qpsolvers' own OSQP wrapper), or a ready :class:`BoxQP`
        of matching size.
    **options
        Passed to the backend's constructor.

    Raises
    ------
    UnsupportedProblemError
        ``"clip"`` on a problem with a non-diagonal ``R`` and finite bounds.
    ValueError
        An unknown or not installed solver name, or a :class:`BoxQP` of the wrong size.
    """
    P, lb, ub = problem.R, problem.u_min, problem.u_max
    if isinstance(qp, BoxQP):
        if qp.nu != problem.nu:
            raise ValueError(f"qp: the given {qp!r} has nu = {qp.nu}, but problem {problem.name!r} has nu = {problem.nu}")
        return qp
    if not isinstance(qp, str):
        raise TypeError(f"qp: expected a solver name or a BoxQP, got {type(qp).__name__}")
    name = qp.strip().lower()
    if name == "clip":
        return ClipQP(P, lb, ub, **options)
    if name == "osqp":
        return OSQPQP(P, lb, ub, **options)
    if name == "exact":
        from .exact_qp import ExactQP

        return ExactQP(P, lb, ub, **options)
    if name.startswith("qpsolvers:"):
        name = name.split(":", 1)[1]
    known = _known_qpsolvers()
    if name not in known:
        raise ValueError(
            f"qp={qp!r}: unknown QP solver; use 'clip', 'exact', 'osqp' or one of the solvers qpsolvers knows: {known}"
        )
    return QpsolversQP(P, lb, ub, name, **options)
