r"""Pontryagin's minimum principle, derived symbolically from a problem.

For :math:`H(x, u, \lambda) = L(x, u) + \lambda^\top (f(x) + g(x) u)` with the
quadratic running cost of :class:`~octoolbox.ControlAffineProblem`:

* state/co-state ODE: :math:`\dot x = \partial H / \partial\lambda`,
  :math:`\dot\lambda = -\partial H / \partial x`;
* conditions at ``T``: :math:`x_i(T) = x_{t,i}` for a pinned state, the transversality
  condition :math:`\lambda_i(T) = (S (x(T) - x_t))_i` for a free one;
* unconstrained law: :math:`u^* = u_t - R^{-1} g(x)^\top \lambda`;
* argmin-H box QP: :math:`\min_u \tfrac12 u^\top P u + q^\top u` with
  :math:`P = R`, :math:`q = g(x)^\top\lambda - R u_t`, :math:`u_{min} \le u \le u_{max}`;
* saturated law (exact argmin for diagonal ``R``): per-input clip of :math:`u^*`,
  and a smooth version used by the constrained indirect solve's continuation.

Every function is a CasADi ``Function`` of column vectors. Calling one with
``m`` columns (shape ``(n, m)``) evaluates it column by column, which is how
the solvers batch; ``fun.map(m)`` gives the same explicitly.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .exceptions import UnsupportedProblemError

__all__ = ["PMPConditions", "derive_pmp", "smooth_clip"]


def smooth_clip(v: ca.SX, lo: np.ndarray, hi: np.ndarray, eps: ca.SX) -> ca.SX:
    """Smooth, per-entry approximation of ``clip(v, lo, hi)``.

    The error is at most ``eps * scale / 2`` at a bound and decays like
    ``eps**2 / distance`` away from it; ``eps -> 0`` gives the exact clip.
    Infinite bounds are respected (one-sided or no smoothing).
    """
    out = []
    for i in range(v.shape[0]):
        lo_i, hi_i, vi = float(lo[i]), float(hi[i]), v[i]
        fin_lo, fin_hi = np.isfinite(lo_i), np.isfinite(hi_i)
        scale = (hi_i - lo_i) if (fin_lo and fin_hi and hi_i > lo_i) else max(1.0, abs(lo_i) if fin_lo else 0.0, abs(hi_i) if fin_hi else 0.0)
        e2 = (eps * scale) ** 2
        if fin_lo and fin_hi:
            out.append(0.5 * (lo_i + hi_i) + 0.5 * (ca.sqrt((vi - lo_i) ** 2 + e2) - ca.sqrt((vi - hi_i) ** 2 + e2)))
        elif fin_lo:
            out.append(0.5 * (vi + lo_i + ca.sqrt((vi - lo_i) ** 2 + e2)))
        elif fin_hi:
            out.append(0.5 * (vi + hi_i - ca.sqrt((vi - hi_i) ** 2 + e2)))
        else:
            out.append(vi)
    return ca.vertcat(*out)


@dataclass(frozen=True, eq=False)
class PMPConditions:
    """The PMP conditions of one problem as CasADi Functions (built by :func:`derive_pmp`).

    Attributes
    ----------
    H : Function (x, u, lam) -> scalar
        The Hamiltonian.
    L : Function (x, u) -> scalar
        The running cost.
    dynamics : Function (x, u) -> xdot
    f, g : Function x -> f(x) (nx, 1), x -> g(x) (nx, nu)
    lam_dot : Function (x, u, lam) -> -dH/dx
        The co-state equation for a given input.
    u_unconstrained : Function (x, lam) -> u*
    qp_q : Function (x, lam) -> q
        Linear term of the argmin-H box QP; its Hessian is ``P = R``.
    u_saturated : Function (x, lam) -> clip(u*, u_min, u_max)
        Exact argmin of H only for diagonal ``R`` (see ``saturated_is_exact``).
    u_smooth : Function (x, lam, eps) -> smooth clip of u*
    ode, ode_jac : Function y -> [xdot; lam_dot], y -> d/dy, with y = [x; lam] and u = u*
        The canonical (state/co-state) system under the unconstrained law.
    ode_smooth, ode_smooth_jac : Function (y, eps) -> ..., under the smoothed saturated law.
    cost_rate, cost_rate_smooth : Function y (, eps) -> L(x, u(x, lam))
    ode_u : Function (y, u) -> (ydot, dydot/dy, dydot/du)
        The canonical system for a given input (the box-QP law of a non-diagonal ``R``).
    rate_u : Function (y, u) -> L(x, u)
    box_residual : Function (y, u, eps) -> (F, dF/du, dF/dy)
    box_F : Function (y, u, eps) -> F (the same residual alone, for line searches)
        The smoothed box-QP law of any positive definite ``R``: its input solves
        ``F = u - smooth_clip(u - D^-1 (R u + q(y)), eps) = 0`` with ``D = diag(R)``. At
        ``eps = 0`` this is the projected-gradient fixed point, i.e. the KKT conditions of the
        argmin-H box QP; for a diagonal ``R`` it is ``u = smooth_clip(u*)``, ``u_smooth``.
    A, B : ndarray
        Linearisation at the target, for the LQR start.
    final_dx, final_dlam : ndarray, shape (nx, nx)
        The conditions at ``T``, ``final_dx (x(T) - x_t) + final_dlam lam(T) = 0``: row ``i``
        is ``x_i(T) = x_{t,i}`` for a pinned state and the transversality condition
        ``lam_i(T) = (S (x(T) - x_t))_i`` for a free one.
    """

    nx: int
    nu: int
    P: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    saturated_is_exact: bool
    H: ca.Function
    L: ca.Function
    dynamics: ca.Function
    f: ca.Function
    g: ca.Function
    lam_dot: ca.Function
    u_unconstrained: ca.Function
    qp_q: ca.Function
    u_saturated: ca.Function
    u_smooth: ca.Function
    ode: ca.Function
    ode_jac: ca.Function
    ode_smooth: ca.Function
    ode_smooth_jac: ca.Function
    cost_rate: ca.Function
    cost_rate_smooth: ca.Function
    ode_u: ca.Function
    rate_u: ca.Function
    box_residual: ca.Function
    box_F: ca.Function
    A: np.ndarray
    B: np.ndarray
    final_dx: np.ndarray
    final_dlam: np.ndarray

    def final_residual(self, x_T: np.ndarray, lam_T: np.ndarray, x_target: np.ndarray) -> np.ndarray:
        """The conditions at ``T`` (see ``final_dx``), shape (nx,); zero at a solution."""
        return self.final_dx @ (np.asarray(x_T, dtype=float) - x_target) + self.final_dlam @ np.asarray(lam_T, dtype=float)

    def require_exact_saturation(self, what: str) -> None:
        """Raise :class:`UnsupportedProblemError` unless the per-input clip is the argmin of H."""
        if not self.saturated_is_exact:
            raise UnsupportedProblemError(
                f"{what}: needs a diagonal R, because only then is the per-input clip of u* the "
                "argmin of H over the box; got a non-diagonal R. Use the box QP (octoolbox's OSQP "
                "controller) or the direct solver for this problem"
            )


def derive_pmp(problem) -> PMPConditions:
    """Derive the PMP conditions of ``problem`` (see the module docstring).

    ``problem.pmp`` caches the result; call that instead of this in loops.
    """
    x, u = problem.x, problem.u
    nx, nu = problem.nx, problem.nu
    lam = ca.SX.sym("lam", nx)
    eps = ca.SX.sym("eps")
    Q, R = ca.DM(problem.Q), ca.DM(problem.R)
    xt, ut = ca.DM(problem.x_target), ca.DM(problem.u_target)
    f_expr, g_expr = problem.f_expr, problem.g_expr
    dx, du = x - xt, u - ut
    L_expr = 0.5 * ca.dot(dx, ca.mtimes(Q, dx)) + 0.5 * ca.dot(du, ca.mtimes(R, du))
    xdot = f_expr + ca.mtimes(g_expr, u)
    H_expr = L_expr + ca.dot(lam, xdot)
    lam_dot_expr = -ca.gradient(H_expr, x)

    R_inv = np.linalg.inv(problem.R)
    # densify: where an input enters no equation (a structurally zero column of g, u_t = 0)
    # its entry of u* is a structural zero, and substituting u* for u would fail
    u_star = ca.densify(ut - ca.mtimes(ca.DM(R_inv), ca.mtimes(g_expr.T, lam)))
    q_expr = ca.mtimes(g_expr.T, lam) - ca.mtimes(R, ut)
    u_sat = ca.fmin(ca.fmax(u_star, ca.DM(problem.u_min)), ca.DM(problem.u_max))
    u_sm = smooth_clip(u_star, problem.u_min, problem.u_max, eps)

    y = ca.vertcat(x, lam)

    def canonical(u_law):
        rhs = ca.substitute(ca.vertcat(xdot, lam_dot_expr), u, u_law)
        return rhs, ca.jacobian(rhs, y), ca.substitute(L_expr, u, u_law)

    rhs, rhs_jac, rate = canonical(u_star)
    rhs_s, rhs_s_jac, rate_s = canonical(u_sm)
    rhs_u = ca.vertcat(xdot, lam_dot_expr)
    d_inv = ca.DM(1.0 / np.diag(problem.R))
    F_box = u - smooth_clip(u - d_inv * (ca.mtimes(R, u) + q_expr), problem.u_min, problem.u_max, eps)

    A = ca.Function("A", [x, u], [ca.jacobian(xdot, x)])(xt, ut)
    B = ca.Function("B", [x], [g_expr])(xt)

    pinned = problem.fixed_final
    final_dx = np.where(pinned[:, None], np.eye(nx), -problem.terminal_cost)
    final_dlam = np.diag((~pinned).astype(float))

    fn = ca.Function
    return PMPConditions(
        nx=nx,
        nu=nu,
        P=problem.R,
        lb=problem.u_min,
        ub=problem.u_max,
        saturated_is_exact=problem.R_is_diagonal,
        H=fn("H", [x, u, lam], [H_expr], ["x", "u", "lam"], ["H"]),
        L=fn("L", [x, u], [L_expr], ["x", "u"], ["L"]),
        dynamics=fn("dynamics", [x, u], [xdot], ["x", "u"], ["xdot"]),
        f=fn("f", [x], [f_expr], ["x"], ["f"]),
        g=fn("g", [x], [g_expr], ["x"], ["g"]),
        lam_dot=fn("lam_dot", [x, u, lam], [lam_dot_expr], ["x", "u", "lam"], ["lam_dot"]),
        u_unconstrained=fn("u_unconstrained", [x, lam], [u_star], ["x", "lam"], ["u"]),
        qp_q=fn("qp_q", [x, lam], [q_expr], ["x", "lam"], ["q"]),
        u_saturated=fn("u_saturated", [x, lam], [u_sat], ["x", "lam"], ["u"]),
        u_smooth=fn("u_smooth", [x, lam, eps], [u_sm], ["x", "lam", "eps"], ["u"]),
        ode=fn("ode", [y], [rhs], ["y"], ["ydot"]),
        ode_jac=fn("ode_jac", [y], [rhs_jac], ["y"], ["dydot_dy"]),
        ode_smooth=fn("ode_smooth", [y, eps], [rhs_s], ["y", "eps"], ["ydot"]),
        ode_smooth_jac=fn("ode_smooth_jac", [y, eps], [rhs_s_jac], ["y", "eps"], ["dydot_dy"]),
        cost_rate=fn("cost_rate", [y], [rate], ["y"], ["L"]),
        cost_rate_smooth=fn("cost_rate_smooth", [y, eps], [rate_s], ["y", "eps"], ["L"]),
        ode_u=fn("ode_u", [y, u], [rhs_u, ca.jacobian(rhs_u, y), ca.jacobian(rhs_u, u)], ["y", "u"],
                 ["ydot", "dydot_dy", "dydot_du"]),
        rate_u=fn("rate_u", [y, u], [L_expr], ["y", "u"], ["L"]),
        box_residual=fn("box_residual", [y, u, eps], [F_box, ca.jacobian(F_box, u), ca.jacobian(F_box, y)],
                        ["y", "u", "eps"], ["F", "dF_du", "dF_dy"]),
        box_F=fn("box_F", [y, u, eps], [F_box], ["y", "u", "eps"], ["F"]),
        A=np.array(A, dtype=float),
        B=np.array(B, dtype=float).reshape(nx, nu),
        final_dx=final_dx,
        final_dlam=final_dlam,
    )
