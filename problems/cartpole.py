"""Cart-pole balancing upright (4 states, force input).

State (p, theta, p', theta') with theta = 0 upright; frictionless cart and a uniform pole,
with the parameters of A. G. Barto, R. S. Sutton and C. W. Anderson, "Neuronlike adaptive
elements that can solve difficult learning control problems", IEEE TSMC 1983: cart mass
1.0 kg, pole mass 0.1 kg, pole half-length 0.5 m, g = 9.8 m/s^2, force bound |F| <= 10 N;
equations of motion as corrected by R. V. Florian, "Correct equations for the dynamics of
the cart-pole system" (2007), without friction. Both accelerations are affine in F.
Weights Q = diag(1, 10, 0.1, 0.1), R = 0.1 (a common LQR tuning that favours the angle).

``make_study()`` declares the CoNN pipeline on it (``octoolbox reproduce cartpole``).
"""

import casadi as ca
import numpy as np

from octoolbox import ControlAffineProblem, Network, Study, Target, TestStates, TrainingStates, Variant

M_CART, M_POLE, HALF_LENGTH, GRAVITY = 1.0, 0.1, 0.5, 9.8
FORCE_MAX = 10.0
#: The paper's two CoNNs (unconstrained data, the box QP clips the input).
PAPER = ("conn", "conn_cl")


def make_problem(constrained: bool = False, T: float = 10.0) -> ControlAffineProblem:
    """Cart-pole upright balancing; ``constrained=True`` adds |F| <= 10 N."""
    x = ca.SX.sym("x", 4)
    F = ca.SX.sym("F")
    theta, p_dot, theta_dot = x[1], x[2], x[3]
    total = M_CART + M_POLE
    s, c = ca.sin(theta), ca.cos(theta)
    tmp = (F + M_POLE * HALF_LENGTH * theta_dot**2 * s) / total
    theta_dd = (GRAVITY * s - c * tmp) / (HALF_LENGTH * (4.0 / 3.0 - M_POLE * c**2 / total))
    p_dd = tmp - M_POLE * HALF_LENGTH * theta_dd * c / total
    bound = FORCE_MAX if constrained else None
    return ControlAffineProblem(
        x, F, ca.vertcat(p_dot, theta_dot, p_dd, theta_dd),
        Q=np.diag([1.0, 10.0, 0.1, 0.1]), R=0.1,
        u_min=None if bound is None else -bound, u_max=bound,
        T=T, dt=0.05, name="cartpole",
    )


#: The study box: cart position [m], pole angle [rad], their rates [m/s, rad/s].
STUDY_LOW, STUDY_HIGH = (-1.0, -0.6, -1.0, -1.0), (1.0, 0.6, 1.0, 1.0)


def make_study(sampled_constrained: bool = False, departures: int = 0, seeds: int = 1,
               saturation: bool = False) -> Study:
    """The CoNN pipeline on the cart-pole (``octoolbox reproduce cartpole``).

    Box: cart within 1 m of the target, the pole up to 0.6 rad (34 deg) from upright, rates up
    to 1 m/s and 1 rad/s. From its far corners the optimal force sits on |F| = 10 N for up to
    about a second, and beyond 0.6 rad the bounded problem starts to need swing-like manoeuvres
    that the horizon T = 10 s still contains. Training: 1024 scrambled Sobol states in the box
    plus 256 in its middle half (the gain near the target decides whether a closed loop settles
    to 1e-2), on the unconstrained problem (the paper's data) and on the bounded one (constrained
    data); and on the sampled problem (sampled data: discrete co-states, measured against the
    sampled-data limit of the first 50 states of each set; where |F| = 10 N for a second the pole
    is caught by the best zero-order-hold input sequence, at about J*, and not by the expert in
    the loop, which applies the continuous law). ``sampled_constrained=True`` adds a fifth CoNN,
    of the bounded sampled problem's data: its 1280 bounded sampled solves take about 8 min on
    2 cores (the other four data sets together about 4 min), and on the bounded tests it did no
    better than the CoNN of unbounded sampled data (README), so the default study leaves it out.
    The constrained-data CoNN gets one round of closed-loop data aggregation (600 states of its
    own bounded closed loops solved and added, then trained again; about 5.5 min): measured
    2026-12-15, the bounded tests where |F| = 10 N for >= 0.2 s went from 62 % to 74 % reached
    and from +4.9 % to +2.4 % median gap vs J*, the study from 11.3 to 15.8 min.
    ``departures=k`` (``octoolbox reproduce cartpole --option departures=400``) gives it a second
    round: ``k`` states from where its closed loops that cost more than 1.1 times their optimum
    leave it (:func:`octoolbox.study.aggregate.departure_states`), solved, and a third training;
    measured with k = 400 (2026-12-15): where abs(F) = 10 for >= 0.2 s 74 % to 97 % reached, the
    median gap vs J* there +2.4 % to +3.7 %, for 16 more minutes of bounded TPBVPs, past the
    20-minute budget of the default study (README).
    ``seeds=k`` (``--option seeds=2``) trains that CoNN's final network k times and keeps the
    one with the cheapest closed loops from its own training states
    (:func:`octoolbox.select_conn`): measured 2026-12-16, where abs(F) = 10 for >= 0.2 s
    74 % to 83 % reached and +2.4 % to +2.0 % vs J* (seeds=3 on the same data: 83 %, +1.3 %),
    the study 21.0 min cold, past the 20 minutes, so the default trains once.
    ``saturation=True`` trains the constrained CoNNs with the saturation condition
    (``Variant(saturation_weight=1.0)``, :mod:`octoolbox.network.saturation`): measured
    2026-12-16, where abs(F) = 10 for >= 0.2 s 89.7 % reached but +8.2 % median vs J* (the
    default's +1.3 to +2.4 %), so it is not forced: by default the constrained-data CoNN
    selects between its training with and without the condition (``Variant(alternatives=None)``;
    on that run's data the score keeps the one without it).
    Tests: 200 random states in the box, 100 in the box scaled by 1.25; on the bounded problem 300 random states of their own
    in the box (about one in five holds |F| = 10 N for >= 0.2 s: the constrained co-states
    issue asks for 50 such states) and 50 in the box scaled by 1.25. The expert in the loop
    re-solves the TPBVP 200 times per run, so it runs from the first 50 states of each set
    (the gaps vs the expert are over those);
    every test state is also measured against the optimal open-loop value J*(x0). At
    dt = 0.05 s the zero-order hold alone costs the expert about +1..3 % over J* here (the
    closed-loop poles are fast), so the gaps vs J* are the stricter figure. The bounded rows
    count the states from which the bounded optimum reaches the target (about 3 % of the box,
    the pole near 0.6 rad and still falling, cannot be caught with 10 N: it falls and swings).
    """
    half = tuple(0.5 * v for v in STUDY_HIGH)
    extra = (Variant("conn_sc", continuity_weight=0.0, label="CoNN (sampled constrained data)", constrained=True,
                     sampled=True, saturation_weight=float(saturation)),) if sampled_constrained else ()
    sampled_names = ("conn_s",) + tuple(v.name for v in extra)
    return Study(
        training=TrainingStates(low=STUDY_LOW, high=STUDY_HIGH, sobol=1024, seed=4,
                                refine=TrainingStates(low=tuple(-v for v in half), high=half, sobol=256, seed=5)),
        network=Network(hidden=(64, 64), horizon=11, epochs=100, variants=(
            Variant("conn", continuity_weight=0.0, label="CoNN (paper)"),
            Variant("conn_cl", continuity_weight=1.0, label="CoNN (paper, cl)"),
            Variant("conn_con", continuity_weight=0.0, label="CoNN (constrained data)", constrained=True,
                    aggregate=(600, departures), aggregate_from=("loops", "departures"), seeds=seeds,
                    saturation_weight=float(saturation)),
            Variant("conn_s", continuity_weight=0.0, label="CoNN (sampled data)", sampled=True),
        ) + extra),
        tests=TestStates(count=200, seed=7),
        wide=TestStates(count=100, seed=8, scale=1.25),
        expert_runs=50,
        limit_runs=50,
        u_min=-FORCE_MAX, u_max=FORCE_MAX,
        bounded_tests=TestStates(count=300, seed=9),
        wide_bounded=TestStates(count=50, seed=10, scale=1.25),
        settle_tol=1e-2,
        targets=(
            Target("interior.reached_fraction >= 0.98", "{variant}: fraction reaching |x(T)| <= {settle_tol:g}, {n} test states"),
            Target("interior.median_gap <= 0.01", "{variant}: median gap vs the expert in the loop, test states"),
            Target("interior.p95_gap <= 0.05", "{variant}: 95th percentile gap vs the expert, test states"),
            Target("interior.median_gap_vs_optimum reported", "{variant}: median gap vs J*, all {n} test states"),
            Target("wide.reached_fraction >= 0.90", "{variant}: fraction reaching, box scaled by 1.25"),
            Target("wide.median_gap reported", "{variant}: median gap vs the expert, box scaled by 1.25"),
            Target("interior_constrained.bounds_held_all == True", "{variant}: bounded, bounds held at every step"),
            Target("interior_constrained.reached_fraction reported", "{variant}: bounded, fraction reaching"),
            Target("interior_constrained.median_gap reported",
                   "{variant}: bounded, median gap vs the expert where the optimum reached"),
            Target("interior_constrained.reached_where_active >= 0.95",
                   "{variant}: bounded, fraction reaching where |F| = 10 for >= 0.2 s ({n_active} states)",
                   variants=("conn_con",)),
            Target("interior_constrained.median_gap_active <= 0.01",
                   "{variant}: bounded, median gap vs J* where |F| = 10 for >= 0.2 s", variants=("conn_con",)),
            Target("interior_constrained.reached_where_active reported",
                   "{variant}: bounded, fraction reaching where |F| = 10 for >= 0.2 s ({n_active} states)",
                   variants=PAPER + sampled_names),
            Target("interior_constrained.median_gap_active reported",
                   "{variant}: bounded, median gap vs J* where |F| = 10 for >= 0.2 s",
                   variants=PAPER + sampled_names),
            Target("wide_constrained.reached_fraction reported", "{variant}: bounded, box scaled by 1.25, fraction reaching"),
            Target("wide_constrained.median_gap_vs_optimum reported",
                   "{variant}: bounded, box scaled by 1.25, median gap vs J*"),
            Target("interior.median_gap_vs_limit <= 0.005",
                   "{variant}: median gap vs the sampled-data limit, first {n_gap_vs_limit} test states",
                   variants=("conn_s",)),
            Target("interior.median_gap_vs_limit reported", "{variant}: median gap vs the sampled-data limit",
                   variants=PAPER),
        ),
    )
