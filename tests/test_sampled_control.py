"""Training on sampled data and the sampled box-QP controller.

References: the window alignment (``x_k`` with ``p_{k+1..k+n}``) against the stored arrays;
the discrete LQR prior against the Riccati solution of the sampled problem's linearisation;
the controller driven by the *exact* discrete co-state (the sampled optimum's own ``p_{k+1}``
along its trajectory) must reproduce the sampled optimum's inputs with every QP backend, and
a small trained model must stay close to the sampled-data limit in closed loop.
"""

from __future__ import annotations

import numpy as np
import pytest

from octoolbox import (
    CoNNController,
    ModelMismatchError,
    generate_dataset,
    load_problem,
    sampled_data_optimum,
    simulate,
    sliding_windows,
    train_conn,
)
from octoolbox.sampled_pmp import sampled_conditions


@pytest.fixture(scope="module")
def data():
    problem = load_problem("paper_1d")
    return problem, generate_dataset(problem, np.linspace(-5.0, 5.0, 21), sampled=True, workers=1, progress=False)


@pytest.fixture(scope="module")
def model(data):
    _, dataset = data
    return train_conn(dataset, hidden=(16, 16), horizon=5, epochs=60, lbfgs_steps=50, progress=False)


def test_sampled_windows_pair_each_state_with_the_next_costates(data):
    _, dataset = data
    w = sliding_windows(dataset, 5)
    assert len(w) == len(dataset) * (dataset.N - 1 - 5)
    i, k = w.traj_index[7], w.k[7]
    assert np.array_equal(w.x_in[7], dataset.x[i, k])
    assert np.array_equal(w.lam_target[7], dataset.lam[i, k + 1 : k + 6])


def test_sampled_model_records_its_grid_and_a_discrete_lqr_prior(data, model):
    import scipy.linalg

    problem, _ = data
    assert model.meta["sampled"] == {"dt": problem.dt, "substeps": 10}
    A, B, Q, R, S = sampled_conditions(problem).linearisation()
    P = scipy.linalg.solve_discrete_are(A, B, Q, R, s=S)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A + S.T)
    gain = (P @ (A - B @ K)).item()
    assert np.isclose(model.P_lqr[0].item(), gain, rtol=1e-10)
    # near the target the discrete co-state is p_1 = P A_cl x0 (the sampled optimum's own)
    ref = sampled_data_optimum(problem, [1e-3])
    assert np.isclose(ref.lam[1, 0], gain * 1e-3, rtol=1e-3)


class _OptimalCostate:
    """``x_k -> p_{k+1}`` of one sampled optimum, looked up along its own trajectory."""

    def __init__(self, ref):
        self.ref = ref

    def lam0(self, x):
        k = int(np.argmin(np.abs(self.ref.x[:-1, 0] - x[0])))
        return self.ref.lam[k + 1]


@pytest.mark.parametrize("qp", ["clip", "exact", "osqp"])
@pytest.mark.parametrize("bounded, x0", [(False, -5.0), (True, -4.0)])
def test_exact_costate_reproduces_the_sampled_optimum_with_every_backend(qp, bounded, x0):
    # with the exact sampled QP (the data's 10 RK4 steps as its model) to round-off; with the
    # default one-step model to its own error, 1e-3 of max |u| (tests/test_sampled_pmp.py)
    problem = load_problem("paper_1d", constrained=bounded)
    ref = sampled_data_optimum(problem, [x0])
    exact = sampled_conditions(problem, model_substeps=10, newton=3)
    for sampled, tol in ((exact, 1e-6), (True, 1e-3 * np.abs(ref.u).max())):
        controller = CoNNController(_OptimalCostate(ref), problem, qp=qp, sampled=sampled)
        for k in range(0, 60, 3):
            u = controller(ref.x[k].copy())
            assert abs(u[0] - ref.u[k, 0]) <= tol * max(1.0, abs(ref.u[k, 0])), (k, u, ref.u[k])
    assert np.isclose(ref.u[0, 0], 20.1) == bounded  # the bound is active in the bounded case


@pytest.mark.parametrize("hessian", ["leading", "model"])
def test_two_input_sampled_qp_matches_the_active_set_reference(hessian):
    # nu = 2, bounded, non-diagonal couplings: the leading Hessian dt R goes to the fixed-R
    # backends as q_R; the model's own Hessian changes with the state (OSQP's set_hessian,
    # the exact enumeration on a symbolic P). Reference: the active-set QP on (P, q).
    from octoolbox.control import active_set_box_qp

    problem = load_problem("oscillator_2u").replace(u_min=[-5.0, -5.0], u_max=[5.0, 5.0])
    cond = sampled_conditions(problem, hessian=hessian)
    rng = np.random.default_rng(0)
    states, costates = rng.uniform(-2, 2, (12, problem.nx)), rng.uniform(-30, 30, (12, problem.nx))
    controllers = [CoNNController(lambda x, i=i: costates[i], problem, qp=qp, sampled=cond)
                   for i in range(12) for qp in ("exact", "osqp")]
    active = 0
    for i in range(12):
        P, q, _ = (np.asarray(v, dtype=float) for v in cond.qp(states[i], costates[i]))
        ref = active_set_box_qp(P, q.ravel(), problem.u_min, problem.u_max)
        active += np.isclose(ref, problem.u_min).any() or np.isclose(ref, problem.u_max).any()
        for controller in controllers[2 * i : 2 * i + 2]:
            assert np.allclose(controller(states[i].copy()), ref, rtol=1e-8, atol=1e-9)
    assert active >= 3  # the bounds matter in these cases


def test_trained_sampled_controller_is_near_the_sampled_data_limit(data, model):
    problem, _ = data
    for qp in ("clip", "osqp"):
        controller = CoNNController(model, qp=qp)
        assert controller.sampled == {"dt": problem.dt, "substeps": 10}
        run = simulate(problem, controller, [-3.0])
        limit = sampled_data_optimum(problem, [-3.0]).cost
        assert run.success and 0.0 <= (run.cost - limit) / limit <= 2e-3
    batch = CoNNController(model, qp="clip").batch(np.array([[-3.0], [2.0]]))
    assert np.allclose(batch[0], CoNNController(model, qp="clip")(np.array([-3.0])))


def test_mixing_sampled_and_continuous_models_is_refused(data, model):
    problem, _ = data
    with pytest.raises(ModelMismatchError, match="trained on sampled data"):
        CoNNController(model, sampled=False)
    with pytest.raises(ValueError, match="compiled=True: .*pass compiled=False"):
        CoNNController(model, compiled=True, qp="clip")
    with pytest.raises(TypeError, match="sampled: expected None, True, False or a SampledConditions"):
        CoNNController(model, sampled="yes")
    bounded = problem.replace(u_min=[-20.1], u_max=[20.1])
    with pytest.raises(ValueError, match="sampled: these SampledConditions were built for another problem"):
        CoNNController(model, bounded, sampled=sampled_conditions(problem))
    with pytest.raises(ValueError, match=r"sampled: the conditions' grid .*substeps = 5.* not the model's"):
        CoNNController(model, sampled=sampled_conditions(problem, substeps=5))
    pytest.importorskip("quadprog")
    oscillator = load_problem("oscillator_2u").replace(u_min=[-5.0, -5.0], u_max=[5.0, 5.0])
    with pytest.raises(ValueError, match="qp='quadprog'.*changes with the state.*hessian='leading'"):
        CoNNController(lambda x: np.zeros(2), oscillator, qp="quadprog",
                       sampled=sampled_conditions(oscillator, hessian="model"))
    # a P proportional to R goes to any backend as the continuous QP
    u = CoNNController(model, qp="quadprog")(np.array([-3.0]))
    assert np.allclose(u, CoNNController(model, qp="clip")(np.array([-3.0])), rtol=1e-7)
