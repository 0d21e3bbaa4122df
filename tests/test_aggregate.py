"""Closed-loop data aggregation's draws: where departure_states looks, and its bad input."""

import dataclasses

import numpy as np
import pytest
import torch

import octoolbox as ot
from octoolbox.network.training import _lqr_gains
from octoolbox.study.aggregate import closed_loop_states, departure_states
from octoolbox.study.evaluate import conn_run


@pytest.fixture(scope="module")
def problem():
    return ot.load_problem("double_integrator")


@pytest.fixture(scope="module")
def lqr_model(problem):
    """A CoNN whose co-state is the LQR's, P x (its MLP's output zeroed): the optimal feedback
    of this linear problem, up to the zero-order hold and the finite horizon."""
    torch.manual_seed(0)
    nx = problem.nx
    model = ot.CoNN(nx, 4, dt=problem.dt, x_target=problem.x_target, P_lqr=_lqr_gains(problem, 4),
                    x_mean=np.zeros(nx), x_std=np.ones(nx), out_scale=1.0, hidden=(8, 8), x_low=np.full(nx, -3.0),
                    x_high=np.full(nx, 3.0), problem=problem)
    with torch.no_grad():
        model.mlp[-1].weight.zero_()
        model.mlp[-1].bias.zero_()
    return model.eval()


@pytest.fixture(scope="module")
def data(problem):
    x0s = np.array([[1.0, 0.0], [-0.5, 0.8], [0.3, -1.0]])
    return ot.generate_dataset(problem, x0s, workers=1, progress=False)


def test_near_optimal_loops_give_no_departures(problem, lqr_model, data):
    """The LQR feedback's loops cost within a few per mille of their optimal trajectories: none
    costs 1.1 times its optimum, so there is nothing to draw; with a ratio below their actual
    ratios they count, and offer states."""
    ratios = np.array([conn_run(problem, lqr_model, x0).cost for x0 in data.x0]) / data.cost
    assert np.all((ratios > 1.0) & (ratios < 1.01))
    assert departure_states(problem, lqr_model, data, count=100).shape == (0, problem.nx)
    assert len(departure_states(problem, lqr_model, data, count=100, ratio=(1.0 + ratios.min()) / 2)) > 0


def test_the_window_around_the_departure(problem, lqr_model, data):
    """Reference trajectories equal to the loops' own states up to sample k0 and 10 state
    units away from it on: the departure is k0, and the draw (count above the candidates) is
    every ``every``-th state of each loop from ``before`` samples before k0 to ``after`` after."""
    runs = [conn_run(problem, lqr_model, x0) for x0 in data.x0]
    N = len(data.t)
    assert all(len(run.x) == N for run in runs)
    k0s = (7, 12, 20)
    x = np.stack([run.x + 10.0 * (np.arange(N) >= k0)[:, None] for run, k0 in zip(runs, k0s)])
    shifted = dataclasses.replace(data, x=x, cost=np.array([run.cost for run in runs]) / 2)
    before, after, every = 4, 6, 2
    got = departure_states(problem, lqr_model, shifted, count=1000, before=before, after=after, every=every)
    expected = np.concatenate([run.x[k0 - before:k0 + after + 1:every] for run, k0 in zip(runs, k0s)])
    np.testing.assert_array_equal(got, expected)
    # loops that cost less than their (recorded) optimum do not count
    cheap = dataclasses.replace(shifted, cost=np.array([runs[0].cost / 2, 2 * runs[1].cost, 2 * runs[2].cost]))
    np.testing.assert_array_equal(departure_states(problem, lqr_model, cheap, count=1000, before=before, after=after,
                                                   every=every), runs[0].x[k0s[0] - before:k0s[0] + after + 1:every])


def test_the_draw_is_a_seeded_subset(problem, lqr_model, data):
    """count below the candidates: a subset of them, in their order, the same for the same seed."""
    runs = [conn_run(problem, lqr_model, x0) for x0 in data.x0]
    x = np.stack([run.x + 10.0 * (np.arange(len(data.t)) >= 10)[:, None] for run in runs])
    shifted = dataclasses.replace(data, x=x, cost=np.array([run.cost for run in runs]) / 2)
    every = departure_states(problem, lqr_model, shifted, count=1000)
    some = departure_states(problem, lqr_model, shifted, count=5, seed=3)
    assert some.shape == (5, problem.nx)
    rows = [int(np.flatnonzero(np.all(every == s, axis=1))[0]) for s in some]
    assert rows == sorted(rows)
    np.testing.assert_array_equal(some, departure_states(problem, lqr_model, shifted, count=5, seed=3))
    uniform = closed_loop_states(problem, lqr_model, data.x0, count=5, seed=3)
    assert uniform.shape == (5, problem.nx)


@pytest.mark.parametrize("kwargs, match", [
    ({"count": 0}, "count: expected a positive integer"),
    ({"count": 5, "every": 0}, "every: expected a positive integer"),
    ({"count": 5, "before": -1}, "before: expected an integer >= 0"),
    ({"count": 5, "after": 1.5}, "after: expected an integer >= 0"),
    ({"count": 5, "ratio": 1.0}, "ratio: expected a number > 1"),
    ({"count": 5, "ratio": float("nan")}, "ratio: expected a number > 1"),
    ({"count": 5, "deviation": 0.0}, "deviation: expected a positive distance"),
])
def test_bad_arguments(problem, lqr_model, data, kwargs, match):
    with pytest.raises(ValueError, match=match):
        departure_states(problem, lqr_model, data, **kwargs)


def test_a_dataset_without_costs(problem, lqr_model, data):
    """Costs are what tell a costly loop: a dataset that records none is an error that says so."""
    bare = dataclasses.replace(data, cost=None)
    assert np.all(np.isnan(bare.cost))
    with pytest.raises(ValueError, match="records no costs"):
        departure_states(problem, lqr_model, bare, count=5)


def test_the_variant_lists_its_rounds():
    assert ot.Variant("v", 0.0, "V").aggregation == ()
    assert ot.Variant("v", 0.0, "V", aggregate=3, aggregate_from="departures").aggregation == (("departures", 3),)
    assert ot.Variant("v", 0.0, "V", aggregate=(3, 2)).aggregation == (("loops", 3), ("loops", 2))
    two = ot.Variant("v", 0.0, "V", aggregate=(3, 2), aggregate_from=("loops", "departures"))
    assert two.aggregation == (("loops", 3), ("departures", 2))
    assert ot.Variant("v", 0.0, "V", aggregate=(3, 0), aggregate_from=("loops", "departures")).aggregation == (("loops", 3),)


@pytest.mark.parametrize("kwargs, match", [
    ({"aggregate": 3, "aggregate_from": "edges"}, "aggregate_from expected one of 'loops', 'departures' or a tuple"),
    ({"aggregate": (3, 2), "aggregate_from": ("loops",) * 3}, "names 3 sources for 2 rounds"),
    ({"aggregate": (), "aggregate_from": "loops"}, "aggregate expected a count >= 0"),
    ({"aggregate": (3, -1)}, "aggregate expected a count >= 0"),
    ({"seeds": 0}, "seeds expected a count >= 1 of trainings"),
    ({"seeds": 2.0}, "seeds expected a count >= 1 of trainings"),
    ({"seeds": True}, "seeds expected a count >= 1 of trainings"),
])
def test_bad_rounds(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ot.Variant("v", 0.0, "V", **kwargs)


def test_study_options_reach_make_study():
    """load_study passes its keyword arguments to make_study (``--option KEY=VALUE``), and names
    the ones it does not take, with those it does."""
    study = ot.load_study("cartpole", departures=7)
    assert [v.aggregation for v in study.network.variants if v.name == "conn_con"] == [(("loops", 600), ("departures", 7))]
    with pytest.raises(TypeError, match=r"does not take option\(s\) \['departure'\]; make_study accepts "
                                        r"\['sampled_constrained', 'departures', 'seeds', 'saturation'\]"):
        ot.load_study("cartpole", departure=7)
    assert [v.seeds for v in ot.load_study("cartpole", seeds=2).network.variants] == [1, 1, 2, 1]
    weights = {v.name: v.saturation_weight for v in ot.load_study("vanderpol", saturation=True).network.variants}
    assert weights == {"conn": 0.0, "conn_cl": 0.0, "conn_con": 1.0, "conn_sc": 1.0}
