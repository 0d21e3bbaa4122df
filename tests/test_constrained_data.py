"""Constrained training data: the bounded problem's TPBVP (diagonal R), its failures where the
bounds make the target unreachable, and models that serve exactly those bounds."""

import numpy as np
import pytest

import octoolbox as ot


@pytest.fixture(scope="module")
def bounded():
    return ot.load_problem("paper_1d", constrained=True)  # |u| <= 20.1


@pytest.fixture(scope="module")
def constrained_data(bounded):
    # -4.6 and -4.3 lie below the paper's -4.0125: no input within the bound reaches the target
    return ot.generate_dataset(bounded, [-4.6, -4.3, -4.0, -3.0, -1.0, 0.5, 2.0, 4.0], constrained=True, workers=1,
                               progress=False)


def test_constrained_data_solve_the_bounded_tpbvp(bounded, constrained_data):
    d = constrained_data
    assert d.constrained and d.metadata["constrained"] is True
    assert d.fingerprint == bounded.fingerprint != bounded.unbounded_fingerprint
    assert sorted(f.x0[0] for f in d.failures) == [-4.6, -4.3]  # unreachable: failures with the solver's reason
    assert all(f.message for f in d.failures)
    i = list(d.x0[:, 0]).index(-4.0)
    ref = ot.solve_indirect(bounded, [-4.0])
    assert d.cost[i] == pytest.approx(ref.cost, rel=1e-9)
    free = ot.solve_indirect(bounded.unbounded(), [-4.0])
    assert abs(d.lam[i, 0, 0] - free.lam[0, 0]) > 1.0  # the bound is active: another co-state than the paper's data
    # the optimal input of the stored co-states honours the bound
    u = np.array([float(bounded.pmp.u_saturated(x, lam)) for x, lam in zip(d.x[i], d.lam[i])])
    assert np.all(np.abs(u) <= 20.1 + 1e-12) and np.any(np.abs(u) >= 20.1 - 1e-9)


def test_constrained_data_serve_only_their_bounds(bounded, constrained_data, tmp_path):
    path = constrained_data.save(tmp_path / "c.npz")
    back = ot.CostateDataset.load(path, problem=bounded)
    assert back.constrained and back.problem.fingerprint == bounded.fingerprint
    for other in (bounded.unbounded(), bounded.replace(u_max=30.0, u_min=-30.0)):
        with pytest.raises(ot.DatasetMismatchError):
            ot.CostateDataset.load(path, problem=other)
    model = ot.train_conn(constrained_data, horizon=5, hidden=(8,), epochs=3, lbfgs_steps=0, progress=False)
    assert model.fingerprint == bounded.fingerprint
    run = ot.simulate(bounded, ot.CoNNController(model, qp="clip"), [1.0], T=2.0)
    assert run.success and run.bounds_held
    with pytest.raises(ot.ModelMismatchError):
        ot.CoNNController(model, bounded.unbounded())
    model.save(tmp_path / "m.pt")
    with pytest.raises(ot.ModelMismatchError):
        ot.CoNN.load(tmp_path / "m.pt", bounded.unbounded())
    assert ot.CoNN.load(tmp_path / "m.pt").problem.fingerprint == bounded.fingerprint


def test_constrained_needs_bounds(bounded):
    with pytest.raises(ValueError, match="constrained: problem 'paper_1d' has no finite input bounds"):
        ot.generate_dataset(bounded.unbounded(), [1.0], constrained=True, progress=False)


def test_constrained_data_with_a_non_diagonal_r_store_the_box_qp_optimum():
    attitude = ot.load_problem("attitude", constrained=True)
    x0s = [[0.0, 0.4, 0.0, 0.05, 0.0, -0.05], [0.0, 0.0, 0.3, 0.0, 0.0, -0.05]]
    ds = ot.generate_dataset(attitude, x0s, constrained=True, progress=False, workers=1)
    assert ds.constrained and len(ds) == 2 and ds.fingerprint == attitude.fingerprint
    for i, x0 in enumerate(x0s):
        direct = ot.solve_direct(attitude, x0, N=1200)
        assert abs(ds.cost[i] - direct.cost) / direct.cost < 1e-4
    with pytest.raises(ot.UnsupportedProblemError, match="continuity_weight"):
        ot.train_conn(ds, horizon=5, continuity_weight=1.0, epochs=1, progress=False)
