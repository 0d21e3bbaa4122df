"""ExpertController's fallback when its solve fails, and ClosedLoop.fallback_steps (issue 12).

The solver is replaced by a wrapper that returns a failed Trajectory (``success=False``,
with a finite but wrong co-state, so that applying it would show) at chosen controller
steps and the real :func:`~octoolbox.solve_indirect` otherwise.
"""

import dataclasses

import casadi as ca
import numpy as np
import pytest

import octoolbox.control.baselines as baselines
import octoolbox.solvers
from octoolbox import ControlAffineProblem, SolverError, UnsupportedProblemError, load_problem, lqr
from octoolbox.control import ExpertController, LQRController
from octoolbox.simulate import ClosedLoop, simulate

REAL_SOLVE = octoolbox.solvers.solve_indirect


def failing_solver(monkeypatch, expert, fail_at):
    """Make the expert's solves fail at the controller steps ``fail_at(step)`` (0-based).

    Returns the list of ``(step, success)`` of every solve the controller asked for.
    """
    calls = []

    def solve_indirect(problem, x0, **kwargs):
        step = len(expert.history)
        if fail_at(step):
            calls.append((step, False))
            nx, nu = problem.nx, problem.nu
            return octoolbox.Trajectory(
                t=np.array([0.0, problem.T]), x=np.zeros((2, nx)), u=np.full((2, nu), 1e3),
                lam=np.full((2, nx), 1e3), cost=float("nan"), success=False, status=1,
                message="forced failure", solve_time=0.0, method="indirect", T=problem.T, dt=problem.dt,
            )
        calls.append((step, True))
        return REAL_SOLVE(problem, x0, **kwargs)

    monkeypatch.setattr(octoolbox.solvers, "solve_indirect", solve_indirect)
    return calls


def shifted_law(problem, solution, shift):
    """The open-loop input ``solution`` predicts ``shift`` after its start, clipped."""
    x, _, lam = solution(np.array([shift]))
    u = np.asarray(problem.pmp.u_saturated(x[0], lam[0]), dtype=float).reshape(problem.nu)
    return np.clip(u, problem.u_min, problem.u_max)


def lqr_law(problem, x):
    u = np.asarray(problem.u_target) - lqr(problem).K @ (x - np.asarray(problem.x_target))
    return np.clip(u, problem.u_min, problem.u_max)


def short_paper_1d(T=0.25, constrained=False):
    """paper_1d with a short horizon (fast solves; a shift can leave it)."""
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    bound = 20.1 if constrained else None
    return ControlAffineProblem(x, u, -x**2 + x + u, Q=1.0, R=1.0, u_min=None if bound is None else -bound,
                                u_max=bound, T=T, dt=0.05, name="paper_1d_short")


# ------------------------------------------------------------------------------ shifted
@pytest.mark.parametrize("constrained, x0", [(False, 2.0), (True, -4.0)])
def test_a_failed_step_applies_the_shifted_last_solution(monkeypatch, constrained, x0):
    problem = load_problem("paper_1d", constrained=constrained)
    expert = ExpertController(problem)
    calls = failing_solver(monkeypatch, expert, lambda step: step >= 4)
    run = simulate(problem, expert, [x0], T=0.5)

    assert isinstance(run, ClosedLoop) and run.success and run.status == 0
    assert run.fallback_steps == 6 == expert.fallback_count
    assert "6 of 10 controller steps fell back" in run.message
    assert [h["fallback"] for h in expert.history] == [None] * 4 + ["shifted"] * 6
    assert all(h["message"] == "forced failure" for h in expert.history[4:])
    # every failed step tried the warm and the cold solve; no failed solution was kept
    assert [c for c in calls if not c[1]] == [(k, False) for k in range(4, 10) for _ in range(2)]
    last = expert.last_solution
    assert last.success and last.x[0, 0] == pytest.approx(run.x[3, 0], abs=1e-12)
    for k in range(4, 10):
        np.testing.assert_allclose(run.u[k], shifted_law(problem, last, (k - 3) * problem.dt), rtol=0, atol=1e-9)
    assert run.bounds_held
    assert np.all(run.u >= problem.u_min) and np.all(run.u <= problem.u_max)
    assert expert.time_since_solve == pytest.approx(6 * problem.dt)
    if constrained:
        assert run.u[4, 0] == 20.1  # the shifted law saturates, inside the box


def test_the_shift_warm_starts_from_the_elapsed_time_and_the_expert_recovers(monkeypatch):
    problem = load_problem("paper_1d")
    expert = ExpertController(problem)
    guesses = []
    failing = failing_solver(monkeypatch, expert, lambda step: step in (2, 3))
    fake = octoolbox.solvers.solve_indirect

    def recording(problem, x0, **kwargs):
        guesses.append(kwargs.get("initial_guess"))
        return fake(problem, x0, **kwargs)

    monkeypatch.setattr(octoolbox.solvers, "solve_indirect", recording)
    run = simulate(problem, expert, [2.0], T=0.3)
    assert run.fallback_steps == 2 and len(failing) > 0
    assert [h["fallback"] for h in expert.history] == [None, None, "shifted", "shifted", None, None]
    assert expert.time_since_solve == 0.0 and expert.last_solution.x[0, 0] == pytest.approx(run.x[5, 0], abs=1e-12)
    # step 4's warm guess is the step-1 solution moved by the 3 dt since it was solved
    step4 = [g for (s, _), g in zip(failing, guesses) if s == 4][0]
    assert step4 is not None and step4.x[0, 0] == pytest.approx(run.x[4, 0], rel=1e-2)


def test_the_warm_start_moves_the_mesh_with_the_solution():
    """The refined nodes of the last solution move earlier with it (a bound's switch stays
    resolved); the last ``shift`` is filled every ``dt``; the values are the solution's at
    ``t + shift``, held at T."""
    problem = load_problem("paper_1d", constrained=True)
    sol = octoolbox.solve_indirect(problem, [-4.0])
    assert sol.success and sol.t.size > problem.N + 1  # solve_bvp refined the mesh at the switch
    shift = 3 * problem.dt
    guess = baselines._shifted(sol, shift)
    T = sol.t[-1]
    assert guess.t[0] == 0.0 and guess.t[-1] == T and np.all(np.diff(guess.t) > 0)
    inner = sol.t[sol.t > shift * (1 + 1e-9)] - shift
    np.testing.assert_allclose(guess.t[1 : 1 + inner.size], inner, rtol=0, atol=1e-12)
    tail = guess.t[guess.t > T - shift + 1e-9]
    assert tail.size == 3 and np.allclose(np.diff(np.r_[T - shift, tail]), problem.dt)
    x, _, lam = sol(np.minimum(guess.t + shift, T))
    np.testing.assert_allclose(guess.x, x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(guess.lam, lam, rtol=0, atol=1e-12)
    beyond = baselines._shifted(sol, 2 * T)  # past the horizon: the dt grid, all at x(T)
    assert beyond.t.size == problem.N + 1 and np.allclose(beyond.x, sol.x[-1])


# ----------------------------------------------------------------------------------- lqr
def test_without_a_solution_the_fallback_is_the_saturated_lqr_law(monkeypatch):
    problem = load_problem("paper_1d", constrained=True)
    expert = ExpertController(problem)
    failing_solver(monkeypatch, expert, lambda step: True)
    run = simulate(problem, expert, [9.0], T=0.25)
    assert run.success and run.fallback_steps == 5
    assert [h["fallback"] for h in expert.history] == ["lqr"] * 5 and expert.last_solution is None
    for k in range(5):
        np.testing.assert_array_equal(run.u[k], lqr_law(problem, run.x[k]))
    assert run.u[0, 0] == -20.1  # the LQR law saturates at x0 = 9
    assert run.bounds_held
    np.testing.assert_array_equal(run.u, simulate(problem, LQRController(problem), [9.0], T=0.25).u)


def test_a_shift_beyond_the_horizon_falls_back_to_lqr(monkeypatch):
    problem = short_paper_1d(T=0.25)
    expert = ExpertController(problem)
    failing_solver(monkeypatch, expert, lambda step: step >= 2)
    run = simulate(problem, expert, [1.0], T=0.5)
    # the step-1 solution covers shifts up to T = 0.25 = 5 dt
    assert [h["fallback"] for h in expert.history] == [None, None] + ["shifted"] * 5 + ["lqr"] * 3
    assert run.fallback_steps == 8
    for k in range(7, 10):
        np.testing.assert_array_equal(run.u[k], lqr_law(problem, run.x[k]))


def test_without_an_lqr_the_fallback_holds_u_target(monkeypatch):
    problem = load_problem("paper_1d", constrained=True)
    expert = ExpertController(problem)
    failing_solver(monkeypatch, expert, lambda step: True)

    def no_lqr(problem):
        raise UnsupportedProblemError("no stabilising Riccati solution")

    monkeypatch.setattr(baselines, "lqr", no_lqr)
    run = simulate(problem, expert, [1.0], T=0.1)
    assert run.success and run.fallback_steps == 2
    assert [h["fallback"] for h in expert.history] == ["hold", "hold"]
    np.testing.assert_array_equal(run.u, np.clip(np.tile(problem.u_target, (2, 1)), problem.u_min, problem.u_max))


# ------------------------------------------------------------------------ the old way
def test_fallback_false_raises_solver_error(monkeypatch):
    problem = load_problem("paper_1d")
    expert = ExpertController(problem, fallback=False)
    failing_solver(monkeypatch, expert, lambda step: step >= 2)
    with pytest.raises(SolverError, match="forced failure"):
        simulate(problem, expert, [2.0], T=0.25)
    assert expert.fallback_count == 0 and expert.last_solution.success


def test_fallback_must_be_a_bool():
    with pytest.raises(TypeError, match="fallback"):
        ExpertController(load_problem("paper_1d"), fallback="yes")


def test_reset_clears_the_fallback_count(monkeypatch):
    problem = load_problem("paper_1d")
    expert = ExpertController(problem)
    failing_solver(monkeypatch, expert, lambda step: True)
    expert(np.array([1.0]))
    assert expert.fallback_count == 1 and expert.time_since_solve == pytest.approx(problem.dt)
    expert.reset()
    assert expert.fallback_count == 0 and expert.time_since_solve == 0.0 and expert.history == []


# ----------------------------------------------------------------------------- ClosedLoop
def test_closed_loop_without_fallback_has_zero_steps_and_the_plain_message():
    problem = load_problem("paper_1d")
    run = simulate(problem, LQRController(problem), [1.0], T=0.25)
    assert run.fallback_steps == 0 and run.message == "reached T"


def test_fallback_steps_counts_only_the_run(monkeypatch):
    """A controller whose count is not reset by simulate: the run's growth is reported."""
    problem = load_problem("paper_1d")

    class Counting(LQRController):
        def __init__(self, problem):
            super().__init__(problem)
            self.fallback_count = 7

        def __call__(self, x):
            self.fallback_count += 1
            return super().__call__(x)

    run = simulate(problem, Counting(problem), [1.0], T=0.25)
    assert run.fallback_steps == 5 and "5 of 5 controller steps fell back" in run.message


def test_the_reference_cache_keeps_fallback_steps(tmp_path, monkeypatch):
    from octoolbox.study.cache import ReferenceCache

    problem = load_problem("paper_1d")
    expert = ExpertController(problem)
    failing_solver(monkeypatch, expert, lambda step: step >= 1)
    run = simulate(problem, expert, [1.0], T=0.15)
    cache = ReferenceCache(tmp_path, {False: problem, True: None}, 0.15)
    task = ("expert", (1.0,), False, False)
    cache.put(task, run)
    back = cache.get(task)
    assert isinstance(back, ClosedLoop) and back.fallback_steps == 2 == run.fallback_steps
    assert back.message == run.message
    # an entry written before the field existed (no fallback_steps) reads as no fallback
    fields = {f.name: getattr(run, f.name) for f in dataclasses.fields(ClosedLoop) if f.name != "fallback_steps"}
    assert ClosedLoop(**fields).fallback_steps == 0
