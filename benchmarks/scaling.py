"""Benchmark section ``scaling``: data generation vs number of states and state dimension, controller latency vs
network size, training time vs dataset size.
"""

from __future__ import annotations

import math

import numpy as np

import octoolbox as ot

from .common import (SMALL_BOX, Context, box_states, fmt_rate, hidden_name, loop_time, network_flops, paper_settings,
                     pct, perf, step_latency, timed_dataset, us)


def random_conn(problem, hidden, seed=0):
    """A CoNN of the given size with random weights (latency does not depend on the values)."""
    import scipy.linalg
    import torch

    gain = ot.lqr(problem)
    step = scipy.linalg.expm(gain.A_cl * problem.dt)
    P = [gain.P]
    for _ in range(10):
        P.append(P[-1] @ step)
    torch.manual_seed(seed)
    model = ot.CoNN(problem.nx, 11, dt=problem.dt, x_target=problem.x_target, P_lqr=np.array(P),
                    x_mean=np.zeros(problem.nx), x_std=np.full(problem.nx, 3.0), out_scale=1.0, hidden=hidden,
                    x_low=np.full(problem.nx, -5.0), x_high=np.full(problem.nx, 5.0),
                    problem_name=problem.name, fingerprint=problem.fingerprint)
    return model.eval()


def run(ctx: Context):
    import octoolbox.network.conn as conn_module

    s, floor = ctx.s, ctx.floor()
    paper = ot.load_problem("paper_1d")
    # data generation vs number of states
    rows = []
    for count in s.counts:
        ctx.log(f"scaling: paper_1d, {count} states")
        d, wall, _ = timed_dataset(paper, ot.uniform_grid(-5.0, 5.0, count), workers=2)
        rows.append([count, f"{wall:.2f}", f"{count / wall:.1f}", f"{1e3 * wall / count:.1f}",
                     f"{1e3 * np.median(d.solve_time):.1f}", f"{len(d)}/{count}"])
    ctx.table("scaling", "data generation time vs number of initial states (paper_1d, 2 worker processes)",
              ["states", "wall [s]", "solves/s", "wall per state [ms]", "median solve [ms]", "solved"], rows,
              ["uniform_grid(-5, 5, states); the fixed cost (pool start-up, problem rebuilt per worker) shows at "
               "small counts."])
    # data generation vs state dimension
    rows = []
    dims = [
        ("paper_1d", lambda n: ot.uniform_grid(-5.0, 5.0, n), "uniform in [-5, 5]"),
        ("vanderpol", lambda n: ot.box_random([-3.0, -3.0], [3.0, 3.0], n, seed=0), "random in [-3, 3]^2"),
        ("cartpole", lambda n: ot.box_random(*SMALL_BOX["cartpole"], n, seed=0), "random, |theta| <= 0.3"),
        ("attitude", lambda n: ot.box_random(*SMALL_BOX["attitude"], n, seed=0), "random, |sigma_i| <= 0.3, |omega_i| <= 0.1"),
    ]
    for name, make, where in dims:
        ctx.log(f"scaling: {name}, {s.dim_count} states")
        problem = ot.load_problem(name)
        d, wall, _ = timed_dataset(problem, make(s.dim_count), workers=2)
        rows.append([name, problem.nx, problem.nu, problem.N + 1, where, f"{wall:.2f}", f"{s.dim_count / wall:.1f}",
                     f"{np.median(d.solve_time):.3f}", f"{len(d)}/{s.dim_count}"])
    ctx.table("scaling", f"data generation time vs state dimension ({s.dim_count} initial states, 2 worker processes)",
              ["problem", "nx", "nu", "grid points", "states", "wall [s]", "solves/s", "median solve [s]", "solved"], rows,
              ["attitude, the largest shipped problem, has T = 30 s (601 grid points) where the others have 10 s."])
    # controller latency vs network size
    rows = []
    problem = ot.load_problem("paper_1d", constrained=True)
    states = box_states(random_conn(paper, (16,)), s.steps + s.warmup, seed=3)
    x1 = np.array([1.0])
    saved = conn_module.CASADI_MAX_WEIGHTS
    try:
        for width in s.widths:
            model = random_conn(paper, (width, width))
            flops = network_flops(model)
            paths = {}
            for path, limit in (("casadi", math.inf), ("numpy", -1)):
                conn_module.CASADI_MAX_WEIGHTS = limit
                model._deployed = None
                model.lam0(x1)
                paths[path] = loop_time(lambda: model.lam0(x1), 2_000 if not s.quick else 200)
            conn_module.CASADI_MAX_WEIGHTS = saved
            model._deployed = None
            controller = ot.CoNNController(model, problem, qp="clip")
            used = "casadi" if model._deployed.function is not None else "numpy"
            total, net, _, _ = step_latency(controller, states, s.warmup)
            Ws = list(model.deployed().head(1).weights)
            bufs = [np.empty(W.shape[0]) for W in Ws]
            z = np.ones(model.nx)

            def matvecs():
                h = z
                for W, b in zip(Ws, bufs):
                    h = np.dot(W, h, out=b)

            chain = loop_time(matvecs, 2_000 if not s.quick else 200)
            rows.append([f"{width}x{width}", sum(W.size for W in Ws), flops, used,
                         us(paths["casadi"]), us(paths["numpy"]), us(pct(net, 50)), us(pct(total, 50)), us(pct(total, 99)),
                         f"{flops / floor['gemm_flops'] * 1e9:.0f} ns", us(chain)])
    finally:
        conn_module.CASADI_MAX_WEIGHTS = saved
    ctx.table("scaling", "controller latency vs network size (paper_1d, |u| <= 20.1, clip; microseconds)",
              ["hidden", "weights", "flops", "lam0 path", "lam0 CasADi", "lam0 NumPy", "p50 network", "p50 step",
               "p99 step", "flops at GEMM rate", "bare NumPy matvecs"], rows, [
                  "Random weights (the cost does not depend on them). lam0 CasADi / NumPy: mean per call of each "
                  "deployment path forced; lam0 path: the one CoNN.lam0 picks (CasADi up to "
                  f"{saved} weights). bare NumPy matvecs: the network's three matrix-vector products alone, no activations.",
              ])
    # training time vs dataset size
    rows = []
    dataset = ctx.paper_dataset()
    for size in s.train_sizes:
        idx = np.unique(np.round(np.linspace(0, len(dataset) - 1, size)).astype(int))
        sub = dataset.subset(idx)
        ctx.log(f"scaling: training on {len(sub)} trajectories")
        start = perf()
        model = ot.train_conn(sub, horizon=11, continuity_weight=0.0, problem=paper, epochs=s.scaling_epochs, hidden=paper_settings(s)["hidden"],
                              lbfgs_steps=0, patience=10**9, progress=False)
        wall = perf() - start
        windows = model.meta["training"]["windows_train"]
        rows.append([len(sub), windows, s.scaling_epochs, f"{wall:.2f}", f"{wall / s.scaling_epochs:.3f}",
                     fmt_rate(windows * s.scaling_epochs / wall)])
    ctx.table("scaling", f"training time vs dataset size (paper_1d, {hidden_name(paper_settings(s)['hidden'])}, Adam "
              "only, fixed epochs)",
              ["trajectories", "training windows", "epochs", "wall [s]", "s / epoch", "windows/s"], rows,
              ["train_conn(horizon 11, continuity 0, batch 256, lbfgs_steps=0); wall includes the per-epoch "
               "validation pass."])
