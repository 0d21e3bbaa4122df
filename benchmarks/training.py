"""Benchmark section ``training``: training throughput (windows/s) and the wall time to the accuracy the CoNN issue
requires on paper_1d.
"""

from __future__ import annotations

import numpy as np

import octoolbox as ot

from .common import (Context, exact_lam_paper, fmt_rate, hidden_name, interior_states, paper_settings, perf,
                     train_paper)


def closed_loop_gaps(model, problem, x0s):
    """Closed-loop gap of the CoNN vs the ZOH closed loop of the exact law (what the expert computes)."""
    conn = ot.CoNNController(model, problem, qp="clip")
    exact = ot.CoNNController(exact_lam_paper, problem, qp="clip")
    gaps = []
    for x0 in x0s:
        J = ot.simulate(problem, conn, x0).cost
        J_ref = ot.simulate(problem, exact, x0).cost
        gaps.append((J - J_ref) / J_ref)
    return np.array(gaps)


def run(ctx: Context):
    s = ctx.s
    paper = ot.load_problem("paper_1d")
    dataset = ctx.paper_dataset()
    hidden = paper_settings(s)["hidden"]
    rows = []
    for weight, threads in ((0.0, 1), (0.0, 2), (1.0, 1), (1.0, 2)):
        ctx.log(f"training: throughput, continuity {weight:g}, {threads} torch thread(s)")
        start = perf()
        model = ot.train_conn(dataset, horizon=11, continuity_weight=weight, problem=paper, epochs=s.throughput_epochs, hidden=hidden,
                              lbfgs_steps=0, patience=10**9, num_threads=threads, progress=False)
        wall = perf() - start
        windows = model.meta["training"]["windows_train"]
        rows.append(["prediction" if weight == 0 else "prediction + continuity", threads, windows, s.throughput_epochs,
                     f"{wall:.2f}", fmt_rate(windows * s.throughput_epochs / wall)])
    ctx.table("training", f"training throughput (paper_1d, {len(dataset)} trajectories, {hidden_name(hidden)}, Adam, "
              "batch 256)",
              ["loss", "torch threads", "windows", "epochs", "wall [s]", "windows/s"], rows,
              ["windows/s = training windows x epochs / wall (the per-epoch validation pass included). train_conn "
               "uses 1 torch thread by default; a second intra-op thread only pays when a core is free, which the "
               "load average at the top of this report tells."])
    # wall time to the required accuracy
    if "paper_1d" in ctx.trained_here:
        wall = ctx.trained_here["paper_1d"]
        model = ctx.model("paper_1d")
    else:
        ctx.log("training: paper_1d with the reproduce settings")
        start = perf()
        model = train_paper(dataset, paper, s)
        wall = perf() - start
        model.save(ctx.cache / "paper_1d_conn.pt")
        ctx.models["paper_1d"] = model
    x0s = interior_states(dataset, s.test_num)
    gaps = closed_loop_gaps(model, paper, x0s)
    med, mx = float(np.median(np.abs(gaps))), float(np.max(np.abs(gaps)))
    data_wall = ctx.results.get("datagen", {}).get("paper_2")
    ok = med <= 2e-3 and mx <= 1e-2
    ctx.table("training", "wall time to the accuracy the CoNN issue requires (paper_1d)",
              ["training", "epochs", "L-BFGS steps", "wall [s]", "data generation [s]", "median |gap|", "max |gap|",
               "accuracy reached"],
              [[f"reproduce settings ({hidden_name(hidden)} {model.activation}, horizon {model.n}, no continuity)"
                if not s.quick else "quick settings",
                model.meta["training"]["epochs"], model.meta["training"]["lbfgs_steps"], f"{wall:.1f}",
                f"{data_wall:.2f}" if data_wall is not None else "(datagen not run)", f"{med:.2e}", f"{mx:.2e}",
                "yes" if ok else "no"]],
              [f"gap = (J_CoNN - J_exact) / J_exact over {len(x0s)} unseen interior states of the reproduce study, "
               "both closed loops with the same ZOH and RK4, J_exact from the exact law lam(x) = x (1 - x + "
               "sqrt((1 - x)^2 + 1)) through the same controller (what the expert computes for paper_1d); "
               "required: median |gap| <= 0.2 %, max <= 1 %.",
               "train_conn runs torch on 1 thread (its default); the wall time includes the per-epoch validation "
               "and the L-BFGS polish."])
    ctx.results["training"] = {"wall": wall, "median": med, "max": mx}
    ctx.target("paper_1d training to the required accuracy", f"{wall:.1f} s (median |gap| {med:.1e}, max {mx:.1e})",
               "<= 60 s with median <= 2e-3, max <= 1e-2", wall <= 60 and ok)


def prose(ctx: Context) -> list[str]:
    """Where the training time goes (this run's numbers)."""
    model = ctx.models.get("paper_1d")
    out = []
    tr = ctx.results.get("training")
    if tr:
        hidden = "x".join(map(str, model.hidden)) if model is not None else "the"
        out.append(f"* Training to the required accuracy took {tr['wall']:.0f} s on one torch thread (train_conn's "
                   "default): Adam epochs plus the L-BFGS polish, each step a forward and backward pass through the "
                   f"{hidden} network on a mini-batch of 256 windows, small enough that torch's per-operation dispatch "
                   "weighs as much as the arithmetic (windows/s in the training tables, with 1 and 2 threads).")
    return out
