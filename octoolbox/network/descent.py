r"""The descent condition of an infinite-horizon co-state: an optional training term.

Along the optimal closed loop of an infinite-horizon problem the value falls at the rate of the
running cost: with :math:`\lambda = \nabla V` and ``u`` the argmin of ``H`` (the HJB equation
:math:`\min_u H = 0`),

.. math:: \dot V = \lambda^\top (f(x) + g(x) u) = -L(x, u).

A learned co-state defines its own closed loop, :math:`\hat u = \arg\min_u H(x, \hat\lambda_0(x), u)`
(the controller's law), and the term penalises the states where that loop does not descend by at
least ``margin`` (:math:`\kappa`) times the cost rate:

.. math:: D = \operatorname{mean}_s \Bigl(\frac{\max(0,\ \hat\lambda_0^\top \dot x + \kappa L)}{L + f_L}\Bigr)^2,
          \qquad \dot x = f(x_s) + g(x_s) \hat u_s,\ L = L(x_s, \hat u_s).

The optimum satisfies it with room to spare, :math:`(1 - \kappa) L` (on van der Pol's bounded
data :math:`\lambda^\top \dot x / L` lies in [-1.004, -1] at 90 % of the initial states and
below -1/2 at 99.8 %; the rest is the finite horizon's :math:`H(T)`). A learned loop that stalls where ``x != x_t`` (:math:`\dot x = 0`,
:math:`L > 0`, a false equilibrium) violates it by :math:`\kappa L`, and a co-state that points
uphill more. It is one-sided on purpose: the equality :math:`H = 0` has other solutions than the
value's gradient (in one dimension the other root of a quadratic in :math:`V'`, an anti-stabilising
law), and a network trained on it finds them (van der Pol: reach 3-4 %, ``BENCHMARKS.md``); those
ascend the value and violate the one-sided form.

The states :math:`x_s`: each batch's window inputs and a fixed set drawn uniformly in the box of
the training trajectories' initial states, where the trajectories leave gaps that the prediction
loss says nothing about. :math:`f_L`, ``floor^2`` times the RMS running cost at the training
trajectories' initial states (``floor`` of :func:`~octoolbox.train_conn`), only keeps the target
itself (``0 / 0``) finite: near it the ratio stays of order one. The law is the controller's
in closed form: the unconstrained ``u*`` on the paper's data, the per-input clip of a diagonal
``R`` on constrained data (a non-diagonal ``R``'s box-QP law is implicit: not supported, as for
the continuity loss); sampled data have no such condition on the co-state alone (the discrete one,
:math:`V(x_{k+1}) - V(x_k) = -l_k`, needs the value itself).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import torch

from .casadi_torch import casadi_to_torch

__all__ = ["DescentTerm"]


class DescentTerm:
    """``D`` (module docstring) of a batch, times ``weight``: ``term(model, x_in)`` with ``x_in``
    the batch's window inputs (B, nx); ``states`` (S, nx) the fixed extra states. A caller that
    evaluates the network anyway calls ``term.penalty(x, lam0)`` on its own pass over
    ``x = term.states(x_in)`` instead (:class:`~octoolbox.network.loss.WindowLoss` does: one
    pass for the prediction term and this one, where two took twice the network's time)."""

    def __init__(self, problem, states: np.ndarray, *, weight: float, margin: float, floor: float,
                 constrained: bool):
        pmp = problem.pmp
        x, lam = ca.SX.sym("x", problem.nx), ca.SX.sym("lam", problem.nx)
        u = (pmp.u_saturated if constrained else pmp.u_unconstrained)(x, lam)
        fun = ca.Function("descent", [x, lam], [ca.dot(lam, pmp.dynamics(x, u)), pmp.L(x, u)])
        self._program = casadi_to_torch(fun)
        self._states = torch.as_tensor(np.asarray(states, dtype=np.float64))
        self._as: dict = {}
        self.weight, self.margin, self.floor = float(weight), float(margin), float(floor)

    def states(self, x_in: torch.Tensor) -> torch.Tensor:
        """The term's states of a batch: its window inputs ``x_in`` (B, nx), then the fixed states."""
        key = (x_in.dtype, x_in.device)
        if key not in self._as:
            with torch.inference_mode(False):  # a normal tensor even when first made in inference mode (validation)
                self._as[key] = self._states.to(dtype=x_in.dtype, device=x_in.device)
        return torch.cat([x_in, self._as[key]])

    def ratios(self, x: torch.Tensor, lam0: torch.Tensor) -> torch.Tensor:
        """The normalised violations ``max(0, lam0 . xdot + kappa L) / (L + f_L)`` at states ``x`` (B, nx) of
        first co-states ``lam0`` (B, nx)."""
        descent, L = (v[:, 0] for v in self._program(x, lam0))
        return torch.relu(descent + self.margin * L) / (L + self.floor)

    def penalty(self, x: torch.Tensor, lam0: torch.Tensor) -> torch.Tensor:
        """``weight * D`` at the states ``x`` (:meth:`states`) of first co-states ``lam0``: the caller's own
        network pass, shared with its other terms (the window loss evaluates the network once on the batch's
        inputs and the fixed states together)."""
        return self.ratios(x, lam0).square().mean() * self.weight

    def violations(self, model, x: torch.Tensor) -> torch.Tensor:
        """:meth:`ratios` of ``model``'s first co-states at states ``x`` (B, nx)."""
        return self.ratios(x, model(x)[:, 0, :])

    def __call__(self, model, x_in: torch.Tensor) -> torch.Tensor:
        """``weight * D`` of ``model`` on a batch of window inputs ``x_in`` (B, nx)."""
        x = self.states(x_in)
        return self.penalty(x, model(x)[:, 0, :])
