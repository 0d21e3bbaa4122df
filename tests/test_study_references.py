"""Study references for problems whose expert is slow: the expert on a subset, the open-loop
optimum J*(x0) on every test state, a wider test box, and the bound-active subset."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

import octoolbox as ot
from octoolbox.study.evaluate import bound_active_time

USER_FILE = '''
import casadi as ca
import numpy as np

from octoolbox import ControlAffineProblem, Network, Study, Target, TestStates, TrainingStates, Variant


def make_problem():
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u")
    return ControlAffineProblem(x, u, ca.vertcat(x[1], -x[0] - x[1] + u), Q=np.eye(2), R=1.0,
                                T=8.0, dt=0.1, name="user_linear_refs")


def make_study():
    return Study(
        training=TrainingStates(low=(-1.0, -1.0), high=(1.0, 1.0), num=3),
        network=Network(hidden=(8,), horizon=5, epochs=2, variants=(
            Variant("plain", continuity_weight=0.0, label="CoNN"),
            Variant("con", continuity_weight=0.0, label="CoNN (constrained data)", constrained=True, aggregate=3),
            Variant("samp", continuity_weight=0.0, label="CoNN (sampled data)", sampled=True, aggregate=2))),
        tests=TestStates(count=3, seed=0),
        wide=TestStates(count=2, seed=1, scale=1.25),
        expert_runs=1,
        limit_runs=1,
        u_min=-0.5, u_max=0.5,
        bounded_tests=2,
        wide_bounded=TestStates(count=2, seed=4, scale=1.25),
        settle_tol=1.0,
        targets=(
            Target("interior.median_gap_vs_optimum reported", "{variant}: median gap vs J*"),
            Target("wide.reached_fraction reported", "{variant}: reached, wider box"),
            Target("interior_constrained.median_gap_active reported", "{variant}: bound active ({n_active} states)"),
        ),
    )
'''


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("refs")
    path = folder / "refs_study.py"
    path.write_text(USER_FILE)
    report = ot.reproduce(path, folder / "out", quick=True, workers=1, progress=False, verbose=False)
    return path, report


def test_the_expert_runs_on_a_subset_and_every_test_state_has_its_open_loop_optimum(run):
    path, report = run
    problem = ot.load_problem(path)
    interior = report["interior"]
    assert interior["n_expert"] == 1 and len(interior["x0"]) == 2  # quick: 2 test states, expert_runs min(k, 1)
    for x0, J in zip(interior["x0"], interior["J_optimum"]):
        assert J == pytest.approx(ot.solve_indirect(problem, np.array(x0)).cost, rel=1e-9)
    # the expert's zero-order-hold closed loop cannot beat the continuous optimum
    assert interior["expert_vs_optimum_median"] >= -1e-6
    for sec in ("interior", "wide"):
        gaps = np.array(report[sec]["plain"]["gap_vs_optimum"])
        assert np.all(gaps >= -1e-6), (sec, gaps)
        assert np.sum(np.isfinite(report[sec]["plain"]["gap"])) == 1  # vs the expert: its one run
    # the constrained-data variant runs on the bounded tests only; two of them (bounded_tests=2, quick)
    con = report["interior_constrained"]
    assert len(con["x0"]) == 2 and "con" in con and "con" not in interior
    assert con["u_max"] == [0.5]
    rows = {r["criterion"]: r for r in report["acceptance"]}
    assert any(c.startswith("con: bound active (") for c in rows)
    # the wider box on the bounded problem: its own states, the constrained-data variant and J* there too
    wide_con = report["wide_constrained"]
    assert len(wide_con["x0"]) == 2 and wide_con["u_max"] == [0.5] and "con" in wide_con and "plain" in wide_con
    assert not np.allclose(wide_con["x0"], con["x0"])
    bounded = problem.replace(u_min=-0.5, u_max=0.5)
    for x0, J in zip(wide_con["x0"], wide_con["J_optimum"]):
        assert J == pytest.approx(ot.solve_indirect(bounded, np.array(x0)).cost, rel=1e-9)


def test_a_sampled_data_variant_is_measured_against_the_sampled_data_limit(run):
    path, report = run
    problem = ot.load_problem(path)
    assert report["dataset_sampled"]["solved"] == report["dataset"]["solved"] == 9  # every training state
    model = ot.CoNN.load(path.parent / "out" / "samp.pt", problem)
    assert model.meta["sampled"]["dt"] == problem.dt
    for sec, bounded in (("interior", False), ("wide", False), ("interior_constrained", True), ("wide_constrained", True)):
        section = report[sec]
        J_limit = np.array(section["J_limit"])
        assert np.isfinite(J_limit[0]) and np.all(np.isnan(J_limit[1:]))  # limit_runs=1: the first state of each set
        target = problem.replace(u_min=-0.5, u_max=0.5) if bounded else problem
        x0 = np.array(section["x0"][0])
        assert J_limit[0] == pytest.approx(ot.sampled_data_optimum(target, x0, T=problem.T).cost, rel=1e-6)
        # no zero-order-hold closed loop beats the best zero-order-hold input sequence
        assert section["expert_median_gap_vs_limit"] >= -1e-6
        for key in ("plain", "con", "samp"):
            if key in section:
                assert section[key]["gap_vs_limit"][0] >= -1e-6 and section[key]["n_gap_vs_limit"] == 1
    assert "samp" in report["interior"] and "samp" in report["interior_constrained"]  # serves any bounds


def test_the_wider_box_is_the_training_box_scaled_about_its_centre():
    training = ot.TrainingStates(low=(0.0, -1.0), high=(2.0, 3.0), num=3)
    states = ot.TestStates(count=400, seed=3, scale=1.25).states(training, training.states())
    centre, half = np.array([1.0, 1.0]), 1.25 * np.array([1.0, 2.0])
    assert np.all(np.abs(states - centre) <= half)
    outside = np.any((states < np.array(training.low)) | (states > np.array(training.high)), axis=1)
    assert 0.2 < outside.mean() < 0.6  # 1 - 1/1.25^2 = 0.36 of the wider box lies outside
    with pytest.raises(ValueError, match="tests.scale"):
        ot.TestStates(scale=0.0)


def test_bound_active_time_of_held_and_sampled_inputs():
    t = np.linspace(0.0, 1.0, 11)
    held = np.zeros((10, 2))
    held[2:5, 0] = 1.0       # 0.3 s at the upper bound of input 0
    held[4:6, 1] = -2.0      # 0.2 s at the lower bound of input 1, overlapping 0.1 s
    assert bound_active_time(t, held, [-1.0, -2.0], [1.0, 2.0]) == pytest.approx(0.4)
    sampled = np.vstack([held, [[1.0, 0.0]]])  # node values: the last one starts no interval
    assert bound_active_time(t, sampled, [-1.0, -2.0], [1.0, 2.0]) == pytest.approx(0.4)
    assert bound_active_time(t, held, [-np.inf, -np.inf], [np.inf, np.inf]) == 0.0


def test_bad_reference_settings_are_refused_with_the_fix(tmp_path):
    box = ot.TrainingStates(low=(-1.0,), high=(1.0,), num=3)
    for kwargs, match in (({"expert_runs": True}, "expert_runs"), ({"expert_runs": -1}, "expert_runs"),
                          ({"bounded_tests": -2, "u_max": 1.0}, "bounded_tests"), ({"wide": 1.25}, "wide"),
                          ({"wide_bounded": 1.25, "u_max": 1.0}, "wide_bounded"),
                          ({"wide_bounded": ot.TestStates(scale=1.25)}, "no u_min/u_max")):
        with pytest.raises((ValueError, TypeError), match=match):
            ot.Study(training=box, **kwargs)
    problem = ot.load_problem("paper_1d")
    study = ot.Study(training=box, expert_runs=2, sim_T=problem.T / 2)
    from octoolbox.study.evaluate import Evaluator

    with pytest.raises(ValueError, match="leave sim_T out"):
        Evaluator(study, problem, box.states(), workers=1)


def test_test_states_in_a_box_of_their_own_and_bounded_tests_from_them():
    training = ot.TrainingStates(low=(-5.0,), high=(5.0,), num=11)
    own = ot.TestStates(count=200, seed=2, low=(-4.0,), high=(5.0,))
    states = own.states(training, training.states())
    assert states.shape == (200, 1) and states.min() >= -4.0 and states.max() <= 5.0
    assert states.min() < -3.5  # the whole of the box, not the training box's middle
    study = ot.Study(training=training, u_max=20.1, u_min=-20.1, bounded_tests=own)
    tests = ot.TestStates(count=3).states(training, training.states())
    np.testing.assert_array_equal(study.bounded_states(tests, training.states()), states)
    for flag, expected in ((True, tests), (2, tests[:2]), (False, tests[:0])):
        np.testing.assert_array_equal(replace(study, bounded_tests=flag).bounded_states(tests, training.states()),
                                      expected)
    assert study.quick().bounded_tests.count <= 3
    for kwargs, match in (({"low": (-1.0,)}, "both low and high"), ({"low": (1.0,), "high": (0.0,)}, "low < high")):
        with pytest.raises(ValueError, match=match):
            ot.TestStates(**kwargs)
    with pytest.raises(ValueError, match="training box 1"):
        ot.TestStates(low=(0.0, 0.0), high=(1.0, 1.0)).states(training, training.states())


def test_a_target_held_by_some_variants_only():
    from octoolbox.study.report import acceptance

    box = ot.TrainingStates(low=(-1.0,), high=(1.0,), num=3)
    net = ot.Network(variants=(ot.Variant("a", 0.0, "A"), ot.Variant("b", 0.0, "B")))
    target = ot.Target("interior.median_gap <= 0.01", "{variant}: median gap", variants=("b",))
    study = ot.Study(training=box, network=net, targets=(target,))
    report = {"interior": {"x0": [[0.5]], "a": {"median_gap": 0.5}, "b": {"median_gap": 0.001}}}
    rows = acceptance(study, report, ["a", "b"])
    assert [r["criterion"] for r in rows] == ["b: median gap"] and rows[0]["pass"]
    with pytest.raises(ValueError, match=r"variants \['c'\] are not among"):
        ot.Study(training=box, network=net, targets=(ot.Target("interior.median_gap <= 0.01", "x", variants=("c",)),))
    with pytest.raises(TypeError, match="tuple of variant names"):
        ot.Target("interior.median_gap <= 0.01", "x", variants="b")


def test_closed_loop_aggregation_adds_optimal_trajectories_from_the_models_own_closed_loops(run):
    path, report = run
    bounded = ot.load_problem(path).replace(u_min=-0.5, u_max=0.5)
    assert report["aggregated"]["con"] == [{"from": "loops", "states": 3, "solved": 3, "failed": 0}]
    assert "aggregate_con" in report["stages_s"]
    merged = ot.CostateDataset.load(path.parent / "out" / "dataset_con_aggregated.npz")
    first = ot.CostateDataset.load(path.parent / "out" / "dataset_constrained.npz")
    assert len(merged) == len(first) + 3 and merged.constrained
    np.testing.assert_array_equal(merged.x[: len(first)], first.x)
    for i in range(len(first), len(merged)):  # each added state's own optimal trajectory, as the training data
        assert merged.cost[i] == pytest.approx(ot.solve_indirect(bounded, merged.x0[i]).cost, rel=1e-6)
        assert not np.any(np.all(np.isclose(first.x0, merged.x0[i]), axis=1))  # a visited state, not a training one
    assert ot.CoNN.load(path.parent / "out" / "con.pt").meta["training"]["aggregate"] == 3


def test_aggregation_of_a_sampled_variant_adds_sampled_optima_of_its_closed_loops(run):
    path, report = run
    problem = ot.load_problem(path)
    assert report["aggregated"]["samp"] == [{"from": "loops", "states": 2, "solved": 2, "failed": 0}]
    merged = ot.CostateDataset.load(path.parent / "out" / "dataset_samp_aggregated.npz")
    first = ot.CostateDataset.load(path.parent / "out" / "dataset_sampled.npz")
    assert len(merged) == len(first) + 2 and merged.sampled and not merged.constrained
    assert merged.substeps == first.substeps
    for i in range(len(first), len(merged)):  # the sampled optimum from each added state, as the training data
        alone = ot.generate_dataset(problem, merged.x0[i : i + 1], sampled=True, workers=1, progress=False)
        assert merged.cost[i] == pytest.approx(alone.cost[0], rel=1e-6)
        np.testing.assert_allclose(merged.lam[i], alone.lam[0], rtol=1e-5, atol=1e-8)
        assert not np.any(np.all(np.isclose(first.x0, merged.x0[i]), axis=1))
    assert ot.CoNN.load(path.parent / "out" / "samp.pt").meta["sampled"]["substeps"] == first.substeps


def test_merging_datasets_of_another_kind_is_refused():
    problem = ot.load_problem("paper_1d")
    a = ot.generate_dataset(problem, np.array([[1.0], [2.0]]), workers=1, progress=False)
    b = ot.generate_dataset(problem, np.array([[3.0]]), workers=1, progress=False)
    merged = a.merge(b)
    assert len(merged) == 3 and merged.index.tolist() == [0, 1, 2]
    np.testing.assert_array_equal(merged.x0.ravel(), [1.0, 2.0, 3.0])
    c = ot.generate_dataset(problem.replace(u_min=-20.1, u_max=20.1), np.array([[1.0]]), workers=1, progress=False,
                            constrained=True)
    with pytest.raises(ot.DatasetMismatchError, match="merge data of one problem and kind only"):
        a.merge(c)
    with pytest.raises(TypeError, match="CostateDataset"):
        a.merge(np.zeros(3))
    with pytest.raises(ValueError, match="aggregate"):
        ot.Variant("v", 0.0, "V", aggregate=-1)


def test_a_variant_sets_its_own_lbfgs_polish_and_a_quick_run_uses_the_default(monkeypatch):
    import inspect

    from octoolbox.study.runner import _lbfgs_steps, _settings, _train

    default = inspect.signature(ot.train_conn).parameters["lbfgs_steps"].default
    plain, polished = ot.Variant("a", 0.0, "A"), ot.Variant("b", 0.0, "B", lbfgs_steps=3000)
    assert (_lbfgs_steps(plain), _lbfgs_steps(polished)) == (default, 3000)
    study = ot.Study(training=ot.TrainingStates(low=(-1.0,), high=(1.0,), num=3),
                     network=ot.Network(variants=(plain, polished)))
    assert [v.lbfgs_steps for v in study.network.variants] == [None, 3000]
    assert [v.lbfgs_steps for v in study.quick().network.variants] == [None, None]
    calls = []
    monkeypatch.setattr(ot, "train_conn", lambda data, **kwargs: calls.append(kwargs))
    for variant in (plain, polished):  # what the study's training passes on
        _train(None, None, _settings(study, variant), False, study)
    assert [c["lbfgs_steps"] for c in calls] == [default, 3000]
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="lbfgs_steps expected None or a count"):
            ot.Variant("v", 0.0, "V", lbfgs_steps=bad)


def test_a_variant_passes_its_descent_weight_to_training(monkeypatch):
    from octoolbox.study.runner import _settings, _train

    study = ot.Study(training=ot.TrainingStates(low=(-1.0,), high=(1.0,), num=3),
                     network=ot.Network(variants=(ot.Variant("a", 0.0, "A"), ot.Variant("b", 0.0, "B", descent_weight=0.01))))
    calls = []
    monkeypatch.setattr(ot, "train_conn", lambda data, **kwargs: calls.append(kwargs))
    for variant in study.network.variants:
        _train(None, None, _settings(study, variant), False, study)
    assert [c["descent_weight"] for c in calls] == [0.0, 0.01]
    for bad in (-0.1, float("nan"), True, np.bool_(True), "0.1"):
        with pytest.raises(ValueError, match="descent_weight expected a finite number >= 0"):
            ot.Variant("v", 0.0, "V", descent_weight=bad)
    # what train_conn takes, the variant takes (one predicate, validation.is_number): NumPy scalars too
    assert ot.Variant("v", 0.0, "V", descent_weight=np.float32(0.01)).descent_weight == np.float32(0.01)


def test_a_model_saved_before_the_descent_term_is_reused_for_a_variant_without_it(monkeypatch, tmp_path):
    from types import SimpleNamespace

    from octoolbox.study.runner import _reused_model, _settings

    study = ot.Study(training=ot.TrainingStates(low=(-1.0,), high=(1.0,), num=3))
    path = tmp_path / "conn.pt"
    path.write_bytes(b"")
    for variant, reused in ((ot.Variant("conn", 0.0, "CoNN"), True),
                            (ot.Variant("conn", 0.0, "CoNN", descent_weight=0.01), False)):
        settings = _settings(study, variant)
        old = {k: v for k, v in settings.items() if k != "descent_weight"}  # what an older model records
        model = SimpleNamespace(meta={"training": old})
        monkeypatch.setattr(ot.CoNN, "load", lambda *a, **k: model)
        assert (_reused_model(path, None, settings) is model) is reused


def test_the_gap_figure_gives_each_variant_one_colour_in_every_panel():
    """A section without some variant (the unbounded tests of a constrained-data CoNN) must
    not shift the other variants' colours in that panel."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from octoolbox.study.figures import _gap_distribution

    report = {"problem": "p",
              "interior": {"x0": [[0.0]] * 3, "a": {"gap": [0.01, 0.02, 0.03]}, "c": {"gap": [0.0, 0.1, 0.2]}},
              "interior_constrained": {"x0": [[0.0]] * 3, "a": {"gap": [0.01, 0.02, 0.03]},
                                       "b": {"gap": [0.02, 0.03, 0.04]}, "c": {"gap": [0.0, 0.1, 0.2]}}}
    fig = _gap_distribution(report, {"a": "A", "b": "B", "c": "C"})
    colours = [{line.get_label(): line.get_color() for line in ax.get_lines()} for ax in fig.axes]
    assert set(colours[0]) == {"A", "C"} and set(colours[1]) == {"A", "B", "C"}
    assert colours[0]["C"] == colours[1]["C"] and colours[0]["A"] == colours[1]["A"]
    assert len(set(colours[1].values())) == 3


def test_the_expert_benchmark_runs_from_every_bound_active_state_of_a_report(run):
    """``benchmarks/expert_active.py`` on the study's report: the expert's and every CoNN's line, counted over the
    same states as the report's ``n_active`` (not how good)."""
    import json
    import re
    import subprocess
    import sys
    from pathlib import Path

    path, report = run
    script = Path(__file__).resolve().parent.parent / "benchmarks" / "expert_active.py"
    report_file = path.parent / "out" / "report.json"
    n_active = json.loads(report_file.read_text())["interior_constrained"]["n_active"]
    proc = subprocess.run([sys.executable, str(script), "--report", str(report_file), "--problem", str(path),
                           "--workers", "1"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    if n_active == 0:
        assert "no bounded test state" in proc.stdout
        return
    assert f"{n_active} bounded test states with a bound active" in proc.stdout
    assert re.search(rf"expert in the loop: reached \d+ of {n_active} ", proc.stdout)
    for variant in ("plain", "con", "samp"):
        assert re.search(rf"^  {variant}: reached \d+ \(\d+%\)", proc.stdout, re.M), proc.stdout


def test_the_value_edge_benchmark_prints_the_bounded_optimum_next_to_the_model(run):
    """``benchmarks/value_edge.py`` on the study's constrained-data model: each row's J* is the bounded problem's
    direct optimum from that state and its lam0 the model's (to the printed digits); a bad state is refused."""
    import re
    import subprocess
    import sys
    from pathlib import Path

    path, _ = run
    script = Path(__file__).resolve().parent.parent / "benchmarks" / "value_edge.py"
    model_file = path.parent / "out" / "con.pt"
    model = ot.CoNN.load(model_file)
    nx = model.problem.nx
    start, end = np.full(nx, -0.4), np.full(nx, 0.3)
    proc = subprocess.run([sys.executable, str(script), "--model", str(model_file), "--points", "3",
                           "--start=" + ",".join(map(str, start)), "--end=" + ",".join(map(str, end))],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [line for line in proc.stdout.splitlines() if line.lstrip().startswith("[")]
    assert len(rows) == 3
    for s, line in zip((0.0, 0.5, 1.0), rows):
        x = start + s * (end - start)
        cells = re.findall(r"\[[^\]]*\]|-?\d+\.\d+", line)
        J = float(cells[1])
        lam0 = np.array([float(v) for v in cells[4].strip("[]").split(",")])
        assert J == pytest.approx(ot.solve_direct(model.problem, x).cost, abs=1e-4)
        np.testing.assert_allclose(lam0, model.lam0(x), atol=1e-3)
    bad = subprocess.run([sys.executable, str(script), "--model", str(model_file), "--start=1,2,3,4,5,6,7",
                          "--end=0"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "--start: expected" in bad.stderr


def test_a_reused_run_that_changes_only_the_seeds_keeps_the_aggregation_rounds(tmp_path):
    """The rounds' states come from models trained before the final network, so a ``--reuse`` run that changes
    only ``seeds`` (or ``alternatives``) reads the aggregated data back and trains the final network alone; a
    change the rounds depend on (here the descent weight) solves them again."""
    path = tmp_path / "rounds.py"
    path.write_text(USER_FILE)
    out = tmp_path / "out"
    first = ot.reproduce(path, out, quick=True, workers=1, progress=False, verbose=False)
    assert "aggregate_con" in first["stages_s"]
    merged = ot.CostateDataset.load(out / "dataset_con_aggregated.npz")
    # the sampled data's solves start from the study's continuous optima of the same states
    sampled, continuous = (ot.CostateDataset.load(out / f"{name}.npz") for name in ("dataset_sampled", "dataset"))
    assert sampled.metadata["generation"]["seeded"] == len(continuous) > 0
    path.write_text(USER_FILE.replace("constrained=True, aggregate=3)", "constrained=True, aggregate=3, seeds=2)"))
    again = ot.reproduce(path, out, quick=True, workers=1, reuse=True, progress=False, verbose=False)
    assert "aggregate_con" not in again["stages_s"] and "aggregated" not in again
    # two seeds of the variant's own settings and of the default saturation alternative (Variant.alternatives)
    assert again["selection"]["con"]["seeds"] == [0, 1, 0, 1]
    assert [s["saturation_weight"] for s in again["selection"]["con"]["settings"]] == [0.0, 0.0, 1.0, 1.0]
    kept = ot.CostateDataset.load(out / "dataset_con_aggregated.npz")
    np.testing.assert_array_equal(kept.x0, merged.x0)
    np.testing.assert_array_equal(kept.lam, merged.lam)
    assert ot.CoNN.load(out / "con.pt").meta["training"]["seeds"] == 2
    # a record written before saturation_weight existed (at its default, 0) still matches
    record_path = out / "dataset_con_aggregated.json"
    record = json.loads(record_path.read_text())
    del record["rounds_settings"]["saturation_weight"]
    record_path.write_text(json.dumps(record))
    path.write_text(USER_FILE.replace("constrained=True, aggregate=3)", "constrained=True, aggregate=3, seeds=3)"))
    old = ot.reproduce(path, out, quick=True, workers=1, reuse=True, progress=False, verbose=False)
    assert "aggregate_con" not in old["stages_s"] and old["selection"]["con"]["seeds"] == [0, 1, 2] * 2
    path.write_text(USER_FILE.replace("constrained=True, aggregate=3)",
                                      "constrained=True, aggregate=3, seeds=2, descent_weight=0.1)"))
    changed = ot.reproduce(path, out, quick=True, workers=1, reuse=True, progress=False, verbose=False)
    assert "aggregate_con" in changed["stages_s"] and changed["aggregated"]["con"][0]["states"] == 3


def test_a_reused_run_trains_again_the_models_whose_data_it_solved_again(tmp_path):
    """``--reuse`` keeps a model only with the data it was trained on: where a kind of data is solved again (its
    file gone, or made another way), that kind's models and aggregation rounds are made again too."""
    path = tmp_path / "rounds.py"
    path.write_text(USER_FILE)
    out = tmp_path / "out"
    ot.reproduce(path, out, quick=True, workers=1, progress=False, verbose=False)
    (out / "dataset_sampled.npz").unlink()
    again = ot.reproduce(path, out, quick=True, workers=1, reuse=True, progress=False, verbose=False)
    assert "data_sampled" in again["stages_s"] and (out / "dataset_sampled.npz").is_file()
    assert "aggregate_samp" in again["stages_s"]  # the sampled variant trained again, rounds and all
    assert "aggregate_con" not in again["stages_s"]  # the constrained one kept: its data were read back
