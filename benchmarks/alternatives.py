"""Benchmark section ``alternatives``: paper_1d, T = 10 s, dt = 0.05 s: the expert (indirect re-solve), the direct NMPC
(IPOPT, built once, warm started), a naive published-style baseline (torch eager forward plus a QP
set up anew every step) and the CoNN, with closed-loop costs.
"""

from __future__ import annotations

import warnings

import numpy as np

import octoolbox as ot

from .common import Context, interior_states, pct, us


class NaivePublishedController:
    """The baseline of the kind published with the method: the torch model called eagerly on a
    new tensor (autograd on, all n co-states computed), q from CasADi with DM conversion, and an
    OSQP problem set up anew at every step (same tolerances as octoolbox's OSQP backend)."""

    def __init__(self, model, problem):
        import osqp
        import scipy.sparse as sp

        self.model, self.problem, self._osqp, self._sp = model, problem, osqp, sp
        self._qp_q = problem.pmp.qp_q
        self._lb, self._ub = np.array(problem.u_min), np.array(problem.u_max)
        major = int(str(getattr(osqp, "__version__", "1")).split(".")[0])
        self._settings = {"verbose": False, "eps_abs": 1e-10, "eps_rel": 1e-10, ("polishing" if major >= 1 else "polish"): False}

    def __call__(self, x):
        import torch

        lam = self.model(torch.tensor(np.asarray(x, dtype=float).reshape(1, -1)))[0, 0].detach().numpy()
        q = np.array(self._qp_q(x, lam), dtype=float).ravel()
        nu = q.size
        solver = self._osqp.OSQP()
        solver.setup(P=self._sp.csc_matrix(np.triu(self.problem.R)), q=q, A=self._sp.identity(nu, format="csc"),
                     l=self._lb.copy(), u=self._ub.copy(), **self._settings)
        return np.clip(solver.solve().x, self._lb, self._ub)



def run(ctx: Context):
    s = ctx.s
    problem = ot.load_problem("paper_1d")
    model = ctx.model("paper_1d")
    x0s = interior_states(ctx.paper_dataset(), s.alt_x0)
    makers = [
        ("expert: indirect re-solve, warm started", lambda: ot.ExpertController(problem)),
        ("direct NMPC: IPOPT, built once, warm started", lambda: ot.NMPCController(problem)),
        ("naive: torch eager + OSQP set up every step", lambda: NaivePublishedController(model, problem)),
        ("CoNN + OSQP", lambda: ot.CoNNController(model, problem, qp="osqp")),
        ("CoNN + clip", lambda: ot.CoNNController(model, problem, qp="clip")),
    ]
    stats = {}
    for label, make in makers:
        ctx.log(f"alternatives: {label}")
        controller = make()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ot.simulate(problem, controller, x0s[0], T=0.25)  # warm-up (imports, first builds)
            runs = [ot.simulate(problem, controller, x0, T=s.alt_T) for x0 in x0s]
        times = np.concatenate([r.controller_time for r in runs])
        stats[label] = {"p50": pct(times, 50), "p99": pct(times, 99), "J": np.array([r.cost for r in runs]),
                        "final": max(r.final_distance for r in runs), "n": times.size}
    J_ref = stats[makers[0][0]]["J"]
    clip = stats["CoNN + clip"]
    rows = []
    for label, _ in makers:
        st = stats[label]
        gaps = (st["J"] - J_ref) / J_ref
        st["median_gap"], st["max_gap"] = float(np.median(np.abs(gaps))), float(np.max(np.abs(gaps)))
        rows.append([label, us(st["p50"]), us(st["p99"]), f"{st['p50'] / clip['p50']:.0f}x",
                     f"{st['median_gap']:.2e}", f"{st['max_gap']:.2e}", f"{gaps.min():+.2e} / {gaps.max():+.2e}",
                     f"{st['final']:.1e}", st["n"]])
    ctx.table("alternatives", f"paper_1d, T = {problem.T:g} s, dt = {problem.dt:g} s: step time in the closed loop "
              "(microseconds) and cost gap vs the expert",
              ["controller", "p50 step", "p99 step", "p50 / CoNN + clip", "median |gap|", "max |gap|",
               "gap min / max", "max |x(T)|", "steps"],
              rows, [
                  f"{len(x0s)} closed-loop runs of {s.alt_T:g} s from the first unseen interior test states of the "
                  "reproduce study (x0 = " + ", ".join(f"{x[0]:.3f}" for x in x0s) + "); every controller in the same "
                  "simulate() harness, whose controller_time brackets each call.",
                  "gap = (J - J_expert) / J_expert of the closed-loop cost (ZOH, RK4); the CoNN issue's tolerance on "
                  "paper_1d: median |gap| <= 0.2 %, max <= 1 %. A negative gap is a cheaper closed loop than the "
                  "expert's: the expert holds the continuous-time optimum's u(0) over each 0.05 s sample, which is "
                  "not the best sampled input; for large negative x0 (fast, unstable dynamics) the NMPC's first input "
                  "of its discretised problem, held the same way, comes out cheaper.",
                  "NMPC: trapezoidal collocation, N = problem.N = 200 intervals over T, IPOPT warm started with the "
                  "shifted primal-dual solution. Near the target IPOPT converges in a few iterations, so most steps "
                  "of a closed loop are its cheapest case.",
              ])
    nmpc = stats["direct NMPC: IPOPT, built once, warm started"]
    naive = stats["naive: torch eager + OSQP set up every step"]
    conn_osqp = stats["CoNN + OSQP"]
    ctx.results["alternatives"] = stats
    ctx.target("NMPC p50 / CoNN + clip p50", f"{nmpc['p50'] / clip['p50']:.0f}x", ">= 200x", nmpc["p50"] / clip["p50"] >= 200)
    ctx.target("NMPC p50 / CoNN + OSQP p50", f"{nmpc['p50'] / conn_osqp['p50']:.0f}x", ">= 100x",
               nmpc["p50"] / conn_osqp["p50"] >= 100)
    ctx.target("naive p50 / CoNN + clip p50", f"{naive['p50'] / clip['p50']:.0f}x", ">= 10x", naive["p50"] / clip["p50"] >= 10)
    for label in ("CoNN + clip", "CoNN + OSQP"):
        st = stats[label]
        ctx.target(f"{label}: closed-loop cost vs expert ({len(x0s)} states)",
                   f"median |gap| {st['median_gap']:.2e}, max {st['max_gap']:.2e}", "<= 2e-3, <= 1e-2",
                   st["median_gap"] <= 2e-3 and st["max_gap"] <= 1e-2)


def prose(ctx: Context) -> list[str]:
    """What bounds the alternatives (this run's numbers)."""
    out = []
    alt = ctx.results.get("alternatives")
    if alt:
        nmpc = alt["direct NMPC: IPOPT, built once, warm started"]
        exp = alt["expert: indirect re-solve, warm started"]
        naive = alt["naive: torch eager + OSQP set up every step"]
        out.append(f"* The alternatives are bounded by their solvers: a warm-started IPOPT solve of the 200-interval "
                   f"collocation NLP takes {nmpc['p50'] * 1e3:.2f} ms at p50, a warm-started solve_bvp of the TPBVP "
                   f"{exp['p50'] * 1e3:.2f} ms. The naive baseline's {us(naive['p50'])} us go to torch's eager "
                   "dispatch (a new tensor, autograd on, every co-state computed) and to OSQP's setup (matrix "
                   "checks, KKT factorisation) repeated at every step.")
    return out
