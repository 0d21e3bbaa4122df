"""Measure every acceptance figure of the core-toolbox issue and print them as tables.

Run from the repository root::

    python benchmarks/core_acceptance.py            # the full measurement (a few minutes)
    python benchmarks/core_acceptance.py --quick    # 5 x 5 van der Pol grid (the test suite runs this)

Sections (each figure with its target; the summary says PASS or MISSED per target and the
script exits 1 if any target is missed):

1. HJB oracle: paper_1d, unbounded, x0 in {-5, -2, 1, 5}; the indirect cost against the exact
   infinite-horizon value V(x0) from the stationary HJB equation (closed form below), and
   lam(0) against V'(x0). Target: cost within 0.1 % relative.
2. Convergence of the direct cost to the indirect cost (indirect at tol 1e-8 as reference) on
   N = 200, 400, 800, 1600 for paper_1d: unbounded at x0 = -4 and 3, |u| <= 20.1 at x0 = -4. Target:
   fitted log-log slope 2 +- 0.2 and error < 0.1 % at the finest grid.
3. LQR reference: oscillator_2u (non-diagonal R); indirect lam(0) against P x0 and cost against
   1/2 x0'P x0 (P from scipy.linalg.solve_continuous_are), target 1e-4 relative; direct
   multipliers against P x(t) on N = 200, 400, 800, target O(dt) (relative error <= dt).
4. Indirect vs direct on every shipped problem, at least 5 initial states each, constrained
   cases included, direct grid N stated per row. Target: cost within 0.5 %.
5. Van der Pol (unbounded) indirect success rate on a 20 x 20 grid of initial states in
   [-3, 3]^2, with the median and 90th-percentile solve time. Target: >= 99 %.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import scipy.linalg

import octoolbox as ot

CONVERGENCE_GRIDS = (200, 400, 800, 1600)

#: (problem, constrained, direct N, initial states); constrained states have an active bound.
#: tests/test_agreement.py asserts the same table.
AGREEMENT_CASES = [
    ("paper_1d", False, 800, [[-4.0], [-5.0], [-2.0], [1.0], [3.0], [5.0]]),
    ("paper_1d", True, 800, [[-4.0], [-3.0], [-3.5], [-2.8], [-3.9]]),
    ("vanderpol", False, 400, [[1.0, 1.0], [-2.0, 1.0], [2.0, -2.0], [0.5, -1.5], [-1.5, 2.0], [3.0, 3.0]]),
    ("vanderpol", True, 400, [[1.0, 1.0], [-1.0, 0.5], [2.0, 1.0], [-2.5, 0.0], [0.0, -1.5]]),
    ("double_integrator", False, 400, [[1.0, 0.0], [0.0, 1.0], [-2.0, 1.0], [3.0, -1.0], [-1.0, -2.0]]),
    ("double_integrator", True, 400, [[3.0, -1.0], [0.0, 1.0], [-1.0, -2.0], [2.0, 2.0], [-3.0, 0.0]]),
    ("oscillator_2u", False, 400, [[1.0, 0.0], [0.0, 1.0], [-2.0, 1.5], [3.0, -1.0], [-1.0, -2.0]]),
    ("cartpole", False, 800, [[0.0, 0.2, 0.0, 0.0], [0.5, 0.0, 0.0, 0.0], [0.0, -0.3, 0.0, 0.5], [-1.0, 0.1, 0.2, 0.0], [0.0, 0.5, 0.0, 0.0]]),
    ("cartpole", True, 800, [[0.0, 0.4, 0.0, 0.0], [0.0, -0.5, 0.0, 0.0], [1.0, 0.3, 0.0, 0.0], [0.0, 0.0, 0.0, 2.0], [0.5, -0.4, 0.0, 0.3]]),
    ("attitude", False, 600, [[0.1, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.2, -0.1, 0.0, 0.0, 0.0], [0.1, 0.1, 0.1, 0.05, 0.0, 0.0],
                              [0.0, 0.0, 0.3, 0.0, 0.0, -0.05], [-0.2, 0.1, 0.0, 0.0, 0.05, 0.0]]),
    ("attitude", True, 600, [[0.0, 0.4, 0.0, 0.05, 0.0, -0.05], [0.3, -0.2, 0.25, 0.0, 0.0, 0.0], [-0.3, 0.3, -0.3, 0.0, 0.05, 0.0],
                             [0.0, 0.0, 0.3, 0.0, 0.0, -0.05], [0.2, 0.2, 0.0, 0.05, 0.05, 0.0]]),
    ("satellite", False, 400, [[0.2, -0.3, 0.4, 0.0, 0.1, -0.1], [0.0, 0.5, 0.0, 0.0, 0.0, 0.0], [-0.4, 0.1, 0.2, 0.05, -0.05, 0.1],
                               [0.3, 0.3, -0.3, 0.0, 0.0, 0.0], [0.0, 0.0, 0.6, -0.1, 0.1, 0.0]]),
    # unit quaternions (rotations of 0.3 to 1.2 rad) and rates; q0 free at T
    ("quaternion_attitude", False, 600, [[0.988771, 0.149438, 0.0, 0.0, 0.0, 0.0, 0.0], [0.955336, 0.0, 0.208964, 0.208964, 0.02, 0.0, 0.0],
                                         [0.877583, 0.128132, 0.256264, 0.384396, 0.05, -0.05, 0.1],
                                         [0.921061, -0.27536, 0.27536, 0.0, 0.0, 0.0, -0.05], [0.825336, 0.0, 0.0, 0.564642, 0.0, 0.03, 0.0]]),
]


def hjb_gradient(x):
    """V'(x) = x (1 - x + sqrt((1 - x)^2 + 1)): the stabilising root of 1/2 x^2 - 1/2 V'^2 + V'(x - x^2) = 0."""
    return x * (1.0 - x + np.sqrt((1.0 - x) ** 2 + 1.0))


def hjb_value(x):
    """V(x) = x^2/2 - x^3/3 + F(x - 1) - F(-1), F(z) = (z^2 + 1)^{3/2}/3 + (z sqrt(z^2 + 1) + asinh z)/2."""

    def F(z):
        r = np.sqrt(z * z + 1.0)
        return r**3 / 3.0 + 0.5 * (z * r + np.arcsinh(z))

    return x**2 / 2.0 - x**3 / 3.0 + F(x - 1.0) - F(-1.0)


def table(headers, rows):
    cells = [[str(h) for h in headers]] + [[str(c) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    lines = ["  " + "  ".join(c.ljust(w) for c, w in zip(cells[0], widths))]
    lines.append("  " + "  ".join("-" * w for w in widths))
    lines += ["  " + "  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in cells[1:]]
    return "\n".join(lines)


def heading(text):
    print(f"\n== {text} " + "=" * max(0, 76 - len(text)), flush=True)


class Targets:
    def __init__(self):
        self.rows = []

    def check(self, name, value, target, ok):
        self.rows.append((name, value, target, "PASS" if ok else "MISSED"))
        return ok

    @property
    def all_passed(self):
        return all(r[3] == "PASS" for r in self.rows)


def section_hjb(targets):
    heading("1. HJB oracle: paper_1d unbounded, indirect cost vs exact infinite-horizon value")
    problem = ot.load_problem("paper_1d")
    rows, worst = [], 0.0
    for x0 in (-5.0, -2.0, 1.0, 5.0):
        res = ot.solve_indirect(problem, [x0])
        V = hjb_value(x0)
        rel = abs(res.cost - V) / V if res.success else np.inf
        rel_lam = abs(res.lam[0, 0] - hjb_gradient(x0)) / abs(hjb_gradient(x0))
        worst = max(worst, rel)
        rows.append((f"{x0:+.0f}", res.success, f"{res.cost:.10f}", f"{V:.10f}", f"{rel:.2e}", f"{rel_lam:.2e}", f"{1e3 * res.solve_time:.0f}"))
    print(table(("x0", "success", "J indirect", "V(x0) exact", "rel err J", "rel err lam(0)", "time [ms]"), rows))
    targets.check("HJB: max rel err of indirect cost (4 x0)", f"{worst:.2e}", "< 1e-3", worst < 1e-3)


def section_convergence(targets):
    heading("2. Convergence of the direct cost to the indirect cost (paper_1d)")
    for constrained, x0 in ((False, -4.0), (False, 3.0), (True, -4.0)):
        problem = ot.load_problem("paper_1d", constrained=constrained)
        label = f"{'|u| <= 20.1' if constrained else 'unbounded'}, x0 = {x0:g}"
        ref = ot.solve_indirect(problem, [x0], tol=1e-8)
        errors, rows = [], []
        for N in CONVERGENCE_GRIDS:
            res = ot.solve_direct(problem, [x0], N)
            err = abs(res.cost - ref.cost) / ref.cost
            rows.append((N, f"{problem.T / N:.5f}", res.success, f"{res.cost:.10f}", f"{err:.3e}",
                         "" if not errors else f"{np.log2(errors[-1] / err):.3f}"))
            errors.append(err)
        slope = float(np.polyfit(np.log(problem.T / np.asarray(CONVERGENCE_GRIDS, dtype=float)), np.log(errors), 1)[0])
        print(f"  {label}: reference J indirect (tol 1e-8) = {ref.cost:.10f} (success {ref.success})")
        print(table(("N", "dt", "success", "J direct", "rel err", "pairwise order"), rows))
        print(f"  fitted log-log slope over N = {CONVERGENCE_GRIDS}: {slope:.3f}; finest-grid rel err {errors[-1]:.3e}\n")
        targets.check(f"convergence slope, {label}", f"{slope:.3f}", "2 +- 0.2", abs(slope - 2.0) <= 0.2)
        targets.check(f"finest-grid rel err (N={CONVERGENCE_GRIDS[-1]}), {label}", f"{errors[-1]:.2e}", "< 1e-3", errors[-1] < 1e-3)


def section_lqr(targets):
    heading("3. LQR reference: oscillator_2u (non-diagonal R), T = 20 s")
    problem = ot.load_problem("oscillator_2u")
    pmp = problem.pmp
    P = scipy.linalg.solve_continuous_are(pmp.A, pmp.B, problem.Q, problem.R)
    print(f"  R = {problem.R.tolist()}, P = {np.round(P, 6).tolist()}")
    rows, worst_lam, worst_cost, worst_mult = [], 0.0, 0.0, 0.0
    for x0 in ([1.0, 0.0], [0.0, 1.0], [-2.0, 1.5], [3.0, -1.0]):
        x0 = np.array(x0)
        res = ot.solve_indirect(problem, x0)
        rel_lam = np.linalg.norm(res.lam[0] - P @ x0) / np.linalg.norm(P @ x0)
        V = 0.5 * x0 @ P @ x0
        rel_cost = abs(res.cost - V) / V
        mult = []
        for N in (200, 400, 800):
            d = ot.solve_direct(problem, x0, N)
            mult.append(np.abs(d.lam - d.x @ P.T).max() / np.abs(P @ x0).max() / (problem.T / N))
        worst_lam, worst_cost = max(worst_lam, rel_lam), max(worst_cost, rel_cost)
        worst_mult = max(worst_mult, max(mult))
        rows.append((x0.tolist(), res.success, f"{rel_lam:.2e}", f"{rel_cost:.2e}", " / ".join(f"{m:.3f}" for m in mult)))
    print(table(("x0", "success", "rel err lam(0) vs P x0", "rel err J vs x0'Px0/2", "direct max|lam - P x| / (|P x0| dt), N=200/400/800"), rows))
    targets.check("LQR: max rel err indirect lam(0)", f"{worst_lam:.2e}", "< 1e-4", worst_lam < 1e-4)
    targets.check("LQR: max rel err indirect cost", f"{worst_cost:.2e}", "< 1e-4", worst_cost < 1e-4)
    targets.check("LQR: direct multipliers, max rel err / dt", f"{worst_mult:.3f}", "<= 1 (O(dt))", worst_mult <= 1.0)


def section_agreement(targets):
    heading("4. Indirect vs direct on every shipped problem (cost within 0.5 %)")
    rows, worst, count = [], 0.0, {}
    for name, constrained, N, states in AGREEMENT_CASES:
        problem = ot.load_problem(name, constrained=True) if constrained else ot.load_problem(name)
        for x0 in states:
            ind = ot.solve_indirect(problem, x0)
            dirc = ot.solve_direct(problem, x0, N)
            ok = ind.success and dirc.success
            rel = (dirc.cost - ind.cost) / abs(ind.cost) if ok else np.inf
            worst = max(worst, abs(rel))
            count[name] = count.get(name, 0) + 1
            bound = f"|u|<={problem.u_max.max():g}" if constrained else "-"
            rows.append((name, bound, N, np.array2string(np.asarray(x0), precision=2, separator=","), f"{ind.cost:.6g}", f"{dirc.cost:.6g}",
                         f"{rel:+.2e}", f"{1e3 * ind.solve_time:.0f}", f"{1e3 * dirc.solve_time:.0f}"))
    print(table(("problem", "bounds", "N", "x0", "J indirect", "J direct", "rel diff", "t ind [ms]", "t dir [ms]"), rows))
    fewest = min(count.values())
    targets.check("agreement: max |rel cost diff| over all cases", f"{worst:.2e}", "< 5e-3", worst < 5e-3)
    targets.check("agreement: problems covered / fewest states per problem", f"{len(count)} / {fewest}",
                  f"{len(ot.list_problems())} / >= 5", len(count) == len(ot.list_problems()) and fewest >= 5)


def section_vanderpol(targets, n):
    heading(f"5. Van der Pol indirect success rate, unbounded, {n} x {n} grid on [-3, 3]^2")
    problem = ot.load_problem("vanderpol")
    grid = np.linspace(-3.0, 3.0, n)
    times, failures, stages = [], [], {}
    for a in grid:
        for b in grid:
            start = time.perf_counter()
            res = ot.solve_indirect(problem, [a, b])
            times.append(time.perf_counter() - start)
            last = res.info["attempts"][-1][0].split(" s=")[0] if res.info.get("attempts") else "?"
            stages[last] = stages.get(last, 0) + 1
            if not res.success:
                failures.append(((a, b), res.message))
    times = np.array(times)
    rate = 1.0 - len(failures) / times.size
    print(table(("grid", "states", "success", "rate", "median [ms]", "p90 [ms]", "max [ms]"),
                [(f"{n} x {n} grid", times.size, times.size - len(failures), f"{100 * rate:.2f} %", f"{1e3 * np.median(times):.0f}",
                  f"{1e3 * np.percentile(times, 90):.0f}", f"{1e3 * times.max():.0f}")]))
    print("  stage that finished each solve: " + ", ".join(f"{k}: {v}" for k, v in sorted(stages.items())))
    for x0, message in failures:
        print(f"  FAILED x0 = ({x0[0]:+.3f}, {x0[1]:+.3f}): {message}")
    targets.check(f"van der Pol success rate ({n} x {n})", f"{100 * rate:.2f} %", ">= 99 %", rate >= 0.99)
    targets.check("van der Pol median indirect solve time", f"{1e3 * np.median(times):.0f} ms", "(reported)", True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shrink the van der Pol grid to 5 x 5 (for the test suite)")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    targets = Targets()
    section_hjb(targets)
    section_convergence(targets)
    section_lqr(targets)
    section_agreement(targets)
    section_vanderpol(targets, 5 if args.quick else 20)
    heading("Summary of the acceptance targets")
    print(table(("figure", "measured", "target", "verdict"), targets.rows))
    print(f"\n  total time {time.perf_counter() - start:.1f} s; octoolbox {ot.__version__}")
    return 0 if targets.all_passed else 1


if __name__ == "__main__":
    sys.exit(main())
