"""The one-dimensional example of Lian & Inyang-Udoh, "Co-state Neural Network for Real-time
Nonlinear Optimal Control with Input Constraints", Sec. V.

    min 1/2 int_0^inf (x^2 + u^2) dt,   xdot = -x^2 + x + u,   x(inf) = 0.

The paper uses T = 10 s and dt = 0.05 s (N = 201 points) for the infinite horizon,
training states in [-5, 5], and |u| <= 20.1 for the constrained case (at x = -4 the
drift is -20, so u must exceed 20 to move towards the target).

``make_study()`` declares the paper's reproduction (``octoolbox reproduce paper_1d``).
"""

import casadi as ca

from octoolbox import ControlAffineProblem, Network, Run, Study, Target, TestStates, TrainingStates, Variant

#: The paper's input bound for the constrained case.
U_MAX_CONSTRAINED = 20.1


def make_problem(constrained: bool = False) -> ControlAffineProblem:
    """The paper's problem; ``constrained=True`` adds the bound |u| <= 20.1."""
    x = ca.SX.sym("x")
    u = ca.SX.sym("u")
    bound = U_MAX_CONSTRAINED if constrained else None
    return ControlAffineProblem(
        x, u, -x**2 + x + u,
        Q=1.0, R=1.0,
        u_min=None if bound is None else -bound, u_max=bound,
        T=10.0, dt=0.05, name="paper_1d",
    )


def make_study() -> Study:
    """The paper's reproduction (``octoolbox reproduce paper_1d``).

    Training: the paper's 101 states in [-5, 5]; two 32x32 networks, without and with the
    continuity loss (32x32: the accuracy targets hold with a quarter of the 64x64 network's
    arithmetic, which is most of a controller step; BENCHMARKS.md, latency vs network size),
    and a third on the bounded problem's TPBVP (constrained data; the states below about
    -4.0125, from which |u| <= 20.1 cannot reach the target, are reported failures). Its
    co-state is steep where the bound holds (-2100 at x = -4, -77 at -3.7, against -40 and
    -35 unconstrained) and joins the unconstrained one near -2.9: with the default 200
    L-BFGS steps its training loss was still falling, the co-state 13-20 % off in
    [-3.1, -2.4] and the closed loop up to +1.9 % there; 3000 steps (about 50 s) bring the
    bounded states' max |gap| under 0.1 % (6.9e-4 on the study's 20 states, 9.7e-4 on 40
    others, both at the junction). Training seed 1 instead gives -0.54 % there: the CoNN
    cheaper than the expert in the loop, whose continuous law held over each sample is not
    the sampled optimum near the junction. Like every continuous constrained variant it is
    also trained with the saturation condition and the cheaper closed loops from the training
    states kept (``Variant(alternatives=None)``).
    Closed loops: 20 random interior states, the paper's unseen states 20 and -10, the
    bounded state -4 with |u| <= 20.1 and 20 random bounded states in [-4, 5], two
    disturbance runs, and the sampled-data limit of five states and of every test state.
    A fourth CoNN learns the sampled problem's discrete co-states (sampled data) and solves
    its box QP. The targets are those of the CoNN issue and, for the constrained-data and
    sampled-data CoNNs, of the constrained co-states and sampled-data issues.
    """
    per_state, paper = "state", ("conn", "conn_cl")  # paper: the CoNN issue's targets (gaps vs the expert)
    return Study(
        training=TrainingStates(low=(-5.0,), high=(5.0,), num=101),
        network=Network(hidden=(32, 32), horizon=11, epochs=100, variants=(
            Variant("conn", continuity_weight=0.0, label="CoNN"), Variant("conn_cl", continuity_weight=1.0, label="CoNN (cl)"),
            Variant("conn_con", continuity_weight=0.0, label="CoNN (constrained data)", constrained=True,
                    lbfgs_steps=3000),
            Variant("conn_s", continuity_weight=0.0, label="CoNN (sampled data)", sampled=True))),
        tests=TestStates(count=20, seed=1),
        bounded_tests=TestStates(count=20, seed=3, low=(-4.0,), high=(5.0,)),
        unseen=((20.0,), (-10.0,)),
        u_min=-U_MAX_CONSTRAINED, u_max=U_MAX_CONSTRAINED,
        bounded=((-4.0,),),
        disturbance=(Run((-4.0,), bounded=True), Run((20.0,))),
        sampled_limit=(Run((-5.0,)), Run((-4.0,), bounded=True), Run((5.0,)), Run((20.0,)), Run((-10.0,))),
        limit_runs=20,
        settle_tol=1e-4,
        targets=(
            Target("interior.median_abs_gap <= 0.002", "{variant}: median |gap|, {n} unseen interior states",
                   variants=paper),
            Target("interior.max_abs_gap <= 0.01", "{variant}: max |gap|, interior", variants=paper),
            Target("interior.max_final_distance <= 1e-4", "{variant}: max |x(T)|, interior"),
            Target("unseen.J_ratio <= 1.05 and unseen.final_distance <= 1e-3",
                   "{variant}: unseen x0 = {x0}: J / J_expert (|x(T)| = {final_distance:.1e})",
                   shown="<= 1.05 and |x(T)| <= 1e-3"),
            Target("unseen.variants_passing non-empty", "unseen: the better variant passes both"),
            Target("constrained.bounds_held == True", "{variant}: constrained x0 = {x0}: bounds held", order=per_state),
            Target("constrained.abs_gap <= 0.005", "{variant}: constrained x0 = {x0}: |gap|", order=per_state),
            Target("interior_constrained.bounds_held_all == True", "{variant}: bounded, {n} states in [-4, 5]: "
                   "bounds held"),
            Target("interior_constrained.reached_fraction >= 1.0", "{variant}: bounded, fraction reaching "
                   "|x(T)| <= {settle_tol:g}"),
            Target("interior_constrained.max_abs_gap reported",
                   "{variant}: bounded, max |gap| over the states in [-4, 5]", variants=paper + ("conn_s",)),
            # the constrained co-states issue's row, for the CoNN that knows the bound
            Target("interior_constrained.max_abs_gap <= 0.001",
                   "{variant}: bounded, max |gap| over the states in [-4, 5]", variants=("conn_con",)),
            # the sampled-data CoNN (issue 11) against the best zero-order-hold input sequence
            Target("interior.median_gap_vs_limit <= 0.001", "{variant}: median gap vs the sampled-data limit, interior",
                   variants=("conn_s",)),
            Target("interior.max_abs_gap_vs_limit <= 0.005", "{variant}: max |gap| vs the sampled-data limit, interior",
                   variants=("conn_s",)),
            Target("sampled_limit.J_over_limit reported", "{variant}: x0 = {x0}{bounded_note}: J / J_limit",
                   order=per_state),
            Target("disturbance.final_distance <= 1e-3", "{variant}: disturbance x0 = {x0}{bounded_note}: |x(10 s)|",
                   order=per_state),
        ),
    )
