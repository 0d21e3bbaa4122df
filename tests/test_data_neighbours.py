"""generate_dataset's second pass: the neighbour check (local minima), rescues of failed
states from solved neighbours, tail rates and the HorizonWarning, and by_distance."""

from __future__ import annotations

import functools
import importlib
import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from octoolbox import Trajectory, load_problem, solve_direct, solve_indirect
from octoolbox.data import CostateDataset, DistanceTable, HorizonWarning, generate_dataset, uniform_grid
from octoolbox.data.neighbours import plan
from octoolbox.lqr import lqr

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from problems.vanderpol import make_problem  # noqa: E402

generate_module = importlib.import_module("octoolbox.data.generate")

#: From here the LQR-started direct solve of van der Pol (|u| <= 1, T = 30) lands in a local
#: optimum (29.93) with an extra swing; the optimum is 22.528.
LOCAL = (3.0, -2.3807)
#: Cold starts only, on small meshes: van der Pol (unbounded, T = 10) converges from
#: |x0| <= 1 but not from (1.5, 1.5) or further.
HARD = {"continuation": False, "direct_seed": False, "attempt_max_nodes": 400}
#: paper_1d solves only |x0| <= 1 on 210 nodes, re-seeded or not.
FAILING_1D = {"max_nodes": 210, "continuation": False, "direct_seed": False}


@pytest.fixture(scope="module")
def vdp30():
    return make_problem(constrained=True, T=30.0)


@pytest.fixture(scope="module")
def vdp10():
    return make_problem(T=10.0)


def _local_optimum(problem) -> Trajectory:
    """The +33 % local optimum from LOCAL: IPOPT started from the LQR guess (not from the
    unconstrained optimum, as solve_direct does by default)."""
    x0 = np.array(LOCAL)
    x, lam = lqr(problem).linear_closed_loop(x0, problem.t_grid)
    u = np.array([np.asarray(problem.pmp.u_unconstrained(a, b), dtype=float).ravel() for a, b in zip(x, lam)])
    guess = Trajectory(t=problem.t_grid, x=x, u=u, lam=lam, cost=np.nan, success=True, status=0, message="",
                       solve_time=0.0, method="lqr", T=problem.T, dt=problem.dt)
    return solve_direct(problem, x0, warm_start=guess)


def test_neighbour_check_lowers_a_local_minimum(vdp30, monkeypatch):
    seed = _local_optimum(vdp30)
    real = generate_module.solve_indirect
    first = {}

    @functools.wraps(real)
    def first_pass(problem, x0, **options):  # the first pass lands in the local optimum from LOCAL
        if np.allclose(x0, LOCAL):
            options = {**options, "initial_guess": seed, "direct_seed": False, "eps_schedule": (1e-5,)}
            result = real(problem, x0, **options)
            first["cost"] = result.cost
            return result
        return real(problem, x0, **options)

    monkeypatch.setattr(generate_module, "solve_indirect", first_pass)
    x0s = [LOCAL, (3.0, -2.2), (2.9, -2.38)]
    ds = generate_dataset(vdp30, x0s, constrained=True, workers=1, progress=False)
    assert first["cost"] == pytest.approx(29.93, abs=0.01)  # the first pass was at the local minimum
    gen = ds.metadata["generation"]
    assert gen["neighbour_check"] == 1 and gen["reseeded_lower"] >= 1 and 0 in gen["reseeded_lower_states"]
    assert 1 <= gen["second_pass_tasks"] <= 3 and gen["second_pass_wall_time"] > 0
    assert ds.cost[0] == pytest.approx(22.528, abs=0.01)
    np.testing.assert_allclose(ds.x[0, 0], LOCAL, atol=1e-6)
    # the state stores the re-seeded solve: its cost, x and lam agree with a plain solve
    ref = solve_indirect(vdp30, LOCAL)
    assert ds.cost[0] == pytest.approx(ref.cost, rel=1e-6)
    np.testing.assert_allclose(ds.lam[0], ref.resample().lam, atol=1e-3)
    # off: the local minimum stays
    off = generate_dataset(vdp30, x0s, constrained=True, workers=1, progress=False, neighbour_check=0)
    assert off.cost[0] == pytest.approx(29.93, abs=0.01) and off.metadata["generation"]["reseeded_lower"] == 0


def test_failed_states_are_rescued_from_solved_neighbours(vdp10):
    x0s = [(0.5, 0.5), (1.0, 1.0), (0.5, 1.0), (1.5, 1.5), (2.0, 2.0)]
    plain = generate_dataset(vdp10, x0s, workers=1, progress=False, solver_options=HARD, rescue=False)
    assert sorted(f.index for f in plain.failures) == [3, 4]  # the cold start fails from the far states
    ds = generate_dataset(vdp10, x0s, workers=1, progress=False, solver_options=HARD)
    gen = ds.metadata["generation"]
    assert len(ds) == 5 and not ds.failures
    assert (gen["rescued"], gen["rescued_states"], gen["neighbour_check"], gen["reseeded_lower"]) == (2, [3, 4], 0, 0)
    assert (gen["solved"], gen["failed"]) == (5, 0)
    for i in (3, 4):
        ref = solve_indirect(vdp10, x0s[i])
        assert ds.cost[i] == pytest.approx(ref.cost, rel=1e-6)
        np.testing.assert_allclose(ds.lam[i], ref.resample().lam, atol=1e-4)
    np.testing.assert_array_equal(ds.x[:3], plain.x)  # the states solved at once are kept as they were


def test_workers_and_chunks_do_not_change_the_second_pass(vdp10):
    x0s = [(0.5, 0.5), (1.0, 1.0), (0.5, 1.0), (1.0, 0.5), (1.5, 1.5), (2.0, 2.0)]
    kwargs = {"progress": False, "solver_options": HARD, "neighbour_check": 1}
    serial = generate_dataset(vdp10, x0s, workers=1, **kwargs)
    pooled = generate_dataset(vdp10, x0s, workers=2, chunksize=1, **kwargs)
    assert pooled.metadata["generation"]["executor"] == "ProcessPoolExecutor"
    assert serial.metadata["generation"]["rescued"] == 2
    for name in ("x0", "x", "lam", "index", "status", "iterations", "cost", "tail_rate"):
        np.testing.assert_array_equal(getattr(pooled, name), getattr(serial, name), err_msg=name)
    for key in ("rescued", "rescued_states", "reseeded_lower", "reseeded_lower_states", "second_pass_tasks"):
        assert pooled.metadata["generation"][key] == serial.metadata["generation"][key], key


def test_plan_uses_first_pass_neighbours_in_scaled_x0():
    x0s = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 4.0], [3.0, 0.0], [0.0, 30.0]])
    success = np.array([True, True, True, False, True])
    rows, is_rescue, seeds = plan(x0s, success, 1, True)
    np.testing.assert_array_equal(rows, [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(is_rescue, [False, False, False, True, False])
    assert seeds[0, 0] == 2  # x2 spreads ten times as much as x1: (0, 4) is nearer than (1, 0)
    assert seeds[3].tolist() == [1, 0]  # a rescue tries max(k, 2) solved neighbours, nearest first
    assert all(seeds[i, 0] != rows[i] for i in range(5))  # never the state itself
    assert plan(x0s, success, 0, False)[0].size == 0


def test_horizon_warning_for_a_short_horizon():
    short = make_problem(T=2.0)
    with pytest.warns(HorizonWarning, match=r"do not settle within T = 2 s.*worst x0 = \[.*tail_rate.*longer T"):
        ds = generate_dataset(short, [(3.0, 3.0), (-2.0, 2.5)], workers=1, progress=False)
    assert np.all(ds.tail_rate > 1e-3) and ds.metadata["generation"]["unsettled"] == len(ds)
    ref = solve_indirect(short, (3.0, 3.0))
    assert ds.tail_rate[0] == pytest.approx(ref.tail_rate, rel=1e-6)
    with warnings.catch_warnings():
        warnings.simplefilter("error", HorizonWarning)
        near = generate_dataset(make_problem(T=10.0), [(0.5, 0.5), (-0.3, 0.2)], workers=1, progress=False)
    assert np.all(near.tail_rate < 1e-3) and near.metadata["generation"]["unsettled"] == 0


def test_by_distance_counts_every_state():
    paper = load_problem("paper_1d")
    ds = generate_dataset(paper, uniform_grid(-5.0, 5.0, 11), workers=1, progress=False, solver_options=FAILING_1D)
    assert len(ds.failures) == 9 and ds.metadata["generation"]["rescued"] == 0  # 0 and 1 solve
    assert all("re-seeded from" in f.message and "mesh nodes" in f.message for f in ds.failures)
    table = ds.by_distance(bins=3)
    assert isinstance(table, DistanceTable) and 1 <= len(table) <= 3
    assert sum(r["count"] for r in table) == 11
    assert sum(r["solved"] for r in table) == 2 and sum(r["failed"] for r in table) == 9
    assert table[0]["low"] == 0.0 and table[-1]["high"] == 5.0
    assert table[0]["success_rate"] == pytest.approx(2 / 3) and table[-1]["success_rate"] == 0.0
    assert all(r["median_solve_time"] > 0 for r in table)
    assert "success" in str(table) and len(str(table).splitlines()) == len(table) + 1
    assert sum(r["count"] for r in ds.by_distance()) == 11
    with pytest.raises(ValueError, match=r"bins: expected a positive integer"):
        ds.by_distance(bins=0)
    with pytest.raises(ValueError, match=r"target: expected 1 entries"):
        ds.by_distance(target=[0.0, 0.0])


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"neighbour_check": -1}, ValueError, r"neighbour_check: expected None or an integer >= 0.*got -1"),
        ({"neighbour_check": 1.5}, TypeError, r"neighbour_check: expected None or an integer"),
        ({"neighbour_check": True}, TypeError, r"neighbour_check: expected None or an integer"),
        ({"rescue": "yes"}, TypeError, r"rescue: expected True or False"),
        ({"solver_options": {"horizon": "auto"}}, TypeError, r"'horizon' is not allowed here.*longer T"),
    ],
)
def test_second_pass_argument_errors(kwargs, error, match):
    if "horizon" in kwargs.get("solver_options", {}) and "horizon" not in solve_indirect.__code__.co_varnames:
        pytest.skip("solve_indirect has no horizon option")
    with pytest.raises(error, match=match):
        generate_dataset(load_problem("paper_1d"), [[1.0]], progress=False, **kwargs)


def test_tail_rate_is_saved_and_old_files_still_load(tmp_path):
    paper = load_problem("paper_1d")
    ds = generate_dataset(paper, [[1.0], [-2.0]], workers=1, progress=False)
    assert np.all(np.isfinite(ds.tail_rate)) and ds.subset([1]).tail_rate[0] == ds.tail_rate[1]
    back = CostateDataset.load(ds.save(tmp_path / "d.npz"))
    np.testing.assert_array_equal(back.tail_rate, ds.tail_rate)
    with np.load(tmp_path / "d.npz") as npz:  # a file written before tail_rate was stored
        arrays = {k: npz[k] for k in npz.files if k != "tail_rate"}
    assert json.loads(str(arrays["metadata"]))["format_version"] == 1
    np.savez(tmp_path / "old.npz", **arrays)
    old = CostateDataset.load(tmp_path / "old.npz", problem=paper)
    assert old.tail_rate.shape == (2,) and np.isnan(old.tail_rate).all()
    np.testing.assert_array_equal(old.lam, ds.lam)
    assert "tail rate" not in old.summary() and "tail rate at T" in ds.summary()


def test_resumed_constrained_run_reruns_the_second_pass(tmp_path):
    bounded = load_problem("paper_1d", constrained=True)
    x0s = [-4.3, -4.0, -3.0, 0.5, 2.0]
    fresh = generate_dataset(bounded, x0s, constrained=True, workers=1, progress=False, checkpoint=tmp_path / "c")
    again = generate_dataset(bounded, x0s, constrained=True, workers=1, progress=False, checkpoint=tmp_path / "c")
    assert again.metadata["generation"]["solved_now"] == 0
    assert again.metadata["generation"]["second_pass_tasks"] == fresh.metadata["generation"]["second_pass_tasks"] >= 1
    for name in ("x", "lam", "index", "cost", "tail_rate"):
        np.testing.assert_array_equal(getattr(again, name), getattr(fresh, name), err_msg=name)
    assert [f.index for f in again.failures] == [0]  # unreachable within the bound: no neighbour rescues it


def test_progress_line_names_the_rescued(vdp10, capfd):
    generate_dataset(vdp10, [(0.5, 0.5), (1.0, 1.0), (1.5, 1.5)], workers=1, solver_options=HARD)
    out, err = capfd.readouterr()
    assert out == "" and "3/3 solved, 0 failed" in err and "1 rescued from a neighbour" in err


def test_plan_seeds_only_from_neighbours_that_predict_a_lower_value():
    x0s = np.array([[0.0], [1.0], [2.0]])
    lam0 = np.array([[1.0], [1.0], [1.0]])
    # state 1 at 1.5: both neighbours predict 1.0 (0 + 1 * 1) or 1.0 (2 - 1): below, so both seed it;
    # states 0 and 2 sit on the line through their neighbours: nothing predicts lower, no task
    cost = np.array([0.0, 1.5, 2.0])
    rows, is_rescue, seeds = plan(x0s, np.ones(3, bool), 2, False, cost, lam0)
    assert rows.tolist() == [1] and not is_rescue.any() and sorted(seeds[0].tolist()) == [0, 2]


def test_plan_leaves_one_smooth_convex_branch_alone():
    # V = x^2 / 2 + x^4 / 4 sampled with its exact gradient: one branch, no task, although the
    # tangent from every neighbour lies below it (a first-order screen would flag all 21)
    x0s = np.linspace(-2.0, 2.0, 21)[:, None]
    cost, lam0 = 0.5 * x0s[:, 0] ** 2 + 0.25 * x0s[:, 0] ** 4, x0s + x0s**3
    assert plan(x0s, np.ones(21, bool), 2, False, cost, lam0)[0].size == 0
    # one state on a 30 % higher branch (a local optimum) is flagged, and only it
    cost[7] *= 1.3
    assert plan(x0s, np.ones(21, bool), 2, False, cost, lam0)[0].tolist() == [7]
