"""A problem is a value that travels: it pickles, datasets and models carry it as plain data,
and a problem declared in a user's script goes through data, training, saving, a new process
and the export without naming a library problem. Loading a file never runs code."""

import json
import pickle
import subprocess
import sys
import textwrap

import casadi as ca
import numpy as np
import pytest

import octoolbox as ot
from octoolbox.serialize import problem_from_spec

USER_PROBLEM = '''
import casadi as ca
import numpy as np
import octoolbox as ot


def make_problem():
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    xdot = ca.vertcat(x[1], -2.0 * ca.sin(x[0]) - 0.4 * x[1] + (1.0 + 0.2 * ca.cos(x[0])) * u)
    return ot.ControlAffineProblem(x, u, xdot, Q=np.diag([2.0, 0.5]), R=0.5, u_min=-3.0, u_max=3.0, T=6.0, dt=0.05,
                                   name="user_pendulum")
'''


def _user_problem():
    namespace: dict = {}
    exec(USER_PROBLEM, namespace)
    return namespace["make_problem"]()


def _library_problems():
    for name in ot.list_problems():
        yield name, ot.load_problem(name)
        try:
            yield f"{name}-constrained", ot.load_problem(name, constrained=True)
        except TypeError:  # no bounded variant
            pass


@pytest.mark.parametrize("name, problem", list(_library_problems()) + [("user", _user_problem())], ids=lambda v: v if isinstance(v, str) else "")
def test_pickle_and_spec_round_trip(name, problem):
    assert pickle.loads(pickle.dumps(problem)).fingerprint == problem.fingerprint
    spec = json.loads(json.dumps(problem.to_spec()))  # plain data: survives JSON
    back = ot.ControlAffineProblem.from_spec(spec)
    assert back.fingerprint == problem.fingerprint and back.name == problem.name
    np.testing.assert_array_equal(back.u_min, problem.u_min)
    x, u = np.linspace(0.1, 0.7, problem.nx), np.linspace(-0.2, 0.3, problem.nu)
    np.testing.assert_array_equal(np.array(back.pmp.dynamics(x, u)), np.array(problem.pmp.dynamics(x, u)))


def test_damaged_spec_is_refused():
    spec = _user_problem().to_spec()
    bad = {**spec, "xdot_ops": [[9999, [0, 1], [2], 0.0]] + spec["xdot_ops"]}
    with pytest.raises(ot.ArtifactError, match="damaged"):
        problem_from_spec(bad)
    with pytest.raises(ot.ArtifactError, match="spec version"):
        problem_from_spec({**spec, "spec_version": 99})
    with pytest.raises(ot.ArtifactError, match="fingerprint"):
        problem_from_spec({**spec, "fingerprint": "0" * 64})
    if hasattr(ca, "OP_CALL"):  # a Function call node would reference code: never replayed
        with pytest.raises(ot.ArtifactError):
            problem_from_spec({**spec, "xdot_ops": [[ca.OP_CALL, [0], [1], 0.0]] + spec["xdot_ops"]})


@pytest.fixture(scope="module")
def user_dataset(tmp_path_factory):
    problem = _user_problem()
    data = ot.generate_dataset(problem, ot.box_grid([-1.0, -1.0], [1.0, 1.0], 4), workers=2, progress=False)
    path = data.save(tmp_path_factory.mktemp("travel") / "data.npz")
    return problem, data, path


def _fresh_process(code: str, tmp_path) -> str:
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=tmp_path, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def test_dataset_problem_comes_back_in_a_new_process(user_dataset, tmp_path):
    problem, data, path = user_dataset
    assert data.problem is problem  # as given, bounds included
    out = _fresh_process(f"""
        import octoolbox as ot
        data = ot.CostateDataset.load({str(path)!r})
        print(data.problem.fingerprint, data.problem.name, data.problem.u_max[0])
    """, tmp_path)
    assert out.split() == [problem.fingerprint, "user_pendulum", "3.0"]


def test_a_user_problem_goes_from_data_to_exported_controller_without_its_name(user_dataset, tmp_path):
    problem, _, path = user_dataset
    # Train in a new process from the file alone: no problem= anywhere.
    _fresh_process(f"""
        import octoolbox as ot
        data = ot.CostateDataset.load({str(path)!r})
        conn = ot.train_conn(data, horizon=5, hidden=(8,), epochs=3, lbfgs_steps=0, progress=False)
        conn.save("model.pt")
    """, tmp_path)
    from octoolbox.cli import main

    assert main(["export", str(tmp_path / "model.pt"), "--to", "casadi", "--out", str(tmp_path / "exp")]) == 0
    conn = ot.CoNN.load(tmp_path / "model.pt")
    assert conn.problem.fingerprint == problem.fingerprint
    function = ca.Function.load(str(tmp_path / "exp" / "controller.casadi"))
    controller = ot.CoNNController(conn, qp="clip")  # conn.problem, with its bounds
    states = np.random.default_rng(0).uniform(-2.0, 2.0, size=(200, 2))
    diff = max(float(np.abs(np.array(function(s)).ravel() - controller(s)).max()) for s in states)
    assert diff <= 1e-9
    # The same model under another problem is still refused.
    with pytest.raises(ot.ModelMismatchError):
        ot.CoNNController(conn, ot.load_problem("vanderpol"))
    assert main(["simulate", "--model", str(tmp_path / "model.pt"), "--x0", "-0.5,0.3", "--T", "1"]) == 0


class _RunsCode:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))  # creating the marker file is the code that must not run


def test_a_dataset_file_crafted_to_run_code_is_refused(tmp_path):
    marker = tmp_path / "ran"
    crafted = tmp_path / "crafted.npz"
    arrays = {k: np.zeros((1, 2, 1)) for k in ("x", "lam")}
    arrays.update(x0=np.zeros((1, 1)), t=np.array([0.0, 1.0]), metadata=np.array([_RunsCode(str(marker))], dtype=object))
    np.savez(crafted, **arrays)  # an object array: a pickle inside the archive
    with pytest.raises(ot.DatasetError):
        ot.CostateDataset.load(crafted)
    assert not marker.exists()
