r"""The saturation condition of a constrained co-state: an optional training term.

The controller uses the first predicted co-state only through the box QP. Where the data's
input lies on a bound, any co-state beyond the saturation edge gives that input, and one short
of it gives a smaller one: a smooth fit across a jump of the co-state (the edge of the set from
which a bound can still hold the state, where the optimum pushes with the bound on one side and
does something else on the other) averages the two sides and, on the pushing side, falls short of
the edge (a torque-limited pendulum, ``benchmarks/problems/pendulum.py``: a tenth of the data's
co-state, so the closed loop lets a pole fall that the optimum catches). The prediction loss
measures that shortfall relative to the data's co-state, which may lie far beyond the edge; this
term measures it in input units. With the gradient of the QP's objective at the data's input
:math:`u` (the exact box-QP argmin at the data's co-state),

.. math:: r(\hat\lambda) = r_0 + G^\top (\hat\lambda - \lambda) = c + G^\top \hat\lambda,

affine in the prediction (``G`` the input map, ``c`` fixed per sample), and per input ``i``

.. math:: v_i = \begin{cases} \max(0, r_i) & u_i \text{ at its upper bound} \\
          \max(0, -r_i) & u_i \text{ at its lower bound} \\ 0 & u_i \text{ inside its bounds,}
          \end{cases}

scaled by :math:`1 / (d_i w_i)`, ``d`` the QP Hessian's diagonal and ``w`` half the input's
range, the term is ``weight * mean(v^2)`` over windows and inputs: zero exactly where the
predicted co-state keeps every saturated input of the data saturated (the sign conditions of
the QP's KKT conditions at ``u``), one-sided (a co-state further beyond the edge costs
nothing). Inside the bounds the prediction loss alone fits the co-state: the same KKT residual as
an equality there, in absolute input units, made van der Pol's median gap worse in three seeds of
three (``BENCHMARKS.md``, 2026-12-16 14:00 UTC).

Continuous constrained data (``dataset.constrained``): the argmin-H QP,
:math:`r = R (u - u_t) + g(x)^\top \hat\lambda_0`, ``G = g(x)``, ``d = diag(R)``. Sampled
constrained data: the sampled QP's stationarity with the data's own RK4 steps,
:math:`r = l_u + \Phi_u^\top \hat p_{k+1}`, ``G = Phi_u(x_k, u_k)``, ``d = diag(h_uu)``
(:mod:`octoolbox.sampled_pmp`). The paper's unconstrained data have no active bound to learn.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["saturation_conditions", "saturation_penalty", "saturation_violations"]

#: A data input within this fraction of its range from a bound is at that bound.
ACTIVE_TOLERANCE = 1e-9


def saturation_conditions(problem, x: np.ndarray, lam: np.ndarray,
                          sampled: tuple | None = None) -> tuple[np.ndarray, ...]:
    """``(c, G, scale, side)`` of the term (module docstring) at the samples ``x``, ``lam``
    (S, nx) (the windows' first states and co-states) of ``problem`` (its bounds the QP's box):
    ``c`` (S, nu), ``G`` (S, nx, nu), ``scale`` (S, nu), ``side`` (S, nu) in {-1, 0, 1} (lower
    bound, inside, upper bound). ``sampled``: ``(dt, substeps)`` of sampled data (``lam`` the
    next samples' co-states ``p_{k+1}``), None for continuous data."""
    x, lam = np.asarray(x, dtype=float), np.asarray(lam, dtype=float)
    S, nx, nu = x.shape[0], problem.nx, problem.nu
    if sampled is not None:
        from ..sampled_pmp import data_inputs

        exact, u = data_inputs(problem, float(sampled[0]), int(sampled[1]), x, lam, "saturation_weight")
        r0 = np.asarray(exact.h_u.map(S)(x.T, u.T, lam.T), dtype=float).T.reshape(S, nu)
        G = np.asarray(exact.Phi_u.map(S)(x.T, u.T), dtype=float).reshape(nx, S, nu).transpose(1, 0, 2)
        hess = np.asarray(exact.h_uu.map(S)(x.T, u.T, lam.T), dtype=float).reshape(nu, S, nu).transpose(1, 0, 2)
        d = np.diagonal(hess, axis1=1, axis2=2)
    else:
        from ..control.exact_qp import data_inputs

        q, u = data_inputs(problem, x, lam)
        G = np.asarray(problem.pmp.g.map(S)(x.T), dtype=float).reshape(nx, S, nu).transpose(1, 0, 2)
        r0 = u @ np.asarray(problem.R, dtype=float).T + q
        d = np.broadcast_to(np.diag(problem.R), (S, nu))
    c = r0 - np.einsum("sij,si->sj", G, lam)
    lo, hi = np.asarray(problem.u_min, dtype=float), np.asarray(problem.u_max, dtype=float)
    finite = np.isfinite(lo) & np.isfinite(hi)
    spread = np.sqrt(np.mean((u - np.asarray(problem.u_target, dtype=float)) ** 2, axis=0))
    width = np.where(finite, 0.5 * np.where(finite, hi - lo, 0.0), np.where(spread > 0, spread, 1.0))
    tol = ACTIVE_TOLERANCE * np.where(finite, hi - lo, 1.0)
    side = np.where(u >= hi - tol, 1.0, 0.0) - np.where(u <= lo + tol, 1.0, 0.0)
    return c, G, 1.0 / (np.maximum(d, 1e-300) * width), side


def saturation_violations(lam0: torch.Tensor, c: torch.Tensor, G: torch.Tensor, scale: torch.Tensor,
                          side: torch.Tensor) -> torch.Tensor:
    """The scaled violations ``v / (d w)`` (module docstring), shape (nu, B), of first predicted
    co-states ``lam0`` (nx, B), with the component-major conditions of :func:`saturation_conditions`:
    ``c``, ``scale``, ``side`` (nu, B), ``G`` (nx, nu, B)."""
    r = (c + torch.einsum("ijb,ib->jb", G, lam0)) * scale
    return torch.relu(side * r)  # side 0 (inside the bounds): zero


def saturation_penalty(lam0: torch.Tensor, c: torch.Tensor, G: torch.Tensor, scale: torch.Tensor,
                       side: torch.Tensor) -> torch.Tensor:
    """``mean(v^2)`` over inputs and samples of :func:`saturation_violations`: the term before its weight."""
    return saturation_violations(lam0, c, G, scale, side).square().mean()
