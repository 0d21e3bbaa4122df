"""Constrained solves find the global optimum (issue 12): van der Pol, T = 30, |u| <= 1, from states on the edge
of [-3, 3]^2. main's solve_direct and solve_indirect landed in a local optimum from (3, -2.3807) (29.93; the optimum
is 22.528, published 22.53).

solve_indirect must be within 1e-6 (relative) of the lowest known value of each state, the minimum over itself and
the candidates of the benchmark (benchmarks/solvers.py: the cold start without the direct seed, and the solve seeded
by solve_direct on twice the grid); solve_direct within its discretisation error (0.5 %). The 60-state edge version
(the benchmark's states) is marked slow.
"""

from __future__ import annotations

import numpy as np
import pytest

import octoolbox as ot
from benchmarks.solvers import (DIRECT_RTOL, INDIRECT_RTOL, REFERENCE_STATE, candidates, edge_states, lowest_known,
                                vdp_problem)

STATES = [REFERENCE_STATE, (3.0, -1.381), (-3.0, 2.144), (-3.0, 0.822)]
PUBLISHED = 22.53  # (3, -2.3807)
OPTIMUM = 22.528


@pytest.fixture(scope="module")
def problem():
    return vdp_problem()


def check_state(problem, x0):
    result = ot.solve_indirect(problem, x0)
    assert result.success, result.message
    extra = candidates(problem, x0)
    costs = {label: (r.cost if r is not None and r.success else None) for label, (r, _) in extra.items()}
    low, label = lowest_known({"solve_indirect": result.cost, **costs})
    assert result.cost <= (1 + INDIRECT_RTOL) * low, (x0, result.cost, low, label)
    direct = ot.solve_direct(problem, x0)
    assert direct.success, direct.message
    assert abs(direct.cost - result.cost) <= DIRECT_RTOL * result.cost, (x0, direct.cost, result.cost)
    return result, direct


@pytest.mark.parametrize("x0", STATES, ids=lambda x: f"({x[0]:g},{x[1]:g})")
def test_constrained_vanderpol_reaches_the_lowest_known_value(problem, x0):
    result, direct = check_state(problem, x0)
    if tuple(x0) == REFERENCE_STATE:
        assert abs(result.cost - OPTIMUM) <= 0.01, result.cost  # main: 29.93, a local optimum
        assert abs(result.cost - PUBLISHED) <= 0.01
        assert direct.cost < 0.9 * 29.93


def test_edge_states_are_on_the_edge_and_reproducible():
    states = edge_states(60)
    assert len(states) == 60
    for x in states:
        assert np.max(np.abs(x)) == 3.0 and np.min(np.abs(x)) <= 3.0
    np.testing.assert_array_equal(edge_states(4), states[:4])
    assert {(np.sign(x[0]) if abs(x[0]) == 3 else 0, np.sign(x[1]) if abs(x[1]) == 3 else 0) for x in states} == {
        (1, 0), (-1, 0), (0, 1), (0, -1)}  # every side drawn


def test_direct_from_the_edge_state_of_its_local_optimum(problem):
    # A single jump from the unconstrained optimum to the bounds (N = 600) landed in 29.64 (+33 %)
    # here; the continuation in the bounds (box scaled by 8, 4, 2, 1) finds 22.24.
    x0 = edge_states(21)[20]
    direct, low = ot.solve_direct(problem, x0), ot.solve_indirect(problem, x0).cost
    assert direct.success and abs(direct.cost - low) <= DIRECT_RTOL * low, (direct.cost, low)


@pytest.mark.slow
def test_constrained_vanderpol_edge_60_states(problem):
    failures = []
    for x0 in edge_states(60):
        try:
            check_state(problem, x0)
        except AssertionError as exc:
            failures.append(f"{x0}: {str(exc).splitlines()[0]}")
    assert not failures, f"{len(failures)} of 60 edge states:\n" + "\n".join(failures)
