"""The data pipeline: sampling, dataset generation (serial, process pool, Dask), files, windows."""

from __future__ import annotations

import json
import os

import casadi as ca
import numpy as np
import pytest

from octoolbox import ControlAffineProblem, SolverError, load_problem, solve_indirect
from octoolbox.data import (
    FORMAT_VERSION,
    CostateDataset,
    DatasetError,
    box_grid,
    box_random,
    generate_dataset,
    sliding_windows,
    split_trajectories,
    uniform_grid,
)

# max_nodes=210 leaves solve_bvp room for |x0| <= 1 only: the others fail at once.
FAILING = {"max_nodes": 210, "continuation": False, "direct_seed": False}


def exact_costate(x0):
    """V'(x0) of paper_1d from its HJB equation (infinite horizon)."""
    return x0 * (1 - x0 + np.sqrt((1 - x0) ** 2 + 1))


@pytest.fixture(scope="module")
def paper():
    return load_problem("paper_1d")


@pytest.fixture(scope="module")
def x0s_1d():
    return uniform_grid(-5.0, 5.0, 11)


@pytest.fixture(scope="module")
def serial(paper, x0s_1d):
    return generate_dataset(paper, x0s_1d, workers=1, progress=False)


@pytest.fixture(scope="module")
def partial(paper, x0s_1d):
    return generate_dataset(paper, x0s_1d, workers=1, progress=False, solver_options=FAILING)


# ------------------------------------------------------------------------------ sampling
def test_uniform_grid_is_the_papers_grid():
    grid = uniform_grid(-5, 5, 101)
    assert grid.shape == (101, 1)
    assert grid[0, 0] == -5 and grid[-1, 0] == 5
    np.testing.assert_allclose(np.diff(grid[:, 0]), 0.1, rtol=1e-12)


def test_box_grid_covers_the_box_last_state_fastest():
    grid = box_grid([-3, -1], [3, 1], [4, 3])
    assert grid.shape == (12, 2)
    assert grid.min(axis=0).tolist() == [-3, -1] and grid.max(axis=0).tolist() == [3, 1]
    assert grid[:3, 0].tolist() == [-3, -3, -3] and grid[:3, 1].tolist() == [-1, 0, 1]
    assert len({tuple(p) for p in grid}) == 12
    assert box_grid([-3, -3], [3, 3], 20).shape == (400, 2)


def test_box_random_is_reproducible_and_inside():
    a = box_random([-3, 0], [3, 1], 500, seed=1)
    assert a.shape == (500, 2)
    assert np.all(a >= [-3, 0]) and np.all(a < [3, 1])
    np.testing.assert_array_equal(a, box_random([-3, 0], [3, 1], 500, seed=1))
    assert not np.array_equal(a, box_random([-3, 0], [3, 1], 500, seed=2))
    assert box_random(-1, 1, 3).shape == (3, 1)


@pytest.mark.parametrize(
    "call, error, match",
    [
        (lambda: uniform_grid(1, -1, 5), ValueError, r"low, high: expected low < high.*low\[0\] = 1.0"),
        (lambda: uniform_grid(-1, 1, 0), ValueError, r"num: expected an integer >= 1, got 0"),
        (lambda: uniform_grid(-1, 1, 2.5), TypeError, r"num: expected an integer"),
        (lambda: uniform_grid([-1, -1], [1, 1], 5), ValueError, r"low: .*use box_grid"),
        (lambda: uniform_grid(-np.inf, 1, 5), ValueError, r"low: expected finite numbers"),
        (lambda: box_grid([-1, -1], [1, 1], [3, 3, 3]), ValueError, r"num_per_dim: expected one count per state \(2\)"),
        (lambda: box_grid([-1, -1, 0], [1, 1], 3), ValueError, r"low, high: expected the same number of entries"),
        (lambda: box_random([-1, -1], [1, 1], 5, seed="a"), TypeError, r"seed: expected an integer"),
    ],
)
def test_sampling_errors_name_the_argument(call, error, match):
    with pytest.raises(error, match=match):
        call()


# ------------------------------------------------------------------------------ dataset
def test_dataset_matches_the_hjb_costate(serial, x0s_1d, paper):
    ds = serial
    assert len(ds) == 11 and not ds.failures
    assert ds.x.shape == ds.lam.shape == (11, 201, 1) and ds.N == 201
    np.testing.assert_allclose(ds.t, paper.t_grid)
    np.testing.assert_array_equal(ds.x0, x0s_1d)
    np.testing.assert_allclose(ds.x[:, 0], x0s_1d, atol=1e-6)
    np.testing.assert_allclose(ds.x[:, -1], 0.0, atol=1e-6)
    np.testing.assert_allclose(ds.lam[:, 0, 0], exact_costate(x0s_1d[:, 0]), rtol=1e-4, atol=1e-8)
    assert ds.problem_name == "paper_1d" and ds.fingerprint == paper.fingerprint
    assert np.all(ds.status == 0) and np.all(ds.iterations > 0) and np.all(ds.solve_time > 0)
    assert np.all(ds.cost >= 0)
    meta = ds.metadata
    assert (meta["T"], meta["dt"], meta["N"], meta["format_version"]) == (10.0, 0.05, 201, FORMAT_VERSION)
    assert meta["solver_options"]["tol"] == 1e-6 and set(meta["versions"]) >= {"numpy", "scipy", "casadi", "torch"}
    assert "11 of 11 initial states solved" in ds.summary()


def test_dataset_ignores_the_bounds(paper, serial):
    bounded = generate_dataset(load_problem("paper_1d", constrained=True), [[-4.0]], workers=1, progress=False)
    assert bounded.fingerprint == paper.fingerprint
    np.testing.assert_array_equal(bounded.lam[0], serial.lam[1])


def test_failed_solves_are_counted_and_left_out(partial, x0s_1d, paper):
    expected = [solve_indirect(paper, x0, **FAILING).success for x0 in x0s_1d]
    assert 0 < sum(expected) < len(expected)
    assert len(partial) == sum(expected) and len(partial.failures) == len(expected) - sum(expected)
    np.testing.assert_array_equal(partial.index, np.flatnonzero(expected))
    np.testing.assert_array_equal(partial.x0, x0s_1d[expected])
    assert np.isfinite(partial.x).all() and np.isfinite(partial.lam).all()
    for failure in partial.failures:
        assert not expected[failure.index]
        assert failure.x0 == tuple(x0s_1d[failure.index]) and "mesh nodes" in failure.message
    assert partial.metadata["generation"]["failed"] == len(partial.failures)
    assert "failed: x0 = [-5.0]" in partial.summary()


def test_all_failed_gives_an_empty_dataset(paper):
    ds = generate_dataset(paper, [[3.0], [4.0]], workers=1, progress=False, solver_options={**FAILING, "max_nodes": 5})
    assert len(ds) == 0 and ds.x.shape == (0, 201, 1) and len(ds.failures) == 2


def test_raise_on_failure(paper, x0s_1d):
    with pytest.raises(SolverError, match=r"initial state 0 \(x0 = \[-5.0\]\) did not converge") as info:
        generate_dataset(paper, x0s_1d, workers=1, progress=False, solver_options=FAILING, raise_on_failure=True)
    assert info.value.result.index == 0


def test_workers_do_not_change_the_data(paper, x0s_1d, serial):
    pooled = generate_dataset(paper, x0s_1d, workers=2, chunksize=3, progress=False)
    assert pooled.metadata["generation"]["executor"] == "ProcessPoolExecutor"
    for name in ("x0", "t", "x", "lam", "index", "status", "iterations", "cost"):
        np.testing.assert_array_equal(getattr(pooled, name), getattr(serial, name), err_msg=name)


def test_dask_cluster_gives_the_same_data(paper, x0s_1d, serial):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=40
    ) as cluster, distributed.Client(cluster) as client:
        ds = generate_dataset(paper, x0s_1d, executor=client.get_executor(), progress=False)
    assert ds.metadata["generation"]["executor"] == "ClientExecutor"
    np.testing.assert_array_equal(ds.x, serial.x)
    np.testing.assert_array_equal(ds.lam, serial.lam)


def test_progress_goes_to_stderr_only(paper, capfd):
    generate_dataset(paper, [[1.0]], workers=1, progress=False)
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    generate_dataset(paper, [[1.0], [2.0]], workers=1, progress=True)
    out, err = capfd.readouterr()
    assert out == ""
    assert "generate_dataset 'paper_1d': 2/2 solved, 0 failed" in err


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"x0s": [[1.0, 2.0]]}, ValueError, r"x0s: expected shape \(M, 1\)"),
        ({"x0s": [[np.nan]]}, ValueError, r"x0s: row 0 is not finite"),
        ({"solver_options": {"tolerance": 1e-3}}, TypeError, r"solve_indirect has no option 'tolerance'"),
        ({"solver_options": {"raise_on_failure": True}}, TypeError, r"generate_dataset\(\.\.\., raise_on_failure=True\)"),
        ({"workers": 0}, ValueError, r"workers: expected a positive integer"),
        ({"executor": object()}, TypeError, r"executor: expected a concurrent.futures.Executor"),
    ],
)
def test_generate_dataset_argument_errors(paper, kwargs, error, match):
    kwargs = {"x0s": [[1.0]], **kwargs}
    with pytest.raises(error, match=match):
        generate_dataset(paper, kwargs.pop("x0s"), progress=False, **kwargs)


# ----------------------------------------------------------------------- problem specs
def _user_problem():
    theta, torque = ca.SX.sym("theta", 2), ca.SX.sym("torque")
    xdot = ca.vertcat(theta[1], -9.81 * ca.sin(theta[0]) - 0.1 * theta[1] + 2 * torque)
    return ControlAffineProblem(theta, torque, xdot, Q=np.diag([3.0, 1.0]), R=0.5, u_min=-2, u_max=2, T=5.0, dt=0.1, name="pendulum")


@pytest.mark.parametrize("name", ["paper_1d", "vanderpol", "cartpole", "attitude", "user"])
def test_problem_pickles_to_the_same_problem(name):
    import pickle

    problem = _user_problem() if name == "user" else load_problem(name)
    rebuilt = pickle.loads(pickle.dumps(problem))
    assert rebuilt.fingerprint == problem.fingerprint and rebuilt.name == problem.name
    np.testing.assert_array_equal(rebuilt.u_max, problem.u_max)
    assert pickle.loads(pickle.dumps(problem)) is rebuilt  # rebuilt once per process


# ------------------------------------------------------------------------------- files
def test_save_load_round_trip(partial, paper, tmp_path):
    path = partial.save(tmp_path / "data.npz")
    assert sorted(os.listdir(tmp_path)) == ["data.npz"]  # no temporary file left behind
    back = CostateDataset.load(path, problem=paper)
    for name in ("x0", "t", "x", "lam", "index", "status", "iterations", "solve_time", "cost"):
        np.testing.assert_array_equal(getattr(back, name), getattr(partial, name), err_msg=name)
    assert back.failures == partial.failures
    assert back.problem_name == partial.problem_name and back.fingerprint == partial.fingerprint
    assert back.metadata["solver_options"] == partial.metadata["solver_options"]
    CostateDataset.load(path, problem=load_problem("paper_1d", constrained=True))  # bounds do not matter


def test_load_missing_file(tmp_path):
    with pytest.raises(DatasetError, match=r"dataset file '.*nothing.npz' does not exist"):
        CostateDataset.load(tmp_path / "nothing.npz")


@pytest.mark.parametrize("damage", ["truncate", "flip", "garbage"])
def test_load_damaged_file(serial, tmp_path, damage):
    path = serial.save(tmp_path / "damaged.npz")
    raw = path.read_bytes()
    if damage == "truncate":
        raw = raw[: len(raw) // 2]
    elif damage == "flip":
        middle = len(raw) // 2
        raw = raw[:middle] + bytes(b ^ 0xFF for b in raw[middle : middle + 64]) + raw[middle + 64 :]
    else:
        raw = b"not a dataset at all"
    path.write_bytes(raw)
    with pytest.raises(DatasetError, match=r"dataset file '.*damaged.npz' is truncated or corrupted"):
        CostateDataset.load(path)


def test_load_other_format_version(serial, tmp_path):
    path = serial.save(tmp_path / "old.npz")
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in npz.files}
    meta = json.loads(str(arrays["metadata"]))
    meta["format_version"] = FORMAT_VERSION + 98
    arrays["metadata"] = np.array(json.dumps(meta))
    np.savez(path, **arrays)
    with pytest.raises(DatasetError, match=rf"dataset file '.*old.npz' has format version {FORMAT_VERSION + 98}"):
        CostateDataset.load(path)


def test_load_not_a_dataset(tmp_path):
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(DatasetError, match=r"'.*other.npz' has no 'metadata' entry"):
        CostateDataset.load(tmp_path / "other.npz")


def test_load_for_another_problem(serial, tmp_path):
    path = serial.save(tmp_path / "paper.npz")
    with pytest.raises(DatasetError, match=r"dataset file '.*paper.npz' was made for problem 'paper_1d'.*not for the given problem 'vanderpol'"):
        CostateDataset.load(path, problem=load_problem("vanderpol"))


def test_dataset_validates_its_arrays():
    with pytest.raises(DatasetError, match=r"lam: expected shape \(2, 5, 1\)"):
        CostateDataset(x0=np.zeros((2, 1)), t=np.linspace(0, 1, 5), x=np.zeros((2, 5, 1)), lam=np.zeros((2, 4, 1)))
    with pytest.raises(DatasetError, match=r"x: contains a non-finite value"):
        CostateDataset(x0=np.zeros((1, 1)), t=np.linspace(0, 1, 5), x=np.full((1, 5, 1), np.nan), lam=np.zeros((1, 5, 1)))


def test_dataset_arrays_are_read_only(serial):
    with pytest.raises(ValueError):
        serial.x[0, 0, 0] = 1.0


# ----------------------------------------------------------------------------- windows
def test_windows_count_and_content(serial):
    n = 11
    win = sliding_windows(serial, n)
    M, N = len(serial), serial.N
    assert len(win) == M * (N - n) == 11 * 190
    assert win.x_in.shape == (len(win), 1) and win.lam_target.shape == win.x_window.shape == (len(win), n, 1)
    assert win.dt == serial.dt and win.n == n
    assert win.k.max() == N - n - 1
    np.testing.assert_array_equal(win.x_in, win.x_window[:, 0])
    for w in [0, 189, 190, 1000, len(win) - 1]:
        i, k = win.traj_index[w], win.k[w]
        np.testing.assert_array_equal(win.x_window[w], serial.x[i, k : k + n])
        np.testing.assert_array_equal(win.lam_target[w], serial.lam[i, k : k + n])
    np.testing.assert_array_equal(np.bincount(win.traj_index), np.full(M, N - n))


def test_windows_two_states():
    ds = generate_dataset(load_problem("vanderpol"), box_grid([-1, -1], [1, 1], 3), workers=1, progress=False)
    assert len(ds) == 9 and ds.x.shape == (9, 201, 2)
    np.testing.assert_allclose(ds.x[:, 0], box_grid([-1, -1], [1, 1], 3), atol=1e-6)
    n = 5
    win = sliding_windows(ds, n, trajectories=[2, 7])
    assert len(win) == 2 * (201 - n) and win.lam_target.shape == (len(win), n, 2)
    w = 200  # second trajectory, k = 4
    assert (win.traj_index[w], win.k[w]) == (7, 4)
    np.testing.assert_array_equal(win.lam_target[w], ds.lam[7, 4 : 4 + n])
    np.testing.assert_array_equal(win.x_in[w], ds.x[7, 4])


def test_windows_from_arrays():
    x = np.arange(2 * 6 * 3, dtype=float).reshape(2, 6, 3)
    win = sliding_windows((x, -x), 2)
    assert len(win) == 2 * 4 and win.dt is None
    np.testing.assert_array_equal(win.x_window[5], x[1, 1:3])
    np.testing.assert_array_equal(win.lam_target[5], -x[1, 1:3])
    assert len(sliding_windows((x[0], x[0]), 5)) == 1


@pytest.mark.parametrize(
    "n, error, match",
    [
        (1, ValueError, r"n: expected 2 <= n <= N - 1 = 200 .* got 1"),
        (201, ValueError, r"n: expected 2 <= n <= N - 1 = 200 .* got 201"),
        (2.5, TypeError, r"n: expected an integer window length"),
    ],
)
def test_windows_bad_n(serial, n, error, match):
    with pytest.raises(error, match=match):
        sliding_windows(serial, n)


def test_windows_bad_data():
    with pytest.raises(ValueError, match=r"data: expected x and lam of one shape"):
        sliding_windows((np.zeros((2, 5, 1)), np.zeros((2, 4, 1))), 2)
    with pytest.raises(TypeError, match=r"data: expected a CostateDataset"):
        sliding_windows(np.zeros((2, 5, 1)), 2)


def test_split_trajectories(serial):
    train, val = split_trajectories(serial, validation=0.2, seed=3)
    assert len(val) == 2 and len(train) == 9
    assert sorted(np.concatenate([train, val]).tolist()) == list(range(11))
    again = split_trajectories(serial, validation=0.2, seed=3)
    np.testing.assert_array_equal(again[1], val)
    held_out = sliding_windows(serial, 11, trajectories=val)
    assert set(held_out.traj_index.tolist()) == set(val.tolist())
    assert split_trajectories(5, validation=0.0)[1].size == 0
    sub = serial.subset(val)
    assert len(sub) == 2 and sub.problem_name == serial.problem_name
    np.testing.assert_array_equal(sub.lam, serial.lam[val])
    np.testing.assert_array_equal(sub.index, serial.index[val])
    with pytest.raises(ValueError, match=r"validation: expected a fraction in \[0, 1\)"):
        split_trajectories(serial, validation=1.0)


# -------------------------------------------------------------------------- checkpoints
_KILLED_RUN = """
import sys
from octoolbox import load_problem
from octoolbox.data import generate_dataset, uniform_grid
generate_dataset(load_problem("paper_1d"), uniform_grid(-5.0, 5.0, 41), workers=1, chunksize=1,
                 progress=False, checkpoint=sys.argv[1])
"""


def _part_rows(folder):
    rows = []
    for path in sorted(folder.glob("part-*.npz")):
        with np.load(path) as npz:
            rows.extend(npz["rows"].tolist())
    return rows


def test_killed_run_resumes_without_resolving(paper, tmp_path):
    import signal
    import subprocess
    import sys
    import time

    folder = tmp_path / "ckpt"
    script = tmp_path / "run.py"
    script.write_text(_KILLED_RUN)
    child = subprocess.Popen([sys.executable, str(script), str(folder)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while len(list(folder.glob("part-*.npz"))) < 3 and child.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    assert child.returncode == -signal.SIGKILL, child.stderr.read().decode()
    done = _part_rows(folder)
    assert 3 <= len(done) < 41
    x0s = uniform_grid(-5.0, 5.0, 41)
    resumed = generate_dataset(paper, x0s, workers=1, chunksize=1, progress=False, checkpoint=folder)
    gen = resumed.metadata["generation"]
    assert (gen["from_checkpoint"], gen["solved_now"]) == (len(done), 41 - len(done))
    assert sorted(_part_rows(folder)) == list(range(41))  # every state solved exactly once
    fresh = generate_dataset(paper, x0s, workers=1, progress=False)
    for name in ("x0", "x", "lam", "index", "status", "iterations", "cost"):
        np.testing.assert_array_equal(getattr(resumed, name), getattr(fresh, name), err_msg=name)
    again = generate_dataset(paper, x0s, workers=2, progress=False, checkpoint=folder)
    assert again.metadata["generation"]["solved_now"] == 0
    np.testing.assert_array_equal(again.lam, fresh.lam)


def test_checkpoint_for_other_arguments_is_refused(paper, tmp_path):
    folder = tmp_path / "ckpt"
    generate_dataset(paper, [[1.0], [2.0]], workers=1, progress=False, checkpoint=folder)
    with pytest.raises(DatasetError, match=r"checkpoint '.*ckpt' was made for other arguments \(they differ in fingerprint"):
        generate_dataset(load_problem("vanderpol"), [[1.0, 0.0], [2.0, 0.0]], workers=1, progress=False, checkpoint=folder)
    with pytest.raises(DatasetError, match=r"differ in solver_options"):
        generate_dataset(paper, [[1.0], [2.0]], workers=1, progress=False, checkpoint=folder, solver_options={"tol": 1e-5})
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match=r"checkpoint '.*other' is a non-empty folder without checkpoint.json"):
        generate_dataset(paper, [[1.0]], workers=1, progress=False, checkpoint=other)


def test_save_needs_an_existing_folder(serial, tmp_path):
    with pytest.raises(DatasetError, match=r"folder '.*missing' does not exist; create it first"):
        serial.save(tmp_path / "missing" / "data.npz")
    with pytest.raises(DatasetError, match=r"is a folder; give a file path"):
        serial.save(tmp_path)
