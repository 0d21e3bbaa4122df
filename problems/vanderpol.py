"""Van der Pol oscillator with an additive input, regulated to the origin.

    x1' = x2,   x2' = mu (1 - x1^2) x2 - x1 + u,   mu = 2,
    L = 1/2 (x'Qx + R u^2),  Q = I,  R = 4,  constrained variant |u| <= 1.

The oscillator (B. van der Pol, "On relaxation-oscillations", Phil. Mag. 1926) in its
Lienard-free textbook form with the input added to the acceleration, as in the octoolbox
core issue; mu = 2 makes the origin an unstable focus-node (eigenvalues 1, 1 of the
linearisation), so the controller must stabilise it. The bound |u| <= 1 is the one of
CasADi's Van der Pol direct-collocation example (which uses mu = 1 and another cost).
T = 10 s and dt = 0.05 s follow the paper's grid.

``make_study()`` declares the paper's pipeline on this problem (``octoolbox reproduce vanderpol``).
"""

import casadi as ca
import numpy as np

from octoolbox import ControlAffineProblem, Network, Study, Target, TestStates, TrainingStates, Variant

MU = 2.0
#: The input bound of the constrained variant.
U_MAX_CONSTRAINED = 1.0
#: The paper's two CoNNs (unconstrained data, the box QP clips the input).
PAPER = ("conn", "conn_cl")


def make_problem(constrained: bool = False, T: float = 10.0) -> ControlAffineProblem:
    """Van der Pol regulation; ``constrained=True`` adds |u| <= 1."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u")
    xdot = ca.vertcat(x[1], MU * (1 - x[0] ** 2) * x[1] - x[0] + u)
    return ControlAffineProblem(
        x, u, xdot,
        Q=np.eye(2), R=4.0,
        u_min=-U_MAX_CONSTRAINED if constrained else None, u_max=U_MAX_CONSTRAINED if constrained else None,
        T=T, dt=0.05, name="vanderpol",
    )


def make_study(descent: bool = False, seeds: int = 1, saturation: bool = False) -> Study:
    """The paper's pipeline on van der Pol (``octoolbox reproduce vanderpol``).

    Training: a 21 x 21 grid in [-3, 3]^2 and an 11 x 11 grid in [-1.5, 1.5]^2 (near the target
    the closed loop settles only if the learned gain is accurate: with the coarse grid alone the
    constrained-data CoNN stalled at false equilibria from 7 of 100 states, all within 1.4 of
    the target), two 64x64 networks (200 epochs), without and with
    the continuity loss (the paper's scheme: unconstrained data, the box QP clips the input),
    and a third on the bounded problem's TPBVP (constrained data: a CoNN that knows the
    bound; it runs on the bounded problem only). Closed loops: 100 random states in the box,
    unbounded and with |u| <= 1. R = 4 makes the optimal closed loop slow: after 10 s even the expert is only
    within 1e-2 of the target from 71 % of the states in the box, so the runs last 15 s (the
    open-loop horizon of the data and of the expert stays T = 10 s). On the bounded problem
    the constrained-data CoNN is held to the constrained co-states issue's targets (reach
    >= 95 % where the expert reaches, median gap <= 1 %, 95th percentile <= 3 %); the paper's
    CoNNs are reported. The constrained-data CoNN gets one round of closed-loop data
    aggregation (600 states of its own closed loops solved and added, then trained again): by
    hand it halved the 95th percentile gap (+28 % to +14 %) and left the median (about +2 %).
    A fourth CoNN learns the bounded sampled problem's discrete co-states
    (sampled constrained data) and is measured against the sampled-data limit of every test
    state (the sampled-data issue's row: median gap <= 0.1 %, reach >= 95 %); it gets the same
    round of data aggregation (its closed loops' states solved as sampled problems): measured
    2026-12-15, reach 95 % -> 100 % and median gap to the limit +2.0 % -> +0.89 %, for 43 s of
    data and a second training. 50 more bounded
    closed loops from the box scaled by 1.25 (about a third of them outside the data; from some
    the bounded problem cannot reach the target, and those are not counted) show what the
    constrained data do beyond the training box.

    ``descent=True`` (``octoolbox reproduce vanderpol --option descent=True``) trains the
    constrained-data CoNN with the descent condition (``Variant(descent_weight=0.01)``,
    :mod:`octoolbox.network.descent`: its own closed loop must descend its value by at least half
    the running cost, which removes the false equilibria a sharp fit leaves) and a 2000-step L-BFGS
    polish (the sharp fit). Measured 2026-12-16 over seven trainings (seeds and reruns): reach
    100 %, p95 +4.6 % to +7.1 % (default: +11.9 % to +19.3 % in three seeds), the median +0.12 %
    to +2.90 % (one of seven above the issue's 1 %; the default's +0.13 % to +0.40 %); the study
    takes 14 min instead of 8-10. For that median the default leaves it out.

    ``seeds=k`` (``--option seeds=2``) trains the two constrained CoNNs' final networks k times
    and keeps, of each, the one with the cheapest closed loops from its own training states
    (:func:`octoolbox.select_conn`). Measured 2026-12-16: over five default seeds the score
    ranks the test p95 (+11.9 % to +22.8 %) nearly as the tests do; ``seeds=2`` keeps seed 1
    (median +0.40 %, p95 +11.9 %; the sampled one +0.97 % vs the limit, seed 0's +0.89 %) in
    11.3 min, past the 10 minutes this study keeps to, so the default trains once. Of three
    seeds of ``descent=True`` retrained on its data the score keeps the one at +0.37 % /
    +5.75 % (that study with ``seeds=3`` would take about 21 min; not run).

    ``saturation=True`` (``--option saturation=True``) trains both constrained CoNNs with the
    saturation condition (``Variant(saturation_weight=1.0)``, :mod:`octoolbox.network.saturation`:
    where the data's input is on the bound the predicted co-state must reach past the saturation
    edge). Measured 2026-12-16 on this study's data, conn_con seeds 0 / 1 / 2: median +0.38 /
    +0.36 / +0.92 %, p95 +13.5 / +13.9 / +16.0 % (the default's seed 0 +0.27 %, +13.75 %): within
    the seeds' spread, neither better nor worse. It is for problems whose smooth fit falls short
    of the edge (the pendulum of ``benchmarks/problems/pendulum.py``); here no fit does. By
    default the constrained-data CoNN selects between its training with and without it
    (``Variant(alternatives=None)``; measured: the score keeps w = 1 by 0.0233 against 0.0238).
    """
    return Study(
        training=TrainingStates(low=(-3.0, -3.0), high=(3.0, 3.0), num=21,
                                refine=TrainingStates(low=(-1.5, -1.5), high=(1.5, 1.5), num=11)),
        network=Network(hidden=(64, 64), horizon=11, epochs=200, variants=(
            Variant("conn", continuity_weight=0.0, label="CoNN"), Variant("conn_cl", continuity_weight=1.0, label="CoNN (cl)"),
            Variant("conn_con", continuity_weight=0.0, label="CoNN (constrained data)", constrained=True, aggregate=600,
                    seeds=seeds, saturation_weight=float(saturation),
                    **({"lbfgs_steps": 2000, "descent_weight": 0.01} if descent else {})),
            Variant("conn_sc", continuity_weight=0.0, label="CoNN (sampled constrained data)", constrained=True,
                    sampled=True, aggregate=600, seeds=seeds, saturation_weight=float(saturation)))),
        tests=TestStates(count=100, seed=2),
        u_min=-U_MAX_CONSTRAINED, u_max=U_MAX_CONSTRAINED,
        bounded_tests=True,
        wide_bounded=TestStates(count=50, seed=5, scale=1.25),
        limit_runs=100,
        settle_tol=1e-2,
        sim_T=15.0,
        targets=(
            Target("interior.median_abs_gap <= 0.01", "{variant}: median |gap|, {n} unseen interior states"),
            Target("interior.reached_fraction >= 0.95", "{variant}: fraction reaching |x(T)| <= {settle_tol:g}"),
            Target("interior.median_gap <= 0.01", "{variant}: median gap, interior"),
            Target("interior_constrained.bounds_held_all == True",
                   "{variant}: bounded, bounds held at every step of every run"),
            Target("interior_constrained.reached_fraction reported",
                   "{variant}: bounded, fraction reaching |x(T)| <= {settle_tol:g} (expert: {expert_reached_fraction:.2f})"),
            # the constrained co-states issue's row, for the CoNN that knows the bound; the paper's are reported
            Target("interior_constrained.reached_where_expert_reached >= 0.95",
                   "{variant}: bounded, fraction reaching where the expert reached", variants=("conn_con",)),
            Target("interior_constrained.median_gap <= 0.01",
                   "{variant}: bounded, median gap where the expert reached the target", variants=("conn_con",)),
            Target("interior_constrained.p95_gap <= 0.03",
                   "{variant}: bounded, 95th percentile gap where the expert reached the target", variants=("conn_con",)),
            # the sampled-data issue's row: the CoNN of the bounded sampled problem vs the sampled-data limit
            Target("interior_constrained.median_gap_vs_limit <= 0.001",
                   "{variant}: bounded, median gap vs the sampled-data limit", variants=("conn_sc",)),
            Target("interior_constrained.reached_fraction >= 0.95",
                   "{variant}: bounded, fraction reaching |x(T)| <= {settle_tol:g}", variants=("conn_sc",)),
            Target("interior_constrained.median_gap reported",
                   "{variant}: bounded, median gap where the expert reached the target", variants=PAPER),
            Target("interior_constrained.p95_gap reported",
                   "{variant}: bounded, 95th percentile gap where the expert reached the target", variants=PAPER),
            Target("interior_constrained.reached_where_expert_reached reported",
                   "{variant}: bounded, fraction reaching where the expert reached", variants=PAPER),
            # beyond the data: the box scaled by 1.25 on the bounded problem
            Target("wide_constrained.reached_where_expert_reached reported",
                   "{variant}: bounded, {n} states of the box scaled by 1.25, fraction reaching where the expert "
                   "reached (expert: {expert_reached_fraction:.2f})"),
            Target("wide_constrained.median_gap reported", "{variant}: bounded, box scaled by 1.25, median gap"),
            Target("wide_constrained.p95_gap reported", "{variant}: bounded, box scaled by 1.25, 95th percentile gap"),
        ),
    )
