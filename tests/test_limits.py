"""Every solver call stops within its time limit and says so; solver options reach IPOPT."""

import time

import pytest

import octoolbox as ot
from problems import paper_1d

# |u| <= 20.1 cannot bring paper_1d from x0 = -6 to the target in T (below about -4.01):
# neither solver can converge, so only the time limit stops them.
UNREACHABLE = -6.0


@pytest.fixture(scope="module")
def bounded():
    return paper_1d.make_problem().bounded(-20.1, 20.1)


def test_indirect_stops_at_its_time_limit(bounded):
    start = time.perf_counter()
    r = ot.solve_indirect(bounded, [UNREACHABLE], time_limit=0.5)
    assert time.perf_counter() - start < 0.5 + 0.5  # one right-hand-side evaluation of slack
    assert not r.success and "time limit of 0.5 s reached" in r.message


def test_direct_stops_at_its_time_limit():
    # All 7 states of the quaternion model pinned at T: the end conditions are rank-deficient
    # (q0 is fixed by the unit norm) and IPOPT stays in its restoration phase for minutes.
    # solve_direct refuses that declaration at once; the NLP class itself tries it.
    from octoolbox.solvers.direct import DirectCollocation
    from problems import quaternion_attitude

    nlp = DirectCollocation(quaternion_attitude.make_problem(pin_all=True), 600)
    x0 = quaternion_attitude.rotation_state([1, 2, 3], 1.0, [0.05, -0.05, 0.1])
    start = time.perf_counter()
    r = nlp.solve(x0, time_limit=1.0)
    # IPOPT checks between iterations; without the limit it runs for minutes (slack for a loaded machine)
    assert time.perf_counter() - start < 1.0 + 10.0
    assert not r.success and "time limit of 1 s reached" in r.message


def test_time_limit_arguments_are_checked(bounded):
    with pytest.raises(ValueError, match="time_limit"):
        ot.solve_indirect(bounded, [1.0], time_limit=0)
    with pytest.raises(ValueError, match="max_cpu_time"):
        ot.solve_direct(bounded, [1.0], max_cpu_time=-1)
    with pytest.raises(TypeError, match="solver_options"):
        ot.solve_direct(bounded, [1.0], solver_options=["ipopt.tol"])


def test_solver_options_reach_ipopt(bounded):
    r = ot.solve_direct(bounded, [1.0], solver_options={"ipopt.max_iter": 1})
    assert not r.success and r.niter == 1
    assert ot.solve_direct(bounded, [1.0], max_cpu_time=30.0).success


def test_auto_horizon_extends_T_until_the_tail_is_negligible():
    from octoolbox.trajectory import HORIZON_TOL
    from problems import vanderpol

    short = vanderpol.make_problem(T=10.0)
    plain = ot.solve_indirect(short, [3.0, 3.0])
    assert plain.tail_rate > 1e-2  # T = 10 s is too short from (3, 3): the cost is 0.4 % high
    auto = ot.solve_indirect(short, [3.0, 3.0], horizon="auto")
    assert auto.success and auto.T > short.T and auto.tail_rate <= HORIZON_TOL
    assert auto.info["horizon"][0][0] == short.T and auto.info["horizon"][-1][0] == auto.T
    long = ot.solve_indirect(vanderpol.make_problem(T=30.0), [3.0, 3.0])
    assert abs(auto.cost - long.cost) / long.cost < 1e-5 < (plain.cost - long.cost) / long.cost
    with pytest.raises(ValueError, match="horizon"):
        ot.solve_indirect(short, [3.0, 3.0], horizon="long")


def test_sampled_data_optimum_stops_at_its_time_limit():
    problem = paper_1d.make_problem()
    r = ot.sampled_data_optimum(problem, [-5.0], time_limit=1e-9)
    assert not r.success and "time limit" in r.message
    assert ot.sampled_data_optimum(problem, [-5.0]).success
