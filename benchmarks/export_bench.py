"""Exported-controller benchmark: parity and latency of the CasADi/C export.

For paper_1d (|u| <= 20.1, diagonal R: exact clip) and attitude (|tau_i| <= 0.5 N m,
non-diagonal R: exact active-set enumeration) it prints a Markdown table of

* parity: the largest |u_export - u_ref| over 10^4 random states, half inside the training
  box and half in the box three times as large (outside it). u_ref is the Python
  CoNNController with qp="clip" for paper_1d and, for attitude, the exact box-QP solution
  (``active_set_box_qp``) at the same co-state ``conn.lam0(x)``; the OSQP controller's error
  against it is listed too;
* latency of one step: the C harness (median of 10^5 individually timed calls), Python
  through the shared library (``ExportedController``, median of 10^5 calls) and the Python
  ``CoNNController`` (median of 2 x 10^4 calls).

Usage::

    python benchmarks/export_bench.py [--paper-model conn.pt] [--attitude-model attitude.pt]

Without a model a small one is trained first (paper_1d: 41 states in [-5, 5]; attitude:
12 states in [-0.2, 0.2]^6; 5 epochs, hidden (16, 16); about a minute in all).
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

import octoolbox as ot
from octoolbox.control import active_set_box_qp
from octoolbox.export import controller_function, generate_c


def small_model(problem, low, high, count, seed=0):
    x0s = ot.box_random(low, high, count, seed=seed) if problem.nx > 1 else np.linspace(low[0], high[0], count)
    dataset = ot.generate_dataset(problem, x0s, workers=1, progress=False)
    return ot.train_conn(dataset, horizon=11, continuity_weight=0.0, problem=problem, epochs=5, hidden=(16, 16), progress=False)


def bench_states(conn, count, seed=0):
    low, high = conn.x_low.numpy(), conn.x_high.numpy()
    mid, half = (low + high) / 2, (high - low) / 2
    rng = np.random.default_rng(seed)
    inside = rng.uniform(low, high, (count // 2, conn.nx))
    outside = rng.uniform(mid - 3 * half, mid + 3 * half, (count - count // 2, conn.nx))
    return np.vstack([inside, outside])


def median_us(fun, X, calls):
    clock = time.perf_counter_ns
    times = np.empty(calls)
    rows = len(X)
    for k in range(calls):
        x = X[k % rows]
        t0 = clock()
        fun(x)
        times[k] = clock() - t0
    return float(np.median(times)) / 1e3


def run(name, problem, conn, py_qp, out_dir):
    X = bench_states(conn, 10_000)
    fun = controller_function(conn, problem)
    U_fun = np.array(fun(X.T)).T.reshape(len(X), problem.nu)
    gen = generate_c(fun, Path(out_dir) / name, harness_box=(conn.x_low.numpy(), conn.x_high.numpy()))
    exported = gen.load()
    U_c = exported.batch(X)
    Q = np.array(problem.pmp.qp_q(X.T, conn.lam0_batch(X).T)).T.reshape(len(X), problem.nu)
    U_exact = np.array([active_set_box_qp(problem.R, q, problem.u_min, problem.u_max) for q in Q])
    controller = ot.CoNNController(conn, problem, qp=py_qp)
    U_py = controller.batch(X)
    U_ref = U_py if py_qp == "clip" else U_exact
    at_bound = np.where(np.isclose(U_exact, problem.u_max, rtol=0, atol=1e-12), 1,
                        np.where(np.isclose(U_exact, problem.u_min, rtol=0, atol=1e-12), -1, 0))
    active = at_bound.any(axis=1).mean()
    patterns = len({tuple(row) for row in at_bound})
    harness = gen.run_harness(100_000)
    return {
        "problem": name,
        "method": "clip" if problem.R_is_diagonal else "enumerate",
        "reference": "CoNNController(clip)" if py_qp == "clip" else "active_set_box_qp",
        "err_casadi": np.abs(U_fun - U_ref).max(),
        "err_c": np.abs(U_c - U_ref).max(),
        "err_py_qp": np.abs(U_py - U_exact).max(),
        "py_qp": py_qp,
        "active": active,
        "patterns": patterns,
        "candidates": 3 ** problem.nu,
        "harness_ns": harness.median_ns,
        "harness_loop_ns": harness.loop_mean_ns,
        "so_us": median_us(exported, X, 100_000),
        "py_us": median_us(controller, X, 20_000),
        "model": f"hidden {list(conn.hidden)}, {conn.activation}, box {np.round(conn.x_low.numpy(), 3).tolist()}.."
                 f"{np.round(conn.x_high.numpy(), 3).tolist()}",
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--paper-model", help="trained paper_1d CoNN (.pt); default: train a small one")
    parser.add_argument("--attitude-model", help="trained attitude CoNN (.pt); default: train a small one")
    args = parser.parse_args(argv)

    paper = ot.load_problem("paper_1d", constrained=True)
    attitude = ot.load_problem("attitude", constrained=True)
    paper_conn = (ot.CoNN.load(args.paper_model, paper) if args.paper_model
                  else small_model(paper, np.array([-5.0]), np.array([5.0]), 41))
    attitude_conn = (ot.CoNN.load(args.attitude_model, attitude) if args.attitude_model
                     else small_model(attitude, np.full(6, -0.2), np.full(6, 0.2), 12))
    with tempfile.TemporaryDirectory() as tmp:
        rows = [run("paper_1d", paper, paper_conn, "clip", tmp), run("attitude", attitude, attitude_conn, "osqp", tmp)]

    print(f"Exported controller, 10^4 random states (half inside the training box, half in the 3x box); "
          f"{platform.processor() or platform.machine()}, gcc -O3\n")
    print("| problem | QP in export | max err CasADi Function | max err C library | reference | "
          "Python QP err vs exact | states with an active bound (active sets seen) | C harness median [us] | "
          "Python via .so median [us] | Python CoNNController median [us] |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['problem']} | {r['method']} | {r['err_casadi']:.1e} | {r['err_c']:.1e} | {r['reference']} | "
              f"{r['err_py_qp']:.1e} ({r['py_qp']}) | {100 * r['active']:.0f}% ({r['patterns']} of {r['candidates']}) | {r['harness_ns'] / 1e3:.2f} "
              f"(loop mean {r['harness_loop_ns'] / 1e3:.2f}) | {r['so_us']:.2f} | {r['py_us']:.2f} ({r['py_qp']}) |")
    print()
    for r in rows:
        print(f"- {r['problem']}: model {r['model']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
