"""Model selection by closed loop: the score is the harness's closed loop against the data's optimal
costs, on a linear problem the Riccati solution's own, and select_conn keeps the best candidate."""

import numpy as np
import pytest

import octoolbox as ot
from octoolbox.network.selection import closed_loop_score, select_conn
from test_refine import model_of


@pytest.fixture(scope="module")
def bounded_vdp_data():
    problem = ot.load_problem("vanderpol").replace(u_min=-1.0, u_max=1.0)
    x0s = np.array([[1.0, -0.5], [-1.2, 0.8], [0.6, 0.8], [-0.4, -1.2], [1.8, 0.2], [2.5, -1.0]])
    return ot.generate_dataset(problem, x0s, constrained=True, workers=1, progress=False)


@pytest.mark.parametrize("T", [10.0, 15.0])
def test_score_is_the_harness_closed_loop_against_the_stored_optimum(bounded_vdp_data, T):
    """With simulate's 10 RK4 substeps the score's gaps are those of ``simulate`` with
    ``CoNNController(qp="exact")`` over the data's horizon against the data's optimal costs, and
    its reach is the harness's ``|x(T) - x_target| <= tol`` (at T = 10 s, the data's horizon,
    two of the six loops have settled; at 15 s all)."""
    data = bounded_vdp_data
    problem = data.problem
    model = model_of(problem, gain=2.0, seed=3)
    tol = 1e-2
    score = closed_loop_score(model, data, tol=tol, T=T, max_states=None, substeps=10)
    controller = ot.CoNNController(model, problem, qp="exact")
    short = [ot.simulate(problem, controller, x0, T=float(data.t[-1])) for x0 in data.x0]
    long = [ot.simulate(problem, controller, x0, T=T) for x0 in data.x0]
    gap = np.array([r.cost for r in short]) / data.cost - 1.0
    reached = np.array([np.linalg.norm(r.x[-1] - problem.x_target) <= tol for r in long])
    assert score.states == len(data)
    assert score.reached_fraction == pytest.approx(reached.mean())
    assert reached.sum() == (2 if T == 10.0 else len(data))  # the case tells reached from not reached
    np.testing.assert_allclose(score.median_gap, np.median(gap[reached]), rtol=1e-9)
    np.testing.assert_allclose(score.p95_gap, np.percentile(gap[reached], 95), rtol=1e-9)
    np.testing.assert_allclose(score.score, np.mean(np.where(reached, np.minimum(gap, 1.0), 1.0)), rtol=1e-9)
    assert np.all(gap > -1e-3)  # no closed loop beats the optimum the data store (up to the solve's tolerance)


def test_the_riccati_law_scores_near_zero_on_a_linear_problem():
    """On the double integrator (Riccati solution P = [[sqrt 3, 1], [1, sqrt 3]]) the data's
    costs are V(x0) = x0' P x0 / 2, and the CoNN that is its LQR prior alone (the MLP's first
    layer zeroed: no state reaches it) applies the Riccati law; held over 50 ms samples it
    reaches from every state and costs a little more than the optimum: gaps in (0, 1 %)."""
    problem = ot.load_problem("double_integrator")
    x0s = np.random.default_rng(2).uniform(-1.0, 1.0, (6, problem.nx))
    data = ot.generate_dataset(problem, x0s, workers=1, progress=False)
    r3 = np.sqrt(3.0)
    P = np.array([[r3, 1.0], [1.0, r3]])
    np.testing.assert_allclose(data.cost, 0.5 * np.einsum("mi,ij,mj->m", data.x0, P, data.x0), rtol=1e-4)
    score = closed_loop_score(model_of(problem, gain=0.0), data, tol=1e-3)
    assert score.states == 6 and score.reached_fraction == 1.0
    assert 0.0 < score.median_gap <= score.p95_gap < 1e-2
    assert 0.0 < score.score < 1e-2  # no gap reaches the cap: the mean of the gaps


def test_select_conn_keeps_the_candidate_with_the_cheaper_closed_loops(bounded_vdp_data):
    data = bounded_vdp_data
    candidates = [model_of(data.problem, gain=g, seed=s) for g, s in ((4.0, 1), (0.3, 2), (2.0, 3))]
    for seed, model in enumerate(candidates):
        model.meta["training"] = {"seed": seed}
    scores = [closed_loop_score(m, data, T=15.0).score for m in candidates]
    chosen = select_conn(candidates, data, T=15.0)
    best = int(np.argmin(scores))
    assert len(set(scores)) == 3  # the candidates differ
    assert chosen is candidates[best]
    info = chosen.meta["selection"]
    assert info["chosen"] == best and info["seeds"] == [0, 1, 2]
    assert [s["score"] for s in info["scores"]] == pytest.approx(scores)
    assert info["options"] == {"T": 15.0}


def test_selection_argument_errors(bounded_vdp_data):
    data = bounded_vdp_data
    model = model_of(data.problem)
    with pytest.raises(ValueError, match="models: expected at least one"):
        select_conn([], data)
    with pytest.raises(TypeError, match=r"models\[1\]: expected a CoNN"):
        select_conn([model, "conn.pt"], data)
    with pytest.raises(TypeError, match="dataset: expected a CostateDataset"):
        closed_loop_score(model, data.x0)
    for arg in ("tol", "cap"):
        with pytest.raises(ValueError, match=f"{arg}: expected a finite positive number"):
            closed_loop_score(model, data, **{arg: 0.0})
    with pytest.raises(ValueError, match="T: expected at least the data's horizon"):
        closed_loop_score(model, data, T=5.0)
    with pytest.raises(ValueError, match="T, dt"):
        closed_loop_score(model, data, T=15.01)
    with pytest.raises(ValueError, match="max_states"):
        closed_loop_score(model, data, max_states=0)
    at_target = ot.generate_dataset(data.problem, np.zeros((2, 2)), constrained=True, workers=1, progress=False)
    with pytest.raises(ValueError, match="dataset: every one of its 2 trajectories starts at the target"):
        closed_loop_score(model, at_target)
    other = model_of(ot.load_problem("paper_1d").replace(u_min=-20.1, u_max=20.1))
    with pytest.raises(ValueError, match="nx = "):
        closed_loop_score(other, data, other.problem)
