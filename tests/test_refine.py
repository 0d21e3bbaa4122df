"""Closed-loop refinement: its simulation is the harness's closed loop, it lowers that cost, bad input."""

import numpy as np
import pytest
import torch

import octoolbox as ot
from octoolbox.network.refine import closed_loop_program, rollout_costs
from octoolbox.network.training import _lqr_gains


def model_of(problem, *, gain=1.0, seed=0, sampled=False):
    """An untrained CoNN of ``problem`` (its LQR prior plus a random MLP: a fair controller
    near the target, a poor one away from it)."""
    torch.manual_seed(seed)
    nx, n = problem.nx, 4
    model = ot.CoNN(nx, n, dt=problem.dt, x_target=problem.x_target, P_lqr=_lqr_gains(problem, n),
                    x_mean=np.zeros(nx), x_std=np.ones(nx), out_scale=0.5, hidden=(12, 12),
                    x_low=np.full(nx, -3.0), x_high=np.full(nx, 3.0), problem=problem)
    with torch.no_grad():
        model.mlp[0].weight.mul_(gain)
    if sampled:
        model.meta["sampled"] = {"dt": problem.dt, "substeps": 10}
    return model.eval()


@pytest.fixture(scope="module")
def bounded_vdp():
    return ot.load_problem("vanderpol").replace(u_min=-1.0, u_max=1.0)


@pytest.mark.parametrize("case", ["vanderpol", "vanderpol sampled", "attitude"])
def test_refinement_simulates_the_harness_closed_loop(case, bounded_vdp):
    """With simulate's 10 RK4 substeps the refinement's torch closed loop is the harness's
    (``simulate`` with ``CoNNController(qp="exact")``: the clip, the sampled QP, and for
    attitude's non-diagonal R the exact box QP's enumeration) to round-off, cost and state."""
    if case == "attitude":
        problem, T = ot.load_problem("attitude").replace(u_min=-0.5, u_max=0.5), 1.0
        x0s = np.random.default_rng(1).uniform(-0.8, 0.8, (3, problem.nx))
    else:
        problem, T = bounded_vdp, 3.0
        x0s = np.array([[1.0, -0.5], [-2.0, 1.5], [0.3, 0.3]])
    model = model_of(problem, sampled=case.endswith("sampled"))
    program, _ = closed_loop_program(model, problem, substeps=10)
    with torch.no_grad():
        J, xT = rollout_costs(model, program, torch.tensor(x0s), int(round(T / problem.dt)))
    controller = ot.CoNNController(model, problem, qp="exact")
    runs = [ot.simulate(problem, controller, x0, T=T) for x0 in x0s]
    np.testing.assert_allclose(J.numpy(), [r.cost for r in runs], rtol=1e-12)
    np.testing.assert_allclose(xT.numpy(), [r.x[-1] for r in runs], rtol=1e-10, atol=1e-12)
    assert any(np.abs(np.concatenate([r.u for r in runs])).max(axis=0) >= 0.5 - 1e-12)  # a bound was active


def test_refinement_lowers_the_closed_loop_cost_and_keeps_the_start(bounded_vdp):
    problem = bounded_vdp
    model = model_of(problem, gain=3.0, seed=1)
    before = [p.detach().clone() for p in model.parameters()]
    threads = torch.get_num_threads()
    x0s = np.random.default_rng(0).uniform(-2.5, 2.5, (12, 2))
    refined = ot.refine_closed_loop(model, x0s, problem, iterations=15, lr=1e-2, T=4.0, progress=False)
    assert torch.get_num_threads() == threads  # one thread while refining, then restored
    for p, q in zip(model.parameters(), before):  # the start is left as it was
        torch.testing.assert_close(p.detach(), q, rtol=0, atol=0)
    info = refined.meta["refinement"]
    assert info["states"] == 12 and len(info["objective"]) == 15 and info["best"] > 0
    assert info["best_objective"] < 0.98
    # measured in the harness (10 substeps, the controller the user runs), not the refinement's 2
    cost = lambda m: np.array([ot.simulate(problem, ot.CoNNController(m, problem, qp="clip"), x0, T=4.0).cost  # noqa: E731
                               for x0 in x0s])
    ratio = cost(refined) / cost(model)
    assert ratio.mean() < 0.98
    assert abs(ratio.mean() - info["best_objective"]) < 0.01  # 2 substeps vs 10: the same objective to 1 %


def test_refinement_argument_errors(bounded_vdp):
    model = model_of(bounded_vdp)
    x0s = np.array([[1.0, 0.5], [-1.0, 0.2]])
    with pytest.raises(ValueError, match="x0s: expected shape"):
        ot.refine_closed_loop(model, np.zeros((2, 3)), bounded_vdp, progress=False)
    with pytest.raises(ValueError, match="iterations"):
        ot.refine_closed_loop(model, x0s, bounded_vdp, iterations=0, progress=False)
    with pytest.raises(ValueError, match="lr: expected a finite positive number"):
        ot.refine_closed_loop(model, x0s, bounded_vdp, lr=-1e-3, progress=False)
    with pytest.raises(ValueError, match="T, dt"):
        ot.refine_closed_loop(model, x0s, bounded_vdp, T=1.01, progress=False)
    with pytest.raises(ValueError, match="x0s: none of the 2 closed loops"):
        ot.refine_closed_loop(model, np.zeros((2, 2)), bounded_vdp, T=1.0, progress=False)
    with pytest.raises(ValueError, match="num_threads"):
        ot.refine_closed_loop(model, x0s, bounded_vdp, num_threads=0, progress=False)
    with pytest.raises(ValueError, match="substeps"):
        ot.refine_closed_loop(model, x0s, bounded_vdp, substeps=0, progress=False)
