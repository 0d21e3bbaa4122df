r"""Closed-loop refinement: a trained CoNN fine-tuned on the cost of its own closed loops.

``train_conn`` fits co-states along optimal trajectories; what a user measures is the cost of
the closed loop that the predicted ``lam_hat[0]`` drives through the box QP, held over each
sample. :func:`refine_closed_loop` minimises that directly: from initial states ``x0_i`` it
simulates the closed loop in torch (``u_k = argmin QP(x_k, lam_hat_0(x_k))``, the controller's
own law in closed form, :attr:`CoNNController.law <octoolbox.control.CoNNController>`; the
zero-order-hold step of :func:`~octoolbox.simulate.zoh_step_function`, ``substeps`` RK4 steps
of the state and the running cost) and runs Adam on

.. math:: \frac1M \sum_i J_i(\theta) / J_i(\theta_0),

the closed-loop costs over ``T`` relative to the starting model's, by back-propagation through
every sample (a differentiable simulation). The QP's argmin is piecewise smooth in the
co-state: where an input sits on its bound it passes no gradient, so the refinement moves the
network where its inputs are inside the box and where they leave a bound. The iterate with the
lowest objective is kept (the starting model's is 1), so the result is never worse on the
refinement states than the start, by the objective's own simulation.

Both kinds of model are refined: continuous (the Hamiltonian's box QP) and sampled (the
sampled problem's QP, ``conn.meta["sampled"]``). The law must have a closed form: a
diagonal ``R`` (the clip) or a small ``nu`` (the exact box QP's enumeration of active sets).
"""

from __future__ import annotations

import copy
import math
import time

import casadi as ca
import torch

from ..exceptions import UnsupportedProblemError
from ..validation import check_grid, check_substeps, check_x0s, positive_int
from .training import torch_threads

__all__ = ["closed_loop_program", "refine_closed_loop", "rollout_costs"]

#: States whose starting closed-loop cost is below this fraction of the median are left out of
#: the objective (at the target, ``J / J_0`` is round-off over round-off).
NEGLIGIBLE_COST = 1e-3


def closed_loop_program(conn, problem=None, *, substeps: int = 2):
    """``(program, problem)``: the torch program of one closed-loop sample ``(x, lam) ->
    [x_next, cost]`` (batches ``(B, nx)``; ``cost`` the running cost over the sample) under the
    controller's box-QP law (:class:`~octoolbox.control.CoNNController` with ``qp="exact"``:
    the clip where that is exact, else the enumeration of active sets), with ``substeps`` RK4
    steps per sample."""
    from ..control import CoNNController
    from ..simulate import zoh_step_function
    from .casadi_torch import casadi_to_torch

    controller = CoNNController(conn, problem, qp="exact")
    problem = controller.problem
    step = zoh_step_function(problem, problem.dt, check_substeps(substeps))
    x, lam = ca.SX.sym("x", problem.nx), ca.SX.sym("lam", problem.nx)
    x_next, cost = step(x, controller.law(x, lam))
    return casadi_to_torch(ca.Function("closed_loop_sample", [x, lam], [x_next, cost])), problem


def rollout_costs(conn, program, x0: torch.Tensor, samples: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(J, x_final)``: the closed-loop costs (B,) over ``samples`` samples from the states
    ``x0`` (B, nx), differentiable in the network's parameters."""
    x, J = x0, x0.new_zeros(x0.shape[0])
    for _ in range(samples):
        x, cost = program(x, conn(x)[:, 0, :])
        J = J + cost[:, 0]
    return J, x


def refine_closed_loop(conn, x0s, problem=None, *, iterations: int = 100, lr: float = 1e-3, T: float | None = None,
                       substeps: int = 2, batch_size: int = 1024, max_grad_norm: float = 1.0, seed: int = 0,
                       num_threads: int | None = 1, progress: bool = True):
    """Fine-tune a trained CoNN on the cost of its closed loops from ``x0s`` (module docstring).

    Parameters
    ----------
    conn : CoNN
        The trained model (left unchanged: a refined copy is returned).
    x0s : array of shape (M, nx)
        Initial states of the closed loops, e.g. the training states or the states the model's
        own closed loops visit; not the states you test on.
    problem : ControlAffineProblem, optional
        The problem to control (default: ``conn.problem``), with the bounds the controller
        serves.
    iterations, lr
        Adam steps and learning rate (cosine decay to 0 over the steps).
    T : float, optional
        Length of each closed loop (default: ``problem.T``); a multiple of ``problem.dt``.
    substeps : int
        RK4 steps per sample in the refinement's simulation (:func:`simulate` uses 10; 2 is
        about 4x cheaper and, at the problem's ``dt``, close enough for a gradient).
    batch_size : int
        Closed loops per Adam step (a random subset of ``x0s`` each step where there are more;
        the memory of back-propagation grows with it and with ``T / dt``). With every state in
        one batch the best iterate is kept; with subsets, the last one or the start.
    max_grad_norm : float
        The gradient's norm is clipped to this (a closed loop near a switch can have a steep
        gradient).
    seed : int
        Seeds the subsets.
    num_threads : int or None
        torch CPU threads during the refinement (restored afterwards; None leaves torch's
        setting alone). One, as :func:`~octoolbox.train_conn`: at these sizes a second thread
        gains little, and two processes of two threads each on two cores slow both down.
    progress : bool
        Show a progress bar with the objective.

    Returns
    -------
    CoNN
        The refined copy; ``meta["refinement"]`` holds the settings, the objective before every
        step (NaN where a closed loop diverged: no step taken) and the iterate kept (``best``,
        its number of Adam steps; 0: the starting model).

    Raises
    ------
    ValueError
        ``x0s`` of the wrong shape or not finite; non-positive ``iterations``, ``lr``,
        ``batch_size``, ``max_grad_norm``; a ``T`` that is not a multiple of ``dt``; no state
        with a closed-loop cost to refine (all at the target, or every starting closed loop
        diverged).
    UnsupportedProblemError
        A law without a closed form (non-diagonal ``R``, many inputs), as ``qp="exact"`` reports.
    """
    from tqdm.auto import tqdm

    iterations = positive_int(iterations, "iterations")
    batch_size = positive_int(batch_size, "batch_size")
    if iterations is None or batch_size is None:
        raise ValueError("iterations, batch_size: expected positive integers, got None")
    for arg, value in (("lr", lr), ("max_grad_norm", max_grad_norm)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ValueError(f"{arg}: expected a finite positive number, got {value!r}")
    try:
        program, problem = closed_loop_program(conn, problem, substeps=substeps)
    except UnsupportedProblemError as err:
        raise UnsupportedProblemError(f"refine_closed_loop: the controller's law has no closed form here ({err})") from None
    T, _, samples = check_grid(problem, T, problem.dt)
    X0 = torch.as_tensor(check_x0s(problem, x0s), dtype=torch.float64)
    num_threads = positive_int(num_threads, "num_threads")

    with torch_threads(num_threads):
        model = copy.deepcopy(conn).to(torch.float64)
        model.eval()
        with torch.no_grad():
            J0, _ = rollout_costs(model, program, X0, samples)
        finite = torch.isfinite(J0)
        keep = finite & (J0 > NEGLIGIBLE_COST * (J0[finite].median() if finite.any() else 0.0))
        if not keep.any():
            raise ValueError(
                f"x0s: none of the {len(X0)} closed loops has a finite cost above {NEGLIGIBLE_COST} of the median "
                f"({int((~finite).sum())} diverged); give initial states away from the target that the model steers"
            )
        X0, J0 = X0[keep], J0[keep]
        params = [p for p in model.parameters() if p.requires_grad]
        optimizer = torch.optim.Adam(params, lr=lr)
        generator = torch.Generator().manual_seed(seed)
        history, best = [], (1.0, 0, copy.deepcopy(model.state_dict()))
        start = time.perf_counter()
        bar = tqdm(range(iterations), desc=f"refine CoNN ({problem.name})", disable=not progress, leave=False)
        for it in bar:
            for group in optimizer.param_groups:
                group["lr"] = lr * 0.5 * (1.0 + math.cos(math.pi * it / iterations))
            rows = None if len(X0) <= batch_size else torch.randperm(len(X0), generator=generator)[:batch_size]
            x0, j0 = (X0, J0) if rows is None else (X0[rows], J0[rows])
            J, _ = rollout_costs(model, program, x0, samples)
            objective = (J / j0).mean()
            if not torch.isfinite(objective):
                history.append(float("nan"))
                continue  # a closed loop that diverged: no step from it
            history.append(objective.item())
            if rows is None and history[-1] < best[0]:  # this iterate (after `it` steps), on every state
                best = (history[-1], it, copy.deepcopy(model.state_dict()))
            optimizer.zero_grad(set_to_none=True)
            objective.backward()
            torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
            optimizer.step()
            bar.set_postfix(objective=f"{history[-1]:.4f}")
        bar.close()
        with torch.no_grad():  # the last step's iterate, on every state
            J, _ = rollout_costs(model, program, X0, samples)
        final = float((J / J0).mean())
        if final < best[0]:  # with subsets, the only iterate besides the start measured on every state
            best = (final, iterations, copy.deepcopy(model.state_dict()))
        model.load_state_dict(best[2])
        model.eval()
        model.meta["refinement"] = {
            "iterations": iterations, "lr": lr, "T": T, "substeps": int(substeps), "batch_size": batch_size,
            "max_grad_norm": max_grad_norm, "states": int(len(X0)), "states_left_out": int((~keep).sum()),
            "objective": history, "final_objective": final, "best": best[1], "best_objective": best[0],
            "wall_time_s": time.perf_counter() - start,
        }
        return model
