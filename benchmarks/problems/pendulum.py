"""A problem no study of the library was tuned on: a torque-limited inverted pendulum held upright.

    theta'' = w^2 sin(theta) - b theta' + u,   w^2 = 4 s^-2, b = 0.1 s^-1,   |u| <= 1.5,
    min 1/2 int (theta^2 + 0.1 theta'^2 + 0.5 u^2) dt,   T = 10 s, dt = 0.05 s.

At rest the bound holds the pole only within asin(1.5 / 4) = 0.38 rad of upright; the study's box
(theta in [-0.5, 0.5] rad, theta' in [-1, 1] rad/s) reaches past that, so from part of it the
bounded optimum lets the pole fall and swings it back up (J* about 18, against 0.1-2 where it is
caught): the bounded value function jumps across the edge of the set from which the pole can be
caught. The declaration uses the library's defaults (the van der Pol study's network, epochs and
data aggregation), nothing tuned to it:

    octoolbox reproduce benchmarks/problems/pendulum.py --out out/pendulum

BENCHMARKS.md (addendum 2026-12-16 10:20 UTC) has what it measured.
"""

import casadi as ca
import numpy as np

from octoolbox import ControlAffineProblem, Network, Study, Target, TestStates, TrainingStates, Variant

W2, DAMPING, U_MAX = 4.0, 0.1, 1.5


def make_problem(constrained: bool = False) -> ControlAffineProblem:
    """The pendulum; ``constrained=True`` adds |u| <= 1.5."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u")
    bound = U_MAX if constrained else None
    return ControlAffineProblem(
        x, u, ca.vertcat(x[1], W2 * ca.sin(x[0]) - DAMPING * x[1] + u),
        Q=np.diag([1.0, 0.1]), R=0.5, u_min=None if bound is None else -bound, u_max=bound,
        T=10.0, dt=0.05, name="pendulum_probe",
    )


def make_study(descent: bool = False, seeds: int = 1, saturation: bool = False) -> Study:
    """The paper's CoNN and the two CoNNs of constrained data (continuous and sampled), 100 bounded test states.

    ``descent=True`` (``--option descent=True``) trains the constrained-data CoNN with the descent condition and a
    2000-step polish (as van der Pol's option); ``seeds=k`` trains its final network k times and keeps the one with
    the cheapest closed loops from its own training states (:func:`octoolbox.select_conn`). Measured 2026-12-16
    (100 bounded tests, 65 where the expert reaches): the defaults p95 +3222 % (the CoNN swings up poles the expert
    catches); ``descent=True, seeds=3`` +2769 %; ``descent=True, seeds=6`` keeps seed 4 (score 0.0061 against
    0.067-0.082): reach 100 %, median +0.16 %, p95 +2.34 %. ``saturation=True`` trains both constrained CoNNs with
    the saturation condition (``Variant(saturation_weight=1.0)``); retrained on a default run's data (whose own
    conn_con p95 is +3777 %), conn_con seeds 0 / 1 / 2: median +0.13 / +0.05 / +0.10 %, p95 +12.6 / +2.0 / +11.4 %,
    the closed-loop score ranking seed 1 first (0.0101 against 0.0233-0.0398). By default the constrained-data
    CoNN selects between its training with and without the condition (``Variant(alternatives=None)``): the score
    keeps w = 1 (0.0441 against 0.0928), p95 +12.6 % instead of +3777 %."""
    extra = {"lbfgs_steps": 2000, "descent_weight": 0.01} if descent else {}
    return Study(
        training=TrainingStates(low=(-0.5, -1.0), high=(0.5, 1.0), num=21,
                                refine=TrainingStates(low=(-0.25, -0.5), high=(0.25, 0.5), num=11)),
        network=Network(hidden=(64, 64), horizon=11, epochs=200, variants=(
            Variant("conn", continuity_weight=0.0, label="CoNN"),
            Variant("conn_con", continuity_weight=0.0, label="CoNN (constrained data)", constrained=True,
                    aggregate=600, seeds=seeds, saturation_weight=float(saturation), **extra),
            Variant("conn_sc", continuity_weight=0.0, label="CoNN (sampled constrained data)", constrained=True,
                    sampled=True, aggregate=600, saturation_weight=float(saturation)))),
        tests=TestStates(count=100, seed=12),
        u_min=-U_MAX, u_max=U_MAX,
        bounded_tests=True,
        limit_runs=100,
        settle_tol=1e-2,
        sim_T=15.0,
        targets=(
            Target("interior_constrained.bounds_held_all == True", "{variant}: bounded, bounds held at every step"),
            Target("interior_constrained.reached_where_expert_reached >= 0.95",
                   "{variant}: bounded, fraction reaching where the expert reached"),
            Target("interior_constrained.median_gap <= 0.01", "{variant}: bounded, median gap where the expert reached"),
            Target("interior_constrained.p95_gap <= 0.03", "{variant}: bounded, 95th percentile gap there"),
            Target("interior_constrained.median_gap_vs_limit reported",
                   "{variant}: bounded, median gap vs the sampled-data limit"),
        ),
    )
