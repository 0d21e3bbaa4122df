"""Exported controllers: the CasADi Function, the compiled C library and harness, ONNX and the
``octoolbox export`` command agree with the Python controller and the exact box-QP solution."""

from __future__ import annotations

import subprocess

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
import torch

import octoolbox as ot
from octoolbox.cli import main as cli_main
from octoolbox.control import active_set_box_qp
from octoolbox.export import (
    ExportedController,
    check_onnx,
    controller_function,
    export_controller,
    export_onnx,
    generate_c,
)

PARITY = 1e-9


def random_conn(problem, *, box=1.0, hidden=(12, 12), activation="softplus", n=3, out_scale=0.5,
                first_layer_gain=8.0, seed=0, extrapolation="hold"):
    """An untrained CoNN with the LQR prior of ``problem`` and large first-layer weights (so that
    softplus pre-activations cross torch's threshold 20 in the box)."""
    torch.manual_seed(seed)
    nx = problem.nx
    gain = ot.lqr(problem)
    P = np.stack([gain.P @ scipy.linalg.expm(gain.A_cl * j * problem.dt) for j in range(n)])
    conn = ot.CoNN(nx, n, dt=problem.dt, x_target=problem.x_target, P_lqr=P, x_mean=np.zeros(nx),
                   x_std=np.full(nx, box / 2), out_scale=out_scale, hidden=hidden, activation=activation,
                   x_low=np.full(nx, -box), x_high=np.full(nx, box), extrapolation=extrapolation, problem_name=problem.name,
                   fingerprint=problem.unbounded_fingerprint)
    with torch.no_grad():
        conn.mlp[0].weight.mul_(first_layer_gain)
    return conn.eval()


def states(nx, box, count, seed=0):
    """Half inside the training box, half up to four times outside it."""
    rng = np.random.default_rng(seed)
    return np.vstack([rng.uniform(-box, box, (count // 2, nx)), rng.uniform(-4 * box, 4 * box, (count - count // 2, nx))])


def exact_u(conn, problem, X):
    Q = np.array(problem.pmp.qp_q(X.T, conn.lam0_batch(X).T)).T.reshape(len(X), problem.nu)
    return np.array([active_set_box_qp(problem.R, q, problem.u_min, problem.u_max) for q in Q])


def evaluate(fun, X):
    return np.array(fun(X.T)).T.reshape(len(X), -1)


# ------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def paper():
    problem = ot.load_problem("paper_1d", constrained=True)
    conn = random_conn(problem, box=5.0, hidden=(16, 16), out_scale=2.0, first_layer_gain=25.0)
    return problem, conn


@pytest.fixture(scope="module")
def attitude():
    problem = ot.load_problem("attitude", constrained=True)
    conn = random_conn(problem, box=0.3, hidden=(10, 10), out_scale=3.0)
    return problem, conn


@pytest.fixture(scope="module")
def paper_c(paper, tmp_path_factory):
    problem, conn = paper
    return generate_c(controller_function(conn, problem), tmp_path_factory.mktemp("paper_c"), harness_box=(-10, 10))


@pytest.fixture(scope="module")
def attitude_c(attitude, tmp_path_factory):
    problem, conn = attitude
    return generate_c(controller_function(conn, problem), tmp_path_factory.mktemp("attitude_c"))


# --------------------------------------------------------- CasADi Function
def test_softplus_threshold_branch_is_exercised(paper):
    problem, conn = paper
    X = states(1, 5.0, 400)
    with torch.no_grad():
        z = (torch.as_tensor(np.clip(X, -5, 5)) - conn.x_mean) / conn.x_std
        pre = conn.mlp[0](z)
    assert (pre > 20).any() and (pre < 20).any()


def test_paper_1d_function_matches_clip_controller(paper):
    problem, conn = paper
    fun = controller_function(conn, problem)
    X = states(1, 5.0, 2000)
    U = evaluate(fun, X)
    U_py = ot.CoNNController(conn, problem, qp="clip").batch(X)
    assert np.abs(U - U_py).max() <= PARITY
    # both saturated and unsaturated states are checked
    assert (np.abs(U_py) >= 20.1).any() and (np.abs(U_py) < 20.1).any()
    assert fun.size_in(0) == (1, 1) and fun.size_out(0) == (1, 1)


def test_attitude_function_matches_exact_box_qp(attitude):
    problem, conn = attitude
    fun = controller_function(conn, problem)  # auto: enumeration (R non-diagonal, bounded)
    X = states(6, 0.3, 1500)
    U = evaluate(fun, X)
    U_ref = exact_u(conn, problem, X)
    assert np.abs(U - U_ref).max() <= PARITY
    patterns = {tuple(p) for p in np.where(U_ref >= 0.5 - 1e-12, 1, np.where(U_ref <= -0.5 + 1e-12, -1, 0))}
    assert len(patterns) >= 12  # many active sets, including the all-free one
    assert (0, 0, 0) in patterns
    # the OSQP controller agrees to its tolerance
    U_osqp = ot.CoNNController(conn, problem, qp="osqp").batch(X[:300])
    assert np.abs(U_osqp - U_ref[:300]).max() <= 1e-7


def test_enumeration_with_one_sided_and_missing_bounds():
    base = ot.load_problem("oscillator_2u")
    problem = base.replace(u_min=[-0.3, -np.inf], u_max=[0.4, 0.2])
    conn = random_conn(problem, box=2.0, out_scale=1.0)
    fun = controller_function(conn, problem, qp="enumerate")
    X = states(2, 2.0, 1000)
    U_ref = exact_u(conn, problem, X)
    assert np.abs(evaluate(fun, X) - U_ref).max() <= PARITY
    assert (U_ref[:, 1] < -1.0).any()  # the input without a lower bound goes below any other bound
    # without bounds the clip of -R^-1 q is exact for the non-diagonal R as well
    unbounded = controller_function(conn, base, qp="clip")
    U_free = ot.CoNNController(conn, base, qp="clip").batch(X)
    assert np.abs(evaluate(unbounded, X) - U_free).max() <= PARITY


def test_enumeration_equals_clip_for_diagonal_r(paper):
    problem, conn = paper
    X = states(1, 5.0, 500)
    assert np.abs(evaluate(controller_function(conn, problem, qp="enumerate"), X)
                  - evaluate(controller_function(conn, problem, qp="clip"), X)).max() <= PARITY


@pytest.mark.parametrize("activation", ["tanh", "relu", "silu", "elu"])
def test_other_activations(activation):
    problem = ot.load_problem("oscillator_2u").replace(u_min=-0.5, u_max=0.5)
    conn = random_conn(problem, box=2.0, activation=activation, first_layer_gain=2.0)
    X = states(2, 2.0, 300)
    assert np.abs(evaluate(controller_function(conn, problem), X) - exact_u(conn, problem, X)).max() <= PARITY


@pytest.mark.parametrize("extrapolation", ["network", "linear"])
def test_extrapolation_outside_the_box(extrapolation):
    problem = ot.load_problem("oscillator_2u").replace(u_min=-0.5, u_max=0.5)
    conn = random_conn(problem, box=1.0, extrapolation=extrapolation, first_layer_gain=1.0)
    X = states(2, 1.0, 400)
    assert np.abs(evaluate(controller_function(conn, problem), X) - exact_u(conn, problem, X)).max() <= PARITY


def test_non_finite_state_gives_nan(paper, attitude):
    for problem, conn in (paper, attitude):
        fun = controller_function(conn, problem)
        assert np.isfinite(np.array(fun(np.full(problem.nx, 1e6)))).all()
        for bad in (np.nan, np.inf, -np.inf):
            x = np.zeros(problem.nx)
            x[-1] = bad
            assert np.isnan(np.array(fun(x))).all()


def test_overflowing_state_behaves_like_the_python_controller(paper):
    problem, conn = paper
    fun = controller_function(conn, problem)
    controller = ot.CoNNController(conn, problem, qp="clip")
    for x in (1e300, -1e300, 1.7e308, -1.7e308):
        u = float(np.array(fun(x)).item())
        try:
            with np.errstate(over="ignore"):  # CoNNController's state check squares x
                u_py = float(controller(np.array([x]))[0])
        except ValueError:
            assert np.isnan(u)
        else:
            assert u == pytest.approx(u_py, abs=PARITY)


def test_function_save_load_round_trip(attitude, tmp_path):
    problem, conn = attitude
    fun = controller_function(conn, problem)
    fun.save(str(tmp_path / "controller.casadi"))
    loaded = ca.Function.load(str(tmp_path / "controller.casadi"))
    X = states(6, 0.3, 200)
    assert np.array_equal(evaluate(loaded, X), evaluate(fun, X))


def test_function_errors(attitude, paper):
    problem, conn = attitude
    with pytest.raises(ot.UnsupportedProblemError, match='qp="clip".*non-diagonal R'):
        controller_function(conn, problem, qp="clip")
    with pytest.raises(ValueError, match="qp: expected one of"):
        controller_function(conn, problem, qp="osqp")
    with pytest.raises(ValueError, match="trained for another problem, .*not for problem"):
        controller_function(paper[1], ot.load_problem("paper_1d").replace(Q=2.0))
    with pytest.raises(ValueError, match="C identifier"):
        controller_function(conn, problem, name="my controller")
    with pytest.raises(TypeError, match="expected a CoNN"):
        controller_function(lambda x: x, problem)


# ------------------------------------------------------------------- C code
def test_c_library_matches(paper, paper_c, attitude, attitude_c):
    for (problem, conn), gen, box in ((paper, paper_c, 5.0), (attitude, attitude_c, 0.3)):
        X = states(problem.nx, box, 1000, seed=1)
        exported = gen.load()
        assert (exported.nx, exported.nu) == (problem.nx, problem.nu)
        U_c = exported.batch(X)
        U_ref = exact_u(conn, problem, X)
        assert np.abs(U_c - U_ref).max() <= PARITY
        # the harness links the C source directly; it gives the same numbers
        for x, u in zip(X[:3], U_c[:3]):
            assert np.abs(gen.harness_eval(x) - u).max() <= PARITY
    problem, conn = paper
    assert np.abs(paper_c.load().batch(X := states(1, 5.0, 500)) - ot.CoNNController(conn, problem, qp="clip").batch(X)).max() <= PARITY


def test_c_library_non_finite(paper_c, attitude_c):
    exported = paper_c.load()
    with pytest.raises(ValueError, match="NaN or inf"):
        exported(np.array([np.nan]))
    with pytest.raises(ValueError, match="NaN or inf"):
        attitude_c.load()(np.array([0, 0, 0, -np.inf, 0, 0]))
    with pytest.raises(ValueError, match=r"expected shape \(6,\)"):
        attitude_c.load()(np.zeros(5))
    with pytest.raises(ValueError, match="co-state is not finite"):
        exported(np.array([1.7e308]))
    # the raw C function answers NaN with NaN
    assert np.isnan(paper_c.harness_eval([np.nan])).all()
    assert np.isnan(attitude_c.harness_eval([0, 0, np.inf, 0, 0, 0])).all()


def test_c_harness_timing(paper_c):
    timing = paper_c.run_harness(calls=20_000)
    assert timing.calls == 20_000
    assert 0 < timing.median_ns <= timing.p90_ns
    assert timing.loop_mean_ns > 0


def test_c_errors(paper, tmp_path):
    problem, conn = paper
    fun = controller_function(conn, problem)
    with pytest.raises(RuntimeError, match="no C compiler"):
        generate_c(fun, tmp_path, compiler="/nonexistent/cc")
    with pytest.raises(ValueError, match="one column-vector input"):
        generate_c(ca.Function("f", [ca.SX.sym("a"), ca.SX.sym("b")], [0]), tmp_path)
    with pytest.raises(ot.ArtifactError, match="does not exist"):
        ExportedController(tmp_path / "libmissing.so")


def test_simulate_with_exported_controller(paper, paper_c):
    problem, conn = paper
    run_c = ot.simulate(problem, paper_c.load(), np.array([2.0]), T=1.0)
    run_py = ot.simulate(problem, ot.CoNNController(conn, problem, qp="clip"), np.array([2.0]), T=1.0)
    assert np.abs(run_c.x - run_py.x).max() <= 1e-9


# --------------------------------------------------------------------- ONNX
def test_onnx_matches_torch(attitude, tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    problem, conn = attitude
    X = states(6, 0.3, 500)
    scale = np.abs(conn.predict(X)).max()
    full = export_onnx(conn, tmp_path / "lam_hat.onnx")
    first = export_onnx(conn, tmp_path / "lam0.onnx", first_only=True)
    assert check_onnx(conn, full, X) <= 1e-12 * scale
    assert check_onnx(conn, first, X) <= 1e-12 * scale
    single = export_onnx(conn, tmp_path / "lam0_f32.onnx", first_only=True, dtype="float32")
    assert check_onnx(conn, single, X) <= 1e-5 * scale


@pytest.mark.parametrize("activation", ["softplus", "tanh", "relu", "silu", "elu"])
def test_onnx_activations(activation, tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    problem = ot.load_problem("paper_1d")
    conn = random_conn(problem, box=5.0, activation=activation, first_layer_gain=10.0)
    X = states(1, 5.0, 300)
    path = export_onnx(conn, tmp_path / "net.onnx", first_only=True)
    assert check_onnx(conn, path, X) <= 1e-12 * np.abs(conn.predict(X)).max()


@pytest.mark.parametrize("extrapolation", ["network", "linear"])
def test_onnx_extrapolation_outside_the_box(tmp_path, extrapolation):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    problem = ot.load_problem("oscillator_2u")
    conn = random_conn(problem, box=1.0, extrapolation=extrapolation, first_layer_gain=1.0)
    X = states(2, 1.0, 300)
    path = export_onnx(conn, tmp_path / "net.onnx")
    assert check_onnx(conn, path, X) <= 1e-12 * np.abs(conn.predict(X)).max()


def test_onnx_errors(paper, tmp_path):
    pytest.importorskip("onnx")
    with pytest.raises(ValueError, match="dtype: expected"):
        export_onnx(paper[1], tmp_path / "x.onnx", dtype="float16")


# ---------------------------------------------------------------------- CLI
@pytest.fixture(scope="module")
def saved_attitude(attitude, tmp_path_factory):
    problem, conn = attitude
    return conn.save(tmp_path_factory.mktemp("model") / "attitude.pt")


def test_cli_export_casadi(attitude, saved_attitude, tmp_path, capsys):
    problem, conn = attitude
    assert cli_main(["export", str(saved_attitude), "--problem", "attitude", "--constrained", "--to", "casadi",
                     "--out", str(tmp_path)]) == 0
    assert "controller.casadi" in capsys.readouterr().out
    fun = ca.Function.load(str(tmp_path / "controller.casadi"))
    assert fun.size_in(0) == (6, 1) and fun.size_out(0) == (3, 1)
    X = states(6, 0.3, 300)
    assert np.abs(evaluate(fun, X) - exact_u(conn, problem, X)).max() <= PARITY
    readme = (tmp_path / "README.md").read_text()
    assert "casadi.Function.load" in readme and "active-set enumeration" in readme


def test_cli_export_c(attitude, saved_attitude, tmp_path):
    problem, conn = attitude
    assert cli_main(["export", str(saved_attitude), "--problem", "attitude", "--constrained", "--to", "c",
                     "--out", str(tmp_path)]) == 0
    for name in ("conn_controller.c", "conn_controller.h", "libconn_controller.so", "main.c", "harness", "README.md"):
        assert (tmp_path / name).is_file()
    X = states(6, 0.3, 300, seed=2)
    U = ExportedController(tmp_path / "libconn_controller.so").batch(X)
    assert np.abs(U - exact_u(conn, problem, X)).max() <= PARITY
    out = subprocess.run([str(tmp_path / "harness"), "2000"], capture_output=True, text=True, check=True).stdout
    assert out.startswith("calls 2000 median_ns")
    assert "conn_controller(arg, res, iw, w, 0)" in (tmp_path / "README.md").read_text()


def test_cli_export_onnx(attitude, saved_attitude, tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    problem, conn = attitude
    assert cli_main(["export", str(saved_attitude), "--problem", "attitude", "--to", "onnx", "--out", str(tmp_path)]) == 0
    X = states(6, 0.3, 200)
    scale = np.abs(conn.predict(X)).max()
    assert check_onnx(conn, tmp_path / "lam_hat.onnx", X) <= 1e-12 * scale
    assert check_onnx(conn, tmp_path / "lam0.onnx", X) <= 1e-12 * scale
    assert "ort.InferenceSession" in (tmp_path / "README.md").read_text()


@pytest.mark.parametrize(
    "args, message",
    [
        (["MISSING", "--problem", "attitude", "--to", "casadi"], "does not exist"),
        (["MODEL", "--problem", "paper_1d", "--to", "casadi"], "was trained for problem 'attitude'"),
        (["MODEL", "--problem", "attitude", "--constrained", "--to", "c", "--qp", "clip"], "non-diagonal R"),
        (["MODEL", "--problem", "nosuchproblem", "--to", "c"], "no problem named 'nosuchproblem'"),
        (["MODEL", "--problem", "attitude", "--to", "pdf"], "invalid choice: 'pdf'"),
    ],
)
def test_cli_export_errors(args, message, saved_attitude, tmp_path, capsys):
    args = [str(saved_attitude) if a == "MODEL" else str(tmp_path / "missing.pt") if a == "MISSING" else a for a in args]
    try:
        rc = cli_main(["export", *args, "--out", str(tmp_path / "out")])
    except SystemExit as exc:  # argparse errors
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err and len(err.strip().splitlines()) == 1


def test_export_controller_errors(attitude, tmp_path):
    problem, conn = attitude
    with pytest.raises(ValueError, match="to: expected one of"):
        export_controller(conn, problem, "matlab", tmp_path)
    with pytest.raises(ValueError, match="trained for another problem, 'attitude'"):
        export_controller(conn, ot.load_problem("paper_1d"), "casadi", tmp_path)


# ------------------------------------------------------------ long parity
@pytest.mark.slow
def test_parity_on_ten_thousand_states(paper, paper_c, attitude, attitude_c):
    for (problem, conn), gen, box in ((paper, paper_c, 5.0), (attitude, attitude_c, 0.3)):
        X = states(problem.nx, box, 10_000, seed=3)
        U_ref = exact_u(conn, problem, X)
        assert np.abs(evaluate(controller_function(conn, problem), X) - U_ref).max() <= PARITY
        assert np.abs(gen.load().batch(X) - U_ref).max() <= PARITY


# ------------------------------------------------------- the compiled switch
def test_compiled_controller_equals_the_python_step(attitude, tmp_path):
    problem, conn = attitude
    python = ot.CoNNController(conn, problem, qp="exact")
    compiled = ot.CoNNController(conn, problem, qp="exact", compiled=True, compile_dir=tmp_path / "c")
    X = states(problem.nx, 0.3, 400, seed=3)
    U = np.array([compiled(x) for x in X])
    np.testing.assert_allclose(U, np.array([python(x) for x in X]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(U, exact_u(conn, problem, X), rtol=0, atol=1e-12)
    np.testing.assert_allclose(compiled.batch(X), U, rtol=0, atol=0)
    assert np.all(U >= problem.u_min) and np.all(U <= problem.u_max)
    again = ot.CoNNController(conn, problem, qp="exact", compiled=True, compile_dir=tmp_path / "c")  # cached library
    assert again.compiled.library == compiled.compiled.library
    with pytest.raises(ValueError, match="NaN or inf"):
        compiled(np.full(problem.nx, np.nan))
    run = ot.simulate(problem, compiled, np.full(problem.nx, 0.1), T=1.0)
    assert run.success and run.bounds_held


def test_compiled_switch_refuses_an_iterative_qp_and_a_plain_callable(paper):
    problem, conn = paper
    with pytest.raises(ValueError, match="qp='exact'"):
        ot.CoNNController(conn, problem, qp="osqp", compiled=True)
    with pytest.raises(TypeError, match="needs a CoNN"):
        ot.CoNNController(lambda x: x, problem, qp="clip", compiled=True)
