"""Indirect versus direct on every shipped problem (ACCEPTANCE).

The two methods share nothing but the problem declaration: one solves the PMP boundary
value problem with solve_bvp, the other a trapezoidal-collocation NLP with IPOPT. Their
optimal costs must agree within 0.5 % on at least 5 initial states per problem, including
constrained cases, on the direct grid ``N`` stated per problem below (chosen as the
coarsest multiple of T / dt at which the trapezoid's O(dt^2) error is safely below 0.5 %:
T/dt for the linear problems and attitude, 2 T/dt for vanderpol (at T/dt, x0 = (-1.5, 2)
is off by 0.39 %), 4 T/dt for paper_1d and cartpole, whose fast initial transients need it).

The default run checks the first state of each case; the full table runs with ``-m slow``.
"""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

import octoolbox as ot


def _load_cases():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "core_acceptance.py"
    spec = importlib.util.spec_from_file_location("core_acceptance", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.AGREEMENT_CASES

#: (problem, constrained, N, initial states), shared with benchmarks/core_acceptance.py, which
#: prints the same table. Constrained states are chosen so that the bound is active (checked
#: below), otherwise the constrained case would test nothing new.
CASES = _load_cases()

TOLERANCE = 5e-3


def _params():
    out = []
    for name, constrained, N, states in CASES:
        tag = f"{name}{'-bounded' if constrained else ''}"
        for k, x0 in enumerate(states):
            marks = () if k == 0 else (pytest.mark.slow,)
            out.append(pytest.param(name, constrained, N, x0, id=f"{tag}-{x0}", marks=marks))
    return out


def test_every_shipped_problem_has_at_least_five_states_and_a_constrained_case_where_supported():
    names = {c[0] for c in CASES}
    assert names == set(ot.list_problems())
    assert all(len(c[3]) >= 5 for c in CASES)
    constrained = {c[0] for c in CASES if c[1]}
    assert {"paper_1d", "vanderpol", "double_integrator", "cartpole"} <= constrained
    assert [-4.0] in next(c[3] for c in CASES if c[0] == "paper_1d" and c[1])


@pytest.mark.parametrize("name, constrained, N, x0", _params())
def test_indirect_and_direct_costs_agree(name, constrained, N, x0):
    problem = ot.load_problem(name, constrained=True) if constrained else ot.load_problem(name)
    indirect = ot.solve_indirect(problem, x0)
    direct = ot.solve_direct(problem, x0, N)
    assert indirect.success, indirect.message
    assert direct.success, direct.message
    rel = abs(direct.cost - indirect.cost) / abs(indirect.cost)
    assert rel < TOLERANCE, f"{name} x0={x0}: indirect {indirect.cost:.8g}, direct {direct.cost:.8g} (N={N}), rel {rel:.2e}"
    # the trajectories agree too, not only the numbers: states on the direct grid
    x_ind, u_ind, _ = indirect(direct.t)
    scale_x = np.abs(direct.x).max()
    assert np.abs(x_ind - direct.x).max() < 0.05 * scale_x
    if constrained:
        bound = problem.u_max
        assert np.all(direct.u <= bound + 1e-9) and np.all(direct.u >= -bound - 1e-9)
        assert np.all(np.abs(indirect.u) <= bound)
        # the bound is active, so this is a constrained comparison and not a repeat
        assert np.abs(direct.u).max() == pytest.approx(float(bound.max()), abs=1e-6)


def test_compare_reports_the_same_relative_difference():
    problem = ot.load_problem("paper_1d", constrained=True)
    cmp = ot.compare(problem, [-4.0], N=800, verbose=False)
    assert cmp.indirect.success and cmp.direct.success
    assert cmp.cost_rel_diff == pytest.approx((cmp.direct.cost - cmp.indirect.cost) / cmp.indirect.cost, rel=1e-12)
    assert abs(cmp.cost_rel_diff) < TOLERANCE
    assert cmp.t.shape == (201,)
    assert cmp.max_dx < 0.05 and cmp.max_du < 0.5
    table = cmp.table()
    assert "relative cost difference" in table and "paper_1d" in table and "N=800" in table


def _bound_arcs(t: np.ndarray, u: np.ndarray, bound: np.ndarray, tol: float) -> list:
    """Per input, the arcs of a trajectory's input as (start time, -1 | 0 | +1): on the lower
    bound, inside the box, on the upper bound."""
    out = []
    for i in range(u.shape[1]):
        side = np.sign(u[:, i]) * (np.abs(u[:, i]) >= bound[i] - tol)
        starts = np.concatenate([[0], np.flatnonzero(np.diff(side) != 0) + 1])
        out.append([(float(t[s]), int(side[s])) for s in starts])
    return out


@pytest.mark.parametrize("x0", [[-0.3, 0.3, -0.3, 0.0, 0.05, 0.0], [0.3, -0.2, 0.25, 0.0, 0.0, 0.0]])
def test_constrained_attitude_indirect_and_direct_have_the_same_switching_structure(x0):
    """Non-diagonal R with abs(tau_i) <= 0.5: the indirect solution's input (the box-QP argmin
    inside solve_bvp, smoothed and driven to eps = 1e-5) and IPOPT's collocation input sit on
    the same bounds in the same order, switching within two direct grid intervals."""
    problem = ot.load_problem("attitude", constrained=True)
    N = 600
    indirect = ot.solve_indirect(problem, x0)
    direct = ot.solve_direct(problem, x0, N)
    assert indirect.success and direct.success
    assert abs(direct.cost - indirect.cost) / indirect.cost < 1e-4
    t = np.linspace(0.0, problem.T, 6001)
    u_ind, u_dir = indirect(t)[1], np.column_stack([np.interp(t, direct.t, direct.u[:, i]) for i in range(problem.nu)])
    bound = np.asarray(problem.u_max, dtype=float)
    arcs_ind, arcs_dir = _bound_arcs(t, u_ind, bound, 1e-3), _bound_arcs(t, u_dir, bound, 1e-3)
    assert sum(len(a) for a in arcs_ind) > problem.nu  # some input does reach a bound
    for i, (a, b) in enumerate(zip(arcs_ind, arcs_dir)):
        assert [s for _, s in a] == [s for _, s in b], f"input {i}: indirect arcs {a}, direct arcs {b}"
        assert max(abs(ta - tb) for (ta, _), (tb, _) in zip(a, b)) <= 2 * problem.T / N
