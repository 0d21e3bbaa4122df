"""Studies as data: a user's problem file with make_study runs through the generic runner and
the CLI, targets decide pass and MISS, and octoolbox/ holds no problem names."""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import octoolbox as ot
from octoolbox.study.report import acceptance, format_report

ROOT = Path(__file__).resolve().parent.parent

USER_FILE = '''
import casadi as ca
import numpy as np

from octoolbox import ControlAffineProblem, Network, Run, Study, Target, TestStates, TrainingStates, Variant


def make_problem():
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u")
    return ControlAffineProblem(x, u, ca.vertcat(x[1], -x[0] - x[1] + u), Q=np.eye(2), R=1.0,
                                T=6.0, dt=0.1, name="user_linear_2d")


def make_study():
    return Study(
        training=TrainingStates(low=(-1.0, -1.0), high=(1.0, 1.0), num=(4, 3)),
        network=Network(hidden=(8,), horizon=5, epochs=2, variants=(
            Variant("plain", continuity_weight=0.0, label="CoNN"), Variant("smooth", continuity_weight=1.0, label="CoNN (cl)"))),
        tests=TestStates(count=3, seed=0),
        unseen=((1.5, -1.5),),
        u_min=-0.5, u_max=0.5,
        bounded=((0.8, 0.8),),
        disturbance=(Run((0.5, 0.0), bounded=True),),
        sampled_limit=(Run((1.5, -1.5)),),
        settle_tol=1.0,
        targets=(
            Target("interior.max_final_distance <= 1.0", "{variant}: max |x(T)| over {n} states"),
            Target("interior.median_abs_gap <= -1", "{variant}: an impossible target"),
            Target("unseen.J_ratio <= 100", "{variant}: unseen x0 = {x0}: J / J_expert"),
            Target("unseen.variants_passing non-empty", "unseen: some variant passes"),
            Target("constrained.bounds_held == True", "{variant}: bounded x0 = {x0}: bounds held", order="state"),
            Target("disturbance.final_distance reported", "{variant}: disturbance x0 = {x0}{bounded_note}"),
        ),
    )
'''


@pytest.fixture(scope="module")
def user_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("user")
    path = folder / "linear_study.py"
    path.write_text(USER_FILE)
    out = folder / "out"
    report = ot.reproduce(path, out, quick=True, workers=2, progress=False, verbose=False)
    return path, out, report


def test_a_user_file_with_make_study_runs_through_the_generic_runner(user_run):
    path, out, report = user_run
    assert report["problem"] == "user_linear_2d"
    # quick: a coarser grid of the same box (3 x 3 <= the 4 x 3 declared), the declared variants
    assert report["dataset"]["solved"] == 9
    assert set(report["stages_s"]) == {"data", "train_plain", "train_smooth", "evaluate", "total"}
    assert np.asarray(report["interior"]["x0"]).shape == (2, 2)
    for name in ("plain.pt", "smooth.pt", "dataset.npz", "report.json", "loss_plain.png", "loss_smooth.png",
                 "unseen_x0_1.5_-1.5.png", "constrained_x0_0.8_0.8.png", "disturbance.png", "phase.png", "gaps.png"):
        assert (out / name).is_file(), name
    # the bounded variant is the study's u bounds on the file's problem
    assert report["constrained"][0]["u_max"] == 0.5
    assert all(report["constrained"][0][k]["bounds_held"] for k in ("plain", "smooth"))
    assert report["sampled_limit"][0]["J_sampled_limit"] <= report["sampled_limit"][0]["J_expert"] * (1 + 1e-9)
    json.loads((out / "report.json").read_text())


def test_targets_decide_pass_and_miss(user_run):
    _, _, report = user_run
    rows = {row["criterion"]: row for row in report["acceptance"]}
    assert not rows["plain: an impossible target"]["pass"] and not rows["smooth: an impossible target"]["pass"]
    assert rows["plain: max |x(T)| over 2 states"]["pass"]
    assert rows["plain: unseen x0 = (1.5, -1.5): J / J_expert"]["target"] == "<= 100"
    assert rows["unseen: some variant passes"]["value"] == [k for k in ("plain", "smooth")
                                                              if rows[f"{k}: unseen x0 = (1.5, -1.5): J / J_expert"]["pass"]]
    assert rows["plain: disturbance x0 = (0.5, 0) (constrained)"]["target"] == "reported"
    assert rows["plain: disturbance x0 = (0.5, 0) (constrained)"]["pass"]
    # order="state": every variant of the bounded state before the next target group
    names = [row["criterion"] for row in report["acceptance"]]
    assert names.index("plain: bounded x0 = (0.8, 0.8): bounds held") + 1 == names.index(
        "smooth: bounded x0 = (0.8, 0.8): bounds held")
    text = format_report(report)
    assert "[MISS] plain: an impossible target" in text and "unseen x0 = (1.5, -1.5)" in text


def test_the_cli_runs_a_user_file_and_reuses_its_artifacts(user_run):
    path, out, _ = user_run
    proc = subprocess.run([sys.executable, "-m", "octoolbox.cli", "reproduce", str(path), "--quick", "--reuse",
                           "--no-progress", "--workers", "1", "--out", str(out)], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr  # quick: MISS rows do not fail the command
    assert "[MISS] smooth: an impossible target" in proc.stdout
    report = json.loads((out / "report.json").read_text())
    assert report["stages_s"]["train_plain"] < 5 and report["stages_s"]["data"] < 5  # reused


def test_a_constrained_data_variant_runs_beside_the_paper_ones_on_the_bounded_problem_only(tmp_path):
    text = USER_FILE.replace(
        'Variant("smooth", continuity_weight=1.0, label="CoNN (cl)"))),',
        'Variant("smooth", continuity_weight=1.0, label="CoNN (cl)"), '
        'Variant("knows", continuity_weight=0.0, label="CoNN (constrained data)", constrained=True))),'
    ).replace("targets=(", "bounded_tests=True, targets=(")
    assert "knows" in text and "bounded_tests=True" in text
    path = tmp_path / "with_bounds.py"
    path.write_text(text)
    report = ot.reproduce(path, tmp_path / "out", quick=True, workers=1, progress=False, verbose=False)
    assert (tmp_path / "out" / "dataset_constrained.npz").is_file() and "data_constrained" in report["stages_s"]
    data = ot.CostateDataset.load(tmp_path / "out" / "dataset_constrained.npz")
    assert data.constrained and data.problem.u_max[0] == 0.5
    assert "knows" not in report["interior"] and "knows" not in report["unseen"][0]  # the unbounded problem: no
    assert "knows" in report["interior_constrained"] and "knows" in report["constrained"][0]  # the bounded: yes
    assert report["interior_constrained"]["knows"]["bounds_held_all"]
    criteria = [row["criterion"] for row in report["acceptance"]]
    assert "knows: bounded x0 = (0.8, 0.8): bounds held" in criteria
    assert not any(c.startswith("knows: max |x(T)|") for c in criteria)
    assert "knows" in format_report(report)


def test_references_are_cached_and_reused_exactly(user_run, tmp_path):
    """Expert runs, sampled-data limits and direct solutions come back from the cache bit for
    bit, in a run with another output folder that shares the cache folder."""
    path, out, first = user_run
    cached = sorted((out / "references").glob("*.npz"))
    assert {p.name.split("-")[0] for p in cached} == {"expert", "limit", "direct"}
    again = ot.reproduce(path, tmp_path / "again", quick=True, workers=1, cache=out / "references", progress=False,
                         verbose=False)
    assert sorted((out / "references").glob("*.npz")) == cached  # nothing recomputed, nothing added
    from octoolbox.io import plain

    for section in ("interior", "unseen", "sampled_limit", "disturbance"):  # as text: NaN (no state) equals NaN
        assert json.dumps(plain(again[section])) == json.dumps(plain(first[section]))
    from octoolbox.study.cache import ReferenceCache

    damaged = cached[0]
    damaged.write_bytes(b"not an archive")  # an unreadable entry is recomputed, never trusted
    ev = ReferenceCache(out / "references", {False: None, True: None}, None)
    assert ev.get(("expert", (0.0,), False, False)) is None


def test_a_problem_without_a_study_is_a_clear_error(tmp_path):
    with pytest.raises(ot.ProblemNotFoundError, match="make_study"):
        ot.load_study("double_integrator")
    path = tmp_path / "no_study.py"
    path.write_text(USER_FILE.split("def make_study")[0])
    with pytest.raises(ot.ProblemNotFoundError, match=r"no_study\.py.*make_study"):
        ot.load_study(path)
    proc = subprocess.run([sys.executable, "-m", "octoolbox.cli", "reproduce", str(path), "--quick", "--out",
                           str(tmp_path / "out")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "make_study" in proc.stderr and "Traceback" not in proc.stderr


def test_library_studies_are_listed_and_loaded():
    assert {"paper_1d", "vanderpol"} <= set(ot.list_studies())
    assert "double_integrator" not in ot.list_studies()
    for name in ot.list_studies():
        study = ot.load_study(name)
        assert isinstance(study, ot.Study) and study.nx == ot.load_problem(name).nx and study.targets


def test_the_paper_study_declares_the_paper_settings():
    study = ot.load_study("paper_1d")
    assert study.training.states().shape == (101, 1) and np.array_equal(study.training.states(), ot.uniform_grid(-5, 5, 101))
    assert study.network.hidden == (32, 32) and study.network.horizon == 11 and study.network.epochs == 100
    assert [(v.name, v.continuity_weight, v.constrained, v.sampled) for v in study.network.variants] == [
        ("conn", 0.0, False, False), ("conn_cl", 1.0, False, False), ("conn_con", 0.0, True, False),
        ("conn_s", 0.0, False, True)]
    assert study.limit_runs == 20
    assert (study.tests.count, study.tests.seed) == (20, 1)
    assert (study.bounded_tests.count, study.bounded_tests.low, study.bounded_tests.high) == (20, (-4.0,), (5.0,))
    assert study.unseen == ((20.0,), (-10.0,)) and study.bounded == ((-4.0,),)
    bounded = study.bounded_problem(ot.load_problem("paper_1d"))
    assert bounded.fingerprint == ot.load_problem("paper_1d", constrained=True).fingerprint
    quick = study.quick()
    assert quick.training.count == 11 and quick.tests.count == 2 and quick.network.epochs == 3


def _paper_like_report(study, gap=1e-3):
    variants = [v.name for v in study.network.variants]
    fake = {k: {"median_abs_gap": gap, "max_abs_gap": 2 * gap, "median_gap": gap, "max_final_distance": 1e-6,
                "reached_fraction": 1.0} for k in variants}
    return {
        "problem": "p", "study": study.as_dict(), "interior": {"x0": np.zeros((20, 1)), **fake},
        "unseen": [{"x0": [20.0], "J_expert": 10.0, **{k: {"J": 10.1, "gap": 0.01, "final_distance": 3e-6} for k in variants}},
                   {"x0": [-10.0], "J_expert": 10.0, **{k: {"J": 12.0, "gap": 0.2, "final_distance": 3e-6} for k in variants}}],
        "constrained": [{"x0": [-4.0], "u_max": 20.1, "J_expert": 1.0, "J_direct_open_loop": 1.0,
                         **{k: {"J": 1.0, "gap": -1e-4, "bounds_held": True, "max_dist_to_direct": 0.1} for k in variants}}],
        "disturbance": [{"x0": [-4.0], "constrained": True, "expert_final_distance": 1e-4,
                         **{k: {"J": 1.0, "final_distance": 7e-4} for k in variants}}],
        "sampled_limit": [],
    }


def test_the_paper_targets_give_the_rows_of_the_coNN_issue():
    study = ot.load_study("paper_1d")
    report = _paper_like_report(study)
    rows = acceptance(study, report, ["conn", "conn_cl"])
    assert [(r["criterion"], r["target"], r["pass"]) for r in rows] == [
        ("conn: median |gap|, 20 unseen interior states", "<= 0.002", True),
        ("conn: max |gap|, interior", "<= 0.01", True),
        ("conn: max |x(T)|, interior", "<= 1e-4", True),
        ("conn_cl: median |gap|, 20 unseen interior states", "<= 0.002", True),
        ("conn_cl: max |gap|, interior", "<= 0.01", True),
        ("conn_cl: max |x(T)|, interior", "<= 1e-4", True),
        ("conn: unseen x0 = 20: J / J_expert (|x(T)| = 3.0e-06)", "<= 1.05 and |x(T)| <= 1e-3", True),
        ("conn: unseen x0 = -10: J / J_expert (|x(T)| = 3.0e-06)", "<= 1.05 and |x(T)| <= 1e-3", False),
        ("conn_cl: unseen x0 = 20: J / J_expert (|x(T)| = 3.0e-06)", "<= 1.05 and |x(T)| <= 1e-3", True),
        ("conn_cl: unseen x0 = -10: J / J_expert (|x(T)| = 3.0e-06)", "<= 1.05 and |x(T)| <= 1e-3", False),
        ("unseen: the better variant passes both", "non-empty", False),
        ("conn: constrained x0 = -4: bounds held", "True", True),
        ("conn: constrained x0 = -4: |gap|", "<= 0.005", True),
        ("conn_cl: constrained x0 = -4: bounds held", "True", True),
        ("conn_cl: constrained x0 = -4: |gap|", "<= 0.005", True),
        ("conn: disturbance x0 = -4 (constrained): |x(10 s)|", "<= 1e-3", True),
        ("conn_cl: disturbance x0 = -4 (constrained): |x(10 s)|", "<= 1e-3", True),
    ]
    assert rows[7]["value"] == pytest.approx(1.2) and rows[10]["value"] == []
    # a threshold is a field of the study: the same report misses a stricter one
    strict = dataclasses.replace(study, targets=(ot.Target("interior.median_abs_gap <= 1e-4", "{variant}"),))
    assert [r["pass"] for r in acceptance(strict, report, ["conn", "conn_cl"])] == [False, False]


def test_the_vanderpol_targets_report_the_paper_conns_and_hold_the_constrained_one():
    study = ot.load_study("vanderpol")
    report = _paper_like_report(study)
    report["interior"].pop("conn_con", None)  # as the runner leaves it: no unbounded runs of constrained data
    report["interior_constrained"] = {"expert_reached_fraction": 0.5, **{k: {
        "bounds_held_all": True, "reached_fraction": 0.1, "median_gap": 0.3,
        "p95_gap": 0.6, "reached_where_expert_reached": 0.2,
        "max_abs_gap": 0.5} for k in ("conn", "conn_cl", "conn_con")}}
    rows = acceptance(study, report, ["conn", "conn_cl", "conn_con"])
    assert [r["criterion"] for r in rows[:6]] == [
        "conn: median |gap|, 20 unseen interior states", "conn: fraction reaching |x(T)| <= 0.01",
        "conn: median gap, interior", "conn: bounded, bounds held at every step of every run",
        "conn: bounded, fraction reaching |x(T)| <= 0.01 (expert: 0.50)",
        "conn: bounded, median gap where the expert reached the target"]
    assert [r["target"] for r in rows[:6]] == ["<= 0.01", ">= 0.95", "<= 0.01", "True", "reported", "reported"]
    assert all(r["pass"] for r in rows if not r["criterion"].startswith("conn_con"))
    # the constrained-data variant has only the bounded rows (it does not serve the unbounded problem), and
    # is held to the constrained co-states issue's targets there, which these numbers miss
    con = {r["criterion"]: r for r in rows if r["criterion"].startswith("conn_con")}
    assert len(rows) == 2 * 8 + 5 and not any(c.startswith("conn_con: median |gap|") for c in con)
    assert [(r["target"], r["pass"]) for r in list(con.values())[2:]] == [(">= 0.95", False), ("<= 0.01", False),
                                                                           ("<= 0.03", False)]


@pytest.mark.parametrize("condition", ["interior.median_abs_gap", "median_abs_gap <= 1", "interior.x <= one",
                                       "interior.x <= 1 and unseen.y <= 2", "interior.x ~ 1"])
def test_a_bad_target_condition_is_refused(condition):
    with pytest.raises(ValueError, match="target condition"):
        ot.Target(condition, "text")


def test_no_problem_name_is_compared_in_the_package():
    names = "|".join(map(re.escape, ot.list_problems()))
    quoted = rf"""["']({names})["']"""
    comparison = re.compile(rf"""(==|!=|\bin\b|\bis\b|\bcase\b)\s*[\(\[{{]?\s*{quoted}|{quoted}\s*(==|!=|\bin\b)""")
    found = [f"{p.relative_to(ROOT)}:{i}: {line.strip()}" for p in sorted((ROOT / "octoolbox").rglob("*.py"))
             for i, line in enumerate(p.read_text().splitlines(), 1) if comparison.search(line)]
    assert not found, found
    runner = "\n".join(p.read_text() for p in (ROOT / "octoolbox" / "study").glob("*.py"))
    assert not re.search(r"""x0\[0\]|\[["']x0["']\]\[0\]|train_low\[0\]""", runner)


def test_training_states_with_a_refinement_add_a_finer_inner_grid():
    inner = ot.TrainingStates(low=(-0.5, -0.5), high=(0.5, 0.5), num=3)
    outer = ot.TrainingStates(low=(-1.0, -1.0), high=(1.0, 1.0), num=5, refine=inner)
    states = outer.states()
    assert outer.count == 25 + 9 == states.shape[0]
    np.testing.assert_array_equal(states[:25], ot.box_grid([-1.0, -1.0], [1.0, 1.0], 5))
    np.testing.assert_array_equal(states[25:], inner.states())
    np.testing.assert_allclose(outer.spacing(), [0.5, 0.5])  # the outer grid's, for the test states' distance
    assert outer.smaller(9).refine is None
    with pytest.raises(ValueError, match="training.refine: its box"):
        ot.TrainingStates(low=(-1.0, -1.0), high=(1.0, 1.0), num=5,
                          refine=ot.TrainingStates(low=(-2.0, -0.5), high=(0.5, 0.5), num=3))


def _user_study_with(tmp_path, extra: str):
    """The user study file with ``extra`` arguments added to its "plain" variant, written to ``tmp_path``:
    ``(path, out folder)``."""
    plain = 'Variant("plain", continuity_weight=0.0, label="CoNN")'
    text = USER_FILE.replace(plain, plain[:-1] + f", {extra})")
    assert extra in text
    path = tmp_path / "study.py"
    path.write_text(text)
    return path, tmp_path / "out"


def test_a_variant_with_seeds_keeps_the_training_with_the_cheapest_closed_loops(tmp_path):
    """``Variant(seeds=3)``: three trainings (train_conn's seeds 0, 1, 2, in two worker processes),
    scored by their closed loops from the data's own initial states; the kept model is the lowest
    score's seed, trained again here, in this process, to the same weights, and a reused run keeps it."""
    path, out = _user_study_with(tmp_path, "seeds=3")
    report = ot.reproduce(path, out, quick=True, workers=2, progress=False, verbose=False)
    assert set(report["selection"]) == {"plain"}  # the other variant trains once
    info = report["selection"]["plain"]
    scores = [s["score"] for s in info["scores"]]
    assert info["seeds"] == [0, 1, 2] and info["chosen"] == int(np.argmin(scores))
    assert len(set(scores)) == 3 and all(np.isfinite(scores))
    model = ot.CoNN.load(out / "plain.pt")
    assert model.meta["selection"]["chosen"] == info["chosen"] and model.meta["training"]["seeds"] == 3
    data = ot.CostateDataset.load(out / "dataset.npz")
    settings = {k: model.meta["training"][k] for k in ("horizon", "continuity_weight", "epochs", "hidden", "lbfgs_steps")}
    again = ot.train_conn(data, problem=ot.load_problem(path), progress=False, seed=info["chosen"], **settings)
    for p, q in zip(model.parameters(), again.parameters()):
        np.testing.assert_allclose(p.detach().numpy(), q.detach().numpy(), rtol=0, atol=1e-12)
    reused = ot.reproduce(path, out, quick=True, workers=1, reuse=True, progress=False, verbose=False)
    assert reused["selection"]["plain"] == info and reused["stages_s"]["train_plain"] < 1.0
    assert f"selection: plain kept seed {info['chosen']} of 3 by its closed loops" in format_report(report)


def test_a_variant_with_alternatives_selects_among_its_settings_too(tmp_path):
    """``Variant(alternatives=...)``: the kept network is trained with the variant's settings and with each
    alternative's (here with the descent condition), and the lowest closed-loop score is kept, its
    settings recorded; a reused run keeps it without training."""
    path, out = _user_study_with(tmp_path, 'alternatives=({"descent_weight": 0.1},)')
    report = ot.reproduce(path, out, quick=True, workers=1, progress=False, verbose=False)
    info = report["selection"]["plain"]
    scores = [s["score"] for s in info["scores"]]
    assert info["seeds"] == [0, 0] and info["settings"] == [{"descent_weight": 0.0}, {"descent_weight": 0.1}]
    assert info["chosen"] == int(np.argmin(scores)) and len(set(scores)) == 2
    model = ot.CoNN.load(out / "plain.pt")
    assert model.meta["training"]["descent_weight"] == info["settings"][info["chosen"]]["descent_weight"]
    lbfgs = ot.train_conn.__kwdefaults__["lbfgs_steps"]
    assert model.meta["training"]["alternatives"] == [{"lbfgs_steps": lbfgs, "descent_weight": 0.1, "saturation_weight": 0.0}]
    reused = ot.reproduce(path, out, quick=True, workers=1, reuse=True, progress=False, verbose=False)
    assert reused["selection"]["plain"] == info and reused["stages_s"]["train_plain"] < 1.0
    assert f"selection: plain kept seed 0 (descent_weight {info['settings'][info['chosen']]['descent_weight']}) of 2" in \
        format_report(report)


@pytest.mark.parametrize("alternatives, message", [
    ({"lbfgs_steps": 5}, "alternatives expected a tuple"),
    (({},), r"alternatives\[0\] expected a non-empty mapping"),
    (({"epochs": 5},), r"alternatives\[0\] expected a non-empty mapping of lbfgs_steps, descent_weight"),
    (({"descent_weight": -1.0},), "descent_weight expected a finite number >= 0"),
    (({"lbfgs_steps": 2.5},), "lbfgs_steps expected None or a count"),
    ((("lbfgs_steps",),), r"alternatives\[0\] expected a non-empty mapping"),
    (({"saturation_weight": -1.0},), "saturation_weight expected a finite number >= 0"),
    (({"saturation_weight": 1.0},), "saturation_weight needs constrained data"),
])
def test_bad_variant_alternatives_are_refused(alternatives, message):
    with pytest.raises(ValueError, match=message):
        ot.Variant("v", 0.0, "V", alternatives=alternatives)


def test_variant_alternatives_are_frozen_and_list_their_candidates():
    variant = ot.Variant("v", 0.0, "V", lbfgs_steps=100, alternatives=({"descent_weight": 0.01, "lbfgs_steps": 2000},
                                                                       {"lbfgs_steps": 0}))
    hash(variant)  # a Variant stays hashable with alternatives
    own = {"lbfgs_steps": 100, "descent_weight": 0.0, "saturation_weight": 0.0}
    assert variant.candidates == (own, {**own, "lbfgs_steps": 2000, "descent_weight": 0.01}, {**own, "lbfgs_steps": 0})
    assert ot.Variant("v", 0.0, "V").candidates == ({"lbfgs_steps": None, "descent_weight": 0.0, "saturation_weight": 0.0},)
    inputs = ot.Variant("v", 0.0, "V", constrained=True, alternatives=({"saturation_weight": 1.0},))
    assert inputs.candidates[1] == {"lbfgs_steps": None, "descent_weight": 0.0, "saturation_weight": 1.0}


def test_a_continuous_constrained_variant_selects_the_saturation_condition_by_default():
    """``alternatives=None`` (the default): a continuous constrained variant without a saturation condition of its
    own also trains with one at weight 1 (the pendulum's tail); sampled, unconstrained, own-weight and ``()``
    variants train their own settings only."""
    own = {"lbfgs_steps": 3000, "descent_weight": 0.0, "saturation_weight": 0.0}
    con = ot.Variant("v", 0.0, "V", constrained=True, lbfgs_steps=3000)
    assert con.alternatives is None and con.candidates == (own, {**own, "saturation_weight": 1.0})
    for variant in (ot.Variant("v", 0.0, "V", constrained=True, sampled=True, lbfgs_steps=3000),
                    ot.Variant("v", 0.0, "V", lbfgs_steps=3000),
                    ot.Variant("v", 0.0, "V", constrained=True, alternatives=(), lbfgs_steps=3000)):
        assert variant.candidates == (own,)
    assert ot.Variant("v", 0.0, "V", constrained=True, saturation_weight=2.0).candidates == (
        {"lbfgs_steps": None, "descent_weight": 0.0, "saturation_weight": 2.0},)
    # the default follows the variant: a copy without bounds has no saturation alternative to train
    assert dataclasses.replace(con, constrained=False).candidates == (own,)
