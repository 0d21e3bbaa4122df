"""Benchmark section ``batch``: ``CoNNController.batch`` over many states (states/s).
"""

from __future__ import annotations

import time

import numpy as np

import octoolbox as ot

from .common import Context, best_of, fmt_rate, network_flops, perf


def run(ctx: Context):
    import torch

    s, floor = ctx.s, ctx.floor()
    rows = []
    for name in ("paper_1d", "cartpole"):
        model = ctx.model(name)
        problem = ot.load_problem(name, constrained=True)
        controller = ot.CoNNController(model, problem, qp="clip")
        rng = np.random.default_rng(2)
        X = rng.uniform(model.x_low.numpy(), model.x_high.numpy(), size=(s.batch, model.nx))
        U = controller.batch(X)
        check = min(1000, s.batch)
        err = float(np.max(np.abs(U[:check] - np.array([controller(x) for x in X[:check]]))))
        best, med = best_of(lambda: controller.batch(X), s.reps)
        one, _ = best_of(lambda: model.lam0_batch(X, threads=1), s.reps)
        two, _ = best_of(lambda: model.lam0_batch(X, threads=2), s.reps)
        c0, t0 = time.process_time(), perf()
        model.lam0_batch(X, threads=2)
        cores = (time.process_time() - c0) / (perf() - t0)
        loop = X[: min(s.batch, 10_000)]
        lbest, _ = best_of(lambda: [controller(x) for x in loop], 2)
        with torch.no_grad():
            Xt = torch.tensor(X)
            tbest, _ = best_of(lambda: model(Xt), s.reps)
        flops = network_flops(model) * s.batch
        act_elems = sum(model.hidden) * s.batch
        floor_s = flops / floor["gemm_flops"] + act_elems * (floor["exp_elem"] + floor["log1p_elem"])
        rows.append([name, f"{model.nx} / {'x'.join(map(str, model.hidden))}", s.batch, fmt_rate(s.batch / best),
                     fmt_rate(s.batch / med), fmt_rate(s.batch / one), f"{fmt_rate(s.batch / two)} ({cores:.1f} cores)",
                     fmt_rate(loop.shape[0] / lbest), fmt_rate(s.batch / tbest), fmt_rate(s.batch / floor_s), f"{err:.1e}"])
        ctx.results.setdefault("batch", {})[name] = {"rate": s.batch / best, "one": s.batch / one, "two": s.batch / two,
                                                     "hidden": model.hidden, "floor": s.batch / floor_s}
    ctx.table("batch", "batched controller evaluation on the clip path, states per second",
              ["problem", "nx / hidden", "states", "CoNNController.batch (best)", "(median)", "lam0_batch, 1 thread",
               "lam0_batch, 2 threads", "loop of controller(x)", "torch forward, no_grad", "floor, 1 core",
               "max |U_batch - U_loop|"], rows, [
                  f"best (and median) of {s.reps} calls on the same states, uniform in the training box. "
                  "CoNNController.batch = conn.lam0_batch (default threads) + q + the clip for all rows; the "
                  "lam0_batch columns are the network alone with 1 and 2 threads (cores = CPU time / wall of one "
                  "2-thread call: below 2 when the machine had no second core free); the loop calls the controller "
                  "once per state (10^4 states); torch computes all n co-states under no_grad, no QP.",
                  "floor, 1 core = the network's flops at the measured GEMM throughput plus one exp and one log1p "
                  "(softplus) per hidden unit at their measured per-element cost.",
              ])
    rate = ctx.results["batch"]["paper_1d"]["rate"]
    ctx.target("batched clip path, paper_1d, 10^5 states", f"{rate:,.0f} states/s", ">= 1,000,000 /s", rate >= 1e6)


def prose(ctx: Context) -> list[str]:
    """Where the time goes in the batched clip path (this run's numbers)."""
    f = ctx.floor()
    out = []
    b = ctx.results.get("batch", {}).get("paper_1d")
    if b:
        units = sum(b["hidden"])
        out.append(f"* Batched (paper_1d): {b['rate']:,.0f} states/s; the network alone {b['one']:,.0f}/s on one "
                   f"thread and {b['two']:,.0f}/s on two. Per state it needs {units} softplus evaluations (exp + log1p "
                   f"at {(f['exp_elem'] + f['log1p_elem']) * 1e9:.1f} ns per element) besides the matrix products; "
                   f"the one-core floor of both together is {b['floor']:,.0f} states/s.")
    return out
