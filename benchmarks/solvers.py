"""Benchmark section ``solvers``: the global-minded constrained solves (issue 12) and the problems with terminal
conditions.

* constrained van der Pol (T = 30, |u| <= 1) from states on the edge of [-3, 3]^2: this tree's solve_indirect and
  solve_direct and main's solve_indirect against the lowest known value of each state (costs and solve times);
* the satellite with a terminal cost against the published optima (HJB_NN, ``../shared/peer``);
* the 7-state quaternion attitude problem (q0 redundant, free at T), and what the solvers do with q0 pinned.
"""

from __future__ import annotations

import json

import numpy as np

import octoolbox as ot

from .common import MAIN_COMMIT, REPO, Context, main_tree, perf, run_in_tree

#: The state of the issue: main's solvers landed in a local optimum (29.93; the optimum is 22.528, published 22.53).
REFERENCE_STATE = (3.0, -2.3807)
EDGE_SEED = 12   # the edge states' generator (issue 12)
EDGE_HALF = 3.0  # the box [-3, 3]^2
T_VDP = 30.0
#: The smoothing schedule of the candidate seeded by the fine direct solve (its switching structure is known).
FINE_EPS = (1e-3, 1e-4, 1e-5)
INDIRECT_RTOL = 1e-6   # solve_indirect: relative distance to the lowest known value
DIRECT_RTOL = 5e-3     # solve_direct: its discretisation error
PEER = REPO.parent / "shared" / "peer" / "satellite_hjb_nn.npz"

# Timed solves in a fresh process on the octoolbox of the tree it runs in (this one or main's): stdin holds the
# problem file, the states and the calls [name, kwargs]; each call is made once untimed from the first state (the
# warm-up: NLP builds and CasADi functions), then timed with perf_counter around each solve.
_TIMED = r"""
import json, sys, time
import octoolbox as ot
job = json.loads(sys.stdin.read())
problem = ot.load_problem(job["problem"], constrained=True, T=job["T"])
calls = [(getattr(ot, name), kwargs) for name, kwargs in job["calls"]]
for fn, kwargs in calls:
    fn(problem, job["states"][0], **kwargs)
out = []
for fn, kwargs in calls:
    rows = []
    for x0 in job["states"]:
        start = time.perf_counter()
        r = fn(problem, x0, **kwargs)
        rows.append({"cost": float(r.cost), "success": bool(r.success), "time": time.perf_counter() - start})
    out.append(rows)
print(json.dumps({"results": out, "octoolbox": ot.__file__}))
"""


def vdp_problem():
    return ot.load_problem("vanderpol", constrained=True, T=T_VDP)


def edge_states(count: int, seed: int = EDGE_SEED) -> list[np.ndarray]:
    """``count`` states on the edge of [-3, 3]^2: a uniform side, a uniform position on it (one state per draw, so
    a smaller count is a prefix of a larger one)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        side, pos = int(rng.integers(4)), float(rng.uniform(-EDGE_HALF, EDGE_HALF))
        edge = EDGE_HALF if side % 2 == 0 else -EDGE_HALF
        out.append(np.array([edge, pos] if side < 2 else [pos, edge]))
    return out


def candidates(problem, x0) -> dict:
    """The extra solves that enter the lowest known value of ``x0``: label -> (Trajectory or None, seconds).

    * ``cold``: solve_indirect without the direct seed (the LQR start, the full smoothing schedule, continuation);
    * ``fine direct seed``: solve_indirect seeded with solve_direct on twice the grid (eps from 1e-3, no
      continuation), its time including that direct solve.
    """
    out = {}
    start = perf()
    out["cold"] = (ot.solve_indirect(problem, x0, direct_seed=False), perf() - start)
    start = perf()
    fine = ot.solve_direct(problem, x0, N=2 * problem.N)
    seeded = (ot.solve_indirect(problem, x0, initial_guess=fine, eps_schedule=FINE_EPS, direct_seed=False,
                                continuation=False) if fine.success else None)
    out["fine direct seed"] = (seeded, perf() - start)
    return out


def lowest_known(costs: dict) -> tuple[float, str]:
    """(the lowest cost, its label) over ``costs``: label -> cost, None or NaN where that solve failed."""
    ok = {k: v for k, v in costs.items() if v is not None and np.isfinite(v)}
    if not ok:
        return float("nan"), "none"
    label = min(ok, key=ok.get)
    return ok[label], label


def _timed(states, jobs, reps) -> list[list[list[dict]]]:
    """Per job (tree, calls) (tree None: this one), per call, per state: cost, success and the best time of ``reps``
    rounds; a round runs every job once, each in a fresh process, so that the trees share the machine's load."""
    best = [None] * len(jobs)
    for _ in range(reps):
        for j, (tree, calls) in enumerate(jobs):
            problem = (tree or REPO) / "problems" / "vanderpol.py"
            job = {"problem": str(problem), "T": T_VDP, "states": [list(map(float, x)) for x in states], "calls": calls}
            out = run_in_tree(_TIMED, (), tree, stdin=json.dumps(job))["results"]
            best[j] = out if best[j] is None else [[{**a, "time": min(a["time"], b["time"])} for a, b in zip(ra, rb)]
                                                   for ra, rb in zip(best[j], out)]
    return best


def _x(x0) -> str:
    return "(" + ", ".join(f"{v:.4g}" for v in x0) + ")"


def _e(value) -> str:
    return "failed" if value is None or not np.isfinite(value) else f"{value:.1e}"


def vanderpol_edge(ctx: Context):
    s = ctx.s
    problem = vdp_problem()
    states = [np.array(REFERENCE_STATE)] + edge_states(s.edge_states)
    n = len(states)
    half = max(problem.N // 2, 2)
    tree = None if s.quick else main_tree(ctx, "solvers")  # the quick smoke run (the test suite's) skips main
    jobs = [(None, [["solve_indirect", {}], ["solve_direct", {}], ["solve_direct", {"N": half}]])]
    jobs += [(tree, [["solve_indirect", {}]])] if tree is not None else []
    ctx.log(f"solvers: constrained van der Pol, {n} edge states, {s.solve_reps} timed round(s) of this tree"
            + (f" and main {MAIN_COMMIT}" if tree is not None else ""))
    timed = _timed(states, jobs, s.solve_reps)
    ind, dirr, seed = timed[0]
    main = timed[1][0] if tree is not None else None
    ctx.log("solvers: the candidates of the lowest known values (cold start, fine direct seed)")
    extra = [candidates(problem, x0) for x0 in states]

    def cost(row):
        return row["cost"] if row is not None and row["success"] else None

    lows = []
    for i in range(n):
        costs = {"this tree": cost(ind[i]), **({"main": cost(main[i])} if main else {})}
        costs.update({k: (r.cost if r is not None and r.success else None) for k, (r, _) in extra[i].items()})
        lows.append(lowest_known(costs))
    low = np.array([v for v, _ in lows])

    def excess(rows):
        c = np.array([np.nan if cost(r) is None else cost(r) for r in rows])
        return (c - low) / low

    solvers = [("this tree: solve_indirect", ind), ("this tree: solve_direct (N = %d)" % problem.N, dirr)]
    if main:
        solvers.append((f"main {MAIN_COMMIT}: solve_indirect", main))
    for label in extra[0]:
        solvers.append((f"candidate: {label}", [
            {"cost": float(r.cost) if r is not None else float("nan"), "success": r is not None and bool(r.success),
             "time": t} for r, t in (e[label] for e in extra)]))
    ex = {label: excess(rows) for label, rows in solvers}
    rows = []
    for label, data in solvers:
        e, t = ex[label], np.array([r["time"] for r in data])
        ok = np.isfinite(e)
        rows.append([label, f"{int(ok.sum())}/{n}", f"{int((np.abs(e[ok]) <= INDIRECT_RTOL).sum())}/{n}",
                     f"{int((np.abs(e[ok]) <= DIRECT_RTOL).sum())}/{n}", _e(np.median(np.abs(e[ok])) if ok.any() else None),
                     _e(np.max(np.abs(e[ok])) if ok.any() else None), f"{np.median(t):.3f}", f"{np.max(t):.3f}"])
    ctx.table("solvers", f"constrained van der Pol, T = {T_VDP:g}, |u| <= 1, edge of [-3,3]^2 ({n} states: "
              f"{_x(REFERENCE_STATE)} and {n - 1} drawn, seed {EDGE_SEED})",
              ["solver", "succeeded", "within 1e-6 of lowest", "within 0.5 %", "median |excess|", "worst |excess|",
               "median time [s]", "max time [s]"], rows,
              ["excess = (J - lowest known) / lowest known; the lowest known value of a state is the minimum over the "
               "successful solve_indirect runs: this tree's, main's, the cold start (direct_seed=False: LQR guess, "
               "full smoothing schedule, continuation) and the one seeded by solve_direct on twice the grid "
               f"(eps {', '.join(f'{e:g}' for e in FINE_EPS)}, no continuation). solve_direct's excess is its "
               "trapezoidal discretisation error (either sign).",
               f"Times: wall seconds of each solve (perf_counter), the best of {s.solve_reps} rounds per state; a "
               "round runs this tree's solves and then main's, each in one fresh process after one untimed warm-up "
               "solve per call (NLP builds and CasADi functions excluded), same machine, "
               "same run, default tolerances (solve_indirect tol 1e-6, eps_final 1e-5 in both trees); the "
               "candidates' times (in this process) include their own direct solve."
               + ("" if main else " Quick mode: main's solves are not run.")])
    picks = list(range(n)) if s.quick else sorted(
        {0, *np.argsort(-np.nan_to_num(np.abs(ex[solvers[1][0]]), nan=np.inf))[:5].tolist()})
    per = []
    for i in picks:
        per.append([_x(states[i]), f"{low[i]:.6f}", lows[i][1], _e(ex[solvers[0][0]][i]), f"{ind[i]['time']:.3f}",
                    *([_e(ex[solvers[2][0]][i]), f"{main[i]['time']:.3f}"] if main else ["n/a", "n/a"]),
                    _e(ex[solvers[1][0]][i]), f"{dirr[i]['time']:.3f}"])
    ctx.table("solvers", "constrained van der Pol per state" + (
        "" if s.quick else f": {_x(REFERENCE_STATE)} and the 5 states with the largest direct error"),
        ["x0", "lowest known", "from", "indirect excess", "indirect [s]", "main excess", "main [s]", "direct error",
         "direct [s]"], per)
    e_ind, e_dir = ex[solvers[0][0]], ex[solvers[1][0]]
    k_ind = int((np.abs(e_ind) <= INDIRECT_RTOL).sum())
    k_dir = int((np.abs(e_dir) <= DIRECT_RTOL).sum())
    ctx.target("constrained vdp edge: indirect within 1e-6 of lowest known", f"{k_ind}/{n} (worst {_e(np.nanmax(e_ind))})",
               "all", k_ind == n)
    ctx.target("constrained vdp edge: direct within 0.5 % of lowest known",
               f"{k_dir}/{n} (worst {_e(np.nanmax(np.abs(e_dir)))})", "all", k_dir == n)
    t_ind = np.array([r["time"] for r in ind])
    results = {"n": n, "this_median": float(np.median(t_ind)),
               "half_direct_median": float(np.median([r["time"] for r in seed])), "half_N": half}
    if main:
        e_main = ex[solvers[2][0]]
        wrong = [i for i in range(n) if not np.abs(e_main[i]) <= INDIRECT_RTOL]
        t_main = np.array([r["time"] for r in main])
        ratio = float(np.median(t_main) / np.median(t_ind))
        right = [i for i in range(n) if i not in wrong]
        same = (f"; {np.median(t_main[right]) / np.median(t_ind[right]):.1f}x on the {len(right)} states where main "
                "is right too" if right else "")
        ctx.target("constrained vdp indirect median solve time vs main",
                   f"{ratio:.1f}x ({np.median(t_ind):.3f} s vs {np.median(t_main):.3f} s{same})", ">= 3x", ratio >= 3)
        ctx.target(f"constrained vdp edge: main {MAIN_COMMIT}'s solve_indirect > 1e-6 above lowest known",
                   f"{len(wrong)}/{n} (worst +{np.nanmax(e_main) * 100:.1f} %)", ">= 1 (the issue reproduced)",
                   len(wrong) >= 1)
        ctx.table("solvers", f"constrained van der Pol: the states where main {MAIN_COMMIT}'s solve_indirect landed "
                  "> 1e-6 above the lowest known value",
                  ["x0", "lowest known", "main cost", "main excess", "main [s]", "this tree cost", "this tree [s]"],
                  [[_x(states[i]), f"{low[i]:.6f}", f"{main[i]['cost']:.6f}" if main[i]["success"] else "failed",
                    f"{e_main[i] * 100:+.2f} %" if np.isfinite(e_main[i]) else "failed", f"{main[i]['time']:.3f}",
                    f"{ind[i]['cost']:.6f}", f"{ind[i]['time']:.3f}"] for i in wrong])
        results.update(main_median=float(np.median(t_main)), wrong=len(wrong))
    ctx.results["solvers"] = results


def satellite_peer(ctx: Context):
    if not PEER.is_file():
        ctx.log(f"solvers: {PEER} is missing; the satellite table is skipped")
        return
    data = np.load(PEER)
    problem = ot.load_problem("satellite")
    count = min(ctx.s.peer_states, len(data["V"]))
    ctx.log(f"solvers: satellite vs the published optima ({count} states)")
    ot.solve_indirect(problem, data["x0"][0], tol=1e-8)  # warm-up (CasADi functions)
    rows, worst = [], np.zeros(3)
    S = problem.terminal_cost
    for i in range(count):
        x0, V, lam0 = data["x0"][i], float(data["V"][i]), data["lam0"][i]
        start = perf()
        r = ot.solve_indirect(problem, x0, tol=1e-8)
        wall = perf() - start
        errs = np.array([abs(r.cost - V) / V, np.abs(r.lam[0] - lam0).max(), np.abs(r.lam[-1] - S @ r.x[-1]).max()])
        errs = np.where(np.isfinite(errs) & r.success, errs, np.inf)
        worst = np.maximum(worst, errs)
        rows.append([i, _x(x0), f"{V:.6f}", "yes" if r.success else "no", _e(errs[0]), _e(errs[1]), _e(errs[2]),
                     f"{wall:.3f}"])
    ctx.table("solvers", f"satellite with terminal cost vs published optima (HJB_NN, {count} states, T = "
              f"{problem.T:g}, x(T) free)",
              ["state", "x0", "published V", "success", "cost rel. error", "max |lam(0) - published|",
               "max |lam(T) - S x(T)|", "solve [s]"], rows,
              ["solve_indirect(problem, x0, tol=1e-8); lam(T) - S x(T) is the transversality condition of the free "
               "final state; times after one untimed warm-up solve."])
    for what, value, goal in (("cost", worst[0], 5e-6), ("lam(0)", worst[1], 1e-4), ("lam(T) - S x(T)", worst[2], 1e-6)):
        ctx.target(f"satellite vs published optima: {what}", f"max {_e(value)} ({count} states)", f"<= {goal:g}",
                   value <= goal)


def quaternion(ctx: Context):
    from octoolbox.problems import quaternion_attitude as qa

    s = ctx.s
    problem = qa.make_problem()
    P = ot.lqr(problem).P
    finite = bool(np.isfinite(P).all())
    rng = np.random.default_rng(7)
    angles = np.linspace(60.0, 15.0, 5)[: s.quat_states]
    states = [(rng.normal(size=3), a, rng.uniform(-0.1, 0.1, 3)) for a in angles]
    ctx.log(f"solvers: quaternion attitude ({len(states)} states)")
    rows, longest = [], 0.0
    for axis, angle, rates in states:
        x0 = qa.rotation_state(axis, np.radians(angle), rates)
        out = []
        for fn in (ot.solve_indirect, ot.solve_direct):
            start = perf()
            r = fn(problem, x0)
            out.append((r, perf() - start))
            longest = max(longest, out[-1][1] if r.success else np.inf)
        (ri, ti), (rd, td) = out
        rows.append([f"{angle:.0f}", _x(axis / np.linalg.norm(axis)), _x(rates),
                     f"{ri.cost:.6f}" if ri.success else "failed", f"{ti:.3f}",
                     f"{rd.cost:.6f}" if rd.success else "failed", f"{td:.3f}", _e(abs(rd.cost - ri.cost) / ri.cost)])
    ctx.table("solvers", "quaternion attitude (7 states, redundant q0; make_problem(): q0 free at T)",
              ["rotation [deg]", "axis", "rates [rad/s]", "indirect cost", "indirect [s]", "direct cost", "direct [s]",
               "|direct - indirect| / indirect"], rows,
              [f"octoolbox.lqr(problem).P finite: {'yes' if finite else 'no'} (q0' = 0 at the target is a marginal, "
               "uncontrollable mode; P is zero on it). Default solver settings; the first state's times include "
               "building the NLP and the CasADi functions."])
    ctx.target("quaternion attitude: every solve < 10 s", f"max {longest:.2f} s ({2 * len(states)} solves)", "< 10 s",
               longest < 10)
    ctx.target("quaternion attitude: lqr(problem).P finite", "yes" if finite else "no", "finite", finite)
    pinned = qa.make_problem(pin_all=True)
    x0 = qa.rotation_state(states[0][0], np.radians(states[0][1]), states[0][2])
    rows = []
    for fn in (ot.solve_direct, ot.solve_indirect):
        start = perf()
        try:
            r = fn(pinned, x0, time_limit=s.pin_limit)
            what, message = ("success" if r.success else "success=False"), r.message
        except ValueError as exc:
            what, message = f"raised {type(exc).__name__}", str(exc)
        rows.append([fn.__name__, what, " ".join(message.replace("|", "/").split()), f"{perf() - start:.2f}"])
    ctx.table("solvers", f"quaternion attitude with all 7 states pinned at T (make_problem(pin_all=True)), "
              f"time_limit={s.pin_limit:g}, from the {states[0][1]:.0f} deg state",
              ["solver", "result", "message", "wall [s]"], rows)


def run(ctx: Context):
    vanderpol_edge(ctx)
    satellite_peer(ctx)
    quaternion(ctx)


def prose(ctx: Context) -> list[str]:
    """Where the constrained solve time goes (this run's numbers)."""
    r = ctx.results.get("solvers")
    if not r:
        return []
    out = (f"* A constrained van der Pol solve_indirect (T = {T_VDP:g}, |u| <= 1) took {r['this_median']:.3f} s "
           f"(median over {r['n']} edge states): the direct seed on half the grid (N = {r['half_N']}, IPOPT started "
           f"from the unconstrained optimum, a continuation in the bounds) {r['half_direct_median']:.3f} s of it, the "
           "rest solve_bvp at eps_final (the seed's switching structure is known, so no smoothing schedule).")
    if "main_median" in r:
        out += (f" main {MAIN_COMMIT}'s took {r['main_median']:.3f} s (a cold start at eps = 0.1 first, the direct "
                f"seed on the full grid after it when it failed) and landed in a local optimum on {r['wrong']} of the {r['n']} states.")
    return [out]
