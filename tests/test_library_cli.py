"""Problem library, the command line, and the acceptance script."""

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import octoolbox as ot
from octoolbox.cli import main

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ["attitude", "cartpole", "double_integrator", "oscillator_2u", "paper_1d", "vanderpol"]


def run_cli(*args, timeout=300):
    env = {**os.environ, "MPLBACKEND": "Agg"}
    return subprocess.run([sys.executable, "-m", "octoolbox.cli", *args], capture_output=True, text=True, timeout=timeout, env=env)


# ----------------------------------------------------------------------------- library
def test_list_problems_names_every_shipped_problem():
    assert set(SHIPPED) <= set(ot.list_problems())


@pytest.mark.parametrize("name", SHIPPED)
def test_load_every_shipped_problem_by_name(name):
    problem = ot.load_problem(name)
    assert isinstance(problem, ot.ControlAffineProblem)
    assert problem.name == name
    assert not problem.is_bounded
    assert problem.N == round(problem.T / problem.dt)


@pytest.mark.parametrize("name, bound", [("paper_1d", 20.1), ("vanderpol", 1.0), ("double_integrator", 1.0), ("cartpole", 10.0), ("attitude", 0.5)])
def test_constrained_variants_carry_their_documented_bounds(name, bound):
    problem = ot.load_problem(name, constrained=True)
    np.testing.assert_array_equal(problem.u_max, bound)
    np.testing.assert_array_equal(problem.u_min, -bound)


def test_paper_1d_is_the_papers_problem():
    p = ot.load_problem("paper_1d")
    assert (p.T, p.dt, p.N) == (10.0, 0.05, 200)
    assert p.Q[0, 0] == 1.0 and p.R[0, 0] == 1.0
    for x in (-4.0, 0.0, 2.5):
        assert float(p.pmp.dynamics(x, 0.7)) == pytest.approx(-x * x + x + 0.7, rel=1e-15, abs=1e-15)


def test_multi_input_problem_has_non_diagonal_R():
    assert not ot.load_problem("attitude").R_is_diagonal
    assert not ot.load_problem("oscillator_2u").R_is_diagonal
    assert ot.load_problem("attitude").nu == 3


USER_FILE = """
import casadi as ca
from octoolbox import ControlAffineProblem

def make_problem(a=2.0):
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    return ControlAffineProblem(x, u, -a * x + u, Q=1.0, R=1.0, T=5.0, dt=0.05, name="user_linear")
"""


def test_load_problem_from_a_user_file(tmp_path):
    path = tmp_path / "my_problem.py"
    path.write_text(textwrap.dedent(USER_FILE))
    problem = ot.load_problem(str(path))
    assert problem.name == "user_linear"
    assert float(problem.pmp.f(1.0)) == -2.0
    assert float(ot.load_problem(path, a=3.0).pmp.f(1.0)) == -3.0
    with pytest.raises(TypeError, match=r"load_problem: file .* does not take option\(s\) \['b'\]; make_problem accepts \['a'\]"):
        ot.load_problem(str(path), b=1.0)
    # it solves: scalar LQR, V = 1/2 P x0^2 with P = -a + sqrt(a^2 + 1)
    result = ot.solve_indirect(problem, [1.0])
    assert result.cost == pytest.approx(0.5 * (-2.0 + np.sqrt(5.0)), rel=1e-6)


def test_unknown_name_raises_problem_not_found_listing_the_library():
    with pytest.raises(ot.ProblemNotFoundError, match=r"no problem named 'paper1d' in the library; available: attitude, cartpole, .*paper_1d, .*vanderpol"):
        ot.load_problem("paper1d")
    assert issubclass(ot.ProblemNotFoundError, LookupError)


def test_missing_or_bad_user_files(tmp_path):
    with pytest.raises(ot.ProblemNotFoundError, match=r"file '.*nowhere\.py' does not exist"):
        ot.load_problem(str(tmp_path / "nowhere.py"))
    empty = tmp_path / "empty.py"
    empty.write_text("X = 1\n")
    with pytest.raises(ot.ProblemNotFoundError, match=r"defines no function make_problem\(\)"):
        ot.load_problem(str(empty))
    wrong = tmp_path / "wrong.py"
    wrong.write_text("def make_problem():\n    return 42\n")
    with pytest.raises(TypeError, match=r"make_problem\(\) of file .* returned int, expected a ControlAffineProblem"):
        ot.load_problem(str(wrong))


def test_library_option_unknown_to_a_problem_raises_type_error():
    with pytest.raises(TypeError, match=r"library problem 'oscillator_2u' does not take option\(s\) \['constrained'\]"):
        ot.load_problem("oscillator_2u", constrained=True)


# ----------------------------------------------------------------------------- CLI
def test_cli_compare_in_process_prints_the_table_and_writes_the_figure(tmp_path, capsys):
    figure = tmp_path / "x.png"
    rc = main(["compare", "paper_1d", "--x0", "-4", "--constrained", "--figure", str(figure)])
    out = capsys.readouterr().out
    assert rc == 0
    assert "paper_1d, x0 = [-4.]" in out
    for row in ("success", "cost J", "solve time [ms]", "relative cost difference", "max |dx|", "max |du|", "max |dlam|"):
        assert row in out
    assert f"figure written to {figure}" in out
    assert figure.stat().st_size > 10_000 and figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the reported costs are the constrained problem's: more than the unconstrained optimum
    j_indirect = float(next(line for line in out.splitlines() if "cost J" in line).split()[2])
    assert j_indirect == pytest.approx(135.2303, rel=1e-4)


def test_cli_compare_subprocess(tmp_path):
    figure = tmp_path / "sub.png"
    proc = run_cli("compare", "paper_1d", "--x0", "-4", "--constrained", "--figure", str(figure))
    assert proc.returncode == 0, proc.stderr
    assert "relative cost difference" in proc.stdout
    assert figure.is_file()
    assert "Traceback" not in proc.stderr


def test_python_dash_m_octoolbox_is_the_console_script():
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, "-m", "octoolbox", "problems"], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr
    for name in SHIPPED:
        assert name in proc.stdout
    bad = subprocess.run([sys.executable, "-m", "octoolbox", "reproduce", "no_such_study"], capture_output=True, text=True,
                         timeout=120, env=env)
    assert bad.returncode == 2 and "octoolbox: error:" in bad.stderr and "Traceback" not in bad.stderr


def test_cli_problems_lists_the_library(capsys):
    assert main(["problems"]) == 0
    out = capsys.readouterr().out
    for name in SHIPPED:
        assert name in out
    assert "attitude" in out and "R diagonal: False" in out


CLI_USER_ERRORS = [
    (["compare", "nosuchproblem"], r"no problem named 'nosuchproblem'"),
    (["compare", "paper_1d", "--x0", "abc"], r"argument --x0: expected numbers"),
    (["compare", "paper_1d", "--x0", "nan"], r"argument --x0: expected finite numbers"),
    (["compare", "paper_1d", "--x0", "1,2"], r"x0: expected shape \(1,\) for problem 'paper_1d', got \(2,\)"),
    (["compare", "paper_1d", "--N", "ten"], r"argument --N: invalid int value"),
    (["compare", "./missing_problem_file.py"], r"file './missing_problem_file.py' does not exist"),
    (["compare", "oscillator_2u", "--constrained"], r"does not take option\(s\) \['constrained'\]"),
    (["frobnicate"], r"invalid choice"),
    (["reproduce", "cartpole", "--option", "departures"], r"argument --option: expected KEY=VALUE"),
    (["reproduce", "cartpole", "--option", "departure=400"], r"does not take option\(s\) \['departure'\]; make_study accepts"),
]


@pytest.mark.parametrize("text, expected", [
    ("departures=400", ("departures", 400)), ("sampled_constrained=True", ("sampled_constrained", True)),
    ("box=(1.0, 2)", ("box", (1.0, 2))), ("label=fast run", ("label", "fast run")), (" k = 1e-3 ", ("k", 1e-3)),
])
def test_cli_study_options_are_python_literals_else_strings(text, expected):
    from octoolbox.cli import _option

    assert _option(text) == expected


def _one_error_line(stderr):
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, stderr
    assert lines[0].startswith("octoolbox: error: ")
    return lines[0]


@pytest.mark.parametrize("args, message", CLI_USER_ERRORS)
def test_cli_user_errors_exit_2_with_one_line(args, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    try:
        rc = main(args)
    except SystemExit as exc:  # argparse's own errors exit through SystemExit
        rc = exc.code
    assert rc == 2
    assert re.search(message, _one_error_line(capsys.readouterr().err))


@pytest.mark.parametrize("args, message", [CLI_USER_ERRORS[0], CLI_USER_ERRORS[1], CLI_USER_ERRORS[3]])
def test_cli_user_errors_in_a_real_process_have_no_traceback(args, message, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "octoolbox.cli", *args], capture_output=True, text=True, timeout=120, cwd=tmp_path,
                          env={**os.environ, "MPLBACKEND": "Agg"})
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    assert re.search(message, _one_error_line(proc.stderr))


# ----------------------------------------------------------------------------- acceptance script
def test_core_acceptance_script_quick_run_prints_every_table():
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "core_acceptance.py"), "--quick"],
                          capture_output=True, text=True, timeout=900, env={**os.environ, "MPLBACKEND": "Agg"})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = proc.stdout
    for heading in ("HJB oracle", "Convergence of the direct cost", "LQR reference", "Indirect vs direct", "Van der Pol indirect success", "Summary"):
        assert heading in out, heading
    assert "5 x 5 grid" in out
    assert "MISSED" not in out
    for name in SHIPPED:
        assert name in out


def test_every_subpackage_is_installed_by_pyproject():
    """pyproject lists its packages by hand: a new subpackage missing there is absent from a
    non-editable install (import octoolbox would fail)."""
    import tomllib

    root = Path(__file__).resolve().parent.parent
    listed = set(tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(root).parts) for p in (root / "octoolbox").rglob("__init__.py")}
    assert found <= listed, f"add {sorted(found - listed)} to [tool.setuptools] packages in pyproject.toml"
