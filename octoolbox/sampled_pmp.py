r"""The discrete-time optimality conditions of the sampled problem, derived from a problem.

The sampled problem is the one :func:`~octoolbox.sampled_data_optimum` solves: inputs held
over each sample, ``x_{k+1} = Phi(x_k, u_k)``, stage cost ``l(x_k, u_k)`` (the running cost
integrated over the sample), both from the *same* RK4 step as the simulator
(:func:`~octoolbox.simulate.zoh_step_function`, ``substeps`` RK4 steps over ``dt``), a free
final state and a terminal cost :math:`\tfrac12 (x_K - x_t)^\top S (x_K - x_t)` (none for the
sampled-data limit; the discrete LQR's value, :func:`discrete_lqr`, for training data). Its
discrete minimum principle, with
:math:`h_k(u) = l(x_k, u) + p_{k+1}^\top \Phi(x_k, u)`:

* input: :math:`u_k = \arg\min_{u_{min} \le u \le u_{max}} h_k(u)` (first-order conditions;
  at an interior optimum :math:`\nabla_u h_k = 0`);
* co-state recursion: :math:`p_k = \partial_x [l(x_k, u_k) + p_{k+1}^\top \Phi(x_k, u_k)]`,
  :math:`p_K = S (x_K - x_t)`; then :math:`p_k = \nabla V_k(x_k)`, the gradient of the optimal
  cost-to-go from sample ``k`` (so :math:`p_0 = dJ^*/dx_0`).

**The box QP** (:attr:`SampledConditions.qp`) is the second-order model of :math:`h` in ``u``
at the current state ``x`` and the predicted ``p = p_{k+1}``. It is built on the *model* of the
sample, :math:`\hat\Phi, \hat l`: ``model_substeps`` RK4 steps over ``dt`` (default 1) instead
of the data's ``substeps`` (10): a step of the controller must cost about what the continuous
law costs, and ten RK4 steps with their first and second derivatives in ``u`` cost 3,700
CasADi instructions on paper_1d, 31,000 on the cart-pole and 133,000 on attitude. RK4 is
fourth order, so the model's inputs converge to the exact sampled QP's like
``model_substeps**-4``; with one step, at the sampled optimum's own ``p_{k+1}`` (measured):
paper_1d in its training box ``|du| <= 4e-2`` (8e-4 of ``max |u|``), at ``x = -10`` 0.88 of
154, the cart-pole in its box 6e-4 of ``max |u|``, attitude 2e-8. A closed loop's cost is
second order in the input error, so this costs some 1e-6 of ``J`` (the network's own error is
far larger); ``model_substeps=substeps`` gives the exact QP (``newton=2``: 1e-9 of ``u``).

The model is expanded about a point :math:`\bar u` that starts at the continuous-time law
evaluated at the discrete co-state,

.. math:: u^{(0)} = \mathrm{clip}(u_t - R^{-1} g(x)^\top p,\ u_{min}, u_{max})

(:attr:`~octoolbox.PMPConditions.u_saturated`), and takes ``newton`` clipped (chord) Newton
steps :math:`u^{(j+1)} = \mathrm{clip}(u^{(j)} - P^{-1} \nabla_u \hat h(u^{(j)}))` (default 1),
:math:`\bar u = u^{(newton)}`, all with the one Hessian ``P`` below. For control-affine dynamics
:math:`\Phi = x + dt (f + g u) + O(dt^2)` and :math:`l = dt\,L(x, u) + O(dt^2)`, so
:math:`\nabla_u h = dt (R (u - u_t) + g^\top p) + O(dt^2)` and :math:`u^{(0)}` is the
minimiser up to :math:`O(dt)`. That holds while :math:`dt \|\partial_x f\|` is small; far
from the target it is not (paper_1d at ``x = -10``: :math:`dt\,f'(x) = 1.05`, and
:math:`u^{(0)}` lies 56 below the sampled optimum's input of 154): there the Newton steps
matter (exact model: the QP's answer is off by 2.3 with ``newton=0``, 0.18 with ``newton=1``,
1.4e-2 with ``newton=2``; one-step model: 2.7, 0.88, 0.77, its own error). The QP is

.. math:: \min_{u_{min} \le u \le u_{max}} \tfrac12 u^\top P u + q^\top u,\qquad
          q = \nabla_u \hat h(x, \bar u, p) - P \bar u,

whose argmin is the fixed point of the (projected) Newton iteration: where the iteration has
converged it is the model's exact box-constrained minimiser, whatever ``P``. ``P`` is
``hessian=``:

* ``"model"`` (the default for ``nu = 1``): the **exact** Hessian of :math:`\hat h` in ``u`` at
  :math:`u^{(0)}` (all of :math:`\nabla^2_u \hat l` and :math:`\sum_i p_i \nabla^2_u
  \hat\Phi_i`, forward-over-reverse AD through the RK4 steps), not a Gauss-Newton one. In
  powers of ``dt``, for the quadratic cost: :math:`dt R` (the continuous law's Hessian),
  then :math:`O(dt^2)` from :math:`p^\top \nabla^2_u \Phi`, the term :math:`dt^2\,p^\top
  (\partial_x g\, u)` of a state-dependent ``g`` (zero for a constant ``g``), then
  :math:`O(dt^3)`: :math:`\tfrac{dt^3}3 (g^\top Q g + \sum_i p_i\, g^\top \nabla^2_x f_i\, g)`
  and its kin: small near the target and large where the co-state is. Where it is not
  positive definite it is replaced by :math:`dt R`, so the QP always has a unique solution
  (``qp`` returns which, ``convex``).
* ``"leading"`` (the default for ``nu > 1``, where the exact Hessian costs ``nu`` more
  derivative sweeps, three times the gradient's on attitude): :math:`P = dt R`, the leading
  term; the chord steps then converge like :math:`\|I - (dt R)^{-1} \nabla^2_u h\|^j`. On
  attitude (inputs to 2e-8 of ``max |u|`` with ``newton=1``) and the cart-pole (1e-3) that is
  fast; on paper_1d at ``x = -5`` (:math:`dt^2 |p|` large) it is 3e-3.

Where ``P`` is a positive multiple ``c R`` of ``R`` (always for ``nu = 1``, and for
``"leading"``), the box QP has the argmin of the continuous-time one, :math:`\tfrac12 u^\top R
u + (q / c)^\top u`: :attr:`SampledConditions.qp_R` gives that linear term, and every backend
of the continuous QP (clip, exact, OSQP set up once, qpsolvers) solves it unchanged, with no
matrix update per step. ``hessian_is_proportional`` says whether it exists.

``P`` is diagonal for every state exactly when its off-diagonal entries are structural zeros
(``hessian_is_diagonal``; always for ``nu = 1``): then the per-input clip of ``-q / diag(P)``
is the exact box-QP argmin.

Every function is a CasADi ``Function`` of column vectors, built once per
``(problem, dt, substeps)`` and cached (:func:`sampled_conditions`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .simulate import zoh_step_function
from .validation import check_substeps, is_diagonal, is_integer

__all__ = ["SampledConditions", "data_inputs", "discrete_lqr", "sampled_conditions"]


@dataclass(frozen=True, eq=False)
class SampledConditions:
    """The sampled problem's discrete optimality conditions (built by :func:`sampled_conditions`).

    Attributes
    ----------
    nx, nu, dt, substeps
        Sizes, the sample time and RK4 steps per sample (of ``Phi``, ``l``, ``h`` and their
        derivatives: the data's).
    newton : int
        Clipped chord-Newton steps from the continuous law to the QP's expansion point.
    model_substeps : int
        RK4 steps per sample of the QP's model (``u_expand``, ``qp``, ``qp_R``).
    hessian : str
        ``"model"`` or ``"leading"``: the QP's Hessian (module docstring).
    step : Function (x, u) -> (x_next, cost)
        The zero-order-hold step, :func:`~octoolbox.simulate.zoh_step_function` (shared).
    Phi : Function (x, u) -> x_next (nx, 1)
        The sample map.
    l : Function (x, u) -> scalar
        The stage cost, the running cost integrated over the sample.
    Phi_u : Function (x, u) -> dPhi/du (nx, nu)
    l_u : Function (x, u) -> dl/du (nu, 1)
    h : Function (x, u, p) -> l(x, u) + p' Phi(x, u)
        The discrete Hamiltonian, ``p`` the next sample's co-state ``p_{k+1}``.
    h_u, h_uu : Function (x, u, p) -> gradient (nu, 1), Hessian (nu, nu) of h in u
    costate : Function (x, u, p) -> p_k (nx, 1)
        The co-state recursion ``p_k = d/dx [l(x_k, u_k) + p_{k+1}' Phi(x_k, u_k)]`` with
        ``p = p_{k+1}``; ``p_K = S (x_K - x_t)`` at the end (``S`` the terminal weight).
    u_expand : Function (x, p) -> u_bar (nu, 1)
        The expansion point of the QP (the continuous law at the discrete co-state, clipped,
        then ``newton`` clipped Newton steps of the model).
    qp : Function (x, p) -> (P (nu, nu), q (nu, 1), convex (scalar, 1 or 0))
        The box QP's data ``min 1/2 u'P u + q'u`` over the input box (module docstring).
    qp_R : Function (x, p) -> q_R (nu, 1), or None
        Where ``P = c R`` (``hessian_is_proportional``): ``q / c``, the linear term of the box
        QP with the continuous law's Hessian ``R`` and the same argmin.
    hessian_is_diagonal : bool
        Whether ``P`` is structurally diagonal (then clipping is the exact argmin).
    hessian_is_proportional : bool
        Whether ``P`` is a positive multiple of ``R`` for every state (``nu = 1``, or
        ``hessian="leading"``).
    P_fallback : ndarray, shape (nu, nu)
        ``dt R``, the Hessian used where the exact one is not positive definite.
    target : tuple
        ``(x_target, u_target)`` of the problem.
    fingerprint : str
        The fingerprint of the problem (with its bounds) the conditions were built for.
    u_min, u_max : ndarray, shape (nu,)
        Its input box (the QP's).
    """

    nx: int
    nu: int
    dt: float
    substeps: int
    newton: int
    model_substeps: int
    hessian: str
    step: ca.Function
    Phi: ca.Function
    l: ca.Function
    Phi_u: ca.Function
    l_u: ca.Function
    h: ca.Function
    h_u: ca.Function
    h_uu: ca.Function
    costate: ca.Function
    u_expand: ca.Function
    qp: ca.Function
    qp_R: ca.Function | None
    hessian_is_diagonal: bool
    hessian_is_proportional: bool
    P_fallback: np.ndarray
    target: tuple
    fingerprint: str
    u_min: np.ndarray
    u_max: np.ndarray

    def argmin(self, x: np.ndarray, p: np.ndarray) -> np.ndarray:
        """The box QP's argmin at many states: ``x``, ``p`` shape (S, nx) -> ``u`` (S, nu).

        Raises
        ------
        ValueError
            A ``P`` that is not diagonal with finite bounds (no closed form here; the
            controller's QP backends solve that case).
        """
        x, p = np.atleast_2d(np.asarray(x, dtype=float)), np.atleast_2d(np.asarray(p, dtype=float))
        S, nu = x.shape[0], self.nu
        P, q, _ = self.qp.map(S)(x.T, p.T)
        P = np.asarray(P, dtype=float).reshape(nu, S, nu).transpose(1, 0, 2)
        q = np.asarray(q, dtype=float).T.reshape(S, nu)
        bounded = bool(np.isfinite(self.u_min).any() or np.isfinite(self.u_max).any())
        if self.hessian_is_diagonal:
            u = -q / np.diagonal(P, axis1=1, axis2=2)
        elif not bounded:
            u = -np.linalg.solve(P, q[..., None])[..., 0]
        else:
            raise ValueError(
                "argmin: this sampled QP's Hessian is not diagonal and the inputs are bounded, so its argmin has no "
                "closed form here; solve it per state with a box-QP backend (octoolbox.control.make_box_qp)"
            )
        return np.clip(u, self.u_min, self.u_max)

    def linearisation(self) -> tuple[np.ndarray, ...]:
        """``(A, B, Q, R, S)`` of the sampled problem at the target: ``A = dPhi/dx`` (nx, nx),
        ``B = dPhi/du`` (nx, nu) and the stage cost's Hessian blocks ``Q = l_xx``, ``R = l_uu``,
        ``S = l_xu`` (nx, nu), so that ``l ~ 1/2 dx'Q dx + dx'S du + 1/2 du'R du``: the data of
        the discrete LQR (``scipy.linalg.solve_discrete_are(A, B, Q, R, s=S)``), whose
        ``P dx`` is the discrete co-state ``p`` near the target."""
        xt, ut = (np.asarray(v, dtype=float) for v in self.target)
        x, u = ca.SX.sym("x", self.nx), ca.SX.sym("u", self.nu)
        Phi, l = self.Phi(x, u), self.l(x, u)
        w = ca.vertcat(x, u)
        H = ca.hessian(l, w)[0]
        out = ca.Function("lin", [x, u], [ca.jacobian(Phi, x), ca.jacobian(Phi, u), H])(xt, ut)
        A, B, Hw = (np.array(ca.densify(v), dtype=float) for v in out)
        n = self.nx
        return A, B.reshape(n, self.nu), Hw[:n, :n], Hw[n:, n:], Hw[:n, n:]


def _positive_definite(H: ca.SX, nu: int) -> ca.SX:
    """1 where the symmetric ``H`` is positive definite, else 0 (leading minors, small nu)."""
    ok = ca.SX(1)
    for m in range(1, nu + 1):
        ok = ca.logic_and(ok, ca.det(H[:m, :m]) > 0)
    return ok


@functools.lru_cache(maxsize=32)
def _conditions(problem, dt: float, substeps: int, newton: int, model_substeps: int, hessian: str) -> SampledConditions:
    nx, nu = problem.nx, problem.nu
    step = zoh_step_function(problem, dt, substeps)
    x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("p", nx)
    Phi_e, l_e = step(x, u)
    h_e = l_e + ca.dot(p, Phi_e)
    h_u_e, h_uu_e = ca.gradient(h_e, u), ca.hessian(h_e, u)[0]
    costate_e = ca.gradient(h_e, x)

    R = np.asarray(problem.R, dtype=float)
    P_fb = float(dt) * R
    # the QP's model of the sample: model_substeps RK4 steps (module docstring)
    model = step if model_substeps == substeps else zoh_step_function(problem, dt, model_substeps)
    Phi_m, l_m = model(x, u)
    h_m = l_m + ca.dot(p, Phi_m)
    grad_m = ca.Function("model_h_u", [x, u, p], [ca.gradient(h_m, u)])

    u0 = ca.densify(problem.pmp.u_saturated(x, p))
    if hessian == "model":  # the model's exact Hessian at u0 where it is positive definite, else dt R
        H_m = ca.hessian(h_m, u)[0]
        diagonal = is_diagonal(H_m) and is_diagonal(R)
        H0 = ca.substitute(H_m, u, u0)
        convex = _positive_definite(H0, nu)
        P_e = ca.densify(ca.if_else(convex, H0, ca.DM(P_fb)))
    else:
        P_e, convex, diagonal = ca.DM(P_fb), ca.SX(1), is_diagonal(R)
    lb, ub = ca.DM(problem.u_min), ca.DM(problem.u_max)
    u_bar = u0
    for _ in range(newton):  # clipped chord-Newton steps move the expansion point towards the argmin
        u_bar = ca.fmin(ca.fmax(u_bar - ca.solve(P_e, grad_m(x, u_bar, p)), lb), ub)
    q_e = ca.densify(grad_m(x, u_bar, p) - ca.mtimes(P_e, u_bar))
    proportional = nu == 1 or hessian == "leading"
    if not proportional:
        q_R = None
    elif hessian == "leading":
        q_R = q_e / float(dt)
    else:  # nu = 1: P = (P / R) R
        q_R = q_e * (float(R[0, 0]) / P_e)

    fn = ca.Function
    return SampledConditions(
        nx=nx, nu=nu, dt=float(dt), substeps=int(substeps), newton=int(newton), model_substeps=int(model_substeps),
        hessian=hessian, step=step,
        Phi=fn("Phi", [x, u], [Phi_e], ["x", "u"], ["x_next"]),
        l=fn("l", [x, u], [l_e], ["x", "u"], ["l"]),
        Phi_u=fn("Phi_u", [x, u], [ca.densify(ca.jacobian(Phi_e, u))], ["x", "u"], ["dPhi_du"]),
        l_u=fn("l_u", [x, u], [ca.densify(ca.gradient(l_e, u))], ["x", "u"], ["dl_du"]),
        h=fn("h", [x, u, p], [h_e], ["x", "u", "p"], ["h"]),
        h_u=fn("h_u", [x, u, p], [ca.densify(h_u_e)], ["x", "u", "p"], ["h_u"]),
        h_uu=fn("h_uu", [x, u, p], [ca.densify(h_uu_e)], ["x", "u", "p"], ["h_uu"]),
        costate=fn("costate", [x, u, p], [ca.densify(costate_e)], ["x", "u", "p"], ["p_k"]),
        u_expand=fn("u_expand", [x, p], [ca.densify(u_bar)], ["x", "p"], ["u_bar"]),
        qp=fn("sampled_qp", [x, p], [ca.densify(P_e), q_e, convex], ["x", "p"], ["P", "q", "convex"]),
        qp_R=None if q_R is None else fn("sampled_qp_R", [x, p], [ca.densify(q_R)], ["x", "p"], ["q_R"]),
        hessian_is_diagonal=bool(diagonal),
        hessian_is_proportional=proportional,
        P_fallback=P_fb,
        target=(tuple(np.asarray(problem.x_target, dtype=float)), tuple(np.asarray(problem.u_target, dtype=float))),
        fingerprint=problem.fingerprint,
        u_min=np.array(problem.u_min, dtype=float), u_max=np.array(problem.u_max, dtype=float),
    )


def sampled_conditions(problem, dt: float | None = None, substeps: int = 10, *, newton: int = 1,
                       model_substeps: int = 1, hessian: str | None = None) -> SampledConditions:
    """The discrete optimality conditions of ``problem`` sampled at ``dt`` (module docstring).

    Parameters
    ----------
    problem : ControlAffineProblem
        Its input bounds are the QP's box.
    dt : float, optional
        Sample time; default the problem's.
    substeps : int
        RK4 steps per sample; use the value the closed loop is simulated with.
    newton : int
        Clipped chord-Newton steps from the continuous law before the QP's expansion
        (module docstring); 0 expands about the continuous law itself.
    model_substeps : int
        RK4 steps per sample of the QP's model (module docstring): 1 (default) for the
        controller's speed, ``substeps`` for the exact sampled QP.
    hessian : {"model", "leading"}, optional
        The QP's Hessian: the model's exact one at the continuous law, or ``dt R``. Default
        ``"model"`` for ``nu = 1``, ``"leading"`` for ``nu > 1``.

    Returns
    -------
    SampledConditions
        Built once per ``(problem, dt, substeps, newton, model_substeps, hessian)`` and cached.

    Raises
    ------
    ValueError
        ``dt`` not a finite positive number, a bad ``substeps``, ``model_substeps``,
        ``newton`` or ``hessian``.
    """
    dt = problem.dt if dt is None else dt
    zoh_step_function(problem, dt, substeps)  # the same checks of dt and substeps, one home
    if not is_integer(newton) or newton < 0:
        raise ValueError(f"newton: expected an integer >= 0 (clipped Newton steps before the QP), got {newton!r}; "
                         "pass e.g. newton=1")
    if hessian is None:
        hessian = "model" if problem.nu == 1 else "leading"
    if hessian not in ("model", "leading"):
        raise ValueError(f"hessian: expected 'model' (the model's exact Hessian) or 'leading' (dt R), got {hessian!r}")
    if not is_integer(model_substeps) or model_substeps < 1:
        raise ValueError(f"model_substeps: expected an integer >= 1 (RK4 steps of the QP's model), got "
                         f"{model_substeps!r}; pass 1 (fast) or {substeps} (the exact sampled QP)")
    return _conditions(problem, float(dt), check_substeps(substeps), int(newton), model_substeps, hessian)


def data_inputs(problem, dt: float, substeps: int, x: np.ndarray, p: np.ndarray, setting: str):
    """``(conditions, u)`` of sampled data: the exact sampled conditions of ``problem`` (the data's
    own ``substeps`` RK4 steps, chord Newton run to convergence) and the inputs ``u`` (S, nu) of the
    stored ``(x_k, p_{k+1})`` (S, nx), the argmin of their box QP: the stationarity the data satisfy.

    Raises
    ------
    UnsupportedProblemError
        That QP's Hessian is not diagonal and the inputs are bounded (no closed form); the message
        names ``setting``, the training option that needs the inputs, and says to set it to 0.
    """
    from .exceptions import UnsupportedProblemError

    substeps = int(substeps)
    exact = sampled_conditions(problem, dt, substeps, model_substeps=substeps, newton=12)
    try:
        return exact, exact.argmin(x, p)
    except ValueError:
        raise UnsupportedProblemError(
            f"{setting}: the constrained sampled data of {problem.name!r} come from a box QP with a "
            f"non-diagonal Hessian, whose inputs are not recovered here; train with {setting}=0 on this dataset"
        ) from None


def discrete_lqr(problem, dt: float | None = None, substeps: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """``(P, K)``: the discrete LQR of ``problem`` sampled at ``dt`` (:meth:`SampledConditions.linearisation`,
    the stage cost's cross term included): ``1/2 dx' P dx`` is the optimal infinite-horizon cost
    of the linearised sampled problem from ``dx = x - x_t``, ``du = -K dx`` its optimal input."""
    import scipy.linalg

    A, B, Q, R, S = sampled_conditions(problem, dt, substeps).linearisation()
    P = scipy.linalg.solve_discrete_are(A, B, Q, R, s=S)
    P = 0.5 * (P + P.T)
    return P, np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A + S.T)
