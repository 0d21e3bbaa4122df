"""The paper's pipeline end to end (the paper_1d study run by the generic runner), in its quick
mode (tiny data and training, derived from the study)."""

import json
import subprocess
import sys

import numpy as np

import octoolbox as ot


def test_reproduce_quick_writes_every_artifact_and_later_commands_reuse_them(tmp_path):
    out = tmp_path / "paper"
    proc = subprocess.run([sys.executable, "-m", "octoolbox.cli", "reproduce", "paper_1d", "--quick", "--no-progress",
                           "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "acceptance:" in proc.stdout and "sampled-data limit" in proc.stdout
    for name in ("conn.pt", "conn_cl.pt", "conn_con.pt", "conn_s.pt", "dataset.npz", "dataset_constrained.npz", "dataset_sampled.npz", "report.json", "unseen_x0_20.png", "unseen_x0_-10.png",
                 "constrained_x0_-4.png", "disturbance.png", "loss_conn.png", "loss_conn_cl.png"):
        assert (out / name).is_file(), name
    report = json.loads((out / "report.json").read_text())
    assert set(report["stages_s"]) == {"data", "data_constrained", "data_sampled", "train_conn", "train_conn_cl",
                                       "train_conn_con", "train_conn_s", "evaluate", "total"}
    assert report["dataset"] == {"solved": 11, "failed": 0, "points_per_trajectory": 201}
    # the bounded problem cannot reach the target from -5 (below about -4.0125): a reported failure
    assert report["dataset_constrained"]["solved"] + report["dataset_constrained"]["failed"] == 11
    assert report["dataset_constrained"]["failed"] >= 1
    assert np.min(report["interior_constrained"]["x0"]) >= -4.0  # the bounded tests' own box, [-4, 5]
    assert set(report) >= {"problem", "study", "interior", "unseen", "constrained", "disturbance", "sampled_limit",
                           "acceptance", "stages_s", "quick", "dataset"}
    assert not (out / "phase.png").exists()  # a phase portrait needs nx >= 2
    # the rows come from the study's targets, in the paper's order
    criteria = [row["criterion"] for row in report["acceptance"]]
    assert criteria[0] == "conn: median |gap|, 2 unseen interior states"
    assert "unseen: the better variant passes both" in criteria
    assert criteria[-1] == "conn_s: disturbance x0 = -4 (constrained): |x(10 s)|"
    # the sampled-data limit is a lower bound of every zero-order-hold closed loop
    for row in report["sampled_limit"]:
        assert row["J_sampled_limit"] <= min(row["J_expert"], row["J_conn"], row["J_conn_cl"], row["J_conn_s"]) * (1 + 1e-9)
    # the constrained runs hold the bounds; the expert's own closed loop too
    for row in report["constrained"]:
        assert row["expert_bounds_held"] and all(row[k]["bounds_held"] for k in ("conn", "conn_cl", "conn_con"))

    problem = ot.load_problem("paper_1d")
    model = ot.CoNN.load(out / "conn_cl.pt", problem)
    assert model.lam0(np.zeros(1))[0] == 0.0
    sim = subprocess.run([sys.executable, "-m", "octoolbox.cli", "simulate", "paper_1d", "--model",
                          str(out / "conn_cl.pt"), "--x0", "20"], capture_output=True, text=True, timeout=300)
    assert sim.returncode == 0, sim.stderr
    assert "CoNN" in sim.stdout and "cost J" in sim.stdout
