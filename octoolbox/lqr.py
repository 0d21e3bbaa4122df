"""LQR at the target: the Riccati solution used as a reference and as the indirect solver's start.

The plain algebraic Riccati equation needs a stabilisable linearisation ``(A, B)``. Many
problems have a harmless uncontrollable mode: a quaternion's scalar part (fixed by the
unit norm, linearised ``dq0' = 0``), a unicycle's heading, a conserved quantity. :func:`lqr`
then falls back to an orthonormal controllability decomposition and solves the Riccati
equation on the part that the input moves (see :func:`lqr` for the cases).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from .exceptions import UnsupportedProblemError

__all__ = ["LQR", "check_final_conditions", "lqr"]

#: Relative rank tolerance of the controllability staircase: a new direction of the Krylov
#: space counts when its singular value exceeds this times ``||B||`` (first block) or
#: ``||A||`` (later blocks).
RANK_RTOL = 1e-10
#: An eigenvalue ``mu`` is *marginal* when ``|Re mu| <= MARGIN_RTOL * max(1, ||A||)``, stable
#: below, unstable above. The plain Riccati solution is accepted only when every closed-loop
#: eigenvalue lies below ``-MARGIN_RTOL * max(1, ||A||)``.
MARGIN_RTOL = 1e-8


@dataclass(frozen=True)
class LQR:
    """Infinite-horizon LQR of the problem linearised at ``(x_target, u_target)``.

    Attributes
    ----------
    P : ndarray, shape (nx, nx)
        Solution of ``A'P + PA - P B R^-1 B'P + Q = 0``; the value is ``1/2 dx'P dx`` and
        the co-state ``lam = P dx`` with ``dx = x - x_target``. With marginal uncontrollable
        modes (see :func:`lqr`) it solves the equation on the invariant subspace that leaves
        them out and is zero on their directions (``P @ marginal == 0``).
    K : ndarray, shape (nu, nx)
        Gain ``R^-1 B'P``; the LQR law is ``u = u_target - K (x - x_target)``.
    A, B : ndarray
        The linearisation.
    x_target : ndarray, shape (nx,)
    u_target : ndarray, shape (nu,)
        The target the problem was linearised at.
    uncontrollable : ndarray, shape (nx, k)
        Orthonormal basis of the orthogonal complement of the controllable subspace of
        ``(A, B)``: ``zu = uncontrollable.T @ (x - x_target)`` are the coordinates that no
        input moves (to first order). Stable modes come first, then marginal ones.
        Shape (nx, 0) when ``(A, B)`` is controllable (the default).
    uncontrollable_eigs : ndarray of complex, shape (k,)
        The eigenvalues of those modes, in the order of ``uncontrollable``'s columns.
    marginal : ndarray, shape (nx, m)
        The trailing ``m`` columns of ``uncontrollable``: the marginal modes
        (``|Re| <= tol``) that the LQR leaves alone. Shape (nx, 0) when there are none.
    """

    P: np.ndarray
    K: np.ndarray
    A: np.ndarray
    B: np.ndarray
    x_target: np.ndarray
    u_target: np.ndarray
    uncontrollable: np.ndarray = field(default=None)
    uncontrollable_eigs: np.ndarray = field(default=None)
    marginal: np.ndarray = field(default=None)

    def __post_init__(self) -> None:
        nx = np.shape(self.P)[0]
        if self.uncontrollable is None:
            object.__setattr__(self, "uncontrollable", np.zeros((nx, 0)))
        if self.uncontrollable_eigs is None:
            object.__setattr__(self, "uncontrollable_eigs", np.zeros(0, dtype=complex))
        if self.marginal is None:
            object.__setattr__(self, "marginal", np.zeros((nx, 0)))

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
        initial guess (the nonlinear closed loop under the LQR law may diverge). Marginal
        uncontrollable modes (see :attr:`marginal`) keep their initial offset.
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

    The problem is linearised at the target, ``dx' = A dx + B du``, and the cost weights
    ``Q`` and ``R`` are used as they are.

    1. The plain Riccati equation (``scipy.linalg.solve_continuous_are``) is tried first;
       when it succeeds and ``A - B K`` is Hurwitz, that solution is returned.
    2. Otherwise ``(A, B)`` is split by an orthonormal controllability staircase,
       ``z = T' dx = [zc; zu]``, ``T'AT = [[Acc, Acu], [0, Auu]]``, ``T'B = [Bc; 0]``, and
       the eigenvalues ``mu`` of ``Auu`` (the uncontrollable modes) decide, with
       ``tol = MARGIN_RTOL * max(1, ||A||)``:

       * some ``Re mu > tol`` (unstable): no feedback stabilises the target;
         :class:`UnsupportedProblemError` names the mode and the states it lives in;
       * all ``Re mu < -tol`` (strictly stable): the stabilising solution of the full
         Riccati equation exists; it is built from the reduced Riccati equation for
         ``(Acc, Bc)``, a Sylvester equation for the coupling block and a Lyapunov equation
         for the uncontrollable block (the value includes the decaying uncontrollable part);
       * some ``|Re mu| <= tol`` (marginal, e.g. an invariant): the infinite-horizon cost
         in those directions is not finite in general. The stable uncontrollable modes are
         ordered before the marginal ones (ordered Schur form of ``Auu``); the controllable
         and the stable uncontrollable directions span an ``A``-invariant subspace that
         contains the range of ``B``, and the Riccati equation is solved there (as in the
         strictly stable case) with ``Q`` projected onto it. ``P`` is zero on the marginal
         directions, so ``K = R^-1 B'P`` ignores them: the LQR acts on the controllable
         part and leaves the invariant alone (``A - B K`` keeps those eigenvalues).

    A marginal uncontrollable state cannot be steered to its target: a problem that pins it
    at ``T`` is solvable only from initial states where it already has its target value.

    Parameters
    ----------
    problem : ControlAffineProblem

    Returns
    -------
    LQR
        With :attr:`LQR.uncontrollable`, :attr:`LQR.uncontrollable_eigs` and
        :attr:`LQR.marginal` recording the decomposition.

    Raises
    ------
    UnsupportedProblemError
        If no stabilising solution exists: an uncontrollable unstable mode, or a controllable
        mode on the imaginary axis that ``Q`` does not see (the reduced Riccati equation
        then has no stabilising solution).
    """
    return _lqr_cached(problem)


@functools.lru_cache(maxsize=128)
def _lqr_cached(problem) -> LQR:
    pmp = problem.pmp
    A, B = pmp.A, pmp.B
    try:
        P = scipy.linalg.solve_continuous_are(A, B, problem.Q, problem.R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        reason = str(exc)
    else:
        P = 0.5 * (P + P.T)
        K = np.linalg.solve(problem.R, B.T @ P)
        if np.isfinite(P).all() and np.isfinite(K).all() and _max_real(A - B @ K) < -_margin(A):
            try:  # only recorded here (stable uncontrollable modes): never fails a working solve
                Tu, eigs, _, _ = _uncontrollable_part(A, B)
            except (np.linalg.LinAlgError, ValueError):  # pragma: no cover - defensive
                Tu, eigs = None, None
            return LQR(P=P, K=K, A=A, B=B, x_target=problem.x_target, u_target=problem.u_target,
                       uncontrollable=Tu, uncontrollable_eigs=eigs)
        reason = "its solution does not stabilise A - B K"
    return _lqr_decomposed(problem, np.asarray(A, dtype=float), np.asarray(B, dtype=float), reason)


# ----------------------------------------------------------------------- decomposition
def _margin(A: np.ndarray) -> float:
    return MARGIN_RTOL * max(1.0, float(np.linalg.norm(A, 2)) if np.size(A) else 1.0)


def _max_real(M: np.ndarray) -> float:
    return float(np.linalg.eigvals(M).real.max(initial=-np.inf)) if np.size(M) else -np.inf


def _controllable_basis(A: np.ndarray, B: np.ndarray, rtol: float = RANK_RTOL) -> np.ndarray:
    """Orthonormal basis of the controllable subspace of ``(A, B)``, shape (nx, r).

    A block Arnoldi (orthogonal staircase) iteration on the Krylov space
    ``[B, AB, A^2 B, ...]``: each block is ``A`` applied to the previous new directions,
    orthogonalised (twice) against the basis so far, and its rank decided by an SVD with the
    relative tolerance ``rtol`` (times ``||B||`` for the first block, ``||A||`` after).
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float).reshape(A.shape[0], -1)
    n = A.shape[0]
    norm_a = float(np.linalg.norm(A, 2)) if A.size else 0.0
    norm_b = float(np.linalg.norm(B, 2)) if B.size else 0.0
    V = np.zeros((n, 0))
    if norm_b == 0.0:
        return V
    new = _orth(B, rtol * norm_b)
    V = new
    while new.shape[1] and V.shape[1] < n and norm_a > 0.0:
        W = A @ new
        for _ in range(2):
            W = W - V @ (V.T @ W)
        new = _orth(W, rtol * norm_a)
        V = np.hstack([V, new])
    return V


def _orth(M: np.ndarray, tol: float) -> np.ndarray:
    U, s, _ = np.linalg.svd(M, full_matrices=False)
    return U[:, : int(np.count_nonzero(s > tol))]


def _schur_eigs(T: np.ndarray) -> np.ndarray:
    """Eigenvalues on the diagonal of a real quasi-triangular Schur form, in order."""
    n = T.shape[0]
    eigs = np.empty(n, dtype=complex)
    i = 0
    while i < n:
        if i + 1 < n and T[i + 1, i] != 0.0:
            eigs[i : i + 2] = np.linalg.eigvals(T[i : i + 2, i : i + 2])
            i += 2
        else:
            eigs[i] = T[i, i]
            i += 1
    return eigs


def _uncontrollable_part(A, B):
    """The controllability split of ``(A, B)``: ``(Tu, eigs, n_stable, Tc)``.

    ``Tc`` (nx, r) is an orthonormal basis of the controllable subspace, ``Tu`` (nx, k) one of
    its orthogonal complement, rotated by the ordered real Schur form of ``Auu = Tu'A Tu`` so
    that its first ``n_stable`` columns are the strictly stable modes; ``eigs`` (k,) are the
    eigenvalues of ``Auu`` in that order.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    n = A.shape[0]
    Tc = _controllable_basis(A, B)
    if Tc.shape[1] == n:
        return np.zeros((n, 0)), np.zeros(0, dtype=complex), 0, Tc
    Tu = scipy.linalg.null_space(Tc.T) if Tc.shape[1] else np.eye(n)
    Auu = Tu.T @ A @ Tu
    tol = _margin(A)

    def stable(re, im=0.0):  # real Schur: (re, im) in recent SciPy; complex value in older ones
        return bool(np.real(re) < -tol)

    S, Z, n_stable = scipy.linalg.schur(Auu, output="real", sort=stable)
    return Tu @ Z, _schur_eigs(S), int(n_stable), Tc


def _state_names(problem, v: np.ndarray) -> str:
    """The states a direction ``v`` (shape (nx,)) mostly lives in: ``x[i] (name)``."""
    weight = np.abs(v)
    idx = np.flatnonzero(weight >= 0.5 * weight.max())
    idx = idx[np.argsort(-weight[idx])]
    names = []
    for i in idx:
        try:
            name = str(problem.x[int(i)])
        except Exception:  # pragma: no cover - a problem-like object without symbols
            name = ""
        names.append(f"x[{int(i)}]" + (f" ({name})" if name else ""))
    return ", ".join(names)


def _lqr_decomposed(problem, A: np.ndarray, B: np.ndarray, reason: str) -> LQR:
    """The fallback of :func:`lqr` (case 2 there) after the plain Riccati equation failed."""
    Q, R = np.asarray(problem.Q, dtype=float), np.asarray(problem.R, dtype=float)
    tol = _margin(A)
    Tu, eigs, n_stable, Tc = _uncontrollable_part(A, B)
    r = Tc.shape[1]

    unstable = np.flatnonzero(eigs.real > tol)
    if unstable.size:
        Auu = Tu.T @ A @ Tu
        # a left eigenvector w of Auu gives y = Tu w, a left eigenvector of A with y'B = 0:
        # y'(x - x_target) grows like exp(mu t) whatever the input does
        mus, W = scipy.linalg.eig(Auu, left=True, right=False)
        parts = []
        for mu in eigs[unstable]:
            j = int(np.argmin(np.abs(mus - mu)))
            y = np.abs(Tu @ W[:, j])
            parts.append(f"eigenvalue {_fmt(mu)}, mostly in state(s) {_state_names(problem, y)}")
        raise UnsupportedProblemError(
            f"problem {problem.name!r}: the linearisation at the target has "
            f"{'an uncontrollable unstable mode' if unstable.size == 1 else f'{unstable.size} uncontrollable unstable modes'} "
            f"({'; '.join(parts)}): no input moves {'it' if unstable.size == 1 else 'them'} and "
            f"{'it grows' if unstable.size == 1 else 'they grow'}, so no stabilising feedback exists and the "
            f"Riccati equation has no stabilising solution (the plain solver said: {reason}); give that "
            "state an input that reaches it, or free that state at T or remove it from the problem"
        )

    Ts, Tm = Tu[:, :n_stable], Tu[:, n_stable:]
    Tcs = np.hstack([Tc, Ts])

    S_full = B @ np.linalg.solve(R, B.T)
    Acc, Acs, Ass = Tc.T @ A @ Tc, Tc.T @ A @ Ts, Ts.T @ A @ Ts
    Qcc, Qcs, Qss = Tc.T @ Q @ Tc, Tc.T @ Q @ Ts, Ts.T @ Q @ Ts
    Bc = Tc.T @ B
    Scc = Tc.T @ S_full @ Tc
    if r:
        try:
            Pcc = scipy.linalg.solve_continuous_are(Acc, Bc, Qcc, R)
        except (np.linalg.LinAlgError, ValueError) as exc:
            Pcc, sub_reason = None, str(exc)
        else:
            Pcc = 0.5 * (Pcc + Pcc.T)
            sub_reason = "its solution does not stabilise the controllable part"
        if Pcc is None or not np.isfinite(Pcc).all() or _max_real(Acc - Scc @ Pcc) >= -tol:
            raise UnsupportedProblemError(_undetectable_message(problem, Acc, Qcc, Tc, tol, sub_reason))
    else:
        Pcc = np.zeros((0, 0))
    Acl_c = Acc - Scc @ Pcc
    if n_stable:
        # (cs) block: Acl_c' Pcs + Pcs Ass = -(Pcc Acs + Qcs)
        Pcs = scipy.linalg.solve_sylvester(Acl_c.T, Ass, -(Pcc @ Acs + Qcs)) if r else np.zeros((0, n_stable))
        # (ss) block: Ass' Pss + Pss Ass = -(Qss + Acs'Pcs + Pcs'Acs - Pcs' Scc Pcs)
        rhs = Qss + Acs.T @ Pcs + Pcs.T @ Acs - Pcs.T @ Scc @ Pcs
        Pss = scipy.linalg.solve_continuous_lyapunov(Ass.T, -0.5 * (rhs + rhs.T))
        P1 = np.block([[Pcc, Pcs], [Pcs.T, Pss]])
    else:
        P1 = Pcc
    P = Tcs @ P1 @ Tcs.T
    P = 0.5 * (P + P.T)
    K = np.linalg.solve(R, B.T @ P)
    if not (np.isfinite(P).all() and np.isfinite(K).all()):  # pragma: no cover - defensive
        raise UnsupportedProblemError(
            f"problem {problem.name!r}: the Riccati solution on the stabilisable part of the linearisation "
            "is not finite; check the scaling of A, B, Q and R"
        )
    return LQR(P=P, K=K, A=A, B=B, x_target=problem.x_target, u_target=problem.u_target,
               uncontrollable=Tu, uncontrollable_eigs=eigs, marginal=Tm)


def _fmt(mu: complex) -> str:
    mu = complex(mu)
    return f"{mu.real:.4g}" if mu.imag == 0.0 else f"{mu.real:.4g}{mu.imag:+.4g}j"


def _undetectable_message(problem, Acc, Qcc, Tc, tol, reason) -> str:
    """The error for a controllable part whose Riccati equation has no stabilising solution:
    names the imaginary-axis modes that ``Q`` does not see (PBH test), where there are any."""
    mus, V = np.linalg.eig(Acc)
    q_scale = max(float(np.linalg.norm(Qcc, 2)), 1e-300)
    unseen: list[str] = []
    for j, mu in enumerate(mus):
        v = V[:, j] / np.linalg.norm(V[:, j])
        if abs(mu.real) <= tol and np.linalg.norm(Qcc @ v) <= 1e-8 * q_scale:
            text = f"eigenvalue {_fmt(mu)}, mostly in state(s) {_state_names(problem, np.abs(Tc @ v))}"
            if text not in unseen:  # a Jordan chain repeats its eigenvector
                unseen.append(text)
    where = (f" (not asymptotically stable and unseen by Q: {'; '.join(unseen)})" if unseen else "")
    return (
        f"problem {problem.name!r}: the Riccati equation at the target has no stabilising solution "
        f"({reason}): the linearisation is not detectable through Q{where}; weight that state in Q "
        "(make (Q, A) detectable) or make the mode asymptotically stable"
    )


@functools.lru_cache(maxsize=128)
def _pinned_unsteerable(problem):
    Tu, eigs, _, _ = _uncontrollable_part(problem.pmp.A, problem.pmp.B)
    if Tu.shape[1] == 0 or not problem.fixed_final.any():
        return None
    free = ~problem.fixed_final
    # directions no input moves (to first order) that lie on pinned states only
    combos = scipy.linalg.null_space(Tu[free, :]) if free.any() else np.eye(Tu.shape[1])
    if combos.shape[1] == 0:
        return None
    v = Tu @ combos[:, 0]
    return int(np.argmax(np.abs(v))), v


def check_final_conditions(problem) -> None:
    """Refuse pinned final states that the problem cannot steer near its target.

    A state pinned at ``T`` (``fixed_final``) along a direction that no input moves to first
    order at the target (an uncontrollable mode of the linearisation, e.g. a quaternion's
    scalar part, fixed by the unit norm) makes the end conditions rank-deficient: IPOPT then
    stays in its restoration phase and ``solve_bvp``'s Newton steps are singular. Both
    solvers call this first.

    Raises
    ------
    UnsupportedProblemError
        Naming the state to free, with the ``fixed_final`` that frees it.
    """
    found = _pinned_unsteerable(problem)
    if found is None:
        return
    i, v = found
    fixed = [bool(f) for f in problem.fixed_final]
    fixed[i] = False
    raise UnsupportedProblemError(
        f"problem {problem.name!r}: state {_state_names(problem, v)} is pinned at T, but no input "
        "moves it near the target (an uncontrollable mode of the linearisation, e.g. a state fixed by an "
        "invariant such as a unit norm), so the end conditions x(T) = x_target are rank-deficient and neither "
        f"solver would converge; free that state at T: fixed_final={fixed} (add a terminal_cost to still weight it)"
    )
